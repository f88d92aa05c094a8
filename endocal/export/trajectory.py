"""Trajectory files for evo and the SLAM benchmarks: TUM and KITTI, with the unit stated by the caller.

* TUM (Sturm et al. 2012): one pose per line ``t tx ty tz qx qy qz qw``, the pose ``T_world_camera``, the quaternion
  SCALAR-LAST, positions in METRES by the format's definition (evo reads them so). ``unit="mm"`` writes endo's
  internal millimetres instead, for tools that take the file's numbers as they are.
* KITTI odometry (Geiger et al. 2012): one pose per line, the 12 numbers of the 3x4 ``[R | t]`` of
  ``T_world_camera`` row by row, metres; the format has no time column, so the times go to ``times/<name>`` beside
  it (one time per line, as KITTI's ``times.txt``, in a folder of its own so that ``evo_traj kitti *.txt`` does not
  read it as poses). Row i is the i-th pose WRITTEN, not frame i, once frames lack a pose.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from endocal.artifacts import atomic_path
from endocal.errors import SettingError
from endocal.geometry import matrix_to_quat

UNITS = {"m": 1e-3, "mm": 1.0}  # factor from endo's millimetres to the unit written


def unit_factor(unit: str) -> float:
    """Factor that turns millimetres into ``unit`` (``m`` or ``mm``)."""
    if unit not in UNITS:
        raise SettingError("unit", "unit", unit, f"is not one of {', '.join(UNITS)}")
    return UNITS[unit]


def _finite(times: np.ndarray, T_world_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    times = np.asarray(times, dtype=np.float64)
    T = np.asarray(T_world_camera, dtype=np.float64).reshape(-1, 4, 4)
    if len(times) != len(T):
        raise ValueError(f"{len(times)} times for {len(T)} poses")
    # A trajectory file lists poses; frames without one (NaN) are simply absent, as in any SLAM output.
    keep = np.all(np.isfinite(T.reshape(len(T), -1)), axis=1) & np.isfinite(times)
    return times[keep], T[keep]


def write_tum(path: str | os.PathLike, times: np.ndarray, T_world_camera: np.ndarray, *, unit: str,
              force: bool = False) -> int:
    """Write ``T_world_camera`` (M, 4, 4, mm) at ``times`` (M, s) as a TUM file in ``unit``; NaN poses are left out.

    Returns the number of poses written.
    """
    scale = unit_factor(unit)
    times, T = _finite(times, T_world_camera)
    q = matrix_to_quat(T[:, :3, :3])
    t = T[:, :3, 3] * scale
    # 12 decimals of a metre are a nanometre: evo's figures then match endo's to far below 1e-6 mm.
    lines = [f"{ti:.9f} {x:.12f} {y:.12f} {z:.12f} {qx:.15f} {qy:.15f} {qz:.15f} {qw:.15f}"
             for ti, (x, y, z), (qw, qx, qy, qz) in zip(times, t, q, strict=True)]
    with atomic_path(path, force=force) as tmp:
        tmp.write_text(f"# timestamp tx ty tz qx qy qz qw (T_world_camera, {unit})\n" + "".join(
            line + "\n" for line in lines))
    return len(lines)


def kitti_times_path(path: str | os.PathLike) -> Path:
    """The time sidecar of a KITTI trajectory file: ``times/<name>`` in its folder."""
    path = Path(path)
    return path.parent / "times" / path.name


def write_kitti(path: str | os.PathLike, times: np.ndarray, T_world_camera: np.ndarray, *, unit: str,
                force: bool = False) -> int:
    """Write ``T_world_camera`` (M, 4, 4, mm) as a KITTI pose file in ``unit`` and the times (s) beside it
    (``kitti_times_path``); NaN poses are left out of both. Returns the number of poses written."""
    scale = unit_factor(unit)
    times, T = _finite(times, T_world_camera)
    rows = T[:, :3, :].copy()
    rows[:, :, 3] *= scale
    lines = [" ".join(f"{v:.12e}" for v in row.ravel()) for row in rows]
    times_path = kitti_times_path(path)
    times_path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, force=force) as tmp, atomic_path(times_path, force=force) as tmp_times:
        tmp.write_text("".join(line + "\n" for line in lines))
        tmp_times.write_text("".join(f"{ti:.9f}\n" for ti in times))
    return len(lines)


FORMATS = {"tum": write_tum, "kitti": write_kitti}
