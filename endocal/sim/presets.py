"""Simulation presets: the lens models and the size of a synthetic session (``tiny``, ``fast``, ``demo``, ``bench``).

``fast`` is ``endo demo --fast``. Both demo presets record many short sequences, because the policy generalises with
the number of scenes it has seen, not with the length of one: trained on 8 scenes (~1,300 windows) the tiny policy
memorised them and scored worse than the mean motion on new ones; on 28 scenes (~2,400 windows) it generalised.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from endocal.camera import CameraModel, FovCircle
from endocal.checkerboard import BoardSpec
from endocal.errors import EndoError

LENSES = ("pinhole", "fisheye")
# Half the field of view across the FOV circle: sinus endoscopes (0 deg, 4 mm) see about 70-90 deg.
HALF_FOV_DEG = {"pinhole": 39.0, "fisheye": 44.0}


def make_camera(lens: str, size: int, rng: np.random.Generator | None = None) -> CameraModel:
    """A square endoscope camera of ``size`` pixels with a circular FOV in a black frame.

    ``pinhole``: radial-tangential (OpenCV ``[k1 k2 p1 p2 k3]``) barrel distortion, about 78 deg across the FOV
    circle. ``fisheye``: Kannala-Brandt (``cv2.fisheye``) with about 88 deg across the circle. With ``rng`` the
    focal length (+-3 %), principal point (+-1.5 % of the size) and distortion (+-10 %) are perturbed, so every
    session needs its own calibration.
    """
    if lens not in LENSES:
        raise EndoError(f"unknown lens {lens!r}; choose one of {', '.join(LENSES)}")
    c = (size - 1) / 2.0
    radius = 0.47 * size
    if lens == "pinhole":
        dist = np.array([-0.12, 0.03, 0.0008, -0.0006, -0.004])
        r2 = np.tan(np.deg2rad(HALF_FOV_DEG["pinhole"])) ** 2
        f = radius / (np.sqrt(r2) * (1 + r2 * (dist[0] + r2 * (dist[1] + r2 * dist[4]))))
    else:
        theta_max = np.deg2rad(HALF_FOV_DEG["fisheye"])
        dist = np.array([0.03, -0.012, 0.004, -0.0008])
        t2 = theta_max**2
        f = radius / (theta_max * (1 + t2 * (dist[0] + t2 * (dist[1] + t2 * (dist[2] + t2 * dist[3])))))
    fy_scale, cx, cy, fov_c = 1.0, c, c, (c, c)
    if rng is not None:
        f *= rng.uniform(0.97, 1.03)
        fy_scale = 1.0 + rng.uniform(-0.004, 0.004)
        cx, cy = c + rng.uniform(-0.015, 0.015, 2) * size
        dist = dist * rng.uniform(0.9, 1.1, dist.shape)
        # The FOV circle is set by the scope's optics, a little off the principal point on real endoscopes.
        fov_c = tuple(c + rng.uniform(-1.5, 1.5, 2))
    K = np.array([[f, 0.0, cx], [0.0, f * fy_scale, cy], [0.0, 0.0, 1.0]])
    return CameraModel(lens, size, size, K, dist, FovCircle(float(fov_c[0]), float(fov_c[1]), radius))


@dataclass(frozen=True)
class Preset:
    """How big a synthetic session is. ``sequences`` lists (side, phase) recorded per specimen; with ``challenge``
    the first sequence of the last test specimen is a challenge sequence (fluid film on the lens, washout, fast
    moves: hard for feature matching the way the worst real videos are); ``calib_sweep`` sweeps the calibration
    board over the whole FOV (``endocal.sim.calibration.board_sweep``; images of 256 px and more, where the
    principal point, and with it the hand-eye rotation, needs the corners at the rim)."""

    name: str
    image_size: int
    lens: str
    specimens: int
    sequences: tuple[tuple[str, str], ...]
    frames: tuple[int, int]
    split: tuple[int, int, int]
    calib_duration_s: float
    scene_length_mm: float
    fps: float = 30.0
    dropout_interval_s: float = 10.0
    workers: int = 2
    board: BoardSpec = BoardSpec(9, 6, 2.5)
    challenge: bool = False
    calib_sweep: bool = False


PRESETS: dict[str, Preset] = {
    "tiny": Preset("tiny", 192, "pinhole", 3, (("left", "pre"),), (60, 60), (1, 1, 1), 6.0, 60.0,
                   dropout_interval_s=6.0, workers=1),
    "fast": Preset("fast", 192, "pinhole", 14, (("left", "pre"),), (90, 90), (12, 1, 1), 6.0, 60.0,
                   dropout_interval_s=6.0),
    "demo": Preset("demo", 256, "pinhole", 16, (("left", "pre"), ("right", "post")), (90, 120), (12, 2, 2), 24.0,
                   70.0, challenge=True, calib_sweep=True),
    "bench": Preset("bench", 320, "fisheye", 10, (("left", "pre"), ("right", "pre"), ("left", "post")),
                    (250, 350), (6, 2, 2), 30.0, 72.0, challenge=True, calib_sweep=True),
}


def get_preset(name: str) -> Preset:
    """The preset called ``name`` (EndoError listing the choices otherwise)."""
    if name not in PRESETS:
        raise EndoError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    return PRESETS[name]
