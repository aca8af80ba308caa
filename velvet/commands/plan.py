"""``velvet plan --db DB --object NAME --flavor pinch|envelope|mixed``: plan grasps into the database."""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import logging
import os
import signal
import threading
import time
import zlib
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..errors import ConfigError, DatabaseError, PlanningError
from ..experiments.executor import SerialExecutor  # the one in-process executor (also `reproduce`'s)
from ..fileio import StagedOutputs, config_path_for, json_bytes, to_jsonable
from ..grasping.annealing import AnnealingConfig
from ..grasping.energy import ENERGIES
from ..grasping.planner import FLAVOURS, MODES, PlannerConfig, PlanningResult, split_counts, plan_grasps
from ..mesh import Mesh
from ..progress import track
from ..viz import Recorder
from . import COMMANDS
from ._checks import add_busy_timeout, at_least, busy_timeout, check_outputs, check_seed, print_json

log = logging.getLogger(__name__)

#: Version of the JSON report layout.
REPORT_FORMAT = 1
#: How often a pool worker checks that the process that started it is still alive, seconds: a
#: worker whose parent was killed (kill -9, a crash) exits within this time instead of planning on
#: for nobody and holding its memory.
PARENT_WATCH_INTERVAL_S = 0.5
#: Spare bytes in the staged report per object, for what the database write changes (a refused object).
REPORT_RESERVE_BYTES_PER_OBJECT = 1024
#: After an interrupt, wait this long for terminated workers to exit before killing them, seconds.
WORKER_EXIT_WAIT_S = 1.0


def register(subparsers, parents) -> None:
    parser = subparsers.add_parser(
        "plan", parents=parents, help=COMMANDS["plan"],
        description=(
            "Plan grasps for the Velvet Fingers gripper (a contact energy, velvet's or the paper's Eq. 1, minimised "
            "by simulated annealing over wrist distance, roll, pitch and opening, Algorithm 1 with Table I defaults) "
            "for one or more objects of a model database and store them there, replacing that object's grasps of "
            "the planned flavours; --verify N tests the N best per flavour in simulation and stores the outcomes. "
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
    parser.add_argument("--cluster", default=None, metavar="ADDRESS",
                        help="plan on a Dask cluster instead (tcp://host:8786, or local:N for N processes here), the "
                             "executor `velvet reproduce` uses; needs `pip install velvet-grasp[cluster]`")
    parser.add_argument("--seed", type=int, default=0, help="random seed (same seed, same grasps)")
    parser.add_argument("--steps", type=int, default=AnnealingConfig.steps,
                        help="annealing steps per chain, the budget (default: %(default)s)")
    parser.add_argument("--max-vertices", type=int, default=None,
                        help="sample at most this many surface vertices per flavour (default: all)")
    parser.add_argument("--report", type=Path, default=None, metavar="FILE.json",
                        help="JSON report (default: <DB>.plan.json next to the database)")
    parser.add_argument("--json", action="store_true",
                        help="print a one-line JSON summary on stdout instead of the text lines")
    parser.add_argument("--energy", choices=ENERGIES, default=PlannerConfig.energy,
                        help="energy minimised: velvet (Eq. 1 recalibrated + a friction-cone term across the fingers) "
                             "or paper (Eq. 1 as published, for the reproduction; default: %(default)s)")
    parser.add_argument("--verify", type=int, default=0, metavar="N",
                        help="close, lift and shake the simulated gripper at the N lowest-energy grasps per flavour "
                             "(pybullet) and store each outcome with its grasp (default: 0 = none)")
    parser.add_argument("--verify-pull-in", action="store_true",
                        help="with --verify: run the executor's grasp routine (close, pull the object in with the "
                             "belts, squeeze) instead of the issue's close-and-squeeze test, so the outcomes predict "
                             "`velvet pick`/`velvet clear` with their default pull-in")
    add_busy_timeout(parser)
    parser.set_defaults(func=run)


def _watch_parent(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(PARENT_WATCH_INTERVAL_S)
    os._exit(1)  # the parent is gone: nobody wants this work


def _worker_init(parent_pid: int) -> None:
    """Pool worker set-up: Ctrl-C goes to the parent only (it stops the workers itself), and a
    worker exits by itself when its parent disappears."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True, name="parent-watch").start()


def make_executor(workers: int) -> cf.Executor:
    """The executor planning runs on: in-process for one worker, else a process pool. Anything with
    the concurrent.futures interface (e.g. a cluster executor) can replace it."""
    if workers <= 1:
        return SerialExecutor()
    import multiprocessing

    return cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                  initializer=_worker_init, initargs=(os.getpid(),))


def stop_executor(executor: cf.Executor) -> None:
    """Stop an executor now: cancel queued tasks and end running worker processes (an interrupt
    must not wait minutes for annealing chains nobody will store)."""
    processes = list((getattr(executor, "_processes", None) or {}).values())
    for process in processes:
        process.terminate()
    executor.shutdown(wait=False, cancel_futures=True)
    deadline = time.monotonic() + WORKER_EXIT_WAIT_S
    for process in processes:
        process.join(max(0.0, deadline - time.monotonic()))
        if process.is_alive():
            process.kill()
            process.join()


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


def verify_grasps(mesh: Mesh, name: str, result: PlanningResult, n: int, *, seed: int, pull_in: bool = False) -> dict:
    """{index into result.grasps: outcome dict} of the simulated closing-and-lift test
    (velvet.execution.grasp_test, with the belts' pull-in if ``pull_in``) on the ``n`` lowest-energy grasps
    per flavour."""
    from ..execution.config import GraspTestConfig
    from ..execution.grasp_test import grasp_outcome

    config = GraspTestConfig(pull_in=pull_in)
    chosen = []
    for flavour in FLAVOURS:
        of_flavour = [k for k, g in enumerate(result.grasps) if g.flavour == flavour]
        chosen += sorted(of_flavour, key=lambda k: result.grasps[k].energy)[:n]
    outcomes = {}
    for k in track(chosen, description=f"verifying {name}", total=len(chosen), unit="grasp"):
        g = result.grasps[k]
        outcomes[k] = grasp_outcome(mesh, g.T_object_gripper, g.alpha_rad, name=name, seed=seed, config=config).to_dict()
    return outcomes


def _verification_summary(result: PlanningResult, ids: list[int], outcomes: dict) -> dict:
    """{flavour: {tested, held}} of the verified grasps."""
    flavour_of = {grasp_id: g.flavour for grasp_id, g in zip(ids, result.grasps)}
    summary: dict[str, dict] = {}
    for grasp_id, outcome in outcomes.items():
        entry = summary.setdefault(flavour_of[grasp_id], {"tested": 0, "held": 0})
        entry["tested"] += 1
        entry["held"] += int(bool(outcome.get("success")))
    return summary


def _check_arguments(args: argparse.Namespace) -> None:
    at_least(args.count, "--count", 1, "0 would plan nothing and delete the stored grasps (remove an object's "
             "grasps with `velvet db remove` or re-plan with a positive count)")
    at_least(args.workers, "--workers", 1)
    if args.cluster is not None:
        from ..experiments.executor import ExecutorSpec

        ExecutorSpec(workers=args.workers, cluster=args.cluster)  # a malformed address is refused here
    at_least(args.steps, "--steps", 1)
    at_least(args.max_vertices, "--max-vertices", 1, "0 would try no vertex and replace the stored grasps with none")
    at_least(args.verify, "--verify", 0)
    if args.verify_pull_in and not args.verify:
        raise ConfigError("--verify-pull-in changes how --verify N tests grasps; give --verify N too (N: the "
                         "lowest-energy grasps per flavour to test)")
    check_seed(args.seed)


def _plan_all(tasks: list[tuple], workers: int, parts: dict, failures: dict, *, cluster: str | None = None) -> None:
    """Run the (name, flavour, args) planning tasks; results into ``parts``, PlanningErrors into ``failures``.

    One worker plans in this process, task by task, so the progress bar moves as tasks finish; several
    plan in a process pool that an interrupt (Ctrl-C, SIGTERM) stops at once, workers included; with
    ``cluster`` the tasks go to a Dask cluster through velvet.experiments.executor (reproduce's executor).
    """
    def record(name: str, future: cf.Future) -> None:
        try:
            parts[name].append(future.result())
        except PlanningError as error:
            failures[name] = str(error)
            log.error("%s", error)

    def collect(executor: cf.Executor) -> None:
        futures = {executor.submit(plan_task, *task_args): name for name, flavour, task_args in tasks}
        for future in track(cf.as_completed(futures), description="planning", total=len(futures), unit="task"):
            record(futures[future], future)

    if cluster is not None:
        from ..experiments.executor import ExecutorSpec, open_executor

        with open_executor(ExecutorSpec(workers=workers, cluster=cluster)) as executor:
            collect(executor)
        return
    if workers <= 1:
        executor = SerialExecutor()
        for name, flavour, task_args in track(tasks, description="planning", total=len(tasks), unit="task"):
            record(name, executor.submit(plan_task, *task_args))
        return
    executor = make_executor(workers)
    try:
        collect(executor)
    except BaseException:
        stop_executor(executor)
        raise
    executor.shutdown(wait=True)


def run(args: argparse.Namespace, recorder: Recorder) -> int:
    from ..db import MeshChangedError, ModelDatabase
    from ..grasping.visualize import log_planning_result

    _check_arguments(args)
    timeout_s = busy_timeout(args)
    config = PlannerConfig(grasps_per_flavour=args.count, max_vertices=args.max_vertices,
                           annealing=replace(AnnealingConfig(), steps=args.steps), energy=args.energy)
    report_path = args.report or args.db.with_name(args.db.name + ".plan.json")
    started = time.perf_counter()
    with ModelDatabase.open(args.db, create=False, readonly=True) as db:
        names = db.object_names() if args.all else list(dict.fromkeys(args.objects))
        if not names:
            raise PlanningError(f"{args.db}: the database holds no objects; add some with `velvet scan`")
        records = {name: db.get_object(name) for name in names}  # unknown name -> DatabaseError
    meshes = {name: record.mesh for name, record in records.items()}
    # each plan is bound to the mesh it was computed on: a `scan --replace` meanwhile makes the store refuse
    mesh_shas = {name: record.mesh_sha256 for name, record in records.items()}
    # every output checked before minutes of planning (and never the database itself)
    check_outputs({"--report": report_path}, db=args.db, with_config=True)
    # a flavour that gets no grasp to plan (mixed with --count 1) keeps its stored grasps
    counts = {flavour: n for flavour, n in split_counts(args.flavour, args.count).items() if n > 0}
    nthreads = 1 if args.workers > 1 or args.cluster is not None else 0
    parts: dict[str, list[PlanningResult]] = {name: [] for name in names}
    failures: dict[str, str] = {}
    tasks = [(name, flavour, (name, meshes[name], flavour, n, config, task_seed(args.seed, name, flavour), nthreads))
             for name in names for flavour, n in counts.items()]
    log.info("planning %d %s grasps for %s (%d tasks, %d worker%s)", args.count, args.flavour, ", ".join(names),
             len(tasks), args.workers, "" if args.workers == 1 else "s")
    _plan_all(tasks, args.workers, parts, failures, cluster=args.cluster)
    results = {}
    for name in names:
        if name in failures:
            continue
        ordered = sorted(parts[name], key=lambda r: MODES.index(next(iter(r.requested))))
        results[name] = merge_results(name, args.flavour, ordered)
    report = {
        "format": REPORT_FORMAT, "db": str(args.db), "mode": args.flavour, "count": args.count, "seed": args.seed,
        "workers": args.workers, "seconds": time.perf_counter() - started,
        "objects": {name: {**r.report(), "stored": len(r.grasps)} for name, r in results.items()},
        "failed": failures,
    }
    planner_config = {"config": to_jsonable(config), "mode": args.flavour, "seed": args.seed}
    # the simulated tests take seconds per grasp: run before the database is locked for writing
    tested = {name: verify_grasps(meshes[name], name, result, args.verify, seed=args.seed, pull_in=args.verify_pull_in)
              for name, result in results.items()} if args.verify else {}
    with StagedOutputs() as outputs:
        # written beside their targets before the database changes: a full disk stops here
        outputs.add(report_path, json_bytes(report), reserve=REPORT_RESERVE_BYTES_PER_OBJECT * (1 + len(results)))
        outputs.add(config_path_for(report_path), json_bytes({"type": type(config).__name__, "config": config}))
        stored = {}
        verified: dict[str, dict] = {}
        if results:
            with ModelDatabase.open(args.db, create=False, busy_timeout_s=timeout_s) as db:
                for name, result in list(results.items()):
                    try:
                        ids = db.add_grasps(name, [g.to_record() for g in result.grasps],
                                            planner_config=planner_config, replace=True, flavours=list(counts),
                                            mesh_sha256=mesh_shas[name])
                    except DatabaseError as error:
                        if not isinstance(error, MeshChangedError) and db.has_object(name):
                            raise
                        # the mesh changed (or the object went) while planning: this object is refused, the
                        # others are stored
                        failures[name] = str(error)
                        log.error("%s", error)
                        del results[name]
                        continue
                    stored[name] = len(ids)
                    if name in tested:  # simulated before the database was opened for writing
                        outcomes = {ids[k]: outcome for k, outcome in tested[name].items()}
                        db.set_grasp_outcomes(name, outcomes)
                        verified[name] = _verification_summary(result, ids, outcomes)
        # the report says what was stored (an object refused above leaves the list)
        report["objects"] = {name: {**r.report(), "stored": stored[name],
                                    **({"verified": verified[name]} if name in verified else {})}
                             for name, r in results.items()}
        report["failed"] = failures
        outputs.rewrite(report_path, json_bytes(report))
        outputs.commit()
    for name, result in results.items():
        if recorder.enabled:
            log_planning_result(recorder, meshes[name], result, model=config.gripper)
    if args.json:
        print_json({"db": str(args.db), "report": str(report_path), "mode": args.flavour, "seed": args.seed,
                    "objects": {name: {"stored": stored[name], "found": {f: r.count(f) for f in counts},
                                       "seconds": round(r.seconds, 3), "reasons": list(r.reasons)}
                                for name, r in results.items()},
                    "failed": failures})
        return 2 if failures else 0
    for name, result in results.items():
        found = ", ".join(f"{result.count(f)} {f}" for f in counts)
        print(f"{name}: {found} grasps stored ({result.seconds:.1f} s)")
        for flavour, summary in verified.get(name, {}).items():
            print(f"  {flavour}: {summary['held']} of the {summary['tested']} lowest-energy grasps hold in simulation")
        for reason in result.reasons:
            print(f"  {reason}")
    for name, message in failures.items():
        print(f"{name}: not planned: {message}")
    print(f"report: {report_path}")
    return 2 if failures else 0
