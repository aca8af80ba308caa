"""Issue 14, "data lost": no output may replace the database, no option may silently delete stored
grasps, --force may only replace what velvet wrote, and a failing output never leaves the database
changed. Faults are injected for real (read-only and full tmpfs mounts, over-long names, a file as folder)."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import pytest

from velvet.cli import main
from velvet.datasets.synth import SynthConfig, synth_scan

from .conftest import database_state, database_with_grasps, long_name, one_line_error, run_velvet

#: Planner budget small enough for a test (the result is not judged here, only what is stored).
FAST_PLAN = ["--steps", "20", "--max-vertices", "10", "--count", "2", "--flavor", "pinch"]


@pytest.fixture
def db(tmp_path) -> Path:
    return database_with_grasps(tmp_path / "models.db")


def _plan(db: Path, *extra) -> list[str]:
    return ["plan", "--db", str(db), "--object", "box", *FAST_PLAN, *map(str, extra)]


# ------------------------------------------------------------------- outputs that are the database


@pytest.mark.parametrize("suffix", ["", "-wal", "-shm"])
def test_plan_report_on_the_database_is_refused(db, suffix, capsys):
    before = database_state(db)
    target = db.with_name(db.name + suffix)
    assert main(_plan(db, "--report", target)) == 2
    assert "model database" in capsys.readouterr().err
    assert database_state(db) == before


def test_plan_report_through_another_name_of_the_database_is_refused(db, tmp_path, capsys):
    link = tmp_path / "link.json"
    os.link(db, link)  # a hard link: a different name, the same file
    before = database_state(db)
    assert main(_plan(db, "--report", link)) == 2
    assert "model database" in capsys.readouterr().err
    assert database_state(db) == before


def test_scan_mesh_out_on_the_database_is_refused_before_any_work(db, tmp_path, capsys):
    before = database_state(db)
    code = main(["scan", str(tmp_path / "no-such-recording"), "--name", "other", "--db", str(db),
                 "--mesh-out", str(db.with_suffix(".db"))])
    assert code == 2
    err = capsys.readouterr().err
    assert "model database" in err and "no-such-recording" not in err  # refused before the dataset was opened
    assert database_state(db) == before


def test_scan_mesh_out_that_is_not_ply_is_refused_before_any_work(db, tmp_path, capsys):
    assert main(["scan", str(tmp_path / "no-such-recording"), "--name", "other", "--db", str(db),
                 "--mesh-out", str(tmp_path / "mesh.txt")]) == 2
    assert ".ply" in capsys.readouterr().err


def test_db_export_onto_the_database_is_refused(db, capsys):
    before = database_state(db)
    renamed = db.with_name("models.ply")
    os.link(db, renamed)
    assert main(["db", "export", "--db", str(db), "box", "--mesh", str(renamed)]) == 2
    assert "model database" in capsys.readouterr().err
    assert database_state(db) == before


# ------------------------------------------------------------------- options that deleted grasps


@pytest.mark.parametrize("option", [["--count", "0"], ["--max-vertices", "0"], ["--count", "-3"]])
def test_plan_options_that_would_plan_nothing_are_refused_and_keep_the_grasps(db, option, capsys):
    before = database_state(db)
    assert len(before["box"]["grasps"]) == 5
    args = ["plan", "--db", str(db), "--object", "box", "--steps", "20", *option]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert option[0] in err and "\n" not in err.strip()
    assert database_state(db) == before


def test_plan_mixed_with_one_grasp_keeps_the_flavour_it_does_not_plan(db, tmp_path):
    before = database_state(db)
    envelope_before = [g for g in before["box"]["grasps"] if g[1] == "envelope"]
    assert main(["plan", "--db", str(db), "--object", "box", "--flavor", "mixed", "--count", "1", "--steps", "20",
                 "--max-vertices", "10", "--report", str(tmp_path / "r.json")]) == 0
    after = database_state(db)
    assert [g for g in after["box"]["grasps"] if g[1] == "envelope"] == envelope_before


# ------------------------------------------------------------------- synth --force


@pytest.fixture(scope="module")
def tiny_recording(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rec") / "rec"
    return synth_scan(out, config=SynthConfig(n_views=2).ideal(), seed=1)


def _synth(out: Path, *extra) -> list[str]:
    return ["synth", "scan", "--out", str(out), "--views", "1", "--supersampling", "1", "--ideal", *map(str, extra)]


def test_synth_force_refuses_a_folder_holding_a_database(tmp_path, capsys):
    folder = tmp_path / "work"
    folder.mkdir()
    database_with_grasps(folder / "models.db")
    (folder / "notes.txt").write_text("mine\n")
    before = database_state(folder / "models.db")
    assert main(_synth(folder, "--force")) == 2
    err = capsys.readouterr().err
    assert "models.db" in err and "did not write" in err
    assert database_state(folder / "models.db") == before
    assert (folder / "notes.txt").read_text() == "mine\n"


def test_synth_force_refuses_a_recording_that_got_a_database_put_in_it(tiny_recording, tmp_path, capsys):
    import shutil

    folder = tmp_path / "rec"
    shutil.copytree(tiny_recording, folder)
    database_with_grasps(folder / "groundtruth" / "models.db")
    assert main(_synth(folder, "--force")) == 2
    assert "models.db" in capsys.readouterr().err
    assert (folder / "groundtruth" / "models.db").exists()


def test_synth_force_refuses_a_file(tmp_path, capsys):
    target = tmp_path / "data.bin"
    target.write_bytes(b"precious")
    assert main(_synth(target, "--force")) == 2
    assert "is a file" in capsys.readouterr().err
    assert target.read_bytes() == b"precious"


def test_synth_force_replaces_its_own_recording(tiny_recording, tmp_path):
    import shutil

    folder = tmp_path / "rec"
    shutil.copytree(tiny_recording, folder)
    assert len(list((folder / "color").iterdir())) == 2
    assert main(_synth(folder, "--force")) == 0
    assert len(list((folder / "color").iterdir())) == 1


def test_synth_without_force_keeps_an_existing_folder(tmp_path, capsys):
    (tmp_path / "x").mkdir()
    assert main(_synth(tmp_path / "x")) == 2
    assert "--force" in capsys.readouterr().err


# ------------------------------------------------------------------- outputs checked before the work


def test_plan_report_in_a_read_only_folder_fails_before_planning(db, readonly_dir):
    before = database_state(db)
    result = run_velvet(*_plan(db, "--report", readonly_dir / "plan.json"))
    line = one_line_error(result)
    assert "read-only" in line and str(readonly_dir) in line
    assert "planning" not in result.stderr.lower().replace("velvet plan", "")
    assert database_state(db) == before


def test_plan_report_on_a_full_disk_leaves_the_database_unchanged(db, full_dir):
    before = database_state(db)
    line = one_line_error(run_velvet(*_plan(db, "--report", full_dir / "plan.json")))
    assert "disk is full" in line
    assert database_state(db) == before
    assert sorted(p.name for p in full_dir.iterdir()) == ["filler"]  # no temporary file left behind


@pytest.mark.parametrize("fault", ["long_name", "parent_is_file", "target_is_folder", "config_name_too_long"])
def test_plan_report_path_faults_fail_before_planning(db, tmp_path, fault, capsys):
    if fault == "long_name":
        report = tmp_path / long_name()
    elif fault == "parent_is_file":
        (tmp_path / "afile").write_text("x")
        report = tmp_path / "afile" / "plan.json"
    elif fault == "target_is_folder":
        report = tmp_path / "afolder"
        report.mkdir()
    else:  # the report fits, its "<report>.config.json" does not
        report = tmp_path / ("r" * 250 + ".json")
    before = database_state(db)
    assert main(_plan(db, "--report", report)) == 2
    err = capsys.readouterr().err
    assert err.count("error:") == 1 and "Traceback" not in err
    assert database_state(db) == before


@pytest.mark.parametrize("fault", ["readonly", "full", "parent_is_file", "target_is_folder", "long_name"])
def test_db_export_faults_are_one_line_and_leave_no_file(db, tmp_path, fault, request):
    if fault == "readonly":
        folder = request.getfixturevalue("readonly_dir")
        mesh, grasps = folder / "box.ply", folder / "box.json"
    elif fault == "full":
        folder = request.getfixturevalue("full_dir")
        mesh, grasps = folder / "box.ply", folder / "box.json"
    elif fault == "parent_is_file":
        (tmp_path / "afile").write_text("x")
        mesh, grasps = tmp_path / "afile" / "box.ply", tmp_path / "box.json"
    elif fault == "target_is_folder":
        (tmp_path / "box.ply").mkdir()
        mesh, grasps = tmp_path / "box.ply", tmp_path / "box.json"
    else:
        mesh, grasps = tmp_path / "box.ply", tmp_path / long_name(".json")
    one_line_error(run_velvet("db", "export", "--db", db, "box", "--mesh", mesh, "--grasps", grasps))
    # both files or neither: the grasps file is not written when the mesh fails, and the other way round
    assert not _written(mesh) and not _written(grasps)


def _written(path: Path) -> bool:
    try:
        return path.is_file()
    except OSError:  # a name too long to even look up
        return False


def test_scan_outputs_on_a_full_disk_leave_the_database_without_the_object(tiny_recording, tmp_path, full_dir):
    db = database_with_grasps(tmp_path / "models.db")
    before = database_state(db)
    result = run_velvet("scan", tiny_recording, "--name", "newbox", "--db", db, "--mesh-out", full_dir / "newbox.ply",
                        "--voxel-size", "0.004", "--no-track", "--target-faces", "2000", timeout=600)
    line = one_line_error(result)
    assert "disk is full" in line
    assert database_state(db) == before  # the scan was not stored without its mesh file
    assert sorted(p.name for p in full_dir.iterdir()) == ["filler"]


def test_scan_report_path_too_long_is_refused_before_the_scan(tiny_recording, tmp_path, capsys):
    db = database_with_grasps(tmp_path / "models.db")
    before = database_state(db)
    assert main(["scan", str(tiny_recording), "--name", "newbox", "--db", str(db),
                 "--report", str(tmp_path / long_name())]) == 2
    assert "255" in capsys.readouterr().err
    assert database_state(db) == before


# ------------------------------------------------------------------- umask


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_written_files_follow_the_umask(db, tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        assert main(["db", "export", "--db", str(db), "box", "--mesh", str(tmp_path / "m.ply"),
                     "--grasps", str(tmp_path / "g.json")]) == 0
    finally:
        os.umask(old)
    for name in ("m.ply", "g.json"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == mode
    assert json.loads((tmp_path / "g.json").read_text())["object"] == "box"


def test_written_recordings_follow_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        assert main(_synth(tmp_path / "rec")) == 0
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "rec").stat().st_mode) == 0o755
    assert stat.S_IMODE((tmp_path / "rec" / "camera.json").stat().st_mode) == 0o644
