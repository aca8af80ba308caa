"""Real faults for the robustness tests: read-only and full file systems (tmpfs mounts), databases.

Tests run as root in CI, where ``chmod`` does not stop writes; a read-only mount does. When the
process may not mount (no CAP_SYS_ADMIN), the tests that need one are skipped with that reason.
"""

from __future__ import annotations

import errno
import os
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest
import trimesh

from velvet.db import ModelDatabase
from velvet.mesh import Mesh

REPO = Path(__file__).resolve().parents[2]
VELVET = [sys.executable, "-m", "velvet.cli"]
#: Size of the "full disk": big enough for the mount itself, far too small for any report or mesh.
FULL_TMPFS_BYTES = 64 * 1024


def _mount(args: list[str], target: Path) -> None:
    result = subprocess.run(["mount", *args, str(target)], capture_output=True, text=True)
    if result.returncode != 0:
        pytest.skip(f"cannot mount a test file system here ({result.stderr.strip() or result.returncode}); "
                    "run as root with CAP_SYS_ADMIN to inject read-only / full-disk faults")


def _unmount(target: Path) -> None:
    subprocess.run(["umount", "-l", str(target)], capture_output=True)


@pytest.fixture
def readonly_dir(tmp_path):
    """A folder on a read-only tmpfs (holding one file, ``existing.txt``)."""
    target = tmp_path / "readonly"
    target.mkdir()
    _mount(["-t", "tmpfs", "-o", "size=1m", "tmpfs"], target)
    try:
        (target / "existing.txt").write_text("kept\n")
        subprocess.run(["mount", "-o", "remount,ro", str(target)], check=True, capture_output=True)
        with pytest.raises(OSError) as probe:
            (target / "probe").write_text("x")
        assert probe.value.errno == errno.EROFS
        yield target
    finally:
        _unmount(target)


@pytest.fixture
def full_dir(tmp_path):
    """A folder on a tmpfs filled up to the last byte (creating empty files still works, writing data does not)."""
    target = tmp_path / "full"
    target.mkdir()
    _mount(["-t", "tmpfs", "-o", f"size={FULL_TMPFS_BYTES}", "tmpfs"], target)
    try:
        fd = os.open(target / "filler", os.O_WRONLY | os.O_CREAT)
        try:
            while True:
                os.write(fd, b"\0" * 512)
        except OSError as error:
            assert error.errno == errno.ENOSPC
        finally:
            os.close(fd)
        yield target
    finally:
        _unmount(target)


def box_mesh(extents=(0.05, 0.07, 0.10)) -> Mesh:
    tm = trimesh.creation.box(extents=extents).subdivide_to_size(0.01)
    return Mesh(np.asarray(tm.vertices) + [0, 0, extents[2] / 2], tm.faces)


def database_with_grasps(path: Path) -> Path:
    """A database with object "box" holding 3 pinch and 2 envelope grasps (hand-made, so planning is not needed)."""
    from velvet.db import GraspRecord

    with ModelDatabase.open(path) as db:
        db.add_object("box", box_mesh(), provenance={"source": "test"})
        grasps = []
        for i, flavour in enumerate(["pinch"] * 3 + ["envelope"] * 2):
            T = np.eye(4)
            T[:3, 3] = [0.0, -0.1 - 0.01 * i, 0.05]
            grasps.append(GraspRecord(flavour=flavour, T_object_gripper=T, alpha_rad=0.3, energy=-1.0 - i))
        db.add_grasps("box", grasps, planner_config={"test": True})
    return path


def database_state(path: Path) -> dict:
    """What a user keeps in the database: objects with their mesh bytes and grasps (ids, poses)."""
    with ModelDatabase.open(path, readonly=True) as db:
        return {name: {"mesh": db.mesh_ply_bytes(name),
                       "grasps": [(g.id, g.flavour, g.T_object_gripper.tobytes()) for g in db.grasps(name)]}
                for name in db.object_names()}


def run_velvet(*args, env=None, timeout=300, **kwargs) -> subprocess.CompletedProcess:
    """``velvet ARGS`` as a real process (as a user runs it)."""
    environment = {**os.environ, "VELVET_PROGRESS": "0", **(env or {})}
    return subprocess.run([*VELVET, *map(str, args)], capture_output=True, text=True, env=environment,
                          timeout=timeout, cwd=REPO, **kwargs)


def one_line_error(result: subprocess.CompletedProcess) -> str:
    """The stderr of a command that must fail cleanly: exit 2, no traceback, one 'error:' line."""
    assert result.returncode == 2, (result.returncode, result.stderr[-2000:])
    assert "Traceback" not in result.stderr, result.stderr[-2000:]
    errors = [line for line in result.stderr.splitlines() if ": error: " in line]
    assert len(errors) == 1, result.stderr[-2000:]
    return errors[0]


def long_name(suffix: str = ".json") -> str:
    """A file name of 300 bytes (over the 255-byte limit of every common file system)."""
    return "n" * (300 - len(suffix)) + suffix


@pytest.fixture
def unique() -> str:
    return uuid.uuid4().hex[:8]
