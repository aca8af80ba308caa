"""Pose errors of the BOP benchmark (Hodaň et al., "BOP: Benchmark for 6D Object Pose Estimation"), in SI units.

All functions take the model's points in its own frame (metres) and two poses ``T_camera_object``
(estimate and ground truth, (4, 4) metres) and return metres (or pixels for MSPD, a fraction for VSD):

- :func:`add`   mean distance between corresponding model points (Hinterstoisser et al.).
- :func:`adds`  mean distance from each ground-truth point to the nearest estimated point (symmetric
  objects; "ADI" in the BOP toolkit).
- :func:`mssd`  maximum symmetry-aware surface distance: the smallest, over the model's symmetries,
  largest distance between corresponding points.
- :func:`mspd`  the same in the image: pixels between the projections.
- :func:`vsd`   visible surface discrepancy on the depth image, rendered with velvet's rasteriser
  (``velvet.render.mesh_depth``) at each of several tolerances tau.
- :func:`rotation_error_rad`, :func:`translation_error_m` plain pose differences.

Symmetries are given as :class:`~velvet.datasets.synth.objects.ObjectSymmetries` (BOP's
continuous/discrete form); :func:`symmetry_transforms` turns them into a finite set of transforms
the way the BOP toolkit does (continuous ones sampled finely enough that no point moves more than a
small fraction of the diameter between samples). Two or more non-parallel continuous axes through one
point (a sphere) mean *every* rotation about that point: those are handled exactly, see
:class:`SymmetryGroup`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import geometry
from ..camera import PinholeCamera
from ..datasets.synth.objects import ObjectSymmetries
from ..errors import ConfigError
from ..mesh import Mesh

__all__ = ["SymmetryGroup", "symmetry_group", "add", "adds", "mssd", "mspd", "vsd", "vsd_from_depths",
           "rotation_error_rad", "translation_error_m", "depth_to_distance", "BOP19_VSD_DELTA_M",
           "BOP19_VSD_TAUS", "DEFAULT_SYMMETRY_STEP_FRACTION", "metric_points"]

#: BOP's sampling of continuous symmetries: no model point moves more than this fraction of the
#: object diameter between two consecutive sampled rotations (the BOP toolkit's max_sym_disc_step).
DEFAULT_SYMMETRY_STEP_FRACTION = 0.01
#: VSD misalignment tolerance delta of BOP 2019+ (15 mm): model pixels up to this far behind the
#: observed surface still count as visible (absorbs sensor noise at object borders).
BOP19_VSD_DELTA_M = 0.015
#: VSD error tolerances tau of BOP 2019+, fractions of the object diameter (0.05, 0.10, ..., 0.50).
BOP19_VSD_TAUS = tuple(round(0.05 * k, 2) for k in range(1, 11))
#: Two continuous symmetry axes count as parallel when their directions differ by less than this
#: (radians), and as meeting when they pass within this many metres of each other (1 um: far below
#: any model detail, far above the round-off of offsets stored in mm).
_AXIS_PARALLEL_RAD = 1e-6
_AXIS_POINT_M = 1e-6


@dataclass(frozen=True, eq=False)
class SymmetryGroup:
    """A finite set of symmetry transforms of one model, ready for MSSD/MSPD.

    Attributes:
        transforms: (K, 4, 4) float64 T_object_object, the identity first.
        rotation_centre: (3,) metres, object frame, when every rotation about this point is a
            symmetry (a sphere); then MSSD/MSPD also try the one rotation about it that aligns the
            estimate's orientation with the ground truth's, which makes MSSD exact (the error is the
            displacement of the centre). None otherwise.
    """

    transforms: np.ndarray
    rotation_centre: np.ndarray | None = None

    def candidates(self, R_estimate: np.ndarray, R_truth: np.ndarray) -> np.ndarray:
        """(K', 4, 4) the transforms to minimise over for one estimate/ground-truth pair."""
        if self.rotation_centre is None:
            return self.transforms
        c = self.rotation_centre
        R = R_truth.T @ R_estimate  # rotation S with R_truth S = R_estimate
        S = geometry.make_transform(R, c - R @ c)
        return np.concatenate([self.transforms, S[None]])


def _rotation_about(axis: np.ndarray, offset: np.ndarray, angle: float) -> np.ndarray:
    R = geometry.rotvec_to_matrix(axis * angle)
    return geometry.make_transform(R, offset - R @ offset)


def symmetry_group(symmetries: ObjectSymmetries | None, points_object: np.ndarray, *,
                   step_fraction: float = DEFAULT_SYMMETRY_STEP_FRACTION) -> SymmetryGroup:
    """The finite symmetry set of a model, BOP-style.

    Every discrete transform (and the identity) is combined with every sampled rotation of each
    continuous symmetry (discrete first, then the continuous rotation, as the BOP toolkit does). A
    continuous symmetry is sampled in ``n`` equal steps with ``n`` the smallest count for which the
    point farthest from the axis travels at most ``step_fraction`` x diameter per step.

    Args:
        symmetries: the model's symmetries (object frame, metres); None = none.
        points_object: (N, 3) model points, metres (for the diameter and the distances to the axes).
        step_fraction: sampling step of continuous symmetries as a fraction of the diameter.
    """
    if not step_fraction > 0:
        raise ConfigError(f"symmetry step_fraction must be positive, got {step_fraction}")
    identity = np.eye(4)[None]
    if symmetries is None or symmetries.is_empty:
        return SymmetryGroup(identity)
    points = np.asarray(points_object, dtype=np.float64).reshape(-1, 3)
    discrete = np.concatenate([identity] + [np.asarray(T, dtype=np.float64).reshape(1, 4, 4)
                                            for T in symmetries.discrete])
    axes = []
    for axis, offset in symmetries.continuous:
        axis = np.asarray(axis, dtype=np.float64)
        norm = np.linalg.norm(axis)
        if not norm > 0:
            raise ConfigError("a continuous symmetry has a zero axis")
        axes.append((axis / norm, np.asarray(offset, dtype=np.float64)))
    centre = _common_rotation_centre(axes)
    if centre is not None:
        return SymmetryGroup(discrete, centre)
    if not axes:
        return SymmetryGroup(discrete)
    diameter = _diameter(points)
    rotations = [np.eye(4)[None]]
    for axis, offset in axes:
        rel = points - offset
        radius = float(np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1).max()) if len(points) else 0.0
        step = step_fraction * diameter
        n = max(1, math.ceil(2 * math.pi * radius / step)) if step > 0 else 1
        rotations.append(np.stack([_rotation_about(axis, offset, 2 * math.pi * k / n) for k in range(1, n)])
                         if n > 1 else np.empty((0, 4, 4)))
    continuous = np.concatenate(rotations)
    # T = R_continuous @ T_discrete: first the discrete symmetry, then the continuous rotation
    return SymmetryGroup(np.einsum("cij,djk->dcik", continuous, discrete).reshape(-1, 4, 4))


def _common_rotation_centre(axes: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray | None:
    """The point all axes pass through when there are two non-parallel ones (full rotation group), else None."""
    if len(axes) < 2:
        return None
    a0, o0 = axes[0]
    for a1, o1 in axes[1:]:
        if np.arccos(min(1.0, abs(float(a0 @ a1)))) <= _AXIS_PARALLEL_RAD:
            continue
        # closest points of the two lines; they must meet
        w = o0 - o1
        b = float(a0 @ a1)
        denominator = 1.0 - b * b
        s = (b * float(a1 @ w) - float(a0 @ w)) / denominator
        t = (float(a1 @ w) - b * float(a0 @ w)) / denominator
        p0, p1 = o0 + s * a0, o1 + t * a1
        if np.linalg.norm(p0 - p1) > _AXIS_POINT_M:
            raise ConfigError("two non-parallel continuous symmetry axes do not intersect; BOP's form cannot "
                              "describe such a model (check the offsets)")
        centre = (p0 + p1) / 2
        for a, o in axes:
            rel = centre - o
            if np.linalg.norm(rel - (rel @ a) * a) > _AXIS_POINT_M:
                raise ConfigError("three or more continuous symmetry axes do not meet in one point")
        return centre
    return None


def _diameter(points: np.ndarray) -> float:
    if len(points) < 2:
        return 0.0
    return Mesh(points, np.zeros((0, 3), np.int64)).diameter()


def metric_points(mesh: Mesh, *, max_points: int | None = None) -> np.ndarray:
    """(N, 3) the points errors are measured on: the mesh vertices (as BOP does), an evenly strided
    subset when there are more than ``max_points``."""
    vertices = mesh.vertices
    if max_points is not None and len(vertices) > max_points:
        vertices = vertices[np.linspace(0, len(vertices) - 1, max_points).astype(np.int64)]
    return vertices


def _transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    return points @ T[:3, :3].T + T[:3, 3]


def add(points_object: np.ndarray, T_estimate: np.ndarray, T_truth: np.ndarray) -> float:
    """ADD: mean distance (m) between each model point under the estimated and the true pose."""
    points = np.asarray(points_object, dtype=np.float64)
    return float(np.linalg.norm(_transform(T_estimate, points) - _transform(T_truth, points), axis=1).mean())


def adds(points_object: np.ndarray, T_estimate: np.ndarray, T_truth: np.ndarray) -> float:
    """ADD-S: mean over the true model points of the distance (m) to the nearest estimated model point."""
    from scipy.spatial import cKDTree

    points = np.asarray(points_object, dtype=np.float64)
    distances, _ = cKDTree(_transform(T_estimate, points)).query(_transform(T_truth, points), k=1)
    return float(np.mean(distances))


#: Points of the model used for the lower bounds of the branch and bound in :func:`_max_error_over`.
_BOUND_POINTS = 256


def _max_errors(points_estimate: np.ndarray, points_object: np.ndarray, T_truth: np.ndarray,
                candidates: np.ndarray, project) -> np.ndarray:
    """(K,) max over the points of |estimate - T_truth S_k x| for each candidate S_k."""
    out = np.empty(len(candidates))
    # chunks bound the memory of (K, N, 3) arrays for models with many points and many symmetries
    chunk = max(1, int(2_000_000 // max(1, len(points_object))))
    T_truth = np.asarray(T_truth, dtype=np.float64)
    for start in range(0, len(candidates), chunk):
        T = T_truth @ candidates[start:start + chunk]
        truth = np.matmul(points_object[None], T[:, :3, :3].transpose(0, 2, 1)) + T[:, None, :3, 3]
        if project is not None:
            truth = project(truth)
        diff = truth - points_estimate[None]
        out[start:start + len(T)] = np.sqrt(np.max(np.sum(diff * diff, axis=2), axis=1))
    return out


def _max_error_over(points_estimate: np.ndarray, points_object: np.ndarray, T_truth: np.ndarray,
                    candidates: np.ndarray, *, project=None) -> float:
    """min over candidates of the max point error, exactly, by branch and bound: the max over a subset
    of the points is a lower bound of the max over all, so candidates are checked in the order of
    their bounds until the next bound cannot beat the best exact value found."""
    if len(candidates) == 1 or len(points_object) <= _BOUND_POINTS:
        return float(_max_errors(points_estimate, points_object, T_truth, candidates, project).min())
    subset = np.linspace(0, len(points_object) - 1, _BOUND_POINTS).astype(np.int64)
    bounds = _max_errors(points_estimate[subset], points_object[subset], T_truth, candidates, project)
    best = math.inf
    for k in np.argsort(bounds):
        if bounds[k] >= best:
            break
        best = min(best, float(_max_errors(points_estimate, points_object, T_truth, candidates[k:k + 1],
                                           project)[0]))
    return best


def mssd(points_object: np.ndarray, T_estimate: np.ndarray, T_truth: np.ndarray, group: SymmetryGroup) -> float:
    """MSSD (m): min over symmetries S of max over points x of |T_estimate x - T_truth S x|."""
    points = np.asarray(points_object, dtype=np.float64)
    candidates = group.candidates(np.asarray(T_estimate)[:3, :3], np.asarray(T_truth)[:3, :3])
    return _max_error_over(_transform(T_estimate, points), points, T_truth, candidates)


def mspd(points_object: np.ndarray, T_estimate: np.ndarray, T_truth: np.ndarray, group: SymmetryGroup,
         camera: PinholeCamera) -> float:
    """MSPD (pixels): min over symmetries S of max over points x of |proj(T_estimate x) - proj(T_truth S x)|."""
    points = np.asarray(points_object, dtype=np.float64)

    def project(p: np.ndarray) -> np.ndarray:
        z = p[..., 2:3]
        z = np.where(np.abs(z) > 1e-12, z, 1e-12)  # points on the camera plane: huge, finite pixels
        return np.concatenate([camera.fx * p[..., 0:1] / z + camera.cx, camera.fy * p[..., 1:2] / z + camera.cy],
                              axis=-1)

    candidates = group.candidates(np.asarray(T_estimate)[:3, :3], np.asarray(T_truth)[:3, :3])
    return _max_error_over(project(_transform(T_estimate, points)), points, T_truth, candidates, project=project)


def rotation_error_rad(T_estimate: np.ndarray, T_truth: np.ndarray) -> float:
    """Angle (rad) of the rotation between the two orientations (no symmetries)."""
    return geometry.rotation_distance(np.asarray(T_estimate), np.asarray(T_truth))


def translation_error_m(T_estimate: np.ndarray, T_truth: np.ndarray) -> float:
    """Distance (m) between the two translations (no symmetries)."""
    return geometry.translation_distance(np.asarray(T_estimate), np.asarray(T_truth))


def depth_to_distance(depth_m: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    """(H, W) float64 distance from the camera centre to the surface at each pixel centre (0 stays 0)."""
    depth = np.nan_to_num(np.asarray(depth_m, dtype=np.float64), nan=0.0)
    u = (np.arange(camera.width, dtype=np.float64) - camera.cx) / camera.fx
    v = (np.arange(camera.height, dtype=np.float64) - camera.cy) / camera.fy
    return depth * np.sqrt(1.0 + u[None, :] ** 2 + v[:, None] ** 2)


def _visible(distance_test: np.ndarray, distance_model: np.ndarray, delta_m: float) -> np.ndarray:
    # BOP 2019 visibility: the model is drawn there and is not behind the observed surface by more than
    # delta, or the sensor saw nothing there
    drawn = distance_model > 0
    return drawn & ((distance_model - distance_test <= delta_m) | (distance_test == 0))


def vsd_from_depths(depth_test_m: np.ndarray, depth_estimate_m: np.ndarray, depth_truth_m: np.ndarray,
                    camera: PinholeCamera, *, diameter_m: float, taus: tuple[float, ...] = BOP19_VSD_TAUS,
                    delta_m: float = BOP19_VSD_DELTA_M) -> np.ndarray:
    """VSD errors (one per tau, each in [0, 1]) from the observed and the two rendered depth images.

    e = (pixels visible in only one of the two + visible in both but further apart than tau x diameter)
    / pixels visible in either. Visibility per BOP 2019 (see :func:`vsd`); depths are (H, W) metres
    along the optical axis, 0 = none; compared as distances from the camera centre, as BOP does.
    """
    if not diameter_m > 0:
        raise ConfigError(f"VSD needs a positive object diameter, got {diameter_m}")
    test = depth_to_distance(depth_test_m, camera)
    estimate = depth_to_distance(depth_estimate_m, camera)
    truth = depth_to_distance(depth_truth_m, camera)
    visible_truth = _visible(test, truth, delta_m)
    # an estimate pixel where the truth is visible counts as visible even when hidden in the test
    # image (so a correct estimate of a partly occluded object is not punished)
    visible_estimate = _visible(test, estimate, delta_m) | (visible_truth & (estimate > 0))
    both = visible_truth & visible_estimate
    union = int((visible_truth | visible_estimate).sum())
    if union == 0:
        return np.ones(len(taus))
    only_one = union - int(both.sum())
    gaps = np.abs(truth[both] - estimate[both]) / diameter_m
    return np.array([(int((gaps >= tau).sum()) + only_one) / union for tau in taus])


def vsd(mesh: Mesh, T_estimate: np.ndarray, T_truth: np.ndarray, depth_test_m: np.ndarray,
        camera: PinholeCamera, *, diameter_m: float | None = None, taus: tuple[float, ...] = BOP19_VSD_TAUS,
        delta_m: float = BOP19_VSD_DELTA_M) -> np.ndarray:
    """VSD of one estimate (BOP 2019 variant): (len(taus),) errors in [0, 1], 0 = the visible surfaces agree.

    Both poses are rendered with ``velvet.render.mesh_depth``; a model pixel is visible where it is
    not more than ``delta_m`` behind the observed depth ``depth_test_m`` ((H, W) metres, 0 = none) or
    where nothing was observed. ``taus`` are fractions of the diameter (default: the mesh's).
    """
    from ..render import mesh_depth

    diameter = mesh.diameter() if diameter_m is None else float(diameter_m)
    depth_estimate, _ = mesh_depth(mesh, camera, T_estimate)
    depth_truth, _ = mesh_depth(mesh, camera, T_truth)
    return vsd_from_depths(depth_test_m, depth_estimate, depth_truth, camera, diameter_m=diameter, taus=taus,
                           delta_m=delta_m)
