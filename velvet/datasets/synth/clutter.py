"""Cluttered table-top scenes in the BOP layout (the paper's recognition evaluation).

::

    OUT/camera.json                    BOP dataset camera (velvet.datasets.bop.write_bop_camera)
    OUT/models/obj_000001.ply ...      the objects in millimetres + models_info.json
    OUT/test/000001 ...                BOP scenes: scene_camera.json, scene_gt.json, scene_gt_info.json,
                                       rgb/, depth/, mask/, mask_visib/
    OUT/test_targets_bop19.json        every (scene, image, object) instance, BOP-toolkit style
    OUT/scenes.json                    which scenes are S^I / S^C, object names and ids, the seed

S^I: ``isolated_per_object`` observations of each object alone on the table (one scene per object;
the object is placed anew and the camera moves for every observation). S^C: ``cluttered_scenes``
scenes with all objects; one object is removed after each observation until ``min_objects`` remain,
the camera staying where it is (a sensor fixed above the table while a person clears it). With the
five objects that is 4 observations per scene, 60 with >= 2 objects.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ... import geometry
from ...errors import ConfigError, DatasetError
from ...fileio import atomic_write_json, to_jsonable
from ...progress import track
from ..bop import DEFAULT_BOP_DEPTH_SCALE_MM, BopObjectPose, BopSceneWriter, write_bop_camera, write_bop_models
from .generate import SynthConfig, SynthObject, xtion_camera
from .objects import object_names, object_symmetries
from .scene import Surface, build_scene, make_marker_layout, make_table_surfaces, render, render_labels
from .sensor import apply_color_model, sensor_depth

log = logging.getLogger(__name__)

__all__ = ["ClutterConfig", "synth_clutter", "place_objects"]

#: Millimetres per metre (BOP stores millimetres).
_MM_PER_M = 1000.0


@dataclass(frozen=True)
class ClutterConfig:
    """The BOP test set of the paper's evaluation.

    Attributes:
        synth: camera, table, rendering and sensor model.
        isolated_per_object: observations per object in S^I (paper: 3).
        cluttered_scenes: scenes in S^C (paper: 15).
        min_objects: stop clearing when this many objects remain (paper: observations with >= 2 objects).
        with_markers: print the marker table of ``synth.markers`` under the objects (default: a plain table).
        region_radius_m: object base centres lie within this radius of the table centre, metres; None =
            0.25 m for the five built-in objects, growing with the square root of the total footprint
            area when more objects are added (same crowding).
        gap_m: minimum clearance between the footprints (bounding circles) of two objects, metres.
        distance_m, elevation_deg: ranges of the camera's distance from and elevation above the scene centre.
        depth_scale_mm: BOP depth unit (mm per stored unit).
    """

    synth: SynthConfig = field(default_factory=SynthConfig)
    isolated_per_object: int = 3
    cluttered_scenes: int = 15
    min_objects: int = 2
    with_markers: bool = False
    region_radius_m: float | None = None
    gap_m: float = 0.01
    distance_m: tuple[float, float] = (0.75, 1.05)
    elevation_deg: tuple[float, float] = (40.0, 70.0)
    depth_scale_mm: float = DEFAULT_BOP_DEPTH_SCALE_MM


#: Region radius (m) that holds the five built-in objects in clutter (touching-close, never overlapping)...
_BASE_REGION_RADIUS_M = 0.25
#: ...and the sum of their squared footprint radii (m^2) it was chosen for.
_BASE_FOOTPRINT_SQ_M2 = 0.047


def _footprint_radius(obj: SynthObject) -> float:
    return float(np.linalg.norm(obj.mesh.vertices[:, :2], axis=1).max())


def _region_radius(config: "ClutterConfig", objects: list[SynthObject]) -> float:
    if config.region_radius_m is not None:
        return float(config.region_radius_m)
    total = sum(_footprint_radius(o) ** 2 for o in objects)
    return _BASE_REGION_RADIUS_M * max(1.0, np.sqrt(total / _BASE_FOOTPRINT_SQ_M2))


def place_objects(objects: list[SynthObject], *, region_radius_m: float, gap_m: float,
                  rng: np.random.Generator, attempts: int = 200, tries_per_object: int = 200) -> list[np.ndarray]:
    """Upright, non-overlapping T_world_object for each object, centres within ``region_radius_m`` of the
    table centre (footprints = bounding circles about the base centre, ``gap_m`` apart)."""
    radii = [_footprint_radius(o) for o in objects]
    order = np.argsort(radii)[::-1]  # big ones first
    for _ in range(attempts):
        centres: dict[int, np.ndarray] = {}
        for i in order:
            for _ in range(tries_per_object):
                c = rng.uniform(-region_radius_m, region_radius_m, 2)
                if np.hypot(*c) <= region_radius_m and all(
                        np.hypot(*(c - o)) >= radii[i] + radii[j] + gap_m for j, o in centres.items()):
                    centres[int(i)] = c
                    break
            else:
                break
        if len(centres) == len(objects):
            break
    else:
        raise ConfigError(f"clutter: could not place {len(objects)} objects without overlap within "
                          f"{region_radius_m} m; raise region_radius_m or use fewer objects")
    poses = []
    for i in range(len(objects)):
        yaw = rng.uniform(-np.pi, np.pi)
        cs, sn = np.cos(yaw), np.sin(yaw)
        poses.append(geometry.make_transform(np.array([[cs, -sn, 0.0], [sn, cs, 0.0], [0.0, 0.0, 1.0]]),
                                             np.array([centres[i][0], centres[i][1], 0.0])))
    return poses


def _camera_pose(config: ClutterConfig, centre: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    distance = rng.uniform(*config.distance_m)
    elevation = np.radians(rng.uniform(*config.elevation_deg))
    azimuth = rng.uniform(-np.pi, np.pi)
    direction = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    return geometry.look_at(centre + distance * direction, centre, roll_rad=np.radians(rng.uniform(-5.0, 5.0)))


def _render_observation(writer: BopSceneWriter, table_surfaces, objects, obj_ids, T_world_objects, T_world_camera,
                        config: ClutterConfig, rng) -> int:
    synth = config.synth
    camera = xtion_camera(synth)
    surfaces = list(table_surfaces) + [Surface(o.mesh.vertices, o.mesh.faces, o.texture, label=k + 1)
                                       for k, o in enumerate(objects)]
    scene = build_scene(surfaces, [np.eye(4)] * len(table_surfaces) + list(T_world_objects))
    frame = render(scene, camera, T_world_camera, config=synth.render)
    color = apply_color_model(frame.color, config=synth.sensor, rng=rng)
    depth = sensor_depth(scene, camera, T_world_camera, frame, config=synth.sensor, rng=rng,
                         depth_unit_m=config.depth_scale_mm / _MM_PER_M, near_m=synth.render.near_m)
    T_camera_world = geometry.invert(T_world_camera)
    annotations = []
    for k, (obj_id, T_world_object) in enumerate(zip(obj_ids, T_world_objects)):
        mask, _ = render_labels(scene, camera, T_world_camera, only_label=k + 1, near_m=synth.render.near_m)
        annotations.append(BopObjectPose(int(obj_id), T_camera_world @ T_world_object, mask=mask == k + 1,
                                         mask_visib=frame.label == k + 1))
    return writer.add(color, depth, objects=annotations, T_camera_world=T_camera_world)


def synth_clutter(out: str | Path, *, config: ClutterConfig = ClutterConfig(), seed: int = 0,
                  extra_objects: tuple[SynthObject, ...] | list[SynthObject] = (), overwrite: bool = False) -> Path:
    """Write the S^I and S^C scenes (see the module docstring) in the BOP layout; returns ``out``.

    Objects: the five built-ins (obj_id 1-5 in :func:`object_names` order) and ``extra_objects``
    (ids 6, 7, ...). Written all or nothing: into a hidden folder beside ``out``, renamed at the end.
    """
    out = Path(out)
    if out.exists() and not overwrite:
        raise DatasetError(f"{out}: already exists; choose another output or pass overwrite (--force)")
    if config.isolated_per_object < 0 or config.cluttered_scenes < 0 or config.min_objects < 1:
        raise ConfigError("clutter: observation counts must be >= 0 and min_objects >= 1")
    objects = [SynthObject.builtin(n) for n in object_names()] + list(extra_objects)
    obj_ids = list(range(1, len(objects) + 1))
    rng_layout, rng_place, rng_sensor = np.random.default_rng(seed).spawn(3)
    layout = make_marker_layout(config.synth.markers, config.synth.table, rng=rng_layout) if config.with_markers \
        else None
    table_surfaces = make_table_surfaces(config.synth.table, layout)
    camera = xtion_camera(config.synth)
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        write_bop_camera(staging, camera, depth_scale_mm=config.depth_scale_mm)
        # shape symmetries of the built-ins (see object_symmetries for why shape, not texture); extra
        # mesh objects have none declared
        symmetries = {i: object_symmetries(o.name) for i, o in zip(obj_ids, objects[:len(object_names())])}
        write_bop_models(staging / "models", {i: o.mesh for i, o in zip(obj_ids, objects)},
                         symmetries_continuous={i: list(s.continuous) for i, s in symmetries.items()},
                         symmetries_discrete={i: list(s.discrete) for i, s in symmetries.items()})
        scenes = {"isolated": [], "cluttered": []}
        targets = []
        scene_id = 0
        total = len(objects) * config.isolated_per_object + config.cluttered_scenes * max(
            len(objects) - config.min_objects + 1, 0)
        progress = iter(track(range(total), description="synth clutter", total=total, unit="image"))
        for k, obj in enumerate(objects):
            if config.isolated_per_object == 0:
                break
            scene_id += 1
            with BopSceneWriter(staging / "test" / f"{scene_id:06d}", camera,
                                depth_scale_mm=config.depth_scale_mm) as writer:
                for _ in range(config.isolated_per_object):
                    T_world_object = place_objects([obj], region_radius_m=_region_radius(config, objects) * 0.4,
                                                   gap_m=config.gap_m, rng=rng_place)
                    centre = T_world_object[0][:3, 3] + [0.0, 0.0, obj.mesh.vertices[:, 2].max() / 2]
                    T_world_camera = _camera_pose(config, centre, rng_place)
                    im_id = _render_observation(writer, table_surfaces, [obj], [obj_ids[k]], T_world_object,
                                                T_world_camera, config, rng_sensor)
                    targets.append({"im_id": im_id, "inst_count": 1, "obj_id": obj_ids[k], "scene_id": scene_id})
                    next(progress, None)
            scenes["isolated"].append({"scene_id": scene_id, "object": obj.name, "obj_id": obj_ids[k]})
        for _ in range(config.cluttered_scenes):
            scene_id += 1
            T_world_objects = place_objects(objects, region_radius_m=_region_radius(config, objects),
                                            gap_m=config.gap_m, rng=rng_place)
            T_world_camera = _camera_pose(config, np.array([0.0, 0.0, 0.05]), rng_place)
            order = [int(i) for i in rng_place.permutation(len(objects))]
            observations = []
            with BopSceneWriter(staging / "test" / f"{scene_id:06d}", camera,
                                depth_scale_mm=config.depth_scale_mm) as writer:
                present = list(range(len(objects)))
                while len(present) >= config.min_objects:
                    im_id = _render_observation(writer, table_surfaces, [objects[i] for i in present],
                                                [obj_ids[i] for i in present], [T_world_objects[i] for i in present],
                                                T_world_camera, config, rng_sensor)
                    targets.extend({"im_id": im_id, "inst_count": 1, "obj_id": obj_ids[i], "scene_id": scene_id}
                                   for i in present)
                    observations.append({"im_id": im_id, "obj_ids": [obj_ids[i] for i in present]})
                    present.remove(order[len(observations) - 1])
                    next(progress, None)
            scenes["cluttered"].append({"scene_id": scene_id, "observations": observations})
        atomic_write_json(staging / "test_targets_bop19.json", targets)
        atomic_write_json(staging / "scenes.json", {
            "generator": "velvet synth clutter", "seed": seed,
            "objects": {str(i): {"name": o.name, "extent_m": (o.mesh.bounds()[1] - o.mesh.bounds()[0]).tolist()}
                        for i, o in zip(obj_ids, objects)},
            "split": "test", "S_I": scenes["isolated"], "S_C": scenes["cluttered"]})
        atomic_write_json(staging / "config.json", {"type": "ClutterConfig", "config": to_jsonable(config),
                                                    "seed": seed})
        if out.exists():
            backup = out.with_name(f".{out.name}.old")
            shutil.rmtree(backup, ignore_errors=True)
            out.replace(backup)
            staging.replace(out)
            shutil.rmtree(backup, ignore_errors=True)
        else:
            staging.replace(out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    log.info("wrote %d scenes (%d S^I, %d S^C) to %s", scene_id, len(scenes["isolated"]), len(scenes["cluttered"]),
             out)
    return out
