"""What a simulated scene is: a voxelised free-space field with wall normals and a texture-richness field, the
scope's passage through it (``Tube``), and the triplanar texture atlases of the mucosa.

The free space is ``f(p) > 0``; ``f`` approximates the distance to the wall, which is what sphere tracing needs (Hart,
"Sphere tracing", The Visual Computer 1996). It is sampled once per scene on a voxel grid, together with its gradient
(the wall normal) and a smooth texture-richness field, so each frame's ray casting is a few trilinear look-ups per
ray. The scene family itself (the nasal cavity) is built in ``endocal.sim.nasal``.

Surface colour uses triplanar mapping (three world-axis-aligned atlases blended by the normal) so the texture needs
no surface parametrisation. The richness field in [0, 1] scales how strongly the vessel network shows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SAMPLE_STEP_MM = 0.25
RICHNESS_VOXEL_MM = 1.5
# Vessel-poor and vessel-rich wall regions alternate on about this scale (std of the Gaussian low-pass, mm).
RICHNESS_SCALE_MM = 8.0


@dataclass(frozen=True)
class Tube:
    """A passage the scope travels: centerline samples (N, 3) mm at ``SAMPLE_STEP_MM`` spacing, unit tangents,
    normals and binormals (N, 3), and the free space around each sample (radius, N, mm)."""

    points: np.ndarray
    tangents: np.ndarray
    normals: np.ndarray
    binormals: np.ndarray
    radius: np.ndarray

    @property
    def length_mm(self) -> float:
        """Arc length of the centerline (mm)."""
        return SAMPLE_STEP_MM * (len(self.points) - 1)


@dataclass(frozen=True)
class Textures:
    """Triplanar texture atlases with a small blur pyramid against aliasing (a coarse mipmap).

    ``maps`` (L, 3, A, A, 4) float32: per pyramid level and per plane (yz, xz, xy) the zero-mean detail (channel 0),
    the vessel map (channel 1) and the slope of the wet mucosa's micro-relief along the plane's two axes (channels 2
    and 3, dimensionless); level l is blurred by ``MIP_SIGMAS_PX[l]``. ``atlas_mm`` is mm per atlas pixel.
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
        """The passage the scope travels along."""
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


def band_noise(rng: np.random.Generator, shape: tuple[int, ...], scales_px: list[tuple[float, float]]) -> np.ndarray:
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


def _texture_atlas(rng: np.random.Generator, size: int, pixel_mm: float) -> tuple[np.ndarray, ...]:
    """A mucosa detail atlas (zero-mean, mostly coarse noise: soft shading with sparse fine grain), a vessel map
    (branching dark ridges at three scales) and the slopes of the wet surface's micro-relief, all tileable."""
    detail = band_noise(rng, (size, size), [(s / pixel_mm, a) for s, a in ((0.15, 0.12), (0.5, 0.35), (1.5, 0.8),
                                                                             (3.0, 1.0))])
    vessels = np.zeros((size, size), np.float32)
    for scale_mm, width, strength in ((3.0, 0.08, 1.0), (1.2, 0.07, 0.75), (0.5, 0.08, 0.5)):
        field = band_noise(rng, (size, size), [(scale_mm / pixel_mm, 1.0)])
        # Zero crossings of smooth noise form branching, vessel-like curves; a second field makes them end.
        keep = band_noise(rng, (size, size), [(2 * scale_mm / pixel_mm, 1.0)]) > -0.2
        vessels = np.maximum(vessels, strength * keep * np.exp(-0.5 * (field / width) ** 2))
    # Micro-relief (mm): bumps of ~0.5-1.5 mm under a mucus film; its slopes scatter the specular glints. Shallow
    # (slopes of about 10 deg): deeper relief glittered with dozens of glints over any wall facing the scope.
    relief = 0.13 * band_noise(rng, (size, size), [(0.5 / pixel_mm, 0.6), (1.5 / pixel_mm, 1.0)])
    slope_v, slope_u = np.gradient(relief, pixel_mm)
    return detail, vessels, slope_u.astype(np.float32), slope_v.astype(np.float32)
