"""Pose splines of many tracking segments at once, equal bit for bit to scipy's per-segment objects.

``endocal.sync.PoseInterpolator`` interpolates each contiguous OK segment of a tracker log with scipy's
``RotationSpline`` (rotation vectors cubic in time with continuous angular rate and acceleration, Kim, Kim & Shin,
SIGGRAPH 1995, with scipy's fixed-point iteration for the angular rates) and a natural ``CubicSpline`` of the
translations. Built one segment at a time those objects cost about 1 ms of Python each, which dominated logs with
many dropouts (10^4 segments: 12 s). Here every elementwise step of both constructions and of their evaluation runs
once over all segments' samples (with scipy's own elementwise helpers); the linear systems are solved on the very
matrices scipy builds: the rotation systems (banded, 5 + 5 diagonals) per segment, factored once instead of once per
iteration, the translation systems (tridiagonal, no coupling between segments) in one call. Each segment keeps its
own iteration count and convergence test, so the splines are scipy's, bit for bit (tests/test_sync.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack, solve_banded
from scipy.spatial.transform import Rotation, RotationSpline

# RotationSpline's own elementwise helpers (private to scipy): every step is scipy's arithmetic, whatever its version.
from scipy.spatial.transform._rotation_spline import (
    _angular_acceleration_nonlinear_term,
    _angular_rate_to_rotvec_dot_matrix,
    _matrix_vector_product_of_stacks,
    _rotvec_dot_to_angular_rate_matrix,
)


@dataclass(frozen=True)
class SegmentSplines:
    """Splines through consecutive runs of knots (segments of at least three each).

    ``times`` (N,) increasing knot times; ``first`` / ``last`` (S,) each segment's first and last knot index; per knot
    interval i (knots i and i + 1; the rows of intervals across two segments are unused) the cubic coefficients,
    highest power first as in scipy's ``PPoly``, of the rotation vector relative to knot i's rotation
    (``rotvec_coeff`` (4, N - 1, 3)) and of the translation (``translation_coeff``).
    """

    times: np.ndarray
    rotations: Rotation
    first: np.ndarray
    last: np.ndarray
    rotvec_coeff: np.ndarray
    translation_coeff: np.ndarray

    @classmethod
    def fit(cls, times: np.ndarray, rotations: Rotation, translations: np.ndarray, first: np.ndarray,
            last: np.ndarray, chunk: int = 1 << 15) -> SegmentSplines:
        """The splines of the segments ``first[s]..last[s]`` (knot indices, ``last - first >= 2``, back to back).

        Segments are fitted in groups of about ``chunk`` knots (the arrays of a whole hour-long log would not stay
        in the cache); each group's numbers do not depend on the grouping."""
        times = np.asarray(times, dtype=np.float64)
        translations = np.asarray(translations, dtype=np.float64)
        first, last = np.asarray(first, dtype=np.intp), np.asarray(last, dtype=np.intp)
        rotvec_coeff = np.zeros((4, max(len(times) - 1, 0), 3))
        translation_coeff = np.zeros_like(rotvec_coeff)
        group = np.asarray(first // chunk)
        for g in np.unique(group).tolist():
            segs = np.flatnonzero(group == g)
            a, b = int(first[segs[0]]), int(last[segs[-1]]) + 1
            f, z = first[segs] - a, last[segs] - a
            rotvec_coeff[:, a:b - 1] = _rotvec_coefficients(times[a:b], rotations[a:b], f, z)
            translation_coeff[:, a:b - 1] = _translation_coefficients(times[a:b], translations[a:b], f, z)
        return cls(times, rotations, first, last, rotvec_coeff, translation_coeff)

    def interval(self, times: np.ndarray, segment: np.ndarray) -> np.ndarray:
        """The knot interval of ``segment`` (index into ``first``) holding each query time (the last one at the
        segment's end), as scipy's ``PPoly`` and ``RotationSpline`` pick it."""
        index = np.searchsorted(self.times, times, side="right") - 1
        return np.clip(index, self.first[segment], self.last[segment] - 1)

    def __call__(self, times: np.ndarray, interval: np.ndarray) -> tuple[Rotation, np.ndarray]:
        """Rotations and translations at ``times``, each in its knot ``interval`` (see the method ``interval``)."""
        s = np.asarray(times, dtype=np.float64) - self.times[interval]
        rotvecs = _ppoly_value(self.rotvec_coeff[:, interval], s)
        return self.rotations[interval] * Rotation.from_rotvec(rotvecs), _ppoly_value(
            self.translation_coeff[:, interval], s)


def _ppoly_value(c: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``sum c[3 - k] s^k`` accumulated term by term as scipy's ``PPoly`` evaluates it (same roundings)."""
    s = s[:, None]
    z = s
    value = 0.0 + c[3]
    value = value + c[2] * z
    z = z * s
    value = value + c[1] * z
    z = z * s
    return value + c[0] * z


def _translation_coefficients(x: np.ndarray, y: np.ndarray, first: np.ndarray, last: np.ndarray) -> np.ndarray:
    """Natural cubic spline coefficients per knot interval: scipy ``CubicSpline(bc_type="natural")``'s banded system
    (its boundary rows included) and ``CubicHermiteSpline``'s coefficients, for every segment at once."""
    dx = np.diff(x)
    dxr = dx[:, None]
    slope = np.diff(y, axis=0) / dxr
    n = len(x)
    interior = np.ones(n, bool)
    interior[first] = interior[last] = False
    k = np.flatnonzero(interior)
    A = np.zeros((3, n))
    b = np.zeros((n, 3))
    A[1, k] = 2 * (dx[k - 1] + dx[k])
    b[k] = 3 * (dxr[k] * slope[k - 1] + dxr[k - 1] * slope[k])
    upper = ranges(first + 2, last + 1)  # A[0, j] = dx[j - 2] from a segment's third knot on
    A[0, upper] = dx[upper - 2]
    lower = ranges(first, last - 1)  # A[2, j] = dx[j + 1] up to its third-last knot
    A[2, lower] = dx[lower + 1]
    zero = np.zeros(3)  # the natural condition's second derivatives, in scipy's boundary rows
    A[1, first] = 2 * dx[first]
    A[0, first + 1] = dx[first]
    b[first] = -0.5 * zero * dx[first, None] ** 2 + 3 * (y[first + 1] - y[first])
    A[1, last] = 2 * dx[last - 1]
    A[2, last - 1] = dx[last - 1]
    b[last] = 0.5 * zero * dx[last - 1, None] ** 2 + 3 * (y[last] - y[last - 1])
    # The systems of two segments do not couple (zero off-diagonals between them): one tridiagonal solve gives
    # each segment's own solution.
    dydx = solve_banded((1, 1), A, b, overwrite_ab=True, overwrite_b=True, check_finite=False)
    t = (dydx[:-1] + dydx[1:] - 2 * slope) / dxr
    return np.stack((t / dxr, (slope - dydx[:-1]) / dxr - t, dydx[:-1], y[:-1]))


def _rotvec_coefficients(times: np.ndarray, rotations: Rotation, first: np.ndarray, last: np.ndarray) -> np.ndarray:
    """scipy ``RotationSpline``'s coefficients per knot interval, for every segment at once."""
    dt = np.diff(times)
    rotvecs = (rotations[:-1].inv() * rotations[1:]).as_rotvec()
    angular_rates = rotvecs / dt[:, None]
    angular_rates, rotvecs_dot = _solve_for_angular_rates(dt, angular_rates, rotvecs, first, last)
    dt = dt[:, None]
    coeff = np.empty((4, len(dt), 3))
    coeff[0] = (-2 * rotvecs + dt * angular_rates + dt * rotvecs_dot) / dt ** 3
    coeff[1] = (3 * rotvecs - 2 * dt * angular_rates - dt * rotvecs_dot) / dt ** 2
    coeff[2] = angular_rates
    coeff[3] = 0
    return coeff


def _solve_for_angular_rates(dt: np.ndarray, angular_rates: np.ndarray, rotvecs: np.ndarray, first: np.ndarray,
                             last: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """scipy ``RotationSpline._solve_for_angular_rates`` of every segment (intervals ``first..last - 1``): the angular
    rates that make the angular acceleration continuous, by fixed-point iteration on its nonlinear term, each
    segment until its own convergence. Returns the rates at each interval's start and the rotation vectors'
    derivatives at its end (scipy's two arrays, per interval row)."""
    A = _angular_rate_to_rotvec_dot_matrix(rotvecs)
    A_inv = _rotvec_dot_to_angular_rate_matrix(rotvecs)
    rates_first = angular_rates[first].copy()
    # A segment's unknowns are scipy's angular_rates[:-1]: its interval rows but the last, stacked segment after
    # segment into one block-tridiagonal system whose blocks between two segments are zero.
    starts = np.concatenate(([0], np.cumsum(last - first - 1)))
    rows = ranges(first, last - 1)
    coupled = np.isin(rows[1:], first, invert=True)
    sub, sup = np.zeros((len(rows) - 1, 3, 3)), np.zeros((len(rows) - 1, 3, 3))
    block_dt = dt[rows[1:][coupled], None, None]
    sub[coupled] = 2 * A_inv[rows[1:][coupled]] / block_dt
    sup[coupled] = 2 * A[rows[1:][coupled]] / block_dt
    diagonal = 4 * (1 / dt[rows] + 1 / dt[rows + 1])
    b0 = 6 * (rotvecs[rows] * dt[rows, None] ** -2 + rotvecs[rows + 1] * dt[rows + 1, None] ** -2)
    factors = []
    for s in range(len(first)):
        i0, i1, a, z = int(starts[s]), int(starts[s + 1]), int(first[s]), int(last[s]) - 1
        b0[i0] -= 2 / dt[a] * A_inv[a].dot(rates_first[s])
        b0[i1 - 1] -= 2 / dt[z] * A[z].dot(angular_rates[z])
        # scipy's solve_banded((5, 5), M, b) is LAPACK gbsv, i.e. gbtrf then gbtrs: the matrix does not change
        # between iterations, so it is factored once.
        band = _lapack_band(sub[i0:i1 - 1], sup[i0:i1 - 1], diagonal[i0:i1])
        factors.append(lapack.dgbtrf(band, 5, 5)[:2])
    active = list(range(len(first)))
    for _ in range(RotationSpline.MAX_ITER):
        act = ranges(starts[active], starts[np.asarray(active) + 1])
        rotvecs_dot = _matrix_vector_product_of_stacks(A[rows[act]], angular_rates[rows[act]])
        b = b0[act] - _angular_acceleration_nonlinear_term(rotvecs[rows[act]], rotvecs_dot)
        still, offset = [], 0
        for s in active:
            seg_rows = rows[starts[s]:starts[s + 1]]
            band, piv = factors[s]
            new = lapack.dgbtrs(band, 5, 5, b[offset:offset + len(seg_rows)].ravel(), piv)[0].reshape((-1, 3))
            offset += len(seg_rows)
            delta = np.abs(new - angular_rates[seg_rows])
            angular_rates[seg_rows] = new
            if not np.all(delta < RotationSpline.TOL * (1 + np.abs(new))):
                still.append(s)
        active = still
        if not active:
            break
    rotvecs_dot = _matrix_vector_product_of_stacks(A, angular_rates)
    rates = np.empty_like(angular_rates)
    rates[1:] = angular_rates[:-1]
    rates[first] = rates_first
    return rates, rotvecs_dot


def _lapack_band(sub: np.ndarray, sup: np.ndarray, diagonal: np.ndarray) -> np.ndarray:
    """The block-tridiagonal matrix (3 x 3 blocks ``sub`` below and ``sup`` above the diagonal, ``diagonal * I`` on
    it) in LAPACK's band storage for gbtrf with 5 + 5 diagonals: entry (i, j) at row 10 + i - j, column j; the
    layout scipy's ``RotationSpline`` builds (``_create_block_3_diagonal_matrix``) below the 5 rows gbtrf fills in."""
    band = np.zeros((16, 3 * len(diagonal)))
    for ii in range(3):
        for jj in range(3):
            band[13 + ii - jj, jj:3 * len(sub):3] = sub[:, ii, jj]
            band[7 + ii - jj, 3 + jj::3] = sup[:, ii, jj]
    band[10] = np.repeat(diagonal, 3)
    return band


def ranges(starts: np.ndarray, stops: np.ndarray) -> np.ndarray:
    """``concatenate([arange(a, b) for a, b in zip(starts, stops)])`` without the loop."""
    starts, stops = np.asarray(starts, dtype=np.intp), np.asarray(stops, dtype=np.intp)
    lengths = stops - starts
    offsets = np.repeat(starts - np.concatenate(([0], np.cumsum(lengths)[:-1])), lengths)
    return np.arange(int(lengths.sum()), dtype=np.intp) + offsets
