"""Schema version 2: migration of version-1 files, training-view poses, symmetries, model alignment,
feature-model format versions, grasps bound to their mesh, and simulated outcomes."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest

from velvet import __version__
from velvet.db import (APPLICATION_ID, SCHEMA_VERSION, GraspRecord, InvalidRecordError, ModelAlignment, ModelDatabase,
                       mesh_sha256)
from velvet.errors import DatabaseError

from test_db import box_mesh, random_grasps

#: The layout velvet 0.1 wrote (schema version 1), verbatim: files in users' hands look like this.
V1_SCHEMA = """
CREATE TABLE meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE schema_version (
    version        INTEGER PRIMARY KEY,
    applied        TEXT NOT NULL,
    velvet_version TEXT NOT NULL
);
CREATE TABLE objects (
    id          INTEGER PRIMARY KEY,
    name        TEXT NOT NULL UNIQUE,
    mesh_ply    BLOB NOT NULL,
    n_vertices  INTEGER NOT NULL,
    n_faces     INTEGER NOT NULL,
    diameter_m  REAL NOT NULL,
    provenance  TEXT NOT NULL,
    created     TEXT NOT NULL
);
CREATE TABLE scans (
    id          INTEGER PRIMARY KEY,
    object_id   INTEGER NOT NULL REFERENCES objects(id) ON DELETE CASCADE,
    dataset     TEXT NOT NULL,
    config      TEXT NOT NULL,
    metrics     TEXT NOT NULL,
    provenance  TEXT NOT NULL,
    created     TEXT NOT NULL
);
CREATE INDEX scans_object ON scans(object_id);
CREATE TABLE feature_models (
    id          INTEGER PRIMARY KEY,
    object_id   INTEGER NOT NULL REFERENCES objects(id) ON DELETE CASCADE,
    kind        TEXT NOT NULL,
    data        BLOB NOT NULL,
    config      TEXT NOT NULL,
    created     TEXT NOT NULL
);
CREATE INDEX feature_models_object ON feature_models(object_id, kind);
CREATE TABLE planner_configs (
    id          INTEGER PRIMARY KEY,
    config      TEXT NOT NULL UNIQUE
);
CREATE TABLE grasps (
    id                INTEGER PRIMARY KEY,
    object_id         INTEGER NOT NULL REFERENCES objects(id) ON DELETE CASCADE,
    flavour           TEXT NOT NULL CHECK (flavour IN ('pinch', 'envelope')),
    T_object_gripper  BLOB NOT NULL CHECK (length(T_object_gripper) = 128),
    alpha_rad         REAL NOT NULL,
    energy            REAL NOT NULL,
    planner_config_id INTEGER NOT NULL REFERENCES planner_configs(id),
    created           TEXT NOT NULL
);
CREATE INDEX grasps_object ON grasps(object_id, flavour);
"""


def make_v1_database(path: Path, rng: np.random.Generator) -> tuple[bytes, list[GraspRecord]]:
    """A version-1 file as velvet 0.1 left it: one object 'box' with 3 pinch grasps."""
    mesh = box_mesh()
    ply = mesh.to_ply_bytes()
    grasps = random_grasps(rng, 3)
    conn = sqlite3.connect(path, isolation_level=None)
    conn.execute("PRAGMA journal_mode = WAL")
    conn.execute("BEGIN")
    for statement in V1_SCHEMA.split(";"):
        if statement.strip():
            conn.execute(statement)
    conn.execute(f"PRAGMA application_id = {APPLICATION_ID}")
    conn.executemany("INSERT INTO meta (key, value) VALUES (?, ?)",
                     [("application", "velvet-model-database"), ("created", "2026-01-01"), ("created_by", "velvet 0.1")])
    conn.execute("INSERT INTO schema_version VALUES (1, '2026-01-01', '0.1')")
    conn.execute("INSERT INTO objects (id, name, mesh_ply, n_vertices, n_faces, diameter_m, provenance, created) "
                 "VALUES (1, 'box', ?, 8, 12, 0.14, '{\"source\": \"test\"}', '2026-01-01')", (ply,))
    conn.execute("INSERT INTO scans (object_id, dataset, config, metrics, provenance, created) "
                 "VALUES (1, 'rec', '{}', '{}', '{}', '2026-01-01')")
    conn.execute("INSERT INTO planner_configs (id, config) VALUES (1, '{}')")
    for g in grasps:
        conn.execute("INSERT INTO grasps (object_id, flavour, T_object_gripper, alpha_rad, energy, planner_config_id, "
                     "created) VALUES (1, ?, ?, ?, ?, 1, '2026-01-01')",
                     (g.flavour, np.asarray(g.T_object_gripper, "<f8").tobytes(), g.alpha_rad, g.energy))
    conn.execute("COMMIT")
    conn.close()
    return ply, grasps


def test_version_1_file_is_migrated_with_its_data(tmp_path):
    path = tmp_path / "old.db"
    ply, grasps = make_v1_database(path, np.random.default_rng(1))
    with ModelDatabase.open(path) as db:
        assert db.schema_version == SCHEMA_VERSION == 2
        record = db.get_object("box")
        assert record.mesh_sha256 == mesh_sha256(ply)
        assert record.symmetries == {} and record.provenance == {"source": "test"}
        stored = db.grasps("box")
        assert [g.energy for g in stored] == [g.energy for g in grasps]
        for old, new in zip(grasps, stored):
            assert np.array_equal(old.T_object_gripper, new.T_object_gripper)
            assert new.mesh_sha256 == record.mesh_sha256 and new.outcome is None
        assert db.scan_views("box") == [] and db.model_alignment("box") is None
    conn = sqlite3.connect(path)
    versions = [row[0] for row in conn.execute("SELECT version FROM schema_version ORDER BY version")]
    conn.close()
    assert versions == [1, 2]


def test_version_1_file_opened_read_only_is_migrated_first(tmp_path):
    path = tmp_path / "old.db"
    make_v1_database(path, np.random.default_rng(2))
    with ModelDatabase.open(path, readonly=True) as db:
        assert db.schema_version == 2
        assert db.get_object("box").mesh_sha256


def test_migration_failure_leaves_version_1(tmp_path, monkeypatch):
    path = tmp_path / "old.db"
    make_v1_database(path, np.random.default_rng(3))
    import velvet.db as db_module

    broken = dict(db_module._MIGRATIONS)
    broken[2] = list(broken[2]) + ["ALTER TABLE no_such_table ADD COLUMN x TEXT"]
    monkeypatch.setattr(db_module, "_MIGRATIONS", broken)
    with pytest.raises(DatabaseError):
        ModelDatabase.open(path)
    conn = sqlite3.connect(path)
    assert conn.execute("SELECT max(version) FROM schema_version").fetchone()[0] == 1
    columns = [row[1] for row in conn.execute("PRAGMA table_info(objects)")]
    conn.close()
    assert "mesh_sha256" not in columns  # the whole migration rolled back


def _pose(rng):
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-0.5, 0.5, 3)
    return T


def test_scan_views_and_alignment_round_trip_bit_exact(tmp_path):
    rng = np.random.default_rng(4)
    views = {int(i): _pose(rng) for i in (3, 0, 7)}
    T_model_object = _pose(rng)
    with ModelDatabase.open(tmp_path / "m.db") as db:
        db.store_scan("keg", box_mesh(), dataset="rec", config={}, metrics={}, provenance={}, view_poses=views,
                      model_alignment=ModelAlignment("keg", T_model_object))
        stored = db.scan_views("keg")
        assert [v.frame_index for v in stored] == [0, 3, 7]
        for v in stored:
            assert np.array_equal(v.T_object_camera, views[v.frame_index])
        alignment = db.model_alignment("keg")
        assert alignment.model_name == "keg" and np.array_equal(alignment.T_model_object, T_model_object)
        # a re-scan replaces: its views are the latest
        db.store_scan("keg", box_mesh(), dataset="rec2", config={}, metrics={}, provenance={},
                      view_poses={1: views[0]}, replace=True)
        assert [v.frame_index for v in db.scan_views("keg")] == [1]
        assert db.model_alignment("keg") is None


def test_scan_view_that_is_not_a_transform_is_refused_and_nothing_stored(tmp_path):
    with ModelDatabase.open(tmp_path / "m.db") as db:
        with pytest.raises(InvalidRecordError, match="T_object_camera of view 2"):
            db.store_scan("keg", box_mesh(), dataset="rec", config={}, metrics={}, provenance={},
                          view_poses={2: np.ones((4, 4))})
        assert not db.has_object("keg")


def test_grasps_planned_on_a_replaced_mesh_are_refused(tmp_path):
    rng = np.random.default_rng(5)
    with ModelDatabase.open(tmp_path / "m.db") as db:
        db.add_object("box", box_mesh(), provenance={})
        planned_on = db.get_object("box").mesh_sha256
        db.add_grasps("box", random_grasps(rng, 2), planner_config={}, mesh_sha256=planned_on)
        # meanwhile `velvet scan --replace` stores another mesh under the same name
        db.add_object("box", box_mesh((0.07, 0.08, 0.10)), provenance={}, replace=True)
        with pytest.raises(DatabaseError, match="changed while its grasps were planned"):
            db.add_grasps("box", random_grasps(rng, 4), planner_config={}, mesh_sha256=planned_on)
        assert db.grasps("box") == []
        current = db.get_object("box").mesh_sha256
        assert current != planned_on
        db.add_grasps("box", random_grasps(rng, 4), planner_config={}, mesh_sha256=current)
        assert {g.mesh_sha256 for g in db.grasps("box")} == {current}


def test_symmetries_round_trip_and_bad_ones_are_refused(tmp_path):
    half_turn = np.diag([-1.0, -1.0, 1.0, 1.0]).reshape(-1).tolist()
    symmetries = {"symmetries_continuous": [{"axis": [0, 0, 2], "offset": [0, 0, 0]}],
                  "symmetries_discrete": [half_turn]}
    with ModelDatabase.open(tmp_path / "m.db") as db:
        db.add_object("drum", box_mesh(), provenance={}, symmetries=symmetries)
        stored = db.get_object("drum").symmetries
        assert stored["symmetries_continuous"] == [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}]
        assert stored["symmetries_discrete"] == [half_turn]
        with pytest.raises(InvalidRecordError, match="not a rigid transform"):
            db.set_symmetries("drum", {"symmetries_discrete": [[2.0] * 16]})
        with pytest.raises(InvalidRecordError, match="unknown key"):
            db.set_symmetries("drum", {"symmetry": []})
        with pytest.raises(InvalidRecordError, match="non-zero"):
            db.set_symmetries("drum", {"symmetries_continuous": [{"axis": [0, 0, 0]}]})
        assert db.get_object("drum").symmetries == stored
        db.set_symmetries("drum", {})
        assert db.get_object("drum").symmetries == {}


def test_grasp_outcomes_are_stored_all_or_nothing(tmp_path):
    rng = np.random.default_rng(6)
    with ModelDatabase.open(tmp_path / "m.db") as db:
        db.add_object("box", box_mesh(), provenance={})
        db.add_object("other", box_mesh(), provenance={})
        ids = db.add_grasps("box", random_grasps(rng, 3), planner_config={})
        other = db.add_grasps("other", random_grasps(rng, 1), planner_config={})
        with pytest.raises(InvalidRecordError, match=f"grasp id {other[0]} is not a grasp of 'box'"):
            db.set_grasp_outcomes("box", {ids[0]: {"held": True}, other[0]: {"held": False}})
        assert all(g.outcome is None for g in db.grasps("box"))
        db.set_grasp_outcomes("box", {ids[1]: {"held": True, "slip_m": 0.001}})
        outcomes = {g.id: g.outcome for g in db.grasps("box")}
        assert outcomes == {ids[0]: None, ids[1]: {"held": True, "slip_m": 0.001}, ids[2]: None}


def test_feature_model_format_version(tmp_path):
    with ModelDatabase.open(tmp_path / "m.db") as db:
        db.add_object("box", box_mesh(), provenance={})
        db.add_feature_model("box", kind="feature_graph", data=b"x", config={}, format_version=3)
        assert db.feature_models("box")[0].format_version == 3
        with pytest.raises(InvalidRecordError, match="format_version"):
            db.add_feature_model("box", kind="feature_graph", data=b"x", config={}, format_version=-1)


def test_damaged_json_field_names_object_and_field(tmp_path):
    path = tmp_path / "m.db"
    with ModelDatabase.open(path) as db:
        db.add_object("box", box_mesh(), provenance={"a": 1})
    conn = sqlite3.connect(path, isolation_level=None)
    conn.execute("UPDATE objects SET provenance = '{not json'")
    conn.close()
    with ModelDatabase.open(path, readonly=True) as db:
        with pytest.raises(DatabaseError, match="stored provenance of 'box' is damaged"):
            db.get_object("box")
