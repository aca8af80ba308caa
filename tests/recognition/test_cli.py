"""`velvet train` and `velvet recognize` through velvet.cli.main: outputs, obj_id mapping and bad input
(one-line error, exit 2, nothing written)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from velvet.cli import main
from velvet.datasets import DatasetWriter
from velvet.datasets.bop import read_bop_results
from velvet.datasets.synth.objects import make_object
from velvet.db import ModelDatabase
from velvet.fileio import config_path_for
from velvet.recognition import FORMAT_VERSION, MODEL_KIND

from .conftest import CAMERA, camera_pose, render_frame, yaw_pose

#: Pose tolerance of the CSV round trip (the CSV keeps 9 significant rotation digits and micrometres).
CSV_TOLERANCE_M = 1e-5


@pytest.fixture(scope="module")
def scenes(tmp_path_factory, box_tall):
    """Two recorded datasets: the box on the table, and the table with a ball only; plus one without depth."""
    mesh, texture, _ = box_tall
    root = tmp_path_factory.mktemp("scenes")
    T_world_camera = camera_pose([0.0, 0.0, 0.1], distance_m=0.8, elevation_deg=45.0, azimuth_deg=-60.0)
    ball = make_object("ball")
    frames = {
        "box": render_frame([(mesh, texture, yaw_pose(0.02, 0.0, 40.0))], T_world_camera, rng=np.random.default_rng(1)),
        "ball": render_frame([(*ball, yaw_pose(0.0, 0.0, 0.0))], T_world_camera, rng=np.random.default_rng(2)),
    }
    paths = {}
    for name, frame in frames.items():
        with DatasetWriter(root / name, CAMERA) as writer:
            writer.add(frame.color, frame.depth_m)
        paths[name] = root / name
    return paths, T_world_camera


def _db(path, box_tall, *, version=FORMAT_VERSION, trained=True):
    mesh, _, model = box_tall
    with ModelDatabase.open(path) as db:
        db.add_object("box_tall", mesh, provenance={"source": "test"})
        if trained:
            db.add_feature_model("box_tall", kind=MODEL_KIND, data=model.to_bytes(), config={},
                                 format_version=version)
    return path


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    return err[-1]


def test_recognize_writes_bop_csv_and_evidence(tmp_path, scenes, box_tall, capsys):
    paths, _ = scenes
    db = _db(tmp_path / "m.db", box_tall)
    out = tmp_path / "results.csv"
    assert main(["recognize", str(paths["box"]), "--db", str(db), "--out", str(out), "--obj-ids", "box_tall=7"]) == 0
    rows = read_bop_results(out)
    assert [(r.scene_id, r.im_id, r.obj_id) for r in rows] == [(0, 0, 7)]
    report = json.loads(out.with_suffix(".json").read_text())
    detection = report["images"][0]["detections"][0]
    assert report["obj_ids"] == {"box_tall": 7} and report["obj_id_source"] == "--obj-ids"
    np.testing.assert_allclose(np.asarray(detection["T_camera_object"])[:3, 3], rows[0].t_m, atol=CSV_TOLERANCE_M)
    assert detection["evidence"]["feature_inliers"] > 0
    assert set(report["mean_timings_s"]) >= {"segmentation", "features", "matching", "hypotheses", "verification"}
    assert json.loads(config_path_for(out).read_text())["type"] == "RecognitionConfig"


def test_frame_without_the_object_gives_an_empty_result(tmp_path, scenes, box_tall):
    paths, _ = scenes
    db = _db(tmp_path / "m.db", box_tall)
    out = tmp_path / "results.csv"
    assert main(["recognize", str(paths["ball"]), "--db", str(db), "--out", str(out)]) == 0
    assert read_bop_results(out) == []
    assert json.loads(out.with_suffix(".json").read_text())["images"][0]["detections"] == []


@pytest.mark.parametrize("case, message", [
    ("empty", "holds no objects"),
    ("untrained", "'box_tall' has no feature model; train it with `velvet train"),
    ("old", "format version 0, this velvet reads 1; retrain it with `velvet train"),
    ("missing_db", "no such database"),
    ("bad_ids", "--obj-ids item 'box_tall' is not NAME=ID"),
    ("unknown_object", "nothing"),
])
def test_recognize_bad_input(tmp_path, scenes, box_tall, capsys, case, message):
    paths, _ = scenes
    db = tmp_path / "m.db"
    extra = []
    if case == "empty":
        ModelDatabase.open(db).close()
    elif case == "untrained":
        _db(db, box_tall, trained=False)
    elif case == "old":
        _db(db, box_tall, version=0)
    elif case == "bad_ids":
        _db(db, box_tall)
        extra = ["--obj-ids", "box_tall"]
    elif case == "unknown_object":
        _db(db, box_tall)
        extra = ["--objects", "nothing"]
    out = tmp_path / "results.csv"
    assert main(["recognize", str(paths["box"]), "--db", str(db), "--out", str(out), *extra]) == 2
    line = _error_line(capsys)
    assert line.startswith("velvet recognize: error:") and message in line
    assert not out.exists() and not out.with_suffix(".json").exists() and not config_path_for(out).exists()


def test_recognize_refuses_a_scene_without_depth(tmp_path, scenes, box_tall, capsys):
    paths, _ = scenes
    db = _db(tmp_path / "m.db", box_tall)
    frame = render_frame([], camera_pose([0, 0, 0], distance_m=0.8, elevation_deg=60, azimuth_deg=0),
                         rng=np.random.default_rng(3))
    with DatasetWriter(tmp_path / "flat", CAMERA) as writer:
        writer.add(frame.color, np.zeros_like(frame.depth_m))
    out = tmp_path / "results.csv"
    assert main(["recognize", str(tmp_path / "flat"), "--db", str(db), "--out", str(out)]) == 2
    assert "depth" in _error_line(capsys)
    assert not out.exists()


def test_train_refuses_objects_without_scan_views(tmp_path, box_tall, capsys):
    db = _db(tmp_path / "m.db", box_tall, trained=False)
    assert main(["train", "--db", str(db), "--all"]) == 2
    line = _error_line(capsys)
    assert "'box_tall' has no stored scan views" in line and "--from-mesh" in line
    with ModelDatabase.open(db, readonly=True) as opened:
        assert opened.feature_models("box_tall") == []


def test_train_from_mesh_adds_the_object_and_its_model(tmp_path, box_tall, capsys):
    mesh, _, _ = box_tall
    mesh_path = tmp_path / "box.ply"
    mesh_path.write_bytes(mesh.to_ply_bytes())
    db = tmp_path / "m.db"
    assert main(["train", "--db", str(db), "--object", "box", "--from-mesh", str(mesh_path), "--views", "4"]) == 0
    with ModelDatabase.open(db, readonly=True) as opened:
        (record,) = opened.feature_models("box", kind=MODEL_KIND)
        assert record.format_version == FORMAT_VERSION
        np.testing.assert_allclose(opened.get_object("box").mesh.bounds(), mesh.bounds(), atol=1e-9)
    report = json.loads((tmp_path / "m.db.train.json").read_text())
    assert report["objects"]["box"]["views"] >= 1


def test_recognize_with_shape_hypotheses_finds_the_box_once_and_not_on_the_ball(tmp_path, scenes, box_tall):
    """--geometric always adds point-pair-feature hypotheses for every model: the box is still one row (feature
    and shape detections of one instance are suppressed into one), the ball scene stays empty, and the voting's
    stages are in the timings."""
    paths, _ = scenes
    db = _db(tmp_path / "m.db", box_tall)
    out = tmp_path / "results.csv"
    assert main(["recognize", str(paths["box"]), "--db", str(db), "--out", str(out), "--geometric", "always"]) == 0
    assert [r.obj_id for r in read_bop_results(out)] == [1]
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["config"]["geometric"]["source"] == "ppf"
    assert {"geometric_voting", "geometric_scene"} <= set(report["mean_timings_s"])
    assert report["images"][0]["counts"]["geometric_hypotheses"] > 0
    ball_out = tmp_path / "ball.csv"
    assert main(["recognize", str(paths["ball"]), "--db", str(db), "--out", str(ball_out), "--geometric", "always"]) == 0
    assert read_bop_results(ball_out) == []
