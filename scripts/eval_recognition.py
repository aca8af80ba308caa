"""Recognition on the synthetic clutter set (S^I, S^C): velvet's recogniser beside the Open3D baseline.

Data (built with the project's own commands, or reused from --work DIR):

    velvet synth markers --out W/markers;  velvet markers W/markers --out W/map.json
    per object X of the paper's five:  velvet synth scan --object X --markers-from W/markers --out W/scan_X
                                       velvet scan W/scan_X --name X --db W/velvet.db --map W/map.json
    velvet train --db W/velvet.db --all
    velvet synth clutter --out W/clutter            (S^I: 3 observations per object; S^C: 15 scenes = 60 images)

The recognisers see only the database: meshes and feature models from our own scans, never the generator's
meshes. To score their poses (in each scan's object frame) against scene_gt.json (the generator's model
frames), each scan's alignment T_model_object is used: the database's (``db.model_alignment``, schema v2)
when it has one, else computed here from the synthetic ground truth as
``inv(T_gtworld_model) @ T_gtworld_map @ T_map_object`` (the generator's object pose, the marker map fitted
to the true marker poses, the scan report's T_world_object); poses are then scored on the generator's models
(BOP_DIR/models with their symmetries) by velvet.evaluation.

Both recognisers run in this process on the same frames and the same scanned models; their per-frame
results are cached under W/results (delete to re-run). Writes docs/results/eval_recognition.json (recall /
precision for instances >= 30 % visible, ADD-S < 0.1 diameter of the true positives, BOP AR, per-stage
timings, load averages), with "partial" saying what did not run.

    .venv/bin/python scripts/eval_recognition.py [--work DIR] [--quick] [--skip-baseline] [--max-images N]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from velvet import geometry
from velvet.datasets.bop import BopResult, read_bop_results, read_bop_scene, write_bop_results
from velvet.datasets.synth.objects import object_names
from velvet.evaluation import (EvalConfig, evaluate_recognition, evaluation_markdown, evaluation_to_dict,
                               load_bop_eval_models, load_bop_ground_truth)
from velvet.fileio import atomic_write_json, to_jsonable

REPO = Path(__file__).resolve().parents[1]
VELVET = [sys.executable, "-m", "velvet.cli"]
log = logging.getLogger("eval_recognition")

#: Seeds of the data (fixed: the same data on every run).
MARKERS_SEED, SCAN_SEED, CLUTTER_SEED = 1, 7, 3
#: --quick: one S^I observation per object and two S^C scenes (5 + 8 images).
QUICK_ISOLATED, QUICK_SCENES = 1, 2
#: The issue's targets on S^C.
TARGET_RECALL, TARGET_PRECISION, TARGET_ADDS_OK = 0.95, 0.95, 0.95


def _run(cmd: list[str], log_path: Path) -> float:
    """Run a velvet command, appending its output to log_path; returns seconds. Raises on failure."""
    t = time.perf_counter()
    with open(log_path, "a") as out:
        out.write("$ " + " ".join(str(c) for c in cmd) + "\n")
        out.flush()
        status = subprocess.run([str(c) for c in cmd], stdout=out, stderr=subprocess.STDOUT, cwd=REPO).returncode
    if status != 0:
        raise RuntimeError(f"{' '.join(str(c) for c in cmd)} failed with status {status}; see {log_path}")
    return time.perf_counter() - t


def build_data(work: Path, *, quick: bool, objects: list[str]) -> dict:
    """Run the project's commands for whatever is missing in ``work``; returns seconds per step."""
    work.mkdir(parents=True, exist_ok=True)
    log_path = work / "build.log"
    seconds = {}
    if not (work / "markers").exists():
        seconds["synth_markers"] = _run(VELVET + ["synth", "markers", "--out", work / "markers", "--seed",
                                                  MARKERS_SEED, "-q"], log_path)
    if not (work / "map.json").exists():
        seconds["markers"] = _run(VELVET + ["markers", work / "markers", "--out", work / "map.json", "-q"], log_path)
    from velvet.db import ModelDatabase

    for name in objects:
        scan = work / f"scan_{name}"
        if not scan.exists():
            seconds[f"synth_scan_{name}"] = _run(VELVET + ["synth", "scan", "--object", name, "--markers-from",
                                                           work / "markers", "--out", scan, "--seed", SCAN_SEED,
                                                           "-q"], log_path)
        stored = False
        if (work / "velvet.db").exists():
            with ModelDatabase.open(work / "velvet.db", create=False, readonly=True) as db:
                stored = db.has_object(name)
        if not stored or not (work / f"{name}.scan.json").exists():
            seconds[f"scan_{name}"] = _run(VELVET + ["scan", scan, "--name", name, "--db", work / "velvet.db", "--map",
                                                     work / "map.json", "--report", work / f"{name}.scan.json",
                                                     "--replace", "-q"], log_path)
    clutter = work / ("clutter_quick" if quick else "clutter")
    if not clutter.exists():
        extra = ["--isolated", QUICK_ISOLATED, "--scenes", QUICK_SCENES] if quick else []
        seconds["synth_clutter"] = _run(VELVET + ["synth", "clutter", "--out", clutter, "--seed", CLUTTER_SEED, "-q"]
                                        + extra, log_path)
    return seconds


def train_models(work: Path, objects: list[str]) -> dict:
    """`velvet train --db DB --all` when an object lacks a feature model; {} when the command does not exist."""
    from velvet.commands import COMMANDS
    from velvet.db import ModelDatabase

    if "train" not in COMMANDS:
        return {"skipped": "velvet train is not available"}
    with ModelDatabase.open(work / "velvet.db", create=False, readonly=True) as db:
        missing = [n for n in objects if not db.feature_models(n)]
    if not missing:
        return {}
    return {"train": _run(VELVET + ["train", "--db", work / "velvet.db", "--all", "-q"], work / "build.log")}


# ------------------------------------------------------------------------------------- alignment


def _kabsch(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T with T @ source ~= target (least squares, rigid), points (N, 3)."""
    cs, ct = source.mean(0), target.mean(0)
    U, _, Vt = np.linalg.svd((source - cs).T @ (target - ct))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return geometry.make_transform(R, ct - R @ cs)


def _marker_points(T_world_marker: np.ndarray, length_m: float) -> np.ndarray:
    h = length_m / 2
    corners = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], float)
    return geometry.transform_points(np.asarray(T_world_marker, float), corners)


def computed_alignment(work: Path, name: str) -> tuple[np.ndarray, dict]:
    """T_model_object of object ``name``'s scan from the synthetic ground truth (see the module docstring)."""
    scan = work / f"scan_{name}"
    gt_markers = json.loads((scan / "groundtruth" / "markers.json").read_text())["markers"]
    fitted = json.loads((work / "map.json").read_text())["markers"]
    common = sorted(set(gt_markers) & set(fitted), key=int)
    source = np.concatenate([_marker_points(fitted[k]["T_world_marker"], gt_markers[k]["length_m"]) for k in common])
    target = np.concatenate([_marker_points(gt_markers[k]["T_world_marker"], gt_markers[k]["length_m"])
                             for k in common])
    T_gtworld_map = _kabsch(source, target)
    residual = float(np.sqrt(np.mean(np.sum((geometry.transform_points(T_gtworld_map, source) - target) ** 2, 1))))
    T_gtworld_model = np.loadtxt(scan / "groundtruth" / "T_world_object.txt").reshape(4, 4)
    report = json.loads((work / f"{name}.scan.json").read_text())
    T_map_object = np.asarray(_find_key(report, "T_world_object"), dtype=np.float64).reshape(4, 4)
    T_model_object = geometry.invert(T_gtworld_model) @ T_gtworld_map @ T_map_object
    return T_model_object, {"map_fit_rms_m": residual, "markers": len(common)}


def _find_key(data, key):
    if isinstance(data, dict):
        if key in data:
            return data[key]
        for value in data.values():
            found = _find_key(value, key)
            if found is not None:
                return found
    return None


def alignments(work: Path, objects: list[str]) -> tuple[dict[str, np.ndarray], dict]:
    from velvet.db import ModelDatabase

    out, info = {}, {}
    with ModelDatabase.open(work / "velvet.db", create=False, readonly=True) as db:
        for name in objects:
            computed, notes = computed_alignment(work, name)
            stored = db.model_alignment(name) if hasattr(db, "model_alignment") else None
            if stored is not None:
                out[name] = np.asarray(stored.T_model_object, dtype=np.float64)
                delta = geometry.invert(out[name]) @ computed
                notes.update(source="db.model_alignment",
                             computed_minus_stored_m=float(np.linalg.norm(delta[:3, 3])),
                             computed_minus_stored_deg=float(np.degrees(geometry.rotation_angle(delta[:3, :3]))))
            else:
                out[name] = computed
                notes["source"] = "computed from the synthetic ground truth"
            info[name] = notes
    return out, info


# ------------------------------------------------------------------------------------- running


def frames_of(clutter: Path, max_images: int | None) -> list[tuple[int, int, Path]]:
    out = []
    for scene_dir in sorted((clutter / "test").iterdir()):
        scene = read_bop_scene(scene_dir)
        out.extend((int(scene_dir.name), im_id, scene_dir) for im_id in scene.image_ids)
    if max_images is not None and len(out) > max_images:
        keep = np.linspace(0, len(out) - 1, max_images).round().astype(int)
        out = [out[i] for i in keep]
    return out


def run_method(method: str, frames, recognise, obj_ids: dict[str, int], T_model_object: dict[str, np.ndarray],
               cache: Path) -> tuple[list[BopResult], list[dict]]:
    """Run ``recognise(frame) -> RecognitionResult`` on every frame; BOP rows (generator model frames) and
    per-frame timings. Frames already in ``cache`` (CSV + JSON lines) are not run again."""
    cache.mkdir(parents=True, exist_ok=True)
    csv_path, timing_path = cache / f"{method}.csv", cache / f"{method}.timings.jsonl"
    rows = read_bop_results(csv_path) if csv_path.exists() else []
    timings = [json.loads(line) for line in timing_path.read_text().splitlines()] if timing_path.exists() else []
    done = {(t["scene_id"], t["im_id"]) for t in timings}
    scenes: dict[Path, object] = {}
    for k, (scene_id, im_id, scene_dir) in enumerate(frames):
        if (scene_id, im_id) in done:
            continue
        scene = scenes.setdefault(scene_dir, read_bop_scene(scene_dir))
        frame = scene.frame(im_id)
        load_before = os.getloadavg()[0]
        t = time.perf_counter()
        result = recognise(frame)
        wall = time.perf_counter() - t
        for d in result.detections:
            T_camera_model = d.T_camera_object @ geometry.invert(T_model_object[d.name])
            rows.append(BopResult.from_pose(scene_id, im_id, obj_ids[d.name], float(d.score), T_camera_model, wall))
        timings.append({"scene_id": scene_id, "im_id": im_id, "wall_s": wall, "stages_s": result.timings_s,
                        "counts": result.counts, "load1": load_before, "detections": len(result.detections)})
        write_bop_results(csv_path, rows)
        with open(timing_path, "a") as f:
            f.write(json.dumps(to_jsonable(timings[-1])) + "\n")
        log.info("%s %d/%d scene %d image %d: %d detections in %.2f s", method, k + 1, len(frames), scene_id, im_id,
                 len(result.detections), wall)
    wanted = {(s, i) for s, i, _ in frames}
    return ([r for r in rows if (r.scene_id, r.im_id) in wanted],
            [t for t in timings if (t["scene_id"], t["im_id"]) in wanted])


def timing_summary(timings: list[dict]) -> dict:
    if not timings:
        return {}
    stages = sorted({s for t in timings for s in t["stages_s"]})
    per_stage = {s: {"mean": float(np.mean([t["stages_s"].get(s, 0.0) for t in timings])),
                     "median": float(np.median([t["stages_s"].get(s, 0.0) for t in timings]))} for s in stages}
    walls = [t["wall_s"] for t in timings]
    return {"frames": len(timings), "wall_s": {"mean": float(np.mean(walls)), "median": float(np.median(walls)),
                                               "max": float(np.max(walls))},
            "stages_s": per_stage, "load1_during": {"mean": float(np.mean([t["load1"] for t in timings])),
                                                    "max": float(np.max([t["load1"] for t in timings]))}}


def score(rows, gt, models, scene_ids, frame_keys, config) -> dict:
    """Evaluation of the images of ``scene_ids`` that were run (``frame_keys``: (scene_id, im_id))."""
    images = [im for im in gt.images if im.scene_id in scene_ids and (im.scene_id, im.im_id) in frame_keys]
    keys = {(im.scene_id, im.im_id) for im in images}
    evaluation = evaluate_recognition([r for r in rows if (r.scene_id, r.im_id) in keys], images, models,
                                      config=config)
    out = evaluation_to_dict(evaluation, with_outcomes=False)
    out["markdown"] = evaluation_markdown(evaluation)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=REPO / "out" / "eval_recognition",
                        help="where data and cached results live (reused when present)")
    parser.add_argument("--quick", action="store_true", help=f"{QUICK_ISOLATED} S^I observation per object, "
                        f"{QUICK_SCENES} S^C scenes")
    parser.add_argument("--max-images", type=int, default=None, help="evaluate at most this many images (evenly)")
    parser.add_argument("--skip-baseline", action="store_true", help="do not run the Open3D baseline")
    parser.add_argument("--baseline-stride", type=int, default=1,
                        help="run the (slow) baseline on every S^I frame and every N-th S^C frame; velvet is then "
                             "also scored on exactly those frames for the side-by-side")
    parser.add_argument("--skip-ours", action="store_true", help="do not run velvet's recogniser")
    parser.add_argument("--no-vsd", action="store_true", help="skip VSD in the metrics")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "results" / "eval_recognition.json")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")

    args.work = args.work.resolve()  # the velvet commands run from the repository
    objects = object_names()
    partial: list[str] = []
    report: dict = {"script": "scripts/eval_recognition.py", "started": time.strftime("%Y-%m-%d %H:%M:%S"),
                    "quick": args.quick, "work": str(args.work), "max_images": args.max_images,
                    "host": platform.node(), "cpus": os.cpu_count(),
                    "load_average_start": os.getloadavg()}
    report["build_s"] = build_data(args.work, quick=args.quick, objects=objects)
    report["train_s"] = train_models(args.work, objects)
    clutter = args.work / ("clutter_quick" if args.quick else "clutter")
    scenes_json = json.loads((clutter / "scenes.json").read_text())
    obj_ids = {v["name"]: int(k) for k, v in scenes_json["objects"].items()}
    subsets = {"S_I": {s["scene_id"] for s in scenes_json["S_I"]}, "S_C": {s["scene_id"] for s in scenes_json["S_C"]}}
    subsets["all"] = subsets["S_I"] | subsets["S_C"]
    T_model_object, report["alignment"] = alignments(args.work, objects)
    frames = frames_of(clutter, args.max_images)
    report["frames"] = {"count": len(frames), "S_I": sum(s in subsets["S_I"] for s, _, _ in frames),
                        "S_C": sum(s in subsets["S_C"] for s, _, _ in frames)}
    gt = load_bop_ground_truth(clutter, with_depth=not args.no_vsd)
    models = load_bop_eval_models(gt.models_dir, names=gt.names)
    config = EvalConfig(with_vsd=not args.no_vsd)
    report["eval_config"] = config
    cache = args.work / ("results_quick" if args.quick else "results")

    from velvet.db import ModelDatabase

    methods = {}
    if not args.skip_ours:
        try:
            from velvet.recognition import ModelLibrary, RecognitionConfig, load_models, recognize

            with ModelDatabase.open(args.work / "velvet.db", create=False, readonly=True) as db:
                library = ModelLibrary.build(load_models(db, objects))
            recognition_config = RecognitionConfig()
            methods["velvet"] = (lambda frame: recognize(frame, library, config=recognition_config),
                                 {"config": recognition_config})
        except Exception as error:  # the recogniser is being written in parallel: report, do not die
            partial.append(f"velvet recogniser not run: {type(error).__name__}: {error}")
    if not args.skip_baseline:
        from velvet.evaluation.baseline_open3d import Open3DBaselineConfig, prepare_baseline_models, recognize_open3d
        import open3d as o3d

        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)  # RANSAC warns per registration
        baseline_config = Open3DBaselineConfig()
        with ModelDatabase.open(args.work / "velvet.db", create=False, readonly=True) as db:
            meshes = {n: db.get_object(n).mesh for n in objects}
        t = time.perf_counter()
        baseline_models = prepare_baseline_models(meshes, config=baseline_config)
        methods["open3d"] = (lambda frame: recognize_open3d(frame, baseline_models, config=baseline_config),
                             {"config": baseline_config, "model_preparation_s": time.perf_counter() - t})
    s_c_frames = [f for f in frames if f[0] in subsets["S_C"]]
    baseline_frames = [f for f in frames if f[0] in subsets["S_I"]] + s_c_frames[::max(1, args.baseline_stride)]
    report["baseline_frames"] = {"stride_S_C": args.baseline_stride, "count": len(baseline_frames)}
    for method, (recognise, info) in methods.items():
        load_start = os.getloadavg()
        method_frames = baseline_frames if method == "open3d" else frames
        rows, timings = run_method(method, method_frames, recognise, obj_ids, T_model_object, cache)
        result = {"info": info, "load_average_start": load_start, "load_average_end": os.getloadavg(),
                  "timings": timing_summary(timings)}
        run = {(t["scene_id"], t["im_id"]) for t in timings}
        result.update({name: score(rows, gt, models, ids, run, config) for name, ids in subsets.items()
                       if any(s in ids for s, _ in run)})
        report[method] = result
        if method == "open3d" and "velvet" in report and len(baseline_frames) < len(frames):
            # velvet on exactly the baseline's frames, for the side-by-side
            ours, ours_timings = run_method("velvet", baseline_frames, lambda frame: None, obj_ids, T_model_object,
                                            cache)
            run_ours = {(t["scene_id"], t["im_id"]) for t in ours_timings}
            report["velvet_on_baseline_frames"] = {
                "timings": timing_summary(ours_timings),
                **{name: score(ours, gt, models, ids, run_ours, config) for name, ids in subsets.items()
                   if any(s in ids for s, _ in run_ours)}}
        sc = result.get("S_C", {}).get("overall", {})
        result["issue_targets_S_C"] = {
            "recall": sc.get("recall"), "precision": sc.get("precision"),
            "adds_ok_of_true_positives": sc.get("adds_ok_of_true_positives"),
            "met": bool(sc and (sc.get("recall") or 0) >= TARGET_RECALL and (sc.get("precision") or 0) >=
                        TARGET_PRECISION and (sc.get("adds_ok_of_true_positives") or 0) >= TARGET_ADDS_OK)}
        si = result.get("S_I", {}).get("per_object", [])
        result["every_object_found_in_S_I"] = bool(si) and all(o["true_positives"] > 0 for o in si)
        report["partial"] = partial + [f"{m} not run yet" for m in methods if m not in report]
        report["load_average_end"] = os.getloadavg()
        atomic_write_json(args.out, report)  # after every method: a partial result is kept
        print(f"== {method}\n" + result.get("all", {}).get("markdown", ""))
    if "open3d" in report:
        ours = report.get("velvet_on_baseline_frames") or report.get("velvet")
        if ours:
            report["side_by_side"] = {
                subset: {name: {k: data[subset]["overall"][k] for k in
                                ("recall", "precision", "recall_at_precision_target", "adds_ok_of_true_positives",
                                 "ar")} | {"mean_wall_s": data["timings"]["wall_s"]["mean"]}
                         for name, data in (("velvet", ours), ("open3d", report["open3d"])) if subset in data}
                for subset in ("S_I", "S_C", "all")}
    report["partial"] = partial
    report["finished"] = time.strftime("%Y-%m-%d %H:%M:%S")
    report["load_average_end"] = os.getloadavg()
    atomic_write_json(args.out, report)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
