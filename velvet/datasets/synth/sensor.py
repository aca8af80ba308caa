"""A structured-light RGB-D sensor model (Kinect v1 / Asus Xtion class), applied to ideal renderings.

Depth (in this order):
  1. lateral noise at depth edges: pixels within ``edge_band_px`` of a depth jump take the depth of a
     neighbour displaced by N(0, lateral_sigma_px) (Nguyen et al. 2012 measured sigma_L ~ 0.8-1 px);
  2. missing data at grazing angles (beyond ``grazing_start_deg`` with a probability that rises to 1 at
     ``grazing_max_deg``), next to depth discontinuities (mixed pixels), and where the projector,
     ``baseline_m`` to the camera's right, cannot light the surface (its shadow);
  3. axial noise N(0, s) with s chosen so that, after disparity quantisation and storage in 16 bits,
     the standard deviation of the output is the model's sigma_z(z) = 0.0012 + 0.0019 (z - 0.4)^2 m
     (Nguyen et al. 2012 fitted sigma_z on quantised sensor output, so quantisation belongs to it);
  4. disparity quantisation: z = f b / d with d in steps of ``disparity_step_px``;
  5. no data outside [min_range_m, max_range_m].
Optional real-sensor errors (off by default, so default recordings are unchanged): a depth scale bias
and offset (z' = scale z + offset, applied before quantisation; real Xtion/Kinect depth is routinely
off by 0.5-2 % and a few mm) and spatially correlated axial noise (white noise smoothed by a Gaussian
of ``correlated_noise_length_px``, renormalised to unit per-pixel variance, times
``correlated_noise_sigma_factor`` sigma_z(z); block matching over ~7x7 px windows correlates
neighbouring pixels of a structured-light sensor).
Colour: exposure gain per frame, Gaussian blur (defocus/motion), additive noise, 8-bit rounding.

Randomness comes only from the ``rng`` passed in.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from ...camera import PinholeCamera

__all__ = ["SensorConfig", "axial_sigma_m", "correlated_unit_noise", "apply_depth_model", "apply_color_model", "disparity_step_m",
           "T_camera_projector", "projector_camera", "projector_shadow", "sensor_depth"]


@dataclass(frozen=True)
class SensorConfig:
    """Parameters of the sensor model (defaults: an Asus Xtion / Kinect v1 at 640x480).

    Attributes:
        enabled: False = ideal mode (exact depth, rounded to the storage unit; noiseless colour).
        axial_sigma_base_m, axial_sigma_quad_m, axial_sigma_ref_m: sigma_z(z) = base + quad (z - ref)^2,
            metres (Nguyen, Izadi, Lovell 2012, Kinect v1, angles below 60 degrees).
        lateral_sigma_px: lateral noise at depth edges, pixels (Nguyen et al.: 0.8-1 px).
        edge_band_px: how far from a depth jump lateral noise acts, pixels.
        edge_jump_m: a depth difference between neighbouring pixels above this (m) is a discontinuity.
        discontinuity_band_px: pixels this close to a discontinuity may lose their depth...
        discontinuity_drop_prob: ...with this probability (projector shadow, mixed pixels).
        grazing_start_deg, grazing_max_deg: no depth where the viewing ray and the surface normal form an
            angle above max; between start and max it is missing with a linearly rising probability.
        baseline_m: projector-camera baseline (Kinect v1 / Xtion: 7.5 cm); the projector sits at +x.
        projector_shadow: no depth where the projector's pattern is occluded (the structured-light shadow
            beside every object), when the caller renders the projector's view.
        shadow_tolerance_m, shadow_tolerance_rel: a point counts as lit when it is at most
            tol_m + tol_rel * z behind the surface the projector sees (pixel-rounding slack on slopes).
        disparity_step_px: disparity resolution (1/8 px sub-pixel matching).
        min_range_m, max_range_m: measuring range; outside it there is no depth (Xtion: 0.5-3.5 m).
        color_noise_sigma: additive colour noise, 8-bit levels.
        blur_sigma_px: (min, max) Gaussian blur sigma drawn per frame, pixels.
        exposure_gain: (min, max) multiplicative exposure change drawn per frame (log-uniform).
        depth_scale_bias: multiplicative depth error (1.0 = none; 1.01 = 1 % too far).
        depth_offset_m: additive depth error, metres (0 = none).
        correlated_noise_sigma_factor: per-pixel standard deviation of the spatially correlated axial
            noise as a multiple of sigma_z(z) (0 = none; 3 = three times the per-pixel level).
        correlated_noise_length_px: standard deviation of the Gaussian that correlates that noise,
            pixels (2 px: correlation area 4 pi 2^2 ~ 50 px, about a 7x7 block-matching window).
    """

    enabled: bool = True
    axial_sigma_base_m: float = 0.0012
    axial_sigma_quad_m: float = 0.0019
    axial_sigma_ref_m: float = 0.4
    lateral_sigma_px: float = 0.8
    edge_band_px: int = 2
    edge_jump_m: float = 0.02
    discontinuity_band_px: int = 1
    discontinuity_drop_prob: float = 0.6
    grazing_start_deg: float = 70.0
    grazing_max_deg: float = 82.0
    baseline_m: float = 0.075
    projector_shadow: bool = True
    shadow_tolerance_m: float = 0.004
    shadow_tolerance_rel: float = 0.01
    disparity_step_px: float = 0.125
    min_range_m: float = 0.5
    max_range_m: float = 3.5
    color_noise_sigma: float = 2.0
    blur_sigma_px: tuple[float, float] = (0.3, 0.8)
    exposure_gain: tuple[float, float] = (0.85, 1.15)
    depth_scale_bias: float = 1.0
    depth_offset_m: float = 0.0
    correlated_noise_sigma_factor: float = 0.0
    correlated_noise_length_px: float = 2.0


def axial_sigma_m(z_m: np.ndarray, config: SensorConfig = SensorConfig()) -> np.ndarray:
    """The model's axial standard deviation (m) at depth ``z_m`` (m)."""
    z = np.asarray(z_m, dtype=np.float64)
    return config.axial_sigma_base_m + config.axial_sigma_quad_m * (z - config.axial_sigma_ref_m) ** 2


def disparity_step_m(z_m: np.ndarray, fx: float, config: SensorConfig = SensorConfig()) -> np.ndarray:
    """Depth step (m) of one disparity quantum at depth ``z_m``: dz = z^2 step / (f b)."""
    z = np.asarray(z_m, dtype=np.float64)
    return z * z * config.disparity_step_px / (fx * config.baseline_m)


@functools.lru_cache(maxsize=4)
def _unit_rays(camera: PinholeCamera) -> np.ndarray:
    """(H, W, 3) float32 unit viewing rays through the pixel centres (cached per camera)."""
    vs, us = np.mgrid[0:camera.height, 0:camera.width]
    rays = np.stack([(us - camera.cx) / camera.fx, (vs - camera.cy) / camera.fy, np.ones(us.shape)], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    rays = rays.astype(np.float32)
    rays.setflags(write=False)
    return rays


def _discontinuities(depth: np.ndarray, jump_m: float) -> np.ndarray:
    """(H, W) bool: pixels with a 4-neighbour whose depth differs by more than ``jump_m`` (or is missing)."""
    d = np.where(depth > 0, depth, np.inf)
    edge = np.zeros(depth.shape, bool)
    with np.errstate(invalid="ignore"):
        dv = np.abs(np.diff(d, axis=0)) > jump_m
        du = np.abs(np.diff(d, axis=1)) > jump_m
    edge[1:] |= dv
    edge[:-1] |= dv
    edge[:, 1:] |= du
    edge[:, :-1] |= du
    return edge & (depth > 0)


def _dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    if radius <= 0:
        return mask
    kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    return cv2.dilate(mask.astype(np.uint8), kernel) > 0


def T_camera_projector(config: SensorConfig = SensorConfig()) -> np.ndarray:
    """(4, 4) pose of the IR projector in the (depth-registered) camera frame: ``baseline_m`` along +x."""
    T = np.eye(4)
    T[0, 3] = config.baseline_m
    return T


def projector_camera(camera: PinholeCamera, config: SensorConfig = SensorConfig()) -> PinholeCamera:
    """The projector's view as a pinhole: the camera's focal length, widened sideways so that it lights
    everything the camera sees from the minimum range on (real projectors cover the camera's field)."""
    pad = int(np.ceil(camera.fx * config.baseline_m / config.min_range_m)) + 1
    return PinholeCamera(camera.width + 2 * pad, camera.height, camera.fx, camera.fy, camera.cx + pad, camera.cy)


def projector_shadow(depth_m: np.ndarray, projector_depth_m: np.ndarray, camera: PinholeCamera,
                     projector: PinholeCamera, *, config: SensorConfig = SensorConfig()) -> np.ndarray:
    """(H, W) bool: surface points the camera sees but the projector's pattern does not reach.

    ``projector_depth_m`` is the ideal depth rendered by ``projector`` (:func:`projector_camera`) from
    :func:`T_camera_projector`. A camera pixel is in shadow when its point, seen from the projector,
    lies behind the surface the projector sees in that direction (beyond the tolerances).
    """
    h, w = depth_m.shape
    ph, pw = projector_depth_m.shape
    valid = depth_m > 0
    vs, us = np.nonzero(valid)
    z = depth_m[vs, us]
    x = (us - camera.cx) / camera.fx * z - config.baseline_m  # into the projector frame (pure translation)
    y = (vs - camera.cy) / camera.fy * z
    u_p = np.rint(projector.fx * x / z + projector.cx).astype(np.int64)
    v_p = np.rint(projector.fy * y / z + projector.cy).astype(np.int64)
    inside = (u_p >= 0) & (u_p < pw) & (v_p >= 0) & (v_p < ph)
    lit = np.zeros(z.shape, bool)
    seen = projector_depth_m[v_p[inside], u_p[inside]]
    lit[inside] = (seen > 0) & (z[inside] <= seen + config.shadow_tolerance_m + config.shadow_tolerance_rel * z[inside])
    shadow = np.zeros((h, w), bool)
    shadow[vs[~lit], us[~lit]] = True
    return shadow


def correlated_unit_noise(shape: tuple[int, int], length_px: float, rng: np.random.Generator) -> np.ndarray:
    """(H, W) float64 Gaussian noise with unit per-pixel variance, correlated by a Gaussian kernel of
    standard deviation ``length_px`` pixels (white noise smoothed, then renormalised)."""
    white = rng.normal(0.0, 1.0, shape)
    if length_px <= 0:
        return white
    smooth = cv2.GaussianBlur(white, (0, 0), sigmaX=float(length_px), sigmaY=float(length_px),
                              borderType=cv2.BORDER_REFLECT)
    # variance of white noise smoothed by a unit-sum Gaussian of sigma s: 1 / (4 pi s^2) away from borders
    return smooth * np.sqrt(4.0 * np.pi * float(length_px) ** 2)


def apply_depth_model(depth_m: np.ndarray, normals_camera: np.ndarray, camera: PinholeCamera, *,
                      config: SensorConfig, rng: np.random.Generator, depth_unit_m: float = 0.001,
                      projector_depth_m: np.ndarray | None = None,
                      projector: PinholeCamera | None = None) -> np.ndarray:
    """Sensor depth (H, W) float32 metres (0 = missing) from the ideal depth and normals.

    Args:
        depth_m: (H, W) exact depth at pixel centres, metres, 0 = nothing.
        normals_camera: (H, W, 3) unit surface normals, camera frame.
        camera: the intrinsics (fx sets the disparity quantisation).
        depth_unit_m: the storage unit the caller will round to (its variance is budgeted into sigma_z).
        projector_depth_m, projector: ideal depth rendered by the projector pinhole (:func:`projector_camera`
            at :func:`T_camera_projector`); when given (and ``config.projector_shadow``), points the
            pattern cannot reach get no depth.
    """
    depth = np.asarray(depth_m, dtype=np.float64)
    if not config.enabled:
        return depth.astype(np.float32)
    h, w = depth.shape
    valid = depth > 0
    # 1. lateral noise at edges
    edges = _discontinuities(depth, config.edge_jump_m)
    band = _dilate(edges, config.edge_band_px) & valid
    out = depth.copy()
    if band.any():
        vs, us = np.nonzero(band)
        dv = np.rint(rng.normal(0.0, config.lateral_sigma_px, vs.size)).astype(int)
        du = np.rint(rng.normal(0.0, config.lateral_sigma_px, us.size)).astype(int)
        out[vs, us] = depth[np.clip(vs + dv, 0, h - 1), np.clip(us + du, 0, w - 1)]
    valid = out > 0
    # 2. missing data: grazing angles and discontinuities
    rays = _unit_rays(camera)
    cos_angle = np.abs(np.einsum("hwc,hwc->hw", rays, np.asarray(normals_camera, np.float32)))
    angle = np.degrees(np.arccos(np.clip(cos_angle, 0.0, 1.0)))
    span = max(config.grazing_max_deg - config.grazing_start_deg, 1e-9)
    p_graze = np.clip((angle - config.grazing_start_deg) / span, 0.0, 1.0)
    drop = rng.random((h, w)) < p_graze
    near_jump = _dilate(_discontinuities(out, config.edge_jump_m), config.discontinuity_band_px)
    drop |= near_jump & (rng.random((h, w)) < config.discontinuity_drop_prob)
    if projector_depth_m is not None and projector is not None and config.projector_shadow:
        drop |= projector_shadow(depth, projector_depth_m, camera, projector, config=config)
    # 3. axial noise, budgeted so that quantisation + storage bring the total to sigma_z
    z = out[valid]
    sigma = axial_sigma_m(z, config)
    q = disparity_step_m(z, camera.fx, config)
    sigma_add = np.sqrt(np.maximum(sigma ** 2 - q ** 2 / 12.0 - depth_unit_m ** 2 / 12.0, 0.0))
    z = z + rng.normal(0.0, 1.0, z.size) * sigma_add
    if config.correlated_noise_sigma_factor > 0:  # drawn only when on: default recordings keep their stream
        field = correlated_unit_noise((h, w), config.correlated_noise_length_px, rng)
        z = z + field[valid] * config.correlated_noise_sigma_factor * sigma
    z = config.depth_scale_bias * z + config.depth_offset_m
    # 4. disparity quantisation
    fb = camera.fx * config.baseline_m
    disparity = fb / np.maximum(z, 1e-6)
    disparity = np.round(disparity / config.disparity_step_px) * config.disparity_step_px
    z = np.where(disparity > 0, fb / np.maximum(disparity, 1e-12), 0.0)
    out[valid] = z
    # 5. range
    out[(out < config.min_range_m) | (out > config.max_range_m)] = 0.0
    out[drop | ~valid] = 0.0
    return out.astype(np.float32)


def apply_color_model(color: np.ndarray, *, config: SensorConfig, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8 RGB from an ideal (H, W, 3) float colour on the 0-255 scale."""
    image = np.asarray(color, dtype=np.float32)
    if config.enabled:
        low, high = config.exposure_gain
        gain = float(np.exp(rng.uniform(np.log(low), np.log(high))))
        sigma = float(rng.uniform(*config.blur_sigma_px))
        image = image * gain
        if sigma > 0:
            image = cv2.GaussianBlur(image, (0, 0), sigma)
        image = image + rng.standard_normal(image.shape, dtype=np.float32) * np.float32(config.color_noise_sigma)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def sensor_depth(scene, camera: PinholeCamera, T_world_camera: np.ndarray, frame, *, config: SensorConfig,
                 rng: np.random.Generator, depth_unit_m: float = 0.001, near_m: float = 0.05) -> np.ndarray:
    """The sensor model applied to an ideal ``frame`` (a RenderedFrame of ``scene``), rendering the
    projector's view for its shadow when ``config.projector_shadow``."""
    projector_depth, projector = None, None
    if config.enabled and config.projector_shadow:
        from .scene import render_labels  # scene imports nothing from here; a local import keeps it so

        projector = projector_camera(camera, config)
        _, projector_depth = render_labels(scene, projector, T_world_camera @ T_camera_projector(config),
                                           near_m=near_m)
    return apply_depth_model(frame.depth_m, frame.normals_camera, camera, config=config, rng=rng,
                             depth_unit_m=depth_unit_m, projector_depth_m=projector_depth, projector=projector)
