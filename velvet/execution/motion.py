"""Collision checking of arm configurations, joint-space motion planning (OMPL RRT-Connect),
straight-line gripper moves and path timing.

Collision checking (:class:`CollisionChecker`) runs in two stages per configuration:
  1. self-collision on bounding shapes in one compiled (numba) kernel: the arm links' capsules
     (exact) and one bounding sphere per gripper link, positioned by the DH forward kinematics; every
     pair of links separated by at least two moving joints is tested (pairs across one joint cannot
     meet, or only where the joint's own housing makes them touch by design, as in pybullet's and
     MoveIt's adjacency rule). Pairs of capsules decide here; a pair whose bounding distance is inside
     the margin but that involves a non-capsule shape (a gripper box, the base or flange cylinder)
     goes to
  2. pybullet ``getClosestPoints`` on the explicit client, for those pairs, for the robot against
     every obstacle body (table, objects, bin) with the obstacle margin, and for held bodies
     (``attached``) against the obstacles and the arm. pybullet's query has no side effect on the
     simulation; the arm's joints (and held bodies) are restored after planning.
The gripper keeps the joint state it had when the checker was built (the planner moves the arm, not
the fingers); build a new checker after opening or closing it.

Motion planning (:func:`plan_motion`) uses OMPL's RRT-Connect in the 7-D joint space within the
limits, the checker as OMPL's state validity checker with a fine edge resolution, OMPL's path
simplifier, and then re-checks the returned path densely (every joint moves at most
``recheck_step_rad`` between checked states); a simplified path that fails the re-check falls back to
the unsimplified one, which is re-checked the same way. Planning ends after a budget of validity
checks (``MotionConfig.max_checks``; a wall-clock limit only as a far safety bound), so whether a path
is found does not depend on the machine's speed. OMPL's random seed is set before each plan,
so a plan is deterministic for a seed (OMPL 2.0.1 keeps one process-wide seed generator: seeding it
again restarts the same sequence, see ``_seed_ompl``). :func:`plan_to_pose` adds IK (collision-free
solutions, the gripper's half-turn twin too).

:func:`linear_move` moves the gripper on a straight line (approach, lift); :func:`time_path` times a
joint path for :class:`velvet.execution.arm.ArmController`.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import numba
import numpy as np

from ..errors import ConfigError, VelvetError
from ..geometry import from_quat_xyzw, to_quat_xyzw
from ..grasping.gripper import belt_boxes, collision_boxes
from .arm import (ARM_LINK_NAMES, BASE_LINK_NAME, GRIPPER_LINK_NAME, N_JOINTS, LoadedArm, arm_capsules,
                  preserved_arm_state)
from .kinematics import IKConfig, IKResult, dh_frames, fk_gripper, grasp_twins, solve_ik

__all__ = [
    "CollisionConfig",
    "Collision",
    "CollisionChecker",
    "MotionConfig",
    "MotionPlan",
    "densify_path",
    "time_path",
    "time_line",
    "SIMPLIFIERS",
    "plan_motion",
    "plan_to_pose",
    "LinearMove",
    "linear_move",
    "segment_distances",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CollisionConfig:
    """Clearances kept by the collision checker.

    Attributes:
        obstacle_margin_m: least distance between any robot link (base excepted: it stands on its
            support) and an obstacle body. 1 cm: covers the arm's approximate link shapes and the
            object meshes' reconstruction error (millimetres) with room to spare.
        self_margin_m: least distance between two robot links at least two joints apart. 5 mm: the
            capsules already enclose the real links.
    """

    obstacle_margin_m: float = 0.01
    self_margin_m: float = 0.005

    def __post_init__(self) -> None:
        if self.obstacle_margin_m < 0 or self.self_margin_m < 0:
            raise ConfigError("CollisionConfig: margins must be >= 0")


@dataclass(frozen=True)
class Collision:
    """Why a configuration is invalid.

    Attributes:
        kind: ``"self"`` (two robot links), ``"obstacle"`` (a robot link and a world body) or
            ``"attached"`` (a held body and a world body or an arm link).
        link: the robot link's URDF name (``"body <id>"`` of the held body for ``"attached"``).
        other: the other robot link's name, or ``"body <id>"`` for an obstacle.
        distance_m: their distance (negative: penetration), below the applicable margin.
    """

    kind: str
    link: str
    other: str
    distance_m: float


def segment_distances(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """(N,) distances between N pairs of segments [p0, p1] and [q0, q1] ((N, 3) each; a segment may be
    a point). Closest points of two segments by clamped parameters (Ericson, Real-Time Collision
    Detection, 5.1.9), vectorised."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = np.einsum("ij,ij->i", d1, d1)
    e = np.einsum("ij,ij->i", d2, d2)
    f = np.einsum("ij,ij->i", d2, r)
    c = np.einsum("ij,ij->i", d1, r)
    b = np.einsum("ij,ij->i", d1, d2)
    tiny = 1e-12
    a_safe, e_safe = np.where(a > tiny, a, 1.0), np.where(e > tiny, e, 1.0)
    denom = a * e - b * b
    # General case: s from the infinite lines (0 when parallel), then t, then re-clamp s.
    s = np.where(denom > tiny * np.maximum(a * e, tiny), np.clip((b * f - c * e) / np.where(denom > 0, denom, 1.0),
                                                                   0.0, 1.0), 0.0)
    t = (b * s + f) / e_safe
    s = np.where(t < 0.0, np.clip(-c / a_safe, 0.0, 1.0), np.where(t > 1.0, np.clip((b - c) / a_safe, 0.0, 1.0), s))
    t = np.clip(t, 0.0, 1.0)
    # Degenerate segments (points).
    point_p, point_q = a <= tiny, e <= tiny
    s = np.where(point_p, 0.0, np.where(point_q, np.clip(-c / a_safe, 0.0, 1.0), s))
    t = np.where(point_q, 0.0, np.where(point_p, np.clip(f / e_safe, 0.0, 1.0), t))
    closest = (p0 + s[:, None] * d1) - (q0 + t[:, None] * d2)
    return np.linalg.norm(closest, axis=1)


@numba.njit(cache=True, nogil=True)
def _self_distances_kernel(q, dh_d, dh_a, dh_alpha, T_flange_gripper, shape_frame, shape_start, shape_end,
                           pair_a, pair_b, pair_radii):  # pragma: no cover - compiled
    """The numpy path of :meth:`CollisionChecker._self_distances_reference` in one compiled loop:
    frames of the base (0), URDF links 1..7 and the palm (8) from the DH table, shape end points in
    the base frame, and the (P,) bounding distances (segment distance minus both radii)."""
    n = q.shape[0]
    frames = np.zeros((n + 2, 4, 4))
    T = np.eye(4)
    frames[0] = T
    for i in range(n):
        c, s = np.cos(q[i]), np.sin(q[i])
        ca, sa = np.cos(dh_alpha[i]), np.sin(dh_alpha[i])
        # URDF link i+1 = DH frame i turned by q about z.
        L = frames[i + 1]
        for r in range(4):
            L[r, 0] = T[r, 0] * c + T[r, 1] * s
            L[r, 1] = -T[r, 0] * s + T[r, 1] * c
            L[r, 2] = T[r, 2]
            L[r, 3] = T[r, 3]
        # Next DH frame: L Tz(d) Tx(a) Rx(alpha).
        N = np.empty((4, 4))
        for r in range(4):
            N[r, 0] = L[r, 0]
            N[r, 1] = L[r, 1] * ca + L[r, 2] * sa
            N[r, 2] = -L[r, 1] * sa + L[r, 2] * ca
            N[r, 3] = L[r, 0] * dh_a[i] + L[r, 2] * dh_d[i] + L[r, 3]
        T = N
    P = np.zeros((4, 4))
    for r in range(4):
        for k in range(4):
            acc = 0.0
            for m in range(4):
                acc += T[r, m] * T_flange_gripper[m, k]
            P[r, k] = acc
    frames[n + 1] = P
    S = shape_frame.shape[0]
    start = np.empty((S, 3))
    end = np.empty((S, 3))
    for k in range(S):
        F = frames[shape_frame[k]]
        for r in range(3):
            start[k, r] = F[r, 0] * shape_start[k, 0] + F[r, 1] * shape_start[k, 1] + F[r, 2] * shape_start[k, 2] + F[r, 3]
            end[k, r] = F[r, 0] * shape_end[k, 0] + F[r, 1] * shape_end[k, 1] + F[r, 2] * shape_end[k, 2] + F[r, 3]
    out = np.empty(pair_a.shape[0])
    tiny = 1e-12
    for k in range(pair_a.shape[0]):
        i, j = pair_a[k], pair_b[k]
        # Scalar arithmetic only: small-vector dot products would go through BLAS calls here.
        d1x, d1y, d1z = end[i, 0] - start[i, 0], end[i, 1] - start[i, 1], end[i, 2] - start[i, 2]
        d2x, d2y, d2z = end[j, 0] - start[j, 0], end[j, 1] - start[j, 1], end[j, 2] - start[j, 2]
        rx, ry, rz = start[i, 0] - start[j, 0], start[i, 1] - start[j, 1], start[i, 2] - start[j, 2]
        a = d1x * d1x + d1y * d1y + d1z * d1z
        e = d2x * d2x + d2y * d2y + d2z * d2z
        f = d2x * rx + d2y * ry + d2z * rz
        if a <= tiny and e <= tiny:
            s_, t_ = 0.0, 0.0
        elif a <= tiny:
            s_, t_ = 0.0, min(max(f / e, 0.0), 1.0)
        else:
            c_ = d1x * rx + d1y * ry + d1z * rz
            if e <= tiny:
                s_, t_ = min(max(-c_ / a, 0.0), 1.0), 0.0
            else:
                b = d1x * d2x + d1y * d2y + d1z * d2z
                denom = a * e - b * b
                s_ = min(max((b * f - c_ * e) / denom, 0.0), 1.0) if denom > tiny * a * e else 0.0
                t_ = (b * s_ + f) / e
                if t_ < 0.0:
                    t_, s_ = 0.0, min(max(-c_ / a, 0.0), 1.0)
                elif t_ > 1.0:
                    t_, s_ = 1.0, min(max((b - c_) / a, 0.0), 1.0)
        wx = rx + s_ * d1x - t_ * d2x
        wy = ry + s_ * d1y - t_ * d2y
        wz = rz + s_ * d1z - t_ * d2z
        out[k] = np.sqrt(wx * wx + wy * wy + wz * wz) - pair_radii[k]
    return out


def _base_pose(p, client: int, body: int) -> np.ndarray:
    position, quat = p.getBasePositionAndOrientation(body, physicsClientId=client)
    return from_quat_xyzw(np.array(quat), np.array(position))


class CollisionChecker:
    """Validity of arm configurations against themselves and the world (see the module docstring).

    Args:
        arm: the robot in its pybullet client.
        obstacles: pybullet body ids of the world (table, objects, bin, walls).
        config: margins.
        gripper_may_touch: obstacle bodies the gripper links may touch (the object being grasped, at
            the grasp pose); the arm links are still checked against them.
        attached: bodies held by the gripper (a grasped object being carried): they move with the
            gripper frame, keeping the pose they have now relative to it, and are checked against the
            obstacles and the arm links (not the gripper's) with the obstacle margin. Checking moves
            them in the client: wrap direct calls in :meth:`preserved_state` (the planner does).
        attached_may_touch: obstacle bodies the held bodies may touch (the table a grasped object
            is lifted off: it rests on it at the start of the lift).

    Attributes:
        checks: number of configurations checked so far.
    """

    def __init__(self, arm: LoadedArm, *, obstacles: Sequence[int] = (), config: CollisionConfig | None = None,
                 gripper_may_touch: Sequence[int] = (), attached: Sequence[int] = (),
                 attached_may_touch: Sequence[int] = ()) -> None:
        import pybullet as p

        self.arm = arm
        self.config = config or CollisionConfig()
        self.attached = tuple(int(b) for b in attached)
        self.obstacles = tuple(int(b) for b in obstacles if int(b) not in self.attached)
        self.gripper_may_touch = frozenset(int(b) for b in gripper_may_touch)
        self.attached_may_touch = frozenset(int(b) for b in attached_may_touch)
        self.checks = 0
        cfg = arm.config
        # Shapes: (name, moving joints before the link, frame key, start, end, radius, exact).
        # frame key: arm link index 0..7 (0 = base) or "palm" for the gripper's links.
        shapes = []
        for capsule in arm_capsules(cfg):
            order = 0 if capsule.link == BASE_LINK_NAME else ARM_LINK_NAMES.index(capsule.link) + 1
            shapes.append((capsule.link, order, order, np.array(capsule.start_link), np.array(capsule.end_link),
                           capsule.radius_m, not capsule.cylinder))
        # Gripper links: a bounding sphere of each box, placed with the gripper's current joint state.
        T_world_palm = arm.link_pose(GRIPPER_LINK_NAME)
        boxes = {b.link: b for b in collision_boxes(cfg.gripper, include_belts=False) + belt_boxes(cfg.gripper)}
        self._gripper_links = frozenset(name for name in boxes)
        for name, box in boxes.items():
            T_palm_link = np.linalg.inv(T_world_palm) @ arm.link_pose(name)
            centre = T_palm_link[:3, :3] @ np.array(box.center_link) + T_palm_link[:3, 3]
            shapes.append((name, N_JOINTS, "palm", centre, centre, float(np.linalg.norm(box.half_extents)), False))
        self._names = [s[0] for s in shapes]
        self._pybullet_link = [arm.link_index[name] for name in self._names]
        self._gripper_link_indices = frozenset(arm.link_index[n] for n in self._gripper_links)
        self._frame_key = [s[2] for s in shapes]
        self._start = np.array([s[3] for s in shapes])
        self._end = np.array([s[4] for s in shapes])
        radius = np.array([s[5] for s in shapes])
        exact = np.array([s[6] for s in shapes])
        order = np.array([s[1] for s in shapes])
        a, b = np.triu_indices(len(shapes), k=1)
        keep = np.abs(order[a] - order[b]) >= 2
        self._pair_a, self._pair_b = a[keep], b[keep]
        self._pair_radii = radius[self._pair_a] + radius[self._pair_b]
        self._pair_exact = exact[self._pair_a] & exact[self._pair_b]
        self._arm_rows = np.array([k != "palm" for k in self._frame_key])
        self._arm_frame = np.array([k if k != "palm" else 0 for k in self._frame_key])
        self._shape_frame = np.where(self._arm_rows, self._arm_frame, N_JOINTS + 1).astype(np.int64)
        self._dh_d, self._dh_a = np.array(cfg.dh_d_m), np.array(cfg.dh_a_m)
        self._dh_alpha = np.array(cfg.dh_alpha_rad)
        self._pair_a, self._pair_b = self._pair_a.astype(np.int64), self._pair_b.astype(np.int64)
        self._p = p
        # Held bodies keep their current pose relative to the gripper frame.
        T_palm_world = np.linalg.inv(T_world_palm)
        self._T_gripper_attached = [T_palm_world @ _base_pose(p, arm.client, b) for b in self.attached]

    # -- geometry --------------------------------------------------------------------------------
    def _segments_base(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(S, 3) start and end points of every shape in the base frame at q."""
        cfg = self.arm.config
        frames = dh_frames(cfg, q)  # (8, 4, 4): DH frames 0..7
        c, s = np.cos(q), np.sin(q)
        Rz = np.zeros((N_JOINTS, 4, 4))
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1] = c, -s, s, c
        Rz[:, 2, 2] = Rz[:, 3, 3] = 1.0
        links = np.empty((N_JOINTS + 2, 4, 4))
        links[0] = np.eye(4)                          # base
        links[1:N_JOINTS + 1] = frames[:N_JOINTS] @ Rz  # URDF link i = DH frame i-1 turned by q_i
        links[N_JOINTS + 1] = frames[N_JOINTS] @ cfg.T_flange_gripper  # palm
        index = np.where(self._arm_rows, self._arm_frame, N_JOINTS + 1)
        R, t = links[index, :3, :3], links[index, :3, 3]
        start = np.einsum("nij,nj->ni", R, self._start) + t
        end = np.einsum("nij,nj->ni", R, self._end) + t
        return start, end

    def _self_distances(self, q: np.ndarray) -> np.ndarray:
        """(P,) bounding distance minus margin-free radii of every checked pair at q (compiled)."""
        return _self_distances_kernel(q, self._dh_d, self._dh_a, self._dh_alpha, self.arm.config.T_flange_gripper,
                                      self._shape_frame, self._start, self._end, self._pair_a, self._pair_b,
                                      self._pair_radii)

    def _self_distances_reference(self, q: np.ndarray) -> np.ndarray:
        """The same in numpy (the kernel's reference in the tests)."""
        start, end = self._segments_base(q)
        a, b = self._pair_a, self._pair_b
        return segment_distances(start[a], end[a], start[b], end[b]) - self._pair_radii

    # -- queries ---------------------------------------------------------------------------------
    def first_collision(self, q: np.ndarray) -> Collision | None:
        """The first collision found at joint angles ``q`` (7,) rad, or None if q is valid.

        Joint limits are not checked here (the planner samples within them).
        """
        q = np.asarray(q, dtype=np.float64)
        self.checks += 1
        p, arm, margin = self._p, self.arm, self.config.self_margin_m
        bound = self._self_distances(q)
        near = bound < margin
        hit = np.flatnonzero(near & self._pair_exact)
        if len(hit):
            k = hit[0]
            return Collision("self", self._names[self._pair_a[k]], self._names[self._pair_b[k]], float(bound[k]))
        arm.set_joints(q)
        for k in np.flatnonzero(near & ~self._pair_exact):
            a, b = self._pair_a[k], self._pair_b[k]
            points = p.getClosestPoints(arm.body, arm.body, margin, linkIndexA=self._pybullet_link[a],
                                        linkIndexB=self._pybullet_link[b], physicsClientId=arm.client)
            if points:
                return Collision("self", self._names[a], self._names[b], float(min(pt[8] for pt in points)))
        margin = self.config.obstacle_margin_m
        for body in self.obstacles:
            may_touch = body in self.gripper_may_touch
            for pt in p.getClosestPoints(arm.body, body, margin, physicsClientId=arm.client):
                link = pt[3]
                if link == -1 or (may_touch and link in self._gripper_link_indices):
                    continue
                name = next(n for n, i in arm.link_index.items() if i == link)
                return Collision("obstacle", name, f"body {body}", float(pt[8]))
        if self.attached:
            return self._attached_collision(q, margin)
        return None

    def _attached_collision(self, q: np.ndarray, margin: float) -> Collision | None:
        p, arm = self._p, self.arm
        T_world_gripper = arm.T_world_base @ fk_gripper(arm.config, q)
        for body, T_gripper_body in zip(self.attached, self._T_gripper_attached):
            T = T_world_gripper @ T_gripper_body
            p.resetBasePositionAndOrientation(body, T[:3, 3].tolist(), to_quat_xyzw(T).tolist(),
                                              physicsClientId=arm.client)
        for body in self.attached:
            for other in self.obstacles:
                if other in self.attached_may_touch:
                    continue
                points = p.getClosestPoints(body, other, margin, physicsClientId=arm.client)
                if points:
                    return Collision("attached", f"body {body}", f"body {other}", float(min(pt[8] for pt in points)))
            for pt in p.getClosestPoints(body, arm.body, margin, physicsClientId=arm.client):
                if pt[4] not in self._gripper_link_indices:
                    name = next(n for n, i in arm.link_index.items() if i == pt[4])
                    return Collision("attached", f"body {body}", name, float(pt[8]))
        return None

    @contextmanager
    def preserved_state(self) -> Iterator[None]:
        """Restore the arm joints and the attached bodies' poses and velocities on exit."""
        p, client = self._p, self.arm.client
        saved = [(b, p.getBasePositionAndOrientation(b, physicsClientId=client),
                  p.getBaseVelocity(b, physicsClientId=client)) for b in self.attached]
        with preserved_arm_state(self.arm):
            try:
                yield
            finally:
                for body, (position, quat), (linear, angular) in saved:
                    p.resetBasePositionAndOrientation(body, position, quat, physicsClientId=client)
                    p.resetBaseVelocity(body, linear, angular, physicsClientId=client)

    def is_valid(self, q: np.ndarray) -> bool:
        """True if ``q`` (7,) rad keeps every margin."""
        return self.first_collision(q) is None

    def first_collision_on_path(self, path: np.ndarray, *, max_step_rad: float) -> tuple[int, Collision] | None:
        """Check the (K, 7) piecewise-linear joint path with every joint moving at most
        ``max_step_rad`` between checked configurations; the first (segment index, collision) or None."""
        path = np.asarray(path, dtype=np.float64)
        for k in range(len(path) - 1):
            for q in densify_path(path[k:k + 2], max_step_rad=max_step_rad)[(0 if k == 0 else 1):]:
                hit = self.first_collision(q)
                if hit is not None:
                    return k, hit
        return None


def densify_path(path: np.ndarray, *, max_step_rad: float) -> np.ndarray:
    """(M, 7) the (K, 7) path with configurations inserted so that no joint moves more than
    ``max_step_rad`` between consecutive ones (the waypoints are kept)."""
    path = np.asarray(path, dtype=np.float64)
    if max_step_rad <= 0:
        raise ConfigError(f"densify_path: max_step_rad must be positive, got {max_step_rad}")
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:]):
        n = max(1, int(math.ceil(np.abs(b - a).max() / max_step_rad)))
        f = np.arange(1, n + 1)[:, None] / n
        out.append(a + f * (b - a))
    return np.concatenate(out)


def _trapezoid(distance: float, velocity: float, acceleration: float) -> float:
    """Duration of a rest-to-rest move of ``distance`` under velocity and acceleration limits."""
    if distance * acceleration >= velocity * velocity:
        return distance / velocity + velocity / acceleration
    return 2.0 * math.sqrt(distance / acceleration)


def _trapezoid_fraction(t: np.ndarray, duration: float, velocity: float, acceleration: float,
                        distance: float) -> np.ndarray:
    """Fraction (0..1) of ``distance`` covered at times ``t`` of the trapezoidal profile."""
    if distance <= 0.0:
        return np.ones_like(t)
    peak = min(velocity, math.sqrt(distance * acceleration))  # triangle when the cruise is never reached
    ramp = peak / acceleration
    s = np.where(t < ramp, 0.5 * acceleration * t**2,
                 np.where(t <= duration - ramp, 0.5 * acceleration * ramp**2 + peak * (t - ramp),
                          distance - 0.5 * acceleration * (duration - t) ** 2))
    return np.clip(s / distance, 0.0, 1.0)


def _timing_inputs(caller: str, path, joint_velocity_rad_s, joint_acceleration_rad_s2,
                   time_step_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(path (K, J), velocity (J,), acceleration (J,)) of :func:`time_path` / :func:`time_line`, checked."""
    path = np.asarray(path, dtype=np.float64) if path is not None else np.zeros((0, 0))
    if path.ndim != 2 or len(path) == 0:
        raise ConfigError(f"{caller}: needs a (K, joints) path with K >= 1, got shape {path.shape} (a failed "
                          f"plan has no path: check its success first)")
    width = path.shape[1]
    velocity = np.broadcast_to(np.asarray(joint_velocity_rad_s, dtype=np.float64), (width,))
    acceleration = np.broadcast_to(np.asarray(joint_acceleration_rad_s2, dtype=np.float64), (width,))
    if time_step_s <= 0 or np.any(velocity <= 0) or np.any(acceleration <= 0):
        raise ConfigError(f"{caller}: time_step_s, joint_velocity_rad_s and joint_acceleration_rad_s2 must be "
                          "positive")
    return path, velocity, acceleration


def time_path(path: np.ndarray, *, joint_velocity_rad_s: float | np.ndarray,
              joint_acceleration_rad_s2: float | np.ndarray, time_step_s: float) -> tuple[np.ndarray, np.ndarray]:
    """A (K, 7) joint path timed for execution: every segment a rest-to-rest move along the straight
    joint-space line (so exactly the path that was collision-checked), with a trapezoidal velocity
    profile shared by all joints, scaled to the joint that needs longest under its velocity and
    acceleration limits (rad/s, rad/s^2; scalars or (7,)).

    Returns ``(times_s (M,), q (M, 7))`` sampled every ``time_step_s`` (the simulation's step), the
    waypoints included; ``times_s[-1]`` is the duration. Stopping at each waypoint costs time but
    keeps the velocity continuous; shortcut paths have few waypoints.
    """
    path, velocity, acceleration = _timing_inputs("time_path", path, joint_velocity_rad_s,
                                                  joint_acceleration_rad_s2, time_step_s)
    times, qs, t0 = [np.zeros(1)], [path[:1]], 0.0
    for a, b in zip(path[:-1], path[1:]):
        delta = np.abs(b - a)
        durations = [_trapezoid(d, v, acc) if d > 0 else 0.0 for d, v, acc in zip(delta, velocity, acceleration)]
        slowest = int(np.argmax(durations))
        duration = durations[slowest]
        if duration <= 0.0:
            continue
        n = max(1, int(math.ceil(duration / time_step_s)))
        t = np.arange(1, n + 1) * (duration / n)
        f = _trapezoid_fraction(t, duration, velocity[slowest], acceleration[slowest], delta[slowest])
        times.append(t0 + t)
        qs.append(a + f[:, None] * (b - a))
        t0 += duration
    return np.concatenate(times), np.concatenate(qs)


def time_line(path: np.ndarray, *, joint_velocity_rad_s: float | np.ndarray,
              joint_acceleration_rad_s2: float | np.ndarray, time_step_s: float,
              length_m: float | None = None, max_speed_mps: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A (K, 7) path of :func:`linear_move` (waypoints evenly spaced along a straight gripper line) timed
    as one motion: a single trapezoidal profile over the waypoint index, the joints moving
    piecewise-linearly between waypoints, within the joint limits (rad/s, rad/s^2, scalars or (7,)) on
    every segment and, given the line's ``length_m``, within ``max_speed_mps`` along it.

    :func:`time_path` stops at every waypoint: on a 10 cm lift in 1 cm steps that is ten jolts at the
    joints' full acceleration, which shook a flat box pinched at its edges out of the fingers (it held
    through the grasp test's smooth 10 cm/s lift). Returns ``(times_s (M,), q (M, 7))`` like
    :func:`time_path`.
    """
    path, velocity, acceleration = _timing_inputs("time_line", path, joint_velocity_rad_s,
                                                  joint_acceleration_rad_s2, time_step_s)
    if (max_speed_mps is not None and max_speed_mps <= 0) or (length_m is not None and length_m < 0):
        raise ConfigError("time_line: max_speed_mps must be positive, length_m >= 0")
    segments = len(path) - 1
    if segments == 0:
        return np.zeros(1), path[:1].copy()
    # the path parameter u runs over waypoint indices 0..segments; a joint's rate is du/dt x its step
    steps = np.abs(np.diff(path, axis=0)).max(axis=0)  # (7,) largest step per joint, rad per unit u
    moving = steps > 0
    if not np.any(moving):
        return np.zeros(1), path[:1].copy()
    u_velocity = float(np.min(velocity[moving] / steps[moving]))
    u_acceleration = float(np.min(acceleration[moving] / steps[moving]))
    if max_speed_mps is not None and length_m:
        u_velocity = min(u_velocity, max_speed_mps * segments / length_m)
    duration = _trapezoid(float(segments), u_velocity, u_acceleration)
    n = max(1, int(math.ceil(duration / time_step_s)))
    t = np.arange(0, n + 1) * (duration / n)
    u = segments * _trapezoid_fraction(t, duration, u_velocity, u_acceleration, float(segments))
    k = np.minimum(np.floor(u).astype(int), segments - 1)
    f = (u - k)[:, None]
    return t, path[k] + f * (path[k + 1] - path[k])


# ---------------------------------------------------------------------------------- straight moves


@dataclass(frozen=True, eq=False)
class LinearMove:
    """Outcome of :func:`linear_move`.

    Attributes:
        success: the gripper follows the straight line to the goal, collision-free on the dense check.
        reason: ``"ok"``, ``"lost_line"`` (no joint solution within tolerance near the previous one:
            a joint limit or the workspace boundary), ``"discontinuous"`` (a step needs a joint jump
            larger than ``max_joint_step_rad``: a wrist flip through a singularity), ``"collision"``.
        path: (K, 7) joint waypoints from q_start, one per line sample (None on failure).
        fraction: the part of the line (0..1) that was followed before it failed (1 on success).
        collision: the collision for ``"collision"``.
        message: one line for people.
    """

    success: bool
    reason: str
    path: np.ndarray | None
    fraction: float
    collision: Collision | None
    message: str


def linear_move(checker: CollisionChecker, q_start: np.ndarray, T_world_goal: np.ndarray, *,
                step_m: float = 0.005, step_rad: float = math.radians(2.0), max_joint_step_rad: float = 0.2,
                recheck_step_rad: float = math.radians(0.5), ik: IKConfig | None = None) -> LinearMove:
    """Joint waypoints that move the gripper on a straight line (slerp for the rotation) from its pose
    at ``q_start`` to ``T_world_goal``: the approach from a pre-grasp to a grasp, or a lift.

    Each line sample (at most ``step_m`` / ``step_rad`` apart) is solved by damped least squares from
    the previous waypoint (so the arm moves continuously) and must be within the IK tolerances; the
    waypoints and the motion between them (``recheck_step_rad``) must be collision-free for
    ``checker`` (build it with ``gripper_may_touch`` for the object being grasped). The arm's state is
    restored afterwards.
    """
    from ..geometry import interpolate, invert, rotation_distance, translation_distance
    from .kinematics import refine_ik

    ik = ik or IKConfig()
    arm = checker.arm
    cfg = arm.config
    q = np.asarray(q_start, dtype=np.float64).reshape(N_JOINTS)
    T_world_start = arm.T_world_base @ fk_gripper(cfg, q)
    T_world_goal = np.asarray(T_world_goal, dtype=np.float64)
    n = max(1, int(math.ceil(max(translation_distance(T_world_start, T_world_goal) / step_m,
                                 rotation_distance(T_world_start, T_world_goal) / step_rad))))
    T_base_world = invert(arm.T_world_base)
    waypoints = [q]
    for k in range(1, n + 1):
        T_target = T_base_world @ interpolate(T_world_start, T_world_goal, k / n)
        q_next, position_error, orientation_error = refine_ik(cfg, waypoints[-1], T_target, ik=ik)
        fraction = (k - 1) / n
        if position_error > ik.position_tolerance_m or orientation_error > ik.orientation_tolerance_rad:
            return LinearMove(False, "lost_line", None, fraction, None,
                              f"no joint solution near the previous one at {100 * k / n:.0f} % of the line "
                              f"({1e3 * position_error:.1f} mm, {math.degrees(orientation_error):.1f} deg off)")
        jump = float(np.abs(q_next - waypoints[-1]).max())
        if jump > max_joint_step_rad:
            return LinearMove(False, "discontinuous", None, fraction, None,
                              f"a joint jumps {math.degrees(jump):.0f} deg at {100 * k / n:.0f} % of the line")
        waypoints.append(q_next)
    path = np.array(waypoints)
    with checker.preserved_state():
        hit = checker.first_collision_on_path(path, max_step_rad=recheck_step_rad)
    if hit is not None:
        segment, collision = hit
        return LinearMove(False, "collision", None, segment / n, collision,
                          f"{collision.link} hits {collision.other} at {100 * segment / n:.0f} % of the line")
    return LinearMove(True, "ok", path, 1.0, None, f"{n} steps along {translation_distance(T_world_start, T_world_goal):.3f} m")


# ---------------------------------------------------------------------------------------- planning


#: Path simplification choices of MotionConfig.simplify.
SIMPLIFIERS = ("shortcut", "max", "none")


@dataclass(frozen=True)
class MotionConfig:
    """Joint-space planning with OMPL's RRT-Connect.

    Attributes:
        max_checks: the planning budget, in state-validity checks of RRT-Connect (it stops at its first
            solution; OMPL asks between iterations, so a plan may overrun it by one iteration's checks).
            A count, not a time, so that whether a plan is found does not depend on the machine's speed
            or load; None: the time limit alone. 30000: ~4.5 s at the 6.0-6.8k checks/s measured on the
            pick cell at load 6.4 (the 5 s time limit this replaces).
        time_limit_s: wall-clock safety bound on planning (whichever comes first ends it). 30 s: far
            beyond ``max_checks`` on this machine even under load, so only a runaway search meets it.
        edge_step_rad: OMPL's motion-check resolution as a joint-space (Euclidean) distance between
            checked states; bounds every joint's step too. 0.02 rad (1.1 deg): with 1 cm margins a
            link 1 m from the joint moves 2 cm between checks at most, and the re-check below catches
            what falls between.
        range_rad: RRT-Connect's extension length (0: OMPL's default, 20 % of the space's extent).
        simplify: ``"shortcut"``: OMPL's reduceVertices then ropeShortcutPath; ``"max"``: OMPL's
            simplifyMax (shortcuts, vertex reduction, B-spline smoothing); ``"none"``. On the
            bench_motion wall / gate scenes (median of 10 seeds, docs/results/bench_motion.json)
            "shortcut" took 0.07 / 0.14 s for paths of 2.6 / 4.1 rad, "max" 0.18 / 0.61 s for
            3.1 / 4.6 rad. None of them takes a time limit, so a plan is deterministic.
        recheck_step_rad: dense re-check of the returned path: largest single-joint change between
            checked states (0.5 deg, finer than the planner's own edge checks).
        ik: inverse kinematics settings for :func:`plan_to_pose`.
    """

    max_checks: int | None = 30000
    time_limit_s: float = 30.0
    edge_step_rad: float = 0.02
    range_rad: float = 0.0
    simplify: str = "shortcut"
    recheck_step_rad: float = math.radians(0.5)
    ik: IKConfig = IKConfig()

    def __post_init__(self) -> None:
        if self.time_limit_s <= 0 or self.edge_step_rad <= 0 or self.recheck_step_rad <= 0 or self.range_rad < 0:
            raise ConfigError("MotionConfig: time_limit_s, edge_step_rad and recheck_step_rad must be > 0, "
                              "range_rad >= 0")
        if self.max_checks is not None and self.max_checks < 1:
            raise ConfigError(f"MotionConfig.max_checks must be >= 1 or None, got {self.max_checks}")
        if self.simplify not in SIMPLIFIERS:
            raise ConfigError(f"MotionConfig.simplify: {self.simplify!r} is not one of {', '.join(SIMPLIFIERS)}")


@dataclass(frozen=True, eq=False)
class MotionPlan:
    """Outcome of :func:`plan_motion` / :func:`plan_to_pose`.

    Attributes:
        success: ``path`` is collision-free on the dense re-check, from start to goal.
        reason: ``"ok"``, ``"no_ik"`` (no joint solution for the goal pose), ``"start_in_collision"``,
            ``"goal_in_collision"`` (the goal configuration, or every IK solution found, is in
            collision), ``"no_path"`` (none within the check budget or the time limit),
            ``"recheck_failed"`` (the planner's path collided on the dense re-check, simplified and raw
            alike).
        path: (K, 7) joint waypoints, rad (start first, goal last), or None; move linearly between them.
        q_goal: (7,) the goal configuration (from IK for :func:`plan_to_pose`) or None.
        path_length_rad: joint-space (Euclidean) length of ``path``; raw_path_length_rad: of the
            planner's path before simplification.
        planning_time_s / simplify_time_s / recheck_time_s / ik_time_s: wall times of the stages.
        checks: collision checks made (planner, simplifier, re-check).
        collision: the offending collision for the ``*_in_collision`` / ``recheck_failed`` reasons.
        ik: the IK result for :func:`plan_to_pose`.
        message: one line for people.
    """

    success: bool
    reason: str
    path: np.ndarray | None
    q_goal: np.ndarray | None
    path_length_rad: float
    raw_path_length_rad: float
    planning_time_s: float
    simplify_time_s: float
    recheck_time_s: float
    ik_time_s: float
    checks: int
    collision: Collision | None
    ik: IKResult | None
    message: str


def _path_length(path: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) if len(path) > 1 else 0.0


def _require_ompl():
    try:
        from ompl import base as ob
        from ompl import geometric as og
    except ImportError as exc:
        raise VelvetError("motion planning needs OMPL's Python bindings: pip install ompl==2.0.1") from exc
    return ob, og


def _seed_ompl(seed: int) -> None:
    from ompl import util as ou

    # OMPL derives every sampler's and simplifier's RNG from one process-wide seed generator; seeding
    # it before building the planner makes the plan reproducible. OMPL logs an error when it is
    # seeded after random numbers were drawn, but restarts the generator all the same (checked in
    # tests/execution/test_motion.py: the same seed gives the same path twice in one process).
    ou.setLogLevel(ou.LOG_NONE)
    ou.RNG.setSeed(int(seed) + 1)  # OMPL treats seed 0 as "pick one from the clock"


def _failed(reason: str, message: str, *, checks: int, collision: Collision | None = None,
            q_goal: np.ndarray | None = None, ik: IKResult | None = None, planning_time_s: float = 0.0) -> MotionPlan:
    log.info("motion plan failed (%s): %s", reason, message)
    return MotionPlan(False, reason, None, q_goal, math.nan, math.nan, planning_time_s, 0.0, 0.0,
                      0.0 if ik is None else ik.time_s, checks, collision, ik, message)


def plan_motion(checker: CollisionChecker, q_start: np.ndarray, q_goal: np.ndarray, *, seed: int,
                config: MotionConfig | None = None) -> MotionPlan:
    """A collision-free joint path from ``q_start`` to ``q_goal`` ((7,) rad each) by RRT-Connect.

    The arm's joint state in the pybullet client is restored afterwards.
    """
    ob, og = _require_ompl()
    config = config or MotionConfig()
    arm = checker.arm
    lower, upper = arm.config.lower, arm.config.upper
    q_start = np.asarray(q_start, dtype=np.float64).reshape(N_JOINTS)
    q_goal = np.asarray(q_goal, dtype=np.float64).reshape(N_JOINTS)
    checks0 = checker.checks
    for name, q in (("start", q_start), ("goal", q_goal)):
        if np.any(q < lower - 1e-9) or np.any(q > upper + 1e-9):
            raise ConfigError(f"plan_motion: the {name} configuration {np.round(q, 4).tolist()} is outside the "
                              f"joint limits; clip it or solve IK again")
    with checker.preserved_state():
        hit = checker.first_collision(q_start)
        if hit is not None:
            return _failed("start_in_collision", f"the start configuration collides ({hit.link} with {hit.other})",
                           checks=checker.checks - checks0, collision=hit, q_goal=q_goal)
        hit = checker.first_collision(q_goal)
        if hit is not None:
            return _failed("goal_in_collision", f"the goal configuration collides ({hit.link} with {hit.other})",
                           checks=checker.checks - checks0, collision=hit, q_goal=q_goal)

        _seed_ompl(seed)
        space = ob.RealVectorStateSpace(N_JOINTS)
        bounds = ob.RealVectorBounds(N_JOINTS)
        for i in range(N_JOINTS):
            bounds.setLow(i, float(lower[i]))
            bounds.setHigh(i, float(upper[i]))
        space.setBounds(bounds)
        setup = og.SimpleSetup(space)
        buffer = np.empty(N_JOINTS)

        def valid(state) -> bool:
            for i in range(N_JOINTS):
                buffer[i] = state[i]
            return checker.first_collision(buffer) is None

        setup.setStateValidityChecker(valid)
        info = setup.getSpaceInformation()
        info.setStateValidityCheckingResolution(config.edge_step_rad / space.getMaximumExtent())
        planner = og.RRTConnect(info)
        if config.range_rad > 0:
            planner.setRange(config.range_rad)
        setup.setPlanner(planner)
        start_state, goal_state = space.allocState(), space.allocState()
        for i in range(N_JOINTS):
            start_state[i], goal_state[i] = float(q_start[i]), float(q_goal[i])
        setup.setStartAndGoalStates(start_state, goal_state)
        t0 = time.perf_counter()
        budget = ob.timedPlannerTerminationCondition(config.time_limit_s)
        if config.max_checks is not None:
            planning_checks0, limit = checker.checks, config.max_checks
            budget = ob.plannerOrTerminationCondition(
                ob.PlannerTerminationCondition(lambda: checker.checks - planning_checks0 >= limit), budget)
        status = setup.solve(budget)
        planning_time = time.perf_counter() - t0
        if not setup.haveExactSolutionPath():
            spent = checker.checks - checks0
            within = f"{config.max_checks} checks" if config.max_checks is not None and \
                planning_time < config.time_limit_s else f"{config.time_limit_s:g} s"
            return _failed("no_path", f"RRT-Connect found no path within {within} ({spent} checks, "
                           f"{planning_time:.2f} s; {status})", checks=spent, q_goal=q_goal,
                           planning_time_s=planning_time)

        def states(path) -> np.ndarray:
            return np.array([[path.getState(k)[i] for i in range(N_JOINTS)] for k in range(path.getStateCount())])

        solution = setup.getSolutionPath()
        raw = states(solution)
        simplify_time = 0.0
        candidates = [raw]
        if config.simplify != "none":
            t0 = time.perf_counter()
            simplifier = og.PathSimplifier(info)
            if config.simplify == "max":
                simplifier.simplifyMax(solution)
            else:
                simplifier.reduceVertices(solution)
                simplifier.ropeShortcutPath(solution)
            simplify_time = time.perf_counter() - t0
            candidates.insert(0, states(solution))
        t0 = time.perf_counter()
        for path in candidates:
            path[0], path[-1] = q_start, q_goal  # exact end points (OMPL stores them in double anyway)
            hit = checker.first_collision_on_path(path, max_step_rad=config.recheck_step_rad)
            if hit is None:
                recheck_time = time.perf_counter() - t0
                return MotionPlan(True, "ok", path, q_goal, _path_length(path), _path_length(raw), planning_time,
                                  simplify_time, recheck_time, 0.0, checker.checks - checks0, None, None,
                                  f"{len(path)} waypoints, {_path_length(path):.2f} rad in {planning_time:.3f} s")
            log.warning("motion plan: path of %d waypoints collides on the dense re-check at segment %d (%s with %s)",
                        len(path), hit[0], hit[1].link, hit[1].other)
        recheck_time = time.perf_counter() - t0
    return MotionPlan(False, "recheck_failed", None, q_goal, math.nan, _path_length(raw), planning_time, simplify_time,
                      recheck_time, 0.0, checker.checks - checks0, hit[1], None,
                      f"the planned path collides on the dense re-check ({hit[1].link} with {hit[1].other})")


def plan_to_pose(checker: CollisionChecker, q_start: np.ndarray, T_world_gripper: np.ndarray, *,
                 rng: np.random.Generator, seed: int, config: MotionConfig | None = None,
                 try_twin: bool = True) -> MotionPlan:
    """IK for the gripper pose ``T_world_gripper`` (collision-free solutions only, the twin under the
    gripper's half-turn symmetry too, the one with the smaller wrist rotation first), then
    :func:`plan_motion` from ``q_start`` to it."""
    config = config or MotionConfig()
    arm = checker.arm
    q_start = np.asarray(q_start, dtype=np.float64)
    R_world_current = arm.T_world_base[:3, :3] @ fk_gripper(arm.config, q_start)[:3, :3]
    targets = grasp_twins(T_world_gripper, R_world_current) if try_twin else np.asarray(T_world_gripper)[None]
    start = time.perf_counter()
    results = []
    with checker.preserved_state():
        for target in targets:
            result = solve_ik(arm, target, rng=rng, config=config.ik, q_seed=q_start, is_valid=checker.is_valid)
            results.append(result)
            if result.success:
                break
        invalid = [r for r in results if r.reason == "invalid"]
        hit = checker.first_collision(invalid[0].q) if invalid and not results[-1].success else None
    ik_time = time.perf_counter() - start
    best = next((r for r in results if r.success), None)
    if best is None:
        if invalid:
            plan = _failed("goal_in_collision", "every IK solution found for the pose is in collision: "
                           + invalid[0].message, checks=0, collision=hit, ik=invalid[0])
        else:
            plan = _failed("no_ik", "no joint solution for the pose: " + results[0].message, checks=0,
                           ik=results[0])
        return _with_ik_time(plan, ik_time)
    plan = plan_motion(checker, q_start, best.q, seed=seed, config=config)
    return MotionPlan(plan.success, plan.reason, plan.path, best.q, plan.path_length_rad, plan.raw_path_length_rad,
                      plan.planning_time_s, plan.simplify_time_s, plan.recheck_time_s, ik_time, plan.checks,
                      plan.collision, best, plan.message)


def _with_ik_time(plan: MotionPlan, ik_time: float) -> MotionPlan:
    from dataclasses import replace

    return replace(plan, ik_time_s=ik_time)
