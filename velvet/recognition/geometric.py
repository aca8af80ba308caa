"""Geometry-only pose hypotheses for models without appearance (untextured meshes, too few feature nodes).

The same graph-matching idea as :mod:`.hypotheses`, with FPFH shape descriptors (open3d) in place of SIFT/ORB:
scene points are the segmentation's grid cells that lie on patches and whose FPFH differs most from the frame's
typical (flat) one (an edge, a corner, a cylinder: a flat cell's FPFH matches every plane of every model); each is matched to the model surface samples
with the nearest FPFH; for each patch and its neighbouring patches, a greedy maximum clique of pairwise
distance-consistent matches gives a pose by Kabsch, which then collects the agreeing matches of the whole image.
The pipeline refines and verifies these hypotheses exactly like feature hypotheses (ICP, rasteriser check, NMS).

This is ``GeometricConfig.source = "fpfh"``; the default source is point-pair-feature voting (:mod:`.ppf`).
:class:`GeometricLibrary` builds the models of either.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import GeometricConfig
from .hypotheses import _greedy_clique, _rings, _same_pose, kabsch
from .library import ObjectModel
from .segmentation import Segmentation

__all__ = ["GeometricModel", "GeometricHypothesis", "GeometricLibrary", "uses_geometry", "patch_coverage", "geometric_model", "geometric_hypotheses"]

#: Neighbours open3d considers at most for an FPFH histogram (its radius decides; this caps the cost).
_FPFH_MAX_NN = 100


@dataclass(frozen=True, eq=False)
class GeometricModel:
    """FPFH descriptors of one model's surface (object frame).

    Attributes:
        points: (P, 3) surface samples, metres; normals: (P, 3) their outward unit normals.
        descriptors: (P, 33) float32 FPFH histograms.
        index: a scipy cKDTree over ``descriptors``.
    """

    points: np.ndarray
    normals: np.ndarray
    descriptors: np.ndarray
    index: object


@dataclass(frozen=True, eq=False)
class GeometricHypothesis:
    """A pose of one object from shape correspondences.

    Attributes:
        obj: object index in the library; T_camera_object: (4, 4) metres.
        clique_size: correspondences of the consistent clique.
        model_points, scene_points: (I, 3) corresponding points (object / camera frame) agreeing with the pose.
    """

    obj: int
    T_camera_object: np.ndarray
    clique_size: int
    model_points: np.ndarray
    scene_points: np.ndarray


def _fpfh(points: np.ndarray, normals: np.ndarray, radius_m: float) -> np.ndarray:
    try:
        import open3d as o3d
    except ImportError as error:  # pragma: no cover - open3d is a dependency
        raise ImportError("geometric recognition needs open3d: pip install open3d") from error
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, np.float64)))
    cloud.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, np.float64))
    feature = o3d.pipelines.registration.compute_fpfh_feature(
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=_FPFH_MAX_NN))
    return np.asarray(feature.data, dtype=np.float32).T.copy()


def geometric_model(model: ObjectModel, *, config: GeometricConfig = GeometricConfig(), seed: int = 0
                    ) -> GeometricModel:
    """FPFH of ``model``'s whole surface sampled at about the scene's cell spacing (build once per model).

    (Histograms from renders of the model, one-sided like the scene's, were tried: on the YCB-Video demo frames
    they found nothing, where these find the tomato soup can; kept simple.)
    """
    from scipy.spatial import cKDTree

    from .library import _sample_surface

    points, normals = _sample_surface(model.mesh, config.model_samples, np.random.default_rng(seed))
    # thin to the voxel spacing so the histograms see a density like the scene grid's
    keys = np.floor(points / config.model_voxel_m).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    points, normals = points[np.sort(first)], normals[np.sort(first)]
    descriptors = _fpfh(points, normals, config.fpfh_radius_m)
    return GeometricModel(points, normals, descriptors, cKDTree(descriptors))


@dataclass(frozen=True, eq=False)
class GeometricLibrary:
    """The shape models of the library objects the geometric path serves (build once, pass to every
    :func:`velvet.recognition.recognize` call).

    Attributes:
        models: library object index -> (ObjectModel, PPFModel or GeometricModel, by ``source``).
    """

    models: dict
    #: which hypothesis source the models are for (``GeometricConfig.source``: "ppf" tables or "fpfh" models)
    source: str = "ppf"

    @classmethod
    def build(cls, library, *, config: GeometricConfig = GeometricConfig()) -> "GeometricLibrary":
        if config.source == "ppf":
            from .ppf import ppf_model

            def build_one(m):
                return ppf_model(m, config=config.ppf)
        else:
            def build_one(m):
                return geometric_model(m, config=config)
        chosen = {k: (m, build_one(m)) for k, m in enumerate(library.objects) if uses_geometry(m, config)}
        if chosen and config.source == "ppf":
            from .ppf import warm_up_kernels

            warm_up_kernels()
        return cls(chosen, config.source)


def uses_geometry(model: ObjectModel, config: GeometricConfig) -> bool:
    """Whether ``model`` gets geometric hypotheses under ``config.mode``."""
    if config.mode == "always":
        return True
    return config.mode == "auto" and model.features.n_nodes < config.min_feature_nodes


def patch_coverage(mask: np.ndarray, labels: np.ndarray) -> float:
    """How completely a silhouette explains the patches it lands on, in [0, 1]: the mean over its cells of
    the fraction of their patch the silhouette covers. A shape-only pose can sit on part of a larger surface
    (a small box on a big box's face) and pass the depth check; it then covers little of that surface's patches.

    ``mask`` (h, w) bool (the agreeing cells of a verification) and ``labels`` (h, w) patch labels on the same grid.
    """
    inside = mask & (labels >= 0)
    if not inside.any():
        return 0.0
    sizes = np.bincount(labels[labels >= 0], minlength=labels.max() + 1)
    hits = np.bincount(labels[inside], minlength=len(sizes))
    touched = hits > 0
    return float(np.sum(hits[touched] ** 2 / sizes[touched]) / hits.sum())


def geometric_hypotheses(segmentation: Segmentation, models: dict[int, tuple[ObjectModel, GeometricModel]], *,
                         config: GeometricConfig = GeometricConfig(), rng: np.random.Generator | None = None
                         ) -> tuple[list[GeometricHypothesis], dict]:
    """Pose hypotheses of the ``models`` (library index -> (model, its GeometricModel)) in one segmented frame.

    Returns the hypotheses (most inliers first, at most ``config.max_hypotheses``) and counts.
    """
    from scipy.spatial.distance import cdist

    rng = np.random.default_rng(0) if rng is None else rng
    labels = segmentation.labels
    points_grid = segmentation.points_camera
    normals_grid = segmentation.normals_camera
    valid = (labels >= 0) & np.isfinite(points_grid).all(axis=-1) & np.isfinite(normals_grid).all(axis=-1)
    if not valid.any() or not models:
        return [], {"scene_points": 0, "keypoints": 0, "matches": 0, "groups": 0}
    # descriptors need every valid cell as neighbourhood; only curved cells become keypoints
    all_points, all_normals = points_grid[valid], normals_grid[valid]
    descriptors = _fpfh(all_points, all_normals, config.fpfh_radius_m)
    # keypoints: a uniform random subset of the cells (ranking cells by how unusual their histogram is picks
    # depth-border artefacts: measured, no keypoint on a synthetic box that way)
    key = np.arange(len(all_points))
    if len(key) > config.max_keypoints:
        key = np.sort(rng.choice(key, config.max_keypoints, replace=False))
    key_points, key_normals, key_descriptors = all_points[key], all_normals[key], descriptors[key]
    key_patch = labels[valid][key]
    # groups: each patch with its neighbours; a flat group (a table top) yields no pose (see min_thickness_m),
    # so the groups are ranked by how far their keypoints spread off their best plane
    rings = {}
    for patch in np.unique(key_patch):
        ring = _rings(segmentation.adjacency, int(patch), config.neighbour_rings)
        inside = np.flatnonzero(np.isin(key_patch, list(ring)))
        if len(inside) < config.min_clique:
            continue
        spread = np.linalg.svd(key_points[inside] - key_points[inside].mean(0), compute_uv=False)[-1]
        thickness = spread / np.sqrt(len(inside))
        if thickness >= config.min_thickness_m:
            rings[inside.tobytes()] = (thickness, ring)
    ranked = [ring for _, ring in sorted(rings.values(), key=lambda item: -item[0])]
    hypotheses: list[GeometricHypothesis] = []
    n_matches = 0
    groups_examined = 0
    for k, (model, geo) in models.items():
        distance, nearest = geo.index.query(key_descriptors, k=config.neighbours)
        distance, nearest = distance.reshape(len(key), -1), nearest.reshape(len(key), -1)
        query = np.repeat(np.arange(len(key)), nearest.shape[1])
        node = nearest.reshape(-1)
        descriptor_distance = distance.reshape(-1)
        model_points, model_normals = geo.points[node], geo.normals[node]
        scene_points, scene_normals = key_points[query], key_normals[query]
        patches = key_patch[query]
        n_matches += len(query)
        groups = {}
        for ring in ranked:
            members = np.flatnonzero(np.isin(patches, list(ring)))
            if len(members) < config.min_clique:
                continue
            if len(members) > config.max_group_size:  # the most similar histograms are likeliest right
                members = np.sort(members[np.argsort(descriptor_distance[members], kind="stable")
                                          [: config.max_group_size]])
            groups[members.tobytes()] = members
        ordered = list(groups.values())[: config.max_groups]
        found: list[GeometricHypothesis] = []
        explained = np.zeros(len(query), dtype=bool)
        for members in ordered:
            if explained[members].mean() > config.explained_fraction:
                continue
            groups_examined += 1
            s, m = scene_points[members], model_points[members]
            d_scene, d_model = cdist(s, s), cdist(m, m)
            C = (np.abs(d_scene - d_model) < config.distance_tolerance_m) & (d_scene > config.min_pair_distance_m)
            C &= query[members][:, None] != query[members][None]  # one scene point, one role in a clique
            np.fill_diagonal(C, False)
            clique = members[_greedy_clique(C)]
            if len(clique) < config.min_clique:
                continue
            # a clique on one plane (a box face against the table) fixes no pose out of that plane
            spread = np.linalg.svd(scene_points[clique] - scene_points[clique].mean(0), compute_uv=False)
            if spread[-1] / np.sqrt(len(clique)) < config.min_thickness_m:
                continue
            T = kabsch(model_points[clique], scene_points[clique])
            inliers = clique
            for _ in range(2):  # collect the image's correspondences agreeing with the pose, re-fit on them
                moved = model_points @ T[:3, :3].T + T[:3, 3]
                candidates = np.flatnonzero(np.linalg.norm(moved - scene_points, axis=1) < config.inlier_distance_m)
                # one inlier per scene point (its several descriptor neighbours may all agree)
                candidates = candidates[np.unique(query[candidates], return_index=True)[1]]
                if len(candidates) < len(clique):
                    break
                inliers = candidates
                T = kabsch(model_points[inliers], scene_points[inliers])
            explained[inliers] = True
            hypothesis = GeometricHypothesis(k, T, len(clique), model_points[inliers], scene_points[inliers])
            duplicate = next((i for i, h in enumerate(found) if _same_pose(h.T_camera_object, T)), None)
            if duplicate is None:
                found.append(hypothesis)
            elif len(inliers) > len(found[duplicate].model_points):
                found[duplicate] = hypothesis
        found.sort(key=lambda h: len(h.model_points), reverse=True)
        hypotheses.extend(found[: config.max_hypotheses_per_model])
    hypotheses.sort(key=lambda h: len(h.model_points), reverse=True)
    counts = {"scene_points": int(valid.sum()), "keypoints": int(len(key)), "matches": int(n_matches),
              "groups": groups_examined}
    return hypotheses[: config.max_hypotheses], counts
