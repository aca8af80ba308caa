"""SimWorld: one pybullet physics client with a table, stepped deterministically.

The world owns its own client (``pybullet_utils.bullet_client.BulletClient``, DIRECT by default, GUI
on request): every pybullet call goes through ``world.bullet`` (a client-bound proxy of the pybullet
module), never the module-level default client. Controllers (the simulated gripper, an arm's
controllers) register with :meth:`SimWorld.add_controller` and are called before every physics
step, so ``world.step()`` is the only way time advances; ``sim_time_s`` counts it.

World frame: z up, gravity along -z, the table top at ``WorldConfig.table_height_m`` with its
centre above the origin. Two worlds built and stepped with the same calls give bit-identical
states (pybullet is deterministic in one process; nothing here is random).
"""

from __future__ import annotations

import logging
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from ..errors import VelvetError
from ..geometry import from_quat_xyzw, to_quat_xyzw
from .config import ContactConfig, WorldConfig

__all__ = ["SimWorld", "Controller", "SimLogger", "SimulationError", "body_pose", "link_pose", "joint_indices",
           "link_indices"]

log = logging.getLogger(__name__)


class SimulationError(VelvetError):
    """The simulation cannot be set up or run for this input (a body, a mesh, a pose)."""


class Controller(Protocol):
    """Something that acts on the world before each physics step (motors, springs, belt resets)."""

    def before_step(self) -> None: ...


def _require_pybullet():
    try:
        import pybullet
        from pybullet_utils import bullet_client
    except ImportError as exc:  # pragma: no cover - pybullet is a dependency of velvet
        raise SimulationError("pybullet is not installed: pip install pybullet") from exc
    return pybullet, bullet_client


@dataclass(frozen=True)
class _Handle:
    index: int


class SimWorld:
    """A pybullet world of its own (a context manager; :meth:`close` disconnects).

    Attributes:
        config: the world settings.
        contact: contact parameters (objects and the gripper read them from here).
        bullet: the client-bound pybullet proxy; call ``world.bullet.<function>(...)``.
        client_id: the raw physics client id (for code that calls ``pybullet`` functions with
            ``physicsClientId=``).
        table_id: body id of the table (None without a table).
    """

    def __init__(self, config: WorldConfig = WorldConfig(), *, contact: ContactConfig = ContactConfig(),
                 gui: bool = False, table: bool = True) -> None:
        pybullet, bullet_client = _require_pybullet()
        self.config = config
        self.contact = contact
        self._p = pybullet
        self.bullet = bullet_client.BulletClient(connection_mode=pybullet.GUI if gui else pybullet.DIRECT)
        self.client_id: int = self.bullet._client
        self._closed = False
        self._steps = 0
        self._controllers: list[Controller] = []
        self._tmp = tempfile.TemporaryDirectory(prefix="velvet_sim_")
        b = self.bullet
        b.resetSimulation()
        b.setPhysicsEngineParameter(fixedTimeStep=config.time_step_s, numSolverIterations=config.solver_iterations,
                                    deterministicOverlappingPairs=1)
        b.setGravity(0.0, 0.0, -config.gravity_mps2)
        self.table_id: int | None = self._add_table() if table else None

    # -- lifetime ----------------------------------------------------------------------------------
    def __enter__(self) -> "SimWorld":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.bullet.disconnect()
        except Exception:  # already gone (e.g. the GUI window was closed)
            log.debug("pybullet client %s was already disconnected", self.client_id)
        self._tmp.cleanup()

    def __del__(self) -> None:  # a forgotten world must not leak its client
        try:
            self.close()
        except Exception:
            pass

    # -- time --------------------------------------------------------------------------------------
    @property
    def time_step_s(self) -> float:
        return self.config.time_step_s

    @property
    def sim_time_s(self) -> float:
        """Simulated time since the world was created, seconds (steps x time step)."""
        return self._steps * self.config.time_step_s

    @property
    def steps(self) -> int:
        return self._steps

    def steps_for(self, duration_s: float) -> int:
        """Number of steps covering ``duration_s`` (at least 1 for a positive duration)."""
        return max(int(round(duration_s / self.config.time_step_s)), 1 if duration_s > 0 else 0)

    def add_controller(self, controller: Controller) -> None:
        """Call ``controller.before_step()`` before every physics step from now on."""
        self._controllers.append(controller)

    def remove_controller(self, controller: Controller) -> None:
        self._controllers.remove(controller)

    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps, running the controllers before each."""
        for _ in range(n):
            for controller in self._controllers:
                controller.before_step()
            self.bullet.stepSimulation()
            self._steps += 1

    # -- bodies ------------------------------------------------------------------------------------
    def _add_table(self) -> int:
        b, c = self.bullet, self.config
        half = [0.5 * v for v in c.table_size_m]
        shape = b.createCollisionShape(self._p.GEOM_BOX, halfExtents=half)
        visual = b.createVisualShape(self._p.GEOM_BOX, halfExtents=half, rgbaColor=[0.55, 0.45, 0.35, 1.0])
        body = b.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=shape, baseVisualShapeIndex=visual,
                                 basePosition=[0.0, 0.0, c.table_height_m - half[2]])
        b.changeDynamics(body, -1, lateralFriction=c.table_friction, restitution=self.contact.restitution,
                         rollingFriction=self.contact.rolling_friction,
                         spinningFriction=self.contact.spinning_friction,
                         frictionAnchor=int(self.contact.friction_anchor))
        return body

    @property
    def table_top_z_m(self) -> float:
        return self.config.table_height_m

    def write_temp_file(self, name: str, text: str) -> Path:
        """Write ``text`` to a file in the world's temporary folder (URDFs must be files for pybullet)."""
        path = Path(self._tmp.name) / name
        path.write_text(text)
        return path

    def load_urdf_text(self, text: str, *, T_world_base: np.ndarray | None = None, fixed_base: bool = False,
                       name: str = "robot", flags: int = 0) -> int:
        """Load a URDF given as text at ``T_world_base`` (4, 4) (the URDF base link's frame); body id."""
        path = self.write_temp_file(f"{name}_{self._steps}_{len(text)}.urdf", text)
        T = np.eye(4) if T_world_base is None else np.asarray(T_world_base, dtype=np.float64)
        body = self.bullet.loadURDF(str(path), basePosition=T[:3, 3].tolist(),
                                    baseOrientation=to_quat_xyzw(T).tolist(), useFixedBase=fixed_base, flags=flags)
        if body < 0:
            raise SimulationError(f"pybullet could not load the URDF {name!r} (written to {path})")
        return body

    def body_pose(self, body: int) -> np.ndarray:
        """(4, 4) T_world_body of a body's base *inertial* frame (pybullet's base pose)."""
        return body_pose(self.bullet, body)

    def link_pose(self, body: int, link: int) -> np.ndarray:
        """(4, 4) T_world_link of a link's URDF frame (-1: the base inertial frame)."""
        return link_pose(self.bullet, body, link)

    def closest_distance(self, body_a: int, body_b: int, *, max_distance_m: float = 0.05,
                         link_a: int | None = None) -> float:
        """Smallest signed distance (m) between two bodies (negative: penetration), or
        ``max_distance_m`` if they are farther apart than that."""
        kwargs = {} if link_a is None else {"linkIndexA": link_a}
        points = self.bullet.getClosestPoints(body_a, body_b, max_distance_m, **kwargs)
        return min((pt[8] for pt in points), default=max_distance_m)


class SimLogger:
    """A controller that logs tracked things to a :class:`velvet.viz.Recorder` on the ``sim_time``
    timeline every ``every_s`` of simulated time. Anything with a ``log(recorder)`` method can be
    tracked (SimulatedGripper, SimObject, the arm's RobotLogger)."""

    def __init__(self, world: SimWorld, recorder, *, every_s: float = 0.05) -> None:
        self.world = world
        self.recorder = recorder
        self.every = world.steps_for(every_s)
        self._tracked: list = []
        if recorder.enabled:
            world.add_controller(self)

    def track(self, thing) -> None:
        """Log ``thing.log(recorder)`` from now on (at once too)."""
        self._tracked.append(thing)
        if self.recorder.enabled:
            self.recorder.set_sim_time(self.world.sim_time_s)
            thing.log(self.recorder)

    def before_step(self) -> None:
        if self.world.steps % self.every == 0:
            self.recorder.set_sim_time(self.world.sim_time_s)
            for thing in self._tracked:
                thing.log(self.recorder)


def body_pose(bullet, body: int) -> np.ndarray:
    position, quat = bullet.getBasePositionAndOrientation(body)
    return from_quat_xyzw(np.array(quat), np.array(position))


def link_pose(bullet, body: int, link: int) -> np.ndarray:
    if link < 0:
        return body_pose(bullet, body)
    state = bullet.getLinkState(body, link, computeForwardKinematics=True)
    return from_quat_xyzw(np.array(state[5]), np.array(state[4]))


def joint_indices(bullet, body: int) -> dict[str, int]:
    """``{joint name: joint index}`` of a body."""
    return {bullet.getJointInfo(body, j)[1].decode(): j for j in range(bullet.getNumJoints(body))}


def link_indices(bullet, body: int) -> dict[str, int]:
    """``{link name: link index}`` of a body (the base link is not listed; it is -1)."""
    return {bullet.getJointInfo(body, j)[12].decode(): j for j in range(bullet.getNumJoints(body))}
