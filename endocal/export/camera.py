"""camera.json in the calibration formats of other tools: OpenCV FileStorage YAML and ROS ``camera_info`` YAML.

ROS (``sensor_msgs/CameraInfo``, the YAML of ``camera_calibration_parsers``): ``image_width``, ``image_height``,
``camera_name``, ``camera_matrix`` K, ``distortion_model`` (``plumb_bob`` = OpenCV's ``[k1 k2 p1 p2 k3]``,
``equidistant`` = ``cv2.fisheye``'s ``[k1 k2 k3 k4]``), ``distortion_coefficients`` D, ``rectification_matrix`` R
(identity for a monocular camera) and ``projection_matrix`` P = ``[K | 0]`` (the rectified image keeps K), each
matrix as ``{rows, cols, data}``. Plain YAML (no ``%YAML:1.0`` directive or ``!!opencv-matrix`` tags), so any YAML
parser reads it; OpenCV's FileStorage YAML is the other format and only OpenCV reads it.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from endocal.artifacts import atomic_path
from endocal.camera import CameraModel

ROS_DISTORTION_MODELS = {"pinhole": "plumb_bob", "fisheye": "equidistant"}


def ros_camera_info(camera: CameraModel, camera_name: str = "endoscope") -> dict[str, Any]:
    """The fields of a ROS ``camera_info`` YAML for ``camera`` (matrices as ``{rows, cols, data}``)."""
    def matrix(a: np.ndarray) -> dict[str, Any]:
        a = np.atleast_2d(np.asarray(a, dtype=np.float64))
        return {"rows": a.shape[0], "cols": a.shape[1], "data": [float(v) for v in a.ravel()]}

    return {"image_width": camera.width, "image_height": camera.height, "camera_name": camera_name,
            "camera_matrix": matrix(camera.K), "distortion_model": ROS_DISTORTION_MODELS[camera.model],
            "distortion_coefficients": matrix(camera.dist), "rectification_matrix": matrix(np.eye(3)),
            "projection_matrix": matrix(np.hstack([camera.K, np.zeros((3, 1))]))}


def _yaml_float(value: float) -> str:
    """``value`` as a YAML 1.1 float: PyYAML (ROS's Python tools) reads ``1e-05`` as a string, since its float
    pattern needs a dot in the mantissa and a signed exponent, so write ``1.0e-05``."""
    if not math.isfinite(value):
        return ".nan" if math.isnan(value) else (".inf" if value > 0 else "-.inf")
    mantissa, e, exponent = repr(value).partition("e")
    return (mantissa if "." in mantissa else mantissa + ".0") + e + exponent


def _yaml_value(value: Any) -> str:
    if isinstance(value, list):
        return "[" + ", ".join(_yaml_float(v) for v in value) + "]"
    return _yaml_float(value) if isinstance(value, float) else str(value)


def write_ros_yaml(camera: CameraModel, path: str | os.PathLike, force: bool = False, comment: str | None = None,
                   camera_name: str = "endoscope") -> Path:
    """Write ``camera`` as a ROS ``camera_info`` YAML (atomic; an existing file only with ``force``), ``comment`` as
    a YAML comment at the top."""
    # Every line of the comment is one: a newline in it (a file name can hold one) would start YAML content.
    lines = [f"# {line}" for line in comment.splitlines()] if comment else []
    for key, value in ros_camera_info(camera, camera_name).items():
        if isinstance(value, dict):
            lines.append(f"{key}:")
            lines += [f"  {k}: {_yaml_value(v)}" for k, v in value.items()]
        else:
            lines.append(f"{key}: {_yaml_value(value)}")
    with atomic_path(path, force=force) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return Path(path)


def write_opencv_yaml(camera: CameraModel, path: str | os.PathLike, force: bool = False,
                      comment: str | None = None) -> Path:
    """Write ``camera`` as OpenCV FileStorage YAML (``CameraModel.to_opencv_yaml``), atomically."""
    path = Path(path)
    # FileStorage picks YAML / XML / JSON from the extension, so the temporary name keeps it.
    with atomic_path(path, force=force, suffix=f".part{path.suffix}") as tmp:
        camera.to_opencv_yaml(tmp, comment)
    return path


CAMERA_FORMATS = {"ros": write_ros_yaml, "opencv": write_opencv_yaml}


def export_camera(camera_json: str | os.PathLike, out: str | os.PathLike, to: str, force: bool = False) -> Path:
    """Convert a camera.json to ``to`` (``ros`` or ``opencv``) YAML at ``out``; the file's first comment names the
    endo version and the camera.json with its SHA-256."""
    from endocal import __version__
    from endocal.artifacts import sha256_file
    from endocal.errors import SettingError

    if to not in CAMERA_FORMATS:
        raise SettingError("to", "camera format", to, f"is not one of {', '.join(CAMERA_FORMATS)}")
    camera = CameraModel.load(camera_json)
    comment = f"endo {__version__}: {to} export of {camera_json} (endo.camera, sha256 {sha256_file(camera_json)})"
    return CAMERA_FORMATS[to](camera, out, force=force, comment=comment)
