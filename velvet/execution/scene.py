"""The pick cell: the table, the KUKA arm with the Velvet Fingers and a wrist camera, database objects, a bin area.

:func:`build_cell` puts everything into one :class:`~velvet.execution.world.SimWorld`: the arm's base
stands on the table at its near edge (``CellConfig.base_xy_m``), so the objects in the middle of the
table are 0.4-0.7 m from the base, where top-down grasps are reachable (docs/results/bench_motion.json:
24/24 poses at 0.4-0.7 m, 0/24 at 0.3 and 0.8 m). The bin area lies beside the table: an object
released above it falls off the table's side and counts as placed.

:func:`seeded_table` draws non-overlapping resting poses (bounding circles in the table plane) for a
seeded cluttered table. :func:`camera_appearance` finds how the wrist camera renders a database object:
the synthetic generator's texture when the stored mesh is the generator's mesh (the objects of the tests
and of scripts/eval_execution.py), else the scan's recorded colour images projected onto the
full-resolution scan mesh (or the stored one), else vertex colours.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ..errors import ConfigError, VelvetError
from ..geometry import from_rotvec, make_transform
from ..mesh import Mesh
from .arm import ArmConfig, ArmController, LoadedArm, robot_urdf_text
from .camera import WristCamera, WristCameraConfig
from .config import GripperSimConfig, ObjectConfig, WorldConfig
from .gripper_sim import GripperJoints, SimulatedGripper
from .objects import SimObject, add_object
from .world import SimWorld

__all__ = ["CellConfig", "Cell", "TableObject", "build_cell", "seeded_table", "object_appearance",
           "camera_appearance", "full_resolution_mesh", "recorded_scan_views", "SceneError"]

log = logging.getLogger(__name__)

#: Draws of a random position per object before the table is drawn again from the first object on.
PLACEMENT_TRIES = 200
#: Tables drawn before one is declared too full (placing one object after another can corner itself).
PLACEMENT_RESTARTS = 20


class SceneError(VelvetError):
    """The requested table cannot be set up (objects do not fit, unknown objects)."""


@dataclass(frozen=True)
class CellConfig:
    """The pick cell's layout (world frame: z up, the table top at ``world.table_height_m``).

    Attributes:
        base_xy_m: the arm base on the table top, at the table's near edge (the table is 1.2 m long
            along x, centred at the origin): objects at x in [-0.15, 0.15] are then 0.4-0.7 m away.
        base_yaw_rad: the base's rotation about z (0: the arm's x axis along the table).
        region_x_m / region_y_m: where seeded objects are placed (their centres), metres.
        clearance_m: least gap between two objects' bounding circles on a seeded table (room for a
            finger between them: a finger is ~2 cm thick).
        bin_xy_m: the drop point beside the table (y beyond the table's 0.4 m half width), metres.
        bin_height_m: palm height above the table top when releasing over the bin area.
        world / gripper / objects: simulation settings.
        arm: the arm and its gripper mount.
        camera: the wrist camera.
    """

    base_xy_m: tuple[float, float] = (-0.55, 0.0)
    base_yaw_rad: float = 0.0
    region_x_m: tuple[float, float] = (-0.12, 0.12)
    region_y_m: tuple[float, float] = (-0.25, 0.25)
    clearance_m: float = 0.04
    bin_xy_m: tuple[float, float] = (-0.35, 0.55)
    bin_height_m: float = 0.30
    world: WorldConfig = field(default_factory=WorldConfig)
    gripper: GripperSimConfig = field(default_factory=GripperSimConfig)
    objects: ObjectConfig = field(default_factory=ObjectConfig)
    arm: ArmConfig = field(default_factory=ArmConfig)
    camera: WristCameraConfig = field(default_factory=WristCameraConfig)

    def __post_init__(self) -> None:
        if self.region_x_m[0] > self.region_x_m[1] or self.region_y_m[0] > self.region_y_m[1]:
            raise ConfigError("CellConfig: region_x_m / region_y_m must be (low, high)")
        if self.clearance_m < 0:
            raise ConfigError(f"CellConfig: clearance_m must be >= 0, got {self.clearance_m}")

    def T_world_base(self) -> np.ndarray:
        """(4, 4) the arm base (DH frame 0) on the table top."""
        return make_transform(from_rotvec(np.array([0.0, 0.0, self.base_yaw_rad]))[:3, :3],
                              [self.base_xy_m[0], self.base_xy_m[1], self.world.table_height_m])


@dataclass(frozen=True, eq=False)
class TableObject:
    """A database object to put on the table.

    Attributes:
        name: its database name.
        mesh: its stored mesh (object frame, z up, resting on its lowest point): simulated and collided with.
        texture: a velvet.render Texture of the faces of ``camera_mesh`` (or ``mesh``) for the wrist camera
            (None: vertex colours).
        camera_mesh: what the wrist camera renders, in the same object frame (None: ``mesh``): the
            full-resolution scan where the database has it (see :func:`camera_appearance`).
        appearance: where the camera's look comes from, for reports (see :func:`camera_appearance`).
    """

    name: str
    mesh: Mesh
    texture: object | None = None
    camera_mesh: Mesh | None = None
    appearance: str = "mesh vertex colours"


class Cell:
    """The built cell (see :func:`build_cell`); close it (or use it as a context manager).

    Attributes:
        world: the simulation.
        arm: the arm + gripper body.
        gripper: the simulated Velvet Fingers on the flange.
        controller: the arm's joint trajectory controller (registered with the world).
        objects: {name: SimObject} of the objects put on the table.
        config: the layout.
    """

    def __init__(self, world: SimWorld, arm: LoadedArm, gripper: SimulatedGripper, controller: ArmController,
                 config: CellConfig):
        self.world, self.arm, self.gripper, self.controller, self.config = world, arm, gripper, controller, config
        self.objects: dict[str, SimObject] = {}
        self._looks: dict[str, tuple[object, Mesh | None]] = {}

    def __enter__(self) -> "Cell":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.world.close()

    def add(self, table_object: TableObject, T_world_object: np.ndarray) -> SimObject:
        """Put ``table_object`` at ``T_world_object`` (4, 4)."""
        if table_object.name in self.objects:
            raise SceneError(f"object {table_object.name!r} is on the table already (each name once)")
        obj = add_object(self.world, table_object.mesh, name=table_object.name, T_world_object=T_world_object,
                         config=self.config.objects, visual=False)
        self.objects[table_object.name] = obj
        self._looks[table_object.name] = (table_object.texture, table_object.camera_mesh)
        return obj

    def camera(self, names: Sequence[str] | None = None) -> WristCamera:
        """A wrist camera rendering the objects ``names`` (default: all on the table)."""
        camera = WristCamera(self.world, self.gripper, config=self.config.camera)
        for name in (self.objects if names is None else names):
            texture, mesh = self._looks[name]
            camera.add_object(self.objects[name], texture=texture, mesh=mesh)
        return camera

    @property
    def table_id(self) -> int:
        return int(self.world.table_id)


def build_cell(config: CellConfig = CellConfig(), *, gui: bool = False) -> Cell:
    """The table, the arm at ``config.base_xy_m`` with its gripper fully open, nothing on the table yet."""
    import pybullet

    world = SimWorld(config.world, gui=gui)
    try:
        T_world_base = config.T_world_base()
        body = world.load_urdf_text(robot_urdf_text(config.arm), T_world_base=T_world_base, fixed_base=True,
                                    name="robot", flags=pybullet.URDF_USE_INERTIA_FROM_FILE)
        arm = LoadedArm.attach(world.client_id, body, config=config.arm, T_world_base=T_world_base)
        gripper = SimulatedGripper(world, body, model=config.arm.gripper, config=config.gripper,
                                   joints=GripperJoints.for_prefix())
        gripper.reset(config.arm.gripper.alpha_min_rad)
        controller = ArmController(arm, time_step_s=world.time_step_s)
        world.add_controller(controller)
    except Exception:
        world.close()
        raise
    return Cell(world, arm, gripper, controller, config)


def _footprint_radius(mesh: Mesh) -> tuple[float, np.ndarray]:
    """Radius of the mesh's bounding circle in the xy plane about its xy bounding-box centre, and that centre."""
    lo, hi = mesh.bounds()
    centre = 0.5 * (lo[:2] + hi[:2])
    return float(np.linalg.norm(mesh.vertices[:, :2] - centre, axis=1).max()), centre


def seeded_table(meshes: Sequence[tuple[str, Mesh]], *, rng: np.random.Generator, config: CellConfig = CellConfig()
                 ) -> list[np.ndarray]:
    """Resting poses T_world_object (4, 4) of ``meshes`` [(name, mesh)] standing upright as stored, at random
    positions in the placement region with random yaw, bounding circles at least ``config.clearance_m``
    apart. Raises SceneError when they do not fit."""
    for _ in range(PLACEMENT_RESTARTS):
        poses = _draw_table(meshes, rng, config)
        if poses is not None:
            return poses
    names = ", ".join(name for name, _ in meshes)
    raise SceneError(f"the objects {names} do not fit on the table in {PLACEMENT_RESTARTS} draws (region x "
                     f"{config.region_x_m} m, y {config.region_y_m} m, clearance {config.clearance_m} m): use "
                     "fewer objects")


def _draw_table(meshes, rng: np.random.Generator, config: CellConfig) -> list[np.ndarray] | None:
    placed: list[tuple[np.ndarray, float]] = []
    poses = []
    top = config.world.table_height_m
    for name, mesh in meshes:
        radius, centre_object = _footprint_radius(mesh)
        for _ in range(PLACEMENT_TRIES):
            xy = np.array([rng.uniform(*config.region_x_m), rng.uniform(*config.region_y_m)])
            if all(np.linalg.norm(xy - other) >= radius + other_radius + config.clearance_m
                   for other, other_radius in placed):
                break
        else:
            return None
        yaw = rng.uniform(-math.pi, math.pi)
        R = from_rotvec(np.array([0.0, 0.0, yaw]))[:3, :3]
        # the footprint centre goes to xy; the lowest point onto the table top
        translation = np.array([xy[0], xy[1], top - mesh.vertices[:, 2].min()])
        translation[:2] -= R[:2, :2] @ centre_object
        poses.append(make_transform(R, translation))
        placed.append((xy, radius))
    return poses


def object_appearance(name: str, mesh: Mesh, provenance: dict | None = None):
    """The texture the wrist camera renders a database object with: the synthetic generator's texture
    when the stored mesh is the generator's mesh of that name (``provenance["synth_model"]`` or the object's
    own name), else None (the mesh's vertex colours)."""
    from ..datasets.synth.objects import make_object, object_names

    candidate = (provenance or {}).get("synth_model", name)
    if candidate not in object_names():
        return None
    generated, texture = make_object(candidate)
    if generated.vertices.shape == mesh.vertices.shape and generated.faces.shape == mesh.faces.shape and \
            np.array_equal(generated.faces, mesh.faces) and np.allclose(generated.vertices, mesh.vertices, atol=1e-9):
        return texture
    return None


def full_resolution_mesh(db, name: str) -> Mesh | None:
    """The full-resolution mesh of ``name``'s latest scan (``velvet scan`` writes it beside its report and
    stores its path and SHA-256 in the scan's metrics), or None when the object was not scanned, the scan
    kept no separate full-resolution mesh, or the file is gone or changed (logged: the camera then renders
    the stored mesh)."""
    import hashlib
    from pathlib import Path

    scans = db.scans(name)
    info = ((scans[-1].metrics.get("mesh") or {}).get("full_resolution") or {}) if scans else {}
    if not info.get("path"):
        return None
    path = Path(info["path"])
    if not path.is_absolute() and not path.exists():
        path = Path(db.path).resolve().parent / path
    try:
        data = path.read_bytes()
    except OSError as error:
        log.warning("object %s: its full-resolution scan mesh %s cannot be read (%s); the wrist camera renders "
                    "the stored mesh", name, path, error)
        return None
    if info.get("sha256") and hashlib.sha256(data).hexdigest() != info["sha256"]:
        log.warning("object %s: %s is not the full-resolution mesh its scan wrote (SHA-256 differs); the wrist "
                    "camera renders the stored mesh", name, path)
        return None
    return Mesh.from_ply_bytes(data)


def recorded_scan_views(db, name: str) -> list | None:
    """[(color, depth_m, camera, T_object_camera)] of the views ``name``'s latest scan fused, read from the
    recording the scan came from (what ``velvet train`` trains on), or None when the object has no stored
    scan views or the recording cannot be opened (logged)."""
    from ..datasets.recorded import open_dataset

    views = db.scan_views(name)
    scans = db.scans(name)
    if not views or not scans:
        return None
    try:
        dataset = open_dataset(scans[-1].dataset)
        out = []
        for view in views:
            frame = dataset[view.frame_index]
            out.append((frame.color, frame.depth_m, frame.camera, np.asarray(view.T_object_camera)))
    except Exception as error:  # a moved or partial recording: the camera falls back to vertex colours
        log.warning("object %s: the recording of its scan (%s) cannot be read (%s); the wrist camera uses "
                    "vertex colours", name, scans[-1].dataset, error)
        return None
    return out


def camera_appearance(db, name: str, record=None) -> tuple[Mesh | None, object | None, str]:
    """(mesh for the wrist camera or None for the stored one, its texture or None for grey, what it is) of
    database object ``name``, as faithful to the object's own look as the database allows:

    1. the synthetic generator's texture when the stored mesh is the generator's mesh (:func:`object_appearance`);
    2. the object's mesh textured from the colour images its scan was fused from
       (:func:`recorded_scan_views`, :func:`velvet.execution.camera.scan_view_texture`: the very images
       ``velvet train`` trains on), on the full-resolution scan mesh where the database points to it
       (:func:`full_resolution_mesh`), else on the stored mesh; faces no view saw keep vertex colours;
    3. the full-resolution scan mesh's vertex colours, else the stored mesh's;
    4. grey.
    The simulation collides with the stored mesh in every case. Measured (scripts/eval_wrist_appearance.py,
    docs/results/eval_wrist_appearance.json, 6 seeded tables of a scanned ball and keg, models trained on
    the scan's views): ball / keg found on 6 / 6 tables with recorded views on either mesh and with the
    full-resolution vertex colours, on 4 / 6 with the stored mesh's vertex colours.
    """
    from .camera import scan_view_texture, vertex_color_texture

    record = db.get_object(name) if record is None else record
    texture = object_appearance(name, record.mesh, record.provenance)
    if texture is not None:
        return None, texture, "synthetic generator texture"
    full = full_resolution_mesh(db, name)
    if full is not None and not len(full.faces):
        full = None
    mesh = record.mesh if full is None else full
    which = "stored mesh" if full is None else "full-resolution scan mesh"
    views = recorded_scan_views(db, name)
    if views:
        texture, covered = scan_view_texture(mesh, views)
        return full, texture, (f"{which} ({len(mesh.faces)} faces) textured from {len(views)} recorded scan views "
                               f"({100 * covered:.0f} % of its faces, the rest vertex colours)")
    if mesh.vertex_colors is not None:
        return full, vertex_color_texture(mesh.vertices, mesh.faces, mesh.vertex_colors), \
            f"{which} ({len(mesh.faces)} faces, vertex colours)"
    if record.mesh.vertex_colors is not None:
        return None, vertex_color_texture(record.mesh.vertices, record.mesh.faces, record.mesh.vertex_colors), \
            f"stored mesh ({len(record.mesh.faces)} faces, vertex colours)"
    return None, None, "grey (the stored mesh has no colours)"
