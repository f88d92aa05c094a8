"""The picture of ``endo calib intrinsics`` (camera_report.png): how well, and where, the lens model was fitted.

Per-view RMS (dropped views in red); every used corner with its reprojection residual as an arrow (scaled so the
largest is visible, colour = length in px), which shows a systematic pattern (a wrong model, a bent board) at a
glance; and the coverage of the field of view: the share of FOV cells that hold a corner, since a model fitted on
the centre alone extrapolates badly at the rim, where the distortion is largest.
"""

from __future__ import annotations

import os

import numpy as np

from endocal.intrinsics import RecordingCalibration, view_residuals
from endocal.plots import pyplot, save_figure

COVERAGE_CELLS = 16  # cells across the image for the coverage map


def used_corners(result: RecordingCalibration, object_points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every corner of the views kept by the calibration (M, 2) px and its reprojection residual (M, 2) px, for a
    board whose corners are ``object_points`` (K, 3) mm."""
    camera, report = result.camera, result.report
    by_id = {str(result.detections[k].name or result.detections[k].index): result.detections[k]
             for k in result.selected}
    points, residuals = [], []
    for view, T_camera_board in zip(report.views, report.T_camera_board, strict=False):
        det = by_id.get(str(view))
        if det is None:
            continue
        corners = np.asarray(det.corners, dtype=np.float64).reshape(-1, 2)
        points.append(corners)
        # A ChArUco view holds only the corners it saw (ids into the board's points).
        residuals.append(view_residuals(camera, T_camera_board, object_points[det.corner_ids], corners))
    if not points:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.concatenate(points), np.concatenate(residuals)


def coverage_grid(points: np.ndarray, image_size: tuple[int, int], fov: tuple[float, float, float] | None,
                  cells: int = COVERAGE_CELLS) -> tuple[np.ndarray, np.ndarray, float]:
    """Corner counts per cell (cells x cells over the image), the mask of cells whose centre lies in the FOV circle
    (all cells without one), and the share (%) of those cells that hold at least one corner."""
    w, h = image_size
    counts, _, _ = np.histogram2d(points[:, 1], points[:, 0], bins=cells, range=[[0, h], [0, w]]) if len(points) \
        else (np.zeros((cells, cells)), None, None)
    cy, cx = np.meshgrid((np.arange(cells) + 0.5) * h / cells, (np.arange(cells) + 0.5) * w / cells, indexing="ij")
    inside = np.ones((cells, cells), bool) if fov is None else np.hypot(cx - fov[0], cy - fov[1]) <= fov[2]
    share = 100.0 * float(np.count_nonzero((counts > 0) & inside)) / max(int(inside.sum()), 1)
    return counts, inside, share


def plot_intrinsics(path: str | os.PathLike, result: RecordingCalibration, object_points: np.ndarray) -> None:
    """Write camera_report.png (see the module docstring) for a board with corners ``object_points`` (K, 3)."""
    plt = pyplot()
    camera, report = result.camera, result.report
    fig, (ax_err, ax_res, ax_cov) = plt.subplots(1, 3, figsize=(17, 5.2))
    labels = [str(v) for v in report.views] + [str(d["view"]) for d in report.dropped]
    values = list(report.per_view_rms_px) + [d["rms_px"] for d in report.dropped]
    colours = ["tab:blue"] * len(report.views) + ["tab:red"] * len(report.dropped)
    ax_err.bar(range(len(values)), values, color=colours)
    ax_err.axhline(report.rms_px, color="k", lw=1, ls="--", label=f"overall {report.rms_px:.3f} px")
    ax_err.set_xticks(range(len(values)), labels, rotation=90, fontsize=6)
    ax_err.set(ylabel="view RMS (px)", xlabel="view (frame)",
               title=f"{camera.model}: {len(report.views)} views used, {len(report.dropped)} dropped (red)")
    ax_err.legend()

    points, residuals = used_corners(result, object_points)
    fov = None if camera.fov is None else (camera.fov.cx, camera.fov.cy, camera.fov.radius)
    length = np.linalg.norm(residuals, axis=1) if len(residuals) else np.zeros(0)
    typical = max(float(np.percentile(length, 99)) if length.size else 1.0, 1e-9)
    scale = 0.06 * max(camera.width, camera.height) / typical
    if len(points):
        # Colours span the 99th percentile, so one stray corner does not make every other arrow the same colour.
        arrows = ax_res.quiver(points[:, 0], points[:, 1], scale * residuals[:, 0], scale * residuals[:, 1], length,
                               angles="xy", scale_units="xy", scale=1, cmap="viridis", width=0.003, clim=(0, typical))
        fig.colorbar(arrows, ax=ax_res, label="residual (px)")
    ax_res.set_title(f"corner residuals (arrows x{scale:.0f}), {len(points)} corners")

    counts, inside, share = coverage_grid(points, (camera.width, camera.height), fov)
    shown = np.where(inside, counts, np.nan)
    image = ax_cov.imshow(shown, extent=(0, camera.width, camera.height, 0), cmap="magma", interpolation="nearest")
    fig.colorbar(image, ax=ax_cov, label="corners per cell")
    ax_cov.set_title(f"FOV coverage: corners in {share:.0f}% of {int(inside.sum())} cells")
    for ax in (ax_res, ax_cov):
        if fov is not None:
            ax.add_patch(plt.Circle(fov[:2], fov[2], fill=False, color="tab:red", lw=1.2, label="FOV circle"))
        ax.set_xlim(0, camera.width)
        ax.set_ylim(camera.height, 0)
        ax.set_aspect("equal")
        ax.set(xlabel="x (px)", ylabel="y (px)")
    fig.tight_layout()
    save_figure(fig, path, dpi=100)
