"""Per-sequence clock check (endocal.clock): Sampson distances, the epipolar offset search on synthetic tracks,
and build-dataset on a simulated session whose second sequence's clock was shifted (endocal.sim clock_shifts)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from endocal import geometry as g
from endocal.clock import (
    AT_EDGE,
    FEW_PAIRS,
    STILL,
    ClockEstimate,
    ClockUnmeasured,
    PairTracks,
    estimate_offset,
    sampson_px,
)
from endocal.tracking.stream import PoseStream

K = np.array([[60.0, 0, 79.5], [0, 60.0, 79.5], [0, 0, 1]])


def test_sampson_distance_is_zero_on_the_epipolar_geometry_and_the_pixel_offset_across_it():
    # Points seen from two poses satisfy x_b^T [t]x R x_a = 0; moving x_b by 1 px across its epipolar line (in a
    # pure sideways translation along x the lines are horizontal) gives a distance of 1/sqrt(2) px, half in each
    # image, and moving it along the line gives 0.
    rng = np.random.default_rng(0)
    points = rng.uniform([-5, -5, 8], [5, 5, 20], (1, 50, 3))
    T_b_a = g.from_rt(g.rotvec_to_matrix(np.array([0.05, -0.02, 0.1])), np.array([1.0, 0.5, -0.3]))
    x_a = points / points[..., 2:]
    in_b = points @ T_b_a[:3, :3].T + T_b_a[:3, 3]
    x_b = in_b / in_b[..., 2:]
    t = T_b_a[:3, 3]
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ T_b_a[:3, :3]
    assert np.abs(sampson_px(E[None], x_a, x_b, 60.0)).max() < 1e-9
    E_side = np.array([[0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # t = (1, 0, 0), R = I
    x_b_side = x_a + np.array([0.3, 1 / 60.0, 0])
    assert sampson_px(E_side[None], x_a, x_b_side, 60.0) == pytest.approx(np.full((1, 50), 1 / np.sqrt(2)))


def _stream(times: np.ndarray, T_tracker_marker: np.ndarray) -> PoseStream:
    n = len(times)
    return PoseStream("Endoscope", times, T_tracker_marker, np.ones(n, bool), np.full(n, "OK", object),
                      np.full(n, np.nan), np.arange(n))


def _smooth_trajectory(rng: np.random.Generator, t0: float, t1: float):
    """A smooth random camera trajectory ``T_world_camera(t)`` over [t0, t1]: rotations of a few deg/s and
    translations of a few mm/s, as a slow handheld scope."""
    knots = np.linspace(t0 - 1.0, t1 + 1.0, 40)
    control = np.cumsum(rng.normal(0, 1, (40, 6)), axis=0) * np.array([0.02, 0.02, 0.02, 0.6, 0.6, 0.6])
    fine = np.arange(knots[0], knots[-1], 0.005)
    kernel = np.exp(-0.5 * (np.arange(-60, 61) * 0.005 / 0.1) ** 2)
    kernel /= kernel.sum()
    pose6 = np.stack([np.convolve(np.interp(fine, knots, control[:, k]), kernel, "same") for k in range(6)], 1)

    def T_world_camera(t: np.ndarray) -> np.ndarray:
        return g.pose6d_to_matrix(np.stack([np.interp(t, fine, pose6[:, k]) for k in range(6)], 1))

    return T_world_camera


@pytest.mark.parametrize("true_offset_s", [-0.12, 0.0, 0.043])
def test_epipolar_search_recovers_a_known_offset_near_walls(true_offset_s):
    # Points 6-20 mm in front of the camera (a cavity wall: parallax as large as the rotation's image motion),
    # tracked between frames 4, 8 and 15 frames apart with 0.1 px noise and 5 % gross mismatches; the tracker runs
    # at 60 Hz on its own clock, tracker = capture + offset. Searched from 40 ms off the truth.
    rng = np.random.default_rng(1)
    T_marker_camera = g.from_rt(g.rotvec_to_matrix(np.array([0.2, -0.1, 0.4])), np.array([3.0, -2.0, 150.0]))
    T_world_camera = _smooth_trajectory(rng, 100.0, 110.0)
    frame_times = 100.0 + np.arange(240) / 30.0
    first = np.repeat(np.arange(0, 225, 2), 3)
    second = first + np.tile([4, 8, 15], first.size // 3)
    T_world_a, T_world_b = T_world_camera(frame_times[first]), T_world_camera(frame_times[second])
    ray = np.concatenate([rng.uniform(-0.6, 0.6, (first.size, 60, 2)), np.ones((first.size, 60, 1))], -1)
    p_world = np.einsum("pij,pnj->pni", T_world_a[:, :3, :3], ray * rng.uniform(6, 20, (first.size, 60, 1)))
    p_world += T_world_a[:, None, :3, 3]
    T_b_world = g.invert(T_world_b)
    p_b = np.einsum("pij,pnj->pni", T_b_world[:, :3, :3], p_world) + T_b_world[:, None, :3, 3]
    x_b = p_b / p_b[..., 2:]
    x_b[..., :2] += rng.normal(0, 0.1 / K[0, 0], x_b[..., :2].shape)
    gross = rng.random(x_b.shape[:2]) < 0.05
    x_b[gross, :2] += rng.normal(0, 5 / K[0, 0], (np.count_nonzero(gross), 2))
    tracks = PairTracks(first, second, ray, x_b, np.ones(x_b.shape[:2], bool))
    t_log = np.arange(98.0, 112.0, 1 / 60.0)
    stream = _stream(t_log, T_world_camera(t_log - true_offset_s) @ g.invert(T_marker_camera))
    est = estimate_offset(tracks, frame_times, stream, T_marker_camera, K, true_offset_s + 0.04)
    assert isinstance(est, ClockEstimate) and abs(est.offset_s - true_offset_s) < 1e-3, est
    assert 0 < est.std_s < 2e-3 and est.pairs == first.size and est.residual_px < 0.2
    # A camera that stands still cannot tell its clock.
    still = dataclasses.replace(tracks, x_b=ray + 1e-5)
    assert estimate_offset(still, frame_times, stream, T_marker_camera, K, 0.0) == ClockUnmeasured(STILL)
    if true_offset_s == 0.0:
        # A restarted capture moves the clock by more than the first search's 0.5 s: the wide search finds it, and
        # an offset beyond that as well says so instead of giving nothing.
        far = estimate_offset(tracks, frame_times, stream, T_marker_camera, K, true_offset_s + 0.7)
        assert isinstance(far, ClockEstimate) and abs(far.offset_s - true_offset_s) < 1e-3, far
        beyond = estimate_offset(tracks, frame_times, stream, T_marker_camera, K, true_offset_s + 2.0)
        assert beyond == ClockUnmeasured(AT_EDGE), beyond
        few = dataclasses.replace(tracks, first=first[:30], second=second[:30], x_a=ray[:30], x_b=x_b[:30],
                                  used=tracks.used[:30])
        assert estimate_offset(few, frame_times, stream, T_marker_camera, K, 0.0) == ClockUnmeasured(FEW_PAIRS)


@pytest.mark.slow
def test_build_dataset_reports_a_shifted_sequence_clock(tmp_path):
    # A restarted capture card: S02's tracker clock is 0.2 s off the calibration's. build-dataset (with the true
    # calibration) must report every sequence's own offset, consistent with the truth within three of its standard
    # errors, warn about S02 and about no other. Sequences of 8 s (240 frames), the calibration recording cut short
    # (not used here). On such short, slowly turning sequences the tracker's noise leaves 5-50 ms of error
    # (docs/tuning.md), so a 40 ms change is not always told from it; 0.2 s is.
    from endocal.artifacts import header, write_json
    from endocal.dataset.build import BuildConfig, build_dataset
    from endocal.sim.presets import PRESETS
    from endocal.sim.session import load_truth, simulate_session

    preset = dataclasses.replace(PRESETS["tiny"], frames=(240, 240), image_size=160, calib_duration_s=1.5)
    session = simulate_session(tmp_path / "session", preset, seed=0, clock_shifts={"S02_L_pre": 0.2})
    truth = load_truth(tmp_path / "session")
    doc = header("endo.handeye", 1)
    doc.update({"T_marker_camera": truth["T_marker_camera"], "time_offset_s": truth["time_offset_s"]})
    handeye = write_json(tmp_path / "handeye.json", doc)
    camera = truth["camera"].save(tmp_path / "camera.json")
    result = build_dataset(session, camera, handeye, tmp_path / "ds", BuildConfig())
    shards = {s["sequence"]: s for s in json.loads((tmp_path / "ds" / "manifest.json").read_text())["shards"]}
    report = {s.sequence: (s.clock, truth["sequences"][s.sequence]["time_offset_s"]) for s in result.sequences}
    for sequence, (clock, true_offset) in report.items():
        assert isinstance(clock, ClockEstimate) and clock.std_s < 0.06, report
        assert abs(clock.offset_s - true_offset) < 3 * clock.std_s, report
        assert shards[sequence]["clock_check"]["offset_s"] == pytest.approx(clock.offset_s)
        assert shards[sequence]["time_offset_s"] == truth["time_offset_s"]
    assert truth["sequences"]["S02_L_pre"]["time_offset_s"] == pytest.approx(truth["time_offset_s"] + 0.2)
    assert [w.split(":")[0] for w in result.warnings] == ["S02_L_pre"], (result.warnings, report)
    # Off, nothing is estimated.
    off = build_dataset(session, camera, handeye, tmp_path / "ds", BuildConfig(clock_check=False))
    assert all(s.clock is None for s in off.sequences) and not off.warnings


def test_simulator_refuses_a_clock_shift_for_an_unknown_sequence(tmp_path):
    from endocal.errors import EndoError
    from endocal.sim.session import simulate_session

    with pytest.raises(EndoError, match="unknown sequences S09_L_pre"):
        simulate_session(tmp_path / "a", "tiny", clock_shifts={"S09_L_pre": 0.04})
    assert list(tmp_path.iterdir()) == []


def test_an_estimate_without_an_uncertainty_is_judged_against_the_floor():
    """max(nan, 8 ms) is nan, and no gap is larger than 3 x nan: a NaN std used to silence the warning."""
    from endocal.dataset.build import CLOCK_SCATTER_S, clock_disagrees

    assert clock_disagrees(ClockEstimate(0.300, float("nan"), 60, 0.4), 0.0)
    assert not clock_disagrees(ClockEstimate(0.9 * 3 * CLOCK_SCATTER_S, float("nan"), 60, 0.4), 0.0)
    assert clock_disagrees(ClockEstimate(0.300, 0.05, 60, 0.4), 0.0)
    assert not clock_disagrees(ClockEstimate(0.300, 0.2, 60, 0.4), 0.0)
