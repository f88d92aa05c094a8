"""Benchmark of ``endo build-dataset``: build rate against the decode rate of the same files, worker scaling, and
the window read rate of one shard reader.

    python benchmarks/bench_dataset.py                       # simulates a session (endocal.sim, preset "tiny")
    python benchmarks/bench_dataset.py --preset small
    python benchmarks/bench_dataset.py --session S.toml --camera C.json --handeye H.json

Prints: decode frames/s (VideoReader alone over every sequence video), build frames/s with 1 and 2 workers
(``force``, same files, same run), the build/decode ratio (target >= 0.7), the 2-worker speed-up, and windows/s read
by one ``ShardWindows`` (source + target image and the poses, random order).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


def decode_rate(session_path: Path) -> tuple[int, float]:
    """Frames and seconds to decode every sequence video of a session (with its frame times), nothing else."""
    from endocal.dataset.manifest import load_session
    from endocal.video import VideoReader

    frames = 0
    start = time.perf_counter()
    for entry in load_session(session_path).sequences:
        for _ in VideoReader(entry.video, entry.frame_times):
            frames += 1
    return frames, time.perf_counter() - start


def build_rate(session_path: Path, camera: Path, handeye: Path, out: Path, workers: int,
               compression: str | None = None) -> tuple[int, float]:
    """Frames and seconds of a full (forced) build with ``workers`` processes."""
    from endocal.dataset.build import BuildConfig, build_dataset

    start = time.perf_counter()
    config = BuildConfig(workers=workers, force=True, compression=compression)
    result = build_dataset(session_path, camera, handeye, out, config)
    return sum(s.frames for s in result.sequences), time.perf_counter() - start


def window_rate(dataset: Path, seconds: float = 3.0) -> tuple[int, float]:
    """Windows read (two images + state + actions) per second from one reader over the largest train shard."""
    import json

    from endocal.dataset.shard import ShardWindows

    doc = json.loads((dataset / "manifest.json").read_text())
    train = [s for s in doc["shards"] if s["split"] == "train"]
    item = max(train, key=lambda s: s["windows"])
    rng = np.random.default_rng(0)
    count = 0
    with ShardWindows(dataset / item["path"], int(doc["horizon"])) as windows:
        start = time.perf_counter()
        while time.perf_counter() - start < seconds:
            for i in rng.permutation(len(windows))[:256]:
                windows[int(i)]
                count += 1
        return count, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--session", type=Path)
    parser.add_argument("--camera", type=Path)
    parser.add_argument("--handeye", type=Path)
    parser.add_argument("--preset", default="tiny")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench_dataset_"))
    try:
        if args.session is None:
            from endocal.sim import simulate_session

            args.session = Path(simulate_session(work / "session", preset=args.preset, seed=0))
            # The simulator's truth stands in for the calibration stages (not what is measured here).
            args.camera, args.handeye = _calibration_from_truth(args.session.parent)
        n_dec, t_dec = decode_rate(args.session)
        n_b1, t_b1 = build_rate(args.session, args.camera, args.handeye, work / "d1", workers=1)
        n_b2, t_b2 = build_rate(args.session, args.camera, args.handeye, work / "d2", workers=2)
        n_lzf, t_lzf = build_rate(args.session, args.camera, args.handeye, work / "d3", workers=1, compression="lzf")
        n_win, t_win = window_rate(work / "d1")
        dec, b1, b2 = n_dec / t_dec, n_b1 / t_b1, n_b2 / t_b2
        print(f"session: {args.session}  frames: {n_dec}")
        print(f"decode            {dec:9.1f} frames/s  ({t_dec:.2f} s)")
        lzf = n_lzf / t_lzf
        print(f"build, 1 worker   {b1:9.1f} frames/s  ({t_b1:.2f} s)   build/decode {b1 / dec:.2f} (target >= 0.7)")
        print(f"build, 2 workers  {b2:9.1f} frames/s  ({t_b2:.2f} s)   speed-up {t_b1 / t_b2:.2f}x")
        print(f"build, lzf shards {lzf:9.1f} frames/s  ({t_lzf:.2f} s)   build/decode {lzf / dec:.2f}")
        print(f"reader            {n_win / t_win:9.1f} windows/s (two images + poses, one ShardWindows)")
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _calibration_from_truth(root: Path) -> tuple[Path, Path]:
    """camera.json and handeye.json holding the simulator's true camera, hand-eye and time offset."""
    from endocal.artifacts import header, read_json, write_json
    from endocal.camera import CameraModel

    truth = read_json(root / "truth.json", "endo.truth")
    camera = CameraModel.from_dict(truth["camera"]).save(root / "camera_truth.json")
    doc = header("endo.handeye", 1)
    doc.update({"T_marker_camera": truth["T_marker_camera"], "time_offset_s": truth["time_offset_s"]})
    return camera, write_json(root / "handeye_truth.json", doc)


if __name__ == "__main__":
    main()
