"""Dense optical flow between the two frames of a window, as extra input channels of the pair encoder.

A fixed (parameter-free) preprocessing layer: Farneback's polynomial-expansion flow (G. Farneback, "Two-frame motion
estimation based on polynomial expansion", SCIA 2003; ``cv2.calcOpticalFlowFarneback``) from ``I_t`` to
``I_{t+k}`` on the grey images at the model's size. Camera rotation shows as a near-uniform flow, advancing as a
radial one; handing the encoder these fields saves it from discovering motion detectors from scratch, which the
`tiny` preset cannot do in minutes of CPU training. The flow is computed on the CPU from the same (possibly
augmented) images the encoder sees, so every augmentation stays exact; it carries no gradient. With ``[model]
chained_flow`` the flow is instead chained through the window's intermediate frames (``chained_flow``), computed
by the data loader, which alone has those frames.
"""

from __future__ import annotations

import numpy as np
import torch

# Flow in pixels is divided by this share of the image side, so typical values are around +-1.
FLOW_SCALE = 0.05


def _farneback(grey_a: np.ndarray, grey_b: np.ndarray) -> np.ndarray:
    """Farneback flow (S, S, 2) in pixels between uint8 grey images at the model's size, its window an eighth of it."""
    import cv2

    return cv2.calcOpticalFlowFarneback(grey_a, grey_b, None, 0.5, 3, max(5, grey_a.shape[0] // 8), 3, 5, 1.1, 0)


def farneback_flow(img_t: np.ndarray, img_tk: np.ndarray) -> np.ndarray:
    """Flow (B, S, S, 2) in pixels from uint8 RGB images (B, S, S, 3) ``img_t`` to ``img_tk``."""
    import cv2

    out = np.empty(img_t.shape[:3] + (2,), np.float32)
    for i in range(len(img_t)):
        out[i] = _farneback(cv2.cvtColor(img_t[i], cv2.COLOR_RGB2GRAY), cv2.cvtColor(img_tk[i], cv2.COLOR_RGB2GRAY))
    return out


def step_flows(frames: np.ndarray) -> np.ndarray:
    """Farneback flows (n - 1, S, S, 2) in pixels between neighbouring uint8 RGB frames (n, S, S, 3), with the
    settings ``farneback_flow`` uses at this size."""
    import cv2

    grey = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames]
    out = np.empty((len(frames) - 1,) + frames.shape[1:3] + (2,), np.float32)
    for i, (a, b) in enumerate(zip(grey[:-1], grey[1:], strict=True)):
        out[i] = _farneback(a, b)
    return out


def compose_flows(steps: np.ndarray) -> np.ndarray:
    """Flow (S, S, 2) from the first frame to the last of consecutive step flows (n, S, S, 2): each pixel followed
    along the steps, ``F_0n(x) = F_01(x) + F_1n(x + F_01(x))`` (bilinear look-up, edges replicated)."""
    import cv2

    size = steps.shape[1]
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float32)
    start = np.stack([xs, ys], -1)
    position = start.copy()
    for step in steps:
        position += cv2.remap(step, position[..., 0], position[..., 1], cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE)
    return position - start


def chained_flow(frames: np.ndarray) -> np.ndarray:
    """Flow (S, S, 2) in pixels from the first to the last of uint8 RGB frames (n, S, S, 3), chained through the
    ones between: ``compose_flows(step_flows(frames))``.

    Over a window of k frames the displacement of each step is small, so every step stays within the estimator's
    reach, and a point hidden by the end of the window is still followed while it is visible. On the simulated
    sinus sessions this cuts the flow's mean error against the true image motion by a quarter to a third, and the
    flow carries more of the window's motion (benchmarks/bench_flow_truth.py, docs/tuning.md).
    """
    return compose_flows(step_flows(frames))


def scaled_flow(flow_px: np.ndarray) -> np.ndarray:
    """Flow (..., S, S, 2) in pixels as the encoder's input channels (..., 2, S, S): divided by ``FLOW_SCALE * S``."""
    return np.moveaxis(flow_px / (FLOW_SCALE * flow_px.shape[-2]), -1, -3).astype(np.float32)


def flow_channels(img_t: torch.Tensor, img_tk: torch.Tensor) -> torch.Tensor:
    """Scaled flow (B, 2, S, S) on the images' device from images (B, 3, S, S) in [-1, 1]."""

    def to_uint8(x: torch.Tensor) -> np.ndarray:
        return x.detach().float().add(1.0).mul(127.5).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1) \
            .cpu().numpy()

    flow = scaled_flow(farneback_flow(to_uint8(img_t), to_uint8(img_tk)))
    return torch.from_numpy(flow).to(device=img_t.device, dtype=img_t.dtype)
