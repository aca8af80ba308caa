"""Real-data check of recognition: the PCL milk carton (../shared/realdata/pcl-kinect).

The model (milk_color.pcd) is a crop of the Kinect scene cloud, so its true pose in the scene is the identity.
The model mesh is the organised grid of the scene's pixels that the crop covers (triangulated where neighbouring
depths are continuous); the feature graph is trained on that one view (T_object_camera = identity); then the scene
frame is recognised with the milk carton as the only model. Writes docs/results/recognition_milk.json.

    .venv/bin/python scripts/eval_recognition_milk.py [--realdata ../shared/realdata] [--repeat 5]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from velvet import geometry
from velvet.camera import PinholeCamera, RGBDFrame
from velvet.fileio import atomic_write_json
from velvet.mesh import Mesh
from velvet.recognition import ObjectModel, TrainingView, recognize, train_feature_model

REPO = Path(__file__).resolve().parents[1]
#: Kinect v1 intrinsics of the organised PCL clouds: a least-squares fit of u = fx x / z + cx over all finite
#: points gives fx = fy = 525.0, cx = 319.5, cy = 239.5 (residual < 1e-5 px).
KINECT = PinholeCamera(640, 480, 525.0, 525.0, 319.5, 239.5)
#: Two grid neighbours belong to one surface when their depths differ by less than this (m).
GRID_CONTINUITY_M = 0.02
#: The issue's goal for this check.
GOAL_ROTATION_DEG = 5.0
GOAL_TRANSLATION_M = 0.01


def organised(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    cloud = o3d.io.read_point_cloud(str(path), remove_nan_points=False, remove_infinite_points=False)
    points = np.asarray(cloud.points).reshape(KINECT.height, KINECT.width, 3)
    colors = (np.asarray(cloud.colors).reshape(KINECT.height, KINECT.width, 3) * 255).round().astype(np.uint8)
    return points, colors


def grid_mesh(points: np.ndarray, colors: np.ndarray, mask: np.ndarray) -> Mesh:
    """Triangles of the organised grid inside ``mask`` where the four depths of a cell are continuous."""
    h, w = mask.shape
    index = -np.ones((h, w), np.int64)
    index[mask] = np.arange(mask.sum())
    z = np.where(mask, points[..., 2], np.nan)
    quad = np.stack([z[:-1, :-1], z[:-1, 1:], z[1:, :-1], z[1:, 1:]], axis=-1)
    finite = np.all(np.isfinite(quad), axis=-1)
    quad = np.where(finite[..., None], quad, 0.0)
    good = finite & (quad.max(-1) - quad.min(-1) < GRID_CONTINUITY_M)
    r, c = np.nonzero(good)
    a, b, d, e = index[r, c], index[r, c + 1], index[r + 1, c], index[r + 1, c + 1]
    faces = np.concatenate([np.stack([a, d, b], 1), np.stack([b, d, e], 1)])
    return Mesh(points[mask], faces, colors[mask])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--realdata", type=Path, default=REPO.parent / "shared" / "realdata")
    parser.add_argument("--repeat", type=int, default=5, help="timed recognition runs (after one warm-up)")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "results" / "recognition_milk.json")
    args = parser.parse_args()
    folder = args.realdata / "pcl-kinect" / "test"
    from scipy.spatial import cKDTree
    import open3d as o3d

    points, colors = organised(folder / "milk_cartoon_all_small_clorox.pcd")
    model_points = np.asarray(o3d.io.read_point_cloud(str(folder / "milk_color.pcd")).points)
    finite = np.isfinite(points[..., 2])
    pixels = np.argwhere(finite)
    distance, nearest = cKDTree(points[finite]).query(model_points)
    mask = np.zeros(finite.shape, bool)
    mask[tuple(pixels[nearest].T)] = True
    depth = np.where(finite, points[..., 2], 0.0).astype(np.float32)
    frame = RGBDFrame(colors, depth, KINECT)
    mesh = grid_mesh(points, colors, mask)
    t = time.perf_counter()
    features = train_feature_model("milk", mesh, [TrainingView(colors, depth, KINECT, np.eye(4))])
    training_s = time.perf_counter() - t
    model = ObjectModel.build("milk", features, mesh)
    recognize(frame, [model])  # warm-up: numba kernels, open3d
    runs = [recognize(frame, [model]) for _ in range(args.repeat)]
    result = runs[-1]
    detections = [{"name": d.name, "score": d.score,
                   "rotation_error_deg": float(np.degrees(geometry.rotation_angle(d.T_camera_object[:3, :3]))),
                   "translation_error_m": float(np.linalg.norm(d.T_camera_object[:3, 3])),
                   "evidence": d.to_dict()["evidence"]} for d in result.detections]
    best = detections[0] if detections else None
    report = {
        "what": "PCL milk carton: model cropped from the Kinect scene, true pose = identity",
        "model": {"points": len(model_points), "max_crop_distance_m": float(distance.max()),
                  "mesh_faces": len(mesh.faces), "nodes": features.n_nodes, "edges": len(features.edges),
                  "training_s": training_s},
        "detections": detections,
        "found_within_goal": bool(best and best["rotation_error_deg"] < GOAL_ROTATION_DEG
                                  and best["translation_error_m"] < GOAL_TRANSLATION_M),
        "goal": {"rotation_deg": GOAL_ROTATION_DEG, "translation_m": GOAL_TRANSLATION_M},
        "timings_s_median": {k: float(np.median([r.timings_s[k] for r in runs])) for k in result.timings_s},
        "counts": result.counts, "loadavg": os.getloadavg(), "cpus": os.cpu_count(),
    }
    atomic_write_json(args.out, report)
    print(json.dumps({k: report[k] for k in ("detections", "found_within_goal", "timings_s_median")}, indent=1)[:3000])


if __name__ == "__main__":
    main()
