"""ChArUco boards: the definition, the analytic renderer against OpenCV's own board image, detection of partial
views through a fisheye lens against the exact projection, FOV coverage, and one board definition across commands."""

import cv2
import numpy as np
import pytest
from test_intrinsics_board import FISHEYE, PINHOLE, pose

from endocal.boards import board_dict, board_from_dict, camera_board, parse_board, resolve_board
from endocal.camera import FovCircle
from endocal.charuco import CharucoSpec
from endocal.checkerboard import BoardSpec, Detection, select_views
from endocal.coverage import fov_coverage
from endocal.errors import EndoError
from endocal.sim.board_render import BoardRenderer, charuco_pattern

CHARUCO = CharucoSpec.parse("charuco:11x8:3.0:2.2:DICT_5X5_100")


def test_parse_and_round_trip():
    assert (CHARUCO.squares_x, CHARUCO.squares_y, CHARUCO.square_mm, CHARUCO.marker_mm) == (11, 8, 3.0, 2.2)
    assert CHARUCO.n_corners == 70 and CHARUCO.text == "charuco:11x8:3:2.2:DICT_5X5_100"
    np.testing.assert_allclose(CHARUCO.object_points([0, 1, 10]), [[3, 3, 0], [6, 3, 0], [3, 6, 0]])
    # The layout is OpenCV's: the same corner positions as cv2.aruco.CharucoBoard.
    cv_board = cv2.aruco.CharucoBoard((11, 8), 3.0, 2.2, cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_100))
    np.testing.assert_allclose(CHARUCO.object_points(), cv_board.getChessboardCorners(), atol=1e-5)
    for board in (CHARUCO, BoardSpec(9, 6, 2.5)):
        assert board_from_dict(board_dict(board)) == board
    assert board_from_dict({"cols": 9, "rows": 6, "square_mm": 2.5}) == BoardSpec(9, 6, 2.5)
    assert parse_board("9x6", 2.5) == BoardSpec(9, 6, 2.5)
    assert parse_board(CHARUCO.text) == CHARUCO == parse_board(CHARUCO.text, 3.0)
    # Its text keeps every digit: with :g a 2.1234567 mm board read back as another board, 2.12346 mm.
    fine = CharucoSpec(11, 8, 2.1234567, 1.5, "DICT_5X5_100")
    assert fine.text == "charuco:11x8:2.1234567:1.5:DICT_5X5_100"
    assert parse_board(fine.text) == fine == parse_board(fine.text, 2.1234567)
    for bad, square in (("9x6", None), (CHARUCO.text, 2.5), ("charuco:11x8:3.0:3.5:DICT_5X5_100", None),
                        ("charuco:11x8:3.0:2.2:DICT_NOPE", None), ("charuco:20x20:3.0:2.2:DICT_4X4_50", None),
                        ("charuco:11x8:3.0", None)):
        with pytest.raises(EndoError):
            parse_board(bad, square)


@pytest.mark.parametrize("text", ["charuco:11x8:3.0:2.2:DICT_5X5_100", "charuco:11x8:3.0:2.2:DICT_5X5_100:legacy",
                                  "charuco:10x7:3.0:2.2:DICT_4X4_50:legacy"])
def test_rendered_pattern_is_opencvs_board_image(text):
    """The renderer's texture against ``CharucoBoard.generateImage`` at 60 px per square: equal but for the
    pixels OpenCV rounds at marker-cell edges (OpenCV's legacy layout too: an even number of rows starts white)."""
    board = CharucoSpec.parse(text)
    nx, ny, ppm = board.squares_x, board.squares_y, 60
    v, u = np.mgrid[0:ny * ppm, 0:nx * ppm]
    black, on_board = charuco_pattern(board, ((u + 0.5) * 3.0 / ppm).astype(np.float32),
                                      ((v + 0.5) * 3.0 / ppm).astype(np.float32))
    cv_board = cv2.aruco.CharucoBoard((nx, ny), 3.0, 2.2,
                                      cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary)))
    cv_board.setLegacyPattern(board.legacy)
    reference = cv_board.generateImage((nx * ppm, ny * ppm), marginSize=0, borderBits=1) < 128
    assert on_board.all()
    assert np.mean(reference != black) < 0.03
    assert board_from_dict(board_dict(board)) == board == parse_board(board.text)


def test_legacy_board_is_detected_only_as_legacy():
    """A board printed in OpenCV's pre-4.6 layout with 8 rows has its black and white squares swapped: read as the
    current layout it is not found at all."""
    legacy = CharucoSpec.parse("charuco:11x8:3.0:2.2:DICT_5X5_100:LEGACY")
    assert legacy.legacy and legacy.text.endswith(":legacy") and legacy != CHARUCO
    T = pose(15, -10, 30, 30.0, board=legacy)
    image = BoardRenderer(PINHOLE, supersample=2).render(legacy, T)
    ids, corners = legacy.detect(image)
    assert len(ids) > 50
    truth = PINHOLE.project(legacy.object_points(ids) @ T[:3, :3].T + T[:3, 3])
    assert np.linalg.norm(corners - truth, axis=1).max() < 0.5
    assert CHARUCO.detect(image) is None


@pytest.mark.parametrize("camera", [PINHOLE, FISHEYE], ids=["pinhole", "fisheye"])
def test_partial_views_detect_identified_corners_where_they_project(camera):
    renderer = BoardRenderer(camera, supersample=2)
    rng = np.random.default_rng(0)
    # Close enough that the board overfills the image: only part of it is ever in view.
    for tilt_x, tilt_y, roll, distance in ((25, -10, 30, 14.0), (-35, 20, 200, 12.0), (10, 40, 110, 16.0)):
        T = pose(tilt_x, tilt_y, roll, distance, board=CHARUCO)
        image = renderer.render(CHARUCO, T, blur_sigma_px=0.6, noise_std=2.0, rng=rng)
        ids, corners = CHARUCO.detect(image, camera.fov)
        assert 12 <= len(ids) < CHARUCO.n_corners and np.all(np.diff(ids) > 0)
        truth = camera.project(CHARUCO.object_points(ids) @ T[:3, :3].T + T[:3, 3])
        err = np.linalg.norm(corners - truth, axis=1)
        # Right ids (a wrong one is a square off: tens of pixels) and sub-pixel agreement.
        assert err.max() < 3.0 and np.median(err) < 0.2, (err.max(), np.median(err))
        if camera.fov is not None:
            r = np.hypot(corners[:, 0] - camera.fov.cx, corners[:, 1] - camera.fov.cy)
            assert r.max() <= camera.fov.radius


def test_detection_drops_corners_outside_the_fov_not_the_view():
    T = pose(15, -10, 30, 16.0, board=CHARUCO)
    image = BoardRenderer(FISHEYE, supersample=2).render(CHARUCO, T)
    ids_all, corners_all = CHARUCO.detect(image, None)
    fov = FovCircle(FISHEYE.fov.cx, FISHEYE.fov.cy, 120.0)
    ids, corners = CHARUCO.detect(image, fov)
    r_all = np.hypot(corners_all[:, 0] - fov.cx, corners_all[:, 1] - fov.cy)
    assert 6 <= len(ids) < len(ids_all)
    assert set(ids) == set(ids_all[r_all <= fov.radius - 3.0])


def test_fov_coverage_and_rim():
    fov = FovCircle(100.0, 100.0, 90.0)
    u, v = np.meshgrid(np.arange(0, 200, 10.0), np.arange(0, 200, 10.0))
    grid = np.stack([u.ravel(), v.ravel()], 1)
    inside = np.hypot(grid[:, 0] - 100, grid[:, 1] - 100) <= 90
    full = fov_coverage([grid[inside]], fov, (200, 200))
    assert full.fov > 0.99 and full.rim > 0.99
    centre = grid[inside & (np.hypot(grid[:, 0] - 100, grid[:, 1] - 100) < 40)]
    part = fov_coverage([centre], fov, (200, 200))
    # Corners within 40 px cover a disc of about 60 px: (60 / 90)^2 of the area, and nothing beyond 0.85 x 90 px.
    assert 0.3 < part.fov < 0.5 and part.rim == 0.0
    assert fov_coverage([], fov, (200, 200)).fov == 0.0


def test_select_views_on_partial_views():
    rng = np.random.default_rng(1)
    base = rng.uniform(20, 300, (70, 2)).astype(np.float32)
    dets = [Detection(k, k / 30, base[ids] + shift, 100.0, "", ids) for k, (ids, shift) in enumerate([
        (np.arange(0, 40), 0.0), (np.arange(10, 50), 0.5), (np.arange(30, 70), 15.0), (np.arange(0, 20), 30.0)])]
    # View 1 repeats view 0 where they overlap (0.5 px apart); views 2 and 3 are elsewhere (15 and 30 px off).
    assert select_views(dets, (320, 320), board=CHARUCO) == [0, 2, 3]


def test_hand_eye_takes_the_board_from_camera_json(tmp_path):
    from endocal.camera import CameraModel

    path = tmp_path / "camera.json"
    camera = CameraModel("pinhole", 64, 64, np.diag([60.0, 60.0, 1.0]), np.zeros(5))
    camera.save(path)
    assert camera_board(path) is None
    with pytest.raises(EndoError, match="does not record its board"):
        resolve_board(path, None, None)
    assert resolve_board(path, "9x6", 2.5) == BoardSpec(9, 6, 2.5)
    camera.save(path, config={"board": board_dict(CHARUCO)})
    assert resolve_board(path, None, None) == CHARUCO == resolve_board(path, CHARUCO.text, None)
    for text, square in ((None, 2.5), ("9x6", 2.5), ("charuco:11x8:3.0:2.2:DICT_4X4_100", None)):
        with pytest.raises(EndoError, match="disagree|calibrated with"):
            resolve_board(path, text, square)
    # A camera.json from before boards were typed: {cols, rows, square_mm} in its config.
    camera.save(path, config={"board": {"cols": 9, "rows": 6, "square_mm": 2.5}})
    assert resolve_board(path, None, None) == BoardSpec(9, 6, 2.5) == resolve_board(path, "9x6", None)
    with pytest.raises(EndoError, match="calibrated with"):
        resolve_board(path, None, 3.0)


@pytest.mark.parametrize("board", ["checkerboard", "charuco"])
def test_threaded_detection_finds_what_one_thread_finds(board, tmp_path):
    """Frames are searched on several threads while the next ones are read: the same detections, in frame order,
    for a video (with a frame step) and for an image folder (each thread its own ChArUco detector)."""
    from test_intrinsics_board import BOARD

    from endocal.checkerboard import detect_in_images, detect_in_video

    spec = BOARD if board == "checkerboard" else CHARUCO
    renderer = BoardRenderer(PINHOLE, supersample=1)
    rng = np.random.default_rng(5)
    poses = [pose(tilt_x, tilt_y, roll, 30.0 if board == "checkerboard" else 16.0, board=spec)
             for tilt_x, tilt_y, roll in ((20, -10, 10), (-25, 15, 190), (5, 30, 100), (0, 0, 0), (35, 5, 60))]
    frames = [renderer.render(spec, T, noise_std=1.0, rng=rng) for T in poses] * 3
    frames[4] = np.zeros_like(frames[4])  # one frame without a board
    reader = [(i, i / 30.0, frame) for i, frame in enumerate(frames)]
    one = detect_in_video(reader, spec, None, every=2, threads=1)
    seen = []
    many = detect_in_video(reader, spec, None, seen.append, every=2, threads=3)
    assert seen == list(range(len(frames)))
    assert [d.index for d in one] == [d.index for d in many] == [i for i in range(0, 15, 2) if i != 4]
    for a, b in zip(one, many, strict=True):
        assert np.array_equal(a.corners, b.corners) and np.array_equal(a.ids, b.ids) and a.time_s == b.time_s

    class OneBuffer:  # a reader that decodes every frame into the same array, as VideoReader(reuse_buffer=True)
        reuse_buffer = True

        def __iter__(self):
            buffer = np.empty_like(frames[0])
            for i, frame in enumerate(frames):
                buffer[...] = frame
                yield i, i / 30.0, buffer

    reused = detect_in_video(OneBuffer(), spec, None, every=2, threads=3)
    assert [d.index for d in reused] == [d.index for d in one]
    assert all(np.array_equal(a.corners, b.corners) for a, b in zip(one, reused, strict=True))
    for i, frame in enumerate(frames):
        cv2.imwrite(str(tmp_path / f"view_{i:02d}.png"), frame)
    paths = sorted(tmp_path.glob("*.png"))
    folder_one, size = detect_in_images(paths, spec, None, threads=1)
    folder_many, _ = detect_in_images(paths, spec, None, threads=3)
    assert size == (PINHOLE.width, PINHOLE.height) and len(folder_one) == 14
    assert [(d.index, d.name) for d in folder_one] == [(d.index, d.name) for d in folder_many]
    assert all(np.array_equal(a.corners, b.corners) for a, b in zip(folder_one, folder_many, strict=True))
