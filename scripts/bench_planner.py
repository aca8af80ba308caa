#!/usr/bin/env python
"""Benchmark the grasp planner: 400 grasps per object per flavour, side by side with a peer.

For each object (a 20 480-triangle sphere of 4 cm radius, "the ball", and the scanned YCB sugar box,
16 384 triangles) and each flavour, plan --count grasps with velvet's batched annealing and report
wall time (and process CPU time: the machine is shared, see the load averages), annealing steps/s,
energy evaluations/s and closest-point queries/s. Two velvet paths run side by side:

- ``velvet_grid_pruned`` (the default PlannerConfig): the annealing's energy reads closest points
  from the object's signed-distance grid, chains are pruned early (PlannerConfig.prune) and the
  streaming annealer keeps its slots full; every returned grasp's energy is recomputed with open3d.
- ``velvet_exact_unpruned``: the same code with energy_model="exact" (open3d closest points at every
  step, the previous behaviour) and no pruning.

The peer a user would reach for instead is scipy.optimize.dual_annealing run chain by chain on the
same (exact) energy and legality (illegal states get a large energy); it is run for a few chains
only and extrapolated per grasp. Goal (issue 6): <= 20 s per object per flavour on 2 cores.

    .venv/bin/python scripts/bench_planner.py --out out/bench_planner.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
REALDATA = Path(os.environ.get("VELVET_REALDATA", REPO.parent / "shared" / "realdata"))
GOAL_S = 20.0


def load_objects():
    import trimesh

    from velvet.mesh import Mesh

    def on_table(tm):
        v = np.asarray(tm.vertices, dtype=np.float64)
        return Mesh(v - [v[:, 0].mean(), v[:, 1].mean(), v[:, 2].min()], np.asarray(tm.faces))

    objects = {"sphere_20k": on_table(trimesh.creation.icosphere(subdivisions=5, radius=0.04))}
    ycb = REALDATA / "ycb-meshes/ycb/meshes/004_sugar_box_textured.obj"
    if ycb.exists():
        objects["ycb_004_sugar_box"] = on_table(trimesh.load(str(ycb), force="mesh"))
    return objects


def bench_velvet(geometry, flavour, count, config, seed):
    from velvet.grasping.planner import plan_grasps

    queries_before = geometry.closest_point_queries
    load_before = os.getloadavg()[0]
    cpu_started = time.process_time()
    started = time.perf_counter()
    result = plan_grasps(geometry, flavour, rng=np.random.default_rng(seed), config=config, count=count,
                         name=geometry.name)
    seconds = time.perf_counter() - started
    cpu_seconds = time.process_time() - cpu_started
    stats = result.stats[flavour]
    energies = np.array([g.energy for g in result.grasps])
    queries = geometry.closest_point_queries - queries_before
    return {
        "grasps": result.count(), "requested": count, "seconds": seconds, "cpu_seconds": cpu_seconds,
        "load_average_1min_before": load_before, "load_average_1min_after": os.getloadavg()[0],
        "energy_model": config.energy_model, "prune": [list(r) for r in config.prune],
        "meets_goal": seconds <= GOAL_S and result.count() == count,
        "annealing_steps": stats["steps"], "steps_per_s": stats["steps"] / seconds,
        "energy_evaluations": stats["energy_evaluations"],
        "energy_evaluations_per_s": stats["energy_evaluations"] / seconds,
        "legality_evaluations_per_s": stats["legality_evaluations"] / seconds,
        "closest_point_queries_per_s": queries / seconds,
        "chains": stats["chains"], "illegal_starts": stats["illegal_starts"],
        "annealed_chains": stats["annealed_chains"], "pruned_chains": stats["pruned"],
        "below_energy_max": stats["below_energy_max"], "exact_energy_rechecks": stats["exact_rechecks"],
        "rejected_by_exact_energy": stats["rejected_by_exact_energy"],
        "rejected_by_exact_check": stats["rejected_by_check"],
        "vertices_sampled": stats["vertices"],
        "energy": None if not len(energies) else {"min": float(energies.min()), "median": float(np.median(energies)),
                                                  "max": float(energies.max())},
        "reasons": list(result.reasons),
    }


def bench_scipy_peer(geometry, flavour, config, chains, seed):
    """scipy dual_annealing per chain on the same energy (+inf when illegal), same boxes."""
    from scipy.optimize import dual_annealing

    from velvet.grasping.planner import FLAVOURS, GraspProblem, _base_frames, gripper_reach_m

    problem = GraspProblem(geometry, flavour, config)
    rng = np.random.default_rng(seed)
    model = config.gripper
    alpha0 = config.initial_alpha_rad[FLAVOURS.index(flavour)]
    d0 = gripper_reach_m(model, alpha0) + config.initial_standoff_m
    vertices = rng.permutation(len(geometry.mesh.vertices))
    evaluations, found, seconds, tried = 0, 0, 0.0, 0
    for v in vertices:
        if tried >= chains:
            break
        base = _base_frames(geometry, np.array([v]), config.parallel_cos)
        problem.set_bases(base)
        x0 = np.array([d0, 0.0, 0.0, alpha0])
        if not problem.legal(x0[None], np.array([0]))[0]:
            continue
        tried += 1
        count = [0]

        def energy(x):
            count[0] += 1
            states = np.asarray(x)[None]
            if not problem.legal(states, np.array([0]))[0]:
                return 1e6  # dual_annealing needs finite values
            return float(problem.energy(states, np.array([0]))[0])

        bounds = [(d0 - config.distance_half_range_m, d0 + config.distance_half_range_m),
                  (-config.roll_half_range_rad, config.roll_half_range_rad),
                  (-config.pitch_half_range_rad, config.pitch_half_range_rad),
                  (model.alpha_min_rad, model.alpha_max_rad)]
        started = time.perf_counter()
        result = dual_annealing(energy, bounds, x0=x0, maxfun=config.annealing.steps * 10,
                                seed=int(rng.integers(2**31)), no_local_search=False)
        seconds += time.perf_counter() - started
        evaluations += count[0]
        found += int(result.fun <= config.energy_max)
    return {"chains": tried, "grasps": found, "seconds": seconds, "energy_evaluations": evaluations,
            "energy_evaluations_per_s": evaluations / seconds if seconds else None,
            "seconds_per_grasp": seconds / found if found else None,
            "extrapolated_seconds_for_400": 400 * seconds / found if found else None,
            "maxfun_per_chain": config.annealing.steps * 10}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=REPO / "out" / "bench_planner.json")
    parser.add_argument("--count", type=int, default=400)
    parser.add_argument("--steps", type=int, default=None, help="annealing steps per chain (default: config)")
    parser.add_argument("--peer-chains", type=int, default=6, help="chains run with scipy's dual_annealing")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--flavours", nargs="+", default=["pinch", "envelope"])
    parser.add_argument("--skip-exact", action="store_true", help="skip the exact-energy, unpruned velvet path")
    args = parser.parse_args()

    from velvet.fileio import atomic_write_json
    from velvet.grasping.annealing import AnnealingConfig
    from velvet.grasping.objects import prepare_object
    from velvet.grasping.planner import PlannerConfig, plan_grasps

    config = PlannerConfig()
    if args.steps is not None:
        config = replace(config, annealing=replace(AnnealingConfig(), steps=args.steps))
    results = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                           "load_average_start": os.getloadavg(),
                           "note": "shared 2-core machine: other jobs ran alongside; compare cpu_seconds too"},
               "goal_seconds_per_object_flavour": GOAL_S, "config": {"steps": config.annealing.steps,
                                                                    "count": args.count},
               "objects": {}}
    for name, mesh in load_objects().items():
        started = time.perf_counter()
        geometry = prepare_object(mesh, name=name, config=config.geometry)
        prepare_seconds = time.perf_counter() - started
        # Warm-up (numba's cached kernels load on first use), not timed.
        plan_grasps(geometry, "pinch", rng=np.random.default_rng(args.seed + 1), config=config, count=2, name=name)
        entry = {"triangles": int(len(mesh.faces)), "prepare_seconds": prepare_seconds,
                 "sdf_grid": {"voxel_m": geometry.sdf_voxel_m, "shape": list(geometry.sdf_values.shape)},
                 "min_width_m": geometry.min_width_m, "flavours": {}}
        for flavour in args.flavours:
            runs = {"velvet_grid_pruned": bench_velvet(geometry, flavour, args.count, config, args.seed)}
            if not args.skip_exact:
                runs["velvet_exact_unpruned"] = bench_velvet(
                    geometry, flavour, args.count, replace(config, energy_model="exact", prune=()), args.seed)
            peer = bench_scipy_peer(geometry, flavour, replace(config, energy_model="exact"), args.peer_chains,
                                    args.seed)
            entry["flavours"][flavour] = {**runs, "scipy_dual_annealing": peer}
            for label, velvet in runs.items():
                print(f"{name} {flavour} {label}: {velvet['grasps']}/{args.count} grasps in {velvet['seconds']:.1f} s "
                      f"(cpu {velvet['cpu_seconds']:.1f} s, {velvet['steps_per_s']:.0f} steps/s, "
                      f"{velvet['energy_evaluations_per_s']:.0f} energies/s)", flush=True)
            print(f"{name} {flavour} scipy: {peer['grasps']}/{peer['chains']} chains in {peer['seconds']:.1f} s "
                  f"({peer['energy_evaluations_per_s'] or 0:.0f} energies/s)", flush=True)
        results["objects"][name] = entry
    results["machine"]["load_average_end"] = os.getloadavg()
    atomic_write_json(args.out, results)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
