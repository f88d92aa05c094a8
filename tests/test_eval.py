"""``endo eval`` end to end on a rendered dataset with exact truth: oracle and noisy-oracle policies, sanity rows,
external trajectories, rollout, the SfM baseline, the report files and the CLI's handling of bad input."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from endocal.dataset.contract import load_manifest, window_starts
from endocal.dataset.shard import read_shard
from endocal.errors import EndoError
from endocal.export.trajectory import write_tum
from endocal.geometry import Sim3, matrix_to_pose6d, rotvec_to_matrix, steps_from_poses
from endotrain.eval.evaluate import EvalConfig, evaluate, split_shards
from endotrain.eval.report import report_summary as summarize
from endotrain.eval.report import table1_rows, write_report

_spec = importlib.util.spec_from_file_location("eval_synth", Path(__file__).parent / "data" / "eval_synth" / "synth.py")
synth = importlib.util.module_from_spec(_spec)
sys.modules["eval_synth"] = synth
_spec.loader.exec_module(synth)


class Oracle:
    """Follows the policy protocol and returns the TRUE step actions (looked up by the source image)."""

    def __init__(self, dataset: Path, horizon: int = 8, offset_mm: np.ndarray | None = None) -> None:
        self.horizon = horizon
        self.offset_mm = np.zeros(3) if offset_mm is None else np.asarray(offset_mm, dtype=float)
        self.calls = 0
        self.lut: dict[bytes, np.ndarray] = {}
        manifest = load_manifest(dataset)
        for path in split_shards(manifest, dataset, "test").values():
            seq = read_shard(path)
            for t in window_starts(seq.valid, horizon):
                self.lut[seq.images[t].tobytes()] = matrix_to_pose6d(steps_from_poses(seq.pose[t:t + horizon + 1]))

    def predict(self, img_t: np.ndarray, img_tk: np.ndarray, state6d: np.ndarray, steps: int = 10,
                seed: int = 0) -> np.ndarray:
        self.calls += 1
        out = np.stack([self.lut[im.tobytes()] for im in img_t]).copy()
        out[:, 0, 3:] += self.offset_mm  # a known error: the chained window end moves by exactly |offset|
        return out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return synth.make_eval_dataset(tmp_path_factory.mktemp("evalds"), frames=60, size=128)


def method(result, name: str):
    return next(m for m in result.methods if m.name == name)


def candidate_count(dataset: Path, k: int = 8) -> int:
    manifest = load_manifest(dataset)
    return sum(len(window_starts(read_shard(p, images=False).valid, k))
               for p in split_shards(manifest, dataset, "test").values())


def test_oracle_scores_zero_error_and_full_coverage(dataset: Path) -> None:
    oracle = Oracle(dataset)
    result = evaluate(dataset, EvalConfig(batch=16), predictors={"Oracle": oracle})
    s = summarize(result)
    m = next(x for x in s["methods"] if x["name"] == "Oracle")
    assert m["trans_mm"]["mean"] < 1e-9 and m["rot_deg"]["mean"] < 1e-9
    assert m["coverage_pct"] == 100.0
    # 60 frames, dropout at 30..32: windows 0..21 and 33..51 per sequence, 2 test sequences.
    assert m["windows"] == candidate_count(dataset) == 2 * (22 + 19)
    assert oracle.calls == 2 * int(np.ceil(41 / 16))  # batched
    assert [x["name"] for x in s["methods"]] == ["Oracle", "Identity (no motion)", "Constant mean motion"]


def test_a_long_sequence_read_a_batch_at_a_time_scores_as_one_read_whole(dataset: Path, monkeypatch) -> None:
    # Sequences above IN_MEMORY_BYTES are read lazily (a 60-minute one is 8.3 GB): the oracle finds each window by
    # its image bytes, so a wrong frame read would be a KeyError, a shifted one a wrong error.
    import endotrain.eval.evaluate as ev

    cfg = EvalConfig(w=5, rollout=True, stride=2)
    whole = evaluate(dataset, cfg, predictors={"Noisy": Oracle(dataset, offset_mm=np.array([0.3, 0.0, 0.4]))})
    monkeypatch.setattr(ev, "IN_MEMORY_BYTES", 0)
    lazy = evaluate(dataset, cfg, predictors={"Noisy": Oracle(dataset, offset_mm=np.array([0.3, 0.0, 0.4]))})
    for a, b in zip(whole.methods, lazy.methods, strict=True):
        wa, wb = a.windows(), b.windows()
        assert wa.keys() == wb.keys() and all(np.array_equal(wa[k], wb[k]) for k in wa)
        assert a.rollout == b.rollout and a.covered == b.covered
    assert np.allclose(method(lazy, "Noisy").windows()["trans_mm"], 0.5)


def test_noisy_oracle_error_is_the_known_offset(dataset: Path) -> None:
    offset = np.array([0.3, 0.0, -0.4])  # |offset| = 0.5 mm
    result = evaluate(dataset, EvalConfig(w=5), predictors={"Noisy": Oracle(dataset, offset_mm=offset)})
    win = method(result, "Noisy").windows()
    np.testing.assert_allclose(win["trans_mm"], 0.5, atol=1e-9)
    np.testing.assert_allclose(win["rot_deg"], 0.0, atol=1e-9)


class PerSequenceOracle(Oracle):
    """The true steps with a known translation error per sequence, and NaN (a diverged prediction) for the windows
    of the given sequences whose start is at least ``nan_from``."""

    def __init__(self, dataset: Path, offset_mm: dict[str, float], nan_from: dict[str, int]) -> None:
        super().__init__(dataset)
        self.where: dict[bytes, tuple[str, int]] = {}
        for seq_id, path in split_shards(load_manifest(dataset), dataset, "test").items():
            seq = read_shard(path)
            for t in window_starts(seq.valid, self.horizon):
                self.where[seq.images[t].tobytes()] = (seq_id, int(t))
        self.offset_by_seq, self.nan_from = offset_mm, nan_from

    def predict(self, img_t: np.ndarray, img_tk: np.ndarray, state6d: np.ndarray, steps: int = 10,
                seed: int = 0) -> np.ndarray:
        out = super().predict(img_t, img_tk, state6d, steps, seed)
        for i, im in enumerate(img_t):
            seq_id, t = self.where[im.tobytes()]
            out[i, 0, 3] += self.offset_by_seq[seq_id]
            if t >= self.nan_from.get(seq_id, 10**9):
                out[i] = np.nan
        return out


def test_table1_averages_the_sequences_means_and_drops_non_finite_windows(dataset: Path) -> None:
    a, b = split_shards(load_manifest(dataset), dataset, "test")
    # a: 0.5 mm on windows 0..21 only (33..51 diverge); b: 1.5 mm on all 41. Pooled: (22 x 0.5 + 41 x 1.5) / 63.
    biased = PerSequenceOracle(dataset, {a: 0.5, b: 1.5}, {a: 33})
    one_sequence = PerSequenceOracle(dataset, {a: 0.5, b: 1.5}, {b: 0})
    result = evaluate(dataset, EvalConfig(), predictors={"Biased": biased, "One": one_sequence})
    s = summarize(result)
    m = next(x for x in s["methods"] if x["name"] == "Biased")
    assert m["per_sequence"][a]["windows"] == 22 and m["per_sequence"][b]["windows"] == 41
    assert m["trans_mm"] == pytest.approx({"mean": 1.0, "std": 0.5, "n": 2})  # the paper's "All": sequences weigh alike
    assert m["windows_trans_mm"]["mean"] == pytest.approx((22 * 0.5 + 41 * 1.5) / 63)
    # The diverged windows are no estimate: only frames 0..29 of a's 57 tracked frames are covered, all of b's.
    assert m["per_sequence"][a]["coverage_pct"] == pytest.approx(100 * 30 / 57)
    assert m["per_sequence"][b]["coverage_pct"] == 100.0
    assert any(f"{a}: 19 windows predicted non-finite" in n for n in m["notes"])
    one = next(x for x in s["methods"] if x["name"] == "One")
    assert one["trans_mm"] == pytest.approx({"mean": 0.5, "std": 0.0, "n": 1})
    cols, rows = table1_rows(s)
    assert dict(zip(cols, next(r for r in rows if r[0] == "One"), strict=True))["Sequences"] == "1 of 2"


def test_a_shorter_window_covers_every_predicted_frame(dataset: Path) -> None:
    result = evaluate(dataset, EvalConfig(w=4), predictors={"Oracle": Oracle(dataset)})
    assert method(result, "Oracle").coverage_pct() == 100.0  # each window estimates its k = 8 frames, w = 4 or not


def test_sanity_rows_score_the_true_motion(dataset: Path) -> None:
    result = evaluate(dataset, EvalConfig(stride=4))
    ident = method(result, "Identity (no motion)").windows()
    manifest = load_manifest(dataset)
    paths = split_shards(manifest, dataset, "test")
    expected = []
    for seq_id in result.sequences:
        pose = read_shard(paths[seq_id], images=False).pose
        starts = ident["start"][ident["sequence"] == seq_id]
        expected.append(np.linalg.norm((np.linalg.inv(pose[starts]) @ pose[starts + 8])[:, :3, 3], axis=1))
    # Predicting no motion, the translation error is the true translation over the window.
    np.testing.assert_allclose(ident["trans_mm"], np.concatenate(expected), atol=1e-9)
    assert np.all(ident["start"] % 4 == 0)
    const = method(result, "Constant mean motion").windows()
    assert const["trans_mm"].mean() < ident["trans_mm"].mean()


def test_a_longer_horizon_than_the_datasets_is_scored_on_the_same_windows(dataset: Path) -> None:
    # A checkpoint with k = 12 on a dataset built for k = 8 reads I_{t+12}: the candidates reach that far for every
    # method, so all are scored on the same windows.
    result = evaluate(dataset, EvalConfig(), predictors={"Long": Oracle(dataset, horizon=12)})
    starts = {m.name: np.concatenate(m.start) for m in result.methods}
    assert len(starts) == 3 and len(starts["Long"]) > 0
    assert all(np.array_equal(s, starts["Long"]) for s in starts.values())
    assert method(result, "Long").windows()["trans_mm"].max() < 1e-9
    # A k = 8 checkpoint beside it keeps the coverage it has alone: the candidates stop 12 frames before each run's
    # end, but it still predicts the frames up to the end (it lost 14 % of them to the other checkpoint's k).
    alone = evaluate(dataset, EvalConfig(), predictors={"Short": Oracle(dataset)})
    beside = evaluate(dataset, EvalConfig(), predictors={"Short": Oracle(dataset),
                                                         "Long": Oracle(dataset, horizon=12)})
    assert method(alone, "Short").coverage_pct() == pytest.approx(100.0)
    assert method(beside, "Short").coverage_pct() == pytest.approx(100.0)
    assert len(method(beside, "Short").windows()["start"]) < len(method(alone, "Short").windows()["start"])


def test_short_horizon_checkpoint_is_skipped_and_a_missing_one_refused(dataset: Path, tmp_path: Path) -> None:
    result = evaluate(dataset, EvalConfig(), predictors={"Short": Oracle(dataset, horizon=4)})
    assert [m.name for m in result.methods] == ["Identity (no motion)", "Constant mean motion"]
    assert any("horizon k=4 is shorter than the window w=8" in n for n in result.notes)
    # A mistyped --policy path must not give a report without the policy (issue 14, item 13).
    with pytest.raises(EndoError, match="missing.pt does not exist"):
        evaluate(dataset, EvalConfig(), policies=[tmp_path / "missing.pt"])
    # Nor may a file that is no checkpoint (it was skipped with a note, exit 0).
    (tmp_path / "camera.json").write_text("{}")
    with pytest.raises(EndoError, match="camera.json is not a readable endo checkpoint"):
        evaluate(dataset, EvalConfig(), policies=[tmp_path / "camera.json"])


def test_rollout_of_the_oracle_has_no_drift(dataset: Path) -> None:
    result = evaluate(dataset, EvalConfig(rollout=True), predictors={"Oracle": Oracle(dataset),
                                                                     "Noisy": Oracle(dataset, offset_mm=[0.2, 0, 0])})
    for seq, stats in method(result, "Oracle").rollout.items():
        assert stats["ate_se3_mm"] < 1e-9 and stats["drift_per_100mm"] < 1e-9, seq
    noisy = method(result, "Noisy").rollout
    assert all(s["drift_per_100mm"] > 1.0 for s in noisy.values())
    conf = summarize(result)["methods"][1]["confidence"]
    # The report's rank correlation is scipy's over the windows' pooled disagreements and errors.
    from scipy.stats import spearmanr

    dis, err = (np.concatenate([c[i] for c in method(result, "Noisy").confidence.values()]) for i in (0, 1))
    keep = np.isfinite(dis) & np.isfinite(err)
    assert conf["frames"] == np.count_nonzero(keep) > 50
    assert conf["spearman_disagreement_vs_error"] == pytest.approx(spearmanr(dis[keep], err[keep])[0], abs=1e-9)


class Diverging(Oracle):
    """The oracle, but its prediction for the window at frame 8 of each sequence is NaN (a diverged sample)."""

    def __init__(self, dataset: Path) -> None:
        super().__init__(dataset)
        self.start: dict[bytes, int] = {}
        for path in split_shards(load_manifest(dataset), dataset, "test").values():
            seq = read_shard(path)
            self.start |= {seq.images[t].tobytes(): t for t in range(len(seq))}

    def predict(self, img_t: np.ndarray, img_tk: np.ndarray, state6d: np.ndarray, steps: int = 10,
                seed: int = 0) -> np.ndarray:
        out = super().predict(img_t, img_tk, state6d, steps, seed)
        out[[self.start[im.tobytes()] == 8 for im in img_t]] = np.nan
        return out


def test_a_diverged_prediction_ends_its_rollout_run_with_a_note(dataset: Path) -> None:
    # It crashed the whole evaluation (the next state was NaN).
    result = evaluate(dataset, EvalConfig(rollout=True), predictors={"Diverging": Diverging(dataset)})
    m = method(result, "Diverging")
    assert sum("the rollout predicted non-finite motion" in n for n in m.notes) == len(result.sequences)
    for seq_id, rolled in m.rollout_trajectory.items():
        assert np.isfinite(rolled[:9]).all() and np.isnan(rolled[9:17]).all(), seq_id
        assert m.rollout[seq_id]["ate_se3_mm"] < 1e-9


def test_external_trajectories_aligned_scored_and_checked(dataset: Path, tmp_path: Path) -> None:
    manifest = load_manifest(dataset)
    paths = split_shards(manifest, dataset, "test")
    seq_id = next(iter(paths))
    seq = read_shard(paths[seq_id], images=False)
    sim = Sim3(0.37, rotvec_to_matrix(np.array([0.3, -0.2, 1.0])), np.array([5.0, -2.0, 30.0]))
    keep = seq.valid.copy()
    keep[40:44] = False  # unregistered frames: windows crossing them are not scored
    folder = tmp_path / "other_slam"
    write_tum(folder / f"{seq_id}.txt", seq.time[keep], sim.apply_poses(seq.pose[keep]), unit="m")
    write_tum(folder / "S99_unknown.txt", seq.time[keep], sim.apply_poses(seq.pose[keep]), unit="m")
    line = seq.pose[keep].copy()
    line[:, :3, 3] = np.arange(keep.sum())[:, None] * np.array([1.0, 2.0, 3.0])
    other = [s for s in paths if s != seq_id][0]
    other_seq = read_shard(paths[other], images=False)
    write_tum(folder / f"{other}.txt", other_seq.time[keep], line, unit="m")
    result = evaluate(dataset, EvalConfig(), trajectories=[folder])
    m = method(result, "other_slam")
    win = m.windows()
    assert win["trans_mm"].max() < 1e-6 and win["rot_deg"].max() < 1e-6
    assert m.scale[seq_id] == pytest.approx(1 / 0.37, rel=1e-9)
    starts = win["start"][win["sequence"] == seq_id]
    assert not np.any((starts <= 43) & (starts + 8 >= 40))
    assert m.covered[seq_id] == (int(keep.sum()), int(seq.valid.sum()))
    assert m.covered[other][0] == 0
    assert any("S99_unknown" in n and "not in the dataset" in n for n in m.notes)
    assert any("collinear" in n for n in m.notes)
    # The report carries the SHA-256 of each trajectory file it scored, and of no other.
    inputs = summarize(result)["inputs"]
    tum = inputs[f"trajectory other_slam/{seq_id}/{seq_id}.txt"]
    assert tum["sha256"] == hashlib.sha256((folder / f"{seq_id}.txt").read_bytes()).hexdigest()
    assert not any("S99_unknown" in name for name in inputs)


def test_two_trajectory_folders_of_one_name_are_two_methods(dataset: Path, tmp_path: Path) -> None:
    paths = split_shards(load_manifest(dataset), dataset, "test")
    seq_id = next(iter(paths))
    seq = read_shard(paths[seq_id], images=False)
    # runs/a/traj holds the truth, runs/b/traj a trajectory 5 mm off along x at every other frame.
    wobble = seq.pose.copy()
    wobble[::2, 0, 3] += 5.0
    for run, poses in (("a", seq.pose), ("b", wobble)):
        write_tum(tmp_path / run / "traj" / f"{seq_id}.txt", seq.time[seq.valid], poses[seq.valid], unit="m")
    result = evaluate(dataset, EvalConfig(), trajectories=[tmp_path / "a" / "traj", tmp_path / "b" / "traj"])
    a, b = method(result, "traj"), method(result, "b/traj")
    assert (a.key, b.key) == ("traj-traj", "traj-b-traj")
    assert a.windows()["trans_mm"].max() < 1e-6 < b.windows()["trans_mm"].mean()
    # Each folder's file is recorded as an input, not only the last one's.
    inputs = summarize(result)["inputs"]
    assert {f"trajectory traj/{seq_id}/{seq_id}.txt", f"trajectory b/traj/{seq_id}/{seq_id}.txt"} <= set(inputs)
    with pytest.raises(EndoError, match="given twice"):
        evaluate(dataset, EvalConfig(), trajectories=[tmp_path / "a" / "traj", tmp_path / "a" / "traj"])


@pytest.mark.parametrize("coverage, note", [(100.0, ""), (99.96, ""), (99.6, " (99.6 % covered)"),
                                            (62.4, " (62 % covered)"), (0.4, " (0.4 % covered)"),
                                            (0.01, " (<0.1 % covered)"), (0.0, " (0 % covered)")])
def test_table2_coverage_note_never_rounds_to_full_or_empty(coverage: float, note: str) -> None:
    from endotrain.eval.report import _with_coverage

    assert _with_coverage("1.00 ± 0.10", coverage) == "1.00 ± 0.10" + note


def test_missing_pycolmap_is_one_note(dataset: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import endotrain.eval.baselines.sfm as sfm

    monkeypatch.setattr(sfm, "pycolmap_missing", lambda: sfm.MISSING_NOTE)
    result = evaluate(dataset, EvalConfig(), baselines=["sfm-sift"])
    assert sfm.MISSING_NOTE in result.notes
    assert len(result.methods) == 2


def test_report_files(dataset: Path, tmp_path: Path) -> None:
    result = evaluate(dataset, EvalConfig(), predictors={"Oracle": Oracle(dataset)})
    out = tmp_path / "report"
    write_report(result, out)
    names = {p.name for p in out.iterdir()}
    for f in ("report.json", "table1.md", "table1.csv", "table1.tex", "table2.md", "table2.csv", "table2.tex",
              "windows.csv", "errors_by_method.png", "errors_by_bin.png"):
        assert f in names
    assert any(n.startswith("trajectory_") for n in names)
    doc = json.loads((out / "report.json").read_text())
    assert doc["schema"] == "endo.eval" and doc["w"] == 8
    manifest = dataset / "manifest.json"
    assert doc["inputs"]["manifest"]["sha256"] == hashlib.sha256(manifest.read_bytes()).hexdigest()
    tex = (out / "table1.tex").read_text()
    assert "\\toprule" in tex and "\\bottomrule" in tex and "$\\pm$" in tex
    rows = (out / "windows.csv").read_text().splitlines()
    assert len(rows) == 1 + 3 * candidate_count(dataset)
    t2 = (out / "table2.md").read_text()
    assert "Texture low" in t2 and "Oracle" in t2
    with pytest.raises(Exception, match="--force"):
        write_report(result, out)
    # The demo's rows read Table 1's figures, which a version 1 report (windows pooled) does not hold.
    from endotrain.eval.truth import report_vs_baselines

    assert report_vs_baselines(out)[1]["mean_motion_trans_mm"] == pytest.approx(
        next(m for m in doc["methods"] if m["id"] == "mean-motion")["trans_mm"]["mean"])
    (out / "report.json").write_text(json.dumps({**doc, "schema_version": 1}))
    with pytest.raises(EndoError, match="version 1 report, whose figures pool the windows"):
        report_vs_baselines(out)


def test_cli_eval(dataset: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from cli.main import app

    runner = CliRunner()
    out = tmp_path / "rep"
    manifest = load_manifest(dataset)
    challenge = manifest["splits"]["test"][0]
    # An unreadable checkpoint is refused before any work (it was a note, and a report without it read complete).
    (tmp_path / "nope.pt").write_bytes(b"not a checkpoint")
    args = ["eval", str(dataset), "--out", str(out), "--stride", "2", "--challenge", challenge]
    res = runner.invoke(app, [*args, "--policy", str(tmp_path / "nope.pt")])
    assert res.exit_code == 2 and "nope.pt is not a readable endo checkpoint" in res.output, res.output
    assert not out.exists()
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "Window RPE" in res.output and "Per sequence" in res.output
    header_row = (out / "table1.md").read_text().splitlines()[0]
    assert f"Challenge {challenge}" in header_row and "Other 1" in header_row
    doc = json.loads((out / "report.json").read_text())
    assert doc["config"]["policies"] == [] and "sha256" in doc["inputs"]["manifest"]
    ident = doc["methods"][0]["breakdown"]
    assert ident["challenge"]["sequences"] == [challenge] and ident["others"]["windows"] > 0
    res = runner.invoke(app, args)
    assert res.exit_code == 2 and "--force" in res.output
    (out / "stale.png").write_bytes(b"a plot of an earlier run")
    assert runner.invoke(app, args + ["--force"]).exit_code == 0
    assert not (out / "stale.png").exists()  # --force replaces the whole report: nothing of the old one is left
    # A folder that holds a user's files but no report is refused too, and kept as it was.
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "table1.md").write_text("my notes")
    res = runner.invoke(app, ["eval", str(dataset), "--out", str(mine)])
    assert res.exit_code == 2 and "not empty" in res.output and (mine / "table1.md").read_text() == "my notes"
    res = runner.invoke(app, ["eval", str(dataset), "--out", str(mine), "--force"])  # --force is not "delete anything"
    assert res.exit_code == 2 and "no report.json" in res.output and (mine / "table1.md").read_text() == "my notes"
    res = runner.invoke(app, ["eval", str(dataset), "--out", str(tmp_path / "r2"), "--split", "nosuch"])
    assert res.exit_code == 2 and "no split 'nosuch'" in res.output
    res = runner.invoke(app, ["eval", str(dataset), "--out", str(tmp_path / "r3"), "--challenge", "S77"])
    assert res.exit_code == 2 and "--challenge 'S77'" in res.output
    res = runner.invoke(app, ["eval", str(dataset), "--out", str(tmp_path / "r4"), "--baseline", "orb-slam"])
    assert res.exit_code == 2 and "unknown baseline 'orb-slam'" in res.output
    res = runner.invoke(app, ["eval", str(dataset), "--out", str(tmp_path / "r5"), "--sfm-threads", "0"])
    assert res.exit_code == 2 and "--sfm-threads 0 must be -1 (every core) or >= 1" in res.output
    assert not (tmp_path / "r5").exists()
    res = runner.invoke(app, ["eval", str(dataset), "--out", str(tmp_path / "r6"), "--symmetries", "yes"])
    assert res.exit_code == 2 and "--symmetries 'yes' is not one of auto, on, off" in res.output
    assert not (tmp_path / "r6").exists()


def test_cli_eval_that_fails_midway_keeps_the_old_report(dataset: Path, tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """The report is written into a hidden folder beside --out, which replaces --out only when it is complete."""
    from typer.testing import CliRunner

    import endotrain.eval.report as report
    from cli.main import app

    out = tmp_path / "rep"
    args = ["eval", str(dataset), "--out", str(out), "--stride", "4"]
    assert CliRunner().invoke(app, args).exit_code == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}

    def broken(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(report, "write_eval_plots", broken)
    res = CliRunner().invoke(app, [*args[:-1], "2", "--force"])  # another stride: other tables, had they been written
    assert res.exit_code != 0
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    assert [p.name for p in tmp_path.iterdir()] == ["rep"]  # no half-written folder beside it


def test_eval_pictures_shade_the_unregistered_frames(dataset: Path, tmp_path: Path) -> None:
    from endotrain.eval.metrics import runs
    from endotrain.eval.plots import registered, tracked, write_eval_plots

    seq_id, path = next(iter(split_shards(load_manifest(dataset), dataset, "test").items()))
    seq = read_shard(path, images=False)
    keep = seq.valid.copy()
    keep[40:44] = False
    folder = tmp_path / "slam"
    write_tum(folder / f"{seq_id}.txt", seq.time[keep], seq.pose[keep], unit="m")
    result = evaluate(dataset, EvalConfig(), trajectories=[folder])
    slam = next(m for m in result.methods if m.name == "slam")
    ok = tracked(result, seq_id)
    assert np.array_equal(ok, seq.valid)
    assert runs(ok & ~registered(slam, seq_id, len(ok))) == [(40, 44)]  # the shaded stretch
    assert runs(~ok) == runs(~seq.valid)
    paths = write_eval_plots(result, tmp_path, seq_id)
    assert [p.name for p in paths] == ["errors_over_time.png", "errors_vs_scores.png", "tracker_validity.png",
                                       f"trajectory3d_{seq_id}.png"]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in paths)


@pytest.mark.slow
def test_sfm_baseline_loses_track_in_low_texture(dataset: Path, tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("pycolmap")
    import endotrain.eval.sfm_jobs as sfm_jobs

    runners = []
    start_runner = sfm_jobs.SfMRunner.__init__
    monkeypatch.setattr(sfm_jobs.SfMRunner, "__init__", lambda self, *a: start_runner(self, *a) or runners.append(self))
    monkeypatch.setattr(sfm_jobs, "usable_cores", lambda: 2)
    result = evaluate(dataset, EvalConfig(), baselines=["sfm-sift"], workdir=tmp_path)
    assert runners[-1].parallel  # two sequences, two cores: each ran in its own worker process
    s = summarize(result)
    sfm = next(m for m in s["methods"] if m["name"] == "SfM (SIFT)")
    crossing = result.sequences[0]  # the sequence that flies over the textureless stretch
    assert sfm["per_sequence"][crossing]["coverage_pct"] < 90.0
    assert sfm["coverage_pct"] < 100.0
    assert all(ps["runtime_s"] > 0 for ps in sfm["per_sequence"].values())
    low, high = sfm["bins"]["texture"]["trans_mm"]["low"], sfm["bins"]["texture"]["trans_mm"]["high"]
    assert low["n"] < high["n"]  # low-texture windows are the ones it cannot register
    # Table 2 says how much of each bin it covered: its windows in the bin over the split's windows in the bin.
    policy_free = next(m for m in s["methods"] if m["name"] == "Identity (no motion)")
    coverage = sfm["bins"]["texture"]["coverage_pct"]
    for label in ("low", "high"):
        total = policy_free["bins"]["texture"]["trans_mm"][label]["n"]
        assert policy_free["bins"]["texture"]["coverage_pct"][label] == pytest.approx(100.0)
        assert coverage[label] == pytest.approx(100.0 * sfm["bins"]["texture"]["trans_mm"][label]["n"] / total)
    assert coverage["low"] < coverage["high"]
    assert sfm["trans_mm"]["mean"] < 0.5  # where it does register, the rendered views are reconstructed well
    assert (tmp_path / "sfm" / crossing / "models" / "0" / "images.bin").is_file()
    # The work folder keeps the gated models only, and every image they register sees at least 15 points.
    import pycolmap

    for seq_dir in (tmp_path / "sfm").iterdir():
        assert sorted(p.name for p in seq_dir.iterdir()) == ["models"]
        for model in (seq_dir / "models").iterdir():
            rec = pycolmap.Reconstruction(str(model))
            assert min(rec.images[i].num_points3D for i in rec.reg_image_ids()) >= 15
    # This dataset has no session to go back to: SfM says it ran on the shard frames instead of the source video.
    assert all(ps["input"] == "shard frames, 128 px" for ps in sfm["per_sequence"].values())
    assert any("SfM ran on the shard frames" in n for n in sfm["notes"])
    # On its default single thread COLMAP reconstructs the same trajectories again, and the same whether the
    # sequences ran side by side in worker processes (above) or one after the other in this process (here).
    run_here, started = sfm_jobs.run_sequence, []
    monkeypatch.setattr(sfm_jobs, "usable_cores", lambda: 1)
    monkeypatch.setattr(sfm_jobs, "run_sequence", lambda *a: started.append(a[2]) or run_here(*a))
    again = method(evaluate(dataset, EvalConfig(), baselines=["sfm-sift"], workdir=tmp_path / "again"), "SfM (SIFT)")
    assert started == list(result.sequences) and not runners[-1].parallel
    first = method(result, "SfM (SIFT)")
    for key in ("trans_mm", "rot_deg", "start"):
        assert np.array_equal(again.windows()[key], first.windows()[key])


def test_sfm_workers_report_a_bad_shard_and_a_broken_pool_reruns_here(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """Real worker processes (no pycolmap needed): a shard that cannot be read comes back as that sequence's error,
    not as a dead worker; when the pool breaks, the sequences it lost run again in this process and say so."""
    from concurrent.futures import Future
    from concurrent.futures.process import BrokenProcessPool

    import endotrain.eval.sfm_jobs as sfm_jobs

    monkeypatch.setattr(sfm_jobs, "usable_cores", lambda: 2)
    shards = {"A": tmp_path / "A.h5", "B": tmp_path / "B.h5"}
    with sfm_jobs.SfMRunner({}, tmp_path, shards, np.eye(3), EvalConfig(), None) as runner:
        assert runner.parallel
        runs = {seq_id: runner.run(seq_id, None) for seq_id in shards}
    for seq_id, run in runs.items():
        assert run.result is None and run.error.startswith("EndoError") and str(shards[seq_id]) in run.error

    broken: Future = Future()
    broken.set_exception(BrokenProcessPool("a child process terminated abruptly"))
    runner.futures["A"] = broken
    monkeypatch.setattr(sfm_jobs, "run_sequence", lambda *a: sfm_jobs.SfMRun("shard frames", None, error="rerun"))
    again = runner.run("A", None)
    assert again.error == "rerun" and "ran again in the main process" in again.notes[0]


def test_a_setting_error_crosses_a_process_boundary_intact() -> None:
    """What a worker raises reaches the evaluating process by pickle: a SettingError must rebuild from it."""
    import pickle

    from endocal.errors import SettingError

    err = pickle.loads(pickle.dumps(SettingError("sfm_size", "SfM image size", 16, "is below 32 px")))
    assert isinstance(err, SettingError) and str(err) == "SfM image size 16 is below 32 px"
    assert (err.setting, err.what, err.value, err.problem) == ("sfm_size", "SfM image size", 16, "is below 32 px")


def test_sfm_workers_stop_at_once_when_the_evaluation_fails(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Leaving the runner on an error terminates the reconstructions still running instead of waiting for them."""
    import _slow_job

    import endotrain.eval.sfm_jobs as sfm_jobs

    monkeypatch.setattr(sfm_jobs, "usable_cores", lambda: 2)
    monkeypatch.setattr(sfm_jobs, "run_sequence", _slow_job.slow_sfm_run)  # a worker sleeps a minute, then says so
    shards = {"A": tmp_path / "A.h5", "B": tmp_path / "B.h5"}
    with pytest.raises(RuntimeError, match="policy failed"):
        with sfm_jobs.SfMRunner({}, tmp_path, shards, np.eye(3), EvalConfig(), tmp_path) as runner:
            while len(runner.pool._processes) < 2 or not all(p.pid for p in runner.pool._processes.values()):
                time.sleep(0.05)
            processes = list(runner.pool._processes.values())
            raise RuntimeError("policy failed")
    assert all(not p.is_alive() for p in processes)
    assert not list(tmp_path.glob("*.finished"))  # neither job was waited for


def test_real_policy_checkpoints_through_policy_load(dataset: Path, tmp_path: Path) -> None:
    """A randomly initialised tiny policy saved as a checkpoint is loaded and scored; a k=4 one and a corrupt file
    are reported and skipped while the other methods still run."""
    pytest.importorskip("torch")
    from endotrain.checkpoint import save_checkpoint
    from endotrain.config import preset
    from endotrain.data import Normaliser
    from endotrain.model import MotionPolicyNet

    stats = load_manifest(dataset)["stats"]
    paths = []
    for k in (8, 4):
        cfg = preset("tiny")
        cfg.model.horizon = k
        net = MotionPolicyNet(cfg.model)
        paths.append(save_checkpoint(tmp_path / f"k{k}.pt", {"config": cfg.to_dict(), "model": net.state_dict(),
                                                             "normaliser": Normaliser(stats).to_dict()}))
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(EndoError, match="bad.pt is not a readable endo checkpoint"):
        evaluate(dataset, EvalConfig(stride=8, steps=2), policies=[*paths, tmp_path / "bad.pt"])
    result = evaluate(dataset, EvalConfig(stride=8, steps=2), policies=paths)
    names = [m.name for m in result.methods]
    assert names == ["Policy (k8)", "Identity (no motion)", "Constant mean motion"]
    pol = method(result, "Policy (k8)").windows()
    assert len(pol["start"]) > 0 and np.all(np.isfinite(pol["trans_mm"]))
    assert any("horizon k=4" in n for n in result.notes)


def test_eval_batch_counts_windows_per_network_pass(dataset: Path, tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """``--batch`` windows go through the network in one pass, with their mapped copies when the policy averages
    its rolls and mirrorings (the policy's own 256-row default used to split 40 windows of 8 maps in two)."""
    pytest.importorskip("torch")
    from endotrain.checkpoint import save_checkpoint
    from endotrain.config import preset
    from endotrain.data import Normaliser
    from endotrain.model import MotionPolicyNet
    from endotrain.policy import Policy

    cfg = preset("tiny")
    path = save_checkpoint(tmp_path / "tiny.pt", {"config": cfg.to_dict(), "model": MotionPolicyNet(cfg.model)
                                                  .state_dict(), "normaliser": Normaliser(
                                                      load_manifest(dataset)["stats"]).to_dict()})
    rows: list[int] = []
    sample = Policy.sample_normalised

    def counted(self, img_t, *args, **kwargs):
        rows.append(len(img_t))
        return sample(self, img_t, *args, **kwargs)

    monkeypatch.setattr(Policy, "sample_normalised", counted)
    windows = candidate_count(dataset)
    assert windows > 40
    evaluate(dataset, EvalConfig(steps=1, batch=40, symmetries="on"), policies=[path])
    assert max(rows) == 40 * 8 > 256 and sum(rows) == 8 * windows


def test_the_viewer_puts_each_windows_error_on_the_frame_it_ends_at(dataset: Path, tmp_path: Path) -> None:
    """``endo view``'s per-frame errors without the rerun SDK (tests/test_view.py needs it): a trajectory that is the
    truth but for one frame moved by 1 mm scores 1 mm on the windows that start or end there, drawn at their last
    frames j and j + w, and nothing elsewhere."""
    from endotrain.view import ViewConfig, _frame_errors, estimates

    paths = split_shards(load_manifest(dataset), dataset, "test")
    seq_id = next(iter(paths))
    seq = read_shard(paths[seq_id], images=False)
    w = 8
    j = next(j for j in range(w, len(seq.valid) - w) if seq.valid[j - w:j + w + 1].all())
    pose = seq.pose.copy()
    pose[j, :3, 3] += pose[j, :3, :3] @ np.array([1.0, 0.0, 0.0])
    write_tum(tmp_path / "moved" / f"{seq_id}.txt", seq.time[seq.valid], pose[seq.valid], unit="mm")
    (res,) = estimates(dataset, seq, ViewConfig(seq_id, w=w, trajectories=str(tmp_path / "moved"), device="cpu"))
    errors = _frame_errors(res, w)
    assert errors[j][0] == pytest.approx(1.0, abs=0.05) and errors[j + w][0] == pytest.approx(1.0, abs=0.05)
    assert max(t for frame, (t, _) in errors.items() if frame not in (j, j + w)) < 0.05
