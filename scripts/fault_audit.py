"""The issue-14 fault matrix, run as real `velvet` processes; counts and per-case rows to JSON.

Every case runs `velvet ...` (the installed command of this checkout) as a subprocess against real
faults: read-only and full tmpfs mounts, over-long names, a file where a folder should be, the
database as an output path, held SQLite locks, real signals, damaged database fields, bad units and
names in recordings. Each case declares what a correct answer is:

  clear    exit 2 with exactly one "error:" line and no traceback
  handled  the command does the right thing (its own check says so), e.g. a numeric frame order,
           a quiet exit into a closed pipe, a wait for a lock then success, no worker left after SIGTERM

and the outcome is classified as one of: clear, handled, traceback (a Python traceback, a crash by
signal), data_lost (the database or a user's file changed or vanished when it must not), silent_wrong
(exit 0, or the check failed, where the case expected a refusal or a specific result), unclear (an
error, but not one line / not exit 2). Mount-based cases are "skipped" when mounting is not permitted.

    .venv/bin/python scripts/fault_audit.py [--out docs/results/fault_audit.json] [--only NAME ...]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

REPO = Path(__file__).resolve().parents[1]
VELVET = [str(REPO / ".venv" / "bin" / "velvet")] if (REPO / ".venv" / "bin" / "velvet").exists() else [
    sys.executable, "-m", "velvet.cli"]
#: Exit statuses of a command stopped by SIGINT / SIGTERM / a closed pipe (128 + signal number).
EXIT_INTERRUPTED, EXIT_TERMINATED, EXIT_BROKEN_PIPE = 130, 143, 141
#: A signal must stop `velvet plan` (and its pool) within this bound (issue: 5-126 s before).
STOP_BOUND_S = 15.0
#: Per-command time limit; a hang counts as "unclear".
TIMEOUT_S = 900
#: A planner budget small enough for the matrix (the result is not judged, only what is stored).
FAST_PLAN = ["--steps", "20", "--max-vertices", "10", "--count", "2", "--flavor", "pinch"]
LONG_PLAN = ["--steps", "3000", "--count", "400", "--flavor", "mixed"]
FULL_TMPFS_BYTES = 64 * 1024


# ------------------------------------------------------------------------------------------ fixtures


class Mounts:
    """Read-only and full tmpfs mounts made on demand, unmounted at the end."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.made: list[Path] = []
        self.allowed: bool | None = None

    def _mount(self, name: str, options: str) -> Path | None:
        target = self.root / name
        target.mkdir(parents=True, exist_ok=True)
        result = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(target)], capture_output=True)
        if result.returncode != 0:
            self.allowed = False
            return None
        self.allowed = True
        self.made.append(target)
        return target

    def readonly(self, name: str, content: Callable[[Path], None] | None = None) -> Path | None:
        target = self._mount(name, "size=8m")
        if target is None:
            return None
        if content is not None:
            content(target)
        subprocess.run(["mount", "-o", "remount,ro", str(target)], check=True, capture_output=True)
        return target

    def full(self, name: str) -> Path | None:
        target = self._mount(name, f"size={FULL_TMPFS_BYTES}")
        if target is None:
            return None
        fd = os.open(target / "filler", os.O_WRONLY | os.O_CREAT)
        try:
            while True:
                os.write(fd, b"\0" * 512)
        except OSError:
            pass
        finally:
            os.close(fd)
        return target

    def close(self) -> None:
        for target in reversed(self.made):
            subprocess.run(["umount", "-l", str(target)], capture_output=True)


def box_mesh(extents=(0.05, 0.07, 0.10)):
    import trimesh

    from velvet.mesh import Mesh

    tm = trimesh.creation.box(extents=extents).subdivide_to_size(0.01)
    return Mesh(np.asarray(tm.vertices) + [0, 0, extents[2] / 2], tm.faces)


def make_database(path: Path) -> Path:
    """Object "box" with 3 pinch and 2 envelope hand-made grasps."""
    from velvet.db import GraspRecord, ModelDatabase

    with ModelDatabase.open(path) as db:
        db.add_object("box", box_mesh(), provenance={"source": "fault_audit"})
        grasps = []
        for i, flavour in enumerate(["pinch"] * 3 + ["envelope"] * 2):
            T = np.eye(4)
            T[:3, 3] = [0.0, -0.1 - 0.01 * i, 0.05]
            grasps.append(GraspRecord(flavour=flavour, T_object_gripper=T, alpha_rad=0.3, energy=-1.0 - i))
        db.add_grasps("box", grasps, planner_config={"audit": True})
    return path


def database_state(path: Path):
    from velvet.db import ModelDatabase

    try:
        with ModelDatabase.open(path, readonly=True) as db:
            return {n: (db.mesh_ply_bytes(n), [(g.id, g.T_object_gripper.tobytes()) for g in db.grasps(n)])
                    for n in db.object_names()}
    except Exception as error:  # a destroyed database is the finding
        return f"unreadable: {error}"


def small_recording(root: Path, n: int, *, depth_m=lambda i: 0.5 + 0.01 * i) -> Path:
    from velvet.camera import PinholeCamera
    from velvet.datasets import DatasetWriter

    camera = PinholeCamera(64, 48, 50.0, 50.0, 31.5, 23.5)
    with DatasetWriter(root, camera, depth_scale=1000.0) as writer:
        for i in range(n):
            writer.add(np.full((48, 64, 3), i, np.uint8), np.full((48, 64), depth_m(i), np.float32))
    return root


def set_camera(root: Path, **changes) -> None:
    data = json.loads((root / "camera.json").read_text())
    data.update(changes)
    (root / "camera.json").write_text(json.dumps(data))


def write_raw_depth(root: Path, raw: np.ndarray) -> None:
    import cv2

    for p in (root / "depth").iterdir():
        cv2.imwrite(str(p), raw.astype(np.uint16))


# ------------------------------------------------------------------------------------------- running


@dataclass
class Run:
    returncode: int | None
    stdout: str
    stderr: str
    seconds: float
    extra: dict = field(default_factory=dict)


def velvet(*args, env=None, timeout=TIMEOUT_S, stdout=None) -> Run:
    environment = {**os.environ, "VELVET_PROGRESS": "0", **(env or {})}
    started = time.monotonic()
    try:
        result = subprocess.run([*VELVET, *map(str, args)], capture_output=stdout is None, stdout=stdout,
                                stderr=subprocess.PIPE if stdout is not None else None, text=True, env=environment,
                                timeout=timeout, cwd=REPO)
    except subprocess.TimeoutExpired as error:
        return Run(None, str(error.stdout or ""), str(error.stderr or "") + "\n(timed out)", time.monotonic() - started)
    return Run(result.returncode, result.stdout or "", result.stderr or "", time.monotonic() - started)


def _default_sigint() -> None:
    """In the child: Ctrl-C as in a terminal. A shell's background job (`cmd &`) inherits SIGINT ignored,
    and a program that finds it ignored rightly keeps it so; the matrix tests the foreground case."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start_velvet(*args, env=None) -> subprocess.Popen:
    environment = {**os.environ, "VELVET_PROGRESS": "0", **(env or {})}
    return subprocess.Popen([*VELVET, *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=environment, cwd=REPO, preexec_fn=_default_sigint)


def wait_for_line(stream, text: str, timeout_s: float = 300.0) -> tuple[bool, list[str]]:
    seen: list[str] = []
    found = threading.Event()

    def read():
        for line in stream:
            seen.append(line)
            if text in line:
                found.set()
                return

    threading.Thread(target=read, daemon=True).start()
    return found.wait(timeout_s), seen


def error_lines(run: Run) -> list[str]:
    """The error lines of a run: the CLI's "velvet X: error: ..." and logged "ERROR ..." lines (a per-object
    failure of `velvet plan` is logged, the other objects still being stored)."""
    return [line for line in run.stderr.splitlines() if ": error: " in line or line.startswith("ERROR ")]


def crashed(run: Run) -> bool:
    return (run.returncode is not None and run.returncode < 0) or "Traceback" in run.stderr \
        or "Fatal Python error" in run.stderr or "Segmentation fault" in run.stderr


@dataclass
class Case:
    name: str
    row: str  # the issue section: data_lost, silent_wrong, traceback, misleading
    expect: str  # "clear" or "handled"
    run: Callable[[Path, Mounts], tuple[Run | None, bool, bool]]
    """(work dir, mounts) -> (run or None if skipped, data_ok, check_ok)."""


def classify(case: Case, run: Run | None, data_ok: bool, check_ok: bool) -> str:
    if run is None:
        return "skipped"
    if crashed(run):
        return "traceback"
    if not data_ok:
        return "data_lost"
    if case.expect == "clear":
        if run.returncode == 2 and len(error_lines(run)) == 1 and check_ok:
            return "clear"
        return "silent_wrong" if run.returncode == 0 else "unclear"
    return "handled" if check_ok else "silent_wrong"


# -------------------------------------------------------------------------------------------- cases


def plan_args(db: Path, *extra) -> list:
    return ["plan", "--db", db, "--object", "box", *FAST_PLAN, *extra]


def refused_keeps_db(make_args, *, message: str = "") -> Callable:
    """A case: the command (built from a fresh database) must be refused and leave the database as it was."""
    def run(work: Path, mounts: Mounts):
        db = make_database(work / "m.db")
        before = database_state(db)
        args = make_args(work, db, mounts)
        if args is None:
            return None, True, True
        result = velvet(*args)
        return result, database_state(db) == before, message.lower() in result.stderr.lower()
    return run


def case_list() -> list[Case]:
    cases: list[Case] = []

    def add(name, row, expect, run):
        cases.append(Case(name, row, expect, run))

    # ---------------------------------------------------------------- data lost: the database as an output
    add("plan --report DB", "data_lost", "clear", refused_keeps_db(
        lambda w, db, m: plan_args(db, "--report", db), message="model database"))
    add("plan --report DB-wal", "data_lost", "clear", refused_keeps_db(
        lambda w, db, m: plan_args(db, "--report", db.with_name(db.name + "-wal")), message="model database"))

    def hard_link(w, db, name):
        os.link(db, w / name)
        return w / name

    add("plan --report hard link of DB", "data_lost", "clear", refused_keeps_db(
        lambda w, db, m: plan_args(db, "--report", hard_link(w, db, "link.json")), message="model database"))
    add("scan --mesh-out DB", "data_lost", "clear", refused_keeps_db(
        lambda w, db, m: ["scan", small_recording(w / "rec", 2), "--name", "x", "--db", db, "--mesh-out", db],
        message="model database"))
    add("scan --mesh-out hard link .ply of DB", "data_lost", "clear", refused_keeps_db(
        lambda w, db, m: ["scan", small_recording(w / "rec", 2), "--name", "x", "--db", db, "--mesh-out",
                          hard_link(w, db, "x.ply")], message="model database"))
    add("scan --report DB", "data_lost", "clear", refused_keeps_db(
        lambda w, db, m: ["scan", small_recording(w / "rec", 2), "--name", "x", "--db", db, "--report", db],
        message="model database"))
    add("db export --mesh hard link .ply of DB", "data_lost", "clear", refused_keeps_db(
        lambda w, db, m: ["db", "export", "--db", db, "box", "--mesh", hard_link(w, db, "x.ply")],
        message="model database"))
    add("plan --count 0", "data_lost", "clear", refused_keeps_db(
        lambda w, db, m: ["plan", "--db", db, "--object", "box", "--count", "0"], message="--count"))
    add("plan --max-vertices 0", "data_lost", "clear", refused_keeps_db(
        lambda w, db, m: ["plan", "--db", db, "--object", "box", "--max-vertices", "0"], message="--max-vertices"))

    def mixed_one(work, mounts):
        db = make_database(work / "m.db")
        before = database_state(db)
        result = velvet("plan", "--db", db, "--object", "box", "--flavor", "mixed", "--count", "1", "--steps", "20",
                        "--max-vertices", "10", "--report", work / "r.json")
        from velvet.db import ModelDatabase

        with ModelDatabase.open(db, readonly=True) as handle:
            envelope_kept = handle.grasp_counts("box")["envelope"] == 2
        return result, envelope_kept, result.returncode == 0 and before is not None
    add("plan --flavor mixed --count 1 keeps the envelope grasps", "data_lost", "handled", mixed_one)

    def synth_force(prepare, message=""):
        def run(work, mounts):
            target, precious = prepare(work)
            before = {p: p.read_bytes() for p in precious}
            result = velvet("synth", "scan", "--out", target, "--views", "1", "--supersampling", "1", "--ideal",
                            "--force")
            kept = all(p.exists() and p.read_bytes() == data for p, data in before.items())
            return result, kept, message in result.stderr
        return run

    def folder_with_db(work):
        folder = work / "work"
        folder.mkdir()
        make_database(folder / "models.db")
        (folder / "notes.txt").write_text("mine\n")
        return folder, [folder / "models.db", folder / "notes.txt"]

    def recording_with_db(work):
        folder = small_recording(work / "rec", 2)
        make_database(folder / "groundtruth.db")
        return folder, [folder / "groundtruth.db"]

    def a_file(work):
        (work / "data.bin").write_bytes(b"precious")
        return work / "data.bin", [work / "data.bin"]

    add("synth --force --out folder holding a database", "data_lost", "clear", synth_force(folder_with_db,
                                                                                        "models.db"))
    add("synth --force --out recording with a database inside", "data_lost", "clear",
        synth_force(recording_with_db, "groundtruth.db"))
    add("synth --force --out a file", "data_lost", "clear", synth_force(a_file, "is a file"))

    def synth_force_own(work, mounts):
        folder = small_recording(work / "rec", 3)
        result = velvet("synth", "scan", "--out", folder, "--views", "1", "--supersampling", "1", "--ideal", "--force")
        return result, True, result.returncode == 0 and len(list((folder / "color").iterdir())) == 1
    add("synth --force replaces its own recording", "data_lost", "handled", synth_force_own)

    # ---------------------------------------------------------------- data lost: outputs that fail
    def report_fault(kind):
        def make(w, db, mounts):
            if kind == "readonly":
                folder = mounts.readonly("ro")
                return None if folder is None else plan_args(db, "--report", folder / "p.json")
            if kind == "full":
                folder = mounts.full("full")
                return None if folder is None else plan_args(db, "--report", folder / "p.json")
            if kind == "long_name":
                return plan_args(db, "--report", w / ("n" * 300 + ".json"))
            if kind == "parent_is_file":
                (w / "afile").write_text("x")
                return plan_args(db, "--report", w / "afile" / "p.json")
            (w / "afolder").mkdir()
            return plan_args(db, "--report", w / "afolder")
        return make

    for kind in ("readonly", "full", "long_name", "parent_is_file", "target_is_folder"):
        add(f"plan --report on {kind}", "data_lost", "clear", refused_keeps_db(report_fault(kind)))

    def scan_full_disk(work, mounts):
        from velvet.datasets.synth import SynthConfig, synth_scan

        db = make_database(work / "m.db")
        before = database_state(db)
        recording = synth_scan(work / "scan", config=SynthConfig(n_views=2).ideal(), seed=1)
        folder = mounts.full("full_scan")
        if folder is None:
            return None, True, True
        result = velvet("scan", recording, "--name", "newbox", "--db", db, "--mesh-out", folder / "newbox.ply",
                        "--voxel-size", "0.004", "--no-track")
        return result, database_state(db) == before, "disk is full" in result.stderr
    add("scan --mesh-out on a full disk (after the whole scan)", "data_lost", "clear", scan_full_disk)
    add("scan --report on a read-only folder", "data_lost", "clear", refused_keeps_db(
        lambda w, db, m: None if (f := m.readonly("ro_scan")) is None else
        ["scan", small_recording(w / "rec", 2), "--name", "x", "--db", db, "--report", f / "x.json"]))

    def export_fault(kind):
        def run(work, mounts):
            db = make_database(work / "m.db")
            if kind == "readonly":
                folder = mounts.readonly("ro_export")
                if folder is None:
                    return None, True, True
                mesh = folder / "box.ply"
            elif kind == "full":
                folder = mounts.full("full_export")
                if folder is None:
                    return None, True, True
                mesh = folder / "box.ply"
            elif kind == "parent_is_file":
                (work / "afile").write_text("x")
                mesh = work / "afile" / "box.ply"
            elif kind == "target_is_folder":
                (work / "box.ply").mkdir()
                mesh = work / "box.ply"
            else:
                mesh = work / ("n" * 300 + ".ply")
            result = velvet("db", "export", "--db", db, "box", "--mesh", mesh, "--grasps", work / "g.json")
            return result, True, not (work / "g.json").exists()  # both files or neither
        return run

    for kind in ("readonly", "full", "parent_is_file", "target_is_folder", "long_name"):
        add(f"db export --mesh on {kind}", "traceback", "clear", export_fault(kind))

    def synth_fault(kind):
        def run(work, mounts):
            if kind == "readonly":
                folder = mounts.readonly("ro_synth")
            elif kind == "full":
                folder = mounts.full("full_synth")
            else:
                (work / "afile").write_text("x")
                folder = work / "afile"
            if folder is None:
                return None, True, True
            result = velvet("synth", "scan", "--out", folder / "rec", "--views", "1", "--supersampling", "1",
                            "--ideal")
            return result, True, True
        return run

    for kind in ("readonly", "full", "parent_is_file"):
        add(f"synth --out on {kind}", "traceback", "clear", synth_fault(kind))

    def fuse_fault(kind):
        def run(work, mounts):
            root = small_recording(work / "rec", 2)
            (root / "poses.txt").write_text("0 0 0 0 0 0 0 1\n1 0.01 0 0 0 0 0 1\n")
            if kind == "readonly":
                folder = mounts.readonly("ro_fuse")
                if folder is None:
                    return None, True, True
                out = folder / "m.ply"
            else:
                (work / "afile").write_text("x")
                out = work / "afile" / "m.ply"
            result = velvet("fuse", root, "--out", out, "--voxel-size", "0.01", "-v")
            return result, True, "fusing views" not in result.stderr  # refused before the work
        return run

    for kind in ("readonly", "parent_is_file"):
        add(f"fuse --out on {kind}", "traceback", "clear", fuse_fault(kind))

    def convert_force(work, mounts):
        source = small_recording(work / "src", 2)
        target = work / "mine"
        target.mkdir()
        (target / "thesis.tex").write_text("months of work\n")
        result = velvet("convert", "pairs", source, "--out", target, "--intrinsics", "50", "50", "31.5", "23.5",
                        "--depth-scale", "1000", "--force")
        kept = (target / "thesis.tex").exists()
        return result, kept, "thesis.tex" in result.stderr
    add("convert --force --out a folder that is not a recording", "data_lost", "clear", convert_force)

    def convert_readonly(work, mounts):
        folder = mounts.readonly("ro_convert")
        if folder is None:
            return None, True, True
        result = velvet("convert", "pairs", small_recording(work / "src", 2), "--out", folder / "out", "--intrinsics",
                        "50", "50", "31.5", "23.5", "--depth-scale", "1000")
        return result, True, True
    add("convert --out on readonly", "traceback", "clear", convert_readonly)

    # ---------------------------------------------------------------- silent wrong results
    def numeric_order(work, mounts):
        root = small_recording(work / "rec", 20)
        for folder in ("color", "depth"):
            for p in sorted((root / folder).iterdir()):
                p.rename(p.with_name(f"{int(p.stem)}{p.suffix}"))
        (root / "poses.txt").write_text("".join(f"{k} 0 0 {0.001 * k} 0 0 0 1\n" for k in range(20)))
        result = velvet("info", root, "--json")
        probe = subprocess.run([sys.executable, "-c", (
            "import sys, numpy as np; from velvet.datasets import open_dataset; d = open_dataset(sys.argv[1]); "
            "print(all(abs(float(np.median(d[i].depth_m)) - (0.5 + 0.01 * i)) < 1e-3 for i in range(20)))"),
            str(root)], capture_output=True, text=True, cwd=REPO)
        return result, True, result.returncode == 0 and probe.stdout.strip() == "True"
    add("frames 0.png..19.png read in numeric order", "silent_wrong", "handled", numeric_order)

    def ambiguous(work, mounts):
        root = small_recording(work / "rec", 3)
        for folder in ("color", "depth"):
            for p in sorted((root / folder).iterdir()):
                p.rename(p.with_name(f"{int(p.stem)}{p.suffix}"))
            shutil.copy(root / folder / "2.png", root / folder / "002.png")
        result = velvet("info", root)
        return result, True, "ambiguous" in result.stderr
    add("frames 2.png and 002.png refused", "silent_wrong", "clear", ambiguous)

    def whole_metres(work, mounts):
        root = small_recording(work / "rec", 1)
        raw = np.ones((48, 64))
        raw[:, 32:] = 2
        write_raw_depth(root, raw)
        set_camera(root, depth_scale=1.0)
        result = velvet("info", root)
        return result, True, "whole metres" in result.stderr
    add("depth_scale 1 on whole-metre depth", "silent_wrong", "clear", whole_metres)

    def mm_as_5000(work, mounts):
        root = small_recording(work / "rec", 1)
        write_raw_depth(root, 650 + np.arange(48 * 64).reshape(48, 64) % 100)
        set_camera(root, depth_scale=5000.0)
        result = velvet("info", root)
        return result, True, "depth_scale 1000" in result.stderr
    add("depth_scale 5000 on millimetre depth", "silent_wrong", "clear", mm_as_5000)

    def mesh_replaced(work, mounts):
        from velvet.db import ModelDatabase

        db = make_database(work / "m.db")
        process = start_velvet("plan", "--db", db, "--object", "box", "--steps", "200", "--count", "6", "--flavor",
                               "pinch", "--report", work / "p.json")
        ok, seen = wait_for_line(process.stderr, "planning")
        with ModelDatabase.open(db) as handle:
            handle.add_object("box", box_mesh((0.04, 0.04, 0.12)), provenance={"source": "rescan"}, replace=True)
        out, err = process.communicate(timeout=TIMEOUT_S)
        run = Run(process.returncode, out, "".join(seen) + err, 0.0)
        with ModelDatabase.open(db, readonly=True) as handle:
            no_grasps_on_new_mesh = handle.grasps("box") == []
        return run, no_grasps_on_new_mesh, ok and "mesh" in err
    add("plan while the object's mesh is replaced", "silent_wrong", "clear", mesh_replaced)

    # ---------------------------------------------------------------- tracebacks -> one line
    def simple(args_of, message=""):
        def run(work, mounts):
            args = args_of(work)
            result = velvet(*args)
            return result, True, message in result.stderr
        return run

    for value in ("inf", "nan"):
        add(f"scan --voxel-size {value}", "traceback", "clear", simple(
            lambda w, v=value: ["scan", small_recording(w / "rec", 2), "--name", "x", "--db", w / "m.db",
                                "--voxel-size", v], "--voxel-size"))
        add(f"fuse --voxel-size {value}", "traceback", "clear", simple(
            lambda w, v=value: ["fuse", small_recording(w / "rec", 2), "--out", w / "m.ply", "--voxel-size", v],
            "--voxel-size"))
    add("plan --seed -1", "traceback", "clear", simple(
        lambda w: ["plan", "--db", make_database(w / "m.db"), "--object", "box", "--seed", "-1"], "--seed"))
    add("synth --seed -1", "traceback", "clear", simple(
        lambda w: ["synth", "markers", "--out", w / "s", "--seed", "-1"], "--seed"))
    for value in ("-1", "nan"):
        add(f"scan --max-memory-gb {value}", "misleading", "clear", simple(
            lambda w, v=value: ["scan", small_recording(w / "rec", 2), "--name", "x", "--db", w / "m.db",
                                "--max-memory-gb", v], "--max-memory-gb"))

    def two_distortion(w):
        root = small_recording(w / "rec", 1)
        set_camera(root, distortion=[0.1, 0.01])
        return ["info", root]
    add("camera.json with 2 distortion coefficients", "traceback", "clear", simple(two_distortion, "distortion"))

    def zero_quaternion(command):
        def args(w):
            root = small_recording(w / "rec", 2)
            (root / "poses.txt").write_text("0 0 0 0 0 0 0 1\n1 0 0 0.1 0 0 0 0\n")
            return ["info", root] if command == "info" else ["fuse", root, "--out", w / "m.ply", "--voxel-size", "0.01"]
        return args
    add("zero quaternion in poses.txt (info)", "traceback", "clear", simple(zero_quaternion("info"), "quaternion"))
    add("zero quaternion in poses.txt (fuse)", "traceback", "clear", simple(zero_quaternion("fuse"), "quaternion"))

    def rerun_readonly(work, mounts):
        folder = mounts.readonly("ro_rerun")
        if folder is None:
            return None, True, True
        result = velvet("info", small_recording(work / "rec", 1), "--rerun", folder / "x.rrd")
        return result, True, "--rerun" in result.stderr
    add("--rerun into a read-only folder", "traceback", "clear", rerun_readonly)
    add("--rerun under a file", "traceback", "clear", simple(
        lambda w: (w / "afile").write_text("x") and ["info", small_recording(w / "rec", 1), "--rerun",
                                                     w / "afile" / "x.rrd"], "--rerun"))

    def spawn_without_display(work, mounts):
        env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
        started = time.monotonic()
        result = subprocess.run([*VELVET, "info", str(small_recording(work / "rec", 1)), "--rerun-spawn"],
                                capture_output=True, text=True, env=env, timeout=TIMEOUT_S, cwd=REPO)
        run = Run(result.returncode, result.stdout, result.stderr, time.monotonic() - started)
        return run, True, "--rerun-spawn" in result.stderr
    add("--rerun-spawn without a display", "traceback", "clear", spawn_without_display)

    def closed_pipe(work, mounts):
        db = make_database(work / "m.db")
        read_end, write_end = os.pipe()
        os.close(read_end)
        try:
            result = velvet("db", "show", "--db", db, "box", "--json", stdout=write_end)
        finally:
            os.close(write_end)
        return result, True, result.returncode == EXIT_BROKEN_PIPE and result.stderr.strip() == ""
    add("output into a closed pipe (| head)", "traceback", "handled", closed_pipe)

    def damaged_json(work, mounts):
        db = make_database(work / "m.db")
        with sqlite3.connect(db) as connection:
            connection.execute("UPDATE objects SET provenance = '{\"source\": ' WHERE name = 'box'")
        result = velvet("db", "show", "--db", db, "box")
        return result, True, "provenance" in result.stderr and "'box'" in result.stderr
    add("damaged provenance JSON in the database", "traceback", "clear", damaged_json)

    def memory_error(work, mounts):
        root = small_recording(work / "rec", 2, depth_m=lambda i: 0.8)
        (root / "poses.txt").write_text("0 0 0 0 0 0 0 1\n1 0.01 0 0 0 0 0 1\n")
        # the address space is capped below what this volume needs, so numpy's allocation fails
        command = "ulimit -v 1900000; exec " + " ".join(map(str, [*VELVET, "fuse", root, "--out", work / "m.ply",
                                                                   "--voxel-size", "0.001", "--box", "-1", "-1", "0",
                                                                   "1", "1", "1.2", "--max-memory-gb", "100"]))
        started = time.monotonic()
        result = subprocess.run(["bash", "-c", command], capture_output=True, text=True, timeout=TIMEOUT_S, cwd=REPO,
                                env={**os.environ, "VELVET_PROGRESS": "0"})
        run = Run(result.returncode, result.stdout, result.stderr, time.monotonic() - started)
        return run, True, "memory" in result.stderr
    add("MemoryError (address space capped below the volume)", "traceback", "clear", memory_error)

    # ---------------------------------------------------------------- misleading or missing
    def memory_suggestion(work, mounts):
        root = small_recording(work / "rec", 2)
        (root / "poses.txt").write_text("0 0 0 0 0 0 0 1\n1 0.01 0 0 0 0 0 1\n")
        box = ["--box", "0", "0", "0", "0.4", "0.4", "0.4"]
        first = velvet("fuse", root, "--out", work / "m.ply", "--voxel-size", "0.0002", "--max-memory-gb", "1", *box)
        import re

        match = re.search(r"--voxel-size ([0-9.]+)", first.stderr)
        if match is None:
            return first, True, False
        second = velvet("fuse", root, "--out", work / "m.ply", "--voxel-size", match.group(1), "--max-memory-gb", "1",
                        *box)
        first.extra = {"suggested_voxel_size_m": float(match.group(1)), "second_exit": second.returncode,
                       "second_error": error_lines(second)}
        return first, True, "GiB" not in second.stderr or second.returncode == 0
    add("memory refusal suggests a voxel size that passes", "misleading", "clear", memory_suggestion)

    def busy_timeout_runs_out(work, mounts):
        db = make_database(work / "m.db")
        before = database_state(db)
        lock = sqlite3.connect(db, isolation_level=None)
        lock.execute("BEGIN IMMEDIATE")
        try:
            result = velvet(*plan_args(db, "--busy-timeout", "0.5", "--report", work / "p.json"))
        finally:
            lock.execute("ROLLBACK")
            lock.close()
        return result, database_state(db) == before, "--busy-timeout" in result.stderr
    add("writer blocked by a lock: timeout names --busy-timeout", "misleading", "clear", busy_timeout_runs_out)

    def busy_waits(work, mounts):
        db = make_database(work / "m.db")
        lock = sqlite3.connect(db, isolation_level=None)
        lock.execute("BEGIN IMMEDIATE")
        process = start_velvet(*plan_args(db, "--report", work / "p.json"))
        ok, seen = wait_for_line(process.stderr, "waiting")
        lock.execute("ROLLBACK")
        lock.close()
        out, err = process.communicate(timeout=TIMEOUT_S)
        return Run(process.returncode, out, "".join(seen) + err, 0.0), True, ok and process.returncode == 0
    add("writer blocked by a lock waits with a message, then stores", "misleading", "handled", busy_waits)

    def signal_case(sig, workers, expected):
        def run(work, mounts):
            import psutil

            db = make_database(work / "m.db")
            before = database_state(db)
            process = start_velvet("plan", "--db", db, "--object", "box", *LONG_PLAN, "--workers", workers,
                                   "--report", work / "p.json")
            ok, seen = wait_for_line(process.stderr, "planning")
            time.sleep(3.0)
            children = psutil.Process(process.pid).children(recursive=True)
            sent = time.monotonic()
            process.send_signal(sig)
            out, err = process.communicate(timeout=TIMEOUT_S)
            stop_s = time.monotonic() - sent
            time.sleep(0.5)
            alive = [c.pid for c in children if c.is_running() and c.status() != psutil.STATUS_ZOMBIE]
            result = Run(process.returncode, out, "".join(seen) + err, stop_s,
                         extra={"stop_s": round(stop_s, 2), "workers_left": len(alive), "children": len(children)})
            return result, database_state(db) == before, (ok and process.returncode == expected
                                                          and stop_s < STOP_BOUND_S and not alive)
        return run
    add("Ctrl-C during a 2-worker plan", "misleading", "handled", signal_case(signal.SIGINT, "2", EXIT_INTERRUPTED))
    add("SIGTERM during a 2-worker plan", "misleading", "handled", signal_case(signal.SIGTERM, "2", EXIT_TERMINATED))
    add("Ctrl-C during a serial plan", "misleading", "handled", signal_case(signal.SIGINT, "1", EXIT_INTERRUPTED))

    def readonly_db(work, mounts):
        folder = mounts.readonly("ro_db", content=lambda f: make_database(f / "m.db"))
        if folder is None:
            return None, True, True
        listed = velvet("db", "list", "--db", folder / "m.db", "--json")
        try:
            ok = json.loads(listed.stdout)[0]["grasps"] == {"pinch": 3, "envelope": 2}
        except (ValueError, LookupError):
            ok = False
        return listed, True, listed.returncode == 0 and ok
    add("db list of a database on a read-only file system", "misleading", "handled", readonly_db)

    def umask_case(work, mounts):
        db = make_database(work / "m.db")
        result = velvet("db", "export", "--db", db, "box", "--mesh", work / "box.ply", "--json")
        mode = (work / "box.ply").stat().st_mode & 0o777 if (work / "box.ply").exists() else None
        umask = os.umask(0)
        os.umask(umask)
        expected = 0o666 & ~umask
        result.extra = {"mode": oct(mode) if mode is not None else None, "expected": oct(expected)}
        return result, True, mode == expected
    add("written files follow the umask", "misleading", "handled", umask_case)

    def json_summaries(work, mounts):
        db = make_database(work / "m.db")
        plan = velvet(*plan_args(db, "--report", work / "p.json", "--json"))
        export = velvet("db", "export", "--db", db, "box", "--grasps", work / "g.json", "--json")
        try:
            ok = json.loads(plan.stdout)["objects"]["box"]["stored"] >= 0 and json.loads(export.stdout)["grasps"]
        except (ValueError, LookupError, TypeError):
            ok = False
        return plan, True, bool(ok)
    add("plan and db export --json", "misleading", "handled", json_summaries)
    return cases


# ------------------------------------------------------------------------------------------- main


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "results" / "fault_audit.json")
    parser.add_argument("--only", nargs="*", default=None, help="run only cases whose name contains one of these")
    args = parser.parse_args()
    def stop(signum, frame):  # SIGTERM: still unmount and clean up (the finally below)
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    started = time.monotonic()
    load_before = os.getloadavg()
    cases = case_list()
    if args.only:
        cases = [c for c in cases if any(word in c.name for word in args.only)]
    rows = []
    root = Path(tempfile.mkdtemp(prefix="velvet-fault-audit."))
    mounts = Mounts(root / "mounts")
    try:
        for k, case in enumerate(cases):
            work = root / f"case{k:03d}"
            work.mkdir()
            t0 = time.monotonic()
            try:
                run, data_ok, check_ok = case.run(work, mounts)
                outcome = classify(case, run, data_ok, check_ok)
            except Exception as error:  # the audit itself failed on this case: say so, do not hide it
                run, data_ok, check_ok, outcome = None, True, False, f"audit_error: {type(error).__name__}: {error}"
            row = {"case": case.name, "row": case.row, "expect": case.expect, "outcome": outcome,
                   "exit": None if run is None else run.returncode, "seconds": round(time.monotonic() - t0, 2),
                   "error_line": (error_lines(run)[0][:300] if run is not None and error_lines(run) else None),
                   "data_ok": data_ok, "check_ok": check_ok}
            if run is not None and run.extra:
                row["extra"] = run.extra
            if run is not None and outcome in ("traceback", "unclear", "silent_wrong"):
                row["stderr_tail"] = run.stderr[-800:]
            rows.append(row)
            print(f"[{k + 1}/{len(cases)}] {outcome:12s} {case.name} ({row['seconds']} s)", flush=True)
    finally:
        mounts.close()
        shutil.rmtree(root, ignore_errors=True)
    outcomes = [r["outcome"] for r in rows]
    counts = {"cases": len(rows),
              **{key: outcomes.count(key) for key in ("clear", "handled", "skipped", "unclear")},
              "tracebacks": outcomes.count("traceback"), "silent_wrong": outcomes.count("silent_wrong"),
              "data_lost": outcomes.count("data_lost"),
              "audit_errors": sum(o.startswith("audit_error") for o in outcomes)}
    report = {"generator": "scripts/fault_audit.py", "issue": 14, "counts": counts,
              "mounts_permitted": mounts.allowed, "seconds": round(time.monotonic() - started, 1),
              "loadavg_before": load_before, "loadavg_after": os.getloadavg(), "cpus": os.cpu_count(),
              "python": sys.version.split()[0], "cases": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(counts))
    return 0


if __name__ == "__main__":
    sys.exit(main())
