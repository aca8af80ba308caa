"""Inside/outside of a triangle mesh by its generalised winding number.

    w(p) = (1 / 4 pi) sum_t Omega_t(p)

Omega_t is the signed solid angle of triangle t seen from p (Van Oosterom & Strackee). For a closed,
outward-wound mesh w is exactly 1 inside and 0 outside, whatever the ray geometry; on a mesh with a
hole or a stray piece it varies smoothly across the gap, so ``w >= 0.5`` stays a sensible answer
(it degrades gracefully where a ray-parity test flips the sign of a whole ray).

Speed: a bounding-volume tree over the triangles (median splits along the longest axis); a node
farther from p than ``far_factor`` times its radius contributes its dipole term
``a . (c - p) / |c - p|^3`` (a = the node's summed area vectors, c its area-weighted centroid)
instead of its triangles' exact solid angles (the first-order far field of Barill et al. 2018, "Fast
winding numbers for soups and clouds"). Near the surface the nearby triangles are summed exactly.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numba
import numpy as np

__all__ = ["WindingTree", "build_winding_tree", "winding_numbers", "exact_winding_numbers",
           "DEFAULT_FAR_FACTOR", "LEAF_TRIANGLES", "INSIDE_THRESHOLD"]

#: A node is "far" from p when |p - c| > this times its radius (the dipole term's relative error is
#: about radius / distance). Measured against the exact sum on 200k points around the keg and the
#: ball (0.5 mm to 23 mm off the surface and in the bounding box): max |w error| 0.064 / 0.035 /
#: 0.014 at 1.5 / 2 / 3, at 0.4 / 0.55 / 0.95 s; 2 keeps the answer 0.46 from the 0.5 threshold.
DEFAULT_FAR_FACTOR = 2.0
#: Triangles per leaf (summed exactly when near): small enough that near-surface queries open few.
LEAF_TRIANGLES = 8
#: w at or above this is inside (the midpoint between 0 outside and 1 inside).
INSIDE_THRESHOLD = 0.5
#: Below this many points per thread a thread costs more than it saves (~0.1 ms of work each).
MIN_POINTS_PER_THREAD = 4096


@dataclass(frozen=True, eq=False)
class WindingTree:
    """A bounding-volume tree of a mesh's triangles with the far-field data of each node.

    Attributes:
        triangles: (F, 3, 3) triangle corners (metres), in tree order.
        node_start / node_end: (K,) triangle ranges ``triangles[start:end]`` of each node.
        node_left / node_right: (K,) child node indices (-1 for a leaf).
        node_center: (K, 3) area-weighted centroid of the node's triangles.
        node_radius: (K,) radius of a sphere about the centroid holding all its triangles.
        node_area_vector: (K, 3) sum of the triangles' area vectors (half the cross products).
    """

    triangles: np.ndarray
    node_start: np.ndarray
    node_end: np.ndarray
    node_left: np.ndarray
    node_right: np.ndarray
    node_center: np.ndarray
    node_radius: np.ndarray
    node_area_vector: np.ndarray


@numba.njit(cache=True)
def _build(centroids, leaf_size):  # pragma: no cover - compiled
    n = centroids.shape[0]
    order = np.arange(n)
    max_nodes = 2 * (n // max(leaf_size // 2, 1) + 1) + 1
    start = np.empty(max_nodes, np.int64)
    end = np.empty(max_nodes, np.int64)
    left = np.full(max_nodes, -1, np.int64)
    right = np.full(max_nodes, -1, np.int64)
    start[0] = 0
    end[0] = n
    count = 1
    stack = np.empty(128, np.int64)
    top = 0
    stack[top] = 0
    top += 1
    while top > 0:
        top -= 1
        node = stack[top]
        s = start[node]
        e = end[node]
        if e - s <= leaf_size:
            continue
        lo = np.full(3, np.inf)
        hi = np.full(3, -np.inf)
        for i in range(s, e):
            for k in range(3):
                v = centroids[order[i], k]
                lo[k] = min(lo[k], v)
                hi[k] = max(hi[k], v)
        axis = int(np.argmax(hi - lo))
        keys = np.empty(e - s)
        for i in range(s, e):
            keys[i - s] = centroids[order[i], axis]
        idx = np.argsort(keys)
        segment = order[s:e].copy()
        for i in range(e - s):
            order[s + i] = segment[idx[i]]
        mid = (s + e) // 2
        for child_start, child_end in ((s, mid), (mid, e)):
            start[count] = child_start
            end[count] = child_end
            if child_start == s:
                left[node] = count
            else:
                right[node] = count
            stack[top] = count
            top += 1
            count += 1
    return order, start[:count], end[:count], left[:count], right[:count]


@numba.njit(cache=True)
def _node_data(tri, start, end, left, right):  # pragma: no cover - compiled
    k = start.shape[0]
    center = np.zeros((k, 3))
    radius = np.zeros(k)
    area_vector = np.zeros((k, 3))
    weight = np.zeros(k)
    # Children have larger indices than their parents: fill bottom-up.
    for node in range(k - 1, -1, -1):
        if left[node] < 0:
            for t in range(start[node], end[node]):
                ux = tri[t, 1, 0] - tri[t, 0, 0]
                uy = tri[t, 1, 1] - tri[t, 0, 1]
                uz = tri[t, 1, 2] - tri[t, 0, 2]
                vx = tri[t, 2, 0] - tri[t, 0, 0]
                vy = tri[t, 2, 1] - tri[t, 0, 1]
                vz = tri[t, 2, 2] - tri[t, 0, 2]
                ax = 0.5 * (uy * vz - uz * vy)
                ay = 0.5 * (uz * vx - ux * vz)
                az = 0.5 * (ux * vy - uy * vx)
                area = math.sqrt(ax * ax + ay * ay + az * az) + 1e-30
                area_vector[node, 0] += ax
                area_vector[node, 1] += ay
                area_vector[node, 2] += az
                weight[node] += area
                for j in range(3):
                    center[node, j] += area * (tri[t, 0, j] + tri[t, 1, j] + tri[t, 2, j]) / 3.0
            for j in range(3):
                center[node, j] /= weight[node]
            r = 0.0
            for t in range(start[node], end[node]):
                for c in range(3):
                    dx = tri[t, c, 0] - center[node, 0]
                    dy = tri[t, c, 1] - center[node, 1]
                    dz = tri[t, c, 2] - center[node, 2]
                    r = max(r, math.sqrt(dx * dx + dy * dy + dz * dz))
            radius[node] = r
        else:
            a = left[node]
            b = right[node]
            weight[node] = weight[a] + weight[b]
            for j in range(3):
                area_vector[node, j] = area_vector[a, j] + area_vector[b, j]
                center[node, j] = (weight[a] * center[a, j] + weight[b] * center[b, j]) / weight[node]
            r = 0.0
            for child in (a, b):
                dx = center[child, 0] - center[node, 0]
                dy = center[child, 1] - center[node, 1]
                dz = center[child, 2] - center[node, 2]
                r = max(r, math.sqrt(dx * dx + dy * dy + dz * dz) + radius[child])
            radius[node] = r
    return center, radius, area_vector


@numba.njit(cache=True, inline="always")
def _solid_angle(tri, t, px, py, pz):  # pragma: no cover - compiled
    """Signed solid angle of triangle t seen from p (positive from the side its normal points away from)."""
    ax = tri[t, 0, 0] - px
    ay = tri[t, 0, 1] - py
    az = tri[t, 0, 2] - pz
    bx = tri[t, 1, 0] - px
    by = tri[t, 1, 1] - py
    bz = tri[t, 1, 2] - pz
    cx = tri[t, 2, 0] - px
    cy = tri[t, 2, 1] - py
    cz = tri[t, 2, 2] - pz
    la = math.sqrt(ax * ax + ay * ay + az * az)
    lb = math.sqrt(bx * bx + by * by + bz * bz)
    lc = math.sqrt(cx * cx + cy * cy + cz * cz)
    det = ax * (by * cz - bz * cy) - ay * (bx * cz - bz * cx) + az * (bx * cy - by * cx)
    den = la * lb * lc + (ax * bx + ay * by + az * bz) * lc + (ax * cx + ay * cy + az * cz) * lb \
        + (bx * cx + by * cy + bz * cz) * la
    return 2.0 * math.atan2(det, den)


@numba.njit(cache=True, nogil=True)
def _winding(tri, start, end, left, right, center, radius, area_vector, points, far_factor,
             out):  # pragma: no cover - compiled
    inv_4pi = 1.0 / (4.0 * math.pi)
    for i in range(points.shape[0]):
        px = points[i, 0]
        py = points[i, 1]
        pz = points[i, 2]
        stack = np.empty(128, np.int64)
        top = 0
        stack[top] = 0
        top += 1
        total = 0.0
        while top > 0:
            top -= 1
            node = stack[top]
            dx = center[node, 0] - px
            dy = center[node, 1] - py
            dz = center[node, 2] - pz
            dist = math.sqrt(dx * dx + dy * dy + dz * dz)
            if dist > far_factor * radius[node]:
                total += (area_vector[node, 0] * dx + area_vector[node, 1] * dy
                          + area_vector[node, 2] * dz) / (dist * dist * dist)
            elif left[node] < 0:
                for t in range(start[node], end[node]):
                    total += _solid_angle(tri, t, px, py, pz)
            else:
                stack[top] = left[node]
                stack[top + 1] = right[node]
                top += 2
        out[i] = total * inv_4pi


@numba.njit(cache=True, nogil=True)
def _winding_exact(tri, points, out):  # pragma: no cover - compiled
    inv_4pi = 1.0 / (4.0 * math.pi)
    for i in range(points.shape[0]):
        total = 0.0
        for t in range(tri.shape[0]):
            total += _solid_angle(tri, t, points[i, 0], points[i, 1], points[i, 2])
        out[i] = total * inv_4pi


def build_winding_tree(vertices: np.ndarray, faces: np.ndarray, *, leaf_triangles: int = LEAF_TRIANGLES
                       ) -> WindingTree:
    """The tree of a mesh ((V, 3) vertices in metres, (F, 3) outward-wound faces)."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if len(faces) == 0:
        raise ValueError("build_winding_tree: the mesh has no faces")
    tri = vertices[faces]
    order, start, end, left, right = _build(np.ascontiguousarray(tri.mean(axis=1)), int(leaf_triangles))
    tri = np.ascontiguousarray(tri[order])
    center, radius, area_vector = _node_data(tri, start, end, left, right)
    return WindingTree(tri, start, end, left, right, center, radius, area_vector)


def _usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def winding_numbers(tree: WindingTree, points: np.ndarray, *, far_factor: float = DEFAULT_FAR_FACTOR,
                    nthreads: int = 0) -> np.ndarray:
    """(N,) generalised winding numbers of (N, 3) points (same frame and units as the mesh):
    about 1 inside a closed outward-wound mesh, 0 outside. ``nthreads``: 0 = the CPUs this process
    may use (1 inside a process pool)."""
    flat = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    out = np.empty(len(flat))
    args = (tree.triangles, tree.node_start, tree.node_end, tree.node_left, tree.node_right, tree.node_center,
            tree.node_radius, tree.node_area_vector)
    threads = min(nthreads or _usable_cpus(), max(1, len(flat) // MIN_POINTS_PER_THREAD))
    if threads <= 1:
        _winding(*args, flat, float(far_factor), out)
        return out
    bounds = np.linspace(0, len(flat), threads + 1).astype(int)
    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="velvet-winding") as pool:
        list(pool.map(lambda k: _winding(*args, flat[bounds[k]:bounds[k + 1]], float(far_factor),
                                         out[bounds[k]:bounds[k + 1]]), range(threads)))
    return out


def exact_winding_numbers(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) winding numbers summed over every triangle (O(N F): a reference for tests)."""
    tri = np.ascontiguousarray(np.asarray(vertices, dtype=np.float64)[np.asarray(faces)])
    flat = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    out = np.empty(len(flat))
    _winding_exact(tri, flat, out)
    return out
