"""Training of the diffusion motion policy (the paper's "Experimental Setup"; docs/design.md "The policy").

x0-prediction objective: for a window with normalised actions x0, draw t and eps, corrupt to x_t (endotrain.diffusion)
and minimise ``||f(x_t, t, I_t, I_{t+k}, s~) - x0||^2`` with ``s~`` the state under zero-mean Gaussian SE(3) noise.
After every epoch the policy is sampled (DDIM, fixed seed) on the validation split; the checkpoint with the lowest
mean translation RPE over k steps becomes ``best.pt``. All randomness of an epoch is a function of (seed, epoch, window
index), so CPU runs are reproducible, a resumed run continues exactly, and N DDP processes follow the 1-process curve
when the training windows divide into N equal shares (else DistributedSampler repeats a few windows to even them out,
so each epoch's last steps differ).
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, DistributedSampler, Subset

from endocal.artifacts import atomic_path, header, write_json
from endocal.dataset.contract import load_manifest, off_centre_camera
from endocal.dataset.shard import read_shard
from endocal.dataset.validate import require_valid
from endocal.errors import EndoError, SettingError
from endocal.validation import check_checkpoint, check_resume, check_weights, manifest_fingerprint
from endotrain import distributed
from endotrain.checkpoint import load_checkpoint, save_checkpoint
from endotrain.config import Config, validate
from endotrain.data import Normaliser, TrainingNoise, WindowDataset, augmented_stats
from endotrain.diffusion import DDIM
from endotrain.ema import WeightAverage
from endotrain.eval.metrics import window_rpe
from endotrain.model import MotionPolicyNet, count_parameters
from endotrain.model.objective import PolicyObjective
from endotrain.plots import plot_train_curves
from endotrain.policy import Policy
from endotrain.tensorboard import TensorBoardLog, open_tensorboard

METRICS_COLUMNS = ("epoch", "train_loss", "val_trans_mm", "val_rot_deg", "mean_motion_trans_mm", "mean_motion_rot_deg",
                   "samples_per_s", "epoch_s")

RUN_FILES = ("config.json", "metrics.csv", "steps.csv", "last.pt", "best.pt", "train_curves.png")
PREVIOUS_RUN = ".previous-run"  # where --force keeps the old run until the new one has its first checkpoint


@dataclass
class TrainResult:
    """Summary of a finished run (rank 0's view)."""

    run_dir: Path
    epochs: int
    parameters: int
    samples_per_s: float
    best_epoch: int
    best_trans_mm: float
    best_rot_deg: float
    mean_motion_trans_mm: float
    mean_motion_rot_deg: float
    train_windows: int
    val_windows: int
    history: list[dict[str, float]] = field(default_factory=list)
    step_losses: list[float] = field(default_factory=list)


@dataclass
class Callbacks:
    """Hooks for a progress display: ``on_start(start_epoch, epochs, steps_per_epoch)`` once the setup is done,
    ``on_step(epoch, step, steps_per_epoch, loss)``, ``on_validate(epoch)`` before each validation, ``on_epoch(row)``
    after it."""

    on_step: Callable[[int, int, int, float], None] | None = None
    on_epoch: Callable[[dict[str, float]], None] | None = None
    on_start: Callable[[int, int, int], None] | None = None
    on_validate: Callable[[int], None] | None = None


def resolve_device(device: str) -> torch.device:
    """``auto`` -> cuda when available, else cpu; ``cuda`` where there is none is an error."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise EndoError("device cuda was asked for but torch sees no CUDA device; use cpu or auto")
    if device not in ("cpu", "cuda"):
        raise EndoError(f"device {device!r} is unknown; use auto, cuda or cpu")
    return torch.device(device)


def validation_rpe(policy: Policy, dataset: WindowDataset | Subset, steps: int, seed: int,
                   state_permutation: np.ndarray | None = None, batch_size: int = 256) -> tuple[float, float]:
    """Mean window RPE (mm, rad) over k steps of the policy's DDIM samples on ``dataset`` (oracle state).

    ``state_permutation`` feeds window i the state of window ``perm[i]`` (the "is the state used?" ablation).
    """
    trans, rot = [], []
    states = None
    if state_permutation is not None:
        states = torch.stack([dataset[int(j)]["state"] for j in state_permutation])
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False)
    offset = 0
    for batch in loader:
        state = batch["state"] if states is None else states[offset:offset + len(batch["state"])]
        offset += len(state)
        s = policy.normaliser.normalise("state", state.to(policy.device))
        flow = batch["flow"].to(policy.device) if "flow" in batch else None
        pred = policy.sample_normalised(batch["img_t"].to(policy.device), batch["img_tk"].to(policy.device), s,
                                        steps, seed, flow, policy.noise_draws)
        pred = policy.normaliser.denormalise("action", pred.double()).cpu().numpy()
        t_mm, r_rad = window_rpe(pred, batch["action"].numpy(), policy.horizon)
        trans.append(t_mm)
        rot.append(r_rad)
    return float(np.concatenate(trans).mean()), float(np.concatenate(rot).mean())


def state_ablation(checkpoint: str | os.PathLike, dataset: str | os.PathLike, split: str = "test",
                   seed: int = 0) -> tuple[float, float]:
    """Mean window translation RPE (mm) of the policy on ``split`` with each window's own state, and with the states
    permuted across windows: is the state input used at all?"""
    policy = Policy.load(checkpoint)
    windows = WindowDataset(dataset, split, policy.horizon, policy.config.model.image_size, cache=True,
                            chained_flow=policy.config.model.chained_flow,
                            flow_estimator=policy.config.model.flow_estimator)
    steps = policy.config.diffusion.inference_steps
    own, _ = validation_rpe(policy, windows, steps, seed)
    perm = np.random.default_rng(seed).permutation(len(windows))
    shuffled, _ = validation_rpe(policy, windows, steps, seed, state_permutation=perm)
    return own, shuffled


def mean_motion_rpe(dataset: WindowDataset | Subset, normaliser: Normaliser, horizon: int) -> tuple[float, float]:
    """Window RPE (mm, rad) of the constant predictor that repeats the train-set mean step action k times."""
    base = dataset.dataset if isinstance(dataset, Subset) else dataset
    idx = np.asarray(dataset.indices) if isinstance(dataset, Subset) else np.arange(len(dataset))
    true = base.actions[idx]
    pred = np.tile(np.asarray(normaliser.stats["action"]["mean"]), (len(idx), horizon, 1))
    t_mm, r_rad = window_rpe(pred, true, horizon)
    return float(t_mm.mean()), float(r_rad.mean())


def _evenly(n: int, k: int) -> list[int]:
    if k <= 0 or k >= n:
        return list(range(n))
    return np.unique(np.linspace(0, n - 1, k).round().astype(int)).tolist()


def check_run_dir(run_dir: Path, resume: bool, force: bool) -> None:
    """Refuse, before any work, a run folder that cannot be used: ``--resume`` without ``last.pt``, or a folder
    holding anything without ``--resume`` or ``--force``."""
    if resume:
        if not (run_dir / "last.pt").is_file():
            raise EndoError(f"--resume: {run_dir}/last.pt does not exist; start the run without --resume")
        return
    if run_dir.exists() and any(run_dir.iterdir()) and not force:
        if (run_dir / "last.pt").is_file():
            raise EndoError(f"run directory {run_dir} exists; pass --resume to continue it or --force to overwrite")
        raise EndoError(f"run directory {run_dir} exists and holds no last.pt to resume; pass --force to start a run "
                        "there (only a run's own files are replaced) or choose another --out")


def _is_run_file(path: Path) -> bool:
    return path.name in RUN_FILES or path.name.startswith("events.out.tfevents.")


def _prepare_run_dir(run_dir: Path, resume: bool, force: bool) -> None:
    check_run_dir(run_dir, resume, force)
    if not resume and run_dir.is_dir():
        # Only what a run writes is replaced (--force on a wrong folder must not delete a user's files), and it is
        # moved aside, not deleted: it comes back if this run stops before its first checkpoint (train()).
        old = [path for path in run_dir.iterdir() if _is_run_file(path)]
        aside = run_dir / PREVIOUS_RUN
        if old:
            shutil.rmtree(aside, ignore_errors=True)
            aside.mkdir()
            for path in old:
                os.replace(path, aside / path.name)
    run_dir.mkdir(parents=True, exist_ok=True)


def _restore_previous_run(run_dir: Path) -> None:
    """Put back the run that ``--force`` moved aside when this one failed before writing a checkpoint."""
    aside = run_dir / PREVIOUS_RUN
    if not aside.is_dir() or (run_dir / "last.pt").exists():
        return
    for path in run_dir.iterdir():
        if _is_run_file(path):
            path.unlink()
    for path in aside.iterdir():
        os.replace(path, run_dir / path.name)
    aside.rmdir()


def _write_metrics(run_dir: Path, history: list[dict[str, float]]) -> None:
    with atomic_path(run_dir / "metrics.csv") as tmp, open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=METRICS_COLUMNS)
        writer.writeheader()
        writer.writerows(history)


def _write_steps(run_dir: Path, rows: list[tuple[int, int, float]]) -> None:
    with atomic_path(run_dir / "steps.csv") as tmp, open(tmp, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(("epoch", "step", "loss"))
        writer.writerows(rows)


@dataclass
class _Run:
    """Everything one training run carries from epoch to epoch."""

    cfg: Config
    run_dir: Path
    dev: torch.device
    info: distributed.DistInfo
    train_ds: WindowDataset
    val_ds: Subset
    normaliser: Normaliser
    dataset_image_size: int
    net: MotionPolicyNet
    model: torch.nn.Module
    optimiser: torch.optim.Optimizer
    policy: Policy  # samples with the EMA weights when [train] ema_power > 0, else with ``net``'s
    ema: WeightAverage | None
    mm_trans: float
    mm_rot: float
    steps_per_epoch: int
    history: list[dict[str, float]] = field(default_factory=list)
    step_rows: list[tuple[int, int, float]] = field(default_factory=list)
    best: dict[str, float] = field(default_factory=dict)
    start_epoch: int = 0
    total_steps: int = 0
    dataset: str = ""  # manifest_fingerprint of the dataset, saved in every checkpoint for --resume to compare


def _device(device: str, cfg: Config) -> tuple[torch.device, distributed.DistInfo]:
    dev = resolve_device(device)
    if dev.type == "cpu" and cfg.train.cpu_threads > 0:
        torch.set_num_threads(cfg.train.cpu_threads)
    info = distributed.init(dev.type)
    if dev.type == "cuda":
        dev = torch.device("cuda", info.local_rank)
        torch.cuda.set_device(dev)
    return dev, info


RESUME_KEYS = ("optimizer", "epoch", "history", "best", "steps", "torch_rng")


def _resume(run: _Run) -> None:
    source = run.run_dir / "last.pt"
    ckpt = load_checkpoint(source, map_location=run.dev)
    check_checkpoint(ckpt, source)
    missing = [k for k in RESUME_KEYS if k not in ckpt]
    if missing:
        raise EndoError(f"{source} has no {', '.join(missing)} to resume from (it was edited or is a best.pt copied "
                        "over it); start a new run with --force")
    if ckpt["config"]["model"] != run.cfg.to_dict()["model"]:
        raise EndoError(f"{run.run_dir}/last.pt was trained with another architecture (preset "
                        f"{ckpt['config']['preset']!r}); resume with the same preset and config or use --force")
    check_resume(Config.from_dict(ckpt["config"]).to_dict(), ckpt.get("dataset"), run.cfg.to_dict(), run.dataset,
                 run.run_dir / "last.pt")
    check_weights(run.net.state_dict(), ckpt.get("trained_model", ckpt["model"]), source)
    check_weights(run.net.state_dict(), ckpt["model"], source)
    run.net.load_state_dict(ckpt.get("trained_model", ckpt["model"]))
    if run.ema is not None:
        run.ema.module.load_state_dict(ckpt["model"])
    try:
        run.optimiser.load_state_dict(ckpt["optimizer"])
    except (ValueError, KeyError, TypeError) as err:
        raise EndoError(f"{source}: its optimiser state does not fit the network ({err}); start a new run with "
                        "--force") from None
    run.start_epoch, run.history, run.best = int(ckpt["epoch"]), list(ckpt["history"]), dict(ckpt["best"])
    run.step_rows = [tuple(r) for r in ckpt["steps"]]
    torch.set_rng_state(ckpt["torch_rng"].cpu())  # the CPU generator's state; map_location put it on the run's device


def _setup(dataset_dir: str | os.PathLike, run_dir: Path, cfg: Config, device: str, resume: bool,
           force: bool) -> _Run:
    """Device, DDP group, run folder, datasets, network, optimiser (and the resumed state): a run ready to train."""
    dev, info = _device(device, cfg)
    manifest = load_manifest(dataset_dir)
    require_valid(dataset_dir)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, horizon=int(manifest["horizon"])))
    validate(cfg)
    if cfg.train.batch_size % info.world:
        raise EndoError(f"batch size {cfg.train.batch_size} is not divisible by {info.world} processes")
    _check_centred(manifest, cfg)
    if info.is_main:
        _prepare_run_dir(run_dir, resume, force)
    distributed.barrier()
    k = cfg.model.horizon
    noise = TrainingNoise(math.radians(cfg.train.state_noise_rot_deg), cfg.train.state_noise_trans_mm,
                          cfg.diffusion.train_steps, cfg.train.seed, cfg.train.quarter_turns,
                          cfg.train.reverse_windows, cfg.train.mirror, cfg.train.brightness_jitter,
                          cfg.train.colour_jitter)
    chained = cfg.model.chained_flow
    estimator = cfg.model.flow_estimator
    train_ds = WindowDataset(dataset_dir, "train", k, cfg.model.image_size, cfg.train.window_stride,
                             cfg.train.cache_images, noise, chained, estimator)
    val_full = WindowDataset(dataset_dir, "val", k, cfg.model.image_size, cfg.train.val_stride, cfg.train.cache_images,
                             chained_flow=chained, flow_estimator=estimator)
    val_ds = Subset(val_full, _evenly(len(val_full), cfg.train.val_max_windows))
    stats = augmented_stats(manifest["stats"], noise) if cfg.train.widen_range else manifest["stats"]
    normaliser = Normaliser(stats, cfg.train.normalisation)
    dataset_image_size = int(read_shard(train_ds.shard_paths[0], images=False).mask.shape[0])

    torch.manual_seed(cfg.train.seed)
    net = MotionPolicyNet(cfg.model).to(dev)
    optimiser = torch.optim.AdamW(net.parameters(), lr=cfg.train.lr, betas=tuple(cfg.train.betas),
                                  weight_decay=cfg.train.weight_decay)
    objective = PolicyObjective(net, normaliser, DDIM(cfg.diffusion.train_steps, cfg.diffusion.spacing,
                                                      cfg.diffusion.clip_sample), dev.type == "cuda" and cfg.train.amp)
    model: torch.nn.Module = objective
    if info.world > 1:
        model = torch.nn.parallel.DistributedDataParallel(objective,
                                                          device_ids=[dev.index] if dev.type == "cuda" else None)
    if cfg.train.compile != "off":
        # The compiled module shares the network's parameters: checkpoints keep saving ``net``'s plain state dict.
        model = torch.compile(model, mode=cfg.train.compile)
    local_batch = cfg.train.batch_size // info.world
    steps_per_epoch = math.ceil(math.ceil(len(train_ds) / info.world) / local_batch)
    ema = WeightAverage(net, cfg.train.ema_power) if cfg.train.ema_power > 0 else None
    run = _Run(cfg, run_dir, dev, info, train_ds, val_ds, normaliser, dataset_image_size, net, model, optimiser,
               Policy(ema.module if ema else net, normaliser, cfg, dev), ema,
               *mean_motion_rpe(val_ds, normaliser, k), steps_per_epoch,
               best={"trans_mm": math.inf, "rot_rad": math.inf, "epoch": -1},
               dataset=manifest_fingerprint(manifest))
    if resume:
        _resume(run)
    if info.is_main:
        doc = header("endo.train", 1, cfg.to_dict(), {"manifest": Path(dataset_dir) / "manifest.json"})
        # What else a run's weights depend on: the float sums differ with the thread count, device and torch build.
        doc["runtime"] = {"torch": torch.__version__, "device": str(dev), "threads": torch.get_num_threads(),
                          "world_size": info.world}
        write_json(run_dir / "config.json", doc)
    run.total_steps = run.start_epoch * steps_per_epoch
    return run


def _train_epoch(run: _Run, epoch: int, callbacks: Callbacks, stop_after_steps: int | None,
                 board: TensorBoardLog | None = None) -> dict[str, float] | None:
    """One pass over the training windows: mean loss, samples/s and seconds, or None when ``stop_after_steps`` ends
    the run inside it."""
    cfg = run.cfg
    sampler = DistributedSampler(run.train_ds, num_replicas=run.info.world, rank=run.info.rank, shuffle=True,
                                 seed=cfg.train.seed)
    sampler.set_epoch(epoch)
    run.train_ds.set_epoch(epoch)
    loader = DataLoader(run.train_ds, batch_size=cfg.train.batch_size // run.info.world, sampler=sampler,
                        num_workers=cfg.train.num_workers, pin_memory=run.dev.type == "cuda")
    run.net.train()
    t0 = time.perf_counter()
    loss_sum, loss_n, epoch_seen = 0.0, 0, 0
    for step, batch in enumerate(loader):
        if stop_after_steps is not None and run.total_steps >= stop_after_steps:
            return None
        batch = {key: v.to(run.dev, non_blocking=True) for key, v in batch.items()}
        if cfg.train.lr_schedule == "cosine":  # a function of the step alone, so a resumed run continues exactly
            progress = run.total_steps / max(cfg.train.epochs * run.steps_per_epoch, 1)
            for group in run.optimiser.param_groups:
                group["lr"] = cfg.train.lr * 0.5 * (1.0 + math.cos(math.pi * progress))
        loss = run.model(batch)
        run.optimiser.zero_grad(set_to_none=True)
        loss.backward()
        run.optimiser.step()
        if run.ema is not None:
            run.ema.update(run.net, run.total_steps)
        n = len(batch["action"])
        global_loss = distributed.all_mean(float(loss.detach()) * n, n, run.dev)
        loss_sum, loss_n = loss_sum + global_loss, loss_n + 1
        epoch_seen += n * run.info.world
        run.total_steps += 1
        run.step_rows.append((epoch, step, global_loss))
        if board is not None:
            board.step(run.total_steps, global_loss, run.optimiser.param_groups[0]["lr"])
        if run.info.is_main and callbacks.on_step:
            callbacks.on_step(epoch, step, run.steps_per_epoch, global_loss)
    epoch_time = time.perf_counter() - t0
    return {"train_loss": loss_sum / max(loss_n, 1), "samples_per_s": epoch_seen / epoch_time, "epoch_s": epoch_time}


def _validate_and_checkpoint(run: _Run, epoch: int, done: dict[str, float], board: TensorBoardLog | None,
                             callbacks: Callbacks) -> None:
    """Sample the policy on the validation windows, write last.pt (and best.pt when it improved) and the logs."""
    cfg = run.cfg
    run.net.eval()
    if callbacks.on_validate:
        callbacks.on_validate(epoch)
    v_trans, v_rot = validation_rpe(run.policy, run.val_ds, cfg.diffusion.inference_steps, cfg.train.val_seed)
    row = {"epoch": epoch + 1, "train_loss": done["train_loss"], "val_trans_mm": v_trans,
           "val_rot_deg": math.degrees(v_rot), "mean_motion_trans_mm": run.mm_trans,
           "mean_motion_rot_deg": math.degrees(run.mm_rot), "samples_per_s": done["samples_per_s"],
           "epoch_s": done["epoch_s"]}
    run.history.append(row)
    # "model" holds the weights a Policy samples with; with EMA on, the trained ones travel beside them for --resume.
    payload = {"config": cfg.to_dict(), "normaliser": run.normaliser.to_dict(),
               "dataset_image_size": run.dataset_image_size, "model": run.policy.model.state_dict(),
               **({"trained_model": run.net.state_dict()} if run.ema is not None else {}),
               "optimizer": run.optimiser.state_dict(), "epoch": epoch + 1, "history": run.history,
               "steps": [list(r) for r in run.step_rows], "torch_rng": torch.get_rng_state(),
               "windows": [len(run.train_ds), len(run.val_ds)], "dataset": run.dataset}
    if v_trans < run.best["trans_mm"]:
        run.best = {"trans_mm": v_trans, "rot_rad": v_rot, "epoch": epoch + 1}
        save_checkpoint(run.run_dir / "best.pt", {**payload, "best": run.best})
    save_checkpoint(run.run_dir / "last.pt", {**payload, "best": run.best})
    shutil.rmtree(run.run_dir / PREVIOUS_RUN, ignore_errors=True)  # the run --force replaced: now it may go
    _write_metrics(run.run_dir, run.history)
    _write_steps(run.run_dir, run.step_rows)
    if board is not None:
        board.epoch(row, run.policy, run.val_ds)
    if callbacks.on_epoch:
        callbacks.on_epoch(row)


def _check_centred(manifest: dict[str, Any], cfg: Config) -> None:
    """Rolls and mirroring map a window exactly only when the images' principal point is their centre and pixels
    are square (as build-dataset makes them); EndoError for a dataset whose ``camera_undistorted`` is not."""
    problem = off_centre_camera(manifest) if cfg.train.quarter_turns or cfg.train.mirror else None
    if problem:
        raise EndoError(f"{problem}; set [train] quarter_turns = false and mirror = false")


def train(dataset_dir: str | os.PathLike, run_dir: str | os.PathLike, cfg: Config, device: str = "auto",
          resume: bool = False, force: bool = False, callbacks: Callbacks | None = None,
          stop_after_steps: int | None = None) -> TrainResult:
    """Train the policy on ``dataset_dir`` into ``run_dir`` (config.json, metrics.csv, steps.csv, last.pt, best.pt,
    train_curves.png, and TensorBoard events with ``endo[tensorboard]``).

    Joins a DDP group when started by ``torchrun`` (or :func:`train_ddp`). ``stop_after_steps`` ends the run after
    that many optimiser steps in total without writing anything more (used to simulate a killed run in tests).
    ``cfg`` is not modified (the horizon comes from the dataset).
    """
    try:
        return _train(dataset_dir, Path(run_dir), cfg, device, resume, force, callbacks or Callbacks(),
                      stop_after_steps)
    except BaseException:
        if int(os.environ.get("RANK", "0")) == 0:
            _restore_previous_run(Path(run_dir))
        raise


def _train(dataset_dir: str | os.PathLike, run_dir: Path, cfg: Config, device: str, resume: bool, force: bool,
           callbacks: Callbacks, stop_after_steps: int | None) -> TrainResult:
    run = _setup(dataset_dir, run_dir, cfg, device, resume, force)
    board = open_tensorboard(run.run_dir, run.cfg) if run.info.is_main else None
    if run.info.is_main and callbacks.on_start:
        callbacks.on_start(run.start_epoch, run.cfg.train.epochs, run.steps_per_epoch)
    for epoch in range(run.start_epoch, run.cfg.train.epochs):
        done = _train_epoch(run, epoch, callbacks, stop_after_steps, board)
        if done is None:
            distributed.shutdown()
            return _result(run)
        if run.info.is_main:
            _validate_and_checkpoint(run, epoch, done, board, callbacks)
        distributed.barrier()
    if board is not None:
        board.close(run.best, run.mm_trans)
    if run.info.is_main:
        plot_train_curves(run.history, run.step_rows, run.run_dir / "train_curves.png")
    distributed.shutdown()
    return _result(run)


def _throughput(history: list[dict[str, Any]]) -> float:
    """Training samples per second over every epoch of ``history`` (a resumed run's earlier epochs too)."""
    return sum(r["samples_per_s"] * r["epoch_s"] for r in history) / max(sum(r["epoch_s"] for r in history), 1e-9)


def _result(run: _Run) -> TrainResult:
    best = run.best
    return TrainResult(run_dir=run.run_dir, epochs=len(run.history), parameters=count_parameters(run.net),
                       samples_per_s=_throughput(run.history), best_epoch=int(best["epoch"]),
                       best_trans_mm=float(best["trans_mm"]), best_rot_deg=math.degrees(best["rot_rad"]),
                       mean_motion_trans_mm=run.mm_trans, mean_motion_rot_deg=math.degrees(run.mm_rot),
                       train_windows=len(run.train_ds), val_windows=len(run.val_ds), history=run.history,
                       step_losses=[r[2] for r in run.step_rows])


def _ddp_worker(dataset_dir: str, run_dir: str, cfg_dict: dict[str, Any], device: str, resume: bool,
                force: bool, errors: str) -> None:
    try:
        train(dataset_dir, run_dir, Config.from_dict(cfg_dict), device, resume, force)
    except EndoError as err:  # told to the parent as text (its traceback would bury the one line)
        Path(errors, f"rank{os.environ.get('RANK', '0')}.txt").write_text(str(err))
        raise SystemExit(2) from None


def train_ddp(nproc: int, dataset_dir: str | os.PathLike, run_dir: str | os.PathLike, cfg: Config,
              device: str = "auto", resume: bool = False, force: bool = False) -> TrainResult:
    """Train with ``nproc`` local DDP processes (gloo on CPU, nccl on CUDA) and summarise from ``last.pt``.

    The dataset and the run folder are checked here first; an EndoError in a process comes back as one EndoError.
    """
    if nproc < 1:
        raise SettingError("nproc", "DDP process count", nproc, "must be at least 1")
    load_manifest(dataset_dir)
    require_valid(dataset_dir)
    check_run_dir(Path(run_dir), resume, force)
    with tempfile.TemporaryDirectory(prefix="endo-ddp-") as errors:
        try:
            distributed.spawn(nproc, _ddp_worker, str(dataset_dir), str(run_dir), cfg.to_dict(), device, resume,
                              force, errors)
        except Exception as err:
            said = sorted(Path(errors).glob("rank*.txt"))
            if said:
                raise EndoError(said[0].read_text()) from None
            raise EndoError(f"DDP training failed: {err}") from err
    ckpt = load_checkpoint(Path(run_dir) / "last.pt")
    history, best = list(ckpt["history"]), dict(ckpt["best"])
    last = history[-1] if history else {}
    n_params = sum(v.numel() for v in ckpt["model"].values())
    return TrainResult(run_dir=Path(run_dir), epochs=len(history), parameters=n_params,
                       samples_per_s=_throughput(history),
                       best_epoch=int(best["epoch"]), best_trans_mm=float(best["trans_mm"]),
                       best_rot_deg=math.degrees(best["rot_rad"]),
                       mean_motion_trans_mm=float(last.get("mean_motion_trans_mm", math.nan)),
                       mean_motion_rot_deg=float(last.get("mean_motion_rot_deg", math.nan)),
                       train_windows=int(ckpt["windows"][0]), val_windows=int(ckpt["windows"][1]), history=history,
                       step_losses=[r[2] for r in ckpt["steps"]])
