"""Peak memory of the passes whose inputs grow with a recording's length, at two lengths, so the slope shows.

Run: ``python benchmarks/bench_memory.py [--minutes 10 60] [--frames 2000 8000] [--work /tmp/bench_memory]``. Each
figure is the peak resident memory (VmHWM) of a fresh child process less its resident memory before the pass:

* ``clock pose table``: ``endocal.clock._pose_table``, the 1 ms table of camera poses that build-dataset's clock
  check searches, over a synthetic 60 Hz tracker stream of ``--minutes``;
* ``eval, one sequence``: what ``endo eval`` holds of a shard of ``--frames`` frames at 160 px while it scores a
  policy-sized batch of windows, read lazily (``ShardImages``, as eval reads a sequence of over 1 GiB of frames)
  and read whole (``read_shard``, as it reads a shorter one);
* ``training cache``: ``endotrain.data._resized_images`` to 96 px (the ``mid`` size), against reading the shard whole
  and resizing it.

A shard's frames are written once into ``--work`` and reused.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
from pathlib import Path

import numpy as np


def _rss_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"no {field} in /proc/self/status")


def _measure(job: str, arg: str | float, queue: mp.Queue) -> None:
    """Run one pass in this (fresh) process and put its peak memory above the starting point, in MB."""
    import cv2  # noqa: F401  (imports outside the measured pass)
    import h5py  # noqa: F401

    import endocal.clock  # noqa: F401
    import endotrain.data  # noqa: F401

    start = _rss_kb("VmRSS")
    if job == "pose table":
        from endocal.clock import _pose_table
        from endocal.tracking.stream import PoseStream

        n = int(float(arg) * 60 * 60)
        times = np.arange(n) / 60.0
        T = np.tile(np.eye(4), (n, 1, 1))
        T[:, 0, 3] = np.sin(times)
        stream = PoseStream("Endoscope", times, T, np.ones(n, bool), np.full(n, "OK"), np.zeros(n), np.arange(n))
        _pose_table(stream, np.eye(4), -1.6, times[-1] + 1.6, 0.05)
    elif job in ("eval lazy", "eval whole"):
        from endocal.dataset.shard import read_shard

        seq = read_shard(arg, images="lazy" if job == "eval lazy" else True)
        starts = np.arange(0, len(seq) - 9, 97)
        for first in range(0, len(starts), 64):  # what a policy batch reads: I_t, I_t+k and the frames between
            seq.images[starts[first:first + 64, None] + np.arange(9)]
    else:
        from endocal.dataset.shard import read_shard
        from endotrain.data import _resized_images, resize_images

        _resized_images(Path(arg), 96) if job == "cache blocks" else resize_images(read_shard(arg).images, 96)
    queue.put((_rss_kb("VmHWM") - start) / 1024)


def _peak_mb(job: str, arg: str | float) -> float:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_measure, args=(job, arg, queue))
    proc.start()
    value = queue.get()
    proc.join()
    return value


def _shard(work: Path, frames: int) -> Path:
    from endocal.dataset.shard import ShardWriter

    path = work / f"shard{frames}.h5"
    if path.is_file():
        return path
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (64, 160, 160, 3), dtype=np.uint8)
    with ShardWriter(path, 160, compression=None) as writer:
        for i in range(frames):
            writer.append(base[i % 64])
        pose = np.tile(np.eye(4), (frames, 1, 1))
        writer.finish(np.ones((160, 160), bool), np.arange(frames) / 30.0, pose, np.ones(frames, bool),
                      np.zeros(frames, np.float32), np.zeros(frames, np.float32), {"sequence": "bench"})
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, nargs="+", default=[10.0, 60.0])
    parser.add_argument("--frames", type=int, nargs="+", default=[2000, 8000])
    parser.add_argument("--work", type=Path, default=Path("/tmp/bench_memory"))
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    print("| pass | input | peak MB above the start |")
    print("|---|---|---|")
    for minutes in args.minutes:
        print(f"| clock pose table | {minutes:g} min at 60 Hz | {_peak_mb('pose table', minutes):.0f} |")
    for frames in args.frames:
        shard = str(_shard(args.work, frames))
        for job, label in (("eval lazy", "eval, one sequence, lazy"), ("eval whole", "eval, one sequence, whole"),
                           ("cache blocks", "training cache to 96 px, in blocks"),
                           ("cache whole", "training cache to 96 px, whole shard first")):
            print(f"| {label} | {frames} frames at 160 px | {_peak_mb(job, shard):.0f} |")


if __name__ == "__main__":
    main()
