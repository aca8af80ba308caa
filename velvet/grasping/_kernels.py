"""Compiled (numba) inner loops of the planner: distance-grid lookups and legality tests."""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["trilinear", "legal_states"]


@numba.njit(cache=True, inline="always")
def _sample(values, origin, inv_voxel, x, y, z, outside):  # pragma: no cover - compiled
    nx, ny, nz = values.shape
    fx = (x - origin[0]) * inv_voxel
    fy = (y - origin[1]) * inv_voxel
    fz = (z - origin[2]) * inv_voxel
    if fx < 0.0 or fy < 0.0 or fz < 0.0 or fx > nx - 1 or fy > ny - 1 or fz > nz - 1:
        return outside
    ix = min(int(fx), nx - 2)
    iy = min(int(fy), ny - 2)
    iz = min(int(fz), nz - 2)
    tx = fx - ix
    ty = fy - iy
    tz = fz - iz
    c00 = values[ix, iy, iz] * (1 - tx) + values[ix + 1, iy, iz] * tx
    c10 = values[ix, iy + 1, iz] * (1 - tx) + values[ix + 1, iy + 1, iz] * tx
    c01 = values[ix, iy, iz + 1] * (1 - tx) + values[ix + 1, iy, iz + 1] * tx
    c11 = values[ix, iy + 1, iz + 1] * (1 - tx) + values[ix + 1, iy + 1, iz + 1] * tx
    c0 = c00 * (1 - ty) + c10 * ty
    c1 = c01 * (1 - ty) + c11 * ty
    return c0 * (1 - tz) + c1 * tz


@numba.njit(cache=True)
def trilinear(values, origin, inv_voxel, points, outside, out):  # pragma: no cover - compiled
    """Trilinear interpolation of a (nx, ny, nz) grid at (N, 3) points; ``outside`` beyond it."""
    for i in range(points.shape[0]):
        out[i] = _sample(values, origin, inv_voxel, points[i, 0], points[i, 1], points[i, 2], outside)


@numba.njit(cache=True, inline="always")
def _to_object(T, m, sg, sp, cp, q, joints, k):  # pragma: no cover - compiled
    """Object-frame point of finger-local sample k of state m (gripper point = Rot_z(sign alpha) q + joint)."""
    if sg == 0:
        gx = q[k, 0]
        gy = q[k, 1]
    else:
        sn = sp * sg
        gx = cp * q[k, 0] - sn * q[k, 1] + joints[k, 0]
        gy = sn * q[k, 0] + cp * q[k, 1] + joints[k, 1]
    gz = q[k, 2] + joints[k, 2]
    x = T[m, 0, 0] * gx + T[m, 0, 1] * gy + T[m, 0, 2] * gz + T[m, 0, 3]
    y = T[m, 1, 0] * gx + T[m, 1, 1] * gy + T[m, 1, 2] * gz + T[m, 1, 3]
    z = T[m, 2, 0] * gx + T[m, 2, 1] * gy + T[m, 2, 2] * gz + T[m, 2, 3]
    return x, y, z


@numba.njit(cache=True)
def legal_states(T, alpha, signs, q, joints, box_signs, box_q, box_joints, box_start, box_radius,
                 values, origin, inv_voxel, outside, min_distance,
                 corner_signs, corner_q, corner_joints, support_z, out):  # pragma: no cover - compiled
    """Legality of M gripper states, stopping at the first offending sample of each state.

    Args:
        T: (M, 4, 4) T_object_gripper; alpha: (M,) openings.
        signs / q / joints: (P,) finger sign, (P, 3) finger-local samples mirrored for the minus
            finger, (P, 3) joint offsets (zero for palm samples): gripper point = Rot_z(sign alpha) q + joint.
        box_*: the same for the boxes' centres, ``box_start`` (B + 1,) sample ranges and
            ``box_radius`` (B,) circumscribed radii: a box whose centre is farther than its radius
            from the object is skipped, one whose centre is inside collides.
        values / origin / inv_voxel / outside: the object's signed-distance grid.
        min_distance: a sample is in collision when its grid distance is below this (-tolerance).
        corner_*: the boxes' corners, tested against the table plane z >= support_z.
        out: (M,) bool result.

    Serial on purpose: numba's parallel loop was 8x slower here (thread start-up per call on a
    shared 2-core machine, with calls of a few hundred states).
    """
    for m in range(T.shape[0]):
        ok = True
        a = alpha[m]
        cp = np.cos(a)
        sp = np.sin(a)
        for k in range(corner_signs.shape[0]):
            x, y, z = _to_object(T, m, corner_signs[k], sp, cp, corner_q, corner_joints, k)
            if z < support_z:
                ok = False
                break
        if ok:
            for b in range(box_signs.shape[0]):
                x, y, z = _to_object(T, m, box_signs[b], sp, cp, box_q, box_joints, b)
                d = _sample(values, origin, inv_voxel, x, y, z, outside)
                if d >= box_radius[b]:
                    continue
                if d < min_distance:
                    ok = False
                    break
                for k in range(box_start[b], box_start[b + 1]):
                    x, y, z = _to_object(T, m, signs[k], sp, cp, q, joints, k)
                    if _sample(values, origin, inv_voxel, x, y, z, outside) < min_distance:
                        ok = False
                        break
                if not ok:
                    break
        out[m] = ok
