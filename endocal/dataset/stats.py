"""Normalisation statistics of states and actions over the training windows (docs/artifacts.md, "dataset/").

A training window at t has all frames t..t+k valid; its state is ``pose6d[t]`` (the stored float32 value) and its
actions are the 6D ``[rotvec, t]`` of the k steps ``dT_i = inv(T_{i-1}) @ T_i``, i = t+1..t+k (docs/design.md).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from endocal.dataset.contract import window_starts, window_targets


def window_samples(pose: np.ndarray, pose6d: np.ndarray, valid: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """States ``(W, 6)`` and actions ``(W, k, 6)`` (float64) of every training window of one sequence."""
    starts = window_starts(valid, k)
    states = np.asarray(pose6d, dtype=np.float64)[starts]
    return states.reshape(-1, 6), window_targets(pose, starts, k)


def sample_stats(samples: np.ndarray) -> dict[str, Any]:
    """Per-dimension min, max, mean and (population) std of ``(n, 6)`` samples, and the count n."""
    samples = np.asarray(samples, dtype=np.float64).reshape(-1, 6)
    if len(samples) == 0:
        return {"min": None, "max": None, "mean": None, "std": None, "count": 0}
    return {"min": samples.min(0).tolist(), "max": samples.max(0).tolist(), "mean": samples.mean(0).tolist(),
            "std": samples.std(0).tolist(), "count": int(len(samples))}


def dataset_stats(sequences: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]], k: int) -> dict[str, Any]:
    """``{"state": ..., "action": ...}`` over the windows of ``(pose, pose6d, valid)`` sequences (pass TRAIN only).

    State counts one sample per window; action counts all k steps of every window (flattened to ``(W * k, 6)``).
    """
    states, actions = [], []
    for pose, pose6d, valid in sequences:
        s, a = window_samples(pose, pose6d, valid, k)
        states.append(s)
        actions.append(a.reshape(-1, 6))
    state = np.concatenate(states) if states else np.zeros((0, 6))
    action = np.concatenate(actions) if actions else np.zeros((0, 6))
    return {"state": sample_stats(state), "action": sample_stats(action)}


def stats_equal(a: dict[str, Any], b: dict[str, Any], rtol: float = 1e-9, atol: float = 1e-12) -> bool:
    """True when two stats dicts agree (counts exactly, numbers to ``rtol``/``atol``)."""
    for group in ("state", "action"):
        ga, gb = a.get(group, {}), b.get(group, {})
        if ga.get("count") != gb.get("count"):
            return False
        for key in ("min", "max", "mean", "std"):
            va, vb = ga.get(key), gb.get(key)
            if (va is None) != (vb is None):
                return False
            if va is not None and not np.allclose(va, vb, rtol=rtol, atol=atol):
                return False
    return True
