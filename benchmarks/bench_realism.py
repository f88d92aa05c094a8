"""The realism table of ``endo simulate --preset demo`` for several seeds, next to the real sinus figures (issue 12).

Run: ``python benchmarks/bench_realism.py [--preset demo] [--seeds 0 1 2] [--work /tmp/bench_realism]``. Each seed's
session is simulated into ``--work`` (kept and reused when it is already there; its time and the render time per
frame are printed, in wall and CPU time: on a shared machine the CPU time over the core count is what the simulation
takes on idle cores), its sequences are undistorted and cropped to the FOV at 160 x 160 with the true lens and the
FOV circle found as ``endo calib intrinsics`` finds it, as ``endo build-dataset`` does, and the figures of
``endocal.realism`` are printed per seed, with the median and the worst seed (the one farthest from the target band,
then, inside it or where there is no target, from the real figure).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from endocal.camera import undistort_maps
from endocal.intrinsics import estimate_fov
from endocal.realism import LABELS, REAL, TARGETS, RealismFigures, format_value, meets_targets, realism_figures
from endocal.sim.session import load_truth, simulate_session
from endocal.video import VideoReader


def _cpu_seconds() -> float:
    """CPU seconds of this process, its reaped children and (Linux) the simulator's forkserver with the workers it
    reaped: the workers are the forkserver's children, not this process's."""
    import resource
    from multiprocessing import forkserver

    total = sum(resource.getrusage(who).ru_utime + resource.getrusage(who).ru_stime
                for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
    pid = getattr(forkserver._forkserver, "_forkserver_pid", None)
    stat = Path(f"/proc/{pid}/stat")
    if pid and stat.is_file():
        # Fields 14-17 after the command name: utime, stime, cutime, cstime in clock ticks.
        ticks = stat.read_text().rsplit(")", 1)[1].split()[11:15]
        total += sum(int(t) for t in ticks) / os.sysconf("SC_CLK_TCK")
    return total


def _session(work: Path, preset: str, seed: int) -> tuple[Path, tuple[float, float] | None]:
    """The seed's session folder and, when it was simulated now, (wall seconds, CPU seconds of all processes)."""
    out = work / f"{preset}-{seed}"
    if (out / "truth.json").is_file():
        return out, None
    start, cpu = time.perf_counter(), _cpu_seconds()
    simulate_session(out, preset=preset, seed=seed, force=True)
    return out, (time.perf_counter() - start, _cpu_seconds() - cpu)


def _figures(session: Path, size: int) -> tuple[RealismFigures, int]:
    truth = load_truth(session)
    videos = [session / "sequences" / part["specimen"] / f"{seq_id}.mp4" for seq_id, part in truth["sequences"].items()]
    sequences = [np.stack([frame for _, _, frame in VideoReader(video)]) for video in videos]
    # The FOV circle as `endo calib intrinsics` finds it (its rim less the blurred edge), not the renderer's: with
    # the true rim the crop keeps a ring of half-black pixels that adds texture and SIFT keypoints.
    fov = estimate_fov(np.concatenate([f[:: max(1, len(f) // 8)] for f in sequences]))
    maps = undistort_maps(truth["camera"].with_fov(fov) if fov is not None else truth["camera"], size)
    stacks = [np.stack([maps.apply(frame) for frame in f]) for f in sequences]
    rendered = sum(len(s) for s in stacks) + len(truth["calibration"]["frame_times_s"])
    return realism_figures(stacks, maps.mask, rgb=False), rendered


def _distance(name: str, value: float) -> tuple[float, float]:
    """How far ``value`` is from the target band, then (ties inside the band) from the real figure."""
    from_real = abs(value - getattr(REAL, name))
    if name in TARGETS:
        lo, hi = TARGETS[name]
        return max(lo - value, value - hi, 0.0), from_real
    return from_real, from_real


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="demo")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--work", type=Path, default=Path("/tmp/bench_realism"))
    parser.add_argument("--size", type=int, default=160)
    args = parser.parse_args()
    per_seed = []
    for seed in args.seeds:
        session, seconds = _session(args.work, args.preset, seed)
        figures, frames = _figures(session, args.size)
        per_seed.append(figures)
        timing = "reused" if seconds is None else (
            f"{seconds[0]:.0f} s wall, {seconds[1]:.0f} CPU s = {1000 * seconds[1] / frames:.0f} CPU ms per frame; "
            f"on 2 idle cores about {seconds[1] / 2:.0f} s")
        print(f"seed {seed}: {session} ({frames} frames incl. calibration; simulate {timing})")
    header = ["figure", "real", *(f"seed {s}" for s in args.seeds), "median", "worst", "target"]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for name, label in LABELS.items():
        values = [getattr(f, name) for f in per_seed]
        worst = max(values, key=lambda v: _distance(name, v))
        target = "-" if name not in TARGETS else " - ".join(format_value(name, b) for b in TARGETS[name])
        cells = [label, format_value(name, getattr(REAL, name)), *(format_value(name, v) for v in values),
                 format_value(name, float(np.median(values))), format_value(name, worst), target]
        print("| " + " | ".join(cells) + " |")
    met = {name: all(meets_targets(f)[name] for f in per_seed) for name in TARGETS}
    print("targets met on every seed: " + ", ".join(f"{LABELS[n]}: {'yes' if ok else 'NO'}" for n, ok in met.items()))


if __name__ == "__main__":
    main()
