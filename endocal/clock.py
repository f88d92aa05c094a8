"""Per-sequence clock check: a sequence's own tracker-to-video offset, re-estimated from its video.

Clock model (DESIGN.md): tracker time = capture time + offset. The calibration recording fixes one offset, but the
tracker and capture clocks drift over a session and a restarted capture card changes it, so ``endo build-dataset``
re-estimates it per sequence, as the calibration's sync does (``endocal.sync``): camera rotation measured in the
images against the tracker's, cross-correlated over candidate offsets. Without a board, the camera's rotation
between two frames comes from tracked features:

1. frame pairs about 0.1 s apart (so the rotation stands out of the tracking noise), end to end, at most
   ``max_pairs`` of them spread over the sequence, on the build's small undistorted images (ideal pinhole ``K``,
   FOV mask): Shi-Tomasi corners tracked by pyramidal Lucas-Kanade, kept when the backward track returns within
   0.5 px, turned into unit rays;
2. the rotation that best maps one frame's rays onto the other's (orthogonal Procrustes, ``geometry.
   nearest_rotation``, twice refitted without rays beyond 3 median residuals) as a rotation vector in the camera
   frame. Near walls, sideways translation moves the image like a rotation, so this *apparent* rotation is the
   true one plus a term linear in the translation (``t / depth``);
3. the tracker gives, through the hand-eye ``T_marker_camera``, the camera's true rotation vector and translation
   between the same two instants at any candidate offset; the apparent rotation is regressed on both (with an
   intercept, least squares, 3 outputs on 7 regressors) and the offset is the one that explains most variance
   (R^2 maximised on a 4 ms, then a 1 ms grid, refined by a parabola): a vector form of ``sync.coarse_offset``'s
   correlation of rotation speeds, with the translation term absorbing the near-wall parallax;
4. its uncertainty is the jackknife standard error over 5 contiguous blocks of pairs (Efron & Stein 1981), which
   unlike a least-squares covariance counts the slowly varying misfit of the regression.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass

import numpy as np

from endocal import geometry
from endocal.sync import PoseInterpolator, peak_lag
from endocal.tracking.stream import PoseStream

JACKKNIFE_BLOCKS = 5


@dataclass(frozen=True)
class ClockEstimate:
    """One sequence's offset from its own video: ``offset_s`` (tracker = capture + offset), its jackknife
    ``std_s``, the frame ``pairs`` used and the variance explained at the optimum (``r2``)."""

    offset_s: float
    std_s: float
    pairs: int
    r2: float


def pair_indices(n_frames: int, pair_step: int, max_pairs: int) -> np.ndarray:
    """First frames (M,) of the pairs ``(i, i + pair_step)``: every ``pair_step``-th frame (overlapping pairs
    repeat the same motion: on simulated sequences they did not improve the offset), at most ``max_pairs``."""
    count = n_frames - pair_step
    if count <= 0:
        return np.zeros(0, np.int64)
    wanted = min(-(-count // pair_step), max_pairs)
    return np.unique(np.linspace(0, count - 1, wanted).round().astype(np.int64))


def apparent_rotation(grey_a: np.ndarray, grey_b: np.ndarray, K: np.ndarray, mask: np.ndarray,
                      max_corners: int = 120) -> np.ndarray:
    """Rotation vector (3,) of the camera frame of ``grey_b`` relative to ``grey_a``'s (``R_b_a``: rays of a to
    rays of b) from tracked features (module docstring, steps 1-2); NaN with fewer than 8 good tracks."""
    import cv2

    nothing = np.full(3, np.nan)
    p0 = cv2.goodFeaturesToTrack(grey_a, max_corners, 0.01, 4, mask=mask.astype(np.uint8))
    if p0 is None or len(p0) < 8:
        return nothing
    lk = {"winSize": (11, 11), "maxLevel": 2}
    p1, ok1, _ = cv2.calcOpticalFlowPyrLK(grey_a, grey_b, p0, None, **lk)
    back, ok2, _ = cv2.calcOpticalFlowPyrLK(grey_b, grey_a, p1, None, **lk)
    good = (ok1.ravel() == 1) & (ok2.ravel() == 1) & (np.linalg.norm(back - p0, axis=2).ravel() < 0.5)
    if np.count_nonzero(good) < 8:
        return nothing
    rays = []
    for p in (p0[good], p1[good]):
        xy = cv2.undistortPoints(p, K, None).reshape(-1, 2)
        r = np.concatenate([xy, np.ones((len(xy), 1))], 1)
        rays.append(r / np.linalg.norm(r, axis=1, keepdims=True))
    a, b = rays
    keep = np.ones(len(a), bool)
    for _ in range(3):
        R_b_a = geometry.nearest_rotation(b[keep].T @ a[keep])
        residual = np.linalg.norm(b - a @ R_b_a.T, axis=1)
        keep = residual <= max(3.0 * float(np.median(residual)), 1e-6)
        if np.count_nonzero(keep) < 8:
            return nothing
    return geometry.matrix_to_rotvec(R_b_a)


def _tracker_motion(stream: PoseStream, T_marker_camera: np.ndarray, grid: np.ndarray, pair_dt: float,
                    max_gap_s: float) -> np.ndarray:
    """(G, 6) camera rotation vector and translation (mm) from ``grid - pair_dt/2`` to ``grid + pair_dt/2``
    (tracker clock) in the later camera frame, from the tracker and the hand-eye; NaN where not tracked."""
    interpolator = PoseInterpolator(stream, max_gap_s)
    T_a, ok_a = interpolator(grid - 0.5 * pair_dt)
    T_b, ok_b = interpolator(grid + 0.5 * pair_dt)
    motion = np.full((grid.size, 6), np.nan)
    both = ok_a & ok_b
    T_b_a = geometry.relative(T_b[both] @ T_marker_camera, T_a[both] @ T_marker_camera)
    motion[both] = np.concatenate([geometry.matrix_to_rotvec(T_b_a[:, :3, :3]), T_b_a[:, :3, 3]], 1)
    return motion


def _explained(t_pairs: np.ndarray, rotvec: np.ndarray, grid: np.ndarray, motion: np.ndarray,
               lags: np.ndarray) -> np.ndarray:
    """R^2 of the apparent rotations regressed on the tracker's motion at each lag (NaN: too little overlap).

    All lags at once: per lag, the normal equations of the pairs whose tracker motion is known (weights 0/1).
    """
    times = t_pairs[None, :] + lags[:, None]
    X = np.stack([np.interp(times, grid, motion[:, k], left=np.nan, right=np.nan) for k in range(6)], -1)
    w = np.isfinite(X).all(axis=-1).astype(np.float64)  # (L, P)
    design = np.concatenate([np.nan_to_num(X), np.ones(X.shape[:-1] + (1,))], -1) * w[..., None]
    count = w.sum(axis=1)
    normal = np.einsum("lpi,lpj->lij", design, design) + 1e-12 * np.eye(7)
    beta = np.linalg.solve(normal, np.einsum("lpi,pj->lij", design, rotvec))
    residual = (rotvec[None] - np.einsum("lpi,lij->lpj", design, beta)) * w[..., None]
    mean = np.einsum("lp,pj->lj", w, rotvec) / np.maximum(count, 1)[:, None]
    total = np.einsum("lp,lpj->l", w, (rotvec[None] - mean[:, None]) ** 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        r2 = 1.0 - np.sum(residual**2, axis=(1, 2)) / total
    r2[(count < max(20, t_pairs.size // 3)) | ~(total > 0)] = np.nan
    return r2


def estimate_offset(t_first: np.ndarray, t_second: np.ndarray, rotvec: np.ndarray, stream: PoseStream,
                    T_marker_camera: np.ndarray, offset0_s: float, search_s: float = 0.5, step_s: float = 0.001,
                    max_gap_s: float = 0.05, min_rotation_deg: float = 0.2) -> ClockEstimate | None:
    """A sequence's clock offset from apparent rotations ``rotvec`` (M, 3) between frames at capture times
    ``t_first`` and ``t_second`` (M,), searched over ``offset0_s +- search_s`` (module docstring, steps 3-4).

    None when the camera hardly turned (apparent rotations' spread below ``min_rotation_deg`` per pair), fewer
    than 30 pairs were measured, or the tracker does not overlap the video.
    """
    finite = np.isfinite(rotvec).all(axis=1)
    if np.count_nonzero(finite) < 30 or np.degrees(np.std(rotvec[finite], axis=0).max()) < min_rotation_deg:
        return None
    t_ref = float(t_first[0])
    t_pairs = 0.5 * (t_first + t_second)[finite] - t_ref
    pair_dt = float(np.median((t_second - t_first)[finite]))
    rotvec = rotvec[finite]
    # Epoch times carry ~0.2 us of float64 resolution; the regression works on times relative to the sequence.
    rebased = dataclasses.replace(stream, times=stream.times - t_ref)
    grid = np.arange(t_pairs[0] + offset0_s - search_s - step_s, t_pairs[-1] + offset0_s + search_s + step_s, step_s)
    motion = _tracker_motion(rebased, T_marker_camera, grid, pair_dt, max_gap_s)
    # A 4 ms grid over the search range, then 1 ms steps around its best lag.
    coarse = offset0_s + np.arange(-search_s, search_s + 1e-9, 4 * step_s)
    start = peak_lag(coarse, _explained(t_pairs, rotvec, grid, motion, coarse))
    if start is None:
        return None
    fine = start + np.arange(-10 * step_s, 10 * step_s + 1e-9, step_s)
    r2 = _explained(t_pairs, rotvec, grid, motion, fine)
    offset = peak_lag(fine, r2)
    if offset is None:
        return None
    # Leave-one-block-out offsets, searched within 0.1 s of the full-data optimum in 2 ms steps.
    near = offset + np.arange(-0.1, 0.1 + 1e-9, 2 * step_s)
    partial = []
    for block in np.array_split(np.arange(t_pairs.size), JACKKNIFE_BLOCKS):
        keep = np.ones(t_pairs.size, bool)
        keep[block] = False
        lag = peak_lag(near, _explained(t_pairs[keep], rotvec[keep], grid, motion, near))
        if lag is not None:
            partial.append(lag)
    n = len(partial)
    std = float(np.sqrt((n - 1) / n * np.sum((np.array(partial) - np.mean(partial)) ** 2))) if n > 1 else np.nan
    return ClockEstimate(offset, std, int(t_pairs.size), float(np.nanmax(r2)))


def shard_rotations(shard_path: str | os.PathLike, K: np.ndarray, pair_s: float = 0.1, max_pairs: int = 600,
                    rim_px: int = 8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Capture times of both frames (M,), (M,) and apparent rotations (M, 3) of frame pairs about ``pair_s``
    apart in a built shard (its undistorted S x S images, pinhole ``K``; features kept ``rim_px`` inside the FOV
    mask, whose static rim would pull every rotation towards zero)."""
    import cv2
    import h5py

    with h5py.File(shard_path, "r") as f:
        times = f["time"][:]
        mask = f["mask"][:]
        step = max(1, int(round(pair_s / float(np.median(np.diff(times)))))) if times.size > 1 else 1
        first = pair_indices(times.size, step, max_pairs)
        needed = set(np.concatenate([first, first + step]).tolist())
        grey = {}
        # Contiguous blocks: h5py reads a slice ~10x faster than a list of frame indices.
        for start in range(0, times.size, 256):
            block = f["images"][start:start + 256]
            grey.update({start + k: cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for k, im in enumerate(block)
                         if start + k in needed})
    inner = cv2.erode(mask.astype(np.uint8), np.ones((2 * rim_px + 1, 2 * rim_px + 1), np.uint8)) > 0
    # Small images: OpenCV's thread pool costs more than it saves, and on a loaded machine much more.
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        rotvec = np.array([apparent_rotation(grey[i], grey[i + step], K, inner) for i in first.tolist()])
    finally:
        cv2.setNumThreads(threads)
    rotvec = rotvec.reshape(-1, 3)
    return times[first], times[first + step], rotvec


def check_sequence_clock(shard_path: str | os.PathLike, stream: PoseStream, T_marker_camera: np.ndarray,
                         K: np.ndarray, offset0_s: float, max_gap_s: float = 0.05) -> ClockEstimate | None:
    """A built sequence's own clock offset from its shard's images and its tracker ``stream`` (see the module
    docstring), searched within 0.5 s of ``offset0_s``; None when its video cannot tell (too little rotation)."""
    t_first, t_second, rotvec = shard_rotations(shard_path, K)
    if t_first.size == 0:
        return None
    return estimate_offset(t_first, t_second, rotvec, stream, T_marker_camera, offset0_s, max_gap_s=max_gap_s)
