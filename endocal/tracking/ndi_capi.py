"""NDI Combined API (CAPI) sample-application CSV and its lab forks.

Standard layout: header ``#Tools,ToolInfo,Frame#,PortHandle,Face#,TransformStatus,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error,Markers,
State,Tx,Ty,Tz``; each row is the tool count then one block per tool (``{State,Tx,Ty,Tz} x Markers`` closing it).
Forks that add columns to the block (host time ``timespec_s,timespec_ns`` after ``Face#``) are read by the names in
their header, and timed by that host clock.
Fork layout (data/ndi_aurora_custom_csv): a preamble, a header ``Sample:,Hour,Minutes,Seconds,ms,Xa,Ya,Za,qoa,qxa,qya,
qza,Xb,...`` (tools a..d, position before a scalar-first quaternion), missing tools written as all zeros and a truncated
last row.
"""

from __future__ import annotations

import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from endocal.errors import EndoError
from endocal.tracking.samples import finish_stream, parse_number, poses_from_quat, statuses_ok
from endocal.tracking.stream import PoseStream

DEFAULT_RATE_HZ = 60.0


@dataclass(frozen=True)
class _Layout:
    """Where a tool block's fields sit, counted from its ToolInfo: the sample's layout (``STANDARD``) or a fork's,
    read from its header (host-time columns ``timespec_s``, ``timespec_ns`` after ``Face#``)."""

    frame: int = 1
    port: int = 2
    status: int = 4
    pose: int = 5  # Q0, Qx, Qy, Qz, Tx, Ty, Tz, Error
    markers: int = 13  # the marker count, last field before the {State, Tx, Ty, Tz} x Markers
    host_s: int | None = None
    host_ns: int | None = None

    @property
    def length(self) -> int:
        return self.markers + 1


STANDARD = _Layout()


def _split(line: str) -> list[str]:
    # Trailing empty fields stay: a missing last marker is written 'Missing,,,' and closes a whole block.
    return [f.strip() for f in line.split(",")]


def _count(text: str) -> int:
    """A whole number >= 0 written in ``text`` (truncated), else -1."""
    value = parse_number(text)
    return int(value) if 0 <= value < 2**62 else -1


def read_ndi_capi_csv(path: str | os.PathLike, rate_hz: float = DEFAULT_RATE_HZ) -> dict[str, PoseStream]:
    """Read a CAPI-style CSV (standard or the split-time fork) into one ``PoseStream`` per tool.

    Standard files are timed by ``Frame# / rate_hz``; the fork by its time of day (hour, minute, second, ms). Zero
    quaternions and non-OK statuses are missing samples. An incomplete (truncated) row is a missing sample in the
    fork (counted in ``meta['truncated_rows']``); in a standard file its incomplete tool block is dropped (counted
    in ``meta['truncated_blocks']``); either way with a warning.
    """
    path = Path(path)
    if not path.is_file():
        raise EndoError(f"{path} does not exist")
    lines = path.read_text(encoding="utf-8-sig", errors="replace").splitlines()
    for i, line in enumerate(lines):
        head = _split(line)
        if head and head[0].lower().startswith("sample"):
            return _read_fork(path, head, lines[i + 1:])
        if "transformstatus" in (name.lower() for name in head):
            return _read_standard(path, lines[i + 1:], rate_hz, _layout(path, head))
    raise EndoError(f"{path}: no CAPI header ('#Tools,ToolInfo,Frame#,...,TransformStatus,...' or 'Sample:,Hour,...') "
                    "found; is it a CAPI log? (docs/formats.md lists the formats endo reads)")


def _layout(path: Path, head: list[str]) -> _Layout:
    """The first tool block's layout named by a ``...,ToolInfo,Frame#,...,TransformStatus,Q0,...`` header."""
    names = [name.lower() for name in head]
    try:
        start = names.index("toolinfo")
        where = {key: names.index(key, start) - start for key in ("frame#", "porthandle", "transformstatus", "q0")}
        markers = next(k for k in range(start + where["q0"] + 8, len(names)) if names[k] in ("markers", "#markers"))
    except (ValueError, StopIteration):
        raise EndoError(f"{path}: the CAPI header {','.join(head[:6])},... lacks ToolInfo, Frame#, PortHandle, "
                        "TransformStatus, Q0 ... Error or Markers; is it a CAPI log?") from None
    if names[start + where["q0"]:start + where["q0"] + 8] != ["q0", "qx", "qy", "qz", "tx", "ty", "tz", "error"]:
        raise EndoError(f"{path}: the CAPI header's pose columns are not Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error")
    host = [names.index(key, start) - start if key in names[start:] else None for key in ("timespec_s", "timespec_ns")]
    if (host[0] is None) != (host[1] is None):
        raise EndoError(f"{path}: the CAPI header has only one of timespec_s and timespec_ns")
    return _Layout(where["frame#"], where["porthandle"], where["transformstatus"], where["q0"], markers - start,
                   host[0], host[1])


def _read_fork(path: Path, head: list[str], lines: list[str]) -> dict[str, PoseStream]:
    cols = {name.lower(): k for k, name in enumerate(head)}
    suffixes = [m.group(1) for name in head if (m := re.fullmatch(r"X(\w+)", name))]
    wanted = {s: [f"{c}{s}".lower() for c in ("X", "Y", "Z", "qo", "qx", "qy", "qz")] for s in suffixes}
    absent = sorted({c for names in wanted.values() for c in names if c not in cols})
    if absent or len(head) < 5:
        lacking = ", ".join(absent) or "the time columns"
        raise EndoError(f"{path}: the 'Sample:,Hour,Minutes,Seconds,ms,...' header lacks {lacking}; every tool "
                        "needs X, Y, Z, qo, qx, qy, qz columns")
    needed = {s: [cols[c] for c in names] for s, names in wanted.items()}
    rows = [_split(line) for line in lines if line.strip()]
    truncated = [k for k, r in enumerate(rows) if len(r) < len(head)]
    if truncated:
        warnings.warn(f"{path}: {len(truncated)} truncated row(s) read as missing samples", stacklevel=3)
    num = parse_number
    times = np.array([3600 * num(r[1]) + 60 * num(r[2]) + num(r[3]) + num(r[4]) / 1000.0 if len(r) >= 5 else np.nan
                      for r in rows])
    # Time of day restarts at midnight: a recording running past it continues on the next day, not before its start.
    finite = np.isfinite(times)
    days = np.concatenate([[0], np.cumsum(np.diff(times[finite]) < -43200.0)])
    times[finite] += 86400.0 * days
    frame = np.array([_count(r[0]) if r else -1 for r in rows], np.int64)
    keep = np.isfinite(times)
    streams = {}
    for suffix, idx in needed.items():
        # The last field of a truncated row may itself be cut short: only blocks ending before it are whole.
        whole = np.array([len(r) == len(head) or max(idx) < len(r) - 1 for r in rows])
        values = np.array([[parse_number(r[k]) if w else np.nan for k in idx]
                           for r, w in zip(rows, whole, strict=True)], dtype=np.float64).reshape(len(rows), len(idx))
        T, ok = poses_from_quat(values[:, 3:7], values[:, 0:3], whole.copy(), source=f"{path} tool_{suffix}")
        status = np.where(ok, "OK", np.where(whole, "Missing", "Truncated")).astype(object)
        name = f"tool_{suffix}"
        meta = {"label": name, "format": "ndi_capi_fork", "source": str(path), "truncated_rows": len(truncated),
                "time_source": "time_of_day"}
        streams[name] = finish_stream(name, times[keep], T[keep], ok[keep], status[keep],
                                      np.full(int(keep.sum()), np.nan), frame[keep], meta, str(path))
    return streams


def _read_standard(path: Path, lines: list[str], rate_hz: float, layout: _Layout = STANDARD
                   ) -> dict[str, PoseStream]:
    samples: dict[str, list[dict]] = {}
    truncated = bad_counts = 0
    for line in lines:
        fields = _split(line)
        if not fields or np.isnan(parse_number(fields[0])):
            continue
        pos, frame_of_row, host_of_row = 1, None, np.nan
        seen = set()
        n_tools = _count(fields[0])
        bad_counts += n_tools < 0
        for _ in range(n_tools):
            if pos + layout.length > len(fields):
                truncated += 1
                break
            block = fields[pos:pos + layout.length]
            n_markers = _count(block[layout.markers])
            end = pos + layout.length + 4 * n_markers
            if n_markers < 0 or end > len(fields) or _count(block[layout.frame]) < 0:
                truncated += 1
                break
            label, frame = block[0] or block[layout.port], parse_number(block[layout.frame])
            host = np.nan if layout.host_s is None else (
                parse_number(block[layout.host_s]) + 1e-9 * parse_number(block[layout.host_ns]))
            frame_of_row = frame if frame_of_row is None else frame_of_row
            host_of_row = host if np.isnan(host_of_row) else host_of_row
            samples.setdefault(label, []).append({
                "frame": frame, "host": host, "state": block[layout.status],
                "values": [parse_number(v) for v in block[layout.pose:layout.pose + 8]]})
            seen.add(label)
            pos = end
        for label in samples.keys() - seen:
            if frame_of_row is not None:
                samples[label].append({"frame": frame_of_row, "host": host_of_row, "state": "Missing",
                                       "values": [np.nan] * 8})
    if not samples:
        raise EndoError(f"{path}: no CAPI tool blocks found under the '#Tools' header")
    if truncated:
        warnings.warn(f"{path}: dropped {truncated} incomplete tool block(s)", stacklevel=3)
    if bad_counts:
        warnings.warn(f"{path}: skipped {bad_counts} row(s) whose tool count is not a whole number >= 0", stacklevel=3)
    streams = {}
    for label, rows in samples.items():
        frame = np.array([r["frame"] for r in rows])
        values = np.array([r["values"] for r in rows])
        status = np.array([r["state"] for r in rows], dtype=object)
        T, ok = poses_from_quat(values[:, 0:4], values[:, 4:7], statuses_ok(status), source=f"{path} {label}")
        host = np.array([r["host"] for r in rows], dtype=np.float64)
        # A fork's host clock (seconds + nanoseconds) times its samples as the NDI Track Time column does.
        timed_by_host = layout.host_s is not None and bool(np.isfinite(host).any())
        meta = {"label": label, "format": "ndi_capi", "source": str(path), "truncated_blocks": truncated,
                "time_source": "host_time" if timed_by_host else "frame"}
        streams[label] = finish_stream(label, host if timed_by_host else frame / float(rate_hz), T, ok, status,
                                       np.where(ok, values[:, 7], np.nan), frame.astype(np.int64), meta, str(path))
    return streams
