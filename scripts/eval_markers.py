#!/usr/bin/env python
"""Accuracy of the marker map and of registered views on synthetic recordings (sensor model on),
side by side with the naive baseline (first IPPE solution, no depth, averaging of transforms).

For each seed: a training sequence (`synth markers`) builds the map; a scan of an object among the
same markers (`synth scan --markers-from`) is registered against that fixed map; the scan is also
solved on its own (single-sequence mode). Errors are measured after aligning on the reference marker
(world = reference marker frame): T_truth_world = ground-truth T_world_marker of the reference.

Goals (issue 4): map median position <= 0.5 mm and rotation <= 0.2 deg; registered views median
<= 1 mm and <= 0.2 deg, none beyond 1 cm or 2 deg.

Real-sensor variants (issue 13, "variants"): the same seeds recorded with a depth scale bias, an
offset and/or spatially correlated depth noise (velvet.datasets.synth.sensor options), each solved by
ours (depth self-calibration + noise estimation + edge-fitted corners in the pose), by today's
estimator (the same code with calibrate_depth / estimate_depth_noise / posterior_variance_scaling off
and the detector's refined corners) and by the naive map; the
map NEES (mean over non-reference markers of xi^T Sigma^-1 xi, 6 dof) against its 95 % chi-square band.

    .venv/bin/python scripts/eval_markers.py --out out/eval_markers.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from velvet import geometry
from velvet.acquisition import (AcquisitionConfig, build_marker_map, calibrated_observations, collect_observations,
                               register_views,
                               register_with_map, solve_marker_graph)
from velvet.acquisition.baseline import naive_marker_map, naive_register
from velvet.datasets import open_dataset
from velvet.datasets.synth.generate import SynthConfig, synth_markers, synth_scan
from velvet.fileio import atomic_write_json

#: name -> (depth scale bias, offset m, correlated noise factor) of the real-sensor variants.
VARIANTS = {
    "nominal": (1.0, 0.0, 0.0),
    "scale_1.01": (1.01, 0.0, 0.0),
    "offset_+5mm": (1.0, 0.005, 0.0),
    "correlated_3x": (1.0, 0.0, 3.0),
    "scale_0.98_offset_-5mm_correlated_3x": (0.98, -0.005, 3.0),
    "scale_1.02_offset_+5mm_correlated_3x": (1.02, 0.005, 3.0),
}
#: Today's estimator: the same code with the issue-13 additions switched off (depth calibration, noise
#: estimation, posterior scaling, the edge-fitted corners in the pose). The naive baseline also uses
#: the detector's refined corners: it is what plain OpenCV gives a user.
TODAY = {"calibrate_depth": False, "estimate_depth_noise": False, "posterior_variance_scaling": False,
         "pose_corners": "refined"}
GOALS = {"map_position_median_m": 0.5e-3, "map_rotation_median_deg": 0.2, "view_position_median_m": 1e-3,
         "view_rotation_median_deg": 0.2, "view_position_max_m": 0.01, "view_rotation_max_deg": 2.0}
SCAN_OBJECTS = ("box_tall", "keg", "drum", "ball", "box_flat")


def _errors(estimated: dict[int, np.ndarray], truth: dict[int, np.ndarray], T_truth_world: np.ndarray) -> dict:
    pos = [geometry.translation_distance(T_truth_world @ T, truth[k]) for k, T in estimated.items()]
    rot = [np.degrees(geometry.rotation_distance(T_truth_world @ T, truth[k])) for k, T in estimated.items()]
    return {"position_m": pos, "rotation_deg": rot}


def _summary(errors: list[dict], *, views: bool) -> dict:
    pos = np.concatenate([e["position_m"] for e in errors]) if errors else np.zeros(0)
    rot = np.concatenate([e["rotation_deg"] for e in errors]) if errors else np.zeros(0)
    if not len(pos):
        return {"count": 0}
    out = {"count": int(len(pos)), "position_median_m": float(np.median(pos)), "position_p90_m": float(np.percentile(pos, 90)),
           "position_max_m": float(pos.max()), "rotation_median_deg": float(np.median(rot)),
           "rotation_p90_deg": float(np.percentile(rot, 90)), "rotation_max_deg": float(rot.max())}
    if views:
        out["beyond_1cm_or_2deg"] = int(np.sum((pos > GOALS["view_position_max_m"]) | (rot > GOALS["view_rotation_max_deg"])))
    return out


def _truth(dataset) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    gt = json.loads((dataset.groundtruth_dir / "markers.json").read_text())["markers"]
    markers = {int(k): np.array(v["T_world_marker"]) for k, v in gt.items()}
    cameras = dict(enumerate(dataset.groundtruth_trajectory()))
    return markers, cameras


def evaluate_seed(seed: int, work: Path, *, views: int, synth: SynthConfig, config: AcquisitionConfig,
                  reuse: bool) -> dict:
    train_dir, scan_dir = work / f"train_{seed}", work / f"scan_{seed}"
    obj = SCAN_OBJECTS[seed % len(SCAN_OBJECTS)]
    t0 = time.perf_counter()
    if not (reuse and (train_dir / "camera.json").exists()):
        synth_markers(train_dir, config=replace(synth, n_views=views), seed=seed, overwrite=True)
    if not (reuse and (scan_dir / "camera.json").exists()):
        synth_scan(scan_dir, object_name=obj, config=replace(synth, n_views=views), seed=seed + 1000,
                   markers_from=train_dir, overwrite=True)
    render_s = time.perf_counter() - t0
    train, scan = open_dataset(train_dir), open_dataset(scan_dir)
    markers_true, train_true = _truth(train)
    _, scan_true = _truth(scan)
    dictionary = train.markers.dictionary

    train_calibrated = calibrated_observations(train, config=config)
    train_obs, train_config = train_calibrated.observations, train_calibrated.config
    built = solve_marker_graph(train_obs.observations, frames=train_obs.frames, camera=train.camera,
                               dictionary=dictionary, config=train_config,
                               unregistered=train_obs.unregistered_reasons())
    ref = built.marker_map.reference_id
    T_truth_world = markers_true[ref]
    scan_calibrated = calibrated_observations(scan, config=config)
    scan_obs, scan_config = scan_calibrated.observations, scan_calibrated.config
    registered = register_with_map(scan_obs.observations, built.marker_map, frames=scan_obs.frames,
                                   camera=scan.camera, config=scan_config, unregistered=scan_obs.unregistered_reasons())
    single = solve_marker_graph(scan_obs.observations, frames=scan_obs.frames, camera=scan.camera,
                                dictionary=dictionary, config=replace(scan_config, reference_id=ref),
                                unregistered=scan_obs.unregistered_reasons())

    plain = AcquisitionConfig(**TODAY)
    naive_train_obs = collect_observations(train, config=plain).observations
    naive_markers, naive_train_views = naive_marker_map(naive_train_obs, ref)
    # ablations on the map: what each step buys
    refined_only = [dataclasses.replace(o, candidates=np.stack([o.T_camera_marker] * 2)) for o in train_obs.observations]
    flip_only = [dataclasses.replace(o, candidates=np.stack([o.candidates[o.chosen]] * 2))
                 for o in train_obs.observations]
    ablation = {"depth_flip_choice_only_then_averaging": _errors(naive_marker_map(flip_only, ref)[0], markers_true,
                                                                 T_truth_world),
                "depth_refined_poses_then_averaging": _errors(naive_marker_map(refined_only, ref)[0], markers_true,
                                                              T_truth_world)}
    naive_scan_obs = collect_observations(scan, config=plain).observations
    naive_scan_views = naive_register(naive_scan_obs, naive_markers)
    naive_single_markers, naive_single_views = naive_marker_map(naive_scan_obs, ref)

    ours = {
        "map": _errors(built.marker_map.T_world_marker, markers_true, T_truth_world),
        "training_views": _errors({v.index: v.T_world_camera for v in built.views}, train_true, T_truth_world),
        "scan_views_against_map": _errors({v.index: v.T_world_camera for v in registered.views}, scan_true, T_truth_world),
        "scan_views_single_sequence": _errors({v.index: v.T_world_camera for v in single.views}, scan_true, T_truth_world),
    }
    naive = {
        "map": _errors(naive_markers, markers_true, T_truth_world),
        "training_views": _errors(naive_train_views, train_true, T_truth_world),
        "scan_views_against_map": _errors(naive_scan_views, scan_true, T_truth_world),
        "scan_views_single_sequence": _errors(naive_single_views, scan_true, T_truth_world),
    }
    info = {
        "seed": seed, "object": obj, "render_s": render_s, "reference_id": ref,
        "markers_true": len(markers_true), "markers_mapped": len(built.marker_map.ids),
        "training_frames": len(train), "training_registered": len(built.views),
        "scan_frames": len(scan), "scan_registered": len(registered.views),
        "scan_single_registered": len(single.views),
        "scan_unregistered": {str(k): v for k, v in registered.unregistered.items()},
        "training_unregistered": {str(k): v for k, v in built.unregistered.items()},
        "observations": {"training": len(train_obs.observations), "scan": len(scan_obs.observations),
                         "training_rejected": len(train_obs.rejected), "scan_rejected": len(scan_obs.rejected),
                         "flips_corrected_by_depth": int(sum(o.chosen != 0 for o in train_obs.observations)
                                                         + sum(o.chosen != 0 for o in scan_obs.observations)),
                         "dropped_training": len(built.report["dropped_observations"]),
                         "dropped_scan": len(registered.report["dropped_observations"])},
    }
    return {"info": info, "ours": ours, "naive": naive, "ablation": ablation}


def _nees(marker_map, truth: dict[int, np.ndarray], T_truth_world: np.ndarray) -> list[float]:
    """xi^T Sigma^-1 xi per non-reference marker, xi = Log(T_hat^-1 T_true) in the map frame."""
    out = []
    T_world_truth = geometry.invert(T_truth_world)
    for m, T in marker_map.T_world_marker.items():
        if m == marker_map.reference_id:
            continue
        xi = geometry.log_se3(geometry.invert(T) @ T_world_truth @ truth[m])
        out.append(float(xi @ np.linalg.solve(marker_map.covariance[m], xi)))
    return out


def evaluate_variant(seed: int, work: Path, name: str, *, views: int, synth: SynthConfig, reuse: bool) -> dict:
    """One real-sensor variant of a seed: ours vs today's estimator vs naive, map + training + scan views."""
    scale, offset, correlated = VARIANTS[name]
    synth = replace(synth, sensor=replace(synth.sensor, depth_scale_bias=scale, depth_offset_m=offset,
                                          correlated_noise_sigma_factor=correlated))
    prefix = "" if name == "nominal" else f"{name}_"  # nominal: the recordings of evaluate_seed
    train_dir, scan_dir = work / f"{prefix}train_{seed}", work / f"{prefix}scan_{seed}"
    obj = SCAN_OBJECTS[seed % len(SCAN_OBJECTS)]
    if not ((reuse or name == "nominal") and (train_dir / "camera.json").exists()):
        synth_markers(train_dir, config=replace(synth, n_views=views), seed=seed, overwrite=True)
    if not ((reuse or name == "nominal") and (scan_dir / "camera.json").exists()):
        synth_scan(scan_dir, object_name=obj, config=replace(synth, n_views=views), seed=seed + 1000,
                   markers_from=train_dir, overwrite=True)
    train, scan = open_dataset(train_dir), open_dataset(scan_dir)
    markers_true, train_true = _truth(train)
    _, scan_true = _truth(scan)
    out = {}
    naive_done = False
    for method, config in (("ours", AcquisitionConfig()), ("today", AcquisitionConfig(**TODAY))):
        t0 = time.perf_counter()
        built = build_marker_map(train, config=config)
        registered = register_views(scan, built.marker_map, config=config)
        seconds = time.perf_counter() - t0
        ref = built.marker_map.reference_id
        T_truth_world = markers_true[ref]
        out[method] = {
            "map": _errors(built.marker_map.T_world_marker, markers_true, T_truth_world),
            "training_views": _errors({v.index: v.T_world_camera for v in built.views}, train_true, T_truth_world),
            "scan_views_against_map": _errors({v.index: v.T_world_camera for v in registered.views}, scan_true,
                                              T_truth_world),
            "nees": _nees(built.marker_map, markers_true, T_truth_world),
            "seconds": seconds,
            "depth_calibration": built.report.get("depth_calibration"),
            "scan_depth_calibration": registered.report.get("depth_calibration"),
            "outliers_dropped": len(built.report["graph"]["dropped_observations"]),
        }
        if not naive_done:  # naive: the raw first IPPE solutions, the same whatever the depth
            obs = collect_observations(train, config=AcquisitionConfig(**TODAY))
            naive_markers, naive_views = naive_marker_map(obs.observations, ref)
            scan_obs = collect_observations(scan, config=AcquisitionConfig(**TODAY))
            out["naive"] = {"map": _errors(naive_markers, markers_true, T_truth_world),
                            "training_views": _errors(naive_views, train_true, T_truth_world),
                            "scan_views_against_map": _errors(naive_register(scan_obs.observations, naive_markers),
                                                              scan_true, T_truth_world)}
            naive_done = True
    return out


def _nees_summary(values: list[float]) -> dict:
    from scipy.stats import chi2

    if not values:
        return {"count": 0}
    n = len(values)
    low, high = chi2.ppf([0.025, 0.975], 6 * n) / n
    return {"count": n, "mean": float(np.mean(values)), "expected": 6.0, "band_95": [float(low), float(high)],
            "within_band": bool(low <= np.mean(values) <= high)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("out/eval_markers.json"))
    parser.add_argument("--work", type=Path, default=Path("out/eval_markers_data"), help="where recordings go")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--views", type=int, default=60, help="frames per recording")
    parser.add_argument("--supersampling", type=int, default=None, help="renderer anti-aliasing (default: synth's)")
    parser.add_argument("--reuse", action="store_true", help="reuse recordings already in --work")
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS),
                        help="real-sensor variants to evaluate (none: only the nominal recordings)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    synth = SynthConfig()
    if args.supersampling is not None:
        synth = replace(synth, render=replace(synth.render, supersampling=args.supersampling))
    config = AcquisitionConfig()
    per_seed = [evaluate_seed(s, args.work, views=args.views, synth=synth, config=config, reuse=args.reuse)
                for s in args.seeds]
    result = {"description": __doc__.strip().splitlines()[0], "goals": GOALS, "seeds": args.seeds,
              "views_per_recording": args.views, "sensor_model": "on (velvet.datasets.synth.sensor defaults)",
              "config": config.to_dict(), "per_seed": [r["info"] for r in per_seed]}
    for method in ("ours", "naive"):
        result[method] = {key: _summary([r[method][key] for r in per_seed], views=key != "map")
                          for key in ("map", "training_views", "scan_views_against_map", "scan_views_single_sequence")}
    result["map_ablation"] = {key: _summary([r["ablation"][key] for r in per_seed], views=False)
                              for key in ("depth_flip_choice_only_then_averaging", "depth_refined_poses_then_averaging")}
    result["map_ablation"]["note"] = ("naive = first IPPE solution + averaging; flip choice only = the depth-chosen "
                                      "IPPE solution, unrefined, + averaging; refined = our per-observation poses + "
                                      "averaging; ours = refined poses in the gtsam graph")
    ratios = {}
    for key in result["ours"]:
        o, n = result["ours"][key], result["naive"][key]
        if o.get("count") and n.get("count"):
            ratios[key] = {"position_median": n["position_median_m"] / max(o["position_median_m"], 1e-12),
                           "rotation_median": n["rotation_median_deg"] / max(o["rotation_median_deg"], 1e-12)}
    result["naive_over_ours"] = ratios
    m, v = result["ours"]["map"], result["ours"]["scan_views_against_map"]
    t = result["ours"]["training_views"]
    result["goals_met"] = {
        "map_position_median": m["position_median_m"] <= GOALS["map_position_median_m"],
        "map_rotation_median": m["rotation_median_deg"] <= GOALS["map_rotation_median_deg"],
        "views_position_median": max(v["position_median_m"], t["position_median_m"]) <= GOALS["view_position_median_m"],
        "views_rotation_median": max(v["rotation_median_deg"], t["rotation_median_deg"]) <= GOALS["view_rotation_median_deg"],
        "no_view_beyond_1cm_2deg": v["beyond_1cm_or_2deg"] == 0 and t["beyond_1cm_or_2deg"] == 0,
    }
    variants = {}
    for name in args.variants:
        per = [evaluate_variant(s, args.work, name, views=args.views, synth=synth, reuse=args.reuse) for s in args.seeds]
        entry = {"depth_scale_bias": VARIANTS[name][0], "depth_offset_m": VARIANTS[name][1],
                 "correlated_noise_sigma_factor": VARIANTS[name][2]}
        for method in ("ours", "today", "naive"):
            entry[method] = {key: _summary([r[method][key] for r in per], views=key != "map")
                             for key in ("map", "training_views", "scan_views_against_map")}
            if method != "naive":
                entry[method]["map_nees"] = _nees_summary([x for r in per for x in r[method]["nees"]])
                entry[method]["seconds"] = [r[method]["seconds"] for r in per]
                entry[method]["outliers_dropped"] = [r[method]["outliers_dropped"] for r in per]
        entry["ours"]["depth_calibration"] = [r["ours"]["depth_calibration"] for r in per]
        entry["ours"]["scan_depth_calibration"] = [r["ours"]["scan_depth_calibration"] for r in per]
        m, v = entry["ours"]["map"], entry["ours"]["scan_views_against_map"]
        t, nm = entry["ours"]["training_views"], entry["naive"]["map"]
        entry["goals_met"] = {
            "map_position_median": m["position_median_m"] <= GOALS["map_position_median_m"],
            "map_rotation_median": m["rotation_median_deg"] <= GOALS["map_rotation_median_deg"],
            "views_position_median": max(v["position_median_m"], t["position_median_m"]) <= GOALS["view_position_median_m"],
            "not_worse_than_naive_map": m["position_median_m"] <= nm["position_median_m"]
            and m["rotation_median_deg"] <= nm["rotation_median_deg"],
        }
        variants[name] = entry
    result["variants"] = variants
    result["load_average"] = list(os.getloadavg())
    atomic_write_json(args.out, result)
    print(json.dumps({k: result[k] for k in ("ours", "naive", "map_ablation", "naive_over_ours", "goals_met")}, indent=1))
    for name, entry in variants.items():
        print(name, {m: (round(1000 * entry[m]["map"]["position_median_m"], 3), round(entry[m]["map"]["rotation_median_deg"], 3),
                         round(1000 * entry[m]["scan_views_against_map"]["position_median_m"], 3))
                     for m in ("ours", "today", "naive")}, entry["ours"]["map_nees"].get("mean"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
