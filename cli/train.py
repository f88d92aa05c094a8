"""``endo train``: train the diffusion motion policy on a dataset built by ``endo build-dataset``."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from cli.common import console, handle_errors, job, table

if TYPE_CHECKING:
    from endocal.progress import JobProgress
    from endotrain.config import Config
    from endotrain.train import Callbacks, TrainResult


def register(app: typer.Typer) -> None:
    """Add ``train`` to the ``endo`` app."""
    app.command("train", epilog="Example: endo train dataset --out run --preset tiny --epochs 16")(
        handle_errors(train_cmd, interrupted=_interrupted))


def _interrupted(arguments: dict[str, Any]) -> str:
    """What an interrupted run can do next: resume from its last checkpoint, or start again when it has none."""
    if (Path(arguments["out"]) / "last.pt").is_file():
        return "interrupted; rerun with --resume to continue from the last finished epoch"
    return "interrupted before the first epoch finished (no last.pt to resume); rerun with --force to start again"


def train_cmd(
    dataset: Path = typer.Argument(..., help="dataset directory (manifest.json + shards/)"),
    out: Path = typer.Option(..., "--out", help="run directory: config.json, metrics.csv, steps.csv, last.pt, "
                             "best.pt, train_curves.png (and TensorBoard's events.out.tfevents.* when installed)"),
    preset: str = typer.Option("paper", "--preset", help="paper (160x160, full widths: for a GPU), mid (96x96, "
                               "minutes to tens of minutes on a CPU) or tiny (48x48, a few CPU minutes)"),
    config: Path | None = typer.Option(None, "--config", help="TOML overrides (tables model, diffusion, train; "
                                       "the horizon k is the dataset's)"),
    device: str = typer.Option("auto", "--device", help="auto, cuda or cpu"),
    epochs: int | None = typer.Option(None, "--epochs", help="number of epochs (default: the preset's)"),
    resume: bool = typer.Option(False, "--resume", help="continue from RUN/last.pt"),
    seed: int | None = typer.Option(None, "--seed", show_default=False,
                                    help="seed of initialisation, shuffling and noise (default: the config's, 0)"),
    ddp: bool = typer.Option(False, "--ddp", help="DistributedDataParallel over --nproc local processes"),
    nproc: int = typer.Option(0, "--nproc", show_default=False,
                              help="processes for --ddp (default: CUDA devices, or 2 on CPU)"),
    force: bool = typer.Option(False, "--force", help="overwrite an existing run directory"),
) -> None:
    """Train the policy (paper recipe); the best checkpoint is chosen by sampled validation RPE."""
    import torch

    from endocal.writable import check_writable
    from endotrain import distributed
    from endotrain.config import load_config
    from endotrain.train import resolve_device, train, train_ddp

    check_writable(out)
    cfg = load_config(preset, config, seed=seed, epochs=epochs)
    dev = resolve_device(device)
    if ddp and not distributed.under_torchrun():
        n = nproc or (torch.cuda.device_count() if dev.type == "cuda" else 2)
        console.print(f"training with {n} DDP processes ({'nccl' if dev.type == 'cuda' else 'gloo'})")
        result = train_ddp(n, dataset, out, cfg, dev.type, resume, force)
    else:
        quiet = distributed.under_torchrun() and os.environ.get("RANK", "0") != "0"
        with job("training", plain=quiet or None) as bar:
            bar.stage("loading the dataset")
            result = train(dataset, out, cfg, dev.type, resume, force, _callbacks(bar, cfg))
        if quiet:
            return
    _print_result(result, cfg, out)
    if result.epochs and result.best_epoch < 1:
        from endocal.errors import EndoError

        raise EndoError(f"no epoch had a finite validation RPE: the training diverged and wrote no best.pt ({out} "
                        "keeps last.pt and metrics.csv); lower [train] lr or check the dataset's poses")


def _callbacks(bar: JobProgress, cfg: Config) -> Callbacks:
    """Training hooks that drive one bar over every optimiser step of the run, one line per epoch."""
    from endotrain.train import Callbacks

    epochs = cfg.train.epochs

    def on_start(start_epoch: int, epochs: int, steps: int) -> None:
        bar.set_total(epochs * steps, done=start_epoch * steps)

    def on_step(epoch: int, step: int, steps: int, loss: float) -> None:
        bar.stage(f"epoch {epoch + 1}/{epochs} loss {loss:.4f}")
        bar.advance()

    def on_epoch(row: dict[str, float]) -> None:
        bar.milestone(f"epoch {row['epoch']}/{epochs}: train loss {row['train_loss']:.4f}, val RPE "
                      f"{row['val_trans_mm']:.3f} mm / {row['val_rot_deg']:.3f} deg (mean motion "
                      f"{row['mean_motion_trans_mm']:.3f} mm), {row['epoch_s']:.1f} s training")

    return Callbacks(on_step=on_step, on_epoch=on_epoch, on_start=on_start,
                     on_validate=lambda epoch: bar.stage(f"epoch {epoch + 1}/{epochs} validating"))


def _print_result(result: TrainResult, cfg: Config, out: Path) -> None:
    rows = [("epochs", result.epochs), ("parameters", result.parameters),
            ("train / val windows", f"{result.train_windows} / {result.val_windows}"),
            ("training samples/s", result.samples_per_s),
            ("best epoch", result.best_epoch),
            ("best val RPE (mm / deg)", f"{result.best_trans_mm:.3f} / {result.best_rot_deg:.3f}"),
            ("mean-motion RPE (mm / deg)", f"{result.mean_motion_trans_mm:.3f} / {result.mean_motion_rot_deg:.3f}"),
            ("translation vs mean-motion", result.best_trans_mm / result.mean_motion_trans_mm
             if result.mean_motion_trans_mm > 0 and math.isfinite(result.best_trans_mm) else "n/a"),
            ("run directory", str(out))]
    console.print(table(f"endo train ({cfg.preset})", ("", "value"), rows))
