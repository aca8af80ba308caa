#!/usr/bin/env python
"""Do planned grasps hold? The planner's energy against the simulated closing-and-lift test.

For each object (the paper's five synthetic objects at real size and the six YCB meshes in
../shared/realdata/ycb-meshes, as given), each flavour and each energy (``paper`` = Eq. 1 as
published, ``velvet`` = the default, see velvet.grasping.energy.VelvetEnergyConfig): plan --count
grasps, then run velvet.execution.grasp_test.grasp_outcome (close under the contact threshold, lift
10 cm, hold 2 s, shake) on

- the --top lowest-energy grasps ("of the N lowest-energy grasps, the fraction that holds"), and
- --random further grasps drawn uniformly from the rest (so the ranking AUC sees the whole range).

Reported per (object, flavour, energy): hold rate of the top grasps, ranking AUC over every tested
grasp (probability that a random holding grasp has lower energy than a random failing one; None
when all tested grasps hold or all fail), and the diversity of the top grasps' approach directions
(a 20-bin icosahedral histogram on the sphere: occupied bins, normalised entropy, the share from
above). Totals pool the objects. Results are written after every object (a partial run keeps what
it measured).

    .venv/bin/python scripts/eval_grasps.py --out docs/results/eval_grasps.json
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
REALDATA = Path(os.environ.get("VELVET_REALDATA", REPO.parent / "shared" / "realdata"))
YCB = ("003_cracker_box", "004_sugar_box", "005_tomato_soup_can", "006_mustard_bottle", "009_gelatin_box",
       "010_potted_meat_can")
PAPER = ("box_tall", "box_flat", "keg", "ball", "drum")
#: "From above": the approach direction within 45 deg of straight down.
FROM_ABOVE_COS = np.cos(np.pi / 4)


def load_object(name):
    from velvet.datasets.synth.objects import load_mesh_object, make_object

    if name in PAPER:
        return make_object(name)[0]
    return load_mesh_object(REALDATA / "ycb-meshes" / "ycb" / "meshes" / f"{name}_textured.gltf")[0]


def auc(energies, held):
    """P(E_success < E_failure) over all (success, failure) pairs (ties count half); None if one class is empty."""
    energies, held = np.asarray(energies, dtype=np.float64), np.asarray(held, dtype=bool)
    good, bad = energies[held], energies[~held]
    if not len(good) or not len(bad):
        return None
    less = (good[:, None] < bad[None, :]).sum() + 0.5 * (good[:, None] == bad[None, :]).sum()
    return float(less / (len(good) * len(bad)))


def _icosahedron_face_centres():
    import trimesh

    ico = trimesh.creation.icosahedron()
    centres = ico.triangles_center
    return centres / np.linalg.norm(centres, axis=1, keepdims=True)


def diversity(approaches):
    """Approach directions (N, 3) binned on the 20 faces of an icosahedron."""
    approaches = np.asarray(approaches, dtype=np.float64).reshape(-1, 3)
    if not len(approaches):
        return None
    bins = np.argmax(approaches @ _icosahedron_face_centres().T, axis=1)
    counts = np.bincount(bins, minlength=20)
    p = counts[counts > 0] / counts.sum()
    return {"histogram_20_icosahedron_faces": counts.tolist(), "occupied_bins": int((counts > 0).sum()),
            "entropy_normalised": float(-(p * np.log(p)).sum() / np.log(20)),
            "from_above_fraction": float((approaches[:, 2] < -FROM_ABOVE_COS).mean())}


def run_tests(mesh, name, grasps, seed):
    """Outcomes of ``grasps`` on ``mesh`` (the planner's repaired mesh: the simulator needs a closed one)."""
    from velvet.execution.grasp_test import grasp_outcome

    out = []
    for k, g in enumerate(grasps):
        started = time.perf_counter()
        outcome = grasp_outcome(mesh, g.T_object_gripper, g.alpha_rad, name=name, seed=seed + k)
        out.append({"energy": g.energy, "alpha_rad": g.alpha_rad, "held": bool(outcome.success),
                    "reason": outcome.reason, "failed_phase": outcome.failed_phase,
                    "slip_m": None if not np.isfinite(outcome.slip_m) else float(outcome.slip_m),
                    "approach_object": g.approach_object.tolist(), "wall_s": time.perf_counter() - started})
    return out


def summarise(tests, top):
    top_tests = [t for t in tests if t["rank_group"] == "top"]
    return {
        "tested": len(tests), "top_tested": len(top_tests),
        "top_hold_fraction": float(np.mean([t["held"] for t in top_tests])) if top_tests else None,
        "all_tested_hold_fraction": float(np.mean([t["held"] for t in tests])) if tests else None,
        "ranking_auc": auc([t["energy"] for t in tests], [t["held"] for t in tests]),
        "top_diversity": diversity([t["approach_object"] for t in top_tests]),
        "failure_reasons_top": sorted({t["reason"] for t in top_tests if not t["held"] and t["reason"]}),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=REPO / "out" / "eval_grasps.json")
    parser.add_argument("--objects", nargs="+", default=[*PAPER, *YCB])
    parser.add_argument("--flavours", nargs="+", default=["pinch", "envelope"])
    parser.add_argument("--energies", nargs="+", default=["paper", "velvet"])
    parser.add_argument("--count", type=int, default=400, help="grasps planned per flavour")
    parser.add_argument("--top", type=int, default=50, help="lowest-energy grasps tested")
    parser.add_argument("--random", type=int, default=20, help="further grasps tested, drawn from the rest")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    from velvet.fileio import atomic_write_json
    from velvet.grasping.objects import prepare_object
    from velvet.grasping.planner import PlannerConfig, plan_grasps

    results = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                           "load_average_start": os.getloadavg()},
               "settings": {"count": args.count, "top": args.top, "random": args.random, "seed": args.seed,
                            "objects": args.objects, "flavours": args.flavours, "energies": args.energies},
               "objects": {}, "totals": {}}
    pooled: dict = {}
    for name in args.objects:
        mesh = load_object(name)
        geometry = prepare_object(mesh, name=name)
        entry = {"faces": int(len(mesh.faces)), "repairs": list(geometry.repairs), "results": {}}
        for energy in args.energies:
            config = PlannerConfig(energy=energy)
            for flavour in args.flavours:
                started = time.perf_counter()
                result = plan_grasps(geometry, flavour, rng=np.random.default_rng(args.seed), config=config,
                                     count=args.count, name=name)
                plan_seconds = time.perf_counter() - started
                grasps = sorted(result.grasps, key=lambda g: g.energy)
                rng = np.random.default_rng(args.seed + 1)
                rest = grasps[args.top:]
                extra = [rest[i] for i in sorted(rng.choice(len(rest), size=min(args.random, len(rest)),
                                                            replace=False))] if rest else []
                tests = run_tests(geometry.mesh, name, grasps[:args.top], args.seed)
                for t in tests:
                    t["rank_group"] = "top"
                more = run_tests(geometry.mesh, name, extra, args.seed + 1000)
                for t in more:
                    t["rank_group"] = "random"
                tests += more
                summary = summarise(tests, args.top)
                key = f"{flavour}/{energy}"
                entry["results"][key] = {"planned": result.count(), "requested": args.count,
                                         "plan_seconds": plan_seconds, **summary, "tests": tests}
                pooled.setdefault(key, []).extend(tests)
                print(f"{name} {key}: planned {result.count()}, top {summary['top_tested']} hold "
                      f"{summary['top_hold_fraction']}, AUC {summary['ranking_auc']}", flush=True)
        results["objects"][name] = entry
        results["totals"] = {key: summarise(tests, args.top) for key, tests in pooled.items()}
        results["machine"]["load_average_now"] = os.getloadavg()
        atomic_write_json(args.out, results)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
