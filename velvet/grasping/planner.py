"""Algorithm 1: grasp planning for the Velvet Fingers by simulated annealing of a contact energy
(PlannerConfig.energy: velvet's, the default, or the paper's Eq. 1).

State of a chain (Table I): x = (d, phi, psi, alpha) around a sampled surface vertex p with outward
normal n. The chain's base frame B has its origin at p, +y = -n (the approach), +x normal to the
object's largest principal direction that is not parallel to the approach, z = x cross y. Then

    T_object_gripper(x) = B . Rot_y(phi) . Rot_z(psi) . Trans(0, -d, 0)

i.e. the palm centre sits d behind p on the gripper's approach axis, rolled by phi about the
approach and pitched by psi in the closing plane (the approach stays within |psi| of -n), and the
fingers open to alpha. Each vertex starts n_J chains at rolls phi_0 = j 2 pi / n_J with d_0 =
the gripper's reach at alpha_0 plus a stand-off, psi_0 = 0; the box of Table I is (+-dphi, +-dpsi,
+-dd) around that start and the joint range for alpha. Chains whose start collides are dropped;
the others anneal, and each chain's best state is a grasp if its energy is at most E_max and an
exact collision check against the object and the table passes. Vertices are drawn without
replacement until n_G grasps are found or the vertices run out.

Speed: the chains stream through a fixed number of slots (annealing.anneal_stream), a chain whose
best energy stays far above E_max part-way through its budget is pruned and its slot goes to the
next start; the annealing's energy reads closest points from the object's signed-distance grid
(PlannerConfig.energy_model), and the energy stored with each grasp (and compared with E_max) is
recomputed exactly with open3d.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import ConfigError, PlanningError
from ..mesh import Mesh
from ..viz import Recorder
from .annealing import AnnealingConfig, anneal_stream
from .energy import (DEFAULT_DISTANCE_SCALE_M, ENERGIES, TOUCH_EPSILON_M, VelvetEnergyConfig, contact_energy,
                     velvet_energy)
from ._kernels import grid_contact_energy, grid_velvet_energy, legal_states_nested, state_transforms
from .gripper import (ContactSet, SurfaceSamples, VelvetFingersModel, box_corners, collision_boxes, contact_set,
                      contacts_gripper, link_frames, surface_samples)
from .objects import ObjectGeometry, ObjectGeometryConfig, min_width_m, prepare_object

__all__ = ["FLAVOURS", "MODES", "STATE_NAMES", "PlannerConfig", "Grasp", "PlanningResult", "GraspProblem",
           "plan_grasps", "plan_flavour", "split_counts", "grasp_collides", "gripper_transforms",
           "planning_contacts", "opposing_pairs", "energy_of_contacts"]

log = logging.getLogger(__name__)

#: Grasp flavours of Fig. 2 (stored per grasp) and planning modes (mixed = half of each).
FLAVOURS = ("pinch", "envelope")
MODES = ("pinch", "envelope", "mixed")
#: The decision variables of a state, in order.
STATE_NAMES = ("d_m", "roll_rad", "pitch_rad", "alpha_rad")
_D, _ROLL, _PITCH, _ALPHA = range(4)
#: Safety margin of the annealing's grid-based legality test over the exact check, in voxels.
GRID_MARGIN_VOXELS = 0.25
#: Sub-groups of the legality samples (1 cm inside the groups): where the gripper is within a
#: group's radius of the object (most of an enveloping state), only the sub-groups within their
#: ~7 mm radius test their samples.
#: Groups of 3 cm (not the gripper module's 2 cm default): fewer group centres per state, the 1 cm
#: sub-groups keep the fine skipping (legality on recorded annealing states: 8.1 / 16.2 us per
#: state on the sphere / sugar box vs 16.1 / 17.5 with 2 cm groups).
LEGALITY_GROUP_M = 0.03
LEGALITY_SUBGROUP_M = 0.01
#: Near the end, start only this many times the chains the observed yield says are still needed.
END_OVERSHOOT = 1.3
#: open3d answers in float32: slack (m) on its distances where a decision must be conservative.
FLOAT32_SLACK_M = 1e-6
#: Energy models of the annealing: closest points from the signed-distance grid (fast) or open3d (exact).
ENERGY_MODELS = ("grid", "exact")


@dataclass(frozen=True)
class PlannerConfig:
    """Grasp planner settings; defaults are the paper's Table I where it has them.

    Attributes:
        grasps_per_flavour: n_G, grasps to find per flavour (paper: 400; mixed = half each).
        rolls: n_J, initial rolls per vertex (paper: 4).
        roll_half_range_rad / pitch_half_range_rad / distance_half_range_m: Table I boxes
            (+-pi/10, +-pi/10, +-0.4 m) around the initial state.
        energy: the energy minimised and stored: ``"velvet"`` (default: Eq. 1 recalibrated plus a
            friction-cone term across opposing contacts, the envelope's palm contact where an
            object can meet it; ``velvet_energy``) or ``"paper"`` (Eq. 1 as published with
            ``distance_scale_m`` and the preset contacts of Fig. 2, for the reproduction).
        energy_max: E_max, largest energy kept (paper: 20), for either energy.
        distance_scale_m: s of Eq. 1 with ``energy="paper"`` (3 mm, see velvet.grasping.energy).
        velvet_energy: the weights of ``energy="velvet"``.
        initial_alpha_rad: opening alpha_0 of the initial state per flavour, (pinch, envelope):
            half-open for pinch (the fingertips reach past the sampled point), fully open for
            envelope (the belts face the object, the palm contact a finger thickness behind them).
        initial_standoff_m: the initial gripper's nearest point is this far in front of p.
        max_jump: (d m, roll rad, pitch rad, alpha rad) largest neighbour move per variable.
        collision_tolerance_m: penetration tolerated by the legality tests (the belts are soft and
            the distance grid is accurate to about half a voxel).
        parallel_cos: a principal direction is "parallel to the approach" if |cos| exceeds this.
        chains_per_round: chains annealed together (memory / vectorisation trade-off).
        max_vertices: stop after this many sampled vertices (None: all of them).
        verify_spacing_m: sample spacing of the exact collision check's occupancy samples on the box
            faces (the check is exact without them: see :func:`grasp_collides`).
        legality_spacing_m / palm_legality_spacing_m: sample spacing on the finger / palm box faces
            for the annealing's legality test against the distance grid (5 mm on the fingers, where
            object edges meet the belts; 1 cm on the palm; what slips between is left to the exact
            check).
        energy_model: closest points of the annealing's energy: ``"grid"`` (the object's
            signed-distance grid, :meth:`ObjectGeometry.grid_closest_points`; about 0.1 mm / a few
            degrees off near the surface, see tests/grasping/test_objects.py) or ``"exact"`` (open3d
            RaycastingScene at every step). Either way every returned grasp's energy is recomputed
            exactly and kept only if it is at most ``energy_max``.
        recheck_margin: with the grid model, chains whose grid energy is at most ``energy_max`` plus
            this get the exact recomputation (the grid's energy error is about 0.1-0.5 near E_max, so
            a chain just above it on the grid may be below it exactly).
        prune: ``(fraction, multiple)`` rules: a chain whose best energy after ``fraction`` of its
            budget is above ``multiple * energy_max`` stops and frees its slot for a new chain.
            Empty: no pruning. The default (45 / 30 / 24 after 25 / 50 / 75 % of 200 steps) was
            chosen on the energy traces of 950 (sphere) and 1200 (sugar box) envelope chains: it
            keeps 93 % / 86 % of the chains that end below E_max and raises the below-E_max chains
            per annealing step by 1.36x / 1.28x over no pruning.
        annealing: the solver's settings (budget = ``annealing.steps``).
        gripper: the gripper model.
        geometry: mesh repair and distance-grid settings.
    """

    grasps_per_flavour: int = 400
    rolls: int = 4
    roll_half_range_rad: float = math.pi / 10
    pitch_half_range_rad: float = math.pi / 10
    distance_half_range_m: float = 0.4
    energy: str = "velvet"
    energy_max: float = 20.0
    distance_scale_m: float = DEFAULT_DISTANCE_SCALE_M
    velvet_energy: VelvetEnergyConfig = field(default_factory=VelvetEnergyConfig)
    initial_alpha_rad: tuple[float, float] = (math.pi / 4, 0.0)
    initial_standoff_m: float = 0.01
    max_jump: tuple[float, float, float, float] = (0.05, math.pi / 10, math.pi / 10, math.pi / 4)
    collision_tolerance_m: float = 0.002
    parallel_cos: float = 0.95
    chains_per_round: int = 256
    max_vertices: int | None = None
    verify_spacing_m: float = 0.005
    legality_spacing_m: float = 0.005
    palm_legality_spacing_m: float = 0.01
    energy_model: str = "grid"
    recheck_margin: float = 0.5
    prune: tuple[tuple[float, float], ...] = ((0.25, 2.25), (0.5, 1.5), (0.75, 1.2))
    annealing: AnnealingConfig = field(default_factory=AnnealingConfig)
    gripper: VelvetFingersModel = field(default_factory=VelvetFingersModel)
    geometry: ObjectGeometryConfig = field(default_factory=ObjectGeometryConfig)

    def __post_init__(self) -> None:
        if self.grasps_per_flavour < 0:
            raise ConfigError(f"PlannerConfig.grasps_per_flavour must be >= 0, got {self.grasps_per_flavour}")
        if self.rolls < 1:
            raise ConfigError(f"PlannerConfig.rolls must be >= 1, got {self.rolls}")
        if self.chains_per_round < self.rolls:
            raise ConfigError("PlannerConfig.chains_per_round must be at least `rolls`")
        if self.distance_scale_m <= 0 or self.energy_max <= 0:
            raise ConfigError("PlannerConfig: distance_scale_m and energy_max must be positive")
        if self.energy not in ENERGIES:
            raise ConfigError(f"PlannerConfig.energy {self.energy!r} is not one of {ENERGIES}")
        if self.energy_model not in ENERGY_MODELS:
            raise ConfigError(f"PlannerConfig.energy_model {self.energy_model!r} is not one of {ENERGY_MODELS}")
        if len(self.max_jump) != len(STATE_NAMES):
            raise ConfigError(f"PlannerConfig.max_jump needs {len(STATE_NAMES)} values {STATE_NAMES}")
        g = self.gripper
        if len(self.initial_alpha_rad) != len(FLAVOURS) or not all(
                g.alpha_min_rad <= a <= g.alpha_max_rad for a in self.initial_alpha_rad):
            raise ConfigError("PlannerConfig.initial_alpha_rad needs (pinch, envelope) openings in the gripper's "
                              "joint range")


@dataclass(frozen=True, eq=False)
class Grasp:
    """One planned grasp.

    Attributes:
        flavour: ``"pinch"`` or ``"envelope"``.
        T_object_gripper: (4, 4) gripper frame (palm centre, +y approach, +x lateral closing axis,
            z = x cross y) in the object frame, metres.
        alpha_rad: finger opening angle alpha (0 open, pi/2 closed).
        energy: Eq. 1 energy of the grasp (<= E_max).
        vertex_index: the sampled mesh vertex (of the repaired mesh) the chain started from.
        roll_index: j of the initial roll phi_0 = j 2 pi / n_J.
        state: (4,) (d m, roll rad, pitch rad, alpha rad) of the grasp.
        initial_state: (4,) the chain's initial state (the Table I box is centred on it).
    """

    flavour: str
    T_object_gripper: np.ndarray
    alpha_rad: float
    energy: float
    vertex_index: int
    roll_index: int
    state: np.ndarray
    initial_state: np.ndarray

    @property
    def approach_object(self) -> np.ndarray:
        """(3,) unit approach direction (+y of the gripper) in the object frame."""
        return self.T_object_gripper[:3, 1]

    @property
    def lateral_object(self) -> np.ndarray:
        """(3,) unit lateral closing axis (+x of the gripper) in the object frame."""
        return self.T_object_gripper[:3, 0]

    def to_record(self):
        """The database record (velvet.db.GraspRecord) of this grasp."""
        from ..db import GraspRecord

        return GraspRecord(flavour=self.flavour, T_object_gripper=self.T_object_gripper,
                           alpha_rad=self.alpha_rad, energy=self.energy)


@dataclass(frozen=True, eq=False)
class PlanningResult:
    """What :func:`plan_grasps` found for one object.

    Attributes:
        object_name: the object.
        mode: ``"pinch"``, ``"envelope"`` or ``"mixed"``.
        requested: {flavour: grasps asked for}.
        grasps: the grasps, per flavour in the order found.
        stats: {flavour: {vertices, chains (starts tried), illegal_starts, annealed_chains, pruned,
            below_energy_max (annealing's energy), exact_rechecks, rejected_by_exact_energy,
            rejected_by_check, energy_evaluations, legality_evaluations, exact_fallbacks, steps,
            seconds}}.
        reasons: human-readable reasons for fewer grasps than requested (empty if all were found).
        repairs: what mesh repair changed.
        traces: {flavour: (K, steps + 1)} energy traces of the chains of the K best grasps.
        seconds: wall time of the whole plan.
    """

    object_name: str
    mode: str
    requested: dict
    grasps: tuple
    stats: dict
    reasons: tuple
    repairs: tuple
    traces: dict
    seconds: float

    def count(self, flavour: str | None = None) -> int:
        return sum(1 for g in self.grasps if flavour is None or g.flavour == flavour)

    def report(self) -> dict:
        """JSON-able summary (no arrays)."""
        energies = np.array([g.energy for g in self.grasps])
        return {
            "object": self.object_name, "mode": self.mode, "requested": dict(self.requested),
            "found": {f: self.count(f) for f in self.requested}, "reasons": list(self.reasons),
            "repairs": list(self.repairs), "stats": self.stats, "seconds": self.seconds,
            "energy": None if not len(energies) else {
                "min": float(energies.min()), "median": float(np.median(energies)), "max": float(energies.max())},
        }


# ------------------------------------------------------------------------------------- kinematics


def _rot_y(angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(angle.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 2], R[..., 1, 1], R[..., 2, 0], R[..., 2, 2] = c, s, 1.0, -s, c
    return R


def _rot_z(angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(angle.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def gripper_transforms(T_object_base: np.ndarray, states: np.ndarray) -> np.ndarray:
    """(M, 4, 4) T_object_gripper of (M, 4) states around (M, 4, 4) chain base frames."""
    states = np.asarray(states, dtype=np.float64)
    R = T_object_base[:, :3, :3] @ _rot_y(states[:, _ROLL]) @ _rot_z(states[:, _PITCH])
    T = np.zeros((len(states), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = T_object_base[:, :3, 3] - states[:, _D, None] * R[:, :, 1]
    T[:, 3, 3] = 1.0
    return T


def _to_object(T: np.ndarray, points_gripper: np.ndarray, *, vectors: bool = False) -> np.ndarray:
    out = np.matmul(points_gripper, np.swapaxes(T[:, :3, :3], 1, 2))
    return out if vectors else out + T[:, None, :3, 3]


def _box_corners(half: np.ndarray) -> np.ndarray:
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    return signs * half


def gripper_reach_m(model: VelvetFingersModel, alpha_rad: float) -> float:
    """Largest y (m, gripper frame) of the collision boxes at opening ``alpha_rad``."""
    frames = link_frames(model, alpha_rad)
    reach = -np.inf
    for box in collision_boxes(model):
        corners = _box_corners(np.array(box.half_extents)) + np.array(box.center_link)
        T = frames[box.link]
        reach = max(reach, float((corners @ T[:3, :3].T + T[:3, 3])[:, 1].max()))
    return reach


def planning_contacts(config: PlannerConfig, flavour: str) -> ContactSet:
    """The contacts the configured energy uses: Fig. 2's preset contacts (``energy="paper"``), or
    with ``energy="velvet"`` the envelope's palm contact lifted to where an object can meet it
    (:class:`VelvetEnergyConfig`.palm_lift_m)."""
    contacts = contact_set(config.gripper, flavour)
    if config.energy != "velvet":
        return contacts
    lift = config.velvet_energy.palm_lift_m
    lift = config.gripper.belt_inset_m if lift is None else lift
    points = contacts.points_local.copy()
    points[contacts.finger_sign == 0, 1] += lift
    return replace(contacts, points_local=points)


def opposing_pairs(contacts: ContactSet) -> np.ndarray:
    """(P, 2) indices (plus finger, minus finger) of contacts facing each other across the grasp:
    the minus finger's contact at the mirror image of the plus finger's (finger-local z negated, so
    the same z in the gripper frame)."""
    pairs = []
    minus = np.flatnonzero(contacts.finger_sign < 0)
    for i in np.flatnonzero(contacts.finger_sign > 0):
        target = contacts.points_local[i] * np.array([1.0, 1.0, -1.0])
        j = minus[np.argmin(np.linalg.norm(contacts.points_local[minus] - target, axis=1))]
        pairs.append((i, j))
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def width_pairs(contacts: ContactSet) -> np.ndarray:
    """(W, 2) indices of finger contacts at the same place on a phalanx either side of its centre line
    (finger-local z negated), for the velvet energy's line term; palm contacts have none."""
    pairs = []
    local = contacts.points_local
    for i in np.flatnonzero((contacts.finger_sign != 0) & (local[:, 2] > 0)):
        same = np.flatnonzero(contacts.finger_sign == contacts.finger_sign[i])
        target = local[i] * np.array([1.0, 1.0, -1.0])
        j = same[np.argmin(np.linalg.norm(local[same] - target, axis=1))]
        if np.linalg.norm(local[j] - target) < 1e-9:
            pairs.append((i, j))
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def energy_of_contacts(geometry: ObjectGeometry, points: np.ndarray, normals: np.ndarray, pairs: np.ndarray,
                       config: PlannerConfig, *, widths: np.ndarray) -> np.ndarray:
    """(...,) exact energies (``config.energy``) of (..., C, 3) object-frame contacts and normals.

    ``pairs`` / ``widths``: the contacts' :func:`opposing_pairs` and :func:`width_pairs` (the velvet
    energy's friction-cone and line terms; both required, so that no caller gets a velvet energy other
    than the planner's; the paper's energy uses neither)."""
    if config.energy == "velvet":
        return velvet_energy(points, normals, geometry.closest_points_and_normals, pairs,
                             config=config.velvet_energy, center_of_mass=geometry.center_of_mass, width_pairs=widths)
    return contact_energy(points, normals, geometry.closest_points, distance_scale_m=config.distance_scale_m)


class GraspProblem:
    """Energy and legality of gripper states for one object and one flavour (vectorised).

    Holds the object's query structures, the flavour's contact set and the chains' base frames
    (set per round by :meth:`set_bases`); the callbacks take ``(states (M, 4), chain_index (M,))``.
    """

    def __init__(self, geometry: ObjectGeometry, flavour: str, config: PlannerConfig) -> None:
        self.geometry = geometry
        self.flavour = flavour
        self.config = config
        self.model = config.gripper
        self.contacts: ContactSet = planning_contacts(config, flavour)
        self.pairs = opposing_pairs(self.contacts)
        self.widths = width_pairs(self.contacts)
        tol = config.collision_tolerance_m
        self._samples = surface_samples(
            config.gripper, spacing_m=config.legality_spacing_m, palm_spacing_m=config.palm_legality_spacing_m,
            group_size_m=LEGALITY_GROUP_M, subgroup_size_m=LEGALITY_SUBGROUP_M).subgroup_kernel_arrays(config.gripper)
        self._corners = box_corners(config.gripper).kernel_arrays(config.gripper)[:3]
        c = self.contacts
        self._contact_arrays = SurfaceSamples._mirror(config.gripper, c.finger_sign, c.points_local)
        self._contact_normals = SurfaceSamples._mirror(config.gripper, c.finger_sign, c.normals_local)[1]
        self.exact_fallbacks = 0
        # Stricter than the exact check by the grid's interpolation error, so that annealed states
        # pass it: trilinear interpolation of exact distances errs by up to about voxel^2 / (8 R)
        # on a surface of curvature radius R, and by a fraction of a voxel near edges.
        self._min_distance = -tol + GRID_MARGIN_VOXELS * geometry.sdf_voxel_m
        self._support = -np.inf if geometry.support_z_m is None else geometry.support_z_m - tol
        self.T_object_base = np.zeros((0, 4, 4))

    def set_bases(self, T_object_base: np.ndarray) -> None:
        self.T_object_base = np.asarray(T_object_base, dtype=np.float64)

    def transforms(self, states: np.ndarray, chains: np.ndarray) -> np.ndarray:
        """(M, 4, 4) T_object_gripper of (M, 4) states of the given chains."""
        states = np.ascontiguousarray(states, dtype=np.float64)
        out = np.empty((len(states), 4, 4))
        state_transforms(self.T_object_base, np.ascontiguousarray(chains, dtype=np.int64), states, out)
        return out

    def contacts_object(self, states: np.ndarray, chains: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M, C, 3) contact points and normals in the object frame."""
        T = self.transforms(states, chains)
        p, n = contacts_gripper(self.model, self.contacts, states[:, _ALPHA])
        return _to_object(T, p), _to_object(T, n, vectors=True)

    def energy(self, states: np.ndarray, chains: np.ndarray) -> np.ndarray:
        """(M,) Eq. 1 energies with the configured energy model (the annealing's objective)."""
        if self.config.energy_model == "exact":
            return self.exact_energy(states, chains)
        states = np.ascontiguousarray(states, dtype=np.float64)
        T = self.transforms(states, chains)
        out = np.empty(len(states))
        g = self.geometry
        signs, q, joints = self._contact_arrays
        alpha = np.ascontiguousarray(states[:, _ALPHA])
        if self.config.energy == "velvet":
            v = self.config.velvet_energy
            grid_velvet_energy(T, alpha, signs, q, joints, self._contact_normals, self.pairs[:, 0].copy(),
                               self.pairs[:, 1].copy(), self.widths[:, 0].copy(), self.widths[:, 1].copy(),
                               g.sdf_values, g.sdf_origin, 1.0 / g.sdf_voxel_m, 1.0 / v.distance_scale_m,
                               v.alignment_weight, v.cone_rad, v.antipodal_weight, v.push_weight, v.line_weight,
                               g.center_of_mass, v.inv_lever_scale, TOUCH_EPSILON_M, out)
        else:
            grid_contact_energy(T, alpha, signs, q, joints, self._contact_normals, g.sdf_values, g.sdf_origin,
                                1.0 / g.sdf_voxel_m, 1.0 / self.config.distance_scale_m, TOUCH_EPSILON_M, out)
        beyond = np.flatnonzero(np.isnan(out))
        if len(beyond):  # a contact beyond the grid: open3d for those states
            self.exact_fallbacks += len(beyond)
            out[beyond] = self.exact_energy(states[beyond], np.asarray(chains)[beyond])
        return out

    def exact_energy(self, states: np.ndarray, chains: np.ndarray) -> np.ndarray:
        """(M,) energies (``config.energy``) with exact closest points (open3d RaycastingScene)."""
        p, n = self.contacts_object(states, chains)
        return energy_of_contacts(self.geometry, p, n, self.pairs, self.config, widths=self.widths)

    def legal(self, states: np.ndarray, chains: np.ndarray) -> np.ndarray:
        """(M,) bool: no collision-box surface sample is deeper than the tolerance inside the object
        (distance grid) and no box corner is below the table."""
        T = self.transforms(states, chains)
        alpha = np.ascontiguousarray(states[:, _ALPHA])
        out = np.empty(len(states), dtype=np.bool_)
        g = self.geometry
        legal_states_nested(T, alpha, *self._samples, g.sdf_values, g.sdf_origin, 1.0 / g.sdf_voxel_m, g.sdf_far_m,
                     self._min_distance, *self._corners, self._support, out)
        return out


def _box_surface_samples(half: np.ndarray, spacing: float) -> np.ndarray:
    """(N, 3) points on the surface of a box centred at 0 with half extents ``half``, <= spacing apart."""
    out = []
    for axis in range(3):
        others = [i for i in range(3) if i != axis]
        grids = [np.linspace(-half[i], half[i], max(2, int(math.ceil(2 * half[i] / spacing)) + 1)) for i in others]
        a, b = np.meshgrid(*grids, indexing="ij")
        for sign in (-1.0, 1.0):
            pts = np.zeros(a.shape + (3,))
            pts[..., axis] = sign * half[axis]
            pts[..., others[0]] = a
            pts[..., others[1]] = b
            out.append(pts.reshape(-1, 3))
    return np.concatenate(out)


def _edges_cross_box(local_vertices: np.ndarray, edges: np.ndarray, half: np.ndarray,
                     max_edge_m: float = np.inf) -> bool:
    """Whether any segment (E, 2) of (V, 3) box-local vertices meets the open box |x| < half (slabs).
    ``max_edge_m`` (the longest edge) lets only edges with both ends that near the box be tested."""
    if np.isfinite(max_edge_m):
        near_vertex = np.all(np.abs(local_vertices) < half + max_edge_m, axis=1)
        edges = edges[near_vertex[edges[:, 0]] & near_vertex[edges[:, 1]]]
        if not len(edges):
            return False
    a = local_vertices[edges[:, 0]]
    b = local_vertices[edges[:, 1]]
    # Only edges whose bounding box overlaps the box can cross it.
    near = np.all((np.minimum(a, b) < half) & (np.maximum(a, b) > -half), axis=1)
    if not near.any():
        return False
    a, b = a[near], b[near]
    d = b - a
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - a) / d
        t2 = (half - a) / d
    lo = np.where(d != 0, np.minimum(t1, t2), np.where(np.abs(a) < half, -np.inf, np.inf))
    hi = np.where(d != 0, np.maximum(t1, t2), np.where(np.abs(a) < half, np.inf, -np.inf))
    t_in = np.maximum(lo.max(axis=1), 0.0)
    t_out = np.minimum(hi.min(axis=1), 1.0)
    return bool(np.any(t_in < t_out))


#: The 12 edges of a box as pairs of indices into :func:`_box_corners` (corners differ in one sign).
_BOX_EDGES = np.array([(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1])


def _box_edges_cross_surface(geometry: ObjectGeometry, corners: np.ndarray) -> bool:
    """Whether any of the box's 12 edges (corners (8, 3), object frame) crosses the object's surface."""
    a = corners[_BOX_EDGES[:, 0]]
    b = corners[_BOX_EDGES[:, 1]]
    return bool(np.any(geometry.ray_hit_distance(a, b - a) <= 1.0))


def grasp_collides(geometry: ObjectGeometry, model: VelvetFingersModel, T_object_gripper: np.ndarray,
                   alpha_rad: float, *, tolerance_m: float, spacing_m: float) -> str | None:
    """Exact-ish collision check of one gripper pose; returns what collides, or None.

    Each collision box, shrunk by ``tolerance_m``, must hold no object vertex, be crossed by no
    object edge (slab test) and none of its edges may cross the object's surface (open3d ray
    casts), have no surface sample (``spacing_m`` apart) inside the object (winding number), and no
    corner below the table. For a watertight object that is exact: two intersecting surfaces have an
    edge of one crossing the other, and containment either way shows as a vertex inside the box or
    a box sample inside the object. A box whose centre is farther outside the object than its
    circumscribed radius (exact signed distance) needs only the table test.
    """
    frames = link_frames(model, alpha_rad)
    vertices = geometry.mesh.vertices
    boxes = collision_boxes(model)
    placed = []
    for box in boxes:
        half = np.maximum(np.array(box.half_extents) - tolerance_m, 1e-6)
        T_object_link = T_object_gripper @ frames[box.link]
        R = T_object_link[:3, :3]
        placed.append((half, R, T_object_link[:3, 3] + R @ np.array(box.center_link)))
    # A box whose centre is outside the object by more than its circumscribed radius lies wholly
    # outside it (exact signed distance, open3d): only its corners need the table test.
    radii = np.array([np.linalg.norm(h) for h, _, _ in placed])
    clear = geometry.signed_distance(np.array([c for _, _, c in placed])) >= radii + FLOAT32_SLACK_M
    for box, (half, R, center), far in zip(boxes, placed, clear):
        if far:
            corners = _box_corners(half) @ R.T + center
            if geometry.support_z_m is not None and corners[:, 2].min() < geometry.support_z_m - tolerance_m:
                return f"{box.link} below the table"
            continue
        local = (vertices - center) @ R
        if np.any(np.all(np.abs(local) < half, axis=1)):
            return f"object vertex inside {box.link}"
        corners = _box_corners(half) @ R.T + center
        if geometry.support_z_m is not None and corners[:, 2].min() < geometry.support_z_m - tolerance_m:
            return f"{box.link} below the table"
        if _edges_cross_box(local, geometry.mesh_edges, half, geometry.max_edge_m):
            return f"object edge through {box.link}"
        if _box_edges_cross_surface(geometry, corners):
            return f"{box.link} edge through the object surface"
        samples = _box_surface_samples(half, spacing_m) @ R.T + center
        if geometry.occupancy(samples).any():
            return f"{box.link} surface inside the object"
    return None


# ---------------------------------------------------------------------------------------- Algorithm 1


def _base_frames(geometry: ObjectGeometry, vertex_ids: np.ndarray, parallel_cos: float) -> np.ndarray:
    """(K, 4, 4) chain base frames at vertices: +y = -normal, +x normal to the largest principal
    direction that is not parallel to the approach."""
    p = geometry.mesh.vertices[vertex_ids]
    y = -geometry.vertex_normals[vertex_ids]
    y /= np.linalg.norm(y, axis=1, keepdims=True)
    axes = geometry.principal_axes
    cos = np.abs(y @ axes.T)  # (K, 3)
    usable = cos < parallel_cos
    first = np.where(usable.any(axis=1), usable.argmax(axis=1), cos.argmin(axis=1))
    e = axes[first]
    x = np.cross(e, y)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    z = np.cross(x, y)
    T = np.zeros((len(vertex_ids), 4, 4))
    T[:, :3, 0], T[:, :3, 1], T[:, :3, 2], T[:, :3, 3] = x, y, z, p
    T[:, 3, 3] = 1.0
    return T


def plan_flavour(geometry: ObjectGeometry, flavour: str, count: int, *, config: PlannerConfig,
                 rng: np.random.Generator, keep_traces: int = 8) -> tuple[list[Grasp], dict, np.ndarray]:
    """Algorithm 1 for one flavour: up to ``count`` grasps. Returns (grasps, stats, traces).

    Chains stream through ``config.chains_per_round`` slots (:func:`anneal_stream`): a chain that
    completes its budget, or is pruned by ``config.prune``, frees its slot for the next chain
    (the next legal start of the next sampled vertex). Near the end only as many chains are
    started as the observed yield says are needed, so few are abandoned half-way.
    """
    started = time.perf_counter()
    problem = GraspProblem(geometry, flavour, config)
    model = config.gripper
    n_j = config.rolls
    n_slots = config.chains_per_round
    alpha0 = config.initial_alpha_rad[FLAVOURS.index(flavour)]
    d0 = gripper_reach_m(model, alpha0) + config.initial_standoff_m
    order = rng.permutation(len(geometry.mesh.vertices))
    # a vertex of no face with area (YCB's gelatin box has some) has no normal to approach along
    order = order[np.linalg.norm(geometry.vertex_normals, axis=1)[order] > 0]
    if config.max_vertices is not None:
        order = order[: config.max_vertices]
    lower_off = np.array([-config.distance_half_range_m, -config.roll_half_range_rad,
                          -config.pitch_half_range_rad, np.nan])
    circular = np.array([False, config.roll_half_range_rad >= math.pi, config.pitch_half_range_rad >= math.pi,
                         False])
    stats = dict(vertices=0, chains=0, illegal_starts=0, pruned=0, below_energy_max=0,
                 rejected_by_exact_energy=0, rejected_by_check=0, energy_evaluations=0, legality_evaluations=0,
                 exact_fallbacks=0, exact_rechecks=0, steps=0)
    grasps: list[Grasp] = []
    traces: list[tuple[float, np.ndarray]] = []
    problem.set_bases(np.tile(np.eye(4), (n_slots, 1, 1)))
    slot_x0 = np.zeros((n_slots, 4))
    slot_vertex = np.zeros(n_slots, dtype=np.int64)
    slot_roll = np.zeros(n_slots, dtype=np.int64)
    # Legal starts not yet in a slot: (bases, x0, vertex, roll).
    buffer = [np.zeros((0, 4, 4)), np.zeros((0, 4)), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)]
    state = dict(position=0, in_flight=0, finished=0)
    start_problem = copy.copy(problem)  # same samples, its own base frames

    def draw_starts(n: int) -> None:
        """Sample vertices until the buffer holds n legal starts or the vertices run out."""
        while len(buffer[1]) < n and state["position"] < len(order):
            n_vertices = max(1, int(math.ceil((n - len(buffer[1])) / n_j)))
            vertex_ids = order[state["position"]: state["position"] + n_vertices]
            state["position"] += len(vertex_ids)
            stats["vertices"] += len(vertex_ids)
            bases = np.repeat(_base_frames(geometry, vertex_ids, config.parallel_cos), n_j, axis=0)
            roll_index = np.tile(np.arange(n_j), len(vertex_ids))
            x0 = np.zeros((len(bases), 4))
            x0[:, _D] = d0
            x0[:, _ROLL] = roll_index * (2 * math.pi / n_j)
            x0[:, _ALPHA] = alpha0
            start_problem.set_bases(bases)
            legal0 = start_problem.legal(x0, np.arange(len(x0)))
            stats["chains"] += len(x0)
            stats["illegal_starts"] += int((~legal0).sum())
            keep = np.flatnonzero(legal0)
            for i, part in enumerate((bases[keep], x0[keep], np.repeat(vertex_ids, n_j)[keep], roll_index[keep])):
                buffer[i] = np.concatenate([buffer[i], part])

    def refill(free: np.ndarray):
        needed = count - len(grasps)
        n = len(free)
        if needed <= 0:
            n = 0
        elif state["finished"] and state["in_flight"]:
            # Chains still expected to be needed, with the yield seen so far (at least half a grasp overall).
            yield_per_chain = max(len(grasps), 0.5) / state["finished"]
            wanted = int(math.ceil(END_OVERSHOOT * needed / yield_per_chain)) - state["in_flight"]
            n = min(n, max(wanted, 0))
        draw_starts(n)
        n = min(n, len(buffer[1]))
        slots = free[:n]
        problem.T_object_base[slots] = buffer[0][:n]
        slot_x0[slots], slot_vertex[slots], slot_roll[slots] = buffer[1][:n], buffer[2][:n], buffer[3][:n]
        for i in range(len(buffer)):
            buffer[i] = buffer[i][n:]
        state["in_flight"] += n
        x0 = slot_x0[slots]
        lower = x0 + lower_off
        upper = x0 - lower_off
        lower[:, _ALPHA], upper[:, _ALPHA] = model.alpha_min_rad, model.alpha_max_rad
        circ_lo = x0 - math.pi
        lower = np.where(circular, circ_lo, lower)
        upper = np.where(circular, circ_lo + 2 * math.pi, upper)
        return x0.copy(), lower, upper

    exact = config.energy_model == "exact"
    margin = 0.0 if exact else config.recheck_margin

    def finish(slots, best_states, best_energies, chain_traces, pruned) -> bool:
        state["in_flight"] -= len(slots)
        state["finished"] += len(slots)
        cand = np.flatnonzero(~pruned & (best_energies <= config.energy_max + margin))
        if not len(cand):
            return False
        energies = best_energies[cand]
        if not exact:  # the grid's energy guided the search; the returned energy is exact
            energies = problem.exact_energy(best_states[cand], slots[cand])
            stats["exact_rechecks"] += len(cand)
        stats["below_energy_max"] += int((best_energies[cand] <= config.energy_max).sum())
        T_all = problem.transforms(best_states[cand], slots[cand])
        for T, i, energy in zip(T_all, cand, energies):
            if len(grasps) >= count:
                break
            slot = slots[i]
            if energy > config.energy_max:
                stats["rejected_by_exact_energy"] += 1
                continue
            st = best_states[i]
            why = grasp_collides(geometry, model, T, float(st[_ALPHA]), tolerance_m=config.collision_tolerance_m,
                                 spacing_m=config.verify_spacing_m)
            if why is not None:
                stats["rejected_by_check"] += 1
                log.debug("object %r: %s grasp from vertex %d rejected: %s", geometry.name, flavour,
                          slot_vertex[slot], why)
                continue
            grasps.append(Grasp(flavour=flavour, T_object_gripper=T, alpha_rad=float(st[_ALPHA]),
                                energy=float(energy), vertex_index=int(slot_vertex[slot]),
                                roll_index=int(slot_roll[slot]), state=st.copy(),
                                initial_state=slot_x0[slot].copy()))
            traces.append((float(energy), chain_traces[i].copy()))
        traces[:] = sorted(traces, key=lambda item: item[0])[:keep_traces]
        return len(grasps) >= count

    prune = tuple((f, m * config.energy_max) for f, m in config.prune)
    result = anneal_stream(problem.energy, refill, finish, slots=n_slots, n_vars=len(STATE_NAMES),
                           max_jump=np.array(config.max_jump), rng=rng, config=config.annealing, circular=circular,
                           legal_fn=problem.legal, prune=prune)
    stats.update(pruned=result.pruned, steps=result.steps, energy_evaluations=result.energy_evaluations,
                 legality_evaluations=result.legality_evaluations, exact_fallbacks=problem.exact_fallbacks,
                 annealed_chains=result.chains)
    stats["seconds"] = time.perf_counter() - started
    log.info("object %r, %s: %d chains annealed (%d pruned), %d grasps", geometry.name, flavour, result.chains,
             result.pruned, len(grasps))
    trace_array = np.stack([t for _, t in traces]) if traces else np.zeros((0, config.annealing.steps + 1))
    return grasps, stats, trace_array


def split_counts(mode: str, count: int) -> dict[str, int]:
    """Grasps per flavour for a planning mode (mixed: half each, the odd one to pinch)."""
    if mode == "mixed":
        return {"pinch": (count + 1) // 2, "envelope": count // 2}
    if mode in FLAVOURS:
        return {mode: count}
    raise ConfigError(f"grasp flavour {mode!r} is not one of {', '.join(MODES)}")


def plan_grasps(mesh: Mesh | ObjectGeometry, mode: str, *, rng: np.random.Generator,
                config: PlannerConfig = PlannerConfig(), count: int | None = None, name: str = "object",
                recorder: Recorder | None = None, nthreads: int = 0) -> PlanningResult:
    """Plan grasps of one object (Algorithm 1).

    Args:
        mesh: the object's model (object frame, z up, resting on the table at its lowest point), or
            an already prepared :class:`ObjectGeometry`.
        mode: ``"pinch"``, ``"envelope"`` or ``"mixed"`` (half pinch, half envelope).
        rng: the random generator; the same seed gives the same grasps.
        config: planner settings (Table I defaults).
        count: grasps in total (default: ``config.grasps_per_flavour``).
        name: the object's name for messages and logs.
        recorder: rerun sink for energy traces and grasps (no-op by default).
        nthreads: open3d threads (0 = all cores; use 1 per worker in a process pool).

    Returns:
        :class:`PlanningResult`; fewer grasps than requested come with reasons (an object too wide
        for the gripper gets zero grasps and says so).

    Raises:
        PlanningError: the mesh is empty or not watertight and cannot be repaired.
    """
    started = time.perf_counter()
    requested = split_counts(mode, config.grasps_per_flavour if count is None else int(count))
    opening = config.gripper.max_opening_m()
    if isinstance(mesh, ObjectGeometry):
        geometry, width = mesh, mesh.min_width_m
    else:
        # Too wide for the gripper: say so without building the object's query structures (seconds to
        # minutes for a large object).
        width = min_width_m(mesh.vertices) if len(mesh.vertices) >= 4 else 0.0
        geometry = None if width > opening else prepare_object(mesh, name=name, config=config.geometry,
                                                               nthreads=nthreads)
    reasons: list[str] = []
    grasps: list[Grasp] = []
    stats: dict = {}
    traces: dict = {}
    if width > opening:
        reasons.append(f"object {name!r} is {width:.3f} m wide in its narrowest direction; the "
                       f"gripper opens at most {opening:.3f} m between the fingertips, so it cannot grasp it "
                       "(zero grasps)")
        log.warning(reasons[-1])
    else:
        streams = rng.spawn(len(requested))
        for (flavour, n), stream in zip(requested.items(), streams):
            found, flavour_stats, trace = plan_flavour(geometry, flavour, n, config=config, rng=stream)
            grasps += found
            stats[flavour] = flavour_stats
            traces[flavour] = trace
            if len(found) < n:
                reasons.append(
                    f"{flavour}: found {len(found)} of {n} grasps with E <= {config.energy_max:g} after trying "
                    f"{flavour_stats['vertices']} of {len(geometry.mesh.vertices)} vertices "
                    f"({flavour_stats['chains']} chains, {flavour_stats['illegal_starts']} colliding starts, "
                    f"{flavour_stats['below_energy_max']} below E_max, {flavour_stats['rejected_by_check']} "
                    "rejected by the exact collision check)")
                log.warning("object %r: %s", name, reasons[-1])
    result = PlanningResult(object_name=name, mode=mode, requested=requested, grasps=tuple(grasps), stats=stats,
                            reasons=tuple(reasons), repairs=tuple(geometry.repairs) if geometry else (),
                            traces=traces, seconds=time.perf_counter() - started)
    if recorder is not None and recorder.enabled and geometry is not None:
        from .visualize import log_planning_result

        log_planning_result(recorder, geometry.mesh, result, model=config.gripper)
    return result
