"""Pictures of a training run: ``train_curves.png`` and the validation windows shown in TensorBoard."""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from endocal.geometry import pose6d_to_matrix, poses_from_steps
from endocal.plots import pyplot, save_figure


def plot_train_curves(history: Sequence[dict[str, float]], step_rows: Sequence[Sequence[float]],
                      path: str | os.PathLike) -> None:
    """Loss per optimiser step (and its per-epoch mean), and validation RPE per epoch against the mean-motion
    predictor, in translation (mm) and rotation (deg)."""
    plt = pyplot()
    fig, (ax_loss, ax_trans, ax_rot) = plt.subplots(1, 3, figsize=(15, 4))
    if step_rows:
        loss = np.asarray([r[2] for r in step_rows], dtype=np.float64)
        ax_loss.plot(np.arange(1, len(loss) + 1), loss, lw=0.6, alpha=0.5, label="per step")
        per_epoch = len(loss) / max(len(history), 1)
        ax_loss.plot([per_epoch * h["epoch"] for h in history], [h["train_loss"] for h in history], "o-", ms=3,
                     label="epoch mean")
        ax_loss.set_yscale("log")
    ax_loss.set(title="training loss", xlabel="optimiser step", ylabel="loss")
    epochs = [h["epoch"] for h in history]
    for ax, key, base, unit in ((ax_trans, "val_trans_mm", "mean_motion_trans_mm", "mm"),
                                (ax_rot, "val_rot_deg", "mean_motion_rot_deg", "deg")):
        ax.plot(epochs, [h[key] for h in history], "o-", ms=3, label="policy (sampled)")
        ax.plot(epochs, [h[base] for h in history], "k--", lw=1, label="mean motion")
        ax.set(title=f"validation RPE over k steps ({unit})", xlabel="epoch", ylabel=unit)
    if history:
        best = min(history, key=lambda h: h["val_trans_mm"])
        ax_trans.axvline(best["epoch"], color="tab:green", lw=1, ls=":", label=f"best.pt (epoch {best['epoch']})")
    for ax in (ax_loss, ax_trans, ax_rot):
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def validation_windows_figure(img_t: np.ndarray, img_tk: np.ndarray, pred6d: np.ndarray, true6d: np.ndarray) -> Any:
    """A figure with one row per window: I_t, I_{t+k}, and the camera position over the k steps (in the frame of
    the camera at t, mm) of the prediction (dashed) and the truth (solid)."""
    plt = pyplot()
    n = len(img_t)
    fig, axes = plt.subplots(n, 3, figsize=(9, 2.6 * n), squeeze=False)
    for i in range(n):
        axes[i, 0].imshow(img_t[i])
        axes[i, 1].imshow(img_tk[i])
        for ax, label in ((axes[i, 0], "I_t"), (axes[i, 1], "I_t+k")):
            ax.set_title(label, fontsize=8)
            ax.axis("off")
        ax = axes[i, 2]
        for steps, style in ((true6d[i], "-"), (pred6d[i], "--")):
            p = poses_from_steps(np.eye(4), pose6d_to_matrix(np.asarray(steps, np.float64)))[:, :3, 3]
            for a, colour in enumerate(("tab:red", "tab:green", "tab:blue")):
                ax.plot(p[:, a], style, color=colour, label=f"{'xyz'[a]} {'true' if style == '-' else 'pred'}")
        ax.set(xlabel="step", ylabel="position (mm)")
        ax.tick_params(labelsize=7)
        if i == 0:
            ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    return fig
