"""Interpolation inside OK segments, the coarse angular-speed offset and the joint offset + hand-eye refinement."""

from __future__ import annotations

import numpy as np
import pytest

from endocal import geometry
from endocal.errors import EndoError
from endocal.handeye import refine_offset_handeye
from endocal.sync import coarse_offset, interpolate_poses, smooth_stream
from endocal.tracking import PoseStream


def _motion(tau: np.ndarray) -> np.ndarray:
    """A brisk hand-held wiggle (up to ~90 deg/s, 40 mm amplitude)."""
    w = 2 * np.pi * tau
    rotvec = np.stack([0.5 * np.sin(0.9 * w), 0.4 * np.sin(1.3 * w + 1), 0.3 * np.sin(0.6 * w + 2)], 1)
    t = np.stack([40 * np.sin(0.8 * w), 30 * np.cos(1.1 * w), -1400 + 20 * np.sin(0.5 * w)], 1)
    return geometry.pose6d_to_matrix(np.concatenate([rotvec, t], 1))


def _stream(times: np.ndarray, T: np.ndarray, ok: np.ndarray | None = None) -> PoseStream:
    n = times.size
    ok = np.ones(n, bool) if ok is None else ok
    T = T.copy()
    T[~ok] = np.nan
    return PoseStream("Endoscope", times, T, ok, np.array(["OK"] * n, object), np.zeros(n), np.arange(n), {})


def test_interpolation_respects_segments_gaps_and_ends() -> None:
    times = np.arange(0, 3, 1 / 60)
    ok = np.ones(times.size, bool)
    ok[60:66] = False  # a dropout
    times = np.where(times > 2.0, times + 0.2, times)  # a 0.2 s hole in the log after 2 s
    stream = _stream(times, _motion(times), ok)
    query = np.linspace(-0.5, 3.5, 4001)
    T, valid = interpolate_poses(stream, query)
    assert not np.any(valid[(query > times[59]) & (query < times[66])])  # never across non-OK samples
    assert not np.any(valid[(query > 2.0 + 1e-9) & (query < times[times > 2.0][0] - 1e-9)])  # never across the gap
    assert not np.any(valid[(query < 0) | (query > times[-1])])  # never extrapolated
    assert np.all(np.isnan(T[~valid]))
    T_knots, ok_knots = interpolate_poses(stream, times[ok])
    assert ok_knots.all()
    np.testing.assert_allclose(T_knots, stream.T_tracker_tool[ok], atol=1e-9)


def test_a_20_hz_tracker_with_host_jitter_is_one_segment_and_a_missed_sample_a_gap() -> None:
    rng = np.random.default_rng(0)
    times = np.arange(0, 10, 1 / 20) + rng.uniform(-0.002, 0.002, 200)  # Vega at 20 Hz, host-clock jitter
    times = np.delete(times, 120)  # one sample missed: 100 ms
    stream = _stream(times, _motion(times))
    query = np.arange(0.1, 9.9, 1 / 30)
    _, valid = interpolate_poses(stream, query)
    hole = (query > times[119]) & (query < times[120])
    assert valid[~hole].all() and not valid[hole].any()


def test_spline_beats_slerp_lerp_during_brisk_motion() -> None:
    times = np.arange(0, 4, 1 / 60)
    stream = _stream(times, _motion(times))
    query = np.linspace(0.1, 3.9, 3000)
    truth = _motion(query)
    errors = {}
    for method in ("spline", "linear"):
        T, valid = interpolate_poses(stream, query, method=method)
        assert valid.all()
        errors[method] = (np.degrees(geometry.geodesic_angle(T, truth)).max(),
                          np.linalg.norm(T[:, :3, 3] - truth[:, :3, 3], axis=1).max())
    # Measured: spline 0.002 deg / 0.001 mm, slerp+lerp 0.05 deg / 0.08 mm at 60 Hz.
    assert errors["spline"][0] < errors["linear"][0] / 5 and errors["spline"][1] < errors["linear"][1] / 5
    assert errors["spline"][0] < 0.01 and errors["spline"][1] < 0.01


def _slow_motion(tau: np.ndarray) -> np.ndarray:
    """Handheld endoscope-like motion: ~15 deg/s turns and ~10 mm/s advance, 1.4 m from the tracker."""
    w = 2 * np.pi * tau
    rotvec = np.stack([0.12 * np.sin(0.35 * w), 0.1 * np.sin(0.5 * w + 1), 0.08 * np.sin(0.25 * w + 2)], 1)
    t = np.stack([6 * np.sin(0.3 * w), 5 * np.cos(0.4 * w), -1400 + 8 * np.sin(0.2 * w)], 1)
    return geometry.pose6d_to_matrix(np.concatenate([rotvec, t], 1))


@pytest.mark.parametrize("method", ["spline", "linear"])
def test_all_segments_at_once_equal_scipy_per_segment_bit_for_bit(method: str) -> None:
    """PoseInterpolator fits every segment together; each must be scipy's RotationSpline + natural CubicSpline (or
    slerp + lerp) of that segment alone, to the last bit, with segments of 1, 2, 3 and many samples."""
    from scipy.interpolate import CubicSpline
    from scipy.spatial.transform import Rotation, RotationSpline

    from endocal.sync import PoseInterpolator, ok_segments

    rng = np.random.default_rng(3)
    times = np.cumsum(rng.uniform(0.003, 0.005, 6000))
    T = _motion(times)
    T[:, :3, 3] += rng.normal(0, 0.25, (times.size, 3))
    ok = rng.random(times.size) > 0.03  # scattered single dropouts: ~180 segments
    ok[[100, 102, 104, 105, 107]] = False  # segments of one and two samples
    stream = _stream(times, T, ok)
    query = np.sort(np.concatenate([rng.uniform(times[0] - 0.1, times[-1] + 0.1, 20000), times]))
    T_all, valid = PoseInterpolator(stream, method=method)(query)
    expected = np.full_like(T_all, np.nan)
    for seg in ok_segments(stream):
        t_seg, T_seg = times[seg], T[seg]
        inside = (query >= t_seg[0]) & (query <= t_seg[-1])
        rotations = Rotation.from_matrix(T_seg[:, :3, :3])
        if seg.size == 1:
            expected[inside] = geometry.from_rt(rotations.as_matrix()[0], T_seg[0, :3, 3])
        elif method == "spline" and seg.size >= 3:
            expected[inside] = geometry.from_rt(RotationSpline(t_seg, rotations)(query[inside]).as_matrix(),
                                                CubicSpline(t_seg, T_seg[:, :3, 3], bc_type="natural")(query[inside]))
        else:
            k = np.clip(np.searchsorted(t_seg, query[inside], side="right") - 1, 0, seg.size - 2)
            u = (query[inside] - t_seg[k]) / (t_seg[k + 1] - t_seg[k])
            delta = (rotations[k].inv() * rotations[k + 1]).as_rotvec()
            R = (rotations[k] * Rotation.from_rotvec(delta * u[:, None])).as_matrix()
            p = T_seg[:, :3, 3]
            expected[inside] = geometry.from_rt(R, p[k] + u[:, None] * (p[k + 1] - p[k]))
    assert np.array_equal(valid, ~np.isnan(expected[:, 0, 0]))
    assert T_all.tobytes() == expected.tobytes()


def test_segment_splines_do_not_depend_on_how_segments_are_grouped() -> None:
    from scipy.spatial.transform import Rotation

    from endocal.segment_splines import SegmentSplines

    rng = np.random.default_rng(5)
    sizes = rng.integers(3, 40, 50)
    times = np.cumsum(rng.uniform(0.003, 0.005, sizes.sum()))
    T = _motion(times)
    first = np.concatenate(([0], np.cumsum(sizes)[:-1]))
    args = (times, Rotation.from_matrix(T[:, :3, :3]), T[:, :3, 3], first, first + sizes - 1)
    whole, grouped = SegmentSplines.fit(*args), SegmentSplines.fit(*args, chunk=64)
    inside = np.ones(len(times) - 1, bool)
    inside[first[1:] - 1] = False  # the rows between two segments are unused
    assert np.array_equal(whole.rotvec_coeff[:, inside], grouped.rotvec_coeff[:, inside])
    assert np.array_equal(whole.translation_coeff[:, inside], grouped.translation_coeff[:, inside])


def test_smoothing_is_exact_for_constant_velocity_up_to_segment_ends() -> None:
    times = 5.0 + np.arange(0, 2, 1 / 60)
    ok = np.ones(times.size, bool)
    ok[50:55] = False
    velocity = np.array([0.05, -0.02, 0.08, 4.0, -7.0, 12.0])  # rad/s and mm/s, one screw motion
    T = geometry.pose6d_to_matrix(velocity[None] * (times - 5.0)[:, None])
    T_start = geometry.from_rt(geometry.rotvec_to_matrix(np.array([0.3, 1.0, -0.2])), np.array([10.0, 5.0, -900.0]))
    stream = _stream(times, T_start @ T, ok)
    smoothed = smooth_stream(stream, 0.03)
    np.testing.assert_allclose(smoothed.T_tracker_tool[ok], stream.T_tracker_tool[ok], atol=1e-9)
    assert np.all(np.isnan(smoothed.T_tracker_tool[~ok]))
    assert smooth_stream(stream, 0.0) is stream


def test_smoothing_removes_tracker_noise_without_mixing_segments() -> None:
    rng = np.random.default_rng(3)
    times = np.arange(0, 20, 1 / 60)
    truth = _slow_motion(times)
    noise = geometry.pose6d_to_matrix(np.concatenate([rng.normal(0, np.radians(0.2) / np.sqrt(3), (times.size, 3)),
                                                      rng.normal(0, 0.25 / np.sqrt(3), (times.size, 3))], 1))
    ok = np.ones(times.size, bool)
    ok[600:602] = False  # a 33 ms dropout, inside the kernel's reach; the pose jumps by 5 mm across it
    measured = truth @ noise
    measured[602:, :3, 3] += 5.0
    truth[602:, :3, 3] += 5.0
    stream = _stream(times, measured, ok)
    smoothed = smooth_stream(stream, 0.03).T_tracker_tool

    def rms(T: np.ndarray) -> tuple[float, float]:
        return (float(np.sqrt(np.mean(np.degrees(geometry.geodesic_angle(T[ok], truth[ok])) ** 2))),
                float(np.sqrt(np.mean(np.sum((T[ok, :3, 3] - truth[ok, :3, 3]) ** 2, axis=1)))))

    (raw_deg, raw_mm), (smooth_deg, smooth_mm) = rms(measured), rms(smoothed)
    # A 30 ms kernel at 60 Hz averages ~6 samples: noise / 2.5 in the interior, less at the segment ends.
    assert smooth_deg < raw_deg / 2 and smooth_mm < raw_mm / 2
    edge = [599, 602]  # last sample before and first after the dropout: never averaged with the other side
    assert np.all(np.linalg.norm(smoothed[edge, :3, 3] - truth[edge, :3, 3], axis=1) < 0.5)


def _recording(offset_s: float, rot_noise_deg: float = 0.2, pos_noise_mm: float = 0.25, seed: int = 0):
    """Board poses in a 30 fps camera and a noisy 60 Hz marker stream; tracker time = capture time + offset."""
    rng = np.random.default_rng(seed)
    X = geometry.from_rt(geometry.rotvec_to_matrix(np.array([0.3, -0.2, 0.9])), np.array([12.0, -25.0, 150.0]))
    Z = geometry.from_rt(geometry.rotvec_to_matrix(np.array([2.0, 0.4, -0.3])), np.array([-60.0, 40.0, -1400.0]))
    T_board_camera = geometry.from_rt(np.eye(3), np.array([10.0, 6.0, -45.0]))

    def T_tracker_marker(tau: np.ndarray) -> np.ndarray:
        # The camera wiggles about the board; its marker follows through the hand-eye.
        return Z @ _motion(tau) @ geometry.invert(_motion(np.zeros(1))[0]) @ T_board_camera @ geometry.invert(X)

    frame_times = 1.7e9 + np.arange(0, 12, 1 / 30)  # epoch times: float64 keeps only ~0.2 us here
    T_camera_board = geometry.invert(geometry.invert(Z) @ T_tracker_marker(frame_times - 1.7e9) @ X)
    t_tracker = np.arange(frame_times[0] + offset_s - 1, frame_times[-1] + offset_s + 1, 1 / 60)
    noise = geometry.pose6d_to_matrix(np.concatenate([rng.normal(0, np.radians(rot_noise_deg), (t_tracker.size, 3)),
                                                      rng.normal(0, pos_noise_mm, (t_tracker.size, 3))], 1))
    stream = _stream(t_tracker, T_tracker_marker(t_tracker - offset_s - 1.7e9) @ noise)
    return frame_times, T_camera_board, stream, X, Z


@pytest.mark.parametrize("offset_s", [-0.19, 0.037, 0.152])
def test_coarse_then_joint_offset_recovers_truth(offset_s: float) -> None:
    frame_times, T_camera_board, stream, X, Z = _recording(offset_s)
    coarse = coarse_offset(frame_times, T_camera_board[:, :3, :3], stream, search_s=2.0)
    assert abs(coarse.offset_s - offset_s) < 0.010 and coarse.peak > 0.9
    assert coarse.lags_s[np.nanargmax(coarse.correlation)] == pytest.approx(offset_s, abs=0.011)
    X0 = X @ geometry.pose6d_to_matrix(np.array([0.01, -0.01, 0.01, 1.0, -1.0, 2.0]))
    joint = refine_offset_handeye(stream, frame_times, T_camera_board, coarse.offset_s, X0, Z)
    assert abs(joint.time_offset_s - offset_s) < 0.001
    assert 0 < joint.time_offset_std_s < 0.001
    assert np.degrees(geometry.geodesic_angle(joint.T_marker_camera, X)) < 0.1
    assert np.linalg.norm(joint.T_marker_camera[:3, 3] - X[:3, 3]) < 0.5


def test_a_few_flipped_board_poses_do_not_hide_the_offset() -> None:
    frame_times, T_camera_board, stream, _, _ = _recording(0.152)
    flipped = T_camera_board.copy()
    flip = geometry.from_rt(geometry.rotvec_to_matrix(np.array([np.radians(50), 0, 0])), np.zeros(3))
    for i in (40, 125, 200, 310):  # the IPPE ambiguity: the board's normal mirrored about the line of sight
        flipped[i] = flip @ flipped[i]
    coarse = coarse_offset(frame_times, flipped[:, :3, :3], stream, search_s=2.0)
    assert abs(coarse.offset_s - 0.152) < 0.010


def test_an_offset_beyond_the_search_range_is_refused() -> None:
    frame_times, T_camera_board, stream, _, _ = _recording(0.152)
    with pytest.raises(EndoError, match="widen the offset search range"):
        coarse_offset(frame_times, T_camera_board[:, :3, :3], stream, search_s=0.1)


def test_too_little_rotation_speed_variation_is_refused() -> None:
    frame_times = np.arange(0, 5, 1 / 30)
    R = np.repeat(np.eye(3)[None], frame_times.size, axis=0)
    stream = _stream(frame_times, geometry.from_rt(R, np.zeros((frame_times.size, 3))))
    with pytest.raises(EndoError, match="brisk"):
        coarse_offset(frame_times, R, stream)
