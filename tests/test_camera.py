"""PinholeCamera: projection round trips, depth back-projection, scaling to another resolution."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from velvet.camera import PinholeCamera, RGBDFrame

#: float64 round-off of a divide and a multiply on pixel coordinates of a few hundred.
ATOL_PX = 1e-9
FAST = settings(max_examples=40, deadline=None, derandomize=True)  # the same examples every run

CAMERA = PinholeCamera(640, 480, 525.0, 520.0, 319.5, 239.5)

pixels = st.tuples(st.floats(-50, 700, allow_nan=False), st.floats(-50, 530, allow_nan=False))
depths = st.floats(0.05, 20.0, allow_nan=False)


@FAST
@given(st.lists(st.tuples(pixels, depths), min_size=1, max_size=20))
def test_backproject_then_project_returns_the_pixels(samples):
    uv = np.array([s[0] for s in samples])
    z = np.array([s[1] for s in samples])
    points_camera = CAMERA.backproject(uv, z)
    np.testing.assert_allclose(points_camera[:, 2], z, atol=0)
    uv_back, z_back = CAMERA.project(points_camera)
    np.testing.assert_allclose(uv_back, uv, atol=ATOL_PX * 1e3)
    np.testing.assert_allclose(z_back, z, atol=0)


def test_project_analytic_and_behind_the_camera():
    uv, z = CAMERA.project(np.array([[0.0, 0.0, 2.0], [1.0, -0.5, 2.0], [0.1, 0.1, -1.0], [0.1, 0.1, 0.0]]))
    np.testing.assert_allclose(uv[0], [319.5, 239.5])
    np.testing.assert_allclose(uv[1], [319.5 + 525.0 * 0.5, 239.5 - 520.0 * 0.25])
    assert np.isnan(uv[2:]).all()
    np.testing.assert_allclose(z, [2.0, 2.0, -1.0, 0.0])


def test_backproject_depth_of_a_fronto_parallel_plane():
    camera = PinholeCamera(8, 6, 10.0, 10.0, 3.5, 2.5)
    depth = np.full(camera.shape, 1.5, dtype=np.float32)
    depth[0, 0] = 0.0
    depth[1, 1] = np.nan
    depth[2, 2] = -1.0
    points, vu = camera.backproject_depth(depth)
    assert len(points) == 8 * 6 - 3
    np.testing.assert_allclose(points[:, 2], 1.5)
    uv, _ = camera.project(points)
    np.testing.assert_allclose(uv, vu[:, ::-1], atol=1e-9)
    strided, vu_strided = camera.backproject_depth(depth, stride=2)
    assert set(map(tuple, vu_strided)) <= {(v, u) for v in range(0, 6, 2) for u in range(0, 8, 2)}
    assert len(strided) == 3 * 4 - 2  # (0, 0) and (2, 2) have no valid depth
    assert not any((v, u) == (2, 2) for v, u in vu_strided)
    with pytest.raises(ValueError, match="shape"):
        camera.backproject_depth(np.ones((5, 5)))


@FAST
@given(st.integers(16, 1280), st.integers(16, 960),
       st.tuples(st.floats(-2, 2, allow_nan=False), st.floats(-2, 2, allow_nan=False), st.floats(0.1, 10)))
def test_scaled_maps_pixel_centres_and_keeps_the_field_of_view(width, height, point):
    scaled = CAMERA.scaled(width, height)
    sx, sy = width / CAMERA.width, height / CAMERA.height
    uv, _ = CAMERA.project(np.array([point]))
    uv_scaled, _ = scaled.project(np.array([point]))
    # OpenCV pixel centres: u' = (u + 0.5) * s - 0.5.
    np.testing.assert_allclose(uv_scaled[0], [(uv[0, 0] + 0.5) * sx - 0.5, (uv[0, 1] + 0.5) * sy - 0.5], atol=1e-7)
    # The image border (pixel edge -0.5 and W - 0.5) maps to the new border: same field of view.
    edge = CAMERA.backproject(np.array([[CAMERA.width - 0.5, -0.5]]), np.array([1.0]))
    uv_edge, _ = scaled.project(edge)
    np.testing.assert_allclose(uv_edge[0], [width - 0.5, -0.5], atol=1e-7)
    back = scaled.scaled(CAMERA.width, CAMERA.height)
    np.testing.assert_allclose([back.fx, back.fy, back.cx, back.cy], [CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy],
                               atol=1e-9)


def test_from_K_and_to_dict_round_trip():
    camera = PinholeCamera.from_K(CAMERA.K, 640, 480, distortion=(0.1, -0.2, 0.0, 0.0, 0.3))
    np.testing.assert_allclose(camera.K, CAMERA.K)
    data = camera.to_dict()
    assert data["distortion"] == [0.1, -0.2, 0.0, 0.0, 0.3]
    assert PinholeCamera(**{k: v for k, v in data.items() if k != "distortion"}).K.tolist() == camera.K.tolist()


@pytest.mark.parametrize("kwargs", [dict(width=0), dict(fx=0.0), dict(fy=-1.0)])
def test_invalid_cameras_are_rejected(kwargs):
    values = dict(width=64, height=48, fx=50.0, fy=50.0, cx=31.5, cy=23.5) | kwargs
    with pytest.raises(ValueError):
        PinholeCamera(**values)


def test_rgbd_frame_coloured_points_pick_the_right_pixels():
    camera = PinholeCamera(4, 3, 2.0, 2.0, 1.5, 1.0)
    color = np.arange(4 * 3 * 3, dtype=np.uint8).reshape(3, 4, 3)
    depth = np.zeros((3, 4), np.float32)
    depth[2, 3] = 2.0
    frame = RGBDFrame(color, depth, camera)
    points, colors = frame.colored_points_camera()
    np.testing.assert_allclose(points, [[(3 - 1.5) / 2.0 * 2.0, (2 - 1.0) / 2.0 * 2.0, 2.0]])
    np.testing.assert_array_equal(colors, color[2:3, 3])
