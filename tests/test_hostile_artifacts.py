"""Hostile input to every artifact a command reads (issue 14, part A: items 1-8, 10-13 and 20).

Each case is what a careless or hostile user does to a small real session or dataset; each must end in one clear
EndoError line with a non-zero exit, nothing written outside ``--out``, nothing half-written and no traceback.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from _synthetic import make_dataset
from test_dataset import T_MARKER_CAMERA, make_session, write_camera
from typer.testing import CliRunner

from cli.main import app
from endocal import geometry as g
from endocal.artifacts import header, read_json, write_json
from endocal.camera import CameraModel
from endocal.dataset.build import BuildConfig, build_dataset
from endocal.dataset.hashcache import CACHE_NAME
from endocal.dataset.session import load_session
from endocal.dataset.validate import validate_dataset
from endocal.errors import EndoError
from endocal.handeye import HandEyeResult, read_pose_lines
from endocal.validation import check_resume
from endotrain.checkpoint import save_checkpoint
from endotrain.config import Config, ModelConfig, TrainConfig, load_config
from endotrain.data import Normaliser
from endotrain.model import MotionPolicyNet
from endotrain.policy import Policy
from endotrain.train import train

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def fails(result, text: str, code: int = 2) -> None:
    """A CLI run that ended in one EndoError line containing ``text``: exit ``code``, no traceback."""
    assert result.exit_code == code, result.output
    assert isinstance(result.exception, SystemExit), repr(result.exception)
    assert "Traceback" not in result.output and text in result.output, result.output
    if code == 2:
        assert len(result.output.strip().splitlines()) == 1, result.output


def cli(*args: str):
    return CliRunner().invoke(app, [str(a) for a in args])


def files_under(root: Path) -> dict[Path, int]:
    return {p: p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}


def micro(epochs: int = 1, lr: float = 1e-3) -> Config:
    """Every component at toy widths (as tests/test_train.py): a few seconds per epoch on the small fixture."""
    return Config(preset="micro",
                  model=ModelConfig(image_size=32, stem_widths=(8, 16), joint_width=32, visual_dim=32,
                                    state_branch_dim=16, down_dims=(16, 32), step_embed_dim=16),
                  train=TrainConfig(epochs=epochs, batch_size=8, lr=lr, num_workers=0, cache_images=True,
                                    val_max_windows=8))


def micro_checkpoint(path: Path, dataset: Path, **payload) -> Path:
    """An untrained micro policy saved as ``endo train`` saves one (for loading, not for its predictions)."""
    cfg = micro()
    stats = read_json(dataset / "manifest.json")["stats"]
    torch.manual_seed(0)
    body = {"config": cfg.to_dict(), "normaliser": Normaliser(stats).to_dict(), "dataset_image_size": 64,
            "model": MotionPolicyNet(cfg.model).state_dict(), "epoch": 1}
    return save_checkpoint(path, {**body, **payload})


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    """A hand-made session (tests/test_dataset.py): 4 short sequences, videos, NDI logs, camera and hand-eye."""
    return make_session(tmp_path_factory.mktemp("hostile") / "s")[0]


@pytest.fixture(scope="module")
def built(session: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("built") / "d"
    build_dataset(session, session.parent / "camera.json", session.parent / "handeye.json", out,
                  BuildConfig(size=32, horizon=2))
    return out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """The synthetic training dataset (tests/_synthetic.py), small: 30/20/20 frames."""
    return make_dataset(tmp_path_factory.mktemp("ds") / "d", frames={"train": 30, "val": 20, "test": 20})


def copy_session(session: Path, dest: Path, old: str = "", new: str = "") -> Path:
    """The session's folder copied to ``dest``, with ``old`` replaced by ``new`` in session.toml when given."""
    shutil.copytree(session.parent, dest)
    text = (dest / "session.toml").read_text()
    if old:
        assert old in text
        (dest / "session.toml").write_text(text.replace(old, new))
    return dest / "session.toml"


def build_cli(session: Path, out: Path, *extra: str):
    return cli("build-dataset", session, "--camera", session.parent / "camera.json", "--handeye",
               session.parent / "handeye.json", "--out", out, "--size", "32", "--horizon", "2", *extra)


# ---- 1: ids and specimens that climb out of --out -----------------------------------------------------------------


@pytest.mark.parametrize("old, new", [('id = "S03_L_pre"', 'id = "../../../../victim"'),
                                      ('"S03"', '"../../evil"')])
def test_1_path_traversal_ids_write_nothing_outside_out(session: Path, tmp_path: Path, old: str, new: str) -> None:
    bad = copy_session(session, tmp_path / "s", old, new)
    root = tmp_path / "a" / "b" / "c"
    out = root / "out"
    victim = tmp_path / "a" / "b" / "victim.h5"
    victim.parent.mkdir(parents=True)
    victim.write_text("a user's file")
    before = files_under(tmp_path / "a")
    result = build_cli(bad, out)
    assert result.exit_code == 2 and "not a safe file name" in result.output, result.output
    assert "Traceback" not in result.output
    assert files_under(tmp_path / "a") == before and victim.read_text() == "a user's file"
    assert not out.exists()


# ---- 2: a corrupted shard is never "kept" ------------------------------------------------------------------------


def _flip_image_bytes(shard: Path, count: int = 300) -> None:
    with h5py.File(shard, "r") as f:
        offset = f["images"].id.get_chunk_info(1).byte_offset
    with open(shard, "r+b") as f:
        f.seek(offset)
        data = bytearray(f.read(count))
        f.seek(offset)
        f.write(bytes(b ^ 0xFF for b in data))


def test_2_rerun_rebuilds_a_corrupted_shard_instead_of_keeping_it(session: Path, built: Path, tmp_path: Path) -> None:
    out = tmp_path / "d"
    shutil.copytree(built, out)
    shard = out / "shards" / "S02" / "S02_L_pre.h5"
    good_images = h5py.File(shard, "r")["images"][()]
    _flip_image_bytes(shard)
    assert any("SHA-256" in p for p in validate_dataset(out).problems)
    result = build_dataset(session, session.parent / "camera.json", session.parent / "handeye.json", out,
                           BuildConfig(size=32, horizon=2))
    status = {s.sequence: s.status for s in result.sequences}
    assert status == {"S01_L_pre": "kept", "S01_R_post": "kept", "S02_L_pre": "built", "S03_L_pre": "kept"}
    with h5py.File(shard, "r") as f:
        np.testing.assert_array_equal(f["images"][()], good_images)
    assert validate_dataset(out).ok


# ---- 3: a truncated shard -----------------------------------------------------------------------------------------


def test_3_truncated_shard_is_one_problem_line_in_validate(built: Path, tmp_path: Path) -> None:
    out = tmp_path / "d"
    shutil.copytree(built, out)
    shard = out / "shards" / "S01" / "S01_R_post.h5"
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    result = cli("dataset", "validate", out)
    fails(result, "S01_R_post: shard", code=1)
    assert "unreadable" in result.output


# ---- 4: camera.json sanity ----------------------------------------------------------------------------------------

CAMERA_EDITS = {
    "fx = 0": lambda c: c["K"][0].__setitem__(0, 0.0),
    "fx = NaN": lambda c: c["K"][0].__setitem__(0, float("nan")),
    "fx < 0": lambda c: c["K"][0].__setitem__(0, -120.0),
    "distortion NaN": lambda c: c.__setitem__("dist", [float("nan")] * 5),
    "k1 = 50": lambda c: c["dist"].__setitem__(0, 50.0),
    "K[2][2] = 5": lambda c: c["K"][2].__setitem__(2, 5.0),
    "FOV radius < 0": lambda c: c["fov_circle"].__setitem__(2, -10.0),
    "FOV outside": lambda c: c["fov_circle"].__setitem__(0, 5000.0),
}


def test_4_an_artifact_without_schema_version_is_refused(tmp_path: Path) -> None:
    # It used to be read as version 0, so a file of unknown origin passed every version check.
    path = write_camera(tmp_path / "camera.json")
    doc = json.loads(path.read_text())
    del doc["schema_version"]
    path.write_text(json.dumps(doc))
    with pytest.raises(EndoError, match="has no schema_version; regenerate it"):
        CameraModel.load(path)


def test_4_build_refuses_to_overwrite_a_newer_endos_dataset(session: Path, built: Path, tmp_path: Path) -> None:
    newer = tmp_path / "d"
    shutil.copytree(built, newer)
    doc = json.loads((newer / "manifest.json").read_text())
    doc["schema_version"] += 1
    (newer / "manifest.json").write_text(json.dumps(doc))
    before = files_under(newer)
    fails(build_cli(session, newer), "a newer endo")
    assert files_under(newer) == before
    assert build_cli(session, newer, "--force").exit_code == 0
    # A manifest without schema_version is refused, and --force (what the message asks for) rebuilds it.
    doc = json.loads((newer / "manifest.json").read_text())
    del doc["schema_version"]
    (newer / "manifest.json").write_text(json.dumps(doc))
    fails(build_cli(session, newer), "has no schema_version")
    assert build_cli(session, newer, "--force").exit_code == 0


@pytest.mark.parametrize("edit", CAMERA_EDITS)
def test_4_insane_camera_json_is_refused(tmp_path: Path, edit: str) -> None:
    path = write_camera(tmp_path / "camera.json")
    doc = json.loads(path.read_text())
    CAMERA_EDITS[edit](doc["camera"])
    path.write_text(json.dumps(doc))
    with pytest.raises(EndoError, match="camera.json: .*recalibrate"):
        CameraModel.load(path)


def test_4_build_with_an_insane_camera_writes_nothing(session: Path, tmp_path: Path) -> None:
    bad = copy_session(session, tmp_path / "s")
    doc = json.loads((bad.parent / "camera.json").read_text())
    doc["camera"]["dist"][0] = 50.0
    (bad.parent / "camera.json").write_text(json.dumps(doc))
    result = build_cli(bad, tmp_path / "out")
    assert result.exit_code == 2 and "beyond any lens" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "out").exists()


# ---- 5: handeye.json rotation and last row ------------------------------------------------------------------------

HANDEYE_EDITS = {
    "reflection": (lambda T: T @ np.diag([1.0, 1.0, -1.0, 1.0]), "reflection"),
    "scaled x2": (lambda T: g.from_rt(2 * T[:3, :3], T[:3, 3]), "not orthonormal"),
    "scaled x1e200": (lambda T: g.from_rt(1e200 * T[:3, :3], T[:3, 3]), "not orthonormal"),
    "sheared": (lambda T: g.from_rt(T[:3, :3] @ np.array([[1, 0.2, 0], [0, 1, 0], [0, 0, 1]]), T[:3, 3]),
                "not orthonormal"),
    "last row": (lambda T: np.vstack([T[:3], [[0.0, 0.0, 1.0, 1.0]]]), "last row"),
    "last row 1e305": (lambda T: np.vstack([T[:3], [[1e305, 0.0, 0.0, 1.0]]]), "last row"),
    "all zero": (lambda T: np.zeros((4, 4)), "last row"),
}


@pytest.mark.filterwarnings("error")  # one error line, no numpy warning before it
@pytest.mark.parametrize("edit", HANDEYE_EDITS)
def test_5_non_rigid_handeye_json_is_refused(tmp_path: Path, edit: str) -> None:
    change, text = HANDEYE_EDITS[edit]
    doc = header("endo.handeye", 1)
    doc.update({"T_marker_camera": change(T_MARKER_CAMERA.copy()), "time_offset_s": 0.037})
    path = write_json(tmp_path / "handeye.json", doc)
    with pytest.raises(EndoError, match=f"T_marker_camera: .*{text}.*rerun endo calib handeye"):
        HandEyeResult.load(path)


def test_5_build_with_a_reflected_handeye_writes_nothing(session: Path, tmp_path: Path) -> None:
    bad = copy_session(session, tmp_path / "s")
    doc = json.loads((bad.parent / "handeye.json").read_text())
    doc["T_marker_camera"] = (np.asarray(doc["T_marker_camera"]) @ np.diag([1.0, 1.0, -1.0, 1.0])).tolist()
    (bad.parent / "handeye.json").write_text(json.dumps(doc))
    result = build_cli(bad, tmp_path / "out")
    assert result.exit_code == 2 and "reflection" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "out").exists()


# ---- 6: pose files are not re-orthonormalised ---------------------------------------------------------------------


def test_6_scaled_rotation_in_a_pose_file_is_refused(tmp_path: Path) -> None:
    poses = tmp_path / "marker.txt"
    rows = [T_MARKER_CAMERA, g.from_rt(2 * T_MARKER_CAMERA[:3, :3], T_MARKER_CAMERA[:3, 3])]
    poses.write_text("\n".join(" ".join(f"{v:.8f}" for v in T.ravel()) for T in rows) + "\n")
    with pytest.raises(EndoError, match=r"marker.txt:2: not a rigid transform \(.*not orthonormal"):
        read_pose_lines(poses)
    # Rounded to 6 decimals, as files often are, a true rotation still reads.
    poses.write_text(" ".join(f"{v:.6f}" for v in T_MARKER_CAMERA.ravel()) + "\n")
    assert read_pose_lines(poses).shape == (1, 4, 4)
    poses.write_text("\n".join(" ".join(f"{v:.8f}" for v in T.ravel()) for T in rows) + "\n")
    result = cli("calib", "handeye", "--marker-poses", poses, "--board-poses", poses, "--out", tmp_path / "h.json")
    fails(result, "not a rigid transform")
    assert not (tmp_path / "h.json").exists()


# ---- 7 and 13: eval options and a missing policy ------------------------------------------------------------------


@pytest.mark.parametrize("args, text", [(("--steps", "-1"), "--steps -1"), (("--steps", "200"), "outside [1, 100]"),
                                        (("--w", "100"), "evaluate a shorter window"), (("--batch", "0"), "--batch 0"),
                                        (("--policy", "bset.pt"), "bset.pt does not exist")])
def test_7_13_eval_refuses_options_that_score_nothing(dataset: Path, tmp_path: Path, args, text: str) -> None:
    policy = micro_checkpoint(tmp_path / "best.pt", dataset)
    if args[0] == "--policy":
        args = ("--policy", tmp_path / args[1])
    out = tmp_path / "report"
    fails(cli("eval", dataset, "--out", out, "--policy", policy, *args), text)
    assert not out.exists() or not any(out.iterdir())


# ---- 8: training runs validate's checks first ---------------------------------------------------------------------


def _edited(dataset: Path, dest: Path, edit) -> Path:
    shutil.copytree(dataset, dest)
    doc = json.loads((dest / "manifest.json").read_text())
    edit(doc, dest)
    (dest / "manifest.json").write_text(json.dumps(doc))
    return dest


@pytest.mark.parametrize("case, text", [
    ("test sequence trained on", "is in split train and test"),
    ("stats edited", "stats recomputed"),
    ("image bytes flipped", "SHA-256"),
])
def test_8_train_refuses_a_manifest_that_does_not_validate(dataset: Path, tmp_path: Path, case: str,
                                                           text: str) -> None:
    def edit(doc, root):
        if case == "test sequence trained on":
            doc["splits"]["train"].append(doc["splits"]["test"][0])
        elif case == "stats edited":
            doc["stats"]["action"]["max"][3] *= 2
        else:
            _flip_image_bytes(root / doc["shards"][0]["path"])

    bad = _edited(dataset, tmp_path / "d", edit)
    with pytest.raises(EndoError, match=text):
        train(bad, tmp_path / "run", micro(), device="cpu")
    assert not (tmp_path / "run").exists()


def test_8_hash_cache_skips_unchanged_shards_and_catches_changed_ones(dataset: Path, tmp_path: Path) -> None:
    copy = tmp_path / "d"
    shutil.copytree(dataset, copy)
    assert validate_dataset(copy, cache_hashes=True).ok
    cache = json.loads((copy / CACHE_NAME).read_text())
    doc = json.loads((copy / "manifest.json").read_text())
    assert {k: v[-1] for k, v in cache.items()} == {s["path"]: s["sha256"] for s in doc["shards"]}
    # A cached hash is what is compared while the shard is unchanged: a forged entry shows it is used ...
    first = doc["shards"][0]["path"]
    cache[first][-1] = "0" * 64
    (copy / CACHE_NAME).write_text(json.dumps(cache))
    assert any("SHA-256" in p for p in validate_dataset(copy, cache_hashes=True).problems)
    assert validate_dataset(copy).ok  # ... and never by endo dataset validate itself
    # ... and any write to the shard (new mtime) makes it re-hashed.
    (copy / CACHE_NAME).unlink()
    assert validate_dataset(copy, cache_hashes=True).ok
    _flip_image_bytes(copy / first)
    assert any("SHA-256" in p for p in validate_dataset(copy, cache_hashes=True).problems)
    # ... also when the edit restored the shard's size and mtime (touch -r, rsync -t): its ctime still moved.
    shutil.copy2(dataset / first, copy / first)
    assert validate_dataset(copy, cache_hashes=True).ok
    stat = (copy / first).stat()
    _flip_image_bytes(copy / first)
    os.utime(copy / first, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert (copy / first).stat().st_mtime_ns == stat.st_mtime_ns
    assert any("SHA-256" in p for p in validate_dataset(copy, cache_hashes=True).problems)


def test_8_eval_and_export_refuse_a_shard_changed_after_the_build(dataset: Path, tmp_path: Path) -> None:
    # The report names the manifest's SHA-256 only: scoring a changed shard would report data it does not name
    # (one flipped byte moved a texture bin's mean, exit 0). Also with the shard's mtime restored.
    copy = tmp_path / "d"
    shutil.copytree(dataset, copy)
    doc = json.loads((copy / "manifest.json").read_text())
    test_shard = next(s for s in doc["shards"] if s["sequence"] in doc["splits"]["test"])
    assert cli("eval", copy, "--out", tmp_path / "ok").exit_code == 0
    stat = (copy / test_shard["path"]).stat()
    _flip_image_bytes(copy / test_shard["path"])
    os.utime(copy / test_shard["path"], ns=(stat.st_atime_ns, stat.st_mtime_ns))
    out = tmp_path / "report"
    fails(cli("eval", copy, "--out", out), "no longer matches manifest.json's SHA-256")
    assert not out.exists()
    fails(cli("export", "colmap", copy, test_shard["sequence"], "--out", tmp_path / "colmap"),
          "no longer matches manifest.json's SHA-256")


def test_8_report_names_the_checkpoint_bytes_it_evaluated(dataset: Path, tmp_path: Path) -> None:
    # endo train may replace best.pt while endo eval runs: the report must name what was evaluated, not the file
    # that is there when the report is written.
    from endotrain.eval.evaluate import EvalConfig, evaluate
    from endotrain.eval.report import report_summary

    policy = micro_checkpoint(tmp_path / "best.pt", dataset)
    evaluated = hashlib.sha256(policy.read_bytes()).hexdigest()
    result = evaluate(dataset, EvalConfig(), policies=[policy])
    micro_checkpoint(policy, dataset, epoch=2)
    assert hashlib.sha256(policy.read_bytes()).hexdigest() != evaluated
    assert report_summary(result)["inputs"]["policy0"] == {"path": str(policy.absolute()), "sha256": evaluated}


# ---- 10: --resume checks what changed -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def run(dataset: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run") / "run"
    train(dataset, out, micro(epochs=1), device="cpu")
    return out


def test_10_resume_refuses_another_dataset_or_changed_settings(dataset: Path, run: Path, tmp_path: Path) -> None:
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    before = files_under(copy)
    other = make_dataset(tmp_path / "other", frames={"train": 30, "val": 20, "test": 20}, seed=1)
    with pytest.raises(EndoError, match="trained on another dataset"):
        train(other, copy, micro(epochs=2), device="cpu", resume=True)
    with pytest.raises(EndoError, match=r"other settings \(\[train\] lr 0.001 -> 0.002\)"):
        train(dataset, copy, micro(epochs=2, lr=2e-3), device="cpu", resume=True)
    assert files_under(copy) == before
    # More epochs is what --resume is for.
    assert train(dataset, copy, micro(epochs=2), device="cpu", resume=True).epochs == 2


@pytest.mark.parametrize("damage", ["no config", "no optimiser", "no history", "weights of another shape"])
def test_10_resume_from_a_damaged_last_pt_is_one_error(dataset: Path, run: Path, tmp_path: Path,
                                                       damage: str) -> None:
    import torch

    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    ckpt = torch.load(copy / "last.pt", weights_only=True)
    if damage == "weights of another shape":
        name = next(iter(ckpt["model"]))
        ckpt["model"][name] = torch.zeros(3, 1)
        ckpt.get("trained_model", {}).pop(name, None)
    else:
        del ckpt[{"no config": "config", "no optimiser": "optimizer", "no history": "history"}[damage]]
    torch.save(ckpt, copy / "last.pt")
    text = {"no config": "checkpoint has no config", "no optimiser": "has no optimizer to resume from",
            "no history": "has no history to resume from", "weights of another shape": "the weights do not match"}
    with pytest.raises(EndoError, match=text[damage]):
        train(dataset, copy, micro(epochs=2), device="cpu", resume=True)


def test_10_resume_refuses_more_epochs_under_a_cosine_rate() -> None:
    # The cosine's progress is steps / (epochs x steps per epoch): more epochs would lift the rate mid-run.
    def resolved(epochs: int, schedule: str) -> dict:
        cfg = micro(epochs)
        cfg.train.lr_schedule = schedule
        return cfg.to_dict()

    with pytest.raises(EndoError, match="decays its cosine rate over 1 epochs, and 3 would"):
        check_resume(resolved(1, "cosine"), None, resolved(3, "cosine"), "sha", "run/last.pt")
    check_resume(resolved(1, "cosine"), None, resolved(1, "cosine"), "sha", "run/last.pt")
    check_resume(resolved(1, "constant"), None, resolved(3, "constant"), "sha", "run/last.pt")


# ---- 11: strict config TOML ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("line, text", [
    ('[train]\namp = "no"', "[train] amp must be true or false"),
    ('[train]\ncache_images = "false"', "[train] cache_images must be true or false"),
    ('[train]\ncompile = "fast"', "[train] compile = 'fast'; use 'off' or 'default'"),
    ("[train]\nepochs = 1.9", "[train] epochs must be an integer"),
    ('[train]\nepochs = "abc"', "[train] epochs must be an integer"),
    ("[train]\nbatch_size = 0", "[train] batch_size = 0 must be positive"),
    ("[train]\nwindow_stride = 0", "[train] window_stride = 0 must be positive"),
    ("[train]\nlr = -1", "[train] lr = -1.0 must be positive"),
    ("[train]\nema_power = -0.5", "[train] ema_power = -0.5 must not be negative"),
    ("[model]\nstem_widths = 8", "[model] stem_widths must be a non-empty list"),
    ("[model]\nn_groups = 0", "[model] n_groups = 0 must be positive"),
    ("[diffusion]\ninference_steps = 500", "inference_steps = 500 must lie in [1, train_steps = 100]"),
    # These passed and then broke the network: an even kernel changes the horizon's length in the U-Net, an odd
    # step embedding does not fit its layer, and 2 divides by zero in the frequencies (NaN embeddings).
    ("[model]\nkernel_size = 4", "[model] kernel_size = 4 must be odd"),
    ("[model]\nstep_embed_dim = 31", "[model] step_embed_dim = 31 must be even and at least 4"),
    ("[model]\nstep_embed_dim = 2", "[model] step_embed_dim = 2 must be even and at least 4"),
    # Training takes k from the dataset: a horizon here was replaced without a word.
    ("[model]\nhorizon = 4", "[model] horizon is the dataset's own"),
])
def test_11_config_toml_values_are_not_coerced(tmp_path: Path, line: str, text: str) -> None:
    path = tmp_path / "over.toml"
    path.write_text(line + "\n")
    with pytest.raises(EndoError) as err:
        load_config("tiny", path)
    assert text in str(err.value) and "\n" not in str(err.value)


def test_11_cli_train_with_a_coerced_config_writes_nothing(dataset: Path, tmp_path: Path) -> None:
    (tmp_path / "over.toml").write_text('[train]\namp = "no"\n')
    fails(cli("train", dataset, "--out", tmp_path / "run", "--config", tmp_path / "over.toml", "--device", "cpu"),
          "[train] amp must be true or false")
    assert not (tmp_path / "run").exists()


# ---- 12: unknown session.toml keys and tables ---------------------------------------------------------------------


@pytest.mark.parametrize("old, new, text", [
    ('tool = "Endoscope"\nside', 'tool = "Endoscope"\nreferance_tool = "Ref"\nside',
     "unknown key 'referance_tool' in [[sequence]]; known keys: id, specimen"),
    ("[split]", "[splits]\ntrain = []\n\n[split]", "unknown key 'splits' in session.toml; known keys: schema_version"),
])
def test_12_unknown_session_keys_are_errors_naming_the_known_ones(session: Path, tmp_path: Path, old: str, new: str,
                                                                  text: str) -> None:
    bad = copy_session(session, tmp_path / "s", old, new)
    with pytest.raises(EndoError, match=text.replace("[", r"\[").replace("]", r"\]")):
        load_session(bad)
    result = build_cli(bad, tmp_path / "out")
    assert result.exit_code == 2 and text in result.output and "Traceback" not in result.output
    assert not (tmp_path / "out").exists()


# ---- 13: odd options of train and build-dataset -------------------------------------------------------------------


def test_13_train_epochs_zero_is_one_line(dataset: Path, tmp_path: Path) -> None:
    fails(cli("train", dataset, "--out", tmp_path / "run", "--epochs", "0", "--device", "cpu"),
          "[train] epochs = 0 must be positive")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("option, value, text", [("--workers", "0", "--workers 0"), ("--workers", "-1", "--workers -1"),
                                                 ("--max-gap", "nan", "--max-gap nan"),
                                                 ("--smooth-ms", "nan", "--smooth-ms nan"),
                                                 ("--smooth-ms", "inf", "--smooth-ms inf")])
def test_13_build_options_out_of_range_are_one_line(session: Path, tmp_path: Path, option: str, value: str,
                                                    text: str) -> None:
    fails(build_cli(session, tmp_path / "out", option, value), text)
    assert not (tmp_path / "out").exists()


# ---- 20: Policy.load on a damaged checkpoint ----------------------------------------------------------------------


def test_20_policy_load_mismatched_config_or_missing_normaliser(dataset: Path, tmp_path: Path) -> None:
    good = micro_checkpoint(tmp_path / "good.pt", dataset)
    assert Policy.load(good).horizon == 8
    wider = micro().to_dict()
    wider["model"]["joint_width"] = 64
    with pytest.raises(EndoError, match="weights do not match the checkpoint's config"):
        Policy.load(micro_checkpoint(tmp_path / "wider.pt", dataset, config=wider))
    ckpt = torch.load(good, weights_only=True)
    del ckpt["normaliser"]
    torch.save(ckpt, tmp_path / "nonorm.pt")
    with pytest.raises(EndoError, match="no normaliser"):
        Policy.load(tmp_path / "nonorm.pt")
    # Through endo eval the damaged checkpoint is one error line before any work, and no report.
    out = tmp_path / "report"
    result = cli("eval", dataset, "--out", out, "--policy", tmp_path / "wider.pt")
    assert result.exit_code == 2 and "weights do not match" in result.output, result.output
    assert not out.exists()
