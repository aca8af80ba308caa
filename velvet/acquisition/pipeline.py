"""From a recorded dataset to marker observations, a marker map and registered views.

``build_marker_map`` (training sequence, or single-sequence mode: map and views together) and
``register_views`` (views against a fixed map) are the stage's public API (CONTRACTS.md).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import partial

import cv2
import numpy as np

from ..camera import PinholeCamera
from ..errors import AcquisitionError
from ..progress import track
from ..viz import NullRecorder, Recorder
from .config import AcquisitionConfig
from .detection import FrameDetections, detect_markers, load_dictionary, make_detector, split_detections
from .markermap import MarkerMap, Registration
from .observation import MarkerObservation, RejectedObservation, marker_corners_marker, observe_marker

log = logging.getLogger(__name__)

__all__ = ["ObservationSet", "collect_observations", "build_marker_map", "register_views", "log_registration"]

#: Colours of the rerun overlays (RGB): accepted detection outlines, rejected ones.
_GOOD_RGB = (40, 220, 40)
_BAD_RGB = (230, 40, 40)
#: Log the colour image with its detections for every n-th frame only (images dominate .rrd size).
RERUN_IMAGE_EVERY = 5
#: Reader threads (image decoding and detection release the GIL, so they run in parallel with each
#: other and with the observation model) and how far they may work ahead: as many frames as fit in
#: READ_AHEAD_BYTES of decoded images (52 depth frames at 640 x 480), at least READ_AHEAD_MIN. In a
#: fresh process the main thread spends about 0.9 s loading numba and the compiled kernels at the
#: first observation; a deep read-ahead keeps the readers busy meanwhile (24 frames let them idle).
READER_THREADS = 2
READ_AHEAD_BYTES = 64 * 2**20
READ_AHEAD_MIN = 4


def _read_ahead(camera: PinholeCamera, *, want_color: bool) -> int:
    """Frames the readers may decode ahead of the observation model (see READ_AHEAD_BYTES)."""
    frame_bytes = camera.width * camera.height * (4 + (3 if want_color else 0))  # float32 depth (+ RGB)
    return max(READ_AHEAD_MIN, READ_AHEAD_BYTES // frame_bytes)


@dataclass(frozen=True)
class ObservationSet:
    """Everything detection and the observation model produced for a sequence.

    Attributes:
        frames: every frame index.
        observations: accepted observations.
        rejected: detections that gave no observation (with reasons).
        detections: per-frame detection summaries (duplicates, unknown sizes).
        timings_s: seconds spent reading images, detecting, and in the observation model.
    """

    frames: tuple[int, ...]
    observations: tuple[MarkerObservation, ...]
    rejected: tuple[RejectedObservation, ...]
    detections: tuple[FrameDetections, ...]
    timings_s: dict = field(default_factory=dict)

    def unregistered_reasons(self) -> dict[int, str]:
        """Reasons for frames that have no accepted observation at all."""
        with_obs = {o.view for o in self.observations}
        out = {}
        rejected_by_view: dict[int, list[str]] = {}
        for r in self.rejected:
            rejected_by_view.setdefault(r.view, []).append(f"marker {r.marker_id}: {r.reason}")
        for fd in self.detections:
            if fd.index in with_obs:
                continue
            notes = rejected_by_view.get(fd.index, [])
            if fd.duplicate_ids:
                notes.append(f"duplicate id(s) {list(fd.duplicate_ids)} dropped")
            if fd.unknown_size_ids:
                notes.append(f"id(s) {list(fd.unknown_size_ids)} have no size in markers.json")
            out[fd.index] = "; ".join(notes) if notes else "no marker detected"
        return out

    def report(self) -> dict:
        duplicates = [{"view": fd.index, "marker_ids": list(fd.duplicate_ids)}
                      for fd in self.detections if fd.duplicate_ids]
        unknown = sorted({i for fd in self.detections for i in fd.unknown_size_ids})
        return {
            "frames": len(self.frames),
            "detections": int(sum(len(fd.detections) for fd in self.detections)),
            "observations_accepted": len(self.observations),
            "observations_with_depth": int(sum(o.depth_used for o in self.observations)),
            "flips_corrected_by_depth": int(sum(o.chosen != 0 for o in self.observations)),
            "rejected_observations": [{"view": r.view, "marker_id": r.marker_id, "reason": r.reason}
                                      for r in self.rejected],
            "duplicate_ids": duplicates,
            "unknown_size_ids": unknown,
            "timings_s": dict(self.timings_s),
        }


def _marker_spec(dataset):
    spec = dataset.markers
    if spec is None:
        raise AcquisitionError(
            f"{dataset.root / 'markers.json'}: missing; marker registration needs the printed markers, e.g. "
            '{"dictionary": "DICT_4X4_50", "marker_length_m": 0.04}')
    return spec


class _Detectors(threading.local):
    """One ArucoDetector per thread (made on first use), so that no detector is shared between threads."""

    def __init__(self, make) -> None:
        self.make = make
        self.detector = None


@dataclass(frozen=True)
class _FrameInput:
    index: int
    image: np.ndarray            # RGB with a recorder (for logging), else grey
    found: list
    depth: np.ndarray | None
    seconds_read: float
    seconds_detect: float


def _read_and_detect(dataset, index: int, detectors, spec, *, want_depth: bool, want_color: bool) -> _FrameInput:
    """Image I/O and detection of one frame: OpenCV work that releases the GIL (run on a reader thread).

    ``detectors`` (a _Detectors) gives each thread its own detector.
    """
    if detectors.detector is None:
        detectors.detector = detectors.make()
    detector = detectors.detector
    t0 = time.perf_counter()
    if want_color:
        image = dataset.read_color(index)
    else:
        image = cv2.imread(str(dataset.color_path(index)), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise AcquisitionError(f"{dataset.color_path(index)}: cannot be read as an image")
    t1 = time.perf_counter()
    found = detect_markers(image, detector)
    t2 = time.perf_counter()
    depth = None
    if want_depth and any(spec.length_of(d.marker_id) is not None for d in found):
        depth = np.ascontiguousarray(dataset.read_depth(index), dtype=np.float32)
    t3 = time.perf_counter()
    return _FrameInput(index, image, found, depth, (t1 - t0) + (t3 - t2), t2 - t1)


def collect_observations(dataset, *, config: AcquisitionConfig = AcquisitionConfig(),
                         recorder: Recorder = NullRecorder(), frames=None) -> ObservationSet:
    """Detect markers in every frame and turn each detection into a flip-checked observation.

    Depth is read only for frames with detections (and only when ``config.use_depth``). Reading and
    detection (OpenCV, which releases the GIL) run on ``READER_THREADS`` reader threads up to
    ``_read_ahead`` frames ahead of the observation model (Python and numba), so they overlap on a
    multi-core machine; frames are consumed in order and the result does not depend on it.
    """
    spec = _marker_spec(dataset)
    dictionary = load_dictionary(spec.dictionary)
    camera: PinholeCamera = dataset.camera
    quantum = 1.0 / dataset.depth_scale
    frames = tuple(range(len(dataset))) if frames is None else tuple(frames)
    observations, rejected, detections = [], [], []
    t_read = t_detect = t_observe = 0.0
    t_start = time.perf_counter()
    read = partial(_read_and_detect, dataset, detectors=_Detectors(partial(make_detector, dictionary, config=config)), spec=spec,
                   want_depth=config.use_depth, want_color=recorder.enabled)
    with ThreadPoolExecutor(max_workers=READER_THREADS, thread_name_prefix="velvet-markers-read") as pool:
        read_ahead = _read_ahead(camera, want_color=recorder.enabled)
        pending = deque(pool.submit(read, i) for i in frames[:read_ahead])
        # gtsam, for the graph that follows, imports while the readers decode the first frames (in a
        # fresh process that and the numba kernels' first load would otherwise delay the readers)
        from . import graph  # noqa: F401
        upcoming = iter(frames[read_ahead:])
        for _ in track(range(len(frames)), description="detecting markers", total=len(frames), unit="frame"):
            frame = pending.popleft().result()
            following = next(upcoming, None)
            if following is not None:
                pending.append(pool.submit(read, following))
            t0 = time.perf_counter()
            frame_det = split_detections(frame.index, frame.found, spec.length_of)
            detections.append(frame_det)
            frame_obs = []
            for det in frame_det.detections:
                result = observe_marker(det, view=frame.index, length_m=spec.length_of(det.marker_id), camera=camera,
                                        depth_m=frame.depth, depth_quantum_m=quantum, config=config)
                (frame_obs if isinstance(result, MarkerObservation) else rejected).append(result)
            observations.extend(frame_obs)
            t_observe += time.perf_counter() - t0
            t_read += frame.seconds_read
            t_detect += frame.seconds_detect
            if recorder.enabled:
                _log_detections(recorder, frame.index, camera, frame.image, frame.found, frame_obs)
    timings = {"read_images": t_read, "detection": t_detect, "observation_model": t_observe,
               "wall": time.perf_counter() - t_start}
    return ObservationSet(frames, tuple(observations), tuple(rejected), tuple(detections), timings)


def _log_detections(recorder: Recorder, index: int, camera: PinholeCamera, color, found, frame_obs) -> None:
    recorder.set_frame(index)
    path = f"world/cameras/{index}/image"
    if index % RERUN_IMAGE_EVERY == 0:
        recorder.image(path, color)
    accepted = {o.marker_id for o in frame_obs}
    strips = [np.vstack([d.corners_px, d.corners_px[:1]]) for d in found]
    colors = np.array([_GOOD_RGB if d.marker_id in accepted else _BAD_RGB for d in found], dtype=np.uint8)
    if strips:
        recorder.lines2d(f"{path}/detections", strips, colors=colors)
        recorder.points2d(f"{path}/detections/ids", np.array([d.corners_px.mean(axis=0) for d in found]),
                          labels=[str(d.marker_id) for d in found])


def log_registration(recorder: Recorder, registration: Registration, camera: PinholeCamera) -> None:
    """rerun: markers (squares + axes), camera frusta, per-view reprojection residuals."""
    if not recorder.enabled:
        return
    m = registration.marker_map
    for marker_id in m.ids:
        T = m.T_world_marker[marker_id]
        square = marker_corners_marker(m.lengths_m[marker_id])
        recorder.transform(f"world/markers/{marker_id}", T, static=True)
        recorder.lines(f"world/markers/{marker_id}/outline", [np.vstack([square, square[:1]])], static=True)
        recorder.arrows(f"world/markers/{marker_id}/axes", np.zeros((3, 3)), np.eye(3) * m.lengths_m[marker_id],
                        colors=np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], dtype=np.uint8), static=True)
    for view in registration.views:
        recorder.set_frame(view.index)
        recorder.camera(f"world/cameras/{view.index}", camera, view.T_world_camera)
        recorder.scalar("residuals/reprojection_rms_px", view.reprojection_rms_px)
    for frame, reason in registration.unregistered.items():
        recorder.set_frame(frame)
        recorder.text("log/unregistered", f"frame {frame}: {reason}")


#: A marker id whose depth-checked observations mostly (this fraction, at least this many) say its
#: size is wrong has a wrong length in markers.json: that is an error, not a per-view rejection.
WRONG_SIZE_FRACTION = 0.5
#: Marker lengths of a scan's markers.json and of the map must agree to a micrometre (same print).
LENGTH_MATCH_TOLERANCE_M = 1e-6
WRONG_SIZE_MIN_VIEWS = 3


def _check_sizes(obs_set: ObservationSet, dataset, spec) -> None:
    scale_rejects: dict[int, list[float]] = {}
    for r in obs_set.rejected:
        if r.corner_scale is not None:
            scale_rejects.setdefault(r.marker_id, []).append(r.corner_scale)
    depth_checked: dict[int, int] = {}
    for o in obs_set.observations:
        if o.depth_used:
            depth_checked[o.marker_id] = depth_checked.get(o.marker_id, 0) + 1
    wrong = []
    for marker_id, scales in sorted(scale_rejects.items()):
        total = len(scales) + depth_checked.get(marker_id, 0)
        if len(scales) >= WRONG_SIZE_MIN_VIEWS and len(scales) >= WRONG_SIZE_FRACTION * total:
            length = spec.length_of(marker_id)
            wrong.append(f"id {marker_id}: {length * 1000:.1f} mm in markers.json, but the depth-measured range "
                         f"makes it {length * (1 + float(np.median(scales))) * 1000:.1f} mm in {len(scales)} of "
                         f"{total} views")
    if wrong:
        raise AcquisitionError(f"{dataset.root / 'markers.json'}: wrong marker length - " + "; ".join(wrong)
                               + ". Measure the printed black squares and fix marker_length_m / marker_lengths_m")


def _check_any(obs_set: ObservationSet, dataset, spec) -> None:
    _check_sizes(obs_set, dataset, spec)
    if obs_set.observations:
        return
    n_det = sum(len(fd.detections) for fd in obs_set.detections)
    unknown = sorted({i for fd in obs_set.detections for i in fd.unknown_size_ids})
    if unknown and n_det == 0:
        raise AcquisitionError(
            f"{dataset.root / 'markers.json'}: detected marker id(s) {unknown} have no size (no 'marker_length_m' "
            "default and not in 'marker_lengths_m'); add their side length in metres")
    if n_det == 0:
        raise AcquisitionError(
            f"{dataset.root}: no {spec.dictionary} marker detected in any of {len(obs_set.frames)} frames; check "
            "'dictionary' in markers.json and that the markers are in view and in focus")
    reasons = sorted({r.reason for r in obs_set.rejected})[:3]
    raise AcquisitionError(f"{dataset.root}: {n_det} marker detection(s), but none gave a usable pose "
                           f"({'; '.join(reasons)})")


def build_marker_map(dataset, *, config: AcquisitionConfig = AcquisitionConfig(),
                     recorder: Recorder = NullRecorder()) -> Registration:
    """Marker map and every view's pose from one sequence (training or single-sequence mode)."""
    from .graph import solve_marker_graph

    spec = _marker_spec(dataset)
    obs_set = collect_observations(dataset, config=config, recorder=recorder)
    _check_any(obs_set, dataset, spec)
    t0 = time.perf_counter()
    registration = solve_marker_graph(obs_set.observations, frames=obs_set.frames, camera=dataset.camera,
                                      dictionary=spec.dictionary, config=config,
                                      unregistered=obs_set.unregistered_reasons())
    timings = dict(obs_set.timings_s, graph=time.perf_counter() - t0)
    report = {"mode": "build", "dataset": str(dataset.root), "detection": obs_set.report() | {"timings_s": timings},
              "graph": registration.report, "unregistered": {str(k): v for k, v in registration.unregistered.items()}}
    registration = Registration(registration.marker_map, registration.views, registration.unregistered, report)
    log_registration(recorder, registration, dataset.camera)
    return registration


def register_views(dataset, marker_map: MarkerMap, *, config: AcquisitionConfig = AcquisitionConfig(),
                   recorder: Recorder = NullRecorder()) -> Registration:
    """T_world_camera of every view of ``dataset`` that sees a marker of the fixed ``marker_map``."""
    from .graph import register_with_map

    spec = _marker_spec(dataset)
    if spec.dictionary != marker_map.dictionary:
        raise AcquisitionError(f"{dataset.root / 'markers.json'}: dictionary {spec.dictionary} differs from the map's "
                               f"{marker_map.dictionary}; register against a map of the same markers")
    obs_set = collect_observations(dataset, config=config, recorder=recorder)
    _check_any(obs_set, dataset, spec)
    mismatched = sorted({o.marker_id for o in obs_set.observations if o.marker_id in marker_map.lengths_m
                         and abs(o.length_m - marker_map.lengths_m[o.marker_id]) > LENGTH_MATCH_TOLERANCE_M})
    if mismatched:
        raise AcquisitionError(f"{dataset.root / 'markers.json'}: marker length of id(s) {mismatched} differs from "
                               "the map's; use the same markers.json as the training sequence")
    t0 = time.perf_counter()
    registration = register_with_map(obs_set.observations, marker_map, frames=obs_set.frames, camera=dataset.camera,
                                     config=config, unregistered=obs_set.unregistered_reasons())
    timings = dict(obs_set.timings_s, graph=time.perf_counter() - t0)
    report = {"mode": "register", "dataset": str(dataset.root), "detection": obs_set.report() | {"timings_s": timings},
              "graph": registration.report, "unregistered": {str(k): v for k, v in registration.unregistered.items()}}
    registration = Registration(registration.marker_map, registration.views, registration.unregistered, report)
    log_registration(recorder, registration, dataset.camera)
    return registration
