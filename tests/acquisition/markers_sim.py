"""Simulate-then-recover helpers: known marker and camera poses, rendered corners and depth.

Markers lie on a table (world z = 0, z up) with random yaw; cameras look down at the table from
0.45-0.9 m. Corner observations are the PinholeCamera projections of the true corners plus Gaussian
pixel noise; the depth image is the table plane (which every marker lies on) ray-cast per pixel, plus
the axial noise model sigma_z(z) and millimetre quantisation.
"""

from __future__ import annotations

import numpy as np

from velvet import geometry
from velvet.acquisition.config import AcquisitionConfig
from velvet.acquisition.detection import MarkerDetection
from velvet.acquisition.observation import MarkerObservation, marker_corners_marker, observe_marker
from velvet.camera import PinholeCamera

#: A small camera keeps tests fast; the focal length is that of a 640x480 Kinect at half size.
SIM_CAMERA = PinholeCamera(320, 240, 262.5, 262.5, 159.5, 119.5)
MARKER_LENGTH_M = 0.05
#: Corner noise of sub-pixel ArUco corners on sharp renders, px.
CORNER_NOISE_PX = 0.15


def marker_layout(n_markers: int, rng: np.random.Generator, *, spacing_m: float = 0.12) -> dict[int, np.ndarray]:
    """T_world_marker of n markers on a grid on the table (z = 0), random yaw, small jitter."""
    side = int(np.ceil(np.sqrt(n_markers)))
    out = {}
    for k in range(n_markers):
        x, y = (k % side - (side - 1) / 2) * spacing_m, (k // side - (side - 1) / 2) * spacing_m
        jitter = rng.uniform(-0.02, 0.02, size=2)
        out[k] = geometry.from_rotvec([0.0, 0.0, rng.uniform(-np.pi, np.pi)], [x + jitter[0], y + jitter[1], 0.0])
    return out


def camera_poses(n_views: int, rng: np.random.Generator, *, radius_m: float = 0.35) -> list[np.ndarray]:
    """T_world_camera of cameras on a ring above the table, looking at points near the centre."""
    out = []
    for k in range(n_views):
        angle = 2 * np.pi * k / n_views + rng.uniform(-0.1, 0.1)
        height = rng.uniform(0.45, 0.7)
        eye = np.array([radius_m * np.cos(angle), radius_m * np.sin(angle), height])
        target = np.append(rng.uniform(-0.08, 0.08, size=2), 0.0)
        out.append(geometry.look_at(eye, target, up=(0.0, 0.0, 1.0)))
    return out


def table_depth(T_world_camera: np.ndarray, camera: PinholeCamera, rng: np.random.Generator | None,
                config: AcquisitionConfig = AcquisitionConfig()) -> np.ndarray:
    """(H, W) float32 depth of the table plane z = 0, noisy (sigma_z(z), mm quantisation) if rng is given."""
    vs, us = np.mgrid[0:camera.height, 0:camera.width]
    rays_camera = np.stack([(us - camera.cx) / camera.fx, (vs - camera.cy) / camera.fy, np.ones(us.shape)], axis=-1)
    R, t = T_world_camera[:3, :3], T_world_camera[:3, 3]
    rays_world_z = rays_camera @ R[2]
    with np.errstate(divide="ignore"):
        z = -t[2] / rays_world_z
    z[~np.isfinite(z) | (z <= 0)] = 0.0
    if rng is not None:
        z = z + rng.normal(size=z.shape) * config.depth_sigma_m(z) * (z > 0)
        z = np.round(z * 1000.0) / 1000.0
    return z.astype(np.float32)


def simulate_observations(markers: dict[int, np.ndarray], cameras: list[np.ndarray], rng: np.random.Generator, *,
                          camera: PinholeCamera = SIM_CAMERA, config: AcquisitionConfig = AcquisitionConfig(),
                          corner_noise_px: float = CORNER_NOISE_PX, depth: bool = True,
                          overrides: dict | None = None) -> list[MarkerObservation]:
    """Observations of every marker fully inside every view, via the real observation model.

    ``overrides`` maps (view, marker_id) -> a substitute T_world_marker for that one observation (a
    moved marker or a misread id), or -> int: observe that marker under another id.
    """
    overrides = overrides or {}
    out = []
    for view, T_wc in enumerate(cameras):
        depth_m = table_depth(T_wc, camera, rng, config) if depth else None
        T_cw = geometry.invert(T_wc)
        for marker_id, T_wm in markers.items():
            override = overrides.get((view, marker_id))
            observed_id = marker_id
            if isinstance(override, int):
                observed_id = override
            elif override is not None:
                T_wm = override
            corners = geometry.transform_points(T_cw @ T_wm, marker_corners_marker(MARKER_LENGTH_M))
            uv, z = camera.project(corners)
            margin = 2.0
            if np.any(z <= 0) or np.any(uv < margin) or np.any(uv[:, 0] > camera.width - 1 - margin) \
                    or np.any(uv[:, 1] > camera.height - 1 - margin):
                continue
            uv = uv + rng.normal(scale=corner_noise_px, size=uv.shape)
            obs = observe_marker(MarkerDetection(observed_id, uv), view=view, length_m=MARKER_LENGTH_M,
                                 camera=camera, depth_m=depth_m, config=config)
            if isinstance(obs, MarkerObservation):
                out.append(obs)
    return out


def aligned_errors(estimated: dict[int, np.ndarray], truth: dict[int, np.ndarray], T_truth_estimated: np.ndarray):
    """(position errors m, rotation errors rad) of estimated poses mapped into the truth frame."""
    pos, rot = [], []
    for key, T in estimated.items():
        T_true = truth[key]
        T_est = T_truth_estimated @ T
        pos.append(geometry.translation_distance(T_est, T_true))
        rot.append(geometry.rotation_distance(T_est, T_true))
    return np.array(pos), np.array(rot)


def add_depth_errors(root, *, scale: float = 1.0, offset_m: float = 0.0, correlated: float = 0.0,
                     rng: np.random.Generator | None = None) -> None:
    """Give the stored depth of the recording at ``root`` a real sensor's errors, in place: scale
    bias, offset and spatially correlated noise of ``correlated`` x sigma_z(z) per pixel (what the
    synth sensor options do, applied to an existing recording so that variants need no render)."""
    import cv2

    from velvet.datasets import open_dataset
    from velvet.datasets.synth.sensor import SensorConfig, axial_sigma_m, correlated_unit_noise

    ds = open_dataset(root)
    rng = rng or np.random.default_rng(0)
    for i in range(len(ds)):
        z = ds.read_depth(i).astype(np.float64)
        valid = z > 0
        if correlated:
            z = z + correlated * axial_sigma_m(z) * correlated_unit_noise(z.shape, SensorConfig().correlated_noise_length_px,
                                                                          rng)
        z = np.where(valid, scale * z + offset_m, 0.0)
        cv2.imwrite(str(ds.depth_path(i)), np.round(z * ds.depth_scale).astype(np.uint16))
