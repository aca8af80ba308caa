"""Ranking of stored grasps for execution (the paper's composite score).

    score_i = E_i / max_j E_j  +  (1 - cos theta_i)

E_i is grasp i's energy (normalised by the largest energy among the object's grasps) and theta_i
the angle of the rotation between the wrist's current orientation and grasp i's target wrist
orientation. Ascending order: low energy and little wrist rotation first; execution takes the first
feasible one.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ranking_scores", "rank_grasps"]


def ranking_scores(energies: np.ndarray, R_world_target: np.ndarray, R_world_current: np.ndarray) -> np.ndarray:
    """(N,) composite scores.

    Args:
        energies: (N,) grasp energies (>= 0) of one object's grasps.
        R_world_target: (N, 3, 3) target wrist (gripper) orientations in the world frame (the
            rotations of T_world_object @ T_object_gripper), or (N, 4, 4) transforms.
        R_world_current: (3, 3) (or (4, 4)) current wrist orientation in the world frame.
    """
    energies = np.asarray(energies, dtype=np.float64).reshape(-1)
    targets = np.asarray(R_world_target, dtype=np.float64)[..., :3, :3].reshape(-1, 3, 3)
    current = np.asarray(R_world_current, dtype=np.float64)[:3, :3]
    if len(energies) != len(targets):
        raise ValueError(f"ranking_scores: {len(energies)} energies for {len(targets)} orientations")
    if len(energies) == 0:
        return np.zeros(0)
    largest = energies.max()
    normalised = energies / largest if largest > 0 else np.zeros_like(energies)
    # cos of the relative rotation's angle: (trace(R_current^T R_target) - 1) / 2.
    trace = np.einsum("ij,nij->n", current, targets)
    cos = np.clip((trace - 1.0) / 2.0, -1.0, 1.0)
    return normalised + (1.0 - cos)


def rank_grasps(energies: np.ndarray, R_world_target: np.ndarray, R_world_current: np.ndarray) -> np.ndarray:
    """(N,) indices of the grasps in execution order (ascending score; ties keep input order)."""
    return np.argsort(ranking_scores(energies, R_world_target, R_world_current), kind="stable")
