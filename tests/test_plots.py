"""The pictures of calibration and evaluation: the data each one draws is checked against known truth, and every
file is written as a PNG."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_intrinsics_board import BOARD, PINHOLE, pose, truth

from endocal.checkerboard import Detection
from endocal.geometry import from_rt, invert, rotvec_to_matrix
from endocal.handeye import HandEyeResult
from endocal.handeye_plots import plot_handeye
from endocal.intrinsics import RecordingCalibration, calibrate_intrinsics
from endocal.intrinsics_plots import coverage_grid, plot_intrinsics, used_corners
from endocal.sync import CoarseOffset, speed_signals
from endocal.tracking.stream import PoseStream

PNG = b"\x89PNG\r\n\x1a\n"


def _rotation(t: np.ndarray) -> np.ndarray:
    """A marker orientation whose angular speed varies (brisk tilts with pauses)."""
    return rotvec_to_matrix(np.stack([0.6 * np.sin(2.1 * t) ** 3, 0.4 * np.sin(1.3 * t + 1), 0.2 * t], axis=1))


def test_speed_signals_coincide_at_the_true_offset_only(tmp_path: Path) -> None:
    offset = 0.085  # tracker time = capture time + offset
    t_tracker = np.arange(0.0, 12.0, 1 / 60)
    T_tracker_marker = from_rt(_rotation(t_tracker), np.zeros((len(t_tracker), 3)))
    n = len(t_tracker)
    stream = PoseStream("Endoscope", t_tracker, T_tracker_marker, np.ones(n, bool), np.array(["OK"] * n),
                        np.zeros(n), np.arange(n))
    frames = np.arange(1.0, 10.0, 1 / 30)
    T_marker_camera = from_rt(rotvec_to_matrix(np.array([0.3, -0.5, 0.2])), np.array([1.0, 2.0, 30.0]))
    T_tracker_board = from_rt(rotvec_to_matrix(np.array([0.0, 0.2, 1.0])), np.array([10.0, 0.0, 100.0]))
    T_camera_board = invert(from_rt(_rotation(frames + offset), np.zeros((len(frames), 3))) @ T_marker_camera) \
        @ T_tracker_board
    signals = speed_signals(frames, T_camera_board[:, :3, :3], stream, offset)
    ok = np.isfinite(signals.camera) & np.isfinite(signals.tracker)
    assert ok.sum() == len(frames) - 1
    scale = np.nanmax(signals.camera)
    assert np.max(np.abs(signals.camera - signals.tracker)[ok]) < 0.02 * scale  # interpolation error only
    assert np.nanmax(np.abs(signals.camera - signals.tracker_unshifted)) > 0.1 * scale

    lags = np.arange(-1.0, 1.0005, 0.001)
    correlation = np.exp(-((lags - offset) / 0.05) ** 2)
    result = HandEyeResult(T_marker_camera, T_tracker_board, None, "tsai", {}, [0, 1, 3],
                           [{"index": 2, "reason": "near-duplicate"}],
                           {"rotation_deg": [0.1, 0.2, 3.0, 0.1], "translation_mm": [0.1, 0.1, 2.0, 0.2],
                            "pairs": [0, 1, 2, 3], "reprojection_px": [0.3, 0.4], "reprojection_frames": [0, 1]},
                           offset, 0.002)
    plot_handeye(tmp_path / "handeye.png", result, CoarseOffset(offset, 1.0, lags, correlation, signals))
    plot_handeye(tmp_path / "poses.png", result)  # pose-file mode: residual panels only
    assert (tmp_path / "handeye.png").read_bytes()[:8] == PNG and (tmp_path / "poses.png").read_bytes()[:8] == PNG


@pytest.fixture(scope="module")
def calibration() -> RecordingCalibration:
    rng = np.random.default_rng(4)
    poses = [pose(tx, ty, roll, 40.0) for tx, ty, roll in
             [(-30, 0, 0), (30, 0, 10), (0, -30, 20), (0, 30, 30), (20, 20, 40), (-20, -20, 50), (25, -25, 60),
              (-25, 25, 70), (10, -5, 80), (-5, 15, 90)]]
    detections = [Detection(i, i / 30, (truth(PINHOLE, T) + rng.normal(0, 0.2, (BOARD.cols * BOARD.rows, 2)))
                            .astype(np.float32), 1.0) for i, T in enumerate(poses)]
    obj = BOARD.object_points()
    camera, report = calibrate_intrinsics([obj] * len(poses), [d.corners for d in detections], (640, 480),
                                          view_ids=[d.index for d in detections])
    return RecordingCalibration(camera, report, detections, list(range(len(poses))), len(poses))


def test_corner_residuals_are_the_reported_rms(calibration: RecordingCalibration, tmp_path: Path) -> None:
    points, residuals = used_corners(calibration, BOARD.object_points())
    assert len(points) == BOARD.cols * BOARD.rows * len(calibration.report.views)
    assert np.sqrt(np.mean(np.sum(residuals**2, axis=1))) == pytest.approx(calibration.report.rms_px, rel=1e-6)
    plot_intrinsics(tmp_path / "camera_report.png", calibration, BOARD.object_points())
    assert (tmp_path / "camera_report.png").read_bytes()[:8] == PNG


def test_coverage_counts_the_fov_cells_with_corners() -> None:
    left_half = np.stack(np.meshgrid(np.arange(2.0, 320, 4), np.arange(2.0, 480, 4)), axis=-1).reshape(-1, 2)
    counts, inside, share = coverage_grid(left_half, (640, 480), None, cells=16)
    assert inside.all() and counts.sum() == len(left_half) and share == pytest.approx(50.0)
    _, inside, share = coverage_grid(left_half, (640, 480), (320.0, 240.0, 150.0), cells=16)
    assert 0 < inside.sum() < 256 and share == pytest.approx(50.0)  # a centred circle: half its cells are left
