"""Tracker-log readers: real samples (PLUS, NDI Aurora CAPI fork) and hand-made files for every quirk of
docs/formats.md."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from endocal import geometry
from endocal.errors import EndoError
from endocal.tracking import PoseStream, read_tracker
from endocal.tracking.ndi_track import read_ndi_track_csv, write_ndi_track_csv
from endocal.tracking.plus import read_plus_sequence
from endocal.tracking.read import detect_format
from endocal.tracking.samples import normalise_status, short_tool_name, status_is_ok

DATA = Path(__file__).parent / "data"
PLUS = DATA / "plus_sequence_files"
AURORA = DATA / "ndi_aurora_custom_csv" / "NDIdata_snakeravenTest_2_2_21.csv"
INVALID = "-3.697314E28"


def _stream(name: str, times: np.ndarray, seed: int = 0, missing: tuple[int, ...] = ()) -> PoseStream:
    rng = np.random.default_rng(seed)
    n = times.size
    T = geometry.pose6d_to_matrix(np.concatenate([rng.normal(0, 1, (n, 3)), rng.normal(0, 300, (n, 3))], 1))
    ok = np.ones(n, bool)
    ok[list(missing)] = False
    T[~ok] = np.nan
    return PoseStream(name, times, T, ok, np.array(["OK"] * n, object), np.full(n, 0.12), np.full(n, -1), {})


def _pose_errors(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    return (float(np.degrees(geometry.geodesic_angle(T_a, T_b)).max()),
            float(np.linalg.norm(T_a[:, :3, 3] - T_b[:, :3, 3], axis=1).max()))


@pytest.mark.parametrize("with_time", [True, False])
def test_ndi_track_round_trip_reproduces_poses(tmp_path: Path, with_time: bool) -> None:
    times = 1.7e9 + np.arange(120) / 60.0
    endoscope = _stream("Endoscope", times, 0, missing=(5, 6, 40))
    reference = _stream("Reference", times[::3], 1, missing=(2,))
    path = write_ndi_track_csv(tmp_path / "track.csv", [endoscope, reference], with_time=with_time)
    streams = read_tracker(path)
    assert set(streams) == {"Endoscope", "Reference"}
    back = streams["Endoscope"]
    assert back.meta["label"].startswith("Port 0x01: Endoscope s/n:")
    np.testing.assert_array_equal(back.ok, endoscope.ok)
    rot, trans = _pose_errors(back.T_tracker_tool[back.ok], endoscope.T_tracker_tool[endoscope.ok])
    assert rot < 1e-4 and trans < 1e-3
    assert np.all(np.isnan(back.T_tracker_tool[~back.ok]))
    # Without a Time column the reader times frames at 60 Hz from the frame counter.
    assert np.abs(back.times - times).max() < (1e-6 if with_time else 1e-5)
    # The reference is absent from two rows in three: those rows give it missing samples, never poses.
    ref = streams["Reference"]
    assert len(ref) == times.size and ref.n_ok == reference.n_ok
    assert read_tracker(path, tool="Port 0x01: Endoscope s/n:" + back.meta["label"].split(":")[-1])


def _ndi_row(frame: int, state: str, pose: list[str], label: str = "Port 0x01: Endoscope s/n:3E4C880C",
             time: str | None = None, markers: int = 0) -> str:
    block = [label, str(frame)] + ([time] if time is not None else []) + ["1", state, *pose, "0.15", str(markers)]
    block += ["OK", "1.0", "2.0", "3.0"] * markers
    return ",".join(block)


POSE = ["0.7071", "0.7071", "0.0000", "0.0000", "10.0", "-20.0", "-1500.0"]


def test_ndi_track_quirks(tmp_path: Path) -> None:
    header = "#Tools," + ",".join(["Tool,Frame,Face,State,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error,Markers"] * 2)
    ref = "Port 0x02: Reference s/n:AA01"
    rows = [
        "2," + _ndi_row(100, "OK", POSE, markers=3) + "," + _ndi_row(100, "OK", POSE, ref),
        "2," + _ndi_row(101, "Missing", [INVALID] * 7) + "," + _ndi_row(101, "OK", POSE, ref),
        "2," + _ndi_row(102, "OK", [INVALID] * 7) + "," + _ndi_row(102, "OK", POSE, ref),  # OK status, invalid values
        "2," + _ndi_row(103, "Partially Out of Volume", POSE) + "," + _ndi_row(103, "POOV", POSE, ref),
        "1," + _ndi_row(104, "OK", POSE, ref),  # the endoscope is not in this row at all
        "2," + _ndi_row(105, "OK", POSE) + "," + _ndi_row(105, "ok", POSE, ref),
        "2," + _ndi_row(105, "OK", POSE) + "," + _ndi_row(105, "OK", POSE, ref),  # duplicate frame (polled twice)
        "2," + _ndi_row(106, "OK", ["0", "0", "0", "0", "1", "2", "3"]) + "," + _ndi_row(106, "OK", POSE, ref),
        "2," + _ndi_row(107, "OK", POSE) + ",Port 0x02: Reference s/n:AA01,107,1,OK,0.70",  # truncated last row
    ]
    path = tmp_path / "track.csv"
    path.write_text("\n".join([header, *rows]) + "\n")
    assert detect_format(path) == "ndi_track"
    with pytest.warns(UserWarning, match="incomplete"):
        streams = read_ndi_track_csv(path, rate_hz=60.0)
    endo, reference = streams["Endoscope"], streams["Reference"]
    assert endo.meta["dropped_blocks"] == 1 and endo.meta["duplicates_dropped"] == 1
    np.testing.assert_array_equal(endo.frame, [100, 101, 102, 103, 104, 105, 106, 107])
    np.testing.assert_array_equal(endo.ok, [True, False, False, False, False, True, False, True])
    np.testing.assert_allclose(endo.times, endo.frame / 60.0)
    np.testing.assert_array_equal(reference.frame, [100, 101, 102, 103, 104, 105, 106, 107])
    np.testing.assert_array_equal(reference.ok, [True, True, True, False, True, True, True, False])
    # Q0 is the scalar part; a rounded quaternion is renormalised: 90 deg about x.
    np.testing.assert_allclose(endo.T_tracker_tool[0, :3, :3], geometry.rotvec_to_matrix(np.array([np.pi / 2, 0, 0])),
                               atol=1e-4)
    np.testing.assert_allclose(endo.T_tracker_tool[0, :3, 3], [10.0, -20.0, -1500.0])


def test_two_tools_of_one_name_keep_their_labels_and_a_bom_is_read(tmp_path: Path) -> None:
    header = "#Tools," + ",".join(["Tool,Frame,Face,State,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error,Markers"] * 2)
    a, b = "Port 0x01: Endoscope s/n:AAAA", "Port 0x02: Endoscope s/n:BBBB"
    other = ["0.7071", "0.7071", "0.0000", "0.0000", "500.0", "500.0", "-1500.0"]
    rows = [f"2,{_ndi_row(f, 'OK', POSE, a)},{_ndi_row(f, 'OK', other, b)}" for f in (1, 2, 3)]
    path = tmp_path / "two.csv"
    path.write_text("\ufeff" + "\n".join([header, *rows]) + "\n")  # saved by Excel on Windows: a BOM first
    assert detect_format(path) == "ndi_track"
    streams = read_tracker(path)
    assert set(streams) == {a, b}  # neither replaces the other under the short name "Endoscope"
    np.testing.assert_allclose(streams[b].T_tracker_tool[0, :3, 3], [500.0, 500.0, -1500.0])
    with pytest.raises(EndoError, match="no tool 'Endoscope'"):
        read_tracker(path, tool="Endoscope")
    assert read_tracker(path, tool=a)[a].n_ok == 3


def test_eight_columns_without_a_tum_header_are_not_guessed(tmp_path: Path) -> None:
    path = tmp_path / "log.txt"
    path.write_text("0.0 1 2 3 0.9239 0.3827 0 0\n0.1 1 2 3 0.9239 0.3827 0 0\n")  # scalar-first: 45 deg about x
    with pytest.raises(EndoError, match="no TUM header"):
        read_tracker(path)
    s = read_tracker(path, fmt="csv", columns="t tx ty tz qw qx qy qz")["tool"]
    assert np.degrees(geometry.geodesic_angle(s.T_tracker_tool[0, :3, :3], np.eye(3))) == pytest.approx(45, abs=0.01)
    tum = tmp_path / "log.tum"
    tum.write_text("0.0 0.1 0.2 0.3 0 0 0 1\n")
    np.testing.assert_allclose(read_tracker(tum)["tool"].T_tracker_tool[0, :3, 3], [100, 200, 300])  # TUM is metres


def test_numeric_status_flags_mean_ok(tmp_path: Path) -> None:
    path = tmp_path / "flags.csv"
    path.write_text("t,tx,ty,tz,qw,qx,qy,qz,status\n0,1,2,3,1,0,0,0,1\n0.1,1,2,3,1,0,0,0,0\n0.2,1,2,3,1,0,0,0,true\n")
    s = read_tracker(path, fmt="csv", columns="t tx ty tz qw qx qy qz status")["tool"]
    assert s.ok.tolist() == [True, False, True]


def test_ndi_track_time_column_detected_without_header(tmp_path: Path) -> None:
    rows = ["1," + _ndi_row(7, "OK", POSE, time="1700000000.1234567"),
            "1," + _ndi_row(8, "OK", POSE, time="1700000000.1401234")]
    path = tmp_path / "noheader.csv"
    path.write_text("\n".join(rows) + "\n")
    endo = read_tracker(path, fmt="ndi_track")["Endoscope"]
    np.testing.assert_allclose(endo.times, [1700000000.1234567, 1700000000.1401234], rtol=0, atol=1e-6)


def test_status_words_are_case_and_space_insensitive() -> None:
    assert normalise_status("Partially Out of Volume") == normalise_status("PartiallyOutOfVolume") == \
        normalise_status("POOV")
    assert status_is_ok(" ok ") and status_is_ok("Enabled") and not status_is_ok("Too Few Markers")
    assert short_tool_name("Port 0x01: Endoscope s/n:3E4C880C") == "Endoscope"


def test_unknown_tool_lists_tools_and_no_ok_sample_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "t.csv"
    path.write_text("1," + _ndi_row(1, "Missing", [INVALID] * 7) + "\n1," + _ndi_row(2, "Missing", [INVALID] * 7))
    with pytest.raises(EndoError, match="tools found: Endoscope"):
        read_tracker(path, tool="Stylus")
    with pytest.raises(EndoError, match="no OK sample"):
        read_tracker(path, tool="Endoscope")


def test_metres_warning_gives_evidence(tmp_path: Path) -> None:
    times = np.arange(30) / 60.0
    stream = _stream("Endoscope", times)
    stream.T_tracker_tool[:, :3, 3] = np.linspace([0.1, 0.2, -1.4], [0.15, 0.25, -1.3], 30)
    path = write_ndi_track_csv(tmp_path / "m.csv", [stream])
    with pytest.warns(UserWarning, match="look like metres"):
        read_tracker(path)


def test_reference_tool_relative_poses_valid_only_where_both_ok(tmp_path: Path) -> None:
    times = np.arange(20) / 60.0
    tool = _stream("Endoscope", times, 0, missing=(3,))
    ref = _stream("Reference", times, 1, missing=(7,))
    path = write_ndi_track_csv(tmp_path / "r.csv", [tool, ref])
    rel = read_tracker(path, tool="Endoscope", reference_tool="Reference")["Endoscope"]
    expected_ok = tool.ok & ref.ok
    np.testing.assert_array_equal(rel.ok, expected_ok)
    expected = geometry.relative(ref.T_tracker_tool[expected_ok], tool.T_tracker_tool[expected_ok])
    rot, trans = _pose_errors(rel.T_tracker_tool[rel.ok], expected)
    assert rot < 1e-4 and trans < 1e-3
    assert rel.meta["matched_by"] == "frame"


@pytest.mark.parametrize("path", sorted(PLUS.glob("*.igs.*")), ids=lambda p: p.name)
def test_every_plus_sample_parses(path: Path) -> None:
    assert detect_format(path) == "plus"
    streams = read_plus_sequence(path)
    for stream in streams.values():
        assert np.all(np.diff(stream.times) > 0)
        assert np.all(np.isfinite(stream.T_tracker_tool[stream.ok]))
        assert np.all(np.isnan(stream.T_tracker_tool[~stream.ok]))
        assert all(status_is_ok(s) for s in stream.status[stream.ok])


def test_plus_status_wins_over_numbers() -> None:
    probe = read_plus_sequence(PLUS / "TransformInterpolationTest.igs.mha")["Probe"]
    assert np.flatnonzero(~probe.ok).tolist() == [7] and probe.status[7] == "INVALID"
    assert probe.frame[:4].tolist() == [3, 5, 7, 9] and len(probe) == 500  # gaps in frame numbers are kept
    stylus = read_plus_sequence(PLUS / "NwirePhantomFreehandCropped.igs.mha")["Stylus"]
    assert stylus.n_ok == 0 and len(stylus) == 20
    with pytest.raises(EndoError, match="no OK sample"):
        read_tracker(PLUS / "NwirePhantomFreehandCropped.igs.mha", tool="Stylus")


def test_plus_golden_values_and_filtered_timestamps() -> None:
    tool = read_tracker(PLUS / "SyntheticTrackerBuffer20.igs.mha", tool="Tool")["Tool"]
    np.testing.assert_allclose(tool.T_tracker_tool[0, :3, 3], [10, 20, 30])
    np.testing.assert_allclose(tool.T_tracker_tool[1, :3, 3], [10, 20, 31])
    np.testing.assert_allclose(tool.times[:3], [1.0, 1.5, 2.0])
    filtered = read_plus_sequence(PLUS / "TimestampFilteringTest.igs.mha")["IdentityToIdentity"]
    assert filtered.meta["time_field"] == "Timestamp"
    np.testing.assert_allclose(filtered.times[0], 1840749.750288)
    assert filtered.frame[:3].tolist() == [5539, 5541, 5544]
    assert read_plus_sequence(PLUS / "NrrdSample.igs.nrrd") == {}
    with pytest.raises(EndoError, match="no tool transforms"):
        read_tracker(PLUS / "NrrdSample.igs.nrrd")


def test_plus_left_handed_matrix_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "bad.igs.mha"
    path.write_text("ObjectType = Image\nSeq_Frame0000_ProbeToTrackerTransform = -1 0 0 1 0 1 0 2 0 0 1 3 0 0 0 1\n"
                    "Seq_Frame0000_ProbeToTrackerTransformStatus = OK\nSeq_Frame0000_Timestamp = 1.0\n"
                    "ElementDataFile = LOCAL\n")
    with pytest.raises(EndoError, match="left-handed"):
        read_tracker(path)


def test_plus_column_major_matrix_is_refused(tmp_path: Path) -> None:
    """A transposed matrix has a proper rotation (its transpose) and the translation in its bottom row: it was read
    as a pose with no translation, the rotation inverted, and no word."""
    T = geometry.from_rt(geometry.rotvec_to_matrix(np.array([0.1, 0.2, 0.3])), np.array([10.0, -20.0, 300.0]))
    path = tmp_path / "col.igs.mha"
    path.write_text("ObjectType = Image\nSeq_Frame0000_ProbeToTrackerTransform = "
                    + " ".join(f"{v:.12g}" for v in T.T.ravel())
                    + "\nSeq_Frame0000_ProbeToTrackerTransformStatus = OK\nSeq_Frame0000_Timestamp = 1.0\n"
                    "ElementDataFile = LOCAL\n")
    with pytest.raises(EndoError, match="column-major"):
        read_tracker(path)
    # An all-zero matrix is a sample written as missing, not a layout to refuse.
    path.write_text("ObjectType = Image\nSeq_Frame0000_ProbeToTrackerTransform = " + " ".join(["0"] * 16)
                    + "\nSeq_Frame0000_ProbeToTrackerTransformStatus = OK\nSeq_Frame0000_Timestamp = 1.0\n"
                    "Seq_Frame0001_ProbeToTrackerTransform = " + " ".join(f"{v:.12g}" for v in T.ravel())
                    + "\nSeq_Frame0001_ProbeToTrackerTransformStatus = OK\nSeq_Frame0001_Timestamp = 1.1\n"
                    "ElementDataFile = LOCAL\n")
    stream = read_tracker(path)["Probe"]
    assert stream.ok.tolist() == [False, True]
    np.testing.assert_allclose(stream.T_tracker_tool[1], T, atol=1e-9)


def test_aurora_fork_zero_tools_and_truncated_row_are_missing() -> None:
    assert detect_format(AURORA) == "ndi_capi"
    with pytest.warns(UserWarning, match="truncated"):
        streams = read_tracker(AURORA)
    assert sorted(streams) == ["tool_a", "tool_b", "tool_c", "tool_d"]
    raw = [line for line in AURORA.read_text().splitlines()[5:] if line.strip()]
    for suffix, stream in streams.items():
        assert len(stream) == len(raw) == 159
        assert stream.status[-1] == "Truncated" and not stream.ok[-1]
        assert stream.meta["truncated_rows"] == 1
        quats = [np.array(r.split(",")[5:33], float).reshape(4, 7)[ord(suffix[-1]) - ord("a"), 3:]
                 for r in raw[:-1]]
        zero = np.array([np.all(q == 0) for q in quats])
        np.testing.assert_array_equal(stream.ok[:-1], ~zero)
    a = streams["tool_a"]
    # Time of day from hour, minute, second, ms: row 2 is 45 ms after row 1.
    assert a.times[1] - a.times[0] == pytest.approx(0.045)
    assert a.times[0] == pytest.approx(4 * 3600 + 15 * 60 + 52.821)
    # Scalar-first quaternion (qo first) and mm positions of row 3.
    np.testing.assert_allclose(a.T_tracker_tool[2, :3, 3], [102.84, -60.0, -158.25])
    q = np.array([0.3615, 0.5409, 0.4234, 0.6304])
    np.testing.assert_allclose(a.T_tracker_tool[2, :3, :3], geometry.quat_to_matrix(q), atol=1e-9)


def test_aurora_fork_recording_past_midnight_keeps_its_order(tmp_path: Path) -> None:
    head = "Sample:,Hour,Minutes,Seconds,ms,Xa,Ya,Za,qoa,qxa,qya,qza"
    rows = [f"{k},{h},{m},{sec},{ms},{k}.0,0,-100,1,0,0,0"
            for k, (h, m, sec, ms) in enumerate([(23, 59, 59, 900), (23, 59, 59, 950), (0, 0, 0, 0), (0, 0, 0, 50)])]
    path = tmp_path / "fork.csv"
    path.write_text("\n".join([head, *rows]) + "\n")
    a = read_tracker(path)["tool_a"]
    np.testing.assert_allclose(np.diff(a.times), 0.05, atol=1e-9)
    np.testing.assert_allclose(a.T_tracker_tool[:, 0, 3], [0.0, 1.0, 2.0, 3.0])


def test_capi_standard_layout(tmp_path: Path) -> None:
    header = "#Tools,ToolInfo,Frame#,PortHandle,Face#,TransformStatus,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error,Markers,State,Tx,Ty,Tz"
    ok = "Scope,{f},0A,0,Enabled,1,0,0,0,1,2,3,0.2,1,OK,1,2,3"
    rows = [header, "1," + ok.format(f=60), "1,Scope,61,0A,0,ToolMissing,0,0,0,0,0,0,0,0,0",
            "1," + ok.format(f=62), "1," + ok.format(f=63).replace("Enabled", "Partially Out Of Volume"),
            "1,Scope,64,0A,0,Enab"]
    path = tmp_path / "capi.csv"
    path.write_text("\n".join(rows) + "\n")
    with pytest.warns(UserWarning, match="incomplete"):
        scope = read_tracker(path, tool="Scope", rate_hz=60.0)["Scope"]
    np.testing.assert_array_equal(scope.ok, [True, False, True, False])
    np.testing.assert_allclose(scope.times, np.array([60, 61, 62, 63]) / 60.0)
    np.testing.assert_allclose(scope.rms[scope.ok], 0.2)


@pytest.mark.parametrize("layout", ["capi", "ndi_track", "ndi_track_first_row"])
def test_a_missing_last_marker_written_with_empty_fields_keeps_the_pose(tmp_path: Path, layout: str) -> None:
    # NDI's sample writes a missing marker as 'Missing,,,': the trailing empty fields belong to a whole block.
    q, markers = "0.7071,0,0,0.7071", lambda k: ["OK,1,2,3"] * 3 + ["Missing,,," if k in short else "OK,1,2,3"]
    short = (0, 3) if layout == "ndi_track_first_row" else (1, 3)
    if layout == "capi":
        header = "#Tools,ToolInfo,Frame#,PortHandle,Face#,TransformStatus,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error,Markers"
        block = "Scope,{f},0A,0,Enabled," + q + ",{x},20,-1500,0.2,4,{m}"
    else:
        header = "#Tools,Tool,Frame,Time [sec],Face,State,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error,Markers"
        block = "Port 0x01: Scope s/n:1,{f},{t:.6f},1,OK," + q + ",{x},20,-1500,0.2,4,{m}"
    rows = [f"1,{block.format(f=1000 + k, t=1.7e9 + k / 60, x=10 + k, m=','.join(markers(k)))}" for k in range(5)]
    path = tmp_path / "log.csv"
    path.write_text("\n".join([header, *rows]) + "\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "dropped incomplete block" either
        scope = read_tracker(path, tool="Scope")["Scope"]
    np.testing.assert_array_equal(scope.frame, [1000, 1001, 1002, 1003, 1004])
    assert scope.ok.all()
    np.testing.assert_allclose(scope.T_tracker_tool[:, 0, 3], [10, 11, 12, 13, 14])


def test_capi_fork_with_host_time_columns_is_read_by_its_header(tmp_path: Path) -> None:
    header = ("#Tools,ToolInfo,Frame#,PortHandle,Face#,timespec_s,timespec_ns,TransformStatus,Q0,Qx,Qy,Qz,Tx,Ty,Tz,"
              "Error,#Markers")
    rows = [f"1,Scope,{1000 + 3 * k},0A,0,1700000000,{50_000_000 * k},Enabled,0.7071,0,0,0.7071,{10 + k},20,-1500,"
            "0.2,0" for k in range(5)]
    path = tmp_path / "fork.csv"
    path.write_text("\n".join([header, *rows]) + "\n")
    assert detect_format(path) == "ndi_capi"
    scope = read_tracker(path, tool="Scope")["Scope"]
    assert scope.meta["time_source"] == "host_time" and scope.ok.all()
    np.testing.assert_allclose(scope.times - 1.7e9, 0.05 * np.arange(5), atol=1e-6)
    np.testing.assert_array_equal(scope.frame, 1000 + 3 * np.arange(5))
    np.testing.assert_allclose(scope.T_tracker_tool[:, 0, 3], [10, 11, 12, 13, 14])
    np.testing.assert_allclose(scope.T_tracker_tool[0, :3, :3], geometry.rotvec_to_matrix(np.array([0, 0, np.pi / 2])),
                               atol=1e-4)
    # A rate does not time a log that carries its own times: a warning for the fork, an error for a TUM file.
    with pytest.warns(UserWarning, match="rate_hz = 20 is not used"):
        read_tracker(path, tool="Scope", rate_hz=20.0)
    tum = tmp_path / "traj.tum"
    tum.write_text("\ufeff# timestamp tx ty tz qx qy qz qw\n0.5 0.01 0.02 0.03 0 0 0 1\n0.6 0.01 0.02 0.03 0 0 0 1\n")
    assert detect_format(tmp_path / "traj.tum") == "tum"
    bom_txt = tmp_path / "traj.txt"  # a TUM file saved with a BOM is still recognised by its header
    bom_txt.write_bytes(tum.read_bytes())
    assert detect_format(bom_txt) == "tum"
    with pytest.raises(EndoError, match="is a tum log, which carries its own times"):
        read_tracker(bom_txt, rate_hz=20.0)


def test_decimal_commas_are_named(tmp_path: Path) -> None:
    for sep in (";", "\t"):
        path = tmp_path / "euro.csv"
        path.write_text(sep.join(["0,5", "10,25", "-3,5", "100,75", "1,0", "0", "0", "0"]) + "\n")
        with pytest.raises(EndoError, match="decimal commas"):
            read_tracker(path, fmt="csv", columns="t tx ty tz qw qx qy qz")


def test_generic_csv_column_orders(tmp_path: Path) -> None:
    R = geometry.rotvec_to_matrix(np.array([0.1, -0.4, 0.3]))
    q = geometry.matrix_to_quat(R)
    tum = tmp_path / "traj.tum"
    tum.write_text("# timestamp tx ty tz qx qy qz qw\n"
                   f"1.5 0.1 0.2 0.3 {q[1]} {q[2]} {q[3]} {q[0]}\n2.0 0.1 0.2 0.3 0 0 0 0\n")
    assert detect_format(tum) == "tum"
    s = read_tracker(tum, position_scale=1000.0)["tool"]
    np.testing.assert_allclose(s.T_tracker_tool[0, :3, :3], R, atol=1e-12)
    np.testing.assert_allclose(s.T_tracker_tool[0, :3, 3], [100, 200, 300])
    assert s.ok.tolist() == [True, False]
    ros = tmp_path / "ros.csv"
    ros.write_text("%time,field.w,field.x,field.y,field.z,x,y,z\n"
                   f"1500000000,{q[0]},{q[1]},{q[2]},{q[3]},1,2,3\n")
    s = read_tracker(ros, fmt="csv", columns="t qw qx qy qz tx ty tz", time_scale=1e-9, tool="Scope")["Scope"]
    assert s.times[0] == pytest.approx(1.5)
    np.testing.assert_allclose(s.T_tracker_tool[0, :3, :3], R, atol=1e-12)
    with pytest.raises(EndoError, match="missing"):
        read_tracker(ros, fmt="csv", columns="t qw qx qy tx ty tz")
    # Empty fields and quoted text keep their columns: runs of delimiters were merged, which shifted the columns
    # after a ROS export's blank frame_id (the pose came out rotated by 180 deg), and a quoted "OK" read as missing.
    blank = tmp_path / "blank.csv"
    blank.write_text(f'1.0,0,,100,-50,300,{q[1]},{q[2]},{q[3]},{q[0]},"Partially Out of Volume"\n'
                     f'1.1,1,,100,-50,300,{q[1]},{q[2]},{q[3]},{q[0]},"OK"\n')
    s = read_tracker(blank, fmt="csv", columns="t frame _ tx ty tz qx qy qz qw status")["tool"]
    np.testing.assert_allclose(s.T_tracker_tool[1, :3, :3], R, atol=1e-12)
    np.testing.assert_allclose(s.T_tracker_tool[1, :3, 3], [100, -50, 300])
    assert s.ok.tolist() == [False, True] and s.frame.tolist() == [0, 1]
    assert s.status.tolist() == ["Partially Out of Volume", "OK"]
    # Each row finds its own delimiter: a Vicon export's lone sample-rate line, or a space-separated row with a stray
    # comma, must not fix one for the file (a first version of the fix lost every row of both).
    vicon = tmp_path / "vicon.csv"
    vicon.write_text("Trajectories\n100\n,,Scope:RB\nFrame,Sub Frame,t,TX,TY,TZ,QX,QY,QZ,QW\n"
                     f"1,0,0.01,1,2,3,{q[1]},{q[2]},{q[3]},{q[0]}\n2,0,0.02,1,2,3,{q[1]},{q[2]},{q[3]},{q[0]}\n")
    s = read_tracker(vicon, fmt="csv", columns="_ _ t tx ty tz qx qy qz qw")["tool"]
    assert s.ok.tolist() == [True, True] and s.times.tolist() == [0.01, 0.02]
    stray = tmp_path / "stray.txt"
    stray.write_text(f"1.0 1 2 3 {q[1]} {q[2]} {q[3]} {q[0]},\n2.0 1 2 3 {q[1]} {q[2]} {q[3]} {q[0]} # a note, ok\n")
    s = read_tracker(stray, fmt="csv", columns="t tx ty tz qx qy qz qw")["tool"]
    assert s.ok.tolist() == [True, True]
    np.testing.assert_allclose(s.T_tracker_tool[:, :3, 3], [[1, 2, 3], [1, 2, 3]])


def test_duplicates_dropped_and_nan_quaternion_missing(tmp_path: Path) -> None:
    path = tmp_path / "d.csv"
    path.write_text("0,1,0,0,0,0,0,0\n0,1,0,0,0,0,0,0\n0.1,nan,0,0,0,1,1,1\n0.2,1,0,0,0,2,2,2\n")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s = read_tracker(path, fmt="csv", columns="t qw qx qy qz tx ty tz")["tool"]
    assert len(s) == 3 and s.meta["duplicates_dropped"] == 1
    assert s.ok.tolist() == [True, False, True]


def test_ndi_track_times_follow_the_frame_counter_not_host_jitter(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    frames = 5000 + np.arange(300)
    true_times = 1.7e9 + (frames - 5000) / 60.0
    stream = _stream("Endoscope", true_times + rng.uniform(0, 0.003, 300))  # 0-3 ms host-clock jitter
    stream.frame = frames
    path = write_ndi_track_csv(tmp_path / "jitter.csv", [stream])
    assert read_tracker(path)["Endoscope"].times.tolist() == [float(f"{t:.7f}") for t in stream.times]
    back = read_tracker(path, timing="frame")["Endoscope"]
    assert back.meta["time_source"] == "frame_fit_to_time_column"
    assert np.abs(np.diff(back.times) - 1 / 60.0).max() < 1e-6
    assert np.abs(back.times - true_times - 0.0015).max() < 1e-3  # the log's clock is kept (mean jitter 1.5 ms)
