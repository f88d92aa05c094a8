"""``endo calib intrinsics`` end to end on rendered videos with known lenses, and its refusals of bad input."""

import hashlib
import json

import numpy as np
import pytest
from test_intrinsics_board import BOARD, FISHEYE, PINHOLE, pose, truth
from typer.testing import CliRunner

from cli.main import app
from endocal.artifacts import sha256_file
from endocal.camera import CameraModel
from endocal.geometry import from_rt
from endocal.sim.board_render import BoardRenderer
from endocal.video import write_video

runner = CliRunner()


def calibration_poses(camera, n, seed=3, distance=None, shift_mm=(7.0, 5.0)):
    """Board poses that keep every corner (and its outer squares) well inside the image / FOV, tilts up to ~45 deg."""
    rng = np.random.default_rng(seed)
    distance = distance or (34.0 if camera.model == "pinhole" else 20.0)
    poses, k = [], 0
    while len(poses) < n:
        a = 2 * np.pi * k / n
        k += 1
        T = pose(38 * np.sin(3 * a) + rng.normal(0, 4), 38 * np.cos(2 * a) + rng.normal(0, 4), 47 * k % 360,
                 distance * rng.uniform(0.85, 1.25))
        T[:3, 3] += [rng.uniform(-shift_mm[0], shift_mm[0]), rng.uniform(-shift_mm[1], shift_mm[1]), 0]
        p = truth(camera, T)
        inside = (p[:, 0] > 5) & (p[:, 0] < camera.width - 5) & (p[:, 1] > 5) & (p[:, 1] < camera.height - 5)
        if camera.fov is not None:
            inside &= np.hypot(p[:, 0] - camera.fov.cx, p[:, 1] - camera.fov.cy) < camera.fov.radius - 5
        if inside.all():
            poses.append(T)
    return poses


def render_video(path, camera, poses, blur=0.8, noise=2.0, supersample=2):
    renderer = BoardRenderer(camera, supersample)
    rng = np.random.default_rng(0)
    frames = [renderer.render(BOARD, T, blur_sigma_px=blur, noise_std=noise, rng=rng) for T in poses]
    return write_video(path, frames, fps=30.0, frame_times=100.0 + np.arange(len(frames)) / 30.0)


def run(*args):
    return runner.invoke(app, ["calib", "intrinsics", *map(str, args)])


@pytest.mark.slow
@pytest.mark.parametrize("camera", [PINHOLE, FISHEYE], ids=["pinhole", "fisheye"])
def test_recovers_known_lens_from_rendered_video(tmp_path, camera):
    video = render_video(tmp_path / "calib.mp4", camera, calibration_poses(camera, 30))
    out = tmp_path / "camera.json"
    result = run(video, "--board", "9x6", "--square", 2.5, "--out", out, "--model", camera.model,
                 "--frame-times", tmp_path / "calib.frames.csv", "--opencv-yaml", tmp_path / "camera.yaml")
    assert result.exit_code == 0, result.output
    got = CameraModel.load(out)
    assert got.model == camera.model and got.image_size == (640, 480)
    assert abs(got.fx / camera.fx - 1) < 0.003 and abs(got.fy / camera.fy - 1) < 0.003, (got.fx, got.fy)
    assert abs(got.cx - camera.cx) < 1.0 and abs(got.cy - camera.cy) < 1.0, (got.cx, got.cy)
    if camera.fov is None:
        assert got.fov is None
    else:
        assert abs(got.fov.cx - camera.fov.cx) < 2 and abs(got.fov.radius - camera.fov.radius) < 3
    report = json.loads(out.read_text())["report"]
    assert report["rms_px"] < 0.3 and report["views_used"] >= 20 and report["tilt_spread_deg"] > 30
    assert (tmp_path / "camera_report.png").stat().st_size > 10_000
    import cv2

    fs = cv2.FileStorage(str(tmp_path / "camera.yaml"), cv2.FILE_STORAGE_READ)
    np.testing.assert_allclose(fs.getNode("camera_matrix").mat(), got.K)
    fs.release()
    # The same file as endo export camera --to opencv of the camera.json, provenance comment included.
    exported = runner.invoke(app, ["export", "camera", str(out), "--to", "opencv", "--out",
                                   str(tmp_path / "exported.yaml")])
    assert exported.exit_code == 0, exported.output
    assert (tmp_path / "camera.yaml").read_text() == (tmp_path / "exported.yaml").read_text()
    assert f"sha256 {sha256_file(out)}" in (tmp_path / "camera.yaml").read_text()
    # No overwrite without --force.
    again = run(video, "--square", 2.5, "--out", out)
    assert again.exit_code != 0 and "--force" in again.output


def assert_refused(result, out, pattern):
    assert result.exit_code != 0
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("error:")]
    assert len(errors) == 1 and pattern in errors[0] and lines[-1] == errors[0], result.output
    assert not out.exists() and not out.with_name(f"{out.stem}_report.png").exists()
    assert not list(out.parent.glob(".*part*"))


@pytest.fixture(scope="module")
def short_video(tmp_path_factory):
    folder = tmp_path_factory.mktemp("short")
    return render_video(folder / "three.mp4", PINHOLE, calibration_poses(PINHOLE, 3), supersample=1)


def test_unopenable_video(tmp_path):
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"\x00not a video" * 100)
    assert_refused(run(bad, "--square", 2.5, "--out", tmp_path / "camera.json"), tmp_path / "camera.json",
                   "cannot open video")


def test_wrong_board_size(tmp_path, short_video):
    out = tmp_path / "camera.json"
    assert_refused(run(short_video, "--board", "7x5", "--square", 2.5, "--out", out, "--fov", "none"), out,
                   "found in none of the 3 frames")


def test_too_few_views(tmp_path, short_video):
    out = tmp_path / "camera.json"
    assert_refused(run(short_video, "--board", "9x6", "--square", 2.5, "--out", out), out, "only 3 usable")


def test_unknown_model_and_bad_options(tmp_path, short_video):
    out = tmp_path / "camera.json"
    assert_refused(run(short_video, "--square", 2.5, "--out", out, "--model", "kannala"), out, "unknown camera model")
    assert_refused(run(short_video, "--board", "9by6", "--square", 2.5, "--out", out), out, "not understood")
    assert_refused(run(short_video, "--square", 2.5, "--out", out, "--fov", "big"), out, "not understood")


def test_fronto_parallel_views_are_degenerate(tmp_path):
    # Eight views, all with the board parallel to the image plane, at different places and distances.
    poses = []
    for k in range(8):
        T = from_rt(np.eye(3), [-11.25 + 3.0 * (k % 4) - 1.5, -6.25 + 2.0 * (k // 4), 36.0 + 2.0 * k])
        poses.append(T)
    video = render_video(tmp_path / "flat.mp4", PINHOLE, poses, supersample=1)
    out = tmp_path / "camera.json"
    assert_refused(run(video, "--square", 2.5, "--out", out), out, "degenerate")


def test_image_folder_input(tmp_path, monkeypatch):
    import cv2

    import endocal.intrinsics

    renderer = BoardRenderer(PINHOLE, 1)
    rng = np.random.default_rng(4)
    folder = tmp_path / "images"
    folder.mkdir()
    for k, T in enumerate(calibration_poses(PINHOLE, 10, seed=5)):
        cv2.imwrite(str(folder / f"view_{k:02d}.png"), renderer.render(BOARD, T, noise_std=1.0, rng=rng))
    out = tmp_path / "camera.json"
    times = tmp_path / "images.frames.csv"
    times.write_text("frame,time\n" + "".join(f"{k},{k / 30}\n" for k in range(10)))
    # The images have no container whose frames the file could count, and intrinsics need no times.
    assert_refused(run(folder, "--square", 2.5, "--out", out, "--fov", "none", "--frame-times", times), out,
                   "is for a video")
    calibrate = endocal.intrinsics.calibrate_recording

    def with_a_warning(*args, **kwargs):
        result = calibrate(*args, **kwargs)
        result.report.warnings.append("corners miss the [rim]")
        return result

    monkeypatch.setattr(endocal.intrinsics, "calibrate_recording", with_a_warning)
    result = run(folder, "--square", 2.5, "--out", out, "--fov", "none")
    assert result.exit_code == 0, result.output
    # The console prints without markup: the warning's label was printed as "[bold yellow]warning:[/]".
    assert "warning: corners miss the [rim]" in result.output and "[bold" not in result.output
    got = CameraModel.load(out)
    assert abs(got.fx / PINHOLE.fx - 1) < 0.01 and abs(got.cx - PINHOLE.cx) < 3
    report = json.loads(out.read_text())["report"]
    assert all(v.startswith("view_") and v.endswith(".png") for v in report["views"])
    # The images are hashed as the input, each name with its bytes' SHA-256 in name order (the corner cache's key).
    recorded = json.loads(out.read_text())["inputs"]["input"]
    listing = "".join(f"{p.name}\0{sha256_file(p)}\n" for p in sorted(folder.glob("*.png")))
    assert recorded == {"path": str(folder.absolute()), "sha256": hashlib.sha256(listing.encode()).hexdigest()}
    # Outputs among the images would be read as images on the next run: refused, --force or not.
    inside = folder / "camera.json"
    assert_refused(run(folder, "--square", 2.5, "--out", inside, "--fov", "none", "--force"), inside,
                   "is inside the input folder")
    # An image of another size is named, with the size it should have, also by the automatic FOV pass.
    cv2.imwrite(str(folder / "view_99.png"), np.zeros((40, 64, 3), np.uint8))
    for fov in ("auto", "none"):
        assert_refused(run(folder, "--square", 2.5, "--out", tmp_path / "other.json", "--fov", fov),
                       tmp_path / "other.json", "view_99.png is 64x40 px but view_00.png, the folder's first image, is")
    # A calibration needs 6 views: fewer is refused before any work, not blamed on the recording afterwards.
    assert_refused(run(folder, "--square", 2.5, "--out", tmp_path / "few.json", "--max-views", "5"),
                   tmp_path / "few.json", "needs at least 6")


def test_image_folders_are_listed_in_natural_order(tmp_path):
    """A frame-times file's row k belongs to the k-th image: with plain string order frame_10.png came third and got
    frame_2's time."""
    import cv2

    from endocal.checkerboard import list_images

    for k in (0, 1, 2, 9, 10, 11, 100):
        cv2.imwrite(str(tmp_path / f"frame_{k}.png"), np.zeros((4, 4), np.uint8))
    assert [p.stem for p in list_images(tmp_path)] == [f"frame_{k}" for k in (0, 1, 2, 9, 10, 11, 100)]
    cv2.imwrite(str(tmp_path / "\u00b2.png"), np.zeros((4, 4), np.uint8))  # a digit int() does not read
    assert list_images(tmp_path)[-1].name == "\u00b2.png"
