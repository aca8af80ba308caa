"""Object symmetries: every declared symmetry maps the generator's mesh onto itself; the clutter writer stores them."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest

from velvet import geometry
from velvet.datasets.bop import read_bop_models_info
from velvet.datasets.synth import SynthConfig, make_object, object_names
from velvet.datasets.synth.clutter import ClutterConfig, synth_clutter
from velvet.datasets.synth.objects import ObjectSymmetries, object_symmetries

#: A symmetry maps every vertex onto the surface within this: surfaces of revolution are tessellated in
#: 128 steps (chord sagitta 0.03 mm at r = 0.11 m, rotated vertices land between vertices), the ball's
#: profile in 64; 0.3 mm is far below the millimetres a wrong symmetry would move a vertex.
ON_SURFACE_TOLERANCE_M = 0.3e-3
#: A rotation that is NOT a symmetry must move some vertex off the surface by more than this.
OFF_SURFACE_MIN_M = 5e-3
#: Angles tried for each continuous symmetry (not multiples of the 128-step tessellation).
CONTINUOUS_TEST_ANGLES_RAD = (0.37, 1.9, 3.3, 5.1)


def _max_distance_to_surface(mesh, points) -> float:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return float(scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy().max())


def _rotation_about(axis, offset, angle) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    R = geometry.rotvec_to_matrix(axis * angle)
    return geometry.make_transform(R, np.asarray(offset) - R @ np.asarray(offset))


@pytest.mark.parametrize("name", object_names())
def test_declared_symmetries_map_the_mesh_onto_itself(name):
    mesh, _ = make_object(name)
    sym = object_symmetries(name)
    assert not sym.is_empty
    transforms = list(sym.discrete) + [_rotation_about(a, o, angle) for a, o in sym.continuous
                                       for angle in CONTINUOUS_TEST_ANGLES_RAD]
    for T in transforms:
        assert geometry.is_transform(T)
        moved = geometry.transform_points(T, mesh.vertices)
        assert _max_distance_to_surface(mesh, moved) < ON_SURFACE_TOLERANCE_M


@pytest.mark.parametrize("name", ["box_tall", "box_flat", "keg", "drum"])
def test_a_quarter_turn_is_not_a_symmetry(name):
    # about x through the centre for every non-ball object (a box turned 90 degrees, a keg lying down)
    mesh, _ = make_object(name)
    centre = mesh.bounds().mean(axis=0)
    T = _rotation_about((1, 0, 0), centre, np.pi / 2)
    assert _max_distance_to_surface(mesh, geometry.transform_points(T, mesh.vertices)) > OFF_SURFACE_MIN_M


def test_dict_round_trip_is_the_database_form():
    sym = object_symmetries("keg")
    data = sym.as_dict()
    assert data["symmetries_continuous"] == [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}]
    assert len(data["symmetries_discrete"][0]) == 16
    back = ObjectSymmetries.from_dict(json.loads(json.dumps(data)))
    np.testing.assert_array_equal(back.discrete[0], sym.discrete[0])
    assert ObjectSymmetries.from_dict({}).is_empty


def test_clutter_writes_symmetries_into_models_info(tmp_path):
    config = ClutterConfig(synth=SynthConfig().ideal(), isolated_per_object=0, cluttered_scenes=1, min_objects=5)
    out = synth_clutter(tmp_path / "clutter", config=config, seed=1)
    raw = json.loads((out / "models" / "models_info.json").read_text())
    info = read_bop_models_info(out / "models")
    for obj_id, name in enumerate(object_names(), start=1):
        sym = object_symmetries(name)
        assert len(info[obj_id].symmetries_discrete) == len(sym.discrete)
        assert len(info[obj_id].symmetries_continuous) == len(sym.continuous)
        for T_file, T in zip(info[obj_id].symmetries_discrete, sym.discrete):
            np.testing.assert_allclose(T_file, T, atol=1e-12)
        for (axis, offset), (axis_f, offset_f) in zip(sym.continuous, info[obj_id].symmetries_continuous):
            np.testing.assert_allclose(axis_f, axis)
            np.testing.assert_allclose(offset_f, offset, atol=1e-12)
    box_height_mm = 220.0
    flip = np.asarray(raw["1"]["symmetries_discrete"][1]).reshape(4, 4)  # half turn about x through the centre
    np.testing.assert_allclose(flip[:3, 3], [0.0, 0.0, box_height_mm], atol=1e-9)  # BOP form: millimetres
