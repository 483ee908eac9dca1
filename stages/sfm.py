"""Stage `sfm`: reconstruct the scene from the demo frames with pycolmap, in the robot frame.

Reads `artifacts/demos.zarr`; writes `artifacts/sfm/`: `model/` (COLMAP binary model, robot frame, native
image resolution), `points.ply`, `alignment.json` (Sim(3) `robot_from_sfm`, its errors, the mode that ran
and why, the `eef_from_cam` downstream stages must use), `mask.png` (static pixels, white) and
`metrics.json`. A quality gate (registration rate, alignment RMSE) fails the stage, writing nothing, rather
than passing a bad frame downstream.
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

from pipeline.demo_store import DemoDataset, read_demo_store
from pipeline.io import atomic_output, write_json
from pipeline.masks import MaskConfig, resolve_mask, save_mask
from pipeline.sfm import (
    MODES,
    FeatureOptions,
    MapperOptions,
    MatchingOptions,
    SfmError,
    SfmResult,
    camera_pose_errors,
    collect_frames,
    drop_stationary,
    reconstruct,
    write_points_ply,
)
from pipeline.sim3 import rotation_angle_deg
from safeset.conventions import invert_pose
from safeset.errors import ConfigError
from stages.common import main

log = logging.getLogger("safeset.sfm")


@dataclass
class SfmConfig:
    """Reconstruct the demo scene with pycolmap and align it to the robot frame."""

    demos: Path = Path("artifacts/demos.zarr")
    """The demo store to read."""
    out_dir: Path = Path("artifacts/sfm")
    """Where model/, points.ply, alignment.json, mask.png and metrics.json go."""
    mode: Literal["auto", "incremental", "known_poses"] = "auto"
    """`incremental`: SfM, then a robust Sim(3) to the robot-frame camera centres (hand-eye first when
    eef_from_cam is unknown); `known_poses`: cameras fixed at world_from_eef @ eef_from_cam, triangulation
    only; `auto`: known poses when the calibration is given, trusted and consistent with the images, else
    incremental."""
    trust_calibration: bool = True
    """`auto` may use the demo store's eef_from_cam as exact (known-pose triangulation). False: `auto` maps
    incrementally and estimates the mount by hand-eye, reporting how far it is from the given one."""
    auto_max_epipolar_ratio: float = 2.0
    """`auto` distrusts the calibration (and maps incrementally, estimating the mount by hand-eye) when the
    robot-frame poses leave the verified matches further from their epipolar lines than this factor times
    the match noise (each pair's own geometry), measured on pairs that rotate >= 10 deg."""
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
    """Static-pixel mask (the gripper): no features are extracted there."""
    features: FeatureOptions = field(default_factory=FeatureOptions)
    """SIFT extraction."""
    matching: MatchingOptions = field(default_factory=MatchingOptions)
    """Pair selection and verification."""
    mapper: MapperOptions = field(default_factory=MapperOptions)
    """Incremental mapping and triangulation."""
    sim3_max_error_m: float = 0.01
    """RANSAC inlier threshold of the camera-centre Sim(3), in metres."""
    refine_alignment: bool = True
    """Refine the camera-centre Sim(3) (and the hand-eye estimate) on full camera poses, orientations included."""
    handeye_pairs: int = 3000
    """Hand-eye: motion pairs drawn at most."""
    handeye_min_rotation_deg: float = 5.0
    """Hand-eye: motion pairs rotating less than this are skipped (they carry no mount information)."""
    min_registration_rate: float = 0.9
    """Quality gate: fail below this fraction of images registered (incremental) or observing points (known poses)."""
    max_alignment_rmse_m: float = 0.01
    """Quality gate: fail above this camera-centre RMSE (m) after alignment."""
    min_alignment_inlier_fraction: float = 0.8
    """Quality gate: fail when fewer registered cameras than this fraction are Sim(3) inliers (a deformed model)."""
    num_threads: int = -1
    """Threads of feature extraction and geometric verification (-1 = all cores); the artifacts do not depend
    on it. matching.num_threads and mapper.num_threads set those of matching and mapping (1: reproducible)."""
    seed: int = 0
    """Seed of RANSAC and mapping."""
    work_dir: str = ""
    """Keep the scratch folder (images, database, raw models) here for debugging; empty = a temporary folder."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"sfm.mode must be one of {list(MODES)}, got {self.mode!r}")
        if self.episodes not in ("all", "train"):
            raise ConfigError(f"sfm.episodes must be 'all' or 'train', got {self.episodes!r}")
        if self.frame_stride < 1:
            raise ConfigError(f"sfm.frame_stride must be >= 1, got {self.frame_stride}")
        if self.min_frame_motion_m < 0 or self.min_frame_motion_deg < 0:
            raise ConfigError(f"sfm.min_frame_motion_m and min_frame_motion_deg must be >= 0, got "
                              f"{self.min_frame_motion_m}, {self.min_frame_motion_deg}")
        if not 0.0 <= self.min_registration_rate <= 1.0:
            raise ConfigError(f"sfm.min_registration_rate must be in [0, 1], got {self.min_registration_rate}")
        if self.max_alignment_rmse_m <= 0 or self.sim3_max_error_m <= 0:
            raise ConfigError(f"sfm.max_alignment_rmse_m and sim3_max_error_m must be positive, got "
                              f"{self.max_alignment_rmse_m}, {self.sim3_max_error_m}")
        if not 0.0 <= self.min_alignment_inlier_fraction <= 1.0:
            raise ConfigError(f"sfm.min_alignment_inlier_fraction must be in [0, 1], got "
                              f"{self.min_alignment_inlier_fraction}")
        self.demos, self.out_dir = Path(self.demos), Path(self.out_dir)


def quality_gate(res: SfmResult, cfg: SfmConfig) -> None:
    """Raise :class:`SfmError` saying what to try when the reconstruction is not good enough to pass on."""
    rate = res.registration_rate
    if rate < cfg.min_registration_rate:
        what = ("images observe triangulated points" if res.mode == "known_poses" else "images registered")
        raise SfmError(
            f"quality gate: only {rate:.0%} of {res.num_images} {what} (min_registration_rate = "
            f"{cfg.min_registration_rate:.0%}, mode {res.mode}). Try: features.upscale higher or "
            "features.peak_threshold lower (more keypoints), matching.pose_prior_neighbors higher or "
            "matching.method=exhaustive (more pairs), mapper.abs_pose_min_num_inliers lower, a smaller "
            "frame_stride; or check that the frames share texture (textureless or blank views cannot register)")
    if res.mode == "incremental":
        frac = res.alignment_inliers / max(res.registered_images, 1)
        if frac < cfg.min_alignment_inlier_fraction:
            raise SfmError(
                f"quality gate: only {frac:.0%} of the registered cameras agree with the robot poses within "
                f"{cfg.sim3_max_error_m} m (min_alignment_inlier_fraction = {cfg.min_alignment_inlier_fraction:.0%}): "
                "the model is deformed or the poses are not the camera's. Try: mapper.attempts higher, "
                "mapper.init_min_num_inliers higher, more demos with wider baselines; check eef_from_cam and the "
                "pose/image synchronisation")
        if res.camera_center_rmse_m > cfg.max_alignment_rmse_m:
            raise SfmError(
                f"quality gate: camera-centre RMSE after alignment is {res.camera_center_rmse_m * 1000:.1f} mm "
                f"(max_alignment_rmse_m = {cfg.max_alignment_rmse_m * 1000:.1f} mm). Try: features.upscale higher, "
                "a mask that hides the gripper (mask.threshold, mask.dilate_px), more overlapping demos; if the "
                "calibration is known, check it or use mode=known_poses")


def _vs_given(estimate: np.ndarray, given: np.ndarray | None) -> dict[str, float]:
    """How far the hand-eye estimate is from a given (distrusted) calibration."""
    if given is None:
        return {}
    return {"given_translation_difference_m": float(np.linalg.norm(estimate[:3, 3] - given[:3, 3])),
            "given_rotation_difference_deg": float(rotation_angle_deg(estimate[:3, :3], given[:3, :3]))}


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


def run(cfg: SfmConfig) -> Path:
    """Reconstruct, align, gate, and write `cfg.out_dir` atomically."""
    t0 = time.perf_counter()
    ds = read_demo_store(cfg.demos)
    episodes = ds.episodes if cfg.episodes == "all" else [ds.episode(n) for n in ds.train]
    frames = collect_frames(episodes, cfg.frame_stride)
    # The mask uses every frame: the pauses do not change which pixels are static.
    mask = resolve_mask(cfg.mask, frames.images, ds.image_size)
    frames, skipped = drop_stationary(frames, cfg.min_frame_motion_m, cfg.min_frame_motion_deg)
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

            res = reconstruct(
                frames, ds.K, ds.image_size, ds.eef_from_cam, work, mode=cfg.mode, mask=mask, features=cfg.features,
                matching=cfg.matching, mapper=cfg.mapper, trust_calibration=cfg.trust_calibration,
                auto_max_epipolar_ratio=cfg.auto_max_epipolar_ratio,
                auto_min_registration_rate=cfg.min_registration_rate, sim3_max_error_m=cfg.sim3_max_error_m,
                refine_alignment=cfg.refine_alignment, handeye_pairs=cfg.handeye_pairs,
                handeye_min_rotation_deg=cfg.handeye_min_rotation_deg, num_threads=cfg.num_threads, seed=cfg.seed,
                progress=step)
    log.info("sfm ran %s: %s", res.mode, res.mode_reason)
    quality_gate(res, cfg)

    S = res.robot_from_sfm
    alignment = {
        "mode": res.mode,
        "mode_reason": res.mode_reason,
        "scale": S.scale,
        "rotation": np.asarray(S.rotation),
        "translation": np.asarray(S.translation),
        "robot_from_sfm": S.matrix,
        "inliers": res.alignment_inliers,
        "registered_images": res.registered_images,
        "images": res.num_images,
        "camera_center_rmse_m": res.camera_center_rmse_m,
        "rotation_error_deg": res.rotation_error_deg,
        "eef_from_cam": res.eef_from_cam,
        "eef_from_cam_estimated": res.eef_from_cam_estimated,
        "eef_from_cam_given": ds.eef_from_cam,
        "hand_eye": None if res.hand_eye is None else {
            "rotation_residual_deg": res.hand_eye.rotation_residual_deg,
            "translation_residual_m": res.hand_eye.translation_residual_m,
            "scale_m_per_sfm_unit": res.hand_eye.scale,
            "motion_pairs": res.hand_eye.num_pairs,
            "inlier_motion_pairs": res.hand_eye.num_inlier_pairs,
            **_vs_given(res.eef_from_cam, ds.eef_from_cam),
        },
        "known_pose_attempt": res.fallback,
        "calibration_check": None if res.calibration_check is None else {
            "epipolar_error_px": res.calibration_check.robot_px,
            "match_noise_px": res.calibration_check.own_px,
            "ratio": res.calibration_check.ratio,
            "pairs": res.calibration_check.pairs,
        },
        "convention": "robot_from_sfm maps SfM coordinates x to scale * rotation @ x + translation (4x4 "
                      "[[s R, t], [0, 1]]); the model in model/ is already in the robot frame",
        "ground_truth": _ground_truth(ds, res, dict(zip(frames.names, frames.world_from_eef, strict=True))),
    }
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
        "wall_time_s": 0.0,
    }
    with atomic_output(cfg.out_dir) as tmp:
        tmp.mkdir()
        (tmp / "model").mkdir()
        res.reconstruction.write_binary(str(tmp / "model"))
        write_points_ply(res.reconstruction, tmp / "points.ply")
        save_mask(tmp / "mask.png", mask)
        write_json(tmp / "alignment.json", alignment)
        metrics["wall_time_s"] = round(time.perf_counter() - t0, 2)
        write_json(tmp / "metrics.json", metrics)
    log.info("sfm %s: %.0f%% registered, %d points, %.2f px, alignment RMSE %.2f mm, %.2f deg, %.1f s", res.mode,
             100 * res.registration_rate, res.points3d, res.mean_reprojection_error_px,
             1000 * res.camera_center_rmse_m, res.rotation_error_deg, metrics["wall_time_s"])
    return cfg.out_dir


if __name__ == "__main__":
    main(run, SfmConfig, "sfm", __doc__.splitlines()[0])
