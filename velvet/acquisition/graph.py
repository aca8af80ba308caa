"""The gtsam marker graph: marker and camera poses from per-observation pose constraints.

Factor choice: Pose3 between-factors, one per observation, X_view -> L_marker with the measured
T_camera_marker and that observation's 6x6 covariance (velvet.acquisition.observation) as a
Gaussian noise model, wrapped in a robust kernel. The alternative, projection factors on the four
corners plus depth factors, carries no more information: the four corners and the depth plane of
one marker constrain nothing but that one relative pose, and the observation model already is their
joint maximum-likelihood fit (with the corner-size nuisance marginalised and the depth summarised
exactly by its plane's information), whose Laplace covariance is what those factors would
contribute to first order. Between-factors are 4x fewer than corner factors (gtsam 4.3 on 2 cores:
LM ~50 ms vs ~220 ms for 200 views x 20 markers), need no custom depth factor in Python, and give
one whitened 6-D residual per observation that a chi-square test can judge - how moved markers and
misread ids are found. What is lost is relinearising the corners at the final pose; with IPPE +
Gauss-Newton per observation the per-observation optimum is already the linearisation point.

Variables: ``x<i>`` = T_world_camera of frame i, ``l<id>`` = T_world_marker. The reference
marker is held at the identity by a tight prior, which fixes the gauge (world = reference marker
frame). Levenberg-Marquardt; then gtsam.Marginals for every marker's (and view's) covariance.

Consistency: after each solve, an observation whose whitened error exceeds ``outlier_chi2`` and
that is also off by ``outlier_min_translation_m`` or ``outlier_min_rotation_deg`` is dropped and
the graph re-solved (at most ``max_outlier_rounds`` times); dropped observations are reported, and
a marker with several dropped observations that agree among themselves is reported as moved.
"""

from __future__ import annotations

import logging
import re
from collections import defaultdict
from dataclasses import dataclass
from typing import Sequence

import gtsam
import numpy as np

from .. import geometry
from ..camera import PinholeCamera
from ..errors import AcquisitionError
from .config import AcquisitionConfig
from .markermap import MarkerMap, Registration, RegisteredView
from .observation import MarkerObservation, marker_corners_marker

log = logging.getLogger(__name__)

__all__ = ["solve_marker_graph", "register_with_map", "batch_residuals", "medoid_pose"]

#: Metres per radian when ranking candidate poses by a single distance (a 0.1 m marker-to-camera
#: lever arm turns 1 rad into 0.1 m): used only to pick the medoid of initial guesses.
MEDOID_METRES_PER_RADIAN = 0.1
_SYMBOL_RE = re.compile(r"Symbol:\s*([a-z])(\d+)")


def _X(view: int) -> int:
    return gtsam.symbol("x", int(view))


def _L(marker_id: int) -> int:
    return gtsam.symbol("l", int(marker_id))


def _describe_key(message: str) -> str:
    match = _SYMBOL_RE.search(message)
    if not match:
        return "an unknown variable"
    kind, number = match.groups()
    return f"marker {number}" if kind == "l" else f"view {number}"


def _gtsam_call(what: str, function, *args):
    """Run a gtsam call, turning its indeterminant-system exception into an AcquisitionError."""
    try:
        return function(*args)
    except RuntimeError as error:
        message = str(error)
        if "ndetermina" in message:
            raise AcquisitionError(
                f"{what}: the marker graph is underdetermined near {_describe_key(message)} (gtsam "
                "IndeterminantLinearSystemException); that pose is not constrained by the observations - "
                "record more views of it or drop it") from None
        first_line = message.splitlines()[0] if message else "no message"
        raise AcquisitionError(f"{what}: gtsam failed ({first_line})") from None


def medoid_pose(poses: Sequence[np.ndarray]) -> np.ndarray:
    """The pose with the smallest summed distance to the others (robust to a minority of outliers)."""
    if len(poses) == 1:
        return np.asarray(poses[0])
    P = np.stack(poses)
    t = P[:, :3, 3]
    dt = np.linalg.norm(t[:, None] - t[None], axis=2)
    R = P[:, :3, :3]
    cos = (np.einsum("aij,bij->ab", R, R) - 1.0) / 2.0
    dr = np.arccos(np.clip(cos, -1.0, 1.0))
    return P[int(np.argmin((dt + MEDOID_METRES_PER_RADIAN * dr).sum(axis=1)))]


def batch_residuals(observations: Sequence[MarkerObservation], T_world_camera: np.ndarray, T_world_marker: np.ndarray,
                    *, extra_covariance: np.ndarray | None = None, camera: PinholeCamera | None = None) -> dict:
    """How far each observation is from solved poses, for K observations at once.

    Args:
        T_world_camera, T_world_marker: (K, 4, 4) the solved poses of each observation's view and marker.
        extra_covariance: (K, 6, 6) added to each observation covariance (e.g. the map marker's), or None.
        camera: with it, also the corner reprojection errors.
    Returns:
        {"chi2": (K,) whitened squared 6-D error Log(T_measured^-1 T_predicted),
         "translation_m": (K,), "rotation_rad": (K,), "reprojection_sq_px2": (K, 4) (with camera)}
    """
    K = len(observations)
    if K == 0:
        return {"chi2": np.zeros(0), "translation_m": np.zeros(0), "rotation_rad": np.zeros(0),
                "reprojection_sq_px2": np.zeros((0, 4))}
    measured = np.stack([o.T_camera_marker for o in observations])
    predicted = geometry.invert(T_world_camera) @ T_world_marker
    error = geometry.log_se3(geometry.invert(measured) @ predicted)
    cov = np.stack([o.covariance for o in observations])
    if extra_covariance is not None:
        cov = cov + extra_covariance
    chi2 = np.einsum("ki,ki->k", error, np.linalg.solve(cov, error[:, :, None])[:, :, 0])
    out = {"chi2": chi2, "translation_m": np.linalg.norm(predicted[:, :3, 3] - measured[:, :3, 3], axis=1),
           "rotation_rad": np.linalg.norm(error[:, :3], axis=1)}
    if camera is not None:
        corners = np.stack([marker_corners_marker(o.length_m) for o in observations])  # (K, 4, 3)
        pc = np.einsum("kij,knj->kni", predicted[:, :3, :3], corners) + predicted[:, None, :3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([camera.fx * pc[..., 0] / pc[..., 2] + camera.cx,
                           camera.fy * pc[..., 1] / pc[..., 2] + camera.cy], axis=-1)
        sq = np.sum((uv - np.stack([o.corners_px for o in observations])) ** 2, axis=-1)
        sq[np.any(pc[..., 2] <= 0, axis=1)] = np.inf
        out["reprojection_sq_px2"] = sq
    return out


def _outliers(residuals: dict, config: AcquisitionConfig) -> np.ndarray:
    return np.flatnonzero((residuals["chi2"] > config.outlier_chi2)
                          & ((residuals["translation_m"] > config.outlier_min_translation_m)
                             | (np.degrees(residuals["rotation_rad"]) > config.outlier_min_rotation_deg)))


def _reason(residuals: dict, i: int, config: AcquisitionConfig, suffix: str) -> str:
    return (f"inconsistent with the map: chi2 {residuals['chi2'][i]:.1f} > {config.outlier_chi2}, "
            f"{residuals['translation_m'][i] * 1000:.1f} mm, "
            f"{np.degrees(residuals['rotation_rad'][i]):.2f} deg{suffix}")


def _row(residuals: dict, i: int) -> dict:
    return {"translation_mm": float(residuals["translation_m"][i] * 1000),
            "rotation_deg": float(np.degrees(residuals["rotation_rad"][i])), "chi2": float(residuals["chi2"][i])}


def _components(observations: Sequence[MarkerObservation]) -> list[tuple[set[int], set[int]]]:
    """Connected components of the bipartite view-marker graph: [(views, marker ids)], largest first."""
    parent: dict = {}

    def find(a):
        while parent.setdefault(a, a) != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for obs in observations:
        ra, rb = find(("v", obs.view)), find(("m", obs.marker_id))
        if ra != rb:
            parent[ra] = rb
    groups: dict = defaultdict(lambda: (set(), set()))
    for node in list(parent):
        kind, value = node
        groups[find(node)][0 if kind == "v" else 1].add(value)
    return sorted(groups.values(), key=lambda g: (-len(g[1]), -len(g[0]), min(g[1]) if g[1] else 0))


def _robust_noise(covariance: np.ndarray, config: AcquisitionConfig):
    gaussian = gtsam.noiseModel.Gaussian.Covariance(np.asarray(covariance, dtype=np.float64))
    if config.robust_kernel == "none":
        return gaussian
    estimator = (gtsam.noiseModel.mEstimator.Huber.Create(config.robust_threshold) if config.robust_kernel == "huber"
                 else gtsam.noiseModel.mEstimator.Cauchy.Create(config.robust_threshold))
    return gtsam.noiseModel.Robust.Create(estimator, gaussian)


def _lm(graph, initial, config: AcquisitionConfig, what: str):
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(config.lm_max_iterations)
    params.setRelativeErrorTol(config.lm_relative_error_tol)
    params.setAbsoluteErrorTol(0.0)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
    result = _gtsam_call(what, optimizer.optimize)
    return result, optimizer.iterations()


def _initialise(observations: Sequence[MarkerObservation], reference_id: int):
    """Initial T_world_camera / T_world_marker by breadth-first waves from the reference marker.

    Each newly reached node takes the medoid of the guesses from all its already-known neighbours, so
    one bad observation does not derail the start.
    """
    by_view, by_marker = defaultdict(list), defaultdict(list)
    for obs in observations:
        by_view[obs.view].append(obs)
        by_marker[obs.marker_id].append(obs)
    markers = {reference_id: np.eye(4)}
    views: dict[int, np.ndarray] = {}
    frontier_markers = {reference_id}
    while frontier_markers:
        new_views = {o.view for m in frontier_markers for o in by_marker[m] if o.view not in views}
        for v in sorted(new_views):
            guesses = [markers[o.marker_id] @ geometry.invert(o.T_camera_marker) for o in by_view[v]
                       if o.marker_id in markers]
            views[v] = medoid_pose(guesses)
        new_markers = {o.marker_id for v in new_views for o in by_view[v] if o.marker_id not in markers}
        for m in sorted(new_markers):
            guesses = [views[o.view] @ o.T_camera_marker for o in by_marker[m] if o.view in views]
            markers[m] = medoid_pose(guesses)
        frontier_markers = new_markers
    return views, markers


@dataclass
class _Solution:
    views: dict[int, np.ndarray]
    markers: dict[int, np.ndarray]
    graph: object
    values: object
    iterations: int


def _solve(observations: Sequence[MarkerObservation], reference_id: int, config: AcquisitionConfig) -> _Solution:
    init_views, init_markers = _initialise(observations, reference_id)
    graph = gtsam.NonlinearFactorGraph()
    for obs in observations:
        graph.add(gtsam.BetweenFactorPose3(_X(obs.view), _L(obs.marker_id), gtsam.Pose3(obs.T_camera_marker),
                                           _robust_noise(obs.covariance, config)))
    graph.add(gtsam.PriorFactorPose3(_L(reference_id), gtsam.Pose3(),
                                     gtsam.noiseModel.Isotropic.Sigma(6, config.reference_prior_sigma)))
    initial = gtsam.Values()
    for v, T in init_views.items():
        initial.insert(_X(v), gtsam.Pose3(T))
    for m, T in init_markers.items():
        initial.insert(_L(m), gtsam.Pose3(T))
    result, iterations = _lm(graph, initial, config, "marker graph")
    views = {v: result.atPose3(_X(v)).matrix() for v in init_views}
    markers = {m: result.atPose3(_L(m)).matrix() for m in init_markers}
    return _Solution(views, markers, graph, result, iterations)


def _choose_reference(observations: Sequence[MarkerObservation], config: AcquisitionConfig) -> int:
    seen = sorted({o.marker_id for o in observations})
    if config.reference_id is not None:
        if config.reference_id not in seen:
            raise AcquisitionError(f"reference_id {config.reference_id} is not seen in any view "
                                   f"(markers seen: {seen}); "
                                   "pick one of those or omit it to use the best-observed marker")
        return int(config.reference_id)
    _views, markers_seen = _components(observations)[0]
    # every pose is expressed in the reference marker's frame, and nothing but its own observations
    # fixes its orientation: take the marker with the most rotation information (sum over its
    # observations of the inverse rotation variances), ties to the lowest id
    information = defaultdict(float)
    views_of = defaultdict(set)
    for o in observations:
        information[o.marker_id] += float(np.trace(np.linalg.inv(o.covariance[:3, :3])))
        views_of[o.marker_id].add(o.view)
    # a marker seen in too few views is left out of the map: it cannot be the reference either
    candidates = [m for m in markers_seen if len(views_of[m]) >= config.min_views_per_marker] or list(markers_seen)
    return min(candidates, key=lambda m: (-information[m], m))


def solve_marker_graph(observations: Sequence[MarkerObservation], *, frames: Sequence[int], camera: PinholeCamera,
                       dictionary: str, config: AcquisitionConfig = AcquisitionConfig(),
                       unregistered: dict[int, str] | None = None) -> Registration:
    """Build the marker map and every view's pose from observations (single-sequence mode).

    Args:
        observations: accepted marker observations of all frames.
        frames: every frame index of the sequence (frames without observations are unregistered).
        camera: intrinsics (for reprojection residuals).
        dictionary: ArUco dictionary name stored in the map.
        unregistered: reasons already known for frames (e.g. "no marker detected"); kept.
    Returns:
        Registration with the map (reference marker = world frame), the registered views, reasons for
        every frame without a pose, and the report (``report["graph"]``).
    Raises:
        AcquisitionError: no observations, or an underdetermined graph.
    """
    unregistered = dict(unregistered or {})
    observations = list(observations)
    if not observations:
        raise AcquisitionError("no usable marker observation in any frame: nothing to build a map from")
    reference_id = _choose_reference(observations, config)
    views_of = defaultdict(set)
    for o in observations:
        views_of[o.marker_id].add(o.view)
    single_view = sorted(m for m, vs in views_of.items()
                         if len(vs) < config.min_views_per_marker and m != reference_id)
    usable = [o for o in observations if o.marker_id not in single_view]
    components = _components(usable)
    ref_component = next(c for c in components if reference_id in c[1])
    other_components = [c for c in components if c is not ref_component]
    active = [o for o in usable if o.marker_id in ref_component[1]]
    dropped: list[tuple[MarkerObservation, dict, str]] = []
    rounds = 0
    while True:
        solution = _solve(active, reference_id, config)
        residuals = _solution_residuals(active, solution)
        outliers = _outliers(residuals, config)
        if not len(outliers) or rounds >= config.max_outlier_rounds:
            break
        rounds += 1
        bad = set(outliers.tolist())
        for i in outliers:
            dropped.append((active[i], _row(residuals, i),
                            _reason(residuals, i, config, " (moved marker, misread id or bad detection)")))
        active = [o for i, o in enumerate(active) if i not in bad]
        # dropping can leave a marker in fewer views than min_views_per_marker: it leaves the map too
        views_left = defaultdict(set)
        for o in active:
            views_left[o.marker_id].add(o.view)
        too_few = sorted(m for m, vs in views_left.items()
                         if len(vs) < config.min_views_per_marker and m != reference_id)
        if too_few:
            single_view = sorted(set(single_view) | set(too_few))
            active = [o for o in active if o.marker_id not in too_few]
        # dropping can disconnect parts of the graph: keep the reference's component
        comps = _components(active)
        keep = next((c for c in comps if reference_id in c[1]), None)
        active = [o for o in active if keep is not None and o.marker_id in keep[1]]
        if not active:
            raise AcquisitionError("every observation of the reference component was inconsistent; the marker "
                                   "graph has no consistent solution")
    marginals = _gtsam_call("marker covariances", gtsam.Marginals, solution.graph, solution.values)
    variance_factor = _variance_factor(active, solution, config)
    marker_cov = {m: variance_factor * _gtsam_call(f"covariance of marker {m}", marginals.marginalCovariance, _L(m))
                  for m in solution.markers}
    lengths = {}
    for o in active:
        lengths.setdefault(o.marker_id, o.length_m)
    marker_map = MarkerMap(reference_id, solution.markers, marker_cov, lengths, dictionary)

    residuals = _solution_residuals(active, solution, camera)
    by_view = defaultdict(list)
    for i, o in enumerate(active):
        by_view[o.view].append(i)
    views = []
    for v in sorted(by_view):
        rows = by_view[v]
        cov = variance_factor * _gtsam_call(f"covariance of view {v}", marginals.marginalCovariance, _X(v))
        views.append(RegisteredView(v, solution.views[v], tuple(sorted(active[i].marker_id for i in rows)),
                                    float(np.sqrt(np.mean(residuals["reprojection_sq_px2"][rows]))), cov))
    registered = {v.index for v in views}
    all_obs_views = defaultdict(set)
    for o in observations:
        all_obs_views[o.view].add(o.marker_id)
    dropped_views = {o.view for o, _, _ in dropped}
    for f in frames:
        if f in registered or f in unregistered:
            continue
        ids = sorted(all_obs_views.get(f, ()))
        if not ids:
            unregistered[f] = "no usable marker observation"
        elif all(m in single_view for m in ids):
            unregistered[f] = f"sees only marker(s) {ids}, seen in fewer than {config.min_views_per_marker} views"
        elif f in dropped_views:
            unregistered[f] = "every marker observation of this view was inconsistent with the map"
        else:
            unregistered[f] = (f"marker(s) {ids} are not connected to the reference marker {reference_id} "
                               "through shared views (a separate component)")
    report = _graph_report(observations, active, residuals, dropped, solution, marker_map, views, config,
                           single_view=single_view, other_components=other_components, rounds=rounds)
    report["variance_factor"] = variance_factor
    report["outliers_kept"] = _kept_outliers(active, residuals, config, "marker graph")
    return Registration(marker_map, views, dict(sorted(unregistered.items())), report)


def _kept_outliers(active, residuals: dict, config: AcquisitionConfig, what: str) -> list[dict]:
    """Observations still beyond the outlier test when the rounds ran out: kept in the solution, and
    reported (and logged) per view rather than silently."""
    rows = [{"view": active[i].view, "marker_id": active[i].marker_id, **_row(residuals, i)}
            for i in _outliers(residuals, config)]
    if rows:
        views = sorted({r["view"] for r in rows})
        log.warning("%s: %d observation(s) in view(s) %s are still inconsistent after %d outlier rounds and were "
                    "kept (see outliers_kept in the report)", what, len(rows), views[:10], config.max_outlier_rounds)
    return rows


def _variance_factor(active, solution, config: AcquisitionConfig) -> float:
    """Residual chi-square per degree of freedom of the solved graph (at least 1), when
    ``posterior_variance_scaling``: the factor by which the observation covariances are too small.
    Degrees of freedom: 6 per observation minus 6 per unknown pose (the reference's prior fixes the gauge)."""
    if not config.posterior_variance_scaling:
        return 1.0
    dof = 6 * len(active) - 6 * (len(solution.views) + len(solution.markers) - 1)
    if dof <= 0:
        return 1.0
    chi2 = float(np.sum(_solution_residuals(active, solution)["chi2"]))
    return max(1.0, chi2 / dof)


def _moved_markers(dropped, views: dict[int, np.ndarray], config: AcquisitionConfig) -> list[dict]:
    by_marker = defaultdict(list)
    for o, _, _ in dropped:
        if o.view in views:
            by_marker[o.marker_id].append(o)
    out = []
    for m, obs in sorted(by_marker.items()):
        implied = [views[o.view] @ o.T_camera_marker for o in obs]
        centre = medoid_pose(implied)
        agree = [geometry.translation_distance(T, centre) <= config.outlier_min_translation_m
                 and np.degrees(geometry.rotation_distance(T, centre)) <= config.outlier_min_rotation_deg
                 for T in implied]
        entry = {"marker_id": m, "dropped_views": sorted(o.view for o in obs)}
        if len(obs) >= config.moved_marker_min_observations and sum(agree) >= config.moved_marker_min_observations:
            entry |= {"diagnosis": "moved: these views agree on another pose of this marker",
                      "T_world_marker_other": centre.tolist(), "agreeing_views": int(sum(agree))}
        else:
            entry |= {"diagnosis": "isolated inconsistent observation(s): misread id or bad detection"}
        out.append(entry)
    return out


def _solution_residuals(active, solution, camera=None) -> dict:
    T_wc = np.stack([solution.views[o.view] for o in active])
    T_wm = np.stack([solution.markers[o.marker_id] for o in active])
    return batch_residuals(active, T_wc, T_wm, camera=camera)


def _residual_rows(active, residuals) -> list[dict]:
    rms = np.sqrt(np.mean(residuals["reprojection_sq_px2"], axis=1))
    return [{"view": o.view, "marker_id": o.marker_id, "reprojection_rms_px": float(rms[i]), **_row(residuals, i),
             "depth_used": o.depth_used, "flip_ambiguous": o.flip_ambiguous} for i, o in enumerate(active)]


def _graph_report(observations, active, residuals, dropped, solution, marker_map, views, config, *, single_view,
                  other_components, rounds) -> dict:
    rows = _residual_rows(active, residuals)
    per_marker = defaultdict(list)
    for row in rows:
        per_marker[row["marker_id"]].append(row["reprojection_rms_px"])
    return {
        "reference_id": marker_map.reference_id,
        "markers": {str(m): {"views": len(per_marker[m]), "reprojection_rms_px": float(np.sqrt(np.mean(np.square(v)))),
                             "position_sigma_mm": float(1000 * np.sqrt(np.trace(marker_map.covariance[m][3:, 3:]))),
                             "rotation_sigma_deg": float(np.degrees(np.sqrt(np.trace(
                                 marker_map.covariance[m][:3, :3]))))}
                    for m, v in sorted(per_marker.items())},
        "observations": len(observations),
        "observations_used": len(active),
        "outlier_rounds": rounds,
        "lm_iterations": solution.iterations,
        "residuals": rows,
        "dropped_observations": [{"view": o.view, "marker_id": o.marker_id, "reason": reason, **r}
                                 for o, r, reason in dropped],
        "inconsistent_markers": _moved_markers(dropped, solution.views, config),
        "single_view_markers": single_view,
        "other_components": [{"views": sorted(v), "markers": sorted(m)} for v, m in other_components],
        "flip_ambiguous_observations": [{"view": o.view, "marker_id": o.marker_id} for o in active if o.flip_ambiguous],
        "views_registered": len(views),
    }


def _map_residuals(active, views, marker_map, camera=None) -> dict:
    T_wc = np.stack([views[o.view] for o in active])
    T_wm = np.stack([marker_map.T_world_marker[o.marker_id] for o in active])
    extra = np.stack([marker_map.covariance[o.marker_id] for o in active])
    return batch_residuals(active, T_wc, T_wm, extra_covariance=extra, camera=camera)


def register_with_map(observations: Sequence[MarkerObservation], marker_map: MarkerMap, *, frames: Sequence[int],
                      camera: PinholeCamera, config: AcquisitionConfig = AcquisitionConfig(),
                      unregistered: dict[int, str] | None = None) -> Registration:
    """T_world_camera of every view against a fixed map.

    Each observation of a map marker gives a prior on its view's pose,
    T_world_camera = T_world_marker T_camera_marker^-1, with covariance Ad (Sigma_obs + Sigma_map) Ad^T
    (Ad = adjoint of T_camera_marker, moving the marker-frame tangent to the camera frame); the priors
    of a view are fused by robust LM in one graph (views are independent given the map), with the same
    chi-square test and re-solve as the map.
    """
    unregistered = dict(unregistered or {})
    not_in_map = [o for o in observations if o.marker_id not in marker_map.T_world_marker]
    active = [o for o in observations if o.marker_id in marker_map.T_world_marker]
    dropped: list[tuple[MarkerObservation, dict, str]] = []
    rounds = 0
    views: dict[int, np.ndarray] = {}
    graph = values = None
    while active:
        graph = gtsam.NonlinearFactorGraph()
        initial = gtsam.Values()
        by_view = defaultdict(list)
        for o in active:
            by_view[o.view].append(o)
        for v, obs in by_view.items():
            guesses = []
            for o in obs:
                T_wc = marker_map.T_world_marker[o.marker_id] @ geometry.invert(o.T_camera_marker)
                guesses.append(T_wc)
                Ad = gtsam.Pose3(o.T_camera_marker).AdjointMap()
                cov = Ad @ (o.covariance + marker_map.covariance[o.marker_id]) @ Ad.T
                graph.add(gtsam.PriorFactorPose3(_X(v), gtsam.Pose3(T_wc), _robust_noise(0.5 * (cov + cov.T), config)))
            initial.insert(_X(v), gtsam.Pose3(medoid_pose(guesses)))
        values, _ = _lm(graph, initial, config, "view registration")
        views = {v: values.atPose3(_X(v)).matrix() for v in by_view}
        residuals = _map_residuals(active, views, marker_map)
        outliers = _outliers(residuals, config)
        if not len(outliers) or rounds >= config.max_outlier_rounds:
            break
        rounds += 1
        for i in outliers:
            dropped.append((active[i], _row(residuals, i), _reason(residuals, i, config, "")))
        bad = set(outliers.tolist())
        active = [o for i, o in enumerate(active) if i not in bad]
    residuals = _map_residuals(active, views, marker_map, camera) if active else None
    _check_map_fits(observations, dropped, marker_map, config)
    by_view = defaultdict(list)
    for i, o in enumerate(active):
        by_view[o.view].append(i)
    marginals = _gtsam_call("view covariances", gtsam.Marginals, graph, values) if by_view else None
    registered = []
    for v in sorted(by_view):
        rows = by_view[v]
        cov = _gtsam_call(f"covariance of view {v}", marginals.marginalCovariance, _X(v))
        registered.append(RegisteredView(v, views[v], tuple(sorted(active[i].marker_id for i in rows)),
                                         float(np.sqrt(np.mean(residuals["reprojection_sq_px2"][rows]))), cov))
    residual_rows = _residual_rows(active, residuals) if active else []
    seen_any = defaultdict(set)
    for o in observations:
        seen_any[o.view].add(o.marker_id)
    for f in frames:
        if f in by_view or f in unregistered:
            continue
        ids = sorted(seen_any.get(f, ()))
        if not ids:
            unregistered[f] = "no usable marker observation"
        elif all(m not in marker_map.T_world_marker for m in ids):
            unregistered[f] = f"sees only marker(s) {ids}, none of them in the map (map ids {marker_map.ids})"
        else:
            unregistered[f] = "every map-marker observation of this view was inconsistent with the map"
    report = {
        "reference_id": marker_map.reference_id,
        "observations": len(observations),
        "observations_used": len(active),
        "outlier_rounds": rounds,
        "residuals": residual_rows,
        "dropped_observations": [{"view": o.view, "marker_id": o.marker_id, "reason": reason, **r}
                                 for o, r, reason in dropped]
        + [{"view": o.view, "marker_id": o.marker_id, "reason": "marker not in the map"} for o in not_in_map],
        "views_registered": len(registered),
        "outliers_kept": _kept_outliers(active, residuals, config, "view registration") if active else [],
        "views_from_one_marker": sorted(v.index for v in registered if len(v.marker_ids) == 1),
    }
    return Registration(marker_map, registered, dict(sorted(unregistered.items())), report)


#: A fixed map is refused when more than this share of the observations of its markers is
#: inconsistent with it (a moved marker or two cost a few percent; another layout most of them) ...
MAP_MISFIT_MAX_DROPPED_FRACTION = 0.25
#: ... counted over at least this many observations of map markers.
MAP_MISFIT_MIN_OBSERVATIONS = 8


def _check_map_fits(observations, dropped, marker_map: MarkerMap, config: AcquisitionConfig) -> None:
    """Refuse a fixed map that does not fit the recording, with the evidence: the share of its
    markers' observations that contradict it, and by how much. Only views that see two or more map
    markers can contradict the map (one observation alone always fits it), so the share is counted
    over those views' observations."""
    per_view = defaultdict(int)
    for o in observations:
        if o.marker_id in marker_map.T_world_marker:
            per_view[o.view] += 1
    checkable = sum(n for n in per_view.values() if n >= 2)
    dropped = [d for d in dropped if per_view[d[0].view] >= 2]
    if checkable < MAP_MISFIT_MIN_OBSERVATIONS or len(dropped) <= MAP_MISFIT_MAX_DROPPED_FRACTION * checkable:
        return
    in_map = checkable
    offsets = np.array([r["translation_mm"] for _, r, _ in dropped])
    angles = np.array([r["rotation_deg"] for _, r, _ in dropped])
    views = sorted({o.view for o, _, _ in dropped})
    markers = sorted({o.marker_id for o, _, _ in dropped})
    raise AcquisitionError(
        f"the marker map does not fit this recording: {len(dropped)} of {in_map} observations of map markers (in views "
        f"that see two or more) are inconsistent with it (chi-square beyond {config.outlier_chi2}; median {np.median(offsets):.1f} mm / "
        f"{np.median(angles):.1f} deg off where the map puts them), in {len(views)} view(s), markers {markers[:12]}. "
        "The markers are not laid out as in the map: use the map built from this table's own training recording, "
        "or build one from this recording (velvet markers DATASET --out map.json)")
