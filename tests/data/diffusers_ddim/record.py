"""Record diffusers' DDIMScheduler on the test's deterministic denoiser (see PROVENANCE.md); writes ddim.npz here.

Run with diffusers importable: ``python tests/data/diffusers_ddim/record.py``.
"""

from pathlib import Path

import diffusers
import numpy as np
import torch


def denoise(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:  # any deterministic, t-dependent model
    return torch.tanh(2 * x) * (1 - t.view(-1, 1, 1) / 100) + 0.3


def overshoot(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Leaves [-1, 1] at the early steps only, so that whether eps comes from the clipped x0 shows in the sample."""
    return torch.tanh(x) * torch.where(t.view(-1, 1, 1) >= 50, 1.6, 0.5)


def main() -> None:
    out = {"diffusers_version": np.array(diffusers.__version__)}
    noise = torch.randn(3, 8, 6, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    out["noise"] = noise.numpy()
    for spacing in ("leading", "trailing"):
        ref = diffusers.DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                                      set_alpha_to_one=True, steps_offset=0, prediction_type="sample",
                                      timestep_spacing=spacing)
        ref.set_timesteps(10)
        out[f"{spacing}_timesteps"] = ref.timesteps.numpy()
        out[f"{spacing}_alphas_cumprod"] = ref.alphas_cumprod.numpy()
        for name, model in (("sample", denoise), ("overshoot_sample", overshoot)):
            x = noise.clone()
            for t in ref.timesteps:
                x = ref.step(model(x, torch.full((3,), int(t))), t, x, eta=0.0).prev_sample
            out[f"{spacing}_{name}"] = x.numpy()
    np.savez(Path(__file__).with_name("ddim.npz"), **out)


if __name__ == "__main__":
    main()
