"""Fuse registered RGB-D views into a TSDF (with SDF-tracker refinement), find the object's box, mesh it.

Frames come from a RecordedDataset (read lazily, one at a time) with a T_world_camera per view (marker
registration, or a recording's own poses). The volume frame is the *support frame*: z up out of the
support plane (the table the markers lie on), origin on that plane; the box starts
``support_clearance_m`` above the plane so the table leaves no surface in the volume, and the mesh's
open bottom is closed on the plane afterwards.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy import ndimage

from .. import geometry
from ..errors import ReconstructionError
from ..mesh import Mesh
from ..progress import track
from ..viz import NullRecorder, Recorder
from .config import TSDFConfig
from .marching import marching_tetrahedra
from .tracker import TrackingResult, refine_pose
from .volume import TSDFVolume, integrate, integration_pool

log = logging.getLogger(__name__)

__all__ = ["FusionResult", "fuse_views", "support_frame", "find_object_box", "object_frame", "BoxEstimate",
           "valid_depth_fraction"]

#: Object points are those at least this high above the support plane (clear of depth noise on the table:
#: the Xtion model's sigma_z is ~1.5-3 mm at 0.5-0.9 m, so 4 sigma).
_OBJECT_MIN_HEIGHT_M = 0.008
#: ... and at most this high (a table-top object; people and shelves above are not the object).
_OBJECT_MAX_HEIGHT_M = 0.6
#: Pixel stride of the point clouds used to find the box (every 4th pixel: ~19k points per 640x480 view).
_BOX_PIXEL_STRIDE = 4
#: Views used to find the box (spread over the sequence).
_BOX_VIEWS = 12
#: The object is the blob with most points within this fraction of the markers' median distance from
#: their centre (it may extend beyond: the box grows to the whole blob).
_MARKER_RADIUS_FRACTION = 0.85
#: Beyond the ring the box grows over cells with points at least this high (m) above the plane: clear of
#: the far table tilted by a registration error (2 degrees at 0.5 m: 17 mm), low enough for a real object.
_GROW_MIN_HEIGHT_M = 0.02
#: A blob wider than this (m) is not a table-top object (the scan refuses rather than fusing a room).
_MAX_OBJECT_EXTENT_M = 1.0
#: What the views see of the support: these percentiles of all back-projected points in the plane; an
#: object reaching beyond them may continue out of view.
_SEEN_PERCENTILES = (0.1, 99.9)
#: Cell of the occupancy grid (m) whose connected components separate the object from clutter.
_BOX_GRID_M = 0.01
#: Robust extent of the object's points: percentiles (ignores the odd flying pixel).
_BOX_PERCENTILES = (0.5, 99.5)
#: A view needs at least this fraction of pixels with depth in range to be fused.
_MIN_VALID_DEPTH_FRACTION = 0.001
#: The tracker starts once the model holds surface from this many views (frame-to-model needs a model).
_TRACK_AFTER_VIEWS = 1
#: Dropping more than this fraction of the depth pixels by the range limits is logged as a warning.
_WARN_DROPPED_FRACTION = 0.05
#: Log the growing surface to rerun every this many views (a mesh per view would flood the recording).
_RERUN_SURFACE_EVERY = 10


def _range_counts(depth_m: np.ndarray, config: TSDFConfig) -> np.ndarray:
    """[valid, below depth_min_m, beyond depth_max_m] pixel counts of a depth image."""
    d = np.asarray(depth_m)
    valid = np.isfinite(d) & (d > 0)
    return np.array([np.count_nonzero(valid), np.count_nonzero(valid & (d < config.depth_min_m)),
                     np.count_nonzero(valid & (d > config.depth_max_m))], dtype=np.int64)


def valid_depth_fraction(depth_m: np.ndarray, config: TSDFConfig) -> float:
    d = np.asarray(depth_m)
    return float(np.count_nonzero((d >= config.depth_min_m) & (d <= config.depth_max_m)) / d.size)


@dataclass(frozen=True)
class FusionResult:
    """The fused volume and what happened per view.

    Attributes:
        volume: the TSDF (an accumulator, now final).
        T_world_camera: view index -> (4, 4) pose used for integration (refined where the tracker was accepted).
        tracking: view index -> TrackingResult (views the tracker ran on).
        skipped: view index -> reason the view was not fused.
        timings_s: seconds spent integrating / tracking / reading.
        depth_range: pixels with a depth measurement in the fused views ("valid"), and of them those the
            range limits dropped ("below_min" < TSDFConfig.depth_min_m, "beyond_max" > depth_max_m).
    """

    volume: TSDFVolume
    T_world_camera: dict[int, np.ndarray]
    tracking: dict[int, TrackingResult]
    skipped: dict[int, str]
    timings_s: dict = field(default_factory=dict)
    depth_range: dict = field(default_factory=dict)

    def tracking_report(self) -> dict:
        corrections = [t for t in self.tracking.values() if t.accepted]
        return {
            "views_tracked": len(self.tracking),
            "views_refined": len(corrections),
            "views_flagged": sorted(int(i) for i, t in self.tracking.items() if t.flagged),
            "median_correction_mm": float(np.median([1000 * t.translation_m for t in corrections])) if corrections else 0.0,
            "median_correction_deg": float(np.median([np.rad2deg(t.rotation_rad) for t in corrections])) if corrections else 0.0,
            "median_camera_shift_mm": float(np.median([1000 * t.camera_shift_m for t in corrections])) if corrections else 0.0,
            "per_view": {str(i): t.to_dict() for i, t in sorted(self.tracking.items())},
        }


def fuse_views(dataset, views: Sequence[tuple[int, np.ndarray]], volume: TSDFVolume, *,
               config: TSDFConfig = TSDFConfig(), track_poses: bool | None = None,
               recorder: Recorder = NullRecorder(), track_min_z_m: float | None = None) -> FusionResult:
    """Integrate the dataset frames ``views`` = [(index, T_world_camera)] into ``volume`` in that order.

    With the tracker on (``config.tracker.enabled`` unless ``track_poses`` says otherwise), every view after
    the first is first refined against the model fused so far. Views without valid depth are skipped.
    ``track_min_z_m``: the tracker ignores points below this height in the volume frame (refine_pose).
    """
    track_on = config.tracker.enabled if track_poses is None else track_poses
    if track_on and config.tracker.mode == "two_pass":
        return _fuse_two_pass(dataset, views, volume, config=config, recorder=recorder, min_z=track_min_z_m)
    camera = dataset.camera
    poses: dict[int, np.ndarray] = {}
    tracking: dict[int, TrackingResult] = {}
    skipped: dict[int, str] = {}
    t_read = t_track = t_integrate = 0.0
    fused = 0
    counts = np.zeros(3, dtype=np.int64)  # valid, below the minimum, beyond the maximum
    with integration_pool(config) as pool:  # one set of helper threads for every view
        for index, T_world_camera in track(views, description="fusing views", total=len(views), unit="view"):
            t0 = time.perf_counter()
            frame = dataset[index]
            t1 = time.perf_counter()
            t_read += t1 - t0
            counts += _range_counts(frame.depth_m, config)
            fraction = valid_depth_fraction(frame.depth_m, config)
            if fraction < _MIN_VALID_DEPTH_FRACTION:
                skipped[int(index)] = (f"no valid depth ({100 * fraction:.2f}% of pixels within "
                                       f"{config.depth_min_m}-{config.depth_max_m} m)")
                log.warning("view %d skipped: %s", index, skipped[int(index)])
                continue
            T = np.asarray(T_world_camera, dtype=np.float64)
            if track_on and fused >= _TRACK_AFTER_VIEWS:
                result = refine_pose(volume, frame.depth_m, camera, T, config=config.tracker,
                                     depth_range_m=(config.depth_min_m, config.depth_max_m),
                                     min_z_volume_m=track_min_z_m)
                tracking[int(index)] = result
                T = result.T_world_camera
                if result.flagged:
                    log.warning("view %d: large tracker correction %.1f mm / %.2f deg (%s)", index,
                                1000 * result.translation_m, np.rad2deg(result.rotation_rad),
                                "applied" if result.accepted else "not applied: " + result.reason)
            t2 = time.perf_counter()
            t_track += t2 - t1
            stats = integrate(volume, frame.depth_m, camera, T, config=config, color=frame.color, pool=pool)
            t_integrate += time.perf_counter() - t2
            poses[int(index)] = T
            if stats.voxels_updated == 0:
                log.info("view %d: no voxel of the box in its truncation band", index)
            fused += 1
            if recorder.enabled:
                recorder.set_frame(int(index))
                recorder.transform(f"world/cameras/{index}", T)
                if int(index) in tracking:
                    recorder.scalar("plots/tsdf/tracker_correction_mm", 1000 * tracking[int(index)].translation_m)
                if fused % _RERUN_SURFACE_EVERY == 0:  # the raw surface (no clean-up: cheap)
                    partial = marching_tetrahedra(volume.sdf, weight=volume.weight, voxel_size=volume.voxel_size_m,
                                                  origin=volume.origin_volume)
                    if not partial.is_empty:
                        recorder.mesh("world/tsdf/surface", *_world_mesh(partial, volume))
    if not poses:
        raise ReconstructionError(
            f"{dataset.root}: none of the {len(views)} registered view(s) could be fused "
            f"({'; '.join(f'{k}: {v}' for k, v in list(skipped.items())[:3])}); check the depth images"
        )
    depth_range = {"valid": int(counts[0]), "below_min": int(counts[1]), "beyond_max": int(counts[2]),
                   "depth_min_m": config.depth_min_m, "depth_max_m": config.depth_max_m}
    dropped = counts[1] + counts[2]
    if dropped:
        share = dropped / max(counts[0], 1)
        (log.warning if share > _WARN_DROPPED_FRACTION else log.info)(
            "the depth range %g-%g m dropped %d of %d depth pixels (%.1f%%: %d nearer, %d farther)",
            config.depth_min_m, config.depth_max_m, int(dropped), int(counts[0]), 100 * share, int(counts[1]),
            int(counts[2]))
    return FusionResult(volume, poses, tracking, skipped,
                        {"read": t_read, "track": t_track, "integrate": t_integrate,
                         "integrate_ms_per_view": 1000 * t_integrate / max(fused, 1)}, depth_range)


def _fuse_two_pass(dataset, views, volume: TSDFVolume, *, config: TSDFConfig, recorder: Recorder,
                   min_z: float | None) -> FusionResult:
    """Fuse at the given poses, refine every view against that model of all views, fuse again; repeat
    (up to ``config.tracker.rounds`` refinements) while some view's refinement was accepted.

    A view's result reports its total correction over the rounds (from its initial pose)."""
    current = fuse_views(dataset, views, volume, config=config, track_poses=False, recorder=recorder)
    skipped = current.skipped
    depth_range = current.depth_range
    initial = dict(current.T_world_camera)
    t_track = 0.0
    read = current.timings_s["read"]
    integrate_s = current.timings_s["integrate"]
    tracking: dict[int, TrackingResult] = {}
    for round_index in range(config.tracker.rounds):
        t0 = time.perf_counter()
        refined = []
        accepted = 0
        for index, T in track(list(current.T_world_camera.items()), description=f"refining views ({round_index + 1})",
                              total=len(current.T_world_camera), unit="view"):
            result = refine_pose(volume, dataset.read_depth(index), dataset.camera, T, config=config.tracker,
                                 depth_range_m=(config.depth_min_m, config.depth_max_m), min_z_volume_m=min_z)
            if result.accepted or index not in tracking:
                tracking[index] = _total(result, initial[index]) if result.accepted else result
            accepted += int(result.accepted)
            refined.append((index, result.T_world_camera))
            if recorder.enabled:
                recorder.set_frame(int(index))
                recorder.scalar("plots/tsdf/tracker_correction_mm", 1000 * result.translation_m)
        t_track += time.perf_counter() - t0
        if not accepted:
            break  # nothing changed: the current model is the answer
        volume.sdf.fill(np.float32(volume.truncation_m))
        volume.weight.fill(0.0)
        if volume.color is not None:
            volume.color.fill(0)
        current = fuse_views(dataset, refined, volume, config=config, track_poses=False, recorder=recorder)
        read += current.timings_s["read"]
        integrate_s += current.timings_s["integrate"]
    for index, result in sorted(tracking.items()):
        if result.flagged:
            log.warning("view %d: large tracker correction %.1f mm / %.2f deg (%s)", index,
                        1000 * result.translation_m, np.rad2deg(result.rotation_rad),
                        "applied" if result.accepted else "not applied: " + result.reason)
    timings = {"read": read, "track": t_track, "integrate": integrate_s,
               "integrate_ms_per_view": 1000 * integrate_s / max(len(views), 1) / max(1, round_index + 1)}
    return FusionResult(volume, current.T_world_camera, tracking, skipped, timings, depth_range)


def _total(result: TrackingResult, T_initial: np.ndarray) -> TrackingResult:
    """``result`` re-expressed as the correction from ``T_initial`` (the pose before any round)."""
    from dataclasses import replace

    return replace(result, T_world_camera_initial=T_initial,
                   camera_shift_m=geometry.translation_distance(result.T_world_camera, T_initial),
                   rotation_rad=geometry.rotation_distance(result.T_world_camera, T_initial))


def _world_mesh(mesh: Mesh, volume: TSDFVolume):
    world = mesh.transformed(volume.T_world_volume)
    return world.vertices, world.faces


def support_frame(T_world_marker: dict[int, np.ndarray]) -> np.ndarray:
    """T_world_support: the plane through the markers' centres (z up, towards the markers' +z), origin at
    their centroid projected on it, x along the world x axis projected on the plane.

    With fewer than 3 markers, or collinear ones, the reference plane is the first marker's own plane.
    """
    centres = np.array([geometry.translation_of(T) for T in T_world_marker.values()])
    mean_z = np.mean([geometry.rotation_of(T)[:, 2] for T in T_world_marker.values()], axis=0)
    mean_z /= np.linalg.norm(mean_z)
    normal = mean_z
    if len(centres) >= 3:
        _, s, vt = np.linalg.svd(centres - centres.mean(axis=0))
        if s[1] > 1e-3 * max(s[0], 1e-12):  # not collinear
            normal = vt[2] if np.dot(vt[2], mean_z) > 0 else -vt[2]
    origin = centres.mean(axis=0)
    x = np.array([1.0, 0.0, 0.0]) - normal[0] * normal
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0.0, 1.0, 0.0]) - normal[1] * normal
    x /= np.linalg.norm(x)
    y = np.cross(normal, x)
    return geometry.make_transform(np.stack([x, y, normal], axis=1), origin)


@dataclass(frozen=True)
class BoxEstimate:
    """An object box in the support frame (metres) and how it was found."""

    box_min: np.ndarray
    box_max: np.ndarray
    points_used: int
    views_used: int


def find_object_box(dataset, views: Sequence[tuple[int, np.ndarray]], T_world_support: np.ndarray, *,
                    marker_centres_support: np.ndarray | None, config: TSDFConfig = TSDFConfig()) -> BoxEstimate:
    """The box around the object on the support: the blob of points above the plane at the markers' centre.

    Back-projects a few views, keeps points between _OBJECT_MIN_HEIGHT_M and _OBJECT_MAX_HEIGHT_M above the
    plane, labels the connected blobs of an occupancy grid in the plane and takes the blob with most points
    inside the markers' ring (within _MARKER_RADIUS_FRACTION of their median distance from their centre;
    the one nearest the centre when none has). The box is that blob's whole robust extent, padded by
    ``config.box_padding_m``: an object that reaches into or over the marker ring is bounded where it
    ends, not where the ring starts. Raises ReconstructionError when the blob is wider than
    _MAX_OBJECT_EXTENT_M (not a table-top object: clutter or the scene joined to it) or reaches the edge of
    what the views see (it may go on beyond: give a box).
    """
    picks = [views[i] for i in np.unique(np.linspace(0, len(views) - 1, min(_BOX_VIEWS, len(views))).astype(int))]
    T_support_world = geometry.invert(T_world_support)
    clouds = []
    for index, T_world_camera in picks:
        depth = dataset.read_depth(index)
        depth = np.where((depth >= config.depth_min_m) & (depth <= config.depth_max_m), depth, 0.0)
        points_camera = dataset.camera.backproject_depth(depth, stride=_BOX_PIXEL_STRIDE)[0]
        clouds.append(geometry.transform_points(T_support_world @ T_world_camera, points_camera))
    seen = np.concatenate(clouds) if clouds else np.zeros((0, 3))
    points = seen[(seen[:, 2] > _OBJECT_MIN_HEIGHT_M) & (seen[:, 2] < _OBJECT_MAX_HEIGHT_M)]
    centre = np.zeros(2)
    radius = np.inf
    if marker_centres_support is not None and len(marker_centres_support):
        centre = marker_centres_support[:, :2].mean(axis=0)
        ring = _MARKER_RADIUS_FRACTION * np.median(np.linalg.norm(marker_centres_support[:, :2] - centre, axis=1))
        radius = ring if ring > 0 else np.inf
    near = np.linalg.norm(points[:, :2] - centre, axis=1) < radius
    if not near.any():
        raise ReconstructionError(
            f"{dataset.root}: no depth point lies above the marker plane near the markers' centre, so there is "
            "no object to bound; check that the object stands among the markers, or give a box (--box)"
        )
    # connected blobs of an occupancy grid in the plane. Inside the ring every point counts; beyond it
    # only cells holding a point clearly above the table (_GROW_MIN_HEIGHT_M): registration errors tilt
    # the far table by more than the near-table threshold (2 degrees at 0.3 m: 10 mm)
    lo = points[:, :2].min(axis=0)
    cells = np.floor((points[:, :2] - lo) / _BOX_GRID_M).astype(int)
    grid = np.zeros(cells.max(axis=0) + 1, dtype=bool)
    grid[cells[near, 0], cells[near, 1]] = True
    tall = ~near & (points[:, 2] > _GROW_MIN_HEIGHT_M)
    grid[cells[tall, 0], cells[tall, 1]] = True
    labels, n = ndimage.label(ndimage.binary_closing(grid, iterations=1) | grid)
    point_label = labels[cells[:, 0], cells[:, 1]]
    inner = np.bincount(point_label[near], minlength=n + 1)
    inner[0] = 0
    best = int(np.argmax(inner))
    object_points = points[(point_label == best) & grid[cells[:, 0], cells[:, 1]]]
    low = np.percentile(object_points, _BOX_PERCENTILES[0], axis=0)
    high = np.percentile(object_points, _BOX_PERCENTILES[1], axis=0)
    extent = high[:2] - low[:2]
    if np.any(extent > _MAX_OBJECT_EXTENT_M):
        raise ReconstructionError(
            f"{dataset.root}: the blob above the marker plane at the markers' centre spans "
            f"{extent[0]:.2f} x {extent[1]:.2f} m, more than a table-top object ({_MAX_OBJECT_EXTENT_M:g} m): "
            "something joins the object to the scene around it; clear the table or give a box (--box)")
    # the object must end inside what the views saw of the support (else it may go on out of view)
    seen_lo = np.percentile(seen[:, :2], _SEEN_PERCENTILES[0], axis=0)
    seen_hi = np.percentile(seen[:, :2], _SEEN_PERCENTILES[1], axis=0)
    if np.any(low[:2] < seen_lo) or np.any(high[:2] > seen_hi):
        raise ReconstructionError(
            f"{dataset.root}: the object reaches the edge of what the views see of the table (object "
            f"{np.round(low[:2], 3).tolist()} .. {np.round(high[:2], 3).tolist()} m, seen "
            f"{np.round(seen_lo, 3).tolist()} .. {np.round(seen_hi, 3).tolist()} m in the marker plane); it may "
            "go on beyond: record views that show all of it, or give a box (--box)")
    if np.any(np.linalg.norm(object_points[:, :2] - centre, axis=1) >= radius):
        log.info("the object reaches beyond %.0f%% of the marker ring (%.3f m from its centre): the box grows "
                 "to %.3f x %.3f m", 100 * _MARKER_RADIUS_FRACTION, radius, extent[0], extent[1])
    pad = config.box_padding_m
    box_min = np.array([low[0] - pad, low[1] - pad, config.support_clearance_m])
    box_max = np.array([high[0] + pad, high[1] + pad, high[2] + pad])
    return BoxEstimate(box_min, box_max, len(object_points), len(picks))


def object_frame(mesh_support: Mesh) -> np.ndarray:
    """T_support_object: the base centre of the mesh on the support plane (centre of its xy bounds), z up."""
    lo, hi = mesh_support.bounds()
    return geometry.make_transform(translation=[(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0])
