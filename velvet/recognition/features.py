"""Local visual features (OpenCV SIFT or ORB) and their lifting to 3-D with the depth image."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import PinholeCamera
from .config import DepthNoiseConfig, FeatureConfig

__all__ = ["Keypoints", "detect_features", "lift_keypoints", "point_covariances", "descriptor_distance"]

#: Half size of the window whose median depth lifts a keypoint (robust to single missing or mixed pixels).
_DEPTH_WINDOW_PX = 1
#: ORB's scale pyramid: 8 levels of factor 1.2 (OpenCV defaults) cover the distance range of table-top scenes.
_ORB_LEVELS = 8


@dataclass(frozen=True)
class Keypoints:
    """Keypoints of one image.

    Attributes:
        uv: (N, 2) float64 pixel positions (OpenCV convention).
        descriptors: (N, D) float32 unit-length SIFT descriptors, or (N, 32) uint8 ORB bit strings.
        response: (N,) float32 detector response (strength).
        detector: ``"sift"`` or ``"orb"``.
    """

    uv: np.ndarray
    descriptors: np.ndarray
    response: np.ndarray
    detector: str

    def __len__(self) -> int:
        return len(self.uv)

    def subset(self, keep: np.ndarray) -> "Keypoints":
        return Keypoints(self.uv[keep], self.descriptors[keep], self.response[keep], self.detector)


def _make_detector(config: FeatureConfig):
    if config.detector == "sift":
        return cv2.SIFT_create(nfeatures=config.max_features, contrastThreshold=config.sift_contrast_threshold)
    return cv2.ORB_create(nfeatures=config.max_features or 1500, nlevels=_ORB_LEVELS,
                          fastThreshold=config.orb_fast_threshold)


def detect_features(color: np.ndarray, *, config: FeatureConfig, mask: np.ndarray | None = None) -> Keypoints:
    """Keypoints and descriptors of an (H, W, 3) uint8 RGB (or (H, W) grey) image.

    ``mask`` (H, W) bool restricts keypoints to True pixels (e.g. pixels with depth, object pixels).
    """
    grey = color if color.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(color), cv2.COLOR_RGB2GRAY)
    mask8 = None if mask is None else mask.astype(np.uint8) * 255
    scale = config.image_scale
    if scale != 1.0:
        size = (max(1, round(grey.shape[1] * scale)), max(1, round(grey.shape[0] * scale)))
        grey = cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
        mask8 = None if mask8 is None else cv2.resize(mask8, size, interpolation=cv2.INTER_NEAREST)
    detector = _make_detector(config)
    keypoints, descriptors = detector.detectAndCompute(grey, mask8)
    if descriptors is None or not keypoints:
        width = 128 if config.detector == "sift" else 32
        dtype = np.float32 if config.detector == "sift" else np.uint8
        return Keypoints(np.zeros((0, 2)), np.zeros((0, width), dtype), np.zeros(0, np.float32), config.detector)
    uv = np.array([k.pt for k in keypoints], dtype=np.float64)
    if scale != 1.0:  # pixel centres: u_full + 0.5 = (u_small + 0.5) / scale
        uv = (uv + 0.5) / np.array([grey.shape[1] / color.shape[1], grey.shape[0] / color.shape[0]]) - 0.5
    response = np.array([k.response for k in keypoints], dtype=np.float32)
    if config.detector == "sift":
        descriptors = descriptors.astype(np.float32)
        descriptors /= np.maximum(np.linalg.norm(descriptors, axis=1, keepdims=True), 1e-12)
    return Keypoints(uv, np.ascontiguousarray(descriptors), response, config.detector)


def lift_keypoints(uv: np.ndarray, depth_m: np.ndarray, camera: PinholeCamera) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) camera-frame points of keypoints at (N, 2) pixels and (N,) bool "has depth".

    The depth is the median of the valid depths in a 3x3 window (points without any valid depth get NaN).
    """
    h, w = depth_m.shape
    u = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, w - 1)
    v = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, h - 1)
    offsets = np.arange(-_DEPTH_WINDOW_PX, _DEPTH_WINDOW_PX + 1)
    uu = np.clip(u[:, None, None] + offsets[None, None, :], 0, w - 1)
    vv = np.clip(v[:, None, None] + offsets[None, :, None], 0, h - 1)
    window = np.asarray(depth_m, dtype=np.float64)[vv, uu].reshape(len(uv), offsets.size ** 2)
    window = np.where(np.isfinite(window) & (window > 0), window, np.nan)
    valid = np.isfinite(window).any(axis=1)
    z = np.full(len(uv), np.nan)
    if valid.any():
        z[valid] = np.nanmedian(window[valid], axis=1)
    points = camera.backproject(uv, np.where(valid, z, 0.0))
    points[~valid] = np.nan
    return points, valid


def point_covariances(points_camera: np.ndarray, camera: PinholeCamera, noise: DepthNoiseConfig) -> np.ndarray:
    """(N, 3, 3) camera-frame covariances (m^2) of lifted points: axial sigma along the viewing ray,
    lateral sigma across it."""
    p = np.asarray(points_camera, dtype=np.float64)
    z = p[:, 2]
    ray = p / np.maximum(np.linalg.norm(p, axis=1, keepdims=True), 1e-12)
    sigma_axial = noise.axial_sigma_m(z)
    sigma_lateral = noise.lateral_px * z / camera.fx
    eye = np.eye(3)[None]
    outer = ray[:, :, None] * ray[:, None, :]
    return (sigma_lateral ** 2)[:, None, None] * (eye - outer) + (sigma_axial ** 2)[:, None, None] * outer


def descriptor_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise distance of two (N, D) descriptor arrays: L2 for float, Hamming bits for uint8."""
    if a.dtype == np.uint8:
        return np.unpackbits(np.bitwise_xor(a, b), axis=1).sum(axis=1).astype(np.float64)
    return np.linalg.norm(a.astype(np.float32) - b.astype(np.float32), axis=1).astype(np.float64)
