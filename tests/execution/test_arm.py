"""The KUKA LWR 4+ URDF written from the DH table, with the Velvet Fingers on its flange."""

from __future__ import annotations

import math

import numpy as np
import pytest

from velvet.errors import ConfigError
from velvet.execution.arm import (ARM_JOINT_NAMES, ARM_LINK_NAMES, FLANGE_LINK_NAME, GRIPPER_LINK_NAME, ArmConfig,
                                  ArmController, LoadedArm, RobotLogger, arm_capsules, arm_urdf_text, capsule_mesh,
                                  load_robot, robot_link_meshes, robot_urdf_text)
from velvet.execution.kinematics import dh_frames, fk_gripper, urdf_link_frames
from velvet.grasping.gripper import FINGER_NAMES, link_frames

pybullet = pytest.importorskip("pybullet")

#: pybullet stores joint frames partly in single precision (relative ~1.2e-7): on the 1.2 m arm
#: that is ~1.5e-7 m; 1e-6 m / 1e-6 still catches any wrong offset, axis or sign.
FRAME_TOLERANCE_M = 1e-6
ROTATION_TOLERANCE = 1e-6
#: Float text in the URDF round-trips masses and limits exactly up to float32 storage in pybullet.
VALUE_TOLERANCE = 1e-6

CONFIG = ArmConfig()


@pytest.fixture(scope="module")
def arm():
    client = pybullet.connect(pybullet.DIRECT)
    try:
        yield load_robot(client, config=CONFIG)
    finally:
        pybullet.disconnect(client)


def _assert_pose(actual: np.ndarray, expected: np.ndarray) -> None:
    np.testing.assert_allclose(actual[:3, 3], expected[:3, 3], atol=FRAME_TOLERANCE_M)
    np.testing.assert_allclose(actual[:3, :3], expected[:3, :3], atol=ROTATION_TOLERANCE)


def test_pybullet_link_frames_match_the_dh_forward_kinematics(arm):
    rng = np.random.default_rng(11)
    for q in rng.uniform(CONFIG.lower, CONFIG.upper, size=(20, 7)):
        arm.set_joints(q)
        expected = urdf_link_frames(CONFIG, q)
        for i, name in enumerate(ARM_LINK_NAMES):
            _assert_pose(arm.link_pose(name), expected[i])
        _assert_pose(arm.link_pose(FLANGE_LINK_NAME), dh_frames(CONFIG, q)[7])
        T_base_gripper = fk_gripper(CONFIG, q)
        _assert_pose(arm.link_pose(GRIPPER_LINK_NAME), T_base_gripper)
        # The gripper's own links sit where the planning model puts them (fingers open, alpha = 0).
        fingers = link_frames(CONFIG.gripper, 0.0)
        for sign in (1, -1):
            name = f"{FINGER_NAMES[sign]}_distal"
            _assert_pose(arm.link_pose(name), T_base_gripper @ fingers[name])


def test_dh_table_gives_the_lwr_geometry_by_hand():
    # Stretched: the flange straight above the base at the sum of the link lengths, axes aligned.
    T = dh_frames(CONFIG, np.zeros(7))[7]
    _assert_pose(T, np.block([[np.eye(3), np.array([[0.0], [0.0], [0.3105 + 0.40 + 0.39 + 0.078]])],
                              [np.zeros((1, 3)), np.ones((1, 1))]]))
    # Joint 2 at +90 deg turns about z1 = -y (alpha_1 = +90 deg): the arm lies along -x at shoulder height.
    q = np.zeros(7)
    q[1] = math.pi / 2
    np.testing.assert_allclose(dh_frames(CONFIG, q)[7][:3, 3], [-(0.40 + 0.39 + 0.078), 0.0, 0.3105], atol=1e-12)
    # Joint 4 at 90 deg bends the forearm at the elbow: the wrist centre is 0.40 above the shoulder
    # and 0.39 to the side.
    q = np.zeros(7)
    q[3] = math.pi / 2
    wrist = dh_frames(CONFIG, q)[5][:3, 3]
    assert wrist[2] == pytest.approx(0.3105 + 0.40, abs=1e-12)
    assert math.hypot(wrist[0], wrist[1]) == pytest.approx(0.39, abs=1e-12)


def test_urdf_carries_the_limits_and_masses(arm):
    client = arm.client
    for i, name in enumerate(ARM_JOINT_NAMES):
        info = pybullet.getJointInfo(arm.body, arm.joint_index[name], physicsClientId=client)
        assert info[2] == pybullet.JOINT_REVOLUTE
        assert info[8] == pytest.approx(CONFIG.joint_lower_rad[i], abs=VALUE_TOLERANCE)
        assert info[9] == pytest.approx(CONFIG.joint_upper_rad[i], abs=VALUE_TOLERANCE)
        mass = pybullet.getDynamicsInfo(arm.body, arm.link_index[ARM_LINK_NAMES[i]], physicsClientId=client)[0]
        assert mass == pytest.approx(CONFIG.link_masses_kg[i], rel=VALUE_TOLERANCE)
    assert math.degrees(CONFIG.joint_upper_rad[0]) == pytest.approx(170.0)
    assert math.degrees(CONFIG.joint_upper_rad[1]) == pytest.approx(120.0)
    # Gripper joints keep the gripper model's names, so the gripper simulation finds them.
    for f in FINGER_NAMES.values():
        for joint in ("proximal_joint", "distal_joint", "proximal_belt_joint", "distal_belt_joint"):
            assert f"{f}_{joint}" in arm.joint_index


def test_arm_alone_loads_and_the_flange_is_a_frame(tmp_path):
    path = tmp_path / "arm.urdf"
    path.write_text(arm_urdf_text(CONFIG))
    client = pybullet.connect(pybullet.DIRECT)
    try:
        body = pybullet.loadURDF(str(path), useFixedBase=True, physicsClientId=client)
        assert pybullet.getNumJoints(body, physicsClientId=client) == 8  # 7 revolute + the fixed flange
        # pybullet gives a link without <inertial> 1 kg; the flange must weigh (next to) nothing.
        assert pybullet.getDynamicsInfo(body, 7, physicsClientId=client)[0] < 0.01
    finally:
        pybullet.disconnect(client)


def test_attach_wraps_a_body_loaded_elsewhere(tmp_path):
    path = tmp_path / "robot.urdf"
    path.write_text(robot_urdf_text(CONFIG))
    T_world_base = np.eye(4)
    T_world_base[:3, 3] = (0.2, -0.1, 0.05)
    client = pybullet.connect(pybullet.DIRECT)
    try:
        body = pybullet.loadURDF(str(path), basePosition=T_world_base[:3, 3].tolist(), useFixedBase=True,
                                 physicsClientId=client)
        arm = LoadedArm.attach(client, body, config=CONFIG, T_world_base=T_world_base)
        q = np.full(7, 0.3)
        arm.set_joints(q)
        np.testing.assert_allclose(arm.joint_positions(), q, atol=1e-12)
        _assert_pose(arm.link_pose(GRIPPER_LINK_NAME), T_world_base @ fk_gripper(CONFIG, q))
        with pytest.raises(ConfigError):  # a body that is not this robot
            LoadedArm.attach(client, pybullet.createMultiBody(0, physicsClientId=client), config=CONFIG,
                             T_world_base=T_world_base)
    finally:
        pybullet.disconnect(client)


def test_flange_disc_clears_the_forearm_at_the_joint_6_limits(arm):
    # The shapes are approximations; this is the claim arm.py makes about them: joint 6 reaches its
    # limits without links 5 and 7 touching (the gripper may, that is real).
    for q6 in (CONFIG.joint_lower_rad[5], CONFIG.joint_upper_rad[5]):
        q = np.zeros(7)
        q[5] = q6
        arm.set_joints(q)
        points = pybullet.getClosestPoints(arm.body, arm.body, 1.0, linkIndexA=arm.link_index["lwr_link_5"],
                                           linkIndexB=arm.link_index["lwr_link_7"], physicsClientId=arm.client)
        assert min(pt[8] for pt in points) > 0.0


def test_capsules_are_inside_the_link_lengths():
    capsules = {c.link: c for c in arm_capsules(CONFIG)}
    assert set(capsules) == {"lwr_base", *ARM_LINK_NAMES}
    # Odd links run along their own z up to the next joint; none reaches past it by more than a radius.
    for i, d in ((0, 0.3105), (2, 0.40), (4, 0.39), (6, 0.078)):
        c = capsules[ARM_LINK_NAMES[i]]
        assert c.end_link[2] <= d + 1e-12


def test_config_rejects_bad_values():
    with pytest.raises(ConfigError):
        ArmConfig(T_flange_gripper=np.diag([1.0, 1.0, 2.0, 1.0]))
    with pytest.raises(ConfigError):
        ArmConfig(dh_d_m=(0.1, 0.2))
    with pytest.raises(ConfigError):
        ArmConfig(joint_lower_rad=(1.0,) * 7, joint_upper_rad=(0.0,) * 7)


#: Joint tracking of a timed path under gravity at 240 Hz (measured 0.08 mrad, see ArmControlConfig).
TRACKING_TOLERANCE_RAD = 1e-3
TIME_STEP_S = 1.0 / 240.0


def test_controller_tracks_a_timed_path_under_gravity():
    from velvet.execution.motion import time_path

    client = pybullet.connect(pybullet.DIRECT)
    try:
        pybullet.setGravity(0.0, 0.0, -9.81, physicsClientId=client)
        pybullet.setTimeStep(TIME_STEP_S, physicsClientId=client)
        arm = load_robot(client, config=CONFIG)
        q0 = np.array([0.0, -0.6, 0.0, -1.6, 0.0, -0.94, 0.0])
        q1 = q0 + np.array([0.8, 0.3, 0.0, 0.3, 0.0, 0.0, 0.5])
        q2 = q1 + np.array([-0.2, 0.0, 0.4, 0.0, -0.3, 0.2, 0.0])
        arm.set_joints(q0)
        controller = ArmController(arm, time_step_s=TIME_STEP_S)
        for _ in range(120):  # holding: gravity must not pull the arm away
            controller.before_step()
            pybullet.stepSimulation(physicsClientId=client)
        np.testing.assert_allclose(arm.joint_positions(), q0, atol=TRACKING_TOLERANCE_RAD)
        times, q = time_path(np.stack([q0, q1, q2]), joint_velocity_rad_s=CONFIG.joint_velocity_rad_s,
                             joint_acceleration_rad_s2=CONFIG.joint_acceleration_rad_s2, time_step_s=TIME_STEP_S)
        controller.follow(times, q)
        worst = 0.0
        while not controller.done:
            controller.before_step()
            pybullet.stepSimulation(physicsClientId=client)
            worst = max(worst, float(np.abs(arm.joint_positions() - controller.target).max()))
        assert worst < TRACKING_TOLERANCE_RAD
        np.testing.assert_allclose(arm.joint_positions(), q2, atol=TRACKING_TOLERANCE_RAD)
        with pytest.raises(ConfigError):
            controller.follow(np.array([0.0, 0.0]), np.zeros((2, 7)))
    finally:
        pybullet.disconnect(client)


def test_capsule_meshes_lie_on_the_capsules():
    from velvet.execution.motion import segment_distances

    for capsule in arm_capsules(CONFIG):
        vertices, faces = capsule_mesh(capsule)
        assert faces.min() >= 0 and faces.max() < len(vertices)
        p0 = np.broadcast_to(np.array(capsule.start_link), vertices.shape)
        p1 = np.broadcast_to(np.array(capsule.end_link), vertices.shape)
        distance = segment_distances(p0, p1, vertices, vertices)
        if capsule.cylinder:  # rims at the radius, cap centres on the axis
            assert distance.max() == pytest.approx(capsule.radius_m, abs=1e-12)
        else:
            np.testing.assert_allclose(distance, capsule.radius_m, atol=1e-12)
    meshes = robot_link_meshes(CONFIG)
    assert {"lwr_base", *ARM_LINK_NAMES, GRIPPER_LINK_NAME, "finger_plus_distal_belt"} <= set(meshes)


def test_robot_logger_writes_a_recording(arm, tmp_path):
    pytest.importorskip("rerun")
    from velvet.viz import NullRecorder, RerunRecorder

    RobotLogger(NullRecorder(), arm).log()  # a no-op recorder costs nothing and needs no rerun
    path = tmp_path / "robot.rrd"
    recorder = RerunRecorder(save_path=path)
    logger = RobotLogger(recorder, arm)
    for k in range(3):
        recorder.set_sim_time(0.1 * k)
        arm.set_joints(np.full(7, 0.1 * k))
        logger.log()
    recorder.close()
    assert path.stat().st_size > 10_000  # meshes of 18 links and 3 x 18 poses
