"""Report figures: the one way endo saves a matplotlib figure, and the calibration reports' PNGs."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from endocal.artifacts import atomic_path

if TYPE_CHECKING:
    from endocal.handeye import HandEyeResult
    from endocal.intrinsics import RecordingCalibration
    from endocal.sync import CoarseOffset


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend (files only, no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | os.PathLike, dpi: int = 100) -> Path:
    """Write ``fig`` as a PNG at ``path`` atomically (nothing half-written) and close it."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    pyplot().close(fig)
    return Path(path)


def plot_intrinsics_report(path: str | os.PathLike, result: RecordingCalibration) -> Path:
    """Per-view RMS bars (dropped views in red) and the image coverage of the used corners."""
    plt = pyplot()
    camera, report = result.camera, result.report
    fig, (ax_err, ax_cov) = plt.subplots(1, 2, figsize=(12, 4.5))
    labels = [str(v) for v in report.views] + [str(d["view"]) for d in report.dropped]
    values = list(report.per_view_rms_px) + [d["rms_px"] for d in report.dropped]
    colours = ["tab:blue"] * len(report.views) + ["tab:red"] * len(report.dropped)
    ax_err.bar(range(len(values)), values, color=colours)
    ax_err.axhline(report.rms_px, color="k", lw=1, ls="--", label=f"overall {report.rms_px:.3f} px")
    ax_err.set_xticks(range(len(values)), labels, rotation=90, fontsize=6)
    ax_err.set_ylabel("view RMS (px)")
    ax_err.set_title(f"{camera.model}: {len(report.views)} views used, {len(report.dropped)} dropped (red)")
    ax_err.legend()
    used = {str(v) for v in report.views}
    for k in result.selected:
        det = result.detections[k]
        if str(det.name or det.index) in used:
            ax_cov.plot(det.corners[:, 0], det.corners[:, 1], ".", ms=2)
    if camera.fov is not None:
        ax_cov.add_patch(plt.Circle((camera.fov.cx, camera.fov.cy), camera.fov.radius, fill=False, color="k"))
    ax_cov.set_xlim(0, camera.width)
    ax_cov.set_ylim(camera.height, 0)
    ax_cov.set_aspect("equal")
    cov = report.coverage
    ax_cov.set_title(f"corners cover {100 * cov['fov']:.0f} % of the FOV, {100 * cov['rim']:.0f} % of its rim"
                     if cov else "corner coverage of the image")
    fig.tight_layout()
    return save_figure(fig, path, dpi=100)


def plot_handeye_report(path: str | os.PathLike, result: HandEyeResult, coarse: CoarseOffset | None) -> Path:
    """Per-pair residuals (and reprojection RMS) plus the offset's correlation curve when there is one."""
    plt = pyplot()
    n_axes = 2 if coarse is None else 3
    fig, axes = plt.subplots(1, n_axes, figsize=(5 * n_axes, 3.6))
    res = result.residuals
    rot = np.asarray(res["rotation_deg"], dtype=float)
    trans = np.asarray(res["translation_mm"], dtype=float)
    axes[0].bar(np.arange(rot.size), rot, color="tab:blue")
    axes[0].set(title="rotation residual per pair", xlabel="pair", ylabel="deg")
    axes[1].bar(np.arange(trans.size), trans, color="tab:orange")
    axes[1].set(title="translation residual per pair", xlabel="pair", ylabel="mm")
    if coarse is not None:
        axes[2].plot(coarse.lags_s * 1e3, coarse.correlation, lw=1)
        axes[2].axvline(result.time_offset_s * 1e3, color="tab:red", ls="--",
                        label=f"refined {result.time_offset_s * 1e3:.1f} ms")
        axes[2].set(title="angular-speed correlation", xlabel="offset (ms)", ylabel="correlation")
        axes[2].legend()
    fig.tight_layout()
    return save_figure(fig, path, dpi=100)
