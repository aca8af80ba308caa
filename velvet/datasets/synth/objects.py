"""The synthetic object catalogue: the paper's five objects, built procedurally, plus mesh files.

Every object frame has its origin at the centre of the object's base on the table and z up, so an
object stands on the table top (z = 0) at ``T_world_object = translation (x, y, 0) @ yaw``.

The paper names the objects only (two boxes, a beer barrel, a ball, a drum); the dimensions here
are chosen to be typical of such objects and to fit the Velvet Fingers' hand (VF2 numbers in
../shared/NOTES.md). Its widest pinch whose contacts face each other is ~14 cm: straight fingers at
opening alpha press their tips at 90 deg - alpha to the object, and beyond the friction angle (38.7
deg at the simulated belt-object mu 0.8) the squeeze pushes the object out of the hand, which puts
the fingertips' gap at <= ~13-17 cm; the distal phalanges bend only when the proximal ones are
blocked, and an object much wider than the proximal phalanges (7 cm each) cannot be enveloped.
The paper's gripper retrieved all five of its objects, so each one's graspable width is within that:

=========  ==================================================================================
name       shape, metres
=========  ==================================================================================
box_tall   cereal-type box 0.16 (x) x 0.06 (y) x 0.22 (z)
box_flat   tea/shoe-type box 0.20 x 0.12 x 0.08
keg        small beer barrel: barrel of revolution, radius 0.056 at the rims (z = 0.012 and
           0.188) bulging to 0.062 at mid height, height 0.20, 6 mm rim rings
ball       ball of diameter 0.14 (radius 0.07), resting on its lowest point
drum       hand drum: cylinder radius 0.055, height 0.14, with 8 mm hoops at top and bottom
           (3.2 mm proud of the shell)
=========  ==================================================================================

Until 2026-12-24 the keg was a 5-litre party keg (radius 0.080-0.088, height 0.25) and the drum a
toy drum of radius 0.11 and height 0.14. Neither was graspable by this hand: in simulation none of
their planned pinch or envelope grasps held (docs/results/eval_grasps.json of that date), with
every pinch splayed at the friction angle; the smaller ones hold (pinch with pull-in 9 of the 10
best each). ``make_object(name, dimensions={...})`` still builds any size.

Textures look like printed packaging (labels, bands, text, bar codes, logos) so that ORB/SIFT find
keypoints; each object's texture is generated from a fixed seed, so it is the same in every run.
"""

from __future__ import annotations

import logging
import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ...errors import DatasetError
from ...mesh import Mesh
from ...render.scene import Texture

log = logging.getLogger(__name__)

__all__ = ["Texture", "ObjectSymmetries", "object_names", "make_object", "object_dimensions", "object_symmetries",
           "load_mesh_object", "texture_label"]

#: Texel size of the object textures, metres: 0.5 mm is finer than a pixel of a 570 px focal
#: length camera at 0.3 m (0.53 mm), so textures never look blocky at scanning distances.
TEXEL_M = 0.0005
#: Padding (texels) between atlas regions so that bilinear filtering never bleeds between faces.
_ATLAS_PAD = 4
#: Grid spacing of flat faces, metres: fine enough that vertex colours carry the label layout.
_FACE_GRID_M = 0.005
#: Angular steps of surfaces of revolution (about 2.8 degrees: chord error 0.1 mm at r = 0.1 m).
_REVOLVE_STEPS = 128


_DIMENSIONS = {
    "box_tall": {"shape": "box", "size_m": (0.16, 0.06, 0.22)},
    "box_flat": {"shape": "box", "size_m": (0.20, 0.12, 0.08)},
    "keg": {"shape": "keg", "radius_rim_m": 0.056, "radius_belly_m": 0.062, "height_m": 0.20, "rim_m": 0.006},
    "ball": {"shape": "ball", "radius_m": 0.07},
    "drum": {"shape": "drum", "radius_m": 0.055, "height_m": 0.14, "hoop_m": 0.008},
}

_PALETTES = {
    "box_tall": [(230, 190, 40), (200, 30, 30), (250, 250, 240), (30, 60, 150)],
    "box_flat": [(40, 120, 70), (240, 235, 220), (120, 40, 90), (230, 150, 30)],
    "keg": [(180, 185, 190), (20, 90, 40), (220, 200, 120), (150, 20, 20)],
    "ball": [(240, 90, 30), (250, 250, 250), (30, 40, 160), (250, 210, 0)],
    "drum": [(200, 30, 40), (245, 240, 225), (40, 40, 40), (220, 180, 60)],
}
_WORDS = ["VELVET", "ORGANIC", "CRISP", "NET WT 500g", "BREW", "PREMIUM", "EST. 1912", "FRESH", "NATURAL",
          "LAGER", "ROAST", "MUESLI", "TEA", "SPORT", "RHYTHM", "CLASSIC", "No. 7", "EXTRA", "GOLD", "MIX"]


def object_names() -> list[str]:
    """Names of the built-in objects (the paper's five)."""
    return list(_DIMENSIONS)


def object_dimensions(name: str) -> dict:
    """The parameters (metres) object ``name`` is built from."""
    _check_name(name)
    return dict(_DIMENSIONS[name])


@dataclass(frozen=True, eq=False)
class ObjectSymmetries:
    """Symmetries of an object model in BOP's form, metres, object frame.

    Attributes:
        continuous: (axis (3,) unit, offset (3,) metres) pairs: the shape is unchanged by any rotation
            about the line through ``offset`` along ``axis``. Two or more non-parallel axes through
            one point mean every rotation about that point (a sphere).
        discrete: (4, 4) float64 T_object_object transforms (not the identity) that leave the shape
            unchanged; combined with the continuous ones as BOP does (discrete, then continuous).
    """

    continuous: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = ()
    discrete: tuple[np.ndarray, ...] = ()

    @property
    def is_empty(self) -> bool:
        return not self.continuous and not self.discrete

    def as_dict(self) -> dict:
        """The form the model database stores (``ObjectRecord.symmetries``): offsets and translations in
        metres, discrete transforms as 16 row-major values."""
        out: dict = {}
        if self.continuous:
            out["symmetries_continuous"] = [{"axis": [float(v) for v in a], "offset": [float(v) for v in o]}
                                            for a, o in self.continuous]
        if self.discrete:
            out["symmetries_discrete"] = [[float(v) for v in np.asarray(T, dtype=np.float64).reshape(16)]
                                          for T in self.discrete]
        return out

    @classmethod
    def from_dict(cls, data: dict | None, *, source: str = "symmetries") -> "ObjectSymmetries":
        """Inverse of :meth:`as_dict` (metres); ``None`` or ``{}`` is no symmetry."""
        if not data:
            return cls()
        try:
            continuous = tuple((tuple(float(v) for v in s["axis"]), tuple(float(v) for v in s["offset"]))
                               for s in data.get("symmetries_continuous", []))
            discrete = tuple(np.asarray(v, dtype=np.float64).reshape(4, 4)
                             for v in data.get("symmetries_discrete", []))
        except (KeyError, TypeError, ValueError) as error:
            raise DatasetError(f"{source}: malformed symmetries ({error!r}); expected symmetries_continuous "
                               "[{axis, offset}] and symmetries_discrete [[16 numbers]]") from None
        if any(len(a) != 3 or len(o) != 3 for a, o in continuous):
            raise DatasetError(f"{source}: a continuous symmetry needs a 3-vector axis and offset")
        return cls(continuous, discrete)


def _half_turn_about(axis: int, centre: np.ndarray) -> np.ndarray:
    """T_object_object of a 180 degree rotation about coordinate axis ``axis`` through ``centre`` (metres)."""
    R = -np.eye(3)
    R[axis, axis] = 1.0
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = centre - R @ centre  # keeps the centre fixed
    return T


def object_symmetries(name: str) -> ObjectSymmetries:
    """The shape symmetries of built-in object ``name``, derived from the dimensions it is built from.

    Choice (BOP leaves it to the dataset): these are symmetries of the *shape*. The printed labels
    (:func:`texture_label`, a different one on every face) would break every one of them, so a
    texture-aware estimator can tell the poses apart, but depth-only metrics (ADD-S, VSD), depth-only
    recognisers and grasping cannot, and the issue's acceptance criteria (ADD-S, MSSD) are stated on
    the shape. Metrics that should honour the texture simply ignore them.

    - boxes: half turns about z (through the base centre) and about x and y through the box centre
      (z = height / 2): the 4-element symmetry group of a box with three different side lengths.
    - keg and drum: any rotation about z (solids of revolution), and the half turn about x through
      mid height (their profiles, rims and hoops are mirror-symmetric top to bottom).
    - ball: every rotation about its centre (0, 0, radius): continuous about x, y and z through it.
    """
    _check_name(name)
    d = _DIMENSIONS[name]
    z_axis = (0.0, 0.0, 1.0)
    if d["shape"] == "box":
        centre = np.array([0.0, 0.0, d["size_m"][2] / 2])
        return ObjectSymmetries(discrete=(_half_turn_about(2, np.zeros(3)), _half_turn_about(0, centre),
                                          _half_turn_about(1, centre)))
    if d["shape"] in ("keg", "drum"):
        mid = np.array([0.0, 0.0, d["height_m"] / 2])
        return ObjectSymmetries(continuous=((z_axis, (0.0, 0.0, 0.0)),), discrete=(_half_turn_about(0, mid),))
    centre = (0.0, 0.0, float(d["radius_m"]))
    return ObjectSymmetries(continuous=(((1.0, 0.0, 0.0), centre), ((0.0, 1.0, 0.0), centre), (z_axis, centre)))


def _check_name(name: str) -> None:
    if name not in _DIMENSIONS:
        raise DatasetError(f"unknown synthetic object {name!r}; choose one of {', '.join(_DIMENSIONS)} "
                           "or give a mesh file")


def _seed_of(name: str) -> int:
    return zlib.crc32(name.encode())


def texture_label(width: int, height: int, *, rng: np.random.Generator,
                  palette: list[tuple[int, int, int]]) -> np.ndarray:
    """A (height, width, 3) uint8 RGB image that looks like a printed label.

    Bands, panels, words, a bar code, circles and fine print: corners and blobs at many scales,
    which is what local feature detectors need.
    """
    palette = [tuple(int(c) for c in p) for p in palette]
    image = np.empty((height, width, 3), np.uint8)
    image[:] = palette[0]
    scale = max(width, height)
    # broad bands
    for _ in range(rng.integers(2, 5)):
        y0 = int(rng.integers(0, height))
        thickness = int(rng.integers(max(2, height // 30), max(3, height // 6)))
        cv2.rectangle(image, (0, y0), (width, y0 + thickness), palette[int(rng.integers(1, len(palette)))], -1)
    # panels with words
    for _ in range(rng.integers(3, 7)):
        w = int(rng.integers(width // 6 + 1, width // 2 + 2))
        h = int(rng.integers(height // 10 + 1, height // 4 + 2))
        x0, y0 = int(rng.integers(0, max(1, width - w))), int(rng.integers(0, max(1, height - h)))
        colour = palette[int(rng.integers(0, len(palette)))]
        cv2.rectangle(image, (x0, y0), (x0 + w, y0 + h), colour, -1)
        ink = palette[int(rng.integers(0, len(palette)))]
        if ink == colour:
            ink = (20, 20, 20)
        word = _WORDS[int(rng.integers(0, len(_WORDS)))]
        font = [cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_TRIPLEX][int(rng.integers(0, 3))]
        (tw, th), _ = cv2.getTextSize(word, font, 1.0, 2)
        fs = max(0.3, min(w / max(tw, 1), h / max(th, 1)) * 0.85)
        cv2.putText(image, word, (x0 + 2, y0 + int(h * 0.5 + th * fs * 0.4)), font, fs, ink,
                    max(1, int(2 * fs)), cv2.LINE_AA)
    # circles / logos
    for _ in range(rng.integers(2, 6)):
        centre = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        radius = int(rng.integers(scale // 40 + 2, scale // 8 + 3))
        cv2.circle(image, centre, radius, palette[int(rng.integers(0, len(palette)))], -1, cv2.LINE_AA)
        cv2.circle(image, centre, max(1, radius // 2), palette[int(rng.integers(0, len(palette)))],
                   max(1, radius // 6), cv2.LINE_AA)
    # a bar code
    bw, bh = max(8, width // 5), max(6, height // 8)
    bx, by = int(rng.integers(0, max(1, width - bw))), int(rng.integers(0, max(1, height - bh)))
    cv2.rectangle(image, (bx - 3, by - 3), (bx + bw + 3, by + bh + 3), (250, 250, 250), -1)
    x = bx
    while x < bx + bw:
        bar = int(rng.integers(1, 4))
        if rng.random() < 0.5:
            cv2.rectangle(image, (x, by), (min(x + bar, bx + bw) - 1, by + bh), (10, 10, 10), -1)
        x += bar
    # fine print
    for _ in range(rng.integers(4, 10)):
        line = " ".join(_WORDS[int(i)] for i in rng.integers(0, len(_WORDS), size=4))
        origin = (int(rng.integers(0, max(1, width // 2))), int(rng.integers(10, height)))
        cv2.putText(image, line, origin, cv2.FONT_HERSHEY_PLAIN, max(0.6, scale / 900), (25, 25, 25), 1,
                    cv2.LINE_AA)
    return image


class _AtlasBuilder:
    """Shelf-pack rectangular regions (texels) into one image."""

    def __init__(self, width: int) -> None:
        self.width = width
        self.x = self.y = self.row_h = 0
        self.regions: list[tuple[int, int, np.ndarray]] = []

    def add(self, image: np.ndarray) -> tuple[int, int]:
        h, w = image.shape[:2]
        if self.x + w + 2 * _ATLAS_PAD > self.width:
            self.x, self.y, self.row_h = 0, self.y + self.row_h, 0
        x0, y0 = self.x + _ATLAS_PAD, self.y + _ATLAS_PAD
        self.regions.append((x0, y0, image))
        self.x += w + 2 * _ATLAS_PAD
        self.row_h = max(self.row_h, h + 2 * _ATLAS_PAD)
        return x0, y0

    def build(self) -> np.ndarray:
        height = self.y + self.row_h
        atlas = np.zeros((height, self.width, 3), np.uint8)
        for x0, y0, image in self.regions:
            h, w = image.shape[:2]
            padded = cv2.copyMakeBorder(image, _ATLAS_PAD, _ATLAS_PAD, _ATLAS_PAD, _ATLAS_PAD, cv2.BORDER_REPLICATE)
            atlas[y0 - _ATLAS_PAD:y0 + h + _ATLAS_PAD, x0 - _ATLAS_PAD:x0 + w + _ATLAS_PAD] = padded
        return atlas


def _grid_face(origin, axis_u, axis_v, length_u, length_v, normal, region_xy, texels_u, texels_v):
    """A flat rectangle split into a grid; returns vertices, faces, per-corner uv and normals."""
    nu = max(1, int(np.ceil(length_u / _FACE_GRID_M)))
    nv = max(1, int(np.ceil(length_v / _FACE_GRID_M)))
    a = np.linspace(0.0, 1.0, nu + 1)
    b = np.linspace(0.0, 1.0, nv + 1)
    A, B = np.meshgrid(a, b)  # (nv+1, nu+1)
    vertices = (np.asarray(origin) + A[..., None] * np.asarray(axis_u) * length_u
                + B[..., None] * np.asarray(axis_v) * length_v).reshape(-1, 3)
    # texture: column along u, row along v (image rows grow downwards; v axis is "down" on the label)
    uv = np.stack([region_xy[0] - 0.5 + A * texels_u, region_xy[1] - 0.5 + B * texels_v], axis=-1).reshape(-1, 2)
    idx = np.arange((nv + 1) * (nu + 1)).reshape(nv + 1, nu + 1)
    q0, q1, q2, q3 = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    faces = np.concatenate([np.stack([q0, q1, q2], -1).reshape(-1, 3), np.stack([q0, q2, q3], -1).reshape(-1, 3)])
    # orient counter-clockwise seen from outside
    v0, v1, v2 = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    flip = np.einsum("ij,j->i", np.cross(v1 - v0, v2 - v0), normal) < 0
    faces[flip] = faces[flip][:, ::-1]
    normals = np.broadcast_to(np.asarray(normal, float), (len(faces), 3, 3)).copy()
    return vertices, faces, uv[faces], normals


def _combine(parts):
    verts, faces, uvs, normals, start = [], [], [], [], 0
    for v, f, uv, n in parts:
        verts.append(v)
        faces.append(f + start)
        uvs.append(uv)
        normals.append(n)
        start += len(v)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(uvs), np.concatenate(normals)


def _box(size, rng, palette):
    sx, sy, sz = size
    builder = _AtlasBuilder(width=int(2 * (sx + sy) / TEXEL_M) + 8 * _ATLAS_PAD + 8)
    x, y, z = np.eye(3)
    # (origin, axis_u, axis_v, length_u, length_v, outward normal): u left-to-right, v top-to-bottom seen from outside
    h = np.array([sx / 2, sy / 2, 0.0])
    specs = [
        ((-h[0], -h[1], sz), x, -z, sx, sz, -y),      # front (-y)
        ((h[0], -h[1], sz), y, -z, sy, sz, x),        # right (+x)
        ((h[0], h[1], sz), -x, -z, sx, sz, y),        # back (+y)
        ((-h[0], h[1], sz), -y, -z, sy, sz, -x),      # left (-x)
        ((-h[0], h[1], sz), x, -y, sx, sy, z),        # top
        ((-h[0], -h[1], 0.0), x, y, sx, sy, -z),      # bottom
    ]
    parts = []
    for origin, au, av, lu, lv, normal in specs:
        tu, tv = max(2, int(round(lu / TEXEL_M))), max(2, int(round(lv / TEXEL_M)))
        region = builder.add(texture_label(tu, tv, rng=rng, palette=palette))
        parts.append(_grid_face(origin, au, av, lu, lv, normal, region, tu, tv))
    vertices, faces, uv, normals = _combine(parts)
    return vertices, faces, uv, normals, builder.build()


def _revolve(profile_rz, rng, palette, *, cap_bottom: bool, cap_top: bool, side_texture=None):
    """Surface of revolution about z from a (K, 2) profile of (radius, z), bottom to top."""
    profile = np.asarray(profile_rz, float)
    n = _REVOLVE_STEPS
    theta = np.linspace(0.0, 2 * np.pi, n + 1)
    seg = np.linalg.norm(np.diff(profile, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    circumference = 2 * np.pi * profile[:, 0].max()
    tu = max(8, int(round(circumference / TEXEL_M)))
    tv = max(8, int(round(arc[-1] / TEXEL_M)))
    r_cap = [profile[0, 0], profile[-1, 0]]
    cap_texels = [max(8, int(round(2 * r / TEXEL_M))) for r in r_cap]
    builder = _AtlasBuilder(width=tu + 2 * _ATLAS_PAD + 2)
    side = side_texture(tu, tv) if side_texture is not None else texture_label(tu, tv, rng=rng, palette=palette)
    side_xy = builder.add(side)
    cap_xy = [builder.add(texture_label(c, c, rng=rng, palette=palette)) if use else None
              for c, use in zip(cap_texels, (cap_bottom, cap_top))]
    K = len(profile)
    T, P = np.meshgrid(theta, np.arange(K))  # (K, n+1)
    r = profile[P, 0]
    zc = profile[P, 1]
    vertices = np.stack([r * np.cos(T), r * np.sin(T), zc], -1).reshape(-1, 3)
    # texture columns follow theta, rows go from the top of the profile down
    uv = np.stack([side_xy[0] - 0.5 + T / (2 * np.pi) * tu,
                   side_xy[1] - 0.5 + (arc[-1] - arc[P]) / arc[-1] * tv], -1).reshape(-1, 2)
    # smooth normals of the profile: perpendicular to the tangent, pointing outwards
    tangent = np.gradient(profile, axis=0)
    pn = np.stack([tangent[:, 1], -tangent[:, 0]], -1)
    pn /= np.linalg.norm(pn, axis=1, keepdims=True)
    normals_v = np.stack([pn[P, 0] * np.cos(T), pn[P, 0] * np.sin(T), pn[P, 1]], -1).reshape(-1, 3)
    idx = np.arange(K * (n + 1)).reshape(K, n + 1)
    q0, q1, q2, q3 = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    faces = np.concatenate([np.stack([q0, q1, q2], -1).reshape(-1, 3), np.stack([q0, q2, q3], -1).reshape(-1, 3)])
    parts = [(vertices, faces, uv[faces], normals_v[faces])]
    for which, xy in ((0, cap_xy[0]), (1, cap_xy[1])):
        if xy is None:
            continue
        rr, zz = profile[0 if which == 0 else -1]
        c = cap_texels[which]
        ang = theta[:-1]
        ring = np.stack([rr * np.cos(ang), rr * np.sin(ang), np.full(n, zz)], -1)
        verts = np.concatenate([[[0.0, 0.0, zz]], ring])
        fidx = np.stack([np.zeros(n, int), 1 + np.arange(n), 1 + (np.arange(n) + 1) % n], -1)
        normal = np.array([0.0, 0.0, -1.0 if which == 0 else 1.0])
        if which == 0:
            fidx = fidx[:, ::-1]
        cap_uv = np.stack([xy[0] - 0.5 + (verts[:, 0] / (2 * rr) + 0.5) * c,
                           xy[1] - 0.5 + (0.5 - verts[:, 1] / (2 * rr)) * c], -1)
        parts.append((verts, fidx, cap_uv[fidx], np.broadcast_to(normal, (n, 3, 3)).copy()))
    vertices, faces, uv, normals = _combine(parts)
    return vertices, faces, uv, normals, builder.build()


def _keg_profile(d):
    rim, belly, height, ring = d["radius_rim_m"], d["radius_belly_m"], d["height_m"], d["rim_m"]
    bottom, top = 2 * ring, height - 2 * ring
    zs = np.linspace(bottom, top, 41)
    s = (zs - bottom) / (top - bottom)
    barrel = np.stack([rim + (belly - rim) * np.sin(np.pi * s), zs], -1)
    rim_low = [[rim - ring, 0.0], [rim + ring * 0.5, 0.0], [rim + ring * 0.5, ring], [rim, ring], [rim, bottom]]
    rim_high = [[rim, top], [rim, height - ring], [rim + ring * 0.5, height - ring], [rim + ring * 0.5, height],
                [rim - ring, height]]
    return np.concatenate([rim_low[:-1], barrel, rim_high[1:]])


def _drum_profile(d):
    r, h, hoop = d["radius_m"], d["height_m"], d["hoop_m"]
    return np.array([[r + hoop * 0.4, 0.0], [r + hoop * 0.4, hoop], [r, hoop], [r, h / 2], [r, h - hoop],
                     [r + hoop * 0.4, h - hoop], [r + hoop * 0.4, h]])


def _ball_profile(d):
    R = d["radius_m"]
    phi = np.linspace(0.0, np.pi, 65)
    return np.stack([R * np.sin(phi), R - R * np.cos(phi)], -1)


def _ball_texture(rng, palette):
    def side(w, h):
        image = texture_label(w, h, rng=rng, palette=palette)
        # panel seams like a sports ball
        for k in range(8):
            cv2.line(image, (k * w // 8, 0), (k * w // 8, h), (20, 20, 20), 3, cv2.LINE_AA)
        return image
    return side


def make_object(name: str, *, dimensions: dict | None = None) -> tuple[Mesh, Texture]:
    """Build object ``name`` (see :func:`object_names`): a metric mesh in its own frame (base centre on
    the table, z up) with vertex colours, and its :class:`Texture` (per-face corner texture coordinates).

    ``dimensions`` overrides some of the parameters (metres) :func:`object_dimensions` lists, e.g.
    ``make_object("keg", dimensions={"radius_belly_m": 0.088})``; the texture stays the same.
    """
    _check_name(name)
    d = _DIMENSIONS[name]
    if dimensions:
        unknown = sorted(set(dimensions) - set(d) | ({"shape"} & set(dimensions)))
        if unknown:
            raise ValueError(f"dimensions: {unknown} cannot be set for {name!r}; its parameters are "
                             f"{sorted(k for k in d if k != 'shape')}")
        d = {**d, **dimensions}
        sizes = np.ravel([v for k, v in d.items() if k != "shape"]).astype(float)
        if not np.all(np.isfinite(sizes) & (sizes > 0)):
            raise ValueError(f"dimensions: every size must be a positive number of metres, got {dimensions}")
    rng = np.random.default_rng(_seed_of(name))
    palette = _PALETTES[name]
    if d["shape"] == "box":
        vertices, faces, uv, normals, image = _box(d["size_m"], rng, palette)
    elif d["shape"] == "keg":
        vertices, faces, uv, normals, image = _revolve(_keg_profile(d), rng, palette, cap_bottom=True, cap_top=True)
    elif d["shape"] == "drum":
        vertices, faces, uv, normals, image = _revolve(_drum_profile(d), rng, palette, cap_bottom=True, cap_top=True)
    else:
        vertices, faces, uv, normals, image = _revolve(_ball_profile(d), rng, palette, cap_bottom=False,
                                                       cap_top=False, side_texture=_ball_texture(rng, palette))
    return _finish(vertices, faces, uv, normals, image)


def _finish(vertices, faces, uv, normals, image) -> tuple[Mesh, Texture]:
    # weld duplicated seam/edge vertices so the mesh is closed; faces keep their order, so the
    # per-corner texture coordinates stay aligned
    key = np.round(vertices / 1e-7).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    welded = vertices[first]
    faces = inverse.reshape(-1)[faces]
    area = np.linalg.norm(np.cross(welded[faces[:, 1]] - welded[faces[:, 0]],
                                   welded[faces[:, 2]] - welded[faces[:, 0]]), axis=1)
    keep = area > 1e-12  # drop the degenerate triangles at poles
    faces, uv, normals = faces[keep], uv[keep], normals[keep]
    colors = _vertex_colors(len(welded), faces, uv, image)
    return Mesh(welded, faces, colors), Texture(image, uv.astype(np.float64), normals.astype(np.float64))


def _vertex_colors(n_vertices, faces, uv, image) -> np.ndarray:
    h, w = image.shape[:2]
    cols = np.clip(np.round(uv[..., 0]).astype(int), 0, w - 1)
    rows = np.clip(np.round(uv[..., 1]).astype(int), 0, h - 1)
    samples = image[rows, cols].reshape(-1, 3).astype(np.float64)
    sums = np.zeros((n_vertices, 3))
    counts = np.zeros(n_vertices)
    np.add.at(sums, faces.reshape(-1), samples)
    np.add.at(counts, faces.reshape(-1), 1.0)
    return np.round(sums / np.maximum(counts, 1)[:, None]).astype(np.uint8)


def load_mesh_object(path: str | Path, *, gltf_y_up: bool | None = None, seed: int | None = None
                     ) -> tuple[Mesh, Texture]:
    """Load a metric mesh file (OBJ/PLY/glTF) as an extra object, in the object-frame convention.

    glTF files are Y-up: ``(x, y, z)_gltf = (x, z, -y)_zup`` (``gltf_y_up`` defaults to True for
    .gltf/.glb). The mesh is moved so that its base centre (centre of the bounding box at its lowest
    z) is the origin. Files without usable texture get a printed-label texture projected along the
    dominant axis of each face (from ``seed``, default: derived from the file name).
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: mesh file not found")
    try:
        tm = trimesh.load(str(path), force="mesh")
    except Exception as error:  # trimesh raises many types for bad files
        raise DatasetError(f"{path}: cannot be read as a mesh ({error})") from None
    if len(tm.faces) == 0:
        raise DatasetError(f"{path}: the mesh has no faces")
    vertices = np.asarray(tm.vertices, dtype=np.float64)
    if gltf_y_up is None:
        gltf_y_up = path.suffix.lower() in (".gltf", ".glb")
    if gltf_y_up:
        vertices = np.stack([vertices[:, 0], -vertices[:, 2], vertices[:, 1]], axis=1)
    extent = vertices.max(0) - vertices.min(0)
    if extent.max() > 2.0 or extent.max() < 0.005:
        raise DatasetError(f"{path}: mesh extent {extent.max():.4g} is not a plausible object size in metres "
                           "(0.005-2 m); convert it to metres first")
    lo, hi = vertices.min(0), vertices.max(0)
    vertices = vertices - np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    faces = np.asarray(tm.faces, dtype=np.int64)
    rng = np.random.default_rng(_seed_of(path.name) if seed is None else seed)
    palette = [tuple(int(c) for c in rng.integers(0, 256, 3)) for _ in range(4)]
    size = 1024
    image = texture_label(size, size, rng=rng, palette=palette)
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn_norm = np.linalg.norm(fn, axis=1, keepdims=True)
    fn = np.divide(fn, fn_norm, out=np.zeros_like(fn), where=fn_norm > 0)
    axis = np.argmax(np.abs(fn), axis=1)
    dims = np.array([[1, 2], [0, 2], [0, 1]])[axis]  # the two coordinates spanning the projection plane
    texels_per_m = size / max(extent.max(), 1e-3)
    uv = np.stack([np.take_along_axis(tri, dims[:, None, 0:1].repeat(3, 1), 2)[..., 0],
                   -np.take_along_axis(tri, dims[:, None, 1:2].repeat(3, 1), 2)[..., 0]], -1) * texels_per_m
    uv = uv - uv.reshape(-1, 2).min(0)
    vn = np.asarray(trimesh.Trimesh(vertices, faces, process=False).vertex_normals, dtype=np.float64)
    normals = vn[faces]
    colors = _vertex_colors(len(vertices), faces, uv % size, image)
    log.info("loaded %s: %d vertices, %d faces, extent %s m", path, len(vertices), len(faces), np.round(extent, 3))
    return Mesh(vertices, faces, colors), Texture(image, uv, normals)
