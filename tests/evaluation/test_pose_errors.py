"""BOP pose errors against answers known in closed form."""

from __future__ import annotations

import math

import numpy as np
import pytest

from velvet import geometry
from velvet.camera import PinholeCamera
from velvet.datasets.synth import make_object
from velvet.datasets.synth.objects import ObjectSymmetries, object_symmetries
from velvet.evaluation import add, adds, mspd, mssd, symmetry_group, vsd
from velvet.evaluation.pose_errors import DEFAULT_SYMMETRY_STEP_FRACTION, depth_to_distance
from velvet.mesh import Mesh
from velvet.render import mesh_depth

#: Closed-form answers are computed in float64 from the same points: round-off only.
EXACT_M = 1e-9
#: Rotations about a continuous axis are sampled so that no point moves more than this fraction of the
#: diameter between samples (BOP's 1 %), so MSSD of an exact symmetric pose is at most half a step.
SAMPLED_FRACTION = DEFAULT_SYMMETRY_STEP_FRACTION
CAMERA = PinholeCamera(640, 480, 570.3, 570.3, 319.5, 239.5)


def _cylinder_points(radius=0.05, height=0.1, n_angles=36, n_rings=5) -> np.ndarray:
    angles = 2 * np.pi * np.arange(n_angles) / n_angles
    zs = np.linspace(0.0, height, n_rings)
    A, Z = np.meshgrid(angles, zs)
    return np.stack([radius * np.cos(A), radius * np.sin(A), Z], -1).reshape(-1, 3)


def _pose(rotvec=(0.3, -0.2, 0.1), t=(0.02, -0.03, 0.7)) -> np.ndarray:
    return geometry.from_rotvec(np.asarray(rotvec, float), np.asarray(t, float))


def test_add_of_a_translation_offset_is_its_length():
    points = _cylinder_points()
    T = _pose()
    offset = np.array([0.003, -0.004, 0.012])  # 13 mm
    T_e = T.copy()
    T_e[:3, 3] += offset
    assert add(points, T_e, T) == pytest.approx(np.linalg.norm(offset), abs=EXACT_M)
    assert add(points, T, T) == 0.0


def test_adds_of_a_cylinder_rotated_about_its_axis_is_zero_and_add_is_not():
    n_angles = 36
    points = _cylinder_points(n_angles=n_angles)
    T = _pose()
    # three steps of the sampling: every point lands exactly on another
    T_e = T @ geometry.from_rotvec(np.array([0.0, 0.0, 3 * 2 * np.pi / n_angles]))
    assert adds(points, T_e, T) == pytest.approx(0.0, abs=EXACT_M)
    # ADD sees the chord 2 r sin(theta / 2) of every point
    assert add(points, T_e, T) == pytest.approx(2 * 0.05 * math.sin(3 * np.pi / n_angles), abs=EXACT_M)


def test_mssd_with_the_discrete_symmetry_of_a_box():
    mesh, _ = make_object("box_flat")
    points = mesh.vertices
    group = symmetry_group(object_symmetries("box_flat"), points)
    T = _pose()
    half_turn = geometry.from_rotvec(np.array([0.0, 0.0, np.pi]))
    offset = np.array([0.0, 0.005, 0.0])
    T_e = T @ half_turn
    T_e[:3, 3] += offset
    assert mssd(points, T_e, T, group) == pytest.approx(np.linalg.norm(offset), abs=EXACT_M)
    # without symmetries the corners move by the diagonal of the footprint (0.20 x 0.12 m), the offset aside
    no_symmetry = symmetry_group(None, points)
    assert mssd(points, T @ half_turn, T, no_symmetry) == pytest.approx(math.hypot(0.20, 0.12), abs=EXACT_M)


def test_mssd_with_a_continuous_symmetry_is_within_half_a_sampling_step():
    mesh, _ = make_object("keg")
    points = mesh.vertices
    group = symmetry_group(object_symmetries("keg"), points)
    T = _pose()
    T_e = T @ geometry.from_rotvec(np.array([0.0, 0.0, 1.2345]))
    error = mssd(points, T_e, T, group)
    assert error <= SAMPLED_FRACTION * mesh.diameter() / 2
    # the top-bottom flip is a symmetry too
    flip = object_symmetries("keg").discrete[0]
    assert mssd(points, T @ flip, T, group) == pytest.approx(0.0, abs=EXACT_M)
    assert mssd(points, T @ flip, T, symmetry_group(None, points)) > 0.1  # the rims swap: tens of centimetres


def test_mssd_of_a_sphere_is_the_displacement_of_its_centre():
    mesh, _ = make_object("ball")
    points = mesh.vertices
    group = symmetry_group(object_symmetries("ball"), points)
    assert group.rotation_centre is not None
    T = _pose()
    offset = np.array([0.004, 0.0, -0.003])
    T_e = _pose(rotvec=(1.1, 2.0, -0.4))
    centre = np.array([0.0, 0.0, 0.07])
    # place the estimate so that its centre lies ``offset`` from the true centre
    T_e[:3, 3] = geometry.transform_points(T, centre[None])[0] + offset - T_e[:3, :3] @ centre
    assert mssd(points, T_e, T, group) == pytest.approx(np.linalg.norm(offset), abs=EXACT_M)


def test_mspd_of_a_sideways_shift_is_focal_length_times_shift_over_nearest_depth():
    points = _cylinder_points()
    T = _pose(rotvec=(0.0, 0.0, 0.0), t=(0.0, 0.0, 0.8))
    shift = 0.002
    T_e = T.copy()
    T_e[0, 3] += shift
    z_min = float(geometry.transform_points(T, points)[:, 2].min())
    group = symmetry_group(None, points)
    assert mspd(points, T_e, T, group, CAMERA) == pytest.approx(CAMERA.fx * shift / z_min, rel=1e-9)


def test_mssd_is_symmetry_aware_only_where_declared():
    points = _cylinder_points()
    T = _pose()
    T_e = T @ geometry.from_rotvec(np.array([0.0, 0.0, np.pi / 2]))
    cylinder = ObjectSymmetries(continuous=(((0.0, 0.0, 1.0), (0.0, 0.0, 0.0)),))
    assert mssd(points, T_e, T, symmetry_group(cylinder, points)) < SAMPLED_FRACTION * 0.12
    assert mssd(points, T_e, T, symmetry_group(None, points)) == pytest.approx(0.05 * math.sqrt(2), abs=EXACT_M)


@pytest.fixture(scope="module")
def drum_scene():
    mesh, _ = make_object("drum")
    T = geometry.invert(geometry.look_at(np.array([0.3, -0.4, 0.5]), np.array([0.0, 0.0, 0.07])))
    depth, _ = mesh_depth(mesh, CAMERA, T)
    return mesh, T, depth


def test_vsd_of_identical_poses_is_zero(drum_scene):
    mesh, T, depth = drum_scene
    np.testing.assert_array_equal(vsd(mesh, T, T, depth, CAMERA), 0.0)


def test_vsd_of_a_disjoint_pose_is_one(drum_scene):
    mesh, T, depth = drum_scene
    T_far = T.copy()
    T_far[0, 3] += 0.5  # half a metre to the side: the silhouettes do not overlap
    np.testing.assert_array_equal(vsd(mesh, T_far, T, depth, CAMERA), 1.0)


def test_vsd_of_a_depth_shift_counts_pixels_by_tolerance(drum_scene):
    mesh, T, _ = drum_scene
    # a fronto-parallel plate 0.2 m wide at 0.6 m; the estimate lies 2 cm further along the optical axis.
    # No occluder and no test depth (0 everywhere): everything rendered is visible. Shared pixels differ
    # by 2 cm x ray length / z: under tau = 0.05 x diameter (14 mm) they count as wrong, above 0.15 x d
    # (42 mm) as right; the rim where only the nearer plate is drawn always counts.
    s = 0.1
    plate = Mesh(np.array([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]], float), np.array([[0, 1, 2], [0, 2, 3]]))
    T_g = geometry.make_transform(None, np.array([0.0, 0.0, 0.6]))
    T_e = geometry.make_transform(None, np.array([0.0, 0.0, 0.62]))
    d = plate.diameter()
    empty = np.zeros(CAMERA.shape)
    errors = vsd(plate, T_e, T_g, empty, CAMERA, taus=(0.05, 0.15))
    depth_g, _ = mesh_depth(plate, CAMERA, T_g)
    depth_e, _ = mesh_depth(plate, CAMERA, T_e)
    union = int(((depth_g > 0) | (depth_e > 0)).sum())
    both = (depth_g > 0) & (depth_e > 0)
    gap = np.abs(depth_to_distance(depth_g, CAMERA) - depth_to_distance(depth_e, CAMERA))[both] / d
    assert gap.min() > 0.05 and gap.max() < 0.15
    only_one = union - int(both.sum())
    assert errors[0] == pytest.approx(1.0)
    assert errors[1] == pytest.approx(only_one / union) and 0 < errors[1] < 0.2


def test_branch_and_bound_finds_the_brute_force_minimum():
    from velvet.evaluation.pose_errors import _max_errors

    mesh, _ = make_object("keg")
    points = mesh.vertices
    group = symmetry_group(object_symmetries("keg"), points)
    rng = np.random.default_rng(5)
    for _ in range(3):
        T = _pose(rotvec=rng.normal(size=3))
        T_e = _pose(rotvec=rng.normal(size=3), t=(0.03, 0.0, 0.72))
        T_e_points = geometry.transform_points(T_e, points)
        brute = float(_max_errors(T_e_points, points, T, group.transforms, None).min())
        assert mssd(points, T_e, T, group) == brute
