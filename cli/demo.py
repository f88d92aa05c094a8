"""``endo demo``: the whole pipeline on a synthetic session, each stage checked against the simulator's truth.

The demo runs the very commands a user runs on a real recording (it prints each one), then compares what each
stage recovered with the exact ground truth the simulator wrote.
"""

from __future__ import annotations

import shlex
import time
from pathlib import Path
from typing import Any

import typer

from cli.common import console, handle_errors, table


def register(app: typer.Typer) -> None:
    """Add ``demo`` to the ``endo`` app."""
    app.command("demo")(handle_errors(demo))


def demo(
    out: Path = typer.Option(Path("demo"), "--out", help="Folder for every artifact of the demo."),
    fast: bool = typer.Option(False, "--fast", help="A smoke run (about 3 minutes): 12 training scenes, 8 epochs, "
                              "too little for the policy to beat the mean motion."),
    seed: int = typer.Option(0, "--seed", help="Seed of the simulated session and of training."),
    epochs: int | None = typer.Option(None, "--epochs", help="Training epochs (default: the preset's)."),
    force: bool = typer.Option(False, "--force", help="Replace an existing demo folder."),
) -> None:
    """Simulate a session, calibrate, estimate hand-eye and clock offset, build the dataset, train, evaluate.

    Every stage prints what it recovered next to the simulator's truth, then the paper's two tables.
    """
    from endocal.errors import EndoError

    if out.exists() and any(out.iterdir()) and not force:
        raise EndoError(f"{out} exists and is not empty; pass --force to replace it or choose another --out")
    summary = run_demo(out, fast=fast, seed=seed, epochs=epochs)
    console.rule("[bold]endo demo: recovered vs truth")
    console.print(table("every stage against the simulator's truth", ["stage", "quantity", "recovered", "truth",
                                                                      "error"], summary["rows"]))
    console.print(table("time per stage", ["command", "seconds"], summary["timings"]))
    console.print(f"artifacts in {out}/ (report: {out / 'report'}/); total {summary['seconds']:.0f} s")


def _endo(args: list[str], timings: list[tuple[str, float]]) -> None:
    """Run one ``endo`` command in this process, echoing it like a shell would; stop the demo if it fails.

    Appends ``(command, seconds)`` to ``timings``.
    """
    from typer.main import get_command

    from cli.main import app
    from endocal.errors import EndoError

    console.rule()
    console.print(f"[bold cyan]$ endo {shlex.join(args)}", soft_wrap=True)
    started = time.perf_counter()
    try:
        code = get_command(app).main(args, prog_name="endo", standalone_mode=False)
    except SystemExit as err:
        code = err.code
    if code not in (None, 0):
        raise EndoError(f"the demo stopped: `endo {shlex.join(args)}` failed (exit {code}); see the message above")
    timings.append((" ".join(args[:2]) if args[0] == "calib" else args[0], time.perf_counter() - started))


def run_demo(out: Path, fast: bool = False, seed: int = 0, epochs: int | None = None) -> dict[str, Any]:
    """Run the pipeline into ``out`` and return the recovered-vs-truth rows (also used by the end-to-end test)."""
    import tomllib

    started = time.perf_counter()
    timings: list[tuple[str, float]] = []
    out.mkdir(parents=True, exist_ok=True)
    session = out / "session"
    _endo(["simulate", "--out", str(session), "--preset", "fast" if fast else "demo", "--seed", str(seed),
           "--preview", "--force"], timings)
    manifest = tomllib.loads((session / "session.toml").read_text())
    calib = manifest["calibration"]
    video = str(session / calib["video"])
    times = str(session / calib["frame_times"])
    board = ["--board", str(calib["board"]), "--square", str(calib["square_mm"])]
    camera_json, handeye_json = out / "camera.json", out / "handeye.json"
    _endo(["calib", "intrinsics", video, "--frame-times", times, *board, "--out", str(camera_json), "--force"],
          timings)
    _endo(["calib", "handeye", video, "--frame-times", times, "--tracker", str(session / calib["tracker"]),
           "--tool", calib["tool"], "--camera", str(camera_json), *board, "--out", str(handeye_json), "--force"],
          timings)
    dataset = out / "dataset"
    _endo(["build-dataset", str(session / "session.toml"), "--camera", str(camera_json), "--handeye",
           str(handeye_json), "--out", str(dataset), "--force"], timings)
    run = out / "run"
    train_args = ["train", str(dataset), "--out", str(run), "--preset", "tiny", "--seed", str(seed), "--force"]
    if epochs is not None or fast:
        train_args += ["--epochs", str(epochs if epochs is not None else 8)]
    _endo(train_args, timings)
    eval_args = ["eval", str(dataset), "--policy", str(run / "best.pt"), "--split", "test", "--out",
                 str(out / "report"), "--force"]
    if _has_pycolmap():
        eval_args += ["--baseline", "sfm-sift"]
    _endo(eval_args, timings)
    rows, metrics = compare_with_truth(session, camera_json, handeye_json, dataset, out / "report")
    own, shuffled = state_ablation(run / "best.pt", dataset)
    metrics.update(policy_own_state_mm=own, policy_shuffled_state_mm=shuffled)
    rows.append(("policy", "test RPE, states shuffled across windows (mm)", f"{shuffled:.3f}",
                 f"own states {own:.3f}", f"ratio {shuffled / own:.3f}"))
    return {"rows": rows, "metrics": metrics, "timings": timings, "seconds": time.perf_counter() - started}


def _has_pycolmap() -> bool:
    import importlib.util

    return importlib.util.find_spec("pycolmap") is not None


def state_ablation(checkpoint: Path, dataset: Path, split: str = "test", seed: int = 0) -> tuple[float, float]:
    """Mean window translation RPE (mm) of the policy on ``split`` with each window's own state, and with the states
    permuted across windows: is the state input used at all?"""
    import numpy as np

    from endotrain.data import WindowDataset
    from endotrain.policy import Policy
    from endotrain.train import validation_rpe

    policy = Policy.load(checkpoint)
    windows = WindowDataset(dataset, split, policy.horizon, policy.config.model.image_size, cache=True)
    steps = policy.config.diffusion.inference_steps
    own, _ = validation_rpe(policy, windows, steps, seed)
    perm = np.random.default_rng(seed).permutation(len(windows))
    shuffled, _ = validation_rpe(policy, windows, steps, seed, state_permutation=perm)
    return own, shuffled


def compare_with_truth(session: Path, camera_json: Path, handeye_json: Path, dataset: Path,
                       report: Path) -> tuple[list[tuple[str, str, str, str, str]], dict[str, float]]:
    """Compare each artifact with the simulator's truth.

    Returns display rows (stage, quantity, recovered, truth, error) and the same errors as numbers (mm, deg, ms, %).
    """
    import json

    import numpy as np

    from endocal.artifacts import read_json
    from endocal.camera import CameraModel
    from endocal.dataset.shard import read_shard
    from endocal.geometry import anchor, geodesic_angle, invert
    from endocal.sim.session import load_truth

    truth = load_truth(session)
    cam_true: CameraModel = truth["camera"]
    cam = CameraModel.load(camera_json)
    rows: list[tuple[str, str, str, str, str]] = []
    metrics: dict[str, float] = {
        "focal_error_pct": float(100 * max(abs(cam.fx / cam_true.fx - 1), abs(cam.fy / cam_true.fy - 1))),
        "principal_point_error_px": float(np.hypot(cam.cx - cam_true.cx, cam.cy - cam_true.cy)),
    }
    for name, est, ref in (("fx (px)", cam.fx, cam_true.fx), ("fy (px)", cam.fy, cam_true.fy)):
        rows.append(("intrinsics", name, f"{est:.2f}", f"{ref:.2f}", f"{100 * (est - ref) / ref:+.3f} %"))
    pp_err = metrics["principal_point_error_px"]
    rows.append(("intrinsics", "principal point (px)", f"({cam.cx:.1f}, {cam.cy:.1f})",
                 f"({cam_true.cx:.1f}, {cam_true.cy:.1f})", f"{pp_err:.2f} px"))

    handeye = read_json(handeye_json, "endo.handeye", 1)
    T_est = np.asarray(handeye["T_marker_camera"], dtype=np.float64)
    E = invert(truth["T_marker_camera"]) @ T_est
    metrics["handeye_rotation_deg"] = float(np.degrees(geodesic_angle(E)))
    metrics["handeye_translation_mm"] = float(np.linalg.norm(E[:3, 3]))
    rows.append(("hand-eye", "T_marker_camera rotation", handeye.get("method", "?"), "-",
                 f"{np.degrees(geodesic_angle(E)):.3f} deg"))
    rows.append(("hand-eye", "T_marker_camera translation", f"{np.linalg.norm(T_est[:3, 3]):.1f} mm from marker",
                 f"{np.linalg.norm(truth['T_marker_camera'][:3, 3]):.1f} mm", f"{np.linalg.norm(E[:3, 3]):.3f} mm"))
    offset, offset_true = float(handeye["time_offset_s"]), float(truth["time_offset_s"])
    metrics["offset_error_ms"] = 1e3 * (offset - offset_true)
    rows.append(("sync", "clock offset (ms)", f"{1e3 * offset:.2f}", f"{1e3 * offset_true:.2f}",
                 f"{1e3 * (offset - offset_true):+.2f} ms"))

    manifest = json.loads((dataset / "manifest.json").read_text())
    trans_err: list[np.ndarray] = []
    rot_err: list[np.ndarray] = []
    covered = tracked = frames = 0
    for shard in manifest["shards"]:
        seq = read_shard(dataset / shard["path"], images=False)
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
    metrics.update(pose_error_max_mm=float(t_all.max()), pose_error_max_deg=float(r_all.max()),
                   pose_error_median_mm=float(np.median(t_all)), pose_error_median_deg=float(np.median(r_all)),
                   coverage_pct=100 * covered / frames, tracked_pct=100 * tracked / frames)
    rows.append(("dataset", "anchored pose error (max)", f"{t_all.max():.3f} mm / {r_all.max():.3f} deg", "0",
                 f"median {np.median(t_all):.3f} mm / {np.median(r_all):.3f} deg"))
    rows.append(("dataset", "coverage (%)", f"{100 * covered / frames:.1f}", f"{100 * tracked / frames:.1f}",
                 f"{100 * (covered - tracked) / frames:+.1f} pts"))

    doc = json.loads((report / "report.json").read_text())
    methods = {m["id"]: m for m in doc["methods"]}
    policy = next((m for key, m in methods.items() if key.startswith("policy-")), None)
    mean_motion = methods["mean-motion"]
    metrics["mean_motion_trans_mm"] = float(mean_motion["trans_mm"]["mean"])
    if policy is not None:
        metrics["policy_trans_mm"] = float(policy["trans_mm"]["mean"])
    if "sfm-sift" in methods:
        sfm = methods["sfm-sift"]
        metrics["sfm_coverage_pct"] = float(sfm["coverage_pct"])
        texture = sfm["bins"]["texture"]["trans_mm"]
        metrics["sfm_texture_low_mm"] = float(texture["low"]["mean"] if texture["low"]["n"] else "nan")
        metrics["sfm_texture_high_mm"] = float(texture["high"]["mean"] if texture["high"]["n"] else "nan")
    for m in [policy] if policy is not None else []:
        ratio = m["trans_mm"]["mean"] / mean_motion["trans_mm"]["mean"]
        rows.append(("policy", f"test RPE w={doc['w']} translation (mm)", f"{m['trans_mm']['mean']:.3f}",
                     f"mean-motion {mean_motion['trans_mm']['mean']:.3f}", f"ratio {ratio:.2f}"))
        rows.append(("policy", f"test RPE w={doc['w']} rotation (deg)", f"{m['rot_deg']['mean']:.3f}",
                     f"mean-motion {mean_motion['rot_deg']['mean']:.3f}", "-"))
    return rows, metrics
