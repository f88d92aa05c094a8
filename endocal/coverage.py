"""How much of the field of view the calibration corners cover, and whether they reach its rim.

Lens distortion is largest at the rim of an endoscope's FOV circle; where no corner was seen there, the fitted
polynomial is extrapolated. The coverage is the share of the circle's area within ``radius_px`` of a used corner;
the rim is the outer ring of the circle beyond ``rim_fraction`` of its radius (the whole image and its border band
when there is no circle).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from endocal.camera import CameraModel, FovCircle

if TYPE_CHECKING:
    from endocal.intrinsics import IntrinsicsReport

COVERAGE_RADIUS_PX = 20.0
RIM_FRACTION = 0.85
MIN_RIM_COVERAGE = 0.5


@dataclass(frozen=True)
class FovCoverage:
    """Shares (0..1) of the FOV area and of its rim ring within ``radius_px`` of a used corner."""

    fov: float
    rim: float
    radius_px: float

    def to_dict(self) -> dict[str, float]:
        """``{fov, rim, radius_px}`` as stored in camera.json's report."""
        return {"fov": float(self.fov), "rim": float(self.rim), "radius_px": float(self.radius_px)}


def fov_regions(fov: FovCircle | None, width: int, height: int,
                rim_fraction: float = RIM_FRACTION) -> tuple[np.ndarray, np.ndarray]:
    """Boolean (height, width) masks of the field of view and of its rim ring."""
    v, u = np.mgrid[0:height, 0:width]
    if fov is not None:
        r = np.hypot(u - fov.cx, v - fov.cy)
        return r <= fov.radius, (r <= fov.radius) & (r > rim_fraction * fov.radius)
    band = (1 - rim_fraction) * 0.5 * min(width, height)
    edge = np.minimum(np.minimum(u, width - 1 - u), np.minimum(v, height - 1 - v))
    return np.ones((height, width), bool), edge < band


def fov_coverage(corners: Sequence[np.ndarray], fov: FovCircle | None, image_size: tuple[int, int],
                 radius_px: float = COVERAGE_RADIUS_PX, rim_fraction: float = RIM_FRACTION) -> FovCoverage:
    """Coverage of the FOV (and of its rim) by the corners (each (N, 2) px) of the views used in a calibration.

    A pixel is covered when a corner lies within ``radius_px`` of it: the Euclidean distance transform of the
    corner-pixel map (``cv2.distanceTransform``, exact mask) thresholded at the radius.
    """
    import cv2

    width, height = image_size
    seeds = np.full((height, width), 255, np.uint8)
    points = np.concatenate([np.asarray(c, dtype=np.float64).reshape(-1, 2) for c in corners]) if corners else \
        np.zeros((0, 2))
    pix = np.rint(points).astype(np.int64)
    keep = (pix[:, 0] >= 0) & (pix[:, 0] < width) & (pix[:, 1] >= 0) & (pix[:, 1] < height)
    seeds[pix[keep, 1], pix[keep, 0]] = 0
    distance = cv2.distanceTransform(seeds, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    covered = distance <= radius_px if keep.any() else np.zeros((height, width), bool)
    inside, rim = fov_regions(fov, width, height, rim_fraction)
    return FovCoverage(float(covered[inside].mean()), float(covered[rim].mean()) if rim.any() else 0.0, radius_px)


def add_coverage(report: IntrinsicsReport, camera: CameraModel, corners: Sequence[np.ndarray],
                 min_rim: float = MIN_RIM_COVERAGE) -> FovCoverage:
    """Store the corners' ``fov_coverage`` in ``report.coverage`` and warn (``report.warnings``) when less than
    ``min_rim`` of the rim is covered."""
    coverage = fov_coverage(corners, camera.fov, camera.image_size)
    report.coverage = coverage.to_dict()
    if coverage.rim < min_rim:
        where = "FOV circle" if camera.fov is not None else "image"
        report.warnings.append(
            f"corners cover only {100 * coverage.rim:.0f} % of the rim of the {where} (beyond {RIM_FRACTION:g} of "
            f"its radius; {100 * coverage.fov:.0f} % of the whole): the distortion there is extrapolated; record "
            "views with the board reaching the edge of the image (a ChArUco board lets partial views count)")
    return coverage
