"""Mesh clean-up after marching tetrahedra: small components, Taubin smoothing, decimation, closing the bottom.

All functions are pure: Mesh in, Mesh out (metres, the mesh's own frame).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numba import njit

from ..mesh import Mesh
from ._kernels import subset_faces

log = logging.getLogger(__name__)

__all__ = ["remove_small_components", "remove_components", "ComponentRemoval", "taubin_smooth", "decimate", "boundary_loops", "close_bottom",
           "BottomClosure"]


@njit(cache=True)
def _find(parent, x):
    root = x
    while parent[root] != root:
        root = parent[root]
    while parent[x] != root:  # path compression
        parent[x], x = root, parent[x]
    return root


@njit(cache=True)
def _vertex_labels(faces, n_vertices):
    """Connected-component label per vertex (union-find over the faces' edges), labels 0..k-1."""
    parent = np.arange(n_vertices)
    for f in range(faces.shape[0]):
        a = _find(parent, faces[f, 0])
        for c in range(1, 3):
            b = _find(parent, faces[f, c])
            if a != b:
                parent[b] = a
    labels = np.full(n_vertices, -1, dtype=np.int64)
    count = 0
    for v in range(n_vertices):
        r = _find(parent, v)
        if labels[r] < 0:
            labels[r] = count
            count += 1
        labels[v] = labels[r]
    return count, labels


@njit(cache=True)
def _neighbours(faces, n_vertices):
    """CSR (start (V + 1,), int32 neighbour ids) of the unique vertex neighbours over the faces' edges, and
    (V,) bool: on the border (an edge used by one face only).

    Each face gives each corner its two others (~12 entries per vertex, in face order); each vertex's
    list is then made unique in place. int32 ids and one buffer: the lists are ~7 M entries on a 1 M-face
    scene mesh, and memory traffic, not arithmetic, is what this costs.
    """
    degree = np.zeros(n_vertices + 1, dtype=np.int64)
    for f in range(faces.shape[0]):
        for c in range(3):
            degree[faces[f, c] + 1] += 2
    start = np.cumsum(degree)
    fill = start[:-1].copy()
    raw = np.empty(start[-1], dtype=np.int32)
    for f in range(faces.shape[0]):
        a0, a1, a2 = faces[f, 0], faces[f, 1], faces[f, 2]
        raw[fill[a0]] = a1
        raw[fill[a0] + 1] = a2
        fill[a0] += 2
        raw[fill[a1]] = a0
        raw[fill[a1] + 1] = a2
        fill[a1] += 2
        raw[fill[a2]] = a1
        raw[fill[a2] + 1] = a0
        fill[a2] += 2
    # unique per vertex, in place: the unique list of v ends at or before the raw entry being read
    out_start = np.zeros(n_vertices + 1, dtype=np.int64)
    times = np.zeros(64, dtype=np.int64)
    border = np.zeros(n_vertices, dtype=np.bool_)
    k = 0
    for v in range(n_vertices):
        first = k
        if start[v + 1] - start[v] > times.shape[0]:
            times = np.zeros(2 * (start[v + 1] - start[v]), dtype=np.int64)
        for i in range(start[v], start[v + 1]):  # ~12 entries: a linear scan beats a sort
            w = raw[i]
            seen = False
            for j in range(first, k):
                if raw[j] == w:
                    times[j - first] += 1
                    seen = True
                    break
            if not seen:
                raw[k] = w
                times[k - first] = 1
                k += 1
        for j in range(k - first):
            if times[j] == 1:  # an edge of one face only
                border[v] = True
        out_start[v + 1] = k
    return out_start, raw[:k], border  # a view: the copy would cost more than the slack


@njit(cache=True)
def _taubin(vertices, start, neighbours, movable, iterations, lam, mu):
    v = vertices.copy()
    nxt = v.copy()  # fixed vertices are never written: both buffers hold them
    n = v.shape[0]
    inverse_degree = np.zeros(n)  # a multiply, not three divisions, per vertex and pass (20 passes)
    for i in range(n):
        if movable[i] and start[i + 1] > start[i]:
            inverse_degree[i] = 1.0 / (start[i + 1] - start[i])
    for _ in range(iterations):
        for step in (lam, mu):
            for i in range(n):
                w = inverse_degree[i]
                if w == 0.0:
                    continue
                sx = sy = sz = 0.0
                for k in range(start[i], start[i + 1]):
                    j = neighbours[k]
                    sx += v[j, 0]
                    sy += v[j, 1]
                    sz += v[j, 2]
                nxt[i, 0] = v[i, 0] + step * (sx * w - v[i, 0])
                nxt[i, 1] = v[i, 1] + step * (sy * w - v[i, 1])
                nxt[i, 2] = v[i, 2] + step * (sz * w - v[i, 2])
            v, nxt = nxt, v
    return v


@njit(cache=True)
def _vertex_normals(vertices, faces):
    """(V, 3) sum of the (area-weighted) normals of the faces at each vertex."""
    out = np.zeros((vertices.shape[0], 3))
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        ux, uy, uz = vertices[b, 0] - vertices[a, 0], vertices[b, 1] - vertices[a, 1], vertices[b, 2] - vertices[a, 2]
        wx, wy, wz = vertices[c, 0] - vertices[a, 0], vertices[c, 1] - vertices[a, 1], vertices[c, 2] - vertices[a, 2]
        nx, ny, nz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
        for k in (a, b, c):
            out[k, 0] += nx
            out[k, 1] += ny
            out[k, 2] += nz
    return out


@njit(cache=True)
def _undo_flips(v, original, faces, max_rounds):
    """Put back the corners of every face that smoothing turned against its one-ring normal (a fold: the
    uniform umbrella folds marching tetrahedra's irregular triangles, and folds are self-intersections),
    in place, until no moved face is folded or ``max_rounds`` passes; returns the faces undone.

    A face's one-ring normal is the sum of the vertex normals (:func:`_vertex_normals`, before smoothing)
    at its corners: unlike the face's own normal it is meaningful for the slivers marching tetrahedra
    makes near grid points (a sliver's own normal points anywhere).
    """
    normals = _vertex_normals(original, faces)
    moved = np.zeros(v.shape[0], dtype=np.bool_)
    for k in range(v.shape[0]):
        moved[k] = v[k, 0] != original[k, 0] or v[k, 1] != original[k, 1] or v[k, 2] != original[k, 2]
    undone = 0
    for _ in range(max_rounds):
        changed = 0
        for f in range(faces.shape[0]):
            a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
            if not (moved[a] or moved[b] or moved[c]):  # as before smoothing: nothing to put back
                continue
            ux, uy, uz = v[b, 0] - v[a, 0], v[b, 1] - v[a, 1], v[b, 2] - v[a, 2]
            wx, wy, wz = v[c, 0] - v[a, 0], v[c, 1] - v[a, 1], v[c, 2] - v[a, 2]
            nx, ny, nz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
            rx = normals[a, 0] + normals[b, 0] + normals[c, 0]
            ry = normals[a, 1] + normals[b, 1] + normals[c, 1]
            rz = normals[a, 2] + normals[b, 2] + normals[c, 2]
            if nx * rx + ny * ry + nz * rz < 0.0:
                for k in (a, b, c):
                    for d in range(3):
                        v[k, d] = original[k, d]
                    moved[k] = False
                changed += 1
        undone += changed
        if changed == 0:
            break
    return undone


@njit(cache=True)
def _component_stats(faces, labels, vertices, n_components):
    """Faces per component and the (n, 3) bounding box corners of each component's vertices."""
    sizes = np.zeros(n_components, dtype=np.int64)
    lo = np.full((n_components, 3), np.inf)
    hi = np.full((n_components, 3), -np.inf)
    for f in range(faces.shape[0]):
        sizes[labels[faces[f, 0]]] += 1
    for v in range(vertices.shape[0]):
        c = labels[v]
        for a in range(3):
            x = vertices[v, a]
            if x < lo[c, a]:
                lo[c, a] = x
            if x > hi[c, a]:
                hi[c, a] = x
    return sizes, lo, hi


def _subset(mesh: Mesh, face_keep: np.ndarray) -> Mesh:
    used, faces = subset_faces(mesh.faces, np.ascontiguousarray(face_keep, dtype=np.bool_), len(mesh.vertices))
    colors = None if mesh.vertex_colors is None else mesh.vertex_colors[used]
    return Mesh(mesh.vertices[used], faces, colors)


@dataclass(frozen=True)
class ComponentRemoval:
    """What :func:`remove_components` removed: connected pieces and their faces, and what stayed."""

    components_removed: int
    faces_removed: int
    components_kept: int
    specks_removed: int = 0

    def to_dict(self) -> dict:
        return {"components_removed": self.components_removed, "faces_removed": self.faces_removed,
                "components_kept": self.components_kept, "specks_removed": self.specks_removed}


def remove_components(mesh: Mesh, *, min_fraction: float = 0.0, max_speck_extent: float = 0.0
                      ) -> tuple[Mesh, ComponentRemoval]:
    """Drop connected components with fewer faces than ``min_fraction`` of the largest component's, and
    specks: components whose bounding box is at most ``max_speck_extent`` (metres) on every axis (e.g.
    two voxels: a piece no larger than the volume's resolution is a few stray measurements, not geometry
    the volume can resolve). 0 switches either test off."""
    if mesh.is_empty:
        return mesh, ComponentRemoval(0, 0, 0)
    n_comp, labels = _vertex_labels(mesh.faces, len(mesh.vertices))
    if n_comp <= 1:
        return mesh, ComponentRemoval(0, 0, n_comp)
    sizes, lo, hi = _component_stats(mesh.faces, labels, np.ascontiguousarray(mesh.vertices, dtype=np.float64),
                                     n_comp)
    face_label = labels[mesh.faces[:, 0]]
    keep_label = sizes >= min_fraction * sizes.max()
    specks = np.zeros(n_comp, dtype=bool)
    if max_speck_extent > 0:
        specks = np.all(hi - lo <= max_speck_extent, axis=1) & (sizes > 0)
        keep_label &= ~specks
    keep_face = keep_label[face_label]
    info = ComponentRemoval(components_removed=int(np.count_nonzero(~keep_label & (sizes > 0))),
                            faces_removed=int(np.count_nonzero(~keep_face)),
                            components_kept=int(np.count_nonzero(keep_label & (sizes > 0))),
                            specks_removed=int(np.count_nonzero(specks)))
    if info.faces_removed == 0:
        return mesh, info
    return _subset(mesh, keep_face), info


def remove_small_components(mesh: Mesh, *, min_fraction: float) -> Mesh:
    """Drop connected components with fewer faces than ``min_fraction`` of the largest component's."""
    return remove_components(mesh, min_fraction=min_fraction)[0]


def _directed_edges(faces: np.ndarray) -> np.ndarray:
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


def _boundary_edges(faces: np.ndarray) -> np.ndarray:
    """(B, 2) directed edges (as they run in their face) whose reverse no face has (the mesh's border).

    For the consistently wound meshes made here an edge with a reverse is interior; int64 keys, one sort.
    """
    directed = _directed_edges(faces)
    if len(directed) == 0:
        return directed
    n = int(faces.max()) + 1
    keys = np.sort(directed[:, 0] * n + directed[:, 1])
    reverse = directed[:, 1] * n + directed[:, 0]
    pos = np.minimum(np.searchsorted(keys, reverse), len(keys) - 1)
    return directed[keys[pos] != reverse]


#: Passes of :func:`_undo_flips` after smoothing (each puts back the corners of the faces still folded;
#: on slambook2 ch5 at 1 cm passes 1-4 put back 1246, 1393, 1411 and 1412 faces in all: 3 is as good).
UNDO_FLIP_ROUNDS = 3


def taubin_smooth(mesh: Mesh, *, iterations: int, lam: float, mu: float, fix_boundary: bool = True,
                  fixed: np.ndarray | None = None, undo_folds: bool = True) -> Mesh:
    """Taubin's lambda/mu smoothing with the uniform umbrella operator (volume-preserving low-pass).

    Boundary vertices stay fixed when ``fix_boundary`` (the open bottom stays on its plane), and so do
    the vertices flagged in ``fixed`` ((V,) bool, e.g. a bottom lying on the support plane). With
    ``undo_folds``, faces the smoothing turned against their one-ring normal get their corners back
    (see :func:`_undo_flips`): on slambook2 ch5 at 1 cm that took the self-intersecting pairs from 287
    to ~50 (Open3D's marching cubes of the same frames: 95; scripts/bench_tsdf.py part 5).
    """
    if iterations <= 0 or mesh.is_empty:
        return mesh
    start, neighbours, border = _neighbours(mesh.faces, len(mesh.vertices))
    movable = ~border if fix_boundary else np.ones(len(mesh.vertices), dtype=bool)
    if fixed is not None:
        movable &= ~np.asarray(fixed, dtype=bool)
    original = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    v = _taubin(original, start, neighbours, movable, int(iterations), float(lam), float(mu))
    if undo_folds:
        undone = _undo_flips(v, original, mesh.faces, UNDO_FLIP_ROUNDS)
        if undone:
            log.debug("smoothing: put back the corners of %d folded face(s)", undone)
    return Mesh(v, mesh.faces, mesh.vertex_colors)


def decimate(mesh: Mesh, *, target_faces: int, scale: float | None = None, pinned: np.ndarray | None = None
             ) -> Mesh:
    """Quadric decimation to about ``target_faces`` faces; no-op when already smaller.

    velvet's own edge collapse (:mod:`.decimate`, link condition: a closed mesh stays closed) first; if
    its result is not watertight although the input was, or it stopped far above the target, Open3D's
    quadric decimation (several times slower, measured in scripts/bench_tsdf.py) is used instead.
    ``scale`` (metres) is the unit of the error thresholds (default: the mean edge length); ``pinned`` (V,)
    bool marks vertices on a plane that must stay on it (a bottom on the support: see quadric_decimate).
    """
    if target_faces <= 0 or len(mesh.faces) <= target_faces:
        return mesh
    from .decimate import quadric_decimate
    from .meshing import is_watertight

    if scale is None:
        e = mesh.vertices[mesh.faces[:, 1]] - mesh.vertices[mesh.faces[:, 0]]
        scale = float(np.mean(np.linalg.norm(e, axis=1))) or 1.0
    colors = None if mesh.vertex_colors is None else mesh.vertex_colors.astype(np.float64)
    v, f, c, passes = quadric_decimate(mesh.vertices, mesh.faces, target_faces=target_faces, scale=scale,
                                       colors=colors, pinned=pinned)
    out = Mesh(v, f, None if c is None else np.clip(np.round(c), 0, 255).astype(np.uint8))
    closed_in = is_watertight(mesh)
    if (closed_in and not is_watertight(out)) or len(f) > _DECIMATE_FALLBACK_RATIO * target_faces:
        log.warning("decimation to %d faces gave %d faces (%s); falling back to Open3D's quadric decimation",
                    target_faces, len(f), "not watertight" if closed_in and not is_watertight(out) else "too many")
        return _decimate_open3d(mesh, target_faces=target_faces)
    log.debug("decimated %d -> %d faces in %d passes", len(mesh.faces), len(f), passes)
    return out


#: velvet's decimation stops short of the target only where every remaining collapse would break the
#: mesh (tiny closed pieces); above this multiple of the target Open3D's is tried instead.
_DECIMATE_FALLBACK_RATIO = 1.5


def _decimate_open3d(mesh: Mesh, *, target_faces: int) -> Mesh:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices),
                                  o3d.utility.Vector3iVector(mesh.faces.astype(np.int32)))
    if mesh.vertex_colors is not None:
        m.vertex_colors = o3d.utility.Vector3dVector(mesh.vertex_colors / 255.0)
    m = m.simplify_quadric_decimation(int(target_faces))
    m.remove_unreferenced_vertices()
    colors = None
    if mesh.vertex_colors is not None and m.has_vertex_colors():
        colors = np.clip(np.round(np.asarray(m.vertex_colors) * 255), 0, 255).astype(np.uint8)
    return Mesh(np.asarray(m.vertices), np.asarray(m.triangles), colors)


def boundary_loops(mesh: Mesh) -> list[np.ndarray]:
    """Closed loops of boundary vertices, each ordered along its directed boundary edges.

    Loops through a vertex with more than one outgoing boundary edge (non-manifold) are left out.
    """
    edges = _boundary_edges(mesh.faces)
    if len(edges) == 0:
        return []
    out_degree = np.bincount(edges[:, 0], minlength=len(mesh.vertices))
    nxt = np.full(len(mesh.vertices), -1, dtype=np.int64)
    nxt[edges[:, 0]] = edges[:, 1]
    visited = np.zeros(len(mesh.vertices), dtype=bool)
    loops = []
    for start in edges[:, 0]:
        if visited[start]:
            continue
        loop = [start]
        visited[start] = True
        ok = out_degree[start] == 1
        v = nxt[start]
        while v != start:
            if v < 0 or visited[v]:
                ok = False
                break
            visited[v] = True
            ok = ok and out_degree[v] == 1
            loop.append(v)
            v = nxt[v]
        if ok and len(loop) >= 3:
            loops.append(np.array(loop, dtype=np.int64))
    return loops


@njit(cache=True)
def _ear_clip(xy):
    """Triangulate a simple polygon (N, 2) given counter-clockwise; returns (N - 2, 3) indices (CCW)."""
    n = xy.shape[0]
    prev = np.empty(n, dtype=np.int64)
    nxt = np.empty(n, dtype=np.int64)
    for i in range(n):
        prev[i] = (i - 1) % n
        nxt[i] = (i + 1) % n
    out = np.empty((max(n - 2, 0), 3), dtype=np.int64)
    count = 0
    remaining = n
    i = 0
    guard = 0
    while remaining > 3 and guard < 4 * n * n:
        guard += 1
        a, b, c = prev[i], i, nxt[i]
        ax, ay = xy[a, 0], xy[a, 1]
        bx, by = xy[b, 0], xy[b, 1]
        cx, cy = xy[c, 0], xy[c, 1]
        cross = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        ear = cross > 0
        if ear:
            p = nxt[c]
            while p != a:
                px, py = xy[p, 0], xy[p, 1]
                d1 = (bx - ax) * (py - ay) - (by - ay) * (px - ax)
                d2 = (cx - bx) * (py - by) - (cy - by) * (px - bx)
                d3 = (ax - cx) * (py - cy) - (ay - cy) * (px - cx)
                if d1 >= 0 and d2 >= 0 and d3 >= 0:
                    ear = False
                    break
                p = nxt[p]
        if ear:
            out[count, 0] = a
            out[count, 1] = b
            out[count, 2] = c
            count += 1
            nxt[a] = c
            prev[c] = a
            remaining -= 1
            i = c
        else:
            i = nxt[i]
    if remaining == 3:
        a = i
        out[count, 0] = prev[a]
        out[count, 1] = a
        out[count, 2] = nxt[a]
        count += 1
    return out[:count]


@dataclass(frozen=True)
class BottomClosure:
    """What :func:`close_bottom` did: loops found near the bottom plane, loops closed, faces added."""

    loops_found: int
    loops_closed: int
    faces_added: int


def _signed_area(xy: np.ndarray) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def close_bottom(mesh: Mesh, *, bottom_z: float, support_z: float, tolerance: float) -> tuple[Mesh, BottomClosure]:
    """Close the open bottom of a scanned object on the support plane z = ``support_z`` (mesh frame, z up).

    Boundary loops whose vertices all lie within ``tolerance`` of z = ``bottom_z`` (where the volume was
    cut above the support) get a vertical skirt down to the support plane and a flat cap facing down, so
    the mesh becomes watertight. Nested loops (a hollow base) are left open and reported.
    """
    loops = [loop for loop in boundary_loops(mesh) if np.all(np.abs(mesh.vertices[loop, 2] - bottom_z) <= tolerance)]
    if not loops:
        return mesh, BottomClosure(0, 0, 0)
    polygons = [mesh.vertices[loop, :2] for loop in loops]

    vertices = [mesh.vertices]
    colors = None if mesh.vertex_colors is None else [mesh.vertex_colors]
    faces = [mesh.faces]
    n = len(mesh.vertices)
    closed = 0
    added = 0
    for index, (loop, xy) in enumerate(zip(loops, polygons)):
        nested = any(other is not xy and _point_in_polygon(xy[0], other) for other in polygons)
        if nested:
            log.warning("bottom loop %d lies inside another loop (hollow base): left open", index)
            continue
        ring = mesh.vertices[loop].copy()
        ring[:, 2] = support_z
        ring_index = n + np.arange(len(loop))
        # skirt: boundary edge a -> b (as in its face) gets triangles (b, a, a') and (b, a', b')
        a = loop
        b = np.roll(loop, -1)
        a_ring = ring_index
        b_ring = np.roll(ring_index, -1)
        skirt = np.concatenate([np.stack([b, a, a_ring], axis=1), np.stack([b, a_ring, b_ring], axis=1)])
        # cap: clockwise seen from above (normal -z, out of the object through the support); an outward
        # wound mesh has its bottom loop counter-clockwise from above, so the cap runs it backwards
        perm = np.arange(len(loop))
        if _signed_area(xy) < 0:
            perm = perm[::-1]
        tris = _ear_clip(np.ascontiguousarray(xy[perm]))
        cap = ring_index[perm[tris]][:, ::-1]
        if len(tris) != len(loop) - 2:
            log.warning("bottom loop %d could not be triangulated (self-intersecting outline): left open", index)
            continue
        vertices.append(ring)
        if colors is not None:
            colors.append(mesh.vertex_colors[loop])
        faces.extend([skirt, cap])
        n += len(loop)
        closed += 1
        added += len(skirt) + len(cap)
    out = Mesh(np.concatenate(vertices), np.concatenate(faces), None if colors is None else np.concatenate(colors))
    return out, BottomClosure(len(loops), closed, added)


def _point_in_polygon(point: np.ndarray, polygon: np.ndarray) -> bool:
    """Even-odd rule for a (2,) point and a (N, 2) polygon."""
    x, y = point
    xs, ys = polygon[:, 0], polygon[:, 1]
    xs2, ys2 = np.roll(xs, -1), np.roll(ys, -1)
    crosses = ((ys > y) != (ys2 > y)) & (x < (xs2 - xs) * (y - ys) / np.where(ys2 != ys, ys2 - ys, 1.0) + xs)
    return bool(np.count_nonzero(crosses) % 2)


def fill_small_holes(mesh: Mesh, *, max_vertices: int) -> tuple[Mesh, int]:
    """Close boundary loops of at most ``max_vertices`` vertices (small unobserved patches) with a fan
    around their centroid; returns (mesh, holes filled)."""
    if max_vertices < 3:
        return mesh, 0
    loops = [loop for loop in boundary_loops(mesh) if len(loop) <= max_vertices]
    if not loops:
        return mesh, 0
    vertices = [mesh.vertices]
    colors = None if mesh.vertex_colors is None else [mesh.vertex_colors]
    faces = [mesh.faces]
    n = len(mesh.vertices)
    for loop in loops:
        vertices.append(mesh.vertices[loop].mean(axis=0)[None])
        if colors is not None:
            colors.append(np.round(mesh.vertex_colors[loop].mean(axis=0))[None].astype(np.uint8))
        # boundary edge a -> b (as in its face) gets the triangle (b, a, centre)
        a = loop
        b = np.roll(loop, -1)
        faces.append(np.stack([b, a, np.full(len(loop), n)], axis=1))
        n += 1
    out = Mesh(np.concatenate(vertices), np.concatenate(faces), None if colors is None else np.concatenate(colors))
    return out, len(loops)
