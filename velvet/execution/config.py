"""Settings of the simulated world, its contacts, the simulated Velvet Fingers and the grasp-outcome test.

One frozen dataclass per component; every default is documented with where it comes from (NOTES.md:
the 2015 driver's grasp routine and the pybullet belt facts) or why it was chosen (assumption). SI
units throughout.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

from ..errors import ConfigError

__all__ = ["WorldConfig", "ContactConfig", "GripperSimConfig", "GraspTestConfig", "ObjectConfig", "BeltMode",
           "PULL_IN_SIGN", "STANDARD_GRAVITY_MPS2"]

#: Standard gravity, m/s^2.
STANDARD_GRAVITY_MPS2 = 9.80665

#: Sign of a belt joint's velocity that moves the belt surface towards the palm ("pull in"). Each
#: belt is a prismatic link whose axis is its phalanx's +x (from the joint towards the tip, see
#: velvet.grasping.gripper), so the surface moves towards the palm for negative joint velocities.
PULL_IN_SIGN = -1.0


class BeltMode(enum.Enum):
    """What a belt does (NOTES.md: the belt is a prismatic link along its phalanx).

    DRIVE: velocity control at a given speed (the conveyor runs).
    HOLD: position control at its current travel ("sticky": the surface does not move).
    FREE: no motor force ("slippy": the surface slides freely with the object).
    """

    DRIVE = "drive"
    HOLD = "hold"
    FREE = "free"


def _positive(owner: str, **values: float) -> None:
    for name, value in values.items():
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ConfigError(f"{owner}: {name} must be a positive finite number, got {value!r}")


@dataclass(frozen=True)
class WorldConfig:
    """The pybullet world.

    Attributes:
        time_step_s: physics step, s. 1/480 s, half pybullet's default: Bullet's iterative solver does not
            converge on a box pinched between the fingertips at 1/240 s (the object crept 3.5 mm/s out
            of a 47 N squeeze and "slipped 21 mm" although friction could hold 8x its weight); at 1/480 s
            with friction anchors it held with 5.4 mm total slip, at 1/1000 s 3.2 mm, at twice the solver
            iterations and 1/240 s 3.7 mm at 1.4x the cost of 1/480 s (scripts/eval_grasps.py cases).
        gravity_mps2: magnitude of gravity along world -z.
        solver_iterations: constraint solver iterations per step (pybullet's default is 50; with it the
            belts pulling a box squeezed between the distal phalanges ran unevenly (one finger's belts
            lagged) and the two fingers' distal angles differed by 0.05 rad; at 150 all belts ran
            at 60-65 mm/s and the distal angles agreed within 0.003 rad; with one finger blocked the
            gear let the other one run 0.0094 rad ahead at 50, 0.0003 rad at 150).
        table_size_m: (x, y, thickness) of the table top box.
        table_height_m: height of the table's top surface above the world origin (a typical 0.70 m
            lab table; the object frame's z = 0 rests on it).
        table_friction: lateral friction coefficient of the table surface (assumption: wood/laminate).
    """

    time_step_s: float = 1.0 / 480.0
    gravity_mps2: float = STANDARD_GRAVITY_MPS2
    solver_iterations: int = 150
    table_size_m: tuple[float, float, float] = (1.2, 0.8, 0.04)
    table_height_m: float = 0.70
    table_friction: float = 0.5

    def __post_init__(self) -> None:
        _positive("WorldConfig", time_step_s=self.time_step_s, table_height_m=self.table_height_m)
        if self.gravity_mps2 < 0:
            raise ConfigError(f"WorldConfig: gravity_mps2 must be >= 0 (it points along -z), got {self.gravity_mps2}")
        if self.solver_iterations < 1:
            raise ConfigError(f"WorldConfig: solver_iterations must be >= 1, got {self.solver_iterations}")
        _positive("WorldConfig", **{f"table_size_m[{i}]": v for i, v in enumerate(self.table_size_m)})


@dataclass(frozen=True)
class ContactConfig:
    """Contact parameters applied with ``changeDynamics`` to the gripper's links and to objects.

    Bullet combines the two bodies' lateral friction by multiplication, so the effective
    belt-object friction is ``belt_friction * object_friction``; rolling and spinning friction
    combine as ``r_a mu_b + mu_a r_b`` (lengths weighted by the other body's friction: belt-object
    torsion 3 mm x 0.8 + 1.0 x 3 mm = 5.4 mm). Bullet applies spinning friction only to contacts
    whose rolling friction is positive.

    Soft contacts: ``contactStiffness`` / ``contactDamping`` replace Bullet's rigid contact (ERP/CFM)
    by a spring-damper along the normal, so a squeezed object sinks in by force / stiffness (the belts
    are rubber on a compliant backing) and the contact patch carries torsional (spinning) friction.

    Attributes:
        belt_friction: lateral friction of the belt links (assumption: rubber belt, mu ~ 1).
        gripper_friction: lateral friction of the palm and the proximal phalanx bodies (assumption:
            plastic; NOTES.md: 0.2 in the VF2 Gazebo model, which modelled no belts).
        fingertip_friction: lateral friction of the distal phalanx bodies (None: ``belt_friction``). A
            phalanx's belt runs round a pulley at each end (VF2), so a fingertip touches with belt, but the
            simulated belt is a box on the phalanx's inner face and the tip is the phalanx body. Plastic
            there let the flat box, pinched at its top edges by the fingertips, slide out: its best
            pinch held 0 of 4 tests under 1-2 mm / 0.5-1 deg pose noise with pull-in, 4 of 4 with belt friction.
        object_friction: lateral friction of simulated objects (assumption: cardboard/plastic 0.8, so
            belt-object mu = 0.8).
        rolling_friction: rolling friction (m) of gripper links and objects (small: keeps a ball from
            rolling forever on the table without changing grasps).
        spinning_friction: torsional friction (m) about the contact normal, gripper links and objects
            (assumption: a few mm, a soft contact patch's radius scale).
        restitution: coefficient of restitution (0: no bouncing, grasping is quasi-static).
        contact_stiffness_npm: normal stiffness of soft contacts on the gripper's belts and objects, N/m
            (assumption: a 15 N squeeze sinks ~1 mm into rubber belts).
        contact_damping_nspm: normal damping of soft contacts, N s/m (about critical for a 0.3-1 kg
            object on that stiffness).
        friction_anchor: Bullet's friction anchors on the gripper's links, objects and the table: a
            sticking contact keeps its anchor point between steps instead of being re-created, so static
            friction holds without creep (without them the pinched box above crept out at any time step
            or contact stiffness tried: 1.5e4-1e6 N/m, 1/240-1/1000 s).
    """

    belt_friction: float = 1.0
    gripper_friction: float = 0.5
    fingertip_friction: float | None = None
    object_friction: float = 0.8
    rolling_friction: float = 1e-4
    spinning_friction: float = 3e-3
    restitution: float = 0.0
    contact_stiffness_npm: float = 1.5e4
    contact_damping_nspm: float = 200.0
    friction_anchor: bool = True

    def __post_init__(self) -> None:
        _positive("ContactConfig", belt_friction=self.belt_friction, gripper_friction=self.gripper_friction,
                  object_friction=self.object_friction, contact_stiffness_npm=self.contact_stiffness_npm,
                  contact_damping_nspm=self.contact_damping_nspm)
        if self.fingertip_friction is not None:
            _positive("ContactConfig", fingertip_friction=self.fingertip_friction)
        for name in ("rolling_friction", "spinning_friction", "restitution"):
            if getattr(self, name) < 0:
                raise ConfigError(f"ContactConfig: {name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class GripperSimConfig:
    """The simulated Velvet Fingers: actuator, springs, belts and the 2015 driver's grasp routine.

    Closing actuator: one motor drives both proximal joints; the two are coupled by a pybullet gear
    constraint (ratio 1:1, pybullet ignores <mimic>), each proximal joint runs a velocity motor at
    ``closing_speed_radps`` whose torque is limited to the current threshold (current control:
    torque = motor constant x current, so a current threshold is a torque threshold).

    Distal joints: passive, with a torsion spring ``-k (q - q_rest)`` (q_rest below the joint's 0
    stop, so the spring is preloaded and holds the distal phalanx extended in free motion) plus the
    tendon share ``distal_transmission`` of the proximal motor torque: when the proximal phalanx is
    blocked, the motor's torque rises to the threshold and the distal phalanx keeps wrapping.

    Attributes:
        closing_speed_radps: proximal joint speed while closing, rad/s (assumption: ~1 s to close).
        contact_torque_nm: current threshold of closing, as torque per proximal joint, N m
            (assumption: 11 N at the fingertip).
        final_torque_nm: threshold of the final squeeze after the pull-in, N m per joint (the 2015
            driver raises the closing current; assumption: three times the contact threshold, see
            distal_transmission).
        stall_sample_s / stall_angle_rad / stall_samples: contact = the opening angle moves less
            than 0.01 rad between 3 consecutive samples 0.2 s apart (NOTES.md, 2015 driver).
        fully_closed_margin_rad: a stall within this of alpha_max is "fully closed" (nothing held).
        distal_stiffness_nm_per_rad: distal torsion spring stiffness (assumption).
        distal_rest_rad: spring rest angle; below 0, so the spring presses the distal phalanx against
            its extended stop with ``k * |rest|`` (assumption: 0.15 N m, above the tendon share of
            the torque free closing needs, even against the fingers' weight; at the contact
            threshold the distal phalanx wraps to about 1 rad when nothing stops it).
        distal_damping_nms: viscous damping of the distal joints (keeps the explicit spring stable).
        distal_transmission: distal tendon torque per unit proximal motor torque (assumption: 0.3;
            at the contact threshold an unobstructed distal phalanx wraps to ~1 rad). What holds an
            envelope is this ratio, not the squeeze: under the lift the proximal phalanges push the
            object out through the fingertips unless the distal ones hold it in. Measured on 11
            planned grasps (4 envelopes of the ball, 3 of the tall box, drum, keg, 2 pinches):
            0.2 with a 3 N m squeeze held 4 (every ball envelope slid out, the distal phalanges
            opening from 0.45 rad to 0), 0.2 with 6 N m held 3, 0.3 with 4.5 N m held 8, 0.4 with
            3 N m held 6 of 8 tried; with 0.4 an earlier gripper wrapped past the pull-in's 0.2 rad
            stop criterion at contact on boxes held at the fingertips, and pull-in never ran.
        belt_speed_mps: belt speed when driven (NOTES.md: the 2015 driver pulls in at 60 mm/s).
        belt_force_n: belt motor force limit, N (below the URDF's 50 N effort; assumption: 30 N,
            with 10 N belts slipped under a box wedged between the fingers instead of pulling it).
        belt_reset_m: a belt link is put back by this travel whenever it is half of it away from its
            rest position, keeping its velocity, so it stays within +-belt_reset_m / 2 of rest and never
            reaches its joint limit (NOTES.md: ~1 cm). 2 mm: the belt box then never uncovers its
            phalanx (the model's belt_overhang_m must be at least half of it, checked); with 1 cm
            resets from rest, a belt pulling in uncovered up to 1 cm of the fingertip.
        belt_hold_force_n: force limit holding a belt (sticky mode), N.
        pull_in_timeout_s: pull-in gives up after this (NOTES.md: 15 s).
        pull_in_wrap_rad: pull-in stops when both distal phalanges are wrapped beyond this (0.2 rad).
        pull_in_progress_rad / pull_in_progress_window_s: pull-in also stops when in the last window
            the fingers opened no further and no distal phalanx wrapped further than before by this
            much (beyond the 2015 driver, whose operator stopped it by hand). Measured on a box pinched
            at the fingertips: drawn in, it opened the fingers by 0.11 rad in 0.4 s at 60 mm/s, then
            slipped back on the belts and repeated that cycle until the 15 s timeout (0.9 m of belt).
            0.3 s: 0.01 rad (the stall test's resolution) is a fifth of what that box gained per 0.1 s, and
            belts rubbing on an object that does not come in turn it: the flat box's 10 lowest-energy
            pinches (of 400) held 1 with a 1 s window, 10 with 0.3 s and the regrip below, 8 without
            pull-in; ball, keg, drum and tall box 10 of 10 either way.
        belt_stall_step_m / belt_stall_period_s / belt_stall_samples: belts stalled = they moved less
            than 1e-4 m per 10 ms for 20 consecutive samples (NOTES.md; measured on the belt's
            commanded travel relative to the phalanx, which stops when the motor saturates).
        regrip_open_rad: after a pull-in that made no progress (the belts slid on the object) the fingers
            open by this much and close again before the final squeeze (0: never). The sliding belts
            turn what they rub on: a flat box pinched at its top edges, held without pull-in, crept out
            of the fingers after a 1.5 s pull-in (23 mm during the hold, turned 2.5 deg), and held
            again when re-closed on first (beyond the 2015 driver).
        palm_reach_m: the object "reached the palm" when it is within this of the palm box.
        squeeze_s: duration of the final squeeze, s (time for the fingers to settle under it).
        gear_max_force: maximal force of the gear constraint (it must never give: far above the
            motor torques).
    """

    closing_speed_radps: float = 1.0
    contact_torque_nm: float = 1.5
    final_torque_nm: float = 4.5
    stall_sample_s: float = 0.2
    stall_angle_rad: float = 0.01
    stall_samples: int = 3
    fully_closed_margin_rad: float = 0.02
    distal_stiffness_nm_per_rad: float = 0.3
    distal_rest_rad: float = -0.5
    distal_damping_nms: float = 0.02
    distal_transmission: float = 0.3
    belt_speed_mps: float = 0.06
    belt_force_n: float = 30.0
    belt_reset_m: float = 0.002
    belt_hold_force_n: float = 50.0
    pull_in_timeout_s: float = 15.0
    pull_in_wrap_rad: float = 0.2
    pull_in_progress_rad: float = 0.01
    pull_in_progress_window_s: float = 0.3
    belt_stall_step_m: float = 1e-4
    belt_stall_period_s: float = 0.01
    belt_stall_samples: int = 20
    regrip_open_rad: float = 0.1
    palm_reach_m: float = 0.003
    squeeze_s: float = 0.5
    gear_max_force: float = 1000.0

    def __post_init__(self) -> None:
        _positive("GripperSimConfig", closing_speed_radps=self.closing_speed_radps,
                  contact_torque_nm=self.contact_torque_nm, final_torque_nm=self.final_torque_nm,
                  stall_sample_s=self.stall_sample_s, stall_angle_rad=self.stall_angle_rad,
                  distal_stiffness_nm_per_rad=self.distal_stiffness_nm_per_rad, belt_speed_mps=self.belt_speed_mps,
                  belt_force_n=self.belt_force_n, belt_reset_m=self.belt_reset_m,
                  pull_in_timeout_s=self.pull_in_timeout_s, belt_stall_period_s=self.belt_stall_period_s,
                  pull_in_progress_rad=self.pull_in_progress_rad,
                  pull_in_progress_window_s=self.pull_in_progress_window_s,
                  gear_max_force=self.gear_max_force)
        if self.regrip_open_rad < 0:
            raise ConfigError(f"GripperSimConfig: regrip_open_rad must be >= 0, got {self.regrip_open_rad}")
        if self.stall_samples < 1 or self.belt_stall_samples < 1:
            raise ConfigError("GripperSimConfig: stall_samples and belt_stall_samples must be >= 1")
        if self.distal_rest_rad > 0:
            raise ConfigError(f"GripperSimConfig: distal_rest_rad {self.distal_rest_rad} must be <= 0 (the spring "
                              "holds the distal phalanx extended)")


@dataclass(frozen=True)
class ObjectConfig:
    """Simulated objects from meshes.

    Attributes:
        density_kgpm3: uniform density of the solid the mesh encloses (assumption: 150 kg/m^3, a
            hollow household object - a 14 cm ball weighs 0.22 kg, the flat box 0.29 kg).
        convex_tolerance: a mesh whose volume is within this fraction of its convex hull's is
            simulated by the hull (one exact convex shape, no decomposition).
        coacd_threshold: coacd's concavity threshold (its default 0.05).
        coacd_max_hulls: at most this many convex parts (-1: coacd decides).
        coacd_seed: coacd's random seed (fixed: the same mesh always gives the same parts).
        max_hull_vertices: vertices kept per convex part (farthest-point sampled). Contact queries
            cost grows with them: the 14 cm ball's 8 066-vertex hull ran at 150 steps/s with the
            gripper closed on it, at 32-256 vertices 0.7-2.3k steps/s (no trend under load 8; 256 is
            coacd's own default and puts a 14 cm ball's hull within ~0.5 mm of the sphere).
        collision_margin_m: Bullet's collision margin of the convex parts. pybullet's default for
            mesh shapes (1 mm) makes an object 1 mm fatter than its mesh (a box 5 mm from another
            measured 4 mm; objects floated 0.9 mm above the table), so grasps planned within 2 mm
            of the surface started "3 mm deep"; 0 keeps the parts exactly the mesh's hulls.
        cache_dir: folder of the decomposition cache (one .npz per mesh hash and settings); None:
            memory only (per process).
    """

    density_kgpm3: float = 150.0
    convex_tolerance: float = 0.005
    coacd_threshold: float = 0.05
    coacd_max_hulls: int = -1
    coacd_seed: int = 0
    max_hull_vertices: int = 256
    collision_margin_m: float = 0.0
    cache_dir: str | None = None

    def __post_init__(self) -> None:
        _positive("ObjectConfig", density_kgpm3=self.density_kgpm3, coacd_threshold=self.coacd_threshold)
        if self.convex_tolerance < 0:
            raise ConfigError(f"ObjectConfig: convex_tolerance must be >= 0, got {self.convex_tolerance}")


@dataclass(frozen=True)
class GraspTestConfig:
    """The grasp-outcome test: close at a stored grasp, optionally pull in, lift, hold, shake.

    Attributes:
        pull_in: run the pull-in routine after contact (the paper's strategy) before the squeeze.
        settle_s: the object settles on the table this long before the gripper closes.
        penetration_tolerance_m: the opened gripper may start at most this deep in the object or the
            table (the planner tolerates 1-2 mm on soft belts; deeper = the grasp is not executable).
        max_close_s: closing gives up after this (a stall is normally detected within ~1.5 s).
        lift_m / lift_speed_mps: lift by 10 cm (issue 15) at this speed.
        hold_s: hold still for 2 s (issue 15).
        shake_amplitude_m / shake_frequency_hz / shake_cycles: sinusoidal shake along world x, y and z
            in turn (assumption: 2 cm at 2 Hz peaks at 3.2 m/s^2, a brisk arm motion).
        max_slip_m / max_slip_rad: success needs the object to move less than this relative to the
            gripper from the end of the grasp to the end of the shake (assumption: 2 cm / 0.35 rad;
            farther is a grasp that slides out).
        min_clearance_m: and to be this far above the table at the end (it was lifted, not dropped).
        pose_noise_m / pose_noise_rad: standard deviation of a random perturbation of the grasp pose
            (issue 11's 1 cm / 5 deg experiments; 0: the stored pose), drawn from the seed.
        gripper: the simulated gripper.
        contact: contact parameters.
        world: the world.
        objects: object simulation settings.
    """

    pull_in: bool = False
    settle_s: float = 0.2
    penetration_tolerance_m: float = 0.002
    max_close_s: float = 4.0
    lift_m: float = 0.10
    lift_speed_mps: float = 0.10
    hold_s: float = 2.0
    shake_amplitude_m: float = 0.02
    shake_frequency_hz: float = 2.0
    shake_cycles: int = 2
    max_slip_m: float = 0.02
    max_slip_rad: float = 0.35
    min_clearance_m: float = 0.03
    pose_noise_m: float = 0.0
    pose_noise_rad: float = 0.0
    gripper: GripperSimConfig = field(default_factory=GripperSimConfig)
    contact: ContactConfig = field(default_factory=ContactConfig)
    world: WorldConfig = field(default_factory=WorldConfig)
    objects: ObjectConfig = field(default_factory=ObjectConfig)

    def __post_init__(self) -> None:
        _positive("GraspTestConfig", max_close_s=self.max_close_s, lift_speed_mps=self.lift_speed_mps,
                  max_slip_m=self.max_slip_m, max_slip_rad=self.max_slip_rad)
        for name in ("settle_s", "penetration_tolerance_m", "lift_m", "hold_s", "shake_amplitude_m",
                     "pose_noise_m", "pose_noise_rad", "min_clearance_m"):
            if getattr(self, name) < 0:
                raise ConfigError(f"GraspTestConfig: {name} must be >= 0, got {getattr(self, name)}")
        if self.shake_cycles < 0:
            raise ConfigError(f"GraspTestConfig: shake_cycles must be >= 0, got {self.shake_cycles}")
