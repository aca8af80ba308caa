"""The wrist camera renders the simulated poses: exact depth matches velvet.render.mesh_depth, noise on."""

from __future__ import annotations

import numpy as np

from velvet.datasets.synth.objects import make_object
from velvet.datasets.synth.sensor import SensorConfig
from velvet.execution.camera import GRIPPER_LABEL, WristCamera, WristCameraConfig
from velvet.execution.gripper_sim import add_floating_gripper
from velvet.execution.objects import add_object
from velvet.execution.world import SimWorld
from velvet.geometry import invert, look_at
from velvet.mesh import Mesh
from velvet.render import mesh_depth

#: Ideal depth is rounded to nothing here; both renderers are the same exact ray caster.
EXACT_DEPTH_TOLERANCE_M = 1e-9
#: The Xtion model's axial noise at ~0.6 m is a few mm; 1 cm bounds its median with quantisation.
NOISY_DEPTH_TOLERANCE_M = 0.01


def _scene(world):
    mesh, _ = make_object("ball")
    obj = add_object(world, mesh, name="ball")
    # the camera ~60 cm above the ball (beyond the Xtion's minimum range), looking down at it (approach = world -z)
    T = look_at(np.array([0.0, -0.05, 1.45]), np.array([0.0, 0.0, 0.77]))  # OpenCV camera frame, z forward
    T_world_gripper = T @ np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1.0]])  # y_g = z_cam
    gripper, _ = add_floating_gripper(world, T_world_gripper, 0.3)
    return obj, gripper


def test_exact_depth_of_the_object_at_its_simulated_pose():
    with SimWorld() as world:
        obj, gripper = _scene(world)
        world.step(world.steps_for(0.2))
        camera = WristCamera(world, gripper, config=WristCameraConfig(sensor=SensorConfig(enabled=False)))
        label = camera.add_object(obj)
        frame = camera.capture(rng=np.random.default_rng(0))
        np.testing.assert_allclose(frame.T_world_camera, gripper.T_world_gripper() @ camera.config.camera_pose())
        expected, face = mesh_depth(obj.mesh, camera.camera, invert(frame.T_world_camera) @ obj.pose())
        gripper.reset(1.5)  # nearly closed: the fingers reach into the view
        closed = camera.capture(rng=np.random.default_rng(0))
    ball = frame.label == label
    assert ball.sum() > 2000  # the ball fills a good part of the view
    np.testing.assert_allclose(frame.depth_m[ball], expected[ball], atol=EXACT_DEPTH_TOLERANCE_M)
    assert np.all(face[ball] >= 0)
    assert not (frame.label == GRIPPER_LABEL).any()  # opened fingers are outside the field of view
    assert (closed.label == GRIPPER_LABEL).sum() > 1000  # closed fingers occlude part of the view


def test_the_sensor_model_adds_noise_and_dropouts_and_is_seeded():
    with SimWorld() as world:
        obj, gripper = _scene(world)
        camera = WristCamera(world, gripper)
        label = camera.add_object(obj)
        ideal = WristCamera(world, gripper, config=WristCameraConfig(sensor=SensorConfig(enabled=False)))
        ideal.add_object(obj)
        exact = ideal.capture(rng=np.random.default_rng(0)).depth_m
        a = camera.capture(rng=np.random.default_rng(5))
        b = camera.capture(rng=np.random.default_rng(5))
    np.testing.assert_array_equal(a.depth_m, b.depth_m)
    np.testing.assert_array_equal(a.color, b.color)
    ball = (a.label == label) & (a.depth_m > 0)
    assert ball.sum() > 1000
    error = np.abs(a.depth_m[ball] - exact[ball])
    assert np.median(error) < NOISY_DEPTH_TOLERANCE_M and error.max() > 0  # noisy, not wrong
    assert ((a.label == label) & (a.depth_m == 0)).any()  # dropouts at grazing angles / edges
    assert a.color.dtype == np.uint8 and a.color.shape == (480, 640, 3)


def test_vertex_colours_are_rendered_on_their_own_faces_and_a_camera_mesh_replaces_the_simulated_one():
    # the simulated box collides with its own mesh; the camera renders an unshared copy whose faces each
    # have one random colour (vertex colours, as a scan stores them)
    mesh, _ = make_object("box_flat")
    rng = np.random.default_rng(3)
    corners = mesh.vertices[mesh.faces].reshape(-1, 3)
    face_colors = rng.integers(30, 255, (len(mesh.faces), 3))
    # vertices in random order, as in a scan's mesh: a face's three vertex indices lie far apart
    order = rng.permutation(len(corners))
    faces = np.argsort(order).reshape(-1, 3)
    camera_mesh = Mesh(corners[order], faces, np.repeat(face_colors, 3, axis=0)[order])
    with SimWorld() as world:
        obj = add_object(world, mesh, name="box")
        T = look_at(np.array([0.1, -0.25, 1.3]), np.array([0.0, 0.0, 0.72]))
        T_world_gripper = T @ np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1.0]])
        gripper, _ = add_floating_gripper(world, T_world_gripper, 0.3)
        camera = WristCamera(world, gripper, config=WristCameraConfig(sensor=SensorConfig(enabled=False)))
        camera.add_object(obj, mesh=camera_mesh)
        frame = camera.capture(rng=np.random.default_rng(0))
        _, face = mesh_depth(camera_mesh, camera.camera, invert(frame.T_world_camera) @ obj.pose())
    # pixels well inside one face (all 8 neighbours on it): their chromaticity is that face's colour
    inner = (face >= 0) & (frame.label == 1)
    for dv, du in [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]:
        inner[1:-1, 1:-1] &= face[1 + dv:face.shape[0] - 1 + dv, 1 + du:face.shape[1] - 1 + du] == face[1:-1, 1:-1]
    inner[[0, -1], :] = inner[:, [0, -1]] = False
    seen = np.unique(face[inner])
    assert len(seen) >= 4  # the top and two sides, two triangles each
    rendered = frame.color[inner].astype(float)
    expected = face_colors[face[inner]].astype(float)
    chroma = rendered / rendered.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(chroma, expected / expected.sum(axis=1, keepdims=True), atol=0.02)


def test_scan_view_texture_takes_each_face_from_a_view_that_sees_it():
    from velvet.datasets.synth.generate import xtion_camera
    from velvet.execution.camera import scan_view_texture

    camera = xtion_camera()
    # a 10 cm square facing +z, and below it a triangle facing -z (no view looks at it)
    vertices = np.array([[-0.05, -0.05, 0], [0.05, -0.05, 0], [0.05, 0.05, 0], [-0.05, 0.05, 0],
                         [-0.05, -0.05, -0.02], [0.05, -0.05, -0.02], [0.05, 0.05, -0.02]], dtype=float)
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 6, 5]])
    mesh = Mesh(vertices, faces, np.full((7, 3), 77))
    T_object_camera = np.array([[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 0.6], [0, 0, 0, 1.0]])  # 0.6 m above
    u, v = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    gradient = np.stack([u % 256, v % 256, np.full_like(u, 9)], axis=-1).astype(np.uint8)
    seen = (gradient, np.full((camera.height, camera.width), 0.6), camera, T_object_camera)
    # the same pose, but something stood 30 cm in front of the square: that view must not texture it
    blocked = (np.full_like(gradient, 255), np.full((camera.height, camera.width), 0.3), camera, T_object_camera)
    texture, covered = scan_view_texture(mesh, [blocked, seen])
    assert abs(covered - 2 / 3) < 1e-12
    # the square's corners sample the gradient where they project
    for f in (0, 1):
        for corner, vertex in zip(texture.face_uv[f], faces[f]):
            s, r = corner
            p = vertices[vertex] - T_object_camera[:3, 3]
            p = p @ T_object_camera[:3, :3]
            assert abs(s - (camera.fx * p[0] / p[2] + camera.cx)) < 1e-9
            assert abs(r - (camera.fy * p[1] / p[2] + camera.cy)) < 1e-9  # the only view used is first in the atlas
            row, column = int(round(r)), int(round(s))
            np.testing.assert_array_equal(texture.image[row, column], gradient[row, column])
    # the unseen face keeps its vertex colour
    s, r = texture.face_uv[2, 0]
    np.testing.assert_array_equal(texture.image[int(r), int(s)], [77, 77, 77])
