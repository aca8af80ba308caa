"""The feasibility study (paper Sec. IV-B) as independent tasks: recognise, then test grasps up to motion planning.

Observations are the BOP images of ``velvet synth clutter`` (S^I: objects alone, S^C: all objects cleared
one at a time). Each is put in front of the robot of the pick cell (velvet.execution.scene): the synthetic
scene's world frame (table top at z = 0, objects within 0.25 m of the table centre) is the cell's table
centre on its top, ``T_cell_synth`` = a lift by the table height; the camera is where the image says
(``cam_R_w2c``). Then:

1. :func:`recognize_task` (one per scene): velvet.recognition on every image of the scene with the
   database's models -> detections (name, score, T_world_object in the cell). The simulator's and the
   generator's true poses are never used for this.
2. :func:`feasibility_task` (one per observation x detected object x flavour x chunk of grasps): a cell
   whose obstacle map is exactly the detected objects at their detected poses (the robot knows nothing
   else), the arm at the pick pipeline's look pose, and for every grasp of the chunk the pick pipeline's
   own feasibility test (velvet.execution.pick.PickSession.feasible: IK verified by FK and collision-free
   at the goal, a collision-free pre-grasp, the straight approach, an RRT-Connect path to the pre-grasp
   re-checked densely). Nothing is executed. Result: per grasp feasible or the reason it was rejected.

Everything a task needs is in its (picklable, JSON-able) spec and the database file, so the same task
function runs in this process, a local process pool or on Dask workers that see the same paths.
Seeds are per task (derived from the study seed and the task's key), so results do not depend on the
worker count or the order tasks finish in.
"""

from __future__ import annotations

import logging
import os
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .. import geometry

__all__ = ["Observation", "RecognitionTask", "FeasibilityTask", "recognize_task", "feasibility_task",
           "list_observations", "convex_task", "T_CELL_SYNTH_HEIGHT_M", "FEASIBILITY_FLAVOURS", "task_seed"]

log = logging.getLogger(__name__)

#: Flavours whose grasps are tested; the mixed set is half of each (see velvet.experiments.study).
FEASIBILITY_FLAVOURS = ("pinch", "envelope")
#: Height of the cell's table top above its world origin (velvet.execution.config.WorldConfig default),
#: where the synthetic scenes' table top (z = 0) goes.
T_CELL_SYNTH_HEIGHT_M = 0.70


@dataclass(frozen=True)
class Observation:
    """One image of the clutter set.

    Attributes:
        subset: "S_I" or "S_C".
        scene_id / im_id: the BOP image.
        objects_present: names of the generator's objects in the image (ground truth: for grouping only).
    """

    subset: str
    scene_id: int
    im_id: int
    objects_present: tuple[str, ...]

    @property
    def key(self) -> str:
        return f"{self.scene_id:06d}_{self.im_id:06d}"


@dataclass(frozen=True)
class RecognitionTask:
    """Recognise the database objects in the images of one scene.

    Attributes:
        db: the model database file.
        scene_dir: the BOP scene folder.
        image_ids: the images to run.
        objects: database objects to look for.
    """

    db: str
    scene_dir: str
    image_ids: tuple[int, ...]
    objects: tuple[str, ...]


@dataclass(frozen=True)
class FeasibilityTask:
    """Test the grasps ``grasp_ids`` of ``target`` (flavour ``flavour``) in one observation.

    Attributes:
        key: unique task key (observation, object, flavour, chunk) - also its result file name.
        db: the model database file.
        observation: the observation key.
        detections: ((name, T_world_object as 16 floats row-major), ...) the observation's detections.
        target: the detected object whose grasps are tested.
        flavour: "pinch" or "envelope".
        grasp_ids: the database ids of the grasps of this chunk.
        seed: the task's seed.
        convex_cache: folder of the convex-decomposition cache shared by all workers (None: memory only).
        ik_restarts / motion_time_limit_s: the feasibility test's budget per grasp.
    """

    key: str
    db: str
    observation: str
    detections: tuple[tuple[str, tuple[float, ...]], ...]
    target: str
    flavour: str
    grasp_ids: tuple[int, ...]
    seed: int
    convex_cache: str | None
    ik_restarts: int
    motion_time_limit_s: float


def task_seed(seed: int, *parts: str) -> int:
    """A task's seed from the study seed and its key parts (independent of order and worker count)."""
    value = int(seed) & 0xFFFFFFFF
    for part in parts:
        value = zlib.crc32(part.encode("utf-8"), value)
    return value


def T_cell_synth() -> np.ndarray:
    """(4, 4) the synthetic scenes' world (table top z = 0) in the cell's world."""
    return geometry.make_transform(None, [0.0, 0.0, T_CELL_SYNTH_HEIGHT_M])


def list_observations(clutter: Path, *, objects: Sequence[str]) -> list[Observation]:
    """The clutter set's images: S^I scenes of the given objects, and every S^C image."""
    import json

    from ..datasets.bop import read_bop_scene

    scenes = json.loads((Path(clutter) / "scenes.json").read_text())
    names = {int(k): v["name"] for k, v in scenes["objects"].items()}
    wanted = set(objects)
    out = []
    for subset in ("S_I", "S_C"):
        for entry in scenes[subset]:
            scene_id = int(entry["scene_id"])
            scene = read_bop_scene(Path(clutter) / "test" / f"{scene_id:06d}")
            for im_id in scene.image_ids:
                present = tuple(sorted(names[o.obj_id] for o in scene.objects(im_id)))
                if subset == "S_I" and not wanted & set(present):
                    continue  # an isolated object we have no model of: nothing to detect
                out.append(Observation(subset, scene_id, int(im_id), present))
    return out


def recognize_task(task: RecognitionTask) -> dict:
    """{observation key: {"detections": [{name, score, T_world_object}], "wall_s", "T_world_camera"}}."""
    from ..datasets.bop import read_bop_scene
    from ..db import ModelDatabase
    from ..recognition import ModelLibrary, RecognitionConfig, load_models, recognize

    with ModelDatabase.open(task.db, create=False, readonly=True) as db:
        library = ModelLibrary.build(load_models(db, list(task.objects)))
    scene = read_bop_scene(task.scene_dir)
    config = RecognitionConfig()
    out = {}
    scene_id = int(Path(task.scene_dir).name)
    for im_id in task.image_ids:
        frame = scene.frame(im_id)
        T_world_camera = T_cell_synth() @ frame.T_world_camera
        started = time.perf_counter()
        result = recognize(frame, library, config=config)
        wall = time.perf_counter() - started
        best: dict[str, object] = {}
        for d in result.detections:  # one body per name in the cell: the best-scored detection of each
            if d.name not in best or d.score > best[d.name].score:
                best[d.name] = d
        detections = [{"name": d.name, "score": float(d.score),
                       "T_world_object": (T_world_camera @ d.T_camera_object).tolist()}
                      for d in sorted(best.values(), key=lambda d: -d.score)]
        out[f"{scene_id:06d}_{int(im_id):06d}"] = {"detections": detections, "wall_s": wall,
                                                   "all_detections": len(result.detections),
                                                   "T_world_camera": T_world_camera.tolist()}
    return out


def feasibility_task(task: FeasibilityTask) -> dict:
    """{"key", "grasps": {grasp_id: "feasible" | reason}, "wall_s", "pid"} for one chunk (see module docs)."""
    from ..db import ModelDatabase
    from ..execution.config import ObjectConfig
    from ..execution.kinematics import IKConfig
    from ..execution.motion import MotionConfig
    from ..execution.pick import ObjectData, PickConfig, PickSession, Rejection
    from ..execution.scene import CellConfig, TableObject, build_cell

    started = time.perf_counter()
    poses = {name: np.asarray(T, dtype=np.float64).reshape(4, 4) for name, T in task.detections}
    with ModelDatabase.open(task.db, create=False, readonly=True) as db:
        data = ObjectData.from_db(db, task.target, flavour=task.flavour)
        meshes = {name: db.get_object(name).mesh for name in poses}
    n_grasps = len(data.grasp_ids)
    ik = IKConfig(restarts=task.ik_restarts)
    # the path is only checked, never followed: no smoothing (it does not change whether one exists)
    config = PickConfig(flavour=task.flavour, max_candidates=max(n_grasps, 1), ik=ik,
                        motion=MotionConfig(time_limit_s=task.motion_time_limit_s, simplify="none", ik=ik))
    cell_config = CellConfig(objects=ObjectConfig(cache_dir=task.convex_cache))
    rng = np.random.default_rng(task.seed)
    outcome: dict[int, str] = {}
    with build_cell(cell_config) as cell:
        for name, T in poses.items():  # the obstacle map: the detections, as detected (never stepped)
            cell.add(TableObject(name, meshes[name]), T)
        session = PickSession(cell, {task.target: data}, None, config=config, rng=rng)
        body = cell.objects[task.target].body_id
        wanted = set(task.grasp_ids)
        for rank, candidate in enumerate(session.rank(task.target, poses[task.target])):
            if candidate.grasp_id not in wanted:
                continue
            result = session.feasible(task.target, body, candidate, rank)
            outcome[candidate.grasp_id] = result.reason if isinstance(result, Rejection) else "feasible"
    return {"key": task.key, "grasps": {str(k): v for k, v in sorted(outcome.items())},
            "wall_s": time.perf_counter() - started, "pid": os.getpid(), "timings_s": dict(session.timings)}


def convex_task(spec: tuple[str, str, str]) -> int:
    """Decompose one database object's mesh into convex parts into the shared cache (db, name, cache dir);
    the number of parts. Run once per object before the feasibility tasks, so workers do not each run
    coacd on the same mesh (a 20k-face scan takes ~1 min under load)."""
    from ..db import ModelDatabase
    from ..execution.config import ObjectConfig
    from ..execution.objects import convex_parts

    db, name, cache = spec
    with ModelDatabase.open(db, create=False, readonly=True) as handle:
        mesh = handle.get_object(name).mesh
    return len(convex_parts(mesh, config=ObjectConfig(cache_dir=cache), name=name))


def chunks(ids: Sequence[int], size: int) -> list[tuple[int, ...]]:
    """``ids`` in consecutive chunks of at most ``size``."""
    ids = list(ids)
    return [tuple(ids[i:i + size]) for i in range(0, len(ids), max(1, size))]


def mixed_subset(energies: dict[int, float], fraction: float = 0.5) -> set[int]:
    """The lowest-energy ``fraction`` of one flavour's grasps {id: energy} (the mixed set's share)."""
    order = sorted(energies, key=lambda k: (energies[k], k))
    return set(order[: int(round(len(order) * fraction))])
