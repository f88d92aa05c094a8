"""``endo view``: one sequence as a rerun recording (.rrd, the optional extra ``endo[view]``), to scrub through.

On the timelines ``frame`` (index) and ``time`` (capture clock, s from the first frame): the video frame inside the
tracked camera's frustum (``world/truth/camera``, its pinhole K that of the shard images), the true path, each
method's estimate (``world/<method>``: window predictors' pose at t+w from the oracle state at t, trajectories and
SfM after per-model Sim(3) alignment, as ``endo eval`` scores them) and its window translation / rotation error
(``errors/<method>/trans_mm``, ``.../rot_deg``, logged at the window's last frame t+w), and whether the tracker saw
the frame (``tracker/valid``). ``endo/header`` (static) holds the artifact header: schema ``endo.view`` v1, the
config and the inputs' SHA-256.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from endocal.artifacts import atomic_path, header
from endocal.dataset.contract import load_manifest, window_starts
from endocal.dataset.shard import SequenceData, read_shard
from endocal.errors import EndoError, SettingError
from endocal.writable import check_writable
from endotrain.eval.baselines.trajectory_io import discover, load_trajectory, read_colmap_trajectory, trajectory_files
from endotrain.eval.evaluate import (
    EvalConfig,
    MethodResult,
    check_symmetries,
    evaluate_predictor,
    evaluate_trajectory,
    load_policy,
    undistorted_K,
)

VIEW_SCHEMA = "endo.view"
VIEW_SCHEMA_VERSION = 1
INSTALL_HINT = "endo view needs the rerun SDK: pip install -e '.[view]' in endo's checkout (or pip install rerun-sdk)"


@dataclass
class ViewConfig:
    """What ``endo view`` shows: the sequence, the window length and where the estimates come from."""

    sequence: str
    w: int = 8
    policy: str | None = None
    sfm_report: str | None = None  # an endo eval report folder whose sfm/<sequence>/models holds the SfM models
    trajectories: str | None = None  # a folder of <sequence>.txt (TUM) or <sequence>/sparse/N models
    device: str = "auto"
    jpeg_quality: int = 90

    def __post_init__(self) -> None:
        if self.w < 1:
            raise SettingError("w", "window w", self.w, "must be at least 1 frame")
        if not 1 <= self.jpeg_quality <= 100:
            raise SettingError("jpeg_quality", "JPEG quality", self.jpeg_quality, "must be 1 to 100")


def rerun_missing() -> str | None:
    """None when the rerun SDK is importable, else how to install it."""
    import importlib.util

    return None if importlib.util.find_spec("rerun") is not None else INSTALL_HINT


def find_sequence(dataset: Path, sequence: str) -> Path:
    """The shard of ``sequence`` in any split of the dataset."""
    shards = {s["sequence"]: dataset / s["path"] for s in load_manifest(dataset).get("shards", [])}
    if sequence not in shards:
        raise EndoError(f"sequence {sequence!r} is not in {dataset}; choose one of {', '.join(shards)}")
    return shards[sequence]


def estimates(dataset: Path, seq: SequenceData, cfg: ViewConfig) -> list[MethodResult]:
    """Each asked method scored on the sequence as ``endo eval`` does (all windows, stride 1)."""
    ecfg = EvalConfig(w=cfg.w, device=cfg.device)
    results = []
    if cfg.policy is not None:
        predictor = load_policy(cfg.policy, cfg.device)
        res = MethodResult(f"policy ({Path(cfg.policy).stem})", "policy", "policy")
        check_symmetries(res.name, predictor, load_manifest(dataset))
        candidates = window_starts(seq.valid, max(int(predictor.horizon), cfg.w))
        evaluate_predictor(res, predictor, cfg.sequence, seq, candidates, ecfg)
        results.append(res)
    sources = []
    if cfg.sfm_report is not None:
        models = Path(cfg.sfm_report) / "sfm" / cfg.sequence / "models"
        if models.parent.is_dir() and not models.is_dir():
            raise EndoError(f"SfM registered no model of {cfg.sequence} in {cfg.sfm_report} ({models.parent} holds "
                            "none), so there is no SfM trajectory to show; leave out --sfm-report")
        if not models.is_dir():
            raise EndoError(f"{models} does not exist; run endo eval --baseline sfm-sift --out {cfg.sfm_report} first")
        sources.append(("SfM (SIFT)", "sfm", read_colmap_trajectory(models, cfg.sequence, len(seq))))
    if cfg.trajectories is not None:
        found = discover(cfg.trajectories)
        if cfg.sequence not in found:
            raise EndoError(f"{cfg.trajectories} has no trajectory of {cfg.sequence} (<sequence>.txt or "
                            "<sequence>/sparse/N)")
        sources.append((Path(cfg.trajectories).name, "trajectory",
                        load_trajectory(found[cfg.sequence], cfg.sequence, seq.time)))
    candidates = window_starts(seq.valid, cfg.w)
    for name, kind, traj in sources:
        res = MethodResult(name, kind, kind)
        evaluate_trajectory(res, traj, cfg.sequence, seq, candidates, ecfg)
        results.append(res)
    return results


def entity(name: str) -> str:
    """A rerun entity-path segment for a method name."""
    return re.sub(r"[^A-Za-z0-9_-]+", "_", name).strip("_") or "method"


def _log_static(rec: Any, rr: Any, seq: SequenceData, K: np.ndarray, results: list[MethodResult],
                doc: dict[str, Any], sequence: str) -> None:
    rec.log("endo/header", rr.TextDocument(json.dumps(doc, indent=2, default=str), media_type="text/markdown"),
            static=True)
    rec.log("world", rr.ViewCoordinates.RDF, static=True)  # OpenCV camera axes: x right, y down, z forward
    size = seq.images.shape[1]
    rec.log("world/truth/camera", rr.Pinhole(image_from_camera=K, resolution=[size, size]), static=True)
    ok = seq.valid.astype(bool)
    rec.log("world/truth/path", rr.LineStrips3D([seq.pose[ok, :3, 3]], colors=[[20, 20, 20]]), static=True)
    for res in results:
        est = res.trajectory[sequence]
        if np.isfinite(est[:, 0, 3]).any():
            rec.log(f"world/{entity(res.name)}/path", rr.Points3D(est[np.isfinite(est[:, 0, 3]), :3, 3], radii=0.05),
                    static=True)


def _frame_errors(res: MethodResult, w: int) -> dict[int, tuple[float, float]]:
    """Window errors (mm, deg) by the window's last frame t + w."""
    win = res.windows()
    return {int(s) + w: (float(t), float(r)) for s, t, r in zip(win["start"], win["trans_mm"], win["rot_deg"],
                                                                  strict=True)}


def write_view(dataset: str | os.PathLike, out: str | os.PathLike, cfg: ViewConfig, force: bool = False) -> Path:
    """Write the recording of ``cfg.sequence`` to ``out`` (.rrd; see the module docstring) and return its path."""
    missing = rerun_missing()
    if missing:
        raise EndoError(missing)
    import cv2
    import rerun as rr

    dataset, out = Path(dataset), Path(out)
    if out.is_dir():
        raise EndoError(f"--out {out} is a folder; give the .rrd file to write")
    if out.exists() and not force:
        raise EndoError(f"{out} exists; pass --force to overwrite it")
    check_writable(out.parent)  # before the policy's and SfM's estimates, which take minutes
    path = find_sequence(dataset, cfg.sequence)
    seq = read_shard(path)
    results = estimates(dataset, seq, cfg)
    K = undistorted_K(load_manifest(dataset))
    inputs = {"manifest": dataset / "manifest.json", "shard": path}
    if cfg.policy is not None:
        inputs["policy"] = Path(cfg.policy)
    if cfg.sfm_report is not None:
        models = Path(cfg.sfm_report) / "sfm" / cfg.sequence / "models"
        inputs |= {f"sfm/{name}": file for name, file in trajectory_files(models).items()}
    if cfg.trajectories is not None:
        found = discover(cfg.trajectories)[cfg.sequence]
        inputs |= {f"trajectory/{name}": file for name, file in trajectory_files(found).items()}
    doc = header(VIEW_SCHEMA, VIEW_SCHEMA_VERSION, asdict(cfg), inputs)
    errors = {entity(r.name): _frame_errors(r, cfg.w) for r in results}
    with atomic_path(out, suffix=".part.rrd") as tmp:
        rec = rr.RecordingStream("endo", recording_id=f"endo-view-{cfg.sequence}")
        rec.save(str(tmp))
        _log_static(rec, rr, seq, K, results, doc, cfg.sequence)
        t0 = float(seq.time[0])
        for i in range(len(seq)):
            rec.set_time("frame", sequence=i)
            rec.set_time("time", duration=float(seq.time[i]) - t0)
            ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(seq.images[i], cv2.COLOR_RGB2BGR),
                                    [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
            rec.log("world/truth/camera/image", rr.EncodedImage(contents=jpeg.tobytes(), media_type="image/jpeg"))
            rec.log("tracker/valid", rr.Scalars([float(seq.valid[i])]))
            if seq.valid[i]:
                T = seq.pose[i]
                rec.log("world/truth/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
            for res in results:
                name = entity(res.name)
                est = res.trajectory[cfg.sequence][i]
                if np.isfinite(est[0, 3]):
                    rec.log(f"world/{name}/camera", rr.Points3D([est[:3, 3]], radii=0.3))
                if i in errors[name]:
                    trans, rot = errors[name][i]
                    rec.log(f"errors/{name}/trans_mm", rr.Scalars([trans]))
                    rec.log(f"errors/{name}/rot_deg", rr.Scalars([rot]))
        rec.flush()
        rec.disconnect()
    return out
