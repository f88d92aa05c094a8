"""Per-sequence clock check: a sequence's own tracker-to-video offset, re-estimated from its video.

Clock model (docs/design.md): tracker time = capture time + offset. The calibration recording fixes one offset, but the
tracker and capture clocks drift over a session and a restarted capture card changes it, so ``endo build-dataset``
re-estimates it per sequence. For a candidate offset ``d`` everything else is known: the tracker and the hand-eye
``T_marker_camera`` give the camera's exact relative pose ``T_b_a`` (rotation ``R``, translation ``t`` in mm)
between any two frames, hence the essential matrix ``E(d) = [t]x R`` (Hartley & Zisserman 2004, eq. 9.12), which
features tracked between the two frames must satisfy. The offset is the one whose epipolar geometry the images
agree with best:

1. frame pairs ``(i, i + s)`` for every ``every``-th first frame and a few steps ``s`` (0.13 to 0.5 s: the longer
   the step, the more a wrong offset changes the relative pose, about ``d`` times the change of the camera's
   velocity across the pair, while tracking errors grow little), on the build's small undistorted images (ideal
   pinhole ``K``, FOV mask eroded so that the static rim is not tracked): Shi-Tomasi corners tracked by pyramidal
   Lucas-Kanade, kept when the backward track returns within 0.5 px, as normalised image points;
2. per track its Sampson distance (H&Z eq. 11.9, in pixels) to the epipolar geometry of ``E(d)``, summed over the
   tracks of all pairs with Huber's loss (1 px), which keeps moving glints, occlusion edges and lens film from
   steering the offset; camera poses come from the tracker, smoothed once more (``SMOOTH_S``), interpolated once
   on a 1 ms grid;
3. the sum is minimised over ``d`` on a 4 ms grid over the search range (a third of the pairs, at most 40 tracks
   each; where its least cost lies at an end of the range, once more over ``WIDE_SEARCH_S``: a restarted capture can
   move the clock by more), then with all tracks on a 2 ms grid within 80 ms of its best, and refined by the parabola
   through the minimum and its neighbours (``sync.peak_lag``);
4. its uncertainty is the standard error of the mean of 8 independent estimates, one per contiguous block of
   pairs (each the optimum of that block alone, within 0.25 s, 8 ms grid): "batch means". Where the tracker's
   noise sets the error (slow motion), the whole cost's valley is sharp around a wrong optimum, so its curvature,
   or a jackknife that leaves one block out of it, would report a fraction of the error.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass

import numpy as np

from endocal import geometry
from endocal.pools import opencv_single_threaded
from endocal.sync import PoseInterpolator, peak_lag, rebased, smooth_stream
from endocal.tracking.stream import PoseStream

BLOCKS = 8
MIN_PAIRS = 40  # pairs covered by the tracker (a third of them in the coarse search, over all its lags)
HUBER_PX = 1.0
PAIR_STEPS_S = (0.13, 0.27, 0.5)
GRID_STEP_S = 0.001
SMOOTH_S = 0.05  # on top of the build's 30 ms: about 60 ms in all
WIDE_SEARCH_S = 1.5
# Raised with every change to what the check returns for the same inputs: a rerun of build-dataset reuses a kept
# shard's check only when it was made by this version of it.
CHECK_VERSION = 1
# Why a sequence has no estimate (``ClockUnmeasured.reason``).
FEW_PAIRS = "few pairs"  # too few frame pairs tracked, or covered by the tracker
STILL = "still"  # the image hardly moved
AT_EDGE = "at search edge"  # the least cost at an end of +-WIDE_SEARCH_S: far off, or the video cannot tell


@dataclass(frozen=True)
class ClockEstimate:
    """One sequence's offset from its own video: ``offset_s`` (tracker = capture + offset), its standard error
    ``std_s``, the frame ``pairs`` used and the median Sampson distance (px) of their tracks at the optimum."""

    offset_s: float
    std_s: float
    pairs: int
    residual_px: float


@dataclass(frozen=True)
class ClockUnmeasured:
    """A sequence whose video gave no offset, and why: ``FEW_PAIRS``, ``STILL`` or ``AT_EDGE``."""

    reason: str


@dataclass(frozen=True)
class PairTracks:
    """Features tracked between frame pairs: frame indices ``first``, ``second`` (M,) and the normalised image
    points ``x_a``, ``x_b`` (M, N, 3) (``K^-1 [u, v, 1]``, zero-padded) with ``used`` (M, N) marking real ones."""

    first: np.ndarray
    second: np.ndarray
    x_a: np.ndarray
    x_b: np.ndarray
    used: np.ndarray


def track_pairs(grey: list[np.ndarray], K: np.ndarray, mask: np.ndarray, steps: tuple[int, ...], every: int = 2,
                max_corners: int = 60, min_tracks: int = 8) -> PairTracks:
    """KLT tracks (module docstring, step 1) from every ``every``-th frame of ``grey`` to ``steps`` frames later;
    pairs with fewer than ``min_tracks`` good tracks are left out."""
    import cv2

    lk = {"winSize": (11, 11), "maxLevel": 2}
    K_inv = np.linalg.inv(K)
    found: list[tuple[int, int, np.ndarray, np.ndarray]] = []
    for i in range(0, len(grey), every):
        p0 = cv2.goodFeaturesToTrack(grey[i], max_corners, 0.01, 4, mask=mask.astype(np.uint8))
        if p0 is None or len(p0) < min_tracks:
            continue
        for j in (i + s for s in steps if i + s < len(grey)):
            p1, ok1, _ = cv2.calcOpticalFlowPyrLK(grey[i], grey[j], p0, None, **lk)
            back, ok2, _ = cv2.calcOpticalFlowPyrLK(grey[j], grey[i], p1, None, **lk)
            end = np.round(p1.reshape(-1, 2)).astype(np.int64)
            inside = (end >= 0).all(1) & (end[:, 0] < mask.shape[1]) & (end[:, 1] < mask.shape[0])
            inside[inside] = mask[end[inside, 1], end[inside, 0]]
            good = ((ok1.ravel() == 1) & (ok2.ravel() == 1) & inside
                    & (np.linalg.norm(back - p0, axis=2).ravel() < 0.5))
            if np.count_nonzero(good) >= min_tracks:
                found.append((i, j, p0.reshape(-1, 2)[good], p1.reshape(-1, 2)[good]))
    width = max((len(a) for _, _, a, _ in found), default=0)
    x_a, x_b = np.zeros((2, len(found), width, 3))
    used = np.zeros((len(found), width), bool)
    for k, (_, _, a, b) in enumerate(found):
        x_a[k, :len(a)] = np.c_[a, np.ones(len(a))] @ K_inv.T
        x_b[k, :len(b)] = np.c_[b, np.ones(len(b))] @ K_inv.T
        used[k, :len(a)] = True
    first = np.array([f[0] for f in found], np.int64)
    return PairTracks(first, np.array([f[1] for f in found], np.int64), x_a, x_b, used)


def sampson_px(E: np.ndarray, x_a: np.ndarray, x_b: np.ndarray, focal_px: float) -> np.ndarray:
    """Sampson distances (..., P, N) in pixels of point pairs ``x_a``, ``x_b`` (P, N, 3) (normalised, z = 1) to
    essential matrices ``E`` (..., P, 3, 3) (H&Z eq. 11.9; ``focal_px`` turns normalised units into pixels);
    NaN where ``E`` is NaN or zero."""
    # Batched 3x3 products as matmul on (P, 3, N) point stacks: several times faster than einsum here.
    E_xa = E @ np.swapaxes(x_a, -1, -2)
    Et_xb = np.swapaxes(E, -1, -2) @ np.swapaxes(x_b, -1, -2)
    algebraic = np.sum(np.swapaxes(x_b, -1, -2) * E_xa, axis=-2)
    gradient = E_xa[..., 0, :] ** 2 + E_xa[..., 1, :] ** 2 + Et_xb[..., 0, :] ** 2 + Et_xb[..., 1, :] ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        return focal_px * np.abs(algebraic) / np.sqrt(gradient)


def _skew(t: np.ndarray) -> np.ndarray:
    """Cross-product matrices (..., 3, 3) of vectors (..., 3)."""
    zero = np.zeros(t.shape[:-1])
    return np.stack([np.stack([zero, -t[..., 2], t[..., 1]], -1), np.stack([t[..., 2], zero, -t[..., 0]], -1),
                     np.stack([-t[..., 1], t[..., 0], zero], -1)], -2)


@dataclass(frozen=True)
class _PoseTable:
    """``T_tracker_camera`` (G, 4, 4) on an even grid of tracker times ``start + k * step`` (NaN: not tracked),
    looked up by linear interpolation of neighbouring entries (1 ms apart: the error is far below tracker noise)."""

    start: float
    step: float
    T: np.ndarray

    def __call__(self, times: np.ndarray) -> np.ndarray:
        u = (times - self.start) / self.step
        k = np.clip(np.floor(u).astype(np.int64), 0, len(self.T) - 2)
        w = (u - k)[..., None, None]
        out = (1.0 - w) * self.T[k] + w * self.T[k + 1]
        out[(u < 0) | (u > len(self.T) - 1)] = np.nan
        return out


def _pose_table(stream: PoseStream, T_marker_camera: np.ndarray, start: float, end: float, max_gap_s: float,
                chunk: int = 65536) -> _PoseTable:
    # In chunks of the grid: the interpolator's temporaries over a whole hour-long sequence (3.6 M entries) took
    # 1 GB beside the table's 440 MB.
    grid = np.arange(start, end + GRID_STEP_S, GRID_STEP_S)
    interpolate = PoseInterpolator(stream, max_gap_s)
    T_tracker_camera = np.empty((grid.size, 4, 4))
    for first in range(0, grid.size, chunk):
        T_tracker_marker, ok = interpolate(grid[first:first + chunk])
        block = T_tracker_camera[first:first + chunk]
        np.matmul(T_tracker_marker, T_marker_camera, out=block)
        block[~ok] = np.nan
    return _PoseTable(float(grid[0]), GRID_STEP_S, T_tracker_camera)


def epipolar_cost(tracks: PairTracks, t_first: np.ndarray, t_second: np.ndarray, poses: _PoseTable,
                  lags: np.ndarray, focal_px: float, chunk: int = 16) -> np.ndarray:
    """(L, P) Huber cost (``HUBER_PX``) of each pair's Sampson distances at each lag (module docstring, step 2);
    NaN where the tracker does not cover the pair at that lag."""
    cost = np.full((lags.size, tracks.first.size), np.nan)
    for start in range(0, lags.size, chunk):
        lag = lags[start:start + chunk, None]
        T_b_a = geometry.relative(poses(t_second[None] + lag), poses(t_first[None] + lag))
        E = _skew(T_b_a[..., :3, 3]) @ T_b_a[..., :3, :3]
        r = sampson_px(E, tracks.x_a, tracks.x_b, focal_px)
        r = np.where(tracks.used, np.nan_to_num(r, nan=0.0, posinf=0.0), 0.0)
        huber = np.where(r <= HUBER_PX, 0.5 * r**2, HUBER_PX * (r - 0.5 * HUBER_PX))
        block = huber.sum(axis=-1)
        block[~np.isfinite(T_b_a).all(axis=(-1, -2))] = np.nan
        cost[start:start + chunk] = block
    return cost


def _best_lag(lags: np.ndarray, cost: np.ndarray) -> float | None:
    """The lag of the least total cost over the pairs measured at every lag (parabola-refined); None at the ends."""
    full = np.isfinite(cost).all(axis=0)
    if np.count_nonzero(full) == 0:
        return None
    total = cost[:, full].sum(axis=1)
    k = int(np.argmin(total))
    return None if k in (0, lags.size - 1) else peak_lag(lags, -total)


def _block_std(lags: np.ndarray, cost: np.ndarray) -> float:
    """Standard error of the optimum (module docstring, step 4): the spread of the optima of ``BLOCKS``
    contiguous blocks of pairs, each searched alone over ``lags``, divided by the square root of their number."""
    full = np.flatnonzero(np.isfinite(cost).all(axis=0))
    optima = [peak_lag(lags, -cost[:, block].sum(axis=1)) for block in np.array_split(full, BLOCKS) if block.size]
    optima = [lag for lag in optima if lag is not None]
    return float(np.std(optima, ddof=1) / np.sqrt(len(optima))) if len(optima) > 2 else float("nan")


def estimate_offset(tracks: PairTracks, frame_times: np.ndarray, stream: PoseStream, T_marker_camera: np.ndarray,
                    K: np.ndarray, offset0_s: float, search_s: float = 0.5, max_gap_s: float = 0.05,
                    min_motion_px: float = 0.5, wide_s: float = WIDE_SEARCH_S) -> ClockEstimate | ClockUnmeasured:
    """A sequence's clock offset from feature ``tracks`` between its frames (capture times ``frame_times`` (N,)),
    searched over ``offset0_s +- search_s``, and over ``+- wide_s`` where that search ends at its edge (module
    docstring, steps 2-4).

    ``ClockUnmeasured`` when fewer than ``MIN_PAIRS`` pairs were tracked (and covered by the tracker; ``FEW_PAIRS``),
    the image hardly moved (median track shorter than ``min_motion_px``; ``STILL``) or the optimum lies at the end
    of the wide search too (``AT_EDGE``).
    """
    if tracks.first.size < MIN_PAIRS:
        return ClockUnmeasured(FEW_PAIRS)
    focal_px = 0.5 * float(K[0, 0] + K[1, 1])
    moved = focal_px * np.linalg.norm(tracks.x_b[..., :2] - tracks.x_a[..., :2], axis=-1)
    if np.median([np.median(m[u]) for m, u in zip(moved, tracks.used, strict=True)]) < min_motion_px:
        return ClockUnmeasured(STILL)
    # Epoch times carry ~0.2 us of float64 resolution; the search works on times relative to the sequence.
    t_ref = float(frame_times[0])
    times = np.asarray(frame_times, dtype=np.float64) - t_ref
    stream = rebased(stream, t_ref)
    t_first, t_second = times[tracks.first], times[tracks.second]
    # The coarse search only has to land within 80 ms of the optimum: every third pair and 40 tracks a pair do.
    subset = dataclasses.replace(tracks, **{k: getattr(tracks, k)[::3, :40] for k in ("x_a", "x_b", "used")},
                                 first=tracks.first[::3], second=tracks.second[::3])
    for reach in (search_s, max(wide_s, search_s)):
        margin = reach + 0.1
        poses = None  # frees the narrow search's table before the wide one is built
        poses = _pose_table(stream, T_marker_camera, times[0] + offset0_s - margin, times[-1] + offset0_s + margin,
                            max_gap_s)
        coarse = offset0_s + np.arange(-reach, reach + 1e-9, 4 * GRID_STEP_S)
        coarse_cost = epipolar_cost(subset, t_first[::3], t_second[::3], poses, coarse, focal_px)
        # Pairs the tracker covers at every lag: near dropouts, a search this wide can be left with a handful.
        if np.count_nonzero(np.isfinite(coarse_cost).all(axis=0)) < MIN_PAIRS // 3:
            return ClockUnmeasured(FEW_PAIRS if reach == search_s else AT_EDGE)
        start = _best_lag(coarse, coarse_cost)
        if start is not None:
            break
    else:
        return ClockUnmeasured(AT_EDGE)
    near = round(start / GRID_STEP_S) * GRID_STEP_S + np.arange(-40, 41) * 2 * GRID_STEP_S
    cost = epipolar_cost(tracks, t_first, t_second, poses, near, focal_px)
    measured = np.isfinite(cost).all(axis=0)
    if np.count_nonzero(measured) < MIN_PAIRS:
        return ClockUnmeasured(FEW_PAIRS)
    offset = _best_lag(near, cost)
    if offset is None:
        return ClockUnmeasured(AT_EDGE)
    # Blocks alone scatter further than the whole: their optima are searched within 0.25 s, on an 8 ms grid.
    wide = offset + np.arange(-0.25, 0.25 + 1e-9, 8 * GRID_STEP_S)
    std = _block_std(wide, epipolar_cost(tracks, t_first, t_second, poses, wide, focal_px))
    T_b_a = geometry.relative(poses(t_second + offset), poses(t_first + offset))
    distances = sampson_px(_skew(T_b_a[:, :3, 3]) @ T_b_a[:, :3, :3], tracks.x_a, tracks.x_b, focal_px)
    residual = float(np.nanmedian(distances[measured][tracks.used[measured]]))
    return ClockEstimate(offset, std, int(np.count_nonzero(measured)), residual)


def shard_tracks(shard_path: str | os.PathLike, K: np.ndarray, max_pairs: int = 1500,
                 rim_px: int = 8) -> tuple[PairTracks, np.ndarray]:
    """Feature tracks between frame pairs of a built shard (its undistorted S x S images, pinhole ``K``; features
    kept ``rim_px`` inside the FOV mask, whose static rim would pull every pose towards standing still) and the
    shard's capture times (N,). Pair steps are ``PAIR_STEPS_S`` in frames; first frames every second frame, fewer
    on long sequences so that at most about ``max_pairs`` pairs are tracked."""
    import cv2
    import h5py

    with h5py.File(shard_path, "r") as f:
        times = f["time"][:]
        mask = f["mask"][:]
        frame_s = float(np.median(np.diff(times))) if times.size > 1 else 1.0
        steps = tuple(sorted({max(1, int(round(s / frame_s))) for s in PAIR_STEPS_S}))
        every = max(2, -(-times.size * len(steps) // max_pairs))
        firsts = np.arange(0, times.size, every)
        needed = set(np.concatenate([firsts + s for s in (0, *steps)]).tolist())
        grey: dict[int, np.ndarray] = {}
        # Contiguous blocks where the needed frames are dense (h5py reads a slice ~10x faster than a list of frame
        # indices), the frames alone where they are sparse (long sequences: 3-12 % of the frames).
        for start in range(0, times.size, 256):
            wanted = sorted(i for i in range(start, min(start + 256, times.size)) if i in needed)
            if 8 * len(wanted) >= min(256, times.size - start):
                block = f["images"][start:start + 256]
                grey.update({i: cv2.cvtColor(block[i - start], cv2.COLOR_RGB2GRAY) for i in wanted})
            else:
                grey.update({i: cv2.cvtColor(f["images"][i], cv2.COLOR_RGB2GRAY) for i in wanted})
    inner = cv2.erode(mask.astype(np.uint8), np.ones((2 * rim_px + 1, 2 * rim_px + 1), np.uint8)) > 0
    frames = [grey.get(i) for i in range(times.size)]
    with opencv_single_threaded():
        return track_pairs(frames, K, inner, steps, every), times


def check_sequence_clock(shard_path: str | os.PathLike, stream: PoseStream, T_marker_camera: np.ndarray,
                         K: np.ndarray, offset0_s: float, max_gap_s: float = 0.05,
                         smooth_s: float = SMOOTH_S) -> ClockEstimate | ClockUnmeasured:
    """A built sequence's own clock offset from its shard's images and its tracker ``stream`` (see the module
    docstring), searched within 0.5 s of ``offset0_s`` (1.5 s where that ends at its edge); ``ClockUnmeasured``
    when its video cannot tell. The stream is smoothed once more (``sync.smooth_stream``, sigma ``smooth_s``): the
    build's 30 ms leave the lever arm's noise, which sets this check's error, while the relative motion over the
    pairs' 0.13-0.5 s barely changes."""

    tracks, times = shard_tracks(shard_path, K)
    return estimate_offset(tracks, times, smooth_stream(stream, smooth_s, max_gap_s), T_marker_camera, K, offset0_s,
                           max_gap_s=max_gap_s)
