"""``read_tracker``: one entry point for every tracker log format, with tool selection and a reference tool."""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from endocal import geometry
from endocal.errors import EndoError
from endocal.tracking.stream import PoseStream

FORMATS = ("ndi_track", "ndi_capi", "plus", "csv", "tum")
GENERIC = ("csv", "tum")  # the formats whose columns, units and time scale are the user's to give


def format_key_problems(fmt: str, given: dict[str, object], name: Callable[[str], str]) -> list[str]:
    """What is wrong with a tracker log's format keys: ``fmt`` (auto or one of ``FORMATS``) and those ``given``
    (``columns``, ``position_scale``, ``time_scale``, ``rate_hz``; None for unset). ``name(key)`` is how the
    caller's user writes a key (``'columns'`` in session.toml, ``--columns`` on the command line)."""
    if fmt != "auto" and fmt not in FORMATS:
        # The other keys' rules depend on the format: judged against an unknown one they would only add noise.
        return [f"{name('format')} {fmt!r} is not one of auto, {', '.join(FORMATS)}"]
    problems = []
    for key in ("columns", "position_scale", "time_scale"):
        if given.get(key) is not None and fmt not in GENERIC:
            problems.append(f"{name(key)} applies to generic logs only; set {name('format')} csv (or tum)")
    if fmt == "csv" and not given.get("columns"):
        problems.append(f"{name('format')} csv needs {name('columns')}, e.g. \"t tx ty tz qw qx qy qz\"")
    if given.get("rate_hz") is not None and fmt not in ("auto", "ndi_track", "ndi_capi"):
        problems.append(f"{name('rate_hz')} applies to NDI logs timed by their frame counter, not to format {fmt!r}")
    for key in ("position_scale", "time_scale", "rate_hz"):
        value = given.get(key)
        if isinstance(value, (int, float)) and not (math.isfinite(value) and value > 0):
            problems.append(f"{name(key)} must be a finite number > 0, got {value:g}")
    return problems


def format_options(fmt: str, columns: str = "", position_scale: float | None = None, time_scale: float = 1.0,
                   rate_hz: float | None = None) -> dict[str, object]:
    """``read_tracker``'s keyword arguments (besides the tools) for a log in ``fmt`` with those keys; a generic
    log's positions default to mm, a TUM file's to metres (its format's unit)."""
    options: dict[str, object] = {"fmt": fmt, "rate_hz": rate_hz}
    if fmt in GENERIC:
        default_scale = 1000.0 if fmt == "tum" else 1.0
        options.update(position_scale=default_scale if position_scale is None else position_scale,
                       time_scale=time_scale)
        if columns:
            options["columns"] = columns
    return options


def detect_format(path: str | os.PathLike) -> str:
    """Guess a tracker log's format from its name and first lines (see docs/formats.md)."""
    path = Path(path)
    name = path.name.lower()
    if name.endswith((".mha", ".mhd", ".nrrd")):
        return "plus"
    with open(path, encoding="utf-8-sig", errors="replace") as f:
        head = [f.readline() for _ in range(12)]
    text = "".join(head)
    if not text.strip(" \t\r\n,;\ufeff"):
        raise EndoError(f"{path} is empty; give the tracker log the recording wrote")
    lowered = text.lower()
    if "seq_frame" in lowered or lowered.startswith("objecttype"):
        return "plus"
    if "transformstatus" in lowered or "porthandle" in lowered or "sample:" in lowered or "test date" in lowered:
        return "ndi_capi"
    if "port 0x" in lowered or ("q0" in lowered and "face" in lowered):
        return "ndi_track"
    if name.endswith(".tum") or (head[0].startswith("#") and "qx qy qz qw" in lowered):
        return "tum"
    if all(len(line.split()) == 8 for line in head if line.strip() and not line.startswith("#")):
        # Eight numbers a line are TUM's t tx ty tz qx qy qz qw, EuRoC's scalar-first order, or a lab's own:
        # guessing would turn a 45-degree rotation into a 180-degree one without a word.
        raise EndoError(f"{path}: eight numbers a line but no TUM header ('# timestamp tx ty tz qx qy qz qw'); name "
                        "the format: tum (scalar-last quaternion, metres) or csv with its columns in your order, "
                        "e.g. \"t tx ty tz qw qx qy qz\" (session.toml: format and columns; endo calib handeye: "
                        "--tracker-format and --columns)")
    raise EndoError(f"{path}: not a tracker log endo recognises (NDI Track / CAPI CSV, PLUS .igs.mha/.nrrd, TUM); "
                    f"check the file, or name its format, one of {', '.join(FORMATS)} (session.toml: format; endo "
                    "calib handeye: --tracker-format)")


def _read_format(path: Path, fmt: str, **options) -> dict[str, PoseStream]:
    if fmt == "ndi_track":
        from endocal.tracking.ndi_track import read_ndi_track_csv

        return read_ndi_track_csv(path, **options)
    if fmt == "ndi_capi":
        from endocal.tracking.ndi_capi import read_ndi_capi_csv

        return read_ndi_capi_csv(path, **options)
    if fmt == "plus":
        from endocal.tracking.plus import read_plus_sequence

        return read_plus_sequence(path, **options)
    if fmt in ("csv", "tum"):
        from endocal.tracking.generic import read_generic_csv

        if fmt == "tum":
            options.setdefault("columns", "t tx ty tz qx qy qz qw")
            options.setdefault("position_scale", 1000.0)  # TUM positions are metres by the format's definition
        return read_generic_csv(path, **options)
    raise EndoError(f"unknown tracker format {fmt!r}; use one of {', '.join(FORMATS)} or auto")


def find_tool(streams: dict[str, PoseStream], tool: str, path: str | os.PathLike) -> PoseStream:
    """The stream named ``tool`` (short name or full label, case-insensitive); EndoError listing the tools found."""
    wanted = tool.strip().lower()
    for name, stream in streams.items():
        if wanted in (name.lower(), str(stream.meta.get("label", "")).strip().lower()):
            return stream
    raise EndoError(f"{path}: no tool {tool!r}; tools found: {', '.join(streams) or 'none'}")


def relative_to_reference(stream: PoseStream, reference: PoseStream) -> PoseStream:
    """Poses of ``stream`` in the reference tool's frame: ``T_ref_tool = inv(T_tracker_ref) @ T_tracker_tool``.

    Samples are matched by frame number where both carry one, else by their times rounded to the microsecond
    (the tools of one tracker frame share a time); a sample is OK only where both tools are OK at the same
    frame.
    """
    use_frames = np.all(stream.frame >= 0) and np.all(reference.frame >= 0)
    if use_frames:
        keys_tool, keys_ref = stream.frame, reference.frame
    else:
        keys_tool = np.round(stream.times * 1e6).astype(np.int64)
        keys_ref = np.round(reference.times * 1e6).astype(np.int64)
    index = {int(k): i for i, k in enumerate(keys_ref)}
    match = np.array([index.get(int(k), -1) for k in keys_tool])
    has = match >= 0
    ok = stream.ok & has
    ok[has] &= reference.ok[match[has]]
    T = np.full_like(stream.T_tracker_tool, np.nan)
    if np.any(ok):
        T[ok] = geometry.relative(reference.T_tracker_tool[match[ok]], stream.T_tracker_tool[ok])
    status = stream.status.copy()
    status[stream.ok & ~ok] = "ReferenceMissing"
    meta = dict(stream.meta, reference_tool=reference.tool, matched_by="frame" if use_frames else "time")
    return PoseStream(stream.tool, stream.times.copy(), T, ok, status, stream.rms.copy(), stream.frame.copy(), meta)


def read_tracker(path: str | os.PathLike, fmt: str = "auto", tool: str | None = None,
                 reference_tool: str | None = None, rate_hz: float | None = None, **options) -> dict[str, PoseStream]:
    """Read a tracker log into ``{tool name: PoseStream}``.

    ``fmt`` is ``auto`` (detected from name and content) or one of ``FORMATS``; ``rate_hz`` is the tracker's rate
    for NDI logs timed by their frame counter (NDI Track without a Time column, standard CAPI; None: 60 Hz, ignored by
    formats that carry times); ``options`` go to the format's reader (e.g. ``columns`` for generic CSV). With
    ``tool`` only that tool is returned; with ``reference_tool`` every other tool's poses are relative to it (and
    the reference is dropped). Raises EndoError for an unknown tool (listing those found), or where the tool asked
    for (or a log's only tool) has no OK sample; a log of several tools read without ``tool`` keeps a tool that
    never was OK, as a stream of missing samples.
    """
    path = Path(path)
    if not path.is_file():
        raise EndoError(f"tracker log {path} does not exist")
    fmt = detect_format(path) if fmt == "auto" else fmt
    if rate_hz is not None:
        if fmt not in ("ndi_track", "ndi_capi"):
            raise EndoError(f"{path} is a {fmt} log, which carries its own times: rate_hz applies to NDI logs timed "
                            "by their frame counter; remove it")
        options["rate_hz"] = rate_hz
    if fmt in ("csv", "tum") and tool:
        options.setdefault("tool", tool)  # a one-tool trajectory takes the name it is asked for
    streams = _read_format(path, fmt, **options)
    if not streams:
        raise EndoError(f"{path} holds no tool transforms (an image-only sequence?); give the tracker log")
    if reference_tool:
        reference = find_tool(streams, reference_tool, path)
        if reference.n_ok == 0:
            raise EndoError(f"{path}: reference tool {reference.tool!r} has no OK sample; check it was visible")
        streams = {name: relative_to_reference(s, reference) for name, s in streams.items() if s is not reference}
    if tool:
        selected = find_tool(streams, tool, path)
        streams = {selected.tool: selected}
    if rate_hz is not None and all(s.meta.get("time_source") != "frame" for s in streams.values()):
        warnings.warn(f"{path} has a Time column, which times its samples: rate_hz = {rate_hz:g} is not used",
                      stacklevel=2)
    for name, stream in streams.items():
        if stream.n_ok == 0 and (tool or len(streams) == 1):
            raise EndoError(f"{path}: tool {name!r} has no OK sample in {len(stream)}; was it visible to the tracker?")
    return streams
