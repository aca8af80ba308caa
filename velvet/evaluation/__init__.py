"""Evaluation against ground truth: BOP pose errors, recognition recall/precision/AR, the Open3D baseline.

Python API::

    from velvet.evaluation import (add, adds, mssd, mspd, vsd, symmetry_group, evaluate_recognition,
                                   load_bop_ground_truth, load_bop_eval_models, EvalConfig)
    gt = load_bop_ground_truth(BOP_DIR)                       # images, models folder, names
    models = load_bop_eval_models(gt.models_dir, names=gt.names)
    evaluation = evaluate_recognition(read_bop_results(CSV), gt.images, models, config=EvalConfig())

The BOP toolkit is not on PyPI; these follow its definitions (BOP 2019 thresholds and visibility),
written for this project. ``velvet eval recognition`` is the CLI. The Open3D recogniser a user would
assemble (the peer in scripts/eval_recognition.py) is ``velvet.evaluation.baseline_open3d``::

    models = prepare_baseline_models({name: mesh}); result = recognize_open3d(frame, models)
"""

from .pose_errors import (BOP19_VSD_DELTA_M, BOP19_VSD_TAUS, SymmetryGroup, add, adds, depth_to_distance, mspd, mssd,
                          rotation_error_rad, symmetry_group, translation_error_m, vsd, vsd_from_depths)
from .recognition import (BopGroundTruth, EstimateOutcome, EvalConfig, EvalModel, EvaluationError, GtImage,
                          GtInstance, ObjectScores, PairErrors, RecognitionEvaluation, evaluate_recognition,
                          load_bop_eval_models, load_bop_ground_truth)
from .report import evaluation_markdown, evaluation_to_dict

__all__ = [
    "BOP19_VSD_DELTA_M", "BOP19_VSD_TAUS", "SymmetryGroup", "add", "adds", "depth_to_distance", "mspd", "mssd",
    "rotation_error_rad", "symmetry_group", "translation_error_m", "vsd", "vsd_from_depths",
    "BopGroundTruth", "EstimateOutcome", "EvalConfig", "EvalModel", "EvaluationError", "GtImage", "GtInstance",
    "ObjectScores", "PairErrors", "RecognitionEvaluation", "evaluate_recognition", "load_bop_eval_models",
    "load_bop_ground_truth", "evaluation_markdown", "evaluation_to_dict",
]
