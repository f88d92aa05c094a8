"""endo build-dataset on small hand-made sessions whose poses are known analytically.

The helpers write a real session: mp4 videos (cv2 via endocal.video.write_video) with capture-clock sidecars, NDI
Track CSV logs (endocal.tracking.ndi_track) from a closed-form marker trajectory with a dropout, a camera.json and a
handeye.json. Truth for every frame is the same closed form evaluated at capture time + offset.
"""

from __future__ import annotations

import json
import zlib
from pathlib import Path

import h5py
import numpy as np
import pytest

from endocal import geometry as g
from endocal.artifacts import header, write_json
from endocal.camera import CameraModel, FovCircle
from endocal.dataset.build import BuildConfig, build_dataset
from endocal.dataset.contract import ShardWindows, load_manifest
from endocal.dataset.session import load_session
from endocal.dataset.shard import ShardImages, read_shard, read_shard_arrays
from endocal.dataset.stats import dataset_stats, window_samples
from endocal.dataset.validate import validate_dataset
from endocal.errors import EndoError
from endocal.tracking.stream import PoseStream

W, H = 160, 128
FPS = 30.0
TRACKER_HZ = 60.0
OFFSET_S = 0.037
CAPTURE_T0 = 1000.0
T_MARKER_CAMERA = g.from_rt(g.rotvec_to_matrix(np.array([0.1, -0.2, 0.3])), np.array([5.0, -3.0, 40.0]))


def marker_pose(t_tracker: np.ndarray, phase: float) -> np.ndarray:
    """Closed-form smooth trajectory T_tracker_marker(t) (tracker clock)."""
    u = t_tracker - CAPTURE_T0
    rotvec = np.stack([0.2 * np.sin(u + phase), 0.1 * u, 0.05 * np.cos(2 * u)], -1)
    trans = np.stack([10 * u, 5 * np.sin(u), 100 + 3 * u + phase], -1)
    return g.from_rt(g.rotvec_to_matrix(rotvec), trans)


def write_camera(path: Path, width: int = W, height: int = H) -> Path:
    K = np.array([[120.0, 0, width / 2], [0, 120.0, height / 2], [0, 0, 1]])
    camera = CameraModel("pinhole", width, height, K, np.array([-0.1, 0.01, 0, 0, 0]),
                         FovCircle(width / 2, height / 2, 0.45 * min(width, height)))
    return camera.save(path)


def write_handeye(path: Path, T_marker_camera: np.ndarray = T_MARKER_CAMERA, offset_s: float = OFFSET_S) -> Path:
    doc = header("endo.handeye", 1)
    doc.update({"T_marker_camera": T_marker_camera, "time_offset_s": offset_s})
    return write_json(path, doc)


def write_sequence(root: Path, seq_id: str, n_frames: int, phase: float, dropout: tuple[float, float] | None,
                   size: tuple[int, int] = (W, H), tool: str = "Endoscope", shift_s: float = 0.0,
                   tracker_t0: float = CAPTURE_T0) -> dict:
    """Video + sidecar + NDI CSV for one sequence; returns the truth (capture times, T_tracker_camera, tracked)."""
    from endocal.tracking.ndi_track import write_ndi_track_csv
    from endocal.video import write_video

    rng = np.random.default_rng(zlib.crc32(seq_id.encode()))
    capture = CAPTURE_T0 + shift_s + np.arange(n_frames) / FPS
    base = rng.integers(0, 255, (size[1] // 8, size[0] // 8, 3), dtype=np.uint8)
    frames = []
    for i in range(n_frames):
        img = np.kron(np.roll(base, i, axis=1), np.ones((8, 8, 1), np.uint8))
        img[..., 0] = img[..., 0] // 4 + 150  # strong blue (BGR channel 0): checks the RGB order in the shard
        frames.append(img)
    video = root / f"{seq_id}.mp4"
    write_video(video, frames, FPS, frame_times=capture)
    t_tracker = np.arange(tracker_t0 - 1.0, tracker_t0 + n_frames / FPS + 1.0, 1.0 / TRACKER_HZ)
    ok = np.ones(len(t_tracker), bool)
    if dropout is not None:
        ok &= ~((t_tracker >= dropout[0]) & (t_tracker <= dropout[1]))
    T = marker_pose(t_tracker, phase)
    T[~ok] = np.nan
    stream = PoseStream(tool, t_tracker, T, ok, np.where(ok, "OK", "Missing").astype(object),
                        np.full(len(t_tracker), 0.1), np.arange(len(t_tracker)), {})
    tracker = root / f"{seq_id}_tracker.csv"
    write_ndi_track_csv(tracker, [stream])
    # A frame is tracked when its tracker time lies inside one contiguous run of OK samples.
    q = capture + OFFSET_S
    tracked = np.ones(n_frames, bool)
    if dropout is not None:
        ok_t = t_tracker[ok]
        before = ok_t[ok_t < dropout[0]].max()
        after = ok_t[ok_t > dropout[1]].min()
        tracked = ~((q > before) & (q < after))
    return {"video": video.name, "frame_times": f"{seq_id}.frames.csv", "tracker": tracker.name, "capture": capture,
            "T_tracker_camera": marker_pose(q, phase) @ T_MARKER_CAMERA, "tracked": tracked}


def make_session(root: Path, specs: list[dict] | None = None, split: dict | None = None) -> tuple[Path, dict]:
    """A session.toml with one sequence per spec (defaults: train S01 with a dropout, val S02, test S03)."""
    root.mkdir(parents=True, exist_ok=True)
    specs = specs or [
        {"id": "S01_L_pre", "specimen": "S01", "n": 40, "phase": 0.0, "dropout": (CAPTURE_T0 + 0.5, CAPTURE_T0 + 0.7)},
        {"id": "S01_R_post", "specimen": "S01", "n": 30, "phase": 1.0, "dropout": None},
        {"id": "S02_L_pre", "specimen": "S02", "n": 30, "phase": 2.0, "dropout": None},
        {"id": "S03_L_pre", "specimen": "S03", "n": 30, "phase": 3.0, "dropout": None},
    ]
    split = split or {"train": ["S01"], "val": ["S02"], "test": ["S03"]}
    truth = {}
    lines = ['schema_version = 1', 'name = "handmade"', "", "[split]"]
    lines += [f"{k} = {json.dumps(v)}" for k, v in split.items()]
    for spec in specs:
        info = write_sequence(root, spec["id"], spec["n"], spec["phase"], spec["dropout"],
                              size=spec.get("size", (W, H)), shift_s=spec.get("shift_s", 0.0),
                              tracker_t0=spec.get("tracker_t0", CAPTURE_T0))
        truth[spec["id"]] = info
        lines += ["", "[[sequence]]", f'id = "{spec["id"]}"', f'specimen = "{spec["specimen"]}"',
                  f'video = "{spec.get("video", info["video"])}"',
                  f'frame_times = "{info["frame_times"] if spec.get("sidecar", True) else ""}"',
                  f'tracker = "{info["tracker"]}"', f'tool = "{spec.get("tool", "Endoscope")}"',
                  'side = "left"', 'phase = "pre"']
    session = root / "session.toml"
    session.write_text("\n".join(lines) + "\n")
    write_camera(root / "camera.json")
    write_handeye(root / "handeye.json")
    return session, truth


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("handmade")
    session, truth = make_session(root / "session")
    out = root / "dataset"
    result = build_dataset(session, root / "session" / "camera.json", root / "session" / "handeye.json", out,
                           BuildConfig(size=64, horizon=4, smooth_s=0.0))  # noise-free log: exact interpolation
    return out, result, truth


def test_poses_match_truth_and_coverage(built):
    out, result, truth = built
    doc = json.loads((out / "manifest.json").read_text())
    assert [s.status for s in result.sequences] == ["built"] * 4
    for item in doc["shards"]:
        seq = read_shard(out / item["path"])
        t = truth[item["sequence"]]
        np.testing.assert_array_equal(seq.valid, t["tracked"])
        assert seq.time == pytest.approx(t["capture"], abs=1e-6)
        first = int(np.argmax(t["tracked"]))
        T_anchor_camera = g.anchor(t["T_tracker_camera"], first)[t["tracked"]]
        err_mm = np.linalg.norm(seq.pose[seq.valid, :3, 3] - T_anchor_camera[:, :3, 3], axis=1)
        err_deg = np.rad2deg(g.geodesic_angle(seq.pose[seq.valid], T_anchor_camera))
        assert err_mm.max() < 0.01 and err_deg.max() < 0.01
        assert np.all(np.isnan(seq.pose[~seq.valid]))
        assert np.allclose(seq.pose[first], np.eye(4), atol=1e-12)
        # Stored RGB: the blue-tinted video has its strong channel last in the shard.
        inside = seq.images[:, seq.mask]
        assert inside[..., 2].mean() > inside[..., 0].mean() + 30
        assert np.all(seq.images[:, ~seq.mask] == 0)
        assert seq.mask.shape == (64, 64) and 0.4 < seq.mask.mean() < 1.0
        assert np.all(seq.texture > 0) and np.all((seq.brightness > 0) & (seq.brightness < 255))
    coverage = {i["sequence"]: i["valid_frames"] / i["frames"] for i in doc["shards"]}
    assert coverage["S01_L_pre"] == pytest.approx(truth["S01_L_pre"]["tracked"].mean())
    assert 0.7 < coverage["S01_L_pre"] < 0.95


def test_manifest_stats_are_train_only_and_validate(built):
    out, _, _ = built
    doc = json.loads((out / "manifest.json").read_text())
    assert doc["schema"] == "endo.dataset" and doc["horizon"] == 4
    assert doc["splits"] == {"train": ["S01_L_pre", "S01_R_post"], "val": ["S02_L_pre"], "test": ["S03_L_pre"]}
    arrays = {i["sequence"]: read_shard_arrays(out / i["path"]) for i in doc["shards"]}
    tuples = {k: (a["pose"], a["pose6d"], a["valid"]) for k, a in arrays.items()}
    train = dataset_stats([tuples["S01_L_pre"], tuples["S01_R_post"]], 4)
    leaked = dataset_stats(list(tuples.values()), 4)
    assert doc["stats"] == json.loads(json.dumps(train))
    assert doc["stats"]["state"]["count"] != leaked["state"]["count"]
    assert doc["stats"]["action"]["count"] == 4 * doc["stats"]["state"]["count"]
    # The same figures written out from their definition: windows of 5 valid frames of the train shards, the state
    # at their start, the four steps inv(T_i) @ T_(i+1) as [rotvec, t].
    states, actions = [], []
    for seq_id in ("S01_L_pre", "S01_R_post"):
        pose, pose6d, valid = tuples[seq_id]
        for t in range(len(valid) - 4):
            if valid[t:t + 5].all():
                states.append(np.float64(pose6d[t]))
                actions += [g.matrix_to_pose6d(g.invert(pose[i]) @ pose[i + 1]) for i in range(t, t + 4)]
    for group, samples in (("state", np.array(states)), ("action", np.array(actions))):
        for name, value in (("min", samples.min(0)), ("max", samples.max(0)), ("mean", samples.mean(0)),
                            ("std", samples.std(0))):
            np.testing.assert_allclose(doc["stats"][group][name], value, rtol=1e-9, atol=1e-12, err_msg=group + name)
    report = validate_dataset(out)
    assert report.ok, report.problems
    assert report.checks["anchor"] == 4 and report.checks["stats"] == 1


def test_validate_catches_leaked_stats_and_tampered_shard(built, tmp_path):
    import shutil

    out, _, _ = built
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    doc = json.loads((copy / "manifest.json").read_text())
    arrays = [read_shard_arrays(copy / i["path"]) for i in doc["shards"]]
    doc["stats"] = dataset_stats([(a["pose"], a["pose6d"], a["valid"]) for a in arrays], 4)
    (copy / "manifest.json").write_text(json.dumps(doc))
    with h5py.File(copy / doc["shards"][3]["path"], "r+") as f:
        f["texture"][0] = 0.0
    problems = validate_dataset(copy).problems
    assert any("stats" in p for p in problems)
    assert any("SHA-256" in p and "S03_L_pre" in p for p in problems)


def test_validate_catches_edited_counts_times_and_a_split_leak(built, tmp_path):
    import shutil

    from endocal.artifacts import sha256_file

    out, _, _ = built

    def problems_after(edit) -> list[str]:
        copy = tmp_path / f"copy{len(list(tmp_path.iterdir()))}"
        shutil.copytree(out, copy)
        doc = json.loads((copy / "manifest.json").read_text())
        edit(doc, copy)
        (copy / "manifest.json").write_text(json.dumps(doc))
        report = validate_dataset(copy)
        assert not report.ok
        return report.problems

    def fewer_tracked(doc, root):
        doc["shards"][0]["valid_frames"] -= 5

    def times_reversed(doc, root):  # the shard's own hash recomputed: only the check of the times can tell
        path = root / doc["shards"][1]["path"]
        with h5py.File(path, "r+") as f:
            f["time"][...] = f["time"][()][::-1]
        doc["shards"][1]["sha256"] = sha256_file(path)
        (path.parent / (path.name + ".sha256")).unlink(missing_ok=True)

    def val_in_train(doc, root):
        doc["splits"]["train"].append(doc["splits"]["val"].pop())

    assert any("tracked frames in the shard" in p for p in problems_after(fewer_tracked))
    assert any("frame times must be finite" in p for p in problems_after(times_reversed))
    # A split leak is a failed check of the report (endo dataset validate exits 1), not an unreadable dataset.
    assert any("belongs to val" in p for p in problems_after(val_in_train))


def test_lazy_shard_images_index_like_the_array(built, monkeypatch):
    # What endo eval reads a sequence through, a batch of frames at a time: ints, slices, negative and repeated
    # indices, window grids (starts x k + 1), dense and sparse blocks.
    out, _, _ = built
    doc = json.loads((out / "manifest.json").read_text())
    path = out / doc["shards"][0]["path"]
    full, lazy = read_shard(path), read_shard(path, images="lazy")
    assert isinstance(lazy.images, ShardImages) and lazy.images.shape == full.images.shape
    np.testing.assert_array_equal(lazy.pose, full.pose)
    n = len(full)
    rng = np.random.default_rng(1)
    for index in (3, -1, slice(2, 9), np.arange(5)[:, None] + np.arange(3), rng.integers(0, n, (4, 6)),
                  np.array([n - 1, 0, 0]), np.array([-2, 1]), np.zeros((0, 3), np.int64)):
        got, want = lazy.images[index], full.images[index]
        assert got.shape == want.shape
        np.testing.assert_array_equal(got, want)
    with pytest.raises(IndexError):
        lazy.images[np.array([n])]
    monkeypatch.setattr(ShardImages, "BLOCK", 7)  # iteration reads blocks: several, the last one short
    np.testing.assert_array_equal(np.stack(list(lazy.images)), full.images)


def test_shard_windows_match_stats_windows(built):
    out, _, _ = built
    doc = json.loads((out / "manifest.json").read_text())
    path = out / doc["shards"][0]["path"]
    a = read_shard_arrays(path, ("pose", "pose6d", "valid", "images"))
    states, actions = window_samples(a["pose"], a["pose6d"], a["valid"], 4)
    with ShardWindows(path, 4) as windows:
        assert len(windows) == len(states) == doc["shards"][0]["windows"]
        w = windows[3]
        np.testing.assert_array_equal(w.image_t, a["images"][w.t])
        np.testing.assert_array_equal(w.image_tk, a["images"][w.t + 4])
        np.testing.assert_array_equal(w.state6d, states[3])
        np.testing.assert_allclose(w.actions6d, actions[3], atol=1e-12)
        # Chaining the k steps from the state reproduces the pose at t + k.
        chained = g.poses_from_steps(a["pose"][w.t], g.pose6d_to_matrix(w.actions6d))[-1]
        np.testing.assert_allclose(chained, a["pose"][w.t + 4], atol=1e-9)
    with ShardWindows(path, 4, stride=3) as strided:
        w = strided[2]
        assert w.t % 3 == 0 and a["valid"][w.t:w.t + 5].all()
        np.testing.assert_allclose(w.actions6d, actions[list(windows.starts).index(w.t)], atol=1e-12)


def test_a_specimen_moved_to_another_split_rebuilds_its_shards(tmp_path):
    session, _ = make_session(tmp_path / "s")
    out = tmp_path / "dataset"
    args = (session, tmp_path / "s" / "camera.json", tmp_path / "s" / "handeye.json", out)
    build_dataset(*args, BuildConfig(size=32, horizon=2))
    text = session.read_text()
    session.write_text(text.replace('val = ["S02"]', 'val = ["S03"]').replace('test = ["S03"]', 'test = ["S02"]'))
    result = build_dataset(*args, BuildConfig(size=32, horizon=2))
    assert [s.status for s in result.sequences] == ["kept", "kept", "built", "built"]
    # The shards' split attribute follows the manifest's, which a kept shard would have left stale.
    for seq_id, split in (("S01_L_pre", "train"), ("S02_L_pre", "test"), ("S03_L_pre", "val")):
        assert read_shard(out / "shards" / seq_id[:3] / f"{seq_id}.h5", images=False).attrs["split"] == split
    assert validate_dataset(out).ok


def test_a_finished_dataset_is_not_rebuilt_with_other_settings_without_force(tmp_path):
    """A rerun at another size would have replaced every shard of a finished dataset (and an interrupt would have
    left it without its manifest): it is refused, touching nothing, until --force."""
    session, _ = make_session(tmp_path / "s")
    out = tmp_path / "dataset"
    args = (session, tmp_path / "s" / "camera.json", tmp_path / "s" / "handeye.json", out)
    build_dataset(*args, BuildConfig(size=32, horizon=2))
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    refusal = r"built with size 32 \(this build: 48\), smooth_s 0.03 \(this build: 0.0\); pass --force"
    with pytest.raises(EndoError, match=refusal):
        build_dataset(*args, BuildConfig(size=48, horizon=2, smooth_s=0.0))
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()} == stamps
    # Another horizon keeps every shard (they do not depend on it) and recomputes the stats.
    result = build_dataset(*args, BuildConfig(size=32, horizon=3))
    assert {s.status for s in result.sequences} == {"kept"} and load_manifest(out)["horizon"] == 3
    result = build_dataset(*args, BuildConfig(size=48, horizon=3, force=True))
    assert {s.status for s in result.sequences} == {"built"} and load_manifest(out)["config"]["size"] == 48


def test_interrupted_build_resumes_without_redoing_finished_shards(tmp_path):
    session, _ = make_session(tmp_path / "s")
    out = tmp_path / "dataset"
    args = (session, tmp_path / "s" / "camera.json", tmp_path / "s" / "handeye.json", out)
    config = BuildConfig(size=32, horizon=2)

    def interrupt(sequence, done, total):
        if sequence == "S02_L_pre" and done > 0:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        build_dataset(*args, config, progress=interrupt)
    finished = sorted(p.name for p in (out / "shards").rglob("*.h5"))
    assert finished == ["S01_L_pre.h5", "S01_R_post.h5"]
    assert not list((out / "shards").rglob("*.part")) and not (out / "manifest.json").exists()
    first = out / "shards" / "S01" / "S01_L_pre.h5"
    stamp = first.stat().st_mtime_ns
    result = build_dataset(*args, config)
    assert [s.status for s in result.sequences] == ["kept", "kept", "built", "built"]
    assert first.stat().st_mtime_ns == stamp
    assert validate_dataset(out).ok
    # A changed input rebuilds only its own shard; --force rebuilds all.
    log = tmp_path / "s" / "S01_R_post_tracker.csv"
    log.write_text(log.read_text() + "\n")
    result = build_dataset(*args, config)
    assert [s.status for s in result.sequences] == ["kept", "built", "kept", "kept"]
    # A rebuild interrupted after `endo train` cached the shards' hashes in the folder resumes as well.
    assert validate_dataset(out, cache_hashes=True).ok and (out / ".sha256-cache.json").is_file()
    log.write_text(log.read_text() + "\n")

    def interrupt_any(sequence, done, total):
        if done > 0:
            raise KeyboardInterrupt

    manifest = (out / "manifest.json").read_bytes()
    with pytest.raises(KeyboardInterrupt):
        build_dataset(*args, config, progress=interrupt_any)
    # Stopped before it replaced a shard: the dataset is as it was, manifest included (it was deleted first).
    assert (out / "manifest.json").read_bytes() == manifest and validate_dataset(out).ok
    assert sorted(p.name for p in out.iterdir()) == [".sha256-cache.json", "manifest.json", "shards"]
    result = build_dataset(*args, config)
    assert [s.status for s in result.sequences] == ["kept", "built", "kept", "kept"]
    # Stopped after it replaced one: the set-aside manifest describes a shard that is gone, so it is not put back.
    other = tmp_path / "s" / "S02_L_pre_tracker.csv"
    for changed in (log, other):
        changed.write_text(changed.read_text() + "\n")

    def interrupt_second(sequence, done, total):
        if sequence == "S02_L_pre" and done > 0:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        build_dataset(*args, config, progress=interrupt_second)
    assert sorted(p.name for p in out.iterdir()) == [".sha256-cache.json", "shards"]
    result = build_dataset(*args, config)
    assert [s.status for s in result.sequences] == ["kept", "kept", "built", "kept"]
    result = build_dataset(*args, BuildConfig(size=32, horizon=2, force=True))
    assert {s.status for s in result.sequences} == {"built"}
    # A refused build (a video went missing) touches nothing that is already there.
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    (tmp_path / "s" / "S02_L_pre.mp4").rename(tmp_path / "s" / "moved.mp4")
    with pytest.raises(EndoError, match="S02_L_pre: video"):
        build_dataset(*args, config)
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()} == stamps


def test_container_times_without_sidecar(tmp_path):
    specs = [{"id": f"seq{i}", "specimen": f"S0{i}", "n": 25, "phase": float(i), "dropout": None,
              "shift_s": -CAPTURE_T0, "tracker_t0": 0.0, "sidecar": False} for i in range(3)]
    session, truth = make_session(tmp_path / "s", specs, split={"train": ["S00"], "val": ["S01"], "test": ["S02"]})
    out = tmp_path / "d"
    build_dataset(session, tmp_path / "s" / "camera.json", tmp_path / "s" / "handeye.json", out, BuildConfig(size=32))
    seq = read_shard(out / "shards" / "S00" / "seq0.h5", images=False)
    t = truth["seq0"]
    assert seq.time == pytest.approx(t["capture"], abs=1e-3)
    T_anchor_camera = g.anchor(t["T_tracker_camera"], 0)
    assert seq.valid.all()
    assert np.abs(seq.pose[:, :3, 3] - T_anchor_camera[:, :3, 3]).max() < 0.01


def test_every_problem_reported_in_one_pass(tmp_path):
    specs = [
        {"id": "good", "specimen": "S01", "n": 20, "phase": 0.0, "dropout": None},
        {"id": "no_video", "specimen": "S01", "n": 20, "phase": 0.0, "dropout": None, "video": "absent.mp4"},
        {"id": "wrong_tool", "specimen": "S01", "n": 20, "phase": 0.0, "dropout": None, "tool": "Pointer"},
        {"id": "no_overlap", "specimen": "S02", "n": 20, "phase": 0.0, "dropout": None, "shift_s": 500.0},
        {"id": "wrong_size", "specimen": "S02", "n": 20, "phase": 0.0, "dropout": None, "size": (96, 96)},
    ]
    session, _ = make_session(tmp_path / "s", specs, split={"train": ["S01"], "val": ["S02"], "test": ["S09"]})
    out = tmp_path / "dataset"
    args = (session, tmp_path / "s" / "camera.json", tmp_path / "s" / "handeye.json", out)
    with pytest.raises(EndoError) as err:
        build_dataset(*args, BuildConfig(size=32))
    message = str(err.value)
    for needle in ("no_video: video", "absent.mp4 does not exist", "wrong_tool:", "'Pointer'",
                   "no_overlap: no tracking overlap", "wrong_size: video is 96x96", "split 'test' has no sequences"):
        assert needle in message, message
    assert "good:" not in message
    assert not out.exists()


def test_skip_bad_builds_the_rest_and_refuses_an_emptied_split(tmp_path):
    specs = [
        {"id": "a", "specimen": "S01", "n": 20, "phase": 0.0, "dropout": None},
        {"id": "b_bad", "specimen": "S01", "n": 20, "phase": 0.0, "dropout": None, "tool": "Pointer"},
        {"id": "c", "specimen": "S02", "n": 20, "phase": 0.0, "dropout": None},
        {"id": "d_bad", "specimen": "S03", "n": 20, "phase": 0.0, "dropout": None, "shift_s": 500.0},
    ]
    session, _ = make_session(tmp_path / "s1", specs)
    args = (session, tmp_path / "s1" / "camera.json", tmp_path / "s1" / "handeye.json", tmp_path / "d1")
    with pytest.raises(EndoError, match="split 'test' has no usable sequence"):
        build_dataset(*args, BuildConfig(size=32, skip_bad=True))
    assert not (tmp_path / "d1").exists()
    specs[3] = {"id": "e", "specimen": "S03", "n": 20, "phase": 0.0, "dropout": None}
    session, _ = make_session(tmp_path / "s2", specs)
    args = (session, tmp_path / "s2" / "camera.json", tmp_path / "s2" / "handeye.json", tmp_path / "d2")
    result = build_dataset(*args, BuildConfig(size=32, skip_bad=True))
    assert [s.sequence for s in result.sequences] == ["a", "c", "e"]
    assert [seq for seq, _ in result.skipped] == ["b_bad"]
    manifest = json.loads((tmp_path / "d2" / "manifest.json").read_text())
    assert manifest["splits"]["train"] == ["a"]
    # The manifest says what was left out and that --skip-bad did it.
    assert [s["sequence"] for s in manifest["skipped"]] == ["b_bad"] and "Pointer" in manifest["skipped"][0]["problem"]
    assert manifest["config"]["skip_bad"] is True


def test_load_session_collects_entry_problems(tmp_path):
    (tmp_path / "v.mp4").write_bytes(b"x")
    (tmp_path / "t.csv").write_text("x")
    (tmp_path / "session.toml").write_text("""
[split]
train = ["S01"]
val = ["S01"]
test = ["S03"]

[[sequence]]
id = "A"
specimen = "S01"
video = "v.mp4"
tracker = "t.csv"
tool = "Endoscope"
side = "middle"

[[sequence]]
id = "A"
specimen = "S07"
video = "missing.mp4"
tracker = "t.csv"

[[sequence]]
id = "B"
specimen = "S03"
video = "v.mp4"
tracker = "t.csv"
tool = "Endoscope"
frame_times = "absent.frames.csv"
phase = "pre"
""")
    with pytest.raises(EndoError) as err:
        load_session(tmp_path / "session.toml")
    lines = str(err.value).splitlines()
    expected = ["specimen 'S01' is in both split train and val", "A: side 'middle'", "A: id is used by another",
                "A: specimen 'S07' is in no split", "missing.mp4 does not exist", "A: 'tool' is missing",
                "B: frame times"]
    for needle in expected:
        assert any(needle in line for line in lines), (needle, lines)
    session = load_session(tmp_path / "session.toml", strict=False)
    assert session.sequences == [] and len(session.problems) == len(lines) - 1


def test_killed_build_process_resumes(tmp_path):
    """SIGKILL a real ``endo build-dataset`` once its first shard exists; the rerun keeps every finished shard."""
    import signal
    import subprocess
    import sys
    import time

    specs = [{"id": f"k{i}", "specimen": f"S0{i % 3 + 1}", "n": 120, "phase": float(i), "dropout": None}
             for i in range(4)]
    session, _ = make_session(tmp_path / "s", specs)
    out = tmp_path / "d"
    cmd = [sys.executable, "-m", "cli.main", "build-dataset", str(session), "--camera", str(tmp_path / "s/camera.json"),
           "--handeye", str(tmp_path / "s/handeye.json"), "--out", str(out), "--size", "64"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while not list(out.rglob("*.h5")) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    finished = {p: p.stat().st_mtime_ns for p in out.rglob("*.h5")}
    assert finished, "the build never wrote a shard"
    result = build_dataset(session, tmp_path / "s/camera.json", tmp_path / "s/handeye.json", out, BuildConfig(size=64))
    kept = {s.sequence for s in result.sequences if s.status == "kept"}
    assert kept == {p.stem for p in finished}
    assert all(p.stat().st_mtime_ns == stamp for p, stamp in finished.items())
    assert not list(out.rglob("*.part"))
    assert validate_dataset(out).ok


def test_frame_processor_matches_camera_undistortion_and_scores(tmp_path):
    import cv2

    from endocal.camera import undistort_maps
    from endocal.dataset.build import FrameProcessor
    from endocal.scores import brightness_score, texture_score

    camera = CameraModel.load(write_camera(tmp_path / "camera.json", 320, 240))
    maps = undistort_maps(camera, 96)
    noise = np.random.default_rng(1).integers(0, 255, (240, 320, 3), dtype=np.uint8)
    frame = cv2.GaussianBlur(noise, (0, 0), 3)
    rgb, texture, brightness = FrameProcessor.from_maps(maps)(frame)
    reference = maps.apply(frame)
    np.testing.assert_array_equal(rgb[~maps.mask], 0)
    assert np.abs(rgb[..., ::-1].astype(int) - reference).max() <= 2
    assert texture == pytest.approx(texture_score(reference, maps.mask), rel=0.02)
    assert brightness == pytest.approx(brightness_score(reference, maps.mask), abs=0.1)


def test_cli_build_with_two_workers_equals_one_worker(built, tmp_path):
    from typer.testing import CliRunner

    from cli.main import app

    out, _, _ = built
    src = out.parent / "session"
    runner = CliRunner()
    dataset = tmp_path / "d2"
    result = runner.invoke(app, ["build-dataset", str(src / "session.toml"), "--camera", str(src / "camera.json"),
                                 "--handeye", str(src / "handeye.json"), "--out", str(dataset), "--size", "64",
                                 "--horizon", "4", "--workers", "2", "--smooth-ms", "0"])
    assert result.exit_code == 0, result.output
    assert "S01_L_pre" in result.output and "built" in result.output
    for shard in (out / "shards").rglob("*.h5"):
        a, b = read_shard(shard), read_shard(dataset / shard.relative_to(out))
        for name in ("images", "time", "pose", "valid", "texture", "brightness"):
            assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), name
    result = runner.invoke(app, ["dataset", "validate", str(dataset)])
    assert result.exit_code == 0 and "dataset is valid" in result.output
    result = runner.invoke(app, ["dataset", "info", str(dataset), "--contact-sheet", str(tmp_path / "sheet.png")])
    assert result.exit_code == 0 and "train" in result.output
    assert "red / green mean ratio" in result.output and "pairs below 15 F-matrix inliers" in result.output
    assert cv2_image_shape(tmp_path / "sheet.png")[1] == 6 * 64
    bad = runner.invoke(app, ["build-dataset", str(src / "session.toml"), "--camera", str(src / "handeye.json"),
                              "--handeye", str(src / "handeye.json"), "--out", str(tmp_path / "d3")])
    assert bad.exit_code == 2 and "camera:" in bad.output


def cv2_image_shape(path: Path) -> tuple[int, ...]:
    import cv2

    return cv2.imread(str(path)).shape


def _reference_scores(image_bgr: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """The scores' definitions written out in float64 numpy (BT.601 grey, 3x3 Sobel, 3x3-eroded mask)."""
    gray = image_bgr[..., 0] * 0.114 + image_bgr[..., 1] * 0.587 + image_bgr[..., 2] * 0.299
    padded = np.pad(gray, 1, mode="reflect")
    gx = sum(w * padded[1 + dy:1 + dy + gray.shape[0], 2:] - w * padded[1 + dy:1 + dy + gray.shape[0], :-2]
             for dy, w in ((-1, 1), (0, 2), (1, 1)))
    gy = sum(w * padded[2:, 1 + dx:1 + dx + gray.shape[1]] - w * padded[:-2, 1 + dx:1 + dx + gray.shape[1]]
             for dx, w in ((-1, 1), (0, 2), (1, 1)))
    inner = mask.copy()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            outside = np.pad(mask, 1, constant_values=False)
            inner &= outside[1 + dy:1 + dy + mask.shape[0], 1 + dx:1 + dx + mask.shape[1]]
    return float(np.hypot(gx, gy)[inner].mean()), float(gray[mask].mean())


def test_fov_scores_equal_definitions_to_float32_rounding(tmp_path):
    import cv2

    from endocal.camera import undistort_maps
    from endocal.scores import FovScores, brightness_score, texture_score

    mask = undistort_maps(CameraModel.load(write_camera(tmp_path / "camera.json", 320, 240)), 96).mask
    scores, scores_of_masked = FovScores(mask), FovScores(mask, zero_outside=True)
    rng = np.random.default_rng(4)
    for sigma in (0.7, 2.0, 6.0):
        image = cv2.GaussianBlur(rng.integers(0, 255, (96, 96, 3), dtype=np.uint8), (0, 0), sigma)
        # Bright texture outside the mask must not count (the rim's edge either).
        ref_unmasked = _reference_scores(image.astype(np.float64), mask)
        assert scores(image) == pytest.approx(ref_unmasked, rel=1e-5)
        image[~mask] = 0
        texture, brightness = scores(image)
        assert scores_of_masked(image) == (texture, brightness)
        ref_texture, ref_brightness = _reference_scores(image.astype(np.float64), mask)
        assert texture == pytest.approx(ref_texture, rel=1e-5)
        assert brightness == pytest.approx(ref_brightness, rel=1e-6)
        assert texture == pytest.approx(texture_score(image, mask), rel=1e-6)
        assert brightness == pytest.approx(brightness_score(image, mask), rel=1e-6)
        # The public functions take a 0/1 mask as well as a boolean one.
        mask01 = mask.astype(np.uint8)
        assert brightness_score(image, mask01) == pytest.approx(brightness, rel=1e-6)
        assert texture_score(image, mask01) == pytest.approx(texture, rel=1e-6)


def test_texture_leaves_out_the_pixels_on_the_image_border():
    """Outside the image is outside the mask: a mask that fills the image scores as no mask (its 1-px border
    cropped), and a disc cut by the image's edge does not score its pixels on that edge."""
    import cv2

    from endocal.scores import FovScores, texture_score

    rng = np.random.default_rng(5)
    image = cv2.GaussianBlur(rng.integers(0, 255, (64, 64, 3), dtype=np.uint8), (0, 0), 1.0)
    full = np.ones((64, 64), bool)
    assert texture_score(image, full) == pytest.approx(texture_score(image), rel=1e-6)
    yy, xx = np.mgrid[:64, :64]
    cut = np.hypot(xx - 31.5, yy - 31.5) < 36  # a disc cut by all four edges
    assert cut[0].any() and cut[:, -1].any()
    assert texture_score(image, cut) == pytest.approx(_reference_scores(image.astype(np.float64), cut)[0], rel=1e-5)
    assert FovScores(cut)(image)[0] == pytest.approx(texture_score(image, cut), rel=1e-5)


def test_stored_scores_equal_scores_of_stored_images(built):
    from endocal.scores import brightness_score, texture_score

    out, _, _ = built
    for shard in sorted((out / "shards").rglob("*.h5"))[:2]:
        seq = read_shard(shard)
        for i in (0, len(seq) // 2, len(seq) - 1):
            bgr = seq.images[i][..., ::-1]
            assert seq.texture[i] == pytest.approx(texture_score(bgr, seq.mask), rel=1e-6)
            assert seq.brightness[i] == pytest.approx(brightness_score(bgr, seq.mask), rel=1e-6)


def test_manifest_pinhole_K_projects_like_the_lens_and_the_truth(built, tmp_path):
    """With plain json + h5py: a point known in the tracker frame, projected with manifest ``camera_undistorted.K``
    and a shard's anchored pose, lands on the undistorted pixel whose source pixel (the undistortion model) is where
    the true camera and true pose put it in the raw frame; ``T_tracker_anchor`` takes the poses to the tracker."""
    out, _, truth = built
    doc = json.loads((out / "manifest.json").read_text())
    undist = doc["camera_undistorted"]
    K = np.asarray(undist["K"])
    assert undist["model"] == "pinhole" and undist["image_size"] == [64, 64] and not any(undist["dist"])
    raw_camera = CameraModel.load(out.parent / "session" / "camera.json")  # distorted (k1 = -0.1)
    item = next(i for i in doc["shards"] if i["sequence"] == "S01_L_pre")  # the sequence with a dropout
    with h5py.File(out / item["path"], "r") as f:
        pose, valid = f["pose"][()], f["valid"][()]
        T_tracker_anchor = np.asarray(f.attrs["T_tracker_anchor"]).reshape(4, 4)
    t = truth["S01_L_pre"]
    np.testing.assert_allclose(T_tracker_anchor @ pose[valid], t["T_tracker_camera"][valid], atol=0.01)
    p_tracker = T_tracker_anchor @ np.array([1.5, -2.0, 60.0, 1.0])  # 60 mm ahead of the anchor camera
    checked = 0
    for i in np.flatnonzero(valid):
        p_cam = np.linalg.inv(pose[i]) @ np.linalg.inv(T_tracker_anchor) @ p_tracker
        uv = (K @ p_cam[:3])[:2] / p_cam[2]
        if not np.all((uv > 0) & (uv < 63)):
            continue
        raw_true = raw_camera.project(np.linalg.solve(t["T_tracker_camera"][i], p_tracker)[:3])
        ray = np.array([(uv[0] - K[0, 2]) / K[0, 0], (uv[1] - K[1, 2]) / K[1, 1], 1.0])
        np.testing.assert_allclose(raw_camera.project(ray), raw_true, atol=0.02)
        checked += 1
    assert checked > 20


def test_colmap_export_in_the_tracker_frame_matches_the_truth(built, tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    from endotrain.eval.export import export_colmap

    out, _, truth = built
    export_colmap(out, "S01_L_pre", tmp_path / "colmap", frame="tracker", unit="m")
    rec = pycolmap.Reconstruction(tmp_path / "colmap" / "sparse" / "0")
    t = truth["S01_L_pre"]
    assert len(rec.images) == int(t["tracked"].sum())
    for image in rec.images.values():
        T_camera_tracker = image.cam_from_world().matrix()
        expected = np.linalg.inv(t["T_tracker_camera"][int(Path(image.name).stem)])
        assert np.rad2deg(g.geodesic_angle(T_camera_tracker[:3, :3], expected[:3, :3])) < 0.01
        np.testing.assert_allclose(T_camera_tracker[:3, 3] * 1000.0, expected[:3, 3], atol=0.01)


def test_realism_table_of_each_split_is_that_of_its_shards(built):
    from endocal.dataset.info import dataset_realism
    from endocal.realism import realism_figures

    out, _, _ = built
    figures = dataset_realism(out)
    manifest = json.loads((out / "manifest.json").read_text())
    paths = {item["sequence"]: out / item["path"] for item in manifest["shards"]}
    assert set(figures) == {name for name, seqs in manifest["splits"].items() if seqs}
    for split, fig in figures.items():
        shards = [read_shard(paths[seq]) for seq in manifest["splits"][split]]
        assert fig == realism_figures([s.images for s in shards], shards[0].mask)
        assert fig.frames == sum(len(s) for s in shards)
        assert fig.pairs == sum(max(len(s) - 4, 0) for s in shards)


def test_contact_sheet_is_replaced_with_force(built, tmp_path):
    from typer.testing import CliRunner

    from cli.main import app

    out, _, _ = built
    sheet = tmp_path / "sheet.jpg"
    sheet.write_bytes(b"mine")
    result = CliRunner().invoke(app, ["dataset", "info", str(out), "--no-realism", "--contact-sheet", str(sheet),
                                      "--force"])
    assert result.exit_code == 0, result.output
    assert cv2_image_shape(sheet)[1] == 6 * 64 and not list(tmp_path.glob(".*part*"))


def test_why_a_sequence_has_no_clock_estimate_is_reported(built, tmp_path, monkeypatch):
    """A sequence whose video gave no offset (its search ended at its edge: clocks far off, or a video that cannot
    tell; too few pairs) was reported as if the check were off: '-' in the table, null in the manifest."""
    import endocal.clock
    from cli.dataset import _clock_cell
    from endocal.clock import AT_EDGE, FEW_PAIRS, ClockUnmeasured

    out, first, _ = built
    session = out.parent / "session"
    edge_on = first.sequences[0].sequence
    monkeypatch.setattr(endocal.clock, "check_sequence_clock",
                        lambda path, *_: ClockUnmeasured(AT_EDGE if Path(path).stem == edge_on else FEW_PAIRS))
    result = build_dataset(session / "session.toml", session / "camera.json", session / "handeye.json",
                           tmp_path / "ds", BuildConfig(size=64, horizon=4, smooth_s=0.0))
    # No warning: on the demo's correct clocks a search that ends at its edge is a video that cannot tell.
    assert not result.warnings
    shards = {s["sequence"]: s for s in json.loads((tmp_path / "ds" / "manifest.json").read_text())["shards"]}
    assert {k: v["clock_check"] for k, v in shards.items()} == {
        s.sequence: {"reason": AT_EDGE if s.sequence == edge_on else FEW_PAIRS, "version": endocal.clock.CHECK_VERSION}
        for s in result.sequences}
    assert [_clock_cell(s.clock) for s in result.sequences[:1]] == [AT_EDGE] and _clock_cell(None) == "off"


def test_a_rerun_checks_the_clocks_of_the_shards_it_rebuilds_only(tmp_path, monkeypatch):
    """A rerun that kept every shard checked every sequence's clock again (33 s of a 44 s no-op rerun of 3 x 10
    minutes); it reuses a kept shard's check from the manifest, and checks a rebuilt one."""
    import endocal.clock
    from endocal.clock import ClockEstimate, ClockUnmeasured

    session, _ = make_session(tmp_path / "s")
    out = tmp_path / "dataset"
    args = (session, tmp_path / "s" / "camera.json", tmp_path / "s" / "handeye.json", out)
    checked = []

    def clock(path, *_):
        checked.append(Path(path).stem)
        return ClockUnmeasured("still") if Path(path).stem == "S01_L_pre" else ClockEstimate(0.0125, 0.004, 55, 0.7)

    monkeypatch.setattr(endocal.clock, "check_sequence_clock", clock)
    build_dataset(*args, BuildConfig(size=32, horizon=2))
    first = {s["sequence"]: s["clock_check"] for s in load_manifest(out)["shards"]}
    assert len(checked) == 4 and first["S01_L_pre"] == {"reason": "still", "version": endocal.clock.CHECK_VERSION}
    checked.clear()
    result = build_dataset(*args, BuildConfig(size=32, horizon=2))
    assert checked == [] and {s.status for s in result.sequences} == {"kept"}
    assert {s["sequence"]: s["clock_check"] for s in load_manifest(out)["shards"]} == first
    assert result.sequences[1].clock == ClockEstimate(0.0125, 0.004, 55, 0.7)
    log = tmp_path / "s" / "S01_R_post_tracker.csv"
    log.write_text(log.read_text() + "\n")
    build_dataset(*args, BuildConfig(size=32, horizon=2))
    assert checked == ["S01_R_post"]
    # A check made by another version of it (its results changed since) is made again.
    checked.clear()
    monkeypatch.setattr(endocal.clock, "CHECK_VERSION", endocal.clock.CHECK_VERSION + 1)
    build_dataset(*args, BuildConfig(size=32, horizon=2))
    assert len(checked) == 4 and "S01_R_post" in checked
