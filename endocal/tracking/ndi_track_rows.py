"""The rows of an NDI Track CSV as tool blocks: arrays of label, frame, time, state and pose values per block.

Rows that share a layout (Time column or not, tool count, marker count of each block, hence field count) are parsed
together by ``numpy.loadtxt`` with one structured dtype, which reads about ten times faster than splitting each row
in Python; a row that does not fit its group's layout (an incomplete block, a word where a number belongs, another
tool count) is parsed alone, block by block, with the same rules.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

_N_VALUES = 8  # Q0 Qx Qy Qz Tx Ty Tz Error
_CHUNK = 100_000  # rows per loadtxt call: bounds the memory of the fixed-width string columns


@dataclass
class Blocks:
    """Tool blocks in file order: ``row`` (1-based line number), ``label``, ``frame``, ``time`` (NaN without a Time
    column), ``state`` and ``values`` (N, 8): Q0 Qx Qy Qz Tx Ty Tz Error. ``dropped`` lists the lines whose last block
    was incomplete; ``bad_count`` the lines whose tool count is not a whole number >= 0."""

    row: np.ndarray
    label: np.ndarray
    frame: np.ndarray
    time: np.ndarray
    state: np.ndarray
    values: np.ndarray
    dropped: list[int] = field(default_factory=list)
    bad_count: list[int] = field(default_factory=list)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _fields(line: str) -> list[str]:
    # Trailing empty fields stay: a missing last marker is written 'Missing,,,' and closes a whole block.
    return [f.strip() for f in line.split(",")]


def _whole(text: str) -> int | None:
    """``int(float(text))`` where that is a finite number, else None."""
    try:
        value = float(text)
    except ValueError:
        return None
    return int(value) if np.isfinite(value) and abs(value) < 2**62 else None


def _parse_block(fields: list[str], pos: int, has_time: bool | None) -> tuple[tuple | None, int, int]:
    """One tool block at ``fields[pos]``: ((label, frame, time, state, values, markers) or None if incomplete, next
    position, position of its State field)."""
    if has_time is None:
        # Without a header: State (a word) sits at +3 without the Time column, Face (a number) with it.
        has_time = pos + 3 < len(fields) and _is_number(fields[pos + 3])
    state_at = pos + (4 if has_time else 3)
    pose_end = state_at + 1 + _N_VALUES + 1
    if pose_end > len(fields):
        return None, len(fields), state_at
    n_markers, frame = _whole(fields[pose_end - 1]), _whole(fields[pos + 1])
    try:
        values = tuple(float(v) for v in fields[state_at + 1:pose_end - 1])
        time = float(fields[pos + 2]) if has_time else np.nan
    except ValueError:
        return None, len(fields), state_at
    if n_markers is None or frame is None or n_markers < 0 or pose_end + 4 * n_markers > len(fields):
        return None, len(fields), state_at
    return (fields[pos], frame, time, fields[state_at], values, n_markers), pose_end + 4 * n_markers, state_at


def _parse_row(fields: list[str], has_time: bool | None) -> tuple[list[tuple], list[int], bool, bool]:
    """Blocks of one data row, the State position of each, whether a block was incomplete, whether the tool count
    was bad."""
    n_tools = _whole(fields[0])
    if n_tools is None or n_tools < 0:
        return [], [], False, True
    blocks, states, pos = [], [], 1
    for _ in range(n_tools):
        block, pos, state_at = _parse_block(fields, pos, has_time)
        if block is None:
            return blocks, states, True, False
        blocks.append(block)
        states.append(state_at)
    return blocks, states, False, False


def _layout_dtype(states: list[int], has_time: bool, width: int) -> tuple[list[int], np.dtype]:
    """Columns and structured dtype that ``loadtxt`` reads a layout's rows with (tool count, then per block label,
    frame, time, state, the 8 values and the marker count); words are ``width`` characters wide."""
    columns: list[tuple[int, str, str]] = [(0, "n", "f8")]
    for b, state_at in enumerate(states):
        label_at = state_at - (4 if has_time else 3)
        columns += [(label_at, f"label{b}", f"U{width}"), (label_at + 1, f"frame{b}", "f8")]
        if has_time:
            columns.append((label_at + 2, f"time{b}", "f8"))
        columns.append((state_at, f"state{b}", f"U{width}"))
        columns += [(state_at + 1 + k, f"v{b}_{k}", "f8") for k in range(_N_VALUES)]
        columns.append((state_at + 1 + _N_VALUES, f"markers{b}", "f8"))
    columns.sort()
    return [c[0] for c in columns], np.dtype([(name, kind) for _, name, kind in columns])


def _read_group(lines: list[str], numbers: np.ndarray, blocks: list[tuple], states: list[int],
                has_time: bool) -> tuple[list[dict[str, np.ndarray]], list[int]]:
    """Rows of one layout (the template row's ``blocks`` and their ``states``) read at once: per block position a
    dict of arrays, and the line numbers that do not fit the layout."""
    out: list[dict[str, np.ndarray]] = []
    misfits: list[int] = []
    for start in range(0, len(numbers), _CHUNK):
        chunk = numbers[start:start + _CHUNK]
        read, rest = _read_chunk([lines[i - 1] for i in chunk.tolist()], chunk, blocks, states, has_time)
        out += read
        misfits += rest
    return out, misfits


def _read_chunk(text: list[str], rows: np.ndarray, blocks: list[tuple], states: list[int],
                has_time: bool) -> tuple[list[dict[str, np.ndarray]], list[int]]:
    # Words a little wider than the template row's: wide enough for every usual row, narrow enough to parse fast.
    width = 8 + max([len(w) for block in blocks for w in (block[0], block[3], "Missing")])
    columns, dtype = _layout_dtype(states, has_time, width)
    try:
        table = np.loadtxt(text, delimiter=",", usecols=columns, dtype=dtype, comments=None, quotechar=None,
                           ndmin=1)
    except ValueError:
        return [], rows.tolist()
    fits = table["n"] == len(blocks)
    for b, block in enumerate(blocks):
        fits &= table[f"markers{b}"] == block[5]
        fits &= np.abs(table[f"frame{b}"]) < 2**62  # also False for NaN
    n = int(fits.sum())
    out = []
    for b, block in enumerate(blocks):
        labels, cut_label = _words(table[f"label{b}"][fits], [block[0]], width)
        status, cut_state = _words(table[f"state{b}"][fits], [block[3], "OK", "Missing"], width)
        out.append({"row": rows[fits], "order": np.full(n, b), "label": labels,
                    "frame": np.trunc(table[f"frame{b}"][fits]),
                    "time": table[f"time{b}"][fits] if has_time else np.full(n, np.nan),
                    "state": status, "values": np.stack([table[f"v{b}_{k}"][fits] for k in range(_N_VALUES)], axis=1),
                    "cut": cut_label | cut_state})
    # A word as long as its column may have been cut short: such rows are read alone.
    cut = np.zeros(n, bool)
    for part in out:
        cut |= part.pop("cut")
    out = [{key: value[~cut] for key, value in part.items()} for part in out]
    return out, sorted(rows[~fits].tolist() + rows[fits][cut].tolist())


def _words(column: np.ndarray, common: list[str], width: int) -> tuple[np.ndarray, np.ndarray]:
    """A fixed-width string column as an object array of stripped words, and where a word may have been cut short.

    The ``common`` words (the template row's) are found by comparison; only the other values are sorted out."""
    words = np.empty(column.size, dtype=object)
    rest = np.ones(column.size, bool)
    for word in dict.fromkeys(common):
        match = column == word
        words[match] = word
        rest &= ~match
    cut = np.zeros(column.size, bool)
    if rest.any():
        vocabulary, codes = np.unique(column[rest], return_inverse=True)
        words[rest] = np.array([str(w).strip() for w in vocabulary], dtype=object)[codes.ravel()]
        cut[rest] = np.char.str_len(column[rest]) >= width
    return words, cut


def _read_alone(lines: list[str], numbers: list[int], has_time: dict[int, bool | None], blocks: Blocks,
                parts: list[dict[str, np.ndarray]]) -> None:
    """Rows parsed one by one (those no group read): their blocks appended to ``parts``, problems to ``blocks``."""
    found: list[tuple] = []
    for number in numbers:
        row, _, incomplete, bad = _parse_row(_fields(lines[number - 1]), has_time[number])
        found += [(number, b, *block) for b, block in enumerate(row)]
        if incomplete:
            blocks.dropped.append(number)
        if bad:
            blocks.bad_count.append(number)
    if found:
        cols = list(zip(*found, strict=True))
        parts.append({"row": np.asarray(cols[0], np.int64), "order": np.asarray(cols[1]),
                      "label": np.asarray(cols[2], object), "frame": np.asarray(cols[3], np.float64),
                      "time": np.asarray(cols[4], np.float64), "state": np.asarray(cols[5], object),
                      "values": np.asarray(cols[6], np.float64).reshape(-1, _N_VALUES)})


def parse_rows(lines: list[str]) -> Blocks:
    """Every tool block of an NDI Track CSV's lines, in file order (see the module docstring).

    A header line (first field not a number) says whether the rows after it carry the Time column; without one
    the layout is guessed per block. Rows with a tool count that is not a whole number >= 0 (NDI writes -1 when the
    tracker reported nothing) are listed in ``bad_count``; incomplete blocks in ``dropped``.
    """
    data, state = _classify(lines)
    numbers = np.flatnonzero(data) + 1
    state = state[numbers - 1]
    commas = np.array([lines[i - 1].count(",") for i in numbers.tolist()], np.int64)
    alone = numbers[state == 0].tolist()
    keys, group_of = np.unique((state * (int(commas.max(initial=0)) + 1) + commas)[state > 0], return_inverse=True)
    parts: list[dict[str, np.ndarray]] = []
    for g, key in enumerate(keys.tolist()):
        layout = key // (int(commas.max(initial=0)) + 1)
        members = numbers[state > 0][group_of.ravel() == g]
        template, states, incomplete, bad = _parse_row(_fields(lines[members[0] - 1]), layout == 1)
        if incomplete or bad or not template:
            alone += members.tolist()
            continue
        read, misfits = _read_group(lines, members, template, states, layout == 1)
        parts += read
        alone += misfits
    blocks = Blocks(*(np.empty(0) for _ in range(6)))
    has_time = dict(zip(numbers.tolist(), [(None, True, False)[k] for k in state.tolist()], strict=True))
    _read_alone(lines, sorted(alone), has_time, blocks, parts)
    blocks.dropped.sort()
    blocks.bad_count.sort()
    if parts:
        joined = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
        order = np.lexsort((joined.pop("order"), joined["row"]))
        for key, value in joined.items():
            setattr(blocks, key, value[order])
    return blocks


def _classify(lines: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Per line: whether it is a data row, and the layout the headers above it declare (0: none yet, the layout is
    guessed per block; 1: rows carry the Time column; 2: they do not)."""
    n = len(lines)
    first = np.array([line[:1] for line in lines], dtype="U1") if n else np.empty(0, "U1")
    data = np.isin(first, list("0123456789-+."))
    declared = np.zeros(n, np.int8)
    for k in np.flatnonzero(~data).tolist():
        head = lines[k].split(",", 1)[0].strip()
        if head and _is_number(head):
            data[k] = True
        elif lines[k].strip(", \t"):
            says = _header_state(lines[k], None)
            declared[k] = 0 if says is None else (1 if says else 2)
    # Each line follows the last header above it that declared a layout.
    last = np.maximum.accumulate(np.where(declared > 0, np.arange(n), -1)) if n else np.zeros(0, np.int64)
    return data, np.where(last >= 0, declared[np.maximum(last, 0)], 0)


def _header_state(line: str, state: bool | None) -> bool | None:
    """Whether rows after this header line carry the Time column (unchanged when the line does not say)."""
    fields = _fields(line)
    if any(f.lower().startswith("time") for f in fields):
        return True
    if any(f.lower() == "face" for f in fields):
        return False
    return state
