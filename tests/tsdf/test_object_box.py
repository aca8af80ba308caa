"""The automatic object box grows to an object that reaches into the marker ring instead of cutting it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from velvet import geometry
from velvet.datasets import open_dataset
from velvet.datasets.recorded import read_tum_trajectory
from velvet.datasets.synth import SynthConfig
from velvet.datasets.synth.generate import SynthObject, synth_scan
from velvet.datasets.synth.objects import load_mesh_object
from velvet.tsdf import TSDFConfig
from velvet.tsdf.pipeline import _MARKER_RADIUS_FRACTION, find_object_box, support_frame

#: 56 cm long: its ends lie well beyond 0.85 x the median marker radius (~0.2 m) of the synthetic ring.
LONG_BOX_M = (0.56, 0.07, 0.09)
#: The box must hold the object's whole footprint; its percentile extent may fall short of the true
#: corners by up to a couple of mm (0.5% of the points are ignored at either end), less than the padding.
FOOTPRINT_SLACK_M = 0.005


@pytest.fixture(scope="module")
def long_box(tmp_path_factory):
    root = tmp_path_factory.mktemp("box")
    trimesh.creation.box(extents=LONG_BOX_M).export(root / "long.ply")
    mesh, texture = load_mesh_object(root / "long.ply", seed=1)
    synth_scan(root / "scan", obj=SynthObject("long", mesh, texture), config=SynthConfig(n_views=8).ideal(), seed=3)
    return open_dataset(root / "scan")


def test_the_box_holds_an_object_reaching_into_the_marker_ring(long_box):
    gt = long_box.root / "groundtruth"
    _, poses = read_tum_trajectory(gt / "trajectory.txt")
    markers = json.loads((gt / "markers.json").read_text())["markers"]
    T_world_marker = {int(k): np.array(v["T_world_marker"]) for k, v in markers.items()}
    T_world_support = support_frame(T_world_marker)
    T_support_world = geometry.invert(T_world_support)
    centres = np.array([geometry.translation_of(T_support_world @ T) for T in T_world_marker.values()])
    box = find_object_box(long_box, list(enumerate(poses)), T_world_support, marker_centres_support=centres,
                          config=TSDFConfig())
    # the true footprint corners in the support frame
    half = np.array(LONG_BOX_M) / 2
    corners = np.array([[sx * half[0], sy * half[1], 0.0] for sx in (-1, 1) for sy in (-1, 1)])
    T_world_object = np.loadtxt(gt / "T_world_object.txt")
    corners_support = geometry.transform_points(T_support_world @ T_world_object, corners)
    ring = _MARKER_RADIUS_FRACTION * np.median(np.linalg.norm(centres[:, :2] - centres[:, :2].mean(0), axis=1))
    assert np.linalg.norm(corners_support[:, :2] - centres[:, :2].mean(0), axis=1).max() > ring, \
        "the object reaches beyond the old cut"
    assert np.all(corners_support[:, :2] >= box.box_min[:2] - FOOTPRINT_SLACK_M)
    assert np.all(corners_support[:, :2] <= box.box_max[:2] + FOOTPRINT_SLACK_M)
    assert box.box_max[2] == pytest.approx(LONG_BOX_M[2] + TSDFConfig().box_padding_m, abs=0.005)
