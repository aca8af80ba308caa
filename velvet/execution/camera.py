"""The eye-in-hand RGB-D camera: the project's rasteriser and synthetic Xtion sensor model on simulated poses.

:class:`WristCamera` renders what a camera fixed to the gripper sees: the table, the simulated
objects at their *simulated* poses (read from pybullet at capture time) and, optionally, the
gripper's own palm and phalanx boxes at their simulated link poses (the fingers occlude the view as
on the real robot). Images come from ``velvet.render`` (exact ray-cast depth, supersampled colour)
followed by the synthetic sensor model of ``velvet.datasets.synth.sensor`` (depth noise, dropouts,
disparity quantisation, projector shadow, colour gain/blur/noise), with the Xtion intrinsics of
``velvet.datasets.synth.generate.xtion_camera``. With ``SensorConfig(enabled=False)`` the depth is
exact.

Camera frame: OpenCV (x right, y down, z forward). Default mount (assumption, the paper's Xtion sits
on the wrist): optical axis along the gripper's approach (+y), image x along the closing axis (+x),
on the palm's face 9 cm off the fingers' plane along the gripper's +z, so the fingertips are in view.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..camera import PinholeCamera
from ..grasping.gripper import VelvetFingersModel, collision_boxes
from ..mesh import Mesh
from .gripper_sim import SimulatedGripper
from .objects import SimObject
from .world import SimWorld

if TYPE_CHECKING:  # the renderer and the sensor model load numba: imported when a camera is made
    from ..datasets.synth.sensor import SensorConfig
    from ..render import RenderConfig

__all__ = ["WristCameraConfig", "WristFrame", "WristCamera", "default_T_gripper_camera", "vertex_color_texture",
           "scan_view_texture"]

#: Surface labels: 0 the table, 1..K the objects in the order added, this for the gripper's boxes.
GRIPPER_LABEL = 1000


def default_T_gripper_camera(model: VelvetFingersModel = VelvetFingersModel(), *, offset_z_m: float = 0.09):
    """(4, 4) the default camera mount: on the palm face, ``offset_z_m`` along +z, looking along +y."""
    T = np.eye(4)
    T[:3, 0] = [1.0, 0.0, 0.0]   # image x = closing axis
    T[:3, 1] = [0.0, 0.0, -1.0]  # image y (down) = -z of the gripper
    T[:3, 2] = [0.0, 1.0, 0.0]   # optical axis = approach
    T[:3, 3] = [0.0, model.palm_face_y_m, offset_z_m]
    return T


@dataclass(frozen=True)
class WristCameraConfig:
    """The wrist camera.

    Attributes:
        T_gripper_camera: (4, 4) row-major as 16 floats: the camera in the gripper frame (default:
            :func:`default_T_gripper_camera`).
        sensor: the synthetic sensor model (None: ``SensorConfig()``; ``SensorConfig(enabled=False)``
            gives exact depth).
        render: rendering options (None: ``RenderConfig()``).
        show_gripper: render the gripper's palm and phalanges (they occlude the view).
        depth_unit_m: storage unit the depth is later rounded to (budgeted into the noise).
    """

    T_gripper_camera: tuple[float, ...] = tuple(default_T_gripper_camera().reshape(-1))
    sensor: "SensorConfig | None" = None
    render: "RenderConfig | None" = None
    show_gripper: bool = True
    depth_unit_m: float = 0.001

    def camera_pose(self) -> np.ndarray:
        return np.array(self.T_gripper_camera, dtype=np.float64).reshape(4, 4)


@dataclass(frozen=True, eq=False)
class WristFrame:
    """One capture.

    Attributes:
        color: (H, W, 3) uint8 RGB.
        depth_m: (H, W) float32 metres, 0 = no measurement.
        label: (H, W) int32 surface label at each pixel (ideal; -1 nothing, 0 table, k object k,
            GRIPPER_LABEL the gripper).
        T_world_camera: (4, 4) the camera pose at capture.
        camera: the intrinsics.
        sim_time_s: the world's simulated time at capture.
    """

    color: np.ndarray
    depth_m: np.ndarray
    label: np.ndarray
    T_world_camera: np.ndarray
    camera: PinholeCamera
    sim_time_s: float


#: Faces per row of the vertex-colour texture (one texel per face).
_FACES_PER_ROW = 1024


def vertex_color_texture(vertices: np.ndarray, faces: np.ndarray, vertex_colors: np.ndarray):
    """A velvet.render Texture that shows each face in the mean of its corners' vertex colours.

    The rasteriser samples a texture bilinearly at the corners' interpolated texture coordinates, so
    each face gets a texel of its own and all three corners sit on its centre (an exact sample). One
    texel per vertex with each corner at its vertex's texel instead (what this module did before) blends
    the texels *between* the three vertex indices across the face: colours of unrelated vertices,
    smeared over it. A 2 x 2 block per face cannot interpolate three colours exactly either (its fourth
    texel c10 + c01 - c00 leaves 0..255 at strong edges). Faces are flat-coloured: on a planner-ready
    20k-face scan they span 2-3 pixels at the look distance, on the full-resolution mesh under one.
    """
    from ..render import Texture

    vertices, faces = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    colors = np.asarray(vertex_colors, dtype=np.float64)[faces].mean(axis=1)  # (F, 3)
    n = len(faces)
    columns = max(1, min(n, _FACES_PER_ROW))
    rows = max(1, -(-n // columns))
    image = np.zeros((rows * columns, 3), np.uint8)
    image[:n] = np.clip(np.rint(colors), 0, 255).astype(np.uint8)
    k = np.arange(n)
    uv = np.repeat(np.stack([k % columns, k // columns], axis=-1).astype(np.float64)[:, None, :], 3, axis=1)
    normals = Mesh(vertices, faces).face_normals()
    return Texture(image.reshape(rows, columns, 3), uv, np.repeat(normals[:, None, :], 3, axis=1))


#: A face is textured from a recorded view only where the view's measured depth at the face centre is
#: within this of the face (else something else was in front of it there), m.
VIEW_DEPTH_TOLERANCE_M = 0.01
#: ... and where it faces the camera at least this much (cosine; flatter views stretch the texture).
VIEW_MIN_COSINE = 0.3


def scan_view_texture(mesh: Mesh, views) -> tuple[object, float]:
    """A velvet.render Texture of ``mesh`` (object frame) from the colour images it was scanned from, and
    the fraction of faces textured so.

    ``views`` are (color (H, W, 3) uint8, depth_m (H, W), PinholeCamera, T_object_camera (4, 4)) of one
    size. Each face takes the view that sees it most frontally among those where it is in the image, faces
    the camera (``VIEW_MIN_COSINE``) and is not hidden (the view's measured depth at its centre within
    ``VIEW_DEPTH_TOLERANCE_M``); its corners' texture coordinates are their projections into that view's
    image, stacked into one atlas. Faces no view saw (the bottom a scan never looks at) keep the mean of
    their vertex colours (grey without colours) in texels below the images.
    """
    from ..render import Texture

    faces = mesh.faces
    corners = mesh.vertices[faces]                       # (F, 3, 3)
    centres = corners.mean(axis=1)
    normals = mesh.face_normals()
    best_cos = np.full(len(faces), VIEW_MIN_COSINE)
    best = np.full(len(faces), -1)
    height, width = views[0][0].shape[:2]
    for k, (color, depth, camera, T_object_camera) in enumerate(views):
        if color.shape[:2] != (height, width):
            raise ValueError(f"scan_view_texture: view {k} is {color.shape[:2]}, the first {(height, width)}")
        R, t = T_object_camera[:3, :3], T_object_camera[:3, 3]
        p = (centres - t) @ R                             # face centres in the camera frame
        z = p[:, 2]
        ok = z > 1e-3
        u = np.where(ok, camera.fx * p[:, 0] / np.where(ok, z, 1.0) + camera.cx, -1.0)
        v = np.where(ok, camera.fy * p[:, 1] / np.where(ok, z, 1.0) + camera.cy, -1.0)
        ok &= (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)
        ui, vi = np.rint(u[ok]).astype(int), np.rint(v[ok]).astype(int)
        measured = np.zeros(len(faces))
        measured[ok] = depth[vi, ui]
        ok &= np.abs(measured - z) <= VIEW_DEPTH_TOLERANCE_M
        towards = t - centres
        cosine = np.einsum("ij,ij->i", normals, towards) / np.linalg.norm(towards, axis=1)
        better = ok & (cosine > best_cos)
        best[better], best_cos[better] = k, cosine[better]
    used = np.unique(best[best >= 0])
    slot = np.full(len(views), -1)
    slot[used] = np.arange(len(used))
    unseen = np.flatnonzero(best < 0)
    fill_rows = -(-len(unseen) // width) if len(unseen) else 0
    image = np.zeros((len(used) * height + max(fill_rows, 1), width, 3), np.uint8)
    for k in used:
        image[slot[k] * height:(slot[k] + 1) * height] = views[k][0]
    uv = np.zeros(faces.shape + (2,))
    for k in used:
        chosen = np.flatnonzero(best == k)
        _, _, camera, T_object_camera = views[k]
        R, t = T_object_camera[:3, :3], T_object_camera[:3, 3]
        p = (corners[chosen].reshape(-1, 3) - t) @ R
        uk = camera.fx * p[:, 0] / p[:, 2] + camera.cx
        vk = camera.fy * p[:, 1] / p[:, 2] + camera.cy
        # corners stay on their image (the sampler would wrap into the neighbouring one)
        uv[chosen] = np.stack([np.clip(uk, 0, width - 1.001), np.clip(vk, 0, height - 1.001) + slot[k] * height],
                              axis=-1).reshape(-1, 3, 2)
    if len(unseen):
        base = len(used) * height
        colors = (np.asarray(mesh.vertex_colors, dtype=np.float64)[faces[unseen]].mean(axis=1)
                  if mesh.vertex_colors is not None else np.full((len(unseen), 3), 170.0))
        rows, cols = np.divmod(np.arange(len(unseen)), width)
        image[base + rows, cols] = np.clip(np.rint(colors), 0, 255).astype(np.uint8)
        uv[unseen] = np.stack([cols, base + rows], axis=-1).astype(np.float64)[:, None, :]
    texture = Texture(image, uv, np.repeat(normals[:, None, :], 3, axis=1))
    return texture, 1.0 - len(unseen) / max(len(faces), 1)


def _plain_texture(mesh: Mesh, rgb: tuple[int, int, int]):
    from ..render import Texture

    if mesh.vertex_colors is not None:
        return vertex_color_texture(mesh.vertices, mesh.faces, mesh.vertex_colors)
    normals = mesh.face_normals()
    image = np.array(rgb, dtype=np.uint8).reshape(1, 1, 3)
    uv = np.zeros(mesh.faces.shape + (2,))
    return Texture(image, uv, np.repeat(normals[:, None, :], 3, axis=1))


def _box_mesh(center: np.ndarray, half: np.ndarray) -> Mesh:
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    vertices = center + signs * half
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], dtype=np.int64)
    return Mesh(vertices, faces)


class WristCamera:
    """An RGB-D camera fixed to a simulated gripper.

    Args:
        world: the world (the table is rendered from its config).
        gripper: the gripper the camera is mounted on.
        camera: intrinsics (default: the Xtion's, velvet.datasets.synth.generate.xtion_camera).
        config: mount, sensor and rendering settings.
    """

    def __init__(self, world: SimWorld, gripper: SimulatedGripper, *, camera: PinholeCamera | None = None,
                 config: WristCameraConfig = WristCameraConfig()):
        from ..datasets.synth.generate import xtion_camera
        from ..datasets.synth.sensor import SensorConfig
        from ..render import RenderConfig, Surface

        self.world, self.gripper, self.config = world, gripper, config
        self.camera = xtion_camera() if camera is None else camera
        self._sensor = SensorConfig() if config.sensor is None else config.sensor
        self._render = RenderConfig() if config.render is None else config.render
        self._Surface = Surface
        self._objects: list[tuple[SimObject, object]] = []
        half = 0.5 * np.array(world.config.table_size_m)
        table = _box_mesh(np.array([0.0, 0.0, world.table_top_z_m - half[2]]), half)
        self._table = Surface(table.vertices, table.faces, _plain_texture(table, (150, 120, 90)), 0)
        self._gripper_parts: list[tuple[int, object]] = []
        if config.show_gripper:
            links = {name: index for index, name in gripper.link_names.items()}
            for box in collision_boxes(gripper.model):
                mesh = _box_mesh(np.array(box.center_link), np.array(box.half_extents))
                prefixed = box.link if box.link in links else gripper.joints.palm_link if box.link == "palm" else None
                if prefixed is None:
                    prefixed = next(n for n in links if n.endswith(box.link))
                surface = Surface(mesh.vertices, mesh.faces, _plain_texture(mesh, (60, 60, 70)), GRIPPER_LABEL)
                self._gripper_parts.append((links[prefixed], surface))

    def add_object(self, obj: SimObject, *, texture=None, mesh: Mesh | None = None) -> int:
        """Render ``obj`` from now on as ``mesh`` (its object frame; default: its simulated mesh, e.g. pass
        the full-resolution scan while the simulation collides with the planner-ready one) with ``texture``
        (a velvet.render.Texture of that mesh, e.g. from velvet.datasets.synth.objects.make_object) or its
        vertex colours / grey; returns its label (1, 2, ...)."""
        label = len(self._objects) + 1
        mesh = obj.mesh if mesh is None else mesh
        tex = _plain_texture(mesh, (170, 170, 170)) if texture is None else texture
        if len(tex.face_uv) != len(mesh.faces):
            raise ValueError(f"WristCamera.add_object: the texture has {len(tex.face_uv)} faces, the mesh "
                             f"{len(mesh.faces)}; pass the mesh the texture was made for")
        self._objects.append((obj, self._Surface(mesh.vertices, mesh.faces, tex, label)))
        return label

    def T_world_camera(self) -> np.ndarray:
        return self.gripper.T_world_gripper() @ self.config.camera_pose()

    def capture(self, *, rng: np.random.Generator) -> WristFrame:
        """Render the current simulated state and apply the sensor model (``rng`` draws its noise)."""
        from ..datasets.synth.sensor import apply_color_model, sensor_depth
        from ..render import build_scene, render

        surfaces = [self._table]
        poses = [np.eye(4)]
        for obj, surface in self._objects:
            surfaces.append(surface)
            poses.append(obj.pose())
        for link, surface in self._gripper_parts:
            surfaces.append(surface)
            poses.append(self.world.link_pose(self.gripper.body_id, link))
        scene = build_scene(surfaces, poses)
        T = self.T_world_camera()
        frame = render(scene, self.camera, T, config=self._render)
        color = apply_color_model(frame.color, config=self._sensor, rng=rng)
        depth = sensor_depth(scene, self.camera, T, frame, config=self._sensor, rng=rng,
                             depth_unit_m=self.config.depth_unit_m, near_m=self._render.near_m)
        return WristFrame(color, depth, frame.label, T, self.camera, self.world.sim_time_s)
