"""Textured triangle scenes and their exact rendering: colour, depth, normals and labels at pixel centres.

A :class:`Scene` is the triangles of several :class:`Surface` s (each a mesh with its :class:`Texture`)
placed in one world frame; :func:`render` ray-casts it through an OpenCV pinhole camera with the exact
rasteriser of :mod:`velvet.render.raster`. Used by the synthetic recordings, recognition (verification,
training from meshes), evaluation (VSD) and the simulated wrist camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import geometry
from ..camera import PinholeCamera
from ..errors import ConfigError
from .raster import TextureAtlas, interpolate_normals, rasterize, shade

__all__ = ["Texture", "Surface", "Scene", "RenderConfig", "RenderedFrame", "build_scene", "render", "render_labels"]


@dataclass(frozen=True, eq=False)
class Texture:
    """How a mesh looks: a texture image mapped by per-corner texture coordinates.

    Attributes:
        image: (H, W, 3) uint8 RGB.
        face_uv: (F, 3, 2) float64 texel coordinates (column, row; texel centres at integers) of the
            corners of each face of the mesh it belongs to.
        corner_normals: (F, 3, 3) float64 unit shading normals at each face corner, object frame
            (smooth on curved surfaces, the face normal on flat ones).
    """

    image: np.ndarray
    face_uv: np.ndarray
    corner_normals: np.ndarray


@dataclass(frozen=True)
class RenderConfig:
    """Rendering options.

    Attributes:
        supersampling: colour samples per pixel side (anti-aliasing). 2 is as good as 3 or 4 for ArUco
            corners (median error 0.24 px either way: cv2.cornerSubPix's own bias on L-corners, measured
            the same on analytic squares) at 2.3x less time than 3. Depth is always taken at the pixel centre.
        light_world: direction towards the light in the world frame (normalised when used).
        ambient, diffuse: Lambert shading weights.
        background_rgb: colour where a ray hits nothing.
        near_m: nearest rendered distance, metres.
    """

    supersampling: int = 2
    light_world: tuple[float, float, float] = (0.3, -0.2, 1.0)
    ambient: float = 0.45
    diffuse: float = 0.55
    background_rgb: tuple[int, int, int] = (90, 95, 100)
    near_m: float = 0.05


@dataclass(frozen=True, eq=False)
class Surface:
    """A textured triangle set in its own frame.

    Attributes:
        vertices: (V, 3) float64, metres.
        faces: (F, 3) int64.
        texture: the :class:`~velvet.datasets.synth.objects.Texture` of these faces.
        label: 0 for the table/room, k >= 1 for object k of the scene.
    """

    vertices: np.ndarray
    faces: np.ndarray
    texture: Texture
    label: int = 0


@dataclass(frozen=True, eq=False)
class Scene:
    """Triangles of a scene in the world frame, ready to render.

    Attributes:
        triangles_world: (F, 3, 3) corners, metres.
        normals_world: (F, 3, 3) corner shading normals.
        face_uv: (F, 3, 2) texel coordinates; face_texture (F,) index into ``atlas``.
        face_label: (F,) int32 surface labels (0 = table/room).
        atlas: packed textures.
    """

    triangles_world: np.ndarray
    normals_world: np.ndarray
    face_uv: np.ndarray
    face_texture: np.ndarray
    face_label: np.ndarray
    atlas: TextureAtlas


@dataclass(frozen=True)
class RenderedFrame:
    """An ideal rendering.

    Attributes:
        color: (H, W, 3) float32 RGB, 0-255 scale (unclipped, before the sensor model).
        depth_m: (H, W) float64 z of the surface at each pixel centre, metres (0 = nothing hit).
        normals_camera: (H, W, 3) float32 unit shading normals, camera frame (0 where nothing hit).
        label: (H, W) int32 surface label at each pixel centre (-1 = nothing).
    """

    color: np.ndarray
    depth_m: np.ndarray
    normals_camera: np.ndarray
    label: np.ndarray


def build_scene(surfaces: list[Surface], T_world_surface: list[np.ndarray] | None = None) -> Scene:
    """Gather surfaces (each placed by its ``T_world_surface``, identity by default) into one Scene."""
    if T_world_surface is None:
        T_world_surface = [np.eye(4)] * len(surfaces)
    tris, normals, uvs, tex_ids, labels, images = [], [], [], [], [], []
    image_index: dict[int, int] = {}
    for surface, T in zip(surfaces, T_world_surface):
        vertices_world = geometry.transform_points(T, surface.vertices)
        tris.append(vertices_world[surface.faces])
        normals.append(np.einsum("ij,fkj->fki", T[:3, :3], surface.texture.corner_normals))
        uvs.append(surface.texture.face_uv)
        key = id(surface.texture.image)
        if key not in image_index:
            image_index[key] = len(images)
            images.append(surface.texture.image)
        tex_ids.append(np.full(len(surface.faces), image_index[key], np.int64))
        labels.append(np.full(len(surface.faces), surface.label, np.int32))
    return Scene(np.concatenate(tris), np.concatenate(normals), np.concatenate(uvs), np.concatenate(tex_ids),
                 np.concatenate(labels), TextureAtlas.pack(images))


def _camera_triangles(scene: Scene, T_world_camera: np.ndarray, mask: np.ndarray | None = None):
    T_camera_world = geometry.invert(T_world_camera)
    R, t = T_camera_world[:3, :3], T_camera_world[:3, 3]
    tri = scene.triangles_world if mask is None else scene.triangles_world[mask]
    return tri @ R.T + t, R


def render(scene: Scene, camera: PinholeCamera, T_world_camera: np.ndarray, *,
           config: RenderConfig = RenderConfig()) -> RenderedFrame:
    """Render colour (supersampled), exact depth, normals and labels at ``T_world_camera``.

    Depth, normals and labels come from one sample at each pixel centre; colour is the mean of
    supersampling x supersampling samples spread evenly over the pixel.
    """
    ss = int(config.supersampling)
    if ss < 1:
        raise ConfigError(f"render: supersampling must be >= 1, got {config.supersampling}")
    tri_camera, R_camera_world = _camera_triangles(scene, T_world_camera)
    geometry_buffers = rasterize(tri_camera, fx=camera.fx, fy=camera.fy, cx=camera.cx, cy=camera.cy,
                                 width=camera.width, height=camera.height, near_m=config.near_m)
    if ss == 1:
        color_buffers = geometry_buffers
    else:
        hi = camera.scaled(camera.width * ss, camera.height * ss)
        color_buffers = rasterize(tri_camera, fx=hi.fx, fy=hi.fy, cx=hi.cx, cy=hi.cy, width=hi.width,
                                  height=hi.height, near_m=config.near_m)
    normals_camera = np.einsum("ij,fkj->fki", R_camera_world, scene.normals_world)
    light = R_camera_world @ np.asarray(config.light_world, float)
    light /= np.linalg.norm(light)
    color = shade(color_buffers, supersampling=ss, face_uv=scene.face_uv, face_texture=scene.face_texture,
                  corner_normals=normals_camera, atlas=scene.atlas, light_camera=light, ambient=config.ambient,
                  diffuse=config.diffuse, background_rgb=config.background_rgb)
    face = geometry_buffers.face
    depth = np.where(face >= 0, geometry_buffers.depth, 0.0)
    label = np.where(face >= 0, scene.face_label[np.maximum(face, 0)], -1).astype(np.int32)
    normals = interpolate_normals(geometry_buffers, normals_camera)
    return RenderedFrame(color, depth, normals, label)


def render_labels(scene: Scene, camera: PinholeCamera, T_world_camera: np.ndarray, *,
                  only_label: int | None = None, near_m: float = RenderConfig.near_m) -> tuple[np.ndarray, np.ndarray]:
    """Labels (H, W) int32 (-1 = nothing) and depth (H, W) m at pixel centres, geometry only.

    With ``only_label`` only that surface is drawn (its unoccluded silhouette, as BOP's mask/ needs).
    """
    mask = None if only_label is None else scene.face_label == only_label
    tri_camera, _ = _camera_triangles(scene, T_world_camera, mask)
    buffers = rasterize(tri_camera, fx=camera.fx, fy=camera.fy, cx=camera.cx, cy=camera.cy, width=camera.width,
                        height=camera.height, near_m=near_m)
    labels = scene.face_label if mask is None else scene.face_label[mask]
    label = np.where(buffers.face >= 0, labels[np.maximum(buffers.face, 0)], -1).astype(np.int32)
    return label, np.where(buffers.face >= 0, buffers.depth, 0.0)
