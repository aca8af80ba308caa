"""Algorithm 1 on procedural meshes and a real YCB scan: constraints, legality, determinism, flavours."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import trimesh

from velvet.errors import PlanningError
from velvet.grasping.annealing import AnnealingConfig, anneal
from velvet.grasping.gripper import FINGER_NAMES, collision_boxes, contact_set, contacts_gripper, link_frames
from velvet.grasping.objects import prepare_object
from velvet.grasping.planner import GraspProblem, PlannerConfig, plan_grasps
from velvet.mesh import Mesh

#: Small budgets keep the module near 40 s on 2 cores; the checks hold for any budget. Algorithm 1
#: with the paper's Eq. 1 (the energy checks below are Eq. 1's; velvet's energy: test_velvet_energy.py).
TEST_CONFIG = PlannerConfig(annealing=AnnealingConfig(steps=150), chains_per_round=96, energy="paper")
#: Float slack on angle / box checks (the states are exact; transforms are float64 products).
ANGLE_SLACK_RAD = 1e-9
#: Independent collision check: samples this far apart on the boxes shrunk by the tolerance.
CHECK_SPACING_M = 0.002
#: Fig. 3: the lateral axis is "roughly normal" to a principal direction when |cos| <= sin(36 deg):
#: the roll and pitch boxes (+-18 deg each) can tilt it by up to about that much.
LATERAL_NORMAL_COS = math.sin(math.radians(36))
#: ...for "most" grasps: rolls of pi/2 turn x towards the principal axis the start was normal to.
LATERAL_NORMAL_FRACTION = 0.75
YCB = "ycb-meshes/ycb/meshes/004_sugar_box_textured.obj"


def _on_table(tm) -> Mesh:
    v = np.asarray(tm.vertices, dtype=np.float64)
    v = v - [v[:, 0].mean(), v[:, 1].mean(), v[:, 2].min()]
    return Mesh(v, np.asarray(tm.faces))


@pytest.fixture(scope="module")
def box_geometry():
    tm = trimesh.creation.box(extents=(0.06, 0.08, 0.12)).subdivide_to_size(0.01)
    return prepare_object(_on_table(tm), name="box")


@pytest.fixture(scope="module")
def ycb_geometry(realdata):
    tm = trimesh.load(str(realdata / YCB), force="mesh")  # Z up (YCB google_16k frame)
    return prepare_object(_on_table(tm), name="sugar_box")


@pytest.fixture(scope="module")
def planned(box_geometry, ycb_geometry):
    """(geometry, result) for each object and flavour, planned once for the module."""
    out = {}
    for key, geometry, flavour, count, max_vertices in (
            ("box-pinch", box_geometry, "pinch", 24, None),
            ("box-envelope", box_geometry, "envelope", 12, 400),
            ("ycb-pinch", ycb_geometry, "pinch", 24, None),
            ("ycb-envelope", ycb_geometry, "envelope", 8, 200)):
        config = replace(TEST_CONFIG, max_vertices=max_vertices)
        result = plan_grasps(geometry, flavour, rng=np.random.default_rng(7), config=config, count=count,
                             name=geometry.name)
        out[key] = (geometry, result, config)
    return out


def test_planner_finds_grasps_below_e_max(planned):
    for key, (geometry, result, config) in planned.items():
        assert result.count() >= min(4, sum(result.requested.values())), key
        assert all(g.energy <= config.energy_max for g in result.grasps)
        if result.count() < sum(result.requested.values()):
            assert result.reasons and "found" in result.reasons[0]


def test_box_constraints_hold_for_every_returned_state(planned):
    for key, (geometry, result, config) in planned.items():
        half = np.array([config.distance_half_range_m, config.roll_half_range_rad, config.pitch_half_range_rad])
        g_model = config.gripper
        for g in result.grasps:
            assert np.all(np.abs(g.state[:3] - g.initial_state[:3]) <= half + ANGLE_SLACK_RAD), key
            assert g_model.alpha_min_rad <= g.alpha_rad <= g_model.alpha_max_rad
            assert g.initial_state[1] == pytest.approx(g.roll_index * 2 * math.pi / config.rolls)


def test_approach_stays_within_the_pitch_box_of_the_surface_normal(planned):
    for key, (geometry, result, config) in planned.items():
        for g in result.grasps:
            normal = geometry.vertex_normals[g.vertex_index]
            angle = math.acos(np.clip(g.approach_object @ -normal, -1, 1))
            assert angle <= config.pitch_half_range_rad + ANGLE_SLACK_RAD, key


def test_lateral_axis_is_roughly_normal_to_a_principal_direction(planned):
    """Fig. 3: measure min_i |x . e_i| over the principal directions e_i for all grasps."""
    cosines = []
    for key, (geometry, result, config) in planned.items():
        for g in result.grasps:
            cosines.append(np.abs(geometry.principal_axes @ g.lateral_object).min())
    cosines = np.array(cosines)
    fraction = float((cosines <= LATERAL_NORMAL_COS).mean())
    print(f"lateral axis vs principal directions: median min|cos| = {np.median(cosines):.3f}, "
          f"90th percentile {np.percentile(cosines, 90):.3f}, fraction <= {LATERAL_NORMAL_COS:.3f}: {fraction:.2f}")
    assert fraction >= LATERAL_NORMAL_FRACTION


def _box_face_samples(half, spacing):
    pts = []
    for axis in range(3):
        others = [i for i in range(3) if i != axis]
        a, b = np.meshgrid(*[np.arange(-half[i], half[i] + 1e-12, spacing) for i in others], indexing="ij")
        for sign in (-1, 1):
            p = np.zeros(a.shape + (3,))
            p[..., axis], p[..., others[0]], p[..., others[1]] = sign * half[axis], a, b
            pts.append(p.reshape(-1, 3))
    return np.concatenate(pts)


def test_no_returned_grasp_collides_with_the_object_or_the_table(planned):
    """Independent check: dense samples on every box (shrunk by the tolerance) outside the object
    (a fresh open3d scene's ray-parity occupancy, not the planner's distance grid), no object vertex
    inside a box, no box corner below the table."""
    import open3d as o3d

    for key, (geometry, result, config) in planned.items():
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(geometry.mesh.vertices.astype(np.float32)),
                            o3d.core.Tensor(geometry.mesh.faces.astype(np.uint32)))
        tol = config.collision_tolerance_m
        table = geometry.mesh.vertices[:, 2].min()
        for g in result.grasps:
            frames = link_frames(config.gripper, g.alpha_rad)
            for box in collision_boxes(config.gripper):
                T = g.T_object_gripper @ frames[box.link]
                half = np.array(box.half_extents) - tol
                centre = T[:3, :3] @ np.array(box.center_link) + T[:3, 3]
                local = (geometry.mesh.vertices - centre) @ T[:3, :3]
                assert not np.any(np.all(np.abs(local) < half, axis=1)), (key, box.link, "vertex inside")
                samples = _box_face_samples(half, CHECK_SPACING_M) @ T[:3, :3].T + centre
                assert samples[:, 2].min() >= table - tol - 1e-9, (key, box.link, "below the table")
                near = np.abs(local).max(axis=1).min() < 0.3  # skip far boxes quickly
                if near:
                    inside = scene.compute_occupancy(o3d.core.Tensor(samples.astype(np.float32))).numpy()
                    assert not inside.any(), (key, box.link, "surface inside the object")


def test_same_seed_gives_the_same_grasps(box_geometry):
    config = replace(TEST_CONFIG, max_vertices=64)
    runs = [plan_grasps(box_geometry, "pinch", rng=np.random.default_rng(seed), config=config, count=6,
                        name="box") for seed in (11, 11, 12)]
    a, b, c = ([g.T_object_gripper for g in r.grasps] for r in runs)
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))
    assert [g.energy for g in runs[0].grasps] == [g.energy for g in runs[1].grasps]
    assert len(a) != len(c) or not all(np.array_equal(x, y) for x, y in zip(a, c))


def _contact_distances(geometry, config, grasp, flavour):
    contacts = contact_set(config.gripper, flavour)
    p, _ = contacts_gripper(config.gripper, contacts, np.array([grasp.alpha_rad]))
    T = grasp.T_object_gripper
    points = p[0] @ T[:3, :3].T + T[:3, 3]
    return np.linalg.norm(geometry.closest_points(points) - points, axis=1)


def test_pinch_touches_with_fingertips_envelope_with_proximal_contacts(planned):
    for object_key in ("box", "ycb"):
        geometry, pinch, config = planned[f"{object_key}-pinch"]
        _, envelope, _ = planned[f"{object_key}-envelope"]
        for result, own, other in ((pinch, "pinch", "envelope"), (envelope, "envelope", "pinch")):
            closer = []
            for g in result.grasps:
                d_own = _contact_distances(geometry, config, g, own)
                d_other = _contact_distances(geometry, config, g, other)
                # E <= 20 bounds the mean distance of the flavour's own contacts (15 / 12 mm).
                assert d_own.mean() <= config.energy_max * config.distance_scale_m / len(d_own) + 1e-9
                closer.append(np.median(d_own[:4]) < np.median(d_other[:4]))
            assert np.mean(closer) >= 0.9, (object_key, own, np.mean(closer))


def test_annealing_reaches_the_known_optimum_of_a_box_pinch(box_geometry):
    """A 6 cm wide box, gripper above the top-face centre, closing across the 6 cm: the optimum over
    (d, alpha) is found by exhaustive search; annealing from the standard start must reach it."""
    config = TEST_CONFIG
    problem = GraspProblem(box_geometry, "pinch", config)
    top = box_geometry.mesh.vertices[:, 2].max()
    base = np.eye(4)
    base[:3, :3] = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # columns: x = +x, y (approach) = -z
    base[:3, 3] = [0, 0, top]
    d_values = np.linspace(0.10, 0.26, 161)
    a_values = np.linspace(0.0, math.pi / 2, 721)
    dd, aa = np.meshgrid(d_values, a_values, indexing="ij")
    states = np.stack([dd.ravel(), np.zeros(dd.size), np.zeros(dd.size), aa.ravel()], axis=1)
    problem.set_bases(np.repeat(base[None], len(states), axis=0))
    chains = np.arange(len(states))
    legal = problem.legal(states, chains)
    energies = np.where(legal, problem.energy(states, chains), np.inf)
    best = int(np.argmin(energies))
    e_star = float(energies[best])
    assert e_star < 2.0  # touching both 6 cm faces near the fingertips, almost aligned

    n_chains = 16
    x0 = np.tile([0.19, 0.0, 0.0, math.pi / 4], (n_chains, 1))
    problem.set_bases(np.repeat(base[None], n_chains, axis=0))
    lower = np.array([0.10, 0.0, 0.0, 0.0])
    upper = np.array([0.26, 0.0, 0.0, math.pi / 2])
    result = anneal(problem.energy, x0, lower=lower, upper=upper, max_jump=np.array(config.max_jump),
                    rng=np.random.default_rng(0), config=AnnealingConfig(steps=400), legal_fn=problem.legal)
    # The grid spacing (1 mm in d, 0.13 deg in alpha) bounds how far the grid optimum is from the true one:
    # 0.13 deg moves a fingertip by 0.3 mm, i.e. 4 * 0.3 / 3 = 0.4 in E.
    assert result.best_energies.min() <= e_star + 0.4
    assert np.median(result.best_energies) <= e_star + 1.0
    assert abs(result.best_states[np.argmin(result.best_energies), 3] - states[best, 3]) < math.radians(3)


# ------------------------------------------------------------------------------------------ bad input


def test_open_mesh_is_repaired_and_an_unrepairable_one_refused():
    tm = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    holed = Mesh(tm.vertices, tm.faces[1:])  # one triangle missing: not watertight
    geometry = prepare_object(holed, name="holed_box")
    assert any("hole" in r for r in geometry.repairs)
    degenerate = Mesh(np.vstack([tm.vertices, tm.vertices[:1]]),
                      np.vstack([tm.faces, [[0, 8, 1]]]))  # zero-area face on a duplicated vertex
    assert prepare_object(degenerate, name="degenerate_box").repairs
    sheet = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    sheet = Mesh(sheet.vertices, sheet.faces[:6])  # half a box: no closed surface to recover
    with pytest.raises(PlanningError, match="open_sheet"):
        prepare_object(sheet, name="open_sheet")
    with pytest.raises(PlanningError, match="not watertight"):
        prepare_object(holed, name="holed_box", config=replace(TEST_CONFIG.geometry, repair=False))


def test_an_object_too_large_for_the_opening_gives_zero_grasps_and_says_so():
    tm = trimesh.creation.box(extents=(0.4, 0.4, 0.4))
    result = plan_grasps(_on_table(tm), "mixed", rng=np.random.default_rng(0), config=TEST_CONFIG, count=10,
                         name="crate")
    assert result.count() == 0
    assert "crate" in result.reasons[0] and "opens at most" in result.reasons[0]


def test_e_max_never_met_reports_how_many_were_found(box_geometry):
    config = replace(TEST_CONFIG, energy_max=0.01, max_vertices=24)
    result = plan_grasps(box_geometry, "pinch", rng=np.random.default_rng(0), config=config, count=5, name="box")
    assert result.count() < 5
    assert f"found {result.count()} of 5" in result.reasons[0]


# ------------------------------------------------------------------ grid energy, pruning, exact checks

#: The returned energy is open3d's (float32 closest points): recomputing it gives the same value.
EXACT_ENERGY_TOLERANCE = 1e-9


@pytest.mark.parametrize("prune", [((0.1, 1.0),), ((0.25, 2.25), (0.5, 1.5), (0.75, 1.2))])
def test_pruning_never_returns_a_grasp_above_e_max_and_energies_are_exact(box_geometry, prune):
    """Aggressive (prune at 10 % of the budget anything above E_max) and default pruning with the
    grid energy: every returned grasp's stored energy is the exact (open3d) Eq. 1 energy of its
    state, at most E_max."""
    config = replace(TEST_CONFIG, prune=prune, max_vertices=120)
    result = plan_grasps(box_geometry, "pinch", rng=np.random.default_rng(3), config=config, count=10, name="box")
    assert result.count() >= 1
    problem = GraspProblem(box_geometry, "pinch", config)
    for g in result.grasps:
        assert g.energy <= config.energy_max
        # Rebuild the chain's base frame from the stored pose and state, then recompute exactly.
        from velvet.grasping.planner import _base_frames
        problem.set_bases(_base_frames(box_geometry, np.array([g.vertex_index]), config.parallel_cos))
        exact = problem.exact_energy(g.state[None], np.array([0]))[0]
        assert exact == pytest.approx(g.energy, abs=EXACT_ENERGY_TOLERANCE)
        np.testing.assert_allclose(problem.transforms(g.state[None], np.array([0]))[0], g.T_object_gripper,
                                   atol=1e-12)
    if prune == ((0.1, 1.0),):
        assert result.stats["pinch"]["pruned"] > 0  # the rule did act


def test_exact_check_finds_object_edges_between_face_samples():
    """An object edge poking 1 mm into a box between the face samples (and with no object vertex
    inside) is found by the segment test; a box edge crossing the object's surface by the ray test."""
    from velvet.grasping.planner import _box_corners, _box_edges_cross_surface, _edges_cross_box

    half = np.array([0.02, 0.01, 0.03])
    # A long edge along z crossing the box's +x face 1 mm deep: endpoints far outside the box.
    local = np.array([[half[0] - 0.001, 0.0, -0.5], [half[0] - 0.001, 0.0, 0.5], [half[0] + 0.001, 0.0, 0.0]])
    assert not np.any(np.all(np.abs(local) < half, axis=1))
    assert _edges_cross_box(local, np.array([[0, 1]]), half)
    assert not _edges_cross_box(local + [0.002, 0, 0], np.array([[0, 1]]), half)  # 1 mm outside the face
    cube = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    geometry = prepare_object(Mesh(cube.vertices, cube.faces), name="cube")
    corners = _box_corners(half)
    assert _box_edges_cross_surface(geometry, corners + [0.05, 0.0, 0.0])  # straddles the x = 0.05 face
    assert not _box_edges_cross_surface(geometry, corners + [0.2, 0.0, 0.0])  # clear of the cube
    assert not _box_edges_cross_surface(geometry, corners)  # wholly inside: no edge crosses (occupancy's case)
