"""Recognition models ready for matching: feature graphs with their meshes, symmetries and one descriptor index."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

from ..mesh import Mesh
from .config import MatchingConfig, RefinementConfig, VerificationConfig
from .model import FORMAT_VERSION, MODEL_KIND, FeatureModel, FeatureModelFormatError, RecognitionError

log = logging.getLogger(__name__)

__all__ = ["ObjectModel", "ModelLibrary", "load_models", "symmetry_transforms"]

#: FLANN kd-trees of the SIFT index (OpenCV's usual 4-5: more trees, better recall, slower build).
_FLANN_TREES = 4
_FLANN_KDTREE = 1
#: FLANN's LSH index for ORB's binary descriptors (OpenCV's recommended 6 tables, 12-bit keys, probe level 1):
#: 0.15 s instead of 0.8 s for brute-force Hamming on 1500 x 17000 descriptors at load ~12 (measured).
_FLANN_LSH = 6
_LSH_TABLES = 6
_LSH_KEY_BITS = 12
_LSH_PROBE_LEVEL = 1
#: Angular step (rad) with which a continuous symmetry is sampled into discrete ones for de-duplication.
_CONTINUOUS_SYMMETRY_STEP_RAD = np.radians(10.0)


def symmetry_transforms(symmetries: dict | None) -> np.ndarray:
    """(S, 4, 4) T_object_object symmetry transforms of a BOP-form symmetry dict (identity first).

    Continuous symmetries are sampled every 10 degrees.
    """
    out = [np.eye(4)]
    if not symmetries:
        return np.stack(out)
    from .. import geometry

    for T in symmetries.get("symmetries_discrete", []) or []:
        out.append(np.asarray(T, dtype=np.float64).reshape(4, 4))
    for entry in symmetries.get("symmetries_continuous", []) or []:
        axis = np.asarray(entry["axis"], dtype=np.float64)
        axis = axis / np.linalg.norm(axis)
        offset = np.asarray(entry.get("offset", [0.0, 0.0, 0.0]), dtype=np.float64)
        for angle in np.arange(_CONTINUOUS_SYMMETRY_STEP_RAD, 2 * np.pi, _CONTINUOUS_SYMMETRY_STEP_RAD):
            R = geometry.rotvec_to_matrix(axis * angle)
            out.append(geometry.make_transform(R, offset - R @ offset))
    return np.stack(out)


@dataclass(frozen=True, eq=False)
class ObjectModel:
    """One object as recognition needs it.

    Attributes:
        name: database name.
        features: its feature graph.
        mesh: the object's mesh (object frame, metres) for refinement and verification.
        diameter_m: largest extent of the mesh, metres.
        symmetries: (S, 4, 4) T_object_object transforms leaving its look unchanged (identity first).
        surface_points, surface_normals: (P, 3) samples of the mesh surface (object frame) for ICP.
        render_mesh: ``mesh`` decimated for verification renders.
        face_colors: (F, 3) float mean vertex colour per face of ``render_mesh`` (0-255), or None when the mesh
            has no colours.
        edge_keys: sorted int64 keys i * N + j of the feature graph edges.
    """

    name: str
    features: FeatureModel
    mesh: Mesh
    diameter_m: float
    symmetries: np.ndarray
    render_mesh: Mesh
    surface_points: np.ndarray
    surface_normals: np.ndarray
    face_colors: np.ndarray | None
    edge_keys: np.ndarray

    @classmethod
    def build(cls, name: str, features: FeatureModel, mesh: Mesh, *, symmetries: dict | None = None,
              refinement: RefinementConfig = RefinementConfig(),
              verification: VerificationConfig = VerificationConfig(), seed: int = 0) -> "ObjectModel":
        from ..tsdf.cleanup import decimate

        points, normals = _sample_surface(mesh, refinement.model_points, np.random.default_rng(seed))
        render_mesh = decimate(mesh, target_faces=verification.model_faces)
        colors = None
        if render_mesh.vertex_colors is not None:
            colors = render_mesh.vertex_colors.astype(np.float64)[render_mesh.faces].mean(axis=1)
        return cls(name, features, mesh, float(mesh.diameter()), symmetry_transforms(symmetries), render_mesh,
                   points, normals, colors, features.edge_keys())

    @property
    def centre_object(self) -> np.ndarray:
        lo, hi = self.mesh.bounds()
        return (lo + hi) / 2


def _sample_surface(mesh: Mesh, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    tri = mesh.vertices[mesh.faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(cross, axis=1)
    keep = area > 0
    tri, cross, area = tri[keep], cross[keep], area[keep]
    face = rng.choice(len(tri), size=n, p=area / area.sum())
    a, b = rng.random((2, n))
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    t = tri[face]
    points = t[:, 0] + a[:, None] * (t[:, 1] - t[:, 0]) + b[:, None] * (t[:, 2] - t[:, 0])
    return points, cross[face] / area[face, None]


@dataclass(frozen=True, eq=False)
class ModelLibrary:
    """Objects to recognise with one descriptor index over all their nodes (build once, use per frame).

    Attributes:
        objects: the models.
        detector: the detector every model uses.
        descriptors: (M, D) all descriptors; descriptor_object, descriptor_node: (M,) int32 owners.
        (the index: a FLANN kd-forest for SIFT, FLANN LSH for ORB)
        config: matching options the index was built with.
    """

    objects: tuple[ObjectModel, ...]
    detector: str
    descriptors: np.ndarray
    descriptor_object: np.ndarray
    descriptor_node: np.ndarray
    config: MatchingConfig = field(default_factory=MatchingConfig)
    _index: object = None

    @classmethod
    def build(cls, objects: Sequence[ObjectModel], *, config: MatchingConfig = MatchingConfig()) -> "ModelLibrary":
        objects = tuple(objects)
        if not objects:
            raise RecognitionError("no object models to recognise; train some with `velvet train --db DB --all`")
        detectors = {o.features.detector for o in objects}
        if len(detectors) > 1:
            listing = ", ".join(f"{o.name}: {o.features.detector}" for o in objects)
            raise RecognitionError(f"the models use different detectors ({listing}); retrain them with one "
                                   "`velvet train --detector`")
        detector = detectors.pop()
        _seed_flann(config.index_seed)
        descriptors = np.concatenate([o.features.descriptors for o in objects])
        owner = np.concatenate([np.full(len(o.features.descriptors), k, np.int32) for k, o in enumerate(objects)])
        node = np.concatenate([o.features.descriptor_node for o in objects]).astype(np.int32)
        if detector == "sift":
            index = cv2.flann_Index(np.ascontiguousarray(descriptors, np.float32),
                                    {"algorithm": _FLANN_KDTREE, "trees": _FLANN_TREES})
        else:
            index = cv2.flann_Index(np.ascontiguousarray(descriptors, np.uint8),
                                    {"algorithm": _FLANN_LSH, "table_number": _LSH_TABLES, "key_size": _LSH_KEY_BITS,
                                     "multi_probe_level": _LSH_PROBE_LEVEL})
        return cls(objects, detector, descriptors, owner, node, config, index)

    def knn(self, query: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(N, k) indices into :attr:`descriptors` and (N, k) distances (L2 for SIFT, Hamming bits for ORB)."""
        k = min(k, len(self.descriptors))
        if len(query) == 0:
            return np.zeros((0, k), np.int64), np.zeros((0, k))
        if self.detector == "sift":
            indices, dist2 = self._index.knnSearch(np.ascontiguousarray(query, np.float32), k,
                                                   params={"checks": self.config.flann_checks})
            return indices.astype(np.int64), np.sqrt(np.maximum(dist2.astype(np.float64), 0.0))
        indices, bits = self._index.knnSearch(np.ascontiguousarray(query, np.uint8), k,
                                              params={"checks": self.config.flann_checks})
        indices = indices.astype(np.int64)
        dists = np.where(indices >= 0, bits.astype(np.float64), np.inf)  # LSH may find fewer than k
        return indices, dists


def _seed_flann(seed: int) -> None:
    """Seed OpenCV's RNG (cv::theRNG, per thread), the random source of its FLANN (random kd-tree split
    dimensions, LSH tables): the same models then give the same index and the same matches in every run."""
    cv2.setRNGSeed(int(seed))


def load_models(db, names: Sequence[str] | None = None, *, refinement: RefinementConfig = RefinementConfig(),
                verification: VerificationConfig = VerificationConfig()) -> list[ObjectModel]:
    """The ObjectModels of ``names`` (default: every object) of an open ModelDatabase.

    Raises RecognitionError for an empty database or an object without a feature model (naming it and
    how to train it), FeatureModelFormatError for a model of another format version.
    """
    names = list(db.object_names() if names is None else names)
    if not names:
        raise RecognitionError(f"{db.path}: the database holds no objects; add some with `velvet scan` and train "
                               "them with `velvet train --db DB --all`")
    models = []
    for name in names:
        record = db.get_object(name)  # unknown name: DatabaseError listing the names there
        stored = db.feature_models(name, kind=MODEL_KIND)
        if not stored:
            raise RecognitionError(f"{db.path}: object {name!r} has no feature model; train it with "
                                   f"`velvet train --db {db.path} --object {name}`")
        latest = stored[-1]
        version = latest.format_version
        if version != FORMAT_VERSION:
            raise FeatureModelFormatError(
                f"{db.path}: the feature model of {name!r} has format version {version}, this velvet reads "
                f"{FORMAT_VERSION}; retrain it with `velvet train --db {db.path} --object {name}`")
        features = FeatureModel.from_bytes(latest.data, source=f"{db.path}: feature model of {name!r}")
        models.append(ObjectModel.build(name, features, record.mesh, symmetries=record.symmetries,
                                        refinement=refinement, verification=verification))
    return models
