"""`velvet eval recognition --models-from-db`: poses of a scanned model's own frame are scored through its alignment."""

from __future__ import annotations

import json

import numpy as np
import pytest

from velvet import geometry
from velvet.cli import main
from velvet.datasets.bop import BopResult, read_bop_scene, write_bop_results
from velvet.datasets.synth import SynthConfig, make_object
from velvet.datasets.synth.clutter import ClutterConfig, synth_clutter
from velvet.datasets.synth.objects import object_symmetries
from velvet.db import ModelAlignment, ModelDatabase
from velvet.evaluation.db_models import move_symmetries

#: Where the "scanned" keg's frame lies in the generator's keg frame: a scan picks its own origin and yaw.
T_MODEL_OBJECT = geometry.from_rotvec(np.array([0.0, 0.0, 0.3]), np.array([0.01, -0.02, 0.004]))


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaldb")
    config = ClutterConfig(synth=SynthConfig().ideal(), isolated_per_object=0, cluttered_scenes=1, min_objects=5)
    clutter = synth_clutter(root / "clutter", config=config, seed=8)
    keg, _ = make_object("keg")
    with ModelDatabase.open(root / "velvet.db") as db:
        db.store_scan("my_keg", keg.transformed(geometry.invert(T_MODEL_OBJECT)), dataset="synthetic", config={},
                      metrics={}, provenance={"test": True}, model_alignment=ModelAlignment("keg", T_MODEL_OBJECT))
    scene = read_bop_scene(clutter / "test" / "000001")
    keg_id = json.loads((clutter / "scenes.json").read_text())
    keg_id = next(int(k) for k, v in keg_id["objects"].items() if v["name"] == "keg")
    (truth,) = [o for o in scene.objects(0) if o.obj_id == keg_id]
    # what a recogniser using the scanned model reports: the scanned frame's pose
    rows = [BopResult.from_pose(1, 0, keg_id, 0.9, truth.T_camera_object @ T_MODEL_OBJECT)]
    return root, clutter, write_bop_results(root / "res.csv", rows), keg_id


def _keg_row(report_path, keg_id):
    return next(o for o in json.loads(report_path.read_text())["per_object"] if o["obj_id"] == keg_id)


def test_scanned_frame_poses_score_perfectly_through_the_alignment(setup, capsys):
    root, clutter, csv, keg_id = setup
    assert main(["eval", "recognition", str(csv), "--gt", str(clutter), "--models-from-db", str(root / "velvet.db"),
                 "--report", str(root / "db.json")]) == 0
    keg = _keg_row(root / "db.json", keg_id)
    assert keg["name"] == "my_keg" and keg["true_positives"] == 1 and keg["ar"] == 1.0


def test_without_the_database_the_same_poses_are_off_by_the_alignment(setup, capsys):
    root, clutter, csv, keg_id = setup
    assert main(["eval", "recognition", str(csv), "--gt", str(clutter), "--no-vsd",
                 "--report", str(root / "plain.json")]) == 0
    keg = _keg_row(root / "plain.json", keg_id)
    assert keg["ar_mssd"] < 1.0  # the 2.3 cm / 17 degree offset fails the tight thresholds


def test_moved_symmetries_are_symmetries_of_the_moved_mesh():
    keg, _ = make_object("keg")
    moved = move_symmetries(object_symmetries("keg"), T_MODEL_OBJECT)
    keg_object = keg.transformed(geometry.invert(T_MODEL_OBJECT))
    (flip,) = moved.discrete
    (axis, offset), = moved.continuous
    # the flip maps the moved mesh's vertices onto its vertices; the axis is the moved z axis
    flipped = geometry.transform_points(flip, keg_object.vertices)
    from scipy.spatial import cKDTree

    assert cKDTree(keg_object.vertices).query(flipped)[0].max() < 1e-9
    np.testing.assert_allclose(axis, T_MODEL_OBJECT[:3, :3].T @ [0, 0, 1], atol=1e-12)
