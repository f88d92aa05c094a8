"""Generic trajectories (CSV / TUM / EuRoC / ROS exports) with a declared column order.

The caller names every column, e.g. TUM ``"t tx ty tz qx qy qz qw"`` (scalar last) or EuRoC
``"t tx ty tz qw qx qy qz"`` (scalar first); the quaternion order follows from the names, so nothing is guessed.
"""

from __future__ import annotations

import csv
import os
import re
from pathlib import Path

import numpy as np

from endocal.errors import EndoError
from endocal.tracking.samples import finish_stream, poses_from_quat, statuses_ok
from endocal.tracking.stream import PoseStream

KNOWN_COLUMNS = ("t", "tx", "ty", "tz", "qw", "qx", "qy", "qz", "status", "frame", "rms", "_")


def _fields(text: str, count: int) -> list[str] | None:
    """The fields of one row: split on the first of its delimiters (comma, semicolon, tab) that gives at least
    ``count``, else on runs of whitespace, commas and semicolons together; None when neither gives ``count``.
    Splitting on such runs first merged the empty fields of a CSV (a ROS export's blank frame_id) and shifted every
    later column; csv keeps them and strips quotes ("OK", "Partially Out of Volume"). The runs stay for the rows a
    single delimiter does not split (a space-separated row with a stray comma or a trailing comment)."""
    for delimiter in [d for d in (",", ";", "\t") if d in text]:
        fields = [f.strip() for f in next(csv.reader([text], delimiter=delimiter, skipinitialspace=True))]
        if len(fields) >= count:
            return fields
    fields = [f for f in re.split(r"[,;\s]+", text) if f]
    return fields if len(fields) >= count else None


def read_generic_csv(path: str | os.PathLike, columns: str | list[str], tool: str = "tool",
                     time_scale: float = 1.0, position_scale: float = 1.0) -> dict[str, PoseStream]:
    """Read a delimited trajectory whose columns are declared in ``columns`` (names from ``KNOWN_COLUMNS``).

    ``t``, ``tx ty tz`` and ``qw qx qy qz`` are required (``_`` skips a column); times are multiplied by
    ``time_scale`` (1e-9 for nanosecond ROS logs) and positions by ``position_scale`` (1000 for metres). Comma,
    semicolon, tab or space separated; lines starting with ``#`` or not starting with a number (headers) are skipped.
    A ``status`` column gates validity; zero or non-finite quaternions are missing.
    """
    path = Path(path)
    if not path.is_file():
        raise EndoError(f"{path} does not exist")
    names = columns.replace(",", " ").split() if isinstance(columns, str) else list(columns)
    unknown = [n for n in names if n not in KNOWN_COLUMNS]
    missing = [n for n in ("t", "tx", "ty", "tz", "qw", "qx", "qy", "qz") if n not in names]
    if unknown or missing:
        raise EndoError(f"column order {' '.join(names)!r}: unknown {unknown}, missing {missing}; name columns from "
                        f"{', '.join(KNOWN_COLUMNS)}")
    col = {n: k for k, n in enumerate(names) if n != "_"}
    rows = []
    for line in path.read_text(encoding="utf-8-sig", errors="replace").splitlines():
        text = line.strip()
        if not text or text.startswith("#") or not re.match(r"^\"?[-+.\d]", text):
            continue
        if re.search(r"[;\t]", text) and any(re.fullmatch(r"[-+]?\d+,\d+", f.strip())
                                             for f in re.split(r"[;\t]", text)):
            raise EndoError(f"{path}: {text[:40]!r} writes decimal commas (a European locale's export); export it "
                            "again with '.' as the decimal mark")
        fields = _fields(text, len(names))
        if fields is not None:
            rows.append(fields)
    if not rows:
        raise EndoError(f"{path}: no data rows with {len(names)} columns ({' '.join(names)})")

    def numbers(name: str) -> np.ndarray:
        out = np.full(len(rows), np.nan)
        for i, r in enumerate(rows):
            try:
                out[i] = float(r[col[name]])
            except ValueError:
                pass
        return out

    times = numbers("t") * time_scale
    t = np.stack([numbers(n) for n in ("tx", "ty", "tz")], 1) * position_scale
    q = np.stack([numbers(n) for n in ("qw", "qx", "qy", "qz")], 1)
    status = np.array([r[col["status"]] for r in rows] if "status" in col else ["OK"] * len(rows), dtype=object)
    T, ok = poses_from_quat(q, t, statuses_ok(status), source=str(path))
    frame = numbers("frame") if "frame" in col else np.full(len(rows), -1.0)
    rms = numbers("rms") if "rms" in col else np.full(len(rows), np.nan)
    meta = {"label": tool, "format": "generic", "source": str(path), "columns": names}
    return {tool: finish_stream(tool, times, T, ok, status, rms, np.nan_to_num(frame, nan=-1).astype(np.int64),
                                meta, str(path))}
