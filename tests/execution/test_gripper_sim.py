"""The simulated Velvet Fingers: coupled closing, underactuated distal joints, belts, embedding in a robot."""

from __future__ import annotations

import math

import numpy as np
import pybullet
import pytest

from velvet.execution.config import PULL_IN_SIGN, BeltMode, GripperSimConfig, WorldConfig
from velvet.execution.gripper_sim import GripperJoints, SimulatedGripper, add_floating_gripper
from velvet.execution.world import SimWorld
from velvet.geometry import from_rotvec, invert
from velvet.grasping.gripper import VelvetFingersModel, link_frames, urdf_body_xml

MODEL = VelvetFingersModel()
CONFIG = GripperSimConfig()
#: The gear constraint keeps the two proximal joints equal to within this (solver tolerance).
GEAR_TOLERANCE_RAD = 0.01
#: "Extended" distal phalanx in free motion: the preloaded spring holds it at its stop within this.
EXTENDED_TOLERANCE_RAD = 0.05
#: Doubling the closing torque on a blocked phalanx presses it ~1-2 mm deeper into the soft contact.
BLOCKED_TOLERANCE_RAD = 0.05
#: Belt speed accuracy the execution issue asks for.
BELT_SPEED_RTOL = 0.10
#: pybullet's joint limit is soft: a link pressed against it sits within this beyond.
LIMIT_SLACK_M = 0.002


def _fixed_box(world: SimWorld, half, position, mass=0.0) -> int:
    b = world.bullet
    shape = b.createCollisionShape(pybullet.GEOM_BOX, halfExtents=list(half))
    return b.createMultiBody(mass, shape, basePosition=list(position))


def _gripper_at(world: SimWorld, alpha: float, z: float = 1.0):
    T = np.eye(4)
    T[2, 3] = z
    return add_floating_gripper(world, T, alpha)


def test_free_closing_is_symmetric_keeps_the_distal_phalanges_extended_and_ends_fully_closed():
    with SimWorld(table=False) as world:
        gripper, _ = _gripper_at(world, 0.2)
        worst_gap, worst_distal = 0.0, 0.0
        for _ in range(30):
            world.step(4)
            states = world.bullet.getJointStates(gripper.body_id, gripper.proximal_joints)
            worst_gap = max(worst_gap, abs(states[0][0] - states[1][0]))
            worst_distal = max(worst_distal, max(abs(d) for d in gripper.distal_rad))
        result = gripper.close()
    assert worst_gap < GEAR_TOLERANCE_RAD
    assert worst_distal < EXTENDED_TOLERANCE_RAD
    assert result.stalled and result.fully_closed and not result.contact
    assert result.alpha_rad == pytest.approx(MODEL.alpha_max_rad, abs=CONFIG.fully_closed_margin_rad)


def test_blocked_proximal_phalanges_stall_with_contact_and_the_distal_ones_keep_wrapping():
    with SimWorld(table=False) as world:
        gripper, _ = _gripper_at(world, 0.2)
        # A fixed block between the proximal phalanges, ending before the distal joints.
        half = (0.04, 0.015, 0.04)
        block = _fixed_box(world, half, (0.0, MODEL.joint_y_m + 0.035 + half[1], 1.0))
        assert world.closest_distance(gripper.body_id, block) > 0.005
        result = gripper.close()
        distal_at_stall = gripper.distal_rad
        touching = gripper.contacts_with(block).links
        gripper.squeeze()  # the final threshold: the distal phalanges wrap on
        alpha_later, distal_later = gripper.alpha_rad, gripper.distal_rad
    assert result.contact and not result.fully_closed
    assert result.motor_torque_nm == pytest.approx(CONFIG.contact_torque_nm, rel=0.1)  # closing current at threshold
    assert 0.3 < result.alpha_rad < 1.2
    assert any(link.endswith("proximal_belt") or link.endswith("proximal") for link in touching)
    assert abs(alpha_later - result.alpha_rad) < BLOCKED_TOLERANCE_RAD  # the proximal joints stay blocked
    assert min(distal_at_stall) > 0.3  # wrapping past the block while the proximal stands still
    # the final squeeze wraps them on, towards their stop (unobstructed equilibrium beyond pi/2 here)
    assert min(distal_later) > min(distal_at_stall) + 0.3
    assert min(distal_later) > 0.8 * MODEL.distal_max_rad


def test_a_belt_pulls_a_pressed_box_at_the_belt_speed_beyond_its_joint_travel():
    """Fingers open (belts facing the approach), approach pointing up: a box pressed onto the plus
    finger's proximal belt by its weight and 10 N rides the belt at the belt speed, for longer than
    the belt link's joint travel, without the link reaching its limit."""
    T_world_gripper = from_rotvec([math.pi / 2, 0.0, 0.0], [0.0, 0.0, 1.0])  # gripper +y = world +z
    press_n = 10.0
    with SimWorld(table=False) as world:
        gripper, _ = add_floating_gripper(world, T_world_gripper, 0.0)
        T_belt = link_frames(MODEL, 0.0)["finger_plus_proximal"]
        half = (0.01, 0.01, 0.02)  # 2 cm along the phalanx
        centre_gripper = T_belt @ np.array([0.055, MODEL.belt_inset_m + half[1] + 0.0005, 0.0, 1.0])
        box = _fixed_box(world, half, (T_world_gripper @ centre_gripper)[:3], mass=0.5)
        world.bullet.changeDynamics(box, -1, lateralFriction=world.contact.object_friction,
                                    contactStiffness=world.contact.contact_stiffness_npm,
                                    contactDamping=world.contact.contact_damping_nspm)
        gripper.hold_opening()

        def press_and_step(n: int) -> None:
            for _ in range(n):
                world.bullet.applyExternalForce(box, -1, [0.0, 0.0, -press_n], [0.0, 0.0, 0.0], pybullet.LINK_FRAME)
                world.step()

        def along_phalanx() -> float:
            return (invert(T_world_gripper @ T_belt) @ world.body_pose(box))[0, 3]

        press_and_step(world.steps_for(0.3))  # settle onto the belt
        assert gripper.contacts_with(box).links == ("finger_plus_proximal_belt",)
        gripper.set_belts(BeltMode.DRIVE)  # pull in at the configured speed
        press_and_step(world.steps_for(0.05))  # the box takes up the belt's speed
        start, travel_start = along_phalanx(), gripper.belt_travel_m
        duration = 0.5  # 30 mm at 60 mm/s: beyond the belt links' +-20 mm joint range
        limit_seen = 0.0
        for _ in range(world.steps_for(duration)):
            press_and_step(1)
            q = [s[0] for s in world.bullet.getJointStates(gripper.body_id, gripper.belt_joints)]
            limit_seen = max(limit_seen, max(abs(v) for v in q))
        moved = start - along_phalanx()  # towards the proximal joint, i.e. the palm
        travel = gripper.belt_travel_m - travel_start
        distal = gripper.distal_rad
    assert moved / duration == pytest.approx(CONFIG.belt_speed_mps, rel=BELT_SPEED_RTOL)
    assert moved > MODEL.belt_travel_m  # longer than one belt link's joint travel
    np.testing.assert_allclose(travel * PULL_IN_SIGN, CONFIG.belt_speed_mps * duration, rtol=BELT_SPEED_RTOL)
    # never beyond half a reset from rest: the belt box (belt_overhang_m past its phalanx) covers it
    assert limit_seen <= 0.5 * CONFIG.belt_reset_m + LIMIT_SLACK_M <= MODEL.belt_overhang_m + LIMIT_SLACK_M
    assert max(abs(d) for d in distal) < EXTENDED_TOLERANCE_RAD


def test_pull_in_draws_a_squeezed_box_towards_the_palm_and_stops_on_a_sensor_criterion():
    with SimWorld(WorldConfig(gravity_mps2=0.0), table=False) as world:
        # a pinch: the box between the fingertips, the distal phalanges extended
        start_y = MODEL.joint_y_m + 0.115
        gripper, _ = _gripper_at(world, 0.5)
        box = _fixed_box(world, (0.03, 0.02, 0.02), (0.0, start_y, 1.0), mass=0.1)
        world.bullet.changeDynamics(box, -1, lateralFriction=world.contact.object_friction,
                                    contactStiffness=world.contact.contact_stiffness_npm,
                                    contactDamping=world.contact.contact_damping_nspm)
        result = gripper.grasp(object_body=box, pull_in=True)
        end_y = (invert(gripper.T_world_gripper()) @ world.body_pose(box))[1, 3]
    assert result.close.contact
    assert result.pull_in is not None and result.pull_in.stop_reason in ("palm", "wrapped", "stalled")
    assert result.pull_in.duration_s < CONFIG.pull_in_timeout_s
    assert start_y - end_y > MODEL.belt_travel_m  # pulled in farther than a belt link's travel
    assert result.success


def test_pull_in_on_an_object_that_cannot_move_stops_for_lack_of_progress():
    # A fixed box between the fingertips: the belts slide on it (their friction is below the belt
    # motors' force, so they never stall) and the fingers can neither open nor wrap.
    with SimWorld(WorldConfig(gravity_mps2=0.0), table=False) as world:
        gripper, _ = _gripper_at(world, 0.5)
        box = _fixed_box(world, (0.03, 0.02, 0.02), (0.0, MODEL.joint_y_m + 0.115, 1.0))
        assert gripper.close().contact
        travel_before = gripper.belt_travel_m
        pulled = gripper.pull_in(object_body=box)
        slid = np.abs(gripper.belt_travel_m - travel_before).max()
    assert pulled.stop_reason == "no progress"
    # it stops one progress window after the start (sampled every belt_stall_period_s)
    assert CONFIG.pull_in_progress_window_s <= pulled.duration_s <= \
        CONFIG.pull_in_progress_window_s + 2 * CONFIG.belt_stall_period_s
    assert slid > 0.5 * CONFIG.belt_speed_mps * CONFIG.pull_in_progress_window_s  # the belts ran meanwhile


def test_a_pull_in_without_progress_is_followed_by_a_regrip_that_closes_on_the_object_again():
    # The fixed box between the fingertips again: after the belts slid on it the fingers open by
    # regrip_open_rad and close onto it anew, stalling where they stood; with regrip_open_rad 0 they do not.
    outcomes = {}
    for config in (CONFIG, GripperSimConfig(regrip_open_rad=0.0)):
        with SimWorld(WorldConfig(gravity_mps2=0.0), table=False) as world:
            T = np.eye(4)
            T[2, 3] = 1.0
            gripper, _ = add_floating_gripper(world, T, 0.5, config=config)
            box = _fixed_box(world, (0.03, 0.02, 0.02), (0.0, MODEL.joint_y_m + 0.115, 1.0))
            outcomes[config.regrip_open_rad] = gripper.grasp(object_body=box, pull_in=True)
    regripped, plain = outcomes[CONFIG.regrip_open_rad], outcomes[0.0]
    assert regripped.pull_in.stop_reason == "no progress" and plain.pull_in.stop_reason == "no progress"
    assert plain.regrip is None
    assert regripped.regrip is not None and regripped.regrip.contact
    # re-closed from regrip_open_rad wider: a closing that moved, not a stall where it stood
    assert regripped.regrip.duration_s >= CONFIG.stall_samples * CONFIG.stall_sample_s
    assert regripped.regrip.alpha_rad == pytest.approx(regripped.close.alpha_rad, abs=CONFIG.stall_angle_rad * 3)
    assert regripped.success


def test_belt_resets_beyond_the_belt_overhang_are_refused():
    from velvet.errors import ConfigError

    with SimWorld(table=False) as world:
        with pytest.raises(ConfigError, match="belt_overhang_m"):
            add_floating_gripper(world, np.eye(4), 0.5,
                                 config=GripperSimConfig(belt_reset_m=2.5 * MODEL.belt_overhang_m))


def test_sticky_belts_hold_and_slippy_belts_let_the_object_slide():
    """A squeezed box pushed along the fingers by a constant force: held belts stop it, free ones do not."""
    alpha = 1.0
    distal = math.pi / 2 - alpha
    T_distal = link_frames(MODEL, alpha, distal_rad=distal)["finger_plus_distal"]
    inner_x = (T_distal @ np.array([0.0, MODEL.belt_inset_m, 0.0, 1.0]))[0]
    moved = {}
    for mode in (BeltMode.HOLD, BeltMode.FREE):
        with SimWorld(WorldConfig(gravity_mps2=0.0), table=False) as world:
            gripper, _ = _gripper_at(world, alpha)
            gripper.reset(alpha, distal_rad=distal)
            box = _fixed_box(world, (inner_x + 0.0005, 0.015, 0.02), (0.0, T_distal[1, 3] + 0.02, 1.0), mass=0.1)
            world.bullet.changeDynamics(box, -1, lateralFriction=world.contact.object_friction)
            assert gripper.close().contact
            gripper.set_belts(mode)
            start = world.body_pose(box)[1, 3]
            for _ in range(world.steps_for(0.3)):
                world.bullet.applyExternalForce(box, -1, [0.0, 2.0, 0.0], [0.0, 0.0, 0.0], pybullet.LINK_FRAME)
                world.step()
            moved[mode] = world.body_pose(box)[1, 3] - start
    assert abs(moved[BeltMode.HOLD]) < 0.002
    assert moved[BeltMode.FREE] > 0.01


def test_gripper_embedded_under_a_parent_link_is_driven_the_same_way():
    T_parent_gripper = from_rotvec([0.0, 0.4, 0.2], [0.0, 0.0, 0.12])
    xml = "\n".join([
        '<?xml version="1.0"?>', '<robot name="stand">',
        '  <link name="flange"><inertial><mass value="1"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" '
        'izz="0.01"/></inertial></link>',
        urdf_body_xml(MODEL, prefix="vf_", parent_link="flange", T_parent_gripper=T_parent_gripper),
        "</robot>"])
    T_world_flange = from_rotvec([0.0, 0.0, 0.5], [0.2, 0.1, 1.2])
    with SimWorld(table=False) as world:
        body = world.load_urdf_text(xml, T_world_base=T_world_flange, fixed_base=True, name="stand")
        gripper = SimulatedGripper(world, body, joints=GripperJoints.for_prefix("vf_"))
        gripper.reset(0.3)
        np.testing.assert_allclose(gripper.T_world_gripper(), T_world_flange @ T_parent_gripper, atol=1e-6)
        result = gripper.close()
    assert result.fully_closed and not result.contact


def test_missing_gripper_joints_are_named():
    with SimWorld(table=False) as world:
        gripper, _ = _gripper_at(world, 0.3)
        from velvet.execution.world import SimulationError

        with pytest.raises(SimulationError, match="arm_finger_plus_proximal_joint"):
            SimulatedGripper(world, gripper.body_id, joints=GripperJoints.for_prefix("arm_"))


def test_the_gripper_on_the_arm_urdf_is_driven_by_name():
    from velvet.execution.arm import ArmConfig, robot_urdf_text

    with SimWorld(table=False) as world:
        body = world.load_urdf_text(robot_urdf_text(ArmConfig()), fixed_base=True, name="robot")
        gripper = SimulatedGripper(world, body)  # the arm keeps the gripper's own names
        gripper.reset(0.4)
        assert gripper.palm_link >= 0  # a link of the arm body, not its base
        result = gripper.close()
    assert result.fully_closed and not result.contact


def test_gripper_and_object_state_go_to_a_recorder_on_the_sim_time_timeline():
    from velvet.datasets.synth.objects import make_object
    from velvet.execution.objects import add_object
    from velvet.execution.world import SimLogger
    from velvet.viz import Recorder

    class Collect(Recorder):
        enabled = True

        def __init__(self):
            self.times, self.scalars, self.transforms, self.static = [], {}, {}, []

        def set_sim_time(self, seconds):
            self.times.append(seconds)

        def scalar(self, path, value):
            self.scalars.setdefault(path, []).append(value)

        def transform(self, path, T, *, static=False):
            self.transforms.setdefault(path, []).append(T)

        def boxes(self, path, centers, half_sizes, *, colors=None, static=False):
            self.static.append(path)

        def mesh(self, path, vertices, faces, *, vertex_colors=None, vertex_normals=None, static=False):
            self.static.append(path)

    recorder = Collect()
    with SimWorld() as world:
        gripper, _ = _gripper_at(world, 0.3)
        obj = add_object(world, make_object("box_flat")[0], name="box_flat")
        logger = SimLogger(world, recorder, every_s=0.1)
        logger.track(gripper)
        logger.track(obj)
        world.step(world.steps_for(0.5))
    assert recorder.times == pytest.approx([0.0, 0.0, 0.0, 0.1, 0.2, 0.3, 0.4])
    assert len(recorder.scalars["sim/gripper/alpha_rad"]) == 6
    assert "sim/gripper/belt_travel_m/finger_plus_proximal_belt_joint" in recorder.scalars
    assert len(recorder.transforms["sim/objects/box_flat"]) == 6
    assert "sim/gripper/finger_minus_distal_belt/box" in recorder.static and "sim/objects/box_flat/mesh" in recorder.static
    assert len(recorder.static) == 10  # palm + 4 phalanges + 4 belts, and the mesh: each once


def test_the_fingertips_touch_with_belt_friction_the_other_phalanx_bodies_with_plastic():
    from velvet.execution.config import ContactConfig

    for contact, tip in ((ContactConfig(), ContactConfig().belt_friction), (ContactConfig(fingertip_friction=0.3), 0.3)):
        with SimWorld(table=False, contact=contact) as world:
            gripper, _ = _gripper_at(world, 0.5)
            friction = {name: world.bullet.getDynamicsInfo(gripper.body_id, link)[1]
                        for link, name in gripper.link_names.items()}
        assert friction["finger_plus_distal"] == friction["finger_minus_distal"] == pytest.approx(tip)
        assert friction["finger_plus_proximal"] == pytest.approx(contact.gripper_friction)
        assert friction["finger_plus_distal_belt"] == pytest.approx(contact.belt_friction)
