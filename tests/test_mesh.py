"""velvet.mesh.self_intersecting_pairs: the pairs Open3D's all-pairs test finds, on a grid of cells."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import trimesh

from velvet.mesh import Mesh, self_intersecting_pairs


def _open3d_pairs(mesh: Mesh) -> np.ndarray:
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices),
                                  o3d.utility.Vector3iVector(mesh.faces.astype(np.int32)))
    pairs = np.asarray(m.get_self_intersecting_triangles()).reshape(-1, 2)
    return np.unique(np.sort(pairs, axis=1), axis=0) if len(pairs) else np.zeros((0, 2), dtype=np.int64)


@pytest.mark.parametrize("cell_m", [None, 0.003, 0.05])
def test_the_same_pairs_as_open3d_at_any_cell_size(cell_m):
    a = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    b = trimesh.creation.icosphere(subdivisions=3, radius=0.04)
    b.apply_translation([0.06, 0.01, 0.005])
    both = trimesh.util.concatenate([a, b])
    mesh = Mesh(np.asarray(both.vertices), np.asarray(both.faces))
    expected = _open3d_pairs(mesh)
    assert len(expected) > 20
    assert np.array_equal(self_intersecting_pairs(mesh, cell_m=cell_m), expected)


def test_a_closed_sphere_has_none():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    assert len(self_intersecting_pairs(Mesh(np.asarray(sphere.vertices), np.asarray(sphere.faces)))) == 0
