"""CameraModel against OpenCV: projection, unprojection, persistence, FOV circle detection, undistortion."""

import json

import cv2
import numpy as np
import pytest

from endocal.camera import CameraModel, FovCircle, detect_fov_circle, undistort_maps
from endocal.checkerboard import BoardSpec, detect_corners
from endocal.errors import EndoError
from endocal.geometry import from_rt
from endocal.sim.board_render import render_checkerboard

PINHOLE = CameraModel("pinhole", 1280, 1024, [[900.0, 0, 655.3], [0, 905.0, 498.2], [0, 0, 1]],
                      [-0.31, 0.12, 0.0011, -0.0007, -0.02])
FISHEYE = CameraModel("fisheye", 1280, 1024, [[420.0, 0, 641.0], [0, 419.0, 510.5], [0, 0, 1]],
                      [0.05, -0.012, 0.004, -0.0008], FovCircle(641.0, 510.5, 480.0))


def random_points(rng, n, max_angle_deg):
    """Camera-frame points at 5-200 mm, within ``max_angle_deg`` of the optical axis."""
    theta = np.deg2rad(max_angle_deg) * np.sqrt(rng.uniform(0, 1, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    rays = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], 1)
    return rays * rng.uniform(5, 200, (n, 1))


def test_pinhole_projection_matches_opencv():
    pts = random_points(np.random.default_rng(0), 2000, 45)
    ours = PINHOLE.project(pts)
    theirs, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), PINHOLE.K, PINHOLE.dist)
    assert np.abs(ours - theirs.reshape(-1, 2)).max() < 1e-9


def test_fisheye_projection_matches_opencv():
    pts = random_points(np.random.default_rng(1), 2000, 85)
    ours = FISHEYE.project(pts)
    theirs, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), FISHEYE.K, FISHEYE.dist)
    assert np.abs(ours - theirs.reshape(-1, 2)).max() < 1e-9


@pytest.mark.parametrize("camera, max_angle", [(PINHOLE, 35), (FISHEYE, 85)], ids=["pinhole", "fisheye"])
def test_unproject_inverts_project(camera, max_angle):
    pts = random_points(np.random.default_rng(2), 1000, max_angle)
    pixels = camera.project(pts)
    rays = camera.unproject(pixels)
    np.testing.assert_allclose(rays, pts / np.linalg.norm(pts, axis=1, keepdims=True), atol=1e-9)
    np.testing.assert_allclose(camera.project(rays), pixels, atol=1e-6)


def test_json_round_trip(tmp_path):
    for camera in (PINHOLE, FISHEYE):
        path = camera.save(tmp_path / f"{camera.model}.json", report={"rms_px": 0.25}, config={"board": "9x6"})
        loaded = CameraModel.load(path)
        assert loaded.model == camera.model and loaded.image_size == camera.image_size and loaded.fov == camera.fov
        np.testing.assert_array_equal(loaded.K, camera.K)
        np.testing.assert_array_equal(loaded.dist, camera.dist)
        doc = json.loads(path.read_text())
        assert doc["schema"] == "endo.camera" and doc["report"] == {"rms_px": 0.25}
    with pytest.raises(EndoError, match="--force"):
        PINHOLE.save(tmp_path / "pinhole.json", force=False)
    broken = json.loads((tmp_path / "pinhole.json").read_text())
    del broken["camera"]["K"]
    (tmp_path / "broken.json").write_text(json.dumps(broken))
    with pytest.raises(EndoError, match="malformed"):
        CameraModel.load(tmp_path / "broken.json")
    with pytest.raises(EndoError, match="unknown camera model"):
        CameraModel("omni", 10, 10, np.eye(3), [])
    with pytest.raises(EndoError, match="skew"):
        CameraModel("pinhole", 10, 10, [[5, 0.1, 5], [0, 5, 5], [0, 0, 1]], [])


def test_opencv_yaml_export_is_readable(tmp_path):
    for camera in (PINHOLE, FISHEYE):
        path = camera.to_opencv_yaml(tmp_path / f"{camera.model}.yaml")
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        assert fs.isOpened()
        np.testing.assert_array_equal(fs.getNode("camera_matrix").mat(), camera.K)
        np.testing.assert_array_equal(fs.getNode("distortion_coefficients").mat().ravel(), camera.dist)
        assert int(fs.getNode("image_width").real()) == 1280 and int(fs.getNode("image_height").real()) == 1024
        assert fs.getNode("distortion_model").string() == ("fisheye" if camera.model == "fisheye" else "plumb_bob")
        fs.release()


def test_detect_fov_circle_finds_a_drawn_circle():
    rng = np.random.default_rng(3)
    cx, cy, r = 321.3, 242.7, 210.4
    frames = []
    for _ in range(3):
        image = np.zeros((480, 640, 3), np.uint8)
        shift = 16  # sub-pixel circle drawing: coordinates in 1/2^4 px
        cv2.circle(image, (round(cx * shift), round(cy * shift)), round(r * shift), (170, 160, 150), -1,
                   cv2.LINE_AA, 4)
        texture = rng.integers(0, 60, image.shape, dtype=np.uint8)
        frames.append(np.where(image > 0, np.clip(image.astype(int) - texture, 0, 255), 0).astype(np.uint8))
    fov = detect_fov_circle(frames, margin_px=0.0)
    assert abs(fov.cx - cx) < 1 and abs(fov.cy - cy) < 1 and abs(fov.radius - r) < 1, fov
    # The same frames as one array (colour and grey), and a single frame, give the same circle.
    grey = [cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for f in frames]
    for images in (np.stack(frames), np.stack(grey), grey):
        other = detect_fov_circle(images, margin_px=0.0)
        assert abs(other.cx - cx) < 1 and abs(other.cy - cy) < 1 and abs(other.radius - r) < 1, other
    single = detect_fov_circle(frames[0], margin_px=0.0)
    assert abs(single.cx - cx) < 1 and abs(single.radius - r) < 1, single



def _disc(shape, cx, cy, r, value, rng):
    """A textured disc of grey ``value`` drawn with sub-pixel accuracy (anti-aliased edge) on black."""
    image = np.zeros(shape, np.uint8)
    shift = 16  # sub-pixel circle drawing: coordinates in 1/2^4 px
    cv2.circle(image, (round(cx * shift), round(cy * shift)), round(r * shift), value, -1, cv2.LINE_AA, 4)
    texture = rng.integers(0, 60, image.shape, dtype=np.uint8)
    return np.where(image > 0, np.clip(image.astype(int) - texture, 0, 255), 0).astype(np.uint8)


def test_detect_fov_circle_ignores_a_faint_halo_ring():
    # Real scopes show a faint optical halo outside the lit disc (per-pixel maximum over frames 20-35 grey levels,
    # 90th percentile 4-8, then a black gap): the circle must end where the disc does, not where the halo does.
    rng = np.random.default_rng(5)
    cx, cy, r = 318.6, 241.2, 190.3
    v, u = np.mgrid[0:480, 0:640]
    ring = (np.hypot(u - cx, v - cy) > r + 6) & (np.hypot(u - cx, v - cy) < r + 30)
    frames = []
    for k in range(24):
        image = _disc((480, 640), cx, cy, r, 160, rng)
        halo = 25 if k < 2 else int(rng.integers(3, 8))  # bright in a couple of frames, faint in the rest
        image[ring] = np.clip(halo + rng.integers(-3, 4, int(ring.sum())), 0, 255)
        frames.append(image)
    fov = detect_fov_circle(frames, margin_px=0.0)
    assert abs(fov.radius - r) < 2 and abs(fov.cx - cx) < 1 and abs(fov.cy - cy) < 1, fov
    # One frame with the halo at its brightest: no percentile can help, the step at the rim must.
    single = detect_fov_circle(frames[0], margin_px=0.0)
    assert abs(single.radius - r) < 2 and abs(single.cx - cx) < 1 and abs(single.cy - cy) < 1, single


def test_detect_fov_circle_of_a_disc_cut_by_the_top_and_bottom_edges():
    # HD scopes: the disc is taller than the frame, so only its left and right arcs are in view.
    rng = np.random.default_rng(6)
    cx, cy, r = 321.7, 179.4, 205.2
    frames = [_disc((360, 640, 3), cx, cy, r, (150, 140, 170), rng) for _ in range(12)]
    fov = detect_fov_circle(frames, margin_px=0.0)
    assert abs(fov.radius - r) < 2 and abs(fov.cx - cx) < 1 and abs(fov.cy - cy) < 2, fov


def test_undistortion_straightens_lines():
    # A board's rows of corners lie on straight 3-D lines: curved in the distorted image, straight once undistorted.
    camera = CameraModel("pinhole", 640, 480, [[420, 0, 321], [0, 420, 239], [0, 0, 1]], [-0.35, 0.15, 0, 0, -0.03])
    board = BoardSpec(9, 6, 3.0)
    T = from_rt(np.eye(3), [-12.0, -7.5, 32.0])
    image = render_checkerboard(camera, board, T, supersample=2)
    maps = undistort_maps(camera, size=480, max_half_angle_deg=60)

    def line_residual(corners):
        worst = 0.0
        for row in corners.reshape(board.rows, board.cols, 2):
            centred = row - row.mean(0)
            # RMS distance of the row's corners from their best-fitting straight line (smallest singular value).
            worst = max(worst, float(np.linalg.svd(centred, compute_uv=False)[1] / np.sqrt(len(row))))
        return worst

    distorted = detect_corners(image, board)
    undistorted = detect_corners(maps.apply(image), board)
    assert distorted is not None and undistorted is not None
    # RMS off-line distance of a row: 1.5 px distorted, 0.13 px undistorted (detection on a resampled image).
    assert line_residual(distorted) > 1.0
    assert line_residual(undistorted) < 0.2
    # And the undistorted corners sit where the ideal pinhole K_out puts the board's corners.
    ideal = board.object_points() + T[:3, 3]
    ideal = ideal[:, :2] / ideal[:, 2:] * maps.K_out[0, 0] + maps.K_out[:2, 2]
    assert np.linalg.norm(undistorted - ideal, axis=1).max() < 0.5
