"""Real-data check of recognition: the YCB-Video Xtion demo frames with models made from the YCB meshes.

Frames: ../shared/realdata/ycbvideo-xtion-demo (5 RGB-D frames, no ground truth), converted with
`velvet convert pairs ... --intrinsics 1066.778 1067.487 312.9869 241.3109 --depth-scale 10000` (this script runs
that conversion into a temporary folder). Models: the six YCB meshes of ../shared/realdata/ycb-meshes, trained like
`velvet train --from-mesh` (renders of the mesh). Their textures are not staged, so the renders carry a generated
label texture, not the real print: the feature graphs cannot match the real objects, and the models are recognised
by the geometric (FPFH) hypothesis source (RecognitionConfig.geometric mode "always"). The verification meshes carry
no colours for the same reason (the generated colours are not the objects'). Each frame is also run feature-only
(mode "off") for comparison. Writes docs/results/recognition_ycbvideo.json and docs/recognition_ycbvideo_<frame>.png
(the detected models rendered at their poses over the colour image, labelled).

    .venv/bin/python scripts/eval_recognition_ycbvideo.py [--realdata ../shared/realdata] [--frames 0,1,2,3,4]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from velvet.fileio import atomic_write_bytes, atomic_write_json, to_jsonable
from velvet.mesh import Mesh
from velvet.recognition import ModelLibrary, ObjectModel, RecognitionConfig, TrainingConfig, recognize, warm_up
from velvet.recognition.config import GeometricConfig
from velvet.recognition.geometric import GeometricLibrary
from velvet.recognition.training import load_textured_mesh, render_mesh_views, train_feature_model

REPO = Path(__file__).resolve().parents[1]
#: The YCB-Video "camera 1" (Asus Xtion Pro Live) intrinsics and depth factor (PoseCNN tools/demo.py, camera.json).
INTRINSICS = ("1066.778", "1067.487", "312.9869", "241.3109")
DEPTH_SCALE = "10000"
OBJECTS = ("003_cracker_box", "004_sugar_box", "005_tomato_soup_can", "006_mustard_bottle", "009_gelatin_box",
           "010_potted_meat_can")
#: Objects visible in the demo frames (by looking at them; the frames have no ground truth).
EXPECTED_PRESENT = ("003_cracker_box", "005_tomato_soup_can", "006_mustard_bottle")
#: Overlay colours (BGR for OpenCV) per object, and the silhouette's blend weight.
COLORS_BGR = {"003_cracker_box": (0, 0, 255), "004_sugar_box": (0, 255, 255), "005_tomato_soup_can": (255, 0, 255),
              "006_mustard_bottle": (0, 255, 0), "009_gelatin_box": (255, 128, 0), "010_potted_meat_can": (255, 255, 0)}
BLEND = 0.45


def convert(realdata: Path, out: Path) -> None:
    command = [str(Path(sys.executable).with_name("velvet")), "convert", "pairs",
               str(realdata / "ycbvideo-xtion-demo" / "data" / "demo_images"), "--intrinsics", *INTRINSICS,
               "--depth-scale", DEPTH_SCALE, "--out", str(out), "--force", "-q"]
    subprocess.run(command, check=True)


def build_models(realdata: Path) -> tuple[list[ObjectModel], dict]:
    training = TrainingConfig()
    models, info = [], {}
    for name in OBJECTS:
        t = time.perf_counter()
        mesh, texture, file_texture = load_textured_mesh(realdata / "ycb-meshes" / "ycb" / "meshes" /
                                                         f"{name}_textured.gltf")
        features = train_feature_model(name, mesh, render_mesh_views(mesh, texture, config=training), config=training)
        # no colours for verification: the generated label texture is not the object's print
        models.append(ObjectModel.build(name, features, Mesh(mesh.vertices, mesh.faces, None)))
        info[name] = {"feature_nodes": features.n_nodes, "file_texture": file_texture, "faces": len(mesh.faces),
                      "train_seconds": time.perf_counter() - t}
    return models, info


def overlay(frame, detections, models_by_name: dict) -> np.ndarray:
    """BGR image: each detected model rendered at its pose (velvet.render.mesh_depth), tinted, outlined, labelled."""
    import cv2

    from velvet.render import mesh_depth

    image = np.ascontiguousarray(frame.color[..., ::-1]).copy()
    for detection in detections:
        depth, _ = mesh_depth(models_by_name[detection.name].render_mesh, frame.camera, detection.T_camera_object)
        silhouette = depth > 0
        if not silhouette.any():
            continue
        color = np.array(COLORS_BGR[detection.name], np.float64)
        image[silhouette] = ((1 - BLEND) * image[silhouette] + BLEND * color).astype(np.uint8)
        contours, _ = cv2.findContours(silhouette.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(image, contours, -1, COLORS_BGR[detection.name], 2)
        rows, cols = np.nonzero(silhouette)
        label = f"{detection.name[4:]} {detection.score:.2f}"
        anchor = (int(cols.min()), max(int(rows.min()) - 6, 12))
        cv2.putText(image, label, anchor, cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(image, label, anchor, cv2.FONT_HERSHEY_SIMPLEX, 0.5, COLORS_BGR[detection.name], 1, cv2.LINE_AA)
    return image


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--realdata", type=Path, default=REPO.parent / "shared" / "realdata")
    parser.add_argument("--frames", default="0,1,2,3,4", help="frame indices of the converted dataset")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "results" / "recognition_ycbvideo.json")
    parser.add_argument("--pictures", type=Path, default=REPO / "docs")
    args = parser.parse_args()
    import cv2

    from velvet.datasets import open_dataset

    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="velvet-ycbv-") as tmp:
        convert(args.realdata, Path(tmp) / "demo")
        dataset = open_dataset(Path(tmp) / "demo")
        frames = [dataset[int(i)] for i in args.frames.split(",")]
        names = sorted(p.name for p in (Path(tmp) / "demo" / "color").iterdir())
    t = time.perf_counter()
    models, model_info = build_models(args.realdata)
    train_seconds = time.perf_counter() - t
    library = ModelLibrary.build(models)
    config = RecognitionConfig(geometric=GeometricConfig(mode="always"))
    t = time.perf_counter()
    geometric = GeometricLibrary.build(library, config=config.geometric)
    geometric_build_seconds = time.perf_counter() - t
    warm_up(library)
    by_name = {m.name: m for m in models}
    records = []
    for frame in frames:
        load_before = os.getloadavg()
        t = time.perf_counter()
        result = recognize(frame, library, config=config, geometric=geometric)
        seconds = time.perf_counter() - t
        feature_only = recognize(frame, library, config=replace(config, geometric=GeometricConfig(mode="off")))
        picture = args.pictures / f"recognition_ycbvideo_{frame.index:06d}.png"
        ok, png = cv2.imencode(".png", overlay(frame, result.detections, by_name))
        atomic_write_bytes(picture, png.tobytes())
        records.append({
            "frame_index": frame.index, "color_file": names[frame.index] if frame.index < len(names) else None,
            "seconds": seconds, "cpu_seconds": result.timings_s.get("total_cpu"), "loadavg": load_before,
            "timings_s": result.timings_s, "counts": result.counts,
            "detections": [d.to_dict() for d in result.detections],
            "feature_only_detections": [{"name": d.name, "score": d.score} for d in feature_only.detections],
            "feature_only_seconds": feature_only.timings_s["total"],
            "picture": str(picture.relative_to(REPO)) if picture.is_relative_to(REPO) else str(picture)})
    report = {
        "what": "YCB-Video Xtion demo frames (no ground truth) with the six YCB meshes trained --from-mesh; textures "
                "not staged, so recognition by the geometric (FPFH clique) hypothesis source",
        "expected_present": list(EXPECTED_PRESENT), "objects": list(OBJECTS), "models": model_info,
        "train_seconds": train_seconds, "geometric_build_seconds": geometric_build_seconds,
        "config": to_jsonable(config), "frames": records, "loadavg_end": os.getloadavg(),
        "total_seconds": time.perf_counter() - started}
    atomic_write_json(args.out, report)
    for r in records:
        print(r["frame_index"], f"{r['seconds']:.2f}s", [(d["name"], round(d["score"], 2)) for d in r["detections"]],
              "feature-only:", [d["name"] for d in r["feature_only_detections"]])
    return 0


if __name__ == "__main__":
    sys.exit(main())
