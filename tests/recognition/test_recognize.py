"""recognize() on small synthetic renders: a rendered object is found at its true pose; absent objects are not."""

from __future__ import annotations

import numpy as np
import pytest

from velvet import geometry
from velvet.datasets.synth.objects import make_object
from velvet.recognition import ModelLibrary, RecognitionConfig, RecognitionError, recognize
from velvet.camera import RGBDFrame

from .conftest import camera_pose, render_frame, yaw_pose

#: Pose tolerance of a detection: the issue's real-data goal (1 cm, 5 degrees); renders with Kinect-class
#: noise at 0.8 m land well inside it when the pipeline works (measured: ~1 mm, < 1 degree).
TRANSLATION_TOLERANCE_M = 0.01
ROTATION_TOLERANCE_DEG = 5.0


def _pose_error(T_estimate, T_true) -> tuple[float, float]:
    return (float(np.linalg.norm(T_estimate[:3, 3] - T_true[:3, 3])),
            float(np.degrees(geometry.rotation_angle(T_estimate[:3, :3].T @ T_true[:3, :3]))))


@pytest.mark.parametrize("yaw_deg, azimuth_deg", [(30.0, -60.0), (-110.0, 150.0)])
def test_rendered_object_is_found_at_its_true_pose(box_tall, box_tall_object, yaw_deg, azimuth_deg):
    mesh, texture, _ = box_tall
    T_world_object = yaw_pose(0.03, -0.02, yaw_deg)
    T_world_camera = camera_pose([0.0, 0.0, 0.1], distance_m=0.8, elevation_deg=45.0, azimuth_deg=azimuth_deg)
    frame = render_frame([(mesh, texture, T_world_object)], T_world_camera, rng=np.random.default_rng(1))
    result = recognize(frame, [box_tall_object])
    assert [d.name for d in result.detections] == ["box_tall"]
    T_true = geometry.invert(T_world_camera) @ T_world_object
    dt, dr = _pose_error(result.detections[0].T_camera_object, T_true)
    assert dt < TRANSLATION_TOLERANCE_M and dr < ROTATION_TOLERANCE_DEG, (dt, dr)
    evidence = result.detections[0].evidence
    assert evidence.feature_inliers >= RecognitionConfig().verification.min_feature_inliers
    assert set(result.timings_s) >= {"segmentation", "features", "matching", "hypotheses", "refinement",
                                     "verification", "total"}


def test_scene_without_the_object_gives_no_detection(box_tall_object):
    ball_mesh, ball_texture = make_object("ball")
    T_world_camera = camera_pose([0.0, 0.0, 0.05], distance_m=0.8, elevation_deg=50.0, azimuth_deg=20.0)
    frame = render_frame([(ball_mesh, ball_texture, yaw_pose(0.0, 0.0, 0.0))], T_world_camera,
                         rng=np.random.default_rng(2))
    result = recognize(frame, [box_tall_object])
    assert result.detections == ()
    assert result.counts["features"] > 0  # the frame was looked at, it just holds no box


def test_frame_without_a_single_keypoint_gives_no_detection(box_tall_object):
    # a bare, evenly lit surface (what the wrist camera sees once the table is cleared)
    frame = render_frame([], camera_pose([0, 0, 0], distance_m=0.8, elevation_deg=60, azimuth_deg=0),
                         rng=np.random.default_rng(5))
    flat = RGBDFrame(np.full_like(frame.color, 128), frame.depth_m, frame.camera)
    result = recognize(flat, [box_tall_object])
    assert result.detections == () and result.counts["features"] == 0


def test_occluded_object_is_found_next_to_an_occluder(box_tall, box_tall_object):
    mesh, texture, _ = box_tall
    drum_mesh, drum_texture = make_object("drum")
    T_world_object = yaw_pose(0.0, 0.08, 15.0)
    T_world_camera = camera_pose([0.0, 0.0, 0.1], distance_m=0.7, elevation_deg=35.0, azimuth_deg=-90.0)
    # the drum stands between the camera (at -y) and the box, hiding the box's lower part
    frame = render_frame([(mesh, texture, T_world_object), (drum_mesh, drum_texture, yaw_pose(0.0, -0.12, 0.0))],
                         T_world_camera, rng=np.random.default_rng(3))
    result = recognize(frame, ModelLibrary.build([box_tall_object]))
    assert [d.name for d in result.detections] == ["box_tall"]
    dt, dr = _pose_error(result.detections[0].T_camera_object, geometry.invert(T_world_camera) @ T_world_object)
    assert dt < TRANSLATION_TOLERANCE_M and dr < ROTATION_TOLERANCE_DEG, (dt, dr)
    assert result.detections[0].evidence.occluded_fraction > 0


def test_frame_without_depth_is_refused(box_tall_object):
    camera_frame = render_frame([], camera_pose([0, 0, 0], distance_m=0.8, elevation_deg=60, azimuth_deg=0),
                                rng=np.random.default_rng(4))
    no_depth = RGBDFrame(camera_frame.color, np.zeros_like(camera_frame.depth_m), camera_frame.camera)
    with pytest.raises(RecognitionError, match="depth"):
        recognize(no_depth, [box_tall_object])


def test_no_models_is_refused():
    with pytest.raises(RecognitionError, match="train"):
        ModelLibrary.build([])
