"""How uncertain a board pose from PnP is, and how that uncertainty reaches the tracked marker.

A pose from a few corners in one corner of the image (a partial ChArUco view held close) is far less certain in
rotation than one from a whole checkerboard; carried 150-300 mm back to the endoscope's marker, a 0.4 deg board
rotation error is a 1-2 mm marker position error, several times the tracker's own noise. Weighting every frame by
its own covariance keeps such frames from pulling the hand-eye.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from endocal import geometry

if TYPE_CHECKING:
    from endocal.camera import CameraModel


def _hat(v: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices (..., 3, 3) of vectors (..., 3): hat(a) b = a x b."""
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1), np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def adjoint(T: np.ndarray) -> np.ndarray:
    """SE(3) adjoints (..., 6, 6) for twists ordered [rotation; translation]: T exp(xi) = exp(Ad_T xi) T."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    out = np.zeros(T.shape[:-2] + (6, 6))
    out[..., :3, :3] = R
    out[..., 3:, 3:] = R
    out[..., 3:, :3] = _hat(t) @ R
    return out


def pnp_covariance(T_camera_board: np.ndarray, image_points: Sequence[np.ndarray],
                   object_points: Sequence[np.ndarray], camera: CameraModel, step: float = 1e-6) -> np.ndarray:
    """Covariance (N, 6, 6) of each board pose's error xi, ``T_camera_board = T_true @ exp(xi)`` (board frame,
    [rotation rad; translation mm]).

    Gauss-Newton at the PnP solution: ``sigma^2 (J^T J)^-1`` with J the Jacobian of the view's reprojection
    residuals w.r.t. xi (central differences), and sigma^2 the corner noise pooled over all views, sum of squared
    residuals over sum of (2 K_i - 6) (Hartley & Zisserman 2004, section 5.2).
    """
    n = len(T_camera_board)
    normal = np.zeros((n, 6, 6))
    ssr, dof = 0.0, 0
    for i in range(n):
        obj = np.asarray(object_points[i], dtype=np.float64)
        uv = np.asarray(image_points[i], dtype=np.float64)
        T = T_camera_board[i]

        def project(xi: np.ndarray, T: np.ndarray = T, obj: np.ndarray = obj) -> np.ndarray:
            P = T @ geometry.pose6d_to_matrix(xi)
            return camera.project(obj @ P[:3, :3].T + P[:3, 3]).ravel()

        J = np.empty((2 * len(obj), 6))
        for q in range(6):
            delta = np.zeros(6)
            delta[q] = step
            J[:, q] = (project(delta) - project(-delta)) / (2 * step)
        normal[i] = J.T @ J
        ssr += float(np.sum((project(np.zeros(6)) - uv.ravel()) ** 2))
        dof += J.shape[0] - 6
    sigma2 = ssr / max(dof, 1)
    return sigma2 * np.linalg.pinv(normal)


def marker_residual_whitening(T_marker_board: np.ndarray, board_cov: np.ndarray,
                              tracker_sigma: np.ndarray) -> np.ndarray:
    """Whitening matrices (N, 6, 6) W_i with ``W_i^T W_i = Sigma_i^-1`` for the hand-eye residual of each frame.

    The residual ``log(predicted^-1 @ measured)`` of the marker pose predicted from the board (``Z @ inv(C_i) @
    inv(X)``) has, to first order, the covariance ``diag(tracker_sigma^2) + Ad_{X C_i} Sigma_C Ad^T``: the tracker's
    noise plus the board pose's (``board_cov``, in the board frame) carried by the adjoint of ``T_marker_board``.
    """
    A = adjoint(T_marker_board)
    cov = A @ board_cov @ np.swapaxes(A, 1, 2) + np.diag(np.asarray(tracker_sigma, dtype=np.float64) ** 2)
    L = np.linalg.cholesky(cov)
    return np.linalg.inv(L)
