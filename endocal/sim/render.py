"""Pure-NumPy endoscope renderer: sphere tracing a voxelised scene through a distorted lens, then shading.

Speed comes from three choices: (1) the lens rays are unprojected once per camera (``CameraModel.unproject``, the
exact inverse of OpenCV's model); (2) geometry is smooth, so rays are traced on a grid ``geometry_stride`` times
coarser and the hit distance is upsampled, then refined with ``refine_steps`` full-resolution field steps (one by
default; they also fix silhouettes); (3) colour is a triplanar look-up into precomputed atlases with ``cv2.remap``.

Image formation: a point light at the camera (irradiance ~ cos(incidence) / depth^2), Blinn-Phong specular
highlights (with the light at the eye the half vector is the view ray), vignetting (cos^3 of the ray angle), a
partial auto-exposure, optical blur, optional motion blur along the image-centre flow, shot and read noise, the
BT.709 camera gamma (linear near black), 8-bit quantisation, and black outside the circular field of view.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from endocal.camera import CameraModel
from endocal.sim.lens import LensState
from endocal.sim.scene import MIP_FOOTPRINTS_PX, Scene

MAX_DEPTH_MM = 120.0
# Linear radiance that the exposure control maps the 90th-percentile red channel to (1.0 = white).
EXPOSURE_LEVEL = 0.8
# Wet mucosa: a sharp mirror-like glint lobe (Blinn-Phong exponent) and a broad sheen, relative to the diffuse. The
# lobe is narrow and its peak far above the diffuse (the lamp is small), its energy (~ gain / exponent) a quarter of
# what exponent 500 at gain 40 carried: near walls show small saturated dots and streaks, distant walls facing the
# scope no grey sheen (docs/tuning.md).
GLINT_EXPONENT = 5000.0
GLINT_GAIN = 100.0
SHEEN_EXPONENT = 12.0
SHEEN_GAIN = 0.08
# Share of the mean direct irradiance that reaches every wall after bouncing off the others.
INTERREFLECTION = 0.05
RICH_THRESHOLD = 0.5
# Sensor noise variance in the 0..1 linear range: shot noise per unit signal and read noise. A 1080p endoscope
# frame resampled to 160 px without a low-pass (as build-dataset does) keeps its per-pixel noise and the mucosa's
# sub-pixel detail as per-pixel variation; the shot term stands for both, set so that after the mp4 round trip the
# texture score of close, smooth views sits in the lower half of the real frames' band (docs/tuning.md). The read
# noise is a CMOS sensor's (a 1 % floor had made dim frames grainy through the camera gamma's steep toe).
NOISE_SHOT = 0.009
NOISE_READ = 0.00001


@dataclass
class Frame:
    """One rendered frame: BGR uint8 image, per-pixel richness in [0, 1] (0 outside the FOV), depth (mm, 0 outside):
    the distance along each pixel's unit ray, not z-depth (at the rim z is about 0.78 of it)."""

    image: np.ndarray
    richness: np.ndarray
    depth: np.ndarray

    @property
    def rich_label(self) -> np.ndarray:
        """Boolean per-pixel label: the wall seen here carries rich texture."""
        return self.richness >= RICH_THRESHOLD


class EndoscopeRenderer:
    """Renders a ``Scene`` through ``camera``; build once per camera, call ``render`` per frame."""

    def __init__(self, camera: CameraModel, geometry_stride: int = 3) -> None:
        import cv2

        self.camera = camera
        w, h = camera.width, camera.height
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        rays = camera.unproject(np.stack([u.ravel(), v.ravel()], 1)).reshape(h, w, 3)
        fov = camera.fov
        self.in_fov = fov.mask(w, h) if fov is not None else np.ones((h, w), bool)
        self.rays = rays.astype(np.float32)
        cos_angle = np.clip(rays[..., 2], 0.05, 1.0)
        self.vignette = (cos_angle**3).astype(np.float32)
        self.stride = int(geometry_stride)
        s = self.stride
        self._lo_u = np.arange(0, w + s - 1, s).clip(max=w - 1)
        self._lo_v = np.arange(0, h + s - 1, s).clip(max=h - 1)
        self.rays_lo = self.rays[np.ix_(self._lo_v, self._lo_u)].reshape(-1, 3)
        # Remap tables from full-resolution pixels into the coarse grid (exact: coarse sample j sits at pixel j*s, but
        # for the last row and column, clipped to the image and outside the FOV).
        self._map_x = np.broadcast_to((np.arange(w, dtype=np.float32) / s)[None, :], (h, w)).copy()
        self._map_y = np.broadcast_to((np.arange(h, dtype=np.float32) / s)[:, None], (h, w)).copy()
        self._cv2 = cv2
        self.exposure: float | None = None  # None: the next frame sets it from scratch (a new video)
        self.pixel_angle = 2.0 / (camera.fx + camera.fy)
        self._cone = np.float32(0.5 * self.stride * self.pixel_angle)

    def trace(self, scene: Scene, origin: np.ndarray, dirs: np.ndarray, iterations: int = 28) -> np.ndarray:
        """Sphere-trace rays ``origin + t * dirs`` (world frame) to the wall; returns t (mm), capped at MAX_DEPTH_MM."""
        t = np.full(len(dirs), 0.05, np.float32)
        active = np.arange(len(dirs))
        o = origin.astype(np.float32)
        for _ in range(iterations):
            p = o + t[active, None] * dirs[active]
            f = scene.sample_field(p)
            # 0.8 of the field value: f over-estimates the distance where the radius changes quickly along s.
            t[active] += np.maximum(0.8 * f, 0.02)
            # Cone tracing: a ray is done once the wall is within its coarse footprint (the full-resolution steps
            # refine it), which stops grazing rays along narrow passages from crawling.
            keep = (f > np.maximum(0.02, self._cone * t[active])) & (t[active] < MAX_DEPTH_MM)
            active = active[keep]
            if active.size == 0:
                break
        return np.minimum(t, MAX_DEPTH_MM)

    def render(self, scene: Scene, T_world_camera: np.ndarray, rng: np.random.Generator | None = None, *,
               light: float = 1.0, noise: bool = True, blur_px: tuple[float, float] = (0.0, 0.0),
               auto_exposure: float = 0.8, refine_steps: int = 1, lens: LensState | None = None) -> Frame:
        """Render the view of a camera at pose ``T_world_camera`` (4x4, mm) in ``scene``.

        ``light`` scales the lamp power, ``blur_px`` is the image-plane motion (du, dv) during the exposure (motion
        blur), ``auto_exposure`` in [0, 1] how much of a brightness change the camera's exposure control cancels
        (it adapts smoothly from frame to frame, so a renderer instance belongs to one video); ``refine_steps``
        full-resolution field steps after upsampling the coarse depth; ``lens`` a fluid film or near-contact washout
        over the optic (``endocal.sim.lens``).
        """
        cv2 = self._cv2
        R = T_world_camera[:3, :3].astype(np.float32)
        origin = T_world_camera[:3, 3].astype(np.float64)
        h, w = self.camera.height, self.camera.width
        dirs_lo = self.rays_lo @ R.T
        t_lo = self.trace(scene, origin, dirs_lo)
        hit_lo = origin.astype(np.float32) + t_lo[:, None] * dirs_lo
        attr_lo = np.concatenate([scene.sample_gradient(hit_lo), scene.sample_richness(hit_lo)[:, None]], 1)
        shape_lo = (len(self._lo_v), len(self._lo_u))
        # Upsample depth, normal and richness together: one remap of a 5-channel coarse image.
        coarse = np.concatenate([t_lo[:, None], attr_lo], 1).reshape(*shape_lo, 5)
        fine = cv2.remap(coarse, self._map_x, self._map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        mask = self.in_fov
        fine = fine[mask]
        dirs = self.rays[mask] @ R.T
        o = origin.astype(np.float32)
        t = fine[:, 0]
        t_coarse = t
        for _ in range(refine_steps):
            # A field step at full resolution pulls interpolated depths onto the wall (matters at silhouettes).
            t = np.clip(t + scene.sample_field(o + t[:, None] * dirs), 0.05, MAX_DEPTH_MM)
        p = o + t[:, None] * dirs
        normal = fine[:, 1:4]  # f grows into free space, so its gradient is the wall normal facing the camera
        # Where the refinement moved far (silhouettes), the interpolated normal belongs to another surface.
        moved = np.flatnonzero(np.abs(t - t_coarse) > 0.3)
        if moved.size:
            normal[moved] = scene.sample_gradient(p[moved])
        length = np.linalg.norm(normal, axis=1)
        # The field's gradient vanishes (or is undefined) at a few ridge points; such a pixel faces the camera.
        degenerate = ~(length > 1e-6)
        normal[degenerate] = -dirs[degenerate]
        normal /= np.where(degenerate, 1.0, length)[:, None]
        richness = np.clip(fine[:, 4], 0, 1)
        cos_inc = np.clip(-np.sum(normal * dirs, axis=1), 0.0, 1.0)
        footprint = t * self.pixel_angle / (scene.textures.atlas_mm * np.maximum(cos_inc, 0.3))
        albedo, slope = self._albedo(scene, p, normal, richness, footprint)
        radiance = _shade(albedo, normal, slope, dirs, cos_inc, t, footprint, light) * self.vignette[mask][:, None]
        radiance[t >= MAX_DEPTH_MM - 1e-3] = 0.0
        # Exposure control keeps the bright (near) tissue at the top of the range, so the nearest mucosa and the
        # glints saturate and distant walls fall into shadow, as an endoscope's auto-exposure does.
        level = float(np.percentile(radiance[::7, 2], 90)) if len(radiance) else 1.0
        target = (EXPOSURE_LEVEL / max(level, 1e-4)) ** auto_exposure
        previous = target if self.exposure is None else self.exposure
        self.exposure = float(np.clip(0.7 * previous + 0.3 * target, 0.02, 50.0))
        image = np.zeros((h, w, 3), np.float32)
        image[mask] = radiance * self.exposure
        image = cv2.GaussianBlur(image, (0, 0), 0.6)
        blur = float(np.hypot(*blur_px))
        if blur > 1.0:
            image = _motion_blur(image, blur_px)
        if lens is not None:
            image = lens.apply(image)
        if noise:
            rng = rng if rng is not None else np.random.default_rng()
            # Shot noise (variance ~ signal) plus read noise, in units of the 0..1 linear range.
            image = image + rng.standard_normal(image.shape, dtype=np.float32) * np.sqrt(
                NOISE_SHOT * np.maximum(image, 0) + NOISE_READ)
        image = bt709_oetf(np.clip(image, 0, 1))
        out = np.rint(image * 255).astype(np.uint8)
        out[~mask] = 0
        rich_img = np.zeros((h, w), np.float32)
        rich_img[mask] = richness
        depth_img = np.zeros((h, w), np.float32)
        depth_img[mask] = t
        return Frame(out, rich_img, depth_img)

    def _albedo(self, scene: Scene, p: np.ndarray, normal: np.ndarray, richness: np.ndarray,
                footprint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """BGR albedo (N, 3) and the micro-relief slope (N, 3, world frame) from the triplanar atlases.

        The atlas level is chosen per pixel from its ``footprint`` on the wall (depth / focal / cos(incidence), in
        atlas pixels), blending the two nearest pyramid levels, so distant walls do not alias into false texture.
        """
        cv2 = self._cv2
        textures = scene.textures
        weights = np.abs(normal) ** 4
        weights /= weights.sum(1, keepdims=True)
        coords = (p / np.float32(textures.atlas_mm)).astype(np.float32)
        level = np.interp(np.log(footprint), np.log(MIP_FOOTPRINTS_PX), np.arange(len(MIP_FOOTPRINTS_PX)))
        size = textures.maps.shape[2]
        n = len(p)
        # cv2.remap wants 2-D maps narrower than 32767: lay the N look-ups out as rows of 1024.
        rows = -(-n // 1024)
        sampled = np.zeros((n, 2), np.float32)
        slope = np.zeros((n, 3), np.float32)
        level_weights = [np.clip(1.0 - np.abs(level - lvl), 0.0, 1.0).astype(np.float32)
                         for lvl in range(textures.maps.shape[0])]
        for axis, (a, b) in enumerate(((1, 2), (0, 2), (0, 1))):
            mx = np.zeros(rows * 1024, np.float32)
            my = np.zeros(rows * 1024, np.float32)
            mx[:n] = np.mod(coords[:, a], size)
            my[:n] = np.mod(coords[:, b], size)
            mx, my = mx.reshape(rows, 1024), my.reshape(rows, 1024)
            for lvl in range(textures.maps.shape[0]):
                if not level_weights[lvl].any():
                    continue
                w_level = level_weights[lvl] * weights[:, axis]
                look = cv2.remap(textures.maps[lvl, axis], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
                look = look.reshape(-1, 4)[:n] * w_level[:, None]
                sampled += look[:, :2]
                slope[:, a] += look[:, 2]
                slope[:, b] += look[:, 3]
        detail, vessel = sampled[:, 0], sampled[:, 1]
        rich = richness[:, None]
        base = scene.albedo_bgr[None, :]
        # Soft, slowly varying shading everywhere; vessels stand out where the richness field is high.
        shade = 1.0 + 0.4 * detail[:, None]
        vessel_tint = np.array([0.6, 0.45, 0.72], np.float32)[None, :]
        strength = (0.3 + 0.6 * rich) * vessel[:, None]
        albedo = base * np.maximum(shade, 0.5) * (1.0 - np.clip(strength, 0, 1) * (1.0 - vessel_tint))
        return np.clip(albedo, 0.01, 1.0), slope


def _shade(albedo: np.ndarray, normal: np.ndarray, slope: np.ndarray, dirs: np.ndarray, cos_inc: np.ndarray,
           depth: np.ndarray, footprint: np.ndarray, light: float) -> np.ndarray:
    """Linear BGR radiance (N, 3) under a point light at the optic: Lambertian diffuse (10 % on the micro-relief
    normal) plus Blinn-Phong glints and sheen on the micro-relief normal (with the light at the eye the half vector
    is the view ray), all ~ 1 / depth^2; ``footprint`` is the pixel's size on the wall in atlas pixels."""
    micro = normal - (slope - np.sum(slope * normal, axis=1, keepdims=True) * normal)
    micro /= np.linalg.norm(micro, axis=1, keepdims=True)
    cos_micro = np.clip(-np.sum(micro * dirs, axis=1), 0.0, 1.0)
    # Radiometry in arbitrary units: 100 mm^2 puts a wall 10 mm away at about mid-grey before exposure.
    falloff = 100.0 * light / np.maximum(depth, 0.5) ** 2
    # Where a pixel covers more than one atlas pixel the filtered relief lost slope variance: widen and dim the lobe
    # by the same factor (Toksvig, "Mipmapping normal maps", 2005), so distant walls do not glitter.
    widen = 1.0 + GLINT_EXPONENT * 0.004 * np.maximum(footprint**2 - 1.0, 0.0)
    glint = (GLINT_GAIN / widen) * cos_micro ** (GLINT_EXPONENT / widen)
    specular = glint + SHEEN_GAIN * cos_micro**SHEEN_EXPONENT
    diffuse = (0.9 * cos_inc + 0.1 * cos_micro) * falloff
    # Light scattered between the close walls reaches crevices the lamp does not: a weak ambient term.
    ambient = INTERREFLECTION * float(np.mean(diffuse))
    return albedo * (diffuse + ambient)[:, None] + (specular * falloff)[:, None]


def _motion_blur(image: np.ndarray, blur_px: tuple[float, float]) -> np.ndarray:
    """Box blur along the image-plane motion (du, dv) in pixels: a line kernel, as a rolling-free global shutter."""
    import cv2

    du, dv = blur_px
    length = float(np.hypot(du, dv))
    size = int(np.ceil(length)) | 1
    kernel = np.zeros((size, size), np.float32)
    c = size // 2
    for a in np.linspace(-0.5, 0.5, 4 * size):
        kernel[int(round(c + a * dv)), int(round(c + a * du))] += 1.0
    kernel /= kernel.sum()
    return cv2.filter2D(image, -1, kernel, borderType=cv2.BORDER_REPLICATE)


def bt709_oetf(linear: np.ndarray) -> np.ndarray:
    """ITU-R BT.709 opto-electronic transfer function (camera gamma): linear below 0.018 (slope 4.5), so sensor noise
    in the shadows is not amplified without bound as a pure power law would."""
    return np.where(linear < 0.018, 4.5 * linear, 1.099 * np.power(np.maximum(linear, 0.018), 0.45) - 0.099)
