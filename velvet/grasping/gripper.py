"""Parametric Velvet Fingers planning model: kinematics, preset contacts, collision boxes, URDF.

The paper's planning assumption: each finger has one proximal joint with angle ``alpha``, both
fingers move symmetrically (one motor), and the passive, spring-loaded distal joints stay extended
while planning; the mechanism and the belts finish the grasp at execution time.

Gripper frame (DESIGN.md): origin at the centre of the palm box, +y the approach direction (towards
the fingertips), +x the lateral axis along which the fingers close, z = x cross y. Finger "plus"
has its proximal joint at +x, finger "minus" at -x.

Finger-local frame (the proximal link frame, at the proximal joint): +x along the phalanx from the
joint towards the tip, +y the inner (belt) side facing the other finger when closed, +z = x cross y.
For finger "plus" at alpha = 0 it coincides with the gripper axes; finger "minus" is the mirror
image, its base rotation is a half turn about y. Both fingers then rotate by +alpha about their own
local z: alpha = 0 is fully open (fingers sideways along +-x, belts facing the approach direction),
alpha = pi/2 is closed (fingers parallel along +y, belts facing each other).

Every dimension is a field of :class:`VelvetFingersModel`. The defaults are VF2-derived (the 2012
prototype's dimensions were not found; see ../shared/NOTES.md); the ones marked "assumption" are
not in any source and are the simplest choice consistent with the others.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from xml.sax.saxutils import quoteattr

import numpy as np

__all__ = [
    "FINGER_SIGNS",
    "FINGER_NAMES",
    "Box",
    "ContactSet",
    "VelvetFingersModel",
    "link_frames",
    "collision_boxes",
    "contact_set",
    "contacts_gripper",
    "SurfaceSamples",
    "surface_samples",
    "box_corners",
    "samples_gripper",
    "urdf_text",
    "urdf_body_xml",
]

#: Lateral side of each finger's proximal joint (+1: at +x, -1: at -x) and its name in links/joints.
FINGER_SIGNS = (1, -1)
FINGER_NAMES = {1: "finger_plus", -1: "finger_minus"}

#: Base rotation of a finger's local frame in the gripper frame (before the joint rotation):
#: identity for the plus finger, a half turn about y for its mirror image.
_FINGER_BASE_ROTATION = {1: np.eye(3), -1: np.diag([-1.0, 1.0, -1.0])}
_FINGER_BASE_RPY = {1: (0.0, 0.0, 0.0), -1: (0.0, math.pi, 0.0)}


@dataclass(frozen=True)
class VelvetFingersModel:
    """Dimensions (metres, radians, kilograms) of the Velvet Fingers planning model.

    Attributes:
        palm_size_m: (x lateral, y approach, z) edge lengths of the palm box (VF2: 0.18 x 0.13 x 0.10;
            assumption: 0.10 along the approach so the proximal joints sit 0.021 m above the palm
            face, clear of the fingers' backs at alpha = 0, and 0.13 along z to hold the 0.11 m wide
            finger roots).
        joint_height_m: proximal joint axes above the palm base, along +y (VF2: 0.121).
        joint_lateral_m: proximal joint axes at +-this along x (VF2: 0.016).
        finger_length_m: joint axis to fingertip with the distal phalanx extended (VF2: 0.135).
        proximal_length_m: proximal joint to distal joint (assumption: about half of the finger,
            the remaining 0.065 m is the distal phalanx).
        belt_inset_m: inner belt surface from the joint axis, along the finger-local +y (VF2: 0.0145;
            with joint_lateral_m it gives the 3 mm closed gap).
        finger_back_m: outer (back) surface from the joint axis, along local -y (assumption:
            symmetric with the belt side).
        belt_thickness_m: thickness of the belt layer on the inner side (assumption; the URDF's belt
            links, the phalanx boxes stop below it).
        finger_width_root_m / finger_width_tip_m: finger width along local z at the root and at the
            tip (VF2: 0.11, 0.07); each phalanx box takes the width at its root end, so the boxes
            contain the tapered finger.
        alpha_min_rad / alpha_max_rad: proximal joint range (VF2: 0 open, pi/2 closed parallel).
        distal_max_rad: distal joint range in the URDF (assumption: wraps up to a right angle).
        belt_travel_m: belt prismatic joint range +- (the simulation resets it every ~1 cm of travel).
        belt_overhang_m: the URDF's belt boxes reach this far past both ends of their phalanx, so a
            belt link moved by up to this along the phalanx still covers the phalanx body below it
            (the simulation keeps every belt within +-belt_overhang_m by its resets). With belts
            exactly the phalanx's length, a belt run towards the palm uncovered the fingertip's last
            millimetres, and a box pinched at the fingertips rested on the bare phalanx (friction
            0.4, no drive) for most of a pull-in instead of on the belt.
        palm_mass_kg / finger_mass_kg / belt_mass_kg: masses (VF2: palm 0.8, finger 0.5; belt
            assumption: 0.01 each, taken out of the phalanx masses).
        pinch_tip_inset_m: pinch contacts sit this far from the fingertip along the distal phalanx
            (assumption: "near the fingertips" of Fig. 2, inside the rounded tip).
        pinch_spread_m: pinch contacts at +- this along local z (assumption: a quarter of the tip width,
            so the two contacts per finger see the object's surface orientation across the finger).
        envelope_fractions: positions of the envelope contacts along the proximal phalanx, as
            fractions of its length (assumption: one near the root, one near the distal joint).
    """

    palm_size_m: tuple[float, float, float] = (0.18, 0.10, 0.13)
    joint_height_m: float = 0.121
    joint_lateral_m: float = 0.016
    finger_length_m: float = 0.135
    proximal_length_m: float = 0.070
    belt_inset_m: float = 0.0145
    finger_back_m: float = 0.0145
    belt_thickness_m: float = 0.002
    finger_width_root_m: float = 0.11
    finger_width_tip_m: float = 0.07
    alpha_min_rad: float = 0.0
    alpha_max_rad: float = math.pi / 2
    distal_max_rad: float = math.pi / 2
    belt_travel_m: float = 0.02
    belt_overhang_m: float = 0.001
    palm_mass_kg: float = 0.8
    finger_mass_kg: float = 0.5
    belt_mass_kg: float = 0.01
    pinch_tip_inset_m: float = 0.01
    pinch_spread_m: float = 0.0175
    envelope_fractions: tuple[float, float] = (0.3, 0.8)

    def __post_init__(self) -> None:
        from ..errors import ConfigError

        if not 0 < self.proximal_length_m < self.finger_length_m:
            raise ConfigError(f"VelvetFingersModel: proximal_length_m {self.proximal_length_m} must lie in "
                              f"(0, finger_length_m={self.finger_length_m})")
        if self.joint_height_m - self.finger_back_m < self.palm_size_m[1]:
            raise ConfigError("VelvetFingersModel: the fingers' backs at alpha = 0 would cut into the palm; "
                              "raise joint_height_m or shorten palm_size_m[1]")
        if not self.alpha_min_rad < self.alpha_max_rad:
            raise ConfigError("VelvetFingersModel: alpha_min_rad must be below alpha_max_rad")

    # -- derived geometry ------------------------------------------------------------------------
    @property
    def distal_length_m(self) -> float:
        return self.finger_length_m - self.proximal_length_m

    @property
    def palm_base_y_m(self) -> float:
        """y of the palm base (the gripper origin is the palm box centre)."""
        return -0.5 * self.palm_size_m[1]

    @property
    def palm_face_y_m(self) -> float:
        """y of the palm face the fingers stand on."""
        return 0.5 * self.palm_size_m[1]

    @property
    def joint_y_m(self) -> float:
        """y of the proximal joint axes in the gripper frame."""
        return self.palm_base_y_m + self.joint_height_m

    def joint_position(self, sign: int) -> np.ndarray:
        """(3,) proximal joint position of finger ``sign`` in the gripper frame, metres."""
        return np.array([sign * self.joint_lateral_m, self.joint_y_m, 0.0])

    def finger_width_at(self, x_m: float | np.ndarray) -> float | np.ndarray:
        """Finger width (m) along local z at distance ``x_m`` from the joint (linear taper)."""
        f = np.clip(np.asarray(x_m, dtype=np.float64) / self.finger_length_m, 0.0, 1.0)
        return self.finger_width_root_m + f * (self.finger_width_tip_m - self.finger_width_root_m)

    def max_opening_m(self) -> float:
        """Widest gap between the belt surfaces of the fingertips (alpha = alpha_min), metres.

        An object must have a section at most this wide to fit between the fingertips.
        """
        a = self.alpha_min_rad
        tip_x = self.joint_lateral_m + self.finger_length_m * math.cos(a) - self.belt_inset_m * math.sin(a)
        return 2.0 * tip_x

    def closed_gap_m(self) -> float:
        """Gap between the belt surfaces at alpha = alpha_max (VF2: about 3 mm)."""
        return 2.0 * (self.joint_lateral_m - self.belt_inset_m * math.sin(self.alpha_max_rad))

    def finger_rotation(self, sign: int, alpha_rad: float) -> np.ndarray:
        """(3, 3) rotation of finger ``sign``'s proximal link frame in the gripper frame at ``alpha``."""
        return _rot_z(sign * alpha_rad) @ _FINGER_BASE_ROTATION[sign]


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _frame(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def link_frames(model: VelvetFingersModel, alpha_rad: float, *, distal_rad: float = 0.0,
                belt_m: float = 0.0) -> dict[str, np.ndarray]:
    """Forward kinematics: ``{link name: T_gripper_link}`` (4, 4) for opening ``alpha_rad``.

    Links: ``palm`` (the gripper frame) and, per finger, ``<finger>_proximal`` (at the proximal
    joint), ``<finger>_distal`` (at the distal joint, rotated by ``distal_rad``), and the belt links
    ``<finger>_proximal_belt`` / ``<finger>_distal_belt`` (centre of the belt layer on the inner
    side, displaced by ``belt_m`` along the phalanx). These are the URDF's link frames.
    """
    frames = {"palm": np.eye(4)}
    for sign in FINGER_SIGNS:
        name = FINGER_NAMES[sign]
        T_prox = _frame(model.finger_rotation(sign, alpha_rad), model.joint_position(sign))
        T_dist = T_prox @ _frame(_rot_z(distal_rad), np.array([model.proximal_length_m, 0.0, 0.0]))
        belt_y = model.belt_inset_m - 0.5 * model.belt_thickness_m
        frames[f"{name}_proximal"] = T_prox
        frames[f"{name}_distal"] = T_dist
        frames[f"{name}_proximal_belt"] = T_prox @ _frame(
            np.eye(3), np.array([0.5 * model.proximal_length_m + belt_m, belt_y, 0.0]))
        frames[f"{name}_distal_belt"] = T_dist @ _frame(
            np.eye(3), np.array([0.5 * model.distal_length_m + belt_m, belt_y, 0.0]))
    return frames


@dataclass(frozen=True)
class Box:
    """A collision box fixed to a link.

    Attributes:
        link: link name (a key of :func:`link_frames`).
        center_link: (3,) box centre in the link frame, metres.
        half_extents: (3,) half edge lengths along the link axes, metres.
    """

    link: str
    center_link: tuple[float, float, float]
    half_extents: tuple[float, float, float]


def collision_boxes(model: VelvetFingersModel, *, include_belts: bool = True) -> list[Box]:
    """Collision geometry: the palm box and one box per phalanx (belt layer included by default).

    With ``include_belts=False`` the phalanx boxes stop below the belt layer (the URDF's phalanx
    links; the belts are their own links there).
    """
    top = model.belt_inset_m if include_belts else model.belt_inset_m - model.belt_thickness_m
    boxes = [Box("palm", (0.0, 0.0, 0.0), tuple(0.5 * v for v in model.palm_size_m))]
    y_center = 0.5 * (top - model.finger_back_m)
    y_half = 0.5 * (top + model.finger_back_m)
    for sign in FINGER_SIGNS:
        name = FINGER_NAMES[sign]
        lp, ld = model.proximal_length_m, model.distal_length_m
        boxes.append(Box(f"{name}_proximal", (0.5 * lp, y_center, 0.0),
                         (0.5 * lp, y_half, 0.5 * float(model.finger_width_at(0.0)))))
        boxes.append(Box(f"{name}_distal", (0.5 * ld, y_center, 0.0),
                         (0.5 * ld, y_half, 0.5 * float(model.finger_width_at(lp)))))
    return boxes


def belt_boxes(model: VelvetFingersModel) -> list[Box]:
    """The belt layers as boxes in their belt-link frames (URDF belt links), each ``belt_overhang_m``
    longer than its phalanx at both ends."""
    boxes = []
    for sign in FINGER_SIGNS:
        name = FINGER_NAMES[sign]
        for part, length, root_x in (("proximal", model.proximal_length_m, 0.0),
                                     ("distal", model.distal_length_m, model.proximal_length_m)):
            boxes.append(Box(f"{name}_{part}_belt", (0.0, 0.0, 0.0),
                             (0.5 * length + model.belt_overhang_m, 0.5 * model.belt_thickness_m,
                              0.5 * float(model.finger_width_at(root_x)))))
    return boxes


# ---------------------------------------------------------------------------------------- contacts


@dataclass(frozen=True, eq=False)
class ContactSet:
    """Preset contacts of one grasp flavour (Fig. 2), valid with the distal phalanges extended.

    Attributes:
        flavour: ``"pinch"`` or ``"envelope"``.
        finger_sign: (C,) int, +1 / -1 for a contact on that finger, 0 for a palm contact.
        points_local: (C, 3) contact points, metres: in the finger's proximal link frame for finger
            contacts (distal extended, so the distal phalanx lies along the same +x), in the
            gripper frame for palm contacts.
        normals_local: (C, 3) outward unit normals (pointing from the gripper surface into the
            grasp), same frames.
        on_distal: (C,) bool, contact on a distal phalanx (the "fingertip" contacts).
    """

    flavour: str
    finger_sign: np.ndarray
    points_local: np.ndarray
    normals_local: np.ndarray
    on_distal: np.ndarray

    def __len__(self) -> int:
        return len(self.finger_sign)


def contact_set(model: VelvetFingersModel, flavour: str) -> ContactSet:
    """The preset contacts of ``flavour``: ``"pinch"`` (near the fingertips, two per finger) or
    ``"envelope"`` (two per proximal phalanx plus one on the palm between the finger roots)."""
    signs, points, normals, distal = [], [], [], []
    inner = np.array([0.0, 1.0, 0.0])
    if flavour == "pinch":
        x = model.finger_length_m - model.pinch_tip_inset_m
        for sign in FINGER_SIGNS:
            for z in (-model.pinch_spread_m, model.pinch_spread_m):
                signs.append(sign)
                points.append([x, model.belt_inset_m, z])
                normals.append(inner)
                distal.append(True)
    elif flavour == "envelope":
        for sign in FINGER_SIGNS:
            for fraction in model.envelope_fractions:
                signs.append(sign)
                points.append([fraction * model.proximal_length_m, model.belt_inset_m, 0.0])
                normals.append(inner)
                distal.append(False)
        # Palm contact: midway between the proximal joint axes, facing the approach direction (the
        # finger roots leave a 2 * joint_lateral_m wide gap there; an enveloped object rests on it).
        signs.append(0)
        points.append([0.0, model.joint_y_m, 0.0])
        normals.append(inner)
        distal.append(False)
    else:
        from ..errors import ConfigError

        raise ConfigError(f"contact_set: flavour {flavour!r} is not 'pinch' or 'envelope'")
    return ContactSet(flavour, np.array(signs, dtype=np.int64), np.array(points, dtype=np.float64),
                      np.array(normals, dtype=np.float64), np.array(distal, dtype=bool))


def _finger_points_gripper(model: VelvetFingersModel, signs: np.ndarray, points_local: np.ndarray,
                           alpha_rad: np.ndarray, *, vectors: bool = False) -> np.ndarray:
    """Map (P, 3) finger-local points (or directions) to the gripper frame for (M,) openings.

    Returns (M, P, 3). Palm entries (sign 0) are returned unchanged.
    """
    alpha = np.asarray(alpha_rad, dtype=np.float64).reshape(-1)
    signs = np.asarray(signs)
    q = points_local.copy()
    minus = signs < 0
    q[minus] = points_local[minus] * np.array([-1.0, 1.0, -1.0])
    angle = alpha[:, None] * signs[None, :]  # (M, P); zero for palm entries
    c, s = np.cos(angle), np.sin(angle)
    out = np.empty((len(alpha), len(signs), 3))
    out[..., 0] = c * q[None, :, 0] - s * q[None, :, 1]
    out[..., 1] = s * q[None, :, 0] + c * q[None, :, 1]
    out[..., 2] = q[None, :, 2]
    if not vectors:
        joints = np.stack([signs * model.joint_lateral_m, np.where(signs != 0, model.joint_y_m, 0.0),
                           np.zeros(len(signs))], axis=1)
        out += joints[None]
    return out


def contacts_gripper(model: VelvetFingersModel, contacts: ContactSet,
                     alpha_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Contact points and outward normals in the gripper frame for (M,) openings.

    Returns ``(points_gripper (M, C, 3) metres, normals_gripper (M, C, 3) unit)``.
    """
    points = _finger_points_gripper(model, contacts.finger_sign, contacts.points_local, alpha_rad)
    normals = _finger_points_gripper(model, contacts.finger_sign, contacts.normals_local, alpha_rad,
                                     vectors=True)
    return points, normals


# ------------------------------------------------------------------- surface samples for legality


@dataclass(frozen=True, eq=False)
class SurfaceSamples:
    """Points on the collision boxes of the planning pose (distal phalanges extended), box by box.

    Attributes:
        finger_sign: (P,) +1 / -1 (finger) or 0 (palm).
        points_local: (P, 3) metres, in the finger's proximal link frame (finger samples) or the
            gripper frame (palm samples).
        box_start: (B + 1,) samples of box b are ``box_start[b]:box_start[b + 1]``.
        box_sign / box_center_local / box_radius: (B,), (B, 3), (B,) each box's finger sign, centre
            (same frames) and circumscribed-sphere radius (m).
        sub_start / group_sub_start / sub_center_local / sub_radius: optional second level (sub-groups
            nested in the groups): (S + 1,) sample ranges of the S sub-groups, (B + 1,) sub-group
            ranges of the groups, (S, 3) centres, (S,) radii; None without sub-groups.
    """

    finger_sign: np.ndarray
    points_local: np.ndarray
    box_start: np.ndarray
    box_sign: np.ndarray
    box_center_local: np.ndarray
    box_radius: np.ndarray
    sub_start: np.ndarray | None = None
    group_sub_start: np.ndarray | None = None
    sub_center_local: np.ndarray | None = None
    sub_radius: np.ndarray | None = None

    @staticmethod
    def _mirror(model: VelvetFingersModel, signs: np.ndarray, points: np.ndarray):
        signs = signs.astype(np.int64)
        q = points.astype(np.float64).copy()
        q[signs < 0] *= np.array([-1.0, 1.0, -1.0])
        joints = np.zeros_like(q)
        joints[:, 0] = signs * model.joint_lateral_m
        joints[signs != 0, 1] = model.joint_y_m
        return signs, np.ascontiguousarray(q), joints

    def kernel_arrays(self, model: VelvetFingersModel) -> tuple[np.ndarray, ...]:
        """Arrays for ``_kernels.legal_states_nested`` (first level): per sample and per box ``(signs, q, joints)`` with
        gripper-frame point = Rot_z(sign alpha) q + joint, then box_start and box_radius."""
        return (*self._mirror(model, self.finger_sign, self.points_local),
                *self._mirror(model, self.box_sign, self.box_center_local),
                self.box_start.astype(np.int64), self.box_radius.astype(np.float64))

    def subgroup_kernel_arrays(self, model: VelvetFingersModel) -> tuple[np.ndarray, ...]:
        """Arrays for ``_kernels.legal_states_nested``: :meth:`kernel_arrays` plus the sub-groups'
        ``(q, joints)`` of their centres, ``group_sub_start``, ``sub_start`` and ``sub_radius``."""
        if self.sub_start is None:
            raise ValueError("these samples have no sub-groups (surface_samples(subgroup_size_m=...))")
        sub_sign = np.repeat(self.box_sign, np.diff(self.group_sub_start))
        _, sub_q, sub_joints = self._mirror(model, sub_sign, self.sub_center_local)
        return (*self.kernel_arrays(model), sub_q, sub_joints, self.group_sub_start.astype(np.int64),
                self.sub_start.astype(np.int64), self.sub_radius.astype(np.float64))


def _box_face_grid(half: np.ndarray, spacing: float) -> np.ndarray:
    out = []
    for axis in range(3):
        others = [i for i in range(3) if i != axis]
        grids = [np.linspace(-half[i], half[i], max(2, int(math.ceil(2 * half[i] / spacing - 1e-9)) + 1))
                 for i in others]
        a, b = np.meshgrid(*grids, indexing="ij")
        for sign in (1.0, -1.0):
            pts = np.zeros(a.shape + (3,))
            pts[..., axis] = sign * half[axis]
            pts[..., others[0]] = a
            pts[..., others[1]] = b
            out.append(pts.reshape(-1, 3))
    return np.unique(np.round(np.concatenate(out), 12), axis=0)


def _planning_pose_boxes(model: VelvetFingersModel, shrink_m: float):
    """(sign, center, half) of every collision box in the planning pose's local frames."""
    for box in collision_boxes(model):
        half = np.maximum(np.array(box.half_extents) - shrink_m, 1e-6)
        center = np.array(box.center_link, dtype=np.float64)
        if box.link == "palm":
            yield 0, center, half
            continue
        sign = 1 if box.link.startswith(FINGER_NAMES[1]) else -1
        if box.link.endswith("_distal"):
            center = center + np.array([model.proximal_length_m, 0.0, 0.0])
        yield sign, center, half


#: Samples are grouped in cells of this size; a legality test skips a group whose centre is farther
#: from the object than the group's radius (the distance is 1-Lipschitz), so only the parts of the
#: gripper near the object are sampled finely. 2 cm: a handful of groups per phalanx.
SAMPLE_GROUP_SIZE_M = 0.02


def surface_samples(model: VelvetFingersModel, *, spacing_m: float, palm_spacing_m: float | None = None,
                    shrink_m: float = 0.0, group_size_m: float = SAMPLE_GROUP_SIZE_M,
                    subgroup_size_m: float | None = None) -> SurfaceSamples:
    """Samples on the faces of the collision boxes (shrunk by ``shrink_m``), at most ``spacing_m``
    apart (``palm_spacing_m`` on the palm), in groups of about ``group_size_m`` (the "boxes" of
    :class:`SurfaceSamples` are these groups). Finger groups come first, inner (belt) side first.
    With ``subgroup_size_m`` (``group_size_m`` / an integer) each group is split into nested
    sub-groups of that size, and its samples are ordered sub-group by sub-group."""
    boxes = sorted(_planning_pose_boxes(model, shrink_m), key=lambda b: b[0] == 0)
    ratio = 1 if subgroup_size_m is None else int(round(group_size_m / subgroup_size_m))
    if subgroup_size_m is not None and (ratio < 1 or abs(ratio * subgroup_size_m - group_size_m) > 1e-12):
        raise ValueError(f"subgroup_size_m {subgroup_size_m} must divide group_size_m {group_size_m}")
    fine = group_size_m / ratio
    signs, points, starts, centers, radii, group_signs = [], [], [0], [], [], []
    sub_starts, group_sub, sub_centers, sub_radii = [0], [0], [], []
    for sign, center, half in boxes:
        step = spacing_m if sign != 0 or palm_spacing_m is None else palm_spacing_m
        grid = _box_face_grid(half, step)
        fine_cell = np.floor((grid + half) / fine).astype(np.int64)
        cell = fine_cell // ratio  # nested: every fine cell lies in one group cell
        keys, inverse = np.unique(cell, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        group_order = np.argsort([-(k[1]) for k in keys], kind="stable")  # inner side (+y) first
        for g in group_order:
            in_group = np.flatnonzero(inverse == g)
            sub_keys, sub_inverse = np.unique(fine_cell[in_group], axis=0, return_inverse=True)
            sub_inverse = sub_inverse.reshape(-1)
            members = []
            for j in range(len(sub_keys)):
                sub = grid[in_group[sub_inverse == j]] + center
                c = sub.mean(axis=0)
                members.append(sub)
                sub_starts.append(sub_starts[-1] + len(sub))
                sub_centers.append(c)
                sub_radii.append(float(np.linalg.norm(sub - c, axis=1).max()))
            group_sub.append(group_sub[-1] + len(sub_keys))
            members = np.concatenate(members)
            c = members.mean(axis=0)
            signs.append(np.full(len(members), sign))
            points.append(members)
            starts.append(starts[-1] + len(members))
            centers.append(c)
            radii.append(float(np.linalg.norm(members - c, axis=1).max()))
            group_signs.append(sign)
    extra = {}
    if subgroup_size_m is not None:
        extra = dict(sub_start=np.array(sub_starts), group_sub_start=np.array(group_sub),
                     sub_center_local=np.array(sub_centers), sub_radius=np.array(sub_radii))
    return SurfaceSamples(np.concatenate(signs), np.concatenate(points), np.array(starts),
                          np.array(group_signs), np.array(centers), np.array(radii), **extra)


def box_corners(model: VelvetFingersModel, *, shrink_m: float = 0.0) -> SurfaceSamples:
    """The 8 corners of every collision box (what touches a plane first)."""
    unit = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    boxes = list(_planning_pose_boxes(model, shrink_m))
    signs = np.concatenate([np.full(8, b[0]) for b in boxes])
    points = np.concatenate([unit * b[2] + b[1] for b in boxes])
    return SurfaceSamples(signs, points, np.arange(0, 8 * len(boxes) + 1, 8), np.array([b[0] for b in boxes]),
                          np.array([b[1] for b in boxes]), np.array([float(np.linalg.norm(b[2])) for b in boxes]))


def samples_gripper(model: VelvetFingersModel, samples: SurfaceSamples, alpha_rad: np.ndarray) -> np.ndarray:
    """(M, P, 3) sample points in the gripper frame for (M,) openings."""
    return _finger_points_gripper(model, samples.finger_sign, samples.points_local, alpha_rad)


# -------------------------------------------------------------------------------------------- URDF


def _box_inertia(mass: float, size: np.ndarray) -> tuple[float, float, float]:
    x, y, z = size
    return (mass * (y * y + z * z) / 12.0, mass * (x * x + z * z) / 12.0, mass * (x * x + y * y) / 12.0)


def _link_xml(name: str, mass: float, boxes: list[Box], rgba: str) -> str:
    lines = [f"  <link name={quoteattr(name)}>"]
    if boxes:
        b = boxes[0]
        size = 2.0 * np.array(b.half_extents)
        ixx, iyy, izz = _box_inertia(mass, size)
        c = " ".join(f"{v:.6g}" for v in b.center_link)
        lines.append(f'    <inertial><origin xyz="{c}" rpy="0 0 0"/><mass value="{mass:.6g}"/>'
                     f'<inertia ixx="{ixx:.6g}" ixy="0" ixz="0" iyy="{iyy:.6g}" iyz="0" izz="{izz:.6g}"/>'
                     f"</inertial>")
        for b in boxes:
            c = " ".join(f"{v:.6g}" for v in b.center_link)
            s = " ".join(f"{2 * v:.6g}" for v in b.half_extents)
            lines.append(f'    <visual><origin xyz="{c}" rpy="0 0 0"/><geometry><box size="{s}"/></geometry>'
                         f'<material name={quoteattr(name + "_material")}><color rgba="{rgba}"/></material></visual>')
            lines.append(f'    <collision><origin xyz="{c}" rpy="0 0 0"/><geometry><box size="{s}"/></geometry>'
                         f"</collision>")
    lines.append("  </link>")
    return "\n".join(lines)


def _joint_xml(name: str, kind: str, parent: str, child: str, xyz, rpy, *, lower: float, upper: float,
               effort: float, velocity: float) -> str:
    xyz_s = " ".join(f"{v:.17g}" for v in xyz)
    rpy_s = " ".join(f"{v:.17g}" for v in rpy)
    axis = "1 0 0" if kind == "prismatic" else "0 0 1"
    return (f'  <joint name={quoteattr(name)} type="{kind}">\n'
            f'    <parent link={quoteattr(parent)}/><child link={quoteattr(child)}/>\n'
            f'    <origin xyz="{xyz_s}" rpy="{rpy_s}"/><axis xyz="{axis}"/>\n'
            f'    <limit lower="{lower:.9g}" upper="{upper:.9g}" effort="{effort:.6g}" velocity="{velocity:.6g}"/>\n'
            f"  </joint>")


#: Joint limits written into the URDF for the simulation's motors (assumptions, not VF2 data):
#: proximal torque 10 N m at 2 rad/s, distal (spring-loaded, passive) 2 N m, belts 50 N at 0.1 m/s
#: (the 2015 driver pulls in at 60 mm/s).
URDF_PROXIMAL_EFFORT_NM, URDF_PROXIMAL_VELOCITY = 10.0, 2.0
URDF_DISTAL_EFFORT_NM, URDF_DISTAL_VELOCITY = 2.0, 2.0
URDF_BELT_EFFORT_N, URDF_BELT_VELOCITY = 50.0, 0.1


def urdf_body_xml(model: VelvetFingersModel, *, prefix: str = "", parent_link: str | None = None,
                  T_parent_gripper: np.ndarray | None = None) -> str:
    """The gripper's ``<link>`` and ``<joint>`` elements (no ``<robot>`` wrapper), for embedding.

    Every link and joint name is ``prefix`` + the names of :func:`urdf_text` (``palm``,
    ``<finger>_proximal_joint``, ...). With ``parent_link`` a fixed joint ``<prefix>palm_mount_joint``
    attaches the palm (the gripper frame) to that link of the enclosing robot at ``T_parent_gripper``
    ((4, 4), metres; identity by default), e.g. an arm's flange.
    """
    boxes = {b.link: b for b in collision_boxes(model, include_belts=False)}
    belts = {b.link: b for b in belt_boxes(model)}
    distal_mass = model.finger_mass_kg * model.distal_length_m / model.finger_length_m - model.belt_mass_kg
    proximal_mass = model.finger_mass_kg - distal_mass - 2 * model.belt_mass_kg
    n = prefix
    parts = [_link_xml(f"{n}palm", model.palm_mass_kg, [boxes["palm"]], "0.3 0.3 0.35 1")]
    if parent_link is not None:
        T = np.eye(4) if T_parent_gripper is None else np.asarray(T_parent_gripper, dtype=np.float64)
        parts.append(_fixed_joint_xml(f"{n}palm_mount_joint", parent_link, f"{n}palm", T))
    belt_y = model.belt_inset_m - 0.5 * model.belt_thickness_m
    for sign in FINGER_SIGNS:
        f = FINGER_NAMES[sign]
        parts.append(_link_xml(f"{n}{f}_proximal", proximal_mass, [boxes[f"{f}_proximal"]], "0.6 0.6 0.65 1"))
        parts.append(_link_xml(f"{n}{f}_distal", distal_mass, [boxes[f"{f}_distal"]], "0.6 0.6 0.65 1"))
        for part in ("proximal", "distal"):
            parts.append(_link_xml(f"{n}{f}_{part}_belt", model.belt_mass_kg, [belts[f"{f}_{part}_belt"]],
                                   "0.1 0.1 0.1 1"))
        parts.append(_joint_xml(f"{n}{f}_proximal_joint", "revolute", f"{n}palm", f"{n}{f}_proximal",
                                model.joint_position(sign), _FINGER_BASE_RPY[sign],
                                lower=model.alpha_min_rad, upper=model.alpha_max_rad,
                                effort=URDF_PROXIMAL_EFFORT_NM, velocity=URDF_PROXIMAL_VELOCITY))
        parts.append(_joint_xml(f"{n}{f}_distal_joint", "revolute", f"{n}{f}_proximal", f"{n}{f}_distal",
                                (model.proximal_length_m, 0.0, 0.0), (0.0, 0.0, 0.0),
                                lower=0.0, upper=model.distal_max_rad,
                                effort=URDF_DISTAL_EFFORT_NM, velocity=URDF_DISTAL_VELOCITY))
        for part, parent, length in (("proximal", f"{f}_proximal", model.proximal_length_m),
                                     ("distal", f"{f}_distal", model.distal_length_m)):
            parts.append(_joint_xml(f"{n}{f}_{part}_belt_joint", "prismatic", f"{n}{parent}", f"{n}{f}_{part}_belt",
                                    (0.5 * length, belt_y, 0.0), (0.0, 0.0, 0.0),
                                    lower=-model.belt_travel_m, upper=model.belt_travel_m,
                                    effort=URDF_BELT_EFFORT_N, velocity=URDF_BELT_VELOCITY))
    return "\n".join(parts)


def _fixed_joint_xml(name: str, parent: str, child: str, T_parent_child: np.ndarray) -> str:
    R = T_parent_child[:3, :3]
    # URDF rpy: R = Rz(yaw) Ry(pitch) Rx(roll)
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    if abs(R[2, 0]) < 1.0 - 1e-12:
        roll, yaw = math.atan2(R[2, 1], R[2, 2]), math.atan2(R[1, 0], R[0, 0])
    else:  # gimbal lock: put the whole rotation about z into yaw
        roll, yaw = 0.0, math.atan2(-R[0, 1], R[1, 1])
    xyz_s = " ".join(f"{v:.17g}" for v in T_parent_child[:3, 3])
    return (f'  <joint name={quoteattr(name)} type="fixed">\n'
            f'    <parent link={quoteattr(parent)}/><child link={quoteattr(child)}/>\n'
            f'    <origin xyz="{xyz_s}" rpy="{roll:.17g} {pitch:.17g} {yaw:.17g}"/>\n'
            f"  </joint>")


def urdf_text(model: VelvetFingersModel, *, name: str = "velvet_fingers", prefix: str = "") -> str:
    """URDF of the gripper built from the same model (links = :func:`link_frames`' frames).

    Base link ``palm`` (the gripper frame). Per finger: revolute ``<finger>_proximal_joint`` (alpha,
    axis local z), revolute ``<finger>_distal_joint`` (passive, extended at 0), and a prismatic belt
    link on each phalanx (``<finger>_<phalanx>_belt_joint`` along the phalanx), which the simulation
    drives under velocity control to emulate the conveyor belt. pybullet ignores <mimic>, so the two
    proximal joints are independent here; the simulation couples them (velvet.execution.gripper_sim).
    ``prefix`` is put in front of every link and joint name (see :func:`urdf_body_xml`).
    """
    parts = [f'<?xml version="1.0"?>', f"<robot name={quoteattr(name)}>",
             "  <!-- generated by velvet.grasping.gripper.urdf_text from VelvetFingersModel -->",
             urdf_body_xml(model, prefix=prefix), "</robot>"]
    return "\n".join(parts) + "\n"
