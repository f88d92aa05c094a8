"""Stage one end to end on a noise-free simulated session: the dataset's anchored poses, built with the intrinsics,
hand-eye and clock offset that endo ESTIMATED (not the truth), match the simulator's camera poses."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from cli.main import app
from endocal.dataset.shard import read_shard
from endocal.geometry import anchor, geodesic_angle, invert
from endocal.sim import simulate_session
from endocal.sim.session import load_truth


def _endo(*args: str) -> None:
    result = CliRunner().invoke(app, list(args))
    assert result.exit_code == 0, result.output


@pytest.mark.slow
def test_dataset_poses_from_estimated_calibration_match_truth(tmp_path):
    session = simulate_session(tmp_path / "session", preset="tiny", seed=3, noise=False).parent
    calib = session / "calibration"
    video, times = str(calib / "calib.mp4"), str(calib / "calib.frames.csv")
    board = ("--board", "9x6", "--square", "2.5")
    _endo("calib", "intrinsics", video, "--frame-times", times, *board, "--out", str(tmp_path / "camera.json"))
    _endo("calib", "handeye", video, "--frame-times", times, "--tracker", str(calib / "tracker.csv"), "--tool",
          "Endoscope", "--camera", str(tmp_path / "camera.json"), *board, "--out", str(tmp_path / "handeye.json"))
    _endo("build-dataset", str(session / "session.toml"), "--camera", str(tmp_path / "camera.json"), "--handeye",
          str(tmp_path / "handeye.json"), "--out", str(tmp_path / "dataset"), "--smooth-ms", "0")  # noise off

    truth = load_truth(session)
    manifest = json.loads((tmp_path / "dataset" / "manifest.json").read_text())
    assert len(manifest["shards"]) == 3
    for shard in manifest["shards"]:
        seq = read_shard(tmp_path / "dataset" / shard["path"], images=False)
        seq_truth = truth["sequences"][shard["sequence"]]
        first = int(np.flatnonzero(seq.valid)[0])
        assert np.allclose(seq.pose[first], np.eye(4), atol=1e-9)
        T_true = anchor(seq_truth["T_tracker_camera"], first)
        E = invert(T_true[seq.valid]) @ seq.pose[seq.valid]
        assert np.linalg.norm(E[:, :3, 3], axis=1).max() < 0.5
        assert np.degrees(geodesic_angle(E)).max() < 0.1
        # Coverage is the tracked fraction; a frame may flip only where the estimated clock offset (sub-ms error)
        # moves it across the edge of a dropout.
        edges = np.count_nonzero(np.diff(seq_truth["tracked"].astype(int)))
        assert np.count_nonzero(seq.valid != seq_truth["tracked"]) <= edges
