"""One marker seen in one RGB-D view: flip-aware pose, depth refinement and a 6x6 covariance.

Marker frame: origin at the centre of the black square, x to the right and y up as printed, z out of
the marker plane (towards a camera that sees it). Corner i of a marker of side L is
(-L/2, L/2, 0), (L/2, L/2, 0), (L/2, -L/2, 0), (-L/2, -L/2, 0) for ArUco order TL, TR, BR, BL.

Pose pipeline per observation
-----------------------------
1. IPPE (cv2.solvePnPGeneric with SOLVEPNP_IPPE_SQUARE) on the undistorted corners gives the two
   solutions of the planar ambiguity ("flip"), sorted by reprojection error.
2. The depth image is sampled on a regular grid inside the marker (mapped into the image by the
   corner homography, about one sample per pixel); a plane is fitted in inverse-depth form,
   1/z = p . (x_n, y_n, 1), which is linear in p: weighted least squares with
   sigma(1/z) = sigma_z / z^2, samples beyond ``depth_inlier_sigmas`` sigma_z dropped and refitted,
   and so are samples within that margin of the sensor's range limits (there the sensor keeps only
   the readings whose noise points inwards, which tilts the plane by ~1 deg on a marker at 0.5 m).
   Its 3x3 information matrix summarises all samples for the pose (exactly, to first order), so the
   refinement costs the same for 20 or 2 000 samples.
3. The IPPE solution whose marker plane agrees best with the depth plane in orientation (the
   Mahalanobis distance under the plane's information, range factored out) is chosen (small, far
   markers: the corners alone often prefer the wrong one, and both can be tens of degrees and
   centimetres off; a plane seen over part of the marker only is weighed by what it determines).
4. The chosen pose is refined by Gauss-Newton on the joint residuals: the 8 corner coordinates
   (by default the corners of lines fitted to the square's edges, sigma ``edge_corner_sigma_px``;
   the detector's refined corners, sigma ``corner_sigma_px``, where the edges are not found or
   ``pose_corners`` is "refined") and the pose's plane p(T) = n / (n . t) against the fitted one,
   whitened by its information (per-sample sigma_z(z) = 0.0012 + 0.0019 (z - 0.4)^2 m by default,
   plus the quantisation of the stored depth, inflated by ``depth_correlation_factor``).
   With depth, the size of the corner quad is a nuisance parameter (a scale on the marker's corners,
   marginalised out of the covariance): sub-pixel corners of a blurred black square sit 0.2-0.4 px
   inside it (measured on the synthetic Xtion renders), ink spreads on paper, and a 1 % size error
   would otherwise fight the depth-measured range and tilt the pose. Range comes from depth.
5. The fit is checked: where the refined pose's plane is significantly off the depth plane
   (chi-square beyond ``depth_plane_chi2``) its normal must still agree within
   ``flip_max_normal_angle_deg`` and its centre within ``depth_max_offset_m``; it must reproject
   its corners within ``max_corner_rms_px``, and its corner scale must stay within
   ``max_corner_scale_error`` (a wrong marker length in markers.json makes corners and depth
   disagree); otherwise the observation is rejected with the reason.
   Without usable depth (nearer than the sensor's range, holes) the corners alone decide: the
   better IPPE solution, refined, flagged ``flip_ambiguous`` when the two reproject alike.

Uncertainty model
-----------------
The covariance is the Gauss-Newton (Laplace) covariance of that joint fit at its optimum,
Sigma = (J^T W J)^-1, plus a small diagonal floor for unmodelled effects. It is expressed in the
tangent space of T_camera_marker with gtsam's Pose3 convention: T = T_hat Exp(xi),
xi = (omega_x, omega_y, omega_z, v_x, v_y, v_z) in the marker frame (rad, m). Corners pin the
in-plane rotation and translation; the depth plane pins the tilt and the range, which corners of a
small marker determine poorly (and ambiguously). The model grows with range through both terms:
corner noise in pixels scales to metric error linearly with z, depth noise quadratically.
Checked against truth: on synthetic Xtion recordings (scripts/eval_markers.py) the errors divided by
the model's sigmas have standard deviations of ~1.2 (tilt), ~1.3 (in-plane rotation, where corner
errors are partly systematic) and ~0.5-1 (translation); with noise that matches the model exactly
the mean chi-square is 6 (tests/acquisition/test_marker_observation.py).

The numeric work runs in numba kernels (velvet.acquisition._kernels).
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
REFINE_STEP_TOL = 1e-8
#: Two IPPE solutions whose reprojection errors differ by less than this factor cannot be told
#: apart by the corners alone (noise-level difference): without depth the flip is ambiguous.
AMBIGUOUS_REPROJECTION_RATIO = 2.0
#: An IPPE solution reprojecting worse than this (RMS px) is a solver failure, not noise.
IPPE_FAILURE_PX = 5.0
#: Fit / reject / refit rounds of the depth plane.
PLANE_FIT_ROUNDS = 3
#: Fewest depth samples per marker side, however small the marker looks (a plane needs a spread).
DEPTH_GRID_MIN = 4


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
        corner_scale: fitted relative size error of the corner quad (0 without depth): the apparent
            size of the marker against its printed size at the depth-measured range.
        size_range_m: z of the marker centre from its edge-fitted corners and markers.json length
            alone (NaN without edge corners): what depth self-calibration compares depth with.
        depth_range_m: z of the depth plane along the ray through that centre (NaN without depth).
        depth_noise: (residual variance / sigma_z^2, sum of squared block sums, sum of squares) of
            the depth over the marker (velvet.acquisition.calibration), or None.
        tilt_check: (tilt difference (2,), corner covariance, depth covariance) of the corners-only
            pose against the depth plane (see _tilt_check), or None.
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
    corner_scale: float = 0.0
    size_range_m: float = float("nan")
    depth_range_m: float = float("nan")
    depth_noise: tuple[float, float, float] | None = None
    tilt_check: tuple | None = None


@dataclass(frozen=True)
class RejectedObservation:
    """A detection that gave no usable observation, and why.

    Attributes:
        corner_scale: for a size mismatch, the fitted relative size error (the marker looks
            1 + corner_scale times its markers.json length at the depth-measured range), else None.
        size_range_m, depth_range_m: as in MarkerObservation (NaN where not known): the depth
            self-calibration uses rejected observations too (a depth scale error is what gets a
            marker's size refused).
        side_px: shortest image side of the marker's quad, pixels.
    """

    view: int
    marker_id: int
    reason: str
    corner_scale: float | None = None
    size_range_m: float = float("nan")
    depth_range_m: float = float("nan")
    side_px: float = float("nan")


def _compiled():
    """The numba kernels, imported on first use: numba and the cached kernels take about 0.8 s to
    load in a fresh process, which collect_observations overlaps with reading the first images."""
    from . import _kernels

    return _kernels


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


def _mirrored(T_camera_marker: np.ndarray) -> np.ndarray:
    """The other solution of the planar ambiguity: the normal reflected about the line of sight.

    Rotates the marker about its centre by the minimal rotation taking its normal n to
    2 (n . v) v - n, v the unit ray to the marker centre.
    """
    t = T_camera_marker[:3, 3]
    view = t / np.linalg.norm(t)
    n = T_camera_marker[:3, 2]
    n2 = 2.0 * (n @ view) * view - n
    axis = np.cross(n, n2)
    sin, cos = np.linalg.norm(axis), float(np.clip(n @ n2, -1.0, 1.0))
    if sin < 1e-12:
        return T_camera_marker.copy()
    rotation = cv2.Rodrigues(axis / sin * np.arctan2(sin, cos))[0]
    out = T_camera_marker.copy()
    out[:3, :3] = rotation @ T_camera_marker[:3, :3]
    return out


def _solve_pnp(obj, img, K, flag):
    try:
        n, rvecs, tvecs, errors = cv2.solvePnPGeneric(obj, img, K, None, flags=flag)
    except cv2.error:
        return np.zeros((0, 4, 4)), np.zeros(0)
    if not n:
        return np.zeros((0, 4, 4)), np.zeros(0)
    poses = np.zeros((len(rvecs), 4, 4))
    for k, (r, t) in enumerate(zip(rvecs, tvecs)):
        poses[k, :3, :3] = cv2.Rodrigues(np.asarray(r, dtype=np.float64))[0]
        poses[k, :3, 3] = np.ravel(t)
        poses[k, 3, 3] = 1.0
    errors = np.ravel(np.asarray(errors, dtype=np.float64)) if errors is not None else np.zeros(len(poses))
    order = np.argsort(errors, kind="stable")
    return poses[order], errors[order]


def ippe_solutions(corners_px: np.ndarray, length_m: float, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both solutions of the planar ambiguity for an undistorted square marker.

    Returns ((k, 4, 4) T_camera_marker, (k,) RMS reprojection errors in px), best first; k is 2
    normally, 0 if OpenCV finds no solution. IPPE (SOLVEPNP_IPPE_SQUARE) is used; where it fails
    (OpenCV 5 returns two identical, wrong poses for a marker centred on the optical axis) the
    global SQPnP solution and its mirror about the line of sight replace it.
    """
    obj = marker_corners_marker(length_m).reshape(4, 1, 3)
    img = np.asarray(corners_px, dtype=np.float64).reshape(4, 1, 2)
    K = np.asarray(K, np.float64)
    poses, errors = _solve_pnp(obj, img, K, cv2.SOLVEPNP_IPPE_SQUARE)
    if len(poses) and errors[0] <= IPPE_FAILURE_PX:
        return poses, errors
    poses, errors = _solve_pnp(obj, img, K, cv2.SOLVEPNP_SQPNP)
    if not len(poses):
        return poses, errors
    best = poses[0]
    other = _mirrored(best)
    uv = (obj.reshape(4, 3) @ other[:3, :3].T + other[:3, 3]) @ K.T
    error = float(np.sqrt(np.mean(np.sum((uv[:, :2] / uv[:, 2:3] - img.reshape(4, 2)) ** 2, axis=1))))
    return np.stack([best, other]), np.array([errors[0], error])


def corner_residual_rms_px(T_camera_marker: np.ndarray, corners_px: np.ndarray, length_m: float,
                           camera: PinholeCamera) -> float:
    """RMS (px) of the corner reprojection error of a pose against (4, 2) undistorted corners."""
    return float(_compiled().corner_rms(np.ascontiguousarray(T_camera_marker, dtype=np.float64),
                                     marker_corners_marker(length_m),
                                     np.ascontiguousarray(corners_px, dtype=np.float64),
                                     float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy)))


@dataclass(frozen=True)
class _DepthPlane:
    """The depth image's plane over one marker, in inverse-depth form: 1/z = p . (x_n, y_n, 1).

    p = n / d for the plane n . X = d (camera frame); the model is linear in p for fixed rays, so
    the weighted least-squares fit is exact and its information matrix is the sufficient statistic
    of all samples for the pose (to first order in the depth noise).
    """

    p: np.ndarray            # (3,) plane parameters, 1/m
    information: np.ndarray  # (3, 3) inverse covariance of p
    rays: np.ndarray         # (N, 3) inlier rays (x_n, y_n, 1)
    z: np.ndarray            # (N,) inlier depths, m

    @property
    def normal(self) -> np.ndarray:
        """Unit normal pointing at the camera (the side a visible marker's z axis points to)."""
        n = self.p / np.linalg.norm(self.p)
        return -n  # d = n . X < 0 for a normal facing the camera at the origin, so p = n / d = -|p| n


def _plane_chi2(p: np.ndarray, plane: _DepthPlane) -> float:
    """Mahalanobis distance^2 of plane parameters p from the fitted depth plane."""
    d = p - plane.p
    return float(d @ plane.information @ d)


def _direction_chi2(p: np.ndarray, plane: _DepthPlane) -> float:
    """Like :func:`_plane_chi2` for the best positive rescaling of p: compares orientation only.

    Used to settle the flip: the range of an IPPE solution is off by the corners' size bias, its
    normal is what tells the two solutions apart.
    """
    info_p = plane.information @ p
    alpha = max(float(info_p @ plane.p) / float(info_p @ p), 0.0)
    return _plane_chi2(alpha * p, plane)


def _plane_of(T_camera_marker: np.ndarray) -> np.ndarray:
    """(3,) inverse-depth plane parameters p = n / (n . t) of a marker pose."""
    n = T_camera_marker[:3, 2]
    return n / (n @ T_camera_marker[:3, 3])


def _plane_depths(T_camera_marker: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """Depth (m) at which (N, 3) rays (x_n, y_n, 1) meet the marker plane of T_camera_marker."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return 1.0 / (rays @ _plane_of(T_camera_marker))


def _depth_plane(corners_px, length_m, depth_m, camera, depth_quantum_m, config) -> _DepthPlane | None:
    """Sample the depth image over the marker and fit its plane (None: too few valid samples)."""
    obj = marker_corners_marker(length_m)[:, :2].astype(np.float32)
    H = cv2.getPerspectiveTransform(obj, np.asarray(corners_px, dtype=np.float32))
    p, information, rays, z, ok = _compiled().sample_and_fit(
        np.ascontiguousarray(H, dtype=np.float64), np.ascontiguousarray(corners_px, dtype=np.float64),
        float(length_m), float(config.depth_sample_fraction), DEPTH_GRID_MIN, int(config.depth_grid_max),
        np.ascontiguousarray(depth_m, dtype=np.float32), float(camera.fx), float(camera.fy), float(camera.cx),
        float(camera.cy), float(config.depth_sigma_constant_m), float(config.depth_sigma_quadratic_m_per_m2),
        float(config.depth_sigma_reference_m), float(depth_quantum_m) ** 2 / 12.0,
        float(config.depth_correlation_factor), float(config.depth_inlier_sigmas), float(config.depth_min_range_m),
        float(config.depth_max_range_m), int(config.depth_min_points), PLANE_FIT_ROUNDS)
    if not ok or not np.all(np.isfinite(p)):
        return None
    return _DepthPlane(p, information, rays, z)


def _refine(T0, corners_marker, corners_px, plane, sigma_px, camera, *, fit_scale):
    """Gauss-Newton on T Exp(xi) (and the corner scale); returns (T, scale, covariance (6, 6) of xi or None).

    Residuals: the 8 corner coordinates / sigma_px and, with a plane, U (p(T) - p_hat) with
    U^T U its information. The covariance of xi is the pose block of the inverse information
    matrix: the scale, when fitted, is marginalised out.
    """
    if plane is not None:
        try:
            sqrt_info = np.ascontiguousarray(np.linalg.cholesky(plane.information).T)  # U^T U = information
        except np.linalg.LinAlgError:
            return T0, 0.0, None
        plane_p = np.ascontiguousarray(plane.p, dtype=np.float64)
    else:
        sqrt_info, plane_p = np.zeros((3, 3)), np.zeros(3)
    n_params = 7 if fit_scale else 6
    T, scale, H, ok = _compiled().refine(np.ascontiguousarray(T0, dtype=np.float64), corners_marker,
                                      np.ascontiguousarray(corners_px, dtype=np.float64), float(camera.fx),
                                      float(camera.fy), float(camera.cx), float(camera.cy), float(sigma_px),
                                      plane is not None, plane_p, sqrt_info, bool(fit_scale),
                                      REFINE_MAX_ITERATIONS, REFINE_STEP_TOL)
    H = H[:n_params, :n_params]
    if not ok or not np.all(np.isfinite(H)):
        return T0, 0.0, None
    try:
        covariance = np.linalg.inv(H)[:6, :6]
    except np.linalg.LinAlgError:
        return T, scale, None
    if not np.all(np.isfinite(covariance)) or np.any(np.diag(covariance) <= 0):
        return T, scale, None
    return T, float(scale), covariance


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
    edges = config.pose_corners == "edges" and detection.edge_corners_px is not None
    corners_px = undistort_corners(detection.edge_corners_px if edges else detection.corners_px, camera)
    sigma_px = config.edge_corner_sigma_px if edges else config.corner_sigma_px
    candidates, errors = ippe_solutions(corners_px, length_m, camera.K)
    if len(candidates) == 0:
        return RejectedObservation(view, detection.marker_id, "IPPE found no pose for the corners (degenerate quad)")
    if len(candidates) == 1:
        candidates = np.stack([candidates[0], candidates[0]])
        errors = np.array([errors[0], errors[0]])
    corners_marker = marker_corners_marker(length_m)
    chosen, normal_angle = 0, float("nan")
    plane = None
    if config.use_depth and depth_m is not None:
        plane = _depth_plane(corners_px, length_m, depth_m, camera, depth_quantum_m, config)
        if plane is not None:
            chosen = int(np.argmin([_direction_chi2(_plane_of(T), plane) for T in candidates]))
    depth_used = plane is not None
    size_range, depth_range = _size_and_depth_range(detection, camera, length_m, plane)
    side = float(np.min(np.linalg.norm(np.roll(corners_px, -1, axis=0) - corners_px, axis=1)))

    def rejected(reason: str, corner_scale: float | None = None) -> RejectedObservation:
        return RejectedObservation(view, detection.marker_id, reason, corner_scale, size_range, depth_range, side)

    T, scale, covariance = _refine(candidates[chosen], corners_marker, corners_px, plane, sigma_px, camera,
                                   fit_scale=depth_used and config.fit_corner_scale)
    if covariance is None:
        return rejected("pose covariance is singular (degenerate geometry)")
    rms = corner_residual_rms_px(T, corners_px, length_m, camera)
    if depth_used:
        # consistency of corners and depth after the joint fit
        normal_angle = float(np.degrees(np.arccos(np.clip(T[:3, 2] @ plane.normal, -1.0, 1.0))))
        offset = float(np.mean(plane.z - _plane_depths(T, plane.rays)))  # inliers only: the mean is robust here
        plane_chi2 = _plane_chi2(_plane_of(T), plane)
        if plane_chi2 > config.depth_plane_chi2 and normal_angle > config.flip_max_normal_angle_deg:
            return rejected(
                f"inconsistent with depth: marker normal {normal_angle:.1f} deg from the depth plane "
                f"(limit {config.flip_max_normal_angle_deg} deg; occluded marker or bad depth)")
        if plane_chi2 > config.depth_plane_chi2 and abs(offset) > config.depth_max_offset_m:
            return rejected(
                f"inconsistent with depth: marker {offset * 1000:.1f} mm off the depth plane along the ray "
                f"(limit {config.depth_max_offset_m * 1000:.0f} mm)")
        if abs(scale) > config.max_corner_scale_error:
            return rejected(
                f"corners and depth disagree: at the depth-measured range the marker looks {100 * scale:+.1f} % "
                f"larger than its {length_m * 1000:.1f} mm in markers.json (limit "
                f"{100 * config.max_corner_scale_error:.0f} %); wrong marker length, or a bad detection",
                float(scale))
        if rms > config.max_corner_rms_px:
            return rejected(
                f"corners and depth disagree: {rms:.2f} px corner RMS at the depth-fitted pose (limit "
                f"{config.max_corner_rms_px} px; wrong marker length in markers.json, or a bad detection)")
    depth_noise = tilt_check = None
    if depth_used and config.estimate_depth_noise:
        from .calibration import depth_noise_statistics

        depth_noise = depth_noise_statistics(corners_px, length_m, depth_m, camera, config)
        tilt_check = _tilt_check(candidates[chosen], corners_marker, corners_px, plane, sigma_px, camera)
    floor = np.array([config.covariance_floor_rotation_rad] * 3 + [config.covariance_floor_translation_m] * 3)
    covariance = 0.5 * (covariance + covariance.T) + np.diag(floor**2)
    ambiguous = (not depth_used) and errors[1] < AMBIGUOUS_REPROJECTION_RATIO * max(errors[0], 1e-12)
    return MarkerObservation(
        view=view, marker_id=detection.marker_id, length_m=float(length_m), corners_px=corners_px,
        T_camera_marker=T, covariance=covariance, candidates=candidates, chosen=chosen, depth_used=depth_used,
        flip_ambiguous=bool(ambiguous), normal_angle_deg=normal_angle,
        depth_points=0 if plane is None else int(len(plane.z)),
        reprojection_rms_px=rms, corner_scale=float(scale), size_range_m=size_range, depth_range_m=depth_range,
        depth_noise=depth_noise, tilt_check=tilt_check,
    )


def _tilt_check(T0, corners_marker, corners_px, plane, sigma_px, camera):
    """The tilt of the corners-only pose against the depth plane's normal, with both covariances:
    (delta (2,), corner covariance (2, 2), depth covariance (2, 2)), rad, about the marker's x and y
    axes; None if the corners-only fit fails. Two independent measurements of one tilt, so
    delta^T (C + k D)^-1 delta is chi-square(2) when the depth information is right up to a factor
    k - how velvet.acquisition.calibration.estimate_depth_noise measures k."""
    T_c, _scale, cov_c = _refine(T0, corners_marker, corners_px, None, sigma_px, camera, fit_scale=False)
    if cov_c is None:
        return None
    R = T_c[:3, :3]
    n_c = R[:, 2]
    n_d = plane.normal
    omega = R.T @ np.cross(n_c, n_d)  # rotation taking the corners' normal to the depth's, marker frame
    norm_p = float(np.linalg.norm(plane.p))
    try:
        cov_p = np.linalg.inv(plane.information)
    except np.linalg.LinAlgError:
        return None
    J = (np.eye(3) - np.outer(n_d, n_d)) / norm_p  # d(normal)/d(p) up to sign
    cov_n = J @ cov_p @ J.T
    cross = geometry.skew(n_c)
    cov_omega = R.T @ cross @ cov_n @ cross.T @ R
    return omega[:2], cov_c[:2, :2], cov_omega[:2, :2]

def _size_and_depth_range(detection: MarkerDetection, camera: PinholeCamera, length_m: float,
                          plane: "_DepthPlane | None") -> tuple[float, float]:
    """(z of the marker centre from the edge-fitted corners and the known length, z of the depth
    plane along the same ray); NaN where not available."""
    if detection.edge_corners_px is None:
        return float("nan"), float("nan")
    corners = undistort_corners(detection.edge_corners_px, camera)
    poses, _errors = ippe_solutions(corners, length_m, camera.K)
    if not len(poses) or not poses[0][2, 3] > 0:
        return float("nan"), float("nan")
    t = poses[0][:3, 3]
    size_range = float(t[2])
    if plane is None:
        return size_range, float("nan")
    denom = float(plane.p @ (t / t[2]))
    return size_range, (1.0 / denom if denom > 0 else float("nan"))
