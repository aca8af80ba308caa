"""The naive marker-map baseline, for side-by-side evaluation only.

What ObjectDatasetTools and fiducial_slam-style pipelines do: take the first IPPE solution of each
marker (best reprojection error, no depth, no flip check), chain poses breadth-first from the
reference marker, then average transforms (translations by mean, rotations by the chordal /
quaternion mean) - each camera over the markers it sees, each marker over the cameras that see it -
for a few sweeps. No covariances, no robust weighting, no outlier test.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from .. import geometry
from .observation import MarkerObservation

__all__ = ["naive_marker_map", "naive_register", "average_transforms"]

#: Averaging sweeps (cameras from markers, markers from cameras); the result changes little after 3.
NAIVE_SWEEPS = 5


def average_transforms(transforms: Sequence[np.ndarray]) -> np.ndarray:
    """Mean translation and mean rotation (scipy's chordal L2 mean) of (4, 4) transforms."""
    stack = np.stack(transforms)
    out = np.eye(4)
    out[:3, :3] = Rotation.from_matrix(stack[:, :3, :3]).mean().as_matrix()
    out[:3, 3] = stack[:, :3, 3].mean(axis=0)
    return out


def _first_solution(obs: MarkerObservation) -> np.ndarray:
    return obs.candidates[0]


def naive_marker_map(observations: Sequence[MarkerObservation], reference_id: int
                     ) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    """(T_world_marker by id, T_world_camera by view) by chaining and averaging first IPPE solutions."""
    by_view, by_marker = defaultdict(list), defaultdict(list)
    for o in observations:
        by_view[o.view].append(o)
        by_marker[o.marker_id].append(o)
    markers = {reference_id: np.eye(4)}
    views: dict[int, np.ndarray] = {}
    changed = True
    while changed:  # breadth-first chaining, first estimate wins
        changed = False
        for v in sorted(by_view):
            if v not in views:
                known = [o for o in by_view[v] if o.marker_id in markers]
                if known:
                    views[v] = markers[known[0].marker_id] @ geometry.invert(_first_solution(known[0]))
                    changed = True
            if v in views:
                for o in by_view[v]:
                    if o.marker_id not in markers:
                        markers[o.marker_id] = views[v] @ _first_solution(o)
                        changed = True
    for _ in range(NAIVE_SWEEPS):
        for v in views:
            views[v] = average_transforms([markers[o.marker_id] @ geometry.invert(_first_solution(o))
                                           for o in by_view[v] if o.marker_id in markers])
        for m in markers:
            if m != reference_id:
                markers[m] = average_transforms([views[o.view] @ _first_solution(o) for o in by_marker[m]
                                                 if o.view in views])
    return markers, views


def naive_register(observations: Sequence[MarkerObservation], T_world_marker: dict[int, np.ndarray]
                   ) -> dict[int, np.ndarray]:
    """T_world_camera by view against a fixed map: the average over the view's map markers."""
    by_view = defaultdict(list)
    for o in observations:
        if o.marker_id in T_world_marker:
            by_view[o.view].append(T_world_marker[o.marker_id] @ geometry.invert(_first_solution(o)))
    return {v: average_transforms(guesses) for v, guesses in by_view.items()}
