"""synth clutter: BOP layout, units, ground truth against the depth images, reproducibility."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from velvet import geometry
from velvet.datasets.bop import read_bop_models_info, read_bop_scene
from velvet.datasets.synth import SynthConfig, object_dimensions, object_names
from velvet.datasets.synth.clutter import ClutterConfig, synth_clutter

#: Ideal-mode depth must lie on the posed models within the 0.1 mm storage unit plus float round-off;
#: 1 mm catches any mm/m or pose-convention slip by orders of magnitude.
IDEAL_DEPTH_TOLERANCE_M = 0.001
SCENE_GT_KEYS = {"obj_id", "cam_R_m2c", "cam_t_m2c"}
GT_INFO_KEYS = {"bbox_obj", "bbox_visib", "px_count_all", "px_count_valid", "px_count_visib", "visib_fract"}


@pytest.fixture(scope="module")
def clutter(tmp_path_factory) -> Path:
    config = ClutterConfig(synth=SynthConfig().ideal(), isolated_per_object=1, cluttered_scenes=1)
    return synth_clutter(tmp_path_factory.mktemp("synth") / "clutter", config=config, seed=21)


def test_bop_layout_keys_and_units(clutter):
    camera = json.loads((clutter / "camera.json").read_text())
    assert {"fx", "fy", "cx", "cy", "width", "height", "depth_scale"} <= set(camera)
    assert camera["width"] == 640 and camera["fx"] == pytest.approx(570.3)
    info = read_bop_models_info(clutter / "models")
    assert sorted(info) == [1, 2, 3, 4, 5]
    raw_info = json.loads((clutter / "models" / "models_info.json").read_text())
    box = object_dimensions(object_names()[0])["size_m"]
    assert [raw_info["1"][k] for k in ("size_x", "size_y", "size_z")] == pytest.approx([1000 * s for s in box])
    scenes = json.loads((clutter / "scenes.json").read_text())
    assert len(scenes["S_I"]) == 5 and len(scenes["S_C"]) == 1
    assert [len(o["obj_ids"]) for o in scenes["S_C"][0]["observations"]] == [5, 4, 3, 2]
    K = np.array([[camera["fx"], 0, camera["cx"]], [0, camera["fy"], camera["cy"]], [0, 0, 1]])
    for scene_dir in sorted((clutter / "test").iterdir()):
        scene_camera = json.loads((scene_dir / "scene_camera.json").read_text())
        scene_gt = json.loads((scene_dir / "scene_gt.json").read_text())
        gt_info = json.loads((scene_dir / "scene_gt_info.json").read_text())
        assert set(scene_camera) == set(scene_gt) == set(gt_info)
        for im_id, entry in scene_camera.items():
            assert np.allclose(np.reshape(entry["cam_K"], (3, 3)), K)
            assert entry["depth_scale"] == pytest.approx(0.1)
            assert (scene_dir / "rgb" / f"{int(im_id):06d}.png").is_file()
            for k, (gt, inf) in enumerate(zip(scene_gt[im_id], gt_info[im_id])):
                assert set(gt) == SCENE_GT_KEYS and set(inf) == GT_INFO_KEYS
                assert len(gt["cam_R_m2c"]) == 9 and len(gt["cam_t_m2c"]) == 3
                assert 500 < np.linalg.norm(gt["cam_t_m2c"]) < 1600  # millimetres, camera ~0.75-1.05 m away
                assert 0 < inf["px_count_visib"] <= inf["px_count_all"]
                assert (scene_dir / "mask_visib" / f"{int(im_id):06d}_{k:06d}.png").is_file()
    targets = json.loads((clutter / "test_targets_bop19.json").read_text())
    assert len(targets) == 5 + (5 + 4 + 3 + 2)


def test_depth_matches_posed_models(clutter):
    meshes = {}
    for obj_id in range(1, 6):
        mesh = o3d.io.read_triangle_mesh(str(clutter / "models" / f"obj_{obj_id:06d}.ply"))
        mesh.scale(0.001, center=(0.0, 0.0, 0.0))  # BOP models are millimetres
        meshes[obj_id] = mesh
    scene = read_bop_scene(clutter / "test" / "000006")
    for im_id in range(len(scene)):
        frame = scene.frame(im_id)
        objects = scene.objects(im_id, with_masks=True)
        for obj in objects:
            raycast = o3d.t.geometry.RaycastingScene()
            posed = o3d.geometry.TriangleMesh(meshes[obj.obj_id]).transform(obj.T_camera_object)
            raycast.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(posed))
            mask = obj.mask_visib & (frame.depth_m > 0)
            assert mask.sum() > 200
            vs, us = np.nonzero(mask)
            points = frame.camera.backproject(np.stack([us, vs], 1), frame.depth_m[vs, us])
            distance = raycast.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
            assert distance.max() < IDEAL_DEPTH_TOLERANCE_M, (im_id, obj.obj_id, distance.max())
        # objects stand on the table: model z = 0 maps to the world table top (z = 0)
        T_world_camera = geometry.invert(scene.T_camera_world(im_id))
        for obj in objects:
            T_world_object = T_world_camera @ obj.T_camera_object
            assert abs(T_world_object[2, 3]) < 1e-6 and abs(T_world_object[2, 2] - 1.0) < 1e-9


def test_same_seed_identical_bop_files(tmp_path):
    config = ClutterConfig(isolated_per_object=0, cluttered_scenes=1, min_objects=4)
    a = synth_clutter(tmp_path / "a", config=config, seed=3)
    b = synth_clutter(tmp_path / "b", config=config, seed=3)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert len(files) > 10
    for relative in files:
        assert (a / relative).read_bytes() == (b / relative).read_bytes(), relative
