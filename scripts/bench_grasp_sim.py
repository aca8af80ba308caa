#!/usr/bin/env python
"""Speed and accuracy of the simulated Velvet Fingers and the grasp-outcome test.

Measured in one run:
- the grasp-outcome test (velvet.execution.grasp_test.grasp_outcome) of a hand-placed pinch on the
  14 cm ball from above (alpha 0.9, fingertips 2 cm above the centre), default settings: outcome,
  slip, simulated vs wall-clock time (median of --repeat runs);
- the same test as a user of pybullet would set it up first: pybullet's default 50 solver
  iterations and the mesh's full convex hull (8 066 vertices) as the collision shape;
- the same pinch with pull-in on (its routine runs until one of the 2015 driver's stop criteria);
- belt speed: a box pressed onto the open finger's proximal belt rides it for 0.5 s (the set-up of
  tests/execution/test_gripper_sim.py); its speed along the phalanx vs the 60 mm/s belt speed;
- with --planned N: N mixed grasps planned (velvet.grasping.planner, seed 0) on the ball and the flat
  box, each tested: how many hold per flavour, and the failure reasons (a first look for issue 15;
  scripts/eval_grasps.py is the planner's evaluation).

    .venv/bin/python scripts/bench_grasp_sim.py --out docs/results/bench_grasp_sim.json
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import numpy as np
import pybullet

from velvet.datasets.synth.objects import make_object
from velvet.execution.config import BeltMode, GraspTestConfig, GripperSimConfig, ObjectConfig, WorldConfig
from velvet.execution.grasp_test import grasp_outcome
from velvet.execution.gripper_sim import add_floating_gripper
from velvet.execution.world import SimWorld
from velvet.fileio import atomic_write_json
from velvet.geometry import from_rotvec, invert
from velvet.grasping.gripper import VelvetFingersModel, link_frames

MODEL = VelvetFingersModel()
R_FROM_ABOVE = np.column_stack([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def pinch_from_above(alpha: float, tip_height_m: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R_FROM_ABOVE
    T[:3, 3] = [0.0, 0.0, tip_height_m + MODEL.joint_y_m + MODEL.finger_length_m * math.sin(alpha)]
    return T


def run_outcomes(mesh, T, alpha, config, repeat: int) -> dict:
    runs = [grasp_outcome(mesh, T, alpha, config=config, name="ball") for _ in range(repeat)]
    first = runs[0]
    wall = [r.wall_time_s for r in runs]
    return {
        "success": first.success, "reason": first.reason, "slip_m": first.slip_m, "slip_rad": first.slip_rad,
        "alpha_after_grasp_rad": first.alpha_rad, "distal_after_grasp_rad": list(first.distal_rad),
        "pull_in": None if first.pull_in is None else {"stop_reason": first.pull_in.stop_reason,
                                                       "duration_s": first.pull_in.duration_s},
        "contacts_end": list(first.contacts_end.links), "sim_time_s": first.sim_time_s,
        "wall_time_s": wall, "wall_time_median_s": statistics.median(wall),
        "realtime_factor_median": first.sim_time_s / statistics.median(wall),
        "identical_outcomes": all(r.slip_m == first.slip_m for r in runs),
    }


def belt_speed(duration_s: float = 0.5, press_n: float = 10.0) -> dict:
    T_world_gripper = from_rotvec([math.pi / 2, 0.0, 0.0], [0.0, 0.0, 1.0])
    with SimWorld(table=False) as world:
        gripper, _ = add_floating_gripper(world, T_world_gripper, 0.0)
        T_belt = link_frames(MODEL, 0.0)["finger_plus_proximal"]
        half = (0.01, 0.01, 0.02)
        centre = T_belt @ np.array([0.055, MODEL.belt_inset_m + half[1] + 0.0005, 0.0, 1.0])
        b = world.bullet
        box = b.createMultiBody(0.5, b.createCollisionShape(pybullet.GEOM_BOX, halfExtents=list(half)),
                                basePosition=list((T_world_gripper @ centre)[:3]))
        b.changeDynamics(box, -1, lateralFriction=world.contact.object_friction,
                         contactStiffness=world.contact.contact_stiffness_npm,
                         contactDamping=world.contact.contact_damping_nspm)
        gripper.hold_opening()

        def step(n):
            for _ in range(n):
                b.applyExternalForce(box, -1, [0.0, 0.0, -press_n], [0.0, 0.0, 0.0], pybullet.LINK_FRAME)
                world.step()

        def along():
            return (invert(T_world_gripper @ T_belt) @ world.body_pose(box))[0, 3]

        step(world.steps_for(0.3))
        gripper.set_belts(BeltMode.DRIVE)
        step(world.steps_for(0.05))
        start, samples = along(), []
        window = world.steps_for(0.05)
        for _ in range(int(round(duration_s / 0.05))):
            before = along()
            step(window)
            samples.append((before - along()) / (window * world.time_step_s))
        moved = start - along()
    target = GripperSimConfig().belt_speed_mps
    return {"belt_speed_mps": target, "mean_speed_mps": moved / duration_s,
            "relative_error": moved / duration_s / target - 1.0, "travel_m": moved,
            "speed_per_50ms_min_max_mps": [min(samples), max(samples)]}


def planned(names: list[str], count: int) -> dict:
    from velvet.grasping.planner import plan_grasps

    out = {}
    for name in names:
        mesh, _ = make_object(name)
        started = time.perf_counter()
        result = plan_grasps(mesh, "mixed", rng=np.random.default_rng(0), count=count, name=name, nthreads=1)
        plan_s = time.perf_counter() - started
        per_flavour: dict = {}
        for grasp in sorted(result.grasps, key=lambda g: g.energy):
            outcome = grasp_outcome(mesh, grasp.T_object_gripper, grasp.alpha_rad, name=name)
            entry = per_flavour.setdefault(grasp.flavour, {"tested": 0, "held": 0, "reasons": {}, "sim_s": 0.0,
                                                           "wall_s": 0.0})
            entry["tested"] += 1
            entry["held"] += int(outcome.success)
            entry["sim_s"] += outcome.sim_time_s
            entry["wall_s"] += outcome.wall_time_s
            if not outcome.success:
                key = outcome.reason.split(" during ")[-1] if "slipped" in outcome.reason or "rotated" in outcome.reason \
                    else outcome.reason
                key = f"slipped/rotated during {key}" if key in ("lift", "hold", "shake") else key
                entry["reasons"][key] = entry["reasons"].get(key, 0) + 1
        out[name] = {"planning_s": plan_s, "flavours": per_flavour}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--planned", type=int, default=0, help="also test this many planned grasps per object")
    args = parser.parse_args()
    mesh, _ = make_object("ball")
    alpha, tip = 0.9, 0.09
    T = pinch_from_above(alpha, tip)
    load_before = os.getloadavg()
    started = time.perf_counter()
    ours = run_outcomes(mesh, T, alpha, GraspTestConfig(), args.repeat)
    naive_config = GraspTestConfig(world=WorldConfig(solver_iterations=50),
                                   objects=ObjectConfig(max_hull_vertices=10 ** 6))
    naive = run_outcomes(mesh, T, alpha, naive_config, 1)
    pull_in = run_outcomes(mesh, T, alpha, GraspTestConfig(pull_in=True), 1)
    belt = belt_speed()
    planned_result = planned(["ball", "box_flat"], args.planned) if args.planned else None
    result = {
        "what": "grasp-outcome test of a hand-placed pinch on the 14 cm ball (alpha 0.9, fingertips 2 cm above "
                "its centre) and belt speed on a pressed box",
        "grasp": {"T_object_gripper": T.tolist(), "alpha_rad": alpha},
        "ours_default": ours,
        "pybullet_defaults_full_hull_50_iterations": naive,
        "ours_with_pull_in": pull_in,
        "belt": belt,
        "planned_grasps_seed0": planned_result,
        "load_average_before": list(load_before), "load_average_after": list(os.getloadavg()),
        "cpu_count": os.cpu_count(), "total_wall_s": time.perf_counter() - started,
    }
    atomic_write_json(args.out, result)
    print(f"ours: {ours['success']} slip {ours['slip_m'] * 1000:.1f} mm, {ours['realtime_factor_median']:.1f}x real time; "
          f"pybullet defaults: {naive['success']} {naive['realtime_factor_median']:.1f}x; "
          f"pull-in: {pull_in['success']} ({pull_in['pull_in']}); belt {belt['mean_speed_mps'] * 1000:.1f} mm/s")


if __name__ == "__main__":
    main()
