"""What the demo checks: every artifact of a simulated session's pipeline against the simulator's exact truth.

Each function returns display rows ``(stage, quantity, recovered, truth, error)`` and the same errors as numbers
(mm, deg, ms, %).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from endocal.errors import EndoError
from endocal.geometry import anchor, geodesic_angle, invert

Row = tuple[str, str, str, str, str]


def intrinsics_vs_truth(camera_json: str | os.PathLike, truth: dict[str, Any]) -> tuple[list[Row], dict[str, float]]:
    """Focal lengths and principal point of camera.json against the true camera."""
    from endocal.camera import CameraModel

    cam_true: CameraModel = truth["camera"]
    cam = CameraModel.load(camera_json)
    rows: list[Row] = []
    metrics: dict[str, float] = {
        "focal_error_pct": float(100 * max(abs(cam.fx / cam_true.fx - 1), abs(cam.fy / cam_true.fy - 1))),
        "principal_point_error_px": float(np.hypot(cam.cx - cam_true.cx, cam.cy - cam_true.cy)),
    }
    for name, est, ref in (("fx (px)", cam.fx, cam_true.fx), ("fy (px)", cam.fy, cam_true.fy)):
        rows.append(("intrinsics", name, f"{est:.2f}", f"{ref:.2f}", f"{100 * (est - ref) / ref:+.3f} %"))
    pp_err = metrics["principal_point_error_px"]
    rows.append(("intrinsics", "principal point (px)", f"({cam.cx:.1f}, {cam.cy:.1f})",
                 f"({cam_true.cx:.1f}, {cam_true.cy:.1f})", f"{pp_err:.2f} px"))
    return rows, metrics


def handeye_vs_truth(handeye_json: str | os.PathLike, truth: dict[str, Any]) -> tuple[list[Row], dict[str, float]]:
    """``T_marker_camera`` and the clock offset of handeye.json against the truth."""
    from endocal.handeye import HandEyeResult

    handeye = HandEyeResult.load(handeye_json)
    T_est = handeye.T_marker_camera
    E = invert(truth["T_marker_camera"]) @ T_est
    metrics = {"handeye_rotation_deg": float(np.degrees(geodesic_angle(E))),
               "handeye_translation_mm": float(np.linalg.norm(E[:3, 3]))}
    rows: list[Row] = [
        ("hand-eye", "T_marker_camera rotation", handeye.method or "?", "-",
         f"{np.degrees(geodesic_angle(E)):.3f} deg"),
        ("hand-eye", "T_marker_camera translation", f"{np.linalg.norm(T_est[:3, 3]):.1f} mm from marker",
         f"{np.linalg.norm(truth['T_marker_camera'][:3, 3]):.1f} mm", f"{np.linalg.norm(E[:3, 3]):.3f} mm")]
    offset, offset_true = float(handeye.time_offset_s), float(truth["time_offset_s"])
    metrics["offset_error_ms"] = 1e3 * (offset - offset_true)
    rows.append(("sync", "clock offset (ms)", f"{1e3 * offset:.2f}", f"{1e3 * offset_true:.2f}",
                 f"{1e3 * (offset - offset_true):+.2f} ms"))
    return rows, metrics


def dataset_vs_truth(dataset: str | os.PathLike, truth: dict[str, Any]) -> tuple[list[Row], dict[str, float]]:
    """Every valid anchored pose of the dataset against the true anchored camera pose, and the coverage."""
    from endocal.dataset.contract import load_manifest
    from endocal.dataset.shard import read_shard

    manifest = load_manifest(dataset)
    trans_err: list[np.ndarray] = []
    rot_err: list[np.ndarray] = []
    covered = tracked = frames = 0
    for shard in manifest["shards"]:
        seq = read_shard(Path(dataset) / shard["path"], images=False)
        seq_truth = truth["sequences"][shard["sequence"]]
        valid = seq.valid
        first = int(np.flatnonzero(valid)[0])
        T_true = anchor(seq_truth["T_tracker_camera"][: len(valid)], first)
        E = invert(T_true[valid]) @ seq.pose[valid]
        trans_err.append(np.linalg.norm(E[:, :3, 3], axis=1))
        rot_err.append(np.degrees(geodesic_angle(E)))
        covered += int(valid.sum())
        tracked += int(seq_truth["tracked"][: len(valid)].sum())
        frames += len(valid)
    t_all, r_all = np.concatenate(trans_err), np.concatenate(rot_err)
    metrics = {"pose_error_max_mm": float(t_all.max()), "pose_error_max_deg": float(r_all.max()),
               "pose_error_median_mm": float(np.median(t_all)), "pose_error_median_deg": float(np.median(r_all)),
               "coverage_pct": 100 * covered / frames, "tracked_pct": 100 * tracked / frames}
    rows: list[Row] = [
        ("dataset", "anchored pose error (max)", f"{t_all.max():.3f} mm / {r_all.max():.3f} deg", "0",
         f"median {np.median(t_all):.3f} mm / {np.median(r_all):.3f} deg"),
        ("dataset", "coverage (%)", f"{100 * covered / frames:.1f}", f"{100 * tracked / frames:.1f}",
         f"{100 * (covered - tracked) / frames:+.1f} pts")]
    return rows, metrics


def report_vs_baselines(report: str | os.PathLike) -> tuple[list[Row], dict[str, float]]:
    """The policy's test RPE from report.json against the mean-motion row, and the SfM baseline's figures."""
    from endocal.artifacts import read_json
    from endotrain.eval.report import REPORT_SCHEMA, REPORT_SCHEMA_VERSION

    doc = read_json(Path(report) / "report.json", REPORT_SCHEMA, REPORT_SCHEMA_VERSION)
    if doc["schema_version"] < 2:
        # Version 1 pooled the windows in trans_mm; the rows below are Table 1's means of the sequences' means.
        raise EndoError(f"{report}/report.json is a version {doc['schema_version']} report, whose figures pool the "
                        "windows; run endo eval again")
    methods = {m["id"]: m for m in doc["methods"]}
    policy = next((m for key, m in methods.items() if key.startswith("policy-")), None)
    mean_motion = methods["mean-motion"]
    metrics = {"mean_motion_trans_mm": float(mean_motion["trans_mm"]["mean"])}
    rows: list[Row] = []
    if "sfm-sift" in methods:
        sfm = methods["sfm-sift"]
        metrics["sfm_coverage_pct"] = float(sfm["coverage_pct"])
        texture = sfm["bins"]["texture"]["trans_mm"]
        metrics["sfm_texture_low_mm"] = float(texture["low"]["mean"] if texture["low"]["n"] else "nan")
        metrics["sfm_texture_high_mm"] = float(texture["high"]["mean"] if texture["high"]["n"] else "nan")
        metrics["sfm_texture_low_windows"] = int(texture["low"]["n"])
        metrics["sfm_texture_high_windows"] = int(texture["high"]["n"])
        for label, pct in sfm["bins"]["texture"]["coverage_pct"].items():
            metrics[f"sfm_texture_{label}_coverage_pct"] = float(pct)
        metrics["sfm_min_sequence_coverage_pct"] = min(float(ps["coverage_pct"]) for ps in sfm["per_sequence"].values())
        if "breakdown" in sfm:
            metrics["sfm_challenge_coverage_pct"] = float(sfm["breakdown"]["challenge"]["coverage_pct"])
    if policy is not None:
        metrics["policy_trans_mm"] = float(policy["trans_mm"]["mean"])
        ratio = policy["trans_mm"]["mean"] / mean_motion["trans_mm"]["mean"]
        rows.append(("policy", f"test RPE w={doc['w']} translation (mm)", f"{policy['trans_mm']['mean']:.3f}",
                     f"mean-motion {mean_motion['trans_mm']['mean']:.3f}", f"ratio {ratio:.2f}"))
        rows.append(("policy", f"test RPE w={doc['w']} rotation (deg)", f"{policy['rot_deg']['mean']:.3f}",
                     f"mean-motion {mean_motion['rot_deg']['mean']:.3f}", "-"))
    return rows, metrics


def compare_with_truth(session: str | os.PathLike, camera_json: str | os.PathLike, handeye_json: str | os.PathLike,
                       dataset: str | os.PathLike, report: str | os.PathLike) -> tuple[list[Row], dict[str, float]]:
    """Every stage of the pipeline on a simulated session against the simulator's truth (truth.json)."""
    from endocal.sim.session import load_truth

    truth = load_truth(session)
    rows: list[Row] = []
    metrics: dict[str, float] = {}
    for stage_rows, stage_metrics in (intrinsics_vs_truth(camera_json, truth), handeye_vs_truth(handeye_json, truth),
                                      dataset_vs_truth(dataset, truth), report_vs_baselines(report)):
        rows += stage_rows
        metrics.update(stage_metrics)
    return rows, metrics
