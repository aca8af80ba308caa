"""The geometric hypothesis sources (PPF voting by default, FPFH cliques): an untextured object is found from its
shape alone."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from velvet import geometry
from velvet.datasets.synth.objects import make_object, object_dimensions
from velvet.mesh import Mesh
from velvet.recognition import ModelLibrary, ObjectModel, RecognitionConfig, TrainingConfig, recognize
from velvet.recognition import render_mesh_views, train_feature_model
from velvet.recognition.config import GeometricConfig
from velvet.recognition.geometric import GeometricLibrary, patch_coverage, uses_geometry
from velvet.camera import RGBDFrame
from velvet.recognition.config import DepthNoiseConfig
from velvet.render.scene import Surface, Texture, build_scene, render

from .conftest import CAMERA, DEPTH_UNIT_M, camera_pose, yaw_pose

#: Pose goal of the geometric path on a clean synthetic frame (the issue's real-data goal for the milk carton).
TRANSLATION_TOLERANCE_M = 0.01
ROTATION_TOLERANCE_DEG = 5.0
#: A shape FPFH can describe: curved (a box's flat faces give the same histogram as the table; measured: no
#: right correspondence on the plain box_tall, so no hypothesis).
SHAPE = "keg"
#: Grey of the untextured object (no appearance for SIFT to find).
PLAIN_GREY = 150
#: Training views of the plain object: its renders give (almost) no keypoints, whatever their number.
TRAINING_VIEWS = 4


def _plain(texture: Texture) -> Texture:
    return Texture(np.full((8, 8, 3), PLAIN_GREY, np.uint8), np.zeros_like(texture.face_uv) + 3.5,
                   texture.corner_normals)


def _render_alone(mesh, texture, T_world_object, T_world_camera, *, rng) -> RGBDFrame:
    """The object alone in front of the camera (no table: its points would enter the object's FPFH
    neighbourhoods; measured: on the table the keg is not found), Kinect-class depth noise in millimetres."""
    frame = render(build_scene([Surface(mesh.vertices, mesh.faces, texture, label=1)], [T_world_object]), CAMERA,
                   T_world_camera)
    depth = frame.depth_m
    noisy = depth + rng.normal(size=depth.shape) * DepthNoiseConfig().axial_sigma_m(depth)
    noisy = np.where(depth > 0, np.round(noisy / DEPTH_UNIT_M) * DEPTH_UNIT_M, 0.0).astype(np.float32)
    color = np.clip(frame.color, 0, 255).astype(np.uint8)
    return RGBDFrame(color, noisy, CAMERA, index=0, T_world_camera=T_world_camera)


def test_untextured_object_is_found_by_shape_within_1cm_5deg():
    """The plain keg alone: too few feature nodes, so "auto" mode gives it shape hypotheses (the default source,
    point-pair-feature voting; the FPFH cliques did not find it: 11 cm / 57 deg off, this test was a strict xfail)."""
    mesh, texture = make_object(SHAPE)
    texture = _plain(texture)
    config = TrainingConfig(mesh_views=TRAINING_VIEWS)
    features = train_feature_model(SHAPE, mesh, render_mesh_views(mesh, texture, config=config), config=config)
    model = ObjectModel.build(SHAPE, features, Mesh(mesh.vertices, mesh.faces, None))
    recognition = RecognitionConfig(geometric=GeometricConfig(mode="auto"))
    assert uses_geometry(model, recognition.geometric), f"{features.n_nodes} nodes: auto mode should pick it"
    library = ModelLibrary.build([model])

    T_world_object = yaw_pose(0.02, -0.03, 35.0)
    T_world_camera = camera_pose(np.array([0.0, 0.0, 0.1]), distance_m=0.8, elevation_deg=40.0, azimuth_deg=20.0)
    frame = _render_alone(mesh, texture, T_world_object, T_world_camera, rng=np.random.default_rng(3))
    T_true = geometry.invert(T_world_camera) @ T_world_object

    off = recognize(frame, library, config=replace(recognition, geometric=GeometricConfig(mode="off")))
    result = recognize(frame, library, config=recognition,
                       geometric=GeometricLibrary.build(library, config=recognition.geometric))
    assert result.counts["geometric_scene_points"] > 0
    assert len(result.detections) >= 1, f"nothing found (feature-only found {len(off.detections)}): {result.counts}"
    best = result.detections[0]
    # the keg is a surface of revolution about its z axis and mirror-symmetric top to bottom
    # (object_symmetries): compare its mid-height centre and its axis up to sign
    mid = np.array([[0.0, 0.0, object_dimensions(SHAPE)["height_m"] / 2]])
    translation = np.linalg.norm(geometry.transform_points(best.T_camera_object, mid) -
                                 geometry.transform_points(T_true, mid))
    axis_angle = np.degrees(np.arccos(np.clip(abs(best.T_camera_object[:3, 2] @ T_true[:3, 2]), 0.0, 1.0)))
    assert translation < TRANSLATION_TOLERANCE_M and axis_angle < ROTATION_TOLERANCE_DEG, (translation, axis_angle)


def test_patch_coverage_is_low_for_part_of_a_large_patch():
    labels = np.zeros((20, 20), np.int32)
    labels[:, 10:] = 1
    whole = labels == 1
    corner = np.zeros_like(whole)
    corner[:4, 10:14] = True
    assert patch_coverage(whole, labels) == 1.0
    assert patch_coverage(corner, labels) < 0.1
