"""Sanity predictors that follow the policy protocol (``.horizon``, ``.predict(...) -> (B, k, 6)``).

Every table carries them: a method that does not beat "do nothing" or "keep the mean train motion" has learned
nothing from the images.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


class IdentityPredictor:
    """Predicts no motion: every step action is the identity (zero 6D vector)."""

    name = "Identity (no motion)"

    def __init__(self, horizon: int) -> None:
        self.horizon = int(horizon)

    def predict(self, img_t: np.ndarray, img_tk: np.ndarray, state6d: np.ndarray, steps: int = 10,
                seed: int = 0) -> np.ndarray:
        """Zero step actions (B, k, 6) for a batch of B windows."""
        return np.zeros((len(state6d), self.horizon, 6))


class ConstantMotionPredictor:
    """Predicts the mean TRAIN step action at every step (the dataset's constant-velocity prior)."""

    name = "Constant mean motion"

    def __init__(self, horizon: int, mean_step6d: np.ndarray) -> None:
        self.horizon = int(horizon)
        self.mean_step6d = np.asarray(mean_step6d, dtype=np.float64).reshape(6)

    def predict(self, img_t: np.ndarray, img_tk: np.ndarray, state6d: np.ndarray, steps: int = 10,
                seed: int = 0) -> np.ndarray:
        """The mean step (B, k, 6) for a batch of B windows."""
        return np.broadcast_to(self.mean_step6d, (len(state6d), self.horizon, 6)).copy()


def mean_train_step(action_stats: dict | None, train_steps: Sequence[np.ndarray] = ()) -> np.ndarray:
    """Mean 6D step action: from the manifest's ``stats.action.mean`` ((6,) or (k, 6), averaged over steps), else
    recomputed from the train sequences' step actions (each (M, 6))."""
    if action_stats and action_stats.get("mean") is not None:
        return np.asarray(action_stats["mean"], dtype=np.float64).reshape(-1, 6).mean(axis=0)
    steps = [np.asarray(s, dtype=np.float64).reshape(-1, 6) for s in train_steps if len(s)]
    if not steps:
        return np.zeros(6)
    return np.concatenate(steps).mean(axis=0)
