"""One sequence's HDF5 shard: the on-disk layout of DESIGN.md ("Dataset on disk"), written atomically."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from endocal.artifacts import atomic_path
from endocal.errors import EndoError

SHARD_SCHEMA_VERSION = 1


@dataclass
class SequenceData:
    """All frames of one sequence as stored in a shard (see docs/artifacts.md for units and frames)."""

    images: np.ndarray  # (N, S, S, 3) uint8 RGB, undistorted, FOV-masked
    mask: np.ndarray  # (S, S) bool
    time: np.ndarray  # (N,) float64 s, capture clock
    pose: np.ndarray  # (N, 4, 4) float64 T_anchor_camera, mm (NaN where not valid)
    valid: np.ndarray  # (N,) bool
    texture: np.ndarray  # (N,) float32
    brightness: np.ndarray  # (N,) float32
    attrs: dict[str, Any] = field(default_factory=dict)

    @property
    def pose6d(self) -> np.ndarray:
        from endocal.geometry import matrix_to_pose6d

        out = np.full((len(self.pose), 6), np.nan, dtype=np.float32)
        if self.valid.any():
            out[self.valid] = matrix_to_pose6d(self.pose[self.valid]).astype(np.float32)
        return out

    def __len__(self) -> int:
        return int(self.time.shape[0])


def write_shard(path: str | os.PathLike, seq: SequenceData, compression: str | None = "lzf") -> Path:
    """Write ``seq`` to ``path`` under a temporary name and rename when complete (a crash leaves no shard)."""
    import h5py

    n, s = seq.images.shape[0], seq.images.shape[1]
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        f.create_dataset("images", data=seq.images, chunks=(1, s, s, 3), compression=compression)
        f.create_dataset("mask", data=seq.mask.astype(bool))
        f.create_dataset("time", data=seq.time.astype(np.float64))
        f.create_dataset("pose", data=seq.pose.astype(np.float64))
        f.create_dataset("pose6d", data=seq.pose6d)
        f.create_dataset("valid", data=seq.valid.astype(bool))
        f.create_dataset("texture", data=seq.texture.astype(np.float32))
        f.create_dataset("brightness", data=seq.brightness.astype(np.float32))
        f.attrs["schema_version"] = SHARD_SCHEMA_VERSION
        f.attrs["frames"] = n
        for key, value in seq.attrs.items():
            f.attrs[key] = value
    return Path(path)


def read_shard(path: str | os.PathLike, images: bool = True) -> SequenceData:
    """Read a whole shard into memory (``images=False`` skips the pixels, for metadata-only passes)."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise EndoError(f"shard {path} does not exist; rebuild the dataset with endo build-dataset")
    with h5py.File(path, "r") as f:
        version = int(f.attrs.get("schema_version", 0))
        if version > SHARD_SCHEMA_VERSION:
            raise EndoError(f"shard {path} has schema version {version}; this endo reads up to {SHARD_SCHEMA_VERSION}")
        n = int(f["time"].shape[0])
        s = int(f["mask"].shape[0])
        return SequenceData(
            images=f["images"][()] if images else np.zeros((n, s, s, 3), np.uint8)[:0],
            mask=f["mask"][()],
            time=f["time"][()],
            pose=f["pose"][()],
            valid=f["valid"][()],
            texture=f["texture"][()],
            brightness=f["brightness"][()],
            attrs={k: (v.item() if isinstance(v, np.generic) else v) for k, v in f.attrs.items()},
        )


def window_starts(valid: np.ndarray, k: int, stride: int = 1) -> np.ndarray:
    """Start indices t (t = 0, stride, 2 stride, ...) of windows whose k + 1 frames t..t+k are all valid."""
    valid = np.asarray(valid, dtype=bool)
    if len(valid) <= k:
        return np.zeros(0, dtype=np.int64)
    all_valid = np.convolve(valid.astype(np.int64), np.ones(k + 1, dtype=np.int64), mode="valid") == k + 1
    starts = np.arange(0, len(all_valid), stride)
    return starts[all_valid[starts]].astype(np.int64)
