"""numba kernels of the TSDF: integration, trilinear lookup, ray casting (internal).

Array conventions: ``sdf`` and ``weight`` are (nx, ny, nz) float32 in C order, ``color`` (nx, ny, nz, 3)
uint8; voxel (i, j, k) has its centre at ``origin + voxel_size * (i, j, k)`` in the volume frame.
Rotations/translations passed in are float64 (3, 3) / (3,).
"""

from __future__ import annotations

import contextlib
import math
import os

import numba
import numpy as np
from numba import njit, prange

#: Multi-threaded kernels (prange) only when VELVET_TSDF_PARALLEL=1: on the shared 2-core machine the
#: serial build was faster whenever the other core was busy (OpenMP barriers: 2 threads 2-5x slower than 1,
#: measured here), and it compiles in ~40 s instead of ~110 s. Parallel builds are not cached (numba's
#: cache does not tell the two builds apart).
PARALLEL = os.environ.get("VELVET_TSDF_PARALLEL", "0") == "1"
CACHE = not PARALLEL

#: Edge of an integration block in voxels: the coarse pass decides per 8^3 block whether any voxel of it
#: can lie in the truncation band of the frame (512 voxels per test keeps the test cheap and the blocks
#: small against the band of ~8 voxels).
BLOCK = 8
#: Pixel tiles of the depth min/max map used by the block pass: 4 px (a 4^3 sub-block at 2 mm spans ~7 px
#: at 0.6 m, so its depth range is read from 4-9 tiles; 8 px tiles widen the range at silhouettes, and a
#: walk of every pixel's band segment (exact, tried) cost more than it saved).
TILE = 4
#: fastmath without 'nnan' and 'ninf' for the kernels that read depth: missing depth is 0, NaN or inf in
#: the caller's image and the depth-tile maps start at +-inf, and the kernels rely on comparisons with
#: those being false. With the full fastmath set LLVM may assume they never occur, which made a NaN
#: scrub of every frame necessary (np.nan_to_num: 2 ms of a 10 ms frame, measured here).
FASTMATH_NAN_SAFE = {"nsz", "arcp", "contract", "afn", "reassoc"}


@contextlib.contextmanager
def threads(count: int):
    """Run the enclosed numba kernels on ``count`` threads (0 = numba's default), restoring it after."""
    previous = numba.get_num_threads()
    numba.set_num_threads(max(1, min(count, numba.config.NUMBA_NUM_THREADS)) if count > 0
                          else numba.config.NUMBA_NUM_THREADS)
    try:
        yield
    finally:
        numba.set_num_threads(previous)


@njit(cache=CACHE, fastmath=FASTMATH_NAN_SAFE, nogil=True)
def depth_tiles(depth, depth_min, depth_max, tile, tmin, tmax, ty0, ty1):
    """Fill rows [ty0, ty1) of the (th, tw) maps ``tmin`` / ``tmax`` with the min and max valid depth per
    tile of ``tile`` x ``tile`` pixels (inf / -inf when none).

    Two passes per row of tiles: a running min / max down the columns, elementwise over each image row
    and branch-free so that LLVM vectorises it, then the min / max over each tile's columns (0.42 ms
    against 1.0 ms for a walk of each tile, 640 x 480, measured here).
    """
    h, w = depth.shape
    tw = tmin.shape[1]
    inf = np.float32(np.inf)
    column_min = np.empty(w, np.float32)
    column_max = np.empty(w, np.float32)
    for ty in range(ty0, ty1):
        column_min[:] = inf
        column_max[:] = -inf
        for v in range(ty * tile, min(h, (ty + 1) * tile)):
            row = depth[v]
            for u in range(w):
                d = row[u]
                valid = (d >= depth_min) & (d <= depth_max)  # false for NaN: no data
                column_min[u] = min(column_min[u], d if valid else inf)
                column_max[u] = max(column_max[u], d if valid else -inf)
        for tx in range(tw):
            lo = inf
            hi = -inf
            for u in range(tx * tile, min(w, (tx + 1) * tile)):
                lo = min(lo, column_min[u])
                hi = max(hi, column_max[u])
            tmin[ty, tx] = lo
            tmax[ty, tx] = hi


@njit(cache=True, inline="always")
def box_in_band(lo0, lo1, lo2, hi0, hi1, hi2, R, t, fx, fy, cx, cy, width, height, tmin, tmax, tile,
                trunc_pos, trunc_neg):
    """True when the volume-frame box [lo, hi] may hold a voxel in the frame's truncation band.

    Projects the 8 corners, reads the min / max valid depth of the tiles under their bounding rectangle,
    and compares with the box's camera-depth range widened by the truncation.
    """
    umin = 1e30
    umax = -1e30
    vmin = 1e30
    vmax = -1e30
    zmin = 1e30
    zmax = -1e30
    behind = 0
    for c in range(8):
        px = hi0 if c & 1 else lo0
        py = hi1 if c & 2 else lo1
        pz = hi2 if c & 4 else lo2
        x = R[0, 0] * px + R[0, 1] * py + R[0, 2] * pz + t[0]
        y = R[1, 0] * px + R[1, 1] * py + R[1, 2] * pz + t[1]
        z = R[2, 0] * px + R[2, 1] * py + R[2, 2] * pz + t[2]
        zmin = min(zmin, z)
        zmax = max(zmax, z)
        if z <= 1e-6:
            behind += 1
            continue
        u = fx * x / z + cx
        v = fy * y / z + cy
        umin = min(umin, u)
        umax = max(umax, u)
        vmin = min(vmin, v)
        vmax = max(vmax, v)
    if behind == 8:
        return False
    if behind > 0:  # straddles the camera plane: consider the whole image
        umin, vmin, umax, vmax = 0.0, 0.0, width - 1.0, height - 1.0
    u0 = max(0, int(math.floor(umin + 0.5)))
    u1 = min(width - 1, int(math.floor(umax + 0.5)))
    v0 = max(0, int(math.floor(vmin + 0.5)))
    v1 = min(height - 1, int(math.floor(vmax + 0.5)))
    if u0 > u1 or v0 > v1:
        return False
    dlo = np.inf
    dhi = -np.inf
    for ty in range(v0 // tile, v1 // tile + 1):
        for tx in range(u0 // tile, u1 // tile + 1):
            if tmin[ty, tx] < dlo:
                dlo = tmin[ty, tx]
            if tmax[ty, tx] > dhi:
                dhi = tmax[ty, tx]
    if dlo > dhi:
        return False
    return zmin <= dhi + trunc_neg and zmax >= dlo - trunc_pos


@njit(cache=CACHE, parallel=PARALLEL, fastmath=FASTMATH_NAN_SAFE, nogil=True)
def active_blocks(dims, origin, voxel_size, R, t, fx, fy, cx, cy, width, height, tmin, tmax, tile,
                  trunc_pos, trunc_neg, block, flags, bi0, bi1):
    """Set flags[bi, bj, bk] (a (nbx, nby, nbz) uint8 array) for the blocks with bi0 <= bi < bi1 whose
    voxels may lie in the frame's truncation band (0 for the others).

    R, t map volume coordinates to camera coordinates.
    """
    nby = flags.shape[1]
    nbz = flags.shape[2]
    half = 0.5 * voxel_size
    for bi in prange(bi0, bi1):
        for bj in range(nby):
            for bk in range(nbz):
                lo0 = origin[0] + bi * block * voxel_size - half
                lo1 = origin[1] + bj * block * voxel_size - half
                lo2 = origin[2] + bk * block * voxel_size - half
                hi0 = origin[0] + (min((bi + 1) * block, dims[0]) - 1) * voxel_size + half
                hi1 = origin[1] + (min((bj + 1) * block, dims[1]) - 1) * voxel_size + half
                hi2 = origin[2] + (min((bk + 1) * block, dims[2]) - 1) * voxel_size + half
                if box_in_band(lo0, lo1, lo2, hi0, hi1, hi2, R, t, fx, fy, cx, cy, width, height, tmin, tmax,
                               tile, trunc_pos, trunc_neg):
                    flags[bi, bj, bk] = 1
                else:
                    flags[bi, bj, bk] = 0


@njit(cache=CACHE, parallel=PARALLEL, fastmath=FASTMATH_NAN_SAFE, nogil=True)
def integrate_blocks(sdf, weight, color, use_color, blocks, origin, voxel_size, R, t, fx, fy, cx, cy,
                     depth, image, depth_min, depth_max, trunc_pos, trunc_neg, max_weight, inverse_square,
                     block, tmin, tmax, tile, subdivide):
    """Projective TSDF update of the voxels of the listed (M, 3) blocks; returns voxels updated.

    With ``subdivide`` each block is split into 8 sub-blocks of half its edge, each re-tested against the
    band first (blocks from :func:`active_blocks`); without, blocks are taken whole.
    """
    nx, ny, nz = sdf.shape
    h, w = depth.shape
    counts = np.zeros(len(blocks), dtype=np.int64)
    sub = block // 2 if subdivide else block
    parts = 8 if subdivide else 1
    half = 0.5 * voxel_size
    for b in prange(len(blocks)):
        n = 0
        for s in range(parts):
            i0 = blocks[b, 0] * block + (sub if s & 1 else 0)
            j0 = blocks[b, 1] * block + (sub if s & 2 else 0)
            k0 = blocks[b, 2] * block + (sub if s & 4 else 0)
            i1 = min(i0 + sub, nx)
            j1 = min(j0 + sub, ny)
            k1 = min(k0 + sub, nz)
            if i0 >= i1 or j0 >= j1 or k0 >= k1:
                continue
            if subdivide and not box_in_band(origin[0] + i0 * voxel_size - half, origin[1] + j0 * voxel_size - half,
                               origin[2] + k0 * voxel_size - half, origin[0] + (i1 - 1) * voxel_size + half,
                               origin[1] + (j1 - 1) * voxel_size + half, origin[2] + (k1 - 1) * voxel_size + half,
                               R, t, fx, fy, cx, cy, w, h, tmin, tmax, tile, trunc_pos, trunc_neg):
                continue
            dxk = R[0, 2] * voxel_size
            dyk = R[1, 2] * voxel_size
            dzk = R[2, 2] * voxel_size
            pz0 = origin[2] + k0 * voxel_size
            for i in range(i0, i1):
                px = origin[0] + i * voxel_size
                for j in range(j0, j1):
                    py = origin[1] + j * voxel_size
                    # camera coordinates of voxel (i, j, k0), then one step of R's third column per k
                    x0 = R[0, 0] * px + R[0, 1] * py + R[0, 2] * pz0 + t[0]
                    y0 = R[1, 0] * px + R[1, 1] * py + R[1, 2] * pz0 + t[1]
                    z0 = R[2, 0] * px + R[2, 1] * py + R[2, 2] * pz0 + t[2]
                    for k in range(k0, k1):
                        step = k - k0
                        z = z0 + step * dzk
                        if z <= depth_min:
                            continue
                        iz = 1.0 / z
                        fu = fx * (x0 + step * dxk) * iz + cx + 0.5
                        fv = fy * (y0 + step * dyk) * iz + cy + 0.5
                        if fu < 0.0 or fu >= w or fv < 0.0 or fv >= h:
                            continue
                        u = int(fu)
                        v = int(fv)
                        d = depth[v, u]
                        if not (d >= depth_min and d <= depth_max):
                            continue
                        eta = d - z
                        if eta < -trunc_neg or eta > trunc_pos:
                            continue
                        wn = 1.0 / ((1.0 + d) * (1.0 + d)) if inverse_square else 1.0
                        w0 = weight[i, j, k]
                        wsum = w0 + wn
                        inv_sum = 1.0 / wsum
                        sdf[i, j, k] = (sdf[i, j, k] * w0 + eta * wn) * inv_sum
                        if use_color:
                            for c in range(3):
                                color[i, j, k, c] = np.uint8(
                                    min(255.0, (color[i, j, k, c] * w0 + image[v, u, c] * wn) * inv_sum + 0.5))
                        weight[i, j, k] = min(wsum, max_weight)
                        n += 1
        counts[b] = n
    return counts.sum()


@njit(cache=True, inline="always")
def trilinear(sdf, weight, gx, gy, gz, min_weight):
    """SDF value and gradient (per voxel unit) at grid coordinates; valid when all 8 corners are observed.

    Returns (valid, value, dvalue/dgx, dvalue/dgy, dvalue/dgz).
    """
    nx, ny, nz = sdf.shape
    i = int(math.floor(gx))
    j = int(math.floor(gy))
    k = int(math.floor(gz))
    if i < 0 or j < 0 or k < 0 or i + 1 >= nx or j + 1 >= ny or k + 1 >= nz:
        return False, 0.0, 0.0, 0.0, 0.0
    fx = gx - i
    fy = gy - j
    fz = gz - k
    for a in range(2):
        for b in range(2):
            for c in range(2):
                if weight[i + a, j + b, k + c] <= min_weight:
                    return False, 0.0, 0.0, 0.0, 0.0
    c000 = sdf[i, j, k]
    c100 = sdf[i + 1, j, k]
    c010 = sdf[i, j + 1, k]
    c110 = sdf[i + 1, j + 1, k]
    c001 = sdf[i, j, k + 1]
    c101 = sdf[i + 1, j, k + 1]
    c011 = sdf[i, j + 1, k + 1]
    c111 = sdf[i + 1, j + 1, k + 1]
    # interpolate along x
    c00 = c000 + (c100 - c000) * fx
    c10 = c010 + (c110 - c010) * fx
    c01 = c001 + (c101 - c001) * fx
    c11 = c011 + (c111 - c011) * fx
    c0 = c00 + (c10 - c00) * fy
    c1 = c01 + (c11 - c01) * fy
    value = c0 + (c1 - c0) * fz
    # derivatives of the trilinear interpolant
    d00 = c100 - c000
    d10 = c110 - c010
    d01 = c101 - c001
    d11 = c111 - c011
    ddx = (d00 + (d10 - d00) * fy) * (1 - fz) + (d01 + (d11 - d01) * fy) * fz
    ddy = (c10 - c00) * (1 - fz) + (c11 - c01) * fz
    ddz = c1 - c0
    return True, value, ddx, ddy, ddz


@njit(cache=CACHE, parallel=PARALLEL, fastmath=True)
def sample_points(sdf, weight, points, origin, voxel_size, min_weight):
    """Trilinear SDF (m) and gradient (unitless, m/m) at (N, 3) volume-frame points; (N,) valid flags."""
    n = points.shape[0]
    values = np.zeros(n)
    grads = np.zeros((n, 3))
    valid = np.zeros(n, dtype=np.bool_)
    inv = 1.0 / voxel_size
    for p in prange(n):
        ok, val, gx, gy, gz = trilinear(sdf, weight, (points[p, 0] - origin[0]) * inv,
                                        (points[p, 1] - origin[1]) * inv, (points[p, 2] - origin[2]) * inv,
                                        min_weight)
        if ok:
            valid[p] = True
            values[p] = val
            grads[p, 0] = gx * inv
            grads[p, 1] = gy * inv
            grads[p, 2] = gz * inv
    return values, grads, valid


@njit(cache=CACHE, parallel=PARALLEL, fastmath=True)
def raycast(sdf, weight, origin, voxel_size, R_vc, t_vc, fx, fy, cx, cy, width, height, depth_min, depth_max,
            trunc_pos, min_weight):
    """Ray-cast the zero level: (H, W) depth along the optical axis (0 = no hit) and camera-frame normals.

    R_vc, t_vc map camera coordinates to volume coordinates. Marches in steps of about the SDF value
    (never more than the positive truncation, never less than half a voxel), detects a + to - sign
    change between two observed samples and interpolates the crossing linearly.
    """
    depth = np.zeros((height, width), dtype=np.float32)
    normals = np.zeros((height, width, 3), dtype=np.float32)
    nx, ny, nz = sdf.shape
    inv = 1.0 / voxel_size
    lo = np.empty(3)
    hi = np.empty(3)
    for a in range(3):
        lo[a] = origin[a]
    hi[0] = origin[0] + (nx - 1) * voxel_size
    hi[1] = origin[1] + (ny - 1) * voxel_size
    hi[2] = origin[2] + (nz - 1) * voxel_size
    for v in prange(height):
        for u in range(width):
            rx = (u - cx) / fx
            ry = (v - cy) / fy
            # ray in volume frame parameterised by camera depth z: p = t_vc + z * d
            d0 = R_vc[0, 0] * rx + R_vc[0, 1] * ry + R_vc[0, 2]
            d1 = R_vc[1, 0] * rx + R_vc[1, 1] * ry + R_vc[1, 2]
            d2 = R_vc[2, 0] * rx + R_vc[2, 1] * ry + R_vc[2, 2]
            dn = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            z_in = depth_min
            z_out = depth_max
            dd = (d0, d1, d2)
            empty = False
            for a in range(3):
                da = dd[a]
                oa = t_vc[a]
                if abs(da) < 1e-12:
                    if oa < lo[a] or oa > hi[a]:
                        empty = True
                else:
                    z1 = (lo[a] - oa) / da
                    z2 = (hi[a] - oa) / da
                    if z1 > z2:
                        z1, z2 = z2, z1
                    z_in = max(z_in, z1)
                    z_out = min(z_out, z2)
            if empty or z_in >= z_out:
                continue
            z = z_in
            prev_ok = False
            prev_val = 0.0
            prev_z = z
            min_step = 0.5 * voxel_size / dn
            max_step = trunc_pos / dn
            while z <= z_out:
                gx = (t_vc[0] + z * d0 - origin[0]) * inv
                gy = (t_vc[1] + z * d1 - origin[1]) * inv
                gz = (t_vc[2] + z * d2 - origin[2]) * inv
                ok, val, ga, gb, gc = trilinear(sdf, weight, gx, gy, gz, min_weight)
                if ok and prev_ok and prev_val > 0.0 and val <= 0.0:
                    zh = prev_z + (z - prev_z) * prev_val / (prev_val - val)
                    gx = (t_vc[0] + zh * d0 - origin[0]) * inv
                    gy = (t_vc[1] + zh * d1 - origin[1]) * inv
                    gz = (t_vc[2] + zh * d2 - origin[2]) * inv
                    ok2, val2, ha, hb, hc = trilinear(sdf, weight, gx, gy, gz, min_weight)
                    if ok2:  # else keep the gradient of the sample behind the crossing
                        ga, gb, gc = ha, hb, hc
                    depth[v, u] = zh
                    gn = math.sqrt(ga * ga + gb * gb + gc * gc)
                    if gn > 0:
                        ga /= gn
                        gb /= gn
                        gc /= gn
                        # volume -> camera: R_vc^T
                        normals[v, u, 0] = R_vc[0, 0] * ga + R_vc[1, 0] * gb + R_vc[2, 0] * gc
                        normals[v, u, 1] = R_vc[0, 1] * ga + R_vc[1, 1] * gb + R_vc[2, 1] * gc
                        normals[v, u, 2] = R_vc[0, 2] * ga + R_vc[1, 2] * gb + R_vc[2, 2] * gc
                    break
                prev_ok = ok
                prev_val = val
                prev_z = z
                if ok:
                    step = max(min_step, min(max_step, 0.8 * val / dn))
                else:
                    step = min_step
                z += step
    return depth, normals


@njit(cache=CACHE, fastmath=True)
def gauss_newton_terms(sdf, weight, points, R, t, origin, voxel_size, min_weight, band_pos, band_neg, huber,
                       pivot):
    """Normal equations of the point-to-SDF residuals of (N, 3) camera-frame ``points`` mapped by (R, t) into
    the volume frame: returns (H (6, 6), b (6,), Huber cost sum, points used, centroid (3,) of used points).

    J_i = [(x_i - pivot) x g_i, g_i] with g_i the trilinear SDF gradient; IRLS Huber weights with ``huber``.
    Points whose cell is not fully observed or whose SDF is outside (-band_neg, band_pos) are not used.
    """
    H = np.zeros((6, 6))
    b = np.zeros(6)
    centroid = np.zeros(3)
    cost = 0.0
    n = 0
    inv = 1.0 / voxel_size
    J = np.empty(6)
    for p in range(points.shape[0]):
        px, py, pz = points[p, 0], points[p, 1], points[p, 2]
        x = R[0, 0] * px + R[0, 1] * py + R[0, 2] * pz + t[0]
        y = R[1, 0] * px + R[1, 1] * py + R[1, 2] * pz + t[1]
        z = R[2, 0] * px + R[2, 1] * py + R[2, 2] * pz + t[2]
        ok, r, ga, gb, gc = trilinear(sdf, weight, (x - origin[0]) * inv, (y - origin[1]) * inv,
                                      (z - origin[2]) * inv, min_weight)
        if not ok or r >= band_pos or r <= -band_neg:
            continue
        ga *= inv
        gb *= inv
        gc *= inv
        dx = x - pivot[0]
        dy = y - pivot[1]
        dz = z - pivot[2]
        J[0] = dy * gc - dz * gb
        J[1] = dz * ga - dx * gc
        J[2] = dx * gb - dy * ga
        J[3] = ga
        J[4] = gb
        J[5] = gc
        a = abs(r)
        if a <= huber:
            w = 1.0
            cost += 0.5 * r * r
        else:
            w = huber / a
            cost += huber * (a - 0.5 * huber)
        for i in range(6):
            wi = w * J[i]
            b[i] += wi * r
            for j in range(i, 6):
                H[i, j] += wi * J[j]
        centroid[0] += x
        centroid[1] += y
        centroid[2] += z
        n += 1
    for i in range(6):
        for j in range(i):
            H[i, j] = H[j, i]
    if n:
        centroid /= n
    return H, b, cost, n, centroid


@njit(cache=True)
def subset_faces(faces, keep_face, n_vertices):
    """Faces ``keep_face`` (F,) bool of ``faces`` (F, 3), renumbered onto the vertices they use.

    Returns ``(used (V,) bool, faces (K, 3))``: the vertices some kept face uses, and the kept faces
    indexing ``vertices[used]`` (same integer type as ``faces``).
    """
    used = np.zeros(n_vertices, dtype=np.bool_)
    n_keep = 0
    for f in range(faces.shape[0]):
        if keep_face[f]:
            n_keep += 1
            for c in range(3):
                used[faces[f, c]] = True
    remap = np.full(n_vertices, -1, dtype=np.int64)
    k = 0
    for v in range(n_vertices):
        if used[v]:
            remap[v] = k
            k += 1
    out = np.empty((n_keep, 3), dtype=faces.dtype)
    j = 0
    for f in range(faces.shape[0]):
        if keep_face[f]:
            for c in range(3):
                out[j, c] = remap[faces[f, c]]
            j += 1
    return used, out
