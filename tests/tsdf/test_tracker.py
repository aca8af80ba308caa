"""SDF tracker: recovers a known pose perturbation against a model fused from exact depth."""

from __future__ import annotations

import numpy as np
import pytest

from velvet import geometry
from velvet.tsdf import TSDFConfig, allocate_volume, integrate
from velvet.tsdf.config import TrackerConfig
from velvet.tsdf.tracker import refine_pose

from tsdf_scenes import orbit_poses, render_depth, small_camera

SPHERE = ((-0.03, 0.02, 0.04), 0.035)
BOX = ((0.01, -0.06, 0.0), (0.07, 0.0, 0.06))
#: The perturbation of the issue: 5 mm and 2 degrees.
PERTURB_TRANSLATION_M = 0.005
PERTURB_ROTATION_RAD = np.deg2rad(2.0)
#: After refinement the view's points on the model must sit this close to where the true pose puts them
#: (mean displacement): a tenth of the 5 mm perturbation and a sixth of the 3 mm voxel. The camera centre
#: itself is less constrained (a 0.1 degree turn about the object moves it ~0.8 mm at 0.45 m): it must lie
#: within a quarter of the perturbation.
RECOVERED_SURFACE_M = 0.0005
RECOVERED_TRANSLATION_M = 0.25 * PERTURB_TRANSLATION_M
RECOVERED_ROTATION_RAD = 0.25 * PERTURB_ROTATION_RAD


def _surface_displacement(camera, depth, T_a, T_b):
    points = camera.backproject_depth(depth)[0]
    points = points[np.linalg.norm(points, axis=1) < 0.6]  # the object and the table near it
    return float(np.linalg.norm(geometry.transform_points(T_a, points) - geometry.transform_points(T_b, points),
                                axis=1).mean())


def _scene_depth(camera, T):
    return render_depth(camera, T, spheres=[SPHERE], boxes=[BOX], plane_z=0.0)


@pytest.fixture(scope="module")
def model():
    camera = small_camera(320, 240)
    poses = orbit_poses([0.0, 0.0, 0.03], radius=0.45, elevations_deg=[35, 65], count=6)
    config = TSDFConfig(voxel_size_m=0.003, truncation_m=0.012, truncation_neg_m=0.006, integrate_color=False)
    volume = allocate_volume([-0.1, -0.1, -0.02], [0.1, 0.1, 0.1], config=config)  # table included
    for T in poses:
        integrate(volume, _scene_depth(camera, T), camera, T, config=config)
    return camera, volume


def _perturb(T, rng):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    delta = geometry.from_rotvec(PERTURB_ROTATION_RAD * axis, PERTURB_TRANSLATION_M * direction)
    return T @ delta  # perturb in the camera frame


@pytest.mark.parametrize("seed", [0, 1])
def test_recovers_a_known_perturbation(model, seed):
    camera, volume = model
    rng = np.random.default_rng(seed)
    T_true = orbit_poses([0.0, 0.0, 0.03], radius=0.45, elevations_deg=[50], count=1, phase_deg=20 + 40 * seed)[0]
    depth = _scene_depth(camera, T_true)
    T_start = _perturb(T_true, rng)
    result = refine_pose(volume, depth, camera, T_start, config=TrackerConfig())
    assert result.accepted, result.reason
    assert result.cost_after < result.cost_before
    assert _surface_displacement(camera, depth, T_start, T_true) > 0.004  # the perturbation is real
    assert _surface_displacement(camera, depth, result.T_world_camera, T_true) < RECOVERED_SURFACE_M
    assert geometry.translation_distance(result.T_world_camera, T_true) < RECOVERED_TRANSLATION_M
    assert geometry.rotation_distance(result.T_world_camera, T_true) < RECOVERED_ROTATION_RAD
    assert result.flagged == (result.translation_m > 0.005 or result.rotation_rad > np.deg2rad(2.0))


def test_never_makes_a_good_pose_worse(model):
    camera, volume = model
    T_true = orbit_poses([0.0, 0.0, 0.03], radius=0.45, elevations_deg=[50], count=1, phase_deg=100)[0]
    depth = _scene_depth(camera, T_true)
    result = refine_pose(volume, depth, camera, T_true)
    assert _surface_displacement(camera, depth, result.T_world_camera, T_true) < RECOVERED_SURFACE_M
    assert geometry.translation_distance(result.T_world_camera, T_true) < RECOVERED_TRANSLATION_M
    assert geometry.rotation_distance(result.T_world_camera, T_true) < RECOVERED_ROTATION_RAD
    if result.accepted:
        assert result.cost_after < result.cost_before


def test_a_view_that_misses_the_model_is_left_alone(model):
    camera, volume = model
    T_away = geometry.look_at([2.0, 2.0, 0.5], [3.0, 3.0, 0.0])
    depth = np.full(camera.shape, 1.0, dtype=np.float32)
    result = refine_pose(volume, depth, camera, T_away)
    assert not result.accepted
    assert np.array_equal(result.T_world_camera, T_away)
    assert "points" in result.reason


def test_an_aligned_view_is_skipped_after_one_coarse_step(model):
    camera, volume = model
    T_true = orbit_poses([0.0, 0.0, 0.03], radius=0.45, elevations_deg=[50], count=1, phase_deg=160)[0]
    result = refine_pose(volume, _scene_depth(camera, T_true), camera, T_true)
    assert not result.accepted and result.iterations == 0
    assert "already aligned" in result.reason
    assert np.array_equal(result.T_world_camera, T_true)


def test_an_unobservable_error_is_left_alone():
    # a sphere on a plane: turning the camera about the vertical through the sphere's centre changes
    # nothing the depth can see, so no candidate may win on the held-out pixels by moving it anywhere
    camera = small_camera(320, 240)
    centre, radius = (0.0, 0.0, 0.04), 0.04
    poses = orbit_poses([0.0, 0.0, 0.04], radius=0.45, elevations_deg=[35, 65], count=6)
    config = TSDFConfig(voxel_size_m=0.003, truncation_m=0.012, truncation_neg_m=0.006, integrate_color=False)
    volume = allocate_volume([-0.1, -0.1, -0.02], [0.1, 0.1, 0.1], config=config)
    for T in poses:
        integrate(volume, render_depth(camera, T, spheres=[(centre, radius)], plane_z=0.0), camera, T, config=config)
    T_true = orbit_poses([0.0, 0.0, 0.04], radius=0.45, elevations_deg=[50], count=1, phase_deg=30)[0]
    depth = render_depth(camera, T_true, spheres=[(centre, radius)], plane_z=0.0)
    turn = geometry.make_transform(geometry.rotvec_to_matrix(np.array([0.0, 0.0, np.deg2rad(2.0)])))
    T_start = turn @ T_true  # the same image from a camera turned about the world z axis through the sphere
    result = refine_pose(volume, depth, camera, T_start)
    if result.accepted:
        assert result.cost_after < result.cost_before
    moved_surface = _surface_displacement(camera, depth, result.T_world_camera, T_start)
    assert moved_surface < RECOVERED_SURFACE_M, "nothing the depth constrains may move"
