"""Recall, precision and BOP average recall of hand-made estimates whose outcome is known; `velvet eval recognition`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from velvet import geometry
from velvet.camera import PinholeCamera
from velvet.cli import main
from velvet.datasets.bop import BopResult, read_bop_scene, write_bop_results
from velvet.datasets.synth import SynthConfig, make_object
from velvet.datasets.synth.clutter import ClutterConfig, synth_clutter
from velvet.datasets.synth.objects import object_symmetries
from velvet.evaluation import (EvalConfig, EvalModel, EvaluationError, GtImage, GtInstance, evaluate_recognition,
                               evaluation_markdown, evaluation_to_dict)
from velvet.render import mesh_depth

CAMERA = PinholeCamera(640, 480, 570.3, 570.3, 319.5, 239.5)
NAMES = {1: "keg", 2: "box_tall", 3: "ball", 4: "drum"}
#: A visibility between BOP's 10 % target threshold and the issue's 30 % detection threshold.
PARTLY_VISIBLE = 0.2
#: The box estimate lies this far behind the truth along the optical axis: inside every BOP threshold
#: (0.05 x diameter = 14 mm for MSSD and VSD's tau, 5 px for MSPD: ~0.5 px here) and under ADD-S 0.1 d.
DEPTH_OFFSET_M = 0.003


@pytest.fixture(scope="module")
def models():
    out = {}
    for obj_id, name in NAMES.items():
        mesh, _ = make_object(name)
        out[obj_id] = EvalModel(obj_id, name, mesh, mesh.diameter(), object_symmetries(name))
    return out


def _pose_at(x: float, y: float, z: float = 0.75, yaw: float = 0.4) -> np.ndarray:
    # a camera looking at the table at 45 degrees, the object standing at (x, y) in front of it
    T_camera_table = geometry.make_transform(geometry.rotvec_to_matrix(np.array([-np.pi * 0.75, 0.0, 0.0])),
                                             np.array([x, y, z]))
    return T_camera_table @ geometry.from_rotvec(np.array([0.0, 0.0, yaw]))


def _image(scene_id, im_id, instances, models) -> GtImage:
    depth = np.zeros(CAMERA.shape)
    for inst in instances:
        d, _ = mesh_depth(models[inst.obj_id].mesh, CAMERA, inst.T_camera_object)
        depth = np.where((d > 0) & ((depth == 0) | (d < depth)), d, depth)
    return GtImage(scene_id, im_id, CAMERA, tuple(instances), depth.astype(np.float32))


@pytest.fixture(scope="module")
def case(models):
    keg, box = GtInstance(1, _pose_at(-0.15, 0.05), 1.0), GtInstance(2, _pose_at(0.15, 0.05), 1.0)
    ball = GtInstance(3, _pose_at(0.0, 0.05), PARTLY_VISIBLE)
    drum = GtInstance(4, _pose_at(0.0, 0.0), 1.0)
    images = [_image(1, 0, [keg, box], models), _image(1, 1, [ball], models), _image(2, 0, [drum], models)]
    box_estimate = box.T_camera_object.copy()
    box_estimate[2, 3] += DEPTH_OFFSET_M
    far_keg = _pose_at(0.6, 0.3)  # a second keg where there is none: a false positive
    results = [BopResult.from_pose(1, 0, 1, 0.9, keg.T_camera_object, time_s=0.2),
               BopResult.from_pose(1, 0, 2, 0.8, box_estimate, time_s=0.2),
               BopResult.from_pose(1, 0, 1, 0.3, far_keg, time_s=0.2),
               BopResult.from_pose(1, 1, 3, 0.7, ball.T_camera_object, time_s=0.4)]
    return images, results


def test_detection_recall_precision_and_average_recall(case, models):
    images, results = case
    evaluation = evaluate_recognition(results, images, models)
    assert [o.status for o in evaluation.outcomes] == ["tp", "tp", "fp", "ignored"]
    overall = evaluation.overall
    # instances >= 30 % visible: keg, box, drum (the ball is 20 %); found: keg and box
    assert (overall.instances, overall.true_positives, overall.false_positives, overall.ignored) == (3, 2, 1, 1)
    assert overall.recall == pytest.approx(2 / 3) and overall.precision == pytest.approx(2 / 3)
    assert overall.adds_ok_of_true_positives == 1.0 and overall.mssd_ok_of_true_positives == 1.0
    # cutting at a score of 0.8 drops the false positive: recall 2/3 at precision 1
    assert overall.recall_at_precision_target == pytest.approx(2 / 3)
    # BOP targets (>= 10 %): keg, box, ball, drum; every estimate but the false keg passes every threshold
    # (only the best-scored keg estimate competes for the one keg), the drum is missed
    assert overall.bop_targets == 4
    assert overall.ar_mssd == pytest.approx(0.75) and overall.ar_mspd == pytest.approx(0.75)
    assert overall.ar_vsd == pytest.approx(0.75) and overall.ar == pytest.approx(0.75)
    per = {s.name: s for s in evaluation.per_object}
    assert per["drum"].recall == 0.0 and per["drum"].ar == 0.0
    assert per["keg"].precision == pytest.approx(0.5) and per["keg"].ar == pytest.approx(1.0)
    # ADD-S never exceeds ADD, which is the offset for a pure translation (float round-off aside)
    assert per["box_tall"].median_adds_m <= DEPTH_OFFSET_M + 1e-12
    assert evaluation.mean_time_s == pytest.approx(0.3)
    table = evaluation_markdown(evaluation)
    assert "| keg |" in table and "**all**" in table
    json.dumps(evaluation_to_dict(evaluation))  # JSON-able


def test_a_wrong_orientation_is_a_detection_but_fails_the_pose_criteria(case, models):
    images, _ = case
    box = images[0].instances[1]
    # turned a quarter about its vertical axis where the box stands: the boxes overlap, the surfaces do not
    turned = box.T_camera_object @ geometry.from_rotvec(np.array([0.0, 0.0, np.pi / 2]))
    evaluation = evaluate_recognition([BopResult.from_pose(1, 0, 2, 1.0, turned)], images, models,
                                      config=EvalConfig(with_vsd=False))
    (outcome,) = evaluation.outcomes
    assert outcome.status == "tp" and not outcome.mssd_ok
    # ADD-S is lenient: the turned box's points stay near the true surface (26.6 mm vs 0.1 d = 27.9 mm)
    assert outcome.adds_ok
    box_scores = {s.name: s for s in evaluation.per_object}["box_tall"]
    assert box_scores.recall == 1.0 and box_scores.recall_mssd == 0.0
    assert box_scores.ar_mssd < 0.5 and np.isnan(box_scores.ar_vsd)


def test_unknown_object_ids_are_named(case, models):
    images, results = case
    with pytest.raises(EvaluationError, match="object id 9"):
        evaluate_recognition([BopResult.from_pose(1, 0, 9, 0.5, np.eye(4) + 0)], images, models)
    bad_gt = [GtImage(1, 0, CAMERA, (GtInstance(7, np.eye(4), 1.0),))]
    with pytest.raises(EvaluationError, match="object id 7 has no model"):
        evaluate_recognition([], bad_gt, models)
    with pytest.raises(EvaluationError, match="scene 5 image 0 is not in the ground truth"):
        evaluate_recognition([BopResult.from_pose(5, 0, 1, 0.5, np.eye(4))], images, models)


@pytest.fixture(scope="module")
def clutter(tmp_path_factory):
    config = ClutterConfig(synth=SynthConfig().ideal(), isolated_per_object=0, cluttered_scenes=1, min_objects=5)
    return synth_clutter(tmp_path_factory.mktemp("eval") / "clutter", config=config, seed=4)


def test_cli_scores_the_ground_truth_itself_perfectly(clutter, tmp_path, capsys):
    scene = read_bop_scene(clutter / "test" / "000001")
    rows = [BopResult.from_pose(1, im_id, o.obj_id, 1.0, o.T_camera_object, time_s=0.1)
            for im_id in scene.image_ids for o in scene.objects(im_id)]
    csv = write_bop_results(tmp_path / "res.csv", rows)
    assert main(["eval", "recognition", str(csv), "--gt", str(clutter), "--markdown", str(tmp_path / "t.md")]) == 0
    assert "**all**" in capsys.readouterr().out
    report = json.loads((tmp_path / "res.csv.eval.json").read_text())
    overall = report["overall"]
    assert overall["false_positives"] == 0 and overall["recall"] == 1.0 and overall["precision"] == 1.0
    assert overall["ar"] == 1.0 and overall["ar_vsd"] == 1.0
    assert (tmp_path / "t.md").read_text().startswith("| object |")


def test_cli_rejects_results_of_another_dataset(clutter, tmp_path, capsys):
    csv = write_bop_results(tmp_path / "res.csv", [BopResult.from_pose(1, 0, 12, 1.0, np.eye(4))])
    assert main(["eval", "recognition", str(csv), "--gt", str(clutter), "--no-vsd"]) == 2
    err = capsys.readouterr().err
    assert "object id 12" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "res.csv.eval.json").exists()
