"""Evaluation metrics in NumPy, shared by the policy and every baseline (no torch here).

Window relative pose error (RPE) after Sturm et al., "A benchmark for the evaluation of RGB-D SLAM systems",
IROS 2012, eq. (2), restricted to windows of w steps: for a window starting at t the error is
``E = inv(inv(Q_t) Q_{t+w}) @ (inv(P_t) P_{t+w})``; translation error is ``||trans(E)||`` (mm) and rotation error
the geodesic angle of ``E`` (degrees in reports).
"""

from __future__ import annotations

import numpy as np

from endocal.geometry import geodesic_angle, invert, pose6d_to_matrix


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
