"""Marching tetrahedra on a sampled signed distance field (compiled with numba).

Every cube of 8 neighbouring samples is split into the 6 tetrahedra of the Freudenthal (Kuhn) subdivision:
all share the cube's main diagonal (0,0,0)-(1,1,1), and tetrahedron p (a permutation (a, b, c) of the
axes) has the corners 0, e_a, e_a + e_b, e_a + e_b + e_c. The same subdivision in every cube makes the
faces of neighbouring cubes match, so the surface has no cracks. Every tetrahedron edge joins two grid
points whose offset is one of 7 directions in {0, 1}^3, so a surface vertex is identified by (grid
point, direction): vertices on shared edges are shared by construction, and the mesh is watertight
wherever the field is observed.

Inside is sdf < 0 (behind the surface for a TSDF); triangles are wound counter-clockwise seen from
outside (normals point towards positive values). A tetrahedron with a corner whose weight is not above
``min_weight`` (unobserved) produces nothing, so there is no surface across unobserved space.
"""

from __future__ import annotations

import itertools

import numpy as np
from numba import njit, prange

from ..mesh import Mesh
from ._kernels import CACHE, PARALLEL, subset_faces

__all__ = ["marching_tetrahedra", "EDGE_DIRECTIONS"]

#: The 7 grid-edge directions of the Freudenthal subdivision.
EDGE_DIRECTIONS = np.array([(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, 0, 1), (0, 1, 1), (1, 1, 1)],
                           dtype=np.int64)


def _corner(offset) -> int:
    return int(offset[0] + 2 * offset[1] + 4 * offset[2])


def _build_tables():
    corners = np.array([(c & 1, (c >> 1) & 1, (c >> 2) & 1) for c in range(8)], dtype=np.int64)
    tets = []
    for perm in itertools.permutations(range(3)):
        p = np.zeros(3, dtype=np.int64)
        verts = [_corner(p)]
        for axis in perm:
            p = p.copy()
            p[axis] = 1
            verts.append(_corner(p))
        tets.append(verts)
    tets = np.array(tets, dtype=np.int64)  # (6, 4) cube corners
    # edge tables between cube corners: the lower endpoint and the direction index
    edge_lo = np.full((8, 8), -1, dtype=np.int64)
    edge_dir = np.full((8, 8), -1, dtype=np.int64)
    for a in range(8):
        for b in range(8):
            d = corners[b] - corners[a]
            for sign, lo in ((1, a), (-1, b)):
                dd = sign * d
                for k, direction in enumerate(EDGE_DIRECTIONS):
                    if np.array_equal(dd, direction):
                        edge_lo[a, b] = lo
                        edge_dir[a, b] = k
    # triangles per (tet, inside mask): up to 2, each as 3 (corner, corner) edges, wound outward
    tri_count = np.zeros((6, 16), dtype=np.int64)
    tri_edges = np.zeros((6, 16, 2, 3, 2), dtype=np.int64)
    for t in range(6):
        pts = corners[tets[t]].astype(np.float64)
        for mask in range(16):
            inside = [m for m in range(4) if mask >> m & 1]
            outside = [m for m in range(4) if not mask >> m & 1]
            if len(inside) in (0, 4):
                continue
            if len(inside) == 1:
                tris = [[(inside[0], o) for o in outside]]
            elif len(inside) == 3:
                tris = [[(i, outside[0]) for i in inside]]
            else:
                a, b = inside
                c, d = outside
                tris = [[(a, c), (a, d), (b, d)], [(a, c), (b, d), (b, c)]]
            direction = pts[outside].mean(axis=0) - pts[inside].mean(axis=0)
            for n, tri in enumerate(tris):
                p = [0.5 * (pts[i] + pts[j]) for i, j in tri]
                if np.dot(np.cross(p[1] - p[0], p[2] - p[0]), direction) < 0:
                    tri = [tri[0], tri[2], tri[1]]
                for v, (i, j) in enumerate(tri):
                    tri_edges[t, mask, n, v] = (tets[t][i], tets[t][j])
            tri_count[t, mask] = len(tris)
    return corners, tets, edge_lo, edge_dir, tri_count, tri_edges


_CORNERS, _TETS, _EDGE_LO, _EDGE_DIR, _TRI_COUNT, _TRI_EDGES = _build_tables()
#: Per triangle vertex: (cube corner of the edge's lower end, edge direction index).
_TRI_LO_DIR = np.stack([_EDGE_LO[_TRI_EDGES[..., 0], _TRI_EDGES[..., 1]],
                        _EDGE_DIR[_TRI_EDGES[..., 0], _TRI_EDGES[..., 1]]], axis=-1)


#: Edge of the blocks that the coarse pass tests for a sign change (8^3 samples + a one-sample overlap):
#: only blocks holding both signs among observed samples are meshed, so the cost follows the surface.
BLOCK = 8


@njit(cache=CACHE, parallel=PARALLEL)
def _classify(sdf, weight, min_weight):
    """(nx, ny, nz) uint8: 0 unobserved, 1 observed outside (sdf >= 0), 2 observed inside."""
    nx, ny, nz = sdf.shape
    code = np.zeros((nx, ny, nz), dtype=np.uint8)
    for i in prange(nx):
        for j in range(ny):
            for k in range(nz):
                if weight[i, j, k] > min_weight:
                    code[i, j, k] = 2 if sdf[i, j, k] < 0 else 1
    return code


@njit(cache=CACHE, parallel=PARALLEL)
def _active_blocks(code, block):
    """Flags of the blocks (with a one-sample overlap upwards) holding both observed signs."""
    nx, ny, nz = code.shape
    nbx = (nx + block - 1) // block
    nby = (ny + block - 1) // block
    nbz = (nz + block - 1) // block
    flags = np.zeros((nbx, nby, nbz), dtype=np.uint8)
    for bi in prange(nbx):
        for bj in range(nby):
            for bk in range(nbz):
                seen = 0
                for i in range(bi * block, min(bi * block + block + 1, nx)):
                    for j in range(bj * block, min(bj * block + block + 1, ny)):
                        for k in range(bk * block, min(bk * block + block + 1, nz)):
                            seen |= code[i, j, k]
                        if seen == 3:
                            break
                    if seen == 3:
                        break
                if seen == 3:
                    flags[bi, bj, bk] = 1
    return flags


#: Number of set bits of every 7-bit edge mask (a vertex's rank among its grid point's vertices).
_POPCOUNT = np.array([bin(m).count("1") for m in range(128)], dtype=np.int32)


@njit(cache=CACHE, parallel=PARALLEL)
def _edge_masks(code, directions, blocks, block):
    """Per sample of the active blocks: bit d set when the edge to sample + direction d joins two observed
    samples of opposite sign; also the number of such edges per block."""
    nx, ny, nz = code.shape
    flat = code.ravel()
    offsets = np.empty(7, dtype=np.int64)
    for d in range(7):
        offsets[d] = (directions[d, 0] * ny + directions[d, 1]) * nz + directions[d, 2]
    mask = np.zeros((nx, ny, nz), dtype=np.uint8)
    counts = np.zeros(len(blocks), dtype=np.int64)
    for b in prange(len(blocks)):
        c = 0
        for i in range(blocks[b, 0] * block, min(blocks[b, 0] * block + block, nx)):
            ok_i = i + 1 < nx
            for j in range(blocks[b, 1] * block, min(blocks[b, 1] * block + block, ny)):
                ok_j = j + 1 < ny
                row = (i * ny + j) * nz
                for k in range(blocks[b, 2] * block, min(blocks[b, 2] * block + block, nz)):
                    c0 = flat[row + k]
                    if c0 == 0:
                        continue
                    ok_k = k + 1 < nz
                    m = 0
                    for d in range(7):
                        if (directions[d, 0] and not ok_i) or (directions[d, 1] and not ok_j) or \
                                (directions[d, 2] and not ok_k):
                            continue
                        c1 = flat[row + k + offsets[d]]
                        if c1 != 0 and c1 != c0:
                            m |= 1 << d
                            c += 1
                    mask[i, j, k] = m
        counts[b] = c
    return mask, counts


@njit(cache=CACHE, parallel=PARALLEL)
def _vertex_base_and_positions(sdf, mask, blocks, block, block_start, directions, total):
    """Per sample the index of its first surface vertex; (total, 3) vertex positions in sample units and the
    (linear sample index, direction) of each vertex's edge."""
    nx, ny, nz = sdf.shape
    base = np.zeros((nx, ny, nz), dtype=np.int32)
    positions = np.empty((total, 3))
    edge_of = np.empty((total, 2), dtype=np.int64)
    for b in prange(len(blocks)):
        n = block_start[b]
        for i in range(blocks[b, 0] * block, min(blocks[b, 0] * block + block, nx)):
            for j in range(blocks[b, 1] * block, min(blocks[b, 1] * block + block, ny)):
                for k in range(blocks[b, 2] * block, min(blocks[b, 2] * block + block, nz)):
                    m = mask[i, j, k]
                    if not m:
                        continue
                    base[i, j, k] = n
                    s0 = sdf[i, j, k]
                    for d in range(7):
                        if m >> d & 1:
                            s1 = sdf[i + directions[d, 0], j + directions[d, 1], k + directions[d, 2]]
                            t = s0 / (s0 - s1)
                            positions[n, 0] = i + t * directions[d, 0]
                            positions[n, 1] = j + t * directions[d, 1]
                            positions[n, 2] = k + t * directions[d, 2]
                            edge_of[n, 0] = (i * ny + j) * nz + k
                            edge_of[n, 1] = d
                            n += 1
    return base, positions, edge_of


@njit(cache=True, inline="always")
def _tet_code(inside, observed, tets, t):
    """Inside mask (4 bits) of tetrahedron t, or -1 when a corner is unobserved."""
    m = 0
    for v in range(4):
        cc = tets[t, v]
        if not (observed >> cc & 1):
            return -1
        if inside >> cc & 1:
            m |= 1 << v
    return m


@njit(cache=CACHE, parallel=PARALLEL)
def _count_triangles(code, corners, tets, tri_count, blocks, block):
    """Triangles per active block, and the crossing cubes of each block: (M, block^3) local cube ids
    and their (inside, observed) corner bits, (M,) number of them."""
    nx, ny, nz = code.shape
    flat = code.ravel()
    coff = np.empty(8, dtype=np.int64)
    for c in range(8):
        coff[c] = (corners[c, 0] * ny + corners[c, 1]) * nz + corners[c, 2]
    counts = np.zeros(len(blocks), dtype=np.int64)
    cubes = np.empty((len(blocks), block * block * block), dtype=np.int32)
    bits = np.empty((len(blocks), block * block * block), dtype=np.int32)
    ncubes = np.zeros(len(blocks), dtype=np.int64)
    for b in prange(len(blocks)):
        c = 0
        nc = 0
        i0 = blocks[b, 0] * block
        j0 = blocks[b, 1] * block
        k0 = blocks[b, 2] * block
        for i in range(i0, min(i0 + block, nx - 1)):
            for j in range(j0, min(j0 + block, ny - 1)):
                row = (i * ny + j) * nz
                for k in range(k0, min(k0 + block, nz - 1)):
                    inside = 0
                    observed = 0
                    for q in range(8):
                        v = flat[row + k + coff[q]]
                        if v:
                            observed |= 1 << q
                            if v == 2:
                                inside |= 1 << q
                    if inside == 0 or inside == observed:
                        continue
                    n = 0
                    for t in range(6):
                        m = _tet_code(inside, observed, tets, t)
                        if m >= 0:
                            n += tri_count[t, m]
                    if n:
                        c += n
                        cubes[b, nc] = ((i - i0) * block + (j - j0)) * block + (k - k0)
                        bits[b, nc] = inside | (observed << 8)
                        nc += 1
        counts[b] = c
        ncubes[b] = nc
    return counts, cubes, bits, ncubes


@njit(cache=CACHE, parallel=PARALLEL)
def _emit_triangles(tets, tri_count, tri_lo_dir, corners, mask, base, blocks, block, block_start, total,
                    cubes, bits, ncubes, popcount):
    faces = np.empty((total, 3), dtype=np.int32)
    for b in prange(len(blocks)):
        n = block_start[b]
        i0 = blocks[b, 0] * block
        j0 = blocks[b, 1] * block
        k0 = blocks[b, 2] * block
        for q in range(ncubes[b]):
            local = cubes[b, q]
            k = k0 + local % block
            j = j0 + (local // block) % block
            i = i0 + local // (block * block)
            inside = bits[b, q] & 255
            observed = bits[b, q] >> 8
            for t in range(6):
                m = _tet_code(inside, observed, tets, t)
                if m < 0:
                    continue
                for r in range(tri_count[t, m]):
                    for v in range(3):
                        lo = tri_lo_dir[t, m, r, v, 0]
                        d = tri_lo_dir[t, m, r, v, 1]
                        a = i + corners[lo, 0]
                        bb = j + corners[lo, 1]
                        e = k + corners[lo, 2]
                        faces[n, v] = base[a, bb, e] + popcount[mask[a, bb, e] & ((1 << d) - 1)]
                    n += 1
    return faces


def marching_tetrahedra(sdf: np.ndarray, *, weight: np.ndarray | None = None, min_weight: float = 0.0,
                        voxel_size: float = 1.0, origin=(0.0, 0.0, 0.0), color: np.ndarray | None = None
                        ) -> Mesh:
    """Zero-level surface of a sampled field as a Mesh.

    Args:
        sdf: (nx, ny, nz) samples; negative inside.
        weight: (nx, ny, nz) observation weights; a tetrahedron with a corner at weight <= min_weight
            produces no surface. None = everything observed.
        voxel_size, origin: sample (i, j, k) sits at origin + voxel_size * (i, j, k) (metres, volume frame);
            the mesh is in that frame.
        color: (nx, ny, nz, 3) uint8 per-sample colours, interpolated onto the vertices (or None).

    Returns:
        Mesh with shared vertices (one per crossed grid edge that a triangle uses), outward winding.
    """
    sdf = np.ascontiguousarray(sdf, dtype=np.float32)
    if sdf.ndim != 3 or min(sdf.shape) < 2:
        return Mesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    if weight is None:
        weight = np.ones(sdf.shape, dtype=np.float32)
        min_weight = 0.0
    weight = np.ascontiguousarray(weight, dtype=np.float32)
    code = _classify(sdf, weight, float(min_weight))
    blocks = np.argwhere(_active_blocks(code, BLOCK)).astype(np.int64)
    mask, vcounts = _edge_masks(code, EDGE_DIRECTIONS, blocks, BLOCK)
    vstart = np.concatenate([[0], np.cumsum(vcounts)[:-1]]).astype(np.int64)
    n_vertices = int(vcounts.sum())
    base, positions, edge_of = _vertex_base_and_positions(sdf, mask, blocks, BLOCK, vstart, EDGE_DIRECTIONS,
                                                          n_vertices)
    tcounts, cubes, bits, ncubes = _count_triangles(code, _CORNERS, _TETS, _TRI_COUNT, blocks, BLOCK)
    tstart = np.concatenate([[0], np.cumsum(tcounts)[:-1]]).astype(np.int64)
    n_faces = int(tcounts.sum())
    faces = _emit_triangles(_TETS, _TRI_COUNT, _TRI_LO_DIR, _CORNERS, mask, base, blocks, BLOCK, tstart, n_faces,
                            cubes, bits, ncubes, _POPCOUNT)
    # drop vertices no face uses (edges whose tetrahedra all touch unobserved samples)
    keep, faces = subset_faces(faces, np.ones(len(faces), dtype=np.bool_), n_vertices)
    if not keep.all():
        positions = positions[keep]
        edge_of = edge_of[keep]
    vertices = np.asarray(origin, dtype=np.float64) + voxel_size * positions
    colors = None
    if color is not None and n_vertices:
        edges = edge_of
        nyz = sdf.shape[1] * sdf.shape[2]
        i, rem = np.divmod(edges[:, 0], nyz)
        j, k = np.divmod(rem, sdf.shape[2])
        d = EDGE_DIRECTIONS[edges[:, 1]]
        t = np.linalg.norm(positions - np.stack([i, j, k], axis=1), axis=1) / np.linalg.norm(d, axis=1)
        c0 = color[i, j, k].astype(np.float64)
        c1 = color[i + d[:, 0], j + d[:, 1], k + d[:, 2]].astype(np.float64)
        colors = np.clip(np.round(c0 + t[:, None] * (c1 - c0)), 0, 255).astype(np.uint8)
    return Mesh(vertices, faces, colors)
