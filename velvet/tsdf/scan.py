"""Scan an object: registered views -> object box -> fusion with tracking -> clean mesh in the object frame.

The object frame is the base centre on the support (table) plane, z up; ``T_world_object`` places it in
the marker map's world frame. Pure apart from reading frames from the dataset.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from .. import geometry
from ..errors import ReconstructionError
from ..mesh import Mesh
from ..viz import NullRecorder, Recorder
from .config import TSDFConfig
from .meshing import MeshResult, extract_mesh, visibility
from .pipeline import BoxEstimate, FusionResult, find_object_box, fuse_views, object_frame, support_frame
from .volume import allocate_volume, volume_memory_bytes

log = logging.getLogger(__name__)

__all__ = ["ScanResult", "scan_object"]

#: Points lower than this many positive truncations above the support are not tracked: a pose error of
#: 1 cm / 2 degrees lifts the table near the object by up to ~2 cm into the volume.
_TRACK_ABOVE_SUPPORT_TRUNCATIONS = 2.0


@dataclass(frozen=True)
class ScanResult:
    """A scanned object model.

    Attributes:
        mesh: (object frame) the cleaned, optionally watertight mesh, metres, decimated to
            ``config.mesh.target_faces`` (planner-ready; what `velvet scan` stores).
        mesh_full: (object frame) the same before decimation (full resolution of the volume).
        T_world_object: (4, 4) the object frame in the map's world frame.
        T_world_support: (4, 4) the support frame (volume frame) in the world.
        box_min_support, box_max_support: (3,) the fused box in the support frame, metres.
        fusion: per-view poses, tracking and skipped views.
        meshing: marching-tetrahedra / clean-up outcome.
        timings_s: seconds per stage.
    """

    mesh: Mesh
    T_world_object: np.ndarray
    T_world_support: np.ndarray
    box_min_support: np.ndarray
    box_max_support: np.ndarray
    fusion: FusionResult
    meshing: MeshResult
    timings_s: dict = field(default_factory=dict)
    mesh_full: Mesh | None = None

    def view_poses_object(self) -> dict[int, np.ndarray]:
        """Frame index -> (4, 4) T_object_camera of every fused view, as fused (what training must use)."""
        T_object_world = geometry.invert(self.T_world_object)
        return {int(i): T_object_world @ T for i, T in sorted(self.fusion.T_world_camera.items())}

    def metrics(self) -> dict:
        """JSON-able figures of the scan."""
        m = self.mesh
        extent = (m.bounds()[1] - m.bounds()[0]).tolist() if not m.is_empty else [0.0, 0.0, 0.0]
        return {
            "views_fused": len(self.fusion.T_world_camera),
            "views_skipped": {str(k): v for k, v in sorted(self.fusion.skipped.items())},
            "volume_voxels": list(self.fusion.volume.dims),
            "volume_memory_mb": volume_memory_bytes(self.fusion.volume.dims,
                                                    color=self.fusion.volume.color is not None) / 1e6,
            "observed_fraction": self.fusion.volume.observed_fraction(),
            "mesh": {"vertices": len(m.vertices), "faces": len(m.faces), "raw_faces": self.meshing.raw_faces,
                     "watertight": self.meshing.watertight, "area_m2": m.area(),
                     "volume_m3": m.volume() if self.meshing.watertight else None, "extent_m": extent,
                     "bottom_cap_faces": None if self.meshing.bottom is None else self.meshing.bottom.faces_added,
                     "voxels_filled_inside": self.meshing.voxels_filled_inside,
                     "holes_filled": self.meshing.holes_filled,
                     "full_resolution": None if self.mesh_full is None else {
                         "vertices": len(self.mesh_full.vertices), "faces": len(self.mesh_full.faces),
                         "area_m2": self.mesh_full.area()}},
            "depth_range": self.fusion.depth_range,
            "components_removed": None if self.meshing.components is None else self.meshing.components.to_dict(),
            "tracking": self.fusion.tracking_report(),
            "timings_s": self.timings_s,
        }


def scan_object(dataset, views: list[tuple[int, np.ndarray]], *, T_world_marker: dict[int, np.ndarray] | None,
                config: TSDFConfig = TSDFConfig(), box_world: tuple[np.ndarray, np.ndarray] | None = None,
                recorder: Recorder = NullRecorder(), name: str = "scan") -> ScanResult:
    """Fuse the registered ``views`` [(frame index, T_world_camera)] of ``dataset`` into an object model.

    The volume is bounded by ``box_world`` (min, max corners in the world frame, whose z = 0 plane is then
    the support) or found automatically above the plane of the markers ``T_world_marker``. ``recorder``
    gets the support frame with the box in it (``world/support/box``) and the object ``name`` with its pose
    and mesh (``world/objects/<name>``).
    Raises ReconstructionError when there is nothing to fuse or no surface, ConfigError when the volume
    would not fit in memory.
    """
    if not views:
        raise ReconstructionError(f"{dataset.root}: no registered view to fuse; the markers were not found in any "
                                  "frame (see the registration report for the reason per frame)")
    t0 = time.perf_counter()
    if box_world is not None:
        T_world_support = np.eye(4)
        box = BoxEstimate(np.asarray(box_world[0], float), np.asarray(box_world[1], float), 0, 0)
    else:
        if not T_world_marker:
            raise ReconstructionError("no marker poses to find the support plane from; give a box (--box)")
        T_world_support = support_frame(T_world_marker)
        T_support_world = geometry.invert(T_world_support)
        centres = np.array([geometry.translation_of(T_support_world @ T) for T in T_world_marker.values()])
        box = find_object_box(dataset, views, T_world_support, marker_centres_support=centres, config=config)
    t1 = time.perf_counter()
    volume = allocate_volume(box.box_min, box.box_max, config=config, T_world_volume=T_world_support)
    log.info("object box %s .. %s m (support frame): %s voxels", np.round(box.box_min, 3).tolist(),
             np.round(box.box_max, 3).tolist(), volume.dims)
    # the box is axis-aligned in the support frame: logged there, under the support's pose
    recorder.transform("world/support", T_world_support, static=True)
    recorder.boxes("world/support/box", centers=[(box.box_min + box.box_max) / 2],
                   half_sizes=[(box.box_max - box.box_min) / 2], static=True)
    # the tracker ignores what lies within two truncations of the support (the table, lifted by pose errors)
    fusion = fuse_views(dataset, views, volume, config=config, recorder=recorder,
                        track_min_z_m=_TRACK_ABOVE_SUPPORT_TRUNCATIONS * config.truncation_m)
    t2 = time.perf_counter()
    # the support plane is z = 0 of the volume frame (auto box: the marker plane; user box: world z = 0)
    flags = None
    if config.mesh.close_bottom and config.mesh.carve_views > 0:
        fused = sorted(fusion.T_world_camera.items())
        picks = [fused[i] for i in np.unique(np.linspace(0, len(fused) - 1,
                                                         min(config.mesh.carve_views, len(fused))).astype(int))]
        flags = visibility(volume, (dataset.read_depth(i) for i, _ in picks), dataset.camera,
                           [T for _, T in picks], min_weight=max(config.mesh.min_weight, config.mesh.fill_min_weight),
                           depth_range_m=(config.depth_min_m, config.depth_max_m)).flags
    t_carve = time.perf_counter()
    meshing = extract_mesh(volume, config=config.mesh, support_z=0.0, threads=config.threads, visibility_flags=flags)
    T_support_object = object_frame(meshing.mesh)  # of the stored mesh: its xy bounds are centred
    mesh_object = meshing.mesh.transformed(geometry.invert(T_support_object))
    full_object = (mesh_object if meshing.full_mesh is None or meshing.full_mesh is meshing.mesh
                   else meshing.full_mesh.transformed(geometry.invert(T_support_object)))
    t3 = time.perf_counter()
    T_world_object = T_world_support @ T_support_object
    recorder.log_object(name, T_world_object=T_world_object, mesh=mesh_object, static=True)
    timings = {"box": t1 - t0, "fusion": t2 - t1, "meshing": t3 - t2, "meshing_carving": t_carve - t2,
               **{f"fusion_{k}": v for k, v in fusion.timings_s.items()},
               **{f"meshing_{k}": v for k, v in meshing.timings_s.items()}}
    return ScanResult(mesh=mesh_object, T_world_object=T_world_object, T_world_support=T_world_support,
                      box_min_support=box.box_min, box_max_support=box.box_max, fusion=fusion, meshing=meshing,
                      timings_s=timings, mesh_full=full_object)
