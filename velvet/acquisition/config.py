"""Configuration of the marker-acquisition stage (detection, observation model, marker graph).

Every value is a documented parameter with its unit; defaults follow the paper's setting (printed
ArUco markers on a table, a Kinect/Xtion-class RGB-D camera at 0.4-1.2 m).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from ..errors import ConfigError

__all__ = ["AcquisitionConfig", "CORNER_REFINEMENT_METHODS", "POSE_CORNERS", "ROBUST_KERNELS"]

#: Which corners the pose model fits (``pose_corners``).
POSE_CORNERS = ("edges", "refined")
#: Names accepted for ``corner_refinement`` -> cv2.aruco constant names.
CORNER_REFINEMENT_METHODS = {
    "none": "CORNER_REFINE_NONE",
    "subpix": "CORNER_REFINE_SUBPIX",
    "contour": "CORNER_REFINE_CONTOUR",
    "apriltag": "CORNER_REFINE_APRILTAG",
}
#: Robust kernels for the marker-graph factors (gtsam.noiseModel.mEstimator names).
ROBUST_KERNELS = ("huber", "cauchy", "none")


@dataclass(frozen=True, kw_only=True)
class AcquisitionConfig:
    """Parameters of marker detection, the per-observation model and the gtsam marker graph.

    Detection:
        corner_refinement: "subpix" (default; cv2.cornerSubPix on the quad corners), "contour",
            "apriltag" or "none".
        corner_refinement_win_size: largest half window of the sub-pixel search, pixels.
        corner_refinement_relative_win_size: the half window as a fraction of the marker's module
            (bit cell) size, capped by corner_refinement_win_size (OpenCV's
            relativeCornerRefinmentWinSize, default 0.3 there). 0.5 halves the corner error left
            after the pose model's shift and scale on the synthetic Xtion renders (0.12 vs 0.28 px;
            0.4: 0.21, 0.6: 0.13, 0.7: 0.18).
        corner_refinement_min_accuracy: stop criterion of the sub-pixel search, pixels.
        min_marker_distance_rate: OpenCV's close-candidate filter, as a fraction of the marker
            perimeter. OpenCV's default 0.125 lets the quad formed by a large marker's inner white
            bits suppress the marker itself. On a 60-view synthetic marker table (375 fully visible
            markers) 0.125 found 97.1%, 0.05 and 0.03 100%, 0.01 99.2%; 0.01 also misread a marker
            of the real singlemarkersoriginal.jpg photo (124 decoded as a second 98), 0.05 does not.
        pose_corners: the corners the pose model fits: "edges" (default) locates each side of the
            black square by its blurred edge's gradient along 16 points and intersects the fitted
            lines (velvet.acquisition.edges); "refined" takes the detector's sub-pixel corners. On
            the synthetic Xtion renders (60 views, 315 markers of ~39 px) the edge corners are off
            their true position by 0.036 px RMS per coordinate about the marker's common shift, the
            refined ones by 0.195 px; with 3x correlated depth noise the map's median error fell
            from 0.50 to 0.09 mm and the views' from 1.03 to 0.33 mm (scripts/eval_markers.py,
            seeds 1-2, docs/results/eval_markers.json).
            A marker whose edges cannot be located (EDGE_MAX_CORNER_SHIFT_PX) keeps its refined
            corners and their sigma.
    Observation noise model (see velvet.acquisition.observation):
        corner_sigma_px: standard deviation of one refined corner coordinate, pixels, beyond what
            the pose model absorbs (a common shift is the pose; a common shrink of blurred corners
            is the corner-scale nuisance). Measured on the synthetic Xtion renders with the 0.5
            relative window: 0.12-0.22 px RMS; 0.2.
        edge_corner_sigma_px: the same for the edge-fitted corners (pose_corners "edges"): 0.036 px
            measured (above), 0.04. The map NEES hardly depends on it (training seeds 3 and 4, floors
            halved: 3.2-3.5 for 0.025-0.04); the held-out figures are in docs/results/eval_markers.json.
        depth_sigma_constant_m, depth_sigma_quadratic_m_per_m2, depth_sigma_reference_m: the axial
            depth noise sigma_z(z) = c + q (z - z0)^2 in metres (Kinect/Xtion class: 1.2 mm at 0.4 m,
            growing quadratically with range).
        depth_correlation_factor: variance inflation of the depth residuals, >= 1. 1 treats the
            samples (one per pixel) as independent, as the synthetic Xtion model draws them; a real
            structured-light sensor correlates neighbouring pixels (block matching over ~7-9 px
            windows), so N samples carry the information of about N / factor independent ones:
            set it to the correlation area in pixels (e.g. 9-25) to keep the covariance honest.
        use_depth: False ignores the depth image (flip chosen by reprojection error only).
        depth_grid_max: the depth image is sampled on a grid over the marker with about one sample
            per pixel of its image side, at most depth_grid_max x depth_grid_max.
        depth_sample_fraction: the grid spans this fraction of the marker's side. A printed marker
            is flat across its black square, so nearly all of it is used (the tilt precision of a
            plane fit grows with the square of its extent: 0.95 vs 0.8 is 1.4x); the margin keeps
            samples off the quad's own localisation error.
        depth_min_points: fewer valid depth samples than this -> the observation has no depth.
        depth_min_range_m, depth_max_range_m: the depth sensor's measuring range (Xtion / Kinect v1:
            0.5-3.5 m); samples whose plane depth lies within depth_inlier_sigmas sigma_z of a limit
            are not used (the sensor's cut-off there keeps only the noise pointing inwards).
        depth_inlier_sigmas: depth samples farther than this many sigma_z from the fitted plane are
            dropped (holes, edges, occluders).
        flip_max_normal_angle_deg: the depth-refined pose's normal must agree with the fitted depth
            plane within this angle, else the observation is rejected as inconsistent with depth
            (occluded marker, bad depth).
        depth_max_offset_m: ... and lie within this distance of the depth plane along the rays.
        depth_plane_chi2: both checks apply only where the pose's plane is significantly off the
            fitted one under its information (3-dof chi-square; 16.27 = 99.9 %), so a plane that
            the depth determines poorly (a thin strip of valid pixels) does not reject a pose.
        max_corner_rms_px: ... and reproject its corners within this RMS, pixels.
        fit_corner_scale: with depth, fit the apparent size of the corner quad as a nuisance
            parameter (blurred corners sit 0.2-0.4 px inside the black square; range then comes
            from depth alone).
        max_corner_scale_error: the fitted size error beyond which the observation is rejected
            (a wrong marker_length_m in markers.json), relative (0.05 = 5 %).
        covariance_floor_rotation_rad, covariance_floor_translation_m: standard deviations added
            to every observation covariance for what the model leaves out (paper not flat,
            printing scale, calibration); keep them small against the goals (0.2 deg, 0.5 mm).
    Depth self-calibration and noise estimation, per recording (velvet.acquisition.calibration):
        calibrate_depth: estimate the depth scale and offset of the recording from the markers'
            known sizes (range from the edge-fitted corners alone, velvet.acquisition.edges, against
            the depth plane's range at the marker centre; robust regression) and correct the depth
            before the observations that build the map (and for fusion: Registration.depth_correction).
            False is the estimator as it was before (depth taken as exact in scale).
        estimate_depth_noise: estimate, from the depth residuals over the markers, how much the
            per-pixel depth noise exceeds sigma_z(z) (sigma scale) and how strongly neighbouring
            pixels are correlated (variance of block sums over the sum of variances), and use them
            (sigma_z scaled, depth_correlation_factor replaced) for the final observations. False
            keeps the configured sigma_z and depth_correlation_factor.
        depth_scale_min, depth_scale_max: an estimated depth scale outside this range is refused
            (no structured-light or ToF sensor is 10 % off: the marker lengths are wrong).
        depth_scale_warn: |scale - 1| beyond this is warned about, with the figure (real Xtion /
            Kinect depth is off by 0.5-2 %).
        depth_offset_max_m, depth_offset_warn_m: the same for the offset, metres.
        depth_calibration_min_observations: fewer usable observations than this: no calibration.
        posterior_variance_scaling: scale the marker and view covariances by the graph's residual
            variance factor (chi-square per degree of freedom) when it exceeds 1, so that an
            over-confident observation model does not give over-confident map covariances.
    Marker graph:
        reference_id: the marker whose frame is the world frame; None = the marker of the largest
            connected component with the most rotation information (the sum over its observations
            of their inverse rotation variances; lowest id on ties): every pose is expressed in its
            frame and only its own observations fix its orientation, so that should be the best.
        min_views_per_marker: markers seen in fewer views are left out of the map and reported
            (a single view cannot be checked against anything).
        robust_kernel, robust_threshold: M-estimator on the whitened 6-D factor error.
        outlier_chi2: chi-square (6 dof) above which an observation is inconsistent; 22.46 is the
            99.9 % quantile.
        outlier_min_translation_m, outlier_min_rotation_deg: ... and it is dropped only if it is
            also off by at least this much (so an over-confident covariance alone drops nothing).
        max_outlier_rounds: solve / drop / re-solve rounds.
        moved_marker_min_observations: a marker with at least this many dropped observations that
            agree among themselves is reported as moved.
        reference_prior_sigma: prior standard deviation (rad and m) holding the reference marker at
            the identity.
        lm_max_iterations, lm_relative_error_tol: Levenberg-Marquardt stopping rules.
    """

    corner_refinement: str = "subpix"
    corner_refinement_win_size: int = 5
    corner_refinement_relative_win_size: float = 0.5
    corner_refinement_min_accuracy: float = 0.01
    min_marker_distance_rate: float = 0.05
    pose_corners: str = "edges"
    corner_sigma_px: float = 0.2
    edge_corner_sigma_px: float = 0.04
    depth_sigma_constant_m: float = 0.0012
    depth_sigma_quadratic_m_per_m2: float = 0.0019
    depth_sigma_reference_m: float = 0.4
    depth_correlation_factor: float = 1.0
    use_depth: bool = True
    depth_grid_max: int = 40
    depth_sample_fraction: float = 0.95
    depth_min_points: int = 12
    depth_min_range_m: float = 0.5
    depth_max_range_m: float = 3.5
    depth_inlier_sigmas: float = 3.0
    flip_max_normal_angle_deg: float = 20.0
    depth_max_offset_m: float = 0.02
    depth_plane_chi2: float = 16.27
    max_corner_rms_px: float = 1.5
    fit_corner_scale: bool = True
    max_corner_scale_error: float = 0.05
    covariance_floor_rotation_rad: float = 5e-4
    covariance_floor_translation_m: float = 1e-4
    calibrate_depth: bool = True
    estimate_depth_noise: bool = True
    depth_scale_min: float = 0.9
    depth_scale_max: float = 1.1
    depth_scale_warn: float = 0.025
    depth_offset_max_m: float = 0.05
    depth_offset_warn_m: float = 0.01
    depth_calibration_min_observations: int = 8
    posterior_variance_scaling: bool = True
    reference_id: int | None = None
    min_views_per_marker: int = 2
    robust_kernel: str = "huber"
    robust_threshold: float = 3.0
    outlier_chi2: float = 22.46
    outlier_min_translation_m: float = 0.005
    outlier_min_rotation_deg: float = 5.0
    max_outlier_rounds: int = 3
    moved_marker_min_observations: int = 2
    reference_prior_sigma: float = 1e-6
    lm_max_iterations: int = 100
    lm_relative_error_tol: float = 1e-10

    def __post_init__(self) -> None:
        if self.corner_refinement not in CORNER_REFINEMENT_METHODS:
            raise ConfigError(f"corner_refinement {self.corner_refinement!r}: use one of "
                              f"{', '.join(CORNER_REFINEMENT_METHODS)}")
        if self.robust_kernel not in ROBUST_KERNELS:
            raise ConfigError(f"robust_kernel {self.robust_kernel!r}: use one of {', '.join(ROBUST_KERNELS)}")
        if self.pose_corners not in POSE_CORNERS:
            raise ConfigError(f"pose_corners {self.pose_corners!r}: use one of {', '.join(POSE_CORNERS)}")
        positive = ("corner_sigma_px", "edge_corner_sigma_px", "corner_refinement_relative_win_size", "depth_sigma_constant_m", "depth_sample_fraction", "robust_threshold",
                    "outlier_chi2", "reference_prior_sigma", "depth_inlier_sigmas", "flip_max_normal_angle_deg",
                    "depth_max_offset_m")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be positive, got {getattr(self, name)}")
        if self.depth_correlation_factor < 1:
            raise ConfigError(f"depth_correlation_factor must be >= 1, got {self.depth_correlation_factor}")
        if not 0 < self.depth_sample_fraction <= 1:
            raise ConfigError(f"depth_sample_fraction must be in (0, 1], got {self.depth_sample_fraction}")
        if self.depth_grid_max < 4 or self.depth_min_points < 3:
            raise ConfigError("depth_grid_max must be >= 4 and depth_min_points >= 3 (a plane needs 3 points)")
        if self.min_views_per_marker < 1 or self.max_outlier_rounds < 0 or self.lm_max_iterations < 1:
            raise ConfigError("min_views_per_marker and lm_max_iterations must be >= 1, max_outlier_rounds >= 0")
        if not 0 < self.depth_scale_min < 1 < self.depth_scale_max:
            raise ConfigError(f"depth_scale_min/max must bracket 1, got {self.depth_scale_min}, {self.depth_scale_max}")
        if self.depth_scale_warn < 0 or self.depth_offset_warn_m < 0 or self.depth_offset_max_m <= 0:
            raise ConfigError("depth_scale_warn and depth_offset_warn_m must be >= 0, depth_offset_max_m > 0")
        if self.depth_calibration_min_observations < 3:
            raise ConfigError("depth_calibration_min_observations must be >= 3 (two parameters and a residual)")
        if self.covariance_floor_rotation_rad < 0 or self.covariance_floor_translation_m < 0:
            raise ConfigError("covariance floors must be >= 0")

    def depth_sigma_m(self, z_m):
        """Axial depth noise sigma_z(z) in metres for depth(s) z in metres (scalar or array)."""
        offset = z_m - self.depth_sigma_reference_m
        return self.depth_sigma_constant_m + self.depth_sigma_quadratic_m_per_m2 * offset**2

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict, *, source: str = "config") -> "AcquisitionConfig":
        """The config from a JSON object of its fields (as written by :meth:`to_dict`); unknown keys
        and wrong types are refused naming the source and the key."""
        if not isinstance(data, dict):
            raise ConfigError(f"{source}: an acquisition config must be a JSON object of AcquisitionConfig fields")
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ConfigError(f"{source}: unknown acquisition config key(s) {unknown}; known: {sorted(known)}")
        values = {}
        for key, value in data.items():
            default = getattr(cls(), key)
            if isinstance(default, bool) and not isinstance(value, bool):
                raise ConfigError(f"{source}: {key} must be true or false, got {value!r}")
            if isinstance(default, (int, float)) and not isinstance(default, bool) and value is not None:
                if isinstance(value, bool) or not isinstance(value, (int, float)):
                    raise ConfigError(f"{source}: {key} must be a number, got {value!r}")
                if isinstance(default, int) and not isinstance(default, bool) and key != "reference_id":
                    if float(value) != int(value):
                        raise ConfigError(f"{source}: {key} must be an integer, got {value!r}")
                    value = int(value)
                elif isinstance(default, float):
                    value = float(value)
            if isinstance(default, str) and not isinstance(value, str):
                raise ConfigError(f"{source}: {key} must be a string, got {value!r}")
            values[key] = value
        return cls(**values)

    @classmethod
    def load(cls, path) -> "AcquisitionConfig":
        """Read a JSON config file (e.g. the resolved config a previous run saved)."""
        from ..fileio import read_json_file

        data = read_json_file(path, missing="acquisition config not found")
        if isinstance(data, dict) and isinstance(data.get("acquisition"), dict):
            data = data["acquisition"]  # a resolved-config file of a command holds it under this key
        return cls.from_dict(data, source=str(path))
