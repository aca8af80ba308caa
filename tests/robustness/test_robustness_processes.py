"""Issue 14, "misleading or missing", with real processes: Ctrl-C and SIGTERM stop `velvet plan` and
its pool at once, a killed parent's workers exit by themselves, a writer blocked by another lock
waits and says so, a plan is refused on a mesh replaced meanwhile, progress is live, --json is
machine-readable, and a database on a read-only file system can be read."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import threading
import time
from pathlib import Path

import psutil
import pytest

from velvet.db import ModelDatabase

from .conftest import VELVET, REPO, box_mesh, database_state, database_with_grasps, one_line_error, run_velvet

#: A plan that takes long enough to be interrupted in the middle (minutes if left alone).
LONG_PLAN = ["--steps", "3000", "--count", "400", "--flavor", "mixed"]
#: A plan that finishes in a few seconds.
SHORT_PLAN = ["--steps", "20", "--max-vertices", "10", "--count", "2", "--flavor", "pinch"]
#: Upper bound for stopping after a signal. The issue measured 5-126 s before; ~1 s here when idle,
#: the bound leaves room for a loaded CI machine (it is a behaviour check, not a benchmark).
STOP_BOUND_S = 15.0
#: How long the planner runs before it is interrupted (past worker start-up, inside the annealing).
RUN_BEFORE_SIGNAL_S = 3.0


def _start_plan(db: Path, tmp_path: Path, *args, env=None) -> subprocess.Popen:
    environment = {**os.environ, "VELVET_PROGRESS": "0", **(env or {})}
    return subprocess.Popen([*VELVET, "plan", "--db", str(db), "--object", "box", "--report",
                             str(tmp_path / "plan.json"), *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=environment, cwd=REPO, preexec_fn=_default_sigint)


def _default_sigint() -> None:
    """In the child: Ctrl-C as in a terminal (a suite run as a background job inherits SIGINT ignored,
    which a program rightly keeps)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _wait_for_line(stream, text: str, timeout_s: float = 120.0) -> list[str]:
    """Lines of ``stream`` up to the first containing ``text`` (read in a thread, so a hang cannot block)."""
    seen: list[str] = []
    found = threading.Event()

    def read():
        for line in stream:
            seen.append(line)
            if text in line:
                found.set()
                return

    threading.Thread(target=read, daemon=True).start()
    assert found.wait(timeout_s), f"{text!r} never appeared: {''.join(seen)[-2000:]}"
    return seen


def _alive(processes) -> list[int]:
    alive = []
    for p in processes:
        try:
            if p.is_running() and p.status() != psutil.STATUS_ZOMBIE:
                alive.append(p.pid)
        except psutil.NoSuchProcess:
            pass
    return alive


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_stops_a_pool_plan_at_once_and_leaves_no_worker(tmp_path, sig, code):
    db = database_with_grasps(tmp_path / "m.db")
    before = database_state(db)
    process = _start_plan(db, tmp_path, *LONG_PLAN, "--workers", "2")
    _wait_for_line(process.stderr, "planning")
    time.sleep(RUN_BEFORE_SIGNAL_S)
    children = psutil.Process(process.pid).children(recursive=True)
    assert len(children) >= 2  # the pool's workers
    sent = time.monotonic()
    process.send_signal(sig)
    process.wait(timeout=120)
    stopped_after = time.monotonic() - sent
    assert process.returncode == code
    assert stopped_after < STOP_BOUND_S
    time.sleep(0.5)
    assert _alive(children) == []
    assert "Traceback" not in process.stderr.read()
    assert database_state(db) == before


def test_workers_exit_when_their_parent_is_killed(tmp_path):
    db = database_with_grasps(tmp_path / "m.db")
    process = _start_plan(db, tmp_path, *LONG_PLAN, "--workers", "2")
    _wait_for_line(process.stderr, "planning")
    time.sleep(RUN_BEFORE_SIGNAL_S)
    children = psutil.Process(process.pid).children(recursive=True)
    process.kill()  # kill -9: no handler runs in the parent
    process.wait(timeout=60)
    deadline = time.monotonic() + STOP_BOUND_S
    while _alive(children) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _alive(children) == []


def test_ctrl_c_stops_a_serial_plan(tmp_path):
    db = database_with_grasps(tmp_path / "m.db")
    process = _start_plan(db, tmp_path, *LONG_PLAN)
    _wait_for_line(process.stderr, "planning")
    time.sleep(RUN_BEFORE_SIGNAL_S)
    sent = time.monotonic()
    process.send_signal(signal.SIGINT)
    process.wait(timeout=120)
    assert process.returncode == 130 and time.monotonic() - sent < STOP_BOUND_S


# --------------------------------------------------------------------------------- locks


def _hold_write_lock(db: Path) -> sqlite3.Connection:
    connection = sqlite3.connect(db, isolation_level=None)
    connection.execute("BEGIN IMMEDIATE")
    return connection


def test_a_writer_blocked_by_another_waits_with_a_message_and_then_stores(tmp_path):
    db = database_with_grasps(tmp_path / "m.db")
    lock = _hold_write_lock(db)
    process = _start_plan(db, tmp_path, *SHORT_PLAN, "--busy-timeout", "60")
    lines = _wait_for_line(process.stderr, "waiting")
    assert any("another process is writing" in line for line in lines)
    lock.execute("ROLLBACK")
    lock.close()
    out, err = process.communicate(timeout=120)
    assert process.returncode == 0, err
    with ModelDatabase.open(db, readonly=True) as handle:
        assert handle.grasp_counts("box")["envelope"] == 2  # pinch replaced, envelope kept


def test_a_busy_timeout_that_runs_out_names_the_option(tmp_path):
    db = database_with_grasps(tmp_path / "m.db")
    before = database_state(db)
    lock = _hold_write_lock(db)
    try:
        result = run_velvet("plan", "--db", db, "--object", "box", *SHORT_PLAN, "--busy-timeout", "0.5",
                            "--report", tmp_path / "p.json")
    finally:
        lock.execute("ROLLBACK")
        lock.close()
    assert "--busy-timeout" in one_line_error(result)
    assert database_state(db) == before
    assert not (tmp_path / "p.json").exists()  # staged, never renamed into place


# --------------------------------------------------------------------------------- mesh binding


def test_a_plan_on_a_mesh_replaced_meanwhile_is_not_stored(tmp_path):
    db = database_with_grasps(tmp_path / "m.db")
    process = _start_plan(db, tmp_path, "--steps", "200", "--count", "6", "--flavor", "pinch", "-v")
    _wait_for_line(process.stderr, "planning")
    with ModelDatabase.open(db) as handle:  # `velvet scan --replace` of the same object, meanwhile
        handle.add_object("box", box_mesh((0.04, 0.04, 0.12)), provenance={"source": "rescan"}, replace=True)
    out, err = process.communicate(timeout=600)
    assert process.returncode == 2
    assert "mesh" in (out + err) and "Traceback" not in err
    with ModelDatabase.open(db, readonly=True) as handle:
        assert handle.grasps("box") == []  # nothing planned on the old mesh landed on the new one
    report = json.loads((tmp_path / "plan.json").read_text())
    assert "box" in report["failed"] and report["objects"] == {}


# --------------------------------------------------------------------------------- progress, --json


def test_plan_progress_is_live_on_a_terminal_and_quiet_when_piped(tmp_path):
    db = database_with_grasps(tmp_path / "m.db")
    process = _start_plan(db, tmp_path, "--steps", "200", "--count", "40", "--flavor", "mixed",
                          env={"VELVET_PROGRESS": "1"})
    chunks: list[tuple[float, str]] = []
    while True:
        chunk = process.stderr.readline()
        if not chunk:
            break
        chunks.append((time.monotonic(), chunk))
    process.wait(timeout=600)
    ended = time.monotonic()
    assert process.returncode == 0
    text = "".join(c for _, c in chunks)
    assert "planning" in text and "1/2" in text
    first_task_done = next(t for t, c in chunks if "1/2" in c)
    assert ended - first_task_done > 0.2  # the bar moved while the second task still ran
    quiet = run_velvet("plan", "--db", db, "--object", "box", *SHORT_PLAN, "--report", tmp_path / "q.json")
    assert quiet.returncode == 0 and "planning:" not in quiet.stderr and "\r" not in quiet.stderr


def test_json_summaries_are_machine_readable(tmp_path):
    db = database_with_grasps(tmp_path / "m.db")
    result = run_velvet("plan", "--db", db, "--object", "box", *SHORT_PLAN, "--report", tmp_path / "p.json", "--json")
    assert result.returncode == 0
    summary = json.loads(result.stdout)
    assert summary["objects"]["box"]["stored"] == json.loads((tmp_path / "p.json").read_text())["objects"]["box"][
        "stored"]
    with ModelDatabase.open(db, readonly=True) as handle:
        assert summary["objects"]["box"]["stored"] == handle.grasp_counts("box")["pinch"]
    result = run_velvet("db", "export", "--db", db, "box", "--grasps", tmp_path / "g.json", "--json")
    exported = json.loads(result.stdout)
    assert exported["grasps"]["path"] == str(tmp_path / "g.json") and exported["grasps"]["count"] >= 2


# --------------------------------------------------------------------------------- read-only file system


def test_a_database_on_a_read_only_file_system_can_be_listed_shown_and_exported(tmp_path):
    from .conftest import _mount, _unmount

    folder = tmp_path / "media"
    folder.mkdir()
    _mount(["-t", "tmpfs", "-o", "size=8m", "tmpfs"], folder)
    try:
        db = database_with_grasps(folder / "m.db")
        subprocess.run(["mount", "-o", "remount,ro", str(folder)], check=True, capture_output=True)
        listed = run_velvet("db", "list", "--db", db, "--json")
        assert listed.returncode == 0, listed.stderr
        assert json.loads(listed.stdout)[0]["grasps"] == {"pinch": 3, "envelope": 2}
        assert run_velvet("db", "show", "--db", db, "box").returncode == 0
        exported = run_velvet("db", "export", "--db", db, "box", "--mesh", tmp_path / "box.ply")
        assert exported.returncode == 0, exported.stderr
        assert (tmp_path / "box.ply").stat().st_size > 0
        # writing is refused in one line, nothing changes
        assert "read-only" in one_line_error(run_velvet("db", "remove", "--db", db, "box"))
    finally:
        _unmount(folder)


def test_markers_json_summary_is_machine_readable(tmp_path):
    from dataclasses import replace

    from velvet.datasets.synth.generate import SynthConfig, synth_markers
    from velvet.datasets.synth.scene import MarkerConfig

    config = replace(SynthConfig(n_views=6, markers=MarkerConfig(count=4)),
                     render=replace(SynthConfig().render, supersampling=1)).ideal()
    recording = synth_markers(tmp_path / "train", config=config, seed=3)
    result = run_velvet("markers", recording, "--out", tmp_path / "map.json", "--json")
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.loads(result.stdout)
    assert summary["map"] == str(tmp_path / "map.json") and (tmp_path / "map.json").exists()
    assert summary["views"] == 6 and 0 < summary["views_registered"] <= 6 and summary["markers"]
