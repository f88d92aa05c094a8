"""Evaluation metrics against known truth: evo's RPE, exact constructions, and published definitions."""

from __future__ import annotations

import numpy as np
import pytest

from endocal.geometry import (
    from_rt,
    matrix_to_pose6d,
    poses_from_steps,
    rotvec_to_matrix,
    steps_from_poses,
)
from endotrain.eval import metrics


def random_trajectory(rng: np.random.Generator, n: int, step_mm: float = 1.0, step_rad: float = 0.03) -> np.ndarray:
    """A random walk of poses (n, 4, 4): each step a random rotation and translation of the given size."""
    steps = from_rt(rotvec_to_matrix(rng.normal(0, step_rad, (n - 1, 3))), rng.normal(0, step_mm, (n - 1, 3)))
    return poses_from_steps(np.eye(4), steps)


def test_window_rpe_equals_evo_rpe_with_disjoint_windows() -> None:
    evo_metrics = pytest.importorskip("evo.core.metrics")
    from evo.core.trajectory import PosePath3D

    rng = np.random.default_rng(1)
    T_true = random_trajectory(rng, 97)
    T_pred = T_true @ from_rt(rotvec_to_matrix(rng.normal(0, 0.02, (97, 3))), rng.normal(0, 0.5, (97, 3)))
    w = 8
    starts = np.arange(0, 97 - w, w)  # disjoint windows: 0, 8, 16, ...

    # Window RPE from the step actions of each window of the one chained trajectory.
    pred_steps = np.stack([matrix_to_pose6d(steps_from_poses(T_pred[t:t + w + 1])) for t in starts])
    true_steps = np.stack([matrix_to_pose6d(steps_from_poses(T_true[t:t + w + 1])) for t in starts])
    trans, rot = metrics.window_rpe(pred_steps, true_steps, w)
    trans_traj, rot_traj = metrics.trajectory_window_rpe(T_pred, T_true, starts, w)

    ref, est = PosePath3D(poses_se3=list(T_true)), PosePath3D(poses_se3=list(T_pred))
    evo_t = evo_metrics.RPE(evo_metrics.PoseRelation.translation_part, delta=w,
                            delta_unit=evo_metrics.Unit.frames, all_pairs=False)
    evo_t.process_data((ref, est))
    evo_r = evo_metrics.RPE(evo_metrics.PoseRelation.rotation_angle_rad, delta=w,
                            delta_unit=evo_metrics.Unit.frames, all_pairs=False)
    evo_r.process_data((ref, est))
    assert len(evo_t.error) == len(starts) == 12
    np.testing.assert_allclose(trans, evo_t.error, rtol=0, atol=1e-9)
    np.testing.assert_allclose(rot, evo_r.error, rtol=0, atol=1e-9)
    np.testing.assert_allclose(trans_traj, evo_t.error, rtol=0, atol=1e-9)
    np.testing.assert_allclose(rot_traj, evo_r.error, rtol=0, atol=1e-9)


def test_window_rpe_of_known_perturbations() -> None:
    rng = np.random.default_rng(2)
    T_true = random_trajectory(rng, 40)
    w, k = 5, 8
    starts = np.arange(0, 40 - k)
    true_steps = np.stack([steps_from_poses(T_true[t:t + k + 1]) for t in starts])
    # A translation offset d on the first step moves the chained end by exactly d (expressed in frame t).
    offset = np.array([0.3, -0.4, 1.2])
    pred = true_steps.copy()
    pred[:, 0, :3, 3] += offset
    trans, rot = metrics.window_rpe(pred, true_steps, w)
    np.testing.assert_allclose(trans, np.linalg.norm(offset), atol=1e-12)
    np.testing.assert_allclose(rot, 0.0, atol=1e-12)
    # A rotation by angle a appended at step w gives a rotation error a and no translation error.
    pred = true_steps.copy()
    pred[:, w - 1] = pred[:, w - 1] @ from_rt(rotvec_to_matrix(np.array([0.0, 0.05, 0.0])), np.zeros(3))
    trans, rot = metrics.window_rpe(pred, true_steps, w)
    np.testing.assert_allclose(rot, 0.05, atol=1e-12)
    np.testing.assert_allclose(trans, 0.0, atol=1e-12)
    # Steps after w do not count.
    pred = true_steps.copy()
    pred[:, w:, :3, 3] += 10.0
    assert np.abs(metrics.window_rpe(pred, true_steps, w)[0]).max() < 1e-12
    with pytest.raises(ValueError, match="longer than the predicted horizon"):
        metrics.window_rpe(pred, true_steps, k + 1)


def test_scorable_starts_skip_windows_crossing_gaps() -> None:
    estimated = np.ones(30, bool)
    estimated[[10, 11]] = False
    cand = np.arange(0, 22)
    got = metrics.scorable_starts(cand, estimated, 8)
    # A window t..t+8 is scorable iff it contains neither 10 nor 11.
    expected = [t for t in cand if not (t <= 11 and t + 8 >= 10) and t + 8 < 30]
    assert got.tolist() == expected
    assert metrics.scorable_starts(np.array([25]), estimated, 8).tolist() == []


def test_runs_and_window_frames() -> None:
    mask = np.zeros(20, bool)
    mask[2:11] = mask[14:15] = mask[18:] = True
    assert metrics.runs(mask) == [(2, 11), (14, 15), (18, 20)]
    assert metrics.runs(np.zeros(5, bool)) == []
    frames = metrics.frames_of_windows(np.array([0, 4]), 3, 10)
    assert np.flatnonzero(frames).tolist() == [0, 1, 2, 3, 4, 5, 6, 7]


def test_window_scores_follow_the_paper() -> None:
    texture = np.arange(20, dtype=float)
    brightness = np.r_[np.zeros(10), np.full(10, 50.0)]
    starts = np.array([0, 5, 11])
    tex, ill = metrics.window_scores(texture, brightness, starts, 8)
    assert tex.tolist() == [0.0, 5.0, 11.0]  # source image I_t
    assert ill.tolist() == [0.0, 50.0, 0.0]  # |b[t+8] - b[t]|


def test_quartile_bins_over_the_global_distribution() -> None:
    scores = np.arange(100, dtype=float)[::-1]
    ranks = metrics.score_ranks(scores)
    bins = metrics.quartile_bins(scores)
    assert bins.low(ranks).sum() == 25 and bins.high(ranks).sum() == 25
    assert (bins.low_max, bins.high_min) == (24.0, 75.0)
    errors = np.r_[np.full(50, 3.0), np.full(50, 1.0)]
    cmp = metrics.compare_bins(errors, ranks, bins)
    assert (cmp.low.mean, cmp.high.mean, cmp.delta) == (1.0, 3.0, 2.0)
    assert cmp.low.n == cmp.high.n == 25
    # A method scoring only some windows is binned with the global ranks, not its own.
    part = metrics.compare_bins(errors[:60], ranks[:60], bins)
    assert part.low.n == 0 and part.high.n == 25


def test_quartile_bins_hold_a_quarter_also_where_scores_tie() -> None:
    # Frozen frames: 40 % of the illumination changes are exactly 0; all-equal scores. By value, every tied window
    # joined the bin (40 % in the "bottom 25 %"; both bins all 100 windows, one set, |High - Low| a silent 0).
    for scores in (np.r_[np.zeros(40), np.arange(1.0, 61.0)], np.full(100, 2.0)):
        ranks = metrics.score_ranks(scores)
        bins = metrics.quartile_bins(scores)
        low, high = bins.low(ranks), bins.high(ranks)
        assert low.sum() == high.sum() == 25 and not (low & high).any()
    assert metrics.quartile_bins(np.zeros(0)).count == 0


def test_summary_statistics() -> None:
    s = metrics.error_summary(np.array([1.0, 2.0, 3.0, 6.0]))
    assert (s.mean, s.std, s.n) == (3.0, pytest.approx(np.std([1, 2, 3, 6])), 4)
    assert metrics.error_summary(np.zeros(0)).n == 0


def test_absolute_trajectory_error_recovers_a_similarity() -> None:
    rng = np.random.default_rng(3)
    T_true = random_trajectory(rng, 50)
    R = rotvec_to_matrix(np.array([0.2, -0.5, 0.9]))
    T_est = T_true.copy()
    T_est[:, :3, 3] = (T_true[:, :3, 3] @ R.T) * 2.5 + np.array([1.0, 2.0, 3.0])
    sim = metrics.absolute_trajectory_error(T_est, T_true, with_scale=True)
    assert sim.ate_rmse_mm < 1e-9
    assert sim.scale == pytest.approx(1 / 2.5, rel=1e-9)
    assert metrics.absolute_trajectory_error(T_est, T_true, with_scale=False).ate_rmse_mm > 1.0
    # Drift: a constant 1 mm/step bias along x over a path of known length.
    T_drift = T_true.copy()
    T_drift[:, 0, 3] += 0.1 * np.arange(50)
    ate = metrics.absolute_trajectory_error(T_drift, T_true)
    path = np.linalg.norm(np.diff(T_true[:, :3, 3], axis=0), axis=1).sum()
    assert ate.drift_per_100mm == pytest.approx(100 * 4.9 / path)


def test_window_disagreement_and_spearman() -> None:
    rng = np.random.default_rng(4)
    n, k = 60, 8
    T_true = random_trajectory(rng, n)
    starts = np.arange(0, n - k)
    true_steps = np.stack([steps_from_poses(T_true[t:t + k + 1]) for t in starts])
    dis, err = metrics.window_disagreement(T_true[starts], true_steps, starts, T_true, n)
    ok = np.isfinite(dis)
    # Frame 0 is predicted by no window, frames 1 and n - 1 by one only: no spread there.
    assert ok.sum() == n - 3 and not ok[[0, 1, n - 1]].any()
    assert np.nanmax(dis) < 1e-9 and np.nanmax(err) < 1e-9
    # Noise that grows along the sequence: disagreement and error both grow, so they rank alike.
    noisy = true_steps.copy()
    scale = np.linspace(0.01, 1.0, len(starts))[:, None, None]
    noisy[..., :3, 3] += rng.normal(0, 1, noisy[..., :3, 3].shape) * scale
    dis, err = metrics.window_disagreement(T_true[starts], noisy, starts, T_true, n)
    assert metrics.spearman(dis, err) > 0.7
    assert np.isnan(metrics.spearman(np.array([1.0, np.nan]), np.array([1.0, 2.0])))
