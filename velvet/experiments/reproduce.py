"""``velvet reproduce``: the paper's evaluation end to end, as a resumable DAG of stages.

Stages (each a folder ``OUT/<stage>`` with its completion marker, velvet.experiments.dag)::

    data ──> scans ──> train ──> plan ──┬──> recognition ──> feasibility ──┐
      └────────────────────────────────┼──────────────────────────────────┼──> report
                                        └──> clearing ─────────────────────┘

- data: ``velvet synth markers``, ``velvet synth scan`` of each paper object, ``velvet synth clutter`` (S^I, S^C).
- scans: ``velvet markers`` (the map) and ``velvet scan`` of each object into a model database.
- train: ``velvet train --all`` on a copy of that database.
- plan: ``velvet plan --all`` per flavour (pinch, envelope; the mixed set is half of each) on a copy.
- recognition: velvet.recognition on every observation (tasks: one per scene).
- feasibility: every grasp of every detected object up to motion planning (tasks: observation x object x
  flavour x chunk of grasps; per-task results are kept, so a killed run resumes with the missing tasks).
- clearing: the pick engineer's clear pipeline on the S^C tables with the pinch set, with and without
  pull-in (tasks: one per table and mode); "not available" when that pipeline cannot be imported.
- report: Table II (Markdown + JSON), Fig. 8 (PNG), the clearing table, the paper's qualitative findings.

Tasks run on the executor of velvet.experiments.executor (this process, a local process pool, or a Dask
cluster) with the same task functions.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

from ..datasets.synth.objects import object_names
from ..errors import ConfigError
from ..fileio import atomic_write_json, atomic_write_text, to_jsonable
from ..progress import track
from . import offline
from .dag import Stage, StageContext, run_stages
from .executor import ExecutorSpec, open_executor, run_tasks
from .feasibility import (FEASIBILITY_FLAVOURS, FeasibilityTask, RecognitionTask, chunks, convex_task,
                          feasibility_task,
                          list_observations, mixed_subset, recognize_task, task_seed)

__all__ = ["ReproduceConfig", "QUICK", "FULL", "reproduce", "build_stages", "STAGE_NAMES"]

log = logging.getLogger(__name__)

#: Stage names in dependency order.
STAGE_NAMES = ("data", "scans", "train", "plan", "recognition", "feasibility", "clearing", "report")


@dataclass(frozen=True)
class ReproduceConfig:
    """Size and settings of a reproduction (the defaults are the paper's full study).

    Attributes:
        objects: the database objects (the paper's five).
        marker_views: frames of the synthetic marker-map recording (``velvet synth markers --views``).
        scan_views: frames per synthetic scan recording (``velvet synth scan --views``).
        supersampling: anti-aliasing samples per pixel side of the synthetic renders.
        isolated: S^I observations per object (paper: 3).
        scenes: S^C scenes, each cleared one object at a time (paper: 15, = 60 observations).
        grasps_per_flavour: planned grasps per object and flavour (paper: 400).
        planner_steps: annealing steps per chain (None: the planner's default, Table I).
        planner_max_vertices: surface vertices sampled per flavour (None: all). The planner's cost is
            chains x steps with 4 chains per vertex, independent of the grasp count: box_flat's scan at
            5000 steps took 67 s pinch / 207 s envelope at load ~20 here with all its 218 / 377 vertices.
        energy: the planner's energy ("paper" = Eq. 1 as published, for the reproduction).
        chunk_size: grasps per feasibility task (a task costs a cell set-up of ~0.5 s plus its grasps).
        ik_restarts: IK restarts per grasp (velvet.execution.kinematics.IKConfig).
        motion_time_limit_s: RRT-Connect's budget per grasp (the pick pipeline's 3 s).
        clearing_scenes: S^C tables cleared per mode (with / without pull-in); 0 skips the stage's work.
        clearing_max_looks: looks per clearing run before it stops.
        clearing_layout: "seeded" (the cell's seeded table, what its camera sees) or "scene" (the S^C
            scenes' layouts; see velvet.experiments.clearing).
        seed: seed of planning, feasibility and clearing tasks.
        markers_seed / scan_seed / clutter_seed: seeds of the synthetic data (scripts/eval_recognition's).
    """

    objects: tuple[str, ...] = field(default_factory=lambda: tuple(object_names()))
    marker_views: int = 60
    scan_views: int = 60
    supersampling: int = 2
    isolated: int = 3
    scenes: int = 15
    grasps_per_flavour: int = 400
    planner_steps: int | None = None
    planner_max_vertices: int | None = None
    energy: str = "paper"
    chunk_size: int = 50
    ik_restarts: int = 20
    motion_time_limit_s: float = 3.0
    clearing_scenes: int = 15
    clearing_max_looks: int = 12
    clearing_layout: str = "seeded"
    seed: int = 0
    markers_seed: int = 1
    scan_seed: int = 7
    clutter_seed: int = 3

    def __post_init__(self) -> None:
        known = set(object_names())
        unknown = [o for o in self.objects if o not in known]
        if unknown or not self.objects:
            raise ConfigError(f"objects {','.join(unknown) or '(none)'}: choose from {', '.join(sorted(known))}")
        for name in ("marker_views", "scan_views", "supersampling", "grasps_per_flavour", "chunk_size", "clearing_max_looks"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        for name in ("isolated", "scenes", "clearing_scenes", "ik_restarts"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name.replace('_', '-')} must be >= 0, got {getattr(self, name)}")
        if self.clearing_scenes > self.scenes:
            raise ConfigError(f"clearing-scenes {self.clearing_scenes} > scenes {self.scenes}: the tables are "
                              "the S^C scenes' layouts")
        if self.clearing_layout not in ("seeded", "scene"):
            raise ConfigError(f"clearing layout {self.clearing_layout!r}: use seeded or scene")
        if not self.motion_time_limit_s > 0:
            raise ConfigError(f"motion time limit must be > 0, got {self.motion_time_limit_s}")


#: The paper's full study.
FULL = ReproduceConfig()
#: ``--quick``: a small study - one S^I observation per object, one S^C scene (4 observations), 20 grasps
#: per flavour planned from 30 sampled vertices x 3000 annealing steps, 30-view marker and 24-view scan
#: recordings, one table cleared per mode.
QUICK = ReproduceConfig(marker_views=30, scan_views=24, supersampling=1, isolated=1, scenes=1, grasps_per_flavour=20,
                        chunk_size=10, planner_steps=3000, planner_max_vertices=30, clearing_scenes=1,
                        clearing_max_looks=8)


# ------------------------------------------------------------------------------------------- stages


def _data(config: ReproduceConfig) -> Callable[[StageContext], dict]:
    def run(ctx: StageContext) -> dict:
        return {"seconds": offline.build_synthetic_data(
            ctx.staging, objects=config.objects, markers_seed=config.markers_seed, marker_views=config.marker_views, scan_seed=config.scan_seed,
            scan_views=config.scan_views, clutter_seed=config.clutter_seed, isolated=config.isolated,
            scenes=config.scenes, supersampling=config.supersampling)}
    return run


def _scans(config: ReproduceConfig) -> Callable[[StageContext], dict]:
    def run(ctx: StageContext) -> dict:
        return {"seconds": offline.build_scans(ctx.inputs["data"], ctx.staging, objects=config.objects)}
    return run


def _train(ctx: StageContext) -> dict:
    db = offline.copy_database(ctx.inputs["scans"] / "velvet.db", ctx.staging / "velvet.db")
    return {"seconds": offline.train_models(db, log_path=ctx.staging / offline.COMMAND_LOG)}


def _plan(config: ReproduceConfig, spec: ExecutorSpec) -> Callable[[StageContext], dict]:
    def run(ctx: StageContext) -> dict:
        db = offline.copy_database(ctx.inputs["train"] / "velvet.db", ctx.staging / "velvet.db")
        # velvet plan runs one task per object and flavour in its own pool: more workers than objects only
        # add spawn and JIT start-up (91 s for one object's 4 grasps with 2 workers at load ~20)
        workers = 1 if spec.cluster is not None else max(1, min(spec.workers, len(config.objects)))
        seconds = offline.plan_grasps(db, flavours=FEASIBILITY_FLAVOURS, count=config.grasps_per_flavour,
                                      energy=config.energy, seed=config.seed, steps=config.planner_steps,
                                      max_vertices=config.planner_max_vertices,
                                      workers=workers, log_path=ctx.staging / offline.COMMAND_LOG)
        from ..db import ModelDatabase

        with ModelDatabase.open(db, create=False, readonly=True) as handle:
            counts = {name: handle.grasp_counts(name) for name in config.objects}
        return {"seconds": seconds, "grasps": counts}
    return run


def _task_files(work: Path) -> dict[str, dict]:
    done = {}
    for path in sorted(work.glob("task_*.json")):
        try:
            result = json.loads(path.read_text())
        except ValueError:
            continue  # cannot happen with atomic writes; a damaged file is simply redone
        done[path.stem[len("task_"):]] = result
    return done


def _run_resumable(ctx: StageContext, spec: ExecutorSpec, fn, tasks: dict[str, object], *, description: str,
                   unit: str) -> tuple[dict[str, dict], dict]:
    """Run the tasks {key: spec} not yet in ctx.work; every result saved there as it arrives."""
    done = _task_files(ctx.work)
    todo = {k: t for k, t in tasks.items() if k not in done}
    started = time.perf_counter()
    load_start = os.getloadavg()

    def save(key, result):
        atomic_write_json(ctx.work / f"task_{key}.json", result)
        done[key] = result

    if todo:
        with open_executor(spec) as executor:
            run_tasks(executor, fn, todo, on_result=save,
                      progress=lambda it: track(it, description=description, total=len(todo), unit=unit))
    wall = time.perf_counter() - started
    timing = {"tasks": len(tasks), "run_now": len(todo), "resumed": len(tasks) - len(todo), "wall_s": wall,
              "tasks_per_s": len(todo) / wall if todo and wall > 0 else None, "executor": spec.describe(),
              "load_average_start": load_start, "load_average_end": os.getloadavg()}
    return {k: done[k] for k in tasks}, timing


def _recognition(config: ReproduceConfig, spec: ExecutorSpec) -> Callable[[StageContext], dict]:
    def run(ctx: StageContext) -> dict:
        clutter = ctx.inputs["data"] / "clutter"
        db = ctx.inputs["plan"] / "velvet.db"
        observations = list_observations(clutter, objects=config.objects)
        by_scene: dict[int, list[int]] = {}
        for o in observations:
            by_scene.setdefault(o.scene_id, []).append(o.im_id)
        tasks = {f"{scene_id:06d}": RecognitionTask(str(db), str(clutter / "test" / f"{scene_id:06d}"), tuple(ims),
                                                    tuple(config.objects))
                 for scene_id, ims in by_scene.items()}
        results, timing = _run_resumable(ctx, spec, recognize_task, tasks, description="recognition", unit="scene")
        merged = {}
        for part in results.values():
            merged.update(part)
        document = {"observations": [{**asdict(o), "key": o.key, **merged[o.key]} for o in observations],
                    "timing": timing}
        atomic_write_json(ctx.staging / "recognition.json", document)
        return {"observations": len(observations),
                "detections": sum(len(merged[o.key]["detections"]) for o in observations), "timing": timing}
    return run


def feasibility_tasks(config: ReproduceConfig, recognition: dict, db: Path, convex_cache: Path) -> dict[str, object]:
    """{key: FeasibilityTask} of every observation x detected object x flavour x chunk."""
    from ..db import ModelDatabase

    with ModelDatabase.open(db, create=False, readonly=True) as handle:
        ids = {(name, f): [g.id for g in handle.grasps(name, flavour=f)] for name in config.objects
               for f in FEASIBILITY_FLAVOURS}
    tasks = {}
    for o in recognition["observations"]:
        detections = tuple((d["name"], tuple(float(v) for row in d["T_world_object"] for v in row))
                           for d in o["detections"])
        for name, _ in detections:
            for flavour in FEASIBILITY_FLAVOURS:
                for k, chunk in enumerate(chunks(ids[(name, flavour)], config.chunk_size)):
                    key = f"{o['key']}_{name}_{flavour}_{k:03d}"
                    tasks[key] = FeasibilityTask(key, str(db), o["key"], detections, name, flavour, chunk,
                                                 task_seed(config.seed, key), str(convex_cache), config.ik_restarts,
                                                 config.motion_time_limit_s)
    return tasks


def _feasibility(config: ReproduceConfig, spec: ExecutorSpec) -> Callable[[StageContext], dict]:
    def run(ctx: StageContext) -> dict:
        recognition = json.loads((ctx.inputs["recognition"] / "recognition.json").read_text())
        db = ctx.inputs["plan"] / "velvet.db"
        cache = ctx.out / "cache" / "convex"
        tasks = feasibility_tasks(config, recognition, db, cache)
        detected = sorted({t.target for t in tasks.values()})
        with open_executor(spec) as executor:  # convex parts once per object, into the shared cache
            run_tasks(executor, convex_task, {n: (str(db), n, str(cache)) for n in detected},
                      on_result=lambda name, parts: log.info("%s: %d convex parts", name, parts),
                      progress=lambda it: track(it, description="convex parts", total=len(detected), unit="object"))
        results, timing = _run_resumable(ctx, spec, feasibility_task, tasks, description="feasibility", unit="task")
        from ..db import ModelDatabase

        with ModelDatabase.open(db, create=False, readonly=True) as handle:
            energies = {(name, f): {g.id: g.energy for g in handle.grasps(name, flavour=f)}
                        for name in config.objects for f in FEASIBILITY_FLAVOURS}
        mixed = {key: mixed_subset(e) for key, e in energies.items()}
        outcomes: dict[tuple[str, str, str], dict[int, str]] = {}
        for key, task in tasks.items():
            per = outcomes.setdefault((task.observation, task.target, task.flavour), {})
            per.update({int(k): v for k, v in results[key]["grasps"].items()})
        rows, reasons = [], {}
        for o in recognition["observations"]:
            for d in o["detections"]:
                name = d["name"]
                feasible = {}
                for flavour in FEASIBILITY_FLAVOURS:
                    per = outcomes.get((o["key"], name, flavour), {})
                    feasible[flavour] = sum(v == "feasible" for v in per.values())
                    for v in per.values():
                        reasons.setdefault(flavour, {}).setdefault(v, 0)
                        reasons[flavour][v] += 1
                feasible["mixed"] = sum(outcomes.get((o["key"], name, f), {}).get(g) == "feasible"
                                        for f in FEASIBILITY_FLAVOURS for g in mixed[(name, f)])
                rows.append({"observation": o["key"], "subset": o["subset"], "n_objects": len(o["objects_present"]),
                             "object": name, "score": d["score"], "feasible": feasible,
                             "tested": {f: len(outcomes.get((o["key"], name, f), {})) for f in FEASIBILITY_FLAVOURS}})
        task_walls = [r["wall_s"] for r in results.values()]
        timing.update({"grasps_tested": sum(len(t.grasp_ids) for t in tasks.values()),
                       "task_wall_s_mean": sum(task_walls) / len(task_walls) if task_walls else None})
        atomic_write_json(ctx.staging / "feasibility.json", {"rows": rows, "reasons": reasons, "timing": timing})
        return {"rows": len(rows), "tasks": len(tasks), "timing": timing}
    return run


def _clearing(config: ReproduceConfig, spec: ExecutorSpec) -> Callable[[StageContext], dict]:
    def run(ctx: StageContext) -> dict:
        try:
            from .clearing import ClearingTask, clearing_task
            from ..execution.pick import open_session  # noqa: F401  (the pick engineer's pipeline)
        except ImportError as error:
            note = f"the clear pipeline (velvet.execution.pick) cannot be imported: {error}"
            atomic_write_json(ctx.staging / "clearing.json", {"available": False, "note": note})
            return {"available": False, "note": note}
        scenes = json.loads((ctx.inputs["data"] / "clutter" / "scenes.json").read_text())["S_C"]
        db = ctx.inputs["plan"] / "velvet.db"
        tasks = {}
        for entry in scenes[: config.clearing_scenes]:
            for pull_in in (True, False):
                key = f"{int(entry['scene_id']):06d}_{'pull_in' if pull_in else 'no_pull_in'}"
                tasks[key] = ClearingTask(key, str(db), str(ctx.inputs["data"] / "clutter"), int(entry["scene_id"]),
                                          tuple(config.objects), pull_in,
                                          task_seed(config.seed, f"{int(entry['scene_id']):06d}"),
                                          str(ctx.out / "cache" / "convex"), config.clearing_max_looks,
                                          config.clearing_layout)
        results, timing = _run_resumable(ctx, spec, clearing_task, tasks, description="clearing", unit="table")
        atomic_write_json(ctx.staging / "clearing.json", {"available": True, "runs": list(results.values()),
                                                          "timing": timing})
        return {"available": True, "tables": len(tasks), "timing": timing}
    return run


def _report(config: ReproduceConfig, size: str) -> Callable[[StageContext], dict]:
    def run(ctx: StageContext) -> dict:
        from .report import clearing_summary, figure_8, qualitative_checks, report_markdown, table_ii, \
            table_ii_markdown

        feasibility = json.loads((ctx.inputs["feasibility"] / "feasibility.json").read_text())
        recognition = json.loads((ctx.inputs["recognition"] / "recognition.json").read_text())
        clearing = json.loads((ctx.inputs["clearing"] / "clearing.json").read_text())
        rows = feasibility["rows"]
        table = table_ii(rows)
        checks = qualitative_checks(rows)
        modelled = set(config.objects)
        instances = sum(len(modelled & set(o["objects_present"])) for o in recognition["observations"])
        detected = sum(sum(d["name"] in o["objects_present"] for d in o["detections"])
                       for o in recognition["observations"])
        detection = {"observations": len(recognition["observations"]), "instances": instances, "detected": detected,
                     "false": sum(len(o["detections"]) for o in recognition["observations"]) - detected}
        clearing_table = clearing_summary(clearing["runs"]) if clearing.get("available") else None
        figure = figure_8(table, ctx.staging / "fig8.png")
        from .report import PAPER_CLEARING, PAPER_TABLE_II

        document = {"size": size, "config": to_jsonable(config), "table_ii": table, "paper_table_ii": PAPER_TABLE_II,
                    "checks": checks, "detection": detection, "clearing": clearing_table,
                    "clearing_note": clearing.get("note"), "paper_clearing": PAPER_CLEARING,
                    "reasons": feasibility["reasons"], "feasibility_timing": feasibility["timing"]}
        atomic_write_json(ctx.staging / "table_ii.json", document)
        atomic_write_text(ctx.staging / "table_ii.md", table_ii_markdown(table))
        atomic_write_text(ctx.staging / "report.md", report_markdown(
            table=table, checks=checks, clearing=clearing_table, clearing_note=clearing.get("note"),
            detection=detection, figure=figure.name, size=size))
        return {"checks": {k: v["holds"] for k, v in checks.items()}, "detection": detection}
    return run


def build_stages(config: ReproduceConfig, spec: ExecutorSpec, *, size: str = "custom") -> list[Stage]:
    """The DAG. Stage configs hold what changes their outputs (not the executor: results do not depend on it)."""
    offline_config = {k: getattr(config, k) for k in ("objects", "marker_views", "scan_views", "supersampling", "isolated", "scenes",
                                                      "markers_seed", "scan_seed", "clutter_seed")}
    plan_config = {k: getattr(config, k) for k in ("grasps_per_flavour", "planner_steps", "planner_max_vertices",
                                                   "energy", "seed")}
    feasibility_config = {k: getattr(config, k) for k in ("chunk_size", "ik_restarts", "motion_time_limit_s",
                                                          "seed")}
    clearing_config = {k: getattr(config, k) for k in ("clearing_scenes", "clearing_max_looks", "clearing_layout",
                                                    "seed")}
    return [
        Stage("data", _data(config), offline_config),
        Stage("scans", _scans(config), {"objects": config.objects}, after=("data",)),
        Stage("train", _train, {}, after=("scans",)),
        Stage("plan", _plan(config, spec), plan_config, after=("train",)),
        Stage("recognition", _recognition(config, spec), {}, after=("data", "plan")),
        Stage("feasibility", _feasibility(config, spec), feasibility_config, after=("recognition", "plan")),
        Stage("clearing", _clearing(config, spec), clearing_config, after=("data", "plan")),
        Stage("report", _report(config, size), {"size": size}, after=("feasibility", "recognition", "clearing")),
    ]


def reproduce(out: Path, config: ReproduceConfig = FULL, *, spec: ExecutorSpec = ExecutorSpec(),
              size: str = "custom", only=None) -> dict[str, dict]:
    """Run (or resume) the reproduction into ``out``; {stage: marker}."""
    out = Path(out).resolve()  # the velvet commands run as child processes: absolute paths
    return run_stages(out, build_stages(config, spec, size=size), only=only)


def quick_config(**overrides) -> ReproduceConfig:
    """QUICK with some fields replaced."""
    return replace(QUICK, **overrides)
