"""Structure from motion for eye-in-hand demos with pycolmap, and its alignment to the robot frame.

Two ways to a reconstruction in the robot frame:

- ``incremental``: SIFT features, matching, COLMAP's incremental mapper (poses and points up to a
  similarity), then a robust Sim(3) ``robot_from_sfm`` from the SfM camera centres to the robot-frame
  camera centres ``world_from_eef @ eef_from_cam``. When ``eef_from_cam`` is unknown it is estimated
  first (hand-eye AX = XB with the SfM scale, :mod:`pipeline.sim3`), then refined jointly with the
  alignment. When fewer than ``mapper.min_inlier_fraction`` of the cameras agree with the robot poses, those
  that do not are dropped and registered again against the rest (:func:`reregister_images`) before mapping
  with the next seed.
- ``known_poses``: cameras fixed at ``world_from_eef @ eef_from_cam``; pycolmap only triangulates.
  Needs a trusted calibration; much faster and exact in pose when the calibration is right.

``auto`` runs ``known_poses`` when the calibration is given and trusted (``trust_calibration``), and
``incremental`` with the mount estimated by hand-eye when it is unknown or not trusted. A given mount is
never replaced: it is checked against the images (the robot-frame poses should explain the verified
matches about as well as each pair's own geometry, :func:`epipolar_check`, leaving out matches on things
fixed to the camera such as the gripper's fingers) and a disagreement is a warning in the log and in
``mode_reason``; when too few images observe known-pose triangulated points, ``auto`` maps incrementally
and aligns that model with the given mount. The result says which ran and why.

Small policy images (84-128 px) give SIFT few keypoints: frames are upscaled by an integer factor before
extraction (``FeatureOptions.upscale``) and the model is rescaled back, so every pixel quantity the
result reports (intrinsics, keypoints, reprojection errors) is in the demo images' own pixels.

Determinism: rerunning on the same demos and parameters writes byte-identical artifacts (``model/``,
``points.ply``, ``alignment.json``) on the same machine, and they do not depend on ``sfm.num_threads``:

- Feature extraction runs on ``sfm.num_threads`` threads, but parallel extractors hand images to COLMAP's
  database writer as they finish, so the image ids (and with them pair ids and orientations, the order
  images are triangulated in, point ids) followed thread timing. Features go to a scratch database and
  are copied in frame order (:func:`renumber_images`); extraction itself is per image and exact.
- Descriptor matching runs on ``matching.num_threads`` = 1: COLMAP's multi-threaded CPU matcher now and then
  returns different matches for a pair (2 of 7016 pairs, both with one image, in one of four runs of the
  default). Geometric verification runs apart on ``sfm.num_threads``: each pair's RANSAC is reseeded with
  ``seed``, so it gives the same two-view geometries on any thread count.
- Mapping and triangulation run on ``mapper.num_threads`` = 1 with every RANSAC seeded (the options' seeds
  and ``pycolmap.set_random_seed``): COLMAP's multi-threaded RANSAC and Ceres bundle adjustment are not
  reproducible.
- Pair lists are sorted, the alignment's RANSAC and hand-eye draws are seeded NumPy generators, and the
  PLY lists points in id order, as COLMAP's binary model does.

Other CPUs may differ in the last bits (SIFT, faiss and Ceres use the vector instructions they find).

Convention: image names are ``<episode>/<frame:05d>.png``; poses ``a_from_b`` 4x4, OpenCV camera axes;
COLMAP's ``cam_from_world`` is ``cam_from_sfm`` before the alignment and ``cam_from_world`` (robot
base) after it.

Modules, by concern: :mod:`~pipeline.sfm.options` (the option objects and their ``Literal`` choices),
:mod:`~pipeline.sfm.frames`, :mod:`~pipeline.sfm.features` (images, SIFT, canonical ids),
:mod:`~pipeline.sfm.pairs` (pair selection, matching, verification), :mod:`~pipeline.sfm.epipolar` (the
calibration check), :mod:`~pipeline.sfm.mapping` (incremental mapping, known-pose triangulation, model edits),
:mod:`~pipeline.sfm.align` (the Sim(3) to the robot frame, hand-eye), :mod:`~pipeline.sfm.reconstruct` (the
flow). The stage's artifact is :class:`pipeline.alignment.Alignment`.
"""

from pipeline.sfm.align import RobotAlignment, align_to_robot
from pipeline.sfm.epipolar import EpipolarCheck, epipolar_check
from pipeline.sfm.errors import SfmError
from pipeline.sfm.features import extract_features, renumber_images, write_images
from pipeline.sfm.frames import Frames, collect_frames, drop_stationary
from pipeline.sfm.mapping import (
    camera_pose_errors,
    incremental_reconstruction,
    known_pose_reconstruction,
    reregister_images,
    rescale_to_native,
    sfm_from_cam_poses,
    transform_reconstruction,
    write_points_ply,
)
from pipeline.sfm.options import (
    MATCHERS,
    MODES,
    FeatureOptions,
    MapperOptions,
    MatchingOptions,
    MatchMethod,
    Mode,
    SfmOptions,
)
from pipeline.sfm.pairs import MatchStats, match, pose_prior_pairs, sequential_pairs
from pipeline.sfm.reconstruct import KnownPoseAttempt, SfmResult, reconstruct

__all__ = [
    "MATCHERS",
    "MODES",
    "EpipolarCheck",
    "FeatureOptions",
    "Frames",
    "KnownPoseAttempt",
    "MapperOptions",
    "MatchMethod",
    "MatchStats",
    "MatchingOptions",
    "Mode",
    "RobotAlignment",
    "SfmError",
    "SfmOptions",
    "SfmResult",
    "align_to_robot",
    "camera_pose_errors",
    "collect_frames",
    "drop_stationary",
    "epipolar_check",
    "extract_features",
    "incremental_reconstruction",
    "known_pose_reconstruction",
    "reregister_images",
    "match",
    "pose_prior_pairs",
    "reconstruct",
    "renumber_images",
    "rescale_to_native",
    "sequential_pairs",
    "sfm_from_cam_poses",
    "transform_reconstruction",
    "write_images",
    "write_points_ply",
]
