"""Test-time averaging over the rolls and mirrors a policy trained with (``[diffusion] average_symmetries``): the
batched maps are the training augmentations, they form the group, and the averaged policy is equivariant (a rolled
or mirrored window gets the rolled or mirrored prediction), which a single pass of the same weights is not."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from endocal.errors import EndoError
from endotrain.config import Config, preset, validate
from endotrain.data import Normaliser, mirror_flow, mirror_window, quarter_turn, turn_flow, window_maps
from endotrain.model import MotionPolicyNet
from endotrain.policy import Policy

SIZE = 48  # tiny's model size: no resize, so the maps of the images are exact


def _stats() -> dict[str, dict[str, list[float]]]:
    # Ranges that differ per axis, so that a map sends a component into another one's normalisation.
    lo = [-0.02, -0.03, -0.05, -1.0, -2.0, -0.5]
    hi = [0.04, 0.02, 0.05, 1.5, 1.0, 2.0]
    stats = {"min": lo, "max": hi, "mean": [0.0] * 6, "std": [1.0] * 6}
    state = {"min": [-0.5, -0.6, -0.4, -20.0, -15.0, -5.0], "max": [0.4, 0.5, 0.7, 18.0, 25.0, 40.0],
             "mean": [0.0] * 6, "std": [1.0] * 6}
    return {"action": stats, "state": state}


def _policy(average: bool, chained_flow: bool = False) -> Policy:
    """tiny with random weights; without ``chained_flow`` it reads the two frames alone, so the maps of its inputs
    are exact."""
    cfg = preset("tiny")
    if not chained_flow:
        cfg.model.flow_input = cfg.model.chained_flow = False
        cfg.model.aux_regression = False
    cfg.diffusion.average_symmetries = average
    validate(cfg)
    torch.manual_seed(0)
    model = MotionPolicyNet(cfg.model)
    with torch.no_grad():  # a zero-initialised output layer would make every prediction the same
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return Policy(model, Normaliser(_stats()), cfg)


def _window_batch(rng: np.random.Generator, n: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    img_t = rng.integers(0, 256, (n, SIZE, SIZE, 3), dtype=np.uint8)
    img_tk = rng.integers(0, 256, (n, SIZE, SIZE, 3), dtype=np.uint8)
    state = np.column_stack([rng.normal(0, 0.2, (n, 3)), rng.normal(0, 8.0, (n, 3))]).astype(np.float32)
    return img_t, img_tk, state


def test_maps_are_the_training_augmentations_and_form_the_group():
    """Each batched map is ``quarter_turn`` then ``mirror_window`` on every window, ``unmap`` undoes it, and the
    eight camera-frame matrices are distinct and closed under composition."""
    rng = np.random.default_rng(2)
    img_t, img_tk, state = _window_batch(rng)
    steps = np.concatenate([rng.normal(0, 0.01, (3, 8, 3)), rng.normal(0, 0.4, (3, 8, 3))], axis=-1)
    flow = rng.normal(0, 1, (3, 2, SIZE, SIZE)).astype(np.float32)
    maps = window_maps(True, True)
    assert len(maps) == 8 and (maps[0].turns, maps[0].mirror) == (0, False)
    for m in maps:
        for i in range(len(state)):
            one = quarter_turn(img_t[i], img_tk[i], state[i], steps[i], m.turns)
            one_flow = turn_flow(flow[i], m.turns)
            if m.mirror:
                one, one_flow = mirror_window(*one), mirror_flow(one_flow)
            assert np.array_equal(m.images(img_t)[i], one[0]) and np.array_equal(m.images(img_tk)[i], one[1])
            assert np.allclose(m.poses(state)[i], one[2]) and np.allclose(m.poses(steps)[i], one[3])
            assert np.array_equal(m.flow(flow)[i], one_flow)
        assert np.allclose(m.unmap(m.poses(steps)), steps)
        assert (m.turns, m.mirror) == (0, False) or not np.array_equal(m.flow(flow), flow)
    Qs = [m.Q for m in maps]
    assert len({tuple(np.round(Q, 6).ravel()) for Q in Qs}) == 8
    for A, B in itertools.product(Qs, Qs):
        assert any(np.allclose(A @ B, C) for C in Qs)
    assert [(m.turns, m.mirror) for m in window_maps(False, True)] == [(0, False), (0, True)]
    assert len(window_maps(True, False)) == 4 and len(window_maps(False, False)) == 1


@pytest.mark.parametrize("turns, mirror", [(1, False), (2, False), (3, False), (0, True), (1, True)])
def test_averaged_policy_is_equivariant_and_a_single_pass_is_not(turns, mirror):
    """``predict`` on the mapped windows equals the mapped ``predict`` of the windows (to float32 rounding) with
    ``average_symmetries``; the same weights in one pass miss by a large share of the prediction."""
    rng = np.random.default_rng(7)
    img_t, img_tk, state = _window_batch(rng)
    g = next(m for m in window_maps(True, True) if (m.turns, m.mirror) == (turns, mirror))
    for average in (True, False):
        policy = _policy(average)
        assert len(policy.maps) == (8 if average else 1)
        pred = policy.predict(img_t, img_tk, state)
        pred_g = policy.predict(g.images(img_t), g.images(img_tk), g.poses(state).astype(np.float32))
        gap = np.abs(pred_g - g.poses(pred)).max() / np.abs(pred).max()
        if average:
            assert gap < 1e-4
        else:
            assert gap > 0.05


def test_averaged_policy_with_the_chained_flow_is_equivariant_to_its_rounding():
    """With ``[model] chained_flow`` (as in ``mid``) the flow is computed from the frames and then mapped, so a
    rolled or mirrored recording matches up to Farneback's rounding on the turned pixel grid."""
    import cv2

    rng = np.random.default_rng(11)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (160, 160, 3)).astype(np.float32), (0, 0), 2.0)
    # the scene drifts and turns across the window's nine frames, differently in each of two windows
    frames = np.stack([np.stack([cv2.warpAffine(texture, cv2.getRotationMatrix2D((70.0 + 9 * w, 85.0), (1 + w) * i,
                                                                                   1.0 + 0.01 * i), (160, 160))
                                 [56:104, 56:104] for i in range(9)]) for w in range(2)])
    frames = np.clip(frames, 0, 255).astype(np.uint8)
    state = np.array([[0.1, -0.2, 0.05, 3.0, -4.0, 10.0], [-0.3, 0.1, 0.2, -6.0, 2.0, 25.0]], np.float32)
    for average in (True, False):
        policy = _policy(average, chained_flow=True)
        pred = policy.predict(frames[:, 0], frames[:, -1], state, frames=frames)
        for g in window_maps(True, True)[1:]:
            mapped = g.images(frames)
            pred_g = policy.predict(mapped[:, 0], mapped[:, -1], g.poses(state).astype(np.float32), frames=mapped)
            gap = np.abs(pred_g - g.poses(pred)).max() / np.abs(pred).max()
            assert gap < 1e-2 if average else gap > 0.05


def test_averaging_does_not_depend_on_the_batch():
    """A window's averaged prediction is the same whatever else is in its batch and however the batch is split
    (``batch_size`` counts the mapped copies)."""
    rng = np.random.default_rng(4)
    img_t, img_tk, state = _window_batch(rng, 5)
    policy = _policy(True)
    whole = policy.predict(img_t, img_tk, state, batch_size=256)
    split = policy.predict(img_t, img_tk, state, batch_size=8)  # one window (its 8 copies) per forward pass
    alone = policy.predict(img_t[2:3], img_tk[2:3], state[2:3])
    assert np.allclose(whole, split, atol=1e-6) and np.allclose(whole[2:3], alone, atol=1e-6)


def test_averaging_needs_the_maps_the_policy_trained_with():
    cfg = preset("tiny")
    cfg.train.quarter_turns = cfg.train.mirror = False
    cfg.diffusion.average_symmetries = True
    with pytest.raises(EndoError, match="average_symmetries"):
        validate(cfg)
    assert preset("mid").diffusion.average_symmetries and not preset("tiny").diffusion.average_symmetries
    assert not preset("paper").diffusion.average_symmetries
    # a checkpoint written before the setting existed predicts in one pass, as it did
    old = preset("mid").to_dict()
    del old["diffusion"]["average_symmetries"]
    assert not Config.from_dict(old).diffusion.average_symmetries


def test_noise_draws_average_the_samples_of_the_seeds_noises():
    """With ``[diffusion] noise_draws`` = 3 a window's sample is the mean of the three samples that start from the
    seed's three noises ``randn(3, k, 6)``, its images encoded once; one draw is the single sample from ``randn(k,
    6)``, and averaging changes the prediction (the denoiser reads its noise)."""
    from endotrain.data import images_to_tensor

    rng = np.random.default_rng(5)
    img_t, img_tk, state = _window_batch(rng, 4)
    policy = _policy(False)
    s = policy.normaliser.normalise("state", torch.from_numpy(state))
    a, b = torch.from_numpy(img_t), torch.from_numpy(img_tk)
    steps, k = 3, policy.horizon
    with torch.no_grad():
        cond = policy.model.condition(images_to_tensor(a), images_to_tensor(b), s, None)
        noises = torch.randn((3, k, 6), generator=torch.Generator().manual_seed(11))
        each = [policy.ddim.sample(lambda x, t: policy.model.denoise(x, t, cond),
                                   noise.expand(len(state), -1, -1).contiguous(), steps) for noise in noises]
        single = policy.sample_normalised(a, b, s, steps, seed=11)
        averaged = policy.sample_normalised(a, b, s, steps, seed=11, draws=3)
    assert torch.allclose(single, each[0], atol=1e-6)
    assert torch.allclose(averaged, torch.stack(each).mean(0), atol=1e-6)
    assert (averaged - single).abs().max() > 1e-3
    # predict reads the policy's setting
    policy.noise_draws = 3
    three = policy.predict(img_t, img_tk, state, steps=steps, seed=11)
    policy.noise_draws = 1
    one = policy.predict(img_t, img_tk, state, steps=steps, seed=11)
    assert np.allclose(three, policy.normaliser.denormalise("action", averaged.double()).numpy(), atol=1e-5)
    assert not np.allclose(three, one, atol=1e-4)
    for bad in (0, 2.5, True):
        cfg = preset("tiny")
        cfg.diffusion.noise_draws = bad
        with pytest.raises(EndoError, match="noise_draws"):
            validate(cfg)
    with pytest.raises(ValueError, match="draws"):
        policy.sample_normalised(a, b, s, steps, seed=11, draws=0)
