"""Execution in simulation: pybullet world, KUKA LWR 4+ arm with the Velvet Fingers gripper,
inverse kinematics, collision checking and motion planning, pick / pull-in / clutter clearing."""
