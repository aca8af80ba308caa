"""Synthetic table-top scenes: a table with ArUco markers printed on paper, objects, a floor; rendering.

World frame: the table top is z = 0 (z up), centred on the origin; x along the table's width.
Marker frames follow OpenCV's ArUco convention: origin at the centre of the black square, x to the
right and y up in the printed image, z out of the paper; corner k of the detector (top-left,
top-right, bottom-right, bottom-left) is at (-L/2, L/2), (L/2, L/2), (L/2, -L/2), (-L/2, -L/2).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from ... import geometry
from ...camera import PinholeCamera
from ...errors import ConfigError
from ...render.scene import RenderConfig, RenderedFrame, Scene, Surface, Texture, build_scene, render, render_labels

log = logging.getLogger(__name__)

__all__ = ["MarkerConfig", "MarkerLayout", "TableConfig", "RenderConfig", "Surface", "Scene", "RenderedFrame",
           "make_marker_layout", "make_table_surfaces", "build_scene", "render", "render_labels",
           "marker_corners_marker"]

#: Sub-samples per texel side when printing markers into the table texture (anti-aliased edges).
#: An edge nearly along the texel grid is printed where the sub-samples put it: with 2 x 2 they are
#: half a texel apart, and the printed edges of a marker turned 0.16 deg from the grid snapped to
#: it - the print was turned 0.16 deg from its ground-truth pose (edge-fitted corners, 0.04 px
#: precise, saw it in every view of DICT_4X4_50 id 11). 8 x 8: printed at 0.176 deg (measured in the
#: texture by tests/datasets/test_synth.py).
_PRINT_SUBSAMPLES = 8
#: White of printer paper and its ink black (8-bit): real prints are not 0/255.
PAPER_WHITE = 242
INK_BLACK = 22


@dataclass(frozen=True)
class MarkerConfig:
    """The printed ArUco markers.

    Attributes:
        dictionary: OpenCV dictionary name.
        count: number of markers (ids first_id .. first_id + count - 1).
        sizes_m: side lengths of the black squares, metres; marker i gets sizes_m[i % len] (mixed sizes
            by giving several).
        layout: "ring" (around a free centre for the object), "grid" (regular, centre cells free) or
            "random" (anywhere outside the centre, non-overlapping).
        border_m: white paper margin around each black square, metres.
        clearance_radius_m: radius of the free disc at the table centre where objects stand.
        first_id: id of the first marker.
    """

    dictionary: str = "DICT_4X4_50"
    count: int = 12
    sizes_m: tuple[float, ...] = (0.06,)
    layout: str = "ring"
    border_m: float = 0.012
    clearance_radius_m: float = 0.16
    first_id: int = 0


@dataclass(frozen=True)
class MarkerLayout:
    """Where the markers lie (the ground truth of the marker map).

    Attributes:
        dictionary: OpenCV dictionary name.
        ids: (N,) marker ids.
        lengths_m: (N,) side lengths of the black squares, metres.
        T_world_marker: (N, 4, 4) marker poses on the table top.
        border_m: white margin, metres.
    """

    dictionary: str
    ids: tuple[int, ...]
    lengths_m: tuple[float, ...]
    T_world_marker: np.ndarray
    border_m: float

    def to_groundtruth(self) -> dict:
        """The groundtruth/markers.json shape of DESIGN.md."""
        return {"dictionary": self.dictionary, "border_m": self.border_m,
                "markers": {str(i): {"T_world_marker": T.tolist(), "length_m": float(L)}
                            for i, L, T in zip(self.ids, self.lengths_m, self.T_world_marker)}}

    @classmethod
    def from_groundtruth(cls, data: dict, *, dictionary: str | None = None, border_m: float | None = None
                         ) -> "MarkerLayout":
        markers = data["markers"]
        ids = tuple(sorted(int(k) for k in markers))
        return cls(dictionary or data["dictionary"], ids,
                   tuple(float(markers[str(i)]["length_m"]) for i in ids),
                   np.array([markers[str(i)]["T_world_marker"] for i in ids], dtype=np.float64).reshape(-1, 4, 4),
                   float(border_m if border_m is not None else data.get("border_m", MarkerConfig.border_m)))


@dataclass(frozen=True)
class TableConfig:
    """The table and the room around it.

    Attributes:
        size_m: (width along x, depth along y) of the table top, metres.
        thickness_m: table top thickness (its sides are visible at low views), metres.
        texel_m: table texture resolution, metres per texel (0.5 mm: finer than a pixel at 0.3 m).
        floor_z_m: height of the floor, metres (a typical 0.75 m table).
        texture_seed: seed of the wood-grain pattern (the same table in every recording by default).
    """

    size_m: tuple[float, float] = (1.2, 0.9)
    thickness_m: float = 0.03
    texel_m: float = 0.0005
    floor_z_m: float = -0.75
    texture_seed: int = 7


def marker_corners_marker(length_m: float) -> np.ndarray:
    """(4, 3) corners of a marker in its own frame, in cv2.aruco's order (TL, TR, BR, BL)."""
    h = length_m / 2
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def _dictionary(name: str):
    if not name.startswith("DICT_") or not hasattr(cv2.aruco, name):
        raise ConfigError(f"unknown ArUco dictionary {name!r}; use an OpenCV name such as DICT_4X4_50")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def make_marker_layout(config: MarkerConfig, table: TableConfig, *, rng: np.random.Generator) -> MarkerLayout:
    """Place ``config.count`` markers on the table top (see :class:`MarkerConfig` for the layouts)."""
    dictionary = _dictionary(config.dictionary)
    n_available = dictionary.bytesList.shape[0]
    if config.count < 1 or config.first_id < 0 or config.first_id + config.count > n_available:
        raise ConfigError(f"markers: ids {config.first_id}..{config.first_id + config.count - 1} do not fit "
                          f"{config.dictionary} ({n_available} ids); use fewer markers or a larger dictionary")
    if not config.sizes_m or min(config.sizes_m) <= 0.005 or max(config.sizes_m) > 0.5:
        raise ConfigError(f"markers: sizes {config.sizes_m} m are not plausible (0.005-0.5 m)")
    ids = tuple(range(config.first_id, config.first_id + config.count))
    lengths = tuple(float(config.sizes_m[i % len(config.sizes_m)]) for i in range(config.count))
    half_w, half_d = table.size_m[0] / 2, table.size_m[1] / 2
    papers = [L + 2 * config.border_m for L in lengths]
    margin = 0.01  # keep prints 1 cm inside the table edge
    centres, yaws = [], []
    if config.layout == "grid":
        pitch = max(papers) * 1.5
        nx, ny = int((2 * half_w - 2 * margin) // pitch), int((2 * half_d - 2 * margin) // pitch)
        cells = [((i - (nx - 1) / 2) * pitch, (j - (ny - 1) / 2) * pitch) for j in range(ny) for i in range(nx)]
        cells = [c for c in cells if np.hypot(*c) > config.clearance_radius_m + max(papers) / 2]
        cells.sort(key=lambda c: (np.hypot(*c), np.arctan2(c[1], c[0])))
        if len(cells) < config.count:
            raise ConfigError(f"markers: only {len(cells)} grid cells fit the {table.size_m} m table; "
                              "use fewer or smaller markers or another layout")
        centres = [np.array(c) for c in cells[: config.count]]
        yaws = [0.0] * config.count
    elif config.layout in ("ring", "random"):
        max_tries = 20000
        for k in range(config.count):
            for _ in range(max_tries):
                if config.layout == "ring":
                    angle = 2 * np.pi * (k + rng.uniform(-0.25, 0.25)) / config.count
                    radius = config.clearance_radius_m + papers[k] * 0.75 + rng.uniform(0.0, 0.12)
                    c = radius * np.array([np.cos(angle) * half_w / half_d, np.sin(angle)])
                else:
                    c = rng.uniform([-half_w, -half_d], [half_w, half_d])
                yaw = rng.uniform(-np.pi, np.pi)
                reach = papers[k] / np.sqrt(2)
                if abs(c[0]) + reach > half_w - margin or abs(c[1]) + reach > half_d - margin:
                    continue
                if np.hypot(*c) < config.clearance_radius_m + reach:
                    continue
                if all(np.hypot(*(c - o)) > (papers[k] + papers[j]) / np.sqrt(2) + 0.005
                       for j, o in enumerate(centres)):
                    centres.append(c)
                    yaws.append(yaw)
                    break
            else:
                raise ConfigError(f"markers: could not place {config.count} markers of {max(papers):.3f} m paper "
                                  f"on the {table.size_m} m table; use fewer/smaller markers")
    else:
        raise ConfigError(f"markers: unknown layout {config.layout!r}; use ring, grid or random")
    T = np.stack([geometry.make_transform(_rot_z(yaw), np.array([c[0], c[1], 0.0])) for c, yaw in zip(centres, yaws)])
    return MarkerLayout(config.dictionary, ids, lengths, T, float(config.border_m))


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _wood_texture(height: int, width: int, *, rng: np.random.Generator) -> np.ndarray:
    """Light wood-like grain with fine speckle (gives the table its own keypoints)."""
    coarse = rng.standard_normal((max(2, height // 64), max(2, width // 8)), dtype=np.float32)
    grain = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
    streaks = cv2.resize(rng.standard_normal((max(2, height // 6), max(2, width // 200)), dtype=np.float32),
                         (width, height), interpolation=cv2.INTER_CUBIC)
    fine = cv2.GaussianBlur(rng.standard_normal((height, width), dtype=np.float32), (0, 0), 1.5)
    value = cv2.addWeighted(cv2.addWeighted(grain, 0.55, streaks, 0.3, 0.0), 1.0, fine, 0.5, 0.0)
    shade = cv2.convertScaleAbs(value, alpha=0.08 * 128, beta=128)  # 128 * (1 + 0.08 value), clipped to 8 bits
    base = np.array([176.0, 142.0, 104.0]) / 128.0
    channels = [cv2.convertScaleAbs(shade, alpha=float(b)) for b in base]
    return np.ascontiguousarray(cv2.merge(channels))


def _print_markers(image: np.ndarray, layout: MarkerLayout, table: TableConfig) -> None:
    """Print each marker (white paper square with the black bit pattern) into the table texture in place.

    Each texel is the mean over _PRINT_SUBSAMPLES x _PRINT_SUBSAMPLES points: the paper (ink or white)
    is warped (nearest neighbour) onto that finer grid with the marker's pose, with a mask of where
    the paper is, and both are averaged down to texels (cv2.INTER_AREA); outside the paper the wood
    stays."""
    dictionary = _dictionary(layout.dictionary)
    res = table.texel_m
    k = _PRINT_SUBSAMPLES
    half_w, half_d = table.size_m[0] / 2, table.size_m[1] / 2
    for marker_id, L, T in zip(layout.ids, layout.lengths_m, layout.T_world_marker):
        bits = dictionary.markerSize + 2
        pattern = cv2.aruco.generateImageMarker(dictionary, int(marker_id), bits, borderBits=1)  # one px per bit
        paper = L + 2 * layout.border_m
        reach = paper / 2 * (abs(T[0, 0]) + abs(T[0, 1])) + 2 * res  # half the turned paper's box
        cx, cy = T[0, 3], T[1, 3]
        col0 = max(0, int(np.floor((cx - reach + half_w) / res)))
        col1 = min(image.shape[1], int(np.ceil((cx + reach + half_w) / res)) + 1)
        row0 = max(0, int(np.floor((half_d - (cy + reach)) / res)))
        row1 = min(image.shape[0], int(np.ceil((half_d - (cy - reach)) / res)) + 1)
        if col1 <= col0 or row1 <= row0:
            continue
        # the paper as an image in marker coordinates (column: +x, row: -y), the black square's side a
        # whole number of source pixels so that its edges fall on pixel edges
        step = res / k
        marker_px = max(bits, int(round(L / step)))
        border_px = int(round(layout.border_m / (L / marker_px)))
        step_source = L / marker_px
        square = cv2.resize(np.where(pattern == 0, INK_BLACK, PAPER_WHITE).astype(np.uint8), (marker_px, marker_px),
                            interpolation=cv2.INTER_NEAREST)
        value = cv2.copyMakeBorder(square, border_px, border_px, border_px, border_px, cv2.BORDER_CONSTANT,
                                   value=PAPER_WHITE)
        side = marker_px + 2 * border_px
        # two channels: the paper's value, and 255 where there is paper (0 outside, by the border value)
        source = np.dstack([value, np.full(value.shape, 255, np.uint8)])
        # fine-grid pixel (c, r) of this block -> world x = -half_w + (col0 + (c + 0.5) / k) * res,
        # y = half_d - (row0 + (r + 0.5) / k) * res -> marker frame (R^T (p - centre)) -> source pixel
        R = T[:2, :2]
        A_world = np.array([[step, 0.0, -half_w + col0 * res + 0.5 * step - cx],
                            [0.0, -step, half_d - row0 * res - 0.5 * step - cy]])
        to_source = np.array([[1.0 / step_source, 0.0], [0.0, -1.0 / step_source]]) @ (R.T @ A_world)
        to_source[:, 2] += side / 2 - 0.5  # marker (0, 0) is the source's centre; pixel centres at +0.5
        fine = cv2.warpAffine(source, to_source, ((col1 - col0) * k, (row1 - row0) * k),
                              flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT,
                              borderValue=(0, 0, 0, 0))
        texel = cv2.resize(fine.astype(np.float32), (col1 - col0, row1 - row0), interpolation=cv2.INTER_AREA)
        value_sum, cover = texel[..., 0], texel[..., 1] / 255.0  # mean of (value on paper, 0 off it); paper share
        block = image[row0:row1, col0:col1].astype(np.float64)
        mixed = block * (1 - cover[..., None]) + value_sum[..., None]
        image[row0:row1, col0:col1] = np.clip(np.round(mixed), 0, 255).astype(np.uint8)


def _quad(corners, uv, normal):
    """Two triangles of a planar quad with corners (4, 3) counter-clockwise from outside."""
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    normals = np.broadcast_to(np.asarray(normal, float), (2, 3, 3)).copy()
    return np.asarray(corners, float), faces, np.asarray(uv, float)[faces], normals


def make_table_surfaces(table: TableConfig, layout: MarkerLayout | None) -> list[Surface]:
    """The table top (with printed markers), its sides and the floor, as label-0 surfaces."""
    rng = np.random.default_rng(table.texture_seed)
    w, d = table.size_m
    tw, th = int(round(w / table.texel_m)), int(round(d / table.texel_m))
    image = _wood_texture(th, tw, rng=rng)
    if layout is not None and layout.ids:
        _print_markers(image, layout, table)
    hw, hd = w / 2, d / 2
    corners = [[-hw, hd, 0.0], [-hw, -hd, 0.0], [hw, -hd, 0.0], [hw, hd, 0.0]]  # ccw seen from +z
    uv = [[-0.5, -0.5], [-0.5, th - 0.5], [tw - 0.5, th - 0.5], [tw - 0.5, -0.5]]
    v, f, fuv, n = _quad(corners, uv, [0, 0, 1])
    surfaces = [Surface(v, f, Texture(image, fuv, n))]
    # table edges: a darker strip texture
    edge_image = np.clip(_wood_texture(32, 256, rng=rng).astype(np.int32) - 50, 0, 255).astype(np.uint8)
    t = table.thickness_m
    sides = [([[-hw, -hd, 0], [-hw, -hd, -t], [hw, -hd, -t], [hw, -hd, 0]], [0, -1, 0]),
             ([[hw, -hd, 0], [hw, -hd, -t], [hw, hd, -t], [hw, hd, 0]], [1, 0, 0]),
             ([[hw, hd, 0], [hw, hd, -t], [-hw, hd, -t], [-hw, hd, 0]], [0, 1, 0]),
             ([[-hw, hd, 0], [-hw, hd, -t], [-hw, -hd, -t], [-hw, -hd, 0]], [-1, 0, 0])]
    for corners, normal in sides:
        v, f, fuv, n = _quad(corners, [[0, 0], [0, 31], [255, 31], [255, 0]], normal)
        surfaces.append(Surface(v, f, Texture(edge_image, fuv, n)))
    # the floor: a tiled grey carpet-like texture, 5 mm texels
    floor_tex = np.clip(120 + 25 * cv2.GaussianBlur(rng.normal(size=(256, 256)), (0, 0), 2.0)[..., None]
                        * np.array([1.0, 0.9, 0.8]), 0, 255).astype(np.uint8)
    half = 4.0
    z = table.floor_z_m
    floor_texel = 0.005
    corners = [[-half, half, z], [-half, -half, z], [half, -half, z], [half, half, z]]
    uv = np.array([[c[0], -c[1]] for c in corners]) / floor_texel
    v, f, fuv, n = _quad(corners, uv, [0, 0, 1])
    surfaces.append(Surface(v, f, Texture(floor_tex, fuv, n)))
    return surfaces
