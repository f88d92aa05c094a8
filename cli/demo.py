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

from cli.common import console, handle_errors, rule, table


def register(app: typer.Typer) -> None:
    """Add ``demo`` to the ``endo`` app."""
    app.command("demo", epilog="Example: endo demo --fast --out demo")(handle_errors(demo))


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
    from endocal.errors import SettingError
    from endocal.writable import check_out_folder, remove_stale_parts

    if epochs is not None and epochs < 1:  # said now, not after minutes of simulating and calibrating
        raise SettingError("epochs", "training epochs", epochs, "must be at least 1")
    if seed < 0:
        raise SettingError("seed", "seed", seed, "must not be negative")
    # A demo killed while simulating leaves the session's temporary folder in --out, and nothing else of its own.
    remove_stale_parts(out / "session")
    check_out_folder(out, force, ("demo_summary.json", "session/session.toml"))
    summary = run_demo(out, fast=fast, seed=seed, epochs=epochs)
    rule("endo demo: recovered vs truth", style="bold")
    console.print(table("every stage against the simulator's truth", ["stage", "quantity", "recovered", "truth",
                                                                      "error"], summary["rows"]))
    console.print(table("time per stage", ["command", "seconds"], summary["timings"]))
    console.print(f"artifacts in {out}/ (report: {out / 'report'}/); total {summary['seconds']:.0f} s")
    if not _has_pycolmap():
        from endotrain.eval.baselines.sfm import MISSING_NOTE

        console.print(f"no SfM rows: {MISSING_NOTE}", style="yellow", markup=False)


def _endo(args: list[str], timings: list[tuple[str, float]]) -> None:
    """Run one ``endo`` command in this process, echoing it like a shell would; stop the demo if it fails.

    Appends ``(command, seconds)`` to ``timings``.
    """
    from typer.main import get_command

    from cli.main import app
    from endocal.errors import EndoError

    rule()
    console.print(f"$ endo {shlex.join(args)}", style="bold cyan", soft_wrap=True)
    started = time.perf_counter()
    try:
        code = get_command(app).main(args, prog_name="endo", standalone_mode=False)
    except SystemExit as err:
        code = err.code
    if code in (130, 143):  # Ctrl-C or SIGTERM: the command has said what it kept; the demo stops as interrupted
        raise typer.Exit(code)
    if code not in (None, 0):
        raise EndoError(f"the demo stopped: `endo {shlex.join(args)}` failed (exit {code}); see the message above")
    timings.append((" ".join(args[:2]) if args[0] == "calib" else args[0], time.perf_counter() - started))


def _calibrate(session: Path, out: Path, timings: list[tuple[str, float]]) -> tuple[Path, Path]:
    """``endo calib intrinsics`` and ``endo calib handeye`` on the session's calibration recording."""
    import tomllib

    calib = tomllib.loads((session / "session.toml").read_text())["calibration"]
    video = str(session / calib["video"])
    times = str(session / calib["frame_times"])
    board = ["--board", str(calib["board"]), "--square", str(calib["square_mm"])]
    camera_json, handeye_json = out / "camera.json", out / "handeye.json"
    _endo(["calib", "intrinsics", video, "--frame-times", times, *board, "--out", str(camera_json), "--force"],
          timings)
    _endo(["calib", "handeye", video, "--frame-times", times, "--tracker", str(session / calib["tracker"]),
           "--tool", calib["tool"], "--camera", str(camera_json), *board, "--out", str(handeye_json), "--force"],
          timings)
    return camera_json, handeye_json


def _train_and_evaluate(dataset: Path, out: Path, seed: int, epochs: int | None,
                        timings: list[tuple[str, float]], challenge: str | None) -> Path:
    """``endo train`` (tiny preset) and ``endo eval`` on the test split (with the session's challenge sequence
    broken out, as the paper's Table 1 does); returns the run folder."""
    run = out / "run"
    train_args = ["train", str(dataset), "--out", str(run), "--preset", "tiny", "--seed", str(seed), "--force"]
    if epochs is not None:
        train_args += ["--epochs", str(epochs)]
    _endo(train_args, timings)
    eval_args = ["eval", str(dataset), "--policy", str(run / "best.pt"), "--split", "test", "--out",
                 str(out / "report"), "--force"]
    if _has_pycolmap():
        eval_args += ["--baseline", "sfm-sift"]
    if challenge is not None:
        eval_args += ["--challenge", challenge]
    _endo(eval_args, timings)
    return run


def run_demo(out: Path, fast: bool = False, seed: int = 0, epochs: int | None = None) -> dict[str, Any]:
    """Run the pipeline into ``out`` and return the recovered-vs-truth rows (also used by the end-to-end test)."""
    from endocal.sim.session import challenge_sequence
    from endotrain.eval.truth import compare_with_truth
    from endotrain.train import state_ablation

    started = time.perf_counter()
    timings: list[tuple[str, float]] = []
    out.mkdir(parents=True, exist_ok=True)
    session, dataset = out / "session", out / "dataset"
    _endo(["simulate", "--out", str(session), "--preset", "fast" if fast else "demo", "--seed", str(seed),
           "--preview", "--force"], timings)
    camera_json, handeye_json = _calibrate(session, out, timings)
    _endo(["build-dataset", str(session / "session.toml"), "--camera", str(camera_json), "--handeye",
           str(handeye_json), "--out", str(dataset), "--force"], timings)
    run = _train_and_evaluate(dataset, out, seed, epochs if epochs is not None or not fast else 8, timings,
                              challenge_sequence(session))
    rows, metrics = compare_with_truth(session, camera_json, handeye_json, dataset, out / "report")
    own, shuffled = state_ablation(run / "best.pt", dataset)
    metrics.update(policy_own_state_mm=own, policy_shuffled_state_mm=shuffled)
    # Pooled over the windows, as report.json's windows_trans_mm (the row above is Table 1's mean of the sequences').
    rows.append(("policy", "test RPE over the windows pooled, states shuffled across windows (mm)", f"{shuffled:.3f}",
                 f"own states {own:.3f}", f"ratio {shuffled / own:.3f}"))
    summary = {"rows": rows, "metrics": metrics, "timings": timings, "seconds": time.perf_counter() - started}
    _write_summary(out, summary, fast, seed, epochs)
    return summary


def _write_summary(out: Path, summary: dict[str, Any], fast: bool, seed: int, epochs: int | None) -> None:
    """demo_summary.json: every recovered-vs-truth row and metric, and the time per stage."""
    from endocal.artifacts import header, write_json

    doc = header("endo.demo", 1, {"fast": fast, "seed": seed, "epochs": epochs},
                 {"report": out / "report" / "report.json"})
    doc.update(summary)
    write_json(out / "demo_summary.json", doc)


def _has_pycolmap() -> bool:
    import importlib.util

    return importlib.util.find_spec("pycolmap") is not None
