"""``velvet fuse DATASET --poses traj.txt --out mesh.ply``: TSDF-fuse a recording that comes with poses."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import time
from pathlib import Path

import numpy as np

from .. import __version__, geometry
from ..datasets import open_dataset
from ..datasets.recorded import read_tum_trajectory
from ..errors import ConfigError, DatasetError
from ..fileio import atomic_write_bytes, atomic_write_json, config_path_for, write_config
from ..tsdf import TSDFConfig, allocate_volume, extract_mesh
from ..tsdf.config import MeshConfig, TrackerConfig
from ..tsdf.pipeline import fuse_views
from ..viz import Recorder
from . import COMMANDS
from ._checks import at_least, check_outputs, positive_finite
from .scan import check_voxel_size

log = logging.getLogger(__name__)

#: Default truncation in voxels (+ in front, - behind), when not given: the TSDFConfig ratio (10 / 6 mm at 2 mm).
TRUNCATION_VOXELS = (5.0, 3.0)
#: Pixel stride and depth percentiles of the automatic box: every 8th pixel of every view, 1-99%.
_AUTO_BOX_STRIDE = 8
_AUTO_BOX_PERCENTILES = (1.0, 99.0)


def register(subparsers, parents) -> None:
    parser = subparsers.add_parser(
        "fuse", parents=parents, help=COMMANDS["fuse"],
        description=(
            "Fuse the depth images of a dataset with known camera poses (TUM trajectory of T_world_camera, or the "
            "dataset's own poses.txt) into a TSDF and write the marching-tetrahedra mesh as PLY (world frame). "
            "The volume covers the observed points (or --box). A JSON report and the resolved config are written "
            "beside the mesh."
        ),
        epilog="example: velvet fuse ch5 --voxel-size 0.03 --out ch5.ply   (a room-sized recording at 3 cm voxels)",
    )
    parser.add_argument("dataset", type=Path, help="dataset folder in velvet's format (see `velvet convert`)")
    parser.add_argument("--poses", type=Path, default=None,
                        help="TUM trajectory 't tx ty tz qx qy qz qw' of T_world_camera, one line per frame in frame "
                             "order (default: the dataset's poses.txt)")
    parser.add_argument("--out", type=Path, required=True, help="mesh to write (.ply)")
    parser.add_argument("--voxel-size", type=float, default=TSDFConfig.voxel_size_m, help="voxel edge, metres")
    parser.add_argument("--truncation", type=float, nargs=2, metavar=("POS", "NEG"), default=None,
                        help=f"truncation in front of / behind the surface, metres (default "
                             f"{TRUNCATION_VOXELS[0]:g} / {TRUNCATION_VOXELS[1]:g} voxels)")
    parser.add_argument("--max-depth", type=float, default=TSDFConfig.depth_max_m,
                        help="ignore depth beyond this, metres")
    parser.add_argument("--box", type=float, nargs=6, metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
                        default=None, help="volume bounds in the world frame, metres (default: the observed points)")
    parser.add_argument("--track", action="store_true", help="refine the poses with the SDF tracker")
    parser.add_argument("--depth-correction", type=Path, default=None,
                        help="correct the depth as the `velvet markers` report (or registration report) of this "
                             "recording measured it (depth self-calibration: scale and offset)")
    parser.add_argument("--smooth", type=int, default=MeshConfig.taubin_iterations, help="Taubin iterations")
    parser.add_argument("--min-component-fraction", type=float, default=0.0,
                        help="also remove connected pieces with fewer faces than this fraction of the largest "
                             "(default 0: a scene's smaller pieces, chairs and cups, are real)")
    parser.add_argument("--fill-holes", action="store_true",
                        help=f"close unobserved holes of up to {MeshConfig.max_hole_vertices} boundary vertices with "
                             "fans (off by default: in a scene they invent surface, and fans over non-planar "
                             "holes intersect the mesh: 1110 intersecting triangles on slambook2 ch5 at 3 cm, 3 "
                             "without)")
    parser.add_argument("--keep-small-components", action="store_true",
                        help=f"keep even specks no larger than {MeshConfig.max_speck_voxels:g} voxels (removed by "
                             "default: stray measurements); the report counts what was removed")
    parser.add_argument("--max-memory-gb", type=float, default=TSDFConfig.max_memory_bytes / 1024**3,
                        help="refuse volumes needing more memory than this")
    parser.set_defaults(func=run)


def _poses(dataset, path: Path | None) -> list[tuple[int, np.ndarray]]:
    if path is None:
        poses = dataset.poses()
        if poses is None:
            raise DatasetError(f"{dataset.root}: no poses.txt; give a trajectory with --poses traj.txt (TUM lines of "
                               "T_world_camera), or scan with markers (`velvet scan`)")
        return [(i, T) for i, T in enumerate(poses) if np.all(np.isfinite(T))]
    if not path.exists():
        raise DatasetError(f"{path}: trajectory file not found")
    _, poses = read_tum_trajectory(path)
    if len(poses) != len(dataset):
        raise DatasetError(f"{path}: {len(poses)} poses for {len(dataset)} frames of {dataset.root}; the trajectory "
                           "needs one line per frame, in frame order")
    return list(enumerate(poses))


def _auto_box(dataset, views, config: TSDFConfig) -> tuple[np.ndarray, np.ndarray]:
    clouds = []
    for index, T in views:
        depth = dataset.read_depth(index)
        depth = np.where((depth >= config.depth_min_m) & (depth <= config.depth_max_m), depth, 0.0)
        clouds.append(geometry.transform_points(T, dataset.camera.backproject_depth(depth, stride=_AUTO_BOX_STRIDE)[0]))
    points = np.concatenate(clouds)
    if len(points) == 0:
        raise DatasetError(f"{dataset.root}: no view has depth within {config.depth_min_m}-{config.depth_max_m} m")
    pad = config.truncation_m
    return (np.percentile(points, _AUTO_BOX_PERCENTILES[0], axis=0) - pad,
            np.percentile(points, _AUTO_BOX_PERCENTILES[1], axis=0) + pad)


def run(args: argparse.Namespace, recorder: Recorder) -> int:
    t_start = time.perf_counter()
    check_voxel_size(args.voxel_size)
    positive_finite(args.max_memory_gb, "--max-memory-gb", unit="(GiB)")
    positive_finite(args.max_depth, "--max-depth", unit="(metres)")
    at_least(args.smooth, "--smooth", 0)
    if not 0.0 <= args.min_component_fraction < 1.0:
        raise ConfigError(f"--min-component-fraction must be in [0, 1), got {args.min_component_fraction}")
    if args.truncation is not None:
        for value in args.truncation:
            positive_finite(value, "--truncation", unit="(metres)")
    if args.box is not None and not all(np.isfinite(args.box)):
        raise ConfigError(f"--box must be six finite numbers (metres), got {args.box}")
    if args.out.suffix.lower() != ".ply":
        raise ConfigError(f"--out {args.out}: only .ply meshes are written")
    report_path = args.out.with_name(args.out.name + ".report.json")
    # the mesh, its report and its config are checked before the fusion, not after it
    check_outputs({"--out": args.out, "the report beside --out": report_path}, with_config=False)
    check_outputs({"the config beside --out": config_path_for(args.out)})
    truncation = args.truncation or (TRUNCATION_VOXELS[0] * args.voxel_size, TRUNCATION_VOXELS[1] * args.voxel_size)
    config = TSDFConfig(voxel_size_m=args.voxel_size, truncation_m=truncation[0], truncation_neg_m=truncation[1],
                        depth_max_m=args.max_depth, max_memory_bytes=int(args.max_memory_gb * 1024**3),
                        tracker=TrackerConfig(enabled=args.track),
                        mesh=MeshConfig(taubin_iterations=args.smooth, close_bottom=False, target_faces=0,
                                        min_component_fraction=args.min_component_fraction,
                                        max_hole_vertices=MeshConfig.max_hole_vertices if args.fill_holes else 0,
                                        max_speck_voxels=0.0 if args.keep_small_components
                                        else MeshConfig.max_speck_voxels))
    dataset = open_dataset(args.dataset)
    correction = None
    if args.depth_correction is not None:
        from ..acquisition.calibration import corrected_dataset, load_depth_correction

        correction = load_depth_correction(args.depth_correction)
        dataset = corrected_dataset(dataset, correction)
    views = _poses(dataset, args.poses)
    if not views:
        raise DatasetError(f"{args.poses or dataset.root / 'poses.txt'}: no finite pose")
    if args.box is not None:
        box_min, box_max = np.array(args.box[:3]), np.array(args.box[3:])
    else:
        box_min, box_max = _auto_box(dataset, views, config)
    volume = allocate_volume(box_min, box_max, config=config, surface="scene")
    log.info("volume %s voxels of %g m over %s .. %s m", volume.dims, config.voxel_size_m,
             np.round(box_min, 3).tolist(), np.round(box_max, 3).tolist())
    fusion = fuse_views(dataset, views, volume, config=config, recorder=recorder)
    result = extract_mesh(volume, config=config.mesh, threads=config.threads)
    mesh = result.mesh.transformed(volume.T_world_volume)
    atomic_write_bytes(args.out, mesh.to_ply_bytes())
    recorder.mesh("world/tsdf/mesh", mesh.vertices, mesh.faces, vertex_colors=mesh.vertex_colors, static=True)
    report = {
        "dataset": str(dataset.root), "poses": str(args.poses or dataset.poses_path), "out": str(args.out),
        "velvet": __version__, "depth_correction": None if correction is None else correction.to_dict(),
        "volume_voxels": list(volume.dims), "box_min_m": box_min, "box_max_m": box_max,
        "views_fused": len(fusion.T_world_camera), "views_skipped": {str(k): v for k, v in fusion.skipped.items()},
        "mesh": {"vertices": len(mesh.vertices), "faces": len(mesh.faces), "raw_faces": result.raw_faces,
                 "components_removed": None if result.components is None else result.components.to_dict(),
                 "holes_filled": result.holes_filled},
        "depth_range": fusion.depth_range,
        "tracking": fusion.tracking_report() if args.track else None,
        "timings_s": dict(fusion.timings_s, **{f"meshing_{k}": v for k, v in result.timings_s.items()},
                          total=time.perf_counter() - t_start),
    }
    atomic_write_json(report_path, report)
    write_config(args.out, dataclasses.asdict(config))
    print(json.dumps({"out": str(args.out), "faces": len(mesh.faces), "views_fused": report["views_fused"],
                      "depth_pixels_dropped": fusion.depth_range.get("below_min", 0)
                      + fusion.depth_range.get("beyond_max", 0), "report": str(report_path)}))
    return 0
