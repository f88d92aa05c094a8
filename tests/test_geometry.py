"""Round trips and known-answer checks for endocal.geometry (property tests with hypothesis)."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from endocal import geometry as g

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
rotvecs = st.lists(st.floats(-3.0, 3.0, allow_nan=False), min_size=3, max_size=3).filter(
    lambda v: 1e-6 < np.linalg.norm(v) < np.pi - 1e-3
)
translations = st.lists(finite, min_size=3, max_size=3)


def random_transforms(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return g.from_rt(Rotation.random(n, random_state=seed).as_matrix(), rng.normal(0, 100, (n, 3)))


@settings(max_examples=200, deadline=None)
@given(rotvecs, translations)
def test_pose6d_round_trip(rotvec, t):
    v = np.array(rotvec + t)
    assert np.allclose(g.matrix_to_pose6d(g.pose6d_to_matrix(v)), v, atol=1e-9, rtol=0)


@settings(max_examples=200, deadline=None)
@given(rotvecs, translations)
def test_invert_and_compose(rotvec, t):
    T = g.pose6d_to_matrix(np.array(rotvec + t))
    assert np.allclose(g.compose(T, g.invert(T)), np.eye(4), atol=1e-9)
    assert np.allclose(g.invert(g.invert(T)), T, atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(rotvecs)
def test_quaternion_round_trip_is_scalar_first(rotvec):
    R = g.rotvec_to_matrix(np.array(rotvec))
    q = g.matrix_to_quat(R)
    assert q[0] >= 0
    assert np.isclose(np.cos(np.linalg.norm(rotvec) / 2), q[0], atol=1e-9)
    assert np.allclose(g.quat_to_matrix(q), R, atol=1e-9)
    assert np.allclose(g.quat_to_matrix(3.0 * q), R, atol=1e-9)  # renormalised on load


def test_rotations_match_closed_forms():
    # Independent of scipy, which the conversions wrap: Rodrigues' formula for rotation vectors and the Hamilton
    # product q (0, v) q* for scalar-first quaternions, near identity and near pi too.
    rng = np.random.default_rng(3)
    axes = rng.normal(size=(64, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[1e-9, 1e-4, np.pi - 1e-6, np.pi], rng.uniform(0, np.pi, 60)])
    for axis, angle in zip(axes, angles, strict=True):
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        rodrigues = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
        assert np.allclose(g.rotvec_to_matrix(axis * angle), rodrigues, atol=1e-12)
        assert np.isclose(g.geodesic_angle(rodrigues), angle, atol=1e-9)
        q = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])
        v = rng.normal(size=3)
        u = q[1:]
        hamilton = v + 2 * q[0] * np.cross(u, v) + 2 * np.cross(u, np.cross(u, v))  # q (0, v) q*, expanded
        assert np.allclose(g.quat_to_matrix(q) @ v, hamilton, atol=1e-12)
        assert np.allclose(g.quat_to_matrix(-q), g.quat_to_matrix(q), atol=1e-12)


def test_quaternion_zero_or_nan_is_refused():
    for bad in ([0, 0, 0, 0], [np.nan, 0, 0, 1]):
        try:
            g.quat_to_matrix(np.array(bad, float))
        except ValueError:
            continue
        raise AssertionError(f"{bad} accepted as a rotation")


def test_geodesic_angle_known_values():
    for angle in (0.0, 1e-8, 0.3, np.pi / 2, np.pi - 1e-7):
        R = g.rotvec_to_matrix(np.array([0.0, 0.0, angle]))
        assert abs(g.geodesic_angle(R) - angle) < 1e-9
    T = random_transforms(5)
    assert np.allclose(g.geodesic_angle(T, T), 0.0, atol=1e-9)


def test_steps_and_anchor_round_trip():
    T_tracker_camera = random_transforms(12, seed=3)
    T_anchor_camera = g.anchor(T_tracker_camera)
    assert np.allclose(T_anchor_camera[0], np.eye(4), atol=1e-12)
    steps = g.steps_from_poses(T_anchor_camera)
    assert np.allclose(g.poses_from_steps(np.eye(4), steps), T_anchor_camera, atol=1e-9)


def test_apply_matches_matrix_product():
    T = random_transforms(1)[0]
    p = np.random.default_rng(1).normal(size=(7, 3))
    ph = np.c_[p, np.ones(7)] @ T.T
    assert np.allclose(g.apply(T, p), ph[:, :3], atol=1e-12)


def test_umeyama_recovers_known_sim3_exactly():
    rng = np.random.default_rng(7)
    src = rng.normal(0, 50, (40, 3))
    R = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix()
    truth = g.Sim3(2.37, R, np.array([10.0, -4.0, 250.0]))
    est = g.umeyama(src, truth.apply_points(src))
    assert abs(est.scale - truth.scale) < 1e-9
    assert np.allclose(est.R, truth.R, atol=1e-9)
    assert np.allclose(est.t, truth.t, atol=1e-9)
    se3 = g.umeyama(src, g.Sim3(1.0, R, truth.t).apply_points(src), with_scale=False)
    assert se3.scale == 1.0 and np.allclose(se3.R, R, atol=1e-9)


def test_umeyama_refuses_collinear_points():
    line = np.outer(np.arange(10.0), [1.0, 2.0, 3.0])
    try:
        g.umeyama(line, line + 1)
    except ValueError as err:
        assert "collinear" in str(err)
    else:
        raise AssertionError("collinear points accepted")


def test_is_rigid_rejects_left_handed():
    T = np.eye(4)
    T[0, 0] = -1
    assert not g.is_rigid(T)
    assert g.is_rigid(random_transforms(4))


def test_nearest_rotation_projects_rounded_and_reflected_matrices():
    rng = np.random.default_rng(7)
    R = g.rotvec_to_matrix(rng.normal(size=(20, 3)))
    noisy = R + 1e-5 * rng.normal(size=R.shape)
    out = g.nearest_rotation(noisy)
    assert g.is_rigid(g.from_rt(out, np.zeros(3)), 1e-12)
    assert np.abs(out - R).max() < 1e-4
    np.testing.assert_allclose(g.nearest_rotation(R), R, atol=1e-12)
    flipped = R.copy()
    flipped[:, :, 2] *= -1  # a reflection: the closest ROTATION still has det +1
    assert np.allclose(np.linalg.det(g.nearest_rotation(flipped)), 1.0)
