"""``endo export``: evo (the field's evaluation tool) reproduces endo's own figures from the exported TUM / KITTI files,
pycolmap loads the COLMAP text model with the same poses, and camera.json converts to ROS / OpenCV YAML."""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from endocal.camera import CameraModel, FovCircle
from endocal.dataset.contract import load_manifest, window_starts
from endocal.dataset.shard import read_shard
from endocal.errors import EndoError
from endocal.export.trajectory import kitti_times_path, write_tum
from endocal.geometry import Sim3, geodesic_angle, invert, matrix_to_pose6d, rotvec_to_matrix, steps_from_poses
from endotrain.eval.evaluate import EvalConfig, split_shards
from endotrain.eval.export import export_colmap, export_trajectories

_spec = importlib.util.spec_from_file_location("eval_synth", Path(__file__).parent / "data" / "eval_synth" / "synth.py")
synth = importlib.util.module_from_spec(_spec)
sys.modules["eval_synth"] = synth
_spec.loader.exec_module(synth)


class NoisyOracle:
    """A window predictor: the TRUE step actions (looked up by the source image) plus noise seeded by the window
    start, so every window has its own, known-nonzero error."""

    def __init__(self, dataset: Path, horizon: int = 8) -> None:
        self.horizon = horizon
        self.lut: dict[bytes, tuple[int, np.ndarray]] = {}
        manifest = load_manifest(dataset)
        for path in split_shards(manifest, dataset, "test").values():
            seq = read_shard(path)
            for t in window_starts(seq.valid, horizon):
                steps = matrix_to_pose6d(steps_from_poses(seq.pose[t:t + horizon + 1]))
                self.lut[seq.images[t].tobytes()] = (int(t), steps)

    def predict(self, img_t: np.ndarray, img_tk: np.ndarray, state6d: np.ndarray, steps: int | None = None,
                seed: int = 0) -> np.ndarray:
        out = []
        for image in img_t:
            t, actions = self.lut[image.tobytes()]
            noise = np.random.default_rng(t).normal(0.0, [0.01, 0.01, 0.01, 0.2, 0.2, 0.2], actions.shape)
            out.append(actions + noise)
        return np.stack(out)


def external_trajectory(dataset: Path, folder: Path, drop: slice | None = None) -> None:
    """Each test sequence's truth, perturbed per frame and moved by a Sim(3), as TUM files (an 'other SLAM')."""
    sim = Sim3(0.37, rotvec_to_matrix(np.array([0.3, -0.2, 1.0])), np.array([5.0, -2.0, 30.0]))
    for seq_id, path in split_shards(load_manifest(dataset), dataset, "test").items():
        seq = read_shard(path, images=False)
        rng = np.random.default_rng(len(seq_id))
        T = seq.pose.copy()
        T[:, :3, 3] += rng.normal(0, 0.2, (len(T), 3))
        T[:, :3, :3] = rotvec_to_matrix(rng.normal(0, 0.01, (len(T), 3))) @ T[:, :3, :3]
        keep = seq.valid.copy()
        if drop is not None:
            keep[drop] = False
        write_tum(folder / f"{seq_id}.txt", seq.time[keep], sim.apply_poses(T[keep]), unit="m")


@pytest.fixture(scope="module")
def gappy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two test sequences with a tracking dropout at frames 24..26."""
    return synth.make_eval_dataset(tmp_path_factory.mktemp("gappy"), frames=48, size=64)


@pytest.fixture(scope="module")
def whole(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One test sequence tracked throughout (one rollout run, no gap for evo's index pairs)."""
    return synth.make_eval_dataset(tmp_path_factory.mktemp("whole"), frames=40, size=64, test_sequences=1, gap=False)


def evo_tum(path: Path):
    from evo.tools import file_interface

    return file_interface.read_tum_trajectory_file(str(path))


def evo_errors(metric, ref, est, relation: str) -> np.ndarray:
    """Per-pose errors of an evo metric object over associated trajectories, mm or deg."""
    from evo.core import metrics, sync

    if hasattr(ref, "timestamps"):  # TUM; KITTI files pair their poses by row
        ref, est = sync.associate_trajectories(ref, est)
    rel = {"trans": metrics.PoseRelation.translation_part, "rot": metrics.PoseRelation.rotation_angle_deg}[relation]
    m = metric(rel)
    m.process_data((ref, est))
    return np.asarray(m.error) * (1000.0 if relation == "trans" else 1.0)


def endo_windows(result_windows: dict, key: str, seq: str) -> tuple[np.ndarray, np.ndarray]:
    win = result_windows[key]
    sel = win["sequence"] == seq
    return win["trans_mm"][sel], win["rot_deg"][sel]


def assert_evo_ape_is_window_rpe(out: Path, windows: dict[str, dict[str, np.ndarray]]) -> set[str]:
    """For every windows file of an export: evo_ape against the truth (KITTI: against its reference file, the
    truth at the same rows) equals endo's per-window RPE (mm, deg) to 1e-6, window by window; returns the methods
    and formats checked."""
    from evo.core import metrics
    from evo.tools import file_interface

    doc = json.loads((out / "export.json").read_text())
    checked = set()
    for rec in doc["files"]:
        if rec["kind"] != "windows":
            continue
        if rec["format"] == "kitti":
            ref = file_interface.read_kitti_poses_file(str(out / rec["reference"]))
            est = file_interface.read_kitti_poses_file(str(out / rec["path"]))
            assert rec["evo"] == f"evo_ape kitti {rec['reference']} {rec['path']}"
            assert len(np.loadtxt(kitti_times_path(out / rec["path"]))) == rec["poses"]
        else:
            ref = evo_tum(out / f"tum/truth/{rec['sequence']}.txt")
            est = evo_tum(out / rec["path"])
        trans, rot = endo_windows(windows, rec["method"], rec["sequence"])
        assert len(trans) == rec["poses"] > 2
        assert trans.mean() > 0.05  # a real error, not a zero that any writer would reproduce
        np.testing.assert_allclose(evo_errors(metrics.APE, ref, est, "trans"), trans, rtol=0, atol=1e-6)
        np.testing.assert_allclose(evo_errors(metrics.APE, ref, est, "rot"), rot, rtol=0, atol=1e-6)
        figure = next(m for m in doc["methods"] if m["id"] == rec["method"])["per_sequence"][rec["sequence"]]
        assert figure["trans_mm"]["mean"] == pytest.approx(trans.mean(), abs=1e-12)
        checked.add((rec["method"], rec["format"]))
    return checked


def test_evo_ape_on_window_files_is_endo_window_rpe(gappy: Path, tmp_path: Path) -> None:
    """Policy and external trajectory, with dropouts and unregistered frames: evo_ape of each windows file against
    the truth equals endo's window RPE window by window."""
    pytest.importorskip("evo")
    folder = tmp_path / "other_slam"
    external_trajectory(gappy, folder, drop=slice(36, 40))
    res = export_trajectories(gappy, tmp_path / "exp", EvalConfig(), predictors={"Noisy": NoisyOracle(gappy)},
                              trajectories=[folder], formats=("tum", "kitti"))
    doc = json.loads(res.manifest.read_text())
    assert doc["schema"] == "endo.export" and doc["unit"] == "m" and doc["inputs"]["manifest"]["sha256"]
    checked = assert_evo_ape_is_window_rpe(tmp_path / "exp", {m.key: m.windows() for m in res.evaluation.methods})
    assert checked == {(m, f) for m in ("policy-noisy", "traj-other_slam") for f in ("tum", "kitti")}


@pytest.mark.slow
def test_evo_ape_on_sfm_window_files_is_endo_window_rpe(gappy: Path, tmp_path: Path) -> None:
    """The SfM baseline (pycolmap), run by the export itself: the same identity on its windows files."""
    pytest.importorskip("evo")
    pytest.importorskip("pycolmap")
    res = export_trajectories(gappy, tmp_path / "exp", EvalConfig(), baselines=["sfm-sift"])
    windows = {m.key: m.windows() for m in res.evaluation.methods}
    assert assert_evo_ape_is_window_rpe(tmp_path / "exp", windows) == {("sfm-sift", "tum")}
    assert (tmp_path / "exp" / "tum" / "sfm-sift" / "aligned").is_dir()


def test_evo_cli_commands_of_export_json_reproduce_endo(gappy: Path, tmp_path: Path) -> None:
    """The evo commands export.json names, run as a user would, print endo's mean window RPE and its rollout ATE
    (a sequence with two tracked runs: the command restricts evo to the run endo scores)."""
    pytest.importorskip("evo")
    if shutil.which("evo_ape") is None:
        pytest.skip("evo's command line is not on PATH")
    out = tmp_path / "exp"
    res = export_trajectories(gappy, out, EvalConfig(rollout=True), predictors={"Noisy": NoisyOracle(gappy)})
    doc = json.loads(res.manifest.read_text())
    seq = doc["files"][0]["sequence"]
    figure = doc["methods"][0]["per_sequence"][seq]
    for kind, endo in (("windows", figure["trans_mm"]["mean"]), ("rollout", figure["rollout"]["ate_sim3_mm"])):
        rec = next(r for r in doc["files"] if r["kind"] == kind and r["sequence"] == seq)
        zip_path = tmp_path / f"{kind}.zip"
        cmd = rec["evo"].split() + ["--save_results", str(zip_path), "--no_warnings"]
        subprocess.run(cmd, cwd=out, check=True, capture_output=True, timeout=120)
        with zipfile.ZipFile(zip_path) as z:
            stats = json.loads(z.read("stats.json"))
        assert stats["mean" if kind == "windows" else "rmse"] * 1000.0 == pytest.approx(endo, abs=1e-6), kind
    assert "--t_start" in rec["evo"] and figure["rollout"]["frames"] < rec["poses"]  # two runs, one scored


def test_evo_rpe_and_ate_on_full_trajectories(whole: Path, tmp_path: Path) -> None:
    """Without gaps evo_rpe (delta 8 frames, all pairs) on the aligned trajectory is endo's RPE, and evo_ape with
    Sim(3) alignment on the rollout is endo's rollout ATE; in TUM and KITTI, in m and mm."""
    pytest.importorskip("evo")
    from evo.core import metrics, sync
    from evo.tools import file_interface

    folder = tmp_path / "other_slam"
    external_trajectory(whole, folder)
    for unit in ("m", "mm"):
        out = tmp_path / unit
        res = export_trajectories(whole, out, EvalConfig(rollout=True), formats=("tum", "kitti"), unit=unit,
                                  predictors={"Noisy": NoisyOracle(whole)}, trajectories=[folder])
        doc = json.loads(res.manifest.read_text())
        per_seq = {m["id"]: m["per_sequence"] for m in doc["methods"]}
        seq = doc["files"][0]["sequence"]
        scale = 1000.0 if unit == "m" else 1.0
        ref = evo_tum(out / f"tum/truth/{seq}.txt")
        aligned = evo_tum(out / f"tum/traj-other_slam/aligned/{seq}.txt")
        rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=8, delta_unit=metrics.Unit.frames,
                          all_pairs=True)
        rpe.process_data(sync.associate_trajectories(ref, aligned))
        endo = per_seq["traj-other_slam"][seq]["trans_mm"]
        assert len(rpe.error) == endo["n"] and endo["mean"] > 0.1
        assert rpe.get_statistic(metrics.StatisticsType.mean) * scale == pytest.approx(endo["mean"], abs=1e-6)
        rolled = evo_tum(out / f"tum/policy-noisy/rollout/{seq}.txt")
        ref_r, rolled = sync.associate_trajectories(ref, rolled)
        rolled.align(ref_r, correct_scale=True)
        ape = metrics.APE(metrics.PoseRelation.translation_part)
        ape.process_data((ref_r, rolled))
        ate = per_seq["policy-noisy"][seq]["rollout"]["ate_sim3_mm"]
        assert ate > 0.05
        assert ape.get_statistic(metrics.StatisticsType.rmse) * scale == pytest.approx(ate, abs=1e-6)
        # KITTI: same poses as the TUM file (no time column; the times sit in the sidecar).
        kitti = file_interface.read_kitti_poses_file(str(out / f"kitti/truth/{seq}.txt"))
        np.testing.assert_allclose(np.asarray(kitti.poses_se3), np.asarray(ref.poses_se3), atol=1e-9)
        times = np.loadtxt(kitti_times_path(out / f"kitti/truth/{seq}.txt"))
        np.testing.assert_allclose(times, ref.timestamps, atol=1e-9)
    truth_m = np.loadtxt(tmp_path / "m" / f"tum/truth/{seq}.txt")
    truth_mm = np.loadtxt(tmp_path / "mm" / f"tum/truth/{seq}.txt")
    np.testing.assert_allclose(truth_m[:, 1:4] * 1000.0, truth_mm[:, 1:4], atol=1e-9)


def test_exported_truth_reads_back_through_endo_eval(gappy: Path, tmp_path: Path) -> None:
    """The exported TUM truth (metres) is a perfect external trajectory for endo eval: zero error, scale 1."""
    from endotrain.eval.evaluate import evaluate

    export_trajectories(gappy, tmp_path / "exp", EvalConfig())
    result = evaluate(gappy, EvalConfig(), trajectories=[tmp_path / "exp" / "tum" / "truth"])
    m = next(x for x in result.methods if x.kind == "trajectory")
    win = m.windows()
    assert len(win["start"]) > 0 and win["trans_mm"].max() < 1e-6
    assert all(s == pytest.approx(1.0, abs=1e-9) for s in m.scale.values())


def test_export_refuses_overwrite_and_bad_options(gappy: Path, tmp_path: Path) -> None:
    export_trajectories(gappy, tmp_path / "exp", EvalConfig())
    with pytest.raises(EndoError, match="exists and is not empty"):
        export_trajectories(gappy, tmp_path / "exp", EvalConfig())
    export_trajectories(gappy, tmp_path / "exp", EvalConfig(), force=True)
    # --force replaces an earlier export, never a folder that is not one (a mistyped --out: here the dataset).
    before = sorted(p.relative_to(gappy) for p in gappy.rglob("*"))
    with pytest.raises(EndoError, match="no export.json"):
        export_trajectories(gappy, gappy, EvalConfig(), force=True)
    assert sorted(p.relative_to(gappy) for p in gappy.rglob("*")) == before
    with pytest.raises(EndoError, match="unit 'cm'"):
        export_trajectories(gappy, tmp_path / "e2", EvalConfig(), unit="cm")
    with pytest.raises(EndoError, match="format 'euroc'"):
        export_trajectories(gappy, tmp_path / "e3", EvalConfig(), formats=("euroc",))
    assert not (tmp_path / "e2").exists() and not (tmp_path / "e3").exists()


def test_colmap_model_loads_in_pycolmap_with_the_same_poses(gappy: Path, tmp_path: Path) -> None:
    pycolmap = pytest.importorskip("pycolmap")
    import cv2

    manifest = load_manifest(gappy)
    seq_id = manifest["splits"]["test"][0]
    seq = read_shard(split_shards(manifest, gappy, "test")[seq_id])
    out = tmp_path / "colmap"
    export_colmap(gappy, seq_id, out)
    rec = pycolmap.Reconstruction(out / "sparse" / "0")
    frames = np.flatnonzero(seq.valid)
    assert len(rec.images) == len(frames) and len(rec.points3D) == 0
    K = CameraModel.from_dict(manifest["camera"]).K  # the synthetic camera is distortion-free: undistorted K = K
    cam = rec.cameras[1]
    assert cam.model.name == "PINHOLE" and (cam.width, cam.height) == (64, 64)
    p_cam = np.array([[1.0, -2.0, 20.0]])
    # COLMAP's pixel centres are at +0.5 from OpenCV's.
    np.testing.assert_allclose(cam.img_from_cam(p_cam)[0], (K @ p_cam[0] / p_cam[0, 2])[:2] + 0.5, atol=1e-9)
    for image in rec.images.values():
        i = int(Path(image.name).stem)
        T_camera_anchor = image.cam_from_world().matrix()
        expected = invert(seq.pose[i])
        assert np.rad2deg(geodesic_angle(T_camera_anchor[:3, :3], expected[:3, :3])) < 1e-9
        np.testing.assert_allclose(T_camera_anchor[:3, 3], expected[:3, 3], rtol=0, atol=1e-6)
        png = cv2.imread(str(out / "images" / image.name), cv2.IMREAD_COLOR)[..., ::-1]
        np.testing.assert_array_equal(png, seq.images[i])
    with pytest.raises(EndoError, match="exists and is not empty"):
        export_colmap(gappy, seq_id, out)
    with pytest.raises(EndoError, match="stores no tracker pose"):
        export_colmap(gappy, seq_id, tmp_path / "c2", frame="tracker")  # synthetic shards have no tracker frame
    with pytest.raises(EndoError, match="no sequence 'S77'"):
        export_colmap(gappy, "S77", tmp_path / "c3")


def cameras() -> list[CameraModel]:
    K = np.array([[400.0, 0, 319.5], [0, 402.0, 241.0], [0, 0, 1]])
    # 5e-05: its repr has no dot, which PyYAML would read as a string
    return [CameraModel("pinhole", 640, 480, K, np.array([-0.2, 0.05, 5e-05, -2e-3, 0.01]),
                        FovCircle(320, 240, 230)),
            CameraModel("fisheye", 640, 480, K, np.array([0.1, -0.02, 0.003, -0.0004]))]


def test_ros_camera_info_loads_with_plain_yaml(tmp_path: Path) -> None:
    import yaml

    from endocal.export.camera import export_camera

    for camera in cameras():
        src = camera.save(tmp_path / f"{camera.model}.json")
        path = export_camera(src, tmp_path / f"{camera.model}.yaml", "ros")
        doc = yaml.safe_load(path.read_text())
        assert (doc["image_width"], doc["image_height"]) == (640, 480)
        assert doc["distortion_model"] == {"pinhole": "plumb_bob", "fisheye": "equidistant"}[camera.model]
        K = np.reshape(doc["camera_matrix"]["data"], (doc["camera_matrix"]["rows"], doc["camera_matrix"]["cols"]))
        np.testing.assert_array_equal(K, camera.K)
        np.testing.assert_array_equal(doc["distortion_coefficients"]["data"], camera.dist)
        assert doc["distortion_coefficients"]["cols"] == len(camera.dist)
        np.testing.assert_array_equal(np.reshape(doc["rectification_matrix"]["data"], (3, 3)), np.eye(3))
        np.testing.assert_array_equal(np.reshape(doc["projection_matrix"]["data"], (3, 4))[:, :3], camera.K)
        assert "sha256" in path.read_text().splitlines()[0]
        with pytest.raises(EndoError, match="--force"):
            export_camera(src, path, "ros")
    # A newline in the comment (it names the camera.json, whose name may hold one) stays a comment.
    from endocal.export.camera import write_ros_yaml

    odd = write_ros_yaml(camera, tmp_path / "odd.yaml", comment="export of cam\nx: 1.json")
    assert "x" not in yaml.safe_load(odd.read_text())


def test_cli_export_camera_to_opencv_reads_back(tmp_path: Path) -> None:
    import cv2
    from typer.testing import CliRunner

    from cli.main import app

    runner = CliRunner()
    for camera in cameras():
        src = camera.save(tmp_path / f"{camera.model}.json")
        res = runner.invoke(app, ["export", "camera", str(src), "--to", "opencv"])
        assert res.exit_code == 0, res.output
        path = tmp_path / f"{camera.model}.opencv.yaml"
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        np.testing.assert_array_equal(fs.getNode("camera_matrix").mat(), camera.K)
        np.testing.assert_array_equal(fs.getNode("distortion_coefficients").mat().ravel(), camera.dist)
        assert int(fs.getNode("image_width").real()) == 640
        fs.release()
        assert runner.invoke(app, ["export", "camera", str(src), "--to", "opencv"]).exit_code == 2
        assert runner.invoke(app, ["export", "camera", str(src), "--to", "opencv", "--force"]).exit_code == 0
    res = runner.invoke(app, ["export", "camera", str(src), "--to", "matlab"])
    assert res.exit_code == 2 and "not one of ros, opencv" in res.output
    # A folder as --out is refused before the work, --force or not (it failed at the rename, naming a .part file).
    (tmp_path / "folder").mkdir()
    res = runner.invoke(app, ["export", "camera", str(src), "--to", "ros", "--out", str(tmp_path / "folder"),
                              "--force"])
    assert res.exit_code == 2 and "is a folder; give the output a file name" in res.output


def test_cli_export_trajectories_and_colmap(gappy: Path, tmp_path: Path, one_torch_thread: None) -> None:
    """Through the CLI with a real (untrained, tiny) policy checkpoint, its rollout, and a COLMAP export."""
    pytest.importorskip("torch")
    from typer.testing import CliRunner

    from cli.main import app
    from endotrain.checkpoint import save_checkpoint
    from endotrain.config import preset
    from endotrain.data import Normaliser
    from endotrain.model import MotionPolicyNet

    cfg = preset("tiny")
    ckpt = save_checkpoint(tmp_path / "k8.pt", {"config": cfg.to_dict(), "model": MotionPolicyNet(cfg.model)
                                                .state_dict(), "normaliser": Normaliser(load_manifest(gappy)["stats"])
                                                .to_dict()})
    runner = CliRunner()
    out = tmp_path / "exp"
    args = ["export", "trajectories", str(gappy), "--out", str(out), "--policy", str(ckpt), "--rollout", "--stride",
            "8", "--steps", "2", "--symmetries", "on", "--format", "tum", "--format", "kitti", "--unit", "mm"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    doc = json.loads((out / "export.json").read_text())
    kinds = {(r["format"], r["method"], r["kind"]) for r in doc["files"]}
    assert ("tum", "policy-k8", "rollout") in kinds and ("kitti", "policy-k8", "windows") in kinds
    assert doc["unit"] == "mm" and doc["inputs"]["policy0"]["sha256"]
    policy_doc = next(m for m in doc["methods"] if m["id"] == "policy-k8")
    assert policy_doc["settings"]["maps_averaged"] == 8 and doc["config"]["eval"]["symmetries"] == "on"
    assert runner.invoke(app, args).exit_code == 2
    seq_id = doc["files"][0]["sequence"]
    res = runner.invoke(app, ["export", "colmap", str(gappy), seq_id, "--out", str(tmp_path / "colmap")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "colmap" / "sparse" / "0" / "images.txt").is_file()
    res = runner.invoke(app, ["export", "colmap", str(gappy), seq_id, "--out", str(tmp_path / "c2"), "--frame", "x"])
    assert res.exit_code == 2 and "--frame 'x'" in res.output
