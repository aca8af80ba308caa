"""Synthetic recordings: ground truth against the images, the noise model, objects, reproducibility."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest

from velvet import geometry
from velvet.cli import main
from velvet.datasets import open_dataset
from velvet.datasets.synth.sensor import T_camera_projector, disparity_step_m, projector_camera, projector_shadow
from velvet.datasets.synth import (SensorConfig, Surface, SynthConfig, TableConfig, Texture, apply_depth_model,
                                   axial_sigma_m, build_scene, load_mesh_object, make_object,
                                   object_dimensions, object_names, render, render_labels, synth_markers,
                                   synth_scan, xtion_camera)

#: Ideal depth must lie on the meshes within 1 mm (the issue's bound): the 16-bit millimetre storage
#: alone moves a point by up to 0.5 mm along its ray.
IDEAL_DEPTH_TOLERANCE_M = 0.001
#: Ideal-mode corners: cv2.aruco (sub-pixel refinement) within 1 px of the projected ground truth...
CORNER_TOLERANCE_PX = 1.0
#: ...for markers whose sides span at least this many pixels (smaller ones are below the 5 px
#: refinement window's comfort zone: ~1.5 px errors at 22 px sides are the detector's, not the data's).
CORNER_CHECK_MIN_SIDE_PX = 30.0
#: Mean signed corner error over all markers: a half-pixel convention slip (as in pybullet's tiny
#: renderer) would show as ~0.5 px here.
CORNER_BIAS_TOLERANCE_PX = 0.1
#: The issue's detection requirement for fully visible markers larger than 20 px.
DETECTION_RATE_MIN = 0.95
DETECTION_MIN_SIDE_PX = 20.0
#: Measured sigma_z must match the model within 20 %.
SIGMA_RELATIVE_TOLERANCE = 0.2
#: Noisy depth: at least this fraction of points lies within 3 sigma_z(z) + one disparity step of the
#: meshes along its ray (a Gaussian keeps 99.73 % within 3 sigma; lateral noise moves the few edge
#: pixels, ~0.1-0.3 % of a frame, across depth jumps).
NOISY_WITHIN_BOUND_MIN = 0.99
#: ORB keypoints an object's texture must give in a close view (printed packaging gives hundreds).
MIN_ORB_KEYPOINTS = 150


def _detector(*, refine: bool) -> cv2.aruco.ArucoDetector:
    params = cv2.aruco.DetectorParameters()
    if refine:
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), params)


def _detections(dataset, index: int, detector) -> dict[int, np.ndarray]:
    gray = cv2.cvtColor(dataset.read_color(index), cv2.COLOR_RGB2GRAY)
    corners, ids, _ = detector.detectMarkers(gray)
    return {} if ids is None else {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners)}


@pytest.fixture(scope="module")
def ideal_markers(tmp_path_factory) -> Path:
    return synth_markers(tmp_path_factory.mktemp("synth") / "markers_ideal", config=SynthConfig(n_views=8).ideal(),
                         seed=11)


@pytest.fixture(scope="module")
def noisy_markers(tmp_path_factory) -> Path:
    return synth_markers(tmp_path_factory.mktemp("synth") / "markers_noisy", config=SynthConfig(n_views=8), seed=12)


@pytest.fixture(scope="module")
def ideal_scan(tmp_path_factory) -> Path:
    return synth_scan(tmp_path_factory.mktemp("synth") / "scan_ideal", object_name="keg",
                      config=SynthConfig(n_views=6).ideal(), seed=13)


def test_recording_layout_loads_with_project_reader(ideal_scan):
    dataset = open_dataset(ideal_scan)
    assert len(dataset) == 6
    assert dataset.camera.shape == (480, 640)
    assert dataset.camera.fx == pytest.approx(570.3)
    assert dataset.markers is not None and dataset.markers.dictionary == "DICT_4X4_50"
    trajectory = dataset.groundtruth_trajectory()
    assert trajectory.shape == (6, 4, 4)
    gt = json.loads((ideal_scan / "groundtruth" / "markers.json").read_text())
    assert len(gt["markers"]) == 12
    for entry in gt["markers"].values():
        T = np.array(entry["T_world_marker"])
        assert geometry.is_transform(T) and abs(T[2, 3]) < 1e-12  # on the table top
        assert entry["length_m"] == pytest.approx(0.06)
    T_world_object = np.loadtxt(ideal_scan / "groundtruth" / "T_world_object.txt")
    assert geometry.is_transform(T_world_object)
    assert (ideal_scan / "groundtruth" / "object.ply").stat().st_size > 1000


def test_ideal_depth_lies_on_ground_truth_meshes(ideal_scan):
    dataset = open_dataset(ideal_scan)
    trajectory = dataset.groundtruth_trajectory()
    scene = _table_and_object_raycaster(ideal_scan)
    table = TableConfig()
    on_object = 0
    for k in range(len(dataset)):
        points_camera, _ = dataset.camera.backproject_depth(dataset.read_depth(k), stride=2)
        points_world = geometry.transform_points(trajectory[k], points_camera)
        near_table = np.abs(points_world[:, 2]) < 0.5  # the floor 0.75 m below is checked analytically
        distance = scene.compute_distance(o3d.core.Tensor(points_world[near_table].astype(np.float32))).numpy()
        assert distance.max() < IDEAL_DEPTH_TOLERANCE_M, f"frame {k}: {distance.max() * 1e3:.2f} mm off the meshes"
        floor = points_world[~near_table]
        assert np.abs(floor[:, 2] - table.floor_z_m).max() < IDEAL_DEPTH_TOLERANCE_M
        on_object += int((points_world[near_table][:, 2] > 0.01).sum())
    assert on_object > 10000  # the object was in view


def _table_and_object_raycaster(recording: Path) -> o3d.t.geometry.RaycastingScene:
    T_world_object = np.loadtxt(recording / "groundtruth" / "T_world_object.txt")
    obj = o3d.io.read_triangle_mesh(str(recording / "groundtruth" / "object.ply"))
    obj.transform(T_world_object)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(obj))
    table = TableConfig()
    top = o3d.geometry.TriangleMesh.create_box(table.size_m[0], table.size_m[1], table.thickness_m)
    top.translate([-table.size_m[0] / 2, -table.size_m[1] / 2, -table.thickness_m])
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(top))
    return scene


def test_noisy_depth_within_noise_model_bound(tmp_path):
    recording = synth_scan(tmp_path / "scan_noisy", object_name="drum", config=SynthConfig(n_views=3), seed=14)
    dataset = open_dataset(recording)
    trajectory = dataset.groundtruth_trajectory()
    scene = _table_and_object_raycaster(recording)
    for k in range(len(dataset)):
        points_camera, _ = dataset.camera.backproject_depth(dataset.read_depth(k), stride=2)
        points_world = geometry.transform_points(trajectory[k], points_camera)
        keep = np.abs(points_world[:, 2]) < 0.5  # table and object (the floor is beyond 3.5 m or plain)
        origin = trajectory[k][:3, 3]
        rays = points_world[keep] - origin
        length = np.linalg.norm(rays, axis=1)
        rays /= length[:, None]
        hit = scene.cast_rays(o3d.core.Tensor(np.hstack([np.broadcast_to(origin, rays.shape), rays])
                                              .astype(np.float32)))["t_hit"].numpy()
        z = points_camera[keep][:, 2]
        axial_residual = (length - hit) * z / length
        bound = 3 * axial_sigma_m(z) + disparity_step_m(z, dataset.camera.fx)
        within = float(np.mean(np.abs(axial_residual) < bound))
        assert within >= NOISY_WITHIN_BOUND_MIN, f"frame {k}: {within:.4f}"


def test_ideal_marker_corners_match_aruco(ideal_markers):
    dataset = open_dataset(ideal_markers)
    frames = json.loads((ideal_markers / "groundtruth" / "marker_corners.json").read_text())["frames"]
    detector = _detector(refine=True)
    signed, checked = [], 0
    for k in range(len(dataset)):
        found = _detections(dataset, k, detector)
        for marker_id, gt in frames[k].items():
            if int(marker_id) not in found or gt["side_px"] < CORNER_CHECK_MIN_SIDE_PX:
                continue
            error = found[int(marker_id)] - np.array(gt["corners_px"])
            signed.append(error)
            checked += 1
            assert np.linalg.norm(error, axis=1).max() < CORNER_TOLERANCE_PX, (k, marker_id, error)
    assert checked >= 15
    bias = np.concatenate(signed).mean(axis=0)
    assert np.all(np.abs(bias) < CORNER_BIAS_TOLERANCE_PX), bias


def test_aruco_detects_fully_visible_markers(noisy_markers):
    dataset = open_dataset(noisy_markers)
    frames = json.loads((noisy_markers / "groundtruth" / "marker_corners.json").read_text())["frames"]
    detector = _detector(refine=False)  # cv2.aruco defaults
    visible = detected = 0
    for k in range(len(dataset)):
        found = _detections(dataset, k, detector)
        for marker_id, gt in frames[k].items():
            if gt["side_px"] > DETECTION_MIN_SIDE_PX:
                visible += 1
                detected += int(marker_id) in found
    assert visible >= 30
    assert detected / visible >= DETECTION_RATE_MIN, f"{detected}/{visible}"


def test_path_has_views_with_few_markers(ideal_markers):
    frames = json.loads((ideal_markers / "groundtruth" / "marker_corners.json").read_text())["frames"]
    counts = [len(f) for f in frames]
    assert min(counts) <= 2 and max(counts) >= 6
    trajectory = open_dataset(ideal_markers).groundtruth_trajectory()
    heights = trajectory[:, 2, 3]
    assert heights.min() > 0.2 and heights.max() < 1.0


def _wall_parts():
    image = np.full((8, 8, 3), 128, np.uint8)
    half = 4.0
    vertices = np.array([[-half, half, 0.0], [-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    texture = Texture(image, np.zeros((2, 3, 2)), np.broadcast_to([0.0, 0.0, 1.0], (2, 3, 3)).copy())
    return vertices, faces, texture


def _flat_wall(distance_m: float):
    """A large textured plane at z = 0 and a camera straight above it at ``distance_m``."""
    scene = build_scene([Surface(*_wall_parts())])
    T_world_camera = geometry.look_at([0.0, 0.0, distance_m], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    return scene, T_world_camera


@pytest.mark.parametrize("distance_m", [0.6, 1.0, 1.6, 2.5])
def test_axial_noise_matches_model(distance_m):
    camera = xtion_camera()
    scene, T_world_camera = _flat_wall(distance_m)
    frame = render(scene, camera, T_world_camera)
    assert np.allclose(frame.depth_m, distance_m)
    rng = np.random.default_rng(int(distance_m * 100))
    noisy = apply_depth_model(frame.depth_m, frame.normals_camera, camera, config=SensorConfig(), rng=rng)
    stored_m = np.round(noisy.astype(np.float64) * 1000.0) / 1000.0  # as the millimetre PNG keeps it
    valid = stored_m > 0
    assert valid.mean() > 0.99
    measured = float(np.std(stored_m[valid] - distance_m))
    model = float(axial_sigma_m(distance_m))
    assert abs(measured - model) < SIGMA_RELATIVE_TOLERANCE * model, (measured, model)
    assert abs(float(np.mean(stored_m[valid])) - distance_m) < model  # unbiased


def test_sensor_model_range_and_grazing():
    camera = xtion_camera()
    scene, _ = _flat_wall(1.0)
    # too close: no depth at all
    frame = render(scene, camera, geometry.look_at([0, 0, 0.4], [0, 0, 0], up=(0, 1, 0)))
    noisy = apply_depth_model(frame.depth_m, frame.normals_camera, camera, config=SensorConfig(),
                              rng=np.random.default_rng(0))
    assert np.count_nonzero(noisy) == 0
    # a plane seen at ~85 degrees: depth is missing where the ray grazes it
    frame = render(scene, camera, geometry.look_at([0, -2.0, 0.12], [0, 0, 0], up=(0, 0, 1)))
    noisy = apply_depth_model(frame.depth_m, frame.normals_camera, camera, config=SensorConfig(),
                              rng=np.random.default_rng(0))
    hit = frame.depth_m > 0
    assert np.count_nonzero(noisy[hit]) < 0.5 * np.count_nonzero(hit)
    # ideal mode leaves depth untouched
    ideal = apply_depth_model(frame.depth_m, frame.normals_camera, camera, config=SensorConfig(enabled=False),
                              rng=np.random.default_rng(0))
    assert np.allclose(ideal, frame.depth_m, atol=1e-6)


def test_projector_shadow_beside_a_box_has_the_structured_light_width():
    camera = xtion_camera()
    config = SensorConfig()
    _, T_world_camera = _flat_wall(1.0)
    mesh, texture = make_object("box_flat")  # 0.20 x 0.12 x 0.08 m, standing on the plane at the origin
    scene = build_scene([Surface(*_wall_parts()), Surface(mesh.vertices, mesh.faces, texture, label=1)])
    frame = render(scene, camera, T_world_camera)
    projector = projector_camera(camera, config)
    _, projector_depth = render_labels(scene, projector, T_world_camera @ T_camera_projector(config))
    shadow = projector_shadow(frame.depth_m, projector_depth, camera, projector, config=config)
    row = shadow[int(round(camera.cy))]
    columns = np.nonzero(row)[0]
    box_columns = np.nonzero(frame.label[int(round(camera.cy))] == 1)[0]
    # the projector sits at +x, so the shadow falls on the -x (left) side of the box only
    assert columns.size and columns.max() < box_columns.min()
    # analytic width: f b (1 / (D - h) - 1 / D) with D = 1.0 m to the plane, h = 0.08 m box height
    expected_px = camera.fx * config.baseline_m * (1 / (1.0 - 0.08) - 1 / 1.0)
    assert abs(columns.size - expected_px) <= 1.0, (columns.size, expected_px)


def test_object_dimensions_can_be_overridden_and_bad_ones_are_refused():
    mesh, _ = make_object("drum", dimensions={"radius_m": 0.11})
    low, high = mesh.bounds()
    hoop_proud = 0.4 * object_dimensions("drum")["hoop_m"]  # the hoops stand out of the shell
    assert np.allclose((high - low)[:2], 2 * (0.11 + hoop_proud), atol=1e-9)
    assert high[2] == pytest.approx(object_dimensions("drum")["height_m"], abs=1e-9)
    with pytest.raises(ValueError, match="radius_belly_m"):  # names the parameters that exist
        make_object("drum", dimensions={"radius_belly_m": 0.05})
    with pytest.raises(ValueError, match="positive"):
        make_object("ball", dimensions={"radius_m": -0.01})


@pytest.mark.parametrize("name", object_names())
def test_objects_have_stated_size_and_textures_with_features(name):
    mesh, texture = make_object(name)
    dims = object_dimensions(name)
    low, high = mesh.bounds()
    assert low[2] == pytest.approx(0.0, abs=1e-9)  # base on the table
    assert np.allclose((low[:2] + high[:2]) / 2, 0.0, atol=1e-9)  # base centre at the origin
    if dims["shape"] == "box":
        assert np.allclose(high - low, dims["size_m"], atol=1e-9)
        assert mesh.volume() == pytest.approx(np.prod(dims["size_m"]), rel=1e-9)
    elif dims["shape"] == "ball":
        assert np.allclose(high - low, 2 * dims["radius_m"], atol=2e-4)
        assert mesh.volume() == pytest.approx(4 / 3 * np.pi * dims["radius_m"] ** 3, rel=0.01)
    else:
        assert high[2] == pytest.approx(dims["height_m"], abs=1e-9)
        assert mesh.volume() > 0
    assert texture.face_uv.shape == (len(mesh.faces), 3, 2)
    assert mesh.vertex_colors is not None
    # a close ideal view of the object: ORB must find keypoints on it
    camera = xtion_camera()
    scene = build_scene([Surface(mesh.vertices, mesh.faces, texture, label=1)])
    eye = np.array([0.35, -0.3, high[2] + 0.3])
    frame = render(scene, camera, geometry.look_at(eye, [0.0, 0.0, high[2] / 2]))
    gray = cv2.cvtColor(np.clip(frame.color, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
    keypoints = cv2.ORB_create(nfeatures=2000).detect(gray, (frame.label == 1).astype(np.uint8) * 255)
    assert len(keypoints) >= MIN_ORB_KEYPOINTS, len(keypoints)
    labels, _ = render_labels(scene, camera, geometry.look_at(eye, [0.0, 0.0, high[2] / 2]))
    assert np.array_equal(labels, frame.label)


def test_same_seed_gives_identical_files(tmp_path):
    config = SynthConfig(n_views=2)
    a = synth_markers(tmp_path / "a", config=config, seed=5)
    b = synth_markers(tmp_path / "b", config=config, seed=5)
    c = synth_markers(tmp_path / "c", config=config, seed=6)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    for relative in files:
        assert (a / relative).read_bytes() == (b / relative).read_bytes(), relative
    assert (a / "color" / "000000.png").read_bytes() != (c / "color" / "000000.png").read_bytes()


def test_scan_reuses_marker_layout(tmp_path):
    markers = synth_markers(tmp_path / "markers", config=SynthConfig(n_views=1, markers=replace(
        SynthConfig().markers, count=8, sizes_m=(0.05, 0.07), layout="random")), seed=3)
    scan = synth_scan(tmp_path / "scan", object_name="ball", config=SynthConfig(n_views=1), seed=4,
                      markers_from=markers)
    a = json.loads((markers / "groundtruth" / "markers.json").read_text())
    b = json.loads((scan / "groundtruth" / "markers.json").read_text())
    assert a == b
    assert {m["length_m"] for m in a["markers"].values()} == {0.05, 0.07}
    spec = open_dataset(scan).markers
    assert {spec.length_of(int(i)) for i in a["markers"]} == {0.05, 0.07}


def test_cli_synth_markers(tmp_path):
    out = tmp_path / "cli"
    assert main(["synth", "markers", "--out", str(out), "--views", "2", "--ideal", "--seed", "1", "-q",
                 "--marker-size", "0.05", "0.08", "--layout", "grid"]) == 0
    dataset = open_dataset(out)
    assert len(dataset) == 2
    assert dataset.markers.length_of(1) in (0.05, 0.08)
    config = json.loads((out / "config.json").read_text())
    assert config["config"]["sensor"]["enabled"] is False
    # bad input: a clear error, exit status 2, nothing written
    bad = tmp_path / "bad"
    assert main(["synth", "markers", "--out", str(bad), "--dictionary", "DICT_NOPE", "-q"]) == 2
    assert not bad.exists()
    assert main(["synth", "markers", "--out", str(out), "--views", "1", "-q"]) == 2  # exists, no --force


def test_ycb_mesh_loads_z_up(realdata):
    path = realdata / "ycb-meshes" / "ycb" / "meshes" / "003_cracker_box_textured.gltf"
    mesh, texture = load_mesh_object(path)
    extent = mesh.bounds()[1] - mesh.bounds()[0]
    # README: cracker box 0.072 x 0.164 x 0.213 m in the Z-up frame
    assert np.allclose(extent, [0.072, 0.164, 0.213], atol=0.003)
    assert mesh.bounds()[0][2] == pytest.approx(0.0)
    assert texture.face_uv.shape == (len(mesh.faces), 3, 2)


#: A marker printed 0.16 deg off the texel grid (DICT_4X4_50 id 11 of the seed-1 layout): the print
#: must carry that turn. With 2 x 2 sub-samples per texel its edges snapped to the grid (the print
#: came out at 0.00 deg, seen as a 0.16 deg bias of the map); the edges' fitted direction in the
#: texture (an orthographic view, 1 px = 1 texel) is precise to ~0.01 deg at 120 texels per side.
PRINT_TURN_DEG = 0.16
PRINT_TURN_TOL_DEG = 0.03


def test_markers_are_printed_at_their_ground_truth_turn():
    import cv2

    from velvet.acquisition.edges import edge_fitted_corners
    from velvet.datasets.synth.scene import MarkerLayout, TableConfig, _print_markers

    table = TableConfig(size_m=(0.2, 0.2))
    yaw = np.radians(PRINT_TURN_DEG)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    layout = MarkerLayout("DICT_4X4_50", (11,), (0.06,), T[None], 0.01)
    texture = np.full((400, 400, 3), 128, np.uint8)
    _print_markers(texture, layout, table)
    grey = cv2.cvtColor(texture, cv2.COLOR_RGB2GRAY)
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    corners, ids, _ = cv2.aruco.ArucoDetector(dictionary).detectMarkers(grey)
    assert ids is not None and ids.reshape(-1).tolist() == [11]
    fitted = edge_fitted_corners(grey, corners[0].reshape(4, 2).astype(np.float64), modules=6)
    assert fitted is not None
    top = fitted[1] - fitted[0]  # texture rows run along -y: a turn of +yaw tilts the top edge up
    turn = np.degrees(np.arctan2(-top[1], top[0]))
    assert abs(turn - PRINT_TURN_DEG) < PRINT_TURN_TOL_DEG, turn
