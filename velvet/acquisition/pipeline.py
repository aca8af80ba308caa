"""From a recorded dataset to marker observations, a marker map and registered views.

``build_marker_map`` (training sequence, or single-sequence mode: map and views together) and
``register_views`` (views against a fixed map) are the stage's public API (CONTRACTS.md).

Both run :func:`calibrated_observations`: a first pass of detection and the observation model on the
raw depth measures the recording's depth scale and offset (from the markers' known sizes) and its
depth noise (level and spatial correlation); a second pass over the same detections corrects the
depth and uses the measured noise. The correction is returned with the registration
(``Registration.depth_correction`` / ``corrected_dataset``) so that fusion integrates the same depth.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from functools import partial

import cv2
import numpy as np

from ..camera import PinholeCamera
from ..errors import AcquisitionError, DatasetError
from ..progress import track
from ..viz import NullRecorder, Recorder
from .config import AcquisitionConfig
from .detection import FrameDetections, detect_markers, load_dictionary, make_detector, split_detections
from .markermap import MarkerMap, Registration
from .calibration import DepthCorrection, DepthNoiseEstimate
from .diagnosis import FaultDiagnosis, diagnose_range_mismatch
from .observation import MarkerObservation, RejectedObservation, marker_corners_marker, observe_marker

log = logging.getLogger(__name__)

__all__ = ["ObservationSet", "collect_observations", "build_marker_map", "register_views", "log_registration"]

#: Corner-size check of the first pass of calibrated_observations: wide enough for any depth scale
#: that is not refused (depth_scale_min/max 0.9-1.1) plus the corners' blur shrink.
FIRST_PASS_MAX_CORNER_SCALE_ERROR = 0.25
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


def _check_frame_size(dataset, index: int, what: str, shape, path) -> None:
    """Every frame's colour and depth must have camera.json's size (not only the first frame's):
    the corners, the depth samples and the intrinsics all assume it."""
    camera = dataset.camera
    if tuple(shape) != (camera.height, camera.width):
        raise DatasetError(f"{path}: frame {index}'s {what} image is {shape[1]}x{shape[0]}, but camera.json says "
                           f"{camera.width}x{camera.height}; every frame must have the camera's size (resize or "
                           "re-register the frame, or drop it from the recording)")


def _read_and_detect(dataset, index: int, detectors, spec, *, want_depth: bool, want_color: bool,
                     edge_corners: bool = False) -> _FrameInput:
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
    _check_frame_size(dataset, index, "colour", image.shape[:2], dataset.color_path(index))
    found = detect_markers(image, detector, edge_corners=edge_corners)
    t2 = time.perf_counter()
    depth = None
    if want_depth and any(spec.length_of(d.marker_id) is not None for d in found):
        depth = np.ascontiguousarray(dataset.read_depth(index), dtype=np.float32)
        _check_frame_size(dataset, index, "depth", depth.shape, dataset.depth_path(index))
    t3 = time.perf_counter()
    return _FrameInput(index, image, found, depth, (t1 - t0) + (t3 - t2), t2 - t1)


def collect_observations(dataset, *, config: AcquisitionConfig = AcquisitionConfig(),
                         recorder: Recorder = NullRecorder(), frames=None,
                         depth_correction: DepthCorrection | None = None) -> ObservationSet:
    """Detect markers in every frame and turn each detection into a flip-checked observation.

    ``depth_correction`` is applied to every depth image before the observation model (see
    :func:`calibrated_observations`, which estimates it). With ``config.calibrate_depth`` the
    detections carry edge-fitted corners (the size ranges the calibration needs).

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
                   want_depth=config.use_depth, want_color=recorder.enabled,
                   edge_corners=config.calibrate_depth or config.pose_corners == "edges")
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
            depth = frame.depth
            if depth is not None and depth_correction is not None and not depth_correction.is_identity:
                depth = depth_correction.apply(depth)
            for det in frame_det.detections:
                result = observe_marker(det, view=frame.index, length_m=spec.length_of(det.marker_id), camera=camera,
                                        depth_m=depth, depth_quantum_m=quantum, config=config)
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


def reobserve(dataset, obs_set: ObservationSet, *, config: AcquisitionConfig,
              depth_correction: DepthCorrection | None) -> ObservationSet:
    """The observation model again on ``obs_set``'s detections (no new detection), with the depth
    corrected and ``config``'s noise model: the second pass of :func:`calibrated_observations`."""
    spec = _marker_spec(dataset)
    camera: PinholeCamera = dataset.camera
    quantum = 1.0 / dataset.depth_scale
    t_start = time.perf_counter()
    with_detections = [fd for fd in obs_set.detections if fd.detections]

    def read(fd):
        if not config.use_depth:
            return None
        depth = np.ascontiguousarray(dataset.read_depth(fd.index), dtype=np.float32)
        _check_frame_size(dataset, fd.index, "depth", depth.shape, dataset.depth_path(fd.index))
        if depth_correction is not None and not depth_correction.is_identity:
            depth = np.ascontiguousarray(depth_correction.apply(depth), dtype=np.float32)
        return depth

    observations, rejected = [], []
    t_observe = 0.0
    with ThreadPoolExecutor(max_workers=READER_THREADS, thread_name_prefix="velvet-markers-reread") as pool:
        read_ahead = _read_ahead(camera, want_color=False)
        pending = deque(pool.submit(read, fd) for fd in with_detections[:read_ahead])
        upcoming = iter(with_detections[read_ahead:])
        for fd in with_detections:
            depth = pending.popleft().result()
            following = next(upcoming, None)
            if following is not None:
                pending.append(pool.submit(read, following))
            t0 = time.perf_counter()
            for det in fd.detections:
                result = observe_marker(det, view=fd.index, length_m=spec.length_of(det.marker_id), camera=camera,
                                        depth_m=depth, depth_quantum_m=quantum, config=config)
                (observations if isinstance(result, MarkerObservation) else rejected).append(result)
            t_observe += time.perf_counter() - t0
    timings = dict(obs_set.timings_s)
    timings["observation_model_second_pass"] = t_observe
    timings["second_pass_wall"] = time.perf_counter() - t_start
    return ObservationSet(obs_set.frames, tuple(observations), tuple(rejected), obs_set.detections, timings)


@dataclass(frozen=True)
class CalibratedObservations:
    """Observations after depth self-calibration and noise estimation (:func:`calibrated_observations`).

    Attributes:
        observations: the final ObservationSet (depth corrected, noise model adjusted).
        config: the config the final observations were made with (sigma_z / correlation factor
            as estimated, when ``estimate_depth_noise``).
        depth_correction: the estimate (``applied`` says whether the depth was corrected), or None.
        depth_noise: the noise estimate, or None.
        report: JSON-able summary (estimates, warnings, size check).
    """

    observations: ObservationSet
    config: AcquisitionConfig
    depth_correction: DepthCorrection | None
    depth_noise: DepthNoiseEstimate | None
    report: dict


def calibrated_observations(dataset, *, config: AcquisitionConfig = AcquisitionConfig(),
                            recorder: Recorder = NullRecorder()) -> CalibratedObservations:
    """Observations of a recording with its depth self-calibrated (velvet.acquisition.calibration).

    First pass: detection, edge-fitted corners and the observation model on the raw depth. From it,
    the depth scale/offset (``calibrate_depth``) and the noise level/correlation
    (``estimate_depth_noise``) are estimated; if either is on, the observation model runs again on
    the same detections with the depth corrected and the noise model adjusted. A scale outside
    [depth_scale_min, depth_scale_max] or an offset beyond depth_offset_max_m is refused; beyond the
    warning limits it is logged with the figure (and kept in the report).

    Raises:
        AcquisitionError: an implausible depth correction.
    """
    from .calibration import estimate_depth_correction, estimate_depth_noise, noise_adjusted_config, radial_term_test

    # the first pass only feeds the estimates: a depth scale error must not get its observations
    # rejected as a wrong marker size before it is measured
    first_config = (replace(config, max_corner_scale_error=FIRST_PASS_MAX_CORNER_SCALE_ERROR)
                    if config.calibrate_depth and config.use_depth else config)
    first = collect_observations(dataset, config=first_config, recorder=recorder)
    report: dict = {"enabled": config.calibrate_depth, "noise_estimation": config.estimate_depth_noise,
                    "warnings": []}
    correction = noise = None
    final_config = config
    if config.estimate_depth_noise and config.use_depth:
        noise = estimate_depth_noise(first.observations)
        final_config = noise_adjusted_config(config, noise)
        report["depth_noise"] = None if noise is None else noise.to_dict()
        report["depth_correlation_factor_used"] = final_config.depth_correlation_factor
        report["depth_sigma_scale_used"] = final_config.depth_sigma_constant_m / config.depth_sigma_constant_m
    if config.calibrate_depth and config.use_depth:
        correction = estimate_depth_correction(first.observations + first.rejected, config)
        lengths = sorted({round(o.length_m, 9) for o in first.observations + first.rejected
                          if hasattr(o, "length_m")}) or sorted({round(v, 9) for v in
                                                                  _marker_spec(dataset).marker_lengths_m.values()})
        if correction is None:
            _diagnose_missing_depth(dataset, first, first_config, report, lengths)
            report["warnings"].append("depth not self-calibrated: too few marker observations with both edge-fitted "
                                      f"corners and depth (need {config.depth_calibration_min_observations})")
            log.warning("%s: %s", dataset.root, report["warnings"][-1])
        else:
            diagnosis = diagnose_range_mismatch(first.observations + first.rejected, depth_scale=dataset.depth_scale,
                                                lengths_m=lengths)
            report["fault_diagnosis"] = None if diagnosis is None else diagnosis.to_dict()
            _judge_correction(dataset, correction, config, report, lengths, diagnosis)
            if diagnosis is not None and diagnosis.likely == "intrinsics":
                # a scale near 1 can hide intrinsics that bend every ray: say so, with the figure
                message = f"marker sizes and depth disagree from marker to marker - {diagnosis.describe()}"
                report["warnings"].append(message)
                log.warning("%s: %s", dataset.root, message)
            correction = replace(correction, applied=True)
            log.info("%s: %s", dataset.root, correction.describe())
            radial = radial_term_test(first.observations, correction, config, dataset.camera)
            report["radial_term"] = radial
            if radial is not None and radial["significant"]:
                message = (f"the depth error grows with the image radius: {1000 * radial['k_per_rho2']:+.2f} +- "
                           f"{1000 * radial['k_sigma']:.2f} mm per metre of range per unit rho^2 (not corrected: only "
                           "scale and offset are); calibrate the sensor's depth distortion")
                report["warnings"].append(message)
                log.warning("%s: %s", dataset.root, message)
        report["depth_correction"] = None if correction is None else correction.to_dict()
    if correction is None and final_config is config and first_config is config:
        return CalibratedObservations(first, config, None, noise, report)
    # the noise statistics are estimated from the first pass only: the second pass does not compute
    # them again (on a 60-view scan that was ~1 s of unused work)
    second = reobserve(dataset, first, config=replace(final_config, estimate_depth_noise=False),
                       depth_correction=correction)
    return CalibratedObservations(second, final_config, correction, noise, report)


#: Range limits of the diagnostic pass when no observation had usable depth: wide enough that depth in
#: wrong units (2x, 5x, 10x off) still gives a plane to compare with the markers.
DIAGNOSIS_DEPTH_RANGE_M = (0.02, 50.0)


def _diagnose_missing_depth(dataset, first, config: AcquisitionConfig, report: dict, lengths: list[float]) -> None:
    """Markers were seen but (almost) none had usable depth: find out whether the depth units are wrong.

    The observation model runs once more on the same detections with the sensor's range limits lifted;
    a common, round depth-to-marker range ratio is refused as wrong depth units (the scan would fuse
    depth that is off by that factor), anything else is reported with the evidence.
    """
    wide = replace(config, depth_min_range_m=DIAGNOSIS_DEPTH_RANGE_M[0], depth_max_range_m=DIAGNOSIS_DEPTH_RANGE_M[1])
    probe = reobserve(dataset, first, config=wide, depth_correction=None)
    diagnosis = diagnose_range_mismatch(probe.observations + probe.rejected, depth_scale=dataset.depth_scale,
                                        lengths_m=lengths)
    report["fault_diagnosis"] = None if diagnosis is None else diagnosis.to_dict()
    if diagnosis is None:
        return
    if diagnosis.likely == "depth_scale":
        raise AcquisitionError(f"{dataset.root / 'camera.json'}: the depth does not fit the markers - "
                               f"{diagnosis.describe()}")
    if abs(diagnosis.ratio - 1.0) > config.depth_scale_warn:
        message = f"the depth does not fit the markers - {diagnosis.describe()}"
        report["warnings"].append(message)
        log.warning("%s: %s", dataset.root, message)


def _implied_lengths(lengths: list[float], scale: float) -> str:
    return ", ".join(f"a {1000 * L:.1f} mm marker {1000 * L * scale:.1f} mm" for L in lengths[:3])


def _judge_correction(dataset, correction: DepthCorrection, config: AcquisitionConfig, report: dict,
                      lengths: list[float], diagnosis: FaultDiagnosis | None = None) -> None:
    scale, offset = correction.scale, correction.offset_m
    verdict = "" if diagnosis is None else f" ({diagnosis.describe()})"
    if not config.depth_scale_min <= scale <= config.depth_scale_max or abs(offset) > config.depth_offset_max_m:
        raise AcquisitionError(
            f"{dataset.root}: implausible depth self-calibration, {correction.describe()}: beyond depth scale "
            f"{config.depth_scale_min}-{config.depth_scale_max} / offset +-{config.depth_offset_max_m * 1000:.0f} mm. "
            f"A wrong marker length in markers.json, or wrong depth units: if the depth is right, every marker is "
            f"{100 * (1 / scale - 1):+.1f} % off its length in markers.json (the depth-measured range makes "
            f"{_implied_lengths(lengths, scale)}); measure the printed black square and fix marker_length_m, "
            "or check depth_scale in camera.json" + verdict)
    if abs(scale - 1) > config.depth_scale_warn or abs(offset) > config.depth_offset_warn_m:
        message = (f"large depth error measured: {correction.describe()} (warning limits +-"
                   f"{100 * config.depth_scale_warn:.1f} %, +-{config.depth_offset_warn_m * 1000:.0f} mm); the depth is "
                   f"corrected. If the sensor is in fact right, the markers are {100 * (1 / scale - 1):+.1f} % off their "
                   f"markers.json length (the depth-measured range makes {_implied_lengths(lengths, scale)}) - "
                   "measure one" + verdict)
        report["warnings"].append(message)
        log.warning("%s: %s", dataset.root, message)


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
        recorder.scalar("plots/markers/reprojection_rms_px", view.reprojection_rms_px)
    for frame, reason in registration.unregistered.items():
        recorder.set_frame(frame)
        recorder.text("log/unregistered", f"frame {frame}: {reason}")


#: A marker id whose depth-checked observations mostly (this fraction, at least this many) say its
#: size is wrong has a wrong length in markers.json: that is an error, not a per-view rejection.
WRONG_SIZE_FRACTION = 0.5
#: Marker lengths of a scan's markers.json and of the map must agree to a micrometre (same print).
LENGTH_MATCH_TOLERANCE_M = 1e-6
WRONG_SIZE_MIN_VIEWS = 3


def _check_sizes(obs_set: ObservationSet, dataset, spec, diagnosis: dict | None = None) -> None:
    """Refuse marker ids whose depth-checked observations mostly say the size is wrong; where the
    recording's fault diagnosis (``report["fault_diagnosis"]``) blames the intrinsics instead (the
    size-to-depth ratio varying from marker to marker, as a wrong fx does), the error says so."""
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
    if wrong and diagnosis is not None and diagnosis.get("likely") == "intrinsics":
        raise AcquisitionError(f"{dataset.root / 'camera.json'}: marker sizes and depth disagree ("
                               + "; ".join(wrong) + f") - {FaultDiagnosis(**diagnosis).describe()}")
    if wrong:
        raise AcquisitionError(f"{dataset.root / 'markers.json'}: wrong marker length - " + "; ".join(wrong)
                               + ". Measure the printed black squares and fix marker_length_m / marker_lengths_m")


def _check_any(obs_set: ObservationSet, dataset, spec, diagnosis: dict | None = None) -> None:
    _check_sizes(obs_set, dataset, spec, diagnosis)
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


def _check_marker_sizes(calibrated: CalibratedObservations, dataset, spec) -> None:
    """Refuse markers whose edge-measured size disagrees with the (corrected) depth by more than the
    recording's size noise allows, naming each with the length its observations imply."""
    from .calibration import marker_size_check

    if not (calibrated.config.use_depth and calibrated.config.calibrate_depth):
        return  # uncalibrated depth: a size disagreement cannot be told from a depth scale error
    lengths = {o.marker_id: o.length_m for o in calibrated.observations.observations}
    # the final observations were made on the corrected depth already (or there is no correction)
    flagged = marker_size_check(calibrated.observations.observations, None, lengths, calibrated.config)
    calibrated.report["marker_size_check"] = flagged
    if flagged:
        raise AcquisitionError(
            f"{dataset.root / 'markers.json'}: marker size disagrees with depth - "
            + "; ".join(f"id {f['marker_id']}: {f['length_m'] * 1000:.1f} mm in markers.json, the depth-measured "
                        f"range makes it {f['estimated_length_m'] * 1000:.1f} mm ({100 * f['relative_error']:+.1f} % "
                        f"+- {100 * f['sigma']:.1f} %, {f['views']} views)" for f in flagged)
            + ". Measure the printed black squares and fix marker_length_m / marker_lengths_m")


def build_marker_map(dataset, *, config: AcquisitionConfig = AcquisitionConfig(),
                     recorder: Recorder = NullRecorder()) -> Registration:
    """Marker map and every view's pose from one sequence (training or single-sequence mode)."""
    from .graph import solve_marker_graph

    spec = _marker_spec(dataset)
    calibrated = calibrated_observations(dataset, config=config, recorder=recorder)
    obs_set, config = calibrated.observations, calibrated.config
    _check_any(obs_set, dataset, spec, calibrated.report.get("fault_diagnosis"))
    _check_marker_sizes(calibrated, dataset, spec)
    t0 = time.perf_counter()
    registration = solve_marker_graph(obs_set.observations, frames=obs_set.frames, camera=dataset.camera,
                                      dictionary=spec.dictionary, config=config,
                                      unregistered=obs_set.unregistered_reasons())
    timings = dict(obs_set.timings_s, graph=time.perf_counter() - t0)
    report = {"mode": "build", "dataset": str(dataset.root), "detection": obs_set.report() | {"timings_s": timings},
              "depth_calibration": calibrated.report, "graph": registration.report,
              "unregistered": {str(k): v for k, v in registration.unregistered.items()}}
    marker_map = _with_scale_uncertainty(registration.marker_map, calibrated.depth_correction)
    registration = Registration(marker_map, registration.views, registration.unregistered, report,
                                calibrated.depth_correction)
    log_registration(recorder, registration, dataset.camera)
    return registration


def _with_scale_uncertainty(marker_map: MarkerMap, correction: DepthCorrection | None) -> MarkerMap:
    """The map with the depth scale's uncertainty added to its covariances: the whole map scales
    with the depth about the reference marker, so a scale error e moves marker m by e t_m (t_m its
    position in the world = reference frame) - common to all observations, which the graph's
    covariances (independent observations) cannot contain. Marker-frame translation block.

    Only the scale's variance given the offset counts: a common range offset moves every marker of a
    view along its ray by the same amount, which over a view's narrow field is a shift of that camera
    along its axis, taken up by the camera pose, not a distortion of the map. With the offset fitted,
    scale and offset are ~98 % correlated over a recording's ranges, and the marginal scale variance
    made the map covariances ~2.5x too large in translation (map NEES 1.9-2.6 where 6 is expected)."""
    if correction is None or not correction.scale_sigma > 0:
        return marker_map
    rho = correction.correlation if correction.offset_fitted else 0.0
    variance = correction.scale_sigma ** 2 * (1.0 - min(rho * rho, 1.0))
    covariance = {}
    for m, T in marker_map.T_world_marker.items():
        t_marker = T[:3, :3].T @ T[:3, 3]  # the displacement e t_world, in the marker frame
        cov = np.array(marker_map.covariance[m], dtype=np.float64, copy=True)
        cov[3:, 3:] += variance * np.outer(t_marker, t_marker)
        covariance[m] = cov
    return MarkerMap(marker_map.reference_id, marker_map.T_world_marker, covariance, marker_map.lengths_m,
                     marker_map.dictionary)


def register_views(dataset, marker_map: MarkerMap, *, config: AcquisitionConfig = AcquisitionConfig(),
                   recorder: Recorder = NullRecorder()) -> Registration:
    """T_world_camera of every view of ``dataset`` that sees a marker of the fixed ``marker_map``."""
    from .graph import register_with_map

    spec = _marker_spec(dataset)
    if spec.dictionary != marker_map.dictionary:
        raise AcquisitionError(f"{dataset.root / 'markers.json'}: dictionary {spec.dictionary} differs from the map's "
                               f"{marker_map.dictionary}; register against a map of the same markers")
    calibrated = calibrated_observations(dataset, config=config, recorder=recorder)
    obs_set, config = calibrated.observations, calibrated.config
    _check_any(obs_set, dataset, spec, calibrated.report.get("fault_diagnosis"))
    _check_marker_sizes(calibrated, dataset, spec)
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
              "depth_calibration": calibrated.report, "graph": registration.report,
              "unregistered": {str(k): v for k, v in registration.unregistered.items()}}
    registration = Registration(registration.marker_map, registration.views, registration.unregistered, report,
                                calibrated.depth_correction)
    log_registration(recorder, registration, dataset.camera)
    return registration
