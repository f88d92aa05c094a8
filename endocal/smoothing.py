"""Local-linear Gaussian kernel smoothing of poses, all segments of a stream at once (arrays in, arrays out)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from endocal import geometry

_BLOCK = 16384  # samples per block of local_linear_smooth


def relative_rotvec(q_a: np.ndarray, q_b: np.ndarray) -> np.ndarray:
    """``log(R_a^T R_b)`` (3, N) from scalar-last unit quaternions given as components (4, N), angle in [0, pi].

    ``R_a^T R_b`` is the rotation of ``conj(q_a) * q_b`` (Hamilton product); its rotation vector is
    ``2 atan2(|v|, |w|) sign(w) v / |v|``. Components are separate contiguous rows: the arithmetic runs on 1-D arrays.
    """
    xa, ya, za, wa = q_a
    xb, yb, zb, wb = q_b
    w = wa * wb + xa * xb + ya * yb + za * zb
    v = np.stack([wa * xb - wb * xa - (ya * zb - za * yb),
                  wa * yb - wb * ya - (za * xb - xa * zb),
                  wa * zb - wb * za - (xa * yb - ya * xb)])
    norm = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    w_abs = np.abs(w)
    # Below 1e-12 the ratio angle / |v| is its limit 2 / |w| (= 2 to double precision).
    scale = np.where(norm > 1e-12, 2.0 * np.arctan2(norm, w_abs) / np.maximum(norm, 1e-300),
                     2.0 / np.maximum(w_abs, 1e-300))
    return v * (scale * np.where(w < 0, -1.0, 1.0))


def local_linear_smooth(times: np.ndarray, T: np.ndarray, segment: np.ndarray, sigma_s: float) -> np.ndarray:
    """Local-linear Gaussian kernel fit of poses (N, 4, 4) at their own times, within each ``segment`` label.

    At each sample ``i``, a weighted least-squares line in time (weights ``exp(-dt^2 / 2 sigma^2)`` over the samples
    of the same segment within ``ceil(3 sigma / median dt)`` places) is fitted to the neighbours' translations and to
    their rotation vectors in the sample's own frame (``log(R_i^T R_j)``), and its value at ``dt = 0`` is kept
    (local-linear kernel regression, Fan & Gijbels 1996). ``segment`` must be non-decreasing (samples of a segment
    are contiguous). Each neighbour offset is one vectorised pass over a block of samples, so the cost does not grow
    with the number of segments.
    """
    n = times.size
    same = segment[1:] == segment[:-1]
    if n < 3 or not same.any():
        return T.copy()
    half = int(np.ceil(3.0 * sigma_s / max(float(np.median(np.diff(times)[same])), 1e-9)))
    q = np.ascontiguousarray(Rotation.from_matrix(T[:, :3, :3]).as_quat().T)
    position = np.ascontiguousarray(T[:, :3, 3].T)
    fit = np.empty((6, n))
    # Blocks with a margin of ``half`` samples each side give the same sums as the whole stream, with temporaries
    # small enough to stay in cache.
    for start in range(0, n, _BLOCK):
        lo, hi = max(start - half, 0), min(start + _BLOCK + half, n)
        block = _fit_block(times[lo:hi], q[:, lo:hi], position[:, lo:hi], segment[lo:hi], sigma_s, half)
        fit[:, start:min(start + _BLOCK, n)] = block[:, start - lo:start - lo + min(_BLOCK, n - start)]
    return geometry.from_rt(T[:, :3, :3] @ geometry.rotvec_to_matrix(fit[:3].T), T[:, :3, 3] + fit[3:].T)


def _fit_block(times: np.ndarray, q: np.ndarray, position: np.ndarray, segment: np.ndarray, sigma_s: float,
               half: int) -> np.ndarray:
    """``local_linear_smooth``'s fit (6, N) of rotation vector (in each sample's frame) and translation offset."""
    n = times.size
    s0, s1, s2 = np.ones(n), np.zeros(n), np.zeros(n)  # sum w, sum w dt, sum w dt^2 (the sample itself: w = 1)
    m0, m1 = np.zeros((6, n)), np.zeros((6, n))  # sum w y, sum w dt y; y = (rotation vector, translation)
    for d in range(1, min(half, n - 1) + 1):
        # Pairs (k, k + d) for every k; a pair across two segments gets weight 0 (slices beat fancy indexing).
        dt = times[d:] - times[:-d]
        w = np.where(segment[d:] == segment[:-d], np.exp(-0.5 * (dt / sigma_s) ** 2), 0.0)
        if not w.any():
            break
        w_dt = w * dt
        s0[:-d] += w
        s0[d:] += w
        s1[:-d] += w_dt
        s1[d:] -= w_dt
        s2[:-d] += w_dt * dt
        s2[d:] += w_dt * dt
        y = np.concatenate([relative_rotvec(q[:, :-d], q[:, d:]), position[:, d:] - position[:, :-d]])
        # Seen from k + d the pair has -dt and -y (log(R_j^T R_i) = -log(R_i^T R_j)); the weight is the same.
        wy, w_dt_y = w * y, w_dt * y
        m0[:, :-d] += wy
        m0[:, d:] -= wy
        m1[:, :-d] += w_dt_y
        m1[:, d:] += w_dt_y
    det = s0 * s2 - s1 * s1
    line = det > 1e-12 * s0 * s2
    fit = m0 / s0
    fit[:, line] = (s2 * m0 - s1 * m1)[:, line] / det[line]
    return fit
