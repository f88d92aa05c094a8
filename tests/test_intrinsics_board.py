"""Board geometry, the analytic renderer and corner detection agree on where every corner is, and in which order."""

import cv2
import numpy as np
import pytest

from endocal.camera import CameraModel, FovCircle
from endocal.checkerboard import BoardSpec, Detection, _orient, detect_corners, select_views
from endocal.errors import EndoError
from endocal.geometry import from_rt
from endocal.sim.board_render import BoardRenderer, render_checkerboard

PINHOLE = CameraModel("pinhole", 640, 480, [[520, 0, 318.5], [0, 515, 243.0], [0, 0, 1]],
                      [-0.25, 0.08, 0.001, -0.0005, 0])
FISHEYE = CameraModel("fisheye", 640, 480, [[260, 0, 322.0], [0, 259, 238.5], [0, 0, 1]], [0.04, -0.01, 0.003, -0.0005],
                      FovCircle(322.0, 238.5, 235.0))
BOARD = BoardSpec(9, 6, 2.5)


def pose(tilt_x_deg, tilt_y_deg, roll_deg, distance_mm, board=BOARD):
    """T_camera_board looking at the board's centre from ``distance_mm``, tilted and rolled."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("xyz", [tilt_x_deg, tilt_y_deg, roll_deg], degrees=True).as_matrix()
    centre = board.object_points().mean(0)
    return from_rt(R, np.array([0.0, 0.0, distance_mm]) - R @ centre)


def truth(camera, T_camera_board, board=BOARD):
    obj = board.object_points()
    return camera.project(obj @ T_camera_board[:3, :3].T + T_camera_board[:3, 3])


def test_board_spec():
    b = BoardSpec.parse("9x6", 2.5)
    assert (b.cols, b.rows, b.square_mm, b.pattern_size) == (9, 6, 2.5, (9, 6))
    obj = b.object_points()
    assert obj.shape == (54, 3) and np.all(obj[:, 2] == 0)
    np.testing.assert_array_equal(obj[1], [2.5, 0, 0])
    np.testing.assert_array_equal(obj[9], [0, 2.5, 0])
    for bad in ("9-6", "nine", "1x6"):
        with pytest.raises(EndoError):
            BoardSpec.parse(bad, 2.5)


@pytest.mark.parametrize("camera", [PINHOLE, FISHEYE], ids=["pinhole", "fisheye"])
def test_detection_matches_projection_and_order(camera):
    renderer = BoardRenderer(camera, supersample=2)
    for roll in (0, 75, 200, 290):
        T = pose(20, -15, roll, 32 if camera.model == "pinhole" else 22)
        image = renderer.render(BOARD, T)
        corners = detect_corners(image, BOARD, camera.fov)
        assert corners is not None, roll
        err = np.linalg.norm(corners - truth(camera, T), axis=1)
        # Same order (a half-turn mix-up would give errors of hundreds of px), sub-pixel agreement and no bias: a
        # half-pixel convention slip between renderer and detector would show as a 0.5 px mean offset. (What is
        # left is the detector's own bias on curved, distorted edges: about 0.05 px towards the image centre.)
        assert err.max() < 0.6 and err.mean() < 0.15, (roll, err.max(), err.mean())
        assert np.linalg.norm((corners - truth(camera, T)).mean(0)) < 0.1


def test_classic_detector_is_reordered_like_sb():
    T = pose(10, 25, 120, 32)
    image = render_checkerboard(PINHOLE, BOARD, T, blur_sigma_px=0.6, noise_std=2.0, rng=np.random.default_rng(1))
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    found, corners = cv2.findChessboardCorners(gray, BOARD.pattern_size)
    assert found
    oriented = _orient(gray, corners.reshape(-1, 2), BOARD)
    assert np.linalg.norm(oriented - truth(PINHOLE, T), axis=1).max() < 1.0


def test_render_is_deterministic_and_noise_blur_behave():
    T = pose(15, 5, 30, 30)
    renderer = BoardRenderer(PINHOLE, supersample=2)
    a = renderer.render(BOARD, T, noise_std=3.0, rng=np.random.default_rng(5))
    b = renderer.render(BOARD, T, noise_std=3.0, rng=np.random.default_rng(5))
    clean = renderer.render(BOARD, T)
    blurred = renderer.render(BOARD, T, blur_sigma_px=2.0)
    assert a.shape == (480, 640, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)
    assert 2.0 < np.std(a.astype(float) - clean) < 4.0
    assert cv2.Laplacian(blurred[..., 0], cv2.CV_64F).var() < 0.5 * cv2.Laplacian(clean[..., 0], cv2.CV_64F).var()
    # Fisheye render: black outside the field of view, board-grey inside.
    fish = render_checkerboard(FISHEYE, BOARD, pose(0, 0, 0, 22), supersample=1)
    assert fish[0, 0].max() == 0 and fish[238, 322].max() > 0


def test_fov_rejects_corners_on_the_rim():
    T = pose(0, 0, 0, 32)
    image = render_checkerboard(PINHOLE, BOARD, T)
    assert detect_corners(image, BOARD) is not None
    assert detect_corners(image, BOARD, FovCircle(318.5, 243.0, 60.0)) is None
    assert detect_corners(image, BoardSpec(8, 6, 2.5)) is None


def test_select_views_drops_blur_and_duplicates_and_spreads():
    rng = np.random.default_rng(0)
    base = truth(PINHOLE, pose(0, 0, 0, 45)).astype(np.float32)
    detections = []
    for k in range(60):
        shift = np.array([(k % 10) * 25.0 - 110, (k // 10) * 20.0 - 50], np.float32)
        detections.append(Detection(k, k / 30, base + shift, 100.0 + rng.uniform(0, 5)))
    detections.append(Detection(61, 2.1, base + np.float32([-110, -50]) + 0.5, 50.0))  # duplicate of frame 0
    detections.append(Detection(62, 2.2, base + np.float32([200, 100]), 5.0))  # blurred
    chosen = select_views(detections, (640, 480), max_views=12, board=BOARD)
    assert chosen == select_views(detections, (640, 480), max_views=12, board=BOARD)
    assert len(chosen) == 12 and 61 not in chosen and 62 not in chosen
    centres = np.array([detections[i].corners.mean(0) for i in chosen])
    assert np.ptp(centres[:, 0]) > 150 and np.ptp(centres[:, 1]) > 60
    assert len(select_views(detections, (640, 480), max_views=100)) == 60


def test_hd_frames_are_searched_reduced_and_refined_at_full_resolution():
    camera = CameraModel("pinhole", 1920, 1080, [[1500, 0, 957.5], [0, 1500, 541.0], [0, 0, 1]], [-0.2, 0.05, 0, 0, 0])
    T = pose(25, -20, 35, 36)
    image = render_checkerboard(camera, BOARD, T, supersample=1, blur_sigma_px=1.0)
    corners = detect_corners(image, BOARD)
    assert corners is not None
    err = np.linalg.norm(corners - truth(camera, T), axis=1)
    assert err.mean() < 0.15 and err.max() < 0.5, (err.mean(), err.max())


def test_grid_residuals_follow_lenses_and_real_detections_but_catch_a_misplaced_corner():
    from pathlib import Path

    from endocal.checkerboard import GRID_TOLERANCE, grid_residuals

    # Exact projections through both lenses, tilted boards inside the FOV: a homography over two squares follows
    # the lens's bend to a small share of the tolerance.
    for camera, distance in ((PINHOLE, 32), (FISHEYE, 22)):
        for tilt in ((0, 0), (40, -30), (55, 45), (0, 65)):
            corners = truth(camera, pose(*tilt, 20, distance))
            assert grid_residuals(corners, BOARD.rows, BOARD.cols).max() < GRID_TOLERANCE / 3, (camera.model, tilt)
    # Real laparoscope detections (scikit-surgery's 14 x 10 board, tests/data): all well within it.
    files = sorted((Path(__file__).parent / "data" / "sksurgery_laparoscope_calibration" / "left").glob("*.txt"))
    assert len(files) == 9
    for path in files:
        real = np.loadtxt(path)
        residuals = grid_residuals(real, 10, 14)
        assert residuals.max() < 0.65 * GRID_TOLERANCE, path.name
        # One corner moved by a fifth of its square, as the detector misplaces one on blurred, small squares.
        moved = real.copy()
        spacing = np.linalg.norm(real[45] - real[46])
        moved[45] += 0.2 * spacing * np.array([0.6, 0.8])
        bad = grid_residuals(moved, 10, 14)
        assert bad.max() > GRID_TOLERANCE and np.unravel_index(bad.argmax(), bad.shape) == (3, 3), path.name


def test_a_detection_with_a_corner_off_the_grid_is_rejected(monkeypatch):
    T = pose(20, -15, 30, 32)
    image = BoardRenderer(PINHOLE, supersample=2).render(BOARD, T)
    assert detect_corners(image, BOARD) is not None
    refine = cv2.cornerSubPix

    def misplacing(gray, corners, *args):
        out = refine(gray, corners, *args)
        # A fifth of a square, as the detector misplaced one corner on about 2 % of the demo's recorded views.
        out[20] += 0.2 * np.linalg.norm(out[21] - out[20])
        return out

    monkeypatch.setattr(cv2, "cornerSubPix", misplacing)
    assert detect_corners(image, BOARD) is None
