"""Hypothesis fuzzing of every tracker reader and the frame-times sidecar: any bytes end in a result or an EndoError.

Each reader gets >= 500 examples: files built from its own format's pieces (headers, well-formed rows, numbers
that are huge, negative, NaN, inf, words where numbers belong, cut-off rows, Latin-1 bytes, a BOM) so that most
examples reach deep into the parser rather than failing on the first line. Warnings are allowed (they are how a
reader reports dropped rows); any other exception fails the test.
"""

from __future__ import annotations

import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from endocal.errors import EndoError
from endocal.tracking import read_tracker
from endocal.tracking.generic import read_generic_csv
from endocal.tracking.ndi_capi import read_ndi_capi_csv
from endocal.tracking.ndi_track import read_ndi_track_csv
from endocal.tracking.ndi_track_rows import _classify, _read_alone, parse_rows
from endocal.tracking.plus import read_plus_sequence
from endocal.video import read_frame_times

FUZZ = settings(max_examples=500, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

NUMBERS = st.one_of(
    st.sampled_from(["0", "1", "-1", "0.5", "1e300", "-1e300", "1e200", "nan", "inf", "-inf", "NaN", "-3.697314E28",
                     "9" * 30, "", " ", "abc", "1,5", "0x10", "-0", "1e-320", "+3"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-(2**70), 2**70).map(str),
)
WORDS = st.sampled_from(["OK", "Missing", "Disabled", "Port 0x01: Endoscope s/n:3E4C880C", "Endoscope", "Probe",
                         "", "[/bold]", "é", "Time", "Face", "1"])
FIELDS = st.one_of(NUMBERS, WORDS)
JUNK = st.binary(max_size=40)


_SCRATCH = tempfile.TemporaryDirectory(prefix="endo_fuzz_")  # one file per suffix, rewritten by each example


def _write(data: bytes, suffix: str) -> Path:
    path = Path(_SCRATCH.name) / f"log{suffix}"
    path.write_bytes(data)
    return path


def _lines(rows: list[list[str]], header: str | None, junk: bytes, bom: bool) -> bytes:
    text = "\n".join(([header] if header else []) + [",".join(r) for r in rows])
    return (b"\xef\xbb\xbf" if bom else b"") + text.encode("utf-8") + junk


def _ends_well(read, path: Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            streams = read(path)
        except EndoError as err:
            assert str(err)
            return
    for stream in streams.values():
        assert np.all(np.diff(stream.times) > 0)
        ok = stream.ok
        assert np.all(np.isfinite(stream.T_tracker_tool[ok]))
        assert np.all(np.abs(stream.T_tracker_tool[ok, :3, 3]) <= 2e4)


NDI_ROW = st.builds(
    lambda n, label, frame, time, face, state, pose, markers, tail: [n, label, frame, time, face, state, *pose,
                                                                     markers, *tail],
    st.one_of(st.just("1"), NUMBERS), WORDS, NUMBERS, NUMBERS, st.sampled_from(["1", "0", "x"]),
    WORDS, st.lists(NUMBERS, min_size=8, max_size=8), st.sampled_from(["0", "1", "-1", "nan", "inf", "1e300"]),
    st.lists(FIELDS, max_size=6))
NDI_HEADER = st.sampled_from([None, "#Tools,Tool,Frame,Time [sec],Face,State,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error,Markers",
                              "#Tools,Tool,Frame,Face,State,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error,Markers", "Tool,Face", ""])
VALID_NDI = ["1", "Port 0x01: Endoscope s/n:1", "7", "100.25", "1", "OK", "1", "0", "0", "0", "10", "20", "-300",
             "0.1", "0"]


@FUZZ
@given(st.lists(st.one_of(NDI_ROW, st.just(VALID_NDI)), max_size=12), NDI_HEADER, JUNK, st.booleans())
def test_ndi_track_reader_raises_only_endo_errors(rows, header, junk, bom):
    path = _write(_lines(rows, header, junk, bom), ".csv")
    _ends_well(read_ndi_track_csv, path)


def _blocks_one_by_one(lines: list[str]):
    """Every row through the per-row parser: what the layout-grouped fast path must reproduce."""
    data, state = _classify(lines)
    numbers = (np.flatnonzero(data) + 1).tolist()
    has_time = {n: (None, True, False)[int(state[n - 1])] for n in numbers}
    blocks = parse_rows([])
    parts: list = []
    _read_alone(lines, numbers, has_time, blocks, parts)
    return blocks, parts


def _regular_row(frame: int, label: str, state: str, values: list[float], markers: int) -> str:
    fields = ["1", label, str(frame), f"{100 + frame / 60:.6f}", "1", state] + [repr(v) for v in values]
    return ",".join(fields + ["0.1", str(markers)] + ["OK", "1", "2", "3"] * markers)


@FUZZ
@given(st.lists(st.tuples(st.integers(0, 10**6), st.sampled_from(["Port 0x01: A", "Port 0x02: Bb", "x" * 40]),
                          st.sampled_from(["OK", "Missing", "Partially Out of Volume"]),
                          st.lists(st.floats(-1e6, 1e6), min_size=7, max_size=7), st.integers(0, 2)),
                min_size=1, max_size=30),
       st.booleans())
def test_ndi_track_grouped_parse_equals_row_by_row(rows, with_header):
    lines = (["#Tools,Tool,Frame,Time [sec],Face,State,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error,Markers"] if with_header else [])
    lines += [_regular_row(*row) for row in rows]
    fast = parse_rows(lines)
    slow, parts = _blocks_one_by_one(lines)
    expected = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    order = np.lexsort((expected.pop("order"), expected["row"]))
    assert fast.dropped == slow.dropped and fast.bad_count == slow.bad_count
    for key, value in expected.items():
        got = getattr(fast, key)
        if value.dtype == object:
            assert got.tolist() == value[order].tolist()
        else:
            np.testing.assert_array_equal(got, value[order])


CAPI_STANDARD = "#Tools,ToolInfo,Frame#,PortHandle,Face#,TransformStatus,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error,Markers"
CAPI_FORK = "Sample:,Hour,Minutes,Seconds,ms,Xa,Ya,Za,qoa,qxa,qya,qza,Xb,Yb,Zb,qob,qxb,qyb,qzb"
CAPI_ROW = st.lists(FIELDS, min_size=0, max_size=24)
VALID_CAPI = ["1", "Endo", "10", "0A", "1", "OK", "1", "0", "0", "0", "1", "2", "3", "0.1", "0"]
VALID_FORK = ["1", "10", "5", "3", "250", "1", "2", "3", "1", "0", "0", "0", "0", "0", "0", "0", "0", "0", "0"]


@FUZZ
@given(st.lists(st.one_of(CAPI_ROW, st.just(VALID_CAPI), st.just(VALID_FORK)), max_size=10),
       st.sampled_from([CAPI_STANDARD, CAPI_FORK, "Sample:,Hour,Minutes,Seconds,ms,Xa", "Test Date,x", None]),
       JUNK, st.booleans())
def test_ndi_capi_reader_raises_only_endo_errors(rows, header, junk, bom):
    path = _write(_lines(rows, header, junk, bom), ".csv")
    _ends_well(read_ndi_capi_csv, path)


PLUS_FIELD = st.builds(
    lambda frame, name, sep, value: f"Seq_Frame{frame}_{name} {sep} {value}",
    st.sampled_from(["0000", "0001", "0002", "12", "x"]),
    st.sampled_from(["ProbeToTrackerTransform", "ProbeToTrackerTransformStatus", "Timestamp", "UnfilteredTimestamp",
                     "FrameNumber", "StylusToReferenceTransform"]),
    st.sampled_from(["=", ":="]),
    st.one_of(st.lists(NUMBERS, min_size=0, max_size=17).map(" ".join), WORDS,
              st.just("1 0 0 10 0 1 0 20 0 0 1 30 0 0 0 1"), st.just("-1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1")))


@FUZZ
@given(st.lists(PLUS_FIELD, max_size=15), st.sampled_from(["ObjectType = Image", "NRRD0004", ""]), JUNK,
       st.sampled_from([".igs.mha", ".igs.nrrd"]))
def test_plus_reader_raises_only_endo_errors(fields, first, junk, suffix):
    text = "\n".join([first] + fields + ["ElementDataFile = LOCAL"])
    path = _write(text.encode("utf-8") + junk, suffix)
    _ends_well(read_plus_sequence, path)


GENERIC_ROW = st.lists(NUMBERS, min_size=0, max_size=10).map(lambda r: " ".join(r))
VALID_TUM = "100.5 1 2 3 0 0 0 1"


@FUZZ
@given(st.lists(st.one_of(GENERIC_ROW, st.just(VALID_TUM), WORDS), max_size=12),
       st.sampled_from(["t tx ty tz qx qy qz qw", "t tx ty tz qw qx qy qz status", "frame t tx ty tz qw qx qy qz rms"]),
       JUNK, st.booleans())
def test_generic_and_tum_readers_raise_only_endo_errors(rows, columns, junk, bom):
    path = _write((b"\xef\xbb\xbf" if bom else b"") + "\n".join(rows).encode("utf-8") + junk, ".tum")
    _ends_well(lambda p: read_generic_csv(p, columns), path)
    _ends_well(read_tracker, path)  # format detection (TUM) too


@FUZZ
@given(st.lists(st.tuples(NUMBERS, NUMBERS).map(",".join) | WORDS, max_size=12),
       st.sampled_from(["frame,time", "frame, time", "time,frame", ""]), JUNK, st.booleans())
def test_frame_times_reader_raises_only_endo_errors(rows, header, junk, bom):
    path = _write((b"\xef\xbb\xbf" if bom else b"") + "\n".join([header] + rows).encode("utf-8") + junk, ".csv")
    try:
        frames, times = read_frame_times(path)
    except EndoError as err:
        assert str(err)
        return
    assert np.all(np.diff(frames) > 0) and np.all(np.diff(times) > 0) and np.all(np.isfinite(times))


@pytest.mark.parametrize("reader", [read_ndi_track_csv, read_ndi_capi_csv, read_plus_sequence, read_tracker])
def test_empty_and_binary_files(reader, tmp_path):
    for name, data in (("empty.csv", b""), ("binary.csv", bytes(range(256)) * 4), ("bom.csv", b"\xef\xbb\xbf")):
        path = tmp_path / name
        path.write_bytes(data)
        _ends_well(reader, path)
