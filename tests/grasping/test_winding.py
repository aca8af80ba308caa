"""Inside/outside by the generalised winding number (velvet.grasping.winding) and its use in
ObjectGeometry's occupancy, signed distance and distance grid."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from velvet.datasets.synth.objects import make_object
from velvet.grasping.objects import prepare_object
from velvet.grasping.winding import build_winding_tree, exact_winding_numbers, winding_numbers
from velvet.mesh import Mesh

#: The tree's far-field (dipole) approximation against the exact sum over all triangles: measured
#: max error 0.035 at far_factor 2 (the default) on the keg, the ball and a box; 0.1 leaves room
#: and is still 4x from the 0.5 decision threshold.
FAR_FIELD_TOLERANCE = 0.1
#: Offsets along the outward face normal at which points must be outside / inside (issue 15: a
#: point 23 mm outside the keg came out inside with open3d's single-ray test).
OUTSIDE_OFFSET_M = 0.023
INSIDE_OFFSET_M = 0.002
#: A point offset along a face normal is known to be on that side only if its nearest surface
#: point is the one it was offset from: its unsigned distance equals the offset (float32 open3d).
NEAREST_TOLERANCE_M = 1e-5
#: Analytic shapes: points this close to the (faceted) surface are not classified (float rounding).
SURFACE_BAND_M = 1e-4
#: Grid points of the planner's distance grids (3 mm and 2 mm voxels, 4 cm margin) that open3d's
#: single-ray compute_occupancy put inside the keg although they are 46.5 mm and 12.8 mm outside
#: (found by scanning those grids against the keg's analytic radius; open3d 0.20).
KEG_SINGLE_RAY_FAILURES = np.array([[-0.128, -0.041, 0.113], [-0.076, -0.066, 0.116]], dtype=np.float32)


def _tm(mesh: Mesh) -> trimesh.Trimesh:
    return trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)


#: The 5-litre party keg the single-ray failures above were found on (the built-in keg was that size
#: until it was made graspable by the Velvet Fingers, see velvet.datasets.synth.objects).
PARTY_KEG_DIMENSIONS = {"radius_rim_m": 0.080, "radius_belly_m": 0.088, "height_m": 0.25}


@pytest.fixture(scope="module")
def keg():
    mesh, _ = make_object("keg", dimensions=PARTY_KEG_DIMENSIONS)
    return mesh


@pytest.fixture(scope="module")
def keg_geometry(keg):
    return prepare_object(keg, name="keg")


def test_sphere_inside_outside_matches_the_analytic_sphere():
    radius = 0.05
    tm = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    # The facets lie between the inscribed radius (face planes) and the vertex radius.
    inscribed = float(np.abs(np.einsum("ij,ij->i", tm.face_normals, tm.triangles_center)).min())
    rng = np.random.default_rng(0)
    p = rng.uniform(-1.6 * radius, 1.6 * radius, (20000, 3))
    r = np.linalg.norm(p, axis=1)
    inside, outside = r < inscribed - SURFACE_BAND_M, r > radius + SURFACE_BAND_M
    w = winding_numbers(build_winding_tree(tm.vertices, tm.faces), p)
    assert np.all(np.abs(w[inside] - 1.0) < FAR_FIELD_TOLERANCE)
    assert np.all(np.abs(w[outside]) < FAR_FIELD_TOLERANCE)
    assert inside.sum() > 2000 and outside.sum() > 10000


def test_box_inside_outside_is_exact():
    half = np.array([0.03, 0.05, 0.08])
    tm = trimesh.creation.box(extents=2 * half)
    rng = np.random.default_rng(1)
    p = rng.uniform(-1.5 * half, 1.5 * half, (20000, 3))
    # Also points on the box's symmetry planes and on lines through its vertices and edges, where a
    # ray cast along an axis grazes edges and vertices.
    grazing = np.concatenate([np.stack([np.full(50, 0.0), np.linspace(-0.07, 0.07, 50), np.full(50, half[2])], 1),
                              np.stack([np.linspace(-0.05, 0.05, 50), np.full(50, half[1]), np.full(50, half[2])], 1),
                              np.stack([np.linspace(-0.05, 0.05, 50), np.zeros(50), np.zeros(50)], 1)])
    grazing = grazing + np.array([0.0, 0.0, 1.0]) * rng.choice([-2, 2], size=(len(grazing), 1)) * SURFACE_BAND_M
    p = np.concatenate([p, grazing])
    margin = np.min(half - np.abs(p), axis=1)  # > 0 inside, < 0 outside (the L-inf "distance")
    known = np.abs(margin) > SURFACE_BAND_M
    geometry = prepare_object(Mesh(tm.vertices, tm.faces), name="box")
    np.testing.assert_array_equal(geometry.occupancy(p[known]), margin[known] > 0)
    sd = geometry.signed_distance(p[known])
    np.testing.assert_array_equal(sd < 0, margin[known] > 0)


def test_tree_matches_the_exact_sum(keg):
    rng = np.random.default_rng(2)
    tm = _tm(keg)
    points, faces = trimesh.sample.sample_surface(tm, 1000, seed=3)
    offsets = rng.uniform(-0.01, 0.03, len(points))
    p = points + offsets[:, None] * tm.face_normals[faces]
    exact = exact_winding_numbers(keg.vertices, keg.faces, p)
    fast = winding_numbers(build_winding_tree(keg.vertices, keg.faces), p)
    assert np.abs(exact - fast).max() < FAR_FIELD_TOLERANCE


def _offset_points(mesh: Mesh, offset_m: float, n: int, seed: int):
    """Points ``offset_m`` along the outward face normal of surface samples (negative: inwards),
    kept only where that sample is their nearest surface point (so their side is known); the rim,
    the hoops and the caps' edges get their share by sampling every face with equal weight."""
    import open3d as o3d

    tm = _tm(mesh)
    rng = np.random.default_rng(seed)
    faces = rng.integers(len(mesh.faces), size=n)  # uniform over faces: small rim faces as often as big ones
    u, v = rng.uniform(size=(2, n))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    tri = tm.triangles[faces]
    on_surface = tri[:, 0] + u[:, None] * (tri[:, 1] - tri[:, 0]) + v[:, None] * (tri[:, 2] - tri[:, 0])
    p = on_surface + offset_m * tm.face_normals[faces]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    distance = scene.compute_distance(o3d.core.Tensor(p.astype(np.float32))).numpy()
    return p[np.abs(distance - abs(offset_m)) < NEAREST_TOLERANCE_M]


def test_keg_points_23_mm_outside_are_outside_and_2_mm_inside_are_inside(keg, keg_geometry):
    geometry = keg_geometry
    outside = _offset_points(keg, OUTSIDE_OFFSET_M, 30000, seed=4)
    inside = _offset_points(keg, -INSIDE_OFFSET_M, 30000, seed=5)
    assert len(outside) > 15000 and len(inside) > 15000
    assert not geometry.occupancy(outside).any()
    assert geometry.occupancy(inside).all()
    assert np.all(geometry.signed_distance(outside) > 0)
    assert np.all(geometry.signed_distance(inside) < 0)
    # The distance grid agrees (its values near the surface are exact distances, signed by occupancy).
    assert np.all(geometry.grid_distance(outside) > 0)
    assert np.all(geometry.grid_distance(inside) < 0)


def test_keg_points_a_single_ray_got_wrong_are_outside(keg_geometry):
    p = KEG_SINGLE_RAY_FAILURES.astype(np.float64)
    assert np.all(np.hypot(p[:, 0], p[:, 1]) > 0.09)  # beyond the belly's 88 mm radius: outside
    geometry = keg_geometry
    assert not geometry.occupancy(p).any()
    assert np.all(geometry.signed_distance(p) > 0.01)
    assert np.all(geometry.grid_distance(p) > 0.01)


def test_grid_signs_match_the_exact_winding_number_on_the_keg(keg, keg_geometry):
    # Voxels of the planner's distance grid have the sign the exact winding number gives.
    geometry = keg_geometry
    idx = np.indices(geometry.sdf_values.shape).reshape(3, -1).T
    rng = np.random.default_rng(6)
    pick = rng.choice(len(idx), size=5000, replace=False)
    p = geometry.sdf_origin + idx[pick] * geometry.sdf_voxel_m
    exact_inside = exact_winding_numbers(keg.vertices, keg.faces, p) >= 0.5
    np.testing.assert_array_equal(geometry.sdf_values.reshape(-1)[pick] < 0, exact_inside)


def test_an_open_mesh_degrades_gracefully():
    # A sphere with one face removed: well inside and well outside keep their answers.
    tm = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    faces = tm.faces[1:]
    tree = build_winding_tree(tm.vertices, faces)
    w = winding_numbers(tree, np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.2], [0.03, 0.0, 0.0]]))
    assert w[0] > 0.9 and abs(w[1]) < 0.1 and w[2] > 0.9
