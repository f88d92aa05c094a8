"""Smooth, handheld-like camera trajectories with exact poses at any time.

Every degree of freedom is a cubic B-spline whose coefficients are random control values on a uniform knot grid:
a cubic B-spline is C2 and stays inside the convex hull of its control values, so bounds on the controls are
bounds on the motion (no overshoot), four equal controls give an exact pause, and a jump between neighbours is a
quick move. Orientation is built from smooth vectors (look-at), so the rotation is C2 as well.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import BSpline, CubicSpline

from endocal import geometry
from endocal.errors import EndoError
from endocal.sim.scene import SAMPLE_STEP_MM, Scene, Tube

PoseFunction = Callable[[np.ndarray], np.ndarray]

# Per-knot random-walk steps (std, rad) of a sinus pass's gaze and roll, and the extra swing of a fast move.
GAZE_STEP_RAD = {"heading": 0.04, "tilt": 0.02, "roll": 0.015, "burst": 0.25, "burst_roll": 0.1}
# Half the chord (mm) along the passage that sets the scope's axis (CenterlineSpline.frame).
AXIS_SPAN_MM = 10.0
# Range of the gaze offset from the passage axis (tan of the angle): 45-68 deg, toward the walls.
GAZE_TILT = (1.0, 2.5)
# Per-knot wobble of the scope around its offset toward a wall, added to the offset's unit direction before it is
# scaled by HUG_SHARE of the radius: 0.125 of the radius at most.
WALL_WOBBLE = 0.25
# How far toward the wall the scope keeps, as a share of the passage's narrowest radius.
HUG_SHARE = 0.5


def bspline_curve(control: np.ndarray, duration_s: float) -> BSpline:
    """Uniform cubic B-spline over ``[0, duration_s]`` through the given control values ``(n, ...)``, n >= 2.

    The knot vector is clamped and the first and last controls are tripled, so the curve starts and ends at rest
    (zero velocity and acceleration): holding the end pose before and after stays C2.
    """
    control = np.asarray(control, dtype=np.float64)
    control = np.concatenate([control[:1], control[:1], control, control[-1:], control[-1:]])
    n = len(control)
    inner = np.linspace(0.0, duration_s, n - 2)
    knots = np.concatenate([[0.0] * 3, inner, [duration_s] * 3])
    return BSpline(knots, control, 3, extrapolate=False)


def _evaluate(spline: BSpline, t: np.ndarray, duration_s: float) -> np.ndarray:
    return spline(np.clip(t, 0.0, duration_s))


def look_rotation(forward: np.ndarray, up_hint: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) whose camera z axis is ``forward`` and whose x axis is ``up_hint`` made orthogonal."""
    z = forward / np.linalg.norm(forward, axis=-1, keepdims=True)
    x = up_hint - np.sum(up_hint * z, axis=-1, keepdims=True) * z
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1)


@dataclass(frozen=True)
class CenterlineSpline:
    """C2 interpolation of a tube's centerline point and normal along arc length (cubic splines on 1 mm samples)."""

    points: CubicSpline
    normals: CubicSpline
    length_mm: float

    @classmethod
    def of(cls, tube: Tube) -> CenterlineSpline:
        """Splines through the tube's centerline samples, one knot per millimetre of arc length."""
        step = max(1, int(round(1.0 / SAMPLE_STEP_MM)))
        idx = np.arange(0, len(tube.points), step)
        s = idx * SAMPLE_STEP_MM
        return cls(CubicSpline(s, tube.points[idx]), CubicSpline(s, tube.normals[idx]), float(s[-1]))

    def frame(self, s_mm: np.ndarray, span_mm: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Point, unit tangent, unit normal, binormal at arc lengths ``s_mm`` (each (..., 3)); with ``span_mm`` the
        tangent is the chord from ``s - span`` to ``s + span`` (the axis of a rigid scope follows the passage's
        general direction, not every bend of it)."""
        p = self.points(s_mm)
        if span_mm > 0:
            # Unclipped: past the ends the spline's cubic extrapolation keeps the chord C2.
            t = self.points(s_mm + span_mm) - self.points(s_mm - span_mm)
        else:
            t = self.points(s_mm, 1)
        t /= np.linalg.norm(t, axis=-1, keepdims=True)
        n = self.normals(s_mm)
        n -= np.sum(n * t, axis=-1, keepdims=True) * t
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        return p, t, n, np.cross(t, n)


@dataclass(frozen=True)
class PassageMotion:
    """An endoscope moving through a scene's main passage: ``pose(t) -> T_world_camera`` for t in [0, duration]."""

    centerline: CenterlineSpline
    arc: BSpline
    lateral: BSpline
    look: BSpline
    roll: BSpline
    duration_s: float
    axis_span_mm: float = 0.0

    def pose(self, t: np.ndarray) -> np.ndarray:
        """Camera poses ``T_world_camera`` (N, 4, 4) at times ``t`` (s from the start of the motion)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        s = _evaluate(self.arc, t, self.duration_s)
        p, tangent, n, b = self.centerline.frame(s, self.axis_span_mm)
        lat = _evaluate(self.lateral, t, self.duration_s)
        look = _evaluate(self.look, t, self.duration_s)
        roll = _evaluate(self.roll, t, self.duration_s)[:, None]
        position = p + lat[:, :1] * n + lat[:, 1:2] * b
        forward = tangent + look[:, :1] * n + look[:, 1:2] * b
        R = look_rotation(forward, np.cos(roll) * n + np.sin(roll) * b)
        return geometry.from_rt(R, position)


@dataclass(frozen=True)
class BoardMotion:
    """A calibration wiggle over a checkerboard: ``pose(t) -> T_board_camera``.

    The camera sits on a spherical cap in front of the board (distance, tilt and azimuth splines), looks at a moving
    point near the board centre, and rolls; tilts about varied axes and rolls give the rotation diversity that
    hand-eye calibration and time-offset estimation need. With ``gaze`` the camera also turns away from that point
    (pan and tilt, the controls a fraction of the room left: ``half_angle_rad`` less the board's angular radius
    ``board_radius_mm / distance``), so the board is swept over the whole field of view, as a calibration protocol
    asks: corners then reach the rim, where the distortion and the principal point are decided.
    """

    distance: BSpline
    tilt_azimuth: BSpline
    target: BSpline
    roll: BSpline
    centre: np.ndarray
    duration_s: float
    gaze: BSpline | None = None
    half_angle_rad: float = 0.0
    board_radius_mm: float = 0.0

    def pose(self, t: np.ndarray) -> np.ndarray:
        """Camera poses ``T_board_camera`` (N, 4, 4) at times ``t`` (s from the start of the wiggle)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        d = _evaluate(self.distance, t, self.duration_s)[:, None]
        ta = _evaluate(self.tilt_azimuth, t, self.duration_s)
        tilt, azimuth = ta[:, :1], ta[:, 1:2]
        target = self.centre + np.concatenate([_evaluate(self.target, t, self.duration_s),
                                               np.zeros((len(t), 1))], 1)
        # The camera looks at the printed side, which is the board frame's -z side: OpenCV's corner order (x along
        # a row, y down the rows) then gives a right-handed board frame with z pointing away from the camera.
        position = self.centre + d * np.concatenate([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth),
                                                     -np.cos(tilt)], 1)
        roll = _evaluate(self.roll, t, self.duration_s)[:, None]
        up = np.concatenate([np.cos(roll), np.sin(roll), np.zeros_like(roll)], 1)
        R = look_rotation(target - position, up)
        if self.gaze is not None:
            room = np.clip(self.half_angle_rad - np.arctan(self.board_radius_mm / d), 0.0, None)
            pan_tilt = _evaluate(self.gaze, t, self.duration_s) * room
            turn = np.concatenate([pan_tilt[:, 1:2], pan_tilt[:, :1], np.zeros((len(t), 1))], 1)
            R = R @ geometry.rotvec_to_matrix(turn)
        return geometry.from_rt(R, position)


def board_motion(rng: np.random.Generator, duration_s: float, centre: np.ndarray, board_extent_mm: np.ndarray,
                 distance_mm: tuple[float, float], knot_s: float = 0.7, max_tilt_deg: float = 55.0,
                 sweep: tuple[float, float] | None = None) -> BoardMotion:
    """A random calibration wiggle (see ``BoardMotion``) between the given distances from the board centre.

    ``sweep = (half_angle_rad, board_radius_mm)`` adds the gaze sweep over the field of view (controls circling the
    rim, drawn after every other control so the rest of the wiggle is the same with or without it).
    """
    n = max(6, int(round(duration_s / knot_s)) + 3)
    distance = rng.uniform(*distance_mm, n)
    tilt = np.deg2rad(rng.uniform(5.0, max_tilt_deg, n))
    azimuth = np.cumsum(rng.uniform(0.6, 1.6, n) * rng.choice([-1, 1], n)) + rng.uniform(0, 2 * np.pi)
    target = rng.uniform(-0.5, 0.5, (n, 2)) * np.asarray(board_extent_mm)[None, :2]
    roll = np.cumsum(rng.normal(0, 0.5, n)) + rng.uniform(0, 2 * np.pi)
    gaze = None
    if sweep is not None:
        # Half as many controls as the wiggle (a slower sweep, little added motion blur), circling the rim as a
        # calibration protocol asks (0.6-1 rad a control: a smoothed circle of controls at 1.05 stays near 0.95 of
        # the room), every fourth control back near the centre.
        m = max(4, n // 2)
        angle = np.cumsum(rng.uniform(0.6, 1.0, m)) + rng.uniform(0, 2 * np.pi)
        radius = np.where(np.arange(m) % 4 == 3, 0.3, 1.05)
        gaze = bspline_curve(np.stack([radius * np.cos(angle), radius * np.sin(angle)], 1), duration_s)
    return BoardMotion(bspline_curve(distance, duration_s), bspline_curve(np.stack([tilt, azimuth], 1), duration_s),
                       bspline_curve(target, duration_s), bspline_curve(roll, duration_s),
                       np.asarray(centre, dtype=np.float64), duration_s, gaze, *(sweep or (0.0, 0.0)))


def image_motion_px(camera_K: np.ndarray, T_world_camera_a: np.ndarray, T_world_camera_b: np.ndarray,
                    depth_mm: float) -> tuple[float, float]:
    """Image-plane displacement (du, dv) of the point ``depth_mm`` ahead of the image centre between two poses
    (pinhole approximation, used only to size motion blur)."""
    point_a = np.array([0.0, 0.0, depth_mm])
    point_world = geometry.apply(T_world_camera_a, point_a)
    point_b = geometry.apply(geometry.invert(T_world_camera_b), point_world)
    if point_b[2] <= 1e-3:
        return (0.0, 0.0)
    f = 0.5 * (camera_K[0, 0] + camera_K[1, 1])
    return (float(f * point_b[0] / point_b[2]), float(f * point_b[1] / point_b[2]))


def _sinus_arc(rng: np.random.Generator, n: int, knot_s: float, s_lo: float, s_hi: float,
               bursts: float) -> tuple[np.ndarray, np.ndarray]:
    """Arc-length controls of a handheld sinus pass: enter near the nostril, advance (slowly, with pauses and
    short back-and-forth explorations), then withdraw over the last quarter; ``bursts`` is the chance per knot of a
    fast move. Returns the controls and the per-knot fast-move flags."""
    arc = np.empty(n)
    arc[0] = rng.uniform(s_lo, s_lo + 0.25 * (s_hi - s_lo))
    fast = np.zeros(n, bool)
    withdraw_from = int(n * rng.uniform(0.65, 0.85))
    i = 1
    while i < n:
        mode = rng.choice(["move", "pause", "explore"], p=[0.6, 0.2, 0.2])
        if mode == "pause":
            k = min(n - i, int(rng.integers(2, 5)))
            arc[i:i + k] = arc[i - 1]
            i += k
            continue
        direction = -1.0 if i >= withdraw_from else (1.0 if mode == "move" else rng.choice([-1.0, 1.0]))
        fast[i] = rng.random() < bursts
        speed = rng.uniform(25.0, 45.0) if fast[i] else rng.uniform(3.0, 10.0)
        arc[i] = np.clip(arc[i - 1] + direction * speed * knot_s, s_lo, s_hi)
        i += 1
    return arc, fast


def sinus_motion(rng: np.random.Generator, scene: Scene, duration_s: float, knot_s: float = 0.35,
                 clearance_mm: float = 0.8, bursts: float = 0.05) -> PassageMotion:
    """A handheld sinus-endoscopy pass along ``scene.main``: enter, advance and explore close to one wall with the
    optic looking obliquely at it (45-68 deg off the passage, so the cavity ahead is mostly out of view), pause,
    withdraw; ``bursts`` is the share of fast moves (challenge sequences raise it). The lens keeps ``clearance_mm``
    from the wall at every instant (checked; the offset toward the wall shrinks until it does)."""
    centerline = CenterlineSpline.of(scene.main)
    n = max(6, int(round(duration_s / knot_s)) + 3)
    arc, fast = _sinus_arc(rng, n, knot_s, 2.0, centerline.length_mm - 8.0, bursts)
    # Gaze: a slowly drifting oblique direction (elevation toward the turbinates or floor, azimuth toward the
    # septum or lateral wall); fast moves also swing the gaze. The drift is slow because a rigid scope pivots in
    # the nostril: real sinus video turns about 0.6 deg per 8 frames (median; issue 12), and these steps give a
    # median of about 2.4 deg per 8 frames at 30 fps (3.3 deg on challenge sequences), docs/tuning.md.
    # The scope hugs one side of the passage (a steady offset toward a wall, with a small wobble) and mostly looks
    # at that wall: sinus video is mostly close, oblique views of the mucosa a few mm away.
    side = rng.uniform(0, 2 * np.pi)
    heading = side + rng.normal(0, 0.5) + np.cumsum(rng.normal(0, GAZE_STEP_RAD["heading"], n))
    tilt = np.clip(rng.uniform(*GAZE_TILT) + np.cumsum(rng.normal(0, GAZE_STEP_RAD["tilt"], n)), 0.45, 2.5)
    heading[fast] += rng.normal(0, GAZE_STEP_RAD["burst"], int(fast.sum()))
    look = np.stack([tilt * np.cos(heading), tilt * np.sin(heading)], 1)
    roll = np.cumsum(rng.normal(0, GAZE_STEP_RAD["roll"], n)) + rng.uniform(0, 2 * np.pi)
    roll[fast] += rng.normal(0, GAZE_STEP_RAD["burst_roll"], int(fast.sum()))
    narrowest = float(np.min(scene.main.radius))
    hug = np.array([np.cos(side), np.sin(side)])[None, :] + WALL_WOBBLE * rng.uniform(-1, 1, (n, 2))
    for scale in HUG_SHARE * np.array([1.0, 0.75, 0.5, 0.25, 0.0]):
        lateral = hug * scale * narrowest
        motion = PassageMotion(centerline, bspline_curve(arc, duration_s), bspline_curve(lateral, duration_s),
                               bspline_curve(look, duration_s), bspline_curve(roll, duration_s), duration_s,
                               AXIS_SPAN_MM)
        centres = motion.pose(np.linspace(0, duration_s, int(duration_s * 60) + 1))[:, :3, 3]
        if np.min(scene.sample_field(centres)) > clearance_mm:
            return motion
    raise EndoError("the simulated nasal cavity is too narrow for the scope with this seed; choose another seed")
