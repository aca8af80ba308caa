"""Clutter clearing in simulation (issue 11 "Measured"): pull-in against no pull-in, same seeds.

Builds (or reuses, with --work) a model database of the paper's five objects (velvet.datasets.synth
meshes stored with db.add_object, pinch grasps planned with velvet.grasping.planner.plan_grasps, feature
models trained with velvet.recognition from rendered views of the textured meshes), then clears seeded
cluttered tables (``--objects-per-table`` of the five, drawn per seed, non-overlapping) with
velvet.execution.pick under three conditions on the same seeds:

- ``pull_in``: pinch grasps with pull-in, the ranked poses as they are;
- ``pull_in_noise``: pinch grasps with pull-in, the executor's grasp pose moved by 1 cm and turned by 5 deg;
- ``no_pull_in_noise``: the same perturbation without pull-in.

With ``--verify`` the 24 lowest-energy pinch grasps of each object are first tested in simulation
(velvet.execution.grasp_outcome with pull-in, as `velvet plan --verify 24` does without it) and the outcomes
stored with them; the executor's default ranking then tries the
grasps that held first (PickConfig.verified_grasps="prefer").

Writes docs/results/eval_execution.json: per condition the objects retrieved (fraction), attempts per
object, drops, every rejected grasp's reason counted; one pick's wall time with its per-stage breakdown
(the median pick); simulated time against wall time; the load average. ``--quick`` runs 2 tables, the
full size 20 (the issue's minimum).

    .venv/bin/python scripts/eval_execution.py --quick
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import platform
import time
from collections import Counter
from pathlib import Path

import numpy as np

from velvet.datasets.synth.objects import make_object, object_names, object_symmetries
from velvet.db import ModelDatabase
from velvet.fileio import atomic_write_json

log = logging.getLogger("eval_execution")

ROOT = Path(__file__).resolve().parents[1]
#: Tables of the full evaluation (issue 11: at least 20) and of --quick.
FULL_TABLES = 20
QUICK_TABLES = 2
#: Pinch grasps planned per object: `velvet plan`'s default (PlannerConfig.grasps_per_flavour). With 24 (the
#: first 24 the planner found, until 2026-12-24) the flat box had none that held: its best of 400 (E 2.4) are
#: centred top-down pinches across its width that a 24-grasp run never reaches (best E 6.4).
GRASPS_PER_OBJECT = 400
#: --verify tests this many lowest-energy pinch grasps per object (`velvet plan --verify N`).
VERIFY_PER_OBJECT = 24
#: Rendered training views per object (the recognition tests' 10 see every side once; more is surer).
TRAINING_VIEWS = 16
#: Issue 11's grasp-pose perturbation: 1 cm and 5 deg.
NOISE_M = 0.01
NOISE_RAD = math.radians(5.0)


def build_database(path: Path, *, grasps: int, views: int, seed: int) -> dict:
    """The five paper objects with pinch grasps and feature models; returns what was built (seconds)."""
    from velvet.grasping.planner import plan_grasps
    from velvet.recognition import (FORMAT_VERSION, MODEL_KIND, TrainingConfig, render_mesh_views,
                                    train_feature_model)

    info = {}
    with ModelDatabase.open(path, create=True) as db:
        for name in object_names():
            if db.has_object(name) and db.grasps(name, flavour="pinch") and db.feature_models(name):
                continue
            mesh, texture = make_object(name)
            if not db.has_object(name):
                # with the shape's symmetries: the executor turns grasps about a vertical one (PickConfig.symmetry_turns)
                db.add_object(name, mesh, provenance={"source": "scripts/eval_execution.py", "synth_model": name},
                              symmetries=object_symmetries(name).as_dict())
            record = db.get_object(name)
            t0 = time.perf_counter()
            result = plan_grasps(mesh, "pinch", rng=np.random.default_rng([seed, len(name)]), count=grasps, name=name)
            db.add_grasps(name, [g.to_record() for g in result.grasps],
                          planner_config={"source": "scripts/eval_execution.py", "count": grasps, "seed": seed},
                          replace=True, mesh_sha256=record.mesh_sha256)
            t_plan = time.perf_counter() - t0
            t0 = time.perf_counter()
            config = TrainingConfig(mesh_views=views)
            model = train_feature_model(name, mesh, render_mesh_views(mesh, texture, config=config), config=config)
            db.add_feature_model(name, kind=MODEL_KIND, data=model.to_bytes(), format_version=FORMAT_VERSION,
                                 config={"source": "scripts/eval_execution.py", "views": views})
            info[name] = {"grasps": len(result.grasps), "plan_s": round(t_plan, 2),
                          "train_s": round(time.perf_counter() - t0, 2), "reasons": list(result.reasons)}
            log.info("%s: %s", name, info[name])
    return info


def verify_database(path: Path, *, per_object: int) -> dict:
    """Store the simulated closing-and-lift outcome (velvet.execution.grasp_outcome, the test `velvet plan
    --verify` runs, here with the executor's pull-in) with the ``per_object`` lowest-energy pinch grasps of
    each object that have none; the executor then tries the ones that held first
    (PickConfig.verified_grasps="prefer"). Returns {object: {tested, held, tested_now, seconds}}: grasps with a
    stored outcome, those that held, and how many were tested by this call (a reused database has them)."""
    from velvet.execution.config import GraspTestConfig
    from velvet.execution.grasp_test import grasp_outcome

    config = GraspTestConfig(pull_in=True)
    info = {}
    with ModelDatabase.open(path) as db:
        for name in object_names():
            mesh = db.get_object(name).mesh
            best = sorted(db.grasps(name, flavour="pinch"), key=lambda g: g.energy)[:per_object]
            todo = [g for g in best if g.outcome is None]
            t0 = time.perf_counter()
            outcomes = {g.id: grasp_outcome(mesh, g.T_object_gripper, g.alpha_rad, name=name, seed=g.id,
                                            config=config).to_dict()
                        for g in todo}
            if outcomes:
                db.set_grasp_outcomes(name, outcomes)
            stored = [g.outcome for g in db.grasps(name, flavour="pinch") if g.outcome is not None]
            info[name] = {"tested": len(stored), "held": sum(bool(o.get("success")) for o in stored),
                          "tested_now": len(outcomes), "seconds": round(time.perf_counter() - t0, 1)}
            log.info("verified %s: %s", name, info[name])
    return info


def run_table(db_path: Path, seed: int, *, per_table: int, pull_in: bool, noise: bool) -> dict:
    from velvet.execution.pick import ClearConfig, PickConfig, load_table_objects, open_session
    from velvet.execution.scene import CellConfig, seeded_table

    rng = np.random.default_rng(seed)
    cell_config = CellConfig(region_x_m=(-0.12, 0.12), region_y_m=(-0.25, 0.25))
    names = [str(n) for n in rng.choice(object_names(), size=per_table, replace=False)]
    config = PickConfig(pull_in=pull_in, flavour="pinch", pose_noise_m=NOISE_M if noise else 0.0,
                        pose_noise_rad=NOISE_RAD if noise else 0.0)
    with ModelDatabase.open(db_path, readonly=True) as db:
        table_objects = load_table_objects(db, names)
        poses = seeded_table([(o.name, o.mesh) for o in table_objects], rng=rng, config=cell_config)
        session = open_session(db, names, poses, config=config, cell_config=cell_config,
                               rng=np.random.default_rng([seed, 1]), table_objects=table_objects)
    with session.cell:
        result = session.clear(config=ClearConfig(pick=config, max_looks=3 * per_table))
    report = result.report()
    report["seed"] = seed
    report["objects"] = names
    return report


def outcome_baseline(db_path: Path, per_object: int) -> dict:
    """velvet.execution.grasp_outcome (the floating gripper placed at the stored pose, no arm, no perception)
    with pull-in on the first ``per_object`` pinch grasps of each object: what the gripper model holds."""
    from velvet.execution.config import GraspTestConfig
    from velvet.execution.grasp_test import grasp_outcome

    out = {}
    with ModelDatabase.open(db_path, readonly=True) as db:
        jobs = {name: (db.get_object(name).mesh, db.grasps(name, flavour="pinch")[:per_object])
                for name in object_names()}
    for name, (mesh, grasps) in jobs.items():
        rows = []
        for grasp in grasps:
            outcome = grasp_outcome(mesh, grasp.T_object_gripper, grasp.alpha_rad,
                                    config=GraspTestConfig(pull_in=True, shake_cycles=0), name=name)
            rows.append({"grasp_id": grasp.id, "success": outcome.success, "reason": outcome.reason})
            log.info("outcome %s grasp %d: %s", name, grasp.id, outcome.reason or "held")
        out[name] = {"tested": len(rows), "held": sum(r["success"] for r in rows), "grasps": rows}
    return out


def summarise(tables: list[dict]) -> dict:
    objects = sum(len(t["objects"]) for t in tables)
    retrieved = sum(len(t["retrieved"]) for t in tables)
    attempts = sum(t["attempts"] for t in tables)
    reasons = Counter(r["reason"] for t in tables for p in t["picks"] for r in p["rejected"])
    failures = Counter(p["attempt"]["reason"] for t in tables for p in t["picks"]
                       if p["attempt"] is not None and not p["attempt"]["success"])
    picks = [p for t in tables for p in t["picks"] if p["success"]]
    sim = sum(t["sim_time_s"] for t in tables)
    wall = sum(t["wall_s"] for t in tables)
    median_pick = None
    if picks:
        walls = [p["wall_s"] for p in picks]
        pick = picks[int(np.argsort(walls)[len(walls) // 2])]
        median_pick = {"object": pick["object"], "wall_s": pick["wall_s"], "sim_time_s": pick["sim_time_s"],
                       "stages_s": pick["timings_s"]}
    return {
        "tables": len(tables), "objects": objects, "retrieved": retrieved,
        "retrieved_fraction": retrieved / objects if objects else None,
        "attempts": attempts, "attempts_per_object": attempts / objects if objects else None,
        "attempts_per_retrieved": attempts / retrieved if retrieved else None,
        "successes": sum(t["successes"] for t in tables), "drops": sum(t["drops"] for t in tables),
        "never_detected": sum(len(t["never_detected"]) for t in tables),
        "knocked_off": sum(len(t["knocked_off"]) for t in tables),
        "false_detections": sum(len(t["false_detections"]) for t in tables),
        "rejected_reasons": dict(reasons), "failed_attempt_reasons": dict(failures),
        "median_successful_pick": median_pick,
        "pick_wall_s": {"median": float(np.median([p["wall_s"] for p in picks])) if picks else None,
                        "max": float(np.max([p["wall_s"] for p in picks])) if picks else None},
        "sim_time_s": sim, "wall_s": wall, "realtime_factor": sim / wall if wall > 0 else None,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help=f"{QUICK_TABLES} tables instead of {FULL_TABLES}")
    parser.add_argument("--tables", type=int, default=None, help="number of seeded tables (overrides --quick)")
    parser.add_argument("--objects-per-table", type=int, default=3,
                        help="objects of the five on each table (default: %(default)s; five do not fit reachably)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/velvet_eval_execution"),
                        help="work folder (the database is reused from there)")
    parser.add_argument("--grasps", type=int, default=GRASPS_PER_OBJECT, help="pinch grasps planned per object")
    parser.add_argument("--out", type=Path, default=ROOT / "docs/results/eval_execution.json")
    parser.add_argument("--conditions", default="pull_in,pull_in_noise,no_pull_in_noise")
    parser.add_argument("--verify", action="store_true",
                        help="test every pinch grasp in simulation first and store the outcomes: the executor then "
                             "tries the grasps that held first (use its own --work: the outcomes stay in that "
                             "database)")
    parser.add_argument("--outcomes-only", type=int, default=None, metavar="K",
                        help="only run the grasp-outcome baseline on K pinch grasps per object (into the work folder; "
                             "the next evaluation run includes it)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    for noisy in ("velvet.execution.motion", "velvet.execution.kinematics", "velvet.recognition"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    tables = args.tables if args.tables is not None else (QUICK_TABLES if args.quick else FULL_TABLES)
    args.work.mkdir(parents=True, exist_ok=True)
    db_path = args.work / "paper_objects.db"
    load_start = os.getloadavg()
    started = time.perf_counter()
    built = build_database(db_path, grasps=args.grasps, views=TRAINING_VIEWS, seed=0)
    verified = verify_database(db_path, per_object=VERIFY_PER_OBJECT) if args.verify else None
    if args.outcomes_only is not None:
        atomic_write_json(args.work / "outcomes.json", {"per_object": args.outcomes_only, "loadavg": os.getloadavg(),
                                                        "objects": outcome_baseline(db_path, args.outcomes_only)})
        return 0
    conditions = {"pull_in": (True, False), "pull_in_noise": (True, True), "no_pull_in_noise": (False, True)}
    chosen = [c for c in args.conditions.split(",") if c]
    partial = args.work / f"tables_{tables}_{args.objects_per_table}.json"
    runs = json.loads(partial.read_text()) if partial.exists() else {}
    for seed in range(tables):
        for condition in chosen:
            key = f"{condition}/{seed}"
            if key in runs:
                continue
            pull_in, noise = conditions[condition]
            t0 = time.perf_counter()
            runs[key] = run_table(db_path, seed, per_table=args.objects_per_table, pull_in=pull_in, noise=noise)
            log.info("%s: retrieved %s of %s in %d attempts (%.0f s)", key, runs[key]["retrieved"],
                     runs[key]["objects"], runs[key]["attempts"], time.perf_counter() - t0)
            atomic_write_json(partial, runs)
    results = {c: summarise([runs[f"{c}/{s}"] for s in range(tables)]) for c in chosen}
    if "pull_in_noise" in results and "no_pull_in_noise" in results:
        a, b = results["pull_in_noise"]["retrieved_fraction"], results["no_pull_in_noise"]["retrieved_fraction"]
        results["pull_in_minus_no_pull_in_points"] = None if a is None or b is None else round(100 * (a - b), 1)
    out = {
        "size": "quick" if tables == QUICK_TABLES and args.tables is None else ("full" if tables >= FULL_TABLES
                                                                                  else "partial"),
        "tables": tables, "objects_per_table": args.objects_per_table, "grasps_per_object": args.grasps,
        "training_views": TRAINING_VIEWS, "noise": {"m": NOISE_M, "deg": math.degrees(NOISE_RAD)},
        "database_built": built, "verified_grasps": verified, "results": results,
        "grasp_outcome_baseline": json.loads((args.work / "outcomes.json").read_text())
        if (args.work / "outcomes.json").exists() else None,
        "runs": runs,
        "loadavg_start": list(load_start), "loadavg_end": list(os.getloadavg()), "cpu_count": os.cpu_count(),
        "python": platform.python_version(), "seconds": time.perf_counter() - started,
        "notes": "objects drawn per seed from the five paper objects; success = released over the bin area and "
                 "fell off the table; attempts = executed grasps; drops = attempts that lost the object after "
                 "it was lifted (slipped, dropped)",
        "verified_per_object": VERIFY_PER_OBJECT if args.verify else 0,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out, out)
    print(json.dumps({k: results[k] for k in results}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
