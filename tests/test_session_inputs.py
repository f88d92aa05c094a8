"""More inputs for endo build-dataset: PLUS tracked video buffers (video and tracker in one .igs.mha) and the
per-sequence tracker format keys of session.toml (format, columns, position_scale, time_scale, time_offset,
rate_hz).

Truth: the fixture tests/data/plus_tracked_video/EndoscopeTracked.igs.mha is defined by the formulas of its
make_fixture.py (imported here), and the real PlusLibData tracked ultrasound buffer carries its own tracker fields.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from endocal import geometry as g
from endocal.artifacts import header, write_json
from endocal.camera import CameraModel, FovCircle
from endocal.dataset.build import BuildConfig, build_dataset
from endocal.dataset.session import load_session
from endocal.dataset.shard import read_shard
from endocal.errors import EndoError
from endocal.plus_video import PlusVideoReader
from endocal.tracking.plus import read_plus_sequence
from endocal.video import open_video

DATA = Path(__file__).parent / "data"
FIXTURE = DATA / "plus_tracked_video" / "EndoscopeTracked.igs.mha"
NWIRE = DATA / "plus_sequence_files" / "NwirePhantomFreehandCropped.igs.mha"
_spec = importlib.util.spec_from_file_location("make_fixture", DATA / "plus_tracked_video" / "make_fixture.py")
fixture = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fixture)
T_MARKER_CAMERA = g.from_rt(g.rotvec_to_matrix(np.array([0.1, -0.2, 0.3])), np.array([5.0, -3.0, 40.0]))
WITH_IMAGE = [k for k in range(fixture.N) if k != 9]  # frame 9 has ImageStatus INVALID


def test_plus_video_reader_gives_the_fixture_frames_and_times():
    reader = open_video(FIXTURE)
    assert isinstance(reader, PlusVideoReader) and reader.size == (fixture.W, fixture.H) and len(reader) == 11
    frames = list(reader)
    assert [i for i, _, _ in frames] == list(range(11))
    np.testing.assert_allclose([t for _, t, _ in frames], [fixture.timestamp(k) for k in WITH_IMAGE], atol=1e-6)
    for (_, _, bgr), k in zip(frames, WITH_IMAGE, strict=True):
        np.testing.assert_array_equal(bgr[..., ::-1], fixture.frame_pixels(k))
    # The tracker fields of the same file: same clock, the INVALID transform missing.
    endoscope = read_plus_sequence(FIXTURE)["Endoscope"]
    np.testing.assert_allclose(endoscope.times, [fixture.timestamp(k) for k in range(fixture.N)], atol=1e-6)
    assert endoscope.ok.tolist() == [k != 5 for k in range(fixture.N)]
    np.testing.assert_allclose(endoscope.T_tracker_tool[7], fixture.endoscope_pose(7), atol=1e-8)


def test_calibration_corner_detection_reads_a_tracked_buffer(tmp_path):
    """``endo calib handeye BUFFER.igs.mha --tracker BUFFER.igs.mha`` read the buffer's size, then failed to open it
    for the corner detection ("cannot open video"): the detection opened every video with OpenCV."""
    from endocal.checkerboard import BoardSpec
    from endocal.detections import detect_recording
    from endocal.intrinsics import _auto_fov

    found = detect_recording(FIXTURE, BoardSpec(9, 6, 2.5), None, cache_beside=tmp_path / "camera.json")
    assert found.frames_seen == len(WITH_IMAGE) and found.image_size == (fixture.W, fixture.H)
    # The field of view found in the same buffer: the fixture's disc of radius 16 px at (24, 20), less the 2 px rim.
    fov = _auto_fov(FIXTURE, None, 8, lambda *_: None)
    assert abs(fov.cx - 24) < 0.5 and abs(fov.cy - 20) < 0.5 and abs(fov.radius - 14) < 1, fov


def test_plus_video_reader_on_a_real_compressed_tracked_buffer():
    reader = PlusVideoReader(NWIRE)
    frames = list(reader)
    assert reader.size == (200, 150) and len(frames) == 20 and frames[0][2].shape == (150, 200, 3)
    probe = read_plus_sequence(NWIRE)["Probe"]
    np.testing.assert_array_equal([t for _, t, _ in frames], probe.times)
    # Grey ultrasound: the three channels are equal, and the frames are not blank.
    assert all(np.array_equal(f[..., 0], f[..., 2]) and f.max() > 100 for _, _, f in frames)


def test_plus_video_reader_refuses_tracker_only_and_truncated_files(tmp_path):
    with pytest.raises(EndoError, match="no image data"):
        PlusVideoReader(DATA / "plus_sequence_files" / "Prostate10_tracker.igs.mha")
    cut = tmp_path / "cut.igs.mha"
    cut.write_bytes(FIXTURE.read_bytes()[:-3000])
    with pytest.raises(EndoError, match="truncated"):
        list(PlusVideoReader(cut))
    with pytest.raises(EndoError, match="own frame times"):
        open_video(FIXTURE, tmp_path / "x.frames.csv")


def _camera(path: Path, width: int, height: int) -> Path:
    K = np.array([[40.0, 0, width / 2], [0, 40.0, height / 2], [0, 0, 1]])
    return CameraModel("pinhole", width, height, K, np.zeros(5), FovCircle(width / 2, height / 2, 18.0)).save(path)


def _handeye(path: Path, offset_s: float) -> Path:
    doc = header("endo.handeye", 1)
    doc.update({"T_marker_camera": T_MARKER_CAMERA, "time_offset_s": offset_s})
    return write_json(path, doc)


def _session(root: Path, sequences: list[dict]) -> Path:
    lines = ["schema_version = 1", 'name = "inputs"', "", "[split]", 'train = ["S01"]', 'val = ["S02"]',
             'test = ["S03"]']
    for seq in sequences:
        lines += ["", "[[sequence]]"] + [f"{k} = {json.dumps(v)}" for k, v in seq.items()]
    path = root / "session.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_build_dataset_from_plus_tracked_video_buffers(tmp_path):
    # Video and tracker in one file (no 'tracker' key); PLUS has put both on one clock, so time_offset = 0 overrides
    # handeye.json's 40 ms for these sequences.
    sequences = [{"id": f"S0{k}_plus", "specimen": f"S0{k}", "video": str(FIXTURE), "tool": "Endoscope",
                  "time_offset": 0.0} for k in (1, 2, 3)]
    session = _session(tmp_path, sequences)
    camera, handeye = _camera(tmp_path / "camera.json", fixture.W, fixture.H), _handeye(tmp_path / "he.json", 0.04)
    build_dataset(session, camera, handeye, tmp_path / "ds", BuildConfig(size=32, horizon=2, smooth_s=0.0))
    seq = read_shard(tmp_path / "ds" / "shards" / "S01" / "S01_plus.h5", images=False)
    np.testing.assert_allclose(seq.time, [fixture.timestamp(k) for k in WITH_IMAGE], atol=1e-6)
    assert seq.valid.tolist() == [k != 5 for k in WITH_IMAGE]
    T_tracker_camera = np.stack([fixture.endoscope_pose(k) for k in WITH_IMAGE]) @ T_MARKER_CAMERA
    expected = g.anchor(T_tracker_camera, 0)
    np.testing.assert_allclose(seq.pose[seq.valid], expected[seq.valid], atol=1e-6)
    assert seq.attrs["time_offset_s"] == 0.0
    # The SfM baseline decodes the same buffer at the source resolution, frame for frame as the shard holds them.
    from endocal.dataset.contract import load_manifest
    from endotrain.eval.evaluate import EvalConfig, undistorted_K
    from endotrain.eval.sfm_jobs import sfm_images

    manifest, notes = load_manifest(tmp_path / "ds"), []
    shard = read_shard(tmp_path / "ds" / "shards" / "S01" / "S01_plus.h5")
    source = sfm_images(manifest, tmp_path / "ds", "S01_plus", shard, undistorted_K(manifest), EvalConfig(),
                        tmp_path / "work", notes)
    side = source.images.shape[1]
    assert notes == [] and source.source == f"undistorted source video, {side}x{side} px" and side > 32
    assert len(source.images) == len(shard.images)
    resized = np.stack([cv2.resize(im, (32, 32), interpolation=cv2.INTER_AREA) for im in source.images])
    errors = [np.abs(resized.astype(float) - np.roll(shard.images, r, axis=0)).mean() for r in (0, 1)]
    assert errors[0] < 0.5 * errors[1]  # frame for frame, not one frame off


def _write_metre_csv(path: Path, times: np.ndarray, T_tracker_tool: np.ndarray) -> None:
    """A ROS-like log: nanosecond times, positions in metres, quaternion scalar last, one junk column."""
    q = g.matrix_to_quat(T_tracker_tool[:, :3, :3])  # scalar first
    rows = ["stamp_ns;frame;x;y;z;qx;qy;qz;qw"]
    for t, T, quat in zip(times, T_tracker_tool, q, strict=True):
        p = T[:3, 3] / 1000.0
        rows.append(f"{int(round(t * 1e9))};7;{p[0]:.9f};{p[1]:.9f};{p[2]:.9f};"
                    f"{quat[1]:.12f};{quat[2]:.12f};{quat[3]:.12f};{quat[0]:.12f}")
    path.write_text("\n".join(rows) + "\n")


def test_generic_csv_logs_build_with_format_keys(tmp_path):
    from endocal.video import write_video

    capture = 50.0 + np.arange(12) / 30.0
    t_log = np.arange(49.0, 51.5, 1 / 60.0)
    rotvec = np.stack([0.3 * np.sin(t_log), 0.1 * t_log, 0.0 * t_log], 1)
    T_log = g.from_rt(g.rotvec_to_matrix(rotvec), np.stack([10 * t_log, np.cos(t_log), 100 + t_log], 1))
    _write_metre_csv(tmp_path / "log.csv", t_log, T_log)
    frames = [np.full((40, 48, 3), 60 + 10 * i, np.uint8) for i in range(12)]
    write_video(tmp_path / "v.mp4", frames, 30.0, frame_times=capture)
    sequences = [{"id": f"S0{k}", "specimen": f"S0{k}", "video": "v.mp4", "frame_times": "v.frames.csv",
                  "tracker": "log.csv", "tool": "Endoscope", "format": "CSV" if k == 2 else "csv",  # any case
                  "columns": "t _ tx ty tz qx qy qz qw", "position_scale": 1000.0, "time_scale": 1e-9}
                 for k in (1, 2, 3)]
    session = _session(tmp_path, sequences)
    camera, handeye = _camera(tmp_path / "camera.json", 48, 40), _handeye(tmp_path / "he.json", 0.0)
    build_dataset(session, camera, handeye, tmp_path / "ds", BuildConfig(size=32, horizon=2, smooth_s=0.0))
    seq = read_shard(tmp_path / "ds" / "shards" / "S02" / "S02.h5", images=False)
    assert seq.valid.all()
    from endocal.sync import interpolate_poses
    from endocal.tracking.stream import PoseStream

    truth = PoseStream("t", t_log, T_log, np.ones(len(t_log), bool), np.full(len(t_log), "OK", object),
                       np.full(len(t_log), np.nan), np.arange(len(t_log)))
    T_tracker_camera = interpolate_poses(truth, capture)[0] @ T_MARKER_CAMERA
    np.testing.assert_allclose(seq.pose, g.anchor(T_tracker_camera, 0), atol=2e-5)


def test_an_ndi_log_without_times_builds_at_its_rate_hz(tmp_path):
    """A 20 Hz Vega export without a Time column: its samples are frame / rate_hz, so session.toml's rate_hz is
    what puts every pose at its instant (at the 60 Hz default the log would run three times too slowly)."""
    from endocal.sync import interpolate_poses
    from endocal.tracking.ndi_track import write_ndi_track_csv
    from endocal.tracking.stream import PoseStream
    from endocal.video import write_video

    capture = 50.0 + np.arange(12) / 30.0
    t_log = np.arange(49.0, 51.5, 1 / 20.0)
    rotvec = np.stack([0.3 * np.sin(t_log), 0.1 * t_log, 0.0 * t_log], 1)
    T_log = g.from_rt(g.rotvec_to_matrix(rotvec), np.stack([10 * t_log, np.cos(t_log), 100 + t_log], 1))
    truth = PoseStream("Endoscope", t_log, T_log, np.ones(len(t_log), bool), np.full(len(t_log), "OK", object),
                       np.full(len(t_log), 0.1), np.round(t_log * 20).astype(np.int64))
    write_ndi_track_csv(tmp_path / "log.csv", [truth], with_time=False, rate_hz=20.0)
    write_video(tmp_path / "v.mp4", [np.full((40, 48, 3), 60 + 10 * i, np.uint8) for i in range(12)], 30.0,
                frame_times=capture)
    sequences = [{"id": f"S0{k}", "specimen": f"S0{k}", "video": "v.mp4", "frame_times": "v.frames.csv",
                  "tracker": "log.csv", "tool": "Endoscope", "rate_hz": 20.0} for k in (1, 2, 3)]
    session = _session(tmp_path, sequences)
    camera, handeye = _camera(tmp_path / "camera.json", 48, 40), _handeye(tmp_path / "he.json", 0.0)
    build_dataset(session, camera, handeye, tmp_path / "ds", BuildConfig(size=32, horizon=2, smooth_s=0.0))
    seq = read_shard(tmp_path / "ds" / "shards" / "S02" / "S02.h5", images=False)
    assert seq.valid.all()
    T_tracker_camera = interpolate_poses(truth, capture)[0] @ T_MARKER_CAMERA
    np.testing.assert_allclose(seq.pose, g.anchor(T_tracker_camera, 0), atol=1e-4)


@pytest.mark.parametrize(("keys", "message"), [
    ({"format": "csv", "columns": "t tx ty tz qw qx qy qz", "rate_hz": 20.0}, "'rate_hz' applies to NDI logs"),
    ({"rate_hz": -20.0}, "'rate_hz' must be a finite number > 0"),
    ({"format": "xls"}, "format 'xls' is not one of"),
    ({"format": "csv"}, "needs 'columns'"),
    ({"position_scale": 1000.0}, "applies to generic logs only"),
    ({"format": "tum", "time_scale": -1.0}, "'time_scale' must be a finite number > 0"),
    ({"time_offset": "40ms"}, "'time_offset' must be a number"),
])
def test_session_tracker_keys_are_checked(tmp_path, keys, message):
    (tmp_path / "v.mp4").write_bytes(b"x")
    (tmp_path / "log.csv").write_text("x\n")
    base = {"video": "v.mp4", "tracker": "log.csv", "tool": "Endoscope"}
    session = _session(tmp_path, [dict(base, id="a", specimen="S01", **keys), dict(base, id="b", specimen="S02"),
                                  dict(base, id="c", specimen="S03")])
    with pytest.raises(EndoError, match=message):
        load_session(session)
    parsed = load_session(session, strict=False)
    assert [s.id for s in parsed.sequences] == ["b", "c"]


def test_an_unknown_format_is_one_problem(tmp_path):
    """Its other keys were judged against the unknown format too: "'columns' applies to generic logs only; set format
    csv" beside "format 'CSV' is not one of", when the user had written csv in capitals."""
    (tmp_path / "v.mp4").write_bytes(b"x")
    (tmp_path / "log.csv").write_text("x\n")
    base = {"video": "v.mp4", "tracker": "log.csv", "tool": "Endoscope"}
    session = _session(tmp_path, [dict(base, id="a", specimen="S01", format="xls", columns="t tx ty tz qw qx qy qz"),
                                  dict(base, id="b", specimen="S02"), dict(base, id="c", specimen="S03")])
    with pytest.raises(EndoError) as refused:
        load_session(session)
    assert "format 'xls' is not one of" in str(refused.value) and "applies to generic" not in str(refused.value)


def test_the_shipped_example_session_loads(tmp_path):
    """examples/session.toml is what a user copies: with its files in place it must load as it is."""
    import shutil
    import tomllib

    example = Path(__file__).parents[1] / "examples" / "session.toml"
    shutil.copy(example, tmp_path / "session.toml")
    doc = tomllib.loads(example.read_text())
    for entry in [doc["calibration"], *doc["sequence"]]:
        for key in ("video", "frame_times", "tracker"):
            if key in entry:
                (tmp_path / entry[key]).parent.mkdir(parents=True, exist_ok=True)
                (tmp_path / entry[key]).write_text("placeholder")
    session = load_session(tmp_path / "session.toml")
    assert {s.specimen for s in session.sequences} >= {"C01", "C04", "C05"}


def test_the_skip_bad_hint_is_given_only_where_it_helps() -> None:
    from endocal.dataset.session import format_problems

    only_sequences = format_problems("s.toml", [("S01", "video missing"), ("S02", "log empty")])
    assert only_sequences.splitlines()[0].endswith("fix them (or leave those sequences out: build-dataset --skip-bad):")
    # A broken camera.json is not fixed by leaving sequences out (the hint said so, and --skip-bad still exited 2).
    with_camera = format_problems("s.toml", [("", "camera: bad.json is not valid JSON"), ("S01", "video missing")])
    assert with_camera.splitlines()[0] == "session s.toml: 2 problem(s); fix them:"
    assert "--skip-bad" not in format_problems("s.toml", [("S01", "failed")], what="build of session")
