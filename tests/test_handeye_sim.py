"""End to end: a simulated calibration recording (30 fps video, 60 Hz NDI Track log, known clock offset) through
``endo calib handeye VIDEO --tracker ...``."""

from __future__ import annotations

from pathlib import Path

import _handeye_data as bench
import pytest
from typer.testing import CliRunner

from endocal.handeye import HandEyeResult


@pytest.mark.slow
def test_simulated_recording_offset_and_handeye_through_cli(tmp_path: Path) -> None:
    from cli.main import app

    offset_s = -0.163
    truth = bench.simulate_recording(tmp_path, offset_s, duration_s=8.0, size=240)
    out = tmp_path / "handeye.json"
    run = CliRunner().invoke(app, ["calib", "handeye", str(truth["video"]), "--tracker", str(truth["tracker"]),
                                   "--tool", "Endoscope", "--camera", str(truth["camera"]), "--board", "9x6",
                                   "--square", "2.5", "--frame-times", str(truth["frame_times"]), "--out", str(out)])
    assert run.exit_code == 0, run.output
    result = HandEyeResult.load(out)
    assert abs(result.time_offset_s - offset_s) < 0.002
    assert 0 < result.time_offset_std_s < 0.002
    rot, trans = bench.pose_error(result.T_marker_camera, truth["T_marker_camera"])
    assert rot < 0.2 and trans < 0.5
    rot_board, trans_board = bench.pose_error(result.T_tracker_board, truth["T_tracker_board"])
    assert rot_board < 0.2 and trans_board < 1.0
    assert out.with_suffix(".png").is_file()
