"""Which image pairs are matched (sequential + pose-prior, or exhaustive), matching and verification."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.sfm.errors import SfmError
from pipeline.sfm.frames import Frames
from pipeline.sfm.options import MatchingOptions

log = logging.getLogger("safeset.sfm")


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
                     max_angle_deg: float, chunk: int = 1024, *, frame: np.ndarray | None = None,
                     min_gap: int = 0) -> set[tuple[int, int]]:
    """Pairs (i, j), i < j, across demos whose robot-frame poses are close (position and orientation).

    Args:
        world_from_cam: [N, 4, 4] camera poses (or eef poses when the mount is unknown: the camera is
            rigidly attached, so close eef poses mean close cameras).
        episode: [N] episode index; pairs within one demo come from :func:`sequential_pairs`.
        frame, min_gap: with ``frame`` [N] (each image's index in its demo), pairs *within* one demo instead,
            of frames more than ``min_gap`` apart in time: loop closures of a long episode that comes back to
            where it was, which neighbours in time never pair.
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
        if frame is None:
            allowed = episode[s:s + chunk, None] != episode[None]
        else:
            allowed = ((episode[s:s + chunk, None] == episode[None])
                       & (np.abs(frame[s:s + chunk, None] - frame[None]) > min_gap))
        ok = (d <= 1.0) & (c >= cos_max) & allowed
        score = np.where(ok, d + (1 - c) / (1 - cos_max), np.inf)
        k = min(neighbors, score.shape[1])
        nearest = np.argpartition(score, k - 1, axis=1)[:, :k]
        for r, cols in enumerate(nearest):
            i = s + r
            for j in cols:
                if np.isfinite(score[r, j]):
                    pairs.add((min(i, int(j)), max(i, int(j))))
    return pairs


@dataclass(kw_only=True)
class MatchStats:
    """How many pairs were matched, chosen how, and how many passed geometric verification."""

    method: Literal["sequential", "exhaustive"]
    pairs: int  # image pairs matched
    sequential_pairs: int  # of which within-demo neighbours in time (sequential only)
    pose_prior_pairs: int  # of which across demos by robot pose (sequential only)
    loop_pairs: int = 0  # of which within a demo by robot pose, far apart in time (sequential only)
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

    method: Literal["sequential", "exhaustive"]
    if opts.method == "auto":
        method = "exhaustive" if len(frames) <= opts.exhaustive_max_images else "sequential"
    else:
        method = opts.method
    mopts = pycolmap.FeatureMatchingOptions()
    mopts.num_threads = opts.num_threads
    mopts.use_gpu = False
    mopts.sift.max_ratio = opts.max_ratio
    # Matching and verification run apart so that each gets its own threads: see :mod:`pipeline.sfm`.
    mopts.skip_geometric_verification = True
    vopts = pycolmap.TwoViewGeometryOptions()
    vopts.min_num_inliers = opts.min_num_inliers
    vopts.ransac.random_seed = seed
    n_seq = n_prior = n_loop = 0
    if method == "exhaustive":
        pycolmap.match_exhaustive(database, matching_options=mopts, verification_options=vopts,
                                  device=pycolmap.Device.cpu)
        n_pairs = len(frames) * (len(frames) - 1) // 2
    else:
        seq = sequential_pairs(frames, opts.overlap, opts.quadratic_overlap)
        prior = pose_prior_pairs(world_from_cam, frames.episode, opts.pose_prior_neighbors,
                                 opts.pose_prior_max_distance_m, opts.pose_prior_max_angle_deg) - seq
        loops = pose_prior_pairs(world_from_cam, frames.episode, opts.loop_neighbors, opts.pose_prior_max_distance_m,
                                 opts.pose_prior_max_angle_deg, frame=np.asarray(frames.frame),
                                 min_gap=opts.overlap) - seq - prior
        n_seq, n_prior, n_loop = len(seq), len(prior), len(loops)
        pair_file = work_dir / "pairs.txt"
        pair_file.write_text("".join(f"{frames.names[i]} {frames.names[j]}\n"
                                     for i, j in sorted(seq | prior | loops)))
        popts = pycolmap.ImportedPairingOptions()
        popts.match_list_path = str(pair_file)
        pycolmap.match_image_pairs(database, matching_options=mopts, pairing_options=popts,
                                   verification_options=vopts, device=pycolmap.Device.cpu)
        n_pairs = n_seq + n_prior + n_loop
    # Each pair's RANSAC is reseeded with `seed`, so verification gives the same result on any thread count.
    verifier = pycolmap.GeometricVerifierOptions()
    verifier.num_threads = num_threads
    pycolmap.geometric_verification(database, verifier_options=verifier, two_view_geometry_options=vopts)
    db = pycolmap.Database.open(database)
    try:
        verified = int(db.num_verified_image_pairs())
    finally:
        db.close()
    log.info("%s matching: %d pairs (%d sequential, %d pose-prior, %d loop), %d verified", method, n_pairs, n_seq,
             n_prior, n_loop, verified)
    if verified == 0:
        raise SfmError(f"no image pair passed geometric verification ({n_pairs} pairs matched): the frames share "
                       "no texture. Try features.upscale, a lower features.peak_threshold, matching.method="
                       "exhaustive, or more overlapping demos")
    return MatchStats(method=method, pairs=n_pairs, sequential_pairs=n_seq, pose_prior_pairs=n_prior,
                      loop_pairs=n_loop, verified_pairs=verified)


__all__ = ["MatchStats", "match", "pose_prior_pairs", "sequential_pairs"]
