"""NDI Track / ToolBox "Track" CSV export (Polaris, Vega): reader and writer.

Row layout (docs/formats.md): column 0 is the number of tool blocks in the row, then per tool
``<label>, Frame, Time [sec] (optional), Face, State, Q0, Qx, Qy, Qz, Tx, Ty, Tz, Error, Markers,
{State, Tx, Ty, Tz} x Markers``. Q0 is the scalar part; positions are mm. A missing tool carries State ``Missing`` and
NDI's invalid value ``-3.697314E28`` in every pose field.
"""

from __future__ import annotations

import os
import warnings
import zlib
from pathlib import Path

import numpy as np

from endocal import geometry
from endocal.artifacts import atomic_path
from endocal.errors import EndoError
from endocal.tracking.ndi_track_rows import parse_rows
from endocal.tracking.samples import (
    NDI_INVALID,
    finish_stream,
    frame_timing,
    poses_from_quat,
    short_tool_name,
    status_is_ok,
    statuses_ok,
)
from endocal.tracking.stream import PoseStream

DEFAULT_RATE_HZ = 60.0

# Write precision. A quaternion component to 1e-9 bounds the rotation error at ~1e-7 deg and a position to 1e-6 mm,
# so a noise-free round trip reproduces poses far inside 1e-3 mm / 1e-4 deg; times keep 1e-7 s (epoch seconds too).
_Q_FMT = "{:.9f}"
_T_FMT = "{:.6f}"
_TIME_FMT = "{:.7f}"
_ERR_FMT = "{:.4f}"
_N_POSE = 7


def tool_label(stream: PoseStream, port: int) -> str:
    """NDI-style label for a stream: its ``meta['label']`` if it has one, else ``"Port 0x01: <tool> s/n:<crc32>"``."""
    if stream.meta.get("label"):
        return str(stream.meta["label"])
    serial = zlib.crc32(stream.tool.encode()) & 0xFFFFFFFF
    return f"Port 0x{port:02X}: {stream.tool} s/n:{serial:08X}"


def write_ndi_track_csv(path: str | os.PathLike, streams: list[PoseStream], with_time: bool = True,
                        rate_hz: float = DEFAULT_RATE_HZ, force: bool = True) -> Path:
    """Write ``streams`` as one NDI Track CSV (atomically); samples sharing a time share a row.

    Frame numbers are the streams' own (``frame >= 0``) or ``round(time * rate_hz)``; without the Time column the
    reader recovers time as ``frame / rate_hz``, so pass the same rate to both. A tool with no sample at a row's time
    is left out of that row (fewer tool blocks, as NDI does when a tool is not visible).
    """
    if not streams:
        raise EndoError("write_ndi_track_csv needs at least one PoseStream")
    labels = [tool_label(s, i + 1) for i, s in enumerate(streams)]
    rows: dict[int, list[list[str]]] = {}
    for stream, label in zip(streams, labels, strict=True):
        frames = np.where(stream.frame >= 0, stream.frame, np.round(stream.times * rate_hz)).astype(np.int64)
        quats = np.full((len(stream), 4), np.nan)
        if stream.n_ok:
            quats[stream.ok] = geometry.matrix_to_quat(stream.T_tracker_tool[stream.ok, :3, :3])
        for i in range(len(stream)):
            key = int(round(stream.times[i] * 1e7))
            block = [label, str(int(frames[i]))]
            if with_time:
                block.append(_TIME_FMT.format(stream.times[i]))
            if stream.ok[i]:
                pose = [_Q_FMT.format(v) for v in quats[i]]
                pose += [_T_FMT.format(v) for v in stream.T_tracker_tool[i, :3, 3]]
                rms = stream.rms[i]
                block += ["1", "OK", *pose, _ERR_FMT.format(rms if np.isfinite(rms) else 0.0), "0"]
            else:
                status = str(stream.status[i]) if stream.status[i] and not status_is_ok(stream.status[i]) else "Missing"
                block += ["0", status, *([f"{NDI_INVALID:.6E}"] * _N_POSE), _ERR_FMT.format(0.0), "0"]
            rows.setdefault(key, []).append(block)
    block_header = ["Tool", "Frame"] + (["Time [sec]"] if with_time else []) + [
        "Face", "State", "Q0", "Qx", "Qy", "Qz", "Tx", "Ty", "Tz", "Error", "Markers"]
    lines = [",".join(["#Tools"] + block_header * len(streams))]
    for key in sorted(rows):
        lines.append(",".join([str(len(rows[key]))] + [field for block in rows[key] for field in block]))
    with atomic_path(path, force=force) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return Path(path)


def read_ndi_track_csv(path: str | os.PathLike, rate_hz: float = DEFAULT_RATE_HZ,
                       timing: str = "time") -> dict[str, PoseStream]:
    """Read an NDI Track CSV into one ``PoseStream`` per tool, keyed by short tool name (``meta['label']`` = full).

    Times are the Time column as logged (``timing="time"``, what the writer wrote, exactly) or, with
    ``timing="frame"``, the frame counter fitted to the Time column (``samples.frame_timing``: no host jitter, NDI's
    advice); without a Time column they are ``frame / rate_hz``. A tool absent from a row gets a missing sample at
    that row's frame. Incomplete (truncated) blocks are dropped and counted in
    ``meta['dropped_blocks']`` with a warning; samples are missing whenever the state is not OK or any value is
    NDI-invalid / zero-quaternion.
    """
    path = Path(path)
    if not path.is_file():
        raise EndoError(f"{path} does not exist")
    if timing not in ("time", "frame"):
        raise EndoError(f"timing must be 'time' or 'frame', got {timing!r}")
    blocks = parse_rows(path.read_text(encoding="utf-8-sig", errors="replace").splitlines())
    if not len(blocks.row):
        what = "is empty" if path.stat().st_size == 0 else "holds no NDI Track tool blocks"
        raise EndoError(f"{path} {what}; give an NDI Track CSV export with tracking data")
    if blocks.dropped:
        warnings.warn(f"{path}: dropped {len(blocks.dropped)} incomplete tool block(s) (lines "
                      f"{blocks.dropped[:5]}...)", stacklevel=2)
    if blocks.bad_count:
        warnings.warn(f"{path}: skipped {len(blocks.bad_count)} row(s) whose tool count is not a whole number >= 0 "
                      f"(lines {blocks.bad_count[:5]}...; NDI writes -1 when the tracker reported nothing)",
                      stacklevel=2)
    rows, first = np.unique(blocks.row, return_index=True)
    labels, label_at = np.unique(blocks.label, return_index=True)
    streams: dict[str, PoseStream] = {}
    ordered = labels[np.argsort(label_at)].tolist()
    shorts = [short_tool_name(label) for label in ordered]
    for label in ordered:
        mine = blocks.label == label
        at = np.searchsorted(rows, blocks.row[mine])
        # A tool absent from a row gets a missing sample at that row's frame and time (those of its first block).
        frame, times = blocks.frame[first].astype(np.int64), blocks.time[first].copy()
        frame[at], times[at] = blocks.frame[mine], blocks.time[mine]
        status = np.full(len(rows), "Missing", dtype=object)
        status[at] = blocks.state[mine]
        values = np.full((len(rows), 8), np.nan)
        values[at] = blocks.values[mine]
        if np.all(np.isnan(times)):
            times, time_source = frame / float(rate_hz), "frame"
        elif timing == "frame":
            times, by_frame = frame_timing(times, frame)
            time_source = "frame_fit_to_time_column" if by_frame else "time_column"
        else:
            time_source = "time_column"
        T, ok = poses_from_quat(values[:, 0:4], values[:, 4:7], statuses_ok(status), source=f"{path} {label}")
        name = short_tool_name(label)
        if shorts.count(name) > 1:  # two tools of one name (two scopes): only their full labels tell them apart
            name = label.strip()
        meta = {"label": label, "format": "ndi_track", "source": str(path), "dropped_blocks": len(blocks.dropped),
                "dropped_lines": blocks.dropped, "bad_tool_count_lines": blocks.bad_count,
                "time_source": time_source}
        streams[name] = finish_stream(name, times, T, ok, status, np.where(ok, values[:, 7], np.nan), frame, meta,
                                      str(path))
    return streams
