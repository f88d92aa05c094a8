"""End to end: `endo demo --fast` recovers the simulator's truth at every stage and the policy beats mean motion."""

import pytest
from typer.testing import CliRunner

from cli.demo import run_demo
from cli.main import app


@pytest.mark.slow
def test_demo_fast_recovers_truth(tmp_path):
    result = run_demo(tmp_path / "demo", fast=True, seed=0)
    m = result["metrics"]
    assert m["focal_error_pct"] < 0.5
    assert m["principal_point_error_px"] < 1.5
    assert m["handeye_rotation_deg"] < 0.5 and m["handeye_translation_mm"] < 1.0
    assert abs(m["offset_error_ms"]) < 3.0
    # Noisy tracker (0.25 mm / 0.2 deg) and estimated calibration: the dataset's poses are within a few tracker sigmas.
    assert m["pose_error_median_mm"] < 1.5 and m["pose_error_median_deg"] < 0.6
    assert abs(m["coverage_pct"] - m["tracked_pct"]) < 1.0
    assert m["policy_trans_mm"] < m["mean_motion_trans_mm"]
    for name in ("report.json", "table1.md", "table2.tex", "errors_by_bin.png"):
        assert (tmp_path / "demo" / "report" / name).is_file()


def test_demo_refuses_a_non_empty_folder(tmp_path):
    (tmp_path / "keep.txt").write_text("user data")
    result = CliRunner().invoke(app, ["demo", "--out", str(tmp_path)])
    assert result.exit_code == 2
    assert "pass --force" in result.output
    assert (tmp_path / "keep.txt").read_text() == "user data"
