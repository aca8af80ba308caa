"""The model database: round trips, crash safety, concurrency and every refused input."""

from __future__ import annotations

import dataclasses
import os
import select
import signal
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from velvet.db import (
    APPLICATION_ID,
    SCHEMA_VERSION,
    TRANSFORM_BLOB_BYTES,
    GraspRecord,
    InvalidRecordError,
    ModelDatabase,
)
from velvet.errors import DatabaseError
from velvet.mesh import Mesh

REPO = Path(__file__).resolve().parents[1]
#: A subprocess that has not reached its synchronisation point by then is broken (it needs ~1 s to import).
SUBPROCESS_TIMEOUT_S = 60.0
#: Second-writer wait in the tests: long enough to prove waiting happens, short to keep the test fast.
SHORT_BUSY_TIMEOUT_S = 0.2
#: SQLite's `PRAGMA synchronous` value for FULL.
SYNCHRONOUS_FULL = 2
#: Page cache of the killed writer (KiB): small, so the uncommitted transaction spills into the WAL file.
WRITER_CACHE_KIB = 64

BOX_EXTENTS_M = (0.06, 0.08, 0.10)


def box_mesh(extents=BOX_EXTENTS_M, *, colors: bool = False) -> Mesh:
    """Axis-aligned box centred at the origin (8 vertices, 12 outward triangles)."""
    half = np.asarray(extents) / 2
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float) * half
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    vertex_colors = np.arange(24, dtype=np.uint8).reshape(8, 3) * 10 if colors else None
    # Coordinates that are not round in binary, so an inexact round trip would show.
    return Mesh(corners + np.array([1e-4 / 3, 2e-4 / 7, 0.0]), faces, vertex_colors)


def random_grasps(rng: np.random.Generator, n: int, flavour: str = "pinch") -> list[GraspRecord]:
    rotations = Rotation.random(n, random_state=rng).as_matrix()
    grasps = []
    for i in range(n):
        T = np.eye(4)
        T[:3, :3] = rotations[i]
        T[:3, 3] = rng.uniform(-0.1, 0.1, 3)
        grasps.append(GraspRecord(flavour, T, alpha_rad=float(rng.uniform(0, 1.5)), energy=float(rng.normal())))
    return grasps


def assert_same_grasps(actual: list[GraspRecord], expected: list[GraspRecord]) -> None:
    assert len(actual) == len(expected)
    for a, e in zip(actual, expected):
        assert a.flavour == e.flavour
        assert a.T_object_gripper.tobytes() == np.asarray(e.T_object_gripper, dtype=np.float64).tobytes()
        assert a.alpha_rad == e.alpha_rad and a.energy == e.energy


@pytest.fixture
def db_path(tmp_path) -> Path:
    return tmp_path / "models.db"


# ------------------------------------------------------------------------------------------ round trips


def test_file_is_wal_full_with_foreign_keys_and_markers(db_path):
    with ModelDatabase.open(db_path) as db:
        conn = db._conn
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert conn.execute("PRAGMA synchronous").fetchone()[0] == SYNCHRONOUS_FULL
        assert conn.execute("PRAGMA foreign_keys").fetchone()[0] == 1
        assert db.schema_version == SCHEMA_VERSION
    raw = sqlite3.connect(db_path)
    assert raw.execute("PRAGMA application_id").fetchone()[0] == APPLICATION_ID
    assert raw.execute("SELECT max(version) FROM schema_version").fetchone()[0] == SCHEMA_VERSION
    assert raw.execute("SELECT value FROM meta WHERE key = 'application'").fetchone()[0] == "velvet-model-database"
    raw.close()


@pytest.mark.parametrize("colors", [False, True])
def test_object_round_trip_is_exact(db_path, colors):
    mesh = box_mesh(colors=colors)
    provenance = {"source": "unit test", "voxel_size_m": np.float32(0.002), "views": np.arange(3)}
    with ModelDatabase.open(db_path) as db:
        object_id = db.add_object("box", mesh, provenance=provenance)
    with ModelDatabase.open(db_path, readonly=True) as db:
        record = db.get_object("box")
        assert db.mesh_ply_bytes("box") == mesh.to_ply_bytes()
    assert record.id == object_id and record.name == "box"
    assert record.mesh.to_ply_bytes() == mesh.to_ply_bytes()
    assert np.array_equal(record.mesh.vertices, mesh.vertices)
    assert np.array_equal(record.mesh.faces, mesh.faces)
    if colors:
        assert np.array_equal(record.mesh.vertex_colors, mesh.vertex_colors)
    else:
        assert record.mesh.vertex_colors is None
    # Diameter of a box: its space diagonal (exact up to float rounding of the vertex coordinates).
    assert record.diameter_m == pytest.approx(float(np.linalg.norm(BOX_EXTENTS_M)), rel=1e-12)
    assert record.provenance == {"source": "unit test", "voxel_size_m": float(np.float32(0.002)), "views": [0, 1, 2]}
    assert record.created.endswith("+00:00")


@dataclasses.dataclass(frozen=True)
class _ScanConfig:
    voxel_size_m: float = 0.002
    truncation_m: float = 0.01


def test_scan_round_trip_stores_object_and_scan_together(db_path):
    mesh = box_mesh()
    with ModelDatabase.open(db_path) as db:
        scan_id = db.store_scan("box", mesh, dataset="recordings/box", config=_ScanConfig(),
                                metrics={"views": 24, "rms_m": 0.0012}, provenance={"T_world_object": np.eye(4)})
        scans = db.scans("box")
        summary = db.list_objects()[0]
    assert [s.id for s in scans] == [scan_id]
    assert scans[0].dataset == "recordings/box"
    assert scans[0].config == {"voxel_size_m": 0.002, "truncation_m": 0.01}
    assert scans[0].metrics == {"views": 24, "rms_m": 0.0012}
    assert scans[0].provenance == {"T_world_object": np.eye(4).tolist()}
    assert (summary.name, summary.n_scans, summary.n_faces, summary.n_vertices) == ("box", 1, 12, 8)


def test_store_scan_of_existing_name_is_refused_and_writes_nothing(db_path):
    with ModelDatabase.open(db_path) as db:
        db.store_scan("box", box_mesh(), dataset="a", config={}, metrics={}, provenance={})
        with pytest.raises(DatabaseError, match=r"'box' is already there.*replace=True"):
            db.store_scan("box", box_mesh((1, 1, 1)), dataset="b", config={}, metrics={}, provenance={})
        assert [s.dataset for s in db.scans("box")] == ["a"]
        assert db.get_object("box").diameter_m == pytest.approx(float(np.linalg.norm(BOX_EXTENTS_M)), rel=1e-12)


def test_replace_drops_what_referred_to_the_old_mesh(db_path, ):
    rng = np.random.default_rng(1)
    with ModelDatabase.open(db_path) as db:
        db.store_scan("box", box_mesh(), dataset="a", config={}, metrics={}, provenance={})
        db.add_grasps("box", random_grasps(rng, 5), planner_config={"seed": 1})
        db.add_feature_model("box", kind="graph", data=b"x", config={})
        db.store_scan("box", box_mesh((0.2, 0.2, 0.2)), dataset="b", config={}, metrics={}, provenance={},
                      replace=True)
        assert [s.dataset for s in db.scans("box")] == ["b"]
        assert db.grasps("box") == [] and db.feature_models("box") == []
        assert db.planner_configs() == {}
        assert db.get_object("box").diameter_m == pytest.approx(0.2 * np.sqrt(3), rel=1e-12)


def test_feature_model_round_trip_and_replacement_by_kind(db_path):
    blob = bytes(range(256)) * 10
    with ModelDatabase.open(db_path) as db:
        db.add_object("box", box_mesh(), provenance={})
        first = db.add_feature_model("box", kind="graph", data=blob, config={"patch_px": 16})
        db.add_feature_model("box", kind="orb", data=b"orb", config={})
        second = db.add_feature_model("box", kind="graph", data=blob[::-1], config={"patch_px": 8})
        kept = db.add_feature_model("box", kind="orb", data=b"orb2", config={}, replace=False)
        graphs = db.feature_models("box", kind="graph")
        everything = db.feature_models("box")
    assert second != first
    assert [(m.id, m.data, m.config) for m in graphs] == [(second, blob[::-1], {"patch_px": 8})]
    assert sorted(m.kind for m in everything) == ["graph", "orb", "orb"]
    assert kept in [m.id for m in everything]


def test_grasp_round_trip_is_bit_exact_and_ordered(db_path):
    rng = np.random.default_rng(7)
    pinch, envelope = random_grasps(rng, 30, "pinch"), random_grasps(rng, 20, "envelope")
    config = {"iterations": 1000, "T0": 1.0, "weights": np.array([0.5, 0.25])}
    with ModelDatabase.open(db_path) as db:
        db.add_object("box", box_mesh(), provenance={})
        ids = db.add_grasps("box", pinch + envelope, planner_config=config)
        everything = db.grasps("box")
        only_envelope = db.grasps("box", flavour="envelope")
        counts = db.grasp_counts("box")
        configs = db.planner_configs()
    assert len(ids) == 50 and [g.id for g in everything] == ids
    assert_same_grasps(everything, pinch + envelope)
    assert_same_grasps(only_envelope, envelope)
    assert counts == {"pinch": 30, "envelope": 20}
    assert len(configs) == 1 and {g.planner_config_id for g in everything} == set(configs)
    assert configs[everything[0].planner_config_id] == {"iterations": 1000, "T0": 1.0, "weights": [0.5, 0.25]}
    assert not everything[0].T_object_gripper.flags.writeable


def test_add_grasps_replaces_only_the_given_flavours_and_shares_configs(db_path):
    rng = np.random.default_rng(3)
    with ModelDatabase.open(db_path) as db:
        db.add_object("box", box_mesh(), provenance={})
        db.add_grasps("box", random_grasps(rng, 4, "pinch"), planner_config={"run": 1})
        envelope = random_grasps(rng, 3, "envelope")
        db.add_grasps("box", envelope, planner_config={"run": 1})
        assert len(db.planner_configs()) == 1  # the same config is stored once
        new_pinch = random_grasps(rng, 2, "pinch")
        db.add_grasps("box", new_pinch, planner_config={"run": 2})  # replaces pinch only
        assert_same_grasps(db.grasps("box", flavour="pinch"), new_pinch)
        assert_same_grasps(db.grasps("box", flavour="envelope"), envelope)
        db.add_grasps("box", random_grasps(rng, 1, "pinch"), planner_config={"run": 2}, replace=False)
        assert db.grasp_counts("box") == {"pinch": 3, "envelope": 3}
        db.add_grasps("box", [], planner_config={"run": 3}, flavours=["envelope"])  # planner found none
        assert db.grasp_counts("box") == {"pinch": 3, "envelope": 0}
        assert list(db.planner_configs().values()) == [{"run": 2}]  # unreferenced configs are dropped


def test_remove_cascades_to_scans_features_grasps(db_path):
    rng = np.random.default_rng(5)
    with ModelDatabase.open(db_path) as db:
        db.store_scan("box", box_mesh(), dataset="a", config={}, metrics={}, provenance={})
        db.add_object("other", box_mesh(), provenance={})
        db.add_grasps("box", random_grasps(rng, 6), planner_config={})
        db.add_grasps("other", random_grasps(rng, 2), planner_config={"x": 1})
        db.add_feature_model("box", kind="graph", data=b"1", config={})
        removed = db.remove_object("box")
        assert (removed.name, removed.n_scans, removed.n_feature_models, removed.n_grasps) == ("box", 1, 1, 6)
        assert db.object_names() == ["other"]
        assert list(db.planner_configs().values()) == [{"x": 1}]
    raw = sqlite3.connect(db_path)
    counts = {t: raw.execute(f"SELECT count(*) FROM {t}").fetchone()[0]
              for t in ("objects", "scans", "feature_models", "grasps", "planner_configs")}
    raw.close()
    assert counts == {"objects": 1, "scans": 0, "feature_models": 0, "grasps": 2, "planner_configs": 1}


def test_remove_with_one_unknown_name_removes_nothing(db_path):
    with ModelDatabase.open(db_path) as db:
        db.add_object("box", box_mesh(), provenance={})
        with pytest.raises(DatabaseError, match="no object named 'ghost'"):
            db.remove_objects(["box", "ghost"])
        assert db.object_names() == ["box"]


# ----------------------------------------------------------------------------------------- bad records


def test_unknown_object_lists_what_is_there(db_path):
    with ModelDatabase.open(db_path) as db:
        with pytest.raises(DatabaseError, match="database is empty"):
            db.get_object("mug")
        db.add_object("box", box_mesh(), provenance={})
        db.add_object("can", box_mesh(), provenance={})
        for call in (lambda: db.get_object("mug"), lambda: db.grasps("mug"), lambda: db.scans("mug"),
                     lambda: db.add_grasps("mug", [], planner_config={}), lambda: db.remove_object("mug"),
                     lambda: db.add_feature_model("mug", kind="k", data=b"", config={})):
            with pytest.raises(DatabaseError) as info:
                call()
            message = str(info.value)
            assert str(db_path) in message and "'mug'" in message and "'box', 'can'" in message


@pytest.mark.parametrize("name, problem", [
    ("", "empty"), ("   ", "empty"), (" mug", "white space"), ("mu\ng", "non-printable"),
    ("a/b", "split"), ("x" * 201, "at most"), (7, "text"),
])
def test_bad_names_are_refused(db_path, name, problem):
    with ModelDatabase.open(db_path) as db:
        with pytest.raises(InvalidRecordError, match=problem):
            db.add_object(name, box_mesh(), provenance={})
        assert db.object_names() == []


def test_bad_meshes_and_json_are_refused(db_path):
    nan_box = Mesh(np.where(np.arange(24).reshape(8, 3) == 4, np.nan, box_mesh().vertices), box_mesh().faces)
    with ModelDatabase.open(db_path) as db:
        with pytest.raises(InvalidRecordError, match="empty"):
            db.add_object("box", Mesh(np.zeros((0, 3)), np.zeros((0, 3))), provenance={})
        with pytest.raises(InvalidRecordError, match="1 vertices with NaN"):
            db.add_object("box", nan_box, provenance={})
        with pytest.raises(InvalidRecordError, match="must be a velvet.mesh.Mesh"):
            db.add_object("box", "box.ply", provenance={})
        with pytest.raises(InvalidRecordError, match="provenance of 'box' is not JSON"):
            db.add_object("box", box_mesh(), provenance={"f": object()})
        with pytest.raises(InvalidRecordError, match="scan metrics of 'box' must be a dict"):
            db.store_scan("box", box_mesh(), dataset="d", config={}, metrics=[1], provenance={})
        assert db.object_names() == []


def _scaled() -> np.ndarray:
    T = np.eye(4)
    T[0, 0] = 1.5
    return T


def _reflected() -> np.ndarray:
    T = np.eye(4)
    T[2, 2] = -1.0
    return T


@pytest.mark.parametrize("kwargs, problem", [
    ({"flavour": "power"}, "flavour 'power'"),
    ({"T_object_gripper": _scaled()}, "rigid"),
    ({"T_object_gripper": _reflected()}, "rigid"),
    ({"T_object_gripper": np.eye(3)}, "rigid"),
    ({"T_object_gripper": np.full((4, 4), np.nan)}, "rigid"),
    ({"energy": float("nan")}, "energy must be finite"),
    ({"alpha_rad": "wide"}, "alpha_rad must be a number"),
])
def test_bad_grasps_are_refused(kwargs, problem):
    fields = {"flavour": "pinch", "T_object_gripper": np.eye(4), "alpha_rad": 0.1, "energy": 0.0, **kwargs}
    with pytest.raises(InvalidRecordError, match=problem):
        GraspRecord(**fields)


def test_grasps_must_be_records_and_flavours_known(db_path):
    with ModelDatabase.open(db_path) as db:
        db.add_object("box", box_mesh(), provenance={})
        with pytest.raises(InvalidRecordError, match="must be a GraspRecord"):
            db.add_grasps("box", [{"flavour": "pinch"}], planner_config={})
        with pytest.raises(InvalidRecordError, match="flavour 'power'"):
            db.add_grasps("box", [], planner_config={}, flavours=["power"])
        with pytest.raises(InvalidRecordError, match="flavour 'power'"):
            db.grasps("box", flavour="power")


# -------------------------------------------------------------------------------------- bad files


def test_missing_file_is_not_created_for_reading(tmp_path):
    path = tmp_path / "missing.db"
    for kwargs in ({"readonly": True}, {"create": False}):
        with pytest.raises(DatabaseError, match=r"missing\.db: no such model database"):
            ModelDatabase.open(path, **kwargs)
    assert not path.exists()
    with pytest.raises(DatabaseError, match="does not exist"):
        ModelDatabase.open(tmp_path / "nowhere" / "m.db")


def test_text_file_is_not_ours(tmp_path):
    path = tmp_path / "notes.db"
    path.write_text("shopping list: milk, eggs\n")
    with pytest.raises(DatabaseError, match=r"notes\.db is not an SQLite database.*--db"):
        ModelDatabase.open(path)
    assert path.read_text() == "shopping list: milk, eggs\n"


@pytest.mark.parametrize("application_id", [0, 0x12345678])
def test_foreign_sqlite_database_is_not_ours(tmp_path, application_id):
    path = tmp_path / "other.db"
    raw = sqlite3.connect(path)
    raw.execute(f"PRAGMA application_id = {application_id}")
    raw.execute("CREATE TABLE customers (id INTEGER PRIMARY KEY, name TEXT)")
    raw.commit()
    raw.close()
    before = path.read_bytes()
    for kwargs in ({}, {"readonly": True}):
        with pytest.raises(DatabaseError,
                           match=r"other\.db is an SQLite database but not a velvet model database.*customers"):
            ModelDatabase.open(path, **kwargs)
    assert path.read_bytes() == before


def test_our_application_id_without_our_tables_is_damaged(tmp_path):
    path = tmp_path / "odd.db"
    raw = sqlite3.connect(path)
    raw.execute(f"PRAGMA application_id = {APPLICATION_ID}")
    raw.execute("CREATE TABLE customers (id INTEGER PRIMARY KEY)")
    raw.commit()
    raw.close()
    with pytest.raises(DatabaseError,
                       match=r"odd\.db carries velvet's application id but lacks.*meta, schema_version"):
        ModelDatabase.open(path)


def test_empty_file_is_initialised_for_writing_only(tmp_path):
    path = tmp_path / "empty.db"
    path.touch()
    with pytest.raises(DatabaseError, match="empty SQLite file"):
        ModelDatabase.open(path, readonly=True)
    with ModelDatabase.open(path) as db:
        db.add_object("box", box_mesh(), provenance={})
    with ModelDatabase.open(path, readonly=True) as db:
        assert db.object_names() == ["box"]


def test_newer_schema_is_refused(db_path):
    with ModelDatabase.open(db_path) as db:
        db.add_object("box", box_mesh(), provenance={})
    raw = sqlite3.connect(db_path)
    raw.execute("INSERT INTO schema_version VALUES (?, '2030-01-01', '9.0')", (SCHEMA_VERSION + 1,))
    raw.commit()
    raw.close()
    for kwargs in ({}, {"readonly": True}):
        with pytest.raises(DatabaseError) as info:
            ModelDatabase.open(db_path, **kwargs)
        message = str(info.value)
        assert str(db_path) in message and f"schema version {SCHEMA_VERSION + 1}" in message
        assert "newer velvet" in message and "upgrade" in message


def test_readonly_refuses_writes(db_path):
    ModelDatabase.open(db_path).close()
    with ModelDatabase.open(db_path, readonly=True) as db:
        with pytest.raises(DatabaseError, match="read-only"):
            db.add_object("box", box_mesh(), provenance={})


# --------------------------------------------------------------------------- crash and concurrency

# A writer process that stops inside add_grasps's transaction after `pause_at` grasp rows, says so on
# stdout, and waits for a line on stdin before going on (or for SIGKILL).
_WRITER = textwrap.dedent("""
    import sys
    import numpy as np
    from velvet.db import GraspRecord, ModelDatabase
    from velvet.mesh import Mesh

    path, mode = sys.argv[1], sys.argv[5]
    n, pause_at, cache_kib = (int(a) for a in sys.argv[2:5])
    db = ModelDatabase.open(path)
    db._conn.execute(f"PRAGMA cache_size = -{cache_kib}")
    inserted = 0

    def trace(sql):
        global inserted
        if sql.startswith("INSERT INTO grasps" if mode == "grasps" else "INSERT INTO scans"):
            inserted += 1
            if inserted == pause_at:
                print(f"paused in_transaction={db._conn.in_transaction}", flush=True)
                sys.stdin.readline()

    db._conn.set_trace_callback(trace)
    if mode == "scan":  # the object row is in, the scan row is about to be
        mesh = Mesh(np.random.default_rng(0).uniform(size=(n, 3)), np.arange(3 * n).reshape(n, 3) % n)
        db.store_scan("new", mesh, dataset="d", config={}, metrics={}, provenance={})
        print("committed", flush=True)
        sys.exit(0)
    T = np.eye(4)
    grasps = []
    for i in range(n):
        T[:3, 3] = (i * 1e-5, -i * 1e-5, 0.5)
        grasps.append(GraspRecord("pinch", T, alpha_rad=i * 1e-4, energy=-float(i)))
    db.add_grasps("box", grasps, planner_config={"run": "new"})
    db.close()
    print("committed", flush=True)
""")


def _start_writer(db_path: Path, *, n: int, pause_at: int, mode: str = "grasps") -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(db_path), str(n), str(pause_at), str(WRITER_CACHE_KIB), mode],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=env,
    )


def _read_line(process: subprocess.Popen) -> str:
    ready, _, _ = select.select([process.stdout], [], [], SUBPROCESS_TIMEOUT_S)
    line = process.stdout.readline() if ready else ""
    if not line:
        process.kill()
        raise AssertionError(f"writer process said nothing; stderr:\n{process.stderr.read()}")
    return line.strip()


def _previous_state(db_path: Path) -> list[GraspRecord]:
    grasps = random_grasps(np.random.default_rng(11), 40)
    with ModelDatabase.open(db_path) as db:
        db.store_scan("box", box_mesh(), dataset="a", config={}, metrics={"rms_m": 0.001}, provenance={})
        db.add_grasps("box", grasps, planner_config={"run": "old"})
    return grasps


def test_writer_killed_mid_transaction_leaves_previous_state(db_path):
    old = _previous_state(db_path)
    n, pause_at = 6000, 3000
    wal = db_path.with_name(db_path.name + "-wal")
    writer = _start_writer(db_path, n=n, pause_at=pause_at)
    try:
        assert _read_line(writer) == "paused in_transaction=True"
        # The uncommitted rows really reached the disk: all but at most one page cache of them sit in the WAL.
        print(f"WAL bytes at the kill: {wal.stat().st_size}")
        assert wal.stat().st_size >= pause_at * TRANSFORM_BLOB_BYTES - WRITER_CACHE_KIB * 1024
        writer.send_signal(signal.SIGKILL)
        assert writer.wait(SUBPROCESS_TIMEOUT_S) == -signal.SIGKILL
    finally:
        writer.kill()
        writer.communicate()
    with ModelDatabase.open(db_path) as db:
        assert db._conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        assert_same_grasps(db.grasps("box"), old)
        assert list(db.planner_configs().values()) == [{"run": "old"}]
        assert [s.metrics for s in db.scans("box")] == [{"rms_m": 0.001}]
        db.add_object("after", box_mesh(), provenance={})  # the file takes new writes
        assert db.object_names() == ["after", "box"]


def test_writer_killed_between_object_and_scan_rows_stores_neither(db_path):
    old = _previous_state(db_path)
    writer = _start_writer(db_path, n=20000, pause_at=1, mode="scan")  # 20k triangles: ~0.6 MB of PLY
    try:
        assert _read_line(writer) == "paused in_transaction=True"
        writer.send_signal(signal.SIGKILL)
        assert writer.wait(SUBPROCESS_TIMEOUT_S) == -signal.SIGKILL
    finally:
        writer.kill()
        writer.communicate()
    with ModelDatabase.open(db_path, readonly=True) as db:
        assert db.object_names() == ["box"]
        assert [s.dataset for s in db.scans("box")] == ["a"]
        assert_same_grasps(db.grasps("box"), old)


def test_reader_sees_old_state_during_write_and_second_writer_is_refused(db_path):
    old = _previous_state(db_path)
    n, pause_at = 300, 150
    writer = _start_writer(db_path, n=n, pause_at=pause_at)
    try:
        assert _read_line(writer) == "paused in_transaction=True"
        with ModelDatabase.open(db_path, readonly=True) as reader, \
                ModelDatabase.open(db_path, busy_timeout_s=SHORT_BUSY_TIMEOUT_S) as second:
            assert_same_grasps(reader.grasps("box"), old)
            assert_same_grasps(second.grasps("box"), old)  # a writable connection reads meanwhile too
            with pytest.raises(DatabaseError) as info:
                second.add_object("other", box_mesh(), provenance={})
            message = str(info.value)
            assert str(db_path) in message and "another process is writing" in message and "retry" in message
            writer.stdin.write("go\n")
            writer.stdin.flush()
            assert _read_line(writer) == "committed"
            assert writer.wait(SUBPROCESS_TIMEOUT_S) == 0
            new = reader.grasps("box")
            assert len(new) == n
            assert [g.energy for g in new] == [-float(i) for i in range(n)]
            assert second.object_names() == ["box"]  # the refused write left nothing
            second.add_object("other", box_mesh(), provenance={})  # and now the lock is free
    finally:
        writer.kill()
        writer.communicate()
