"""Per-frame robustness scores used by the dataset and the paper's quartile bins.

* texture: mean Sobel gradient magnitude over the valid field-of-view pixels of the grey image (0-255 scale);
* brightness: mean grey level over the same pixels. Illumination change over a window of w frames is
  ``|brightness[t + w] - brightness[t]|``.

``FovScores`` computes both for many frames of one mask (the dataset build's per-frame path); it equals
``texture_score`` and ``brightness_score`` to within float32 rounding.
"""

from __future__ import annotations

import numpy as np


def _gray(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3:
        # ITU-R BT.601 luma on BGR channel order (OpenCV's), as cv2.cvtColor(..., COLOR_BGR2GRAY).
        return image[..., 0] * 0.114 + image[..., 1] * 0.587 + image[..., 2] * 0.299
    return image.astype(np.float64)


def _inner(mask: np.ndarray) -> np.ndarray:
    """The mask eroded by 3x3 (uint8): the pixels whose Sobel neighbourhood lies inside it, so the FOV rim (a strong
    artificial edge) never counts as texture."""
    import cv2

    # Outside the image counts as outside the mask: a disc cut by the image's edge keeps no border pixel, whose
    # Sobel would read a reflected neighbourhood.
    return cv2.erode(np.asarray(mask).astype(np.uint8), np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT,
                     borderValue=0)


def _sobel_magnitude(gray: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """The 3x3 Sobel gradient magnitude of a float32 image, into ``out`` (64-byte aligned; allocated when None)."""
    import cv2

    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
    # cv2.magnitude computes the elements before its output's first 32-byte boundary without SIMD, which rounds a
    # few of them differently: an output at a fixed alignment makes the score the same on every run.
    return cv2.magnitude(gx, gy, _aligned_empty(gx.shape) if out is None else out)


def _aligned_empty(shape: tuple[int, ...], align: int = 64) -> np.ndarray:
    """An uninitialised float32 array whose data starts on an ``align``-byte boundary."""
    size = int(np.prod(shape)) * 4
    raw = np.empty(size + align, np.uint8)
    start = -raw.ctypes.data % align
    return raw[start:start + size].view(np.float32).reshape(shape)


def texture_score(image: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean 3x3 Sobel gradient magnitude over ``mask`` (pixels whose 3x3 neighbourhood is inside the mask)."""
    mag = _sobel_magnitude(_gray(image).astype(np.float32))
    if mask is None:
        return float(mag[1:-1, 1:-1].mean())
    inner = _inner(mask).astype(bool)
    return float(mag[inner].mean()) if inner.any() else 0.0


def brightness_score(image: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean grey level (0-255) over ``mask`` (boolean or 0/1)."""
    gray = _gray(image)
    # A 0/1 uint8 mask would index rows 0 and 1, not select pixels.
    return float(gray[np.asarray(mask, bool)].mean()) if mask is not None else float(gray.mean())


class FovScores:
    """Texture and brightness of many BGR uint8 frames over one FOV mask, with the masks prepared once.

    Same definitions as ``texture_score`` / ``brightness_score``. The grey image is set to 0 outside the mask and the
    gradient to 0 on the ring along the mask's edge that is not inner (the pixels given by flat indices prepared
    once); outside the mask dilated by 3x3 the gradient of such an image is 0, so each mean is a whole-image sum
    (``cv2.sumElems``, double accumulation) over the mask's count: equal to ``cv2.mean`` with the mask to double
    rounding (so to within float32 rounding of the definitions), at a fraction of its cost. With ``zero_outside``
    the frames are trusted to be 0 outside the mask already (as the dataset build's undistorted frames are), which
    saves the first step. One instance serves one thread at a time (it reuses its gradient buffer).
    """

    def __init__(self, mask: np.ndarray, zero_outside: bool = False) -> None:
        import cv2

        self.mask = np.asarray(mask).astype(np.uint8)
        self.inner = _inner(mask)
        ring = (cv2.dilate(self.mask, np.ones((3, 3), np.uint8)) > 0) & (self.inner == 0)
        self._ring = np.flatnonzero(ring)
        self._outside = np.flatnonzero(self.mask == 0)[:0 if zero_outside else None]
        self._counts = (int(np.count_nonzero(self.mask)), int(np.count_nonzero(self.inner)))
        self._magnitude = _aligned_empty(self.mask.shape)

    def __getstate__(self) -> dict:
        # A copy of the buffer would lose its alignment (unpickled in a build worker): each process makes its own.
        return {k: v for k, v in self.__dict__.items() if k != "_magnitude"}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._magnitude = _aligned_empty(self.mask.shape)

    def __call__(self, image_bgr: np.ndarray) -> tuple[float, float]:
        """``(texture, brightness)`` of one (H, W, 3) uint8 BGR image of the mask's size."""
        import cv2

        gray = cv2.cvtColor(image_bgr.astype(np.float32), cv2.COLOR_BGR2GRAY)
        # Only the inner pixels' gradients count, and their 3x3 neighbourhoods lie inside the mask: zeroing the grey
        # image outside it changes none of them.
        gray.ravel()[self._outside] = 0.0
        magnitude = _sobel_magnitude(gray, self._magnitude)
        magnitude.ravel()[self._ring] = 0.0
        n_mask, n_inner = self._counts
        texture = cv2.sumElems(magnitude)[0] / n_inner if n_inner else 0.0
        brightness = cv2.sumElems(gray)[0] / n_mask if n_mask else float("nan")
        return float(texture), float(brightness)
