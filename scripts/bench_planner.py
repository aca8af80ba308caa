#!/usr/bin/env python
"""Benchmark the grasp planner on the paper's five objects at their real sizes, side by side with scipy.

Objects (velvet.datasets.synth.objects, real sizes): box_tall 16 x 6 x 22 cm, box_flat 20 x 12 x 8 cm,
keg (barrel) 17.6 cm x 25 cm, ball 14 cm across, drum 22 cm x 14 cm. Each in two forms:

- ``model``: the generator's mesh (1.8k-16k faces);
- ``scan``: a mesh as `velvet scan` stores them (245k-330k faces): marching tetrahedra of the
  model's exact signed distance on a 1.5-2.2 mm grid (the TSDF's mesher, no decimation; raw meshes
  cached under out/bench_meshes/) and the scan's Taubin smoothing (MeshConfig defaults).

For each object, form and flavour: plan --count grasps with the default PlannerConfig (the planner
simplifies a large mesh to its own working copy, ObjectGeometryConfig.planning_faces) and report wall
time, process CPU time, the 1-minute load average before/after, energy evaluations and the yield.
Goal (issue 15): <= 20 s per object and flavour on any mesh `velvet scan` stores.

Peer, like for like: scipy.optimize.dual_annealing minimising the planner's own annealing objective
(GraspProblem.energy: Eq. 1 on the distance grid, the same legality test, an illegal state costs a
penalty), from the planner's own legal starts (same vertices, rolls and Table I boxes), with the
planner's budget per chain (``steps`` energy evaluations, local search included); its best states get
the same exact energy recomputation and exact collision check as the planner's. dual_annealing
evaluates one state per call (it has no vectorised mode), so it runs --peer-chains chains and its
time per grasp is extrapolated to --count grasps.

"simplification" (--simplification): how the working copy's face count affects the energy: grasps
planned on copies of 5k-80k faces, their exact energies recomputed on the full scan mesh.

    .venv/bin/python scripts/bench_planner.py --out docs/results/bench_planner.json
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
GOAL_S = 20.0
#: Marching grid per object for the scan-like meshes (voxel m): about 250k-400k faces, the range
#: `velvet scan` stores at its 1.5-2 mm TSDF voxels.
SCAN_VOXEL_M = {"box_tall": 0.0017, "box_flat": 0.0016, "keg": 0.0022, "ball": 0.0015, "drum": 0.0022}
#: Face counts of the working copy tried in the simplification study.
SIMPLIFICATION_FACES = (5_000, 10_000, 20_000, 40_000, 80_000)


def scan_like_mesh(name: str, cache_dir: Path):
    """The model of ``name`` re-meshed as a scan: marching tetrahedra of its exact signed distance."""
    from velvet.datasets.synth.objects import make_object
    from velvet.grasping.objects import ObjectGeometryConfig, prepare_object
    from velvet.mesh import Mesh
    from velvet.tsdf.marching import marching_tetrahedra

    from velvet.tsdf.cleanup import taubin_smooth
    from velvet.tsdf.config import MeshConfig

    voxel = SCAN_VOXEL_M[name]
    path = cache_dir / f"{name}_{voxel * 1e4:.0f}.npz"
    c = MeshConfig()

    def smoothed(mesh):  # as `velvet scan` stores it (its Taubin smoothing; no decimation by default)
        return taubin_smooth(mesh, iterations=c.taubin_iterations, lam=c.taubin_lambda, mu=c.taubin_mu)

    if path.exists():
        data = np.load(path)
        return smoothed(Mesh(data["vertices"], data["faces"]))
    model, _ = make_object(name)
    geometry = prepare_object(model, name=name, config=ObjectGeometryConfig(planning_faces=0))
    lo = model.vertices.min(0) - 2 * voxel
    counts = (np.ceil((model.vertices.max(0) + 2 * voxel - lo) / voxel) + 1).astype(int)
    axes = [lo[i] + voxel * np.arange(counts[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    sdf = geometry.signed_distance(grid).reshape(tuple(counts))
    mesh = marching_tetrahedra(sdf, voxel_size=voxel, origin=lo)
    cache_dir.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, vertices=mesh.vertices, faces=mesh.faces)
    return smoothed(mesh)


def load_objects(forms, names, cache_dir):
    from velvet.datasets.synth.objects import make_object

    objects = {}
    for name in names:
        if "model" in forms:
            objects[f"{name}/model"] = make_object(name)[0]
        if "scan" in forms:
            objects[f"{name}/scan"] = scan_like_mesh(name, cache_dir)
    return objects


def bench_velvet(geometry, flavour, count, config, seed):
    from velvet.grasping.planner import plan_grasps

    load_before = os.getloadavg()[0]
    cpu_started = time.process_time()
    started = time.perf_counter()
    result = plan_grasps(geometry, flavour, rng=np.random.default_rng(seed), config=config, count=count,
                         name=geometry.name)
    seconds = time.perf_counter() - started
    cpu_seconds = time.process_time() - cpu_started
    stats = result.stats.get(flavour, {})
    energies = np.array([g.energy for g in result.grasps])
    out = {
        "grasps": result.count(), "requested": count, "seconds": seconds, "cpu_seconds": cpu_seconds,
        "load_average_1min_before": load_before, "load_average_1min_after": os.getloadavg()[0],
        "meets_goal": seconds <= GOAL_S and result.count() == count,
        "energy": None if not len(energies) else {"min": float(energies.min()), "median": float(np.median(energies)),
                                                  "max": float(energies.max())},
        "reasons": list(result.reasons),
    }
    if stats:
        out.update({
            "annealed_chains": stats["annealed_chains"], "pruned_chains": stats["pruned"],
            "energy_evaluations": stats["energy_evaluations"],
            "energy_evaluations_per_grasp": stats["energy_evaluations"] / max(result.count(), 1),
            "energy_evaluations_per_s": stats["energy_evaluations"] / seconds,
            "chains_started": stats["chains"], "illegal_starts": stats["illegal_starts"],
            "below_energy_max": stats["below_energy_max"], "rejected_by_exact_energy": stats["rejected_by_exact_energy"],
            "rejected_by_exact_check": stats["rejected_by_check"], "vertices_sampled": stats["vertices"]})
    return out, result


#: Energy dual_annealing sees for an illegal state (it needs finite values): above any legal one.
ILLEGAL_PENALTY = 1e3


def bench_scipy_peer(geometry, flavour, config, chains, seed):
    """scipy dual_annealing per chain on the planner's own objective, starts, boxes and budget."""
    from scipy.optimize import dual_annealing

    from velvet.grasping.planner import (_ALPHA, FLAVOURS, GraspProblem, _base_frames, grasp_collides,
                                         gripper_reach_m)

    problem = GraspProblem(geometry, flavour, config)
    rng = np.random.default_rng(seed)
    model = config.gripper
    n_j = config.rolls
    alpha0 = config.initial_alpha_rad[FLAVOURS.index(flavour)]
    d0 = gripper_reach_m(model, alpha0) + config.initial_standoff_m
    order = rng.permutation(len(geometry.mesh.vertices))
    budget = config.annealing.steps
    evaluations, legal_calls, found, seconds, tried, below = 0, 0, 0, 0.0, 0, 0
    for v in order:
        if tried >= chains:
            break
        base = _base_frames(geometry, np.array([v]), config.parallel_cos)
        for j in range(n_j):
            if tried >= chains:
                break
            problem.set_bases(base)
            x0 = np.array([d0, j * 2 * math.pi / n_j, 0.0, alpha0])
            if not problem.legal(x0[None], np.array([0]))[0]:
                continue
            tried += 1
            count = [0]

            def energy(x):
                count[0] += 1
                states = np.asarray(x, dtype=np.float64)[None]
                if not problem.legal(states, np.array([0]))[0]:
                    return ILLEGAL_PENALTY
                return float(problem.energy(states, np.array([0]))[0])

            bounds = [(x0[0] - config.distance_half_range_m, x0[0] + config.distance_half_range_m),
                      (x0[1] - config.roll_half_range_rad, x0[1] + config.roll_half_range_rad),
                      (-config.pitch_half_range_rad, config.pitch_half_range_rad),
                      (model.alpha_min_rad, model.alpha_max_rad)]
            started = time.perf_counter()
            result = dual_annealing(energy, bounds, x0=x0, maxfun=budget, seed=int(rng.integers(2**31)))
            best = np.asarray(result.x)[None]
            ok = False
            if result.fun <= config.energy_max + config.recheck_margin:
                exact = float(problem.exact_energy(best, np.array([0]))[0])
                if exact <= config.energy_max:
                    below += 1
                    T = problem.transforms(best, np.array([0]))[0]
                    ok = grasp_collides(geometry, model, T, float(best[0, _ALPHA]),
                                        tolerance_m=config.collision_tolerance_m,
                                        spacing_m=config.verify_spacing_m) is None
            seconds += time.perf_counter() - started
            evaluations += count[0]
            found += int(ok)
    return {"chains": tried, "grasps": found, "below_energy_max_exact": below, "seconds": seconds,
            "energy_evaluations": evaluations, "budget_per_chain": budget,
            "energy_evaluations_per_s": evaluations / seconds if seconds else None,
            "energy_evaluations_per_grasp": evaluations / found if found else None,
            "grasps_per_chain": found / tried if tried else None,
            "seconds_per_grasp": seconds / found if found else None}


def simplification_study(name, mesh, flavour, count, config, seed):
    """Grasps planned on working copies of several face counts, energies rechecked on the full mesh."""
    from velvet.grasping.objects import ObjectGeometryConfig, prepare_object
    from velvet.grasping.planner import GraspProblem, plan_grasps

    full = prepare_object(mesh, name=name, config=replace(config.geometry, planning_faces=0))
    out = {"full_faces": int(len(full.mesh.faces)), "copies": {}}
    for faces in SIMPLIFICATION_FACES:
        started = time.perf_counter()
        geometry = prepare_object(mesh, name=name, config=replace(config.geometry, planning_faces=faces))
        prepare_seconds = time.perf_counter() - started
        started = time.perf_counter()
        result = plan_grasps(geometry, flavour, rng=np.random.default_rng(seed), config=config, count=count,
                             name=name)
        seconds = time.perf_counter() - started
        problem = GraspProblem(full, flavour, config)
        energies = np.array([g.energy for g in result.grasps])
        states = np.array([g.state for g in result.grasps])
        T = np.array([g.T_object_gripper for g in result.grasps])
        # Exact energy of the same gripper poses on the full mesh.
        from velvet.grasping.energy import contact_energy
        from velvet.grasping.gripper import contacts_gripper

        p, n = contacts_gripper(config.gripper, problem.contacts, states[:, 3])
        p_obj = np.einsum("mij,mcj->mci", T[:, :3, :3], p) + T[:, None, :3, 3]
        n_obj = np.einsum("mij,mcj->mci", T[:, :3, :3], n)
        on_full = contact_energy(p_obj, n_obj, full.closest_points, distance_scale_m=config.distance_scale_m)
        diff = np.abs(on_full - energies)
        out["copies"][str(faces)] = {
            "faces": int(len(geometry.mesh.faces)), "max_deviation_mm": 1000 * geometry.simplification_error_m,
            "prepare_seconds": prepare_seconds, "plan_seconds": seconds, "grasps": result.count(),
            "energy_abs_diff_on_full_mesh_p50_p90_max": [float(np.percentile(diff, 50)),
                                                         float(np.percentile(diff, 90)), float(diff.max())],
            "above_energy_max_on_full_mesh": int((on_full > config.energy_max).sum()),
        }
        print(f"  {name} {flavour} copy {faces}: {out['copies'][str(faces)]}", flush=True)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=REPO / "out" / "bench_planner.json")
    parser.add_argument("--cache", type=Path, default=REPO / "out" / "bench_meshes")
    parser.add_argument("--count", type=int, default=400)
    parser.add_argument("--objects", nargs="+", default=list(SCAN_VOXEL_M))
    parser.add_argument("--forms", nargs="+", default=["model", "scan"], choices=["model", "scan"])
    parser.add_argument("--flavours", nargs="+", default=["pinch", "envelope"])
    parser.add_argument("--energy", default=None, help="PlannerConfig.energy (default: the config's)")
    parser.add_argument("--peer-chains", type=int, default=40, help="chains run with scipy's dual_annealing")
    parser.add_argument("--simplification", action="store_true", help="run the working-copy face-count study")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    from velvet.fileio import atomic_write_json
    from velvet.grasping.objects import prepare_object
    from velvet.grasping.planner import PlannerConfig, plan_grasps

    config = PlannerConfig() if args.energy is None else PlannerConfig(energy=args.energy)
    results = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                           "load_average_start": os.getloadavg(),
                           "note": "shared 2-core machine: other engineers' jobs ran alongside; see the load "
                                   "averages and cpu_seconds"},
               "goal_seconds_per_object_flavour": GOAL_S,
               "config": {"steps": config.annealing.steps, "count": args.count,
                          "energy": getattr(config, "energy", "paper"),
                          "planning_faces": config.geometry.planning_faces},
               "objects": {}}
    for key, mesh in load_objects(args.forms, args.objects, args.cache).items():
        started = time.perf_counter()
        geometry = prepare_object(mesh, name=key, config=config.geometry)
        prepare_seconds = time.perf_counter() - started
        plan_grasps(geometry, "pinch", rng=np.random.default_rng(args.seed + 1), config=config, count=2, name=key)
        entry = {"faces": int(len(mesh.faces)), "working_copy_faces": int(len(geometry.mesh.faces)),
                 "working_copy_max_deviation_mm": 1000 * geometry.simplification_error_m,
                 "prepare_seconds": prepare_seconds, "min_width_m": geometry.min_width_m,
                 "sdf_grid_shape": list(geometry.sdf_values.shape), "flavours": {}}
        for flavour in args.flavours:
            velvet, _ = bench_velvet(geometry, flavour, args.count, config, args.seed)
            entry["flavours"][flavour] = {"velvet": velvet}
            print(f"{key} {flavour}: {velvet['grasps']}/{args.count} in {velvet['seconds']:.1f} s "
                  f"(cpu {velvet['cpu_seconds']:.1f} s, load {velvet['load_average_1min_before']:.1f})", flush=True)
            if args.peer_chains and key.endswith("/model"):
                peer = bench_scipy_peer(geometry, flavour, config, args.peer_chains, args.seed)
                if peer["seconds_per_grasp"] is not None:
                    peer["extrapolated_seconds_for_count"] = args.count * peer["seconds_per_grasp"]
                entry["flavours"][flavour]["scipy_dual_annealing"] = peer
                print(f"{key} {flavour} scipy: {peer['grasps']}/{peer['chains']} chains in {peer['seconds']:.1f} s",
                      flush=True)
        results["objects"][key] = entry
    if args.simplification:
        results["simplification"] = {}
        for name in args.objects:
            results["simplification"][name] = simplification_study(
                name, scan_like_mesh(name, args.cache), "envelope", args.count // 4, config, args.seed)
    results["machine"]["load_average_end"] = os.getloadavg()
    atomic_write_json(args.out, results)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
