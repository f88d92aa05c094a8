"""Intrinsic calibration from checkerboard views: pinhole (Zhang 2000) or fisheye (Kannala & Brandt 2006).

``calibrate_intrinsics`` wraps ``cv2.calibrateCameraExtended`` / ``cv2.fisheye.calibrate`` with what a user needs to
trust the result: the RMS reprojection error defined as scikit-surgery does (sqrt of the summed squared 2-D residuals
over the number of points), per-view RMS, outlier views dropped one at a time with the reason, 1-sigma parameter
uncertainties, a check that the views are not degenerate (all fronto-parallel), and for ``model="auto"`` the choice
of lens model by the reprojection error on held-out views.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from endocal.boards import Board, describe
from endocal.camera import CameraModel, FovCircle
from endocal.checkerboard import Detection
from endocal.coverage import add_coverage
from endocal.errors import EndoError, SettingError
from endocal.geometry import angle_between, pose6d_to_matrix

CALIBRATION_MODELS = ("pinhole", "fisheye", "auto")
PINHOLE_PARAMS = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
FISHEYE_PARAMS = ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")
MIN_VIEWS = 6  # board views a calibration needs after outliers are dropped (calibrate_intrinsics)


@dataclass
class IntrinsicsReport:
    """How well a calibration fits: stored as camera.json's ``report``.

    ``per_view_rms_px`` and ``views`` list the views used (same order); ``dropped`` the outlier views with their RMS
    and the reason; ``uncertainties`` 1-sigma standard deviations of the parameters (pixels for K, unitless for
    distortion); ``heldout_rms_px`` the leave-views-out error per model tried (``auto``); ``T_camera_board`` the
    board pose of each used view (4x4, mm; not written to JSON); ``coverage`` the used corners' coverage of the FOV
    and its rim (``endocal.coverage``); ``warnings`` what the user should act on.
    """

    model: str
    rms_px: float
    per_view_rms_px: list[float]
    views: list[Any]
    dropped: list[dict[str, Any]]
    n_points: int
    image_size: tuple[int, int]
    tilt_spread_deg: float
    uncertainties: dict[str, float]
    heldout_rms_px: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    T_camera_board: list[np.ndarray] = field(default_factory=list, repr=False)
    coverage: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (plain floats and lists)."""
        return {
            "model": self.model,
            "rms_px": float(self.rms_px),
            "per_view_rms_px": [float(v) for v in self.per_view_rms_px],
            "views": [v.item() if isinstance(v, np.generic) else v for v in self.views],
            "views_used": len(self.views),
            "dropped": self.dropped,
            "n_points": int(self.n_points),
            "image_size": list(self.image_size),
            "tilt_spread_deg": float(self.tilt_spread_deg),
            "uncertainties": {k: float(v) for k, v in self.uncertainties.items()},
            "heldout_rms_px": {k: float(v) for k, v in self.heldout_rms_px.items()},
            "notes": list(self.notes),
            "coverage": dict(self.coverage),
            "warnings": list(self.warnings),
        }


@dataclass
class _Fit:
    camera: CameraModel
    T_camera_board: list[np.ndarray]
    std: dict[str, float]


def _as_arrays(object_points: Sequence[np.ndarray], image_points: Sequence[np.ndarray]) -> tuple[list, list]:
    if len(object_points) != len(image_points):
        raise EndoError(f"{len(object_points)} object-point sets but {len(image_points)} image-point sets")
    objs, imgs = [], []
    for k, (o, i) in enumerate(zip(object_points, image_points, strict=True)):
        o = np.asarray(o, dtype=np.float64).reshape(-1, 3)
        i = np.asarray(i, dtype=np.float64).reshape(-1, 2)
        if len(o) != len(i) or len(o) < 4:
            raise EndoError(f"view {k}: {len(o)} object points and {len(i)} image points; need the same number, >= 4")
        objs.append(o)
        imgs.append(i)
    return objs, imgs


def view_residuals(camera: CameraModel, T_camera_board: np.ndarray, object_points: np.ndarray,
                   image_points: np.ndarray) -> np.ndarray:
    """2-D reprojection residuals (N, 2) in pixels: projected board points minus detected corners."""
    points_camera = object_points @ T_camera_board[:3, :3].T + T_camera_board[:3, 3]
    return camera.project(points_camera) - image_points


def rms_px(residuals: Sequence[np.ndarray]) -> float:
    """scikit-surgery's RMS: sqrt(sum of squared 2-D residuals / number of points)."""
    sq = sum(float(np.sum(r**2)) for r in residuals)
    n = sum(len(r) for r in residuals)
    return float(np.sqrt(sq / n))


def _fit(model: str, objs: list, imgs: list, image_size: tuple[int, int], flags: int | None) -> _Fit:
    import cv2

    w, h = image_size
    try:
        if model == "pinhole":
            (_, K, dist, rvecs, tvecs, std_intrinsics, _, _) = cv2.calibrateCameraExtended(
                [o.astype(np.float32) for o in objs], [i.astype(np.float32) for i in imgs], (w, h), None, None,
                flags=0 if flags is None else flags)
            std = dict(zip(PINHOLE_PARAMS, np.asarray(std_intrinsics).ravel()[: len(PINHOLE_PARAMS)], strict=True))
        else:
            criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-9)
            fisheye_objs = [o.reshape(-1, 1, 3) for o in objs]
            fisheye_imgs = [i.reshape(-1, 1, 2) for i in imgs]
            if flags is None:
                # Two stages: from OpenCV's default start, a free k1..k4 can run away in the first iterations on
                # wide-angle views (the per-iteration extrinsic re-initialisation then fails on NaN points);
                # fitting K with the lens polynomial fixed first gives the full fit a good start.
                base = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
                fixed = (cv2.fisheye.CALIB_FIX_K1 | cv2.fisheye.CALIB_FIX_K2 | cv2.fisheye.CALIB_FIX_K3
                         | cv2.fisheye.CALIB_FIX_K4)
                _, K, dist, _, _ = cv2.fisheye.calibrate(fisheye_objs, fisheye_imgs, (w, h), None, None,
                                                         flags=base | fixed, criteria=(criteria[0], 30, 1e-6))
                _, K, dist, rvecs, tvecs = cv2.fisheye.calibrate(
                    fisheye_objs, fisheye_imgs, (w, h), K, dist,
                    flags=base | cv2.fisheye.CALIB_USE_INTRINSIC_GUESS, criteria=criteria)
            else:
                _, K, dist, rvecs, tvecs = cv2.fisheye.calibrate(fisheye_objs, fisheye_imgs, (w, h), None, None,
                                                                 flags=flags, criteria=criteria)
            std = {}
    except cv2.error as err:
        first = str(err).strip().splitlines()[-1][:160]
        raise EndoError(f"{model} calibration failed on these views ({first}); record more views of the whole board "
                        "at varied tilts, or try the fisheye/pinhole model") from None
    camera = CameraModel(model, w, h, K, np.asarray(dist).ravel())
    if not (np.all(np.isfinite(camera.K)) and np.all(np.isfinite(camera.dist)) and camera.fx > 0 and camera.fy > 0):
        raise EndoError(f"{model} calibration diverged on these views; record more views at varied tilts and distances")
    T = [pose6d_to_matrix(np.r_[np.ravel(r), np.ravel(t)]) for r, t in zip(rvecs, tvecs, strict=True)]
    return _Fit(camera, T, std)


def _jacobian_std(fit: _Fit, objs: list, imgs: list) -> dict[str, float]:
    """1-sigma intrinsic uncertainties from the Gauss-Newton covariance sigma^2 (J^T J)^-1 at the solution.

    J is the central-difference Jacobian of all residuals w.r.t. [fx, fy, cx, cy, k1..k4] and every view's pose
    (rotvec, t); sigma^2 = SSR / (2N - p). Used for the fisheye model, where OpenCV does not report deviations.
    """
    from endocal.geometry import matrix_to_pose6d

    cam = fit.camera
    intr = np.r_[cam.fx, cam.fy, cam.cx, cam.cy, cam.dist]
    poses = [matrix_to_pose6d(T) for T in fit.T_camera_board]
    n_views = len(objs)
    n_intr = len(intr)

    def residuals(intr_v: np.ndarray, view: int, pose6d: np.ndarray) -> np.ndarray:
        K = np.array([[intr_v[0], 0, intr_v[2]], [0, intr_v[1], intr_v[3]], [0, 0, 1.0]])
        c = CameraModel(cam.model, cam.width, cam.height, K, intr_v[4:])
        return view_residuals(c, pose6d_to_matrix(pose6d), objs[view], imgs[view]).ravel()

    rows = [len(o) * 2 for o in objs]
    offsets = np.r_[0, np.cumsum(rows)]
    J = np.zeros((offsets[-1], n_intr + 6 * n_views))
    r0 = np.concatenate([residuals(intr, v, poses[v]) for v in range(n_views)])
    for p in range(n_intr):
        step = 1e-6 * max(abs(intr[p]), 1e-2)
        up, down = intr.copy(), intr.copy()
        up[p] += step
        down[p] -= step
        J[:, p] = np.concatenate([(residuals(up, v, poses[v]) - residuals(down, v, poses[v])) / (2 * step)
                                  for v in range(n_views)])
    for v in range(n_views):
        for q in range(6):
            step = 1e-7 if q < 3 else 1e-5
            up, down = poses[v].copy(), poses[v].copy()
            up[q] += step
            down[q] -= step
            J[offsets[v] : offsets[v + 1], n_intr + 6 * v + q] = (
                residuals(intr, v, up) - residuals(intr, v, down)) / (2 * step)
    dof = max(len(r0) - J.shape[1], 1)
    sigma2 = float(r0 @ r0) / dof
    try:
        cov = sigma2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return {}
    return dict(zip(FISHEYE_PARAMS, np.sqrt(np.clip(np.diag(cov)[:n_intr], 0, None)).tolist(), strict=True))


def _per_view_rms(fit: _Fit, objs: list, imgs: list) -> np.ndarray:
    return np.array([rms_px([view_residuals(fit.camera, T, o, i)])
                     for T, o, i in zip(fit.T_camera_board, objs, imgs, strict=True)])


def tilt_spread_deg(T_camera_board: Sequence[np.ndarray]) -> float:
    """Largest angle (degrees) between the board normals of any two views: ~0 when all views are parallel."""
    normals = np.array([T[:3, 2] for T in T_camera_board])
    angles = angle_between(normals[:, None, :], normals[None, :, :])
    return float(np.rad2deg(np.max(angles)))


def _check_spread(T_camera_board: Sequence[np.ndarray], min_tilt_spread_deg: float) -> float:
    spread = tilt_spread_deg(T_camera_board)
    if spread < min_tilt_spread_deg:
        raise EndoError(f"degenerate views: the board orientations differ by only {spread:.1f} deg (need >= "
                        f"{min_tilt_spread_deg:g}); tilt the board 20-45 deg in several directions and record again")
    return spread


def _heldout_rms(model: str, objs: list, imgs: list, image_size: tuple[int, int], flags: int | None,
                 folds: int = 5) -> float:
    """Leave-views-out RMS: calibrate without every ``folds``-th view, fit only the pose of each held-out view
    (PnP through the calibrated lens), and pool the held-out residuals."""
    import cv2

    n = len(objs)
    folds = min(folds, n)
    residuals = []
    for f in range(folds):
        test = [k for k in range(n) if k % folds == f]
        train = [k for k in range(n) if k % folds != f]
        fit = _fit(model, [objs[k] for k in train], [imgs[k] for k in train], image_size, flags)
        cam = fit.camera
        for k in test:
            if model == "pinhole":
                _, rvec, tvec = cv2.solvePnP(objs[k], imgs[k], cam.K, cam.dist)
            else:
                # PnP on the undistorted (normalised) points: fisheye has no distortion-aware solvePnP.
                normalized = cv2.fisheye.undistortPoints(imgs[k].reshape(-1, 1, 2), cam.K, cam.dist).reshape(-1, 2)
                _, rvec, tvec = cv2.solvePnP(objs[k], normalized, np.eye(3), None)
            T = pose6d_to_matrix(np.r_[np.ravel(rvec), np.ravel(tvec)])
            residuals.append(view_residuals(cam, T, objs[k], imgs[k]))
    return rms_px(residuals)


def _calibrate_one(model: str, objs: list, imgs: list, view_ids: list, image_size: tuple[int, int],
                   flags: int | None, min_views: int, min_tilt_spread_deg: float, outlier_factor: float,
                   outlier_min_px: float) -> tuple[_Fit, list[int], list[dict[str, Any]], np.ndarray, float,
                                                   list[str]]:
    """Fit, then drop the worst view while its RMS exceeds ``outlier_factor`` x median and ``outlier_min_px``; the
    last item says which outlier the ``min_views`` floor kept."""
    kept = list(range(len(objs)))
    dropped: list[dict[str, Any]] = []
    warnings: list[str] = []
    fit = _fit(model, objs, imgs, image_size, flags)
    spread = _check_spread(fit.T_camera_board, min_tilt_spread_deg)
    while True:
        per_view = _per_view_rms(fit, [objs[k] for k in kept], [imgs[k] for k in kept])
        worst = int(np.argmax(per_view))
        median = float(np.median(per_view))
        if per_view[worst] <= max(outlier_factor * median, outlier_min_px):
            break
        if len(kept) <= min_views:
            warnings.append(f"view {view_ids[kept[worst]]} fits at {per_view[worst]:.2f} px RMS, "
                            f"{per_view[worst] / median:.1f} x the median, but was kept: dropping it would leave "
                            f"fewer than {min_views} views; record more views")
            break
        view = kept.pop(worst)
        dropped.append({"view": view_ids[view], "rms_px": float(per_view[worst]),
                        "reason": f"view RMS {per_view[worst]:.2f} px > {outlier_factor:g} x median "
                                  f"{median:.2f} px and > {outlier_min_px:g} px"})
        fit = _fit(model, [objs[k] for k in kept], [imgs[k] for k in kept], image_size, flags)
    spread = _check_spread(fit.T_camera_board, min_tilt_spread_deg)
    if model == "fisheye":
        fit.std = _jacobian_std(fit, [objs[k] for k in kept], [imgs[k] for k in kept])
    return fit, kept, dropped, per_view, spread, warnings


def fold_radius(camera: CameraModel) -> float | None:
    """Where the fitted lens stops being invertible: the distorted normalised radius (pinhole: ``r_d``, fisheye:
    ``theta_d``) at which ``r (1 + k1 r^2 + k2 r^4 + ...)`` stops growing with ``r`` (tangential terms left out), or
    None when it grows up to the farthest image point (of the FOV circle, where there is one). Beyond it two rays
    land on one pixel, so undistortion mirrors the image there."""
    k = [float(v) for v in (camera.dist[[0, 1, 4]] if camera.model == "pinhole" else camera.dist[:4])]
    K = camera.K
    if camera.fov is not None:
        angle = np.linspace(0, 2 * np.pi, 73)
        far = np.stack([camera.fov.cx + camera.fov.radius * np.cos(angle),
                        camera.fov.cy + camera.fov.radius * np.sin(angle)], 1)
    else:
        far = np.array([[0, 0], [camera.width, 0], [0, camera.height], [camera.width, camera.height]], float)
    reach = float(np.max(np.hypot((far[:, 0] - K[0, 2]) / K[0, 0], (far[:, 1] - K[1, 2]) / K[1, 1])))
    r = np.linspace(0.0, 3.0 * reach + 1.0, 6001)
    poly = r * (1 + sum(c * r ** (2 * (i + 1)) for i, c in enumerate(k)))
    turning = np.flatnonzero(np.diff(poly) <= 0)
    if turning.size == 0 or poly[turning[0]] >= reach:
        return None
    return float(poly[turning[0]])


def calibrate_intrinsics(object_points: Sequence[np.ndarray], image_points: Sequence[np.ndarray],
                         image_size: tuple[int, int], model: str = "pinhole", *, flags: int | None = None,
                         view_ids: Sequence[Any] | None = None, min_views: int = MIN_VIEWS,
                         min_tilt_spread_deg: float = 10.0, outlier_factor: float = 3.0, outlier_min_px: float = 1.0,
                         fov: FovCircle | None = None) -> tuple[CameraModel, IntrinsicsReport]:
    """Calibrate a camera from board views: returns the camera model and its ``IntrinsicsReport``.

    ``object_points[k]`` (N_k, 3) board-frame corners (mm) and ``image_points[k]`` (N_k, 2) their pixels in view k.
    ``model``: ``pinhole`` (OpenCV's 5-coefficient model, ``flags`` passed to ``calibrateCamera``, default 0),
    ``fisheye`` (``cv2.fisheye``, default flags RECOMPUTE_EXTRINSIC | FIX_SKEW) or ``auto`` (the model with the lower
    leave-views-out RMS, both measured on the views that neither fit rejected). Views whose RMS exceeds
    ``outlier_factor`` x the median and ``outlier_min_px`` are dropped one at a time (worst first, refitting after
    each), never below ``min_views``. Raises EndoError for an unknown model, too few views, or a degenerate set.
    """
    if model not in CALIBRATION_MODELS:
        raise EndoError(f"unknown camera model {model!r}; choose one of {', '.join(CALIBRATION_MODELS)}")
    objs, imgs = _as_arrays(object_points, image_points)
    ids = list(range(len(objs))) if view_ids is None else list(view_ids)
    if len(ids) != len(objs):
        raise EndoError(f"{len(ids)} view ids for {len(objs)} views")
    if len(objs) < min_views:
        raise EndoError(f"only {len(objs)} usable board views (need >= {min_views}); record the whole board in more "
                        "positions and tilts, or check that the board size matches its inner corners")
    args = (ids, image_size, flags, min_views, min_tilt_spread_deg, outlier_factor, outlier_min_px)
    heldout: dict[str, float] = {}
    notes: list[str] = []
    if model == "auto":
        results = {}
        for m in ("pinhole", "fisheye"):
            try:
                results[m] = _calibrate_one(m, objs, imgs, *args)
            except EndoError as err:
                failure = err
                notes.append(f"auto: {m} failed ({err})")
        if not results:
            raise failure
        common = sorted(set.intersection(*(set(r[1]) for r in results.values())))
        for m in results:
            try:
                heldout[m] = _heldout_rms(m, [objs[k] for k in common], [imgs[k] for k in common], image_size, flags)
            except EndoError:
                heldout[m] = float("inf")
        model = min(heldout, key=heldout.__getitem__)
        notes.append(f"auto: chose {model} by held-out RMS over {len(common)} views")
        fit, kept, dropped, per_view, spread, warnings = results[model]
    else:
        fit, kept, dropped, per_view, spread, warnings = _calibrate_one(model, objs, imgs, *args)
    if not fit.std:
        notes.append("parameter uncertainties unavailable (singular normal matrix)")
    residuals = [view_residuals(fit.camera, T, objs[k], imgs[k]) for T, k in zip(fit.T_camera_board, kept,
                                                                                    strict=True)]
    camera = fit.camera.with_fov(fov)
    fold = fold_radius(camera)
    if fold is not None:
        seen = max(float(np.max(np.linalg.norm(imgs[k] - camera.K[:2, 2], axis=1))) for k in kept)
        warnings.append(f"the fitted {model} distortion turns over {fold * camera.K[0, 0]:.0f} px from the centre, "
                        f"inside the image (the corners reached {seen:.0f} px): beyond it two rays share a pixel and "
                        "undistortion mirrors the image; record views with the board near the rim, or try --model "
                        "fisheye")
    report = IntrinsicsReport(
        model=model, rms_px=rms_px(residuals), per_view_rms_px=per_view.tolist(), views=[ids[k] for k in kept],
        dropped=dropped, n_points=sum(len(r) for r in residuals), image_size=tuple(image_size),
        tilt_spread_deg=spread, uncertainties=fit.std, heldout_rms_px=heldout, notes=notes,
        T_camera_board=fit.T_camera_board, warnings=warnings)
    return camera, report


def estimate_fov(frames: Sequence[np.ndarray]) -> FovCircle | None:
    """The endoscope's FOV circle from sample frames, or None when the image has no dark surround or its lit part is
    not a disc.

    A circular field of view leaves the image corners black in every frame; if any corner patch is bright in the
    per-pixel maximum, the image is full-frame and there is no circle to find. A found circle must be bright
    (in the per-pixel maximum) over 90% of its area, and the lit region must be a disc (``fit_fov_circle``): a lit
    square passes the first test (91 % of its area-equivalent circle is lit), not the second.
    """
    from endocal.camera import fit_fov_circle, fov_brightness

    peak, level = fov_brightness(list(frames))
    h, w = peak.shape
    p = max(2, min(h, w) // 40)
    corners = [peak[:p, :p], peak[:p, -p:], peak[-p:, :p], peak[-p:, -p:]]
    if any(float(np.median(c)) > level for c in corners):
        return None
    fov, is_disc = fit_fov_circle(list(frames))
    if not is_disc:
        return None
    # A real field of view is bright all over; a circle fitted around whatever was lit (a board moving in a dark
    # room) is not, and would wrongly reject detections.
    inside = fov.mask(w, h)
    if not inside.any() or float(np.mean(peak[inside] > level)) < 0.9:
        return None
    return fov


@dataclass
class RecordingCalibration:
    """Everything ``calibrate_recording`` found: the camera (with FOV), its report, and the detections behind it."""

    camera: CameraModel
    report: IntrinsicsReport
    detections: list[Detection]
    selected: list[int]
    frames_seen: int


def parse_fov(text: str) -> str | FovCircle | None:
    """``auto`` (detect), ``none`` (full frame) or ``cx,cy,r`` pixels, as given to ``--fov``."""
    t = text.strip().lower()
    if t in ("auto", "none"):
        return None if t == "none" else "auto"
    try:
        cx, cy, r = (float(v) for v in t.split(","))
    except ValueError:
        raise EndoError(f"--fov {text!r} not understood; give auto, none, or cx,cy,radius in pixels") from None
    if not (math.isfinite(cx) and math.isfinite(cy) and math.isfinite(r)) or r <= 0:
        raise EndoError(f"--fov {text!r}: the centre must be finite and the radius above 0 px; give auto, none, or "
                        "cx,cy,radius in pixels")
    return FovCircle(cx, cy, r)


def _auto_fov(source: Path, frame_times: str | os.PathLike | None, fov_samples: int,
              progress: Callable[[str, int, int], None]) -> FovCircle | None:
    """``estimate_fov`` on ``fov_samples`` frames spread over a video or a folder of images (between ``fov_samples``
    and twice as many where the container does not tell the video's length)."""
    from endocal.checkerboard import check_same_size, list_images, read_image
    from endocal.video import open_video

    if source.is_dir():
        paths = list_images(source)
        picks = np.unique(np.linspace(0, len(paths) - 1, min(fov_samples, len(paths))).round().astype(int))
        images = [read_image(paths[k]) for k in picks]
        for k, image in zip(picks, images, strict=True):
            check_same_size(paths[k], image, paths[picks[0]], images[0])
        return estimate_fov(images)
    reader = open_video(source, frame_times)
    total = len(reader) if frame_times is not None else reader.frame_count_hint
    step = max(1, total // fov_samples)
    samples = []
    for index, _, frame in reader:
        if index % step == 0:
            samples.append(frame.max(axis=2))
            if total <= 0 and len(samples) == 2 * fov_samples:
                # Length unknown: every other sample is dropped and the step doubled, so the samples stay spread
                # over the frames so far and their memory bounded however long the video is.
                samples, step = samples[::2], 2 * step
        progress("finding field of view", index + 1, total)
    return estimate_fov(samples)


def calibrate_recording(source: str | os.PathLike, board: Board, model: str = "pinhole", *, max_views: int = 40,
                        frame_times: str | os.PathLike | None = None, fov: str | FovCircle | None = "auto",
                        every: int = 1, progress: Callable[[str, int, int], None] | None = None,
                        fov_samples: int = 24, cache_beside: str | os.PathLike | None = None) -> RecordingCalibration:
    """Calibrate from a board video file or a folder of images (the work of ``endo calib intrinsics``).

    ``fov="auto"`` finds the endoscope's FOV circle in ``fov_samples`` frames spread over the recording (None when
    the image has no dark surround); a checkerboard view with a corner outside it is rejected, ChArUco corners
    outside it are dropped. The used corners' coverage of the FOV is stored in the report (a warning when they miss
    its rim). With ``cache_beside`` (the camera.json to write) the detections are cached beside it for hand-eye
    (``endocal.detections``). ``progress(stage, done, total)`` is called per frame (``total`` may be a container's
    estimate).
    """
    from endocal.checkerboard import select_views
    from endocal.detections import detect_recording

    if model not in CALIBRATION_MODELS:
        raise EndoError(f"unknown camera model {model!r}; choose one of {', '.join(CALIBRATION_MODELS)}")
    if max_views < MIN_VIEWS:
        raise SettingError("max_views", "most views", max_views,
                           f"is too few: a calibration needs at least {MIN_VIEWS}")
    source = Path(source)
    if not source.exists():
        raise EndoError(f"{source} does not exist; give a board video or a folder of images")
    if source.is_dir() and frame_times is not None:
        # Intrinsics need no times, and an image folder has no container whose frames the file would count.
        raise EndoError(f"--frame-times {frame_times} is for a video, and {source} is a folder of images; leave it "
                        "out here (endo calib handeye takes the images' capture times)")
    report_progress = progress if progress is not None else (lambda stage, done, total: None)
    if fov == "auto":
        fov = _auto_fov(source, frame_times, fov_samples, report_progress)
    found = detect_recording(source, board, fov, frame_times=frame_times, every=every,
                             cache_beside=cache_beside,
                             progress=lambda done, total: report_progress("detecting corners", done, total))
    detections, image_size, total = found.detections, found.image_size, found.frames_seen
    if not detections:
        raise EndoError(f"the {describe(board)} was found in none of the {total} frames; check the board (a "
                        "checkerboard's INNER corners, cols x rows; a ChArUco board printed by OpenCV before 4.6 with "
                        "an even number of rows needs the :legacy suffix) and that the board is visible")
    selected = select_views(detections, image_size, max_views=max_views, board=board)
    camera, report = calibrate_intrinsics([board.object_points(detections[k].corner_ids) for k in selected],
                                          [detections[k].corners for k in selected], image_size, model,
                                          view_ids=[detections[k].name or detections[k].index for k in selected],
                                          fov=fov)
    report.notes.append(f"board found in {len(detections)} of {total} frames; {len(selected)} views selected")
    used = set(report.views)
    add_coverage(report, camera, [detections[k].corners for k in selected
                                  if (detections[k].name or detections[k].index) in used])
    return RecordingCalibration(camera, report, detections, selected, total)
