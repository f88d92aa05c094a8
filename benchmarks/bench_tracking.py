"""Benchmark of the tracker path of ``endo build-dataset`` on an hour-long log: NDI Track parsing, smoothing and
interpolation.

    python benchmarks/bench_tracking.py                  # 10^6 rows (an hour at 250 Hz), 3 rounds
    python benchmarks/bench_tracking.py --rows 200000 --repeat 5

The log is one tool's NDI Track CSV (with the Time column) of a smooth motion; two dropout patterns are timed:
``bursts`` (200 occlusions of 0.05-1 s, what a hand in the line of sight does) and ``scattered`` (1 % of the
samples missing one by one, the worst case for per-segment work: ~10^4 segments). Prints, as medians over the
rounds (wall and CPU seconds of this process): NDI rows/s of ``read_ndi_track_csv`` (target >= 200,000), the time of
``smooth_stream`` (30 ms) and of interpolating the smoothed stream at 30 Hz frame times over the whole log, and
smoothing + interpolation together (target < 10 s).
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np


def write_log(path: Path, rows: int, pattern: str, rate_hz: float = 250.0) -> None:
    """An NDI Track CSV of ``rows`` samples of a smooth motion, missing samples written as NDI does."""
    from endocal import geometry

    rng = np.random.default_rng(0)
    t = 1000.0 + np.arange(rows) / rate_hz
    rotvec = np.stack([0.3 * np.sin(0.5 * t), 0.2 * np.cos(0.3 * t), 0.1 * np.sin(t)], -1)
    q = geometry.matrix_to_quat(geometry.rotvec_to_matrix(rotvec))
    p = np.stack([100 * np.sin(0.1 * t), 50 * np.cos(0.2 * t), -1500 + 20 * np.sin(t)], -1)
    q += rng.normal(0, 5e-4, q.shape)
    p += rng.normal(0, 0.25, p.shape)
    ok = np.ones(rows, bool)
    if pattern == "scattered":
        ok &= rng.random(rows) > 0.01
    else:
        for start in rng.integers(0, rows, 200):
            ok[start:start + int(rng.uniform(0.05, 1.0) * rate_hz)] = False
    label = "Port 0x01: Endoscope s/n:3E4C880C"
    missing = ",".join(["-3.697314E+28"] * 7)
    lines = ["#Tools,Tool,Frame,Time [sec],Face,State,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error,Markers"]
    lines += [f"1,{label},{k},{t[k]:.7f},1,OK,{q[k, 0]:.9f},{q[k, 1]:.9f},{q[k, 2]:.9f},{q[k, 3]:.9f},"
              f"{p[k, 0]:.6f},{p[k, 1]:.6f},{p[k, 2]:.6f},0.1200,0" if ok[k] else
              f"1,{label},{k},{t[k]:.7f},1,Missing,{missing},0.0000,0" for k in range(rows)]
    path.write_text("\n".join(lines) + "\n")


def timed(fn):
    """``(result, wall s, CPU s)`` of ``fn()``."""
    wall, cpu = time.perf_counter(), time.process_time()
    result = fn()
    return result, time.perf_counter() - wall, time.process_time() - cpu


def one_round(path: Path) -> dict[str, tuple[float, float]]:
    from endocal.sync import PoseInterpolator, smooth_stream
    from endocal.tracking.ndi_track import read_ndi_track_csv

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        streams, *read = timed(lambda: read_ndi_track_csv(path))
    stream = next(iter(streams.values()))
    smoothed, *smooth = timed(lambda: smooth_stream(stream, 0.03))
    frames = np.arange(stream.times[0], stream.times[-1], 1 / 30.0)
    (_, valid), *interp = timed(lambda: PoseInterpolator(smoothed)(frames))
    return {"read": tuple(read), "smooth": tuple(smooth), "interp": tuple(interp), "rows": (len(stream),) * 2,
            "valid": (float(valid.mean()),) * 2}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rows", type=int, default=1_000_000)
    parser.add_argument("--repeat", type=int, default=3, help="rounds; medians are shown")
    args = parser.parse_args()
    import endocal.sync  # noqa: F401  (one-time imports are not part of the rates)
    import endocal.tracking.ndi_track  # noqa: F401

    work = Path(tempfile.mkdtemp(prefix="bench_tracking_"))
    try:
        print(f"NDI Track log, {args.rows} rows at 250 Hz; medians of {args.repeat} rounds (wall / CPU of this "
              f"process); load avg (1 min) {os.getloadavg()[0]:.1f}")
        for pattern in ("bursts", "scattered"):
            path = work / f"{pattern}.csv"
            write_log(path, args.rows, pattern)
            rounds = [one_round(path) for _ in range(args.repeat)]
            med = {k: [float(np.median([r[k][i] for r in rounds])) for i in (0, 1)] for k in rounds[0]}
            rows = med["rows"][0]
            both = [med["smooth"][i] + med["interp"][i] for i in (0, 1)]
            print(f"{pattern:9s}  read {rows / med['read'][0]:9.0f} rows/s wall, {rows / med['read'][1]:9.0f} rows/s "
                  f"CPU (target >= 200000)  |  smooth {med['smooth'][0]:5.2f} / {med['smooth'][1]:5.2f} s  interp "
                  f"{med['interp'][0]:5.2f} / {med['interp'][1]:5.2f} s  together {both[0]:5.2f} / {both[1]:5.2f} s "
                  f"(target < 10)  [{100 * med['valid'][0]:.1f} % of frames posed]")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
