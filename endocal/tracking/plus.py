"""PLUS toolkit sequence files (``.igs.mha`` MetaImage, ``.igs.nrrd``): per-frame tool transforms from the header.

Fields (docs/formats.md): ``Seq_Frame0000_ProbeToTrackerTransform = 16 numbers`` (row-major 4x4),
``..._ProbeToTrackerTransformStatus = OK | INVALID``, ``..._Timestamp`` (filtered, used here),
``..._UnfilteredTimestamp`` (host arrival), ``..._FrameNumber``. NRRD writes ``key:=value`` instead of
``key = value``. INVALID frames still hold numbers (identity or a stale pose): status wins.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from endocal.errors import EndoError
from endocal.tracking.samples import check_matrices, finish_stream, parse_number, status_is_ok
from endocal.tracking.stream import PoseStream

_FIELD = re.compile(r"^Seq_Frame(\d+)_(\w+?)\s*(?::=|=)\s*(.*)$")
_TRANSFORM = re.compile(r"^(\w+?)To(\w+?)Transform$")


def _header_lines(path: Path) -> list[str]:
    """Text header lines: MetaImage stops at ``ElementDataFile``, NRRD at the first blank line. Read line by line,
    so a tracked video buffer's pixel block (gigabytes) is never loaded."""
    lines = []
    with open(path, "rb") as f:
        is_nrrd = f.read(4) == b"NRRD"
        f.seek(0)
        for line in f:
            text = line.decode("latin-1").rstrip("\r\n")
            if is_nrrd and not text.strip():
                break
            lines.append(text)
            if text.startswith("ElementDataFile"):
                break
    return lines


def read_plus_sequence(path: str | os.PathLike) -> dict[str, PoseStream]:
    """Read every ``<Tool>To<Frame>Transform`` of a PLUS sequence file into one ``PoseStream`` per tool.

    Tools measured in the tracker frame are named by their first part (``ProbeToTrackerTransform`` -> ``Probe``),
    others by the whole transform name. Times are the filtered ``Timestamp`` (``UnfilteredTimestamp`` only when no
    filtered one exists); a frame without a status field counts as OK, any status other than OK as missing. A file
    with no transform fields (an image-only sequence) gives an empty dict.
    """
    path = Path(path)
    if not path.is_file():
        raise EndoError(f"{path} does not exist")
    frames: dict[int, dict[str, str]] = {}
    for line in _header_lines(path):
        m = _FIELD.match(line.strip())
        if m:
            frames.setdefault(int(m.group(1)), {})[m.group(2)] = m.group(3).strip()
    names = sorted({key for f in frames.values() for key in f if _TRANSFORM.match(key)})
    if not names:
        return {}
    order = sorted(frames)
    time_key = "Timestamp" if any("Timestamp" in f for f in frames.values()) else "UnfilteredTimestamp"
    times = np.array([parse_number(frames[i].get(time_key, "nan")) for i in order])
    numbers = np.array([parse_number(frames[i].get("FrameNumber", "-1")) for i in order])
    frame_no = np.where((numbers >= 0) & (numbers < 2**62), np.nan_to_num(numbers), -1).astype(np.int64)
    if np.all(np.isnan(times)):
        raise EndoError(f"{path}: frames carry no Timestamp; cannot time the tracker samples")
    streams: dict[str, PoseStream] = {}
    for name in names:
        source, target = _TRANSFORM.match(name).groups()
        tool = source if target == "Tracker" else f"{source}To{target}"
        T = np.full((len(order), 4, 4), np.nan)
        status = np.empty(len(order), dtype=object)
        ok = np.zeros(len(order), bool)
        for k, i in enumerate(order):
            fields = frames[i]
            text = fields.get(name)
            status[k] = fields.get(name + "Status", "OK" if text is not None else "Missing")
            if text is None:
                continue
            try:
                values = np.array([float(v) for v in text.split()])
            except ValueError:
                status[k] = "Unreadable"
                continue
            if values.size == 16:
                T[k] = values.reshape(4, 4)
                ok[k] = status_is_ok(status[k])
            else:
                status[k] = f"Unreadable ({values.size} numbers)"
        T, ok = check_matrices(T, ok, f"{path} {name}")
        meta = {"label": name, "format": "plus", "source": str(path), "time_field": time_key}
        streams[tool] = finish_stream(tool, times, T, ok, status, np.full(len(order), np.nan), frame_no, meta,
                                      str(path))
    return streams
