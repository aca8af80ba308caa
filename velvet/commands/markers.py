"""``velvet markers DATASET``: ArUco marker map from a training sequence, or views registered to a map.

Build mode (default): ``velvet markers DATASET --out map.json`` builds the marker map and every
view's pose from the one sequence (also the single-sequence mode: map and views together).
Register mode: ``velvet markers DATASET --map map.json`` registers the views against a fixed map.
Both write the registered trajectory (TUM lines of T_world_camera), a JSON report (residuals per
marker and view, dropped observations, unregistered views with reasons) and the resolved config.
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..acquisition import AcquisitionConfig, MarkerMap, build_marker_map, register_views
from ..datasets import open_dataset, write_tum_trajectory
from ..errors import ConfigError
from ..fileio import atomic_write_json, config_path_for, write_config
from ..viz import Recorder
from . import COMMANDS
from ._checks import at_least, check_outputs, print_json

log = logging.getLogger(__name__)


def register(subparsers, parents) -> None:
    parser = subparsers.add_parser(
        "markers", parents=parents, help=COMMANDS["markers"],
        description=(
            "Detect the ArUco markers of markers.json in every frame, choose each marker's planar-pose "
            "solution with the depth image, and solve a gtsam marker graph. Without --map: build the map "
            "(map.json: T_world_marker and covariance per id, world = the reference marker's frame) and the "
            "pose of every view - from a training sequence, or in single-sequence mode from the scan itself. "
            "With --map: register every view against that fixed map. Writes the "
            "trajectory (TUM), a JSON report and the config; views without a pose are listed with the reason."
        ),
    )
    parser.add_argument("dataset", type=Path, help="dataset folder (camera.json, markers.json, color/, depth/)")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--out", type=Path, default=None, help="map.json to write (build mode; default map.json)")
    mode.add_argument("--map", type=Path, default=None, help="register against this fixed map.json instead")
    parser.add_argument("--trajectory", type=Path, default=None,
                        help="TUM trajectory of the registered views (default: beside the map / the report)")
    parser.add_argument("--report", type=Path, default=None, help="JSON report (default: beside the output)")
    parser.add_argument("--reference-id", type=int, default=None,
                        help="marker that defines the world frame (build mode; default: the best-observed one)")
    parser.add_argument("--min-views", type=int, default=None,
                        help="markers seen in fewer views stay out of the map (default 2)")
    parser.add_argument("--no-depth", action="store_true",
                        help="ignore the depth image (flip chosen by reprojection error only)")
    parser.add_argument("--config", type=Path, default=None,
                        help="acquisition config JSON (AcquisitionConfig fields: observation noise model, depth "
                             "self-calibration, graph; the resolved config a run saves beside its report works too); "
                             "the options above override it")
    parser.add_argument("--no-depth-calibration", action="store_true",
                        help="take the depth as exact in scale and offset, and its noise as configured "
                             "(the estimator before depth self-calibration)")
    parser.add_argument("--json", action="store_true",
                        help="print a one-line JSON summary on stdout instead of the text lines")
    parser.set_defaults(func=run)


def _config(args) -> AcquisitionConfig:
    config = AcquisitionConfig.load(args.config) if args.config is not None else AcquisitionConfig()
    changes = {}
    if args.no_depth_calibration:
        changes |= {"calibrate_depth": False, "estimate_depth_noise": False}
    if args.reference_id is not None:
        changes["reference_id"] = args.reference_id
    if args.min_views is not None:
        changes["min_views_per_marker"] = args.min_views
    if args.no_depth:
        changes["use_depth"] = False
    return replace(config, **changes) if changes else config


def _outputs(args) -> tuple[Path | None, Path, Path]:
    if args.map is not None:
        stem = Path(args.dataset.resolve().name)
        report = args.report or stem.with_name(f"{stem.name}.registration.json")
        trajectory = args.trajectory or report.with_name(f"{stem.name}.trajectory.txt")
        return None, trajectory, report
    out = args.out or Path("map.json")
    if out.suffix != ".json":
        raise ConfigError(f"--out {out}: the map is written as JSON; give a file name ending in .json")
    base = out.with_suffix("")
    return out, args.trajectory or Path(f"{base}.trajectory.txt"), args.report or Path(f"{base}.report.json")


def run(args: argparse.Namespace, recorder: Recorder) -> int:
    at_least(args.min_views, "--min-views", 1)
    config = _config(args)
    map_path, trajectory_path, report_path = _outputs(args)
    # every output checked before detection and the graph solve, not after them
    check_outputs({"--out": map_path, "--trajectory": trajectory_path, "--report": report_path})
    check_outputs({"the config beside the report": config_path_for(report_path)})
    dataset = open_dataset(args.dataset)
    if args.map is not None:
        registration = register_views(dataset, MarkerMap.load(args.map), config=config, recorder=recorder)
    else:
        registration = build_marker_map(dataset, config=config, recorder=recorder)
    # everything computed: now write (nothing half-written on a bad input)
    if map_path is not None:
        registration.marker_map.save(map_path)
    frames, poses = registration.trajectory()
    if len(frames):
        write_tum_trajectory(trajectory_path, dataset.timestamps[frames], poses)
    report = dict(registration.report)
    report["views"] = [{"view": v.index, "marker_ids": list(v.marker_ids), "reprojection_rms_px": v.reprojection_rms_px,
                        "T_world_camera": v.T_world_camera.tolist()} for v in registration.views]
    report["outputs"] = {"map": None if map_path is None else str(map_path), "trajectory": str(trajectory_path),
                         "report": str(report_path)}
    atomic_write_json(report_path, report)
    write_config(report_path, config)
    m = registration.marker_map
    graph = registration.report.get("graph", {})
    rms = [v.reprojection_rms_px for v in registration.views]
    if args.json:
        print_json({"markers": [int(i) for i in m.ids], "reference_id": int(m.reference_id),
                    "views_registered": len(registration.views), "views": len(dataset),
                    "median_reprojection_rms_px": float(np.median(rms)) if rms else None,
                    "dropped_observations": len(graph.get("dropped_observations", [])),
                    "depth_correction": None if registration.depth_correction is None
                    else registration.depth_correction.to_dict(),
                    "outliers_kept": len(graph.get("outliers_kept", [])),
                    "unregistered": {str(k): v for k, v in registration.unregistered.items()},
                    "map": None if map_path is None else str(map_path),
                    "trajectory": str(trajectory_path) if len(frames) else None, "report": str(report_path)})
        return 0
    print(f"markers      {len(m.ids)} in the map (reference {m.reference_id}): {m.ids}")
    print(f"views        {len(registration.views)} of {len(dataset)} registered; "
          f"median reprojection RMS {np.median(rms) if rms else float('nan'):.3f} px")
    print(f"dropped      {len(graph.get('dropped_observations', []))} inconsistent observation(s); "
          f"{len(graph.get('single_view_markers', []))} single-view marker(s); "
          f"{len(graph.get('other_components', []))} other component(s)")
    correction = registration.depth_correction
    if correction is not None:
        print(f"depth        {correction.describe()}")
    for warning in registration.report.get("depth_calibration", {}).get("warnings", []):
        print(f"warning      {warning}")
    kept = graph.get("outliers_kept", [])
    if kept:
        print(f"outliers     {len(kept)} observation(s) still inconsistent after the last round, kept: "
              + ", ".join(f"view {r['view']} marker {r['marker_id']}" for r in kept[:5]))
    for frame, reason in list(registration.unregistered.items())[:10]:
        print(f"unregistered frame {frame}: {reason}")
    if len(registration.unregistered) > 10:
        print(f"unregistered ... {len(registration.unregistered) - 10} more (see the report)")
    if map_path is not None:
        print(f"map          {map_path}")
    print(f"trajectory   {trajectory_path if len(frames) else '(none: no view registered)'}")
    print(f"report       {report_path}")
    return 0
