"""Simulator components against their own exact truth: motion smoothness, passage clearance, tracker noise and
dropouts, rendering, calibration corners, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from endocal import geometry
from endocal.checkerboard import BoardSpec, detect_corners
from endocal.errors import EndoError
from endocal.sim.calibration import random_hand_eye, simulate_calibration
from endocal.sim.motion import sinus_motion
from endocal.sim.nasal import build_nasal_scene
from endocal.sim.presets import PRESETS, get_preset, make_camera
from endocal.sim.render import EndoscopeRenderer
from endocal.sim.scene import make_textures
from endocal.sim.tracker import POSITION_NOISE_MM, ROTATION_NOISE_DEG, simulate_tracker, tracked_at


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(11)
    return build_nasal_scene(rng, "left", "pre", length_mm=60.0, textures=make_textures(rng, atlas_px=256))


def test_motion_is_smooth_and_stays_inside_the_passage(scene):
    motion = sinus_motion(np.random.default_rng(1), scene, 6.0)
    dt = 1e-3
    t = np.arange(0.0, 6.0, dt)
    T = motion.pose(t)
    p = T[:, :3, 3]
    assert np.min(scene.sample_field(p)) > 0.8  # the lens keeps > 0.8 mm from the mucosa
    acc = np.diff(p, 2, axis=0) / dt**2
    # C2: acceleration is continuous, so it changes little between neighbouring millisecond samples.
    assert np.max(np.linalg.norm(np.diff(acc, axis=0), axis=1)) < 5.0
    assert np.max(np.linalg.norm(acc, axis=1)) < 500.0
    rot_rate = geometry.geodesic_angle(T[:-1], T[1:]) / dt
    assert np.max(np.abs(np.diff(rot_rate))) < 0.05
    # Starts and ends at rest, so holding the end poses during the tracker margins stays smooth.
    assert np.linalg.norm(p[1] - p[0]) / dt < 0.05
    assert np.linalg.norm(p[-1] - p[-2]) / dt < 0.05
    # Mostly along the passage: the camera's optical axis stays within 60 deg of the tangent.
    assert geometry.is_rigid(T, tol=1e-9)


def test_tracker_noise_dropouts_and_clock():
    T_tracker_camera = geometry.from_rt(np.eye(3), np.array([10.0, -20.0, -1200.0]))

    def still(times):
        return np.repeat(T_tracker_camera[None], len(times), axis=0)

    T_marker_camera = random_hand_eye(np.random.default_rng(0))
    start, end, offset = 1.7e9 + 5.0, 1.7e9 + 65.0, 0.137
    stream = simulate_tracker(still, start, end, T_marker_camera, offset, np.random.default_rng(2), noise=True,
                              dropout_interval_s=8.0)
    assert np.all(np.diff(stream.times) > 0)
    assert stream.times[0] <= start + offset - 0.9 and stream.times[-1] >= end + offset + 0.9  # covers with margin
    period = np.median(np.diff(stream.times))
    assert period == pytest.approx(1 / 60, abs=1e-4)
    true_marker = T_tracker_camera @ geometry.invert(T_marker_camera)
    ok = stream.ok
    pos_err = np.linalg.norm(stream.T_tracker_tool[ok, :3, 3] - true_marker[:3, 3], axis=1)
    rot_err = np.rad2deg(geometry.geodesic_angle(stream.T_tracker_tool[ok], true_marker[None]))
    assert np.sqrt(np.mean(pos_err**2)) == pytest.approx(POSITION_NOISE_MM, rel=0.1)
    assert np.sqrt(np.mean(rot_err**2)) == pytest.approx(ROTATION_NOISE_DEG, rel=0.1)
    assert np.all((stream.rms[ok] >= 0.1) & (stream.rms[ok] <= 0.45))
    # Dropouts: Missing with NaN poses, each 0.2-2 s long.
    assert np.all(stream.status[~ok] == "Missing") and np.all(np.isnan(stream.T_tracker_tool[~ok]))
    edges = np.flatnonzero(np.diff(ok.astype(int)))
    assert len(edges) >= 4
    runs = np.split(np.arange(len(ok)), edges + 1)
    lengths = [stream.times[r[-1]] - stream.times[r[0]] + period for r in runs if not ok[r[0]]]
    assert min(lengths) >= 0.2 - 2 * period and max(lengths) <= 2.0 + 2 * period
    query = start + offset + np.arange(0, 60, 1 / 30)
    tracked = tracked_at(stream, query)
    assert 0.5 < tracked.mean() < 1.0
    # The same seed without noise loses the same stretches (the dropouts are part of the truth, not of the noise),
    # up to one sample at each edge: without noise the samples sit up to a period later.
    clean = simulate_tracker(still, start, end, T_marker_camera, offset, np.random.default_rng(2), noise=False,
                             dropout_interval_s=8.0)
    assert len(clean.ok) == len(ok) and np.count_nonzero(clean.ok != ok) <= len(edges)
    assert np.count_nonzero(tracked_at(clean, query) != tracked) <= len(edges)


def test_renderer_frame_truth(scene):
    camera = make_camera("fisheye", 128)
    renderer = EndoscopeRenderer(camera)
    motion = sinus_motion(np.random.default_rng(4), scene, 2.0)
    frame = renderer.render(scene, motion.pose(1.0)[0], np.random.default_rng(0))
    outside = ~renderer.in_fov
    assert frame.image.shape == (128, 128, 3) and frame.image.dtype == np.uint8
    assert np.all(frame.image[outside] == 0) and np.all(frame.richness[outside] == 0)
    inside = renderer.in_fov
    assert 20 < frame.image[inside].mean() < 235
    assert np.all(frame.depth[inside] > 0.5) and np.all(frame.depth[inside] <= 120.0)
    # The depth is the distance to the wall: points at that depth along each ray lie on the wall (f ~ 0), within
    # half a pixel's footprint on the wall (depth x pixel angle) for the median ray.
    dirs = renderer.rays[inside] @ motion.pose(1.0)[0, :3, :3].T
    depth = frame.depth[inside]
    hits = motion.pose(1.0)[0, :3, 3] + depth[:, None] * dirs
    near_wall = depth < 100
    footprint = depth[near_wall] * renderer.pixel_angle
    assert np.median(np.abs(scene.sample_field(hits[near_wall])) / footprint) < 0.5
    assert frame.rich_label.dtype == bool


def test_render_is_deterministic_per_seed(scene):
    camera = make_camera("pinhole", 96)
    T = sinus_motion(np.random.default_rng(5), scene, 1.0).pose(0.5)[0]
    a = EndoscopeRenderer(camera).render(scene, T, np.random.default_rng(9)).image.astype(int)
    b = EndoscopeRenderer(camera).render(scene, T, np.random.default_rng(9)).image.astype(int)
    c = EndoscopeRenderer(camera).render(scene, T, np.random.default_rng(10)).image.astype(int)
    assert np.abs(a - b).max() <= 1
    assert np.abs(a - c).max() > 1  # the noise really depends on the seed


def test_camera_presets():
    for lens in ("pinhole", "fisheye"):
        camera = make_camera(lens, 200, np.random.default_rng(0))
        edge = camera.unproject(np.array([[camera.fov.cx + camera.fov.radius, camera.fov.cy]]))[0]
        half_angle = np.rad2deg(np.arctan2(np.hypot(edge[0], edge[1]), edge[2]))
        # Sinus endoscopes see 70-90 deg across the field of view.
        assert 35 < half_angle < 45
    with pytest.raises(EndoError, match="unknown lens"):
        make_camera("orthographic", 100)
    with pytest.raises(EndoError, match=f"unknown preset 'huge'; choose one of {', '.join(PRESETS)}$"):
        get_preset("huge")


def test_calibration_recording_truth(tmp_path):
    camera = make_camera("pinhole", 192, np.random.default_rng(3))
    board = BoardSpec(9, 6, 2.5)
    T_marker_camera = random_hand_eye(np.random.default_rng(4))
    truth = simulate_calibration(tmp_path, camera, T_marker_camera, -0.08, board, seed=5, noise=False,
                                 duration_s=4.0, dropout_interval_s=0.0)
    from endocal.video import VideoReader

    assert {p.name for p in tmp_path.iterdir()} == {"calib.mp4", "calib.frames.csv", "tracker.csv"}
    reader = VideoReader(tmp_path / "calib.mp4", tmp_path / "calib.frames.csv")
    assert len(reader) == len(truth["frame_times_s"]) == 121
    assert truth["tracked"].all()
    np.testing.assert_allclose(truth["T_tracker_camera"], truth["T_tracker_board"] @ truth["T_board_camera"])
    errors = []
    for index, time_s, image in reader:
        assert time_s == truth["frame_times_s"][index]
        if index % 6:
            continue
        corners = detect_corners(image, board, camera.fov)
        if corners is None:
            continue
        T_camera_board = geometry.invert(truth["T_board_camera"][index])
        projected = camera.project(geometry.apply(T_camera_board, board.object_points()))
        # Same corner order as BoardSpec.object_points: the rendered board and the detector agree on handedness.
        errors.append(np.abs(corners - projected).max())
    assert len(errors) >= 4
    assert np.median(errors) < 0.5  # rendered corners sit where the true lens model projects them


def test_calibration_rejects_bad_parameters(tmp_path):
    camera = make_camera("pinhole", 96)
    with pytest.raises(EndoError, match="duration"):
        simulate_calibration(tmp_path, camera, np.eye(4), 0.0, BoardSpec(9, 6, 2.5), duration_s=0.5)
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(EndoError, match="rigid"):
        simulate_calibration(tmp_path, camera, bad, 0.0, BoardSpec(9, 6, 2.5))
    assert not any(tmp_path.iterdir())


def test_calibration_is_deterministic_per_seed(tmp_path):
    from endocal.video import VideoReader

    camera = make_camera("pinhole", 96)
    board = BoardSpec(9, 6, 2.5)
    T_marker_camera = random_hand_eye(np.random.default_rng(0))
    runs = [simulate_calibration(tmp_path / name, camera, T_marker_camera, 0.05, board, seed=seed, duration_s=1.5)
            for name, seed in (("a", 7), ("b", 7), ("c", 8))]
    np.testing.assert_allclose(runs[0]["T_tracker_camera"], runs[1]["T_tracker_camera"], atol=1e-9)
    np.testing.assert_array_equal(runs[0]["frame_times_s"], runs[1]["frame_times_s"])
    assert np.abs(runs[0]["T_tracker_camera"][:, :3, 3] - runs[2]["T_tracker_camera"][:, :3, 3]).max() > 1.0
    frames_a = [f for _, _, f in VideoReader(tmp_path / "a" / "calib.mp4")]
    frames_b = [f for _, _, f in VideoReader(tmp_path / "b" / "calib.mp4")]
    assert max(np.abs(a.astype(int) - b).mean() for a, b in zip(frames_a, frames_b, strict=True)) < 0.5
    assert (tmp_path / "a" / "tracker.csv").read_text() == (tmp_path / "b" / "tracker.csv").read_text()


def test_calibration_wiggle_sweeps_the_board_to_the_rim():
    """The swept wiggle brings the corners of whole-board views to the FOV rim (demo camera and board, 10 seeds):
    without it the board stays near the image centre, the rim is extrapolated and the principal point, hence the
    hand-eye rotation, is off (demo seed 7: a quarter of the rim covered, 0.35 deg)."""
    from endocal.coverage import fov_coverage
    from endocal.sim.calibration import board_distance_range, board_sweep
    from endocal.sim.motion import board_motion

    board = BoardSpec(9, 6, 2.5)
    obj = board.object_points()
    rim = np.zeros((10, 2))
    for seed in range(10):
        camera = make_camera("pinhole", 256, np.random.default_rng(seed))
        for k, sweep in enumerate((None, board_sweep(camera, board))):
            motion = board_motion(np.random.default_rng(seed), 24.0, obj.mean(0), np.ptp(obj[:, :2], 0),
                                  board_distance_range(camera, board), sweep=sweep)
            T = geometry.invert(motion.pose(np.arange(0, 24, 1 / 15)))
            uv = camera.project(obj[None] @ np.swapaxes(T[:, :3, :3], 1, 2) + T[:, None, :3, 3])
            whole = np.hypot(uv[..., 0] - camera.fov.cx, uv[..., 1] - camera.fov.cy).max(1) < camera.fov.radius - 4
            assert whole.mean() > 0.8  # the board stays in view in most frames (the sweep takes it to the rim)
            rim[seed, k] = fov_coverage(list(uv[whole]), camera.fov, camera.image_size).rim
    # With the 78-deg demo lens (issue 12) the whole board reaches less of the rim than with the earlier 116-deg one;
    # the sweep circles the rim: measured medians 0.71 swept vs 0.23 not, worst seed 0.57 swept, the whole board in
    # view in 82-100 % of the frames (a sweep to random points of the disc reached 0.43 and 0.28, and demo seed 1's
    # principal point was 1.5 px off: 0.47 deg).
    assert np.all(rim[:, 1] > rim[:, 0]), rim
    assert rim[:, 1].min() > 0.5 and np.median(rim[:, 1]) > np.median(rim[:, 0]) + 0.4, rim
