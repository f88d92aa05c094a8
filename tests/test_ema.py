"""The EMA of the weights (endotrain.ema) against its closed form, and the presets that sample with it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from endotrain.config import preset
from endotrain.ema import MAX_DECAY, WeightAverage, ema_decay


def test_decay_warms_up_like_diffusion_policy_and_is_capped():
    assert ema_decay(0, 0.75) == 0.0  # the first update copies the weights
    assert ema_decay(99, 0.75) == pytest.approx(1 - 100 ** -0.75)
    decays = [ema_decay(s, 0.75) for s in range(0, 10**6, 997)]
    assert np.all(np.diff(decays) >= 0) and max(decays) == MAX_DECAY


def test_average_follows_the_recursion_and_copies_buffers():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.BatchNorm1d(2))
    ema = WeightAverage(net, power=0.75)
    expected = None
    for step in range(30):
        value = float(np.sin(step))  # a weight that wanders, as a high-lr run's does
        with torch.no_grad():
            net[0].weight.fill_(value)
            net[1].running_mean.fill_(step)
        ema.update(net, step)
        d = ema_decay(step, 0.75)
        expected = value if expected is None else d * expected + (1 - d) * value
    assert torch.allclose(ema.module[0].weight, torch.full((2, 3), expected), atol=1e-6)
    assert torch.all(ema.module[1].running_mean == 29)
    assert not ema.module.training and not any(p.requires_grad for p in ema.module.parameters())
    assert abs(expected - np.sin(29)) > 0.1  # the average is not just the last weights


def test_cpu_presets_sample_with_the_ema_and_paper_keeps_its_recipe():
    assert preset("tiny").train.ema_power == preset("mid").train.ema_power == 0.75
    assert preset("paper").train.ema_power == 0.0
