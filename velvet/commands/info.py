"""``velvet info DATASET``: summarise a recorded dataset (and log it to rerun)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ..datasets import open_dataset
from ..errors import ConfigError
from ..progress import track
from ..viz import Recorder
from . import COMMANDS

#: Back-project every n-th pixel for the rerun point cloud: 640x480 / 16 ~ 19k points per frame.
POINT_STRIDE = 4


def register(subparsers, parents) -> None:
    parser = subparsers.add_parser(
        "info", parents=parents, help=COMMANDS["info"],
        description=(
            "Print frames, resolution, intrinsics, depth range and markers of a dataset in velvet's format "
            "(camera.json with depth_scale, color/, depth/, optional markers.json and groundtruth/). "
            "With --rerun, log every camera, image, depth and back-projected points."
        ),
    )
    parser.add_argument("dataset", type=Path, help="dataset folder (holds camera.json)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--max-frames", type=int, default=None,
                        help="read at most this many frames for the depth statistics (default: all)")
    parser.set_defaults(func=run)


def summarise(dataset, *, max_frames: int | None = None, recorder: Recorder | None = None) -> dict:
    """Summary dict of a RecordedDataset; reads frames one at a time."""
    n = len(dataset) if max_frames is None else min(len(dataset), max_frames)
    poses = dataset.poses()
    # Cameras are placed by the recording's own poses, else (synthetic data) the ground truth.
    trajectory = poses if poses is not None else dataset.groundtruth_trajectory()
    lows, highs, medians, valid_fractions = [], [], [], []
    for i in track(range(n), description="reading frames", total=n, unit="frame"):
        frame = dataset[i]
        depth = frame.depth_m
        valid = depth[np.isfinite(depth) & (depth > 0)]
        valid_fractions.append(valid.size / depth.size)
        if valid.size:
            lows.append(float(valid.min()))
            highs.append(float(valid.max()))
            medians.append(float(np.median(valid)))
        if recorder is not None and recorder.enabled:
            recorder.set_frame(i)
            T_world_camera = trajectory[i] if trajectory is not None and i < len(trajectory) else np.eye(4)
            if not np.all(np.isfinite(T_world_camera)):  # a frame without a pose
                T_world_camera = np.eye(4)
            path = f"world/cameras/{i}"
            recorder.camera(path, dataset.camera, T_world_camera, color=frame.color, depth_m=depth)
            points, colors = frame.colored_points_camera(stride=POINT_STRIDE)
            recorder.points(f"{path}/points", points, colors=colors)
    camera = dataset.camera
    return {
        "dataset": str(dataset.root),
        "frames": len(dataset),
        "resolution": [camera.width, camera.height],
        "intrinsics": {"fx": camera.fx, "fy": camera.fy, "cx": camera.cx, "cy": camera.cy,
                       "distortion": list(camera.distortion)},
        "depth_scale": dataset.depth_scale,
        "depth_m": {
            "frames_read": n,
            "min": min(lows) if lows else None,
            "median": float(np.median(medians)) if medians else None,
            "max": max(highs) if highs else None,
            "valid_fraction": float(np.mean(valid_fractions)) if valid_fractions else 0.0,
        },
        "markers": None if dataset.markers is None else dataset.markers.to_dict(),
        "poses": None if poses is None else int(np.isfinite(poses[:, 0, 0]).sum()),
        "groundtruth": (sorted(p.name for p in dataset.groundtruth_dir.iterdir())
                        if dataset.groundtruth_dir.is_dir() else []),
    }


def run(args: argparse.Namespace, recorder: Recorder) -> int:
    if args.max_frames is not None and args.max_frames < 1:
        raise ConfigError(f"--max-frames must be at least 1, got {args.max_frames}")
    dataset = open_dataset(args.dataset)
    summary = summarise(dataset, max_frames=args.max_frames, recorder=recorder)
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    d, c = summary["depth_m"], summary["intrinsics"]
    fmt = lambda v: "n/a" if v is None else f"{v:.3f}"  # noqa: E731
    poses_text = ("none (no poses.txt)" if summary["poses"] is None
                  else f"poses.txt for {summary['poses']} of {summary['frames']} frames (the recording's own)")
    lines = [
        f"dataset      {summary['dataset']}",
        f"frames       {summary['frames']}",
        f"resolution   {summary['resolution'][0]} x {summary['resolution'][1]}",
        f"intrinsics   fx={c['fx']:.2f} fy={c['fy']:.2f} cx={c['cx']:.2f} cy={c['cy']:.2f}",
        f"depth scale  {summary['depth_scale']:g} units per metre",
        f"depth (m)    min {fmt(d['min'])}  median {fmt(d['median'])}  max {fmt(d['max'])}  "
        f"valid {100 * d['valid_fraction']:.0f}% (over {d['frames_read']} frames)",
        f"markers      {json.dumps(summary['markers']) if summary['markers'] else 'none (no markers.json)'}",
        f"poses        {poses_text}",
        f"groundtruth  {', '.join(summary['groundtruth']) or 'none'}",
    ]
    print("\n".join(lines))
    return 0
