"""The recogniser a user would assemble from Open3D: the peer velvet's recognition is measured against.

Per frame: the depth image as a point cloud (voxel-downsampled); the dominant plane (the table) found
with RANSAC (``segment_plane``) and removed together with everything beyond it; the rest clustered
with DBSCAN (``cluster_dbscan``); then every model against every cluster: FPFH features, RANSAC global
registration on feature matches (``registration_ransac_based_on_feature_matching`` with edge-length
and distance checkers), point-to-plane ICP; the model that explains the largest fraction of a
cluster's points (ICP fitness with the cluster as source, ties broken by inlier RMSE) becomes that
cluster's detection if the fraction reaches ``min_fitness``. Geometry only: no colour, no features
of the image, no verification against free space.

Returns velvet's own typed results (:class:`velvet.recognition.results.RecognitionResult` with
:class:`~velvet.recognition.results.Detection`), so both recognisers are scored by the same code.
Evidence fields this method does not measure (clique size, depth/free-space/visible/occluded
fractions, colour) are NaN or 0; ``icp_fitness`` / ``icp_rmse_m`` hold the ICP figures and
``feature_inliers`` the RANSAC correspondence count.

Open3D's RANSAC draws from Open3D's own global generator; :func:`recognize_open3d` seeds it from
``config.seed`` before each frame (the only way Open3D offers), so runs repeat.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from ..camera import RGBDFrame
from ..errors import ConfigError, VelvetError
from ..mesh import Mesh

log = logging.getLogger(__name__)

__all__ = ["Open3DBaselineConfig", "BaselineModel", "prepare_baseline_models", "recognize_open3d"]


@dataclass(frozen=True)
class Open3DBaselineConfig:
    """Parameters of the Open3D pipeline (the values of Open3D's global-registration tutorial, scaled
    to table-top objects).

    Attributes:
        voxel_m: voxel size of scene and model clouds (5 mm: the tutorial's scale for ~0.1-0.3 m objects).
        max_depth_m: scene points farther than this are dropped (beyond the table-top working range).
        plane_distance_m: RANSAC plane inlier distance (1 cm: sensor noise at ~1 m plus table texture).
        plane_iterations: RANSAC iterations of the plane fit.
        cluster_eps_m: DBSCAN neighbourhood radius (1 cm: two voxels joins a surface's points; objects
            closer than this merge into one cluster, the baseline's known weakness in clutter).
        cluster_min_points: DBSCAN core-point count.
        min_cluster_points: clusters with fewer points are ignored (noise, object fragments).
        max_cluster_extent_m: clusters larger than this are not objects (walls, table remnants).
        model_points: points sampled on each model mesh before down-sampling.
        normal_radius_factor: normal estimation radius in voxels (tutorial: 2).
        fpfh_radius_factor: FPFH radius in voxels (tutorial: 5).
        fpfh_max_nn: FPFH neighbour cap (tutorial: 100).
        ransac_distance_factor: RANSAC correspondence distance in voxels (tutorial: 1.5).
        ransac_max_iterations, ransac_confidence: RANSAC stopping criteria (Open3D's defaults).
        edge_length_similarity: edge-length checker ratio (tutorial: 0.9).
        icp_distance_factor: point-to-plane ICP correspondence distance in voxels.
        icp_iterations: ICP iterations.
        min_fitness: a cluster becomes a detection when the best model explains at least this fraction
            of its points.
        seed: seed of Open3D's RANSAC generator.
    """

    voxel_m: float = 0.005
    max_depth_m: float = 2.0
    plane_distance_m: float = 0.01
    plane_iterations: int = 1000
    cluster_eps_m: float = 0.01
    cluster_min_points: int = 10
    min_cluster_points: int = 50
    max_cluster_extent_m: float = 0.6
    model_points: int = 20000
    normal_radius_factor: float = 2.0
    fpfh_radius_factor: float = 5.0
    fpfh_max_nn: int = 100
    ransac_distance_factor: float = 1.5
    ransac_max_iterations: int = 100000
    ransac_confidence: float = 0.999
    edge_length_similarity: float = 0.9
    icp_distance_factor: float = 1.5
    icp_iterations: int = 30
    min_fitness: float = 0.6
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.voxel_m > 0:
            raise ConfigError(f"Open3D baseline: voxel_m must be positive, got {self.voxel_m}")
        if not 0.0 <= self.min_fitness <= 1.0:
            raise ConfigError(f"Open3D baseline: min_fitness must lie in [0, 1], got {self.min_fitness}")


@dataclass(frozen=True, eq=False)
class BaselineModel:
    """A model prepared for the baseline: name, down-sampled cloud with normals and its FPFH features."""

    name: str
    cloud: object  # open3d.geometry.PointCloud, object frame, metres
    fpfh: object   # open3d.pipelines.registration.Feature
    diameter_m: float


def _o3d():
    try:
        import open3d as o3d
    except ImportError:  # pragma: no cover - open3d is a dependency of velvet
        raise VelvetError("the Open3D baseline needs open3d: pip install open3d") from None
    return o3d


def _features(o3d, cloud, config: Open3DBaselineConfig):
    return o3d.pipelines.registration.compute_fpfh_feature(
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=config.fpfh_radius_factor * config.voxel_m,
                                                    max_nn=config.fpfh_max_nn))


def prepare_baseline_models(meshes: Mapping[str, Mesh], *,
                            config: Open3DBaselineConfig = Open3DBaselineConfig()) -> list[BaselineModel]:
    """Sample, down-sample and describe (normals + FPFH) every model once; ``meshes`` in metres."""
    o3d = _o3d()
    if not meshes:
        raise VelvetError("Open3D baseline: no models given")
    out = []
    for name, mesh in meshes.items():
        if mesh.is_empty:
            raise VelvetError(f"Open3D baseline: model {name!r} has no faces")
        tm = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices),
                                       o3d.utility.Vector3iVector(mesh.faces.astype(np.int32)))
        tm.compute_triangle_normals()
        cloud = tm.sample_points_uniformly(number_of_points=config.model_points, use_triangle_normal=True)
        cloud = cloud.voxel_down_sample(config.voxel_m)
        out.append(BaselineModel(name, cloud, _features(o3d, cloud, config), mesh.diameter()))
    return out


def _scene_cloud(o3d, frame: RGBDFrame, config: Open3DBaselineConfig):
    depth = np.nan_to_num(np.asarray(frame.depth_m, dtype=np.float64), nan=0.0)
    depth = np.where(depth <= config.max_depth_m, depth, 0.0)
    points, _ = frame.camera.backproject_depth(depth)
    points = points[np.isfinite(points).all(axis=1) & (points[:, 2] > 0)]
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    return cloud.voxel_down_sample(config.voxel_m)


def recognize_open3d(frame: RGBDFrame, models: list[BaselineModel], *,
                     config: Open3DBaselineConfig = Open3DBaselineConfig()):
    """Run the Open3D pipeline (module docstring) on one frame; returns a RecognitionResult.

    Timings (seconds): cloud, plane, clustering, features, registration, refinement, total.
    A frame where nothing is found gives an empty result.
    """
    from ..recognition.results import Detection, Evidence, RecognitionResult

    o3d = _o3d()
    reg = o3d.pipelines.registration
    if not models:
        raise VelvetError("Open3D baseline: no models given")
    o3d.utility.random.seed(int(config.seed))
    timings: dict[str, float] = {}
    t_start = time.perf_counter()

    t = time.perf_counter()
    scene = _scene_cloud(o3d, frame, config)
    timings["cloud"] = time.perf_counter() - t
    counts = {"points": len(scene.points), "clusters": 0, "registrations": 0, "detections": 0}
    if len(scene.points) < max(3, config.min_cluster_points):
        timings.update(plane=0.0, clustering=0.0, features=0.0, registration=0.0, refinement=0.0,
                       total=time.perf_counter() - t_start)
        return RecognitionResult((), timings, counts, frame.index)

    t = time.perf_counter()
    plane, inliers = scene.segment_plane(distance_threshold=config.plane_distance_m, ransac_n=3,
                                         num_iterations=config.plane_iterations)
    normal, offset = np.asarray(plane[:3], dtype=np.float64), float(plane[3])
    if offset < 0:  # orient the plane so that the camera (the origin) lies on its positive side
        normal, offset = -normal, -offset
    points = np.asarray(scene.points)
    above = points @ normal + offset > config.plane_distance_m
    keep = np.flatnonzero(above)
    objects = scene.select_by_index(keep.tolist())
    timings["plane"] = time.perf_counter() - t

    t = time.perf_counter()
    labels = np.asarray(objects.cluster_dbscan(eps=config.cluster_eps_m, min_points=config.cluster_min_points))
    clusters = []
    for label in range(int(labels.max(initial=-1)) + 1):
        index = np.flatnonzero(labels == label)
        if len(index) < config.min_cluster_points:
            continue
        cluster = objects.select_by_index(index.tolist())
        extent = np.asarray(cluster.get_max_bound()) - np.asarray(cluster.get_min_bound())
        if float(np.linalg.norm(extent)) > config.max_cluster_extent_m:
            continue
        clusters.append(cluster)
    counts["clusters"] = len(clusters)
    timings["clustering"] = time.perf_counter() - t

    t_features = t_register = t_refine = 0.0
    normal_search = o3d.geometry.KDTreeSearchParamHybrid(radius=config.normal_radius_factor * config.voxel_m,
                                                         max_nn=30)
    ransac_distance = config.ransac_distance_factor * config.voxel_m
    icp_distance = config.icp_distance_factor * config.voxel_m
    detections = []
    for cluster in clusters:
        t = time.perf_counter()
        cluster.estimate_normals(normal_search)
        cluster.orient_normals_towards_camera_location(np.zeros(3))
        cluster_fpfh = _features(o3d, cluster, config)
        t_features += time.perf_counter() - t
        best = None
        for model in models:
            t = time.perf_counter()
            coarse = reg.registration_ransac_based_on_feature_matching(
                model.cloud, cluster, model.fpfh, cluster_fpfh, True, ransac_distance,
                reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(config.edge_length_similarity),
                 reg.CorrespondenceCheckerBasedOnDistance(ransac_distance)],
                reg.RANSACConvergenceCriteria(config.ransac_max_iterations, config.ransac_confidence))
            t_register += time.perf_counter() - t
            counts["registrations"] += 1
            t = time.perf_counter()
            fine = reg.registration_icp(model.cloud, cluster, icp_distance, coarse.transformation,
                                        reg.TransformationEstimationPointToPlane(),
                                        reg.ICPConvergenceCriteria(max_iteration=config.icp_iterations))
            T_camera_object = np.asarray(fine.transformation, dtype=np.float64).copy()
            # how much of the cluster the posed model explains (the model's own fitness is at most the
            # visible half of it)
            explained = reg.evaluate_registration(cluster, model.cloud, icp_distance, np.linalg.inv(T_camera_object))
            t_refine += time.perf_counter() - t
            key = (float(explained.fitness), -float(explained.inlier_rmse))
            if best is None or key > best[0]:
                best = (key, model, T_camera_object, explained, len(coarse.correspondence_set))
        if best is None:
            continue
        (fitness, neg_rmse), model, T_camera_object, explained, n_corr = best
        if fitness < config.min_fitness:
            continue
        evidence = Evidence(feature_inliers=int(n_corr), clique_size=0, depth_inlier_fraction=math.nan,
                            free_space_fraction=math.nan, visible_fraction=math.nan, occluded_fraction=math.nan,
                            visible_cells=len(explained.correspondence_set), color_agreement=None,
                            icp_fitness=fitness, icp_rmse_m=-neg_rmse)
        detections.append(Detection(model.name, fitness, T_camera_object, evidence))
    detections.sort(key=lambda d: -d.score)
    timings.update(features=t_features, registration=t_register, refinement=t_refine,
                   total=time.perf_counter() - t_start)
    counts["detections"] = len(detections)
    return RecognitionResult(tuple(detections), timings, counts, frame.index)
