"""The session manifest ``session.toml`` (docs/artifacts.md, "Session"): parsing and per-entry validation.

Every problem found is collected, not raised one at a time, so a user fixes a broken manifest in one pass.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from endocal.artifacts import read_toml
from endocal.errors import EndoError
from endocal.plus_video import is_plus_video
from endocal.validation import sequence_problems, session_problems

SESSION_SCHEMA_VERSION = 1
SPLITS = ("train", "val", "test")
SIDES = ("left", "right")
PHASES = ("pre", "intra", "post")


@dataclass(frozen=True)
class SequenceEntry:
    """One ``[[sequence]]`` of a session: paths are absolute (resolved against the TOML's folder)."""

    id: str
    specimen: str
    video: Path
    tracker: Path
    tool: str
    frame_times: Path | None = None
    reference_tool: str | None = None
    side: str = ""
    phase: str = ""
    format: str = "auto"  # tracker log format (endocal.tracking.read_tracker's fmt)
    columns: str = ""  # generic CSV column order, e.g. "t tx ty tz qw qx qy qz"
    position_scale: float = 1.0  # generic CSV / TUM positions to mm (1000 for metres; TUM's default, its unit)
    time_scale: float = 1.0  # generic CSV / TUM times to s (1e-9 for nanoseconds)
    time_offset: float | None = None  # s; this sequence's tracker = capture + offset, instead of handeye.json's
    rate_hz: float | None = None  # the tracker's rate, for NDI logs timed by their frame counter (default 60 Hz)

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "specimen": self.specimen, "video": str(self.video), "tracker": str(self.tracker),
                "tool": self.tool, "frame_times": None if self.frame_times is None else str(self.frame_times),
                "reference_tool": self.reference_tool, "side": self.side, "phase": self.phase,
                "format": self.format, "columns": self.columns, "position_scale": self.position_scale,
                "time_scale": self.time_scale, "time_offset": self.time_offset, "rate_hz": self.rate_hz}

    def tracker_options(self) -> dict[str, Any]:
        """Keyword arguments of ``endocal.tracking.read_tracker`` for this sequence's log (besides the tools)."""
        from endocal.tracking.read import format_options

        return format_options(self.format, self.columns, self.position_scale, self.time_scale, self.rate_hz)


@dataclass
class Session:
    """A parsed session: name, specimen split, sequences, the raw calibration table, and every problem found.

    ``problems`` holds ``(sequence id or "", message)`` pairs; an entry named there is broken and is not in
    ``sequences``.
    """

    path: Path
    name: str
    split: dict[str, list[str]]
    sequences: list[SequenceEntry]
    calibration: dict[str, Any] = field(default_factory=dict)
    problems: list[tuple[str, str]] = field(default_factory=list)

    def split_of(self, specimen: str) -> str | None:
        """The split ("train" | "val" | "test") a specimen belongs to, or None."""
        for name, specimens in self.split.items():
            if specimen in specimens:
                return name
        return None

    def sequences_in(self, split: str) -> list[SequenceEntry]:
        """The (valid) sequences whose specimen is in ``split``, in manifest order."""
        return [s for s in self.sequences if self.split_of(s.specimen) == split]

    def raise_problems(self, what: str = "session") -> None:
        """Raise one EndoError listing every problem (one per line), if there are any."""
        if self.problems:
            raise EndoError(format_problems(self.path, self.problems, what))


def format_problems(path: Path | str, problems: list[tuple[str, str]], what: str = "session") -> str:
    """The message of the one EndoError that reports all problems of a session, one per line; it names
    ``--skip-bad`` only where every problem is a sequence's (that flag leaves sequences out, nothing else)."""
    skip = what == "session" and all(seq for seq, _ in problems)
    hint = "fix them (or leave those sequences out: build-dataset --skip-bad)" if skip else "fix them"
    lines = [f"{what} {path}: {len(problems)} problem(s); {hint}:"]
    lines += [f"  - {seq + ': ' if seq else ''}{msg}" for seq, msg in problems]
    return "\n".join(lines)


def _str(entry: dict[str, Any], key: str, problems: list[str], required: bool = True) -> str:
    value = entry.get(key, "")
    if not isinstance(value, str):
        problems.append(f"'{key}' must be a string, got {value!r}")
        return ""
    if required and not value.strip():
        problems.append(f"'{key}' is missing")
    return value.strip()


def _file(root: Path, rel: str, key: str, problems: list[str]) -> Path:
    if "\0" in rel:  # no file system takes it (os.stat raises ValueError)
        problems.append(f"{key} {rel!r} holds a NUL character; give the file's path")
        return root
    path = (root / rel).resolve() if rel else root
    if rel and not path.is_file():
        problems.append(f"{key} {path} does not exist")
    return path


def _number(entry: dict[str, Any], key: str, problems: list[str], default: float | None) -> float | None:
    value = entry.get(key, default)
    if value is default:
        return default
    if isinstance(value, bool) or not isinstance(value, int | float) or value != value or abs(value) == float("inf"):
        problems.append(f"'{key}' must be a number, got {value!r}")
        return default
    return float(value)


def _tracker_keys(entry: dict[str, Any], problems: list[str]) -> dict[str, Any]:
    """The sequence's tracker-format keys and time offset, checked (``SequenceEntry`` fields)."""
    from endocal.tracking.read import format_key_problems

    fmt = (_str(entry, "format", problems, required=False) or "auto").strip().lower()
    given = {"columns": _str(entry, "columns", problems, required=False) or None,
             "position_scale": _number(entry, "position_scale", problems, None),
             "time_scale": _number(entry, "time_scale", problems, None),
             "rate_hz": _number(entry, "rate_hz", problems, None)}
    problems += format_key_problems(fmt, given, lambda key: "format" if key == "format" else f"'{key}'")
    position_scale = given["position_scale"] or (1000.0 if fmt == "tum" else 1.0)
    return {"format": fmt, "columns": given["columns"] or "", "position_scale": position_scale,
            "time_scale": given["time_scale"] or 1.0, "time_offset": _number(entry, "time_offset", problems, None),
            "rate_hz": given["rate_hz"]}


def _parse_split(raw_split: Any, problems: list[tuple[str, str]]) -> tuple[dict[str, list[str]], dict[str, str]]:
    """The ``[split]`` table: specimens per split and the split that owns each specimen."""
    split: dict[str, list[str]] = {}
    for name in SPLITS:
        specimens = raw_split.get(name, []) if isinstance(raw_split, dict) else []
        if not isinstance(specimens, list) or not all(isinstance(s, str) for s in specimens):
            problems.append(("", f"[split] {name} must be a list of specimen names"))
            specimens = []
        split[name] = list(specimens)
    for name in raw_split if isinstance(raw_split, dict) else []:
        if name not in SPLITS:
            problems.append(("", f"[split] has an unknown split {name!r}; use {', '.join(SPLITS)}"))
    owner: dict[str, str] = {}
    for name in SPLITS:
        for specimen in split[name]:
            if specimen in owner:
                problems.append(("", f"specimen {specimen!r} is in both split {owner[specimen]} and {name}"))
            owner.setdefault(specimen, name)
    return split, owner


def _parse_entry(root: Path, entry: dict[str, Any], owner: dict[str, str], seen: set[str],
                 errs: list[str]) -> SequenceEntry | None:
    """One ``[[sequence]]`` table; its problems are appended to ``errs`` (then None is returned)."""
    seq_id = _str(entry, "id", errs)
    if seq_id in seen:
        errs.append("id is used by another sequence; ids must be unique")
    seen.add(seq_id)
    specimen = _str(entry, "specimen", errs)
    if specimen and specimen not in owner:
        errs.append(f"specimen {specimen!r} is in no split; add it to [split] train, val or test")
    video_rel = _str(entry, "video", errs)
    video = _file(root, video_rel, "video", errs)
    # A PLUS tracked video buffer (.igs.mha) is its own tracker log.
    tracker_rel = _str(entry, "tracker", errs, required=not is_plus_video(video_rel)) or video_rel
    tracker = _file(root, tracker_rel, "tracker log", errs) if tracker_rel != video_rel else video
    frame_times_rel = _str(entry, "frame_times", errs, required=False)
    frame_times = _file(root, frame_times_rel, "frame times", errs) if frame_times_rel else None
    tool = _str(entry, "tool", errs)
    reference_tool = _str(entry, "reference_tool", errs, required=False) or None
    side = _str(entry, "side", errs, required=False)
    if side and side not in SIDES:
        errs.append(f"side {side!r} is not one of {', '.join(SIDES)}")
    phase = _str(entry, "phase", errs, required=False)
    if phase and phase not in PHASES:
        errs.append(f"phase {phase!r} is not one of {', '.join(PHASES)}")
    tracker_keys = _tracker_keys(entry, errs)
    if errs:
        return None
    return SequenceEntry(seq_id, specimen, video, tracker, tool, frame_times, reference_tool, side, phase,
                         **tracker_keys)


def load_session(path: str | os.PathLike, strict: bool = True) -> Session:
    """Parse and check a ``session.toml``: every sequence entry, the split, and that the files named exist.

    With ``strict`` a session with any problem raises one EndoError listing them all; otherwise the problems are
    returned in ``Session.problems`` and broken entries are left out of ``Session.sequences``.
    """
    path = Path(path)
    doc = read_toml(path, "session manifest", "write one (docs/artifacts.md) or run endo simulate")
    version = doc.get("schema_version", SESSION_SCHEMA_VERSION)
    if not isinstance(version, int) or version > SESSION_SCHEMA_VERSION:
        raise EndoError(f"{path} has schema_version {version!r}; this endo reads up to {SESSION_SCHEMA_VERSION}")
    root = path.parent.resolve()
    problems: list[tuple[str, str]] = [("", p) for p in session_problems(doc)]
    split, owner = _parse_split(doc.get("split", {}), problems)

    raw_sequences = doc.get("sequence", [])
    if not isinstance(raw_sequences, list) or not raw_sequences:
        problems.append(("", "no [[sequence]] entries; add one per recorded video"))
        raw_sequences = []
    sequences: list[SequenceEntry] = []
    seen: set[str] = set()
    for number, entry in enumerate(raw_sequences, start=1):
        seq_id = entry.get("id") if isinstance(entry, dict) else None
        label = seq_id if isinstance(seq_id, str) and seq_id.strip() else f"[[sequence]] #{number}"
        if not isinstance(entry, dict):
            problems.append((label, "is not a table"))
            continue
        errs = sequence_problems(entry)  # an entry with an unknown key or an unsafe name is broken
        parsed = _parse_entry(root, entry, owner, seen, errs)
        problems += [(label, e) for e in errs]
        if parsed is not None:
            sequences.append(parsed)

    # A split is empty when no entry at all names one of its specimens (broken entries still count here: their
    # own problems are reported above).
    named = {e.get("specimen") for e in raw_sequences if isinstance(e, dict) and isinstance(e.get("specimen"), str)}
    for name in SPLITS:
        if not any(s in named for s in split[name]):
            problems.append(("", f"split {name!r} has no sequences; list a specimen that has recordings"))

    session = Session(path=path, name=str(doc.get("name", path.stem)), split=split, sequences=sequences,
                      calibration=doc["calibration"] if isinstance(doc.get("calibration"), dict) else {},
                      problems=problems)
    if strict:
        session.raise_problems()
    return session
