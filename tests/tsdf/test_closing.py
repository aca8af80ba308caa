"""Closing the unseen bottom never leaves the inside hollow: a tall box whose top no view sees."""

from __future__ import annotations

import numpy as np

from velvet.tsdf import TSDFConfig, allocate_volume, integrate
from velvet.tsdf.cleanup import boundary_loops
from velvet.tsdf.config import MeshConfig
from velvet.tsdf.meshing import extract_mesh, fill_cavities, visibility

from tsdf_scenes import orbit_poses, render_depth, small_camera

#: A 6 x 6 cm box, 50 cm tall: from 35 cm at 25-55 degrees elevation no view sees its top.
BOX = ((-0.03, -0.03, 0.0), (0.03, 0.03, 0.5))
#: The volume stops at 20 cm (as the box finder stops at the highest point it saw, plus padding).
VOLUME = ((-0.06, -0.06, 0.003), (0.06, 0.06, 0.2))
#: Vertices more than this inside the box (below the volume's top cap) are an interior surface: the
#: ideal depth puts the observed walls within a fraction of a 3 mm voxel, Taubin smoothing rounds edges.
INTERIOR_M = 0.004


def _fused():
    camera = small_camera(320, 240)
    poses = orbit_poses([0.0, 0.0, 0.06], radius=0.35, elevations_deg=[25, 55], count=8)
    config = TSDFConfig(voxel_size_m=0.003, truncation_m=0.012, truncation_neg_m=0.006, integrate_color=False)
    volume = allocate_volume(*VOLUME, config=config)
    depths = [render_depth(camera, T, boxes=[BOX], plane_z=0.0) for T in poses]
    for depth, T in zip(depths, poses):
        integrate(volume, depth, camera, T, config=config)
    return volume, depths, poses, camera


def _genus(mesh) -> float:
    """Genus of a (possibly open) mesh: chi = 2 (components - genus) - boundary loops."""
    tm = mesh.to_trimesh()
    components = len(tm.split(only_watertight=False))
    return (2 * components - tm.euler_number - len(boundary_loops(mesh))) / 2


def _interior_vertices(mesh, volume) -> int:
    v = mesh.vertices
    lo, hi = np.array(BOX[0]), np.array(BOX[1])
    depth_inside = np.min(np.concatenate([v - lo, hi - v], axis=1)[:, [0, 1, 3, 4]], axis=1)
    below_cap = v[:, 2] < volume.bounds_volume[1, 2] - 2 * volume.voxel_size_m
    above_bottom = v[:, 2] > 0.02
    return int(np.count_nonzero((depth_inside > INTERIOR_M) & below_cap & above_bottom))


def test_the_top_is_unseen():
    volume, depths, poses, camera = _fused()
    top = volume.weight[:, :, -3:]
    inside_xy = np.abs(volume.grid_points_volume()[:, :, 0, :2]).max(axis=2) < 0.02
    assert not top[inside_xy].any(), "no view observes the box's inside near the volume's top"


def test_carved_closing_gives_a_solid_without_interior_surfaces():
    volume, depths, poses, camera = _fused()
    flags = visibility(volume, depths, camera, poses).flags
    result = extract_mesh(volume, config=MeshConfig(target_faces=0), support_z=0.0, visibility_flags=flags)
    mesh = result.mesh
    assert result.watertight
    # closing adds no handle: the closed solid has the genus of the observed (open) surface (marching
    # tetrahedra leaves tiny handles along the box's vertical edges, where the projective distances of
    # the views disagree, in both)
    observed = extract_mesh(volume, config=MeshConfig(target_faces=0, close_bottom=False, max_hole_vertices=0),
                            support_z=0.0).mesh
    assert _genus(mesh) == _genus(observed)
    assert len(mesh.to_trimesh().split(only_watertight=False)) == 1
    assert _interior_vertices(mesh, volume) == 0
    # the solid fills the box's cross-section up to the volume's top
    height = volume.bounds_volume[1, 2]
    assert mesh.volume() > 0.9 * 0.06 * 0.06 * height


def test_the_column_rule_alone_leaves_the_box_hollow():
    # what carving fixes: with nothing observed above them, the box's inner columns count as outside
    volume, *_ = _fused()
    result = extract_mesh(volume, config=MeshConfig(target_faces=0), support_z=0.0)
    assert _interior_vertices(result.mesh, volume) > 0
    assert _genus(result.mesh) > 0


def test_cavities_are_filled():
    sdf = np.full((20, 20, 20), 0.01, dtype=np.float32)
    sdf[4:16, 4:16, 4:16] = -0.006
    sdf[9:11, 9:11, 9:11] = 0.01  # a pocket inside
    filled, count = fill_cavities(sdf, inside_m=0.006)
    assert count == 8 and np.all(filled[4:16, 4:16, 4:16] < 0)
    assert np.all(filled[0] > 0)
