"""Analytic test scenes: exact depth images of spheres, boxes and a table plane by ray casting.

Depth is along the optical axis (metres, 0 = no hit), as a perfect RGB-D camera would deliver it.
"""

from __future__ import annotations

import numpy as np

from velvet import geometry
from velvet.camera import PinholeCamera


def small_camera(width: int = 160, height: int = 120) -> PinholeCamera:
    """A 160x120 camera with the field of view of a Kinect-class sensor (fx = 525 at 640x480, scaled)."""
    return PinholeCamera(640, 480, 525.0, 525.0, 319.5, 239.5).scaled(width, height)


def ray_directions_camera(camera: PinholeCamera) -> np.ndarray:
    """(H, W, 3) rays with unit z component in the camera frame."""
    v, u = np.mgrid[0:camera.height, 0:camera.width].astype(np.float64)
    return np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], axis=-1)


def render_depth(camera: PinholeCamera, T_world_camera: np.ndarray, *, spheres=(), boxes=(), plane_z=None
                 ) -> np.ndarray:
    """Exact depth (H, W) float32 of spheres [(centre (3,), radius)], axis-aligned boxes [(min, max)] and an
    optional horizontal plane z = plane_z (world frame), seen from ``T_world_camera``."""
    rays_c = ray_directions_camera(camera).reshape(-1, 3)
    R, o = T_world_camera[:3, :3], T_world_camera[:3, 3]
    d = rays_c @ R.T  # world direction per unit camera depth
    best = np.full(len(d), np.inf)
    for centre, radius in spheres:
        oc = o - np.asarray(centre)
        a = np.einsum("ij,ij->i", d, d)
        b = 2 * d @ oc
        c = oc @ oc - radius**2
        disc = b * b - 4 * a * c
        ok = disc >= 0
        s = np.where(ok, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
        s = np.where(s > 0, s, np.inf)
        best = np.minimum(best, s)
    for lo, hi in boxes:
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo - o) / d
            t2 = (hi - o) / d
        tn = np.nanmax(np.minimum(t1, t2), axis=1)
        tf = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (tn <= tf) & (tn > 0)
        best = np.minimum(best, np.where(hit, tn, np.inf))
    if plane_z is not None:
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (plane_z - o[2]) / d[:, 2]
        best = np.minimum(best, np.where(s > 0, s, np.inf))
    depth = np.where(np.isfinite(best), best, 0.0)  # parameter s is the camera depth (rays have z = 1)
    return depth.reshape(camera.height, camera.width).astype(np.float32)


def orbit_poses(target, *, radius: float, elevations_deg, count: int, phase_deg: float = 0.0) -> np.ndarray:
    """(N, 4, 4) T_world_camera looking at ``target`` from a ring (or rings) around it."""
    poses = []
    for elevation in np.deg2rad(np.atleast_1d(elevations_deg)):
        for azimuth in np.deg2rad(phase_deg) + np.linspace(0, 2 * np.pi, count, endpoint=False):
            eye = np.asarray(target) + radius * np.array([np.cos(elevation) * np.cos(azimuth),
                                                          np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
            poses.append(geometry.look_at(eye, target))
    return np.stack(poses)
