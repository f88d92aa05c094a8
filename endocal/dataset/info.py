"""``endo dataset info``: per-split summary of a built dataset, its realism table (``endocal.realism``), and an
optional contact sheet of its frames."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from endocal.dataset.contract import load_manifest, window_starts
from endocal.dataset.session import SPLITS
from endocal.dataset.shard import ShardImages, read_shard_arrays
from endocal.errors import EndoError
from endocal.realism import RealismFigures


@dataclass
class SplitInfo:
    """Counts and score ranges of one split (texture and brightness over its valid frames)."""

    split: str
    sequences: int
    frames: int
    valid_frames: int
    windows: int
    texture_range: tuple[float, float]
    brightness_range: tuple[float, float]

    @property
    def valid_percent(self) -> float:
        return 100.0 * self.valid_frames / self.frames if self.frames else 0.0


def _range(values: list[np.ndarray]) -> tuple[float, float]:
    joined = np.concatenate(values) if values else np.zeros(0)
    joined = joined[np.isfinite(joined)]
    return (float(joined.min()), float(joined.max())) if joined.size else (float("nan"), float("nan"))


def dataset_info(dataset_dir: str | os.PathLike) -> list[SplitInfo]:
    """One ``SplitInfo`` per split (train, val, test) from the manifest and the shards' per-frame arrays."""
    root = Path(dataset_dir)
    doc = load_manifest(root)
    horizon = int(doc["horizon"])
    by_sequence = {item["sequence"]: item for item in doc["shards"]}
    out = []
    for name in SPLITS:
        frames = valid_frames = windows = 0
        textures, brightness = [], []
        for seq in doc["splits"].get(name, []):
            if seq not in by_sequence:
                raise EndoError(f"{root}: split {name} lists {seq} but no shard does; run endo dataset validate")
            arrays = read_shard_arrays(root / by_sequence[seq]["path"], ("valid", "texture", "brightness"))
            valid = arrays["valid"]
            frames += len(valid)
            valid_frames += int(valid.sum())
            windows += int(len(window_starts(valid, horizon)))
            textures.append(arrays["texture"][valid])
            brightness.append(arrays["brightness"][valid])
        out.append(SplitInfo(name, len(doc["splits"].get(name, [])), frames, valid_frames, windows,
                             _range(textures), _range(brightness)))
    return out


def _label(tile: np.ndarray, text: str) -> np.ndarray:
    """``tile`` with ``text`` on a dark strip below it."""
    import cv2

    strip = np.zeros((16, tile.shape[1], 3), np.uint8)
    cv2.putText(strip, text, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.36, (230, 230, 230), 1, cv2.LINE_AA)
    return np.concatenate([tile, strip], axis=0)


SHEET_SUFFIXES = (".png", ".jpg", ".jpeg")


def check_sheet_path(path: str | os.PathLike) -> Path:
    """``path`` as a contact sheet's: an EndoError unless it ends in one of ``SHEET_SUFFIXES`` (any case)."""
    path = Path(path)
    if path.suffix.lower() not in SHEET_SUFFIXES:
        raise EndoError(f"contact sheet {path}: {path.suffix or 'no extension'!r} is not an image format endo "
                        "writes; name it .png, .jpg or .jpeg")
    return path


def contact_sheet(dataset_dir: str | os.PathLike, png: str | os.PathLike, per_sequence: int = 6,
                  force: bool = True) -> Path:
    """Write an image grid (format from the extension, ``check_sheet_path``; an existing file only with ``force``):
    one row per sequence (id and split above it), ``per_sequence`` evenly spaced frames, each labelled with its frame
    index and capture time from the sequence's first frame; untracked frames are tinted red, as the legend on top
    says."""
    import cv2
    import h5py

    from endocal.artifacts import atomic_path

    png = check_sheet_path(png)
    root = Path(dataset_dir)
    doc = load_manifest(root)
    rows = []
    for item in doc["shards"]:
        with h5py.File(root / item["path"], "r") as f:
            n = f["images"].shape[0]
            picks = np.unique(np.linspace(0, n - 1, per_sequence).round().astype(int))
            valid = f["valid"][()]
            times = f["time"][()]
            tiles = []
            for i in picks:
                tile = f["images"][i][..., ::-1].copy()
                if not valid[i]:
                    tile[..., 2] = np.maximum(tile[..., 2], 160)
                tiles.append(_label(tile, f"f{int(i)}  {times[i] - times[0]:.2f} s"))
            tiles += [np.zeros_like(tiles[0])] * (per_sequence - len(tiles))
        row = np.concatenate(tiles, axis=1)
        label = np.zeros((20, row.shape[1], 3), np.uint8)
        cv2.putText(label, f"{item['sequence']} ({item.get('split', '')}, {int(valid.sum())}/{n} frames tracked)",
                    (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(np.concatenate([label, row], axis=0))
    width = max(r.shape[1] for r in rows)
    legend = np.full((24, width, 3), 40, np.uint8)
    cv2.rectangle(legend, (6, 6), (18, 18), (60, 60, 220), -1)
    cv2.putText(legend, "red tint: untracked frame (no valid pose); labels: frame index, time since the first frame",
                (24, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows]
    sheet = np.concatenate([legend, *rows], axis=0)
    with atomic_path(png, force=force) as tmp:
        tmp.write_bytes(cv2.imencode(png.suffix, sheet)[1].tobytes())
    return png


def dataset_realism(dataset_dir: str | os.PathLike) -> dict[str, RealismFigures]:
    """The realism table (``endocal.realism``) of every split's frames, computed on the shards' images (undistorted,
    cropped to the FOV), resized to 160 x 160 where the dataset has another size: the issue's figures are defined
    there, and the texture score of one scene rises as its frames shrink (28 at 96 px where 22 at 160)."""
    from endocal.realism import realism_figures

    root = Path(dataset_dir)
    doc = load_manifest(root)
    by_sequence = {item["sequence"]: item for item in doc["shards"]}
    out = {}
    for name in SPLITS:
        paths = [root / by_sequence[seq]["path"] for seq in doc["splits"].get(name, []) if seq in by_sequence]
        if not paths:
            continue
        mask = read_shard_arrays(paths[0], ("mask",))["mask"]
        out[name] = realism_figures((ShardImages(p) for p in paths), mask)  # a block of frames at a time
    return out
