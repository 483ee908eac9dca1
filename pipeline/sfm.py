"""Structure from motion for eye-in-hand demos with pycolmap, and its alignment to the robot frame.

Two ways to a reconstruction in the robot frame:

- ``incremental``: SIFT features, matching, COLMAP's incremental mapper (poses and points up to a
  similarity), then a robust Sim(3) ``robot_from_sfm`` from the SfM camera centres to the robot-frame
  camera centres ``world_from_eef @ eef_from_cam``. When ``eef_from_cam`` is unknown it is estimated
  first (hand-eye AX = XB with the SfM scale, :mod:`pipeline.sim3`), then refined jointly with the
  alignment.
- ``known_poses``: cameras fixed at ``world_from_eef @ eef_from_cam``; pycolmap only triangulates.
  Needs a trusted calibration; much faster and exact in pose when the calibration is right.

``auto`` runs ``known_poses`` when the calibration is given, trusted, and consistent with the images (the
robot-frame poses explain the verified matches about as well as each pair's own geometry, see
:func:`epipolar_check`, and most images observe triangulated points); otherwise ``incremental`` with the
mount estimated by hand-eye. The result says which ran and why.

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
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from pipeline.sim3 import (
    HandEyeResult,
    Sim3,
    estimate_sim3_robust,
    hand_eye_scaled,
    refine_hand_eye,
    rotation_angle_deg,
)
from safeset.conventions import invert_pose

log = logging.getLogger("safeset.sfm")

MODES = ("auto", "incremental", "known_poses")
MATCHERS = ("auto", "sequential", "exhaustive")


class SfmError(ValueError):
    """SfM could not produce a usable reconstruction; the message says what to try."""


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
            raise ValueError(f"features.upscale must be an integer >= 1, got {self.upscale}")
        if self.max_num_features < 1 or self.peak_threshold <= 0 or self.edge_threshold <= 0:
            raise ValueError("features.max_num_features, peak_threshold and edge_threshold must be positive, got "
                             f"{self.max_num_features}, {self.peak_threshold}, {self.edge_threshold}")


@dataclass
class MatchingOptions:
    """Which image pairs are matched, and how matches are verified."""

    method: Literal["auto", "sequential", "exhaustive"] = "auto"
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
            raise ValueError(f"matching.num_threads must be -1 (all cores) or >= 1, got {self.num_threads}")
        if self.method not in MATCHERS:
            raise ValueError(f"matching.method must be one of {list(MATCHERS)}, got {self.method!r}")
        if self.overlap < 1 or self.pose_prior_neighbors < 0:
            raise ValueError(f"matching.overlap must be >= 1 and pose_prior_neighbors >= 0, got {self.overlap}, "
                             f"{self.pose_prior_neighbors}")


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

    def __post_init__(self) -> None:
        if self.ba_global_ratio <= 1.0:
            raise ValueError(f"mapper.ba_global_ratio must be > 1, got {self.ba_global_ratio}")
        if self.attempts < 1 or not 0.0 < self.min_inlier_fraction <= 1.0:
            raise ValueError(f"mapper.attempts must be >= 1 and min_inlier_fraction in (0, 1], got {self.attempts}, "
                             f"{self.min_inlier_fraction}")


@dataclass
class Frames:
    """The frames SfM sees, with their robot poses."""

    names: list[str]  # "<episode>/<frame:05d>.png"
    images: np.ndarray  # [N, H, W, 3] uint8
    world_from_eef: np.ndarray  # [N, 4, 4]
    episode: np.ndarray  # [N] int, index of the episode
    frame: np.ndarray  # [N] int, frame index within the episode

    def __len__(self) -> int:
        return len(self.names)

    def subset(self, idx: np.ndarray) -> Frames:
        """The frames at indices ``idx`` [K] (order kept)."""
        idx = np.asarray(idx, int)
        return Frames([self.names[i] for i in idx], self.images[idx], self.world_from_eef[idx], self.episode[idx],
                      self.frame[idx])


def drop_stationary(frames: Frames, min_translation_m: float, min_rotation_deg: float) -> tuple[Frames, int]:
    """Skip frames whose eef pose is within both thresholds of a frame already kept.

    A robot holding still, or demos that all end at the same grasp, give many views from one pose: they add
    no parallax, cost matching and mapping time, and sets of identical views make COLMAP's global bundle
    adjustment singular (points seen only from one pose have no depth). Frames are visited in order, so the
    first frame of every pause is kept.

    Returns:
        The kept frames and how many were skipped.
    """
    if min_translation_m <= 0 and min_rotation_deg <= 0:
        return frames, 0
    pos = frames.world_from_eef[:, :3, 3]
    rot = frames.world_from_eef[:, :3, :3]
    cos_min = np.cos(np.deg2rad(min_rotation_deg))
    keep: list[int] = []
    for i in range(len(frames)):
        if keep:
            k = np.asarray(keep)
            near = np.linalg.norm(pos[k] - pos[i], axis=1) <= min_translation_m
            # cos(angle) of R_k^T R_i from the trace, no log needed for a threshold.
            cos_ang = (np.einsum("kab,ab->k", rot[k], rot[i]) - 1.0) / 2.0
            if np.any(near & (cos_ang >= cos_min)):
                continue
        keep.append(i)
    return frames.subset(np.asarray(keep)), len(frames) - len(keep)


def collect_frames(episodes: list[Any], stride: int = 1) -> Frames:
    """Every ``stride``-th frame of ``episodes`` (:class:`pipeline.demo_store.Episode`), in time order."""
    if stride < 1:
        raise ValueError(f"frame stride must be >= 1, got {stride}")
    names, imgs, poses, ep_idx, fr_idx = [], [], [], [], []
    for e_i, ep in enumerate(episodes):
        idx = np.arange(0, ep.length, stride)
        imgs.append(np.asarray(ep.images[idx]))
        poses.append(np.asarray(ep.world_from_eef)[idx])
        names += [f"{ep.name}/{t:05d}.png" for t in idx]
        ep_idx.append(np.full(len(idx), e_i))
        fr_idx.append(idx)
    return Frames(names, np.concatenate(imgs), np.concatenate(poses), np.concatenate(ep_idx),
                  np.concatenate(fr_idx))


# --------------------------------------------------------------------------------------------------
# Images, features, matching


def write_images(image_dir: Path, frames: Frames, upscale: int = 1, mask: np.ndarray | None = None,
                 mask_dir: Path | None = None) -> Path | None:
    """Write the frames as PNG for pycolmap, optionally upscaled, plus their masks.

    Args:
        image_dir: folder the images go to (``frames.names`` are relative to it).
        frames: the frames.
        upscale: integer upscale factor (bicubic for images, nearest for masks).
        mask: True = static (no features): ``[H, W]`` for one mask shared by every frame, or ``[N, H, W]``
            for per-image masks.
        mask_dir: where masks go (required with a mask). pycolmap reads a shared mask as the camera mask
            and per-image masks as ``<mask_dir>/<name>.png``.

    Returns:
        The camera mask file (shared mask), the mask folder (per-image masks), or None.
    """
    from PIL import Image

    from pipeline.masks import colmap_mask_image

    H, W = frames.images.shape[1:3]
    for name, img in zip(frames.names, frames.images, strict=True):
        path = image_dir / name
        path.parent.mkdir(parents=True, exist_ok=True)
        im = Image.fromarray(img)
        if upscale > 1:
            im = im.resize((W * upscale, H * upscale), Image.Resampling.BICUBIC)
        im.save(path, format="PNG", compress_level=1)
    if mask is None:
        return None
    if mask_dir is None:
        raise ValueError("write_images: a mask needs mask_dir")
    mask = np.asarray(mask, bool)
    mask_dir.mkdir(parents=True, exist_ok=True)
    if mask.ndim == 2:
        if mask.shape != (H, W):
            raise ValueError(f"mask shape {mask.shape} does not match the images' {(H, W)}")
        path = mask_dir / "camera_mask.png"
        Image.fromarray(colmap_mask_image(mask, upscale)).save(path, format="PNG")
        return path
    if mask.shape != (len(frames), H, W):
        raise ValueError(f"per-image masks must be [N, H, W] = {(len(frames), H, W)}, got {mask.shape}")
    for name, m in zip(frames.names, mask, strict=True):
        path = mask_dir / f"{name}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(colmap_mask_image(m, upscale)).save(path, format="PNG")
    return mask_dir


def renumber_images(src: Path, dst: Path, names: list[str]) -> None:
    """Copy cameras, rigs, images, frames, keypoints and descriptors from database ``src`` into a new ``dst``,
    with image and frame ids 1, 2, ... in ``names`` order (names ``src`` lacks are skipped).

    Everything after extraction (pair ids, pair orientation, the order images are triangulated in, point
    ids) follows the image ids, so canonical ids make the reconstruction independent of extraction threads.
    """
    import pycolmap

    dst = Path(dst)
    dst.unlink(missing_ok=True)
    a, b = pycolmap.Database.open(src), pycolmap.Database.open(dst)
    try:
        by_name = {im.name: im for im in a.read_all_images()}
        rig_of = {d.id: f.rig_id for f in a.read_all_frames() for d in f.image_ids}
        with pycolmap.DatabaseTransaction(b):
            for cam in sorted(a.read_all_cameras(), key=lambda c: c.camera_id):
                b.write_camera(cam, use_camera_id=True)
            for rig in sorted(a.read_all_rigs(), key=lambda r: r.rig_id):
                b.write_rig(rig, use_rig_id=True)
            for new_id, name in enumerate((n for n in names if n in by_name), start=1):
                old = by_name[name]
                im = pycolmap.Image(name=name, camera_id=old.camera_id, image_id=new_id)
                b.write_image(im, use_image_id=True)
                frame = pycolmap.Frame()
                frame.frame_id, frame.rig_id = new_id, rig_of[old.image_id]
                frame.add_data_id(im.data_id)
                b.write_frame(frame, use_frame_id=True)
                b.write_keypoints(new_id, a.read_keypoints(old.image_id))
                b.write_descriptors(new_id, a.read_descriptors(old.image_id))
    finally:
        a.close()
        b.close()


def extract_features(database: Path, image_dir: Path, frames: Frames, K: np.ndarray, opts: FeatureOptions,
                     mask_path: Path | None = None, num_threads: int = -1) -> np.ndarray:
    """SIFT features of every frame into ``database``, with one fixed PINHOLE camera from ``K``.

    Args:
        K: [3, 3] intrinsics at native resolution (scaled here by ``opts.upscale``).
        mask_path: a camera mask file or a per-image mask folder from :func:`write_images`.

    Returns:
        Keypoints per image [N], in ``frames`` order.

    Raises:
        SfmError: the median image has fewer than ``opts.min_keypoints`` keypoints.
    """
    import pycolmap

    K = np.asarray(K, np.float64)
    if abs(K[0, 1]) > 1e-9:
        raise SfmError(f"intrinsics with skew are not supported (K[0, 1] = {K[0, 1]})")
    s = opts.upscale
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    # Pixel-corner convention (COLMAP's and the demo store's): upscaling scales f and c alike.
    reader.camera_params = ",".join(f"{v:.12g}" for v in (K[0, 0] * s, K[1, 1] * s, K[0, 2] * s, K[1, 2] * s))
    if mask_path is not None:
        if Path(mask_path).is_dir():
            reader.mask_path = str(mask_path)
        else:
            reader.camera_mask_path = str(mask_path)
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = num_threads
    ext.use_gpu = False
    ext.sift.max_num_features = opts.max_num_features
    ext.sift.peak_threshold = opts.peak_threshold
    ext.sift.edge_threshold = opts.edge_threshold
    ext.sift.first_octave = opts.first_octave
    # Parallel extractors hand images to the database writer as they finish, so the ids it assigns follow
    # thread timing. Extract into a scratch database and copy into ``database`` in ``frames`` order.
    scratch = Path(database).with_name(Path(database).stem + "_extraction.db")
    scratch.unlink(missing_ok=True)
    pycolmap.extract_features(scratch, image_dir, image_names=frames.names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu)
    renumber_images(scratch, database, frames.names)
    scratch.unlink()
    db = pycolmap.Database.open(database)
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        counts = np.array([db.num_keypoints_for_image(ids[n]) if n in ids else 0 for n in frames.names])
    finally:
        db.close()
    med = float(np.median(counts))
    if med < opts.min_keypoints:
        raise SfmError(
            f"too few features: the median image has {med:.0f} SIFT keypoints (< features.min_keypoints = "
            f"{opts.min_keypoints}; {int((counts == 0).sum())} of {len(counts)} images have none). The frames look "
            "textureless or blank: check the images, raise features.upscale, lower features.peak_threshold, "
            "or use mode=known_poses with a trusted calibration")
    return counts


def sequential_pairs(frames: Frames, overlap: int, quadratic: bool = True) -> set[tuple[int, int]]:
    """Pairs (i, j), i < j, of frames close in time within the same demo."""
    pairs: set[tuple[int, int]] = set()
    for e in np.unique(frames.episode):
        idx = np.flatnonzero(frames.episode == e)  # time-ordered
        n = len(idx)
        steps = list(range(1, overlap + 1))
        if quadratic:
            k = 1
            while 2**k < n:
                if 2**k > overlap:
                    steps.append(2**k)
                k += 1
        for a in range(n):
            for d in steps:
                if a + d < n:
                    pairs.add((int(idx[a]), int(idx[a + d])))
    return pairs


def pose_prior_pairs(world_from_cam: np.ndarray, episode: np.ndarray, neighbors: int, max_distance_m: float,
                     max_angle_deg: float, chunk: int = 1024) -> set[tuple[int, int]]:
    """Pairs (i, j), i < j, across demos whose robot-frame poses are close (position and orientation).

    Args:
        world_from_cam: [N, 4, 4] camera poses (or eef poses when the mount is unknown: the camera is
            rigidly attached, so close eef poses mean close cameras).
        episode: [N] episode index; pairs within one demo come from :func:`sequential_pairs`.
    """
    if neighbors <= 0:
        return set()
    pos = world_from_cam[:, :3, 3]
    view = world_from_cam[:, :3, 2]  # optical axis
    cos_max = np.cos(np.deg2rad(max_angle_deg))
    pairs: set[tuple[int, int]] = set()
    for s in range(0, len(pos), chunk):
        d = np.linalg.norm(pos[s:s + chunk, None] - pos[None], axis=-1) / max_distance_m
        c = view[s:s + chunk] @ view.T
        ok = (d <= 1.0) & (c >= cos_max) & (episode[s:s + chunk, None] != episode[None])
        score = np.where(ok, d + (1 - c) / (1 - cos_max), np.inf)
        k = min(neighbors, score.shape[1])
        nearest = np.argpartition(score, k - 1, axis=1)[:, :k]
        for r, cols in enumerate(nearest):
            i = s + r
            for j in cols:
                if np.isfinite(score[r, j]):
                    pairs.add((min(i, int(j)), max(i, int(j))))
    return pairs


@dataclass
class MatchStats:
    method: str  # "sequential" or "exhaustive"
    pairs: int  # image pairs matched
    sequential_pairs: int  # of which within-demo neighbours in time (sequential only)
    pose_prior_pairs: int  # of which across demos by robot pose (sequential only)
    verified_pairs: int  # pairs that passed geometric verification


def match(database: Path, frames: Frames, opts: MatchingOptions, world_from_cam: np.ndarray, work_dir: Path,
          num_threads: int = -1, seed: int = 0) -> MatchStats:
    """Match and verify image pairs: sequential + pose-prior pairs, or exhaustive (see ``opts.method``).

    Args:
        world_from_cam: [N, 4, 4] robot-frame camera (or eef) poses for the pose-prior pairs.
        work_dir: where the pair list is written.
        num_threads: threads of geometric verification (matching uses ``opts.num_threads``).
        seed: RANSAC seed of every pair's verification.
    """
    import pycolmap

    method = opts.method
    if method == "auto":
        method = "exhaustive" if len(frames) <= opts.exhaustive_max_images else "sequential"
    mopts = pycolmap.FeatureMatchingOptions()
    mopts.num_threads = opts.num_threads
    mopts.use_gpu = False
    mopts.sift.max_ratio = opts.max_ratio
    # Matching and verification run apart so that each gets its own threads: see the module docstring.
    mopts.skip_geometric_verification = True
    vopts = pycolmap.TwoViewGeometryOptions()
    vopts.min_num_inliers = opts.min_num_inliers
    vopts.ransac.random_seed = seed
    n_seq = n_prior = 0
    if method == "exhaustive":
        pycolmap.match_exhaustive(database, matching_options=mopts, verification_options=vopts,
                                  device=pycolmap.Device.cpu)
        n_pairs = len(frames) * (len(frames) - 1) // 2
    else:
        seq = sequential_pairs(frames, opts.overlap, opts.quadratic_overlap)
        prior = pose_prior_pairs(world_from_cam, frames.episode, opts.pose_prior_neighbors,
                                 opts.pose_prior_max_distance_m, opts.pose_prior_max_angle_deg) - seq
        n_seq, n_prior = len(seq), len(prior)
        pair_file = work_dir / "pairs.txt"
        pair_file.write_text("".join(f"{frames.names[i]} {frames.names[j]}\n" for i, j in sorted(seq | prior)))
        popts = pycolmap.ImportedPairingOptions()
        popts.match_list_path = str(pair_file)
        pycolmap.match_image_pairs(database, matching_options=mopts, pairing_options=popts,
                                   verification_options=vopts, device=pycolmap.Device.cpu)
        n_pairs = n_seq + n_prior
    # Each pair's RANSAC is reseeded with `seed`, so verification gives the same result on any thread count.
    verifier = pycolmap.GeometricVerifierOptions()
    verifier.num_threads = num_threads
    pycolmap.geometric_verification(database, verifier_options=verifier, two_view_geometry_options=vopts)
    db = pycolmap.Database.open(database)
    try:
        verified = int(db.num_verified_image_pairs())
    finally:
        db.close()
    log.info("%s matching: %d pairs (%d sequential, %d pose-prior), %d verified", method, n_pairs, n_seq, n_prior,
             verified)
    if verified == 0:
        raise SfmError(f"no image pair passed geometric verification ({n_pairs} pairs matched): the frames share "
                       "no texture. Try features.upscale, a lower features.peak_threshold, matching.method="
                       "exhaustive, or more overlapping demos")
    return MatchStats(method, n_pairs, n_seq, n_prior, verified)


# --------------------------------------------------------------------------------------------------
# Reconstruction


def _pipeline_options(opts: MapperOptions, seed: int, upscale: int = 1) -> Any:
    import pycolmap

    p = pycolmap.IncrementalPipelineOptions()
    # Pixel thresholds are in the upscaled images the features were extracted from.
    err = opts.max_reproj_error_px * upscale
    p.mapper.filter_max_reproj_error = err
    p.triangulation.merge_max_reproj_error = err
    p.triangulation.complete_max_reproj_error = err
    p.mapper.filter_min_tri_angle = opts.min_tri_angle_deg
    p.triangulation.min_angle = opts.min_tri_angle_deg
    p.num_threads = opts.num_threads
    p.random_seed = seed
    p.multiple_models = opts.multiple_models
    p.min_model_size = 3
    # The intrinsics are known (the demo store carries K): never let BA drift them.
    p.ba_refine_focal_length = False
    p.ba_refine_principal_point = False
    p.ba_refine_extra_params = False
    p.ba_global_frames_ratio = opts.ba_global_ratio
    p.ba_global_points_ratio = opts.ba_global_ratio
    p.mapper.init_min_num_inliers = opts.init_min_num_inliers
    p.mapper.abs_pose_min_num_inliers = opts.abs_pose_min_num_inliers
    p.mapper.abs_pose_refine_focal_length = False
    p.mapper.abs_pose_refine_extra_params = False
    p.mapper.random_seed = seed
    p.triangulation.random_seed = seed
    return p


def incremental_reconstruction(database: Path, image_dir: Path, out_dir: Path, opts: MapperOptions,
                               seed: int = 0, upscale: int = 1) -> tuple[Any, int]:
    """COLMAP incremental mapping; returns the largest model (SfM frame) and the number of models.

    Raises:
        SfmError: no model at all.
    """
    import pycolmap

    pycolmap.set_random_seed(seed)
    out_dir.mkdir(parents=True, exist_ok=True)
    models = pycolmap.incremental_mapping(database, image_dir, out_dir,
                                          options=_pipeline_options(opts, seed, upscale))
    if not models:
        raise SfmError("incremental mapping found no initial image pair with enough inliers and triangulation "
                       "angle: try mapper.init_min_num_inliers lower, features.upscale higher, more demos with "
                       "wider baselines, or mode=known_poses with a trusted calibration")
    best = max(models.values(), key=lambda r: r.num_reg_images())
    return best, len(models)


def known_pose_reconstruction(database: Path, image_dir: Path, out_dir: Path, world_from_cam: dict[str, np.ndarray],
                              opts: MapperOptions, seed: int = 0, upscale: int = 1) -> Any:
    """Triangulate the matched features with every camera fixed at its robot-frame pose.

    Args:
        world_from_cam: image name -> [4, 4] robot-frame camera pose.
    """
    import pycolmap

    pycolmap.set_random_seed(seed)
    db = pycolmap.Database.open(database)
    try:
        cameras, images = db.read_all_cameras(), db.read_all_images()
        frame_ids = {f.frame_id: [d.id for d in f.image_ids] for f in db.read_all_frames()}
    finally:
        db.close()
    rec = pycolmap.Reconstruction()
    for cam in cameras:
        rec.add_camera_with_trivial_rig(cam)
    for im in images:
        # add_image_with_trivial_frame sets frame_id = image_id: it must match the database's frames.
        if frame_ids.get(im.image_id) != [im.image_id]:
            raise SfmError(f"database frame ids do not follow image ids (image {im.name}); cannot fix poses")
        cam_from_world = invert_pose(world_from_cam[im.name])
        new = pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id)
        rec.add_image_with_trivial_frame(new, pycolmap.Rigid3d(cam_from_world[:3]))
    out_dir.mkdir(parents=True, exist_ok=True)
    return pycolmap.triangulate_points(rec, database, image_dir, out_dir, clear_points=True,
                                       options=_pipeline_options(opts, seed, upscale), refine_intrinsics=False)


@dataclass(frozen=True)
class EpipolarCheck:
    """How well given poses explain the verified matches, against how well each pair's own geometry does."""

    robot_px: float  # median Sampson distance (image pixels) under the robot-frame poses
    own_px: float  # median Sampson distance under each pair's own essential matrix (the match noise)
    pairs: int  # image pairs used

    @property
    def ratio(self) -> float:
        return self.robot_px / max(self.own_px, 1e-12)


def epipolar_check(database: Path, world_from_cam: dict[str, np.ndarray], K: np.ndarray, upscale: int = 1,
                   max_pairs: int = 400, min_rotation_deg: float = 10.0, min_baseline_m: float = 1e-3,
                   seed: int = 0) -> EpipolarCheck:
    """A calibration check that needs no reconstruction: do the robot-frame poses explain the matches?

    With the right ``eef_from_cam`` the poses explain the verified matches about as well as each pair's own
    essential matrix (the match noise); a wrong mount tilts every epipolar line. A mount error conjugates
    the relative camera motions, so it shows in proportion to how much a pair rotates: only pairs that
    rotate at least ``min_rotation_deg`` are used (all pairs when fewer than 10 do). Pairs with less than
    ``min_baseline_m`` baseline (a robot holding still) have no epipolar geometry and are skipped.

    Args:
        world_from_cam: image name -> [4, 4] robot-frame camera pose.
        K: [3, 3] native intrinsics; the keypoints are in images upscaled by ``upscale``.
    """
    import pycolmap

    Ks = np.asarray(K, np.float64).copy()
    Ks[:2] *= upscale
    Kinv = np.linalg.inv(Ks)

    def sampson(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
        h1 = np.concatenate([x1, np.ones((len(x1), 1))], axis=1)
        h2 = np.concatenate([x2, np.ones((len(x2), 1))], axis=1)
        Fx1, Ftx2 = h1 @ F.T, h2 @ F
        den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
        return np.sqrt(np.sum(h2 * Fx1, axis=1) ** 2 / np.maximum(den, 1e-300))

    db = pycolmap.Database.open(database)
    try:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, geoms = db.read_two_view_geometries()
        candidates: dict[bool, list[tuple[int, np.ndarray]]] = {True: [], False: []}
        for k, pid in enumerate(pair_ids):
            id1, id2 = pycolmap.pair_id_to_image_pair(int(pid))
            n1, n2 = names.get(id1), names.get(id2)
            if n1 not in world_from_cam or n2 not in world_from_cam or len(geoms[k].inlier_matches) == 0:
                continue
            cam2_from_cam1 = invert_pose(world_from_cam[n2]) @ world_from_cam[n1]
            if np.linalg.norm(cam2_from_cam1[:3, 3]) < min_baseline_m or not np.any(geoms[k].E):
                continue
            rotating = bool(rotation_angle_deg(np.eye(3), cam2_from_cam1[:3, :3]) >= min_rotation_deg)
            candidates[rotating].append((k, cam2_from_cam1))
        chosen = candidates[True] if len(candidates[True]) >= 10 else candidates[True] + candidates[False]
        order = np.random.default_rng(seed).permutation(len(chosen))[:max_pairs]
        robot, own = [], []
        for idx in order:
            k, cam2_from_cam1 = chosen[idx]
            id1, id2 = pycolmap.pair_id_to_image_pair(int(pair_ids[k]))
            matches = np.asarray(geoms[k].inlier_matches)
            x1 = np.asarray(db.read_keypoints(id1))[matches[:, 0], :2].astype(np.float64)
            x2 = np.asarray(db.read_keypoints(id2))[matches[:, 1], :2].astype(np.float64)
            t = cam2_from_cam1[:3, 3]
            tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
            robot.append(sampson(Kinv.T @ tx @ cam2_from_cam1[:3, :3] @ Kinv, x1, x2))
            own.append(sampson(Kinv.T @ np.asarray(geoms[k].E) @ Kinv, x1, x2))
    finally:
        db.close()
    if not robot:
        return EpipolarCheck(float("inf"), float("inf"), 0)
    return EpipolarCheck(float(np.median(np.concatenate(robot))) / upscale,
                         float(np.median(np.concatenate(own))) / upscale, len(robot))


def sfm_from_cam_poses(rec: Any) -> dict[str, np.ndarray]:
    """Registered images' poses ``world_from_cam`` [4, 4] in the reconstruction's frame, by name."""
    out = {}
    for im in rec.images.values():
        if im.has_pose:
            out[im.name] = invert_pose(np.vstack([im.cam_from_world().matrix(), [0, 0, 0, 1]]))
    return out


def transform_reconstruction(rec: Any, new_from_old: Sim3) -> None:
    """Apply a Sim(3) to every pose and point of ``rec`` in place."""
    import pycolmap

    rec.transform(pycolmap.Sim3d(float(new_from_old.scale), pycolmap.Rotation3d(np.asarray(new_from_old.rotation)),
                                 np.asarray(new_from_old.translation, np.float64)))


def rescale_to_native(rec: Any, upscale: int, K: np.ndarray, image_size: tuple[int, int]) -> None:
    """Undo the extraction upscale: camera = ``K`` at ``image_size``, keypoints divided by ``upscale``."""
    W, H = image_size
    for cam_id in list(rec.cameras):
        cam = rec.cameras[cam_id]
        cam.width, cam.height = int(W), int(H)
        cam.params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
        rec.cameras[cam_id] = cam
    if upscale != 1:
        for im in rec.images.values():
            for p in im.points2D:
                p.xy = p.xy / upscale
    rec.update_point_3d_errors()


def write_points_ply(rec: Any, path: Path) -> int:
    """Write the 3D points with colours as a PLY (open3d); returns the number of points."""
    import open3d as o3d

    pts = [(rec.points3D[i].xyz, rec.points3D[i].color) for i in sorted(rec.points3D)]  # id order, as model/
    xyz = np.array([p[0] for p in pts], np.float64).reshape(-1, 3)
    rgb = np.array([p[1] for p in pts], np.float64).reshape(-1, 3) / 255.0
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(xyz)
    pcd.colors = o3d.utility.Vector3dVector(rgb)
    if not o3d.io.write_point_cloud(str(path), pcd, write_ascii=False):
        raise OSError(f"could not write {path}")
    return len(xyz)


@dataclass
class SfmResult:
    """A reconstruction in the robot frame and how it was obtained."""

    reconstruction: Any  # pycolmap.Reconstruction, robot frame, native resolution
    mode: str  # "incremental" or "known_poses"
    mode_reason: str
    robot_from_sfm: Sim3
    eef_from_cam: np.ndarray  # [4, 4] the mount downstream stages must use
    eef_from_cam_estimated: bool
    num_images: int
    registered_images: int
    alignment_inliers: int
    camera_center_rmse_m: float  # registered cameras, SfM (aligned) vs robot frame
    rotation_error_deg: float  # mean over registered cameras
    matching: MatchStats
    num_models: int = 1
    hand_eye: HandEyeResult | None = None
    keypoints_median: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)
    fallback: dict[str, Any] | None = None  # the known-pose attempt auto rejected
    calibration_check: EpipolarCheck | None = None  # how well the given calibration explains the matches

    @property
    def registration_rate(self) -> float:
        return self.registered_images / max(self.num_images, 1)

    @property
    def mean_reprojection_error_px(self) -> float:
        return float(self.reconstruction.compute_mean_reprojection_error())

    @property
    def points3d(self) -> int:
        return int(self.reconstruction.num_points3D())


def _registered_known(rec: Any, min_obs: int) -> int:
    return sum(1 for im in rec.images.values() if im.has_pose and im.num_points3D >= min_obs)


def _alignment_errors(robot_from_cam: dict[str, np.ndarray], sfm_from_cam: dict[str, np.ndarray], S: Sim3,
                      names: list[str]) -> tuple[float, float]:
    a = np.stack([robot_from_cam[n] for n in names])
    b = S.transform_pose(np.stack([sfm_from_cam[n] for n in names]))
    rmse = float(np.sqrt(np.mean(np.sum((a[:, :3, 3] - b[:, :3, 3]) ** 2, axis=1))))
    return rmse, float(np.mean(rotation_angle_deg(a[:, :3, :3], b[:, :3, :3])))


def align_to_robot(sfm_from_cam: dict[str, np.ndarray], world_from_eef: dict[str, np.ndarray],
                   eef_from_cam: np.ndarray | None, max_error_m: float, seed: int = 0, handeye_pairs: int = 3000,
                   handeye_min_rotation_deg: float = 5.0, refine: bool = True
                   ) -> tuple[Sim3, np.ndarray, int, HandEyeResult | None, float, float]:
    """``robot_from_sfm`` (robust Sim(3) on camera centres), estimating ``eef_from_cam`` first when unknown.

    With ``refine``, the centre fit is refined on the inliers' full poses (centres and orientations,
    :func:`pipeline.sim3.refine_hand_eye`), jointly with the mount when it is estimated.

    Returns:
        ``(robot_from_sfm, eef_from_cam, inliers, hand_eye or None, camera_center_rmse_m, rotation_error_deg)``;
        the errors are over the alignment inliers.
    """
    names = sorted(sfm_from_cam)
    if len(names) < 3:
        raise SfmError(f"only {len(names)} images registered: at least 3 are needed to align to the robot frame")
    Te = np.stack([world_from_eef[n] for n in names])
    Tc = np.stack([sfm_from_cam[n] for n in names])
    he = None
    X = eef_from_cam
    if X is None:
        try:
            he = hand_eye_scaled(Te, Tc, max_pairs=handeye_pairs, min_rotation_deg=handeye_min_rotation_deg,
                                 seed=seed)
        except ValueError as exc:
            raise SfmError(f"hand-eye calibration failed: {exc}; give demos.camera.eef_from_cam instead") from exc
        X = he.eef_from_cam
    robot = Te @ X
    fit = estimate_sim3_robust(Tc[:, :3, 3], robot[:, :3, 3], max_error_m, seed=seed)
    S, inl = fit.sim3, fit.inliers
    if refine:
        # RANSAC on centres finds the inliers; orientations then pin down the rotation (and, with hand-eye,
        # the absolute form on the inliers is tighter than the motion-pair solve).
        X, S = refine_hand_eye(Te[inl], Tc[inl], X, S, refine_mount=he is not None)
        robot = Te @ X
        err = np.linalg.norm(S.apply(Tc[:, :3, 3]) - robot[:, :3, 3], axis=1)
        if (err < max_error_m).sum() >= 3:
            inl = err < max_error_m
    if he is not None:
        inl_rot = rotation_angle_deg(robot[:, :3, :3], S.transform_pose(Tc)[:, :3, :3])
        he = HandEyeResult(X, S.scale, float(np.sqrt(np.mean(inl_rot[inl] ** 2))),
                           float(np.sqrt(np.mean(np.sum((robot[inl, :3, 3] - S.apply(Tc[inl, :3, 3])) ** 2, 1)))),
                           he.num_pairs, he.num_inlier_pairs)
    robot_d = dict(zip(names, robot, strict=True))
    in_names = [n for n, k in zip(names, inl, strict=True) if k]
    rmse, rot = _alignment_errors(robot_d, sfm_from_cam, S, in_names)
    return S, X, int(inl.sum()), he, rmse, rot


def reconstruct(frames: Frames, K: np.ndarray, image_size: tuple[int, int], eef_from_cam: np.ndarray | None,
                work_dir: Path, mode: str = "auto", mask: np.ndarray | None = None,
                features: FeatureOptions | None = None, matching: MatchingOptions | None = None,
                mapper: MapperOptions | None = None, trust_calibration: bool = True,
                auto_max_epipolar_ratio: float = 2.0, auto_min_registration_rate: float = 0.9,
                sim3_max_error_m: float = 0.01, refine_alignment: bool = True, handeye_pairs: int = 3000,
                handeye_min_rotation_deg: float = 5.0, num_threads: int = -1, seed: int = 0,
                progress: Callable[[str], None] | None = None) -> SfmResult:
    """Reconstruct ``frames`` and bring the model into the robot frame (see the module docstring).

    Args:
        frames: the frames and their ``world_from_eef``.
        K: [3, 3] intrinsics; image_size: (W, H).
        eef_from_cam: [4, 4] camera mount, or None to estimate it (forces ``incremental``).
        work_dir: scratch folder (images, database, models); the caller removes it.
        mode: ``auto``, ``incremental`` or ``known_poses``.
        mask: True = static pixels, no features there: [H, W] shared, or [N, H, W] per image.
        trust_calibration: ``auto`` may use known poses only if True.
        auto_max_epipolar_ratio: ``auto`` trusts the calibration only when the robot-frame poses explain the
            verified matches within this factor of the pairs' own geometry (:func:`epipolar_check`);
            otherwise incremental mapping and hand-eye run instead.
        auto_min_registration_rate: ... and when at least this fraction of images observe triangulated points.
        sim3_max_error_m: RANSAC inlier threshold of the camera-centre alignment.
        refine_alignment: refine the centre alignment on full camera poses (see :func:`align_to_robot`).
        num_threads: threads of feature extraction and geometric verification (-1 = all cores).
        progress: called with the name of each step as it completes (a progress bar's hook).

    Raises:
        SfmError: too few features, no verified pairs, no model, or too few registered images to align.
    """
    if mode not in MODES:
        raise ValueError(f"sfm mode must be one of {list(MODES)}, got {mode!r}")
    if mode == "known_poses" and eef_from_cam is None:
        raise SfmError("mode=known_poses needs eef_from_cam, and the demo store has none: use mode=auto or "
                       "incremental (hand-eye is then estimated), or give demos.camera.eef_from_cam")
    features, matching, mapper = features or FeatureOptions(), matching or MatchingOptions(), mapper or MapperOptions()
    work_dir = Path(work_dir)
    image_dir, database = work_dir / "images", work_dir / "database.db"
    timings: dict[str, float] = {}

    t = time.perf_counter()
    mask_path = write_images(image_dir, frames, features.upscale, mask, work_dir / "masks")
    counts = extract_features(database, image_dir, frames, K, features, mask_path, num_threads)
    timings["features_s"] = time.perf_counter() - t
    step = progress or (lambda name: None)
    step("features")
    log.info("features: median %d keypoints per image (%d images)", int(np.median(counts)), len(frames))

    prior_poses = frames.world_from_eef @ eef_from_cam if eef_from_cam is not None else frames.world_from_eef
    t = time.perf_counter()
    mstats = match(database, frames, matching, prior_poses, work_dir, num_threads, seed)
    timings["matching_s"] = time.perf_counter() - t
    step("matching")

    world_from_eef = dict(zip(frames.names, frames.world_from_eef, strict=True))
    chosen, reason = mode, f"mode={mode} requested"
    # The mount the alignment uses; None = estimate it by hand-eye (unknown, or given but not trusted in auto).
    align_mount = eef_from_cam
    if mode == "auto":
        if eef_from_cam is None:
            chosen, reason = "incremental", "eef_from_cam is unknown: incremental mapping, then hand-eye"
        elif not trust_calibration:
            chosen, reason = "incremental", ("trust_calibration is false: incremental mapping, then hand-eye "
                                             "(the given eef_from_cam is only compared)")
            align_mount = None
        else:
            chosen, reason = "known_poses", "eef_from_cam is given and trusted: cameras fixed at robot poses"

    fallback = None
    epi: EpipolarCheck | None = None
    if chosen == "known_poses":
        assert eef_from_cam is not None
        t = time.perf_counter()
        robot_from_cam = {n: T @ eef_from_cam for n, T in world_from_eef.items()}
        epi = epipolar_check(database, robot_from_cam, K, features.upscale, seed=seed)
        timings["calibration_check_s"] = time.perf_counter() - t
        calibration_ok = epi.robot_px <= auto_max_epipolar_ratio * max(epi.own_px, 0.05)
        log.info("calibration check: the robot-frame poses leave the verified matches %.3f px (median Sampson) off "
                 "their epipolar lines, the pairs' own geometry %.3f px (%d pairs, ratio %.2f, max %.1f)",
                 epi.robot_px, epi.own_px, epi.pairs, epi.ratio, auto_max_epipolar_ratio)
        rec, reg, err, rate = None, 0, float("inf"), 0.0
        if mode != "auto" or calibration_ok:
            t = time.perf_counter()
            rec = known_pose_reconstruction(database, image_dir, work_dir / "known_poses", robot_from_cam, mapper,
                                            seed, features.upscale)
            rescale_to_native(rec, features.upscale, K, image_size)
            timings["reconstruction_s"] = time.perf_counter() - t
            reg = _registered_known(rec, mapper.min_observations_per_image)
            err = float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else float("inf")
            rate = reg / len(frames)
        if mode == "auto" and (not calibration_ok or rate < auto_min_registration_rate):
            fallback = {"mode": "known_poses", "calibration_consistent": bool(calibration_ok),
                        "registration_rate": rate if rec is not None else None,
                        "points3d": int(rec.num_points3D()) if rec is not None else None}
            chosen, align_mount = "incremental", None
            why = (f"the robot-frame poses leave the verified matches {epi.robot_px:.2f} px off their epipolar "
                   f"lines, {epi.ratio:.1f}x the match noise of {epi.own_px:.2f} px, max {auto_max_epipolar_ratio}x"
                   if rec is None else
                   f"known-pose triangulation leaves {rate:.0%} of images observing points, min "
                   f"{auto_min_registration_rate:.0%}")
            reason = (f"eef_from_cam is given, but it disagrees with the images ({why}): incremental mapping and "
                      "hand-eye instead")
            log.warning("%s", reason)
        else:
            assert rec is not None
            step("known-pose triangulation")
            log.info("known poses: %d points, %d/%d images observe >= %d points, %.2f px", rec.num_points3D(), reg,
                     len(frames), mapper.min_observations_per_image, err)
            return SfmResult(rec, "known_poses", reason, Sim3.identity(), np.asarray(eef_from_cam, np.float64), False,
                             len(frames), reg, reg, 0.0, 0.0, mstats, 1, None, float(np.median(counts)), timings,
                             None, epi)

    best: tuple | None = None
    timings["reconstruction_s"] = timings.get("reconstruction_s", 0.0)
    timings["alignment_s"] = 0.0
    for attempt in range(mapper.attempts):
        t = time.perf_counter()
        rec, n_models = incremental_reconstruction(database, image_dir, work_dir / f"incremental_{attempt}", mapper,
                                                   seed + attempt, features.upscale)
        timings["reconstruction_s"] += time.perf_counter() - t
        t = time.perf_counter()
        sfm_from_cam = sfm_from_cam_poses(rec)
        aligned = align_to_robot(sfm_from_cam, world_from_eef, align_mount, sim3_max_error_m, seed, handeye_pairs,
                                 handeye_min_rotation_deg, refine_alignment)
        timings["alignment_s"] += time.perf_counter() - t
        frac = aligned[2] / max(len(sfm_from_cam), 1)
        log.info("incremental (seed %d): %d/%d images registered, %d points, %d model(s), %.0f%% alignment inliers",
                 seed + attempt, rec.num_reg_images(), len(frames), rec.num_points3D(), n_models, 100 * frac)
        if best is None or aligned[2] > best[3][2]:
            best = (rec, n_models, sfm_from_cam, aligned)
        if frac >= mapper.min_inlier_fraction:
            break
        log.warning("only %.0f%% of the registered cameras agree with the robot poses%s", 100 * frac,
                    ": mapping again with the next seed" if attempt + 1 < mapper.attempts else "")
    assert best is not None
    rec, n_models, sfm_from_cam, (S, X, inliers, he, rmse, rot) = best
    step("incremental mapping + alignment")
    transform_reconstruction(rec, S)
    rescale_to_native(rec, features.upscale, K, image_size)
    return SfmResult(rec, "incremental", reason, S, X, align_mount is None, len(frames), len(sfm_from_cam), inliers,
                     rmse, rot, mstats, n_models, he, float(np.median(counts)), timings, fallback, epi)


def camera_pose_errors(rec: Any, world_from_cam_gt: dict[str, np.ndarray]) -> tuple[float, float]:
    """RMSE of camera centres (m) and mean rotation error (deg) of ``rec``'s registered images against
    ground-truth ``world_from_cam`` by name (for checks on synthetic data)."""
    est = sfm_from_cam_poses(rec)
    names = [n for n in est if n in world_from_cam_gt]
    a = np.stack([world_from_cam_gt[n] for n in names])
    b = np.stack([est[n] for n in names])
    rmse = float(np.sqrt(np.mean(np.sum((a[:, :3, 3] - b[:, :3, 3]) ** 2, axis=1))))
    return rmse, float(np.mean(rotation_angle_deg(a[:, :3, :3], b[:, :3, :3])))


__all__ = [
    "FeatureOptions",
    "Frames",
    "MapperOptions",
    "MatchStats",
    "MatchingOptions",
    "SfmError",
    "SfmResult",
    "align_to_robot",
    "camera_pose_errors",
    "collect_frames",
    "drop_stationary",
    "EpipolarCheck",
    "epipolar_check",
    "extract_features",
    "incremental_reconstruction",
    "known_pose_reconstruction",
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
