"""The Open3D baseline finds an object standing on a table (scored by velvet's metrics); empty frames give nothing."""

from __future__ import annotations

import numpy as np
import pytest

from velvet import geometry
from velvet.camera import PinholeCamera, RGBDFrame
from velvet.datasets.synth import make_object
from velvet.evaluation import adds
from velvet.evaluation.baseline_open3d import Open3DBaselineConfig, prepare_baseline_models, recognize_open3d
from velvet.mesh import Mesh
from velvet.render import mesh_depth

#: ADD-S of a correct detection: the issue's pose criterion, 0.1 x the object diameter.
ADDS_FRACTION = 0.1
CAMERA = PinholeCamera(640, 480, 570.3, 570.3, 319.5, 239.5)
#: Open3D's default 100000 RANSAC iterations: its multi-threaded RANSAC does not repeat exactly even when
#: seeded, and at 20000 iterations 1 run in 3 found no pose (measured); a smaller model keeps it fast.
FAST = Open3DBaselineConfig(ransac_max_iterations=100000, model_points=8000)


def _table_scene(mesh: Mesh, T_world_object: np.ndarray) -> tuple[RGBDFrame, np.ndarray]:
    """An exact depth image of ``mesh`` standing on a 1.2 m square table (z = 0), seen from 0.8 m at 50 degrees."""
    s = 0.6
    table = Mesh(np.array([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]], float), np.array([[0, 1, 2], [0, 2, 3]]))
    eye = np.array([0.8 * np.cos(np.radians(50)), 0.1, 0.8 * np.sin(np.radians(50))])
    T_camera_world = geometry.invert(geometry.look_at(eye, np.array([0.0, 0.0, 0.05])))
    depth_table, _ = mesh_depth(table, CAMERA, T_camera_world)
    T_camera_object = T_camera_world @ T_world_object
    depth_object, _ = mesh_depth(mesh, CAMERA, T_camera_object)
    depth = np.where(depth_object > 0, np.minimum(depth_object, np.where(depth_table > 0, depth_table, np.inf)),
                     depth_table)
    return RGBDFrame(np.zeros(CAMERA.shape + (3,), np.uint8), depth.astype(np.float32), CAMERA), T_camera_object


def test_finds_the_object_on_the_table():
    drum, _ = make_object("drum")
    box, _ = make_object("box_flat")
    frame, T_camera_object = _table_scene(drum, geometry.from_rotvec(np.array([0.0, 0.0, 0.7]),
                                                                     np.array([0.02, -0.03, 0.0])))
    result = recognize_open3d(frame, prepare_baseline_models({"drum": drum, "box_flat": box}, config=FAST),
                              config=FAST)
    assert result.counts["clusters"] == 1
    best = result.detections[0]
    assert best.name == "drum"
    assert adds(drum.vertices, best.T_camera_object, T_camera_object) < ADDS_FRACTION * drum.diameter()
    assert set(result.timings_s) >= {"plane", "clustering", "features", "registration", "refinement", "total"}


def test_an_empty_frame_gives_no_detection():
    box, _ = make_object("box_flat")
    empty = RGBDFrame(np.zeros(CAMERA.shape + (3,), np.uint8), np.zeros(CAMERA.shape, np.float32), CAMERA)
    assert recognize_open3d(empty, prepare_baseline_models({"box_flat": box})).detections == ()


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="min_fitness"):
        Open3DBaselineConfig(min_fitness=1.5)
