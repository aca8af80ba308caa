"""numba kernels of the per-observation model (velvet.acquisition.observation): depth sampling over
a marker, the inverse-depth plane fit, and the Gauss-Newton pose refinement.

They do exactly what the documented numpy formulation in observation.py describes, without the
per-call overhead of hundreds of small numpy operations (a 200-view x 20-marker recording has
4 000 observations). Conventions: right perturbation T Exp(xi), xi = (omega, v); corner order
TL, TR, BR, BL; rays (x_n, y_n, 1); plane 1/z = p . ray.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def depth_samples(H, half, n, depth, min_valid_m):
    """Grid of n x n points over [-half, half]^2 of the marker plane mapped by homography H (3, 3)
    to integer pixels; returns (u (M,), v (M,), z (M,)) of the samples with depth > min_valid_m."""
    height, width = depth.shape
    us = np.empty(n * n, np.int64)
    vs = np.empty(n * n, np.int64)
    zs = np.empty(n * n, np.float64)
    m = 0
    step = 2.0 * half / (n - 1)
    for i in range(n):
        y = -half + i * step
        for j in range(n):
            x = -half + j * step
            w = H[2, 0] * x + H[2, 1] * y + H[2, 2]
            if w == 0.0:
                continue
            u = int(np.rint((H[0, 0] * x + H[0, 1] * y + H[0, 2]) / w))
            v = int(np.rint((H[1, 0] * x + H[1, 1] * y + H[1, 2]) / w))
            if u < 0 or u >= width or v < 0 or v >= height:
                continue
            z = depth[v, u]
            if not (z > min_valid_m):  # also rejects NaN
                continue
            us[m] = u
            vs[m] = v
            zs[m] = z
            m += 1
    return us[:m], vs[:m], zs[:m]


@numba.njit(cache=True)
def fit_plane(rays, z, sigma_z, factor, k_sigma, min_range, max_range, min_points, rounds):
    """Weighted LS of 1/z = p . ray (sigma(1/z) = sigma_z / z^2, variance x factor), with rejection
    of samples beyond k_sigma sigma_z and within that margin of the range limits; up to ``rounds``
    refits. Returns (p (3,), information (3, 3), inlier mask (N,), ok)."""
    n = len(z)
    inl = np.ones(n, np.bool_)
    p = np.zeros(3)
    info = np.zeros((3, 3))
    for _ in range(rounds):
        info[:] = 0.0
        rhs = np.zeros(3)
        count = 0
        for i in range(n):
            if not inl[i]:
                continue
            w = (z[i] * z[i] / sigma_z[i]) ** 2 / factor
            g0, g1, g2 = rays[i, 0], rays[i, 1], rays[i, 2]
            info[0, 0] += w * g0 * g0
            info[0, 1] += w * g0 * g1
            info[0, 2] += w * g0 * g2
            info[1, 1] += w * g1 * g1
            info[1, 2] += w * g1 * g2
            info[2, 2] += w * g2 * g2
            iz = 1.0 / z[i]
            rhs[0] += w * g0 * iz
            rhs[1] += w * g1 * iz
            rhs[2] += w * g2 * iz
            count += 1
        if count < min_points:
            return p, info, inl, False
        info[1, 0] = info[0, 1]
        info[2, 0] = info[0, 2]
        info[2, 1] = info[1, 2]
        if abs(np.linalg.det(info)) < 1e-300:
            return p, info, inl, False
        p = np.linalg.solve(info, rhs)
        changed = False
        for i in range(n):
            denom = rays[i, 0] * p[0] + rays[i, 1] * p[1] + rays[i, 2] * p[2]
            keep = False
            if denom > 0.0:
                predicted = 1.0 / denom
                margin = k_sigma * sigma_z[i]
                keep = (abs(z[i] - predicted) <= margin and predicted >= min_range + margin
                        and predicted <= max_range - margin)
            if keep != inl[i]:
                changed = True
                inl[i] = keep
        if not changed:
            return p, info, inl, True
    # the last round changed the mask: refit on it
    info[:] = 0.0
    rhs = np.zeros(3)
    count = 0
    for i in range(n):
        if not inl[i]:
            continue
        w = (z[i] * z[i] / sigma_z[i]) ** 2 / factor
        for a in range(3):
            rhs[a] += w * rays[i, a] / z[i]
            for b in range(3):
                info[a, b] += w * rays[i, a] * rays[i, b]
        count += 1
    if count < min_points or abs(np.linalg.det(info)) < 1e-300:
        return p, info, inl, False
    p = np.linalg.solve(info, rhs)
    return p, info, inl, True


@numba.njit(cache=True)
def _skew(a):
    out = np.zeros((3, 3))
    out[0, 1], out[0, 2] = -a[2], a[1]
    out[1, 0], out[1, 2] = a[2], -a[0]
    out[2, 0], out[2, 1] = -a[1], a[0]
    return out


@numba.njit(cache=True)
def exp_se3(xi):
    """(4, 4) Exp of a twist (omega, v), as velvet.geometry.exp_se3."""
    omega = xi[:3]
    v = xi[3:6]
    theta = np.sqrt(omega[0] ** 2 + omega[1] ** 2 + omega[2] ** 2)
    W = _skew(omega)
    W2 = W @ W
    if theta < 1e-10:
        R = np.eye(3) + W
        V = np.eye(3) + 0.5 * W
    else:
        a = np.sin(theta) / theta
        b = (1.0 - np.cos(theta)) / theta**2
        c = (theta - np.sin(theta)) / theta**3
        R = np.eye(3) + a * W + b * W2
        V = np.eye(3) + b * W + c * W2
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = V @ v
    return T


@numba.njit(cache=True)
def _residuals_jacobian(T, scale, corners_marker, corners_px, fx, fy, cx, cy, sigma_px, has_plane, plane_p,
                        sqrt_info, n_params, r, J):
    """Fill r (11,) and J (11, 7) (rows 8..10 only with a plane); returns the number of rows."""
    R = T[:3, :3]
    t = T[:3, 3]
    for k in range(11):
        r[k] = 0.0
        for c in range(7):
            J[k, c] = 0.0
    for i in range(4):
        p = (1.0 + scale) * corners_marker[i]
        pc = R @ p + t
        x, y, z = pc[0], pc[1], pc[2]
        r[2 * i] = (fx * x / z + cx - corners_px[i, 0]) / sigma_px
        r[2 * i + 1] = (fy * y / z + cy - corners_px[i, 1]) / sigma_px
        dproj = np.zeros((2, 3))
        dproj[0, 0] = fx / z
        dproj[0, 2] = -fx * x / z**2
        dproj[1, 1] = fy / z
        dproj[1, 2] = -fy * y / z**2
        dpoint = np.zeros((3, 7))
        dpoint[:, :3] = -(R @ _skew(p))
        dpoint[:, 3:6] = R
        dpoint[:, 6] = R @ corners_marker[i]
        block = dproj @ dpoint
        for c in range(n_params):
            J[2 * i, c] = block[0, c] / sigma_px
            J[2 * i + 1, c] = block[1, c] / sigma_px
    if not has_plane:
        return 8
    n = R[:, 2].copy()
    d = n[0] * t[0] + n[1] * t[1] + n[2] * t[2]
    # omega x e3 = (omega_y, -omega_x, 0)
    cross = np.zeros((3, 3))
    cross[0, 1] = 1.0
    cross[1, 0] = -1.0
    dn = R @ cross
    s = R.T @ t
    dd = cross.T @ s
    Jp = np.zeros((3, 7))
    for a in range(3):
        for c in range(3):
            Jp[a, c] = dn[a, c] / d - n[a] * dd[c] / d**2
        Jp[a, 5] = -n[a] / d**2
    diff = n / d - plane_p
    rp = sqrt_info @ diff
    Jw = sqrt_info @ Jp
    for a in range(3):
        r[8 + a] = rp[a]
        for c in range(n_params):
            J[8 + a, c] = Jw[a, c]
    return 11


@numba.njit(cache=True)
def refine(T0, corners_marker, corners_px, fx, fy, cx, cy, sigma_px, has_plane, plane_p, sqrt_info, fit_scale,
           max_iterations, step_tol):
    """Gauss-Newton on T Exp(xi) (and the corner scale). Returns (T, scale, H (n, n) at the optimum,
    ok); n = 7 with the scale, else 6."""
    n_params = 7 if fit_scale else 6
    T = T0.copy()
    scale = 0.0
    r = np.zeros(11)
    J = np.zeros((11, 7))
    H = np.zeros((n_params, n_params))
    for _ in range(max_iterations):
        rows = _residuals_jacobian(T, scale, corners_marker, corners_px, fx, fy, cx, cy, sigma_px, has_plane,
                                   plane_p, sqrt_info, n_params, r, J)
        Jr = J[:rows, :n_params]
        H = Jr.T @ Jr
        g = Jr.T @ r[:rows]
        if abs(np.linalg.det(H)) < 1e-300:
            return T0, 0.0, H, False
        step = -np.linalg.solve(H, g)
        xi = np.zeros(6)
        xi[:] = step[:6]
        T = T @ exp_se3(xi)
        if fit_scale:
            scale += step[6]
        if np.sqrt(np.sum(step**2)) < step_tol:
            return T, scale, H, True
    rows = _residuals_jacobian(T, scale, corners_marker, corners_px, fx, fy, cx, cy, sigma_px, has_plane,
                               plane_p, sqrt_info, n_params, r, J)
    Jr = J[:rows, :n_params]
    return T, scale, Jr.T @ Jr, True
