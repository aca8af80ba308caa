"""Small synthetic renders for the recognition tests: one object trained from rendered views, scenes on a table."""

from __future__ import annotations

import numpy as np
import pytest

from velvet import geometry
from velvet.camera import PinholeCamera, RGBDFrame
from velvet.datasets.synth.objects import make_object
from velvet.datasets.synth.scene import TableConfig, make_table_surfaces
from velvet.recognition import ObjectModel, TrainingConfig, render_mesh_views, train_feature_model
from velvet.recognition.config import DepthNoiseConfig
from velvet.render.scene import Surface, build_scene, render

#: The Xtion-class camera of the synthetic data (640x480, f = 570.3 px).
CAMERA = PinholeCamera(640, 480, 570.3, 570.3, 319.5, 239.5)
#: Training views rendered per test model: few enough for a fast test, enough to see every side once.
TRAINING_VIEWS = 10
#: The stored depth unit of the synthetic recordings (millimetre PNGs).
DEPTH_UNIT_M = 0.001


def render_frame(objects, T_world_camera, *, rng: np.random.Generator, camera: PinholeCamera = CAMERA,
                 index: int = 0) -> RGBDFrame:
    """A frame of ``objects`` [(mesh, texture, T_world_object)] on the table, seen from ``T_world_camera``,
    with Kinect-class depth noise (DepthNoiseConfig's law) rounded to millimetres and colour noise."""
    surfaces = list(make_table_surfaces(TableConfig(), None))
    poses = [np.eye(4)] * len(surfaces)
    for k, (mesh, texture, T_world_object) in enumerate(objects):
        surfaces.append(Surface(mesh.vertices, mesh.faces, texture, label=k + 1))
        poses.append(T_world_object)
    frame = render(build_scene(surfaces, poses), camera, T_world_camera)
    depth = frame.depth_m
    noisy = depth + rng.normal(size=depth.shape) * DepthNoiseConfig().axial_sigma_m(depth)
    noisy = np.where(depth > 0, np.round(noisy / DEPTH_UNIT_M) * DEPTH_UNIT_M, 0.0).astype(np.float32)
    color = np.clip(frame.color + rng.normal(scale=2.0, size=frame.color.shape), 0, 255).astype(np.uint8)
    return RGBDFrame(color, noisy, camera, index=index, T_world_camera=T_world_camera)


def camera_pose(target, *, distance_m: float, elevation_deg: float, azimuth_deg: float) -> np.ndarray:
    e, a = np.radians(elevation_deg), np.radians(azimuth_deg)
    direction = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    return geometry.look_at(np.asarray(target) + distance_m * direction, target)


def yaw_pose(x: float, y: float, yaw_deg: float) -> np.ndarray:
    return geometry.from_rotvec(np.array([0.0, 0.0, np.radians(yaw_deg)]), np.array([x, y, 0.0]))


@pytest.fixture(scope="session")
def box_tall():
    """(mesh, texture, FeatureModel) of the built-in tall box, trained from rendered views."""
    mesh, texture = make_object("box_tall")
    config = TrainingConfig(mesh_views=TRAINING_VIEWS)
    model = train_feature_model("box_tall", mesh, render_mesh_views(mesh, texture, config=config), config=config)
    return mesh, texture, model


@pytest.fixture(scope="session")
def box_tall_object(box_tall) -> ObjectModel:
    mesh, _, model = box_tall
    return ObjectModel.build("box_tall", model, mesh)
