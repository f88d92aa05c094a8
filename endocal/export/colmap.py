"""A COLMAP text model (``cameras.txt``, ``images.txt``, ``points3D.txt``) from known camera poses.

COLMAP's conventions (colmap.github.io/format.html), converted here at the edge:

* ``images.txt``: ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` then one line of 2-D points (left empty: no
  features). The pose is world-to-camera, ``T_camera_world``, the quaternion scalar-first.
* ``cameras.txt``: ``CAMERA_ID PINHOLE WIDTH HEIGHT fx fy cx cy``. COLMAP puts the centre of the top-left pixel at
  (0.5, 0.5), OpenCV (and endo) at (0, 0), so the principal point is written half a pixel further on.
* ``points3D.txt``: empty (the model only carries poses, the usual start for triangulation, NeRF or splatting).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from endocal.artifacts import atomic_path
from endocal.camera import CameraModel
from endocal.errors import EndoError
from endocal.export.trajectory import unit_factor
from endocal.geometry import invert, matrix_to_quat
from endocal.textfile import write_image

# OpenCV pixel centres are integers, COLMAP's sit at +0.5.
COLMAP_PIXEL_OFFSET = 0.5


def colmap_pinhole_params(camera: CameraModel) -> list[float]:
    """``fx fy cx cy`` of a distortion-free camera in COLMAP's pixel convention."""
    if camera.model != "pinhole" or np.any(camera.dist != 0):
        raise EndoError(f"a COLMAP PINHOLE camera has no distortion, this one is {camera.model} with "
                        f"{camera.dist.tolist()}; export the undistorted shard images")
    return [camera.fx, camera.fy, camera.cx + COLMAP_PIXEL_OFFSET, camera.cy + COLMAP_PIXEL_OFFSET]


def write_colmap_text(model_dir: str | os.PathLike, camera: CameraModel, names: Sequence[str],
                      T_world_camera: np.ndarray, *, unit: str = "mm", force: bool = False) -> Path:
    """Write ``cameras.txt`` (one PINHOLE camera), ``images.txt`` (one image per name with ``T_world_camera``
    (M, 4, 4, mm) written as COLMAP's world-to-camera in ``unit``) and an empty ``points3D.txt`` into ``model_dir``.

    Each file is written atomically, an existing one only with ``force``; returns ``model_dir``.
    """
    model_dir = Path(model_dir)
    T = np.asarray(T_world_camera, dtype=np.float64).reshape(-1, 4, 4)
    if len(names) != len(T):
        raise ValueError(f"{len(names)} image names for {len(T)} poses")
    if not np.all(np.isfinite(T)):
        raise ValueError("every image of a COLMAP model needs a pose; leave untracked frames out")
    fx, fy, cx, cy = colmap_pinhole_params(camera)
    T_camera_world = invert(T)
    q = matrix_to_quat(T_camera_world[:, :3, :3])
    t = T_camera_world[:, :3, 3] * unit_factor(unit)
    images = [f"# Image list with two lines of data per image (poses T_camera_world, {unit}):\n",
              "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n", "#   POINTS2D[] as (X, Y, POINT3D_ID)\n",
              f"# Number of images: {len(names)}, mean observations per image: 0\n"]
    for i, (name, qi, ti) in enumerate(zip(names, q, t, strict=True), start=1):
        images.append(f"{i} " + " ".join(f"{v:.17g}" for v in (*qi, *ti)) + f" 1 {name}\n\n")
    files = {
        "cameras.txt": "# Camera list with one line of data per camera:\n"
                       "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n# Number of cameras: 1\n"
                       f"1 PINHOLE {camera.width} {camera.height} " + " ".join(f"{v:.17g}" for v in
                                                                              (fx, fy, cx, cy)) + "\n",
        "images.txt": "".join(images),
        "points3D.txt": "# 3D point list with one line of data per point:\n"
                        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
                        "# Number of points: 0, mean track length: 0\n",
    }
    for name, text in files.items():
        with atomic_path(model_dir / name, force=force) as tmp:
            tmp.write_text(text)
    return model_dir


def write_images(image_dir: str | os.PathLike, names: Sequence[str], images_rgb: np.ndarray,
                 force: bool = False) -> None:
    """Write RGB uint8 images (M, H, W, 3) as ``image_dir/<name>`` (PNG, each file atomically; an existing one only
    with ``force``)."""
    import cv2

    for name, rgb in zip(names, images_rgb, strict=True):
        with atomic_path(Path(image_dir) / name, force=force, suffix=".png") as tmp:
            write_image(tmp, cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR), Path(image_dir) / name)
