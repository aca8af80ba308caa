"""Benchmark: seconds for a 60-view 640x480 synthetic scan recording, against pybullet's tiny renderer.

Side by side in one run, on the same scene (marker table + keg) and the same 60 camera poses:

* velvet synth scan: the whole recording (render, sensor model, PNG writing, ground truth);
* velvet's renderer alone (per frame);
* pybullet's tiny renderer (ER_TINY_RENDERER, what a user would reach for instead) per frame, and how
  far the ArUco corners it renders are from the ground truth with the naive pinhole (principal point
  at ((W-1)/2, (H-1)/2), linear depth) a user would assume, with the corrected model of NOTES.md
  (cx = W/2, cy = H/2 - 1) and for velvet's ideal images.

Usage: .venv/bin/python scripts/bench_synth.py [--views 60] [--out out/bench_synth.json] [--figures docs]
(--figures DIR also renders the README figures DIR/synth_markers.png, synth_scan.png, synth_clutter.png)
Goal (issue 3): <= 20 s for the 60-view recording on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from velvet import geometry
from velvet.datasets import read_tum_trajectory
from velvet.datasets.synth import (SynthConfig, build_scene, load_marker_layout, make_object, make_table_surfaces,
                                   render, synth_markers, synth_scan, visible_marker_corners, xtion_camera)
from velvet.datasets.synth.scene import Surface

OBJECT = "keg"
SEED = 0
NEAR_M, FAR_M = 0.05, 10.0


def _scene_and_poses(recording: Path):
    """The scene and camera poses of a recording, rebuilt from its ground truth alone."""
    layout, table = load_marker_layout(recording)
    T_world_object = np.loadtxt(recording / "groundtruth" / "T_world_object.txt")
    mesh, texture = make_object(OBJECT)
    surfaces = make_table_surfaces(table, layout)
    surfaces.append(Surface(mesh.vertices, mesh.faces, texture, label=1))
    placements = [np.eye(4)] * (len(surfaces) - 1) + [T_world_object]
    _, poses = read_tum_trajectory(recording / "groundtruth" / "trajectory.txt")
    return layout, surfaces, placements, poses


def _pybullet_scene(surfaces, placements, tmp: Path):
    import pybullet
    from pybullet_utils import bullet_client

    client = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)
    for k, (surface, T) in enumerate(zip(surfaces, placements)):
        tex = surface.texture
        h, w = tex.image.shape[:2]
        corners = geometry.transform_points(T, surface.vertices)[surface.faces].reshape(-1, 3)
        uv = tex.face_uv.reshape(-1, 2)
        uvs = np.stack([(uv[:, 0] + 0.5) / w, 1.0 - (uv[:, 1] + 0.5) / h], 1)  # texels -> OpenGL uv (v up)
        normals = np.einsum("ij,nj->ni", T[:3, :3], tex.corner_normals.reshape(-1, 3))
        path = tmp / f"tex{k}.png"
        cv2.imwrite(str(path), cv2.cvtColor(tex.image, cv2.COLOR_RGB2BGR))
        visual = client.createVisualShape(pybullet.GEOM_MESH, vertices=corners.tolist(),
                                          indices=list(range(len(corners))), uvs=uvs.tolist(),
                                          normals=normals.tolist())
        body = client.createMultiBody(baseMass=0, baseVisualShapeIndex=visual)
        client.changeVisualShape(body, -1, textureUniqueId=client.loadTexture(str(path)))
    return client


def _pybullet_render(client, camera, T_world_camera):
    import pybullet

    T_world_gl = T_world_camera @ np.diag([1.0, -1.0, -1.0, 1.0])  # OpenGL camera: y up, looking along -z
    view = geometry.invert(T_world_gl).T.reshape(-1).tolist()  # column-major
    fov_deg = np.degrees(2 * np.arctan(camera.height / 2 / camera.fy))
    proj = client.computeProjectionMatrixFOV(fov_deg, camera.width / camera.height, NEAR_M, FAR_M)
    _, _, rgba, depth_buffer, _ = client.getCameraImage(camera.width, camera.height, view, proj,
                                                        renderer=pybullet.ER_TINY_RENDERER)
    rgb = np.reshape(rgba, (camera.height, camera.width, 4))[..., :3].astype(np.uint8)
    return rgb, np.reshape(depth_buffer, (camera.height, camera.width))


def _corner_errors(detector, rgb, gt_corners, shift=(0.0, 0.0)):
    corners, ids, _ = detector.detectMarkers(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
    found = {} if ids is None else {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners)}
    out = []
    for marker_id, uv in gt_corners.items():
        side = np.linalg.norm(np.roll(uv, -1, 0) - uv, axis=1).min()
        if marker_id in found and side >= 30:
            out.append(found[marker_id] - (uv + np.asarray(shift)))
    return out


def _depth_colormap(depth_m: np.ndarray, near: float = 0.4, far: float = 1.6) -> np.ndarray:
    scaled = np.clip((depth_m - near) / (far - near) * 255, 0, 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    rgb[depth_m <= 0] = 0
    return rgb


def _label(image: np.ndarray, text: str) -> np.ndarray:
    out = image.copy()
    cv2.rectangle(out, (0, 0), (8 + 9 * len(text), 24), (0, 0, 0), -1)
    cv2.putText(out, text, (4, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def _grid(tiles: list[np.ndarray], columns: int, scale: float = 0.5) -> np.ndarray:
    small = [cv2.resize(t, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) for t in tiles]
    while len(small) % columns:
        small.append(np.zeros_like(small[0]))
    rows = [np.hstack(small[i:i + columns]) for i in range(0, len(small), columns)]
    return np.vstack(rows)


def make_figures(folder: Path) -> None:
    """The README figures: one image of each recording kind with its ground truth drawn in."""
    from velvet.datasets import open_dataset
    from velvet.datasets.bop import read_bop_scene
    from velvet.datasets.synth import object_names
    from velvet.datasets.synth.clutter import ClutterConfig, synth_clutter

    folder.mkdir(parents=True, exist_ok=True)
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        rec = synth_markers(tmp / "markers", config=SynthConfig(n_views=12), seed=1)
        ds = open_dataset(rec)
        frames = json.loads((rec / "groundtruth" / "marker_corners.json").read_text())["frames"]
        tiles = []
        for k in (0, 3, 7):  # an overview, a close-up with one marker, a tilted view
            color = ds.read_color(k)
            corners, ids, _ = detector.detectMarkers(cv2.cvtColor(color, cv2.COLOR_RGB2GRAY))
            if ids is not None:
                cv2.aruco.drawDetectedMarkers(color, corners, ids, (255, 0, 0))
            for gt in frames[k].values():
                for u, v in gt["corners_px"]:
                    cv2.circle(color, (int(round(u)), int(round(v))), 4, (0, 255, 0), 1, cv2.LINE_AA)
            depth = ds.read_depth(k)
            note = " (almost none: < 0.5 m)" if np.mean(depth > 0) < 0.05 else ""
            tiles += [_label(color, f"frame {k}: detections (red), GT corners (green)"),
                      _label(_depth_colormap(depth), f"frame {k}: sensor depth 0.4-1.6 m{note}")]
        cv2.imwrite(str(folder / "synth_markers.png"), cv2.cvtColor(_grid(tiles, 2), cv2.COLOR_RGB2BGR))

        tiles = []
        for name in object_names():
            rec = synth_scan(tmp / name, object_name=name, config=SynthConfig(n_views=6), seed=2)
            ds = open_dataset(rec)
            tiles.append(_label(ds.read_color(4), f"scan {name}"))
        tiles.append(_label(_depth_colormap(ds.read_depth(4)), f"scan {name}: sensor depth"))
        cv2.imwrite(str(folder / "synth_scan.png"), cv2.cvtColor(_grid(tiles, 3), cv2.COLOR_RGB2BGR))

        out = synth_clutter(tmp / "clutter", config=ClutterConfig(isolated_per_object=1, cluttered_scenes=1), seed=3)
        scene = read_bop_scene(out / "test" / "000006")
        tiles = []
        for im_id in range(len(scene)):
            color = scene.read_color(im_id)
            tiles.append(_label(color, f"S^C observation {im_id}: {len(scene.objects(im_id))} objects"))
        overlay = scene.read_color(0).astype(np.float32)
        palette = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 0], [255, 0, 255]], np.float32)
        for k, obj in enumerate(scene.objects(0, with_masks=True)):
            overlay[obj.mask_visib] = 0.5 * overlay[obj.mask_visib] + 0.5 * palette[k % len(palette)]
        tiles.append(_label(overlay.astype(np.uint8), "GT mask_visib"))
        depth = scene.read_depth(0)
        tiles.append(_label(_depth_colormap(depth, 0.6, 1.4), "sensor depth 0.6-1.4 m"))
        cv2.imwrite(str(folder / "synth_clutter.png"), cv2.cvtColor(_grid(tiles, 3), cv2.COLOR_RGB2BGR))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=60)
    parser.add_argument("--out", type=Path, default=Path("out/bench_synth.json"))
    parser.add_argument("--figures", type=Path, default=None, help="only render the README figures into this folder")
    args = parser.parse_args()
    if args.figures is not None:
        make_figures(args.figures)
        return
    config = SynthConfig(n_views=args.views)
    camera = xtion_camera(config)
    load_before = os.getloadavg()

    # warm-up: compile / load the numba kernels outside the timed region (cached on disk after one run)
    tmp_dir = tempfile.TemporaryDirectory()
    synth_scan(Path(tmp_dir.name) / "warm", object_name=OBJECT, config=replace(config, n_views=1), seed=SEED)
    t0, c0 = time.perf_counter(), time.process_time()
    recording = synth_scan(Path(tmp_dir.name) / "scan", object_name=OBJECT, config=config, seed=SEED)
    recording_s, recording_cpu_s = time.perf_counter() - t0, time.process_time() - c0

    layout, surfaces, placements, poses = _scene_and_poses(recording)
    tmp_dir.cleanup()
    scene = build_scene(surfaces, placements)
    ideal = config.render
    detector_params = cv2.aruco.DetectorParameters()
    detector_params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), detector_params)

    velvet_times, velvet_err = [], []
    for T in poses:
        t0 = time.perf_counter()
        frame = render(scene, camera, T, config=ideal)
        velvet_times.append(time.perf_counter() - t0)
        gt = visible_marker_corners(layout, camera, T, frame.depth_m, frame.label)
        rgb = np.clip(np.rint(frame.color), 0, 255).astype(np.uint8)
        velvet_err += _corner_errors(detector, rgb, gt)

    with tempfile.TemporaryDirectory() as tmp:
        client = _pybullet_scene(surfaces, placements, Path(tmp))
        pyb_times, naive_err, corrected_err, depth_err, depth_err_converted = [], [], [], [], []
        for T in poses:
            t0 = time.perf_counter()
            rgb, depth_buffer = _pybullet_render(client, camera, T)
            pyb_times.append(time.perf_counter() - t0)
            frame = render(scene, camera, T, config=replace(ideal, supersampling=1))
            gt = visible_marker_corners(layout, camera, T, frame.depth_m, frame.label)
            naive_err += _corner_errors(detector, rgb, gt)
            # NOTES.md: the tiny renderer's principal point is (W/2, H/2 - 1), i.e. (+0.5, -0.5) px from ours
            corrected_err += _corner_errors(detector, rgb, gt, shift=(0.5, -0.5))
            hit = frame.depth_m > 0
            linear_naive = NEAR_M + (FAR_M - NEAR_M) * depth_buffer  # a user reading the buffer as linear
            depth_err.append(np.median(np.abs(linear_naive[hit] - frame.depth_m[hit])))
            z = FAR_M * NEAR_M / (FAR_M - (FAR_M - NEAR_M) * depth_buffer)  # NOTES.md: the buffer is non-linear
            depth_err_converted.append(np.median(np.abs(z[hit] - frame.depth_m[hit])))
        client.disconnect()

    def stats(errors):
        if not errors:
            return None
        e = np.concatenate(errors)
        return {"corners": int(len(e)), "median_px": float(np.median(np.linalg.norm(e, axis=1))),
                "mean_signed_px": np.round(e.mean(0), 4).tolist(),
                "p95_px": float(np.percentile(np.linalg.norm(e, axis=1), 95))}

    result = {
        "benchmark": "synth scan recording, 640x480",
        "views": args.views,
        "object": OBJECT,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "load_average_before": [round(x, 2) for x in load_before],
                    "load_average_after": [round(x, 2) for x in os.getloadavg()]},
        "velvet_recording_s": round(recording_s, 2),
        "velvet_recording_s_per_frame": round(recording_s / args.views, 4),
        "velvet_recording_cpu_s": round(recording_cpu_s, 2),
        "note": "wall time on a machine shared with other jobs: see load_average; cpu_s is the process's "
                "CPU time (all threads), what the recording costs on an idle core",
        "goal_s": 20.0,
        "meets_goal": recording_s <= 20.0,
        "velvet_render_ms_median": round(1000 * float(np.median(velvet_times)), 1),
        "velvet_render_supersampling": ideal.supersampling,
        "pybullet_tiny_render_ms_median": round(1000 * float(np.median(pyb_times)), 1),
        "aruco_corner_error_vs_groundtruth": {
            "velvet_ideal": stats(velvet_err),
            "pybullet_naive_pinhole": stats(naive_err),
            "pybullet_corrected_principal_point": stats(corrected_err),
        },
        "pybullet_depth_read_as_linear_median_error_m": float(np.median(depth_err)),
        "pybullet_depth_converted_median_error_m": float(np.median(depth_err_converted)),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
