"""The project's recorded RGB-D format (DESIGN.md, "Contracts between stages").

::

    DATASET/
      camera.json      {"width", "height", "fx", "fy", "cx", "cy", "distortion", "depth_scale"}
      markers.json     {"dictionary", "marker_length_m", "marker_lengths_m": {"<id>": m}}  (optional)
      timestamps.txt   one float (s) per frame, in frame order                           (optional)
      poses.txt        TUM lines "t tx ty tz qx qy qz qw" of T_world_camera that came WITH the
                       recording (SLAM output, mocap of a public sequence): input to the pipeline,
                       not ground truth; t matches the frame's timestamp; frames may lack a line (optional)
      color/000000.png 8-bit RGB (PNG or JPEG)
      depth/000000.png 16-bit, registered to colour; value / depth_scale = metres, 0 = no data
      groundtruth/     synthetic data only; read by evaluation, never by the pipeline

``depth_scale`` is stored units per metre (1000 for millimetre PNGs, 5000 for TUM) and is required:
it is never guessed. Frames are read lazily, one at a time.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from .. import geometry
from ..camera import PinholeCamera, RGBDFrame
from ..errors import DatasetError
from ..fileio import atomic_write_json, atomic_write_text, current_umask

log = logging.getLogger(__name__)

__all__ = [
    "DEPTH_PLAUSIBLE_RANGE_M",
    "MarkerSpec",
    "RecordedDataset",
    "DatasetWriter",
    "open_dataset",
    "read_tum_trajectory",
    "write_tum_trajectory",
    "read_depth_png",
    "read_depth_raw",
    "read_color_image",
    "check_depth_scale",
    "check_replaceable",
]

#: Median valid depth (m) of a frame outside this range means the depth unit is wrong: RGB-D
#: cameras of the Kinect/Xtion class measure 0.3-10 m; a table-top scene sits at 0.4-2 m.
DEPTH_PLAUSIBLE_RANGE_M = (0.05, 20.0)
#: Median valid depth (m) an RGB-D sensor of the Kinect/Xtion/RealSense class reports for a scene: they
#: measure from ~0.2 m (short-range modes) to ~8 m; outside this the depth unit is wrong.
SENSOR_MEDIAN_DEPTH_RANGE_M = (0.2, 8.0)
#: Coarsest depth resolution of such a sensor, m: Kinect v1 quantises ~4 cm at 5 m; a step above 5 cm
#: between the closest stored depths means the unit is wrong (e.g. whole metres with depth_scale 1).
MAX_DEPTH_STEP_M = 0.05
#: Stored values all below this with depth_scale 1 (and no scale fitting) read as whole metres.
WHOLE_METRE_MAX_RAW = 100
#: A TUM quaternion shorter than this is no rotation (zero, or all digits lost); longer ones are normalised.
MIN_QUATERNION_NORM = 1e-6
#: poses.txt and timestamps.txt are written with 6 decimals (microseconds).
POSE_TIMESTAMP_TOLERANCE_S = 1e-5
#: A suggested depth_scale must put the median depth where indoor RGB-D scenes usually are.
_SUGGESTED_MEDIAN_RANGE_M = (0.3, 5.0)
_COMMON_DEPTH_SCALES = (1000.0, 5000.0, 10000.0, 1.0, 100.0)
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".pgm", ".ppm")


@dataclass(frozen=True)
class MarkerSpec:
    """The markers printed for a recording (markers.json).

    Attributes:
        dictionary: OpenCV ArUco dictionary name, e.g. "DICT_4X4_50".
        marker_length_m: default side length of the black square, metres (None: every id listed).
        marker_lengths_m: per-id side lengths in metres, overriding the default.
    """

    dictionary: str
    marker_length_m: float | None = None
    marker_lengths_m: dict[int, float] = field(default_factory=dict)

    def length_of(self, marker_id: int) -> float | None:
        """Side length (m) of marker ``marker_id``, or None when neither listed nor defaulted."""
        return self.marker_lengths_m.get(int(marker_id), self.marker_length_m)

    def to_dict(self) -> dict:
        out: dict = {"dictionary": self.dictionary}
        if self.marker_length_m is not None:
            out["marker_length_m"] = self.marker_length_m
        if self.marker_lengths_m:
            out["marker_lengths_m"] = {str(k): v for k, v in sorted(self.marker_lengths_m.items())}
        return out

    @classmethod
    def from_dict(cls, data: dict, *, source: str = "markers.json") -> "MarkerSpec":
        if not isinstance(data, dict) or "dictionary" not in data:
            raise DatasetError(f"{source}: needs a 'dictionary' entry such as \"DICT_4X4_50\"")
        name = str(data["dictionary"])
        if not hasattr(cv2.aruco, name):
            raise DatasetError(f"{source}: unknown ArUco dictionary {name!r}; use an OpenCV name like DICT_4X4_50")
        default = data.get("marker_length_m")
        try:
            lengths = {int(k): float(v) for k, v in (data.get("marker_lengths_m") or {}).items()}
            default = None if default is None else float(default)
        except (TypeError, ValueError) as error:
            raise DatasetError(f"{source}: marker lengths must be numbers in metres ({error})") from None
        for marker_id, length in list(lengths.items()) + [("default", default)]:
            if length is not None and not (0.001 <= length <= 2.0):
                raise DatasetError(
                    f"{source}: marker length {length} for id {marker_id} is not a plausible size in metres "
                    "(expected 0.001-2 m; was it given in millimetres?)"
                )
        if default is None and not lengths:
            raise DatasetError(f"{source}: give 'marker_length_m' (metres) or per-id 'marker_lengths_m'")
        return cls(name, default, lengths)


def read_color_image(path: Path) -> np.ndarray:
    """Read an 8-bit colour image as (H, W, 3) uint8 RGB; raises DatasetError naming the file."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DatasetError(f"{path}: cannot be read as an image (missing, truncated or not an image file)")
    if image.dtype != np.uint8:
        raise DatasetError(f"{path}: colour image must be 8-bit, got {image.dtype}")
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_depth_raw(path: Path) -> np.ndarray:
    """Read a 16-bit depth image as stored: (H, W) uint16 units; raises DatasetError naming the file."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DatasetError(f"{path}: cannot be read as an image (missing, truncated or not an image file)")
    if raw.ndim != 2:
        raise DatasetError(f"{path}: depth must be a single-channel 16-bit image, got shape {raw.shape}")
    if raw.dtype != np.uint16:
        raise DatasetError(
            f"{path}: depth must be 16-bit (uint16), got {raw.dtype}; an 8-bit image is a visualisation, "
            "not a depth map - export the raw 16-bit depth"
        )
    return raw


def read_depth_png(path: Path, depth_scale: float) -> np.ndarray:
    """Read a 16-bit depth image and convert to (H, W) float32 metres (0 = no data)."""
    return read_depth_raw(path).astype(np.float32) / np.float32(depth_scale)


def check_depth_scale(raw_depth: np.ndarray, depth_scale: float, *, source: str,
                      fix: str = "Fix depth_scale in camera.json (stored units per metre).") -> None:
    """Raise DatasetError when ``depth_scale`` cannot be the unit of this depth image, naming one that fits.

    Judged against what an RGB-D sensor sees: the median valid depth must lie in
    :data:`SENSOR_MEDIAN_DEPTH_RANGE_M` (catches millimetres read as metres, or as 1/5000 m on a
    table-top scene), and the smallest step between stored values must be a depth resolution a sensor
    has (:data:`MAX_DEPTH_STEP_M`: catches depth stored in whole metres with depth_scale 1, which turns
    a 200 mm box into an 834 mm staircase). ``raw_depth`` holds stored units (before dividing by the
    scale); ``fix`` ends the message (camera.json here, a command-line option in a converter).
    """
    valid = raw_depth[np.isfinite(raw_depth) & (raw_depth > 0)]
    if valid.size == 0:
        return
    median_raw = float(np.median(valid))
    median_m = median_raw / depth_scale
    values = np.unique(valid)
    step_raw = float(np.diff(values).min()) if values.size >= 2 else None
    low, high = SENSOR_MEDIAN_DEPTH_RANGE_M

    def plausible(scale: float) -> bool:
        step_ok = step_raw is None or step_raw / scale <= MAX_DEPTH_STEP_M
        return low <= median_raw / scale <= high and step_ok

    if plausible(depth_scale):
        return
    low_fit, high_fit = _SUGGESTED_MEDIAN_RANGE_M
    fits = sorted(s for s in _COMMON_DEPTH_SCALES if plausible(s) and low_fit <= median_raw / s <= high_fit)
    hint = ("depth_scale " + " or ".join(f"{s:g} (median {median_raw / s:.2f} m)" for s in fits) + " would fit"
            if fits else "no usual depth_scale fits; check the depth unit of the recording")
    if not low <= median_m <= high:
        problem = f"gives a median depth of {median_m:.3g} m, outside the plausible {low}-{high} m of an RGB-D sensor"
    else:
        step_m = step_raw / depth_scale
        problem = (f"means the depth values are at least {step_m:.3g} m apart (steps of {step_raw:g} units), coarser "
                   f"than any RGB-D sensor's {MAX_DEPTH_STEP_M * 100:g} cm")
        if not fits and values.max() < WHOLE_METRE_MAX_RAW:
            hint = ("the values look like whole metres, which no depth_scale can repair; export the depth in "
                    "millimetres (depth_scale 1000)")
    raise DatasetError(f"{source}: depth_scale {depth_scale:g} {problem}; {hint}. {fix}")


def _load_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    except json.JSONDecodeError as error:
        raise DatasetError(f"{path}: not valid JSON ({error})") from None


def _camera_from_json(path: Path) -> tuple[PinholeCamera, float]:
    data = _load_json(path)
    missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if k not in data]
    if missing:
        raise DatasetError(f"{path}: missing {', '.join(missing)}")
    if "depth_scale" not in data:
        raise DatasetError(
            f"{path}: missing 'depth_scale' (stored depth units per metre: 1000 for millimetre PNGs, "
            "5000 for TUM RGB-D); it is required and never guessed"
        )
    try:
        depth_scale = float(data["depth_scale"])
    except (TypeError, ValueError):
        raise DatasetError(f"{path}: depth_scale must be a number (stored units per metre), "
                           f"got {data['depth_scale']!r}") from None
    if not depth_scale > 0:
        raise DatasetError(f"{path}: depth_scale must be positive, got {data['depth_scale']}")
    try:
        camera = PinholeCamera(int(data["width"]), int(data["height"]), float(data["fx"]), float(data["fy"]),
                               float(data["cx"]), float(data["cy"]), tuple(data.get("distortion", [0.0] * 5)))
    except (TypeError, ValueError) as error:
        raise DatasetError(f"{path}: {error}") from None
    return camera, depth_scale


def _layout_hint(root: Path) -> str:
    """'; it looks like ..., convert it with ...' for a folder in another known layout, else ''."""
    if (root / "scene_camera.json").exists():
        kind = "a BOP scene"
        command = "velvet convert bop"
    elif (root / "rgb.txt").exists() and (root / "depth.txt").exists():
        kind, command = "a TUM RGB-D sequence", "velvet convert tum"
    elif (root / "color").is_dir() and (root / "depth").is_dir():
        if any("intrinsic_matrix" in p.read_text(errors="replace") for p in root.glob("*.json")):
            kind, command = "the Open3D reconstruction layout", "velvet convert open3d"
        else:
            kind, command = "colour/depth image pairs", "velvet convert pairs"
    else:
        return ""
    return f"; {root} looks like {kind}: convert it first with `{command} {root} --out DIR` (see its --help)"


def natural_key(text: str) -> tuple:
    """Sort key ordering embedded numbers by value: "2" before "10" (frames 0.png ... 19.png)."""
    return tuple((0, int(p), "") if p.isdigit() else (1, 0, p.lower()) for p in re.split(r"(\d+)", text) if p)


def frame_order(names, *, where: str) -> list[str]:
    """``names`` (file stems) in frame order: numbers by value. Names that only differ in zero padding
    or case ("7" and "007") would make the order a guess, so they are refused."""
    names = list(names)
    by_key: dict[tuple, str] = {}
    for name in names:
        key = natural_key(name)
        if key in by_key and by_key[key] != name:
            raise DatasetError(f"{where}: frames {by_key[key]!r} and {name!r} have the same number, so their order "
                               "is ambiguous; rename them with one numbering (e.g. 000007)")
        by_key[key] = name
    return sorted(names, key=natural_key)


def _image_files(folder: Path) -> dict[str, Path]:
    """Image files of ``folder`` by stem, in frame order (numbers by value, not as text)."""
    if not folder.is_dir():
        return {}
    files: dict[str, Path] = {}
    for p in sorted(folder.iterdir()):
        if p.suffix.lower() not in _IMAGE_SUFFIXES:
            continue
        if p.stem in files:
            raise DatasetError(f"{folder}: {files[p.stem].name} and {p.name} are the same frame in two files; keep one")
        files[p.stem] = p
    return {name: files[name] for name in frame_order(files, where=str(folder))}


class RecordedDataset:
    """A recorded RGB-D sequence on disk, read lazily: frames are loaded only when indexed.

    Attributes:
        root: the dataset folder.
        camera: intrinsics from camera.json (depth registered to colour).
        depth_scale: stored depth units per metre.
        markers: the MarkerSpec from markers.json, or None.
        frame_names: file stems in frame order (e.g. "000000").
        timestamps: (N,) seconds (timestamps.txt, else the frame indices).
    """

    def __init__(self, root: str | Path) -> None:
        root = Path(root)
        if not root.is_dir():
            raise DatasetError(f"{root}: not a folder; give the dataset folder that holds camera.json")
        self.root = root
        camera_path = root / "camera.json"
        if not camera_path.exists():
            raise DatasetError(
                f"{camera_path}: missing; every dataset needs camera.json with width, height, fx, fy, cx, cy "
                f"and depth_scale (see `velvet info --help`){_layout_hint(root)}"
            )
        self.camera, self.depth_scale = _camera_from_json(camera_path)
        markers_path = root / "markers.json"
        self.markers = (MarkerSpec.from_dict(_load_json(markers_path), source=str(markers_path))
                        if markers_path.exists() else None)
        colors = _image_files(root / "color")
        depths = _image_files(root / "depth")
        if not colors:
            raise DatasetError(f"{root / 'color'}: no colour images (expected color/000000.png, ...)")
        missing_depth = sorted(set(colors) - set(depths))
        if missing_depth:
            raise DatasetError(
                f"{root}: {len(missing_depth)} colour frame(s) have no depth file, e.g. "
                f"{colors[missing_depth[0]].name} has no depth/{missing_depth[0]}.png; "
                "add the depth images or remove those colour frames"
            )
        orphans = sorted(set(depths) - set(colors))
        if orphans:
            log.warning("%s: %d depth image(s) without colour ignored (e.g. %s)", root, len(orphans), orphans[0])
        self.frame_names = list(colors)
        self._color_paths = [colors[n] for n in self.frame_names]
        self._depth_paths = [depths[n] for n in self.frame_names]
        self.timestamps = self._read_timestamps()
        self._poses_cache: tuple[np.ndarray | None] | None = None  # poses.txt, read on first frame access
        self._validate_first_frame()

    def _read_timestamps(self) -> np.ndarray:
        path = self.root / "timestamps.txt"
        if not path.exists():
            return np.arange(len(self.frame_names), dtype=np.float64)
        try:
            values = np.loadtxt(path, dtype=np.float64, ndmin=1)
        except ValueError as error:
            raise DatasetError(f"{path}: one timestamp (seconds) per line expected ({error})") from None
        if len(values) != len(self.frame_names):
            raise DatasetError(f"{path}: {len(values)} timestamps for {len(self.frame_names)} frames")
        return values

    def _validate_first_frame(self) -> None:
        color = read_color_image(self._color_paths[0])
        raw = read_depth_raw(self._depth_paths[0])  # raises on 8-bit / unreadable
        self._check_sizes(0, color, raw)
        check_depth_scale(raw.astype(np.float64), self.depth_scale, source=str(self._depth_paths[0]))

    def _check_sizes(self, index: int, color: np.ndarray, depth: np.ndarray) -> None:
        if color.shape[:2] != depth.shape:
            raise DatasetError(
                f"{self._color_paths[index]} is {color.shape[1]}x{color.shape[0]} but "
                f"{self._depth_paths[index]} is {depth.shape[1]}x{depth.shape[0]}; depth must be registered "
                "to colour at the same resolution"
            )
        if depth.shape != self.camera.shape:
            raise DatasetError(
                f"{self._depth_paths[index]} is {depth.shape[1]}x{depth.shape[0]} but camera.json says "
                f"{self.camera.width}x{self.camera.height}"
            )

    def __len__(self) -> int:
        return len(self.frame_names)

    def color_path(self, index: int) -> Path:
        return self._color_paths[index]

    def depth_path(self, index: int) -> Path:
        return self._depth_paths[index]

    def read_color(self, index: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of frame ``index``."""
        return read_color_image(self._color_paths[index])

    def read_depth(self, index: int) -> np.ndarray:
        """(H, W) float32 depth in metres of frame ``index`` (0 = no data)."""
        return read_depth_png(self._depth_paths[index], self.depth_scale)

    def __getitem__(self, index: int) -> RGBDFrame:
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame {index} out of range for {len(self)} frames in {self.root}")
        index %= len(self)
        color, depth = self.read_color(index), self.read_depth(index)
        self._check_sizes(index, color, depth)
        if self._poses_cache is None:
            self._poses_cache = (self.poses(),)
        poses = self._poses_cache[0]
        T_world_camera = None
        if poses is not None and np.all(np.isfinite(poses[index])):
            T_world_camera = poses[index].copy()
        return RGBDFrame(color, depth, self.camera, index=index, timestamp=float(self.timestamps[index]),
                         T_world_camera=T_world_camera)

    def __iter__(self) -> Iterator[RGBDFrame]:
        for i in range(len(self)):
            yield self[i]

    @property
    def poses_path(self) -> Path:
        return self.root / "poses.txt"

    def poses(self) -> np.ndarray | None:
        """(N, 4, 4) T_world_camera per frame from poses.txt (the recording's own poses), or None.

        Frames read by indexing carry the same pose as ``RGBDFrame.T_world_camera`` (None without one);
        ground truth (groundtruth/) is never put there.

        Lines are matched to frames by timestamp (within POSE_TIMESTAMP_TOLERANCE_S); a frame without
        a line gets an all-NaN matrix. A line that matches no frame raises DatasetError.
        """
        if not self.poses_path.exists():
            return None
        times, T = read_tum_trajectory(self.poses_path)
        out = np.full((len(self), 4, 4), np.nan)
        if len(times) == 0:
            return out
        order = np.argsort(self.timestamps)
        sorted_t = self.timestamps[order]
        slot = np.clip(np.searchsorted(sorted_t, times), 1, max(len(sorted_t) - 1, 1))
        candidates = np.stack([slot - 1, np.minimum(slot, len(sorted_t) - 1)], axis=1)
        best = candidates[np.arange(len(times)), np.argmin(np.abs(sorted_t[candidates] - times[:, None]), axis=1)]
        bad = np.abs(sorted_t[best] - times) > POSE_TIMESTAMP_TOLERANCE_S
        if bad.any():
            k = int(np.argmax(bad))
            raise DatasetError(f"{self.poses_path}: pose at t={times[k]:.6f} matches no frame timestamp "
                               f"(nearest {sorted_t[best[k]]:.6f}); poses.txt timestamps must be the frames' "
                               "(timestamps.txt, else the frame index)")
        out[order[best]] = T
        missing = int(np.isnan(out[:, 0, 0]).sum())
        if missing:
            log.info("%s: %d of %d frames have no pose", self.poses_path, missing, len(self))
        return out

    @property
    def groundtruth_dir(self) -> Path:
        return self.root / "groundtruth"

    def groundtruth_trajectory(self) -> np.ndarray | None:
        """(N, 4, 4) ground-truth T_world_camera from groundtruth/trajectory.txt, or None (evaluation only)."""
        path = self.groundtruth_dir / "trajectory.txt"
        if not path.exists():
            return None
        _, poses = read_tum_trajectory(path)
        return poses


def open_dataset(root: str | Path) -> RecordedDataset:
    """Open and validate a dataset in the project's format (reads only the first frame)."""
    return RecordedDataset(root)


def read_tum_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read TUM lines ``t tx ty tz qx qy qz qw`` -> ((N,) timestamps s, (N, 4, 4) T_world_camera).

    Comment lines (#) and blank lines are skipped. Quaternions are normalised; a zero (or non-finite)
    one raises DatasetError naming the line.
    """
    path = Path(path)
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 8:
            raise DatasetError(f"{path}:{number}: expected 8 numbers 't tx ty tz qx qy qz qw', got {len(parts)}")
        try:
            row = [float(x) for x in parts]
        except ValueError:
            raise DatasetError(f"{path}:{number}: not a number in {line!r}") from None
        if not all(np.isfinite(row)):
            raise DatasetError(f"{path}:{number}: non-finite value in {line!r}; every number must be finite")
        norm = float(np.linalg.norm(row[4:8]))
        if norm < MIN_QUATERNION_NORM:
            raise DatasetError(f"{path}:{number}: the quaternion qx qy qz qw = {' '.join(parts[4:8])} has length "
                               f"{norm:.3g}, so it is no rotation; a unit quaternion is expected (identity: 0 0 0 1)")
        rows.append(row)
    data = np.array(rows, dtype=np.float64).reshape(-1, 8)
    poses = np.stack([geometry.from_quat_xyzw(r[4:8], r[1:4]) for r in data]) if len(data) else np.zeros((0, 4, 4))
    return data[:, 0], poses


def write_tum_trajectory(path: str | Path, timestamps: np.ndarray, T_world_camera: np.ndarray) -> Path:
    """Write (N,) timestamps and (N, 4, 4) poses as TUM lines, atomically."""
    lines = ["# timestamp tx ty tz qx qy qz qw  (T_world_camera)"]
    for t, T in zip(timestamps, T_world_camera):
        q = geometry.to_quat_xyzw(T)
        x, y, z = geometry.translation_of(T)
        lines.append(f"{t:.6f} {x:.9f} {y:.9f} {z:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}")
    return atomic_write_text(path, "\n".join(lines) + "\n")


#: What velvet writes at the top of a recording (DatasetWriter, synth) and of a BOP set (synth clutter,
#: convert): an existing folder holding only these may be replaced with --force, anything else is kept.
RECORDING_ENTRIES = frozenset({"camera.json", "markers.json", "color", "depth", "timestamps.txt", "poses.txt",
                               "groundtruth", "config.json", "source.json"})
BOP_SET_ENTRIES = frozenset({"camera.json", "models", "test", "train", "val", "test_targets_bop19.json",
                             "scenes.json", "config.json"})
BOP_SCENE_ENTRIES = frozenset({"scene_camera.json", "scene_gt.json", "scene_gt_info.json", "rgb", "depth", "mask",
                               "mask_visib"})
BOP_MODELS_ENTRIES_SUFFIXES = (".ply", ".json")
#: Files inside a recording's image folders must be images (anything else is not ours).
_MAX_LISTED_FOREIGN = 5


def _foreign_entries(folder: Path) -> list[str]:
    """Entries of ``folder`` that velvet would not have written there (empty: a folder velvet wrote)."""
    entries = {p.name: p for p in folder.iterdir()}
    if not entries:
        return []
    if "scene_camera.json" in entries:  # one BOP scene
        allowed = BOP_SCENE_ENTRIES
    elif "models" in entries or "scenes.json" in entries or "test" in entries:
        allowed = BOP_SET_ENTRIES
    elif all(p.suffix.lower() in BOP_MODELS_ENTRIES_SUFFIXES for p in entries.values()) and any(
            p.name == "models_info.json" for p in entries.values()):
        return []  # a BOP models/ folder
    else:
        allowed = RECORDING_ENTRIES
    foreign = sorted(name for name in entries if name not in allowed)
    for images in ("color", "depth", "rgb"):
        sub = entries.get(images)
        if sub is not None and sub.is_dir():
            foreign += sorted(f"{images}/{p.name}" for p in sub.iterdir()
                              if not (p.is_file() and p.suffix.lower() in _IMAGE_SUFFIXES))
    if not ({"camera.json", "scene_camera.json", "scenes.json"} & set(entries)):
        foreign.insert(0, "(no camera.json, so not a recording)")
    foreign += [str(p.relative_to(folder)) for p in folder.rglob("*") if _is_sqlite_file(p)]
    return foreign


def _is_sqlite_file(path: Path) -> bool:
    """A database anywhere in a folder about to be replaced must never go with it."""
    if path.name.endswith(("-wal", "-shm", "-journal")):
        return True
    if not path.is_file() or path.is_symlink():
        return False
    try:
        with open(path, "rb") as f:
            return f.read(16) == b"SQLite format 3\x00"
    except OSError:
        return True  # unreadable: not ours to delete


def check_replaceable(destination: Path) -> None:
    """Refuse to replace (``--force``) anything but a folder velvet wrote: a recording or a BOP set.

    A file, or a folder holding anything velvet does not write there (a database, notes, other
    data), is refused with the offending entries named: replacing it would delete them.
    """
    destination = Path(destination)
    if not destination.exists():
        return
    if not destination.is_dir():
        raise DatasetError(f"{destination}: is a file, not a recording folder; --force replaces only folders "
                           "velvet wrote — choose another output")
    foreign = _foreign_entries(destination)
    if foreign:
        shown = ", ".join(foreign[:_MAX_LISTED_FOREIGN]) + (
            f" and {len(foreign) - _MAX_LISTED_FOREIGN} more" if len(foreign) > _MAX_LISTED_FOREIGN else "")
        raise DatasetError(f"{destination}: holds {shown}, which velvet did not write; --force replaces only a "
                           "recording or BOP set velvet wrote, so nothing is deleted — choose another output or "
                           "move those files away")


#: Mode of a new folder before the umask applies (what mkdir uses).
_NEW_FOLDER_MODE = 0o777


def stage_folder(destination: Path, overwrite: bool) -> Path:
    """A new hidden staging folder beside ``destination``, where an output is built before
    :func:`publish_folder` moves it into place; refuses an existing destination unless ``overwrite``,
    and even then anything but a folder velvet wrote (:func:`check_replaceable`)."""
    if destination.exists() and not overwrite:
        raise DatasetError(f"{destination}: already exists; choose another output or pass overwrite (--force)")
    if overwrite:
        check_replaceable(destination)
    destination.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{destination.name}.", dir=destination.parent))
    # mkdtemp makes the folder 0700; the published dataset gets what the user's umask allows, like any folder
    os.chmod(staging, _NEW_FOLDER_MODE & ~current_umask())
    return staging


def publish_folder(staging: Path, destination: Path) -> None:
    """fsync every file of ``staging``, then rename it to ``destination`` (replacing an old one): a
    crash leaves the old folder or the new one, never a half-written one."""
    for sub in staging.rglob("*"):
        if sub.is_file():
            with open(sub, "rb") as f:
                os.fsync(f.fileno())
    if destination.exists():
        backup = destination.with_name(f".{destination.name}.old")
        shutil.rmtree(backup, ignore_errors=True)
        os.replace(destination, backup)
        os.replace(staging, destination)
        shutil.rmtree(backup, ignore_errors=True)
    else:
        os.replace(staging, destination)


class DatasetWriter:
    """Write a dataset in the project's format, all or nothing.

    Frames go into a hidden temporary folder beside ``root``; :meth:`commit` (called on leaving the
    ``with`` block without an exception) renames it into place, so a failed conversion never leaves a
    half-written dataset, and an existing dataset at ``root`` is replaced only when ``overwrite``.

    Example::

        with DatasetWriter(out, camera, depth_scale=1000.0) as writer:
            for color, depth_m in frames:
                writer.add(color, depth_m)
    """

    def __init__(self, root: str | Path, camera: PinholeCamera, *, depth_scale: float = 1000.0,
                 markers: MarkerSpec | None = None, overwrite: bool = False) -> None:
        self.root = Path(root)
        if not depth_scale > 0:
            raise DatasetError(f"depth_scale must be positive, got {depth_scale}")
        self.camera = camera
        self.depth_scale = float(depth_scale)
        self.markers = markers
        self.overwrite = overwrite
        self.staging = stage_folder(self.root, overwrite)
        (self.staging / "color").mkdir()
        (self.staging / "depth").mkdir()
        self._timestamps: list[float] = []
        self._committed = False

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()

    def __len__(self) -> int:
        return len(self._timestamps)

    def add(self, color: np.ndarray, depth_m: np.ndarray, *, timestamp: float | None = None) -> int:
        """Add one frame: (H, W, 3) uint8 RGB and (H, W) depth in metres (0/NaN = none). Returns its index."""
        color = np.asarray(color)
        depth_m = np.asarray(depth_m)
        if color.dtype != np.uint8 or color.ndim != 3 or color.shape[2] != 3:
            raise DatasetError(f"frame {len(self)}: colour must be (H, W, 3) uint8, got {color.shape} {color.dtype}")
        if color.shape[:2] != self.camera.shape or depth_m.shape != self.camera.shape:
            raise DatasetError(f"frame {len(self)}: colour {color.shape[:2]} / depth {depth_m.shape} differ from the "
                               f"camera's {self.camera.shape}")
        stored = np.nan_to_num(np.asarray(depth_m, dtype=np.float64), nan=0.0) * self.depth_scale
        if stored.max(initial=0.0) > 65535:
            raise DatasetError(f"frame {len(self)}: depth up to {stored.max() / self.depth_scale:.2f} m does not fit "
                               f"16 bits at depth_scale {self.depth_scale:g}; use a smaller scale")
        index = len(self)
        name = f"{index:06d}.png"
        if not cv2.imwrite(str(self.staging / "color" / name), cv2.cvtColor(color, cv2.COLOR_RGB2BGR)):
            raise DatasetError(f"{self.staging / 'color' / name}: could not be written")
        if not cv2.imwrite(str(self.staging / "depth" / name), np.round(np.clip(stored, 0, 65535)).astype(np.uint16)):
            raise DatasetError(f"{self.staging / 'depth' / name}: could not be written")
        self._timestamps.append(float(index if timestamp is None else timestamp))
        return index

    def add_raw_depth(self, color: np.ndarray, depth_raw: np.ndarray, *, timestamp: float | None = None) -> int:
        """Add a frame whose depth is already in stored units (uint16), copied bit for bit."""
        depth_raw = np.asarray(depth_raw)
        if depth_raw.dtype != np.uint16:
            raise DatasetError(f"frame {len(self)}: raw depth must be uint16, got {depth_raw.dtype}")
        if depth_raw.shape != self.camera.shape:
            raise DatasetError(f"frame {len(self)}: depth {depth_raw.shape} differs from the camera's "
                               f"{self.camera.shape}")
        index = self.add(color, np.zeros(self.camera.shape, np.float32), timestamp=timestamp)
        path = self.staging / "depth" / f"{index:06d}.png"
        if not cv2.imwrite(str(path), depth_raw):
            raise DatasetError(f"{path}: could not be written")
        return index

    def write_file(self, relative: str, data: bytes | str) -> Path:
        """Write an extra file (e.g. groundtruth/trajectory.txt) into the dataset being built."""
        path = self.staging / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data.encode() if isinstance(data, str) else data)
        return path

    def write_json(self, relative: str, value) -> Path:
        return atomic_write_json(self.staging / relative, value)

    def commit(self) -> Path:
        if self._committed:
            return self.root
        if len(self) == 0:
            self.abort()
            raise DatasetError(f"{self.root}: no frames were added; nothing written")
        camera = self.camera.to_dict() | {"depth_scale": self.depth_scale}
        atomic_write_json(self.staging / "camera.json", camera)
        if self.markers is not None:
            atomic_write_json(self.staging / "markers.json", self.markers.to_dict())
        if any(t != i for i, t in enumerate(self._timestamps)):
            atomic_write_text(self.staging / "timestamps.txt", "\n".join(f"{t:.6f}" for t in self._timestamps) + "\n")
        publish_folder(self.staging, self.root)
        self._committed = True
        return self.root

    def abort(self) -> None:
        shutil.rmtree(self.staging, ignore_errors=True)
