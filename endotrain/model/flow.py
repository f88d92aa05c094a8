"""Dense optical flow between the two frames of a window, as extra input channels of the pair encoder.

A fixed (parameter-free) preprocessing layer: Farneback's polynomial-expansion flow (G. Farneback, "Two-frame motion
estimation based on polynomial expansion", SCIA 2003; ``cv2.calcOpticalFlowFarneback``) from ``I_t`` to
``I_{t+k}`` on the grey images at the model's size. Camera rotation shows as a near-uniform flow, advancing as a
radial one; handing the encoder these fields saves it from discovering motion detectors from scratch, which the
`tiny` preset cannot do in minutes of CPU training. The flow is computed on the CPU from the same (possibly
augmented) images the encoder sees, so every augmentation stays exact; it carries no gradient.
"""

from __future__ import annotations

import numpy as np
import torch

# Flow in pixels is divided by this share of the image side, so typical values are around +-1.
FLOW_SCALE = 0.05


def farneback_flow(img_t: np.ndarray, img_tk: np.ndarray) -> np.ndarray:
    """Flow (B, S, S, 2) in pixels from uint8 RGB images (B, S, S, 3) ``img_t`` to ``img_tk``."""
    import cv2

    size = img_t.shape[1]
    window = max(5, size // 8)
    out = np.empty(img_t.shape[:3] + (2,), np.float32)
    for i in range(len(img_t)):
        a = cv2.cvtColor(img_t[i], cv2.COLOR_RGB2GRAY)
        b = cv2.cvtColor(img_tk[i], cv2.COLOR_RGB2GRAY)
        out[i] = cv2.calcOpticalFlowFarneback(a, b, None, 0.5, 3, window, 3, 5, 1.1, 0)
    return out


def flow_channels(img_t: torch.Tensor, img_tk: torch.Tensor) -> torch.Tensor:
    """Scaled flow (B, 2, S, S) on the images' device from images (B, 3, S, S) in [-1, 1]."""

    def to_uint8(x: torch.Tensor) -> np.ndarray:
        return x.detach().float().add(1.0).mul(127.5).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1) \
            .cpu().numpy()

    flow = farneback_flow(to_uint8(img_t), to_uint8(img_tk)) / (FLOW_SCALE * img_t.shape[-1])
    return torch.from_numpy(flow).permute(0, 3, 1, 2).to(device=img_t.device, dtype=img_t.dtype)
