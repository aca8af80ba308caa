"""``velvet scan DATASET --name NAME --db DB``: register, fuse, track, mesh and store an object model."""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import platform
import time
from pathlib import Path

import numpy as np

from .. import __version__
from ..datasets import open_dataset
from ..errors import AcquisitionError, ConfigError, DatabaseError
from ..fileio import StagedOutputs, config_path_for, json_bytes
from ..tsdf import TSDFConfig
from ..tsdf.config import MeshConfig, TrackerConfig
from ..tsdf.scan import scan_object
from ..viz import Recorder
from . import COMMANDS
from ._checks import add_busy_timeout, at_least, busy_timeout, check_outputs, positive_finite

log = logging.getLogger(__name__)


def register(subparsers, parents) -> None:
    parser = subparsers.add_parser(
        "scan", parents=parents, help=COMMANDS["scan"],
        description=(
            "The scan-an-object pipeline: detect the ArUco markers, build the marker map from this recording (or "
            "register against --map), find the object above the marker plane near the markers' centre (or use "
            "--box), fuse the views into a TSDF while the SDF tracker refines each marker pose, mesh it with "
            "marching tetrahedra, clean it up, close the unseen bottom on the table, and store the mesh (object "
            "frame: base centre on the table, z up) with provenance and metrics in the database. Writes a JSON "
            "report (with T_world_object) and the resolved config."
        ),
        epilog="example: velvet scan out/scan --name keg --db out/velvet.db --map out/map.json --mesh-out keg.ply",
    )
    parser.add_argument("dataset", type=Path, help="dataset folder (camera.json, markers.json, color/, depth/)")
    parser.add_argument("--name", required=True, help="object name in the database")
    parser.add_argument("--db", type=Path, required=True, help="model database (created if missing)")
    parser.add_argument("--map", type=Path, default=None,
                        help="fixed marker map (map.json from `velvet markers`); default: build one from this recording")
    parser.add_argument("--mesh-out", type=Path, default=None, help="also write the mesh (object frame) as PLY")
    parser.add_argument("--report", type=Path, default=None,
                        help="JSON report (default: <db folder>/<name>.scan.json)")
    parser.add_argument("--replace", action="store_true", help="replace an object of that name in the database")
    parser.add_argument("--box", type=float, nargs=6, metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
                        default=None, help="volume bounds in the map's world frame (metres; z = 0 is the table)")
    parser.add_argument("--voxel-size", type=float, default=TSDFConfig.voxel_size_m, help="voxel edge, metres")
    parser.add_argument("--no-track", action="store_true", help="fuse the marker poses as they are")
    parser.add_argument("--config", type=Path, default=None,
                        help="acquisition config JSON (AcquisitionConfig fields, e.g. the sensor's depth noise; a "
                             "resolved config a previous run saved also works)")
    parser.add_argument("--no-close-bottom", action="store_true", help="leave the unseen bottom open")
    parser.add_argument("--target-faces", type=int, default=MeshConfig.target_faces,
                        help="faces of the stored (planner-ready) mesh, decimated by quadric edge collapse; the "
                             "full-resolution mesh goes to <name>.full.ply beside the report (0 = store it "
                             "undecimated)")
    parser.add_argument("--max-memory-gb", type=float, default=TSDFConfig.max_memory_bytes / 1024**3,
                        help="refuse volumes needing more memory than this")
    add_busy_timeout(parser)
    parser.set_defaults(func=run)


#: Voxel edges outside this range are a unit mistake (metres given in millimetres or the reverse):
#: 0.1 mm is below any RGB-D sensor's resolution, 0.5 m cannot resolve a graspable object.
VOXEL_SIZE_RANGE_M = (1e-4, 0.5)
#: Reserve in the staged report for what is known only after the database write (scan id, timings), bytes.
REPORT_RESERVE_BYTES = 512


def check_voxel_size(value: float) -> float:
    """``--voxel-size`` if finite and within :data:`VOXEL_SIZE_RANGE_M`, else ConfigError."""
    positive_finite(value, "--voxel-size", unit="(metres)")
    low, high = VOXEL_SIZE_RANGE_M
    if not low <= value <= high:
        raise ConfigError(f"--voxel-size {value:g} m is outside {low:g}-{high:g} m; the voxel edge is in metres "
                          f"(e.g. 0.002 for 2 mm)")
    return value


def _config(args) -> TSDFConfig:
    check_voxel_size(args.voxel_size)
    positive_finite(args.max_memory_gb, "--max-memory-gb", unit="(GiB)")
    at_least(args.target_faces, "--target-faces", 0)
    scale = args.voxel_size / TSDFConfig.voxel_size_m
    return TSDFConfig(voxel_size_m=args.voxel_size, truncation_m=TSDFConfig.truncation_m * scale,
                      truncation_neg_m=TSDFConfig.truncation_neg_m * scale,
                      max_memory_bytes=int(args.max_memory_gb * 1024**3),
                      tracker=TrackerConfig(enabled=not args.no_track),
                      mesh=MeshConfig(target_faces=args.target_faces, close_bottom=not args.no_close_bottom))


def _versions() -> dict:
    # from the installed metadata: importing open3d only for its version took 0.7 s of every scan
    from importlib.metadata import PackageNotFoundError, version

    def installed(*distributions: str) -> str | None:
        for distribution in distributions:
            try:
                return version(distribution)
            except PackageNotFoundError:
                continue
        return None

    return {"velvet": __version__, "numpy": np.__version__, "numba": installed("numba"),
            "open3d": installed("open3d", "open3d-cpu"), "python": platform.python_version()}


def synthetic_model_alignment(dataset, *, reference_id: int, T_world_object: np.ndarray):
    """For a synthetic recording (with groundtruth/), the scanned object frame in the generator's model frame.

    Evaluation metadata only, so that detections with scanned models can be scored against the
    generator's ground truth (scene_gt.json); the scan itself never reads groundtruth/. The map's world
    frame is the reference marker's frame: T_model_object = inv(T_gt_model) @ T_gt_reference @ T_world_object.
    None for real recordings or when the ground truth lacks the object or the reference marker.
    """
    from ..db import ModelAlignment

    gt = dataset.root / "groundtruth"
    try:
        scene = json.loads((gt / "scene.json").read_text())
        markers = json.loads((gt / "markers.json").read_text())["markers"]
        T_gt_model = np.loadtxt(gt / "T_world_object.txt").reshape(4, 4)
        T_gt_reference = np.asarray(markers[str(reference_id)]["T_world_marker"], dtype=float).reshape(4, 4)
        model_name = str(scene["object"])
    except (OSError, KeyError, TypeError, ValueError):
        return None
    T_model_object = np.linalg.inv(T_gt_model) @ T_gt_reference @ T_world_object
    log.info("synthetic recording: scanned frame of %r is %.1f mm from the generator's model frame", model_name,
             1000 * float(np.linalg.norm(T_model_object[:3, 3])))
    return ModelAlignment(model_name, T_model_object)


def full_mesh_path(report_path: Path, name: str) -> Path:
    """Where the full-resolution mesh goes: ``<name>.full.ply`` beside the report."""
    return report_path.with_name(f"{name}.full.ply")


def run(args: argparse.Namespace, recorder: Recorder) -> int:
    from ..acquisition import AcquisitionConfig, MarkerMap, build_marker_map, register_views
    from ..db import ModelDatabase, validate_name

    t_start = time.perf_counter()
    name = validate_name(args.name)
    config = _config(args)
    timeout_s = busy_timeout(args)
    report_path = args.report or args.db.resolve().parent / f"{name}.scan.json"
    full_path = full_mesh_path(report_path, name)
    # all outputs checked before minutes of work, and none of them may be the database
    check_outputs({"--mesh-out": args.mesh_out, "--report": report_path,
                   "the config beside the report": config_path_for(report_path),
                   "the full-resolution mesh beside the report": full_path}, db=args.db)
    if args.mesh_out is not None and args.mesh_out.suffix.lower() != ".ply":
        raise ConfigError(f"--mesh-out {args.mesh_out}: the mesh is written as PLY; give a file name ending in .ply")
    dataset = open_dataset(args.dataset)
    # refuse a duplicate name before any work (and again, atomically, when storing)
    if args.db.exists() and not args.replace:
        with ModelDatabase.open(args.db, create=False, readonly=True) as db:
            if db.has_object(name):
                raise DatabaseError(f"{args.db}: an object named {name!r} is already stored; pass --replace to "
                                    "replace it (its scans, features and grasps go with it) or choose another --name")
    acquisition_config = AcquisitionConfig.load(args.config) if args.config is not None else AcquisitionConfig()
    t0 = time.perf_counter()
    if args.map is not None:
        registration = register_views(dataset, MarkerMap.load(args.map), config=acquisition_config, recorder=recorder)
    else:
        registration = build_marker_map(dataset, config=acquisition_config, recorder=recorder)
    t_registration = time.perf_counter() - t0
    if not registration.views:
        reasons = "; ".join(f"frame {k}: {v}" for k, v in list(sorted(registration.unregistered.items()))[:3])
        raise AcquisitionError(f"{dataset.root}: no view could be registered ({reasons}); check markers.json and that "
                               "the markers are visible" + (f" and belong to {args.map}" if args.map else ""))
    views = [(v.index, v.T_world_camera) for v in registration.views]
    box = None if args.box is None else (np.array(args.box[:3]), np.array(args.box[3:]))
    # fuse the depth the poses were computed with (the recording's depth self-calibration)
    result = scan_object(registration.corrected_dataset(dataset), views,
                         T_world_marker=registration.marker_map.T_world_marker, config=config,
                         box_world=box, recorder=recorder, name=name)
    metrics = result.metrics()
    decimated = result.mesh_full is not None and result.mesh_full is not result.mesh
    if decimated:
        full_bytes = result.mesh_full.to_ply_bytes()
        metrics["mesh"]["full_resolution"].update(path=str(full_path),
                                                  sha256=hashlib.sha256(full_bytes).hexdigest())
    metrics["views_registered"] = len(registration.views)
    metrics["views_unregistered"] = {str(k): v for k, v in sorted(registration.unregistered.items())}
    metrics["timings_s"] = dict(metrics["timings_s"], registration=t_registration)
    provenance = {"source": "velvet scan", "dataset": str(dataset.root.resolve()),
                  "map": None if args.map is None else str(args.map.resolve()),
                  "T_world_object": result.T_world_object, "versions": _versions()}
    config_dict = {"tsdf": dataclasses.asdict(config), "acquisition": dataclasses.asdict(acquisition_config)}
    t_db = time.perf_counter()
    report = {"name": name, "db": str(args.db), "scan_id": None, "T_world_object": result.T_world_object,
              "reference_marker_id": registration.marker_map.reference_id,
              "T_world_support": result.T_world_support, "box_min_support_m": result.box_min_support,
              "box_max_support_m": result.box_max_support, "metrics": metrics,
              "registration": registration.report, "provenance": provenance,
              "mesh_out": None if args.mesh_out is None else str(args.mesh_out),
              "mesh_full": str(full_path) if decimated else None}
    with StagedOutputs() as outputs:
        # every file is written beside its target before the database changes (a full disk or a
        # read-only folder stops the scan here) and renamed into place after the commit
        if args.mesh_out is not None:
            outputs.add(args.mesh_out, result.mesh.to_ply_bytes())
        if decimated:
            outputs.add(full_path, full_bytes)
        outputs.add(report_path, json_bytes(report), reserve=REPORT_RESERVE_BYTES)
        outputs.add(config_path_for(report_path), json_bytes({"type": "dict", "config": config_dict}))
        with ModelDatabase.open(args.db, create=True, busy_timeout_s=timeout_s) as db:
            scan_id = db.store_scan(name, result.mesh, dataset=str(dataset.root.resolve()), config=config_dict,
                                    metrics=metrics, provenance=provenance, replace=args.replace,
                                    view_poses=result.view_poses_object(),
                                    model_alignment=synthetic_model_alignment(
                                        dataset, reference_id=registration.marker_map.reference_id,
                                        T_world_object=result.T_world_object))
        metrics["timings_s"]["database"] = time.perf_counter() - t_db
        metrics["timings_s"]["total"] = time.perf_counter() - t_start
        report["scan_id"] = scan_id
        outputs.rewrite(report_path, json_bytes(report))
        outputs.commit()
    summary = {"name": name, "scan_id": scan_id, "faces": len(result.mesh.faces),
               "faces_full": len(result.mesh_full.faces) if decimated else len(result.mesh.faces),
               "watertight": metrics["mesh"]["watertight"], "views_fused": metrics["views_fused"],
               "seconds": round(metrics["timings_s"]["total"], 2), "report": str(report_path)}
    print(json.dumps(summary))
    return 0
