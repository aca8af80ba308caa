"""`velvet scan` end to end on a small synthetic recording, and its answers to bad input."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from velvet.cli import main
from velvet.datasets.synth import SynthConfig, synth_scan
from velvet.db import ModelDatabase
from velvet.mesh import Mesh
from velvet.tsdf.config import PLANNER_TARGET_FACES
from velvet.tsdf.meshing import is_watertight

#: 12 ideal views (exact depth, rounded to mm) of the tall box: enough to see every side.
VIEWS = 12
#: The stored mesh, put into the ground-truth world through the reference marker's true pose, lies on the
#: true surface: median distance under half a 2 mm voxel, 95% of vertices within 1.5 voxels (the mm depth
#: rounding and marker-registration error of ~1 mm at 0.6 m both count here).
MEDIAN_M = 0.001
P95_M = 0.003
#: The decimated (stored) mesh encloses the full mesh's volume to 0.5% (measured ~0.01% on scans).
DECIMATED_VOLUME_REL = 0.005


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    root = tmp_path_factory.mktemp("scan")
    config = SynthConfig(n_views=VIEWS).ideal()
    synth_scan(root / "box", object_name="box_tall", config=config, seed=4)
    return root


def _surface_points(mesh: Mesh, count: int, rng) -> np.ndarray:
    tm = mesh.to_trimesh()
    areas = tm.area_faces
    faces = rng.choice(len(areas), size=count, p=areas / areas.sum())
    r1, r2 = rng.random((2, count))
    s = np.sqrt(r1)
    a, b, c = (mesh.vertices[mesh.faces[faces, i]] for i in range(3))
    return (1 - s)[:, None] * a + (s * (1 - r2))[:, None] * b + (s * r2)[:, None] * c


@pytest.fixture(scope="module")
def scanned(recording):
    db = recording / "velvet.db"
    ply = recording / "box.ply"
    assert main(["scan", str(recording / "box"), "--name", "box", "--db", str(db), "--mesh-out", str(ply), "-q",
                 "--rerun", str(recording / "scan.rrd")]) == 0
    return db, ply, json.loads((recording / "box.scan.json").read_text())


def test_scan_logs_one_entity_tree(recording, scanned):
    # the box under the support's pose, the object's pose with its mesh under it, plots under plots/
    from rerun.chunk import RrdReader

    _, _, report = scanned
    batches = {}
    for chunk in RrdReader(recording / "scan.rrd").stream():
        batches.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())

    def first(path, column):
        return np.asarray(next(b.column(column).to_pylist()[0] for b in batches[path] if column in b.schema.names))

    assert {"/world/markers/0", "/world/cameras/0", "/world/support", "/world/support/box", "/world/objects/box",
            "/world/objects/box/mesh", "/plots/markers/reprojection_rms_px"} <= set(batches)
    assert not [p for p in batches if p.startswith("/world/tsdf/box") or p.startswith("/residuals")]
    T_world_support, T_world_object = np.array(report["T_world_support"]), np.array(report["T_world_object"])
    assert np.allclose(first("/world/support", "Transform3D:translation"), T_world_support[:3, 3], atol=1e-9)
    box_min, box_max = np.array(report["box_min_support_m"]), np.array(report["box_max_support_m"])
    assert np.allclose(first("/world/support/box", "Boxes3D:centers"), [(box_min + box_max) / 2], atol=1e-6)
    assert np.allclose(first("/world/objects/box", "Transform3D:translation"), T_world_object[:3, 3], atol=1e-9)
    stored = Mesh.load(recording / "box.ply")
    assert np.allclose(first("/world/objects/box/mesh", "Mesh3D:vertex_positions"), stored.vertices, atol=1e-6)


def test_scan_stores_a_mesh_on_the_true_surface(recording, scanned):
    db, ply, report = scanned
    with ModelDatabase.open(db, readonly=True) as handle:
        record = handle.get_object("box")
    mesh = record.mesh
    assert record.provenance["T_world_object"] is not None
    assert report["metrics"]["mesh"]["watertight"]
    assert report["metrics"]["views_fused"] == VIEWS
    assert Mesh.load(ply).vertices.shape == mesh.vertices.shape
    assert (recording / "box.scan.json.config.json").exists()
    # planner-ready by default: decimated to the documented size, the full-resolution mesh kept beside it
    assert len(mesh.faces) <= PLANNER_TARGET_FACES
    full_info = report["metrics"]["mesh"]["full_resolution"]
    full = Mesh.load(report["mesh_full"])
    assert len(full.faces) == full_info["faces"] > 5 * len(mesh.faces)
    assert hashlib.sha256(Path(report["mesh_full"]).read_bytes()).hexdigest() == full_info["sha256"]
    assert is_watertight(full) and is_watertight(mesh)
    assert mesh.volume() == pytest.approx(full.volume(), rel=DECIMATED_VOLUME_REL)
    # object frame: base centre on the table, z up
    assert mesh.vertices[:, 2].min() == pytest.approx(0.0, abs=1e-9)
    lo, hi = mesh.bounds()
    assert np.allclose((lo[:2] + hi[:2]) / 2, 0.0, atol=1e-9)
    # into the ground-truth world: map world = reference marker frame
    gt_dir = recording / "box" / "groundtruth"
    markers = json.loads((gt_dir / "markers.json").read_text())["markers"]
    T_gt_map = np.array(markers[str(report["reference_marker_id"])]["T_world_marker"])
    T_world_object = np.array(report["T_world_object"])
    ours = mesh.transformed(T_gt_map @ T_world_object)
    truth = Mesh.load(gt_dir / "object.ply").transformed(np.loadtxt(gt_dir / "T_world_object.txt"))
    rng = np.random.default_rng(0)
    d, _ = cKDTree(_surface_points(truth, 200_000, rng)).query(ours.vertices)
    assert np.median(d) < MEDIAN_M
    assert np.percentile(d, 95) < P95_M


#: Fused view poses: ideal depth and exact markers register each view to ~1 mm / 0.2 deg of the truth.
VIEW_POSITION_M = 0.003
VIEW_ANGLE_DEG = 0.5


def test_scan_stores_its_fused_view_poses_and_the_model_alignment(recording, scanned):
    db, _, report = scanned
    with ModelDatabase.open(db, readonly=True) as handle:
        record = handle.get_object("box")
        views = handle.scan_views("box")
        alignment = handle.model_alignment("box")
    assert [v.frame_index for v in views] == list(range(VIEWS))
    gt_dir = recording / "box" / "groundtruth"
    T_gt_model = np.loadtxt(gt_dir / "T_world_object.txt")
    from velvet.datasets.recorded import read_tum_trajectory

    _, T_gt_camera = read_tum_trajectory(gt_dir / "trajectory.txt")
    assert alignment is not None and alignment.model_name == "box_tall"
    for view in views:
        # the stored T_object_camera, carried into the generator's model frame, is the true camera pose
        T_model_camera = alignment.T_model_object @ view.T_object_camera
        T_true = np.linalg.inv(T_gt_model) @ T_gt_camera[view.frame_index]
        assert np.linalg.norm(T_model_camera[:3, 3] - T_true[:3, 3]) < VIEW_POSITION_M
        cos = (np.trace(T_model_camera[:3, :3].T @ T_true[:3, :3]) - 1) / 2
        assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < VIEW_ANGLE_DEG
    # the scanned mesh through the alignment lies on the generator's model
    truth = Mesh.load(gt_dir / "object.ply")
    d, _ = cKDTree(_surface_points(truth, 200_000, np.random.default_rng(1))).query(
        record.mesh.transformed(alignment.T_model_object).vertices)
    assert np.median(d) < MEDIAN_M


def test_a_name_already_stored_is_refused(recording, scanned, capsys):
    db, _, _ = scanned
    assert main(["scan", str(recording / "box"), "--name", "box", "--db", str(db), "-q"]) == 2
    assert "--replace" in capsys.readouterr().err
    with ModelDatabase.open(db, readonly=True) as handle:
        assert [o.n_scans for o in handle.list_objects() if o.name == "box"] == [1]


def test_an_empty_box_writes_nothing(recording, capsys):
    db = recording / "empty.db"
    ply = recording / "empty.ply"
    assert main(["scan", str(recording / "box"), "--name", "x", "--db", str(db), "--mesh-out", str(ply),
                 "--box", "1.0", "1.0", "0.003", "1.1", "1.1", "0.1", "-q"]) == 2
    assert "no surface" in capsys.readouterr().err
    assert not db.exists() and not ply.exists()


def test_a_box_too_large_for_memory_is_refused(recording, capsys):
    db = recording / "big.db"
    assert main(["scan", str(recording / "box"), "--name", "x", "--db", str(db),
                 "--box", "-3", "-3", "0", "3", "3", "2", "-q"]) == 2
    err = capsys.readouterr().err
    assert "GiB" in err and "voxel size of at least" in err
    assert not db.exists()


def test_views_without_depth_are_skipped_and_reported(recording, tmp_path):
    copy = tmp_path / "holes"
    shutil.copytree(recording / "box", copy)
    blank = np.zeros(cv2.imread(str(copy / "depth" / "000003.png"), cv2.IMREAD_UNCHANGED).shape, np.uint16)
    cv2.imwrite(str(copy / "depth" / "000003.png"), blank)
    db = tmp_path / "v.db"
    assert main(["scan", str(copy), "--name", "box", "--db", str(db), "--report", str(tmp_path / "r.json"),
                 "--no-track", "-q"]) == 0
    report = json.loads((tmp_path / "r.json").read_text())
    assert "3" in report["metrics"]["views_skipped"]
    assert "no valid depth" in report["metrics"]["views_skipped"]["3"]
    assert report["metrics"]["views_fused"] == VIEWS - 1


def test_no_registered_view_is_an_error(recording, tmp_path, capsys):
    copy = tmp_path / "nomarkers"
    shutil.copytree(recording / "box", copy)
    for png in (copy / "color").iterdir():  # paint the markers out
        image = cv2.imread(str(png))
        cv2.imwrite(str(png), np.full_like(image, 128))
    db = tmp_path / "v.db"
    assert main(["scan", str(copy), "--name", "box", "--db", str(db), "-q"]) == 2
    assert capsys.readouterr().err.strip()
    assert not db.exists()
