"""``endo dataset validate``: check a built dataset against its manifest (schema, shapes, hashes, stats, anchors)."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from endocal.artifacts import read_json, sha256_file
from endocal.dataset.contract import DATASET_SCHEMA, DATASET_SCHEMA_VERSION, load_manifest, window_starts
from endocal.dataset.hashcache import HashCache
from endocal.dataset.session import SPLITS
from endocal.dataset.shard import pose6d_of, read_shard_arrays
from endocal.dataset.stats import dataset_stats, stats_equal
from endocal.errors import EndoError

PER_FRAME = ("time", "pose", "pose6d", "valid", "texture", "brightness")


@dataclass
class ValidationReport:
    """Per-check outcome: ``checks`` maps a check's name to the number of items it passed; ``problems`` lists
    failures (empty when the dataset is valid)."""

    path: Path
    checks: dict[str, int] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def passed(self, name: str) -> None:
        self.checks[name] = self.checks.get(name, 0) + 1


def _check_shard(report: ValidationReport, root: Path, item: dict[str, Any], size: int, horizon: int,
                 sha256: Callable[[Path], str] = sha256_file) -> dict[str, np.ndarray] | None:
    import h5py

    path = root / item["path"]
    name = item.get("sequence", item["path"])
    if not path.is_file():
        report.problems.append(f"{name}: shard {path} is missing")
        return None
    if sha256(path) != item.get("sha256"):
        report.problems.append(f"{name}: SHA-256 of {path} differs from the manifest (changed after the build)")
    else:
        report.passed("hash")
    with h5py.File(path, "r") as f:
        absent = [k for k in ("images", "mask", *PER_FRAME) if k not in f]
        if absent:
            report.problems.append(f"{name}: shard lacks {', '.join(absent)}")
            return None
        n = f["time"].shape[0]
        expected = {"images": ((n, size, size, 3), np.uint8), "mask": ((size, size), np.bool_),
                    "time": ((n,), np.float64), "pose": ((n, 4, 4), np.float64), "pose6d": ((n, 6), np.float32),
                    "valid": ((n,), np.bool_), "texture": ((n,), np.float32), "brightness": ((n,), np.float32)}
        bad = [f"{k} {f[k].shape} {f[k].dtype} (expected {shape} {np.dtype(dtype)})"
               for k, (shape, dtype) in expected.items() if f[k].shape != shape or f[k].dtype != dtype]
        if bad:
            report.problems.append(f"{name}: " + "; ".join(bad))
            return None
    report.passed("shape")
    arrays = read_shard_arrays(path, PER_FRAME)
    valid, pose = arrays["valid"], arrays["pose"]
    if n != item.get("frames"):
        report.problems.append(f"{name}: {n} frames in the shard, {item.get('frames')} in the manifest")
    if int(len(window_starts(valid, horizon))) != item.get("windows", -1):
        report.problems.append(f"{name}: window count differs from the manifest")
    times = arrays["time"]
    if not np.all(np.isfinite(times)) or np.any(np.diff(times) < 0):
        report.problems.append(f"{name}: frame times must be finite and never go back")
    if "valid_frames" in item and int(valid.sum()) != item["valid_frames"]:
        report.problems.append(f"{name}: {int(valid.sum())} tracked frames in the shard, {item['valid_frames']} in "
                               "the manifest")
    if np.any(np.isfinite(pose[~valid])) or not np.all(np.isfinite(pose[valid])):
        report.problems.append(f"{name}: poses must be finite exactly where valid (NaN elsewhere)")
    elif valid.any():
        first = int(np.argmax(valid))
        if np.abs(pose[first] - np.eye(4)).max() > 1e-9:
            report.problems.append(f"{name}: first valid pose (frame {first}) is not the identity (not anchored)")
        else:
            report.passed("anchor")
        if not np.array_equal(pose6d_of(pose, valid), arrays["pose6d"], equal_nan=True):
            report.problems.append(f"{name}: pose6d does not match pose")
    return arrays


def validate_dataset(dataset_dir: str | os.PathLike, cache_hashes: bool = False) -> ValidationReport:
    """Check every shard against the manifest: schema, dataset shapes and dtypes, SHA-256, frame, tracked-frame and
    window counts, finite frame times that never go back, NaN exactly at invalid frames, identity at the first valid
    frame (anchoring), pose6d == 6D(pose), every sequence in exactly one split (the manifest's split contract, a
    problem of the report when broken), and the stats recomputed from the TRAIN shards equal to the manifest's.

    With ``cache_hashes`` a shard is re-hashed only when its size, times or inode changed since the last check
    (``endocal.dataset.hashcache``); a shard that cannot be read is a problem of the report, not an exception."""
    root = Path(dataset_dir)
    cache = HashCache(root) if cache_hashes else None
    report = ValidationReport(root)
    try:
        doc = load_manifest(root, require=("camera", "handeye"))
    except EndoError as err:
        # A manifest that reads but breaks its contract (a sequence in two splits, a specimen split across two, a
        # split naming no shard) is a failed check; one that cannot be read at all stays an error.
        read_json(root / "manifest.json", DATASET_SCHEMA, DATASET_SCHEMA_VERSION)
        report.problems.append(str(err))
        return report
    horizon, size = int(doc["horizon"]), int(doc.get("size", 0))
    splits = doc["splits"]
    # check_manifest (in load_manifest) has held the split contract: disjoint splits, each id with a shard.
    owner = {seq: name for name in SPLITS for seq in splits.get(name, [])}
    for name in SPLITS:
        if not splits.get(name):
            report.problems.append(f"split {name!r} is empty")
    train = []
    for item in doc["shards"]:
        if item.get("sequence") not in owner:
            report.problems.append(f"shard {item.get('path')} belongs to no split")
        try:
            arrays = _check_shard(report, root, item, size, horizon, cache.sha256 if cache else sha256_file)
        except (OSError, EndoError) as err:  # truncated or overwritten: h5py cannot open it
            report.problems.append(f"{item['sequence']}: shard {root / item['path']} is unreadable ({err}); "
                                   "rebuild it")
            arrays = None
        if arrays is not None and owner.get(item.get("sequence")) == "train":
            train.append((arrays["pose"], arrays["pose6d"], arrays["valid"]))
    if cache is not None:
        cache.save()
    recomputed = dataset_stats(train, horizon)
    if stats_equal(recomputed, doc["stats"]):
        report.passed("stats")
    else:
        report.problems.append("stats recomputed from the train shards differ from manifest.json "
                               "(a non-train sequence leaked in, or a shard changed); rebuild it with force")
    return report


def require_shards_match(dataset_dir: str | os.PathLike, manifest: Mapping[str, Any], sequences: Iterable[str]) -> None:
    """Raise one EndoError unless the shards of ``sequences`` still hash to the manifest's SHA-256 (cached as for
    ``require_valid``): what ``endo eval`` and ``endo export`` check first, so a report whose header names the
    manifest never scores a shard that changed after the build."""
    root = Path(dataset_dir)
    cache = HashCache(root)
    wanted = set(sequences)
    try:
        for item in manifest.get("shards", []):
            if item.get("sequence") not in wanted:
                continue
            try:
                digest = cache.sha256(root / item["path"])
            except OSError as err:
                raise EndoError(f"shard {root / item['path']} cannot be read ({err.strerror or err}); rebuild the "
                                "dataset") from None
            if digest != item.get("sha256"):
                raise EndoError(f"shard {root / item['path']} no longer matches manifest.json's SHA-256 (changed "
                                f"after the build); rebuild the dataset (endo dataset validate {dataset_dir} lists "
                                "what else changed)")
    finally:
        cache.save()


def require_valid(dataset_dir: str | os.PathLike) -> None:
    """Raise one EndoError unless ``validate_dataset`` passes (hashes cached: cheap on reruns); what training runs
    first, so it never trains on a leaked split, edited stats or a changed shard."""
    report = validate_dataset(dataset_dir, cache_hashes=True)
    if not report.ok:
        more = f" (and {len(report.problems) - 1} more)" if len(report.problems) > 1 else ""
        raise EndoError(f"dataset {dataset_dir} is not valid: {report.problems[0]}{more}; see endo dataset validate "
                        f"{dataset_dir}")
