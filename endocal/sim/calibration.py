"""A simulated calibration recording: a board (checkerboard or ChArUco) fixed in tracker space, filmed by the tracked
endoscope.

The endoscope wiggles over the board (``endocal.sim.motion.board_motion``: distance, tilt about varied axes, roll,
optionally the board swept across the whole field of view) while the tracker logs the marker on its own clock.
Frames are rendered exactly through the lens by ``endocal.sim.board_render.BoardRenderer``, so corner positions, the
camera poses and the hand-eye transform are all known.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from endocal import geometry
from endocal.camera import CameraModel
from endocal.charuco import CharucoSpec
from endocal.checkerboard import BoardSpec
from endocal.errors import EndoError
from endocal.sim.motion import BoardMotion, board_motion, image_motion_px
from endocal.sim.tracker import TOOL_NAME, file_time, simulate_tracker, tracked_at

CAPTURE_EPOCH_S = 1.7e9
CHARUCO_SQUARE_PX = 24.0
ProgressFn = Callable[[str, int, int], None]


def frame_count(duration_s: float, fps: float) -> int:
    """Frames of a calibration video of ``duration_s`` at ``fps``: one at 0 and every full frame period after."""
    return int(np.floor(duration_s * fps)) + 1


def board_distance_range(camera: CameraModel, board: BoardSpec | CharucoSpec,
                         min_square_px: float = 9.0) -> tuple[float, float]:
    """Distances (mm): a checkerboard fits well inside the FOV and a square spans ``min_square_px``; a ChArUco
    board, held close as its partial views allow, has squares of ``CHARUCO_SQUARE_PX`` to twice that, so that its
    markers can be read."""
    fov_radius = camera.fov.radius if camera.fov is not None else 0.5 * min(camera.width, camera.height)
    cx = camera.fov.cx if camera.fov is not None else camera.cx
    cy = camera.fov.cy if camera.fov is not None else camera.cy
    edge = camera.unproject(np.array([[cx + 0.8 * fov_radius, cy]]))[0]
    half_angle = np.arctan2(np.hypot(edge[0], edge[1]), edge[2])
    focal = 0.5 * (camera.fx + camera.fy)
    if isinstance(board, CharucoSpec):
        far = focal * board.square_mm / CHARUCO_SQUARE_PX
        return float(0.5 * far), float(far)
    half_diagonal = 0.5 * np.hypot(board.cols + 1, board.rows + 1) * board.square_mm
    near = half_diagonal / np.tan(min(half_angle, np.deg2rad(60.0))) * 1.1
    far = focal * board.square_mm / min_square_px
    return float(near), float(max(far, 1.5 * near))


def board_sweep(camera: CameraModel, board: BoardSpec, rim: float = 0.92) -> tuple[float, float]:
    """``(half_angle_rad, board_radius_mm)`` for ``board_motion``'s sweep: the ray angle at ``rim`` of the FOV
    radius and the radius of the checkerboard's outer ring of squares, which must stay in view."""
    fov = camera.fov
    cx, cy, radius = (fov.cx, fov.cy, fov.radius) if fov is not None else (
        camera.cx, camera.cy, 0.5 * min(camera.width, camera.height))
    edge = camera.unproject(np.array([[cx + rim * radius, cy]]))[0]
    return float(np.arctan2(np.hypot(edge[0], edge[1]), edge[2])), float(
        0.5 * np.hypot(board.cols + 1, board.rows + 1) * board.square_mm)


def _wiggle(rng: np.random.Generator, camera: CameraModel, board: BoardSpec | CharucoSpec, duration_s: float,
            sweep: bool) -> BoardMotion:
    """The calibration wiggle over ``board``; ChArUco views held close fill the FOV anyway, a whole checkerboard is
    swept there with ``sweep``."""
    corners = board.object_points()
    fov_sweep = board_sweep(camera, board) if sweep and not isinstance(board, CharucoSpec) else None
    return board_motion(rng, duration_s, corners.mean(0), np.ptp(corners[:, :2], axis=0),
                        board_distance_range(camera, board), sweep=fov_sweep)


def simulate_calibration(out_dir: str | os.PathLike, camera: CameraModel, T_marker_camera: np.ndarray,
                         time_offset_s: float, board: BoardSpec | CharucoSpec, seed: int | np.random.SeedSequence = 0,
                         noise: bool = True, duration_s: float = 24.0, fps: float = 30.0, tracker_hz: float = 60.0,
                         *, T_tracker_board: np.ndarray | None = None, capture_start_s: float | None = None,
                         dropout_interval_s: float = 12.0, supersample: int = 2, sweep: bool = False,
                         progress: ProgressFn | None = None) -> dict[str, Any]:
    """Write a board calibration recording into ``out_dir`` and return its exact truth.

    Files: ``calib.mp4`` (BGR video of the board through ``camera``), ``calib.frames.csv`` (capture-clock frame
    times) and ``tracker.csv`` (NDI Track CSV of tool ``Endoscope`` on the tracker clock, tracker time = capture
    time + ``time_offset_s``). The truth dict holds ``camera``, ``T_marker_camera``, ``time_offset_s``,
    ``T_tracker_board``, ``board``, ``frame_times_s`` (N,), ``T_tracker_camera`` (N, 4, 4), ``tracked`` (N,) and
    ``T_board_camera`` (N, 4, 4). With ``sweep`` a checkerboard is also swept over the whole FOV
    (``board_sweep``), so that its corners reach the rim; on small images (under ~256 px) that costs many
    detections, since the whole board must stay inside the circle. Deterministic for a given seed on a given machine.
    """
    from endocal.sim.board_render import BoardRenderer
    from endocal.tracking.ndi_track import write_ndi_track_csv
    from endocal.video import write_video

    if not duration_s > 1.0 or not fps > 0 or not tracker_hz > 0:
        raise EndoError(f"calibration needs duration > 1 s and positive rates (got {duration_s} s, {fps} fps, "
                        f"{tracker_hz} Hz)")
    if not geometry.is_rigid(np.asarray(T_marker_camera, dtype=np.float64)):
        raise EndoError("T_marker_camera must be a rigid 4x4 transform")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    seq = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    rng_motion, rng_tracker, rng_render, rng_place = (np.random.default_rng(s) for s in seq.spawn(4))
    if T_tracker_board is None:
        T_tracker_board = random_placement(rng_place)
    if capture_start_s is None:
        capture_start_s = CAPTURE_EPOCH_S + float(rng_place.uniform(0, 1e7))
    centre = board.object_points().mean(0)
    motion = _wiggle(rng_motion, camera, board, duration_s, sweep)
    n = frame_count(duration_s, fps)
    rel = np.arange(n) / fps
    if noise:
        rel = rel + rng_render.normal(0.0, 5e-4, n)
    frame_times = file_time(capture_start_s + rel, 9)

    def pose(capture_times: np.ndarray) -> np.ndarray:
        return T_tracker_board @ motion.pose(np.asarray(capture_times) - capture_start_s)

    T_board_camera = motion.pose(frame_times - capture_start_s)
    stream = simulate_tracker(pose, frame_times[0], frame_times[-1], T_marker_camera, time_offset_s, rng_tracker,
                              noise, dropout_interval_s=dropout_interval_s, rate_hz=tracker_hz)
    renderer = BoardRenderer(camera, supersample)
    exposure_s = 0.5 / fps

    def frames():
        for i in range(n):
            T_camera_board = geometry.invert(T_board_camera[i])
            distance = float(np.linalg.norm(T_board_camera[i, :3, 3] - centre))
            before, after = motion.pose(np.array([rel[i] - exposure_s / 2, rel[i] + exposure_s / 2]))
            du, dv = image_motion_px(camera.K, before, after, distance)
            # The lamp is at the camera: the board dims with distance, partly undone by the auto-exposure.
            gain = float(np.clip((0.5 * sum(board_distance_range(camera, board)) / distance) ** 0.7, 0.55, 1.15))
            image = renderer.render(board, T_camera_board, blur_sigma_px=0.45 + 0.35 * float(np.hypot(du, dv)),
                                    noise_std=2.0 if noise else 0.0, rng=rng_render, gain=gain)
            if progress is not None:
                progress("calibration", i + 1, n)
            yield image

    write_video(out_dir / "calib.mp4", frames(), fps, frame_times)
    write_ndi_track_csv(out_dir / "tracker.csv", [stream], with_time=True, rate_hz=tracker_hz)
    T_tracker_camera = T_tracker_board @ T_board_camera
    return {
        "camera": camera.to_dict(),
        "T_marker_camera": np.asarray(T_marker_camera, dtype=np.float64),
        "time_offset_s": float(time_offset_s),
        "T_tracker_board": np.asarray(T_tracker_board, dtype=np.float64),
        "board": board.to_dict(),
        "tool": TOOL_NAME,
        "frame_times_s": frame_times,
        "T_tracker_camera": T_tracker_camera,
        "T_board_camera": T_board_camera,
        "tracked": tracked_at(stream, frame_times + time_offset_s),
    }


def random_placement(rng: np.random.Generator) -> np.ndarray:
    """A random pose in a Polaris measurement volume (about 0.9-1.5 m in front of the sensor, any orientation)."""
    rotvec = rng.normal(size=3)
    rotvec *= rng.uniform(0, np.pi) / np.linalg.norm(rotvec)
    t = np.array([rng.uniform(-150, 150), rng.uniform(-150, 150), rng.uniform(-1500, -900)])
    return geometry.from_rt(geometry.rotvec_to_matrix(rotvec), t)


def random_hand_eye(rng: np.random.Generator) -> np.ndarray:
    """A realistic ``T_marker_camera``: the marker 150-300 mm back along the shaft, 10-30 mm off axis, tilted a few
    degrees (the camera's z axis is the shaft)."""
    length = rng.uniform(150, 300)
    side = rng.uniform(10, 30) * np.array([np.cos(a := rng.uniform(0, 2 * np.pi)), np.sin(a)])
    axis = rng.normal(size=3)
    rotvec = axis / np.linalg.norm(axis) * np.deg2rad(rng.uniform(3, 12))
    T_camera_marker = geometry.from_rt(geometry.rotvec_to_matrix(rotvec), np.array([side[0], side[1], -length]))
    return geometry.invert(T_camera_marker)
