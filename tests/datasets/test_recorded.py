"""The project's dataset format: write -> read round trip, lazy access, poses.txt, every bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from velvet import geometry
from velvet.camera import PinholeCamera
from velvet.datasets import DatasetWriter, MarkerSpec, open_dataset, read_tum_trajectory, write_tum_trajectory
from velvet.errors import DatasetError

CAMERA = PinholeCamera(64, 48, 50.0, 51.0, 31.5, 23.5, (0.01, -0.02, 0.0, 0.0, 0.0))
#: Stored depth is rounded to the nearest unit: at most half a unit of error, plus float32 round-off.
HALF_UNIT_SLACK = 1e-6


def make_frames(n: int, *, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(n):
        color = rng.integers(0, 256, (*CAMERA.shape, 3), dtype=np.uint8)
        depth = rng.uniform(0.3, 3.0, CAMERA.shape).astype(np.float32)
        depth[rng.random(CAMERA.shape) < 0.1] = 0.0
        depth[0, :3] = np.nan
        frames.append((color, depth))
    return frames


def write_dataset(root: Path, n: int = 3, *, depth_scale: float = 1000.0, **kwargs) -> list:
    frames = make_frames(n)
    with DatasetWriter(root, CAMERA, depth_scale=depth_scale, **kwargs) as writer:
        for color, depth in frames:
            writer.add(color, depth)
    return frames


def assert_nothing_written(out: Path) -> None:
    assert not out.exists()
    leftovers = [p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]
    assert leftovers == [], f"staging folders left behind: {leftovers}"


@pytest.mark.parametrize("depth_scale", [1000.0, 5000.0])
def test_write_read_round_trip(tmp_path, depth_scale):
    root = tmp_path / "ds"
    frames = make_frames(3)
    markers = MarkerSpec("DICT_4X4_50", 0.04, {7: 0.06})
    times = np.array([10.0, 10.5, 11.25])
    with DatasetWriter(root, CAMERA, depth_scale=depth_scale, markers=markers) as writer:
        for (color, depth), t in zip(frames, times):
            writer.add(color, depth, timestamp=t)
        T = np.stack([geometry.from_rotvec([0.1 * i, 0.2, -0.3], [i, 2.0, 3.0]) for i in range(3)])
        write_tum_trajectory(writer.staging / "groundtruth" / "trajectory.txt", times, T)
    dataset = open_dataset(root)
    assert len(dataset) == 3
    assert dataset.camera == CAMERA
    assert dataset.depth_scale == depth_scale
    assert dataset.markers == markers and dataset.markers.length_of(7) == 0.06 and dataset.markers.length_of(1) == 0.04
    np.testing.assert_allclose(dataset.timestamps, times)
    for i, (color, depth) in enumerate(frames):
        frame = dataset[i]
        np.testing.assert_array_equal(frame.color, color)
        expected = np.nan_to_num(depth, nan=0.0)
        assert np.all((frame.depth_m == 0) == (expected == 0))
        assert np.abs(frame.depth_m - expected).max() <= 0.5 / depth_scale + HALF_UNIT_SLACK
        assert frame.timestamp == times[i] and frame.index == i
    np.testing.assert_allclose(dataset.groundtruth_trajectory(), T, atol=1e-8)
    assert dataset[-1].index == 2
    assert dataset[0].T_world_camera is None  # ground truth never reaches the frames
    with pytest.raises(IndexError):
        dataset[3]


def test_raw_depth_is_copied_bit_for_bit(tmp_path):
    raw = np.random.default_rng(1).integers(1500, 15000, CAMERA.shape).astype(np.uint16)
    with DatasetWriter(tmp_path / "ds", CAMERA, depth_scale=5000.0) as writer:
        writer.add_raw_depth(np.zeros((*CAMERA.shape, 3), np.uint8), raw)
    stored = cv2.imread(str(tmp_path / "ds" / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(stored, raw)


def test_poses_are_matched_to_frames_by_timestamp(tmp_path):
    root = tmp_path / "ds"
    times = np.array([1.0, 2.0, 3.0])
    T = np.stack([geometry.from_rotvec([0, 0, 0.1 * i], [i, 0, 0]) for i in range(3)])
    with DatasetWriter(root, CAMERA) as writer:
        for (color, depth), t in zip(make_frames(3), times):
            writer.add(color, depth, timestamp=t)
        write_tum_trajectory(writer.staging / "poses.txt", times[[2, 0]], T[[2, 0]])  # frame 1 has none
    poses = open_dataset(root).poses()
    np.testing.assert_allclose(poses[0], T[0], atol=1e-8)
    np.testing.assert_allclose(poses[2], T[2], atol=1e-8)
    assert np.isnan(poses[1]).all()
    dataset = open_dataset(root)
    np.testing.assert_allclose(dataset[2].T_world_camera, T[2], atol=1e-8)
    assert dataset[1].T_world_camera is None
    write_tum_trajectory(root / "poses.txt", np.array([7.0]), T[:1])
    with pytest.raises(DatasetError, match="matches no frame"):
        open_dataset(root).poses()


def test_frames_are_read_lazily(tmp_path):
    """Opening reads only frame 0: a broken later frame is reported when (and only when) it is read."""
    root = tmp_path / "ds"
    write_dataset(root, 3)
    path = root / "depth" / "000002.png"
    path.write_bytes(path.read_bytes()[:100])
    dataset = open_dataset(root)
    dataset[1]
    with pytest.raises(DatasetError, match="000002.png: cannot be read"):
        dataset[2]


def test_writer_aborts_on_error_and_leaves_nothing(tmp_path):
    out = tmp_path / "ds"
    frames = make_frames(2)
    with pytest.raises(DatasetError, match="differ from the camera"):
        with DatasetWriter(out, CAMERA) as writer:
            writer.add(*frames[0])
            writer.add(frames[1][0][:10], frames[1][1])
    assert_nothing_written(out)


def test_writer_refuses_to_overwrite_unless_asked(tmp_path):
    out = tmp_path / "ds"
    write_dataset(out, 1)
    with pytest.raises(DatasetError, match="already exists"):
        DatasetWriter(out, CAMERA)
    write_dataset(out, 2, overwrite=True)
    assert len(open_dataset(out)) == 2
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]


def test_writer_rejects_depth_beyond_16_bits(tmp_path):
    color, depth = make_frames(1)[0]
    depth[5, 5] = 14.0  # 14 m * 5000 > 65535
    with pytest.raises(DatasetError, match="does not fit 16 bits"):
        with DatasetWriter(tmp_path / "ds", CAMERA, depth_scale=5000.0) as writer:
            writer.add(color, depth)
    assert_nothing_written(tmp_path / "ds")


# ------------------------------------------------------------------------------------------ bad input


def test_missing_camera_json(tmp_path):
    root = tmp_path / "ds"
    write_dataset(root, 1)
    (root / "camera.json").unlink()
    with pytest.raises(DatasetError, match=r"camera\.json: missing"):
        open_dataset(root)


def test_missing_depth_scale(tmp_path):
    root = tmp_path / "ds"
    write_dataset(root, 1)
    data = json.loads((root / "camera.json").read_text())
    del data["depth_scale"]
    (root / "camera.json").write_text(json.dumps(data))
    with pytest.raises(DatasetError, match="missing 'depth_scale'.*never guessed"):
        open_dataset(root)


def test_colour_and_depth_sizes_differ(tmp_path):
    root = tmp_path / "ds"
    write_dataset(root, 1)
    raw = cv2.imread(str(root / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(root / "depth" / "000000.png"), cv2.resize(raw, (32, 24), interpolation=cv2.INTER_NEAREST))
    with pytest.raises(DatasetError, match=r"color/000000\.png is 64x48 but .*depth/000000\.png is 32x24"):
        open_dataset(root)


def test_8_bit_image_where_16_bit_depth_is_expected(tmp_path):
    root = tmp_path / "ds"
    write_dataset(root, 1)
    cv2.imwrite(str(root / "depth" / "000000.png"), np.full(CAMERA.shape, 100, np.uint8))
    with pytest.raises(DatasetError, match=r"000000\.png: depth must be 16-bit \(uint16\), got uint8"):
        open_dataset(root)


@pytest.mark.parametrize("folder", ["color", "depth"])
def test_truncated_png(tmp_path, folder):
    root = tmp_path / "ds"
    write_dataset(root, 1)
    path = root / folder / "000000.png"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    assert cv2.imread(str(path), cv2.IMREAD_UNCHANGED) is None  # the failure mode being tested
    with pytest.raises(DatasetError, match=f"{folder}/000000.png: cannot be read as an image"):
        open_dataset(root)


def test_colour_frame_without_depth_file(tmp_path):
    root = tmp_path / "ds"
    write_dataset(root, 3)
    (root / "depth" / "000001.png").unlink()
    with pytest.raises(DatasetError, match=r"000001\.png has no depth/000001\.png"):
        open_dataset(root)


@pytest.mark.parametrize("depth_scale, suggested", [(1.0, "1000"), (100000.0, "1000")])
def test_implausible_depth_unit_names_a_scale_that_fits(tmp_path, depth_scale, suggested):
    """Millimetre depth (median ~1.6 m: random 0.3-3 m with holes) declared as metres (1600 m) or as
    1/100000 m (1.6 cm)."""
    root = tmp_path / "ds"
    write_dataset(root, 1)
    data = json.loads((root / "camera.json").read_text())
    data["depth_scale"] = depth_scale
    (root / "camera.json").write_text(json.dumps(data))
    with pytest.raises(DatasetError, match=f"outside the plausible.*depth_scale {suggested} \\(median 1\\.[56]"):
        open_dataset(root)


def test_tum_trajectory_errors_name_the_line(tmp_path):
    path = tmp_path / "t.txt"
    path.write_text("# header\n1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n")
    with pytest.raises(DatasetError, match=r"t\.txt:3: expected 8 numbers"):
        read_tum_trajectory(path)
    path.write_text("1.0 0 0 0 0 0 0 x\n")
    with pytest.raises(DatasetError, match=r"t\.txt:1: not a number"):
        read_tum_trajectory(path)


def test_marker_spec_rejects_millimetres():
    with pytest.raises(DatasetError, match="millimetres"):
        MarkerSpec.from_dict({"dictionary": "DICT_4X4_50", "marker_length_m": 40})
