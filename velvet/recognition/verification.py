"""Refinement (point-to-plane ICP on the depth) and verification by back-projecting the model with the
project's rasteriser; non-maximum suppression across hypotheses and objects."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import geometry
from ..camera import PinholeCamera
from .config import DepthNoiseConfig, RefinementConfig, VerificationConfig
from .library import ObjectModel

__all__ = ["grid_camera", "refine_pose", "Verification", "verify_pose", "suppress_duplicates"]

#: Feature support saturates around this many pose-consistent matches (score factor 1 - exp(-n / this)).
_FEATURE_SUPPORT_SCALE = 6.0
#: Weight of colour agreement in the score (score x (1 - w + w * agreement)): half, since a scan's vertex colours are
#: blurred and lit differently from the scene: right poses on synth clutter frames agree on 30-90 % of their cells.
_COLOR_WEIGHT = 0.5
#: Detections of one object whose poses agree up to a symmetry within these are the same instance (m, rad).
_SYMMETRIC_SAME_M = 0.03
_SYMMETRIC_SAME_RAD = np.radians(20.0)


def grid_camera(camera: PinholeCamera, step: int) -> PinholeCamera:
    """The camera of every ``step``-th pixel (cell (r, c) = pixel (r * step, c * step) exactly)."""
    return PinholeCamera(-(-camera.width // step), -(-camera.height // step), camera.fx / step, camera.fy / step,
                         camera.cx / step, camera.cy / step)


def refine_pose(model: ObjectModel, T_camera_object: np.ndarray, scene_points_camera: np.ndarray, *,
                config: RefinementConfig) -> tuple[np.ndarray, float | None, float | None]:
    """Point-to-plane ICP (open3d) of scene points on the model's visible surface (``scene_points_camera``,
    (N, 3), chosen by the caller from the back-projection) to the model's surface samples.

    Returns (refined T_camera_object, fitness, inlier RMSE in m); the input pose when ICP is off or
    has too few points.
    """
    if not config.enabled or len(scene_points_camera) < config.min_points:
        return T_camera_object, None, None
    try:
        import open3d as o3d
    except ImportError as error:  # pragma: no cover - open3d is a dependency
        raise ImportError("ICP refinement needs open3d: pip install open3d") from error
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(scene_points_camera)))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model.surface_points))
    target.normals = o3d.utility.Vector3dVector(model.surface_normals)
    T_object_camera = geometry.invert(T_camera_object)
    estimation = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    criteria = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=config.iterations)
    result = None
    for distance in config.max_correspondence_m:
        result = o3d.pipelines.registration.registration_icp(source, target, distance, T_object_camera, estimation,
                                                             criteria)
        if result.fitness > 0:
            T_object_camera = np.asarray(result.transformation)
    return geometry.invert(T_object_camera), float(result.fitness), float(result.inlier_rmse)


@dataclass(frozen=True, eq=False)
class Verification:
    """Back-projection figures of one pose (cells of the verification grid).

    Attributes:
        projected: cells the model covers; measured: of those, cells with a depth measurement.
        agree, free, occluded: cells where the measurement agrees / lies behind the model / in front of it.
        color_agreement: agreeing cells with matching chromaticity / agreeing cells, or None.
        mask: (h, w) bool agreeing cells.
        near: (h, w) bool cells whose measurement lies within ``near_m`` of the model's surface (ICP input).
    """

    projected: int
    measured: int
    agree: int
    free: int
    occluded: int
    color_agreement: float | None
    mask: np.ndarray
    near: np.ndarray

    @property
    def inlier_fraction(self) -> float:
        return self.agree / max(self.agree + self.free, 1)

    @property
    def free_fraction(self) -> float:
        return self.free / max(self.measured, 1)

    @property
    def visible_fraction(self) -> float:
        return self.agree / max(self.projected, 1)

    @property
    def occluded_fraction(self) -> float:
        return self.occluded / max(self.projected, 1)


def _chromaticity(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb, dtype=np.float64)
    return rgb[..., :2] / np.maximum(rgb.sum(axis=-1, keepdims=True), 1.0)


def verify_pose(model: ObjectModel, T_camera_object: np.ndarray, grid_points_camera: np.ndarray,
                grid_color: np.ndarray, camera_grid: PinholeCamera, *, config: VerificationConfig,
                noise: DepthNoiseConfig, near_m: float = 0.0) -> Verification:
    """Render the model at the pose on the verification grid and compare with the measured depth and colour.

    ``grid_points_camera`` (h, w, 3) with NaN for missing depth and ``grid_color`` (h, w, 3) uint8 are the
    frame on the grid of ``camera_grid``.
    """
    from ..render import mesh_depth

    model_depth, face = mesh_depth(model.render_mesh, camera_grid, T_camera_object)
    z = grid_points_camera[..., 2]
    projected = model_depth > 0
    measured = projected & np.isfinite(z)
    tolerance = config.depth_tolerance_m + 2.0 * noise.axial_sigma_m(np.where(projected, model_depth, 1.0))
    with np.errstate(invalid="ignore"):
        difference = z - model_depth
        agree = measured & (np.abs(difference) < tolerance)
        free = measured & (difference >= tolerance)
        occluded = measured & (difference <= -tolerance)
        near = measured & (np.abs(difference) < near_m)
    color_agreement = None
    if model.face_colors is not None and agree.any():
        model_rgb = model.face_colors[face[agree]]
        distance = np.linalg.norm(_chromaticity(grid_color[agree]) - _chromaticity(model_rgb), axis=1)
        color_agreement = float(np.mean(distance < config.color_tolerance))
    return Verification(int(projected.sum()), int(measured.sum()), int(agree.sum()), int(free.sum()),
                        int(occluded.sum()), color_agreement, agree, near)


def score_of(verification: Verification, feature_inliers: int, *, use_color: bool = True) -> float:
    """Confidence in [0, 1]: depth agreement x (1 - free space) x feature support x colour (if known and
    ``use_color``)."""
    support = 1.0 - np.exp(-feature_inliers / _FEATURE_SUPPORT_SCALE)
    color = 1.0 if verification.color_agreement is None or not use_color else \
        1.0 - _COLOR_WEIGHT + _COLOR_WEIGHT * verification.color_agreement
    return float(verification.inlier_fraction * (1.0 - verification.free_fraction) * support * color)


def accepted(verification: Verification, feature_inliers: int, score: float, config: VerificationConfig) -> bool:
    return (verification.agree >= config.min_visible_cells
            and verification.inlier_fraction >= config.min_inlier_fraction
            and verification.free_fraction <= config.max_free_space_fraction
            and verification.visible_fraction >= config.min_visible_fraction
            and feature_inliers >= config.min_feature_inliers
            and score >= config.min_score)


def _symmetric_same(model: ObjectModel, A: np.ndarray, B: np.ndarray) -> bool:
    for S in model.symmetries:
        C = B @ S
        if np.linalg.norm(A[:3, 3] - C[:3, 3]) < _SYMMETRIC_SAME_M and \
                geometry.rotation_angle(A[:3, :3].T @ C[:3, :3]) < _SYMMETRIC_SAME_RAD:
            return True
    return False


def suppress_duplicates(candidates: list, models: tuple, *, iou: float, of_smaller: float | None = None) -> list:
    """Non-maximum suppression: candidates (score, obj index, T_camera_object, mask, ...) sorted by score;
    a candidate goes when its silhouette overlaps a kept one by more than ``iou`` (any object) or it is the
    same instance of the same object up to a symmetry; with ``of_smaller``, two shape-only candidates (a true
    sixth element) also compete when their overlap covers more than this fraction of the smaller silhouette (a
    small box inside a larger one's silhouette is another reading of the same surface)."""
    kept = []
    for candidate in sorted(candidates, key=lambda c: c[0], reverse=True):
        score, obj, T, mask = candidate[:4]
        clash = False
        for other in kept:
            both = np.logical_and(mask, other[3]).sum()
            overlap = both / max(np.logical_or(mask, other[3]).sum(), 1)
            inside = (of_smaller is not None and len(candidate) > 5 and len(other) > 5 and candidate[5] and other[5]
                      and both > of_smaller * max(min(mask.sum(), other[3].sum()), 1))
            if overlap > iou or inside or (obj == other[1] and _symmetric_same(models[obj], T, other[2])):
                clash = True
                break
        if not clash:
            kept.append(candidate)
    return kept
