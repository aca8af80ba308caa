"""The one rerun entity tree (velvet/viz.py): recordings written to .rrd and read back with rerun's own reader.

Objects carry their pose at world/objects/<name> with mesh and grasps under it in the object frame; plots share
one root; heavy logs are rate-limited per entity path. The CLI runs (plan, db show) record real commands.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from rerun.chunk import RrdReader

from velvet.cli import main
from velvet.db import ModelDatabase
from velvet.geometry import from_rotvec
from velvet.mesh import Mesh
from velvet.viz import RerunRecorder, object_path, open_recorder


def _read(path) -> dict[str, list]:
    """{entity path: [record batch, ...]} of a .rrd file (the recording store only)."""
    out: dict[str, list] = {}
    for chunk in RrdReader(path).stream():
        out.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return out


def _column(batches, name) -> np.ndarray:
    """Every row of component column ``name`` over the batches, as one float array."""
    rows = []
    for batch in batches:
        if name in batch.schema.names:
            for row in batch.column(name).to_pylist():
                rows.append(row)
    return np.asarray(rows, dtype=np.float64)


def _box(extents) -> Mesh:
    tm = trimesh.creation.box(extents=extents).subdivide_to_size(0.01)
    return Mesh(np.asarray(tm.vertices) + [0, 0, extents[2] / 2], tm.faces)


def test_an_object_carries_its_pose_mesh_and_grasps_in_its_own_frame(tmp_path):
    path = tmp_path / "tree.rrd"
    recorder = RerunRecorder(save_path=path)
    mesh = _box((0.05, 0.07, 0.10))
    T_world_object = from_rotvec(np.array([0.0, 0.0, 0.7]), np.array([0.4, -0.2, 0.7]))
    T_object_gripper = np.stack([from_rotvec(np.array([0.3, 0.0, 0.0]), np.array([0.0, 0.01, 0.05])),
                                 from_rotvec(np.array([0.0, 0.2, 0.0]), np.array([0.02, 0.0, 0.08]))])
    recorder.set_frame(0)
    recorder.log_object("mug", T_world_object=T_world_object, mesh=mesh)
    recorder.log_grasps("mug", T_object_gripper, group="pinch")
    recorder.set_frame(1)
    recorder.log_object("mug", T_world_object=T_world_object, mesh=mesh)  # the mesh is not logged again
    recorder.scalar("stage/value", 1.0)  # outside plots/: put under it
    recorder.scalar("plots/stage/other", 2.0)
    recorder.close()
    entities = _read(path)
    assert {"/world/objects/mug", "/world/objects/mug/mesh", "/world/objects/mug/grasps/pinch/approach",
            "/world/objects/mug/grasps/pinch/lateral", "/plots/stage/value", "/plots/stage/other"} <= set(entities)
    assert not [p for p in entities if p.startswith("/world/grasps") or p.startswith("/stage")]
    # the pose sits on the object, twice (frames 0 and 1); the mesh once, in the object frame
    translations = _column(entities["/world/objects/mug"], "Transform3D:translation")
    assert np.allclose(translations, [T_world_object[:3, 3]] * 2)
    assert len(entities["/world/objects/mug/mesh"]) == 1
    vertices = _column(entities["/world/objects/mug/mesh"], "Mesh3D:vertex_positions")[0]
    assert np.allclose(vertices, mesh.vertices, atol=1e-6)
    # grasp arrows start at the grasp origins in the object frame, along the gripper's y axis
    approach = entities["/world/objects/mug/grasps/pinch/approach"]
    assert np.allclose(_column(approach, "Arrows3D:origins")[0], T_object_gripper[:, :3, 3], atol=1e-6)
    vectors = _column(approach, "Arrows3D:vectors")[0]
    assert np.allclose(vectors / np.linalg.norm(vectors, axis=1, keepdims=True), T_object_gripper[:, :3, 1], atol=1e-6)


def test_heavy_logs_are_rate_limited_per_entity_path(tmp_path):
    path = tmp_path / "limited.rrd"
    recorder = RerunRecorder(save_path=path, min_interval_s=3600.0)
    image = np.zeros((4, 6, 3), dtype=np.uint8)
    for frame in range(3):
        recorder.set_frame(frame)
        recorder.image("scene/a", image)  # kept once within the hour
        recorder.image(f"scene/view_{frame}", image)  # a path of its own: kept
        recorder.transform("world/thing", np.eye(4))  # never limited
    recorder.close()
    assert recorder.dropped == {"scene/a": 2}
    entities = _read(path)
    assert sum(b.num_rows for b in entities["/scene/a"]) == 1
    assert all(f"/scene/view_{k}" in entities for k in range(3))
    assert sum(b.num_rows for b in entities["/world/thing"]) == 3


def test_the_cli_switches_rate_limiting_on(tmp_path):
    recorder = open_recorder(tmp_path / "x.rrd")
    try:
        assert recorder._min_interval_s > 0
    finally:
        recorder.close()
    with pytest.raises(ValueError, match="min_interval_s"):
        RerunRecorder(save_path=tmp_path / "y.rrd", min_interval_s=-1.0)


def test_object_names_that_would_split_a_path_are_refused():
    with pytest.raises(ValueError, match="path segment"):
        object_path("a/b")


def test_plan_and_db_show_log_grasps_under_the_object(tmp_path):
    db_path = tmp_path / "models.db"
    with ModelDatabase.open(db_path) as db:
        db.add_object("small_box", _box((0.05, 0.07, 0.10)), provenance={"source": "test"})
    plan_rrd, show_rrd = tmp_path / "plan.rrd", tmp_path / "show.rrd"
    assert main(["plan", "--rerun", str(plan_rrd), "--db", str(db_path), "--object", "small_box", "--flavor",
                 "pinch", "--count", "3", "--seed", "3", "--steps", "100", "--max-vertices", "120", "-q"]) == 0
    assert main(["db", "--rerun", str(show_rrd), "show", "--db", str(db_path), "small_box", "-q"]) == 0
    for path in (plan_rrd, show_rrd):
        entities = set(_read(path))
        assert {"/world/objects/small_box/mesh", "/world/objects/small_box/grasps/pinch/approach"} <= entities, path
        assert not [p for p in entities if p.startswith("/world/grasps")], path
    plan_entities = set(_read(plan_rrd))
    assert "/world/objects/small_box/grasps/pinch/best/0" in plan_entities
    assert [p for p in plan_entities if p.startswith("/plots/grasping/small_box/pinch/")]
