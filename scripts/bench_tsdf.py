"""Benchmark velvet's TSDF against the peers a user would pick instead, side by side in one run.

1. Integration, ms per 640x480 frame, at the same voxel size on the same frames: velvet's block-culled
   dense volume vs Open3D 0.20's VoxelBlockGrid (tensor TSDF), on (a) the frames as recorded (table and
   room in view: Open3D allocates blocks for every valid pixel, velvet works only inside the object box)
   and (b) the same frames with depth outside the object box removed (both see only the object).
2. Mesh extraction on the same fused volume: velvet's marching tetrahedra vs skimage.measure.marching_cubes
   (with and without its mask of observed voxels).
3. A whole 60-view `velvet scan` (marker detection -> database), wall time in this process.

Timings are the median of repeated runs (the machine is shared: medians and minima are both reported).
Writes JSON (default out/bench_tsdf.json).

    .venv/bin/python scripts/bench_tsdf.py [--dataset DIR] [--out out/bench_tsdf.json]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from velvet import geometry
from velvet.cli import main as velvet_main
from velvet.datasets import open_dataset
from velvet.datasets.synth import SynthConfig, synth_scan
from velvet.tsdf import TSDFConfig, allocate_volume, integrate, integration_pool, marching_tetrahedra
from velvet.tsdf.pipeline import find_object_box, support_frame

REPO = Path(__file__).resolve().parents[1]

#: Repetitions of the mesh extraction (min / median over these).
MESH_REPEATS = 5
#: Seconds the spinning background process runs before the loaded measurement starts (it gets its core).
BUSY_SETTLE_S = 0.5


def _stats(values_ms) -> dict:
    v = np.asarray(values_ms, dtype=np.float64)
    return {"median_ms": float(np.median(v)), "min_ms": float(v.min()), "mean_ms": float(v.mean()), "n": int(len(v))}


def _interleaved_integrate(frames, camera, box, T_world_support, configs):
    """Integrate every frame into one velvet volume per entry of ``configs`` ({name: TSDFConfig}) and into
    Open3D's VoxelBlockGrid, rotating which goes first per frame so all see the same load of the shared
    machine; returns ({name: velvet ms per frame}, open3d ms per frame, the last velvet volume)."""
    import open3d as o3d
    import open3d.core as o3c

    config = next(iter(configs.values()))
    trunc_voxels = config.truncation_m / config.voxel_size_m
    vbg = o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf", "weight", "color"),
                                        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
                                        attr_channels=((1), (1), (3)), voxel_size=config.voxel_size_m,
                                        block_resolution=8, block_count=100000, device=o3c.Device("CPU:0"))
    volumes = {name: allocate_volume(box.box_min, box.box_max, config=c, T_world_volume=T_world_support)
               for name, c in configs.items()}
    K = o3c.Tensor(camera.K, o3c.float64)
    # helper threads lent to every frame, as `velvet scan` / `velvet fuse` do
    stack = contextlib.ExitStack()
    pools = {name: stack.enter_context(integration_pool(c)) for name, c in configs.items()}
    ours = {name: [] for name in configs}
    theirs = []
    for n, (depth_m, color, T) in enumerate(frames):
        depth = o3d.t.geometry.Image(o3c.Tensor(np.round(depth_m * 1000).astype(np.uint16)))
        image = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(color)))
        extrinsic = o3c.Tensor(geometry.invert(T), o3c.float64)

        def run_open3d():
            t0 = time.perf_counter()
            blocks = vbg.compute_unique_block_coordinates(depth, K, extrinsic, 1000.0, config.depth_max_m,
                                                          trunc_voxels)
            vbg.integrate(blocks, depth, image, K, K, extrinsic, 1000.0, config.depth_max_m, trunc_voxels)
            theirs.append(1000 * (time.perf_counter() - t0))

        def run_ours(name):
            t0 = time.perf_counter()
            integrate(volumes[name], depth_m, camera, T, config=configs[name], color=color,
                      pool=pools[name])
            ours[name].append(1000 * (time.perf_counter() - t0))

        jobs = [run_open3d] + [lambda name=name: run_ours(name) for name in configs]
        shift = n % len(jobs)
        for job in jobs[shift:] + jobs[:shift]:
            job()
    stack.close()
    return ours, theirs, volumes[next(iter(configs))]


def _integration_results(ours, theirs) -> dict:
    out = {"open3d_voxelblockgrid": _stats(theirs)}
    for name, ms in ours.items():
        out[name] = _stats(ms) | {
            "ratio_median": float(np.median(ms) / np.median(theirs)),
            "ratio_min": float(np.min(ms) / np.min(theirs)),
            "ratio_of_per_frame_times_median": float(np.median(np.array(ms) / np.array(theirs)))}
    return out


def _mask_to_box(depth_m, camera, T_world_camera, T_world_support, box):
    points, vu = camera.backproject_depth(depth_m)
    p = geometry.transform_points(geometry.invert(T_world_support) @ T_world_camera, points)
    inside = np.all((p >= box.box_min) & (p <= box.box_max), axis=1)
    out = np.zeros_like(depth_m)
    out[vu[inside, 0], vu[inside, 1]] = depth_m[vu[inside, 0], vu[inside, 1]]
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", type=Path, default=None, help="a `velvet synth scan` recording (default: make one)")
    parser.add_argument("--object", default="keg")
    parser.add_argument("--integration-only", action="store_true", help="skip the meshing and scan parts")
    parser.add_argument("--out", type=Path, default=REPO / "out" / "bench_tsdf.json")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench_tsdf_"))
    try:
        dataset_path = args.dataset
        if dataset_path is None:
            dataset_path = work / "scan"
            synth_scan(dataset_path, object_name=args.object, config=SynthConfig(n_views=60), seed=2)
        dataset = open_dataset(dataset_path)
        camera = dataset.camera
        _, poses = __import__("velvet.datasets.recorded", fromlist=["x"]).read_tum_trajectory(
            dataset.root / "groundtruth" / "trajectory.txt")
        markers = json.loads((dataset.root / "groundtruth" / "markers.json").read_text())["markers"]
        T_world_marker = {int(k): np.array(v["T_world_marker"]) for k, v in markers.items()}
        config = TSDFConfig()
        T_world_support = support_frame(T_world_marker)
        views = list(enumerate(poses))
        box = find_object_box(dataset, views, T_world_support, marker_centres_support=np.array(
            [geometry.translation_of(geometry.invert(T_world_support) @ T) for T in T_world_marker.values()]),
            config=config)
        frames = [(dataset.read_depth(i), dataset.read_color(i), poses[i]) for i in range(len(dataset))]
        masked = [(_mask_to_box(d, camera, T, T_world_support, box), c, T) for d, c, T in frames]
        results: dict = {"load_average_1_5_15_at_start": list(os.getloadavg()), "cpus": os.cpu_count(),
                         "dataset": str(dataset_path), "frames": len(frames), "resolution": [camera.width, camera.height],
                         "voxel_size_m": config.voxel_size_m, "truncation_m": config.truncation_m,
                         "box_min_support_m": box.box_min.tolist(), "box_max_support_m": box.box_max.tolist()}
        variants = {"velvet": config,  # the default: threads chosen per frame from the idle CPUs
                    "velvet_1_thread": replace(config, integration_threads=1),
                    "velvet_2_threads": replace(config, integration_threads=2)}
        # warm-up (numba cache load / JIT, Open3D kernels)
        _interleaved_integrate(frames[:2], camera, box, T_world_support, variants)
        integration = {}
        runs = (("recorded_frames", frames), ("frames_masked_to_box", masked))
        for name, data in runs[1:] if args.integration_only else runs:
            ours, theirs, volume = _interleaved_integrate(data, camera, box, T_world_support, variants)
            integration[name] = _integration_results(ours, theirs) | {"load_average_1_5_15": list(os.getloadavg())}
            print(name, json.dumps(integration[name]))
        # the same, with the other core kept busy by a spinning process (a loaded machine)
        spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        try:
            time.sleep(BUSY_SETTLE_S)
            ours, theirs, _ = _interleaved_integrate(masked, camera, box, T_world_support, variants)
        finally:
            spinner.kill()
            spinner.wait()
        integration["frames_masked_to_box_other_core_busy"] = _integration_results(ours, theirs) | {
            "load_average_1_5_15": list(os.getloadavg())}
        print("busy", json.dumps(integration["frames_masked_to_box_other_core_busy"]))
        results["integration"] = integration
        if args.integration_only:
            results["load_average_1_5_15_at_end"] = list(os.getloadavg())
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(results, indent=2) + "\n")
            print(f"wrote {args.out}")
            return 0
        results["volume_voxels"] = list(volume.dims)
        # mesh extraction on the fused volume (from the masked run: same as the recorded one inside the box)
        from skimage.measure import marching_cubes

        mt, sk, skm = [], [], []
        observed = volume.weight > 0
        for _ in range(MESH_REPEATS):
            t0 = time.perf_counter()
            mesh = marching_tetrahedra(volume.sdf, weight=volume.weight, voxel_size=volume.voxel_size_m,
                                       origin=volume.origin_volume)
            t1 = time.perf_counter()
            v, f, _, _ = marching_cubes(volume.sdf, level=0.0)
            t2 = time.perf_counter()
            vm, fm, _, _ = marching_cubes(volume.sdf, level=0.0, mask=observed)
            t3 = time.perf_counter()
            mt.append(1000 * (t1 - t0))
            sk.append(1000 * (t2 - t1))
            skm.append(1000 * (t3 - t2))
        results["meshing"] = {"velvet_marching_tetrahedra": _stats(mt) | {"faces": len(mesh.faces)},
                              "skimage_marching_cubes": _stats(sk) | {"faces": len(f)},
                              "skimage_marching_cubes_masked": _stats(skm) | {"faces": len(fm)},
                              "ratio_median_vs_skimage": float(np.median(mt) / np.median(sk)),
                              "ratio_median_vs_skimage_masked": float(np.median(mt) / np.median(skm))}
        print("meshing", json.dumps(results["meshing"]))
        # whole scan, detection -> database
        db = work / "velvet.db"
        t0 = time.perf_counter()
        code = velvet_main(["scan", str(dataset_path), "--name", args.object, "--db", str(db), "--report",
                            str(work / "scan.json"), "-q"])
        wall = time.perf_counter() - t0
        scan_report = json.loads((work / "scan.json").read_text()) if code == 0 else {}
        results["scan"] = {"exit_code": code, "views": len(dataset), "wall_s": wall,
                           "stages_s": scan_report.get("metrics", {}).get("timings_s"), "goal_s": 10.0}
        print("scan", json.dumps(results["scan"]))
        results["load_average_1_5_15_at_end"] = list(os.getloadavg())
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2) + "\n")
        print(f"wrote {args.out}")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
