"""From raw tracker samples to a ``PoseStream``, shared by every reader: status words, NDI invalid values,
quaternion and matrix poses, ordering, units, tool names and frame timing."""

from __future__ import annotations

import re
import warnings

import numpy as np

from endocal import geometry
from endocal.errors import EndoError
from endocal.tracking.stream import PoseStream

# NDI writes -3.697314E28 into every pose field of a missing tool; anything below this is that sentinel.
NDI_INVALID = -3.697314e28
NDI_INVALID_BELOW = -3e28

# A pose further than this from the tracker (mm) is outside every tracker's working volume (Polaris Vega: ~3 m, Aurora
# ~0.7 m, a motion-capture room ~10 m): an impossible value, read as a missing sample. A quaternion this far from
# unit length is no rotation.
MAX_DISTANCE_MM = 20_000.0
MAX_QUAT_NORM_ERROR = 0.5

# Status words (normalised: lower case, no spaces / underscores / hyphens) that mean "this pose is valid".
OK_STATUSES = frozenset({"ok", "valid", "enabled", "tracked", "1", "true"})  # 1 / true: a lab logger's flag
_STATUS_ALIASES = {"poov": "partiallyoutofvolume", "oov": "outofvolume"}


def parse_number(text: str) -> float:
    """A field's number, NaN where it holds none (a damaged field is a missing value, not a crash)."""
    try:
        return float(text)
    except ValueError:
        return float("nan")


def normalise_status(status: str) -> str:
    """Status string in canonical form: case-, space-, underscore- and hyphen-insensitive, aliases expanded."""
    key = re.sub(r"[\s_\-]+", "", str(status)).lower()
    return _STATUS_ALIASES.get(key, key)


def status_is_ok(status: str) -> bool:
    """True when a file's status string means the pose is valid."""
    return normalise_status(status) in OK_STATUSES


def statuses_ok(status: np.ndarray) -> np.ndarray:
    """``status_is_ok`` of every element (each distinct word normalised once)."""
    status = np.asarray(status, dtype=object).ravel()
    verdict = {word: status_is_ok(word) for word in set(status.tolist())}
    return np.fromiter((verdict[word] for word in status.tolist()), dtype=bool, count=status.size)


def warn_impossible(count: int, source: str | None) -> None:
    """One warning for a log's samples read as missing because their values are impossible."""
    if count and source:
        warnings.warn(f"{source}: {count} sample(s) with impossible values (non-finite, further than "
                      f"{MAX_DISTANCE_MM / 1000:.0f} m from the tracker, or a quaternion far from unit length) read "
                      "as missing", stacklevel=3)


def poses_from_quat(q_wxyz: np.ndarray, t: np.ndarray, ok: np.ndarray,
                    source: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Transforms (N,4,4) from scalar-first quaternions and translations where ``ok``; NaN elsewhere.

    Zero, non-finite or NDI-invalid quaternions and translations turn the sample missing (a zero quaternion is a
    missing tool in several loggers, never the identity), and so do impossible ones (further than
    ``MAX_DISTANCE_MM`` from the tracker, quaternion norm off 1 by more than ``MAX_QUAT_NORM_ERROR``); with a
    ``source`` those are counted in one warning. Returns the transforms and the updated ``ok``.
    """
    q = np.asarray(q_wxyz, dtype=np.float64).reshape(-1, 4)
    t = np.asarray(t, dtype=np.float64).reshape(-1, 3)
    ok = np.asarray(ok, dtype=bool).copy()
    values = np.concatenate([q, t], axis=1)
    finite = np.all(np.isfinite(values), axis=1)
    with np.errstate(over="ignore", invalid="ignore"):
        q_norm = np.linalg.norm(np.where(np.isfinite(q), q, 0.0), axis=1)
        distance = np.linalg.norm(np.where(np.isfinite(t), t, 0.0), axis=1)
    # NDI's sentinel and a zero quaternion are how loggers write a missing tool: missing, not worth a warning.
    written_missing = np.any(values <= NDI_INVALID_BELOW, axis=1) | (q_norm <= 1e-6)
    possible = finite & (np.abs(q_norm - 1.0) <= MAX_QUAT_NORM_ERROR) & (distance <= MAX_DISTANCE_MM)
    warn_impossible(int(np.count_nonzero(ok & ~written_missing & ~possible)), source)
    ok &= ~written_missing & possible
    T = np.full((q.shape[0], 4, 4), np.nan)
    if np.any(ok):
        T[ok] = geometry.from_rt(geometry.quat_to_matrix(q[ok]), t[ok])
    return T, ok


def check_matrices(T: np.ndarray, ok: np.ndarray, source: str) -> tuple[np.ndarray, np.ndarray]:
    """Validate 4x4 samples given as matrices: non-finite, NDI-invalid and impossible ones (further than
    ``MAX_DISTANCE_MM``, rotation entries beyond 1.5) become missing, with one warning; reflections refused.

    Rotation blocks are re-orthonormalised (files round them). A left-handed block (det < 0), or a bottom row other
    than ``0 0 0 1`` (a column-major file puts the translation there), means the file uses a different convention:
    raise ``EndoError`` rather than guess.
    """
    T = np.array(T, dtype=np.float64, copy=True).reshape(-1, 4, 4)
    ok = np.asarray(ok, dtype=bool).copy()
    flat = T.reshape(-1, 16)
    written_missing = np.any(flat <= NDI_INVALID_BELOW, axis=1)
    with np.errstate(over="ignore", invalid="ignore"):
        possible = (np.all(np.isfinite(flat), axis=1) & (np.linalg.norm(np.nan_to_num(T[:, :3, 3]), axis=1)
                                                          <= MAX_DISTANCE_MM)
                    & np.all(np.abs(np.nan_to_num(T[:, :3, :3])) <= 1.0 + MAX_QUAT_NORM_ERROR, axis=(1, 2)))
    warn_impossible(int(np.count_nonzero(ok & ~written_missing & ~possible)), source)
    ok &= ~written_missing & possible
    # An all-zero (degenerate) rotation block is a sample written as missing, not a layout.
    solid = np.zeros(len(T), bool)
    solid[ok] = np.abs(np.linalg.det(T[ok, :3, :3])) >= 1e-6
    off_row = np.flatnonzero(ok & solid & ~np.all(np.abs(T[:, 3] - [0.0, 0.0, 0.0, 1.0]) <= 1e-6, axis=1))
    if off_row.size:
        raise EndoError(f"{source}: sample {int(off_row[0])}'s bottom row is {np.round(T[off_row[0], 3], 4).tolist()}, "
                        "not [0, 0, 0, 1]: the file writes its matrices column-major (transposed) or is not a pose; "
                        "check its matrix layout")
    R = T[ok, :3, :3]
    if R.shape[0]:
        det = np.linalg.det(R)
        bad = det < 0
        if np.any(bad):
            first = int(np.flatnonzero(ok)[np.flatnonzero(bad)[0]])
            raise EndoError(f"{source}: sample {first} has a left-handed rotation (det {det[bad][0]:.3f}); "
                            "check the matrix layout (row- vs column-major) and the file's axis convention")
        degenerate = np.abs(det) < 1e-6
        T[ok, :3, :3] = geometry.nearest_rotation(R)
        idx = np.flatnonzero(ok)[degenerate]
        ok[idx] = False
    T[~ok] = np.nan
    return T, ok


def finish_stream(tool: str, times: np.ndarray, T: np.ndarray, ok: np.ndarray, status: np.ndarray,
                  rms: np.ndarray, frame: np.ndarray, meta: dict, source: str) -> PoseStream:
    """Build a ``PoseStream``: sorted by time (with a warning when the file was not), duplicate frames / times dropped
    (first kept), units sanity-checked.

    Duplicate frame numbers come from polling faster than the tracker updates (scikit-surgerynditracker); they carry
    no new measurement. A warning with the evidence is issued when positions look like metres.
    """
    times = np.asarray(times, dtype=np.float64)
    order = np.argsort(times, kind="stable")
    backwards = int(np.count_nonzero(np.diff(times[np.isfinite(times)]) < 0))
    if backwards:
        meta = dict(meta, reordered=backwards)
        warnings.warn(f"{source}: tool {tool!r}: time goes backwards {backwards} time(s) in the file; samples sorted "
                      "by time (check the logger's clock)", stacklevel=3)
    stream = PoseStream(tool, times[order], np.asarray(T)[order], np.asarray(ok, bool)[order],
                        np.asarray(status, dtype=object)[order], np.asarray(rms, np.float64)[order],
                        np.asarray(frame, np.int64)[order], dict(meta))
    keep = np.isfinite(stream.times)
    if len(stream) > 1:
        keep[1:] &= np.diff(stream.times) > 0
        has_frame = stream.frame >= 0
        dup_frame = np.zeros(len(stream), bool)
        dup_frame[1:] = has_frame[1:] & (stream.frame[1:] == stream.frame[:-1])
        keep &= ~dup_frame
    n_dup = int(np.count_nonzero(~keep))
    if n_dup:
        stream = stream.select(keep)
        stream.meta["duplicates_dropped"] = n_dup
    warn_if_metres(stream, source)
    return stream


def warn_if_metres(stream: PoseStream, source: str) -> None:
    """Warn when every position is under 5 in magnitude yet the tool moves: the file is probably in metres."""
    t = stream.T_tracker_tool[stream.ok, :3, 3]
    if t.shape[0] < 2:
        return
    extent = float(np.max(np.abs(t)))
    motion = float(np.max(np.ptp(t, axis=0)))
    if extent < 5.0 and motion > 1e-3:
        msg = (f"{source}: tool {stream.tool!r} positions are all within +-{extent:.3g} (motion range {motion:.3g}); "
               "they look like metres, endo expects millimetres")
        stream.meta["units_warning"] = msg
        warnings.warn(msg, stacklevel=3)


def short_tool_name(label: str) -> str:
    """Short tool name from an NDI label: ``"Port 0x01: Endoscope s/n:3E4C880C"`` -> ``"Endoscope"``."""
    name = re.sub(r"^\s*port\s*[^:]*:\s*", "", label, flags=re.IGNORECASE)
    name = re.sub(r"\s*s/n\s*:.*$", "", name, flags=re.IGNORECASE)
    return name.strip() or label.strip()


def frame_timing(times: np.ndarray, frame: np.ndarray, tol_s: float = 0.005) -> tuple[np.ndarray, bool]:
    """Times from the tracker's frame counter, anchored to the logged clock: a straight-line fit time ~ frame.

    NDI's advice is to time samples by frame number, not by the host clock (which jitters by milliseconds). The fit
    (least squares, slope = 1 / rate) keeps the log's clock and removes the jitter. It is used only when it explains
    every logged time within ``tol_s`` (no counter reset, no rate change); otherwise the logged times are returned.
    """
    use = (frame >= 0) & np.isfinite(times)
    if np.count_nonzero(use) < 3 or np.ptp(frame[use]) == 0:
        return times, False
    f0 = float(frame[use][0])
    slope, intercept = np.polyfit(frame[use] - f0, times[use], 1)
    fitted = intercept + slope * (frame - f0)
    if not slope > 0 or np.max(np.abs(fitted[use] - times[use])) > tol_s:
        return times, False
    return np.where(use, fitted, times), True
