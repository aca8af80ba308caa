"""Score pose estimates (BOP results) against BOP ground truth: recall, precision and BOP's average recall.

Two views of the same estimates:

- **Detections** (the issue's criterion): an estimate is a true positive when it is of an object
  present in the image and its model, projected at the estimated pose, covers the true one: the
  amodal boxes of the projected model points (clipped to the image) overlap with IoU >=
  ``detection_iou``. Estimates are matched greedily in score order, each ground-truth instance at
  most once (a second estimate of it is a false positive). Instances less than
  ``detection_visib_min`` visible are neither required nor counted: an estimate matching one is
  ignored, not a false positive. Recall = true positives / instances at least that visible;
  precision = true positives / (true + false positives). The pose accuracy of the true positives is
  reported separately (ADD-S below ``adds_fraction`` x diameter).
- **BOP 2019 average recall** (AR): for each image and object the ``n`` best-scored estimates
  (``n`` = instances of that object there) are matched greedily by score to the instance they fit
  best under each error threshold; recall over the instances at least ``bop_visib_min`` visible;
  AR_VSD (tau x theta grid), AR_MSSD (fractions of the diameter), AR_MSPD (pixels scaled by image
  width / 640), AR = their mean. Pooled over all instances of all objects, and per object.

Every image of the ground truth is evaluated (an image without results has only misses): a results
CSV cannot list the images where nothing was found.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from ..camera import PinholeCamera
from ..datasets.bop import BopResult, read_bop_model, read_bop_models_info, read_bop_scene
from ..datasets.synth.objects import ObjectSymmetries
from ..errors import VelvetError
from ..mesh import Mesh
from ..progress import track
from .pose_errors import (BOP19_VSD_DELTA_M, BOP19_VSD_TAUS, DEFAULT_SYMMETRY_STEP_FRACTION, SymmetryGroup, add,
                          adds, metric_points, mspd, mssd, symmetry_group, vsd_from_depths)

log = logging.getLogger(__name__)

__all__ = ["EvaluationError", "EvalConfig", "EvalModel", "GtInstance", "GtImage", "PairErrors",
           "EstimateOutcome", "ObjectScores", "RecognitionEvaluation", "evaluate_recognition",
           "load_bop_ground_truth", "load_bop_eval_models", "BopGroundTruth"]

#: BOP 2019 correctness thresholds: VSD theta and MSSD (fraction of the diameter) 0.05 ... 0.50.
BOP19_FRACTION_THRESHOLDS = tuple(round(0.05 * k, 2) for k in range(1, 11))
#: BOP 2019 MSPD thresholds, pixels at an image width of 640 (scaled by width / 640).
BOP19_MSPD_THRESHOLDS_PX = tuple(5.0 * k for k in range(1, 11))
#: Image width the MSPD thresholds are stated for.
BOP19_MSPD_REFERENCE_WIDTH_PX = 640


class EvaluationError(VelvetError):
    """Ground truth, models and results do not fit together (unknown object ids, images, frames)."""


@dataclass(frozen=True)
class EvalConfig:
    """How estimates are scored.

    Attributes:
        detection_iou: an estimate detects an instance when their projected amodal boxes overlap at
            least this much (PASCAL/COCO's 0.5: the right object at the right place).
        detection_visib_min: instances less visible than this are not required (issue 10: 30 %).
        adds_fraction: pose criterion of a true positive: ADD-S below this x diameter (issue 10: 0.1).
        mssd_fraction: the stricter pose criterion also reported: MSSD below this x diameter (ADD-S
            accepts e.g. a box turned a quarter about its long axis: nearest points stay close).
        bop_visib_min: BOP 2019 targets are instances at least this visible (BOP: 10 %).
        vsd_delta_m: VSD misalignment tolerance delta (BOP 2019: 15 mm).
        vsd_taus: VSD tolerances, fractions of the diameter (BOP 2019: 0.05 ... 0.5).
        vsd_thresholds: VSD correctness thresholds theta (BOP 2019: 0.05 ... 0.5).
        mssd_thresholds: MSSD correctness thresholds, fractions of the diameter (BOP 2019).
        mspd_thresholds_px: MSPD thresholds at width 640 (BOP 2019: 5 ... 50 px).
        symmetry_step_fraction: sampling of continuous symmetries (BOP: 1 % of the diameter).
        max_points: errors are measured on at most this many model vertices (evenly strided); None = all.
        with_vsd: compute VSD (renders each pose; needs the test depth images).
        precision_target: the summary reports the largest recall reached at precision >= this when
            estimates are cut at a score threshold (issue 10: 0.95).
    """

    detection_iou: float = 0.5
    detection_visib_min: float = 0.3
    adds_fraction: float = 0.1
    mssd_fraction: float = 0.1
    bop_visib_min: float = 0.1
    vsd_delta_m: float = BOP19_VSD_DELTA_M
    vsd_taus: tuple[float, ...] = BOP19_VSD_TAUS
    vsd_thresholds: tuple[float, ...] = BOP19_FRACTION_THRESHOLDS
    mssd_thresholds: tuple[float, ...] = BOP19_FRACTION_THRESHOLDS
    mspd_thresholds_px: tuple[float, ...] = BOP19_MSPD_THRESHOLDS_PX
    symmetry_step_fraction: float = DEFAULT_SYMMETRY_STEP_FRACTION
    max_points: int | None = 20000
    with_vsd: bool = True
    precision_target: float = 0.95


@dataclass(frozen=True, eq=False)
class EvalModel:
    """An object model the errors are measured with.

    Attributes:
        obj_id: BOP object id.
        name: readable name (e.g. "keg").
        mesh: the model in its frame (the frame of the poses being compared), metres.
        diameter_m: BOP diameter, metres.
        symmetries: shape symmetries in that frame.
    """

    obj_id: int
    name: str
    mesh: Mesh
    diameter_m: float
    symmetries: ObjectSymmetries = field(default_factory=ObjectSymmetries)


@dataclass(frozen=True, eq=False)
class GtInstance:
    """One annotated instance: obj_id, T_camera_object (4, 4) metres, visible fraction in [0, 1]."""

    obj_id: int
    T_camera_object: np.ndarray
    visib_fract: float


@dataclass(frozen=True, eq=False)
class GtImage:
    """One test image.

    Attributes:
        scene_id, im_id: BOP ids.
        camera: intrinsics.
        instances: its annotations.
        depth_m: (H, W) float32 observed depth, metres, 0 = none (for VSD), or None.
    """

    scene_id: int
    im_id: int
    camera: PinholeCamera
    instances: tuple[GtInstance, ...]
    depth_m: np.ndarray | None = None


@dataclass(frozen=True)
class PairErrors:
    """Errors of one estimate against one ground-truth instance of the same object in the same image.

    Attributes:
        gt_index: index of the instance in its image.
        iou: IoU of the projected amodal boxes.
        add_m, adds_m, mssd_m: metres. mspd_px: pixels.
        vsd: one error per tau of the config (empty when VSD is off).
    """

    gt_index: int
    iou: float
    add_m: float
    adds_m: float
    mssd_m: float
    mspd_px: float
    vsd: tuple[float, ...] = ()


@dataclass(frozen=True)
class EstimateOutcome:
    """What became of one estimate.

    Attributes:
        scene_id, im_id, obj_id, score: from the results.
        status: "tp", "fp" or "ignored" (matched an instance below detection_visib_min).
        gt_index: the instance it detected, or -1.
        errors: its errors against that instance (None when unmatched).
        adds_ok: ADD-S below adds_fraction x diameter (false when unmatched).
        mssd_ok: MSSD below mssd_fraction x diameter (false when unmatched).
    """

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    status: str
    gt_index: int = -1
    errors: PairErrors | None = None
    adds_ok: bool = False
    mssd_ok: bool = False


@dataclass(frozen=True)
class ObjectScores:
    """Scores of one object (or of all, obj_id 0).

    Attributes:
        obj_id, name: which object ("all" for the pooled row).
        instances: ground-truth instances at least detection_visib_min visible.
        estimates: estimates of the object (all, before matching).
        true_positives, false_positives, ignored: detection outcomes.
        recall, precision: detection recall and precision (NaN when undefined: no instances / no estimates).
        adds_ok_of_true_positives: fraction of true positives with ADD-S < adds_fraction x diameter.
        recall_adds: instances detected with ADD-S < adds_fraction x diameter / instances.
        mssd_ok_of_true_positives, recall_mssd: the same with MSSD < mssd_fraction x diameter.
        recall_at_precision_target: largest recall over score thresholds with precision >= the target.
        median_adds_m: median ADD-S of the true positives, metres.
        bop_targets: instances at least bop_visib_min visible.
        ar_vsd, ar_mssd, ar_mspd, ar: BOP 2019 average recalls.
    """

    obj_id: int
    name: str
    instances: int
    estimates: int
    true_positives: int
    false_positives: int
    ignored: int
    recall: float
    precision: float
    adds_ok_of_true_positives: float
    recall_adds: float
    mssd_ok_of_true_positives: float
    recall_mssd: float
    recall_at_precision_target: float
    median_adds_m: float
    bop_targets: int
    ar_vsd: float
    ar_mssd: float
    ar_mspd: float
    ar: float


@dataclass(frozen=True)
class RecognitionEvaluation:
    """Everything :func:`evaluate_recognition` measured.

    Attributes:
        config: the config used.
        images: images evaluated.
        per_object: one row per object with instances or estimates, by obj_id.
        overall: all objects pooled (obj_id 0, name "all").
        outcomes: one per estimate, in results order.
        mean_time_s: mean of the results' per-image time over images that report one (NaN if none).
    """

    config: EvalConfig
    images: int
    per_object: tuple[ObjectScores, ...]
    overall: ObjectScores
    outcomes: tuple[EstimateOutcome, ...]
    mean_time_s: float


# ------------------------------------------------------------------------------------------- loading


@dataclass(frozen=True, eq=False)
class BopGroundTruth:
    """The ground truth of a BOP dataset split: images, model folder and object names."""

    images: tuple[GtImage, ...]
    models_dir: Path
    names: dict[int, str]


def _scene_dirs(bop_dir: Path, split: str) -> tuple[list[Path], Path, Path]:
    """(scene folders, models folder, dataset root) of a dataset root or of one scene folder."""
    if (bop_dir / "scene_gt.json").exists():
        root = bop_dir.parent.parent
        return [bop_dir], root / "models", root
    split_dir = bop_dir / split
    if not split_dir.is_dir():
        raise EvaluationError(f"{bop_dir}: neither a BOP scene (no scene_gt.json) nor a BOP dataset with a "
                              f"{split}/ folder; give the dataset root (holds models/ and {split}/) or one scene")
    scenes = sorted(p for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit())
    if not scenes:
        raise EvaluationError(f"{split_dir}: no scene folders (000001, ...)")
    return scenes, bop_dir / "models", bop_dir


def _object_names(root: Path) -> dict[int, str]:
    """Object names from velvet synth's scenes.json, where present."""
    path = root / "scenes.json"
    if not path.exists():
        return {}
    try:
        objects = json.loads(path.read_text()).get("objects", {})
        return {int(k): str(v["name"]) for k, v in objects.items()}
    except (ValueError, KeyError, TypeError, AttributeError):
        log.warning("%s: no readable object names; using obj_<id>", path)
        return {}


def load_bop_ground_truth(bop_dir: str | Path, *, split: str = "test", with_depth: bool = True) -> BopGroundTruth:
    """Read the annotations (and depth images, for VSD) of a BOP dataset split or of one scene folder.

    Instances without scene_gt_info.json statistics count as fully visible (logged).
    """
    bop_dir = Path(bop_dir)
    if not bop_dir.exists():
        raise EvaluationError(f"{bop_dir}: ground truth folder not found")
    scenes, models_dir, root = _scene_dirs(bop_dir, split)
    images = []
    missing_info = 0
    for scene_dir in scenes:
        scene = read_bop_scene(scene_dir)
        if not scene.has_gt:
            raise EvaluationError(f"{scene_dir}: no scene_gt.json; this scene has no ground truth to evaluate against")
        scene_id = int(scene_dir.name)
        for im_id in scene.image_ids:
            instances = []
            for obj in scene.objects(im_id):
                if obj.info is None:
                    missing_info += 1
                visib = 1.0 if obj.info is None else float(obj.info.visib_fract)
                instances.append(GtInstance(obj.obj_id, obj.T_camera_object, visib))
            depth = scene.read_depth(im_id) if with_depth else None
            images.append(GtImage(scene_id, int(im_id), scene.camera(im_id), tuple(instances), depth))
    if missing_info:
        log.warning("%s: %d annotations have no scene_gt_info entry; counted as fully visible", bop_dir, missing_info)
    return BopGroundTruth(tuple(images), models_dir, _object_names(root))


def load_bop_eval_models(models_dir: str | Path, *, names: Mapping[int, str] | None = None) -> dict[int, EvalModel]:
    """The models of a BOP models folder (obj_*.ply + models_info.json with symmetries), keyed by obj_id."""
    models_dir = Path(models_dir)
    infos = read_bop_models_info(models_dir)
    names = names or {}
    out = {}
    for obj_id, info in infos.items():
        mesh = read_bop_model(models_dir, obj_id)
        out[obj_id] = EvalModel(obj_id, names.get(obj_id, f"obj_{obj_id:06d}"), mesh, info.diameter_m,
                                ObjectSymmetries(info.symmetries_continuous, info.symmetries_discrete))
    return out


# ------------------------------------------------------------------------------------------- scoring


def _box(points_camera: np.ndarray, camera: PinholeCamera) -> tuple[float, float, float, float] | None:
    """Amodal box (x0, y0, x1, y1) of projected points in front of the camera, clipped to the image."""
    front = points_camera[points_camera[:, 2] > 1e-6]
    if len(front) == 0:
        return None
    u = camera.fx * front[:, 0] / front[:, 2] + camera.cx
    v = camera.fy * front[:, 1] / front[:, 2] + camera.cy
    x0, x1 = np.clip([u.min(), u.max()], 0.0, camera.width)
    y0, y1 = np.clip([v.min(), v.max()], 0.0, camera.height)
    if x1 <= x0 or y1 <= y0:
        return None
    return float(x0), float(y0), float(x1), float(y1)


def _iou(a, b) -> float:
    if a is None or b is None:
        return 0.0
    w = min(a[2], b[2]) - max(a[0], b[0])
    h = min(a[3], b[3]) - max(a[1], b[1])
    if w <= 0 or h <= 0:
        return 0.0
    inter = w * h
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def _transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


class _ModelCache:
    """Per object: metric points and symmetry group, built once."""

    def __init__(self, models: Mapping[int, EvalModel], config: EvalConfig) -> None:
        self.models = models
        self.config = config
        self._points: dict[int, np.ndarray] = {}
        self._groups: dict[int, SymmetryGroup] = {}

    def points(self, obj_id: int) -> np.ndarray:
        if obj_id not in self._points:
            self._points[obj_id] = metric_points(self.models[obj_id].mesh, max_points=self.config.max_points)
        return self._points[obj_id]

    def group(self, obj_id: int) -> SymmetryGroup:
        if obj_id not in self._groups:
            self._groups[obj_id] = symmetry_group(self.models[obj_id].symmetries, self.points(obj_id),
                                                  step_fraction=self.config.symmetry_step_fraction)
        return self._groups[obj_id]


def _check_ids(images: Sequence[GtImage], results: Sequence[BopResult], models: Mapping[int, EvalModel]) -> None:
    known = ", ".join(str(i) for i in sorted(models)) or "none"
    for image in images:
        for k, inst in enumerate(image.instances):
            if inst.obj_id not in models:
                raise EvaluationError(f"ground truth scene {image.scene_id} image {image.im_id} instance {k}: object "
                                      f"id {inst.obj_id} has no model (models: {known}); add its model or remove it")
    keys = {(im.scene_id, im.im_id) for im in images}
    for index, row in enumerate(results):
        if row.obj_id not in models:
            raise EvaluationError(f"results row {index} (scene {row.scene_id}, image {row.im_id}): object id "
                                  f"{row.obj_id} is not in the ground truth's models ({known}); the results use "
                                  "other object ids than the ground truth")
        if (row.scene_id, row.im_id) not in keys:
            raise EvaluationError(f"results row {index}: scene {row.scene_id} image {row.im_id} is not in the ground "
                                  "truth; are the results for another dataset?")


def _pair_errors(image: GtImage, gt_index: int, row: BopResult, cache: _ModelCache, config: EvalConfig,
                 truth_depth: dict) -> PairErrors:
    inst = image.instances[gt_index]
    model = cache.models[row.obj_id]
    points = cache.points(row.obj_id)
    group = cache.group(row.obj_id)
    T_e, T_g = row.T_camera_object, np.asarray(inst.T_camera_object, dtype=np.float64)
    iou = _iou(_box(_transform(T_e, points), image.camera), _box(_transform(T_g, points), image.camera))
    vsd_errors: tuple[float, ...] = ()
    if config.with_vsd:
        from ..render import mesh_depth

        if image.depth_m is None:
            raise EvaluationError(f"scene {image.scene_id} image {image.im_id}: VSD needs the test depth image; load "
                                  "the ground truth with depth or switch VSD off")
        if gt_index not in truth_depth:
            truth_depth[gt_index] = mesh_depth(model.mesh, image.camera, T_g)[0]
        depth_e = mesh_depth(model.mesh, image.camera, T_e)[0]
        vsd_errors = tuple(float(v) for v in vsd_from_depths(
            image.depth_m, depth_e, truth_depth[gt_index], image.camera, diameter_m=model.diameter_m,
            taus=config.vsd_taus, delta_m=config.vsd_delta_m))
    return PairErrors(gt_index, iou, add(points, T_e, T_g), adds(points, T_e, T_g), mssd(points, T_e, T_g, group),
                      mspd(points, T_e, T_g, group, image.camera), vsd_errors)


def _greedy(order: Sequence[int], candidates: Mapping[int, Sequence[tuple[int, float]]]) -> dict[int, int]:
    """Match estimates (in ``order``) to instances: each takes its best-scoring free candidate.

    ``candidates[e]`` = (instance, goodness) pairs already filtered by the criterion; higher goodness
    first. Returns {estimate: instance}.
    """
    taken: set[int] = set()
    out = {}
    for e in order:
        options = [(g, q) for g, q in candidates.get(e, ()) if g not in taken]
        if options:
            g = max(options, key=lambda gq: gq[1])[0]
            taken.add(g)
            out[e] = g
    return out


def _nan_ratio(a: float, b: float) -> float:
    return float(a) / float(b) if b else math.nan


def _recall_at_precision(scores: list[tuple[float, bool]], instances: int, target: float) -> float:
    """Largest recall over score thresholds with precision >= target.

    ``scores``: (score, is_true_positive) of the counted (not ignored) estimates."""
    if instances == 0:
        return math.nan
    best = 0.0
    tp = fp = 0
    ordered = sorted(scores, key=lambda s: -s[0])
    for k, (score, is_tp) in enumerate(ordered):
        tp += is_tp
        fp += not is_tp
        # a cut can only fall between different scores
        if k + 1 < len(ordered) and ordered[k + 1][0] == score:
            continue
        if tp / (tp + fp) >= target:
            best = max(best, tp / instances)
    return best


def evaluate_recognition(results: Sequence[BopResult], images: Sequence[GtImage], models: Mapping[int, EvalModel], *,
                         config: EvalConfig = EvalConfig()) -> RecognitionEvaluation:
    """Score ``results`` against the ground truth ``images`` with ``models`` (see the module docstring).

    Raises EvaluationError when an object id (in the ground truth or the results) has no model or a
    result names an image the ground truth does not have.
    """
    results = list(results)
    images = list(images)
    _check_ids(images, results, models)
    cache = _ModelCache(models, config)
    by_image: dict[tuple[int, int], list[int]] = {}
    for index, row in enumerate(results):
        by_image.setdefault((row.scene_id, row.im_id), []).append(index)

    outcomes: list[EstimateOutcome | None] = [None] * len(results)
    # per object: detection instances, (score, tp) of counted estimates, ADD-S of TPs, BOP target hit counts
    instances = {i: 0 for i in models}
    bop_targets = {i: 0 for i in models}
    pr_scores: dict[int, list[tuple[float, bool]]] = {i: [] for i in models}
    n_vsd = len(config.vsd_taus) * len(config.vsd_thresholds)
    bop_hits = {i: {"vsd": np.zeros(n_vsd), "mssd": np.zeros(len(config.mssd_thresholds)),
                    "mspd": np.zeros(len(config.mspd_thresholds_px))} for i in models}
    times = {}

    for image in track(images, description="evaluating", total=len(images), unit="image"):
        for inst in image.instances:
            if inst.visib_fract >= config.detection_visib_min:
                instances[inst.obj_id] += 1
            if inst.visib_fract >= config.bop_visib_min:
                bop_targets[inst.obj_id] += 1
        rows = by_image.get((image.scene_id, image.im_id), [])
        for index in rows:
            if results[index].time_s >= 0:
                times[(image.scene_id, image.im_id)] = results[index].time_s
        truth_depth: dict[int, np.ndarray] = {}
        errors: dict[tuple[int, int], PairErrors] = {}
        for index in rows:
            row = results[index]
            for g, inst in enumerate(image.instances):
                if inst.obj_id == row.obj_id:
                    errors[(index, g)] = _pair_errors(image, g, row, cache, config, truth_depth)
        order = sorted(rows, key=lambda i: -results[i].score)

        # detections: IoU-matched, all estimates
        candidates = {e: [(g, errors[(e, g)].iou) for (ee, g) in errors if ee == e
                          and errors[(e, g)].iou >= config.detection_iou] for e in rows}
        matched = _greedy(order, candidates)
        for e in rows:
            row = results[e]
            g = matched.get(e, -1)
            if g < 0:
                outcomes[e] = EstimateOutcome(row.scene_id, row.im_id, row.obj_id, row.score, "fp")
                pr_scores[row.obj_id].append((row.score, False))
                continue
            pair = errors[(e, g)]
            adds_ok = pair.adds_m < config.adds_fraction * models[row.obj_id].diameter_m
            mssd_ok = pair.mssd_m < config.mssd_fraction * models[row.obj_id].diameter_m
            status = "ignored" if image.instances[g].visib_fract < config.detection_visib_min else "tp"
            outcomes[e] = EstimateOutcome(row.scene_id, row.im_id, row.obj_id, row.score, status, g, pair, adds_ok,
                                          mssd_ok)
            if status == "tp":
                pr_scores[row.obj_id].append((row.score, True))

        # BOP 2019: top-n estimates per object, matched per threshold by the error
        for obj_id in {results[e].obj_id for e in rows}:
            n = sum(1 for inst in image.instances if inst.obj_id == obj_id)
            top = [e for e in order if results[e].obj_id == obj_id][:n]
            gts = [g for g, inst in enumerate(image.instances) if inst.obj_id == obj_id]
            diameter = models[obj_id].diameter_m
            scale = image.camera.width / BOP19_MSPD_REFERENCE_WIDTH_PX
            tests = {"mssd": [(lambda p, th=th: p.mssd_m < th * diameter) for th in config.mssd_thresholds],
                     "mspd": [(lambda p, th=th: p.mspd_px < th * scale) for th in config.mspd_thresholds_px]}
            goodness = {"mssd": lambda p: -p.mssd_m, "mspd": lambda p: -p.mspd_px}
            if config.with_vsd:
                tests["vsd"] = [(lambda p, k=k, th=th: p.vsd[k] < th) for k in range(len(config.vsd_taus))
                                for th in config.vsd_thresholds]
            for metric, criteria in tests.items():
                for c, ok in enumerate(criteria):
                    if metric == "vsd":
                        k = c // len(config.vsd_thresholds)
                        quality = (lambda p, k=k: -p.vsd[k])
                    else:
                        quality = goodness[metric]
                    cand = {e: [(g, quality(errors[(e, g)])) for g in gts if ok(errors[(e, g)])] for e in top}
                    for e, g in _greedy(top, cand).items():
                        if image.instances[g].visib_fract >= config.bop_visib_min:
                            bop_hits[obj_id][metric][c] += 1

    outcomes_t = tuple(o for o in outcomes if o is not None)
    names = {i: m.name for i, m in models.items()}

    def scores_of(obj_ids: Iterable[int], obj_id: int, name: str) -> ObjectScores:
        obj_ids = list(obj_ids)
        mine = [o for o in outcomes_t if o.obj_id in obj_ids]
        tp = sum(o.status == "tp" for o in mine)
        fp = sum(o.status == "fp" for o in mine)
        ignored = sum(o.status == "ignored" for o in mine)
        n_inst = sum(instances[i] for i in obj_ids)
        n_bop = sum(bop_targets[i] for i in obj_ids)
        hits_adds = sum(o.status == "tp" and o.adds_ok for o in mine)
        hits_mssd = sum(o.status == "tp" and o.mssd_ok for o in mine)
        tp_adds = [o.errors.adds_m for o in mine if o.status == "tp"]
        ar = {}
        for metric in ("vsd", "mssd", "mspd"):
            if metric == "vsd" and not config.with_vsd:
                ar[metric] = math.nan
                continue
            total = sum(bop_hits[i][metric] for i in obj_ids)
            ar[metric] = float(np.mean(total / n_bop)) if n_bop else math.nan
        parts = [ar[m] for m in ("vsd", "mssd", "mspd") if not math.isnan(ar[m])]
        pooled = [s for i in obj_ids for s in pr_scores[i]]
        return ObjectScores(
            obj_id, name, n_inst, len(mine), tp, fp, ignored, _nan_ratio(tp, n_inst), _nan_ratio(tp, tp + fp),
            _nan_ratio(hits_adds, tp), _nan_ratio(hits_adds, n_inst), _nan_ratio(hits_mssd, tp),
            _nan_ratio(hits_mssd, n_inst),
            _recall_at_precision(pooled, n_inst, config.precision_target),
            float(np.median(tp_adds)) if tp_adds else math.nan, n_bop, ar["vsd"], ar["mssd"], ar["mspd"],
            float(np.mean(parts)) if parts and n_bop else math.nan)

    seen = sorted(i for i in models if instances[i] or bop_targets[i] or any(o.obj_id == i for o in outcomes_t))
    per_object = tuple(scores_of([i], i, names[i]) for i in seen)
    overall = scores_of(seen, 0, "all")
    mean_time = float(np.mean(list(times.values()))) if times else math.nan
    return RecognitionEvaluation(config, len(images), per_object, overall, outcomes_t, mean_time)
