"""Depth self-calibration and depth-noise estimation from the markers of one recording.

Depth scale and offset
----------------------
A marker of known side L seen at range z spans f L / z pixels, so its corners alone give its range
(IPPE on the edge-fitted corners, velvet.acquisition.edges: unbiased by blur to ~0.01 %, 0.12 %
per observation on the synthetic Xtion renders). The depth image gives the range of the same point
as the depth plane's z along the ray through the marker centre. The sensor model is

    measured depth = scale * true depth + offset,

so size range r_s and depth range r_d of one observation satisfy r_s = (r_d - offset) / scale plus
the size noise (relative, sigma ~ k r_d). r_s is regressed on r_d (the depth range, a plane over
hundreds of pixels, is the precise variable) by iteratively reweighted least squares with a Huber
kernel on the relative residuals, scale from their MAD; the parameter covariance is the weighted
LS covariance times the residual variance. A marker whose printed size differs from markers.json
has residuals that agree among themselves: :func:`marker_size_check` names it with the length its
observations imply. A per-pixel-radius term is tested for (:func:`radial_term_test`: estimate,
standard error, significance, warned about when significant) but not applied: the synthetic sensor
has none and no real recording here shows one to validate such a correction with. Only markers of
at least CALIBRATION_MIN_SIDE_PX enter the regression (smaller ones' edge sizes are biased), and
the offset only when it is significant.

Depth noise is also judged by the tilt: the corners-only pose's tilt and the depth plane's are two
independent measurements of one tilt, so the factor on the plane's covariance that makes their
differences chi-square(2) (median) is the information the plane really has
(:func:`tilt_information_factor`).

Depth noise
-----------
Per observation, the depth samples over the marker (the grid of the observation model) are fitted
by a plane with MAD-based gating, and the residuals normalised by the model sigma_z(z). Their
robust variance v says how much the per-pixel noise exceeds the model; the sums over b x b blocks
of the grid (b = a quarter of the grid) say how much neighbouring samples are correlated: for
independent samples E[(sum of a block)^2] = E[sum of squares], for correlated ones the ratio is the
variance inflation of block means, which the plane fit over the whole marker inherits. Pooled over
the recording they give the sigma scale sqrt(median v) and the correlation factor.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, replace
from typing import Sequence

import cv2
import numpy as np

from ..camera import PinholeCamera
from .config import AcquisitionConfig

log = logging.getLogger(__name__)

__all__ = ["DepthCorrection", "DepthCorrectedDataset", "corrected_dataset", "load_depth_correction", "DepthNoiseEstimate", "depth_noise_statistics", "estimate_depth_correction",
           "estimate_depth_noise", "noise_adjusted_config", "marker_size_check", "IDENTITY_CORRECTION"]

#: Huber threshold on the normalised residuals (95 % efficiency at the Gaussian).
HUBER_K = 1.345
#: MAD -> standard deviation for Gaussian data.
MAD_TO_SIGMA = 1.4826
#: IRLS rounds of the robust regression (it settles in 3-5).
IRLS_ROUNDS = 10
#: Depth samples over one marker needed for its noise statistics.
NOISE_MIN_SAMPLES = 32
#: Residuals beyond this many robust sigmas are holes, edges or occluders, not noise.
NOISE_GATE_SIGMAS = 3.5
#: Plane refits of the noise statistics (gating settles in 2-3).
NOISE_FIT_ROUNDS = 3
#: Blocks per grid side of the correlation statistic, and the least samples per block.
NOISE_BLOCKS_PER_SIDE = 4
NOISE_MIN_BLOCK_SIDE = 3
#: Range of the estimated sigma scale that is used (outside: clipped, and logged).
SIGMA_SCALE_RANGE = (0.5, 10.0)
#: The offset is fitted only when it is this many standard errors from 0 (else scale alone). 3 left
#: a -5 mm offset unfitted at 2.8 sigma on a 24-view recording (x0.98, 3x correlated noise): the scale
#: then took it (0.972) and the map was 0.79 mm off, 0.24 mm with the offset fitted.
OFFSET_SIGNIFICANCE_SIGMAS = 2.0
#: Markers whose shortest image side is under this many pixels are not used for the calibration:
#: their edge-fitted size range is biased (synthetic renders: +0.056 % at 30-35 px, +0.034 % at
#: 35-40 px, under 0.01 % from 40 px on), which the 98 % scale/offset correlation turns into ~1 mm of
#: offset (30 px: +5 mm estimated +5.9; 40 px: +4.8) ...
CALIBRATION_MIN_SIDE_PX = 40.0
#: ... unless too few are that large: then down to this size (and the report says so).
CALIBRATION_FALLBACK_MIN_SIDE_PX = 20.0
#: A radial depth term is reported as significant only if it also changes the range by this much
#: (relative) at the widest image radius seen: 4x the edge-size bias measured on the renders.
RADIAL_MIN_RELATIVE_EFFECT = 0.002
#: Systematic relative error of the edge-fitted sizes (markers >= 40 px on the synthetic renders:
#: the nominal 60-view recordings gave scales 0.9996 / 0.9997 +- 0.0001): added to the scale's
#: variance, and the scale left at 1 within 3 such sigmas (with no significant offset).
SIZE_SYSTEMATIC_RELATIVE = 0.0003
#: Rounds of the search for markers of another size than the rest.
OFF_SIZE_ROUNDS = 3
#: Observations whose depth range is this close to the sensor's range limits are not used (m).
RANGE_LIMIT_MARGIN_M = 0.05
#: Median of chi-square with 2 degrees of freedom (2 ln 2).
CHI2_2DOF_MEDIAN = 2.0 * np.log(2.0)
#: Search range and steps of the tilt information factor.
TILT_FACTOR_RANGE = (0.25, 4000.0)
TILT_BISECTION_STEPS = 30
#: Observations needed for a noise estimate.
NOISE_MIN_OBSERVATIONS = 5
#: A marker's size is flagged when its implied length is this many standard errors off and ...
SIZE_CHECK_SIGMAS = 5.0
#: ... at least this far off, relative (printing and measuring a marker is good to ~0.5 %).
SIZE_CHECK_MIN_RELATIVE = 0.01
#: ... from at least this many observations.
SIZE_CHECK_MIN_VIEWS = 3


@dataclass(frozen=True)
class DepthCorrection:
    """The depth error of a recording, measured = scale * true + offset, and its inverse.

    Attributes:
        scale: multiplicative depth error (1.01: depth 1 % too far).
        offset_m: additive depth error, metres.
        scale_sigma, offset_sigma_m: standard errors of the two.
        correlation: correlation coefficient of the two estimates.
        observations: observations the estimate is made from (after the robust weighting, the ones
            with full weight are most of them).
        residual_relative_sigma: robust standard deviation of the relative size residuals (at 1 m).
        offset_fitted: False when the offset was not significant (|offset| under
            OFFSET_SIGNIFICANCE_SIGMAS standard errors) and the scale was fitted alone (offset 0).
        excluded_marker_ids: markers left out because their size disagrees with the others'
            (a wrong length in markers.json; the size check then names them).
        min_side_px: the smallest marker image side used (CALIBRATION_MIN_SIDE_PX, or the fallback
            when too few markers were that large: expect a range bias of ~0.05 % then).
        applied: whether the correction was applied to the depth (False: estimated and reported only).
    """

    scale: float = 1.0
    offset_m: float = 0.0
    scale_sigma: float = 0.0
    offset_sigma_m: float = 0.0
    correlation: float = 0.0
    observations: int = 0
    residual_relative_sigma: float = 0.0
    offset_fitted: bool = True
    excluded_marker_ids: tuple[int, ...] = ()
    min_side_px: float = CALIBRATION_MIN_SIDE_PX
    applied: bool = False

    def apply(self, depth_m: np.ndarray) -> np.ndarray:
        """(H, W) corrected depth (measured - offset) / scale in metres; 0 and NaN (no depth) kept as 0."""
        depth = np.asarray(depth_m)
        out = (depth.astype(np.float64) - self.offset_m) / self.scale
        valid = np.isfinite(depth) & (depth > 0)
        out = np.where(valid & (out > 0), out, 0.0)
        return out.astype(depth.dtype if np.issubdtype(depth.dtype, np.floating) else np.float32)

    @property
    def is_identity(self) -> bool:
        return self.scale == 1.0 and self.offset_m == 0.0

    def describe(self) -> str:
        offset = (f"offset {self.offset_m * 1000:+.2f} +- {self.offset_sigma_m * 1000:.2f} mm" if self.offset_fitted
                  else "offset 0 (not significant)")
        return f"depth scale {self.scale:.4f} +- {self.scale_sigma:.4f}, {offset} (from {self.observations} marker observations)"

    def to_dict(self) -> dict:
        return asdict(self)


IDENTITY_CORRECTION = DepthCorrection()


class DepthCorrectedDataset:
    """A dataset whose depth reads through a DepthCorrection (``read_depth`` and frames); every
    other attribute is the wrapped dataset's. What ``velvet scan`` / ``velvet fuse`` integrate, so
    the mesh is fused with the depth the marker poses were computed with."""

    def __init__(self, dataset, correction: DepthCorrection) -> None:
        self._dataset = dataset
        self._correction = correction

    @property
    def depth_correction(self) -> DepthCorrection:
        return self._correction

    def read_depth(self, index: int) -> np.ndarray:
        return self._correction.apply(self._dataset.read_depth(index))

    def __len__(self) -> int:
        return len(self._dataset)

    def __getitem__(self, index: int):
        frame = self._dataset[index]
        return replace(frame, depth_m=self._correction.apply(frame.depth_m))

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def __getattr__(self, name: str):
        return getattr(self._dataset, name)


def corrected_dataset(dataset, correction: DepthCorrection | None):
    """``dataset`` reading corrected depth, or ``dataset`` itself without an applied correction."""
    if correction is None or not correction.applied or correction.is_identity:
        return dataset
    return DepthCorrectedDataset(dataset, correction)


def load_depth_correction(path) -> DepthCorrection:
    """The depth correction of a ``velvet markers`` report (or registration report, or a scan
    report), or of a JSON object {"scale": s, "offset_m": o}; raises ConfigError naming the file."""
    from ..errors import ConfigError
    from ..fileio import read_json_file

    data = read_json_file(path, missing="depth correction file not found (give the report `velvet markers` wrote)")
    found = None
    for candidate in (data.get("registration", {}) if isinstance(data, dict) else {}, data):
        if isinstance(candidate, dict) and isinstance(candidate.get("depth_calibration"), dict):
            found = candidate["depth_calibration"].get("depth_correction")
            break
    if found is None and isinstance(data, dict) and "scale" in data:
        found = data
    if not isinstance(found, dict) or "scale" not in found:
        raise ConfigError(f"{path}: no depth correction in it (expected a velvet markers report with "
                          "depth_calibration.depth_correction, or {\"scale\": ..., \"offset_m\": ...})")
    known = {f for f in DepthCorrection.__dataclass_fields__}
    try:
        values = {k: v for k, v in found.items() if k in known}
        if "excluded_marker_ids" in values:
            values["excluded_marker_ids"] = tuple(values["excluded_marker_ids"])
        correction = DepthCorrection(**values)
        scale, offset = float(correction.scale), float(correction.offset_m)
    except (TypeError, ValueError) as error:
        raise ConfigError(f"{path}: malformed depth correction ({error})") from None
    if not (np.isfinite(scale) and scale > 0 and np.isfinite(offset)):
        raise ConfigError(f"{path}: depth correction scale {scale} / offset {offset} m is not usable")
    return replace(correction, applied=bool(found.get("applied", True)))


@dataclass(frozen=True)
class DepthNoiseEstimate:
    """How the recording's depth noise compares with the model sigma_z(z).

    Attributes:
        sigma_scale: per-pixel noise standard deviation over sigma_z(z) (robust, median over markers).
        correlation_factor: variance inflation of block sums of neighbouring samples (1 = independent).
        observations: markers it is pooled from.
        tilt_factor: the factor on the configured depth-plane covariance that makes the depth tilts
            consistent with the corners-only tilts (chi-square), or None: what the plane fit over a
            whole marker really loses to correlated noise, including correlations longer than the
            blocks of correlation_factor.
    """

    sigma_scale: float
    correlation_factor: float
    observations: int
    tilt_factor: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)


def _sigma_z(z: np.ndarray, config: AcquisitionConfig) -> np.ndarray:
    return config.depth_sigma_m(z)


def _grid_size(corners_px: np.ndarray, config: AcquisitionConfig) -> int:
    sides = np.linalg.norm(np.roll(corners_px, -1, axis=0) - corners_px, axis=1)
    return int(min(max(np.floor(sides.min() * config.depth_sample_fraction), 4), config.depth_grid_max))


def depth_noise_statistics(corners_px: np.ndarray, length_m: float, depth_m: np.ndarray, camera: PinholeCamera,
                           config: AcquisitionConfig) -> tuple[float, float, float] | None:
    """(robust residual variance over sigma_z^2, sum over blocks of (block sum)^2, sum over blocks of
    the sum of squares) of the depth samples over one marker (module docstring), or None.

    corners_px: (4, 2) undistorted corners; depth_m: (H, W) metres, 0/NaN = none.
    """
    n = _grid_size(corners_px, config)
    half = 0.5 * length_m * config.depth_sample_fraction
    obj = np.array([[-0.5, 0.5], [0.5, 0.5], [0.5, -0.5], [-0.5, -0.5]], np.float32) * np.float32(length_m)
    H = cv2.getPerspectiveTransform(obj, np.asarray(corners_px, dtype=np.float32))
    g = np.linspace(-half, half, n)
    gx, gy = np.meshgrid(g, g)  # rows follow the marker's y, columns its x
    pts = np.stack([gx.ravel(), gy.ravel(), np.ones(n * n)], axis=1) @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.floor(pts[:, 0] / pts[:, 2] + 0.5)
        v = np.floor(pts[:, 1] / pts[:, 2] + 0.5)
    height, width = depth_m.shape
    inside = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    z = np.zeros(n * n)
    z[inside] = depth_m[v[inside].astype(np.int64), u[inside].astype(np.int64)]
    valid = np.isfinite(z) & (z > 0)
    if valid.sum() < NOISE_MIN_SAMPLES:
        return None
    rays = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones(n * n)], axis=1)
    sigma = np.where(valid, _sigma_z(np.where(valid, z, 1.0), config), 1.0)
    keep = valid.copy()
    residual = np.zeros(n * n)
    scale = 1.0
    for _ in range(NOISE_FIT_ROUNDS + 1):
        if keep.sum() < NOISE_MIN_SAMPLES:
            return None
        w = (z[keep] ** 2 / sigma[keep]) ** 2  # sigma(1/z) = sigma_z / z^2
        A = rays[keep]
        try:
            p = np.linalg.solve(A.T @ (A * w[:, None]), A.T @ (w / z[keep]))
        except np.linalg.LinAlgError:
            return None
        with np.errstate(divide="ignore", invalid="ignore"):
            predicted = 1.0 / (rays @ p)
        residual = np.where(valid, (z - predicted) / sigma, 0.0)
        r = residual[keep]
        scale = MAD_TO_SIGMA * _median(np.abs(r - _median(r)))
        if not np.isfinite(scale) or scale <= 0:
            return None
        keep = valid & np.isfinite(residual) & (np.abs(residual) <= NOISE_GATE_SIGMAS * scale)
    e = np.where(keep, residual, 0.0).reshape(n, n)
    k = keep.reshape(n, n)
    b = max(NOISE_MIN_BLOCK_SIDE, n // NOISE_BLOCKS_PER_SIDE)
    m = n // b  # whole b x b blocks per side; a remainder strip is left out
    blocks = e[:m * b, :m * b].reshape(m, b, m, b)
    used = k[:m * b, :m * b].reshape(m, b, m, b).sum(axis=(1, 3)) >= 0.5 * b * b  # mostly valid blocks
    sum_block_sq = float(np.sum(blocks.sum(axis=(1, 3))[used] ** 2))
    sum_sq = float(np.sum((blocks ** 2).sum(axis=(1, 3))[used]))
    if sum_sq <= 0:
        return None
    return scale ** 2, sum_block_sq, sum_sq


def _median(x: np.ndarray) -> float:
    """Median of a non-empty 1-D array (np.median's result; its per-call overhead was most of the
    noise statistics' time on marker-sized samples)."""
    half = len(x) // 2
    if len(x) % 2:
        return float(np.partition(x, half)[half])
    part = np.partition(x, (half - 1, half))
    return 0.5 * float(part[half - 1] + part[half])


def estimate_depth_noise(observations: Sequence) -> DepthNoiseEstimate | None:
    """Pool the per-observation depth-noise statistics (MarkerObservation.depth_noise) of a recording."""
    stats = np.array([o.depth_noise for o in observations if o.depth_noise is not None])
    if len(stats) < NOISE_MIN_OBSERVATIONS:
        return None
    sigma_scale = float(np.sqrt(np.median(stats[:, 0])))
    correlation = float(stats[:, 1].sum() / stats[:, 2].sum())
    tilt = tilt_information_factor([o.tilt_check for o in observations if o.tilt_check is not None])
    return DepthNoiseEstimate(sigma_scale, correlation, int(len(stats)), tilt_factor=tilt)


def tilt_information_factor(checks: Sequence) -> float | None:
    """The factor k on the depth plane's tilt covariance (as the config models it) that makes the
    corners-only tilts agree with the depth tilts as chi-square(2) says: median of
    delta^T (C + k D)^-1 delta = the chi-square(2) median (robust to flips and occluders).
    None with too few checks; k is searched in TILT_FACTOR_RANGE (log bisection)."""
    if len(checks) < NOISE_MIN_OBSERVATIONS:
        return None
    deltas = np.array([c[0] for c in checks])
    corner = np.array([c[1] for c in checks])
    depth = np.array([c[2] for c in checks])

    def median_chi2(k):
        cov = corner + k * depth
        return float(np.median(np.einsum("ni,ni->n", deltas, np.linalg.solve(cov, deltas[:, :, None])[:, :, 0])))

    lo, hi = TILT_FACTOR_RANGE
    if median_chi2(lo) <= CHI2_2DOF_MEDIAN:
        return lo
    if median_chi2(hi) >= CHI2_2DOF_MEDIAN:
        return hi
    for _ in range(TILT_BISECTION_STEPS):
        mid = np.sqrt(lo * hi)
        if median_chi2(mid) > CHI2_2DOF_MEDIAN:
            lo = mid
        else:
            hi = mid
    return float(np.sqrt(lo * hi))


def noise_adjusted_config(config: AcquisitionConfig, noise: DepthNoiseEstimate | None) -> AcquisitionConfig:
    """The config with sigma_z scaled by the estimate and depth_correlation_factor replaced by it
    (never below 1: fewer than independent samples is not a thing the plane fit may assume)."""
    if noise is None:
        return config
    scale = float(np.clip(noise.sigma_scale, *SIGMA_SCALE_RANGE))
    if scale != noise.sigma_scale:
        log.warning("estimated depth sigma scale %.2f clipped to %.2f", noise.sigma_scale, scale)
    factor = noise.correlation_factor
    if noise.tilt_factor is not None:
        # the tilt test measures the whole inflation against the configured model: split it into the
        # sigma scale (already applied through sigma_z) and the rest, and keep the larger evidence
        factor = max(factor, noise.tilt_factor * config.depth_correlation_factor / scale ** 2)
    return replace(config, depth_sigma_constant_m=config.depth_sigma_constant_m * scale,
                   depth_sigma_quadratic_m_per_m2=config.depth_sigma_quadratic_m_per_m2 * scale,
                   depth_correlation_factor=max(1.0, factor))


def _side_of(obs) -> float:
    """Shortest image side (px) of an observation (MarkerObservation) or a rejected one."""
    if hasattr(obs, "corners_px"):
        c = obs.corners_px
        return float(np.min(np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)))
    return float(obs.side_px)


def _ranges(observations: Sequence, config: AcquisitionConfig, *, min_side_px: float = CALIBRATION_MIN_SIDE_PX
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    # near the sensor's minimum range the plane is fitted to the far part of the marker only
    # (extrapolated to the centre: +1.5 % on the synthetic Xtion below 0.5 m), so those are left out
    near = config.depth_min_range_m + RANGE_LIMIT_MARGIN_M
    far = config.depth_max_range_m - RANGE_LIMIT_MARGIN_M
    rows = [(o.size_range_m, o.depth_range_m, o.marker_id, o) for o in observations
            if np.isfinite(o.size_range_m) and np.isfinite(o.depth_range_m) and near <= o.depth_range_m <= far
            and _side_of(o) >= min_side_px]
    if not rows:
        return np.zeros(0), np.zeros(0), np.zeros(0, np.int64), []
    size, depth, ids, obs = zip(*rows)
    return np.array(size), np.array(depth), np.array(ids), list(obs)


def _robust_line(x: np.ndarray, y: np.ndarray, *, intercept: bool = True):
    """Huber IRLS of y = a + b x (a = 0 without ``intercept``) with errors sigma ~ x^2 (a relative
    size error ~ 1 / pixel size ~ x); returns (a, b, cov (2, 2), sigma of the relative residual at
    x = 1 m, weights)."""
    if not intercept:
        a, b, cov, scale, w = _robust_line_through_origin(x, y)
        return a, b, cov, scale, w
    A = np.column_stack([np.ones_like(x), x])
    base = 1.0 / x ** 4
    w = base.copy()
    beta = np.zeros(2)
    scale = 1.0
    for _ in range(IRLS_ROUNDS):
        beta = np.linalg.solve(A.T @ (A * w[:, None]), A.T @ (w * y))
        rel = (y - A @ beta) / x ** 2
        scale = MAD_TO_SIGMA * float(np.median(np.abs(rel - np.median(rel))))
        scale = max(scale, 1e-9)
        t = np.abs(rel) / scale
        w = base * np.where(t <= HUBER_K, 1.0, HUBER_K / np.maximum(t, 1e-12))
    info = A.T @ (A * w[:, None])
    cov = np.linalg.inv(info) * scale ** 2
    return beta[0], beta[1], cov, scale, w / base


def _robust_line_through_origin(x: np.ndarray, y: np.ndarray):
    base = 1.0 / x ** 4
    w = base.copy()
    b, scale = 1.0, 1.0
    for _ in range(IRLS_ROUNDS):
        b = float(np.sum(w * x * y) / np.sum(w * x * x))
        rel = (y - b * x) / x ** 2
        scale = max(MAD_TO_SIGMA * float(np.median(np.abs(rel - np.median(rel)))), 1e-9)
        t = np.abs(rel) / scale
        w = base * np.where(t <= HUBER_K, 1.0, HUBER_K / np.maximum(t, 1e-12))
    cov = np.zeros((2, 2))
    cov[1, 1] = scale ** 2 / float(np.sum(w * x * x))
    return 0.0, b, cov, scale, w / base


def _off_size_markers(size: np.ndarray, depth: np.ndarray, ids: np.ndarray) -> set[int]:
    """Marker ids whose observations agree among themselves on a size different from the others'
    (a wrong length in markers.json): left out of the calibration, so that one misprinted or
    mis-measured marker cannot pass its error on to the depth of the whole recording. Scale-only
    fits (robust, and the offset cannot bend around a marker), at most half of the markers."""
    excluded: set[int] = set()
    markers = sorted(set(ids.tolist()))
    for _ in range(OFF_SIZE_ROUNDS):
        keep = ~np.isin(ids, sorted(excluded))
        _a, b, _cov, _scale, _w = _robust_line(depth[keep], size[keep], intercept=False)
        ratio = size / (b * depth) - 1.0  # relative size error of each observation
        spread = MAD_TO_SIGMA * float(np.median(np.abs(ratio[keep] - np.median(ratio[keep]))))
        found = set()
        for m in markers:
            r = ratio[ids == m]
            if len(r) >= SIZE_CHECK_MIN_VIEWS and abs(float(np.median(r))) > max(
                    SIZE_CHECK_SIGMAS * 1.2533 * spread / np.sqrt(len(r)), SIZE_CHECK_MIN_RELATIVE):
                found.add(m)
        if len(found) > len(markers) // 2 or found == excluded:
            break
        excluded = found
    return excluded


def radial_term_test(observations: Sequence, correction: DepthCorrection, config: AcquisitionConfig,
                     camera: PinholeCamera) -> dict | None:
    """Does the data support a per-pixel-radius depth term? measured = scale z + offset + k rho^2 z
    (rho the normalised image radius of the marker centre): fits k on the residuals of the applied
    correction (weighted as the calibration) and reports it with its standard error and whether it
    is significant (OFFSET_SIGNIFICANCE_SIGMAS). Not applied: no recording available here shows
    such a term to validate a correction with; a significant one is logged for the user."""
    rows = [(o.size_range_m, o.depth_range_m, o.corners_px.mean(axis=0)) for o in observations
            if hasattr(o, "corners_px") and np.isfinite(o.size_range_m) and np.isfinite(o.depth_range_m)
            and _side_of(o) >= correction.min_side_px]
    if len(rows) < config.depth_calibration_min_observations:
        return None
    size = np.array([r[0] for r in rows])
    depth = np.array([r[1] for r in rows])
    centre = np.array([r[2] for r in rows])
    rho2 = ((centre[:, 0] - camera.cx) / camera.fx) ** 2 + ((centre[:, 1] - camera.cy) / camera.fy) ** 2
    predicted = correction.scale * size + correction.offset_m  # measured depth the correction expects
    residual = depth - predicted
    regressor = correction.scale * rho2 * size
    w = 1.0 / depth ** 4
    k = float(np.sum(w * regressor * residual) / np.sum(w * regressor ** 2))
    rel = (residual - k * regressor) / depth ** 2
    sigma = MAD_TO_SIGMA * float(np.median(np.abs(rel - np.median(rel))))
    k_sigma = float(sigma / np.sqrt(np.sum(w * regressor ** 2)))
    # significant statistically and in size: the synthetic renders, which have no radial term, show
    # 3-8 sigma "terms" of ~0.05 % of range at the image border (the small markers' edge bias)
    significant = bool(abs(k) > OFFSET_SIGNIFICANCE_SIGMAS * k_sigma
                       and abs(k) * float(rho2.max()) > RADIAL_MIN_RELATIVE_EFFECT)
    return {"k_per_rho2": k, "k_sigma": k_sigma, "significant": significant, "observations": len(rows),
            "rho2_max": float(rho2.max()), "applied": False}


def estimate_depth_correction(observations: Sequence, config: AcquisitionConfig) -> DepthCorrection | None:
    """Depth scale and offset of a recording from its observations (module docstring); None when too
    few observations have both a size range and a depth range, or they span too little range."""
    # markers of another size are found on every usable observation (more markers, a clearer
    # majority; a wrong length is >= 1 %, far above the small markers' bias), then left out
    all_size, all_depth, all_ids, _obs = _ranges(observations, config, min_side_px=CALIBRATION_FALLBACK_MIN_SIDE_PX)
    if len(all_size) < config.depth_calibration_min_observations:
        return None
    excluded = _off_size_markers(all_size, all_depth, all_ids)
    min_side = CALIBRATION_MIN_SIDE_PX
    size, depth, ids, _obs = _ranges(observations, config, min_side_px=min_side)
    if np.sum(~np.isin(ids, sorted(excluded))) < config.depth_calibration_min_observations:
        min_side = CALIBRATION_FALLBACK_MIN_SIDE_PX
        size, depth, ids = all_size, all_depth, all_ids
    keep = ~np.isin(ids, sorted(excluded))
    size, depth = size[keep], depth[keep]
    if len(size) < config.depth_calibration_min_observations:
        return None
    a, b, cov, rel_sigma, weights = _robust_line(depth, size)
    if not b > 0:
        return None
    # the offset only where the data supports it: scale and offset are ~98 % correlated over the
    # 0.5-1.2 m of a marker recording, so an insignificant offset would trade a few tenths of a
    # millimetre of range-dependent size bias (edges of markers under ~30 px) for a 0.2 % scale error
    offset_fitted = abs(-a / b) > OFFSET_SIGNIFICANCE_SIGMAS * np.sqrt(cov[0, 0]) / b
    if not offset_fitted:
        a, b, cov, rel_sigma, weights = _robust_line(depth, size, intercept=False)
    scale = 1.0 / b
    offset = -a / b
    J = np.array([[0.0, -1.0 / b ** 2], [-1.0 / b, a / b ** 2]])  # d(scale, offset) / d(a, b)
    c = J @ cov @ J.T
    c[0, 0] += SIZE_SYSTEMATIC_RELATIVE ** 2  # the edge sizes' own bias, not in the residual scatter
    sig = np.sqrt(np.maximum(np.diag(c), 0.0))
    corr = float(c[0, 1] / (sig[0] * sig[1])) if sig[0] > 0 and sig[1] > 0 else 0.0
    if not offset_fitted and abs(scale - 1.0) <= OFFSET_SIGNIFICANCE_SIGMAS * sig[0]:
        scale = 1.0  # no depth error the data can tell from the sizes' own bias: leave the depth alone
    return DepthCorrection(scale=float(scale), offset_m=float(offset), scale_sigma=float(sig[0]),
                           offset_sigma_m=float(sig[1]), correlation=corr, observations=int(len(size)),
                           residual_relative_sigma=float(rel_sigma), offset_fitted=bool(offset_fitted),
                           excluded_marker_ids=tuple(sorted(excluded)), min_side_px=float(min_side),
                           applied=False)


def marker_size_check(observations: Sequence, correction: DepthCorrection | None, lengths_m: dict[int, float],
                      config: AcquisitionConfig) -> list[dict]:
    """Markers whose size disagrees with the (corrected) depth by more than the noise allows.

    For each marker id, each observation implies a length L r_d' / r_s (r_d' the corrected depth
    range, r_s the size range for the markers.json length L); the median over its observations is
    compared with L against the recording's size noise. Returns one dict per flagged marker
    (marker_id, length_m in markers.json, estimated_length_m, relative_error, sigma, views).
    """
    # every usable size: a wrong length is >= 1 %, far above the small markers' 0.05 % bias
    size, depth, ids, _obs = _ranges(observations, config, min_side_px=CALIBRATION_FALLBACK_MIN_SIDE_PX)
    if not len(size):
        return []
    correction = correction or IDENTITY_CORRECTION
    corrected = (depth - correction.offset_m) / correction.scale
    ratio = corrected / size - 1.0
    rel_sigma = MAD_TO_SIGMA * float(np.median(np.abs(ratio - np.median(ratio))))
    out = []
    for marker_id in sorted(set(ids.tolist())):
        r = ratio[ids == marker_id]
        if len(r) < SIZE_CHECK_MIN_VIEWS:
            continue
        centre = float(np.median(r))
        standard_error = 1.2533 * rel_sigma / np.sqrt(len(r))  # of a median
        if abs(centre) > max(SIZE_CHECK_SIGMAS * standard_error, SIZE_CHECK_MIN_RELATIVE):
            length = float(lengths_m[marker_id])
            out.append({"marker_id": int(marker_id), "length_m": length, "estimated_length_m": length * (1 + centre),
                        "relative_error": centre, "sigma": float(standard_error), "views": int(len(r))})
    return out
