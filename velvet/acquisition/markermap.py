"""Artifacts of marker acquisition: the marker map, registered views, and a registration result.

map.json (DESIGN.md): the shape of groundtruth/markers.json plus "reference_id" and a 6x6
"covariance" per marker::

    {"dictionary": "DICT_4X4_50", "reference_id": 0,
     "covariance_convention": "...",
     "markers": {"<id>": {"T_world_marker": 4x4, "length_m": 0.04, "covariance": 6x6}}}

World frame = the reference marker's frame (origin at its centre, z out of its plane, up).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import geometry
from ..errors import AcquisitionError
from ..fileio import atomic_write_json

__all__ = ["MarkerMap", "RegisteredView", "Registration", "COVARIANCE_CONVENTION"]

#: A map entry without a covariance (e.g. ground truth written as a map) is taken as exact to 0.1 mm /
#: 0.1 mrad (variance 1e-8) rather than refused.
UNKNOWN_COVARIANCE_VARIANCE = 1e-8
#: JSON round-trips of a 4x4 keep rigidity to ~1e-15; hand-edited maps get this much slack.
RIGIDITY_TOLERANCE = 1e-5
COVARIANCE_CONVENTION = ("gtsam Pose3 tangent: T_world_marker = T_hat Exp(xi), xi = (omega_x, omega_y, omega_z, "
                         "v_x, v_y, v_z) in the marker frame; units rad^2, rad*m, m^2")


@dataclass(frozen=True)
class MarkerMap:
    """Poses of the markers in the world (= reference marker) frame.

    Attributes:
        reference_id: id of the marker that defines the world frame (its T_world_marker is I).
        T_world_marker: id -> (4, 4) pose of the marker.
        covariance: id -> (6, 6) marginal covariance of T_world_marker (COVARIANCE_CONVENTION).
        lengths_m: id -> side length of the black square, metres.
        dictionary: the ArUco dictionary name.
    """

    reference_id: int
    T_world_marker: dict[int, np.ndarray]
    covariance: dict[int, np.ndarray]
    lengths_m: dict[int, float]
    dictionary: str

    @property
    def ids(self) -> list[int]:
        return sorted(self.T_world_marker)

    def to_dict(self) -> dict:
        return {
            "dictionary": self.dictionary,
            "reference_id": int(self.reference_id),
            "covariance_convention": COVARIANCE_CONVENTION,
            "markers": {
                str(i): {
                    "T_world_marker": np.asarray(self.T_world_marker[i]).tolist(),
                    "length_m": float(self.lengths_m[i]),
                    "covariance": np.asarray(self.covariance[i]).tolist(),
                }
                for i in self.ids
            },
        }

    def save(self, path: str | Path) -> Path:
        """Write map.json atomically."""
        return atomic_write_json(Path(path), self.to_dict())

    @classmethod
    def from_dict(cls, data: dict, *, source: str = "map.json") -> "MarkerMap":
        try:
            markers = data["markers"]
            reference_id = int(data["reference_id"])
            dictionary = str(data["dictionary"])
        except (KeyError, TypeError, ValueError):
            raise AcquisitionError(f"{source}: not a marker map (needs 'dictionary', 'reference_id' and 'markers'; "
                                   "make one with `velvet markers DATASET --out map.json`)") from None
        poses, covariances, lengths = {}, {}, {}
        for key, entry in markers.items():
            try:
                marker_id = int(key)
                T = np.asarray(entry["T_world_marker"], dtype=np.float64)
                length = float(entry["length_m"])
                cov = np.asarray(entry.get("covariance", np.eye(6) * UNKNOWN_COVARIANCE_VARIANCE), dtype=np.float64)
            except (KeyError, TypeError, ValueError) as error:
                raise AcquisitionError(f"{source}: marker {key!r} is malformed ({error})") from None
            if not geometry.is_transform(T, atol=RIGIDITY_TOLERANCE) or cov.shape != (6, 6) or not np.all(np.isfinite(cov)):
                raise AcquisitionError(f"{source}: marker {key} needs a rigid 4x4 T_world_marker and a finite 6x6 "
                                       "covariance")
            poses[marker_id], covariances[marker_id], lengths[marker_id] = T, cov, length
        if reference_id not in poses:
            raise AcquisitionError(f"{source}: reference_id {reference_id} is not among its markers {sorted(poses)}")
        return cls(reference_id, poses, covariances, lengths, dictionary)

    @classmethod
    def load(cls, path: str | Path) -> "MarkerMap":
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise AcquisitionError(f"{path}: marker map not found; build one with `velvet markers DATASET --out "
                                   f"{path}`") from None
        except json.JSONDecodeError as error:
            raise AcquisitionError(f"{path}: not valid JSON ({error})") from None
        return cls.from_dict(data, source=str(path))


@dataclass(frozen=True)
class RegisteredView:
    """One view with its pose in the world frame.

    Attributes:
        index: frame index in the dataset.
        T_world_camera: (4, 4) camera pose (OpenCV optical frame) in the world frame.
        marker_ids: ids of the map markers whose observations registered it.
        reprojection_rms_px: RMS reprojection error of those markers' corners (map poses), pixels.
        covariance: (6, 6) marginal covariance of T_world_camera (gtsam tangent convention), or None.
    """

    index: int
    T_world_camera: np.ndarray
    marker_ids: tuple[int, ...]
    reprojection_rms_px: float
    covariance: np.ndarray | None = None


@dataclass(frozen=True)
class Registration:
    """Result of building a map or registering views against one.

    Attributes:
        marker_map: the map (built, or the fixed one given).
        views: registered views, in frame order.
        unregistered: frame index -> reason it has no pose.
        report: JSON-able report (residuals per marker and view, dropped observations, ...).
        depth_correction: the recording's depth self-calibration (a
            velvet.acquisition.calibration.DepthCorrection: ``apply(depth_m)`` gives the corrected
            depth that the poses were computed with; fusion should integrate that), or None when
            not calibrated.
    """

    marker_map: MarkerMap
    views: list[RegisteredView]
    unregistered: dict[int, str]
    report: dict = field(default_factory=dict)
    depth_correction: object | None = None

    def corrected_dataset(self, dataset):
        """``dataset`` reading depth through the recording's depth correction (itself without one)."""
        from .calibration import corrected_dataset

        return corrected_dataset(dataset, self.depth_correction)

    def corrected_depth(self, depth_m: np.ndarray) -> np.ndarray:
        """``depth_m`` with the recording's depth correction applied (unchanged without one)."""
        if self.depth_correction is None or not self.depth_correction.applied:
            return depth_m
        return self.depth_correction.apply(depth_m)

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """((N,) frame indices, (N, 4, 4) T_world_camera) of the registered views."""
        if not self.views:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 4, 4))
        return (np.array([v.index for v in self.views]), np.stack([v.T_world_camera for v in self.views]))
