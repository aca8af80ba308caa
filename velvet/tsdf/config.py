"""Configuration of the TSDF stage: fusion, SDF-tracker refinement, meshing and clean-up.

One :class:`TSDFConfig` for the stage, with nested parts for the tracker and the mesh. Defaults follow
the SDF tracker (Canelhas, Stoyanov, Lilienthal 2013, see ../shared/NOTES.md) scaled to object work:
the same lab used 3 mm voxels with truncation +12 / -6 mm (+4 / -2 voxels) for objects; at velvet's 2 mm
voxels we use +10 / -6 mm (+5 / -3 voxels), so that depth noise of a few mm at 0.6-0.8 m stays inside the
band. All lengths are metres, angles radians.
"""

from __future__ import annotations

import math

from dataclasses import dataclass, field

import numpy as np

from ..errors import ConfigError

__all__ = ["TrackerConfig", "MeshConfig", "TSDFConfig", "PLANNER_TARGET_FACES"]

#: Faces of the stored (planner-ready) scan mesh: the grasp planner's 20 s goal for 400 grasps was met on
#: 20k-face meshes; the full marching-tetrahedra mesh of a 2 mm scan has 150k-400k faces.
PLANNER_TARGET_FACES = 20_000


@dataclass(frozen=True)
class TrackerConfig:
    """SDF-tracker pose refinement (point-to-SDF Gauss-Newton, Huber weights, coarse to fine).

    Attributes:
        enabled: refine each view's pose against the model.
        mode: "two_pass" (default): fuse every view at its marker pose, refine each view against that
            model of all views, then fuse again at the refined poses; "sequential": the paper's
            frame-to-model order (refine each view against the views fused before it). With independent
            marker errors the sequential order inherits the first views' errors (their model is what later
            views align to) while the two-pass model averages them first: measured in scripts/eval_scan.py.
        rounds: in two_pass mode, refine-and-refuse rounds at most (a round whose refinements are all
            refused or skipped ends it: on a well-registered recording the first round changes nothing).
        pixel_steps: coarse-to-fine pixel strides (the paper's {4, 2, 1}).
        max_iterations: Gauss-Newton iterations per stride (the paper's {12, 8, 2}).
        huber_delta_m: Huber threshold on the SDF residual; the paper's c = 0.02 * Dmax with Dmax = 0.10 m.
        damping: damping lambda of the normal equations (the paper's 0.01), applied Marquardt-style as
            H + lambda diag(H), so rotation and translation are damped alike.
        min_step: stop when the twist update's norm falls below this (the paper's 1e-4).
        prior_translation_m, prior_rotation_rad: standard deviations of the prior at the initial (marker)
            pose: how far the marker registration may plausibly be off. The data term dominates wherever the
            surface constrains the pose; the prior holds the free directions of symmetric objects.
        skip_translation_m, skip_rotation_rad: a view whose first Gauss-Newton step at the coarsest stride
            (with the prior) would move its points' centroid less than this and turn it less than this is
            left alone without refining (it costs one coarse step, ~1/20 of a refinement). A mean residual
            cannot decide this: points pushed out of the band by a misalignment stop counting, so a 5 mm
            error can show the residual of an aligned view. Measured on the synthetic keg: with marker
            poses (0.1 mm at the object) the first steps were 0.17 mm / 0.12 deg median, 0.24 mm / 0.29 deg
            at the 90th percentile; with 1 cm / 2 degree injected errors 0.93 mm / 0.39 deg at the 10th.
        min_improvement: a refinement is kept only when it lowers the robust cost on held-out pixels (the
            other half of a pixel checkerboard than the one it was fitted on) by at least this fraction.
            Any refinement lowers the cost a little by fitting the depth noise (measured 8-15% on views whose
            marker pose was already within 0.5 mm); a real misalignment of the order of the noise lowers it by
            a third or more, a 5 mm error by ~99%.
        min_points: fewer valid points than this at a stride and the view is not refined.
        min_weight: model voxels with less accumulated weight do not count (half-seen voxels are noisy).
        flag_translation_m, flag_rotation_rad: a correction larger than either is flagged in the report.
        reject_translation_m, reject_rotation_rad, reject_camera_shift_m: a correction larger than any is
            rejected (the marker pose is kept): the tracker converges locally, so such a step means it slid
            along a symmetric surface, not that the markers were that wrong. The rotation limit is 2.5 times
            the prior's 2 degrees and the camera may move 5 cm (1 cm + 2 degrees at 1 m, doubled): an 85 mm /
            8.8 degree slide on a perturbed recording was applied with the earlier 10 degree limit.
    """

    enabled: bool = True
    mode: str = "two_pass"
    rounds: int = 2
    pixel_steps: tuple[int, ...] = (4, 2, 1)
    max_iterations: tuple[int, ...] = (12, 8, 2)
    huber_delta_m: float = 0.02 * 0.10
    damping: float = 0.01
    min_step: float = 1e-4
    prior_translation_m: float = 0.005
    prior_rotation_rad: float = float(np.deg2rad(2.0))
    skip_translation_m: float = 0.0005
    skip_rotation_rad: float = float(np.deg2rad(0.35))
    min_improvement: float = 0.1
    min_points: int = 200
    min_weight: float = 0.5
    flag_translation_m: float = 0.005
    flag_rotation_rad: float = float(np.deg2rad(2.0))
    reject_translation_m: float = 0.03
    reject_rotation_rad: float = float(np.deg2rad(5.0))
    reject_camera_shift_m: float = 0.05

    def __post_init__(self) -> None:
        if len(self.pixel_steps) != len(self.max_iterations) or not self.pixel_steps:
            raise ConfigError(f"TrackerConfig: pixel_steps {self.pixel_steps} and max_iterations "
                              f"{self.max_iterations} must be non-empty and of equal length")
        if any(s < 1 for s in self.pixel_steps) or any(i < 0 for i in self.max_iterations):
            raise ConfigError("TrackerConfig: pixel steps must be >= 1 and iteration counts >= 0")
        if self.mode not in ("two_pass", "sequential"):
            raise ConfigError(f"TrackerConfig: mode must be 'two_pass' or 'sequential', got {self.mode!r}")
        if not self.huber_delta_m > 0:
            raise ConfigError(f"TrackerConfig: huber_delta_m must be positive, got {self.huber_delta_m}")


@dataclass(frozen=True)
class MeshConfig:
    """Marching tetrahedra and clean-up.

    Attributes:
        min_weight: voxels with less accumulated weight count as unobserved (no surface across them).
        min_component_fraction: connected components with fewer faces than this fraction of the largest
            one are removed (sensor outliers, bits of the table). Right for one object in a box; a scene
            (`velvet fuse`) keeps every piece (0: a room's table and chairs are real, if smaller).
        max_speck_voxels: components whose bounding box spans at most this many voxels on every axis are
            removed (stray measurements: nothing that small is geometry the volume resolves); 0 = keep.
        taubin_iterations: Taubin smoothing passes (the paper stores smoothed meshes); 0 = none.
        taubin_lambda, taubin_mu: Taubin's shrink / inflate factors (lambda > 0 > mu, |mu| > lambda;
            0.5 / -0.53 are Taubin's classic values).
        target_faces: decimate to about this many faces (quadric edge collapse, :mod:`velvet.tsdf.decimate`);
            0 = no decimation. The default :data:`PLANNER_TARGET_FACES` is the planner-ready size: `velvet plan`
            meets its 400-grasps-in-20-s goal on meshes of this size, and the decimated scans keep the
            Chamfer goal (<= 1 mm, F@2mm >= 0.95; measured in scripts/eval_scan.py, docs/results/eval_scan.json).
            The full-resolution mesh is kept beside it (ScanResult.mesh_full, `velvet scan` writes it).
        close_bottom: close the unseen bottom of the object on the support plane (watertight model).
        fill_min_weight: when closing, voxels with less weight count as unobserved and are decided inside /
            outside from the voxels above them. 0 (default) keeps every measurement; on the synthetic ball
            (eval_scan) this leaves small handles near the unseen underside (genus 17) at Chamfer 0.197 mm,
            F@2mm 0.991, while 2.0 (~5 measurements at 0.7 m with inverse-square weights) gives genus 0 but
            Chamfer 0.916 mm, F@2mm 0.900 (below the 0.95 goal): the sparse rim is replaced by the extrusion.
        carve_views: when closing, the unobserved voxels are decided by space carving against this many of
            the fused depth images (spread over the sequence): seen through by a view = outside, looked at
            but never seen through = inside (see meshing.fill_unobserved). 0 = the column rule alone (the
            side of the nearest observed voxel above), which leaves a tall object whose top no view saw
            hollow inside (a shell with handles: measured genus 31 on a 0.55 m tower).
        max_hole_vertices: other boundary loops (patches no view saw) of at most this many vertices are
            closed by a fan; 120 vertices at ~1.5 mm spacing is a hole of up to ~5 cm across. 0 = none.
    """

    min_weight: float = 0.0
    min_component_fraction: float = 0.05
    max_speck_voxels: float = 2.0
    taubin_iterations: int = 10
    taubin_lambda: float = 0.5
    taubin_mu: float = -0.53
    target_faces: int = PLANNER_TARGET_FACES
    close_bottom: bool = True
    fill_min_weight: float = 0.0
    carve_views: int = 20
    max_hole_vertices: int = 120

    def __post_init__(self) -> None:
        if not (self.taubin_lambda > 0 > self.taubin_mu and -self.taubin_mu >= self.taubin_lambda):
            raise ConfigError(f"MeshConfig: Taubin needs lambda > 0 > mu and |mu| >= lambda, got "
                              f"{self.taubin_lambda}, {self.taubin_mu}")
        if self.fill_min_weight < 0:
            raise ConfigError(f"MeshConfig: fill_min_weight must be >= 0, got {self.fill_min_weight}")
        if self.taubin_iterations < 0 or self.target_faces < 0 or self.carve_views < 0:
            raise ConfigError("MeshConfig: taubin_iterations, target_faces and carve_views must be >= 0")


@dataclass(frozen=True)
class TSDFConfig:
    """The TSDF stage: volume, projective integration, tracker and mesh.

    Attributes:
        voxel_size_m: edge of a voxel (2 mm: the accuracy goals are stated at 2 mm).
        truncation_m: positive truncation Dmax (in front of the surface), metres.
        truncation_neg_m: negative truncation |Dmin| (behind the surface); voxels further behind the
            measured surface are not updated (they may be inside the object or occluded).
        max_weight: cap of the running-average weight (the SDF tracker's 64), so the model can adapt.
        weight_mode: "inverse_square" (1 / (1 + z)^2 per measurement, as in the SDF tracker's ROS node:
            near measurements count more) or "constant" (1 per measurement).
        depth_min_m, depth_max_m: measurements outside this range are ignored (sensor's working range).
        integrate_color: keep a running-average RGB per voxel (meshes get vertex colours).
        max_memory_bytes: refuse a volume whose arrays would need more than this (a wrong box or a
            unit mistake would otherwise exhaust memory).
        box_padding_m: margin added around an automatically found object box on every side but the bottom.
        support_clearance_m: the volume starts this far above the support plane, so the table itself
            leaves no surface inside (depth noise on the table stays below it); the bottom is closed on
            the plane afterwards.
        threads: numba threads for the kernels when they are built multi-threaded (VELVET_TSDF_PARALLEL=1;
            0 = all). The default build is serial: on the shared 2-core machine OpenMP's barriers made 2
            threads 2-5x slower than 1 whenever the other core was busy (measured here).
        integration_threads: Python threads fusing chunks of active blocks concurrently with the serial,
            GIL-free integration kernel (0 = chosen per frame: the CPUs this process may use that the
            1-minute load average shows idle, at least 1). Work is handed out in small chunks from a
            queue, so a core taken by another process slows its thread only, not the whole frame.
        tracker, mesh: the parts below.
    """

    voxel_size_m: float = 0.002
    truncation_m: float = 0.010
    truncation_neg_m: float = 0.006
    max_weight: float = 64.0
    weight_mode: str = "inverse_square"
    depth_min_m: float = 0.1
    depth_max_m: float = 3.0
    integrate_color: bool = True
    max_memory_bytes: int = 2 * 1024**3
    box_padding_m: float = 0.02
    support_clearance_m: float = 0.003
    threads: int = 1
    integration_threads: int = 0
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    mesh: MeshConfig = field(default_factory=MeshConfig)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.voxel_size_m) and self.voxel_size_m > 0):
            raise ConfigError(f"TSDFConfig: voxel_size_m must be a finite number > 0, got {self.voxel_size_m}")
        if not (math.isfinite(self.truncation_m) and math.isfinite(self.truncation_neg_m)):
            raise ConfigError(f"TSDFConfig: truncation must be finite, got +{self.truncation_m} / "
                              f"-{self.truncation_neg_m} m")
        if not self.max_memory_bytes > 0:
            raise ConfigError(f"TSDFConfig: max_memory_bytes must be > 0, got {self.max_memory_bytes}")
        if not (self.truncation_m >= 2 * self.voxel_size_m and self.truncation_neg_m >= self.voxel_size_m):
            raise ConfigError(
                f"TSDFConfig: truncation +{self.truncation_m} / -{self.truncation_neg_m} m must span at least "
                f"2 / 1 voxels of {self.voxel_size_m} m, or the zero crossing cannot be interpolated"
            )
        if self.weight_mode not in ("inverse_square", "constant"):
            raise ConfigError(f"TSDFConfig: weight_mode must be 'inverse_square' or 'constant', got "
                              f"{self.weight_mode!r}")
        if not 0 < self.depth_min_m < self.depth_max_m:
            raise ConfigError(f"TSDFConfig: need 0 < depth_min_m < depth_max_m, got {self.depth_min_m}, "
                              f"{self.depth_max_m}")
        if not self.max_weight > 0:
            raise ConfigError(f"TSDFConfig: max_weight must be positive, got {self.max_weight}")
        if self.integration_threads < 0:
            raise ConfigError(f"TSDFConfig: integration_threads must be >= 0 (0 = one per CPU), got "
                              f"{self.integration_threads}")
