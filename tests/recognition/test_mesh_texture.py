"""--from-mesh: a textured OBJ is rendered with its own texture (as the object it was exported from looks)."""

from __future__ import annotations

import numpy as np
import trimesh
from PIL import Image

from velvet.datasets.synth.objects import make_object
from velvet.recognition.training import load_textured_mesh
from velvet.render.scene import Surface, build_scene, render

from .conftest import CAMERA, camera_pose

#: Mean colour difference (8-bit levels) between renders of the original and the re-loaded textured mesh:
#: only texel rounding and PNG round trip differ, so a few levels; a generated texture differs by ~60.
COLOR_TOLERANCE = 6.0


def test_textured_obj_keeps_its_texture_and_frame(tmp_path):
    mesh, texture = make_object("box_flat")
    h, w = texture.image.shape[:2]
    corners = mesh.vertices[mesh.faces].reshape(-1, 3)  # unwelded: trimesh keeps one uv per vertex
    uv = texture.face_uv.reshape(-1, 2)
    uv = np.stack([(uv[:, 0] + 0.5) / w, 1.0 - (uv[:, 1] + 0.5) / h], axis=1)
    visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(texture.image))
    exported = trimesh.Trimesh(corners, np.arange(len(corners)).reshape(-1, 3), visual=visual, process=False)
    path = tmp_path / "box.obj"
    exported.export(path)
    loaded, loaded_texture, used_file_texture = load_textured_mesh(path)
    assert used_file_texture
    np.testing.assert_allclose(loaded.bounds(), mesh.bounds(), atol=1e-6)
    T_world_camera = camera_pose(np.zeros(3), distance_m=0.5, elevation_deg=40.0, azimuth_deg=30.0)
    camera = CAMERA.scaled(320, 240)  # small renders keep the test fast
    original = render(build_scene([Surface(mesh.vertices, mesh.faces, texture)], [np.eye(4)]), camera, T_world_camera)
    again = render(build_scene([Surface(loaded.vertices, loaded.faces, loaded_texture)], [np.eye(4)]), camera,
                   T_world_camera)
    both = (original.depth_m > 0) & (again.depth_m > 0)
    assert both.mean() > 0.05
    assert np.abs(original.color[both] - again.color[both]).mean() < COLOR_TOLERANCE
