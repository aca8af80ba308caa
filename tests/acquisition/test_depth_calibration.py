"""Depth self-calibration, depth-noise estimation and the marker-size check (issue 13) on a small
synthetic recording (sensor model on) whose depth is then given the errors of real sensors: scale
bias, offset, spatially correlated noise. Today's estimator (calibration off) is run side by side to
show the failure is real, and the naive map as the floor we must never fall below."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest

import markers_sim as ms

from velvet import geometry
from velvet.acquisition import AcquisitionConfig, DepthCorrection, build_marker_map, collect_observations
from velvet.acquisition.baseline import naive_marker_map
from velvet.datasets import open_dataset
from velvet.datasets.synth.generate import SynthConfig, synth_markers
from velvet.datasets.synth.scene import MarkerConfig
from velvet.datasets.synth.sensor import SensorConfig, apply_depth_model, axial_sigma_m
from velvet.errors import AcquisitionError, ConfigError

SYNTH = replace(SynthConfig(n_views=24, markers=MarkerConfig(count=8)),
                render=replace(SynthConfig().render, supersampling=1))
TODAY = AcquisitionConfig(calibrate_depth=False, estimate_depth_noise=False, posterior_variance_scaling=False)
#: Goals 0.5 mm / 0.2 deg (map), 1 mm (views); looser for a 20-view, 8-marker recording (the
#: 60-view figures are in docs/results/eval_markers.json).
MAP_POSITION_TOL_M = 0.75e-3
MAP_ROTATION_TOL_DEG = 0.3
VIEW_POSITION_TOL_M = 1.5e-3
#: With 3x correlated depth noise the depth plane's tilt is worth ~1/150 of the white-noise model,
#: so the map's rotation rests on the corners: the edge-fitted ones (the default pose corners) hold
#: it to the goals above (measured 0.04 deg, views 0.85 mm); the detector's refined corners could
#: not (0.34 deg, views 2.1 mm) - at most this fraction of their rotation error.
EDGE_OVER_REFINED_ROTATION_MAX = 0.5
#: Today's estimator on these recordings must be clearly off (issue 13: x1.01 -> 3.7 mm, +5 mm ->
#: 2.3 mm, correlated 3x worse than naive) - else the test reproduces nothing.
TODAY_BROKEN_M = 1.0e-3
#: Estimated scale / offset against the truth: within 4 of their standard errors, or this much
#: (the edge-size bias left for markers under 20 px, ~0.02 %, is not in the standard error).
SCALE_TOL = 2.5e-3
OFFSET_TOL_M = 2.0e-3


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return synth_markers(tmp_path_factory.mktemp("calib") / "base", config=SYNTH, seed=11)


def _variant(base, tmp_path, *, scale=1.0, offset_m=0.0, correlated=0.0, seed=0):
    """A copy of the recording whose stored depth is given the errors (as the sensor options do)."""
    out = tmp_path / f"variant_{scale}_{offset_m}_{correlated}"
    shutil.copytree(base, out)
    ms.add_depth_errors(out, scale=scale, offset_m=offset_m, correlated=correlated, rng=np.random.default_rng(seed))
    return out


def _map_errors(registration, root):
    gt = json.loads((root / "groundtruth" / "markers.json").read_text())["markers"]
    truth = {int(k): np.array(v["T_world_marker"]) for k, v in gt.items()}
    T_tw = truth[registration.marker_map.reference_id]
    pos = [geometry.translation_distance(T_tw @ T, truth[m]) for m, T in registration.marker_map.T_world_marker.items()]
    rot = [np.degrees(geometry.rotation_distance(T_tw @ T, truth[m]))
           for m, T in registration.marker_map.T_world_marker.items()]
    cams = open_dataset(root).groundtruth_trajectory()
    views = [geometry.translation_distance(T_tw @ v.T_world_camera, cams[v.index]) for v in registration.views]
    return float(np.median(pos)), float(np.median(rot)), float(np.median(views))


def _naive_map_error(root, reference_id):
    ds = open_dataset(root)
    obs = collect_observations(ds, config=TODAY).observations
    markers, _ = naive_marker_map(obs, reference_id)
    gt = json.loads((root / "groundtruth" / "markers.json").read_text())["markers"]
    truth = {int(k): np.array(v["T_world_marker"]) for k, v in gt.items()}
    return float(np.median([geometry.translation_distance(truth[reference_id] @ T, truth[m]) for m, T in markers.items()]))


def _check_goals(reg, root, *, rotation_tol_deg=MAP_ROTATION_TOL_DEG, view_tol_m=VIEW_POSITION_TOL_M):
    pos, rot, view = _map_errors(reg, root)
    assert pos <= MAP_POSITION_TOL_M and rot <= rotation_tol_deg and view <= view_tol_m, (pos, rot, view)
    assert pos <= _naive_map_error(root, reg.marker_map.reference_id)
    return pos, rot, view


@pytest.mark.parametrize("scale, offset_m", [(1.01, 0.0), (1.0, 0.005)])
def test_depth_scale_bias_and_offset_are_calibrated_away(base, tmp_path, scale, offset_m):
    root = _variant(base, tmp_path, scale=scale, offset_m=offset_m)
    ds = open_dataset(root)
    today = build_marker_map(ds, config=TODAY)
    assert _map_errors(today, root)[0] > TODAY_BROKEN_M  # the bias goes straight into today's map
    ours = build_marker_map(ds)
    c = ours.depth_correction
    assert isinstance(c, DepthCorrection) and c.applied
    assert abs(c.scale - scale) <= max(4 * c.scale_sigma, SCALE_TOL)
    assert abs(c.offset_m - offset_m) <= max(4 * c.offset_sigma_m, OFFSET_TOL_M)
    assert ours.report["depth_calibration"]["depth_correction"]["scale"] == c.scale
    _check_goals(ours, root)
    # the correction inverts the error it estimated, and keeps "no depth" as 0
    depth = np.array([[0.0, scale * 0.8 + offset_m]], np.float32)
    corrected = ours.corrected_depth(depth)
    assert corrected[0, 0] == 0 and abs(corrected[0, 1] - 0.8) < 0.8 * SCALE_TOL + OFFSET_TOL_M


def test_correlated_depth_noise_and_biases_together(base, tmp_path):
    root = _variant(base, tmp_path, scale=0.98, offset_m=-0.005, correlated=3.0, seed=5)
    ds = open_dataset(root)
    ours = build_marker_map(ds)
    noise = ours.report["depth_calibration"]["depth_noise"]
    # 3x correlated on top of 1x white: per-pixel sigma ~ sqrt(10) sigma_z, neighbours far from independent
    assert 2.5 < noise["sigma_scale"] < 3.6 and noise["correlation_factor"] > 4
    assert ours.report["depth_calibration"]["depth_correlation_factor_used"] > 4
    pos, rot, view = _check_goals(ours, root)
    refined = build_marker_map(ds, config=AcquisitionConfig(pose_corners="refined"))
    assert rot <= EDGE_OVER_REFINED_ROTATION_MAX * _map_errors(refined, root)[1]
    c = ours.depth_correction
    assert abs(c.scale - 0.98) <= max(4 * c.scale_sigma, SCALE_TOL)
    assert abs(c.offset_m + 0.005) <= max(4 * c.offset_sigma_m, OFFSET_TOL_M)
    today = build_marker_map(ds, config=TODAY)
    today_pos, today_rot, today_view = _map_errors(today, root)
    assert today_pos > TODAY_BROKEN_M and pos < today_pos and rot < today_rot and view < today_view


def test_nominal_recording_is_not_made_worse(base):
    ds = open_dataset(base)
    ours, today = build_marker_map(ds), build_marker_map(ds, config=TODAY)
    c = ours.depth_correction
    assert abs(c.scale - 1) <= max(4 * c.scale_sigma, SCALE_TOL) and abs(c.offset_m) <= max(4 * c.offset_sigma_m, OFFSET_TOL_M)
    assert 0.8 < ours.report["depth_calibration"]["depth_noise"]["sigma_scale"] < 1.25
    _check_goals(ours, base)
    assert _map_errors(today, base)[0] <= MAP_POSITION_TOL_M


def test_implausible_depth_scale_is_refused_with_the_figure(base, tmp_path):
    root = _variant(base, tmp_path, scale=1.15)
    with pytest.raises(AcquisitionError, match=r"implausible depth self-calibration, depth scale 1\.1[3-7]"):
        build_marker_map(open_dataset(root))


def test_wrong_marker_length_is_named_with_its_true_length(base, tmp_path):
    root = tmp_path / "wrong_length"
    shutil.copytree(base, root)
    spec = json.loads((root / "markers.json").read_text())
    length = spec["marker_length_m"]
    ds = open_dataset(root)
    counts = {}
    for o in collect_observations(ds, config=TODAY).observations:
        counts[o.marker_id] = counts.get(o.marker_id, 0) + 1
    wrong_id = max(counts, key=counts.get)
    spec["marker_lengths_m"] = {str(wrong_id): 1.03 * length}  # 3 % too large in markers.json
    (root / "markers.json").write_text(json.dumps(spec))
    with pytest.raises(AcquisitionError, match=rf"id {wrong_id}: {1030 * length:.1f} mm in markers.json, the "
                                               rf"depth-measured range makes it {1000 * length:.1f} mm"):
        build_marker_map(open_dataset(root))


def test_depth_correction_apply_and_config_file(tmp_path):
    c = DepthCorrection(scale=1.02, offset_m=0.004, applied=True)
    depth = np.array([[0.0, np.nan, 1.024]], np.float32)
    out = c.apply(depth)
    assert out.dtype == np.float32 and out[0, 0] == 0 and out[0, 1] == 0 and abs(out[0, 2] - 1.0) < 1e-6
    config = AcquisitionConfig(depth_sigma_constant_m=0.002, calibrate_depth=False, reference_id=3)
    path = tmp_path / "acq.json"
    path.write_text(json.dumps(config.to_dict()))
    assert AcquisitionConfig.load(path) == config
    path.write_text(json.dumps({"acquisition": {"depth_correlation_factor": 9}}))  # a command's resolved config
    assert AcquisitionConfig.load(path).depth_correlation_factor == 9.0
    path.write_text(json.dumps({"depth_sigma_constant": 0.002}))
    with pytest.raises(ConfigError, match="unknown acquisition config key"):
        AcquisitionConfig.load(path)
    path.write_text(json.dumps({"calibrate_depth": "yes"}))
    with pytest.raises(ConfigError, match="calibrate_depth must be true or false"):
        AcquisitionConfig.load(path)


def test_sensor_depth_errors_are_off_by_default_and_do_what_they_say():
    from velvet.camera import PinholeCamera

    camera = PinholeCamera(64, 48, 570.3, 570.3, 31.5, 23.5)  # the Xtion focal length: its disparity steps
    depth = np.full(camera.shape, 0.8)
    normals = np.zeros(camera.shape + (3,))
    normals[..., 2] = -1.0
    plain = SensorConfig(projector_shadow=False)
    a = apply_depth_model(depth, normals, camera, config=plain, rng=np.random.default_rng(1))
    b = apply_depth_model(depth, normals, camera, config=replace(plain, depth_scale_bias=1.0, depth_offset_m=0.0),
                          rng=np.random.default_rng(1))
    assert np.array_equal(a, b)
    biased = apply_depth_model(depth, normals, camera, config=replace(plain, depth_scale_bias=1.02, depth_offset_m=0.005),
                               rng=np.random.default_rng(1))
    valid = (a > 0) & (biased > 0)
    assert abs(np.mean(biased[valid]) - (1.02 * 0.8 + 0.005)) < 1e-3
    noisy = apply_depth_model(depth, normals, camera, config=replace(plain, correlated_noise_sigma_factor=3.0),
                              rng=np.random.default_rng(1))
    d = noisy.astype(np.float64) - 0.8
    assert np.corrcoef(d[:, :-1].ravel(), d[:, 1:].ravel())[0, 1] > 0.5  # neighbours move together
    assert 2.0 < d.std() / axial_sigma_m(0.8) < 4.5
