"""Throughput of the feasibility tasks on 1 and 2 local workers (and a Dask LocalCluster), and a cluster projection.

    .venv/bin/python -m velvet.experiments.bench --from OUT [--tasks N] [--dask] [--json docs/results/X.json]

OUT is a finished (or at least recognised) ``velvet reproduce`` folder: the same feasibility tasks as its
feasibility stage (first N of them, in key order) run again, once per executor, into no stage folder
(results are compared, not stored). Writes tasks per second, the scaling efficiency
``tps(2) / (2 * tps(1))``, the load average during each run, the quick study's stage wall times from its
markers, and a projection of the full study's feasibility stage on N cluster cores.

Projection (stated with its assumptions, in the JSON): full-study tasks = observations (15 S^I + 60 S^C)
x detected objects per observation (as measured in OUT) x 2 flavours x ceil(400 / 50) chunks; the
seconds per task = the measured single-worker task time scaled by grasps per task (the set-up part
measured separately, the per-grasp part linear); N cores run at the 2-worker efficiency measured here
(cores as fast as these at this load, shared file system, Dask's per-task overhead of ~1 ms ignored).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import platform
import time
from pathlib import Path

from ..fileio import atomic_write_json
from .dag import read_marker
from .executor import ExecutorSpec, open_executor, run_tasks
from .feasibility import feasibility_task
from .reproduce import FULL, QUICK, STAGE_NAMES, feasibility_tasks

log = logging.getLogger("velvet.experiments.bench")

#: The full study's observations (paper: 3 x 5 in S^I, 15 scenes x 4 in S^C).
FULL_OBSERVATIONS = 15 + 60
#: Cluster sizes of the projection.
PROJECTED_CORES = (2, 16, 64, 256)


def _measure(spec: ExecutorSpec, tasks: dict) -> dict:
    results = {}
    load_start = os.getloadavg()
    started = time.perf_counter()
    with open_executor(spec) as executor:
        run_tasks(executor, feasibility_task, tasks, on_result=results.__setitem__)
    wall = time.perf_counter() - started
    return {"executor": spec.describe(), "tasks": len(tasks), "wall_s": wall, "tasks_per_s": len(tasks) / wall,
            "load_average_start": load_start, "load_average_end": os.getloadavg(),
            "task_wall_s_mean": sum(r["wall_s"] for r in results.values()) / len(results),
            "grasps": {k: r["grasps"] for k, r in sorted(results.items())},
            "timings_s": {k: r["timings_s"] for k, r in sorted(results.items())}}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--from", dest="source", type=Path, required=True, help="a velvet reproduce --quick folder")
    parser.add_argument("--tasks", type=int, default=8, help="feasibility tasks per measurement")
    parser.add_argument("--dask", action="store_true", help="also measure a Dask LocalCluster of 2 workers")
    parser.add_argument("--json", type=Path, default=Path("docs/results/reproduce_quick.json"))
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    source = args.source.resolve()
    recognition = json.loads((source / "recognition" / "recognition.json").read_text())
    config = QUICK  # the task budget per grasp (IK restarts, RRT time limit) of the quick study
    all_tasks = feasibility_tasks(config, recognition, source / "plan" / "velvet.db", source / "cache" / "convex")
    keys = sorted(all_tasks)[: args.tasks]
    tasks = {k: all_tasks[k] for k in keys}
    report = {"script": "python -m velvet.experiments.bench", "host": platform.node(), "cpus": os.cpu_count(),
              "source": str(source), "started": time.strftime("%Y-%m-%d %H:%M:%S"),
              "load_average_start": os.getloadavg(), "tasks_measured": len(tasks),
              "grasps_per_task": [len(t.grasp_ids) for t in tasks.values()]}
    runs = {"1_worker": _measure(ExecutorSpec(workers=1), tasks),
            "2_workers": _measure(ExecutorSpec(workers=2), tasks)}
    if args.dask:
        runs["dask_local_2"] = _measure(ExecutorSpec(cluster="local:2"), tasks)
    same = all(r["grasps"] == runs["1_worker"]["grasps"] for r in runs.values())
    for r in runs.values():
        del r["grasps"]
    report["runs"] = runs
    report["same_results_on_every_executor"] = same
    tps1, tps2 = runs["1_worker"]["tasks_per_s"], runs["2_workers"]["tasks_per_s"]
    efficiency = tps2 / (2 * tps1)
    report["scaling_efficiency_2_workers"] = efficiency
    # the quick study's own figures, from its markers
    markers = {name: read_marker(source / name) for name in STAGE_NAMES}
    report["quick_study"] = {
        "stage_wall_s": {n: m["seconds"] for n, m in markers.items() if m is not None},
        "total_wall_s": sum(m["seconds"] for m in markers.values() if m is not None),
        "config": markers["report"]["config"] if markers.get("report") else None,
        "feasibility_timing": (markers["feasibility"] or {}).get("summary", {}).get("timing"),
        "complete": all(m is not None for m in markers.values())}
    # projection of the full study's feasibility stage
    detected = sum(len(o["detections"]) for o in recognition["observations"])
    per_observation = detected / max(1, len(recognition["observations"]))
    chunks_full = math.ceil(FULL.grasps_per_flavour / FULL.chunk_size)
    tasks_full = FULL_OBSERVATIONS * per_observation * 2 * chunks_full
    timings = runs["1_worker"]["timings_s"]
    per_task = runs["1_worker"]["task_wall_s_mean"]
    grasps = sum(report["grasps_per_task"])
    checking = sum(t["ik"] + t["planning"] for t in timings.values()) / max(1, grasps)  # s per grasp
    setup = max(0.0, per_task - checking * grasps / len(tasks))
    task_full_s = setup + checking * FULL.chunk_size
    report["projection_full_feasibility"] = {
        "assumptions": [
            f"{FULL_OBSERVATIONS} observations x {per_observation:.2f} detected objects per observation (measured "
            f"in the quick study) x 2 flavours x {chunks_full} chunks of {FULL.chunk_size} grasps",
            f"a task = set-up {setup:.2f} s + {checking:.3f} s per grasp (IK + planning, measured on 1 worker here "
            f"at load {runs['1_worker']['load_average_start'][0]:.1f}); the quick study's per-grasp budget",
            f"N cores at the measured 2-worker scaling efficiency {efficiency:.2f}, each as fast as one core here",
            "shared file system for the database and the convex-part cache; scheduler overhead ignored",
            "recognition (75 frames) and planning not included"],
        "tasks": tasks_full, "task_s": task_full_s,
        "wall_s_by_cores": {n: tasks_full * task_full_s / (n * min(1.0, efficiency)) for n in PROJECTED_CORES}}
    report["load_average_end"] = os.getloadavg()
    report["finished"] = time.strftime("%Y-%m-%d %H:%M:%S")
    atomic_write_json(args.json, report)
    print(json.dumps({"tps_1": tps1, "tps_2": tps2, "efficiency": efficiency, "same": same}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
