"""``endo simulate`` end to end on the tiny preset: layout, manifest, truth replay through the project's readers,
and refusal of bad input without leaving anything half-written."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from endocal import geometry
from endocal.errors import EndoError
from endocal.sim import session as sim_session
from endocal.sim.presets import PRESETS
from endocal.sim.session import load_truth, simulate_session
from endocal.sync import interpolate_poses
from endocal.tracking import read_tracker
from endocal.video import VideoReader, read_frame_times


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "session"
    toml = simulate_session(out, preset="tiny", seed=3, noise=False)
    assert toml == out / "session.toml"
    return out


def test_layout_and_manifest(tiny):
    manifest = tomllib.loads((tiny / "session.toml").read_text())
    assert manifest["schema_version"] == 1
    calib = manifest["calibration"]
    for key in ("video", "frame_times", "tracker"):
        assert (tiny / calib[key]).is_file()
    assert calib["board"] == "9x6" and calib["square_mm"] == 2.5 and calib["tool"] == "Endoscope"
    split = manifest["split"]
    specimens = [s for part in ("train", "val", "test") for s in split[part]]
    assert len(specimens) == len(set(specimens)) == 3  # split by specimen, each specimen in one split
    assert all(split[part] for part in ("train", "val", "test"))
    assert len(manifest["sequence"]) == 3
    for seq in manifest["sequence"]:
        assert seq["specimen"] in specimens and seq["side"] in ("left", "right")
        assert seq["phase"] in ("pre", "intra", "post")
        for key in ("video", "frame_times", "tracker"):
            assert (tiny / seq[key]).is_file(), seq[key]
        assert seq["video"] == f"sequences/{seq['specimen']}/{seq['id']}.mp4"
    assert not [p for p in tiny.parent.iterdir() if p.name.startswith(".")]  # no temporary folder left


def test_truth_replays_through_reader_interpolation_and_hand_eye(tiny):
    truth = load_truth(tiny)
    assert abs(truth["time_offset_s"]) <= 0.2
    assert 150 <= np.linalg.norm(truth["T_marker_camera"][:3, 3]) <= 310
    manifest = tomllib.loads((tiny / "session.toml").read_text())
    recordings = [(seq["tracker"], seq["frame_times"], truth["sequences"][seq["id"]]) for seq in manifest["sequence"]]
    recordings.append((manifest["calibration"]["tracker"], manifest["calibration"]["frame_times"],
                       truth["calibration"]))
    for tracker, frame_times, part in recordings:
        stream = read_tracker(tiny / tracker, tool="Endoscope")["Endoscope"]
        assert stream.times[0] > 1e9  # epoch seconds like a real NDI export
        _, times = read_frame_times(tiny / frame_times)
        np.testing.assert_array_equal(times, part["frame_times_s"])
        T_tracker_marker, valid = interpolate_poses(stream, times + truth["time_offset_s"])
        np.testing.assert_array_equal(valid, part["tracked"])
        assert valid.mean() > 0.4
        T_tracker_camera = T_tracker_marker[valid] @ truth["T_marker_camera"]
        expected = part["T_tracker_camera"][valid]
        assert np.abs(T_tracker_camera[:, :3, 3] - expected[:, :3, 3]).max() < 0.01
        assert np.rad2deg(geometry.geodesic_angle(T_tracker_camera, expected)).max() < 0.001


def test_videos_match_truth(tiny):
    truth = load_truth(tiny)
    camera = truth["camera"]
    for seq_id, part in truth["sequences"].items():
        reader = VideoReader(tiny / "sequences" / part["specimen"] / f"{seq_id}.mp4",
                             tiny / "sequences" / part["specimen"] / f"{seq_id}.frames.csv")
        assert reader.size == (camera.width, camera.height)
        frames = [frame for _, _, frame in reader]
        assert len(frames) == len(part["frame_times_s"]) == 60
        outside = ~camera.fov.mask(camera.width, camera.height)
        assert max(float(f[outside].mean()) for f in frames) < 3.0  # black outside the circular FOV
        assert np.all((part["rich_fraction"] >= 0) & (part["rich_fraction"] <= 1))
        # Capture-clock frame times at 30 fps, and the motion is not a still image.
        assert np.diff(part["frame_times_s"]) == pytest.approx(1 / 30, abs=1e-6)
        steps = geometry.steps_from_poses(part["T_tracker_camera"])
        assert np.linalg.norm(steps[:, :3, 3], axis=1).sum() > 1.0


def test_refuses_bad_input_and_leaves_nothing(tmp_path, tiny):
    with pytest.raises(EndoError, match="unknown preset 'huge'"):
        simulate_session(tmp_path / "a", preset="huge")
    with pytest.raises(EndoError, match="seed"):
        simulate_session(tmp_path / "a", preset="tiny", seed=-1)
    occupied = tmp_path / "occupied"
    occupied.mkdir()
    (occupied / "mine.txt").write_text("keep")
    # Not offered --force: it would refuse this folder too, which holds no earlier session.
    with pytest.raises(EndoError, match="not empty, and holds no session.toml or truth.json of an earlier run: "
                       "choose another folder"):
        simulate_session(occupied, preset="tiny")
    with pytest.raises(EndoError, match="no session.toml or truth.json"):  # --force replaces only a session
        simulate_session(occupied, preset="tiny", force=True)
    assert [p.name for p in occupied.iterdir()] == ["mine.txt"]
    as_file = tmp_path / "file"
    as_file.write_text("x")
    with pytest.raises(EndoError, match="not a folder"):
        simulate_session(as_file, preset="tiny")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "occupied"]


def test_crash_midway_leaves_no_partial_session(tmp_path, monkeypatch):
    def boom(out_dir, *args, **kwargs):
        Path(out_dir).mkdir(parents=True)
        (Path(out_dir) / "calib.mp4").write_bytes(b"half a video")
        raise RuntimeError("disk full")

    monkeypatch.setattr(sim_session, "simulate_calibration", boom)
    out = tmp_path / "session"
    with pytest.raises(RuntimeError, match="disk full"):
        simulate_session(out, preset="tiny")
    assert list(tmp_path.iterdir()) == []


def test_a_changed_preset_is_recorded_and_two_frame_sequences_work(tmp_path):
    # A preset changed with dataclasses.replace was recorded as plain "tiny"; sequences of two frames crashed after
    # rendering (three thumbnails from two frames).
    preset = dataclasses.replace(PRESETS["tiny"], frames=(2, 2), calib_duration_s=2.0)
    simulate_session(tmp_path / "s", preset, seed=0, noise=False, preview=True)
    config = load_truth(tmp_path / "s")["config"]
    assert config["preset"] == "tiny" and config["preset_settings"]["frames"] == [2, 2]
    assert config["preset_settings"]["calib_duration_s"] == 2.0
    assert config["preset_settings"]["board"] == PRESETS["tiny"].board.to_dict()
    assert (tmp_path / "s" / "preview.png").is_file()


def test_cli_errors_are_one_line():
    from cli.main import app

    result = CliRunner().invoke(app, ["simulate", "--out", "/tmp/unused-endo-sim", "--preset", "huge"])
    assert result.exit_code == 2
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "unknown preset 'huge'" in lines[0]


@pytest.mark.slow
def test_parallel_workers_give_the_same_session(tiny, tmp_path):
    out = tmp_path / "parallel"
    simulate_session(out, preset="tiny", seed=3, noise=False, workers=2)
    serial, parallel = load_truth(tiny), load_truth(out)
    for seq_id, part in serial["sequences"].items():
        np.testing.assert_allclose(parallel["sequences"][seq_id]["T_tracker_camera"], part["T_tracker_camera"],
                                   atol=1e-9)
        video = f"sequences/{part['specimen']}/{seq_id}.mp4"
        for (_, _, a), (_, _, b) in zip(VideoReader(tiny / video), VideoReader(out / video), strict=True):
            assert np.abs(a.astype(int) - b).mean() < 0.5


def test_calibration_alone_is_the_sessions(tiny, tmp_path):
    """``simulate_session_calibration`` writes the very calibration recording that the whole session holds."""
    truth = load_truth(tiny)
    alone = sim_session.simulate_session_calibration(tmp_path, "tiny", seed=3, noise=False)
    np.testing.assert_array_equal(alone["frame_times_s"], truth["calibration"]["frame_times_s"])
    np.testing.assert_allclose(alone["T_tracker_camera"], truth["calibration"]["T_tracker_camera"], atol=1e-9)
    np.testing.assert_allclose(alone["T_marker_camera"], truth["T_marker_camera"], atol=1e-12)
    assert alone["time_offset_s"] == truth["time_offset_s"]
    assert (tmp_path / "tracker.csv").read_bytes() == (tiny / "calibration" / "tracker.csv").read_bytes()
    # a Preset object, as simulate_session takes one
    again = sim_session.simulate_session_calibration(tmp_path / "preset", PRESETS["tiny"], seed=3, noise=False)
    np.testing.assert_array_equal(again["T_tracker_camera"], alone["T_tracker_camera"])


def test_workers_start_after_opencv_ran_threads(tmp_path):
    # A script that ran multi-threaded OpenCV work before simulating: forked workers inherited OpenCV's thread pool
    # mid-use and waited forever (found by the realism benchmark: seed 1 after seed 0's SIFT hung). The session
    # must now finish, from a script with a main guard, as any multiprocessing program needs.
    import subprocess
    import sys

    script = tmp_path / "after_opencv.py"
    script.write_text(
        "import dataclasses, sys\n"
        "import cv2, numpy as np\n"
        "from endocal.sim.presets import PRESETS\n"
        "from endocal.sim.session import load_truth, simulate_session\n"
        "if __name__ == '__main__':\n"
        "    image = np.random.default_rng(0).integers(0, 255, (720, 1280), np.uint8)\n"
        "    for _ in range(10):\n"
        "        cv2.SIFT_create().detectAndCompute(cv2.GaussianBlur(image, (0, 0), 2), None)\n"
        "    preset = dataclasses.replace(PRESETS['tiny'], workers=2, frames=(12, 12), calib_duration_s=1.5)\n"
        "    simulate_session(sys.argv[1], preset=preset, seed=0)\n"
        "    print(len(load_truth(sys.argv[1])['sequences']))\n")
    done = subprocess.run([sys.executable, str(script), str(tmp_path / "session")], capture_output=True, text=True,
                          timeout=240, cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "3"
