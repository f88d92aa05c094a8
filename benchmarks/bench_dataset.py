"""Benchmark of ``endo build-dataset``: build rate against the decode rate of the same files, worker scaling, and
the window read rate of one shard reader.

    python benchmarks/bench_dataset.py                       # a generated 640x480 session (4 x 300 frames)
    python benchmarks/bench_dataset.py --sequences 3          # the smallest session (train, val, test: 1 each)
    python benchmarks/bench_dataset.py --width 1280 --height 1024
    python benchmarks/bench_dataset.py --preset tiny          # a simulated session (endocal.sim), true calibration
    python benchmarks/bench_dataset.py --session S.toml --camera C.json --handeye H.json

Prints: decode frames/s (VideoReader alone over every sequence video, with OpenCV's default decoder threads, and
with the one decoder thread the build uses), build frames/s with 1 and 2 workers (``force``, same files, same run;
without the per-sequence clock check) with their CPU per frame (the build's process and its workers; for 1 worker
also the part beyond the 1-thread decoding of the same round), the build/decode ratio (target >= 0.7), the 2-worker
speed-up (target >= 1.6x; medians of per-round ratios, with the load average of each round) and how many cores the
2-worker build kept busy (CPU / wall), the build rate with the clock check (the default of ``endo build-dataset``)
and its cost, and windows/s read by one ``ShardWindows``
(source + target image and the poses, random order).
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


def decode_rate(session_path: Path, threads: int | None = None) -> tuple[int, float, float]:
    """Frames, wall and CPU seconds to decode every sequence video of a session (with its frame times), nothing else,
    with ``threads`` decoder threads (None: OpenCV's default, as every command but build-dataset)."""
    from endocal.dataset.session import load_session
    from endocal.video import VideoReader

    frames = 0
    start, cpu = time.perf_counter(), time.process_time()
    for entry in load_session(session_path).sequences:
        for _ in VideoReader(entry.video, entry.frame_times, threads=threads):
            frames += 1
    return frames, time.perf_counter() - start, time.process_time() - cpu


def build_rate(session_path: Path, camera: Path, handeye: Path, out: Path, workers: int,
               compression: str | None = None, clock_check: bool = False) -> tuple[int, float, float]:
    """Frames, wall and CPU seconds (this process and the build's worker processes) of a full (forced) build with
    ``workers`` processes (without the per-sequence clock check unless ``clock_check``)."""
    from endocal.dataset.build import BuildConfig, build_dataset

    start = time.perf_counter()
    config = BuildConfig(workers=workers, force=True, compression=compression, clock_check=clock_check)
    result = build_dataset(session_path, camera, handeye, out, config)
    return sum(s.frames for s in result.sequences), time.perf_counter() - start, result.cpu_s


def window_rate(dataset: Path, seconds: float = 3.0) -> tuple[int, float]:
    """Windows read (two images + state + actions) per second from one reader over the largest train shard."""
    import json

    from endocal.dataset.contract import ShardWindows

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
    parser.add_argument("--preset", help="simulate a session with this endocal.sim preset")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--frames", type=int, default=300, help="frames per generated sequence")
    parser.add_argument("--sequences", type=int, default=4, help="sequences of the generated session (>= 3)")
    parser.add_argument("--repeat", type=int, default=5, help="rounds; the median of each measurement is shown")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench_dataset_"))
    # One-time imports (scipy.interpolate, h5py, the tracker readers) are not part of a build's rate.
    import endocal.dataset.build  # noqa: F401
    import endocal.sync  # noqa: F401
    import endocal.tracking  # noqa: F401

    try:
        if args.session is None and args.preset is None:
            args.session, args.camera, args.handeye = generate_session(work / "session", args.width, args.height,
                                                                       args.frames, args.sequences)
        elif args.session is None:
            from endocal.sim.session import simulate_session

            args.session = Path(simulate_session(work / "session", preset=args.preset, seed=0))
            # The simulator's truth stands in for the calibration stages (not what is measured here).
            args.camera, args.handeye = _calibration_from_truth(args.session.parent)
        # Interleaved rounds: the machine is shared, so each round's build is compared with the decode measured right
        # before it (side by side), and the per-round ratios are summarised by their median.
        runs: dict[str, list[tuple[int, float, float]]] = {"dec": [], "dec1": [], "b1": [], "b2": [], "lzf": [],
                                                           "clk": []}
        loads = []
        # Untimed: the first decode also starts the decoder and reads the files from disk (half the rate of later
        # rounds), and the first round's decode is a ratio's denominator.
        decode_rate(args.session)
        for _ in range(args.repeat):
            runs["dec"].append(decode_rate(args.session))
            runs["dec1"].append(decode_rate(args.session, threads=1))
            runs["b1"].append(build_rate(args.session, args.camera, args.handeye, work / "d1", workers=1))
            runs["b2"].append(build_rate(args.session, args.camera, args.handeye, work / "d2", workers=2))
            runs["lzf"].append(build_rate(args.session, args.camera, args.handeye, work / "d3", 1, "lzf"))
            runs["clk"].append(build_rate(args.session, args.camera, args.handeye, work / "d4", 1, clock_check=True))
            loads.append(os.getloadavg()[0])
        rate = {k: np.array([n / t for n, t, _ in v]) for k, v in runs.items()}
        cpu = {k: np.array([1e3 * c / n for n, _, c in v]) for k, v in runs.items()}
        n_win, t_win = window_rate(work / "d1")
        med = {k: float(np.median(v)) for k, v in rate.items()}
        ratio = rate["b1"] / rate["dec"]
        print(f"session: {args.session}  frames: {runs['dec'][0][0]}  median of {args.repeat} rounds  "
              f"load avg (1 min) per round: {' '.join(f'{x:.1f}' for x in loads)}")
        print(f"decode            {med['dec']:9.1f} frames/s  (CPU {np.median(cpu['dec']):.2f} ms/frame)")
        print(f"decode, 1 thread  {med['dec1']:9.1f} frames/s  (CPU {np.median(cpu['dec1']):.2f} ms/frame; the build's "
              "decoder)")
        print(f"build, 1 worker   {med['b1']:9.1f} frames/s  (CPU {np.median(cpu['b1']):.2f} ms/frame, of which "
              f"{np.median(cpu['b1'] - cpu['dec1']):.2f} beyond the 1-thread decoding)   "
              f"build/decode {np.median(ratio):.2f} (target >= 0.7; rounds {' '.join(f'{r:.2f}' for r in ratio)})  "
              f"vs 1-thread decode {np.median(rate['b1'] / rate['dec1']):.2f}")
        speedup = rate["b2"] / rate["b1"]
        busy = np.array([c / t for _, t, c in runs["b2"]])
        print(f"build, 2 workers  {med['b2']:9.1f} frames/s  (CPU {np.median(cpu['b2']):.2f} ms/frame, all processes; "
              f"{np.median(busy):.2f} cores busy)   speed-up {np.median(speedup):.2f}x (target >= 1.6; rounds "
              f"{' '.join(f'{r:.2f}' for r in speedup)})   build/decode {np.median(rate['b2'] / rate['dec']):.2f}")
        print(f"build, lzf shards {med['lzf']:9.1f} frames/s   build/decode {np.median(rate['lzf'] / rate['dec']):.2f}")
        print(f"build + clock chk {med['clk']:9.1f} frames/s   build/decode {np.median(rate['clk'] / rate['dec']):.2f}"
              f"   vs without {np.median(rate['clk'] / rate['b1']):.2f}x")
        print(f"reader            {n_win / t_win:9.1f} windows/s (two images + poses, one ShardWindows)")
    finally:
        shutil.rmtree(work, ignore_errors=True)


def generate_session(root: Path, width: int, height: int, frames: int, sequences: int = 4) -> tuple[Path, Path, Path]:
    """A session of smooth panning textures inside a circular FOV (mp4 + sidecar), 60 Hz NDI logs of a smooth
    marker motion, a pinhole camera.json and a handeye.json (3 specimens: train, val, test)."""
    import cv2

    from endocal import geometry
    from endocal.artifacts import header, write_json
    from endocal.camera import CameraModel, FovCircle
    from endocal.tracking.ndi_track import write_ndi_track_csv
    from endocal.tracking.stream import PoseStream
    from endocal.video import write_video

    root.mkdir(parents=True)
    rng = np.random.default_rng(0)
    fov = FovCircle(width / 2, height / 2, 0.48 * min(width, height))
    K = np.array([[0.6 * width, 0, width / 2], [0, 0.6 * width, height / 2], [0, 0, 1]])
    camera = CameraModel("pinhole", width, height, K, np.array([-0.2, 0.05, 0, 0, 0]), fov).save(root / "camera.json")
    doc = header("endo.handeye", 1)
    doc.update({"T_marker_camera": np.eye(4), "time_offset_s": 0.02})
    handeye = write_json(root / "handeye.json", doc)
    circle = fov.mask(width, height)
    lines = ["schema_version = 1", 'name = "bench"', "[split]", 'train = ["S1"]', 'val = ["S2"]', 'test = ["S3"]']
    for i in range(sequences):
        texture = cv2.GaussianBlur(rng.integers(0, 255, (height, 2 * width, 3), dtype=np.uint8), (0, 0), 4)
        images = []
        for f in range(frames):
            img = np.ascontiguousarray(np.roll(texture, 2 * f, axis=1)[:, :width])
            img[~circle] = 0
            images.append(img)
        times = 100.0 + np.arange(frames) / 30.0
        write_video(root / f"q{i}.mp4", images, 30.0, frame_times=times)
        t = np.arange(99.0, 101.0 + frames / 30.0, 1 / 60.0)
        T = geometry.from_rt(geometry.rotvec_to_matrix(np.stack([0.1 * np.sin(t), 0.05 * t, 0 * t], -1)),
                             np.stack([10 * t, np.sin(t), 0 * t], -1))
        n = len(t)
        stream = PoseStream("Endoscope", t, T, np.ones(n, bool), np.full(n, "OK", object), np.full(n, 0.1),
                            np.arange(n), {})
        write_ndi_track_csv(root / f"q{i}.csv", [stream])
        lines += ["[[sequence]]", f'id = "q{i}"', f'specimen = "S{min(i, 2) + 1}"', f'video = "q{i}.mp4"',
                  f'frame_times = "q{i}.frames.csv"', f'tracker = "q{i}.csv"', 'tool = "Endoscope"']
    (root / "session.toml").write_text("\n".join(lines) + "\n")
    return root / "session.toml", camera, handeye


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
