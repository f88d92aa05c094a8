"""Rigid-body geometry: the single home of every SE(3) / SO(3) / Sim(3) conversion in endo.

Conventions (stated here once; every other module follows them):

* ``T_a_b`` is a 4x4 float64 homogeneous rigid transform that maps points expressed in frame ``b`` into frame
  ``a``: ``p_a = T_a_b @ p_b``. The pose of ``b`` "in" ``a`` is ``T_a_b``. Composition chains frames:
  ``T_a_c = T_a_b @ T_b_c``.
* Frames: ``tracker`` (the NDI position sensor), ``marker`` (the tracked tool on the endoscope), ``camera``
  (optical centre, OpenCV axes: x right, y down, z forward), ``board`` (checkerboard, z into the board), ``ref``
  (optional reference tool on the specimen), ``anchor`` (the camera at a sequence's first valid frame).
* Hand-eye result is ``T_marker_camera`` (eye-in-hand); ``T_tracker_camera = T_tracker_marker @ T_marker_camera``.
* Units inside the code: millimetres, radians, seconds. Degrees appear only in reports.
* 6D vector = ``[rotvec (rad, axis * angle), t (mm)]`` of a transform.
* Quaternions inside the code are scalar-first ``(w, x, y, z)`` and renormalised on load; file readers convert.
* Anchored pose ``T_anchor_camera(t) = inv(T_tracker_camera(0)) @ T_tracker_camera(t)``; step action
  ``dT_i = inv(T_{i-1}) @ T_i`` (motion of frame i expressed in frame i-1).

All functions accept a single transform (shape ``(4, 4)``) or a stack (``(..., 4, 4)``) and vectorise over the
leading axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "Sim3",
    "angle_between",
    "apply",
    "compose",
    "from_rt",
    "geodesic_angle",
    "invert",
    "is_rigid",
    "matrix_to_quat",
    "matrix_to_rotvec",
    "nearest_rotation",
    "pose6d_to_matrix",
    "matrix_to_pose6d",
    "quat_to_matrix",
    "relative",
    "rotvec_to_matrix",
    "steps_from_poses",
    "poses_from_steps",
    "anchor",
    "umeyama",
]


def from_rt(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Build ``(..., 4, 4)`` transforms from rotations ``(..., 3, 3)`` and translations ``(..., 3)``."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(np.broadcast_shapes(R.shape[:-2], t.shape[:-1]) + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert(T_a_b: np.ndarray) -> np.ndarray:
    """Return ``T_b_a``, the exact rigid inverse (R^T, -R^T t) of ``T_a_b``."""
    T_a_b = np.asarray(T_a_b, dtype=np.float64)
    R_t = np.swapaxes(T_a_b[..., :3, :3], -1, -2)
    return from_rt(R_t, -np.einsum("...ij,...j->...i", R_t, T_a_b[..., :3, 3]))


def compose(*transforms: np.ndarray) -> np.ndarray:
    """Chain transforms left to right: ``compose(T_a_b, T_b_c) = T_a_c``."""
    out = np.asarray(transforms[0], dtype=np.float64)
    for T in transforms[1:]:
        out = out @ np.asarray(T, dtype=np.float64)
    return out


def relative(T_w_a: np.ndarray, T_w_b: np.ndarray) -> np.ndarray:
    """Return ``T_a_b = inv(T_w_a) @ T_w_b``: the pose of b seen from a (both given in a common frame w)."""
    return invert(T_w_a) @ np.asarray(T_w_b, dtype=np.float64)


def apply(T_a_b: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """Map points ``p_b`` (..., 3) expressed in frame b into frame a (leading axes broadcast)."""
    T_a_b = np.asarray(T_a_b, dtype=np.float64)
    return np.einsum("...ij,...j->...i", T_a_b[..., :3, :3], p_b) + T_a_b[..., :3, 3]


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rotation vectors (axis * angle, rad) ``(..., 3)`` to rotation matrices ``(..., 3, 3)``."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    flat = Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_matrix()
    return flat.reshape(rotvec.shape[:-1] + (3, 3))


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` to rotation vectors ``(..., 3)`` with angle in [0, pi]."""
    R = np.asarray(R, dtype=np.float64)
    flat = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec()
    return flat.reshape(R.shape[:-2] + (3,))


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation closest (Frobenius norm) to each matrix ``(..., 3, 3)``: ``U diag(1, 1, det(U V^T)) V^T``.

    Orthogonal Procrustes / polar decomposition via the SVD ``M = U S V^T`` (Higham, "Computing the polar
    decomposition", SIAM J. Sci. Stat. Comput. 7(4), 1986); the sign fix keeps the result right-handed. Used to
    re-orthonormalise rotation blocks that files have rounded.
    """
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=np.float64))
    D = np.ones(U.shape[:-1])
    D[..., 2] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[..., None, :]) @ Vt


def pose6d_to_matrix(pose6d: np.ndarray) -> np.ndarray:
    """6D ``[rotvec (rad), t (mm)]`` ``(..., 6)`` to rigid transforms ``(..., 4, 4)``."""
    pose6d = np.asarray(pose6d, dtype=np.float64)
    return from_rt(rotvec_to_matrix(pose6d[..., :3]), pose6d[..., 3:6])


def matrix_to_pose6d(T: np.ndarray) -> np.ndarray:
    """Rigid transforms ``(..., 4, 4)`` to 6D ``[rotvec (rad), t (mm)]`` ``(..., 6)``."""
    T = np.asarray(T, dtype=np.float64)
    return np.concatenate([matrix_to_rotvec(T[..., :3, :3]), T[..., :3, 3]], axis=-1)


def quat_to_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    """Scalar-first quaternions ``(..., 4)`` (renormalised here) to rotation matrices ``(..., 3, 3)``.

    Raises ``ValueError`` for a zero-norm or non-finite quaternion: those are missing samples, never identity.
    """
    q = np.asarray(q_wxyz, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(q)) or np.any(norm < 1e-12):
        raise ValueError("quaternion is zero or not finite: treat the sample as missing, not as a rotation")
    q = q / norm
    flat = q.reshape(-1, 4)
    R = Rotation.from_quat(flat[:, [1, 2, 3, 0]]).as_matrix()
    return R.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` to unit scalar-first quaternions ``(..., 4)`` with ``w >= 0``."""
    R = np.asarray(R, dtype=np.float64)
    xyzw = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()
    wxyz = xyzw[:, [3, 0, 1, 2]]
    wxyz *= np.where(wxyz[:, :1] < 0, -1.0, 1.0)
    return wxyz.reshape(R.shape[:-2] + (4,))


def geodesic_angle(R_a: np.ndarray, R_b: np.ndarray | None = None) -> np.ndarray:
    """Geodesic angle (rad) of ``R_a^T R_b`` (or of ``R_a`` alone): ``arccos((trace - 1) / 2)``, computed as
    ``atan2(|R - R^T| / 2, (trace - 1) / 2)``.

    Accepts 3x3 rotations or 4x4 transforms (the rotation block is used).
    """
    R_a = np.asarray(R_a, dtype=np.float64)[..., :3, :3]
    R = R_a if R_b is None else np.swapaxes(R_a, -1, -2) @ np.asarray(R_b, dtype=np.float64)[..., :3, :3]
    # arctan2 of (|skew|, trace) is accurate near 0 and pi, unlike arccos of the trace alone.
    skew = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    return np.arctan2(np.linalg.norm(skew, axis=-1), np.trace(R, axis1=-2, axis2=-1) - 1.0)


def angle_between(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Angle (rad) between vectors ``u`` and ``v`` along the last axis."""
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    return np.arctan2(np.linalg.norm(np.cross(u, v), axis=-1), np.sum(u * v, axis=-1))


def is_rigid(T: np.ndarray, tol: float = 1e-6) -> bool:
    """True when every transform has an orthonormal, right-handed rotation block and a [0 0 0 1] last row."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    eye = np.eye(3)
    ortho = np.abs(np.swapaxes(R, -1, -2) @ R - eye).max() < tol
    det = np.all(np.abs(np.linalg.det(R) - 1.0) < tol)
    last = np.abs(T[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max() < tol
    return bool(ortho and det and last)


def anchor(T_w_camera: np.ndarray, index: int = 0) -> np.ndarray:
    """Anchor a pose sequence ``(N, 4, 4)`` to frame ``index``: ``inv(T_w_camera[index]) @ T_w_camera``."""
    return relative(T_w_camera[index], T_w_camera)


def steps_from_poses(T_anchor_camera: np.ndarray) -> np.ndarray:
    """Step actions ``dT_i = inv(T_{i-1}) @ T_i`` for i = 1..N-1 of a pose sequence ``(N, 4, 4)``."""
    return relative(T_anchor_camera[:-1], T_anchor_camera[1:])


def poses_from_steps(T_start: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """Chain step actions ``(K, 4, 4)`` from ``T_start``: returns ``(K + 1, 4, 4)`` starting with ``T_start``."""
    out = [np.asarray(T_start, dtype=np.float64)]
    for dT in steps:
        out.append(out[-1] @ dT)
    return np.stack(out)


@dataclass(frozen=True)
class Sim3:
    """A similarity ``x -> scale * R @ x + t`` (scale > 0)."""

    scale: float
    R: np.ndarray
    t: np.ndarray

    def apply_points(self, points: np.ndarray) -> np.ndarray:
        """Apply the similarity to points ``(..., 3)``."""
        return self.scale * np.asarray(points) @ self.R.T + self.t

    def apply_poses(self, T_w_x: np.ndarray) -> np.ndarray:
        """Map camera poses into the target frame: rotate and scale positions, rotate orientations."""
        T_w_x = np.asarray(T_w_x, dtype=np.float64)
        return from_rt(self.R @ T_w_x[..., :3, :3], self.apply_points(T_w_x[..., :3, 3]))


def umeyama(source: np.ndarray, target: np.ndarray, with_scale: bool = True) -> Sim3:
    """Least-squares similarity mapping ``source`` points ``(N, 3)`` onto ``target`` points ``(N, 3)``.

    Umeyama, "Least-squares estimation of transformation parameters between two point patterns", IEEE TPAMI 13(4),
    1991: eqs. (34)-(42). With ``with_scale=False`` the scale is fixed to 1 (SE(3) alignment).
    Raises ``ValueError`` when fewer than 3 points are given or they are collinear.
    """
    src = np.asarray(source, dtype=np.float64)
    dst = np.asarray(target, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"umeyama needs two (N, 3) arrays of equal shape, got {src.shape} and {dst.shape}")
    n = src.shape[0]
    if n < 3:
        raise ValueError(f"umeyama needs at least 3 points, got {n}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = np.sum(xs**2) / n
    cov = xd.T @ xs / n
    U, D, Vt = np.linalg.svd(cov)
    if D[1] < 1e-9 * max(D[0], 1e-300):
        raise ValueError("points are collinear (or coincide): the similarity is not determined")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    scale = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0
    t = mu_d - scale * R @ mu_s
    return Sim3(scale=scale, R=R, t=t)
