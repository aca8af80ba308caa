"""`velvet fuse` on real Kinect frames (slambook2 ch5, MIT): the mesh re-renders the input depth."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest

from velvet import geometry
from velvet.cli import main
from velvet.datasets import open_dataset
from velvet.mesh import Mesh

#: ch5 is a room at 1-3 m seen by a Kinect v1 (depth noise ~1-3 cm there) with approximate SLAM poses
#: (README: frames 2-5 agree to 1.7-2.7 cm, frame 1 is 20 cm off): a pixel "agrees" within 5 cm.
AGREE_M = 0.05
#: "Most valid pixels": more than this fraction of all valid pixels of the 5 views (frame 1's poor pose
#: costs it about half of its pixels; the others agree at 0.75-0.87, measured).
MOST = 0.65
#: Where the mesh is hit, the median depth error stays within half a 3 cm voxel.
MEDIAN_ERROR_M = 0.015
#: Specks (pieces within 2 voxels) are stray measurements: well under 1% of the faces.
SPECK_FACES_MAX = 0.01


def _render_depth(scene, camera, T_world_camera):
    rays = scene.create_rays_pinhole(o3d.core.Tensor(camera.K), o3d.core.Tensor(geometry.invert(T_world_camera)),
                                     camera.width, camera.height)
    t_hit = scene.cast_rays(rays)["t_hit"].numpy()
    direction_camera = rays.numpy()[..., 3:] @ geometry.invert(T_world_camera)[:3, :3].T
    return np.where(np.isfinite(t_hit), t_hit * direction_camera[..., 2], 0.0)


@pytest.fixture(scope="module")
def ch5(realdata, tmp_path_factory):
    src = realdata / "slambook2-kinect" / "ch5" / "rgbd"
    out = tmp_path_factory.mktemp("ch5")
    dataset = out / "ch5"
    assert main(["convert", "pairs", str(src), "--out", str(dataset), "--intrinsics", "518", "519", "325.5",
                 "253.5", "--depth-scale", "1000", "--poses", str(src / "pose.txt"), "-q"]) == 0
    return dataset, out


def test_fused_mesh_rerenders_the_input_depth(ch5):
    dataset_path, out = ch5
    mesh_path = out / "ch5.ply"
    assert main(["fuse", str(dataset_path), "--poses", str(dataset_path / "poses.txt"), "--voxel-size", "0.03",
                 "--out", str(mesh_path), "-q"]) == 0
    report = json.loads((out / "ch5.ply.report.json").read_text())
    assert report["views_fused"] == 5
    assert (out / "ch5.ply.config.json").exists()
    # every depth pixel the range limit dropped is counted (ch5 is a room: ~half its depth lies beyond 3 m)
    dataset = open_dataset(dataset_path)
    depths = [frame.depth_m for frame in dataset]
    assert report["depth_range"]["valid"] == sum(int(np.count_nonzero(d > 0)) for d in depths)
    assert report["depth_range"]["beyond_max"] == sum(int(np.count_nonzero(d > 3.0)) for d in depths) > 0
    # the clean-up keeps the scene: what it removed is counted, and it is only specks
    removed = report["mesh"]["components_removed"]
    assert removed["components_removed"] == removed["specks_removed"]
    assert removed["faces_removed"] < SPECK_FACES_MAX * report["mesh"]["raw_faces"]
    mesh = Mesh.load(mesh_path)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    agree = valid_total = 0
    for frame in dataset:
        rendered = _render_depth(scene, dataset.camera, frame.T_world_camera)
        valid = (frame.depth_m > 0) & (frame.depth_m <= 3.0)
        error = np.abs(rendered - frame.depth_m)
        hit = valid & (rendered > 0)
        assert np.median(error[hit]) < MEDIAN_ERROR_M
        agree += np.count_nonzero(hit & (error < AGREE_M))
        valid_total += np.count_nonzero(valid)
    assert agree / valid_total > MOST


def test_fuse_refuses_a_volume_too_large(ch5, capsys):
    dataset_path, out = ch5
    assert main(["fuse", str(dataset_path), "--voxel-size", "0.002", "--out", str(out / "big.ply"), "-q"]) == 2
    err = capsys.readouterr().err
    assert "GiB" in err and "voxel size of at least" in err
    assert not (out / "big.ply").exists()
