"""TSDF volume: allocation limits, integration of exact synthetic depth, trilinear lookup, ray casting."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest

from velvet.errors import ConfigError, ReconstructionError
from velvet.tsdf import TSDFConfig, allocate_volume, extract_mesh, integrate, integration_pool, raycast, sample_sdf
from velvet.tsdf.config import MeshConfig

from tsdf_scenes import orbit_poses, render_depth, small_camera

#: The issue's bound for ideal frames: the fused surface within half a voxel of the object.
HALF_VOXEL = 0.5
SPHERE = ((0.0, 0.0, 0.05), 0.04)
BOX = ((0.05, -0.03, 0.0), (0.09, 0.03, 0.05))


def _sdf_scene(points: np.ndarray) -> np.ndarray:
    centre, radius = SPHERE
    sphere = np.linalg.norm(points - np.asarray(centre), axis=1) - radius
    lo, hi = (np.asarray(b) for b in BOX)
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    q = np.abs(points - mid) - half
    box = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
    return np.minimum(sphere, box)


@pytest.fixture(scope="module")
def fused():
    camera = small_camera(320, 240)
    poses = orbit_poses([0.02, 0.0, 0.04], radius=0.45, elevations_deg=[25, 60], count=6)
    config = TSDFConfig(voxel_size_m=0.003, truncation_m=0.012, truncation_neg_m=0.006, integrate_color=False)
    volume = allocate_volume([-0.06, -0.06, config.support_clearance_m], [0.11, 0.06, 0.11], config=config)
    for T in poses:
        depth = render_depth(camera, T, spheres=[SPHERE], boxes=[BOX], plane_z=0.0)
        stats = integrate(volume, depth, camera, T, config=config)
        assert stats.voxels_updated > 0
        assert stats.blocks_active < stats.blocks_total
    return camera, poses, config, volume


def test_fused_surface_within_half_a_voxel(fused):
    _, _, config, volume = fused
    result = extract_mesh(volume, config=MeshConfig(taubin_iterations=0, close_bottom=False))
    d = np.abs(_sdf_scene(result.mesh.vertices))
    assert np.median(d) < 0.25 * config.voxel_size_m
    assert np.percentile(d, 99) < HALF_VOXEL * config.voxel_size_m


def test_meshing_shows_live_stage_progress_only_when_asked(fused, capsys, monkeypatch):
    volume = fused[3]
    config = MeshConfig(taubin_iterations=0, close_bottom=False)
    monkeypatch.setenv("VELVET_PROGRESS", "1")  # what a terminal gets
    extract_mesh(volume, config=config)
    shown = capsys.readouterr().err
    assert "meshing" in shown and "marching tetrahedra" in shown and "clean-up" in shown
    monkeypatch.setenv("VELVET_PROGRESS", "0")  # what a pipe or CI gets
    extract_mesh(volume, config=config)
    assert capsys.readouterr().err == ""


def test_trilinear_lookup_matches_the_scene(fused):
    _, _, config, volume = fused
    rng = np.random.default_rng(3)
    centre, radius = SPHERE
    directions = rng.normal(size=(500, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    directions[:, 2] = np.abs(directions[:, 2])  # upper half: seen by the cameras
    points = np.asarray(centre) + (radius + rng.uniform(-0.002, 0.004, size=(500, 1))) * directions
    values, gradients, valid = sample_sdf(volume, points)
    assert valid.mean() > 0.9
    truth = _sdf_scene(points)
    # projective distances stretch by 1/cos of the viewing angle away from the surface, not at it
    near = valid & (np.abs(truth) < 0.0015)
    assert np.median(np.abs(values[near] - truth[near])) < HALF_VOXEL * config.voxel_size_m
    g = gradients[valid] / np.linalg.norm(gradients[valid], axis=1, keepdims=True)
    assert np.median(np.einsum("ij,ij->i", g, directions[valid])) > 0.97  # gradient = outward normal


def test_raycast_renders_the_input_depth(fused):
    camera, poses, config, volume = fused
    T = poses[1]
    expected = render_depth(camera, T, spheres=[SPHERE], boxes=[BOX])  # object only: the table is cut away
    depth, normals = raycast(volume, camera, T)
    both = (expected > 0) & (depth > 0)
    assert both.sum() > 0.9 * (expected > 0).sum()
    assert np.median(np.abs(depth[both] - expected[both])) < HALF_VOXEL * config.voxel_size_m
    n = normals[both]
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-3)
    assert np.median(n[:, 2]) < -0.5, "normals face the camera"


def test_unobserved_volume_has_no_surface():
    volume = allocate_volume([0, 0, 0], [0.05, 0.05, 0.05], config=TSDFConfig())
    with pytest.raises(ReconstructionError, match="holds no surface"):
        extract_mesh(volume)


def test_refuses_a_volume_too_large_for_memory():
    with pytest.raises(ConfigError, match=r"GiB.*voxel size of at least"):
        allocate_volume([0, 0, 0], [2.0, 2.0, 2.0], config=TSDFConfig(voxel_size_m=0.002))


def test_threaded_integration_matches_one_thread():
    """Chunks of blocks fused concurrently write disjoint voxels: the same volume as one thread, exactly."""
    camera = small_camera(320, 240)
    poses = orbit_poses([0.02, 0.0, 0.04], radius=0.45, elevations_deg=[40], count=3)
    volumes = []
    for threads, shared_pool in ((1, False), (2, False), (2, True)):
        config = TSDFConfig(voxel_size_m=0.003, truncation_m=0.012, truncation_neg_m=0.006, integrate_color=False,
                            integration_threads=threads)
        volume = allocate_volume([-0.06, -0.06, config.support_clearance_m], [0.11, 0.06, 0.11], config=config)
        with integration_pool(config) if shared_pool else contextlib.nullcontext() as pool:
            for T in poses:
                integrate(volume, render_depth(camera, T, spheres=[SPHERE], boxes=[BOX], plane_z=0.0), camera, T,
                          config=config, pool=pool)
        volumes.append(volume)
    assert np.count_nonzero(volumes[0].weight) > 0
    for other in volumes[1:]:  # own threads per frame, and one pool lent to every frame
        np.testing.assert_array_equal(volumes[0].sdf, other.sdf)
        np.testing.assert_array_equal(volumes[0].weight, other.weight)


def test_missing_depth_as_nan_inf_or_negative_is_skipped_like_zero():
    """The kernels read raw depth (no NaN scrub per frame): NaN, +-inf and negative pixels must fuse
    exactly as 0 (no data) does, whatever fastmath assumes."""
    camera = small_camera(320, 240)
    T = orbit_poses([0.02, 0.0, 0.04], radius=0.45, elevations_deg=[40], count=1)[0]
    depth = render_depth(camera, T, spheres=[SPHERE], boxes=[BOX], plane_z=0.0).astype(np.float32)
    holes = np.zeros(depth.shape, dtype=bool)
    holes[::3, ::2] = True
    holes[100:140, 150:200] = True  # a large hole across the object as well
    marked = depth.copy()
    codes = np.array([np.nan, np.inf, -np.inf, -0.5], dtype=np.float32)
    marked[holes] = codes[np.arange(holes.sum()) % len(codes)]
    zeroed = np.where(holes, np.float32(0.0), depth)
    config = TSDFConfig(voxel_size_m=0.003, truncation_m=0.012, truncation_neg_m=0.006, integrate_color=False,
                        integration_threads=1)
    volumes = []
    for image in (zeroed, marked):
        volume = allocate_volume([-0.06, -0.06, config.support_clearance_m], [0.11, 0.06, 0.11], config=config)
        integrate(volume, image, camera, T, config=config)
        volumes.append(volume)
    assert np.count_nonzero(volumes[0].weight) > 0
    assert np.all(np.isfinite(volumes[1].sdf)) and np.all(np.isfinite(volumes[1].weight))
    np.testing.assert_array_equal(volumes[0].sdf, volumes[1].sdf)
    np.testing.assert_array_equal(volumes[0].weight, volumes[1].weight)


#: A ball resting on the table (centre at its radius above it): cameras looking down see it only down to
#: some latitude, so the underside near the contact is never observed.
BALL = ((0.0, 0.0, 0.04), 0.04)
#: The issue's accuracy goal (Chamfer mean <= 1 mm, at 2 mm voxels) scaled to the 3 mm voxels used here.
CHAMFER_GOAL_VOXELS = 0.5
#: Observable part of the ball for the Chamfer: the upper hemisphere (every camera ring sees it).
OBSERVED_ABOVE_M = 0.04


def test_closed_bottom_makes_a_ball_watertight_and_keeps_it_accurate():
    from scipy.spatial import cKDTree

    from velvet.tsdf.meshing import is_watertight

    camera = small_camera(320, 240)
    poses = orbit_poses([0.0, 0.0, 0.04], radius=0.45, elevations_deg=[25, 60], count=6)
    config = TSDFConfig(voxel_size_m=0.003, truncation_m=0.012, truncation_neg_m=0.006, integrate_color=False)
    volume = allocate_volume([-0.06, -0.06, config.support_clearance_m], [0.06, 0.06, 0.1], config=config)
    for T in poses:
        integrate(volume, render_depth(camera, T, spheres=[BALL], plane_z=0.0), camera, T, config=config)
    open_result = extract_mesh(volume, config=MeshConfig(close_bottom=False), support_z=0.0)
    assert not open_result.watertight, "the underside is unobserved: without closing the mesh is open"
    result = extract_mesh(volume, config=MeshConfig(), support_z=0.0)
    mesh = result.mesh
    assert result.watertight and is_watertight(mesh)
    assert mesh.to_trimesh().is_watertight  # manifold edges, consistent winding (an independent check)
    assert mesh.to_trimesh().euler_number == 2, "one closed surface without handles, as a ball"
    assert result.voxels_filled_inside > 0
    assert np.isclose(mesh.vertices[:, 2].min(), 0.0), "the bottom rests on the support plane"
    centre, radius = BALL
    # the closed solid holds the ball's observed part and lies inside the ball's bounding cylinder
    volume_m3 = mesh.volume()
    assert 0.5 * (4 / 3) * np.pi * radius**3 < volume_m3 < np.pi * radius**2 * 2 * radius
    # Chamfer on the observed upper hemisphere
    up = mesh.vertices[mesh.vertices[:, 2] > OBSERVED_ABOVE_M]
    accuracy = np.abs(np.linalg.norm(up - np.asarray(centre), axis=1) - radius)
    rng = np.random.default_rng(5)
    directions = rng.normal(size=(4000, 3))
    directions[:, 2] = np.abs(directions[:, 2])
    truth = np.asarray(centre) + radius * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    completeness = cKDTree(mesh.vertices).query(truth)[0]
    chamfer = 0.5 * (accuracy.mean() + completeness.mean())
    assert chamfer < CHAMFER_GOAL_VOXELS * config.voxel_size_m
