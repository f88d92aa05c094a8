"""``endo view``: the rerun recording holds every frame's video, the tracker validity, the true camera and each
method's per-frame window error exactly as ``endo eval`` scores it (read back with the rerun SDK)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from _synthetic import make_dataset
from typer.testing import CliRunner

from cli.main import app
from endocal.dataset.shard import read_shard
from endocal.export.trajectory import write_tum
from endotrain.eval.evaluate import EvalConfig, evaluate, load_manifest, split_shards

pytestmark = pytest.mark.usefixtures("one_torch_thread")
rr = pytest.importorskip("rerun")

MICRO_TOML = ("[model]\nimage_size = 32\nstem_widths = [8, 16]\njoint_width = 32\nvisual_dim = 32\n"
              "state_branch_dim = 16\ndown_dims = [16, 32]\nstep_embed_dim = 16\n"
              "[train]\nval_max_windows = 16\nbatch_size = 8\nnum_workers = 0\ncache_images = true\n")


def _columns(path: Path) -> dict[str, dict[str, list]]:
    """Every logged column of the recording by entity path (chunks of one entity joined, ordered by frame)."""
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, list]] = {}
    for chunk in RrdReader(path).store().stream():
        cols = chunk.to_record_batch().to_pydict()
        entry = out.setdefault(chunk.entity_path + ("" if "frame" in cols else ":static"), {})
        for key, values in cols.items():
            entry.setdefault(key, []).extend(values)
    for entry in out.values():
        if "frame" in entry:
            order = np.argsort(entry["frame"], kind="stable")
            for key in entry:
                entry[key] = [entry[key][i] for i in order]
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("view")
    dataset = make_dataset(root / "ds", frames={"train": 60, "val": 40, "test": 30})
    doc = json.loads((dataset / "manifest.json").read_text())
    doc["camera_undistorted"] = {"K": [[50.0, 0, 31.5], [0, 50.0, 31.5], [0, 0, 1]]}
    (dataset / "manifest.json").write_text(json.dumps(doc))
    (root / "micro.toml").write_text(MICRO_TOML)
    runner = CliRunner()
    res = runner.invoke(app, ["train", str(dataset), "--out", str(root / "run"), "--preset", "tiny", "--config",
                              str(root / "micro.toml"), "--epochs", "1", "--device", "cpu"])
    assert res.exit_code == 0, res.output
    seq_id, shard = next(iter(split_shards(load_manifest(dataset), dataset, "test").items()))
    seq = read_shard(shard, images=False)
    keep = seq.valid.copy()
    keep[12:15] = False  # frames the external method did not register
    write_tum(root / "slam" / f"{seq_id}.txt", seq.time[keep], seq.pose[keep], unit="m")
    out = root / "seq.rrd"
    args = ["view", str(dataset), "--sequence", seq_id, "--policy", str(root / "run" / "best.pt"),
            "--trajectories", str(root / "slam"), "--out", str(out), "--device", "cpu"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    again = runner.invoke(app, args)
    assert again.exit_code == 2 and "--force" in again.output
    # A folder as --out, or a file as its folder, is refused in one line before any estimate is made.
    for bad, words in ((root / "slam", "is a folder"), (root / "micro.toml" / "seq.rrd", "is a file, not a folder")):
        res = runner.invoke(app, [*args[:-3], str(bad), "--device", "cpu"])
        assert res.exit_code == 2 and words in res.output, res.output
    # A report whose SfM registered nothing on the sequence: its sfm/<seq>/ holds no models. The error said to run
    # endo eval --baseline sfm-sift, which had been run.
    (root / "report" / "sfm" / seq_id).mkdir(parents=True)
    res = runner.invoke(app, ["view", str(dataset), "--sequence", seq_id, "--sfm-report", str(root / "report"),
                              "--out", str(root / "sfm.rrd")])
    assert res.exit_code == 2 and "SfM registered no model" in res.output and "run endo eval" not in res.output
    result = evaluate(dataset, EvalConfig(device="cpu"), policies=[root / "run" / "best.pt"],
                      trajectories=[root / "slam"])
    return {"columns": _columns(out), "seq": seq, "seq_id": seq_id, "result": result}


def test_every_frame_has_its_image_and_tracker_validity(recorded):
    cols, seq = recorded["columns"], recorded["seq"]
    assert cols["/world/truth/camera/image"]["frame"] == list(range(len(seq)))
    assert [v[0] for v in cols["/tracker/valid"]["Scalars:scalars"]] == [float(v) for v in seq.valid]
    header = json.loads(cols["/endo/header:static"]["TextDocument:text"][0][0])
    assert header["schema"] == "endo.view" and header["config"]["sequence"] == recorded["seq_id"]
    tum = f"trajectory/{recorded['seq_id']}.txt"
    assert set(header["inputs"]) == {"manifest", "shard", "policy", tum}
    assert len(header["inputs"][tum]["sha256"]) == 64


def test_true_camera_follows_the_shard_poses(recorded):
    cols, seq = recorded["columns"], recorded["seq"]
    truth = cols["/world/truth/camera"]
    assert truth["frame"] == np.flatnonzero(seq.valid).tolist()
    positions = np.array(truth["Transform3D:translation"])[:, 0]  # one translation per row
    np.testing.assert_allclose(positions, seq.pose[seq.valid][:, :3, 3], atol=1e-4)


def test_per_frame_errors_are_the_evaluated_windows(recorded):
    cols, result, seq_id = recorded["columns"], recorded["result"], recorded["seq_id"]
    for method, key in ((next(m for m in result.methods if m.kind == "policy"), "policy_best"),
                        (next(m for m in result.methods if m.name == "slam"), "slam")):
        win = method.windows()
        sel = win["sequence"] == seq_id
        logged = cols[f"/errors/{key}/trans_mm"]
        assert logged["frame"] == (win["start"][sel] + 8).tolist()
        np.testing.assert_allclose([v[0] for v in logged["Scalars:scalars"]], win["trans_mm"][sel], rtol=1e-6)
    slam_frames = cols["/world/slam/camera"]["frame"]
    assert not set(slam_frames) & {12, 13, 14}
