"""A small exact CPU rasteriser (numba) for synthetic RGB-D frames.

Why not pybullet's tiny renderer: its pixel centres are offset (cx = W/2, cy = H/2 - 1), its depth
buffer is non-linear, it samples textures without filtering and it gives no per-pixel surface
normal. Here every sample is a ray through an exact OpenCV pixel position intersected with the
triangle in 3-D (Moeller-Trumbore), so depth is the exact z of the surface, pixel centres sit at
integer (u, v) and colour is anti-aliased by supersampling.

Conventions: camera frame = OpenCV optical (x right, y down, z forward), metres. A sample at pixel
(u, v) looks along ((u - cx) / fx, (v - cy) / fy, 1). Textures are (H, W, 3) uint8 RGB; texture
coordinates are continuous texel positions (column, row) with texel centres at integers.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numba
import numpy as np

__all__ = ["TextureAtlas", "GeometryBuffers", "rasterize", "shade", "interpolate_normals", "downsample_color"]

#: Triangles whose |det| (twice the area projected on the ray, m^2) falls below this are edge-on.
_DET_EPS = 1e-14
#: Barycentric tolerance so that pixels exactly on a shared edge are never missed by both triangles.
_BARY_EPS = 1e-9


@dataclass(frozen=True)
class TextureAtlas:
    """Several textures packed into one flat array (numba takes no lists of arrays).

    Attributes:
        data: (N, 3) uint8 texels of all textures, row-major, concatenated.
        offset: (T,) int64 index of each texture's first texel in ``data``.
        width, height: (T,) int64 texture sizes in texels.
    """

    data: np.ndarray
    offset: np.ndarray
    width: np.ndarray
    height: np.ndarray

    @classmethod
    def pack(cls, images: list[np.ndarray]) -> "TextureAtlas":
        """Pack (H, W, 3) uint8 images; texture id i is ``images[i]``."""
        flats, offsets, widths, heights, start = [], [], [], [], 0
        for image in images:
            h, w = image.shape[:2]
            flats.append(np.ascontiguousarray(image, dtype=np.uint8).reshape(-1, 3))
            offsets.append(start)
            widths.append(w)
            heights.append(h)
            start += h * w
        return cls(np.concatenate(flats), np.array(offsets, np.int64), np.array(widths, np.int64),
                   np.array(heights, np.int64))


@dataclass(frozen=True)
class GeometryBuffers:
    """Per-sample result of :func:`rasterize` (sample grid = image grid x supersampling).

    Attributes:
        depth: (h, w) float64 z along the optical axis, metres; +inf where nothing was hit.
        face: (h, w) int32 index of the visible triangle, -1 for none.
        bary: (h, w, 2) float64 barycentric weights of vertices 1 and 2 of that triangle.
    """

    depth: np.ndarray
    face: np.ndarray
    bary: np.ndarray


@numba.njit(cache=True, nogil=True)
def _rasterize(tri, fx, fy, cx, cy, width, height, near, depth, face, bary):
    n_tri = tri.shape[0]
    inv_fx = 1.0 / fx
    inv_fy = 1.0 / fy
    poly = np.empty((4, 3))
    pu = np.empty(4)
    pv = np.empty(4)
    for f in range(n_tri):
        p0x, p0y, p0z = tri[f, 0, 0], tri[f, 0, 1], tri[f, 0, 2]
        p1x, p1y, p1z = tri[f, 1, 0], tri[f, 1, 1], tri[f, 1, 2]
        p2x, p2y, p2z = tri[f, 2, 0], tri[f, 2, 1], tri[f, 2, 2]
        if p0z < near and p1z < near and p2z < near:
            continue
        # clip the triangle to z >= near (Sutherland-Hodgman, one plane): a convex polygon of <= 4 corners
        n_poly = 0
        for k in range(3):
            ax, ay, az = tri[f, k, 0], tri[f, k, 1], tri[f, k, 2]
            b = (k + 1) % 3
            bx, by, bz = tri[f, b, 0], tri[f, b, 1], tri[f, b, 2]
            if az >= near:
                poly[n_poly, 0], poly[n_poly, 1], poly[n_poly, 2] = ax, ay, az
                n_poly += 1
            if (az >= near) != (bz >= near):
                s = (near - az) / (bz - az)
                poly[n_poly, 0] = ax + s * (bx - ax)
                poly[n_poly, 1] = ay + s * (by - ay)
                poly[n_poly, 2] = near
                n_poly += 1
        vlo, vhi = np.inf, -np.inf
        for k in range(n_poly):
            pu[k] = fx * poly[k, 0] / poly[k, 2] + cx
            pv[k] = fy * poly[k, 1] / poly[k, 2] + cy
            vlo = min(vlo, pv[k])
            vhi = max(vhi, pv[k])
        vmin = max(int(np.floor(vlo)), 0)
        vmax = min(int(np.ceil(vhi)), height - 1)
        if vmin > vmax:
            continue
        e1x, e1y, e1z = p1x - p0x, p1y - p0y, p1z - p0z
        e2x, e2y, e2z = p2x - p0x, p2y - p0y, p2z - p0z
        tx, ty, tz = -p0x, -p0y, -p0z
        # q = t x e1 does not depend on the ray
        qx = ty * e1z - tz * e1y
        qy = tz * e1x - tx * e1z
        qz = tx * e1y - ty * e1x
        t_num = e2x * qx + e2y * qy + e2z * qz
        for v in range(vmin, vmax + 1):
            # the span of this row inside the projected polygon, one pixel wider on each side
            xlo, xhi = np.inf, -np.inf
            for k in range(n_poly):
                b = (k + 1) % n_poly
                ya, yb = pv[k] - v, pv[b] - v
                if ya * yb <= 0.0:
                    if ya != yb:
                        x = pu[k] + (pu[b] - pu[k]) * (ya / (ya - yb))
                        xlo = min(xlo, x)
                        xhi = max(xhi, x)
                    else:
                        xlo = min(xlo, min(pu[k], pu[b]))
                        xhi = max(xhi, max(pu[k], pu[b]))
            if xlo > xhi:
                continue
            umin = max(int(np.floor(xlo)) - 1, 0)
            umax = min(int(np.ceil(xhi)) + 1, width - 1)
            dy = (v - cy) * inv_fy
            for u in range(umin, umax + 1):
                dx = (u - cx) * inv_fx
                # p = d x e2, d = (dx, dy, 1)
                px = dy * e2z - e2y
                py = e2x - dx * e2z
                pz = dx * e2y - dy * e2x
                det = e1x * px + e1y * py + e1z * pz
                if abs(det) < _DET_EPS:
                    continue
                inv = 1.0 / det
                b1 = (tx * px + ty * py + tz * pz) * inv
                if b1 < -_BARY_EPS or b1 > 1.0 + _BARY_EPS:
                    continue
                b2 = (dx * qx + dy * qy + qz) * inv
                if b2 < -_BARY_EPS or b1 + b2 > 1.0 + _BARY_EPS:
                    continue
                z = t_num * inv
                if z < near or z >= depth[v, u]:
                    continue
                depth[v, u] = z
                face[v, u] = f
                bary[v, u, 0] = b1
                bary[v, u, 1] = b2


def rasterize(triangles_camera: np.ndarray, *, fx: float, fy: float, cx: float, cy: float,
              width: int, height: int, near_m: float = 0.05) -> GeometryBuffers:
    """Visible triangle, exact depth and barycentrics at every pixel centre.

    Args:
        triangles_camera: (F, 3, 3) float64 triangle corners in the camera frame, metres.
        fx, fy, cx, cy: intrinsics of the sample grid (OpenCV convention), pixels.
        width, height: sample grid size.
        near_m: surfaces closer than this (m) are not drawn.
    """
    tri = np.ascontiguousarray(triangles_camera, dtype=np.float64)
    depth = np.full((height, width), np.inf)
    face = np.full((height, width), -1, np.int32)
    bary = np.zeros((height, width, 2))
    if len(tri):
        _rasterize(tri, float(fx), float(fy), float(cx), float(cy), int(width), int(height), float(near_m),
                   depth, face, bary)
    return GeometryBuffers(depth, face, bary)


@numba.njit(cache=True, nogil=True, parallel=True)
def _shade(face, bary, face_uv, face_tex, corner_normals, tex_data, tex_offset, tex_w, tex_h,
           light, ambient, diffuse, background, ss, color):
    height, width = color.shape[0], color.shape[1]
    weight = 1.0 / (ss * ss)
    for v in numba.prange(height):
        for u in range(width):
            acc0 = 0.0
            acc1 = 0.0
            acc2 = 0.0
            for sv in range(ss):
                for su in range(ss):
                    vv = v * ss + sv
                    uu = u * ss + su
                    f = face[vv, uu]
                    if f < 0:
                        acc0 += background[0]
                        acc1 += background[1]
                        acc2 += background[2]
                        continue
                    b1 = bary[vv, uu, 0]
                    b2 = bary[vv, uu, 1]
                    b0 = 1.0 - b1 - b2
                    nx = b0 * corner_normals[f, 0, 0] + b1 * corner_normals[f, 1, 0] + b2 * corner_normals[f, 2, 0]
                    ny = b0 * corner_normals[f, 0, 1] + b1 * corner_normals[f, 1, 1] + b2 * corner_normals[f, 2, 1]
                    nz = b0 * corner_normals[f, 0, 2] + b1 * corner_normals[f, 1, 2] + b2 * corner_normals[f, 2, 2]
                    norm = np.sqrt(nx * nx + ny * ny + nz * nz)
                    lam = 0.0
                    if norm > 0:
                        lam = (nx * light[0] + ny * light[1] + nz * light[2]) / norm
                    if lam < 0.0:
                        lam = 0.0
                    gain = ambient + diffuse * lam
                    t = face_tex[f]
                    tw = tex_w[t]
                    th = tex_h[t]
                    off = tex_offset[t]
                    s = b0 * face_uv[f, 0, 0] + b1 * face_uv[f, 1, 0] + b2 * face_uv[f, 2, 0]
                    r = b0 * face_uv[f, 0, 1] + b1 * face_uv[f, 1, 1] + b2 * face_uv[f, 2, 1]
                    s0 = np.floor(s)
                    r0 = np.floor(r)
                    fs = s - s0
                    fr = r - r0
                    i0 = int(s0)
                    j0 = int(r0)
                    if i0 < 0 or i0 >= tw:  # wrap (tiled textures); integer division only when needed
                        i0 %= tw
                        if i0 < 0:
                            i0 += tw
                    if j0 < 0 or j0 >= th:
                        j0 %= th
                        if j0 < 0:
                            j0 += th
                    i1 = i0 + 1
                    if i1 == tw:
                        i1 = 0
                    j1 = j0 + 1
                    if j1 == th:
                        j1 = 0
                    k00 = off + j0 * tw + i0
                    k01 = off + j0 * tw + i1
                    k10 = off + j1 * tw + i0
                    k11 = off + j1 * tw + i1
                    w00 = (1.0 - fs) * (1.0 - fr) * gain
                    w01 = fs * (1.0 - fr) * gain
                    w10 = (1.0 - fs) * fr * gain
                    w11 = fs * fr * gain
                    acc0 += (tex_data[k00, 0] * w00 + tex_data[k01, 0] * w01
                             + tex_data[k10, 0] * w10 + tex_data[k11, 0] * w11)
                    acc1 += (tex_data[k00, 1] * w00 + tex_data[k01, 1] * w01
                             + tex_data[k10, 1] * w10 + tex_data[k11, 1] * w11)
                    acc2 += (tex_data[k00, 2] * w00 + tex_data[k01, 2] * w01
                             + tex_data[k10, 2] * w10 + tex_data[k11, 2] * w11)
            color[v, u, 0] = acc0 * weight
            color[v, u, 1] = acc1 * weight
            color[v, u, 2] = acc2 * weight


@numba.njit(cache=True, nogil=True)
def _interpolate_normals(face, bary, corner_normals, out):
    height, width = face.shape
    for v in range(height):
        for u in range(width):
            f = face[v, u]
            if f < 0:
                continue
            b1 = bary[v, u, 0]
            b2 = bary[v, u, 1]
            b0 = 1.0 - b1 - b2
            nx = b0 * corner_normals[f, 0, 0] + b1 * corner_normals[f, 1, 0] + b2 * corner_normals[f, 2, 0]
            ny = b0 * corner_normals[f, 0, 1] + b1 * corner_normals[f, 1, 1] + b2 * corner_normals[f, 2, 1]
            nz = b0 * corner_normals[f, 0, 2] + b1 * corner_normals[f, 1, 2] + b2 * corner_normals[f, 2, 2]
            norm = np.sqrt(nx * nx + ny * ny + nz * nz)
            if norm > 0:
                out[v, u, 0] = nx / norm
                out[v, u, 1] = ny / norm
                out[v, u, 2] = nz / norm


def _run_quietly(function, *args):
    """Call a numba parallel kernel without numba's one-off notice that TBB is too old (it then falls
    back to another threading layer, which is all we need)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*TBB.*", category=numba.NumbaWarning)
        return function(*args)


def shade(buffers: GeometryBuffers, *, supersampling: int, face_uv: np.ndarray, face_texture: np.ndarray,
          corner_normals: np.ndarray, atlas: TextureAtlas, light_camera: np.ndarray, ambient: float,
          diffuse: float, background_rgb) -> np.ndarray:
    """Lambert-shaded, box-filtered texture colour of each pixel.

    Args:
        buffers: from :func:`rasterize` on the supersampled grid (image size x ``supersampling``).
        face_uv: (F, 3, 2) texel coordinates of each triangle corner.
        face_texture: (F,) texture id of each triangle in ``atlas``.
        corner_normals: (F, 3, 3) unit normals at the corners, camera frame.
        light_camera: (3,) unit direction towards the light, camera frame.
        ambient, diffuse: shading weights (colour = texture * (ambient + diffuse * max(0, n.l))).
        background_rgb: colour of samples that hit nothing.

    Returns:
        (H, W, 3) float32 colour, 0-255 scale (may exceed 255 before clipping): the mean of the
        supersampling x supersampling samples of each pixel.
    """
    ss = int(supersampling)
    h, w = buffers.face.shape[0] // ss, buffers.face.shape[1] // ss
    color = np.zeros((h, w, 3), np.float32)
    _run_quietly(_shade, buffers.face, buffers.bary, np.ascontiguousarray(face_uv, np.float64),
           np.ascontiguousarray(face_texture, np.int64), np.ascontiguousarray(corner_normals, np.float64),
           atlas.data, atlas.offset, atlas.width, atlas.height, np.ascontiguousarray(light_camera, np.float64),
           float(ambient), float(diffuse), np.asarray(background_rgb, np.float64), ss, color)
    return color


def interpolate_normals(buffers: GeometryBuffers, corner_normals: np.ndarray) -> np.ndarray:
    """(h, w, 3) float32 unit shading normals at every sample (0 where nothing was hit)."""
    out = np.zeros(buffers.face.shape + (3,), np.float32)
    _interpolate_normals(buffers.face, buffers.bary, np.ascontiguousarray(corner_normals, np.float64), out)
    return out


def downsample_color(color: np.ndarray, factor: int) -> np.ndarray:
    """Box-filter (h*factor, w*factor, 3) samples to (h, w, 3): the mean of each factor x factor block."""
    if factor == 1:
        return color
    h, w = color.shape[0] // factor, color.shape[1] // factor
    return color.reshape(h, factor, w, factor, 3).mean(axis=(1, 3), dtype=np.float32)
