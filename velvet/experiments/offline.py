"""The offline stage from synthetic recordings, built with the project's own commands (as real processes).

The same recipe as scripts/eval_recognition.py (the metrics engineer's): ::

    velvet synth markers --out markers;  velvet markers markers --out map.json
    per object X:  velvet synth scan --object X --markers-from markers --out scan_X
                   velvet scan scan_X --name X --db velvet.db --map map.json --report X.scan.json
    velvet train --db velvet.db --all
    velvet plan --db velvet.db --all --flavor pinch|envelope --count N --energy paper
    velvet synth clutter --out clutter --isolated I --scenes S

so the models the experiments use come from our own scans (meshes, fused view poses, feature models,
grasps), never from the generator's meshes. Each function writes into the folder it is given (a stage's
staging folder) and returns wall seconds per command.
"""

from __future__ import annotations

import logging
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Sequence

from ..errors import VelvetError

__all__ = ["CommandFailed", "velvet_command", "run_velvet", "build_synthetic_data", "build_scans", "train_models",
           "plan_grasps", "copy_database"]

log = logging.getLogger(__name__)

#: Name of the log file each stage's commands append their output to.
COMMAND_LOG = "commands.log"


class CommandFailed(VelvetError):
    """A velvet command of the offline stage exited with an error."""


def velvet_command() -> list[str]:
    """How this Python runs the velvet CLI in a child process."""
    return [sys.executable, "-m", "velvet.cli"]


def run_velvet(args: Sequence, *, log_path: Path) -> float:
    """Run ``velvet ARGS`` (output appended to ``log_path``); seconds. Raises CommandFailed naming the log."""
    cmd = velvet_command() + [str(a) for a in args]
    started = time.perf_counter()
    with open(log_path, "a") as out:
        out.write("$ velvet " + " ".join(str(a) for a in args) + "\n")
        out.flush()
        status = subprocess.run(cmd, stdout=out, stderr=subprocess.STDOUT).returncode
    if status != 0:
        raise CommandFailed(f"`velvet {' '.join(str(a) for a in args)}` failed with status {status}; its output is "
                            f"in {log_path}")
    seconds = time.perf_counter() - started
    log.info("velvet %s: %.1f s", " ".join(str(a) for a in args[:2]), seconds)
    return seconds


def build_synthetic_data(dest: Path, *, objects: Sequence[str], markers_seed: int, marker_views: int, scan_seed: int,
                         scan_views: int,
                         clutter_seed: int, isolated: int, scenes: int, supersampling: int) -> dict:
    """Marker recording, one scan recording per object, and the S^I/S^C clutter set, into ``dest``."""
    log_path = dest / COMMAND_LOG
    seconds = {"synth_markers": run_velvet(["synth", "markers", "--out", dest / "markers", "--seed", markers_seed,
                                            "--views", marker_views, "--supersampling", supersampling, "-q"], log_path=log_path)}
    for name in objects:
        seconds[f"synth_scan_{name}"] = run_velvet(
            ["synth", "scan", "--object", name, "--markers-from", dest / "markers", "--out", dest / f"scan_{name}",
             "--seed", scan_seed, "--views", scan_views, "--supersampling", supersampling, "-q"], log_path=log_path)
    seconds["synth_clutter"] = run_velvet(
        ["synth", "clutter", "--out", dest / "clutter", "--seed", clutter_seed, "--isolated", isolated, "--scenes",
         scenes, "--supersampling", supersampling, "-q"], log_path=log_path)
    return seconds


def build_scans(data: Path, dest: Path, *, objects: Sequence[str]) -> dict:
    """The marker map and a scan of every object into ``dest/velvet.db`` (reports beside it)."""
    log_path = dest / COMMAND_LOG
    seconds = {"markers": run_velvet(["markers", data / "markers", "--out", dest / "map.json", "-q"],
                                     log_path=log_path)}
    for name in objects:
        seconds[f"scan_{name}"] = run_velvet(
            ["scan", data / f"scan_{name}", "--name", name, "--db", dest / "velvet.db", "--map", dest / "map.json",
             "--report", dest / f"{name}.scan.json", "-q"], log_path=log_path)
    return seconds


def copy_database(source: Path, dest: Path) -> Path:
    """Copy a (closed) model database file; a stage changes only its own copy."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(source, dest)
    return dest


def train_models(db: Path, *, log_path: Path) -> dict:
    return {"train": run_velvet(["train", "--db", db, "--all", "-q"], log_path=log_path)}


def plan_grasps(db: Path, *, flavours: Sequence[str], count: int, energy: str, seed: int, steps: int | None,
                max_vertices: int | None, workers: int, log_path: Path) -> dict:
    """``velvet plan --all`` once per flavour (each replaces only that flavour's grasps)."""
    seconds = {}
    for flavour in flavours:
        args = ["plan", "--db", db, "--all", "--flavor", flavour, "--count", count, "--energy", energy, "--seed", seed,
                "--workers", workers, "--report", db.with_name(f"plan_{flavour}.json"), "-q"]
        if steps is not None:
            args += ["--steps", steps]
        if max_vertices is not None:
            args += ["--max-vertices", max_vertices]
        seconds[f"plan_{flavour}"] = run_velvet(args, log_path=log_path)
    return seconds
