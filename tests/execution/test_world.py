"""SimWorld: its own pybullet client, a table, deterministic stepping, controllers before each step."""

from __future__ import annotations

import numpy as np
import pybullet
import pytest

from velvet.execution.config import WorldConfig
from velvet.execution.world import SimWorld

#: A body resting on the table sits within this of the table top (soft contact sink + collision margin).
REST_TOLERANCE_M = 0.002


def _drop_box(world: SimWorld, z: float) -> int:
    b = world.bullet
    shape = b.createCollisionShape(pybullet.GEOM_BOX, halfExtents=[0.03, 0.02, 0.01])
    return b.createMultiBody(0.2, shape, basePosition=[0.05, -0.02, z], baseOrientation=[0.1, 0.2, 0.0, 0.97])


def test_worlds_own_separate_clients_and_close_them():
    with SimWorld() as a, SimWorld() as b:
        assert a.client_id != b.client_id
        assert pybullet.isConnected(a.client_id) and pybullet.isConnected(b.client_id)
        _drop_box(a, 1.0)
        assert pybullet.getNumBodies(physicsClientId=a.client_id) == 2  # table + box
        assert pybullet.getNumBodies(physicsClientId=b.client_id) == 1  # table only
        client = a.client_id
    assert not pybullet.isConnected(client)


def test_a_dropped_box_comes_to_rest_on_the_table_top():
    config = WorldConfig(table_height_m=0.65)
    with SimWorld(config) as world:
        box = _drop_box(world, 0.8)
        world.step(world.steps_for(1.5))
        assert world.sim_time_s == pytest.approx(world.steps * config.time_step_s)
        lowest = world.bullet.getAABB(box)[0][2]
        assert abs(lowest - 0.65) < REST_TOLERANCE_M
        assert world.table_top_z_m == 0.65


def test_stepping_is_deterministic():
    poses = []
    for _ in range(2):
        with SimWorld() as world:
            box = _drop_box(world, 0.75)
            world.bullet.resetBaseVelocity(box, [0.3, 0.0, 0.0], [0.0, 2.0, 1.0])
            world.step(300)
            poses.append(world.body_pose(box))
    np.testing.assert_array_equal(poses[0], poses[1])


def test_controllers_run_before_every_step():
    class Counter:
        def __init__(self, world):
            self.world, self.seen = world, []

        def before_step(self):
            self.seen.append(self.world.steps)

    with SimWorld(table=False) as world:
        counter = Counter(world)
        world.add_controller(counter)
        world.step(5)
        world.remove_controller(counter)
        world.step(2)
    assert counter.seen == [0, 1, 2, 3, 4]
    assert world.table_id is None
