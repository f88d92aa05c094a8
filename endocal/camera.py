"""Camera models (pinhole with radial-tangential distortion, and fisheye), projection, undistortion, FOV circle.

Both lens models follow OpenCV's definitions exactly, so a camera.json written here round-trips through
``cv2.calibrateCamera`` / ``cv2.fisheye.calibrate`` parameters:

* ``pinhole``: distortion ``[k1, k2, p1, p2, k3]`` (Brown-Conrady as in OpenCV's ``projectPoints``).
* ``fisheye``: distortion ``[k1, k2, k3, k4]`` (Kannala-Brandt equidistant polynomial as in ``cv2.fisheye``).

Projection is implemented in NumPy (used by the simulator's renderer and the undistortion maps); unprojection of
pixels uses OpenCV's iterative solvers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from endocal.artifacts import header, read_json, write_json
from endocal.errors import EndoError
from endocal.textfile import cv_path
from endocal.validation import check_camera

CAMERA_SCHEMA = "endo.camera"
CAMERA_SCHEMA_VERSION = 1
MODELS = ("pinhole", "fisheye")
# The lit region's boundary is a disc's when its median distance from the fitted circle is within this share of the
# radius (``fit_fov_circle``): a lit square's is 10 %, a capped scope's glint 14 %, a pixel disc's of radius 16 px
# 1.6 %, a fisheye calibration video's FOV cut by the image's top and bottom 0.1 %.
DISC_ROUNDNESS = 0.03


@dataclass(frozen=True)
class FovCircle:
    """The endoscope's circular field of view in image pixels."""

    cx: float
    cy: float
    radius: float

    def mask(self, width: int, height: int) -> np.ndarray:
        """Boolean (height, width) mask of pixels inside the circle."""
        v, u = np.mgrid[0:height, 0:width]
        return (u - self.cx) ** 2 + (v - self.cy) ** 2 <= self.radius**2


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics of one camera: lens model, 3x3 K, distortion, image size (width, height), optional FOV circle."""

    model: str
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray
    fov: FovCircle | None = None
    extra: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise EndoError(f"unknown camera model {self.model!r}; choose one of {', '.join(MODELS)}")
        n = 5 if self.model == "pinhole" else 4
        dist = np.zeros(n)
        given = np.asarray(self.dist, dtype=np.float64).ravel()
        if given.size > n and np.any(given[n:] != 0):
            raise EndoError(f"{self.model} model takes {n} distortion coefficients, got {given.size}")
        dist[: min(n, given.size)] = given[:n]
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "K", np.asarray(self.K, dtype=np.float64).reshape(3, 3))
        # Neither of OpenCV's models reads K[0, 1] (cv2.fisheye keeps skew in a separate alpha), so a K with skew
        # would project differently here and in OpenCV.
        if self.K[0, 1] != 0:
            raise EndoError(f"K has skew {self.K[0, 1]:g}; OpenCV's {self.model} model has none, set K[0][1] to 0")

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return (self.width, self.height)

    fx = property(lambda self: float(self.K[0, 0]), doc="Focal length along x (px).")
    fy = property(lambda self: float(self.K[1, 1]), doc="Focal length along y (px).")
    cx = property(lambda self: float(self.K[0, 2]), doc="Principal point x (px).")
    cy = property(lambda self: float(self.K[1, 2]), doc="Principal point y (px).")

    def distort_normalized(self, xyz: np.ndarray) -> np.ndarray:
        """Distorted normalised image coordinates (..., 2) of camera-frame rays/points (..., 3), before K."""
        xyz = np.asarray(xyz, dtype=np.float64)
        X, Y, Z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
        if self.model == "pinhole":
            with np.errstate(divide="ignore", invalid="ignore"):
                x, y = X / Z, Y / Z
            k1, k2, p1, p2, k3 = self.dist
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            return np.stack([xd, yd], -1)
        k1, k2, k3, k4 = self.dist
        rxy = np.hypot(X, Y)
        theta = np.arctan2(rxy, Z)
        t2 = theta * theta
        theta_d = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(rxy > 1e-12, theta_d / rxy, 1.0 / np.where(Z == 0, 1.0, Z))
        return np.stack([X * scale, Y * scale], -1)

    def project(self, points_camera: np.ndarray) -> np.ndarray:
        """Pixel coordinates (..., 2) of points (..., 3) in the camera frame (OpenCV axes, z forward)."""
        xd = self.distort_normalized(points_camera)
        u = self.K[0, 0] * xd[..., 0] + self.K[0, 1] * xd[..., 1] + self.K[0, 2]
        v = self.K[1, 1] * xd[..., 1] + self.K[1, 2]
        return np.stack([u, v], -1)

    def unproject(self, pixels: np.ndarray) -> np.ndarray:
        """Unit ray directions (N, 3) in the camera frame for pixels (N, 2) (inverse of ``project``)."""
        import cv2

        pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        if self.model == "pinhole":
            xy = cv2.undistortPoints(pts, self.K, self.dist, criteria=(3, 100, 1e-12)).reshape(-1, 2)
            rays = np.concatenate([xy, np.ones((len(xy), 1))], 1)
        else:
            # Solve theta_d = theta * poly(theta^2) by Newton on the distorted radius; valid beyond 90 degrees too.
            Kinv = np.linalg.inv(self.K)
            xd = (np.concatenate([pts.reshape(-1, 2), np.ones((len(pts), 1))], 1) @ Kinv.T)[:, :2]
            theta_d = np.hypot(xd[:, 0], xd[:, 1])
            theta = theta_d.copy()
            k1, k2, k3, k4 = self.dist
            for _ in range(50):
                t2 = theta * theta
                f = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - theta_d
                df = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
                theta = theta - f / df
            phi = np.arctan2(xd[:, 1], xd[:, 0])
            rays = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], 1)
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def with_fov(self, fov: FovCircle | None) -> CameraModel:
        """A copy with the field-of-view circle replaced."""
        return CameraModel(self.model, self.width, self.height, self.K, self.dist, fov, dict(self.extra))

    # ---- persistence -------------------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """The ``camera`` block of camera.json (docs/artifacts.md)."""
        return {
            "model": self.model,
            "image_size": [self.width, self.height],
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
            "fov_circle": None if self.fov is None else [self.fov.cx, self.fov.cy, self.fov.radius],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CameraModel:
        """A camera from the ``camera`` block of camera.json (inverse of ``to_dict``)."""
        fov = d.get("fov_circle")
        return cls(
            model=d["model"],
            width=int(d["image_size"][0]),
            height=int(d["image_size"][1]),
            K=np.asarray(d["K"], dtype=np.float64),
            dist=np.asarray(d["dist"], dtype=np.float64),
            fov=None if fov is None else FovCircle(*map(float, fov)),
        )

    def save(self, path: str | Path, report: dict[str, Any] | None = None, config: dict[str, Any] | None = None,
             inputs: dict[str, str | Path] | None = None, force: bool = True) -> Path:
        """Write camera.json (atomic): header, the camera, and an optional calibration report."""
        doc = header(CAMERA_SCHEMA, CAMERA_SCHEMA_VERSION, config, inputs)
        doc["camera"] = self.to_dict()
        if report is not None:
            doc["report"] = report
        return write_json(path, doc, force=force)

    @classmethod
    def load(cls, path: str | Path) -> CameraModel:
        """Read the camera of a camera.json."""
        doc = read_json(path, CAMERA_SCHEMA, CAMERA_SCHEMA_VERSION)
        try:
            camera = cls.from_dict(doc["camera"])
        except (KeyError, TypeError, ValueError, IndexError, AttributeError, OverflowError) as err:
            raise EndoError(f"{path}: the camera block is incomplete or malformed ({type(err).__name__}: {err}); "
                            "rerun endo calib intrinsics") from None
        check_camera(camera.to_dict(), path)
        return camera

    def to_opencv_yaml(self, path: str | Path, comment: str | None = None) -> Path:
        """Export as OpenCV FileStorage YAML (camera_matrix, distortion_coefficients, image_width/height, model),
        with ``comment`` (e.g. where it came from) as a YAML comment at the top."""
        import cv2

        path = Path(path)
        fs = cv2.FileStorage(cv_path(path, "OpenCV YAML"), cv2.FILE_STORAGE_WRITE)
        if comment:
            fs.writeComment(comment)
        fs.write("image_width", self.width)
        fs.write("image_height", self.height)
        fs.write("distortion_model", "fisheye" if self.model == "fisheye" else "plumb_bob")
        fs.write("camera_matrix", self.K)
        fs.write("distortion_coefficients", self.dist.reshape(1, -1))
        fs.release()
        return path


@dataclass(frozen=True)
class UndistortMaps:
    """Remap tables from a source camera to a square pinhole output image, and the valid-pixel mask."""

    map_x: np.ndarray
    map_y: np.ndarray
    K_out: np.ndarray
    mask: np.ndarray

    def apply(self, image: np.ndarray) -> np.ndarray:
        """Undistort one image and zero the pixels outside the field of view."""
        import cv2

        out = cv2.remap(image, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        out[~self.mask] = 0
        return out


def undistort_maps(camera: CameraModel, size: int = 160, max_half_angle_deg: float = 70.0) -> UndistortMaps:
    """Maps that undistort ``camera`` into a ``size`` x ``size`` ideal pinhole image cropped to the FOV circle.

    The output focal length is chosen so the square's half-width spans the FOV circle's largest ray angle (capped
    at ``max_half_angle_deg``, since a pinhole image cannot hold 90 degrees). Maps are computed once by projecting
    each output pixel's ray through the exact lens model.
    """
    fov = camera.fov or FovCircle(camera.cx, camera.cy, 0.5 * min(camera.width, camera.height))
    angles = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    edge = np.stack([fov.cx + fov.radius * np.cos(angles), fov.cy + fov.radius * np.sin(angles)], 1)
    rays = camera.unproject(edge)
    half_angle = float(np.max(np.arctan2(np.hypot(rays[:, 0], rays[:, 1]), rays[:, 2])))
    half_angle = min(half_angle, np.deg2rad(max_half_angle_deg))
    c = (size - 1) / 2.0
    f_out = (size / 2.0) / np.tan(half_angle)
    K_out = np.array([[f_out, 0, c], [0, f_out, c], [0, 0, 1.0]])
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    out_rays = np.stack([(u - c) / f_out, (v - c) / f_out, np.ones_like(u)], -1)
    src = camera.project(out_rays)
    inside = (src[..., 0] - fov.cx) ** 2 + (src[..., 1] - fov.cy) ** 2 <= fov.radius**2
    inside &= (src[..., 0] >= 0) & (src[..., 0] <= camera.width - 1) & (src[..., 1] >= 0)
    inside &= src[..., 1] <= camera.height - 1
    return UndistortMaps(src[..., 0].astype(np.float32), src[..., 1].astype(np.float32), K_out, inside)


def undistorted_camera(camera: CameraModel, size: int = 160) -> CameraModel:
    """The distortion-free pinhole camera of the ``size`` x ``size`` images ``undistort_maps`` makes from ``camera``
    (the ``camera_undistorted`` of a dataset's manifest.json)."""
    return CameraModel("pinhole", size, size, undistort_maps(camera, size).K_out, np.zeros(5))


def _grey_stack(images: np.ndarray | list[np.ndarray]) -> np.ndarray:
    """Frames as one grey stack (N, H, W) from one frame, a stack or a list (colour frames averaged over channels)."""
    stack = np.asarray(images)
    single = stack.ndim == 2 or (stack.ndim == 3 and not isinstance(images, list) and stack.shape[-1] in (3, 4))
    if single:
        stack = stack[None]
    return stack.mean(axis=-1) if stack.ndim == 4 else stack


def fov_brightness(images: np.ndarray | list[np.ndarray], percentile: float = 100.0) -> tuple[np.ndarray, float]:
    """Per-pixel brightness (H, W) over frames (maximum, or the given ``percentile``) and the level above which a
    pixel is lit.

    ``images`` is one frame (H, W) or (H, W, 3), a stack (N, H, W) or (N, H, W, 3), or a list of frames. The
    level is 8% of the 99th-percentile of that brightness, and at least 8 grey levels.
    """
    stack = _grey_stack(images)
    if percentile >= 100.0:
        peak = stack.max(axis=0).astype(np.float32)
    else:
        peak = np.percentile(stack, percentile, axis=0, method="higher").astype(np.float32)
    return peak, max(8.0, 0.08 * float(np.percentile(peak, 99)))


def fit_circle(points: np.ndarray) -> tuple[float, float, float]:
    """Centre and radius of the circle through 2-D ``points`` (N, 2), N >= 3, by algebraic least squares (Kasa)."""
    A = np.column_stack([2 * points[:, 0], 2 * points[:, 1], np.ones(len(points))])
    b = (points**2).sum(1)
    (cx, cy, c), *_ = np.linalg.lstsq(A, b, rcond=None)
    return float(cx), float(cy), float(np.sqrt(max(c + cx * cx + cy * cy, 0.0)))


def _lit_region_circle(peak: np.ndarray, level: float) -> tuple[float, float, float, float]:
    """First guess of the FOV circle: a circle fitted to the boundary of the largest region brighter than ``level``
    (points on the image border belong to the frame edge and are left out), ``(cx, cy, radius, roundness)`` with
    the boundary's median distance from that circle over its radius as ``roundness`` (0 for a disc)."""
    import cv2

    binary = cv2.morphologyEx((peak > level).astype(np.uint8), cv2.MORPH_CLOSE, np.ones((7, 7), np.uint8))
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        raise EndoError("no bright field of view found in the frames; check the video or give the circle")
    pts = max(contours, key=cv2.contourArea).reshape(-1, 2).astype(np.float64)
    h, w = peak.shape
    on_border = (pts[:, 0] <= 0) | (pts[:, 1] <= 0) | (pts[:, 0] >= w - 1) | (pts[:, 1] >= h - 1)
    if np.count_nonzero(~on_border) >= 8:
        pts = pts[~on_border]
    cx, cy, radius = fit_circle(pts)
    off = np.abs(np.hypot(pts[:, 0] - cx, pts[:, 1] - cy) - radius)
    return cx, cy, radius, float(np.median(off)) / max(radius, 1e-9)


def _edge_points(peak: np.ndarray, cx: float, cy: float, r0: float, rays: int = 360) -> np.ndarray:
    """Points (M, 2) where the brightness steps down most along rays from (cx, cy), searched over 0.6-1.1 ``r0``.

    Along each ray the contrast of a step, mean brightness over ``w`` px inside minus over ``w`` px outside, is
    evaluated every 0.25 px (``w`` = 2 % of the radius, >= 3 px) and its maximum refined by a parabola: the
    disc's rim, not the first unlit pixel, so a faint halo ring outside the disc (a far smaller step) is passed
    over. Rays whose window leaves the image (a disc cut by the frame) or whose step is weak (< 40 % of the
    median ray's) give no point.
    """
    import cv2

    h, w = peak.shape
    win = max(3.0, 0.02 * r0)
    step = 0.25
    radii = np.arange(0.6 * r0 - win, 1.1 * r0 + win, step)
    angles = np.linspace(0.0, 2 * np.pi, rays, endpoint=False)
    u = (cx + np.cos(angles)[:, None] * radii[None]).astype(np.float32)
    v = (cy + np.sin(angles)[:, None] * radii[None]).astype(np.float32)
    profile = cv2.remap(peak, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    outside = (u < 0) | (v < 0) | (u > w - 1) | (v > h - 1)
    profile[outside] = np.nan
    n = int(round(win / step))
    kernel = np.ones(n) / n
    box = np.stack([np.convolve(p, kernel, mode="valid") for p in profile])  # box[:, j] = mean over [j, j + n)
    contrast = box[:, :-n] - box[:, n:]  # step between [j, j + n) and [j + n, j + 2n), edge at radii[j + n]
    edge_radii = radii[n:n + contrast.shape[1]]
    finite = np.isfinite(contrast).all(axis=1)
    if not finite.any():
        return np.empty((0, 2))
    contrast, angles = contrast[finite], angles[finite]
    k = np.argmax(contrast, axis=1)
    best = contrast[np.arange(len(k)), k]
    inner = (k > 0) & (k < contrast.shape[1] - 1)
    c0 = contrast[np.arange(len(k)), np.clip(k - 1, 0, None)]
    c2 = contrast[np.arange(len(k)), np.clip(k + 1, None, contrast.shape[1] - 1)]
    curvature = c0 - 2 * best + c2
    shift = np.where(inner & (curvature < 0), 0.5 * (c0 - c2) / np.where(curvature < 0, curvature, -1.0), 0.0)
    r = edge_radii[k] + shift * step
    keep = best >= 0.4 * np.median(best)
    return np.stack([cx + r[keep] * np.cos(angles[keep]), cy + r[keep] * np.sin(angles[keep])], 1)


def detect_fov_circle(images: np.ndarray | list[np.ndarray], margin_px: float = 2.0) -> FovCircle:
    """Find the endoscope's bright circular field of view in a black frame.

    ``images`` as for ``fov_brightness``. The per-pixel 90th percentile over the frames (the maximum for fewer than
    10; so one dark frame cannot shrink the circle and a rare flare or halo cannot grow it) is thresholded
    (``fov_brightness``) for a first circle; the rim is then located along rays where the brightness steps down
    most (``_edge_points``), and a circle fitted to those points (Kasa fit, twice dropping points more than 3
    median deviations off; kept only if the points lie on it within 1 % of the radius, else the first circle
    stands), shrunk by ``margin_px`` to drop the blurred rim.
    """
    return fit_fov_circle(images, margin_px)[0]


def fit_fov_circle(images: np.ndarray | list[np.ndarray], margin_px: float = 2.0) -> tuple[FovCircle, bool]:
    """``detect_fov_circle``'s circle and whether the lit region is a disc: its rim fit held, or the boundary of the
    lit region lies on its circle within ``DISC_ROUNDNESS`` of the radius (a board's own edges can outshine the rim
    along many rays, while the lit region is still the disc). A lit square's boundary is 10 % off its circle."""
    stack = _grey_stack(images)
    peak, level = fov_brightness(list(stack), 90.0 if len(stack) >= 10 else 100.0)
    cx, cy, radius, roundness = _lit_region_circle(peak, level)
    first_is_disc = roundness <= DISC_ROUNDNESS
    points = _edge_points(peak, cx, cy, radius)
    held = False
    if len(points) >= 8:
        fit = fit_circle(points)
        for _ in range(2):
            off = np.abs(np.hypot(points[:, 0] - fit[0], points[:, 1] - fit[1]) - fit[2])
            points = points[off <= max(3.0 * float(np.median(off)), 0.5)]
            fit = fit_circle(points)
        off = np.abs(np.hypot(points[:, 0] - fit[0], points[:, 1] - fit[1]) - fit[2])
        held = float(np.median(off)) <= 0.01 * fit[2]
        if held:
            cx, cy, radius = fit
    return FovCircle(cx, cy, radius - margin_px), held or first_is_disc
