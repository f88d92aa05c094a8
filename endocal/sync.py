"""Time synchronisation: pose interpolation inside OK segments and tracker-to-video clock offset estimation.

Clock model (docs/design.md): tracker time = capture (video) time + offset.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from endocal import geometry
from endocal.errors import EndoError
from endocal.segment_splines import SegmentSplines, ranges
from endocal.tracking.stream import PoseStream

DEFAULT_MAX_GAP_S = 0.05
DEFAULT_SMOOTH_S = 0.03
SPIKE_FACTOR = 4.0  # angular speeds above this many times their 90th percentile are glitches (a flipped PnP pose)


def gap_threshold(stream: PoseStream, max_gap_s: float = DEFAULT_MAX_GAP_S) -> float:
    """The longest step between two samples that is not a gap: ``max_gap_s``, or 1.5 sample periods (the median
    step) where the tracker is slower, so a 20 Hz Vega's 50 ms steps, with the host clock's jitter, are not all gaps
    under the 50 ms default (a missed sample still is one)."""
    steps = np.diff(stream.times)
    steps = steps[steps > 0]
    return max(max_gap_s, 1.5 * float(np.median(steps))) if steps.size else max_gap_s


def ok_segments(stream: PoseStream, max_gap_s: float = DEFAULT_MAX_GAP_S) -> list[np.ndarray]:
    """Index arrays of the contiguous runs of OK samples: split at every non-OK sample and every step longer than
    ``gap_threshold`` (``max_gap_s`` at 60 Hz)."""
    idx = np.flatnonzero(stream.ok)
    if idx.size == 0:
        return []
    breaks = (np.diff(idx) > 1) | (np.diff(stream.times[idx]) > gap_threshold(stream, max_gap_s))
    return np.split(idx, np.flatnonzero(breaks) + 1)


def smooth_stream(stream: PoseStream, sigma_s: float, max_gap_s: float = DEFAULT_MAX_GAP_S) -> PoseStream:
    """The stream with each OK segment's poses replaced by a local-linear Gaussian kernel fit (sigma ``sigma_s``).

    Optical trackers add white noise to every sample (Polaris: ~0.25 mm, ~0.2 deg); the marker's rotation noise,
    carried to the camera by the scope's lever arm, dominates a short window's relative pose. At each sample, a
    weighted least-squares line in time (weights ``exp(-dt^2 / 2 sigma^2)``, samples within 3 sigma of the same
    segment) is fitted to the neighbours' translations and to their rotation vectors in the sample's own frame
    (``log(R_i^T R_j)``), and its value at the sample is kept (local-linear kernel regression, Fan & Gijbels 1996):
    unbiased for constant velocity, also at segment ends, where a plain moving average lags. Its bias under
    acceleration ``a`` is about ``a sigma^2 / 2`` (0.05 mm at 100 mm/s^2 and 30 ms). ``sigma_s <= 0`` returns the
    stream unchanged; samples that are not OK are never used nor changed.
    """
    if sigma_s <= 0:
        return stream
    from endocal.smoothing import local_linear_smooth

    T_tracker_tool = stream.T_tracker_tool.copy()
    segments = [seg for seg in ok_segments(stream, max_gap_s) if seg.size >= 3]
    if segments:
        idx = np.concatenate(segments)
        label = np.repeat(np.arange(len(segments)), [seg.size for seg in segments])
        T_tracker_tool[idx] = local_linear_smooth(stream.times[idx], stream.T_tracker_tool[idx], label, sigma_s)
    return dataclasses.replace(stream, T_tracker_tool=T_tracker_tool)


class PoseInterpolator:
    """Pose interpolation inside the OK segments of one stream; splines are built once and evaluated many times.

    Each query is answered only inside one contiguous OK segment (never across a non-OK sample or a gap longer than
    ``gap_threshold``: ``max_gap_s``, or 1.5 sample periods on a tracker slower than that allows; never extrapolated
    beyond the segment's first/last sample); other queries come back invalid with NaN poses. ``method="spline"``
    uses a C2 rotation spline (scipy ``RotationSpline``, cubic in the rotation vector, Kim, Kim & Shin, SIGGRAPH
    1995) and a natural cubic spline in translation; ``"linear"`` is slerp + lerp. Segments of two samples fall back
    to slerp + lerp; a single-sample segment answers only a query at exactly its time. All segments are fitted and
    evaluated together (``endocal.segment_splines``: scipy's splines, bit for bit), so a log with thousands of
    dropouts costs about what one without does.
    """

    def __init__(self, stream: PoseStream, max_gap_s: float = DEFAULT_MAX_GAP_S, method: str = "spline") -> None:
        if method not in ("spline", "linear"):
            raise EndoError(f"interpolation method must be 'spline' or 'linear', got {method!r}")
        segments = ok_segments(stream, max_gap_s)
        sizes = np.array([seg.size for seg in segments], dtype=np.intp)
        index = np.concatenate(segments) if segments else np.zeros(0, np.intp)
        # The samples of all segments back to back; segment s spans knots first[s]..last[s].
        self.first = np.concatenate(([0], np.cumsum(sizes)[:-1])).astype(np.intp) if segments else sizes
        self.last = self.first + sizes - 1
        self.times = stream.times[index]
        self.rotations = Rotation.from_matrix(stream.T_tracker_tool[index, :3, :3]) if index.size else None
        self.translations = stream.T_tracker_tool[index, :3, 3]
        self.starts, self.ends = self.times[self.first], self.times[self.last]
        self.spline = sizes >= 3 if method == "spline" else np.zeros(len(sizes), bool)
        self.splines = None
        if self.spline.any():
            knots = ranges(self.first[self.spline], self.last[self.spline] + 1)
            first = np.concatenate(([0], np.cumsum(sizes[self.spline])[:-1]))
            self.splines = SegmentSplines.fit(self.times[knots], self.rotations[knots], self.translations[knots],
                                              first, first + sizes[self.spline] - 1)

    def __call__(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(T_tracker_tool (M,4,4), valid (M,))`` at ``times`` (tracker clock)."""
        times = np.atleast_1d(np.asarray(times, dtype=np.float64))
        T_out = np.full((times.size, 4, 4), np.nan)
        valid = np.zeros(times.size, bool)
        if not len(self.first):
            return T_out, valid
        k = np.clip(np.searchsorted(self.starts, times, side="right") - 1, 0, len(self.first) - 1)
        sel = np.flatnonzero(np.isfinite(times) & (times >= self.starts[k]) & (times <= self.ends[k]))
        k, q = k[sel], times[sel]
        spline = self.spline[k]
        if spline.any():
            segment = np.cumsum(self.spline)[k[spline]] - 1
            R, t = self.splines(q[spline], self.splines.interval(q[spline], segment))
            T_out[sel[spline]] = geometry.from_rt(R.as_matrix(), t)
        single = ~spline & (self.first[k] == self.last[k])
        knot = self.first[k[single]]
        T_out[sel[single]] = geometry.from_rt(self.rotations[knot].as_matrix(), self.translations[knot])
        linear = ~spline & ~single
        if linear.any():
            knot = np.searchsorted(self.times, q[linear], side="right") - 1
            knot = np.clip(knot, self.first[k[linear]], self.last[k[linear]] - 1)
            T_out[sel[linear]] = geometry.from_rt(*_slerp_lerp(self.times, self.rotations, self.translations,
                                                                q[linear], knot))
        valid[sel] = True
        return T_out, valid


def interpolate_poses(stream: PoseStream, times: np.ndarray, max_gap_s: float = DEFAULT_MAX_GAP_S,
                      method: str = "spline") -> tuple[np.ndarray, np.ndarray]:
    """Tool poses at ``times`` (tracker clock): ``(T_tracker_tool (M,4,4), valid (M,))``; see ``PoseInterpolator``."""
    return PoseInterpolator(stream, max_gap_s, method)(times)


def _slerp_lerp(times: np.ndarray, rotations: Rotation, translations: np.ndarray, q: np.ndarray,
                knot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slerp of rotations and linear interpolation of translations at query times ``q``, each between samples
    ``knot`` and ``knot + 1``."""
    u = (q - times[knot]) / (times[knot + 1] - times[knot])
    delta = (rotations[knot].inv() * rotations[knot + 1]).as_rotvec()
    R_q = (rotations[knot] * Rotation.from_rotvec(delta * u[:, None])).as_matrix()
    t_q = translations[knot] + u[:, None] * (translations[knot + 1] - translations[knot])
    return R_q, t_q


@dataclass
class SpeedSignals:
    """Angular speeds (rad/s) between consecutive frames at the pair mid times (s from the first frame); NaN where
    a frame is missing or the marker untracked."""

    times_s: np.ndarray
    camera: np.ndarray
    tracker: np.ndarray
    tracker_unshifted: np.ndarray
    offset_s: float


def _pair_speed(times: np.ndarray, R: np.ndarray, max_dt_s: float) -> np.ndarray:
    """Angular speed (rad/s) between each two consecutive rotations (N-1,); NaN where they are further apart than
    ``max_dt_s`` or not ahead in time, or where a rotation is not finite."""
    dt = np.diff(times)
    speed = geometry.geodesic_angle(R[:-1], R[1:]) / np.where(dt > 0, dt, np.nan)
    speed[dt > max_dt_s] = np.nan
    return speed


def speed_signals(frame_times: np.ndarray, R_camera_board: np.ndarray, stream: PoseStream,
                  offset_s: float) -> SpeedSignals:
    """Camera and marker angular speed over the same frame pairs, the marker's with and without the clock offset
    (tracker time = capture time + offset), as ``endocal.sync.coarse_offset`` correlates them."""
    frame_times = np.asarray(frame_times, dtype=np.float64)
    max_dt = 1.5 * float(np.median(np.diff(frame_times)))
    camera = _pair_speed(frame_times, R_camera_board, max_dt)
    tracker = []
    for shift in (offset_s, 0.0):
        T_tracker_marker, ok = interpolate_poses(stream, frame_times + shift)
        R = np.where(ok[:, None, None], T_tracker_marker[:, :3, :3], np.nan)
        tracker.append(_pair_speed(frame_times, R, max_dt))
    mid = 0.5 * (frame_times[:-1] + frame_times[1:]) - frame_times[0]
    return SpeedSignals(mid, camera, tracker[0], tracker[1], float(offset_s))


@dataclass
class CoarseOffset:
    """Result of the angular-speed cross-correlation: offset (s), peak correlation and the whole curve; ``signals``
    the two speeds after the final offset (set by ``endocal.handeye.calibrate_from_detections``, for its plot)."""

    offset_s: float
    peak: float
    lags_s: np.ndarray
    correlation: np.ndarray
    signals: SpeedSignals | None = None
    rivals: list[tuple[float, float]] = field(default_factory=list)  # other peaks' (lag s, r) within 10 % of it


def rebased(stream: PoseStream, t_ref: float) -> PoseStream:
    """The stream with ``t_ref`` subtracted from its times.

    Epoch times (~1.7e9 s) carry only ~0.2 us of float64 resolution, below which a finite-difference step in the
    offset vanishes; optimising on times relative to the recording keeps full precision.
    """
    return PoseStream(stream.tool, stream.times - t_ref, stream.T_tracker_tool, stream.ok, stream.status, stream.rms,
                      stream.frame, stream.meta)


def angular_speed(times: np.ndarray, R: np.ndarray, max_dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Angular-speed magnitude (rad/s) between consecutive rotations ``(N,3,3)`` at the mid times.

    Pairs further apart than ``max_dt_s`` (a missing frame) or with a non-finite rotation are dropped. The magnitude
    is the same for two rigidly joined frames (camera and marker), which is what makes it usable before hand-eye.
    """
    speed = _pair_speed(times, R, max_dt_s)
    keep = ~np.isnan(speed)
    return 0.5 * (times[:-1] + times[1:])[keep], speed[keep]


def peak_lag(lags: np.ndarray, score: np.ndarray) -> float | None:
    """The lag (evenly spaced ``lags``) of the largest finite ``score``, refined to sub-step precision by the vertex
    of the parabola through it and its two neighbours; None when no score is finite."""
    if not np.any(np.isfinite(score)):
        return None
    k = int(np.nanargmax(score))
    best = float(lags[k])
    if 0 < k < lags.size - 1 and np.all(np.isfinite(score[k - 1:k + 2])):
        c0, c1, c2 = score[k - 1:k + 2]
        curvature = c0 - 2 * c1 + c2
        if curvature < 0:
            best += float(0.5 * (c0 - c2) / curvature * (lags[1] - lags[0]))
    return best


def coarse_offset(frame_times: np.ndarray, R_camera_board: np.ndarray, stream: PoseStream,
                  search_s: float = 2.0, step_s: float = 0.001, max_gap_s: float = DEFAULT_MAX_GAP_S) -> CoarseOffset:
    """Clock offset (tracker = capture + offset) by cross-correlating angular-speed magnitudes.

    Camera angular speed comes from consecutive board poses (PnP) at ``frame_times``; the marker's from the tracker
    poses interpolated at the same frame-pair spacing, on a fine grid, so both are finite differences over the same
    interval. The normalised cross-correlation is evaluated every ``step_s`` over ``+-search_s`` and the peak refined by
    a parabola through its neighbours. EndoError when the motion is too small or too uniform to correlate.
    """
    t_ref = float(np.asarray(frame_times, dtype=np.float64)[0])
    frame_times = np.asarray(frame_times, dtype=np.float64) - t_ref
    stream = rebased(stream, t_ref)
    frame_dt = float(np.median(np.diff(frame_times)))
    t_cam, w_cam = angular_speed(frame_times, R_camera_board, 1.5 * frame_dt)
    if t_cam.size < 10 or np.degrees(np.std(w_cam)) < 5.0:
        raise EndoError("the camera's rotation speed hardly varies (or too few consecutive board detections) for "
                        "time synchronisation; record brisk back-and-forth tilts of the endoscope (30-90 deg/s) with "
                        "pauses, keeping the whole board in view")
    interpolator = PoseInterpolator(stream, max_gap_s)
    grid = np.arange(t_cam[0] - search_s - frame_dt, t_cam[-1] + search_s + frame_dt, step_s)
    T_a, ok_a = interpolator(grid - 0.5 * frame_dt)
    T_b, ok_b = interpolator(grid + 0.5 * frame_dt)
    w_grid = np.full(grid.size, np.nan)
    both = ok_a & ok_b
    w_grid[both] = geometry.geodesic_angle(T_a[both], T_b[both]) / frame_dt
    # A wrong PnP solution (a flipped board) makes two huge speed spikes, into the bad frame and out of it: dropped,
    # not clipped, or a few of them rule Pearson's r.
    w_cam = np.where(w_cam > SPIKE_FACTOR * np.percentile(w_cam, 90), np.nan, w_cam)
    if np.any(np.isfinite(w_grid)):
        w_grid = np.where(w_grid > SPIKE_FACTOR * np.nanpercentile(w_grid, 90), np.nan, w_grid)
    lags = np.arange(-search_s, search_s + 0.5 * step_s, step_s)
    correlation = np.full(lags.size, np.nan)
    for i, lag in enumerate(lags):
        w_trk = np.interp(t_cam + lag, grid, w_grid, left=np.nan, right=np.nan)
        ok = np.isfinite(w_trk) & np.isfinite(w_cam)
        if np.count_nonzero(ok) < max(10, t_cam.size // 3):
            continue
        a = w_cam[ok] - w_cam[ok].mean()
        b = w_trk[ok] - w_trk[ok].mean()
        denom = np.sqrt(np.sum(a * a) * np.sum(b * b))
        correlation[i] = np.sum(a * b) / denom if denom > 0 else np.nan
    if not np.any(np.isfinite(correlation)):
        raise EndoError("the tracker log does not cover a third of the video's board frames at any offset within "
                        f"+- {search_s} s; check that the log spans the recording, the clocks, or widen the offset "
                        "search range")
    offset = peak_lag(lags, correlation)
    peak = float(np.nanmax(correlation))
    if peak < 0.3:
        raise EndoError(f"camera and tracker rotation speeds do not correlate (peak {peak:.2f}); check that the tool "
                        "is the endoscope's marker and that the log covers the video, and record brisker rotations")
    if abs(offset) > search_s - 2 * frame_dt:
        # A peak at the edge is where the correlation was still rising: the offset lies beyond the range, and the
        # joint refinement would settle in the wrong valley (a hand-eye 180 degrees off, with no other sign).
        raise EndoError(f"the clock offset's best match, {offset:+.3f} s, is at the edge of the search range +- "
                        f"{search_s:g} s, so the offset is probably beyond it; widen the offset search range")
    return CoarseOffset(offset, peak, lags, correlation,
                        rivals=_rival_peaks(lags, correlation, offset, peak, 3 * frame_dt))


def _rival_peaks(lags: np.ndarray, correlation: np.ndarray, offset: float, peak: float,
                 apart_s: float, at_most: int = 4) -> list[tuple[float, float]]:
    """The other local maxima of the correlation, more than ``apart_s`` from ``offset`` and from each other, that
    reach 90 % of ``peak``, best first: a back-and-forth tilt at one rhythm correlates a period away almost as
    well."""
    c = np.nan_to_num(correlation, nan=-1.0)
    local = np.flatnonzero((c[1:-1] >= c[:-2]) & (c[1:-1] >= c[2:]) & (c[1:-1] >= 0.9 * peak)) + 1
    chosen: list[tuple[float, float]] = []
    for k in local[np.argsort(c[local])[::-1]]:
        if all(abs(lags[k] - lag) > apart_s for lag in [offset, *(r[0] for r in chosen)]):
            chosen.append((float(lags[k]), float(c[k])))
    return chosen[:at_most]
