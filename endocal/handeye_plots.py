"""The picture of ``endo calib handeye`` (handeye.png): is the clock offset right, and which pairs were dropped?

Top row: the angular speed of the camera (board poses by PnP) and of the marker (tracker poses interpolated at
frame time + offset) over the recording, which coincide when the offset is right; the angular-speed correlation over
the whole search range, and zoomed on its peak with the coarse and the refined offset (+- 1 sigma). Bottom row: the
rotation and translation residual of every hand-eye pair, pairs flagged or outside the inliers in red, and the
reprojection error per frame after the joint refinement.
"""

from __future__ import annotations

import os

import numpy as np

from endocal.handeye import HandEyeResult
from endocal.plots import pyplot, save_figure
from endocal.sync import CoarseOffset


def _zoom_halfwidth_s(result: HandEyeResult, coarse: CoarseOffset) -> float:
    """Half-width (s) of the zoomed correlation: the peak's width at half height (at most 200 ms), at least
    5 sigma and 40 ms."""
    corr = np.nan_to_num(coarse.correlation, nan=-np.inf)
    k = int(np.argmax(corr))
    half = 0.5 * (corr[k] + float(np.nanmedian(coarse.correlation)))
    lo, hi = k, k
    while lo > 0 and corr[lo - 1] >= half:
        lo -= 1
    while hi < corr.size - 1 and corr[hi + 1] >= half:
        hi += 1
    width = float(coarse.lags_s[hi] - coarse.lags_s[lo])
    return max(0.04, 5 * (result.time_offset_std_s or 0.0), min(width, 0.2))


def _pair_panel(ax: object, values: np.ndarray, bad: np.ndarray, title: str, unit: str) -> None:
    x = np.arange(values.size)
    ax.bar(x[~bad], values[~bad], color="tab:blue", label="inlier")
    if bad.any():
        ax.bar(x[bad], values[bad], color="tab:red", label=f"flagged / outlier ({int(bad.sum())})")
    ax.set(title=title, xlabel="pair", ylabel=unit)
    ax.legend(fontsize=7)


def plot_handeye(path: str | os.PathLike, result: HandEyeResult, coarse: CoarseOffset | None = None) -> None:
    """Write handeye.png (see the module docstring); without ``coarse`` (pose-file mode) only the residual
    panels."""
    plt = pyplot()
    timing = coarse is not None
    signals = None if coarse is None else coarse.signals
    fig, axes = plt.subplots(2 if timing else 1, 3, figsize=(16, 8 if timing else 4), squeeze=False)
    if timing:
        ax = axes[0, 0]
        if signals is not None:
            ax.plot(signals.times_s, np.degrees(signals.tracker_unshifted), color="0.75", lw=0.8,
                    label="marker, no offset")
            ax.plot(signals.times_s, np.degrees(signals.camera), color="tab:blue", lw=1.2, label="camera (PnP)")
            ax.plot(signals.times_s, np.degrees(signals.tracker), color="tab:orange", lw=1.0, ls="--",
                    label=f"marker at {1e3 * signals.offset_s:+.1f} ms")
        ax.set(title="angular speed after the offset", xlabel="capture time (s)", ylabel="deg/s")
        ax.legend(fontsize=7)
        lags_ms = coarse.lags_s * 1e3
        for ax, zoom in ((axes[0, 1], False), (axes[0, 2], True)):
            ax.plot(lags_ms, coarse.correlation, lw=1, color="tab:blue")
            ax.axvline(coarse.offset_s * 1e3, color="0.4", ls=":", label=f"coarse {coarse.offset_s * 1e3:.1f} ms")
            ax.axvline(result.time_offset_s * 1e3, color="tab:red", ls="--",
                       label=f"refined {result.time_offset_s * 1e3:.2f} ms")
            ax.set(xlabel="offset (ms)", ylabel="correlation",
                   title="correlation, peak zoomed" if zoom else "angular-speed correlation, search range")
            if zoom:
                half = _zoom_halfwidth_s(result, coarse) * 1e3
                centre = result.time_offset_s * 1e3
                sel = np.abs(lags_ms - centre) <= half
                ax.set_xlim(centre - half, centre + half)
                if np.isfinite(coarse.correlation[sel]).any():
                    lo, hi = np.nanmin(coarse.correlation[sel]), np.nanmax(coarse.correlation[sel])
                    ax.set_ylim(lo - 0.05 * (hi - lo + 1e-9), hi + 0.05 * (hi - lo + 1e-9))
                if result.time_offset_std_s:
                    std_ms = result.time_offset_std_s * 1e3
                    ax.axvspan(centre - std_ms, centre + std_ms, color="tab:red", alpha=0.15, label="refined ± 1σ")
            ax.legend(fontsize=7)
    res = result.residuals
    rot = np.asarray(res["rotation_deg"], dtype=float)
    trans = np.asarray(res["translation_mm"], dtype=float)
    pairs = np.asarray(res.get("pairs", np.arange(rot.size)), dtype=int)
    flagged = {int(f["index"]) for f in result.flagged if "index" in f}
    bad = np.array([p in flagged or p not in set(result.inliers) for p in pairs], dtype=bool)
    row = axes[-1]
    _pair_panel(row[0], rot, bad, "rotation residual per pair", "deg")
    _pair_panel(row[1], trans, bad, "translation residual per pair", "mm")
    reprojection = res.get("reprojection_px")
    if reprojection is not None:
        row[2].plot(np.asarray(res.get("reprojection_frames", np.arange(len(reprojection)))), reprojection, ".",
                    ms=3)
        row[2].set(title="reprojection after joint refinement", xlabel="detection", ylabel="RMS (px)")
    else:
        row[2].axis("off")
    fig.suptitle(f"hand-eye ({result.method}); red: pairs flagged or left out of the inliers", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=100)
