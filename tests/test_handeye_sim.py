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
    # The same log as a lab's generic CSV (milliseconds, metres, scalar-first quaternion, dropouts left out), named
    # by flags: the same hand-eye and offset (the corners come from the cache beside camera.json).
    import numpy as np

    from endocal import geometry
    from endocal.tracking import read_tracker

    stream = read_tracker(truth["tracker"], tool="Endoscope")["Endoscope"]
    ok = stream.ok & np.all(np.isfinite(stream.T_tracker_tool.reshape(len(stream.times), -1)), axis=1)
    q = geometry.matrix_to_quat(stream.T_tracker_tool[ok, :3, :3])
    rows = np.column_stack([stream.times[ok] * 1e3, stream.T_tracker_tool[ok, :3, 3] / 1e3, q])
    generic = tmp_path / "log.csv"
    generic.write_text("time_ms,x_m,y_m,z_m,qw,qx,qy,qz\n" + "".join(",".join(f"{v:.17g}" for v in r) + "\n"
                                                                    for r in rows))
    args = ["calib", "handeye", str(truth["video"]), "--tracker", str(generic), "--camera", str(truth["camera"]),
            "--board", "9x6", "--square", "2.5", "--frame-times", str(truth["frame_times"]), "--out",
            str(tmp_path / "csv.json")]
    refused = CliRunner().invoke(app, [*args, "--position-scale", "1000"])
    assert refused.exit_code != 0 and "--position-scale applies to generic logs only" in refused.output
    run = CliRunner().invoke(app, [*args, "--tracker-format", "csv", "--columns", "t tx ty tz qw qx qy qz",
                                   "--position-scale", "1000", "--time-scale", "0.001"])
    assert run.exit_code == 0, run.output
    again = HandEyeResult.load(tmp_path / "csv.json")
    assert abs(again.time_offset_s - result.time_offset_s) < 1e-6
    assert max(bench.pose_error(again.T_marker_camera, result.T_marker_camera)) < 1e-4


def _rhythmic(freq_hz: float):
    """A back-and-forth tilt at one rhythm (what "tilt the scope to and fro" gives): its speed repeats every period."""
    import numpy as np

    from endocal import geometry

    def T_board_camera(tau, centre, radius):
        phase = 2 * np.pi * freq_hz * tau
        az, el, roll = (np.radians(a * np.sin(phase + p)) for a, p in ((22, 0), (15, 1), (20, 2)))
        direction = np.stack([np.sin(az) * np.cos(el), np.sin(el), -np.cos(az) * np.cos(el)], 1)
        z = -direction
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        R = np.stack([x, np.cross(z, x), z], 2) @ geometry.rotvec_to_matrix(np.stack([0 * roll, 0 * roll, roll], 1))
        return geometry.from_rt(R, centre + radius * direction)

    return T_board_camera


def _analytic_recording(offset_s: float, seed: int = 0, wiggle=None):
    """Board corners projected (0.15 px noise) along the calibration wiggle (or ``wiggle``) at 30 fps, and the noisy
    60 Hz marker log covering the video +- 1 s; tracker time = capture time + ``offset_s``."""
    import numpy as np

    from endocal import geometry
    from endocal.camera import CameraModel
    from endocal.checkerboard import BoardSpec
    from endocal.tracking.stream import PoseStream

    rng = np.random.default_rng(seed)
    wiggle = wiggle or bench._T_board_camera
    camera = CameraModel("pinhole", 640, 640, np.array([[600.0, 0, 320], [0, 600.0, 320], [0, 0, 1]]),
                         np.array([-0.05, 0.01, 0, 0, 0]))
    obj = BoardSpec(9, 6, 2.5).object_points()
    tau_video = np.arange(450) / 30.0
    T_camera_board = geometry.invert(wiggle(tau_video, obj.mean(0), 45.0))
    corners = [camera.project(obj @ T[:3, :3].T + T[:3, 3]) + rng.normal(0, 0.15, (len(obj), 2))
               for T in T_camera_board]
    t_tracker = np.arange(offset_s - 1.0, offset_s + 16.0, 1 / 60.0)
    T_tracker_marker = (bench.SIM_T_TRACKER_BOARD @ wiggle(t_tracker - offset_s, obj.mean(0), 45.0)
                        @ geometry.invert(bench.SIM_T_MARKER_CAMERA))
    noise = geometry.pose6d_to_matrix(np.concatenate([rng.normal(0, np.radians(0.2), (t_tracker.size, 3)),
                                                      rng.normal(0, 0.25, (t_tracker.size, 3))], 1))
    n = t_tracker.size
    stream = PoseStream("E", t_tracker, T_tracker_marker @ noise, np.ones(n, bool), np.array(["OK"] * n, object),
                        np.full(n, 0.2), np.arange(n), {})
    return tau_video, corners, [obj] * len(corners), camera, stream


@pytest.mark.parametrize("offset_s", [2.6, 4.0])
def test_an_offset_beyond_the_search_range_is_refused_not_saved(offset_s: float) -> None:
    """The clocks differ by more than --offset-range: a false correlation peak inside the range led the refinement
    to a hand-eye 177 deg off; the result's residuals now refuse it."""
    from endocal.errors import EndoError
    from endocal.handeye import calibrate_from_detections

    times, corners, obj, camera, stream = _analytic_recording(offset_s)
    with pytest.raises(EndoError, match="widen the offset search range"):
        calibrate_from_detections(times, corners, obj, camera, stream, offset_range_s=2.0)
    result, _ = calibrate_from_detections(times, corners, obj, camera, stream, offset_range_s=5.0)
    assert abs(result.time_offset_s - offset_s) < 0.002


def test_flipped_board_poses_stay_out_of_the_joint_refinement(monkeypatch: pytest.MonkeyPatch) -> None:
    """9 of 450 board poses 15 deg off (a PnP solution gone wrong): the linear solve rejects them; the joint fit,
    which used every frame, was pulled 0.3 deg off by them (2 deg with 22) and now leaves them out."""
    import numpy as np

    import endocal.handeye as handeye
    from endocal import geometry

    times, corners, obj, camera, stream = _analytic_recording(0.137)
    bad = np.random.default_rng(5).choice(len(times), 9, replace=False)
    exact = handeye.board_poses_pnp

    def with_flips(image_points, object_points, cam):
        T = exact(image_points, object_points, cam)
        for k in bad:
            axis = T[k, :3, 0] * np.cos(0.7) + T[k, :3, 1] * np.sin(0.7)
            T[k, :3, :3] = geometry.rotvec_to_matrix(axis * np.radians(15)) @ T[k, :3, :3]
        return T

    monkeypatch.setattr(handeye, "board_poses_pnp", with_flips)
    result, _ = handeye.calibrate_from_detections(times, corners, obj, camera, stream)
    rot_deg, trans_mm = bench.pose_error(result.T_marker_camera, bench.SIM_T_MARKER_CAMERA)
    assert rot_deg < 0.1 and trans_mm < 0.2
    assert {f["frame"] for f in result.flagged if "frame" in f} >= set(bad.tolist())
    assert abs(result.time_offset_s - 0.137) < 0.002


@pytest.mark.parametrize("freq_hz", [0.5, 0.8])
def test_a_rhythmic_wiggle_does_not_put_the_offset_a_period_off(freq_hz: float) -> None:
    """A to-and-fro tilt at 0.5 or 0.8 Hz correlates a period away as well as at the truth (0.5 Hz: -1.82 s had
    the highest peak): each such peak is refined and the best fit kept."""
    from endocal.handeye import calibrate_from_detections

    times, corners, obj, camera, stream = _analytic_recording(0.137, wiggle=_rhythmic(freq_hz))
    result, coarse = calibrate_from_detections(times, corners, obj, camera, stream)
    assert coarse.rivals  # the correlation alone could not tell
    assert abs(result.time_offset_s - 0.137) < 0.010


def test_rival_peaks_whose_refinements_all_fail_leave_the_first_fit(monkeypatch: pytest.MonkeyPatch) -> None:
    """The correlation has a rival peak, but the refinement there fails (too few tracked frames near it): the fit
    at the main peak is kept and no offset ambiguity is reported (it used to read a second fit that was not there)."""
    import endocal.handeye as handeye
    from endocal import sync
    from endocal.errors import EndoError

    times, corners, obj, camera, stream = _analytic_recording(0.137)
    real_coarse, real_refine = sync.coarse_offset, handeye.refine_offset_handeye
    rival_s = 1.5

    def with_rival(*args, **kwargs):
        coarse = real_coarse(*args, **kwargs)
        coarse.rivals = [(rival_s, 0.95 * coarse.peak)]
        return coarse

    def failing_at_rival(stream, frame_times, T_camera_board, offset0, *args, **kwargs):
        if offset0 == rival_s:
            raise EndoError("fewer than 3 video frames have a tracked marker pose near them")
        return real_refine(stream, frame_times, T_camera_board, offset0, *args, **kwargs)

    monkeypatch.setattr(sync, "coarse_offset", with_rival)
    monkeypatch.setattr(handeye, "refine_offset_handeye", failing_at_rival)
    result, coarse = handeye.calibrate_from_detections(times, corners, obj, camera, stream)
    assert coarse.rivals == [(rival_s, pytest.approx(0.95 * coarse.peak))]
    assert abs(result.time_offset_s - 0.137) < 0.002
    assert "offset_ambiguity" not in result.extra
    assert not any(f.get("method") == "clock offset" for f in result.flagged)
