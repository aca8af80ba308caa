"""Clutter clearing (paper Sec. IV-C) as tasks: the pick engineer's clear pipeline on the S^C tables.

One task per (S^C scene, pull-in on/off). Layout (``layout``):

- ``"seeded"`` (default): the cell's own seeded table (velvet.execution.scene.seeded_table, as ``velvet
  clear --seed``) with the scene's seed, in :data:`SEEDED_REGION`; when the objects do not fit there in
  its draws, the scene's layout (below), said in the result's notes. The S^C layouts spread the objects over a 0.25 m radius, wider
  than the pick cell's look camera sees (x < -0.2 m is out of its image): on the first quick run the flat
  box of an S^C layout at x = -0.15 m (reaching to -0.26 m) was never detected, so the table was "clear"
  with the box still on it.
- ``"scene"``: the database objects (our scans) stand where the scene's first image (all objects) has
  the generator's objects - ``T_world_object = T_cell_synth @ T_synth_model @ T_model_object`` with the
  scan's stored alignment (``db.model_alignment``); an object without one is placed by seeded_table.

velvet.execution.pick then clears the table with the pinch set (PickSession.clear: look, recognise, ranked
grasps, first feasible, close, pull in or not, lift, hold, bin, look again). The result is the clear
pipeline's own report (attempts, successes, drops, every rejected grasp's reason).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .. import geometry
from .feasibility import T_cell_synth

__all__ = ["ClearingTask", "clearing_task", "scene_layout"]

log = logging.getLogger(__name__)

#: The seeded tables' placement region: the cell's default (x within +-0.12 m, 4 cm gaps) does not hold the
#: five paper objects (the flat box alone is 0.33 m across its corners); x within +-0.15 m stays inside
#: the look camera's view (x < -0.2 m is outside it), gaps of 1 cm as in the S^C scenes.
SEEDED_REGION = {"region_x_m": (-0.15, 0.15), "region_y_m": (-0.28, 0.28), "clearance_m": 0.01}


@dataclass(frozen=True)
class ClearingTask:
    """Clear one S^C table.

    Attributes:
        key: task key (scene and mode), its result file name.
        db: the model database file.
        clutter: the clutter set folder.
        scene_id: the S^C scene whose first image gives the layout.
        objects: database objects on the table.
        pull_in: run the pull-in.
        seed: the run's seed (sensor noise, IK restarts, planner seeds).
        convex_cache: shared convex-decomposition cache folder.
        max_looks: the clear run's bound on looks.
        layout: "seeded" or "scene" (see the module docstring).
    """

    key: str
    db: str
    clutter: str
    scene_id: int
    objects: tuple[str, ...]
    pull_in: bool
    seed: int
    convex_cache: str | None
    max_looks: int
    layout: str = "seeded"


def scene_layout(clutter: Path, scene_id: int, db, names) -> tuple[list[np.ndarray], list[str]]:
    """T_world_object (cell) of the database objects ``names`` in the first image of an S^C scene, and notes."""
    from ..datasets.bop import read_bop_scene

    scenes = json.loads((Path(clutter) / "scenes.json").read_text())
    ids = {v["name"]: int(k) for k, v in scenes["objects"].items()}
    scene = read_bop_scene(Path(clutter) / "test" / f"{scene_id:06d}")
    first = scene.image_ids[0]
    T_synth_camera = geometry.invert(scene.T_camera_world(first))
    truth = {o.obj_id: o.T_camera_object for o in scene.objects(first)}
    poses, notes = [], []
    for name in names:
        alignment = db.model_alignment(name)
        generator_name = alignment.model_name if alignment is not None else name
        if alignment is None or ids.get(generator_name) not in truth:
            poses.append(None)
            notes.append(f"{name}: no model alignment or not in scene {scene_id}: placed by seeded_table")
            continue
        poses.append(T_cell_synth() @ T_synth_camera @ truth[ids[generator_name]] @ alignment.T_model_object)
    return poses, notes


def clearing_task(task: ClearingTask) -> dict:
    """The clear pipeline's report for one table (see the module docstring)."""
    from ..db import ModelDatabase
    from ..execution.config import ObjectConfig
    from ..execution.pick import ClearConfig, PickConfig, load_table_objects, open_session
    from ..execution.scene import CellConfig, SceneError, seeded_table

    started = time.perf_counter()
    rng = np.random.default_rng(task.seed)
    # the paper's protocol: its ranking of the stored grasps, none turned by symmetries or reordered by
    # simulated outcomes (velvet's defaults for both)
    config = PickConfig(flavour="pinch", pull_in=task.pull_in, verified_grasps="ignore", symmetry_turns=1)
    cell_config = CellConfig(objects=ObjectConfig(cache_dir=task.convex_cache))
    with ModelDatabase.open(task.db, create=False, readonly=True) as db:
        names = list(task.objects)
        if task.layout == "scene":
            poses, notes = scene_layout(Path(task.clutter), task.scene_id, db, names)
        else:
            poses, notes = [None] * len(names), [f"seeded table (seed {task.seed})"]
        table_objects = load_table_objects(db, names)
        if any(p is None for p in poses):
            try:
                fallback = seeded_table([(t.name, t.mesh) for t in table_objects], rng=rng,
                                        config=replace(cell_config, **SEEDED_REGION))
            except SceneError as error:  # the five objects need more room than the camera's region
                if task.layout == "scene":
                    raise
                notes.append(f"seeded table impossible ({error}); the S^C scene's layout instead")
                poses, more = scene_layout(Path(task.clutter), task.scene_id, db, names)
                notes += more
                fallback = [None] * len(names)
            poses = [p if p is not None else f for p, f in zip(poses, fallback)]
        session = open_session(db, names, poses, config=config, cell_config=cell_config, rng=rng,
                               table_objects=table_objects)
    with session.cell:
        result = session.clear(config=ClearConfig(pick=config, max_looks=task.max_looks))
    report = result.report()
    return {"key": task.key, "scene_id": task.scene_id, "pull_in": task.pull_in, "objects": names,
            "layout_notes": notes, "retrieved": len(result.retrieved), "attempts": result.attempts,
            "successes": result.successes, "drops": result.drops, "remaining": list(result.remaining),
            "knocked_off": list(result.knocked_off), "never_detected": list(result.never_detected),
            "looks": result.looks, "stop_reason": result.stop_reason, "wall_s": time.perf_counter() - started,
            "report": report}
