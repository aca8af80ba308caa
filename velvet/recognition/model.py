"""The feature-graph model of an object and its serialisation.

Nodes are 3-D features in the object frame (a feature seen in several training views is one node with
all its descriptors and a covariance fused from the depth noise model); edges join nodes that lie near
each other on the surface and were seen together in a view, with their metric distance.

Serialised form (``kind = "feature_graph"`` in the database): an uncompressed ``numpy.savez`` archive
whose ``meta`` entry is JSON with ``format_version`` (:data:`FORMAT_VERSION`); a model of another
version is refused with a retrain hint, never guessed at.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field

import numpy as np

from ..errors import VelvetError

__all__ = ["FORMAT_VERSION", "MODEL_KIND", "FeatureModel", "RecognitionError", "FeatureModelFormatError"]

#: Layout version of the serialised model; bump on every change of the arrays or their meaning.
FORMAT_VERSION = 1
#: ``kind`` of the model in the database's feature_models table.
MODEL_KIND = "feature_graph"
_ARRAYS = ("points_object", "covariances", "view_counts", "descriptors", "descriptor_node", "edges",
           "edge_lengths_m")


class RecognitionError(VelvetError):
    """Recognition cannot run on this input (no models, a scene without depth, an untrained object)."""


class FeatureModelFormatError(RecognitionError):
    """A stored feature model is of another format version or damaged."""


@dataclass(frozen=True, eq=False)
class FeatureModel:
    """A feature graph of one object.

    Attributes:
        name: the object's name in the database.
        detector: ``"sift"`` or ``"orb"`` (the scene must use the same).
        points_object: (N, 3) float64 node positions, object frame, metres.
        covariances: (N, 3, 3) float32 node position covariances, object frame, m^2.
        view_counts: (N,) int32 training views each node was seen in.
        descriptors: (M, D) float32 unit SIFT or (M, 32) uint8 ORB descriptors of all nodes.
        descriptor_node: (M,) int32 node index of each descriptor.
        edges: (E, 2) int32 node index pairs (i < j), sorted.
        edge_lengths_m: (E,) float32 metric distance of each edge, metres.
        n_views: training views used.
        info: JSON-able notes (training source, timings).
    """

    name: str
    detector: str
    points_object: np.ndarray
    covariances: np.ndarray
    view_counts: np.ndarray
    descriptors: np.ndarray
    descriptor_node: np.ndarray
    edges: np.ndarray
    edge_lengths_m: np.ndarray
    n_views: int
    info: dict = field(default_factory=dict)

    @property
    def n_nodes(self) -> int:
        return len(self.points_object)

    def edge_keys(self) -> np.ndarray:
        """(E,) int64 sorted keys i * N + j of the edges (for membership look-ups)."""
        return np.sort(self.edges[:, 0].astype(np.int64) * self.n_nodes + self.edges[:, 1])

    def to_bytes(self) -> bytes:
        meta = {"format_version": FORMAT_VERSION, "name": self.name, "detector": self.detector,
                "n_views": int(self.n_views), "info": self.info}
        buffer = io.BytesIO()
        np.savez(buffer, meta=np.frombuffer(json.dumps(meta).encode("utf-8"), dtype=np.uint8),
                 **{k: getattr(self, k) for k in _ARRAYS})
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes, *, source: str = "feature model") -> "FeatureModel":
        """Decode :meth:`to_bytes` output; raises FeatureModelFormatError on another version or damage."""
        retrain = "retrain it with `velvet train --db DB --object NAME`"
        try:
            archive = np.load(io.BytesIO(bytes(data)), allow_pickle=False)
            meta = json.loads(archive["meta"].tobytes().decode("utf-8"))
        except Exception as error:  # numpy/zipfile raise many types on damaged bytes
            raise FeatureModelFormatError(f"{source}: cannot be decoded ({type(error).__name__}: {error}); "
                                          f"{retrain}") from None
        version = meta.get("format_version")
        if version != FORMAT_VERSION:
            raise FeatureModelFormatError(
                f"{source}: feature model format version {version}, this velvet reads version {FORMAT_VERSION}; "
                f"{retrain}")
        try:
            arrays = {k: archive[k] for k in _ARRAYS}
        except KeyError as error:
            raise FeatureModelFormatError(f"{source}: lacks array {error}; {retrain}") from None
        return cls(name=meta["name"], detector=meta["detector"], n_views=int(meta["n_views"]),
                   info=meta.get("info", {}), **arrays)
