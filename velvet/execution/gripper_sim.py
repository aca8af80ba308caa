"""The simulated Velvet Fingers: one coupled closing actuator, spring-loaded distal joints, belts, pull-in.

Works on any pybullet body that contains the gripper's joints (found by name): the free-floating
gripper of the grasp tests (:func:`add_floating_gripper`, the URDF of
``velvet.grasping.gripper.urdf_text`` moved by a fixed constraint, :class:`FloatingBase`) and the
gripper embedded in an arm's URDF (``velvet.grasping.gripper.urdf_body_xml(prefix=..., parent_link=...)``
with :meth:`GripperJoints.for_prefix`).

Mechanism model (pybullet ignores URDF <mimic>):
- Closing actuator: each proximal joint runs a velocity motor at ``closing_speed_radps`` limited to
  the current threshold (as a torque per joint), and a gear constraint (ratio 1:1) ties the two
  proximal joints together, so the fingers move symmetrically like the single motor drives them, and
  one blocked finger stops the other.
- Distal joints: torque control each step with ``tendon share x proximal motor torque - k (q - q_rest)
  - c dq``; the spring is preloaded against the extended stop, so in free motion the distal phalanx
  stays extended, and when the proximal phalanx is blocked the motor torque rises to the threshold
  and the distal phalanx keeps wrapping (the underactuation).
- Belts: a prismatic link on each phalanx (NOTES.md). DRIVE = velocity control at the belt speed,
  the link put back by ``belt_reset_m`` whenever it is half that far from rest, keeping its velocity,
  so it never reaches its joint limit and its box (``belt_overhang_m`` longer than the phalanx at both
  ends) always covers the phalanx; HOLD = position control (sticky); FREE = no motor (slippy, reset
  the same way). :data:`~velvet.execution.config.PULL_IN_SIGN` is the velocity sign of "towards the palm".
- The 2015 driver's routine (:meth:`SimulatedGripper.grasp`): close under the contact threshold until
  the opening angle stalls; if not fully closed, pull in (belts inward at 60 mm/s until the object is
  at the palm, both distal phalanges wrap past 0.2 rad, the belts stall, the fingers stop opening or
  wrapping further (no progress: the object slips on the belts), or a timeout); then raise the
  closing torque to the final threshold. Everything is decided from simulated sensor signals: joint
  angles, the proximal motor torque (closing current) and the belt motor force and travel (belt current
  and encoder), and for "at the palm" the distance of the held object to the palm.

Every controller call goes through the world's client; the gripper registers itself with
``world.add_controller``, so use ``world.step()`` (never ``stepSimulation`` directly).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from ..geometry import to_quat_xyzw
from ..grasping.gripper import FINGER_NAMES, FINGER_SIGNS, VelvetFingersModel, belt_boxes, collision_boxes, urdf_text
from .config import PULL_IN_SIGN, BeltMode, GripperSimConfig
from .world import SimulationError, SimWorld, joint_indices, link_indices, link_pose

__all__ = ["GripperJoints", "SimulatedGripper", "FloatingBase", "CloseResult", "PullInResult", "GraspResult",
           "ContactSummary", "add_floating_gripper"]

log = logging.getLogger(__name__)

#: Closing-current test: the motor is "at its threshold" above this fraction of the commanded torque.
AT_THRESHOLD_FRACTION = 0.9


@dataclass(frozen=True)
class GripperJoints:
    """Names of the gripper's joints and links in a body.

    Attributes:
        proximal: (plus, minus) proximal joint names.
        distal: (plus, minus) distal joint names.
        belts: belt joint names (plus proximal, plus distal, minus proximal, minus distal).
        palm_link: the palm link's name (the base link of the floating gripper's URDF).
        finger_links: link names of the phalanges and belts (for contacts and friction).
    """

    proximal: tuple[str, str]
    distal: tuple[str, str]
    belts: tuple[str, str, str, str]
    palm_link: str
    finger_links: tuple[str, ...]

    @classmethod
    def for_prefix(cls, prefix: str = "") -> "GripperJoints":
        """The names ``velvet.grasping.gripper.urdf_body_xml(prefix=prefix)`` writes."""
        f = [FINGER_NAMES[s] for s in FINGER_SIGNS]
        links = tuple(f"{prefix}{n}_{part}" for n in f for part in ("proximal", "distal", "proximal_belt",
                                                                   "distal_belt"))
        return cls(proximal=tuple(f"{prefix}{n}_proximal_joint" for n in f),
                   distal=tuple(f"{prefix}{n}_distal_joint" for n in f),
                   belts=tuple(f"{prefix}{n}_{part}_belt_joint" for n in f for part in ("proximal", "distal")),
                   palm_link=f"{prefix}palm", finger_links=links)


@dataclass(frozen=True)
class ContactSummary:
    """Contacts between the gripper and one other body at one instant.

    Attributes:
        links: gripper link names touching the body (sorted).
        points: number of contact points.
        normal_force_n: sum of the contact normal forces, N.
    """

    links: tuple[str, ...]
    points: int
    normal_force_n: float


@dataclass(frozen=True)
class CloseResult:
    """Outcome of closing under the current threshold.

    Attributes:
        contact: the opening angle stalled before the fingers were fully closed, with the motor at
            its torque threshold (something is held).
        fully_closed: the fingers stalled at the closed stop (nothing between them).
        stalled: the opening angle stalled at all (False: ``max_time_s`` ran out while moving).
        alpha_rad: opening angle at the end.
        motor_torque_nm: proximal motor torque at the end (the closing current), N m per joint.
        duration_s: simulated time spent.
    """

    contact: bool
    fully_closed: bool
    stalled: bool
    alpha_rad: float
    motor_torque_nm: float
    duration_s: float


@dataclass(frozen=True)
class PullInResult:
    """Outcome of the pull-in.

    Attributes:
        stop_reason: ``"palm"`` (object at the palm), ``"wrapped"`` (both distal phalanges past the
            wrap angle), ``"stalled"`` (the belts stopped), ``"no progress"`` (the belts run but the
            fingers neither opened nor wrapped further for a while: the object slips on the belts)
            or ``"timeout"``.
        duration_s: simulated time spent.
        belt_travel_m: mean belt travel (surface displacement, inward positive), m.
        distal_rad: (plus, minus) distal angles at the end.
    """

    stop_reason: str
    duration_s: float
    belt_travel_m: float
    distal_rad: tuple[float, float]


@dataclass(frozen=True)
class GraspResult:
    """The whole grasp routine: close, optional pull-in, final squeeze.

    Attributes:
        close: the closing step.
        pull_in: the pull-in (None when skipped: disabled, nothing held, or fully closed).
        regrip: the re-closing after a pull-in that made no progress (None: none; see
            GripperSimConfig.regrip_open_rad).
        wrapped: both distal phalanges past the wrap angle at the end.
        alpha_rad / distal_rad: joint angles at the end.
        success: the 2015 driver's test: contact and not fully closed at the end.
    """

    close: CloseResult
    pull_in: PullInResult | None
    wrapped: bool
    alpha_rad: float
    distal_rad: tuple[float, float]
    success: bool
    regrip: CloseResult | None = None


class FloatingBase:
    """Moves a free body (the floating gripper) by a fixed constraint to the world.

    Attributes:
        constraint_id: the pybullet constraint.
        max_force_n: the constraint's force limit (holds the gripper, an object and the shake).
    """

    def __init__(self, world: SimWorld, body_id: int, T_world_base: np.ndarray, *, max_force_n: float = 2000.0):
        self._world = world
        self.body_id = body_id
        self.max_force_n = max_force_n
        T = np.asarray(T_world_base, dtype=np.float64)
        self.constraint_id = world.bullet.createConstraint(body_id, -1, -1, -1, world.bullet.JOINT_FIXED, [0, 0, 0],
                                                           [0, 0, 0], T[:3, 3].tolist(),
                                                           childFrameOrientation=to_quat_xyzw(T).tolist())
        self._target = T.copy()
        self._quat = None
        self.move_to(T)

    @property
    def target(self) -> np.ndarray:
        """(4, 4) the commanded T_world_base."""
        return self._target.copy()

    def move_to(self, T_world_base: np.ndarray) -> None:
        """Command the base pose (reached over the next steps by the constraint)."""
        T = np.asarray(T_world_base, dtype=np.float64)
        if self._quat is None or not np.array_equal(T[:3, :3], self._target[:3, :3]):
            self._quat = to_quat_xyzw(T).tolist()  # a translation-only move (lift, shake) reuses it
        self._target = T.copy()
        self._world.bullet.changeConstraint(self.constraint_id, jointChildPivot=T[:3, 3].tolist(),
                                            jointChildFrameOrientation=self._quat, maxForce=self.max_force_n)


class SimulatedGripper:
    """Controller of the Velvet Fingers in a body of ``world`` (see the module docstring).

    Args:
        world: the world (the gripper registers itself as a controller).
        body_id: the body holding the gripper's joints.
        model: the gripper's dimensions (joint range, belt travel).
        config: actuator, spring, belt and routine settings.
        joints: the joint and link names (default: the names of ``urdf_text``).
    """

    def __init__(self, world: SimWorld, body_id: int, *, model: VelvetFingersModel = VelvetFingersModel(),
                 config: GripperSimConfig = GripperSimConfig(), joints: GripperJoints = GripperJoints.for_prefix()):
        self.world = world
        self.body_id = body_id
        self.model = model
        self.config = config
        self.joints = joints
        b = world.bullet
        self._b = b
        by_name = joint_indices(b, body_id)
        links = link_indices(b, body_id)
        missing = [n for n in (*joints.proximal, *joints.distal, *joints.belts) if n not in by_name]
        if missing:
            raise SimulationError(f"body {body_id} has no gripper joint(s) {', '.join(missing)}; build it with "
                                  "velvet.grasping.gripper.urdf_text / urdf_body_xml and pass "
                                  "GripperJoints.for_prefix(<its prefix>)")
        if 0.5 * config.belt_reset_m > model.belt_overhang_m + 1e-12:
            raise ConfigError(f"GripperSimConfig.belt_reset_m {config.belt_reset_m} m moves a belt up to "
                              f"{0.5 * config.belt_reset_m} m from rest, beyond the model's belt_overhang_m "
                              f"{model.belt_overhang_m} m: the belt would uncover its phalanx; lower belt_reset_m "
                              "or raise belt_overhang_m")
        self._proximal = [by_name[n] for n in joints.proximal]
        self._distal = [by_name[n] for n in joints.distal]
        self._belts = [by_name[n] for n in joints.belts]
        self.palm_link = links.get(joints.palm_link, -1)
        self._link_names = {links[n]: n for n in joints.finger_links if n in links}
        self._link_names[self.palm_link] = joints.palm_link
        # Motors: pybullet starts every joint with a velocity motor of large force; the distal joints
        # and the belts get their own commands below.
        for j in self._distal + self._belts:
            b.setJointMotorControl2(body_id, j, b.VELOCITY_CONTROL, targetVelocity=0.0, force=0.0)
        # One actuator: the gear constraint makes the minus finger follow the plus finger 1:1.
        plus_link, minus_link = self._proximal  # a joint's child link has the joint's index
        self.gear_id = b.createConstraint(body_id, plus_link, body_id, minus_link, b.JOINT_GEAR, [0, 0, 1],
                                          [0, 0, 0], [0, 0, 0])
        b.changeConstraint(self.gear_id, gearRatio=-1.0, maxForce=config.gear_max_force)
        self._apply_contact_parameters()
        self._closing_velocity = 0.0
        self._closing_torque = config.contact_torque_nm
        self._belt_modes = [BeltMode.HOLD] * 4
        self._belt_velocity = [0.0] * 4
        self._belt_hold = [0.0] * 4
        self._belt_travel = np.zeros(4)  # accumulated surface travel incl. resets, m (joint direction)
        self._belt_previous = np.array([b.getJointState(body_id, j)[0] for j in self._belts])
        self._motor_torque = 0.0
        self._motors_dirty = True
        self._logged_boxes: set[tuple[int, str]] = set()
        self._box_links: list[tuple[int, str, object]] = []
        self.set_belts(BeltMode.HOLD)
        world.add_controller(self)

    @property
    def proximal_joints(self) -> tuple[int, int]:
        """Joint indices (= child link indices) of the (plus, minus) proximal joints."""
        return tuple(self._proximal)

    @property
    def distal_joints(self) -> tuple[int, int]:
        """Joint indices (= child link indices) of the (plus, minus) distal joints."""
        return tuple(self._distal)

    @property
    def belt_joints(self) -> tuple[int, int, int, int]:
        """Joint indices of the belts, in the order of ``joints.belts``."""
        return tuple(self._belts)

    @property
    def link_names(self) -> dict[int, str]:
        """``{link index: name}`` of the gripper's links (the palm as -1 when it is the base)."""
        return dict(self._link_names)

    # -- setup ------------------------------------------------------------------------------------
    def _apply_contact_parameters(self) -> None:
        c = self.world.contact
        belt_links = set(self._belts)
        tip_links = set(self._distal)  # a distal phalanx's link index is its joint's
        tip_friction = c.belt_friction if c.fingertip_friction is None else c.fingertip_friction
        for link in self._link_names:
            friction = c.belt_friction if link in belt_links else tip_friction if link in tip_links else c.gripper_friction
            self._b.changeDynamics(self.body_id, link, lateralFriction=friction, rollingFriction=c.rolling_friction,
                                   spinningFriction=c.spinning_friction, restitution=c.restitution,
                                   contactStiffness=c.contact_stiffness_npm, contactDamping=c.contact_damping_nspm,
                                   frictionAnchor=int(c.friction_anchor))

    def reset(self, alpha_rad: float, *, distal_rad: float = 0.0) -> None:
        """Teleport the fingers to opening ``alpha_rad`` (distal at ``distal_rad``, belts at 0), motors idle."""
        b = self._b
        for j in self._proximal:
            b.resetJointState(self.body_id, j, alpha_rad, 0.0)
        for j in self._distal:
            b.resetJointState(self.body_id, j, distal_rad, 0.0)
        for j in self._belts:
            b.resetJointState(self.body_id, j, 0.0, 0.0)
        self._belt_previous[:] = 0.0
        self._belt_hold = [0.0] * 4
        self.hold_opening()

    # -- commands ---------------------------------------------------------------------------------
    def set_closing(self, torque_nm: float, *, speed_radps: float | None = None) -> None:
        """Close (positive speed) or open (negative) under a torque limit per proximal joint, N m."""
        self._closing_torque = float(torque_nm)
        self._closing_velocity = self.config.closing_speed_radps if speed_radps is None else float(speed_radps)
        self._motors_dirty = True

    def hold_opening(self) -> None:
        """Stop the fingers where they are (velocity 0 under the contact threshold)."""
        self.set_closing(self.config.contact_torque_nm, speed_radps=0.0)

    def set_belts(self, mode: BeltMode, *, speed_mps: float | None = None, which: tuple[int, ...] = (0, 1, 2, 3)) -> None:
        """Set belts ``which`` (indices into ``joints.belts``) to ``mode``; DRIVE runs at ``speed_mps``
        along the phalanx (default: ``PULL_IN_SIGN`` x the belt speed, i.e. pull in)."""
        speed = PULL_IN_SIGN * self.config.belt_speed_mps if speed_mps is None else float(speed_mps)
        for i in which:
            self._belt_modes[i] = mode
            self._belt_velocity[i] = speed if mode is BeltMode.DRIVE else 0.0
            if mode is BeltMode.HOLD:
                self._belt_hold[i] = self._b.getJointState(self.body_id, self._belts[i])[0]
        self._motors_dirty = True

    # -- sensors ----------------------------------------------------------------------------------
    @property
    def alpha_rad(self) -> float:
        """Opening angle (mean of the two proximal joints; the gear keeps them equal)."""
        return float(np.mean([s[0] for s in self._b.getJointStates(self.body_id, self._proximal)]))

    @property
    def distal_rad(self) -> tuple[float, float]:
        """(plus, minus) distal joint angles (0 extended, positive wrapping)."""
        return tuple(float(s[0]) for s in self._b.getJointStates(self.body_id, self._distal))

    @property
    def motor_torque_nm(self) -> float:
        """Proximal motor torque of the last step, mean over both joints (the closing current), N m."""
        return self._motor_torque

    @property
    def belt_travel_m(self) -> np.ndarray:
        """(4,) accumulated travel of each belt along its phalanx since creation (joint direction), m."""
        return self._belt_travel.copy()

    def belt_forces_n(self) -> np.ndarray:
        """(4,) belt motor forces of the last step (the belt currents), N."""
        return np.array([s[3] for s in self._b.getJointStates(self.body_id, self._belts)])

    def T_world_gripper(self) -> np.ndarray:
        """(4, 4) pose of the palm (gripper frame)."""
        return link_pose(self._b, self.body_id, self.palm_link)

    def contacts_with(self, body: int) -> ContactSummary:
        """Current contacts between the gripper's links and ``body``."""
        points = self._b.getContactPoints(bodyA=self.body_id, bodyB=body)
        links = sorted({self._link_names.get(pt[3], str(pt[3])) for pt in points})
        return ContactSummary(tuple(links), len(points), float(sum(pt[9] for pt in points)))

    def palm_distance_m(self, body: int, *, max_distance_m: float = 0.05) -> float:
        """Distance (m) from ``body`` to the palm box (``max_distance_m`` if farther)."""
        return self.world.closest_distance(self.body_id, body, max_distance_m=max_distance_m, link_a=self.palm_link)

    def log(self, recorder, *, path: str = "sim/gripper") -> None:
        """Log the gripper to a :class:`velvet.viz.Recorder` on the caller's timeline: each link's
        pose (its collision box once, static) and the scalars ``alpha_rad``, ``distal_rad/<finger>``,
        ``motor_torque_nm``, ``belt_travel_m/<belt>`` and ``belt_force_n/<belt>``."""
        if not recorder.enabled:
            return
        if not self._box_links:
            names = {name: index for index, name in self._link_names.items()}
            prefix = self.joints.palm_link[: -len("palm")]  # GripperJoints.for_prefix's naming
            for box in collision_boxes(self.model, include_belts=False) + belt_boxes(self.model):
                link = prefix + box.link
                if link not in names:
                    continue
                self._box_links.append((names[link], link, box))
        if (id(recorder), path) not in self._logged_boxes:  # the boxes once per recorder, static
            for _, link, box in self._box_links:
                recorder.boxes(f"{path}/{link}/box", np.array([box.center_link]), np.array([box.half_extents]),
                               static=True)
            self._logged_boxes.add((id(recorder), path))
        for index, link, _ in self._box_links:
            recorder.transform(f"{path}/{link}", link_pose(self._b, self.body_id, index))
        recorder.scalar(f"{path}/alpha_rad", self.alpha_rad)
        for sign, value in zip(FINGER_SIGNS, self.distal_rad):
            recorder.scalar(f"{path}/distal_rad/{FINGER_NAMES[sign]}", value)
        recorder.scalar(f"{path}/motor_torque_nm", self._motor_torque)
        for name, travel, force in zip(self.joints.belts, self._belt_travel, self.belt_forces_n()):
            recorder.scalar(f"{path}/belt_travel_m/{name}", float(travel))
            recorder.scalar(f"{path}/belt_force_n/{name}", float(force))

    # -- control (called by world.step) -----------------------------------------------------------
    def before_step(self) -> None:
        b, c, body = self._b, self.config, self.body_id
        prox = b.getJointStates(body, self._proximal)
        self._motor_torque = 0.5 * (prox[0][3] + prox[1][3])
        # Velocity and position motors keep their command until it changes: send them only then.
        if self._motors_dirty:
            n = len(self._proximal)
            b.setJointMotorControlArray(body, self._proximal, b.VELOCITY_CONTROL,
                                        targetVelocities=[self._closing_velocity] * n,
                                        forces=[self._closing_torque] * n)
            for i, j in enumerate(self._belts):
                mode = self._belt_modes[i]
                if mode is BeltMode.DRIVE:
                    b.setJointMotorControl2(body, j, b.VELOCITY_CONTROL, targetVelocity=self._belt_velocity[i],
                                            force=c.belt_force_n)
                elif mode is BeltMode.HOLD:
                    b.setJointMotorControl2(body, j, b.POSITION_CONTROL, targetPosition=self._belt_hold[i],
                                            targetVelocity=0.0, force=c.belt_hold_force_n)
                else:
                    b.setJointMotorControl2(body, j, b.VELOCITY_CONTROL, targetVelocity=0.0, force=0.0)
            self._motors_dirty = False
        tendon = c.distal_transmission * max(self._motor_torque, 0.0)
        distal = b.getJointStates(body, self._distal)
        torques = [tendon - c.distal_stiffness_nm_per_rad * (s[0] - c.distal_rest_rad) - c.distal_damping_nms * s[1]
                   for s in distal]
        b.setJointMotorControlArray(body, self._distal, b.TORQUE_CONTROL, forces=torques)  # applies once
        belts = b.getJointStates(body, self._belts)
        for i, state in enumerate(belts):
            q = state[0]
            self._belt_travel[i] += q - self._belt_previous[i]
            if self._belt_modes[i] is not BeltMode.HOLD and abs(q) >= 0.5 * c.belt_reset_m:
                # Put the link back by one reset step keeping its velocity: the surface runs on, the
                # link never reaches its +-belt_travel_m limit.
                q -= math.copysign(c.belt_reset_m, q)
                b.resetJointState(body, self._belts[i], q, state[1])
            self._belt_previous[i] = q

    # -- routines ---------------------------------------------------------------------------------
    def close(self, *, torque_nm: float | None = None, max_time_s: float = 4.0) -> CloseResult:
        """Close under the current threshold until the opening angle stalls (|dalpha| < stall angle for
        ``stall_samples`` samples ``stall_sample_s`` apart) or ``max_time_s`` passes."""
        c = self.config
        torque = c.contact_torque_nm if torque_nm is None else torque_nm
        self.set_closing(torque)
        world = self.world
        start = world.sim_time_s
        sample_steps = world.steps_for(c.stall_sample_s)
        samples = [self.alpha_rad]
        stalled = False
        while world.sim_time_s - start < max_time_s:
            world.step(sample_steps)
            samples.append(self.alpha_rad)
            deltas = np.abs(np.diff(samples[-(c.stall_samples + 1):]))
            if len(deltas) == c.stall_samples and np.all(deltas < c.stall_angle_rad):
                stalled = True
                break
        alpha = samples[-1]
        fully_closed = stalled and alpha >= self.model.alpha_max_rad - c.fully_closed_margin_rad
        at_threshold = self._motor_torque >= AT_THRESHOLD_FRACTION * torque
        return CloseResult(contact=stalled and not fully_closed and at_threshold, fully_closed=fully_closed,
                           stalled=stalled, alpha_rad=alpha, motor_torque_nm=self._motor_torque,
                           duration_s=world.sim_time_s - start)

    def _wrapped(self) -> bool:
        return min(self.distal_rad) > self.config.pull_in_wrap_rad

    def pull_in(self, *, object_body: int | None = None, timeout_s: float | None = None) -> PullInResult:
        """Drive all belts inward at the belt speed until the object is at the palm, both distal
        phalanges wrap, the belts stall, or the timeout; the belts are held (sticky) afterwards."""
        c, world = self.config, self.world
        timeout = c.pull_in_timeout_s if timeout_s is None else timeout_s
        start = world.sim_time_s
        travel0 = self._belt_travel.copy()
        self.set_belts(BeltMode.DRIVE)
        period = world.steps_for(c.belt_stall_period_s)
        previous = self._belt_travel.copy()
        still = 0
        reason = "timeout"
        # Progress from the joint encoders: an object drawn in between the fingers opens them (a
        # wedge) or wraps the distal phalanges; one that slips on the running belts does neither.
        most_open, most_wrapped = self.alpha_rad, min(self.distal_rad)
        last_progress = start
        while world.sim_time_s - start < timeout:
            world.step(period)
            if self._wrapped():
                reason = "wrapped"
                break
            alpha, wrap = self.alpha_rad, min(self.distal_rad)
            if alpha < most_open - c.pull_in_progress_rad or wrap > most_wrapped + c.pull_in_progress_rad:
                most_open, most_wrapped = min(alpha, most_open), max(wrap, most_wrapped)
                last_progress = world.sim_time_s
            elif world.sim_time_s - last_progress >= c.pull_in_progress_window_s:
                reason = "no progress"
                break
            if object_body is not None and self.palm_distance_m(object_body) <= c.palm_reach_m:
                reason = "palm"
                break
            moved = np.abs(self._belt_travel - previous).max()
            previous = self._belt_travel.copy()
            still = still + 1 if moved < c.belt_stall_step_m else 0
            if still >= c.belt_stall_samples:
                reason = "stalled"
                break
        self.set_belts(BeltMode.HOLD)
        inward = float(np.mean((self._belt_travel - travel0) * PULL_IN_SIGN))
        return PullInResult(reason, world.sim_time_s - start, inward, self.distal_rad)

    def regrip(self, *, max_close_s: float = 4.0) -> CloseResult | None:
        """Open by ``regrip_open_rad`` and close again under the contact threshold (after a pull-in that
        made no progress; see GripperSimConfig.regrip_open_rad). None when regripping is off."""
        c = self.config
        if c.regrip_open_rad <= 0:
            return None
        self.set_closing(c.contact_torque_nm, speed_radps=-c.closing_speed_radps)
        self.world.step(self.world.steps_for(c.regrip_open_rad / c.closing_speed_radps))
        return self.close(max_time_s=max_close_s)

    def squeeze(self, *, torque_nm: float | None = None, duration_s: float | None = None) -> None:
        """Raise the closing torque to the final threshold and let the fingers settle."""
        c = self.config
        self.set_closing(c.final_torque_nm if torque_nm is None else torque_nm)
        self.world.step(self.world.steps_for(c.squeeze_s if duration_s is None else duration_s))

    def grasp(self, *, object_body: int | None = None, pull_in: bool = True, max_close_s: float = 4.0,
              pull_in_timeout_s: float | None = None) -> GraspResult:
        """The 2015 driver's routine: close to contact, pull in if something is held and the fingers are
        not fully closed (giving up after ``pull_in_timeout_s``, default the config's), then the final
        squeeze."""
        closed = self.close(max_time_s=max_close_s)
        pulled = regripped = None
        if pull_in and closed.contact:
            pulled = self.pull_in(object_body=object_body, timeout_s=pull_in_timeout_s)
            if pulled.stop_reason == "no progress":
                regripped = self.regrip(max_close_s=max_close_s)
        if closed.contact:
            self.squeeze()
        alpha, distal = self.alpha_rad, self.distal_rad
        fully_closed = alpha >= self.model.alpha_max_rad - self.config.fully_closed_margin_rad
        return GraspResult(closed, pulled, self._wrapped(), alpha, distal, closed.contact and not fully_closed,
                           regripped)


def add_floating_gripper(world: SimWorld, T_world_gripper: np.ndarray, alpha_rad: float, *,
                         model: VelvetFingersModel = VelvetFingersModel(),
                         config: GripperSimConfig = GripperSimConfig(),
                         max_force_n: float = 2000.0) -> tuple[SimulatedGripper, FloatingBase]:
    """A free gripper body at ``T_world_gripper`` (4, 4), opened to ``alpha_rad``, held by a fixed
    constraint (move it with the returned :class:`FloatingBase`)."""
    body = world.load_urdf_text(urdf_text(model), T_world_base=T_world_gripper, fixed_base=False, name="gripper")
    base = FloatingBase(world, body, T_world_gripper, max_force_n=max_force_n)
    gripper = SimulatedGripper(world, body, model=model, config=config)
    gripper.reset(alpha_rad)
    return gripper, base
