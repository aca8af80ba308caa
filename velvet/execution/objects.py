"""Simulated rigid objects from triangle meshes (database models): mass, inertia, convex collision shapes.

- Mass = enclosed volume x ``ObjectConfig.density_kgpm3``; centre of mass and inertia tensor from the
  mesh as a uniform solid (trimesh's mass properties of the closed mesh). pybullet gets the centre
  of mass and the principal axes as the base's inertial frame and the principal moments with
  ``changeDynamics(localInertiaDiagonal=...)`` (it would otherwise estimate them from a bounding box).
- Collision: a mesh that is (nearly) convex is its convex hull; any other is decomposed into convex
  parts by coacd (``import coacd``; pybullet's vhacd is not used, coacd's parts follow concavities
  more closely and it runs in-process on arrays). Decompositions are cached by a hash of the mesh
  and the settings: in memory per process and, with ``ObjectConfig.cache_dir``, in .npz files.
- A mesh that cannot be simulated (empty, not watertight, zero or negative volume) raises
  :class:`ObjectModelError` naming the object.

Pose convention: :meth:`SimObject.pose` is T_world_object of the mesh's own frame (the object frame,
as stored in the database), not pybullet's base inertial frame.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..fileio import atomic_write_bytes
from ..geometry import invert, make_transform, to_quat_xyzw
from ..mesh import Mesh
from .config import ObjectConfig
from .world import SimulationError, SimWorld, body_pose

__all__ = ["ObjectModelError", "MassProperties", "SimObject", "mass_properties", "convex_parts", "add_object"]

log = logging.getLogger(__name__)

#: Smallest enclosed volume simulated, m^3 (1 cm^3: anything smaller is a degenerate or unit-wrong mesh).
MIN_VOLUME_M3 = 1e-6
#: Version of the cached decomposition files (bump when their content changes).
_DECOMPOSITION_FORMAT = 2

#: Per-process caches (pure functions of the mesh and the settings): convex parts by decomposition
#: key, (volume, centre of mass, inertia at unit density) by geometry key.
_memory_cache: dict[str, list[np.ndarray]] = {}
_unit_mass_cache: dict[str, tuple[float, np.ndarray, np.ndarray]] = {}


class ObjectModelError(SimulationError):
    """An object's mesh cannot be simulated (empty, open, inside out, degenerate, or not decomposable)."""


@dataclass(frozen=True)
class MassProperties:
    """Rigid-body properties of a mesh as a uniform solid.

    Attributes:
        mass_kg: mass.
        volume_m3: enclosed volume.
        T_object_inertial: (4, 4) the inertial frame (origin: centre of mass, axes: principal axes)
            in the object frame.
        principal_inertia_kgm2: (3,) principal moments about the inertial frame's axes.
    """

    mass_kg: float
    volume_m3: float
    T_object_inertial: np.ndarray
    principal_inertia_kgm2: np.ndarray


def _check_mesh(mesh: Mesh, name: str):
    if mesh.is_empty or len(mesh.vertices) < 4:
        raise ObjectModelError(f"object {name!r}: its mesh is empty ({len(mesh.faces)} faces); "
                               "re-scan or re-import the object")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ObjectModelError(f"object {name!r}: its mesh has non-finite vertices; re-import the object")
    tm = mesh.to_trimesh()
    if not tm.is_watertight:
        raise ObjectModelError(f"object {name!r}: its mesh ({len(mesh.faces)} faces) is not watertight, so it "
                               "encloses no volume to give it mass and collision parts; repair it (velvet scan "
                               "stores closed meshes) or re-import a closed mesh")
    volume = mesh.volume()
    if not volume > MIN_VOLUME_M3:
        what = "inside out (negative volume)" if volume < -MIN_VOLUME_M3 else "degenerate (no volume)"
        raise ObjectModelError(f"object {name!r}: its mesh is {what}: enclosed volume {volume:.3g} m^3 "
                               f"(at least {MIN_VOLUME_M3:g} m^3 needed; are the units metres and the faces "
                               "wound counter-clockwise from outside?)")
    return tm, volume


def _geometry_key(mesh: Mesh) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, dtype="<f8").tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype="<i8").tobytes())
    return h.hexdigest()


def mass_properties(mesh: Mesh, *, density_kgpm3: float, name: str = "object") -> MassProperties:
    """Mass, centre of mass and principal inertia of ``mesh`` as a uniform solid of ``density_kgpm3``."""
    key = _geometry_key(mesh)
    if key not in _unit_mass_cache:
        tm, volume = _check_mesh(mesh, name)
        tm.density = 1.0
        _unit_mass_cache[key] = (float(volume), np.asarray(tm.center_mass, dtype=np.float64),
                                 np.asarray(tm.moment_inertia, dtype=np.float64))  # about the centre of mass
    volume, com, unit_inertia = _unit_mass_cache[key]
    inertia = density_kgpm3 * unit_inertia
    moments, axes = np.linalg.eigh(0.5 * (inertia + inertia.T))
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1.0
    return MassProperties(density_kgpm3 * volume, volume, make_transform(axes, com), np.maximum(moments, 1e-12))


def _decomposition_key(mesh: Mesh, config: ObjectConfig) -> str:
    h = hashlib.sha256(_geometry_key(mesh).encode())
    h.update(repr((_DECOMPOSITION_FORMAT, config.convex_tolerance, config.coacd_threshold, config.coacd_max_hulls,
                   config.coacd_seed, config.max_hull_vertices)).encode())
    return h.hexdigest()


def convex_parts(mesh: Mesh, *, config: ObjectConfig = ObjectConfig(), name: str = "object") -> list[np.ndarray]:
    """Convex parts of ``mesh`` as a list of (K_i, 3) vertex arrays (object frame, metres), cached.

    The convex hull itself if the mesh's volume is within ``config.convex_tolerance`` of the hull's,
    else coacd's decomposition.
    """
    key = _decomposition_key(mesh, config)
    if key in _memory_cache:
        return _memory_cache[key]
    cache_file = None if config.cache_dir is None else Path(config.cache_dir) / f"convex_{key[:32]}.npz"
    if cache_file is not None and cache_file.exists():
        with np.load(cache_file) as data:
            parts = [data[f"part_{i}"] for i in range(int(data["count"]))]
        _memory_cache[key] = parts
        return parts
    tm, volume = _check_mesh(mesh, name)
    hull = tm.convex_hull
    if hull.volume > 0 and volume >= (1.0 - config.convex_tolerance) * hull.volume:
        parts = [np.asarray(hull.vertices, dtype=np.float64)]
    else:
        parts = _coacd_parts(mesh, config, name)
    parts = [_reduce_hull(p, config.max_hull_vertices) for p in parts]
    _memory_cache[key] = parts
    if cache_file is not None:
        import io

        buffer = io.BytesIO()
        np.savez(buffer, count=len(parts), **{f"part_{i}": p for i, p in enumerate(parts)})
        cache_file.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(cache_file, buffer.getvalue())
    return parts


def _reduce_hull(points: np.ndarray, max_vertices: int) -> np.ndarray:
    """At most ``max_vertices`` of a convex part's vertices, spread by farthest-point sampling from the
    lowest one (their hull lies inside the part, off by about the sampling spacing's sagitta)."""
    if len(points) <= max_vertices:
        return points
    # Seed with the lowest point: the part keeps touching the support plane the mesh stands on.
    chosen = [int(np.argmin(points[:, 2]))]
    distance = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(max_vertices - 1):
        nxt = int(np.argmax(distance))
        chosen.append(nxt)
        distance = np.minimum(distance, np.linalg.norm(points - points[nxt], axis=1))
    return points[np.sort(chosen)]


def _coacd_parts(mesh: Mesh, config: ObjectConfig, name: str) -> list[np.ndarray]:
    try:
        import coacd
    except ImportError as exc:
        raise ObjectModelError(f"object {name!r} is not convex and needs a convex decomposition: "
                               "pip install coacd") from exc
    coacd.set_log_level("error")
    try:
        result = coacd.run_coacd(coacd.Mesh(mesh.vertices, mesh.faces), threshold=config.coacd_threshold,
                                 max_convex_hull=config.coacd_max_hulls, seed=config.coacd_seed,
                                 max_ch_vertex=config.max_hull_vertices)
    except Exception as exc:  # coacd raises plain exceptions on meshes it cannot handle
        raise ObjectModelError(f"object {name!r}: coacd could not decompose its mesh ({exc}); "
                               "repair or simplify the mesh") from exc
    parts = [np.asarray(vertices, dtype=np.float64) for vertices, _faces in result if len(vertices) >= 4]
    if not parts:
        raise ObjectModelError(f"object {name!r}: coacd returned no convex part for its mesh; repair the mesh")
    log.info("object %s: %d convex parts (coacd)", name, len(parts))
    return parts


def _hull_triangles(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from scipy.spatial import ConvexHull

    hull = ConvexHull(points)
    used = np.unique(hull.simplices)
    remap = np.full(len(points), -1)
    remap[used] = np.arange(len(used))
    return points[used], remap[hull.simplices]


@dataclass(frozen=True)
class SimObject:
    """An object in a :class:`SimWorld`.

    Attributes:
        name: the object's name (database name).
        body_id: pybullet body id.
        mass: its mass properties.
        mesh: its mesh (object frame).
        part_count: number of convex collision parts.
    """

    name: str
    body_id: int
    mass: MassProperties
    mesh: Mesh
    part_count: int
    _bullet: object
    _logged_meshes: set = field(default_factory=set, repr=False, compare=False)

    def pose(self) -> np.ndarray:
        """(4, 4) T_world_object (the mesh frame)."""
        return body_pose(self._bullet, self.body_id) @ invert(self.mass.T_object_inertial)

    def set_pose(self, T_world_object: np.ndarray) -> None:
        """Teleport the object (zero velocity) to ``T_world_object``."""
        T = np.asarray(T_world_object, dtype=np.float64) @ self.mass.T_object_inertial
        self._bullet.resetBasePositionAndOrientation(self.body_id, T[:3, 3].tolist(), to_quat_xyzw(T).tolist())
        self._bullet.resetBaseVelocity(self.body_id, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])

    def log(self, recorder, *, path: str | None = None) -> None:
        """Log the object's pose (and its mesh, static, the first time) at ``sim/objects/<name>``."""
        if not recorder.enabled:
            return
        path = f"sim/objects/{self.name}" if path is None else path
        if (id(recorder), path) not in self._logged_meshes:  # the mesh once per recorder, static
            recorder.mesh(f"{path}/mesh", self.mesh.vertices, self.mesh.faces, vertex_colors=self.mesh.vertex_colors,
                          static=True)
            self._logged_meshes.add((id(recorder), path))
        recorder.transform(path, self.pose())

    def velocity(self) -> tuple[np.ndarray, np.ndarray]:
        """((3,) linear m/s of the centre of mass, (3,) angular rad/s), world frame."""
        linear, angular = self._bullet.getBaseVelocity(self.body_id)
        return np.array(linear), np.array(angular)


def resting_pose(mesh: Mesh, world: SimWorld, *, xy_m: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """T_world_object of ``mesh`` standing on the table as stored (object z up, lowest point on the top)."""
    return make_transform(np.eye(3), np.array([xy_m[0], xy_m[1], world.table_top_z_m - mesh.vertices[:, 2].min()]))


def add_object(world: SimWorld, mesh: Mesh, *, name: str = "object", T_world_object: np.ndarray | None = None,
               config: ObjectConfig = ObjectConfig(), visual: bool = False) -> SimObject:
    """Add ``mesh`` as a dynamic rigid body at ``T_world_object`` (default: resting on the table centre)."""
    b = world.bullet
    properties = mass_properties(mesh, density_kgpm3=config.density_kgpm3, name=name)
    parts = convex_parts(mesh, config=config, name=name)
    files = []
    for i, vertices in enumerate(parts):
        # pybullet's OBJ reader keeps only the vertices faces use: write the hull's triangles
        hull_vertices, hull_faces = _hull_triangles(vertices)
        lines = [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in hull_vertices]
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in hull_faces]
        files.append(str(world.write_temp_file(f"{name}_{_decomposition_key(mesh, config)[:12]}_{i}.obj",
                                               "\n".join(lines) + "\n")))
    import pybullet

    shape = b.createCollisionShapeArray(shapeTypes=[pybullet.GEOM_MESH] * len(files), fileNames=files)
    if shape < 0:
        raise ObjectModelError(f"object {name!r}: pybullet refused its {len(files)} convex parts")
    visual_shape = -1
    if visual:
        visual_shape = b.createVisualShape(pybullet.GEOM_MESH, vertices=mesh.vertices.tolist(),
                                           indices=mesh.faces.reshape(-1).tolist(), rgbaColor=[0.8, 0.5, 0.2, 1])
    T_inertial = properties.T_object_inertial
    body = b.createMultiBody(baseMass=properties.mass_kg, baseCollisionShapeIndex=shape,
                             baseVisualShapeIndex=visual_shape,
                             baseInertialFramePosition=T_inertial[:3, 3].tolist(),
                             baseInertialFrameOrientation=to_quat_xyzw(T_inertial).tolist())
    contact = world.contact
    b.changeDynamics(body, -1, localInertiaDiagonal=properties.principal_inertia_kgm2.tolist(),
                     collisionMargin=config.collision_margin_m,
                     lateralFriction=contact.object_friction, rollingFriction=contact.rolling_friction,
                     spinningFriction=contact.spinning_friction, restitution=contact.restitution,
                     contactStiffness=contact.contact_stiffness_npm, contactDamping=contact.contact_damping_nspm,
                     frictionAnchor=int(contact.friction_anchor))
    obj = SimObject(name, body, properties, mesh, len(parts), b)
    obj.set_pose(resting_pose(mesh, world) if T_world_object is None else T_world_object)
    return obj
