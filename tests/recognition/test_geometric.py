"""The geometric (FPFH clique) hypothesis source: an untextured box is found from its shape alone."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from velvet import geometry
from velvet.datasets.synth.objects import make_object
from velvet.mesh import Mesh
from velvet.recognition import ModelLibrary, ObjectModel, RecognitionConfig, TrainingConfig, recognize
from velvet.recognition import render_mesh_views, train_feature_model
from velvet.recognition.config import GeometricConfig
from velvet.recognition.geometric import GeometricLibrary, patch_coverage, uses_geometry
from velvet.render.scene import Texture

from .conftest import camera_pose, render_frame, yaw_pose

#: Pose goal of the geometric path on a clean synthetic frame (the issue's real-data goal for the milk carton).
TRANSLATION_TOLERANCE_M = 0.01
ROTATION_TOLERANCE_DEG = 5.0
#: Grey of the untextured box (no appearance for SIFT to find).
PLAIN_GREY = 150
#: Training views of the plain box: its renders give (almost) no keypoints, whatever their number.
TRAINING_VIEWS = 4


def _plain(texture: Texture) -> Texture:
    return Texture(np.full((8, 8, 3), PLAIN_GREY, np.uint8), np.zeros_like(texture.face_uv) + 3.5,
                   texture.corner_normals)


def test_untextured_box_is_found_by_shape_within_1cm_5deg():
    mesh, texture = make_object("box_tall")
    texture = _plain(texture)
    config = TrainingConfig(mesh_views=TRAINING_VIEWS)
    features = train_feature_model("box_tall", mesh, render_mesh_views(mesh, texture, config=config), config=config)
    model = ObjectModel.build("box_tall", features, Mesh(mesh.vertices, mesh.faces, None))
    recognition = RecognitionConfig()
    assert uses_geometry(model, recognition.geometric), f"{features.n_nodes} nodes: auto mode should pick it"
    library = ModelLibrary.build([model])

    T_world_object = yaw_pose(0.02, -0.03, 35.0)
    T_world_camera = camera_pose(np.array([0.0, 0.0, 0.1]), distance_m=0.8, elevation_deg=40.0, azimuth_deg=20.0)
    frame = render_frame([(mesh, texture, T_world_object)], T_world_camera, rng=np.random.default_rng(3))
    T_true = geometry.invert(T_world_camera) @ T_world_object

    off = recognize(frame, library, config=replace(recognition, geometric=GeometricConfig(mode="off")))
    result = recognize(frame, library, config=recognition, geometric=GeometricLibrary.build(library))
    assert result.counts["geometric_keypoints"] > 0
    assert len(result.detections) >= 1, f"nothing found (feature-only found {len(off.detections)}): {result.counts}"
    best = result.detections[0]
    # a plain box looks the same turned by 180 degrees about any of its axes: compare with the nearest of those
    flips = [np.eye(4)] + [geometry.from_rotvec(np.pi * axis, np.zeros(3)) for axis in np.eye(3)]
    centre = (mesh.bounds()[0] + mesh.bounds()[1]) / 2
    errors = []
    for F in flips:
        F = geometry.make_transform(F[:3, :3], centre - F[:3, :3] @ centre)
        T = T_true @ F
        errors.append((np.linalg.norm(best.T_camera_object[:3, 3] - T[:3, 3]),
                       np.degrees(geometry.rotation_angle(best.T_camera_object[:3, :3].T @ T[:3, :3]))))
    translation, rotation = min(errors, key=lambda e: e[1])
    assert translation < TRANSLATION_TOLERANCE_M and rotation < ROTATION_TOLERANCE_DEG, (translation, rotation)


def test_patch_coverage_is_low_for_part_of_a_large_patch():
    labels = np.zeros((20, 20), np.int32)
    labels[:, 10:] = 1
    whole = labels == 1
    corner = np.zeros_like(whole)
    corner[:4, 10:14] = True
    assert patch_coverage(whole, labels) == 1.0
    assert patch_coverage(corner, labels) < 0.1
