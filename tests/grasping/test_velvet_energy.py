"""The velvet energy: recalibrated Eq. 1 plus the friction-cone term across opposing contacts, and
the contacts it uses (the envelope's palm contact where an object can meet it)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from velvet.errors import ConfigError
from velvet.grasping.energy import VelvetEnergyConfig, antipodal_terms, velvet_energy
from velvet.grasping.gripper import contact_set, contacts_gripper
from velvet.grasping.objects import prepare_object
from velvet.grasping.planner import PlannerConfig, energy_of_contacts, opposing_pairs, planning_contacts, width_pairs
from velvet.mesh import Mesh

CONE = VelvetEnergyConfig().cone_rad
#: Closest points and normals come from open3d in float32: angles to ~1e-6 rad, distances 1e-7 m.
FLOAT32_ANGLE_TOLERANCE_RAD = 1e-4
#: Contacts near an exact box: float32 distances (~1e-8 m / s = 5 mm) and angles over 4 contacts.
TOUCHING_ENERGY_TOLERANCE = 1e-3
#: The pinch contacts are placed this far outside the box's faces (no touching special case).
GAP_M = 0.0005


@pytest.fixture(scope="module")
def box():
    half = np.array([0.03, 0.04, 0.06])
    tm = trimesh.creation.box(extents=2 * half)
    return prepare_object(Mesh(tm.vertices, tm.faces), name="box"), half


def test_opposing_pairs_face_each_other_in_the_gripper_frame():
    model = PlannerConfig().gripper
    for flavour in ("pinch", "envelope"):
        contacts = contact_set(model, flavour)
        pairs = opposing_pairs(contacts)
        assert len(pairs) == 2
        p, _ = contacts_gripper(model, contacts, np.array([math.pi / 2]))
        for i, j in pairs:
            assert contacts.finger_sign[i] == 1 and contacts.finger_sign[j] == -1
            # Mirror images across the gripper's x = 0 plane: same y and z, opposite x.
            np.testing.assert_allclose(p[0, i] * [-1, 1, 1], p[0, j], atol=1e-12)


def test_antipodal_term_is_zero_across_a_sphere_and_large_on_one_face():
    pairs = np.array([[0, 1]])
    # Across a sphere's diameter: the normals point along the axis, outward.
    closest = np.array([[0.05, 0.0, 0.0], [-0.05, 0.0, 0.0]])
    normals = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    assert antipodal_terms(closest, normals, pairs, cone_rad=CONE)[0] == 0.0
    # Both closest points on one face (fingertips splayed on a box top): both normals 90 deg off.
    closest = np.array([[0.04, 0.0, 0.1], [-0.04, 0.0, 0.1]])
    normals = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(antipodal_terms(closest, normals, pairs, cone_rad=CONE)[0],
                               2 * (math.pi / 2 - CONE))
    # A pair inside the cone on one side and 10 deg outside on the other.
    tilt = CONE + math.radians(10)
    normals = np.array([[1.0, 0.0, 0.0], [-math.cos(tilt), 0.0, math.sin(tilt)]])
    closest = np.array([[0.05, 0.0, 0.0], [-0.05, 0.0, 0.0]])
    np.testing.assert_allclose(antipodal_terms(closest, normals, pairs, cone_rad=CONE)[0], math.radians(10),
                               atol=1e-12)


def _pinch_contacts_across(half, alpha, depth):
    """Pinch contacts of a gripper above the box's top, closing along x, fingertips ``depth`` below the top."""
    model = PlannerConfig().gripper
    contacts = planning_contacts(PlannerConfig(), "pinch")
    p, n = contacts_gripper(model, contacts, np.array([alpha]))
    # Gripper axes in the object frame: x = +x (closing), y = -z (approach from above), z = x cross y = +y.
    R = np.column_stack([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    tip_y = p[0, :, 1].max()
    t = np.array([0.0, 0.0, half[2] - depth + tip_y])
    return p[0] @ R.T + t, n[0] @ R.T, contacts


def test_a_squeeze_across_the_box_costs_less_than_fingertips_on_its_top(box):
    geometry, half = box
    config = PlannerConfig()
    model = config.gripper
    # Opening at which the pinch contacts touch the +-x faces (6 cm apart): solve on a fine grid.
    alphas = np.linspace(0.3, math.pi / 2, 20001)
    contacts = planning_contacts(config, "pinch")
    p, _ = contacts_gripper(model, contacts, alphas)
    k = np.argmin(np.abs(p[:, 0, 0] - (half[0] + GAP_M)))
    alpha_near = alphas[k]
    points, normals, _ = _pinch_contacts_across(half, alpha_near, depth=0.02)
    gap = points[:, 0].max() - half[0]
    pairs, widths = opposing_pairs(contacts), width_pairs(contacts)
    squeeze = energy_of_contacts(geometry, points[None], normals[None], pairs, config, widths=widths)[0]
    # A gap off both faces and antipodal: the distances and the fingertips' tilt against the faces
    # (contact normal (-sin alpha, ...) against o = -x) remain, no friction-cone term.
    v = config.velvet_energy
    expected = 4 * (v.alignment_weight * (1 - math.sin(alpha_near)) + gap / v.distance_scale_m)
    np.testing.assert_allclose(squeeze, expected, atol=TOUCHING_ENERGY_TOLERANCE)
    # Opened wide over the top face: the fingertips rest on it (Eq. 1 likes that, velvet's does not).
    wide = alphas[np.argmin(np.abs(p[:, 0, 0] - 0.025))]
    points, normals, _ = _pinch_contacts_across(half, wide, depth=0.0)
    top = energy_of_contacts(geometry, points[None], normals[None], pairs, config, widths=widths)[0]
    assert top > squeeze + config.velvet_energy.antipodal_weight * (math.pi / 2 - CONE)


def test_velvet_envelope_palm_contact_is_where_an_object_can_reach():
    config = PlannerConfig()
    model = config.gripper
    paper = contact_set(model, "envelope")
    velvet = planning_contacts(config, "envelope")
    palm = paper.finger_sign == 0
    assert paper.points_local[palm, 1] == pytest.approx(model.joint_y_m)
    assert velvet.points_local[palm, 1] == pytest.approx(model.joint_y_m + model.belt_inset_m)
    np.testing.assert_array_equal(velvet.points_local[~palm], paper.points_local[~palm])
    # The paper's energy keeps Fig. 2's contacts.
    np.testing.assert_array_equal(planning_contacts(PlannerConfig(energy="paper"), "envelope").points_local,
                                  paper.points_local)


def test_energy_choice_is_validated():
    with pytest.raises(ConfigError, match="energy"):
        PlannerConfig(energy="graspit")
    with pytest.raises(ConfigError):
        VelvetEnergyConfig(distance_scale_m=0.0)


def test_velvet_energy_normals_follow_the_distance_field_at_an_edge(box):
    geometry, half = box
    # A contact diagonally off the box's x-y edge: its closest point is on the edge; the normal used is
    # the diagonal direction (the face normal would be one of the two faces).
    offset = 0.01 / math.sqrt(2)
    points = np.array([[[half[0] + offset, half[1] + offset, 0.0], [-half[0] - offset, -half[1] - offset, 0.0]]])
    normals = np.array([[[-1.0, -1.0, 0.0], [1.0, 1.0, 0.0]]]) / math.sqrt(2)
    config = VelvetEnergyConfig()
    e = velvet_energy(points, normals, geometry.closest_points_and_normals, np.array([[0, 1]]), config=config)
    # Distances 1 cm, aligned; the pair's axis is the diagonal, along the normals: no friction-cone term.
    np.testing.assert_allclose(e, [2 * 0.01 / config.distance_scale_m], atol=1e-4)


def test_gravity_lever_is_the_offset_across_the_axis_plus_the_height_above_it():
    from velvet.grasping.energy import gravity_lever

    def lever(com, p, u):
        # one opposing pair whose closest points lie at p +- u (the axis through p along u)
        p, u = np.asarray(p, float), np.asarray(u, float)
        closest = np.stack([p + u, p - u])[None]
        return float(gravity_lever(np.asarray(com, float), closest, np.array([[0, 1]]))[0])

    # exact: a horizontal axis 5 cm below the centre of mass (an inverted pendulum) -> 5 cm
    assert lever([0, 0, 0.10], [0, 0, 0.05], [0.02, 0, 0]) == pytest.approx(0.05, abs=1e-12)
    # hanging below the axis costs nothing; 3 cm beside it (across the axis) costs 3 cm
    assert lever([0, 0, 0.10], [0, 0, 0.15], [0.02, 0, 0]) == pytest.approx(0.0, abs=1e-12)
    assert lever([0, 0.03, 0.10], [0, 0, 0.15], [0.02, 0, 0]) == pytest.approx(0.03, abs=1e-12)
    # an offset along the axis and any offset about a vertical axis give no torque
    assert lever([0.04, 0, 0.10], [0, 0, 0.15], [0.02, 0, 0]) == pytest.approx(0.0, abs=1e-12)
    assert lever([0.02, 0.01, 0.10], [0, 0, 0.10], [0, 0, 0.02]) == pytest.approx(0.0, abs=1e-12)


def test_width_pairs_are_the_contacts_either_side_of_a_phalanx():
    # the envelope's contacts lie on the phalanges' centre lines: no width pairs, no line term
    assert len(width_pairs(planning_contacts(PlannerConfig(), "envelope"))) == 0
    for flavour in ("pinch",):
        contacts = planning_contacts(PlannerConfig(), flavour)
        pairs = width_pairs(contacts)
        assert len(pairs) == 2  # one per finger
        a, b = contacts.points_local[pairs[:, 0]], contacts.points_local[pairs[:, 1]]
        np.testing.assert_array_equal(contacts.finger_sign[pairs[:, 0]], contacts.finger_sign[pairs[:, 1]])
        assert np.all(contacts.finger_sign[pairs[:, 0]] != 0)  # palm contacts have no width pair
        np.testing.assert_allclose(a * [1, 1, -1], b, atol=1e-12)
        assert np.all(a[:, 2] > 0)


def test_line_term_costs_the_difference_between_a_width_pairs_distances(box):
    geometry, half = box
    config = VelvetEnergyConfig()
    # Two contacts 3.5 cm apart across a finger, facing the +x face: flush (both 5 mm off), then
    # turned so that one is 4 mm and the other 6 mm off. Each alone costs its distance and alignment
    # the same either way; the line term adds w_l * 2 mm / s for the turned pair only.
    normal = np.array([-1.0, 0.0, 0.0])
    flush = np.array([[[half[0] + 0.005, 0.0, -0.0175], [half[0] + 0.005, 0.0, 0.0175]]])
    turned = np.array([[[half[0] + 0.004, 0.0, -0.0175], [half[0] + 0.006, 0.0, 0.0175]]])
    normals = np.broadcast_to(normal, flush.shape)
    no_pairs = np.zeros((0, 2), dtype=np.int64)
    width = np.array([[1, 0]])
    e_flush = velvet_energy(flush, normals, geometry.closest_points_and_normals, no_pairs, config=config,
                            width_pairs=width)
    e_turned = velvet_energy(turned, normals, geometry.closest_points_and_normals, no_pairs, config=config,
                             width_pairs=width)
    e_turned_alone = velvet_energy(turned, normals, geometry.closest_points_and_normals, no_pairs, config=config)
    np.testing.assert_allclose(e_flush, [2 * 0.005 / config.distance_scale_m], atol=1e-5)
    np.testing.assert_allclose(e_turned - e_turned_alone, [config.line_weight * 0.002 / config.distance_scale_m],
                               atol=1e-5)
    np.testing.assert_allclose(e_turned_alone, e_flush, atol=1e-5)  # the sum of distances cannot tell them apart
