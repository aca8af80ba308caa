"""Exact CPU rendering shared by every stage: synthetic data, recognition, evaluation and the simulated camera.

Python API::

    from velvet.render import mesh_depth, render, build_scene, Surface, Texture, RenderConfig
    mesh_depth(mesh, camera, T_camera_object) -> (depth_m (H, W) float64, face (H, W) int64)
    render(scene, camera, T_world_camera, config=RenderConfig()) -> RenderedFrame
"""

from __future__ import annotations

import numpy as np

from .. import geometry
from ..camera import PinholeCamera
from ..mesh import Mesh
from .raster import GeometryBuffers, TextureAtlas, rasterize
from .scene import RenderConfig, RenderedFrame, Scene, Surface, Texture, build_scene, render, render_labels

__all__ = ["mesh_depth", "render", "render_labels", "build_scene", "rasterize", "Scene", "Surface", "Texture",
           "TextureAtlas", "GeometryBuffers", "RenderConfig", "RenderedFrame"]


def mesh_depth(mesh: Mesh, camera: PinholeCamera, T_camera_object: np.ndarray, *,
               near_m: float = RenderConfig.near_m) -> tuple[np.ndarray, np.ndarray]:
    """Render one untextured mesh: exact depth and the face hit at every pixel centre.

    Args:
        mesh: the model in its object frame, metres.
        camera: OpenCV pinhole intrinsics (no distortion applied).
        T_camera_object: (4, 4) the object frame in the camera frame.
        near_m: surfaces closer than this are not drawn, metres.

    Returns:
        depth_m: (H, W) float64 z of the nearest surface at each pixel centre, 0 where nothing is hit.
        face: (H, W) int64 index into ``mesh.faces`` of the surface hit, -1 where nothing is hit.
    """
    T = np.asarray(T_camera_object, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_camera_object must be a (4, 4) transform, got shape {T.shape}")
    vertices_camera = geometry.transform_points(T, np.asarray(mesh.vertices, dtype=np.float64))
    triangles_camera = np.ascontiguousarray(vertices_camera[np.asarray(mesh.faces)])
    buffers = rasterize(triangles_camera, fx=camera.fx, fy=camera.fy, cx=camera.cx, cy=camera.cy,
                        width=camera.width, height=camera.height, near_m=near_m)
    face = np.asarray(buffers.face, dtype=np.int64)
    return np.where(face >= 0, buffers.depth, 0.0), face
