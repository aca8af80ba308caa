"""``velvet recognize SCENE --db DB --out results.csv``: detect database objects in a recorded or BOP scene."""

from __future__ import annotations

import argparse
import json
import logging
import textwrap
import time
from pathlib import Path

import numpy as np

from ..errors import ConfigError, DatasetError
from ..fileio import StagedOutputs, config_path_for, json_bytes, to_jsonable
from ..progress import track
from ..viz import Recorder
from . import COMMANDS
from ._checks import check_outputs, print_json

log = logging.getLogger(__name__)

#: Version of the evidence JSON layout.
REPORT_FORMAT = 1
#: Width of the pre-wrapped --help paragraphs (the description keeps its paragraph break).
HELP_WIDTH = 100
#: Scene id written for a recorded dataset (it is not a BOP scene and has no number of its own).
RECORDED_SCENE_ID = 0


def register(subparsers, parents) -> None:
    from ..recognition.config import DETECTORS

    parser = subparsers.add_parser(
        "recognize", parents=parents, help=COMMANDS["recognize"],
        description="\n\n".join(textwrap.fill(paragraph, HELP_WIDTH) for paragraph in (
            "Recognise database objects in every frame of SCENE (a recorded dataset, a BOP scene folder or a BOP "
            "split folder of scenes): "
            "depth/normal-aware patches, keypoints matched to the feature graphs, pose hypotheses from "
            "pairwise-consistent matches of a patch and its neighbours, point-to-plane ICP on the depth, "
            "verification by rendering the model at the pose, non-maximum suppression. Writes the BOP results "
            "CSV (scene_id,im_id,obj_id,score,R,t in mm,time; poses of the database object frames) and a JSON "
            "with per-detection evidence and per-stage timings.",
            "obj_id mapping (database name <-> BOP id), first that applies: --obj-ids name=id,...; a scenes.json "
            "next to the BOP scene's split folder (written by `velvet synth clutter`) naming the objects (matched "
            "by database name, or by the generator model the object was scanned from); else the database "
            "objects in name order get ids 1, 2, ... The mapping used is written in the JSON.")),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: velvet recognize out/clutter/test/000006 --db out/velvet.db --out out/results.csv",
    )
    parser.add_argument("scene", type=Path, help="recorded dataset folder, BOP scene folder (scene_camera.json) or a "
                                                 "BOP split folder holding scene folders (e.g. DATASET/test)")
    parser.add_argument("--db", type=Path, required=True, metavar="DB", help="the model database file")
    parser.add_argument("--out", type=Path, required=True, metavar="RESULTS.csv", help="BOP results CSV to write")
    parser.add_argument("--json", type=Path, default=None, metavar="FILE.json",
                        help="per-detection evidence and timings (default: RESULTS.csv with .json)")
    parser.add_argument("--objects", default=None, metavar="A,B",
                        help="recognise only these database objects (default: all)")
    parser.add_argument("--obj-ids", default=None, metavar="NAME=ID,...", help="BOP obj_id of each database object")
    parser.add_argument("--scene-id", type=int, default=None,
                        help="scene_id written to the CSV (default: each BOP scene folder's number, else 0)")
    parser.add_argument("--frames", default=None, metavar="A:B[:STEP]",
                        help="only these frames (a Python-style slice of the frame list)")
    parser.add_argument("--detector", choices=DETECTORS, default=None,
                        help="must match the models' detector (default: theirs)")
    parser.add_argument("--geometric", choices=("off", "auto", "always"), default="off",
                        help="shape-only (point-pair-feature voting) hypotheses (default off): for models with too few "
                             "feature nodes (auto, e.g. trained --from-mesh on an untextured mesh), for every model, or never")
    parser.set_defaults(func=run)


def _parse_names(text: str | None) -> list[str] | None:
    if text is None:
        return None
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise ConfigError(f"--objects {text!r} names no object; give e.g. --objects keg,ball")
    return list(dict.fromkeys(names))


def _parse_obj_ids(text: str) -> dict[str, int]:
    mapping = {}
    for item in text.split(","):
        name, sep, value = item.partition("=")
        try:
            obj_id = int(value)
        except ValueError:
            obj_id = -1
        if not sep or not name.strip() or obj_id < 1:
            raise ConfigError(f"--obj-ids item {item!r} is not NAME=ID with an integer ID >= 1; "
                              "give e.g. --obj-ids keg=3,ball=4")
        mapping[name.strip()] = obj_id
    if len(set(mapping.values())) != len(mapping):
        raise ConfigError(f"--obj-ids {text!r} gives two objects the same id")
    return mapping


def _parse_frames(text: str | None) -> slice:
    if text is None:
        return slice(None)
    try:
        parts = [int(p) if p else None for p in text.split(":")]
        if not 1 <= len(parts) <= 3:
            raise ValueError
        return slice(*parts) if len(parts) > 1 else slice(parts[0], parts[0] + 1)
    except (ValueError, TypeError):
        raise ConfigError(f"--frames {text!r} is not A:B[:STEP] (e.g. 0:10 or ::5)") from None


def _open_scene(path: Path):
    """([(scene_id, im_id, loader)], kind) of a BOP scene, a BOP split folder (scenes as sub-folders) or a
    recorded dataset."""
    from ..datasets import open_dataset
    from ..datasets.bop import read_bop_scene

    def bop_frames(scene_dir: Path):
        scene = read_bop_scene(scene_dir)
        scene_id = int(scene_dir.name) if scene_dir.name.isdigit() else RECORDED_SCENE_ID
        return [(scene_id, im_id, (lambda i=im_id: scene.frame(i))) for im_id in scene.image_ids]

    if (path / "scene_camera.json").exists():
        return bop_frames(path), "bop"
    if not path.exists():
        raise DatasetError(f"{path}: not found; give a recorded dataset (camera.json, color/, depth/), a BOP scene "
                           "folder (scene_camera.json, rgb/, depth/) or a BOP split folder of scenes")
    scene_dirs = sorted(p for p in path.iterdir() if p.is_dir() and (p / "scene_camera.json").exists()) \
        if path.is_dir() and not (path / "camera.json").exists() else []
    if scene_dirs:
        return [f for scene_dir in scene_dirs for f in bop_frames(scene_dir)], "bop split"
    dataset = open_dataset(path)
    return [(RECORDED_SCENE_ID, i, (lambda i=i: dataset[i])) for i in range(len(dataset))], "recorded"


def _scenes_json_ids(scene_dir: Path) -> dict[str, int] | None:
    """Generator object name -> obj_id from the scenes.json `velvet synth clutter` writes beside test/."""
    for candidate in (scene_dir / "scenes.json", scene_dir.parent / "scenes.json",
                      scene_dir.parent.parent / "scenes.json"):
        if candidate.exists():
            try:
                objects = json.loads(candidate.read_text())["objects"]
                return {entry["name"]: int(obj_id) for obj_id, entry in objects.items()}
            except (ValueError, KeyError, TypeError) as error:
                raise DatasetError(f"{candidate}: no readable 'objects' mapping ({error}); pass --obj-ids") from None
    return None


def _obj_ids(args, db, names: list[str], all_names: list[str]) -> tuple[dict[str, int], str]:
    if args.obj_ids is not None:
        mapping = _parse_obj_ids(args.obj_ids)
        missing = [n for n in names if n not in mapping]
        if missing:
            raise ConfigError(f"--obj-ids gives no id for {', '.join(missing)}; add NAME=ID for every recognised "
                              "object (or restrict --objects)")
        return {n: mapping[n] for n in names}, "--obj-ids"
    generator = _scenes_json_ids(args.scene)
    if generator is not None:
        mapping = {}
        for name in names:
            alignment = db.model_alignment(name)
            model_name = alignment.model_name if alignment is not None else name
            if model_name in generator:
                mapping[name] = generator[model_name]
            elif name in generator:
                mapping[name] = generator[name]
        missing = [n for n in names if n not in mapping]
        if missing:
            raise ConfigError(f"scenes.json beside {args.scene} names {', '.join(sorted(generator))} but not "
                              f"{', '.join(missing)}; pass --obj-ids NAME=ID,... or restrict --objects")
        return mapping, "scenes.json"
    return {n: all_names.index(n) + 1 for n in names}, "database name order"


def run(args: argparse.Namespace, recorder: Recorder) -> int:
    from ..datasets.bop import BopResult, write_bop_results
    from ..db import ModelDatabase
    from ..recognition import RecognitionConfig, recognize
    from ..recognition.config import FeatureConfig, GeometricConfig
    from ..recognition.geometric import GeometricLibrary
    from ..recognition.library import ModelLibrary, load_models
    from ..recognition.model import RecognitionError
    from ..recognition.pipeline import check_frame, warm_up

    json_path = args.json or args.out.with_suffix(".json")
    check_outputs({"--out": args.out, "--json": json_path}, db=args.db, with_config=True)
    names = _parse_names(args.objects)
    frame_slice = _parse_frames(args.frames)
    if not args.db.exists():
        raise RecognitionError(f"{args.db}: no such database; scan objects with `velvet scan` and train them with "
                               "`velvet train --db DB --all`")
    frames, scene_kind = _open_scene(args.scene)
    if args.scene_id is not None:
        frames = [(args.scene_id, im_id, load) for _, im_id, load in frames]
    frames = frames[frame_slice]
    if not frames:
        raise ConfigError(f"--frames {args.frames} selects no frame of {args.scene}")
    config = RecognitionConfig()
    with ModelDatabase.open(args.db, create=False, readonly=True) as db:
        all_names = db.object_names()
        models = load_models(db, names, refinement=config.refinement)
        ids, id_source = _obj_ids(args, db, [m.name for m in models], all_names)
    library = ModelLibrary.build(models, config=config.matching)
    if args.detector is not None and args.detector != library.detector:
        raise ConfigError(f"--detector {args.detector}: the models were trained with {library.detector}; retrain "
                          f"them with `velvet train --detector {args.detector}` or drop the option")
    config = RecognitionConfig(features=FeatureConfig(detector=library.detector),
                               geometric=GeometricConfig(mode=args.geometric))
    geometric = GeometricLibrary.build(library, config=config.geometric) if args.geometric != "off" else None
    check_frame(frames[0][2](), source=f"{args.scene}: frame {frames[0][1]}")
    warm_up(library)  # the time column then measures recognition, not library loading
    rows, results = [], []
    started = time.perf_counter()
    for scene_id, im_id, load in track(frames, description="recognising", total=len(frames), unit="frame"):
        frame = load()
        t0 = time.perf_counter()
        result = recognize(frame, library, config=config, recorder=recorder, geometric=geometric)
        seconds = time.perf_counter() - t0
        results.append((scene_id, im_id, result, seconds))
        for detection in result.detections:
            rows.append(BopResult(scene_id=scene_id, im_id=int(im_id), obj_id=ids[detection.name],
                                  score=float(detection.score), R=detection.T_camera_object[:3, :3],
                                  t_m=detection.T_camera_object[:3, 3], time_s=seconds))
    total = time.perf_counter() - started
    stage_names = sorted({k for _, _, r, _ in results for k in r.timings_s})
    mean_timings = {k: float(np.mean([r.timings_s.get(k, 0.0) for _, _, r, _ in results])) for k in stage_names}
    report = {
        "format": REPORT_FORMAT, "scene": str(args.scene), "scene_kind": scene_kind,
        "db": str(args.db), "results_csv": str(args.out), "obj_ids": ids, "obj_id_source": id_source,
        "pose_frame": "database object frame (T_camera_object of the stored mesh)",
        "detector": library.detector, "frames": len(results), "seconds": total,
        "mean_timings_s": mean_timings, "config": to_jsonable(config),
        "images": [{"scene_id": scene_id, "im_id": int(im_id), "seconds": seconds, "counts": r.counts,
                    "timings_s": r.timings_s,
                    "detections": [{**d.to_dict(), "obj_id": ids[d.name]} for d in r.detections]}
                   for scene_id, im_id, r, seconds in results],
    }
    with StagedOutputs() as staged:
        staged.add(json_path, json_bytes(report))
        staged.add(config_path_for(args.out), json_bytes({"type": "RecognitionConfig", "config": to_jsonable(config)}))
        write_bop_results(args.out, rows)
        staged.commit()
    print_json({"frames": len(results), "detections": len(rows), "seconds": round(total, 2),
                "mean_s_per_frame": round(total / len(results), 3), "out": str(args.out), "json": str(json_path)})
    return 0
