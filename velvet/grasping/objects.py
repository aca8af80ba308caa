"""The object side of planning: mesh repair, closest points, a signed-distance grid, principal axes.

:func:`prepare_object` checks and repairs a mesh (trimesh) and builds an :class:`ObjectGeometry`:
open3d's RaycastingScene for exact closest points (the energy) and unsigned distances, the mesh's
generalised winding number (velvet.grasping.winding) for inside/outside, and a signed-distance grid
(exact distances signed by the winding number) for the fast legality tests of annealing. All
coordinates are metres in the object frame.

Inside/outside never comes from open3d's ``compute_occupancy`` / ``compute_signed_distance``: they
decide by the parity of one ray, which flips when the ray grazes an edge or a vertex (on the
synthetic keg a grid point 46 mm outside came out inside; tests/grasping/test_winding.py).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import PlanningError
from ..mesh import Mesh
from ._kernels import grid_closest_points, trilinear
from .winding import INSIDE_THRESHOLD, WindingTree, build_winding_tree, winding_numbers

__all__ = ["ObjectGeometryConfig", "ObjectGeometry", "repair_mesh", "prepare_object", "min_width_m"]

log = logging.getLogger(__name__)

#: Hull face normals per block in :func:`min_width_m` (bounds its temporary to ~8 MB per 1000 hull vertices).
MIN_WIDTH_CHUNK = 1024


@dataclass(frozen=True)
class ObjectGeometryConfig:
    """How the object's mesh is checked and sampled.

    Attributes:
        repair: repair a mesh that is not watertight or has degenerate faces (merge duplicate
            vertices, drop degenerate/duplicate faces, drop stray open pieces, fill holes, fix
            winding) instead of refusing it.
        max_dropped_area_fraction: repair may drop open pieces (stray triangles of a scan) only if
            they hold at most this fraction of the surface area (1 %: anything more changes the shape).
        degenerate_area_m2: a face with less area than this is degenerate (1e-12 m^2 = a triangle
            of micrometre sides, far below any scan's resolution).
        sdf_voxel_m: voxel size of the signed-distance grid (3 mm: legality tests tolerate about 2 mm
            of penetration, and the grid's error is about half a voxel).
        sdf_max_voxels: cap on the grid size (voxels get coarser for large objects; 2 M float32 = 8 MB).
        sdf_margin_m: grid margin around the object (beyond it everything is "far outside"). 4 cm:
            the annealing's energy reads closest points from the grid (see
            :meth:`ObjectGeometry.grid_closest_points`), and a contact 4 cm off alone adds 13 of the
            E_max = 20; contacts beyond the grid fall back to open3d.
        support_plane: the object rests on a table at its lowest point (the scan's object frame: z up,
            base on the table); grasps must not put the gripper below that plane.
        planning_faces: a (repaired) mesh with more faces is simplified to about this many (open3d
            quadric decimation) for the planner's own working copy: every query (distance grid,
            closest points, winding number, the exact collision check's vertex and edge tests) then
            runs on the copy, whose cost grows with the face count (``velvet scan`` stores
            200k-400k faces). 0 = never simplify. Why 20 000: on marched scans of the paper's five
            objects (245k-328k faces, scripts/bench_planner.py) the copy deviates by 0.01-0.23 mm
            (``simplification_error_m``), a tenth of the 2 mm collision tolerance and well inside
            the 3 mm distance grid, so the exact checks run on the copy with that tolerance. The
            energy's change against the full mesh was not measured yet (bench_planner.py
            --simplification does it).
        max_simplification_error_m: the copy is used only if the full mesh's vertices lie within
            this distance of it (1 mm: half the collision tolerance); otherwise the full mesh is
            kept (and a log line says why).
    """

    repair: bool = True
    max_dropped_area_fraction: float = 0.01
    degenerate_area_m2: float = 1e-12
    sdf_voxel_m: float = 0.003
    sdf_max_voxels: int = 2_000_000
    sdf_margin_m: float = 0.04
    support_plane: bool = True
    planning_faces: int = 20_000
    max_simplification_error_m: float = 0.001


def repair_mesh(mesh: Mesh, *, config: ObjectGeometryConfig = ObjectGeometryConfig(),
                name: str = "object") -> tuple[Mesh, list[str]]:
    """A watertight, consistently wound copy of ``mesh`` and the list of repairs made.

    Raises PlanningError naming the object when the mesh is empty, or not watertight and repair is
    off, or cannot be repaired.
    """
    import trimesh

    if mesh.is_empty or len(mesh.vertices) < 4:
        raise PlanningError(f"object {name!r}: the mesh is empty ({len(mesh.faces)} faces); store a real model")
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    repairs: list[str] = []
    area = tm.area_faces
    degenerate = int(np.count_nonzero(area < config.degenerate_area_m2))
    if tm.is_watertight and tm.is_winding_consistent and degenerate == 0 and tm.volume > 0:
        return mesh, repairs
    problems = []
    if not tm.is_watertight:
        problems.append("is not watertight")
    if degenerate:
        problems.append(f"has {degenerate} degenerate faces")
    if not tm.is_winding_consistent:
        problems.append("has inconsistent face winding")
    if not config.repair:
        raise PlanningError(f"object {name!r}: the mesh {' and '.join(problems) or 'is inside out'}; "
                            "planning needs a closed surface: re-mesh the scan or enable repair")
    n_vertices = len(tm.vertices)
    tm.merge_vertices()
    if len(tm.vertices) < n_vertices:
        repairs.append(f"merged {n_vertices - len(tm.vertices)} duplicate vertices")
    keep = tm.area_faces >= config.degenerate_area_m2
    if not keep.all():
        repairs.append(f"dropped {int((~keep).sum())} degenerate faces")
        tm.update_faces(keep)
    unique = tm.unique_faces()
    if len(unique) < len(tm.faces):
        repairs.append(f"dropped {len(tm.faces) - len(unique)} duplicate faces")
        tm.update_faces(unique)
    tm.remove_unreferenced_vertices()
    if not tm.is_watertight:
        parts = tm.split(only_watertight=False, repair=False)
        closed = [p for p in parts if p.is_watertight]
        dropped = sum(p.area for p in parts if not p.is_watertight)
        if closed and dropped <= config.max_dropped_area_fraction * tm.area:
            if len(closed) < len(parts):
                repairs.append(f"dropped {len(parts) - len(closed)} open pieces "
                               f"({100 * dropped / tm.area:.2g} % of the area)")
            tm = trimesh.util.concatenate(closed) if len(closed) > 1 else closed[0]
        else:
            n_faces = len(tm.faces)
            trimesh.repair.fill_holes(tm)
            repairs.append(f"filled holes with {len(tm.faces) - n_faces} faces")
    faces_before = np.array(tm.faces, copy=True)
    trimesh.repair.fix_normals(tm)
    if len(tm.faces) == len(faces_before) and not np.array_equal(tm.faces, faces_before):
        repairs.append("fixed face winding / orientation")
    if not tm.is_watertight or tm.volume <= 0:
        raise PlanningError(f"object {name!r}: the mesh {' and '.join(problems)} and could not be repaired "
                            f"({', '.join(repairs) or 'no repair applied'}); re-mesh the scan (e.g. from "
                            "the TSDF with a closed volume) before planning")
    return Mesh(np.asarray(tm.vertices), np.asarray(tm.faces)), repairs


def min_width_m(vertices: np.ndarray) -> float:
    """Width (m) of the object in its narrowest direction among the convex hull's face normals
    (exact for the minimum over face normals; an upper bound of the true minimum width)."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        hull = ConvexHull(vertices)
    except QhullError:
        return 0.0
    normals = hull.equations[:, :3]
    points = vertices[hull.vertices]
    # In chunks of normals: a (hull vertices x hull faces) matrix of a round scan is gigabytes.
    width = np.inf
    for start in range(0, len(normals), MIN_WIDTH_CHUNK):
        proj = points @ normals[start:start + MIN_WIDTH_CHUNK].T
        width = min(width, float((proj.max(axis=0) - proj.min(axis=0)).min()))
    return width


@dataclass(eq=False)
class ObjectGeometry:
    """A repaired object mesh with its query structures (built by :func:`prepare_object`).

    Attributes:
        name: object name (for messages).
        mesh: the repaired, watertight mesh (object frame, metres).
        repairs: what repair changed (empty if nothing).
        vertex_normals: (V, 3) outward unit normals (area-weighted face normals).
        principal_axes: (3, 3) rows = principal directions of the surface, largest spread first.
        centroid: (3,) area-weighted surface centroid.
        center_of_mass: (3,) centre of mass of the enclosed solid at uniform density, metres.
        support_z_m: height of the table plane (the lowest vertex) or None without a support plane.
        min_width_m: narrowest width (see :func:`min_width_m`).
        sdf_origin / sdf_voxel_m / sdf_values: signed-distance grid (negative inside), (nx, ny, nz)
            float64 samples at ``origin + voxel * index``.
        nthreads: threads for open3d queries (0 = all cores; 1 inside a process pool).
        source_faces: faces of the repaired mesh before simplification (``len(mesh.faces)`` if none).
        simplification_error_m: largest distance (m) of a vertex of the repaired full mesh from the
            working copy or of a vertex of the copy from the full mesh (0 without simplification).
    """

    name: str
    mesh: Mesh
    repairs: list[str]
    vertex_normals: np.ndarray
    principal_axes: np.ndarray
    centroid: np.ndarray
    center_of_mass: np.ndarray
    support_z_m: float | None
    min_width_m: float
    sdf_origin: np.ndarray
    sdf_voxel_m: float
    sdf_values: np.ndarray
    nthreads: int = 0
    source_faces: int = 0
    simplification_error_m: float = 0.0
    _scene: object = field(default=None, repr=False)
    _winding: WindingTree | None = field(default=None, repr=False)
    closest_point_queries: int = 0
    _edges: object = field(default=None, repr=False)
    _max_edge: object = field(default=None, repr=False)

    def closest_points(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) closest points on the mesh to (N, 3) query points (open3d RaycastingScene)."""
        import open3d as o3d

        points = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
        self.closest_point_queries += len(points)
        result = self._scene.compute_closest_points(o3d.core.Tensor(points), nthreads=self.nthreads)
        return result["points"].numpy().astype(np.float64)

    def closest_points_and_normals(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) closest points on the mesh to (N, 3) query points and (N, 3) the outward unit
        normals of the triangles they lie on (open3d RaycastingScene)."""
        import open3d as o3d

        points = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
        self.closest_point_queries += len(points)
        result = self._scene.compute_closest_points(o3d.core.Tensor(points), nthreads=self.nthreads)
        return result["points"].numpy().astype(np.float64), result["primitive_normals"].numpy().astype(np.float64)

    def winding_numbers(self, points: np.ndarray) -> np.ndarray:
        """(N,) generalised winding numbers of (N, 3) points: about 1 inside, 0 outside."""
        if self._winding is None:
            self._winding = build_winding_tree(self.mesh.vertices, self.mesh.faces)
        return winding_numbers(self._winding, points, nthreads=self.nthreads)

    def occupancy(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: query points inside the object (winding number >= 0.5; exact for a closed mesh)."""
        return self.winding_numbers(points) >= INSIDE_THRESHOLD

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) exact signed distance (m, negative inside): open3d's unsigned distance, the winding
        number's sign (slow: for checks, not loops)."""
        import open3d as o3d

        points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        distance = self._scene.compute_distance(o3d.core.Tensor(points.astype(np.float32)), nthreads=self.nthreads)
        distance = distance.numpy().astype(np.float64)
        return np.where(self.occupancy(points), -distance, distance)

    def grid_distance(self, points: np.ndarray) -> np.ndarray:
        """(...,) signed distance (m) from the grid, trilinear; far outside beyond the grid."""
        points = np.asarray(points, dtype=np.float64)
        shape = points.shape[:-1]
        flat = np.ascontiguousarray(points.reshape(-1, 3))
        out = np.empty(len(flat))
        trilinear(self.sdf_values, self.sdf_origin, 1.0 / self.sdf_voxel_m, flat,
                            float(self.sdf_far_m), out)
        return out.reshape(shape)

    @property
    def mesh_edges(self) -> np.ndarray:
        """(E, 2) unique vertex-index pairs of the mesh's edges (cached)."""
        if self._edges is None:
            faces = self.mesh.faces
            e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
            self._edges = np.unique(e, axis=0)
        return self._edges

    @property
    def max_edge_m(self) -> float:
        """Length (m) of the mesh's longest edge (cached)."""
        if self._max_edge is None:
            e = self.mesh_edges
            self._max_edge = float(np.linalg.norm(self.mesh.vertices[e[:, 0]] - self.mesh.vertices[e[:, 1]],
                                                  axis=1).max())
        return self._max_edge

    def ray_hit_distance(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """(N,) first surface hit along rays ``origins + t directions`` (t in units of the (N, 3)
        direction vectors, inf without a hit), open3d ray casting."""
        import open3d as o3d

        rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
        result = self._scene.cast_rays(o3d.core.Tensor(rays), nthreads=self.nthreads)
        return result["t_hit"].numpy().astype(np.float64)

    def grid_closest_points(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Approximate closest surface points from the signed-distance grid: c = p - sdf(p) g / |g|,
        with sdf trilinear and g its analytic gradient (the annealing's energy; the grid holds exact
        signed distances at its points).

        Accuracy (tests/grasping/test_objects.py, 3 mm voxels): on planes exact up to float
        rounding; elsewhere the trilinear error of about voxel^2 / (8 R) on a surface of curvature
        radius R plus up to a fraction of a voxel within a voxel or two of sharp edges.

        Args:
            points: (N, 3) query points, object frame, metres.

        Returns:
            ``(closest (N, 3), valid (N,) bool)``: ``valid`` is False beyond the grid (those rows
            are undefined; ask :meth:`closest_points`).
        """
        flat = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        out = np.empty_like(flat)
        valid = np.empty(len(flat), dtype=np.bool_)
        grid_closest_points(self.sdf_values, self.sdf_origin, 1.0 / self.sdf_voxel_m, flat, out, valid)
        return out, valid

    def __post_init__(self) -> None:
        # Distance reported outside the grid: its largest value (a lower bound out there).
        self.sdf_far_m = float(self.sdf_values.max())


def _distance_to_mesh(mesh: Mesh, points: np.ndarray, nthreads: int) -> np.ndarray:
    """(N,) unsigned distance (m) of (N, 3) points to ``mesh`` (open3d)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene(nthreads=nthreads)
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32)), nthreads=nthreads).numpy()


def simplify_for_planning(mesh: Mesh, *, config: ObjectGeometryConfig, name: str = "object",
                          nthreads: int = 0) -> tuple[Mesh, float, str | None]:
    """The planner's working copy of a repaired mesh: quadric-decimated to about
    ``config.planning_faces`` faces when it has more (see :class:`ObjectGeometryConfig`).

    Returns ``(mesh, error_m, note)``: the copy (or ``mesh`` itself), the largest vertex distance
    between the two (both ways), and a line for the repair log (None if unchanged).
    """
    import open3d as o3d

    if config.planning_faces <= 0 or len(mesh.faces) <= config.planning_faces:
        return mesh, 0.0, None
    o3d_mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices),
                                         o3d.utility.Vector3iVector(mesh.faces.astype(np.int32)))
    o3d_mesh = o3d_mesh.simplify_quadric_decimation(int(config.planning_faces))
    o3d_mesh.remove_unreferenced_vertices()
    simplified = Mesh(np.asarray(o3d_mesh.vertices), np.asarray(o3d_mesh.triangles))
    try:
        simplified, _ = repair_mesh(simplified, config=config, name=name)
    except PlanningError as error:
        log.warning("object %r: keeping the full %d-face mesh, its simplification is unusable: %s", name,
                    len(mesh.faces), error)
        return mesh, 0.0, None
    # Both ways: the original's vertices from the copy and the copy's vertices from the original.
    error_m = float(max(_distance_to_mesh(simplified, mesh.vertices, nthreads).max(),
                        _distance_to_mesh(mesh, simplified.vertices, nthreads).max()))
    if error_m > config.max_simplification_error_m:
        log.warning("object %r: keeping the full %d-face mesh, its %d-face simplification is %.2f mm off "
                    "(limit %.2f mm)", name, len(mesh.faces), len(simplified.faces), 1000 * error_m,
                    1000 * config.max_simplification_error_m)
        return mesh, 0.0, None
    note = (f"planning on a {len(simplified.faces)}-face simplification of the {len(mesh.faces)}-face mesh "
            f"(max deviation {1000 * error_m:.2f} mm)")
    return simplified, error_m, note


#: Grid points of a connected region farther than this many voxels from the surface share one side
#: of it: a 6-neighbour segment crossing the surface has an end within half a voxel of it (0.5),
#: plus slack for open3d's float32 distances.
FAR_REGION_VOXELS = 0.6
#: Winding numbers evaluated per far region (first, middle and last of its points) and majority-voted.
FAR_REGION_SAMPLES = 3


def grid_signed_distance(scene, tree: WindingTree, grid: np.ndarray, *, nthreads: int = 0
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Exact unsigned distances and inside/outside of a (nx, ny, nz, 3) regular grid of points.

    The distance is open3d's (every point); the side is the winding number's, evaluated only where
    it is needed: at points within ``FAR_REGION_VOXELS`` voxels of the surface, and at a few points
    of each connected region of the others (6-connectivity), which lie wholly on one side. Returns
    ``(distance (nx, ny, nz) m, inside (nx, ny, nz) bool)``.
    """
    import open3d as o3d
    from scipy import ndimage

    shape = grid.shape[:3]
    flat = grid.reshape(-1, 3)
    voxel = float(np.linalg.norm(grid[1, 0, 0] - grid[0, 0, 0])) if shape[0] > 1 else 1.0
    distance = scene.compute_distance(o3d.core.Tensor(flat.astype(np.float32)), nthreads=nthreads).numpy()
    distance = distance.astype(np.float64)
    near = distance <= FAR_REGION_VOXELS * voxel
    inside = np.zeros(len(flat), dtype=bool)
    inside[near] = winding_numbers(tree, flat[near], nthreads=nthreads) >= INSIDE_THRESHOLD
    labels, n_regions = ndimage.label(~near.reshape(shape))
    labels = labels.reshape(-1)
    if n_regions:
        order = np.argsort(labels, kind="stable")
        starts = np.searchsorted(labels[order], np.arange(1, n_regions + 1))
        ends = np.searchsorted(labels[order], np.arange(1, n_regions + 1), side="right") - 1
        picks = np.stack([starts, (starts + ends) // 2, ends], axis=1)[:, :FAR_REGION_SAMPLES]
        votes = winding_numbers(tree, flat[order[picks.reshape(-1)]], nthreads=nthreads) >= INSIDE_THRESHOLD
        region_inside = votes.reshape(n_regions, -1).sum(axis=1) * 2 > picks.shape[1]
        far = labels > 0
        inside[far] = region_inside[labels[far] - 1]
    return distance.reshape(shape), inside.reshape(shape)


def prepare_object(mesh: Mesh, *, name: str = "object",
                   config: ObjectGeometryConfig = ObjectGeometryConfig(), nthreads: int = 0) -> ObjectGeometry:
    """Repair ``mesh`` (or refuse it), simplify a large one (the planner's working copy, see
    :class:`ObjectGeometryConfig`.planning_faces) and build the query structures for planning."""
    import open3d as o3d
    import trimesh

    repaired, repairs = repair_mesh(mesh, config=config, name=name)
    source_faces = len(repaired.faces)
    repaired, simplification_error, note = simplify_for_planning(repaired, config=config, name=name,
                                                                 nthreads=nthreads)
    if note is not None:
        repairs = [*repairs, note]
    for r in repairs:
        log.info("object %r: %s", name, r)
    tm = trimesh.Trimesh(repaired.vertices, repaired.faces, process=False)
    normals = np.asarray(tm.vertex_normals, dtype=np.float64)
    areas = tm.area_faces
    centers = tm.triangles_center
    centroid = (areas[:, None] * centers).sum(0) / areas.sum()
    diffs = centers - centroid
    cov = (areas[:, None, None] * diffs[:, :, None] * diffs[:, None, :]).sum(0) / areas.sum()
    eigval, eigvec = np.linalg.eigh(cov)
    axes = eigvec[:, ::-1].T.copy()

    scene = o3d.t.geometry.RaycastingScene(nthreads=nthreads)
    scene.add_triangles(o3d.core.Tensor(repaired.vertices.astype(np.float32)),
                        o3d.core.Tensor(repaired.faces.astype(np.uint32)))

    lo = repaired.vertices.min(0) - config.sdf_margin_m
    hi = repaired.vertices.max(0) + config.sdf_margin_m
    voxel = config.sdf_voxel_m
    extent = hi - lo
    if np.prod(np.ceil(extent / voxel) + 1) > config.sdf_max_voxels:
        voxel = float((np.prod(extent) / config.sdf_max_voxels) ** (1.0 / 3.0)) * 1.05
    counts = (np.ceil(extent / voxel) + 1).astype(int)
    axes_xyz = [lo[i] + voxel * np.arange(counts[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes_xyz, indexing="ij"), axis=-1)
    tree = build_winding_tree(repaired.vertices, repaired.faces)
    distance, inside = grid_signed_distance(scene, tree, grid, nthreads=nthreads)
    if not inside.any():
        raise PlanningError(f"object {name!r}: no {voxel * 1000:.1f} mm voxel lies inside the mesh; the object "
                            "is thinner than the planner's distance grid (set a smaller sdf_voxel_m)")
    sdf = np.where(inside, -distance, distance)
    support = float(repaired.vertices[:, 2].min()) if config.support_plane else None
    return ObjectGeometry(name=name, mesh=repaired, repairs=repairs, vertex_normals=normals,
                          principal_axes=axes, centroid=centroid,
                          center_of_mass=np.asarray(tm.center_mass, dtype=np.float64), support_z_m=support,
                          min_width_m=min_width_m(repaired.vertices), sdf_origin=lo.astype(np.float64),
                          sdf_voxel_m=float(voxel), sdf_values=np.ascontiguousarray(sdf, dtype=np.float64),
                          nthreads=nthreads, source_faces=source_faces,
                          simplification_error_m=simplification_error, _scene=scene, _winding=tree)
