"""From a fused volume to a clean mesh: marching tetrahedra, then the clean-up of MeshConfig."""

from __future__ import annotations

import logging
from dataclasses import dataclass

from ..errors import ReconstructionError
from ..mesh import Mesh
from . import _kernels
from .cleanup import BottomClosure, close_bottom, decimate, fill_small_holes, remove_small_components, taubin_smooth
from .config import MeshConfig
from .marching import marching_tetrahedra
from .volume import TSDFVolume

log = logging.getLogger(__name__)

__all__ = ["MeshResult", "extract_mesh"]

#: Bottom-loop vertices lie on the plane of the volume's first voxel layer; marching tetrahedra puts them
#: exactly there, smoothing keeps boundary vertices fixed: a hundredth of a voxel absorbs rounding.
_BOTTOM_TOLERANCE_VOXELS = 0.01


@dataclass(frozen=True)
class MeshResult:
    """A mesh in the volume frame and how it was made.

    Attributes:
        mesh: the cleaned mesh, volume frame (metres).
        raw_faces: faces straight out of marching tetrahedra.
        bottom: what closing the bottom did (None when not asked).
        watertight: every edge shared by exactly two faces with opposite directions.
        holes_filled: small boundary loops (unobserved patches) closed by a fan.
    """

    mesh: Mesh
    raw_faces: int
    bottom: BottomClosure | None
    watertight: bool
    holes_filled: int = 0


def is_watertight(mesh: Mesh) -> bool:
    """Every directed edge appears once and its reverse once (closed, consistently wound, manifold edges)."""
    import numpy as np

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


def extract_mesh(volume: TSDFVolume, *, config: MeshConfig = MeshConfig(), support_z: float | None = None,
                 threads: int = 1) -> MeshResult:
    """Mesh the zero level of ``volume`` and clean it up.

    ``support_z`` (volume frame, z up) is where the support plane lies; with ``config.close_bottom`` the
    open bottom (cut by the volume's lowest layer) is closed on it. Raises ReconstructionError when the
    volume holds no surface.
    """
    with _kernels.threads(threads):
        raw = marching_tetrahedra(volume.sdf, weight=volume.weight, min_weight=config.min_weight,
                                  voxel_size=volume.voxel_size_m, origin=volume.origin_volume, color=volume.color)
    if raw.is_empty:
        raise ReconstructionError(
            f"the TSDF volume ({volume.dims} voxels, {100 * volume.observed_fraction():.1f}% observed) holds no "
            "surface: no view saw anything inside the box; check the poses, the box (--box) and the depth units"
        )
    mesh = remove_small_components(raw, min_fraction=config.min_component_fraction)
    mesh = taubin_smooth(mesh, iterations=config.taubin_iterations, lam=config.taubin_lambda, mu=config.taubin_mu)
    bottom = None
    if config.close_bottom and support_z is not None:
        mesh, bottom = close_bottom(mesh, bottom_z=float(volume.origin_volume[2]), support_z=float(support_z),
                                    tolerance=_BOTTOM_TOLERANCE_VOXELS * volume.voxel_size_m)
    mesh, holes = fill_small_holes(mesh, max_vertices=config.max_hole_vertices)
    mesh = decimate(mesh, target_faces=config.target_faces)  # last: it moves the bottom rim off its plane
    return MeshResult(mesh=mesh, raw_faces=len(raw.faces), bottom=bottom, watertight=is_watertight(mesh),
                      holes_filled=holes)
