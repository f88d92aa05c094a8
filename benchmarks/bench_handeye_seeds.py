"""Hand-eye accuracy of ``endo simulate --preset demo`` against the seed (issue 15's "over 10 seeds" figure).

Run: ``python benchmarks/bench_handeye_seeds.py [--seeds 0-9] [--preset demo]`` (about 3-6 minutes a seed on
2 cores). Per seed it writes only the preset's calibration recording (``simulate_session_calibration``: the very
recording a whole session holds, without its sequences), runs ``endo calib intrinsics`` then ``endo calib
handeye`` on it (the CLI, hand-eye reading intrinsics' corner cache) and prints the rotation, translation and
clock-offset errors against the truth; then the median and worst over the seeds.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def parse_seeds(text: str) -> list[int]:
    """``0-9`` or ``0,3,7`` (or a mix: ``0-3,7``) as a list of seeds."""
    seeds: list[int] = []
    for part in text.split(","):
        first, _, last = part.partition("-")
        seeds += list(range(int(first), int(last or first) + 1))
    return seeds


def run_cli(args: list[str]) -> None:
    """``endo <args>`` in a subprocess; exits with its output if it fails."""
    proc = subprocess.run([sys.executable, "-m", "cli.main", *args], cwd=REPO, capture_output=True, text=True)
    if proc.returncode:
        raise SystemExit(proc.stdout + proc.stderr)


def one_seed(folder: Path, preset: str, seed: int) -> dict[str, float]:
    """Errors of intrinsics -> hand-eye on ``preset``'s calibration recording of ``seed``: rotation (deg),
    translation (mm), offset (ms) and the principal-point error (px) behind the rotation (docs/tuning.md)."""
    from endocal import geometry
    from endocal.camera import CameraModel
    from endocal.handeye import HandEyeResult
    from endocal.sim.session import simulate_session_calibration

    start = time.perf_counter()
    truth = simulate_session_calibration(folder, preset, seed=seed)
    video, times, camera_json = folder / "calib.mp4", folder / "calib.frames.csv", folder / "camera.json"
    board = truth["board"]
    run_cli(["calib", "intrinsics", str(video), "--frame-times", str(times), "--board",
             f"{board['cols']}x{board['rows']}", "--square", str(board["square_mm"]), "--out", str(camera_json)])
    run_cli(["calib", "handeye", str(video), "--frame-times", str(times), "--tracker", str(folder / "tracker.csv"),
             "--camera", str(camera_json), "--out", str(folder / "handeye.json")])
    result = HandEyeResult.load(folder / "handeye.json")
    camera, true_camera = CameraModel.load(camera_json), CameraModel.from_dict(truth["camera"])
    T_true = truth["T_marker_camera"]
    return {
        "rotation_deg": float(np.degrees(geometry.geodesic_angle(result.T_marker_camera, T_true))),
        "translation_mm": float(np.linalg.norm(result.T_marker_camera[:3, 3] - T_true[:3, 3])),
        "offset_ms": 1e3 * (result.time_offset_s - truth["time_offset_s"]),
        "principal_px": float(np.hypot(camera.cx - true_camera.cx, camera.cy - true_camera.cy)),
        "focal_px": true_camera.fx,
        "seconds": time.perf_counter() - start,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0-9")
    parser.add_argument("--preset", default="demo")
    args = parser.parse_args()
    rows = []
    for seed in parse_seeds(args.seeds):
        with tempfile.TemporaryDirectory(prefix=f"handeye-seed{seed}-") as tmp:
            row = one_seed(Path(tmp), args.preset, seed)
        rows.append(row)
        print(f"{args.preset} seed {seed}: rotation {row['rotation_deg']:.3f} deg, translation "
              f"{row['translation_mm']:.3f} mm, offset {row['offset_ms']:+.2f} ms, principal point off "
              f"{row['principal_px']:.2f} px (f = {row['focal_px']:.0f} px)  [{row['seconds']:.0f} s]", flush=True)
    for key, unit in (("rotation_deg", "deg"), ("translation_mm", "mm"), ("offset_ms", "ms")):
        values = np.abs([r[key] for r in rows])
        print(f"{len(rows)} seeds, |{key.split('_')[0]} error|: median {np.median(values):.3f} {unit}, worst "
              f"{values.max():.3f} {unit}")


if __name__ == "__main__":
    main()
