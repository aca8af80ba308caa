"""Collision checking of arm configurations and OMPL RRT-Connect motion planning."""

from __future__ import annotations

import math

import numpy as np
import pytest

from velvet.errors import ConfigError
from velvet.geometry import to_quat_xyzw
from velvet.execution.arm import GRIPPER_LINK_NAME, ArmConfig, load_robot
from velvet.execution.kinematics import IKConfig, fk_gripper
from velvet.execution.motion import (CollisionChecker, CollisionConfig, MotionConfig, densify_path, linear_move,
                                     plan_motion, plan_to_pose, segment_distances, time_path)

pybullet = pytest.importorskip("pybullet")
pytest.importorskip("ompl")

CONFIG = ArmConfig()
#: The independent re-check of planned paths: every joint moves at most this between checks
#: (half the planner's own 0.5 deg re-check step, a quarter of a degree).
RECHECK_STEP_RAD = math.radians(0.25)
#: Closest points of segments are exact up to rounding; sampling one segment finds them to within
#: its sample spacing.
SEGMENT_TOLERANCE_M = 1e-12
#: pybullet computes capsule distances in single precision in places (~1e-7 m).
PYBULLET_DISTANCE_TOLERANCE_M = 1e-5
#: Joint angles of the middle configuration: gripper pointing down 0.54 m in front of the base,
#: 0.28 m above the table (upper arm 0.6 rad forward, elbow 1.6 rad, wrist levels the palm).
Q_MIDDLE = np.array([0.0, -0.6, 0.0, -1.6, 0.0, -(math.pi - 2.2), 0.0])
#: Start and goal: the same arm turned by -+0.8 rad about joint 1, on either side of a wall.
Q_START = Q_MIDDLE + np.array([-0.8, 0, 0, 0, 0, 0, 0])
Q_GOAL = Q_MIDDLE + np.array([0.8, 0, 0, 0, 0, 0, 0])


def _box(client: int, half, position) -> int:
    shape = pybullet.createCollisionShape(pybullet.GEOM_BOX, halfExtents=list(half), physicsClientId=client)
    return pybullet.createMultiBody(0, shape, basePosition=list(position), physicsClientId=client)


@pytest.fixture(scope="module")
def scene():
    """The arm on a table with a wall where the gripper of Q_MIDDLE is: the joint-space straight
    line from Q_START to Q_GOAL sweeps the gripper through it."""
    client = pybullet.connect(pybullet.DIRECT)
    try:
        arm = load_robot(client, config=CONFIG)
        table = _box(client, (0.8, 0.8, 0.02), (0.3, 0.0, -0.02))
        wall = _box(client, (0.05, 0.03, 0.2), fk_gripper(CONFIG, Q_MIDDLE)[:3, 3] + (0.0, 0.0, -0.1))
        yield arm, table, wall
    finally:
        pybullet.disconnect(client)


def test_segment_distances_match_brute_force():
    rng = np.random.default_rng(0)
    n = 200
    p0, p1, q0, q1 = (rng.normal(size=(n, 3)) for _ in range(4))
    # Include degenerate (point) and parallel segments.
    p1[:20] = p0[:20]
    q1[20:40] = q0[20:40]
    q0[40:60], q1[40:60] = p0[40:60] + 0.3, p1[40:60] + 0.3
    got = segment_distances(p0, p1, q0, q1)
    samples = 2001
    t = np.linspace(0.0, 1.0, samples)
    for k in range(n):
        # Points along the first segment, each with its exact distance to the second one.
        a = p0[k] + t[:, None] * (p1[k] - p0[k])
        d2 = q1[k] - q0[k]
        length2 = d2 @ d2
        u = np.clip((a - q0[k]) @ d2 / length2, 0.0, 1.0) if length2 > 0 else np.zeros(samples)
        brute = np.linalg.norm(a - (q0[k] + u[:, None] * d2), axis=1).min()
        step = np.linalg.norm(p1[k] - p0[k]) / (samples - 1)
        assert brute - step - SEGMENT_TOLERANCE_M <= got[k] <= brute + SEGMENT_TOLERANCE_M


def test_self_distances_kernel_matches_numpy_and_pybullet(scene):
    arm, _, _ = scene
    checker = CollisionChecker(arm)
    rng = np.random.default_rng(1)
    exact_pairs = np.flatnonzero(checker._pair_exact)
    assert len(exact_pairs) > 0
    for q in rng.uniform(CONFIG.lower, CONFIG.upper, size=(40, 7)):
        kernel, reference = checker._self_distances(q), checker._self_distances_reference(q)
        np.testing.assert_allclose(kernel, reference, atol=1e-12)
        arm.set_joints(q)
        for k in exact_pairs:  # capsule pairs: the kernel's distance is pybullet's
            a, b = checker._pair_a[k], checker._pair_b[k]
            points = pybullet.getClosestPoints(arm.body, arm.body, 10.0, linkIndexA=checker._pybullet_link[a],
                                               linkIndexB=checker._pybullet_link[b], physicsClientId=arm.client)
            assert min(pt[8] for pt in points) == pytest.approx(kernel[k], abs=PYBULLET_DISTANCE_TOLERANCE_M)


def test_stretched_arm_is_free_and_a_folded_wrist_is_a_self_collision(scene):
    arm, table, wall = scene
    checker = CollisionChecker(arm, obstacles=[table, wall])
    assert checker.first_collision(np.zeros(7)) is None
    q = np.zeros(7)
    q[5] = CONFIG.joint_upper_rad[5]  # the wrist bent by 120 deg folds the palm onto the forearm
    hit = checker.first_collision(q)
    assert hit is not None and hit.kind == "self"
    assert {hit.link, hit.other} & {GRIPPER_LINK_NAME, "finger_plus_proximal", "finger_minus_proximal",
                                    "finger_plus_distal", "finger_minus_distal"}
    # pybullet agrees that the two are within the self margin there.
    arm.set_joints(q)
    points = pybullet.getClosestPoints(arm.body, arm.body, 1.0, linkIndexA=arm.link_index[hit.link],
                                       linkIndexB=arm.link_index[hit.other], physicsClientId=arm.client)
    assert min(pt[8] for pt in points) < checker.config.self_margin_m


def test_obstacle_margin_and_gripper_contacts(scene):
    arm, _, _ = scene
    client = arm.client
    q = Q_MIDDLE + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.4])
    T_world_gripper = arm.T_world_base @ fk_gripper(CONFIG, q)
    # A small box 5 mm off the palm's -z face (the gripper frame's z), level with the palm.
    half = np.array([0.02, 0.02, 0.02])
    palm_half_z = 0.5 * CONFIG.gripper.palm_size_m[2]
    centre = T_world_gripper @ np.array([0.0, 0.0, -(palm_half_z + 0.005 + half[2]), 1.0])
    shape = pybullet.createCollisionShape(pybullet.GEOM_BOX, halfExtents=half.tolist(), physicsClientId=client)
    block = pybullet.createMultiBody(0, shape, basePosition=centre[:3].tolist(),
                                     baseOrientation=to_quat_xyzw(T_world_gripper).tolist(), physicsClientId=client)
    try:
        hit = CollisionChecker(arm, obstacles=[block]).first_collision(q)
        assert hit is not None and hit.kind == "obstacle" and hit.link == GRIPPER_LINK_NAME
        assert hit.other == f"body {block}" and hit.distance_m == pytest.approx(0.005, abs=1e-4)
        assert CollisionChecker(arm, obstacles=[block], config=CollisionConfig(obstacle_margin_m=0.004)).is_valid(q)
        assert CollisionChecker(arm, obstacles=[block], gripper_may_touch=[block]).is_valid(q)
    finally:
        pybullet.removeBody(block, physicsClientId=client)


def test_planned_path_goes_around_the_wall_and_is_free_when_rechecked_finely(scene):
    arm, table, wall = scene
    checker = CollisionChecker(arm, obstacles=[table, wall])
    assert checker.is_valid(Q_START) and checker.is_valid(Q_GOAL)
    straight = checker.first_collision_on_path(np.stack([Q_START, Q_GOAL]), max_step_rad=RECHECK_STEP_RAD)
    assert straight is not None and straight[1].other == f"body {wall}"  # the problem needs a detour
    before = np.linspace(0.1, 0.7, 7)
    arm.set_joints(before)
    plan = plan_motion(checker, Q_START, Q_GOAL, seed=7)
    assert plan.success and plan.reason == "ok", plan.message
    np.testing.assert_allclose(arm.joint_positions(), before, atol=1e-12)  # state restored
    path = plan.path
    np.testing.assert_array_equal(path[0], Q_START)
    np.testing.assert_array_equal(path[-1], Q_GOAL)
    assert np.all(path >= CONFIG.lower) and np.all(path <= CONFIG.upper)
    assert plan.path_length_rad <= plan.raw_path_length_rad + 1e-9
    assert plan.path_length_rad >= np.linalg.norm(Q_GOAL - Q_START)
    # Independent re-check with pybullet alone, every joint moving <= 0.25 deg between checks: no
    # robot link other than the base touches the wall or the table; self-collision by the checker.
    dense = densify_path(path, max_step_rad=RECHECK_STEP_RAD)
    assert np.abs(np.diff(dense, axis=0)).max() <= RECHECK_STEP_RAD + 1e-12
    for q in dense:
        arm.set_joints(q)
        for body in (wall, table):
            points = pybullet.getClosestPoints(arm.body, body, 0.0, physicsClientId=arm.client)
            assert not [pt for pt in points if pt[3] != -1], (q, body)
    arm.set_joints(before)
    assert CollisionChecker(arm).first_collision_on_path(path, max_step_rad=RECHECK_STEP_RAD) is None


def test_same_seed_same_path(scene):
    arm, table, wall = scene
    checker = CollisionChecker(arm, obstacles=[table, wall])
    first = plan_motion(checker, Q_START, Q_GOAL, seed=3)
    plan_motion(checker, Q_START, Q_GOAL, seed=4)  # another seed in between must not matter
    again = plan_motion(checker, Q_START, Q_GOAL, seed=3)
    assert first.success and again.success
    np.testing.assert_array_equal(first.path, again.path)


def test_no_path_within_the_time_limit_is_reported(scene):
    arm, table, wall = scene
    checker = CollisionChecker(arm, obstacles=[table, wall])
    # OMPL checks its time limit between RRT-Connect iterations (one iteration may take longer than
    # the limit): with 0.05 rad steps the first iteration cannot get around the wall, and 0.1 ms
    # leaves no second one.
    plan = plan_motion(checker, Q_START, Q_GOAL, seed=0,
                       config=MotionConfig(max_checks=None, time_limit_s=1e-4, range_rad=0.05))
    assert not plan.success and plan.reason == "no_path" and plan.path is None
    assert plan.planning_time_s < 0.5


def test_the_check_budget_ends_planning_at_the_same_point_every_time(scene):
    arm, table, wall = scene
    checker = CollisionChecker(arm, obstacles=[table, wall])
    config = MotionConfig(max_checks=200, range_rad=0.05)
    first = plan_motion(checker, Q_START, Q_GOAL, seed=0, config=config)
    again = plan_motion(checker, Q_START, Q_GOAL, seed=0, config=config)
    assert not first.success and first.reason == "no_path" and "within 200 checks" in first.message
    # stopped by the count (OMPL asks between iterations: one 0.05 rad extension is a few checks over)
    assert 200 <= first.checks < 300
    assert again.checks == first.checks
    # a budget that suffices finds the path
    assert plan_motion(checker, Q_START, Q_GOAL, seed=0, config=MotionConfig(range_rad=0.05)).success


def test_goal_in_collision_and_unreachable_goals_are_reported(scene):
    arm, table, wall = scene
    checker = CollisionChecker(arm, obstacles=[table, wall])
    plan = plan_motion(checker, Q_START, Q_MIDDLE, seed=0)
    assert not plan.success and plan.reason == "goal_in_collision" and plan.path is None
    assert plan.collision is not None and plan.collision.other == f"body {wall}"
    start_plan = plan_motion(checker, Q_MIDDLE, Q_GOAL, seed=0)
    assert start_plan.reason == "start_in_collision"
    # A gripper pose inside the wall: IK finds poses, all in collision.
    T_inside = arm.T_world_base @ fk_gripper(CONFIG, Q_MIDDLE)
    fast = MotionConfig(ik=IKConfig(restarts=4))
    plan = plan_to_pose(checker, Q_START, T_inside, rng=np.random.default_rng(0), seed=0, config=fast)
    assert not plan.success and plan.reason == "goal_in_collision" and plan.ik is not None
    # A pose 2 m away: no IK.
    T_far = np.eye(4)
    T_far[:3, 3] = (2.0, 0.0, 0.5)
    plan = plan_to_pose(checker, Q_START, T_far, rng=np.random.default_rng(0), seed=0, config=fast)
    assert not plan.success and plan.reason == "no_ik" and plan.ik.reason == "out_of_reach"
    with pytest.raises(ConfigError):
        plan_motion(checker, Q_START, np.full(7, 3.5), seed=0)


def test_plan_to_a_free_pose_reaches_it(scene):
    arm, table, wall = scene
    checker = CollisionChecker(arm, obstacles=[table, wall])
    T_goal = arm.T_world_base @ fk_gripper(CONFIG, Q_GOAL)
    plan = plan_to_pose(checker, Q_START, T_goal, rng=np.random.default_rng(5), seed=1)
    assert plan.success, plan.message
    T_reached = arm.T_world_base @ fk_gripper(CONFIG, plan.path[-1])
    # The gripper's half-turn twin counts as the same grasp: compare the approach axis and position.
    np.testing.assert_allclose(T_reached[:3, 3], T_goal[:3, 3], atol=1e-3)
    np.testing.assert_allclose(T_reached[:3, 1], T_goal[:3, 1], atol=math.radians(0.5))


def _held_box(arm, q, half, offset_along_approach_m: float) -> int:
    """A free box ``offset`` ahead of the palm centre along the approach axis of the gripper at q."""
    client = arm.client
    T = arm.T_world_base @ fk_gripper(CONFIG, q)
    centre = T @ np.array([0.0, offset_along_approach_m, 0.0, 1.0])
    shape = pybullet.createCollisionShape(pybullet.GEOM_BOX, halfExtents=list(half), physicsClientId=client)
    return pybullet.createMultiBody(0.1, shape, basePosition=centre[:3].tolist(),
                                    baseOrientation=to_quat_xyzw(T).tolist(), physicsClientId=client)


def test_a_held_object_moves_with_the_gripper_and_is_checked(scene):
    arm, table, wall = scene
    client = arm.client
    arm.set_joints(Q_START)
    small = _held_box(arm, Q_START, (0.02, 0.02, 0.02), 0.15)  # 10 cm below the palm face
    long = _held_box(arm, Q_START, (0.02, 0.2, 0.02), 0.3)  # reaches 22 cm into the table
    try:
        pose_before = pybullet.getBasePositionAndOrientation(small, physicsClientId=client)
        checker = CollisionChecker(arm, obstacles=[table, wall, small], attached=[small])
        assert checker.obstacles == (table, wall)  # a held body is no obstacle of itself
        assert checker.is_valid(Q_START)
        hit = CollisionChecker(arm, obstacles=[table, wall], attached=[long]).first_collision(Q_START)
        assert hit is not None and hit.kind == "attached" and hit.other == f"body {table}"
        # Carried from start to goal around the wall: the box stays clear too (pybullet alone, 0.25 deg).
        plan = plan_motion(checker, Q_START, Q_GOAL, seed=2)
        assert plan.success, plan.message
        pose_after = pybullet.getBasePositionAndOrientation(small, physicsClientId=client)
        # Restored (pybullet keeps poses in single precision in places: ~1e-8 m).
        np.testing.assert_allclose(pose_after[0], pose_before[0], atol=1e-6)
        np.testing.assert_allclose(pose_after[1], pose_before[1], atol=1e-6)
        T_gripper_box = np.linalg.inv(arm.T_world_base @ fk_gripper(CONFIG, Q_START)) @ np.array(
            [*pose_before[0], 1.0])
        for q in densify_path(plan.path, max_step_rad=RECHECK_STEP_RAD):
            T = arm.T_world_base @ fk_gripper(CONFIG, q)
            position = (T @ T_gripper_box)[:3]
            pybullet.resetBasePositionAndOrientation(small, position.tolist(), to_quat_xyzw(T).tolist(),
                                                     physicsClientId=client)
            for body in (table, wall):
                assert not pybullet.getClosestPoints(small, body, 0.0, physicsClientId=client)
        pybullet.resetBasePositionAndOrientation(small, *pose_before, physicsClientId=client)
    finally:
        pybullet.removeBody(small, physicsClientId=client)
        pybullet.removeBody(long, physicsClientId=client)


def test_time_path_respects_the_velocity_and_acceleration_limits():
    path = np.array([np.zeros(7), np.r_[1.0, np.zeros(6)], np.r_[1.0, -0.02, np.zeros(5)]])
    dt = 0.001
    times, q = time_path(path, joint_velocity_rad_s=2.0, joint_acceleration_rad_s2=4.0, time_step_s=dt)
    # Segment 1: 1 rad at 2 rad/s, 4 rad/s^2: 0.5 s ramps + 0.25 s cruise = 1/2 + 2/4 s. Segment 2:
    # 0.02 rad never reaches the cruise: a triangle of 2 sqrt(0.02 / 4) s.
    assert times[-1] == pytest.approx(1.0 / 2.0 + 2.0 / 4.0 + 2.0 * math.sqrt(0.02 / 4.0), abs=1e-12)
    np.testing.assert_allclose(q[-1], path[-1], atol=1e-12)
    assert np.all(np.diff(times) > 0)
    velocity = np.diff(q, axis=0) / np.diff(times)[:, None]
    assert np.abs(velocity).max() <= 2.0 + 1e-9
    acceleration = np.diff(velocity, axis=0) / dt
    assert np.abs(acceleration).max() <= 4.0 * (1 + 1e-6) + 4.0 * dt  # sampling of the ramps' corners
    for waypoint in path:  # the waypoints are on the timed path, rest there
        assert np.abs(q - waypoint).sum(axis=1).min() < 1e-12
    with pytest.raises(ConfigError):
        time_path(path, joint_velocity_rad_s=0.0, joint_acceleration_rad_s2=1.0, time_step_s=0.01)
    with pytest.raises(ConfigError):
        MotionConfig(simplify="fast")


def test_linear_move_keeps_the_gripper_on_the_line_and_stops_at_the_table(scene):
    arm, table, _ = scene
    checker = CollisionChecker(arm, obstacles=[table])
    q = Q_MIDDLE + np.array([0.3, 0, 0, 0, 0, 0, 0])  # away from the wall
    T_start = arm.T_world_base @ fk_gripper(CONFIG, q)
    down = T_start.copy()
    down[2, 3] -= 0.10
    move = linear_move(checker, q, down)
    assert move.success and move.fraction == 1.0, move.message
    T = arm.T_world_base @ fk_gripper(CONFIG, move.path)
    # On the vertical line through the start, orientation unchanged, descending monotonically.
    np.testing.assert_allclose(T[:, :2, 3], np.broadcast_to(T_start[:2, 3], (len(T), 2)), atol=1e-3)
    assert np.all(np.diff(T[:, 2, 3]) < 0) and T[-1, 2, 3] == pytest.approx(down[2, 3], abs=1e-3)
    for Tk in T:
        assert np.linalg.norm(Tk[:3, :3] - T_start[:3, :3]) < math.radians(0.5)
    # 35 cm down would push the fingers into the table (the palm starts 28 cm above it).
    deep = T_start.copy()
    deep[2, 3] -= 0.35
    move = linear_move(checker, q, deep)
    assert not move.success and move.reason == "collision" and move.collision.other == f"body {table}"
    assert 0.0 < move.fraction < 1.0
    # 1.5 m sideways leaves the workspace on the way.
    far = T_start.copy()
    far[1, 3] += 1.5
    move = linear_move(checker, q, far)
    assert not move.success and move.reason in ("lost_line", "discontinuous") and move.fraction < 1.0


def test_lifting_a_held_box_off_the_table_in_simulation():
    """linear_move + time_path + ArmController with a box fixed to the palm: it rises 10 cm."""
    from velvet.execution.arm import ArmController

    client = pybullet.connect(pybullet.DIRECT)
    try:
        pybullet.setGravity(0.0, 0.0, -9.81, physicsClientId=client)
        dt = 1.0 / 240.0
        pybullet.setTimeStep(dt, physicsClientId=client)
        arm = load_robot(client, config=CONFIG)
        table = _box(client, (0.8, 0.8, 0.02), (0.3, 0.0, -0.02))
        q = Q_MIDDLE.copy()
        arm.set_joints(q)
        T_world_gripper = arm.T_world_base @ fk_gripper(CONFIG, q)
        # A 0.3 kg box standing on the table right below the palm, fixed to it (a grasp).
        half = (0.03, 0.03, 0.05)
        shape = pybullet.createCollisionShape(pybullet.GEOM_BOX, halfExtents=list(half), physicsClientId=client)
        position = [T_world_gripper[0, 3], T_world_gripper[1, 3], half[2]]
        box = pybullet.createMultiBody(0.3, shape, basePosition=position, physicsClientId=client)
        T_gripper_box = np.linalg.inv(T_world_gripper) @ np.array([*position, 1.0])
        pybullet.createConstraint(arm.body, arm.gripper_link, box, -1, pybullet.JOINT_FIXED, [0, 0, 0],
                                  T_gripper_box[:3].tolist(), [0, 0, 0],
                                  childFrameOrientation=to_quat_xyzw(T_world_gripper).tolist(),  # R_box_gripper
                                  physicsClientId=client)
        checker = CollisionChecker(arm, obstacles=[table], attached=[box])
        assert not checker.is_valid(q)  # the held box stands on the table ...
        checker = CollisionChecker(arm, obstacles=[table], attached=[box], attached_may_touch=[table])
        lift = T_world_gripper.copy()
        lift[2, 3] += 0.10
        move = linear_move(checker, q, lift)  # ... which the lift may leave
        assert move.success, move.message
        controller = ArmController(arm, time_step_s=dt)
        times, path = time_path(move.path, joint_velocity_rad_s=0.5, joint_acceleration_rad_s2=2.0, time_step_s=dt)
        controller.follow(times, path)
        z0 = pybullet.getBasePositionAndOrientation(box, physicsClientId=client)[0][2]
        while not controller.done:
            controller.before_step()
            pybullet.stepSimulation(physicsClientId=client)
        for _ in range(120):
            controller.before_step()
            pybullet.stepSimulation(physicsClientId=client)
        z1 = pybullet.getBasePositionAndOrientation(box, physicsClientId=client)[0][2]
        assert z1 - z0 == pytest.approx(0.10, abs=0.005)
        np.testing.assert_allclose(arm.link_pose(GRIPPER_LINK_NAME)[:3, 3], lift[:3, 3], atol=1e-3)
        with pytest.raises(ConfigError):
            time_path(None, joint_velocity_rad_s=1.0, joint_acceleration_rad_s2=1.0, time_step_s=dt)
    finally:
        pybullet.disconnect(client)


def test_time_line_moves_through_the_waypoints_without_stopping_within_every_limit():
    # 10 equal steps of 0.01 rad on joint 0 and 0.005 rad on joint 1: one trapezoid over the whole line,
    # joint 0 the binding one (its steps are largest); the line is 0.1 m long.
    from velvet.execution.motion import time_line, time_path

    steps = np.zeros((11, 7))
    steps[:, 0] = np.arange(11) * 0.01
    steps[:, 1] = np.arange(11) * 0.005
    dt = 1.0 / 480.0
    v, a = 0.5, 2.0
    times, q = time_line(steps, joint_velocity_rad_s=v, joint_acceleration_rad_s2=a, time_step_s=dt)
    rate = np.diff(q, axis=0) / np.diff(times)[:, None]
    assert np.abs(rate[:, 0]).max() <= v * (1 + 1e-9)
    assert np.allclose(q[0], steps[0]) and np.allclose(q[-1], steps[-1])
    # the analytic duration of one trapezoid over 0.1 rad at 0.5 rad/s, 2 rad/s^2: 0.1 / 0.5 + 0.5 / 2 is not
    # reachable (0.1 * 2 < 0.25), so a triangle: 2 sqrt(0.1 / 2)
    assert times[-1] == pytest.approx(2 * math.sqrt(0.1 / a), rel=1e-9)
    # it passes the middle waypoint at full pace (a stop-per-waypoint timing would be at rest there)
    middle = np.argmin(np.abs(q[:, 0] - 0.05))
    assert rate[middle, 0] == pytest.approx(math.sqrt(0.1 * a), rel=0.02)
    # joint 1 keeps its proportion of joint 0 along the whole way (a straight joint line)
    assert np.allclose(q[:, 1], 0.5 * q[:, 0])
    stopping, _ = time_path(steps, joint_velocity_rad_s=v, joint_acceleration_rad_s2=a, time_step_s=dt)
    assert stopping[-1] > 2.0 * times[-1]
    # a speed limit along the 0.1 m line: at most 0.05 m/s, so at least 2 s
    slow, q_slow = time_line(steps, joint_velocity_rad_s=v, joint_acceleration_rad_s2=a, time_step_s=dt,
                             length_m=0.1, max_speed_mps=0.05)
    speed = 0.1 * (np.diff(q_slow[:, 0]) / 0.1) / np.diff(slow)
    assert speed.max() <= 0.05 * (1 + 1e-9) and slow[-1] >= 2.0
    with pytest.raises(ConfigError):
        time_line(steps, joint_velocity_rad_s=v, joint_acceleration_rad_s2=a, time_step_s=dt, max_speed_mps=0.0)
