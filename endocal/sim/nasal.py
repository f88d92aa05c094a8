"""A nasal-cavity scene family: one side of the nose from the nostril to the choana, as a voxel free-space field.

World frame of a specimen (mm): x runs from the nostril (x = 0) back to the choana, z up from the nasal floor, and
|y| grows from the septum (y near 0) to the lateral wall; the left side has y >= 0 and the right side is its mirror
image (y -> -y). The free space is a smooth intersection of the envelope terms (floor, roof, septum, lateral wall,
front and back) minus the solid turbinates: ``f = smin(envelope, turbinates)`` with a polynomial smooth minimum
(Quilez, "Smooth minimum", 2013), so corners are rounded like mucosa; every term is divided by its gradient norm so
``f`` stays a distance bound for sphere tracing (Hart 1996). Sinus openings and, post-operatively, the opened sinus
cavities are carved in with a smooth maximum.

Anatomy (Netter-style textbook proportions, each dimension varied per specimen): a low vestibule that rises to a
tall, narrow cavity; the inferior turbinate along the lateral wall above the floor with the inferior meatus beneath
and behind it, the middle turbinate above it with the middle meatus and the maxillary ostium, a narrow olfactory
cleft at the roof and the sphenoid ostium at the back-top; the cavity narrows toward the choana. Post-operative:
the anterior middle turbinate is resected, the inferior turbinate reduced, the maxillary antrostomy and the
ethmoid cells opened. The scope's path (``Scene.tubes[0]``) runs along the common meatus between the septum and the
turbinates.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from endocal.sim.scene import (
    RICHNESS_SCALE_MM,
    RICHNESS_VOXEL_MM,
    SAMPLE_STEP_MM,
    Scene,
    Textures,
    Tube,
    band_noise,
    make_textures,
)

# Amplitude (std, mm) and correlation length (mm) of the mucosal folds on every wall.
FOLD_MM = 0.2
FOLD_SCALE_MM = 3.0


@dataclass(frozen=True)
class NasalShape:
    """Per-specimen dimensions (mm) of one nasal cavity side; ``post`` selects the post-operative anatomy."""

    length: float
    height: float
    floor_width: float
    roof_width: float
    vestibule_height: float
    common_gap: float
    septal_bump: float
    septal_bump_x: float
    it_radii: tuple[float, float]
    it_height: float
    it_extent: tuple[float, float]
    mt_radii: tuple[float, float]
    mt_height: float
    mt_extent: tuple[float, float]
    ostium_radius: float
    post: bool


def sample_shape(rng: np.random.Generator, length_mm: float = 70.0) -> NasalShape:
    """Random pre-operative specimen dimensions around textbook adult proportions (each varied by about +-15 %)."""
    def v(lo: float, hi: float) -> float:
        return float(rng.uniform(lo, hi))

    length = length_mm * v(0.88, 1.12)
    return NasalShape(
        length=length, height=v(36.0, 44.0), floor_width=v(14.0, 18.0), roof_width=v(4.5, 6.5),
        vestibule_height=v(11.0, 15.0), common_gap=v(4.5, 6.5), septal_bump=v(0.0, 2.5),
        septal_bump_x=v(0.3, 0.6) * length, it_radii=(v(4.0, 5.0), v(4.5, 5.8)), it_height=v(9.0, 11.5),
        it_extent=(v(0.12, 0.18) * length, v(0.82, 0.9) * length), mt_radii=(v(2.4, 3.2), v(4.5, 6.0)),
        mt_height=v(22.0, 27.0), mt_extent=(v(0.30, 0.38) * length, v(0.85, 0.92) * length),
        ostium_radius=v(1.8, 2.6), post=False)


def operated(shape: NasalShape, rng: np.random.Generator, phase: str) -> NasalShape:
    """The same specimen during (``intra``: anterior middle turbinate resected) or after surgery (``post``: also the
    inferior turbinate reduced, a wide maxillary antrostomy and opened ethmoid and sphenoid cells)."""
    if phase == "pre":
        return shape
    x0, x1 = shape.mt_extent
    resected = replace(shape, mt_extent=(x0 + rng.uniform(0.12, 0.2) * shape.length, x1))
    if phase == "intra":
        return resected
    return replace(resected, it_radii=(0.7 * shape.it_radii[0], shape.it_radii[1]),
                   ostium_radius=float(rng.uniform(6.0, 8.0)), post=True)


def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum of two distance fields with blend radius ``k`` (mm)."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def _smax(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    return -_smin(-a, -b, k)


def _ramp(x: np.ndarray, x0: float, x1: float) -> np.ndarray:
    """Smoothstep from 0 at ``x0`` to 1 at ``x1``."""
    u = np.clip((x - x0) / (x1 - x0), 0.0, 1.0)
    return u * u * (3 - 2 * u)


def _profile(shape: NasalShape, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Roof height and floor-level lateral width along x: a low vestibule rising to the body, lower at the choana."""
    rise = _ramp(x, 0.0, 0.3 * shape.length)
    fall = _ramp(x, 0.75 * shape.length, shape.length)
    roof = shape.vestibule_height + (shape.height - shape.vestibule_height) * rise - 0.45 * shape.height * fall
    width = shape.floor_width * (0.6 + 0.4 * rise) * (1.0 - 0.3 * fall)
    return roof, width


def _ellipsoid(p: tuple[np.ndarray, ...], centre: tuple[float, ...], radii: tuple[float, ...]) -> np.ndarray:
    """Approximate signed distance to an ellipsoid (positive outside), scaled by the smallest radius."""
    q = sum(((pi - ci) / ri) ** 2 for pi, ci, ri in zip(p, centre, radii, strict=True))
    return (np.sqrt(q) - 1.0) * min(radii)


def _turbinate(x: np.ndarray, y: np.ndarray, z: np.ndarray, extent: tuple[float, float], y_medial: float,
               height: float, radii: tuple[float, float], lateral: np.ndarray) -> np.ndarray:
    """A turbinate: an elongated scroll (elliptic cross-section, tapered ends) hanging from the lateral wall by a
    thin lamina, with a meatus gap between its lateral side and the wall. Signed distance, positive outside."""
    x0, x1 = extent
    u = np.clip((x - x0) / (x1 - x0), 0.0, 1.0)
    taper = np.sqrt(np.clip(np.sin(np.pi * np.clip(u, 0.02, 0.98)), 0.05, 1.0))
    ry, rz = radii[0] * taper, radii[1] * taper
    yc = y_medial + ry
    along = np.maximum(x0 - x, x - x1)
    body = np.sqrt(((y - yc) / ry) ** 2 + ((z - height) / rz) ** 2) - 1.0
    body = np.maximum(body * np.minimum(ry, rz), along)
    lamina_z = height + 0.75 * rz
    lamina = np.maximum(np.abs(z - lamina_z) - 0.8, np.maximum(yc - y, y - lateral - 1.0))
    return _smin(body, np.maximum(lamina, along), 1.0)


def nasal_field(shape: NasalShape, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Free-space field f (mm, positive inside the cavity) at points given in the left-side specimen frame."""
    roof, width = _profile(shape, x)
    lateral = width - (width - shape.roof_width) * np.clip(z / np.maximum(roof, 1.0), 0.0, 1.0)
    septum = shape.septal_bump * np.exp(-0.5 * (((x - shape.septal_bump_x) / 10.0) ** 2 + ((z - 18.0) / 7.0) ** 2))
    slope = max(shape.height / (0.3 * shape.length), 1e-3)
    env = _smin(z, (roof - z) / np.sqrt(1 + slope**2), 2.0)
    env = _smin(env, y - septum, 1.5)
    env = _smin(env, (lateral - y) / np.sqrt(1 + ((width - shape.roof_width) / shape.height) ** 2), 2.0)
    env = _smin(env, np.minimum(x + 4.0, shape.length + 4.0 - x), 3.0)
    it = _turbinate(x, y, z, shape.it_extent, shape.common_gap, shape.it_height, shape.it_radii, lateral)
    mt = _turbinate(x, y, z, shape.mt_extent, shape.common_gap - 0.5, shape.mt_height, shape.mt_radii, lateral)
    f = _smin(env, _smin(it, mt, 1.0), 1.2)
    # Maxillary ostium in the middle meatus (pre-op a small dark hole, post-op a wide antrostomy into the sinus).
    ox = 0.45 * shape.length
    oz = 0.5 * (shape.it_height + shape.mt_height) + 2.0
    ostium_y = shape.floor_width * 0.85
    f = _smax(f, -_ellipsoid((x, y, z), (ox, ostium_y, oz), (shape.ostium_radius * 1.3, 4.0, shape.ostium_radius)),
              1.0)
    sinus_r = (16.0, 11.0, 13.0) if shape.post else (4.0, 3.0, 3.0)
    f = _smax(f, -_ellipsoid((x, y, z), (ox, ostium_y + sinus_r[1] + 1.0, oz - 2.0), sinus_r), 1.5)
    # Sphenoid ostium at the back of the roof; opened wide after surgery.
    sph_r = 6.0 if shape.post else 2.0
    f = _smax(f, -_ellipsoid((x, y, z), (shape.length * 0.93, 2.5, 0.55 * shape.height), (sph_r, sph_r, sph_r)),
              1.0)
    if shape.post:
        for k in range(3):
            centre = (0.4 * shape.length + 7.0 * k, shape.roof_width + 3.0, shape.mt_height + 6.0 + 1.5 * k)
            f = _smax(f, -_ellipsoid((x, y, z), centre, (4.5, 3.5, 3.5)), 1.5)
    return f


def _path_points(shape: NasalShape, rng: np.random.Generator) -> np.ndarray:
    """Waypoints of the scope along the common meatus, nostril to choana (left-side frame), mildly jittered."""
    gap = shape.common_gap
    xs = np.array([1.0, 0.15, 0.35, 0.55, 0.75, 0.9]) * shape.length
    xs[0] = 1.0
    zs = np.array([0.55 * shape.vestibule_height, shape.it_height + 4.0, shape.it_height + 6.5,
                   shape.it_height + 6.0, shape.it_height + 5.0, shape.it_height + 2.0])
    ys = np.full(len(xs), 0.5 * gap)
    points = np.stack([xs, ys, zs], 1)
    points[1:, 1:] += rng.uniform(-0.5, 0.5, (len(xs) - 1, 2))
    return points


def path_tube(waypoints: np.ndarray, scene: Scene, clearance_mm: float = 1.6) -> Tube:
    """A ``Tube`` along a smooth curve through ``waypoints`` (cubic spline, 0.25 mm samples), pushed up the field's
    gradient where it passes closer than ``clearance_mm`` to the wall and smoothed again; its normal is the world up
    direction made orthogonal and its radius the free-space field at each sample."""
    from scipy.interpolate import CubicSpline
    from scipy.ndimage import gaussian_filter1d

    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(waypoints, axis=0), axis=1))])
    dense = CubicSpline(chord, waypoints, bc_type="natural")(np.linspace(0, chord[-1], 2000))
    for _ in range(10):
        gradient = scene.sample_gradient(dense).astype(np.float64)
        gradient /= np.maximum(np.linalg.norm(gradient, axis=1, keepdims=True), 1e-6)
        push = np.clip(clearance_mm - scene.sample_field(dense), 0.0, 0.5)
        dense = gaussian_filter1d(dense + push[:, None] * gradient, 6.0, axis=0, mode="nearest")
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    s = np.arange(0.0, arc[-1], SAMPLE_STEP_MM)
    points = np.stack([np.interp(s, arc, dense[:, k]) for k in range(3)], 1)
    tangents = np.gradient(points, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    up = np.array([0.0, 0.0, 1.0])
    normals = up - (tangents @ up)[:, None] * tangents
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    radius = np.maximum(np.asarray(scene.sample_field(points), dtype=np.float64), 0.1)
    return Tube(points, tangents, normals, np.cross(tangents, normals), radius)


def build_nasal_scene(rng: np.random.Generator, side: str = "left", phase: str = "pre", length_mm: float = 70.0,
                      voxel_mm: float = 0.5, textures: Textures | None = None) -> Scene:
    """Sample a specimen's nasal cavity (``side`` left or right, mirrored; ``phase`` pre/intra/post) and voxelise
    it; ``Scene.main`` is the scope's path along the common meatus."""
    shape = operated(sample_shape(rng, length_mm), rng, phase)
    return voxelise_shape(rng, shape, side, voxel_mm, textures)


def voxelise_shape(rng: np.random.Generator, shape: NasalShape, side: str, voxel_mm: float = 0.5,
                   textures: Textures | None = None) -> Scene:
    """The ``Scene`` of one specimen shape on a ``voxel_mm`` grid, mirrored for the right side."""
    from scipy.ndimage import gaussian_filter

    mirror = -1.0 if side == "right" else 1.0
    lo = np.array([-6.0, -4.0, -3.0])
    hi = np.array([shape.length + 6.0, shape.floor_width + 30.0, shape.height + 6.0])
    nx, ny, nz = (int(v) for v in np.ceil((hi - lo) / voxel_mm).astype(int) + 1)
    if mirror < 0:
        # The right side's grid is the left one's mirror image, voxel for voxel.
        lo[1] = -(lo[1] + (ny - 1) * voxel_mm)
    z, y, x = (lo[::-1][a] + voxel_mm * np.arange(n, dtype=np.float32) for a, n in enumerate((nz, ny, nx)))
    field = nasal_field(shape, x[None, None, :], mirror * y[None, :, None], z[:, None, None]).astype(np.float32)
    # Mucosal folds and swellings: a smooth 3-D relief (FOLD_MM = 0.2 mm std, correlated over FOLD_SCALE_MM) added to
    # the wall (kept mirror-symmetric).
    folds = band_noise(rng, (nz, ny, nx), [(FOLD_SCALE_MM / voxel_mm, 1.0)])
    field = np.clip(field + FOLD_MM * (folds if mirror > 0 else folds[:, ::-1]), -3.0, None)
    gz, gy, gx = np.gradient(gaussian_filter(field, 0.8), voxel_mm)
    coarse_shape = tuple(max(8, int(np.ceil(n * voxel_mm / RICHNESS_VOXEL_MM)) + 1) for n in (nz, ny, nx))
    richness_raw = band_noise(rng, coarse_shape, [(RICHNESS_SCALE_MM / RICHNESS_VOXEL_MM, 1.0)])
    # Operated mucosa is inflamed and scarred: more of it shows a dense vessel network.
    richness = (1.0 / (1.0 + np.exp(-4.0 * (richness_raw - (0.0 if shape.post else 0.2))))).astype(np.float32)
    textures = textures if textures is not None else make_textures(rng)
    hue = rng.uniform(-0.04, 0.04)
    albedo = np.array([0.2 + hue, 0.25 + 0.5 * hue, 0.8], np.float32)
    scene = Scene([], lo.astype(np.float64), voxel_mm, np.ascontiguousarray(field),
                  np.stack([gx, gy, gz], -1).astype(np.float32), richness, textures, albedo)
    waypoints = _path_points(shape, rng) * np.array([1.0, mirror, 1.0])
    scene.tubes.append(path_tube(waypoints, scene))
    return scene
