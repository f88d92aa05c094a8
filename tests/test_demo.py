"""End to end: `endo demo` recovers the simulator's truth at every stage, writes the paper's tables, and SfM loses
track where real sinus video makes it lose track; the tiny policy, reading the flow chained through its windows, beats
the constant mean motion.

The full demo (about 8 minutes here), not `--fast`: the tiny policy needs its 16 epochs over the demo's 24 training
scenes to learn motion (with `--fast`'s 8 epochs over 12 scenes it scores like the mean motion).
"""

import json

import pytest
from typer.testing import CliRunner

from cli.main import app


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "demo"
    run = CliRunner().invoke(app, ["demo", "--out", str(out), "--seed", "0"])
    assert run.exit_code == 0, run.output
    return out, json.loads((out / "demo_summary.json").read_text())


@pytest.mark.slow
def test_demo_recovers_calibration_sync_and_poses(demo):
    out, result = demo
    m = result["metrics"]
    assert m["focal_error_pct"] < 0.5
    assert m["principal_point_error_px"] < 1.5
    assert m["handeye_rotation_deg"] < 0.5 and m["handeye_translation_mm"] < 1.0
    assert abs(m["offset_error_ms"]) < 3.0
    # Noisy tracker (0.25 mm / 0.2 deg per sample), smoothed, and estimated calibration.
    assert m["pose_error_median_mm"] < 0.5 and m["pose_error_median_deg"] < 0.2
    assert abs(m["coverage_pct"] - m["tracked_pct"]) < 1.0
    for name in ("report.json", "table1.md", "table1.tex", "table2.md", "table2.tex", "windows.csv",
                 "errors_by_bin.png"):
        assert (out / "report" / name).is_file()


@pytest.mark.slow
def test_demo_policy_beats_mean_motion(demo):
    """0.61 / 0.59 / 0.49x the mean motion on seeds 0-2 with the rolled and mirrored training windows (0.73 / 0.59 /
    0.59x without them, 0.90-0.97x with the two-frame flow). The bar is issue 13's; over training seeds on seed 0's
    session the policy scored 0.61-0.67x, which another CPU's arithmetic can stand in for."""
    m = demo[1]["metrics"]
    ratio = m["policy_trans_mm"] / m["mean_motion_trans_mm"]
    assert ratio < 0.8, f"policy at {ratio:.3f}x the constant mean motion"


@pytest.mark.slow
def test_demo_sfm_loses_track_on_the_challenge_sequence_and_in_low_texture(demo):
    m = demo[1]["metrics"]
    if "sfm_coverage_pct" not in m:
        pytest.skip("pycolmap is not installed (the test extra has it)")
    assert m["sfm_coverage_pct"] < 95.0
    assert m["sfm_challenge_coverage_pct"] <= 60.0  # the demo breaks the test split's challenge sequence out
    # Low-texture windows are the ones SfM cannot register; where it registers some, they are the worse ones.
    assert m["sfm_texture_low_coverage_pct"] < m["sfm_texture_high_coverage_pct"]
    assert m["sfm_texture_low_windows"] < m["sfm_texture_high_windows"]
    if m["sfm_texture_low_windows"] > 0:
        assert m["sfm_texture_low_mm"] > m["sfm_texture_high_mm"]


def test_demo_refuses_a_non_empty_folder(tmp_path):
    (tmp_path / "keep.txt").write_text("user data")
    result = CliRunner().invoke(app, ["demo", "--out", str(tmp_path)])
    assert result.exit_code == 2
    assert "choose another folder" in result.output and "pass --force" not in result.output  # not an old demo
    assert (tmp_path / "keep.txt").read_text() == "user data"


def test_demo_refuses_zero_epochs_before_any_work(tmp_path):
    result = CliRunner().invoke(app, ["demo", "--out", str(tmp_path / "d"), "--epochs", "0"])
    assert result.exit_code == 2 and "epochs" in result.output
    assert not (tmp_path / "d").exists()  # nothing simulated or calibrated first
    result = CliRunner().invoke(app, ["demo", "--out", str(tmp_path / "d"), "--seed", "-1"])
    assert result.exit_code == 2 and "seed" in result.output and len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "d").exists()


def test_demo_reruns_over_what_a_demo_killed_while_simulating_left(tmp_path, monkeypatch):
    import cli.demo

    # A kill -9 during the simulate stage leaves only the session's temporary folder (of a process now gone).
    stale = tmp_path / "d" / ".session.pid999999999.x1.part"
    stale.mkdir(parents=True)
    (stale / "S01_L_pre.mp4").write_bytes(b"half")
    monkeypatch.setattr(cli.demo, "run_demo", lambda *a, **k: (_ for _ in ()).throw(SystemExit(7)))
    result = CliRunner().invoke(app, ["demo", "--out", str(tmp_path / "d")])
    assert result.exit_code == 7, result.output  # past the folder check, into the demo itself
    assert not stale.exists()
