"""BOP scenes: the writer's files match the BOP format, read back exactly, convert with per-image depth_scale."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from velvet import geometry
from velvet.camera import PinholeCamera
from velvet.datasets import open_dataset
from velvet.datasets.bop import (
    BopObjectPose,
    BopSceneWriter,
    convert_bop_scene,
    gt_info_from_masks,
    read_bop_camera,
    read_bop_model,
    read_bop_models_info,
    read_bop_scene,
    write_bop_camera,
    write_bop_models,
    write_bop_scene,
)
from velvet.errors import DatasetError
from velvet.mesh import Mesh

CAMERA = PinholeCamera(64, 48, 60.0, 61.0, 31.5, 23.5)
T_CAMERA_OBJECT = geometry.from_rotvec([0.3, -0.2, 0.1], [0.05, -0.02, 0.7])
#: Poses pass through millimetres in JSON (repr of floats): exact to float64 round-off.
POSE_ATOL = 1e-12
#: 0.1 mm stored units: rounding costs at most 0.05 mm.
BOP_DEPTH_ATOL_M = 0.05e-3 + 1e-7
#: The project format at 1000 units per metre adds at most 0.5 mm more.
PROJECT_DEPTH_ATOL_M = 0.5e-3 + BOP_DEPTH_ATOL_M


def _masks():
    mask = np.zeros(CAMERA.shape, bool)
    mask[10:30, 20:50] = True  # 30 x 20 px
    visible = mask.copy()
    visible[10:15] = False  # the top 5 rows occluded
    return mask, visible


def _frames(n, seed=0):
    rng = np.random.default_rng(seed)
    return [(rng.integers(0, 256, (*CAMERA.shape, 3), dtype=np.uint8),
             rng.uniform(0.4, 2.0, CAMERA.shape).astype(np.float32)) for _ in range(n)]


@pytest.fixture
def scene(tmp_path) -> tuple[Path, list]:
    frames = _frames(2)
    frames[1][1][:5, :5] = 0.0  # no data in a corner of image 1
    mask, visible = _masks()
    gts = [[BopObjectPose(3, T_CAMERA_OBJECT, mask, visible)], []]
    poses = [geometry.from_rotvec([0, 0.1 * i, 0], [0, 0, 0.2 * i]) for i in range(2)]
    root = write_bop_scene(tmp_path / "bop" / "test" / "000001", CAMERA, frames, gts, T_camera_world=poses)
    return root, frames, poses


def test_written_files_follow_the_bop_format(scene):
    root, frames, _ = scene
    camera = json.loads((root / "scene_camera.json").read_text())
    assert sorted(camera) == ["0", "1"]
    assert camera["0"]["cam_K"] == [60.0, 0.0, 31.5, 0.0, 61.0, 23.5, 0.0, 0.0, 1.0]  # row-major
    assert camera["0"]["depth_scale"] == 0.1
    gt = json.loads((root / "scene_gt.json").read_text())
    assert gt["1"] == []
    (entry,) = gt["0"]
    assert entry["obj_id"] == 3
    np.testing.assert_allclose(np.reshape(entry["cam_R_m2c"], (3, 3)), T_CAMERA_OBJECT[:3, :3], atol=POSE_ATOL)
    np.testing.assert_allclose(entry["cam_t_m2c"], T_CAMERA_OBJECT[:3, 3] * 1000.0, atol=1e-9)  # millimetres
    # BOP: s * p_i = K [R | t] p_m projects the model origin to the pixel our camera gives.
    K = np.reshape(camera["0"]["cam_K"], (3, 3))
    p = K @ np.asarray(entry["cam_t_m2c"])
    np.testing.assert_allclose(p[:2] / p[2], CAMERA.project(T_CAMERA_OBJECT[None, :3, 3])[0][0], atol=1e-9)
    (info,) = json.loads((root / "scene_gt_info.json").read_text())["0"]
    assert info == {"bbox_obj": [20, 10, 30, 20], "bbox_visib": [20, 15, 30, 15], "px_count_all": 600,
                    "px_count_valid": 600, "px_count_visib": 450, "visib_fract": 0.75}
    raw = cv2.imread(str(root / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    np.testing.assert_allclose(raw * 0.1 / 1000.0, frames[0][1], atol=BOP_DEPTH_ATOL_M)  # depth_mm = raw * scale
    assert cv2.imread(str(root / "mask_visib" / "000000_000000.png"), cv2.IMREAD_UNCHANGED).sum() == 450 * 255


def test_read_back(scene):
    root, frames, poses = scene
    bop = read_bop_scene(root)
    assert bop.image_ids == [0, 1] and len(bop) == 2
    assert bop.camera(1) == CAMERA
    for i, (color, depth) in enumerate(frames):
        frame = bop.frame(i)
        np.testing.assert_array_equal(frame.color, color)
        np.testing.assert_allclose(frame.depth_m, depth, atol=BOP_DEPTH_ATOL_M)
        np.testing.assert_allclose(frame.T_world_camera, geometry.invert(poses[i]), atol=1e-12)
    (obj,) = bop.objects(0, with_masks=True)
    assert obj.obj_id == 3
    np.testing.assert_allclose(obj.T_camera_object, T_CAMERA_OBJECT, atol=POSE_ATOL)
    mask, visible = _masks()
    np.testing.assert_array_equal(obj.mask, mask)
    np.testing.assert_array_equal(obj.mask_visib, visible)
    assert obj.info == gt_info_from_masks(mask, visible, frames[0][1])
    assert bop.objects(1) == ()


def test_convert_uses_each_images_depth_scale(scene, tmp_path):
    """Image 1 re-stored in whole millimetres (depth_scale 1.0): both convert to the same metres."""
    root, frames, poses = scene
    depth_mm = np.round(frames[1][1] * 1000.0).astype(np.uint16)
    cv2.imwrite(str(root / "depth" / "000001.png"), depth_mm)
    camera = json.loads((root / "scene_camera.json").read_text())
    camera["1"]["depth_scale"] = 1.0
    (root / "scene_camera.json").write_text(json.dumps(camera))
    out = convert_bop_scene(root, tmp_path / "project")
    dataset = open_dataset(out)
    assert len(dataset) == 2 and dataset.depth_scale == 1000.0 and dataset.camera == CAMERA
    for i in range(2):
        np.testing.assert_allclose(dataset.read_depth(i), frames[i][1], atol=PROJECT_DEPTH_ATOL_M)
    np.testing.assert_allclose(dataset.poses(), geometry.invert(np.stack(poses)), atol=1e-8)
    bop_gt = json.loads((out / "groundtruth" / "bop_gt.json").read_text())
    np.testing.assert_allclose(bop_gt["frames"][0][0]["T_camera_object"], T_CAMERA_OBJECT, atol=POSE_ATOL)


def test_real_ycbvideo_frame_through_bop(realdata, tmp_path):
    """A real Xtion frame (factor 10000) written as BOP and converted back keeps its depth in metres."""
    folder = realdata / "ycbvideo-xtion-demo" / "data" / "demo_images"
    color = cv2.cvtColor(cv2.imread(str(folder / "000001-color.png")), cv2.COLOR_BGR2RGB)
    depth_m = cv2.imread(str(folder / "000001-depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 10000.0
    camera = PinholeCamera(640, 480, 1066.778, 1067.487, 312.9869, 241.3109)
    root = write_bop_scene(tmp_path / "000001", camera, [(color, depth_m)])
    dataset = open_dataset(convert_bop_scene(root, tmp_path / "project"))
    depth = dataset.read_depth(0)
    np.testing.assert_allclose(depth, depth_m, atol=PROJECT_DEPTH_ATOL_M)
    median = float(np.median(depth[depth > 0]))
    assert 0.96 - 0.15 <= median <= 1.7 + 0.15  # README: "median ~0.96-1.7 m"


def test_models_round_trip(tmp_path):
    size = np.array([0.1, 0.2, 0.3])
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)]) * size - size / 2
    hull_faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                           [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    box = Mesh(corners, hull_faces)
    models = write_bop_models(tmp_path / "models", {1: box})
    info = json.loads((models / "models_info.json").read_text())["1"]
    assert info["diameter"] == pytest.approx(np.linalg.norm(size) * 1000.0)
    assert [info["size_x"], info["size_y"], info["size_z"]] == pytest.approx(list(size * 1000.0))
    assert [info["min_x"], info["min_y"], info["min_z"]] == pytest.approx(list(-size * 500.0))
    parsed = read_bop_models_info(models)[1]
    assert parsed.diameter_m == pytest.approx(np.linalg.norm(size))
    mesh = read_bop_model(models, 1)
    np.testing.assert_allclose(mesh.vertices, box.vertices, atol=1e-12)
    np.testing.assert_array_equal(mesh.faces, box.faces)
    with pytest.raises(DatasetError, match="no model for object 2.*obj_000001.ply"):
        read_bop_model(models, 2)


def test_model_symmetries_round_trip(tmp_path):
    """A box: 180 degrees about z (discrete); a can-like object: any angle about its z axis (continuous)."""
    box = Mesh(np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]]), np.array([[0, 1, 2]]))
    flip = geometry.from_rotvec([0, 0, np.pi], [0.01, 0.0, 0.0])
    models = write_bop_models(tmp_path / "models", {1: box, 2: box},
                              symmetries_discrete={1: [flip]}, symmetries_continuous={2: [((0, 0, 2), (0, 0, 0.05))]})
    info = json.loads((models / "models_info.json").read_text())
    values = np.asarray(info["1"]["symmetries_discrete"][0]).reshape(4, 4)  # 16 row-major values, mm
    np.testing.assert_allclose(values[:3, :3], flip[:3, :3], atol=1e-12)
    np.testing.assert_allclose(values[:3, 3], [10.0, 0.0, 0.0], atol=1e-9)
    assert info["2"]["symmetries_continuous"] == [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 50.0]}]
    assert "symmetries_continuous" not in info["1"]
    parsed = read_bop_models_info(models)
    np.testing.assert_allclose(parsed[1].symmetries_discrete[0], flip, atol=1e-12)
    assert parsed[2].symmetries_continuous == (((0.0, 0.0, 1.0), (0.0, 0.0, 0.05)),)
    assert parsed[2].symmetries_discrete == ()


# ------------------------------------------------------------------------------------------ bad input


def test_writer_leaves_nothing_on_error(tmp_path):
    out = tmp_path / "000001"
    frames = _frames(2)
    with pytest.raises(DatasetError, match="differ from the camera"):
        with BopSceneWriter(out, CAMERA) as writer:
            writer.add(*frames[0])
            writer.add(frames[1][0], frames[1][1][:, :10])
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_writer_rejects_a_non_rigid_pose(tmp_path):
    color, depth = _frames(1)[0]
    with pytest.raises(DatasetError, match="rigid transform"):
        with BopSceneWriter(tmp_path / "s", CAMERA) as writer:
            writer.add(color, depth, objects=[BopObjectPose(1, np.diag([2.0, 1, 1, 1]))])
    assert list(tmp_path.iterdir()) == []


def test_missing_scene_camera(scene):
    root, _, _ = scene
    (root / "scene_camera.json").unlink()
    with pytest.raises(DatasetError, match=r"scene_camera\.json: missing"):
        read_bop_scene(root)


def test_missing_depth_scale(scene):
    root, _, _ = scene
    camera = json.loads((root / "scene_camera.json").read_text())
    del camera["1"]["depth_scale"]
    (root / "scene_camera.json").write_text(json.dumps(camera))
    with pytest.raises(DatasetError, match="image 1 has no 'depth_scale'"):
        read_bop_scene(root)


def test_colour_without_depth(scene):
    root, _, _ = scene
    (root / "depth" / "000001.png").unlink()
    with pytest.raises(DatasetError, match=r"image 1 has a colour image \(000001\.png\) but no depth/000001\.png"):
        read_bop_scene(root)


def test_implausible_depth_unit(scene, tmp_path):
    root, _, _ = scene
    camera = json.loads((root / "scene_camera.json").read_text())
    camera["0"]["depth_scale"] = 100.0  # 0.1 mm units (median ~1.2 m) declared as decimetres: ~1200 m
    (root / "scene_camera.json").write_text(json.dumps(camera))
    with pytest.raises(DatasetError, match=r"depth_scale 100 mm per unit gives a median depth of 1\.\d+e\+03 m.*"
                                           r"depth_scale 0\.1 \(median 1\.[12]\d m\) or 0\.2 .*mm per unit would fit"):
        convert_bop_scene(root, tmp_path / "project")
    assert not (tmp_path / "project").exists()


def test_different_intrinsics_cannot_share_one_dataset(scene, tmp_path):
    root, _, _ = scene
    camera = json.loads((root / "scene_camera.json").read_text())
    camera["1"]["cam_K"][0] = 70.0
    (root / "scene_camera.json").write_text(json.dumps(camera))
    with pytest.raises(DatasetError, match="image 1 has cam_K .* one camera per dataset"):
        convert_bop_scene(root, tmp_path / "project")
    assert not (tmp_path / "project").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".project")]


def test_dataset_camera_round_trip(tmp_path):
    write_bop_camera(tmp_path, CAMERA, depth_scale_mm=0.1)
    assert json.loads((tmp_path / "camera.json").read_text()) == {
        "cx": 31.5, "cy": 23.5, "depth_scale": 0.1, "fx": 60.0, "fy": 61.0, "height": 48, "width": 64}
    assert read_bop_camera(tmp_path) == (CAMERA, 0.1)
