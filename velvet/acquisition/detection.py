"""ArUco marker detection (OpenCV 5 ``cv2.aruco.ArucoDetector``; the old functional API is gone).

Corners are in pixels, OpenCV convention (centre of the top-left pixel at (0, 0)), in ArUco order:
top-left, top-right, bottom-right, bottom-left of the marker as printed. The dictionary is always
explicit (a predefined OpenCV name or a custom dictionary file); corners are refined to sub-pixel
accuracy by default.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..errors import AcquisitionError
from .config import CORNER_REFINEMENT_METHODS, AcquisitionConfig

log = logging.getLogger(__name__)

__all__ = ["MarkerDetection", "FrameDetections", "load_dictionary", "make_detector", "detect_markers"]


@dataclass(frozen=True)
class MarkerDetection:
    """One detected marker in one image.

    Attributes:
        marker_id: the decoded id.
        corners_px: (4, 2) float64 pixel corners in ArUco order (TL, TR, BR, BL), distorted image.
        edge_corners_px: (4, 2) the same corners from lines fitted to the square's edges (unbiased
            by blur: velvet.acquisition.edges), or None when not computed or not found.
    """

    marker_id: int
    corners_px: np.ndarray
    edge_corners_px: np.ndarray | None = None


@dataclass(frozen=True)
class FrameDetections:
    """Every usable detection of one frame and what was set aside.

    Attributes:
        index: frame index in the dataset.
        detections: detections kept (unique ids), sorted by id.
        duplicate_ids: ids decoded more than once in this image; all their detections are dropped
            (which one is the real marker cannot be told).
        unknown_size_ids: ids whose side length is neither listed nor defaulted in markers.json
            (dropped: without a size there is no metric pose).
    """

    index: int
    detections: tuple[MarkerDetection, ...]
    duplicate_ids: tuple[int, ...] = field(default=())
    unknown_size_ids: tuple[int, ...] = field(default=())


def load_dictionary(name_or_path: str | Path) -> cv2.aruco.Dictionary:
    """An ArUco dictionary from an OpenCV name ("DICT_4X4_50") or a custom dictionary YAML file.

    Raises AcquisitionError naming the value when it is neither.
    """
    name = str(name_or_path)
    if name.startswith("DICT_"):
        if not hasattr(cv2.aruco, name):
            raise AcquisitionError(f"unknown ArUco dictionary {name!r}; use an OpenCV name such as DICT_4X4_50")
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
    path = Path(name)
    if not path.is_file():
        raise AcquisitionError(f"ArUco dictionary {name!r} is neither an OpenCV name (DICT_...) nor a file")
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    dictionary = cv2.aruco.Dictionary()
    ok = storage.isOpened() and dictionary.readDictionary(storage.root())
    storage.release()
    if not ok:
        raise AcquisitionError(f"{path}: not an OpenCV ArUco dictionary file (needs nmarkers, markersize, marker_<i>)")
    return dictionary


def make_detector(dictionary: cv2.aruco.Dictionary, *, config: AcquisitionConfig = AcquisitionConfig(),
                  parameters: cv2.aruco.DetectorParameters | None = None) -> cv2.aruco.ArucoDetector:
    """An ArucoDetector for ``dictionary`` with the config's corner refinement.

    ``parameters`` (e.g. read from a detector_params.yml) replaces the defaults; the refinement
    method and its windows still come from ``config``.
    """
    params = parameters if parameters is not None else cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = int(getattr(cv2.aruco, CORNER_REFINEMENT_METHODS[config.corner_refinement]))
    params.cornerRefinementWinSize = int(config.corner_refinement_win_size)
    params.relativeCornerRefinmentWinSize = float(config.corner_refinement_relative_win_size)  # OpenCV's spelling
    params.cornerRefinementMinAccuracy = float(config.corner_refinement_min_accuracy)
    params.minMarkerDistanceRate = float(config.min_marker_distance_rate)
    return cv2.aruco.ArucoDetector(dictionary, params)


def detect_markers(image: np.ndarray, detector: cv2.aruco.ArucoDetector, *,
                   edge_corners: bool = False) -> list[MarkerDetection]:
    """Detect markers in an (H, W, 3) uint8 RGB or (H, W) grey image.

    Returns every decoded marker (ids may repeat; see :func:`split_detections`), in detector order.
    ``edge_corners``: also locate the corners from the square's edges (MarkerDetection.edge_corners_px).
    """
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise AcquisitionError(f"marker detection needs an 8-bit image, got {image.dtype}")
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    corners, ids, _rejected = detector.detectMarkers(grey)
    if ids is None or len(ids) == 0:
        return []
    out = [MarkerDetection(int(i), np.asarray(c, dtype=np.float64).reshape(4, 2))
           for i, c in zip(np.asarray(ids).reshape(-1), corners)]
    if edge_corners:
        from .edges import edge_fitted_corners

        modules = int(detector.getDictionary().markerSize) + 2  # the data bits and the black border
        out = [MarkerDetection(d.marker_id, d.corners_px, edge_fitted_corners(grey, d.corners_px, modules=modules))
               for d in out]
    return out


def split_detections(index: int, detections: list[MarkerDetection], length_of) -> FrameDetections:
    """Keep detections with a unique id and a known size; record duplicates and unknown sizes.

    ``length_of(marker_id) -> float | None`` gives the side length in metres (MarkerSpec.length_of).
    """
    counts: dict[int, int] = {}
    for d in detections:
        counts[d.marker_id] = counts.get(d.marker_id, 0) + 1
    duplicates = sorted(i for i, n in counts.items() if n > 1)
    unknown = sorted({d.marker_id for d in detections if counts[d.marker_id] == 1 and length_of(d.marker_id) is None})
    kept = sorted((d for d in detections if counts[d.marker_id] == 1 and d.marker_id not in unknown),
                  key=lambda d: d.marker_id)
    if duplicates:
        log.warning("frame %d: marker id(s) %s decoded more than once; those detections are dropped", index, duplicates)
    return FrameDetections(index, tuple(kept), tuple(duplicates), tuple(unknown))
