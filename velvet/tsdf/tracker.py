"""SDF tracker (Canelhas, Stoyanov, Lilienthal 2013): refine a view's pose against the fused model.

Minimises sum_i rho(SDF(T p_i)) over the view's back-projected pixels p_i (camera frame) by Gauss-Newton
on a 6-D twist (omega first, as velvet.geometry.exp_se3), with Huber weights rho and coarse-to-fine pixel
strides. The twist perturbs the pose about a pivot c (the centroid of the view's points in the model,
which decouples rotation from translation):

    T <- T_pivot exp(xi) T_pivot^-1 T,     J_i = [ (x_i - c) x g_i , g_i ],   g_i = grad SDF(x_i)

Only points whose trilinear cell is observed and whose SDF lies inside the non-truncated band count.
A refinement is kept only when it lowers the robust cost at full resolution (and keeps most points);
a correction above the flag thresholds is flagged, one above the reject thresholds is not applied.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .. import geometry
from ..camera import PinholeCamera
from .config import TrackerConfig
from .volume import TSDFVolume, sample_sdf

log = logging.getLogger(__name__)

__all__ = ["TrackingResult", "refine_pose"]

#: Points with |SDF| within this fraction of the truncation count as "inside the band": at the truncation
#: the field is clamped and its gradient says nothing about the surface.
_BAND_FRACTION = 0.9
#: The refined pose must keep this fraction of the initially valid points, so that a pose that slid off
#: the model (fewer, luckier points) cannot win on the mean cost.
_MIN_KEPT_POINTS = 0.8


@dataclass(frozen=True)
class TrackingResult:
    """Outcome of refining one view.

    Attributes:
        T_world_camera: (4, 4) the pose to use (refined when accepted, else the initial one).
        T_world_camera_initial: (4, 4) the pose given.
        translation_m: camera-centre shift of the refinement (even when not accepted).
        rotation_rad: rotation angle of the refinement.
        cost_before, cost_after: mean Huber cost (m^2) at full resolution before / after.
        points_before, points_after: valid points at full resolution.
        iterations: Gauss-Newton iterations run over all strides.
        accepted: the refinement was applied.
        flagged: the correction is large (above the flag thresholds).
        reason: why a refinement was not applied ("" when accepted).
    """

    T_world_camera: np.ndarray
    T_world_camera_initial: np.ndarray
    translation_m: float
    rotation_rad: float
    cost_before: float
    cost_after: float
    points_before: int
    points_after: int
    iterations: int
    accepted: bool
    flagged: bool
    reason: str

    def to_dict(self) -> dict:
        return {"translation_mm": 1000 * self.translation_m, "rotation_deg": float(np.rad2deg(self.rotation_rad)),
                "cost_before": self.cost_before, "cost_after": self.cost_after,
                "points_before": self.points_before, "points_after": self.points_after,
                "iterations": self.iterations, "accepted": self.accepted, "flagged": self.flagged,
                "reason": self.reason}


def _huber(r: np.ndarray, delta: float) -> tuple[np.ndarray, np.ndarray]:
    """(cost, IRLS weight) per residual."""
    a = np.abs(r)
    small = a <= delta
    cost = np.where(small, 0.5 * r * r, delta * (a - 0.5 * delta))
    weight = np.where(small, 1.0, delta / np.maximum(a, 1e-30))
    return cost, weight


def _residuals(volume: TSDFVolume, points_camera: np.ndarray, T_world_camera: np.ndarray, config: TrackerConfig):
    points_world = geometry.transform_points(T_world_camera, points_camera)
    values, grads, valid = sample_sdf(volume, points_world, min_weight=config.min_weight)
    band = (values < _BAND_FRACTION * volume.truncation_m) & (values > -_BAND_FRACTION * volume.truncation_neg_m)
    valid &= band
    return points_world[valid], values[valid], grads[valid]


def _cost(volume, points_camera, T, config) -> tuple[float, int]:
    _, r, _ = _residuals(volume, points_camera, T, config)
    if len(r) == 0:
        return float("inf"), 0
    return float(_huber(r, config.huber_delta_m)[0].mean()), len(r)


def refine_pose(volume: TSDFVolume, depth_m: np.ndarray, camera: PinholeCamera, T_world_camera: np.ndarray, *,
                config: TrackerConfig = TrackerConfig(), depth_range_m: tuple[float, float] = (0.1, 3.0)
                ) -> TrackingResult:
    """Refine ``T_world_camera`` (4, 4) of a depth image (H, W) metres against ``volume`` (frame-to-model)."""
    T0 = np.asarray(T_world_camera, dtype=np.float64)
    depth = np.asarray(depth_m, dtype=np.float32)
    depth = np.where((depth >= depth_range_m[0]) & (depth <= depth_range_m[1]), depth, 0.0)
    full_points = camera.backproject_depth(depth)[0]
    cost0, n0 = _cost(volume, full_points, T0, config)

    def result(T, accepted, reason, cost1=float("nan"), n1=0, iterations=0):
        return TrackingResult(
            T_world_camera=T if accepted else T0, T_world_camera_initial=T0,
            translation_m=geometry.translation_distance(T, T0), rotation_rad=geometry.rotation_distance(T, T0),
            cost_before=cost0, cost_after=cost1, points_before=n0, points_after=n1, iterations=iterations,
            accepted=accepted,
            flagged=bool(geometry.translation_distance(T, T0) > config.flag_translation_m
                         or geometry.rotation_distance(T, T0) > config.flag_rotation_rad),
            reason=reason)

    if n0 < config.min_points:
        return result(T0, False, f"only {n0} points of the view meet the model (need {config.min_points})",
                      cost0, n0)
    T = T0.copy()
    iterations = 0
    for stride, max_iter in zip(config.pixel_steps, config.max_iterations):
        points = camera.backproject_depth(depth, stride=stride)[0]
        for _ in range(max_iter):
            x, r, g = _residuals(volume, points, T, config)
            if len(r) < config.min_points:
                break
            iterations += 1
            pivot = x.mean(axis=0)
            J = np.concatenate([np.cross(x - pivot, g), g], axis=1)
            _, w = _huber(r, config.huber_delta_m)
            Jw = J * w[:, None]
            H = Jw.T @ J / len(r)
            b = Jw.T @ r / len(r)
            H[np.diag_indices(6)] *= 1.0 + config.damping  # Marquardt: scale-free in rotation vs translation
            try:
                xi = -np.linalg.solve(H, b)
            except np.linalg.LinAlgError:
                break
            T_pivot = geometry.make_transform(translation=pivot)
            T = T_pivot @ geometry.exp_se3(xi) @ geometry.invert(T_pivot) @ T
            if np.linalg.norm(xi) < config.min_step:
                break
    cost1, n1 = _cost(volume, full_points, T, config)
    translation = geometry.translation_distance(T, T0)
    rotation = geometry.rotation_distance(T, T0)
    if not (cost1 < cost0 and n1 >= _MIN_KEPT_POINTS * n0):
        return result(T, False, f"refinement did not lower the residual (cost {cost0:.3g} -> {cost1:.3g}, "
                                f"points {n0} -> {n1})", cost1, n1, iterations)
    if translation > config.reject_translation_m or rotation > config.reject_rotation_rad:
        return result(T, False, f"correction of {1000 * translation:.1f} mm / {np.rad2deg(rotation):.2f} deg exceeds "
                                "the reject thresholds", cost1, n1, iterations)
    return result(T, True, "", cost1, n1, iterations)
