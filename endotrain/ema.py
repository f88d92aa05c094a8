"""Exponential moving average of the network's weights, the weights a diffusion policy is sampled with.

Diffusion Policy (Chi et al., RSS 2023) samples with an EMA of the trained weights, whose decay warms up as
``1 - (1 + step)^-power`` (its ``EMAModel``, with Katherine Crowson's EMA warm-up; power 3/4 is her choice for
shorter runs): the first steps are copied almost as they are, later ones average over roughly the last
``(1 + step)^power`` steps. With the CPU presets' high learning rate the weights at an epoch's end are one noisy draw
around where training has got to; the average is what validation selects on and what ``best.pt`` keeps.
"""

from __future__ import annotations

import copy

import torch

MAX_DECAY = 0.9999


def ema_decay(step: int, power: float) -> float:
    """The decay applied after optimiser step ``step`` (counted from 0): ``1 - (1 + step)^-power``, at most 0.9999."""
    return min(MAX_DECAY, 1.0 - (1.0 + step) ** -power)


class WeightAverage:
    """An EMA copy of a module (``self.module``, in eval mode, no gradients), updated after each optimiser step."""

    def __init__(self, module: torch.nn.Module, power: float) -> None:
        self.power = power
        self.module = copy.deepcopy(module).eval().requires_grad_(False)

    @torch.no_grad()
    def update(self, module: torch.nn.Module, step: int) -> None:
        """Fold ``module``'s current weights in with the decay of ``step``; buffers are copied as they are."""
        decay = ema_decay(step, self.power)
        for mine, theirs in zip(self.module.parameters(), module.parameters(), strict=True):
            mine.lerp_(theirs.detach(), 1.0 - decay)
        for mine, theirs in zip(self.module.buffers(), module.buffers(), strict=True):
            mine.copy_(theirs)
