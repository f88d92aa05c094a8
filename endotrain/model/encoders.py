"""Image-pair and state encoders and the residual gated fusion of the motion policy (docs/design.md "The policy").

Every normalisation is per sample (GroupNorm, LayerNorm): the output for one window never depends on the other
windows in its batch, in training or in evaluation.
"""

from __future__ import annotations

import torch
from torch import nn

from endotrain.model.flow import estimators

FLOW_GRID = 4  # cells per side of the flow average that skips to the head


def _norm(channels: int, groups: int) -> nn.GroupNorm:
    return nn.GroupNorm(groups, channels)


class ResBlock(nn.Module):
    """Basic residual block (two 3x3 convs) as in FoundationPose's refiner, with GroupNorm instead of BatchNorm."""

    def __init__(self, channels: int, groups: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(channels, channels, 3, padding=1, bias=False), _norm(channels, groups), nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 3, padding=1, bias=False), _norm(channels, groups),
        )
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(x + self.body(x))


def _conv(c_in: int, c_out: int, kernel: int, groups: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, kernel, stride=2, padding=kernel // 2, bias=False),
                         _norm(c_out, groups), nn.ReLU(inplace=True))


class PairEncoder(nn.Module):
    """Encode ``(I_t, I_{t+k})`` to a visual feature ``v`` after the layout of FoundationPose's refiner (Wen et al.,
    CVPR 2024): a shared stem per image (7x7/2 conv, 3x3/2 conv, two residual blocks), channel concatenation, a joint
    stage (two blocks, 3x3/2 conv, two blocks), global average pooling and a two-layer head (linear, GELU, linear).

    Three options for CPU-sized runs (off by default, as in docs/design.md): ``difference`` feeds the stem each image
    together with the difference image ``I_{t+k} - I_t`` (3 more channels), so the first convolution sees the motion
    directly; ``flow`` adds the dense optical flow from ``I_t`` to ``I_{t+k}`` (2 more channels,
    ``endotrain.model.flow``); ``pooled_size > 1`` average-pools the joint features to that grid and flattens it
    instead of global pooling, keeping where in the image a motion is (forward motion is a radial flow that a global
    mean of local features averages away).
    """

    def __init__(self, stem_widths: tuple[int, int], joint_width: int, out_dim: int, groups: int,
                 difference: bool = False, pooled_size: int = 1, flow: bool = False,
                 flow_estimator: str = "farneback") -> None:
        super().__init__()
        w0, w1 = stem_widths
        self.difference = difference
        self.flow = flow
        self.flow_estimator = flow_estimator
        flow_channels = 2 * len(estimators(flow_estimator)) if flow else 0
        self.stem = nn.Sequential(_conv(3 + 3 * difference + flow_channels, w0, 7, groups), _conv(w0, w1, 3, groups),
                                  ResBlock(w1, groups), ResBlock(w1, groups))
        self.joint = nn.Sequential(ResBlock(2 * w1, groups), ResBlock(2 * w1, groups),
                                   _conv(2 * w1, joint_width, 3, groups),
                                   ResBlock(joint_width, groups), ResBlock(joint_width, groups))
        self.pool = nn.AdaptiveAvgPool2d(pooled_size)
        # With the flow, its average over a FLOW_GRID x FLOW_GRID grid also skips straight to the head: camera motion
        # is close to a linear function of it (rotation and sideways motion: a shift; advancing: an expansion).
        head_in = joint_width * pooled_size**2 + flow_channels * FLOW_GRID**2
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(head_in, out_dim), nn.GELU(), nn.Linear(out_dim, out_dim))

    def forward(self, img_t: torch.Tensor, img_tk: torch.Tensor, flow: torch.Tensor | None = None) -> torch.Tensor:
        """Images (B, 3, S, S) scaled to [-1, 1] -> (B, out_dim). With the flow input, ``flow`` (B, 2, S, S) gives
        it ready-made (the chained flow); without it the flow is measured between the two images."""
        both = torch.cat([img_t, img_tk], dim=0)
        extra = []
        if self.difference:
            extra.append(img_tk - img_t)
        if not self.flow:
            flow = None
        elif flow is None:
            from endotrain.model.flow import flow_channels

            flow = flow_channels(img_t, img_tk, self.flow_estimator)
        if flow is not None:
            flow = flow.to(dtype=img_t.dtype).flatten(1, -3)  # both estimators: (B, 2, 2, S, S) -> (B, 4, S, S)
            extra.append(flow)
        if extra:
            pair = torch.cat(extra, dim=1)
            both = torch.cat([both, torch.cat([pair, pair], dim=0)], dim=1)
        both = self.stem(both)  # shared weights: one pass over both images
        source, target = both.chunk(2, dim=0)
        features = self.pool(self.joint(torch.cat([source, target], dim=1))).flatten(1)
        if flow is not None:
            features = torch.cat([features, nn.functional.adaptive_avg_pool2d(flow, FLOW_GRID).flatten(1)], dim=1)
        return self.head(features)


class StateEncoder(nn.Module):
    """Encode the normalised 6D state ``[rotvec, t]`` with separate rotation and translation branches (CDPN, Li et
    al. ICCV 2019; PoseInsert): MLP + LayerNorm + GELU each, concatenated to ``s`` of length ``2 * dim``.
    """

    def __init__(self, dim: int) -> None:
        super().__init__()

        def branch() -> nn.Sequential:
            return nn.Sequential(nn.Linear(3, dim), nn.LayerNorm(dim), nn.GELU(),
                                 nn.Linear(dim, dim), nn.LayerNorm(dim), nn.GELU())

        self.rotation = branch()
        self.translation = branch()

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.rotation(state[:, :3]), self.translation(state[:, 3:6])], dim=1)


class GatedFusion(nn.Module):
    """PoseInsert's residual gating: ``fused = s + sigmoid(W_g s) * ReLU(LN(W_c v))``."""

    def __init__(self, state_dim: int, visual_dim: int) -> None:
        super().__init__()
        self.gate = nn.Linear(state_dim, state_dim)
        self.project = nn.Linear(visual_dim, state_dim)
        self.norm = nn.LayerNorm(state_dim)

    def forward(self, s: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        return s + torch.sigmoid(self.gate(s)) * torch.relu(self.norm(self.project(v)))
