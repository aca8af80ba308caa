"""``velvet eval recognition RESULTS.csv --gt BOP_DIR``: BOP metrics, recall and precision of pose estimates."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from ..datasets.bop import read_bop_results
from ..fileio import atomic_write_json, atomic_write_text
from ..viz import Recorder
from . import COMMANDS

log = logging.getLogger(__name__)


def register(subparsers, parents) -> None:
    parser = subparsers.add_parser(
        "eval", help=COMMANDS["eval"],
        description="Evaluate results against ground truth.")
    what = parser.add_subparsers(dest="eval_command", metavar="WHAT", required=True)
    recognition = what.add_parser(
        "recognition", parents=parents, help="score a BOP results CSV against a BOP dataset",
        description=(
            "Score pose estimates (a BOP results CSV, as `velvet recognize` writes) against the ground truth of a "
            "BOP dataset (e.g. from `velvet synth clutter`): per object and pooled, detection recall and precision "
            "(a true positive is an estimate whose projected model box overlaps an instance with IoU >= 0.5; "
            "instances under 30 % visible are not required), ADD-S < 0.1 diameter of the true positives, and BOP "
            "2019 average recall over VSD, MSSD and MSPD (symmetry-aware, using models_info.json symmetries). "
            "Prints a Markdown table; writes the full JSON report."))
    recognition.add_argument("results", type=Path, metavar="RESULTS.csv", help="BOP results CSV")
    recognition.add_argument("--gt", type=Path, required=True, metavar="BOP_DIR",
                             help="BOP dataset root (holds models/ and the split folder) or one scene folder")
    recognition.add_argument("--split", default="test", help="split folder of the dataset (default: %(default)s)")
    recognition.add_argument("--models-from-db", type=Path, default=None, metavar="DB",
                             help="the results are poses of this database's (scanned) models: ground truth is moved "
                                  "into their frames with each object's model alignment and errors are measured on "
                                  "the scanned meshes (objects not in the database keep the ground truth's models)")
    recognition.add_argument("--no-vsd", action="store_true", help="skip VSD (no rendering; AR from MSSD and MSPD)")
    recognition.add_argument("--report", type=Path, default=None, metavar="FILE.json",
                             help="JSON report (default: RESULTS.eval.json next to the results)")
    recognition.add_argument("--markdown", type=Path, default=None, metavar="FILE.md",
                             help="also write the table to this file")
    recognition.set_defaults(func=run_recognition)


def run_recognition(args: argparse.Namespace, recorder: Recorder) -> int:
    from ..evaluation import (EvalConfig, evaluate_recognition, evaluation_markdown, evaluation_to_dict,
                              load_bop_eval_models, load_bop_ground_truth)

    config = EvalConfig(with_vsd=not args.no_vsd)
    results = read_bop_results(args.results)
    truth = load_bop_ground_truth(args.gt, split=args.split, with_depth=config.with_vsd)
    models = load_bop_eval_models(truth.models_dir, names=truth.names)
    images = truth.images
    if args.models_from_db is not None:
        from ..db import ModelDatabase
        from ..evaluation.db_models import db_eval_models, reframe_ground_truth

        with ModelDatabase.open(args.models_from_db, create=False, readonly=True) as db:
            db_models, alignments = db_eval_models(db, models)
        images = reframe_ground_truth(images, alignments)
        others = sorted(set(models) - set(db_models))
        if others:
            log.info("objects %s are not in %s: scored with the ground truth's models", others, args.models_from_db)
        models = {**models, **db_models}
    evaluation = evaluate_recognition(results, images, models, config=config)
    report = args.report or args.results.with_name(args.results.name + ".eval.json")
    data = evaluation_to_dict(evaluation)
    data["inputs"] = {"results": str(args.results), "gt": str(args.gt), "split": args.split,
                      "models_from_db": None if args.models_from_db is None else str(args.models_from_db)}
    table = evaluation_markdown(evaluation)
    if args.markdown is not None:
        atomic_write_text(args.markdown, table)
    atomic_write_json(report, data)
    print(table, end="")
    log.info("wrote %s", report)
    return 0
