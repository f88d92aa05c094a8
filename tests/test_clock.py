"""Per-sequence clock check (endocal.clock): apparent rotation from tracked features, the offset regression, and
build-dataset on a simulated session whose second sequence's clock was shifted (endocal.sim clock_shifts)."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest

from endocal import geometry as g
from endocal.clock import apparent_rotation, estimate_offset
from endocal.tracking.stream import PoseStream

K = np.array([[60.0, 0, 79.5], [0, 60.0, 79.5], [0, 0, 1]])


def test_apparent_rotation_of_a_rotated_view_matches_the_rotation():
    # A distant textured scene seen before and after a pure camera rotation: the image maps by K R K^-1.
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.integers(0, 255, (160, 160)).astype(np.uint8), (0, 0), 1.5)
    texture = cv2.normalize(texture, None, 0, 255, cv2.NORM_MINMAX)
    mask = np.zeros((160, 160), bool)
    mask[20:140, 20:140] = True
    for rotvec_deg in ([0.8, -0.5, 1.2], [0.0, 0.0, 2.0], [-1.5, 0.7, 0.0]):
        R_b_a = g.rotvec_to_matrix(np.radians(rotvec_deg))
        image_b = cv2.warpPerspective(texture, K @ R_b_a @ np.linalg.inv(K), (160, 160), flags=cv2.INTER_CUBIC)
        got = np.degrees(apparent_rotation(texture, image_b, K, mask))
        assert np.abs(got - rotvec_deg).max() < 0.05, (got, rotvec_deg)
    assert np.isnan(apparent_rotation(np.zeros((160, 160), np.uint8), texture, K, mask)).all()


def _stream(times: np.ndarray, T_tracker_marker: np.ndarray) -> PoseStream:
    n = len(times)
    return PoseStream("Endoscope", times, T_tracker_marker, np.ones(n, bool), np.full(n, "OK", object),
                      np.full(n, np.nan), np.arange(n))


@pytest.mark.parametrize("true_offset_s", [-0.12, 0.0, 0.043])
def test_offset_regression_recovers_a_known_offset_despite_parallax(true_offset_s):
    # Apparent rotation = true rotation + a parallax term linear in the translation (+ noise), at capture times;
    # the tracker runs at 60 Hz with tracker = capture + offset. Searched from 40 ms off the truth.
    rng = np.random.default_rng(1)
    T_marker_camera = g.from_rt(g.rotvec_to_matrix(np.array([0.2, -0.1, 0.4])), np.array([3.0, -2.0, 150.0]))
    control = rng.normal(0, 1, (40, 6))

    def T_tracker_camera(t_capture: np.ndarray) -> np.ndarray:
        u = np.clip((t_capture - 100.0) / 12.0, 0, 1) * 39
        k = np.minimum(u.astype(int), 38)
        w = (u - k)[:, None]
        smooth = (1 - w) * control[k] + w * control[k + 1]  # piecewise-linear controls, smoothed below
        return g.from_rt(g.rotvec_to_matrix(0.25 * smooth[:, :3]), 4.0 * smooth[:, 3:])

    t_log = np.arange(99.0, 113.0, 1 / 60.0)
    fine = np.arange(t_log[0] - 0.3, t_log[-1] + 0.3, 0.005)
    kernel = np.exp(-0.5 * (np.arange(-60, 61) * 0.005 / 0.08) ** 2)
    kernel /= kernel.sum()
    pose6 = np.stack([np.convolve(g.matrix_to_pose6d(T_tracker_camera(fine))[:, k], kernel, "same")
                      for k in range(6)], 1)

    def camera(t_capture: np.ndarray) -> np.ndarray:
        return g.pose6d_to_matrix(np.stack([np.interp(t_capture, fine, pose6[:, k]) for k in range(6)], 1))

    stream = _stream(t_log, camera(t_log - true_offset_s) @ g.invert(T_marker_camera))
    t_first = 100.5 + np.arange(300) / 30.0
    t_second = t_first + 0.1
    T_b_a = g.relative(camera(t_second), camera(t_first))
    parallax = np.array([[0.0, 0.02, 0.0], [-0.02, 0.0, 0.0], [0.0, 0.0, 0.0]])
    rotvec = g.matrix_to_rotvec(T_b_a[:, :3, :3]) + T_b_a[:, :3, 3] @ parallax.T
    rotvec += rng.normal(0, np.radians(0.05), rotvec.shape)
    est = estimate_offset(t_first, t_second, rotvec, stream, T_marker_camera, true_offset_s + 0.04)
    assert est is not None and abs(est.offset_s - true_offset_s) < 1e-3, est
    assert 0 < est.std_s < 3e-3 and est.pairs == 300 and est.r2 > 0.9
    # A camera that does not turn cannot tell its clock.
    assert estimate_offset(t_first, t_second, 0 * rotvec, stream, T_marker_camera, 0.0) is None


@pytest.mark.slow
def test_build_dataset_reports_a_shifted_sequence_clock(tmp_path):
    # A restarted capture card: S02's tracker clock is 40 ms off the calibration's. build-dataset (with the true
    # calibration) must report every sequence's own offset, consistent with the truth within its uncertainty, and
    # warn about S02. Sequences of 8 s (240 frames), the calibration recording cut short (not used here). On such
    # short sequences the estimate scatters by ~10 ms, so an unshifted sequence may be warned about too.
    from endocal.artifacts import header, write_json
    from endocal.dataset.build import BuildConfig, build_dataset
    from endocal.sim.presets import PRESETS
    from endocal.sim.session import load_truth, simulate_session

    preset = dataclasses.replace(PRESETS["tiny"], frames=(240, 240), image_size=160, calib_duration_s=1.5)
    session = simulate_session(tmp_path / "session", preset, seed=0, clock_shifts={"S02_L_pre": 0.04})
    truth = load_truth(tmp_path / "session")
    doc = header("endo.handeye", 1)
    doc.update({"T_marker_camera": truth["T_marker_camera"], "time_offset_s": truth["time_offset_s"]})
    handeye = write_json(tmp_path / "handeye.json", doc)
    camera = truth["camera"].save(tmp_path / "camera.json")
    result = build_dataset(session, camera, handeye, tmp_path / "ds", BuildConfig())
    shards = {s["sequence"]: s for s in json.loads((tmp_path / "ds" / "manifest.json").read_text())["shards"]}
    report = {s.sequence: (s.clock, truth["sequences"][s.sequence]["time_offset_s"]) for s in result.sequences}
    for sequence, (clock, true_offset) in report.items():
        assert clock is not None and clock.std_s < 0.04, report
        assert abs(clock.offset_s - true_offset) < 3 * clock.std_s, report
        assert shards[sequence]["clock_check"]["offset_s"] == pytest.approx(clock.offset_s)
        assert shards[sequence]["time_offset_s"] == truth["time_offset_s"]
    assert truth["sequences"]["S02_L_pre"]["time_offset_s"] == pytest.approx(truth["time_offset_s"] + 0.04)
    assert any(w.startswith("S02_L_pre:") for w in result.warnings), (result.warnings, report)
    # Off, nothing is estimated.
    off = build_dataset(session, camera, handeye, tmp_path / "ds", BuildConfig(clock_check=False))
    assert all(s.clock is None for s in off.sequences) and not off.warnings


def test_simulator_refuses_a_clock_shift_for_an_unknown_sequence(tmp_path):
    from endocal.errors import EndoError
    from endocal.sim.session import simulate_session

    with pytest.raises(EndoError, match="unknown sequences S09_L_pre"):
        simulate_session(tmp_path / "a", "tiny", clock_shifts={"S09_L_pre": 0.04})
    assert list(tmp_path.iterdir()) == []
