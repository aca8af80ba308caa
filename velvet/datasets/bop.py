"""BOP scenes (Benchmark for 6D Object Pose Estimation): read, write, convert to the project format.

Layout of one scene (the "BOP-scenewise" format of the BOP toolkit)::

    SCENE/                      e.g. DATASET/test/000001
      scene_camera.json   {"<im_id>": {"cam_K": [9, row-major], "depth_scale": mm per stored unit,
                                        "cam_R_w2c": [9] (optional), "cam_t_w2c": [3] mm (optional)}}
      scene_gt.json       {"<im_id>": [{"obj_id": int, "cam_R_m2c": [9, row-major], "cam_t_m2c": [3] mm}, ...]}
      scene_gt_info.json  {"<im_id>": [{"bbox_obj": [x, y, w, h], "bbox_visib": [...], "px_count_all",
                                         "px_count_valid", "px_count_visib", "visib_fract"}, ...]}
      rgb/000000.png      8-bit colour (PNG or JPEG; "gray/" for grey-level datasets)
      depth/000000.png    16-bit; depth_mm = stored * depth_scale (per image)
      mask/000000_000000.png, mask_visib/000000_000000.png   (optional) silhouettes per annotation
    DATASET/models/
      obj_000001.ply      the object model in millimetres, in its own frame
      models_info.json    {"<obj_id>": {"diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z"}} (mm)

Units: BOP keeps millimetres (translations, models, depth after scaling); everything this module
returns or accepts in Python is SI (metres) with the project's naming: ``cam_R_m2c, cam_t_m2c`` is
``T_camera_object`` and ``cam_R_w2c, cam_t_w2c`` is ``T_camera_world``.

Writing is atomic: a scene (or a models folder) is built in a hidden temporary folder beside its
destination and renamed into place, so an error never leaves half a scene.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Mapping, Sequence

import cv2
import numpy as np

from .. import geometry
from ..camera import PinholeCamera, RGBDFrame
from ..errors import DatasetError
from ..fileio import atomic_write_json, atomic_write_text
from ..mesh import Mesh
from ..progress import track
from .recorded import (DEPTH_PLAUSIBLE_RANGE_M, DatasetWriter, publish_folder, read_color_image, stage_folder,
                       write_tum_trajectory)

log = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_BOP_DEPTH_SCALE_MM",
    "BopGtInfo",
    "BopObjectPose",
    "BopModelInfo",
    "BopScene",
    "BopSceneWriter",
    "write_bop_scene",
    "read_bop_scene",
    "write_bop_models",
    "read_bop_models_info",
    "read_bop_model",
    "write_bop_camera",
    "read_bop_camera",
    "gt_info_from_masks",
    "convert_bop_scene",
    "BopResult",
    "BOP_RESULTS_HEADER",
    "write_bop_results",
    "read_bop_results",
    "UNKNOWN_TIME_S",
]

#: Depth unit the writer stores by default: 0.1 mm per stored unit (as BOP's YCB-V and T-LESS do):
#: 0.05 mm quantisation and a range up to 6.55 m, enough for table-top scenes.
DEFAULT_BOP_DEPTH_SCALE_MM = 0.1
MM_PER_M = 1000.0
#: BOP's value for an empty bounding box (an annotation with no visible pixel).
EMPTY_BBOX = (-1, -1, -1, -1)
#: depth_scale values (mm per stored unit) found in BOP datasets, tried when a unit looks wrong.
_COMMON_BOP_DEPTH_SCALES_MM = (1.0, 0.1, 0.2, 0.5, 10.0)
#: Intrinsics of two images of a scene count as "the same camera" within this many pixels
#: (JSON round trips of float K entries).
_K_TOLERANCE_PX = 1e-6
_COLOR_FOLDERS = ("rgb", "gray")
_AxisOffset = tuple[Sequence[float], Sequence[float]]  # a continuous symmetry: axis (3,), offset (3,) metres
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff")


@dataclass(frozen=True)
class BopGtInfo:
    """Visibility statistics of one annotation (scene_gt_info.json).

    Attributes:
        bbox_obj: (x, y, width, height) pixels of the full silhouette; (-1, -1, -1, -1) when empty.
        bbox_visib: the same for the visible part.
        px_count_all: pixels in the full (unoccluded) silhouette.
        px_count_valid: silhouette pixels with a valid (non-zero) depth measurement.
        px_count_visib: pixels of the visible part.
        visib_fract: px_count_visib / px_count_all (0 when the silhouette is empty).
    """

    bbox_obj: tuple[int, int, int, int]
    bbox_visib: tuple[int, int, int, int]
    px_count_all: int
    px_count_valid: int
    px_count_visib: int
    visib_fract: float

    def to_dict(self) -> dict:
        return {"bbox_obj": list(self.bbox_obj), "bbox_visib": list(self.bbox_visib),
                "px_count_all": int(self.px_count_all), "px_count_valid": int(self.px_count_valid),
                "px_count_visib": int(self.px_count_visib), "visib_fract": float(self.visib_fract)}

    @classmethod
    def from_dict(cls, data: dict, *, source: str) -> "BopGtInfo":
        try:
            return cls(tuple(int(v) for v in data["bbox_obj"]), tuple(int(v) for v in data["bbox_visib"]),
                       int(data["px_count_all"]), int(data["px_count_valid"]), int(data["px_count_visib"]),
                       float(data["visib_fract"]))
        except (KeyError, TypeError, ValueError) as error:
            raise DatasetError(f"{source}: malformed scene_gt_info entry ({error!r}); expected bbox_obj, "
                               "bbox_visib, px_count_all, px_count_valid, px_count_visib, visib_fract") from None


@dataclass(frozen=True, eq=False)
class BopObjectPose:
    """One annotated object instance in one image (an entry of scene_gt.json).

    Attributes:
        obj_id: BOP object id (models/obj_<obj_id:06d>.ply).
        T_camera_object: (4, 4) float64 pose of the model frame in the camera frame, metres.
        mask: (H, W) bool full silhouette (ignoring occlusion), or None.
        mask_visib: (H, W) bool visible part of the silhouette, or None.
        info: visibility statistics; computed from the masks when writing if None and masks are given.
    """

    obj_id: int
    T_camera_object: np.ndarray
    mask: np.ndarray | None = None
    mask_visib: np.ndarray | None = None
    info: BopGtInfo | None = None


@dataclass(frozen=True)
class BopModelInfo:
    """Size of an object model (models_info.json), converted to metres.

    Attributes:
        obj_id: BOP object id.
        diameter_m: largest distance between two model vertices, metres.
        min_m: (3,) minimum corner of the axis-aligned bounding box, model frame, metres.
        size_m: (3,) extent of that box, metres.
        symmetries_continuous: (axis (3,), offset (3,) metres) pairs: the model looks the same rotated by
            any angle about that axis through that point (e.g. a can about its z axis).
        symmetries_discrete: (4, 4) T_object_object transforms (metres) that leave the model's look unchanged.
    """

    obj_id: int
    diameter_m: float
    min_m: tuple[float, float, float]
    size_m: tuple[float, float, float]
    symmetries_continuous: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = ()
    symmetries_discrete: tuple[np.ndarray, ...] = ()


@dataclass(frozen=True, eq=False)
class BopImage:
    """Everything scene_camera/scene_gt/scene_gt_info say about one image (no pixels).

    Attributes:
        image_id: BOP image id (file stem as an integer).
        camera: intrinsics (width/height from the image file).
        depth_scale_mm: millimetres per stored depth unit.
        T_camera_world: (4, 4) metres, or None when scene_camera.json has no cam_R_w2c/cam_t_w2c.
        objects: annotations in scene_gt.json order (without masks).
    """

    image_id: int
    camera: PinholeCamera
    depth_scale_mm: float
    T_camera_world: np.ndarray | None
    objects: tuple[BopObjectPose, ...] = field(default_factory=tuple)


# --------------------------------------------------------------------------------------------- helpers


def _pose_to_bop(T_camera_x: np.ndarray) -> tuple[list[float], list[float]]:
    """(R row-major 9 values, t in mm) of a transform in metres."""
    T = np.asarray(T_camera_x, dtype=np.float64)
    if T.shape != (4, 4) or not geometry.is_transform(T, atol=1e-5):
        raise DatasetError(f"pose must be a (4, 4) rigid transform, got {T.shape} {T if T.size <= 16 else ''}")
    return [float(v) for v in T[:3, :3].reshape(9)], [float(v) for v in T[:3, 3] * MM_PER_M]


def _pose_from_bop(R: Sequence[float], t_mm: Sequence[float], *, source: str) -> np.ndarray:
    try:
        R_arr = np.asarray(R, dtype=np.float64).reshape(3, 3)
        t_arr = np.asarray(t_mm, dtype=np.float64).reshape(3)
    except (TypeError, ValueError):
        raise DatasetError(f"{source}: a rotation needs 9 numbers (row-major) and a translation 3 (mm)") from None
    T = geometry.make_transform(R_arr, t_arr / MM_PER_M)
    if not geometry.is_transform(T, atol=1e-4):
        raise DatasetError(f"{source}: rotation is not orthonormal with det +1 (is it column-major?)")
    return T


def _bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return EMPTY_BBOX
    x0, y0 = int(xs.min()), int(ys.min())
    return (x0, y0, int(xs.max()) - x0 + 1, int(ys.max()) - y0 + 1)


def gt_info_from_masks(mask: np.ndarray, mask_visib: np.ndarray, depth_m: np.ndarray) -> BopGtInfo:
    """scene_gt_info statistics from a full silhouette, its visible part and the depth image (metres)."""
    mask = np.asarray(mask, dtype=bool)
    mask_visib = np.asarray(mask_visib, dtype=bool)
    depth = np.asarray(depth_m)
    valid = np.isfinite(depth) & (depth > 0)
    n_all = int(mask.sum())
    n_visib = int(mask_visib.sum())
    return BopGtInfo(_bbox(mask), _bbox(mask_visib), n_all, int((mask & valid).sum()), n_visib,
                     n_visib / n_all if n_all else 0.0)


def _load_json(path: Path):
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    except json.JSONDecodeError as error:
        raise DatasetError(f"{path}: not valid JSON ({error})") from None


def _check_depth_unit(raw: np.ndarray, depth_scale_mm: float, *, source: str) -> None:
    """DatasetError when depth_scale (mm per unit) makes the median depth implausible; suggests one that fits."""
    valid = raw[raw > 0]
    if valid.size == 0:
        return
    median_raw = float(np.median(valid))
    median_m = median_raw * depth_scale_mm / MM_PER_M
    low, high = DEPTH_PLAUSIBLE_RANGE_M
    if low <= median_m <= high:
        return
    fits = sorted(s for s in _COMMON_BOP_DEPTH_SCALES_MM if 0.3 <= median_raw * s / MM_PER_M <= 5.0)
    hint = ("depth_scale " + " or ".join(f"{s:g} (median {median_raw * s / MM_PER_M:.2f} m)" for s in fits)
            + " mm per unit would fit" if fits else "check the depth unit of the recording")
    raise DatasetError(f"{source}: depth_scale {depth_scale_mm:g} mm per unit gives a median depth of "
                       f"{median_m:.3g} m, outside the plausible {low}-{high} m; {hint}. "
                       "Fix depth_scale in scene_camera.json.")


# ---------------------------------------------------------------------------------------------- writing


class BopSceneWriter:
    """Write one BOP scene frame by frame, all or nothing.

    Frames go into a hidden temporary folder beside ``scene_dir``; leaving the ``with`` block
    without an exception (or :meth:`commit`) writes the JSON files and renames the folder into
    place; an exception removes it. An existing scene is replaced only with ``overwrite``.

    Example::

        with BopSceneWriter(out / "test" / "000001", camera) as writer:
            writer.add(color, depth_m, objects=[BopObjectPose(1, T_camera_object, mask, mask_visib)],
                       T_camera_world=T_camera_world)

    Args:
        scene_dir: destination scene folder.
        camera: default intrinsics of every image (a frame may pass its own).
        depth_scale_mm: millimetres per stored depth unit (BOP's per-image depth_scale).
        overwrite: replace an existing scene.
    """

    def __init__(self, scene_dir: str | Path, camera: PinholeCamera, *,
                 depth_scale_mm: float = DEFAULT_BOP_DEPTH_SCALE_MM, overwrite: bool = False) -> None:
        if not depth_scale_mm > 0:
            raise DatasetError(f"depth_scale_mm must be positive, got {depth_scale_mm}")
        self.scene_dir = Path(scene_dir)
        self.camera = camera
        self.depth_scale_mm = float(depth_scale_mm)
        self.staging = stage_folder(self.scene_dir, overwrite)
        for sub in ("rgb", "depth"):
            (self.staging / sub).mkdir()
        self._scene_camera: dict[str, dict] = {}
        self._scene_gt: dict[str, list] = {}
        self._scene_gt_info: dict[str, list] = {}
        self._info_complete = True
        self._committed = False

    def __enter__(self) -> "BopSceneWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()

    def __len__(self) -> int:
        return len(self._scene_camera)

    def add(self, color: np.ndarray, depth_m: np.ndarray, *, objects: Iterable[BopObjectPose] = (),
            image_id: int | None = None, camera: PinholeCamera | None = None,
            T_camera_world: np.ndarray | None = None) -> int:
        """Add one image: (H, W, 3) uint8 RGB, (H, W) depth in metres (0/NaN = none), its annotations.

        ``image_id`` defaults to the next free integer; ``T_camera_world`` (4, 4, metres) is stored
        as cam_R_w2c/cam_t_w2c. Returns the image id.
        """
        camera = camera or self.camera
        image_id = len(self) if image_id is None else int(image_id)
        key = str(image_id)
        if key in self._scene_camera:
            raise DatasetError(f"{self.scene_dir}: image id {image_id} added twice")
        color = np.asarray(color)
        depth_m = np.asarray(depth_m)
        if color.dtype != np.uint8 or color.ndim != 3 or color.shape[2] != 3:
            raise DatasetError(f"image {image_id}: colour must be (H, W, 3) uint8, got {color.shape} {color.dtype}")
        if color.shape[:2] != camera.shape or depth_m.shape != camera.shape:
            raise DatasetError(f"image {image_id}: colour {color.shape[:2]} / depth {depth_m.shape} differ from "
                               f"the camera's {camera.shape}")
        depth_mm = np.nan_to_num(np.asarray(depth_m, dtype=np.float64), nan=0.0) * MM_PER_M
        stored = np.round(np.clip(depth_mm, 0.0, None) / self.depth_scale_mm)
        if stored.max(initial=0.0) > np.iinfo(np.uint16).max:
            raise DatasetError(f"image {image_id}: depth up to {depth_mm.max() / MM_PER_M:.2f} m does not fit 16 bits "
                               f"at depth_scale {self.depth_scale_mm:g} mm; use a larger depth_scale_mm")
        name = f"{image_id:06d}.png"
        if not cv2.imwrite(str(self.staging / "rgb" / name), cv2.cvtColor(color, cv2.COLOR_RGB2BGR)):
            raise DatasetError(f"{self.staging / 'rgb' / name}: could not be written")
        if not cv2.imwrite(str(self.staging / "depth" / name), stored.astype(np.uint16)):
            raise DatasetError(f"{self.staging / 'depth' / name}: could not be written")

        entry: dict = {"cam_K": [float(v) for v in camera.K.reshape(9)], "depth_scale": self.depth_scale_mm}
        if T_camera_world is not None:
            entry["cam_R_w2c"], entry["cam_t_w2c"] = _pose_to_bop(T_camera_world)
        gts, infos = [], []
        for index, obj in enumerate(objects):
            R, t = _pose_to_bop(obj.T_camera_object)
            gts.append({"obj_id": int(obj.obj_id), "cam_R_m2c": R, "cam_t_m2c": t})
            info = obj.info
            for kind, mask in (("mask", obj.mask), ("mask_visib", obj.mask_visib)):
                if mask is None:
                    continue
                mask = np.asarray(mask)
                if mask.shape != camera.shape:
                    raise DatasetError(f"image {image_id}, object {index}: {kind} has shape {mask.shape}, "
                                       f"the image {camera.shape}")
                folder = self.staging / kind
                folder.mkdir(exist_ok=True)
                cv2.imwrite(str(folder / f"{image_id:06d}_{index:06d}.png"), (mask > 0).astype(np.uint8) * 255)
            if info is None and obj.mask is not None and obj.mask_visib is not None:
                info = gt_info_from_masks(obj.mask, obj.mask_visib, depth_m)
            if info is None:
                self._info_complete = False
            else:
                infos.append(info.to_dict())
        self._scene_camera[key] = entry
        self._scene_gt[key] = gts
        self._scene_gt_info[key] = infos
        return image_id

    def commit(self) -> Path:
        """Write scene_camera.json, scene_gt.json (and scene_gt_info.json) and move the scene into place."""
        if self._committed:
            return self.scene_dir
        if len(self) == 0:
            self.abort()
            raise DatasetError(f"{self.scene_dir}: no images were added; nothing written")
        order = lambda d: {k: d[k] for k in sorted(d, key=int)}  # noqa: E731
        atomic_write_json(self.staging / "scene_camera.json", order(self._scene_camera))
        atomic_write_json(self.staging / "scene_gt.json", order(self._scene_gt))
        if self._info_complete:
            atomic_write_json(self.staging / "scene_gt_info.json", order(self._scene_gt_info))
        else:
            log.warning("%s: some annotations have neither masks nor info; scene_gt_info.json not written",
                        self.scene_dir)
        publish_folder(self.staging, self.scene_dir)
        self._committed = True
        return self.scene_dir

    def abort(self) -> None:
        shutil.rmtree(self.staging, ignore_errors=True)


def write_bop_scene(scene_dir: str | Path, camera: PinholeCamera,
                    frames: Iterable[tuple[np.ndarray, np.ndarray]],
                    gts: Iterable[Sequence[BopObjectPose]] | None = None, *,
                    T_camera_world: Iterable[np.ndarray] | None = None,
                    depth_scale_mm: float = DEFAULT_BOP_DEPTH_SCALE_MM, overwrite: bool = False) -> Path:
    """Write a whole BOP scene at once (see :class:`BopSceneWriter` to stream frames).

    Args:
        scene_dir: destination scene folder (e.g. DATASET/test/000001).
        camera: intrinsics of every image.
        frames: (color (H, W, 3) uint8 RGB, depth (H, W) metres) per image; ids 0, 1, ...
        gts: per image, its annotations (T_camera_object in metres, optional masks).
        T_camera_world: per image, the (4, 4) camera pose (metres), or None.
        depth_scale_mm: millimetres per stored depth unit.
        overwrite: replace an existing scene.
    Returns:
        the scene folder.
    """
    frames = list(frames)
    gts = [()] * len(frames) if gts is None else list(gts)
    poses = [None] * len(frames) if T_camera_world is None else list(T_camera_world)
    if not (len(gts) == len(poses) == len(frames)):
        raise DatasetError(f"{scene_dir}: {len(frames)} frames but {len(gts)} annotation lists and "
                           f"{len(poses)} camera poses; give one per frame")
    with BopSceneWriter(scene_dir, camera, depth_scale_mm=depth_scale_mm, overwrite=overwrite) as writer:
        for (color, depth_m), objects, pose in zip(frames, gts, poses):
            writer.add(color, depth_m, objects=objects, T_camera_world=pose)
    return Path(scene_dir)


def write_bop_camera(dataset_dir: str | Path, camera: PinholeCamera, *,
                     depth_scale_mm: float = DEFAULT_BOP_DEPTH_SCALE_MM) -> Path:
    """Write the dataset-level camera.json of a BOP dataset (fx, fy, cx, cy, width, height, depth_scale)."""
    return atomic_write_json(Path(dataset_dir) / "camera.json",
                             {"cx": camera.cx, "cy": camera.cy, "depth_scale": float(depth_scale_mm),
                              "fx": camera.fx, "fy": camera.fy, "height": camera.height, "width": camera.width})


def read_bop_camera(dataset_dir: str | Path) -> tuple[PinholeCamera, float]:
    """The dataset-level camera.json of a BOP dataset -> (camera, depth_scale in mm per stored unit)."""
    path = Path(dataset_dir) / "camera.json"
    data = _load_json(path)
    try:
        camera = PinholeCamera(int(data["width"]), int(data["height"]), float(data["fx"]), float(data["fy"]),
                               float(data["cx"]), float(data["cy"]))
        return camera, float(data.get("depth_scale", 1.0))
    except KeyError as error:
        raise DatasetError(f"{path}: missing {error} (a BOP camera.json has width, height, fx, fy, cx, cy, "
                           "depth_scale)") from None
    except (TypeError, ValueError) as error:
        raise DatasetError(f"{path}: {error}") from None


def write_bop_models(models_dir: str | Path, meshes: Mapping[int, Mesh], *,
                     symmetries_continuous: Mapping[int, Sequence[_AxisOffset]] | None = None,
                     symmetries_discrete: Mapping[int, Sequence[np.ndarray]] | None = None,
                     overwrite: bool = False) -> Path:
    """Write object models (meshes in metres) as models/obj_<id:06d>.ply in millimetres + models_info.json.

    ``symmetries_continuous[obj_id]``: (axis, offset in metres) pairs; ``symmetries_discrete[obj_id]``:
    (4, 4) T_object_object in metres; both stored as BOP does (offsets/translations in mm, matrices
    as 16 row-major values), for symmetry-aware pose errors. The folder is written atomically.
    Returns it.
    """
    symmetries_continuous = symmetries_continuous or {}
    symmetries_discrete = symmetries_discrete or {}
    models_dir = Path(models_dir)
    if not meshes:
        raise DatasetError(f"{models_dir}: no meshes given; nothing written")
    staging = stage_folder(models_dir, overwrite)
    try:
        info = {}
        for obj_id in sorted(meshes):
            mesh = meshes[obj_id]
            if int(obj_id) < 1:
                raise DatasetError(f"{models_dir}: BOP object ids start at 1, got {obj_id}")
            if len(mesh.vertices) == 0:
                raise DatasetError(f"{models_dir}: mesh of object {obj_id} has no vertices")
            mesh_mm = Mesh(mesh.vertices * MM_PER_M, mesh.faces, mesh.vertex_colors)
            (staging / f"obj_{int(obj_id):06d}.ply").write_bytes(mesh_mm.to_ply_bytes())
            low, high = mesh_mm.bounds()
            size = high - low
            entry = {"diameter": mesh_mm.diameter(), "min_x": low[0], "min_y": low[1], "min_z": low[2],
                     "size_x": size[0], "size_y": size[1], "size_z": size[2]}
            continuous = []
            for axis, offset_m in symmetries_continuous.get(obj_id, ()):
                axis = np.asarray(axis, dtype=np.float64).reshape(3)
                if not np.linalg.norm(axis) > 0:
                    raise DatasetError(f"{models_dir}: object {obj_id}: a symmetry axis must not be zero")
                continuous.append({"axis": (axis / np.linalg.norm(axis)).tolist(),
                                   "offset": (np.asarray(offset_m, dtype=np.float64).reshape(3) * MM_PER_M).tolist()})
            discrete = []
            for T in symmetries_discrete.get(obj_id, ()):
                R, t_mm = _pose_to_bop(T)
                discrete.append(R[:3] + [t_mm[0]] + R[3:6] + [t_mm[1]] + R[6:] + [t_mm[2], 0.0, 0.0, 0.0, 1.0])
            if continuous:
                entry["symmetries_continuous"] = continuous
            if discrete:
                entry["symmetries_discrete"] = discrete
            info[str(int(obj_id))] = entry
        atomic_write_json(staging / "models_info.json", info)
        publish_folder(staging, models_dir)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return models_dir


# ---------------------------------------------------------------------------------------------- reading


def read_bop_models_info(models_dir: str | Path) -> dict[int, BopModelInfo]:
    """models_info.json of a BOP models folder, in metres, keyed by object id."""
    path = Path(models_dir) / "models_info.json"
    data = _load_json(path)
    out = {}
    for key, entry in data.items():
        try:
            continuous = tuple(
                (tuple(float(v) for v in sym["axis"]), tuple(float(v) / MM_PER_M for v in sym["offset"]))
                for sym in entry.get("symmetries_continuous", []))
            discrete = []
            for values in entry.get("symmetries_discrete", []):
                T = np.asarray(values, dtype=np.float64).reshape(4, 4).copy()
                T[:3, 3] /= MM_PER_M
                discrete.append(T)
            out[int(key)] = BopModelInfo(
                int(key), float(entry["diameter"]) / MM_PER_M,
                tuple(float(entry[f"min_{a}"]) / MM_PER_M for a in "xyz"),
                tuple(float(entry[f"size_{a}"]) / MM_PER_M for a in "xyz"), continuous, tuple(discrete))
        except (KeyError, TypeError, ValueError) as error:
            raise DatasetError(f"{path}: object {key}: needs diameter, min_x/y/z, size_x/y/z in mm "
                               f"({error!r})") from None
    return out


def read_bop_model(models_dir: str | Path, obj_id: int) -> Mesh:
    """The model of ``obj_id`` (models/obj_<id:06d>.ply, millimetres) as a Mesh in metres."""
    path = Path(models_dir) / f"obj_{int(obj_id):06d}.ply"
    if not path.exists():
        there = sorted(p.name for p in Path(models_dir).glob("obj_*.ply"))
        raise DatasetError(f"{path}: no model for object {obj_id}; the folder has {', '.join(there) or 'none'}")
    mesh = Mesh.load(path)
    return Mesh(mesh.vertices / MM_PER_M, mesh.faces, mesh.vertex_colors)


def _image_files(folder: Path) -> dict[int, Path]:
    out = {}
    if folder.is_dir():
        for p in sorted(folder.iterdir()):
            if p.suffix.lower() in _IMAGE_SUFFIXES and p.stem.isdigit():
                out[int(p.stem)] = p
    return out


class BopScene:
    """One BOP scene on disk, read lazily (pixels are loaded only when asked for).

    Attributes:
        scene_dir: the scene folder.
        image_ids: sorted BOP image ids (keys of scene_camera.json).
        has_gt: whether scene_gt.json exists.
    """

    def __init__(self, scene_dir: str | Path) -> None:
        scene_dir = Path(scene_dir)
        if not scene_dir.is_dir():
            raise DatasetError(f"{scene_dir}: not a folder; give a BOP scene folder (holds scene_camera.json)")
        self.scene_dir = scene_dir
        camera_path = scene_dir / "scene_camera.json"
        if not camera_path.exists():
            raise DatasetError(f"{camera_path}: missing; a BOP scene needs scene_camera.json with cam_K and "
                               "depth_scale per image")
        self._camera_path = camera_path
        self._scene_camera = _load_json(camera_path)
        gt_path = scene_dir / "scene_gt.json"
        self.has_gt = gt_path.exists()
        self._scene_gt = _load_json(gt_path) if self.has_gt else {}
        info_path = scene_dir / "scene_gt_info.json"
        self._scene_gt_info = _load_json(info_path) if info_path.exists() else {}
        colors: dict[int, Path] = {}
        for name in _COLOR_FOLDERS:
            colors = _image_files(scene_dir / name)
            if colors:
                break
        depths = _image_files(scene_dir / "depth")
        try:
            self.image_ids = sorted(int(k) for k in self._scene_camera)
        except ValueError:
            raise DatasetError(f"{camera_path}: keys must be integer image ids") from None
        if not self.image_ids:
            raise DatasetError(f"{camera_path}: lists no images")
        for image_id in self.image_ids:
            entry = self._scene_camera[str(image_id)]
            for key in ("cam_K", "depth_scale"):
                if key not in entry:
                    raise DatasetError(f"{camera_path}: image {image_id} has no '{key}' (cam_K: 9 numbers row-major; "
                                       "depth_scale: mm per stored depth unit); add it")
            if image_id not in colors:
                raise DatasetError(f"{scene_dir}: image {image_id} is listed in scene_camera.json but there is no "
                                   f"rgb/{image_id:06d}.png (or .jpg)")
            if image_id not in depths:
                raise DatasetError(f"{scene_dir}: image {image_id} has a colour image ({colors[image_id].name}) but "
                                   f"no depth/{image_id:06d}.png; add it or remove the image from scene_camera.json")
        self._color_paths = colors
        self._depth_paths = depths
        self._size: tuple[int, int] | None = None

    def __len__(self) -> int:
        return len(self.image_ids)

    def color_path(self, image_id: int) -> Path:
        return self._color_paths[int(image_id)]

    def depth_path(self, image_id: int) -> Path:
        return self._depth_paths[int(image_id)]

    def depth_scale_mm(self, image_id: int) -> float:
        """Millimetres per stored depth unit of image ``image_id``."""
        value = float(self._scene_camera[str(int(image_id))]["depth_scale"])
        if not value > 0:
            raise DatasetError(f"{self._camera_path}: image {image_id}: depth_scale must be positive, got {value}")
        return value

    def _image_size(self) -> tuple[int, int]:
        if self._size is None:
            color = read_color_image(self._color_paths[self.image_ids[0]])
            self._size = (color.shape[1], color.shape[0])
        return self._size

    def camera(self, image_id: int) -> PinholeCamera:
        """Intrinsics of image ``image_id`` (size taken from the scene's first colour image)."""
        entry = self._scene_camera[str(int(image_id))]
        try:
            K = np.asarray(entry["cam_K"], dtype=np.float64).reshape(3, 3)
        except (TypeError, ValueError):
            raise DatasetError(f"{self._camera_path}: image {image_id}: cam_K must be 9 numbers (row-major)") from None
        width, height = self._image_size()
        try:
            return PinholeCamera.from_K(K, width, height)
        except ValueError as error:
            raise DatasetError(f"{self._camera_path}: image {image_id}: {error}") from None

    def T_camera_world(self, image_id: int) -> np.ndarray | None:
        """(4, 4) metres from cam_R_w2c/cam_t_w2c, or None when the scene has no camera poses."""
        entry = self._scene_camera[str(int(image_id))]
        if "cam_R_w2c" not in entry or "cam_t_w2c" not in entry:
            return None
        return _pose_from_bop(entry["cam_R_w2c"], entry["cam_t_w2c"],
                              source=f"{self._camera_path}: image {image_id}")

    def objects(self, image_id: int, *, with_masks: bool = False) -> tuple[BopObjectPose, ...]:
        """Annotations of image ``image_id`` (T_camera_object in metres), masks loaded on request."""
        source = f"{self.scene_dir / 'scene_gt.json'}: image {image_id}"
        entries = self._scene_gt.get(str(int(image_id)), [])
        infos = self._scene_gt_info.get(str(int(image_id)), [])
        out = []
        for index, entry in enumerate(entries):
            try:
                obj_id = int(entry["obj_id"])
                T = _pose_from_bop(entry["cam_R_m2c"], entry["cam_t_m2c"], source=f"{source}, object {index}")
            except (KeyError, TypeError) as error:
                raise DatasetError(f"{source}, object {index}: needs obj_id, cam_R_m2c, cam_t_m2c "
                                   f"({error!r})") from None
            info = (BopGtInfo.from_dict(infos[index], source=f"{self.scene_dir / 'scene_gt_info.json'}: image "
                                        f"{image_id}, object {index}") if index < len(infos) else None)
            masks = [None, None]
            if with_masks:
                for k, kind in enumerate(("mask", "mask_visib")):
                    path = self.scene_dir / kind / f"{int(image_id):06d}_{index:06d}.png"
                    if path.exists():
                        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
                        if image is None:
                            raise DatasetError(f"{path}: cannot be read as an image (truncated?)")
                        masks[k] = image > 0
            out.append(BopObjectPose(obj_id, T, masks[0], masks[1], info))
        return tuple(out)

    def image(self, image_id: int) -> BopImage:
        """The metadata of one image (no pixels)."""
        return BopImage(int(image_id), self.camera(image_id), self.depth_scale_mm(image_id),
                        self.T_camera_world(image_id), self.objects(image_id))

    def read_color(self, image_id: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""
        return read_color_image(self._color_paths[int(image_id)])

    def read_depth_raw(self, image_id: int) -> np.ndarray:
        """(H, W) uint16 stored depth units (multiply by depth_scale_mm for millimetres)."""
        path = self._depth_paths[int(image_id)]
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise DatasetError(f"{path}: cannot be read as an image (missing, truncated or not an image file)")
        if raw.ndim != 2 or raw.dtype != np.uint16:
            raise DatasetError(f"{path}: depth must be a single-channel 16-bit image, got {raw.dtype} {raw.shape}; "
                               "an 8-bit image is a visualisation, not a depth map")
        return raw

    def read_depth(self, image_id: int) -> np.ndarray:
        """(H, W) float32 depth in metres: stored * depth_scale (mm) / 1000, 0 = no data."""
        raw = self.read_depth_raw(image_id)
        return (raw.astype(np.float64) * (self.depth_scale_mm(image_id) / MM_PER_M)).astype(np.float32)

    def frame(self, image_id: int) -> RGBDFrame:
        """One image as an RGBDFrame (T_world_camera filled in when the scene has camera poses)."""
        color, depth = self.read_color(image_id), self.read_depth(image_id)
        if color.shape[:2] != depth.shape:
            raise DatasetError(f"{self.color_path(image_id)} is {color.shape[1]}x{color.shape[0]} but "
                               f"{self.depth_path(image_id)} is {depth.shape[1]}x{depth.shape[0]}; depth must be "
                               "registered to colour at the same resolution")
        T_camera_world = self.T_camera_world(image_id)
        return RGBDFrame(color, depth, self.camera(image_id), index=self.image_ids.index(int(image_id)),
                         timestamp=float(image_id),
                         T_world_camera=None if T_camera_world is None else geometry.invert(T_camera_world))

    def __iter__(self) -> Iterator[RGBDFrame]:
        for image_id in self.image_ids:
            yield self.frame(image_id)


def read_bop_scene(scene_dir: str | Path) -> BopScene:
    """Open and validate a BOP scene (reads JSON files only; pixels are loaded on demand)."""
    return BopScene(scene_dir)


# ------------------------------------------------------------------------------------------- results CSV

#: Columns of a BOP results file (BOP challenge format, one estimate per line).
BOP_RESULTS_HEADER = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")
#: A result's rotation is accepted as orthonormal (det +1) within this: the 9 values are printed with
#: 9 significant digits, and estimators that re-orthonormalise loosely still pass.
_RESULT_ROTATION_ATOL = 1e-4
#: BOP's value of ``time`` when the run time of an image was not measured.
UNKNOWN_TIME_S = -1.0


@dataclass(frozen=True, eq=False)
class BopResult:
    """One pose estimate of a BOP results file (a line of the CSV), in SI units.

    Attributes:
        scene_id: BOP scene id (the scene folder's number).
        im_id: image id within the scene.
        obj_id: BOP object id of the estimate.
        score: confidence, higher is better (used to rank estimates of the same object in an image).
        R: (3, 3) float64 rotation of T_camera_object (model frame -> camera frame).
        t_m: (3,) float64 translation of T_camera_object, metres (millimetres in the file).
        time_s: seconds spent on the whole image (the same for every estimate of an image, as BOP
            requires), or -1 when not measured.
    """

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t_m: np.ndarray
    time_s: float = UNKNOWN_TIME_S

    @property
    def T_camera_object(self) -> np.ndarray:
        """(4, 4) float64 pose of the model in the camera frame, metres."""
        return geometry.make_transform(self.R, self.t_m)

    @classmethod
    def from_pose(cls, scene_id: int, im_id: int, obj_id: int, score: float, T_camera_object: np.ndarray,
                  time_s: float = UNKNOWN_TIME_S) -> "BopResult":
        """A result from a (4, 4) T_camera_object in metres."""
        T = np.asarray(T_camera_object, dtype=np.float64)
        return cls(int(scene_id), int(im_id), int(obj_id), float(score), T[:3, :3].copy(), T[:3, 3].copy(),
                   float(time_s))


def _check_result(row: BopResult, source: str) -> None:
    for name in ("scene_id", "im_id", "obj_id"):
        value = getattr(row, name)
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
            raise DatasetError(f"{source}: {name} must be a non-negative integer, got {value!r}")
    if row.obj_id < 1:
        raise DatasetError(f"{source}: obj_id must be >= 1 (BOP object ids start at 1), got {row.obj_id}")
    if not math.isfinite(float(row.score)):
        raise DatasetError(f"{source}: score must be a finite number, got {row.score!r}")
    time_s = float(row.time_s)
    if not math.isfinite(time_s) or (time_s < 0 and time_s != UNKNOWN_TIME_S):
        raise DatasetError(f"{source}: time must be seconds >= 0 or -1 (unknown), got {row.time_s!r}")
    R = np.asarray(row.R, dtype=np.float64)
    t = np.asarray(row.t_m, dtype=np.float64)
    if R.shape != (3, 3) or t.shape != (3,):
        raise DatasetError(f"{source}: R must be (3, 3) and t (3,), got {R.shape} and {t.shape}")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise DatasetError(f"{source}: R and t must be finite, got R={R.tolist()} t={t.tolist()}")
    if not geometry.is_transform(geometry.make_transform(R, t), atol=_RESULT_ROTATION_ATOL):
        raise DatasetError(f"{source}: R is not a rotation (orthonormal, det +1): {R.tolist()}; is it column-major "
                           "or scaled?")


def write_bop_results(path: str | Path, rows: Iterable[BopResult]) -> Path:
    """Write pose estimates as a BOP results CSV (atomically); returns the path.

    Format (BOP challenge): header ``scene_id,im_id,obj_id,score,R,t,time``, then one line per
    estimate with R as 9 space-separated row-major values, t as 3 space-separated millimetres and
    time in seconds (-1 = not measured). Raises DatasetError naming the offending row.
    """
    path = Path(path)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(BOP_RESULTS_HEADER)
    for index, row in enumerate(rows):
        if not isinstance(row, BopResult):
            raise DatasetError(f"{path}: row {index} is a {type(row).__name__}, expected a BopResult")
        _check_result(row, f"{path}: row {index}")
        R = np.asarray(row.R, dtype=np.float64).reshape(9)
        t_mm = np.asarray(row.t_m, dtype=np.float64).reshape(3) * MM_PER_M
        writer.writerow([int(row.scene_id), int(row.im_id), int(row.obj_id), repr(float(row.score)),
                         " ".join(f"{v:.9g}" for v in R), " ".join(f"{v:.6f}" for v in t_mm),
                         repr(float(row.time_s))])
    return atomic_write_text(path, buffer.getvalue())


def read_bop_results(path: str | Path) -> list[BopResult]:
    """Read a BOP results CSV (see :func:`write_bop_results`) into BopResults in metres, file order.

    Columns may come in any order (matched by the header); blank lines are skipped. Raises
    DatasetError naming the file and line of anything malformed.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DatasetError(f"{path}: results file not found") from None
    except (OSError, UnicodeDecodeError) as error:
        raise DatasetError(f"{path}: cannot be read as text ({error})") from None
    reader = csv.reader(io.StringIO(text))
    header = None
    out: list[BopResult] = []
    for line_no, fields in enumerate(reader, start=1):
        if not fields or all(not f.strip() for f in fields):
            continue
        if header is None:
            names = [f.strip() for f in fields]
            missing = [c for c in BOP_RESULTS_HEADER if c not in names]
            if missing:
                raise DatasetError(f"{path}:{line_no}: header {','.join(names)!r} lacks {', '.join(missing)}; a BOP "
                                   f"results file starts with {','.join(BOP_RESULTS_HEADER)}")
            header = {name: names.index(name) for name in BOP_RESULTS_HEADER}
            continue
        source = f"{path}:{reader.line_num}"
        if len(fields) < len(header):
            raise DatasetError(f"{source}: {len(fields)} fields, expected {len(BOP_RESULTS_HEADER)} "
                               f"({','.join(BOP_RESULTS_HEADER)})")
        value = {name: fields[i].strip() for name, i in header.items()}
        try:
            ids = [int(value[name]) for name in ("scene_id", "im_id", "obj_id")]
        except ValueError:
            raise DatasetError(f"{source}: scene_id, im_id and obj_id must be integers, got "
                               f"{value['scene_id']!r}, {value['im_id']!r}, {value['obj_id']!r}") from None
        try:
            score, time_s = float(value["score"]), float(value["time"])
        except ValueError:
            raise DatasetError(f"{source}: score and time must be numbers, got {value['score']!r} and "
                               f"{value['time']!r}") from None
        try:
            R = np.array([float(v) for v in value["R"].split()], dtype=np.float64)
            t_mm = np.array([float(v) for v in value["t"].split()], dtype=np.float64)
        except ValueError:
            raise DatasetError(f"{source}: R and t must be space-separated numbers") from None
        if R.size != 9 or t_mm.size != 3:
            raise DatasetError(f"{source}: R needs 9 values (row-major) and t 3 (mm), got {R.size} and {t_mm.size}")
        row = BopResult(ids[0], ids[1], ids[2], score, R.reshape(3, 3), t_mm / MM_PER_M, time_s)
        _check_result(row, source)
        out.append(row)
    if header is None:
        raise DatasetError(f"{path}: empty; a BOP results file starts with the header {','.join(BOP_RESULTS_HEADER)}")
    return out


# --------------------------------------------------------------------------------------------- converting


def convert_bop_scene(scene_dir: str | Path, out: str | Path, *, depth_scale: float = 1000.0,
                      stride: int = 1, max_frames: int | None = None, overwrite: bool = False,
                      provenance: dict | None = None) -> Path:
    """Convert a BOP scene into the project format (atomically).

    Depth is converted per image to metres with that image's depth_scale and stored at
    ``depth_scale`` units per metre; every ``stride``-th image is kept, at most ``max_frames``. The
    project format has one camera per dataset: images whose cam_K differs from the first raise
    DatasetError. Camera poses (cam_R_w2c/cam_t_w2c), where
    present, become ``poses.txt`` (TUM lines of T_world_camera, the recording's own poses); the
    object annotations go to ``groundtruth/bop_gt.json`` (evaluation only: ``{"frames": [[{"obj_id",
    "T_camera_object"}...] per frame], "image_ids": [...]}``, metres). ``provenance`` (JSON-able), if
    given, is written to source.json.
    """
    scene = read_bop_scene(scene_dir)
    if stride < 1 or (max_frames is not None and max_frames < 1):
        raise DatasetError(f"stride and max_frames must be at least 1, got {stride} and {max_frames}")
    image_ids = scene.image_ids[::stride][:max_frames]
    first = image_ids[0]
    camera = scene.camera(first)
    _check_depth_unit(scene.read_depth_raw(first), scene.depth_scale_mm(first),
                      source=f"{scene.scene_dir / 'scene_camera.json'}: image {first}")
    poses = [scene.T_camera_world(i) for i in image_ids]
    have_poses = all(p is not None for p in poses)
    if not have_poses and any(p is not None for p in poses):
        log.warning("%s: only some images have camera poses; poses.txt not written", scene.scene_dir)
    with DatasetWriter(out, camera, depth_scale=depth_scale, overwrite=overwrite) as writer:
        if provenance is not None:
            writer.write_json("source.json", provenance)
        gt_frames = []
        for image_id in track(image_ids, description="converting BOP scene", total=len(image_ids), unit="frame"):
            cam = scene.camera(image_id)
            if not np.allclose(cam.K, camera.K, atol=_K_TOLERANCE_PX):
                raise DatasetError(f"{scene.scene_dir / 'scene_camera.json'}: image {image_id} has cam_K "
                                   f"{cam.K.tolist()}"
                                   f" but image {first} has {camera.K.tolist()}; the project format holds one camera "
                                   "per dataset: convert images with different intrinsics separately")
            frame = scene.frame(image_id)
            writer.add(frame.color, frame.depth_m, timestamp=float(image_id))
            gt_frames.append([{"obj_id": o.obj_id, "T_camera_object": o.T_camera_object}
                              for o in scene.objects(image_id)])
        if have_poses:
            write_tum_trajectory(writer.staging / "poses.txt", np.asarray(image_ids, dtype=np.float64),
                                 np.stack([geometry.invert(p) for p in poses]))
        if scene.has_gt:
            writer.write_json("groundtruth/bop_gt.json", {"image_ids": image_ids, "frames": gt_frames})
    return Path(out)
