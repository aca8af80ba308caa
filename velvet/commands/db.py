"""``velvet db list|show|export|remove --db DB``: look into and maintain the model database."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ..db import DEFAULT_BUSY_TIMEOUT_S, FLAVOURS, GraspRecord, ModelDatabase, ObjectRecord
from ..errors import DatabaseError
from ..fileio import StagedOutputs, json_bytes
from ..viz import Recorder
from . import COMMANDS
from ._checks import check_outputs, print_json

#: Mesh export formats by file extension (PLY keeps float64 vertices exactly; GLB stores float32).
MESH_FORMATS = {".ply": "ply", ".obj": "obj", ".glb": "glb"}
#: Version of the grasps JSON layout written by `velvet db export --grasps`.
GRASPS_JSON_FORMAT = 1
#: `show --rerun` logs at most this many grasp frames per object (a rerun scene stays responsive).
MAX_LOGGED_GRASPS = 200
#: Length of the logged gripper approach axis (+y), metres: a few centimetres reads well next to a mug.
GRASP_AXIS_LENGTH_M = 0.03


def register(subparsers, parents) -> None:
    parser = subparsers.add_parser(
        "db", help=COMMANDS["db"],
        description=(
            "Inspect and maintain a velvet model database (one SQLite file holding object meshes, scans, "
            "feature models and grasps). Reading never creates a file."
        ),
    )
    db_commands = parser.add_subparsers(dest="db_command", metavar="ACTION", required=True)
    database = argparse.ArgumentParser(add_help=False)
    database.add_argument("--db", type=Path, required=True, metavar="DB", help="the model database file")
    common = [*parents, database]

    list_parser = db_commands.add_parser(
        "list", parents=common, help="list the objects with their counts of scans and grasps",
        description="List every object: diameter, triangles, scans, feature models and grasps per flavour.")
    list_parser.add_argument("--json", action="store_true", help="print the list as JSON")
    list_parser.set_defaults(func=run_list)

    show_parser = db_commands.add_parser(
        "show", parents=common, help="show one object in detail",
        description=("Show one object: diameter, bounds, triangle count, provenance, its scans with metrics, "
                     "feature models and grasp counts by flavour. With --rerun, log its mesh and grasp frames."))
    show_parser.add_argument("name", help="object name")
    show_parser.add_argument("--json", action="store_true", help="print the details as JSON")
    show_parser.set_defaults(func=run_show)

    export_parser = db_commands.add_parser(
        "export", parents=common, help="export an object's mesh (PLY/OBJ/GLB) and grasps (JSON)",
        description=("Write an object's mesh to a file whose extension picks the format (.ply keeps float64 "
                     "vertices exactly, .obj, .glb) and/or its grasps to JSON (flavour, T_object_gripper, "
                     "alpha_rad, energy, planner config). Files are written atomically."))
    export_parser.add_argument("name", help="object name")
    export_parser.add_argument("--mesh", type=Path, metavar="FILE", help="mesh output: .ply, .obj or .glb")
    export_parser.add_argument("--grasps", type=Path, metavar="FILE.json", help="grasps output (JSON)")
    export_parser.add_argument("--flavour", "--flavor", choices=FLAVOURS, default=None,
                               help="export only grasps of this flavour (default: all)")
    export_parser.add_argument("--json", action="store_true",
                               help="print a one-line JSON summary of what was written on stdout")
    export_parser.set_defaults(func=run_export)

    remove_parser = db_commands.add_parser(
        "remove", parents=common, help="remove objects with their scans, feature models and grasps",
        description=("Remove objects (and everything stored for them) in one transaction; asks nothing. "
                     "An unknown name removes nothing."))
    remove_parser.add_argument("names", nargs="+", metavar="NAME", help="object names")
    remove_parser.add_argument("--busy-timeout", type=float, default=DEFAULT_BUSY_TIMEOUT_S, metavar="S",
                               help="wait this long for another writer to finish, seconds "
                                    f"(default {DEFAULT_BUSY_TIMEOUT_S:g})")
    remove_parser.set_defaults(func=run_remove)


def _open_for_reading(path: Path) -> ModelDatabase:
    return ModelDatabase.open(path, create=False, readonly=True)


def run_list(args: argparse.Namespace, recorder: Recorder) -> int:
    with _open_for_reading(args.db) as db:
        summaries = db.list_objects()
    if args.json:
        print(json.dumps([
            {"name": s.name, "diameter_m": s.diameter_m, "vertices": s.n_vertices, "triangles": s.n_faces,
             "scans": s.n_scans, "feature_models": s.n_feature_models, "grasps": s.grasps_by_flavour,
             "created": s.created}
            for s in summaries], indent=2))
        return 0
    if not summaries:
        print(f"{args.db}: no objects (add some with `velvet scan DATASET --name NAME --db {args.db}`)")
        return 0
    width = max(len("name"), *(len(s.name) for s in summaries))
    header = f"{'name':<{width}}  {'diameter':>9}  {'triangles':>9}  {'scans':>5}  {'features':>8}  " + "  ".join(
        f"{f:>8}" for f in FLAVOURS)
    print(header)
    for s in summaries:
        print(f"{s.name:<{width}}  {1000 * s.diameter_m:>6.1f} mm  {s.n_faces:>9}  {s.n_scans:>5}  "
              f"{s.n_feature_models:>8}  " + "  ".join(f"{s.grasps_by_flavour[f]:>8}" for f in FLAVOURS))
    return 0


def describe(db: ModelDatabase, name: str) -> tuple[dict, ObjectRecord, list[GraspRecord]]:
    """Details of one object as a JSON-able dict (what `velvet db show` prints), its record and grasps."""
    record = db.get_object(name)
    mesh = record.mesh
    bounds = mesh.bounds()
    grasps = db.grasps(name)
    energies = {f: [g.energy for g in grasps if g.flavour == f] for f in FLAVOURS}
    return {
        "name": record.name,
        "id": record.id,
        "created": record.created,
        "diameter_m": record.diameter_m,
        "bounds_m": {"min": bounds[0].tolist(), "max": bounds[1].tolist()},
        "size_m": (bounds[1] - bounds[0]).tolist(),
        "vertices": int(len(mesh.vertices)),
        "triangles": int(len(mesh.faces)),
        "area_m2": mesh.area(),
        "volume_m3": mesh.volume(),
        "vertex_colors": mesh.vertex_colors is not None,
        "provenance": record.provenance,
        "scans": [{"id": s.id, "dataset": s.dataset, "created": s.created, "metrics": s.metrics}
                  for s in db.scans(name)],
        "feature_models": [{"id": f.id, "kind": f.kind, "bytes": len(f.data), "created": f.created}
                           for f in db.feature_models(name)],
        "grasps": {f: {"count": len(e), "energy_min": min(e) if e else None, "energy_max": max(e) if e else None}
                   for f, e in energies.items()},
    }, record, grasps


def run_show(args: argparse.Namespace, recorder: Recorder) -> int:
    with _open_for_reading(args.db) as db:
        details, record, grasps = describe(db, args.name)
    if recorder is not None and recorder.enabled:
        # the object frame is the world here; grasps in the object frame under the object (viz.py's tree)
        recorder.log_object(record.name, mesh=record.mesh)
        shown = grasps[:MAX_LOGGED_GRASPS]
        for flavour in sorted({g.flavour for g in shown}):
            recorder.log_grasps(record.name, np.stack([g.T_object_gripper for g in shown if g.flavour == flavour]),
                                group=flavour, length_m=GRASP_AXIS_LENGTH_M, static=True)
        for i, grasp in enumerate(shown):  # each grasp's gripper frame, numbered as in `db export --grasps`
            recorder.transform(f"world/objects/{record.name}/grasps/{grasp.flavour}/{i}", grasp.T_object_gripper,
                               static=True)
    if args.json:
        print(json.dumps(details, indent=2))
        return 0
    d = details
    fmt3 = lambda v: " ".join(f"{1000 * x:.1f}" for x in v)  # noqa: E731
    lines = [
        f"object       {d['name']} (id {d['id']}, stored {d['created']})",
        f"diameter     {1000 * d['diameter_m']:.1f} mm",
        f"bounds (mm)  min {fmt3(d['bounds_m']['min'])}  max {fmt3(d['bounds_m']['max'])}  size {fmt3(d['size_m'])}",
        f"mesh         {d['triangles']} triangles, {d['vertices']} vertices, area {1e4 * d['area_m2']:.1f} cm^2, "
        f"volume {1e6 * d['volume_m3']:.1f} cm^3{', vertex colours' if d['vertex_colors'] else ''}",
        f"provenance   {json.dumps(brief(d['provenance']), sort_keys=True)}",
        f"scans        {len(d['scans']) or 'none'}",
    ]
    for s in d["scans"]:
        lines.append(f"  #{s['id']} {s['dataset']} ({s['created']})")
        for key, value in sorted(s["metrics"].items()):
            lines.append(f"      {key}: {json.dumps(brief(value), sort_keys=True)}")
    if d["scans"]:
        lines.append("      (all details: velvet db show --json)")
    lines.append(f"features     {len(d['feature_models']) or 'none'}")
    for f in d["feature_models"]:
        lines.append(f"  #{f['id']} {f['kind']} ({f['bytes']} bytes, {f['created']})")
    counts = []
    for flavour, g in d["grasps"].items():
        energy = f" (energy {g['energy_min']:.4g} .. {g['energy_max']:.4g})" if g["count"] else ""
        counts.append(f"{flavour} {g['count']}{energy}")
    lines.append(f"grasps       {', '.join(counts)}")
    print("\n".join(lines))
    return 0


#: In the text view, containers longer than this are summarised by their size (per-view tracker
#: details of a 60-view scan would fill screens); --json prints everything.
BRIEF_MAX_ITEMS = 12


def brief(value, *, max_items: int = BRIEF_MAX_ITEMS):
    """A JSON value shortened for reading: long dicts/lists become "<N entries>", floats 4 digits."""
    if isinstance(value, dict):
        if len(value) > max_items:
            return f"<{len(value)} entries>"
        return {k: brief(v, max_items=max_items) for k, v in value.items()}
    if isinstance(value, list):
        if len(value) > max_items:
            return f"<{len(value)} items>"
        return [brief(v, max_items=max_items) for v in value]
    if isinstance(value, float):
        return float(f"{value:.4g}")
    return value


def mesh_file_bytes(mesh, suffix: str) -> bytes:
    """The mesh encoded for a file extension in MESH_FORMATS."""
    file_type = MESH_FORMATS[suffix]
    if file_type == "ply":
        return mesh.to_ply_bytes()
    exported = mesh.to_trimesh().export(file_type=file_type)
    return exported.encode("utf-8") if isinstance(exported, str) else bytes(exported)


def run_export(args: argparse.Namespace, recorder: Recorder) -> int:
    if args.mesh is None and args.grasps is None:
        raise DatabaseError(
            "velvet db export: nothing to export; give --mesh FILE.ply|.obj|.glb and/or --grasps FILE.json")
    if args.mesh is not None and args.mesh.suffix.lower() not in MESH_FORMATS:
        raise DatabaseError(f"{args.mesh}: unknown mesh format {args.mesh.suffix or '(no extension)'!r}; "
                            f"use one of {', '.join(MESH_FORMATS)}")
    if args.grasps is not None and args.grasps.suffix.lower() != ".json":
        raise DatabaseError(f"{args.grasps}: grasps are exported as JSON; name the file *.json")
    check_outputs({"--mesh": args.mesh, "--grasps": args.grasps}, db=args.db)
    with _open_for_reading(args.db) as db:
        record = db.get_object(args.name)
        grasps = db.grasps(args.name, flavour=args.flavour) if args.grasps is not None else []
        configs = db.planner_configs({g.planner_config_id for g in grasps}) if grasps else {}
    written = {}
    with StagedOutputs() as outputs:  # both files or neither
        if args.mesh is not None:
            outputs.add(args.mesh, mesh_file_bytes(record.mesh, args.mesh.suffix.lower()))
            written["mesh"] = {"path": str(args.mesh), "triangles": int(len(record.mesh.faces))}
        if args.grasps is not None:
            outputs.add(args.grasps, json_bytes({
                "format": GRASPS_JSON_FORMAT,
                "object": record.name,
                "database": str(args.db),
                "frames": "T_object_gripper maps gripper-frame points (palm centre, +y approach, +x closing) "
                          "to the object frame, metres",
                "planner_configs": {str(i): c for i, c in configs.items()},
                "grasps": [{"id": g.id, "flavour": g.flavour, "T_object_gripper": g.T_object_gripper.tolist(),
                            "alpha_rad": g.alpha_rad, "energy": g.energy, "planner_config_id": g.planner_config_id}
                           for g in grasps],
            }))
            written["grasps"] = {"path": str(args.grasps), "count": len(grasps)}
        outputs.commit()
    if args.json:
        print_json({"object": record.name, "db": str(args.db), **written})
        return 0
    if "mesh" in written:
        print(f"wrote {args.mesh} ({written['mesh']['triangles']} triangles)")
    if "grasps" in written:
        print(f"wrote {args.grasps} ({len(grasps)} grasps)")
    return 0


def run_remove(args: argparse.Namespace, recorder: Recorder) -> int:
    with ModelDatabase.open(args.db, create=False, busy_timeout_s=args.busy_timeout) as db:
        removed = db.remove_objects(args.names)
    for r in removed:
        print(f"removed {r.name}: {r.n_scans} scans, {r.n_feature_models} feature models, {r.n_grasps} grasps")
    return 0
