"""Training: checkpoints load with weights_only, a killed run resumes exactly, DDP follows the 1-process curve,
``endo train`` fails with one clear line on bad input, and the tiny preset learns from both of its inputs."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from _synthetic import make_dataset
from typer.testing import CliRunner

from endocal.errors import EndoError
from endotrain.config import Config, ModelConfig, TrainConfig, load_config, preset
from endotrain.data import WindowDataset
from endotrain.policy import Policy
from endotrain.train import mean_motion_rpe, train, train_ddp, validation_rpe

pytestmark = pytest.mark.usefixtures("one_torch_thread")


MICRO_TOML = ("[model]\nimage_size = 32\nstem_widths = [8, 16]\njoint_width = 32\nvisual_dim = 32\n"
              "state_branch_dim = 16\ndown_dims = [16, 32]\nstep_embed_dim = 16\n"
              "[train]\nval_max_windows = 16\nbatch_size = 8\n")


def micro(epochs: int = 1, batch: int = 8) -> Config:
    """Every component at toy widths and 32x32 images: seconds per epoch on the fixture."""
    return Config(preset="micro",
                  model=ModelConfig(image_size=32, stem_widths=(8, 16), joint_width=32, visual_dim=32,
                                    state_branch_dim=16, down_dims=(16, 32), step_embed_dim=16),
                  train=TrainConfig(epochs=epochs, batch_size=batch, lr=1e-3, num_workers=0, cache_images=True,
                                    val_max_windows=16))


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("ds"), frames={"train": 60, "val": 40, "test": 30})


def _losses(run_dir) -> list[float]:
    with open(run_dir / "steps.csv") as f:
        return [float(r["loss"]) for r in csv.DictReader(f)]


def test_run_dir_checkpoints_and_policy_api(dataset_dir, tmp_path):
    result = train(dataset_dir, tmp_path / "run", micro(), device="cpu")
    run = tmp_path / "run"
    assert {"config.json", "metrics.csv", "steps.csv", "last.pt", "best.pt"} <= {p.name for p in run.iterdir()}
    assert json.loads((run / "config.json").read_text())["config"]["model"]["image_size"] == 32
    runtime = json.loads((run / "config.json").read_text())["runtime"]
    assert runtime == {"torch": torch.__version__, "device": "cpu", "threads": torch.get_num_threads(), "world_size": 1}
    ckpt = torch.load(run / "best.pt", weights_only=True)  # plain types only
    assert ckpt["epoch"] == 1 and ckpt["dataset_image_size"] == 64
    assert result.train_windows == 82 and math.isfinite(result.best_trans_mm)

    policy = Policy.load(run / "best.pt")
    assert policy.horizon == 8 and policy.config.model.image_size == 32
    val = WindowDataset(dataset_dir, "val", 8, 64)
    items = [val[i] for i in range(5)]
    a, b, s = (np.stack([it[key].numpy() for it in items]) for key in ("img_t", "img_tk", "state"))
    pred = policy.predict(a, b, s, steps=10, seed=0)
    assert pred.shape == (5, 8, 6) and pred.dtype == np.float64
    alone = np.concatenate([policy.predict(a[i:i + 1], b[i:i + 1], s[i:i + 1]) for i in range(5)])
    assert np.allclose(pred, alone, atol=1e-5)  # a window's prediction ignores the rest of its batch
    assert np.array_equal(pred, policy.predict(a, b, s, seed=0))
    assert not np.allclose(pred, policy.predict(a, b, s, seed=1))
    lo, hi = (np.asarray(policy.normaliser.stats["action"][k]) for k in ("min", "max"))
    assert np.all(pred >= lo - 1e-6) and np.all(pred <= hi + 1e-6)  # x0 clipped to [-1, 1] before denormalising
    # endo eval --noise-draws: the report says how many samples each window averaged, and they change its figure
    from endotrain.eval.evaluate import EvalConfig, evaluate

    one, three = (evaluate(dataset_dir, EvalConfig(noise_draws=n, steps=10), policies=[run / "best.pt"]).methods[0]
                  for n in (None, 3))
    assert one.settings["noise_draws"] == 1 and three.settings["noise_draws"] == 3
    assert not np.allclose(np.concatenate(one.trans_mm), np.concatenate(three.trans_mm))
    with pytest.raises(EndoError, match="noise draws"):
        EvalConfig(noise_draws=0)


@pytest.mark.parametrize("ema_power", [0.0, 0.75])
def test_resume_after_kill_continues_exactly(dataset_dir, tmp_path, ema_power):
    def cfg() -> Config:
        c = micro(epochs=2)
        c.train.ema_power = ema_power
        return c

    full = train(dataset_dir, tmp_path / "full", cfg(), device="cpu")
    steps_per_epoch = math.ceil(82 / 8)
    # The process dies three steps into epoch 2: only epoch 1's last.pt is on disk.
    train(dataset_dir, tmp_path / "killed", cfg(), device="cpu", stop_after_steps=steps_per_epoch + 3)
    assert torch.load(tmp_path / "killed" / "last.pt", weights_only=True)["epoch"] == 1
    resumed = train(dataset_dir, tmp_path / "killed", cfg(), device="cpu", resume=True)
    assert resumed.step_losses == pytest.approx(full.step_losses, abs=1e-6)
    a = torch.load(tmp_path / "full" / "last.pt", weights_only=True)
    b = torch.load(tmp_path / "killed" / "last.pt", weights_only=True)
    weights = ("model", "trained_model") if ema_power else ("model",)
    assert ("trained_model" in a) == bool(ema_power)
    for key in weights:  # the sampled (EMA) weights and the trained ones both continue exactly
        assert all(torch.allclose(a[key][k], b[key][k], atol=1e-6) for k in a[key])
    if ema_power:
        assert not all(torch.allclose(a["model"][k], a["trained_model"][k]) for k in a["model"])
    assert [r["epoch"] for r in resumed.history] == [1, 2]
    # Its throughput counts epoch 1, trained before the kill, beside epoch 2.
    epochs = resumed.history
    seen = sum(r["samples_per_s"] * r["epoch_s"] for r in epochs)
    assert resumed.samples_per_s == pytest.approx(seen / sum(r["epoch_s"] for r in epochs))
    assert resumed.samples_per_s != pytest.approx(epochs[1]["samples_per_s"], rel=1e-9)


def test_sigkilled_cli_run_resumes_from_its_last_checkpoint(dataset_dir, tmp_path):
    (tmp_path / "micro.toml").write_text(MICRO_TOML)
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "cli.main", "train", str(dataset_dir), "--out", str(run), "--preset", "tiny",
           "--config", str(tmp_path / "micro.toml"), "--device", "cpu"]
    proc = subprocess.Popen([*cmd, "--epochs", "50"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.monotonic() + 120
    while not (run / "last.pt").exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = torch.load(run / "last.pt", weights_only=True)["epoch"]  # atomic: a complete file or none
    assert 1 <= done < 50
    resumed = subprocess.run([*cmd, "--epochs", str(done + 2), "--resume"], capture_output=True, text=True,
                             env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert resumed.returncode == 0, resumed.stderr
    with open(run / "metrics.csv") as f:
        assert [int(r["epoch"]) for r in csv.DictReader(f)] == list(range(1, done + 3))
    cfg = load_config("tiny", tmp_path / "micro.toml")  # what the CLI resolved
    cfg.train.epochs = done + 2
    reference = train(dataset_dir, tmp_path / "ref", cfg, device="cpu")
    assert _losses(run) == pytest.approx(reference.step_losses, rel=1e-4, abs=1e-5)

def test_ddp_two_gloo_processes_follow_the_single_process_curve(dataset_dir, tmp_path):
    single = train(dataset_dir, tmp_path / "one", micro(), device="cpu")
    double = train_ddp(2, dataset_dir, tmp_path / "two", micro(), device="cpu")
    assert len(double.step_losses) == len(single.step_losses) == math.ceil(82 / 8)
    assert double.step_losses == pytest.approx(single.step_losses, rel=1e-4, abs=1e-5)
    assert _losses(tmp_path / "two") == pytest.approx(single.step_losses, rel=1e-4, abs=1e-5)


def test_ddp_errors_in_a_process_come_back_as_one_endo_error(dataset_dir, tmp_path):
    with pytest.raises(EndoError, match="DDP process count 0 must be at least 1"):
        train_ddp(0, dataset_dir, tmp_path / "none", micro(), device="cpu")
    with pytest.raises(EndoError, match="is not a dataset"):  # checked before any process starts
        train_ddp(2, tmp_path / "nosuch", tmp_path / "r", micro(), device="cpu")
    with pytest.raises(EndoError) as err:  # found inside each process: batch 8 over 3 processes
        train_ddp(3, dataset_dir, tmp_path / "three", micro(), device="cpu")
    assert str(err.value) == "batch size 8 is not divisible by 3 processes"


def test_force_keeps_the_old_run_until_the_new_one_has_a_checkpoint(dataset_dir, tmp_path):
    from endotrain.train import Callbacks

    run = tmp_path / "run"
    train(dataset_dir, run, micro(), device="cpu")
    (run / "my_notes.txt").write_text("kept")
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}

    def interrupted(*_):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):  # stopped after the run folder was prepared, before a checkpoint
        train(dataset_dir, run, micro(), device="cpu", force=True, callbacks=Callbacks(on_start=interrupted))
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before
    assert sorted(p.name for p in run.iterdir()) == sorted(before)
    train(dataset_dir, run, micro(epochs=2), device="cpu", force=True)
    assert torch.load(run / "last.pt", weights_only=True)["epoch"] == 2
    assert not (run / ".previous-run").exists() and (run / "my_notes.txt").read_text() == "kept"


def _cli(*args: str):
    from cli.main import app

    return CliRunner().invoke(app, ["train", *args])


def test_cli_errors_are_one_line(dataset_dir, tmp_path):
    (tmp_path / "over.toml").write_text(MICRO_TOML)
    ok = _cli(str(dataset_dir), "--out", str(tmp_path / "run"), "--preset", "tiny", "--config",
              str(tmp_path / "over.toml"), "--epochs", "1", "--device", "cpu")
    assert ok.exit_code == 0, ok.output
    assert "mean-motion RPE" in ok.output

    def fails(result, text: str) -> None:
        assert result.exit_code == 2, result.output
        assert text in result.output and len(result.output.strip().splitlines()) == 1, result.output

    # The config file's seed holds unless --seed is given.
    assert json.loads((tmp_path / "run" / "config.json").read_text())["config"]["train"]["seed"] == 0
    (tmp_path / "seeded.toml").write_text(MICRO_TOML + "seed = 7\n")
    for args, seed in (((), 7), (("--seed", "3"), 3)):
        run = tmp_path / f"seeded{seed}"
        assert _cli(str(dataset_dir), "--out", str(run), "--preset", "tiny", "--config", str(tmp_path / "seeded.toml"),
                    "--epochs", "1", "--device", "cpu", *args).exit_code == 0
        assert json.loads((run / "config.json").read_text())["config"]["train"]["seed"] == seed
    fails(_cli(str(dataset_dir), "--out", str(tmp_path / "run"), "--preset", "tiny", "--device", "cpu"),
          "exists; pass --resume")
    fails(_cli(str(dataset_dir), "--out", str(tmp_path / "run"), "--preset", "tiny", "--resume", "--device", "cpu"),
          "another architecture")
    if not torch.cuda.is_available():
        fails(_cli(str(dataset_dir), "--out", str(tmp_path / "cuda"), "--device", "cuda"), "no CUDA device")
    manifest = json.loads((dataset_dir / "manifest.json").read_text())
    bad = tmp_path / "newer"
    bad.mkdir()
    (bad / "manifest.json").write_text(json.dumps({**manifest, "schema_version": 99}))
    fails(_cli(str(bad), "--out", str(tmp_path / "r2"), "--device", "cpu"), "schema version 99")
    short = make_dataset(tmp_path / "short", frames={"train": 8, "val": 40, "test": 30}, gap=False)
    fails(_cli(str(short), "--out", str(tmp_path / "r3"), "--preset", "tiny", "--device", "cpu"),
          "no window of 9 valid frames")


def test_rolls_and_mirrors_need_a_centred_camera(dataset_dir, tmp_path):
    import shutil

    copy = tmp_path / "offcentre"
    shutil.copytree(dataset_dir, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["camera_undistorted"] = {"model": "pinhole", "image_size": [64, 64], "dist": [0, 0, 0, 0, 0],
                                      "K": [[50.0, 0, 35.0], [0, 50.0, 31.5], [0, 0, 1]], "fov_circle": None}
    (copy / "manifest.json").write_text(json.dumps(manifest))
    cfg = micro()
    cfg.train.quarter_turns = True
    with pytest.raises(EndoError, match="principal point"):
        train(copy, tmp_path / "run", cfg, device="cpu")
    cfg.train.quarter_turns = False  # without the rolls and mirrors the camera may be anywhere
    assert train(copy, tmp_path / "run2", cfg, device="cpu").epochs == 1
    # a policy that averages over its rolls is refused on such a dataset, and evaluated there in one pass if asked
    from endotrain.eval.evaluate import EvalConfig, evaluate

    cfg.train.quarter_turns = cfg.diffusion.average_symmetries = True
    train(dataset_dir, tmp_path / "run3", cfg, device="cpu")
    with pytest.raises(EndoError, match="averages over rolled and mirrored windows.*one pass.*--symmetries off"):
        evaluate(copy, EvalConfig(), policies=[tmp_path / "run3" / "best.pt"])
    one_pass = evaluate(copy, EvalConfig(symmetries="off"), policies=[tmp_path / "run3" / "best.pt"])
    assert one_pass.methods[0].kind == "policy" and one_pass.methods[0].settings["maps_averaged"] == 1
    averaged = evaluate(dataset_dir, EvalConfig(), policies=[tmp_path / "run3" / "best.pt"])
    assert averaged.methods[0].settings["maps_averaged"] == 4
    # --symmetries on for a policy trained without maps: one pass, said so, and not refused off-centre
    nothing = evaluate(copy, EvalConfig(symmetries="on"), policies=[tmp_path / "run2" / "best.pt"])
    assert nothing.methods[0].settings["maps_averaged"] == 1
    assert any("nothing to average" in note for note in nothing.notes)


def test_cli_says_when_training_diverged(dataset_dir, tmp_path, monkeypatch):
    import endotrain.train

    monkeypatch.setattr(endotrain.train, "validation_rpe", lambda *args, **kwargs: (math.nan, math.nan))
    (tmp_path / "over.toml").write_text(MICRO_TOML)
    res = _cli(str(dataset_dir), "--out", str(tmp_path / "run"), "--preset", "tiny", "--config",
               str(tmp_path / "over.toml"), "--epochs", "1", "--device", "cpu")
    assert res.exit_code == 2 and "diverged and wrote no best.pt" in res.output, res.output
    assert (tmp_path / "run" / "last.pt").is_file() and not (tmp_path / "run" / "best.pt").exists()


@pytest.mark.slow
def test_tiny_preset_learns_from_images_and_state(tmp_path):
    """Tiny on the synthetic session: under 0.8x the mean-motion error, and worse with shuffled states."""
    root = make_dataset(tmp_path / "ds", frames={"train": 100, "val": 100, "test": 30},
                        sequences={"train": 8, "val": 2, "test": 1})
    cfg = preset("tiny")
    result = train(root, tmp_path / "run", cfg, device="cpu")
    policy = Policy.load(tmp_path / "run" / "best.pt")
    val = WindowDataset(root, "val", 8, cfg.model.image_size, cache=True, chained_flow=cfg.model.chained_flow)
    steps = cfg.diffusion.inference_steps
    trans, _ = validation_rpe(policy, val, steps, 0)
    mean_motion, _ = mean_motion_rpe(val, policy.normaliser, 8)
    perm = np.random.default_rng(0).permutation(len(val))
    shuffled, _ = validation_rpe(policy, val, steps, 0, state_permutation=perm)
    print(f"tiny: val {trans:.3f} mm, mean-motion {mean_motion:.3f} mm, shuffled state "
          f"{shuffled:.3f} mm, {result.samples_per_s:.1f} samples/s, {result.epochs} epochs")
    assert trans < 0.8 * mean_motion
    assert trans < shuffled
