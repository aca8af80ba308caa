"""Compiled (numba) inner loops of the planner: distance-grid lookups and legality tests."""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["trilinear", "grid_closest_points", "state_transforms", "grid_contact_energy", "grid_velvet_energy",
           "legal_states_nested"]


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


@numba.njit(cache=True, inline="always")
def _offset_beyond_grid(values, origin, inv_voxel, x, y, z):  # pragma: no cover - compiled
    """o = (closest surface point of the grid point c nearest to p) - p for a point p outside the grid:
    |o| <= |p - c| + |sdf(c)|, an upper bound of the true offset."""
    nx_, ny_, nz_ = values.shape
    cx = min(max(x, origin[0]), origin[0] + (nx_ - 1) / inv_voxel)
    cy = min(max(y, origin[1]), origin[1] + (ny_ - 1) / inv_voxel)
    cz = min(max(z, origin[2]), origin[2] + (nz_ - 1) / inv_voxel)
    ok, dc, gx, gy, gz = _sample_gradient(values, origin, inv_voxel, cx, cy, cz)
    norm = np.sqrt(gx * gx + gy * gy + gz * gz)
    if norm > 0.0:
        dc /= norm
    return cx - dc * gx - x, cy - dc * gy - y, cz - dc * gz - z


@numba.njit(cache=True, inline="always")
def _normal_to_object(T, m, sg, sp, cp, normals_q, k):  # pragma: no cover - compiled
    """Object-frame direction of finger-local contact normal k of state m (the rotation of :func:`_to_object`)."""
    if sg == 0:
        nx = normals_q[k, 0]
        ny = normals_q[k, 1]
    else:
        sn = sp * sg
        nx = cp * normals_q[k, 0] - sn * normals_q[k, 1]
        ny = sn * normals_q[k, 0] + cp * normals_q[k, 1]
    nz = normals_q[k, 2]
    wx = T[m, 0, 0] * nx + T[m, 0, 1] * ny + T[m, 0, 2] * nz
    wy = T[m, 1, 0] * nx + T[m, 1, 1] * ny + T[m, 1, 2] * nz
    wz = T[m, 2, 0] * nx + T[m, 2, 1] * ny + T[m, 2, 2] * nz
    return wx, wy, wz


@numba.njit(cache=True, inline="always")
def _sample_gradient(values, origin, inv_voxel, x, y, z):  # pragma: no cover - compiled
    """Trilinear value and its analytic gradient (per metre) at (x, y, z); ``inside`` False beyond the grid."""
    nx, ny, nz = values.shape
    fx = (x - origin[0]) * inv_voxel
    fy = (y - origin[1]) * inv_voxel
    fz = (z - origin[2]) * inv_voxel
    if fx < 0.0 or fy < 0.0 or fz < 0.0 or fx > nx - 1 or fy > ny - 1 or fz > nz - 1:
        return False, 0.0, 0.0, 0.0, 0.0
    ix = min(int(fx), nx - 2)
    iy = min(int(fy), ny - 2)
    iz = min(int(fz), nz - 2)
    tx = fx - ix
    ty = fy - iy
    tz = fz - iz
    v000 = values[ix, iy, iz]
    v100 = values[ix + 1, iy, iz]
    v010 = values[ix, iy + 1, iz]
    v110 = values[ix + 1, iy + 1, iz]
    v001 = values[ix, iy, iz + 1]
    v101 = values[ix + 1, iy, iz + 1]
    v011 = values[ix, iy + 1, iz + 1]
    v111 = values[ix + 1, iy + 1, iz + 1]
    c00 = v000 + (v100 - v000) * tx
    c10 = v010 + (v110 - v010) * tx
    c01 = v001 + (v101 - v001) * tx
    c11 = v011 + (v111 - v011) * tx
    c0 = c00 + (c10 - c00) * ty
    c1 = c01 + (c11 - c01) * ty
    d = c0 + (c1 - c0) * tz
    # d/dtx of the interpolant: the same bilinear blend in (ty, tz) of the x-differences, etc.
    dx00 = v100 - v000
    dx10 = v110 - v010
    dx01 = v101 - v001
    dx11 = v111 - v011
    gx = ((dx00 + (dx10 - dx00) * ty) * (1 - tz) + (dx01 + (dx11 - dx01) * ty) * tz) * inv_voxel
    gy = ((c10 - c00) * (1 - tz) + (c11 - c01) * tz) * inv_voxel
    gz = (c1 - c0) * inv_voxel
    return True, d, gx, gy, gz


@numba.njit(cache=True)
def grid_closest_points(values, origin, inv_voxel, points, out, inside):  # pragma: no cover - compiled
    """Closest surface points from the signed-distance grid: c = p - sdf(p) grad / |grad|.

    ``out`` (N, 3) gets the closest points, ``inside`` (N,) False where p lies beyond the grid (or the
    gradient vanishes) and ``out`` is undefined.
    """
    for i in range(points.shape[0]):
        ok, d, gx, gy, gz = _sample_gradient(values, origin, inv_voxel, points[i, 0], points[i, 1], points[i, 2])
        norm = np.sqrt(gx * gx + gy * gy + gz * gz)
        if not ok or norm == 0.0:
            inside[i] = False
            continue
        inside[i] = True
        s = d / norm
        out[i, 0] = points[i, 0] - s * gx
        out[i, 1] = points[i, 1] - s * gy
        out[i, 2] = points[i, 2] - s * gz


@numba.njit(cache=True)
def state_transforms(T_base, chains, states, out):  # pragma: no cover - compiled
    """(M, 4, 4) T_object_gripper = B . Rot_y(roll) . Rot_z(pitch) . Trans(0, -d, 0) of (M, 4) states
    (d, roll, pitch, alpha) around the base frames ``T_base[chains]`` (planner.gripper_transforms)."""
    for m in range(states.shape[0]):
        b = chains[m]
        cr = np.cos(states[m, 1])
        sr = np.sin(states[m, 1])
        cp = np.cos(states[m, 2])
        sp = np.sin(states[m, 2])
        # Rot_y(roll) Rot_z(pitch), row by row.
        a00 = cr * cp
        a01 = -cr * sp
        a02 = sr
        a10 = sp
        a11 = cp
        a12 = 0.0
        a20 = -sr * cp
        a21 = sr * sp
        a22 = cr
        for i in range(3):
            r0 = T_base[b, i, 0]
            r1 = T_base[b, i, 1]
            r2 = T_base[b, i, 2]
            out[m, i, 0] = r0 * a00 + r1 * a10 + r2 * a20
            out[m, i, 1] = r0 * a01 + r1 * a11 + r2 * a21
            out[m, i, 2] = r0 * a02 + r1 * a12 + r2 * a22
            out[m, i, 3] = T_base[b, i, 3] - states[m, 0] * out[m, i, 1]
        out[m, 3, 0] = 0.0
        out[m, 3, 1] = 0.0
        out[m, 3, 2] = 0.0
        out[m, 3, 3] = 1.0


@numba.njit(cache=True)
def grid_contact_energy(T, alpha, signs, q, joints, normals_q, values, origin, inv_voxel, inv_scale,
                        touch_epsilon, out):  # pragma: no cover - compiled
    """Eq. 1 of M states with closest points from the signed-distance grid.

    Args:
        T: (M, 4, 4) T_object_gripper; alpha: (M,) openings.
        signs / q / joints: (C,) finger sign, (C, 3) finger-local contacts mirrored for the minus finger,
            (C, 3) joint offsets (zero on the palm): gripper point = Rot_z(sign alpha) q + joint;
            normals_q: (C, 3) their outward normals mirrored the same way (gripper normal = Rot_z(sign alpha) n).
        values / origin / inv_voxel: the signed-distance grid; inv_scale: 1 / s of Eq. 1.
        touch_epsilon: below this distance a contact touches (no direction term).
        out: (M,) energies. A contact beyond the grid uses the closest point of its clamp onto the
            grid (an approximation of at most the margin's order, only for contacts >= the margin off).

    With o = c - p = -sdf(p) g/|g|: |o| = |sdf(p)| and cos(n, o) = -sign(sdf) n . g/|g|.
    """
    for m in range(T.shape[0]):
        a = alpha[m]
        cp = np.cos(a)
        sp = np.sin(a)
        total = 0.0
        for k in range(signs.shape[0]):
            x, y, z = _to_object(T, m, signs[k], sp, cp, q, joints, k)
            ok, d, gx, gy, gz = _sample_gradient(values, origin, inv_voxel, x, y, z)
            if not ok:
                # Beyond the grid: an upper bound of o (> margin / s in E anyway; returned grasps are rechecked exactly).
                ox, oy, oz = _offset_beyond_grid(values, origin, inv_voxel, x, y, z)
                d = np.sqrt(ox * ox + oy * oy + oz * oz)
                # Express o as -d * g so the common code below applies (g along -o, d > 0).
                gx = -ox
                gy = -oy
                gz = -oz
            dist = abs(d)
            if dist > touch_epsilon:
                wx, wy, wz = _normal_to_object(T, m, signs[k], sp, cp, normals_q, k)
                norm = np.sqrt(gx * gx + gy * gy + gz * gz)
                cos = 0.0
                if norm > 0.0:
                    cos = (wx * gx + wy * gy + wz * gz) / norm
                    if d > 0.0:
                        cos = -cos
                total += 1.0 - cos
            total += dist * inv_scale
        out[m] = total


@numba.njit(cache=True)
def legal_states_nested(T, alpha, signs, q, joints, box_signs, box_q, box_joints, box_start, box_radius,
                        sub_q, sub_joints, group_sub_start, sub_start, sub_radius,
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
        sub_q / sub_joints / group_sub_start / sub_start / sub_radius: a second level of groups
            inside each box, tested the same way before their samples.
        values / origin / inv_voxel / outside: the object's signed-distance grid.
        min_distance: a sample is in collision when its grid distance is below this (-tolerance).
        corner_*: the boxes' corners, tested against the table plane z >= support_z.
        out: (M,) bool result.

    A (sub-)group is skipped only if none of its samples can be below ``min_distance`` <= 0 (the
    distance is 1-Lipschitz), so every sample is still cleared; the sub-group centres (inside the
    convex box, on its face for one-face sub-groups) are tested too. Serial on purpose: numba's
    parallel loop was slower on the few hundred states per call the planner makes.

    The groups' samples share their finger's rigid map (object <- finger-local), composed once per
    finger and state (groups are ordered finger by finger, so it changes a few times per state).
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
            last = 2  # no finger map yet
            m00 = m01 = m02 = m03 = m10 = m11 = m12 = m13 = m20 = m21 = m22 = m23 = 0.0
            for b in range(box_signs.shape[0]):
                sg = box_signs[b]
                if sg != last:
                    # object <- finger-local: T . [Rot_z(sg alpha) | joint]
                    last = sg
                    sn = sp * sg
                    c = cp if sg != 0 else 1.0
                    jx = box_joints[b, 0]
                    jy = box_joints[b, 1]
                    jz = box_joints[b, 2]
                    m00 = T[m, 0, 0] * c + T[m, 0, 1] * sn
                    m01 = -T[m, 0, 0] * sn + T[m, 0, 1] * c
                    m02 = T[m, 0, 2]
                    m03 = T[m, 0, 0] * jx + T[m, 0, 1] * jy + T[m, 0, 2] * jz + T[m, 0, 3]
                    m10 = T[m, 1, 0] * c + T[m, 1, 1] * sn
                    m11 = -T[m, 1, 0] * sn + T[m, 1, 1] * c
                    m12 = T[m, 1, 2]
                    m13 = T[m, 1, 0] * jx + T[m, 1, 1] * jy + T[m, 1, 2] * jz + T[m, 1, 3]
                    m20 = T[m, 2, 0] * c + T[m, 2, 1] * sn
                    m21 = -T[m, 2, 0] * sn + T[m, 2, 1] * c
                    m22 = T[m, 2, 2]
                    m23 = T[m, 2, 0] * jx + T[m, 2, 1] * jy + T[m, 2, 2] * jz + T[m, 2, 3]
                x = m00 * box_q[b, 0] + m01 * box_q[b, 1] + m02 * box_q[b, 2] + m03
                y = m10 * box_q[b, 0] + m11 * box_q[b, 1] + m12 * box_q[b, 2] + m13
                z = m20 * box_q[b, 0] + m21 * box_q[b, 1] + m22 * box_q[b, 2] + m23
                d = _sample(values, origin, inv_voxel, x, y, z, outside)
                if d >= box_radius[b]:
                    continue
                if d < min_distance:
                    ok = False
                    break
                for j in range(group_sub_start[b], group_sub_start[b + 1]):
                    x = m00 * sub_q[j, 0] + m01 * sub_q[j, 1] + m02 * sub_q[j, 2] + m03
                    y = m10 * sub_q[j, 0] + m11 * sub_q[j, 1] + m12 * sub_q[j, 2] + m13
                    z = m20 * sub_q[j, 0] + m21 * sub_q[j, 1] + m22 * sub_q[j, 2] + m23
                    d = _sample(values, origin, inv_voxel, x, y, z, outside)
                    if d >= sub_radius[j]:
                        continue
                    if d < min_distance:
                        ok = False
                        break
                    for k in range(sub_start[j], sub_start[j + 1]):
                        x = m00 * q[k, 0] + m01 * q[k, 1] + m02 * q[k, 2] + m03
                        y = m10 * q[k, 0] + m11 * q[k, 1] + m12 * q[k, 2] + m13
                        z = m20 * q[k, 0] + m21 * q[k, 1] + m22 * q[k, 2] + m23
                        if _sample(values, origin, inv_voxel, x, y, z, outside) < min_distance:
                            ok = False
                            break
                    if not ok:
                        break
                if not ok:
                    break
        out[m] = ok


@numba.njit(cache=True, inline="always")
def _antipodal_side(mx, my, mz, ux, uy, uz, cone_rad):  # pragma: no cover - compiled
    """Angle (rad) by which the surface normal (mx, my, mz) lies outside the friction cone about u."""
    c = mx * ux + my * uy + mz * uz
    c = min(1.0, max(-1.0, c))
    return max(0.0, np.arccos(c) - cone_rad)


@numba.njit(cache=True)
def grid_velvet_energy(T, alpha, signs, q, joints, normals_q, pair_plus, pair_minus, width_a, width_b, values, origin,
                       inv_voxel, inv_scale, alignment_weight, cone_rad, antipodal_weight, push_weight, line_weight,
                       center_of_mass, inv_lever_scale, touch_epsilon, out):  # pragma: no cover - compiled
    """The velvet energy (velvet.grasping.energy.velvet_energy) of M states on the signed-distance grid.

    Arguments as :func:`grid_contact_energy`, plus ``pair_plus`` / ``pair_minus`` (P,) contact
    indices of the opposing pairs, the alignment weight, the friction cone's half angle (rad) and
    the antipodal and push weights (per radian outside the cone), the object's (3,) centre of mass
    and 1 / the lever scale (the gravity term; 0 switches it off), ``width_a`` / ``width_b`` (W,) the
    width pairs of the line term and its weight. Surface normals at the closest points are the grid's
    normalised gradient (beyond the grid: -o / |o|).
    """
    n_c = signs.shape[0]
    dists = np.empty(n_c)
    qx = np.empty(n_c)
    qy = np.empty(n_c)
    qz = np.empty(n_c)
    mx = np.empty(n_c)
    my = np.empty(n_c)
    mz = np.empty(n_c)
    for m in range(T.shape[0]):
        a = alpha[m]
        cp = np.cos(a)
        sp = np.sin(a)
        total = 0.0
        for k in range(n_c):
            x, y, z = _to_object(T, m, signs[k], sp, cp, q, joints, k)
            ok, d, gx, gy, gz = _sample_gradient(values, origin, inv_voxel, x, y, z)
            norm = np.sqrt(gx * gx + gy * gy + gz * gz)
            if ok and norm > 0.0:
                gx /= norm
                gy /= norm
                gz /= norm
                ox = -d * gx
                oy = -d * gy
                oz = -d * gz
                mx[k] = gx
                my[k] = gy
                mz[k] = gz
            else:
                ox, oy, oz = _offset_beyond_grid(values, origin, inv_voxel, x, y, z)
                on = np.sqrt(ox * ox + oy * oy + oz * oz) + 1e-300
                mx[k] = -ox / on
                my[k] = -oy / on
                mz[k] = -oz / on
            qx[k] = x + ox
            qy[k] = y + oy
            qz[k] = z + oz
            dist = np.sqrt(ox * ox + oy * oy + oz * oz)
            dists[k] = dist
            wx, wy, wz = _normal_to_object(T, m, signs[k], sp, cp, normals_q, k)
            if dist > touch_epsilon:
                cos = (wx * ox + wy * oy + wz * oz) / dist
                total += alignment_weight * (1.0 - cos)
            total += dist * inv_scale
            # the contact pushes along its normal w: within the cone about the inward surface normal
            total += push_weight * _antipodal_side(wx, wy, wz, -mx[k], -my[k], -mz[k], cone_rad)
        for w in range(width_a.shape[0]):
            total += line_weight * abs(dists[width_a[w]] - dists[width_b[w]]) * inv_scale
        ax = 0.0
        ay = 0.0
        az = 0.0
        px = 0.0
        py = 0.0
        pz = 0.0
        for p in range(pair_plus.shape[0]):
            i = pair_plus[p]
            j = pair_minus[p]
            ux = qx[i] - qx[j]
            uy = qy[i] - qy[j]
            uz = qz[i] - qz[j]
            ax += ux
            ay += uy
            az += uz
            px += 0.5 * (qx[i] + qx[j])
            py += 0.5 * (qy[i] + qy[j])
            pz += 0.5 * (qz[i] + qz[j])
            un = np.sqrt(ux * ux + uy * uy + uz * uz)
            if un > touch_epsilon:
                ux /= un
                uy /= un
                uz /= un
                total += antipodal_weight * (_antipodal_side(mx[i], my[i], mz[i], ux, uy, uz, cone_rad)
                                             + _antipodal_side(mx[j], my[j], mz[j], -ux, -uy, -uz, cone_rad))
            else:  # both contacts meet the surface at one point: no grip across the object
                total += antipodal_weight * 2.0 * (0.5 * np.pi - cone_rad)
        an = np.sqrt(ax * ax + ay * ay + az * az)
        if inv_lever_scale > 0.0 and pair_plus.shape[0] > 0 and an > touch_epsilon:
            total += _gravity_lever(center_of_mass, px / pair_plus.shape[0], py / pair_plus.shape[0],
                                    pz / pair_plus.shape[0], ax / an, ay / an, az / an) * inv_lever_scale
        out[m] = total


@numba.njit(cache=True, inline="always")
def _gravity_lever(c, px, py, pz, ux, uy, uz):  # pragma: no cover - compiled
    """Lever (m) of gravity (object frame -z) about the grasp axis through (px, py, pz) along unit u:
    the centre of mass's horizontal offset across the axis (a static torque) plus its height above
    the axis (an inverted pendulum: any tilt grows), see velvet.grasping.energy.gravity_lever."""
    rx = c[0] - px
    ry = c[1] - py
    rz = c[2] - pz
    along = rx * ux + ry * uy + rz * uz
    rx -= along * ux  # the part of r perpendicular to the axis
    ry -= along * uy
    rz -= along * uz
    # r x z . u = ry ux - rx uy: the horizontal offset across the axis
    across = abs(ry * ux - rx * uy)
    return across + max(rz, 0.0)
