"""A simulated optical tracker (NDI Polaris-like) observing the marker on the endoscope.

Clock model (docs/design.md): tracker time = capture time + ``time_offset_s``. The tracker samples at ``rate_hz`` on its
own clock; each sample's marker pose is the true camera pose at the corresponding capture time composed with the
hand-eye transform, ``T_tracker_marker = T_tracker_camera @ inv(T_marker_camera)``. With noise: a random sampling
phase, 0.3 ms timestamp jitter (a quiet host: docs/formats.md, "Noise to expect", quotes 0.5-3 ms), 0.25 mm RMS
position and 0.2 deg RMS orientation noise (ibid.) and an RMS fit-error column. Without noise the sampling is
phase-locked to the video (every frame time maps exactly onto a tracker sample), so replaying the log reproduces the
true poses to rounding. Line-of-sight dropouts (0.2-2 s) are State Missing in both cases, over the same stretches
for the same generator state.
"""

from __future__ import annotations

import numpy as np

from endocal import geometry
from endocal.sim.motion import PoseFunction
from endocal.sync import DEFAULT_MAX_GAP_S, ok_segments
from endocal.tracking.stream import PoseStream

TRACKER_RATE_HZ = 60.0
TOOL_NAME = "Endoscope"
POSITION_NOISE_MM = 0.25
ROTATION_NOISE_DEG = 0.2


def dropout_mask(rng: np.random.Generator, times: np.ndarray, mean_interval_s: float,
                 protect: tuple[float, float] | None = None) -> np.ndarray:
    """Boolean mask of samples lost to line-of-sight blocks: Poisson-spaced gaps of 0.2-2 s.

    ``protect`` (start, end) is a time range kept free of dropouts (e.g. the first second of a recording).
    """
    lost = np.zeros(len(times), bool)
    if mean_interval_s <= 0 or len(times) == 0:
        return lost
    t = times[0] + rng.exponential(mean_interval_s)
    while t < times[-1]:
        length = rng.uniform(0.2, 2.0)
        block = (times >= t) & (times < t + length)
        if protect is not None:
            block &= ~((times >= protect[0]) & (times <= protect[1]))
        lost |= block
        t += length + rng.exponential(mean_interval_s)
    return lost


def simulate_tracker(pose: PoseFunction, capture_start_s: float, capture_end_s: float,
                     T_marker_camera: np.ndarray, time_offset_s: float, rng: np.random.Generator, noise: bool,
                     dropout_interval_s: float = 10.0, margin_s: float = 1.0, rate_hz: float = TRACKER_RATE_HZ,
                     tool: str = TOOL_NAME) -> PoseStream:
    """The tracker's log of the marker while the camera follows ``pose`` (capture time -> T_tracker_camera).

    The log covers ``[capture_start_s - margin_s, capture_end_s + margin_s]`` (capture clock) and is returned on
    the tracker clock. Without noise the first sample is placed a whole number of tracker periods before
    ``capture_start_s``, so every frame lands on a sample when the tracker rate is an integer multiple of the video
    frame rate (60 Hz and 30 fps in the presets).
    """
    period = 1.0 / rate_hz
    n_margin = int(np.ceil(margin_s * rate_hz))

    def samples(first: float) -> int:
        return int(np.floor((capture_end_s + margin_s - first) * rate_hz)) + 1

    # The noise is drawn with or without ``noise``, so the dropouts drawn after it are the same in both cases.
    first_noisy = capture_start_s - n_margin * period + rng.uniform(-period, 0.0)
    n_noisy = samples(first_noisy)
    jitter = rng.normal(0.0, 3e-4, n_noisy)
    rotvec = rng.normal(0.0, np.deg2rad(ROTATION_NOISE_DEG) / np.sqrt(3), (n_noisy, 3))
    shift = rng.normal(0.0, POSITION_NOISE_MM / np.sqrt(3), (n_noisy, 3))
    rms_noisy = np.clip(rng.normal(0.22, 0.07, n_noisy), 0.1, 0.45)
    first_capture = first_noisy if noise else capture_start_s - n_margin * period
    n = n_noisy if noise else samples(first_capture)
    k = np.arange(n)
    capture_times = first_capture + k * period
    tracker_times = capture_times + time_offset_s
    T_camera_marker = geometry.invert(T_marker_camera)
    T_tracker_marker = pose(capture_times) @ T_camera_marker
    rms = np.full(n, 0.2)
    if noise:
        tracker_times = tracker_times + jitter
        T_tracker_marker = T_tracker_marker @ geometry.pose6d_to_matrix(np.concatenate([rotvec, np.zeros((n, 3))], 1))
        T_tracker_marker[:, :3, 3] += shift
        rms = rms_noisy
    # The NDI writer keeps 1e-7 s; round here so the truth is computed on exactly the times the file holds.
    tracker_times = file_time(tracker_times, 7)
    lost = dropout_mask(rng, capture_times, dropout_interval_s, protect=(capture_times[0], capture_start_s + 0.5))
    T_tracker_marker[lost] = np.nan
    rms[lost] = np.nan
    status = np.where(lost, "Missing", "OK")
    frame0 = int(rng.integers(100_000, 5_000_000))
    return PoseStream(tool, tracker_times, T_tracker_marker, ~lost, status, rms, frame0 + k, {})


def tracked_at(stream: PoseStream, times: np.ndarray, max_gap_s: float = DEFAULT_MAX_GAP_S) -> np.ndarray:
    """True where a query time (tracker clock) lies inside a contiguous OK segment of ``stream``: exactly the
    queries ``endocal.sync.interpolate_poses`` answers (never across a dropout or a gap, never extrapolated)."""
    times = np.asarray(times, dtype=np.float64)
    tracked = np.zeros(times.shape, bool)
    for seg in ok_segments(stream, max_gap_s):
        tracked |= (times >= stream.times[seg[0]]) & (times <= stream.times[seg[-1]])
    return tracked


def file_time(times: np.ndarray, decimals: int) -> np.ndarray:
    """Times as a CSV writer with ``decimals`` digits and a float parser give them back (so truth matches files)."""
    return np.array([float(f"{t:.{decimals}f}") for t in np.asarray(times, dtype=np.float64).ravel()])
