"""Accuracy of scanned models against ground truth, side by side with Open3D, with and without the tracker.

For each built-in synthetic object (sensor model on), one 60-view `synth scan` recording; the views are
registered by the marker graph (single-sequence mode, as `velvet scan` does), then fused three ways on
the same registered frames:

  velvet           TSDF + SDF tracker + marching tetrahedra + clean-up (what `velvet scan` stores)
  velvet_no_track  the same without the tracker (marker poses as they are)
  open3d           Open3D 0.20 VoxelBlockGrid (same voxel size and truncation) + its marching cubes,
                   fed the same frames with depth outside velvet's object box removed (same region)

Every mesh goes into the ground-truth world through the reference marker's true pose (so registration
error counts). Compared on the *observable* surface: ground-truth surface samples that some recorded depth
image sees (within OBSERVED_TOLERANCE_M), above EXCLUDE_BELOW_M (the face on the table and velvet's
closed-on bottom are not observations); accuracy likewise on the mesh samples some recorded depth image
sees (a closed model's unseen underside, extruded down to the support, is a completion: its share is
reported as unobservable_fraction, the accuracy over all samples as accuracy_mean_mm_all_surface).
Metrics: accuracy (mesh -> GT), completeness (observable GT -> mesh), Chamfer = their mean, F-score at 2 mm. Writes JSON (default out/eval_scan.json).

    .venv/bin/python scripts/eval_scan.py [--objects keg ball] [--out out/eval_scan.json]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from velvet import geometry
from velvet.acquisition import build_marker_map
from velvet.datasets import open_dataset
from velvet.datasets.recorded import read_tum_trajectory
from velvet.datasets.synth import SynthConfig, synth_scan
from velvet.datasets.synth.objects import object_names
from velvet.mesh import Mesh
from velvet.tsdf import TSDFConfig
from velvet.tsdf.config import TrackerConfig
from velvet.tsdf.scan import scan_object

REPO = Path(__file__).resolve().parents[1]

#: Surface samples per mesh for the distances.
SAMPLES = 60_000
#: A ground-truth sample is observable when a recorded depth pixel lies within this of its camera depth
#: (3 sigma of the simulated Xtion's axial noise at ~0.7 m, which is ~2 mm).
OBSERVED_TOLERANCE_M = 0.006
#: Compare only above this height over the table: the face on the table is never seen, and velvet closes
#: the bottom with a skirt from the volume's 3 mm clearance down to the plane.
EXCLUDE_BELOW_M = 0.004
#: F-score threshold (the issue's 2 mm).
FSCORE_M = 0.002
SEED = 11
#: The tracker's gain is also measured on deliberately degraded registrations: every view's marker pose
#: moved about the object's centre by up to this much (random directions, magnitudes uniform in [0, max]):
#: the issue's injected errors of up to 1 cm / 2 degrees.
PERTURB_TRANSLATION_M = 0.01
PERTURB_ROTATION_RAD = float(np.deg2rad(2.0))


def _perturbed(views, centre_world, rng):
    T_c = geometry.make_transform(translation=centre_world)
    out = []
    for index, T in views:
        axis, direction = rng.normal(size=(2, 3))
        delta = geometry.from_rotvec(PERTURB_ROTATION_RAD * rng.uniform() * axis / np.linalg.norm(axis),
                                     PERTURB_TRANSLATION_M * rng.uniform() * direction / np.linalg.norm(direction))
        out.append((index, T_c @ delta @ geometry.invert(T_c) @ T))
    return out


def _sample(mesh: Mesh, count: int, rng: np.random.Generator) -> np.ndarray:
    a, b, c = (mesh.vertices[mesh.faces[:, i]] for i in range(3))
    areas = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    faces = rng.choice(len(areas), size=count, p=areas / areas.sum())
    r1, r2 = rng.random((2, count))
    s = np.sqrt(r1)
    return (1 - s)[:, None] * a[faces] + (s * (1 - r2))[:, None] * b[faces] + (s * r2)[:, None] * c[faces]


def _distance_to(mesh: Mesh, points: np.ndarray) -> np.ndarray:
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy().astype(np.float64)


def _observable(points_world: np.ndarray, dataset, poses: np.ndarray) -> np.ndarray:
    camera = dataset.camera
    seen = np.zeros(len(points_world), dtype=bool)
    for i, T in enumerate(poses):
        depth = dataset.read_depth(i)
        p = geometry.transform_points(geometry.invert(T), points_world)
        uv, z = camera.project(p)
        ok = np.isfinite(uv).all(axis=1) & (z > 0)
        u = np.round(uv[ok, 0]).astype(int)
        v = np.round(uv[ok, 1]).astype(int)
        inside = (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
        idx = np.flatnonzero(ok)[inside]
        d = depth[v[inside], u[inside]]
        seen[idx[(d > 0) & (np.abs(d - z[idx]) < OBSERVED_TOLERANCE_M)]] = True
    return seen


def _view_errors_mm(views_T: dict, gt_poses: np.ndarray, T_gt_map: np.ndarray, centre_world: np.ndarray) -> dict:
    """How far each view's pose puts the object: the displacement (mm) of the object-box centre as that
    camera sees it, between the pose used and the true pose (map world -> GT world by the reference marker)."""
    errors = []
    for index, T in views_T.items():
        centre_camera = geometry.transform_points(geometry.invert(T), centre_world[None])
        errors.append(1000 * np.linalg.norm(geometry.transform_points(T_gt_map @ T, centre_camera)
                                            - geometry.transform_points(gt_poses[index], centre_camera)))
    return {"median": float(np.median(errors)), "mean": float(np.mean(errors)), "max": float(np.max(errors))}


def _per_view_errors_mm(views_T: dict, gt_poses, T_gt_map, centre_world) -> dict:
    out = {}
    for index, T in views_T.items():
        centre_camera = geometry.transform_points(geometry.invert(T), centre_world[None])
        out[int(index)] = 1000 * float(np.linalg.norm(geometry.transform_points(T_gt_map @ T, centre_camera)
                                                       - geometry.transform_points(gt_poses[index], centre_camera)))
    return out


def _metrics(mesh_gt_world: Mesh, gt_samples: np.ndarray, mesh_world: Mesh, rng, dataset, gt_poses) -> dict:
    ours = _sample(mesh_world, SAMPLES, rng)
    ours = ours[ours[:, 2] > EXCLUDE_BELOW_M]
    # accuracy on the observable part of the mesh, as completeness is on the observable ground truth: a
    # closed model's unseen underside (extruded down to the support) is a completion, not a measurement
    observable = _observable(ours, dataset, gt_poses)
    unobservable_fraction = float(1.0 - observable.mean())
    accuracy_all = _distance_to(mesh_gt_world, ours)
    ours = ours[observable]
    accuracy = accuracy_all[observable]
    completeness = _distance_to(mesh_world, gt_samples)
    precision = float(np.mean(accuracy < FSCORE_M))
    recall = float(np.mean(completeness < FSCORE_M))
    return {"accuracy_mean_mm": 1000 * float(accuracy.mean()), "accuracy_median_mm": 1000 * float(np.median(accuracy)),
            "completeness_mean_mm": 1000 * float(completeness.mean()),
            "chamfer_mean_mm": 500 * float(accuracy.mean() + completeness.mean()),
            "precision_2mm": precision, "recall_2mm": recall,
            "fscore_2mm": 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0,
            "faces": len(mesh_world.faces), "unobservable_fraction": unobservable_fraction,
            "accuracy_mean_mm_all_surface": 1000 * float(accuracy_all.mean())}


def _open3d_mesh(dataset, views, box, T_world_support, config: TSDFConfig) -> tuple[Mesh, float]:
    import open3d as o3d
    import open3d.core as o3c

    vbg = o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf", "weight", "color"),
                                        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
                                        attr_channels=((1), (1), (3)), voxel_size=config.voxel_size_m,
                                        block_resolution=8, block_count=100000, device=o3c.Device("CPU:0"))
    K = o3c.Tensor(dataset.camera.K, o3c.float64)
    trunc = config.truncation_m / config.voxel_size_m
    T_support_world = geometry.invert(T_world_support)
    t_total = 0.0
    for index, T in views:
        depth_m = dataset.read_depth(index)
        points, vu = dataset.camera.backproject_depth(depth_m)
        p = geometry.transform_points(T_support_world @ T, points)
        inside = np.all((p >= box[0]) & (p <= box[1]), axis=1)
        masked = np.zeros_like(depth_m)
        masked[vu[inside, 0], vu[inside, 1]] = depth_m[vu[inside, 0], vu[inside, 1]]
        depth = o3d.t.geometry.Image(o3c.Tensor(np.round(masked * 1000).astype(np.uint16)))
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(dataset.read_color(index))))
        extrinsic = o3c.Tensor(geometry.invert(T), o3c.float64)
        t0 = time.perf_counter()
        blocks = vbg.compute_unique_block_coordinates(depth, K, extrinsic, 1000.0, config.depth_max_m, trunc)
        vbg.integrate(blocks, depth, color, K, K, extrinsic, 1000.0, config.depth_max_m, trunc)
        t_total += time.perf_counter() - t0
    legacy = vbg.extract_triangle_mesh().to_legacy()
    mesh = Mesh(np.asarray(legacy.vertices), np.asarray(legacy.triangles))
    return mesh, 1000 * t_total / max(len(views), 1)


def evaluate(name: str, work: Path, rng: np.random.Generator) -> dict:
    path = work / name
    synth_scan(path, object_name=name, config=SynthConfig(n_views=60), seed=SEED)
    dataset = open_dataset(path)
    gt_dir = path / "groundtruth"
    _, gt_poses = read_tum_trajectory(gt_dir / "trajectory.txt")
    gt_markers = json.loads((gt_dir / "markers.json").read_text())["markers"]
    mesh_gt = Mesh.load(gt_dir / "object.ply").transformed(np.loadtxt(gt_dir / "T_world_object.txt"))
    t0 = time.perf_counter()
    registration = build_marker_map(dataset)
    t_reg = time.perf_counter() - t0
    T_gt_map = np.array(gt_markers[str(registration.marker_map.reference_id)]["T_world_marker"])
    views = [(v.index, v.T_world_camera) for v in registration.views]
    pose_errors_mm = [1000 * geometry.translation_distance(T_gt_map @ T, gt_poses[i]) for i, T in views]
    pose_errors_deg = [np.rad2deg(geometry.rotation_distance(T_gt_map @ T, gt_poses[i])) for i, T in views]
    gt_samples = _sample(mesh_gt, SAMPLES, rng)
    gt_samples = gt_samples[gt_samples[:, 2] > EXCLUDE_BELOW_M]
    gt_samples = gt_samples[_observable(gt_samples, dataset, gt_poses)]
    out = {"views": len(dataset), "views_registered": len(views),
           "registration_s": t_reg, "registration_error_mm_median": float(np.median(pose_errors_mm)),
           "registration_error_deg_median": float(np.median(pose_errors_deg)),
           "observable_gt_samples": int(len(gt_samples))}
    base = TSDFConfig()
    for label, config in (("velvet", base), ("velvet_no_track", replace(base, tracker=TrackerConfig(enabled=False)))):
        t0 = time.perf_counter()
        result = scan_object(dataset, views, T_world_marker=registration.marker_map.T_world_marker, config=config)
        seconds = time.perf_counter() - t0
        mesh_world = result.mesh.transformed(T_gt_map @ result.T_world_object)
        out[label] = _metrics(mesh_gt, gt_samples, mesh_world, rng, dataset, gt_poses) | {
            "seconds": seconds, "watertight": result.meshing.watertight,
            "integrate_ms_per_view": result.fusion.timings_s["integrate_ms_per_view"]}
        out[label]["timings_s"] = result.timings_s
        if label == "velvet":
            # the stored (planner-ready, decimated) mesh above; the full-resolution one kept beside it
            out["velvet_full_resolution"] = _metrics(mesh_gt, gt_samples,
                                                     result.mesh_full.transformed(T_gt_map @ result.T_world_object),
                                                     rng, dataset, gt_poses)
            out[label]["tracking"] = {k: v for k, v in result.fusion.tracking_report().items() if k != "per_view"}
            box = (result.box_min_support, result.box_max_support)
            refined_poses = result.fusion.T_world_camera
            T_world_support = result.T_world_support
    mesh_o3d, ms = _open3d_mesh(dataset, views, box, T_world_support, base)
    out["open3d"] = _metrics(mesh_gt, gt_samples, mesh_o3d.transformed(T_gt_map), rng, dataset, gt_poses) | {"integrate_ms_per_view": ms}
    out["tracker_gain_chamfer_mm"] = out["velvet_no_track"]["chamfer_mean_mm"] - out["velvet"]["chamfer_mean_mm"]
    centre = geometry.transform_points(T_world_support, ((box[0] + box[1]) / 2)[None])[0]
    out["view_error_at_object_mm"] = {"marker_registration": _view_errors_mm(dict(views), gt_poses, T_gt_map, centre),
                                      "after_tracker": _view_errors_mm(refined_poses, gt_poses, T_gt_map, centre)}
    degraded = _perturbed(views, centre, rng)
    out["perturbed_registration"] = {"translation_mm": 1000 * PERTURB_TRANSLATION_M,
                                     "rotation_deg": float(np.rad2deg(PERTURB_ROTATION_RAD))}
    for label, config in (("velvet", base), ("velvet_no_track", replace(base, tracker=TrackerConfig(enabled=False)))):
        result = scan_object(dataset, degraded, T_world_marker=registration.marker_map.T_world_marker, config=config)
        mesh_world = result.mesh.transformed(T_gt_map @ result.T_world_object)
        out["perturbed_registration"][label] = _metrics(mesh_gt, gt_samples, mesh_world, rng, dataset, gt_poses)
        out["perturbed_registration"][label]["view_error_at_object_mm"] = _view_errors_mm(
            result.fusion.T_world_camera, gt_poses, T_gt_map, centre)
        if label == "velvet":
            before = _per_view_errors_mm(dict(degraded), gt_poses, T_gt_map, centre)
            after = _per_view_errors_mm(result.fusion.T_world_camera, gt_poses, T_gt_map, centre)
            common = sorted(set(before) & set(after))
            change = np.array([after[i] - before[i] for i in common])
            out["perturbed_registration"][label]["views_better_by_0_5mm"] = int(np.sum(change < -0.5))
            out["perturbed_registration"][label]["views_worse_by_0_5mm"] = int(np.sum(change > 0.5))
            out["perturbed_registration"][label]["seconds"] = result.timings_s
        if label == "velvet":
            out["perturbed_registration"][label]["tracking"] = {
                k: v for k, v in result.fusion.tracking_report().items() if k != "per_view"}
    p = out["perturbed_registration"]
    p["tracker_gain_chamfer_mm"] = p["velvet_no_track"]["chamfer_mean_mm"] - p["velvet"]["chamfer_mean_mm"]
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--objects", nargs="*", default=object_names())
    parser.add_argument("--out", type=Path, default=REPO / "out" / "eval_scan.json")
    args = parser.parse_args()
    rng = np.random.default_rng(SEED)
    work = Path(tempfile.mkdtemp(prefix="eval_scan_"))
    results: dict = {"load_average_1_5_15_at_start": list(os.getloadavg()),
                     "stored_mesh_target_faces": TSDFConfig().mesh.target_faces,
                     "voxel_size_m": TSDFConfig.voxel_size_m, "sensor_model": True, "samples": SAMPLES,
                     "fscore_threshold_m": FSCORE_M, "exclude_below_m": EXCLUDE_BELOW_M,
                     "goals": {"chamfer_mean_mm_max": 1.0, "fscore_2mm_min": 0.95}, "objects": {}}
    try:
        for name in args.objects:
            results["objects"][name] = evaluate(name, work, rng)
            r = results["objects"][name]
            print(name, json.dumps({k: {m: round(v, 3) for m, v in r[k].items() if m in ("chamfer_mean_mm", "fscore_2mm",
                                                                                      "accuracy_mean_mm")}
                                    for k in ("velvet", "velvet_no_track", "open3d")}),
                  "perturbed: gain", round(r["perturbed_registration"]["tracker_gain_chamfer_mm"], 3), "mm", flush=True)
            shutil.rmtree(work / name, ignore_errors=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    objs = results["objects"].values()
    results["summary"] = {
        method: {"chamfer_mean_mm": float(np.mean([o[method]["chamfer_mean_mm"] for o in objs])),
                 "fscore_2mm": float(np.mean([o[method]["fscore_2mm"] for o in objs]))}
        for method in ("velvet", "velvet_full_resolution", "velvet_no_track", "open3d")} if results["objects"] else {}
    if results["objects"]:
        results["summary"]["perturbed_registration"] = {
            method: {"chamfer_mean_mm": float(np.mean([o["perturbed_registration"][method]["chamfer_mean_mm"]
                                                       for o in objs])),
                     "fscore_2mm": float(np.mean([o["perturbed_registration"][method]["fscore_2mm"] for o in objs]))}
            for method in ("velvet", "velvet_no_track")}
    results["load_average_1_5_15_at_end"] = list(os.getloadavg())
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(json.dumps(results["summary"], indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
