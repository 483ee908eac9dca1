"""Stage `sfm`: reconstruct the scene from the demo frames with pycolmap, in the robot frame.

Reads `artifacts/demos.zarr`; writes `artifacts/sfm/`: `model/` (COLMAP binary model, robot frame, native
image resolution), `points.ply`, `alignment.json` (Sim(3) `robot_from_sfm`, its errors, the mode that ran
and why, the `eef_from_cam` downstream stages must use), `mask.png` (static pixels, white) and
`metrics.json`. A quality gate (registration rate, alignment RMSE) fails the stage, writing nothing, rather
than passing a bad frame downstream.

Lenses: SfM runs on undistorted images. When the demo store's camera distorts (an OpenCV radial-tangential or
fisheye model, `safeset.camera`), every frame (bilinear) and the static mask (nearest) are resampled into
`pipeline.camera.undistorted_pinhole(camera)`, the same-size pinhole whose pixels all lie inside the distorted
image, before feature extraction; feature extraction, known-pose triangulation, incremental mapping, the
calibration check, hand-eye and the alignment errors all run on that pinhole. COLMAP's own distortion models
would work too, but one pinhole makes every later step (the splat trains in the same one) model-agnostic. The
model's camera (`model/`) and `mask.png` are in that pinhole, which `metrics.json` records (`camera_model`: the
lens of the recording, `sfm_camera`: the pinhole's K and size); a pinhole recording runs as it is.

Time offsets: when it maps incrementally, the stage also measures the camera-robot time offset
(`pipeline.sfm.time_offset`: the model re-aligned with the robot poses resampled at each frame's time + offset,
up to `time_offset_max_s` either way; skipped with a warning when too few frames have robot poses that far around
them). An offset beyond `max_time_offset_s` that explains the poses clearly
better stops the stage with the numbers and the `demos.time_offset_s` that resamples the robot streams at the
frames' times (`pipeline.timing`); `metrics.json` records the measurement (`time_offset`).
"""

from __future__ import annotations

import logging
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from tqdm import tqdm

from pipeline.alignment import FILE_NAME as ALIGNMENT_FILE
from pipeline.camera import undistort_images, undistorted_pinhole
from pipeline.demo_store import DemoDataset, Episode, read_demo_store
from pipeline.io import atomic_output, write_json
from pipeline.masks import MaskConfig, resolve_mask, save_mask, undistort_mask
from pipeline.sfm import (
    Frames,
    SfmError,
    SfmOptions,
    SfmResult,
    camera_pose_errors,
    collect_frames,
    drop_stationary,
    reconstruct,
    write_points_ply,
)
from pipeline.sfm.align import check_alignment, observed_points
from pipeline.sfm.mapping import sfm_from_cam_poses
from pipeline.sfm.time_offset import PoseTrack, TimeOffset, offset_step, time_offset_search
from pipeline.sim3 import rotation_angle_deg
from safeset.camera import CameraModel
from safeset.conventions import invert_pose
from safeset.errors import ConfigError
from stages.common import main

log = logging.getLogger("safeset.sfm")


@dataclass
class SfmConfig(SfmOptions):
    """Reconstruct the demo scene with pycolmap and align it to the robot frame.

    The reconstruction's own options (mode, features, matching, mapper, alignment, threads, seed) are those
    of :class:`pipeline.sfm.SfmOptions`, which this extends with the stage's inputs, outputs and quality gate.
    """

    demos: Path = Path("artifacts/demos.zarr")
    """The demo store to read."""
    out_dir: Path = Path("artifacts/sfm")
    """Where model/, points.ply, alignment.json, mask.png and metrics.json go."""
    episodes: Literal["all", "train"] = "all"
    """Which episodes to reconstruct from: every one, or only the training split."""
    frame_stride: int = 1
    """Use every k-th frame of each episode (faster on long, dense demos)."""
    min_frame_motion_m: float = 0.002
    """Skip a frame whose eef pose is within this distance and `min_frame_motion_deg` of a frame already used (a
    robot holding still, demos ending at the same grasp): identical views add no parallax and make bundle
    adjustment singular. 0 and 0 keep every frame."""
    min_frame_motion_deg: float = 0.5
    """See `min_frame_motion_m`."""
    mask: MaskConfig = field(default_factory=MaskConfig)
    """Static-pixel mask (the gripper): no features are extracted there. Detected on, or given in, the frames as
    recorded; resampled with them into the undistorted pinhole when the lens distorts."""
    max_alignment_rmse_m: float = 0.01
    """Quality gate: fail above this camera-centre RMSE (m) after alignment: its absolute part (see
    `max_alignment_rmse_depth_fraction`)."""
    max_alignment_rmse_depth_fraction: float = 0.02
    """Quality gate: the RMSE limit is max(max_alignment_rmse_m, this x the median camera-to-scene depth), as
    SfM's camera positions are good to a fraction of the distance to what they see. 0 = the absolute limit only."""
    min_alignment_inlier_fraction: float = 0.8
    """Quality gate: fail when fewer registered cameras than this fraction are Sim(3) inliers (a deformed model)."""
    work_dir: str = ""
    """Keep the scratch folder (images, database, raw models) here for debugging; empty = a temporary folder."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.episodes not in ("all", "train"):
            raise ConfigError(f"sfm.episodes must be 'all' or 'train', got {self.episodes!r}")
        if self.frame_stride < 1:
            raise ConfigError(f"sfm.frame_stride must be >= 1, got {self.frame_stride}")
        if self.min_frame_motion_m < 0 or self.min_frame_motion_deg < 0:
            raise ConfigError(f"sfm.min_frame_motion_m and min_frame_motion_deg must be >= 0, got "
                              f"{self.min_frame_motion_m}, {self.min_frame_motion_deg}")
        if self.max_alignment_rmse_m <= 0:
            raise ConfigError(f"sfm.max_alignment_rmse_m must be positive, got {self.max_alignment_rmse_m}")
        if self.max_alignment_rmse_depth_fraction < 0:
            raise ConfigError(f"sfm.max_alignment_rmse_depth_fraction must be >= 0, got "
                              f"{self.max_alignment_rmse_depth_fraction}")
        if not 0.0 <= self.min_alignment_inlier_fraction <= 1.0:
            raise ConfigError(f"sfm.min_alignment_inlier_fraction must be in [0, 1], got "
                              f"{self.min_alignment_inlier_fraction}")
        self.demos, self.out_dir = Path(self.demos), Path(self.out_dir)


def quality_gate(res: SfmResult, cfg: SfmConfig, world_from_eef: dict[str, np.ndarray]) -> None:
    """Raise :class:`SfmError` saying what to try when the reconstruction is not good enough to pass on.

    ``world_from_eef``: image name -> [4, 4] eef pose of every frame reconstructed from.
    """
    rate = res.registration_rate
    if rate < cfg.min_registration_rate:
        what = ("images observe triangulated points" if res.mode == "known_poses" else "images registered")
        # Mapping without the mount needs views that share texture; with it, known_poses needs no registration.
        instead = ("; or give the camera mount (demos.camera.eef_from_cam, or a demos.camera.file such as "
                   "robosuite_demos' <out>.truth.json) and run sfm.mode known_poses, which triangulates from the "
                   "robot's poses and registers nothing" if res.mode == "incremental" else "")
        raise SfmError(
            f"quality gate: only {rate:.0%} of {res.num_images} {what} (min_registration_rate = "
            f"{cfg.min_registration_rate:.0%}, mode {res.mode}). Try: features.upscale higher or "
            "features.peak_threshold lower (more keypoints), matching.pose_prior_neighbors higher or "
            "matching.method=exhaustive (more pairs), mapper.abs_pose_min_num_inliers lower, a smaller "
            f"frame_stride; or check that the frames share texture (textureless or blank views cannot register)"
            f"{instead}")
    if res.mode == "incremental":
        # Inliers, RMSE (both scaled to the scene depth) and the hand-eye cross-check with OpenCV.
        model_from_cam = sfm_from_cam_poses(res.reconstruction)  # robot frame after the alignment
        robot_from_cam = {n: world_from_eef[n] @ res.eef_from_cam for n in model_from_cam}
        check_alignment(robot_from_cam, model_from_cam, res.hand_eye, cfg, max_rmse_m=cfg.max_alignment_rmse_m,
                        max_rmse_depth_fraction=cfg.max_alignment_rmse_depth_fraction,
                        min_inlier_fraction=cfg.min_alignment_inlier_fraction,
                        points=observed_points(res.reconstruction))


TIME_OFFSET_MIN_GAIN = 1.1
"""An offset beyond `max_time_offset_s` stops the stage only when the median camera-centre residual as recorded is at
least this factor above the one at the offset (a flat residual means the motion cannot tell)."""


def measure_time_offset(res: SfmResult, frames: Frames, episodes: list[Episode], cfg: SfmConfig,
                        eef_from_cam: np.ndarray | None) -> TimeOffset:
    """The camera-robot time offset on ``res``'s registered frames (:func:`time_offset_search`), each
    episode's full pose track resampled; grid step half the median frame period. ``eef_from_cam``: the mount
    used, or None when it was estimated (then re-estimated at every offset)."""
    tracks = {}
    for ep in episodes:
        tracks[ep.name] = PoseTrack.from_stamps(ep.timestamps, ep.world_from_eef)
    frame_times = {n: (episodes[e].name, float(episodes[e].timestamps[f]))
                   for n, e, f in zip(frames.names, frames.episode, frames.frame, strict=True)}
    return time_offset_search(sfm_from_cam_poses(res.reconstruction), frame_times, tracks, eef_from_cam, cfg,
                              max_offset_s=cfg.time_offset_max_s, step_s=offset_step(tracks, cfg.time_offset_max_s))


def time_offset_gate(offset: TimeOffset, cfg: SfmConfig, applied_s: float) -> None:
    """Raise :class:`SfmError` when the robot poses agree with the images clearly better at an offset beyond
    ``cfg.max_time_offset_s``; ``applied_s`` is the offset the demos stage already resampled with."""
    if abs(offset.offset_s) <= cfg.max_time_offset_s or offset.residual_at_zero_m < TIME_OFFSET_MIN_GAIN * offset.residual_m:
        return
    which = "lags" if offset.offset_s > 0 else "leads"
    raise SfmError(
        f"time offset: the registered cameras agree with the robot poses best {1000 * offset.offset_s:+.0f} ms from "
        f"their recorded times (median camera-centre residual {1000 * offset.residual_m:.2f} mm there, "
        f"{1000 * offset.residual_at_zero_m:.2f} mm as recorded, over {offset.frames} frames): the robot stream "
        f"{which} the camera by {1000 * abs(offset.offset_s):.0f} ms, which biases the mount and the alignment. Set "
        f"demos.time_offset_s to {applied_s + offset.offset_s:.3f} (now {applied_s:g}) so the demos stage resamples "
        f"the robot poses at the frames' times, or raise sfm.max_time_offset_s (now {cfg.max_time_offset_s:g}) to "
        "accept it" + (f"; the best offset is the end of the range searched: the true one may be larger (raise "
                       f"sfm.time_offset_max_s, now {offset.max_offset_s:g})" if offset.at_range_edge else ""))


def _ground_truth(ds: DemoDataset, res: SfmResult, names_poses: dict[str, np.ndarray]) -> dict[str, Any] | None:
    """Errors against the synthetic scene's true camera mount (None for other sources)."""
    syn = ds.extra.get("synthetic") if ds.source.get("kind") == "synthetic" else None
    if not syn or syn.get("cam_from_eef") is None:
        return None
    X_gt = invert_pose(np.asarray(syn["cam_from_eef"], np.float64))
    gt = {n: T @ X_gt for n, T in names_poses.items()}
    rmse, rot = camera_pose_errors(res.reconstruction, gt)
    X = res.eef_from_cam
    return {
        "eef_from_cam": X_gt,
        "eef_from_cam_translation_error_m": float(np.linalg.norm(X[:3, 3] - X_gt[:3, 3])),
        "eef_from_cam_rotation_error_deg": float(rotation_angle_deg(X[:3, :3], X_gt[:3, :3])),
        "camera_center_rmse_m": rmse,
        "rotation_error_deg": rot,
    }


def sfm_camera_record(pinhole: CameraModel) -> dict[str, Any]:
    """The pinhole SfM ran in (:class:`safeset.camera.CameraModel`), as ``metrics.json`` records it."""
    K = pinhole.K
    return {"model": pinhole.model, "fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]),
            "cy": float(K[1, 2]), "width": pinhole.width, "height": pinhole.height}


def run(cfg: SfmConfig) -> Path:
    """Reconstruct, align, gate, and write `cfg.out_dir` atomically."""
    t0 = time.perf_counter()
    ds = read_demo_store(cfg.demos)
    episodes = ds.episodes if cfg.episodes == "all" else [ds.episode(n) for n in ds.train]
    frames = collect_frames(episodes, cfg.frame_stride)
    # The mask uses every frame: the pauses do not change which pixels are static.
    mask = resolve_mask(cfg.mask, frames.images, ds.image_size)
    frames, skipped = drop_stationary(frames, cfg.min_frame_motion_m, cfg.min_frame_motion_deg)
    camera = ds.camera
    pinhole = undistorted_pinhole(camera)  # the camera itself when it does not distort
    if not camera.is_pinhole:
        frames.images = undistort_images(frames.images, camera, pinhole)
        mask = undistort_mask(mask, camera, pinhole)
        log.info("sfm: the %s lens (D=%s) is undistorted into a %dx%d pinhole, fx %.2f fy %.2f cx %.2f cy %.2f",
                 camera.model, list(camera.D), *pinhole.size, pinhole.K[0, 0], pinhole.K[1, 1], pinhole.K[0, 2],
                 pinhole.K[1, 2])
    log.info("sfm: %d frames from %d episodes (%d stationary skipped), %dx%d px, %.1f%% static pixels masked, "
             "eef_from_cam %s", len(frames), len(episodes), skipped, *ds.image_size, 100 * mask.mean(),
             "given" if ds.eef_from_cam is not None else "unknown")

    with tempfile.TemporaryDirectory(prefix="safeset-sfm-") as tmp_work:
        work = Path(cfg.work_dir) if cfg.work_dir else Path(tmp_work)
        work.mkdir(parents=True, exist_ok=True)
        with tqdm(total=3, desc="sfm", unit="step") as bar:

            def step(name: str) -> None:
                bar.set_postfix_str(f"{name} done")
                bar.update(1)

            res = reconstruct(frames, pinhole.K, pinhole.size, ds.eef_from_cam, work, cfg, mask=mask,
                              progress=step)
    log.info("sfm ran %s: %s", res.mode, res.mode_reason)
    offset = None
    if res.mode == "incremental" and cfg.time_offset_max_s > 0:
        try:
            offset = measure_time_offset(res, frames, episodes, cfg, None if res.eef_from_cam_estimated else
                                         res.eef_from_cam)
        except SfmError as exc:  # too short to tell: the alignment's own gates still apply
            log.warning("time offset not measured: %s", exc)
        if offset is not None:
            log.info("time offset: best %+.1f ms (median camera-centre residual %.2f mm; %.2f mm as recorded; %d "
                     "frames)", 1000 * offset.offset_s, 1000 * offset.residual_m, 1000 * offset.residual_at_zero_m,
                     offset.frames)
            time_offset_gate(offset, cfg, float(ds.extra.get("time_offset_s", 0.0)))
    quality_gate(res, cfg, dict(zip(frames.names, frames.world_from_eef, strict=True)))

    alignment = res.alignment(ds.eef_from_cam, _ground_truth(ds, res, dict(zip(frames.names, frames.world_from_eef,
                                                                                strict=True))))
    metrics = {
        "registration_rate": round(res.registration_rate, 4),
        "mean_reprojection_error_px": round(res.mean_reprojection_error_px, 4),
        "points3d": res.points3d,
        "alignment_rmse_m": round(res.camera_center_rmse_m, 6),
        "rotation_error_deg": round(res.rotation_error_deg, 4),
        "alignment_inliers": res.alignment_inliers,
        "matching_pairs": res.matching.pairs,
        "verified_pairs": res.matching.verified_pairs,
        "images": res.num_images,
        "frames_skipped": skipped,
        "registered_images": res.registered_images,
        "keypoints_median": res.keypoints_median,
        "mode": res.mode,
        "eef_from_cam_estimated": res.eef_from_cam_estimated,
        **({} if res.hand_eye is None or res.hand_eye.cv2_max_rotation_diff_deg is None else
           {"handeye_cv2_rotation_diff_deg": round(res.hand_eye.cv2_max_rotation_diff_deg, 4)}),
        "camera_model": camera.model,
        "undistorted": not camera.is_pinhole,
        "sfm_camera": sfm_camera_record(pinhole),
        **({} if offset is None else {"time_offset": offset.to_dict()}),
        "wall_time_s": 0.0,
    }
    with atomic_output(cfg.out_dir) as tmp:
        tmp.mkdir()
        (tmp / "model").mkdir()
        res.reconstruction.write_binary(str(tmp / "model"))
        write_points_ply(res.reconstruction, tmp / "points.ply")
        save_mask(tmp / "mask.png", mask)
        alignment.save(tmp / ALIGNMENT_FILE)
        metrics["wall_time_s"] = round(time.perf_counter() - t0, 2)
        write_json(tmp / "metrics.json", metrics)
    log.info("sfm %s: %.0f%% registered, %d points, %.2f px, alignment RMSE %.2f mm, %.2f deg, %.1f s", res.mode,
             100 * res.registration_rate, res.points3d, res.mean_reprojection_error_px,
             1000 * res.camera_center_rmse_m, res.rotation_error_deg, metrics["wall_time_s"])
    return cfg.out_dir


if __name__ == "__main__":
    main(run, SfmConfig, "sfm", __doc__.splitlines()[0])
