#!/usr/bin/env python
"""Benchmark the arm's inverse kinematics, collision checking and RRT-Connect planning.

IK, on the same targets: --ik-targets gripper poses from uniformly random joint angles within the
limits (reachable by construction), each solved
  - by velvet's ``solve_ik`` (pybullet IK iterated from the caller's seed, then random restarts,
    damped-least-squares refinement on the DH kinematics, verified by forward kinematics);
  - by one plain ``calculateInverseKinematics`` call (what a pybullet user writes first);
  - by that call iterated 3 times with resetJointState from the same single seed (NOTES.md's recipe),
all starting from the middle of the joint ranges. A solution counts when the DH forward kinematics
puts the gripper within 1 mm / 0.5 deg of the target with every joint inside its limits. Also: the
time velvet takes to report poses it cannot reach (wrist centre below the shoulder, 0.6 m away).

Collision checks per second on --checks random configurations in a scene of a table and three
boxes, velvet's CollisionChecker against the same test written with pybullet alone (seven
resetJointState calls, one getClosestPoints per checked link pair and per obstacle, same margins
and pairs), with the fraction of configurations on which the two agree.

RRT-Connect (OMPL 2.0.1) around obstacles: the wall scene of tests/execution/test_motion.py and a
two-box gate, --plan-seeds seeds each, with velvet's default simplification ("shortcut": OMPL's
reduceVertices + ropeShortcutPath) and with OMPL's simplifyMax: success, planning / simplification /
dense re-check times, collision checks, path lengths before and after simplification.

Top-down reach: gripper poses pointing straight down (palm 0.15 m above the table the base stands on)
at 0.3-0.8 m from the base, reached by collision-free IK or not.

    .venv/bin/python scripts/bench_motion.py --out docs/results/bench_motion.json
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
POSITION_TOLERANCE_M = 1e-3
ORIENTATION_TOLERANCE_RAD = math.radians(0.5)
Q_MIDDLE = np.array([0.0, -0.6, 0.0, -1.6, 0.0, -(math.pi - 2.2), 0.0])


def _stats(values) -> dict:
    v = np.asarray(values, dtype=np.float64)
    if len(v) == 0:
        return {"n": 0}
    return {"n": int(len(v)), "median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
            "max": float(v.max()), "mean": float(v.mean())}


def _box(p, client: int, half, position) -> int:
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half), physicsClientId=client)
    return p.createMultiBody(0, shape, basePosition=list(position), physicsClientId=client)


def _pose_reached(config, q, T_base_target) -> bool:
    """The DH forward kinematics of q puts the gripper within tolerance of the target."""
    from velvet.execution.kinematics import fk_gripper, pose_error

    _, position_error, orientation_error = pose_error(T_base_target, fk_gripper(config, q))
    return position_error <= POSITION_TOLERANCE_M and orientation_error <= ORIENTATION_TOLERANCE_RAD


def _reached(config, q, T_base_target) -> bool:
    """Within tolerance and every joint inside its limits."""
    inside = np.all(q >= config.lower) and np.all(q <= config.upper)
    return bool(inside) and _pose_reached(config, q, T_base_target)


def bench_ik(p, n_targets: int, seed: int) -> dict:
    from velvet.execution.arm import load_robot
    from velvet.execution.kinematics import (_arm_dof_indices, fk_gripper, pybullet_ik_once, solve_ik)
    from velvet.geometry import to_quat_xyzw

    client = p.connect(p.DIRECT)
    try:
        arm = load_robot(client)
        cfg = arm.config
        rng = np.random.default_rng(seed)
        targets = [fk_gripper(cfg, q) for q in rng.uniform(cfg.lower, cfg.upper, size=(n_targets, 7))]
        q_seed = 0.5 * (cfg.lower + cfg.upper)
        dofs = _arm_dof_indices(arm)
        out = {}
        # velvet
        times, seeds, ok = [], [], 0
        for T in targets:
            t0 = time.perf_counter()
            result = solve_ik(arm, T, rng=rng, q_seed=q_seed)
            times.append(time.perf_counter() - t0)
            seeds.append(result.seeds)
            ok += bool(result.success) and _reached(cfg, result.q, T)
        out["velvet_solve_ik"] = {"success": ok, "of": n_targets, "rate": ok / n_targets, "time_s": _stats(times),
                                  "seeds_used": _stats(seeds)}
        # plain pybullet, one call
        times, ok, ok_ignoring_limits = [], 0, 0
        for T in targets:
            t0 = time.perf_counter()
            q = pybullet_ik_once(arm, T, q_seed)
            times.append(time.perf_counter() - t0)
            ok += _reached(cfg, q, T)
            ok_ignoring_limits += _pose_reached(cfg, q, T)
        out["pybullet_single_call"] = {"success": ok, "of": n_targets, "rate": ok / n_targets,
                                       "success_ignoring_limits": ok_ignoring_limits, "time_s": _stats(times)}
        # pybullet iterated from the same single seed
        times, ok = [], 0
        for T in targets:
            t0 = time.perf_counter()
            arm.set_joints(q_seed)
            for _ in range(3):
                q = np.array(p.calculateInverseKinematics(arm.body, arm.gripper_link, T[:3, 3].tolist(),
                                                          to_quat_xyzw(T).tolist(), maxNumIterations=100,
                                                          residualThreshold=1e-5, physicsClientId=client))[dofs]
                arm.set_joints(q)
            times.append(time.perf_counter() - t0)
            ok += _reached(cfg, q, T)
        out["pybullet_iterated_single_seed"] = {"success": ok, "of": n_targets, "rate": ok / n_targets,
                                                "time_s": _stats(times)}
        # unreachable: wrist centre 0.6 m straight below the shoulder, random rotations about z
        times, reasons = [], {}
        for yaw in np.linspace(0.0, 2 * math.pi, 10, endpoint=False):
            c, s = math.cos(yaw), math.sin(yaw)
            T_flange = np.diag([1.0, -1.0, -1.0, 1.0])
            T_flange[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ T_flange[:3, :3]
            T_flange[:3, 3] = (0.0, 0.0, cfg.shoulder_height_m - 0.6) + cfg.flange_m * T_flange[:3, 2]
            t0 = time.perf_counter()
            result = solve_ik(arm, T_flange @ cfg.T_flange_gripper, rng=rng)
            times.append(time.perf_counter() - t0)
            reasons[result.reason] = reasons.get(result.reason, 0) + 1
        out["velvet_unreachable_below_shoulder"] = {"reasons": reasons, "time_s": _stats(times)}
        return out
    finally:
        p.disconnect(client)


def _scene(p, client: int, kind: str):
    from velvet.execution.kinematics import fk_gripper
    from velvet.execution.arm import ArmConfig

    cfg = ArmConfig()
    table = _box(p, client, (0.8, 0.8, 0.02), (0.3, 0.0, -0.02))
    if kind == "wall":
        obstacles = [_box(p, client, (0.05, 0.03, 0.2), fk_gripper(cfg, Q_MIDDLE)[:3, 3] + (0.0, 0.0, -0.1))]
    elif kind == "gate":
        # Two posts either side of the straight sweep and a lintel above it: the detour is narrow.
        centre = fk_gripper(cfg, Q_MIDDLE)[:3, 3]
        obstacles = [_box(p, client, (0.04, 0.04, 0.25), centre + (0.0, 0.0, -0.05)),
                     _box(p, client, (0.25, 0.04, 0.03), centre + (0.0, 0.0, 0.45))]
    else:  # clutter for the checks benchmark
        obstacles = [_box(p, client, (0.05, 0.05, 0.1), (0.5, 0.2, 0.1)), _box(p, client, (0.08, 0.04, 0.06), (0.55, -0.2, 0.06)),
                     _box(p, client, (0.03, 0.03, 0.15), (0.35, 0.0, 0.15))]
    return [table, *obstacles]


def bench_checks(p, n_checks: int, seed: int) -> dict:
    from velvet.execution.arm import load_robot
    from velvet.execution.motion import CollisionChecker

    client = p.connect(p.DIRECT)
    try:
        arm = load_robot(client)
        bodies = _scene(p, client, "clutter")
        checker = CollisionChecker(arm, obstacles=bodies)
        cfg = arm.config
        Q = np.random.default_rng(seed).uniform(cfg.lower, cfg.upper, size=(n_checks, 7))
        checker.first_collision(Q[0])  # load the compiled kernel outside the timing
        t0 = time.perf_counter()
        velvet = [checker.is_valid(q) for q in Q]
        velvet_s = time.perf_counter() - t0
        # Peer: the same test with pybullet alone.
        pairs = [(checker._pybullet_link[a], checker._pybullet_link[b]) for a, b in zip(checker._pair_a, checker._pair_b)]
        self_margin, obstacle_margin = checker.config.self_margin_m, checker.config.obstacle_margin_m

        def peer_valid(q) -> bool:
            for j, v in zip(arm.arm_joints, q):
                p.resetJointState(arm.body, j, float(v), physicsClientId=client)
            for a, b in pairs:
                if p.getClosestPoints(arm.body, arm.body, self_margin, linkIndexA=a, linkIndexB=b, physicsClientId=client):
                    return False
            for body in bodies:
                if any(pt[3] != -1 for pt in p.getClosestPoints(arm.body, body, obstacle_margin, physicsClientId=client)):
                    return False
            return True

        t0 = time.perf_counter()
        peer = [peer_valid(q) for q in Q]
        peer_s = time.perf_counter() - t0
        agree = float(np.mean(np.array(velvet) == np.array(peer)))
        return {"configurations": n_checks, "obstacle_bodies": len(bodies), "self_pairs": len(pairs),
                "valid_fraction": float(np.mean(velvet)),
                "velvet_checks_per_s": n_checks / velvet_s, "pybullet_only_checks_per_s": n_checks / peer_s,
                "speedup": peer_s / velvet_s, "decisions_agree_fraction": agree}
    finally:
        p.disconnect(client)


def bench_planning(p, seeds: int) -> dict:
    from velvet.execution.arm import load_robot
    from velvet.execution.motion import CollisionChecker, MotionConfig, plan_motion

    out = {}
    for kind, simplify in (("wall", "shortcut"), ("gate", "shortcut"), ("wall", "max"), ("gate", "max")):
        client = p.connect(p.DIRECT)
        try:
            arm = load_robot(client)
            checker = CollisionChecker(arm, obstacles=_scene(p, client, kind))
            q_start = Q_MIDDLE + np.array([-0.8, 0, 0, 0, 0, 0, 0])
            q_goal = Q_MIDDLE + np.array([0.8, 0, 0, 0, 0, 0, 0])
            straight_blocked = checker.first_collision_on_path(np.stack([q_start, q_goal]),
                                                               max_step_rad=math.radians(0.5)) is not None
            rows = []
            for seed in range(seeds):
                t0 = time.perf_counter()
                plan = plan_motion(checker, q_start, q_goal, seed=seed, config=MotionConfig(simplify=simplify))
                rows.append({"seed": seed, "success": plan.success, "reason": plan.reason,
                             "total_s": time.perf_counter() - t0, "planning_s": plan.planning_time_s,
                             "simplify_s": plan.simplify_time_s, "recheck_s": plan.recheck_time_s,
                             "checks": plan.checks, "raw_length_rad": plan.raw_path_length_rad,
                             "length_rad": plan.path_length_rad,
                             "waypoints": None if plan.path is None else len(plan.path)})
            ok = [r for r in rows if r["success"]]
            out[f"{kind}_simplify_{simplify}"] = {"straight_line_blocked": straight_blocked, "success": len(ok), "of": seeds,
                         "total_s": _stats([r["total_s"] for r in rows]),
                         "planning_s": _stats([r["planning_s"] for r in rows]),
                         "simplify_s": _stats([r["simplify_s"] for r in ok]),
                         "recheck_s": _stats([r["recheck_s"] for r in ok]),
                         "checks": _stats([r["checks"] for r in rows]),
                         "raw_length_rad": _stats([r["raw_length_rad"] for r in ok]),
                         "length_rad": _stats([r["length_rad"] for r in ok]),
                         "straight_line_length_rad": float(np.linalg.norm(q_goal - q_start)), "runs": rows}
        finally:
            p.disconnect(client)
    return out


def bench_top_down_reach(p, seed: int) -> dict:
    """Which top-down gripper poses over a table the arm reaches (collision-free IK), with its base on
    the table top: by horizontal distance from the base, palm centre 0.15 m above the table, 12
    directions around the base x 2 closing directions each."""
    from velvet.execution.arm import load_robot
    from velvet.execution.kinematics import IKConfig, solve_ik
    from velvet.execution.motion import CollisionChecker

    client = p.connect(p.DIRECT)
    try:
        arm = load_robot(client)
        table = _box(p, client, (1.5, 1.5, 0.02), (0.0, 0.0, -0.02))
        checker = CollisionChecker(arm, obstacles=[table])
        rng = np.random.default_rng(seed)
        palm_height_m = 0.15
        rows = {}
        for r in (0.3, 0.4, 0.5, 0.6, 0.7, 0.8):
            ok, n, times = 0, 0, []
            for heading in np.linspace(0.0, 2 * math.pi, 12, endpoint=False):
                for yaw in (heading, heading + math.pi / 2):
                    x_axis = np.array([math.cos(yaw), math.sin(yaw), 0.0])
                    y_axis = np.array([0.0, 0.0, -1.0])  # approach straight down
                    T = np.eye(4)
                    T[:3, 0], T[:3, 1], T[:3, 2] = x_axis, y_axis, np.cross(x_axis, y_axis)
                    T[:3, 3] = (r * math.cos(heading), r * math.sin(heading), palm_height_m)
                    t0 = time.perf_counter()
                    result = solve_ik(arm, T, rng=rng, is_valid=checker.is_valid, config=IKConfig(restarts=10))
                    times.append(time.perf_counter() - t0)
                    ok += result.success
                    n += 1
            rows[f"{r:.1f}"] = {"reached": ok, "of": n, "time_s": _stats(times)}
        return {"palm_height_m": palm_height_m, "by_horizontal_distance_m": rows}
    finally:
        p.disconnect(client)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "results" / "bench_motion.json")
    parser.add_argument("--ik-targets", type=int, default=200)
    parser.add_argument("--checks", type=int, default=5000)
    parser.add_argument("--plan-seeds", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    import ompl
    import pybullet as p

    from velvet.fileio import atomic_write_json

    results = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                           "pybullet_api": p.getAPIVersion(), "ompl": getattr(ompl, "__version__", "2.0.1 (wheel)"),
                           "load_average_start": os.getloadavg()},
               "tolerances": {"position_m": POSITION_TOLERANCE_M, "orientation_deg": math.degrees(ORIENTATION_TOLERANCE_RAD)}}
    t0 = time.perf_counter()
    results["ik"] = bench_ik(p, args.ik_targets, args.seed)
    results["ik"]["load_average_after"] = os.getloadavg()
    results["collision_checks"] = bench_checks(p, args.checks, args.seed)
    results["collision_checks"]["load_average_after"] = os.getloadavg()
    results["top_down_reach"] = bench_top_down_reach(p, args.seed)
    results["planning"] = bench_planning(p, args.plan_seeds)
    results["planning"]["load_average_after"] = os.getloadavg()
    results["machine"]["load_average_end"] = os.getloadavg()
    results["machine"]["wall_s"] = time.perf_counter() - t0
    atomic_write_json(args.out, results)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
