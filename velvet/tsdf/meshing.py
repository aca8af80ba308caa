"""From a fused volume to a clean mesh: marching tetrahedra, then the clean-up of MeshConfig."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import math

import numpy as np
from numba import njit
from scipy import ndimage

from ..errors import ReconstructionError
from ..mesh import Mesh
from ..progress import Stages, stages
from . import _kernels
from .cleanup import BottomClosure, ComponentRemoval, decimate, fill_small_holes, remove_components, taubin_smooth
from .config import MeshConfig
from .marching import marching_tetrahedra
from .volume import TSDFVolume

log = logging.getLogger(__name__)

__all__ = ["MeshResult", "extract_mesh", "fill_unobserved", "is_watertight", "Visibility", "visibility"]

#: Visibility bits per voxel (see :func:`visibility`).
IN_VIEW = np.uint8(1)
SEEN_THROUGH = np.uint8(2)


@dataclass(frozen=True)
class Visibility:
    """What the depth images say about each voxel the TSDF left unobserved.

    Attributes:
        flags: (nx, ny, nz) uint8: IN_VIEW (1) when some view's valid depth pixel looks along the voxel's
            line of sight, SEEN_THROUGH (2) when some view measured a surface clearly behind it (the
            voxel is free space: the camera saw past it).
        views: number of views used.
    """

    flags: np.ndarray
    views: int


@njit(cache=True, nogil=True)
def _mark_visibility(flags, observed, origin, voxel_size, R, t, fx, fy, cx, cy, depth, depth_min, depth_max,
                     margin):
    nx, ny, nz = observed.shape
    height, width = depth.shape
    for i in range(nx):
        x = origin[0] + voxel_size * i
        for j in range(ny):
            y = origin[1] + voxel_size * j
            for k in range(nz):
                if observed[i, j, k] or flags[i, j, k] & 2:
                    continue
                z = origin[2] + voxel_size * k
                pz = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + t[2]
                if pz <= 0:
                    continue
                u = int(math.floor(fx * (R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + t[0]) / pz + cx + 0.5))
                v = int(math.floor(fy * (R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + t[1]) / pz + cy + 0.5))
                if u < 0 or v < 0 or u >= width or v >= height:
                    continue
                d = depth[v, u]
                if not (d >= depth_min and d <= depth_max):
                    continue
                flags[i, j, k] |= 1
                if d > pz + margin:
                    flags[i, j, k] |= 2


def visibility(volume: TSDFVolume, depths, camera, T_world_cameras, *, min_weight: float = 0.0,
               depth_range_m: tuple[float, float] = (0.1, 3.0)) -> Visibility:
    """Visibility of the unobserved voxels of ``volume`` from the depth images ``depths`` ((H, W) metres,
    an iterable) taken at ``T_world_cameras`` ((4, 4) each).

    A voxel counts as seen through when a view measured depth more than the negative truncation behind it
    (noise within the band cannot fake that): space carving, so that :func:`fill_unobserved` can tell the
    inside of an object (never seen through) from free space nobody's band reached.
    """
    observed = np.ascontiguousarray(volume.weight > min_weight)
    flags = np.zeros(volume.dims, dtype=np.uint8)
    T_volume_world = np.linalg.inv(volume.T_world_volume)
    count = 0
    for depth, T_world_camera in zip(depths, T_world_cameras):
        T_camera_volume = np.linalg.inv(T_volume_world @ np.asarray(T_world_camera, dtype=np.float64))
        _mark_visibility(flags, observed, volume.origin_volume.astype(np.float64), float(volume.voxel_size_m),
                         np.ascontiguousarray(T_camera_volume[:3, :3]), np.ascontiguousarray(T_camera_volume[:3, 3]),
                         camera.fx, camera.fy, camera.cx, camera.cy, np.ascontiguousarray(depth, dtype=np.float32),
                         float(depth_range_m[0]), float(depth_range_m[1]), float(volume.truncation_neg_m))
        count += 1
    return Visibility(flags, count)

#: Bottom-cap vertices lie strictly between the volume's first two voxel layers, the others at or above
#: the second; a hundredth of a voxel absorbs rounding.
_BOTTOM_TOLERANCE_VOXELS = 0.01


@dataclass(frozen=True)
class MeshResult:
    """A mesh in the volume frame and how it was made.

    Attributes:
        mesh: the cleaned mesh, volume frame (metres).
        raw_faces: faces straight out of marching tetrahedra.
        bottom: what closing the bottom did (None when not asked; faces_added = faces of the cap on the
            support plane).
        watertight: every edge shared by exactly two faces with opposite directions.
        holes_filled: small boundary loops (unobserved patches) closed by a fan (open models only).
        voxels_filled_inside: unobserved voxels decided inside when closing (see :func:`fill_unobserved`).
        full_mesh: the cleaned mesh before decimation (``mesh`` itself when not decimated).
        timings_s: seconds per step (marching, cleanup, decimation).
        components: what the removal of connected pieces took away (MeshConfig.min_component_fraction,
            max_speck_voxels).
    """

    mesh: Mesh
    raw_faces: int
    bottom: BottomClosure | None
    watertight: bool
    holes_filled: int = 0
    voxels_filled_inside: int = 0
    full_mesh: Mesh | None = None
    timings_s: dict = field(default_factory=dict)
    components: ComponentRemoval | None = None


def is_watertight(mesh: Mesh) -> bool:
    """Every directed edge appears once and its reverse once (closed, consistently wound, manifold edges)."""
    if mesh.is_empty:
        return False
    f = mesh.faces
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    n = len(mesh.vertices)
    keys = np.sort(directed[:, 0] * n + directed[:, 1])
    if np.any(keys[1:] == keys[:-1]):
        return False
    reverse = directed[:, 1] * n + directed[:, 0]
    pos = np.minimum(np.searchsorted(keys, reverse), len(keys) - 1)
    return bool(np.all(keys[pos] == reverse))


def fill_unobserved(sdf: np.ndarray, weight: np.ndarray, *, min_weight: float, inside_m: float,
                    outside_m: float, visibility_flags: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """A complete field for a closed model: every unobserved voxel (weight <= ``min_weight``) takes the side
    of the nearest observed voxel above it in its z column (z up, the support's normal): inside
    (``-inside_m``) below an observed inside voxel, else outside (``+outside_m``); the grid's outer layers
    are set outside so the zero level closes.

    Carving along the support's normal is what the views allow: cameras look down on the object, so an
    unobserved voxel under the observed back of a surface is hidden by the object (solid down to the
    support), one under observed free space is empty. An unseen underside (a ball's, near the contact) is
    thus closed by extruding its rim straight down to the support; the lowest layer, set outside, puts the
    bottom cap between the first two layers (moved onto the support plane afterwards).

    With ``visibility_flags`` (:func:`visibility`) the depth images decide instead (space carving): an
    unobserved voxel some view saw through is outside, one that views looked at but never through is
    inside (it lies behind what they measured: the object's inside, or a part of the support's
    neighbourhood hidden under it), and one no view looked at takes the state of the nearest decided
    voxel below it in its column (a tall object whose top leaves every view goes on straight up to the
    volume's top; nothing below: outside). Unlike the column rule this cannot leave the inside of an
    object hollow when its top was not seen (a hollow shell with a handle where its walls meet).

    Returns (sdf (nx, ny, nz) float32 metres, number of unobserved voxels made inside).
    """
    observed = weight > min_weight
    if visibility_flags is not None:
        return _fill_by_visibility(sdf, observed, visibility_flags, inside_m=inside_m, outside_m=outside_m)
    nz = sdf.shape[2]
    down = observed[:, :, ::-1]  # k = 0 is now the top layer
    index = np.where(down, np.arange(nz, dtype=np.int32), np.int32(-1))
    last = np.maximum.accumulate(index, axis=2)
    above = np.take_along_axis(sdf[:, :, ::-1], np.maximum(last, 0), axis=2)
    inside = (last >= 0) & (above < 0) & ~down
    out = np.where(down, sdf[:, :, ::-1], np.where(inside, np.float32(-inside_m), np.float32(outside_m)))
    out = np.ascontiguousarray(out[:, :, ::-1], dtype=np.float32)
    for axis in range(3):
        out[(slice(None),) * axis + (0,)] = outside_m
        out[(slice(None),) * axis + (-1,)] = outside_m
    return out, int(np.count_nonzero(inside))


def _fill_by_visibility(sdf, observed, flags, *, inside_m, outside_m):
    in_view = (flags & IN_VIEW) != 0
    free = (flags & SEEN_THROUGH) != 0
    decided = observed | in_view
    # state of decided voxels: True = inside
    state = np.where(observed, sdf < 0, ~free)
    nz = sdf.shape[2]
    index = np.where(decided, np.arange(nz, dtype=np.int32), np.int32(-1))
    last = np.maximum.accumulate(index, axis=2)  # nearest decided voxel at or below, along +z
    below = np.take_along_axis(state, np.maximum(last, 0), axis=2) & (last >= 0)
    inside = np.where(decided, state, below) & ~observed
    out = np.where(observed, sdf, np.where(inside, np.float32(-inside_m), np.float32(outside_m)))
    out = np.ascontiguousarray(out, dtype=np.float32)
    for axis in range(3):
        out[(slice(None),) * axis + (0,)] = outside_m
        out[(slice(None),) * axis + (-1,)] = outside_m
    return out, int(np.count_nonzero(inside))


def fill_cavities(sdf: np.ndarray, *, inside_m: float) -> tuple[np.ndarray, int]:
    """Voxels outside (sdf >= 0) that no path of outside voxels joins to the grid's border are inside
    (a closed model has no interior voids: such pockets are noise or unseen inside); returns (sdf, count)."""
    inside = sdf < 0
    solid = ndimage.binary_fill_holes(inside)
    pockets = solid & ~inside
    count = int(np.count_nonzero(pockets))
    if count:
        sdf = np.where(pockets, np.float32(-inside_m), sdf).astype(np.float32)
    return sdf, count


def extract_mesh(volume: TSDFVolume, *, config: MeshConfig = MeshConfig(), support_z: float | None = None,
                 threads: int = 1, visibility_flags: np.ndarray | None = None) -> MeshResult:
    """Mesh the zero level of ``volume`` and clean it up.

    ``support_z`` (volume frame, z up) is where the support plane lies; with ``config.close_bottom`` the
    unobserved voxels are first decided inside / outside (:func:`fill_unobserved`), so the surface is closed
    (watertight and manifold by construction of marching tetrahedra on a complete field), and its bottom
    cap is moved onto the support plane. Otherwise no surface crosses unobserved voxels and only small
    holes are filled. Raises ReconstructionError when the volume holds no surface.
    """
    with stages(description="meshing", total=4) as bar:
        return _extract_mesh(volume, config=config, support_z=support_z, threads=threads,
                             visibility_flags=visibility_flags, bar=bar)


def _extract_mesh(volume: TSDFVolume, *, config: MeshConfig, support_z: float | None, threads: int,
                  visibility_flags: np.ndarray | None, bar: Stages) -> MeshResult:
    closing = config.close_bottom and support_z is not None
    filled = 0
    t0 = time.perf_counter()
    with _kernels.threads(threads):
        if closing:
            bar.start("deciding unobserved voxels")
            sdf, filled = fill_unobserved(volume.sdf, volume.weight,
                                          min_weight=max(config.min_weight, config.fill_min_weight),
                                          inside_m=volume.truncation_neg_m, outside_m=volume.truncation_m,
                                          visibility_flags=visibility_flags)
            sdf, cavities = fill_cavities(sdf, inside_m=volume.truncation_neg_m)
            filled += cavities
            bar.start("marching tetrahedra")
            raw = marching_tetrahedra(sdf, voxel_size=volume.voxel_size_m, origin=volume.origin_volume,
                                      color=volume.color)
        else:
            bar.start("marching tetrahedra")
            raw = marching_tetrahedra(volume.sdf, weight=volume.weight, min_weight=config.min_weight,
                                      voxel_size=volume.voxel_size_m, origin=volume.origin_volume,
                                      color=volume.color)
    if raw.is_empty:
        raise ReconstructionError(
            f"the TSDF volume ({volume.dims} voxels, {100 * volume.observed_fraction():.1f}% observed) holds no "
            "surface: no view saw anything inside the box; check the poses, the box (--box) and the depth units"
        )
    t1 = time.perf_counter()
    bar.start("clean-up")
    mesh, components = remove_components(raw, min_fraction=config.min_component_fraction,
                                         max_speck_extent=config.max_speck_voxels * volume.voxel_size_m)
    if components.faces_removed:
        log.info("clean-up removed %d of %d connected pieces (%d faces of %d; %d specks of at most %g voxels, "
                 "%d under %.0f%% of the largest piece)", components.components_removed,
                 components.components_removed + components.components_kept, components.faces_removed,
                 len(raw.faces), components.specks_removed, config.max_speck_voxels,
                 components.components_removed - components.specks_removed, 100 * config.min_component_fraction)
    bottom = None
    holes = 0
    if closing:
        # vertices on edges from the (outside) lowest layer to the next: the bottom cap, onto the plane
        layer1_z = float(volume.origin_volume[2]) + volume.voxel_size_m
        on_bottom = mesh.vertices[:, 2] < layer1_z - _BOTTOM_TOLERANCE_VOXELS * volume.voxel_size_m
        vertices = mesh.vertices.copy()
        vertices[on_bottom, 2] = float(support_z)
        mesh = Mesh(vertices, mesh.faces, mesh.vertex_colors)
        mesh = taubin_smooth(mesh, iterations=config.taubin_iterations, lam=config.taubin_lambda,
                             mu=config.taubin_mu, fixed=on_bottom)
        cap = int(np.count_nonzero(on_bottom[mesh.faces].all(axis=1)))
        bottom = BottomClosure(loops_found=0, loops_closed=0, faces_added=cap)
    else:
        mesh = taubin_smooth(mesh, iterations=config.taubin_iterations, lam=config.taubin_lambda, mu=config.taubin_mu)
        mesh, holes = fill_small_holes(mesh, max_vertices=config.max_hole_vertices)
    t2 = time.perf_counter()
    full = mesh
    # the bottom stays on the support plane (the object frame's z = 0 is where the object stands)
    pinned = (full.vertices[:, 2] == float(support_z)) if closing else None
    bar.start("decimation")
    mesh = decimate(full, target_faces=config.target_faces, scale=volume.voxel_size_m, pinned=pinned)
    t3 = time.perf_counter()
    return MeshResult(mesh=mesh, raw_faces=len(raw.faces), bottom=bottom, watertight=is_watertight(mesh),
                      holes_filled=holes, voxels_filled_inside=filled, full_mesh=full, components=components,
                      timings_s={"marching": t1 - t0, "cleanup": t2 - t1, "decimation": t3 - t2})
