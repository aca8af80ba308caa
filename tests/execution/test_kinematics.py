"""Forward kinematics from the DH table and inverse kinematics with restarts, verified by FK."""

from __future__ import annotations

import math

import numpy as np
import pytest

from velvet.errors import ConfigError
from velvet.execution.arm import GRIPPER_LINK_NAME, ArmConfig, load_robot
from velvet.execution.kinematics import (HALF_TURN_ABOUT_APPROACH, IKConfig, dh_frames, fk_flange, fk_gripper,
                                         grasp_twins, jacobian_gripper, pose_error, solve_ik, urdf_link_frames,
                                         wrist_reach_bounds, wrist_reach_m)
from velvet.geometry import from_rotvec, rotation_distance

pybullet = pytest.importorskip("pybullet")

#: The issue's acceptance for IK: 1 mm / 0.5 deg.
POSITION_TOLERANCE_M = 1e-3
ORIENTATION_TOLERANCE_RAD = math.radians(0.5)
#: pybullet's link frames agree with the DH kinematics to ~1e-7 m (test_arm.py); the IK's
#: tolerance plus that.
PYBULLET_FK_SLACK_M = 1e-6
#: Central differences with h = 1e-6 rad on a ~1 m arm: truncation ~1e-12, rounding ~1e-10.
JACOBIAN_TOLERANCE = 1e-7
#: Reachable targets drawn per test (each takes ~5-20 ms).
N_TARGETS = 30

CONFIG = ArmConfig()


@pytest.fixture(scope="module")
def arm():
    client = pybullet.connect(pybullet.DIRECT)
    try:
        T_world_base = np.eye(4)
        T_world_base[:3, 3] = (-0.3, 0.1, 0.02)  # off the origin, so base/world mix-ups show
        yield load_robot(client, config=CONFIG, T_world_base=T_world_base)
    finally:
        pybullet.disconnect(client)


def test_batched_forward_kinematics_equals_one_by_one():
    rng = np.random.default_rng(3)
    q = rng.uniform(CONFIG.lower, CONFIG.upper, size=(4, 5, 7))
    batched = fk_gripper(CONFIG, q)
    assert batched.shape == (4, 5, 4, 4)
    for index in np.ndindex(4, 5):
        np.testing.assert_allclose(batched[index], fk_gripper(CONFIG, q[index]), atol=1e-14)
    np.testing.assert_allclose(fk_flange(CONFIG, q), dh_frames(CONFIG, q)[..., 7, :, :], atol=1e-14)
    assert urdf_link_frames(CONFIG, q).shape == (4, 5, 7, 4, 4)
    with pytest.raises(ConfigError):
        fk_gripper(CONFIG, np.zeros(6))


def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(4)
    h = 1e-6
    for q in rng.uniform(CONFIG.lower, CONFIG.upper, size=(5, 7)):
        J, T = jacobian_gripper(CONFIG, q)
        np.testing.assert_allclose(T, fk_gripper(CONFIG, q), atol=1e-14)
        for i in range(7):
            dq = np.zeros(7)
            dq[i] = h
            Tp, Tm = fk_gripper(CONFIG, q + dq), fk_gripper(CONFIG, q - dq)
            v = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
            # Angular velocity: vee of (dR/dq) R^T.
            W = (Tp[:3, :3] - Tm[:3, :3]) / (2 * h) @ T[:3, :3].T
            w = np.array([W[2, 1], W[0, 2], W[1, 0]])
            np.testing.assert_allclose(J[:3, i], v, atol=JACOBIAN_TOLERANCE)
            np.testing.assert_allclose(J[3:, i], w, atol=JACOBIAN_TOLERANCE)


def test_ik_reaches_random_reachable_targets_and_pybullet_agrees(arm):
    rng = np.random.default_rng(5)
    before = arm.joint_positions()
    failures = []
    for q_true in rng.uniform(CONFIG.lower, CONFIG.upper, size=(N_TARGETS, 7)):
        T_world_target = arm.T_world_base @ fk_gripper(CONFIG, q_true)
        result = solve_ik(arm, T_world_target, rng=rng)
        if not result.success:
            failures.append(result.message)
            continue
        assert result.reason == "ok"
        assert np.all(result.q >= CONFIG.lower) and np.all(result.q <= CONFIG.upper)
        assert result.position_error_m <= POSITION_TOLERANCE_M
        assert result.orientation_error_rad <= ORIENTATION_TOLERANCE_RAD
        # Verified independently of the DH code: pybullet's own forward kinematics of the answer.
        arm.set_joints(result.q)
        T = arm.link_pose(GRIPPER_LINK_NAME)
        _, position_error, orientation_error = pose_error(T_world_target, T)
        assert position_error <= POSITION_TOLERANCE_M + PYBULLET_FK_SLACK_M
        assert orientation_error <= ORIENTATION_TOLERANCE_RAD + 1e-6
        arm.set_joints(before)
    assert not failures, failures


def test_ik_restores_the_joint_state(arm):
    q0 = np.linspace(-0.5, 0.5, 7)
    arm.set_joints(q0)
    solve_ik(arm, arm.T_world_base @ fk_gripper(CONFIG, np.full(7, 0.2)), rng=np.random.default_rng(0))
    np.testing.assert_allclose(arm.joint_positions(), q0, atol=1e-12)


def test_ik_says_when_a_target_is_out_of_reach(arm):
    far = np.eye(4)
    far[:3, 3] = arm.T_world_base[:3, 3] + (1.5, 0.0, 0.3)
    result = solve_ik(arm, far, rng=np.random.default_rng(0))
    assert not result.success and result.reason == "out_of_reach" and result.q is None
    assert result.seeds == 0  # decided from the reach shell, no search
    near, reach = wrist_reach_bounds(CONFIG)
    assert reach == pytest.approx(0.79) and near == pytest.approx(math.sqrt(0.4**2 + 0.39**2 - 0.4 * 0.39))


def test_batched_wrist_reach_is_the_forward_kinematics_wrist_centre_and_decides_like_ik(arm):
    rng = np.random.default_rng(5)
    q = rng.uniform(np.array(CONFIG.lower) * 0.9, np.array(CONFIG.upper) * 0.9, (20, 7))
    T = arm.T_world_base[None] @ fk_gripper(CONFIG, q)
    # the wrist centre is where joints 5-7 meet: its distance from the shoulder (joint 2's axis) is the
    # triangle of the upper arm, the forearm and joint 4's bend
    a, b = CONFIG.upper_arm_m, CONFIG.forearm_m
    expected = np.sqrt(a * a + b * b + 2 * a * b * np.cos(q[:, 3]))
    np.testing.assert_allclose(wrist_reach_m(arm, T), expected, atol=1e-9)
    far = np.eye(4)
    far[:3, 3] = arm.T_world_base[:3, 3] + (1.5, 0.0, 0.3)
    assert wrist_reach_m(arm, far) > wrist_reach_bounds(CONFIG)[1]
    assert solve_ik(arm, far, rng=np.random.default_rng(0)).reason == "out_of_reach"


def test_ik_reports_a_pose_inside_the_shell_but_beyond_the_joint_limits(arm):
    # The wrist centre 0.6 m straight below the shoulder: within the 0.395-0.79 m shell, but joint 2
    # (+-120 deg) and the elbow bend (+-120 deg, 40 deg of it at the shoulder for 0.6 m) tilt the
    # shoulder-to-wrist line at most 160 deg from up.
    wrist = np.array([0.0, 0.0, 0.3105 - 0.6])
    T_base_flange = np.diag([1.0, -1.0, -1.0, 1.0])  # flange z pointing down
    T_base_flange[:3, 3] = wrist + CONFIG.flange_m * T_base_flange[:3, 2]
    T_base_gripper = T_base_flange @ CONFIG.T_flange_gripper
    result = solve_ik(arm, arm.T_world_base @ T_base_gripper, rng=np.random.default_rng(1),
                      config=IKConfig(restarts=8))
    assert not result.success and result.reason == "no_solution"
    assert result.position_error_m > POSITION_TOLERANCE_M
    assert result.seeds == 9


def test_ik_reports_converged_solutions_rejected_by_the_validity_test(arm):
    T = arm.T_world_base @ fk_gripper(CONFIG, np.full(7, 0.3))
    result = solve_ik(arm, T, rng=np.random.default_rng(2), config=IKConfig(restarts=3), is_valid=lambda q: False)
    assert not result.success and result.reason == "invalid"
    assert result.position_error_m <= POSITION_TOLERANCE_M  # its q did reach the pose


def test_grasp_twins_are_a_half_turn_about_the_approach_axis():
    T = from_rotvec([0.3, -0.2, 1.1], [0.5, 0.1, 0.3])
    twins = grasp_twins(T)
    np.testing.assert_allclose(twins[0], T)
    np.testing.assert_allclose(twins[1][:3, 1], T[:3, 1])  # same approach direction
    np.testing.assert_allclose(twins[1][:3, 0], -T[:3, 0])  # closing axis flipped
    np.testing.assert_allclose(twins[1][:3, 3], T[:3, 3])
    assert rotation_distance(twins[0], twins[1]) == pytest.approx(math.pi)
    np.testing.assert_allclose(HALF_TURN_ABOUT_APPROACH @ HALF_TURN_ABOUT_APPROACH, np.eye(4))
    # With the current wrist orientation the twin needing less rotation comes first.
    current = twins[1] @ from_rotvec([0.0, 0.1, 0.0])
    ordered = grasp_twins(T, current)
    np.testing.assert_allclose(ordered[0], twins[1])
    assert rotation_distance(ordered[0], current) < rotation_distance(ordered[1], current)
