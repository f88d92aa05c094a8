"""The dataset contract (docs/artifacts.md, "dataset/"): manifest.json's schema and loader, which windows a sequence
has, and what a window's targets are. Statistics, training, evaluation and validation all read the dataset here.

A window at t has all frames t..t+k valid; its targets are the 6D ``[rotvec, t]`` of the k steps
``dT_i = inv(T_{i-1}) @ T_i``, i = t+1..t+k (docs/design.md).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from endocal.artifacts import read_json
from endocal.dataset.shard import open_shard
from endocal.errors import EndoError
from endocal.geometry import matrix_to_pose6d, relative
from endocal.validation import check_manifest

DATASET_SCHEMA = "endo.dataset"
DATASET_SCHEMA_VERSION = 1
# What every reader of a dataset needs; validation asks for more (camera, handeye).
MANIFEST_KEYS = ("splits", "horizon", "stats", "shards")


def load_manifest(root: str | os.PathLike, require: tuple[str, ...] = ()) -> dict[str, Any]:
    """Read ``root/manifest.json``, check its schema (``endo.dataset``) and that it has ``MANIFEST_KEYS`` and
    ``require``."""
    path = Path(root) / "manifest.json"
    if not path.is_file():
        raise EndoError(f"{root} is not a dataset (no manifest.json); build one with endo build-dataset")
    doc = read_json(path, DATASET_SCHEMA, DATASET_SCHEMA_VERSION)
    missing = [k for k in (*MANIFEST_KEYS, *require) if k not in doc]
    if missing:
        raise EndoError(f"{path} lacks {', '.join(missing)}; rebuild the dataset with endo build-dataset")
    check_manifest(doc, path)
    return doc


def off_centre_camera(manifest: dict[str, Any]) -> str | None:
    """What keeps a dataset's images from being rolled or mirrored exactly (a principal point off the image centre,
    or non-square pixels), or None where they can be (as build-dataset makes them, or no undistorted camera
    recorded)."""
    K = manifest.get("camera_undistorted", {}).get("K")
    if K is None:
        return None
    centre = (int(manifest.get("size", 160)) - 1) / 2
    if max(abs(K[0][2] - centre), abs(K[1][2] - centre)) > 0.5 or abs(K[0][0] - K[1][1]) > 1e-6 * K[0][0]:
        return (f"the dataset's images have the principal point ({K[0][2]:.1f}, {K[1][2]:.1f}) and focal lengths "
                f"{K[0][0]:.1f} / {K[1][1]:.1f}, so rolled or mirrored windows would not be the same scene")
    return None


def window_starts(valid: np.ndarray, k: int, stride: int = 1) -> np.ndarray:
    """Start indices t (t = 0, stride, 2 stride, ...) of windows whose k + 1 frames t..t+k are all valid."""
    valid = np.asarray(valid, dtype=bool)
    if len(valid) <= k:
        return np.zeros(0, dtype=np.int64)
    all_valid = np.convolve(valid.astype(np.int64), np.ones(k + 1, dtype=np.int64), mode="valid") == k + 1
    starts = np.arange(0, len(all_valid), stride)
    return starts[all_valid[starts]].astype(np.int64)


def window_targets(pose: np.ndarray, starts: np.ndarray, k: int) -> np.ndarray:
    """Step actions ``(W, k, 6)`` (float64) of the windows at ``starts`` (from ``window_starts``) of poses
    ``(N, 4, 4)``."""
    starts = np.asarray(starts, dtype=np.int64)
    if len(starts) == 0:
        return np.zeros((0, k, 6))
    # Only steps inside valid windows are converted, so NaN poses of untracked frames never reach scipy.
    step_index = starts[:, None] + np.arange(k)[None, :]
    needed = np.unique(step_index)
    steps6d = np.zeros((len(pose) - 1, 6))
    steps6d[needed] = matrix_to_pose6d(relative(pose[needed], pose[needed + 1]))
    return steps6d[step_index]


@dataclass(frozen=True)
class Window:
    """One training window at t: source and target images, the anchored state and the k step actions (6D)."""

    t: int
    image_t: np.ndarray  # (S, S, 3) uint8 RGB
    image_tk: np.ndarray  # (S, S, 3) uint8 RGB
    state6d: np.ndarray  # (6,) float32, pose6d[t]
    actions6d: np.ndarray  # (k, 6) float64, 6D of inv(pose[i-1]) @ pose[i], i = t+1..t+k


class ShardWindows:
    """Random access to the training windows of one shard, reading only the two images a window needs.

    The per-frame arrays are loaded once; images are read one chunk (one frame) each from the open file.
    """

    def __init__(self, path: str | os.PathLike, k: int, stride: int = 1) -> None:
        self.path = Path(path)
        self.k = int(k)
        self._file = open_shard(self.path)
        self.pose = self._file["pose"][()]
        self.pose6d = self._file["pose6d"][()]
        self.valid = self._file["valid"][()]
        self.starts = window_starts(self.valid, self.k, stride)
        self._actions = window_targets(self.pose, self.starts, self.k)
        self._images = self._file["images"]

    def __len__(self) -> int:
        return int(len(self.starts))

    def __getitem__(self, i: int) -> Window:
        t = int(self.starts[i])
        return Window(t, self._images[t], self._images[t + self.k], self.pose6d[t], self._actions[i])

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> ShardWindows:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
