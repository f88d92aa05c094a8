"""Hypothesis fuzzing of every artifact loader (issue 14): camera.json, handeye.json, session.toml, manifest.json,
config TOML and policy checkpoints. Any document ends in a loaded artifact that passes the checks or in an
EndoError; nothing else may escape. Documents are generated near valid ones (a valid artifact with fields replaced,
dropped or added), so the checks behind the first one are reached too."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from endocal import geometry as g
from endocal.camera import CameraModel
from endocal.dataset.contract import load_manifest
from endocal.dataset.session import load_session
from endocal.dataset.validate import validate_dataset
from endocal.errors import EndoError
from endocal.handeye import HandEyeResult
from endocal.validation import check_manifest, config_problem, name_problem
from endotrain.checkpoint import save_checkpoint
from endotrain.config import Config, ModelConfig, load_config, preset
from endotrain.data import Normaliser
from endotrain.model import MotionPolicyNet
from endotrain.policy import Policy

FUZZ = settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                         HealthCheck.function_scoped_fixture])

# JSON/TOML scalars and small containers, weighted towards the values checks trip over.
SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True),
                    st.sampled_from([0, -1, 1e300, -1e300, "", "no", "1.9", "../x"]), st.text(max_size=8))
JUNK = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=6), inner,
                                                                                         max_size=4), max_leaves=12)


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    """One folder per module: every example overwrites its file there."""
    return tmp_path_factory.mktemp("fuzz")


@st.composite
def mutated(draw, base: dict, paths: list[tuple], values=JUNK) -> dict:
    """``base`` with a few of the fields at ``paths`` replaced by fuzzed values, deleted, or a junk key added."""
    doc = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(paths))
        parent = doc
        for key in path[:-1]:
            parent = parent[key] if isinstance(parent, dict | list) and _has(parent, key) else None
            if parent is None:
                break
        if parent is None or not isinstance(parent, dict | list):
            continue
        action = draw(st.sampled_from(["replace", "replace", "delete", "add"]))
        # A copy: sampled_from hands out the same list object on every draw, and a later mutation of this document
        # must neither change that constant nor make the document contain itself.
        if action == "replace" and _has(parent, path[-1]):
            parent[path[-1]] = copy.deepcopy(draw(values))
        elif action == "delete" and isinstance(parent, dict):
            parent.pop(path[-1], None)
        elif isinstance(parent, dict):
            parent[draw(st.text(min_size=1, max_size=6))] = copy.deepcopy(draw(values))
    return doc


def _has(container, key) -> bool:
    if isinstance(container, dict):
        return key in container
    return isinstance(key, int) and 0 <= key < len(container)


def _dump(doc) -> str:
    return json.dumps(doc, default=lambda o: o.tolist())


def _loads_sane_or_refuses(path: Path, doc: dict, load, sane) -> None:
    """Write ``doc`` to ``path`` and load it: the loader either refuses it with an EndoError or returns an object
    that passes ``sane`` (any other exception escapes and fails the test)."""
    path.write_text(_dump(doc))
    try:
        loaded = load(path)
    except EndoError:
        return
    assert sane(loaded), loaded


# ---- camera.json --------------------------------------------------------------------------------------------------

CAMERA = {"schema": "endo.camera", "schema_version": 1,
          "camera": {"model": "pinhole", "image_size": [160, 128], "K": [[120.0, 0, 80], [0, 120.0, 64], [0, 0, 1]],
                     "dist": [-0.1, 0.01, 0, 0, 0], "fov_circle": [80, 64, 57.6]}}
CAMERA_PATHS = [("schema",), ("schema_version",), ("camera",), ("camera", "model"), ("camera", "image_size"),
                ("camera", "image_size", 0), ("camera", "K"), ("camera", "K", 0), ("camera", "K", 0, 0),
                ("camera", "K", 1, 2), ("camera", "K", 2), ("camera", "K", 2, 2), ("camera", "dist"),
                ("camera", "dist", 0), ("camera", "dist", 2), ("camera", "fov_circle"), ("camera", "fov_circle", 2),
                ("camera", "fov_circle", 0)]
NUMBERS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**4, 10**4), JUNK)


@FUZZ
@given(mutated(CAMERA, CAMERA_PATHS, NUMBERS))
def test_camera_json_loads_or_raises_endo_error(work: Path, doc: dict) -> None:
    _loads_sane_or_refuses(work / "camera.json", doc, CameraModel.load, lambda camera: (
        camera.fx > 0 and camera.fy > 0 and np.all(np.isfinite(camera.dist))
        and (camera.fov is None or camera.fov.radius > 0)))


# ---- handeye.json -------------------------------------------------------------------------------------------------

T_GOOD = g.from_rt(g.rotvec_to_matrix(np.array([0.1, -0.2, 0.3])), np.array([5.0, -3.0, 40.0]))
HANDEYE = {"schema": "endo.handeye", "schema_version": 1, "T_marker_camera": T_GOOD.tolist(), "time_offset_s": 0.04,
           "time_offset_std_s": 0.001, "method": "park", "methods": {}, "inliers": [0, 1], "flagged": [],
           "residuals": {}, "extra": {}, "T_tracker_board": None}
HANDEYE_PATHS = [("T_marker_camera",), ("T_marker_camera", 0), ("T_marker_camera", 0, 0), ("T_marker_camera", 3),
                 ("T_marker_camera", 3, 2), ("T_marker_camera", 1, 1), ("time_offset_s",), ("time_offset_std_s",),
                 ("method",), ("inliers",), ("inliers", 0), ("flagged",), ("residuals",), ("extra",),
                 ("T_tracker_board",), ("schema_version",)]
MATRICES = st.one_of(NUMBERS, st.builds(lambda s, R: (g.from_rt(s * g.rotvec_to_matrix(np.asarray(R)), np.zeros(3)
                                                                ).tolist()),
                                        st.floats(-3, 3), st.lists(st.floats(-4, 4), min_size=3, max_size=3)))


@FUZZ
@given(mutated(HANDEYE, HANDEYE_PATHS, MATRICES))
def test_handeye_json_loads_or_raises_endo_error(work: Path, doc: dict) -> None:
    _loads_sane_or_refuses(work / "handeye.json", doc, HandEyeResult.load, lambda result: (
        g.is_rigid(result.T_marker_camera, 1e-6) and math.isfinite(result.time_offset_s)))


# ---- session.toml -------------------------------------------------------------------------------------------------


def _toml_value(value) -> str:
    """A TOML literal (booleans, numbers including nan/inf, strings, arrays)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    return "[" + ", ".join(_toml_value(v) for v in value) + "]"


TOML_VALUES = st.one_of(st.booleans(), st.integers(-10, 10), st.floats(allow_nan=True), st.text(max_size=10),
                        st.sampled_from(["../../victim", "a/b", ".", "..", "S01", "train", "left", "pre"]),
                        st.lists(st.sampled_from(["S01", "S02", "../x", ""]), max_size=3))
SESSION_KEYS = ["schema_version", "name", "id", "specimen", "video", "tracker", "tool", "frame_times", "side",
                "phase", "reference_tool", "referance_tool", "train", "val", "test", "board"]


@st.composite
def session_text(draw) -> str:
    lines = [f"{k} = {_toml_value(draw(TOML_VALUES))}" for k in draw(st.lists(st.sampled_from(
        ["schema_version", "name", "extra"]), unique=True))]
    for table in draw(st.lists(st.sampled_from(["split", "calibration", "splits"]), unique=True)):
        lines.append(f"[{table}]")
        lines += [f"{k} = {_toml_value(draw(TOML_VALUES))}" for k in draw(st.lists(st.sampled_from(SESSION_KEYS),
                                                                                    unique=True, max_size=4))]
    for _ in range(draw(st.integers(0, 3))):
        lines.append("[[sequence]]")
        lines += [f"{k} = {_toml_value(draw(TOML_VALUES))}" for k in draw(st.lists(st.sampled_from(SESSION_KEYS),
                                                                                    unique=True, max_size=8))]
    return "\n".join(lines) + "\n"


@FUZZ
@given(session_text(), st.booleans())
@example('[[sequence]]\nvideo = "\\u0000"\n', False)  # a NUL in a path: os.stat raised ValueError
def test_session_toml_loads_or_raises_endo_error(work: Path, text: str, strict: bool) -> None:
    path = work / "session.toml"
    path.write_text(text)
    try:
        session = load_session(path, strict=strict)
    except EndoError:
        return
    for entry in session.sequences:  # whatever is accepted names files safely
        assert name_problem(entry.id, "id") is None and name_problem(entry.specimen, "specimen") is None


# ---- manifest.json ------------------------------------------------------------------------------------------------

STATS = {"min": [0.0] * 6, "max": [1.0] * 6, "mean": [0.5] * 6, "std": [0.1] * 6, "count": 3}
MANIFEST = {"schema": "endo.dataset", "schema_version": 1, "horizon": 2, "size": 32,
            "splits": {"train": ["a"], "val": ["b"], "test": ["c"]},
            "specimen_split": {"train": ["S1"], "val": ["S2"], "test": ["S3"]},
            "stats": {"state": STATS, "action": STATS}, "camera": {}, "handeye": {},
            "shards": [{"path": f"shards/S{i}/{s}.h5", "sequence": s, "specimen": f"S{i}", "split": split,
                        "frames": 10, "windows": 8, "sha256": "0" * 64}
                       for i, (s, split) in enumerate(zip("abc", ("train", "val", "test"), strict=True), start=1)]}
MANIFEST_PATHS = [("horizon",), ("size",), ("splits",), ("splits", "train"), ("splits", "train", 0),
                  ("splits", "test"), ("specimen_split",), ("specimen_split", "train"), ("stats",),
                  ("stats", "state"), ("shards",), ("shards", 0), ("shards", 0, "path"), ("shards", 1, "sequence"),
                  ("shards", 2, "specimen"), ("shards", 0, "sha256"), ("shards", 1, "split"), ("schema_version",)]
MANIFEST_VALUES = st.one_of(JUNK, st.sampled_from(["a", "b", "c", "S1", "S2", "../../etc/passwd", "/abs.h5", "train",
                                                   ["a", "b"], ["c"], ["S1", "S3"]]))


@FUZZ
@given(mutated(MANIFEST, MANIFEST_PATHS, MANIFEST_VALUES))
def test_manifest_json_loads_or_raises_endo_error(work: Path, doc: dict) -> None:
    root = work
    (root / "manifest.json").write_text(_dump(doc))
    try:
        manifest = load_manifest(root)
    except EndoError:
        return
    check_manifest(manifest)  # what the loader accepted holds the split contract ...
    report = validate_dataset(root)  # ... and validate reports its (missing) shards as problems, not exceptions
    assert not report.ok


# ---- config TOML --------------------------------------------------------------------------------------------------

CONFIG_KEYS = {section: [f.name for f in dataclasses.fields(getattr(Config(), section))]
               for section in ("model", "diffusion", "train")}


@st.composite
def config_text(draw) -> str:
    lines = []
    for section in draw(st.lists(st.sampled_from(["model", "diffusion", "train", "optim"]), unique=True)):
        lines.append(f"[{section}]")
        keys = CONFIG_KEYS.get(section, ["lr"]) + ["bogus"]
        for key in draw(st.lists(st.sampled_from(keys), unique=True, max_size=4)):
            lines.append(f"{key} = {_toml_value(draw(TOML_VALUES | st.lists(st.integers(-4, 64), max_size=3)))}")
    return "\n".join(lines) + "\n"


@FUZZ
@given(config_text())
def test_config_toml_loads_or_raises_endo_error(work: Path, text: str) -> None:
    path = work / "over.toml"
    path.write_text(text)
    try:
        cfg = load_config("tiny", path)
    except EndoError:
        return
    default = preset("tiny").to_dict()
    assert config_problem(cfg.to_dict()) is None
    for section, values in cfg.to_dict().items():
        if isinstance(values, dict):
            assert all(type(v) is type(default[section][k]) for k, v in values.items())


# ---- checkpoints --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def checkpoint() -> dict:
    cfg = Config(preset="micro", model=ModelConfig(image_size=16, stem_widths=(8, 8), joint_width=8, visual_dim=8,
                                                   state_branch_dim=8, down_dims=(8, 16), step_embed_dim=8))
    torch.manual_seed(0)
    return {"config": cfg.to_dict(), "normaliser": Normaliser({"state": STATS, "action": STATS}).to_dict(),
            "model": MotionPolicyNet(cfg.model).state_dict(), "epoch": 1}


CHECKPOINT_PATHS = [("config",), ("config", "model"), ("config", "model", "joint_width"),
                    ("config", "model", "down_dims"), ("config", "diffusion", "inference_steps"),
                    ("config", "train", "normalisation"), ("normaliser",), ("normaliser", "mode"),
                    ("normaliser", "stats"), ("normaliser", "stats", "state"), ("normaliser", "stats", "action", "min"),
                    ("model",), ("epoch",)]


@FUZZ
@given(data=st.data())
def test_checkpoint_loads_or_raises_endo_error(work: Path, checkpoint: dict, data) -> None:
    ckpt = data.draw(mutated(checkpoint, CHECKPOINT_PATHS, st.one_of(JUNK, st.integers(1, 64))))
    if data.draw(st.booleans()) and isinstance(ckpt.get("model"), dict) and ckpt["model"]:
        name = data.draw(st.sampled_from(sorted(ckpt["model"])))
        ckpt["model"][name] = torch.zeros(data.draw(st.lists(st.integers(1, 3), max_size=3)))
    path = work / "best.pt"
    if data.draw(st.booleans()):
        save_checkpoint(path, ckpt)
    else:  # without the format tag endo train writes
        torch.save(ckpt, path)
    try:
        policy = Policy.load(path)
    except EndoError:
        return
    assert policy.horizon == policy.config.model.horizon
