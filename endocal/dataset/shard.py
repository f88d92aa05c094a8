"""One sequence's HDF5 shard: the on-disk layout of docs/design.md ("Dataset on disk"), written atomically.

``write_shard`` writes a whole in-memory ``SequenceData``; ``ShardWriter`` streams frames into the shard so a long
sequence never has to fit in memory; ``read_shard`` and friends read it back.
"""

from __future__ import annotations

import contextlib
import functools
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from endocal.artifacts import atomic_path, sha256_file
from endocal.errors import EndoError

SHARD_SCHEMA_VERSION = 1


def pose6d_of(pose: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """The stored 6D ``[rotvec, t]`` (float32) of anchored poses ``(N, 4, 4)``; NaN where not valid."""
    from endocal.geometry import matrix_to_pose6d

    valid = np.asarray(valid, dtype=bool)
    out = np.full((len(pose), 6), np.nan, dtype=np.float32)
    if valid.any():
        out[valid] = matrix_to_pose6d(pose[valid]).astype(np.float32)
    return out


@dataclass
class SequenceData:
    """All frames of one sequence as stored in a shard (see docs/artifacts.md for units and frames)."""

    images: np.ndarray | ShardImages  # (N, S, S, 3) uint8 RGB, undistorted, FOV-masked
    mask: np.ndarray  # (S, S) bool
    time: np.ndarray  # (N,) float64 s, capture clock
    pose: np.ndarray  # (N, 4, 4) float64 T_anchor_camera, mm (NaN where not valid)
    valid: np.ndarray  # (N,) bool
    texture: np.ndarray  # (N,) float32
    brightness: np.ndarray  # (N,) float32
    attrs: dict[str, Any] = field(default_factory=dict)

    @property
    def pose6d(self) -> np.ndarray:
        return pose6d_of(self.pose, self.valid)

    def __len__(self) -> int:
        return int(self.time.shape[0])


def sha256_record(path: str | os.PathLike) -> Path:
    """Where the writer records a shard's SHA-256 when it finishes it: ``<shard>.h5.sha256`` beside it."""
    path = Path(path)
    return path.with_name(path.name + ".sha256")


def recorded_sha256(path: str | os.PathLike) -> str | None:
    """The SHA-256 recorded when the shard at ``path`` was written, or None when there is no readable record."""
    try:
        text = sha256_record(path).read_text().strip()
    except (OSError, UnicodeDecodeError):
        return None
    return text if re.fullmatch(r"[0-9a-f]{64}", text) else None


def _attr_value(value: Any) -> Any:
    # HDF5 attributes hold no None; an absent optional value is stored as "".
    return "" if value is None else value


class ShardWriter:
    """Stream one sequence into a shard: ``append`` frames as they are decoded, then ``finish`` with the per-frame
    arrays. The file lives under a temporary name until the ``with`` block ends without error (then it is renamed),
    so an interrupted build never leaves a file that looks finished.
    """

    def __init__(self, path: str | os.PathLike, size: int, compression: str | None = "lzf", block: int = 64) -> None:
        self.path = Path(path)
        self.size = int(size)
        self.compression = compression
        self.block = int(block)
        # Compressed frames are gathered and written in blocks; uncompressed ones go straight to their chunk.
        self._buffer = np.zeros((self.block if compression else 0, self.size, self.size, 3), np.uint8)
        self._buffered = 0
        self._count = 0
        self._rows = 0  # rows of the images dataset (ahead of the count while frames are written directly)
        self._finished = False
        self._stack = contextlib.ExitStack()

    def __enter__(self) -> ShardWriter:
        import h5py

        tmp = self._stack.enter_context(atomic_path(self.path))
        # Runs once the HDF5 file is closed and before the rename: a finished shard always has its record.
        self._stack.push(functools.partial(self._record_sha256, tmp))
        self._file = self._stack.enter_context(h5py.File(tmp, "w"))
        s = self.size
        self._images = self._file.create_dataset("images", shape=(0, s, s, 3), maxshape=(None, s, s, 3),
                                                 dtype=np.uint8, chunks=(1, s, s, 3), compression=self.compression)
        return self

    def _record_sha256(self, tmp: Path, exc_type: Any, exc: Any, tb: Any) -> bool:
        if exc_type is None:
            with atomic_path(sha256_record(self.path)) as record:
                record.write_text(sha256_file(tmp) + "\n")
        return False

    def append(self, image_rgb: np.ndarray) -> None:
        """Add the next frame, (S, S, 3) uint8 RGB."""
        if image_rgb.shape != (self.size, self.size, 3):
            raise ValueError(f"frame of shape {image_rgb.shape}, expected {(self.size, self.size, 3)}")
        if self.compression is None:
            self._write_chunk(image_rgb)
            return
        self._buffer[self._buffered] = image_rgb
        self._buffered += 1
        if self._buffered == self.block:
            self._flush()

    def _write_chunk(self, image_rgb: np.ndarray) -> None:
        # An uncompressed chunk is the frame's bytes: written as they are, without HDF5's selection and copy.
        if self._count == self._rows:
            self._rows += self.block
            self._images.resize(self._rows, axis=0)
        self._images.id.write_direct_chunk((self._count, 0, 0, 0), np.ascontiguousarray(image_rgb, dtype=np.uint8))
        self._count += 1

    def _flush(self) -> None:
        n = self._buffered
        if n == 0:
            return
        self._images.resize(self._count + n, axis=0)
        self._images[self._count:self._count + n] = self._buffer[:n]
        self._count += n
        self._buffered = 0

    def finish(self, mask: np.ndarray, time: np.ndarray, pose: np.ndarray, valid: np.ndarray, texture: np.ndarray,
               brightness: np.ndarray, attrs: dict[str, Any] | None = None) -> None:
        """Write the per-frame arrays (one row per appended frame) and the attributes."""
        self._flush()
        n = self._count
        # Frames are written directly in blocks of ``block`` rows; the unwritten rows of the last block are dropped.
        self._images.resize(n, axis=0)
        for name, arr in (("time", time), ("pose", pose), ("valid", valid), ("texture", texture),
                          ("brightness", brightness)):
            if len(arr) != n:
                raise ValueError(f"{name} has {len(arr)} rows for {n} frames")
        f = self._file
        f.create_dataset("mask", data=np.asarray(mask, dtype=bool))
        f.create_dataset("time", data=np.asarray(time, dtype=np.float64))
        f.create_dataset("pose", data=np.asarray(pose, dtype=np.float64))
        f.create_dataset("pose6d", data=pose6d_of(np.asarray(pose, dtype=np.float64), valid))
        f.create_dataset("valid", data=np.asarray(valid, dtype=bool))
        f.create_dataset("texture", data=np.asarray(texture, dtype=np.float32))
        f.create_dataset("brightness", data=np.asarray(brightness, dtype=np.float32))
        f.attrs["schema_version"] = SHARD_SCHEMA_VERSION
        f.attrs["frames"] = n
        for key, value in (attrs or {}).items():
            f.attrs[key] = _attr_value(value)
        self._finished = True

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> bool:
        if exc_type is None and not self._finished:
            exc_type, exc = RuntimeError, RuntimeError("ShardWriter closed without finish(); the shard is discarded")
            self._stack.__exit__(exc_type, exc, None)
            raise exc
        try:
            return bool(self._stack.__exit__(exc_type, exc, tb))
        except RuntimeError:
            # Past a failed write (a full disk, a file-size limit) HDF5's close fails too ("can't decrement id
            # ref count"); the write's own error is the one to report.
            if isinstance(exc, OSError):
                raise exc from None
            raise


def write_shard(path: str | os.PathLike, seq: SequenceData, compression: str | None = "lzf") -> Path:
    """Write ``seq`` to ``path`` under a temporary name and rename when complete (a crash leaves no shard)."""
    with ShardWriter(path, seq.images.shape[1], compression=compression) as writer:
        for image in seq.images:
            writer.append(image)
        writer.finish(seq.mask, seq.time, seq.pose, seq.valid, seq.texture, seq.brightness, seq.attrs)
    return Path(path)


def open_shard(path: Path) -> Any:
    """The shard at ``path`` open for reading (h5py), after checking it exists and its schema version."""
    import h5py

    if not path.is_file():
        raise EndoError(f"shard {path} does not exist; rebuild the dataset with endo build-dataset")
    if not os.access(path, os.R_OK):  # h5py reports this as a file it cannot open: not a reason to rebuild
        raise EndoError(f"shard {path} may not be read (permission denied); fix its permissions")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise EndoError(f"shard {path} is not readable HDF5 ({err}); rebuild it with endo build-dataset") from None
    version = int(f.attrs.get("schema_version", 0))
    if version > SHARD_SCHEMA_VERSION:
        f.close()
        raise EndoError(f"shard {path} has schema version {version}; this endo reads up to {SHARD_SCHEMA_VERSION}")
    return f


def read_shard_attrs(path: str | os.PathLike) -> dict[str, Any]:
    """The attributes of a shard (no arrays read)."""
    with open_shard(Path(path)) as f:
        return {k: (v.item() if isinstance(v, np.generic) else v) for k, v in f.attrs.items()}


def read_shard_arrays(path: str | os.PathLike, names: tuple[str, ...] = ("pose", "pose6d", "valid")
                      ) -> dict[str, np.ndarray]:
    """Selected datasets of a shard, as stored (e.g. the float32 ``pose6d`` the stats are computed from)."""
    with open_shard(Path(path)) as f:
        missing = [n for n in names if n not in f]
        if missing:
            raise EndoError(f"shard {path} lacks {', '.join(missing)}; rebuild it with endo build-dataset")
        return {n: f[n][()] for n in names}


class ShardImages:
    """A shard's images ``(N, S, S, 3)`` uint8, read from the file when indexed, so that a pass over a long sequence
    holds one batch of frames, not all of them (a 60-minute shard at 160 px is 8 GB).

    Indexes like an array along the first axis: an int, a slice, an integer array of any shape (the result has
    that shape followed by ``(S, S, 3)``) or a boolean mask. An array index reads the block its frames span, or only
    its frames when they are sparse in it. The file stays open in the process that reads it (a pickled copy reopens
    it).
    """

    BLOCK = 256

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self._file: Any = None
        self._pid = -1
        self.shape: tuple[int, ...] = tuple(self._images().shape)
        self.dtype = np.dtype(np.uint8)

    def _images(self) -> Any:
        if self._file is None or self._pid != os.getpid():
            self._file, self._pid = open_shard(self.path), os.getpid()
        return self._file["images"]

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_file": None, "_pid": -1}

    def close(self) -> None:
        """Close the file (reading again reopens it)."""
        if self._file is not None and self._pid == os.getpid():
            self._file.close()
        self._file = None

    def __len__(self) -> int:
        return self.shape[0]

    def __iter__(self) -> Iterator[np.ndarray]:
        """Every frame in order, read ``BLOCK`` frames at a time."""
        for start in range(0, self.shape[0], self.BLOCK):
            yield from self._images()[start:start + self.BLOCK]

    def __getitem__(self, index: Any) -> np.ndarray:
        images = self._images()
        if isinstance(index, int | np.integer | slice):
            return images[index]
        index = np.asarray(index)
        index = np.flatnonzero(index) if index.dtype == bool else index.astype(np.int64)
        index = np.where(index < 0, index + self.shape[0], index)
        if index.size == 0:
            return np.zeros((*index.shape, *self.shape[1:]), self.dtype)
        if index.min() < 0 or index.max() >= self.shape[0]:
            raise IndexError(f"frame index out of range for a shard of {self.shape[0]} frames")
        frames, inverse = np.unique(index, return_inverse=True)
        lo, hi = int(frames[0]), int(frames[-1]) + 1
        read = images[lo:hi][frames - lo] if hi - lo <= 2 * len(frames) + 64 else images[frames]
        return read[inverse.reshape(index.shape)]


def read_shard(path: str | os.PathLike, images: bool | Literal["lazy"] = True) -> SequenceData:
    """Read a shard: all of it into memory, without the pixels (``images=False``, for metadata-only passes), or
    with ``images="lazy"`` its images as a ``ShardImages`` that reads the frames it is indexed with."""
    path = Path(path)
    if images == "lazy":
        lazy = ShardImages(path)
        return replace(read_shard(path, images=False), images=lazy)
    with open_shard(path) as f:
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
