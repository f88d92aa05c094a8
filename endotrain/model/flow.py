"""Dense optical flow between the two frames of a window, as extra input channels of the pair encoder.

A fixed (parameter-free) preprocessing layer: Farneback's polynomial-expansion flow (G. Farneback, "Two-frame motion
estimation based on polynomial expansion", SCIA 2003; ``cv2.calcOpticalFlowFarneback``), or with ``[model]
flow_estimator = "dis"`` OpenCV's DIS flow, from ``I_t`` to ``I_{t+k}`` on the grey images at the model's size.
Camera rotation shows as a near-uniform flow, advancing as a radial one; handing the encoder these fields saves it
from discovering motion detectors from scratch, which the `tiny` preset cannot do in minutes of CPU training. The
flow is computed on the CPU from the same (possibly augmented) images the encoder sees, so every augmentation stays
exact; it carries no gradient. With ``[model] chained_flow`` the flow is instead chained through the window's
intermediate frames (``chained_flow``), computed by the data loader, which alone has those frames.
"""

from __future__ import annotations

import numpy as np
import torch

# Flow in pixels is divided by this share of the image side, so typical values are around +-1.
FLOW_SCALE = 0.05


def estimators(flow_estimator: str) -> tuple[str, ...]:
    """The flows ``[model] flow_estimator`` feeds the encoder, in channel order: ``both`` is Farneback's, then DIS's
    (they fail on different views: DIS locks onto a film on the lens, Farneback onto the lamp's shading)."""
    return ("farneback", "dis") if flow_estimator == "both" else (flow_estimator,)


def pair_flow(grey_a: np.ndarray, grey_b: np.ndarray, estimator: str = "farneback") -> np.ndarray:
    """Flow (S, S, 2) in pixels between uint8 grey images at the model's size: Farneback with a window of an eighth
    of the side, or DIS (Kroeger et al., "Fast optical flow using dense inverse search", ECCV 2016; OpenCV's medium
    preset)."""
    import cv2

    if estimator == "dis":
        return cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM).calc(grey_a, grey_b, None)
    return cv2.calcOpticalFlowFarneback(grey_a, grey_b, None, 0.5, 3, max(5, grey_a.shape[0] // 8), 3, 5, 1.1, 0)


def two_frame_flow(img_t: np.ndarray, img_tk: np.ndarray, estimator: str = "farneback") -> np.ndarray:
    """Flow (B, S, S, 2) in pixels from uint8 RGB images (B, S, S, 3) ``img_t`` to ``img_tk`` (``pair_flow``);
    with ``both`` estimators (B, 2, S, S, 2)."""
    import cv2

    names = estimators(estimator)
    out = np.empty((len(img_t), len(names)) + img_t.shape[1:3] + (2,), np.float32)
    for i in range(len(img_t)):
        a, b = cv2.cvtColor(img_t[i], cv2.COLOR_RGB2GRAY), cv2.cvtColor(img_tk[i], cv2.COLOR_RGB2GRAY)
        for j, name in enumerate(names):
            out[i, j] = pair_flow(a, b, name)
    return out[:, 0] if len(names) == 1 else out


def step_flows(frames: np.ndarray, estimator: str = "farneback") -> np.ndarray:
    """Flows (n - 1, S, S, 2) in pixels between neighbouring uint8 RGB frames (n, S, S, 3) (``pair_flow``)."""
    import cv2

    grey = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames]
    out = np.empty((len(frames) - 1,) + frames.shape[1:3] + (2,), np.float32)
    for i, (a, b) in enumerate(zip(grey[:-1], grey[1:], strict=True)):
        out[i] = pair_flow(a, b, estimator)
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


def chained_flow(frames: np.ndarray, estimator: str = "farneback") -> np.ndarray:
    """Flow (S, S, 2) in pixels from the first to the last of uint8 RGB frames (n, S, S, 3), chained through the
    ones between: ``compose_flows(step_flows(frames, estimator))``; with ``both`` estimators (2, S, S, 2).

    Over a window of k frames the displacement of each step is small, so every step stays within the estimator's
    reach, and a point hidden by the end of the window is still followed while it is visible. On the simulated
    sinus sessions this cuts the flow's mean error against the true image motion by a quarter to a third, and the
    flow carries more of the window's motion (benchmarks/bench_flow_truth.py, docs/tuning.md).
    """
    flows = [compose_flows(step_flows(frames, name)) for name in estimators(estimator)]
    return flows[0] if len(flows) == 1 else np.stack(flows)


def scaled_flow(flow_px: np.ndarray) -> np.ndarray:
    """Flow (..., S, S, 2) in pixels as the encoder's input channels (..., 2, S, S): divided by ``FLOW_SCALE * S``
    (with both estimators (..., 2, 2, S, S): the encoder stacks the two fields' channels)."""
    return np.moveaxis(flow_px / (FLOW_SCALE * flow_px.shape[-2]), -1, -3).astype(np.float32)


def flow_channels(img_t: torch.Tensor, img_tk: torch.Tensor, estimator: str = "farneback") -> torch.Tensor:
    """Scaled flow (B, 2, S, S) on the images' device from images (B, 3, S, S) in [-1, 1]."""

    def to_uint8(x: torch.Tensor) -> np.ndarray:
        return x.detach().float().add(1.0).mul(127.5).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1) \
            .cpu().numpy()

    flow = scaled_flow(two_frame_flow(to_uint8(img_t), to_uint8(img_tk), estimator))
    return torch.from_numpy(flow).to(device=img_t.device, dtype=img_t.dtype)
