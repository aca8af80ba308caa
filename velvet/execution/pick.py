"""The paper's online stage (its Fig. 4): look, recognise, rank the stored grasps, plan, grasp, pull in, lift, bin.

:class:`PickSession` runs on a :class:`~velvet.execution.scene.Cell` (table, arm + Velvet Fingers, wrist
camera, objects) and a model database's objects (meshes, grasps, feature models):

1. **Look**: the arm moves to the look pose (the wrist camera looking down at 60 deg at the table centre,
   0.69 m from it or farther: stepped back until the tallest database object anywhere in the placement
   region is beyond the Xtion's 0.5 m minimum range, :func:`choose_look_pose`), the camera renders an
   RGB-D frame with the sensor model, and
   :func:`velvet.recognition.recognize` finds the objects in it. The pipeline only ever uses these
   detections for object poses, never the simulator's true poses.
2. **Rank**: the detected object's stored grasps in the detected pose (T_world_gripper = T_world_camera @
   T_camera_object @ T_object_gripper), each replaced by its half-turn twin when that needs the smaller
   wrist rotation, ordered by the paper's score (energy / max energy + 1 - cos of the wrist rotation).
3. **First feasible**: IK verified by forward kinematics (collision-free, the fingers at the grasp's
   opening; the gripper may touch the target object and the table there), a pre-grasp pose
   ``pregrasp_distance_m`` back along the approach (collision-free with the full margin), the straight
   approach between them (dense checks), and an RRT-Connect joint path to the pre-grasp re-checked
   densely. Every rejected candidate keeps its reason.
4. **Execute**: follow the path, approach, close under the current threshold, pull in (triggered
   automatically from the belt and closing currents, velvet.execution.gripper_sim), squeeze, lift 10 cm
   on a straight line, hold 2 s, verify (the object still touches the fingers, is above the table and did
   not slide in the fingers), carry it beside the table (straight up, then a swing of the base joint,
   which keeps the gripper's tilt against gravity; else a planned path to a top-down drop pose over the
   bin area) and open: it falls off the table. Then look again, until nothing is detected.

Where the simulation stands in for robot sensors (documented, not perception): the collision checker
uses the simulated bodies as its obstacle map (a real cell would use the depth image or the detected
models), the gripper's "object at the palm" pull-in criterion reads the palm's distance to the detected
object's simulated body, and the verification after the hold reads the simulated contacts and pose
(the real gripper would report the finger angles and currents). Which simulated body a detection is
("the body nearest to the detected pose") is decided once per detection for these sensors and for the
report; a detection with no body near it is a false detection and is reported as such.

Reproducibility: a seeded run gives the same report in any process. Everything random draws from the
session's seeded generator (OMPL is seeded per plan), and detected poses are snapped to a 1e-9 grid
(:func:`snap_pose`) because recognition's ICP differs in the last bits from call to call.

All timings are wall-clock seconds per stage (perception, ranking, ik, planning, execution) plus the
simulated time; the rerun recorder gets everything on the ``sim_time`` timeline.
"""

from __future__ import annotations

import logging
import math
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from typing import Iterator, Sequence

import numpy as np

from ..errors import ConfigError, VelvetError
from ..geometry import from_rotvec, invert, look_at, make_transform, rotation_angle
from ..grasping.ranking import execution_order, ranking_scores
from ..viz import NullRecorder, Recorder
from .arm import RobotLogger
from .config import BeltMode
from .kinematics import IKConfig, fk_gripper, grasp_twins, in_reach_shell, solve_ik, wrist_reach_m
from .motion import CollisionChecker, CollisionConfig, MotionConfig, linear_move, plan_motion, time_line, time_path
from .scene import Cell

__all__ = ["PickError", "PickConfig", "ClearConfig", "Candidate", "Rejection", "Attempt", "LookResult",
           "PickResult", "ClearResult", "ObjectData", "PickSession", "STAGES", "REASONS", "perturb_pose",
           "snap_pose", "POSE_GRID", "LookPose", "choose_look_pose", "load_table_objects", "open_session"]

log = logging.getLogger(__name__)

#: Stages of the per-stage wall-time breakdown.
STAGES = ("perception", "ranking", "ik", "planning", "execution")
#: Reasons a grasp candidate or an attempt is given up (JSON reports use these words).
REASONS = ("no_ik", "goal_in_collision", "pregrasp_no_ik", "pregrasp_in_collision", "approach_blocked",
           "no_path", "start_in_collision", "recheck_failed", "lift_unreachable", "closed_on_nothing",
           "no_contact", "lift_blocked", "slipped", "dropped", "no_bin_path", "failed_before")
#: A detection is matched to the simulated body whose origin is nearest, within this distance (for the
#: simulated sensors and the report; farther: a false detection).
BODY_MATCH_M = 0.05
#: An object counts as placed when it ended this far below the table top (it fell off into the bin area).
PLACED_BELOW_TABLE_M = 0.05
#: Where placed objects are parked (far below everything; static), metres.
PARK_Z_M = -5.0
#: Fingers count as at their commanded opening within this, rad.
OPENING_TOLERANCE_RAD = 0.01
#: Opening the fingers gives up after this (they open at 1 rad/s over at most pi/2), s.
MAX_OPEN_S = 3.0
#: Detected poses are snapped to this grid (metres for the translation, the rotation matrix's elements)
#: before the pipeline uses them. Open3D's point-to-plane ICP in recognition is not bit-reproducible: the
#: same call on the same arrays gave 4 and 8 distinct results in two runs of 300 repetitions in one
#: process, at most 1.1e-16 apart; recognising one saved wrist frame gave another pose in 2 of 15 fresh
#: processes (4 of 14 with OMP_NUM_THREADS=1: not only thread order), and 1 of 6 seed-3 `velvet clear`
#: runs then dropped the box it placed in the others (a grasp on a last-bit different pose grips
#: differently: physics amplifies it). 1e-9 is 1e7 times that noise (two runs straddle a grid line with
#: probability ~1e-7 per element) and 1e6 times finer than the sensor's millimetres.
POSE_GRID = 1e-9


class PickError(VelvetError):
    """The pick or clear run cannot start for this input (no grasps, no feature model, nothing to place)."""


#: Bearings of the base joint the carry tries for its drop point: from the bin's, in 10 deg steps away
#: from the table, up to 150 deg on.
DROP_BEARING_STEP_RAD = math.radians(10.0)
DROP_BEARING_STEPS = 16
#: PickConfig.verified_grasps choices.
VERIFIED_GRASPS = ("prefer", "only", "ignore")


@dataclass(frozen=True)
class PickConfig:
    """One pick: look, recognise, rank, plan, grasp, verify, bin.

    Attributes:
        pull_in: run the pull-in after contact (the paper's strategy).
        flavour: use only grasps of this flavour (``"pinch"`` / ``"envelope"``), None: all.
        verified_grasps: how the simulated outcomes ``velvet plan --verify`` stores with grasps enter the
            ranking: ``"prefer"`` (grasps that held first, then untested ones, those that failed last; the
            paper's score orders each group, so without stored outcomes this is the paper's ranking),
            ``"only"`` (only grasps that held) or ``"ignore"`` (the paper's ranking whatever is stored).
        symmetry_turns: each stored grasp is also tried turned about the object's vertical continuous
            symmetry (a keg, a drum, a ball; stored with the object in the database) in this many even steps
            of a full turn, and by its upright discrete ones (a box's half turn), see
            :func:`upright_symmetry_transforms` (1: the stored grasps only). Of a drum's 24 planned pinches
            the 10 that hold were side grasps the arm reached from almost none of the places on the table.
        max_candidates: grasps tried per object per look, in ranked order (an unreachable one is refused in
            ~1 ms by the reach test, one in collision costs an IK search of ~0.1-0.3 s).
        pose_noise_m / pose_noise_rad: the executor's grasp pose is perturbed by exactly this much (a
            translation of this length and a rotation of this angle about random directions in the gripper
            frame, drawn per candidate): issue 11's 1 cm / 5 deg experiments. 0: the ranked pose.
        pregrasp_distance_m: the pre-grasp pose is this far back along the approach (-y).
        pregrasp_rise_m: where that pre-grasp is in collision, it is tried again this much higher (world z):
            the drum's lowest side pinches put the palm 5 mm above the table there, inside the 1 cm planning
            margin, and with them every one of the 30 candidates of a drum left alone on the table.
        approach_opening_margin_rad: the fingers approach opened this much wider than the grasp's stored
            opening (the planner's alpha is where the belts touch the object: approaching at it drags the
            fingertips along the object's sides), then close onto it.
        lift_m: lift on a straight line (issue 11: 10 cm).
        lift_tilts_deg: where the straight vertical lift cannot keep its line (near the arm's reach the
            IK lost it by 5-10 mm in 15 of 60 keg picks), the lift is tried again along these directions,
            tilted from the vertical towards the arm's base by these angles (deg), rising ``lift_m`` all
            the same: drawing the hand in shortens the reach.
        lift_speed_mps: the lift and the carry's rise with the object move at most this fast along their line
            (the grasp test's 10 cm/s), accelerating once, not at every waypoint (see motion.time_line).
        hold_s: hold still after the lift (issue 11: 2 s).
        max_close_s: closing gives up after this (a stall is normally found within ~1.5 s).
        max_slip_m: verification: the object may move at most this relative to the gripper from the end
            of the grasp to the end of the hold (farther: it slipped).
        min_clearance_m: verification: the object must be this far above the table after the hold.
        pull_in_timeout_s: the pull-in gives up after this (the gripper's own default is NOTES.md's 15 s;
            top-down pinches of boxes standing on the table never reach the palm, stall or wrap, so every
            pull-in ran the full 15 s: 3 s of belt travel at 60 mm/s is 18 cm, more than a phalanx).
        release_s: time to let a released object fall before checking where it is.
        look_eye_m / look_target_m: the wrist camera's nearest look pose: eye and target relative to the
            table centre on the table top (0.69 m from the target, 60 deg down). The session steps the eye
            back from there along the viewing ray (see :func:`choose_look_pose`) until everything the
            database objects can put in view is at least ``look_depth_margin_m`` beyond the sensor's
            minimum range (the Xtion measures from 0.5 m: from the nearest pose a 25 cm keg's top was at
            0.37 m and never measured).
        look_depth_margin_m: that margin (the sensor's depth noise and the objects settling).
        look_step_m: the step back along the viewing ray, m.
        look_max_step_back_m: the largest step back tried (beyond it the look pose is refused, naming it).
        settle_s: simulated time the arm rests at the look pose before the capture (it stops swinging).
        ik: IK tolerances and restarts.
        motion: RRT-Connect settings.
        collision: clearance margins.
        linear_step_m: Cartesian step of the straight approach and lift.
        lift_tolerance_m: the straight lift (and the carry's rise) may leave its line by this much (see
            ``PickSession._lift_ik``).
        drop_margin_m: the carry releases the object where the palm is at least this far beyond the table's
            edge (the widest paper object's half diagonal, 0.12 m, plus room), see ``PickSession._carry``.
        recognition: recognition settings (None: RecognitionConfig()).
    """

    pull_in: bool = True
    flavour: str | None = None
    verified_grasps: str = "prefer"
    symmetry_turns: int = 12
    max_candidates: int = 30
    pose_noise_m: float = 0.0
    pose_noise_rad: float = 0.0
    pregrasp_distance_m: float = 0.10
    pregrasp_rise_m: float = 0.02
    approach_opening_margin_rad: float = 0.35
    lift_m: float = 0.10
    lift_tilts_deg: tuple[float, ...] = (30.0, 50.0)
    lift_speed_mps: float = 0.10
    hold_s: float = 2.0
    max_close_s: float = 4.0
    max_slip_m: float = 0.02
    min_clearance_m: float = 0.03
    pull_in_timeout_s: float = 3.0
    release_s: float = 1.0
    look_eye_m: tuple[float, float, float] = (-0.35, 0.0, 0.60)
    look_target_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    look_depth_margin_m: float = 0.05
    look_step_m: float = 0.01
    look_max_step_back_m: float = 0.6
    settle_s: float = 0.3
    ik: IKConfig = field(default_factory=IKConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    collision: CollisionConfig = field(default_factory=CollisionConfig)
    linear_step_m: float = 0.01
    lift_tolerance_m: float = 0.006
    drop_margin_m: float = 0.15
    recognition: object | None = None

    def __post_init__(self) -> None:
        if self.flavour not in (None, "pinch", "envelope"):
            raise ConfigError(f"PickConfig.flavour: {self.flavour!r} is not pinch, envelope or None")
        if self.verified_grasps not in VERIFIED_GRASPS:
            raise ConfigError(f"PickConfig.verified_grasps: {self.verified_grasps!r} is not one of {VERIFIED_GRASPS}")
        if self.symmetry_turns < 1:
            raise ConfigError(f"PickConfig.symmetry_turns must be >= 1, got {self.symmetry_turns}")
        if self.max_candidates < 1:
            raise ConfigError(f"PickConfig.max_candidates must be >= 1, got {self.max_candidates}")
        if not all(0.0 <= t < 80.0 for t in self.lift_tilts_deg):
            raise ConfigError(f"PickConfig.lift_tilts_deg: every tilt must lie in [0, 80) deg, got {self.lift_tilts_deg}")
        for name in ("pose_noise_m", "pose_noise_rad", "approach_opening_margin_rad", "pregrasp_rise_m", "lift_m",
                     "hold_s", "release_s", "settle_s", "look_depth_margin_m", "look_max_step_back_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"PickConfig.{name} must be a finite number >= 0, got {value}")
        if not (self.pregrasp_distance_m > 0 and self.lift_speed_mps > 0 and self.linear_step_m > 0
                and self.look_step_m > 0 and self.drop_margin_m >= 0):
            raise ConfigError("PickConfig: pregrasp_distance_m, lift_speed_mps, linear_step_m and look_step_m must be "
                              "> 0 and drop_margin_m >= 0")


@dataclass(frozen=True)
class ClearConfig:
    """Clearing a table: pick what is seen, look again, until nothing is seen.

    Attributes:
        pick: the settings of each pick.
        max_looks: looks before the run stops (a safety bound: each look is followed by one attempt).
        max_attempts_per_object: picks of one object (executed attempts, and looks where none of its grasps
            was feasible) before it is left on the table. An object without a feasible grasp is looked at
            again only after an attempt on another object has changed the table.
    """

    pick: PickConfig = field(default_factory=PickConfig)
    max_looks: int = 12
    max_attempts_per_object: int = 3

    def __post_init__(self) -> None:
        if self.max_looks < 1 or self.max_attempts_per_object < 1:
            raise ConfigError("ClearConfig: max_looks and max_attempts_per_object must be >= 1")


@dataclass(frozen=True, eq=False)
class ObjectData:
    """What the pipeline knows about a database object: its grasps and its recognition model.

    Attributes:
        name: database name.
        grasp_ids: (N,) database ids of its grasps.
        T_object_gripper: (N, 4, 4) the grasps' gripper poses in the object frame.
        alpha_rad / energy: (N,) opening angles and energies.
        flavours: (N,) flavour of each grasp.
        verified: (N,) int8 simulated outcome stored with each grasp (``velvet plan --verify``): 1 held,
            -1 failed, 0 never tested (all 0 when no grasp carries an outcome).
    """

    name: str
    grasp_ids: np.ndarray
    T_object_gripper: np.ndarray
    alpha_rad: np.ndarray
    energy: np.ndarray
    flavours: tuple[str, ...]
    verified: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.verified is None:
            object.__setattr__(self, "verified", np.zeros(len(self.grasp_ids), dtype=np.int8))

    @classmethod
    def from_db(cls, db, name: str, *, flavour: str | None = None, symmetry_turns: int = 1) -> "ObjectData":
        """The object's stored grasps, each also turned by the object's upright symmetries
        (:func:`upright_symmetry_transforms` with ``symmetry_turns``; the copies keep their grasp's id,
        energy and outcome). Raises PickError when the object has no grasps (of ``flavour``), saying how
        to plan them."""
        from ..datasets.synth.objects import ObjectSymmetries

        grasps = db.grasps(name, flavour=flavour)
        if not grasps:
            which = f"{flavour} grasps" if flavour else "grasps"
            raise PickError(f"{db.path}: object {name!r} has no {which}; plan them with "
                            f"`velvet plan --db {db.path} --object {name}`"
                            + (f" --flavor {flavour}" if flavour else ""))
        verified = np.array([0 if g.outcome is None else (1 if g.outcome.get("success") else -1) for g in grasps],
                            dtype=np.int8)
        symmetries = ObjectSymmetries.from_dict(db.get_object(name).symmetries, source=f"{db.path}: {name}")
        copies = upright_symmetry_transforms(symmetries, turns=symmetry_turns)
        T = np.stack([g.T_object_gripper for g in grasps])
        n = len(copies)
        return cls(name, np.tile([g.id for g in grasps], n), (copies[:, None] @ T[None]).reshape(-1, 4, 4),
                   np.tile([g.alpha_rad for g in grasps], n), np.tile([g.energy for g in grasps], n),
                   tuple(g.flavour for g in grasps) * n, np.tile(verified, n))


#: Cosine above which a symmetry axis counts as vertical (the object frame's z, up on the table).
UPRIGHT_COS = 1.0 - 1e-6


def upright_symmetry_transforms(symmetries, *, turns: int) -> np.ndarray:
    """(K, 4, 4) T_object_object of the object's symmetries that keep it standing as it stands on the
    table (object frame z up): the identity, the discrete ones that leave z up, and ``turns`` evenly
    spaced rotations about each vertical continuous axis combined with them. A grasp turned by one of
    them grasps the same shape in the same way from another side (a drum's side pinch from wherever
    the arm reaches it); the others would turn it under the table.

    Args:
        symmetries: velvet.datasets.synth.objects.ObjectSymmetries (metres, object frame).
        turns: rotations per full turn of a continuous symmetry (1: none).
    """
    if turns < 1:
        raise ValueError(f"turns: must be >= 1, got {turns}")
    discrete = [np.eye(4)] + [np.asarray(T, dtype=np.float64) for T in symmetries.discrete
                              if float(np.asarray(T)[2, 2]) > UPRIGHT_COS]
    out = list(discrete)
    for axis, offset in symmetries.continuous:
        axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
        if abs(axis[2]) <= UPRIGHT_COS or turns == 1:
            continue
        offset = np.asarray(offset, dtype=np.float64)
        for k in range(1, turns):
            R = from_rotvec(axis * (2.0 * math.pi * k / turns))[:3, :3]
            turn = make_transform(R, offset - R @ offset)  # about the axis through offset
            out += [turn @ D for D in discrete]
        break  # a second vertical axis (a sphere lists x, y and z) adds nothing
    return np.array(out)


@dataclass(frozen=True)
class Rejection:
    """A grasp candidate (or an attempt) given up.

    Attributes:
        object_name: the detected object.
        grasp_id: the database grasp id.
        rank: its position in the ranked list (0 = first).
        reason: one of :data:`REASONS`.
        message: one line for people.
    """

    object_name: str
    grasp_id: int
    rank: int
    reason: str
    message: str


@dataclass(frozen=True, eq=False)
class Candidate:
    """A ranked grasp in the detected pose.

    Attributes:
        index: index into the object's :class:`ObjectData` arrays.
        grasp_id: database id.
        T_world_gripper: (4, 4) target gripper pose (the twin with the smaller wrist rotation, perturbed
            by the configured pose noise).
        alpha_rad: the grasp's stored opening angle.
        score: the paper's ranking score.
        twin: the half-turn twin was taken.
        approach_alpha_rad: the opening the fingers approach with (wider than ``alpha_rad``).
    """

    index: int
    grasp_id: int
    T_world_gripper: np.ndarray
    alpha_rad: float
    score: float
    twin: bool
    approach_alpha_rad: float


@dataclass(frozen=True)
class Attempt:
    """One executed grasp.

    Attributes:
        object_name: the object (as detected).
        grasp_id: the grasp executed.
        success: the object was lifted, held through the hold, carried and released over the bin area and
            ended off the table.
        reason: why not (one of :data:`REASONS`), None on success.
        message: one line for people.
        pull_in: the pull-in's stop reason (None: no pull-in ran).
        slip_m: object motion relative to the gripper from the end of the grasp to the end of the hold.
        position_error_m: distance of the detected object's origin to the simulated one at the look
            (evaluation only: the pipeline never uses the simulated pose).
    """

    object_name: str
    grasp_id: int
    success: bool
    reason: str | None
    message: str
    pull_in: str | None
    slip_m: float
    position_error_m: float


@dataclass(frozen=True, eq=False)
class LookResult:
    """One capture and its recognition.

    Attributes:
        detections: the recognition result's detections.
        T_world_camera: (4, 4) the camera pose at capture.
        frame: the wrist camera frame.
        wall_s: wall time of capture + recognition.
    """

    detections: tuple
    T_world_camera: np.ndarray
    frame: object
    wall_s: float


@dataclass(frozen=True)
class PickResult:
    """Outcome of picking one detected object (all candidates tried until one was executed).

    Attributes:
        object_name: the object.
        attempt: the executed attempt (None: no feasible candidate).
        rejected: candidates given up before execution, in ranked order.
        timings_s: wall seconds per stage of :data:`STAGES`.
        sim_time_s: simulated seconds spent.
        wall_s: wall seconds of the whole pick (perception to release).
    """

    object_name: str
    attempt: Attempt | None
    rejected: tuple[Rejection, ...]
    timings_s: dict
    sim_time_s: float
    wall_s: float

    @property
    def success(self) -> bool:
        return self.attempt is not None and self.attempt.success


@dataclass(frozen=True)
class ClearResult:
    """Outcome of a clear (or single-object pick) run.

    Attributes:
        picks: every pick, in order.
        looks: captures made.
        retrieved: objects placed in the bin area (simulated truth, for the report).
        remaining: objects still on the table at the end (simulated truth).
        knocked_off: objects that fell off the table without being placed (simulated truth).
        never_detected: objects on the table that no look detected (recognition misses).
        false_detections: detections with no simulated body near them (name, look index).
        attempts / successes / drops: executed attempts, successful ones, and those that lost the object
            after it was lifted (slipped, dropped).
        nothing_to_do: the first look found nothing (an empty table).
        timings_s: wall seconds per stage over the run.
        sim_time_s / wall_s: simulated and wall time of the run.
        stop_reason: why the run stopped (``"clear"``: nothing detected; ``"max_looks"``; ``"gave_up"``: every
            detected object failed ``max_attempts_per_object`` times or has had no feasible grasp since the
            last attempt).
    """

    picks: tuple[PickResult, ...]
    looks: int
    retrieved: tuple[str, ...]
    remaining: tuple[str, ...]
    knocked_off: tuple[str, ...]
    never_detected: tuple[str, ...]
    false_detections: tuple
    attempts: int
    successes: int
    drops: int
    nothing_to_do: bool
    timings_s: dict
    sim_time_s: float
    wall_s: float
    stop_reason: str

    def report(self) -> dict:
        """JSON-ready summary: attempts, successes, drops, every rejected grasp's reason, timings."""
        return {
            "attempts": self.attempts, "successes": self.successes, "drops": self.drops, "looks": self.looks,
            "retrieved": list(self.retrieved), "remaining": list(self.remaining),
            "knocked_off": list(self.knocked_off),
            "never_detected": list(self.never_detected),
            "false_detections": [{"name": n, "look": k} for n, k in self.false_detections],
            "nothing_to_do": self.nothing_to_do, "stop_reason": self.stop_reason,
            "timings_s": {k: round(v, 4) for k, v in self.timings_s.items()},
            "sim_time_s": round(self.sim_time_s, 4), "wall_s": round(self.wall_s, 4),
            "realtime_factor": round(self.sim_time_s / self.wall_s, 4) if self.wall_s > 0 else None,
            "picks": [{
                "object": p.object_name, "success": p.success,
                "attempt": None if p.attempt is None else {
                    "grasp_id": p.attempt.grasp_id, "success": p.attempt.success, "reason": p.attempt.reason,
                    "message": p.attempt.message, "pull_in": p.attempt.pull_in,
                    "slip_m": None if not math.isfinite(p.attempt.slip_m) else round(p.attempt.slip_m, 5),
                    "detection_position_error_m": round(p.attempt.position_error_m, 5)},
                "rejected": [{"grasp_id": r.grasp_id, "rank": r.rank, "reason": r.reason, "message": r.message}
                             for r in p.rejected],
                "timings_s": {k: round(v, 4) for k, v in p.timings_s.items()},
                "sim_time_s": round(p.sim_time_s, 4), "wall_s": round(p.wall_s, 4)} for p in self.picks],
        }


def _random_unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def perturb_pose(T_world_gripper: np.ndarray, *, distance_m: float, angle_rad: float,
                 rng: np.random.Generator) -> np.ndarray:
    """(4, 4) ``T_world_gripper`` moved by exactly ``distance_m`` and turned by exactly ``angle_rad``
    about random directions of the gripper frame."""
    if distance_m == 0 and angle_rad == 0:
        return np.asarray(T_world_gripper, dtype=np.float64)
    offset = distance_m * _random_unit(rng)
    turn = angle_rad * _random_unit(rng)
    return np.asarray(T_world_gripper, dtype=np.float64) @ from_rotvec(turn, offset)


def snap_pose(T: np.ndarray, *, grid: float = POSE_GRID) -> np.ndarray:
    """(4, 4) the rigid transform ``T`` with every rotation-matrix element and translation component
    rounded to ``grid`` (see :data:`POSE_GRID`), the rotation made orthonormal again (Gram-Schmidt on its
    x and y columns, z their cross product): poses that differ only in their last bits come out
    identical. The matrix elements are snapped, not a rotation vector or angle, because the angle's
    arccos turns 1e-16 into 1e-8 near 0 and pi."""
    T = np.asarray(T, dtype=np.float64)
    R = np.round(T[:3, :3] / grid) * grid
    x = R[:, 0] / np.linalg.norm(R[:, 0])
    y = R[:, 1] - (x @ R[:, 1]) * x
    y /= np.linalg.norm(y)
    return make_transform(np.column_stack([x, y, np.cross(x, y)]), np.round(T[:3, 3] / grid) * grid)


@dataclass(frozen=True, eq=False)
class LookPose:
    """The wrist camera's look pose chosen by :func:`choose_look_pose`.

    Attributes:
        T_world_camera: (4, 4) the camera pose.
        eye_m / target_m: (3,) its eye and the point it looks at, world frame.
        step_back_m: how far the eye was moved back from the configured nearest look pose.
        nearest_depth_m: the smallest depth (camera z) of the volume the objects can occupy, where it is in
            view (inf: none of it is in view).
        min_depth_m: what it had to reach (the sensor's minimum range plus the margin).
    """

    T_world_camera: np.ndarray
    eye_m: np.ndarray
    target_m: np.ndarray
    step_back_m: float
    nearest_depth_m: float
    min_depth_m: float


#: Sampling step of the volume the objects can occupy (for the look pose's nearest depth), m.
LOOK_VOLUME_STEP_M = 0.01


def choose_look_pose(eye_m: np.ndarray, target_m: np.ndarray, *, camera, volume_min_m: np.ndarray,
                     volume_max_m: np.ndarray, min_depth_m: float, step_m: float, max_step_back_m: float) -> LookPose:
    """The first eye on the ray from ``target_m`` through ``eye_m`` (world frame), ``step_m`` apart from
    ``eye_m`` backwards, from which the part of the box ``volume_min_m``..``volume_max_m`` (where objects can
    be: the placement region widened by the largest footprint, up to the tallest object) that projects into
    ``camera``'s image is at least ``min_depth_m`` deep everywhere.

    Raises PickError when ``max_step_back_m`` is not enough (naming the depth reached).
    """
    eye0, target = np.asarray(eye_m, dtype=np.float64), np.asarray(target_m, dtype=np.float64)
    lo, hi = np.asarray(volume_min_m, dtype=np.float64), np.asarray(volume_max_m, dtype=np.float64)
    axes = [np.linspace(lo[k], hi[k], max(2, int(math.ceil((hi[k] - lo[k]) / LOOK_VOLUME_STEP_M)) + 1))
            for k in range(3)]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    back = (eye0 - target) / np.linalg.norm(eye0 - target)
    nearest = math.inf
    for k in range(int(math.floor(max_step_back_m / step_m + 1e-9)) + 1):
        eye = eye0 + k * step_m * back
        T_world_camera = look_at(eye, target)
        p = (points - T_world_camera[:3, 3]) @ T_world_camera[:3, :3]  # camera frame
        z = p[:, 2]
        ahead = z > 1e-6
        u = camera.fx * p[ahead, 0] / z[ahead] + camera.cx
        v = camera.fy * p[ahead, 1] / z[ahead] + camera.cy
        seen = (u >= -0.5) & (u <= camera.width - 0.5) & (v >= -0.5) & (v <= camera.height - 0.5)
        # a point behind the camera is nearer than any range: the eye is inside the volume
        nearest = float(z[ahead][seen].min()) if seen.any() else math.inf
        if ahead.all() and nearest >= min_depth_m:
            return LookPose(T_world_camera, eye, target, k * step_m, nearest, min_depth_m)
    raise PickError(f"no look pose within {max_step_back_m:g} m behind the camera at {eye0.round(3).tolist()} m "
                    f"keeps the objects' volume {lo.round(3).tolist()}..{hi.round(3).tolist()} m at least "
                    f"{min_depth_m:.2f} m deep (reached {nearest:.2f} m); raise PickConfig.look_eye_m or "
                    "look_max_step_back_m")


def _objects_extent(meshes) -> tuple[float, float]:
    """(tallest height as stored, largest footprint radius about the xy bounding-box centre) of ``meshes``, m."""
    height, radius = 0.0, 0.0
    for mesh in meshes:
        lo, hi = mesh.bounds()
        height = max(height, float(hi[2] - lo[2]))
        centre = 0.5 * (lo[:2] + hi[:2])
        radius = max(radius, float(np.linalg.norm(mesh.vertices[:, :2] - centre, axis=1).max()))
    return height, radius


class PickSession:
    """The pipeline on one cell (see the module docstring).

    Args:
        cell: the cell with its objects on the table.
        objects: {name: ObjectData} of the database objects recognition may report.
        library: the recognition ModelLibrary of those objects (None: no models, every look finds nothing).
        config: pick settings.
        rng: randomness (IK restarts, planner seeds, pose noise, sensor noise).
        recorder: rerun sink (``sim_time`` timeline).
    """

    def __init__(self, cell: Cell, objects: dict[str, ObjectData], library, *, config: PickConfig = PickConfig(),
                 rng: np.random.Generator, recorder: Recorder = NullRecorder()):
        self.cell, self.objects, self.library, self.config, self.rng = cell, objects, library, config, rng
        self.recorder = recorder
        self.world, self.arm, self.gripper, self.controller = cell.world, cell.arm, cell.gripper, cell.controller
        self.timings = {stage: 0.0 for stage in STAGES}
        self.robot_logger = RobotLogger(recorder, self.arm)
        # rerun: the detected pose last logged at world/objects/<name> (grasps are logged in its frame)
        self._logged_T_world_object: dict[str, np.ndarray] = {}
        self.placed: list[str] = []
        #: {object name: grasp ids whose execution failed}: not tried again on that object
        self.failed_grasps: dict[str, set[int]] = {}
        self._log_every = self.world.steps_for(0.1)
        self._plan_seed = int(rng.integers(0, 2**31 - 1))
        top = self.world.table_top_z_m
        self.look_pose = self._choose_look_pose()
        eye, target = self.look_pose.eye_m, self.look_pose.target_m
        if self.look_pose.step_back_m > 0:
            log.info("look pose: camera stepped back %.2f m to %s m (nearest object depth %.2f m >= %.2f m)",
                     self.look_pose.step_back_m, eye.round(3).tolist(), self.look_pose.nearest_depth_m,
                     self.look_pose.min_depth_m)
        self.T_look = self.look_pose.T_world_camera @ invert(cell.config.camera.camera_pose())
        ik = solve_ik(self.arm, self.T_look, rng=rng, config=config.ik)
        if not ik.success:
            raise PickError(f"the look pose (camera at {eye.round(3).tolist()} m looking at "
                            f"{target.round(3).tolist()} m, {self.look_pose.step_back_m:.2f} m behind the configured "
                            f"one for the objects' heights) is not reachable: {ik.message}; move the arm base "
                            "(CellConfig.base_xy_m) or the look pose (PickConfig.look_eye_m)")
        self.q_look = ik.q
        self.arm.set_joints(self.q_look)
        self.controller.hold(self.q_look)
        bx, by = cell.config.bin_xy_m
        R_down = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # approach (+y) = world -z
        self.T_bin = make_transform(R_down, [bx, by, top + cell.config.bin_height_m])
        ik = solve_ik(self.arm, self.T_bin, rng=rng, config=config.ik, q_seed=self.q_look)
        if not ik.success:
            raise PickError(f"the bin drop pose above {cell.config.bin_xy_m} m is not reachable: {ik.message}; "
                            "move CellConfig.bin_xy_m")
        self.q_bin = ik.q

    def _choose_look_pose(self) -> LookPose:
        """The configured look pose stepped back for the database objects the session knows (the models'
        meshes: tallest height as stored, widest footprint) anywhere in the placement region."""
        from ..datasets.synth.sensor import SensorConfig
        from .camera import WristCamera

        c, cell = self.config, self.cell
        top = self.world.table_top_z_m
        meshes = [] if self.library is None else [model.mesh for model in self.library.objects]
        height, radius = _objects_extent(meshes)
        sensor = cell.config.camera.sensor or SensorConfig()
        min_depth = (sensor.min_range_m if sensor.enabled else 0.0) + c.look_depth_margin_m
        (x0, x1), (y0, y1) = cell.config.region_x_m, cell.config.region_y_m
        camera = WristCamera(self.world, self.gripper, config=replace(cell.config.camera, show_gripper=False)).camera
        return choose_look_pose(np.array(c.look_eye_m) + [0.0, 0.0, top], np.array(c.look_target_m) + [0.0, 0.0, top],
                                camera=camera, volume_min_m=np.array([x0 - radius, y0 - radius, top]),
                                volume_max_m=np.array([x1 + radius, y1 + radius, top + height]),
                                min_depth_m=min_depth, step_m=c.look_step_m, max_step_back_m=c.look_max_step_back_m)

    # -- simulation helpers ------------------------------------------------------------------------
    def _step(self, n: int) -> None:
        for _ in range(n):
            self.world.step()
            if self.world.steps % self._log_every == 0:
                self._log_state()

    def _log_state(self) -> None:
        rec = self.recorder
        if not rec.enabled:
            return
        rec.set_sim_time(self.world.sim_time_s)
        self.robot_logger.log()
        g = self.gripper
        rec.scalar("plots/gripper/alpha_rad", g.alpha_rad)
        plus, minus = g.distal_rad
        rec.scalar("plots/gripper/distal_plus_rad", plus)
        rec.scalar("plots/gripper/distal_minus_rad", minus)
        rec.scalar("plots/gripper/closing_torque_nm", g.motor_torque_nm)
        for k, (travel, force) in enumerate(zip(g.belt_travel_m, g.belt_forces_n())):
            rec.scalar(f"plots/belts/{k}/travel_m", float(travel))
            rec.scalar(f"plots/belts/{k}/force_n", float(force))
        for name, obj in self.cell.objects.items():
            if name not in self.placed:
                rec.transform(f"sim/objects/{name}", obj.pose())

    def _follow(self, path: np.ndarray, *, line: bool = False, max_speed_mps: float | None = None) -> None:
        """Execute a joint path: a planned one stopping at its waypoints (time_path), or with ``line`` a
        :func:`linear_move` path as one smooth motion (time_line) at most ``max_speed_mps`` along it."""
        t0 = time.perf_counter()
        arm_cfg = self.arm.config
        limits = {"joint_velocity_rad_s": arm_cfg.joint_velocity_rad_s,
                  "joint_acceleration_rad_s2": arm_cfg.joint_acceleration_rad_s2, "time_step_s": self.world.time_step_s}
        if line:
            length = np.linalg.norm(fk_gripper(arm_cfg, path[-1])[:3, 3] - fk_gripper(arm_cfg, path[0])[:3, 3])
            times, q = time_line(path, length_m=float(length), max_speed_mps=max_speed_mps, **limits)
        else:
            times, q = time_path(path, **limits)
        self.controller.follow(times, q)
        while not self.controller.done:
            self._step(1)
        self._step(self.world.steps_for(0.1))  # settle on the last point
        self.timings["execution"] += time.perf_counter() - t0

    def _drive_opening(self, alpha_rad: float) -> None:
        """Open (or close freely) the fingers to ``alpha_rad`` with the closing motor, then hold."""
        g = self.gripper
        speed = g.config.closing_speed_radps
        direction = 1.0 if alpha_rad > g.alpha_rad else -1.0
        start = self.world.sim_time_s
        check = self.world.steps_for(0.01)
        g.set_belts(BeltMode.HOLD)
        g.set_closing(g.config.contact_torque_nm, speed_radps=direction * speed)
        while (alpha_rad - g.alpha_rad) * direction > OPENING_TOLERANCE_RAD and \
                self.world.sim_time_s - start < MAX_OPEN_S:
            self._step(check)
        g.hold_opening()

    @contextmanager
    def _fingers_at(self, alpha_rad: float) -> Iterator[None]:
        """Teleport the fingers to ``alpha_rad`` (distal extended) for collision checks, restored on exit
        (the world is not stepped meanwhile, so the simulation never sees it)."""
        b, body = self.world.bullet, self.arm.body
        joints = [*self.gripper.proximal_joints, *self.gripper.distal_joints, *self.gripper.belt_joints]
        saved = [b.getJointState(body, j)[:2] for j in joints]
        try:
            for j in self.gripper.proximal_joints:
                b.resetJointState(body, j, alpha_rad, 0.0)
            for j in self.gripper.distal_joints:
                b.resetJointState(body, j, 0.0, 0.0)
            yield
        finally:
            for j, (q, dq) in zip(joints, saved):
                b.resetJointState(body, j, q, dq)

    def _bodies(self, *, without: Sequence[int] = ()) -> list[int]:
        on_table = [o.body_id for n, o in self.cell.objects.items() if n not in self.placed]
        return [self.cell.table_id] + [b for b in on_table if b not in without]

    def _checker(self, **kwargs) -> CollisionChecker:
        return CollisionChecker(self.arm, config=self.config.collision, **kwargs)

    def _current_R(self) -> np.ndarray:
        return self.arm.T_world_base[:3, :3] @ fk_gripper(self.arm.config, self.arm.joint_positions())[:3, :3]

    def _plan_seed_next(self) -> int:
        self._plan_seed = (self._plan_seed * 1103515245 + 12345) % (2**31 - 1)
        return self._plan_seed

    def _measured_q(self) -> np.ndarray:
        """The arm's joint state clipped into its joint limits: pybullet's limits are soft, and an arm
        pushed against a stop (a grasp blocked on the table) sits a little beyond it, which plan_motion
        refuses (it stopped a 20-table evaluation: joint 4 at -2.0944 rad, its -120 deg stop)."""
        return np.clip(self.arm.joint_positions(), self.arm.config.lower, self.arm.config.upper)

    def _plan_and_follow(self, checker: CollisionChecker, q_goal: np.ndarray):
        t0 = time.perf_counter()
        plan = plan_motion(checker, self._measured_q(), q_goal, seed=self._plan_seed_next(),
                           config=self.config.motion)
        self.timings["planning"] += time.perf_counter() - t0
        if plan.success:
            self._follow(plan.path)
        return plan

    # -- perception ------------------------------------------------------------------------------
    def look(self) -> LookResult:
        """Go to the look pose, capture, recognise."""
        from ..camera import RGBDFrame
        from ..recognition import RecognitionConfig

        if np.abs(self.arm.joint_positions() - self.q_look).max() > 1e-3:
            plan = self._plan_and_follow(self._checker(obstacles=self._bodies()), self.q_look)
            if not plan.success:  # e.g. the arm ended next to an object: rise straight up first
                log.warning("no path back to the look pose (%s); moving there directly", plan.message)
                self._follow(np.array([self.arm.joint_positions(), self.q_look]))
        self._step(self.world.steps_for(self.config.settle_s))
        t0 = time.perf_counter()
        on_table = [n for n in self.cell.objects if n not in self.placed]
        frame = self.cell.camera(on_table).capture(rng=self.rng)
        rgbd = RGBDFrame(frame.color, frame.depth_m, frame.camera, T_world_camera=frame.T_world_camera)
        config = self.config.recognition if self.config.recognition is not None else RecognitionConfig()
        # an empty request (nothing on the table to know) has no models to match: nothing is found
        detections = self._recognize(rgbd, config) if self.library is not None else ()
        wall = time.perf_counter() - t0
        self.timings["perception"] += wall
        if self.recorder.enabled:
            rec = self.recorder
            rec.set_sim_time(self.world.sim_time_s)
            rec.camera("world/wrist_camera", frame.camera, frame.T_world_camera, color=frame.color,
                       depth_m=frame.depth_m)
            for d in detections:
                model = next(o for o in self.library.objects if o.name == d.name)
                path = rec.log_object(d.name, T_world_object=frame.T_world_camera @ d.T_camera_object, mesh=model.mesh)
                rec.text(f"{path}/score", f"{d.score:.3f}")
        log.info("look: %s", ", ".join(f"{d.name} ({d.score:.2f})" for d in detections) or "nothing")
        return LookResult(tuple(detections), frame.T_world_camera, frame, wall)

    def _recognize(self, rgbd, config) -> tuple:
        from ..recognition import recognize

        return recognize(rgbd, self.library, config=config).detections

    def match_body(self, name: str, T_world_object: np.ndarray) -> tuple[str | None, float]:
        """The simulated object a detection is (for the simulated sensors and the report): the named object
        when it is on the table within :data:`BODY_MATCH_M` of the detected origin, else None."""
        obj = self.cell.objects.get(name)
        if obj is None or name in self.placed:
            return None, math.inf
        error = float(np.linalg.norm(obj.pose()[:3, 3] - T_world_object[:3, 3]))
        return (name if error <= BODY_MATCH_M else None), error

    # -- ranking ---------------------------------------------------------------------------------
    def rank(self, name: str, T_world_object: np.ndarray) -> list[Candidate]:
        """The object's stored grasps in the detected pose, twins folded, ranked by the paper's score
        (within the groups ``PickConfig.verified_grasps`` makes of the stored simulated outcomes)."""
        t0 = time.perf_counter()
        data = self.objects[name]
        R_current = self._current_R()
        targets = T_world_object[None] @ data.T_object_gripper
        chosen, twin = [], []
        for T in targets:
            first = grasp_twins(T, R_current)[0]
            chosen.append(first)
            twin.append(not np.array_equal(first, T))
        chosen = np.array(chosen)
        scores = ranking_scores(data.energy, chosen, R_current)
        c = self.config
        order = execution_order(scores, data.verified, verified_grasps=c.verified_grasps)
        # the candidates whose grasp and pre-grasp the arm can span first (the IK's ~1 us reach test): the
        # symmetry-turned copies put many out of reach, which a cut at max_candidates would otherwise keep
        T_grasp = chosen[order]
        T_pre = T_grasp @ make_transform(None, [0.0, -c.pregrasp_distance_m, 0.0])
        spanned = np.all([in_reach_shell(self.arm.config, wrist_reach_m(self.arm, T), slack_m=c.ik.reach_slack_m)
                          for T in (T_grasp, T_pre)], axis=0)
        order = np.concatenate([order[spanned], order[~spanned]])[: c.max_candidates]
        alpha_open = self.arm.config.gripper.alpha_min_rad
        candidates = [Candidate(int(i), int(data.grasp_ids[i]),
                                perturb_pose(chosen[i], distance_m=c.pose_noise_m, angle_rad=c.pose_noise_rad,
                                             rng=self.rng),
                                float(data.alpha_rad[i]), float(scores[i]), twin[i],
                                max(alpha_open, float(data.alpha_rad[i]) - c.approach_opening_margin_rad))
                      for i in order]
        self.timings["ranking"] += time.perf_counter() - t0
        if self.recorder.enabled and candidates:
            rec = self.recorder
            rec.set_sim_time(self.world.sim_time_s)
            # the candidates hang under the pose they were ranked in, in its frame
            rec.log_object(name, T_world_object=T_world_object)
            self._logged_T_world_object[name] = T_world_object
            rec.log_grasps(name, invert(T_world_object)[None] @ np.array([cand.T_world_gripper for cand in candidates]),
                           group="candidates", length_m=0.05, color=(200, 200, 0))
        return candidates

    # -- feasibility -----------------------------------------------------------------------------
    def feasible(self, name: str, body: int | None, candidate: Candidate, rank: int):
        """(plan to the pre-grasp, approach path) or a Rejection."""
        c = self.config
        q_now = self._measured_q()
        T_pre = candidate.T_world_gripper @ make_transform(None, [0.0, -c.pregrasp_distance_m, 0.0])
        touch = [self.cell.table_id] + ([body] if body is not None else [])

        def reject(reason: str, message: str) -> Rejection:
            log.info("%s grasp %d (rank %d) rejected: %s: %s", name, candidate.grasp_id, rank, reason, message)
            return Rejection(name, candidate.grasp_id, rank, reason, message)

        with self._fingers_at(candidate.approach_alpha_rad):
            grasp_checker = self._checker(obstacles=self._bodies(), gripper_may_touch=touch)
            free_checker = self._checker(obstacles=self._bodies())
            arm_checker = self._checker()  # the arm alone: can it lift from there at all
            collision_free = 0

            def goal_valid(q: np.ndarray) -> bool:
                # a grasp reached with joints at their limits cannot be lifted out of (in 20 tables 15 keg
                # lifts lost their line from grasps with two joints within 3 deg of their limits): such a
                # solution is refused here and the next IK seed tried
                nonlocal collision_free
                if not grasp_checker.is_valid(q):
                    return False
                collision_free += 1
                return self._lift(arm_checker, q).success

            t0 = time.perf_counter()
            with grasp_checker.preserved_state():
                ik = solve_ik(self.arm, candidate.T_world_gripper, rng=self.rng, config=c.ik, q_seed=q_now,
                              is_valid=goal_valid)
            if not ik.success:
                self.timings["ik"] += time.perf_counter() - t0
                if ik.reason == "invalid" and collision_free:
                    return reject("lift_unreachable", f"{collision_free} collision-free joint solution(s), from none "
                                                      f"of which the arm can lift {c.lift_m:g} m on a line")
                reason = "goal_in_collision" if ik.reason == "invalid" else "no_ik"
                return reject(reason, ik.message)
            with free_checker.preserved_state():
                ik_pre = solve_ik(self.arm, T_pre, rng=self.rng, config=c.ik, q_seed=ik.q,
                                  is_valid=free_checker.is_valid)
                if not ik_pre.success and ik_pre.reason == "invalid" and c.pregrasp_rise_m > 0:
                    # a side grasp low on an object leaves the palm within the planning margin of the table
                    # at its pre-grasp: come from a little higher, down to the grasp on a slant
                    T_pre = T_pre.copy()
                    T_pre[2, 3] += c.pregrasp_rise_m
                    ik_pre = solve_ik(self.arm, T_pre, rng=self.rng, config=c.ik, q_seed=ik.q,
                                      is_valid=free_checker.is_valid)
            self.timings["ik"] += time.perf_counter() - t0
            if not ik_pre.success:
                reason = "pregrasp_in_collision" if ik_pre.reason == "invalid" else "pregrasp_no_ik"
                return reject(reason, "pre-grasp pose: " + ik_pre.message)
            t0 = time.perf_counter()
            approach = linear_move(grasp_checker, ik_pre.q, candidate.T_world_gripper, step_m=c.linear_step_m,
                                   ik=c.ik)
            if not approach.success:
                self.timings["planning"] += time.perf_counter() - t0
                return reject("approach_blocked", "approach: " + approach.message)
            if not self._lift(arm_checker, approach.path[-1]).success:
                self.timings["planning"] += time.perf_counter() - t0
                return reject("lift_unreachable", f"the approach ends in joints from which the arm cannot lift "
                                                  f"{c.lift_m:g} m on a line")
            plan = plan_motion(free_checker, q_now, ik_pre.q, seed=self._plan_seed_next(), config=c.motion)
            self.timings["planning"] += time.perf_counter() - t0
            if not plan.success:
                reason = plan.reason if plan.reason in REASONS else "no_path"
                return reject(reason, "path to the pre-grasp: " + plan.message)
        return plan, approach

    # -- execution -------------------------------------------------------------------------------
    def _release(self) -> None:
        self._drive_opening(self.arm.config.gripper.alpha_min_rad)

    def _retreat(self) -> None:
        """After a failed grasp: open, and rise straight back (or as far as possible)."""
        self._release()
        T_now = self.arm.T_world_base @ fk_gripper(self.arm.config, self.arm.joint_positions())
        T_up = T_now.copy()
        T_up[2, 3] += self.config.pregrasp_distance_m
        move = linear_move(self._checker(obstacles=[self.cell.table_id]), self.arm.joint_positions(), T_up,
                           step_m=self.config.linear_step_m, ik=self.config.ik)
        if move.success:
            self._follow(move.path, line=True)

    def execute(self, name: str, body_name: str | None, candidate: Candidate, plan, approach,
                position_error_m: float) -> Attempt:
        """Run a feasible candidate: path, approach, grasp, lift, hold, verify, bin."""
        c = self.config
        obj = self.cell.objects[body_name] if body_name is not None else None
        body = None if obj is None else obj.body_id

        def attempt(success, reason, message, pull=None, slip=math.nan):
            log.info("%s grasp %d: %s", name, candidate.grasp_id, message)
            return Attempt(name, candidate.grasp_id, success, reason, message, pull, slip, position_error_m)

        self._drive_opening(candidate.approach_alpha_rad)
        self._follow(plan.path)
        self._follow(approach.path, line=True)
        if self.recorder.enabled:
            self.recorder.set_sim_time(self.world.sim_time_s)
            T_world_object = self._logged_T_world_object.get(name, np.eye(4))
            self.recorder.log_grasps(name, invert(T_world_object) @ candidate.T_world_gripper, group="chosen",
                                     length_m=0.08, color=(0, 220, 0))
        t0 = time.perf_counter()
        g = self.gripper
        grasped = g.grasp(object_body=body, pull_in=c.pull_in, max_close_s=c.max_close_s,
                          pull_in_timeout_s=c.pull_in_timeout_s)
        closed = grasped.close
        self.timings["execution"] += time.perf_counter() - t0
        self._log_state()
        pull = None if grasped.pull_in is None else grasped.pull_in.stop_reason
        if not closed.contact:
            self._retreat()
            why = "fingers fully closed" if closed.fully_closed else "no stall at the current threshold"
            return attempt(False, "closed_on_nothing", f"closed on nothing ({why})")
        if obj is None or g.contacts_with(body).points == 0:
            self._retreat()
            return attempt(False, "no_contact", "the fingers stalled without touching the object", pull)
        T_gripper_object = invert(g.T_world_gripper()) @ obj.pose()
        others = self._bodies(without=[body])
        # the straight lift may graze a neighbour the object stands (or was pushed) next to, and the closed
        # fingers may rest on the table it rises from (9 of 24 refused lifts in 20 tables started touching it)
        # or on a neighbour they wrapped against (they slide up along it); the carry may not
        lift_checker = self._checker(obstacles=others, attached=[body], attached_may_touch=others,
                                     gripper_may_touch=[self.cell.table_id, *others])
        t0 = time.perf_counter()
        lift = self._lift(lift_checker)
        self.timings["planning"] += time.perf_counter() - t0
        if not lift.success:
            self._retreat()
            return attempt(False, "lift_blocked", "lift: " + lift.message, pull)
        self._follow(lift.path, line=True, max_speed_mps=c.lift_speed_mps)
        t0 = time.perf_counter()
        self._step(self.world.steps_for(c.hold_s))
        self.timings["execution"] += time.perf_counter() - t0

        def slip() -> float:
            T = invert(T_gripper_object) @ (invert(g.T_world_gripper()) @ obj.pose())
            return float(np.linalg.norm(T_gripper_object[:3, :3] @ T[:3, 3]))

        clearance = float(self.world.bullet.getAABB(body)[0][2] - self.world.table_top_z_m)
        slip_m = slip()
        if g.contacts_with(body).points == 0 or clearance < c.min_clearance_m:
            self._retreat()
            return attempt(False, "dropped", f"dropped during lift/hold ({clearance * 1e3:.0f} mm above the table)",
                           pull, slip_m)
        if slip_m > c.max_slip_m:
            self._retreat()
            return attempt(False, "slipped", f"slipped {slip_m * 1e3:.0f} mm in the fingers during lift/hold",
                           pull, slip_m)
        carry_checker = self._checker(obstacles=others, attached=[body])
        plan = self._carry(carry_checker)
        if not plan.success:
            self._release()
            return attempt(False, "no_bin_path", "no path to the bin area with the object: " + plan.message,
                           pull, slip_m)
        held = g.contacts_with(body).points > 0
        self._release()
        self._step(self.world.steps_for(c.release_s))
        z = float(obj.pose()[2, 3])
        if not held or z > self.world.table_top_z_m - PLACED_BELOW_TABLE_M:
            landed = "on the table" if z > self.world.table_top_z_m - PLACED_BELOW_TABLE_M else "off the table"
            return attempt(False, "dropped", f"lost on the way to the bin area (landed {landed})", pull, slip_m)
        self._park(body_name)
        return attempt(True, None, f"placed in the bin area (slip {slip_m * 1e3:.1f} mm"
                                   + (f", pull-in stopped: {pull})" if pull else ")"), pull, slip_m)

    def _lift(self, checker: CollisionChecker, q: np.ndarray | None = None):
        """The lift's LinearMove from ``q`` (default: the arm's joints): ``lift_m`` straight up, else up and
        drawn in towards the arm's base along the first of ``lift_tilts_deg`` that keeps its line (the failed
        vertical one if none does)."""
        c = self.config
        q = self.arm.joint_positions() if q is None else np.asarray(q, dtype=np.float64)
        T_now = self.arm.T_world_base @ fk_gripper(self.arm.config, q)
        inward = self.arm.T_world_base[:2, 3] - T_now[:2, 3]
        inward = inward / max(float(np.linalg.norm(inward)), 1e-9)
        first = None
        for tilt_deg in (0.0,) + tuple(c.lift_tilts_deg):
            T_up = T_now.copy()
            T_up[2, 3] += c.lift_m
            T_up[:2, 3] += c.lift_m * math.tan(math.radians(tilt_deg)) * inward
            lift = linear_move(checker, q, T_up, step_m=c.linear_step_m, ik=self._lift_ik())
            if lift.success:
                if tilt_deg:
                    log.debug("lift tilted %.0f deg towards the base (the vertical one: %s)", tilt_deg, first.message)
                return lift
            first = first or lift
        return first

    def _lift_ik(self) -> IKConfig:
        """IK tolerances of the straight lift and rise with an object held: the line may bend by
        ``lift_tolerance_m`` (a grasp's 1 mm is for placing the fingers; of the lifts refused in 20
        tables 12 had lost the line, 11 of them by 1.2-5.9 mm, near the arm's reach)."""
        ik = self.config.ik
        return replace(ik, position_tolerance_m=max(ik.position_tolerance_m, self.config.lift_tolerance_m))

    def _carry(self, checker: CollisionChecker):
        """Carry the held object beside the table without turning it against gravity: rise straight up
        to the drop height, then swing the base joint (a vertical axis: the gripper keeps its tilt) to the
        first bearing, from the bin's onwards, whose drop point at the gripper's distance from the base
        lies ``drop_margin_m`` beyond the table's edge. Else a motion plan to the top-down drop pose.

        The top-down drop pose alone turned side pinches so that the object hung from the fingertips
        along the approach axis, the direction a splayed pinch holds worst: in 20 seeded tables 5 of 21
        lifted objects fell on the way.
        """
        t0 = time.perf_counter()
        rise, q_drop, why = self._swing_carry_path(checker)
        self.timings["planning"] += time.perf_counter() - t0
        if q_drop is None:
            log.info("carry by a planned path to the top-down drop pose: %s", why)
            return self._plan_and_follow(checker, self.q_bin)
        self._follow(rise.path, line=True, max_speed_mps=self.config.lift_speed_mps)
        self._follow(np.array([rise.path[-1], q_drop]))  # the base joint's swing
        return rise

    def _swing_carry_path(self, checker: CollisionChecker):
        """(the rise's LinearMove, the joints at the swing's end, None) of :meth:`_carry`, or (None, None, why
        not)."""
        c = self.config
        q = self._measured_q()
        T_now = self.arm.T_world_base @ fk_gripper(self.arm.config, q)
        T_up = T_now.copy()
        T_up[2, 3] = max(T_now[2, 3], self.T_bin[2, 3])
        rise = linear_move(checker, q, T_up, step_m=c.linear_step_m, ik=self._lift_ik())
        if not rise.success:
            return None, None, f"no straight rise to the drop height ({rise.message})"
        q_up = rise.path[-1]
        swing = self._drop_swing(q_up)
        if swing is None:
            return None, None, "no bearing of the base joint puts the drop point beside the table"
        low, high = self.arm.config.joint_lower_rad[0], self.arm.config.joint_upper_rad[0]
        # the shorter way round, else the longer one where the joint limits allow only that
        turns = [q_up[0] + swing, q_up[0] + swing - math.copysign(2.0 * math.pi, swing)]
        reachable = [q1 for q1 in turns if low <= q1 <= high]
        if not reachable:
            return None, None, "the base joint cannot swing that far"
        q_drop = q_up.copy()
        q_drop[0] = reachable[0]
        with checker.preserved_state():
            hit = checker.first_collision_on_path(np.array([q_up, q_drop]), max_step_rad=c.motion.recheck_step_rad)
        if hit is not None:
            return None, None, f"the swing hits: {hit[1].link} / {hit[1].other}"
        return rise, q_drop, None

    def _drop_swing(self, q: np.ndarray) -> float | None:
        """The base-joint rotation (rad) from ``q`` to the first bearing (from the bin's, away from the
        table in steps) whose drop point lies ``drop_margin_m`` beyond the table's edge, or None."""
        T = self.arm.T_world_base @ fk_gripper(self.arm.config, q)
        base = self.arm.T_world_base[:3, 3]
        offset = T[:2, 3] - base[:2]
        radius = float(np.hypot(*offset))
        bearing = math.atan2(offset[1], offset[0])
        bin_offset = self.T_bin[:2, 3] - base[:2]
        first = math.atan2(bin_offset[1], bin_offset[0])
        # step on in the direction the shorter turn from the gripper to the bin takes
        away = 1.0 if math.sin(first - bearing) >= 0.0 else -1.0
        half_x, half_y = 0.5 * self.world.config.table_size_m[0], 0.5 * self.world.config.table_size_m[1]
        margin = self.config.drop_margin_m
        for k in range(DROP_BEARING_STEPS):
            target = first + away * k * DROP_BEARING_STEP_RAD
            x, y = base[:2] + radius * np.array([math.cos(target), math.sin(target)])
            if abs(x) > half_x + margin or abs(y) > half_y + margin:
                return math.atan2(math.sin(target - bearing), math.cos(target - bearing))
        return None

    def _park(self, name: str) -> None:
        """Take a placed object out of the simulation (static, far below)."""
        obj = self.cell.objects[name]
        T = make_transform(None, [0.0, 0.0, PARK_Z_M - 2.0 * len(self.placed)])
        obj.set_pose(T)
        self.world.bullet.changeDynamics(obj.body_id, -1, mass=0.0)
        self.placed.append(name)

    def pick(self, name: str, T_world_object: np.ndarray, *, wall_start: float | None = None) -> PickResult:
        """Try the ranked grasps of the detected ``name`` at ``T_world_object`` until one is executed."""
        start = time.perf_counter() if wall_start is None else wall_start
        sim_start = self.world.sim_time_s
        timings0 = dict(self.timings)
        body_name, error = self.match_body(name, T_world_object)
        body = None if body_name is None else self.cell.objects[body_name].body_id
        rejected: list[Rejection] = []
        executed = None
        failed = self.failed_grasps.setdefault(name, set())
        for rank, candidate in enumerate(self.rank(name, T_world_object)):
            if candidate.grasp_id in failed:
                rejected.append(Rejection(name, candidate.grasp_id, rank, "failed_before",
                                          "executed on this object before and failed"))
                continue
            outcome = self.feasible(name, body, candidate, rank)
            if isinstance(outcome, Rejection):
                rejected.append(outcome)
                continue
            plan, approach = outcome
            executed = self.execute(name, body_name, candidate, plan, approach, error)
            if not executed.success:
                failed.add(candidate.grasp_id)
            break
        timings = {k: self.timings[k] - timings0[k] for k in STAGES}
        return PickResult(name, executed, tuple(rejected), timings, self.world.sim_time_s - sim_start,
                          time.perf_counter() - start)

    # -- the whole table -------------------------------------------------------------------------
    def clear(self, *, config: ClearConfig = ClearConfig(), only: str | None = None) -> ClearResult:
        """Look, pick the best-scored detection that has not failed too often, repeat until nothing is seen
        (``only``: pick just that object, once it is held or given up the run ends)."""
        wall0 = time.perf_counter()
        sim0 = self.world.sim_time_s
        picks: list[PickResult] = []
        failures: dict[str, int] = {}
        # object -> attempts executed on the table when it last had no feasible grasp: it is tried again
        # once an attempt elsewhere has changed the table (a neighbour taken away frees its grasps)
        blocked_at: dict[str, int] = {}
        detected: set[str] = set()
        false_detections = []
        looks = 0
        nothing_to_do = False
        stop = "max_looks"
        while looks < config.max_looks:
            t_look = time.perf_counter()
            sim_look = self.world.sim_time_s
            timings_look = dict(self.timings)
            seen = self.look()
            looks += 1
            choices = []
            for d in seen.detections:
                T_world_object = snap_pose(seen.T_world_camera @ d.T_camera_object)
                body_name, _ = self.match_body(d.name, T_world_object)
                if body_name is None:
                    false_detections.append((d.name, looks - 1))
                detected.add(d.name)
                if only is not None and d.name != only:
                    continue
                executed = sum(p.attempt is not None for p in picks)
                if may_pick(d.name, failures=failures, blocked_at=blocked_at, executed=executed,
                            max_attempts=config.max_attempts_per_object):
                    choices.append((d, T_world_object))
            if not seen.detections:
                nothing_to_do = looks == 1
                stop = "clear"
                break
            if not choices:
                stop = "clear" if only is not None and only in self.placed else "gave_up"
                break
            detection, T_world_object = choices[0]
            result = self.pick(detection.name, T_world_object, wall_start=t_look)
            # a pick's figures run from its look on (perception to release)
            result = replace(result, timings_s={k: self.timings[k] - timings_look[k] for k in STAGES},
                             sim_time_s=self.world.sim_time_s - sim_look)
            picks.append(result)
            if not result.success:
                failures[detection.name] = failures.get(detection.name, 0) + 1
                if result.attempt is None:  # nothing feasible from here until the table changes
                    blocked_at[detection.name] = sum(p.attempt is not None for p in picks)
            elif only is not None:
                stop = "clear"
                break
        attempts = [p.attempt for p in picks if p.attempt is not None]
        left = [n for n in self.cell.objects if n not in self.placed]
        floor = self.world.table_top_z_m - PLACED_BELOW_TABLE_M
        knocked_off = [n for n in left if self.cell.objects[n].pose()[2, 3] < floor]
        on_table = [n for n in left if n not in knocked_off]
        timings = dict(self.timings)
        return ClearResult(
            picks=tuple(picks), looks=looks, retrieved=tuple(self.placed), remaining=tuple(on_table),
            knocked_off=tuple(knocked_off),
            never_detected=tuple(n for n in on_table if n not in detected), false_detections=tuple(false_detections),
            attempts=len(attempts), successes=sum(a.success for a in attempts),
            drops=sum(a.reason in ("slipped", "dropped") for a in attempts), nothing_to_do=nothing_to_do,
            timings_s=timings, sim_time_s=self.world.sim_time_s - sim0, wall_s=time.perf_counter() - wall0,
            stop_reason=stop)


def may_pick(name: str, *, failures: dict[str, int], blocked_at: dict[str, int], executed: int,
             max_attempts: int) -> bool:
    """Whether :meth:`PickSession.clear` tries the detected ``name`` now: it has failed fewer than
    ``max_attempts`` picks, and if it last had no feasible grasp (``blocked_at[name]``: the attempts
    executed on the table then) an attempt has been executed since (``executed``), which may have freed it."""
    return failures.get(name, 0) < max_attempts and blocked_at.get(name) != executed


# ------------------------------------------------------------------------------ set-up from a database


def load_table_objects(db, names: Sequence[str]):
    """[TableObject] of database objects (the stored mesh, and the wrist camera's mesh and texture:
    :func:`velvet.execution.scene.camera_appearance`)."""
    from .scene import TableObject, camera_appearance

    out = []
    for name in names:
        record = db.get_object(name)  # unknown name -> DatabaseError listing the names
        camera_mesh, texture, appearance = camera_appearance(db, name, record)
        log.info("object %s: the wrist camera renders the %s", name, appearance)
        out.append(TableObject(name, record.mesh, texture, camera_mesh, appearance))
    return out


def open_session(db, names: Sequence[str], poses: Sequence[np.ndarray], *, config: PickConfig = PickConfig(),
                 cell_config=None, rng: np.random.Generator, recorder: Recorder = NullRecorder(),
                 gui: bool = False, table_objects=None) -> PickSession:
    """A cell with the database objects ``names`` at ``poses`` and a session on it (close ``session.cell``).

    Checks before anything is simulated: every object has grasps (of ``config.flavour``; else PickError
    saying ``velvet plan``; with ``verified_grasps="only"`` one verified to hold, else PickError saying
    ``velvet plan --verify``) and a feature model (else RecognitionError saying ``velvet train``). A mesh that
    cannot be simulated raises ObjectModelError naming the object.
    """
    from ..recognition import ModelLibrary, load_models
    from .scene import CellConfig, build_cell

    names = list(names)
    objects = {name: ObjectData.from_db(db, name, flavour=config.flavour, symmetry_turns=config.symmetry_turns)
               for name in names}
    if config.verified_grasps == "only":
        unverified = [name for name, data in objects.items() if not np.any(data.verified > 0)]
        if unverified:
            raise PickError(f"{db.path}: no grasp of {unverified} is verified to hold, and only verified grasps are "
                            f"to be used; verify them with `velvet plan --db {db.path} --object NAME --verify N` "
                            "(N: the best N per flavour are tested in simulation) or rank all grasps (prefer)")
    library = ModelLibrary.build(load_models(db, names)) if names else None
    table_objects = load_table_objects(db, names) if table_objects is None else table_objects
    cell = build_cell(cell_config or CellConfig(), gui=gui)
    try:
        for table_object, T in zip(table_objects, poses):
            cell.add(table_object, T)
        cell.world.step(cell.world.steps_for(0.2))  # the objects settle on the table
        return PickSession(cell, objects, library, config=config, rng=rng, recorder=recorder)
    except Exception:
        cell.close()
        raise

