"""From a fused volume to a clean mesh: marching tetrahedra, then the clean-up of MeshConfig."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import ReconstructionError
from ..mesh import Mesh
from . import _kernels
from .cleanup import BottomClosure, decimate, fill_small_holes, remove_small_components, taubin_smooth
from .config import MeshConfig
from .marching import marching_tetrahedra
from .volume import TSDFVolume

log = logging.getLogger(__name__)

__all__ = ["MeshResult", "extract_mesh", "fill_unobserved", "is_watertight"]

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
    """

    mesh: Mesh
    raw_faces: int
    bottom: BottomClosure | None
    watertight: bool
    holes_filled: int = 0
    voxels_filled_inside: int = 0
    full_mesh: Mesh | None = None
    timings_s: dict = field(default_factory=dict)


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
                    outside_m: float) -> tuple[np.ndarray, int]:
    """A complete field for a closed model: every unobserved voxel (weight <= ``min_weight``) takes the side
    of the nearest observed voxel above it in its z column (z up, the support's normal): inside
    (``-inside_m``) below an observed inside voxel, else outside (``+outside_m``); the grid's outer layers
    are set outside so the zero level closes.

    Carving along the support's normal is what the views allow: cameras look down on the object, so an
    unobserved voxel under the observed back of a surface is hidden by the object (solid down to the
    support), one under observed free space is empty. An unseen underside (a ball's, near the contact) is
    thus closed by extruding its rim straight down to the support; the lowest layer, set outside, puts the
    bottom cap between the first two layers (moved onto the support plane afterwards).

    Returns (sdf (nx, ny, nz) float32 metres, number of unobserved voxels made inside).
    """
    observed = weight > min_weight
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


def extract_mesh(volume: TSDFVolume, *, config: MeshConfig = MeshConfig(), support_z: float | None = None,
                 threads: int = 1) -> MeshResult:
    """Mesh the zero level of ``volume`` and clean it up.

    ``support_z`` (volume frame, z up) is where the support plane lies; with ``config.close_bottom`` the
    unobserved voxels are first decided inside / outside (:func:`fill_unobserved`), so the surface is closed
    (watertight and manifold by construction of marching tetrahedra on a complete field), and its bottom
    cap is moved onto the support plane. Otherwise no surface crosses unobserved voxels and only small
    holes are filled. Raises ReconstructionError when the volume holds no surface.
    """
    closing = config.close_bottom and support_z is not None
    filled = 0
    t0 = time.perf_counter()
    with _kernels.threads(threads):
        if closing:
            sdf, filled = fill_unobserved(volume.sdf, volume.weight,
                                          min_weight=max(config.min_weight, config.fill_min_weight),
                                          inside_m=volume.truncation_neg_m, outside_m=volume.truncation_m)
            raw = marching_tetrahedra(sdf, voxel_size=volume.voxel_size_m, origin=volume.origin_volume,
                                      color=volume.color)
        else:
            raw = marching_tetrahedra(volume.sdf, weight=volume.weight, min_weight=config.min_weight,
                                      voxel_size=volume.voxel_size_m, origin=volume.origin_volume,
                                      color=volume.color)
    if raw.is_empty:
        raise ReconstructionError(
            f"the TSDF volume ({volume.dims} voxels, {100 * volume.observed_fraction():.1f}% observed) holds no "
            "surface: no view saw anything inside the box; check the poses, the box (--box) and the depth units"
        )
    t1 = time.perf_counter()
    mesh = remove_small_components(raw, min_fraction=config.min_component_fraction)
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
    mesh = decimate(full, target_faces=config.target_faces, scale=volume.voxel_size_m, pinned=pinned)
    t3 = time.perf_counter()
    return MeshResult(mesh=mesh, raw_faces=len(raw.faces), bottom=bottom, watertight=is_watertight(mesh),
                      holes_filled=holes, voxels_filled_inside=filled, full_mesh=full,
                      timings_s={"marching": t1 - t0, "cleanup": t2 - t1, "decimation": t3 - t2})
