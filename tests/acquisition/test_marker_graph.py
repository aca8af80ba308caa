"""The gtsam marker graph by simulate-then-recover: known marker and camera poses, rendered corner
observations and depth, noise; then the map, the views, and every reported failure case."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

import markers_sim as ms
from velvet import geometry
from velvet.acquisition import AcquisitionConfig, MarkerMap, register_with_map, solve_marker_graph
from velvet.acquisition.graph import _gtsam_call
from velvet.camera import PinholeCamera
from velvet.errors import AcquisitionError

#: Full-resolution Kinect-like camera for the accuracy check (the goals are stated at 640x480).
FULL_CAMERA = PinholeCamera(640, 480, 525.0, 525.0, 319.5, 239.5)
#: Goals (issue 4): map 0.5 mm / 0.2 deg, views 1 mm / 0.2 deg, no view beyond 1 cm / 2 deg.
#: Tolerances a little looser, for a smaller recording than the eval's.
MAP_POSITION_TOL_M = 0.75e-3
MAP_ROTATION_TOL_DEG = 0.3
VIEW_POSITION_TOL_M = 1.5e-3
VIEW_ROTATION_TOL_DEG = 0.3
VIEW_MAX_POSITION_M = 0.01
VIEW_MAX_ROTATION_DEG = 2.0


def _scene(seed, n_markers=9, n_views=16, camera=ms.SIM_CAMERA, **kw):
    rng = np.random.default_rng(seed)
    markers = ms.marker_layout(n_markers, rng)
    cameras = ms.camera_poses(n_views, rng)
    obs = ms.simulate_observations(markers, cameras, rng, camera=camera, **kw)
    return markers, cameras, obs


def _solve(obs, cameras, camera=ms.SIM_CAMERA, **config):
    return solve_marker_graph(obs, frames=range(len(cameras)), camera=camera, dictionary="DICT_4X4_50",
                              config=AcquisitionConfig(**config))


def _errors(reg, markers, cameras):
    T_truth_world = markers[reg.marker_map.reference_id]
    map_pos, map_rot = ms.aligned_errors(reg.marker_map.T_world_marker, markers, T_truth_world)
    view_pos, view_rot = ms.aligned_errors({v.index: v.T_world_camera for v in reg.views}, dict(enumerate(cameras)),
                                           T_truth_world)
    return map_pos, np.degrees(map_rot), view_pos, np.degrees(view_rot)


def test_simulate_then_recover_meets_the_goals():
    markers, cameras, obs = _scene(1, camera=FULL_CAMERA)
    reg = _solve(obs, cameras, FULL_CAMERA)
    information = {m: sum(np.trace(np.linalg.inv(o.covariance[:3, :3])) for o in obs if o.marker_id == m)
                   for m in markers}
    ref = reg.marker_map.reference_id
    assert information[ref] == max(information.values())
    assert np.allclose(reg.marker_map.T_world_marker[ref], np.eye(4), atol=1e-6)
    assert sorted(reg.marker_map.ids) == sorted(markers)
    assert not reg.unregistered and len(reg.views) == len(cameras)
    map_pos, map_rot, view_pos, view_rot = _errors(reg, markers, cameras)
    assert np.median(map_pos) <= MAP_POSITION_TOL_M and np.median(map_rot) <= MAP_ROTATION_TOL_DEG
    assert np.median(view_pos) <= VIEW_POSITION_TOL_M and np.median(view_rot) <= VIEW_ROTATION_TOL_DEG
    assert view_pos.max() <= VIEW_MAX_POSITION_M and view_rot.max() <= VIEW_MAX_ROTATION_DEG
    assert not reg.report["dropped_observations"]
    # marginal covariances: the reference is pinned, the others carry the stated uncertainty
    cov = reg.marker_map.covariance
    assert np.sqrt(np.trace(cov[ref][3:, 3:])) < 1e-5
    sigmas = np.array([np.sqrt(np.trace(cov[m][3:, 3:])) for m in markers if m != ref])
    assert np.all(sigmas > 1e-5) and np.all(sigmas < 5e-3)
    assert all(v.reprojection_rms_px < 1.0 for v in reg.views)


def test_depth_beats_corners_only_on_the_same_observations():
    markers, cameras, obs = _scene(2)
    rng = np.random.default_rng(2)
    obs_no_depth = ms.simulate_observations(markers, cameras, rng, depth=False)
    with_depth = _errors(_solve(obs, cameras), markers, cameras)
    without = _errors(_solve(obs_no_depth, cameras), markers, cameras)
    assert np.median(with_depth[1]) < np.median(without[1])  # map rotation
    assert np.median(with_depth[2]) < np.median(without[2])  # view position


def test_reference_id_is_honoured_and_checked():
    markers, cameras, obs = _scene(3, n_markers=4, n_views=6)
    reg = _solve(obs, cameras, reference_id=2)
    assert reg.marker_map.reference_id == 2
    assert np.allclose(reg.marker_map.T_world_marker[2], np.eye(4), atol=1e-6)
    with pytest.raises(AcquisitionError, match="reference_id 17"):
        _solve(obs, cameras, reference_id=17)


def test_single_view_marker_is_reported_not_mapped():
    markers, cameras, obs = _scene(4, n_markers=4, n_views=6)
    extra = ms.simulate_observations({9: geometry.from_rotvec([0, 0, 0.3], [0.0, 0.0, 0.0])}, cameras[:1],
                                     np.random.default_rng(0))
    reg = _solve(obs + extra, cameras)
    assert 9 not in reg.marker_map.T_world_marker
    assert reg.report["single_view_markers"] == [9]


def test_disconnected_component_is_reported_and_its_views_unregistered():
    rng = np.random.default_rng(5)
    markers = ms.marker_layout(4, rng)
    far = {10 + k: geometry.compose(geometry.from_rotvec([0, 0, 0], [3.0, 0.0, 0.0]), T) for k, T in markers.items()}
    cameras = ms.camera_poses(6, rng)
    cameras_far = [geometry.compose(geometry.from_rotvec([0, 0, 0], [3.0, 0.0, 0.0]), T) for T in ms.camera_poses(4, rng)]
    obs = ms.simulate_observations(markers, cameras, rng)
    obs_far = [dataclasses.replace(o, view=o.view + 6) for o in ms.simulate_observations(far, cameras_far, rng)]
    reg = _solve(obs + obs_far, cameras + cameras_far)
    assert set(reg.marker_map.ids) == set(markers)
    assert reg.report["other_components"] == [{"views": list(range(6, 10)), "markers": sorted(far)}]
    assert sorted(reg.unregistered) == list(range(6, 10))
    assert all("not connected to the reference" in reason for reason in reg.unregistered.values())


def test_moved_marker_is_found_and_not_averaged():
    rng = np.random.default_rng(6)
    markers = ms.marker_layout(9, rng)
    cameras = ms.camera_poses(16, rng)
    moved = geometry.compose(geometry.from_rotvec([0, 0, 0.4], [0.03, 0.02, 0.0]), markers[4])
    overrides = {(v, 4): moved for v in range(11, 16)}
    obs = ms.simulate_observations(markers, cameras, rng, overrides=overrides)
    reg = _solve(obs, cameras)
    map_pos, map_rot, view_pos, view_rot = _errors(reg, markers, cameras)
    assert map_pos.max() < 2e-3 and view_pos.max() < 5e-3  # the majority pose wins, nothing is averaged
    dropped = {(d["view"], d["marker_id"]) for d in reg.report["dropped_observations"]}
    seen_moved = {(o.view, o.marker_id) for o in obs if (o.view, o.marker_id) in overrides}
    assert dropped == seen_moved
    (entry,) = reg.report["inconsistent_markers"]
    assert entry["marker_id"] == 4 and entry["diagnosis"].startswith("moved")
    T_other = np.array(entry["T_world_marker_other"])
    assert geometry.translation_distance(markers[reg.marker_map.reference_id] @ T_other, moved) < 3e-3


def test_misread_id_is_dropped_as_an_isolated_observation():
    rng = np.random.default_rng(7)
    markers = ms.marker_layout(9, rng)
    cameras = ms.camera_poses(16, rng)
    obs = ms.simulate_observations(markers, cameras, rng, overrides={(3, 2): 5})  # marker 2 read as 5 in view 3
    assert sum(o.view == 3 and o.marker_id == 5 for o in obs) == 2  # the real 5 and the misread 2
    reg = _solve(obs, cameras)
    dropped = [(d["view"], d["marker_id"]) for d in reg.report["dropped_observations"]]
    assert (3, 5) in dropped and len(dropped) <= 2
    entry = next(e for e in reg.report["inconsistent_markers"] if e["marker_id"] == 5)
    assert "isolated" in entry["diagnosis"]
    map_pos, *_ = _errors(reg, markers, cameras)
    assert map_pos.max() < 2e-3


def test_one_marker_only_is_a_valid_map():
    rng = np.random.default_rng(8)
    markers = {3: np.eye(4)}
    cameras = [geometry.look_at([0.1 * np.cos(a), 0.1 * np.sin(a), 0.6], [0, 0, 0]) for a in np.linspace(0, 5, 5)]
    obs = ms.simulate_observations(markers, cameras, rng)
    reg = _solve(obs, cameras)
    assert reg.marker_map.ids == [3] and len(reg.views) == 5


def test_no_observation_is_a_clear_error():
    with pytest.raises(AcquisitionError, match="no usable marker observation"):
        _solve([], [np.eye(4)])


def test_indeterminant_system_becomes_an_acquisition_error():
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.BetweenFactorPose3(gtsam.symbol("x", 0), gtsam.symbol("l", 7), gtsam.Pose3(),
                                       gtsam.noiseModel.Isotropic.Sigma(6, 0.1)))
    values = gtsam.Values()
    values.insert(gtsam.symbol("x", 0), gtsam.Pose3())
    values.insert(gtsam.symbol("l", 7), gtsam.Pose3())
    with pytest.raises(AcquisitionError, match="underdetermined near marker 7"):
        _gtsam_call("marker covariances", gtsam.Marginals, graph, values)


def test_register_views_against_a_fixed_map():
    markers, cameras, obs = _scene(9, n_markers=9, n_views=10)
    built = _solve(obs, cameras)
    # a second sequence of the same table, plus a view that sees only a marker not in the map
    rng = np.random.default_rng(90)
    cameras2 = ms.camera_poses(6, rng)
    obs2 = ms.simulate_observations(markers, cameras2, rng)
    stranger = ms.simulate_observations({42: markers[0]}, [cameras2[0]], rng)
    stranger = [dataclasses.replace(o, view=6) for o in stranger]
    reg = register_with_map(obs2 + stranger, built.marker_map, frames=range(7), camera=ms.SIM_CAMERA)
    assert [v.index for v in reg.views] == list(range(6))
    assert "none of them in the map" in reg.unregistered[6]
    T_truth_world = markers[built.marker_map.reference_id]
    pos, rot = ms.aligned_errors({v.index: v.T_world_camera for v in reg.views}, dict(enumerate(cameras2)), T_truth_world)
    assert np.median(pos) < 4e-3 and np.degrees(rot).max() < 1.0
    assert all(v.covariance is not None and v.covariance.shape == (6, 6) for v in reg.views)


def test_marker_map_round_trip_and_bad_files(tmp_path):
    markers, cameras, obs = _scene(10, n_markers=4, n_views=5)
    built = _solve(obs, cameras).marker_map
    path = built.save(tmp_path / "map.json")
    loaded = MarkerMap.load(path)
    assert loaded.reference_id == built.reference_id and loaded.ids == built.ids
    for m in built.ids:
        assert np.allclose(loaded.T_world_marker[m], built.T_world_marker[m])
        assert np.allclose(loaded.covariance[m], built.covariance[m])
        assert loaded.lengths_m[m] == built.lengths_m[m]
    with pytest.raises(AcquisitionError, match="not found"):
        MarkerMap.load(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text('{"markers": {}}')
    with pytest.raises(AcquisitionError, match="not a marker map"):
        MarkerMap.load(tmp_path / "bad.json")
    data = built.to_dict()
    data["reference_id"] = 99
    (tmp_path / "ref.json").write_text(__import__("json").dumps(data))
    with pytest.raises(AcquisitionError, match="reference_id 99"):
        MarkerMap.load(tmp_path / "ref.json")


def test_marker_left_in_too_few_views_after_outlier_rejection_leaves_the_map():
    """A marker seen in two views, one of them inconsistent: once that observation is dropped the
    marker rests on a single view, below min_views_per_marker, and is counted as such."""
    rng = np.random.default_rng(31)
    markers = ms.marker_layout(9, rng)
    cameras = ms.camera_poses(16, rng)
    extra_id = 20
    T_extra = geometry.from_rotvec([0, 0, 0.5], [0.02, 0.01, 0.0])
    obs = ms.simulate_observations(markers, cameras, rng)
    moved = geometry.compose(geometry.from_rotvec([0, 0, 0.6], [0.04, -0.03, 0.0]), T_extra)
    extra = ms.simulate_observations({extra_id: T_extra}, cameras[:1], rng) + [
        dataclasses.replace(o, view=1) for o in ms.simulate_observations({extra_id: moved}, [cameras[1]], rng)]
    assert {o.view for o in extra} == {0, 1}
    reg = _solve(obs + extra, cameras)
    assert extra_id not in reg.marker_map.T_world_marker
    assert extra_id in reg.report["single_view_markers"]


def test_fixed_map_of_another_layout_is_refused_with_the_evidence():
    markers, cameras, obs = _scene(32, n_markers=9, n_views=12)
    built = _solve(obs, cameras)
    rng = np.random.default_rng(33)
    other_layout = ms.marker_layout(9, rng, spacing_m=0.1)  # same ids, other places
    cameras2 = ms.camera_poses(8, rng)
    obs2 = ms.simulate_observations(other_layout, cameras2, rng)
    with pytest.raises(AcquisitionError, match=r"does not fit this recording: \d+ of \d+ observations"):
        register_with_map(obs2, built.marker_map, frames=range(8), camera=ms.SIM_CAMERA)


#: Map NEES (mean of xi^T Sigma^-1 xi over non-reference markers, 6 dof) over held-out simulated
#: recordings whose noise is the model's: within the 95 % band of chi-square(6 n) / n.
NEES_SEEDS = (41, 42, 43, 44, 45, 46)


def test_map_nees_is_within_its_chi_square_band_on_held_out_recordings():
    from scipy.stats import chi2

    nees = []
    for seed in NEES_SEEDS:
        markers, cameras, obs = _scene(seed, n_markers=6, n_views=10)
        reg = _solve(obs, cameras)
        m = reg.marker_map
        T_truth_world = markers[m.reference_id]
        for k, T in m.T_world_marker.items():
            if k == m.reference_id:
                continue
            xi = geometry.log_se3(geometry.invert(T) @ geometry.invert(T_truth_world) @ markers[k])
            nees.append(float(xi @ np.linalg.solve(m.covariance[k], xi)))
    n = len(nees)
    low, high = chi2.ppf([0.025, 0.975], 6 * n) / n
    assert low <= np.mean(nees) <= high, (np.mean(nees), low, high)
