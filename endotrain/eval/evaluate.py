"""``endo eval``: the paper's evaluation protocol (docs/design.md, "Evaluation protocol") over a dataset split.

Every method is scored on the same candidate windows: starts t (stride s) whose frames t..t+K are all tracked, K =
max(dataset horizon, w, every policy's k). A window predictor (the policy under the ORACLE state, the sanity rows)
predicts the k step actions at t from (I_t, I_{t+k}, T_t); its relative motion over w steps is the product of the
first w (paper, eq. 1). External trajectories and the SfM baseline are Sim(3)-aligned per sequence (per sub-model)
and a window is scored only when all its frames t..t+w are registered in one model. Coverage is the share of tracked
frames that receive a finite estimate (a window predictor's window at t gives t..t+k theirs). Texture and
illumination bins are the bottom and top 25% of the scores of ALL candidate windows of the split (one global
distribution, shared by every method). Table 1 averages the sequences' means (``endotrain.eval.report``).

Beyond the paper: an autoregressive rollout (the predictor's own estimate is the next state; ATE and drift) and the
disagreement of overlapping windows as a per-frame confidence, with its Spearman correlation to the actual error.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np

from endocal.artifacts import Hashed, sha256_file
from endocal.dataset.contract import load_manifest, off_centre_camera, window_starts, window_targets
from endocal.dataset.shard import SequenceData, read_shard
from endocal.dataset.validate import require_shards_match
from endocal.errors import EndoError, SettingError, no_file
from endocal.geometry import matrix_to_pose6d, pose6d_to_matrix
from endotrain.eval import metrics, sfm_jobs
from endotrain.eval.baselines import sanity
from endotrain.eval.baselines.alignment import align_trajectory
from endotrain.eval.baselines.trajectory_io import Trajectory, discover, load_trajectory, trajectory_files
from endotrain.eval.progress import EvalProgress
from endotrain.eval.sfm_jobs import SfMRun

# A test sequence whose frames fit in this is read whole, so that its reads stay out of the methods' timings; a
# longer one is read a batch of windows at a time (a 60-minute sequence at 160 px is 8.3 GB).
IN_MEMORY_BYTES = 1 << 30

if TYPE_CHECKING:
    from endocal.progress import JobProgress
    from endotrain.policy import Policy

MATCHES = ("auto", "time", "index")
MAPPERS = ("global", "incremental")
SYMMETRIES = ("auto", "on", "off")


class Predictor(Protocol):
    """What ``endotrain.policy.Policy`` offers and every window predictor here follows. A predictor whose
    ``needs_window_frames`` is true (a policy that chains its flow through the window) also takes ``frames``."""

    horizon: int

    def predict(self, img_t: np.ndarray, img_tk: np.ndarray, state6d: np.ndarray, steps: int | None = None,
                seed: int = 0) -> np.ndarray:
        """Step actions (B, k, 6) in 6D (rotvec rad, t mm) for B windows (images uint8 (B, S, S, 3) RGB)."""
        ...


@dataclass
class EvalConfig:
    """Options of one evaluation (the ``endo eval`` flags)."""

    split: str = "test"
    w: int = 8
    stride: int = 1
    steps: int | None = None  # DDIM steps of the policy; None = the checkpoint's own (its [diffusion] inference_steps)
    # Average the policy over the rolls and mirrors it trained with: auto = its [diffusion] average_symmetries.
    symmetries: Literal["auto", "on", "off"] = "auto"
    noise_draws: int | None = None  # samples averaged per window; None = the checkpoint's own [diffusion] noise_draws
    seed: int = 0
    batch: int = 64
    rollout: bool = False
    match: Literal["auto", "time", "index"] = "auto"  # how TUM stamps find their frames
    sfm_mapper: Literal["global", "incremental"] = "global"  # GLOMAP or COLMAP's incremental mapper
    sfm_size: int | None = None  # side (px) of SfM's undistorted images; None = the source video's own resolution
    sfm_threads: int = 1  # COLMAP's threads: 1 gives the same trajectories each run, -1 every core
    challenge: str | None = None  # a sequence reported apart from the others (paper, Table 1 breakdown)
    device: str = "auto"  # where policies run: auto (cuda when available), cuda or cpu

    def __post_init__(self) -> None:
        if self.match not in MATCHES:
            raise SettingError("match", "trajectory matching", self.match, f"is not one of {', '.join(MATCHES)}")
        if self.symmetries not in SYMMETRIES:
            raise SettingError("symmetries", "symmetry averaging", self.symmetries,
                               f"is not one of {', '.join(SYMMETRIES)}")
        if self.sfm_mapper not in MAPPERS:
            raise SettingError("mapper", "SfM mapper", self.sfm_mapper, f"is not one of {', '.join(MAPPERS)}")
        if self.sfm_size is not None and self.sfm_size < 32:
            raise SettingError("sfm_size", "SfM image size", self.sfm_size, "is below 32 px")
        if self.sfm_threads == 0 or self.sfm_threads < -1:
            raise SettingError("sfm_threads", "SfM thread count", self.sfm_threads, "must be -1 (every core) or >= 1")
        if self.batch < 1:
            raise SettingError("batch", "batch of windows", self.batch, "must be at least 1")
        if self.steps is not None and self.steps < 1:
            raise SettingError("steps", "DDIM step count", self.steps, "must be at least 1 (or the checkpoint's own)")
        if self.noise_draws is not None and self.noise_draws < 1:
            raise SettingError("noise_draws", "noise draws", self.noise_draws,
                               "must be at least 1 (or the checkpoint's own)")


@dataclass
class MethodResult:
    """Per-window errors and per-sequence coverage of one method, plus what else was measured for it."""

    name: str
    kind: str  # policy | sanity | trajectory | sfm
    key: str  # short machine id in report.json: policy-<stem>, sfm-sift, traj-<folder>, identity, mean-motion
    sequence: list[str] = field(default_factory=list)
    start: list[np.ndarray] = field(default_factory=list)
    trans_mm: list[np.ndarray] = field(default_factory=list)
    rot_rad: list[np.ndarray] = field(default_factory=list)
    covered: dict[str, tuple[int, int]] = field(default_factory=dict)
    scale: dict[str, float] = field(default_factory=dict)
    runtime_s: dict[str, float] = field(default_factory=dict)
    inputs: dict[str, str] = field(default_factory=dict)  # seq -> what the method ran on (SfM: which frames, size)
    settings: dict[str, Any] = field(default_factory=dict)  # how it ran (a policy: preset, size, maps averaged)
    rollout: dict[str, dict[str, float]] = field(default_factory=dict)
    confidence: dict[str, np.ndarray] = field(default_factory=dict)  # seq -> (2, N) disagreement, error
    trajectory: dict[str, np.ndarray] = field(default_factory=dict)  # seq -> (N, 4, 4) estimate, NaN where missing
    rollout_trajectory: dict[str, np.ndarray] = field(default_factory=dict)  # seq -> (N, 4, 4) own-state rollout
    notes: list[str] = field(default_factory=list)

    def add(self, seq: str, starts: np.ndarray, trans: np.ndarray, rot: np.ndarray) -> None:
        """Record the scored windows of one sequence: starts, translation (mm) and rotation (rad) errors."""
        self.sequence += [seq] * len(starts)
        self.start.append(np.asarray(starts, np.int64))
        self.trans_mm.append(np.asarray(trans, np.float64))
        self.rot_rad.append(np.asarray(rot, np.float64))

    def windows(self) -> dict[str, np.ndarray]:
        """All scored windows: sequence, start, trans_mm, rot_deg."""
        def cat(xs: list[np.ndarray], dt: type) -> np.ndarray:
            return np.concatenate(xs).astype(dt) if xs else np.zeros(0, dt)

        return {"sequence": np.asarray(self.sequence, dtype=object), "start": cat(self.start, np.int64),
                "trans_mm": cat(self.trans_mm, np.float64), "rot_deg": np.rad2deg(cat(self.rot_rad, np.float64))}

    def coverage_pct(self, sequences: Sequence[str] | None = None) -> float:
        """Share (%) of tracked frames with an estimate, pooled over ``sequences`` (default all; NaN if none)."""
        keys = list(self.covered) if sequences is None else [s for s in sequences if s in self.covered]
        hit = sum(self.covered[s][0] for s in keys)
        total = sum(self.covered[s][1] for s in keys)
        return 100.0 * hit / total if total else float("nan")


@dataclass
class EvaluationResult:
    """Everything ``endo eval`` measured: per-method results, the window scores and the global bins."""

    config: EvalConfig
    dataset: str
    sequences: list[str]
    methods: list[MethodResult]
    scores: dict[str, dict[str, np.ndarray]]  # seq -> {start, texture, illum}
    bins: dict[str, metrics.QuartileBins]
    truth: dict[str, np.ndarray]  # seq -> (N, 4, 4) anchored truth (for plots)
    notes: list[str] = field(default_factory=list)
    sources: dict[str, list[str]] = field(default_factory=dict)  # policies, trajectories, baselines as asked for
    trajectory_files: dict[str, Path] = field(default_factory=dict)  # what external trajectories were read from
    checkpoints: list[Hashed] = field(default_factory=list)  # the policies' files and the hashes of the bytes loaded

    def inputs(self) -> dict[str, Any]:
        """What a report or an export names as its inputs (``endocal.artifacts.header``)."""
        policies = {f"policy{i}": checkpoint for i, checkpoint in enumerate(self.checkpoints)}
        return {"manifest": Path(self.dataset) / "manifest.json"} | policies | self.trajectory_files

    def window_scores(self, method: MethodResult) -> dict[str, np.ndarray]:
        """Texture and illumination score of each of a method's scored windows, and their global ranks (the keys
        ``texture_rank``, ``illum_rank``: what the quartile bins are drawn by)."""
        win = method.windows()
        keys = ("texture", "illum", "texture_rank", "illum_rank")
        out = {key: np.zeros(len(win["start"]), np.int64 if key.endswith("_rank") else np.float64) for key in keys}
        for seq in self.sequences:
            sel = win["sequence"] == seq
            if not sel.any():
                continue
            sc = self.scores[seq]
            pos = np.searchsorted(sc["start"], win["start"][sel])
            for key in keys:
                out[key][sel] = sc[key][pos]
        return out


def split_shards(manifest: dict[str, Any], dataset: Path, split: str) -> dict[str, Path]:
    """Shard path of each sequence of ``split``, in manifest order."""
    ids = manifest.get("splits", {}).get(split)
    if ids is None:
        raise EndoError(f"the dataset has no split {split!r}; use one of {', '.join(manifest.get('splits', {}))}")
    if not ids:
        raise EndoError(f"split {split!r} of the dataset is empty; evaluate another split")
    by_seq = {s["sequence"]: dataset / s["path"] for s in manifest.get("shards", [])}
    missing = [i for i in ids if i not in by_seq]
    if missing:
        raise EndoError(f"manifest.json lists no shard for {', '.join(missing)}; rebuild the dataset")
    return {i: by_seq[i] for i in ids}


def undistorted_K(manifest: dict[str, Any]) -> np.ndarray:
    """Pinhole matrix of the shard images: ``camera_undistorted.K`` if the manifest stores it, else derived from
    the source camera exactly as build-dataset made the images (``endocal.camera.undistorted_camera``)."""
    from endocal.camera import CameraModel, undistorted_camera

    if "camera_undistorted" in manifest:
        return np.asarray(manifest["camera_undistorted"]["K"], dtype=np.float64)
    cam = manifest.get("camera")
    if not cam:
        raise EndoError("manifest.json has no camera; rebuild the dataset so the SfM baseline knows the intrinsics")
    cam = cam.get("camera", cam)
    return undistorted_camera(CameraModel.from_dict(cam), int(manifest.get("size", 160))).K


def _predict_options(predictor: Predictor, seq: SequenceData, starts: np.ndarray, k: int) -> dict[str, Any]:
    """The ``predict`` options of the windows at ``starts``: ``frames`` (B, k + 1, S, S, 3) for a predictor that
    needs every frame of its windows, and for a policy that averages mapped copies ``batch_size`` in those copies,
    so that all B windows go through its network in one pass."""
    options: dict[str, Any] = {}
    if getattr(predictor, "needs_window_frames", False):
        options["frames"] = seq.images[np.asarray(starts)[:, None] + np.arange(k + 1)]
    if hasattr(predictor, "maps"):
        options["batch_size"] = len(starts) * len(predictor.maps)
    return options


def predict_windows(predictor: Predictor, seq: SequenceData, starts: np.ndarray, cfg: EvalConfig) -> np.ndarray:
    """Predicted step actions (B, k, 6) for the windows at ``starts`` under the oracle state, in batches."""
    k = predictor.horizon
    pose6d = seq.pose6d
    out = []
    for b in range(0, len(starts), cfg.batch):
        t = starts[b:b + cfg.batch]
        pred = predictor.predict(seq.images[t], seq.images[t + k], pose6d[t], steps=cfg.steps, seed=cfg.seed,
                                 **_predict_options(predictor, seq, t, k))
        out.append(np.asarray(pred, dtype=np.float64).reshape(len(t), k, 6))
    return np.concatenate(out) if out else np.zeros((0, k, 6))


def rollout(predictor: Predictor, seq: SequenceData, cfg: EvalConfig) -> tuple[np.ndarray, dict[str, float], int]:
    """Autoregressive rollout over each tracked run: the state at t is the predictor's OWN estimate, it predicts
    k steps, the estimate at t + k becomes the next state. Starts from the true pose at each run's first frame; a
    run ends early at a non-finite prediction (a diverged step has no state to go on from).

    Returns the estimate (N, 4, 4; NaN where none), ATE (Sim(3) and SE(3)) and drift over the longest run, and the
    number of runs cut short by a non-finite prediction.
    """
    k = predictor.horizon
    n = len(seq)
    est = np.full((n, 4, 4), np.nan)
    valid = seq.valid.astype(bool)
    runs = [(a, b) for a, b in metrics.runs(valid) if b - a > k]
    best: tuple[int, int] | None = None
    diverged = 0
    for a, b in runs:
        est[a] = seq.pose[a]
        t = a
        while t + k < b:
            state = matrix_to_pose6d(est[t])[None].astype(np.float32)
            pred = np.asarray(predictor.predict(seq.images[t:t + 1], seq.images[t + k:t + k + 1], state,
                                                steps=cfg.steps, seed=cfg.seed,
                                                **_predict_options(predictor, seq, np.array([t]), k)),
                              dtype=np.float64).reshape(k, 6)
            if not np.isfinite(pred).all():
                diverged += 1
                break
            T = est[t]
            for i, dT in enumerate(pose6d_to_matrix(pred), start=1):
                T = T @ dT
                est[t + i] = T
            t += k
        if best is None or t + 1 - a > best[1] - best[0]:
            best = (a, t + 1)
    if best is None or best[1] - best[0] < 3:
        return est, {}, diverged
    sl = slice(*best)
    stats: dict[str, float] = {"frames": float(best[1] - best[0])}
    for label, with_scale in (("sim3", True), ("se3", False)):
        try:
            ate = metrics.absolute_trajectory_error(est[sl], seq.pose[sl], with_scale=with_scale)
        except ValueError:
            continue
        stats[f"ate_{label}_mm"] = ate.ate_rmse_mm
        stats["drift_per_100mm"] = ate.drift_per_100mm
        stats["path_mm"] = ate.path_length_mm
    return est, stats, diverged


def evaluate_predictor(result: MethodResult, predictor: Predictor, seq_id: str, seq: SequenceData,
                       candidates: np.ndarray, cfg: EvalConfig) -> None:
    """Score one window predictor on one sequence (oracle state), and its confidence and rollout if asked."""
    k = predictor.horizon
    starts = np.intersect1d(candidates, window_starts(seq.valid, k))
    n = len(seq)
    tic = time.perf_counter()
    pred = predict_windows(predictor, seq, starts, cfg)
    result.runtime_s[seq_id] = time.perf_counter() - tic
    finite = np.isfinite(pred).reshape(len(starts), -1).all(axis=1)
    if not finite.all():
        # A diverged prediction is no estimate (coverage counts "valid" ones) and would turn every mean into NaN.
        result.notes.append(f"{seq_id}: {np.count_nonzero(~finite)} windows predicted non-finite motion; not scored, "
                            "their frames not covered")
        starts, pred = starts[finite], pred[finite]
    if len(starts):
        trans, rot = metrics.window_rpe(pred, window_targets(seq.pose, starts, cfg.w), cfg.w)
    else:
        trans = rot = np.zeros(0)
    result.add(seq_id, starts, trans, rot)
    # A window estimates the k frames after t whatever w is scored: a shorter w must not lower the coverage. Nor
    # may a longer horizon of another checkpoint in the run: the candidates reach its k frames ahead, so the last
    # windows of each run that this predictor can make alone are predicted too, for the coverage only.
    own = np.setdiff1d(window_starts(seq.valid, k, cfg.stride), candidates)
    if len(own):
        extra = predict_windows(predictor, seq, own, cfg)
        own = own[np.isfinite(extra).reshape(len(own), -1).all(axis=1)]
    reached = metrics.frames_of_windows(np.concatenate([starts, own]), k, n)
    result.covered[seq_id] = (int(np.count_nonzero(reached & seq.valid)), int(seq.valid.sum()))
    est = np.full((n, 4, 4), np.nan)
    if len(starts):
        # Each frame's estimate for plots: the window that starts w frames earlier (oracle state at its start).
        est[starts + cfg.w] = seq.pose[starts] @ metrics.chain_steps(pred, cfg.w)
        dis, err = metrics.window_disagreement(seq.pose[starts], pred, starts, seq.pose, n)
        result.confidence[seq_id] = np.stack([dis, err])
    result.trajectory[seq_id] = est
    if cfg.rollout:
        rolled, stats, diverged = rollout(predictor, seq, cfg)
        if diverged:
            result.notes.append(f"{seq_id}: the rollout predicted non-finite motion; {diverged} of its tracked "
                                "runs end there")
        result.rollout_trajectory[seq_id] = rolled
        if stats:
            result.rollout[seq_id] = stats


def evaluate_trajectory(result: MethodResult, traj: Trajectory | None, seq_id: str, seq: SequenceData,
                        candidates: np.ndarray, cfg: EvalConfig) -> None:
    """Score one external (or SfM) trajectory on one sequence after per-model Sim(3) alignment to the truth."""
    valid = seq.valid.astype(bool)
    if traj is None or len(traj.frames) == 0:
        result.covered[seq_id] = (0, int(valid.sum()))
        result.add(seq_id, np.zeros(0, np.int64), np.zeros(0), np.zeros(0))
        result.notes.append(f"{seq_id}: no registered frames; scored as not covered")
        return
    aligned = align_trajectory(traj, seq.pose, valid)
    result.notes += aligned.notes
    starts = np.concatenate([metrics.scorable_starts(candidates, aligned.segment == s, cfg.w)
                             for s in aligned.alignments] or [np.zeros(0, np.int64)])
    starts = np.sort(starts)
    if len(starts):
        trans, rot = metrics.trajectory_window_rpe(aligned.T_anchor_camera, seq.pose, starts, cfg.w)
    else:
        trans = rot = np.zeros(0)
    result.add(seq_id, starts, trans, rot)
    result.covered[seq_id] = (int(np.count_nonzero(aligned.estimated & valid)), int(valid.sum()))
    if aligned.alignments:
        largest = max(aligned.alignments, key=lambda s: int(np.count_nonzero(aligned.segment == s)))
        result.scale[seq_id] = aligned.alignments[largest].scale
    result.trajectory[seq_id] = aligned.T_anchor_camera


def load_policy(path: str | os.PathLike, device: str = "cpu", symmetries: str = "auto",
                noise_draws: int | None = None) -> Policy:
    """A trained policy checkpoint through ``endotrain.policy.Policy.load`` on ``device`` (auto, cuda or cpu);
    ``symmetries`` on or off overrides its ``[diffusion] average_symmetries``, ``noise_draws`` its
    ``[diffusion] noise_draws``."""
    try:
        from endotrain.policy import Policy
        from endotrain.train import resolve_device
    except ImportError as err:
        raise EndoError(f"cannot load policies: endotrain.policy is unavailable ({err})") from None
    if not Path(path).is_file():
        raise no_file(path, f"checkpoint {path} does not exist", "checkpoint file", ".pt")
    policy = Policy.load(path, resolve_device(device))
    if symmetries != "auto":
        policy.average_symmetries = symmetries == "on"
    if noise_draws is not None:
        policy.noise_draws = noise_draws
    return policy


def check_symmetries(name: str, predictor: Predictor, manifest: dict[str, Any]) -> None:
    """EndoError when ``predictor`` averages over rolled or mirrored windows (a policy with more than one of
    ``maps``) on a dataset whose camera those maps do not fit (``off_centre_camera``)."""
    problem = off_centre_camera(manifest)
    if problem and len(getattr(predictor, "maps", ())) > 1:
        raise EndoError(f"{name} averages over rolled and mirrored windows, but {problem}; score it in one "
                        "pass (endo eval or endo export trajectories with --symmetries off)")


def _window_predictors(predictors: Mapping[str, Predictor], policies: Sequence[str | os.PathLike], w: int,
                       notes: list[str], device: str = "cpu", symmetries: str = "auto",
                       noise_draws: int | None = None,
                       checkpoints: list[Hashed] | None = None) -> list[tuple[MethodResult, Predictor]]:
    """Ready predictors and loaded checkpoints with a horizon of at least ``w``; the others are noted and skipped.
    A checkpoint that cannot be loaded is an EndoError before any work: a report without the policy the user named
    would read as complete. ``checkpoints`` receives each checkpoint's path and the SHA-256 of the bytes loaded."""
    window_predictors: list[tuple[MethodResult, Predictor]] = []
    for name, pred in predictors.items():
        window_predictors.append((MethodResult(name, "policy", "policy-" + name.lower().replace(" ", "-")), pred))
    for path in policies:
        try:
            pred = load_policy(path, device, symmetries, noise_draws)
        except EndoError:
            raise
        except Exception as err:
            raise EndoError(f"policy {path} could not be loaded ({type(err).__name__}: {err}); pass a run's "
                            "best.pt or last.pt") from None
        if checkpoints is not None:
            checkpoints.append(pred.checkpoint or Hashed(path, sha256_file(path)))
        name, key = f"Policy ({Path(path).stem})", f"policy-{Path(path).stem}"
        if any(r.name == name for r, _ in window_predictors):  # run1/best.pt and run2/best.pt
            name = f"Policy ({Path(path).parent.name}/{Path(path).stem})"
            key = f"policy-{Path(path).parent.name}-{Path(path).stem}"
        if symmetries == "on" and len(pred.maps) == 1:
            notes.append(f"{name}: trained without rolls or mirrors, so --symmetries on has nothing to average; "
                         "it ran in one pass")
        window_predictors.append((MethodResult(name, "policy", key, settings=pred.describe()), pred))
    kept = []
    for res, pred in window_predictors:
        if int(pred.horizon) < w:
            notes.append(f"{res.name}: horizon k={pred.horizon} is shorter than the window w={w}; skipped "
                         f"(evaluate with w = {pred.horizon} or use a checkpoint with k >= {w})")
        else:
            kept.append((res, pred))
    return kept


def _sanity_rows(manifest: dict[str, Any], dataset: Path, k: int) -> list[tuple[MethodResult, Predictor]]:
    """The identity and mean-motion predictors (the mean step from the manifest's stats, else from the train
    shards)."""
    train_steps = []
    action_stats = manifest.get("stats", {}).get("action")
    if not (action_stats and action_stats.get("mean") is not None):
        for seq_id in manifest.get("splits", {}).get("train", []):
            tr = read_shard(split_shards(manifest, dataset, "train")[seq_id], images=False)
            train_steps.append(window_targets(tr.pose, window_starts(tr.valid, 1), 1).reshape(-1, 6))
    mean_step = sanity.mean_train_step(action_stats, train_steps)
    return [(MethodResult(sanity.IdentityPredictor.name, "sanity", "identity"), sanity.IdentityPredictor(k)),
            (MethodResult(sanity.ConstantMotionPredictor.name, "sanity", "mean-motion"),
             sanity.ConstantMotionPredictor(k, mean_step))]


def _external(trajectories: Sequence[str | os.PathLike], manifest: dict[str, Any], shards: dict[str, Path],
              split: str) -> list[tuple[MethodResult, dict[str, Path]]]:
    """One method per folder of external trajectories, with the files it holds for each sequence; EndoError for a
    folder that names no sequence of the split."""
    external: list[tuple[MethodResult, dict[str, Path]]] = []
    for folder in trajectories:
        found = discover(folder)
        folder_path = Path(folder)
        name, key = folder_path.name, f"traj-{folder_path.name}"
        if any(r.name == name for r, _ in external):  # runs/a/traj and runs/b/traj
            name, key = f"{folder_path.parent.name}/{name}", f"traj-{folder_path.parent.name}-{name}"
        if any(r.key == key for r, _ in external) or \
                sum(Path(f).resolve() == folder_path.resolve() for f in trajectories) > 1:
            raise EndoError(f"--trajectories {folder}: given twice, or another folder gives the same method name "
                            f"{name!r}; give each method's folder once, under a distinct name")
        res = MethodResult(name, "trajectory", key)
        for seq_id in sorted(set(found) - set(shards)):
            where = "in another split" if any(seq_id in v for v in manifest.get("splits", {}).values()) else \
                "not in the dataset"
            res.notes.append(f"trajectory {found[seq_id]}: sequence {seq_id!r} is {where}; ignored")
        if not set(found) & set(shards):  # a method with nothing to score: a wrong folder, not a result
            raise EndoError(f"--trajectories {folder}: none names a sequence of split {split!r} "
                            f"({', '.join(shards)}); name files <sequence id>.txt or folders <sequence id>/sparse/N")
        external.append((res, found))
    return external


def _sfm_method(baselines: Sequence[str], manifest: dict[str, Any],
                notes: list[str]) -> tuple[MethodResult | None, np.ndarray | None]:
    """The SfM baseline's result row and the intrinsics it runs with (None when not asked for or pycolmap is
    missing)."""
    sfm_res, K_sfm = None, None
    for name in dict.fromkeys(baselines):  # a baseline named twice runs once
        if name != "sfm-sift":
            raise EndoError(f"unknown baseline {name!r}; the available baseline is sfm-sift")
        from endotrain.eval.baselines.sfm import pycolmap_missing

        missing = pycolmap_missing()
        if missing:
            notes.append(missing)
        else:
            sfm_res = MethodResult("SfM (SIFT)", "sfm", "sfm-sift")
            K_sfm = undistorted_K(manifest)
    return sfm_res, K_sfm


def _frame_counts(shards: dict[str, Path]) -> dict[str, int]:
    """Frames of each sequence (the units of the evaluation's progress)."""
    return {seq_id: len(read_shard(path, images=False)) for seq_id, path in shards.items()}


def _candidates(shards: dict[str, Path], k: int, cfg: EvalConfig
                ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, np.ndarray]], dict[str, metrics.QuartileBins]]:
    """Candidate windows of every sequence, their scores and the score bins over the whole split."""
    scores: dict[str, dict[str, np.ndarray]] = {}
    candidates: dict[str, np.ndarray] = {}
    for seq_id, path in shards.items():
        meta = read_shard(path, images=False)
        cand = window_starts(meta.valid, k, cfg.stride)
        tex, ill = metrics.window_scores(meta.texture, meta.brightness, cand, cfg.w)
        candidates[seq_id] = cand
        scores[seq_id] = {"start": cand, "texture": tex, "illum": ill}
    if not any(len(c) for c in candidates.values()):
        raise EndoError(f"no sequence of split {cfg.split!r} has {k + 1} consecutive tracked frames, so no window "
                        f"of w = {cfg.w} can be scored; evaluate a shorter window")
    bins = {}
    for score in ("texture", "illum"):
        every = np.concatenate([s[score] for s in scores.values()])
        ranks = np.split(metrics.score_ranks(every), np.cumsum([len(s[score]) for s in scores.values()])[:-1])
        for s, r in zip(scores.values(), ranks, strict=True):
            s[f"{score}_rank"] = r
        bins[score] = metrics.quartile_bins(every)
    return candidates, scores, bins


def _score_sfm(sfm_res: MethodResult, run: SfMRun, seq_id: str, seq: SequenceData, cand: np.ndarray,
               cfg: EvalConfig) -> None:
    """Score one sequence's SfM run (a failed run scores its windows as not covered)."""
    sfm_res.notes += run.notes
    if run.source is not None:
        sfm_res.inputs[seq_id] = run.source
    if run.result is None:
        sfm_res.notes.append(f"{seq_id}: SfM failed ({run.error}); scored as not covered")
        evaluate_trajectory(sfm_res, None, seq_id, seq, cand, cfg)
        return
    sfm_res.runtime_s[seq_id] = run.result.runtime_s
    evaluate_trajectory(sfm_res, run.result.trajectory, seq_id, seq, cand, cfg)
    if run.result.mapper != cfg.sfm_mapper:
        sfm_res.notes.append(f"{seq_id}: mapper {run.result.mapper} used")


def _score_sequence(seq_id: str, seq: SequenceData, cand: np.ndarray,
                    predictors: Sequence[tuple[MethodResult, Predictor]],
                    external: Sequence[tuple[MethodResult, Mapping[str, Path]]], shown: EvalProgress,
                    cfg: EvalConfig) -> None:
    """Score the window predictors and the external trajectories on one sequence."""
    for res, pred in predictors:
        shown.method(seq_id, res.name)
        evaluate_predictor(res, pred, seq_id, seq, cand, cfg)
        shown.method_done(seq_id)
    for res, found in external:
        shown.method(seq_id, res.name)
        traj = None
        if seq_id in found:
            try:
                traj = load_trajectory(found[seq_id], seq_id, seq.time, cfg.match)
            except EndoError as err:
                res.notes.append(f"{seq_id}: {err}")
        evaluate_trajectory(res, traj, seq_id, seq, cand, cfg)
        shown.method_done(seq_id)


def evaluate(dataset: str | os.PathLike, cfg: EvalConfig | None = None,
             predictors: Mapping[str, Predictor] | None = None, policies: Sequence[str | os.PathLike] = (),
             trajectories: Sequence[str | os.PathLike] = (), baselines: Sequence[str] = (),
             workdir: str | os.PathLike | None = None,
             progress: JobProgress | None = None) -> EvaluationResult:
    """Evaluate every method on one split of a dataset (see the module docstring for the protocol).

    ``predictors`` are ready window predictors (name -> object), ``policies`` checkpoint paths, ``trajectories``
    folders of external trajectories (``<sequence>.txt`` TUM or ``<sequence>/sparse/N``), ``baselines`` names of
    baselines to run (``sfm-sift``); SfM models are written under ``workdir/sfm/<sequence>``. A method that cannot
    run (horizon < w, pycolmap missing) is reported in ``notes`` and the others still run; a checkpoint that
    cannot be loaded raises ``EndoError`` before any work.
    ``progress`` shows the split as one job, a bar per sequence and one line per finished sequence.
    """
    cfg = cfg or EvalConfig()
    if cfg.w < 1 or cfg.stride < 1:
        raise EndoError(f"the window w ({cfg.w}) and the stride ({cfg.stride}) must be at least 1")
    missing = [str(p) for p in policies if not Path(p).is_file()]
    if missing:  # a mistyped path must not give a report without the policy
        raise no_file(missing[0], f"policy checkpoint {missing[0]} does not exist; check its path", "checkpoint file",
                      ".pt")
    dataset = Path(dataset)
    manifest = load_manifest(dataset)
    shards = split_shards(manifest, dataset, cfg.split)
    require_shards_match(dataset, manifest, shards)
    if cfg.challenge is not None and cfg.challenge not in shards:
        raise SettingError("challenge", "challenge sequence", cfg.challenge,
                           f"is not a sequence of split {cfg.split!r}; choose one of {', '.join(shards)}")
    notes: list[str] = []
    checkpoints: list[Hashed] = []
    window_predictors = _window_predictors(predictors or {}, policies, cfg.w, notes, cfg.device, cfg.symmetries,
                                           cfg.noise_draws, checkpoints)
    # A policy reads I_{t+k}: with a k beyond the dataset's horizon (a checkpoint of another build) the candidates
    # must reach that far too, or it would be scored on fewer windows than the other methods.
    K_windows = max(int(manifest.get("horizon", cfg.w)), cfg.w, *(int(p.horizon) for _, p in window_predictors))
    for res, pred in window_predictors:
        check_symmetries(res.name, pred, manifest)
    sanity_rows = _sanity_rows(manifest, dataset, K_windows)
    external = _external(trajectories, manifest, shards, cfg.split)
    sfm_res, K_sfm = _sfm_method(baselines, manifest, notes)
    # First pass: candidate windows and their scores over the whole split (the global bin distribution).
    candidates, scores, bins = _candidates(shards, K_windows, cfg)

    truth: dict[str, np.ndarray] = {}
    shown = EvalProgress(progress, _frame_counts(shards),
                         len(window_predictors) + len(sanity_rows) + len(external) + (sfm_res is not None))
    with contextlib.ExitStack() as stack:
        sfm = None if sfm_res is None else stack.enter_context(
            sfm_jobs.SfMRunner(manifest, dataset, shards, K_sfm, cfg, workdir))
        for seq_id, path in shards.items():
            shown.sequence(seq_id)
            seq = read_shard(path, images="lazy")
            if int(np.prod(seq.images.shape)) <= IN_MEMORY_BYTES:
                seq.images = seq.images[:]
            truth[seq_id] = seq.pose
            _score_sequence(seq_id, seq, candidates[seq_id], window_predictors + sanity_rows, external, shown, cfg)
            if sfm is not None:
                shown.method(seq_id, "SfM (in a worker process)" if sfm.parallel else "SfM")
                _score_sfm(sfm_res, sfm.run(seq_id, seq, shown.sfm_stage(seq_id)), seq_id, seq, candidates[seq_id],
                           cfg)
                shown.method_done(seq_id)
            shown.sequence_done(seq_id, [r for r, _ in window_predictors + external] + [sfm_res] * (sfm_res is not None)
                                + [r for r, _ in sanity_rows])
        if sfm is not None and sfm.parallel:
            for res, _ in window_predictors:
                res.notes.append(f"timed while SfM ran in {sfm.workers} worker processes on the same cores")
            sfm_res.notes.append(f"the sequences ran side by side in {sfm.workers} worker processes: each runtime is "
                                 f"one sequence's on shared cores")

    methods = [r for r, _ in window_predictors] + [r for r, _ in external]
    methods += [sfm_res] if sfm_res is not None else []
    methods += [r for r, _ in sanity_rows]
    sources = {"policies": [str(p) for p in policies], "trajectories": [str(t) for t in trajectories],
               "baselines": list(baselines)}
    read = {f"trajectory {res.name}/{seq_id}/{name}": file for res, found in external
            for seq_id, path in found.items() if seq_id in shards for name, file in trajectory_files(path).items()}
    return EvaluationResult(cfg, str(dataset), list(shards), methods, scores, bins, truth, notes, sources, read,
                            checkpoints)
