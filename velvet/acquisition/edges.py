"""Marker corners from the black square's edges: an apparent size that blur does not shrink.

Sub-pixel corner refinement (cv2.cornerSubPix) of a blurred black square settles 0.2-0.4 px inside
the square (measured on the synthetic Xtion renders), and by how much depends on the frame's blur:
the corners' apparent size is biased by a few tenths of a percent to a few percent, which is as
large as the depth scale errors that the size is meant to calibrate. The edges of the square are
not biased that way: the intensity gradient across a step edge blurred by a symmetric kernel peaks
on the edge, whatever the kernel's width. So each side of the quad is re-located by the centroid of
the positive (dark inside -> light outside) gradient along its normal, at several points of its
middle part, a line is fitted through them, and adjacent lines are intersected.

The pose model fits these corners by default (AcquisitionConfig.pose_corners), and the apparent size
(range from the known marker length) always comes from them (velvet.acquisition.observation,
velvet.acquisition.calibration).
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["edge_fitted_corners", "EDGE_SAMPLES_PER_SIDE"]

#: Points per side at which the edge is located (a line through 16 points averages their noise).
EDGE_SAMPLES_PER_SIDE = 16
#: Fraction of each side used, from either end: near a corner the other side's edge enters the window.
EDGE_SPAN = (0.2, 0.8)
#: Half width of the profile across the edge, as a fraction of one module (bit cell): the next edge
#: (border module -> white data bit) is one module inward, so stay within half a module (0.45 instead of 0.5 biased 20 px markers by -0.05 % instead of -0.02 %).
EDGE_WINDOW_MODULE_FRACTION = 0.5
#: ... clipped to this many pixels: at least the width of a blurred edge, at most what is needed.
EDGE_WINDOW_MIN_PX, EDGE_WINDOW_MAX_PX = 1.2, 3.0
#: Step of the profile samples along the normal, pixels.
EDGE_PROFILE_STEP_PX = 0.25
#: Re-centring rounds of the window on the located edge (the start, the refined corners, is biased inward).
EDGE_RECENTRE_ROUNDS = 4
#: The fitted corners must lie this close to the refined ones, pixels; else the edge search failed.
EDGE_MAX_CORNER_SHIFT_PX = 2.0


def edge_fitted_corners(grey: np.ndarray, corners_px: np.ndarray, *, modules: int) -> np.ndarray | None:
    """(4, 2) corners (ArUco order, distorted pixels) from lines fitted to the square's four edges.

    Args:
        grey: (H, W) grey image (uint8 or float).
        corners_px: (4, 2) refined corners of the detection (TL, TR, BR, BL), pixels.
        modules: modules (bit cells) across the marker including its black border (4x4 bits: 6).
    Returns:
        the edge-fitted corners, or None when the marker is too small for the edge windows, an edge
        is not found, or the result strays more than EDGE_MAX_CORNER_SHIFT_PX from the given corners.
    """
    corners = np.asarray(corners_px, dtype=np.float64).reshape(4, 2)
    image = np.asarray(grey, dtype=np.float32)
    centre = corners.mean(axis=0)
    sides = np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1)
    window = EDGE_WINDOW_MODULE_FRACTION * sides.min() / modules
    if window < EDGE_WINDOW_MIN_PX:
        return None
    window = min(window, EDGE_WINDOW_MAX_PX)
    offsets = np.arange(-window, window + 1e-9, EDGE_PROFILE_STEP_PX)
    ts = np.linspace(EDGE_SPAN[0], EDGE_SPAN[1], EDGE_SAMPLES_PER_SIDE)
    lines = []
    for k in range(4):
        a, b = corners[k], corners[(k + 1) % 4]
        direction = (b - a) / np.linalg.norm(b - a)
        normal = np.array([direction[1], -direction[0]])
        if normal @ (0.5 * (a + b) - centre) < 0:
            normal = -normal  # outward: from the black square to the white paper
        base = a[None] + ts[:, None] * (b - a)[None]  # (S, 2)
        shift = np.zeros(len(ts))
        for _ in range(EDGE_RECENTRE_ROUNDS):
            u = shift[:, None] + offsets[None]  # (S, P) offsets along the normal
            points = base[:, None, :] + u[..., None] * normal
            profile = cv2.remap(image, points[..., 0].astype(np.float32), points[..., 1].astype(np.float32),
                                cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            gradient = np.clip(np.diff(profile, axis=1), 0.0, None)  # dark -> light only
            mid = 0.5 * (u[:, 1:] + u[:, :-1])
            weight = gradient.sum(axis=1)
            if np.any(weight <= 0):
                return None
            shift = (gradient * mid).sum(axis=1) / weight
        edge_points = base + shift[:, None] * normal
        mean = edge_points.mean(axis=0)
        _, _, vt = np.linalg.svd(edge_points - mean)
        lines.append((mean, vt[0]))
    out = np.zeros((4, 2))
    for k in range(4):  # corner k joins side k-1 (ending at it) and side k (starting at it)
        (p, d), (q, e) = lines[k - 1], lines[k]
        A = np.column_stack([d, -e])
        if abs(np.linalg.det(A)) < 1e-9:
            return None
        s = np.linalg.solve(A, q - p)
        out[k] = p + s[0] * d
    if not np.all(np.isfinite(out)) or np.max(np.linalg.norm(out - corners, axis=1)) > EDGE_MAX_CORNER_SHIFT_PX:
        return None
    return out
