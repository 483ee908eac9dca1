"""The SfM option objects: what to extract, which pairs to match, how to map, and the whole run's options.

Every choice is a ``Literal`` type; ``__post_init__`` raises :class:`safeset.errors.ConfigError` quoting a bad
value.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, get_args

from safeset.errors import ConfigError

Mode = Literal["auto", "incremental", "known_poses"]
"""``incremental``: SfM, then a Sim(3) to the robot frame; ``known_poses``: triangulation at the robot-frame
poses; ``auto``: known poses when the calibration is given, trusted and consistent with the images."""
MatchMethod = Literal["auto", "sequential", "exhaustive"]
"""Which image pairs are matched (see :class:`MatchingOptions`)."""
MODES: tuple[str, ...] = get_args(Mode)
MATCHERS: tuple[str, ...] = get_args(MatchMethod)


@dataclass
class FeatureOptions:
    """SIFT extraction, tuned for small, low-texture policy images."""

    upscale: int = 2
    """Integer factor the frames are upscaled by (bicubic) before extraction: small images give SIFT too
    few, too coarse keypoints. 1 = native resolution."""
    max_num_features: int = 2048
    """Keypoints kept per image at most."""
    peak_threshold: float = 0.004
    """SIFT difference-of-Gaussian peak threshold (COLMAP default 0.0067); lower finds more keypoints on
    low-contrast texture."""
    edge_threshold: float = 10.0
    """SIFT edge-response threshold; higher keeps more keypoints near edges."""
    first_octave: int = -1
    """First SIFT octave (-1 = the image is also upsampled 2x inside SIFT)."""
    min_keypoints: int = 30
    """Fail when the median image has fewer keypoints than this (textureless or blank frames)."""

    def __post_init__(self) -> None:
        if int(self.upscale) < 1:
            raise ConfigError(f"features.upscale must be an integer >= 1, got {self.upscale}")
        if self.max_num_features < 1 or self.peak_threshold <= 0 or self.edge_threshold <= 0:
            raise ConfigError("features.max_num_features, peak_threshold and edge_threshold must be positive, got "
                             f"{self.max_num_features}, {self.peak_threshold}, {self.edge_threshold}")


@dataclass
class MatchingOptions:
    """Which image pairs are matched, and how matches are verified."""

    method: MatchMethod = "auto"
    """`sequential`: neighbours in time within each demo plus pose-prior pairs across demos (demos are
    video-like); `exhaustive`: every pair; `auto`: exhaustive up to `exhaustive_max_images` images."""
    exhaustive_max_images: int = 60
    """`auto` matches exhaustively up to this many images, sequentially above."""
    overlap: int = 8
    """Sequential matching pairs each frame with the next `overlap` frames of its demo."""
    quadratic_overlap: bool = True
    """Also pair frame i with i + 2^k (k beyond `overlap`): long-baseline pairs within a demo."""
    pose_prior_neighbors: int = 6
    """Pose-prior pairs: each frame is paired with this many nearest frames of other demos (by robot pose)."""
    loop_neighbors: int = 0
    """Loop-closure pairs: each frame is also paired with this many nearest frames (by robot pose, within
    `pose_prior_max_distance_m` / `pose_prior_max_angle_deg`) of its *own* demo that are more than `overlap`
    frames away in time, for long episodes that come back to where they were (one long recording, a
    calibration sweep); 0 = off."""
    pose_prior_max_distance_m: float = 0.12
    """Pose-prior pairs: camera (or eef, when the mount is unknown) positions at most this far apart."""
    pose_prior_max_angle_deg: float = 35.0
    """Pose-prior pairs: orientations at most this far apart."""
    max_ratio: float = 0.8
    """Lowe's ratio test threshold."""
    min_num_inliers: int = 15
    """Geometric verification keeps a pair with at least this many inlier matches."""
    num_threads: int = 1
    """Threads of descriptor matching (verification always uses `sfm.num_threads`). 1 makes the matches
    reproducible: COLMAP's multi-threaded CPU matcher now and then returns different matches for a pair (seen
    for 2 of 7016 pairs in one of four runs of the default); -1 = all cores, faster."""

    def __post_init__(self) -> None:
        if self.num_threads == 0 or self.num_threads < -1:
            raise ConfigError(f"matching.num_threads must be -1 (all cores) or >= 1, got {self.num_threads}")
        if self.method not in MATCHERS:
            raise ConfigError(f"matching.method must be one of {list(MATCHERS)}, got {self.method!r}")
        if self.overlap < 1 or self.pose_prior_neighbors < 0 or self.loop_neighbors < 0:
            raise ConfigError(f"matching.overlap must be >= 1, pose_prior_neighbors and loop_neighbors >= 0, got "
                             f"{self.overlap}, {self.pose_prior_neighbors}, {self.loop_neighbors}")


@dataclass
class MapperOptions:
    """COLMAP incremental mapping and triangulation."""

    init_min_num_inliers: int = 100
    """Inlier matches the initial image pair needs (COLMAP's default). Lower lets a weak pair seed the model:
    on converging approach demos that gives a smoothly deformed model (scale drift) half the time. COLMAP
    halves it by itself when no pair qualifies."""
    abs_pose_min_num_inliers: int = 30
    """2D-3D inliers an image needs to be registered."""
    ba_global_ratio: float = 1.3
    """Global bundle adjustment after the model grows by this factor (COLMAP default 1.1; larger is faster
    on long, dense video-like sequences)."""
    multiple_models: bool = True
    """Let the mapper start a new model when it cannot extend the current one; the largest is kept."""
    min_tri_angle_deg: float = 3.0
    """Smallest triangulation angle a 3D point is created or kept with (COLMAP default 1.5). Demos approach
    head-on, so many tracks have little parallax and their depth is poorly constrained."""
    max_reproj_error_px: float = 1.0
    """Observations above this reprojection error (image pixels, before upscaling) are not merged or kept."""
    min_observations_per_image: int = 15
    """`known_poses`: an image counts as registered when it observes at least this many 3D points."""
    num_threads: int = 1
    """Threads of mapping and triangulation. 1 makes runs reproducible for a given seed (COLMAP's
    multi-threaded RANSAC and bundle adjustment are not); -1 = all cores, faster."""
    attempts: int = 2
    """Incremental mapping is repeated with the next seed (at most this many runs in all) when fewer than
    `min_inlier_fraction` of the registered cameras agree with the robot poses; the best run is kept."""
    min_inlier_fraction: float = 0.9
    """Fraction of registered cameras that must be alignment inliers for a run to be accepted."""
    reregister_outliers: bool = True
    """When fewer than `min_inlier_fraction` of the registered cameras agree with the robot poses, drop those that
    do not (with the points only they keep) and register them again against the rest before mapping anew: on a
    near-planar tabletop the mapper can start from a two-fold ambiguous pair and grow a misplaced branch (the
    fisheye variant: the early frames of 5 of 24 demos, 127 cameras ~140 mm off), where absolute pose against
    the consistent structure is well posed."""

    def __post_init__(self) -> None:
        if self.ba_global_ratio <= 1.0:
            raise ConfigError(f"mapper.ba_global_ratio must be > 1, got {self.ba_global_ratio}")
        if self.attempts < 1 or not 0.0 < self.min_inlier_fraction <= 1.0:
            raise ConfigError(f"mapper.attempts must be >= 1 and min_inlier_fraction in (0, 1], got {self.attempts}, "
                             f"{self.min_inlier_fraction}")


@dataclass
class SfmOptions:
    """One reconstruction: the mode, how ``auto`` decides, the alignment to the robot frame, the sub-options.

    The sfm stage's :class:`stages.sfm.SfmConfig` extends it with its inputs, outputs and quality gate.
    """

    mode: Mode = "auto"
    """`incremental`: SfM, then a robust Sim(3) to the robot-frame camera centres (hand-eye first when
    eef_from_cam is unknown); `known_poses`: cameras fixed at world_from_eef @ eef_from_cam, triangulation
    only; `auto`: known poses when the calibration is given and trusted, else incremental with hand-eye."""
    trust_calibration: bool = True
    """`auto` uses the demo store's eef_from_cam as exact (known-pose triangulation), warning when the images
    disagree with it. False: `auto` maps incrementally and estimates the mount by hand-eye, reporting how far
    it is from the given one."""
    auto_max_epipolar_ratio: float = 2.0
    """The calibration check warns when the robot-frame poses leave the verified matches further from their
    epipolar lines than this factor times the match noise (each pair's own geometry), measured on pairs that
    rotate >= 10 deg, matches fixed to the camera left out."""
    min_registration_rate: float = 0.9
    """`auto` maps incrementally (aligned with the given mount) when fewer images than this fraction observe
    known-pose triangulated points; the sfm stage's quality gate also fails below it (images registered or
    observing points)."""
    features: FeatureOptions = field(default_factory=FeatureOptions)
    """SIFT extraction."""
    matching: MatchingOptions = field(default_factory=MatchingOptions)
    """Pair selection and verification."""
    mapper: MapperOptions = field(default_factory=MapperOptions)
    """Incremental mapping and triangulation."""
    sim3_max_error_m: float = 0.01
    """RANSAC inlier threshold of the camera-centre Sim(3), in metres: its absolute part (see
    `sim3_max_error_depth_fraction`)."""
    sim3_max_error_depth_fraction: float = 0.02
    """The inlier threshold's scene-relative part: a camera is an inlier within max(sim3_max_error_m, this x the
    median camera-to-scene depth), as SfM places cameras to a fraction of their distance to what they see (a far
    target). 0 = the absolute threshold only."""
    refine_alignment: bool = True
    """Refine the camera-centre Sim(3) (and the hand-eye estimate) on full camera poses, orientations included."""
    handeye_pairs: int = 3000
    """Hand-eye: motion pairs drawn at most."""
    handeye_min_rotation_deg: float = 5.0
    """Hand-eye: motion pairs rotating less than this are skipped (they carry no mount information)."""
    handeye_max_cv2_rotation_diff_deg: float = 2.0
    """Hand-eye: the quality gate fails when the estimated mount's rotation is further than this from
    cv2.calibrateHandEye's (Park, Tsai) on the same inlier frames (camera orientations that contradict the robot's)."""
    time_offset_max_s: float = 0.3
    """Incremental mapping: measure the camera-robot time offset over offsets up to this far either way (s), on
    the registered frames with robot poses that far before and after them. 0 = do not measure."""
    max_time_offset_s: float = 0.02
    """Quality gate: stop when the measured offset is further from 0 than this (s) and the camera centres agree
    with the resampled robot poses at least `TIME_OFFSET_MIN_GAIN` times better than with the recorded ones."""
    num_threads: int = -1
    """Threads of feature extraction and geometric verification (-1 = all cores); the artifacts do not depend
    on it. matching.num_threads and mapper.num_threads set those of matching and mapping (1: reproducible)."""
    seed: int = 0
    """Seed of RANSAC and mapping."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"sfm.mode must be one of {list(MODES)}, got {self.mode!r}")
        if not 0.0 <= self.min_registration_rate <= 1.0:
            raise ConfigError(f"sfm.min_registration_rate must be in [0, 1], got {self.min_registration_rate}")
        if self.sim3_max_error_m <= 0:
            raise ConfigError(f"sfm.sim3_max_error_m must be positive, got {self.sim3_max_error_m}")
        if self.sim3_max_error_depth_fraction < 0:
            raise ConfigError(f"sfm.sim3_max_error_depth_fraction must be >= 0, got "
                              f"{self.sim3_max_error_depth_fraction}")
        if self.time_offset_max_s < 0 or self.max_time_offset_s < 0:
            raise ConfigError(f"sfm.time_offset_max_s and max_time_offset_s must be >= 0, got "
                              f"{self.time_offset_max_s}, {self.max_time_offset_s}")
        if self.handeye_max_cv2_rotation_diff_deg <= 0:
            raise ConfigError(f"sfm.handeye_max_cv2_rotation_diff_deg must be positive, got "
                              f"{self.handeye_max_cv2_rotation_diff_deg}")


__all__ = ["MATCHERS", "MODES", "FeatureOptions", "MapperOptions", "MatchMethod", "MatchingOptions", "Mode",
           "SfmOptions"]
