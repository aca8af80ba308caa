"""velvet.render: one mesh rendered at a known pose gives exact analytic depth."""

import numpy as np

from velvet.camera import PinholeCamera
from velvet.mesh import Mesh
from velvet.render import mesh_depth

#: The rasteriser intersects rays with triangles in float64: depth is exact to rounding.
DEPTH_TOLERANCE_M = 1e-9


def _square(half: float) -> Mesh:
    vertices = np.array([[-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0], [-half, half, 0.0]])
    return Mesh(vertices=vertices, faces=np.array([[0, 1, 2], [0, 2, 3]]))


def test_plane_facing_the_camera_has_its_distance_and_footprint():
    camera = PinholeCamera(width=64, height=48, fx=50.0, fy=50.0, cx=31.5, cy=23.5)
    T_camera_object = np.eye(4)
    T_camera_object[2, 3] = 0.5
    depth, face = mesh_depth(_square(0.1), camera, T_camera_object)
    hit = face >= 0
    assert np.all(np.abs(depth[hit] - 0.5) < DEPTH_TOLERANCE_M)
    assert np.all(depth[~hit] == 0)
    # the square spans |x|, |y| <= 0.1 m at 0.5 m: pixel centres with |u - cx| < 10 px, |v - cy| < 10 px
    u, v = np.meshgrid(np.arange(64), np.arange(48))
    inside = (np.abs(u - camera.cx) < 10) & (np.abs(v - camera.cy) < 10)
    assert np.array_equal(hit, inside)


def test_plane_behind_the_camera_is_not_drawn():
    camera = PinholeCamera(width=32, height=24, fx=30.0, fy=30.0, cx=15.5, cy=11.5)
    T_camera_object = np.eye(4)
    T_camera_object[2, 3] = -0.5
    depth, face = mesh_depth(_square(0.1), camera, T_camera_object)
    assert np.all(face == -1) and np.all(depth == 0)
