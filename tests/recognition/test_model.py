"""Feature graphs: what training builds, serialisation round trip, refusal of other format versions, loading
from the database with its errors; segmentation and pose fitting on analytic input."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from velvet import geometry
from velvet.camera import PinholeCamera
from velvet.db import ModelDatabase
from velvet.recognition import FORMAT_VERSION, MODEL_KIND, FeatureModel, FeatureModelFormatError, RecognitionError
from velvet.recognition.config import SegmentationConfig
from velvet.recognition.hypotheses import kabsch
from velvet.recognition.library import load_models, symmetry_transforms
from velvet.recognition.segmentation import segment_patches

from .conftest import CAMERA

#: Training nodes lie on the mesh surface up to the depth noise and registration of the rendered views
#: (exact here: rendered depth, so only the 3x3 median and pixel rounding: well under 2 mm).
NODE_ON_SURFACE_TOLERANCE_M = 0.002


def test_training_builds_nodes_on_the_surface_with_graph_edges(box_tall):
    mesh, _, model = box_tall
    lo, hi = mesh.bounds()
    inside = np.all((model.points_object >= lo - NODE_ON_SURFACE_TOLERANCE_M)
                    & (model.points_object <= hi + NODE_ON_SURFACE_TOLERANCE_M), axis=1)
    assert inside.all()
    # on a box every surface point is near one of the six faces
    to_face = np.minimum(np.abs(model.points_object - lo), np.abs(model.points_object - hi)).min(axis=1)
    assert np.percentile(to_face, 95) < NODE_ON_SURFACE_TOLERANCE_M
    assert (model.view_counts > 1).any(), "features seen in several views must merge into one node"
    assert len(model.edges) > 0 and np.all(model.edges[:, 0] < model.edges[:, 1])
    lengths = np.linalg.norm(model.points_object[model.edges[:, 0]] - model.points_object[model.edges[:, 1]], axis=1)
    np.testing.assert_allclose(model.edge_lengths_m, lengths, rtol=1e-5)
    eigen = np.linalg.eigvalsh(model.covariances.astype(np.float64))
    assert np.all(eigen > 0), "covariances are positive definite"


def test_serialisation_round_trip(box_tall):
    _, _, model = box_tall
    back = FeatureModel.from_bytes(model.to_bytes())
    assert (back.name, back.detector, back.n_views) == (model.name, model.detector, model.n_views)
    for field in ("points_object", "covariances", "view_counts", "descriptors", "descriptor_node", "edges",
                  "edge_lengths_m"):
        np.testing.assert_array_equal(getattr(back, field), getattr(model, field))


def _with_version(data: bytes, version) -> bytes:
    archive = dict(np.load(io.BytesIO(data)))
    meta = json.loads(archive["meta"].tobytes())
    meta["format_version"] = version
    archive["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    buffer = io.BytesIO()
    np.savez(buffer, **archive)
    return buffer.getvalue()


def test_other_format_versions_and_damaged_bytes_are_refused(box_tall):
    _, _, model = box_tall
    with pytest.raises(FeatureModelFormatError, match="retrain"):
        FeatureModel.from_bytes(_with_version(model.to_bytes(), FORMAT_VERSION - 1))
    with pytest.raises(FeatureModelFormatError, match="retrain"):
        FeatureModel.from_bytes(model.to_bytes()[:200])


def test_load_models_from_the_database_and_its_errors(tmp_path, box_tall):
    mesh, _, model = box_tall
    path = tmp_path / "models.db"
    with ModelDatabase.open(path) as db:
        with pytest.raises(RecognitionError, match="no objects"):
            load_models(db)
        db.add_object("box_tall", mesh, provenance={"source": "test"})
        db.add_object("untrained", mesh, provenance={"source": "test"})
        with pytest.raises(RecognitionError, match="untrained.*velvet train"):
            load_models(db, ["untrained"])
        db.add_feature_model("box_tall", kind=MODEL_KIND, data=model.to_bytes(), config={},
                             format_version=FORMAT_VERSION)
        loaded = load_models(db, ["box_tall"])
        assert loaded[0].features.n_nodes == model.n_nodes
        db.add_feature_model("box_tall", kind=MODEL_KIND, data=model.to_bytes(), config={}, format_version=0)
        with pytest.raises(FeatureModelFormatError, match="version 0.*velvet train"):
            load_models(db, ["box_tall"])


def _plane_depth(camera: PinholeCamera, normal, offset) -> np.ndarray:
    """Depth of the plane n . p = offset seen by ``camera`` (0 where behind)."""
    v, u = np.mgrid[0:camera.height, 0:camera.width]
    rays = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u, float)], -1)
    z = offset / (rays @ np.asarray(normal, float))
    return np.where(z > 0, z, 0.0)


def test_segmentation_separates_depth_jumps_and_creases():
    camera = CAMERA
    wall = _plane_depth(camera, [0.0, 0.0, 1.0], 1.0)                    # fronto-parallel at 1 m
    step = wall.copy()
    step[:, camera.width // 2:] = 0.8                                     # a 20 cm depth jump
    config = SegmentationConfig(max_patch_cells=10**6)                   # no tiling: components only
    assert segment_patches(wall, camera, config=config).n_patches == 1
    jump = segment_patches(step, camera, config=config)
    assert jump.n_patches == 2
    tilted = _plane_depth(camera, geometry.rotvec_to_matrix([0.0, np.radians(60.0), 0.0]) @ [0, 0, 1.0], 0.9)
    crease = np.where(np.arange(camera.width)[None] < camera.width // 2, wall, tilted)
    crease = np.where(crease > 0, crease, 0.0)
    assert segment_patches(crease.astype(np.float32), camera, config=config).n_patches >= 2
    tiled = segment_patches(wall, camera, config=SegmentationConfig())
    assert tiled.n_patches > 1 and all(tiled.adjacency[p] for p in range(tiled.n_patches))


def test_kabsch_recovers_a_rigid_transform():
    rng = np.random.default_rng(5)
    T = geometry.from_rotvec(rng.normal(size=3), rng.normal(size=3))
    points = rng.normal(size=(20, 3))
    np.testing.assert_allclose(kabsch(points, geometry.transform_points(T, points)), T, atol=1e-9)


def test_symmetries_in_bop_form_become_transforms():
    sym = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0.01, 0, 0]}],
           "symmetries_discrete": [np.diag([1.0, -1.0, -1.0, 1.0]).reshape(-1).tolist()]}
    transforms = symmetry_transforms(sym)
    np.testing.assert_array_equal(transforms[0], np.eye(4))
    assert len(transforms) == 1 + 1 + 35
    # every continuous sample keeps the axis point in place
    for T in transforms[2:]:
        np.testing.assert_allclose(geometry.transform_points(T, np.array([[0.01, 0, 0.3]]))[0], [0.01, 0, 0.3],
                                   atol=1e-12)


def test_patch_adjacency_matches_a_direct_scan():
    from velvet.recognition.segmentation import _adjacency

    rng = np.random.default_rng(6)
    labels = rng.integers(-1, 6, (13, 17))
    expected = {k: set() for k in range(6)}
    h, w = labels.shape
    for r in range(h):
        for c in range(w):
            for dr, dc in ((0, 1), (1, 0), (0, 2), (2, 0), (2, 2), (2, -2)):  # within two cells
                rr, cc = r + dr, c + dc
                if 0 <= rr < h and 0 <= cc < w and min(labels[r, c], labels[rr, cc]) >= 0 \
                        and labels[r, c] != labels[rr, cc]:
                    expected[labels[r, c]].add(labels[rr, cc])
                    expected[labels[rr, cc]].add(labels[r, c])
    assert _adjacency(labels, 6) == [sorted(expected[k]) for k in range(6)]
