"""Speed (per stage) and a quick accuracy check of velvet's recogniser on `velvet synth clutter` frames, side by side
with the Open3D baseline (velvet.evaluation.baseline_open3d) on the same frames and models.

Times: wall seconds per stage and "cpu", the process CPU seconds of the call (all threads), which does not grow
with the machine's load (on idle cores the wall time is about that or less); os.getloadavg() is recorded.

Models come from the database's own scans (`velvet synth scan` -> `velvet scan`): each variant's feature graphs are
trained in memory from the stored scan views (the database is not changed). A detection is a true positive when it
names an object of the image and its ADD-S to that instance (poses moved into the scanned object frame with
db.model_alignment) is below 0.1 x diameter; recall counts instances at least 30 % visible.

    .venv/bin/python scripts/bench_recognition.py --clutter out/clutter --db out/velvet.db [--variants sift,orb]
        [--max-images 20] [--baseline] [--out docs/results/bench_recognition.json]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from velvet.datasets import open_dataset
from velvet.datasets.bop import read_bop_scene
from velvet.db import ModelDatabase
from velvet.fileio import atomic_write_json, to_jsonable
from velvet.recognition import ModelLibrary, ObjectModel, RecognitionConfig, TrainingConfig, recognize
from velvet.recognition.config import FeatureConfig
from velvet.recognition.training import scan_training_views, train_feature_model

REPO = Path(__file__).resolve().parents[1]
#: The issue's accuracy criterion: ADD-S below this fraction of the object's diameter.
ADDS_FRACTION = 0.1
#: Instances at least this visible count towards recall (the issue's 30 %).
MIN_VISIBLE_FRACTION = 0.3
#: Points of the database mesh used for ADD-S.
ADDS_POINTS = 2000
VARIANTS = {
    "sift-full": FeatureConfig(detector="sift", image_scale=1.0),
    "sift-half": FeatureConfig(detector="sift", image_scale=0.5),  # the default
    "orb": FeatureConfig(detector="orb"),
}


def frames_of(clutter: Path, max_images: int | None):
    scenes = json.loads((clutter / "scenes.json").read_text())
    names = {int(k): v["name"] for k, v in scenes["objects"].items()}
    out = []
    for scene_dir in sorted((clutter / "test").iterdir()):
        scene = read_bop_scene(scene_dir)
        for im_id in scene.image_ids:
            out.append((int(scene_dir.name), im_id, scene))
    if max_images is not None and len(out) > max_images:
        keep = np.linspace(0, len(out) - 1, max_images).round().astype(int)
        out = [out[i] for i in keep]
    return out, names


def evaluate(result, gt, alignment, points, diameters):
    """(true positives, false positives, found visible instances, visible instances) of one frame."""
    tp = fp = 0
    found = set()
    for d in result.detections:
        ok = False
        for k, (name, T_camera_model, visib) in enumerate(gt):
            if name != d.name or k in found:
                continue
            T_true = T_camera_model @ alignment[name]
            from velvet.evaluation.pose_errors import adds

            if adds(points[name], d.T_camera_object, T_true) < ADDS_FRACTION * diameters[name]:
                ok = True
                found.add(k)
                break
        tp += ok
        fp += not ok
    visible = [k for k, (_, _, v) in enumerate(gt) if v >= MIN_VISIBLE_FRACTION]
    return tp, fp, len([k for k in visible if k in found]), len(visible)


def summarise(per_frame, stage_key="timings_s"):
    stages = sorted({k for f in per_frame for k in f[stage_key]})
    return {k: {"mean": float(np.mean([f[stage_key].get(k, 0) for f in per_frame])),
                "median": float(np.median([f[stage_key].get(k, 0) for f in per_frame])),
                "p90": float(np.percentile([f[stage_key].get(k, 0) for f in per_frame], 90))} for k in stages}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clutter", type=Path, required=True)
    parser.add_argument("--db", type=Path, required=True)
    parser.add_argument("--variants", default="sift-half,sift-full,orb")
    parser.add_argument("--max-images", type=int, default=None)
    parser.add_argument("--baseline", action="store_true", help="also run the Open3D baseline on the same frames")
    parser.add_argument("--baseline-max-images", type=int, default=None,
                        help="run the baseline (~10x slower) on this many of the frames only, spread evenly; "
                             "ours is then also summarised on exactly those frames")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "results" / "bench_recognition.json")
    args = parser.parse_args()
    frames, obj_names = frames_of(args.clutter, args.max_images)
    with ModelDatabase.open(args.db, readonly=True) as db:
        names = db.object_names()
        records = {n: db.get_object(n) for n in names}
        alignment = {n: db.model_alignment(n).T_model_object for n in names}
        model_names = {n: db.model_alignment(n).model_name for n in names}
        views = {n: (db.scan_views(n), db.scans(n)[-1].dataset) for n in names}
    by_model = {v: k for k, v in model_names.items()}
    from velvet.evaluation.pose_errors import metric_points

    points = {n: metric_points(records[n].mesh, max_points=ADDS_POINTS) for n in names}
    diameters = {n: records[n].diameter_m for n in names}
    loaded = []
    for scene_id, im_id, scene in frames:
        frame = scene.frame(im_id)
        gt = [(by_model[obj_names[o.obj_id]], o.T_camera_object,
               o.info.visib_fract if o.info is not None else 1.0) for o in scene.objects(im_id)]
        loaded.append((scene_id, im_id, frame, gt))
    report = {"clutter": str(args.clutter), "db": str(args.db), "frames": len(loaded), "objects": names,
              "criterion": f"ADD-S < {ADDS_FRACTION} diameter; recall over instances >= {MIN_VISIBLE_FRACTION} visible",
              "cpus": os.cpu_count(), "variants": {}}
    for variant in args.variants.split(","):
        features = VARIANTS[variant]
        training = TrainingConfig(features=features)
        t = time.perf_counter()
        models = []
        for n in names:
            scan_views, dataset = views[n]
            fm = train_feature_model(n, records[n].mesh, scan_training_views(open_dataset(dataset), scan_views),
                                     config=training)
            models.append(ObjectModel.build(n, fm, records[n].mesh, symmetries=records[n].symmetries))
        training_s = time.perf_counter() - t
        library = ModelLibrary.build(models)
        config = RecognitionConfig(features=features)
        recognize(loaded[0][2], library, config=config)  # warm-up (numba kernels, open3d)
        load_before = os.getloadavg()
        per_frame, totals = [], np.zeros(4, int)
        for scene_id, im_id, frame, gt in loaded:
            cpu = time.process_time()
            result = recognize(frame, library, config=config)
            cpu = time.process_time() - cpu
            counts = evaluate(result, gt, alignment, points, diameters)
            totals += counts
            per_frame.append({"scene_id": scene_id, "im_id": im_id, "timings_s": {**result.timings_s, "cpu": cpu},
                              "counts": result.counts, "tp": counts[0], "fp": counts[1], "found": counts[2],
                              "visible": counts[3]})
        tp, fp, found, visible = (int(x) for x in totals)
        report["variants"][variant] = {
            "features": to_jsonable(features), "training_s": training_s,
            "nodes": {m.name: m.features.n_nodes for m in models},
            "recall": found / max(visible, 1), "precision": tp / max(tp + fp, 1), "tp": tp, "fp": fp,
            "found": found, "visible_instances": visible, "timings_s": summarise(per_frame),
            "loadavg_before": load_before, "loadavg_after": os.getloadavg(), "per_frame": per_frame}
        print(variant, json.dumps({k: report["variants"][variant][k] for k in ("recall", "precision", "tp", "fp")}),
              {k: round(v["median"], 3) for k, v in report["variants"][variant]["timings_s"].items()},
              os.getloadavg(), flush=True)
    if args.baseline:
        from velvet.evaluation.baseline_open3d import prepare_baseline_models, recognize_open3d

        baseline_models = prepare_baseline_models({n: records[n].mesh for n in names})
        subset = loaded
        if args.baseline_max_images is not None and len(loaded) > args.baseline_max_images:
            subset = [loaded[i] for i in np.linspace(0, len(loaded) - 1, args.baseline_max_images).round().astype(int)]
        chosen = {(s, i) for s, i, _, _ in subset}
        for variant, entry in report["variants"].items():
            same = [f for f in entry["per_frame"] if (f["scene_id"], f["im_id"]) in chosen]
            tp, fp, found, visible = (sum(f[k] for f in same) for k in ("tp", "fp", "found", "visible"))
            entry["on_baseline_frames"] = {"recall": found / max(visible, 1), "precision": tp / max(tp + fp, 1),
                                           "tp": tp, "fp": fp, "timings_s": summarise(same)}
        recognize_open3d(subset[0][2], baseline_models)
        load_before = os.getloadavg()
        per_frame, totals = [], np.zeros(4, int)
        for scene_id, im_id, frame, gt in subset:
            cpu = time.process_time()
            result = recognize_open3d(frame, baseline_models)
            cpu = time.process_time() - cpu
            counts = evaluate(result, gt, alignment, points, diameters)
            totals += counts
            per_frame.append({"scene_id": scene_id, "im_id": im_id, "timings_s": {**result.timings_s, "cpu": cpu},
                              "tp": counts[0],
                              "fp": counts[1], "found": counts[2], "visible": counts[3]})
        tp, fp, found, visible = (int(x) for x in totals)
        report["open3d_baseline"] = {"frames": len(subset), "recall": found / max(visible, 1), "precision": tp / max(tp + fp, 1), "tp": tp,
                                     "fp": fp, "found": found, "visible_instances": visible,
                                     "timings_s": summarise(per_frame), "loadavg_before": load_before,
                                     "loadavg_after": os.getloadavg(), "per_frame": per_frame}
        print("open3d", json.dumps({k: report["open3d_baseline"][k] for k in ("recall", "precision", "tp", "fp")}),
              {k: round(v["median"], 3) for k, v in report["open3d_baseline"]["timings_s"].items()}, flush=True)
    atomic_write_json(args.out, report)


if __name__ == "__main__":
    main()
