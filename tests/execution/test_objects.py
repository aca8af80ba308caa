"""Simulated objects from meshes: mass and inertia, poses, convex decomposition and its cache, bad meshes."""

from __future__ import annotations

import numpy as np
import pytest

from velvet.datasets.synth.objects import make_object
from velvet.execution.config import ObjectConfig
from velvet.execution.objects import ObjectModelError, add_object, convex_parts, mass_properties, resting_pose
from velvet.execution.world import SimWorld
from velvet.geometry import from_rotvec
from velvet.mesh import Mesh

#: Mass properties of a closed triangle mesh are exact up to float rounding.
MASS_RTOL = 1e-9
#: pybullet keeps poses in double precision, its quaternion round trip is ~1e-12.
POSE_TOLERANCE = 1e-9
#: An object set down at its resting pose settles by the soft contacts' sink and the collision margin.
SETTLE_TOLERANCE_M = 0.002


def _u_shape() -> Mesh:
    """A watertight U (10 x 4 x 10 cm, 3 cm thick walls): concave, needs a decomposition."""
    from skimage.measure import marching_cubes

    occupied = np.zeros((12, 6, 12), bool)
    occupied[1:11, 1:5, 1:4] = True
    occupied[1:4, 1:5, 1:11] = True
    occupied[8:11, 1:5, 1:11] = True
    vertices, faces, _, _ = marching_cubes(occupied.astype(float), 0.5)
    return Mesh(vertices * 0.01, faces[:, ::-1])


def test_mass_and_inertia_of_a_box_are_the_solid_box_formulas():
    mesh, _ = make_object("box_flat")  # 0.20 x 0.12 x 0.08 m, base centre at the origin
    density = 180.0
    props = mass_properties(mesh, density_kgpm3=density, name="box_flat")
    size = np.array([0.20, 0.12, 0.08])
    mass = density * size.prod()
    assert props.mass_kg == pytest.approx(mass, rel=MASS_RTOL)
    np.testing.assert_allclose(props.T_object_inertial[:3, 3], [0.0, 0.0, 0.04], atol=1e-12)
    expected = mass / 12.0 * np.array([size[1] ** 2 + size[2] ** 2, size[0] ** 2 + size[2] ** 2,
                                       size[0] ** 2 + size[1] ** 2])
    np.testing.assert_allclose(np.sort(props.principal_inertia_kgm2), np.sort(expected), rtol=1e-9)


def test_object_pose_is_the_mesh_frame_not_the_inertial_frame():
    mesh, _ = make_object("box_flat")
    with SimWorld(table=False) as world:
        obj = add_object(world, mesh, name="box_flat", T_world_object=from_rotvec([0.3, -0.2, 1.0], [0.1, 0.2, 0.9]))
        np.testing.assert_allclose(obj.pose(), from_rotvec([0.3, -0.2, 1.0], [0.1, 0.2, 0.9]), atol=POSE_TOLERANCE)
        assert world.bullet.getDynamicsInfo(obj.body_id, -1)[0] == pytest.approx(obj.mass.mass_kg)


def test_an_object_set_on_the_table_stays_there():
    mesh, _ = make_object("ball")
    with SimWorld() as world:
        obj = add_object(world, mesh, name="ball")
        start = obj.pose()
        np.testing.assert_allclose(start, resting_pose(mesh, world), atol=POSE_TOLERANCE)
        world.step(world.steps_for(1.0))
        assert np.linalg.norm(obj.pose()[:3, 3] - start[:3, 3]) < SETTLE_TOLERANCE_M


def test_concave_mesh_is_decomposed_and_the_decomposition_cached(tmp_path):
    mesh = _u_shape()
    config = ObjectConfig(cache_dir=str(tmp_path))
    parts = convex_parts(mesh, config=config, name="u")
    assert len(parts) >= 3  # the two walls and the base at least
    assert all(len(p) <= config.max_hull_vertices for p in parts)
    files = list(tmp_path.glob("convex_*.npz"))
    assert len(files) == 1
    # the parts cover the U: every part's vertices lie within the mesh's bounds
    lo, hi = mesh.bounds()
    for p in parts:
        assert np.all(p >= lo - 1e-9) and np.all(p <= hi + 1e-9)
    # a fresh process reads the file: simulate by clearing the in-memory cache
    from velvet.execution import objects

    objects._memory_cache.clear()
    again = convex_parts(mesh, config=config, name="u")
    assert len(again) == len(parts) and all(np.array_equal(a, b) for a, b in zip(again, parts))
    with SimWorld() as world:
        obj = add_object(world, mesh, name="u", config=config)
        assert obj.part_count == len(parts)
        world.step(world.steps_for(0.5))  # it stands on its base, does not fall through or jump
        assert abs(obj.pose()[2, 3] - resting_pose(mesh, world)[2, 3]) < SETTLE_TOLERANCE_M


def test_a_convex_mesh_is_its_own_hull():
    mesh, _ = make_object("box_flat")
    parts = convex_parts(mesh, name="box_flat")
    assert len(parts) == 1 and len(parts[0]) == 8


@pytest.mark.parametrize("defect, message", [
    ("open", "not watertight"),
    ("inside_out", "inside out"),
    ("empty", "empty"),
    ("flat", "degenerate"),
])
def test_meshes_that_cannot_be_simulated_name_the_object(defect, message):
    box, _ = make_object("box_flat")
    if defect == "open":
        mesh = Mesh(box.vertices, box.faces[1:])
    elif defect == "inside_out":
        mesh = Mesh(box.vertices, box.faces[:, ::-1])
    elif defect == "empty":
        mesh = Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    else:  # a closed but flat tetrahedron: four coplanar points
        mesh = Mesh([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0.1, 0.1, 0]], [[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    with SimWorld() as world:
        with pytest.raises(ObjectModelError, match=message) as info:
            add_object(world, mesh, name=f"crate_{defect}")
    assert f"crate_{defect}" in str(info.value)


def test_collision_distances_are_those_of_the_mesh():
    """No hidden collision margin: a box 5 mm from a wall measures 5 mm."""
    import pybullet

    mesh, _ = make_object("box_flat")  # x from -0.1 to 0.1
    with SimWorld(table=False) as world:
        b = world.bullet
        wall = b.createMultiBody(0, b.createCollisionShape(pybullet.GEOM_BOX, halfExtents=[0.05, 0.05, 0.05]))
        obj = add_object(world, mesh, name="box_flat", T_world_object=from_rotvec([0, 0, 0], [0.155, 0.0, 0.0]))
        assert world.closest_distance(wall, obj.body_id) == pytest.approx(0.005, abs=1e-6)
