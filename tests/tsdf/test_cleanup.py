"""Mesh clean-up kernels (velvet/tsdf/cleanup.py) against plain reference implementations: unique neighbours and
border flags, component statistics and face subsets, on meshes with borders, a non-manifold edge, several
components and an unused vertex."""

from __future__ import annotations

import numpy as np
import trimesh

from velvet.mesh import Mesh
from velvet.tsdf.cleanup import _neighbours, remove_components, taubin_smooth


def _awkward_mesh() -> Mesh:
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    v = np.asarray(sphere.vertices)
    f = np.asarray(sphere.faces)
    f = f[np.asarray(sphere.triangles_center)[:, 2] < 0.03]  # an open sphere: a border
    n = len(v)
    # a speck (one triangle, 1 mm), a fin on an existing edge (non-manifold: three faces on it), an unused vertex
    speck = np.array([[0.2, 0.0, 0.0], [0.201, 0.0, 0.0], [0.2, 0.001, 0.0]])
    fin_tip = np.array([[0.0, 0.0, -0.2]])
    unused = np.array([[1.0, 1.0, 1.0]])
    faces = np.vstack([f, [[n, n + 1, n + 2]], [[f[0, 0], f[0, 1], n + 3]]])
    return Mesh(np.vstack([v, speck, fin_tip, unused]), faces)


def _reference_neighbours(faces, n_vertices):
    edge_faces: dict[tuple[int, int], int] = {}
    for a, b, c in faces:
        for u, w in ((a, b), (b, c), (c, a)):
            key = (min(u, w), max(u, w))
            edge_faces[key] = edge_faces.get(key, 0) + 1
    neighbours = [set() for _ in range(n_vertices)]
    border = np.zeros(n_vertices, dtype=bool)
    for (u, w), count in edge_faces.items():
        neighbours[u].add(w)
        neighbours[w].add(u)
        if count == 1:
            border[u] = border[w] = True
    return neighbours, border


def test_unique_neighbours_and_border_match_a_reference():
    mesh = _awkward_mesh()
    start, neighbours, border = _neighbours(mesh.faces, len(mesh.vertices))
    expected, expected_border = _reference_neighbours(mesh.faces, len(mesh.vertices))
    for v in range(len(mesh.vertices)):
        listed = neighbours[start[v]:start[v + 1]].tolist()
        assert len(listed) == len(set(listed)) and set(listed) == expected[v], v
    assert np.array_equal(border, expected_border)
    assert border.any() and not border.all()


def test_component_removal_matches_a_reference():
    mesh = _awkward_mesh()
    kept, info = remove_components(mesh, min_fraction=0.0, max_speck_extent=0.002)
    assert (info.components_removed, info.specks_removed, info.faces_removed) == (1, 1, 1)
    # the reference: drop the speck's face, keep the used vertices in order, renumber
    keep_face = np.ones(len(mesh.faces), dtype=bool)
    keep_face[-2] = False
    used = np.zeros(len(mesh.vertices), dtype=bool)
    used[mesh.faces[keep_face].ravel()] = True
    remap = np.cumsum(used) - 1
    assert np.array_equal(kept.vertices, mesh.vertices[used])
    assert np.array_equal(kept.faces, remap[mesh.faces[keep_face]])
    big, info = remove_components(mesh, min_fraction=0.5)
    assert info.components_removed == 1 and len(big.faces) == len(mesh.faces) - 1


def test_taubin_moves_interior_vertices_by_their_neighbour_average_and_keeps_the_border():
    mesh = _awkward_mesh()
    out = taubin_smooth(mesh, iterations=1, lam=0.5, mu=0.0, undo_folds=False)  # one lambda step, a zero mu step
    expected, border = _reference_neighbours(mesh.faces, len(mesh.vertices))
    for v in range(len(mesh.vertices)):
        if border[v] or not expected[v]:
            assert np.array_equal(out.vertices[v], mesh.vertices[v])
        else:
            average = mesh.vertices[sorted(expected[v])].mean(axis=0)
            assert np.allclose(out.vertices[v], mesh.vertices[v] + 0.5 * (average - mesh.vertices[v]), atol=1e-15)


def test_smoothing_puts_back_what_it_folds():
    # marching tetrahedra of noisy spheres: plain Taubin folds some of the irregular triangles into
    # self-intersections (54 pairs over these 4 fields, measured); undoing the folds leaves a fraction of
    # that (2: folds whose faces still face their one-ring), and the surface is smoothed all the same
    from velvet.mesh import self_intersecting_pairs
    from velvet.tsdf.marching import marching_tetrahedra

    n = 40
    grid = np.indices((n, n, n)).transpose(1, 2, 3, 0) - n / 2 + 0.5
    plain_pairs = guarded_pairs = 0
    for seed in range(4):
        sdf = np.linalg.norm(grid, axis=-1) - 12 + 0.6 * np.random.default_rng(seed).standard_normal((n, n, n))
        mesh = marching_tetrahedra(sdf.astype(np.float32), voxel_size=1.0, origin=np.zeros(3))
        plain = taubin_smooth(mesh, iterations=10, lam=0.5, mu=-0.53, undo_folds=False)
        guarded = taubin_smooth(mesh, iterations=10, lam=0.5, mu=-0.53)
        plain_pairs += len(self_intersecting_pairs(plain))
        guarded_pairs += len(self_intersecting_pairs(guarded))
        moved = np.any(guarded.vertices != mesh.vertices, axis=1)
        assert moved.mean() > 0.95  # only the corners of folded faces were put back
        centre = n / 2 - 0.5
        spread = lambda m: np.std(np.linalg.norm(m.vertices - centre, axis=1))  # noqa: E731
        assert spread(guarded) < spread(mesh) and spread(guarded) < 1.05 * spread(plain)  # smoothed all the same
    assert plain_pairs >= 20
    assert guarded_pairs <= plain_pairs / 5
