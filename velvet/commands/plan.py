"""``velvet plan --db DB --object NAME --flavor pinch|envelope|mixed``: plan grasps into the database."""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import logging
import time
import zlib
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..errors import ConfigError, PlanningError
from ..fileio import atomic_write_json, to_jsonable, write_config
from ..grasping.annealing import AnnealingConfig
from ..grasping.planner import FLAVOURS, MODES, PlannerConfig, PlanningResult, split_counts, plan_grasps
from ..mesh import Mesh
from ..progress import track
from ..viz import Recorder
from . import COMMANDS

log = logging.getLogger(__name__)

#: Version of the JSON report layout.
REPORT_FORMAT = 1


def register(subparsers, parents) -> None:
    parser = subparsers.add_parser(
        "plan", parents=parents, help=COMMANDS["plan"],
        description=(
            "Plan grasps for the Velvet Fingers gripper (energy of Eq. 1 minimised by simulated annealing over "
            "wrist distance, roll, pitch and opening, Algorithm 1 with Table I defaults) for one or more objects of "
            "a model database and store them there, replacing that object's grasps of the planned flavours. "
            "Writes a JSON report (and its resolved config). Several objects are planned in a process pool."),
    )
    parser.add_argument("--db", type=Path, required=True, metavar="DB", help="the model database file")
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--object", action="append", metavar="NAME", dest="objects",
                       help="object to plan for (repeat for several)")
    which.add_argument("--all", action="store_true", help="plan for every object in the database")
    parser.add_argument("--flavor", "--flavour", choices=MODES, default="mixed", dest="flavour",
                        help="grasp flavour: pinch, envelope, or mixed = half of each (default: mixed)")
    parser.add_argument("--count", type=int, default=PlannerConfig.grasps_per_flavour,
                        help="grasps per object (mixed: split in half; default: %(default)s)")
    parser.add_argument("--workers", type=int, default=1,
                        help="processes planning in parallel (default: %(default)s; one per core at most)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (same seed, same grasps)")
    parser.add_argument("--steps", type=int, default=AnnealingConfig.steps,
                        help="annealing steps per chain, the budget (default: %(default)s)")
    parser.add_argument("--max-vertices", type=int, default=None,
                        help="sample at most this many surface vertices per flavour (default: all)")
    parser.add_argument("--report", type=Path, default=None, metavar="FILE.json",
                        help="JSON report (default: <DB>.plan.json next to the database)")
    parser.set_defaults(func=run)


class SerialExecutor(cf.Executor):
    """A concurrent.futures executor that runs each task at submit time (``--workers 1``)."""

    def submit(self, fn, /, *args, **kwargs):
        future: cf.Future = cf.Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as error:  # delivered through the future, like a pool would
            future.set_exception(error)
        return future


def make_executor(workers: int) -> cf.Executor:
    """The executor planning runs on: in-process for one worker, else a process pool. Anything with
    the concurrent.futures interface (e.g. a cluster executor) can replace it."""
    if workers <= 1:
        return SerialExecutor()
    import multiprocessing

    return cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))


def task_seed(seed: int, name: str, flavour: str) -> list[int]:
    """Seed of one (object, flavour) task: independent of worker count and task order."""
    return [int(seed), zlib.crc32(name.encode("utf-8")), FLAVOURS.index(flavour)]


def plan_task(name: str, mesh: Mesh, flavour: str, count: int, config: PlannerConfig, seed: list[int],
              nthreads: int) -> PlanningResult:
    """One (object, flavour) planning job; runs in a worker process (``nthreads`` threads)."""
    return plan_grasps(mesh, flavour, rng=np.random.default_rng(seed), config=config, count=count, name=name,
                       nthreads=nthreads)


def merge_results(name: str, mode: str, parts: list[PlanningResult]) -> PlanningResult:
    """One object's result from its per-flavour parts."""
    requested, stats, traces, reasons, grasps, repairs = {}, {}, {}, [], [], ()
    for part in parts:
        requested.update(part.requested)
        stats.update(part.stats)
        traces.update(part.traces)
        reasons += [r for r in part.reasons if r not in reasons]
        grasps += list(part.grasps)
        repairs = repairs or part.repairs
    return PlanningResult(object_name=name, mode=mode, requested=requested, grasps=tuple(grasps), stats=stats,
                          reasons=tuple(reasons), repairs=tuple(repairs), traces=traces,
                          seconds=sum(p.seconds for p in parts))


def run(args: argparse.Namespace, recorder: Recorder) -> int:
    from ..db import ModelDatabase
    from ..grasping.visualize import log_planning_result

    if args.count < 0:
        raise ConfigError(f"--count must be >= 0, got {args.count}")
    if args.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {args.workers}")
    config = PlannerConfig(grasps_per_flavour=args.count, max_vertices=args.max_vertices,
                           annealing=replace(AnnealingConfig(), steps=args.steps))
    report_path = args.report or args.db.with_name(args.db.name + ".plan.json")
    started = time.perf_counter()
    with ModelDatabase.open(args.db, create=False, readonly=True) as db:
        names = db.object_names() if args.all else list(dict.fromkeys(args.objects))
        if not names:
            raise PlanningError(f"{args.db}: the database holds no objects; add some with `velvet scan`")
        meshes = {name: db.get_object(name).mesh for name in names}  # unknown name -> DatabaseError
    counts = split_counts(args.flavour, args.count)
    nthreads = 1 if args.workers > 1 else 0
    parts: dict[str, list[PlanningResult]] = {name: [] for name in names}
    failures: dict[str, str] = {}
    with make_executor(args.workers) as executor:
        futures = {}
        for name in names:
            for flavour, n in counts.items():
                future = executor.submit(plan_task, name, meshes[name], flavour, n, config,
                                         task_seed(args.seed, name, flavour), nthreads)
                futures[future] = (name, flavour)
        for future in track(cf.as_completed(futures), description="planning", total=len(futures), unit="task"):
            name, flavour = futures[future]
            try:
                parts[name].append(future.result())
            except PlanningError as error:
                failures[name] = str(error)
                log.error("%s", error)
    results = {}
    stored = {}
    with ModelDatabase.open(args.db, create=False) as db:
        for name in names:
            if name in failures:
                continue
            ordered = sorted(parts[name], key=lambda r: MODES.index(next(iter(r.requested))))
            result = merge_results(name, args.flavour, ordered)
            results[name] = result
            planner_config = {"config": to_jsonable(config), "mode": args.flavour, "seed": args.seed}
            ids = db.add_grasps(name, [g.to_record() for g in result.grasps], planner_config=planner_config,
                                replace=True, flavours=list(counts))
            stored[name] = len(ids)
    for name, result in results.items():
        if recorder.enabled:
            log_planning_result(recorder, meshes[name], result, model=config.gripper)
        found = ", ".join(f"{result.count(f)} {f}" for f in counts)
        print(f"{name}: {found} grasps stored ({result.seconds:.1f} s)")
        for reason in result.reasons:
            print(f"  {reason}")
    for name, message in failures.items():
        print(f"{name}: not planned: {message}")
    report = {
        "format": REPORT_FORMAT, "db": str(args.db), "mode": args.flavour, "count": args.count, "seed": args.seed,
        "workers": args.workers, "seconds": time.perf_counter() - started,
        "objects": {name: {**r.report(), "stored": stored[name]} for name, r in results.items()},
        "failed": failures,
    }
    atomic_write_json(report_path, report)
    write_config(report_path, config)
    print(f"report: {report_path}")
    return 2 if failures else 0
