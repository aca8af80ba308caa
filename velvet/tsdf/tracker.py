"""SDF tracker (Canelhas, Stoyanov, Lilienthal 2013): refine a view's pose against the fused model.

Minimises sum_i rho(SDF(T p_i)) over the view's back-projected pixels p_i (camera frame) by Gauss-Newton
on a 6-D twist (omega first, as velvet.geometry.exp_se3), with Huber weights rho and coarse-to-fine pixel
strides. The twist perturbs the pose about a pivot c (the centroid of the view's points in the model,
which decouples rotation from translation):

    T <- T_pivot exp(xi) T_pivot^-1 T,     J_i = [ (x_i - c) x g_i , g_i ],   g_i = grad SDF(x_i)

Only points whose trilinear cell is observed and whose SDF lies inside the non-truncated band count.
A Gaussian prior at the initial (marker) pose, with the marker registration's uncertainty, keeps the
directions that the geometry leaves unconstrained (rotation of a keg about its axis) where the markers put
them. A refinement is kept only when it lowers the robust cost at full resolution clearly (by
TrackerConfig.min_improvement: a small drop is the noise being fitted) and keeps most points;
a correction above the flag thresholds is flagged, one above the reject thresholds is not applied.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .. import geometry
from ..camera import PinholeCamera
from .config import TrackerConfig
from . import _kernels
from .volume import TSDFVolume

log = logging.getLogger(__name__)

__all__ = ["TrackingResult", "refine_pose"]

#: Points with |SDF| within this fraction of the truncation count as "inside the band": at the truncation
#: the field is clamped and its gradient says nothing about the surface.
_BAND_FRACTION = 0.9


def _huber(residual: float, delta: float) -> float:
    """The kernels' Huber cost of one residual (m^2)."""
    a = abs(residual)
    return 0.5 * a * a if a <= delta else delta * (a - 0.5 * delta)


@dataclass(frozen=True)
class TrackingResult:
    """Outcome of refining one view.

    Attributes:
        T_world_camera: (4, 4) the pose to use (refined when accepted, else the initial one).
        T_world_camera_initial: (4, 4) the pose given.
        translation_m: how far the refinement moves the model points the view sees (the displacement of their
            centroid, the pivot), metres, even when not accepted; the camera centre moves more when the
            correction turns about the object (``camera_shift_m``).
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
    camera_shift_m: float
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
                "camera_shift_mm": 1000 * self.camera_shift_m,
                "cost_before": self.cost_before, "cost_after": self.cost_after,
                "points_before": self.points_before, "points_after": self.points_after,
                "iterations": self.iterations, "accepted": self.accepted, "flagged": self.flagged,
                "reason": self.reason}


#: Points are pre-selected by the initial pose: only those within this margin (m) of the volume's box can
#: reach it during refinement (corrections beyond the reject threshold are refused anyway).
_BOX_MARGIN_M = 0.03


def _select_points(volume: TSDFVolume, depth: np.ndarray, camera: PinholeCamera, T_volume_camera: np.ndarray,
                   stride: int, parity: int | None = None) -> np.ndarray:
    """(N, 3) camera-frame points of the pixels (every ``stride``-th) that can reach the volume's box.

    ``parity`` 0 / 1 keeps only pixels with (u + v) even / odd: the two halves of a checkerboard, one to
    fit the pose on, one held out to judge it (strides 2 and 4 only ever pick even pixels).

    The box, widened by _BOX_MARGIN_M, is projected into the image: only the pixels of its bounding
    rectangle with depths within its depth range are lifted (cheap: no transform of the whole image).
    """
    lo, hi = volume.bounds_volume
    lo, hi = lo - _BOX_MARGIN_M, hi + _BOX_MARGIN_M
    corners = np.array([[hi[0] if c & 1 else lo[0], hi[1] if c & 2 else lo[1], hi[2] if c & 4 else lo[2]]
                        for c in range(8)])
    corners_camera = geometry.transform_points(geometry.invert(T_volume_camera), corners)
    z = corners_camera[:, 2]
    if np.all(z <= 0):
        return np.zeros((0, 3))
    if np.any(z <= 0):
        u0, v0, u1, v1 = 0, 0, camera.width - 1, camera.height - 1
    else:
        uv, _ = camera.project(corners_camera)
        u0, v0 = np.maximum(np.floor(uv.min(axis=0)).astype(int), 0)
        u1 = min(int(np.ceil(uv[:, 0].max())), camera.width - 1)
        v1 = min(int(np.ceil(uv[:, 1].max())), camera.height - 1)
    if u0 > u1 or v0 > v1:
        return np.zeros((0, 3))
    # align the crop to the stride grid of the whole image
    u0 -= u0 % stride
    v0 -= v0 % stride
    crop = depth[v0:v1 + 1:stride, u0:u1 + 1:stride]
    vs, us = np.nonzero((crop >= max(z.min(), 1e-6)) & (crop <= z.max()))
    d = crop[vs, us].astype(np.float64)
    u = u0 + us * stride
    v = v0 + vs * stride
    if parity is not None:
        keep = (u + v) % 2 == parity
        d, u, v = d[keep], u[keep], v[keep]
    return np.ascontiguousarray(np.stack([(u - camera.cx) / camera.fx * d, (v - camera.cy) / camera.fy * d, d], axis=1))


def _terms(volume, points, T_volume_camera, config, pivot):
    return _kernels.gauss_newton_terms(
        volume.sdf, volume.weight, points, np.ascontiguousarray(T_volume_camera[:3, :3]),
        np.ascontiguousarray(T_volume_camera[:3, 3]), volume.origin_volume, volume.voxel_size_m, config.min_weight,
        _BAND_FRACTION * volume.truncation_m, _BAND_FRACTION * volume.truncation_neg_m, config.huber_delta_m,
        np.asarray(pivot, dtype=np.float64))


def _cost(volume, points, T_volume_camera, config) -> tuple[float, int]:
    _, _, cost, n, _ = _terms(volume, points, T_volume_camera, config, np.zeros(3))
    return (cost / n if n else float("inf")), int(n)


def _unchanged(T0, cost, n, reason) -> TrackingResult:
    return TrackingResult(T_world_camera=T0, T_world_camera_initial=T0, translation_m=0.0, rotation_rad=0.0,
                          camera_shift_m=0.0, cost_before=cost, cost_after=cost, points_before=n, points_after=n,
                          iterations=0, accepted=False, flagged=False, reason=reason)


def refine_pose(volume: TSDFVolume, depth_m: np.ndarray, camera: PinholeCamera, T_world_camera: np.ndarray, *,
                config: TrackerConfig = TrackerConfig(), depth_range_m: tuple[float, float] = (0.1, 3.0),
                min_z_volume_m: float | None = None) -> TrackingResult:
    """Refine ``T_world_camera`` (4, 4) of a depth image (H, W) metres against ``volume`` (frame-to-model).

    ``min_z_volume_m``: pixels whose point lies lower than this in the volume frame at the initial pose
    are not used (a scan's support plane: with a wrong pose the table rises into the volume, and its
    points are outliers of the object model)."""
    T0 = np.asarray(T_world_camera, dtype=np.float64)
    T_world_volume = volume.T_world_volume
    T_volume_world = geometry.invert(T_world_volume)
    depth = np.asarray(depth_m, dtype=np.float32)
    depth = np.where((depth >= depth_range_m[0]) & (depth <= depth_range_m[1]), depth, 0.0)
    Tv0 = T_volume_world @ T0

    def select(stride, parity=None):
        points = _select_points(volume, depth, camera, Tv0, stride, parity)
        if min_z_volume_m is not None and len(points):
            points = np.ascontiguousarray(points[points @ Tv0[2, :3] + Tv0[2, 3] >= min_z_volume_m])
        return points

    # the noise floor first (every 4th pixel: ~1/16 of the work of a refinement's first iteration)
    # already aligned? one Gauss-Newton step at the coarsest stride (about the points' centroid) tells:
    # when it would move the view by less than the skip thresholds the view is left alone, at ~1/20 of
    # the cost of a refinement
    coarse = select(config.pixel_steps[0])
    _, _, _, coarse_n, centroid = _terms(volume, coarse, Tv0, config, np.zeros(3))
    if coarse_n >= config.min_points:
        H, b, coarse_cost, _, _ = _terms(volume, coarse, Tv0, config, centroid)
        prior = np.diag([config.prior_rotation_rad**-2] * 3 + [config.prior_translation_m**-2] * 3)
        try:
            step = -np.linalg.solve(H / config.huber_delta_m**2 + prior, b / config.huber_delta_m**2)
        except np.linalg.LinAlgError:
            step = np.full(6, np.inf)
        step_rotation, step_translation = float(np.linalg.norm(step[:3])), float(np.linalg.norm(step[3:]))
        if step_translation < config.skip_translation_m and step_rotation < config.skip_rotation_rad:
            cost = coarse_cost / coarse_n
            return _unchanged(T0, cost, int(coarse_n),
                              f"already aligned: a first step would move it {1000 * step_translation:.2f} mm / "
                              f"{np.rad2deg(step_rotation):.3f} deg")
    # fit on one half of a pixel checkerboard, judge on the other (held out)
    fit_points = select(1, parity=0)
    held_out = select(1, parity=1)
    cost0, n0 = _cost(volume, held_out, Tv0, config)

    def moved(Tv):
        """(displacement of the pivot, rotation angle) of the refinement Tv relative to Tv0."""
        delta = Tv @ geometry.invert(Tv0)
        return float(np.linalg.norm(geometry.transform_points(delta, pivot[None])[0] - pivot)), \
            geometry.rotation_distance(Tv, Tv0)

    def result(Tv, accepted, reason, cost1=float("nan"), n1=0, iterations=0):
        T = T_world_volume @ Tv
        translation, rotation = moved(Tv)
        return TrackingResult(
            T_world_camera=T if accepted else T0, T_world_camera_initial=T0,
            translation_m=translation, rotation_rad=rotation,
            camera_shift_m=geometry.translation_distance(T, T0),
            cost_before=cost0, cost_after=cost1, points_before=n0, points_after=n1, iterations=iterations,
            accepted=accepted,
            flagged=bool(translation > config.flag_translation_m or rotation > config.flag_rotation_rad),
            reason=reason)

    pivot = np.zeros(3)

    if n0 < config.min_points:
        return result(Tv0, False, f"only {n0} points of the view meet the model (need {config.min_points})",
                      cost0, n0)
    Tv = Tv0.copy()
    iterations = 0
    _, _, _, _, pivot = _terms(volume, fit_points, Tv0, config, pivot)
    T_pivot = geometry.make_transform(translation=pivot)
    T_pivot_inv = geometry.invert(T_pivot)
    Tv0_inv = geometry.invert(Tv0)
    prior = np.diag([config.prior_rotation_rad**-2] * 3 + [config.prior_translation_m**-2] * 3)
    for stride, max_iter in zip(config.pixel_steps, config.max_iterations):
        points = fit_points if stride == 1 else select(stride)
        for _ in range(max_iter):
            H, b, _, n, _ = _terms(volume, points, Tv, config, pivot)
            if n < config.min_points:
                break
            iterations += 1
            # MAP step: data term (residual sigma = the Huber threshold) + prior at the initial (marker) pose,
            # which holds the directions the geometry leaves free (a keg turning about its axis)
            xi_acc = geometry.log_se3(T_pivot_inv @ Tv @ Tv0_inv @ T_pivot)
            A = H / config.huber_delta_m**2 + prior
            g = b / config.huber_delta_m**2 + prior @ xi_acc
            A[np.diag_indices(6)] *= 1.0 + config.damping  # Marquardt: scale-free in rotation vs translation
            try:
                xi = -np.linalg.solve(A, g)
            except np.linalg.LinAlgError:
                break
            Tv = T_pivot @ geometry.exp_se3(xi) @ T_pivot_inv @ Tv
            if np.linalg.norm(xi) < config.min_step:
                break
    # judged on the held-out pixels only (a pose that merely fits the fit pixels' noise does not pass),
    # by the total cost in which a point off the model in one pose costs the band's worst residual there:
    # a pose cannot win by sliding points off the model, nor lose by moving outliers (the table under the
    # volume) out of it
    cost1, n1 = _cost(volume, held_out, Tv, config)
    translation, rotation = moved(Tv)
    penalty = _huber(_BAND_FRACTION * volume.truncation_m, config.huber_delta_m)
    both = max(n0, n1)
    total0 = cost0 * n0 + (both - n0) * penalty
    total1 = (cost1 * n1 if n1 else 0.0) + (both - n1) * penalty
    if not total1 < (1.0 - config.min_improvement) * total0:
        return result(Tv, False, f"refinement did not lower the held-out residual by "
                                 f"{100 * config.min_improvement:.0f}% (total cost {total0:.3g} -> {total1:.3g}; "
                                 f"mean {cost0:.3g} -> {cost1:.3g} over {n0} -> {n1} points)", cost1, n1, iterations)
    if (translation > config.reject_translation_m or rotation > config.reject_rotation_rad
            or geometry.translation_distance(T_world_volume @ Tv, T0) > config.reject_camera_shift_m):
        return result(Tv, False, f"correction of {1000 * translation:.1f} mm / {np.rad2deg(rotation):.2f} deg exceeds "
                                 "the reject thresholds", cost1, n1, iterations)
    return result(Tv, True, "", cost1, n1, iterations)
