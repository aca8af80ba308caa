"""The per-observation model: both IPPE solutions, the flip settled by depth, depth refinement,
a calibrated covariance, and rejection of observations that contradict the depth image."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from markers_sim import MARKER_LENGTH_M, SIM_CAMERA, table_depth
from velvet import geometry
from velvet.acquisition import AcquisitionConfig, MarkerDetection, MarkerObservation, observe_marker
from velvet.acquisition.observation import RejectedObservation, ippe_solutions, marker_corners_marker
from velvet.camera import PinholeCamera

#: Noiseless corners: the better IPPE solution is the truth to numerical precision.
EXACT_ROTATION_TOL_RAD = 1e-6
EXACT_TRANSLATION_TOL_M = 1e-7
#: Mean chi-square (6 dof, expectation 6) of whitened pose errors over the trials; the standard
#: error of the mean of 150 draws is ~0.3, and disparity-free table depth keeps the model exact.
CHI2_MEAN_RANGE = (4.5, 7.5)
#: With depth, the chosen solution must be the one nearer the truth in every trial where one is
#: clearly nearer (both IPPE solutions of a far, small marker can be ~15-20 deg off, symmetrically) ...
TRIALS = 60
CLEAR_FLIP_DEG = 5.0
#: ... and the depth-refined pose must be right (no flip left) in every trial.
REFINED_MAX_ERROR_DEG = 5.0
#: Median tilt error with the sensor-range margin over that without, at most (measured 0.58).
CUTOFF_IMPROVEMENT = 0.75


def _view(rng, distance_m, tilt_rad=0.0):
    """A camera above a marker lying on the table at the origin, looking roughly straight down."""
    eye = np.array([distance_m * np.sin(tilt_rad), 0.0, distance_m * np.cos(tilt_rad)])
    eye[:2] += rng.uniform(-0.03, 0.03, size=2)
    T_world_camera = geometry.look_at(eye, [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    T_world_marker = geometry.from_rotvec([0.0, 0.0, rng.uniform(-np.pi, np.pi)])
    return T_world_camera, geometry.invert(T_world_camera) @ T_world_marker


def _corners(T_camera_marker, rng, noise_px):
    uv, _ = SIM_CAMERA.project(geometry.transform_points(T_camera_marker, marker_corners_marker(MARKER_LENGTH_M)))
    return uv + rng.normal(scale=noise_px, size=uv.shape)


def test_ippe_gives_both_solutions_and_the_truth_first_without_noise():
    rng = np.random.default_rng(11)
    _, T_cm = _view(rng, 0.6, tilt_rad=0.5)
    candidates, errors = ippe_solutions(_corners(T_cm, rng, 0.0), MARKER_LENGTH_M, SIM_CAMERA.K)
    assert candidates.shape == (2, 4, 4) and errors[0] <= errors[1]
    assert geometry.rotation_distance(candidates[0], T_cm) < EXACT_ROTATION_TOL_RAD
    assert geometry.translation_distance(candidates[0], T_cm) < EXACT_TRANSLATION_TOL_M
    assert geometry.rotation_distance(candidates[1], T_cm) > 0.05  # the mirrored solution really differs


def test_depth_settles_the_flip_the_corners_get_wrong():
    """Small, far, nearly fronto-parallel markers: corners alone often pick the mirrored solution."""
    rng = np.random.default_rng(5)
    wrong_without_depth = 0
    for _ in range(TRIALS):
        T_wc, T_cm = _view(rng, 0.9, tilt_rad=0.15)
        corners = _corners(T_cm, rng, 0.3)
        depth = table_depth(T_wc, SIM_CAMERA, rng)
        with_depth = observe_marker(MarkerDetection(1, corners), view=0, length_m=MARKER_LENGTH_M, camera=SIM_CAMERA,
                                    depth_m=depth)
        assert isinstance(with_depth, MarkerObservation) and with_depth.depth_used
        distances = np.degrees([geometry.rotation_distance(T, T_cm) for T in with_depth.candidates])
        nearer = int(np.argmin(distances))
        if abs(distances[0] - distances[1]) > CLEAR_FLIP_DEG:
            assert with_depth.chosen == nearer
        assert np.degrees(geometry.rotation_distance(with_depth.T_camera_marker, T_cm)) < REFINED_MAX_ERROR_DEG
        no_depth = observe_marker(MarkerDetection(1, corners), view=0, length_m=MARKER_LENGTH_M, camera=SIM_CAMERA,
                                  depth_m=None)
        wrong_without_depth += no_depth.chosen != nearer
    # the case is a real ambiguity: without depth a good share of the trials flip
    assert wrong_without_depth >= TRIALS // 5


def test_depth_refinement_improves_range_and_tilt():
    rng = np.random.default_rng(8)
    err_depth, err_corners = [], []
    for _ in range(40):
        T_wc, T_cm = _view(rng, 0.8, tilt_rad=0.4)
        corners = _corners(T_cm, rng, 0.3)
        depth = table_depth(T_wc, SIM_CAMERA, rng)
        a = observe_marker(MarkerDetection(1, corners), view=0, length_m=MARKER_LENGTH_M, camera=SIM_CAMERA, depth_m=depth)
        b = observe_marker(MarkerDetection(1, corners), view=0, length_m=MARKER_LENGTH_M, camera=SIM_CAMERA, depth_m=None)
        err_depth.append(geometry.log_se3(geometry.invert(T_cm) @ a.T_camera_marker))
        err_corners.append(geometry.log_se3(geometry.invert(T_cm) @ b.T_camera_marker))
    err_depth, err_corners = np.array(err_depth), np.array(err_corners)
    tilt = lambda e: np.median(np.linalg.norm(e[:, :2], axis=1))  # noqa: E731  rotation about in-plane axes
    rng_err = lambda e: np.median(np.abs(e[:, 5]))  # noqa: E731  translation along the marker normal
    assert tilt(err_depth) < 0.5 * tilt(err_corners)
    assert rng_err(err_depth) < 0.5 * rng_err(err_corners)


def test_covariance_is_calibrated_when_the_model_matches_the_noise():
    noise_px = 0.25
    config = AcquisitionConfig(corner_sigma_px=noise_px, depth_correlation_factor=1.0,
                               covariance_floor_rotation_rad=0.0, covariance_floor_translation_m=0.0)
    rng = np.random.default_rng(21)
    chi2 = []
    for _ in range(150):
        T_wc, T_cm = _view(rng, rng.uniform(0.5, 0.9), tilt_rad=rng.uniform(0.0, 0.6))
        obs = observe_marker(MarkerDetection(1, _corners(T_cm, rng, noise_px)), view=0, length_m=MARKER_LENGTH_M,
                             camera=SIM_CAMERA, depth_m=table_depth(T_wc, SIM_CAMERA, rng, config), config=config)
        error = geometry.log_se3(geometry.invert(obs.T_camera_marker) @ T_cm)
        chi2.append(error @ np.linalg.solve(obs.covariance, error))
    assert CHI2_MEAN_RANGE[0] <= np.mean(chi2) <= CHI2_MEAN_RANGE[1]


def test_wrong_marker_length_is_rejected_with_the_reason():
    rng = np.random.default_rng(2)
    T_wc, T_cm = _view(rng, 0.7, tilt_rad=0.3)
    result = observe_marker(MarkerDetection(4, _corners(T_cm, rng, 0.2)), view=3, length_m=0.8 * MARKER_LENGTH_M,
                            camera=SIM_CAMERA, depth_m=table_depth(T_wc, SIM_CAMERA, rng))
    assert isinstance(result, RejectedObservation)
    assert result.view == 3 and result.marker_id == 4
    assert "marker length" in result.reason


def test_marker_occluded_in_depth_is_rejected():
    """Depth shows something 10 cm above the marker, tilted: the observation is not trusted."""
    rng = np.random.default_rng(4)
    T_wc, T_cm = _view(rng, 0.7, tilt_rad=0.3)
    depth = table_depth(T_wc, SIM_CAMERA, rng)
    uv, _ = SIM_CAMERA.project(T_cm[:3, 3][None])
    u, v = np.rint(uv[0]).astype(int)
    vs, us = np.mgrid[0:SIM_CAMERA.height, 0:SIM_CAMERA.width]
    box = (np.abs(us - u) < 30) & (np.abs(vs - v) < 30)
    depth[box] = (0.5 + 0.004 * (us[box] - u)).astype(np.float32)  # a slanted occluder in front
    result = observe_marker(MarkerDetection(4, _corners(T_cm, rng, 0.2)), view=0, length_m=MARKER_LENGTH_M,
                            camera=SIM_CAMERA, depth_m=depth)
    assert isinstance(result, RejectedObservation) and "depth" in result.reason


def test_without_depth_the_observation_says_so():
    rng = np.random.default_rng(6)
    T_wc, T_cm = _view(rng, 0.6, tilt_rad=0.3)
    obs = observe_marker(MarkerDetection(2, _corners(T_cm, rng, 0.2)), view=0, length_m=MARKER_LENGTH_M,
                         camera=SIM_CAMERA, depth_m=np.zeros(SIM_CAMERA.shape, np.float32))
    assert isinstance(obs, MarkerObservation)
    assert not obs.depth_used and obs.depth_points == 0 and np.isnan(obs.normal_angle_deg)
    assert np.all(np.linalg.eigvalsh(obs.covariance) > 0)


@pytest.mark.parametrize("distortion", [(0.1, -0.2, 0.001, 0.001, 0.0)])
def test_distorted_corners_are_undistorted_before_pnp(distortion):
    import cv2
    from dataclasses import replace

    camera = replace(SIM_CAMERA, distortion=distortion)
    rng = np.random.default_rng(9)
    T_wc, T_cm = _view(rng, 0.6, tilt_rad=0.4)
    rvec = cv2.Rodrigues(T_cm[:3, :3])[0]
    uv, _ = cv2.projectPoints(marker_corners_marker(MARKER_LENGTH_M), rvec, T_cm[:3, 3], camera.K, np.array(distortion))
    obs = observe_marker(MarkerDetection(2, uv.reshape(4, 2)), view=0, length_m=MARKER_LENGTH_M, camera=camera,
                         depth_m=table_depth(T_wc, camera, None))
    assert geometry.translation_distance(obs.T_camera_marker, T_cm) < 1e-4


def test_sensor_range_cutoff_does_not_tilt_the_plane():
    """A marker straddling the sensor's 0.5 m minimum range: readings below it are dropped, so near
    the cut only noise pointing away survives; the fit must not follow that biased band. (Seen on
    the synthetic Xtion recordings: a close-up at 0.5 m was 1 deg off.) Corners get a large sigma so
    that the tilt is the depth plane's; full resolution, as there."""
    camera = PinholeCamera(640, 480, 570.3, 570.3, 319.5, 239.5)
    length = 0.06
    rng = np.random.default_rng(12)
    config = AcquisitionConfig(corner_sigma_px=3.0)
    naive = replace(config, depth_min_range_m=0.0)  # pretends the sensor has no range limit
    tilts_used, tilts_naive = [], []
    for _ in range(10):
        T_wc, T_cm = _view(rng, 0.52, tilt_rad=0.7)
        depth = table_depth(T_wc, camera, rng, config)
        depth[depth < config.depth_min_range_m] = 0.0
        uv, _ = camera.project(geometry.transform_points(T_cm, marker_corners_marker(length)))
        for cfg, out in ((config, tilts_used), (naive, tilts_naive)):
            obs = observe_marker(MarkerDetection(1, uv), view=0, length_m=length, camera=camera, depth_m=depth, config=cfg)
            if isinstance(obs, RejectedObservation):  # the biased plane can be far enough off to be refused
                assert cfg is naive
                out.append(90.0)
                continue
            error = geometry.log_se3(geometry.invert(obs.T_camera_marker) @ T_cm)
            out.append(np.degrees(np.linalg.norm(error[:2])))
    # measured: 0.10 deg with the range margin, 0.18 deg without
    assert np.median(tilts_used) < CUTOFF_IMPROVEMENT * np.median(tilts_naive)
