"""endo build-dataset on a simulated session (endocal.sim, preset tiny, noise off) against the simulator's truth.

The camera, hand-eye and clock offset are TAKEN FROM THE TRUTH here, so the only error left is the build's own
(interpolation, composition, anchoring); the end-to-end test redoes this with the estimated calibration.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from endocal import geometry as g
from endocal.artifacts import header, write_json
from endocal.dataset.build import BuildConfig, build_dataset
from endocal.dataset.shard import read_shard, read_shard_arrays
from endocal.dataset.stats import dataset_stats
from endocal.dataset.validate import validate_dataset

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    from endocal.sim.session import load_truth, simulate_session

    root = tmp_path_factory.mktemp("sim")
    session = simulate_session(root / "session", preset="tiny", seed=0, noise=False)
    truth = load_truth(session.parent)
    camera = truth["camera"].save(root / "camera_truth.json")
    doc = header("endo.handeye", 1)
    doc.update({"T_marker_camera": truth["T_marker_camera"], "time_offset_s": truth["time_offset_s"]})
    handeye = write_json(root / "handeye_truth.json", doc)
    out = root / "dataset"
    # Noise off, so the tracker smoothing (there for noise) is off too: this checks exact interpolation.
    result = build_dataset(session, camera, handeye, out, BuildConfig(smooth_s=0.0))
    return out, result, truth


def test_anchored_poses_match_truth(sim):
    out, _, truth = sim
    doc = json.loads((out / "manifest.json").read_text())
    assert len(doc["shards"]) == len(truth["sequences"])
    for item in doc["shards"]:
        seq = read_shard(out / item["path"], images=False)
        t = truth["sequences"][item["sequence"]]
        assert seq.valid.any()
        np.testing.assert_allclose(seq.time, t["frame_times_s"], rtol=0, atol=1e-9)
        first = int(np.argmax(seq.valid))
        T_anchor_camera = g.anchor(t["T_tracker_camera"], first)[seq.valid]
        err_mm = np.linalg.norm(seq.pose[seq.valid, :3, 3] - T_anchor_camera[:, :3, 3], axis=1)
        err_deg = np.rad2deg(g.geodesic_angle(seq.pose[seq.valid], T_anchor_camera))
        assert err_mm.max() < 0.5 and err_deg.max() < 0.1, (item["sequence"], err_mm.max(), err_deg.max())


def test_coverage_equals_tracked_fraction(sim):
    out, _, truth = sim
    doc = json.loads((out / "manifest.json").read_text())
    fractions = []
    for item in doc["shards"]:
        valid = read_shard_arrays(out / item["path"], ("valid",))["valid"]
        tracked = truth["sequences"][item["sequence"]]["tracked"]
        np.testing.assert_array_equal(valid, tracked)
        assert item["valid_frames"] / item["frames"] == pytest.approx(tracked.mean())
        fractions.append(tracked.mean())
    assert min(fractions) < 1.0, "the tiny preset should have a dropout somewhere"


def test_stats_from_train_shards_only_and_dataset_valid(sim):
    out, _, truth = sim
    doc = json.loads((out / "manifest.json").read_text())
    train_ids = [s for s, spec in truth["sequences"].items() if spec["specimen"] in truth["split"]["train"]]
    assert doc["splits"]["train"] == train_ids
    arrays = {i["sequence"]: read_shard_arrays(out / i["path"]) for i in doc["shards"]}
    train = dataset_stats([(arrays[s]["pose"], arrays[s]["pose6d"], arrays[s]["valid"]) for s in train_ids], 8)
    everything = dataset_stats([(a["pose"], a["pose6d"], a["valid"]) for a in arrays.values()], 8)
    assert doc["stats"] == json.loads(json.dumps(train))
    assert doc["stats"]["state"]["count"] < everything["state"]["count"]
    report = validate_dataset(out)
    assert report.ok, report.problems


def test_sfm_source_frames_are_the_shard_view_at_source_resolution(sim, tmp_path):
    """SfM's source-resolution frames (endo eval's default) show the same undistorted, FOV-cropped view as the
    shards: at the shard size they reproduce the shard images; at the source size the pinhole focal length scales
    with the side; a changed video is refused."""
    from endocal.dataset.contract import load_manifest
    from endotrain.eval.baselines.source_frames import source_size, undistorted_source

    out, _, truth = sim
    manifest = load_manifest(out)
    item = manifest["shards"][0]
    seq = read_shard(out / item["path"])
    small = undistorted_source(manifest, out, item["sequence"], seq.attrs, len(seq), 160, tmp_path / "small")
    assert np.array_equal(small.mask, seq.mask)
    diff = np.abs(np.asarray(small.images, np.int16) - seq.images.astype(np.int16))[:, seq.mask]
    assert diff.mean() < 1.0, diff.mean()  # float vs fixed-point remap tables: rounding only
    full = undistorted_source(manifest, out, item["sequence"], seq.attrs, len(seq), None, tmp_path / "full")
    side = source_size(truth["camera"])
    assert full.images.shape == (len(seq), side, side, 3) and side > 160
    np.testing.assert_allclose(full.K[0, 0] / small.K[0, 0], side / 160, rtol=1e-9)
    changed = dict(seq.attrs, inputs_sha256=json.dumps({"video": "0" * 64}))
    with pytest.raises(Exception, match="not the video the shard was built from"):
        undistorted_source(manifest, out, item["sequence"], changed, len(seq), None, tmp_path / "changed")


def test_sfm_without_a_workdir_leaves_no_decoded_frames_behind(sim, tmp_path, monkeypatch):
    """An SfM run given no workdir (the API's default) decodes the source frames into a temporary folder (a memmap
    of up to several GB on HD video) and removes it with the models when the sequence is done."""
    import tempfile

    import endotrain.eval.baselines.sfm as sfm
    from endocal.dataset.contract import load_manifest
    from endotrain.eval.evaluate import EvalConfig, undistorted_K
    from endotrain.eval.sfm_jobs import run_sequence

    out, _, _ = sim
    manifest = load_manifest(out)
    item = manifest["shards"][0]
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    seen = {}

    def run_sfm(images, mask, K, sequence, frames, workdir, **settings):
        seen["files"] = sorted(p.name for p in workdir.iterdir())
        seen["shape"] = images.shape
        return "models"

    monkeypatch.setattr(sfm, "run_sfm", run_sfm)
    run = run_sequence(manifest, out, item["sequence"], out / item["path"], undistorted_K(manifest), EvalConfig(), None)
    assert run.error is None and run.result == "models"
    assert seen["files"] == ["source_frames.npy"] and seen["shape"][1] > 160  # the source resolution, decoded
    assert list(tmp_path.iterdir()) == []


def test_a_failed_sfm_leaves_only_what_a_report_keeps(sim, tmp_path, monkeypatch):
    """A mapper that fails on a sequence loses that sequence, not the disk: the decoded source frames (a memmap)
    and the PNGs, several copies of the video on HD input, are removed as after a success."""
    pytest.importorskip("pycolmap")
    import endotrain.eval.baselines.sfm as sfm
    from endocal.dataset.contract import load_manifest
    from endotrain.eval.evaluate import EvalConfig, undistorted_K
    from endotrain.eval.sfm_jobs import run_sequence

    out, _, _ = sim
    manifest = load_manifest(out)
    item = manifest["shards"][0]

    def failing(root, image_dir, *args):
        assert len(list(image_dir.iterdir())) > 0 and (root / "source_frames.npy").is_file()
        raise RuntimeError("mapper crashed")

    monkeypatch.setattr(sfm, "_reconstruct", failing)
    run = run_sequence(manifest, out, item["sequence"], out / item["path"], undistorted_K(manifest), EvalConfig(),
                       tmp_path)
    assert run.error == "RuntimeError: mapper crashed"
    assert sorted(p.name for p in (tmp_path / "sfm" / item["sequence"]).iterdir()) == []

