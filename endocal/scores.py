"""Per-frame robustness scores used by the dataset and the paper's quartile bins.

* texture: mean Sobel gradient magnitude over the valid field-of-view pixels of the grey image (0-255 scale);
* brightness: mean grey level over the same pixels. Illumination change over a window of w frames is
  ``|brightness[t + w] - brightness[t]|``.
"""

from __future__ import annotations

import numpy as np


def _gray(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3:
        # ITU-R BT.601 luma on BGR channel order (OpenCV's), as cv2.cvtColor(..., COLOR_BGR2GRAY).
        return image[..., 0] * 0.114 + image[..., 1] * 0.587 + image[..., 2] * 0.299
    return image.astype(np.float64)


def texture_score(image: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean 3x3 Sobel gradient magnitude over ``mask`` (pixels whose 3x3 neighbourhood is inside the mask)."""
    import cv2

    gray = _gray(image).astype(np.float32)
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.sqrt(gx * gx + gy * gy)
    if mask is None:
        return float(mag[1:-1, 1:-1].mean())
    # Erode so the FOV rim (a strong artificial edge) never counts as texture.
    inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    return float(mag[inner].mean()) if inner.any() else 0.0


def brightness_score(image: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean grey level (0-255) over ``mask``."""
    gray = _gray(image)
    return float(gray[mask].mean()) if mask is not None else float(gray.mean())


def illumination_change(brightness: np.ndarray, w: int) -> np.ndarray:
    """``|b[t + w] - b[t]|`` for every t with t + w in range: shape (N - w,)."""
    b = np.asarray(brightness, dtype=np.float64)
    return np.abs(b[w:] - b[:-w])
