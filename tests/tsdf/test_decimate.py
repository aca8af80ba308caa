"""velvet's quadric edge collapse: closed meshes stay closed with their topology, on their surface."""

from __future__ import annotations

import numpy as np
import pytest

from velvet.mesh import Mesh
from velvet.tsdf.cleanup import boundary_loops
from velvet.tsdf.decimate import quadric_decimate
from velvet.tsdf.marching import marching_tetrahedra
from velvet.tsdf.meshing import is_watertight

#: Planar faces are represented exactly by their quadrics: the decimated box's vertices stay within this
#: many voxels of the dense surface (float rounding of the quadric minimiser and the edge fallbacks).
BOX_ON_SURFACE_VOXELS = 0.02
#: Curved surfaces at ~20x fewer faces: vertices within a tenth of a voxel of the dense surface, and the
#: volume within 2% (chords of a curve of radius 7 voxels at ~2-voxel edges cut ~1.5% of it).
CURVED_ON_SURFACE_VOXELS = 0.1
VOLUME_REL = 0.02


def _distance_to(mesh: Mesh, points: np.ndarray) -> np.ndarray:
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def _grid(n: int) -> np.ndarray:
    return np.mgrid[0:n, 0:n, 0:n].astype(np.float64) - (n - 1) / 2.0


def _cap_area(mesh: Mesh) -> float:
    """Area of the faces lying on z = 0."""
    cap = np.all(mesh.vertices[mesh.faces, 2] == 0.0, axis=1)
    a, b, c = (mesh.vertices[mesh.faces[cap, i]] for i in range(3))
    return 0.5 * float(np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())


def _decimated(mesh: Mesh, target: int, **kw) -> Mesh:
    v, f, c, _ = quadric_decimate(mesh.vertices, mesh.faces, target_faces=target, scale=1.0, **kw)
    return Mesh(v, f)


def test_a_box_keeps_its_corners_edges_and_faces():
    half = np.array([14.0, 9.0, 20.0])
    g = _grid(56)
    q = np.abs(g) - half[:, None, None, None]
    sdf = np.linalg.norm(np.maximum(q, 0), axis=0) + np.minimum(q.max(axis=0), 0)
    dense = marching_tetrahedra(sdf)
    small = _decimated(dense, 800)
    assert len(small.faces) <= 800 < len(dense.faces) / 20
    assert is_watertight(small) and small.to_trimesh().euler_number == 2
    assert _distance_to(dense, small.vertices).max() < BOX_ON_SURFACE_VOXELS
    # the eight corners are kept: a vertex of the small mesh at each of the dense mesh's extreme corners
    for sign in np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).T.reshape(-1, 3):
        corner = dense.vertices[np.argmax(dense.vertices @ sign)]
        assert np.min(np.linalg.norm(small.vertices - corner, axis=1)) < 0.5
    assert small.volume() == pytest.approx(dense.volume(), rel=VOLUME_REL)


def test_a_torus_keeps_its_hole():
    g = _grid(64)
    ring = np.sqrt(g[0] ** 2 + g[1] ** 2) - 18.0
    sdf = np.sqrt(ring**2 + g[2] ** 2) - 7.0
    dense = marching_tetrahedra(sdf)
    assert dense.to_trimesh().euler_number == 0
    small = _decimated(dense, 3000)
    assert len(small.faces) <= 3000
    assert is_watertight(small)
    assert small.to_trimesh().euler_number == 0, "genus 1 stays genus 1 (link condition)"
    assert _distance_to(dense, small.vertices).max() < CURVED_ON_SURFACE_VOXELS
    assert small.volume() == pytest.approx(dense.volume(), rel=VOLUME_REL)


def test_pinned_vertices_stay_on_their_plane():
    # a cylinder cut by the plane z = 0 (its bottom cap lies exactly on it, as a scan's on the support)
    n = 48
    g = _grid(n)
    g[2] += (n - 1) / 2.0 - 4.0  # z = 0 four samples above the grid's bottom
    sdf = np.maximum(np.sqrt(g[0] ** 2 + g[1] ** 2) - 15.0, np.maximum(g[2] - 30.0, -g[2]))
    dense = marching_tetrahedra(sdf, origin=(0.0, 0.0, -4.0))
    bottom = np.abs(dense.vertices[:, 2]) < 1e-9
    vertices = dense.vertices.copy()
    vertices[bottom, 2] = 0.0
    dense = Mesh(vertices, dense.faces)
    pinned = vertices[:, 2] == 0.0
    assert pinned.sum() > 100
    v, f, _, _ = quadric_decimate(dense.vertices, dense.faces, target_faces=1000, scale=1.0, pinned=pinned)
    small = Mesh(v, f)
    assert is_watertight(small)
    assert small.vertices[:, 2].min() == 0.0, "nothing sinks below the plane"
    assert _cap_area(small) == pytest.approx(_cap_area(dense), rel=VOLUME_REL), "the cap stays whole on the plane"


def test_an_open_mesh_keeps_its_border():
    g = _grid(50)
    sdf = np.sqrt((g**2).sum(0)) - 20.0
    weight = np.ones_like(sdf)
    weight[:, :, :25] = 0.0  # lower half unobserved: an open hemisphere
    dense = marching_tetrahedra(sdf, weight=weight)
    border = np.unique(np.concatenate(boundary_loops(dense)))
    v, f, _, _ = quadric_decimate(dense.vertices, dense.faces, target_faces=600, scale=1.0)
    small = Mesh(v, f)
    small_border = np.unique(np.concatenate(boundary_loops(small)))
    assert len(f) < len(dense.faces)
    # the same outline: every border position of the dense mesh is still a border vertex
    assert len(small_border) == len(border)
    assert np.allclose(np.sort(small.vertices[small_border], axis=0), np.sort(dense.vertices[border], axis=0))
