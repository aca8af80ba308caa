"""Algorithm 1: grasp planning for the Velvet Fingers by simulated annealing of Eq. 1.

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
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import ConfigError, PlanningError
from ..mesh import Mesh
from ..viz import Recorder
from .annealing import AnnealingConfig, anneal
from .energy import DEFAULT_DISTANCE_SCALE_M, contact_energy
from ._kernels import legal_states
from .gripper import (ContactSet, VelvetFingersModel, box_corners, collision_boxes, contact_set, contacts_gripper,
                      link_frames, surface_samples)
from .objects import ObjectGeometry, ObjectGeometryConfig, prepare_object

__all__ = ["FLAVOURS", "MODES", "STATE_NAMES", "PlannerConfig", "Grasp", "PlanningResult", "GraspProblem",
           "plan_grasps", "plan_flavour", "split_counts", "grasp_collides", "gripper_transforms"]

log = logging.getLogger(__name__)

#: Grasp flavours of Fig. 2 (stored per grasp) and planning modes (mixed = half of each).
FLAVOURS = ("pinch", "envelope")
MODES = ("pinch", "envelope", "mixed")
#: The decision variables of a state, in order.
STATE_NAMES = ("d_m", "roll_rad", "pitch_rad", "alpha_rad")
_D, _ROLL, _PITCH, _ALPHA = range(4)
#: Safety margin of the annealing's grid-based legality test over the exact check, in voxels.
GRID_MARGIN_VOXELS = 0.25


@dataclass(frozen=True)
class PlannerConfig:
    """Grasp planner settings; defaults are the paper's Table I where it has them.

    Attributes:
        grasps_per_flavour: n_G, grasps to find per flavour (paper: 400; mixed = half each).
        rolls: n_J, initial rolls per vertex (paper: 4).
        roll_half_range_rad / pitch_half_range_rad / distance_half_range_m: Table I boxes
            (+-pi/10, +-pi/10, +-0.4 m) around the initial state.
        energy_max: E_max, largest energy kept (paper: 20), with ``distance_scale_m`` (s of Eq. 1).
        distance_scale_m: s of Eq. 1 (3 mm, see velvet.grasping.energy).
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
        verify_spacing_m: sample spacing of the exact collision check on the box faces.
        legality_spacing_m / palm_legality_spacing_m: sample spacing on the finger / palm box faces
            for the annealing's legality test against the distance grid (5 mm on the fingers, where
            object edges meet the belts; 1 cm on the palm; what slips between is left to the exact
            check).
        annealing: the solver's settings (budget = ``annealing.steps``).
        gripper: the gripper model.
        geometry: mesh repair and distance-grid settings.
    """

    grasps_per_flavour: int = 400
    rolls: int = 4
    roll_half_range_rad: float = math.pi / 10
    pitch_half_range_rad: float = math.pi / 10
    distance_half_range_m: float = 0.4
    energy_max: float = 20.0
    distance_scale_m: float = DEFAULT_DISTANCE_SCALE_M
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
        stats: {flavour: {vertices, chains, illegal_starts, below_energy_max, rejected_by_check,
            energy_evaluations, legality_evaluations, steps, seconds}}.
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
        self.contacts: ContactSet = contact_set(config.gripper, flavour)
        tol = config.collision_tolerance_m
        self._samples = surface_samples(config.gripper, spacing_m=config.legality_spacing_m,
                                        palm_spacing_m=config.palm_legality_spacing_m).kernel_arrays(config.gripper)
        self._corners = box_corners(config.gripper).kernel_arrays(config.gripper)[:3]
        # Stricter than the exact check by the grid's interpolation error, so that annealed states
        # pass it: trilinear interpolation of exact distances errs by up to about voxel^2 / (8 R)
        # on a surface of curvature radius R, and by a fraction of a voxel near edges.
        self._min_distance = -tol + GRID_MARGIN_VOXELS * geometry.sdf_voxel_m
        self._support = -np.inf if geometry.support_z_m is None else geometry.support_z_m - tol
        self.T_object_base = np.zeros((0, 4, 4))

    def set_bases(self, T_object_base: np.ndarray) -> None:
        self.T_object_base = np.asarray(T_object_base, dtype=np.float64)

    def transforms(self, states: np.ndarray, chains: np.ndarray) -> np.ndarray:
        return gripper_transforms(self.T_object_base[chains], states)

    def contacts_object(self, states: np.ndarray, chains: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M, C, 3) contact points and normals in the object frame."""
        T = self.transforms(states, chains)
        p, n = contacts_gripper(self.model, self.contacts, states[:, _ALPHA])
        return _to_object(T, p), _to_object(T, n, vectors=True)

    def energy(self, states: np.ndarray, chains: np.ndarray) -> np.ndarray:
        p, n = self.contacts_object(states, chains)
        return contact_energy(p, n, self.geometry.closest_points, distance_scale_m=self.config.distance_scale_m)

    def legal(self, states: np.ndarray, chains: np.ndarray) -> np.ndarray:
        """(M,) bool: no collision-box surface sample is deeper than the tolerance inside the object
        (distance grid) and no box corner is below the table."""
        T = np.ascontiguousarray(self.transforms(states, chains))
        alpha = np.ascontiguousarray(states[:, _ALPHA])
        out = np.empty(len(states), dtype=np.bool_)
        g = self.geometry
        legal_states(T, alpha, *self._samples, g.sdf_values, g.sdf_origin, 1.0 / g.sdf_voxel_m, g.sdf_far_m,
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


def grasp_collides(geometry: ObjectGeometry, model: VelvetFingersModel, T_object_gripper: np.ndarray,
                   alpha_rad: float, *, tolerance_m: float, spacing_m: float) -> str | None:
    """Exact-ish collision check of one gripper pose; returns what collides, or None.

    Each collision box, shrunk by ``tolerance_m``, must hold no object vertex, have no surface sample
    (``spacing_m`` apart) inside the object (open3d occupancy), and no corner below the table.
    """
    frames = link_frames(model, alpha_rad)
    vertices = geometry.mesh.vertices
    for box in collision_boxes(model):
        half = np.maximum(np.array(box.half_extents) - tolerance_m, 1e-6)
        T_object_link = T_object_gripper @ frames[box.link]
        R = T_object_link[:3, :3]
        center = T_object_link[:3, 3] + R @ np.array(box.center_link)
        local = (vertices - center) @ R
        if np.any(np.all(np.abs(local) < half, axis=1)):
            return f"object vertex inside {box.link}"
        corners = _box_corners(half) @ R.T + center
        if geometry.support_z_m is not None and corners[:, 2].min() < geometry.support_z_m - tolerance_m:
            return f"{box.link} below the table"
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
    """Algorithm 1 for one flavour: up to ``count`` grasps. Returns (grasps, stats, traces)."""
    started = time.perf_counter()
    problem = GraspProblem(geometry, flavour, config)
    model = config.gripper
    n_j = config.rolls
    alpha0 = config.initial_alpha_rad[FLAVOURS.index(flavour)]
    d0 = gripper_reach_m(model, alpha0) + config.initial_standoff_m
    annealing = replace(config.annealing, record_trace=True)
    order = rng.permutation(len(geometry.mesh.vertices))
    if config.max_vertices is not None:
        order = order[: config.max_vertices]
    lower_off = np.array([-config.distance_half_range_m, -config.roll_half_range_rad,
                          -config.pitch_half_range_rad, np.nan])
    circular = np.array([False, config.roll_half_range_rad >= math.pi, config.pitch_half_range_rad >= math.pi,
                         False])
    stats = dict(vertices=0, chains=0, illegal_starts=0, below_energy_max=0, rejected_by_check=0,
                 energy_evaluations=0, legality_evaluations=0, steps=0, rounds=0)
    grasps: list[Grasp] = []
    traces: list[tuple[float, np.ndarray]] = []
    position = 0
    yield_per_vertex = None
    while len(grasps) < count and position < len(order):
        needed = count - len(grasps)
        max_vertices = config.chains_per_round // n_j
        if yield_per_vertex:
            n_vertices = int(math.ceil(1.25 * needed / yield_per_vertex)) + 1
            n_vertices = min(max(n_vertices, 4), max_vertices)
        else:
            n_vertices = max_vertices
        vertex_ids = order[position: position + n_vertices]
        position += len(vertex_ids)
        stats["vertices"] += len(vertex_ids)
        stats["rounds"] += 1
        bases = np.repeat(_base_frames(geometry, vertex_ids, config.parallel_cos), n_j, axis=0)
        roll_index = np.tile(np.arange(n_j), len(vertex_ids))
        chain_vertex = np.repeat(vertex_ids, n_j)
        x0 = np.zeros((len(bases), 4))
        x0[:, _D] = d0
        x0[:, _ROLL] = roll_index * (2 * math.pi / n_j)
        x0[:, _ALPHA] = alpha0
        problem.set_bases(bases)
        legal0 = problem.legal(x0, np.arange(len(x0)))
        stats["chains"] += len(x0)
        stats["illegal_starts"] += int((~legal0).sum())
        keep = np.flatnonzero(legal0)
        if len(keep) == 0:
            continue
        bases, x0, roll_index, chain_vertex = bases[keep], x0[keep], roll_index[keep], chain_vertex[keep]
        problem.set_bases(bases)
        lower = x0 + lower_off
        upper = x0 - lower_off
        lower[:, _ALPHA], upper[:, _ALPHA] = model.alpha_min_rad, model.alpha_max_rad
        circ_lo = x0 - math.pi
        lower = np.where(circular, circ_lo, lower)
        upper = np.where(circular, circ_lo + 2 * math.pi, upper)
        result = anneal(problem.energy, x0, lower=lower, upper=upper, max_jump=np.array(config.max_jump),
                        rng=rng, config=annealing, circular=circular, legal_fn=problem.legal)
        stats["energy_evaluations"] += result.energy_evaluations
        stats["legality_evaluations"] += result.legality_evaluations
        stats["steps"] += result.steps * len(x0)
        good = np.flatnonzero(result.best_energies <= config.energy_max)
        stats["below_energy_max"] += len(good)
        T_all = problem.transforms(result.best_states[good], good) if len(good) else np.zeros((0, 4, 4))
        found_this_round = 0
        for T, chain in zip(T_all, good):
            if len(grasps) >= count:
                break
            state = result.best_states[chain]
            why = grasp_collides(geometry, model, T, float(state[_ALPHA]), tolerance_m=config.collision_tolerance_m,
                                 spacing_m=config.verify_spacing_m)
            if why is not None:
                stats["rejected_by_check"] += 1
                log.debug("object %r: %s grasp from vertex %d rejected: %s", geometry.name, flavour,
                          chain_vertex[chain], why)
                continue
            grasps.append(Grasp(flavour=flavour, T_object_gripper=T, alpha_rad=float(state[_ALPHA]),
                                energy=float(result.best_energies[chain]), vertex_index=int(chain_vertex[chain]),
                                roll_index=int(roll_index[chain]), state=state.copy(), initial_state=x0[chain].copy()))
            found_this_round += 1
            traces.append((float(result.best_energies[chain]), result.trace[:, chain].copy()))
        traces = sorted(traces, key=lambda item: item[0])[:keep_traces]
        # Grasps per sampled vertex so far (at least half a grasp over all, so rounds stay bounded).
        yield_per_vertex = max(len(grasps), 0.5) / stats["vertices"]
        log.info("object %r, %s: round %d, %d chains, %d below E_max, %d grasps so far",
                 geometry.name, flavour, stats["rounds"], len(x0), len(good), len(grasps))
    stats["seconds"] = time.perf_counter() - started
    trace_array = np.stack([t for _, t in traces]) if traces else np.zeros((0, annealing.steps + 1))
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
    geometry = mesh if isinstance(mesh, ObjectGeometry) else prepare_object(mesh, name=name, config=config.geometry,
                                                                            nthreads=nthreads)
    reasons: list[str] = []
    grasps: list[Grasp] = []
    stats: dict = {}
    traces: dict = {}
    opening = config.gripper.max_opening_m()
    if geometry.min_width_m > opening:
        reasons.append(f"object {name!r} is {geometry.min_width_m:.3f} m wide in its narrowest direction; the "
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
                            reasons=tuple(reasons), repairs=tuple(geometry.repairs), traces=traces,
                            seconds=time.perf_counter() - started)
    if recorder is not None and recorder.enabled:
        from .visualize import log_planning_result

        log_planning_result(recorder, geometry.mesh, result, model=config.gripper)
    return result
