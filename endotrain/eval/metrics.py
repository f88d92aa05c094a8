"""Evaluation metrics in NumPy, shared by the policy and every baseline (no torch here).

Window relative pose error (RPE) after Sturm et al., "A benchmark for the evaluation of RGB-D SLAM systems",
IROS 2012, eq. (2), restricted to windows of w steps: for a window starting at t the error is
``E = inv(inv(Q_t) Q_{t+w}) @ (inv(P_t) P_{t+w})``; translation error is ``||trans(E)||`` (mm) and rotation error
the geodesic angle of ``E`` (degrees in reports).

Also here: pose coverage, the paper's quartile bins of texture and illumination change, absolute trajectory error
with drift (for autoregressive rollouts) and the disagreement of overlapping windows as a per-frame confidence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from endocal.geometry import geodesic_angle, invert, pose6d_to_matrix, relative, umeyama


def chain_steps(steps: np.ndarray, w: int) -> np.ndarray:
    """Relative motion over the first ``w`` steps: product ``dT_1 @ ... @ dT_w`` for steps (B, k, 4, 4) or (B, k, 6)."""
    steps = np.asarray(steps, dtype=np.float64)
    if steps.shape[-1] == 6:
        steps = pose6d_to_matrix(steps)
    if w > steps.shape[1]:
        raise ValueError(f"window w={w} is longer than the predicted horizon k={steps.shape[1]}")
    out = np.broadcast_to(np.eye(4), steps.shape[:1] + (4, 4)).copy()
    for i in range(w):
        out = out @ steps[:, i]
    return out


def relative_pose_errors(T_pred: np.ndarray, T_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (mm) and rotation (rad) error between predicted and true relative motions (B, 4, 4)."""
    E = invert(np.asarray(T_true)) @ np.asarray(T_pred)
    return np.linalg.norm(E[..., :3, 3], axis=-1), geodesic_angle(E)


def window_rpe(pred_steps: np.ndarray, true_steps: np.ndarray, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Window RPE of predicted vs true step actions (B, k, 6|4x4) over the first ``w`` steps: (mm, rad) per window."""
    return relative_pose_errors(chain_steps(pred_steps, w), chain_steps(true_steps, w))


def trajectory_window_rpe(T_pred: np.ndarray, T_true: np.ndarray, starts: np.ndarray,
                          w: int) -> tuple[np.ndarray, np.ndarray]:
    """Window RPE of a predicted trajectory (N, 4, 4) against the truth (N, 4, 4) for windows t..t+w at ``starts``.

    Sturm et al. 2012, eq. (2) with delta = w: ``E = inv(inv(Q_t) Q_{t+w}) inv(P_t) P_{t+w}``; returns (mm, rad).
    """
    starts = np.asarray(starts, dtype=np.int64)
    T_pred = np.asarray(T_pred, dtype=np.float64)
    T_true = np.asarray(T_true, dtype=np.float64)
    return relative_pose_errors(relative(T_pred[starts], T_pred[starts + w]),
                                relative(T_true[starts], T_true[starts + w]))


def scorable_starts(candidates: np.ndarray, estimated: np.ndarray, w: int) -> np.ndarray:
    """The candidate starts t whose frames t..t+w all carry an estimate (a window crossing a gap is not scored)."""
    candidates = np.asarray(candidates, dtype=np.int64)
    est = np.asarray(estimated, dtype=bool)
    if len(candidates) == 0:
        return candidates
    counts = np.concatenate([[0], np.cumsum(est.astype(np.int64))])
    full = counts[np.minimum(candidates + w + 1, len(est))] - counts[candidates] == w + 1
    return candidates[full & (candidates + w < len(est))]


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Half-open ``[start, end)`` index runs where ``mask`` is True."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], np.asarray(mask, np.int8), [0]])))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def frames_of_windows(starts: np.ndarray, w: int, n: int) -> np.ndarray:
    """Boolean (n,) mask of the frames t..t+w of the windows at ``starts`` (the frames a window predictor covers)."""
    mask = np.zeros(n, dtype=bool)
    for j in range(w + 1):
        mask[np.asarray(starts, dtype=np.int64) + j] = True
    return mask


@dataclass(frozen=True)
class Summary:
    """Mean, standard deviation (population, ddof=0) and count of a set of errors."""

    mean: float
    std: float
    n: int

    def to_dict(self) -> dict[str, float | int]:
        """``{mean, std, n}`` as written in report.json."""
        return {"mean": self.mean, "std": self.std, "n": self.n}


def error_summary(values: np.ndarray) -> Summary:
    """Mean, std and count of ``values`` (NaN mean and std when empty)."""
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        return Summary(float("nan"), float("nan"), 0)
    return Summary(float(values.mean()), float(values.std()), int(values.size))


def window_scores(texture: np.ndarray, brightness: np.ndarray, starts: np.ndarray,
                  w: int) -> tuple[np.ndarray, np.ndarray]:
    """Difficulty scores of each window (paper, Sec. Robustness Analysis, eqs. 2a-b).

    Texture is the score of the SOURCE image I_t, as in the paper (``s_texture(I_t)``); illumination change is
    ``|brightness[t + w] - brightness[t]|``.
    """
    starts = np.asarray(starts, dtype=np.int64)
    b = np.asarray(brightness, dtype=np.float64)
    return np.asarray(texture, dtype=np.float64)[starts], np.abs(b[starts + w] - b[starts])


@dataclass(frozen=True)
class QuartileBins:
    """The bottom and top quartile of a score over the GLOBAL test window distribution, by rank.

    A window belongs to a bin by its rank among all candidate windows (``score_ranks``), so each bin holds
    ``count`` windows also where scores tie at the edge (frozen frames give many zero illumination changes; by value
    every tied window would join the bin). ``low_max`` and ``high_min`` are the edge scores, for display.
    """

    low_max: float
    high_min: float
    count: int
    total: int

    def low(self, ranks: np.ndarray) -> np.ndarray:
        """Mask of the windows (given by their global ``ranks``) in the bottom bin."""
        return np.asarray(ranks) < self.count

    def high(self, ranks: np.ndarray) -> np.ndarray:
        """Mask of the windows (given by their global ``ranks``) in the top bin."""
        return np.asarray(ranks) >= self.total - self.count


def score_ranks(global_scores: np.ndarray) -> np.ndarray:
    """Rank (0 = lowest) of each of ``global_scores``; ties keep their order (sequence, then start)."""
    order = np.argsort(np.asarray(global_scores, dtype=np.float64), kind="stable")
    ranks = np.empty(order.size, np.int64)
    ranks[order] = np.arange(order.size)
    return ranks


def quartile_bins(global_scores: np.ndarray, q: float = 0.25) -> QuartileBins:
    """Bottom-``q`` and top-``q`` bins of ``global_scores`` (every candidate test window, all sequences), each of
    ``round(q * N)`` windows.

    Computing them once over all candidate windows, not per method, puts every method's windows in the same bins.
    """
    s = np.sort(np.asarray(global_scores, dtype=np.float64))
    count = int(round(q * s.size))
    if count == 0:
        return QuartileBins(float("nan"), float("nan"), 0, int(s.size))
    return QuartileBins(float(s[count - 1]), float(s[s.size - count]), count, int(s.size))


@dataclass(frozen=True)
class BinComparison:
    """RPE in the low and high bin of one score and the gap ``|High - Low|`` of the means (paper, Table 2)."""

    low: Summary
    high: Summary

    @property
    def delta(self) -> float:
        """``|mean(high) - mean(low)|`` (NaN when a bin is empty)."""
        return abs(self.high.mean - self.low.mean)

    def to_dict(self) -> dict[str, object]:
        """``{low, high, delta}`` as written in report.json."""
        return {"low": self.low.to_dict(), "high": self.high.to_dict(), "delta": self.delta}


def compare_bins(errors: np.ndarray, ranks: np.ndarray, bins: QuartileBins) -> BinComparison:
    """Summaries of ``errors`` for the windows whose global score rank falls in the low and the high bin."""
    errors = np.asarray(errors, dtype=np.float64)
    return BinComparison(error_summary(errors[bins.low(ranks)]), error_summary(errors[bins.high(ranks)]))


@dataclass(frozen=True)
class AlignedTrajectoryError:
    """Absolute trajectory error (RMSE of positions, mm) after alignment, the alignment used and the drift."""

    ate_rmse_mm: float
    scale: float
    drift_per_100mm: float
    path_length_mm: float


def absolute_trajectory_error(T_pred: np.ndarray, T_true: np.ndarray,
                              with_scale: bool = True) -> AlignedTrajectoryError:
    """ATE after Umeyama alignment of the positions (Sim(3), or SE(3) with ``with_scale=False``), Sturm et al. eq. 4.

    Drift is the end-point position error of the UNaligned trajectories (both start at the same pose in a rollout)
    per 100 mm of true path length.
    """
    p_pred = np.asarray(T_pred, dtype=np.float64)[:, :3, 3]
    p_true = np.asarray(T_true, dtype=np.float64)[:, :3, 3]
    sim = umeyama(p_pred, p_true, with_scale=with_scale)
    residual = sim.apply_points(p_pred) - p_true
    path = float(np.linalg.norm(np.diff(p_true, axis=0), axis=1).sum())
    end = float(np.linalg.norm(p_pred[-1] - p_true[-1]))
    return AlignedTrajectoryError(float(np.sqrt(np.mean(np.sum(residual**2, axis=1)))), sim.scale,
                                  100.0 * end / path if path > 0 else float("nan"), path)


def window_disagreement(T_start: np.ndarray, pred_steps: np.ndarray, starts: np.ndarray, T_true: np.ndarray,
                        n: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame disagreement of overlapping windows and their actual error (both mm, NaN where < 2 windows).

    Each window at t predicts the poses of frames t+1..t+k as ``T_start[t] @ dT_1 ... dT_i``. The disagreement of a
    frame is the RMS distance of its predicted positions from their mean (a consistency-based confidence, paper,
    Conclusion); its error is the mean distance of those predictions from the true position.
    """
    steps = np.asarray(pred_steps, dtype=np.float64)
    if steps.shape[-1] == 6:
        steps = pose6d_to_matrix(steps)
    k = steps.shape[1]
    # positions[j, i]: frame j as predicted i + 1 steps ahead by the window starting at j - i - 1 (NaN if none).
    positions = np.full((n, k, 3), np.nan)
    T = np.asarray(T_start, dtype=np.float64).copy()
    starts = np.asarray(starts, dtype=np.int64)
    for i in range(k):
        T = T @ steps[:, i]
        positions[starts + i + 1, i] = T[:, :3, 3]
    count = np.sum(np.isfinite(positions[..., 0]), axis=1)
    out_dis = np.full(n, np.nan)
    out_err = np.full(n, np.nan)
    many = count >= 2
    p = positions[many]
    mean = np.nanmean(p, axis=1, keepdims=True)
    out_dis[many] = np.sqrt(np.nanmean(np.sum((p - mean) ** 2, axis=-1), axis=1))
    p_true = np.asarray(T_true, dtype=np.float64)[many, :3, 3]
    out_err[many] = np.nanmean(np.linalg.norm(p - p_true[:, None], axis=-1), axis=1)
    return out_dis, out_err


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman rank correlation of the finite pairs of ``x`` and ``y`` (NaN with fewer than 3 pairs)."""
    from scipy.stats import spearmanr

    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 3:
        return float("nan")
    return float(spearmanr(x[ok], y[ok]).statistic)
