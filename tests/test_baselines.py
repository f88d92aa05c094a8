"""Trajectory import (TUM, COLMAP/GLOMAP text and binary), Sim(3) alignment and the sanity predictors."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from endocal.errors import EndoError
from endocal.export.trajectory import write_tum
from endocal.geometry import Sim3, from_rt, invert, matrix_to_quat, poses_from_steps, rotvec_to_matrix
from endotrain.eval import metrics
from endotrain.eval.baselines import sanity
from endotrain.eval.baselines.alignment import align_trajectory
from endotrain.eval.baselines.trajectory_io import (
    Trajectory,
    discover,
    frame_index,
    load_trajectory,
    match_times,
    read_colmap_trajectory,
    read_tum,
)


def walk(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    steps = from_rt(rotvec_to_matrix(rng.normal(0, 0.03, (n - 1, 3))), rng.normal(0, 1.0, (n - 1, 3)))
    return poses_from_steps(np.eye(4), steps)


SIM = Sim3(0.37, rotvec_to_matrix(np.array([0.3, -0.2, 1.0])), np.array([5.0, -2.0, 30.0]))


def write_images_txt(path: Path, names: list[str], T_world_camera: np.ndarray) -> None:
    """COLMAP images.txt: world-to-camera, scalar-first quaternion, a (here empty) 2-D points line per image."""
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME"]
    for i, (name, T) in enumerate(zip(names, T_world_camera, strict=True), start=1):
        T_cw = invert(T)
        values = " ".join(repr(float(v)) for v in [*matrix_to_quat(T_cw[:3, :3]), *T_cw[:3, 3]])
        lines.append(f"{i} {values} 1 {name}")
        lines.append("10.5 20.25 -1" if i % 2 else "")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def write_images_bin(path: Path, names: list[str], T_world_camera: np.ndarray) -> None:
    """COLMAP images.bin (little endian): count, then per image id, qvec, tvec, camera id, name\\0, 2-D points."""
    out = [struct.pack("<Q", len(names))]
    for i, (name, T) in enumerate(zip(names, T_world_camera, strict=True), start=1):
        T_cw = invert(T)
        out.append(struct.pack("<i7di", i, *matrix_to_quat(T_cw[:3, :3]), *T_cw[:3, 3], 1))
        out.append(name.encode() + b"\x00")
        out.append(struct.pack("<Q", 2) + struct.pack("<ddq", 1.0, 2.0, -1) + struct.pack("<ddq", 3.0, 4.0, 7))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"".join(out))


def test_tum_round_trip_and_scalar_last(tmp_path: Path) -> None:
    T = walk(10)
    for unit in ("m", "mm"):
        write_tum(tmp_path / f"a_{unit}.txt", np.arange(10) / 30.0, T, unit=unit)
        times, back = read_tum(tmp_path / f"a_{unit}.txt", unit=unit)
        np.testing.assert_allclose(back, T, atol=1e-9)
        np.testing.assert_allclose(times, np.arange(10) / 30.0)
        # Without a unit, the one endo's header names: an --unit mm export does not come back 1000 times larger.
        np.testing.assert_allclose(read_tum(tmp_path / f"a_{unit}.txt")[1], T, atol=1e-9)
    # The same poses in metres hold numbers 1000 times smaller than in millimetres.
    first = [np.loadtxt(tmp_path / f"a_{unit}.txt")[:, 1:4] for unit in ("m", "mm")]
    np.testing.assert_allclose(first[0] * 1000.0, first[1], atol=1e-9)
    # A 90 degree rotation about z written by hand, scalar LAST: (qx, qy, qz, qw) = (0, 0, sin 45, cos 45).
    (tmp_path / "b.txt").write_text("# t tx ty tz qx qy qz qw\n0.5 1 2 3 0 0 0.7071067811865476 0.7071067811865476\n")
    _, T_b = read_tum(tmp_path / "b.txt")
    np.testing.assert_allclose(T_b[0, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(T_b[0, :3, 3], [1000, 2000, 3000])  # TUM positions are metres, endo's mm
    (tmp_path / "c.txt").write_text("0 1 2 3 0 0 0\n")
    with pytest.raises(EndoError, match="has 7 values"):
        read_tum(tmp_path / "c.txt")
    (tmp_path / "d.txt").write_text("# timestamp tx ty tz qx qy qz qw (T_world_camera, cm)\n0 1 2 3 0 0 0 1\n")
    with pytest.raises(EndoError, match=r"d\.txt: its header names the unit 'cm'"):
        read_tum(tmp_path / "d.txt")


@pytest.mark.parametrize("fmt", ["txt", "bin"])
def test_colmap_models_inverted_and_segmented(tmp_path: Path, fmt: str) -> None:
    T = walk(30)
    writer = write_images_txt if fmt == "txt" else write_images_bin
    # Two sub-models (the second in another gauge), frame 12 unregistered, frame 20 in both models.
    first, second = list(range(0, 12)) + [20], list(range(13, 30))
    writer(tmp_path / "S1" / "sparse" / "0" / f"images.{fmt}", [f"frame_{i:06d}.png" for i in first], T[first])
    writer(tmp_path / "S1" / "sparse" / "1" / f"images.{fmt}", [f"{i:06d}.jpg" for i in second],
           SIM.apply_poses(T[second]))
    traj = read_colmap_trajectory(tmp_path / "S1", "S1", 30)
    assert traj.frames.tolist() == [i for i in range(30) if i != 12]
    np.testing.assert_allclose(traj.T_world_camera[:12], T[:12], atol=1e-9)
    assert traj.segment[traj.frames == 20].item() == 0 and traj.segment[traj.frames == 25].item() == 1
    aligned = align_trajectory(traj, T, np.ones(30, bool))
    assert set(aligned.alignments) == {0, 1}
    assert aligned.alignments[1].scale == pytest.approx(1 / 0.37, rel=1e-9)
    assert not aligned.estimated[12]
    np.testing.assert_allclose(aligned.T_anchor_camera[aligned.estimated], T[aligned.estimated], atol=1e-8)
    with pytest.raises(EndoError, match="has 25 frames"):
        read_colmap_trajectory(tmp_path / "S1", "S1", 25)


@pytest.mark.parametrize("fmt", ["txt", "bin"])
@pytest.mark.parametrize("bad", [0.0, np.nan])
def test_colmap_image_without_a_rotation_is_one_error_naming_it(tmp_path: Path, fmt: str, bad: float) -> None:
    path = tmp_path / "S1" / "sparse" / "0" / f"images.{fmt}"
    (write_images_txt if fmt == "txt" else write_images_bin)(path, [f"{i:06d}.png" for i in range(3)], walk(3))
    # Image 2's quaternion (cam_from_world's qvec, scalar-first) becomes (bad, bad, bad, bad).
    if fmt == "txt":
        lines = path.read_text().splitlines()
        parts = lines[4].split()
        lines[4] = " ".join([parts[0], *[repr(bad)] * 4, *parts[5:]])
        path.write_text("\n".join(lines) + "\n")
    else:
        data = bytearray(path.read_bytes())
        first_image = struct.calcsize("<i7di") + len("000000.png\0") + 8 + 2 * struct.calcsize("<ddq")
        struct.pack_into("<4d", data, 8 + first_image + 4, *[bad] * 4)
        path.write_bytes(bytes(data))
    with pytest.raises(EndoError, match=r"image '000001.png' has a zero or non-finite quaternion"):
        read_colmap_trajectory(tmp_path / "S1", "S1", 3)


def test_colmap_reader_reads_what_pycolmap_writes(tmp_path: Path) -> None:
    pycolmap = pytest.importorskip("pycolmap")
    T = walk(5)
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 100.0, 128, 128)
    rec.add_camera_with_trivial_rig(cam)
    for i, T_wc in enumerate(T):
        T_cw = invert(T_wc)
        image = pycolmap.Image(name=f"{i:06d}.png", camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(T_cw[:3, :4]))
    for fmt, write in (("bin", rec.write_binary), ("txt", rec.write_text)):
        (tmp_path / fmt / "0").mkdir(parents=True)
        write(str(tmp_path / fmt / "0"))
        traj = read_colmap_trajectory(tmp_path / fmt, "S", 5)
        assert traj.frames.tolist() == [0, 1, 2, 3, 4]
        np.testing.assert_allclose(traj.T_world_camera, T, atol=1e-9)


def test_sim3_alignment_recovers_the_similarity_exactly_and_the_noise_level() -> None:
    T = walk(200, seed=5)
    traj = Trajectory("S", np.arange(200), SIM.apply_poses(T), np.zeros(200, np.int64))
    aligned = align_trajectory(traj, T, np.ones(200, bool))
    sim = aligned.alignments[0]
    # The recovered alignment is the inverse similarity: scale 1/s, rotation R^T, translation -R^T t / s.
    assert abs(sim.scale - 1 / SIM.scale) < 1e-6
    assert np.abs(sim.R - SIM.R.T).max() < 1e-6
    assert np.abs(sim.t + SIM.R.T @ SIM.t / SIM.scale).max() < 1e-6
    # With position noise of known std sigma (in truth units) the aligned positions' RMS error is ~ sqrt(3) sigma.
    rng = np.random.default_rng(6)
    sigma = 0.2
    noisy = T.copy()
    noisy[:, :3, 3] += rng.normal(0, sigma, (200, 3))
    traj = Trajectory("S", np.arange(200), SIM.apply_poses(noisy), np.zeros(200, np.int64))
    aligned = align_trajectory(traj, T, np.ones(200, bool))
    rms = np.sqrt(np.mean(np.sum((aligned.T_anchor_camera[:, :3, 3] - T[:, :3, 3]) ** 2, axis=1)))
    assert rms == pytest.approx(np.sqrt(3) * sigma, rel=0.1)
    # Window RPE of noisy positions: the difference of two independent noises, so E ||e|| = sigma sqrt(2) * 1.596.
    trans, _ = metrics.trajectory_window_rpe(aligned.T_anchor_camera, T, np.arange(0, 192), 8)
    assert trans.mean() == pytest.approx(np.sqrt(2) * sigma * 2 * np.sqrt(2 / np.pi), rel=0.1)


def test_alignment_refuses_degenerate_segments() -> None:
    T = walk(20)
    line = T.copy()
    line[:, :3, 3] = np.arange(20)[:, None] * np.array([1.0, 0.5, 0.0])
    aligned = align_trajectory(Trajectory("S", np.arange(20), line, np.zeros(20, np.int64)), T, np.ones(20, bool))
    assert not aligned.estimated.any() and "collinear" in aligned.notes[0]
    two = Trajectory("S", np.array([3, 4]), T[[3, 4]], np.zeros(2, np.int64))
    aligned = align_trajectory(two, T, np.ones(20, bool))
    assert not aligned.estimated.any() and "3 non-collinear" in aligned.notes[0]


def test_match_times_by_time_or_index() -> None:
    frame_times = 100.0 + np.arange(50) / 30.0
    assert match_times(frame_times[[3, 7]] + 0.004, frame_times).tolist() == [3, 7]
    assert match_times(np.array([0.0, 5.0, 49.0]), frame_times).tolist() == [0, 5, 49]
    with pytest.raises(EndoError, match="match neither"):
        match_times(np.array([3.3]), frame_times)
    with pytest.raises(EndoError, match="--match index"):
        match_times(np.array([3.0]), frame_times, how="time")


def test_discover_and_load(tmp_path: Path) -> None:
    T = walk(12)
    write_tum(tmp_path / "S1.txt", np.arange(12, dtype=float), T, unit="m")
    write_images_txt(tmp_path / "S2" / "sparse" / "0" / "images.txt", ["000001.png", "000002.png"], T[1:3])
    (tmp_path / "README.md").write_text("not a trajectory")
    found = discover(tmp_path)
    assert set(found) == {"S1", "S2"}
    traj = load_trajectory(found["S1"], "S1", np.arange(12) / 30.0)
    assert traj.frames.tolist() == list(range(12))
    assert frame_index("seq3/img_000123.png") == 123
    with pytest.raises(EndoError, match="no frame number"):
        frame_index("left.png")
    with pytest.raises(EndoError, match="does not exist"):
        discover(tmp_path / "nope")


def test_sanity_predictors() -> None:
    state = np.zeros((3, 6), np.float32)
    assert np.all(sanity.IdentityPredictor(8).predict(None, None, state) == 0)
    mean = np.array([0.01, 0, 0, 1.0, 0, 0])
    pred = sanity.ConstantMotionPredictor(8, mean).predict(None, None, state)
    assert pred.shape == (3, 8, 6) and np.allclose(pred, mean)
    assert np.allclose(sanity.mean_train_step({"mean": [[1, 2, 3, 4, 5, 6], [3, 4, 5, 6, 7, 8]]}), [2, 3, 4, 5, 6, 7])
    steps = [np.ones((4, 6)), 3 * np.ones((4, 6))]
    assert np.allclose(sanity.mean_train_step(None, steps), 2.0)
