"""The evaluation as JSON and as a Markdown table."""

from __future__ import annotations

import math
from dataclasses import asdict

from ..fileio import to_jsonable
from .recognition import ObjectScores, RecognitionEvaluation

__all__ = ["evaluation_to_dict", "evaluation_markdown", "REPORT_FORMAT"]

#: Version of the JSON layout written by :func:`evaluation_to_dict`.
REPORT_FORMAT = 1


def evaluation_to_dict(evaluation: RecognitionEvaluation, *, with_outcomes: bool = True) -> dict:
    """A JSON-able dict (NaN -> null): config, per-object and overall scores, optionally every estimate's outcome."""
    out = {"format": REPORT_FORMAT, "images": evaluation.images, "mean_time_s": evaluation.mean_time_s,
           "overall": asdict(evaluation.overall), "per_object": [asdict(s) for s in evaluation.per_object],
           "config": asdict(evaluation.config)}
    if with_outcomes:
        out["outcomes"] = [asdict(o) for o in evaluation.outcomes]
    return to_jsonable(out)


def _cell(value: float, digits: int = 3) -> str:
    return "–" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def _row(s: ObjectScores) -> str:
    return (f"| {s.name} | {s.obj_id or ''} | {s.instances} | {s.estimates} | {s.true_positives} | "
            f"{s.false_positives} | {_cell(s.recall)} | {_cell(s.precision)} | {_cell(s.recall_at_precision_target)} "
            f"| {_cell(s.adds_ok_of_true_positives)} | {_cell(s.mssd_ok_of_true_positives)} | "
            f"{_cell(s.median_adds_m * 1000.0, 1)} | {_cell(s.ar_vsd)} | "
            f"{_cell(s.ar_mssd)} | {_cell(s.ar_mspd)} | {_cell(s.ar)} |")


def evaluation_markdown(evaluation: RecognitionEvaluation) -> str:
    """One table: a row per object and the pooled row."""
    c = evaluation.config
    header = (f"| object | id | instances ≥{c.detection_visib_min:.0%} visible | estimates | TP | FP | recall | "
              f"precision | recall @ precision ≥{c.precision_target:g} | ADD-S<{c.adds_fraction:g}d of TP | "
              f"MSSD<{c.mssd_fraction:g}d of TP | "
              "median ADD-S mm | AR_VSD | AR_MSSD | AR_MSPD | AR |")
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    lines += [_row(s) for s in evaluation.per_object]
    lines.append(_row(evaluation.overall).replace("| all |", "| **all** |", 1))
    note = (f"\n{evaluation.images} images; TP = projected-box IoU ≥ {c.detection_iou:g} with an instance of the "
            f"object; AR over BOP 2019 thresholds (instances ≥{c.bop_visib_min:.0%} visible).")
    if not math.isnan(evaluation.mean_time_s):
        note += f" Mean time per image (from the results): {evaluation.mean_time_s:.3f} s."
    return "\n".join(lines) + "\n" + note + "\n"
