"""Quadric edge-collapse decimation that keeps a closed mesh closed (compiled with numba).

Garland and Heckbert's quadric error metric, scheduled as threshold passes instead of a global heap
(each pass collapses, once per face neighbourhood, every edge whose error is below a threshold that
grows from pass to pass): one sweep over the faces per pass, no priority queue to maintain. A collapse
is refused when it would

- break the link condition (the edge's endpoints share other neighbours than the two vertices opposite
  the edge): that is what keeps a closed 2-manifold closed and manifold (no pinched edges, no fins);
- flip or fold a face around the moved vertex (its normal turns by more than _MAX_NORMAL_TURN), or
- move a vertex of the mesh's border (open meshes keep their outline).

The new vertex goes to the quadric's minimiser when the quadric is well conditioned and the minimiser
lies near the edge, else to the best of the edge's endpoints and midpoint (flat and creased regions,
whose quadrics are singular: the endpoints keep a crease where it is).

Pure: arrays in, arrays out (metres, the mesh's frame). :func:`velvet.tsdf.cleanup.decimate` checks the
result and falls back to Open3D when it is not watertight.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["quadric_decimate"]

#: cos of the largest turn of a face normal a collapse may cause (about 78 degrees): beyond that the
#: face folds over its neighbours.
_MAX_NORMAL_TURN_COS = 0.2
#: Faces whose two edges from the new vertex are this close to parallel are degenerate (needles).
_DEGENERATE_COS = 0.999
#: First pass threshold on the quadric error, in squared units of ``scale`` (a thousandth of it: only
#: collapses that move nothing measurable) and the factor between passes (error doubles each pass, so
#: a squared error of one ``scale`` is reached after ~20 passes).
_FIRST_THRESHOLD = 1e-6
_THRESHOLD_GROWTH = 2.0
#: Passes at most (the threshold is then ~1e12 scale^2: everything that may collapse has).
_MAX_PASSES = 60
#: The quadric's minimiser is used when it lies within this many edge lengths of the edge's midpoint.
_MAX_OPTIMUM_DISTANCE_EDGES = 1.0
#: Reference-list capacity, in multiples of 3 x faces: collapses append the merged vertex's list, the
#: pass ends early (the lists are rebuilt) when it is full.
_REF_CAPACITY = 4


@njit(cache=True)
def _face_normal(V, F, f, N):
    """Unit normal of face f into N[f] (left as it was for a degenerate face); returns the plane offset."""
    a, b, c = F[f, 0], F[f, 1], F[f, 2]
    e1x, e1y, e1z = V[b, 0] - V[a, 0], V[b, 1] - V[a, 1], V[b, 2] - V[a, 2]
    e2x, e2y, e2z = V[c, 0] - V[a, 0], V[c, 1] - V[a, 1], V[c, 2] - V[a, 2]
    nx, ny, nz = e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x
    length = math.sqrt(nx * nx + ny * ny + nz * nz)
    if length == 0.0:
        return False
    N[f, 0], N[f, 1], N[f, 2] = nx / length, ny / length, nz / length
    return True


@njit(cache=True)
def _plane_quadrics(V, F):
    """Per-vertex sums of the squared-distance quadrics of the planes of its faces (10 coefficients:
    a^2, ab, ac, ad, b^2, bc, bd, c^2, cd, d^2 of the plane ax + by + cz + d = 0) and unit face normals."""
    Q = np.zeros((V.shape[0], 10))
    N = np.zeros((F.shape[0], 3))
    for f in range(F.shape[0]):
        if not _face_normal(V, F, f, N):
            continue
        a0, a1, a2 = N[f, 0], N[f, 1], N[f, 2]
        v = F[f, 0]
        d = -(a0 * V[v, 0] + a1 * V[v, 1] + a2 * V[v, 2])
        for k in range(3):
            w = F[f, k]
            Q[w, 0] += a0 * a0
            Q[w, 1] += a0 * a1
            Q[w, 2] += a0 * a2
            Q[w, 3] += a0 * d
            Q[w, 4] += a1 * a1
            Q[w, 5] += a1 * a2
            Q[w, 6] += a1 * d
            Q[w, 7] += a2 * a2
            Q[w, 8] += a2 * d
            Q[w, 9] += d * d
    return Q, N


@njit(cache=True)
def _edge_error(Q, V, i0, i1, out, pinned):
    """Error of collapsing edge (i0, i1); the new position goes to out (3,).

    A pinned endpoint keeps its place (the merged vertex goes there); with both pinned the new vertex
    stays on the segment between them (on their plane)."""
    q0, q1, q2, q3 = Q[i0, 0] + Q[i1, 0], Q[i0, 1] + Q[i1, 1], Q[i0, 2] + Q[i1, 2], Q[i0, 3] + Q[i1, 3]
    q4, q5, q6, q7 = Q[i0, 4] + Q[i1, 4], Q[i0, 5] + Q[i1, 5], Q[i0, 6] + Q[i1, 6], Q[i0, 7] + Q[i1, 7]
    q8, q9 = Q[i0, 8] + Q[i1, 8], Q[i0, 9] + Q[i1, 9]
    det = q0 * (q4 * q7 - q5 * q5) - q1 * (q1 * q7 - q5 * q2) + q2 * (q1 * q5 - q4 * q2)
    scale = (q0 + q4 + q7) / 3.0
    x0, y0, z0 = V[i0, 0], V[i0, 1], V[i0, 2]
    ex, ey, ez = V[i1, 0] - x0, V[i1, 1] - y0, V[i1, 2] - z0
    edge2 = ex * ex + ey * ey + ez * ez
    best = np.inf
    lo, hi = 0.0, 1.0
    if pinned[i0] and not pinned[i1]:
        hi = 0.0
    elif pinned[i1] and not pinned[i0]:
        lo = 1.0
    if not (pinned[i0] or pinned[i1]) and scale > 0 and abs(det) > 1e-3 * scale * scale * scale:
        # Cramer's rule for A x = -b (A the upper-left 3x3, b = q3, q6, q8)
        b0, b1, b2 = -q3, -q6, -q8
        x = (b0 * (q4 * q7 - q5 * q5) - q1 * (b1 * q7 - q5 * b2) + q2 * (b1 * q5 - q4 * b2)) / det
        y = (q0 * (b1 * q7 - q5 * b2) - b0 * (q1 * q7 - q5 * q2) + q2 * (q1 * b2 - b1 * q2)) / det
        z = (q0 * (q4 * b2 - b1 * q5) - q1 * (q1 * b2 - b1 * q2) + b0 * (q1 * q5 - q4 * q2)) / det
        d2 = (x - x0 - 0.5 * ex) ** 2 + (y - y0 - 0.5 * ey) ** 2 + (z - z0 - 0.5 * ez) ** 2
        if d2 <= _MAX_OPTIMUM_DISTANCE_EDGES ** 2 * edge2:
            best = (q0 * x * x + 2 * q1 * x * y + 2 * q2 * x * z + 2 * q3 * x + q4 * y * y
                    + 2 * q5 * y * z + 2 * q6 * y + q7 * z * z + 2 * q8 * z + q9)
            out[0], out[1], out[2] = x, y, z
    for s in (0.0, 1.0, 0.5):
        s = min(hi, max(lo, s))
        x, y, z = x0 + s * ex, y0 + s * ey, z0 + s * ez
        e = (q0 * x * x + 2 * q1 * x * y + 2 * q2 * x * z + 2 * q3 * x + q4 * y * y
             + 2 * q5 * y * z + 2 * q6 * y + q7 * z * z + 2 * q8 * z + q9)
        if e < best:
            best = e
            out[0], out[1], out[2] = x, y, z
    return best


@njit(cache=True)
def _face_errors(Q, V, F, f, E, tmp, pinned):
    m = np.inf
    for j in range(3):
        e = _edge_error(Q, V, F[f, j], F[f, (j + 1) % 3], tmp, pinned)
        E[f, j] = e
        if e < m:
            m = e
    E[f, 3] = m


@njit(cache=True)
def _build_refs(F, deleted, nv, ref_face, ref_corner, start, count):
    count[:] = 0
    for f in range(F.shape[0]):
        if not deleted[f]:
            for k in range(3):
                count[F[f, k]] += 1
    s = 0
    for v in range(nv):
        start[v] = s
        s += count[v]
    fill = start.copy()
    for f in range(F.shape[0]):
        if not deleted[f]:
            for k in range(3):
                v = F[f, k]
                ref_face[fill[v]] = f
                ref_corner[fill[v]] = k
                fill[v] += 1
    return s


@njit(cache=True)
def _would_flip(V, F, N, deleted, ref_face, ref_corner, start, count, v, other, p, removed):
    """True when moving ``v`` to ``p`` folds a face around it; removed[k] marks its faces that contain
    ``other`` (they vanish with the collapse)."""
    for k in range(count[v]):
        r = start[v] + k
        f = ref_face[r]
        removed[k] = False
        if deleted[f]:
            continue
        c = ref_corner[r]
        a = F[f, (c + 1) % 3]
        b = F[f, (c + 2) % 3]
        if a == other or b == other:
            removed[k] = True
            continue
        d1x, d1y, d1z = V[a, 0] - p[0], V[a, 1] - p[1], V[a, 2] - p[2]
        d2x, d2y, d2z = V[b, 0] - p[0], V[b, 1] - p[1], V[b, 2] - p[2]
        l1 = math.sqrt(d1x * d1x + d1y * d1y + d1z * d1z)
        l2 = math.sqrt(d2x * d2x + d2y * d2y + d2z * d2z)
        if l1 == 0.0 or l2 == 0.0:
            return True
        if abs(d1x * d2x + d1y * d2y + d1z * d2z) > _DEGENERATE_COS * l1 * l2:
            return True
        nx, ny, nz = d1y * d2z - d1z * d2y, d1z * d2x - d1x * d2z, d1x * d2y - d1y * d2x
        ln = math.sqrt(nx * nx + ny * ny + nz * nz)
        if ln == 0.0:
            return True
        if (nx * N[f, 0] + ny * N[f, 1] + nz * N[f, 2]) < _MAX_NORMAL_TURN_COS * ln:
            return True
    return False


@njit(cache=True)
def _link_ok(F, deleted, ref_face, start, count, i0, i1, stamp, tag):
    """Link condition: i0 and i1 share exactly two neighbours (the vertices opposite the edge)."""
    for k in range(count[i0]):
        f = ref_face[start[i0] + k]
        if deleted[f]:
            continue
        for c in range(3):
            stamp[F[f, c]] = tag
    shared = 0
    for k in range(count[i1]):
        f = ref_face[start[i1] + k]
        if deleted[f]:
            continue
        for c in range(3):
            w = F[f, c]
            if w != i0 and w != i1 and stamp[w] == tag:
                stamp[w] = tag + 1  # count each shared neighbour once
                shared += 1
    return shared == 2


@njit(cache=True)
def _decimate(V, F, C, target, scale, border, pinned):
    nv = V.shape[0]
    nf = F.shape[0]
    V = V.copy()
    F = F.copy()
    C = C.copy()
    pinned = pinned.copy()
    Q, N = _plane_quadrics(V, F)
    deleted = np.zeros(nf, dtype=np.bool_)
    dirty = np.zeros(nf, dtype=np.bool_)
    E = np.empty((nf, 4))
    tmp = np.empty(3)
    p = np.empty(3)
    for f in range(nf):
        _face_errors(Q, V, F, f, E, tmp, pinned)
    capacity = _REF_CAPACITY * 3 * nf + 16
    ref_face = np.empty(capacity, dtype=np.int64)
    ref_corner = np.empty(capacity, dtype=np.int64)
    start = np.empty(nv, dtype=np.int64)
    count = np.zeros(nv, dtype=np.int64)
    stamp = np.zeros(nv, dtype=np.int64)
    removed0 = np.zeros(256, dtype=np.bool_)
    removed1 = np.zeros(256, dtype=np.bool_)
    tag = 0
    alive = nf
    threshold = _FIRST_THRESHOLD * scale * scale
    passes = 0
    while alive > target and passes < _MAX_PASSES:
        used = _build_refs(F, deleted, nv, ref_face, ref_corner, start, count)
        dirty[:] = False
        for f in range(nf):
            if alive <= target or used + 512 > capacity:
                break
            if deleted[f] or dirty[f] or E[f, 3] > threshold:
                continue
            for j in range(3):
                if E[f, j] > threshold:
                    continue
                i0 = F[f, j]
                i1 = F[f, (j + 1) % 3]
                if border[i0] or border[i1]:
                    continue
                if count[i0] > 256 or count[i1] > 256:
                    continue
                tag += 2
                if not _link_ok(F, deleted, ref_face, start, count, i0, i1, stamp, tag):
                    continue
                _edge_error(Q, V, i0, i1, p, pinned)
                if _would_flip(V, F, N, deleted, ref_face, ref_corner, start, count, i0, i1, p, removed0):
                    continue
                if _would_flip(V, F, N, deleted, ref_face, ref_corner, start, count, i1, i0, p, removed1):
                    continue
                # attributes along the edge: the new vertex's parameter on it
                ex, ey, ez = V[i1, 0] - V[i0, 0], V[i1, 1] - V[i0, 1], V[i1, 2] - V[i0, 2]
                e2 = ex * ex + ey * ey + ez * ez
                s = 0.5
                if e2 > 0:
                    s = min(1.0, max(0.0, ((p[0] - V[i0, 0]) * ex + (p[1] - V[i0, 1]) * ey
                                           + (p[2] - V[i0, 2]) * ez) / e2))
                for k in range(3):
                    C[i0, k] = (1 - s) * C[i0, k] + s * C[i1, k]
                    V[i0, k] = p[k]
                for k in range(10):
                    Q[i0, k] += Q[i1, k]
                pinned[i0] = pinned[i0] or pinned[i1]
                new_start = used
                for k in range(count[i0]):
                    r = start[i0] + k
                    g = ref_face[r]
                    if deleted[g]:
                        continue
                    if removed0[k]:
                        deleted[g] = True
                        alive -= 1
                        continue
                    ref_face[used] = g
                    ref_corner[used] = ref_corner[r]
                    used += 1
                for k in range(count[i1]):
                    r = start[i1] + k
                    g = ref_face[r]
                    if deleted[g]:
                        continue
                    if removed1[k]:
                        if not deleted[g]:
                            deleted[g] = True
                            alive -= 1
                        continue
                    F[g, ref_corner[r]] = i0
                    ref_face[used] = g
                    ref_corner[used] = ref_corner[r]
                    used += 1
                start[i0] = new_start
                count[i0] = used - new_start
                count[i1] = 0
                for k in range(count[i0]):
                    g = ref_face[start[i0] + k]
                    _face_normal(V, F, g, N)
                    _face_errors(Q, V, F, g, E, tmp, pinned)
                    dirty[g] = True
                break
        threshold *= _THRESHOLD_GROWTH
        passes += 1
    return V, F[~deleted], C, passes


def quadric_decimate(vertices: np.ndarray, faces: np.ndarray, *, target_faces: int, scale: float,
                     colors: np.ndarray | None = None, pinned: np.ndarray | None = None):
    """Decimate (V, 3) ``vertices`` / (F, 3) ``faces`` to about ``target_faces`` faces.

    ``scale`` (metres) sets the error thresholds' unit (the voxel size or a mesh's edge length).
    ``colors`` (V, 3) float per-vertex attributes interpolated along collapsed edges. ``pinned`` (V,) bool:
    vertices that stay where they are (edges between two pinned vertices collapse along themselves: for
    vertices on one plane, such as a bottom on the support, the plane keeps them).
    Returns (vertices (V', 3), faces (F', 3) int64, colors (V', 3) or None, passes run), unreferenced
    vertices removed.
    """
    V = np.ascontiguousarray(vertices, dtype=np.float64)
    F = np.ascontiguousarray(faces, dtype=np.int64)
    C = np.zeros((len(V), 3)) if colors is None else np.ascontiguousarray(colors, dtype=np.float64)
    # border vertices: on a directed edge whose reverse no face has
    directed = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    n = max(len(V), 1)
    keys = np.sort(directed[:, 0] * n + directed[:, 1])
    reverse = directed[:, 1] * n + directed[:, 0]
    pos = np.minimum(np.searchsorted(keys, reverse), max(len(keys) - 1, 0))
    border = np.zeros(len(V), dtype=np.bool_)
    if len(keys):
        border[directed[keys[pos] != reverse].ravel()] = True
    pin = np.zeros(len(V), dtype=np.bool_) if pinned is None else np.ascontiguousarray(pinned, dtype=np.bool_)
    V2, F2, C2, passes = _decimate(V, F, C, int(target_faces), float(scale), border, pin)
    used = np.zeros(len(V2), dtype=bool)
    used[F2.ravel()] = True
    remap = np.cumsum(used) - 1
    return V2[used], remap[F2], (None if colors is None else C2[used]), int(passes)
