"""Hand-eye test data shared by the tests and benchmarks/bench_handeye.py: the recorded pose sets in tests/data
(SciKit-Surgery Viking, OpenCV regression 24871, camodocal UR5), pose errors, pair corruption and the simulated
calibration recording (video, frame times, NDI Track log, camera.json) of the end-to-end test."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from endocal import geometry

DATA = Path(__file__).resolve().parent / "data"
VIKING = DATA / "sksurgery_viking_handeye_18_36_09"
REGRESSION = DATA / "opencv_handeye_regression_24871" / "regression_24871.json"
CAMODOCAL = DATA / "camodocal_example_ur5_artag" / "transform_pairs.txt"

# Ground truth of the simulated recording: camera 150 mm in front of the marker, slightly rotated.
SIM_T_MARKER_CAMERA = geometry.from_rt(geometry.rotvec_to_matrix(np.array([0.3, -0.2, 0.9])),
                                       np.array([12.0, -25.0, 150.0]))
SIM_T_TRACKER_BOARD = geometry.from_rt(geometry.rotvec_to_matrix(np.array([2.0, 0.4, -0.3])),
                                       np.array([-60.0, 40.0, -1400.0]))


def viking_poses() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(T_tracker_marker, T_camera_board, T_tracker_boardmarker, reference T_marker_camera) of the Viking data.

    The saved ``calib.left.handeye.txt`` maps marker to camera (``T_camera_marker``), so the reference is its inverse.
    """
    def load(name: str) -> np.ndarray:
        return np.stack([np.loadtxt(VIKING / f"calib.{name}.{i}.txt") for i in range(10)])

    reference = np.linalg.inv(np.loadtxt(VIKING / "calib.left.handeye.txt"))
    return load("device_tracking"), load("left.extrinsics"), load("calib_obj_tracking"), reference


def regression_poses() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(gripper2base, target2cam, true cam2gripper) of OpenCV's regression_24871 case."""
    doc = json.loads(REGRESSION.read_text())
    G = geometry.from_rt(np.array(doc["R_gripper2base"]), np.array(doc["t_gripper2base"]).reshape(-1, 3))
    C = geometry.from_rt(np.array(doc["R_target2cam"]), np.array(doc["t_target2cam"]).reshape(-1, 3))
    return G, C, np.array(doc["T_cam2gripper_true"])


def camodocal_poses() -> tuple[np.ndarray, np.ndarray]:
    """(T_base_ee, T_camera_tag) of the camodocal example, converted to mm (the robot is the 'tracker')."""
    rows = {}
    for line in CAMODOCAL.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, *values = line.split()
            rows[name] = np.concatenate([np.array(values, float), [0, 0, 0, 1]]).reshape(4, 4)
    n = len(rows) // 2
    T1 = np.stack([rows[f"T1_{i}"] for i in range(n)])
    T2 = np.stack([rows[f"T2_{i}"] for i in range(n)])
    T1[:, :3, 3] *= 1000.0
    T2[:, :3, 3] *= 1000.0
    return T1, geometry.invert(T2)


def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(rotation deg, translation mm) between two transforms."""
    return float(np.degrees(geometry.geodesic_angle(T_a, T_b))), float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))


def corrupt_pairs(T_tracker_marker: np.ndarray, T_camera_board: np.ndarray, T_tracker_boardmarker: np.ndarray,
                  fraction: float, seed: int = 0, angle_deg: tuple[float, float] = (10, 30),
                  shift_mm: tuple[float, float] = (20, 60)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Append ``fraction`` x N corrupted pairs: a real pair whose board pose is perturbed by ``angle_deg`` (range)
    about a random axis and ``shift_mm`` (range) in a random direction."""
    rng = np.random.default_rng(seed)
    n_bad = max(1, int(round(fraction * T_tracker_marker.shape[0])))
    pick = rng.choice(T_tracker_marker.shape[0], n_bad, replace=False)
    axis = rng.normal(size=(n_bad, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = np.radians(rng.uniform(*angle_deg, n_bad))
    shift = rng.normal(size=(n_bad, 3))
    shift *= rng.uniform(*shift_mm, (n_bad, 1)) / np.linalg.norm(shift, axis=1, keepdims=True)
    bad = geometry.from_rt(geometry.rotvec_to_matrix(axis * angle[:, None]), shift) @ T_camera_board[pick]
    return (np.concatenate([T_tracker_marker, T_tracker_marker[pick]]), np.concatenate([T_camera_board, bad]),
            np.concatenate([T_tracker_boardmarker, T_tracker_boardmarker[pick]]))


def _T_board_camera(tau: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """Brisk calibration wiggle: the camera looks at the board centre from a moving direction and rolls."""
    az = np.radians(22 * np.sin(2 * np.pi * 0.53 * tau) + 8 * np.sin(2 * np.pi * 1.31 * tau + 0.5))
    el = np.radians(18 * np.sin(2 * np.pi * 0.41 * tau + 1.0) + 7 * np.sin(2 * np.pi * 1.07 * tau))
    roll = np.radians(25 * np.sin(2 * np.pi * 0.37 * tau + 2.0) + 10 * np.sin(2 * np.pi * 0.97 * tau))
    r = radius * (1 + 0.1 * np.sin(2 * np.pi * 0.29 * tau))
    direction = np.stack([np.sin(az) * np.cos(el), np.sin(el), -np.cos(az) * np.cos(el)], 1)
    position = centre + r[:, None] * direction
    z = -direction
    x = np.cross(np.array([0.0, 1.0, 0.0]), z)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=2)
    R = R @ geometry.rotvec_to_matrix(np.stack([np.zeros_like(roll), np.zeros_like(roll), roll], 1))
    return geometry.from_rt(R, position)


def simulate_recording(folder: Path, offset_s: float, duration_s: float = 15.0, size: int = 320, fps: float = 30.0,
                       tracker_hz: float = 60.0, pos_noise_mm: float = 0.25, rot_noise_deg: float = 0.2,
                       seed: int = 0) -> dict:
    """Write a checkerboard calibration recording: calib.mp4 + calib.frames.csv, tracker.csv, camera.json.

    Clock model (docs/design.md): video frames at capture times 1.7e9 + i / fps; the 60 Hz tracker log on its own clock,
    tracker time = capture time + ``offset_s``. Marker poses get Gaussian noise (``pos_noise_mm`` per axis,
    ``rot_noise_deg`` per axis). Returns the truth (offset, T_marker_camera, T_tracker_board) and the paths.
    """
    from endocal.camera import CameraModel
    from endocal.checkerboard import BoardSpec
    from endocal.sim.board_render import BoardRenderer
    from endocal.tracking.ndi_track import write_ndi_track_csv
    from endocal.tracking.stream import PoseStream
    from endocal.video import write_video

    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    focal = 0.9375 * size  # the 9x6 board at 45 mm fills about 40% of the width
    camera = CameraModel("pinhole", size, size, np.array([[focal, 0, size / 2], [0, focal, size / 2], [0, 0, 1]]),
                         np.array([-0.05, 0.01, 0, 0, 0]))
    camera.save(folder / "camera.json")
    board = BoardSpec.parse("9x6", 2.5)
    centre = board.object_points().mean(0)
    capture_start = 1.7e9  # epoch-like capture clock, as real capture programs write
    tau_video = np.arange(int(duration_s * fps)) / fps
    T_camera_board = geometry.invert(_T_board_camera(tau_video, centre, 45.0))
    renderer = BoardRenderer(camera, supersample=2)
    frames = (renderer.render(board, T, noise_std=2.0, rng=rng) for T in T_camera_board)
    write_video(folder / "calib.mp4", frames, fps, frame_times=capture_start + tau_video)
    t_tracker = np.arange(capture_start + offset_s - 1.0, capture_start + offset_s + duration_s + 1.0,
                          1.0 / tracker_hz)
    tau = t_tracker - offset_s - capture_start
    T_tracker_marker = SIM_T_TRACKER_BOARD @ _T_board_camera(tau, centre, 45.0) @ geometry.invert(SIM_T_MARKER_CAMERA)
    noise = geometry.pose6d_to_matrix(np.concatenate([rng.normal(0, np.radians(rot_noise_deg), (tau.size, 3)),
                                                      rng.normal(0, pos_noise_mm, (tau.size, 3))], 1))
    T_tracker_marker = T_tracker_marker @ noise
    n = tau.size
    stream = PoseStream("Endoscope", t_tracker, T_tracker_marker, np.ones(n, bool), np.array(["OK"] * n, object),
                        np.full(n, 0.2), np.round(t_tracker * tracker_hz).astype(np.int64), {})
    write_ndi_track_csv(folder / "tracker.csv", [stream])
    return {"offset_s": offset_s, "T_marker_camera": SIM_T_MARKER_CAMERA, "T_tracker_board": SIM_T_TRACKER_BOARD,
            "video": folder / "calib.mp4", "frame_times": folder / "calib.frames.csv",
            "tracker": folder / "tracker.csv", "camera": folder / "camera.json"}
