"""Realism figures of endoscopy frames: the image statistics that separate real sinus endoscopy from a toy render.

Definitions (issue 12, measured on 381 real in-vivo sinus frames; all on 160 x 160 frames cropped to the FOV circle,
grey = BT.601 luma, statistics over the FOV pixels):

* texture: mean 3x3 Sobel gradient magnitude per frame (``endocal.scores.texture_score``), its p5 / p50 / p95 and
  the share of frames inside the real p5-p95 band [24.5, 35.0];
* dark share: share of FOV pixels darker than 30 (shadowed crevices), mean over frames;
* glint frames: share of frames with any FOV pixel >= 235 (a specular highlight or a washed-out spot);
* R/G: mean red over mean green channel of all FOV pixels;
* SIFT pairs: frames (t, t + 4) of one sequence, OpenCV SIFT, Lowe's ratio test at 0.8, RANSAC fundamental matrix
  at 1 px; the share of pairs with fewer than 15 inliers (fewer than 8 matches count as failed);
* SIFT keypoints per frame: p5 / p50 / p95.

``REAL`` holds the real figures; ``TARGETS`` the bands a simulated session must reach. The texture score is a mean
per pixel and SIFT finds more at more pixels, so frames of another size are compared at ``REALISM_SIZE``
(``realism_figures`` resizes them).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, fields

import numpy as np

from endocal.scores import texture_score

TEXTURE_BAND = (24.5, 35.0)
DARK_LEVEL = 30
GLINT_LEVEL = 235
PAIR_GAP = 4
RATIO_TEST = 0.8
RANSAC_PX = 1.0
MIN_INLIERS = 15


@dataclass(frozen=True)
class RealismFigures:
    """The realism table of a set of frames (shares in [0, 1]; see the module docstring for definitions)."""

    frames: int
    texture_p5: float
    texture_p50: float
    texture_p95: float
    texture_in_band: float
    dark_share: float
    glint_frames: float
    red_green: float
    pairs: int
    pairs_below_15: float
    keypoints_p5: float
    keypoints_p50: float
    keypoints_p95: float

    def as_dict(self) -> dict[str, float]:
        """Field name -> value."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


REAL = RealismFigures(frames=381, texture_p5=24.5, texture_p50=30.6, texture_p95=35.0, texture_in_band=0.9,
                      dark_share=0.125, glint_frames=0.72, red_green=1.6, pairs=377, pairs_below_15=0.97,
                      keypoints_p5=7, keypoints_p50=14, keypoints_p95=21)
TARGETS: dict[str, tuple[float, float]] = {"texture_in_band": (0.70, 1.0), "dark_share": (0.06, 0.25),
                                           "glint_frames": (0.45, 0.95), "pairs_below_15": (0.80, 0.99)}

LABELS = {
    "frames": "frames", "texture_p5": "texture p5", "texture_p50": "texture p50", "texture_p95": "texture p95",
    "texture_in_band": "frames with texture in [24.5, 35.0]", "dark_share": "FOV pixels darker than 30, mean",
    "glint_frames": "frames with a glint (any pixel >= 235)", "red_green": "red / green mean ratio",
    "pairs": "SIFT pairs (t, t+4)", "pairs_below_15": "pairs below 15 F-matrix inliers",
    "keypoints_p5": "SIFT keypoints p5", "keypoints_p50": "SIFT keypoints p50", "keypoints_p95": "SIFT keypoints p95",
}
SHARES = ("texture_in_band", "dark_share", "glint_frames", "pairs_below_15")


def pair_inliers(kp_a: tuple, kp_b: tuple) -> int:
    """RANSAC fundamental-matrix inliers (1 px) of two frames' SIFT ``(keypoints, descriptors)`` after the 0.8
    ratio test; 0 when fewer than 8 matches survive."""
    import cv2

    (pts_a, desc_a), (pts_b, desc_b) = kp_a, kp_b
    if desc_a is None or desc_b is None or len(pts_a) < 2 or len(pts_b) < 2:
        return 0
    good = [m for m, n in (p for p in cv2.BFMatcher().knnMatch(desc_a, desc_b, k=2) if len(p) == 2)
            if m.distance < RATIO_TEST * n.distance]
    if len(good) < 8:
        return 0
    a = np.float32([pts_a[m.queryIdx] for m in good])
    b = np.float32([pts_b[m.trainIdx] for m in good])
    F, inliers = cv2.findFundamentalMat(a, b, cv2.FM_RANSAC, RANSAC_PX, 0.99)
    return 0 if F is None or inliers is None else int(inliers.sum())


@dataclass
class _Accumulator:
    texture: list[float]
    dark: list[float]
    glint: list[bool]
    red: float
    green: float
    pixels: int
    keypoints: list[int]
    inliers: list[int]


REALISM_SIZE = 160


def realism_figures(sequences: Iterable[np.ndarray], mask: np.ndarray, rgb: bool = True) -> RealismFigures:
    """The realism table of frame sequences: each an (N, S, S, 3) uint8 stack (RGB, or BGR with ``rgb=False``)
    already cropped to the FOV; ``mask`` (S, S) bool is the FOV. Frames of another size than ``REALISM_SIZE`` are
    resized to it (area averaging; the mask keeps the pixels at least half inside), where the figures are defined."""
    import cv2

    mask = np.asarray(mask, bool)
    size = (REALISM_SIZE, REALISM_SIZE)
    resize = mask.shape != size
    if resize:
        mask = cv2.resize(mask.astype(np.float32), size, interpolation=cv2.INTER_AREA) >= 0.5
    mask_u8 = mask.astype(np.uint8)
    sift = cv2.SIFT_create()
    acc = _Accumulator([], [], [], 0.0, 0.0, 0, [], [])
    red, green = (0, 1) if rgb else (2, 1)
    for frames in sequences:
        feats = []
        for image in frames:
            if resize:
                image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
            gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY if rgb else cv2.COLOR_BGR2GRAY)
            inside = gray[mask]
            acc.texture.append(texture_score(image[..., ::-1] if rgb else image, mask))
            acc.dark.append(float(np.mean(inside < DARK_LEVEL)))
            acc.glint.append(bool(inside.max(initial=0) >= GLINT_LEVEL))
            acc.red += float(image[..., red][mask].sum())
            acc.green += float(image[..., green][mask].sum())
            acc.pixels += int(mask.sum())
            keypoints, desc = sift.detectAndCompute(gray, mask_u8)
            feats.append((np.float32([k.pt for k in keypoints]).reshape(-1, 2), desc))
            acc.keypoints.append(len(keypoints))
        acc.inliers += [pair_inliers(feats[t], feats[t + PAIR_GAP]) for t in range(len(feats) - PAIR_GAP)]
    return _summarise(acc)


def _summarise(acc: _Accumulator) -> RealismFigures:
    texture = np.asarray(acc.texture, np.float64)
    keypoints = np.asarray(acc.keypoints, np.float64)
    inliers = np.asarray(acc.inliers)
    nan = float("nan")

    def pct(x: np.ndarray, q: float) -> float:
        return float(np.percentile(x, q)) if x.size else nan

    return RealismFigures(
        frames=len(texture), texture_p5=pct(texture, 5), texture_p50=pct(texture, 50), texture_p95=pct(texture, 95),
        texture_in_band=float(np.mean((texture >= TEXTURE_BAND[0]) & (texture <= TEXTURE_BAND[1])))
        if texture.size else nan,
        dark_share=float(np.mean(acc.dark)) if acc.dark else nan,
        glint_frames=float(np.mean(acc.glint)) if acc.glint else nan,
        red_green=acc.red / acc.green if acc.green > 0 else nan,
        pairs=len(inliers), pairs_below_15=float(np.mean(inliers < MIN_INLIERS)) if inliers.size else nan,
        keypoints_p5=pct(keypoints, 5), keypoints_p50=pct(keypoints, 50), keypoints_p95=pct(keypoints, 95))


def format_value(name: str, value: float) -> str:
    """A figure as the realism table prints it (shares in percent)."""
    if name in ("frames", "pairs"):
        return str(int(value))
    return f"{100 * value:.1f} %" if name in SHARES else f"{value:.2f}" if name == "red_green" else f"{value:.1f}"


def meets_targets(figures: RealismFigures) -> dict[str, bool]:
    """For each target figure, whether it lies in its band."""
    return {name: lo <= getattr(figures, name) <= hi for name, (lo, hi) in TARGETS.items()}


def realism_rows(columns: list[RealismFigures], reference: RealismFigures = REAL) -> list[tuple[str, ...]]:
    """Table rows (label, one value per column, the reference value) of the realism figures."""
    return [(LABELS[name], *(format_value(name, getattr(c, name)) for c in columns),
             format_value(name, getattr(reference, name))) for name in LABELS]
