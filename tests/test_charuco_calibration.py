"""ChArUco end to end against simulator truth: fisheye intrinsics from partial views only, hand-eye and clock offset
from a ChArUco video and from an image folder, and the detection cache shared by intrinsics and hand-eye."""

import shutil

import cv2
import numpy as np
import pytest
from test_intrinsics_board import BOARD, PINHOLE, pose
from typer.testing import CliRunner

from cli.main import app
from endocal import geometry
from endocal.boards import board_dict, camera_board
from endocal.camera import CameraModel, FovCircle
from endocal.charuco import CharucoSpec
from endocal.detections import cache_key, cache_path, detect_recording, source_sha256
from endocal.handeye import HandEyeResult
from endocal.sim.board_render import BoardRenderer

CHARUCO = CharucoSpec.parse("charuco:11x8:3.0:2.2:DICT_5X5_100")
runner = CliRunner()


def wide_fisheye(size: int = 480) -> CameraModel:
    """A Kannala-Brandt endoscope with 130 deg across its FOV circle (as ``endocal.sim.presets``), centre off."""
    theta_max, dist = np.deg2rad(65.0), np.array([0.03, -0.012, 0.004, -0.0008])
    t2 = theta_max**2
    radius = 0.47 * size
    f = radius / (theta_max * (1 + t2 * (dist[0] + t2 * (dist[1] + t2 * (dist[2] + t2 * dist[3])))))
    c = (size - 1) / 2
    return CameraModel("fisheye", size, size, [[f, 0, c + 3], [0, f * 1.002, c - 2], [0, 0, 1]], dist,
                       FovCircle(c, c, radius))


def partial_views(camera: CameraModel, n: int, seed: int = 1) -> list[np.ndarray]:
    """Close board poses (9-18 mm, tilts up to 55 deg) in which part of the board is always out of view."""
    rng = np.random.default_rng(seed)
    outline = np.array([[0, 0, 0], [11, 0, 0], [11, 8, 0], [0, 8, 0]]) * CHARUCO.square_mm
    poses = []
    while len(poses) < n:
        tilt, azimuth, roll = np.deg2rad(rng.uniform(0, 55)), rng.uniform(0, 2 * np.pi), rng.uniform(0, 2 * np.pi)
        target = np.array([rng.uniform(0.25, 0.75) * 11, rng.uniform(0.25, 0.75) * 8, 0]) * CHARUCO.square_mm
        position = target + rng.uniform(9, 18) * np.array([np.sin(tilt) * np.cos(azimuth),
                                                           np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)])
        z = (target - position) / np.linalg.norm(target - position)
        x = np.array([np.cos(roll), np.sin(roll), 0.0])
        x = (x - (x @ z) * z) / np.linalg.norm(x - (x @ z) * z)
        T_camera_board = geometry.invert(geometry.from_rt(np.stack([x, np.cross(z, x), z], 1), position))
        p = outline @ T_camera_board[:3, :3].T + T_camera_board[:3, 3]
        uv = camera.project(p)
        if np.any((p[:, 2] <= 0) | (np.hypot(uv[:, 0] - camera.fov.cx, uv[:, 1] - camera.fov.cy) > camera.fov.radius)):
            poses.append(T_camera_board)
    return poses


def mapping_error_px(truth: CameraModel, estimate: CameraModel) -> np.ndarray:
    """Per pixel of the FOV circle (every 2nd): |estimate.project(truth ray) - pixel|."""
    v, u = np.mgrid[0:truth.height:2, 0:truth.width:2]
    pixels = np.stack([u.ravel(), v.ravel()], 1).astype(np.float64)
    pixels = pixels[np.hypot(pixels[:, 0] - truth.fov.cx, pixels[:, 1] - truth.fov.cy) <= truth.fov.radius]
    return np.linalg.norm(estimate.project(truth.unproject(pixels)) - pixels, axis=1)


def test_no_misplaced_corner_in_partial_fisheye_views():
    """A corner next to one detected marker only was often misplaced: with OpenCV's minMarkers = 1, 58 of 334 such
    corners over these 30 views were more than 1 px from the truth and 28 more than 2 px (up to 8 px)."""
    camera = wide_fisheye()
    renderer = BoardRenderer(camera, supersample=2)
    rng = np.random.default_rng(0)
    errors = []
    for T in partial_views(camera, 30):
        found = CHARUCO.detect(renderer.render(CHARUCO, T, blur_sigma_px=0.6, noise_std=2.0, rng=rng), camera.fov)
        if found is not None:
            ids, corners = found
            errors.append(np.linalg.norm(corners - camera.project(CHARUCO.object_points(ids) @ T[:3, :3].T
                                                                  + T[:3, 3]), axis=1))
    errors = np.concatenate(errors)
    assert len(errors) > 600 and np.median(errors) < 0.15 and errors.max() < 1.5, (len(errors), errors.max())


@pytest.mark.slow
def test_fisheye_from_partial_charuco_views_only(tmp_path):
    camera = wide_fisheye()
    renderer = BoardRenderer(camera, supersample=2)
    rng = np.random.default_rng(0)
    folder = tmp_path / "views"
    folder.mkdir()
    for k, T in enumerate(partial_views(camera, 30)):
        image = renderer.render(CHARUCO, T, blur_sigma_px=0.6, noise_std=2.0, rng=rng)
        cv2.imwrite(str(folder / f"view_{k:02d}.png"), image)
    out = tmp_path / "camera.json"
    run = runner.invoke(app, ["calib", "intrinsics", str(folder), "--board", CHARUCO.text, "--model", "fisheye",
                              "--out", str(out)])
    assert run.exit_code == 0, run.output
    got = CameraModel.load(out)
    assert abs(got.fx / camera.fx - 1) < 0.003 and abs(got.fy / camera.fy - 1) < 0.003, (got.fx, got.fy)
    error = mapping_error_px(camera, got)
    assert error.mean() < 1.0, error.mean()
    assert camera_board(out) == CHARUCO
    report = __import__("json").loads(out.read_text())["report"]
    # Partial views reach the rim: no extrapolation warning.
    assert report["coverage"]["rim"] > 0.5 and not report["warnings"]
    assert list(tmp_path.glob("camera.corners-*.npz"))


@pytest.mark.slow
def test_handeye_from_charuco_video_and_image_folder(tmp_path):
    from endocal.sim.calibration import random_hand_eye, simulate_calibration
    from endocal.sim.presets import make_camera

    rng = np.random.default_rng(2)
    camera = make_camera("pinhole", 320, rng)
    T_marker_camera = random_hand_eye(rng)
    offset_s = 0.087
    camera.save(tmp_path / "camera.json", config={"board": board_dict(CHARUCO)})
    simulate_calibration(tmp_path, camera, T_marker_camera, offset_s, CHARUCO, seed=2, duration_s=10.0)
    common = ["--tracker", str(tmp_path / "tracker.csv"), "--camera", str(tmp_path / "camera.json"),
              "--frame-times", str(tmp_path / "calib.frames.csv")]
    results = []
    for name in ("first", "cached"):
        out = tmp_path / f"{name}.json"
        run = runner.invoke(app, ["calib", "handeye", str(tmp_path / "calib.mp4"), *common, "--out", str(out)])
        assert run.exit_code == 0, run.output
        results.append(HandEyeResult.load(out))
    assert len(list(tmp_path.glob("camera.corners-*.npz"))) == 1
    np.testing.assert_array_equal(results[0].T_marker_camera, results[1].T_marker_camera)
    # The same frames as an image folder with the frame-times file.
    folder = tmp_path / "frames"
    folder.mkdir()
    cap = cv2.VideoCapture(str(tmp_path / "calib.mp4"))
    k = 0
    while (frame := cap.read())[0]:
        cv2.imwrite(str(folder / f"{k:04d}.png"), frame[1])
        k += 1
    cap.release()
    run = runner.invoke(app, ["calib", "handeye", str(folder), *common, "--out", str(tmp_path / "folder.json")])
    assert run.exit_code == 0, run.output
    results.append(HandEyeResult.load(tmp_path / "folder.json"))
    for result in results:
        E = geometry.invert(T_marker_camera) @ result.T_marker_camera
        assert np.degrees(geometry.geodesic_angle(E)) < 0.2 and np.linalg.norm(E[:3, 3]) < 0.5
        assert abs(result.time_offset_s - offset_s) < 0.002
    # A board that disagrees with camera.json's, and a folder without frame times, are refused.
    run = runner.invoke(app, ["calib", "handeye", str(tmp_path / "calib.mp4"), *common, "--board", "9x6",
                              "--square", "2.5", "--out", str(tmp_path / "bad.json")])
    assert run.exit_code == 2 and "calibrated with" in run.output and not (tmp_path / "bad.json").exists()
    run = runner.invoke(app, ["calib", "handeye", str(folder), *common[:4], "--out", str(tmp_path / "bad.json")])
    assert run.exit_code == 2 and "frame-times" in run.output


def test_a_folder_and_frame_times_that_disagree_are_refused_before_detection(tmp_path):
    """The count was checked after every image had been searched for corners: minutes on a real folder."""
    folder = tmp_path / "imgs"
    folder.mkdir()
    for k in range(5):
        cv2.imwrite(str(folder / f"{k}.png"), np.zeros((48, 64, 3), np.uint8))
    (tmp_path / "ft.csv").write_text("frame,time\n0,0.0\n1,0.1\n2,0.2\n")
    CameraModel("pinhole", 64, 48, [[50, 0, 32], [0, 50, 24], [0, 0, 1]], np.zeros(5), None).save(
        tmp_path / "camera.json")
    (tmp_path / "tracker.csv").write_text("not read\n")
    run = runner.invoke(app, ["calib", "handeye", str(folder), "--tracker", str(tmp_path / "tracker.csv"),
                              "--camera", str(tmp_path / "camera.json"), "--frame-times", str(tmp_path / "ft.csv"),
                              "--board", "9x6", "--square", "2.5", "--out", str(tmp_path / "he.json")])
    assert run.exit_code == 2 and "lists 3 frames" in run.output and "has 5 images" in run.output, run.output
    assert not (tmp_path / "he.json").exists() and not list(tmp_path.glob("camera.corners-*"))


def test_detection_cache_is_keyed_and_reused(tmp_path):
    folder = tmp_path / "views"
    folder.mkdir()
    renderer = BoardRenderer(PINHOLE)
    for k, (tilt, roll) in enumerate(((20, 0), (-25, 75), (10, 200))):
        cv2.imwrite(str(folder / f"{k}.png"), renderer.render(BOARD, pose(tilt, -15, roll, 32)))
    camera_json = tmp_path / "camera.json"
    first = detect_recording(folder, BOARD, None, cache_beside=camera_json)
    key, settings = cache_key(source_sha256(folder), BOARD, None, 1)
    path = cache_path(camera_json, key)
    assert not first.from_cache and path.is_file() and len(first.detections) == 3
    again = detect_recording(folder, BOARD, None, cache_beside=camera_json)
    assert again.from_cache and again.frames_seen == 3 and again.image_size == (640, 480)
    for a, b in zip(first.detections, again.detections, strict=True):
        np.testing.assert_array_equal(a.corners, b.corners)
        np.testing.assert_array_equal(a.corner_ids, b.corner_ids)
        assert (a.index, a.name, a.sharpness) == (b.index, b.name, b.sharpness)
    # Another FOV circle, another board or changed images are other keys; a damaged file is detected again.
    fov = FovCircle(320, 240, 400)
    assert not detect_recording(folder, BOARD, fov, cache_beside=camera_json).from_cache
    assert cache_key(source_sha256(folder), CHARUCO, None, 1)[0] != key
    shutil.copy(folder / "0.png", folder / "3.png")
    assert cache_key(source_sha256(folder), BOARD, None, 1)[0] != key
    (folder / "3.png").unlink()
    path.write_bytes(b"not an npz")
    assert not detect_recording(folder, BOARD, None, cache_beside=camera_json).from_cache
    assert detect_recording(folder, BOARD, None, cache_beside=camera_json).from_cache
    path.write_bytes(path.read_bytes()[:200])  # a cache cut short (a full disk, a killed copy): a broken zip
    assert not detect_recording(folder, BOARD, None, cache_beside=camera_json).from_cache
    assert settings["board"]["type"] == "checkerboard" and settings["source_sha256"] == source_sha256(folder)
    # --every applies to a folder as to a video: every second image, indexed by its place in the folder.
    calls = []
    halved = detect_recording(folder, BOARD, None, every=2, cache_beside=camera_json,
                              progress=lambda done, total: calls.append((done, total)))
    assert not halved.from_cache and halved.frames_seen == 3 and calls == [(2, 3), (3, 3)]
    assert [(d.index, d.name) for d in halved.detections] == [(0, "0.png"), (2, "2.png")]


def test_a_cache_that_cannot_be_written_keeps_the_detections(tmp_path, monkeypatch):
    import endocal.detections as detections

    folder = tmp_path / "views"
    folder.mkdir()
    cv2.imwrite(str(folder / "0.png"), BoardRenderer(PINHOLE).render(BOARD, pose(20, -15, 0, 32)))

    def read_only(*_):
        raise OSError(30, "Read-only file system")

    monkeypatch.setattr(detections, "save_cache", read_only)
    with pytest.warns(UserWarning, match="not cached beside .*Read-only file system"):
        found = detect_recording(folder, BOARD, None, cache_beside=tmp_path / "camera.json")
    assert len(found.detections) == 1 and not found.from_cache
