"""The full denoiser of the motion policy: pair encoder + state encoder -> gated fusion -> conditional U-Net."""

from __future__ import annotations

import torch
from torch import nn

from endotrain.config import ModelConfig
from endotrain.model.encoders import GatedFusion, PairEncoder, StateEncoder
from endotrain.model.unet import ConditionalUnet1D

ACTION_DIM = 6  # [rotvec (rad), t (mm)] per step, normalised


class MotionPolicyNet(nn.Module):
    """``pi_theta(I_t, I_{t+k}, T_t)``: predicts the clean normalised step actions x0 (B, k, 6) from noisy ones."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.pair_encoder = PairEncoder(tuple(cfg.stem_widths), cfg.joint_width, cfg.visual_dim, cfg.n_groups,
                                        cfg.difference_image, cfg.pooled_size, cfg.flow_input, cfg.flow_estimator)
        self.state_encoder = StateEncoder(cfg.state_branch_dim)
        self.fusion = GatedFusion(2 * cfg.state_branch_dim, cfg.visual_dim)
        self.unet = ConditionalUnet1D(ACTION_DIM, 2 * cfg.state_branch_dim, tuple(cfg.down_dims), cfg.kernel_size,
                                      cfg.n_groups, cfg.step_embed_dim)
        # Optional linear read-out of the condition trained to regress x0 directly (``ModelConfig.aux_regression``).
        self.aux_head = nn.Linear(2 * cfg.state_branch_dim, cfg.horizon * ACTION_DIM) if cfg.aux_regression else None

    def condition(self, img_t: torch.Tensor, img_tk: torch.Tensor, state: torch.Tensor,
                  flow: torch.Tensor | None = None) -> torch.Tensor:
        """Fused feature from images (B, 3, S, S) in [-1, 1] and the normalised state (B, 6); with ``[model]
        chained_flow``, ``flow`` (B, 2, S, S) is the window's chained flow (``WindowDataset`` items carry it)."""
        if self.cfg.chained_flow and flow is None:
            raise ValueError("this policy reads the flow chained through the window's frames: pass flow")
        return self.fusion(self.state_encoder(state), self.pair_encoder(img_t, img_tk, flow))

    def denoise(self, noisy_actions: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x0 estimate (B, k, 6) from noisy actions, timesteps (B,) and a precomputed condition (sampling)."""
        return self.unet(noisy_actions, t, cond)

    def forward(self, noisy_actions: torch.Tensor, t: torch.Tensor, img_t: torch.Tensor, img_tk: torch.Tensor,
                state: torch.Tensor, with_aux: bool = False,
                flow: torch.Tensor | None = None) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor | None]:
        """x0 estimate from noisy actions, timesteps and the raw inputs (one call, as DDP needs in training).

        With ``with_aux`` also the auxiliary head's direct x0 regression from the condition (None without the head).
        """
        cond = self.condition(img_t, img_tk, state, flow)
        x0 = self.unet(noisy_actions, t, cond)
        if not with_aux:
            return x0
        aux = None if self.aux_head is None else self.aux_head(cond).view(len(cond), self.cfg.horizon, ACTION_DIM)
        return x0, aux


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
