"""Synthetic recordings with ground truth: marker tables, object scans (project format).

Each recording (DESIGN.md, "Contracts between stages")::

    OUT/camera.json, markers.json, color/, depth/, config.json (the resolved SynthConfig and seed)
    OUT/groundtruth/trajectory.txt     TUM T_world_camera per frame
    OUT/groundtruth/markers.json       {"dictionary", "border_m", "markers": {"<id>": {"T_world_marker", "length_m"}}}
    OUT/groundtruth/marker_corners.json  per frame: the markers fully visible and unoccluded, with their
                                       ground-truth corner pixels (cv2.aruco order) and side length in px
    OUT/groundtruth/scene.json         what was generated (kind, seed, table, object and its dimensions)
    OUT/groundtruth/object.ply, T_world_object.txt   (scan recordings)

World frame: the table top is z = 0, z up. The same seed gives identical files.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ... import geometry
from ...camera import PinholeCamera
from ...errors import ConfigError, DatasetError
from ...fileio import to_jsonable
from ...mesh import Mesh
from ...progress import track
from ..recorded import DatasetWriter, MarkerSpec, write_tum_trajectory
from .objects import Texture, make_object, object_dimensions, object_names
from .paths import HandheldPathConfig, HemispherePathConfig, handheld_path, hemisphere_path
from .scene import (MarkerConfig, MarkerLayout, RenderConfig, Scene, Surface, TableConfig, build_scene,
                    make_marker_layout, make_table_surfaces, marker_corners_marker, render)
from .sensor import SensorConfig, apply_color_model, sensor_depth

log = logging.getLogger(__name__)

__all__ = ["SynthConfig", "SynthObject", "xtion_camera", "synth_markers", "synth_scan", "render_recording",
           "visible_marker_corners", "load_marker_layout"]

#: A marker counts as fully visible when all its corners are this far (px) inside the image...
_VISIBLE_MARGIN_PX = 2.0
#: ...and its plane, probed near the corners and at the centre, is the rendered surface there within
#: this depth (m): anything nearer in the way is an occluder (an object stands >= 1 cm proud).
_OCCLUSION_TOLERANCE_M = 0.003
#: Inset of the occlusion probes from the corners, as a fraction of the marker side.
_PROBE_INSET = 0.08


@dataclass(frozen=True)
class SynthConfig:
    """Everything a synthetic recording is made from (paper/Xtion defaults).

    Attributes:
        width, height, fx, fy, cx, cy: the camera (an Asus Xtion's 640x480 colour camera: fx = fy = 570.3,
            principal point at the image centre in OpenCV's convention).
        n_views: frames of a markers or scan recording.
        depth_scale: stored depth units per metre (1000 = millimetre PNG).
        markers, table, render, sensor: see their classes; ``sensor.enabled = False`` is the ideal mode.
        handheld: the camera path of ``synth markers``; hemisphere: that of ``synth scan``.
    """

    width: int = 640
    height: int = 480
    fx: float = 570.3
    fy: float = 570.3
    cx: float = 319.5
    cy: float = 239.5
    n_views: int = 60
    depth_scale: float = 1000.0
    markers: MarkerConfig = field(default_factory=MarkerConfig)
    table: TableConfig = field(default_factory=TableConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    handheld: HandheldPathConfig = field(default_factory=HandheldPathConfig)
    hemisphere: HemispherePathConfig = field(default_factory=HemispherePathConfig)

    def ideal(self) -> "SynthConfig":
        """The same config with the sensor model off (exact depth and colour)."""
        return replace(self, sensor=replace(self.sensor, enabled=False))


@dataclass(frozen=True, eq=False)
class SynthObject:
    """An object to place: its name, metric mesh (object frame: base centre, z up) and texture."""

    name: str
    mesh: Mesh
    texture: Texture

    @classmethod
    def builtin(cls, name: str) -> "SynthObject":
        mesh, texture = make_object(name)
        return cls(name, mesh, texture)


def xtion_camera(config: SynthConfig = SynthConfig()) -> PinholeCamera:
    """The PinholeCamera of ``config``."""
    return PinholeCamera(config.width, config.height, config.fx, config.fy, config.cx, config.cy)


def _marker_spec(layout: MarkerLayout) -> MarkerSpec:
    lengths = np.array(layout.lengths_m)
    values, counts = np.unique(lengths, return_counts=True)
    default = float(values[np.argmax(counts)])
    others = {int(i): float(L) for i, L in zip(layout.ids, lengths) if L != default}
    return MarkerSpec(layout.dictionary, default, others)


def visible_marker_corners(layout: MarkerLayout, camera: PinholeCamera, T_world_camera: np.ndarray,
                           depth_m: np.ndarray, label: np.ndarray) -> dict[int, np.ndarray]:
    """{marker id: (4, 2) ground-truth corner pixels} of the markers fully inside the image and unoccluded.

    ``depth_m`` and ``label`` are the ideal rendering's (table surfaces have label 0).
    """
    T_camera_world = geometry.invert(T_world_camera)
    out: dict[int, np.ndarray] = {}
    for marker_id, L, T_world_marker in zip(layout.ids, layout.lengths_m, layout.T_world_marker):
        T_camera_marker = T_camera_world @ T_world_marker
        corners = marker_corners_marker(L)
        uv, z = camera.project(geometry.transform_points(T_camera_marker, corners))
        if np.any(z <= 0) or not np.all(np.isfinite(uv)):
            continue
        if (uv.min() < _VISIBLE_MARGIN_PX or np.any(uv[:, 0] > camera.width - 1 - _VISIBLE_MARGIN_PX)
                or np.any(uv[:, 1] > camera.height - 1 - _VISIBLE_MARGIN_PX)):
            continue
        probes = np.concatenate([corners * (1 - 2 * _PROBE_INSET), [[0.0, 0.0, 0.0]]])
        p_uv, _ = camera.project(geometry.transform_points(T_camera_marker, probes))
        cols = np.clip(np.rint(p_uv[:, 0]).astype(int), 0, camera.width - 1)
        rows = np.clip(np.rint(p_uv[:, 1]).astype(int), 0, camera.height - 1)
        # depth of the marker plane exactly at those pixel centres (ray-plane intersection)
        normal, origin = T_camera_marker[:3, 2], T_camera_marker[:3, 3]
        rays = np.stack([(cols - camera.cx) / camera.fx, (rows - camera.cy) / camera.fy, np.ones(len(cols))], 1)
        with np.errstate(divide="ignore"):
            plane_z = (normal @ origin) / (rays @ normal)
        rendered = depth_m[rows, cols]
        if np.all(label[rows, cols] == 0) and np.all(np.abs(rendered - plane_z) < _OCCLUSION_TOLERANCE_M):
            out[int(marker_id)] = uv
    return out


def load_marker_layout(recording: str | Path) -> tuple[MarkerLayout, TableConfig | None]:
    """The marker layout (and table) of an earlier synthetic recording (its groundtruth/)."""
    root = Path(recording)
    path = root / "groundtruth" / "markers.json"
    if not path.is_file():
        raise DatasetError(f"{path}: missing; --markers-from needs a recording made by `velvet synth markers` "
                           "(with groundtruth/markers.json)")
    try:
        data = json.loads(path.read_text())
        spec = json.loads((root / "markers.json").read_text()) if (root / "markers.json").is_file() else {}
        layout = MarkerLayout.from_groundtruth(data, dictionary=data.get("dictionary") or spec.get("dictionary"))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as error:
        raise DatasetError(f"{path}: not a synthetic marker ground truth ({error})") from None
    table = None
    scene_path = root / "groundtruth" / "scene.json"
    if scene_path.is_file():
        try:
            t = json.loads(scene_path.read_text())["table"]
            table = TableConfig(size_m=tuple(t["size_m"]), thickness_m=t["thickness_m"], texel_m=t["texel_m"],
                                floor_z_m=t["floor_z_m"], texture_seed=t["texture_seed"])
        except (json.JSONDecodeError, KeyError, TypeError) as error:
            raise DatasetError(f"{scene_path}: unreadable table description ({error})") from None
    return layout, table


def render_recording(out: str | Path, *, scene: Scene, layout: MarkerLayout | None, T_world_camera: np.ndarray,
                     config: SynthConfig, rng: np.random.Generator, groundtruth: dict[str, bytes | str],
                     scene_info: dict, overwrite: bool = False, description: str = "rendering") -> Path:
    """Render every pose, apply the sensor model and write a project-format recording with groundtruth/."""
    camera = xtion_camera(config)
    markers = _marker_spec(layout) if layout is not None and layout.ids else None
    corners_gt = []
    with DatasetWriter(out, camera, depth_scale=config.depth_scale, markers=markers, overwrite=overwrite) as writer:
        for k in track(range(len(T_world_camera)), description=description, total=len(T_world_camera), unit="frame"):
            frame = render(scene, camera, T_world_camera[k], config=config.render)
            color = apply_color_model(frame.color, config=config.sensor, rng=rng)
            depth = sensor_depth(scene, camera, T_world_camera[k], frame, config=config.sensor, rng=rng,
                                 depth_unit_m=1.0 / config.depth_scale, near_m=config.render.near_m)
            writer.add(color, depth)
            if layout is not None:
                visible = visible_marker_corners(layout, camera, T_world_camera[k], frame.depth_m, frame.label)
                corners_gt.append({str(i): {"corners_px": uv.tolist(),
                                            "side_px": float(np.linalg.norm(np.roll(uv, -1, 0) - uv, axis=1).min())}
                                   for i, uv in visible.items()})
        gt = writer.staging / "groundtruth"
        write_tum_trajectory(gt / "trajectory.txt", np.arange(len(T_world_camera), dtype=np.float64), T_world_camera)
        if layout is not None:
            writer.write_json("groundtruth/markers.json", layout.to_groundtruth())
            writer.write_json("groundtruth/marker_corners.json", {"order": "cv2.aruco (TL, TR, BR, BL)",
                                                                  "frames": corners_gt})
        for relative, data in groundtruth.items():
            writer.write_file(f"groundtruth/{relative}", data)
        writer.write_json("groundtruth/scene.json", scene_info | {"table": to_jsonable(config.table)})
        writer.write_json("config.json", {"type": "SynthConfig", "config": to_jsonable(config),
                                          "seed": scene_info.get("seed")})
    log.info("wrote %d frames to %s", len(T_world_camera), out)
    return Path(out)


def _layout_and_table(config: SynthConfig, markers_from, rng) -> tuple[MarkerLayout, TableConfig]:
    if markers_from is not None:
        layout, table = load_marker_layout(markers_from)
        return layout, table or config.table
    return make_marker_layout(config.markers, config.table, rng=rng), config.table


def synth_markers(out: str | Path, *, config: SynthConfig = SynthConfig(), seed: int = 0,
                  markers_from: str | Path | None = None, overwrite: bool = False) -> Path:
    """A marker-table recording: the table with printed ArUco markers seen by a hand-held camera.

    Returns the recording's folder. ``markers_from``: reuse the marker layout of that recording.
    """
    rng_layout, rng_path, rng_sensor = np.random.default_rng(seed).spawn(3)
    layout, table = _layout_and_table(config, markers_from, rng_layout)
    config = replace(config, table=table)
    scene = build_scene(make_table_surfaces(table, layout))
    centres = layout.T_world_marker[:, :3, 3]
    poses = handheld_path(config.n_views, marker_centres_world=centres, config=config.handheld, rng=rng_path)
    info = {"generator": "velvet synth markers", "kind": "markers", "seed": seed,
            "markers_from": None if markers_from is None else str(markers_from)}
    return render_recording(out, scene=scene, layout=layout, T_world_camera=poses, config=config, rng=rng_sensor,
                            groundtruth={}, scene_info=info, overwrite=overwrite, description="synth markers")


def synth_scan(out: str | Path, *, object_name: str = "box_tall", config: SynthConfig = SynthConfig(),
               seed: int = 0, markers_from: str | Path | None = None, obj: SynthObject | None = None,
               overwrite: bool = False) -> Path:
    """A scan recording: one object standing at the table centre among the markers, seen from a hemisphere.

    ``obj`` overrides the built-in object ``object_name`` (e.g. a mesh file via
    :func:`~velvet.datasets.synth.objects.load_mesh_object`). The object frame is its base centre, z up;
    groundtruth/T_world_object.txt places it (a random yaw and a few centimetres off-centre).
    """
    if obj is None:
        if object_name not in object_names():
            raise ConfigError(f"synth scan: unknown object {object_name!r}; choose one of {', '.join(object_names())}")
        obj = SynthObject.builtin(object_name)
    rng_layout, rng_path, rng_sensor, rng_place = np.random.default_rng(seed).spawn(4)
    layout, table = _layout_and_table(config, markers_from, rng_layout)
    config = replace(config, table=table)
    yaw = rng_place.uniform(-np.pi, np.pi)
    offset = rng_place.uniform(-0.02, 0.02, 2)
    c, s = np.cos(yaw), np.sin(yaw)
    T_world_object = geometry.make_transform(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]),
                                             np.array([offset[0], offset[1], 0.0]))
    surfaces = make_table_surfaces(table, layout)
    surfaces.append(Surface(obj.mesh.vertices, obj.mesh.faces, obj.texture, label=1))
    scene = build_scene(surfaces, [np.eye(4)] * (len(surfaces) - 1) + [T_world_object])
    top = float(obj.mesh.vertices[:, 2].max())
    centre = geometry.transform_points(T_world_object, np.array([[0.0, 0.0, top / 2]]))[0]
    poses = hemisphere_path(config.n_views, centre_world=centre, config=config.hemisphere, rng=rng_path)
    dims = object_dimensions(obj.name) if obj.name in object_names() else None
    info = {"generator": "velvet synth scan", "kind": "scan", "seed": seed, "object": obj.name,
            "object_dimensions": dims, "object_extent_m": (obj.mesh.bounds()[1] - obj.mesh.bounds()[0]).tolist(),
            "markers_from": None if markers_from is None else str(markers_from)}
    gt = {"object.ply": obj.mesh.to_ply_bytes(),
          "T_world_object.txt": "\n".join(" ".join(f"{v:.12g}" for v in row) for row in T_world_object) + "\n"}
    return render_recording(out, scene=scene, layout=layout, T_world_camera=poses, config=config, rng=rng_sensor,
                            groundtruth=gt, scene_info=info, overwrite=overwrite, description=f"synth scan {obj.name}")
