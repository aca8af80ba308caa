"""Training: registered views of an object -> 3-D features in the object frame -> merged nodes -> feature graph."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from .. import geometry
from ..camera import PinholeCamera
from ..mesh import Mesh
from ..viz import NullRecorder, Recorder
from .config import TrainingConfig
from .features import detect_features, lift_keypoints, point_covariances
from .model import FeatureModel, RecognitionError

log = logging.getLogger(__name__)

__all__ = ["TrainingView", "object_pixels", "train_feature_model", "mesh_training_poses", "render_mesh_views",
           "scan_training_views", "load_textured_mesh"]

#: Training views need at least this many object pixels to contribute (a sliver at the image border teaches little).
_MIN_OBJECT_PIXELS = 200
#: Views of ``--from-mesh`` training are rendered with this camera (the Xtion/Kinect class of the paper).
_MESH_VIEW_CAMERA = PinholeCamera(640, 480, 570.3, 570.3, 319.5, 239.5)


@dataclass(frozen=True, eq=False)
class TrainingView:
    """One registered view of the object.

    Attributes:
        color: (H, W, 3) uint8 RGB.
        depth_m: (H, W) float depth in metres, 0 = none.
        camera: intrinsics.
        T_object_camera: (4, 4) the camera in the object frame (the pose the mesh was fused with).
        index: frame index in its recording (for reports).
    """

    color: np.ndarray
    depth_m: np.ndarray
    camera: PinholeCamera
    T_object_camera: np.ndarray
    index: int = 0


def object_pixels(mesh: Mesh, view: TrainingView, *, tolerance_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) bool pixels of ``view`` showing the object and the (H, W) model depth there.

    The stored mesh rendered at the view pose covers the object; a pixel counts when the measured depth
    agrees with the rendered one within ``tolerance_m`` (not hidden by something in front).
    """
    from ..render import mesh_depth

    model_depth, _ = mesh_depth(mesh, view.camera, geometry.invert(view.T_object_camera))
    measured = np.nan_to_num(np.asarray(view.depth_m, dtype=np.float64), nan=0.0)
    mask = (model_depth > 0) & (measured > 0) & (np.abs(measured - model_depth) < tolerance_m)
    return mask, model_depth


class _NodeBuilder:
    """Nodes fused across views (information-weighted positions, descriptor lists, view sets)."""

    def __init__(self, config: TrainingConfig, binary: bool):
        self.config = config
        self.binary = binary
        self.info_sum: list[np.ndarray] = []     # sum of inverse covariances (3, 3)
        self.info_point: list[np.ndarray] = []   # sum of inverse covariance @ point (3,)
        self.position: list[np.ndarray] = []
        self.descriptors: list[list[np.ndarray]] = []
        self.views: list[list[int]] = []

    def _descriptor_close(self, node: int, descriptor: np.ndarray) -> float:
        stored = np.stack(self.descriptors[node])
        if self.binary:
            d = np.unpackbits(np.bitwise_xor(stored, descriptor[None]), axis=1).sum(axis=1).min()
            return float(d) / self.config.merge_max_hamming_bits
        distance = float(np.linalg.norm(stored - descriptor[None], axis=1).min())
        return distance / self.config.merge_max_descriptor_distance

    def add_view(self, view_id: int, points: np.ndarray, covariances: np.ndarray, descriptors: np.ndarray) -> None:
        from scipy.spatial import cKDTree

        information = np.linalg.inv(covariances)
        tree = cKDTree(np.array(self.position)) if self.position else None
        taken: set[int] = set()
        for k in range(len(points)):
            best, best_ratio = -1, 1.0
            if tree is not None:
                for node in tree.query_ball_point(points[k], self.config.merge_radius_m):
                    if node in taken:
                        continue
                    ratio = self._descriptor_close(node, descriptors[k])
                    if ratio < best_ratio:
                        best, best_ratio = node, ratio
            if best < 0:
                self.info_sum.append(information[k].copy())
                self.info_point.append(information[k] @ points[k])
                self.position.append(points[k].copy())
                self.descriptors.append([descriptors[k]])
                self.views.append([view_id])
                taken.add(len(self.position) - 1)
                continue
            taken.add(best)
            self.info_sum[best] += information[k]
            self.info_point[best] += information[k] @ points[k]
            self.position[best] = np.linalg.solve(self.info_sum[best], self.info_point[best])
            if len(self.descriptors[best]) < self.config.max_descriptors_per_node:
                self.descriptors[best].append(descriptors[k])
            self.views[best].append(view_id)


def _visible_in_views(points: np.ndarray, renders: list, tolerance_m: float) -> np.ndarray:
    """(N, V) bool: node n lies on the surface the model shows in view v (inside the image, at the rendered
    depth there), whether or not its keypoint was detected in that view."""
    visible = np.zeros((len(points), len(renders)), dtype=bool)
    for v, (camera, T_object_camera, model_depth) in enumerate(renders):
        points_camera = geometry.transform_points(geometry.invert(T_object_camera), points)
        uv, z = camera.project(points_camera)
        inside = np.isfinite(uv).all(axis=1) & (z > 0)
        col = np.clip(np.rint(uv[:, 0]), 0, camera.width - 1).astype(np.int64)
        row = np.clip(np.rint(uv[:, 1]), 0, camera.height - 1).astype(np.int64)
        inside &= (uv[:, 0] > -0.5) & (uv[:, 0] < camera.width - 0.5) & (uv[:, 1] > -0.5) & \
            (uv[:, 1] < camera.height - 0.5)
        rendered = np.where(inside, model_depth[row, col], 0.0)
        visible[:, v] = inside & (rendered > 0) & (np.abs(rendered - z) < tolerance_m)
    return visible


def _graph_edges(points: np.ndarray, views: list[list[int]], radius_m: float,
                 visible: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Edges between nodes closer than ``radius_m`` that are seen together in a training view: both detected
    there, or (``visible``, (N, V)) both on the surface the view shows."""
    from scipy.spatial import cKDTree

    if len(points) < 2:
        return np.zeros((0, 2), np.int32), np.zeros(0, np.float32)
    pairs = cKDTree(points).query_pairs(radius_m, output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros((0, 2), np.int32), np.zeros(0, np.float32)
    n_views = max(max(v) for v in views) + 1
    seen = np.zeros((len(points), n_views), dtype=bool)
    for node, node_views in enumerate(views):
        seen[node, node_views] = True
    if visible is not None:
        seen |= visible[:, :n_views]
    together = (seen[pairs[:, 0]] & seen[pairs[:, 1]]).any(axis=1)
    pairs = np.sort(pairs[together], axis=1)
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    pairs = pairs[order].astype(np.int32)
    lengths = np.linalg.norm(points[pairs[:, 0]] - points[pairs[:, 1]], axis=1).astype(np.float32)
    return pairs, lengths


def train_feature_model(name: str, mesh: Mesh, views: list[TrainingView], *,
                        config: TrainingConfig = TrainingConfig(), recorder: Recorder = NullRecorder()
                        ) -> FeatureModel:
    """The feature graph of object ``name`` (``mesh`` in the object frame) from its registered ``views``.

    Per view: keypoints on the object's pixels (:func:`object_pixels`), lifted with the measured depth
    into the object frame with a covariance from the depth noise model; merged across views into nodes
    (nearby and similar descriptors); edges between nearby nodes seen together: both on the surface one view
    shows (a keypoint is often detected in one view only, so co-detection alone would miss most pairs).
    Raises RecognitionError when no view shows enough of the object or no feature was found.
    """
    from ..tsdf.cleanup import decimate

    started = time.perf_counter()
    render_mesh = decimate(mesh, target_faces=config.render_faces)
    builder = _NodeBuilder(config, binary=config.features.detector == "orb")
    used = 0
    features_total = 0
    renders = []  # (camera, T_object_camera, rendered model depth) of every used view, for co-visibility
    for view in views:
        mask, model_depth = object_pixels(render_mesh, view, tolerance_m=config.object_depth_tolerance_m)
        if mask.sum() < _MIN_OBJECT_PIXELS:
            log.debug("%s: view %d shows %d object pixels, skipped", name, view.index, int(mask.sum()))
            continue
        keypoints = detect_features(view.color, config=config.features, mask=mask)
        if len(keypoints) == 0:
            continue
        points_camera, valid = lift_keypoints(keypoints.uv, np.where(mask, view.depth_m, 0.0), view.camera)
        if not valid.any():
            continue
        keypoints = keypoints.subset(valid)
        points_camera = points_camera[valid]
        covariances_camera = point_covariances(points_camera, view.camera, config.noise)
        R = view.T_object_camera[:3, :3]
        points_object = geometry.transform_points(view.T_object_camera, points_camera)
        covariances_object = R[None] @ covariances_camera @ R.T[None]
        builder.add_view(used, points_object, covariances_object, keypoints.descriptors)
        renders.append((view.camera, np.asarray(view.T_object_camera), model_depth.astype(np.float32)))
        if recorder.enabled:
            recorder.set_frame(view.index)
            recorder.points2d(f"train/{name}/image/keypoints", keypoints.uv)
        used += 1
        features_total += len(keypoints)
    if used == 0 or not builder.position:
        raise RecognitionError(
            f"{name}: no training view shows the object with features ({len(views)} views; each needs "
            f">= {_MIN_OBJECT_PIXELS} object pixels whose depth agrees with the mesh within "
            f"{config.object_depth_tolerance_m} m); check the scan's views and poses")
    counts = np.array([len(v) for v in builder.views], dtype=np.int32)
    keep = np.argsort(-counts, kind="stable")[: config.max_nodes]
    keep.sort()
    points = np.array(builder.position)[keep]
    covariances = np.linalg.inv(np.array(builder.info_sum)[keep]).astype(np.float32)
    views_kept = [builder.views[i] for i in keep]
    descriptors, descriptor_node = [], []
    for new, old in enumerate(keep):
        descriptors.extend(builder.descriptors[old])
        descriptor_node.extend([new] * len(builder.descriptors[old]))
    visible = _visible_in_views(points, renders, config.object_depth_tolerance_m)
    edges, lengths = _graph_edges(points, views_kept, config.edge_radius_m, visible)
    model = FeatureModel(
        name=name, detector=config.features.detector, points_object=points, covariances=covariances,
        view_counts=counts[keep], descriptors=np.ascontiguousarray(np.stack(descriptors)),
        descriptor_node=np.array(descriptor_node, dtype=np.int32), edges=edges, edge_lengths_m=lengths,
        n_views=used, info={"views_offered": len(views), "features_lifted": features_total,
                            "seconds": time.perf_counter() - started})
    log.info("%s: %d nodes (%d descriptors, %d edges) from %d views in %.1f s", name, model.n_nodes,
             len(model.descriptors), len(edges), used, model.info["seconds"])
    if recorder.enabled:
        recorder.points(f"world/objects/{name}/features", points, colors=[255, 200, 0], radii=0.002, static=True)
    return model


def mesh_training_poses(mesh: Mesh, *, config: TrainingConfig = TrainingConfig()) -> list[np.ndarray]:
    """``T_object_camera`` of the rendered training views: rings of cameras around the object's centre."""
    lo, hi = mesh.bounds()
    centre = (lo + hi) / 2
    poses = []
    rings = config.mesh_view_elevations_deg
    per_ring = max(1, int(np.ceil(config.mesh_views / len(rings))))
    for r, elevation in enumerate(np.radians(rings)):
        for k in range(per_ring):
            azimuth = 2 * np.pi * (k + 0.5 * (r % 2)) / per_ring
            direction = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                                  np.sin(elevation)])
            poses.append(geometry.look_at(centre + config.mesh_view_distance_m * direction, centre))
    return poses[: config.mesh_views]


def render_mesh_views(mesh: Mesh, texture, *, config: TrainingConfig = TrainingConfig(),
                      camera: PinholeCamera = _MESH_VIEW_CAMERA) -> list[TrainingView]:
    """Training views of a textured mesh rendered with the project's rasteriser (``--from-mesh``).

    ``texture`` is a :class:`velvet.render.scene.Texture` of ``mesh``'s faces.
    """
    from ..render.scene import Surface, build_scene, render

    scene = build_scene([Surface(mesh.vertices, mesh.faces, texture, label=1)], [np.eye(4)])
    views = []
    for index, T_object_camera in enumerate(mesh_training_poses(mesh, config=config)):
        frame = render(scene, camera, T_object_camera)
        color = np.clip(np.rint(frame.color), 0, 255).astype(np.uint8)
        views.append(TrainingView(color, frame.depth_m.astype(np.float32), camera, T_object_camera, index))
    return views


def scan_training_views(dataset, scan_views) -> list[TrainingView]:
    """TrainingViews of the stored scan views (``db.scan_views(name)``: frame index + T_object_camera) of
    an open recorded ``dataset`` (the scan's ``ScanRecord.dataset``)."""
    views = []
    for view in scan_views:
        frame = dataset[view.frame_index]
        views.append(TrainingView(frame.color, frame.depth_m, frame.camera, np.asarray(view.T_object_camera),
                                  view.frame_index))
    return views


def load_textured_mesh(path) -> tuple[Mesh, object, bool]:
    """A mesh file (OBJ/PLY/glTF, metres) and a :class:`velvet.render.scene.Texture` for it, in the file's
    own frame (glTF files are turned Z-up as in :func:`velvet.datasets.synth.load_mesh_object`).

    The file's own texture is used where it has one (UV-mapped image); otherwise a printed-label texture
    is generated (then the model recognises renders of itself, not the real object: say so to the user).
    Returns (mesh, texture, used_file_texture).
    """
    from pathlib import Path

    import trimesh

    from ..datasets.synth.objects import load_mesh_object
    from ..errors import DatasetError
    from ..render.scene import Texture

    path = Path(path)
    mesh_generated, texture_generated = load_mesh_object(path)
    try:
        tm = trimesh.load(str(path), force="mesh")
    except Exception as error:  # trimesh raises many types for bad files
        raise DatasetError(f"{path}: cannot be read as a mesh ({error})") from None
    vertices = np.asarray(tm.vertices, dtype=np.float64)
    if path.suffix.lower() in (".gltf", ".glb"):
        vertices = np.stack([vertices[:, 0], -vertices[:, 2], vertices[:, 1]], axis=1)
    faces = np.asarray(tm.faces, dtype=np.int64)
    visual = getattr(tm, "visual", None)
    image = getattr(getattr(visual, "material", None), "image", None)
    if image is None:
        image = getattr(getattr(visual, "material", None), "baseColorTexture", None)
    uv = getattr(visual, "uv", None)
    if image is not None and uv is not None and len(uv) == len(vertices):
        image = np.asarray(image.convert("RGB"), dtype=np.uint8)
        h, w = image.shape[:2]
        corner_uv = np.asarray(uv, dtype=np.float64)[faces]
        texels = np.stack([corner_uv[..., 0] * w - 0.5, (1.0 - corner_uv[..., 1]) * h - 0.5], axis=-1) % [w, h]
        normals = np.asarray(trimesh.Trimesh(vertices, faces, process=False).vertex_normals)[faces]
        rows = np.clip(np.rint(texels[..., 1]).astype(int), 0, h - 1)
        cols = np.clip(np.rint(texels[..., 0]).astype(int), 0, w - 1)
        sums = np.zeros((len(vertices), 3))
        np.add.at(sums, faces.reshape(-1), image[rows, cols].reshape(-1, 3).astype(np.float64))
        counts = np.bincount(faces.reshape(-1), minlength=len(vertices))
        colors = np.round(sums / np.maximum(counts, 1)[:, None]).astype(np.uint8)
        return Mesh(vertices, faces, colors), Texture(image, texels, normals), True
    # the generated texture is placed on the re-centred copy; move that copy back into the file's frame
    lo, hi = vertices.min(0), vertices.max(0)
    offset = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    mesh = Mesh(mesh_generated.vertices + offset, mesh_generated.faces, mesh_generated.vertex_colors)
    return mesh, texture_generated, False
