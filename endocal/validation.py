"""Checks of every artifact a command reads: camera.json, handeye.json, session.toml, manifest.json, config TOML
values and policy checkpoints.

Each check takes what the loader parsed (dicts, lists, arrays) and either raises one ``EndoError`` line (what is
wrong, what to do) or, where a loader collects every problem of a file in one pass (session.toml), returns the
problems as strings. Nothing here reads files or imports torch, so the loaders of both stages share it.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import PurePosixPath
from typing import Any

import numpy as np

from endocal.errors import EndoError, SettingError

# Orthonormality and det tolerance of a rotation block written by endo (full float64 precision).
ROTATION_TOL = 1e-6
# Pose text files round their numbers (6 decimals is common: up to ~3e-6 in R^T R); a real scale or shear is far off.
POSE_FILE_TOL = 1e-4
# |k| and |p| beyond these are no physical lens: a fit that diverged or a hand-edited file.
MAX_RADIAL = 10.0
MAX_TANGENTIAL = 1.0

SESSION_KEYS = ("schema_version", "name", "calibration", "split", "sequence")
SEQUENCE_KEYS = ("id", "specimen", "video", "tracker", "tool", "frame_times", "reference_tool", "side", "phase",
                 "format", "columns", "position_scale", "time_scale", "time_offset", "rate_hz")
CALIBRATION_KEYS = ("video", "frame_times", "tracker", "tool", "reference_tool", "board", "square_mm")
SPLIT_NAMES = ("train", "val", "test")
_UNSAFE = re.compile(r"[/\\\x00-\x1f\x7f]")


def number(value: Any, what: str, source: str | os.PathLike = "") -> float:
    """``value`` as a finite float; a bool, a string or a non-finite number is an EndoError naming ``what``."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise EndoError(f"{_at(source)}{what} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise EndoError(f"{_at(source)}{what} must be finite, got {value}")
    return value


def _at(source: str | os.PathLike) -> str:
    return f"{source}: " if str(source) else ""


def _matrix(value: Any, shape: tuple[int, ...], what: str, source: str | os.PathLike, hint: str) -> np.ndarray:
    try:
        M = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        M = None
    if M is None or M.shape != shape or isinstance(value, str | bytes):
        raise EndoError(f"{_at(source)}{what} must be a {'x'.join(map(str, shape))} matrix of numbers{hint}")
    if not np.all(np.isfinite(M)):
        raise EndoError(f"{_at(source)}{what} has non-finite entries{hint}")
    return M


def rigid_problem(T: np.ndarray, tol: float = ROTATION_TOL) -> str | None:
    """Why a finite 4x4 is no rigid transform (last row, orthonormality, handedness), or None when it is one."""
    R = T[:3, :3]
    if np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > tol:
        # Formatted, not np.round: rounding 1e305 to 6 decimals overflows into a warning.
        return f"its last row is [{', '.join(f'{x:.6g}' for x in T[3])}], not [0, 0, 0, 1]"
    largest = float(np.abs(R).max())
    if largest > 1.0 + tol:  # before R^T R, which overflows on entries near 1e155 (a warning, not an answer)
        return f"its rotation block is not orthonormal (an entry of {largest:.3g}; a rotation's lie in [-1, 1]: scaled)"
    ortho = float(np.abs(R.T @ R - np.eye(3)).max())
    if ortho > tol:
        return f"its rotation block is not orthonormal (|R^T R - I| = {ortho:.3g} > {tol:g}: scaled or sheared)"
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > tol:
        return f"its rotation block has det {det:.6g} (a reflection, not a rotation)"
    return None


def check_rigid(value: Any, what: str, source: str | os.PathLike = "", hint: str = "",
                tol: float = ROTATION_TOL) -> np.ndarray:
    """``value`` as a float64 4x4 rigid transform: finite, last row 0 0 0 1, rotation orthonormal with det +1
    within ``tol``. Anything else is one EndoError naming ``what`` (and ``hint``, what to do)."""
    T = _matrix(value, (4, 4), what, source, "; " + hint if hint else "")
    problem = rigid_problem(T, tol)
    if problem:
        raise EndoError(f"{_at(source)}{what}: {problem}{'; ' + hint if hint else ''}")
    return T


# ---- handeye.json ------------------------------------------------------------------------------------------------

_HANDEYE_TYPES = {"method": str, "methods": dict, "inliers": list, "flagged": list, "residuals": dict, "extra": dict}


def check_handeye(doc: Mapping[str, Any], source: str | os.PathLike = "") -> None:
    """A handeye.json document: ``T_marker_camera`` a rigid 4x4 (``check_rigid``), the optional board transforms
    too, a finite ``time_offset_s`` (and ``time_offset_std_s`` when given), and the report fields of their types."""
    hint = "rerun endo calib handeye"
    if doc.get("T_marker_camera") is None or "time_offset_s" not in doc:
        raise EndoError(f"{_at(source)}T_marker_camera (4x4) or time_offset_s is missing; {hint}")
    for key in ("T_marker_camera", "T_tracker_board", "T_boardmarker_board"):
        if doc.get(key) is not None:
            check_rigid(doc[key], key, source, hint)
    number(doc["time_offset_s"], "time_offset_s", source)
    if doc.get("time_offset_std_s") is not None:
        number(doc["time_offset_std_s"], "time_offset_std_s", source)
    for key, kind in _HANDEYE_TYPES.items():
        if key in doc and not isinstance(doc[key], kind):
            raise EndoError(f"{_at(source)}{key} must be a {kind.__name__}, got {doc[key]!r:.60}; {hint}")
    if not all(isinstance(i, int) and not isinstance(i, bool) for i in doc.get("inliers", [])):
        raise EndoError(f"{_at(source)}inliers must be a list of pair indices; {hint}")


# ---- camera.json -------------------------------------------------------------------------------------------------


def check_camera(camera: Mapping[str, Any], source: str | os.PathLike = "") -> None:
    """Sanity of the ``camera`` block of camera.json (``CameraModel.to_dict``): positive image size, positive finite
    focal lengths, K's last row 0 0 1 and principal point inside the image, finite distortion within
    |k| <= 10 and |p| <= 1, and a FOV circle with positive radius whose centre lies in the image (a circle may be
    cut by the image border, as endoscope images often are, but no larger than the image diagonal)."""
    hint = "; recalibrate with endo calib intrinsics"
    width, height = (int(v) for v in camera["image_size"])
    if width <= 0 or height <= 0:
        raise EndoError(f"{_at(source)}image_size {width}x{height} must be positive{hint}")
    K = _matrix(camera["K"], (3, 3), "K", source, hint)
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise EndoError(f"{_at(source)}focal lengths fx = {K[0, 0]:g}, fy = {K[1, 1]:g} must be positive{hint}")
    if K[1, 0] != 0 or not np.array_equal(K[2], [0.0, 0.0, 1.0]):
        raise EndoError(f"{_at(source)}K's rows 2 and 3 must be [0, fy, cy] and [0, 0, 1], got "
                        f"{K[1].tolist()} and {K[2].tolist()}{hint}")
    if not (0 <= K[0, 2] <= width and 0 <= K[1, 2] <= height):
        raise EndoError(f"{_at(source)}principal point ({K[0, 2]:g}, {K[1, 2]:g}) lies outside the "
                        f"{width}x{height} image{hint}")
    dist = np.asarray(camera["dist"], dtype=np.float64)
    if not np.all(np.isfinite(dist)):
        raise EndoError(f"{_at(source)}distortion {dist.tolist()} has non-finite coefficients{hint}")
    tangential = dist[2:4] if camera["model"] == "pinhole" else np.zeros(0)
    radial = np.delete(dist, [2, 3]) if camera["model"] == "pinhole" else dist
    if np.abs(radial).max(initial=0) > MAX_RADIAL or np.abs(tangential).max(initial=0) > MAX_TANGENTIAL:
        raise EndoError(f"{_at(source)}distortion {dist.tolist()} is beyond any lens (|k| <= {MAX_RADIAL:g}, "
                        f"|p| <= {MAX_TANGENTIAL:g}){hint}")
    fov = camera.get("fov_circle")
    if fov is not None:
        cx, cy, radius = (float(v) for v in fov)
        if not all(map(math.isfinite, (cx, cy, radius))) or not 0 < radius <= math.hypot(width, height):
            raise EndoError(f"{_at(source)}FOV circle radius {radius:g} must be positive and at most the image "
                            f"diagonal{hint}")
        if not (0 <= cx <= width and 0 <= cy <= height):
            raise EndoError(f"{_at(source)}FOV circle centre ({cx:g}, {cy:g}) lies outside the {width}x{height} "
                            f"image{hint}")


# ---- session.toml ------------------------------------------------------------------------------------------------


def name_problem(name: str, what: str) -> str | None:
    """Why ``name`` cannot be a file name under the dataset folder (ids and specimens name shards), or None."""
    if not name:
        return None
    if _UNSAFE.search(name) or name.startswith(".") or ".." in name or len(name) > 200:
        return (f"{what} {name!r} is not a safe file name (no path separators, control characters, '..', "
                "leading '.', or more than 200 characters); rename it")
    return None


def unknown_keys(table: Mapping[str, Any], known: Sequence[str], where: str) -> list[str]:
    """One problem per key of ``table`` not in ``known`` (a misspelt key would otherwise be dropped silently)."""
    return [f"unknown key {key!r} in {where}; known keys: {', '.join(known)}" for key in table if key not in known]


def session_problems(doc: Mapping[str, Any]) -> list[str]:
    """Problems of a session.toml's top level: unknown tables or keys, and a [calibration] with unknown keys."""
    problems = unknown_keys(doc, SESSION_KEYS, "session.toml")
    calibration = doc.get("calibration", {})
    if not isinstance(calibration, dict):
        problems.append("[calibration] must be a table")
    else:
        problems += unknown_keys(calibration, CALIBRATION_KEYS, "[calibration]")
    return problems


def sequence_problems(entry: Mapping[str, Any]) -> list[str]:
    """Problems of one ``[[sequence]]`` beyond its values: unknown keys, an id or specimen unsafe as a file name."""
    problems = unknown_keys(entry, SEQUENCE_KEYS, "[[sequence]]")
    for key in ("id", "specimen"):
        value = entry.get(key)
        problem = name_problem(value.strip(), key) if isinstance(value, str) else None
        if problem:
            problems.append(problem)
    return problems


# ---- manifest.json -----------------------------------------------------------------------------------------------


def _safe_relative(path: str) -> bool:
    parts = PurePosixPath(path).parts
    return bool(parts) and not path.startswith(("/", "\\")) and ".." not in parts and ":" not in parts[0] \
        and "\\" not in path


def check_manifest(doc: Mapping[str, Any], source: str | os.PathLike = "") -> None:
    """Structure of a dataset's manifest.json and its split contract: positive integer ``horizon`` (and ``size``),
    ``stats`` with state and action tables; ``shards`` a
    list of {path (relative, inside the dataset), sequence, sha256}; ``splits`` {train, val, test: [ids]}
    disjoint, each id with a shard; and splits by specimen: no specimen has sequences in two splits, and where the
    manifest records ``specimen_split`` (or a shard its ``split``), every sequence is in its specimen's split."""
    hint = "; rebuild the dataset with endo build-dataset"
    horizon = doc.get("horizon")
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise EndoError(f"{_at(source)}horizon must be a positive integer, got {horizon!r}{hint}")
    size = doc.get("size", 1)
    if isinstance(size, bool) or not isinstance(size, int) or size < 1:
        raise EndoError(f"{_at(source)}size must be a positive integer, got {size!r}{hint}")
    stats = doc.get("stats")
    if not isinstance(stats, dict) or not all(isinstance(stats.get(k), dict) for k in ("state", "action")):
        raise EndoError(f"{_at(source)}stats must hold state and action tables{hint}")
    shards = doc.get("shards")
    if not isinstance(shards, list):
        raise EndoError(f"{_at(source)}shards must be a list{hint}")
    by_sequence: dict[str, Mapping[str, Any]] = {}
    for number_, item in enumerate(shards, start=1):
        if not isinstance(item, dict) or not all(isinstance(item.get(k), str) for k in ("path", "sequence", "sha256")):
            raise EndoError(f"{_at(source)}shard #{number_} needs string path, sequence and sha256{hint}")
        if not _safe_relative(item["path"]):
            raise EndoError(f"{_at(source)}shard path {item['path']!r} is not a relative path inside the dataset{hint}")
        if item["sequence"] in by_sequence:
            raise EndoError(f"{_at(source)}sequence {item['sequence']!r} has two shards{hint}")
        by_sequence[item["sequence"]] = item
    splits = doc.get("splits")
    if not isinstance(splits, dict) or any(not isinstance(splits.get(n, []), list) or
                                           not all(isinstance(s, str) for s in splits.get(n, [])) for n in splits):
        raise EndoError(f"{_at(source)}splits must map train, val and test to lists of sequence ids{hint}")
    extra = sorted(set(splits) - set(SPLIT_NAMES))
    if extra:
        raise EndoError(f"{_at(source)}unknown split {extra[0]!r}; the splits are {', '.join(SPLIT_NAMES)}{hint}")
    _check_split_contract(doc, splits, by_sequence, source, hint)


def _check_split_contract(doc: Mapping[str, Any], splits: Mapping[str, list[str]],
                          by_sequence: Mapping[str, Mapping[str, Any]], source: str | os.PathLike, hint: str) -> None:
    owner: dict[str, str] = {}
    for name in SPLIT_NAMES:
        for seq in splits.get(name, []):
            if seq in owner:
                raise EndoError(f"{_at(source)}sequence {seq!r} is in split {owner[seq]} and {name}: splits must be "
                                f"disjoint{hint}")
            if seq not in by_sequence:
                raise EndoError(f"{_at(source)}sequence {seq!r} of split {name} has no shard{hint}")
            owner[seq] = name
    specimen_split = doc.get("specimen_split") if isinstance(doc.get("specimen_split"), dict) else {}
    recorded = {s: name for name, specimens in specimen_split.items() if isinstance(specimens, list)
                for s in specimens if isinstance(s, str)}
    specimen_of: dict[str, tuple[str, str]] = {}
    for seq, split in owner.items():
        item = by_sequence[seq]
        specimen = item.get("specimen")
        expected = recorded.get(specimen, item.get("split", split)) if isinstance(specimen, str) else item.get(
            "split", split)
        if expected != split:
            raise EndoError(f"{_at(source)}sequence {seq!r} (specimen {specimen!r}) is listed in split {split} but its "
                            f"specimen belongs to {expected}{hint}")
        if not isinstance(specimen, str):
            continue
        if specimen in specimen_of and specimen_of[specimen][1] != split:
            other, other_split = specimen_of[specimen]
            raise EndoError(f"{_at(source)}specimen {specimen!r} has sequences in split {other_split} ({other}) and "
                            f"{split} ({seq}): splits must be by specimen{hint}")
        specimen_of.setdefault(specimen, (seq, split))


# ---- options -------------------------------------------------------------------------------------------------


def check_build_options(size: int, horizon: int, max_gap_s: float, smooth_s: float, workers: int) -> None:
    """The build-dataset options in range (NaN and infinity are refused, not compared as False); a bad one is a
    ``SettingError`` named as the CLI's flag (``smooth_ms``: the smoothing sigma in milliseconds)."""
    checks = ((size >= 8, "size", "image size", size, "must be at least 8"),
              (horizon >= 1, "horizon", "horizon", horizon, "must be at least 1"),
              (0 < max_gap_s < math.inf, "max_gap", "gap threshold (s)", max_gap_s, "must be finite and above 0"),
              (0 <= smooth_s < math.inf, "smooth_ms", "smoothing sigma (ms)", smooth_s * 1000,
               "must be finite and at least 0 (0 = off)"),
              (workers >= 1, "workers", "worker count", workers, "must be at least 1"))
    for ok, setting_, what, value, problem in checks:
        if not ok:
            raise SettingError(setting_, what, value, problem)


# ---- config TOML -------------------------------------------------------------------------------------------------


def setting(value: Any, current: Any, where: str) -> Any:
    """A config value of the type of its default ``current`` (strict: no bool from "no", no int from 1.9; an int
    is accepted for a float; a list for a tuple, each element of the default's element type)."""
    def wrong(kind: str) -> EndoError:
        return EndoError(f"{where} must be {kind}, got {value!r}")

    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise wrong("true or false")
        return value
    if isinstance(current, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise wrong("an integer")
        return value
    if isinstance(current, float):
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise wrong("a finite number")
        return float(value)
    if isinstance(current, str):
        if not isinstance(value, str):
            raise wrong("a string")
        return value
    if isinstance(current, tuple):
        if not isinstance(value, list | tuple) or not value:
            raise wrong(f"a non-empty list like {list(current)}")
        sample = current[0] if current else 0
        return tuple(setting(v, sample, f"{where}[{i}]") for i, v in enumerate(value))
    raise wrong(type(current).__name__)


def config_problem(cfg: Mapping[str, Mapping[str, Any]]) -> str | None:
    """The first out-of-range value of a resolved run config (``Config.to_dict``), or None.

    Ranges: every width, count and size positive; strides, epochs and batch size at least 1; a positive learning
    rate; betas in [0, 1); non-negative noise, weight decay, EMA power, workers and threads; inference steps in
    [1, train_steps]; a whole number of noise draws, at least 1; symmetry averaging only over maps the policy trained
    with.
    """
    m, d, t = cfg["model"], cfg["diffusion"], cfg["train"]
    positive = {"[model] image_size": m["image_size"], "[model] horizon": m["horizon"],
                "[model] joint_width": m["joint_width"], "[model] visual_dim": m["visual_dim"],
                "[model] state_branch_dim": m["state_branch_dim"], "[model] kernel_size": m["kernel_size"],
                "[model] n_groups": m["n_groups"], "[model] step_embed_dim": m["step_embed_dim"],
                "[model] pooled_size": m["pooled_size"], "[diffusion] train_steps": d["train_steps"],
                "[train] epochs": t["epochs"], "[train] batch_size": t["batch_size"], "[train] lr": t["lr"],
                "[train] window_stride": t["window_stride"], "[train] val_stride": t["val_stride"]}
    positive.update({f"[model] stem_widths[{i}]": v for i, v in enumerate(m["stem_widths"])})
    positive.update({f"[model] down_dims[{i}]": v for i, v in enumerate(m["down_dims"])})
    for where, value in positive.items():
        if not value > 0:
            return f"{where} = {value} must be positive"
    for key in ("weight_decay", "state_noise_rot_deg", "state_noise_trans_mm", "num_workers", "cpu_threads",
                "val_max_windows", "ema_power"):
        if t[key] < 0:
            return f"[train] {key} = {t[key]} must not be negative"
    if len(m["stem_widths"]) != 2 or len(t["betas"]) != 2:
        return "[model] stem_widths and [train] betas take two values each"
    if not all(0 <= b < 1 for b in t["betas"]):
        return f"[train] betas = {list(t['betas'])} must lie in [0, 1)"
    if not 1 <= d["inference_steps"] <= d["train_steps"]:
        return f"[diffusion] inference_steps = {d['inference_steps']} must lie in [1, train_steps = {d['train_steps']}]"
    draws = d.get("noise_draws", 1)
    if isinstance(draws, bool) or not isinstance(draws, int) or draws < 1:
        return f"[diffusion] noise_draws = {draws!r} must be a whole number, at least 1"
    if d.get("average_symmetries") and not (t["quarter_turns"] or t["mirror"]):
        return ("[diffusion] average_symmetries = true averages over the rolls and mirrors the policy trained with; "
                "set [train] quarter_turns or mirror")
    return None


def manifest_fingerprint(manifest: Mapping[str, Any]) -> str:
    """SHA-256 of what a dataset trains on: splits, horizon, stats and each shard's path and hash (not the
    manifest's creation time, so rebuilding the same data keeps it)."""
    content = {"splits": manifest.get("splits"), "horizon": manifest.get("horizon"), "stats": manifest.get("stats"),
               "shards": sorted((s.get("path"), s.get("sha256")) for s in manifest.get("shards", []))}
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()


def check_resume(saved: Mapping[str, Any], saved_dataset: str | None, current: Mapping[str, Any], dataset: str,
                 source: str | os.PathLike) -> None:
    """A run may be resumed only on the dataset it was trained on (``manifest_fingerprint``; older checkpoints
    without one are not checked) and with the settings it was started with: epochs may grow (not under a cosine
    rate, which decays over the run's epochs), and workers, threads, image caching, torch.compile and the test-time
    symmetry averaging change no training result. ``saved`` and ``current`` are resolved configs
    (``Config.to_dict``)."""
    if saved_dataset is not None and saved_dataset != dataset:
        raise EndoError(f"--resume: {source} was trained on another dataset (its splits, stats or shards differ); "
                        "resume on the dataset it was trained on, or start a new run with --force")
    epochs = saved["train"].get("epochs"), current["train"].get("epochs")
    if current["train"].get("lr_schedule") == "cosine" and epochs[0] != epochs[1]:
        raise EndoError(f"--resume: {source} decays its cosine rate over {epochs[0]} epochs, and {epochs[1]} would "
                        f"raise the rate again mid-run; resume with --epochs {epochs[0]}, or start a new run with "
                        "--force")
    free = {("train", "epochs"), ("train", "num_workers"), ("train", "cpu_threads"), ("train", "cache_images"),
            ("train", "compile"), ("diffusion", "average_symmetries")}
    changed = [f"[{section}] {key} {saved[section].get(key)!r} -> {value!r}"
               for section in ("model", "diffusion", "train") for key, value in current[section].items()
               if (section, key) not in free and saved[section].get(key) != value]
    if changed:
        raise EndoError(f"--resume: {source} was started with other settings ({', '.join(changed)}); resume with "
                        "the same --preset, --config and --seed, or start a new run with --force")


# ---- checkpoints -------------------------------------------------------------------------------------------------


def check_checkpoint(ckpt: Mapping[str, Any], source: str | os.PathLike = "") -> None:
    """A policy checkpoint's layout (endotrain.checkpoint): ``config`` with model/diffusion/train tables,
    ``normaliser`` {mode, stats {state, action: {min, max, mean, std}}} and ``model`` weights."""
    hint = "; it was not written by endo train (or is damaged): retrain or copy it again"
    config = ckpt.get("config")
    if not isinstance(config, dict) or not all(isinstance(config.get(s), dict) for s in ("model", "diffusion",
                                                                                         "train")):
        raise EndoError(f"{_at(source)}checkpoint has no config with [model], [diffusion] and [train]{hint}")
    normaliser = ckpt.get("normaliser")
    stats = normaliser.get("stats") if isinstance(normaliser, dict) else None
    if not isinstance(stats, dict) or not isinstance(normaliser.get("mode"), str) or not all(
            isinstance(stats.get(k), dict) and all(_is_six_numbers(stats[k].get(s)) for s in ("min", "max", "mean",
                                                                                               "std"))
            for k in ("state", "action")):
        raise EndoError(f"{_at(source)}checkpoint has no normaliser (mode and 6-value state/action stats){hint}")
    if not isinstance(ckpt.get("model"), dict) or not ckpt["model"]:
        raise EndoError(f"{_at(source)}checkpoint has no model weights{hint}")


def _is_six_numbers(values: Any) -> bool:
    return isinstance(values, list) and len(values) == 6 and all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in values)


def check_weights(expected: Mapping[str, Any], given: Mapping[str, Any], source: str | os.PathLike = "") -> None:
    """The checkpoint's weights ``given`` fit the network its config describes (``expected``, e.g. a state dict
    built on torch's meta device): the same names and shapes (anything with a ``shape``)."""
    missing = [k for k in expected if k not in given]
    unexpected = [k for k in given if k not in expected]
    shapes = [k for k in expected if k in given and tuple(getattr(given[k], "shape", ())) !=
              tuple(expected[k].shape)]
    if missing or unexpected or shapes:
        first = (missing or unexpected or shapes)[0]
        raise EndoError(f"{_at(source)}the weights do not match the checkpoint's config ({len(missing)} missing, "
                        f"{len(unexpected)} unexpected, {len(shapes)} of another shape, e.g. {first!r}); "
                        "the file was edited or mixed from two runs: use the run's own best.pt or last.pt")


def check_inference_steps(steps: int, train_steps: int) -> None:
    """DDIM inference steps must lie in [1, train_steps] (outside it the sampler returns its starting noise)."""
    if isinstance(steps, bool) or not isinstance(steps, int | np.integer) or not 1 <= steps <= train_steps:
        raise SettingError("steps", "DDIM step count", steps, f"is outside [1, {train_steps}] (the policy's diffusion "
                           "timesteps; beyond them the sampler returns its starting noise)")
