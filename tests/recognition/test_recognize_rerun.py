"""recognize() with a rerun recorder: the detection is logged as a pose on world/objects/<name> with the model's
mesh under it in the object frame (velvet/viz.py's one entity tree), read back from the .rrd."""

from __future__ import annotations

import numpy as np
from rerun.chunk import RrdReader

from velvet.recognition import recognize
from velvet.viz import RerunRecorder

from .conftest import camera_pose, render_frame, yaw_pose


def test_a_detection_is_logged_as_the_object_pose_with_its_mesh_in_the_object_frame(box_tall, box_tall_object,
                                                                                      tmp_path):
    mesh, texture, _ = box_tall
    T_world_camera = camera_pose([0.0, 0.0, 0.1], distance_m=0.8, elevation_deg=45.0, azimuth_deg=-60.0)
    frame = render_frame([(mesh, texture, yaw_pose(0.03, -0.02, 30.0))], T_world_camera, rng=np.random.default_rng(1))
    path = tmp_path / "recognize.rrd"
    recorder = RerunRecorder(save_path=path)
    result = recognize(frame, [box_tall_object], recorder=recorder)
    recorder.close()
    assert [d.name for d in result.detections] == ["box_tall"]
    batches = {}
    for chunk in RrdReader(path).stream():
        batches.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    assert {"/world/cameras/scene", "/world/objects/box_tall", "/world/objects/box_tall/mesh"} <= set(batches)
    T_world_object = frame.T_world_camera @ result.detections[0].T_camera_object
    logged = [row for b in batches["/world/objects/box_tall"] if "Transform3D:translation" in b.schema.names
              for row in b.column("Transform3D:translation").to_pylist()]
    assert np.allclose(logged, [T_world_object[:3, 3]], atol=1e-9)
    vertices = next(b.column("Mesh3D:vertex_positions").to_pylist()[0] for b in batches["/world/objects/box_tall/mesh"])
    assert np.allclose(vertices, box_tall_object.mesh.vertices, atol=1e-6)  # object frame, not moved to the world
