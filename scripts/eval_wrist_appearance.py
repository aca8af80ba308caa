"""Do models trained on a scan's real views recognise the scanned object in the simulated wrist camera?

Issue 11: the wrist camera rendered scanned objects with a texture that smeared unrelated vertex colours
over every face, and a `velvet pick` of a scanned ball saw nothing. This script measures, per way the
camera can show a scanned object, the first look's detections on seeded tables:

- ``old_texture``: the stored (planner-ready, ~20k-face) mesh with the old one-texel-per-vertex texture
  (reproduced here for the before figure);
- ``stored_mesh``: the stored mesh, each face in the mean of its vertex colours (the fallback);
- ``full_mesh``: the full-resolution scan mesh with its vertex colours (what the pipeline renders when the
  database points to it: velvet.execution.scene.camera_appearance);
- ``scan_views_stored`` / ``scan_views_full``: the stored / full-resolution mesh textured from the scan's
  recorded colour images (velvet.execution.camera.scan_view_texture: each face from the view that saw it
  most frontally).

The database is built with the real CLI (``--work DIR``, reused when it exists): a synthetic marker
recording and map, a 60-view synthetic scan of each object (``velvet synth scan`` + ``velvet scan
--target-faces 20000``), pinch grasps (``velvet plan``), and feature models trained on the scan's
recorded views (``velvet train``: never on simulator renders). A detection counts when it names the
object within 5 cm of its simulated pose. Writes docs/results/eval_wrist_appearance.json.

    .venv/bin/python scripts/eval_wrist_appearance.py --objects ball,keg --tables 6
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from velvet.fileio import atomic_write_json

log = logging.getLogger("eval_wrist_appearance")

ROOT = Path(__file__).resolve().parents[1]
#: A detection within this of the simulated pose is the object (velvet.execution.pick.BODY_MATCH_M).
MATCH_M = 0.05
VARIANTS = ("old_texture", "stored_mesh", "full_mesh", "scan_views_stored", "scan_views_full")


def velvet(*args: str) -> None:
    command = [sys.executable, "-c", "import sys; from velvet.cli import main; sys.exit(main(sys.argv[1:]))", *args]
    log.info("velvet %s", " ".join(args))
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL)


def build_database(work: Path, names: list[str]) -> Path:
    """The scanned objects' database in ``work`` (built with the CLI where missing)."""
    db = work / "velvet.db"
    work.mkdir(parents=True, exist_ok=True)
    if not (work / "map.json").exists():
        velvet("synth", "markers", "--out", str(work / "markers"), "--seed", "1", "--force")
        velvet("markers", str(work / "markers"), "--out", str(work / "map.json"))
    from velvet.db import ModelDatabase

    for seed, name in enumerate(names, start=2):
        if db.exists():
            with ModelDatabase.open(db, readonly=True) as opened:
                if opened.has_object(name) and opened.feature_models(name) and opened.grasps(name):
                    continue
        scan = work / f"scan_{name}"
        velvet("synth", "scan", "--object", name, "--markers-from", str(work / "markers"), "--out", str(scan),
               "--seed", str(seed), "--force")
        velvet("scan", str(scan), "--name", name, "--db", str(db), "--map", str(work / "map.json"),
               "--target-faces", "20000", "--replace")
        velvet("plan", "--db", str(db), "--object", name, "--flavor", "pinch", "--count", "20", "--seed", "0")
        velvet("train", "--db", str(db), "--object", name)
    return db


def old_texture(mesh):
    """The wrist camera's texture before the fix: one texel per vertex, each corner on its vertex's texel."""
    from velvet.render import Texture

    image = mesh.vertex_colors.reshape(1, -1, 3).astype(np.uint8)
    uv = np.stack([mesh.faces.astype(np.float64), np.zeros(mesh.faces.shape)], axis=-1)
    return Texture(image, uv, np.repeat(mesh.face_normals()[:, None, :], 3, axis=1))


def looks_of(db, name: str) -> dict:
    """{variant: (camera mesh or None, texture)} of a scanned object."""
    from velvet.execution.camera import vertex_color_texture
    from velvet.execution.scene import full_resolution_mesh

    record = db.get_object(name)
    full = full_resolution_mesh(db, name)
    if full is None:
        raise SystemExit(f"{db.path}: {name!r} has no readable full-resolution scan mesh; re-scan it")
    from velvet.execution.camera import scan_view_texture
    from velvet.execution.scene import recorded_scan_views

    stored = record.mesh
    views = recorded_scan_views(db, name)
    if views is None:
        raise SystemExit(f"{db.path}: the recording of {name!r}'s scan cannot be read")
    (stored_views, covered_stored), (full_views, covered_full) = (scan_view_texture(stored, views),
                                                                 scan_view_texture(full, views))
    log.info("%s: scan-view texture covers %.3f of the stored mesh's faces, %.3f of the full mesh's", name,
             covered_stored, covered_full)
    return {"scan_views_stored": (None, stored_views), "scan_views_full": (full, full_views),
            "old_texture": (None, old_texture(stored)),
            "stored_mesh": (None, vertex_color_texture(stored.vertices, stored.faces, stored.vertex_colors)),
            "full_mesh": (full, vertex_color_texture(full.vertices, full.faces, full.vertex_colors))}


def run_table(db, names: list[str], looks: dict, variant: str, seed: int) -> dict:
    from velvet.execution.pick import open_session
    from velvet.execution.scene import CellConfig, TableObject, seeded_table

    objects = []
    for name in names:
        mesh, texture = looks[name][variant]
        objects.append(TableObject(name, db.get_object(name).mesh, texture, mesh, variant))
    poses = seeded_table([(o.name, o.mesh) for o in objects], rng=np.random.default_rng(seed), config=CellConfig())
    session = open_session(db, names, poses, rng=np.random.default_rng([seed, 1]), table_objects=objects)
    with session.cell:
        t0 = time.perf_counter()
        seen = session.look()
        wall = time.perf_counter() - t0
        truth = {n: o.pose()[:3, 3] for n, o in session.cell.objects.items()}
        step_back = session.look_pose.step_back_m
    found = {}
    for d in seen.detections:
        error = float(np.linalg.norm((seen.T_world_camera @ d.T_camera_object)[:3, 3] - truth[d.name]))
        if error <= MATCH_M and (d.name not in found or error < found[d.name]["error_m"]):
            found[d.name] = {"error_m": round(error, 5), "score": round(float(d.score), 4)}
    false = sum(1 for d in seen.detections if d.name not in found)
    return {"seed": seed, "found": found, "false_detections": false, "look_wall_s": round(wall, 3),
            "look_step_back_m": round(step_back, 3)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", default="ball,keg", help="synthetic objects to scan (comma-separated)")
    parser.add_argument("--tables", type=int, default=6, help="seeded tables per variant")
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated, of " + ", ".join(VARIANTS))
    parser.add_argument("--work", type=Path, default=ROOT / "out" / "eval_wrist_appearance")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "eval_wrist_appearance.json")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    from velvet.db import ModelDatabase

    names = [n.strip() for n in args.objects.split(",") if n.strip()]
    started = time.perf_counter()
    load_start = os.getloadavg()
    db_path = build_database(args.work, names)
    results = {}
    with ModelDatabase.open(db_path, readonly=True) as db:
        looks = {name: looks_of(db, name) for name in names}
        faces = {name: {"stored": len(db.get_object(name).mesh.faces), "full": len(looks[name]["full_mesh"][0].faces)}
                 for name in names}
        for variant in args.variants.split(","):
            tables = []
            for seed in range(args.tables):
                tables.append(run_table(db, names, looks, variant, seed))
                log.info("%s table %d: %s", variant, seed, tables[-1]["found"])
            recall = {name: sum(name in t["found"] for t in tables) / len(tables) for name in names}
            errors = [f["error_m"] for t in tables for f in t["found"].values()]
            results[variant] = {"loadavg_after": list(os.getloadavg()),  # look times compare within one run only
                                "recall": recall, "median_error_m": float(np.median(errors)) if errors else None,
                                "false_detections": sum(t["false_detections"] for t in tables),
                                "median_look_wall_s": float(np.median([t["look_wall_s"] for t in tables])),
                                "tables": tables}
            log.info("%s: recall %s", variant, recall)
    previous = json.loads(args.out.read_text()).get("variants", {}) if args.out.exists() else {}
    results = {**{k: v for k, v in previous.items() if k in VARIANTS}, **results}  # a partial run keeps the rest
    report = {"objects": names, "tables": args.tables, "faces": faces, "match_m": MATCH_M, "variants": results,
              "training": "velvet train on the scan's recorded views", "loadavg_start": list(load_start),
              "loadavg_end": list(os.getloadavg()), "cpu_count": os.cpu_count(), "python": platform.python_version(),
              "seconds": round(time.perf_counter() - started, 1)}
    atomic_write_json(args.out, report)
    print(json.dumps({v: r["recall"] for v, r in results.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
