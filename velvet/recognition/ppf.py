"""Point-pair-feature (PPF) voting: pose hypotheses of untextured models from shape alone (after Drost, Ulrich,
Navab and Ilic, "Model globally, match locally", CVPR 2010).

Model (built once): the mesh surface sampled densely and thinned to one oriented point per voxel of
``distance_step_m``; for every ordered pair (m_r, m_i) its feature F = (|d|, angle(n_r, d), angle(n_i, d),
angle(n_r, n_i)), d = m_i - m_r, quantised to one integer key; a table key -> the pairs with that key, each with
its reference point index and the angle alpha_m that turns m_i about the x axis into the half plane {y > 0, z = 0}
once m_r is moved to the origin and n_r turned onto x.

Scene (per frame): the segmentation's grid points on patches, with the large planes (table, floor, walls: any
plane larger than ``plane_min_area_m2``, more than any model face) removed, cut into Euclidean clusters, thinned
to the same voxel, with normals from a local plane fit facing the camera. Every ``reference_stride``-th point is a
reference point s_r; it pairs with the points of its cluster within the model's diameter; each pair's key finds the
model pairs with the same feature, and each such pair votes for (m_r, alpha = alpha_m - alpha_s) in an accumulator
of (model points x alpha bins). The accumulator's peaks are poses T = T_s^-1 R_x(alpha) T_m; the poses of all
reference points are clustered (centre and rotation close) and a cluster's score is the sum of its votes.

The hypotheses (best clusters per model) then go through the pipeline's ICP and back-projection verification and
its non-maximum suppression, like feature hypotheses. Depth agreement alone accepts a shape on part of a larger
surface (a box on a bottle's front), so PPF detections are also checked here and scored by: :func:`boundary_support`
(the silhouette's border is a border in the depth), :func:`normal_agreement` (the measured normals are the model's)
and :func:`support_gap` (the object stands on one of the removed planes).
"""

from __future__ import annotations

import itertools
import logging
import time
from dataclasses import dataclass

import numba
import numpy as np

from .config import PPFConfig
from .library import ObjectModel, _sample_surface
from .segmentation import Segmentation

log = logging.getLogger(__name__)

__all__ = ["PPFModel", "PPFHypothesis", "PPFScene", "ScenePairs", "ppf_model", "ppf_scene", "scene_pairs",
           "ppf_hypotheses", "vote_poses",
           "cluster_poses", "boundary_support", "normal_agreement", "support_gap"]


@dataclass(frozen=True, eq=False)
class PPFModel:
    """The point-pair hash table of one model (object frame, metres).

    Attributes:
        points, normals: (M, 3) thinned oriented surface points (outward unit normals).
        centre: (3,) bounding-box centre (pose clustering compares centres: the frame origin may lie off the object).
        diameter_m: largest distance between two points (pairs longer than this do not exist on the model).
        offsets: (K + 1,) int64 the pairs of key k are ``pair_ref[offsets[k]:offsets[k + 1]]`` (a dense table:
            K = distance bins x angle bins^3, about 10^5 entries).
        pair_ref: (P,) int32 reference point of each pair, sorted by key; pair_alpha: (P,) float32 its alpha_m.
        R_ref: (M, 3, 3) the rotation of each point's local frame (its normal onto x).
    """

    points: np.ndarray
    normals: np.ndarray
    centre: np.ndarray
    diameter_m: float
    offsets: np.ndarray
    pair_ref: np.ndarray
    pair_alpha: np.ndarray
    R_ref: np.ndarray

    @property
    def n_pairs(self) -> int:
        return len(self.pair_ref)


@dataclass(frozen=True, eq=False)
class PPFHypothesis:
    """A pose of one object from PPF voting.

    Attributes:
        obj: object index in the library; T_camera_object: (4, 4) metres.
        votes: summed votes of the pose cluster; members: poses (reference points' peaks) in the cluster.
        model_points, scene_points: (I, 3) model points (object frame) and their nearest scene points (camera
            frame) agreeing with the pose (the pipeline's "feature inliers" of a shape hypothesis).
    """

    obj: int
    T_camera_object: np.ndarray
    votes: float
    members: int
    model_points: np.ndarray
    scene_points: np.ndarray

    @property
    def clique_size(self) -> int:  # the pipeline's proposals carry a clique size; for PPF: the cluster's members
        return self.members


@dataclass(frozen=True, eq=False)
class PPFScene:
    """The restricted scene of one frame (camera frame).

    Attributes:
        points, normals: (S, 3) thinned oriented points off the large planes.
        cluster: (S,) int32 Euclidean cluster of each point.
        planes: (normal, offset) of the removed planes (n . x + offset = 0, camera on the positive side).
    """

    points: np.ndarray
    normals: np.ndarray
    cluster: np.ndarray
    planes: list


# ----------------------------------------------------------------------------------------------------------- kernels
@numba.njit(cache=True)
def _frame_rotation(n):
    """Rotation turning unit vector n onto +x (Rodrigues about n x e_x)."""
    R = np.eye(3)
    c = n[0]
    ax = np.array([0.0, n[2], -n[1]])  # n x e_x
    s = np.sqrt(ax[1] * ax[1] + ax[2] * ax[2])
    if s < 1e-9:
        if c < 0:  # n = -x: half a turn about z
            R[0, 0] = -1.0
            R[1, 1] = -1.0
        return R
    k = ax / s
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


@numba.njit(cache=True)
def _angle(a, b):
    na = np.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
    nb = np.sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2])
    c = (a[0] * b[0] + a[1] * b[1] + a[2] * b[2]) / max(na * nb, 1e-12)
    return np.arccos(min(1.0, max(-1.0, c)))


@numba.njit(cache=True)
def _alpha(R, p, q):
    """Angle about x that brings R (q - p) into the half plane y > 0, z = 0."""
    d = q - p
    y = R[1, 0] * d[0] + R[1, 1] * d[1] + R[1, 2] * d[2]
    z = R[2, 0] * d[0] + R[2, 1] * d[1] + R[2, 2] * d[2]
    return np.arctan2(-z, y)


@numba.njit(cache=True)
def _features(p1, n1, p2, n2, distance_step, angle_step):
    """The PPF of a pair as real-valued bin coordinates (distance, three angles)."""
    d = p2 - p1
    dist = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    return dist / distance_step, _angle(n1, d) / angle_step, _angle(n2, d) / angle_step, _angle(n1, n2) / angle_step


@numba.njit(cache=True)
def _model_pairs(points, normals, R_ref, distance_step, angle_step, n_angle, n_dist):
    m = len(points)
    keys = np.empty(m * (m - 1), np.int64)
    refs = np.empty(m * (m - 1), np.int32)
    alphas = np.empty(m * (m - 1), np.float32)
    k = 0
    for r in range(m):
        for i in range(m):
            if i == r:
                continue
            f0, f1, f2, f3 = _features(points[r], normals[r], points[i], normals[i], distance_step, angle_step)
            b0 = min(int(f0), n_dist - 1)
            b1 = min(int(f1), n_angle - 1)
            b2 = min(int(f2), n_angle - 1)
            b3 = min(int(f3), n_angle - 1)
            keys[k] = ((b0 * n_angle + b1) * n_angle + b2) * n_angle + b3
            refs[k] = r
            alphas[k] = _alpha(R_ref[r], points[r], points[i])
            k += 1
    return keys, refs, alphas


@numba.njit(cache=True)
def _scene_pairs(points, normals, cluster, references, neighbour_start, neighbour_index, distance_step, angle_step):
    """Features of every (reference point, neighbour) pair of the scene, computed once per frame for all models:
    (P, 4) float32 bin coordinates (distance, three angles; distance +inf: no pair, another cluster or itself) and
    (P,) float32 alpha_s."""
    n_pairs = len(neighbour_index)
    features = np.empty((n_pairs, 4), np.float32)
    alphas = np.zeros(n_pairs, np.float32)
    for j in range(len(references)):
        r = references[j]
        R_s = _frame_rotation(normals[r])
        for t in range(neighbour_start[j], neighbour_start[j + 1]):
            i = neighbour_index[t]
            if i == r or cluster[i] != cluster[r]:
                features[t, 0] = np.inf
                continue
            f0, f1, f2, f3 = _features(points[r], normals[r], points[i], normals[i], distance_step, angle_step)
            features[t, 0] = f0
            features[t, 1] = f1
            features[t, 2] = f2
            features[t, 3] = f3
            alphas[t] = _alpha(R_s, points[r], points[i])
    return features, alphas


@numba.njit(cache=True)
def _vote(neighbour_start, features, scene_alpha, offsets, pair_ref, pair_alpha, n_model, max_bins, n_angle, n_dist,
          n_alpha, spread, peaks):
    """For each reference point: votes of its pairs (``features``, ``scene_alpha`` of :func:`_scene_pairs`, the
    pairs of reference j at ``neighbour_start[j]:neighbour_start[j + 1]``) into (model point, alpha bin); its
    ``peaks`` best cells. Pairs longer than ``max_bins`` distance bins (the model's diameter) do not vote.

    ``spread``: a feature coordinate within this fraction of a bin of its bin's border also looks up the
    neighbouring bin (sensor noise moves features across borders; Vidal et al. 2018).
    Returns (R, peaks) arrays of model point, alpha bin and votes (votes 0: no peak).
    """
    n_ref = len(neighbour_start) - 1
    out_model = np.zeros((n_ref, peaks), np.int32)
    out_alpha = np.zeros((n_ref, peaks), np.int32)
    out_votes = np.zeros((n_ref, peaks), np.float32)
    accumulator = np.zeros(n_model * n_alpha, np.float32)
    touched = np.empty(n_model * n_alpha, np.int64)
    two_pi = 2.0 * np.pi
    lo = np.empty(4, np.int64)
    hi = np.empty(4, np.int64)
    for j in range(n_ref):
        n_touched = 0
        for t in range(neighbour_start[j], neighbour_start[j + 1]):
            if not features[t, 0] <= max_bins:  # another cluster, itself, or longer than the model
                continue
            for a in range(4):
                limit = n_dist if a == 0 else n_angle
                b = min(int(features[t, a]), limit - 1)
                frac = features[t, a] - b
                lo[a] = b - 1 if (frac < spread and b > 0) else b
                hi[a] = b + 1 if (frac > 1.0 - spread and b < limit - 1) else b
            alpha_s = scene_alpha[t]
            for b0 in range(lo[0], hi[0] + 1):
                for b1 in range(lo[1], hi[1] + 1):
                    for b2 in range(lo[2], hi[2] + 1):
                        for b3 in range(lo[3], hi[3] + 1):
                            key = ((b0 * n_angle + b1) * n_angle + b2) * n_angle + b3
                            for e in range(offsets[key], offsets[key + 1]):
                                alpha = pair_alpha[e] - alpha_s
                                alpha = alpha - two_pi * np.floor((alpha + np.pi) / two_pi)
                                bin_ = int((alpha + np.pi) / two_pi * n_alpha)
                                if bin_ >= n_alpha:
                                    bin_ = n_alpha - 1
                                cell = pair_ref[e] * n_alpha + bin_
                                if accumulator[cell] == 0:
                                    touched[n_touched] = cell
                                    n_touched += 1
                                accumulator[cell] += 1.0
        # the peaks: best cells, each with its neighbouring alpha bins added (a peak split by a bin border)
        for p in range(peaks):
            best = -1
            best_votes = 0.0
            for t in range(n_touched):
                cell = touched[t]
                v = accumulator[cell]
                if v <= 0:
                    continue
                m = cell // n_alpha
                b = cell % n_alpha
                v += 0.5 * (max(accumulator[m * n_alpha + (b + 1) % n_alpha], 0.0) +
                            max(accumulator[m * n_alpha + (b - 1) % n_alpha], 0.0))
                if v > best_votes:
                    best_votes = v
                    best = cell
            if best < 0:
                break
            out_model[j, p] = best // n_alpha
            out_alpha[j, p] = best % n_alpha
            out_votes[j, p] = best_votes
            # suppress this model point's cells around the peak so the next peak is another pose
            m = best // n_alpha
            for db in range(-2, 3):
                c = m * n_alpha + (best % n_alpha + db) % n_alpha
                if accumulator[c] > 0:
                    accumulator[c] = -accumulator[c]
        for t in range(n_touched):
            accumulator[touched[t]] = 0.0
    return out_model, out_alpha, out_votes


@numba.njit(cache=True)
def _cluster(centres, rotations, votes, max_distance, min_cos):
    """Greedy pose clustering of poses sorted by votes (descending): a pose joins the first cluster whose seed
    (its best pose) has the object centre within ``max_distance`` and the cosine of the relative rotation angle
    at least ``min_cos``; else it seeds a new cluster. Returns the seeds, summed votes and sizes."""
    n = len(votes)
    seeds = np.empty(n, np.int64)
    score = np.zeros(n, np.float64)
    size = np.zeros(n, np.int64)
    n_seeds = 0
    for p in range(n):
        joined = False
        for s in range(n_seeds):
            q = seeds[s]
            dx = centres[p, 0] - centres[q, 0]
            dy = centres[p, 1] - centres[q, 1]
            dz = centres[p, 2] - centres[q, 2]
            if dx * dx + dy * dy + dz * dz > max_distance * max_distance:
                continue
            trace = 0.0
            for a in range(3):
                for b in range(3):
                    trace += rotations[p, a, b] * rotations[q, a, b]
            if (trace - 1.0) / 2.0 < min_cos:
                continue
            score[s] += votes[p]
            size[s] += 1
            joined = True
            break
        if not joined:
            seeds[n_seeds] = p
            score[n_seeds] = votes[p]
            size[n_seeds] = 1
            n_seeds += 1
    return seeds[:n_seeds], score[:n_seeds], size[:n_seeds]


# ----------------------------------------------------------------------------------------------------------- model
def _thin(points: np.ndarray, normals: np.ndarray, voxel_m: float) -> tuple[np.ndarray, np.ndarray]:
    """One point per voxel: the mean of its points, with their mean normal (renormalised; an edge voxel mixes
    two faces, as a sensor's normal estimate there does)."""
    keys = np.floor(points / voxel_m).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    mean_p = np.zeros((len(counts), 3))
    mean_n = np.zeros((len(counts), 3))
    np.add.at(mean_p, inverse, points)
    np.add.at(mean_n, inverse, normals)
    mean_p /= counts[:, None]
    norm = np.linalg.norm(mean_n, axis=1)
    keep = norm > 1e-6
    return mean_p[keep], mean_n[keep] / norm[keep, None]


def _n_dist(diameter_m: float, step: float) -> int:
    return int(np.ceil(diameter_m / step)) + 1


def ppf_model(model: ObjectModel, *, config: PPFConfig = PPFConfig(), seed: int = 0) -> PPFModel:
    """The PPF hash table of ``model``'s surface (build once per model: ~0.3-1 s for a YCB object at 1 cm)."""
    points, normals = _sample_surface(model.mesh, config.model_samples, np.random.default_rng(seed))
    points, normals = _thin(points, normals, config.distance_step_m)
    lo, hi = model.mesh.bounds()
    diameter = float(model.diameter_m)
    angle_step = np.pi / config.angle_bins
    n_dist = _n_dist(diameter, config.distance_step_m)
    R_ref = _frame_rotations(normals)
    keys, refs, alphas = _model_pairs(points, normals, R_ref, config.distance_step_m, angle_step, config.angle_bins,
                                      n_dist)
    n_keys = n_dist * config.angle_bins ** 3
    counts = np.bincount(keys, minlength=n_keys)
    # a feature shared by very many pairs (two points of one plane, of one cylinder) votes for nearly every
    # (model point, alpha) alike: it carries no pose and would cost most of the voting time; dropped
    common = counts > config.max_key_entries_per_point * len(points)
    keep = ~common[keys]
    keys, refs, alphas = keys[keep], refs[keep], alphas[keep]
    counts[common] = 0
    order = np.argsort(keys, kind="stable")
    offsets = np.zeros(n_keys + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    return PPFModel(points, normals, (lo + hi) / 2, diameter, offsets, refs[order], alphas[order], R_ref)


# ----------------------------------------------------------------------------------------------------------- scene
#: Two planes whose normals are within about 15 degrees count as parallel (support-plane bookkeeping).
_PARALLEL_COS = float(np.cos(np.radians(15.0)))


def _ransac_plane(points: np.ndarray, *, distance_m: float, iterations: int, rng: np.random.Generator
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The plane (a, b, c, d) with the most points within ``distance_m`` among ``iterations`` random 3-point
    samples, refitted (least squares) to its inliers, and their indices. Seeded (open3d's segment_plane runs
    threaded and gives other planes from run to run: measured, other detections on the same frame)."""
    samples = rng.integers(0, len(points), (iterations, 3))
    a, b, c = points[samples[:, 0]], points[samples[:, 1]], points[samples[:, 2]]
    normals = np.cross(b - a, c - a)
    norm = np.linalg.norm(normals, axis=1)
    good = norm > 1e-9
    normals, a = normals[good] / norm[good, None], a[good]
    offsets = -np.sum(normals * a, axis=1)
    best_count, best = -1, None
    for start in range(0, len(normals), 64):  # blocks bound the (block x points) distance matrix
        distance = np.abs(points @ normals[start:start + 64].T + offsets[start:start + 64])
        counts = (distance < distance_m).sum(axis=0)
        k = int(np.argmax(counts))
        if counts[k] > best_count:
            best_count, best = int(counts[k]), start + k
    if best is None:
        return np.array([0.0, 0.0, 1.0, 0.0]), np.zeros(0, np.int64)
    inliers = np.flatnonzero(np.abs(points @ normals[best] + offsets[best]) < distance_m)
    centre = points[inliers].mean(axis=0)
    normal = np.linalg.svd(points[inliers] - centre, full_matrices=False)[2][2]
    inliers = np.flatnonzero(np.abs((points - centre) @ normal) < distance_m)
    return np.append(normal, -normal @ centre), inliers


def _remove_planes(points: np.ndarray, config: PPFConfig) -> tuple[np.ndarray, list]:
    """Mask of points off every large plane (and not behind it, seen from the camera), and the planes."""
    rng = np.random.default_rng(config.seed)
    keep = np.ones(len(points), bool)
    planes = []
    cell_area = config.distance_step_m ** 2
    for _ in range(config.max_planes):
        idx = np.flatnonzero(keep)
        if len(idx) < 3 or len(idx) * cell_area < config.plane_min_area_m2:
            break
        plane, inliers = _ransac_plane(points[idx], distance_m=config.plane_distance_m,
                                       iterations=config.plane_iterations, rng=rng)
        # points were thinned to one per voxel: their count x voxel face is about the plane's area (at least)
        if len(inliers) * cell_area < config.plane_min_area_m2:
            break
        # a support is wider than any model face: the in-plane spread across its narrower axis (5-95 %)
        on = points[idx[np.asarray(inliers)]]
        axes = np.linalg.svd(on - on.mean(0), full_matrices=False)[2]
        across = np.percentile(on @ axes[1], [5, 95])
        if across[1] - across[0] < config.plane_min_width_m:
            break
        normal, offset = np.asarray(plane[:3], np.float64), float(plane[3])
        if offset < 0:  # the camera (origin) on the positive side
            normal, offset = -normal, -offset
        # a plane parallel to a removed one and close to it is the top of what stands there (a box lying on the
        # table, fitted together with table points at RANSAC's tolerance), not another support: stop
        if any(abs(normal @ n) > _PARALLEL_COS and abs(offset - d) < config.support_distance_m * 3
               for n, d in planes):
            break
        planes.append((normal, offset))
        # off the plane towards the camera; what lies behind a support plane is hidden clutter (or below a table)
        keep &= points @ normal + offset > config.plane_distance_m
    return keep, planes


def ppf_scene(segmentation: Segmentation, *, config: PPFConfig = PPFConfig()) -> PPFScene:
    """The scene points PPF voting uses: patch cells off the large planes, thinned to the model voxel, in
    Euclidean clusters, with normals facing the camera."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    labels = segmentation.labels
    grid = segmentation.points_camera
    valid = (labels >= 0) & np.isfinite(grid).all(axis=-1) & (grid[..., 2] < config.max_depth_m)
    points = grid[valid]
    empty = PPFScene(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int32), [])
    if len(points) < config.min_cluster_points:
        return empty
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud = cloud.voxel_down_sample(config.distance_step_m)
    thinned = np.asarray(cloud.points)
    # normals on the full grid (more points per plane fit than the thinned cloud), then taken at the thinned points
    full = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    full.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=config.normal_radius_m,
                                                               max_nn=config.normal_max_nn))
    full.orient_normals_towards_camera_location(np.zeros(3))
    normals = np.asarray(full.normals)[cKDTree(points).query(thinned)[1]]
    keep, planes = _remove_planes(thinned, config)
    thinned, normals = thinned[keep], normals[keep]
    if len(thinned) < config.min_cluster_points:
        return empty
    cluster = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(thinned)).cluster_dbscan(
        eps=config.cluster_eps_m, min_points=3), dtype=np.int32)
    sizes = np.bincount(cluster[cluster >= 0]) if (cluster >= 0).any() else np.zeros(0, np.int64)
    keep = cluster >= 0
    keep[keep] = sizes[cluster[keep]] >= config.min_cluster_points
    if planes and config.support_distance_m > 0:
        # objects stand on a support: a cluster whose lowest point is not near a removed plane (a monitor on
        # another desk, a chair back, a wall) cannot hold one
        height = np.min(np.stack([thinned @ n + d for n, d in planes]), axis=0)
        for c in np.unique(cluster[keep]):
            members = keep & (cluster == c)
            if height[members].min() > config.support_distance_m:
                keep &= cluster != c
    return PPFScene(thinned[keep], normals[keep], cluster[keep], planes)


def boundary_support(model_depth: np.ndarray, measured_points: np.ndarray, *, tolerance_m: float,
                     ring_cells: int = 2, planes=(), plane_distance_m: float = 0.0) -> float:
    """How much of a silhouette's border is a border in the measurement, in [0, 1].

    Just outside the silhouette of a right pose the scene lies farther (background), nearer (an occluder) or has
    no depth (the sensor's shadow at object edges), or it is the support the object stands on (one of ``planes``,
    (normal, offset) pairs, within ``plane_distance_m``: the table continues at the depth of the object's base); a
    pose on part of a larger surface (a can on a pitcher, a small box on a big one's face) has the same surface
    continuing there. ``model_depth`` (h, w) the rendered depth (0 = no model), ``measured_points`` (h, w, 3) the
    measured camera-frame points (NaN = none), on one grid; ``ring_cells``: width of the band outside the
    silhouette that is compared with the model's depth at the nearest silhouette cell.
    """
    import cv2

    silhouette = model_depth > 0
    if not silhouette.any():
        return 0.0
    kernel = np.ones((2 * ring_cells + 1, 2 * ring_cells + 1), np.uint8)
    ring = cv2.dilate(silhouette.astype(np.uint8), kernel).astype(bool) & ~silhouette
    if not ring.any():
        return 0.0
    # the model's depth carried outwards onto the ring: a max filter of the inverse depth (0 off the silhouette)
    # gives each ring cell the nearest depth of the silhouette cells around it
    inverted = np.where(silhouette, 1.0 / np.maximum(model_depth, 1e-6), 0.0).astype(np.float32)
    carried = cv2.dilate(inverted, kernel)
    border_depth = 1.0 / np.maximum(carried[ring], 1e-6)
    points = measured_points[ring]
    z = points[:, 2]
    with np.errstate(invalid="ignore"):
        continues = np.isfinite(z) & (np.abs(z - border_depth) < tolerance_m)
        for normal, offset in planes:
            continues &= ~(np.abs(points @ normal + offset) < plane_distance_m)
    return float(1.0 - continues.mean())


# ----------------------------------------------------------------------------------------------------------- voting
def _frame_rotations(normals: np.ndarray) -> np.ndarray:
    """(N, 3, 3) :func:`_frame_rotation` of each unit normal, vectorised (calling the compiled one per row from
    Python costs ~20 us a call)."""
    n = np.asarray(normals, np.float64).reshape(-1, 3)
    c = n[:, 0]
    axis = np.stack([np.zeros(len(n)), n[:, 2], -n[:, 1]], axis=1)
    s = np.linalg.norm(axis, axis=1)
    k = axis / np.maximum(s, 1e-12)[:, None]
    K = np.zeros((len(n), 3, 3))
    K[:, 0, 1], K[:, 0, 2] = -k[:, 2], k[:, 1]
    K[:, 1, 0], K[:, 1, 2] = k[:, 2], -k[:, 0]
    K[:, 2, 0], K[:, 2, 1] = -k[:, 1], k[:, 0]
    R = np.eye(3) + s[:, None, None] * K + (1.0 - c)[:, None, None] * (K @ K)
    degenerate = s < 1e-9
    R[degenerate] = np.eye(3)
    R[degenerate & (c < 0)] = np.diag([-1.0, -1.0, 1.0])
    return R


def _rotation_x(angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(angle.shape + (3, 3))
    R[..., 0, 0] = 1.0
    R[..., 1, 1], R[..., 1, 2] = c, -s
    R[..., 2, 1], R[..., 2, 2] = s, c
    return R


@dataclass(frozen=True, eq=False)
class ScenePairs:
    """The reference points of a scene and the features of their pairs (computed once per frame, used by every model).

    Attributes:
        references: (R,) scene point index of each reference point.
        start: (R + 1,) the pairs of reference j are ``start[j]:start[j + 1]``.
        features: (P, 4) float32 bin coordinates of each pair's feature (distance +inf: not a pair).
        alpha: (P,) float32 each pair's alpha_s.
    """

    references: np.ndarray
    start: np.ndarray
    features: np.ndarray
    alpha: np.ndarray


def scene_pairs(scene: PPFScene, radius_m: float, *, config: PPFConfig = PPFConfig()) -> ScenePairs:
    """Every ``reference_stride``-th scene point paired with the points of its cluster within ``radius_m`` (the
    largest model diameter)."""
    from scipy.spatial import cKDTree

    references = np.arange(0, len(scene.points), config.reference_stride, dtype=np.int64)
    if len(references) == 0:
        return ScenePairs(references, np.zeros(1, np.int64), np.zeros((0, 4), np.float32), np.zeros(0, np.float32))
    start, index = _neighbours(cKDTree(scene.points), scene.points[references], radius_m)
    features, alpha = _scene_pairs(scene.points, scene.normals, scene.cluster, references, start, index,
                                   config.distance_step_m, np.pi / config.angle_bins)
    return ScenePairs(references, start, features, alpha)


def vote_poses(scene: PPFScene, model: PPFModel, *, config: PPFConfig = PPFConfig(),
               pairs: ScenePairs | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pose candidates of ``model`` from every reference point's accumulator peaks: (C, 4, 4) T_camera_object
    and (C,) votes. ``pairs``: the frame's :func:`scene_pairs` (built here when not given)."""
    if pairs is None:
        pairs = scene_pairs(scene, model.diameter_m, config=config)
    references = pairs.references
    if len(references) == 0:
        return np.zeros((0, 4, 4)), np.zeros(0)
    n_alpha = 2 * config.angle_bins
    m_idx, a_bin, votes = _vote(pairs.start, pairs.features, pairs.alpha, model.offsets, model.pair_ref,
                                model.pair_alpha, len(model.points), model.diameter_m / config.distance_step_m,
                                config.angle_bins, _n_dist(model.diameter_m, config.distance_step_m), n_alpha,
                                config.bin_spread, config.peaks_per_reference)
    ref = np.repeat(references, m_idx.shape[1])
    m_idx, a_bin, votes = m_idx.reshape(-1), a_bin.reshape(-1), votes.reshape(-1)
    keep = votes >= config.min_votes
    ref, m_idx, a_bin, votes = ref[keep], m_idx[keep], a_bin[keep], votes[keep]
    alpha = (a_bin + 0.5) * (2 * np.pi / n_alpha) - np.pi
    R_s = _frame_rotations(scene.normals[ref])
    # s = s_r + R_s^T R_x(alpha) R_m (m - m_r)
    R = np.transpose(R_s, (0, 2, 1)) @ _rotation_x(alpha) @ model.R_ref[m_idx]
    T = np.tile(np.eye(4), (len(ref), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = scene.points[ref] - np.einsum("nij,nj->ni", R, model.points[m_idx])
    return T, votes.astype(np.float64)


def _neighbours(tree, queries: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    lists = tree.query_ball_point(queries, radius, return_sorted=False)
    lengths = np.fromiter((len(x) for x in lists), np.int64, len(lists))
    start = np.zeros(len(lists) + 1, np.int64)
    np.cumsum(lengths, out=start[1:])
    index = np.fromiter(itertools.chain.from_iterable(lists), np.int64, int(start[-1]))
    return start, index


def cluster_poses(T: np.ndarray, votes: np.ndarray, model: PPFModel, *, config: PPFConfig = PPFConfig()
                  ) -> list[tuple[np.ndarray, float, int]]:
    """Pose clusters, best first: (the best member's T_camera_object, summed votes, members)."""
    if len(T) == 0:
        return []
    order = np.argsort(-votes, kind="stable")
    T, votes = T[order], votes[order]
    centres = np.einsum("nij,j->ni", T[:, :3, :3], model.centre) + T[:, :3, 3]
    seeds, score, size = _cluster(np.ascontiguousarray(centres), np.ascontiguousarray(T[:, :3, :3]), votes,
                                  config.cluster_distance_fraction * model.diameter_m,
                                  float(np.cos(np.radians(config.cluster_angle_deg))))
    ranked = np.argsort(-score, kind="stable")
    return [(T[seeds[k]], float(score[k]), int(size[k])) for k in ranked]


def _correspondences(T: np.ndarray, model: PPFModel, scene_tree, scene_points: np.ndarray, distance_m: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Model points whose nearest scene point at pose T is within ``distance_m``, and those scene points."""
    moved = model.points @ T[:3, :3].T + T[:3, 3]
    d, nearest = scene_tree.query(moved, distance_upper_bound=distance_m)
    hit = np.isfinite(d)
    return model.points[hit], scene_points[nearest[hit]]


def ppf_hypotheses(segmentation: Segmentation, models: dict, *, config: PPFConfig = PPFConfig()
                   ) -> tuple[list[PPFHypothesis], dict]:
    """Pose hypotheses of the ``models`` (library index -> (ObjectModel, PPFModel)) in one segmented frame.

    Returns the hypotheses (per model its ``max_hypotheses_per_model`` best pose clusters; all of them ranked by
    votes per model point, at most ``max_hypotheses``) and counts, with a "timings" dict (seconds per stage)
    and "planes_removed" (the scene's removed planes, for :func:`boundary_support`).
    """
    from scipy.spatial import cKDTree

    timings = {}
    t = time.perf_counter()
    scene = ppf_scene(segmentation, config=config)
    timings["scene"] = time.perf_counter() - t
    counts = {"scene_points": len(scene.points), "clusters": int(len(np.unique(scene.cluster))),
              "planes": len(scene.planes), "poses": 0}
    if len(scene.points) == 0 or not models:
        counts["timings"] = timings
        counts["planes_removed"] = scene.planes
        return [], counts
    t = time.perf_counter()
    tree = cKDTree(scene.points)
    pairs = scene_pairs(scene, max(geo.diameter_m for _, geo in models.values()), config=config)
    timings["pairs"] = time.perf_counter() - t
    hypotheses = []
    t_vote = t_cluster = 0.0
    for k, (model, geo) in models.items():
        t = time.perf_counter()
        T, votes = vote_poses(scene, geo, config=config, pairs=pairs)
        t_vote += time.perf_counter() - t
        t = time.perf_counter()
        counts["poses"] += len(T)
        clusters = cluster_poses(T, votes, geo, config=config)[: config.max_hypotheses_per_model]
        for T_best, score, size in clusters:
            model_points, scene_points = _correspondences(T_best, geo, tree, scene.points, config.inlier_distance_m)
            hypotheses.append(PPFHypothesis(k, T_best, score, size, model_points, scene_points))
        t_cluster += time.perf_counter() - t
        log.debug("PPF %s: %d poses, clusters %s", model.name, len(T), [(round(s), n) for _, s, n in clusters])
    timings["voting"] = t_vote
    timings["clustering"] = t_cluster
    # votes grow with a model's size (more pairs): rank by votes per model point, so small objects compete
    sizes = {k: len(geo.points) for k, (_, geo) in models.items()}
    hypotheses.sort(key=lambda h: h.votes / sizes[h.obj], reverse=True)
    counts["hypotheses"] = len(hypotheses)
    counts["timings"] = timings
    counts["planes_removed"] = scene.planes
    return hypotheses[: config.max_hypotheses], counts


def normal_agreement(mesh, T_camera_object: np.ndarray, face: np.ndarray, mask: np.ndarray,
                     normals_camera: np.ndarray | None, *, max_angle_deg: float) -> float | None:
    """Fraction of the agreeing cells (``mask``) whose measured normal is within ``max_angle_deg`` of the model
    face seen there, or None without measured normals. Depth agreement alone accepts a flat box face on a gently
    curved bottle (within the depth tolerance); the normals tell them apart.

    ``face`` (h, w) the rendered face index per cell (-1 = none), ``normals_camera`` (h, w, 3) measured unit
    normals (NaN = unknown), on one grid with ``mask``.
    """
    if normals_camera is None:
        return None
    cells = mask & (face >= 0) & np.isfinite(normals_camera).all(axis=-1)
    if not cells.any():
        return None
    tri = mesh.vertices[mesh.faces[face[cells]]]
    n_model = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]) @ T_camera_object[:3, :3].T
    n_model /= np.maximum(np.linalg.norm(n_model, axis=1, keepdims=True), 1e-12)
    # the scene's normals face the camera; so does every visible model face (up to winding): compare unsigned
    cos = np.abs(np.sum(n_model * normals_camera[cells], axis=1))
    return float(np.mean(cos > np.cos(np.radians(max_angle_deg))))


def warm_up_kernels() -> None:
    """Load the compiled kernels (numba's on-disk cache still costs ~1-3 s at the first call in a process), so the
    first frame's time measures recognition."""
    points = np.array([[0.0, 0.0, 0.5], [0.01, 0.0, 0.5], [0.0, 0.01, 0.5]])
    normals = np.tile([0.0, 0.0, -1.0], (3, 1))
    start, index = np.array([0, 3], np.int64), np.arange(3, dtype=np.int64)
    n_angle = 15
    features, alpha = _scene_pairs(points, normals, np.zeros(3, np.int32), np.zeros(1, np.int64), start, index, 0.01,
                                   np.pi / n_angle)
    # an empty table of one distance bin (offsets must cover every key the kernel can form)
    offsets = np.zeros(n_angle ** 3 + 1, np.int64)
    _vote(start, features, alpha, offsets, np.zeros(0, np.int32), np.zeros(0, np.float32), 1, 0.5, n_angle, 1,
          2 * n_angle, 0.0, 1)
    _cluster(points, np.tile(np.eye(3), (3, 1, 1)), np.ones(3), 0.01, 0.5)


def support_gap(points_camera: np.ndarray, planes) -> float | None:
    """How far an object at a pose is from standing on one of the removed planes, metres: the smallest, over the
    ``planes`` ((normal, offset), camera on the positive side), of |the lowest point's signed height above it|
    (``points_camera``: the model's surface points at the pose). None without planes. An object on a table has its
    lowest point on it (gap ~0); a box read into the middle of a bottle floats above it, one read into a wall or
    the table sinks below."""
    if not planes:
        return None
    return float(min(abs(np.min(points_camera @ normal + offset)) for normal, offset in planes))
