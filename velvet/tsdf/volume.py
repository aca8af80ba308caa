"""A dense TSDF volume bounded to a box, projective integration, trilinear lookup and ray casting.

The volume lives in its own frame ("volume"), placed in the world by ``T_world_volume``; inside it the
grid is axis aligned: voxel (i, j, k) has its centre at ``origin_volume + voxel_size_m * (i, j, k)``.
For a scan the volume frame is the support (table) frame: z up out of the support plane.

Integration follows the SDF tracker (Canelhas et al. 2013): for a voxel at camera depth z that projects
to pixel (u, v) with measured depth d, eta = d - z; the voxel is updated when -truncation_neg <= eta <=
truncation (the band; voxels further in front are not touched, which is what makes the update cheap),
with a weighted running average and a weight cap. Voxels never updated keep weight 0 = unobserved.

Only blocks of 8^3 voxels whose projection meets valid depth at a depth range overlapping the band
are visited (a coarse pass against a min/max depth tile map), so the cost scales with the observed
surface, not with the box.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from .. import geometry
from ..camera import PinholeCamera
from ..errors import ConfigError, ReconstructionError
from . import _kernels
from .config import TSDFConfig

log = logging.getLogger(__name__)

__all__ = ["TSDFVolume", "IntegrationStats", "allocate_volume", "volume_memory_bytes", "peak_memory_bytes", "integrate", "integration_pool",
           "sample_sdf", "raycast"]

#: Bytes per voxel: float32 SDF + float32 weight (+ 3 uint8 colour).
_BYTES_PER_VOXEL = 8
_BYTES_PER_VOXEL_COLOR = 3
#: Chunks of active blocks per integration thread: enough that a thread slowed by another process on its
#: core hands most of the work to the others, few enough that the per-chunk dispatch (~20 us) stays small
#: against a frame (~5-10 ms).
_CHUNKS_PER_THREAD = 8
#: What this process adds to the load average while it integrates (one busy thread).
_OWN_LOAD = 1.0
#: A core counts as idle when other processes use less than half of it on average.
_IDLE_ROUNDING = 0.5
#: Below this many active blocks per thread one thread is faster (dispatch would dominate).
_MIN_BLOCKS_PER_THREAD = 16


@dataclass(frozen=True, eq=False)
class TSDFVolume:
    """A truncated signed distance volume (an accumulator: :func:`integrate` updates its arrays in place).

    Attributes:
        voxel_size_m: voxel edge, metres.
        truncation_m: positive truncation (in front of surfaces), metres.
        truncation_neg_m: negative truncation (behind surfaces), metres.
        T_world_volume: (4, 4) pose of the volume frame in the world.
        origin_volume: (3,) centre of voxel (0, 0, 0) in the volume frame, metres.
        sdf: (nx, ny, nz) float32 signed distance along the optical axis, metres (positive in front).
        weight: (nx, ny, nz) float32 accumulated weights; 0 = never observed.
        color: (nx, ny, nz, 3) uint8 running-average RGB, or None.
    """

    voxel_size_m: float
    truncation_m: float
    truncation_neg_m: float
    T_world_volume: np.ndarray
    origin_volume: np.ndarray
    sdf: np.ndarray
    weight: np.ndarray
    color: np.ndarray | None = None

    @property
    def dims(self) -> tuple[int, int, int]:
        """(nx, ny, nz) voxels."""
        return tuple(int(n) for n in self.sdf.shape)

    @property
    def bounds_volume(self) -> np.ndarray:
        """(2, 3) min / max voxel centres in the volume frame, metres."""
        return np.stack([self.origin_volume,
                         self.origin_volume + self.voxel_size_m * (np.array(self.dims) - 1)])

    def grid_points_volume(self) -> np.ndarray:
        """(nx, ny, nz, 3) voxel centres in the volume frame (allocates; for tests and small volumes)."""
        axes = [self.origin_volume[a] + self.voxel_size_m * np.arange(n) for a, n in enumerate(self.dims)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)

    def observed_fraction(self) -> float:
        return float(np.count_nonzero(self.weight) / self.weight.size)


@dataclass(frozen=True)
class IntegrationStats:
    """What one :func:`integrate` call did: active blocks and updated voxels."""

    blocks_active: int
    blocks_total: int
    voxels_updated: int


def volume_memory_bytes(dims, *, color: bool) -> int:
    """Bytes of the volume's own arrays for ``dims`` voxels."""
    n = int(np.prod(np.asarray(dims, dtype=np.int64)))
    return n * (_BYTES_PER_VOXEL + (_BYTES_PER_VOXEL_COLOR if color else 0))


#: Meshing temporaries per voxel on top of the volume: marching-tetrahedra codes and masks (2 uint8) and the
#: per-voxel vertex base (int32), plus ~1 B of smaller arrays (16-17 B per voxel in all, measured with the next).
_MESHING_BYTES_PER_VOXEL = 6


@dataclass(frozen=True)
class SurfaceModel:
    """How much surface (and so mesh) a volume's box produces, for :func:`peak_memory_bytes`.

    Attributes:
        faces_per_box_surface_voxel: triangles per voxel-face of the box's surface.
        bytes_per_face: peak bytes per triangle (marching output, Mesh, clean-up, decimation, PLY copies).
        baseline_bytes: the process with its libraries loaded, before any volume.
    """

    faces_per_box_surface_voxel: float
    bytes_per_face: float
    baseline_bytes: int


#: Profiles measured with peak RSS (ru_maxrss) on synthetic recordings (2 ideal views):
#: "object": `velvet scan` boxes hug the object: 6.0 triangles per box-surface voxel (box_tall at 1 mm,
#: 1.34 M raw faces), ~400 B per face (the full mesh is kept beside the decimated one), ~390 MB process
#: (gtsam, OpenCV, open3d); peaks 538 / 1047 MB at 2 / 1 mm against estimates of 575 / 1150 MB.
#: "scene": `velvet fuse` boxes span a room or table scene: 0.9 triangles per box-surface voxel, 172-190 B per
#: face, ~275 MB process; peaks 286 / 1027 / 2009 / 2842 MB at 20 / 4 / 3 / 2.6 mm against 310-2990 MB.
SURFACE_MODELS = {
    "object": SurfaceModel(faces_per_box_surface_voxel=7.0, bytes_per_face=400.0, baseline_bytes=400 * 1024**2),
    "scene": SurfaceModel(faces_per_box_surface_voxel=1.0, bytes_per_face=200.0, baseline_bytes=300 * 1024**2),
}


def peak_memory_bytes(dims, *, color: bool, surface: str = "object") -> int:
    """Estimated peak memory of fusing and meshing a volume of ``dims`` voxels, bytes (process included).

    The volume's arrays, the meshing temporaries per voxel, and the triangles the surface produces
    (from the box's surface in voxels and the :data:`SURFACE_MODELS` profile ``surface``), on top of
    the loaded process.
    """
    model = SURFACE_MODELS[surface]
    nx, ny, nz = (int(d) for d in np.asarray(dims, dtype=np.int64).reshape(3))
    voxels = nx * ny * nz
    faces = model.faces_per_box_surface_voxel * 2 * (nx * ny + ny * nz + nx * nz)
    return int(model.baseline_bytes + volume_memory_bytes(dims, color=color) + _MESHING_BYTES_PER_VOXEL * voxels
               + model.bytes_per_face * faces)


def _volume_dims(extent: np.ndarray, voxel_size_m: float) -> np.ndarray:
    return np.maximum(2, np.ceil(extent / voxel_size_m).astype(np.int64) + 1)


def fitting_voxel_size(extent: np.ndarray, *, limit_bytes: int, color: bool, start_m: float,
                       surface: str = "object") -> float | None:
    """The smallest voxel size (rounded up to 0.1 mm) whose :func:`peak_memory_bytes` fits ``limit_bytes``,
    or None when even one voxel across the box does not fit (the limit is below the process itself)."""
    step = 1e-4

    def need(voxel_size_m: float) -> int:
        return peak_memory_bytes(_volume_dims(extent, voxel_size_m), color=color, surface=surface)

    if need(float(extent.max())) > limit_bytes:
        return None
    low, high = start_m, max(start_m * 2, step)
    while need(high) > limit_bytes:
        low, high = high, high * 2
    for _ in range(60):  # bisection on a monotone estimate
        middle = (low + high) / 2
        if need(middle) > limit_bytes:
            low = middle
        else:
            high = middle
    size = math.ceil(high / step) * step
    while need(size) > limit_bytes:  # the rounded suggestion must itself pass
        size += step
    return size


def allocate_volume(box_min_volume: np.ndarray, box_max_volume: np.ndarray, *, config: TSDFConfig = TSDFConfig(),
                    T_world_volume: np.ndarray | None = None, surface: str = "object") -> TSDFVolume:
    """An empty (unobserved) volume covering the box [box_min, box_max] (volume frame, metres).

    Raises ReconstructionError when the box is empty and ConfigError when the estimated peak of fusing
    and meshing it (:func:`peak_memory_bytes` with the ``surface`` profile: "object" for a box around
    one object, "scene" for a room or table scene) exceeds ``config.max_memory_bytes``; the message
    gives the estimate and a voxel size whose estimate fits.
    """
    box_min = np.asarray(box_min_volume, dtype=np.float64).reshape(3)
    box_max = np.asarray(box_max_volume, dtype=np.float64).reshape(3)
    extent = box_max - box_min
    if not np.all(np.isfinite(extent)) or np.any(extent <= 0):
        raise ReconstructionError(f"TSDF box {box_min.tolist()} .. {box_max.tolist()} m is empty; give a box with "
                                  "max > min on every axis")
    vs = config.voxel_size_m
    dims = _volume_dims(extent, vs)
    need = peak_memory_bytes(dims, color=config.integrate_color, surface=surface)
    if need > config.max_memory_bytes:
        fits = fitting_voxel_size(extent, limit_bytes=config.max_memory_bytes, color=config.integrate_color,
                                  start_m=vs, surface=surface)
        advice = (f"use a voxel size of at least {fits * 1000:.1f} mm (--voxel-size {fits:.4f}), a smaller box "
                  "(--box), or raise the memory limit" if fits is not None else
                  f"the limit is below what the program itself needs "
                  f"(~{SURFACE_MODELS[surface].baseline_bytes / 1024**3:.2f} GiB); "
                  "raise it")
        raise ConfigError(
            f"TSDF volume of {dims.tolist()} voxels ({extent.round(3).tolist()} m at {vs * 1000:g} mm) needs about "
            f"{need / 1024**3:.2f} GiB at its peak (volume, meshing and mesh), over the limit of "
            f"{config.max_memory_bytes / 1024**3:.2f} GiB; {advice}"
        )
    T = np.eye(4) if T_world_volume is None else np.asarray(T_world_volume, dtype=np.float64)
    shape = tuple(int(n) for n in dims)
    return TSDFVolume(
        voxel_size_m=vs,
        truncation_m=config.truncation_m,
        truncation_neg_m=config.truncation_neg_m,
        T_world_volume=T,
        origin_volume=box_min.copy(),
        sdf=np.full(shape, np.float32(config.truncation_m), dtype=np.float32),
        weight=np.zeros(shape, dtype=np.float32),
        color=np.zeros(shape + (3,), dtype=np.uint8) if config.integrate_color else None,
    )


def integration_pool(config: TSDFConfig = TSDFConfig()):
    """Helper threads for a sequence of :func:`integrate` calls (a context manager).

    Passing it as ``pool=`` saves starting threads for every frame (about 0.2 ms of a 6 ms frame,
    measured here); without threads to spare (``integration_threads`` 1, or one CPU) it gives None.
    """
    if config.integration_threads == 1:
        return contextlib.nullcontext()
    helpers = (config.integration_threads or _usable_cpus()) - 1
    if helpers < 1:
        return contextlib.nullcontext()
    return ThreadPoolExecutor(max_workers=helpers, thread_name_prefix="velvet-tsdf")


def integrate(volume: TSDFVolume, depth_m: np.ndarray, camera: PinholeCamera, T_world_camera: np.ndarray, *,
              config: TSDFConfig = TSDFConfig(), color: np.ndarray | None = None,
              pool: ThreadPoolExecutor | None = None) -> IntegrationStats:
    """Fuse one depth image (H, W) float32 metres (0, NaN, inf or negative = none) seen from ``T_world_camera``
    into ``volume``.

    ``color`` (H, W, 3) uint8 RGB registered to the depth is averaged into the volume's colour when both
    exist. Updates ``volume.sdf``, ``volume.weight`` (and ``volume.color``) in place. ``pool`` (from
    :func:`integration_pool`) lends the helper threads; without it each call starts its own.
    """
    depth = np.ascontiguousarray(depth_m, dtype=np.float32)  # NaN / inf / <= 0: no data, the kernels skip them
    if depth.shape != camera.shape:
        raise ReconstructionError(f"depth image of shape {depth.shape} does not match the camera's {camera.shape}")
    with _kernels.threads(config.threads):
        workers = integration_workers(config.integration_threads)
        if workers > 1 and pool is None:
            with ThreadPoolExecutor(max_workers=workers - 1) as own_pool:
                return _integrate(volume, depth, camera, T_world_camera, config=config, color=color,
                                  pool=own_pool, workers=workers)
        return _integrate(volume, depth, camera, T_world_camera, config=config, color=color,
                          pool=pool if workers > 1 else None, workers=workers)


def _integrate(volume, depth, camera, T_world_camera, *, config, color, pool, workers):
    T_camera_volume = geometry.invert(T_world_camera) @ volume.T_world_volume
    R = np.ascontiguousarray(T_camera_volume[:3, :3])
    t = np.ascontiguousarray(T_camera_volume[:3, 3])
    tile = _kernels.TILE
    shape_tiles = (-(-camera.height // tile), -(-camera.width // tile))
    tmin = np.empty(shape_tiles, dtype=np.float32)
    tmax = np.empty(shape_tiles, dtype=np.float32)
    dmin, dmax = np.float32(config.depth_min_m), np.float32(config.depth_max_m)
    dims = np.array(volume.dims, dtype=np.int64)
    flags = np.empty(tuple(-(-dims // _kernels.BLOCK)), dtype=np.uint8)
    use_color = volume.color is not None and color is not None
    if use_color:
        image = np.ascontiguousarray(color, dtype=np.uint8)
        if image.shape != camera.shape + (3,):
            raise ReconstructionError(f"colour image of shape {image.shape} does not match the camera's "
                                      f"{camera.shape + (3,)}")
        vol_color = volume.color
    else:
        image = np.zeros((1, 1, 3), dtype=np.uint8)
        vol_color = np.zeros((1, 1, 1, 3), dtype=np.uint8)

    def tiles(rows):
        _kernels.depth_tiles(depth, dmin, dmax, tile, tmin, tmax, rows[0], rows[1])
        return 0

    def cull(slabs):
        _kernels.active_blocks(dims, volume.origin_volume, volume.voxel_size_m, R, t, camera.fx, camera.fy,
                               camera.cx, camera.cy, camera.width, camera.height, tmin, tmax, tile,
                               volume.truncation_m, volume.truncation_neg_m, _kernels.BLOCK, flags, slabs[0],
                               slabs[1])
        return 0

    def fuse(chunk):
        return int(_kernels.integrate_blocks(
            volume.sdf, volume.weight, vol_color, use_color, chunk, volume.origin_volume, volume.voxel_size_m,
            R, t, camera.fx, camera.fy, camera.cx, camera.cy, depth, image, config.depth_min_m, config.depth_max_m,
            volume.truncation_m, volume.truncation_neg_m, config.max_weight, config.weight_mode == "inverse_square",
            _kernels.BLOCK, tmin, tmax, tile, True))

    _run_chunks(pool, workers - 1, tiles, _ranges(shape_tiles[0], workers))
    _run_chunks(pool, workers - 1, cull, _ranges(flags.shape[0], workers))
    blocks = np.argwhere(flags).astype(np.int64)
    updated = 0
    if len(blocks):
        pieces = (np.array_split(blocks, _CHUNKS_PER_THREAD * workers)
                  if len(blocks) >= _MIN_BLOCKS_PER_THREAD * workers else [blocks])
        updated = _run_chunks(pool, workers - 1, fuse, pieces)
    return IntegrationStats(blocks_active=len(blocks), blocks_total=int(flags.size), voxels_updated=updated)


def _ranges(n: int, workers: int) -> list[tuple[int, int]]:
    """[start, stop) ranges splitting n items into about ``_CHUNKS_PER_THREAD * workers`` pieces."""
    pieces = max(1, min(n, _CHUNKS_PER_THREAD * workers if workers > 1 else 1))
    edges = np.linspace(0, n, pieces + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def _run_chunks(pool, helper_threads, job, chunks) -> int:
    """Sum of job(chunk) over chunks; with a pool, ``helper_threads`` of its threads and this one take
    chunks from one queue.

    The kernels release the GIL and the chunks write disjoint parts of the outputs, so they run
    concurrently without locks; handing out many small chunks balances the load (a thread whose core is
    busy with another process simply takes fewer, nobody waits at a barrier for it).
    """
    if pool is None or len(chunks) == 1:
        return sum(job(c) for c in chunks)
    queue = iter(chunks)  # next() on it is atomic under the GIL

    def drain():
        total = 0
        for chunk in queue:
            total += job(chunk)
        return total

    helpers = [pool.submit(drain) for _ in range(helper_threads)]
    total = drain()
    return total + sum(f.result() for f in helpers)


def _usable_cpus() -> int:
    """CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def integration_workers(requested: int) -> int:
    """Threads for :func:`integrate`: ``requested``, or with 0 the CPUs this process may use that other
    processes leave idle (the 1-minute load average, counting this process as one), at least 1."""
    if requested > 0:
        return requested
    cpus = _usable_cpus()
    try:
        others = max(0.0, os.getloadavg()[0] - _OWN_LOAD)
    except OSError:  # load average unavailable
        others = 0.0
    return int(max(1, min(cpus, math.floor(cpus - others + _IDLE_ROUNDING))))


def sample_sdf(volume: TSDFVolume, points_world: np.ndarray, *, min_weight: float = 0.0, threads: int = 1
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Trilinear SDF at (N, 3) world points.

    Returns (values (N,) metres, gradients (N, 3) in the world frame, valid (N,) bool); a point is valid
    when the 8 voxels around it have weight > ``min_weight``.
    """
    T_volume_world = geometry.invert(volume.T_world_volume)
    p = np.ascontiguousarray(geometry.transform_points(T_volume_world, np.asarray(points_world, dtype=np.float64)))
    with _kernels.threads(threads):
        values, grads, valid = _kernels.sample_points(volume.sdf, volume.weight, p, volume.origin_volume,
                                                      volume.voxel_size_m, float(min_weight))
    return values, geometry.rotate_vectors(volume.T_world_volume, grads), valid


def raycast(volume: TSDFVolume, camera: PinholeCamera, T_world_camera: np.ndarray, *,
            depth_range_m: tuple[float, float] = (0.05, 10.0), min_weight: float = 0.0, threads: int = 1
            ) -> tuple[np.ndarray, np.ndarray]:
    """Render the volume's zero level from a camera.

    Returns (depth (H, W) float32 metres along the optical axis, 0 = no surface; normals (H, W, 3) float32
    unit outward normals in the camera frame, 0 where no surface).
    """
    near, far = depth_range_m
    if not 0 < near < far:
        raise ConfigError(f"raycast: depth_range_m must satisfy 0 < near < far, got {depth_range_m}")
    T_volume_camera = geometry.invert(volume.T_world_volume) @ np.asarray(T_world_camera, dtype=np.float64)
    with _kernels.threads(threads):
        return _kernels.raycast(volume.sdf, volume.weight, volume.origin_volume, volume.voxel_size_m,
                                np.ascontiguousarray(T_volume_camera[:3, :3]),
                                np.ascontiguousarray(T_volume_camera[:3, 3]), camera.fx, camera.fy, camera.cx,
                                camera.cy, camera.width, camera.height, near, far, volume.truncation_m,
                                float(min_weight))
