"""Feedback during long work: the whole job's ETA, one plain flushed line per epoch when output is piped, the
TensorBoard events and train_curves.png of ``endo train``."""

from __future__ import annotations

import csv
import io
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
from _synthetic import make_dataset
from rich.console import Console

from endocal.progress import JobProgress, format_seconds, job_eta

ROOT = Path(__file__).resolve().parents[1]
MICRO_TOML = ("[model]\nimage_size = 32\nstem_widths = [8, 16]\njoint_width = 32\nvisual_dim = 32\n"
              "state_branch_dim = 16\ndown_dims = [16, 32]\nstep_embed_dim = 16\n"
              "[train]\nval_max_windows = 16\nbatch_size = 8\nnum_workers = 0\ncache_images = true\n")
EPOCHS = 3


def test_eta_is_the_whole_jobs_mean_rate():
    assert job_eta(0, 10, 5.0) is None and job_eta(3, None, 5.0) is None
    assert job_eta(4, 10, 8.0) == pytest.approx(12.0)  # 2 s a unit, 6 units left
    assert job_eta(6, 10, 8.0, done_before=4) == pytest.approx(16.0)  # a resumed job: 4 s a unit since it resumed
    assert job_eta(10, 10, 8.0) == 0.0
    assert format_seconds(3725.4) == "1:02:05" and format_seconds(None) == "-:--:--"


def test_plain_mode_prints_milestones_and_no_bar():
    out = io.StringIO()
    console = Console(file=out, force_terminal=False, width=80)
    with JobProgress("detecting corners", console, total=200, plain_every=4) as bar:
        assert bar.plain
        for _ in range(200):
            bar.advance()
        bar.milestone("done: 150 boards")
    lines = out.getvalue().splitlines()
    assert [line.split(" [")[0] for line in lines] == ["detecting corners: 50/200", "detecting corners: 100/200",
                                                      "detecting corners: 150/200", "detecting corners: 200/200",
                                                      "done: 150 boards"]
    assert "ETA" in lines[0] and "ETA" not in lines[-1]  # nothing left to estimate at the end


@pytest.fixture(scope="module")
def piped_run(tmp_path_factory):
    """``endo train`` in a subprocess whose stdout is a pipe, read line by line as the run goes."""
    root = tmp_path_factory.mktemp("piped")
    dataset = make_dataset(root / "ds", frames={"train": 60, "val": 40, "test": 30})
    (root / "micro.toml").write_text(MICRO_TOML)
    run = root / ("run-with-a-long-name-" + "x" * 60)  # its table row is wider than 80 columns
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1", COLUMNS="80")
    proc = subprocess.Popen([sys.executable, "-m", "cli.main", "train", str(dataset), "--out", str(run),
                             "--preset", "tiny", "--config", str(root / "micro.toml"), "--epochs", str(EPOCHS),
                             "--device", "cpu"], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines, running_at_epoch_line = [], []
    for line in proc.stdout:
        lines.append(line.rstrip("\n"))
        if line.startswith("epoch "):
            running_at_epoch_line.append(proc.poll() is None)
    assert proc.wait(timeout=300) == 0, "\n".join(lines)
    return {"run": run, "lines": lines, "running": running_at_epoch_line}


def test_piped_train_prints_one_line_per_epoch_as_it_goes(piped_run):
    lines = piped_run["lines"]
    epoch_lines = [line for line in lines if line.startswith("epoch ")]
    assert [line.split(":")[0] for line in epoch_lines] == [f"epoch {e}/{EPOCHS}" for e in range(1, EPOCHS + 1)]
    # Each line arrived while the run was still going (flushed at once, not at exit) ...
    assert piped_run["running"][:EPOCHS - 1] == [True] * (EPOCHS - 1)
    # ... and carries the numbers metrics.csv holds, with the whole run's ETA until the last epoch.
    with open(piped_run["run"] / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    for line, row in zip(epoch_lines, rows, strict=True):
        assert f"val RPE {float(row['val_trans_mm']):.3f} mm" in line
    assert all("ETA" in line for line in epoch_lines[:-1]) and "ETA" not in epoch_lines[-1]
    assert not any("━" in line for line in lines[:-15])  # no progress bar drawn into the log
    # The summary table is not wrapped at 80 columns (COLUMNS=80 in the environment).
    run_row = next(line for line in lines if "run directory" in line)
    assert str(piped_run["run"]) in run_row and len(run_row) > 80


def test_train_curves_png_after_every_run(piped_run):
    png = piped_run["run"] / "train_curves.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_tensorboard_events_hold_steps_epochs_hparams_and_windows(piped_run):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing import event_accumulator
    from tensorboard.plugins.hparams import plugin_data_pb2

    acc = event_accumulator.EventAccumulator(str(piped_run["run"]), size_guidance={event_accumulator.IMAGES: 0,
                                                                                   event_accumulator.SCALARS: 0})
    acc.Reload()
    with open(piped_run["run"] / "steps.csv") as f:
        steps = [float(r["loss"]) for r in csv.DictReader(f)]
    loss = acc.Scalars("train/loss")
    assert [e.step for e in loss] == list(range(1, len(steps) + 1))
    assert [e.value for e in loss] == pytest.approx(steps, rel=1e-6)
    assert [e.value for e in acc.Scalars("train/lr")] == pytest.approx([1e-3] * len(steps), rel=1e-6)
    with open(piped_run["run"] / "metrics.csv") as f:
        val = [float(r["val_trans_mm"]) for r in csv.DictReader(f)]
    assert [e.value for e in acc.Scalars("epoch/val_trans_mm")] == pytest.approx(val, rel=1e-6)
    assert [e.step for e in acc.Images("val/windows")] == list(range(1, EPOCHS + 1))
    hp = plugin_data_pb2.HParamsPluginData.FromString(
        acc.PluginTagToContent("hparams")["_hparams_/session_start_info"]).session_start_info.hparams
    assert hp["train.batch_size"].number_value == 8 and hp["model.image_size"].number_value == 32
    best = acc.Scalars("hparam/best_val_trans_mm")[0].value
    assert math.isclose(best, min(val), rel_tol=1e-6)


def test_piped_eval_prints_one_line_per_sequence_before_the_tables_and_checks_the_device(piped_run, tmp_path):
    from typer.testing import CliRunner

    from cli.main import app
    from endotrain.eval.evaluate import load_manifest

    dataset = piped_run["run"].parent / "ds"
    res = CliRunner().invoke(app, ["eval", str(dataset), "--split", "val", "--out", str(tmp_path / "report"),
                                   "--policy", str(piped_run["run"] / "best.pt"), "--device", "cpu"])
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    seqs = load_manifest(dataset)["splits"]["val"]
    seq_lines = [line for line in lines if line.startswith("sequence ")]
    assert [line.split(":")[0] for line in seq_lines] == [f"sequence {i}/{len(seqs)} {s}"
                                                          for i, s in enumerate(seqs, 1)]
    assert all("Policy (best)" in line and "Constant mean motion" in line for line in seq_lines)
    assert lines.index(seq_lines[-1]) < next(i for i, line in enumerate(lines) if line.startswith("Window RPE"))
    bad = CliRunner().invoke(app, ["eval", str(dataset), "--split", "val", "--out", str(tmp_path / "r2"),
                                   "--policy", str(piped_run["run"] / "best.pt"), "--device", "tpu"])
    assert bad.exit_code == 2 and "device 'tpu' is unknown" in bad.output
