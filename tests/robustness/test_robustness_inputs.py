"""Issue 14, "silent wrong results" and "tracebacks": frame order, depth units, camera.json,
poses.txt, non-finite options, rerun sinks, broken pipes, damaged database fields - each a clear
one-line error (exit 2) or the right answer, run as real processes where a crash would kill pytest."""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from velvet.camera import PinholeCamera
from velvet.datasets import DatasetWriter, open_dataset
from velvet.errors import DatasetError

from .conftest import VELVET, database_with_grasps, one_line_error, run_velvet

CAMERA = PinholeCamera(64, 48, 50.0, 50.0, 31.5, 23.5)


def _recording(root: Path, n: int, *, depth_m=lambda i: 0.5 + 0.01 * i) -> Path:
    """A small recording; frame i sees a wall at ``depth_m(i)`` metres (so frames are told apart by depth)."""
    with DatasetWriter(root, CAMERA, depth_scale=1000.0) as writer:
        for i in range(n):
            color = np.full((48, 64, 3), i, np.uint8)
            writer.add(color, np.full((48, 64), depth_m(i), np.float32))
    return root


def _rename_frames(root: Path, name) -> None:
    for folder in ("color", "depth"):
        for p in sorted((root / folder).iterdir()):
            p.rename(p.with_name(f"{name(int(p.stem))}{p.suffix}"))


def _set_camera(root: Path, **changes) -> None:
    data = json.loads((root / "camera.json").read_text())
    data.update(changes)
    (root / "camera.json").write_text(json.dumps(data))


def _write_raw_depth(root: Path, raw: np.ndarray) -> None:
    for p in (root / "depth").iterdir():
        cv2.imwrite(str(p), raw.astype(np.uint16))


# --------------------------------------------------------------------------------- frame order


def test_unpadded_frame_names_are_read_in_numeric_order(tmp_path):
    root = _recording(tmp_path / "rec", 20)
    _rename_frames(root, str)  # 0.png ... 19.png: text order would be 0, 1, 10, 11, ...
    dataset = open_dataset(root)
    assert dataset.frame_names == [str(i) for i in range(20)]
    for i in (2, 10, 19):  # the i-th frame is the file i.png, whose wall is at 0.5 + 0.01 i m
        assert dataset.color_path(i).name == f"{i}.png"
        assert np.median(dataset[i].depth_m) == pytest.approx(0.5 + 0.01 * i, abs=1e-3)


def test_frame_names_that_differ_only_in_padding_are_refused(tmp_path):
    root = _recording(tmp_path / "rec", 3)
    _rename_frames(root, str)
    for folder in ("color", "depth"):
        shutil.copy(root / folder / "2.png", root / folder / "002.png")
    with pytest.raises(DatasetError, match="'002' and '2'|'2' and '002'"):
        open_dataset(root)


def test_fuse_pairs_poses_with_frames_in_numeric_order(tmp_path):
    from velvet.datasets.recorded import read_tum_trajectory

    root = _recording(tmp_path / "rec", 12)
    _rename_frames(root, str)
    dataset = open_dataset(root)
    # fuse pairs line k of the trajectory with dataset frame k: frame 10 must be 10.png
    assert [dataset.color_path(k).stem for k in range(12)] == [str(k) for k in range(12)]
    trajectory = tmp_path / "traj.txt"
    trajectory.write_text("".join(f"{k} 0 0 {k} 0 0 0 1\n" for k in range(12)))
    _, poses = read_tum_trajectory(trajectory)
    assert poses[10][2, 3] == 10.0


# --------------------------------------------------------------------------------- depth units


def test_whole_metre_depth_with_depth_scale_1_is_refused(tmp_path):
    root = _recording(tmp_path / "rec", 1)
    raw = np.ones((48, 64)) * 1
    raw[:, 32:] = 2  # a box in front of a wall, in whole metres: the median (1 m) alone looks fine
    _write_raw_depth(root, raw)
    _set_camera(root, depth_scale=1.0)
    with pytest.raises(DatasetError, match=r"depth_scale 1 means the depth values are at least 1 m apart.*whole "
                                           r"metres"):
        open_dataset(root)


def test_millimetre_depth_read_with_depth_scale_5000_is_refused_naming_1000(tmp_path):
    root = _recording(tmp_path / "rec", 1)
    raw = 650 + np.arange(48 * 64).reshape(48, 64) % 100  # a table-top scene at 0.65-0.75 m, in mm
    _write_raw_depth(root, raw)
    _set_camera(root, depth_scale=5000.0)
    with pytest.raises(DatasetError, match=r"median depth of 0\.14 m.*depth_scale 1000 \(median 0\.70 m\)"):
        open_dataset(root)


@pytest.mark.parametrize("depth_scale, raw_median", [(1000.0, 700), (5000.0, 4000), (1000.0, 6000)])
def test_plausible_depth_units_pass(tmp_path, depth_scale, raw_median):
    root = _recording(tmp_path / "rec", 1)
    _write_raw_depth(root, raw_median + np.arange(48 * 64).reshape(48, 64) % 50)
    _set_camera(root, depth_scale=depth_scale)
    assert open_dataset(root).depth_scale == depth_scale


# --------------------------------------------------------------------------------- camera.json, poses.txt


def test_camera_json_with_two_distortion_coefficients_is_one_line(tmp_path):
    root = _recording(tmp_path / "rec", 1)
    _set_camera(root, distortion=[0.1, 0.01])
    line = one_line_error(run_velvet("info", root))
    assert "camera.json" in line and "2 distortion coefficients" in line and "OpenCV" in line


@pytest.mark.parametrize("n", [0, 4, 5, 8, 12, 14])
def test_every_opencv_distortion_length_is_accepted(tmp_path, n):
    root = _recording(tmp_path / "rec", 1)
    _set_camera(root, distortion=[0.0] * n)
    assert len(open_dataset(root).camera.distortion) == n


def test_zero_quaternion_in_poses_txt_is_one_line(tmp_path):
    root = _recording(tmp_path / "rec", 2)
    (root / "poses.txt").write_text("0 0 0 0 0 0 0 1\n1 0 0 0.1 0 0 0 0\n")
    line = one_line_error(run_velvet("info", root))
    assert "poses.txt:2" in line and "quaternion" in line
    line = one_line_error(run_velvet("fuse", root, "--out", tmp_path / "m.ply", "--voxel-size", "0.01"))
    assert "poses.txt:2" in line


# --------------------------------------------------------------------------------- options


@pytest.mark.parametrize("value", ["inf", "nan", "1e9"])
def test_non_finite_or_absurd_voxel_size_is_one_line(tmp_path, value):
    root = _recording(tmp_path / "rec", 1)
    line = one_line_error(run_velvet("fuse", root, "--out", tmp_path / "m.ply", "--voxel-size", value))
    assert "--voxel-size" in line
    line = one_line_error(run_velvet("scan", root, "--name", "x", "--db", tmp_path / "m.db", "--voxel-size", value))
    assert "--voxel-size" in line


@pytest.mark.parametrize("value", ["-1", "nan"])
def test_bad_memory_limit_is_one_line(tmp_path, value):
    root = _recording(tmp_path / "rec", 1)
    line = one_line_error(run_velvet("scan", root, "--name", "x", "--db", tmp_path / "m.db", "--max-memory-gb", value))
    assert "--max-memory-gb" in line


def test_negative_seed_is_one_line(tmp_path):
    db = database_with_grasps(tmp_path / "m.db")
    assert "--seed" in one_line_error(run_velvet("plan", "--db", db, "--object", "box", "--seed", "-1"))
    assert "--seed" in one_line_error(run_velvet("synth", "markers", "--out", tmp_path / "s", "--seed", "-1"))
    assert not (tmp_path / "s").exists()


# --------------------------------------------------------------------------------- rerun sinks


def test_rerun_to_an_unwritable_path_is_one_line(tmp_path, readonly_dir):
    root = _recording(tmp_path / "rec", 1)
    line = one_line_error(run_velvet("info", root, "--rerun", readonly_dir / "x.rrd"))
    assert "--rerun" in line and "read-only" in line
    (tmp_path / "afile").write_text("x")
    line = one_line_error(run_velvet("info", root, "--rerun", tmp_path / "afile" / "x.rrd"))
    assert "is a file" in line


def test_rerun_spawn_without_a_display_is_one_line(tmp_path):
    root = _recording(tmp_path / "rec", 1)
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    result = subprocess.run([*VELVET, "info", str(root), "--rerun-spawn"], capture_output=True, text=True, env=env,
                            timeout=120)
    assert "--rerun-spawn" in one_line_error(result)


# --------------------------------------------------------------------------------- pipes, database fields


def test_output_into_a_closed_pipe_exits_quietly(tmp_path):
    db = database_with_grasps(tmp_path / "m.db")
    read_end, write_end = os.pipe()
    os.close(read_end)  # like `| head` that has already exited
    try:
        result = subprocess.run([*VELVET, "db", "show", "--db", str(db), "box", "--json"], stdout=write_end,
                                stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(write_end)
    assert "Traceback" not in result.stderr and "BrokenPipe" not in result.stderr, result.stderr
    assert result.stderr.strip() == ""
    assert result.returncode == 141  # 128 + SIGPIPE, what a shell reports for a reader that went away


def test_head_reads_the_start_of_db_list(tmp_path):
    db = database_with_grasps(tmp_path / "m.db")
    result = subprocess.run(f"{' '.join(VELVET)} db show --db {db} box --json | head -c 1", shell=True,
                            capture_output=True, text=True, timeout=120)
    assert result.stdout == "{" and "Traceback" not in result.stderr


def test_damaged_provenance_json_is_one_line_naming_object_and_field(tmp_path):
    db = database_with_grasps(tmp_path / "m.db")
    with sqlite3.connect(db) as connection:
        connection.execute("UPDATE objects SET provenance = '{\"source\": ' WHERE name = 'box'")
    line = one_line_error(run_velvet("db", "show", "--db", db, "box"))
    assert "'box'" in line and "provenance" in line and "damaged" in line
    line = one_line_error(run_velvet("db", "export", "--db", db, "box", "--mesh", tmp_path / "box.ply"))
    assert "provenance" in line
    assert not (tmp_path / "box.ply").exists()


# --------------------------------------------------------------------------------- fuse / convert outputs


@pytest.mark.parametrize("fault", ["readonly", "parent_is_file", "long_name", "config_name_too_long"])
def test_fuse_output_faults_are_refused_before_fusing(tmp_path, fault, request):
    root = _recording(tmp_path / "rec", 2)
    (root / "poses.txt").write_text("0 0 0 0 0 0 0 1\n1 0.01 0 0 0 0 0 1\n")
    if fault == "readonly":
        out = request.getfixturevalue("readonly_dir") / "m.ply"
    elif fault == "parent_is_file":
        (tmp_path / "afile").write_text("x")
        out = tmp_path / "afile" / "m.ply"
    elif fault == "long_name":
        out = tmp_path / ("n" * 300 + ".ply")
    else:  # the mesh name fits, "<mesh>.report.json" does not
        out = tmp_path / ("m" * 248 + ".ply")
    result = run_velvet("fuse", root, "--out", out, "--voxel-size", "0.01", "-v")
    one_line_error(result)
    assert "fusing views" not in result.stderr and "volume" not in result.stderr  # no work was done


def test_convert_force_refuses_a_folder_that_is_not_a_recording(tmp_path):
    source = _recording(tmp_path / "src", 2)
    target = tmp_path / "mine"
    target.mkdir()
    (target / "thesis.tex").write_text("months of work\n")
    result = run_velvet("convert", "pairs", source, "--out", target, "--intrinsics", "50", "50", "31.5", "23.5",
                        "--depth-scale", "1000", "--force")
    assert "thesis.tex" in one_line_error(result)
    assert (target / "thesis.tex").read_text() == "months of work\n"
