"""``velvet train --db DB (--object NAME | --all) [--from-mesh MESH]``: feature-graph models for recognition."""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from ..errors import ConfigError
from ..fileio import atomic_write_json, to_jsonable, write_config
from ..viz import Recorder
from . import COMMANDS
from ._checks import check_outputs, print_json

log = logging.getLogger(__name__)

#: Version of the JSON report layout.
REPORT_FORMAT = 1
#: --from-mesh on a stored object: the file's bounding box must match the stored mesh's within this (m), else the
#: features would be trained in another frame than the one recognition reports poses in.
MESH_FRAME_TOLERANCE_M = 0.01


def register(subparsers, parents) -> None:
    from ..recognition.config import DETECTORS, FeatureConfig, TrainingConfig

    parser = subparsers.add_parser(
        "train", parents=parents, help=COMMANDS["train"],
        description=(
            "Build the feature-graph recognition model of database objects (after Vaskevicius et al. 2012): "
            "keypoints (SIFT, or ORB with --detector orb) on the object's pixels of every view its scan fused "
            "(the stored poses; object pixels = the stored mesh rendered at the view pose), lifted to 3-D with "
            "the depth, merged across views into nodes with covariances from the depth noise model, and edges "
            "between nodes near each other on the surface that were seen together. With --from-mesh, views of a "
            "textured mesh file are rendered instead (an object added to the database from that mesh if it is "
            "not there). The model replaces the object's previous one. Writes a JSON report."),
        epilog="example: velvet train --db out/velvet.db --all",
    )
    parser.add_argument("--db", type=Path, required=True, metavar="DB", help="the model database file")
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--object", action="append", metavar="NAME", dest="objects",
                       help="object to train (repeat for several)")
    which.add_argument("--all", action="store_true", help="train every object in the database")
    parser.add_argument("--from-mesh", type=Path, default=None, metavar="MESH",
                        help="train from renders of this textured mesh (OBJ/PLY/glTF, metres, the object's frame); "
                             "needs exactly one --object")
    parser.add_argument("--detector", choices=DETECTORS, default=FeatureConfig.detector,
                        help="keypoint detector (default: %(default)s; orb is the fast option)")
    parser.add_argument("--max-features", type=int, default=FeatureConfig.max_features,
                        help="keypoints per view (default: %(default)s)")
    parser.add_argument("--views", type=int, default=TrainingConfig.mesh_views,
                        help="rendered views for --from-mesh (default: %(default)s)")
    parser.add_argument("--report", type=Path, default=None, metavar="FILE.json",
                        help="JSON report (default: <DB>.train.json next to the database)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace, recorder: Recorder) -> int:
    from ..datasets import open_dataset
    from ..db import ModelDatabase, validate_name
    from ..recognition.config import FeatureConfig, TrainingConfig
    from ..recognition.model import FORMAT_VERSION, MODEL_KIND, RecognitionError
    from ..recognition.training import (load_textured_mesh, render_mesh_views, scan_training_views,
                                        train_feature_model)

    if args.max_features < 0:
        raise ConfigError(f"--max-features must be >= 0, got {args.max_features}")
    if args.views < 1:
        raise ConfigError(f"--views must be >= 1, got {args.views}")
    config = TrainingConfig(features=FeatureConfig(detector=args.detector, max_features=args.max_features),
                            mesh_views=args.views)
    report_path = args.report or args.db.with_name(args.db.name + ".train.json")
    check_outputs({"--report": report_path}, db=args.db, with_config=True)
    if args.from_mesh is not None and (args.all or len(args.objects) != 1):
        raise ConfigError("--from-mesh trains one object: give exactly one --object NAME")
    if args.from_mesh is None and not args.db.exists():
        raise RecognitionError(f"{args.db}: no such database; create it with `velvet scan` (or give "
                               "--from-mesh MESH with one --object to start one from a mesh)")
    started = time.perf_counter()
    trained = {}
    if args.from_mesh is not None:
        name = validate_name(args.objects[0])
        mesh, texture, file_texture = load_textured_mesh(args.from_mesh)
        if not file_texture:
            log.warning("%s has no usable texture: training on a generated label texture (recognises renders "
                        "of this mesh, not the real object)", args.from_mesh)
        views = render_mesh_views(mesh, texture, config=config)
        model = train_feature_model(name, mesh, views, config=config, recorder=recorder)
        with ModelDatabase.open(args.db, create=True) as db:
            if db.has_object(name):
                stored = db.get_object(name).mesh.bounds()
                if abs(stored - mesh.bounds()).max() > MESH_FRAME_TOLERANCE_M:
                    raise RecognitionError(
                        f"{args.from_mesh}: its bounds {mesh.bounds().round(3).tolist()} m differ from those of the "
                        f"stored {name!r} {stored.round(3).tolist()} m: the model would be trained in another "
                        "frame; give the mesh in the stored object's frame or another --object name")
            else:
                db.add_object(name, mesh, provenance={"source": "velvet train --from-mesh",
                                                      "mesh": str(args.from_mesh.resolve())})
            db.add_feature_model(name, kind=MODEL_KIND, data=model.to_bytes(), format_version=FORMAT_VERSION,
                                 config={"training": to_jsonable(config), "source": str(args.from_mesh),
                                         "file_texture": file_texture})
        trained[name] = model
    else:
        with ModelDatabase.open(args.db, create=False, readonly=True) as db:
            names = db.object_names() if args.all else list(dict.fromkeys(args.objects))
            if not names:
                raise RecognitionError(f"{args.db}: the database holds no objects; add some with `velvet scan`")
            jobs = {}
            for name in names:
                record = db.get_object(name)  # unknown name -> DatabaseError listing the names
                views = db.scan_views(name)
                scans = db.scans(name)
                if not views or not scans:
                    raise RecognitionError(
                        f"{args.db}: object {name!r} has no stored scan views (added without a scan, or scanned "
                        f"before schema v2); re-scan it with `velvet scan`, or train it from a textured mesh with "
                        f"`velvet train --db {args.db} --object {name} --from-mesh MESH`")
                jobs[name] = (record.mesh, views, scans[-1].dataset)
        models = {}
        for name, (mesh, views, dataset_path) in jobs.items():
            dataset = open_dataset(dataset_path)
            models[name] = train_feature_model(name, mesh, scan_training_views(dataset, views), config=config,
                                               recorder=recorder)
        with ModelDatabase.open(args.db, create=False) as db:
            for name, model in models.items():
                db.add_feature_model(name, kind=MODEL_KIND, data=model.to_bytes(), format_version=FORMAT_VERSION,
                                     config={"training": to_jsonable(config), "source": "scan views"})
        trained = models
    report = {"format": REPORT_FORMAT, "db": str(args.db), "seconds": time.perf_counter() - started,
              "format_version": FORMAT_VERSION,
              "objects": {name: {"nodes": m.n_nodes, "descriptors": len(m.descriptors), "edges": len(m.edges),
                                 "views": m.n_views, "detector": m.detector, **m.info}
                          for name, m in trained.items()}}
    atomic_write_json(report_path, report)
    write_config(report_path, config)
    for name, m in trained.items():
        print_json({"name": name, "nodes": m.n_nodes, "edges": len(m.edges), "views": m.n_views,
                    "seconds": round(m.info["seconds"], 2)})
    return 0
