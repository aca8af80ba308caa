"""The KUKA LWR 4+ arm, written as a URDF from its Denavit-Hartenberg table, with the Velvet Fingers
gripper on its flange.

pybullet_data ships the LWR's successor (the LBR iiwa), not the LWR 4+ the paper used, so the arm is
generated here from the standard DH table in ../shared/NOTES.md (a = 0; d = 0.3105, 0, 0.40, 0, 0.39,
0, 0.078 m; alpha = +-pi/2 alternating, 0 at the flange; limits +-170 deg on joints 1, 3, 5, 7 and
+-120 deg on 2, 4, 6; link masses 2.35 kg x 5, 1.1 kg, 0.25 kg).

Frames. Standard DH: ``T_{i-1,i} = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``; DH frame 0 is the arm base (z up
the first joint axis), DH frame 7 the flange (z out of the tool flange). A URDF joint applies its
fixed origin *before* its rotation, so URDF link ``lwr_link_i`` is DH frame i-1 rotated by q_i
(``T_base_link_i = T_base_dh_{i-1} Rz(q_i)``; its z is joint i's axis) and joint i+1's origin is
``Tz(d_i) Tx(a_i) Rx(alpha_i)`` in it; the fixed ``lwr_flange`` link is DH frame 7. velvet.execution.
kinematics computes the same frames from the DH table directly, and tests/execution/test_arm.py
checks pybullet's link frames against it.

Geometry. The LWR's links are round aluminium tubes with joint housings; each link here is one capsule
(a cylinder for the base and the flange disc) sized to the real arm's outline, about 0.13 m in diameter
at the shoulder and 0.11 m at the wrist. These are approximations (no CAD model was available), chosen
so that links two joints apart do not touch in the stretched pose and the flange disc clears the
forearm with joint 6 at its +-120 deg limits (both tested); for that the forearm capsule stops 9 cm
short of the wrist centre, so its last 3.5 cm are covered only by the wrist sphere (link 6). The
gripper on the flange does fold onto the forearm at large joint-6 angles, as a real 0.18 m palm
would. Inertias are those of solid cylinders of the link's mass around the capsule.

Gripper. The Velvet Fingers links and joints of :func:`velvet.grasping.gripper.urdf_body_xml` hang
under the flange through the fixed joint ``palm_mount_joint`` at ``ArmConfig.T_flange_gripper``, keeping
their names (``palm``, ``finger_plus_proximal_joint``, ...), so the gripper simulation drives them by
name on the combined body.

Also here: :class:`ArmController` (joint position control along a timed trajectory, a simulation
controller) and :class:`RobotLogger` (the robot's link meshes and poses to a rerun Recorder).
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from ..errors import ConfigError
from ..geometry import is_transform, make_transform
from ..grasping.gripper import VelvetFingersModel, urdf_body_xml

__all__ = [
    "ARM_JOINT_NAMES",
    "ARM_LINK_NAMES",
    "BASE_LINK_NAME",
    "FLANGE_LINK_NAME",
    "GRIPPER_LINK_NAME",
    "GRIPPER_MOUNT_JOINT_NAME",
    "Capsule",
    "ArmConfig",
    "LoadedArm",
    "default_T_flange_gripper",
    "arm_capsules",
    "arm_urdf_text",
    "robot_urdf_text",
    "load_robot",
    "preserved_arm_state",
    "ArmControlConfig",
    "ArmController",
    "capsule_mesh",
    "robot_link_meshes",
    "RobotLogger",
]

N_JOINTS = 7
ARM_JOINT_NAMES = tuple(f"lwr_joint_{i}" for i in range(1, N_JOINTS + 1))
BASE_LINK_NAME = "lwr_base"
ARM_LINK_NAMES = tuple(f"lwr_link_{i}" for i in range(1, N_JOINTS + 1))
FLANGE_LINK_NAME = "lwr_flange"
FLANGE_JOINT_NAME = "lwr_flange_joint"
#: The gripper frame (palm centre, +y approach) is the URDF link "palm" of the gripper fragment.
GRIPPER_LINK_NAME = "palm"
GRIPPER_MOUNT_JOINT_NAME = "palm_mount_joint"  # named by urdf_body_xml

_DEG = math.pi / 180.0
#: The forearm capsule ends this far below the wrist centre (the real forearm narrows there): with the
#: flange disc below, joint 6 reaches +-120 deg without link 5 touching link 7 (checked in test_arm.py).
WRIST_CLEARANCE_M = 0.09
#: Links 4 and 5 share the forearm at this fraction of its length (link 5 is the shorter, tapered end).
FOREARM_SPLIT = 0.45
#: Thickness of the flange disc (link 7's shape) below the flange face; the wrist housing (link 6's
#: sphere) covers the rest of link 7.
FLANGE_DISC_M = 0.025
#: The flange link is a frame, not a body; pybullet needs some mass for it (1 g: negligible).
FLANGE_MASS_KG = 0.001


def default_T_flange_gripper(model: VelvetFingersModel | None = None, *, adapter_m: float = 0.0) -> np.ndarray:
    """(4, 4) gripper frame in the flange frame: the palm base flat on the flange, approach (+y) along
    the flange's z, closing axis (+x) along the flange's x (a quarter turn about x), raised by an
    adapter plate of ``adapter_m`` (assumption: 0, the real mounting adapter's size is not known)."""
    model = model or VelvetFingersModel()
    R_flange_gripper = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    return make_transform(R_flange_gripper, [0.0, 0.0, adapter_m + 0.5 * model.palm_size_m[1]])


@dataclass(frozen=True)
class Capsule:
    """Collision capsule (or cylinder) fixed to a link.

    Attributes:
        link: URDF link name.
        start_link / end_link: (3,) segment end points in the link frame, metres (the capsule is
            the set of points within ``radius_m`` of the segment; a cylinder spans exactly the
            segment and has flat ends).
        radius_m: radius, metres.
        cylinder: a flat-ended cylinder instead of a capsule.
    """

    link: str
    start_link: tuple[float, float, float]
    end_link: tuple[float, float, float]
    radius_m: float
    cylinder: bool = False


@dataclass(frozen=True, eq=False)
class ArmConfig:
    """The KUKA LWR 4+ and its gripper mount (standard DH, SI units).

    Attributes:
        dh_d_m / dh_a_m / dh_alpha_rad: standard DH parameters of joints 1..7 (NOTES.md, checked
            there numerically against a public-domain URDF; theta is the joint angle, no offsets).
        joint_lower_rad / joint_upper_rad: joint limits (+-170 deg on 1, 3, 5, 7; +-120 deg on 2, 4, 6).
        link_masses_kg: masses of links 1..7 (NOTES.md).
        joint_effort_nm / joint_velocity_rad_s: motor limits written into the URDF (assumption: the
            LWR 4+ datasheet figures as commonly quoted, 176/100/38 N m; one speed 1.9 rad/s; not
            verified against a KUKA document).
        joint_acceleration_rad_s2: acceleration used to time paths for execution (assumption: a
            moderate 4 rad/s^2, which the effort limits sustain with the gripper on the flange).
        base_height_m: height of the fixed base cylinder below joint 2's housing (assumption: the
            LWR's 0.11 m base ring).
        link_radius_m: capsule radius of links 1..7 (approximations of the real outline).
        T_flange_gripper: (4, 4) the gripper frame (palm centre, +y approach) in the flange frame (DH
            frame 7); the default puts the palm base on the flange, see :func:`default_T_flange_gripper`.
        gripper: the Velvet Fingers dimensions whose URDF goes on the flange.
    """

    dh_d_m: tuple[float, ...] = (0.3105, 0.0, 0.40, 0.0, 0.39, 0.0, 0.078)
    dh_a_m: tuple[float, ...] = (0.0,) * N_JOINTS
    dh_alpha_rad: tuple[float, ...] = (math.pi / 2, -math.pi / 2, math.pi / 2, -math.pi / 2,
                                       math.pi / 2, -math.pi / 2, 0.0)
    joint_lower_rad: tuple[float, ...] = tuple(-a * _DEG for a in (170, 120, 170, 120, 170, 120, 170))
    joint_upper_rad: tuple[float, ...] = tuple(a * _DEG for a in (170, 120, 170, 120, 170, 120, 170))
    link_masses_kg: tuple[float, ...] = (2.35, 2.35, 2.35, 2.35, 2.35, 1.1, 0.25)
    joint_effort_nm: tuple[float, ...] = (176.0, 176.0, 100.0, 100.0, 100.0, 38.0, 38.0)
    joint_velocity_rad_s: float = 1.9
    joint_acceleration_rad_s2: float = 4.0
    base_height_m: float = 0.11
    link_radius_m: tuple[float, ...] = (0.065, 0.065, 0.065, 0.06, 0.06, 0.055, 0.045)
    T_flange_gripper: np.ndarray = field(default_factory=default_T_flange_gripper)
    gripper: VelvetFingersModel = field(default_factory=VelvetFingersModel)

    def __post_init__(self) -> None:
        for name in ("dh_d_m", "dh_a_m", "dh_alpha_rad", "joint_lower_rad", "joint_upper_rad",
                     "link_masses_kg", "joint_effort_nm", "link_radius_m"):
            if len(getattr(self, name)) != N_JOINTS:
                raise ConfigError(f"ArmConfig.{name}: needs {N_JOINTS} values (one per joint), "
                                  f"got {len(getattr(self, name))}")
        if not all(lo < hi for lo, hi in zip(self.joint_lower_rad, self.joint_upper_rad)):
            raise ConfigError("ArmConfig: every joint_lower_rad must be below its joint_upper_rad")
        T = np.asarray(self.T_flange_gripper, dtype=np.float64)
        if not is_transform(T):
            raise ConfigError("ArmConfig.T_flange_gripper: must be a (4, 4) rigid transform (orthonormal "
                              "rotation, last row 0 0 0 1)")
        object.__setattr__(self, "T_flange_gripper", T)

    @property
    def lower(self) -> np.ndarray:
        """(7,) lower joint limits, rad."""
        return np.array(self.joint_lower_rad)

    @property
    def upper(self) -> np.ndarray:
        """(7,) upper joint limits, rad."""
        return np.array(self.joint_upper_rad)

    @property
    def shoulder_height_m(self) -> float:
        """Height of the shoulder point (joints 1, 2, 3 meet there) above the base."""
        return self.dh_d_m[0]

    @property
    def upper_arm_m(self) -> float:
        """Shoulder to elbow (joint 4) distance."""
        return self.dh_d_m[2]

    @property
    def forearm_m(self) -> float:
        """Elbow to wrist centre (joints 5, 6, 7 meet there) distance."""
        return self.dh_d_m[4]

    @property
    def flange_m(self) -> float:
        """Wrist centre to flange distance along the flange's z."""
        return self.dh_d_m[6]


def arm_capsules(config: ArmConfig) -> list[Capsule]:
    """The arm's collision shapes in its URDF link frames (see the module docstring).

    Long segments (upper arm, forearm) are split between the link at the joint housing and the next
    one at half their length, as on the real arm. Each capsule stops short of the next joint's housing
    by a few cm so that links two apart do not touch in the stretched pose (the gaps are checked in
    tests/execution/test_arm.py).
    """
    d, r = config.dh_d_m, config.link_radius_m
    half_upper = 0.5 * d[2]
    fore_split = FOREARM_SPLIT * d[4]
    # Where a segment is split, each half ends one radius short of the split (the halves' caps meet).
    # The forearm tapers towards the wrist on the real arm; its capsule ends WRIST_CLEARANCE_M below
    # the wrist centre so that the flange disc clears it with joint 6 at its +-120 deg limits.
    fore_end = d[4] - WRIST_CLEARANCE_M - r[4]
    flange_disc_start = d[6] - FLANGE_DISC_M
    return [
        Capsule(BASE_LINK_NAME, (0.0, 0.0, 0.0), (0.0, 0.0, config.base_height_m), 0.07, cylinder=True),
        Capsule(ARM_LINK_NAMES[0], (0.0, 0.0, config.base_height_m + r[0]), (0.0, 0.0, d[0]), r[0]),
        Capsule(ARM_LINK_NAMES[1], (0.0, 0.0, 0.0), (0.0, half_upper - r[1], 0.0), r[1]),
        Capsule(ARM_LINK_NAMES[2], (0.0, 0.0, half_upper + r[2]), (0.0, 0.0, d[2]), r[2]),
        Capsule(ARM_LINK_NAMES[3], (0.0, 0.0, 0.0), (0.0, fore_split - r[3], 0.0), r[3]),
        Capsule(ARM_LINK_NAMES[4], (0.0, 0.0, fore_split + r[4]), (0.0, 0.0, max(fore_end, fore_split + r[4])), r[4]),
        Capsule(ARM_LINK_NAMES[5], (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), r[5]),
        Capsule(ARM_LINK_NAMES[6], (0.0, 0.0, flange_disc_start), (0.0, 0.0, d[6]), r[6], cylinder=True),
    ]


# -------------------------------------------------------------------------------------------- URDF


def _fmt(values) -> str:
    return " ".join(f"{float(v):.17g}" for v in values)


def _rpy_of(R: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw (R = Rz(yaw) Ry(pitch) Rx(roll)) of a rotation matrix."""
    pitch = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
    if math.hypot(R[0, 0], R[1, 0]) < 1e-12:  # gimbal lock: put everything into roll
        return math.atan2(-R[1, 2], R[1, 1]), pitch, 0.0
    return math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])


def _z_to(direction: np.ndarray) -> np.ndarray:
    """A rotation taking +z to the unit vector ``direction``."""
    z = direction / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _capsule_xml(c: Capsule) -> tuple[str, float, np.ndarray, np.ndarray]:
    """(geometry element, length, centre, rotation) of a capsule in its link frame."""
    p0, p1 = np.array(c.start_link), np.array(c.end_link)
    length = float(np.linalg.norm(p1 - p0))
    centre = 0.5 * (p0 + p1)
    R = _z_to(p1 - p0) if length > 0 else np.eye(3)
    if length == 0.0:
        geometry = f'<sphere radius="{c.radius_m:.17g}"/>'
    elif c.cylinder:
        geometry = f'<cylinder radius="{c.radius_m:.17g}" length="{length:.17g}"/>'
    else:
        geometry = f'<capsule radius="{c.radius_m:.17g}" length="{length:.17g}"/>'
    return geometry, length, centre, R


def _cylinder_inertia(mass: float, radius: float, length: float) -> tuple[float, float, float]:
    """(ixx, iyy, izz) of a solid cylinder along z about its centre."""
    side = mass * (3.0 * radius**2 + length**2) / 12.0
    return side, side, 0.5 * mass * radius**2


def _arm_link_xml(capsule: Capsule, mass: float, rgba: str) -> str:
    geometry, length, centre, R = _capsule_xml(capsule)
    # Inertia of a solid cylinder over the capsule's full extent, in the capsule's own axes.
    full = length + (0.0 if capsule.cylinder else 2.0 * capsule.radius_m)
    ixx, iyy, izz = _cylinder_inertia(mass, capsule.radius_m, full)
    origin = f'<origin xyz="{_fmt(centre)}" rpy="{_fmt(_rpy_of(R))}"/>'
    return "\n".join([
        f"  <link name={quoteattr(capsule.link)}>",
        f'    <inertial>{origin}<mass value="{mass:.17g}"/>'
        f'<inertia ixx="{ixx:.9g}" ixy="0" ixz="0" iyy="{iyy:.9g}" iyz="0" izz="{izz:.9g}"/></inertial>',
        f"    <visual>{origin}<geometry>{geometry}</geometry>"
        f'<material name={quoteattr(capsule.link + "_material")}><color rgba="{rgba}"/></material></visual>',
        f"    <collision>{origin}<geometry>{geometry}</geometry></collision>",
        "  </link>",
    ])


def arm_urdf_text(config: ArmConfig, *, name: str = "kuka_lwr4plus") -> str:
    """URDF of the arm alone: ``lwr_base`` (root), ``lwr_link_1..7`` on revolute joints
    ``lwr_joint_1..7`` (axis z of each link frame), and the massless ``lwr_flange`` (DH frame 7) on the
    fixed ``lwr_flange_joint``."""
    return _robot_text(config, name=name, extra_links=(), extra_joints=())


def _robot_text(config: ArmConfig, *, name: str, extra_links, extra_joints) -> str:
    capsules = {c.link: c for c in arm_capsules(config)}
    orange, grey = "1.0 0.45 0.0 1", "0.75 0.75 0.75 1"
    # With a fixed base, pybullet ignores the base's mass; 2 kg keeps the URDF valid if loaded free.
    parts = ['<?xml version="1.0"?>', f"<robot name={quoteattr(name)}>",
             "  <!-- generated by velvet.execution.arm from the KUKA LWR 4+ DH table (ArmConfig) -->",
             _arm_link_xml(capsules[BASE_LINK_NAME], 2.0, grey)]
    parent = BASE_LINK_NAME
    origin_xyz, origin_rpy = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    for i in range(N_JOINTS):
        link = ARM_LINK_NAMES[i]
        parts.append(_arm_link_xml(capsules[link], config.link_masses_kg[i], orange if i % 2 else grey))
        parts.append(
            f'  <joint name={quoteattr(ARM_JOINT_NAMES[i])} type="revolute">\n'
            f"    <parent link={quoteattr(parent)}/><child link={quoteattr(link)}/>\n"
            f'    <origin xyz="{_fmt(origin_xyz)}" rpy="{_fmt(origin_rpy)}"/><axis xyz="0 0 1"/>\n'
            f'    <limit lower="{config.joint_lower_rad[i]:.17g}" upper="{config.joint_upper_rad[i]:.17g}" '
            f'effort="{config.joint_effort_nm[i]:.9g}" velocity="{config.joint_velocity_rad_s:.9g}"/>\n'
            f"  </joint>")
        # Joint i+1 sits at Tz(d_i) Rx(alpha_i) in link i's frame (standard DH, a = 0 along x).
        origin_xyz = (config.dh_a_m[i], 0.0, config.dh_d_m[i])
        origin_rpy = (config.dh_alpha_rad[i], 0.0, 0.0)
        parent = link
    # A frame only; pybullet would give a link without <inertial> 1 kg, so it gets a token 1 g.
    parts.append(f"  <link name={quoteattr(FLANGE_LINK_NAME)}><inertial><mass value=\"{FLANGE_MASS_KG}\"/>"
                 f'<inertia ixx="1e-7" ixy="0" ixz="0" iyy="1e-7" iyz="0" izz="1e-7"/></inertial></link>')
    parts.append(
        f'  <joint name={quoteattr(FLANGE_JOINT_NAME)} type="fixed">\n'
        f"    <parent link={quoteattr(parent)}/><child link={quoteattr(FLANGE_LINK_NAME)}/>\n"
        f'    <origin xyz="{_fmt(origin_xyz)}" rpy="{_fmt(origin_rpy)}"/>\n'
        f"  </joint>")
    parts.extend(extra_links)
    parts.extend(extra_joints)
    parts.append("</robot>")
    return "\n".join(parts) + "\n"


def robot_urdf_text(config: ArmConfig, *, name: str = "kuka_lwr4plus_velvet_fingers") -> str:
    """One URDF of the arm with the Velvet Fingers on its flange (see the module docstring): the
    gripper's links and joints from :func:`velvet.grasping.gripper.urdf_body_xml` (names, frames,
    limits and masses of the planning model), its palm fixed to ``lwr_flange`` at
    ``config.T_flange_gripper`` by ``palm_mount_joint``."""
    gripper = urdf_body_xml(config.gripper, parent_link=FLANGE_LINK_NAME, T_parent_gripper=config.T_flange_gripper)
    return _robot_text(config, name=name, extra_links=[gripper], extra_joints=())


# ------------------------------------------------------------------------------------ in pybullet


@dataclass(frozen=True, eq=False)
class LoadedArm:
    """The arm + gripper body in one pybullet client.

    Attributes:
        client: the pybullet physics client id it lives in.
        body: pybullet body id.
        config: the arm configuration it was built from.
        T_world_base: (4, 4) pose of the arm base (DH frame 0) in the world.
        arm_joints: (7,) pybullet joint indices of lwr_joint_1..7.
        link_index: {URDF link name: pybullet link index}; the root ``lwr_base`` is -1.
        joint_index: {URDF joint name: pybullet joint index}, gripper joints included.
        gripper_link: link index of the gripper frame (``palm``).
        flange_link: link index of ``lwr_flange``.
    """

    client: int
    body: int
    config: ArmConfig
    T_world_base: np.ndarray
    arm_joints: tuple[int, ...]
    link_index: dict[str, int]
    joint_index: dict[str, int]
    gripper_link: int
    flange_link: int

    @classmethod
    def attach(cls, client: int, body: int, *, config: ArmConfig, T_world_base: np.ndarray) -> "LoadedArm":
        """Wrap a body already loaded from :func:`robot_urdf_text` (e.g. by the simulation world's
        own URDF loader, with a fixed base at ``T_world_base``): index its joints and links by name."""
        import pybullet as p

        joints, links = {}, {BASE_LINK_NAME: -1}
        for j in range(p.getNumJoints(body, physicsClientId=client)):
            info = p.getJointInfo(body, j, physicsClientId=client)
            joints[info[1].decode()] = j
            links[info[12].decode()] = j
        missing = [n for n in (*ARM_JOINT_NAMES, FLANGE_JOINT_NAME) if n not in joints]
        if missing or GRIPPER_LINK_NAME not in links:
            raise ConfigError(f"LoadedArm.attach: body {body} is not the arm + gripper of robot_urdf_text "
                              f"(missing {missing or [GRIPPER_LINK_NAME]})")
        T = np.asarray(T_world_base, dtype=np.float64)
        return cls(client=client, body=body, config=config, T_world_base=T,
                   arm_joints=tuple(joints[n] for n in ARM_JOINT_NAMES), link_index=links, joint_index=joints,
                   gripper_link=links[GRIPPER_LINK_NAME], flange_link=links[FLANGE_LINK_NAME])

    def set_joints(self, q: np.ndarray) -> None:
        """Teleport the arm joints to ``q`` (7,) rad (pybullet resetJointState, velocities zero)."""
        import pybullet as p

        q = np.asarray(q, dtype=np.float64)
        if q.shape != (N_JOINTS,):
            raise ConfigError(f"LoadedArm.set_joints: needs {N_JOINTS} joint angles, got shape {q.shape}")
        # One call for all seven joints: ~30 us against ~150 us for seven resetJointState calls.
        p.resetJointStatesMultiDof(self.body, list(self.arm_joints), targetValues=[[float(v)] for v in q],
                                   physicsClientId=self.client)

    def joint_positions(self) -> np.ndarray:
        """(7,) current arm joint angles, rad."""
        import pybullet as p

        states = p.getJointStates(self.body, list(self.arm_joints), physicsClientId=self.client)
        return np.array([s[0] for s in states])

    def link_pose(self, link: str) -> np.ndarray:
        """(4, 4) ``T_world_link`` of a URDF link (its URDF frame, not its centre of mass)."""
        import pybullet as p

        from ..geometry import from_quat_xyzw

        index = self.link_index[link]
        if index == -1:
            position, quat = p.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
        else:
            state = p.getLinkState(self.body, index, computeForwardKinematics=True, physicsClientId=self.client)
            position, quat = state[4], state[5]
        return from_quat_xyzw(np.array(quat), np.array(position))


def load_robot(client: int, *, config: ArmConfig | None = None, T_world_base: np.ndarray | None = None,
               urdf_dir: str | Path | None = None) -> LoadedArm:
    """Load the arm + gripper URDF into pybullet client ``client`` with a fixed base at
    ``T_world_base`` (default identity) and all joints at zero.

    pybullet loads URDFs only from files: the text goes to ``urdf_dir`` (default a temporary folder,
    removed after loading). Self-collision inside pybullet's simulation is left off; the motion
    planner checks the arm's non-adjacent links itself.
    """
    import pybullet as p

    from ..geometry import to_quat_xyzw

    config = config or ArmConfig()
    T = np.eye(4) if T_world_base is None else np.asarray(T_world_base, dtype=np.float64)
    if not is_transform(T):
        raise ConfigError("load_robot: T_world_base must be a (4, 4) rigid transform")
    text = robot_urdf_text(config)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(urdf_dir) if urdf_dir is not None else Path(tmp)
        path = folder / "kuka_lwr4plus_velvet_fingers.urdf"
        path.write_text(text)
        body = p.loadURDF(str(path), basePosition=T[:3, 3].tolist(), baseOrientation=to_quat_xyzw(T).tolist(),
                          useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=client)
    return LoadedArm.attach(client, body, config=config, T_world_base=T)


@contextmanager
def preserved_arm_state(arm: LoadedArm) -> Iterator[None]:
    """Restore the arm joints' positions and velocities on exit: IK and collision checking teleport
    the arm (resetJointState) in the simulation's own client, and the simulation must not notice."""
    import pybullet as p

    states = p.getJointStates(arm.body, list(arm.arm_joints), physicsClientId=arm.client)
    try:
        yield
    finally:
        for j, (position, velocity, *_rest) in zip(arm.arm_joints, states):
            p.resetJointState(arm.body, j, position, targetVelocity=velocity, physicsClientId=arm.client)


# ------------------------------------------------------------------------------------- control


@dataclass(frozen=True)
class ArmControlConfig:
    """Joint position control of the arm in the physics simulation.

    Attributes:
        position_gain / velocity_gain: pybullet POSITION_CONTROL gains (its motor is a velocity
            constraint: v = position_gain * error / dt + velocity_gain * (target_v - v), capped by
            the joint's effort). With the velocity feed-forward, 0.3 / 1.0 tracked a trapezoidal
            path at 1.9 rad/s and 4 rad/s^2 within 0.08 mrad at 240 Hz with the gripper on the
            flange (without it, velocity_gain 0: 7-9 mrad); tests/execution/test_arm.py keeps 1 mrad.
        force_scale: fraction of the URDF effort limits (ArmConfig.joint_effort_nm) the motors may use.
    """

    position_gain: float = 0.3
    velocity_gain: float = 1.0
    force_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.position_gain <= 0 or self.velocity_gain < 0 or not 0 < self.force_scale <= 1.0:
            raise ConfigError("ArmControlConfig: position_gain > 0, velocity_gain >= 0, 0 < force_scale <= 1")


class ArmController:
    """Drives the arm joints along a timed joint trajectory (a simulation controller: the world calls
    :meth:`before_step` before every physics step; register it with ``world.add_controller``).

    Between trajectories it holds the last commanded configuration (initially the current one).
    """

    def __init__(self, arm: LoadedArm, *, time_step_s: float, config: ArmControlConfig | None = None) -> None:
        import pybullet as p

        if time_step_s <= 0:
            raise ConfigError(f"ArmController: time_step_s must be positive, got {time_step_s}")
        self.arm = arm
        self.config = config or ArmControlConfig()
        self.time_step_s = float(time_step_s)
        self._p = p
        self._forces = [self.config.force_scale * f for f in arm.config.joint_effort_nm]
        self._times = np.zeros(1)
        self._q = arm.joint_positions()[None]
        self._velocity = np.zeros((1, N_JOINTS))
        self._t = 0.0

    def follow(self, times_s: np.ndarray, q: np.ndarray) -> None:
        """Start following ``q`` (M, 7) rad at ``times_s`` (M,) s (from 0, increasing; e.g. from
        :func:`velvet.execution.motion.time_path`) now; afterwards hold ``q[-1]``."""
        times = np.asarray(times_s, dtype=np.float64).reshape(-1)
        q = np.asarray(q, dtype=np.float64).reshape(len(times), N_JOINTS)
        if len(times) == 0 or np.any(np.diff(times) <= 0):
            raise ConfigError("ArmController.follow: times_s must be non-empty and strictly increasing")
        self._times, self._q = times - times[0], q
        dt = np.diff(times)[:, None]
        self._velocity = np.vstack([np.diff(q, axis=0) / dt, np.zeros((1, N_JOINTS))]) if len(times) > 1 \
            else np.zeros((1, N_JOINTS))
        self._t = 0.0

    def hold(self, q: np.ndarray | None = None) -> None:
        """Hold ``q`` (7,) (default: the current joint angles)."""
        target = self.arm.joint_positions() if q is None else np.asarray(q, dtype=np.float64).reshape(N_JOINTS)
        self.follow(np.zeros(1), target[None])

    @property
    def done(self) -> bool:
        """The trajectory's last point has been commanded."""
        return self._t >= self._times[-1]

    @property
    def target(self) -> np.ndarray:
        """(7,) the trajectory's joint angles at the current time (where the arm should be now)."""
        return self._sample()[0]

    def _sample(self) -> tuple[np.ndarray, np.ndarray]:
        t = min(self._t, self._times[-1])
        k = int(np.searchsorted(self._times, t, side="right")) - 1
        if k >= len(self._times) - 1:
            return self._q[-1], np.zeros(N_JOINTS)
        f = (t - self._times[k]) / (self._times[k + 1] - self._times[k])
        return self._q[k] + f * (self._q[k + 1] - self._q[k]), self._velocity[k]

    def before_step(self) -> None:
        # pybullet's motor sets the joint velocity to target_v + gain * (target_q - q) / dt for the
        # coming step: with the reference at the step's start the arm lands on the reference at its
        # end (sampling at the end instead runs one step ahead, 8 mrad at 1.9 rad/s and 240 Hz).
        q, velocity = self._sample()
        self._t += self.time_step_s
        arm = self.arm
        self._p.setJointMotorControlArray(arm.body, list(arm.arm_joints), self._p.POSITION_CONTROL,
                                          targetPositions=q.tolist(), targetVelocities=velocity.tolist(),
                                          forces=self._forces,
                                          positionGains=[self.config.position_gain] * N_JOINTS,
                                          velocityGains=[self.config.velocity_gain] * N_JOINTS,
                                          physicsClientId=arm.client)


# ----------------------------------------------------------------------------------- rerun logging


def capsule_mesh(capsule: Capsule, *, segments: int = 16, rings: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Triangle mesh of a capsule (or cylinder) in its link frame: ((V, 3) float vertices in metres,
    (F, 3) int faces), ``segments`` around the axis, ``rings`` per hemispherical cap."""
    p0, p1 = np.array(capsule.start_link), np.array(capsule.end_link)
    length = float(np.linalg.norm(p1 - p0))
    R = _z_to(p1 - p0) if length > 0 else np.eye(3)
    r = capsule.radius_m
    if capsule.cylinder:
        profile = [(0.0, 0.0), (0.0, r), (length, r), (length, 0.0)]  # (z, ring radius), caps closed
    else:
        caps = np.linspace(0.0, 0.5 * math.pi, rings + 1)
        profile = [(-r * math.cos(a), r * math.sin(a)) for a in caps] + \
                  [(length + r * math.sin(a), r * math.cos(a)) for a in caps]
    angle = np.linspace(0.0, 2 * math.pi, segments, endpoint=False)
    ring = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    local = np.concatenate([np.column_stack([rad * ring, np.full(segments, z)]) for z, rad in profile])
    faces = []
    for k in range(len(profile) - 1):
        a, b = k * segments, (k + 1) * segments
        for j in range(segments):
            jn = (j + 1) % segments
            faces.append((a + j, a + jn, b + jn))
            faces.append((a + j, b + jn, b + j))
    return local @ R.T + p0, np.array(faces, dtype=np.int64)


def _box_mesh(center: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    faces = np.array([[0, 2, 3], [0, 3, 1], [4, 5, 7], [4, 7, 6], [0, 1, 5], [0, 5, 4],
                      [2, 6, 7], [2, 7, 3], [0, 4, 6], [0, 6, 2], [1, 3, 7], [1, 7, 5]], dtype=np.int64)
    return corners * half + center, faces


def robot_link_meshes(config: ArmConfig) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{URDF link name: (vertices (V, 3) m, faces (F, 3))}`` of the robot's collision geometry in
    each link's frame: the arm's capsules and the gripper's boxes (for logging, not for physics)."""
    from ..grasping.gripper import belt_boxes, collision_boxes

    meshes = {c.link: capsule_mesh(c) for c in arm_capsules(config)}
    for box in collision_boxes(config.gripper, include_belts=False) + belt_boxes(config.gripper):
        meshes[box.link] = _box_mesh(np.array(box.center_link), np.array(box.half_extents))
    return meshes


class RobotLogger:
    """Logs the robot to a :class:`velvet.viz.Recorder`: each link's mesh once (static, at
    ``<path>/<link>/mesh``) and its world pose at every :meth:`log` (``<path>/<link>``), on whatever
    timeline the caller set (``sim_time`` during execution)."""

    def __init__(self, recorder, arm: LoadedArm, *, path: str = "sim/robot") -> None:
        self.recorder = recorder
        self.arm = arm
        self.path = path
        self._meshes = robot_link_meshes(arm.config) if recorder.enabled else {}
        self._logged_meshes = False

    def log(self) -> None:
        """Log the current link poses (and the meshes the first time)."""
        if not self.recorder.enabled:
            return
        for link in self._meshes:
            self.recorder.transform(f"{self.path}/{link}", self.arm.link_pose(link))
        if not self._logged_meshes:
            for link, (vertices, faces) in self._meshes.items():
                self.recorder.mesh(f"{self.path}/{link}/mesh", vertices, faces, static=True)
            self._logged_meshes = True
