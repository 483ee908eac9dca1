"""The SfM flow: features, pairs, the mode ``auto`` picks, mapping or triangulation, the robot-frame alignment.

See :mod:`pipeline.sfm` for the two ways to a reconstruction in the robot frame and for determinism.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from pipeline.alignment import Alignment, SfmMode
from pipeline.sfm.align import RobotAlignment, align_to_robot
from pipeline.sfm.epipolar import EpipolarCheck, epipolar_check
from pipeline.sfm.errors import SfmError
from pipeline.sfm.features import extract_features, write_images
from pipeline.sfm.frames import Frames
from pipeline.sfm.mapping import (
    incremental_reconstruction,
    known_pose_reconstruction,
    reregister_images,
    rescale_to_native,
    sfm_from_cam_poses,
    transform_reconstruction,
)
from pipeline.sfm.options import Mode, SfmOptions
from pipeline.sfm.pairs import MatchStats, match
from pipeline.sfm.time_offset import epipolar_time_offset
from pipeline.sim3 import HandEyeResult, Sim3, rotation_angle_deg, wrist_rotation_problem

log = logging.getLogger("safeset.sfm")


@dataclass(frozen=True, kw_only=True)
class KnownPoseAttempt:
    """The known-pose triangulation ``auto`` tried and rejected (``alignment.json``'s ``known_pose_attempt``)."""

    mode: Literal["known_poses"] = "known_poses"
    calibration_consistent: bool  # the epipolar check passed
    registration_rate: float | None  # images observing points; None = not triangulated (the check failed)
    points3d: int | None


@dataclass(kw_only=True)
class SfmResult:
    """A reconstruction in the robot frame and how it was obtained."""

    reconstruction: Any  # pycolmap.Reconstruction, robot frame, native resolution
    mode: SfmMode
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
    known_pose_attempt: KnownPoseAttempt | None = None  # the known-pose attempt auto rejected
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

    def alignment(self, eef_from_cam_given: np.ndarray | None,
                  ground_truth: dict[str, Any] | None = None) -> Alignment:
        """The sfm stage's artifact: this result's alignment, against the demo store's mount (None = unknown)."""
        S, he, epi = self.robot_from_sfm, self.hand_eye, self.calibration_check
        return Alignment(
            mode=self.mode,
            mode_reason=self.mode_reason,
            robot_from_sfm=S,
            inliers=self.alignment_inliers,
            registered_images=self.registered_images,
            images=self.num_images,
            camera_center_rmse_m=self.camera_center_rmse_m,
            rotation_error_deg=self.rotation_error_deg,
            eef_from_cam=self.eef_from_cam,
            eef_from_cam_estimated=self.eef_from_cam_estimated,
            eef_from_cam_given=eef_from_cam_given,
            hand_eye=None if he is None else {
                "rotation_residual_deg": he.rotation_residual_deg,
                "translation_residual_m": he.translation_residual_m,
                "scale_m_per_sfm_unit": he.scale,
                "motion_pairs": he.num_pairs,
                "inlier_motion_pairs": he.num_inlier_pairs,
                "init": he.init,
                "note": he.note,
                "cv2_rotation_diff_deg": {k: (float(v) if np.isfinite(v) else None)
                                          for k, v in he.cv2_rotation_diff_deg.items()},
                **_vs_given(self.eef_from_cam, eef_from_cam_given),
            },
            known_pose_attempt=None if self.known_pose_attempt is None else asdict(self.known_pose_attempt),
            calibration_check=None if epi is None else {
                "epipolar_error_px": epi.robot_px,
                "match_noise_px": epi.own_px,
                "ratio": epi.ratio,
                "pairs": epi.pairs,
                "camera_fixed_fraction": epi.camera_fixed_fraction,
            },
            ground_truth=ground_truth,
        )


def _vs_given(estimate: np.ndarray, given: np.ndarray | None) -> dict[str, float]:
    """How far the hand-eye estimate is from a given (distrusted) calibration."""
    if given is None:
        return {}
    return {"given_translation_difference_m": float(np.linalg.norm(estimate[:3, 3] - given[:3, 3])),
            "given_rotation_difference_deg": float(rotation_angle_deg(estimate[:3, :3], given[:3, :3]))}


def _registered_known(rec: Any, min_obs: int) -> int:
    return sum(1 for im in rec.images.values() if im.has_pose and im.num_points3D >= min_obs)


def _time_offset_hint(database: Path, frames: Frames, eef_from_cam: np.ndarray, K: np.ndarray, upscale: int,
                      options: SfmOptions) -> str:
    """When a failed calibration check is a camera-robot time offset, not the mount: the words to add to its warning
    (empty when no offset within ``options.time_offset_max_s`` brings the ratio under the check's bar)."""
    got = epipolar_time_offset(database, frames, eef_from_cam, K, upscale, max_offset_s=options.time_offset_max_s,
                               seed=options.seed)
    if got is None or got.offset_s == 0.0 or got.ratio > options.auto_max_epipolar_ratio:
        return ""
    log.info("calibration check at time offsets: best %+.0f ms, ratio %.2f (as recorded %.2f, %d frames)",
             1000 * got.offset_s, got.ratio, got.ratio_at_zero, got.frames)
    return (f"; with the robot poses resampled {1000 * got.offset_s:+.0f} ms from the frames' times they explain the "
            f"matches (ratio {got.ratio:.2f}, as recorded {got.ratio_at_zero:.2f}, over {got.frames} frames): a "
            f"camera-robot time offset rather than a wrong mount: set demos.time_offset_s to about "
            f"{got.offset_s:.3f} (added to any offset already applied)")


def reconstruct(frames: Frames, K: np.ndarray, image_size: tuple[int, int], eef_from_cam: np.ndarray | None,
                work_dir: Path, options: SfmOptions, *, mask: np.ndarray | None = None,
                progress: Callable[[str], None] | None = None) -> SfmResult:
    """Reconstruct ``frames`` and bring the model into the robot frame (see :mod:`pipeline.sfm`).

    Args:
        frames: the frames and their ``world_from_eef``, undistorted (pinhole images).
        K: [3, 3] pinhole intrinsics of the frames; image_size: (W, H). For a distorting lens, those of
            :func:`pipeline.camera.undistorted_pinhole` (the sfm stage resamples frames and mask into it): every
            step here, and the model it returns, is in that pinhole.
        eef_from_cam: [4, 4] camera mount, or None to estimate it (forces ``incremental``).
        work_dir: scratch folder (images, database, models); the caller removes it.
        options: the mode, how ``auto`` decides (``trust_calibration``, ``auto_max_epipolar_ratio``: the
            robot-frame poses must explain the verified matches within this factor of the pairs' own geometry,
            :func:`epipolar_check`; ``min_registration_rate``: that fraction of images must observe
            triangulated points), the alignment (:func:`align_to_robot`), threads, seed and the sub-options.
        mask: True = static pixels, no features there: [H, W] shared, or [N, H, W] per image.
        progress: called with the name of each step as it completes (a progress bar's hook).

    Raises:
        SfmError: too few features, no verified pairs, no model, or too few registered images to align.
    """
    mode, seed, num_threads = options.mode, options.seed, options.num_threads
    trust_calibration, auto_max_epipolar_ratio = options.trust_calibration, options.auto_max_epipolar_ratio
    auto_min_registration_rate = options.min_registration_rate
    if mode == "known_poses" and eef_from_cam is None:
        raise SfmError("mode=known_poses needs eef_from_cam, and the demo store has none: use mode=auto or "
                       "incremental (hand-eye is then estimated), or give demos.camera.eef_from_cam")
    # The mount the alignment uses; None = estimate it by hand-eye (unknown, or given but not trusted in auto).
    align_mount = None if mode == "auto" and not trust_calibration else eef_from_cam
    if align_mount is None:
        # Hand-eye's conditions on the robot poses alone, checked on every frame before the long SfM run (the
        # registered frames after it can only be fewer).
        problem = wrist_rotation_problem(frames.world_from_eef, options.handeye_pairs,
                                         options.handeye_min_rotation_deg, seed)
        if problem is not None:
            give = ("set sfm.trust_calibration true to use the given demos.camera.eef_from_cam"
                    if eef_from_cam is not None else "give the mount as demos.camera.eef_from_cam")
            raise SfmError(f"the camera mount cannot be estimated by hand-eye from these {len(frames)} frames' robot "
                           f"poses, checked before SfM: {problem}; or {give} (a pair counts as rotating from "
                           f"sfm.handeye_min_rotation_deg = {options.handeye_min_rotation_deg:g} deg)")
    features, matching, mapper = options.features, options.matching, options.mapper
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
    chosen: Mode = mode
    reason = f"mode={mode} requested"
    if mode == "auto":
        if eef_from_cam is None:
            chosen, reason = "incremental", "eef_from_cam is unknown: incremental mapping, then hand-eye"
        elif not trust_calibration:
            chosen, reason = "incremental", ("trust_calibration is false: incremental mapping, then hand-eye "
                                             "(the given eef_from_cam is only compared)")
        else:
            chosen, reason = "known_poses", "eef_from_cam is given and trusted: cameras fixed at robot poses"

    fallback: KnownPoseAttempt | None = None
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
        if not calibration_ok:
            # A given calibration is used as given: a check can be fooled (too few scene features, a wrong K), and
            # a wrong mount shows again downstream (the splat's held-out frames, the embedding's gap).
            warning = (f"eef_from_cam is given, but the robot-frame poses leave the verified matches "
                       f"{epi.robot_px:.2f} px off their epipolar lines, {epi.ratio:.1f}x the match noise of "
                       f"{epi.own_px:.2f} px (max {auto_max_epipolar_ratio}x; {epi.camera_fixed_fraction:.0%} of "
                       "the matches left out as fixed to the camera)")
            timing = _time_offset_hint(database, frames, eef_from_cam, K, features.upscale, options)
            if timing:
                warning += timing
            log.warning("%s: using it as given%s", warning, "; set sfm.trust_calibration false to estimate the "
                        "mount by hand-eye instead" if mode == "auto" else "")
            reason += f" ({warning})"
        t = time.perf_counter()
        rec = known_pose_reconstruction(database, image_dir, work_dir / "known_poses", robot_from_cam, mapper,
                                        seed, features.upscale)
        rescale_to_native(rec, features.upscale, K, image_size)
        timings["reconstruction_s"] = time.perf_counter() - t
        reg = _registered_known(rec, mapper.min_observations_per_image)
        err = float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else float("inf")
        rate = reg / len(frames)
        if mode == "auto" and rate < auto_min_registration_rate:
            # Too few images observe triangulated points: incremental mapping registers more, and the given mount
            # still places the model in the robot frame (it is never replaced).
            fallback = KnownPoseAttempt(calibration_consistent=bool(calibration_ok), registration_rate=rate,
                                        points3d=int(rec.num_points3D()))
            chosen = "incremental"
            reason = (f"known-pose triangulation leaves {rate:.0%} of images observing points, min "
                      f"{auto_min_registration_rate:.0%}: incremental mapping, aligned with the given eef_from_cam")
            log.warning("%s", reason)
        else:
            step("known-pose triangulation")
            log.info("known poses: %d points, %d/%d images observe >= %d points, %.2f px", rec.num_points3D(), reg,
                     len(frames), mapper.min_observations_per_image, err)
            return SfmResult(reconstruction=rec, mode="known_poses", mode_reason=reason, robot_from_sfm=Sim3.identity(),
                             eef_from_cam=np.asarray(eef_from_cam, np.float64), eef_from_cam_estimated=False,
                             num_images=len(frames), registered_images=reg, alignment_inliers=reg,
                             camera_center_rmse_m=0.0, rotation_error_deg=0.0, matching=mstats, num_models=1,
                             hand_eye=None, keypoints_median=float(np.median(counts)), timings=timings,
                             known_pose_attempt=None, calibration_check=epi)

    best: tuple[Any, int, dict[str, np.ndarray], RobotAlignment] | None = None
    timings["reconstruction_s"] = timings.get("reconstruction_s", 0.0)
    timings["alignment_s"] = 0.0

    def aligned_to_robot(model: Any) -> tuple[dict[str, np.ndarray], RobotAlignment, float]:
        """A model's registered poses, their alignment to the robot frame, and the fraction of them it keeps."""
        t = time.perf_counter()
        cams = sfm_from_cam_poses(model)
        al = align_to_robot(cams, world_from_eef, align_mount, options)
        timings["alignment_s"] += time.perf_counter() - t
        return cams, al, al.inliers / max(len(cams), 1)

    for attempt in range(mapper.attempts):
        t = time.perf_counter()
        rec, n_models = incremental_reconstruction(database, image_dir, work_dir / f"incremental_{attempt}", mapper,
                                                   seed + attempt, features.upscale)
        timings["reconstruction_s"] += time.perf_counter() - t
        sfm_from_cam, aligned, frac = aligned_to_robot(rec)
        log.info("incremental (seed %d): %d/%d images registered, %d points, %d model(s), %.0f%% alignment inliers",
                 seed + attempt, rec.num_reg_images(), len(frames), rec.num_points3D(), n_models, 100 * frac)
        if frac < mapper.min_inlier_fraction and mapper.reregister_outliers and aligned.outliers:
            t = time.perf_counter()
            again = reregister_images(rec, list(aligned.outliers), database, image_dir,
                                      work_dir / f"reregister_{attempt}", mapper, seed + attempt, features.upscale)
            timings["reconstruction_s"] += time.perf_counter() - t
            again_cams, again_aligned, again_frac = aligned_to_robot(again)
            log.info("re-registered the %d cameras that disagreed against the rest: %d/%d images registered, %d "
                     "points, %.0f%% alignment inliers (%d before)", len(aligned.outliers), again.num_reg_images(),
                     len(frames), again.num_points3D(), 100 * again_frac, aligned.inliers)
            if again_aligned.inliers > aligned.inliers:
                rec, sfm_from_cam, aligned, frac = again, again_cams, again_aligned, again_frac
        if best is None or aligned.inliers > best[3].inliers:
            best = (rec, n_models, sfm_from_cam, aligned)
        if frac >= mapper.min_inlier_fraction:
            break
        log.warning("only %.0f%% of the registered cameras agree with the robot poses%s", 100 * frac,
                    ": mapping again with the next seed" if attempt + 1 < mapper.attempts else "")
    assert best is not None
    rec, n_models, sfm_from_cam, aligned = best
    step("incremental mapping + alignment")
    transform_reconstruction(rec, aligned.robot_from_sfm)
    rescale_to_native(rec, features.upscale, K, image_size)
    return SfmResult(reconstruction=rec, mode="incremental", mode_reason=reason, robot_from_sfm=aligned.robot_from_sfm,
                     eef_from_cam=aligned.eef_from_cam, eef_from_cam_estimated=align_mount is None,
                     num_images=len(frames), registered_images=len(sfm_from_cam), alignment_inliers=aligned.inliers,
                     camera_center_rmse_m=aligned.camera_center_rmse_m, rotation_error_deg=aligned.rotation_error_deg,
                     matching=mstats, num_models=n_models, hand_eye=aligned.hand_eye,
                     keypoints_median=float(np.median(counts)), timings=timings, known_pose_attempt=fallback,
                     calibration_check=epi)


__all__ = ["KnownPoseAttempt", "SfmResult", "reconstruct"]
