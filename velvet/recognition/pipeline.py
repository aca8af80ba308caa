"""``recognize(frame, models)``: one RGB-D frame -> verified object detections (after Vaskevicius et al. 2012)."""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from typing import Sequence

import numpy as np

from .. import geometry
from ..camera import RGBDFrame
from ..viz import NullRecorder, Recorder
from .config import RecognitionConfig
from .features import detect_features, lift_keypoints, point_covariances
from .hypotheses import Matches, generate_hypotheses, match_features
from .library import ModelLibrary, ObjectModel
from .model import RecognitionError
from .results import Detection, Evidence, RecognitionResult
from .segmentation import Segmentation, segment_patches
from .verification import accepted, grid_camera, refine_pose, score_of, suppress_duplicates, verify_pose

log = logging.getLogger(__name__)

__all__ = ["recognize", "check_frame", "warm_up"]

#: A frame needs depth on at least this fraction of its pixels (a colour-only image cannot be recognised in 3-D).
_MIN_DEPTH_FRACTION = 0.01


def check_frame(frame: RGBDFrame, *, source: str = "frame") -> None:
    """Raise RecognitionError when the frame has no usable depth."""
    depth = np.asarray(frame.depth_m)
    if depth.shape != frame.camera.shape or frame.color.shape[:2] != depth.shape:
        raise RecognitionError(f"{source}: colour {frame.color.shape[:2]}, depth {depth.shape} and camera "
                               f"{frame.camera.shape} sizes differ; depth must be registered to colour")
    valid = np.isfinite(depth) & (depth > 0)
    if valid.mean() < _MIN_DEPTH_FRACTION:
        raise RecognitionError(f"{source}: has depth on {100 * valid.mean():.2f} % of its pixels; recognition "
                               "needs a registered depth image (give a scene with depth/)")


def warm_up(library: ModelLibrary) -> None:
    """Load what the first :func:`recognize` call would otherwise pay for (open3d, the rasteriser's compiled
    kernels), so per-frame times measure recognition. Optional."""
    import open3d  # noqa: F401  (import cost ~1-3 s)

    from ..camera import PinholeCamera
    from ..render import mesh_depth

    model = library.objects[0]
    tiny = PinholeCamera(8, 8, 8.0, 8.0, 3.5, 3.5)
    T_camera_object = geometry.make_transform(None, np.array([0.0, 0.0, 2.0 * model.diameter_m + 0.1]))
    mesh_depth(model.render_mesh, tiny, T_camera_object)


def _segmentation_image(segmentation: Segmentation) -> np.ndarray:
    rng = np.random.default_rng(0)
    palette = rng.integers(40, 255, (max(segmentation.n_patches, 1), 3), dtype=np.uint8)
    image = np.zeros(segmentation.labels.shape + (3,), np.uint8)
    inside = segmentation.labels >= 0
    image[inside] = palette[segmentation.labels[inside]]
    return image


def recognize(frame: RGBDFrame, models: ModelLibrary | Sequence[ObjectModel], *,
              config: RecognitionConfig = RecognitionConfig(), recorder: Recorder = NullRecorder(),
              geometric=None) -> RecognitionResult:
    """Detect the ``models`` in one RGB-D frame.

    Stages: depth/normal-aware over-segmentation into patches; keypoints (the models' detector) lifted
    with the depth; matching to all models' nodes (ratio test); pose hypotheses from pairwise-consistent
    cliques of each patch's and its neighbours' matches; point-to-plane ICP on the depth; verification by
    rendering the model at the pose (depth agreement, free space, colour); non-maximum suppression across
    hypotheses and objects. Pass a prebuilt :class:`ModelLibrary` when calling per frame (the descriptor
    index is built once). A frame where nothing is found gives an empty result.

    Models without usable appearance (``config.geometric``: fewer feature nodes than its threshold, or every
    model in mode "always") also get shape-only hypotheses (point-pair-feature voting, :mod:`.ppf`, or the
    older FPFH cliques of :mod:`.geometric`), refined and verified the same way; PPF detections must also have
    a silhouette border that is a border in the depth and measured normals that agree with the model's (their
    score is multiplied by both). Pass a prebuilt :class:`.geometric.GeometricLibrary` as ``geometric`` when
    calling per frame (else the shape models are built in this call).

    Raises RecognitionError when the frame has no depth or no models are given.
    """
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    cpu_start = time.process_time()
    library = models if isinstance(models, ModelLibrary) else ModelLibrary.build(models, config=config.matching)
    check_frame(frame, source=f"frame {frame.index}")
    camera = frame.camera
    step = config.verification.downsample

    t = time.perf_counter()
    segmentation = segment_patches(frame.depth_m, camera, config=config.segmentation)
    timings["segmentation"] = time.perf_counter() - t

    t = time.perf_counter()
    # the scene must be described like the models were
    feature_config = replace(config.features, detector=library.detector)
    depth_mask = np.isfinite(frame.depth_m) & (frame.depth_m > 0)
    keypoints = detect_features(frame.color, config=feature_config, mask=depth_mask)
    points, valid = lift_keypoints(keypoints.uv, frame.depth_m, camera)
    keypoints, points = keypoints.subset(valid), points[valid]
    timings["features"] = time.perf_counter() - t

    t = time.perf_counter()
    query, obj, node, distance = match_features(keypoints.descriptors, library, config=config.matching)
    match_points = points[query]
    sigma = np.sqrt(np.trace(point_covariances(match_points, camera, config.noise), axis1=1, axis2=2) / 3.0) \
        if len(query) else np.zeros(0)
    matches = Matches(query, obj, node, distance, match_points, sigma, segmentation.label_at(keypoints.uv[query]))
    timings["matching"] = time.perf_counter() - t

    t = time.perf_counter()
    hypotheses, hypothesis_counts = generate_hypotheses(matches, library, segmentation.adjacency,
                                                        config=config.hypotheses)
    timings["hypotheses"] = time.perf_counter() - t
    # every hypothesis as (obj, T_camera_object, clique size, model points (object frame), scene points (camera))
    proposals = [(h.obj, h.T_camera_object, len(h.clique),
                  library.objects[h.obj].features.points_object[matches.node[h.inliers]],
                  matches.points_camera[h.inliers], False) for h in hypotheses]
    geometric_counts = {}
    support_planes = []  # the large planes the PPF source removed (table, floor): object bases stand on them
    if config.geometric.mode != "off":
        from .geometric import GeometricLibrary, geometric_hypotheses

        t = time.perf_counter()
        if geometric is None or geometric.source != config.geometric.source:
            geometric = GeometricLibrary.build(library, config=config.geometric)
        if geometric.models:
            if config.geometric.source == "ppf":
                from .ppf import ppf_hypotheses

                shape_hypotheses, geometric_counts = ppf_hypotheses(segmentation, geometric.models,
                                                                    config=config.geometric.ppf)
                # the voting's own stages (scene restriction, neighbours, voting, clustering) beside the pipeline's
                timings.update({f"geometric_{k}": v for k, v in geometric_counts.pop("timings").items()})
                support_planes = geometric_counts.pop("planes_removed")
            else:
                shape_hypotheses, geometric_counts = geometric_hypotheses(segmentation, geometric.models,
                                                                          config=config.geometric)
            proposals += [(h.obj, h.T_camera_object, h.clique_size, h.model_points, h.scene_points, True)
                          for h in shape_hypotheses]
        timings["geometric"] = time.perf_counter() - t

    grid_points = segmentation.points_camera if segmentation.downsample == step else None
    if grid_points is None:
        from .segmentation import downsampled_points

        grid_points = downsampled_points(frame.depth_m, camera, step)
    grid_color = frame.color[::step, ::step]
    camera_grid = grid_camera(camera, step)

    t_refine = 0.0
    t_verify = 0.0
    candidates = []
    for obj, T_hypothesis, clique_size, node_points, observed, from_shape in proposals:
        model = library.objects[obj]

        def evaluate(T):
            verification = verify_pose(model, T, grid_points, grid_color, camera_grid, config=config.verification,
                                       noise=config.noise, near_m=config.refinement.surface_band_m)
            moved = geometry.transform_points(T, node_points)
            inliers = int(np.sum(np.linalg.norm(moved - observed, axis=1) < config.hypotheses.inlier_distance_m))
            return verification, inliers, score_of(verification, inliers)

        def evaluate_band(T, band_m):
            return verify_pose(model, T, grid_points, grid_color, camera_grid, config=config.verification,
                               noise=config.noise, near_m=band_m).near

        t = time.perf_counter()
        best = evaluate(T_hypothesis) + (T_hypothesis, None, None)
        t_verify += time.perf_counter() - t
        t = time.perf_counter()
        # shape hypotheses are coarser than feature ones: ICP starts with wider correspondences for them
        refinement = replace(config.refinement, max_correspondence_m=config.geometric.icp_correspondence_m) \
            if from_shape else config.refinement
        near = best[0].near
        if from_shape:
            near = evaluate_band(T_hypothesis, max(refinement.max_correspondence_m))
        T, fitness, rmse = refine_pose(model, T_hypothesis, grid_points[near], config=refinement)
        t_refine += time.perf_counter() - t
        if fitness is not None:
            t = time.perf_counter()
            refined = evaluate(T) + (T, fitness, rmse)
            t_verify += time.perf_counter() - t
            if refined[2] >= best[2]:  # ICP may slide along a symmetry or onto a neighbour: keep what verifies
                best = refined
        verification, feature_inliers, score, T, fitness, rmse = best
        boundary = normals_agree = gap = None
        if from_shape and config.geometric.source == "ppf":
            from ..render import mesh_depth
            from .ppf import boundary_support, normal_agreement, support_gap

            t = time.perf_counter()  # shape checks of the verification: timed with it
            model_depth, model_face = mesh_depth(model.render_mesh, camera_grid, T)
            boundary = boundary_support(model_depth, grid_points, tolerance_m=config.geometric.ppf.boundary_tolerance_m,
                                        planes=support_planes, plane_distance_m=config.geometric.ppf.plane_distance_m)
            normals_agree = normal_agreement(model.render_mesh, T, model_face, verification.mask,
                                             segmentation.normals_camera if segmentation.downsample == step
                                             else None, max_angle_deg=config.geometric.ppf.normal_tolerance_deg)
            gap = support_gap(geometry.transform_points(T, model.surface_points), support_planes)
            t_verify += time.perf_counter() - t
            floating = config.geometric.ppf.max_support_gap_m > 0 and gap is not None and \
                gap > config.geometric.ppf.max_support_gap_m
            if boundary < config.geometric.ppf.min_boundary_support or floating or \
                    (normals_agree is not None and normals_agree < config.geometric.ppf.min_normal_agreement):
                log.debug("PPF hypothesis %s at t=%s m: boundary support %.2f, normal agreement %s, support gap %s m, "
                          "rejected", model.name, np.round(T[:3, 3], 3), boundary, normals_agree, gap)
                continue
            # of two labels at one place, the one whose outline and surface orientation match wins the NMS; no colour
            # factor: shape hypotheses serve models whose appearance is unusable, and a mesh trained --from-mesh
            # without its texture carries generated colours (measured: with them, velvet recognize found nothing on
            # the YCB-Video demo frames where the same meshes without colours found 9 of 10)
            score = score_of(verification, feature_inliers, use_color=False) * boundary * \
                (1.0 if normals_agree is None else normals_agree)
            if score < config.geometric.ppf.min_score:
                continue
        evidence = Evidence(feature_inliers=feature_inliers, clique_size=clique_size,
                            depth_inlier_fraction=verification.inlier_fraction,
                            free_space_fraction=verification.free_fraction,
                            visible_fraction=verification.visible_fraction,
                            occluded_fraction=verification.occluded_fraction, visible_cells=verification.agree,
                            color_agreement=verification.color_agreement, icp_fitness=fitness, icp_rmse_m=rmse,
                            boundary_support=boundary, normal_agreement=normals_agree, support_gap_m=gap)
        log.debug("hypothesis %s at t=%s m: score %.3f %s", model.name, np.round(T[:3, 3], 3), score, evidence)
        # the FPFH source's gate; PPF detections are gated by their boundary support instead (an object's patches
        # run on into the table it stands on, where no depth jump separates them: measured, it rejected the
        # mustard bottle of YCB-Video frame 000004 at coverage 0.41)
        if from_shape and config.geometric.source == "fpfh" and segmentation.downsample == step:
            from .geometric import patch_coverage

            coverage = patch_coverage(verification.mask, segmentation.labels)
            log.debug("geometric hypothesis %s: patch coverage %.2f", model.name, coverage)
            if coverage < config.geometric.min_patch_coverage:
                continue
        if accepted(verification, feature_inliers, score, config.verification):
            candidates.append((score, obj, T, verification.mask, evidence, from_shape))
    t = time.perf_counter()
    shape_nms = config.geometric.mode != "off" and config.geometric.source == "ppf"  # between shape candidates only
    kept = suppress_duplicates(candidates, library.objects, iou=config.verification.nms_iou,
                               of_smaller=config.geometric.ppf.nms_overlap_of_smaller if shape_nms else None)
    t_verify += time.perf_counter() - t
    timings["refinement"] = t_refine
    timings["verification"] = t_verify
    detections = tuple(Detection(library.objects[obj].name, score, T, evidence, mask)
                       for score, obj, T, mask, evidence, _ in kept)
    timings["total"] = time.perf_counter() - t_start
    # CPU seconds of this process (all threads): on a machine with idle cores the wall time is about this or less,
    # so it measures the pipeline's cost independently of how busy the machine is
    timings["total_cpu"] = time.process_time() - cpu_start
    counts = {"patches": segmentation.n_patches, "features": len(keypoints), "matches": len(matches),
              "groups": hypothesis_counts["groups"], "hypotheses": len(proposals), "verified": len(candidates),
              "detections": len(detections),
              **{f"geometric_{k}": v for k, v in geometric_counts.items()}}
    if recorder.enabled:
        _log(recorder, frame, library, segmentation, keypoints.uv, matches, hypotheses, detections)
    return RecognitionResult(detections, timings, counts, frame.index)


def _log(recorder: Recorder, frame: RGBDFrame, library: ModelLibrary, segmentation: Segmentation, uv, matches,
         hypotheses, detections) -> None:
    T_world_camera = frame.T_world_camera if frame.T_world_camera is not None else np.eye(4)
    recorder.set_frame(frame.index)
    recorder.camera("world/cameras/scene", frame.camera, T_world_camera, color=frame.color, depth_m=frame.depth_m)
    recorder.image("scene/patches", _segmentation_image(segmentation))
    if len(matches):
        colors = np.array([[255, 80, 80], [80, 255, 80], [80, 80, 255], [255, 255, 0], [255, 0, 255],
                           [0, 255, 255]], np.uint8)[matches.obj % 6]
        recorder.points2d("world/cameras/scene/image/matches", uv[matches.feature], colors=colors,
                          labels=[library.objects[k].name for k in matches.obj])
    recorder.text("scene/hypotheses", "; ".join(
        f"{library.objects[h.obj].name}: clique {len(h.clique)}, inliers {len(h.inliers)}" for h in hypotheses))
    overlay = frame.color.copy()
    for detection in detections:
        mask = np.repeat(np.repeat(detection.mask, segmentation.downsample, 0), segmentation.downsample, 1)
        mask = mask[: overlay.shape[0], : overlay.shape[1]]
        overlay[mask] = (0.5 * overlay[mask] + [0, 127, 0]).astype(np.uint8)
        model = next(o for o in library.objects if o.name == detection.name)
        T_world_object = T_world_camera @ detection.T_camera_object
        recorder.log_object(detection.name, T_world_object=T_world_object, mesh=model.mesh)
        recorder.text(f"scene/detections/{detection.name}", f"score {detection.score:.3f}")
    recorder.image("scene/detections", overlay)
