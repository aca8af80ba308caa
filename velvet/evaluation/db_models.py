"""Score poses of the database's (scanned) models against BOP ground truth made from the generator's models.

A synthetic scan stores its mesh in the scan's own object frame; ``db.model_alignment(name)`` says
where that frame lies in the generator's model frame (``T_model_object``). Ground-truth poses are
moved into the scanned frame (``T_camera_object = T_camera_model @ T_model_object``), so estimates
of the scanned models are compared with the scanned mesh, its diameter and its symmetries (the
database's, or the ground-truth model's moved into the scanned frame when the database has none).
"""

from __future__ import annotations

import logging
from dataclasses import replace
from typing import Mapping, Sequence

import numpy as np

from .. import geometry
from ..datasets.synth.objects import ObjectSymmetries
from .recognition import EvalModel, EvaluationError, GtImage, GtInstance

log = logging.getLogger(__name__)

__all__ = ["db_eval_models", "reframe_ground_truth", "move_symmetries"]


def move_symmetries(symmetries: ObjectSymmetries, T_model_object: np.ndarray) -> ObjectSymmetries:
    """Symmetries given in the model frame, expressed in the object frame (``T_model_object`` (4, 4) metres)."""
    T = np.asarray(T_model_object, dtype=np.float64)
    T_inv = geometry.invert(T)
    continuous = tuple((tuple(float(v) for v in T_inv[:3, :3] @ np.asarray(axis, dtype=np.float64)),
                        tuple(float(v) for v in geometry.transform_points(T_inv, np.asarray(offset)[None])[0]))
                       for axis, offset in symmetries.continuous)
    discrete = tuple(T_inv @ np.asarray(S, dtype=np.float64) @ T for S in symmetries.discrete)
    return ObjectSymmetries(continuous, discrete)


def db_eval_models(db, gt_models: Mapping[int, EvalModel]) -> tuple[dict[int, EvalModel], dict[int, np.ndarray]]:
    """Models from database ``db`` (a :class:`velvet.db.ModelDatabase`) under the ground truth's object ids.

    A database object stands for ground-truth object ``k`` when its model alignment's ``model_name``
    (or, without an alignment, its own name) equals ``gt_models[k].name``; without an alignment its
    frame is taken to be the model's (identity, logged).

    Returns:
        ({obj_id: EvalModel with the scanned mesh, in the scanned frame}, {obj_id: T_model_object (4, 4)}).
    """
    by_name = {m.name: obj_id for obj_id, m in gt_models.items()}
    models: dict[int, EvalModel] = {}
    alignments: dict[int, np.ndarray] = {}
    sources: dict[int, str] = {}
    for name in db.object_names():
        alignment = db.model_alignment(name)
        model_name = alignment.model_name if alignment is not None else name
        obj_id = by_name.get(model_name)
        if obj_id is None:
            log.info("database object %r (%s) is not in the ground truth; not evaluated", name, model_name)
            continue
        if obj_id in models:
            raise EvaluationError(f"{db.path}: objects {sources[obj_id]!r} and {name!r} both stand for ground-truth "
                                  f"object {model_name!r} (id {obj_id}); keep one or evaluate with another database")
        if alignment is None:
            log.warning("%s: object %r has no model alignment; taking its frame as the ground-truth model's",
                        db.path, name)
        T_model_object = np.eye(4) if alignment is None else np.asarray(alignment.T_model_object, dtype=np.float64)
        record = db.get_object(name)
        symmetries = ObjectSymmetries.from_dict(record.symmetries, source=f"{db.path}: {name}")
        if symmetries.is_empty:
            symmetries = move_symmetries(gt_models[obj_id].symmetries, T_model_object)
        models[obj_id] = EvalModel(obj_id, name, record.mesh, float(record.diameter_m), symmetries)
        alignments[obj_id] = T_model_object
        sources[obj_id] = name
    if not models:
        raise EvaluationError(f"{db.path}: no object stands for any ground-truth object "
                              f"({', '.join(sorted(by_name))}); scan them (velvet synth scan, velvet scan) first")
    return models, alignments


def reframe_ground_truth(images: Sequence[GtImage], T_model_object: Mapping[int, np.ndarray]) -> list[GtImage]:
    """Ground-truth poses moved into the scanned frames: T_camera_object = T_camera_model @ T_model_object.

    Instances of objects without an alignment are kept unchanged (the evaluation then reports their
    object id as unknown if it has no model)."""
    out = []
    for image in images:
        instances = tuple(
            GtInstance(i.obj_id, np.asarray(i.T_camera_object) @ T_model_object[i.obj_id], i.visib_fract)
            if i.obj_id in T_model_object else i for i in image.instances)
        out.append(replace(image, instances=instances))
    return out
