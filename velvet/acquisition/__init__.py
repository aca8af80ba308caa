"""Model acquisition front end: ArUco detection, flip-aware depth-checked marker poses, the gtsam
marker graph (map + views), and view registration against a fixed map.

Public API (CONTRACTS.md)::

    from velvet.acquisition import (MarkerMap, RegisteredView, Registration, AcquisitionConfig,
                                    build_marker_map, register_views)

Depth self-calibration (velvet.acquisition.calibration): ``Registration.depth_correction`` is a
``DepthCorrection(scale, offset_m, ...)`` with ``apply(depth_m)``; ``Registration.corrected_dataset``
wraps a dataset so that fusion reads the corrected depth.

The graph functions (and gtsam with them) load on first use, so that ``velvet markers`` can start
reading images before gtsam and numba are imported.
"""

from .config import AcquisitionConfig
from .detection import FrameDetections, MarkerDetection, detect_markers, load_dictionary, make_detector
from .markermap import MarkerMap, RegisteredView, Registration
from .observation import MarkerObservation, RejectedObservation, observe_marker
from .calibration import DepthCorrection, DepthNoiseEstimate
from .pipeline import (CalibratedObservations, ObservationSet, build_marker_map, calibrated_observations,
                       collect_observations, register_views)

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
    "calibrated_observations",
    "CalibratedObservations",
    "DepthCorrection",
    "DepthNoiseEstimate",
    "solve_marker_graph",
    "register_with_map",
]


_LAZY = {"register_with_map": "graph", "solve_marker_graph": "graph"}


def __getattr__(name):
    if name in _LAZY:
        from importlib import import_module

        return getattr(import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
