"""Benchmark velvet's TSDF against the peers a user would pick instead, side by side in one run.

1. Integration, ms per 640x480 frame, at the same voxel size, the same symmetric truncation (+-10 mm:
   VoxelBlockGrid has one truncation; velvet's default +10 / -6 mm is timed beside it) and 16-bit colour
   and weight for Open3D (the smallest its VoxelBlockGrid stores; velvet keeps 8-bit colour), on the same
   frames: velvet's block-culled dense volume vs Open3D 0.20's VoxelBlockGrid (tensor TSDF), on (a) the
   frames as recorded (table and room in view: Open3D allocates blocks for every valid pixel, velvet works
   only inside the object box) and (b) Open3D given the frames with depth outside the object box removed,
   the crop (back-projection and box test) timed and counted in its time, velvet given the recorded frames
   (its block culling is its crop).
2. Mesh extraction on the same fused volume: velvet's marching tetrahedra vs skimage.measure.marching_cubes
   with its mask of observed voxels (like for like: neither meshes unobserved space; unmasked also timed).
3. Decimation of the scan's full mesh to the stored 20k faces: velvet's quadric edge collapse vs Open3D's
   simplify_quadric_decimation (CPU seconds: the machine is shared).
4. A whole 60-view `velvet scan` (marker detection -> database, planner-ready mesh), wall time in this
   process, with its per-stage timings.
5. Scene fusion on real Kinect frames (slambook2 ch5, 5 views of a room, from ../shared/realdata), at 1 and 3 cm:
   `velvet fuse`'s mesh extraction (marching tetrahedra, then its clean-up: speck removal and Taubin
   smoothing) vs Open3D's VoxelBlockGrid.extract_triangle_mesh on Open3D's own volume of the same frames
   (same voxel, truncation 5 voxels, weight > 0 i.e. observed once, 16-bit weight/colour), alternated,
   wall and CPU seconds; and the self-intersecting triangle pairs of each mesh, counted the way Open3D's
   get_self_intersecting_triangles counts them (velvet.mesh.self_intersecting_pairs: the same test per
   grid cell, exact). `--scene-only` runs just this part.

Timings are the median of repeated runs (the machine is shared: medians and minima are both reported).
Writes JSON (default out/bench_tsdf.json).

    .venv/bin/python scripts/bench_tsdf.py [--dataset DIR] [--out out/bench_tsdf.json] [--scene-only]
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
from velvet.mesh import Mesh
from velvet.tsdf import TSDFConfig, allocate_volume, integrate, integration_pool, marching_tetrahedra
from velvet.tsdf.pipeline import find_object_box, support_frame

REPO = Path(__file__).resolve().parents[1]

#: Repetitions of the mesh extraction (min / median over these).
MESH_REPEATS = 5
#: The real room of part 5 and its intrinsics / depth scale (README of slambook2-kinect).
SCENE = Path(os.environ.get("VELVET_REALDATA", REPO.parent / "shared" / "realdata")) / "slambook2-kinect" / "ch5" / "rgbd"
SCENE_INTRINSICS = ("518", "519", "325.5", "253.5")
SCENE_VOXELS_M = (0.01, 0.03)
#: Alternated repetitions of velvet's extraction and Open3D's per voxel size in part 5.
SCENE_REPEATS = 7
#: Seconds the spinning background process runs before the loaded measurement starts (it gets its core).
BUSY_SETTLE_S = 0.5


def _stats(values_ms) -> dict:
    v = np.asarray(values_ms, dtype=np.float64)
    return {"median_ms": float(np.median(v)), "min_ms": float(v.min()), "mean_ms": float(v.mean()), "n": int(len(v))}


#: Open3D's weight and colour type: 16-bit, the smallest its VoxelBlockGrid integrates (velvet: 8-bit colour).
O3D_WEIGHT_COLOR_DTYPE = None  # set in main() (open3d imported lazily)


def _interleaved_integrate(frames, camera, box, T_world_support, configs, crop=None):
    """Integrate every frame into one velvet volume per entry of ``configs`` ({name: TSDFConfig}) and into
    Open3D's VoxelBlockGrid, rotating which goes first per frame so all see the same load of the shared
    machine; returns ({name: velvet ms per frame}, open3d ms per frame, the last velvet volume)."""
    import open3d as o3d
    import open3d.core as o3c

    config = next(iter(configs.values()))
    trunc_voxels = config.truncation_m / config.voxel_size_m
    vbg = o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf", "weight", "color"),
                                        attr_dtypes=(o3c.float32, O3D_WEIGHT_COLOR_DTYPE, O3D_WEIGHT_COLOR_DTYPE),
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
    crop_ms = []
    for n, (depth_m, color, T) in enumerate(frames):
        image = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(color)))
        extrinsic = o3c.Tensor(geometry.invert(T), o3c.float64)

        def run_open3d():
            t0 = time.perf_counter()
            d = depth_m if crop is None else _mask_to_box(depth_m, camera, T, T_world_support, box)
            depth = o3d.t.geometry.Image(o3c.Tensor(np.round(d * 1000).astype(np.uint16)))
            if crop is not None:
                crop_ms.append(1000 * (time.perf_counter() - t0))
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
    return ours, theirs, volumes[next(iter(configs))], crop_ms


def _integration_results(ours, theirs, crop_ms=()) -> dict:
    out = {"open3d_voxelblockgrid": _stats(theirs)}
    if len(crop_ms):
        out["open3d_crop_included"] = _stats(crop_ms)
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


def _decimation(full, target: int) -> dict:
    """CPU seconds of velvet's and Open3D's quadric decimation of ``full`` to ``target`` faces."""
    from velvet.tsdf.cleanup import _decimate_open3d
    from velvet.tsdf.decimate import quadric_decimate
    from velvet.tsdf.meshing import is_watertight

    t0 = time.process_time()
    v, f, _, _ = quadric_decimate(full.vertices, full.faces, target_faces=target, scale=TSDFConfig.voxel_size_m)
    t1 = time.process_time()
    theirs = _decimate_open3d(full, target_faces=target)
    t2 = time.process_time()
    return {"faces_in": len(full.faces), "target": target,
            "velvet": {"cpu_s": t1 - t0, "faces": len(f), "watertight": is_watertight(Mesh(v, f))},
            "open3d_quadric": {"cpu_s": t2 - t1, "faces": len(theirs.faces), "watertight": is_watertight(theirs)},
            "ratio_cpu": (t1 - t0) / max(t2 - t1, 1e-9), "load_average_1_5_15": list(os.getloadavg())}


def _scene_fusion(work: Path) -> dict:
    """Part 5: velvet fuse's extraction and clean-up vs Open3D's extraction on a real room (see the docstring)."""
    import open3d as o3d
    import open3d.core as o3c

    from velvet.commands.fuse import TRUNCATION_VOXELS, _auto_box, _poses
    from velvet.mesh import self_intersecting_pairs
    from velvet.tsdf.config import MeshConfig
    from velvet.tsdf.meshing import extract_mesh
    from velvet.tsdf.pipeline import fuse_views

    dataset_path = work / "ch5"
    code = velvet_main(["convert", "pairs", str(SCENE), "--out", str(dataset_path), "--intrinsics", *SCENE_INTRINSICS,
                        "--depth-scale", "1000", "--poses", str(SCENE / "pose.txt"), "-q"])
    if code != 0:
        return {"error": f"velvet convert pairs {SCENE} exited {code}"}
    dataset = open_dataset(dataset_path)
    views = _poses(dataset, dataset_path / "poses.txt")
    K = o3c.Tensor(dataset.camera.K, o3c.float64)
    commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    out = {"dataset": str(SCENE), "views": len(views), "repeats": SCENE_REPEATS, "commit": commit, "by_voxel": {}}
    for voxel in SCENE_VOXELS_M:
        # exactly what `velvet fuse --voxel-size VOXEL` does by default (no tracking)
        config = TSDFConfig(voxel_size_m=voxel, truncation_m=TRUNCATION_VOXELS[0] * voxel,
                            truncation_neg_m=TRUNCATION_VOXELS[1] * voxel,
                            tracker=replace(TSDFConfig().tracker, enabled=False),
                            mesh=MeshConfig(close_bottom=False, target_faces=0, min_component_fraction=0.0,
                                            max_hole_vertices=0))
        box_min, box_max = _auto_box(dataset, views, config)
        volume = allocate_volume(box_min, box_max, config=config, surface="scene")
        fuse_views(dataset, views, volume, config=config)
        vbg = o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf", "weight", "color"),
                                            attr_dtypes=(o3c.float32, o3c.uint16, o3c.uint16),
                                            attr_channels=((1), (1), (3)), voxel_size=voxel, block_resolution=8,
                                            block_count=200000, device=o3c.Device("CPU:0"))
        for index, T in views:
            depth = o3d.t.geometry.Image(o3c.Tensor(np.round(dataset.read_depth(index) * 1000).astype(np.uint16)))
            color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(dataset.read_color(index))))
            extrinsic = o3c.Tensor(geometry.invert(T), o3c.float64)
            blocks = vbg.compute_unique_block_coordinates(depth, K, extrinsic, 1000.0, config.depth_max_m,
                                                          float(TRUNCATION_VOXELS[0]))
            vbg.integrate(blocks, depth, color, K, K, extrinsic, 1000.0, config.depth_max_m,
                          float(TRUNCATION_VOXELS[0]))
        extract_mesh(volume, config=config.mesh)  # warm-up (numba cache load / JIT)
        vbg.extract_triangle_mesh(weight_threshold=0.5)
        ours = {"marching_s": [], "cleanup_s": [], "extraction_cpu_s": []}
        theirs = {"extraction_s": [], "extraction_cpu_s": []}
        for _ in range(SCENE_REPEATS):
            c0 = time.process_time()
            result = extract_mesh(volume, config=config.mesh)
            c1 = time.process_time()
            ours["marching_s"].append(result.timings_s["marching"])
            ours["cleanup_s"].append(result.timings_s["cleanup"])
            ours["extraction_cpu_s"].append(c1 - c0)
            t0, c0 = time.perf_counter(), time.process_time()
            o3d_mesh = vbg.extract_triangle_mesh(weight_threshold=0.5)
            theirs["extraction_s"].append(time.perf_counter() - t0)
            theirs["extraction_cpu_s"].append(time.process_time() - c0)
        # velvet's clean-up alone, CPU seconds (the step the issue compares with Open3D's whole extraction)
        from velvet.tsdf.cleanup import remove_components, taubin_smooth
        from velvet.tsdf.marching import marching_tetrahedra

        raw = marching_tetrahedra(volume.sdf, weight=volume.weight, min_weight=config.mesh.min_weight,
                                  voxel_size=volume.voxel_size_m, origin=volume.origin_volume, color=volume.color)
        cleanup_cpu = []
        for _ in range(SCENE_REPEATS):
            c0 = time.process_time()
            cleaned, _ = remove_components(raw, min_fraction=0.0,
                                           max_speck_extent=config.mesh.max_speck_voxels * voxel)
            cleaned = taubin_smooth(cleaned, iterations=config.mesh.taubin_iterations, lam=config.mesh.taubin_lambda,
                                    mu=config.mesh.taubin_mu)
            cleanup_cpu.append(time.process_time() - c0)
        theirs_mesh = Mesh(o3d_mesh.vertex.positions.numpy().astype(np.float64),
                           o3d_mesh.triangle.indices.numpy().astype(np.int64))
        t0 = time.perf_counter()
        intersections = {"velvet_raw_marching_tetrahedra": len(self_intersecting_pairs(raw)),
                         "velvet_fuse_mesh": len(self_intersecting_pairs(result.mesh)),
                         "open3d_extract_triangle_mesh": len(self_intersecting_pairs(theirs_mesh))}
        counting_s = time.perf_counter() - t0
        entry = {
            "volume_voxels": list(volume.dims),
            "faces": {"velvet_raw": len(raw.faces), "velvet_fuse_mesh": len(result.mesh.faces),
                      "open3d": len(theirs_mesh.faces)},
            "velvet": {k: _stats_s(v) for k, v in ours.items()} | {"cleanup_cpu_s": _stats_s(cleanup_cpu)},
            "open3d_voxelblockgrid": {k: _stats_s(v) for k, v in theirs.items()},
            "ratio_cleanup_vs_open3d_extraction_wall_median": float(np.median(ours["cleanup_s"])
                                                                    / np.median(theirs["extraction_s"])),
            "ratio_cleanup_cpu_vs_open3d_extraction_cpu_median": float(np.median(cleanup_cpu)
                                                                       / np.median(theirs["extraction_cpu_s"])),
            "self_intersecting_pairs": intersections, "self_intersection_counting_s": counting_s,
            "load_average_1_5_15": list(os.getloadavg()),
        }
        out["by_voxel"][f"{voxel:g}"] = entry
        print("scene", voxel, json.dumps(entry), flush=True)
    out["cold_start"] = _cold_start_fuse(dataset_path, work, SCENE_VOXELS_M[0])
    print("scene cold start", json.dumps(out["cold_start"]), flush=True)
    return out


def _cold_start_fuse(dataset_path: Path, work: Path, voxel: float) -> dict:
    """`velvet fuse` as a new user meets it: a process with an empty numba cache (every kernel compiles on
    first use) and then the same command again (kernels loaded from the cache), per-stage seconds from
    the fuse report."""
    cache = work / "numba_cache"
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    runs = {}
    for name in ("first_run_empty_numba_cache", "second_run"):
        mesh = work / f"fuse_{name}.ply"
        t0 = time.perf_counter()
        code = subprocess.run([sys.executable, "-m", "velvet.cli", "fuse", str(dataset_path), "--voxel-size",
                               f"{voxel:g}", "--out", str(mesh), "-q"], env=env, capture_output=True).returncode
        wall = time.perf_counter() - t0
        report = json.loads(mesh.with_name(mesh.name + ".report.json").read_text()) if code == 0 else {}
        timings = report.get("timings_s", {})
        runs[name] = {"exit_code": code, "process_wall_s": wall,
                      **{k: timings.get(k) for k in ("integrate", "meshing_marching", "meshing_cleanup", "total")},
                      "load_average_1_5_15": list(os.getloadavg())}
    return {"voxel_size_m": voxel} | runs


def _stats_s(values) -> dict:
    v = np.asarray(values, dtype=np.float64)
    return {"median": float(np.median(v)), "min": float(v.min()), "n": int(len(v))}


def _write_results(out: Path, results: dict) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {out}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", type=Path, default=None, help="a `velvet synth scan` recording (default: make one)")
    parser.add_argument("--object", default="keg")
    parser.add_argument("--integration-only", action="store_true", help="skip the meshing and scan parts")
    parser.add_argument("--scene-only", action="store_true",
                        help="only part 5 (scene fusion on real frames), merged into an existing --out file")
    parser.add_argument("--out", type=Path, default=REPO / "out" / "bench_tsdf.json")
    args = parser.parse_args()
    start_load = list(os.getloadavg())
    work = Path(tempfile.mkdtemp(prefix="bench_tsdf_"))
    if args.scene_only:
        try:
            results = json.loads(args.out.read_text()) if args.out.exists() else {}
            results["scene_fusion"] = _scene_fusion(work) | {"load_average_1_5_15_at_start": start_load,
                                                             "load_average_1_5_15_at_end": list(os.getloadavg())}
            _write_results(args.out, results)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        return 0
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
        global O3D_WEIGHT_COLOR_DTYPE
        import open3d.core as o3c

        O3D_WEIGHT_COLOR_DTYPE = o3c.uint16
        symmetric = replace(config, truncation_neg_m=config.truncation_m)  # Open3D's one truncation
        results: dict = {"load_average_1_5_15_at_start": list(os.getloadavg()), "cpus": os.cpu_count(),
                         "dataset": str(dataset_path), "frames": len(frames), "resolution": [camera.width, camera.height],
                         "voxel_size_m": config.voxel_size_m, "truncation_m": config.truncation_m,
                         "truncation_compared_m": [symmetric.truncation_m, symmetric.truncation_neg_m],
                         "open3d_weight_and_colour_dtype": "uint16", "velvet_colour_dtype": "uint8",
                         "box_min_support_m": box.box_min.tolist(), "box_max_support_m": box.box_max.tolist()}
        variants = {"velvet": symmetric,  # threads chosen per frame from the idle CPUs, Open3D's truncation
                    "velvet_1_thread": replace(symmetric, integration_threads=1),
                    "velvet_default_truncation": config}
        # warm-up (numba cache load / JIT, Open3D kernels)
        _interleaved_integrate(frames[:2], camera, box, T_world_support, variants)
        integration = {}
        # (a) everyone gets the recorded frames; (b) Open3D crops each frame to the box, timed in its figure
        runs = (("recorded_frames", None), ("open3d_cropping_to_the_box", box))
        for name, crop in runs[1:] if args.integration_only else runs:
            ours, theirs, volume, crop_ms = _interleaved_integrate(frames, camera, box, T_world_support, variants,
                                                                   crop=crop)
            integration[name] = _integration_results(ours, theirs, crop_ms) | {
                "load_average_1_5_15": list(os.getloadavg())}
            print(name, json.dumps(integration[name]), flush=True)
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
                           "faces_stored": scan_report.get("metrics", {}).get("mesh", {}).get("faces"),
                           "stages_s": scan_report.get("metrics", {}).get("timings_s"), "goal_s": 10.0,
                           "load_average_1_5_15": list(os.getloadavg())}
        print("scan", json.dumps(results["scan"]), flush=True)
        if code == 0 and scan_report.get("mesh_full"):
            results["decimation"] = _decimation(Mesh.load(scan_report["mesh_full"]),
                                                scan_report["metrics"]["mesh"]["faces"])
            print("decimation", json.dumps(results["decimation"]), flush=True)
        if SCENE.exists():
            results["scene_fusion"] = _scene_fusion(work)
        results["load_average_1_5_15_at_end"] = list(os.getloadavg())
        _write_results(args.out, results)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
