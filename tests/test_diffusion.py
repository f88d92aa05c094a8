"""DDIM scheduler: the cosine schedule's published form, the timestep spacings, and exact recovery of x0."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from endotrain.diffusion import DDIM, cosine_betas

DIFFUSERS_DDIM = Path(__file__).parent / "data" / "diffusers_ddim" / "ddim.npz"


def test_cosine_betas_follow_nichol_dhariwal():
    betas = cosine_betas(100)
    abar = torch.cumprod(1 - betas, 0)

    def f(t: float) -> float:  # Nichol & Dhariwal 2021, eq. 17, s = 0.008
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    # abar_t = f(t / T) / f(0) wherever no beta was capped (all but the last step).
    expected = torch.tensor([f((i + 1) / 100) / f(0) for i in range(99)], dtype=torch.float64)
    assert torch.allclose(abar[:99], expected, rtol=1e-10)
    assert betas.max() <= 0.999 and betas[-1] == pytest.approx(0.999)
    assert abar[0] > 0.999 and abar[-1] < 1e-4


def test_timestep_spacings():
    assert DDIM(100, "leading").timesteps(10) == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    assert DDIM(100, "trailing").timesteps(10) == [99, 89, 79, 69, 59, 49, 39, 29, 19, 9]
    assert DDIM(100, "leading").timesteps(100) == list(range(99, -1, -1))
    # diffusers' trailing spacing, round(arange(T, 0, -T / S)) - 1, where S does not divide T
    assert DDIM(100, "trailing").timesteps(3) == [99, 66, 32]
    assert DDIM(100, "trailing").timesteps(100) == list(range(99, -1, -1))


def test_add_noise_matches_forward_process():
    ddim = DDIM(100)
    x0 = torch.full((4000, 8, 6), 0.5)
    noise = torch.randn_like(x0, generator=None)
    t = torch.full((4000,), 50)
    x_t = ddim.add_noise(x0, noise, t)
    abar = float(ddim.alphas_cumprod[50])
    assert float(x_t.mean()) == pytest.approx(0.5 * math.sqrt(abar), abs=0.01)
    assert float(x_t.std()) == pytest.approx(math.sqrt(1 - abar), rel=0.02)


@pytest.mark.parametrize("spacing", ["leading", "trailing"])
@pytest.mark.parametrize("steps", [1, 3, 7, 10, 30, 60, 100])
def test_perfect_denoiser_recovers_x0(spacing, steps):
    # Also where the step count does not divide the 100 training steps: a sampler that steps by T // S stops
    # short of x0 there (30 trailing steps ended at t = 9, off by ~0.5).
    ddim = DDIM(100, spacing)
    x0 = torch.rand(5, 8, 6) * 1.8 - 0.9
    out = ddim.sample(lambda x, t: x0, torch.randn(5, 8, 6), steps)
    assert torch.allclose(out, x0, atol=1e-6)


def test_x0_is_clipped():
    ddim = DDIM(100, clip_sample=True)
    out = ddim.sample(lambda x, t: torch.full_like(x, 3.0), torch.randn(2, 8, 6), 10)
    assert torch.allclose(out, torch.ones(2, 8, 6))


def _tanh_denoiser(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:  # any deterministic, t-dependent model
    return torch.tanh(2 * x) * (1 - t.view(-1, 1, 1) / 100) + 0.3


def _overshooting_denoiser(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    # Outside [-1, 1] at the early steps only: eps recovered from the clipped x0 instead of the predicted one moved
    # the final sample by up to 0.05 (the first denoiser clips at the last step too, which hid it).
    return torch.tanh(x) * torch.where(t.view(-1, 1, 1) >= 50, 1.6, 0.5)


@pytest.mark.parametrize("spacing", ["leading", "trailing"])
@pytest.mark.parametrize(("denoise", "key"), [(_tanh_denoiser, "sample"), (_overshooting_denoiser, "overshoot_sample")])
def test_matches_diffusers_ddim(spacing, denoise, key):
    # diffusers' DDIMScheduler output, recorded by tests/data/diffusers_ddim/record.py (PROVENANCE.md there).
    ref = np.load(DIFFUSERS_DDIM)
    ours = DDIM(100, spacing, clip_sample=True)
    assert ref[f"{spacing}_timesteps"].tolist() == ours.timesteps(10)
    assert np.allclose(ref[f"{spacing}_alphas_cumprod"], ours.alphas_cumprod.numpy(), rtol=1e-5)
    noise = torch.randn(3, 8, 6, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    assert np.array_equal(noise.numpy(), ref["noise"])
    x = torch.from_numpy(ref[f"{spacing}_{key}"])
    assert torch.allclose(ours.sample(denoise, noise, 10), x, atol=1e-5)
