"""Typed results of recognition."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Evidence", "Detection", "RecognitionResult"]


@dataclass(frozen=True)
class Evidence:
    """Why a detection was accepted.

    Attributes:
        feature_inliers: scene features whose matched node lies within the inlier distance at the pose.
        clique_size: matches of the pairwise-consistent clique the hypothesis came from.
        depth_inlier_fraction: compared cells where measured and model depth agree / agreeing + free-space cells.
        free_space_fraction: cells where the measurement lies behind the model (the model would hide what the
            camera saw) / cells with a measurement under the model.
        visible_fraction: agreeing cells / cells the model projects to.
        occluded_fraction: cells where something lies in front of the model / projected cells.
        visible_cells: agreeing cells (on the verification grid).
        color_agreement: agreeing cells whose chromaticity matches the model's / agreeing cells (None: the
            mesh has no colours).
        icp_fitness: fraction of cropped scene points with an ICP correspondence (None: no ICP).
        icp_rmse_m: ICP inlier RMSE, metres (None: no ICP).
        boundary_support: shape (PPF) detections: the fraction of the silhouette's outer ring where the measured
            surface does not continue the model's (:func:`velvet.recognition.ppf.boundary_support`); None otherwise.
        normal_agreement: shape (PPF) detections: agreeing cells whose measured normal is within the tolerance of
            the model's (:func:`velvet.recognition.ppf.normal_agreement`); None otherwise.
        support_gap_m: shape (PPF) detections: distance of the object's lowest point from the nearest removed support
            plane (:func:`velvet.recognition.ppf.support_gap`), metres; None otherwise or without planes.
    """

    feature_inliers: int
    clique_size: int
    depth_inlier_fraction: float
    free_space_fraction: float
    visible_fraction: float
    occluded_fraction: float
    visible_cells: int
    color_agreement: float | None
    icp_fitness: float | None
    icp_rmse_m: float | None
    boundary_support: float | None = None
    normal_agreement: float | None = None
    support_gap_m: float | None = None


@dataclass(frozen=True, eq=False)
class Detection:
    """One recognised object instance.

    Attributes:
        name: database object name.
        score: confidence in [0, 1] (depth agreement x free space x feature support x colour).
        T_camera_object: (4, 4) float64 the object frame in the camera frame, metres.
        evidence: the verification figures.
        mask: (h, w) bool cells of the verification grid where the model is seen (agreeing depth).
    """

    name: str
    score: float
    T_camera_object: np.ndarray
    evidence: Evidence
    mask: np.ndarray | None = None

    def to_dict(self) -> dict:
        from dataclasses import asdict

        return {"name": self.name, "score": self.score, "T_camera_object": self.T_camera_object.tolist(),
                "evidence": asdict(self.evidence)}


@dataclass(frozen=True, eq=False)
class RecognitionResult:
    """Recognition on one frame.

    Attributes:
        detections: accepted detections, best score first (empty when nothing was found: not an error).
        timings_s: wall seconds per stage: segmentation, features, matching, hypotheses, refinement, verification,
            total; and total_cpu, the process CPU seconds (all threads) of the whole call.
        counts: sizes of the intermediate results (patches, features, matches, groups, hypotheses, verified).
        frame_index: index of the frame in its sequence.
    """

    detections: tuple[Detection, ...]
    timings_s: dict = field(default_factory=dict)
    counts: dict = field(default_factory=dict)
    frame_index: int = 0

    def to_dict(self) -> dict:
        return {"frame_index": self.frame_index, "detections": [d.to_dict() for d in self.detections],
                "timings_s": self.timings_s, "counts": self.counts}
