"""Window dataset, normaliser and SE(3) state noise against the synthetic fixture's known poses."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from _synthetic import make_dataset

from endocal.dataset.shard import read_shard
from endocal.errors import EndoError
from endocal.geometry import geodesic_angle, invert, matrix_to_pose6d, pose6d_to_matrix
from endotrain.data import (
    Normaliser,
    TrainingNoise,
    WindowDataset,
    augmented_stats,
    perturb_state,
    resize_images,
    state_noise,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("ds"), frames={"train": 60, "val": 40, "test": 30})


def test_windows_are_valid_and_actions_chain_to_the_true_motion(dataset_dir):
    ds = WindowDataset(dataset_dir, "train", 8, 64)
    manifest = json.loads((dataset_dir / "manifest.json").read_text())
    shards = {e["sequence"]: read_shard(dataset_dir / e["path"]) for e in manifest["shards"]}
    # 60 frames with a 3-frame dropout at 30..32: starts 0..21 and 33..51 per sequence, two sequences.
    assert len(ds) == 2 * (22 + 19)
    for index in (0, 17, len(ds) - 1):
        item = ds[index]
        seq = shards[ds.sequences[ds.seq_index[index]]]
        t = int(ds.starts[index])
        assert seq.valid[t:t + 9].all()
        T_t = pose6d_to_matrix(item["state"].numpy())
        chained = T_t
        for step in item["action"].numpy():
            chained = chained @ pose6d_to_matrix(step)
        assert np.allclose(chained, seq.pose[t + 8], atol=1e-3)  # float32 actions
        assert np.array_equal(item["img_t"].numpy(), seq.images[t])
        assert np.array_equal(item["img_tk"].numpy(), seq.images[t + 8])


def test_no_window_crosses_the_dropout(dataset_dir):
    ds = WindowDataset(dataset_dir, "train", 8, 64)
    for t in ds.starts:
        assert not (t <= 32 and t + 8 >= 30)


def test_the_loaders_train_windows_are_those_of_the_manifests_stats(dataset_dir):
    """The loader reads the train split's windows only, with the actions the stats were computed from (the
    builder's stats are checked against their definition in test_dataset.py)."""
    manifest = json.loads((dataset_dir / "manifest.json").read_text())
    ds = WindowDataset(dataset_dir, "train", 8, 64)
    assert np.allclose(manifest["stats"]["action"]["mean"], ds.actions.reshape(-1, 6).mean(0), atol=1e-5)
    assert np.allclose(manifest["stats"]["state"]["max"], ds.states.max(0), atol=1e-6)
    assert manifest["stats"]["action"]["count"] == len(ds) * 8


def test_cache_resize_and_workers_give_the_same_items(dataset_dir):
    noise = TrainingNoise(math.radians(1.0), 1.0, 100, seed=3)
    lazy = WindowDataset(dataset_dir, "val", 8, 48, noise=noise)
    cached = WindowDataset(dataset_dir, "val", 8, 48, cache=True, noise=noise)
    a = next(iter(torch.utils.data.DataLoader(lazy, batch_size=6, num_workers=2)))
    b = next(iter(torch.utils.data.DataLoader(cached, batch_size=6, num_workers=0)))
    for key in a:
        assert torch.equal(a[key], b[key]), key
    assert a["img_t"].dtype == torch.uint8 and a["img_t"].shape == (6, 48, 48, 3)


def test_the_cache_is_read_in_blocks_and_refused_beyond_free_memory(dataset_dir, monkeypatch):
    import endotrain.data as data
    from endocal.dataset.shard import ShardImages

    monkeypatch.setattr(ShardImages, "BLOCK", 7)  # several blocks per shard, the last one short
    cached = WindowDataset(dataset_dir, "val", 8, 48, cache=True)
    for seq, path in enumerate(cached.shard_paths):
        np.testing.assert_array_equal(cached._cache[seq], resize_images(read_shard(path).images, 48))
    # The val frames at 48 px with one flow field each: 48^2 x (3 + 8) bytes a frame, more than is free.
    manifest = json.loads((dataset_dir / "manifest.json").read_text())
    frames = sum(e["frames"] for e in manifest["shards"] if e["sequence"] in manifest["splits"]["val"])
    monkeypatch.setattr(data, "available_memory_bytes", lambda: frames * 48 * 48 * 8)
    with pytest.raises(EndoError, match=rf"val split's image cache needs 0.0 GiB \({frames} frames at 48 px with "
                                        r"their flows\).*cache_images = false"):
        WindowDataset(dataset_dir, "val", 8, 48, cache=True, chained_flow=True)
    WindowDataset(dataset_dir, "val", 8, 48, cache=True)  # without the flows it fits


def test_per_sample_noise_depends_on_epoch_and_index_only(dataset_dir):
    ds = WindowDataset(dataset_dir, "val", 8, 64, noise=TrainingNoise(0.02, 1.0, 100, seed=0))
    first = ds[4]
    assert torch.equal(ds[4]["eps"], first["eps"]) and torch.equal(ds[4]["state"], first["state"])
    ds.set_epoch(1)
    assert not torch.equal(ds[4]["eps"], first["eps"])


def test_state_noise_is_zero_mean_with_the_stated_sigma():
    rng = np.random.default_rng(0)
    T = pose6d_to_matrix(np.array([0.3, -0.2, 0.1, 10.0, -5.0, 40.0]))
    noisy = np.stack([perturb_state(matrix_to_pose6d(T), state_noise(rng, math.radians(1.0), 1.0))
                      for _ in range(4000)])
    delta = invert(T) @ pose6d_to_matrix(noisy)
    # Right-multiplied noise: in the camera frame the translation is N(0, 1 mm^2 I), the angle Maxwell with sigma 1 deg.
    assert np.abs(delta[:, :3, 3].mean(0)).max() < 0.06
    assert np.allclose(delta[:, :3, 3].std(0), 1.0, atol=0.05)
    assert math.degrees(np.sqrt(np.mean(geodesic_angle(delta) ** 2))) == pytest.approx(math.sqrt(3), rel=0.05)


def test_normaliser_minmax_zscore_and_constant_dimensions():
    stats = {"state": {"min": [-1, -2, 0, 0, 0, 5], "max": [1, 2, 0, 10, 10, 5], "mean": [0] * 6, "std": [1] * 6},
             "action": {"min": [0] * 6, "max": [2] * 6, "mean": [1] * 6, "std": [0.5] * 6}}
    norm = Normaliser(stats)
    lo, hi = torch.tensor(stats["state"]["min"], dtype=torch.float64), torch.tensor(stats["state"]["max"],
                                                                                    dtype=torch.float64)
    assert torch.allclose(norm.normalise("state", hi)[[0, 1, 3, 4]], torch.ones(4, dtype=torch.float64))
    assert torch.allclose(norm.normalise("state", lo)[[0, 1, 3, 4]], -torch.ones(4, dtype=torch.float64))
    # A dimension constant in training normalises to 0 and any prediction there maps back to the constant.
    assert float(norm.normalise("state", hi)[5]) == 0.0
    assert float(norm.denormalise("state", torch.full((6,), 0.7, dtype=torch.float64))[5]) == 5.0
    z = Normaliser(stats, "zscore")
    assert torch.allclose(z.normalise("action", torch.full((6,), 1.5)), torch.ones(6))
    x = torch.randn(10, 6, generator=torch.Generator().manual_seed(0))
    back = Normaliser.from_dict(norm.to_dict()).denormalise("action", norm.normalise("action", x))
    assert torch.allclose(back, x, atol=1e-6)


@pytest.mark.parametrize(("symmetries", "reverse"), [(True, False), (True, True), (False, True)])
def test_augmented_windows_stay_inside_the_normalised_range(dataset_dir, symmetries, reverse):
    """Every rolled, mirrored (and reversed) training window's actions lie in [-1, 1] once normalised with the
    widened statistics, where the sampler's x0 clipping can reach them; with the manifest's own they do not.
    Reversal alone negates the rotation vector too, which the rolls and mirrorings' sign flips would hide."""
    manifest = json.loads((dataset_dir / "manifest.json").read_text())
    noise = TrainingNoise(0.0, 0.0, 100, 0, quarter_turns=symmetries, reverse=reverse, mirror=symmetries)
    ds = WindowDataset(dataset_dir, "train", 8, 32, noise=noise)
    widened = Normaliser(augmented_stats(manifest["stats"], noise))
    plain = Normaliser(manifest["stats"])
    worst_widened = worst_plain = 0.0
    for epoch in range(4):
        ds.set_epoch(epoch)
        actions = torch.stack([ds[i]["action"].double() for i in range(len(ds))])
        worst_widened = max(worst_widened, widened.normalise("action", actions).abs().max().item())
        worst_plain = max(worst_plain, plain.normalise("action", actions).abs().max().item())
    assert worst_widened <= 1.0 + 1e-5  # a reversed step's -R^T t too, through the margin around -t
    assert worst_plain > 1.05
    assert augmented_stats(manifest["stats"], TrainingNoise(0.0, 0.0, 100, 0)) == manifest["stats"]


def test_resize_and_missing_split(dataset_dir, tmp_path):
    img = np.zeros((2, 64, 64, 3), np.uint8)
    img[:, :32] = 200
    small = resize_images(img, 32)
    assert small.shape == (2, 32, 32, 3) and small[:, :16].min() == 200 and small[:, 16:].max() == 0
    with pytest.raises(EndoError, match="no 'calib' split"):
        WindowDataset(dataset_dir, "calib", 8, 64)
    with pytest.raises(EndoError, match="no window of 101 valid frames"):
        WindowDataset(dataset_dir, "train", 100, 64)
