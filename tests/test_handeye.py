"""Hand-eye: OpenCV's regression case, the SciKit-Surgery Viking recording, camodocal's noisy robot data."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import _handeye_data as bench
import numpy as np
import pytest
from typer.testing import CliRunner

from endocal import geometry
from endocal.errors import EndoError
from endocal.handeye import AXXB_METHODS, HandEyeResult, read_pose_lines, solve_handeye, solve_method


@pytest.mark.parametrize("method", AXXB_METHODS)
def test_opencv_regression_24871_every_axxb_method(method: str) -> None:
    G, C, X_true = bench.regression_poses()
    X, _ = solve_method(method, G, C)
    assert np.linalg.norm(X[:3, :3] - X_true[:3, :3]) < 1e-9
    assert np.linalg.norm(X[:3, 3] - X_true[:3, 3]) < 1e-9


def test_opencv_regression_24871_auto() -> None:
    G, C, X_true = bench.regression_poses()
    result = solve_handeye(G, C)
    assert np.abs(result.T_marker_camera - X_true).max() < 1e-9
    assert result.residuals["rms_rotation_deg"] < 1e-6


def _write_viking(folder: Path) -> tuple[Path, Path, Path, np.ndarray]:
    D, E, M, X_ref = bench.viking_poses()
    paths = []
    for name, poses in (("A", D), ("B", E), ("C", M)):
        np.savetxt(folder / f"{name}.txt", poses.reshape(-1, 16))
        paths.append(folder / f"{name}.txt")
    return (*paths, X_ref)


def test_viking_cli_matches_the_peers_saved_handeye(tmp_path: Path) -> None:
    from cli.main import app

    A, B, C, X_ref = _write_viking(tmp_path)
    out = tmp_path / "handeye.json"
    args = ["calib", "handeye", "--marker-poses", str(A), "--board-poses", str(B), "--board-marker-poses", str(C),
            "--out", str(out)]
    run = CliRunner().invoke(app, args)
    assert run.exit_code == 0, run.output
    result = HandEyeResult.load(out)
    rot, trans = bench.pose_error(result.T_marker_camera, X_ref)
    assert rot < 0.1 and trans < 1.0
    P_ref = np.loadtxt(bench.VIKING / "calib.left.pattern2marker.txt")
    rot_p, trans_p = bench.pose_error(result.T_boardmarker_board, P_ref)
    assert rot_p < 0.2 and trans_p < 1.0
    doc = json.loads(out.read_text())
    assert doc["schema"] == "endo.handeye" and doc["T_tracker_board"] is None
    assert set(doc["methods"]) >= {"tsai", "park", "shah"} and doc["method"] == result.method
    assert out.with_suffix(".png").stat().st_size > 1000
    assert "chosen" in run.output
    refused = CliRunner().invoke(app, args)
    assert refused.exit_code == 2 and "--force" in refused.output


def test_a_failed_write_replaces_neither_the_json_nor_its_picture(tmp_path: Path, monkeypatch) -> None:
    # The picture was renamed into place first: a full disk while writing handeye.json left the new picture
    # beside the earlier handeye.json.
    import errno

    from cli.main import app

    A, B, C, _ = _write_viking(tmp_path)
    out = tmp_path / "handeye.json"
    args = ["calib", "handeye", "--marker-poses", str(A), "--board-poses", str(B), "--board-marker-poses", str(C),
            "--out", str(out), "--force"]
    assert CliRunner().invoke(app, args).exit_code == 0
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}

    def disk_full(self, path, **kwargs):
        Path(path).write_text("{")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(HandEyeResult, "save", disk_full)
    run = CliRunner().invoke(app, args)
    assert run.exit_code == 1 and f"{out}: No space left on device; the disk is full" in run.output
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("severity", [((10, 30), (20, 60)), ((2, 5), (2, 5))], ids=["gross", "2-5deg"])
def test_viking_with_ten_percent_corrupted_pairs_barely_moves(seed: int, severity: tuple) -> None:
    D, E, M, _ = bench.viking_poses()
    clean = solve_handeye(D, E, T_tracker_boardmarker=M)
    D2, E2, M2 = bench.corrupt_pairs(D, E, M, 0.1, seed, *severity)
    noisy = solve_handeye(D2, E2, T_tracker_boardmarker=M2)
    rot, trans = bench.pose_error(noisy.T_marker_camera, clean.T_marker_camera)
    assert rot < 0.2 and trans < 1.0
    assert any(f.get("index") == 10 for f in noisy.flagged)


def test_camodocal_flags_outliers_and_near_duplicates() -> None:
    T_base_ee, T_camera_tag = bench.camodocal_poses()
    result = solve_handeye(T_base_ee, T_camera_tag)
    reasons = {f["index"]: f["reason"] for f in result.flagged if "index" in f}
    assert "near-duplicate of pair 28" in reasons[29]
    assert "screw-angle" in reasons[21] and "screw-angle" in reasons[36]
    assert 21 not in result.inliers and 36 not in result.inliers
    # Park, Horaud and Shah agree with each other on this data (PROVENANCE.md): the chosen one is among them.
    park = result.methods["park"]
    assert park["rot_deg"] < 0.5 and park["trans_mm"] < 3.0


def _synthetic(n: int, axes: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = geometry.from_rt(geometry.rotvec_to_matrix(np.array([0.2, 0.5, -0.1])), np.array([5.0, -10.0, 140.0]))
    Z = geometry.from_rt(geometry.rotvec_to_matrix(np.array([1.0, 0.1, 0.3])), np.array([50.0, 20.0, -1300.0]))
    rotvecs = axes[rng.integers(0, len(axes), n)] * rng.uniform(-0.5, 0.5, (n, 1))
    T_board_camera = geometry.from_rt(geometry.rotvec_to_matrix(rotvecs), rng.normal(0, 20, (n, 3)) + [0, 0, -60])
    T_camera_board = geometry.invert(T_board_camera)
    T_tracker_marker = Z @ T_board_camera @ geometry.invert(X)
    return T_tracker_marker, T_camera_board, X, Z


def test_exact_synthetic_data_every_method_including_axzb() -> None:
    T_tracker_marker, T_camera_board, X, Z = _synthetic(12, np.eye(3))
    for method in ("park", "shah", "daniilidis"):
        result = solve_handeye(T_tracker_marker, T_camera_board, method=method)
        assert bench.pose_error(result.T_marker_camera, X)[0] < 1e-6
        assert bench.pose_error(result.T_tracker_board, Z)[1] < 1e-5


def test_degenerate_motion_is_refused_with_advice() -> None:
    one_axis = _synthetic(10, np.array([[0.0, 0.0, 1.0]]))
    with pytest.raises(EndoError, match="nearly one axis.*tilting"):
        solve_handeye(one_axis[0], one_axis[1])
    T_tracker_marker, T_camera_board, _, _ = _synthetic(10, np.eye(3) * 0.01)
    with pytest.raises(EndoError, match="rotates at most"):
        solve_handeye(T_tracker_marker, T_camera_board)


def test_motion_about_one_axis_and_a_little_of_another_warns() -> None:
    # +-30 deg about z with a +-3.5 deg wobble about x (spread 0.125): solvable, but a review measured up to 1.2 deg
    # of error from such motion under 0.2 deg of tracker noise; it passed without a word.
    rng = np.random.default_rng(3)
    three_axes = _synthetic(30, np.eye(3))
    X, Z = three_axes[2], three_axes[3]
    rotvecs = np.c_[rng.uniform(-3.5, 3.5, 30), np.zeros(30), rng.uniform(-30, 30, 30)] * np.pi / 180
    T_board_camera = geometry.from_rt(geometry.rotvec_to_matrix(rotvecs), rng.normal(0, 20, (30, 3)) + [0, 0, -60])
    with pytest.warns(UserWarning, match="mostly about one axis.*tilting"):
        narrow = solve_handeye(Z @ T_board_camera @ geometry.invert(X), geometry.invert(T_board_camera))
    assert bench.pose_error(narrow.T_marker_camera, X)[0] < 1e-6  # noise-free: still exact
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        solve_handeye(three_axes[0], three_axes[1])


def test_save_load_round_trip_and_pose_lines(tmp_path: Path) -> None:
    T_tracker_marker, T_camera_board, X, _ = _synthetic(8, np.eye(3))
    result = solve_handeye(T_tracker_marker, T_camera_board)
    result.save(tmp_path / "he.json")
    back = HandEyeResult.load(tmp_path / "he.json")
    np.testing.assert_allclose(back.T_marker_camera, result.T_marker_camera)
    assert back.method == result.method and back.inliers == result.inliers
    lines = tmp_path / "poses.txt"
    lines.write_text("# T_tracker_marker\n" + " ".join(map(str, X[:3].ravel())) + "\n"
                     + ",".join(map(str, X.ravel())) + "\n")
    np.testing.assert_allclose(read_pose_lines(lines), np.stack([X, X]))
    lines.write_text("1 2 3\n")
    with pytest.raises(EndoError, match="12 or 16"):
        read_pose_lines(lines)


def test_cli_pose_file_mode_errors(tmp_path: Path) -> None:
    from cli.main import app

    A, B, _, _ = _write_viking(tmp_path)
    run = CliRunner().invoke(app, ["calib", "handeye", "--marker-poses", str(A), "--out", str(tmp_path / "h.json")])
    assert run.exit_code == 2 and "--board-poses" in run.output
    short = tmp_path / "short.txt"
    short.write_text("\n".join(A.read_text().splitlines()[:5]) + "\n")
    run = CliRunner().invoke(app, ["calib", "handeye", "--marker-poses", str(short), "--board-poses", str(B),
                                   "--out", str(tmp_path / "h.json")])
    assert run.exit_code == 2 and "different numbers of poses" in run.output
    assert not (tmp_path / "h.json").exists()
    run = CliRunner().invoke(app, ["calib", "handeye", "--marker-poses", str(A), "--board-poses", str(B),
                                   "--method", "zhang", "--out", str(tmp_path / "h.json")])
    assert run.exit_code == 2 and "unknown hand-eye method" in run.output
    run = CliRunner().invoke(app, ["calib", "handeye", str(A), "--marker-poses", str(A), "--board-poses", str(B),
                                   "--out", str(tmp_path / "h.json")])
    assert run.exit_code == 2 and "not both" in run.output
    # An 8x6 board looks the same after a half turn: its PnP poses would flip between frames.
    from endocal.boards import board_dict
    from endocal.camera import CameraModel
    from endocal.checkerboard import BoardSpec

    camera = tmp_path / "camera.json"
    CameraModel("pinhole", 64, 64, np.diag([60.0, 60.0, 1.0]), np.zeros(5)).save(
        camera, config={"board": board_dict(BoardSpec(8, 6, 2.5))})
    run = CliRunner().invoke(app, ["calib", "handeye", str(A), "--tracker", str(A), "--camera", str(camera),
                                   "--out", str(tmp_path / "h.json")])
    assert run.exit_code == 2 and "half turn" in run.output
    assert not (tmp_path / "h.json").exists()


def test_an_offset_std_that_failed_is_written_as_null_and_read_back(tmp_path: Path) -> None:
    """A joint refinement whose offset std failed (NaN) wrote a bare NaN: not JSON, and refused when read back."""
    T_tracker_marker, T_camera_board, _, _ = _synthetic(8, np.eye(3))
    result = solve_handeye(T_tracker_marker, T_camera_board)
    result.time_offset_std_s = float("nan")
    result.save(tmp_path / "he.json")

    def no_constants(name: str) -> None:
        raise AssertionError(f"{name} is not JSON")

    doc = json.loads((tmp_path / "he.json").read_text(), parse_constant=no_constants)
    assert doc["time_offset_std_s"] is None
    assert HandEyeResult.load(tmp_path / "he.json").time_offset_std_s is None


def test_a_pose_file_of_3000_pairs_is_solved_in_seconds(tmp_path: Path) -> None:
    """Pairwise tests and OpenCV's solvers grow with the square of the pairs: 3000 took minutes and gigabytes, and
    now a few seconds on evenly spread pairs, every pair still checked for duplicates, consensus and residuals."""
    import time

    from endocal.handeye import solve_pose_files

    rng = np.random.default_rng(7)
    n = 3000
    X = geometry.from_rt(geometry.rotvec_to_matrix(np.array([0.2, 0.5, -0.1])), np.array([5.0, -10.0, 140.0]))
    Z = geometry.from_rt(geometry.rotvec_to_matrix(np.array([1.0, 0.1, 0.3])), np.array([50.0, 20.0, -1300.0]))
    T_board_camera = geometry.from_rt(geometry.rotvec_to_matrix(rng.normal(0, 0.3, (n, 3))),
                                      rng.normal(0, 20, (n, 3)) + [0, 0, -60])
    noise = geometry.pose6d_to_matrix(np.concatenate([rng.normal(0, np.radians(0.05), (n, 3)),
                                                      rng.normal(0, 0.05, (n, 3))], 1))
    T_camera_board = geometry.invert(T_board_camera @ noise)
    T_tracker_marker = Z @ T_board_camera @ geometry.invert(X)
    T_camera_board[17], T_tracker_marker[17] = T_camera_board[16], T_tracker_marker[16]  # a repeated line
    marker, board = tmp_path / "marker.txt", tmp_path / "board.txt"
    np.savetxt(marker, T_tracker_marker.reshape(n, 16))
    np.savetxt(board, T_camera_board.reshape(n, 16))
    start = time.perf_counter()
    result = solve_pose_files(marker, board)
    assert time.perf_counter() - start < 60
    rot, trans = bench.pose_error(result.T_marker_camera, X)
    assert rot < 0.05 and trans < 0.5
    assert any(f.get("index") == 17 and "near-duplicate of pair 16" in f["reason"] for f in result.flagged)
    assert len(result.residuals["rotation_deg"]) == n and len(result.inliers) > 0.95 * n
