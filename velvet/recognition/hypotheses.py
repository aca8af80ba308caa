"""Matches -> pose hypotheses by graph matching: pairwise-consistent cliques of a patch and its neighbours.

Two matches (scene point s_i -> node m_i, s_j -> m_j) are consistent when the scene distance |s_i - s_j|
agrees with the model distance |m_i - m_j| within the noise, and (feature graph) the two nodes are
joined by an edge: they lie near each other on the surface and were seen together in a training view.
For each patch, the matches of the patch and its neighbouring patches form a group; a greedy maximum
clique of the group's consistency graph gives a rigid pose (weighted Kabsch), which then collects the
matches of the whole image that agree with it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import HypothesisConfig, MatchingConfig
from .library import ModelLibrary

__all__ = ["Matches", "Hypothesis", "match_features", "generate_hypotheses", "kabsch"]

#: Greedy clique searches started per group (from the best-connected matches): more seeds, better cliques.
_CLIQUE_SEEDS = 3
#: A group whose matches are mostly inliers of hypotheses already found is not searched again.
_EXPLAINED_FRACTION = 0.7
#: Two hypotheses of one object closer than this (m, rad) are the same; the one with more inliers stays.
_SAME_POSE_M = 0.02
_SAME_POSE_RAD = np.radians(15.0)


@dataclass(frozen=True, eq=False)
class Matches:
    """Accepted matches of one frame (ratio test passed, scene point with depth).

    Attributes:
        feature: (K,) index of the scene keypoint.
        obj: (K,) index of the object in the library; node: (K,) node of that object's graph.
        distance: (K,) descriptor distance.
        points_camera: (K, 3) scene points, camera frame, metres; sigma_m: (K,) their noise (m).
        patch: (K,) patch of the keypoint (-1 = none).
    """

    feature: np.ndarray
    obj: np.ndarray
    node: np.ndarray
    distance: np.ndarray
    points_camera: np.ndarray
    sigma_m: np.ndarray
    patch: np.ndarray

    def __len__(self) -> int:
        return len(self.feature)


@dataclass(frozen=True, eq=False)
class Hypothesis:
    """A pose of one object supported by matches.

    Attributes:
        obj: object index in the library.
        T_camera_object: (4, 4) metres.
        clique: (C,) match indices of the consistent clique.
        inliers: (I,) match indices agreeing with the pose.
    """

    obj: int
    T_camera_object: np.ndarray
    clique: np.ndarray
    inliers: np.ndarray


def match_features(descriptors: np.ndarray, library: ModelLibrary, *, config: MatchingConfig
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Nearest node of each scene descriptor that passes the ratio test against the nearest descriptor of
    another node. Returns (query, obj, node, distance) arrays of the accepted matches."""
    indices, dists = library.knn(descriptors, config.neighbours)
    if len(indices) == 0:
        empty = np.zeros(0, np.int64)
        return empty, empty, empty, np.zeros(0)
    valid = indices >= 0
    safe = np.where(valid, indices, 0)
    owner = library.descriptor_object[safe].astype(np.int64) * (1 << 32) + library.descriptor_node[safe]
    owner = np.where(valid, owner, -1)
    different = (owner != owner[:, :1]) & valid
    has_second = different.any(axis=1)
    second = np.where(has_second, dists[np.arange(len(dists)), np.argmax(different, axis=1)], np.inf)
    accept = valid[:, 0] & (dists[:, 0] < config.ratio * second)
    query = np.flatnonzero(accept)
    best = indices[query, 0]
    return (query, library.descriptor_object[best].astype(np.int64), library.descriptor_node[best].astype(np.int64),
            dists[query, 0])


def kabsch(model_points: np.ndarray, scene_points: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """(4, 4) T_scene_model minimising the weighted squared distances of corresponding (N, 3) points."""
    w = np.ones(len(model_points)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    cm = (w[:, None] * model_points).sum(0)
    cs = (w[:, None] * scene_points).sum(0)
    H = ((model_points - cm) * w[:, None]).T @ (scene_points - cs)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cs - R @ cm
    return T


def _greedy_clique(C: np.ndarray) -> np.ndarray:
    """A large clique of the symmetric boolean graph C (no self loops): from each of the best-connected seeds,
    repeatedly add the candidate with the most neighbours among the remaining candidates (O(n^2) per seed)."""
    degree = C.sum(axis=1)
    best = np.zeros(0, np.int64)
    for seed in np.argsort(-degree)[:_CLIQUE_SEEDS]:
        if degree[seed] + 1 <= len(best):
            break
        clique = [int(seed)]
        candidates = C[seed].copy()
        within = C[:, candidates].sum(axis=1)
        while candidates.any():
            idx = np.flatnonzero(candidates)
            pick = int(idx[np.argmax(within[idx])])
            clique.append(pick)
            removed = candidates & ~C[pick]
            removed[pick] = True
            candidates &= C[pick]
            candidates[pick] = False
            within -= C[:, removed].sum(axis=1)
        if len(clique) > len(best):
            best = np.array(clique, np.int64)
    return best


def _rings(adjacency: list, patch: int, rings: int) -> set:
    seen = {patch}
    frontier = {patch}
    for _ in range(rings):
        frontier = {n for p in frontier for n in adjacency[p]} - seen
        seen |= frontier
    return seen


def _same_pose(A: np.ndarray, B: np.ndarray) -> bool:
    if np.linalg.norm(A[:3, 3] - B[:3, 3]) > _SAME_POSE_M:
        return False
    cos = (np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2
    return np.arccos(np.clip(cos, -1, 1)) < _SAME_POSE_RAD


def generate_hypotheses(matches: Matches, library: ModelLibrary, adjacency: list, *, config: HypothesisConfig
                        ) -> tuple[list[Hypothesis], dict]:
    """Pose hypotheses of every object from its matches (see the module docstring); returns them (most
    inliers first, at most ``config.max_hypotheses``) and counts."""
    hypotheses: list[Hypothesis] = []
    groups_examined = 0
    for k, model in enumerate(library.objects):
        mine = np.flatnonzero(matches.obj == k)
        if len(mine) < config.min_clique:
            continue
        nodes = matches.node[mine]
        model_points = model.features.points_object[nodes]
        scene_points = matches.points_camera[mine]
        d_scene = np.linalg.norm(scene_points[:, None] - scene_points[None], axis=-1)
        d_model = np.linalg.norm(model_points[:, None] - model_points[None], axis=-1)
        sigma = matches.sigma_m[mine]
        tolerance = config.distance_tolerance_m + 3.0 * np.sqrt(sigma[:, None] ** 2 + sigma[None] ** 2)
        C = np.abs(d_scene - d_model) < tolerance
        C &= nodes[:, None] != nodes[None]
        if config.require_graph_edge and len(model.edge_keys):
            lo, hi = np.minimum(nodes[:, None], nodes[None]), np.maximum(nodes[:, None], nodes[None])
            keys = lo * model.features.n_nodes + hi
            pos = np.clip(np.searchsorted(model.edge_keys, keys), 0, len(model.edge_keys) - 1)
            C &= model.edge_keys[pos] == keys
        np.fill_diagonal(C, False)
        patches = matches.patch[mine]
        groups = {}
        for patch in np.unique(patches[patches >= 0]):
            ring = _rings(adjacency, int(patch), config.neighbour_rings)
            members = np.flatnonzero(np.isin(patches, list(ring)))
            if len(members) >= config.min_clique:
                groups[members.tobytes()] = members
        if not groups and len(mine) >= config.min_clique:
            groups[b"all"] = np.arange(len(mine))
        ordered = sorted(groups.values(), key=len, reverse=True)[: config.max_groups]
        found: list[Hypothesis] = []
        explained = np.zeros(len(mine), dtype=bool)
        for members in ordered:
            if explained[members].mean() > _EXPLAINED_FRACTION:
                continue  # a hypothesis found from an overlapping group already accounts for these matches
            groups_examined += 1
            sub = C[np.ix_(members, members)]
            clique = members[_greedy_clique(sub)]
            if len(clique) < config.min_clique:
                continue
            T = kabsch(model_points[clique], scene_points[clique])
            inliers = clique
            for _ in range(2):  # collect the image's matches agreeing with the pose, re-fit on them
                moved = model_points @ T[:3, :3].T + T[:3, 3]
                candidates = np.flatnonzero(np.linalg.norm(moved - scene_points, axis=1) < config.inlier_distance_m)
                if len(candidates) < len(clique):
                    break
                inliers = candidates
                T = kabsch(model_points[inliers], scene_points[inliers])
            duplicate = next((i for i, h in enumerate(found) if _same_pose(h.T_camera_object, T)), None)
            hypothesis = Hypothesis(k, T, mine[clique], mine[inliers])
            explained[inliers] = True
            if duplicate is None:
                found.append(hypothesis)
            elif len(inliers) > len(found[duplicate].inliers):
                found[duplicate] = hypothesis
        hypotheses.extend(found)
    hypotheses.sort(key=lambda h: len(h.inliers), reverse=True)
    return hypotheses[: config.max_hypotheses], {"groups": groups_examined}
