"""DDIM for x0-predicting denoisers (Song, Meng, Ermon, "Denoising Diffusion Implicit Models", ICLR 2021).

Forward process (Ho et al. 2020, eq. 4): ``x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps`` with the cosine schedule of
Nichol & Dhariwal 2021 (eq. 17, diffusers' ``squaredcos_cap_v2``: betas capped at 0.999). Sampling is deterministic DDIM
(eta = 0, Song et al. eq. 12): recover eps from the predicted x0, clip x0 to [-1, 1] and step to the previous timestep,
as diffusers' ``DDIMScheduler.step`` does by default (``use_clipped_model_output=False``, the scheduler of Diffusion
Policy): where the network's x0 leaves [-1, 1] at an intermediate step, its eps is kept as predicted. Timestep spacing
"leading" matches diffusers' ``DDIMScheduler`` default (``t = i * (T // S)`` for i = S-1..0, so 10 steps visit 90, 80,
..., 0) with ``set_alpha_to_one``; "trailing" visits diffusers' ``round(T - i * T / S) - 1`` (99, 89, ..., 9; 3 steps:
99, 66, 32), computed exactly: diffusers' ``np.arange`` accumulates rounding error and lands on the other side of a .5
tie for some S (24, 48, 96: one timestep lower). Each step goes to the next visited timestep and the last one returns x0
itself, for any number of steps.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch


def cosine_betas(train_steps: int, max_beta: float = 0.999) -> torch.Tensor:
    """Betas of the cosine schedule: ``beta_i = min(1 - abar((i+1)/T) / abar(i/T), max_beta)``, float64."""

    def abar(x: float) -> float:
        return math.cos((x + 0.008) / 1.008 * math.pi / 2) ** 2

    return torch.tensor([min(1 - abar((i + 1) / train_steps) / abar(i / train_steps), max_beta)
                         for i in range(train_steps)], dtype=torch.float64)


class DDIM:
    """Noise schedule, training corruption and the deterministic DDIM sampler."""

    def __init__(self, train_steps: int = 100, spacing: str = "leading", clip_sample: bool = True) -> None:
        self.train_steps = train_steps
        self.spacing = spacing
        self.clip_sample = clip_sample
        self.alphas_cumprod = torch.cumprod(1.0 - cosine_betas(train_steps), dim=0)

    def timesteps(self, steps: int) -> list[int]:
        """The timesteps visited by a sampler with ``steps`` steps, first to last."""
        if self.spacing == "leading":
            ratio = self.train_steps // steps
            return [i * ratio for i in range(steps - 1, -1, -1)]
        return [round(self.train_steps - i * self.train_steps / steps) - 1 for i in range(steps)]

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise`` for per-sample timesteps ``t`` (B,)."""
        abar = self.alphas_cumprod.to(x0.device)[t].to(x0.dtype).view(-1, *([1] * (x0.dim() - 1)))
        return abar.sqrt() * x0 + (1 - abar).sqrt() * noise

    def sample(self, denoise: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], noise: torch.Tensor,
               steps: int) -> torch.Tensor:
        """Run DDIM from ``noise`` (B, ...) with ``denoise(x_t, t) -> x0``; returns x0 (clipped when configured)."""
        x = noise
        visited = self.timesteps(steps)
        # Step to the next visited timestep, not t - T // S: with trailing spacing and S not dividing T the
        # latter stops short of x0 and returns a noisy sample.
        for t, t_prev in zip(visited, [*visited[1:], -1], strict=True):
            abar_t = float(self.alphas_cumprod[t])
            abar_prev = float(self.alphas_cumprod[t_prev]) if t_prev >= 0 else 1.0
            x0 = denoise(x, torch.full((x.shape[0],), t, device=x.device, dtype=torch.long))
            eps = (x - math.sqrt(abar_t) * x0) / math.sqrt(1 - abar_t)
            if self.clip_sample:
                x0 = x0.clamp(-1.0, 1.0)
            x = math.sqrt(abar_prev) * x0 + math.sqrt(1 - abar_prev) * eps
        return x
