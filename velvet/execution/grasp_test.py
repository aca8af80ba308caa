"""The grasp-outcome test: close the simulated Velvet Fingers at a stored grasp, lift, hold, shake.

:func:`grasp_outcome` builds a fresh :class:`~velvet.execution.world.SimWorld`, puts the object on
the table as stored (object frame z up, its lowest point on the table top: the planner's support
plane), lets it settle, places the free-floating gripper at T_world_gripper = T_world_object @
T_object_gripper (T_world_object the stored resting pose, see GraspOutcome.settle_m) opened to the stored alpha (refusing a start deeper than
``penetration_tolerance_m`` in the object or the table), then runs the gripper's grasp routine
(close under the contact threshold, optional pull-in, final squeeze), lifts 10 cm, holds 2 s and
shakes along world x, y and z. The object's motion relative to the gripper from the end of the
grasp routine to the end of the shake is its slip. Everything is deterministic for a seed (the seed
only draws the optional grasp-pose perturbation; the physics has no randomness).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from ..errors import ConfigError
from ..geometry import from_rotvec, invert, is_transform, rotation_angle
from ..grasping.gripper import VelvetFingersModel
from ..mesh import Mesh
from ..viz import NullRecorder, Recorder
from .config import GraspTestConfig
from .gripper_sim import CloseResult, ContactSummary, FloatingBase, PullInResult, SimulatedGripper, add_floating_gripper
from .objects import SimObject, add_object
from .world import SimLogger, SimWorld

__all__ = ["GraspOutcome", "grasp_outcome", "PHASES"]

log = logging.getLogger(__name__)

#: Phases of the test, in order.
PHASES = ("setup", "close", "lift", "hold", "shake")


@dataclass(frozen=True)
class GraspOutcome:
    """Result of one grasp test.

    Attributes:
        success: the object was held through lift, hold and shake (slip within the limits, lifted
            clear of the table, still touching the gripper).
        reason: why it failed (None on success), e.g. "closed on nothing", "dropped during shake".
        failed_phase: the phase of :data:`PHASES` where it failed (None on success).
        slip_m / slip_rad: object motion relative to the gripper, end of grasp -> end of test (m, rad).
        max_slip_m: largest relative translation seen during lift / hold / shake, m.
        close: the closing step's result (None if the test stopped at setup).
        pull_in: the pull-in's result (None without pull-in).
        alpha_rad: opening angle after the grasp routine (the stored alpha at setup).
        distal_rad: (plus, minus) distal angles after the grasp routine.
        contacts_grasp / contacts_end: gripper-object contacts after the grasp routine / at the end.
        start_clearance_m: smallest distance gripper-object / gripper-table at placement (negative:
            penetration).
        object_mass_kg: the simulated object's mass.
        settle_m / settle_rad: how far the object moved settling on the table before the gripper
            was placed (relative to its stored resting pose, which the gripper is placed from).
        phase_times_s: simulated duration of each phase that ran.
        sim_time_s / wall_time_s: simulated and wall-clock time of the whole test (world set-up incl.).
        seed: the seed used.
    """

    success: bool
    reason: str | None
    failed_phase: str | None
    slip_m: float
    slip_rad: float
    max_slip_m: float
    close: CloseResult | None
    pull_in: PullInResult | None
    alpha_rad: float
    distal_rad: tuple[float, float]
    contacts_grasp: ContactSummary | None
    contacts_end: ContactSummary | None
    start_clearance_m: float
    object_mass_kg: float
    settle_m: float = 0.0
    settle_rad: float = 0.0
    phase_times_s: dict = field(default_factory=dict)
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    seed: int | None = None

    @property
    def realtime_factor(self) -> float:
        """Simulated seconds per wall-clock second."""
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else math.inf

    def to_dict(self) -> dict:
        """JSON-ready form (for ``db.set_grasp_outcomes``)."""
        out = asdict(self)
        out["distal_rad"] = list(self.distal_rad)
        for key in ("contacts_grasp", "contacts_end"):
            if out[key] is not None:
                out[key]["links"] = list(out[key]["links"])
        if out["pull_in"] is not None:
            out["pull_in"]["distal_rad"] = list(out["pull_in"]["distal_rad"])
        return _finite(out)


def _finite(value):
    """Replace non-finite floats (JSON has none) by None, recursively."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _perturb(T: np.ndarray, config: GraspTestConfig, rng: np.random.Generator) -> np.ndarray:
    if config.pose_noise_m == 0 and config.pose_noise_rad == 0:
        return T
    dt = rng.normal(0.0, config.pose_noise_m, 3)
    dr = rng.normal(0.0, config.pose_noise_rad, 3)
    # perturbation in the gripper frame: a small offset and rotation of the palm
    return T @ from_rotvec(dr, dt)


class _Run:
    """State of one test: the world, the object, the gripper, the reference relative pose."""

    def __init__(self, world: SimWorld, obj: SimObject, gripper: SimulatedGripper, base: FloatingBase,
                 config: GraspTestConfig):
        self.world, self.obj, self.gripper, self.base, self.config = world, obj, gripper, base, config
        self.T_gripper_object_ref: np.ndarray | None = None
        self.max_slip_m = 0.0

    def relative(self) -> np.ndarray:
        return invert(self.gripper.T_world_gripper()) @ self.obj.pose()

    def slip(self) -> tuple[float, float]:
        T = invert(self.T_gripper_object_ref) @ self.relative()
        return float(np.linalg.norm(self.T_gripper_object_ref[:3, :3] @ T[:3, 3])), rotation_angle(T[:3, :3])

    def clearance_m(self) -> float:
        aabb_min = self.world.bullet.getAABB(self.obj.body_id)[0]
        return float(aabb_min[2] - self.world.table_top_z_m)

    def lost(self) -> str | None:
        """Why the object counts as lost now (None: still held)."""
        slip_m, slip_rad = self.slip()
        self.max_slip_m = max(self.max_slip_m, slip_m)
        if slip_m > self.config.max_slip_m:
            return f"slipped {slip_m * 1000:.0f} mm"
        if slip_rad > self.config.max_slip_rad:
            return f"rotated {math.degrees(slip_rad):.0f} deg in the fingers"
        return None

    def follow(self, offsets: np.ndarray, T_start: np.ndarray, *, check_every: int) -> str | None:
        """Move the base through world-frame offsets (N, 3) from T_start, one per step."""
        for k, offset in enumerate(offsets):
            T = T_start.copy()
            T[:3, 3] += offset
            self.base.move_to(T)
            self.world.step()
            if (k + 1) % check_every == 0:
                why = self.lost()
                if why:
                    return why
        return self.lost()


def grasp_outcome(mesh: Mesh, T_object_gripper: np.ndarray, alpha_rad: float, *,
                  config: GraspTestConfig = GraspTestConfig(), seed: int | None = 0,
                  rng: np.random.Generator | None = None, name: str = "object",
                  model: VelvetFingersModel = VelvetFingersModel(), gui: bool = False,
                  recorder: Recorder | None = None) -> GraspOutcome:
    """Close the simulated gripper at a grasp of ``mesh`` and test whether it holds.

    Args:
        mesh: the object's model (object frame, z up, resting on its lowest point).
        T_object_gripper: (4, 4) the grasp's gripper pose in the object frame (velvet.grasping.planner).
        alpha_rad: the grasp's opening angle (the gripper starts opened to it).
        config: test settings (world, contacts, gripper, objects, lift/hold/shake, success limits).
        seed / rng: randomness of the optional pose perturbation (``rng`` wins if given).
        name: the object's name (error messages).
        model: the gripper's dimensions.
        gui: show a pybullet window (where one exists).
        recorder: rerun sink: the gripper's links and joint/belt signals and the object's pose on the
            ``sim_time`` timeline every 50 ms, the phases and the outcome as text (no-op by default).

    Returns:
        The :class:`GraspOutcome`.

    Raises:
        ObjectModelError: the mesh cannot be simulated (names ``name``).
        ConfigError: the pose is not a rigid transform or alpha is outside the opening range.
    """
    wall_start = time.perf_counter()
    T_in = np.asarray(T_object_gripper, dtype=np.float64)
    if T_in.shape != (4, 4) or not is_transform(T_in):
        raise ConfigError(f"grasp_outcome ({name!r}): T_object_gripper must be a rigid (4, 4) transform, got "
                          f"{np.array2string(T_in, precision=4)}")
    if not model.alpha_min_rad <= alpha_rad <= model.alpha_max_rad:
        raise ConfigError(f"grasp_outcome ({name!r}): alpha_rad {alpha_rad} is outside the gripper's opening range "
                          f"[{model.alpha_min_rad}, {model.alpha_max_rad:.4f}] rad")
    generator = rng if rng is not None else np.random.default_rng(seed)
    T_grasp = _perturb(T_in, config, generator)
    c = config
    phase_times: dict[str, float] = {}
    with SimWorld(c.world, contact=c.contact, gui=gui) as world:
        obj = add_object(world, mesh, name=name, config=c.objects, visual=gui)
        T_world_object = obj.pose()  # as stored: the pose the planner's table constraint refers to
        world.step(world.steps_for(c.settle_s))
        settle = invert(T_world_object) @ obj.pose()
        # The gripper goes to the stored pose, not the settled one: a round object rocking onto a
        # facet of its convex hull turns by a few degrees, which would swing the grasp (20 cm
        # from the centre) into the table; the settling shows up as settle_m / settle_rad instead.
        T_world_gripper = T_world_object @ T_grasp
        gripper, base = add_floating_gripper(world, T_world_gripper, alpha_rad, model=model, config=c.gripper)
        run = _Run(world, obj, gripper, base, c)
        recorder = NullRecorder() if recorder is None else recorder
        logger = SimLogger(world, recorder)
        logger.track(gripper)
        logger.track(obj)

        def phase(name: str) -> None:
            if recorder.enabled:
                recorder.set_sim_time(world.sim_time_s)
                recorder.text("sim/grasp_test/phase", name)
        clearance_object = world.closest_distance(gripper.body_id, obj.body_id)
        clearance_table = world.closest_distance(gripper.body_id, world.table_id)
        clearance = min(clearance_object, clearance_table)
        phase_times["setup"] = world.sim_time_s

        def finish(success: bool, reason: str | None, phase_name: str | None, result=None, contacts_grasp=None):
            slip_m, slip_rad = run.slip() if run.T_gripper_object_ref is not None else (math.nan, math.nan)
            contacts_end = gripper.contacts_with(obj.body_id)
            out = GraspOutcome(
                success=success, reason=reason, failed_phase=phase_name, slip_m=slip_m, slip_rad=slip_rad,
                max_slip_m=run.max_slip_m if run.T_gripper_object_ref is not None else math.nan,
                close=None if result is None else result.close, pull_in=None if result is None else result.pull_in,
                alpha_rad=alpha_rad if result is None else result.alpha_rad,
                distal_rad=gripper.distal_rad if result is None else result.distal_rad,
                contacts_grasp=contacts_grasp, contacts_end=contacts_end, start_clearance_m=clearance,
                object_mass_kg=obj.mass.mass_kg, settle_m=float(np.linalg.norm(settle[:3, 3])),
                settle_rad=rotation_angle(settle[:3, :3]), phase_times_s=phase_times, sim_time_s=world.sim_time_s,
                wall_time_s=time.perf_counter() - wall_start, seed=seed if rng is None else None)
            log.debug("grasp outcome %s: %s", name, out.reason or "held")
            phase("held" if success else f"failed in {phase_name}: {reason}")
            return out

        if clearance < -c.penetration_tolerance_m:
            where = "the object" if clearance_object <= clearance_table else "the table"
            return finish(False, f"starts {-clearance * 1000:.1f} mm deep in {where} "
                                 f"(tolerance {c.penetration_tolerance_m * 1000:.1f} mm)", "setup")
        t0 = world.sim_time_s
        phase("close")
        result = gripper.grasp(object_body=obj.body_id, pull_in=c.pull_in, max_close_s=c.max_close_s)
        phase_times["close"] = world.sim_time_s - t0
        contacts = gripper.contacts_with(obj.body_id)
        if not result.close.contact:
            if result.close.fully_closed:
                why = "closed on nothing (fingers fully closed)"
            elif not result.close.stalled:
                why = "fingers still moving after the closing time"
            else:
                why = "stalled below the current threshold"
            return finish(False, why, "close", result, contacts)
        if contacts.points == 0:
            on_table = gripper.contacts_with(world.table_id).points > 0
            why = "fingers stalled on the table, not on the object" if on_table else \
                "fingers stalled without touching the object"
            return finish(False, why, "close", result, contacts)
        run.T_gripper_object_ref = run.relative()
        check_every = world.steps_for(0.05)

        # lift: cosine velocity profile, no jerk at the ends
        t0 = world.sim_time_s
        phase("lift")
        T_start = base.target
        n = world.steps_for(c.lift_m / c.lift_speed_mps * (math.pi / 2))
        s = 0.5 * (1.0 - np.cos(np.pi * np.arange(1, n + 1) / n))
        why = run.follow(np.outer(s * c.lift_m, [0.0, 0.0, 1.0]), T_start, check_every=check_every)
        phase_times["lift"] = world.sim_time_s - t0
        if why:
            return finish(False, f"{why} during lift", "lift", result, contacts)

        t0 = world.sim_time_s
        phase("hold")
        T_lifted = base.target
        why = run.follow(np.zeros((world.steps_for(c.hold_s), 3)), T_lifted, check_every=check_every)
        phase_times["hold"] = world.sim_time_s - t0
        if why:
            return finish(False, f"{why} during hold", "hold", result, contacts)

        t0 = world.sim_time_s
        phase("shake")
        if c.shake_cycles > 0 and c.shake_amplitude_m > 0:
            n = world.steps_for(c.shake_cycles / c.shake_frequency_hz)
            t = np.arange(1, n + 1) * world.time_step_s
            wave = c.shake_amplitude_m * np.sin(2.0 * np.pi * c.shake_frequency_hz * t)
            for axis in range(3):
                offsets = np.zeros((n, 3))
                offsets[:, axis] = wave
                why = run.follow(offsets, T_lifted, check_every=check_every)
                if why:
                    phase_times["shake"] = world.sim_time_s - t0
                    return finish(False, f"{why} during shake", "shake", result, contacts)
        phase_times["shake"] = world.sim_time_s - t0
        if run.clearance_m() < c.min_clearance_m:
            return finish(False, f"object on the table after the test ({run.clearance_m() * 1000:.0f} mm clear)",
                          "shake", result, contacts)
        if gripper.contacts_with(obj.body_id).points == 0:
            return finish(False, "object no longer touches the gripper", "shake", result, contacts)
        return finish(True, None, None, result, contacts)
