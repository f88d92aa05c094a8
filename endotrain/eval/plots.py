"""Pictures of ``endo eval`` beyond the summary plots: where in time, under which conditions and along which path each
method fails.

- ``errors_over_time.png``: per sequence, each method's window translation error at the window's start frame, with
  the stretches of tracked frames that SfM (or an external trajectory) did not register shaded, untracked frames
  in grey.
- ``errors_vs_scores.png``: window error against the texture score of I_t and the illumination change (the data of
  windows.csv), with the global bottom / top 25% bin edges.
- ``tracker_validity.png``: per sequence a timeline of tracked frames and of the frames each trajectory method
  (SfM, external) registered.
- ``trajectory3d_<seq>.png``: truth and every method's camera positions in 3-D, from two viewpoints.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from endocal.plots import pyplot, save_figure
from endotrain.eval.evaluate import EvaluationResult, MethodResult
from endotrain.eval.metrics import runs


def tracked(result: EvaluationResult, seq: str) -> np.ndarray:
    """Frames of ``seq`` with a tracker pose (the shard's valid frames)."""
    return np.isfinite(result.truth[seq][:, 0, 3])


def registered(method: MethodResult, seq: str, n: int) -> np.ndarray:
    """Frames of ``seq`` for which a trajectory method has a pose (all False when it has none)."""
    est = method.trajectory.get(seq)
    return np.zeros(n, bool) if est is None else np.isfinite(est[:, 0, 3])


def _shade(ax: Any, mask: np.ndarray, colour: str, alpha: float, label: str) -> None:
    for i, (a, b) in enumerate(runs(mask)):
        ax.axvspan(a - 0.5, b - 0.5, color=colour, alpha=alpha, lw=0, label=label if i == 0 else None)


def _broken(starts: np.ndarray, values: np.ndarray, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """``starts`` sorted with ``values``, a NaN between two windows further apart than ``stride`` (so a line
    plot does not bridge a stretch without windows)."""
    order = np.argsort(starts)
    x, y = starts[order].astype(np.float64), values[order]
    gaps = np.flatnonzero(np.diff(x) > stride) + 1
    return np.insert(x, gaps, np.nan), np.insert(y, gaps, np.nan)


def plot_errors_over_time(result: EvaluationResult, path: str | os.PathLike) -> None:
    """Window translation error over the frames of each sequence (see the module docstring)."""
    plt = pyplot()
    seqs = result.sequences
    fig, axes = plt.subplots(len(seqs), 1, figsize=(13, 2.6 * len(seqs) + 0.6), squeeze=False)
    trajectories = [m for m in result.methods if m.kind in ("sfm", "trajectory")]
    for ax, seq in zip(axes[:, 0], seqs, strict=True):
        ok = tracked(result, seq)
        _shade(ax, ~ok, "0.6", 0.35, "untracked")
        for m in trajectories:
            _shade(ax, ok & ~registered(m, seq, len(ok)), "tab:red", 0.15, f"{m.name}: not registered")
        for m in result.methods:
            win = m.windows()
            sel = win["sequence"] == seq
            if sel.any():
                start, err = _broken(win["start"][sel], win["trans_mm"][sel], result.config.stride)
                ax.plot(start, err, ".-", ms=2, lw=0.8, label=m.name)
        ax.set_title(seq, fontsize=9, loc="left")
        ax.set(ylabel="trans. RPE (mm)", xlim=(-0.5, len(ok) - 0.5))
        ax.set_yscale("log")
    axes[-1, 0].set_xlabel(f"window start frame (w = {result.config.w})")
    axes[0, 0].legend(fontsize=7, ncol=3, loc="upper right")
    fig.tight_layout()
    save_figure(fig, path)


def plot_errors_vs_scores(result: EvaluationResult, path: str | os.PathLike) -> None:
    """Window translation error against the texture and the illumination-change score, one colour per method."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8), sharey=True)
    for ax, score, label in ((axes[0], "texture", "texture of I_t (mean Sobel magnitude)"),
                             (axes[1], "illum", "illumination change |b[t+w] - b[t]|")):
        for m in result.methods:
            err = m.windows()["trans_mm"]
            if len(err):
                ax.scatter(result.window_scores(m)[score], err, s=5, alpha=0.5, label=m.name)
        bins = result.bins[score]
        ax.axvline(bins.low_max, color="k", ls=":", lw=1, label="bottom / top 25% edges")
        ax.axvline(bins.high_min, color="k", ls=":", lw=1)
        ax.set(xlabel=label)
        ax.set_yscale("log")
    axes[0].set_ylabel("translation RPE (mm)")
    axes[0].legend(fontsize=7, markerscale=2)
    fig.suptitle(f"Window error against the image scores, split {result.config.split} (the data of windows.csv)",
                 fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def plot_tracker_validity(result: EvaluationResult, path: str | os.PathLike) -> None:
    """Per sequence: tracked frames, and the frames each trajectory / SfM method registered, as timelines."""
    plt = pyplot()
    rows_per = [("tracker", None)] + [(m.name, m) for m in result.methods if m.kind in ("sfm", "trajectory")]
    seqs = result.sequences
    fig, axes = plt.subplots(len(seqs), 1, figsize=(13, 0.45 * len(rows_per) * len(seqs) + 1.2), squeeze=False)
    for ax, seq in zip(axes[:, 0], seqs, strict=True):
        ok = tracked(result, seq)
        for y, (_, m) in enumerate(rows_per):
            have = ok if m is None else registered(m, seq, len(ok))
            colour = "tab:green" if m is None else "tab:blue"
            ax.broken_barh([(a - 0.5, b - a) for a, b in runs(have)], (y - 0.35, 0.7), color=colour)
            ax.broken_barh([(a - 0.5, b - a) for a, b in runs(~have)], (y - 0.35, 0.7), color="tab:red", alpha=0.5)
            share = 100.0 * np.count_nonzero(have & ok) / max(int(ok.sum()), 1) if m is not None else \
                100.0 * ok.mean()
            ax.text(len(ok) + 1, y, f"{share:.0f}%", va="center", fontsize=7)
        ax.set_yticks(range(len(rows_per)), [name for name, _ in rows_per], fontsize=7)
        ax.set(xlim=(-0.5, len(ok) * 1.06))
        ax.invert_yaxis()
        ax.set_title(f"{seq}: green tracked, blue registered, red missing (% of tracked frames)", fontsize=9,
                     loc="left")
    axes[-1, 0].set_xlabel("frame")
    fig.tight_layout()
    save_figure(fig, path)


def plot_trajectory_3d(result: EvaluationResult, sequence: str, path: str | os.PathLike) -> None:
    """Truth and each method's camera positions (anchored frame, mm) of one sequence in 3-D, from two viewpoints."""
    plt = pyplot()
    fig = plt.figure(figsize=(13, 6))
    truth = result.truth[sequence][:, :3, 3]
    for i, (elev, azim) in enumerate(((25, -60), (80, -90))):
        ax = fig.add_subplot(1, 2, i + 1, projection="3d")
        ax.plot(*truth.T, "k-", lw=2, label="truth")
        ax.scatter(*truth[np.isfinite(truth[:, 0])][:1].T, color="k", s=30, marker="o", label="first frame")
        for m in result.methods:
            est = m.trajectory.get(sequence)
            if est is None or not np.isfinite(est[:, 0, 3]).any() or m.kind == "sanity":
                continue
            p = est[:, :3, 3]
            ax.plot(*p.T, ".", ms=2, label=m.name)
        ax.view_init(elev=elev, azim=azim)
        ax.set(xlabel="x (mm)", ylabel="y (mm)", zlabel="z (mm)",
               title=f"{sequence}: elevation {elev}°, azimuth {azim}°")
        if i == 0:
            ax.legend(fontsize=7)
    fig.suptitle("Camera positions (window predictors: pose at t+w from the oracle state at t; trajectories after "
                 "Sim(3) alignment)", fontsize=9)
    fig.tight_layout()
    save_figure(fig, path)


def write_eval_plots(result: EvaluationResult, out: str | os.PathLike, sequence: str) -> list[Path]:
    """Write the four pictures of this module into the report folder ``out``; returns their paths."""
    out = Path(out)
    paths = [out / "errors_over_time.png", out / "errors_vs_scores.png", out / "tracker_validity.png",
             out / f"trajectory3d_{sequence}.png"]
    plot_errors_over_time(result, paths[0])
    plot_errors_vs_scores(result, paths[1])
    plot_tracker_validity(result, paths[2])
    plot_trajectory_3d(result, sequence, paths[3])
    return paths
