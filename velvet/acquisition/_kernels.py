"""numba kernels of the per-observation model (velvet.acquisition.observation): depth sampling over
a marker, the inverse-depth plane fit, and the Gauss-Newton pose refinement.

They do exactly what the documented formulation in observation.py describes, without the per-call
overhead of hundreds of small numpy operations (a 200-view x 20-marker recording has 4 000
observations). Written with explicit loops and a hand-rolled Cholesky solve (no np.linalg, no
``@`` on views) so that they compile in seconds and once (``cache=True``). Conventions: right
perturbation T Exp(xi), xi = (omega, v); corner order TL, TR, BR, BL; rays (x_n, y_n, 1); plane
1/z = p . ray. Every array argument is C-contiguous float64 (depth: float32).
"""

from __future__ import annotations

import numba
import numpy as np

_NJIT = dict(cache=True, nogil=True, fastmath=False)


@numba.njit(**_NJIT)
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
            u = int(np.floor((H[0, 0] * x + H[0, 1] * y + H[0, 2]) / w + 0.5))
            v = int(np.floor((H[1, 0] * x + H[1, 1] * y + H[1, 2]) / w + 0.5))
            if u < 0 or u >= width or v < 0 or v >= height:
                continue
            z = np.float64(depth[v, u])
            if not (z > min_valid_m):  # also rejects NaN
                continue
            us[m] = u
            vs[m] = v
            zs[m] = z
            m += 1
    return us[:m], vs[:m], zs[:m]


@numba.njit(**_NJIT)
def cholesky_solve(A, b, n):
    """Solve A x = b for the leading n x n block of a symmetric positive definite A; (x, ok)."""
    L = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1):
            acc = A[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            if i == j:
                if acc <= 0.0:
                    return np.zeros(n), False
                L[i, i] = np.sqrt(acc)
            else:
                L[i, j] = acc / L[j, j]
    y = np.zeros(n)
    for i in range(n):
        acc = b[i]
        for k in range(i):
            acc -= L[i, k] * y[k]
        y[i] = acc / L[i, i]
    x = np.zeros(n)
    for i in range(n - 1, -1, -1):
        acc = y[i]
        for k in range(i + 1, n):
            acc -= L[k, i] * x[k]
        x[i] = acc / L[i, i]
    return x, True


@numba.njit(**_NJIT)
def _accumulate_plane(rays, z, weights, inliers, info, rhs):
    for a in range(3):
        rhs[a] = 0.0
        for b in range(3):
            info[a, b] = 0.0
    count = 0
    for i in range(len(z)):
        if not inliers[i]:
            continue
        w = weights[i]
        iz = 1.0 / z[i]
        for a in range(3):
            rhs[a] += w * rays[i, a] * iz
            for b in range(3):
                info[a, b] += w * rays[i, a] * rays[i, b]
        count += 1
    return count


@numba.njit(**_NJIT)
def fit_plane(rays, z, sigma_z, factor, k_sigma, min_range, max_range, min_points, rounds):
    """Weighted LS of 1/z = p . ray (sigma(1/z) = sigma_z / z^2, variance x factor), with rejection
    of samples beyond k_sigma sigma_z and within that margin of the range limits, refitted until the
    inliers settle (at most ``rounds`` + 1 fits). Returns (p (3,), information (3, 3), inliers, ok)."""
    n = len(z)
    inliers = np.ones(n, np.bool_)
    weights = np.empty(n)
    for i in range(n):
        weights[i] = (z[i] * z[i] / sigma_z[i]) ** 2 / factor
    info = np.zeros((3, 3))
    rhs = np.zeros(3)
    p = np.zeros(3)
    for round_ in range(rounds + 1):
        if _accumulate_plane(rays, z, weights, inliers, info, rhs) < min_points:
            return p, info, inliers, False
        p, ok = cholesky_solve(info, rhs, 3)
        if not ok:
            return p, info, inliers, False
        if round_ == rounds:
            break
        changed = False
        for i in range(n):
            denom = rays[i, 0] * p[0] + rays[i, 1] * p[1] + rays[i, 2] * p[2]
            keep = False
            if denom > 0.0:
                predicted = 1.0 / denom
                margin = k_sigma * sigma_z[i]
                keep = (abs(z[i] - predicted) <= margin and predicted >= min_range + margin
                        and predicted <= max_range - margin)
            if keep != inliers[i]:
                changed = True
                inliers[i] = keep
        if not changed:
            break
    return p, info, inliers, True


@numba.njit(**_NJIT)
def _rotation_exp(omega, R):
    """Fill R (3, 3) with Exp(omega) and return (a, b, c) of the SE(3) V matrix."""
    theta = np.sqrt(omega[0] ** 2 + omega[1] ** 2 + omega[2] ** 2)
    W = np.zeros((3, 3))
    W[0, 1], W[0, 2] = -omega[2], omega[1]
    W[1, 0], W[1, 2] = omega[2], -omega[0]
    W[2, 0], W[2, 1] = -omega[1], omega[0]
    if theta < 1e-10:
        a, b, c = 1.0, 0.5, 1.0 / 6.0
    else:
        a = np.sin(theta) / theta
        b = (1.0 - np.cos(theta)) / theta**2
        c = (theta - np.sin(theta)) / theta**3
    for i in range(3):
        for j in range(3):
            W2 = 0.0
            for k in range(3):
                W2 += W[i, k] * W[k, j]
            R[i, j] = (1.0 if i == j else 0.0) + a * W[i, j] + b * W2
    return W, b, c


@numba.njit(**_NJIT)
def retract(T, xi):
    """T Exp(xi) for a (4, 4) T and a twist (omega, v): returns a new (4, 4) array."""
    dR = np.zeros((3, 3))
    W, b, c = _rotation_exp(xi[:3], dR)
    dt = np.zeros(3)
    for i in range(3):
        acc = xi[3 + i]
        for j in range(3):
            W2 = 0.0
            for k in range(3):
                W2 += W[i, k] * W[k, j]
            acc += (b * W[i, j] + c * W2) * xi[3 + j]
        dt[i] = acc
    out = np.eye(4)
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for k in range(3):
                acc += T[i, k] * dR[k, j]
            out[i, j] = acc
        acc = T[i, 3]
        for k in range(3):
            acc += T[i, k] * dt[k]
        out[i, 3] = acc
    return out


@numba.njit(**_NJIT)
def _normal_equations(T, scale, corners_marker, corners_px, fx, fy, cx, cy, sigma_px, has_plane, plane_p,
                      sqrt_info, n_params, H, g):
    """Accumulate H = J^T J and g = J^T r of the whitened residuals at (T, scale); returns r^T r."""
    for a in range(7):
        g[a] = 0.0
        for b in range(7):
            H[a, b] = 0.0
    cost = 0.0
    row = np.zeros(7)
    for i in range(4):
        p0 = corners_marker[i, 0] * (1.0 + scale)
        p1 = corners_marker[i, 1] * (1.0 + scale)
        p2 = corners_marker[i, 2] * (1.0 + scale)
        x = T[0, 0] * p0 + T[0, 1] * p1 + T[0, 2] * p2 + T[0, 3]
        y = T[1, 0] * p0 + T[1, 1] * p1 + T[1, 2] * p2 + T[1, 3]
        z = T[2, 0] * p0 + T[2, 1] * p1 + T[2, 2] * p2 + T[2, 3]
        for axis in range(2):
            if axis == 0:
                residual = (fx * x / z + cx - corners_px[i, 0]) / sigma_px
                d = (fx / z, 0.0, -fx * x / z**2)
            else:
                residual = (fy * y / z + cy - corners_px[i, 1]) / sigma_px
                d = (0.0, fy / z, -fy * y / z**2)
            # d(point)/d omega = -R [p]x, d(point)/dv = R, d(point)/d scale = R p0_unscaled
            for c in range(3):
                # column c of R [p]x: R @ (e_c x p) ... written out: [p]x e_c = p x e_c reversed sign
                ex = (1.0 if c == 0 else 0.0, 1.0 if c == 1 else 0.0, 1.0 if c == 2 else 0.0)
                # -R [p]x e_c = -R (p x e_c) = R (e_c x p)
                q0 = ex[1] * p2 - ex[2] * p1
                q1 = ex[2] * p0 - ex[0] * p2
                q2 = ex[0] * p1 - ex[1] * p0
                acc = 0.0
                for k in range(3):
                    acc += d[k] * (T[k, 0] * q0 + T[k, 1] * q1 + T[k, 2] * q2)
                row[c] = acc / sigma_px
                acc = 0.0
                for k in range(3):
                    acc += d[k] * T[k, c]
                row[3 + c] = acc / sigma_px
            acc = 0.0
            for k in range(3):
                acc += d[k] * (T[k, 0] * corners_marker[i, 0] + T[k, 1] * corners_marker[i, 1]
                               + T[k, 2] * corners_marker[i, 2])
            row[6] = acc / sigma_px
            cost += residual * residual
            for a in range(n_params):
                g[a] += row[a] * residual
                for b in range(n_params):
                    H[a, b] += row[a] * row[b]
    if has_plane:
        # p = n / d, n = R e3, d = n . t; n' = n + R (omega x e3), d' = d + (omega x e3) . R^T t + v_z,
        # omega x e3 = (omega_y, -omega_x, 0)
        n0, n1, n2 = T[0, 2], T[1, 2], T[2, 2]
        dist = n0 * T[0, 3] + n1 * T[1, 3] + n2 * T[2, 3]
        s0 = T[0, 0] * T[0, 3] + T[1, 0] * T[1, 3] + T[2, 0] * T[2, 3]  # (R^T t)_x
        s1 = T[0, 1] * T[0, 3] + T[1, 1] * T[1, 3] + T[2, 1] * T[2, 3]  # (R^T t)_y
        # d n / d omega: columns (-R e2... ) from R (omega x e3): omega_x -> -R e2, omega_y -> R e1
        dd0, dd1 = -s1, s0  # d d / d omega_x, d omega_y
        Jp = np.zeros((3, 7))
        n = (n0, n1, n2)
        for a in range(3):
            dn_x = -T[a, 1]
            dn_y = T[a, 0]
            Jp[a, 0] = dn_x / dist - n[a] * dd0 / dist**2
            Jp[a, 1] = dn_y / dist - n[a] * dd1 / dist**2
            Jp[a, 5] = -n[a] / dist**2
        diff = (n0 / dist - plane_p[0], n1 / dist - plane_p[1], n2 / dist - plane_p[2])
        for a in range(3):
            residual = sqrt_info[a, 0] * diff[0] + sqrt_info[a, 1] * diff[1] + sqrt_info[a, 2] * diff[2]
            for c in range(7):
                row[c] = sqrt_info[a, 0] * Jp[0, c] + sqrt_info[a, 1] * Jp[1, c] + sqrt_info[a, 2] * Jp[2, c]
            cost += residual * residual
            for c in range(n_params):
                g[c] += row[c] * residual
                for b in range(n_params):
                    H[c, b] += row[c] * row[b]
    return cost


@numba.njit(**_NJIT)
def refine(T0, corners_marker, corners_px, fx, fy, cx, cy, sigma_px, has_plane, plane_p, sqrt_info, fit_scale,
           max_iterations, step_tol):
    """Gauss-Newton on T Exp(xi) (and the corner scale). Returns (T, scale, H (7, 7) at the optimum
    (leading n x n block used, n = 7 with the scale, else 6), ok)."""
    n_params = 7 if fit_scale else 6
    T = T0.copy()
    scale = 0.0
    H = np.zeros((7, 7))
    g = np.zeros(7)
    for _ in range(max_iterations):
        _normal_equations(T, scale, corners_marker, corners_px, fx, fy, cx, cy, sigma_px, has_plane, plane_p,
                          sqrt_info, n_params, H, g)
        step, ok = cholesky_solve(H, -g, n_params)
        if not ok:
            return T0, 0.0, H, False
        T = retract(T, step[:6])
        if fit_scale:
            scale += step[6]
        norm = 0.0
        for a in range(n_params):
            norm += step[a] ** 2
        if np.sqrt(norm) < step_tol:
            return T, scale, H, True  # the step is negligible: H at the previous point is H at the optimum
    _normal_equations(T, scale, corners_marker, corners_px, fx, fy, cx, cy, sigma_px, has_plane, plane_p,
                      sqrt_info, n_params, H, g)
    return T, scale, H, True


@numba.njit(**_NJIT)
def sample_and_fit(H, corners_px, length, fraction, grid_min, grid_max, depth, fx, fy, cx, cy, sigma_c, sigma_q,
                   sigma_ref, quantum_var, factor, k_sigma, min_range, max_range, min_points, rounds):
    """Depth samples over the marker (about one per pixel of its shorter image side) and their plane.

    sigma_z(z)^2 = (sigma_c + sigma_q (z - sigma_ref)^2)^2 + quantum_var. Returns (p (3,),
    information (3, 3), inlier rays (M, 3), inlier depths (M,), ok); ok False when fewer than
    min_points samples are valid or the fit is degenerate.
    """
    side = np.inf
    for i in range(4):
        j = (i + 1) % 4
        side = min(side, np.sqrt((corners_px[j, 0] - corners_px[i, 0]) ** 2 + (corners_px[j, 1] - corners_px[i, 1]) ** 2))
    n = int(min(max(np.floor(side * fraction), grid_min), grid_max))
    u, v, z = depth_samples(H, 0.5 * length * fraction, n, depth, 0.0)
    m = len(z)
    rays = np.empty((m, 3))
    sigma = np.empty(m)
    for i in range(m):
        rays[i, 0] = (u[i] - cx) / fx
        rays[i, 1] = (v[i] - cy) / fy
        rays[i, 2] = 1.0
        s = sigma_c + sigma_q * (z[i] - sigma_ref) ** 2
        sigma[i] = np.sqrt(s * s + quantum_var)
    if m < min_points:
        return np.zeros(3), np.zeros((3, 3)), rays[:0], z[:0], False
    p, info, inliers, ok = fit_plane(rays, z, sigma, factor, k_sigma, min_range, max_range, min_points, rounds)
    count = 0
    for i in range(m):
        if inliers[i]:
            count += 1
    rays_in = np.empty((count, 3))
    z_in = np.empty(count)
    k = 0
    for i in range(m):
        if inliers[i]:
            rays_in[k] = rays[i]
            z_in[k] = z[i]
            k += 1
    return p, info, rays_in, z_in, ok


@numba.njit(**_NJIT)
def corner_rms(T, corners_marker, corners_px, fx, fy, cx, cy):
    """RMS (px) of the corner reprojection of (4, 3) marker corners under T against (4, 2) pixels."""
    acc = 0.0
    for i in range(4):
        x = T[0, 0] * corners_marker[i, 0] + T[0, 1] * corners_marker[i, 1] + T[0, 2] * corners_marker[i, 2] + T[0, 3]
        y = T[1, 0] * corners_marker[i, 0] + T[1, 1] * corners_marker[i, 1] + T[1, 2] * corners_marker[i, 2] + T[1, 3]
        z = T[2, 0] * corners_marker[i, 0] + T[2, 1] * corners_marker[i, 1] + T[2, 2] * corners_marker[i, 2] + T[2, 3]
        if z <= 0.0:
            return np.inf
        acc += (fx * x / z + cx - corners_px[i, 0]) ** 2 + (fy * y / z + cy - corners_px[i, 1]) ** 2
    return np.sqrt(acc / 4.0)
