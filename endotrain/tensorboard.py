"""TensorBoard event files of a training run (the optional extra ``endo[tensorboard]``).

Per optimiser step: ``train/loss`` and ``train/lr``; per epoch: every column of metrics.csv under ``epoch/`` (the
validation RPE among them) and a figure of a few validation windows (``val/windows``, predicted vs true motion); at
the end the hyper-parameters with the best validation RPE (TensorBoard's HPARAMS tab). Without tensorboard installed
nothing is written: metrics.csv and steps.csv hold the same numbers.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from endotrain.config import Config
from endotrain.plots import validation_windows_figure

SHOWN_WINDOWS = 3


def tensorboard_available() -> bool:
    """Whether the ``tensorboard`` package (which torch's SummaryWriter needs) is installed."""
    import importlib.util

    return importlib.util.find_spec("tensorboard") is not None


def hparams_of(cfg: Config) -> dict[str, float | int | str | bool]:
    """The resolved config flattened to ``section.key`` scalars (lists as text), as TensorBoard's hparams take."""
    flat: dict[str, float | int | str | bool] = {"preset": cfg.preset}
    for section, values in cfg.to_dict().items():
        if not isinstance(values, dict):
            continue
        for key, value in values.items():
            flat[f"{section}.{key}"] = value if isinstance(value, int | float | str | bool) else str(value)
    return flat


class TensorBoardLog:
    """Writes one run's events into the run directory (one event file)."""

    def __init__(self, run_dir: str | os.PathLike, cfg: Config) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(str(run_dir))
        self.cfg = cfg

    def step(self, global_step: int, loss: float, lr: float) -> None:
        """Loss and learning rate of optimiser step ``global_step`` (1-based)."""
        self.writer.add_scalar("train/loss", loss, global_step)
        self.writer.add_scalar("train/lr", lr, global_step)

    def epoch(self, row: dict[str, float], policy: Any, val_ds: Dataset) -> None:
        """The epoch's metrics.csv row and a figure of ``SHOWN_WINDOWS`` evenly spread validation windows."""
        epoch = int(row["epoch"])
        for key, value in row.items():
            if key != "epoch":
                self.writer.add_scalar(f"epoch/{key}", value, epoch)
        if len(val_ds):
            picks = np.unique(np.linspace(0, len(val_ds) - 1, SHOWN_WINDOWS).round().astype(int))
            items = [val_ds[int(i)] for i in picks]
            img_t, img_tk, state, action = (np.stack([it[k].numpy() for it in items])
                                            for k in ("img_t", "img_tk", "state", "action"))
            flow = torch.stack([it["flow"] for it in items]).to(policy.device) if "flow" in items[0] else None
            s = policy.normaliser.normalise("state", torch.from_numpy(state).to(policy.device))
            pred = policy.sample_normalised(torch.from_numpy(img_t).to(policy.device),
                                            torch.from_numpy(img_tk).to(policy.device), s,
                                            self.cfg.diffusion.inference_steps, self.cfg.train.val_seed, flow,
                                            policy.noise_draws)
            pred = policy.normaliser.denormalise("action", pred.double()).cpu().numpy()
            self.writer.add_figure("val/windows", validation_windows_figure(img_t, img_tk, pred, action), epoch)
        self.writer.flush()

    def close(self, best: dict[str, float], mean_motion_trans_mm: float) -> None:
        """Hyper-parameters with the run's best validation RPE, then close the file."""
        from torch.utils.tensorboard.summary import hparams

        metrics = {"hparam/best_val_trans_mm": float(best["trans_mm"]),
                   "hparam/best_val_rot_deg": math.degrees(float(best["rot_rad"])),
                   "hparam/best_epoch": float(best["epoch"]),
                   "hparam/mean_motion_trans_mm": float(mean_motion_trans_mm)}
        # Written into this run's own event file (SummaryWriter.add_hparams would open a second run folder).
        for summary in hparams(hparams_of(self.cfg), metrics):
            self.writer.file_writer.add_summary(summary)
        for key, value in metrics.items():
            self.writer.add_scalar(key, value, int(best["epoch"]))
        self.writer.close()


def open_tensorboard(run_dir: str | os.PathLike, cfg: Config) -> TensorBoardLog | None:
    """A ``TensorBoardLog`` for the run, or None when the extra is not installed."""
    return TensorBoardLog(run_dir, cfg) if tensorboard_available() else None
