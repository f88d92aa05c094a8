"""Procedural sinus-like scenes: curved branching tubes with chambers, as a voxel signed-distance field.

A scene is a union of tubes. Each tube is a smooth centerline (a dense polyline, 0.25 mm steps, bent by smoothly
varying curvature) with a radius that varies along arc length, bulges into chambers (Gaussian bumps), an elliptic
cross-section and fine circumferential folds. The free space is ``f(p) > 0`` with
``f(p) = max_tubes (r(s*, theta*) - |p - c(s*)|)``, ``s*`` the arc length of the nearest centerline sample (a
generalised cylinder). ``f`` approximates the distance to the wall, which is what sphere tracing needs (Hart, "Sphere
tracing", The Visual Computer 1996); it is sampled once per scene on a voxel grid, together with its gradient (the
wall normal) and a smooth texture-richness field, so each frame's ray casting is a few trilinear look-ups per ray.

Surface colour uses triplanar mapping (three world-axis-aligned detail atlases blended by the normal) so the
texture needs no surface parametrisation. The richness field in [0, 1] scales the detail: large regions are smooth
(richness near 0) and others carry vessels and spots, which is what the robustness scores and the feature-matching
checks need.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from endocal import geometry

SAMPLE_STEP_MM = 0.25
RICHNESS_VOXEL_MM = 1.5
# Smooth and rich wall regions alternate on about this scale (std of the Gaussian low-pass, mm), comparable to the
# distance a handheld sequence travels, so most sequences pass through both.
RICHNESS_SCALE_MM = 10.0


@dataclass(frozen=True)
class Tube:
    """One passage: centerline samples (N, 3) mm, unit tangents (N, 3), normal frames (N, 3) and radius params."""

    points: np.ndarray
    tangents: np.ndarray
    normals: np.ndarray
    binormals: np.ndarray
    radius: np.ndarray
    ellipticity: np.ndarray
    ellipse_angle: np.ndarray

    @property
    def length_mm(self) -> float:
        """Arc length of the centerline (mm)."""
        return SAMPLE_STEP_MM * (len(self.points) - 1)

    def frame_at(self, s_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Point, tangent, normal and binormal (each (..., 3)) at arc length ``s_mm``, linearly interpolated."""
        s = np.clip(np.asarray(s_mm, dtype=np.float64) / SAMPLE_STEP_MM, 0, len(self.points) - 1.000001)
        i = np.floor(s).astype(np.int64)
        w = (s - i)[..., None]

        def lerp(a: np.ndarray) -> np.ndarray:
            return a[i] * (1 - w) + a[i + 1] * w

        t = lerp(self.tangents)
        t /= np.linalg.norm(t, axis=-1, keepdims=True)
        n = lerp(self.normals)
        n -= np.sum(n * t, axis=-1, keepdims=True) * t
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        return lerp(self.points), t, n, np.cross(t, n)

    def radius_at(self, s_mm: np.ndarray) -> np.ndarray:
        """Smallest wall distance of the cross-section at arc length ``s_mm`` (radius shrunk by the ellipse)."""
        s = np.clip(np.asarray(s_mm) / SAMPLE_STEP_MM, 0, len(self.points) - 1).astype(np.int64)
        return self.radius[s] * (1 - self.ellipticity[s])


def _smooth_noise(rng: np.random.Generator, n: int, correlation: int) -> np.ndarray:
    """Zero-mean, unit-std 1-D noise of length ``n`` with a Gaussian correlation length of ``correlation`` samples."""
    from scipy.ndimage import gaussian_filter1d

    x = gaussian_filter1d(rng.standard_normal(n + 6 * correlation), correlation, mode="wrap")[3 * correlation:][:n]
    return (x - x.mean()) / (x.std() + 1e-12)


def make_tube(rng: np.random.Generator, start: np.ndarray, direction: np.ndarray, length_mm: float,
              base_radius_mm: float, chambers: int, max_curvature_per_mm: float = 1 / 30.0) -> Tube:
    """A random tube: curvature from smooth noise (parallel-transport frame), radius with chamber bulges and folds."""
    n = int(round(length_mm / SAMPLE_STEP_MM)) + 1
    corr = int(12 / SAMPLE_STEP_MM)
    k1 = max_curvature_per_mm * np.tanh(_smooth_noise(rng, n, corr))
    k2 = max_curvature_per_mm * np.tanh(_smooth_noise(rng, n, corr))
    t = np.asarray(direction, dtype=np.float64) / np.linalg.norm(direction)
    helper = np.array([0.0, 0.0, 1.0]) if abs(t[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    nrm = np.cross(t, helper)
    nrm /= np.linalg.norm(nrm)
    points, tangents, normals = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
    p = np.asarray(start, dtype=np.float64)
    for i in range(n):
        points[i], tangents[i], normals[i] = p, t, nrm
        b = np.cross(t, nrm)
        # Bishop (parallel-transport) frame: the tangent turns towards n and b; n follows without twisting.
        t_new = t + SAMPLE_STEP_MM * (k1[i] * nrm + k2[i] * b)
        t_new /= np.linalg.norm(t_new)
        R = geometry.rotvec_to_matrix(np.cross(t, t_new))
        nrm = R @ nrm
        nrm -= (nrm @ t_new) * t_new
        nrm /= np.linalg.norm(nrm)
        p = p + SAMPLE_STEP_MM * t_new
        t = t_new
    s = np.arange(n) * SAMPLE_STEP_MM
    radius = base_radius_mm * (1 + 0.18 * np.tanh(_smooth_noise(rng, n, int(8 / SAMPLE_STEP_MM))))
    for _ in range(chambers):
        centre = rng.uniform(0.2, 0.85) * length_mm
        width = rng.uniform(5.0, 9.0)
        radius = radius + rng.uniform(1.0, 1.8) * base_radius_mm * np.exp(-0.5 * ((s - centre) / width) ** 2)
    # Circumferential folds of the mucosa: a small ripple along the passage.
    radius = radius * (1 + 0.02 * np.sin(2 * np.pi * s / rng.uniform(4.0, 7.0) + rng.uniform(0, 2 * np.pi)))
    # Taper the far end shut so the passage closes smoothly instead of ending in a flat cap.
    radius = radius * np.clip((length_mm - s) / 6.0, 0.25, 1.0)
    ellipticity = 0.12 + 0.1 * np.tanh(_smooth_noise(rng, n, int(15 / SAMPLE_STEP_MM)))
    ellipse_angle = np.cumsum(0.02 * _smooth_noise(rng, n, corr)) + rng.uniform(0, np.pi)
    return Tube(points, tangents, normals, np.cross(tangents, normals), radius, ellipticity, ellipse_angle)


@dataclass(frozen=True)
class Textures:
    """Triplanar texture atlases with a small blur pyramid against aliasing (a coarse mipmap).

    ``maps`` (L, 3, A, A, 2) float32: per pyramid level and per plane (yz, xz, xy) the zero-mean detail (channel 0)
    and the vessel map (channel 1); level l is blurred by ``MIP_SIGMAS_PX[l]``. ``atlas_mm`` is mm per atlas pixel.
    """

    maps: np.ndarray
    atlas_mm: float


MIP_SIGMAS_PX = (0.0, 1.2, 3.5)
MIP_FOOTPRINTS_PX = (1.0, 2.5, 7.0)


def make_textures(rng: np.random.Generator, atlas_px: int = 768, atlas_mm: float = 0.07) -> Textures:
    """A bank of mucosa textures; one bank can serve many scenes (each scene's richness field differs)."""
    from scipy.ndimage import gaussian_filter

    planes = np.stack([np.stack(_texture_atlas(rng, atlas_px, atlas_mm), -1) for _ in range(3)])
    levels = [planes] + [gaussian_filter(planes, (0, sigma, sigma, 0), mode="wrap") for sigma in MIP_SIGMAS_PX[1:]]
    return Textures(np.ascontiguousarray(np.stack(levels), np.float32), atlas_mm)


@dataclass
class Scene:
    """A voxelised scene: free-space field, wall normals and richness on a regular grid, plus texture atlases.

    ``field`` is f on a (nz, ny, nx) float32 grid and ``volume`` (nz, ny, nx, 3) float32 its gradient
    ``[grad_x, grad_y, grad_z]``; voxel (k, j, i) sits at ``origin + voxel_mm * (i, j, k)``. ``richness`` is the
    texture-richness field in [0, 1] on a coarser grid (``RICHNESS_VOXEL_MM``) with the same origin.
    ``textures`` holds the triplanar detail and vessel atlases.
    """

    tubes: list[Tube]
    origin: np.ndarray
    voxel_mm: float
    field: np.ndarray
    volume: np.ndarray
    richness: np.ndarray
    textures: Textures
    albedo_bgr: np.ndarray

    @property
    def main(self) -> Tube:
        """The passage the camera travels along."""
        return self.tubes[0]

    def _grid_coords(self, points: np.ndarray) -> np.ndarray:
        return ((np.asarray(points, dtype=np.float32) - self.origin.astype(np.float32)) / np.float32(self.voxel_mm))

    def sample_field(self, points: np.ndarray) -> np.ndarray:
        """Trilinear f at world points (N, 3); outside the grid the scene is solid (f = -5 mm)."""
        from scipy.ndimage import map_coordinates

        g = self._grid_coords(points)
        return map_coordinates(self.field, g[:, ::-1].T, order=1, mode="constant", cval=-5.0, prefilter=False)

    def sample_richness(self, points: np.ndarray) -> np.ndarray:
        """Trilinear texture richness in [0, 1] at world points (N, 3)."""
        from scipy.ndimage import map_coordinates

        g = (np.asarray(points, dtype=np.float32) - self.origin.astype(np.float32)) / np.float32(RICHNESS_VOXEL_MM)
        return map_coordinates(self.richness, g[:, ::-1].T, order=1, mode="nearest", prefilter=False)

    def sample_gradient(self, points: np.ndarray) -> np.ndarray:
        """Trilinear gradient of f (N, 3) at world points (N, 3), clamped to the grid."""
        g = self._grid_coords(points)
        nz, ny, nx = self.field.shape
        upper = np.array([nx - 1.001, ny - 1.001, nz - 1.001], np.float32)
        g = np.clip(g, 0, upper)
        i0 = g.astype(np.int32)
        w = g - i0
        flat = self.volume.reshape(-1, self.volume.shape[3])
        base = (i0[:, 2] * ny + i0[:, 1]) * nx + i0[:, 0]
        out = np.zeros((len(g), flat.shape[1]), np.float32)
        for dz in (0, 1):
            wz = w[:, 2] if dz else 1 - w[:, 2]
            for dy in (0, 1):
                wzy = wz * (w[:, 1] if dy else 1 - w[:, 1])
                for dx in (0, 1):
                    wx = w[:, 0] if dx else 1 - w[:, 0]
                    out += flat[base + (dz * ny + dy) * nx + dx] * (wzy * wx)[:, None]
        return out


def _band_noise(rng: np.random.Generator, shape: tuple[int, ...], scales_px: list[tuple[float, float]]) -> np.ndarray:
    """Periodic (tileable) Gaussian noise, unit std: white noise shaped in the Fourier domain by a weighted sum of
    Gaussian low-pass filters of the given ``(sigma_px, weight)`` (each term normalised to unit variance first)."""
    white = np.fft.rfftn(rng.standard_normal(shape).astype(np.float32))
    freqs = np.meshgrid(*[np.fft.fftfreq(n) for n in shape[:-1]], np.fft.rfftfreq(shape[-1]), indexing="ij")
    f2 = sum(f * f for f in freqs)
    spectrum = np.zeros_like(f2)
    for sigma, weight in scales_px:
        g = np.exp(-2 * (np.pi * sigma) ** 2 * f2)
        spectrum += weight * g / np.sqrt(np.mean(g**2) * 2)
    out = np.fft.irfftn(white * spectrum, s=shape, axes=tuple(range(len(shape)))).astype(np.float32)
    return out / (out.std() + 1e-9)


def _texture_atlas(rng: np.random.Generator, size: int, pixel_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """A mucosa detail atlas (zero-mean multi-scale noise) and a vessel map (thin dark ridges), both tileable."""
    detail = _band_noise(rng, (size, size), [(s / pixel_mm, a) for s, a in ((0.12, 0.3), (0.3, 0.8), (0.8, 1.0),
                                                                             (2.0, 0.6))])
    vessels = np.zeros((size, size), np.float32)
    for scale_mm, width, strength in ((1.5, 0.06, 1.0), (0.6, 0.05, 0.6)):
        field = _band_noise(rng, (size, size), [(scale_mm / pixel_mm, 1.0)])
        # Zero crossings of smooth noise form branching, vessel-like curves.
        vessels = np.maximum(vessels, strength * np.exp(-0.5 * (field / width) ** 2))
    return detail, vessels


def _wall_field(tubes: list[Tube], lo: np.ndarray, shape: tuple[int, int, int], voxel_mm: float,
                pad: float) -> np.ndarray:
    """f on the (nz, ny, nx) voxel grid; voxels farther than ``pad`` outside every wall get ``-pad``."""
    nz, ny, nx = shape
    field = np.full(nz * ny * nx, -pad, np.float32)
    # Only voxels near a tube's wall need the exact look-up: find them on a grid 4x coarser first (a voxel's nearest
    # coarse node is at most sqrt(3) coarse half-steps away, so widening the bound by that keeps every needed voxel).
    step = 4
    axes = [np.arange(0, n + step, step) for n in (nz, ny, nx)]
    coarse_xyz = lo + voxel_mm * np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)[:, ::-1]
    margin = np.sqrt(3) * step * voxel_mm / 2 + 0.5
    k, j, i = ((np.arange(n) + step // 2) // step for n in (nz, ny, nx))
    for tube in tubes:
        sub = tube.points[::2]
        sub_radius = tube.radius[::2]
        dist, idx = cKDTree(sub).query(coarse_xyz, distance_upper_bound=float(tube.radius.max()) + pad + margin)
        near_coarse = np.isfinite(dist)
        near_coarse[near_coarse] = dist[near_coarse] < sub_radius[idx[near_coarse]] + pad + margin
        cells = near_coarse.reshape([len(a) for a in axes])
        flat_idx = np.flatnonzero(cells[k[:, None, None], j[None, :, None], i[None, None, :]])
        kji = np.stack([flat_idx // (ny * nx), (flat_idx // nx) % ny, flat_idx % nx], 1)
        points = lo + voxel_mm * kji[:, ::-1]
        # Every second sample (0.5 mm apart) is enough: the nearest-point distance is then off by < 0.01 mm.
        dist, idx = cKDTree(sub).query(points, distance_upper_bound=float(tube.radius.max()) + pad)
        near = np.isfinite(dist)
        s_idx = np.minimum(2 * idx[near], len(tube.points) - 1)
        offset = points[near] - tube.points[s_idx]
        theta = np.arctan2(np.sum(offset * tube.binormals[s_idx], 1), np.sum(offset * tube.normals[s_idx], 1))
        r = tube.radius[s_idx] * (1 - tube.ellipticity[s_idx] * np.cos(2 * (theta - tube.ellipse_angle[s_idx])))
        target = flat_idx[near]
        field[target] = np.maximum(field[target], np.maximum(r - dist[near], -pad).astype(np.float32))
    return field.reshape(nz, ny, nx)


def build_scene(rng: np.random.Generator, length_mm: float = 70.0, base_radius_mm: float = 4.0, branches: int = 2,
                chambers: int = 2, voxel_mm: float = 0.5, textures: Textures | None = None) -> Scene:
    """Sample a random sinus-like scene and voxelise it (about a second for the default size)."""
    from scipy.ndimage import gaussian_filter

    main = make_tube(rng, np.zeros(3), np.array([1.0, 0.0, 0.0]), length_mm, base_radius_mm, chambers)
    tubes = [main]
    for _ in range(branches):
        s0 = rng.uniform(0.2, 0.7) * length_mm
        p0, t0, n0, b0 = main.frame_at(s0)
        axis = np.cos(rng.uniform(0, 2 * np.pi)) * n0 + np.sin(rng.uniform(0, 2 * np.pi)) * b0
        axis -= (axis @ t0) * t0
        direction = geometry.rotvec_to_matrix(axis / np.linalg.norm(axis) * np.deg2rad(rng.uniform(35, 60))) @ t0
        tubes.append(make_tube(rng, p0, direction, rng.uniform(20, 35), base_radius_mm * rng.uniform(0.55, 0.8),
                               chambers=int(rng.integers(0, 2))))
    pad = 3.0
    all_pts = np.concatenate([t.points for t in tubes])
    rmax = max(float(t.radius.max()) for t in tubes)
    lo = all_pts.min(0) - rmax - pad
    hi = all_pts.max(0) + rmax + pad
    nx, ny, nz = (int(v) for v in np.ceil((hi - lo) / voxel_mm).astype(int) + 1)
    field = _wall_field(tubes, lo, (nz, ny, nx), voxel_mm, pad)
    # Normals from a lightly smoothed field: the trilinear gradient is only C0, and its voxel facets would show in
    # the specular highlights.
    gz, gy, gx = np.gradient(gaussian_filter(field, 0.8), voxel_mm)
    coarse_shape = tuple(max(8, int(np.ceil(n * voxel_mm / RICHNESS_VOXEL_MM)) + 1) for n in (nz, ny, nx))
    richness_raw = _band_noise(rng, coarse_shape, [(RICHNESS_SCALE_MM / RICHNESS_VOXEL_MM, 1.0)])
    # A steep sigmoid: large connected regions are either clearly smooth or clearly rich, with short transitions.
    richness = (1.0 / (1.0 + np.exp(-5.0 * (richness_raw - 0.1)))).astype(np.float32)
    volume = np.stack([gx, gy, gz], -1).astype(np.float32)
    textures = textures if textures is not None else make_textures(rng)
    hue = rng.uniform(-0.05, 0.05)
    albedo = np.array([0.33 + hue, 0.38 + 0.5 * hue, 0.86], np.float32)
    return Scene(tubes, lo.astype(np.float64), voxel_mm, np.ascontiguousarray(field, np.float32), volume, richness,
                 textures, albedo)
