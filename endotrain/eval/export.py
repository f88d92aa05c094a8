"""``endo export``: a dataset's ground truth and every evaluated method's poses as TUM / KITTI files, and one
sequence as a COLMAP text model with its undistorted frames.

Trajectories (``export_trajectories``) are the ones ``endo eval`` scores (``endotrain.eval.evaluate``), all in the
sequence's anchor frame, one file per sequence:

* ``truth``: the anchored ground truth ``T_anchor_camera`` at every tracked frame.
* ``<method>/windows``: the oracle windows composed onto the truth, frame t+w holding ``T_true(t) @ dT(t, t+w)``
  (for a policy the chained prediction of the window at t, for an SfM or external trajectory its aligned relative
  motion ``inv(P_t) P_{t+w}``), one pose per scored window. Its absolute error against the truth is exactly endo's
  window RPE (Sturm et al. 2012, eq. 2 with delta = w): ``inv(T_true(t+w)) T_true(t) dT = inv(dT_true) dT``. So
  ``evo_ape`` (no alignment) on it reproduces endo's per-window figures.
* ``<method>/rollout``: a policy's autoregressive rollout (``--rollout``); ``evo_ape --align --correct_scale``
  with ``--t_start`` / ``--t_end`` of the longest tracked run (the run endo scores) reproduces endo's Sim(3) ATE.
* ``<method>/aligned``: an SfM or external trajectory after endo's per-model Sim(3) alignment; ``evo_rpe --delta w
  --delta_unit f --all_pairs`` reproduces endo's RPE where the trajectory has no gap (evo pairs poses by index).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from endocal.artifacts import header, sha256_file, write_json
from endocal.camera import CameraModel
from endocal.dataset.contract import load_manifest
from endocal.dataset.shard import read_shard
from endocal.dataset.validate import require_shards_match
from endocal.errors import EndoError, SettingError
from endocal.export.trajectory import FORMATS, unit_factor, write_kitti
from endocal.geometry import relative
from endocal.writable import check_out_folder, replacing_folder
from endotrain.eval import metrics
from endotrain.eval.evaluate import (
    EvalConfig,
    EvaluationResult,
    MethodResult,
    Predictor,
    evaluate,
    split_shards,
    undistorted_K,
)

if TYPE_CHECKING:
    from endocal.progress import JobProgress

EXPORT_SCHEMA = "endo.export"
EXPORT_SCHEMA_VERSION = 1
EARLIER = ("export.json",)  # what an earlier export holds: --force replaces only such a folder


@dataclass
class ExportResult:
    """What an export wrote: export.json and one record per file (path relative to the export folder), and for
    trajectories the evaluation they came from (e.g. for ``endotrain.eval.report.write_report``)."""

    manifest: Path
    files: list[dict[str, Any]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    evaluation: EvaluationResult | None = None


def window_end_poses(T_est: np.ndarray, T_true: np.ndarray, starts: np.ndarray, w: int) -> np.ndarray:
    """(N, 4, 4) poses, NaN except at frames t+w of the windows at ``starts``: ``T_true[t] @ inv(T_est[t]) @
    T_est[t+w]``, the estimated motion over the window composed onto the true pose at its start."""
    out = np.full(T_true.shape, np.nan)
    starts = np.asarray(starts, dtype=np.int64)
    if len(starts):
        out[starts + w] = T_true[starts] @ relative(T_est[starts], T_est[starts + w])
    return out


def method_trajectories(m: MethodResult, seq: str, T_true: np.ndarray, w: int) -> dict[str, np.ndarray]:
    """The exported trajectories of one method on one sequence: ``windows`` and ``rollout`` or ``aligned``."""
    out: dict[str, np.ndarray] = {}
    if m.kind == "policy":
        if seq in m.trajectory:
            out["windows"] = m.trajectory[seq]  # evaluate_predictor's window ends, the truth at t composed already
        if seq in m.rollout_trajectory:
            out["rollout"] = m.rollout_trajectory[seq]
    elif seq in m.trajectory:
        win = m.windows()
        starts = win["start"][win["sequence"] == seq]
        out["windows"] = window_end_poses(m.trajectory[seq], T_true, starts, w)
        out["aligned"] = m.trajectory[seq]
    return out


def longest_run(T: np.ndarray) -> tuple[int, int] | None:
    """First and last frame of the longest stretch of consecutive finite poses (the first such stretch on a tie);
    None without any. For a rollout it is the tracked run whose ATE endo reports."""
    finite = metrics.runs(np.all(np.isfinite(np.asarray(T).reshape(len(T), -1)), axis=1))
    if not finite:
        return None
    start, end = max(finite, key=lambda run: run[1] - run[0])  # max keeps the first on a tie
    return start, end - 1


def evo_command(kind: str, truth: str, path: str, w: int, span: tuple[float, float] | None = None) -> str:
    """The evo command line that reproduces endo's figure from an exported TUM file (see the module docstring);
    ``span`` (first and last time, s) restricts a rollout to the run endo scores."""
    cmd = {"windows": f"evo_ape tum {truth} {path}",
           "rollout": f"evo_ape tum {truth} {path} --align --correct_scale",
           "aligned": f"evo_rpe tum {truth} {path} --delta {w} --delta_unit f --all_pairs"}[kind]
    return cmd + (f" --t_start {span[0]:.9f} --t_end {span[1]:.9f}" if span is not None else "")


def _figures(m: MethodResult, sequences: Sequence[str]) -> dict[str, Any]:
    """Endo's own figures of one method per sequence (mm, deg), the numbers the evo commands reproduce."""
    win = m.windows()
    out: dict[str, Any] = {}
    for seq in sequences:
        sel = win["sequence"] == seq
        out[seq] = {"trans_mm": metrics.error_summary(win["trans_mm"][sel]).to_dict(),
                    "rot_deg": metrics.error_summary(win["rot_deg"][sel]).to_dict()}
        if seq in m.rollout:
            out[seq]["rollout"] = m.rollout[seq]
    return out


def _kitti_pair(out: Path, rel: str, times: np.ndarray, T: np.ndarray, T_true: np.ndarray,
                unit: str) -> dict[str, Any]:
    """A method's KITTI file and the truth at the same frames (``reference/<seq>.txt`` beside it): KITTI pairs
    poses by row, so a method that skips frames needs a reference with the same rows. For window ends ``evo_ape``
    on the pair is endo's window RPE, as for TUM."""
    both = np.all(np.isfinite(T.reshape(len(T), -1)), axis=1) & np.all(np.isfinite(T_true.reshape(len(T), -1)), axis=1)
    ref_rel = str(Path(rel).parent / "reference" / Path(rel).name)
    n = write_kitti(out / rel, times, np.where(both[:, None, None], T, np.nan), unit=unit)
    write_kitti(out / ref_rel, times, np.where(both[:, None, None], T_true, np.nan), unit=unit)
    rec: dict[str, Any] = {"poses": n, "reference": ref_rel}
    if rel.split("/")[-2] == "windows":
        rec["evo"] = f"evo_ape kitti {ref_rel} {rel}"
    return rec


def write_trajectory_files(result: EvaluationResult, times: Mapping[str, np.ndarray], out: Path,
                           formats: Sequence[str], unit: str) -> list[dict[str, Any]]:
    """Write the truth and every non-sanity method's trajectories of ``result`` in each format under ``out`` (a new
    folder: a file written twice is an error); one record each."""
    records: list[dict[str, Any]] = []
    w = result.config.w
    for fmt in formats:
        writer = FORMATS[fmt]
        for seq in result.sequences:
            truth_rel = f"{fmt}/truth/{seq}.txt"
            n = writer(out / truth_rel, times[seq], result.truth[seq], unit=unit)
            records.append({"path": truth_rel, "format": fmt, "method": "truth", "kind": "truth", "sequence": seq,
                            "poses": n})
            for m in result.methods:
                if m.kind == "sanity":
                    continue
                for kind, T in method_trajectories(m, seq, result.truth[seq], w).items():
                    rel = f"{fmt}/{m.key}/{kind}/{seq}.txt"
                    rec = {"path": rel, "format": fmt, "method": m.key, "kind": kind, "sequence": seq}
                    if fmt == "tum":
                        rec["poses"] = writer(out / rel, times[seq], T, unit=unit)
                        run = longest_run(T) if kind == "rollout" else None
                        span = (times[seq][run[0]], times[seq][run[1]]) if run is not None else None
                        rec["evo"] = evo_command(kind, truth_rel, rel, w, span)
                    else:
                        rec.update(_kitti_pair(out, rel, times[seq], T, result.truth[seq], unit))
                    records.append(rec)
    return records


def export_trajectories(dataset: str | os.PathLike, out: str | os.PathLike, cfg: EvalConfig | None = None, *,
                        formats: Sequence[str] = ("tum",), unit: str = "m",
                        predictors: Mapping[str, Predictor] | None = None,
                        policies: Sequence[str | os.PathLike] = (), trajectories: Sequence[str | os.PathLike] = (),
                        baselines: Sequence[str] = (), force: bool = False,
                        progress: JobProgress | None = None) -> ExportResult:
    """Evaluate the methods on one split (``endotrain.eval.evaluate.evaluate``) and write the truth and their
    trajectories under ``out`` in ``formats`` (tum, kitti) and ``unit`` (m, mm), with export.json listing every file,
    the evo command that reproduces endo's figure from it and endo's figures themselves. SfM models go to
    ``out/sfm``."""
    out = Path(out)
    unknown = [f for f in formats if f not in FORMATS]
    if unknown or not formats:
        raise SettingError("format", "trajectory format", ", ".join(unknown) or "(none)",
                           f"is not one of {', '.join(FORMATS)}")
    unit_factor(unit)
    check_out_folder(out, force, EARLIER)
    cfg = cfg or EvalConfig()
    with replacing_folder(out, force, EARLIER) as part:
        result = evaluate(dataset, cfg, predictors=predictors, policies=policies, trajectories=trajectories,
                          baselines=baselines, workdir=part, progress=progress)
        shards = split_shards(load_manifest(dataset), Path(dataset), cfg.split)
        times = {seq: read_shard(shards[seq], images=False).time for seq in result.sequences}
        records = write_trajectory_files(result, times, part, formats, unit)
        doc = _trajectories_doc(result, cfg, dataset, formats, unit, records)
        write_json(part / "export.json", doc)
    return ExportResult(out / "export.json", records, doc["notes"], result)


def _trajectories_doc(result: EvaluationResult, cfg: EvalConfig, dataset: str | os.PathLike,
                      formats: Sequence[str], unit: str, records: list[dict[str, Any]]) -> dict[str, Any]:
    """export.json of a trajectory export: the files, the methods' own figures and what made them."""
    notes = list(result.notes) + [f"{m.name}: {n}" for m in result.methods for n in m.notes]
    config = {"eval": vars(cfg), "formats": list(formats), "unit": unit}
    doc = header(EXPORT_SCHEMA, EXPORT_SCHEMA_VERSION, config, result.inputs())
    doc.update({"what": "trajectories", "dataset": str(dataset), "split": cfg.split, "w": cfg.w, "unit": unit,
                "frame": "anchor (the camera at each sequence's first tracked frame)",
                "methods": [{"id": m.key, "name": m.name, "kind": m.kind,
                             "per_sequence": _figures(m, result.sequences)} | ({"settings": m.settings} if m.settings
                                                                               else {})
                            for m in result.methods if m.kind != "sanity"],
                "files": records, "notes": notes})
    return doc


def shard_camera(manifest: Mapping[str, Any], size: int) -> CameraModel:
    """The pinhole camera of a dataset's shard images (manifest ``camera_undistorted``, else derived)."""
    return CameraModel("pinhole", size, size, undistorted_K(dict(manifest)), np.zeros(5))


def export_colmap(dataset: str | os.PathLike, sequence: str, out: str | os.PathLike, *, frame: str = "anchor",
                  unit: str = "mm", force: bool = False) -> ExportResult:
    """One sequence as a COLMAP project: ``out/sparse/0/{cameras,images,points3D}.txt`` with the tracked frames'
    poses (anchor frame, or the tracker / reference-tool frame with ``frame="tracker"``) and ``out/images/NNNNNN.png``
    (the undistorted shard images, named by frame index), plus export.json."""
    from endocal.export.colmap import write_colmap_text, write_images

    out = Path(out)
    if frame not in ("anchor", "tracker"):
        raise SettingError("frame", "pose frame", frame, "is not one of anchor, tracker")
    unit_factor(unit)
    check_out_folder(out, force, EARLIER)
    dataset = Path(dataset)
    manifest = load_manifest(dataset)
    by_seq = {s["sequence"]: dataset / s["path"] for s in manifest.get("shards", [])}
    if sequence not in by_seq:
        raise EndoError(f"the dataset has no sequence {sequence!r}; choose one of {', '.join(by_seq)}")
    require_shards_match(dataset, manifest, [sequence])
    seq = read_shard(by_seq[sequence])
    frames = np.flatnonzero(seq.valid)
    if len(frames) == 0:
        raise EndoError(f"sequence {sequence} has no tracked frame; nothing to export")
    T_world_camera = seq.pose[frames]
    if frame == "tracker":
        T_tracker_anchor = np.asarray(seq.attrs.get("T_tracker_anchor", np.full(16, np.nan)), np.float64)
        if T_tracker_anchor.size != 16 or not np.all(np.isfinite(T_tracker_anchor)):
            raise EndoError(f"shard {by_seq[sequence]} stores no tracker pose of its anchor (built by an older endo); "
                            "rebuild the dataset or export the anchor-frame poses")
        T_world_camera = T_tracker_anchor.reshape(4, 4) @ T_world_camera
    names = [f"{i:06d}.png" for i in frames]
    files = [{"path": f"sparse/0/{n}", "format": "colmap-text"} for n in ("cameras.txt", "images.txt",
                                                                         "points3D.txt")]
    files.append({"path": "images/", "format": "png", "images": len(names)})
    doc = header(EXPORT_SCHEMA, EXPORT_SCHEMA_VERSION, {"sequence": sequence, "frame": frame, "unit": unit},
                 {"manifest": dataset / "manifest.json", "shard": by_seq[sequence]})
    doc.update({"what": "colmap", "sequence": sequence, "frame": frame, "unit": unit,
                "frames": frames.tolist(), "files": files, "shard_sha256": sha256_file(by_seq[sequence])})
    with replacing_folder(out, force, EARLIER) as part:
        write_images(part / "images", names, seq.images[frames])
        write_colmap_text(part / "sparse" / "0", shard_camera(manifest, seq.images.shape[1]), names, T_world_camera,
                          unit=unit)
        write_json(part / "export.json", doc)
    return ExportResult(out / "export.json", files)
