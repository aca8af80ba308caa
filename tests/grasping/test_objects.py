"""The object's signed-distance grid as a source of closest points (the annealing's energy)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from velvet.grasping.objects import prepare_object
from velvet.mesh import Mesh

#: Query shell: 0.5-25 mm outside the surface, where the annealing's contacts look for the object
#: (the grid is exact-valued up to 3 cm out; a trilinear cell near that edge mixes in the coarser
#: distance transform, so the test stays one voxel and more inside it).
SHELL_M = (0.0005, 0.025)
#: Icosphere r = 4 cm, 3 mm voxels: trilinear error ~ voxel^2 / (8 r) = 0.03 mm on distances; the
#: faceted mesh (2.5 mm edges) makes the exact closest point snap to facets, hence a few degrees of
#: direction difference against the smooth grid. Measured: distance error p99 0.06 mm, direction
#: p99 2.8 deg.
SPHERE_DISTANCE_P99_M = 1e-4
SPHERE_DIRECTION_P99_DEG = 4.0
#: On a box face away from the edges the distance is linear, which trilinear interpolation
#: reproduces: only open3d's float32 answers (1e-7 m on 0.1 m) remain.
PLANE_TOLERANCE_M = 1e-5
#: Grid energy vs exact energy (Eq. 1, 5 envelope contacts) over legal states of a box with
#: E <= 40: the error per state stays a fraction of the recheck margin (0.5) except near edges.
#: Measured: p90 0.42, p99 0.54.
ENERGY_P90 = 0.5
ENERGY_P99 = 1.0
#: The velvet energy adds the friction-cone term (6 per radian) on surface normals: the grid's
#: gradient smooths the distance field's kink over about a voxel at the box's edges, so the normals
#: of contacts within ~3 mm of an edge differ by tens of degrees there. Measured on the same states
#: (p50 / p90 / p99): 0.26 / 1.40 / 6.1; away from edges the two agree like Eq. 1's.
VELVET_ENERGY_P50 = 0.5
VELVET_ENERGY_P90 = 2.0


def _shell_points(geometry, rng, n):
    idx = rng.integers(len(geometry.mesh.vertices), size=n)
    directions = geometry.vertex_normals[idx] + rng.normal(0.0, 0.3, (n, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    offsets = rng.uniform(*SHELL_M, n)
    return geometry.mesh.vertices[idx] + offsets[:, None] * directions


@pytest.fixture(scope="module")
def sphere():
    tm = trimesh.creation.icosphere(subdivisions=5, radius=0.04)
    return prepare_object(Mesh(tm.vertices, tm.faces), name="sphere")


def test_grid_closest_points_match_raycasting_scene_on_a_sphere(sphere):
    rng = np.random.default_rng(0)
    p = _shell_points(sphere, rng, 4000)
    # Only points truly in the shell (the perturbed directions may leave it).
    d_exact = np.abs(sphere.signed_distance(p))
    p = p[(d_exact >= SHELL_M[0]) & (d_exact <= SHELL_M[1])]
    grid, valid = sphere.grid_closest_points(p)
    exact = sphere.closest_points(p)
    assert valid.all()
    dist_err = np.abs(np.linalg.norm(grid - p, axis=1) - np.linalg.norm(exact - p, axis=1))
    o_grid, o_exact = grid - p, exact - p
    cos = np.einsum("ij,ij->i", o_grid, o_exact) / (np.linalg.norm(o_grid, axis=1) * np.linalg.norm(o_exact, axis=1))
    angle = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    assert np.percentile(dist_err, 99) <= SPHERE_DISTANCE_P99_M
    assert np.percentile(angle, 99) <= SPHERE_DIRECTION_P99_DEG


def test_grid_closest_points_are_exact_over_a_box_face():
    half = np.array([0.03, 0.04, 0.06])
    tm = trimesh.creation.box(extents=2 * half)
    geometry = prepare_object(Mesh(tm.vertices, tm.faces), name="box")
    rng = np.random.default_rng(1)
    n = 2000
    # Over the +x face, laterally at least 2 voxels inside its edges (the face's Voronoi slab).
    margin = 2 * geometry.sdf_voxel_m
    p = np.stack([half[0] + rng.uniform(*SHELL_M, n), rng.uniform(-half[1] + margin, half[1] - margin, n),
                  rng.uniform(-half[2] + margin, half[2] - margin, n)], axis=1)
    grid, valid = geometry.grid_closest_points(p)
    assert valid.all()
    expected = p.copy()
    expected[:, 0] = half[0]
    np.testing.assert_allclose(grid, expected, atol=PLANE_TOLERANCE_M)
    np.testing.assert_allclose(geometry.closest_points(p), expected, atol=PLANE_TOLERANCE_M)


def test_points_beyond_the_grid_are_flagged(sphere):
    far = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0415]])
    _, valid = sphere.grid_closest_points(far)
    assert valid.tolist() == [False, True]


@pytest.mark.parametrize("energy", ["paper", "velvet"])
def test_grid_energy_tracks_the_exact_energy_on_legal_states(energy):
    from velvet.grasping.planner import GraspProblem, PlannerConfig, _base_frames

    tm = trimesh.creation.box(extents=(0.06, 0.08, 0.12))
    geometry = prepare_object(Mesh(tm.vertices, tm.faces), name="box")
    problem = GraspProblem(geometry, "envelope", PlannerConfig(energy=energy))
    rng = np.random.default_rng(0)
    n = 6000
    problem.set_bases(_base_frames(geometry, rng.integers(len(geometry.mesh.vertices), size=n), 0.95))
    states = np.stack([rng.uniform(0.05, 0.3, n), rng.uniform(-0.3, 0.3, n), rng.uniform(-0.3, 0.3, n),
                       rng.uniform(0.0, 1.57, n)], axis=1)
    chains = np.arange(n)
    keep = problem.legal(states, chains)
    states, chains = states[keep], chains[keep]
    exact = problem.exact_energy(states, chains)
    near = exact <= 40.0
    assert near.sum() >= 50
    error = np.abs(problem.energy(states, chains) - exact)[near]
    if energy == "paper":
        assert np.percentile(error, 90) <= ENERGY_P90
        assert np.percentile(error, 99) <= ENERGY_P99
    else:
        assert np.percentile(error, 50) <= VELVET_ENERGY_P50
        assert np.percentile(error, 90) <= VELVET_ENERGY_P90


#: The working copy of a 20k-face sphere simplified to 2k faces stays within this of the full
#: mesh (quadric decimation keeps vertices near the surface; the sagitta of a 4.8 mm facet on a
#: 4 cm sphere is ~0.1 mm, plus the vertices' own moves: measured 0.30 mm).
SIMPLIFIED_SPHERE_DEVIATION_M = 5e-4


def test_a_large_mesh_is_planned_on_a_simplified_working_copy():
    from velvet.grasping.objects import ObjectGeometryConfig, simplify_for_planning

    radius = 0.04
    tm = trimesh.creation.icosphere(subdivisions=5, radius=radius)  # 20 480 faces
    config = ObjectGeometryConfig(planning_faces=2000)
    geometry = prepare_object(Mesh(tm.vertices, tm.faces), name="sphere", config=config)
    assert len(geometry.mesh.faces) <= 2000 < geometry.source_faces == len(tm.faces)
    assert any("simplification" in r for r in geometry.repairs)
    copy = trimesh.Trimesh(geometry.mesh.vertices, geometry.mesh.faces, process=False)
    assert copy.is_watertight and copy.is_winding_consistent
    # Its deviation is measured, small, and the copy lies on the analytic sphere within it.
    assert 0 < geometry.simplification_error_m <= SIMPLIFIED_SPHERE_DEVIATION_M
    r = np.linalg.norm(geometry.mesh.vertices, axis=1)
    assert np.abs(r - radius).max() <= SIMPLIFIED_SPHERE_DEVIATION_M
    # Inside/outside and distances come from the copy: a point 2 mm out is 2 mm out.
    p = np.array([[0.0, 0.0, radius + 0.002], [0.0, 0.0, radius - 0.002]])
    np.testing.assert_allclose(geometry.signed_distance(p), [0.002, -0.002], atol=SIMPLIFIED_SPHERE_DEVIATION_M)
    # planning_faces = 0, or a mesh already small enough, keeps the full mesh.
    mesh = Mesh(tm.vertices, tm.faces)
    for faces in (0, len(tm.faces)):
        kept, error, note = simplify_for_planning(mesh, config=ObjectGeometryConfig(planning_faces=faces))
        assert kept is mesh and error == 0.0 and note is None
