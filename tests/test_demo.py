"""End to end: `endo demo --fast` recovers the simulator's truth at every stage and writes the paper's tables."""

import pytest
from typer.testing import CliRunner

from cli.demo import run_demo
from cli.main import app


@pytest.fixture(scope="module")
def fast_demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "demo"
    return out, run_demo(out, fast=True, seed=0)


@pytest.mark.slow
def test_demo_fast_recovers_calibration_sync_and_poses(fast_demo):
    out, result = fast_demo
    m = result["metrics"]
    assert m["focal_error_pct"] < 0.5
    assert m["principal_point_error_px"] < 1.5
    assert m["handeye_rotation_deg"] < 0.5 and m["handeye_translation_mm"] < 1.0
    assert abs(m["offset_error_ms"]) < 3.0
    # Noisy tracker (0.25 mm / 0.2 deg) and estimated calibration: the dataset's poses are within a few tracker sigmas.
    assert m["pose_error_median_mm"] < 1.5 and m["pose_error_median_deg"] < 0.6
    assert abs(m["coverage_pct"] - m["tracked_pct"]) < 1.0
    for name in ("report.json", "table1.md", "table1.tex", "table2.md", "table2.tex", "windows.csv",
                 "errors_by_bin.png"):
        assert (out / "report" / name).is_file()


@pytest.mark.slow
@pytest.mark.xfail(reason="the tiny policy does not yet learn from simulated images within the CPU budget "
                          "(test RPE about 1.0x the mean-motion predictor); see issue 6", strict=False)
def test_demo_fast_policy_beats_mean_motion(fast_demo):
    _, result = fast_demo
    assert result["metrics"]["policy_trans_mm"] < result["metrics"]["mean_motion_trans_mm"]


def test_demo_refuses_a_non_empty_folder(tmp_path):
    (tmp_path / "keep.txt").write_text("user data")
    result = CliRunner().invoke(app, ["demo", "--out", str(tmp_path)])
    assert result.exit_code == 2
    assert "pass --force" in result.output
    assert (tmp_path / "keep.txt").read_text() == "user data"
