"""Point-pair-feature voting (velvet/recognition/ppf.py): simulate a scene at a known pose, recover the pose."""

from __future__ import annotations

import numpy as np
import pytest

from velvet import geometry
from velvet.mesh import Mesh
from velvet.recognition import ModelLibrary, ObjectModel, RecognitionConfig, TrainingConfig, recognize
from velvet.recognition import render_mesh_views, train_feature_model
from velvet.recognition.config import GeometricConfig, PPFConfig
from velvet.recognition.geometric import GeometricLibrary
from velvet.recognition.ppf import (PPFScene, boundary_support, cluster_poses, normal_agreement, ppf_model,
                                    support_gap, vote_poses)
from velvet.recognition.training import load_textured_mesh
from velvet.render.scene import Texture

from .conftest import camera_pose, render_frame, yaw_pose

#: The pose goal on a rendered frame: the issue's real-data goal for the milk carton (5 deg, 1 cm), stated on the
#: object's centre and as ADD-S (mean distance of the model's points at the found pose to the nearest model point at
#: the true pose; the mustard bottle is nearly mirror-symmetric front to back, which ADD-S does not punish).
TRANSLATION_TOLERANCE_M = 0.01
ADDS_TOLERANCE_M = 0.01
#: Raw voting on an exact, noise-free scene is limited by its bins (12 degrees, 1 cm), before any ICP.
VOTE_ROTATION_TOLERANCE_DEG = 12.0
VOTE_TRANSLATION_TOLERANCE_M = 0.02
#: Grey of an untextured object (no appearance for SIFT: the feature model gets almost no nodes).
PLAIN_GREY = 150
TRAINING_VIEWS = 4
MUSTARD = "006_mustard_bottle"


def _plain(texture: Texture) -> Texture:
    return Texture(np.full((8, 8, 3), PLAIN_GREY, np.uint8), np.zeros_like(texture.face_uv) + 3.5,
                   texture.corner_normals)


class _MeshOnly:
    """What ppf_model reads of an ObjectModel (its mesh and diameter), without training a feature model."""

    def __init__(self, mesh: Mesh):
        self.mesh = mesh
        self.diameter_m = float(mesh.diameter())


def _two_boxes() -> Mesh:
    """An asymmetric solid: a 10 x 6 x 20 cm box with a 5 cm cube on one corner of its top (no symmetry, so a
    recovered pose is unique)."""
    import trimesh

    big = trimesh.creation.box(extents=(0.10, 0.06, 0.20))
    small = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    small.apply_translation((0.025, 0.005, 0.125))
    both = trimesh.util.concatenate([big, small])
    return Mesh(np.asarray(both.vertices, np.float64), np.asarray(both.faces, np.int64), None)


def _adds(model_points: np.ndarray, T_found: np.ndarray, T_true: np.ndarray) -> float:
    from scipy.spatial import cKDTree

    found = geometry.transform_points(T_found, model_points)
    true = geometry.transform_points(T_true, model_points)
    return float(np.mean(cKDTree(true).query(found)[0]))


def test_voting_recovers_the_pose_of_an_exact_copy_of_the_model():
    mesh = _two_boxes()
    config = PPFConfig()
    model = ppf_model(_MeshOnly(mesh), config=config)
    T_true = geometry.from_rotvec(np.array([0.4, -1.1, 0.7]), np.array([0.05, -0.02, 0.8]))
    # the scene: the model's own oriented points at T_true, every one a possible reference point
    points = geometry.transform_points(T_true, model.points)
    normals = model.normals @ T_true[:3, :3].T
    scene = PPFScene(points, normals, np.zeros(len(points), np.int32), [])
    T, votes = vote_poses(scene, model, config=config)
    best, score, members = cluster_poses(T, votes, model, config=config)[0]
    angle = np.degrees(geometry.rotation_angle(best[:3, :3].T @ T_true[:3, :3]))
    offset = np.linalg.norm(geometry.transform_points(best, model.centre[None])[0] -
                            geometry.transform_points(T_true, model.centre[None])[0])
    assert angle < VOTE_ROTATION_TOLERANCE_DEG and offset < VOTE_TRANSLATION_TOLERANCE_M, (angle, offset, members)


def test_boundary_support_tells_an_object_from_a_patch_of_a_larger_surface():
    h, w = 40, 40
    model_depth = np.zeros((h, w))
    model_depth[15:25, 15:25] = 1.0
    us, vs = np.meshgrid(np.arange(w), np.arange(h))
    wall = np.stack([us * 0.01, vs * 0.01, np.full((h, w), 1.0)], axis=-1)  # a flat surface at the model's depth
    background = wall.copy()
    background[..., 2] = 1.5
    background[15:25, 15:25, 2] = 1.0
    assert boundary_support(model_depth, wall, tolerance_m=0.015) == 0.0
    assert boundary_support(model_depth, background, tolerance_m=0.015) == 1.0
    # the same wall as a removed support plane (z = 1) is where an object stands: its border is supported
    plane = (np.array([0.0, 0.0, -1.0]), 1.0)
    assert boundary_support(model_depth, wall, tolerance_m=0.015, planes=[plane], plane_distance_m=0.01) == 1.0


def test_normal_agreement_rejects_a_tilted_surface():
    mesh = Mesh(np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [0.0, 1.0, 0.0]]), np.array([[0, 1, 2]]), None)
    face = np.zeros((4, 4), np.int64)
    mask = np.ones((4, 4), bool)
    facing = np.tile([0.0, 0.0, -1.0], (4, 4, 1))
    tilted = np.tile([0.0, np.sin(np.radians(45)), -np.cos(np.radians(45))], (4, 4, 1))
    assert normal_agreement(mesh, np.eye(4), face, mask, facing, max_angle_deg=30.0) == 1.0
    assert normal_agreement(mesh, np.eye(4), face, mask, tilted, max_angle_deg=30.0) == 0.0


def test_support_gap_is_small_for_an_object_on_the_table_only():
    table = (np.array([0.0, -1.0, 0.0]), 0.5)  # the plane y = 0.5 below the camera, the camera on its positive side
    cube = np.array([[x, y, z] for x in (0.0, 0.1) for y in (0.4, 0.5) for z in (1.0, 1.1)])
    assert support_gap(cube, [table]) == pytest.approx(0.0)
    assert support_gap(cube - [0.0, 0.2, 0.0], [table]) == pytest.approx(0.2)  # floating 20 cm above the table
    assert support_gap(cube + [0.0, 0.05, 0.0], [table]) == pytest.approx(0.05)  # sunk 5 cm into it
    assert support_gap(cube, []) is None


def test_untextured_ycb_mesh_rendered_on_a_table_is_found_by_ppf(realdata):
    """The simulate-then-recover check of the YCB-Video path: the untextured mustard bottle mesh rendered on the
    synthetic table at a known pose (sensor noise on), trained from plain renders, recovered by the PPF source
    within 1 cm (centre and ADD-S), although the model's colours disagree with the scene's."""
    mesh, texture, _ = load_textured_mesh(realdata / "ycb-meshes" / "ycb" / "meshes" / f"{MUSTARD}_textured.gltf")
    texture = _plain(texture)
    training = TrainingConfig(mesh_views=TRAINING_VIEWS)
    features = train_feature_model(MUSTARD, mesh, render_mesh_views(mesh, texture, config=training), config=training)
    # the model keeps the mesh's generated label colours, as `velvet train --from-mesh` stores them, while the
    # scene shows the object plain grey: shape detections must not be vetoed by colours that are not the object's
    assert mesh.vertex_colors is not None
    model = ObjectModel.build(MUSTARD, features, mesh)
    # "always": the shading of the grey renders gives SIFT a few dozen nodes, about auto mode's threshold
    config = RecognitionConfig(geometric=GeometricConfig(mode="always"))
    library = ModelLibrary.build([model])

    T_world_object = yaw_pose(0.02, -0.03, 35.0)
    T_world_camera = camera_pose(np.array([0.0, 0.0, 0.1]), distance_m=0.6, elevation_deg=35.0, azimuth_deg=20.0)
    frame = render_frame([(mesh, texture, T_world_object)], T_world_camera, rng=np.random.default_rng(3))
    T_true = geometry.invert(T_world_camera) @ T_world_object

    geometric = GeometricLibrary.build(library, config=config.geometric)
    result = recognize(frame, library, config=config, geometric=geometric)
    assert result.counts["geometric_planes"] >= 1, "the table plane was not removed"
    assert result.detections, f"nothing found: {result.counts}"
    best = result.detections[0]
    assert best.name == MUSTARD and best.evidence.boundary_support is not None
    assert best.evidence.support_gap_m < PPFConfig().max_support_gap_m  # it stands on the table
    centre = model.centre_object[None]
    offset = np.linalg.norm(geometry.transform_points(best.T_camera_object, centre) -
                            geometry.transform_points(T_true, centre))
    adds = _adds(model.surface_points, best.T_camera_object, T_true)
    assert offset < TRANSLATION_TOLERANCE_M and adds < ADDS_TOLERANCE_M, (offset, adds, best.evidence)
    # the same model without colours scores the same: colour does not enter a shape detection's score
    plain = ModelLibrary.build([ObjectModel.build(MUSTARD, features, Mesh(mesh.vertices, mesh.faces, None))])
    again = recognize(frame, plain, config=config, geometric=GeometricLibrary.build(plain, config=config.geometric))
    assert best.evidence.color_agreement is not None and again.detections[0].evidence.color_agreement is None
    assert again.detections[0].score == pytest.approx(best.score)


def test_ppf_config_names_a_bad_value():
    from velvet.errors import ConfigError

    with pytest.raises(ConfigError, match="distance_step_m"):
        PPFConfig(distance_step_m=0.0)
    with pytest.raises(ConfigError, match="source"):
        GeometricConfig(source="sift")
