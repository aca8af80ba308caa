"""Eq. 1 on analytic geometry, and the choice of the distance scale s against E_max = 20."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from velvet.grasping.energy import DEFAULT_DISTANCE_SCALE_M, contact_energy
from velvet.grasping.gripper import VelvetFingersModel, contact_set
from velvet.grasping.objects import prepare_object
from velvet.grasping.planner import PlannerConfig
from velvet.mesh import Mesh

S = DEFAULT_DISTANCE_SCALE_M
#: An icosphere of subdivision 5 (20 480 faces) deviates from the true sphere by at most
#: r (1 - cos(edge / 2r)) ~ 0.03 mm at r = 5 cm: 1e-4 m on distances, i.e. 0.033 in E per contact.
SPHERE_DISTANCE_TOLERANCE_M = 1e-4
#: The box mesh is exact; only float32 queries in open3d limit agreement (1e-7 m on 0.1 m).
BOX_DISTANCE_TOLERANCE_M = 1e-6
E_MAX = PlannerConfig().energy_max
#: Touching contacts: open3d's float32 distances (~1e-8 m) divided by s = 3 mm, over <= 5 contacts.
TOUCHING_ENERGY_TOLERANCE = 1e-4


@pytest.fixture(scope="module")
def sphere():
    radius = 0.05
    tm = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    return prepare_object(Mesh(tm.vertices, tm.faces), name="sphere"), radius


@pytest.fixture(scope="module")
def box():
    half = np.array([0.03, 0.04, 0.06])
    tm = trimesh.creation.box(extents=2 * half)
    return prepare_object(Mesh(tm.vertices, tm.faces), name="box"), half


def test_energy_on_a_sphere_matches_hand_computed_values(sphere):
    geometry, r = sphere
    # Contact 1: 2 cm outside on +x, normal pointing at the centre: aligned, E = 0.02 / s.
    # Contact 2: 1 cm outside on +y, normal along +x (perpendicular to o = -y): E = 1 + 0.01 / s.
    # Contact 3: 3 cm outside on -z, normal pointing away from the sphere: E = 2 + 0.03 / s.
    contacts = np.array([[r + 0.02, 0, 0], [0, r + 0.01, 0], [0, 0, -(r + 0.03)]])
    normals = np.array([[-1.0, 0, 0], [1.0, 0, 0], [0, 0, -1.0]])
    expected = np.array([0.02 / S, 1 + 0.01 / S, 2 + 0.03 / S])
    per_contact = np.array([contact_energy(contacts[i:i + 1], normals[i:i + 1], geometry.closest_points)
                            for i in range(3)])
    tolerance = SPHERE_DISTANCE_TOLERANCE_M / S
    np.testing.assert_allclose(per_contact, expected, atol=tolerance)
    # Batched over states: the same contacts in two states, the second moved 1 cm further out
    # along each contact's radial direction.
    radial = contacts / np.linalg.norm(contacts, axis=1, keepdims=True)
    batch = np.stack([contacts, contacts + 0.01 * radial])
    energies = contact_energy(batch, np.stack([normals, normals]), geometry.closest_points)
    np.testing.assert_allclose(energies, [expected.sum(), expected.sum() + 3 * 0.01 / S], atol=3 * tolerance)


def test_energy_on_a_box_matches_hand_computed_values(box):
    geometry, half = box
    # Facing the +x face 5 mm away, aligned: 0.005 / s. Over the +y face 1 cm away, tilted by 60 deg
    # in the x-y plane: 1 - cos 60 + 0.01 / s. Off the (+x, +z) edge diagonally by (3 mm, 4 mm):
    # closest point = the edge, distance 5 mm, normal along -x: 1 - 3/5 + 0.005 / s.
    contacts = np.array([[half[0] + 0.005, 0.01, 0.0], [0.0, half[1] + 0.01, 0.02],
                         [half[0] + 0.003, 0.0, half[2] + 0.004]])
    angle = math.radians(60)
    normals = np.array([[-1.0, 0, 0], [math.sin(angle), -math.cos(angle), 0], [-1.0, 0, 0]])
    expected = np.array([0.005 / S, 1 - math.cos(angle) + 0.01 / S, 1 - 0.6 + 0.005 / S])
    got = np.array([contact_energy(contacts[i:i + 1], normals[i:i + 1], geometry.closest_points)
                    for i in range(3)])
    np.testing.assert_allclose(got, expected, atol=BOX_DISTANCE_TOLERANCE_M / S)


@pytest.mark.parametrize("flavour", ["pinch", "envelope"])
def test_distance_scale_makes_e_max_separate_touching_from_two_centimetres_off(box, flavour):
    """E_max = 20 with s = 3 mm and the flavour's contact count: touching + aligned passes, contacts a
    couple of centimetres off fail whatever their alignment, 1 cm off and aligned still passes."""
    geometry, half = box
    n_contacts = len(contact_set(VelvetFingersModel(), flavour))
    # n_C contacts spread over the +x face, normals into the face, at a chosen distance.
    zs = np.linspace(-0.04, 0.04, n_contacts)
    on_face = np.stack([np.full(n_contacts, half[0]), np.zeros(n_contacts), zs], axis=1)
    into = np.tile([-1.0, 0.0, 0.0], (n_contacts, 1))
    sideways = np.tile([0.0, 1.0, 0.0], (n_contacts, 1))  # worst "reasonable" misalignment: 90 deg

    def energy(offset_m, normals):
        return float(contact_energy(on_face + [offset_m, 0, 0], normals, geometry.closest_points))

    assert energy(0.0, into) == pytest.approx(0.0, abs=TOUCHING_ENERGY_TOLERANCE)
    assert energy(0.010, into) < E_MAX  # within about a finger thickness: acceptable
    assert energy(0.020, into) > E_MAX  # a couple of centimetres off: rejected even when aligned
    assert energy(0.020, into) == pytest.approx(n_contacts * 0.02 / S, rel=1e-5)
    # Misalignment alone never exceeds 2 per contact, so touching-but-tilted contacts remain acceptable
    # while distance decides: the energy budget is mostly a distance budget.
    assert energy(0.0, sideways) == pytest.approx(0.0, abs=TOUCHING_ENERGY_TOLERANCE)  # touching: no direction to compare
    assert energy(0.001, sideways) == pytest.approx(n_contacts * (1 + 0.001 / S), rel=1e-4)
    # The largest mean offset E_max accepts for aligned contacts (15 mm pinch, 12 mm envelope).
    assert E_MAX * S / n_contacts == pytest.approx(0.015 if flavour == "pinch" else 0.012)
