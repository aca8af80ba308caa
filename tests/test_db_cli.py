"""`velvet db list|show|export|remove` through velvet.cli.main."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from velvet.cli import main
from velvet.db import ModelDatabase
from velvet.mesh import Mesh

from test_db import box_mesh, random_grasps

#: OBJ is text: trimesh writes 8 decimals, so a vertex comes back within 1e-8 m (half a unit in the last digit).
OBJ_TOLERANCE_M = 1e-8
#: GLB stores float32 positions: relative rounding 2**-24 of coordinates below 0.1 m is under 1e-8 m.
GLB_TOLERANCE_M = 1e-8


@pytest.fixture
def db_path(tmp_path) -> Path:
    """A database with a scanned box (grasps of both flavours, a feature model) and a bare sphere."""
    path = tmp_path / "models.db"
    rng = np.random.default_rng(2)
    with ModelDatabase.open(path) as db:
        db.store_scan("box", box_mesh(colors=True), dataset="recordings/box", config={"voxel_size_m": 0.002},
                      metrics={"views": 12, "rms_m": 0.0015}, provenance={"operator": "test"})
        db.add_grasps("box", random_grasps(rng, 5, "pinch") + random_grasps(rng, 3, "envelope"),
                      planner_config={"iterations": 500})
        db.add_feature_model("box", kind="graph", data=b"\x00" * 64, config={})
        db.add_object("sphere", Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=1, radius=0.03)),
                      provenance={"source": "icosphere"})
    return path


def velvet(*args) -> int:
    return main(["db", *map(str, args)])


def test_list(db_path, capsys):
    assert velvet("list", "--db", db_path) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["name", "diameter", "triangles", "scans", "features", "pinch", "envelope"]
    box_diameter_mm = f"{1000 * np.linalg.norm((0.06, 0.08, 0.10)):.1f}"
    assert lines[1].split() == ["box", box_diameter_mm, "mm", "12", "1", "1", "5", "3"]
    assert lines[2].split() == ["sphere", "60.0", "mm", "80", "0", "0", "0", "0"]
    assert velvet("list", "--db", db_path, "--json") == 0
    listed = json.loads(capsys.readouterr().out)
    assert [(o["name"], o["scans"], o["grasps"]) for o in listed] == [
        ("box", 1, {"pinch": 5, "envelope": 3}), ("sphere", 0, {"pinch": 0, "envelope": 0})]


def test_show(db_path, capsys):
    assert velvet("show", "--db", db_path, "box") == 0
    out = capsys.readouterr().out
    assert "diameter     141.4 mm" in out
    assert "bounds (mm)  min -30.0 -40.0 -50.0  max 30.0 40.0 50.0" in out
    assert "12 triangles, 8 vertices" in out
    assert '"operator": "test"' in out
    assert 'recordings/box' in out and 'rms_m: 0.0015' in out
    assert "pinch 5" in out and "envelope 3" in out and "graph (64 bytes" in out
    assert velvet("show", "--db", db_path, "box", "--json") == 0
    details = json.loads(capsys.readouterr().out)
    assert details["triangles"] == 12 and details["grasps"]["envelope"]["count"] == 3
    assert np.allclose(details["size_m"], (0.06, 0.08, 0.10))
    assert details["scans"][0]["metrics"] == {"views": 12, "rms_m": 0.0015}


@pytest.mark.parametrize("suffix, tolerance_m", [(".ply", 0.0), (".obj", OBJ_TOLERANCE_M), (".glb", GLB_TOLERANCE_M)])
def test_export_mesh_reloads_with_trimesh(db_path, tmp_path, capsys, suffix, tolerance_m):
    out = tmp_path / "export" / f"box{suffix}"
    assert velvet("export", "--db", db_path, "box", "--mesh", out) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    loaded = trimesh.load(out, force="mesh", process=False)
    expected = box_mesh()
    assert len(loaded.faces) == len(expected.faces)
    assert np.abs(np.asarray(loaded.vertices) - expected.vertices).max() <= tolerance_m
    assert np.array_equal(np.asarray(loaded.faces), expected.faces)
    assert not [p for p in out.parent.iterdir() if p.name.endswith(".tmp")]  # atomic write left no temp file


def test_export_grasps_json(db_path, tmp_path, capsys):
    out = tmp_path / "grasps.json"
    assert velvet("export", "--db", db_path, "box", "--grasps", out, "--flavour", "envelope") == 0
    exported = json.loads(out.read_text())
    with ModelDatabase.open(db_path, readonly=True) as db:
        stored = db.grasps("box", flavour="envelope")
    assert exported["object"] == "box" and len(exported["grasps"]) == 3
    for row, grasp in zip(exported["grasps"], stored):
        assert row["flavour"] == "envelope"
        assert np.array_equal(np.array(row["T_object_gripper"]), grasp.T_object_gripper)  # JSON floats are exact
        assert (row["alpha_rad"], row["energy"]) == (grasp.alpha_rad, grasp.energy)
        assert exported["planner_configs"][str(row["planner_config_id"])] == {"iterations": 500}


def test_export_refuses_bad_requests(db_path, tmp_path, capsys):
    assert velvet("export", "--db", db_path, "box") == 2
    assert "nothing to export" in capsys.readouterr().err
    assert velvet("export", "--db", db_path, "box", "--mesh", tmp_path / "box.stl") == 2
    assert "unknown mesh format '.stl'" in capsys.readouterr().err
    assert velvet("export", "--db", db_path, "mug", "--mesh", tmp_path / "mug.ply") == 2
    err = capsys.readouterr().err
    assert "no object named 'mug'" in err and "'box', 'sphere'" in err
    assert not (tmp_path / "mug.ply").exists()


def test_remove(db_path, capsys):
    assert velvet("remove", "--db", db_path, "box", "ghost") == 2
    assert "no object named 'ghost'" in capsys.readouterr().err
    assert velvet("remove", "--db", db_path, "box") == 0
    assert capsys.readouterr().out.strip() == "removed box: 1 scans, 1 feature models, 8 grasps"
    with ModelDatabase.open(db_path, readonly=True) as db:
        assert db.object_names() == ["sphere"]


def test_missing_database_is_an_error_and_not_created(tmp_path, capsys):
    path = tmp_path / "missing.db"
    for args in (["list"], ["show", "box"], ["export", "box", "--mesh", tmp_path / "b.ply"], ["remove", "box"]):
        assert velvet(*args[:1], "--db", path, *args[1:]) == 2
        assert f"{path}: no such model database" in capsys.readouterr().err
    assert not path.exists()


def test_show_logs_mesh_and_grasps_to_rerun(db_path, tmp_path):
    rrd = tmp_path / "show.rrd"
    assert main(["db", "show", "--db", str(db_path), "box", "--rerun", str(rrd)]) == 0
    from rerun.chunk import RrdReader

    paths = {chunk.entity_path for chunk in RrdReader(rrd).stream().to_chunks()}
    assert "/world/objects/box/mesh" in paths
    # grasps under the object, in its frame: arrows per flavour and one gripper frame per grasp
    with ModelDatabase.open(db_path, readonly=True) as db:
        flavours = [g.flavour for g in db.grasps("box")]
    assert {f"/world/objects/box/grasps/{f}/approach" for f in flavours} <= paths
    assert {p for p in paths if p.startswith("/world/objects/box/grasps/") and p.split("/")[-1].isdigit()} == {
        f"/world/objects/box/grasps/{f}/{i}" for i, f in enumerate(flavours)}
    assert not [p for p in paths if p.startswith("/world/grasps")]
