"""TSDF fusion, SDF-tracker pose refinement, marching tetrahedra and mesh clean-up.

- :mod:`.config`: TSDFConfig (with TrackerConfig, MeshConfig), defaults from the SDF tracker paper.
- :mod:`.volume`: TSDFVolume bounded to a box, projective integration, trilinear lookup, ray casting.
- :mod:`.marching`: marching tetrahedra (numba), :mod:`.cleanup` / :mod:`.meshing`: the clean mesh.
- :mod:`.tracker`: point-to-SDF Gauss-Newton refinement of a view's pose.
- :mod:`.pipeline`: fuse registered views (with tracking) and mesh them; find the object's box.
"""

from .config import MeshConfig, TrackerConfig, TSDFConfig
from .marching import marching_tetrahedra
from .meshing import MeshResult, extract_mesh, is_watertight
from .volume import (IntegrationStats, TSDFVolume, allocate_volume, integrate, integration_pool, raycast, sample_sdf,
                     volume_memory_bytes)

__all__ = ["TSDFConfig", "TrackerConfig", "MeshConfig", "TSDFVolume", "IntegrationStats", "allocate_volume",
           "integrate", "integration_pool", "raycast", "sample_sdf", "volume_memory_bytes", "marching_tetrahedra", "extract_mesh",
           "MeshResult", "is_watertight"]
