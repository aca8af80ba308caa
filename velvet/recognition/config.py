"""Configuration of the recognition stage: one frozen dataclass per component, documented defaults."""

from __future__ import annotations

from dataclasses import dataclass, field

from ..errors import ConfigError

__all__ = ["DETECTORS", "FeatureConfig", "DepthNoiseConfig", "TrainingConfig", "SegmentationConfig",
           "MatchingConfig", "HypothesisConfig", "RefinementConfig", "VerificationConfig", "GeometricConfig",
           "GEOMETRIC_MODES", "GEOMETRIC_SOURCES", "PPFConfig",
           "RecognitionConfig"]

#: Local feature detectors: SIFT (default, most distinctive) and ORB (the fast option; AKAZE is gone from OpenCV 5).
DETECTORS = ("sift", "orb")


@dataclass(frozen=True)
class FeatureConfig:
    """Keypoints and descriptors (OpenCV).

    Attributes:
        detector: ``"sift"`` or ``"orb"``.
        max_features: keypoints kept per image (strongest first); 0 = all (SIFT only).
        sift_contrast_threshold: SIFT's DoG contrast threshold (OpenCV default 0.04); lower finds more
            keypoints on the low-contrast printed textures of table-top objects.
        orb_fast_threshold: FAST threshold of ORB (OpenCV default 20).
        image_scale: detect on the image resized by this factor (keypoints are mapped back). SIFT's first
            octave doubles the image it is given, so 0.5 starts its pyramid at the camera's own resolution:
            about a quarter of the cost, losing only the finest-scale keypoints. Measured on 25 synth clutter
            frames with the five scanned objects (scripts/bench_recognition.py): the same 75/75 true
            positives and no false positive as 1.0, feature stage median 0.11 s instead of 0.36 s (load ~15).
    """

    detector: str = "sift"
    max_features: int = 1500
    sift_contrast_threshold: float = 0.03
    orb_fast_threshold: int = 12
    image_scale: float = 0.5

    def __post_init__(self) -> None:
        if not 0.1 <= self.image_scale <= 1.0:
            raise ConfigError(f"image_scale must be in [0.1, 1], got {self.image_scale}")
        if self.detector not in DETECTORS:
            raise ConfigError(f"feature detector {self.detector!r} is not one of {', '.join(DETECTORS)}")
        if self.max_features < 0:
            raise ConfigError(f"max_features must be >= 0, got {self.max_features}")


@dataclass(frozen=True)
class DepthNoiseConfig:
    """Depth noise model of a structured-light camera (Kinect v1 / Xtion class).

    sigma_z(z) = base + quad (z - ref)^2 (Nguyen, Izadi, Lovell 2012; the synthetic sensor uses the same
    law), lateral sigma = lateral_px * z / f.

    Attributes:
        axial_base_m, axial_quad_m, axial_ref_m: axial standard deviation law, metres.
        lateral_px: lateral standard deviation of a keypoint position, pixels.
    """

    axial_base_m: float = 0.0012
    axial_quad_m: float = 0.0019
    axial_ref_m: float = 0.4
    lateral_px: float = 1.0

    def axial_sigma_m(self, z_m):
        return self.axial_base_m + self.axial_quad_m * (z_m - self.axial_ref_m) ** 2


@dataclass(frozen=True)
class TrainingConfig:
    """Building a feature graph from registered views of an object.

    Attributes:
        features: keypoint detector and its options.
        noise: depth noise model (node covariances).
        object_depth_tolerance_m: a pixel belongs to the object when its measured depth is within this of
            the stored mesh rendered at the view pose (registration error + noise of a fused scan).
        merge_radius_m: features of two views closer than this (object frame) may be one node...
        merge_max_descriptor_distance: ...when their descriptors are this close (SIFT: L2 distance of
            unit-length descriptors; true matches are typically below 0.5)...
        merge_max_hamming_bits: ...or, for ORB, this many of the 256 bits differ.
        max_descriptors_per_node: descriptors kept per node (from different views: viewpoint changes).
        edge_radius_m: nodes at most this far apart (and seen together in a view) get a graph edge.
        max_nodes: keep at most this many nodes (the most often seen first).
        mesh_views: views rendered for ``--from-mesh`` training (on a sphere around the object).
        mesh_view_distance_m: camera distance of those views, metres.
        mesh_view_elevations_deg: elevations of the rings of rendered views, degrees above the base plane.
        render_faces: the mesh rendered to find the object's pixels is decimated to about this many faces
            (full-resolution views: 40000 faces keep silhouettes within a pixel of a 250k-face scan).
    """

    features: FeatureConfig = field(default_factory=FeatureConfig)
    noise: DepthNoiseConfig = field(default_factory=DepthNoiseConfig)
    object_depth_tolerance_m: float = 0.01
    merge_radius_m: float = 0.006
    merge_max_descriptor_distance: float = 0.6
    merge_max_hamming_bits: int = 64
    max_descriptors_per_node: int = 6
    edge_radius_m: float = 0.12
    max_nodes: int = 4000
    mesh_views: int = 24
    mesh_view_distance_m: float = 0.7
    mesh_view_elevations_deg: tuple[float, ...] = (15.0, 40.0, 65.0)
    render_faces: int = 40000

    def __post_init__(self) -> None:
        for name in ("object_depth_tolerance_m", "merge_radius_m", "edge_radius_m", "mesh_view_distance_m"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"TrainingConfig.{name} must be positive, got {getattr(self, name)}")
        if self.max_descriptors_per_node < 1 or self.max_nodes < 1 or self.mesh_views < 1:
            raise ConfigError("TrainingConfig: max_descriptors_per_node, max_nodes and mesh_views must be >= 1")


@dataclass(frozen=True)
class SegmentationConfig:
    """Over-segmentation into surface patches (connected components of a depth/normal edge map).

    Attributes:
        downsample: work on every n-th pixel (4: 160x120 for a 640x480 frame; patches of objects at
            table-top distances still span tens of cells).
        depth_jump_rel: neighbours whose depths differ by more than this fraction of the depth (plus
            :attr:`depth_jump_m`) are separated (depth discontinuity).
        depth_jump_m: absolute part of that threshold, metres (noise floor).
        normal_angle_deg: neighbours whose normals differ by more than this are separated (crease).
        min_patch_cells: components smaller than this many cells are not patches (edge fringes).
        max_patch_cells: larger components are cut into tiles of about this many cells, so a patch stays
            local (a table top is not one patch).
    """

    downsample: int = 4
    depth_jump_rel: float = 0.02
    depth_jump_m: float = 0.004
    normal_angle_deg: float = 30.0
    min_patch_cells: int = 6
    max_patch_cells: int = 600

    def __post_init__(self) -> None:
        if self.downsample < 1 or self.min_patch_cells < 1 or self.max_patch_cells < self.min_patch_cells:
            raise ConfigError("SegmentationConfig: downsample >= 1 and 1 <= min_patch_cells <= max_patch_cells")


@dataclass(frozen=True)
class MatchingConfig:
    """Scene features against the models' descriptors (FLANN kd-trees for SIFT, LSH for ORB).

    Attributes:
        ratio: Lowe's ratio test against the nearest descriptor of another node.
        neighbours: nearest descriptors fetched per query (several can belong to one node).
        flann_checks: leaves FLANN visits per query (speed/accuracy trade-off).
        index_seed: seed of FLANN's random trees / hash tables (same seed, same matches).
    """

    ratio: float = 0.85
    neighbours: int = 4
    flann_checks: int = 48
    index_seed: int = 0


@dataclass(frozen=True)
class HypothesisConfig:
    """Pose hypotheses from pairwise-consistent matches of a patch and its neighbours.

    Attributes:
        distance_tolerance_m: two matches are consistent when their scene and model distances agree
            within this plus 3 sigma of the points' noise.
        neighbour_rings: patches this many adjacency steps away join a patch's match group.
        min_clique: matches needed for a hypothesis (3 fix a pose; 4 make a chance clique unlikely).
        max_hypotheses: hypotheses refined and verified per frame (largest cliques first).
        inlier_distance_m: a match is an inlier of a pose when its scene point is this close to the
            transformed node.
        max_groups: match groups examined per model and frame (largest first).
        require_graph_edge: consistent pairs must also be edges of the feature graph (seen together
            in a training view, near each other on the surface).
    """

    distance_tolerance_m: float = 0.006
    neighbour_rings: int = 2
    min_clique: int = 4
    max_hypotheses: int = 24
    inlier_distance_m: float = 0.012
    max_groups: int = 30
    require_graph_edge: bool = True


@dataclass(frozen=True)
class RefinementConfig:
    """Point-to-plane ICP (open3d) of the scene's depth points to the model surface.

    Attributes:
        enabled: run ICP (off: the clique's pose as it is).
        max_correspondence_m: correspondence distance of each ICP stage, metres (one stage of 1 cm: the
            hypotheses are already within a few millimetres, and each open3d call costs ~20-40 ms on a busy core).
        iterations: ICP iterations per stage.
        model_points: surface samples of the model used as ICP target.
        surface_band_m: scene points (verification grid) within this of the model rendered at the hypothesis
            are ICP's input: only the surface the model explains, not the table or neighbours.
        min_points: fewer input points than this: no ICP.
    """

    enabled: bool = True
    max_correspondence_m: tuple[float, ...] = (0.01,)
    iterations: int = 15
    model_points: int = 3000
    surface_band_m: float = 0.02
    min_points: int = 30


@dataclass(frozen=True)
class VerificationConfig:
    """Back-projection check of a hypothesis with the rasteriser.

    Attributes:
        downsample: render and compare at every n-th pixel.
        depth_tolerance_m: model and measured depth agree within this plus 2 sigma of the noise model.
        min_visible_cells: the model must cover at least this many compared cells.
        min_inlier_fraction: agreeing cells / cells with a measurement, at least (occluders excluded).
        max_free_space_fraction: cells where the measurement lies behind the model (it would hide what
            the camera saw) / cells with a measurement, at most.
        min_visible_fraction: cells where the model is seen (agree) / cells where it projects, at least
            (a hypothesis hidden almost entirely behind other surfaces is not trusted).
        min_feature_inliers: pose-consistent feature matches needed.
        color_tolerance: chromaticity difference (r, g of r+g+b normalised) counted as agreement.
        min_score: detections scoring below this are dropped.
        nms_iou: detections whose visible silhouettes overlap more than this (intersection over union)
            compete; the lower score goes.
        model_faces: the mesh rendered for verification is decimated to about this many faces (a scanned
            mesh has ~250k; at the 160x120 verification grid 8000 faces differ from it by well under a cell).
    """

    downsample: int = 4
    depth_tolerance_m: float = 0.012
    min_visible_cells: int = 40
    min_inlier_fraction: float = 0.6
    max_free_space_fraction: float = 0.2
    min_visible_fraction: float = 0.25
    min_feature_inliers: int = 5
    color_tolerance: float = 0.06
    min_score: float = 0.3
    nms_iou: float = 0.3
    model_faces: int = 8000


#: When the geometric (FPFH) hypothesis source runs: never, for models with too few feature nodes, or for all.
GEOMETRIC_MODES = ("off", "auto", "always")


#: Shape hypothesis sources: point-pair-feature voting (default) or the older FPFH cliques.
GEOMETRIC_SOURCES = ("ppf", "fpfh")


@dataclass(frozen=True)
class PPFConfig:
    """Point-pair-feature voting (velvet/recognition/ppf.py, after Drost et al. 2010).

    Attributes:
        distance_step_m: voxel of the model and scene point sets and the distance bin of the feature, metres
            (1 cm: about 5 % of a YCB box's diameter, Drost's tau_d; the scene grid of the default segmentation has
            ~4 mm cells at 1 m, so every voxel holds a few cells).
        angle_bins: bins of each feature angle over [0, pi] (15: 12 degrees, Drost's n_angle = 30 over 2 pi); the
            rotation angle alpha has twice as many over [-pi, pi).
        bin_spread: a feature coordinate within this fraction of a bin of its border also looks up the
            neighbouring bin (noise on real normals moves features across borders; 0 = off).
        model_samples: surface samples of the mesh before thinning to the voxel.
        max_key_entries_per_point: model pairs of a feature key shared by more than this many pairs per model
            point are dropped from the table: two points of one plane or one cylinder share a few keys by the
            hundred thousand, vote for nearly every pose alike and took most of the voting time (measured on
            a rendered keg: 82 s per frame with them; see scripts/eval_recognition_ycbvideo.py for the speed now).
        reference_stride: every n-th scene point is a reference point (Drost: a fifth; 2 since the scene is cut to
            clusters off the planes and the voting kernel is compiled).
        peaks_per_reference: accumulator peaks kept per reference point (the best is not always right in clutter).
        min_votes: peaks with fewer votes are dropped.
        cluster_distance_fraction, cluster_angle_deg: poses whose object centres lie within this fraction of the
            diameter and whose rotations differ by less than this join one cluster (Drost: 1/10 and 12-30 deg).
        max_hypotheses_per_model, max_hypotheses: clusters kept per model / hypotheses per frame (each costs an ICP
            and two renders in the pipeline).
        inlier_distance_m: model points within this of a scene point at the pose are the hypothesis' correspondences.
        normal_radius_m, normal_max_nn: scene normals: a plane fit to the grid points within this radius (at most
            this many).
        max_depth_m: scene points farther than this are ignored (the Xtion's depth is too coarse beyond).
        plane_distance_m, plane_iterations: RANSAC of the large planes (1.2 cm: Xtion noise at 1-1.5 m).
        plane_min_area_m2, plane_min_width_m: a plane is a support or background surface (table, floor, tray) and
            is removed when it has at least this area (its inliers x the voxel face) and its inliers spread at
            least this across its narrower axis (5-95 % percentiles): more than any model face (the cracker box's
            front is 0.035 m^2 and 0.16 m wide), so a box's face is never taken for the table.
        max_planes: planes removed at most (table, floor, a wall).
        seed: seed of the plane RANSAC (same frame, same planes, same detections).
        cluster_eps_m, min_cluster_points: Euclidean clusters of the remaining points (DBSCAN radius); smaller
            clusters are dropped. A reference point pairs only with points of its own cluster.
        support_distance_m: a cluster is kept only when its lowest point lies within this of a removed plane
            (objects stand on a support; on the YCB-Video frames this drops monitors, chair backs and walls);
            0 = keep every cluster.
        min_boundary_support: a PPF detection's silhouette border must be a depth border (or missing depth) in
            the measurement on at least this fraction of its outer ring (:func:`.ppf.boundary_support`: a
            pose on part of a larger surface has that surface continuing past its border); the score of a PPF
            detection is multiplied by the fraction, so of two labels at one place the one whose outline
            matches wins the non-maximum suppression.
        boundary_tolerance_m: the scene "continues" the model's surface past the border within this depth.
        min_score: PPF detections scoring below this (the verification score x boundary support x normal
            agreement) are dropped; on the YCB-Video demo frames the right detections scored 0.59-0.87 and boxes
            read into a pitcher or a chair back 0.33-0.46.
        max_support_gap_m: a PPF detection must stand on one of the removed planes: its lowest point within this of
            it (:func:`.ppf.support_gap`; the table-top assumption of the issue's scenes: a box read into the middle
            of a bottle floats). 0 = off (stacked objects: one on another is not on a plane). Applies only when
            planes were removed.
        nms_overlap_of_smaller: in non-maximum suppression with PPF detections, a detection whose silhouette
            overlaps a better one's by more than this fraction of the smaller silhouette goes too (boxes read into
            parts of one bottle overlap little by IoU).
        min_normal_agreement, normal_tolerance_deg: at least this fraction of a PPF detection's agreeing cells
            must have a measured normal (segmentation grid, central differences) within this angle of the model's
            (:func:`.ppf.normal_agreement`); the score is multiplied by the fraction too.
    """

    distance_step_m: float = 0.01
    angle_bins: int = 15
    bin_spread: float = 0.0
    model_samples: int = 40000
    max_key_entries_per_point: float = 0.25
    reference_stride: int = 2
    peaks_per_reference: int = 3
    min_votes: float = 3.0
    cluster_distance_fraction: float = 0.1
    cluster_angle_deg: float = 30.0
    max_hypotheses_per_model: int = 6
    max_hypotheses: int = 30
    inlier_distance_m: float = 0.01
    normal_radius_m: float = 0.02
    normal_max_nn: int = 40
    max_depth_m: float = 2.0
    plane_distance_m: float = 0.012
    plane_iterations: int = 500
    plane_min_area_m2: float = 0.03
    plane_min_width_m: float = 0.2
    max_planes: int = 4
    seed: int = 0
    cluster_eps_m: float = 0.02
    min_cluster_points: int = 20
    support_distance_m: float = 0.03
    min_boundary_support: float = 0.6
    boundary_tolerance_m: float = 0.015
    min_score: float = 0.5
    max_support_gap_m: float = 0.025
    nms_overlap_of_smaller: float = 0.5
    min_normal_agreement: float = 0.5
    normal_tolerance_deg: float = 30.0

    def __post_init__(self) -> None:
        for name in ("distance_step_m", "model_samples", "reference_stride", "peaks_per_reference",
                     "cluster_distance_fraction", "cluster_angle_deg", "inlier_distance_m", "normal_radius_m",
                     "max_depth_m", "plane_distance_m", "plane_min_area_m2", "cluster_eps_m"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"PPFConfig.{name} must be positive, got {getattr(self, name)}")
        if self.angle_bins < 2:
            raise ConfigError(f"PPFConfig.angle_bins must be >= 2, got {self.angle_bins}")
        if not 0.0 <= self.bin_spread < 0.5:
            raise ConfigError(f"PPFConfig.bin_spread must be in [0, 0.5), got {self.bin_spread}")


@dataclass(frozen=True)
class GeometricConfig:
    """Shape-only hypotheses (velvet/recognition/ppf.py, geometric.py) for models without usable appearance.

    Attributes:
        source: ``"ppf"`` (point-pair-feature voting, :class:`PPFConfig`; default: on the YCB-Video demo frames it
            finds what the FPFH cliques miss) or ``"fpfh"`` (FPFH correspondences and distance-consistent cliques;
            the fields below down to ``explained_fraction`` configure it).
        ppf: options of the PPF source.
        mode: ``"off"``, ``"auto"`` (models with fewer than :attr:`min_feature_nodes` nodes, e.g. trained on
            renders of an untextured mesh) or ``"always"`` (every model, besides its feature hypotheses).
        min_feature_nodes: in ``"auto"`` mode, models with fewer feature nodes get geometric hypotheses.
        fpfh_radius_m: FPFH neighbourhood radius (about 10 grid cells at 1 m: enough surface to tell an edge
            from a corner from a cylinder under Xtion noise; on the YCB-Video demo frames 5 cm gave larger
            cliques than 3 cm).
        model_samples, model_voxel_m: model surface samples, thinned to this voxel (about the scene grid's
            cell spacing at ~1 m with downsample 4: 1067 px / 4 at 1 m is 3.7 mm).
        max_keypoints: keypoints per frame (a uniform random subset of the patch cells; ranking cells by how
            unusual their FPFH is picks depth-border artefacts).
        neighbours: model points matched per keypoint (nearest FPFH; shape descriptors are ambiguous).
        neighbour_rings: patches this many adjacency steps away join a patch's group.
        max_group_size, max_groups: group sizes / count per model (clique search is O(n^2)).
        distance_tolerance_m: pairwise distance agreement of two correspondences (depth noise at 1-1.5 m).
        min_pair_distance_m: pairs closer than this in the scene carry no rotation: not consistent.
        min_clique: correspondences needed for a hypothesis.
        min_thickness_m: rms spread of the clique off its best plane, at least (else a plane-on-plane fit).
        inlier_distance_m: a correspondence agrees with a pose within this.
        explained_fraction: groups mostly explained by earlier hypotheses are skipped.
        max_hypotheses_per_model, max_hypotheses: hypotheses kept per model / per frame.
        icp_correspondence_m: ICP stages for shape hypotheses (coarser than feature ones: start wider); the
            scene points within the widest of them of the model at the hypothesis are ICP's input.
        min_patch_coverage: a geometric detection must cover at least this much of the patches it lands on
            (:func:`.geometric.patch_coverage`; a right pose covers its object's patches almost entirely).
    """

    #: off by default, so the feature pipeline's measured behaviour and speed stay as they are; the PPF source
    #: is opt-in (--geometric auto|always). (The FPFH source found 1 of ~10 objects on the YCB-Video demo frames;
    #: PPF figures: docs/results/recognition_ycbvideo.md.)
    mode: str = "off"
    source: str = "ppf"
    ppf: PPFConfig = field(default_factory=PPFConfig)
    min_feature_nodes: int = 30
    fpfh_radius_m: float = 0.05
    model_samples: int = 12000
    model_voxel_m: float = 0.005
    max_keypoints: int = 2000
    neighbours: int = 8
    neighbour_rings: int = 2
    max_group_size: int = 500
    max_groups: int = 12
    distance_tolerance_m: float = 0.008
    min_pair_distance_m: float = 0.01
    min_clique: int = 5
    min_thickness_m: float = 0.002
    inlier_distance_m: float = 0.012
    explained_fraction: float = 0.7
    max_hypotheses_per_model: int = 6
    max_hypotheses: int = 30
    icp_correspondence_m: tuple[float, ...] = (0.03, 0.015, 0.008)
    min_patch_coverage: float = 0.6

    def __post_init__(self) -> None:
        if self.mode not in GEOMETRIC_MODES:
            raise ConfigError(f"geometric mode {self.mode!r} is not one of {', '.join(GEOMETRIC_MODES)}")
        if self.source not in GEOMETRIC_SOURCES:
            raise ConfigError(f"geometric source {self.source!r} is not one of {', '.join(GEOMETRIC_SOURCES)}")
        if self.min_clique < 3 or self.neighbours < 1 or self.max_keypoints < 1:
            raise ConfigError("GeometricConfig: min_clique >= 3, neighbours >= 1 and max_keypoints >= 1")


@dataclass(frozen=True)
class RecognitionConfig:
    """The whole per-frame recognition pipeline."""

    features: FeatureConfig = field(default_factory=FeatureConfig)
    noise: DepthNoiseConfig = field(default_factory=DepthNoiseConfig)
    segmentation: SegmentationConfig = field(default_factory=SegmentationConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    hypotheses: HypothesisConfig = field(default_factory=HypothesisConfig)
    refinement: RefinementConfig = field(default_factory=RefinementConfig)
    verification: VerificationConfig = field(default_factory=VerificationConfig)
    geometric: GeometricConfig = field(default_factory=GeometricConfig)
