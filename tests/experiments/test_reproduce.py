"""`velvet reproduce` end to end at a tiny size, and a run killed with SIGKILL midway then resumed to the same result.

Everything is real: the velvet commands as child processes (synthetic recordings, scan, train, plan), the
recogniser, pybullet + OMPL feasibility tests, the clear pipeline, matplotlib. Tiny: one object (box_flat),
16-view marker and 10-view scan recordings, one S^I observation, one S^C scene, 2 grasps per flavour from 20
sampled vertices. At load ~20 on 2 cores this takes minutes, not seconds (the offline stage alone runs 7
velvet processes; this file took 13.5 min at load ~20 with all-vertex plans, 3 min at load ~7 now).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from velvet.experiments.dag import MARKER_NAME, read_marker
from velvet.experiments.reproduce import STAGE_NAMES

pytestmark = pytest.mark.slow

#: The tiny study (see the module docstring).
TINY = ["--quick", "--objects", "box_flat", "--grasps", "2", "--chunk", "1", "--marker-views", "16",
        "--scan-views", "10", "--planner-steps", "3000", "--planner-vertices", "20", "--workers", "2"]
#: Stages the resumed run must find finished (copied from the first run).
REUSED = ("data", "scans", "train", "plan")
#: Longest wait for the killed run to reach the feasibility stage, seconds (load ~20 here).
KILL_WAIT_S = 600.0


def _velvet(*args, **kwargs) -> subprocess.Popen:
    env = {**os.environ, "VELVET_PROGRESS": "0"}
    return subprocess.Popen([sys.executable, "-m", "velvet.cli", "reproduce", *map(str, args)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kwargs)


def _run(*args) -> str:
    process = _velvet(*args)
    output, _ = process.communicate()
    assert process.returncode == 0, output
    return output


#: Detections of two runs agree to this (relative and absolute): float64 rounding of a reordered sum.
SAME_RESULT_TOLERANCE = 1e-9


def _same_detections(a: list[list[dict]], b: list[list[dict]]) -> bool:
    if [[d["name"] for d in frame] for frame in a] != [[d["name"] for d in frame] for frame in b]:
        return False
    return all(np.allclose(x["T_world_object"], y["T_world_object"], rtol=SAME_RESULT_TOLERANCE,
                           atol=SAME_RESULT_TOLERANCE)
               and abs(x["score"] - y["score"]) <= SAME_RESULT_TOLERANCE
               for frame_a, frame_b in zip(a, b) for x, y in zip(frame_a, frame_b))


def _rows(out: Path) -> list[dict]:
    return json.loads((out / "feasibility" / "feasibility.json").read_text())["rows"]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("reproduce") / "tiny"
    _run("--out", out, *TINY, "--clearing-scenes", "1")
    return out


def test_tiny_run_writes_every_stage_and_the_report(tiny_run):
    for name in STAGE_NAMES:
        marker = read_marker(tiny_run / name)
        assert marker is not None and marker["stage"] == name
    rows = _rows(tiny_run)
    observations = json.loads((tiny_run / "recognition" / "recognition.json").read_text())["observations"]
    detected = sum(len(o["detections"]) for o in observations)
    assert len(rows) == detected
    for row in rows:  # every grasp of every detected object was tested, per flavour
        assert row["tested"] == {"pinch": 2, "envelope": 2}
        assert 0 <= row["feasible"]["mixed"] <= row["feasible"]["pinch"] + row["feasible"]["envelope"]
    table = json.loads((tiny_run / "report" / "table_ii.json").read_text())
    assert set(table["checks"]) == {"pinch_more_feasible_than_envelope_in_isolation",
                                    "pinch_more_feasible_than_envelope_in_clutter",
                                    "envelope_difficulty_grows_with_clutter",
                                    "mixed_not_significantly_better_than_envelope"}
    assert table["paper_table_ii"]["5"]["pinch"] == [7.5, 12.3]
    assert (tiny_run / "report" / "fig8.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (tiny_run / "report" / "report.md").read_text()
    assert "| 5 |" in report and "7.5 ± 12.3" in report
    clearing = json.loads((tiny_run / "clearing" / "clearing.json").read_text())
    assert clearing["available"] and len(clearing["runs"]) == 2  # with and without pull-in
    assert {r["pull_in"] for r in clearing["runs"]} == {True, False}


def test_a_second_run_finds_every_stage_done(tiny_run):
    before = {name: read_marker(tiny_run / name)["finished_unix"] for name in STAGE_NAMES}
    output = _run("--out", tiny_run, *TINY, "--clearing-scenes", "1", "--json")
    summary = json.loads(output.strip().splitlines()[-1])
    assert all(summary[name]["resumed"] for name in STAGE_NAMES)
    assert {name: read_marker(tiny_run / name)["finished_unix"] for name in STAGE_NAMES} == before


def test_killed_midway_then_resumed_gives_the_same_result(tiny_run, tmp_path):
    out = tmp_path / "killed"
    out.mkdir()
    for name in REUSED:  # finished stages of the first run: found, not redone
        shutil.copytree(tiny_run / name, out / name)
    shutil.copytree(tiny_run / "cache", out / "cache")  # the convex parts (content-addressed)
    reused = {name: read_marker(out / name)["finished_unix"] for name in REUSED}
    process = _velvet("--out", out, *TINY, "--clearing-scenes", "0", start_new_session=True)
    deadline = time.monotonic() + KILL_WAIT_S
    # killed inside the feasibility stage, once its first task result is saved (recognition done)
    while not list((out / ".feasibility.work").glob("task_*.json")):
        assert process.poll() is None, process.stdout.read()
        assert time.monotonic() < deadline, "the feasibility stage did not start in time"
        time.sleep(0.1)
    os.killpg(process.pid, signal.SIGKILL)  # the run and its worker processes
    process.wait()
    process.stdout.close()
    assert read_marker(out / "recognition") is not None and read_marker(out / "feasibility") is None
    _run("--out", out, *TINY, "--clearing-scenes", "0")
    timing = read_marker(out / "feasibility")["summary"]["timing"]
    assert timing["resumed"] >= 1 and timing["run_now"] >= 1  # the saved tasks were kept, the rest run
    assert {name: read_marker(out / name)["finished_unix"] for name in REUSED} == reused
    for name in STAGE_NAMES:
        assert read_marker(out / name) is not None
    assert _rows(out) == _rows(tiny_run)
    recognised = json.loads((out / "recognition" / "recognition.json").read_text())["observations"]
    first = json.loads((tiny_run / "recognition" / "recognition.json").read_text())["observations"]
    # the same detections; two processes' multi-threaded reductions (OpenCV, Open3D) may differ in the last bits
    assert _same_detections([o["detections"] for o in recognised], [o["detections"] for o in first])
