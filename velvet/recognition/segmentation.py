"""Over-segmentation of a depth image into surface patches that respect depth discontinuities and creases.

Not SLIC (about 0.5 s per 640x480 frame here): on a grid downsampled by ``downsample``, neighbouring
cells are separated where their depths jump or their normals differ; the connected components of the
remaining cells (OpenCV) are the patches, large ones cut into tiles so a patch stays local. A few
milliseconds per frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import PinholeCamera
from .config import SegmentationConfig

__all__ = ["Segmentation", "segment_patches", "downsampled_points"]


@dataclass(frozen=True, eq=False)
class Segmentation:
    """Patches of one frame on the downsampled grid.

    Attributes:
        labels: (h, w) int32 patch index per cell, -1 = no patch (no depth, edge, tiny fragment).
        downsample: grid step in full-resolution pixels (cell (r, c) is pixel (r * s, c * s)).
        points_camera: (h, w, 3) float64 camera-frame points of the cells (NaN without depth).
        normals_camera: (h, w, 3) float64 unit normals (towards the camera; NaN where unknown).
        adjacency: list of sorted neighbour patch indices per patch.
        n_patches: number of patches.
    """

    labels: np.ndarray
    downsample: int
    points_camera: np.ndarray
    normals_camera: np.ndarray
    adjacency: list
    n_patches: int

    def label_at(self, uv: np.ndarray) -> np.ndarray:
        """(N,) patch of full-resolution pixels (N, 2), -1 outside patches; a pixel on a patch border
        takes the patch of the nearest labelled cell within one cell."""
        h, w = self.labels.shape
        c = np.clip(np.rint(uv[:, 0] / self.downsample).astype(np.int64), 0, w - 1)
        r = np.clip(np.rint(uv[:, 1] / self.downsample).astype(np.int64), 0, h - 1)
        out = self.labels[r, c].copy()
        for dr, dc in ((0, 1), (1, 0), (0, -1), (-1, 0), (1, 1), (-1, -1), (1, -1), (-1, 1)):
            missing = out < 0
            if not missing.any():
                break
            rr = np.clip(r[missing] + dr, 0, h - 1)
            cc = np.clip(c[missing] + dc, 0, w - 1)
            out[missing] = self.labels[rr, cc]
        return out


def downsampled_points(depth_m: np.ndarray, camera: PinholeCamera, step: int) -> np.ndarray:
    """(h, w, 3) camera-frame points of every ``step``-th pixel (NaN where depth is missing)."""
    d = np.asarray(depth_m, dtype=np.float64)[::step, ::step]
    d = np.where(np.isfinite(d) & (d > 0), d, np.nan)
    vs, us = np.mgrid[0:camera.height:step, 0:camera.width:step]
    x = (us - camera.cx) / camera.fx * d
    y = (vs - camera.cy) / camera.fy * d
    return np.stack([x, y, d], axis=-1)


def _normals(points: np.ndarray) -> np.ndarray:
    """Unit normals from central differences of the point grid (NaN where a neighbour is missing)."""
    du = np.full_like(points, np.nan)
    dv = np.full_like(points, np.nan)
    du[:, 1:-1] = points[:, 2:] - points[:, :-2]
    dv[1:-1] = points[2:] - points[:-2]
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / norm
    flip = np.sum(n * points, axis=-1) > 0  # face the camera
    n[flip] *= -1
    return n


def segment_patches(depth_m: np.ndarray, camera: PinholeCamera, *,
                    config: SegmentationConfig = SegmentationConfig()) -> Segmentation:
    """Patches of an (H, W) depth image in metres (0/NaN = none); see the module docstring."""
    s = config.downsample
    points = downsampled_points(depth_m, camera, s)
    normals = _normals(points)
    z = points[..., 2]
    valid = np.isfinite(z)
    cos_limit = np.cos(np.radians(config.normal_angle_deg))
    h, w = z.shape
    # a cell is cut off from a neighbour when depth jumps or normals bend; a cell cut on any side is an edge
    # (an unknown normal, next to missing depth, compares as NaN and cuts nothing)
    edge = ~valid
    with np.errstate(invalid="ignore"):
        threshold = config.depth_jump_m + config.depth_jump_rel * z
        jump_u = np.abs(z[:, 1:] - z[:, :-1]) > np.minimum(threshold[:, 1:], threshold[:, :-1])
        jump_v = np.abs(z[1:] - z[:-1]) > np.minimum(threshold[1:], threshold[:-1])
        bend_u = np.sum(normals[:, 1:] * normals[:, :-1], axis=-1) < cos_limit
        bend_v = np.sum(normals[1:] * normals[:-1], axis=-1) < cos_limit
    cut_u = jump_u | bend_u
    cut_v = jump_v | bend_v
    edge[:, 1:] |= cut_u
    edge[:, :-1] |= cut_u
    edge[1:] |= cut_v
    edge[:-1] |= cut_v
    n_components, components, stats, _ = cv2.connectedComponentsWithStats((~edge).astype(np.uint8), connectivity=4)
    labels = np.full((h, w), -1, np.int32)
    next_label = 0
    tile = max(2, int(np.sqrt(config.max_patch_cells)))
    for component in range(1, n_components):
        area = stats[component, cv2.CC_STAT_AREA]
        if area < config.min_patch_cells:
            continue
        x0, y0, bw, bh = (stats[component, k] for k in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH,
                                                         cv2.CC_STAT_HEIGHT))
        sub = components[y0:y0 + bh, x0:x0 + bw] == component
        if area <= config.max_patch_cells:
            labels[y0:y0 + bh, x0:x0 + bw][sub] = next_label
            next_label += 1
            continue
        rows, cols = np.nonzero(sub)
        tile_id = (rows // tile) * ((bw + tile - 1) // tile) + cols // tile
        unique, inverse = np.unique(tile_id, return_inverse=True)
        block = labels[y0:y0 + bh, x0:x0 + bw]
        block[rows, cols] = next_label + inverse
        next_label += len(unique)
    adjacency = _adjacency(labels, next_label)
    return Segmentation(labels, s, points, normals, adjacency, next_label)


def _adjacency(labels: np.ndarray, n: int) -> list:
    """Neighbouring patches: labels that meet within two cells (across the one-cell edge band)."""
    h, w = labels.shape
    keys = []
    for dr, dc in ((0, 1), (1, 0), (0, 2), (2, 0), (2, 2), (2, -2)):
        a = labels[: h - dr, max(0, -dc): w - max(0, dc)]
        b = labels[dr:, max(0, dc): w - max(0, -dc) if dc < 0 else w]
        b = b[:, : a.shape[1]]
        keep = (a >= 0) & (b >= 0) & (a != b)
        lo, hi = np.minimum(a[keep], b[keep]), np.maximum(a[keep], b[keep])
        keys.append(lo.astype(np.int64) * n + hi)
    pairs = np.unique(np.concatenate(keys)) if keys else np.zeros(0, np.int64)
    neighbours = [[] for _ in range(n)]
    for a, b in zip((pairs // n).tolist(), (pairs % n).tolist()):
        neighbours[a].append(b)
        neighbours[b].append(a)
    return [sorted(x) for x in neighbours]
