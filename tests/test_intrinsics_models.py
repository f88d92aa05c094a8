"""calibrate_intrinsics on exact synthetic corners: both lens models, model choice, uncertainties, degeneracy."""

import numpy as np
import pytest
from test_intrinsics_board import BOARD, FISHEYE, PINHOLE, truth
from test_intrinsics_cli import calibration_poses

from endocal.camera import CameraModel, FovCircle
from endocal.errors import EndoError
from endocal.geometry import from_rt
from endocal.intrinsics import calibrate_intrinsics, estimate_fov

OBJ = BOARD.object_points()


def noisy_views(camera, n=24, sigma=0.1, seed=0):
    rng = np.random.default_rng(seed)
    poses = calibration_poses(camera, n, seed=seed + 3)
    return poses, [truth(camera, T) + rng.normal(0, sigma, (len(OBJ), 2)) for T in poses]


@pytest.mark.parametrize("camera", [PINHOLE, FISHEYE], ids=["pinhole", "fisheye"])
def test_recovers_parameters_within_their_uncertainty(camera):
    poses, corners = noisy_views(camera)
    got, report = calibrate_intrinsics([OBJ] * len(corners), corners, (640, 480), camera.model)
    # 2-D residuals of sigma per axis, less what each view's 6 pose parameters absorb.
    assert report.rms_px == pytest.approx(0.1 * np.sqrt(2 * (1 - 6 / (2 * len(OBJ)))), rel=0.1)
    truth_values = {"fx": camera.fx, "fy": camera.fy, "cx": camera.cx, "cy": camera.cy}
    for name, value in truth_values.items():
        std = report.uncertainties[name]
        assert 0 < std < 1.0
        assert abs(getattr(got, name) - value) < 4 * std + 1e-3, (name, getattr(got, name), value, std)
    # The recovered board poses are the true ones (mm).
    t_err = [np.linalg.norm(T[:3, 3] - P[:3, 3]) for T, P in zip(report.T_camera_board, poses, strict=True)]
    assert max(t_err) < 0.2


@pytest.mark.parametrize("camera", [PINHOLE, FISHEYE], ids=["pinhole", "fisheye"])
def test_reported_uncertainties_match_the_spread_over_noise_draws(camera):
    """The 1-sigma figures are the spread of the estimates: over 8 draws of the corner noise (same views) the errors
    of fx, fy, cx and cy divided by their reported sigma have an RMS near 1. A sigma five times too large, or three
    times too small, fails."""
    poses, _ = noisy_views(camera)
    z = []
    for seed in range(8):
        rng = np.random.default_rng(100 + seed)
        corners = [truth(camera, T) + rng.normal(0, 0.1, (len(OBJ), 2)) for T in poses]
        got, report = calibrate_intrinsics([OBJ] * len(corners), corners, (640, 480), camera.model)
        z += [(getattr(got, name) - getattr(camera, name)) / report.uncertainties[name]
              for name in ("fx", "fy", "cx", "cy")]
    assert 0.6 < np.sqrt(np.mean(np.square(z))) < 1.7


# A wide fisheye (150-degree field) seen up to 77 degrees off axis, where no pinhole polynomial can follow it.
WIDE = CameraModel("fisheye", 640, 480, [[165, 0, 321], [0, 165, 239], [0, 0, 1]], [0.02, -0.006, 0.001, 0],
                   FovCircle(321, 239, 236))


@pytest.mark.slow
def test_auto_picks_fisheye_for_a_wide_lens():
    rng = np.random.default_rng(0)
    poses = calibration_poses(WIDE, 20, seed=4, distance=12, shift_mm=(14, 10))
    corners = [truth(WIDE, T) + rng.normal(0, 0.1, (len(OBJ), 2)) for T in poses]
    got, report = calibrate_intrinsics([OBJ] * len(corners), corners, (640, 480), "auto")
    assert got.model == report.model == "fisheye"
    assert report.heldout_rms_px["fisheye"] < 0.2 and report.heldout_rms_px["pinhole"] > 5 * 0.2
    assert abs(got.fx / WIDE.fx - 1) < 0.003 and abs(got.cx - WIDE.cx) < 0.5


@pytest.mark.slow
def test_auto_on_a_pinhole_lens_reports_both_models():
    _, corners = noisy_views(PINHOLE, n=20, seed=1)
    got, report = calibrate_intrinsics([OBJ] * len(corners), corners, (640, 480), "auto")
    assert set(report.heldout_rms_px) == {"pinhole", "fisheye"}
    assert got.model == min(report.heldout_rms_px, key=report.heldout_rms_px.get)
    assert report.heldout_rms_px[got.model] < 0.2


def test_fronto_parallel_set_is_degenerate():
    rng = np.random.default_rng(2)
    corners = []
    for k in range(10):
        T = from_rt(np.eye(3), [-10.0 + rng.uniform(-3, 3), -6.0 + rng.uniform(-3, 3), 30.0 + 2 * k])
        corners.append(truth(PINHOLE, T) + rng.normal(0, 0.1, (len(OBJ), 2)))
    with pytest.raises(EndoError, match="degenerate views"):
        calibrate_intrinsics([OBJ] * 10, corners, (640, 480), "pinhole")


def test_estimate_fov_none_for_full_frame_images():
    full = np.full((480, 640), 120, np.uint8)
    assert estimate_fov([full]) is None
    endoscope = np.zeros((480, 640), np.uint8)
    yy, xx = np.mgrid[0:480, 0:640]
    endoscope[(xx - 330) ** 2 + (yy - 236) ** 2 <= 200**2] = 150
    fov = estimate_fov([endoscope])
    assert abs(fov.cx - 330) < 1 and abs(fov.cy - 236) < 1 and abs(fov.radius - 198) < 1.5
    # A lit board in a dark room is not a field of view.
    dark_room = np.zeros((480, 640), np.uint8)
    dark_room[150:300, 200:480] = 200
    assert estimate_fov([dark_room]) is None
    # A lit square's area-equivalent circle is 91 % lit, yet its edge is no circle; nor is a capped scope's glint.
    square = np.zeros((480, 640), np.uint8)
    square[140:340, 220:420] = 150
    assert estimate_fov([square] * 3) is None
    glint = np.zeros((480, 640), np.uint8)
    glint[(xx - 300) ** 2 + (yy - 200) ** 2 <= 3**2] = 255
    assert estimate_fov([glint]) is None


def test_fov_samples_stay_few_and_spread_when_the_container_has_no_length(monkeypatch, tmp_path):
    """A container that reports 0 frames (a stream, some MKVs) made the field-of-view pass keep every frame."""
    import endocal.intrinsics
    import endocal.video

    n, kept = 1000, []

    class Unsized:
        frame_count_hint = 0

        def __init__(self, path, *options):
            pass

        def __iter__(self):
            # Each frame carries its index, which survives the per-pixel maximum over the channels.
            return ((i, i / 30.0, np.full((2, 2, 3), i, np.uint16)) for i in range(n))

    monkeypatch.setattr(endocal.video, "VideoReader", Unsized)
    monkeypatch.setattr(endocal.intrinsics, "estimate_fov", lambda frames: kept.extend(int(f[0, 0]) for f in frames))
    endocal.intrinsics._auto_fov(tmp_path / "stream.mkv", None, 24, lambda stage, done, total: None)
    assert 24 <= len(kept) < 48
    steps = np.diff(kept)
    assert kept[0] == 0 and (steps == steps[0]).all() and kept[-1] > n - 2 * steps[0]
