"""The model's Sim(3) ``robot_from_sfm`` to the robot frame, with the mount estimated by hand-eye when unknown.

Convention: ``robot_from_sfm`` maps SfM coordinates ``x`` to ``scale * rotation @ x + translation``; the
robot-frame camera poses are ``world_from_eef @ eef_from_cam``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.sfm.errors import SfmError
from pipeline.sfm.options import SfmOptions
from pipeline.sim3 import (
    HandEyeResult,
    Sim3,
    estimate_sim3_robust,
    hand_eye_scaled,
    refine_hand_eye,
    rotation_angle_deg,
)


@dataclass(kw_only=True)
class RobotAlignment:
    """What :func:`align_to_robot` found; the errors are over the alignment inliers."""

    robot_from_sfm: Sim3
    eef_from_cam: np.ndarray  # [4, 4] the mount used (given, or the hand-eye estimate)
    inliers: int  # registered cameras within the RANSAC threshold
    hand_eye: HandEyeResult | None  # None when the mount was given
    camera_center_rmse_m: float
    rotation_error_deg: float


def _alignment_errors(robot_from_cam: dict[str, np.ndarray], sfm_from_cam: dict[str, np.ndarray], S: Sim3,
                      names: list[str]) -> tuple[float, float]:
    a = np.stack([robot_from_cam[n] for n in names])
    b = S.transform_pose(np.stack([sfm_from_cam[n] for n in names]))
    rmse = float(np.sqrt(np.mean(np.sum((a[:, :3, 3] - b[:, :3, 3]) ** 2, axis=1))))
    return rmse, float(np.mean(rotation_angle_deg(a[:, :3, :3], b[:, :3, :3])))


def align_to_robot(sfm_from_cam: dict[str, np.ndarray], world_from_eef: dict[str, np.ndarray],
                   eef_from_cam: np.ndarray | None, options: SfmOptions) -> RobotAlignment:
    """``robot_from_sfm`` (robust Sim(3) on camera centres), estimating ``eef_from_cam`` first when unknown.

    With ``options.refine_alignment``, the centre fit is refined on the inliers' full poses (centres and
    orientations, :func:`pipeline.sim3.refine_hand_eye`), jointly with the mount when it is estimated.

    Args:
        sfm_from_cam: image name -> [4, 4] registered camera pose in the SfM frame.
        world_from_eef: image name -> [4, 4] robot eef pose.
        eef_from_cam: [4, 4] the mount to use, or None to estimate it by hand-eye.
        options: ``sim3_max_error_m``, ``seed``, ``handeye_pairs``, ``handeye_min_rotation_deg`` and
            ``refine_alignment`` are used.

    Raises:
        SfmError: fewer than 3 registered images, or hand-eye failed.
    """
    max_error_m, seed, refine = options.sim3_max_error_m, options.seed, options.refine_alignment
    handeye_pairs, handeye_min_rotation_deg = options.handeye_pairs, options.handeye_min_rotation_deg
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
    return RobotAlignment(robot_from_sfm=S, eef_from_cam=X, inliers=int(inl.sum()), hand_eye=he,
                          camera_center_rmse_m=rmse, rotation_error_deg=rot)


__all__ = ["RobotAlignment", "align_to_robot"]
