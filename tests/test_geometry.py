"""Property tests of the SE(3) helpers (hypothesis) plus analytic spot checks."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from velvet import geometry

#: float64 round-off after a handful of 4x4 products and trig evaluations.
ATOL = 1e-9
#: exp/log and quaternion conversions go through sqrt/arccos: a little looser.
ATOL_TRIG = 1e-7
#: Rotation angles kept this far below pi: at pi the rotation vector's sign is ambiguous.
ANGLE_MARGIN = 1e-3

finite = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False, allow_infinity=False)
vectors = st.tuples(finite, finite, finite).map(np.array)


@st.composite
def rotvecs(draw, max_angle=np.pi - ANGLE_MARGIN):
    """Rotation vectors with an angle in [0, max_angle]."""
    axis = draw(st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 3).filter(lambda a: np.linalg.norm(a) > 0.1))
    angle = draw(st.floats(0.0, max_angle, allow_nan=False))
    axis = np.asarray(axis) / np.linalg.norm(axis)
    return axis * angle


@st.composite
def transforms(draw):
    return geometry.from_rotvec(draw(rotvecs()), draw(vectors))


@st.composite
def unit_quats_xyzw(draw):
    q = np.asarray(draw(st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 4).filter(lambda v: np.linalg.norm(v) > 0.1)))
    return q / np.linalg.norm(q)


points = st.lists(vectors, min_size=1, max_size=5).map(np.stack)

#: 40 examples per property keep this file at a few seconds; no deadline (the machine is shared);
#: derandomised so that every run (and CI) checks the same examples.
FAST = settings(max_examples=40, deadline=None, derandomize=True)


@FAST
@given(transforms())
def test_invert_is_the_inverse(T_a_b):
    T_b_a = geometry.invert(T_a_b)
    np.testing.assert_allclose(T_b_a @ T_a_b, np.eye(4), atol=ATOL)
    np.testing.assert_allclose(T_a_b @ T_b_a, np.eye(4), atol=ATOL)
    np.testing.assert_allclose(geometry.invert(T_b_a), T_a_b, atol=ATOL)
    np.testing.assert_allclose(T_b_a, np.linalg.inv(T_a_b), atol=ATOL)
    assert geometry.is_transform(T_b_a)


@FAST
@given(st.lists(transforms(), min_size=2, max_size=4))
def test_invert_of_a_stack_matches_each(stack):
    stack = np.stack(stack)
    inverted = geometry.invert(stack)
    for T, T_inv in zip(stack, inverted):
        np.testing.assert_allclose(T_inv, geometry.invert(T), atol=ATOL)


@FAST
@given(transforms(), transforms(), points)
def test_frame_cancellation(T_a_b, T_b_c, points_c):
    """T_a_c = T_a_b @ T_b_c maps c-points the same as going through b."""
    T_a_c = geometry.compose(T_a_b, T_b_c)
    via_b = geometry.transform_points(T_a_b, geometry.transform_points(T_b_c, points_c))
    np.testing.assert_allclose(geometry.transform_points(T_a_c, points_c), via_b, atol=ATOL_TRIG)
    # And back: T_c_a = T_c_b @ T_b_a.
    T_c_a = geometry.compose(geometry.invert(T_b_c), geometry.invert(T_a_b))
    np.testing.assert_allclose(T_c_a, geometry.invert(T_a_c), atol=ATOL_TRIG)


@FAST
@given(transforms(), transforms(), transforms())
def test_compose_is_associative_and_has_identity(A, B, C):
    np.testing.assert_allclose(geometry.compose(A, B, C), (A @ B) @ C, atol=ATOL_TRIG)
    np.testing.assert_allclose(geometry.compose(A, geometry.identity()), A, atol=0)
    np.testing.assert_allclose(geometry.compose(), np.eye(4), atol=0)


@FAST
@given(unit_quats_xyzw(), vectors)
def test_quaternion_xyzw_round_trip(q_xyzw, t):
    T = geometry.from_quat_xyzw(q_xyzw, t)
    back = geometry.to_quat_xyzw(T)
    assert back[3] >= 0
    # q and -q are the same rotation: compare up to sign.
    sign = np.sign(np.dot(back, q_xyzw)) or 1.0
    np.testing.assert_allclose(back, sign * q_xyzw, atol=ATOL_TRIG)
    np.testing.assert_allclose(geometry.translation_of(T), t, atol=0)
    assert geometry.is_transform(T)


@FAST
@given(unit_quats_xyzw())
def test_quaternion_wxyz_is_xyzw_reordered(q_xyzw):
    q_wxyz = np.roll(q_xyzw, 1)
    T = geometry.from_quat_wxyz(q_wxyz)
    np.testing.assert_allclose(T, geometry.from_quat_xyzw(q_xyzw), atol=ATOL)
    np.testing.assert_allclose(geometry.to_quat_wxyz(T), np.roll(geometry.to_quat_xyzw(T), 1), atol=ATOL)
    back = geometry.to_quat_wxyz(T)
    sign = np.sign(np.dot(back, q_wxyz)) or 1.0
    np.testing.assert_allclose(back, sign * q_wxyz, atol=ATOL_TRIG)


def test_quaternion_order_analytic():
    """90 degrees about z: xyzw = (0, 0, s, c) maps x to y; the same numbers read as wxyz do not."""
    s = c = np.sqrt(0.5)
    T = geometry.from_quat_xyzw([0.0, 0.0, s, c])
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=ATOL)
    np.testing.assert_allclose(geometry.from_quat_wxyz([c, 0.0, 0.0, s]), T, atol=ATOL)
    assert not np.allclose(geometry.from_quat_wxyz([0.0, 0.0, s, c]), T, atol=1e-3)


@FAST
@given(rotvecs(), vectors)
def test_rotvec_round_trip(rotvec, t):
    T = geometry.from_rotvec(rotvec, t)
    np.testing.assert_allclose(geometry.to_rotvec(T), rotvec, atol=ATOL_TRIG)
    assert geometry.rotation_angle(geometry.rotation_of(T)) == pytest.approx(np.linalg.norm(rotvec), abs=ATOL_TRIG)


def _twist_matrix(twist):
    W = np.zeros((4, 4))
    W[:3, :3] = geometry.skew(twist[:3])
    W[:3, 3] = twist[3:]
    return W


@FAST
@given(rotvecs(), vectors)
def test_exp_matches_the_matrix_exponential(omega, v):
    twist = np.concatenate([omega, v])
    np.testing.assert_allclose(geometry.exp_se3(twist), scipy.linalg.expm(_twist_matrix(twist)), atol=ATOL_TRIG)


@FAST
@given(rotvecs(), vectors)
def test_log_inverts_exp(omega, v):
    twist = np.concatenate([omega, v])
    T = geometry.exp_se3(twist)
    np.testing.assert_allclose(geometry.log_se3(T), twist, atol=1e-6)
    np.testing.assert_allclose(geometry.exp_se3(geometry.log_se3(T)), T, atol=ATOL_TRIG)


def test_exp_log_small_angle_branch():
    twist = np.array([1e-12, -2e-12, 0.0, 0.1, -0.2, 0.3])
    T = geometry.exp_se3(twist)
    np.testing.assert_allclose(geometry.translation_of(T), twist[3:], atol=1e-12)
    np.testing.assert_allclose(geometry.log_se3(T), twist, atol=1e-12)
    np.testing.assert_allclose(geometry.exp_se3(np.zeros(6)), np.eye(4), atol=0)


@FAST
@given(transforms(), transforms())
def test_interpolation_endpoints_and_midpoint(T0, T1):
    np.testing.assert_allclose(geometry.interpolate(T0, T1, 0.0), T0, atol=ATOL_TRIG)
    np.testing.assert_allclose(geometry.interpolate(T0, T1, 1.0), T1, atol=ATOL_TRIG)
    mid = geometry.interpolate(T0, T1, 0.5)
    assert geometry.is_transform(mid)
    half = geometry.rotation_distance(T0, T1) / 2
    assert geometry.rotation_distance(T0, mid) == pytest.approx(half, abs=1e-6)
    assert geometry.rotation_distance(mid, T1) == pytest.approx(half, abs=1e-6)
    np.testing.assert_allclose(geometry.translation_of(mid),
                               (geometry.translation_of(T0) + geometry.translation_of(T1)) / 2, atol=ATOL)
    stack = geometry.interpolate(T0, T1, np.array([0.0, 0.5, 1.0]))
    assert stack.shape == (3, 4, 4)
    np.testing.assert_allclose(stack[1], mid, atol=ATOL)


def test_interpolate_clamps_outside_the_endpoints():
    T0 = geometry.from_rotvec([0, 0, 0.2], [0, 0, 0])
    T1 = geometry.from_rotvec([0, 0, 1.0], [1, 0, 0])
    np.testing.assert_allclose(geometry.interpolate(T0, T1, 1.5), T1, atol=ATOL)
    np.testing.assert_allclose(geometry.interpolate(T0, T1, -0.5), T0, atol=ATOL)


def test_interpolate_rotation_about_one_axis_is_linear_in_angle():
    T0 = geometry.from_rotvec([0, 0, 0.2])
    T1 = geometry.from_rotvec([0, 0, 1.0])
    T = geometry.interpolate(T0, T1, 0.25)
    np.testing.assert_allclose(geometry.to_rotvec(T), [0, 0, 0.4], atol=ATOL)


@FAST
@given(vectors, vectors)
def test_look_at_points_the_optical_axis_at_the_target(eye, offset):
    distance = np.linalg.norm(offset)
    assume(distance > 1e-2 and np.linalg.norm(np.cross(offset / distance, [0, 0, 1])) > 1e-2)
    T_world_camera = geometry.look_at(eye, eye + offset)
    assert geometry.is_transform(T_world_camera)
    target_camera = geometry.transform_points(geometry.invert(T_world_camera), (eye + offset)[None])[0]
    np.testing.assert_allclose(target_camera[:2], 0.0, atol=1e-6)
    assert target_camera[2] == pytest.approx(distance, rel=1e-9)
    # Image "up" (-y of the OpenCV camera) has a positive component along world +z.
    assert (T_world_camera[:3, :3] @ [0, -1, 0])[2] > 0


def test_look_at_rejects_up_parallel_to_the_view():
    with pytest.raises(ValueError, match="parallel"):
        geometry.look_at([0, 0, 1], [0, 0, 0])


def test_is_transform_rejects_non_rigid():
    T = np.eye(4)
    T[0, 0] = 1.1
    assert not geometry.is_transform(T)
    reflection = np.diag([1.0, 1.0, -1.0, 1.0])
    assert not geometry.is_transform(reflection)
    assert not geometry.is_transform(np.eye(3))


def test_rotation_angle_near_pi_is_accurate():
    angle = np.pi - 1e-9
    assert geometry.rotation_angle(geometry.from_rotvec([angle, 0, 0])[:3, :3]) == pytest.approx(angle, abs=1e-7)


def test_look_at_roll_turns_the_image_about_the_optical_axis():
    eye, target = np.array([0.3, -0.4, 0.6]), np.zeros(3)
    plain = geometry.look_at(eye, target)
    rolled = geometry.look_at(eye, target, roll_rad=np.pi / 2)
    # the optical axis and the position stay; image x turns into image y (a quarter turn)
    np.testing.assert_allclose(rolled[:3, 2], plain[:3, 2], atol=1e-12)
    np.testing.assert_allclose(rolled[:3, 3], eye, atol=1e-12)
    np.testing.assert_allclose(rolled[:3, 0], plain[:3, 1], atol=1e-12)
    np.testing.assert_allclose(rolled[:3, 1], -plain[:3, 0], atol=1e-12)
    assert geometry.is_transform(rolled)


# geometry.py converts rotations with numpy alone (scipy.spatial costs 0.4 s of import per
# command); scipy's Rotation is the independent reference here.

@FAST
@given(rotvecs(max_angle=np.pi), st.integers(0, 3))
def test_rotation_conversions_match_scipy(rotvec, _):
    from scipy.spatial.transform import Rotation

    reference = Rotation.from_rotvec(rotvec)
    R = geometry.rotvec_to_matrix(rotvec)
    np.testing.assert_allclose(R, reference.as_matrix(), atol=ATOL)
    q = geometry.matrix_to_quat_xyzw(R)
    q_ref = reference.as_quat()
    q_ref = -q_ref if q_ref[3] < 0 else q_ref
    if abs(q_ref[3]) > 1e-6:  # at w = 0 (angle pi) q and -q are both valid
        np.testing.assert_allclose(q, q_ref, atol=ATOL_TRIG)
    np.testing.assert_allclose(geometry.quat_xyzw_to_matrix(q), R, atol=ATOL)
    if np.linalg.norm(rotvec) < np.pi - ANGLE_MARGIN:
        np.testing.assert_allclose(geometry.matrix_to_rotvec(R), reference.as_rotvec(), atol=ATOL_TRIG)


def test_rotation_conversions_are_batched_and_exact_on_analytic_cases():
    angles = np.array([0.0, 1e-9, 1e-4, 0.5, np.pi / 2, np.pi - 1e-6])
    axes = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -1, 1], [0, 1, 1]], dtype=float)
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    rotvec = axes * angles[:, None]
    R = geometry.rotvec_to_matrix(rotvec)
    assert R.shape == (6, 3, 3)
    for k in range(6):  # each element equals the single-rotation call
        np.testing.assert_allclose(R[k], geometry.rotvec_to_matrix(rotvec[k]), atol=0)
    np.testing.assert_allclose(geometry.matrix_to_rotvec(R), rotvec, atol=1e-9)
    # a half turn about z: q = (0, 0, 1, 0), exactly
    half_turn = np.diag([-1.0, -1.0, 1.0])
    np.testing.assert_allclose(np.abs(geometry.matrix_to_quat_xyzw(half_turn)), [0, 0, 1, 0], atol=1e-15)
    assert np.linalg.norm(geometry.matrix_to_rotvec(half_turn)) == pytest.approx(np.pi, abs=1e-12)
    with pytest.raises(ValueError, match="quat_xyzw"):
        geometry.quat_xyzw_to_matrix(np.zeros(4))


def test_log_se3_and_skew_are_batched():
    rng = np.random.default_rng(0)
    twists = np.concatenate([rng.normal(scale=1.0, size=(5, 3)), rng.normal(size=(5, 3))], axis=1)
    twists[0, :3] = 0.0  # the small-angle branch inside a batch
    stack = np.stack([geometry.exp_se3(x) for x in twists])
    logs = geometry.log_se3(stack)
    assert logs.shape == (5, 6)
    for k in range(5):
        np.testing.assert_allclose(logs[k], geometry.log_se3(stack[k]), atol=1e-12)
    np.testing.assert_allclose(logs, twists, atol=1e-9)
    W = geometry.skew(twists[:, 3:])
    np.testing.assert_allclose(W @ twists[:, :3, None], np.cross(twists[:, 3:], twists[:, :3])[..., None], atol=1e-12)
