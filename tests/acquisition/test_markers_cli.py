"""`velvet markers` end to end on small synthetic recordings (sensor model on), made here with the
synth API: map + trajectory + report against ground truth, registration of a scan against the map,
and the bad inputs of issue 4 as clear errors or reported cases."""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import replace

import numpy as np
import pytest

import markers_sim as ms

from velvet import cli, geometry
from velvet.acquisition import MarkerMap
from velvet.datasets import open_dataset, read_tum_trajectory
from velvet.fileio import config_path_for
from velvet.datasets.synth.generate import SynthConfig, synth_markers, synth_scan
from velvet.datasets.synth.scene import MarkerConfig

#: Goals 0.5 mm / 0.2 deg (map) and 1 mm / 0.2 deg (views); a little looser for a 24-view recording
#: (seed 11 measured: map 0.16 mm / 0.08 deg, training views 0.57 mm / 0.05 deg, scan 0.52 mm).
MAP_POSITION_TOL_M = 0.75e-3
MAP_ROTATION_TOL_DEG = 0.3
VIEW_POSITION_TOL_M = 1.5e-3
VIEW_ROTATION_TOL_DEG = 0.3
VIEW_MAX_POSITION_M = 0.01
VIEW_MAX_ROTATION_DEG = 2.0
#: A 2 % depth scale error measured through the CLI on the 24-view recording (a few 0.01 % expected).
DEPTH_SCALE_TOL = 2e-3
SYNTH = replace(SynthConfig(n_views=24, markers=MarkerConfig(count=8)),
                render=replace(SynthConfig().render, supersampling=1))


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    root = tmp_path_factory.mktemp("markers_cli")
    train = synth_markers(root / "train", config=SYNTH, seed=11)
    scan = synth_scan(root / "scan", object_name="box_tall", config=replace(SYNTH, n_views=6), seed=12,
                      markers_from=train)
    return train, scan


def _truth(root):
    gt = json.loads((root / "groundtruth" / "markers.json").read_text())["markers"]
    return {int(k): np.array(v["T_world_marker"]) for k, v in gt.items()}, open_dataset(root).groundtruth_trajectory()


def _view_errors(trajectory_path, T_truth_world, truth_cameras):
    times, poses = read_tum_trajectory(trajectory_path)
    pos = [geometry.translation_distance(T_truth_world @ T, truth_cameras[int(round(t))]) for t, T in zip(times, poses)]
    rot = [np.degrees(geometry.rotation_distance(T_truth_world @ T, truth_cameras[int(round(t))]))
           for t, T in zip(times, poses)]
    return np.array(pos), np.array(rot)


def test_build_map_and_register_a_scan(recordings, tmp_path):
    train, scan = recordings
    out = tmp_path / "map.json"
    assert cli.main(["markers", str(train), "--out", str(out), "-q"]) == 0
    marker_map = MarkerMap.load(out)
    markers_true, cameras_true = _truth(train)
    assert sorted(marker_map.ids) == sorted(markers_true)
    data = json.loads(out.read_text())
    assert all(np.array(m["covariance"]).shape == (6, 6) for m in data["markers"].values())
    T_truth_world = markers_true[marker_map.reference_id]
    pos = [geometry.translation_distance(T_truth_world @ T, markers_true[k]) for k, T in marker_map.T_world_marker.items()]
    rot = [np.degrees(geometry.rotation_distance(T_truth_world @ T, markers_true[k]))
           for k, T in marker_map.T_world_marker.items()]
    assert np.median(pos) <= MAP_POSITION_TOL_M and np.median(rot) <= MAP_ROTATION_TOL_DEG
    # single-sequence views
    pos, rot = _view_errors(tmp_path / "map.trajectory.txt", T_truth_world, cameras_true)
    report = json.loads((tmp_path / "map.report.json").read_text())
    assert len(pos) == report["graph"]["views_registered"] == len(report["views"])
    assert len(pos) + len(report["unregistered"]) == SYNTH.n_views
    assert np.median(pos) <= VIEW_POSITION_TOL_M and np.median(rot) <= VIEW_ROTATION_TOL_DEG
    assert pos.max() <= VIEW_MAX_POSITION_M and rot.max() <= VIEW_MAX_ROTATION_DEG
    # close-ups nearer than the sensor's 0.5 m have no depth; the rest use it
    assert report["graph"]["residuals"] and np.mean([r["depth_used"] for r in report["graph"]["residuals"]]) > 0.7
    assert (tmp_path / "map.report.json.config.json").exists()
    # the scan, registered against the fixed map
    traj, rep = tmp_path / "scan.txt", tmp_path / "scan.json"
    assert cli.main(["markers", str(scan), "--map", str(out), "--trajectory", str(traj), "--report", str(rep),
                     "-q"]) == 0
    _, scan_cameras = _truth(scan)
    pos, rot = _view_errors(traj, T_truth_world, scan_cameras)
    assert len(pos) >= 5
    assert np.median(pos) <= VIEW_POSITION_TOL_M and np.median(rot) <= VIEW_ROTATION_TOL_DEG
    assert pos.max() <= VIEW_MAX_POSITION_M and rot.max() <= VIEW_MAX_ROTATION_DEG
    assert json.loads(rep.read_text())["mode"] == "register"


def _copy(root, tmp_path, name):
    target = tmp_path / name
    shutil.copytree(root, target)
    return target


def test_missing_markers_json_is_a_clear_error(recordings, tmp_path, capsys):
    data = _copy(recordings[0], tmp_path, "nomarkers")
    (data / "markers.json").unlink()
    out = tmp_path / "map.json"
    assert cli.main(["markers", str(data), "--out", str(out)]) == 2
    assert "markers.json: missing" in capsys.readouterr().err
    assert not out.exists()


def test_wrong_dictionary_means_no_markers(recordings, tmp_path, capsys):
    data = _copy(recordings[0], tmp_path, "wrongdict")
    spec = json.loads((data / "markers.json").read_text())
    (data / "markers.json").write_text(json.dumps(spec | {"dictionary": "DICT_APRILTAG_36h11"}))
    out = tmp_path / "map.json"
    assert cli.main(["markers", str(data), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "no DICT_APRILTAG_36h11 marker detected" in err and "dictionary" in err
    assert not out.exists()


def test_ids_without_a_size_are_reported_and_left_out(recordings, tmp_path):
    data = _copy(recordings[0], tmp_path, "sizes")
    spec = json.loads((data / "markers.json").read_text())
    length = spec["marker_length_m"]
    (data / "markers.json").write_text(json.dumps({"dictionary": spec["dictionary"],
                                                   "marker_lengths_m": {str(i): length for i in range(5)}}))
    out = tmp_path / "map.json"
    assert cli.main(["markers", str(data), "--out", str(out), "-q"]) == 0
    report = json.loads((tmp_path / "map.report.json").read_text())
    assert report["detection"]["unknown_size_ids"] == [5, 6, 7]
    assert set(MarkerMap.load(out).ids) <= set(range(5))


def test_wrong_marker_length_is_rejected_per_observation(recordings, tmp_path, capsys):
    data = _copy(recordings[0], tmp_path, "length")
    spec = json.loads((data / "markers.json").read_text())
    (data / "markers.json").write_text(json.dumps(spec | {"marker_length_m": spec["marker_length_m"] * 0.8}))
    assert cli.main(["markers", str(data), "--out", str(tmp_path / "map.json")]) == 2
    err = capsys.readouterr().err
    assert "wrong marker length" in err
    # and it says what the depth measured: the printed 60 mm (a 20 % error is beyond what depth
    # self-calibration accepts as a sensor's scale error, so it is refused as such)
    assert re.search(r"makes (it|a 48\.0 mm marker) (59|60|61)\.\d mm", err)


def test_register_against_missing_or_foreign_map(recordings, tmp_path, capsys):
    train, scan = recordings
    assert cli.main(["markers", str(scan), "--map", str(tmp_path / "none.json")]) == 2
    assert "marker map not found" in capsys.readouterr().err
    foreign = {"dictionary": "DICT_5X5_50", "reference_id": 0,
               "markers": {"0": {"T_world_marker": np.eye(4).tolist(), "length_m": 0.06}}}
    (tmp_path / "foreign.json").write_text(json.dumps(foreign))
    assert cli.main(["markers", str(scan), "--map", str(tmp_path / "foreign.json"),
                     "--report", str(tmp_path / "r.json")]) == 2
    assert "differs from the map's" in capsys.readouterr().err


def test_rerun_recording_is_written(recordings, tmp_path):
    rrd = tmp_path / "markers.rrd"
    assert cli.main(["markers", str(recordings[1]), "--out", str(tmp_path / "m.json"), "--rerun", str(rrd),
                     "--min-views", "1", "-q"]) == 0
    from rerun.chunk import RrdReader

    paths = {chunk.entity_path for chunk in RrdReader(rrd).stream().to_chunks()}
    marker_ids = MarkerMap.load(tmp_path / "m.json").ids
    assert {f"/world/markers/{i}" for i in marker_ids} <= paths  # marker poses
    assert {f"/world/markers/{i}/outline" for i in marker_ids} <= paths
    views = [v["view"] for v in json.loads((tmp_path / "m.report.json").read_text())["views"]]
    assert {f"/world/cameras/{v}/image" for v in views} <= paths  # camera frusta (pinholes)
    assert any(p.endswith("/image/detections") for p in paths)  # images with detections
    assert "/plots/markers/reprojection_rms_px" in paths  # every time series under plots/


def test_duplicate_id_in_one_image_is_reported_and_dropped(recordings, tmp_path):
    import cv2

    data = _copy(recordings[0], tmp_path, "duplicate")
    frames = json.loads((data / "groundtruth" / "marker_corners.json").read_text())["frames"]
    view = next(i for i, f in enumerate(frames) if f)  # a frame that sees a marker
    marker_id = int(sorted(frames[view], key=int)[0])
    path = data / "color" / f"{view:06d}.png"
    image = cv2.imread(str(path))
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, json.loads((data / "markers.json").read_text())
                                                           ["dictionary"]))
    patch = cv2.cvtColor(cv2.aruco.generateImageMarker(dictionary, marker_id, 48, borderBits=1), cv2.COLOR_GRAY2BGR)
    white = np.full((64, 64, 3), 255, np.uint8)
    white[8:56, 8:56] = patch
    # paste the copy where the frame shows no marker of its own
    corners = np.concatenate([np.array(c["corners_px"]) for c in frames[view].values()])
    for y, x in ((10, 10), (10, 566), (406, 10), (406, 566)):
        if not np.any((corners[:, 0] > x - 20) & (corners[:, 0] < x + 84) & (corners[:, 1] > y - 20)
                      & (corners[:, 1] < y + 84)):
            image[y:y + 64, x:x + 64] = white
            break
    cv2.imwrite(str(path), image)
    assert cli.main(["markers", str(data), "--out", str(tmp_path / "map.json"), "-q"]) == 0
    report = json.loads((tmp_path / "map.report.json").read_text())
    assert {"view": view, "marker_ids": [marker_id]} in report["detection"]["duplicate_ids"]
    assert not any(r["view"] == view and r["marker_id"] == marker_id for r in report["graph"]["residuals"])


def test_depth_calibration_through_the_cli_config_and_fuse(recordings, tmp_path, capsys):
    """`velvet markers` measures a 2 % depth scale error and says so; --config / --no-depth-calibration
    switch it off; the report feeds `velvet fuse --depth-correction`, whose depth is then corrected."""
    from velvet.acquisition.calibration import corrected_dataset, load_depth_correction

    data = _copy(recordings[0], tmp_path, "biased")
    ms.add_depth_errors(data, scale=1.02)
    out = tmp_path / "map.json"
    assert cli.main(["markers", str(data), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert re.search(r"depth +depth scale 1\.0[12]\d\d", printed)
    correction = load_depth_correction(tmp_path / "map.report.json")
    assert abs(correction.scale - 1.02) < DEPTH_SCALE_TOL and correction.applied
    raw, fixed = open_dataset(data), corrected_dataset(open_dataset(data), correction)
    z_raw, z_fixed = raw.read_depth(0), fixed[0].depth_m
    valid = z_raw > 0
    assert np.allclose(z_fixed[valid] * correction.scale + correction.offset_m, z_raw[valid], atol=1e-5)
    assert np.all(z_fixed[~valid] == 0)
    off = tmp_path / "off.json"
    off.write_text(json.dumps({"calibrate_depth": False, "depth_correlation_factor": 4.0}))
    assert cli.main(["markers", str(data), "--out", str(tmp_path / "map_off.json"), "--config", str(off), "-q"]) == 0
    report = json.loads((tmp_path / "map_off.report.json").read_text())
    assert report["depth_calibration"]["enabled"] is False and "depth_correction" not in report["depth_calibration"]
    saved = json.loads(config_path_for(tmp_path / "map_off.report.json").read_text())
    assert "4.0" in json.dumps(saved) and "calibrate_depth" in json.dumps(saved)
    assert cli.main(["markers", str(data), "--out", str(tmp_path / "map_nc.json"), "--no-depth-calibration", "-q"]) == 0
    assert "depth_correction" not in json.loads((tmp_path / "map_nc.report.json").read_text())["depth_calibration"]
    off.write_text(json.dumps({"depth_sigma": 0.002}))
    assert cli.main(["markers", str(data), "--out", str(tmp_path / "bad.json"), "--config", str(off)]) == 2
    assert "unknown acquisition config key(s) ['depth_sigma']" in capsys.readouterr().err


def test_every_frame_size_is_checked(recordings, tmp_path, capsys):
    """A 320x240 depth in frame 3 (frame 0 is fine) is refused naming the frame, not used."""
    import cv2

    data = _copy(recordings[0], tmp_path, "sizes3")
    ds = open_dataset(data)
    depth = cv2.imread(str(ds.depth_path(3)), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(ds.depth_path(3)), cv2.resize(depth, (320, 240), interpolation=cv2.INTER_NEAREST))
    assert cli.main(["markers", str(data), "--out", str(tmp_path / "m.json")]) == 2
    err = capsys.readouterr().err
    assert "frame 3's depth image is 320x240, but camera.json says 640x480" in err
