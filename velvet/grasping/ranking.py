"""Ranking of stored grasps for execution (the paper's composite score).

    score_i = E_i / max_j E_j  +  (1 - cos theta_i)

E_i is grasp i's energy (normalised by the largest energy among the object's grasps) and theta_i
the angle of the rotation between the wrist's current orientation and grasp i's target wrist
orientation. Ascending order: low energy and little wrist rotation first; execution takes the first
feasible one.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ranking_scores", "rank_grasps", "execution_order"]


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


def execution_order(scores: np.ndarray, verified: np.ndarray, *, verified_grasps: str = "prefer") -> np.ndarray:
    """Indices of the grasps in execution order, with the simulated outcomes stored with them.

    Args:
        scores: (N,) :func:`ranking_scores`.
        verified: (N,) outcome of the simulated closing-and-lift test (``velvet plan --verify``): 1 held,
            -1 failed, 0 never tested.
        verified_grasps: ``"prefer"``: held, then untested, then failed, each group by ascending score
            (all untested: :func:`rank_grasps`' order); ``"only"``: the held ones by score;
            ``"ignore"``: by score alone.
    """
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    verified = np.asarray(verified).reshape(-1)
    if len(verified) != len(scores):
        raise ValueError(f"execution_order: {len(verified)} verification outcomes for {len(scores)} scores")
    if verified_grasps == "ignore":
        return np.argsort(scores, kind="stable")
    if verified_grasps not in ("prefer", "only"):
        raise ValueError(f"verified_grasps: {verified_grasps!r} is not prefer, only or ignore")
    order = np.lexsort((scores, -np.sign(verified)))  # the last key is the primary one; lexsort is stable
    return order[verified[order] > 0] if verified_grasps == "only" else order
