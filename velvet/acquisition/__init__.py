"""Model acquisition front end: ArUco detection, flip-aware depth-checked marker poses, the gtsam
marker graph (map + views), and view registration against a fixed map.

Public API (CONTRACTS.md)::

    from velvet.acquisition import (MarkerMap, RegisteredView, Registration, AcquisitionConfig,
                                    build_marker_map, register_views)
"""

from .config import AcquisitionConfig
from .detection import FrameDetections, MarkerDetection, detect_markers, load_dictionary, make_detector
from .graph import register_with_map, solve_marker_graph
from .markermap import MarkerMap, RegisteredView, Registration
from .observation import MarkerObservation, RejectedObservation, observe_marker
from .pipeline import ObservationSet, build_marker_map, collect_observations, register_views

__all__ = [
    "AcquisitionConfig",
    "MarkerMap",
    "RegisteredView",
    "Registration",
    "build_marker_map",
    "register_views",
    "MarkerDetection",
    "FrameDetections",
    "MarkerObservation",
    "RejectedObservation",
    "ObservationSet",
    "detect_markers",
    "load_dictionary",
    "make_detector",
    "observe_marker",
    "collect_observations",
    "solve_marker_graph",
    "register_with_map",
]
