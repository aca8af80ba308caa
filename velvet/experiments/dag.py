"""Resumable stages: a small DAG whose finished stages are found by their completion markers and not redone.

Every stage writes its outputs into a hidden staging folder beside ``OUT/<stage>`` and renames it into
place when it is done, then writes ``OUT/<stage>/stage.json`` (the completion marker) atomically: the
stage's name, its resolved config, ``inputs_sha256`` (a hash of that config and of the markers of the
stages it depends on, so a changed upstream stage invalidates everything downstream), its summary and
its wall time. A run killed at any moment leaves either a finished stage (folder + marker) or none; a
stage that finished with the same inputs is skipped on the next run.

Long stages keep per-task results in ``OUT/.<stage>.work/`` (written atomically one by one), so a run
killed inside such a stage resumes with the tasks that were missing.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from ..errors import VelvetError
from ..fileio import atomic_write_json, json_bytes, to_jsonable

__all__ = ["Stage", "StageContext", "StageError", "run_stages", "read_marker", "MARKER_NAME", "MARKER_FORMAT"]

log = logging.getLogger(__name__)

#: File name of a stage's completion marker inside its output folder.
MARKER_NAME = "stage.json"
#: Version of the marker layout (a different version is redone, never trusted).
MARKER_FORMAT = 1


class StageError(VelvetError):
    """A stage failed or the output folder holds something that is not a stage's output."""


@dataclass(frozen=True)
class StageContext:
    """What a stage function gets.

    Attributes:
        out: the run's output folder.
        staging: the folder to write this stage's outputs into (renamed to ``out/<name>`` when done).
        work: a folder kept across killed runs for per-task results (deleted when the stage is done).
        inputs: {dependency name: its finished folder}.
        config: the stage's resolved config (JSON-able).
    """

    out: Path
    staging: Path
    work: Path
    inputs: dict[str, Path]
    config: Any


@dataclass(frozen=True)
class Stage:
    """One node of the DAG.

    Attributes:
        name: folder name of its outputs (``OUT/<name>``).
        run: ``run(context) -> summary`` (a JSON-able dict stored in the marker).
        config: its resolved config (a frozen dataclass or JSON-able value; part of the input hash).
        after: names of the stages whose outputs it reads.
    """

    name: str
    run: Callable[[StageContext], dict]
    config: Any
    after: tuple[str, ...] = ()


def read_marker(folder: Path) -> dict | None:
    """The completion marker of a stage folder, or None when it is missing or unreadable."""
    path = Path(folder) / MARKER_NAME
    try:
        marker = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return marker if isinstance(marker, dict) and marker.get("format") == MARKER_FORMAT else None


def _inputs_sha256(stage: Stage, upstream: dict[str, dict]) -> str:
    h = hashlib.sha256(json_bytes({"stage": stage.name, "config": stage.config}, indent=None))
    for name in stage.after:
        h.update(name.encode())
        h.update(upstream[name]["inputs_sha256"].encode())
    return h.hexdigest()


def _order(stages: Sequence[Stage]) -> list[Stage]:
    by_name = {s.name: s for s in stages}
    done: list[Stage] = []
    seen: set[str] = set()

    def visit(stage: Stage, path: tuple[str, ...]) -> None:
        if stage.name in seen:
            return
        if stage.name in path:
            raise StageError(f"stages form a cycle: {' -> '.join(path + (stage.name,))}")
        for dep in stage.after:
            if dep not in by_name:
                raise StageError(f"stage {stage.name!r} depends on unknown stage {dep!r}")
            visit(by_name[dep], path + (stage.name,))
        seen.add(stage.name)
        done.append(stage)

    for stage in stages:
        visit(stage, ())
    return done


def run_stages(out: Path, stages: Sequence[Stage], *, only: Sequence[str] | None = None) -> dict[str, dict]:
    """Run ``stages`` in dependency order into ``out``; returns {name: marker} of every stage.

    A stage whose folder has a marker with the same ``inputs_sha256`` is skipped (``marker["resumed"]``
    is set on the returned copy); one with other inputs is deleted and redone. ``only``: stop after
    these stages (and what they need) are done.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ordered = _order(stages)
    if only is not None:
        wanted = set(only)
        needed: set[str] = set()
        by_name = {s.name: s for s in ordered}

        def need(name: str) -> None:
            if name not in needed:
                needed.add(name)
                for dep in by_name[name].after:
                    need(dep)

        for name in wanted:
            need(name)
        ordered = [s for s in ordered if s.name in needed]
    markers: dict[str, dict] = {}
    for stage in ordered:
        digest = _inputs_sha256(stage, markers)
        final = out / stage.name
        marker = read_marker(final)
        if marker is not None and marker.get("inputs_sha256") == digest:
            log.info("stage %s: done before (%s), not redone", stage.name, final / MARKER_NAME)
            markers[stage.name] = {**marker, "resumed": True}
            continue
        if final.exists():
            if marker is None and any(final.iterdir()):
                raise StageError(f"{final}: exists but holds no stage marker ({MARKER_NAME}); it is not a finished "
                                 "stage of velvet reproduce: remove it or choose another --out")
            log.info("stage %s: inputs changed, redoing it", stage.name)
            shutil.rmtree(final)
        work = out / f".{stage.name}.work"
        work_marker = work / "inputs_sha256.txt"
        if work.exists() and (not work_marker.exists() or work_marker.read_text().strip() != digest):
            shutil.rmtree(work)  # tasks of other inputs must not be mixed in
        work.mkdir(parents=True, exist_ok=True)
        work_marker.write_text(digest + "\n")
        staging = out / f".{stage.name}.staging"
        if staging.exists():
            shutil.rmtree(staging)  # a half-written folder of a killed run
        staging.mkdir(parents=True)
        context = StageContext(out, staging, work, {d: out / d for d in stage.after}, stage.config)
        log.info("stage %s: running", stage.name)
        started = time.perf_counter()
        summary = stage.run(context)
        seconds = time.perf_counter() - started
        marker = {"format": MARKER_FORMAT, "stage": stage.name, "config": to_jsonable(stage.config),
                  "after": list(stage.after), "inputs_sha256": digest, "summary": to_jsonable(summary),
                  "seconds": seconds, "finished_unix": time.time()}
        # the marker goes in last, inside the staging folder, and the folder is renamed in one step: a
        # kill before the rename leaves no finished stage, after it a complete one
        atomic_write_json(staging / MARKER_NAME, marker)
        staging.rename(final)
        shutil.rmtree(work, ignore_errors=True)
        markers[stage.name] = marker
        log.info("stage %s: done in %.1f s", stage.name, seconds)
    return markers
