"""Hand-eye and clock-offset benchmark: prints the numbers of issue 3's acceptance list.

Run: ``python benchmarks/bench_handeye.py`` (about a minute on 2 cores; ``... cache`` runs only the
detection-cache timing). The data loaders and the simulated recording live in tests/_handeye_data.py, shared with
the tests.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from _handeye_data import (  # noqa: E402
    camodocal_poses,
    corrupt_pairs,
    pose_error,
    regression_poses,
    simulate_recording,
    viking_poses,
)


def run_cli(args: list[str]) -> subprocess.CompletedProcess:
    """``endo <args>`` in a subprocess (the installed console script's module)."""
    return subprocess.run([sys.executable, "-m", "cli.main", *args], cwd=REPO, capture_output=True, text=True)


def main() -> None:
    from endocal.handeye import AXXB_METHODS, HandEyeResult, solve_handeye, solve_method

    G, C, X_true = regression_poses()
    worst = max(np.abs(solve_method(m, G, C)[0] - X_true).max() for m in AXXB_METHODS)
    print(f"OpenCV regression_24871: worst |X - X_true| over {len(AXXB_METHODS)} AX=XB methods = {worst:.2e}")

    D, E, M, X_ref = viking_poses()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name, poses in (("A", D), ("B", E), ("C", M)):
            np.savetxt(tmp / f"{name}.txt", poses.reshape(-1, 16))
        proc = run_cli(["calib", "handeye", "--marker-poses", str(tmp / "A.txt"), "--board-poses", str(tmp / "B.txt"),
                        "--board-marker-poses", str(tmp / "C.txt"), "--out", str(tmp / "handeye.json")])
        if proc.returncode:
            raise SystemExit(proc.stdout + proc.stderr)
        viking = HandEyeResult.load(tmp / "handeye.json")
    rot, trans = pose_error(viking.T_marker_camera, X_ref)
    print(f"Viking (CLI, method {viking.method}): {rot:.3f} deg, {trans:.3f} mm from the peer's saved hand-eye")

    clean = solve_handeye(D, E, T_tracker_boardmarker=M)
    for angle_deg, shift_mm in (((10, 30), (20, 60)), ((2, 5), (2, 5)), ((0.5, 1), (0.5, 1))):
        shifts = []
        for seed in range(10):
            D2, E2, M2 = corrupt_pairs(D, E, M, 0.1, seed, angle_deg, shift_mm)
            bad = solve_handeye(D2, E2, T_tracker_boardmarker=M2)
            shifts.append(pose_error(bad.T_marker_camera, clean.T_marker_camera))
        print(f"Viking + 10% pairs corrupted by {angle_deg} deg / {shift_mm} mm, 10 seeds: worst shift "
              f"{max(s[0] for s in shifts):.3f} deg, {max(s[1] for s in shifts):.3f} mm")

    T1, T2 = camodocal_poses()
    cam = solve_handeye(T1, T2)
    print(f"camodocal: flagged {[(f['index'], f['reason'][:40]) for f in cam.flagged if 'index' in f]}")

    for seed, offset in enumerate((-0.163, 0.037, 0.188)):
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            truth = simulate_recording(Path(tmp), offset, duration_s=10.0, seed=seed)
            proc = run_cli(["calib", "handeye", str(truth["video"]), "--tracker", str(truth["tracker"]),
                            "--tool", "Endoscope", "--camera", str(truth["camera"]), "--board", "9x6",
                            "--square", "2.5", "--frame-times", str(truth["frame_times"]),
                            "--out", str(Path(tmp) / "handeye.json")])
            if proc.returncode:
                raise SystemExit(proc.stdout + proc.stderr)
            sim = HandEyeResult.load(Path(tmp) / "handeye.json")
            rot, trans = pose_error(sim.T_marker_camera, truth["T_marker_camera"])
            print(f"simulated offset {offset * 1e3:+.0f} ms: estimated {sim.time_offset_s * 1e3:+.2f} "
                  f"± {sim.time_offset_std_s * 1e3:.2f} ms (error {(sim.time_offset_s - offset) * 1e3:+.2f} ms), "
                  f"hand-eye error {rot:.3f} deg / {trans:.3f} mm  [{time.perf_counter() - start:.0f} s]")

    with tempfile.TemporaryDirectory() as tmp:
        peer_recording(Path(tmp))
    with tempfile.TemporaryDirectory() as tmp:
        cache_timing(Path(tmp))


def cache_timing(folder: Path, seed: int = 3) -> None:
    """``endo calib handeye`` after ``endo calib intrinsics`` on the same video: with the detection cache that
    intrinsics left beside camera.json, and with ``--no-cache``, side by side."""
    from endocal.checkerboard import BoardSpec
    from endocal.handeye import HandEyeResult
    from endocal.sim.calibration import random_hand_eye, simulate_calibration
    from endocal.sim.presets import make_camera

    rng = np.random.default_rng(seed)
    camera = make_camera("pinhole", 256, rng)
    simulate_calibration(folder, camera, random_hand_eye(rng), 0.05, BoardSpec.parse("9x6", 2.5), seed=seed,
                         duration_s=12.0)
    video, times = str(folder / "calib.mp4"), str(folder / "calib.frames.csv")
    camera_json = str(folder / "camera.json")
    start = time.perf_counter()
    proc = run_cli(["calib", "intrinsics", video, "--frame-times", times, "--board", "9x6", "--square", "2.5",
                    "--out", camera_json])
    if proc.returncode:
        raise SystemExit(proc.stdout + proc.stderr)
    intrinsics_s = time.perf_counter() - start
    timings, results = {}, {}
    for name, extra in (("without cache", ["--no-cache"]), ("with cache", [])):
        out = folder / f"handeye_{len(timings)}.json"
        start = time.perf_counter()
        proc = run_cli(["calib", "handeye", video, "--frame-times", times, "--tracker", str(folder / "tracker.csv"),
                        "--camera", camera_json, "--out", str(out), *extra])
        if proc.returncode:
            raise SystemExit(proc.stdout + proc.stderr)
        timings[name] = time.perf_counter() - start
        results[name] = HandEyeResult.load(out).T_marker_camera
    same = np.array_equal(results["without cache"], results["with cache"])
    print(f"hand-eye after intrinsics ({intrinsics_s:.0f} s) on a 12 s 256 px video: without cache "
          f"{timings['without cache']:.1f} s, with cache {timings['with cache']:.1f} s "
          f"({timings['without cache'] / timings['with cache']:.1f}x), same result: {same}")


def peer_recording(folder: Path, offset_s: float = 0.121, seed: int = 1) -> None:
    """The same CLI on ``endocal.sim.calibration`` output: blur, FOV circle, dropouts, timestamp jitter."""
    from endocal.checkerboard import BoardSpec
    from endocal.handeye import HandEyeResult
    from endocal.sim.calibration import random_hand_eye, simulate_calibration
    from endocal.sim.presets import make_camera

    rng = np.random.default_rng(seed)
    camera = make_camera("pinhole", 256, rng)
    T_marker_camera = random_hand_eye(rng)
    camera.save(folder / "camera.json")
    start = time.perf_counter()
    simulate_calibration(folder, camera, T_marker_camera, offset_s, BoardSpec.parse("9x6", 2.5), seed=seed,
                         duration_s=12.0)
    proc = run_cli(["calib", "handeye", str(folder / "calib.mp4"), "--tracker", str(folder / "tracker.csv"),
                    "--camera", str(folder / "camera.json"), "--frame-times", str(folder / "calib.frames.csv"),
                    "--board", "9x6", "--square", "2.5", "--out", str(folder / "handeye.json")])
    if proc.returncode:
        raise SystemExit(proc.stdout + proc.stderr)
    result = HandEyeResult.load(folder / "handeye.json")
    rot, trans = pose_error(result.T_marker_camera, T_marker_camera)
    print(f"endocal.sim.calibration recording (offset {offset_s * 1e3:+.0f} ms): offset error "
          f"{(result.time_offset_s - offset_s) * 1e3:+.2f} ± {result.time_offset_std_s * 1e3:.2f} ms, hand-eye error "
          f"{rot:.3f} deg / {trans:.3f} mm  [{time.perf_counter() - start:.0f} s]")


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("part", nargs="?", choices=["cache"], help="cache: only the detection-cache timing")
    if parser.parse_args().part == "cache":
        with tempfile.TemporaryDirectory() as tmp:
            cache_timing(Path(tmp))
    else:
        main()
