"""Hand-eye calibration of a tracked endoscope: ``T_marker_camera`` from paired marker and board poses.

Two problem forms (OpenCV 5 ``cv2.calibrateHandEye`` / ``cv2.calibrateRobotWorldHandEye``):

* AX = XB: ``T_base_marker_i @ X @ T_camera_board_i`` is the same board pose for every i, X = ``T_marker_camera``.
  Tsai & Lenz 1989, Park & Martin 1994, Horaud & Dornaika 1995, Andreff et al. 1999, Daniilidis 1999.
* AX = ZB: solve X and the board pose Z = ``T_base_board`` together (Shah 2013, Li et al. 2010).

OpenCV's frames map onto ours as gripper2base = ``T_base_marker``, target2cam = ``T_camera_board``, cam2gripper =
``T_marker_camera``; world2cam = ``T_camera_board``, base2gripper = ``inv(T_base_marker)``, base2world =
``inv(T_base_board)``, gripper2cam = ``inv(T_marker_camera)``. The base is the tracker, or the board's own marker
when the board is tracked (then ``T_base_marker = inv(T_tracker_boardmarker) @ T_tracker_marker``).
"""

from __future__ import annotations

import contextlib
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.spatial.transform import Rotation

from endocal import geometry, sync
from endocal.artifacts import header, read_json, write_json
from endocal.errors import EndoError
from endocal.textfile import read_text
from endocal.validation import POSE_FILE_TOL, check_handeye, rigid_problem

if TYPE_CHECKING:
    from endocal.camera import CameraModel
    from endocal.sync import CoarseOffset
    from endocal.tracking.stream import PoseStream

HANDEYE_SCHEMA = "endo.handeye"
HANDEYE_SCHEMA_VERSION = 1
AXXB_METHODS = ("tsai", "park", "horaud", "andreff", "daniilidis")
AXZB_METHODS = ("shah", "li")
METHODS = AXXB_METHODS + AXZB_METHODS

# Motion needed for a determined hand-eye (Tsai & Lenz 1989: at least two motions with non-parallel rotation axes).
MIN_ROTATION_DEG = 5.0
MIN_AXIS_SPREAD = 0.1
# Below this the hand-eye is determined but weakly: +-30 deg about one axis with +-4-6 deg about another (spread
# 0.10-0.11) left the rotation 0.06-1.2 deg off under 0.2 deg of tracker noise, +-10 deg (0.26) at most 0.15 deg.
# The presets' calibration motions spread 0.2-0.64.
WARN_AXIS_SPREAD = 0.15
DUPLICATE_ROT_DEG = 0.2
DUPLICATE_TRANS_FRAC = 0.002
SCREW_FLOOR_DEG = 0.5
# Pairs the solvers and the pairwise motion tests see at most (evenly spread): their cost grows with the square of
# the pairs (OpenCV's solvers stack a block per two pairs): 3000 pairs took minutes and gigabytes.
MAX_SOLVE_PAIRS = 100
# A joint refinement whose median frame misses by more than this settled at a wrong clock offset (sound
# recordings: 0.3 deg / 0.5 mm simulated, about 1 deg / a few mm real; a wrong offset: 15 deg / 30 mm).
MAX_MEDIAN_ROT_DEG = 5.0
MAX_MEDIAN_TRANS_MM = 20.0
# A method whose X differs from the chosen one by more than this is flagged as disagreeing.
DISAGREE_ROT_DEG = 1.0
DISAGREE_TRANS_FRAC = 0.01

MOTION_ADVICE = ("record the board from several viewpoints, tilting the endoscope by 15-30 degrees about at least two "
                 "different axes (not only spinning about its shaft) and pausing at each pose")


@dataclass
class HandEyeResult:
    """A hand-eye calibration and the evidence for it (handeye.json, docs/artifacts.md).

    ``T_tracker_board`` is set for a fixed board, ``T_boardmarker_board`` for a tracked board. ``methods`` maps each
    method run to its agreement with the chosen one (``rot_deg``, ``trans_mm``) and its own residuals; ``flagged``
    lists dropped pairs with reasons; ``residuals`` holds per-pair rotation (deg) / translation (mm) errors of the
    predicted board pose in the camera and, when corners were used, reprojection RMS (px).
    """

    T_marker_camera: np.ndarray
    T_tracker_board: np.ndarray | None
    T_boardmarker_board: np.ndarray | None
    method: str
    methods: dict[str, dict[str, Any]]
    inliers: list[int]
    flagged: list[dict[str, Any]]
    residuals: dict[str, Any]
    time_offset_s: float = 0.0
    time_offset_std_s: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The artifact body (without the header)."""
        return {
            "T_marker_camera": self.T_marker_camera,
            "T_tracker_board": self.T_tracker_board,
            "T_boardmarker_board": self.T_boardmarker_board,
            "time_offset_s": float(self.time_offset_s),
            # null, not NaN (no JSON): an offset whose uncertainty could not be computed reads back as unmeasured.
            "time_offset_std_s": (float(self.time_offset_std_s) if self.time_offset_std_s is not None
                                  and np.isfinite(self.time_offset_std_s) else None),
            "method": self.method,
            "methods": self.methods,
            "inliers": [int(i) for i in self.inliers],
            "flagged": self.flagged,
            "residuals": self.residuals,
            "extra": self.extra,
        }

    def save(self, path: str | os.PathLike, config: dict[str, Any] | None = None,
             inputs: dict[str, str | os.PathLike] | None = None, force: bool = True) -> Path:
        """Write handeye.json atomically (schema ``endo.handeye`` v1)."""
        doc = header(HANDEYE_SCHEMA, HANDEYE_SCHEMA_VERSION, config, inputs)
        doc.update(self.to_dict())
        return write_json(path, doc, force=force)

    @classmethod
    def load(cls, path: str | os.PathLike) -> HandEyeResult:
        """Read a handeye.json written by ``save``."""
        doc = read_json(path, HANDEYE_SCHEMA, HANDEYE_SCHEMA_VERSION)

        def matrix(key: str) -> np.ndarray | None:
            return None if doc.get(key) is None else np.asarray(doc[key], dtype=np.float64)

        check_handeye(doc, path)
        std = doc.get("time_offset_std_s")
        return cls(matrix("T_marker_camera"), matrix("T_tracker_board"), matrix("T_boardmarker_board"),
                   doc.get("method", ""), doc.get("methods", {}), list(doc.get("inliers", [])),
                   list(doc.get("flagged", [])), doc.get("residuals", {}), float(doc.get("time_offset_s", 0.0)),
                   None if std is None else float(std), doc.get("extra", {}))


def _cv_flag(method: str) -> int:
    import cv2

    flags = {"tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK, "horaud": cv2.CALIB_HAND_EYE_HORAUD,
             "andreff": cv2.CALIB_HAND_EYE_ANDREFF, "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
             "shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, "li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}
    return flags[method]


def mean_pose(T: np.ndarray) -> np.ndarray:
    """Chordal L2 mean rotation (Hartley et al., IJCV 2013) and arithmetic mean translation of ``(N, 4, 4)``."""
    R = Rotation.from_matrix(T[:, :3, :3]).mean().as_matrix()
    return geometry.from_rt(R, T[:, :3, 3].mean(0))


def solve_method(method: str, T_base_marker: np.ndarray, T_camera_board: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One OpenCV solver: ``(T_marker_camera, T_base_board)``; AX = XB methods get Z as the mean board pose."""
    import cv2

    if method in AXXB_METHODS:
        R, t = cv2.calibrateHandEye(list(T_base_marker[:, :3, :3]), list(T_base_marker[:, :3, 3]),
                                    list(T_camera_board[:, :3, :3]), list(T_camera_board[:, :3, 3]),
                                    method=_cv_flag(method))
        T_marker_camera = geometry.from_rt(R, np.ravel(t))
        if not np.all(np.isfinite(T_marker_camera)):
            raise EndoError(f"{method} returned a non-finite hand-eye on these poses")
        T_base_board = mean_pose(T_base_marker @ T_marker_camera @ T_camera_board)
        return T_marker_camera, T_base_board
    if method in AXZB_METHODS:
        T_marker_base = geometry.invert(T_base_marker)
        R_b2w, t_b2w, R_g2c, t_g2c = cv2.calibrateRobotWorldHandEye(
            [R.copy() for R in T_camera_board[:, :3, :3]], [t.reshape(3, 1) for t in T_camera_board[:, :3, 3]],
            [R.copy() for R in T_marker_base[:, :3, :3]], [t.reshape(3, 1) for t in T_marker_base[:, :3, 3]],
            method=_cv_flag(method))
        T_board_base = geometry.from_rt(R_b2w, np.ravel(t_b2w))
        T_camera_marker = geometry.from_rt(R_g2c, np.ravel(t_g2c))
        return geometry.invert(T_camera_marker), geometry.invert(T_board_base)
    raise EndoError(f"unknown hand-eye method {method!r}; choose auto or one of {', '.join(METHODS)}")


def pose_residuals(T_base_marker: np.ndarray, T_camera_board: np.ndarray, T_marker_camera: np.ndarray,
                   T_base_board: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per pair: rotation (rad) and translation (mm) error of the predicted board pose in the camera.

    Prediction ``inv(X) @ inv(T_base_marker_i) @ Z`` against the measured ``T_camera_board_i``.
    """
    predicted = geometry.invert(T_marker_camera) @ geometry.invert(T_base_marker) @ T_base_board
    rot = geometry.geodesic_angle(predicted, T_camera_board)
    trans = np.linalg.norm(predicted[:, :3, 3] - T_camera_board[:, :3, 3], axis=1)
    return rot, trans


def _score(rot: np.ndarray, trans: np.ndarray, depth: float) -> float:
    """RMS of a unit-free residual: rotation (rad) plus translation over the scene depth (rad-equivalent)."""
    return float(np.sqrt(np.mean(rot**2 + (trans / depth) ** 2)))


def spread(n: int, count: int) -> np.ndarray:
    """At most ``count`` indices evenly spread over ``range(n)``, the first and the last included."""
    return np.unique(np.linspace(0, n - 1, min(count, n)).round().astype(int))


def motion_check(T_base_marker: np.ndarray, max_pairs: int = MAX_SOLVE_PAIRS) -> None:
    """Refuse motion that cannot determine a hand-eye: too little rotation or rotation about one axis only; warn
    where the second axis is barely there (``WARN_AXIS_SPREAD``).

    The motions tested: every pose's from the first, and those between each two of ``max_pairs`` evenly spread
    poses (of all poses, up to ``max_pairs``)."""
    rotvecs = geometry.matrix_to_rotvec(geometry.relative(T_base_marker[0], T_base_marker)[:, :3, :3])
    some = T_base_marker[spread(len(T_base_marker), max_pairs)]
    pairwise = geometry.matrix_to_rotvec(geometry.relative(some[:, None], some[None])[..., :3, :3])
    motions = np.concatenate([rotvecs, pairwise.reshape(-1, 3)])
    largest = float(np.degrees(np.linalg.norm(motions, axis=-1).max()))
    if largest < MIN_ROTATION_DEG:
        raise EndoError(f"the marker rotates at most {largest:.2f} deg between poses; "
                        f"hand-eye needs more than {MIN_ROTATION_DEG:.0f} deg: {MOTION_ADVICE}")
    s = np.linalg.svd(motions, compute_uv=False)
    if s[1] < MIN_AXIS_SPREAD * s[0]:
        raise EndoError("every motion rotates about nearly one axis (second axis spread "
                        f"{s[1] / s[0]:.3f} < {MIN_AXIS_SPREAD}); the hand-eye is not determined: {MOTION_ADVICE}")
    if s[1] < WARN_AXIS_SPREAD * s[0]:
        warnings.warn(f"the motions rotate mostly about one axis (second axis spread {s[1] / s[0]:.3f} < "
                      f"{WARN_AXIS_SPREAD}): the hand-eye rotation may be off by up to a degree; {MOTION_ADVICE}",
                      stacklevel=2)


def find_duplicates(T_base_marker: np.ndarray, T_camera_board: np.ndarray, depth: float) -> list[tuple[int, int]]:
    """Pairs ``(i, j)`` (j < i kept, the first such) whose marker and camera poses both barely differ: they add no
    motion."""
    from scipy.spatial import cKDTree

    radius = DUPLICATE_TRANS_FRAC * depth
    # The board moves between two views by the distance of its positions in the camera: only the views within the
    # radius of each other (a k-d tree finds them) can be duplicates, so the work grows with the views, not their
    # square. The radius is widened by a hair so that the test below, on the relative pose, alone decides.
    positions = T_camera_board[:, :3, 3]
    near = cKDTree(positions).query_ball_point(positions, radius * (1.0 + 1e-9))
    kept = np.zeros(T_base_marker.shape[0], bool)
    duplicates = []
    for i, others in enumerate(near):
        j = np.array(sorted(k for k in others if k < i and kept[k]), dtype=np.int64)
        if j.size:
            dG = geometry.relative(T_base_marker[j], T_base_marker[i])
            dC = geometry.relative(T_camera_board[j], T_camera_board[i])
            small = np.flatnonzero((np.degrees(geometry.geodesic_angle(dG)) < DUPLICATE_ROT_DEG)
                                   & (np.degrees(geometry.geodesic_angle(dC)) < DUPLICATE_ROT_DEG)
                                   & (np.linalg.norm(dC[:, :3, 3], axis=-1) < radius))
            if small.size:
                duplicates.append((i, int(j[small[0]])))
                continue
        kept[i] = True
    return duplicates


def screw_scores(T_base_marker: np.ndarray, T_camera_board: np.ndarray,
                 max_pairs: int = MAX_SOLVE_PAIRS) -> np.ndarray:
    """Per pose: median over the others of |angle(A_ij) - angle(B_ij)| (rad), the screw-angle invariant.

    With A_ij = inv(G_j) G_i and B_ij = C_j inv(C_i), AX = XB implies equal rotation angles whatever X is
    (Chen 1991), so a pose whose motions disagree with everyone else's is an outlier before any solve. The others
    are ``max_pairs`` evenly spread poses (all of them up to ``max_pairs``).
    """
    others = spread(len(T_base_marker), max_pairs)
    A = geometry.relative(T_base_marker[others][None], T_base_marker[:, None])
    B = T_camera_board[others][None] @ geometry.invert(T_camera_board)[:, None]
    mismatch = np.abs(geometry.geodesic_angle(A) - geometry.geodesic_angle(B))
    off = others[None, :] != np.arange(len(T_base_marker))[:, None]
    return np.array([np.median(row[keep]) for row, keep in zip(mismatch, off, strict=True)])


def _ransac(T_base_marker: np.ndarray, T_camera_board: np.ndarray, depth: float, rng: np.random.Generator,
            n_samples: int = 150) -> np.ndarray:
    """Least-median-of-squares consensus (Rousseeuw 1984) over random 3-pose Park solves: inlier mask."""
    n = T_base_marker.shape[0]
    best_err, best_med = None, np.inf
    for _ in range(n_samples):
        pick = rng.choice(n, 3, replace=False)
        try:
            X, Z = solve_method("park", T_base_marker[pick], T_camera_board[pick])
        except Exception:  # noqa: BLE001 - a degenerate minimal sample is simply skipped
            continue
        if not np.all(np.isfinite(X)):
            continue
        rot, trans = pose_residuals(T_base_marker, T_camera_board, X, Z)
        err = np.sqrt(rot**2 + (trans / depth) ** 2)
        med = float(np.median(err))
        if med < best_med:
            best_med, best_err = med, err
    if best_err is None:
        return np.ones(n, bool)
    # 5 robust sigmas: clean poses stay in, gross errors go.
    return best_err <= max(5.0 * 1.4826 * best_med, np.radians(0.2))


def _solve_all(names: tuple[str, ...], G: np.ndarray, C: np.ndarray, depth: float, flagged: list[dict[str, Any]],
               max_pairs: int) -> dict[str, tuple[np.ndarray, np.ndarray, float]]:
    """Run each named method on ``max_pairs`` evenly spread pairs (all up to ``max_pairs``): ``{name: (X, Z,
    consistency score)}``; failures are appended to ``flagged``."""
    pick = spread(len(G), max_pairs)
    G, C = G[pick], C[pick]
    solutions: dict[str, tuple[np.ndarray, np.ndarray, float]] = {}
    for name in names:
        try:
            X, Z = solve_method(name, G, C)
        except Exception as err:  # noqa: BLE001 - OpenCV raises cv2.error on data a method cannot handle
            if not any(f.get("method") == name for f in flagged):
                flagged.append({"method": name, "reason": f"solver failed: {err}"})
            continue
        if not (np.all(np.isfinite(X)) and geometry.is_rigid(X, 1e-6)):
            flagged.append({"method": name, "reason": "solver returned a non-rigid result"})
            continue
        rot, trans = pose_residuals(G, C, X, Z)
        solutions[name] = (X, Z, _score(rot, trans, depth))
    if not solutions:
        raise EndoError(f"every hand-eye method failed on these poses; {MOTION_ADVICE}")
    return solutions


def check_method(method: str) -> None:
    """Refuse a hand-eye method name that is neither ``auto`` nor one of ``METHODS``."""
    if method != "auto" and method not in METHODS:
        raise EndoError(f"unknown hand-eye method {method!r}; choose auto or one of {', '.join(METHODS)}")


def _prepare_pairs(T_tracker_marker: np.ndarray, T_camera_board: np.ndarray,
                   T_tracker_boardmarker: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, float]:
    """Checked pose pairs ``(T_base_marker, T_camera_board)`` with rotations projected onto SO(3), and the median
    board depth (mm) that makes translation residuals comparable with rotation ones."""
    T_tracker_marker = np.asarray(T_tracker_marker, dtype=np.float64)
    T_camera_board = np.asarray(T_camera_board, dtype=np.float64)
    if T_tracker_marker.ndim != 3 or T_tracker_marker.shape[1:] != (4, 4) or T_camera_board.shape != \
            T_tracker_marker.shape:
        raise EndoError(f"hand-eye needs two (N, 4, 4) pose stacks of equal length, got {T_tracker_marker.shape} "
                        f"and {T_camera_board.shape}")
    T_base_marker = T_tracker_marker
    if T_tracker_boardmarker is not None:
        T_tracker_boardmarker = np.asarray(T_tracker_boardmarker, dtype=np.float64)
        if T_tracker_boardmarker.shape != T_tracker_marker.shape:
            raise EndoError(f"{T_tracker_boardmarker.shape[0]} board-marker poses for {T_tracker_marker.shape[0]} "
                            "marker poses; give one per pair")
        T_base_marker = geometry.relative(T_tracker_boardmarker, T_tracker_marker)
    for name, T in (("marker", T_base_marker), ("board", T_camera_board)):
        if not np.all(np.isfinite(T)) or not geometry.is_rigid(T, 2e-3):
            raise EndoError(f"the {name} poses are not all finite rigid transforms; check the input files")
    # Files round their matrices: project every rotation block back onto SO(3) before solving.
    T_base_marker = geometry.from_rt(geometry.nearest_rotation(T_base_marker[:, :3, :3]), T_base_marker[:, :3, 3])
    T_camera_board = geometry.from_rt(geometry.nearest_rotation(T_camera_board[:, :3, :3]), T_camera_board[:, :3, 3])
    n = T_base_marker.shape[0]
    if n < 3:
        raise EndoError(f"hand-eye needs at least 3 pose pairs (2 motions), got {n}: {MOTION_ADVICE}")
    depth = float(np.median(np.linalg.norm(T_camera_board[:, :3, 3], axis=1)))
    if not depth > 0:
        raise EndoError("the board is at the camera centre in every view; check the board poses")
    return T_base_marker, T_camera_board, depth


def _reject_outliers(G: np.ndarray, C: np.ndarray, depth: float, robust: bool, seed: int,
                     flagged: list[dict[str, Any]], max_pairs: int) -> np.ndarray:
    """Indices of the pairs kept before solving: near-duplicates dropped, the motion checked and, with ``robust``,
    pairs failing the screw-angle invariant or outside the LMedS consensus flagged (reasons go to ``flagged``)."""
    keep = np.ones(G.shape[0], bool)
    for i, j in find_duplicates(G, C, depth):
        keep[i] = False
        flagged.append({"index": i, "reason": f"near-duplicate of pair {j} (no new motion)"})
    motion_check(G[keep], max_pairs)
    if robust and np.count_nonzero(keep) >= 5:
        idx = np.flatnonzero(keep)
        scores = screw_scores(G[idx], C[idx], max_pairs)
        limit = max(4.0 * float(np.median(scores)), np.radians(SCREW_FLOOR_DEG))
        for k in np.flatnonzero(scores > limit):
            keep[idx[k]] = False
            flagged.append({"index": int(idx[k]), "reason": f"screw-angle mismatch {np.degrees(scores[k]):.2f} deg "
                            f"> {np.degrees(limit):.2f} deg (inconsistent with the other motions)"})
        idx = np.flatnonzero(keep)
        if idx.size >= 6:
            consensus = _ransac(G[idx], C[idx], depth, np.random.default_rng(seed))
            for k in np.flatnonzero(~consensus):
                keep[idx[k]] = False
                flagged.append({"index": int(idx[k]), "reason": "outside the RANSAC consensus of minimal solves"})
    inliers = np.flatnonzero(keep)
    if inliers.size < 3:
        raise EndoError(f"only {inliers.size} consistent pose pairs remain; {MOTION_ADVICE}")
    return inliers


def _residual_refit(G: np.ndarray, C: np.ndarray, depth: float, names: tuple[str, ...], inliers: np.ndarray,
                    solutions: dict[str, tuple[np.ndarray, np.ndarray, float]], chosen: str,
                    flagged: list[dict[str, Any]], max_pairs: int) -> tuple[np.ndarray, dict[str, Any], str]:
    """Residual test of the chosen solution: a pair more than 2.5 robust sigmas off is dropped and all re-solved."""
    rot, trans = pose_residuals(G[inliers], C[inliers], *solutions[chosen][:2])
    error = np.sqrt(rot**2 + (trans / depth) ** 2)
    limit = max(2.5 * 1.4826 * float(np.median(error)), np.radians(0.2))
    if np.any(error > limit) and np.count_nonzero(error <= limit) >= 3:
        for k in np.flatnonzero(error > limit):
            flagged.append({"index": int(inliers[k]), "reason": f"residual {np.degrees(error[k]):.2f} deg-equiv "
                            f"> {np.degrees(limit):.2f} (2.5 robust sigmas) after the {chosen} solve"})
        inliers = inliers[error <= limit]
        solutions = _solve_all(names, G[inliers], C[inliers], depth, flagged, max_pairs)
        chosen = min(solutions, key=lambda k: solutions[k][2])
    return inliers, solutions, chosen


def _method_summary(G: np.ndarray, C: np.ndarray, depth: float, X: np.ndarray,
                    solutions: dict[str, tuple[np.ndarray, np.ndarray, float]]) -> dict[str, dict[str, Any]]:
    """Each method's agreement with the chosen ``X`` and its own residuals over the inlier pairs ``G``, ``C``."""
    methods: dict[str, dict[str, Any]] = {}
    for name, (X_m, Z_m, score) in solutions.items():
        rot, trans = pose_residuals(G, C, X_m, Z_m)
        d_rot = float(np.degrees(geometry.geodesic_angle(X, X_m)))
        d_trans = float(np.linalg.norm(X[:3, 3] - X_m[:3, 3]))
        methods[name] = {"rot_deg": d_rot, "trans_mm": d_trans, "residual_rot_deg": float(np.degrees(
            np.sqrt(np.mean(rot**2)))), "residual_trans_mm": float(np.sqrt(np.mean(trans**2))), "score": score,
            "disagrees": bool(d_rot > DISAGREE_ROT_DEG or d_trans > DISAGREE_TRANS_FRAC * depth),
            "T_marker_camera": X_m}
    return methods


def solve_handeye(T_tracker_marker: np.ndarray, T_camera_board: np.ndarray, method: str = "auto",
                  T_tracker_boardmarker: np.ndarray | None = None, robust: bool = True, seed: int = 0,
                  max_pairs: int = MAX_SOLVE_PAIRS) -> HandEyeResult:
    """Hand-eye ``T_marker_camera`` from N paired poses (marker in tracker, board in camera).

    ``method="auto"`` runs every OpenCV method and keeps the one with the smallest board-pose consistency residual
    (rotation plus translation over scene depth, RMS over the inliers), flagging methods that disagree with it.
    Before solving: near-duplicate pairs are dropped, motion is checked (EndoError with advice when degenerate), and
    with ``robust`` outliers are flagged by the screw-angle invariant, by a LMedS consensus of minimal solves and, after
    the solve, by a 2.5-robust-sigma test on each pair's residual (then everything is solved again without them).
    With a tracked board pass its marker poses as ``T_tracker_boardmarker``; the board pose is then returned as
    ``T_boardmarker_board``. Of more than ``max_pairs`` pairs, the solvers and the pairwise motion tests (axis spread,
    screw angles) see ``max_pairs`` evenly spread ones, since their cost grows with the square of the pairs; the
    duplicate, consensus and residual tests and the residuals cover every pair.
    """
    G, C, depth = _prepare_pairs(T_tracker_marker, T_camera_board, T_tracker_boardmarker)
    check_method(method)
    flagged: list[dict[str, Any]] = []
    inliers = _reject_outliers(G, C, depth, robust, seed, flagged, max_pairs)
    names = METHODS if method == "auto" else (method,)
    solutions = _solve_all(names, G[inliers], C[inliers], depth, flagged, max_pairs)
    chosen = min(solutions, key=lambda k: solutions[k][2])
    if robust and inliers.size >= 6:
        inliers, solutions, chosen = _residual_refit(G, C, depth, names, inliers, solutions, chosen, flagged,
                                                     max_pairs)
    X, Z, _ = solutions[chosen]
    methods = _method_summary(G[inliers], C[inliers], depth, X, solutions)
    rot, trans = pose_residuals(G, C, X, Z)
    residuals = {"rotation_deg": np.degrees(rot), "translation_mm": trans, "reprojection_px": None,
                 "rms_rotation_deg": float(np.degrees(np.sqrt(np.mean(rot[inliers] ** 2)))),
                 "rms_translation_mm": float(np.sqrt(np.mean(trans[inliers] ** 2)))}
    tracked = T_tracker_boardmarker is not None
    return HandEyeResult(X, None if tracked else Z, Z if tracked else None, chosen, methods, inliers.tolist(),
                         flagged, residuals)


def read_pose_lines(path: str | os.PathLike) -> np.ndarray:
    """Poses (N, 4, 4) from a text file with one transform per line: 16 numbers (row-major 4x4) or 12 (3x4).

    Blank lines and lines starting with ``#`` are skipped; commas and whitespace both separate numbers.
    """
    path = Path(path)
    if not path.is_file():
        raise EndoError(f"pose file {path} does not exist")
    poses = []
    for line_no, line in enumerate(read_text(path, "pose file").splitlines(), start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        try:
            values = np.array([float(v) for v in text.replace(",", " ").split()])
        except ValueError:
            raise EndoError(f"{path}:{line_no}: expected 12 or 16 numbers, got {text[:60]!r}") from None
        if values.size == 12:
            values = np.concatenate([values, [0.0, 0.0, 0.0, 1.0]])
        if values.size != 16:
            raise EndoError(f"{path}:{line_no}: expected 12 or 16 numbers (one 3x4 or 4x4 per line), got {values.size}")
        T = values.reshape(4, 4)
        problem = "it has non-finite values" if not np.all(np.isfinite(T)) else rigid_problem(T, POSE_FILE_TOL)
        if problem:
            raise EndoError(f"{path}:{line_no}: not a rigid transform ({problem}); give rotations as they are, "
                            "endo does not re-orthonormalise them")
        poses.append(T)
    if not poses:
        raise EndoError(f"{path} holds no poses; write one 4x4 (16 numbers, row-major) per line")
    return np.stack(poses)


def per_view(object_points: np.ndarray | Sequence[np.ndarray], n_views: int) -> list[np.ndarray]:
    """Board points (K_i, 3) of each of ``n_views`` views from one shared (K, 3) set or a sequence of per-view sets."""
    if isinstance(object_points, np.ndarray) and object_points.ndim == 2:
        return [np.asarray(object_points, dtype=np.float64)] * n_views
    objs = [np.asarray(o, dtype=np.float64).reshape(-1, 3) for o in object_points]
    if len(objs) != n_views:
        raise EndoError(f"{len(objs)} board-point sets for {n_views} views; give one per view")
    return objs


def board_poses_pnp(image_points: np.ndarray | Sequence[np.ndarray], object_points: np.ndarray | Sequence[np.ndarray],
                    camera: CameraModel) -> np.ndarray:
    """``T_camera_board`` (N,4,4) per frame from board corners (N views of (K_i, 2)) and their board points (one
    shared (K, 3) set or one per view) by PnP.

    IPPE (Collins & Bartoli 2014, exact for planar targets) then Levenberg-Marquardt refinement on reprojection
    error; a fisheye camera's corners are undistorted to normalised coordinates first.
    """
    import cv2

    objs = per_view(object_points, len(image_points))
    out = np.empty((len(image_points), 4, 4))
    for i, (uv, obj) in enumerate(zip(image_points, objs, strict=True)):
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
        if camera.model == "fisheye":
            uv = cv2.fisheye.undistortPoints(uv, camera.K, camera.dist)
            K, dist = np.eye(3), np.zeros(5)
        else:
            K, dist = camera.K, camera.dist
        found, rvec, tvec = cv2.solvePnP(obj, uv, K, dist, flags=cv2.SOLVEPNP_IPPE)
        if not found:
            raise EndoError(f"PnP failed on detection {i}; check the board size (inner corners) and the camera model")
        rvec, tvec = cv2.solvePnPRefineLM(obj, uv, K, dist, rvec, tvec)
        out[i] = geometry.from_rt(geometry.rotvec_to_matrix(rvec.ravel()), tvec.ravel())
    return out


def calibrate_from_detections(frame_times: np.ndarray, image_points: np.ndarray | Sequence[np.ndarray],
                              object_points: np.ndarray | Sequence[np.ndarray], camera: CameraModel,
                              stream: PoseStream, offset_range_s: float = 2.0, method: str = "auto",
                              max_pairs: int = 80, weight_by_board: bool = True) -> tuple[HandEyeResult, CoarseOffset]:
    """Hand-eye and clock offset from a board video's corners and the endoscope marker's tracker stream.

    ``image_points`` holds each frame's corners (K_i, 2); ``object_points`` their board points, one (K, 3) set for
    every frame (a whole checkerboard) or one set per frame (ChArUco views, partial).

    1. PnP per frame gives ``T_camera_board``. 2. Coarse offset by angular-speed cross-correlation
    (``endocal.sync.coarse_offset``). 3. ``solve_handeye`` on up to ``max_pairs`` evenly spread frames with the marker
    pose interpolated at frame time + offset. 4. Joint least-squares refinement of offset, ``T_marker_camera`` and
    ``T_tracker_board`` over every frame that the linear solution explains (those more than ``max(2.5 robust
    sigma, 1 deg)`` off it are flagged and left out) and whose marker pose can be interpolated at
    its time + offset +- 50 ms (``refine_offset_handeye``'s ``margin_s``; weighted by tracker noise and, with
    ``weight_by_board``, by each frame's PnP pose covariance); the board reprojection error of the result is
    reported per frame. Returns the ``HandEyeResult`` (frame indices in ``inliers`` / ``flagged`` refer to the
    detections) and the coarse correlation curve.
    """
    from endocal.pose_uncertainty import pnp_covariance

    check_method(method)
    frame_times = np.asarray(frame_times, dtype=np.float64)
    image_points = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in image_points]
    object_points = per_view(object_points, len(image_points))
    if frame_times.size < 10:
        raise EndoError(f"the board was found in only {frame_times.size} frames; at least 10 are needed: "
                        f"{MOTION_ADVICE}")
    T_camera_board = board_poses_pnp(image_points, object_points, camera)
    coarse = sync.coarse_offset(frame_times, T_camera_board[:, :3, :3], stream, search_s=offset_range_s)
    T_tracker_marker, valid = sync.interpolate_poses(stream, frame_times + coarse.offset_s)
    idx = np.flatnonzero(valid)
    if idx.size < 3:
        raise EndoError("fewer than 3 frames have a tracked marker pose; check the tool name and that the marker "
                        "was visible")
    pick = idx[spread(idx.size, max_pairs)]
    linear = solve_handeye(T_tracker_marker[pick], T_camera_board[pick], method=method, max_pairs=max_pairs)
    board_cov = pnp_covariance(T_camera_board, image_points, object_points, camera) if weight_by_board else None
    # A flipped PnP pose is 40-60 deg off: the soft-L1 loss of the joint fit still lets a few per cent of them pull
    # the hand-eye by degrees, so frames the linear solution does not explain stay out of it.
    rot, trans = pose_residuals(T_tracker_marker[idx], T_camera_board[idx], linear.T_marker_camera,
                                linear.T_tracker_board)
    error = np.sqrt(rot**2 + (trans / float(np.median(np.linalg.norm(T_camera_board[idx, :3, 3], axis=1)))) ** 2)
    limit = max(2.5 * 1.4826 * float(np.median(error)), np.radians(1.0))
    outliers = idx[error > limit]
    joint = refine_offset_handeye(stream, frame_times, T_camera_board, coarse.offset_s, linear.T_marker_camera,
                                  linear.T_tracker_board, board_cov=board_cov, exclude=outliers)
    ambiguity = None
    if coarse.rivals:
        # A rhythmic motion correlates a period away almost as well: refine at each such peak, keep the best fit.
        fits = [(coarse.offset_s, coarse.peak, joint)]
        for lag, r in coarse.rivals:
            with contextlib.suppress(EndoError):
                fits.append((lag, r, refine_offset_handeye(stream, frame_times, T_camera_board, lag,
                                                           linear.T_marker_camera, linear.T_tracker_board,
                                                           board_cov=board_cov, exclude=outliers)))
        fits.sort(key=lambda f: float(np.median(f[2].rot_residual_deg)))
        joint = fits[0][2]
        if len(fits) > 1:  # else every rival's refinement failed: nothing to compare the kept offset with
            ambiguity = {"offsets_s": [f[2].time_offset_s for f in fits], "correlation": [f[1] for f in fits],
                         "median_residual_deg": [float(np.median(f[2].rot_residual_deg)) for f in fits]}
    used = joint.frames_used
    T_tracker_marker, ok = sync.interpolate_poses(stream, frame_times[used] + joint.time_offset_s)
    predicted = geometry.invert(joint.T_marker_camera) @ geometry.invert(T_tracker_marker[ok]) @ joint.T_base_board
    frames = used[ok]
    reprojection = reprojection_rms(predicted, [image_points[k] for k in frames], [object_points[k] for k in frames],
                                    camera)
    rot_median, trans_median = float(np.median(joint.rot_residual_deg)), float(np.median(joint.trans_residual_mm))
    if rot_median > MAX_MEDIAN_ROT_DEG or trans_median > MAX_MEDIAN_TRANS_MM:
        # The refinement has a valley at a wrong offset too (a false correlation peak): its result fits no frame.
        raise EndoError(f"the refined hand-eye leaves a median residual of {rot_median:.1f} deg / "
                        f"{trans_median:.1f} mm per frame (a sound one: about 1 deg / a few mm), so the clock "
                        f"offset it settled on ({joint.time_offset_s:+.3f} s, searched within +- "
                        f"{offset_range_s:g} s) is wrong: widen the offset search range if the clocks may differ by "
                        "more, and check that the tool is the marker on the endoscope")
    flagged = [dict(f, index=int(pick[f["index"]])) if "index" in f else f for f in linear.flagged]
    if ambiguity is not None and ambiguity["median_residual_deg"][1] < 1.2 * ambiguity["median_residual_deg"][0]:
        offsets, costs = ambiguity["offsets_s"], ambiguity["median_residual_deg"]
        flagged.append({"method": "clock offset", "reason": (
            f"offsets {offsets[0]:+.3f} s (kept) and {offsets[1]:+.3f} s fit almost alike (median residual "
            f"{costs[0]:.2f} / {costs[1]:.2f} deg): the motion repeats itself, so the offset may be a period off; "
            "record irregular tilts with pauses")})
    flagged += [{"frame": int(k), "reason": f"board pose {np.degrees(e):.1f} deg-equiv from the linear solution (> "
                 f"{np.degrees(limit):.1f}): left out of the joint refinement"} for k, e in zip(outliers,
                                                                                                 error[error > limit],
                                                                                                 strict=True)]
    residuals = dict(linear.residuals)
    residuals.update({"pairs": pick.tolist(), "reprojection_px": reprojection,
                      "reprojection_frames": used[ok].tolist(),
                      "rms_reprojection_px": float(np.sqrt(np.mean(reprojection**2))),
                      "refined_rotation_deg": joint.rot_residual_deg,
                      "refined_translation_mm": joint.trans_residual_mm})
    result = HandEyeResult(joint.T_marker_camera, joint.T_base_board, None, linear.method, linear.methods,
                           pick[linear.inliers].tolist(), flagged, residuals, joint.time_offset_s,
                           joint.time_offset_std_s,
                           {"coarse_offset_s": coarse.offset_s, "coarse_peak": coarse.peak, "refined": True,
                            "linear_T_marker_camera": linear.T_marker_camera,
                            **({"offset_ambiguity": ambiguity} if ambiguity is not None else {})})
    coarse.signals = sync.speed_signals(frame_times, T_camera_board[:, :3, :3], stream, joint.time_offset_s)
    return result, coarse


@dataclass
class JointRefinement:
    """Result of the joint least-squares refinement of offset, hand-eye and board pose."""

    time_offset_s: float
    time_offset_std_s: float
    T_marker_camera: np.ndarray
    T_base_board: np.ndarray
    frames_used: np.ndarray
    rot_residual_deg: np.ndarray
    trans_residual_mm: np.ndarray


def refine_offset_handeye(stream: PoseStream, frame_times: np.ndarray, T_camera_board: np.ndarray, offset0: float,
                          T_marker_camera0: np.ndarray, T_base_board0: np.ndarray, rot_sigma_deg: float = 0.2,
                          trans_sigma_mm: float = 0.25, max_gap_s: float = sync.DEFAULT_MAX_GAP_S,
                          margin_s: float = 0.05, board_cov: np.ndarray | None = None,
                          exclude: np.ndarray | None = None) -> JointRefinement:
    """Refine offset, ``T_marker_camera`` (X) and ``T_tracker_board`` (Z) together by nonlinear least squares.

    The tracker is the noisy sensor (0.2 deg on a marker 150 mm behind the lens moves the camera by ~0.5 mm), while
    checkerboard PnP poses are an order of magnitude more precise, so the residual is the tracker's own error: for
    each frame, the marker pose predicted from the board, ``Z @ inv(T_camera_board_i) @ inv(X)``, against the
    interpolated measurement ``T_tracker_marker(t_i + offset)``, as a rotation vector over ``rot_sigma_deg`` and a
    translation over ``trans_sigma_mm`` (the AX = ZB cost of Strobl & Hirzinger, IROS 2006, with a time shift).
    Minimising image reprojection error instead treats the tracker as exact; measured on simulated recordings that
    biased the offset by half a tracker period and the hand-eye by ~0.6 deg. ``scipy.optimize.least_squares`` (TRF,
    soft-L1 loss at 3 sigma); only frames whose interpolated pose stays valid over ``offset0 +- margin_s`` take part.
    Standard deviations come from ``(J^T J)^-1`` scaled by the residual variance. With ``board_cov`` (N, 6, 6), the
    covariance of each board pose (``endocal.pose_uncertainty.pnp_covariance``), each frame's residual is whitened
    by its full covariance, the board pose's carried to the marker added to the tracker's
    (``marker_residual_whitening``), so frames with an uncertain board pose count less. Frames in ``exclude``
    (indices) take no part.
    """
    from scipy.optimize import least_squares

    from endocal.pose_uncertainty import marker_residual_whitening

    t_ref = float(np.asarray(frame_times, dtype=np.float64)[0])
    frame_times = np.asarray(frame_times, dtype=np.float64) - t_ref
    interpolator = sync.PoseInterpolator(sync.rebased(stream, t_ref), max_gap_s)
    usable = np.ones(frame_times.size, bool)
    for shift in (-margin_s, 0.0, margin_s):
        usable &= interpolator(frame_times + offset0 + shift)[1]
    if exclude is not None:
        usable[np.asarray(exclude, dtype=np.int64)] = False
    if np.count_nonzero(usable) < 3:
        raise EndoError("fewer than 3 video frames have a tracked marker pose near them; check the offset range, "
                        "the tool name and that the marker was visible while the board was filmed")
    t_used = frame_times[usable]
    T_board_camera = geometry.invert(np.asarray(T_camera_board, dtype=np.float64)[usable])
    # The sigmas are RMS magnitudes of the 3-vector errors: per axis they are sqrt(3) smaller.
    sigma = np.concatenate([np.full(3, np.radians(rot_sigma_deg)), np.full(3, trans_sigma_mm)]) / np.sqrt(3)
    whiten = None if board_cov is None else marker_residual_whitening(
        T_marker_camera0 @ np.asarray(T_camera_board, dtype=np.float64)[usable], np.asarray(board_cov)[usable], sigma)

    def unpack(x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        return float(x[0]), geometry.pose6d_to_matrix(x[1:7]), geometry.pose6d_to_matrix(x[7:13])

    def errors(x: np.ndarray) -> np.ndarray:
        offset, X, Z = unpack(x)
        T_tracker_marker, ok = interpolator(t_used + offset)
        T_tracker_marker[~ok] = np.eye(4)
        predicted = Z @ T_board_camera @ geometry.invert(X)
        error = geometry.relative(predicted, T_tracker_marker)
        r = np.concatenate([geometry.matrix_to_rotvec(error[:, :3, :3]), error[:, :3, 3]], axis=1)
        r[~ok] = 0.0
        return r

    def residual(x: np.ndarray) -> np.ndarray:
        if whiten is None:
            return (errors(x) / sigma).ravel()
        return np.einsum("nij,nj->ni", whiten, errors(x)).ravel()

    x0 = np.concatenate([[offset0], geometry.matrix_to_pose6d(T_marker_camera0),
                         geometry.matrix_to_pose6d(T_base_board0)])
    scale = np.concatenate([[1e-3], np.full(3, 1e-3), np.full(3, 0.1), np.full(3, 1e-3), np.full(3, 0.1)])
    sol = least_squares(residual, x0, x_scale=scale, loss="soft_l1", f_scale=3.0, method="trf")
    offset, X, Z = unpack(sol.x)
    dof = max(sol.fun.size - sol.x.size, 1)
    sigma2 = float(np.sum(sol.fun**2) / dof)
    try:
        offset_std = float(np.sqrt(max(np.linalg.inv(sol.jac.T @ sol.jac)[0, 0] * sigma2, 0.0)))
    except np.linalg.LinAlgError:
        offset_std = float("nan")
    final = errors(sol.x)
    return JointRefinement(offset, offset_std, X, Z, np.flatnonzero(usable),
                           np.degrees(np.linalg.norm(final[:, :3], axis=1)), np.linalg.norm(final[:, 3:], axis=1))


def reprojection_rms(T_camera_board: np.ndarray, image_points: np.ndarray | Sequence[np.ndarray],
                     object_points: np.ndarray | Sequence[np.ndarray], camera: CameraModel) -> np.ndarray:
    """Per-frame RMS (px) of projecting board points with ``T_camera_board`` (N,4,4) against the corners: (N,K,2)
    with one (K,3) board-point set, or per frame (K_i,2) corners with (K_i,3) board points."""
    objs = per_view(object_points, len(T_camera_board))
    rms = np.empty(len(T_camera_board))
    for i, (T, uv, obj) in enumerate(zip(np.asarray(T_camera_board), image_points, objs, strict=True)):
        r = camera.project(obj @ T[:3, :3].T + T[:3, 3]) - np.asarray(uv, dtype=np.float64)
        rms[i] = np.sqrt(np.mean(np.sum(r**2, axis=1)))
    return rms


def solve_pose_files(marker_poses: str | os.PathLike, board_poses: str | os.PathLike,
                     board_marker_poses: str | os.PathLike | None = None, method: str = "auto") -> HandEyeResult:
    """``solve_handeye`` on pose files (``read_pose_lines``) whose lines pair by order: of thousands of pairs its
    solvers see ``MAX_SOLVE_PAIRS`` evenly spread ones, while every pair is still tested and given its residual."""
    T_tracker_marker = read_pose_lines(marker_poses)
    T_camera_board = read_pose_lines(board_poses)
    T_tracker_boardmarker = None if board_marker_poses is None else read_pose_lines(board_marker_poses)
    counts = {len(T_tracker_marker), len(T_camera_board)} | (
        set() if T_tracker_boardmarker is None else {len(T_tracker_boardmarker)})
    if len(counts) != 1:
        raise EndoError(f"pose files hold different numbers of poses {sorted(counts)}; lines pair by order")
    return solve_handeye(T_tracker_marker, T_camera_board, method=method, T_tracker_boardmarker=T_tracker_boardmarker)
