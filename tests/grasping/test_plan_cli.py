"""`velvet plan`: grasps into the database, JSON report, process pool, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from velvet.cli import main
from velvet.db import ModelDatabase
from velvet.mesh import Mesh


def _object(extents) -> Mesh:
    tm = trimesh.creation.box(extents=extents).subdivide_to_size(0.01)
    v = np.asarray(tm.vertices) + [0, 0, extents[2] / 2]
    return Mesh(v, tm.faces)


def _database(path):
    with ModelDatabase.open(path) as db:
        db.add_object("small_box", _object((0.05, 0.07, 0.10)), provenance={"source": "test"})
        db.add_object("tall_box", _object((0.06, 0.06, 0.14)), provenance={"source": "test"})
        db.add_object("crate", _object((0.40, 0.40, 0.40)), provenance={"source": "test"})


FAST = ["--steps", "100", "--max-vertices", "120"]


def test_plan_stores_grasps_and_writes_a_report(tmp_path, capsys):
    db_path = tmp_path / "models.db"
    _database(db_path)
    report = tmp_path / "plan.json"
    code = main(["plan", "--db", str(db_path), "--object", "small_box", "--object", "crate", "--flavor", "mixed",
                 "--count", "6", "--seed", "3", "--report", str(report), "--rerun", str(tmp_path / "plan.rrd"), *FAST])
    assert code == 0
    assert (tmp_path / "plan.rrd").stat().st_size > 0  # object, arrows, best grippers, energy traces
    data = json.loads(report.read_text())
    small = data["objects"]["small_box"]
    assert small["requested"] == {"pinch": 3, "envelope": 3}
    with ModelDatabase.open(db_path, readonly=True) as db:
        stored = db.grasps("small_box")
        assert len(stored) == small["stored"] == sum(small["found"].values()) >= 1
        assert {g.flavour for g in stored} <= {"pinch", "envelope"}
        assert db.grasps("crate") == []
    assert data["objects"]["crate"]["found"] == {"pinch": 0, "envelope": 0}
    assert "opens at most" in data["objects"]["crate"]["reasons"][0]
    assert (tmp_path / "plan.json.config.json").exists()
    out = capsys.readouterr().out
    assert "crate: 0 pinch, 0 envelope" in out


def test_plan_all_objects_in_a_process_pool_matches_serial(tmp_path):
    db_path = tmp_path / "models.db"
    _database(db_path)
    args = ["plan", "--db", str(db_path), "--object", "small_box", "--object", "tall_box", "--flavor", "pinch",
            "--count", "4", *FAST]
    assert main([*args, "--workers", "2", "--report", str(tmp_path / "pool.json")]) == 0
    with ModelDatabase.open(db_path, readonly=True) as db:
        pooled = {name: [g.T_object_gripper for g in db.grasps(name)] for name in ("small_box", "tall_box")}
    assert main([*args, "--workers", "1", "--report", str(tmp_path / "serial.json")]) == 0
    with ModelDatabase.open(db_path, readonly=True) as db:
        serial = {name: [g.T_object_gripper for g in db.grasps(name)] for name in ("small_box", "tall_box")}
    for name in pooled:
        assert len(pooled[name]) == len(serial[name]) > 0
        assert all(np.array_equal(a, b) for a, b in zip(pooled[name], serial[name]))


@pytest.mark.slow
def test_plan_on_a_dask_cluster_matches_serial(tmp_path):
    pytest.importorskip("distributed", reason="the cluster extra is not installed")
    db_path = tmp_path / "models.db"
    _database(db_path)
    args = ["plan", "--db", str(db_path), "--object", "small_box", "--flavor", "pinch", "--count", "3", *FAST]
    stored = []
    for extra in (["--cluster", "local:1"], ["--workers", "1"]):
        assert main([*args, *extra, "--report", str(tmp_path / "plan.json")]) == 0
        with ModelDatabase.open(db_path, readonly=True) as db:
            stored.append([g.T_object_gripper for g in db.grasps("small_box")])
    assert len(stored[0]) == len(stored[1]) > 0
    assert all(np.array_equal(a, b) for a, b in zip(*stored))


def test_a_malformed_cluster_address_is_refused_before_planning(tmp_path, capsys):
    db_path = tmp_path / "models.db"
    _database(db_path)
    assert main(["plan", "--db", str(db_path), "--all", "--cluster", "local:0"]) != 0
    assert "local:N" in capsys.readouterr().err


def test_unknown_object_is_refused_with_the_names_there(tmp_path, capsys):
    db_path = tmp_path / "models.db"
    _database(db_path)
    code = main(["plan", "--db", str(db_path), "--object", "mug", *FAST])
    assert code == 2
    err = capsys.readouterr().err
    assert "mug" in err and "small_box" in err


def test_plan_verify_stores_simulated_outcomes_and_energy_choice(tmp_path, capsys):
    db_path = tmp_path / "models.db"
    _database(db_path)
    report = tmp_path / "plan.json"
    code = main(["plan", "--db", str(db_path), "--object", "small_box", "--flavor", "pinch", "--count", "3",
                 "--verify", "1", "--energy", "paper", "--report", str(report), *FAST])
    assert code == 0
    data = json.loads(report.read_text())
    verified = data["objects"]["small_box"]["verified"]
    assert verified["pinch"]["tested"] == 1 and verified["pinch"]["held"] in (0, 1)
    config = json.loads((tmp_path / "plan.json.config.json").read_text())
    assert config["config"]["energy"] == "paper"
    with ModelDatabase.open(db_path, readonly=True) as db:
        stored = db.grasps("small_box")
        with_outcome = [g for g in stored if g.outcome is not None]
        # The lowest-energy grasp carries its outcome; the others none.
        assert len(with_outcome) == 1
        assert with_outcome[0].energy == min(g.energy for g in stored)
        assert with_outcome[0].outcome["success"] == bool(verified["pinch"]["held"])
    assert "lowest-energy grasps hold in simulation" in capsys.readouterr().out
    assert main(["plan", "--db", str(db_path), "--object", "small_box", "--verify", "-1"]) == 2
    assert main(["plan", "--db", str(db_path), "--object", "small_box", "--verify-pull-in"]) == 2
    assert "give --verify N too" in capsys.readouterr().err


def test_plan_verify_pull_in_runs_the_executors_grasp_routine(tmp_path):
    db_path = tmp_path / "models.db"
    _database(db_path)
    code = main(["plan", "--db", str(db_path), "--object", "small_box", "--flavor", "pinch", "--count", "2",
                 "--verify", "1", "--verify-pull-in", "--report", str(tmp_path / "plan.json"), *FAST])
    assert code == 0
    with ModelDatabase.open(db_path, readonly=True) as db:
        (outcome,) = [g.outcome for g in db.grasps("small_box") if g.outcome is not None]
    # the belts ran after contact (a stop reason is stored), unless the fingers closed on nothing
    assert outcome["pull_in"] is not None or outcome["failed_phase"] in ("setup", "close")
