"""One marker seen in one RGB-D view: flip-aware pose, depth refinement and a 6x6 covariance.

Marker frame: origin at the centre of the black square, x to the right and y up as printed, z out of
the marker plane (towards a camera that sees it). Corner i of a marker of side L is
(-L/2, L/2, 0), (L/2, L/2, 0), (L/2, -L/2, 0), (-L/2, -L/2, 0) for ArUco order TL, TR, BR, BL.

Pose pipeline per observation
-----------------------------
1. IPPE (cv2.solvePnPGeneric with SOLVEPNP_IPPE_SQUARE) on the undistorted corners gives the two
   solutions of the planar ambiguity ("flip"), sorted by reprojection error.
2. The depth image is sampled on a regular grid inside the marker (the grid is mapped into the
   image by the corner homography, so it follows the marker under perspective); a plane is fitted
   to the back-projected samples (least squares, samples beyond ``depth_inlier_sigmas`` sigma_z
   dropped and refitted).
3. The IPPE solution whose marker normal agrees best with the plane normal is chosen (small, far
   markers: the corners alone often prefer the wrong one, and both can be tens of degrees and
   centimetres off).
4. The chosen pose is refined by Gauss-Newton on the joint residuals: the 8 corner coordinates
   (sigma ``corner_sigma_px``) and the depth of every inlier sample against the depth at which its
   pixel ray meets the marker plane (sigma_z(z) = 0.0012 + 0.0019 (z - 0.4)^2 m by default, plus
   the quantisation of the stored depth, inflated by ``depth_correlation_factor``).
5. The fit is checked: the refined normal must agree with the depth plane within
   ``flip_max_normal_angle_deg``, lie within ``depth_max_offset_m`` of it, and reproject its corners
   within ``max_corner_rms_px`` (a wrong marker length in markers.json makes corners and depth
   disagree); otherwise the observation is rejected with the reason.

Uncertainty model
-----------------
The covariance is the Gauss-Newton (Laplace) covariance of that joint fit at its optimum,
Sigma = (J^T W J)^-1, plus a small diagonal floor for unmodelled effects. It is expressed in the
tangent space of T_camera_marker with gtsam's Pose3 convention: T = T_hat Exp(xi),
xi = (omega_x, omega_y, omega_z, v_x, v_y, v_z) in the marker frame (rad, m). Corners pin the
in-plane rotation and translation; the depth plane pins the tilt and the range, which corners of a
small marker determine poorly (and ambiguously). The model grows with range through both terms:
corner noise in pixels scales to metric error linearly with z, depth noise quadratically.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from .. import geometry
from ..camera import PinholeCamera
from .config import AcquisitionConfig
from .detection import MarkerDetection

log = logging.getLogger(__name__)

__all__ = ["MarkerObservation", "RejectedObservation", "marker_corners_marker", "ippe_solutions",
           "observe_marker", "undistort_corners", "corner_residual_rms_px"]

#: Gauss-Newton refinement: at most this many iterations, stop when the step is below the tolerance
#: (rad / m): the start (IPPE, depth-checked) is already within the basin.
REFINE_MAX_ITERATIONS = 8
REFINE_STEP_TOL = 1e-9
#: Two IPPE solutions whose reprojection errors differ by less than this factor cannot be told
#: apart by the corners alone (noise-level difference): without depth the flip is ambiguous.
AMBIGUOUS_REPROJECTION_RATIO = 2.0


@dataclass(frozen=True)
class MarkerObservation:
    """One marker in one view, with its chosen, refined pose and covariance.

    Attributes:
        view: frame index in the dataset.
        marker_id: the marker's id.
        length_m: side length of the black square, metres.
        corners_px: (4, 2) undistorted pixel corners (ArUco order).
        T_camera_marker: (4, 4) refined pose of the marker in the camera frame.
        covariance: (6, 6) covariance of T_camera_marker in gtsam's tangent convention
            (T = T_hat Exp(xi), xi = (omega, v) in the marker frame; rad^2, m^2).
        candidates: (2, 4, 4) the two IPPE solutions T_camera_marker (best reprojection first).
        chosen: index of the candidate the refinement started from.
        depth_used: whether depth decided the flip and entered the refinement.
        flip_ambiguous: no depth and the two candidates reproject about equally well.
        normal_angle_deg: angle between the chosen candidate's normal and the depth plane (NaN
            without depth).
        depth_points: depth samples used (inliers).
        reprojection_rms_px: RMS corner reprojection error of the refined pose, pixels.
    """

    view: int
    marker_id: int
    length_m: float
    corners_px: np.ndarray
    T_camera_marker: np.ndarray
    covariance: np.ndarray
    candidates: np.ndarray
    chosen: int
    depth_used: bool
    flip_ambiguous: bool
    normal_angle_deg: float
    depth_points: int
    reprojection_rms_px: float


@dataclass(frozen=True)
class RejectedObservation:
    """A detection that gave no usable observation, and why."""

    view: int
    marker_id: int
    reason: str


def marker_corners_marker(length_m: float) -> np.ndarray:
    """(4, 3) corners of a marker of side ``length_m`` in its own frame, ArUco order."""
    h = 0.5 * float(length_m)
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def undistort_corners(corners_px: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    """(N, 2) pixels with the camera's distortion removed (same K); identity without distortion."""
    corners_px = np.asarray(corners_px, dtype=np.float64).reshape(-1, 2)
    if not any(camera.distortion):
        return corners_px
    out = cv2.undistortPoints(corners_px.reshape(-1, 1, 2), camera.K, np.asarray(camera.distortion), P=camera.K)
    return out.reshape(-1, 2)


def ippe_solutions(corners_px: np.ndarray, length_m: float, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both IPPE solutions for an undistorted square marker.

    Returns ((k, 4, 4) T_camera_marker, (k,) RMS reprojection errors in px), best first; k is 2
    normally, 0 if OpenCV finds no solution.
    """
    obj = marker_corners_marker(length_m)
    img = np.asarray(corners_px, dtype=np.float64).reshape(4, 1, 2)
    try:
        n, rvecs, tvecs, errors = cv2.solvePnPGeneric(obj.reshape(4, 1, 3), img, np.asarray(K, np.float64), None,
                                                      flags=cv2.SOLVEPNP_IPPE_SQUARE)
    except cv2.error:
        return np.zeros((0, 4, 4)), np.zeros(0)
    if not n:
        return np.zeros((0, 4, 4)), np.zeros(0)
    poses = np.stack([geometry.from_rotvec(np.ravel(r), np.ravel(t)) for r, t in zip(rvecs, tvecs)])
    errors = np.ravel(np.asarray(errors, dtype=np.float64)) if errors is not None else np.zeros(len(poses))
    order = np.argsort(errors, kind="stable")
    return poses[order], errors[order]


def corner_residual_rms_px(T_camera_marker: np.ndarray, corners_px: np.ndarray, length_m: float,
                           camera: PinholeCamera) -> float:
    """RMS (px) of the corner reprojection error of a pose against (4, 2) undistorted corners."""
    uv, z = camera.project(geometry.transform_points(T_camera_marker, marker_corners_marker(length_m)))
    if np.any(z <= 0):
        return float("inf")
    return float(np.sqrt(np.mean(np.sum((uv - corners_px) ** 2, axis=1))))


def _depth_samples(corners_px: np.ndarray, length_m: float, depth_m: np.ndarray, config: AcquisitionConfig):
    """Integer pixels (N, 2) (u, v) and depths (N,) m of a grid over the marker; invalid depths removed."""
    obj = marker_corners_marker(length_m)[:, :2].astype(np.float32)
    H = cv2.getPerspectiveTransform(obj, np.asarray(corners_px, dtype=np.float32))
    half = 0.5 * length_m * config.depth_sample_fraction
    g = np.linspace(-half, half, config.depth_grid)
    gx, gy = np.meshgrid(g, g)
    plane = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)], axis=1)
    projected = plane @ H.T
    uv = np.rint(projected[:, :2] / projected[:, 2:3]).astype(np.int64)
    height, width = depth_m.shape
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    uv = np.unique(uv[inside], axis=0)
    z = depth_m[uv[:, 1], uv[:, 0]].astype(np.float64)
    valid = np.isfinite(z) & (z > 0)
    return uv[valid], z[valid]


def _fit_plane(points: np.ndarray, sigmas: np.ndarray, k_sigma: float, min_points: int):
    """Robust plane through (N, 3) points: (unit normal towards the camera origin, centroid, inlier mask)."""
    inliers = np.ones(len(points), dtype=bool)
    normal = centroid = None
    for _ in range(3):
        if inliers.sum() < min_points:
            return None, None, inliers
        centroid = points[inliers].mean(axis=0)
        _, _, vt = np.linalg.svd(points[inliers] - centroid, full_matrices=False)
        normal = vt[2]
        if normal @ centroid > 0:
            normal = -normal
        distance = np.abs((points - centroid) @ normal)
        new = distance <= k_sigma * sigmas
        if np.array_equal(new, inliers):
            break
        inliers = new
    if inliers.sum() < min_points:
        return None, None, inliers
    return normal, centroid, inliers


def _plane_depths(T_camera_marker: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """Depth (m) at which (N, 3) rays (x_n, y_n, 1) meet the marker plane of T_camera_marker."""
    n = T_camera_marker[:3, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return (n @ T_camera_marker[:3, 3]) / (rays @ n)


def _residuals_jacobian(T, corners_marker, corners_px, rays, z_measured, sigma_px, sigma_z, camera):
    """Whitened residuals (8 + N,) and Jacobian (8 + N, 6) w.r.t. xi in T Exp(xi)."""
    R, t = T[:3, :3], T[:3, 3]
    pc = corners_marker @ R.T + t
    x, y, z = pc[:, 0], pc[:, 1], pc[:, 2]
    u = camera.fx * x / z + camera.cx
    v = camera.fy * y / z + camera.cy
    r_corners = (np.stack([u, v], axis=1) - corners_px).reshape(-1) / sigma_px
    d_proj = np.zeros((4, 2, 3))
    d_proj[:, 0, 0] = camera.fx / z
    d_proj[:, 0, 2] = -camera.fx * x / z**2
    d_proj[:, 1, 1] = camera.fy / z
    d_proj[:, 1, 2] = -camera.fy * y / z**2
    d_point = np.zeros((4, 3, 6))
    for i, p in enumerate(corners_marker):
        d_point[i, :, :3] = -R @ geometry.skew(p)
        d_point[i, :, 3:] = R
    J_corners = np.einsum("nij,njk->nik", d_proj, d_point).reshape(8, 6) / sigma_px
    if rays is None or len(rays) == 0:
        return r_corners, J_corners
    n = R[:, 2]
    s = R.T @ t
    q = rays @ R
    A = n @ t
    B = rays @ n
    z_pred = A / B
    r_depth = (z_pred - z_measured) / sigma_z
    e3_s = np.array([-s[1], s[0], 0.0])
    e3_q = np.stack([-q[:, 1], q[:, 0], np.zeros(len(q))], axis=1)
    J_depth = np.zeros((len(rays), 6))
    J_depth[:, :3] = e3_s[None, :] / B[:, None] - (A / B**2)[:, None] * e3_q
    J_depth[:, 5] = 1.0 / B
    J_depth /= sigma_z[:, None]
    return np.concatenate([r_corners, r_depth]), np.vstack([J_corners, J_depth])


def _refine(T0, corners_marker, corners_px, rays, z_measured, sigma_px, sigma_z, camera):
    """Gauss-Newton on T Exp(xi); returns (T, covariance (6, 6) of xi)."""
    T = T0.copy()
    for _ in range(REFINE_MAX_ITERATIONS):
        r, J = _residuals_jacobian(T, corners_marker, corners_px, rays, z_measured, sigma_px, sigma_z, camera)
        H = J.T @ J
        try:
            step = -np.linalg.solve(H, J.T @ r)
        except np.linalg.LinAlgError:
            return T0, None
        T = T @ geometry.exp_se3(step)
        if np.linalg.norm(step) < REFINE_STEP_TOL:
            break
    _, J = _residuals_jacobian(T, corners_marker, corners_px, rays, z_measured, sigma_px, sigma_z, camera)
    H = J.T @ J
    if not np.all(np.isfinite(H)) or np.linalg.cond(H) > 1e14:
        return T, None
    return T, np.linalg.inv(H)


def observe_marker(detection: MarkerDetection, *, view: int, length_m: float, camera: PinholeCamera,
                   depth_m: np.ndarray | None, depth_quantum_m: float = 0.001,
                   config: AcquisitionConfig = AcquisitionConfig()) -> MarkerObservation | RejectedObservation:
    """Flip-aware, depth-refined pose and covariance of one detected marker (see the module docstring).

    Args:
        detection: the marker's id and distorted pixel corners.
        view: frame index (kept in the result).
        length_m: side length of the marker, metres.
        camera: intrinsics of the colour image (depth registered to it).
        depth_m: (H, W) float depth in metres (0/NaN = none), or None.
        depth_quantum_m: step of the stored depth (1 / depth_scale), metres; its uniform
            quantisation noise (step^2 / 12) is added to sigma_z^2.
    Returns:
        a MarkerObservation, or a RejectedObservation with the reason.
    """
    corners_px = undistort_corners(detection.corners_px, camera)
    candidates, errors = ippe_solutions(corners_px, length_m, camera.K)
    if len(candidates) == 0:
        return RejectedObservation(view, detection.marker_id, "IPPE found no pose for the corners (degenerate quad)")
    if len(candidates) == 1:
        candidates = np.stack([candidates[0], candidates[0]])
        errors = np.array([errors[0], errors[0]])
    corners_marker = marker_corners_marker(length_m)
    chosen, depth_used, normal_angle = 0, False, float("nan")
    rays = z_inliers = sigma_z = plane_normal = None
    if config.use_depth and depth_m is not None:
        uv, z = _depth_samples(corners_px, length_m, depth_m, config)
        if len(z) >= config.depth_min_points:
            sigma_z = np.sqrt(config.depth_sigma_m(z) ** 2 + depth_quantum_m**2 / 12.0)
            rays = np.column_stack([(uv[:, 0] - camera.cx) / camera.fx, (uv[:, 1] - camera.cy) / camera.fy,
                                    np.ones(len(uv))])
            points = rays * z[:, None]
            normal, _centroid, inliers = _fit_plane(points, sigma_z, config.depth_inlier_sigmas,
                                                    config.depth_min_points)
            if normal is not None:
                rays, z_inliers, sigma_z = rays[inliers], z[inliers], sigma_z[inliers]
                plane_normal = normal
                angles = [np.degrees(np.arccos(np.clip(T[:3, 2] @ normal, -1.0, 1.0))) for T in candidates]
                chosen = int(np.argmin(angles))
                depth_used = True
                sigma_z = sigma_z * np.sqrt(config.depth_correlation_factor)
            else:
                rays = None
        else:
            rays = None
    if not depth_used:
        rays = z_inliers = sigma_z = None
    T, covariance = _refine(candidates[chosen], corners_marker, corners_px, rays, z_inliers,
                            config.corner_sigma_px, sigma_z, camera)
    if covariance is None:
        return RejectedObservation(view, detection.marker_id, "pose covariance is singular (degenerate geometry)")
    rms = corner_residual_rms_px(T, corners_px, length_m, camera)
    if depth_used:
        # consistency of corners and depth after the joint fit
        normal_angle = float(np.degrees(np.arccos(np.clip(T[:3, 2] @ plane_normal, -1.0, 1.0))))
        offset = float(np.median(z_inliers - _plane_depths(T, rays)))
        if normal_angle > config.flip_max_normal_angle_deg:
            return RejectedObservation(
                view, detection.marker_id,
                f"inconsistent with depth: marker normal {normal_angle:.1f} deg from the depth plane "
                f"(limit {config.flip_max_normal_angle_deg} deg; occluded marker or bad depth)")
        if abs(offset) > config.depth_max_offset_m:
            return RejectedObservation(
                view, detection.marker_id,
                f"inconsistent with depth: marker {offset * 1000:.1f} mm off the depth plane along the ray "
                f"(limit {config.depth_max_offset_m * 1000:.0f} mm)")
        if rms > config.max_corner_rms_px:
            return RejectedObservation(
                view, detection.marker_id,
                f"corners and depth disagree: {rms:.2f} px corner RMS at the depth-fitted pose (limit "
                f"{config.max_corner_rms_px} px; wrong marker length in markers.json, or a bad detection)")
    floor = np.array([config.covariance_floor_rotation_rad] * 3 + [config.covariance_floor_translation_m] * 3)
    covariance = 0.5 * (covariance + covariance.T) + np.diag(floor**2)
    ambiguous = (not depth_used) and errors[1] < AMBIGUOUS_REPROJECTION_RATIO * max(errors[0], 1e-12)
    return MarkerObservation(
        view=view, marker_id=detection.marker_id, length_m=float(length_m), corners_px=corners_px,
        T_camera_marker=T, covariance=covariance, candidates=candidates, chosen=chosen, depth_used=depth_used,
        flip_ambiguous=bool(ambiguous), normal_angle_deg=normal_angle,
        depth_points=0 if z_inliers is None else int(len(z_inliers)),
        reprojection_rms_px=rms,
    )
