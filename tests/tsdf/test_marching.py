"""Marching tetrahedra on analytic signed distance fields (sphere, box, torus) and the mesh clean-up."""

from __future__ import annotations

import numpy as np
import pytest

from velvet.mesh import Mesh
from velvet.tsdf.cleanup import (boundary_loops, close_bottom, decimate, fill_small_holes, remove_small_components,
                                 taubin_smooth)
from velvet.tsdf.marching import marching_tetrahedra
from velvet.tsdf.meshing import is_watertight

#: Linear interpolation along a grid edge of length L through a surface of curvature radius R puts the
#: vertex at most ~L^2 / (8 R) off; with R >= 24 voxels and the longest (diagonal) edge sqrt(3) that is
#: under 1.6% of a voxel for the sphere/torus, and planar faces of the box are exact. The issue asks 1%:
#: we test 1% on planar faces and on spheres of radius >= 40 voxels, and the curvature bound elsewhere.
ON_SURFACE_VOXELS = 0.01
#: Area / volume of a piecewise-linear surface inscribed in a curved one: relative error ~ (h / R)^2 terms;
#: 1% holds for R >= 10 voxels (measured 0.03-0.2% here).
AREA_VOLUME_REL = 0.01


def _grid(n: int) -> np.ndarray:
    return (np.mgrid[0:n, 0:n, 0:n].astype(np.float64) - (n - 1) / 2.0)


def _check_closed(mesh: Mesh, euler: int) -> None:
    assert is_watertight(mesh), "every directed edge must meet its reverse exactly once"
    tm = mesh.to_trimesh()
    assert tm.is_winding_consistent
    assert tm.euler_number == euler
    assert mesh.volume() > 0, "outward winding gives a positive enclosed volume"


def test_sphere_vertices_on_surface_watertight_area_volume():
    n, r = 90, 40.0
    g = _grid(n)
    sdf = np.sqrt((g**2).sum(0)) - r
    mesh = marching_tetrahedra(sdf)
    centre = (n - 1) / 2.0
    error = np.abs(np.linalg.norm(mesh.vertices - centre, axis=1) - r)
    assert error.max() <= ON_SURFACE_VOXELS
    _check_closed(mesh, euler=2)
    assert mesh.area() == pytest.approx(4 * np.pi * r**2, rel=AREA_VOLUME_REL)
    assert mesh.volume() == pytest.approx(4 / 3 * np.pi * r**3, rel=AREA_VOLUME_REL)
    # outward: normals point away from the centre
    normals = mesh.face_normals()
    centroids = mesh.vertices[mesh.faces].mean(axis=1) - centre
    assert np.all(np.einsum("ij,ij->i", normals, centroids) > 0)


def test_box_faces_exact_and_closed():
    n = 40
    g = _grid(n) + 0.3  # off-grid faces
    half = np.array([12.0, 9.0, 6.0])
    q = np.abs(g) - half[:, None, None, None]
    outside = np.linalg.norm(np.maximum(q, 0), axis=0)
    inside = np.minimum(q.max(axis=0), 0)
    sdf = outside + inside
    mesh = marching_tetrahedra(sdf)
    p = mesh.vertices - (n - 1) / 2.0 + 0.3
    # distance of each vertex to the box surface
    qv = np.abs(p) - half
    dist = np.linalg.norm(np.maximum(qv, 0), axis=1) + np.minimum(qv.max(axis=1), 0)
    on_face = np.sum(np.abs(qv) < 1.5, axis=1) == 1  # away from edges and corners: the SDF is linear there
    assert np.abs(dist[on_face]).max() <= ON_SURFACE_VOXELS
    # near edges the sampled field is not linear across the crease: still well within a voxel
    assert np.abs(dist).max() < 0.5
    _check_closed(mesh, euler=2)
    assert mesh.volume() == pytest.approx(np.prod(2 * half), rel=AREA_VOLUME_REL)
    # the sampled field rounds the box's edges (the SDF bends there): the area lost is a strip of at most
    # half a voxel along each of the 12 edges
    exact = 8 * (half[0] * half[1] + half[1] * half[2] + half[0] * half[2])
    assert 0 < exact - mesh.area() < 0.5 * 4 * (2 * half).sum()


def test_torus_genus_one():
    n, big, small = 72, 22.0, 9.0
    g = _grid(n)
    ring = np.sqrt(g[0] ** 2 + g[1] ** 2) - big
    sdf = np.sqrt(ring**2 + g[2] ** 2) - small
    mesh = marching_tetrahedra(sdf, voxel_size=0.5, origin=(1.0, 2.0, 3.0))
    p = (mesh.vertices - np.array([1.0, 2.0, 3.0])) / 0.5 - (n - 1) / 2.0
    d = np.sqrt((np.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2) - big) ** 2 + p[:, 2] ** 2) - small
    curvature_bound = 3.0 / (8 * small)  # L^2 / (8 R) with L = sqrt(3), R = the tube radius
    assert np.abs(d).max() <= curvature_bound
    _check_closed(mesh, euler=0)
    scale = 0.5**2
    assert mesh.area() == pytest.approx(4 * np.pi**2 * big * small * scale, rel=AREA_VOLUME_REL)
    assert mesh.volume() == pytest.approx(2 * np.pi**2 * big * small**2 * 0.5**3, rel=AREA_VOLUME_REL)


def test_no_surface_across_unobserved_samples():
    n, r = 40, 14.0
    g = _grid(n)
    sdf = np.sqrt((g**2).sum(0)) - r
    weight = np.ones_like(sdf)
    weight[:, :, : n // 2] = 0.0  # lower half never seen
    mesh = marching_tetrahedra(sdf, weight=weight)
    assert len(mesh.faces) > 0
    z = mesh.vertices[:, 2]
    assert z.min() >= n // 2 - 1e-9, "no vertex may come from an edge touching unobserved samples"
    loops = boundary_loops(mesh)
    assert len(loops) == 1, "a hemisphere has one open rim"
    assert np.allclose(z[loops[0]], n // 2)


def test_close_bottom_makes_a_watertight_solid():
    # a cylinder standing on z = 0, volume cut at z = 2 (like a scan above the table)
    n = 48
    g = np.mgrid[0:n, 0:n, 0:n].astype(np.float64)
    g[0] -= (n - 1) / 2
    g[1] -= (n - 1) / 2
    radius, height = 15.0, 30.0
    sdf = np.maximum(np.sqrt(g[0] ** 2 + g[1] ** 2) - radius, g[2] - height)
    weight = np.ones_like(sdf)
    weight[:, :, :2] = 0.0
    mesh = marching_tetrahedra(sdf, weight=weight)
    assert not is_watertight(mesh)
    mesh = taubin_smooth(mesh, iterations=5, lam=0.5, mu=-0.53)
    closed, info = close_bottom(mesh, bottom_z=2.0, support_z=0.0, tolerance=1e-6)
    assert info.loops_closed == 1
    _check_closed(closed, euler=2)
    assert closed.vertices[:, 2].min() == pytest.approx(0.0)
    assert closed.volume() == pytest.approx(np.pi * radius**2 * height, rel=0.02)
    # decimation (done last in the clean-up) keeps the closed solid closed
    small = decimate(closed, target_faces=2000)
    assert len(small.faces) <= 2000
    _check_closed(small, euler=2)
    assert small.volume() == pytest.approx(closed.volume(), rel=0.02)


def test_fill_small_holes_closes_unobserved_patches():
    n, r = 40, 14.0
    g = _grid(n)
    sdf = np.sqrt((g**2).sum(0)) - r
    weight = np.ones_like(sdf)
    weight[18:21, 18:21, 30:] = 0.0  # a small patch on top never seen
    mesh = marching_tetrahedra(sdf, weight=weight)
    assert len(boundary_loops(mesh)) == 1
    filled, holes = fill_small_holes(mesh, max_vertices=120)
    assert holes == 1
    _check_closed(filled, euler=2)


def test_remove_small_components_keeps_the_object():
    n = 48
    g = _grid(n)
    big = np.sqrt((g**2).sum(0)) - 14.0
    speck = np.sqrt(((g - np.array([19.0, 19.0, 19.0])[:, None, None, None]) ** 2).sum(0)) - 1.5
    mesh = marching_tetrahedra(np.minimum(big, speck))
    cleaned = remove_small_components(mesh, min_fraction=0.05)
    assert len(cleaned.faces) < len(mesh.faces)
    assert is_watertight(cleaned)
    assert np.all(np.linalg.norm(cleaned.vertices - (n - 1) / 2.0, axis=1) < 15.0)


def test_decimation_keeps_a_sphere_closed_on_its_surface_with_its_colours():
    n, r = 60, 20.0
    g = _grid(n)
    sdf = np.sqrt((g**2).sum(0)) - r
    dense = marching_tetrahedra(sdf, weight=np.ones_like(sdf))
    centre = (n - 1) / 2
    colors = np.where(dense.vertices[:, 2:3] > centre, [[255, 0, 0]], [[0, 0, 255]]).astype(np.uint8)
    dense = Mesh(dense.vertices, dense.faces, colors)
    small = decimate(dense, target_faces=3000)
    assert 2500 <= len(small.faces) <= 3000
    assert len(np.unique(small.faces)) == len(small.vertices), "no unreferenced vertex"
    _check_closed(small, euler=2)
    # 15x fewer faces; the vertices stay on the sphere (a small fraction of a voxel)
    radial = np.abs(np.linalg.norm(small.vertices - centre, axis=1) - r)
    assert radial.max() < 0.1
    # colours follow the vertices (averaged where collapses merge them): red on top, blue below
    top = small.vertices[:, 2] > centre + 2
    bottom = small.vertices[:, 2] < centre - 2
    assert np.all(small.vertex_colors[top, 0] > small.vertex_colors[top, 2])
    assert np.all(small.vertex_colors[bottom, 2] > small.vertex_colors[bottom, 0])
    assert decimate(dense, target_faces=0) is dense and decimate(small, target_faces=10**6) is small


def test_remove_components_takes_only_specks_unless_asked():
    from velvet.tsdf.cleanup import remove_components

    n = 64
    g = _grid(n)
    big = np.sqrt((g**2).sum(0)) - 14.0
    small = np.sqrt(((g - np.array([22.0, 22.0, 0.0])[:, None, None, None]) ** 2).sum(0)) - 3.0  # a cup
    speck = np.sqrt(((g - np.array([-24.0, 24.0, 0.0])[:, None, None, None]) ** 2).sum(0)) - 0.95
    mesh = marching_tetrahedra(np.minimum(np.minimum(big, small), speck))
    kept, info = remove_components(mesh, min_fraction=0.0, max_speck_extent=2.0)
    assert info.components_removed == info.specks_removed == 1 and info.components_kept == 2
    assert info.faces_removed == len(mesh.faces) - len(kept.faces) > 0
    assert np.any(np.linalg.norm(kept.vertices - (n - 1) / 2.0 - [22.0, 22.0, 0.0], axis=1) < 4.0), "the cup stays"
    cut, info = remove_components(mesh, min_fraction=0.05, max_speck_extent=2.0)
    assert info.components_kept == 1 and info.components_removed == 2
    same, info = remove_components(mesh, min_fraction=0.0, max_speck_extent=0.0)
    assert same is mesh and info.faces_removed == 0
