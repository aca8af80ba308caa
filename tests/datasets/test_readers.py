"""Converters on the real samples in ../shared/realdata (TUM, Open3D layout, image pairs) and bad input.

Expected depth ranges are the medians the samples' READMEs state.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from velvet import geometry
from velvet.datasets import open_dataset
from velvet.datasets.readers import (
    associate_timestamps,
    convert_open3d,
    convert_organized_pcd,
    fit_intrinsics_to_organized_cloud,
    convert_pairs,
    convert_tum,
    find_image_pairs,
    interpolate_poses,
    read_log_trajectory,
)
from velvet.errors import DatasetError

#: The READMEs give medians to one decimal (e.g. "median 2.4 m", "~2.8 m"): allow that rounding
#: plus the frame-to-frame spread of a handheld sequence.
README_MEDIAN_TOLERANCE_M = 0.15
#: slambook2 ch5 README: with its Twc poses consecutive frames 2-5 agree to a median nearest-neighbour
#: distance of 1.7-2.7 cm. 5 cm leaves room for the subsampling used here; inverted poses give > 10 cm.
CH5_NN_MEDIAN_MAX_M = 0.05
CH5_NN_MEDIAN_WRONG_MIN_M = 0.10
#: TUM poses are written with 9 decimals.
POSE_ATOL = 1e-6
SLAMBOOK_K = (518.0, 519.0, 325.5, 253.5)
PCL_K = (525.0, 525.0, 320.0, 240.0)
YCB_K = (1066.778, 1067.487, 312.9869, 241.3109)
TUM_DEFAULT_K = (525.0, 525.0, 319.5, 239.5)


def median_depth(dataset, index):
    depth = dataset.read_depth(index)
    return float(np.median(depth[depth > 0])), float((depth > 0).mean())


def assert_nothing_written(out: Path) -> None:
    assert not out.exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]


@pytest.fixture(scope="module")
def converted(realdata, tmp_path_factory):
    """Each real sample converted once (module scope: the conversions are the slow part)."""
    out = tmp_path_factory.mktemp("converted")
    ch5 = realdata / "slambook2-kinect" / "ch5" / "rgbd"
    return {
        "tum": convert_pairs(find_image_pairs(realdata / "open3d-testdata" / "other_formats", pattern="TUM_*"),
                             out / "tum", intrinsics=TUM_DEFAULT_K, depth_scale=5000.0),
        "ch5": convert_pairs(find_image_pairs(ch5), out / "ch5", intrinsics=SLAMBOOK_K, depth_scale=1000.0,
                             poses_path=ch5 / "pose.txt"),
        "pcl": convert_pairs(find_image_pairs(realdata / "pcl-kinect" / "test" / "grabber_sequences" / "tiff"),
                             out / "pcl", intrinsics=PCL_K, depth_scale=1000.0),
        "ycb": convert_pairs(find_image_pairs(realdata / "ycbvideo-xtion-demo" / "data" / "demo_images"),
                             out / "ycb", intrinsics=YCB_K, depth_scale=10000.0),
        "open3d": convert_open3d(realdata / "open3d-testdata", out / "open3d"),
    }


def test_tum_frame_with_scale_5000(converted, realdata):
    dataset = open_dataset(converted["tum"])
    assert len(dataset) == 1 and dataset.depth_scale == 5000.0
    median, _ = median_depth(dataset, 0)
    assert median == pytest.approx(2.4, abs=README_MEDIAN_TOLERANCE_M)  # README: "median 2.4 m"
    raw = cv2.imread(str(realdata / "open3d-testdata" / "other_formats" / "TUM_depth.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(dataset.read_depth(0), raw.astype(np.float32) / np.float32(5000.0))
    color = cv2.cvtColor(cv2.imread(str(realdata / "open3d-testdata" / "other_formats" / "TUM_color.png")),
                         cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(dataset.read_color(0), color)


def test_slambook2_ch5_depth_and_poses(converted, realdata):
    dataset = open_dataset(converted["ch5"])
    assert len(dataset) == 5
    assert (dataset.camera.fx, dataset.camera.fy, dataset.camera.cx, dataset.camera.cy) == SLAMBOOK_K
    medians, valid = zip(*(median_depth(dataset, i) for i in range(5)))
    assert np.median(medians) == pytest.approx(2.8, abs=README_MEDIAN_TOLERANCE_M)  # README: "median ~2.8 m"
    assert np.mean(valid) == pytest.approx(0.70, abs=0.05)  # README: "~70% valid"
    poses = dataset.poses()
    table = np.loadtxt(realdata / "slambook2-kinect" / "ch5" / "rgbd" / "pose.txt")  # tx ty tz qx qy qz qw
    np.testing.assert_allclose(poses[:, :3, 3], table[:, :3], atol=POSE_ATOL)
    for T, row in zip(poses, table):
        x, y, z, w = row[3:] / np.linalg.norm(row[3:])
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        np.testing.assert_allclose(T[:3, :3], R, atol=POSE_ATOL)


def _nn_median(dataset, poses, earlier, later, *, stride=4):
    """Median distance (m) from the later frame's world points to the earlier frame's.

    This direction, because a camera moving on sees new surfaces the earlier frame has no points for.
    """
    clouds = []
    for k in (earlier, later):
        points_camera = dataset[k].points_camera(stride=stride)
        points_camera = points_camera[points_camera[:, 2] < 4.0]  # Kinect depth is noisy beyond ~4 m
        clouds.append(geometry.transform_points(poses[k], points_camera))
    distances, _ = cKDTree(clouds[0]).query(clouds[1])
    return float(np.median(distances))


@pytest.mark.parametrize("earlier", [1, 2, 3])
def test_slambook2_ch5_poses_are_camera_to_world(converted, earlier):
    """Frames 2-5 agree in the world only with T_world_camera as stored (README: 1.7-2.7 cm)."""
    dataset = open_dataset(converted["ch5"])
    poses = dataset.poses()
    assert _nn_median(dataset, poses, earlier, earlier + 1) < CH5_NN_MEDIAN_MAX_M
    assert _nn_median(dataset, geometry.invert(poses), earlier, earlier + 1) > CH5_NN_MEDIAN_WRONG_MIN_M


def test_pcl_tiff_frames(converted):
    dataset = open_dataset(converted["pcl"])
    assert len(dataset) == 3 and dataset.poses() is None
    medians = [median_depth(dataset, i)[0] for i in range(3)]
    assert np.median(medians) == pytest.approx(0.88, abs=README_MEDIAN_TOLERANCE_M)  # README: "median 0.88 m"
    assert dataset.frame_names == ["000000", "000001", "000002"]
    # Natural (time) order of the source names is kept.
    assert dataset.read_depth(0).shape == (480, 640)


def test_ycbvideo_demo_frames_with_factor_10000(converted):
    dataset = open_dataset(converted["ycb"])
    assert len(dataset) == 5 and dataset.depth_scale == 10000.0
    for i in range(5):
        median, _ = median_depth(dataset, i)
        assert 0.96 - README_MEDIAN_TOLERANCE_M <= median <= 1.7 + README_MEDIAN_TOLERANCE_M  # "~0.96-1.7 m"


def test_open3d_layout_with_trajectory(converted, realdata):
    dataset = open_dataset(converted["open3d"])
    assert len(dataset) == 5
    assert (dataset.camera.fx, dataset.camera.fy, dataset.camera.cx, dataset.camera.cy) == (525.0, 525.0, 319.5, 239.5)
    assert dataset.depth_scale == 1000.0
    raw = cv2.imread(str(realdata / "open3d-testdata" / "depth" / "00003.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(dataset.read_depth(3), raw.astype(np.float32) / np.float32(1000.0))
    # Every fifth line of a .log is metadata; the other four are the rows of T_world_camera.
    expected = np.loadtxt([line for k, line in enumerate(
        (realdata / "open3d-testdata" / "trajectory.log").read_text().splitlines()) if k % 5]).reshape(-1, 4, 4)
    np.testing.assert_allclose(dataset.poses(), expected, atol=POSE_ATOL)
    np.testing.assert_allclose(read_log_trajectory(realdata / "open3d-testdata" / "trajectory.log"), expected)


# ---------------------------------------------------------------------------------- TUM sequences


def _tum_sequence(root: Path, realdata: Path, *, rgb_times, depth_times, gt=True) -> Path:
    """A TUM-layout sequence whose every frame is the real TUM frame (symlinked), with chosen times."""
    source = realdata / "open3d-testdata" / "other_formats"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    header = "# color images\n# file: 'rgbd_dataset_test.bag'\n# timestamp filename\n"
    rgb_lines, depth_lines = [], []
    for t in rgb_times:
        (root / "rgb" / f"{t:.6f}.png").symlink_to(source / "TUM_color.png")
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
    for t in depth_times:
        (root / "depth" / f"{t:.6f}.png").symlink_to(source / "TUM_depth.png")
        depth_lines.append(f"{t:.6f} depth/{t:.6f}.png")
    (root / "rgb.txt").write_text(header + "\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text(header + "\n".join(depth_lines) + "\n")
    if gt:
        lines = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
        for t in np.arange(99.95, 100.3, 0.01):
            T = _analytic_pose(t)
            q = geometry.to_quat_xyzw(T)
            lines.append(f"{t:.4f} " + " ".join(f"{v:.12f}" for v in [*T[:3, 3], *q]))
        (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    return root


def _analytic_pose(t: float) -> np.ndarray:
    """Constant-velocity motion: 1 rad/s about z, (1, 2, 0) m/s; slerp + lerp reproduce it exactly."""
    s = t - 100.0
    return geometry.from_rotvec([0.0, 0.0, s], [s, 2.0 * s, 0.5])


RGB_TIMES = [100.0, 100.0333, 100.0667, 100.1]
DEPTH_TIMES = [99.99, 100.004, 100.0373, 100.0707, 100.104]


def test_tum_sequence_association_and_interpolated_poses(tmp_path, realdata):
    src = _tum_sequence(tmp_path / "seq", realdata, rgb_times=RGB_TIMES, depth_times=DEPTH_TIMES)
    out = convert_tum(src, tmp_path / "out", intrinsics=TUM_DEFAULT_K)
    dataset = open_dataset(out)
    assert len(dataset) == 4 and dataset.depth_scale == 5000.0
    np.testing.assert_allclose(dataset.timestamps, RGB_TIMES, atol=1e-6)
    median, _ = median_depth(dataset, 2)
    assert median == pytest.approx(2.4, abs=README_MEDIAN_TOLERANCE_M)
    poses = dataset.poses()
    for T, t in zip(poses, RGB_TIMES):
        np.testing.assert_allclose(T, _analytic_pose(t), atol=POSE_ATOL)


def test_association_is_one_to_one_and_within_tolerance():
    pairs, unmatched = associate_timestamps(np.array([0.0, 0.01, 0.1]), np.array([0.005, 0.2]), max_dt_s=0.02)
    assert pairs.tolist() == [[0, 0]]  # 0.0 and 0.01 both want 0.005: the nearer (a tie: the first) wins
    assert unmatched.tolist() == [1, 2]


def test_interpolation_outside_or_across_gaps_gives_nan():
    times = np.array([0.0, 0.01, 1.0])
    T = np.stack([geometry.from_rotvec([0, 0, t], [t, 0, 0]) for t in times])
    out = interpolate_poses(np.array([-0.1, 0.005, 0.5, 1.0, 1.5]), times, T, max_gap_s=0.1)
    assert np.isnan(out[[0, 2, 4]]).all()
    np.testing.assert_allclose(out[1][:3, 3], [0.005, 0, 0], atol=1e-12)
    np.testing.assert_array_equal(out[3], T[2])


def test_tum_unsorted_timestamps_name_file_and_line(tmp_path, realdata):
    src = _tum_sequence(tmp_path / "seq", realdata, rgb_times=RGB_TIMES, depth_times=DEPTH_TIMES)
    lines = (src / "rgb.txt").read_text().splitlines()
    lines[4], lines[5] = lines[5], lines[4]  # data lines 2 and 3 (file lines 5 and 6)
    (src / "rgb.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"rgb\.txt:6: timestamp 100\.033300 is not after the previous one"):
        convert_tum(src, tmp_path / "out", intrinsics=TUM_DEFAULT_K)
    assert_nothing_written(tmp_path / "out")


def test_tum_unmatched_timestamps_name_file_and_line(tmp_path, realdata):
    depth_times = [t if t < 100.06 else t + 0.05 for t in DEPTH_TIMES]  # the last two rgb frames lose theirs
    src = _tum_sequence(tmp_path / "seq", realdata, rgb_times=RGB_TIMES, depth_times=depth_times, gt=False)
    with pytest.raises(DatasetError, match=r"rgb\.txt:6: colour frame at t=100\.066700 has no depth frame within "
                                           r"0\.02 s .*2 of 4 colour frames are unmatched.*--skip-unmatched"):
        convert_tum(src, tmp_path / "out", intrinsics=TUM_DEFAULT_K)
    assert_nothing_written(tmp_path / "out")
    dataset = open_dataset(convert_tum(src, tmp_path / "out", intrinsics=TUM_DEFAULT_K, skip_unmatched=True))
    assert len(dataset) == 2 and dataset.poses() is None
    np.testing.assert_allclose(dataset.timestamps, RGB_TIMES[:2], atol=1e-6)


def test_tum_missing_listed_file_names_the_line(tmp_path, realdata):
    src = _tum_sequence(tmp_path / "seq", realdata, rgb_times=RGB_TIMES, depth_times=DEPTH_TIMES, gt=False)
    (src / "depth" / f"{DEPTH_TIMES[2]:.6f}.png").unlink()
    with pytest.raises(DatasetError, match=r"depth\.txt:6: lists depth/100\.037300\.png, which does not exist"):
        convert_tum(src, tmp_path / "out", intrinsics=TUM_DEFAULT_K)
    assert_nothing_written(tmp_path / "out")


# ------------------------------------------------------------------------------------ bad image pairs


@pytest.fixture
def tum_pair(tmp_path, realdata) -> Path:
    """A writable copy of the real TUM frame (TUM_color.png + TUM_depth.png)."""
    folder = tmp_path / "pair"
    folder.mkdir()
    for name in ("TUM_color.png", "TUM_depth.png"):
        shutil.copy(realdata / "open3d-testdata" / "other_formats" / name, folder / name)
    return folder


def _convert_pair(folder: Path, out: Path, depth_scale: float = 5000.0):
    return convert_pairs(find_image_pairs(folder), out, intrinsics=TUM_DEFAULT_K, depth_scale=depth_scale)


def test_pair_sizes_differ(tum_pair, tmp_path):
    raw = cv2.imread(str(tum_pair / "TUM_depth.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(tum_pair / "TUM_depth.png"), cv2.resize(raw, (320, 240), interpolation=cv2.INTER_NEAREST))
    with pytest.raises(DatasetError, match=r"TUM_color\.png is 640x480 but .*TUM_depth\.png is 320x240"):
        _convert_pair(tum_pair, tmp_path / "out")
    assert_nothing_written(tmp_path / "out")


def test_pair_with_8_bit_depth(tum_pair, tmp_path):
    raw = cv2.imread(str(tum_pair / "TUM_depth.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(tum_pair / "TUM_depth.png"), (raw // 256).astype(np.uint8))
    with pytest.raises(DatasetError, match=r"TUM_depth\.png: depth must be 16-bit \(uint16\), got uint8"):
        _convert_pair(tum_pair, tmp_path / "out")
    assert_nothing_written(tmp_path / "out")


@pytest.mark.parametrize("name", ["TUM_color.png", "TUM_depth.png"])
def test_pair_with_truncated_png(tum_pair, tmp_path, name):
    data = (tum_pair / name).read_bytes()
    (tum_pair / name).write_bytes(data[: len(data) // 3])
    with pytest.raises(DatasetError, match=f"{name}: cannot be read as an image"):
        _convert_pair(tum_pair, tmp_path / "out")
    assert_nothing_written(tmp_path / "out")


def test_colour_frame_without_depth_file(tmp_path, realdata):
    src = tmp_path / "ch5"
    shutil.copytree(realdata / "slambook2-kinect" / "ch5" / "rgbd", src)
    (src / "depth" / "3.pgm").unlink()
    with pytest.raises(DatasetError, match=r"colour image 3\.png has no depth image \(1 of 5"):
        find_image_pairs(src)


def test_open3d_colour_frame_without_depth_file(tmp_path, realdata):
    src = tmp_path / "o3d"
    shutil.copytree(realdata / "open3d-testdata", src)
    (src / "depth" / "00002.png").unlink()
    with pytest.raises(DatasetError, match=r"00002\.jpg: colour frame has no depth file"):
        convert_open3d(src, tmp_path / "out")
    assert_nothing_written(tmp_path / "out")


def test_implausible_depth_unit_says_which_scale_fits(tum_pair, tmp_path):
    """TUM depth (1/5000 m) declared as centimetres: a median of 120 m."""
    with pytest.raises(DatasetError, match=r"depth_scale 100 gives a median depth of 121 m.*5000 \(median 2\.4"):
        _convert_pair(tum_pair, tmp_path / "out", depth_scale=100.0)
    assert_nothing_written(tmp_path / "out")


def test_pose_file_with_wrong_line_count(tmp_path, realdata):
    ch5 = realdata / "slambook2-kinect" / "ch5" / "rgbd"
    poses = tmp_path / "pose.txt"
    poses.write_text("\n".join((ch5 / "pose.txt").read_text().splitlines()[:4]) + "\n")
    with pytest.raises(DatasetError, match=r"pose\.txt: 4 poses for 5 frames"):
        convert_pairs(find_image_pairs(ch5), tmp_path / "out", intrinsics=SLAMBOOK_K, depth_scale=1000.0,
                      poses_path=poses)
    assert_nothing_written(tmp_path / "out")


# ------------------------------------------------------------------------------------ organized clouds

#: Millimetre depth quantisation moves a back-projected point by at most ~0.5 mm along the ray.
MM_QUANTISATION_M = 1e-3


@pytest.fixture(scope="module")
def milk_scene(realdata, tmp_path_factory):
    return convert_organized_pcd(realdata / "pcl-kinect" / "test" / "milk_cartoon_all_small_clorox.pcd",
                                 tmp_path_factory.mktemp("pcd") / "milk_scene")


def test_organized_pcd_scene(milk_scene):
    dataset = open_dataset(milk_scene)
    camera = dataset.camera
    # Fitted to the organized grid: the Kinect default the README's grabber XML also gives (525, centre).
    np.testing.assert_allclose([camera.fx, camera.fy, camera.cx, camera.cy], [525.0, 525.0, 319.5, 239.5], atol=1e-3)
    depth = dataset.read_depth(0)
    valid = depth[depth > 0]
    assert valid.size == 241407  # README: "241k finite points"
    assert valid.min() == pytest.approx(0.50, abs=0.005) and valid.max() == pytest.approx(2.06, abs=0.005)


def test_milk_model_is_a_crop_of_the_converted_scene(milk_scene, realdata):
    """README: every milk.pcd point is a scene point (true pose identity) - so after conversion too."""
    import open3d as o3d

    dataset = open_dataset(milk_scene)
    scene_points = dataset[0].points_camera()
    model = np.asarray(o3d.io.read_point_cloud(str(realdata / "pcl-kinect" / "test" / "milk.pcd")).points)
    distances, _ = cKDTree(scene_points).query(model)
    assert np.max(distances) < MM_QUANTISATION_M


def test_unorganized_pcd_is_refused(realdata, tmp_path):
    with pytest.raises(DatasetError, match=r"milk\.pcd: the cloud is not organized \(HEIGHT 1\)"):
        convert_organized_pcd(realdata / "pcl-kinect" / "test" / "milk.pcd", tmp_path / "out")
    assert_nothing_written(tmp_path / "out")


def test_organized_cloud_fit_is_exact_on_a_synthetic_grid():
    camera = (400.0, 410.0, 20.5, 14.5)
    v, u = np.mgrid[0:30, 0:40]
    z = 1.0 + 0.01 * u
    points = np.stack([(u - camera[2]) / camera[0] * z, (v - camera[3]) / camera[1] * z, z], axis=2)
    points[3, 4] = np.nan
    fitted, residual = fit_intrinsics_to_organized_cloud(points)
    np.testing.assert_allclose(fitted, camera, rtol=1e-9)
    assert residual < 1e-6
