"""Real-data check of recognition: the YCB-Video Xtion demo frames with models made from the YCB meshes.

Frames: ../shared/realdata/ycbvideo-xtion-demo (5 RGB-D frames, no ground truth), converted with
`velvet convert pairs ... --intrinsics 1066.778 1067.487 312.9869 241.3109 --depth-scale 10000` (this script runs
that conversion into a temporary folder). Models: the six YCB meshes of ../shared/realdata/ycb-meshes, trained like
`velvet train --from-mesh` (renders of the mesh). Their textures are not staged, so the renders carry a generated
label texture, not the real print: the feature graphs cannot match the real objects (they have 100-900 nodes of
that fake print, so "auto" mode would not pick them), and the models are recognised by the shape hypothesis source,
point-pair-feature voting (RecognitionConfig.geometric mode "always", source "ppf"). The verification meshes carry
no colours for the same reason. Each frame is also run feature-only (mode "off") and with the older FPFH clique
source, for comparison.

There is no ground truth: the objects visible in each frame were written down by looking at the colour images
(VISIBLE below: name and a rough pixel box per instance of a modelled object and per unmodelled object). A
detection counts as "right" when the centroid of its rendered silhouette lies in the box of an instance of the
same name, "false" when it lies on an unmodelled object or nowhere, "wrong label" when it lies in the box of
another modelled object (see judge()); the pictures are the evidence to check that judgement against.

Writes docs/results/recognition_ycbvideo.json and docs/results/recognition_ycbvideo_<frame>.jpg (the detected
models rendered with velvet.render at their poses over the colour image, labelled; the by-eye boxes thin white).

    .venv/bin/python scripts/eval_recognition_ycbvideo.py [--realdata ../shared/realdata] [--frames 0,1,2,3,4]
        [--rerun out/ycbvideo.rrd]
"""

from __future__ import annotations

import argparse
import logging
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

log = logging.getLogger("eval_recognition_ycbvideo")

REPO = Path(__file__).resolve().parents[1]
#: The YCB-Video "camera 1" (Asus Xtion Pro Live) intrinsics and depth factor (PoseCNN tools/demo.py, camera.json).
INTRINSICS = ("1066.778", "1067.487", "312.9869", "241.3109")
DEPTH_SCALE = "10000"
OBJECTS = ("003_cracker_box", "004_sugar_box", "005_tomato_soup_can", "006_mustard_bottle", "009_gelatin_box",
           "010_potted_meat_can")
#: What the colour images show (looked at by eye; the frames have no ground truth), per source file: each instance of
#: a modelled object and each unmodelled object that a box-, can- or bottle-shaped model could be read into, with a
#: rough pixel box (x0, y0, x1, y1) in the 640x480 image.
VISIBLE = {
    "000001-color.png": {"instances": [("003_cracker_box", (295, 120, 480, 340)),
                                       ("005_tomato_soup_can", (390, 240, 468, 382)),
                                       ("006_mustard_bottle", (318, 198, 408, 452))],
                         "unmodelled": [("power drill", (40, 250, 280, 365)), ("banana", (135, 340, 270, 470)),
                                        ("drill box in the background", (110, 25, 285, 245))]},
    "000002-color.png": {"instances": [("004_sugar_box", (192, 285, 338, 452)),
                                       ("005_tomato_soup_can", (368, 248, 502, 362))],
                         "unmodelled": [("bleach cleanser", (210, 30, 310, 290)), ("coffee can", (300, 150, 415, 325)),
                                        ("scissors", (60, 320, 210, 385)), ("mug", (495, 20, 590, 125))]},
    "000003-color.png": {"instances": [("010_potted_meat_can", (152, 212, 288, 352)),
                                       ("005_tomato_soup_can", (176, 292, 282, 458))],
                         "unmodelled": [("bowl", (330, 255, 535, 415))]},
    "000004-color.png": {"instances": [("006_mustard_bottle", (332, 238, 442, 448))],
                         "unmodelled": [("pitcher", (240, 70, 455, 345)), ("tuna fish can", (225, 325, 320, 425))]},
    "000005-color.png": {"instances": [("003_cracker_box", (98, 22, 282, 272)),
                                       ("004_sugar_box", (158, 312, 388, 448))],
                         "unmodelled": [("bleach cleanser", (115, 45, 240, 320)), ("power drill", (255, 120, 435, 340)),
                                        ("clamp", (345, 260, 485, 400))]},
}
#: The modelled objects visible in at least one frame.
EXPECTED_PRESENT = tuple(sorted({name for v in VISIBLE.values() for name, _ in v["instances"]}))
#: Overlay colours (BGR for OpenCV) per object, and the silhouette's blend weight.
#: (Not the objects' own colours: a red tint on the red cracker box or a yellow one on the sugar box hides itself.)
COLORS_BGR = {"003_cracker_box": (255, 60, 0), "004_sugar_box": (0, 0, 255), "005_tomato_soup_can": (255, 0, 255),
              "006_mustard_bottle": (0, 255, 0), "009_gelatin_box": (0, 140, 255), "010_potted_meat_can": (255, 255, 0)}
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


def silhouettes(frame, detections, models_by_name: dict) -> list[np.ndarray]:
    """Full-resolution silhouette of each detection: its model rendered at its pose (velvet.render.mesh_depth)."""
    from velvet.render import mesh_depth

    return [mesh_depth(models_by_name[d.name].render_mesh, frame.camera, d.T_camera_object)[0] > 0
            for d in detections]


def _inside(u: float, v: float, box) -> bool:
    x0, y0, x1, y1 = box
    return x0 <= u <= x1 and y0 <= v <= y1


def judge(detections, masks, visible: dict) -> list[dict]:
    """Each detection against the by-eye boxes, in this order: "right" (silhouette centroid in a box of an instance
    of its object, each instance taken once), "false" on an unmodelled object (in its box: an occluding bottle in
    front of a box is judged by what is in front), "wrong label" (in the box of another modelled object), "false"."""
    taken = set()
    verdicts = []
    for detection, mask in zip(detections, masks):
        rows, cols = np.nonzero(mask)
        if len(rows) == 0:
            verdicts.append({"verdict": "false", "centroid_px": None, "on": None})
            continue
        u, v = float(cols.mean()), float(rows.mean())
        same = [k for k, (name, box) in enumerate(visible["instances"])
                if name == detection.name and k not in taken and _inside(u, v, box)]
        unmodelled = [name for name, box in visible["unmodelled"] if _inside(u, v, box)]
        other = [name for name, box in visible["instances"] if name != detection.name and _inside(u, v, box)]
        if same:
            taken.add(same[0])
            verdict, on = "right", detection.name
        elif unmodelled:
            verdict, on = "false", unmodelled[0]
        elif other:
            verdict, on = "wrong label", other[0]
        else:
            verdict, on = "false", None
        verdicts.append({"verdict": verdict, "centroid_px": [round(u, 1), round(v, 1)], "on": on})
    return verdicts


def overlay(frame, detections, masks, visible: dict) -> np.ndarray:
    """BGR image: each detected model's silhouette tinted and outlined over the colour image, labelled; the by-eye
    boxes of the modelled objects thin white, of the unmodelled ones thin grey."""
    import cv2

    image = np.ascontiguousarray(frame.color[..., ::-1]).copy()
    for name, (x0, y0, x1, y1) in visible["instances"]:
        cv2.rectangle(image, (x0, y0), (x1, y1), (255, 255, 255), 1)
    for name, (x0, y0, x1, y1) in visible["unmodelled"]:
        cv2.rectangle(image, (x0, y0), (x1, y1), (128, 128, 128), 1)
    for detection, silhouette in zip(detections, masks):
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


def _detection_record(detection, verdict: dict) -> dict:
    record = detection.to_dict()
    record["T_camera_object"] = np.round(detection.T_camera_object, 6).tolist()
    record.update(verdict)
    return record


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--realdata", type=Path, default=REPO.parent / "shared" / "realdata")
    parser.add_argument("--frames", default="0,1,2,3,4", help="frame indices of the converted dataset")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "results" / "recognition_ycbvideo.json")
    parser.add_argument("--pictures", type=Path, default=REPO / "docs" / "results")
    parser.add_argument("--jpeg-quality", type=int, default=85, help="overlay JPEG quality (pictures stay < 200 kB)")
    parser.add_argument("--rerun", type=Path, default=None, metavar="FILE.rrd",
                        help="also save a rerun recording of the timed runs (patches, detections overlaid, models in "
                             "3-D under world/objects/; the logging then counts in the per-frame times)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    import cv2

    from velvet.datasets import open_dataset

    started = time.perf_counter()
    demo_images = args.realdata / "ycbvideo-xtion-demo" / "data" / "demo_images"
    sources = sorted(p.name for p in demo_images.glob("*-color.png"))
    with tempfile.TemporaryDirectory(prefix="velvet-ycbv-") as tmp:
        convert(args.realdata, Path(tmp) / "demo")
        dataset = open_dataset(Path(tmp) / "demo")
        frames = [dataset[int(i)] for i in args.frames.split(",")]
    t = time.perf_counter()
    models, model_info = build_models(args.realdata)
    train_seconds = time.perf_counter() - t
    library = ModelLibrary.build(models)
    config = RecognitionConfig(geometric=GeometricConfig(mode="always", source="ppf"))
    fpfh_config = replace(config, geometric=replace(config.geometric, source="fpfh"))
    t = time.perf_counter()
    geometric = GeometricLibrary.build(library, config=config.geometric)
    geometric_build_seconds = time.perf_counter() - t
    for model, table in geometric.models.values():
        model_info[model.name].update(ppf_points=len(table.points), ppf_pairs=table.n_pairs,
                                      diameter_m=model.diameter_m)
    t = time.perf_counter()
    fpfh = GeometricLibrary.build(library, config=fpfh_config.geometric)
    fpfh_build_seconds = time.perf_counter() - t
    warm_up(library)
    from velvet.viz import open_recorder

    recorder = open_recorder(args.rerun)
    by_name = {m.name: m for m in models}
    records = []
    for frame in frames:
        source = sources[frame.index]
        visible = VISIBLE[source]
        load_before = os.getloadavg()
        t = time.perf_counter()
        result = recognize(frame, library, config=config, geometric=geometric, recorder=recorder)
        seconds = time.perf_counter() - t
        load_after = os.getloadavg()
        # the comparisons, after the timed run (same frame, same models)
        feature_only = recognize(frame, library, config=replace(config, geometric=GeometricConfig(mode="off")))
        t = time.perf_counter()
        fpfh_result = recognize(frame, library, config=fpfh_config, geometric=fpfh)
        fpfh_seconds = time.perf_counter() - t
        masks = silhouettes(frame, result.detections, by_name)
        verdicts = judge(result.detections, masks, visible)
        fpfh_verdicts = judge(fpfh_result.detections, silhouettes(frame, fpfh_result.detections, by_name), visible)
        found = sorted(v["on"] for v in verdicts if v["verdict"] == "right")
        missed = [name for name, _ in visible["instances"]]
        for name in found:  # each instance once
            missed.remove(name)
        picture = args.pictures / f"recognition_ycbvideo_{Path(source).stem.split('-')[0]}.jpg"
        ok, jpg = cv2.imencode(".jpg", overlay(frame, result.detections, masks, visible),
                               [cv2.IMWRITE_JPEG_QUALITY, args.jpeg_quality])
        atomic_write_bytes(picture, jpg.tobytes())
        records.append({
            "frame_index": frame.index, "source_file": source, "visible": visible,
            "seconds": seconds, "cpu_seconds": result.timings_s.get("total_cpu"),
            "loadavg_before": load_before, "loadavg_after": load_after,
            "timings_s": result.timings_s, "counts": result.counts,
            "detections": [_detection_record(d, v) for d, v in zip(result.detections, verdicts)],
            "found": found, "missed": missed,
            "wrong_label": sum(v["verdict"] == "wrong label" for v in verdicts),
            "false": sum(v["verdict"] == "false" for v in verdicts),
            "feature_only_detections": [{"name": d.name, "score": d.score} for d in feature_only.detections],
            "feature_only_seconds": feature_only.timings_s["total"],
            "fpfh_detections": [{"name": d.name, "score": d.score, **v}
                                for d, v in zip(fpfh_result.detections, fpfh_verdicts)],
            "fpfh_seconds": fpfh_seconds,
            "picture": str(picture.relative_to(REPO)) if picture.is_relative_to(REPO) else str(picture),
            "picture_bytes": len(jpg)})
        log.info("%s: %.2f s (load %.2f), found %s, missed %s, %d wrong label, %d false; FPFH: %s", source, seconds,
                 load_before[0], found, missed, records[-1]["wrong_label"], records[-1]["false"],
                 [(d["name"], d["verdict"], d["on"]) for d in records[-1]["fpfh_detections"]])
        for d in records[-1]["detections"]:
            e = d["evidence"]
            log.info("    %s %.2f: %s on %s; ICP rmse %s, boundary %.2f, normals %s, depth inliers %.2f, free %.2f",
                     d["name"], d["score"], d["verdict"], d["on"], e["icp_rmse_m"], e["boundary_support"] or 0.0,
                     e["normal_agreement"], e["depth_inlier_fraction"], e["free_space_fraction"])
    instances = sum(len(r["visible"]["instances"]) for r in records)
    summary = {
        "instances_visible": instances, "found": sum(len(r["found"]) for r in records),
        "wrong_label": sum(r["wrong_label"] for r in records), "false": sum(r["false"] for r in records),
        "fpfh_found": sum(sum(d["verdict"] == "right" for d in r["fpfh_detections"]) for r in records),
        "fpfh_false_or_wrong": sum(sum(d["verdict"] != "right" for d in r["fpfh_detections"]) for r in records),
        "feature_only_detections": sum(len(r["feature_only_detections"]) for r in records),
        "seconds_per_frame_median": float(np.median([r["seconds"] for r in records])),
        "seconds_per_frame_max": float(np.max([r["seconds"] for r in records])),
        "fpfh_seconds_per_frame_median": float(np.median([r["fpfh_seconds"] for r in records])),
        "stage_seconds_median": {k: float(np.median([r["timings_s"].get(k, 0.0) for r in records]))
                                 for k in records[0]["timings_s"]} if records else {}}
    report = {
        "what": "YCB-Video Xtion demo frames (no ground truth; visible objects written down by eye) with the six YCB "
                "meshes trained --from-mesh; textures not staged, so recognition by the shape source: point-pair-"
                "feature voting (velvet/recognition/ppf.py), ICP, back-projection verification with boundary support "
                "and normal agreement, NMS",
        "judgement": "right = silhouette centroid in the by-eye box of an instance of the same object; false = in "
                     "the box of an unmodelled object (checked before the next) or in no box; wrong label = in the "
                     "box of another modelled object",
        "expected_present": list(EXPECTED_PRESENT), "objects": list(OBJECTS), "models": model_info,
        "train_seconds": train_seconds, "geometric_build_seconds": geometric_build_seconds,
        "fpfh_build_seconds": fpfh_build_seconds, "summary": summary,
        "rerun_recording": None if args.rerun is None else str(args.rerun),
        "config": to_jsonable(config), "frames": records, "loadavg_end": os.getloadavg(),
        "total_seconds": time.perf_counter() - started}
    atomic_write_json(args.out, report)
    log.info("found %d of %d visible instances, %d wrong label, %d false; median %.2f s per frame (FPFH: %d found)",
             summary["found"], instances, summary["wrong_label"], summary["false"],
             summary["seconds_per_frame_median"], summary["fpfh_found"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
