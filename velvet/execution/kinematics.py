"""Forward kinematics of the KUKA LWR 4+ from its DH table (numpy, batched) and inverse kinematics
with restarts, verified by forward kinematics.

Inverse kinematics. pybullet's ``calculateInverseKinematics`` is approximate and seed-dependent (the
issue measured 9 of 24 reachable poses 15-19 cm off from one seed). :func:`solve_ik` therefore
  1. rejects targets whose wrist centre lies outside the shell the upper arm and forearm can span
     (certainly unreachable, reported as ``out_of_reach`` without any search);
  2. from the caller's seed (e.g. the current joints) and then from random seeds within the joint
     limits: runs pybullet's IK (optionally iterated, resetting the joints to each answer: it
     linearises about the current state), wraps the answer into the joint limits, and refines it by
     damped least squares on the exact DH forward kinematics (cheap, quadratic near the solution,
     respects the limits by freezing joints pushed against them);
  3. accepts a solution only when the DH forward kinematics puts the gripper within
     ``position_tolerance_m`` / ``orientation_tolerance_rad`` of the target with every joint within
     its limits (and, if given, ``is_valid(q)`` holds, e.g. collision-free);
  4. otherwise says why: ``no_solution`` (nothing within tolerance after every restart; the target
     is probably outside the workspace for that orientation) or ``invalid`` (solutions were found,
     all rejected by ``is_valid``).

Grasp symmetry: the Velvet Fingers are symmetric under a half turn about their approach axis (+y of
the gripper frame), so a grasp and its twin ``T @ Ry(pi)`` are one grasp; :func:`grasp_twins`
gives both, ordered by the wrist rotation from the current orientation.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from ..geometry import invert, is_transform, matrix_to_rotvec, to_quat_xyzw
from .arm import N_JOINTS, ArmConfig, LoadedArm, preserved_arm_state

__all__ = [
    "dh_transforms",
    "dh_frames",
    "urdf_link_frames",
    "fk_flange",
    "fk_gripper",
    "jacobian_gripper",
    "pose_error",
    "IKConfig",
    "IKResult",
    "solve_ik",
    "refine_ik",
    "pybullet_ik_once",
    "wrist_reach_bounds",
    "wrist_reach_m",
    "in_reach_shell",
    "grasp_twins",
    "HALF_TURN_ABOUT_APPROACH",
]

log = logging.getLogger(__name__)

#: The gripper's symmetry: a half turn about its approach axis (+y): x -> -x, z -> -z.
HALF_TURN_ABOUT_APPROACH = np.diag([-1.0, 1.0, -1.0, 1.0])


# ------------------------------------------------------------------------------ forward kinematics


def _params(config: ArmConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return np.array(config.dh_d_m), np.array(config.dh_a_m), np.array(config.dh_alpha_rad)


def dh_transforms(config: ArmConfig, q: np.ndarray) -> np.ndarray:
    """(..., 7, 4, 4) standard DH joint transforms ``T_{i-1,i} = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``
    for (..., 7) joint angles (rad)."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != N_JOINTS:
        raise ConfigError(f"forward kinematics: joint angles need a last axis of {N_JOINTS}, got shape {q.shape}")
    d, a, alpha = _params(config)
    ct, st = np.cos(q), np.sin(q)
    ca, sa = np.cos(alpha), np.sin(alpha)
    T = np.zeros(q.shape + (4, 4))
    T[..., 0, 0], T[..., 0, 1], T[..., 0, 2], T[..., 0, 3] = ct, -st * ca, st * sa, a * ct
    T[..., 1, 0], T[..., 1, 1], T[..., 1, 2], T[..., 1, 3] = st, ct * ca, -ct * sa, a * st
    T[..., 2, 1], T[..., 2, 2], T[..., 2, 3] = sa, ca, d
    T[..., 3, 3] = 1.0
    return T


def dh_frames(config: ArmConfig, q: np.ndarray) -> np.ndarray:
    """(..., 8, 4, 4) ``T_base_dh_i`` for i = 0 (identity, the base) .. 7 (the flange)."""
    T = dh_transforms(config, q)
    out = np.empty(T.shape[:-3] + (N_JOINTS + 1, 4, 4))
    out[..., 0, :, :] = np.eye(4)
    for i in range(N_JOINTS):
        out[..., i + 1, :, :] = out[..., i, :, :] @ T[..., i, :, :]
    return out


def urdf_link_frames(config: ArmConfig, q: np.ndarray) -> np.ndarray:
    """(..., 7, 4, 4) ``T_base_link_i`` of the URDF links lwr_link_1..7: DH frame i-1 rotated by q_i
    about its z (see velvet.execution.arm)."""
    q = np.asarray(q, dtype=np.float64)
    frames = dh_frames(config, q)[..., :N_JOINTS, :, :]
    Rz = np.zeros(q.shape + (4, 4))
    c, s = np.cos(q), np.sin(q)
    Rz[..., 0, 0], Rz[..., 0, 1], Rz[..., 1, 0], Rz[..., 1, 1] = c, -s, s, c
    Rz[..., 2, 2] = Rz[..., 3, 3] = 1.0
    return frames @ Rz


def fk_flange(config: ArmConfig, q: np.ndarray) -> np.ndarray:
    """(..., 4, 4) ``T_base_flange`` for (..., 7) joint angles."""
    T = dh_transforms(config, q)
    out = T[..., 0, :, :]
    for i in range(1, N_JOINTS):
        out = out @ T[..., i, :, :]
    return out


def fk_gripper(config: ArmConfig, q: np.ndarray) -> np.ndarray:
    """(..., 4, 4) ``T_base_gripper`` (palm centre, +y approach) for (..., 7) joint angles."""
    return fk_flange(config, q) @ config.T_flange_gripper


def jacobian_gripper(config: ArmConfig, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Geometric Jacobian of the gripper frame in the base frame.

    Returns ``(J, T_base_gripper)``: J (..., 6, 7) with rows (v_x, v_y, v_z, omega_x, omega_y,
    omega_z): linear velocity of the gripper origin (m/s) and angular velocity (rad/s) per unit
    joint rate; T (..., 4, 4) the gripper pose at q.
    """
    frames = dh_frames(config, q)
    T_gripper = frames[..., N_JOINTS, :, :] @ config.T_flange_gripper
    axes = frames[..., :N_JOINTS, :3, 2]  # joint i turns about z of DH frame i-1
    origins = frames[..., :N_JOINTS, :3, 3]
    lever = T_gripper[..., None, :3, 3] - origins
    J = np.concatenate([np.cross(axes, lever), axes], axis=-1)
    return np.swapaxes(J, -1, -2), T_gripper


def pose_error(T_target: np.ndarray, T_actual: np.ndarray) -> tuple[np.ndarray, float, float]:
    """``(e, position_error_m, orientation_error_rad)``: e (6,) the correction twist (target minus
    actual position; rotation vector of R_target R_actual^T), both in the frame the poses are in."""
    dp = T_target[:3, 3] - T_actual[:3, 3]
    dw = matrix_to_rotvec(T_target[:3, :3] @ T_actual[:3, :3].T)
    return np.concatenate([dp, dw]), float(np.linalg.norm(dp)), float(np.linalg.norm(dw))


def wrist_reach_bounds(config: ArmConfig) -> tuple[float, float]:
    """(min, max) shoulder-to-wrist-centre distance (m) the arm can span: stretched, and bent at
    joint 4's limit (law of cosines; joint 4 bends the forearm by q4 relative to the upper arm)."""
    a, b = config.upper_arm_m, config.forearm_m
    bend = max(abs(config.joint_lower_rad[3]), abs(config.joint_upper_rad[3]))
    return math.sqrt(a * a + b * b + 2.0 * a * b * math.cos(bend)), a + b


def wrist_reach_m(arm, T_world_gripper: np.ndarray) -> np.ndarray:
    """(...,) shoulder-to-wrist-centre distance (m) for (..., 4, 4) gripper poses: the first test of
    :func:`solve_ik` (outside :func:`wrist_reach_bounds` no joint solution exists)."""
    cfg = arm.config
    T = np.asarray(T_world_gripper, dtype=np.float64)
    T_base_flange = (invert(arm.T_world_base) @ T) @ invert(cfg.T_flange_gripper)
    wrist = T_base_flange[..., :3, 3] - cfg.flange_m * T_base_flange[..., :3, 2]
    return np.linalg.norm(wrist - np.array([0.0, 0.0, cfg.shoulder_height_m]), axis=-1)


def in_reach_shell(config: ArmConfig, reach_m: np.ndarray, *, slack_m: float) -> np.ndarray:
    """(...,) bool: wrist reaches ``reach_m`` (:func:`wrist_reach_m`) within the arm's
    :func:`wrist_reach_bounds` widened by ``slack_m`` (outside it no joint solution exists)."""
    near, far = wrist_reach_bounds(config)
    reach_m = np.asarray(reach_m)
    return (reach_m >= near - slack_m) & (reach_m <= far + slack_m)


def grasp_twins(T_world_gripper: np.ndarray, R_world_current: np.ndarray | None = None) -> np.ndarray:
    """(2, 4, 4) a gripper pose and its twin under the gripper's half-turn symmetry about +y.

    With ``R_world_current`` ((3, 3) or (4, 4), the wrist's current orientation) the one needing the
    smaller wrist rotation comes first (the paper's ranking term 1 - cos theta); otherwise the given
    pose comes first.
    """
    T = np.asarray(T_world_gripper, dtype=np.float64)
    twins = np.stack([T, T @ HALF_TURN_ABOUT_APPROACH])
    if R_world_current is not None:
        R = np.asarray(R_world_current, dtype=np.float64)[:3, :3]
        # The rotation angle grows as trace(R^T R_twin) falls: larger trace first.
        traces = np.einsum("ij,nij->n", R, twins[:, :3, :3])
        if traces[1] > traces[0]:
            twins = twins[::-1].copy()
    return twins


# ------------------------------------------------------------------------------ inverse kinematics

#: The refinement gives up on a seed when a step improves the error by less than 2 %: converging
#: steps near a solution shrink it many-fold (Gauss-Newton), so this only cuts hopeless seeds short.
DLS_STALL = 0.02


@dataclass(frozen=True)
class IKConfig:
    """Inverse kinematics with restarts.

    Attributes:
        position_tolerance_m / orientation_tolerance_rad: acceptance (the issue's 1 mm / 0.5 deg).
        restarts: random seeds tried after the caller's seed (each costs ~2-5 ms when it fails).
        pybullet_rounds: calculateInverseKinematics calls per seed, each started from the previous
            answer (NOTES.md: iterating it this way reaches sub-mm where it converges). One is
            enough before the DLS refinement: on 200 random reachable poses 1 round reached all 200
            in 8.4 ms mean (1.2 seeds), 3 rounds all 200 in 13 ms; unreachable poses took 0.15 s
            against 0.25 s to report.
        pybullet_max_iterations / pybullet_residual: the per-call settings NOTES.md found to work.
        dls_iterations: damped-least-squares steps on the DH kinematics after pybullet.
        dls_damping: damping lambda (m and rad mixed: the arm is ~1 m long, so they weigh alike);
            small, the refinement starts near the solution.
        dls_max_step_rad: largest joint change per refinement step (keeps the linearisation valid).
        reach_slack_m: tolerance on the wrist-reach shell test (no false "out_of_reach" from rounding).
    """

    position_tolerance_m: float = 1e-3
    orientation_tolerance_rad: float = math.radians(0.5)
    restarts: int = 20
    pybullet_rounds: int = 1
    pybullet_max_iterations: int = 100
    pybullet_residual: float = 1e-5
    dls_iterations: int = 30
    dls_damping: float = 1e-3
    dls_max_step_rad: float = 0.3
    reach_slack_m: float = 1e-3

    def __post_init__(self) -> None:
        if self.position_tolerance_m <= 0 or self.orientation_tolerance_rad <= 0:
            raise ConfigError("IKConfig: tolerances must be positive")
        if self.restarts < 0 or self.pybullet_rounds < 0 or self.dls_iterations < 0:
            raise ConfigError("IKConfig: restarts, pybullet_rounds and dls_iterations must be >= 0")


@dataclass(frozen=True, eq=False)
class IKResult:
    """Outcome of :func:`solve_ik`.

    Attributes:
        q: (7,) joint angles, rad: the solution, or the best attempt when ``success`` is False (None
            when no search ran, i.e. ``out_of_reach``).
        success: q puts the gripper within tolerance of the target, inside the joint limits (and
            passed ``is_valid``).
        reason: ``"ok"``, ``"out_of_reach"`` (wrist centre outside the arm's reach shell: certain),
            ``"no_solution"`` (no seed converged within tolerance), ``"invalid"`` (converged
            solutions were all rejected by ``is_valid``).
        position_error_m / orientation_error_rad: of q by DH forward kinematics (inf without q).
        seeds: seeds tried; iterations: pybullet IK calls + refinement steps over all seeds.
        time_s: wall time.
        message: one line for people.
    """

    q: np.ndarray | None
    success: bool
    reason: str
    position_error_m: float
    orientation_error_rad: float
    seeds: int
    iterations: int
    time_s: float
    message: str


def _arm_dof_indices(arm: LoadedArm) -> list[int]:
    """Positions of the arm joints in pybullet's IK output (one entry per non-fixed joint)."""
    import pybullet as p

    movable = [j for j in range(p.getNumJoints(arm.body, physicsClientId=arm.client))
               if p.getJointInfo(arm.body, j, physicsClientId=arm.client)[2] != p.JOINT_FIXED]
    return [movable.index(j) for j in arm.arm_joints]


def _wrap_into_limits(q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Shift each angle by multiples of 2 pi into [lower, upper] where possible, else clip."""
    two_pi = 2.0 * math.pi
    shifted = q - two_pi * np.floor((q - lower) / two_pi)  # in [lower, lower + 2 pi)
    return np.clip(np.where(shifted <= upper, shifted, q), lower, upper)


def _refine_dls(config: ArmConfig, q: np.ndarray, T_base_target: np.ndarray, ik: IKConfig,
                lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, float, float, int]:
    """Damped least squares on the DH kinematics, clipped to the limits. (q, pos err, rot err, steps).

    Stops at a tenth of the tolerances, after ``dls_iterations`` steps, or when a step improves the
    error by less than DLS_STALL (the target is out of reach from this seed: no use going on).
    """
    damping = ik.dls_damping**2 * np.eye(6)
    previous = math.inf
    step = 0
    while True:
        J, T = jacobian_gripper(config, q)
        e, position_error, orientation_error = pose_error(T_base_target, T)
        error = position_error + orientation_error
        done = position_error <= 0.1 * ik.position_tolerance_m and orientation_error <= 0.1 * ik.orientation_tolerance_rad
        within = position_error <= ik.position_tolerance_m and orientation_error <= ik.orientation_tolerance_rad
        stalled = not within and error > (1.0 - DLS_STALL) * previous
        if done or stalled or step == ik.dls_iterations:
            return q, position_error, orientation_error, step
        previous = error
        step += 1
        # Joints at a limit that the step would push further out are frozen (their Jacobian column
        # dropped) and the step recomputed, so the others make up for them instead of the clip
        # silently shortening the step (which stalls the refinement next to a limit).
        free = np.ones(N_JOINTS, dtype=bool)
        for _ in range(N_JOINTS):
            Jf = J * free
            dq = Jf.T @ np.linalg.solve(Jf @ Jf.T + damping, e)
            blocked = free & (((q <= lower) & (dq < 0)) | ((q >= upper) & (dq > 0)))
            if not blocked.any():
                break
            free &= ~blocked
        largest = np.abs(dq).max()
        if largest > ik.dls_max_step_rad:
            dq *= ik.dls_max_step_rad / largest
        q = np.clip(q + dq, lower, upper)


def refine_ik(config: ArmConfig, q: np.ndarray, T_base_gripper: np.ndarray, *,
              ik: IKConfig | None = None) -> tuple[np.ndarray, float, float]:
    """Damped least squares from ``q`` (7,) towards the gripper pose ``T_base_gripper`` (base frame),
    within the joint limits: ``(q, position_error_m, orientation_error_rad)``. Local: for following a
    path of nearby poses (a straight approach) from the previous solution, not for far targets."""
    ik = ik or IKConfig()
    q = np.clip(np.asarray(q, dtype=np.float64), config.lower, config.upper)
    q, position_error, orientation_error, _ = _refine_dls(config, q, np.asarray(T_base_gripper, dtype=np.float64),
                                                          ik, config.lower, config.upper)
    return q, position_error, orientation_error


def pybullet_ik_once(arm: LoadedArm, T_world_gripper: np.ndarray, q_seed: np.ndarray, *,
                     max_iterations: int = 100, residual: float = 1e-5) -> np.ndarray:
    """(7,) one plain pybullet calculateInverseKinematics call from ``q_seed`` (the baseline a pybullet
    user would write; no limits, no verification). The arm's joint state is restored afterwards."""
    import pybullet as p

    dofs = _arm_dof_indices(arm)
    with preserved_arm_state(arm):
        arm.set_joints(q_seed)
        out = p.calculateInverseKinematics(arm.body, arm.gripper_link, T_world_gripper[:3, 3].tolist(),
                                           to_quat_xyzw(T_world_gripper).tolist(), maxNumIterations=max_iterations,
                                           residualThreshold=residual, physicsClientId=arm.client)
    return np.array(out)[dofs]


def solve_ik(arm: LoadedArm, T_world_gripper: np.ndarray, *, rng: np.random.Generator,
             config: IKConfig | None = None, q_seed: np.ndarray | None = None,
             is_valid: Callable[[np.ndarray], bool] | None = None) -> IKResult:
    """Joint angles that put the gripper frame at ``T_world_gripper`` (4, 4), see the module docstring.

    Args:
        arm: the robot in its pybullet client (its joint state is restored on return).
        T_world_gripper: target gripper pose in the world frame.
        rng: source of the random restart seeds.
        config: tolerances and effort.
        q_seed: (7,) first seed (e.g. the current joints, so that nearby solutions win); default the
            middle of the joint ranges.
        is_valid: optional extra acceptance test of a converged q (e.g. collision-free); the search
            continues with the next seed when it returns False.
    """
    import pybullet as p

    ik = config or IKConfig()
    start = time.perf_counter()
    T_world_gripper = np.asarray(T_world_gripper, dtype=np.float64)
    if not is_transform(T_world_gripper):
        raise ConfigError("solve_ik: T_world_gripper must be a (4, 4) rigid transform")
    cfg = arm.config
    lower, upper = cfg.lower, cfg.upper
    T_base_target = invert(arm.T_world_base) @ T_world_gripper

    # 1. the wrist centre must lie in the shell the upper arm and forearm can span.
    reach = float(wrist_reach_m(arm, T_world_gripper))
    if not in_reach_shell(cfg, reach, slack_m=ik.reach_slack_m):
        near, far = wrist_reach_bounds(cfg)
        return IKResult(None, False, "out_of_reach", math.inf, math.inf, 0, 0, time.perf_counter() - start,
                        f"the wrist centre would be {reach:.3f} m from the shoulder; the arm spans "
                        f"{near:.3f}-{far:.3f} m")

    dofs = _arm_dof_indices(arm)
    position = T_world_gripper[:3, 3].tolist()
    quat = to_quat_xyzw(T_world_gripper).tolist()
    if q_seed is not None and np.shape(q_seed) != (N_JOINTS,):
        raise ConfigError(f"solve_ik: q_seed must be {N_JOINTS} joint angles, got shape {np.shape(q_seed)}")
    first = 0.5 * (lower + upper) if q_seed is None else np.clip(np.asarray(q_seed, dtype=np.float64), lower, upper)
    best = (math.inf, None, math.inf, math.inf)  # (score, q, pos err, rot err)
    iterations = 0
    rejected = 0
    with preserved_arm_state(arm):
        for seed_index in range(ik.restarts + 1):
            q = first if seed_index == 0 else rng.uniform(lower, upper)
            arm.set_joints(q)
            for _ in range(ik.pybullet_rounds):
                out = p.calculateInverseKinematics(arm.body, arm.gripper_link, position, quat,
                                                   maxNumIterations=ik.pybullet_max_iterations,
                                                   residualThreshold=ik.pybullet_residual,
                                                   physicsClientId=arm.client)
                iterations += 1
                q = np.array(out)[dofs]
                arm.set_joints(q)
            q = _wrap_into_limits(q, lower, upper)
            q, position_error, orientation_error, steps = _refine_dls(cfg, q, T_base_target, ik, lower, upper)
            iterations += steps
            converged = (position_error <= ik.position_tolerance_m
                         and orientation_error <= ik.orientation_tolerance_rad)
            if converged and (is_valid is None or is_valid(q)):
                return IKResult(q, True, "ok", position_error, orientation_error, seed_index + 1, iterations,
                                time.perf_counter() - start,
                                f"reached within {1e3 * position_error:.3g} mm / "
                                f"{math.degrees(orientation_error):.3g} deg from seed {seed_index + 1}")
            rejected += converged
            # Best attempt by a combined error (1 rad of orientation counted like 1 m).
            score = position_error + orientation_error
            if score < best[0]:
                best = (score, q, position_error, orientation_error)
    seeds = ik.restarts + 1
    elapsed = time.perf_counter() - start
    _, q_best, position_error, orientation_error = best
    log.debug("IK failed after %d seeds: best %.1f mm / %.2f deg, %d converged but invalid", seeds,
              1e3 * position_error, math.degrees(orientation_error), rejected)
    if rejected:
        return IKResult(q_best, False, "invalid", position_error, orientation_error, seeds, iterations, elapsed,
                        f"{rejected} of {seeds} seeds reached the pose, every solution was rejected as invalid")
    return IKResult(q_best, False, "no_solution", position_error, orientation_error, seeds, iterations, elapsed,
                    f"no seed of {seeds} reached the pose within {1e3 * ik.position_tolerance_m:g} mm / "
                    f"{math.degrees(ik.orientation_tolerance_rad):g} deg (best {1e3 * position_error:.1f} mm, "
                    f"{math.degrees(orientation_error):.1f} deg): probably outside the workspace")
