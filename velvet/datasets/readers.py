"""Converters from other RGB-D layouts into the project format (written with DatasetWriter).

* TUM RGB-D sequences: ``rgb.txt`` / ``depth.txt`` ("timestamp filename" lines), optional
  ``groundtruth.txt`` ("timestamp tx ty tz qx qy qz qw", T_world_camera of the colour camera);
  depth is stored at 5000 units per metre. Colour and depth frames are associated one to one by
  nearest timestamp within a tolerance; poses are interpolated to the colour timestamps.
* The Open3D reconstruction-system layout: ``color/`` + ``depth/`` (paired by file stem, else by
  sorted order as Open3D does), a PinholeCameraIntrinsic JSON (``intrinsic_matrix`` column-major),
  optional ``trajectory.log`` (per frame a metadata line and a 4x4 camera-to-world matrix).
* Organized point clouds (PCD files of an RGB-D grabber, e.g. PCL's Kinect test scenes): one frame,
  depth = z of each pixel's point, colour = its rgb; the intrinsics are fitted to the organized grid.
* Plain image pairs (colour + 16-bit depth) with intrinsics and a depth scale given by the user,
  optionally with a pose file: the PCL grabber TIFF frames, slambook2 ch5 (``pose.txt`` lines
  "tx ty tz qx qy qz qw" of T_world_camera in frame order), the YCB-Video demo frames, single
  TUM frames.

Depth is copied bit for bit (the stored units and the scale are kept), so a conversion is lossless.
Poses that come with a recording are input, not ground truth: they are written to ``poses.txt``
(TUM lines of T_world_camera, timestamps = the frames') at the dataset root, never to groundtruth/.

Every problem with the input raises DatasetError naming the file (and line) before or while
writing; DatasetWriter's staging folder guarantees that nothing is left half-written.
"""

from __future__ import annotations

import json
import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .. import geometry
from ..camera import PinholeCamera
from ..errors import DatasetError
from ..progress import track
from .recorded import (
    DatasetWriter,
    frame_order,
    check_depth_scale,
    read_color_image,
    read_depth_raw,
    read_tum_trajectory,
    write_tum_trajectory,
)

log = logging.getLogger(__name__)

__all__ = [
    "TUM_DEPTH_SCALE",
    "TUM_MAX_DT_S",
    "TUM_MAX_POSE_GAP_S",
    "INTRINSICS_PRESETS",
    "ImagePair",
    "read_timestamped_list",
    "associate_timestamps",
    "interpolate_poses",
    "read_open3d_intrinsics",
    "read_log_trajectory",
    "read_pose_file",
    "find_image_pairs",
    "camera_for_image",
    "convert_tum",
    "convert_open3d",
    "convert_pairs",
    "convert_organized_pcd",
    "fit_intrinsics_to_organized_cloud",
]

#: TUM RGB-D depth PNGs: 5000 units per metre (TUM's file-format page).
TUM_DEPTH_SCALE = 5000.0
#: Largest colour/depth timestamp difference accepted as one frame: 20 ms, the default of TUM's
#: associate.py (the Kinect streams colour and depth at 30 Hz, 33 ms apart, unsynchronised).
TUM_MAX_DT_S = 0.02
#: Interpolate ground-truth poses only between samples at most this far apart: the mocap runs at
#: 100 Hz, a longer gap is a tracking dropout across which linear interpolation is not trustworthy.
TUM_MAX_POSE_GAP_S = 0.1
#: Default depth unit of the Open3D reconstruction system (config "depth_scale": millimetre PNGs).
OPEN3D_DEPTH_SCALE = 1000.0
#: Written into a converted dataset when the caller gives provenance (the CLI does).
SOURCE_FILE = "source.json"
#: An organized cloud from a pinhole sensor reprojects to its own pixel grid to round-off (measured
#: 0.0002 px on PCL's Kinect scene, 0.02 px on its stereo scene); beyond half a pixel it is not one.
ORGANIZED_FIT_MAX_RESIDUAL_PX = 0.5

#: Named intrinsics (fx, fy, cx, cy, distortion k1 k2 p1 p2 k3) for recordings that ship without them.
#: "tum"/"primesense": the PrimeSense default TUM recommends for its registered depth (and Open3D's
#: PrimeSenseDefault); "tum-fr1/2/3": TUM's calibrated colour cameras (fr3 images are undistorted).
INTRINSICS_PRESETS: dict[str, tuple[float, float, float, float, tuple[float, ...]]] = {
    "tum": (525.0, 525.0, 319.5, 239.5, (0.0,) * 5),
    "primesense": (525.0, 525.0, 319.5, 239.5, (0.0,) * 5),
    "tum-fr1": (517.3, 516.5, 318.6, 255.3, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "tum-fr2": (520.9, 521.0, 325.1, 249.7, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "tum-fr3": (535.4, 539.2, 320.1, 247.6, (0.0,) * 5),
}

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".pgm", ".ppm", ".bmp")
_DEPTH_NAME = re.compile(r"^(?P<key>.*?)[_\-.]?depth$", re.IGNORECASE)
_COLOR_NAME = re.compile(r"^(?P<key>.*?)[_\-.]?(rgb|color|colour)$", re.IGNORECASE)
_COLOR_FOLDERS = ("color", "colour", "rgb", "image", "images")
_DEPTH_FOLDERS = ("depth",)


@dataclass(frozen=True)
class ImagePair:
    """One colour image and the depth image registered to it.

    Attributes:
        color: path of an 8-bit colour image.
        depth: path of a 16-bit depth image.
        key: the name the two share (frame identity, e.g. "1" or a timestamp string).
    """

    color: Path
    depth: Path
    key: str


# ------------------------------------------------------------------------------------------ TUM lists


def read_timestamped_list(path: str | Path) -> tuple[np.ndarray, list[str], list[int]]:
    """Read a TUM list ("timestamp filename" per line, # comments) -> (times s, names, line numbers).

    Raises DatasetError naming the file and line for a malformed line or timestamps that do not
    strictly increase.
    """
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: file not found (a TUM sequence has rgb.txt and depth.txt)")
    times, names, lines = [], [], []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 2:
            raise DatasetError(f"{path}:{number}: expected 'timestamp filename', got {line!r}")
        try:
            t = float(parts[0])
        except ValueError:
            raise DatasetError(f"{path}:{number}: timestamp {parts[0]!r} is not a number") from None
        if times and t <= times[-1]:
            raise DatasetError(f"{path}:{number}: timestamp {parts[0]} is not after the previous one "
                               f"({times[-1]:.6f} at line {lines[-1]}); TUM lists must be sorted by time - "
                               "sort the file (sort -n) and remove duplicates")
        times.append(t)
        names.append(parts[1])
        lines.append(number)
    if not times:
        raise DatasetError(f"{path}: lists no frames")
    return np.asarray(times), names, lines


def associate_timestamps(first_s: np.ndarray, second_s: np.ndarray, *,
                         max_dt_s: float = TUM_MAX_DT_S) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one association of two sorted timestamp lists by nearest time.

    Each entry of ``first_s`` is offered its nearest entry of ``second_s``; pairs are accepted in
    order of increasing time difference, each second entry at most once, and only within
    ``max_dt_s``. Returns ((K, 2) int index pairs sorted by the first index, (M,) indices of
    ``first_s`` left unmatched).
    """
    first = np.asarray(first_s, dtype=np.float64)
    second = np.asarray(second_s, dtype=np.float64)
    if len(second) == 0:
        return np.zeros((0, 2), dtype=int), np.arange(len(first))
    slot = np.searchsorted(second, first)
    left = np.clip(slot - 1, 0, len(second) - 1)
    right = np.clip(slot, 0, len(second) - 1)
    nearest = np.where(np.abs(second[left] - first) <= np.abs(second[right] - first), left, right)
    dt = np.abs(second[nearest] - first)
    taken: set[int] = set()
    matched = np.full(len(first), -1)
    for i in np.argsort(dt, kind="stable"):
        if dt[i] <= max_dt_s and int(nearest[i]) not in taken:
            taken.add(int(nearest[i]))
            matched[i] = nearest[i]
    ok = matched >= 0
    pairs = np.stack([np.nonzero(ok)[0], matched[ok]], axis=1)
    return pairs, np.nonzero(~ok)[0]


def interpolate_poses(query_s: np.ndarray, times_s: np.ndarray, T_world_camera: np.ndarray, *,
                      max_gap_s: float = TUM_MAX_POSE_GAP_S) -> np.ndarray:
    """Poses at ``query_s`` (N,) from a sorted trajectory ((M,) times, (M, 4, 4) T_world_camera).

    Slerp on rotation, linear on translation between the two samples around each query; a query
    outside the trajectory's time span, or between samples more than ``max_gap_s`` apart, gets an
    all-NaN matrix. A query equal to a sample returns that sample exactly.
    """
    query = np.asarray(query_s, dtype=np.float64)
    times = np.asarray(times_s, dtype=np.float64)
    out = np.full((len(query), 4, 4), np.nan)
    if len(times) == 0:
        return out
    for k, t in enumerate(query):
        j = int(np.searchsorted(times, t))
        if j < len(times) and times[j] == t:
            out[k] = T_world_camera[j]
            continue
        if j == 0 or j == len(times):
            continue
        t0, t1 = times[j - 1], times[j]
        if t1 - t0 > max_gap_s:
            continue
        out[k] = geometry.interpolate(T_world_camera[j - 1], T_world_camera[j], (t - t0) / (t1 - t0))
    return out


# --------------------------------------------------------------------------------------- camera helpers


def camera_for_image(path: Path, fx: float, fy: float, cx: float, cy: float,
                     distortion: Sequence[float] = (0.0,) * 5) -> PinholeCamera:
    """A PinholeCamera with the given intrinsics and the size of the colour image at ``path``."""
    color = read_color_image(path)
    if len(tuple(distortion)) != 5:
        raise DatasetError(f"distortion needs 5 numbers k1 k2 p1 p2 k3, got {list(distortion)}")
    try:
        return PinholeCamera(color.shape[1], color.shape[0], float(fx), float(fy), float(cx), float(cy),
                             tuple(float(d) for d in distortion))
    except ValueError as error:
        raise DatasetError(f"intrinsics for {path}: {error}") from None


def read_open3d_intrinsics(path: str | Path) -> PinholeCamera:
    """Open3D PinholeCameraIntrinsic JSON ({"width", "height", "intrinsic_matrix": 9 column-major})."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    except json.JSONDecodeError as error:
        raise DatasetError(f"{path}: not valid JSON ({error})") from None
    missing = [k for k in ("width", "height", "intrinsic_matrix") if k not in data]
    if missing:
        raise DatasetError(f"{path}: missing {', '.join(missing)} (an Open3D PinholeCameraIntrinsic JSON has "
                           "width, height and a column-major intrinsic_matrix)")
    try:
        K = np.asarray(data["intrinsic_matrix"], dtype=np.float64).reshape(3, 3).T  # column-major on disk
        return PinholeCamera.from_K(K, int(data["width"]), int(data["height"]))
    except (TypeError, ValueError) as error:
        raise DatasetError(f"{path}: intrinsic_matrix must be 9 numbers ({error})") from None


def read_log_trajectory(path: str | Path) -> np.ndarray:
    """Redwood/Open3D ``.log`` trajectory -> (N, 4, 4) camera-to-world T_world_camera, in file order.

    Each record is one metadata line (three integers) followed by four rows of a 4x4 matrix.
    """
    path = Path(path)
    rows = [(n, line.split()) for n, line in enumerate(path.read_text().splitlines(), start=1) if line.strip()]
    if len(rows) % 5:
        raise DatasetError(f"{path}: {len(rows)} non-empty lines; a .log trajectory has 5 per frame "
                           "(metadata + 4 matrix rows)")
    poses = []
    for k in range(0, len(rows), 5):
        number, meta = rows[k]
        if len(meta) != 3:
            raise DatasetError(f"{path}:{number}: expected a metadata line of 3 integers, got {' '.join(meta)!r}")
        try:
            T = np.array([[float(v) for v in rows[k + r][1]] for r in range(1, 5)])
        except ValueError:
            raise DatasetError(f"{path}:{rows[k + 1][0]}: matrix rows must be numbers") from None
        if T.shape != (4, 4) or not geometry.is_transform(T, atol=1e-4):
            raise DatasetError(f"{path}:{rows[k + 1][0]}: the 4x4 matrix of this record is not a rigid transform")
        poses.append(T)
    return np.stack(poses) if poses else np.zeros((0, 4, 4))


def read_pose_file(path: str | Path, count: int) -> tuple[np.ndarray | None, np.ndarray]:
    """Poses of ``count`` frames from a text file, format chosen by the number of columns.

    * 7 columns "tx ty tz qx qy qz qw" (slambook2 pose.txt): T_world_camera, one line per frame in
      frame order; returns (None, (count, 4, 4)).
    * 8 columns "t tx ty tz qx qy qz qw" (TUM): returns ((M,) times, (M, 4, 4)).
    """
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: file not found")
    lines = [(n, line.split()) for n, line in enumerate(path.read_text().splitlines(), start=1)
             if line.strip() and not line.lstrip().startswith("#")]
    widths = {len(parts) for _, parts in lines}
    if widths == {8}:
        return read_tum_trajectory(path)
    if widths != {7}:
        raise DatasetError(f"{path}: expected 7 columns 'tx ty tz qx qy qz qw' (one line per frame) or 8 "
                           f"'t tx ty tz qx qy qz qw' (TUM), found line widths {sorted(widths)}")
    if len(lines) != count:
        raise DatasetError(f"{path}: {len(lines)} poses for {count} frames; a 7-column pose file needs one line "
                           "per frame, in frame order")
    poses = []
    for number, parts in lines:
        try:
            values = [float(v) for v in parts]
        except ValueError:
            raise DatasetError(f"{path}:{number}: not a number in {' '.join(parts)!r}") from None
        quat = np.asarray(values[3:7])
        if not abs(np.linalg.norm(quat) - 1.0) < 1e-2:
            raise DatasetError(f"{path}:{number}: quaternion qx qy qz qw has norm {np.linalg.norm(quat):.3f}, "
                               "not 1; is the column order 'tx ty tz qx qy qz qw'?")
        poses.append(geometry.from_quat_xyzw(quat, values[:3]))
    return None, np.stack(poses)


# --------------------------------------------------------------------------------------------- pairing


def _natural_key(text: str) -> list:
    """Sort key that orders embedded numbers numerically ("2" before "10")."""
    return [int(p) if p.isdigit() else p.lower() for p in re.split(r"(\d+)", text)]


def _images(folder: Path, pattern: str) -> list[Path]:
    return [p for p in folder.glob(pattern) if p.is_file() and p.suffix.lower() in _IMAGE_SUFFIXES]


def find_image_pairs(src: str | Path, *, pattern: str = "*") -> list[ImagePair]:
    """Find colour/depth pairs in ``src``, in natural order of their shared key.

    Either sub-folders (color/ or rgb/ and depth/, files paired by stem, e.g. slambook2 ch5's
    color/1.png + depth/1.pgm), or one folder where the depth file's stem ends in "depth" and
    the colour's in "rgb"/"color" or nothing (frame_X_rgb.tiff + frame_X_depth.tiff,
    000001-color.png + 000001-depth.png, 1.png + 1_depth.png, TUM_color.png + TUM_depth.png).
    ``pattern`` (a glob) restricts the files considered. A colour image without a depth image
    raises DatasetError; depth images without colour are ignored with a warning.
    """
    src = Path(src)
    if not src.is_dir():
        raise DatasetError(f"{src}: not a folder of colour and depth images")
    color_dir = next((src / n for n in _COLOR_FOLDERS if (src / n).is_dir()), None)
    depth_dir = next((src / n for n in _DEPTH_FOLDERS if (src / n).is_dir()), None)
    colors: dict[str, Path] = {}
    depths: dict[str, Path] = {}
    if color_dir is not None and depth_dir is not None:
        colors = {p.stem: p for p in _images(color_dir, pattern)}
        depths = {p.stem: p for p in _images(depth_dir, pattern)}
        where = f"{color_dir} and {depth_dir}"
    else:
        for p in _images(src, pattern):
            depth_match = _DEPTH_NAME.match(p.stem)
            if depth_match:
                depths[depth_match.group("key")] = p
                continue
            color_match = _COLOR_NAME.match(p.stem)
            colors[color_match.group("key") if color_match else p.stem] = p
        where = str(src)
    if not colors:
        raise DatasetError(f"{where}: no colour images found (pattern {pattern!r}); expected color/ + depth/ "
                           "folders or files named like X_rgb.png + X_depth.png")
    missing = sorted(set(colors) - set(depths), key=_natural_key)
    if missing:
        raise DatasetError(f"{where}: colour image {colors[missing[0]].name} has no depth image "
                           f"({len(missing)} of {len(colors)} colour images lack one); add the depth files or "
                           "restrict the input with --pattern")
    orphans = sorted(set(depths) - set(colors), key=_natural_key)
    if orphans:
        log.warning("%s: %d depth image(s) without colour ignored (e.g. %s)", where, len(orphans),
                    depths[orphans[0]].name)
    return [ImagePair(colors[k], depths[k], k) for k in frame_order(colors, where=where)]


# ----------------------------------------------------------------------------------------- the writer


def _write_frames(out: Path, camera: PinholeCamera, depth_scale: float, pairs: Sequence[ImagePair], *,
                  timestamps: Sequence[float] | None, T_world_camera: np.ndarray | None, overwrite: bool,
                  scale_fix: str, description: str, provenance: dict | None) -> Path:
    """Copy pairs into a new dataset: sizes and the depth unit checked per frame; poses to poses.txt."""
    with DatasetWriter(out, camera, depth_scale=depth_scale, overwrite=overwrite) as writer:
        _write_provenance(writer, provenance)
        for i, pair in enumerate(track(pairs, description=description, total=len(pairs), unit="frame")):
            color = read_color_image(pair.color)
            raw = read_depth_raw(pair.depth)
            if color.shape[:2] != raw.shape:
                raise DatasetError(f"{pair.color} is {color.shape[1]}x{color.shape[0]} but {pair.depth} is "
                                   f"{raw.shape[1]}x{raw.shape[0]}; depth must be registered to colour at the "
                                   "same resolution")
            if raw.shape != camera.shape:
                raise DatasetError(f"{pair.depth} is {raw.shape[1]}x{raw.shape[0]} but the camera is "
                                   f"{camera.width}x{camera.height}; all frames need one resolution")
            check_depth_scale(raw.astype(np.float64), depth_scale, source=str(pair.depth), fix=scale_fix)
            writer.add_raw_depth(color, raw, timestamp=None if timestamps is None else float(timestamps[i]))
        if T_world_camera is not None:
            t = np.arange(len(pairs), dtype=np.float64) if timestamps is None else np.asarray(timestamps)
            keep = np.all(np.isfinite(T_world_camera.reshape(len(T_world_camera), -1)), axis=1)
            if not keep.all():
                log.warning("%s: %d of %d frames have no pose (outside the trajectory or in a gap)",
                            out, int((~keep).sum()), len(keep))
            if keep.any():
                write_tum_trajectory(writer.staging / "poses.txt", t[keep], T_world_camera[keep])
    return out


def _write_provenance(writer: DatasetWriter, provenance: dict | None) -> None:
    """source.json: where the dataset came from (converter, source path, options), if given."""
    if provenance is not None:
        writer.write_json(SOURCE_FILE, provenance)


def _select(items: list, *, stride: int, max_frames: int | None) -> list:
    if stride < 1:
        raise DatasetError(f"stride must be at least 1, got {stride}")
    if max_frames is not None and max_frames < 1:
        raise DatasetError(f"max_frames must be at least 1, got {max_frames}")
    return items[::stride][:max_frames]


def convert_tum(src: str | Path, out: str | Path, *, intrinsics: tuple[float, float, float, float],
                distortion: Sequence[float] = (0.0,) * 5, depth_scale: float = TUM_DEPTH_SCALE,
                max_dt_s: float = TUM_MAX_DT_S, skip_unmatched: bool = False, use_groundtruth: bool = True,
                stride: int = 1, max_frames: int | None = None, overwrite: bool = False,
                provenance: dict | None = None) -> Path:
    """Convert a TUM RGB-D sequence folder (rgb.txt, depth.txt, optional groundtruth.txt).

    Args:
        src: the sequence folder; paths in the lists are relative to it.
        out: the new dataset folder.
        intrinsics: (fx, fy, cx, cy) pixels (TUM's files do not carry them; see INTRINSICS_PRESETS).
        distortion: k1 k2 p1 p2 k3 of the colour camera.
        depth_scale: stored depth units per metre (5000 for TUM).
        max_dt_s: largest colour-depth timestamp difference of one frame, seconds.
        skip_unmatched: drop colour frames without a depth frame (with a warning) instead of failing.
        use_groundtruth: write groundtruth.txt, interpolated to the colour timestamps, to poses.txt.
        stride, max_frames: keep every stride-th associated frame, at most max_frames of them.
        overwrite: replace an existing dataset at ``out``.
        provenance: JSON-able record of where the data came from, written to source.json.
    Returns:
        the dataset folder. Frame timestamps (timestamps.txt) are the colour timestamps.
    """
    src, out = Path(src), Path(out)
    rgb_t, rgb_names, rgb_lines = read_timestamped_list(src / "rgb.txt")
    depth_t, depth_names, depth_lines = read_timestamped_list(src / "depth.txt")
    pairs_idx, unmatched = associate_timestamps(rgb_t, depth_t, max_dt_s=max_dt_s)
    if len(unmatched):
        i = int(unmatched[0])
        j = int(np.argmin(np.abs(depth_t - rgb_t[i])))
        message = (f"{src / 'rgb.txt'}:{rgb_lines[i]}: colour frame at t={rgb_t[i]:.6f} has no depth frame within "
                   f"{max_dt_s:g} s (nearest unused or not: {src / 'depth.txt'}:{depth_lines[j]} at "
                   f"dt={abs(depth_t[j] - rgb_t[i]):.4f} s); {len(unmatched)} of {len(rgb_t)} colour frames are "
                   "unmatched")
        if not skip_unmatched or len(pairs_idx) == 0:
            raise DatasetError(message + "; raise --max-dt or pass --skip-unmatched to drop them")
        log.warning("%s; dropped", message)
    pairs = [ImagePair(src / rgb_names[i], src / depth_names[j], f"{rgb_t[i]:.6f}") for i, j in pairs_idx]
    times = [float(rgb_t[i]) for i, _ in pairs_idx]
    for pair, (i, j) in zip(pairs, pairs_idx):
        for path, listing, line in ((pair.color, "rgb.txt", rgb_lines[i]), (pair.depth, "depth.txt", depth_lines[j])):
            if not path.exists():
                raise DatasetError(f"{src / listing}:{line}: lists {path.relative_to(src)}, which does not exist")
    keep = _select(list(range(len(pairs))), stride=stride, max_frames=max_frames)
    pairs = [pairs[k] for k in keep]
    times = [times[k] for k in keep]
    poses = None
    gt_path = src / "groundtruth.txt"
    if use_groundtruth and gt_path.exists():
        gt_t, gt_T = read_tum_trajectory(gt_path)
        if np.any(np.diff(gt_t) <= 0):
            k = int(np.argmax(np.diff(gt_t) <= 0)) + 1
            raise DatasetError(f"{gt_path}: timestamps must increase; entry {k + 1} (t={gt_t[k]:.6f}) is not after "
                               f"the one before ({gt_t[k - 1]:.6f}); sort the file")
        poses = interpolate_poses(np.asarray(times), gt_t, gt_T)
    camera = camera_for_image(pairs[0].color, *intrinsics, distortion)
    return _write_frames(out, camera, depth_scale, pairs, timestamps=times, T_world_camera=poses,
                         overwrite=overwrite, scale_fix="Pass the right --depth-scale (stored units per metre).",
                         description="converting TUM sequence", provenance=provenance)


def convert_open3d(src: str | Path, out: str | Path, *, intrinsics_path: str | Path | None = None,
                   depth_scale: float | None = None, config_path: str | Path | None = None,
                   trajectory_path: str | Path | None = None, use_trajectory: bool = True,
                   stride: int = 1, max_frames: int | None = None, overwrite: bool = False,
                   provenance: dict | None = None) -> Path:
    """Convert the Open3D reconstruction-system layout (color/, depth/, intrinsics JSON, trajectory.log).

    Args:
        src: dataset folder with color/ and depth/.
        out: the new dataset folder.
        intrinsics_path: PinholeCameraIntrinsic JSON; default: the config's path_intrinsic, else the one
            JSON in ``src`` that has an "intrinsic_matrix".
        depth_scale: stored depth units per metre; default: the config's depth_scale, else 1000.
        config_path: an Open3D reconstruction-system config JSON (path_intrinsic, depth_scale).
        trajectory_path: a .log of camera-to-world poses, one per frame; default src/trajectory.log.
        use_trajectory: write the trajectory to poses.txt.
        stride, max_frames, overwrite, provenance: as for :func:`convert_tum`.
    """
    src, out = Path(src), Path(out)
    config = {}
    if config_path is not None:
        try:
            config = json.loads(Path(config_path).read_text())
        except (OSError, json.JSONDecodeError) as error:
            raise DatasetError(f"{config_path}: cannot be read as an Open3D config JSON ({error})") from None
    if intrinsics_path is None and config.get("path_intrinsic"):
        intrinsics_path = Path(config["path_intrinsic"])
        if not intrinsics_path.is_absolute():
            intrinsics_path = Path(config_path).parent / intrinsics_path
    if intrinsics_path is None:
        candidates = []
        for p in sorted(src.glob("*.json")):
            try:
                if "intrinsic_matrix" in json.loads(p.read_text()):
                    candidates.append(p)
            except (OSError, json.JSONDecodeError, TypeError):
                continue
        if len(candidates) != 1:
            raise DatasetError(f"{src}: found {len(candidates)} intrinsics JSON files "
                               f"({', '.join(p.name for p in candidates) or 'none'}); pass --intrinsics FILE.json")
        intrinsics_path = candidates[0]
    camera = read_open3d_intrinsics(intrinsics_path)
    if depth_scale is None:
        depth_scale = float(config.get("depth_scale", OPEN3D_DEPTH_SCALE))
    color_dir, depth_dir = src / "color", src / "depth"
    for folder in (color_dir, depth_dir):
        if not folder.is_dir():
            raise DatasetError(f"{folder}: missing; the Open3D layout has color/ and depth/ folders")
    colors = sorted(_images(color_dir, "*"), key=lambda p: _natural_key(p.name))
    depths = sorted(_images(depth_dir, "*"), key=lambda p: _natural_key(p.name))
    if not colors:
        raise DatasetError(f"{color_dir}: no colour images")
    depth_by_stem = {p.stem: p for p in depths}
    if set(p.stem for p in colors) & set(depth_by_stem):
        missing = [p for p in colors if p.stem not in depth_by_stem]
        if missing:
            raise DatasetError(f"{missing[0]}: colour frame has no depth file {depth_dir / missing[0].stem}.png "
                               f"({len(missing)} of {len(colors)} lack one); add them or remove those frames")
        pairs = [ImagePair(p, depth_by_stem[p.stem], p.stem) for p in colors]
    else:  # Open3D pairs the sorted lists when the names differ
        if len(colors) != len(depths):
            extra = (f"colour frame {colors[len(depths)].name} has no depth file" if len(colors) > len(depths)
                     else f"depth file {depths[len(colors)].name} has no colour frame")
            raise DatasetError(f"{src}: {len(colors)} colour but {len(depths)} depth images (no common names, so "
                               f"paired in sorted order): {extra}; give one depth image per colour image")
        pairs = [ImagePair(c, d, c.stem) for c, d in zip(colors, depths)]
    poses = None
    trajectory_path = Path(trajectory_path) if trajectory_path is not None else src / "trajectory.log"
    if use_trajectory and trajectory_path.exists():
        poses = read_log_trajectory(trajectory_path)
        if len(poses) != len(pairs):
            raise DatasetError(f"{trajectory_path}: {len(poses)} poses for {len(pairs)} frames; a trajectory.log "
                               "needs one camera-to-world matrix per frame (pass --no-poses to ignore it)")
    keep = _select(list(range(len(pairs))), stride=stride, max_frames=max_frames)
    pairs = [pairs[k] for k in keep]
    if poses is not None:
        poses = poses[keep]
    first = read_color_image(pairs[0].color)
    if first.shape[:2] != camera.shape:
        raise DatasetError(f"{pairs[0].color} is {first.shape[1]}x{first.shape[0]} but {intrinsics_path} says "
                           f"{camera.width}x{camera.height}")
    return _write_frames(out, camera, depth_scale, pairs, timestamps=None, T_world_camera=poses,
                         overwrite=overwrite, scale_fix="Pass the right --depth-scale (stored units per metre).",
                         description="converting Open3D dataset", provenance=provenance)


def convert_pairs(pairs: Sequence[ImagePair], out: str | Path, *, intrinsics: tuple[float, float, float, float],
                  depth_scale: float, distortion: Sequence[float] = (0.0,) * 5,
                  poses_path: str | Path | None = None, stride: int = 1, max_frames: int | None = None,
                  overwrite: bool = False, provenance: dict | None = None) -> Path:
    """Convert plain colour/depth pairs (see :func:`find_image_pairs`) with given intrinsics and scale.

    Args:
        pairs: the frames in order.
        out: the new dataset folder.
        intrinsics: (fx, fy, cx, cy) pixels; distortion: k1 k2 p1 p2 k3.
        depth_scale: stored depth units per metre (required: 1000 for millimetres, 5000 TUM, 10000 YCB-Video).
        poses_path: optional pose file (see :func:`read_pose_file`): 7 columns = T_world_camera per frame in
            order (slambook2 pose.txt); 8 columns = TUM lines matched to frames by timestamp = frame index.
        stride, max_frames, overwrite, provenance: as for :func:`convert_tum`.
    """
    pairs = list(pairs)
    if not pairs:
        raise DatasetError(f"{out}: no image pairs to convert")
    if not depth_scale or depth_scale <= 0:
        raise DatasetError(f"depth_scale must be positive, got {depth_scale}")
    poses = None
    if poses_path is not None:
        times, T = read_pose_file(poses_path, len(pairs))
        if times is None:
            poses = T
        else:
            poses = interpolate_poses(np.arange(len(pairs), dtype=np.float64), times, T, max_gap_s=0.0)
    keep = _select(list(range(len(pairs))), stride=stride, max_frames=max_frames)
    camera = camera_for_image(pairs[keep[0]].color, *intrinsics, distortion)
    return _write_frames(Path(out), camera, float(depth_scale), [pairs[k] for k in keep],
                         timestamps=[float(k) for k in keep] if stride > 1 else None,
                         T_world_camera=None if poses is None else poses[keep], overwrite=overwrite,
                         scale_fix="Pass the right --depth-scale (stored units per metre).",
                         description="converting image pairs", provenance=provenance)


# ------------------------------------------------------------------------------------ organized clouds


def _pcd_header(path: Path) -> dict[str, str]:
    header: dict[str, str] = {}
    with open(path, "rb") as f:
        for _ in range(64):
            line = f.readline().decode("ascii", errors="replace").strip()
            if not line or line.startswith("#"):
                continue
            key, _, value = line.partition(" ")
            header[key.upper()] = value
            if key.upper() == "DATA":
                break
    return header


def fit_intrinsics_to_organized_cloud(points_camera: np.ndarray) -> tuple[tuple[float, float, float, float], float]:
    """Fit (fx, fy, cx, cy) to an (H, W, 3) organized cloud: u = fx x/z + cx, v = fy y/z + cy.

    Returns the intrinsics and the largest reprojection residual in pixels. NaN / z <= 0 points
    are ignored.
    """
    height, width = points_camera.shape[:2]
    z = points_camera[..., 2]
    valid = np.isfinite(points_camera).all(axis=2) & (z > 0)
    if valid.sum() < 3:
        raise DatasetError("organized cloud has fewer than 3 valid points; cannot fit intrinsics")
    v, u = np.mgrid[0:height, 0:width]
    out, worst = [], 0.0
    for pixel, coordinate in ((u, points_camera[..., 0]), (v, points_camera[..., 1])):
        ratio = coordinate[valid] / z[valid]
        A = np.stack([ratio, np.ones_like(ratio)], axis=1)
        (focal, centre), *_ = np.linalg.lstsq(A, pixel[valid].astype(np.float64), rcond=None)
        worst = max(worst, float(np.abs(pixel[valid] - A @ [focal, centre]).max()))
        out.append((focal, centre))
    (fx, cx), (fy, cy) = out
    return (float(fx), float(fy), float(cx), float(cy)), worst


def convert_organized_pcd(path: str | Path, out: str | Path, *, depth_scale: float = 1000.0,
                          intrinsics: tuple[float, float, float, float] | None = None,
                          overwrite: bool = False, provenance: dict | None = None) -> Path:
    """Convert one organized PCD cloud (x y z rgb(a), WIDTH x HEIGHT > 1 rows, camera frame) to a 1-frame dataset.

    Depth = each pixel's z (metres, NaN = no data) stored at ``depth_scale`` units per metre; colour =
    the points' rgb. Intrinsics are fitted to the organized grid unless given; a cloud that is not
    the image of a pinhole camera (residual above ORGANIZED_FIT_MAX_RESIDUAL_PX) raises DatasetError.
    """
    path, out = Path(path), Path(out)
    if not path.exists():
        raise DatasetError(f"{path}: file not found")
    header = _pcd_header(path)
    try:
        width, height = int(header["WIDTH"]), int(header["HEIGHT"])
    except (KeyError, ValueError):
        raise DatasetError(f"{path}: not a PCD file (no WIDTH/HEIGHT in its header)") from None
    if height <= 1:
        raise DatasetError(f"{path}: the cloud is not organized (HEIGHT {height}); only organized clouds from an "
                           "RGB-D grabber (WIDTH x HEIGHT = image size) can be converted to depth images")
    fields = header.get("FIELDS", "").split()
    if not {"x", "y", "z"} <= set(fields) or not ({"rgb", "rgba"} & set(fields)):
        raise DatasetError(f"{path}: needs fields x y z and rgb or rgba, has {' '.join(fields)}")
    import open3d as o3d  # heavy; only this converter needs it

    cloud = o3d.io.read_point_cloud(str(path), remove_nan_points=False, remove_infinite_points=False)
    points = np.asarray(cloud.points)
    colors = np.asarray(cloud.colors)
    if len(points) != width * height or len(colors) != len(points):
        raise DatasetError(f"{path}: read {len(points)} points ({len(colors)} colours) but the header says "
                           f"{width}x{height}; the file may be truncated")
    points = points.reshape(height, width, 3)
    if intrinsics is None:
        intrinsics, residual = fit_intrinsics_to_organized_cloud(points)
        if residual > ORGANIZED_FIT_MAX_RESIDUAL_PX:
            raise DatasetError(f"{path}: the points do not reproject onto their pixel grid through any pinhole "
                               f"camera (residual {residual:.2f} px); is the cloud in the camera frame? "
                               "Give --intrinsics if you know them")
        log.info("%s: fitted fx=%.3f fy=%.3f cx=%.3f cy=%.3f (residual %.4f px)", path, *intrinsics, residual)
    z = points[..., 2]
    depth_m = np.where(np.isfinite(z) & (z > 0), z, 0.0)
    stored = np.round(depth_m * depth_scale)
    if stored.max(initial=0) > np.iinfo(np.uint16).max:
        raise DatasetError(f"{path}: depth up to {depth_m.max():.2f} m does not fit 16 bits at depth_scale "
                           f"{depth_scale:g}; pass a smaller --depth-scale")
    raw = stored.astype(np.uint16)
    check_depth_scale(raw.astype(np.float64), depth_scale, source=str(path),
                      fix="The PCD's coordinates must be metres.")
    color = np.round(np.clip(colors, 0.0, 1.0) * 255.0).astype(np.uint8).reshape(height, width, 3)
    try:
        camera = PinholeCamera(width, height, *intrinsics)
    except ValueError as error:
        raise DatasetError(f"{path}: intrinsics {intrinsics}: {error}") from None
    with DatasetWriter(out, camera, depth_scale=depth_scale, overwrite=overwrite) as writer:
        _write_provenance(writer, provenance)
        writer.add_raw_depth(color, raw)
    return out
