"""The model's Sim(3) ``robot_from_sfm`` to the robot frame, with the mount estimated by hand-eye when unknown.

Convention: ``robot_from_sfm`` maps SfM coordinates ``x`` to ``scale * rotation @ x + translation``; the
robot-frame camera poses are ``world_from_eef @ eef_from_cam``.

How far a registered camera may sit from its robot pose scales with the scene: SfM places a camera to a
fraction of its distance to what it sees, so the inlier threshold and the RMSE gate are
``max(absolute, depth_fraction x median camera-to-scene depth)``. The depth is that of the point the optical
axes converge on, the smaller of the robot-frame cameras' and the aligned model's (:func:`gate_depth_m`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.sfm.errors import SfmError
from pipeline.sfm.options import SfmOptions
from pipeline.sim3 import (
    HandEyeResult,
    HandEyeScaleError,
    Sim3,
    cross_check_hand_eye_rotation,
    estimate_sim3_robust,
    hand_eye_from_centres,
    hand_eye_scaled,
    refine_hand_eye,
    rotation_angle_deg,
)
from safeset.conventions import so3_log

MIN_AXIS_SPREAD = 0.01
"""Smallest eigenvalue of the optical axes' mean ``I - d d^T`` for a convergence point (about 6 deg of spread)."""
REFINE_ROUNDS = 3
"""Refine on the inliers, re-select them, refine again while they change, at most this many times."""


@dataclass(kw_only=True)
class RobotAlignment:
    """What :func:`align_to_robot` found; the errors are over the alignment inliers."""

    robot_from_sfm: Sim3
    eef_from_cam: np.ndarray  # [4, 4] the mount used (given, or the hand-eye estimate)
    inliers: int  # registered cameras within the inlier threshold
    hand_eye: HandEyeResult | None  # None when the mount was given
    camera_center_rmse_m: float
    rotation_error_deg: float
    scene_depth_m: float | None = None  # median camera-to-scene depth (None: the optical axes do not converge)
    inlier_threshold_m: float = 0.0  # the scene-scaled inlier threshold the inliers are counted with
    outliers: tuple[str, ...] = ()  # the registered cameras outside it, by name


@dataclass(frozen=True)
class AlignmentCheck:
    """The numbers :func:`check_alignment` gated on."""

    registered: int
    inliers: int
    inlier_fraction: float
    camera_center_rmse_m: float  # over the inliers
    scene_depth_m: float | None
    inlier_threshold_m: float
    max_rmse_m: float
    cv2_rotation_diff_deg: float | None  # None: the mount was given, or OpenCV gave no answer


def scene_depth_m(world_from_cam: np.ndarray) -> float | None:  # [N, 4, 4]
    """Median distance along the optical axis from the cameras to the point their axes converge on.

    Eye-in-hand frames look at the task (a calibration target, the goal object): the least-squares point
    nearest every optical axis stands for the scene, and its depth in each camera is what SfM's position
    errors scale with. Cameras whose axis passes far from it (over 3x the median) are dropped once.

    Returns:
        The depth in the poses' units, or None when the axes are (nearly) parallel (a spread under
        :data:`MIN_AXIS_SPREAD`) or the point lies behind most cameras.
    """
    T = np.asarray(world_from_cam, np.float64)
    c, d = T[:, :3, 3], T[:, :3, 2]
    keep = np.ones(len(T), bool)
    for _ in range(2):
        if keep.sum() < 3:
            return None
        P = np.eye(3) - d[keep, :, None] * d[keep, None, :]  # projections off each axis
        M = P.mean(0)
        if np.linalg.eigvalsh(M)[0] < MIN_AXIS_SPREAD:
            return None
        p = np.linalg.solve(M, (P @ c[keep, :, None]).mean(0)[:, 0])
        off = p - c
        miss = np.linalg.norm(off - (off * d).sum(1, keepdims=True) * d, axis=1)
        new = miss <= 3.0 * np.median(miss[keep]) + 1e-12
        if np.array_equal(new, keep):
            break
        keep = new
    depth = float(np.median((off * d).sum(1)[keep]))
    return depth if depth > 0 else None


def observed_depth_m(world_from_cam: dict[str, np.ndarray], points: dict[str, np.ndarray]) -> float | None:
    """Median over images of the median depth (along the optical axis) of the 3D points each image observes.

    Args:
        world_from_cam: image name -> [4, 4] camera pose.
        points: image name -> [M, 3] the points it observes, in the same frame (:func:`observed_points`).
    """
    per = []
    for name, P in points.items():
        if name not in world_from_cam or len(P) == 0:
            continue
        T = world_from_cam[name]
        z = (np.asarray(P, np.float64) - T[:3, 3]) @ T[:3, 2]
        if (z > 0).any():
            per.append(float(np.median(z[z > 0])))
    return float(np.median(per)) if per else None


def observed_points(rec: Any) -> dict[str, np.ndarray]:
    """Registered image name -> [M, 3] the 3D points of ``rec`` (a ``pycolmap.Reconstruction``) it observes."""
    xyz = {pid: np.asarray(pt.xyz, np.float64) for pid, pt in rec.points3D.items()}
    out = {}
    for im in rec.images.values():
        if im.has_pose:
            ids = [p.point3D_id for p in im.get_observation_points2D()]
            out[im.name] = np.array([xyz[i] for i in ids if i in xyz], np.float64).reshape(-1, 3)
    return out


def gate_depth_m(robot_from_cam: np.ndarray, model_from_cam: np.ndarray,
                 points_depth_m: float | None = None) -> float | None:  # [N, 4, 4] each
    """The depth the gates scale with: the smallest of the robot-frame and the aligned model's
    :func:`scene_depth_m` and, when given, the model's :func:`observed_depth_m`.

    The robot poses carry no registration outliers, but their orientations include an estimated mount; axes
    that barely converge put their point far off; a wrong mount or alignment could push one estimate far
    away, not (consistently) all, so the smallest keeps a bad alignment from loosening its own gate.
    """
    cands = (scene_depth_m(robot_from_cam), scene_depth_m(model_from_cam), points_depth_m)
    depths = [d for d in cands if d is not None]
    return min(depths) if depths else None


def inlier_threshold_m(depth_m: float | None, options: SfmOptions) -> float:
    """``max(sim3_max_error_m, sim3_max_error_depth_fraction x depth)`` (the absolute part when no depth)."""
    if depth_m is None:
        return float(options.sim3_max_error_m)
    return float(max(options.sim3_max_error_m, options.sim3_max_error_depth_fraction * depth_m))


def _centre_errors(robot: np.ndarray, Tc: np.ndarray, S: Sim3) -> np.ndarray:  # [N]
    return np.linalg.norm(S.apply(Tc[:, :3, 3]) - robot[:, :3, 3], axis=1)


def _max_frames(pairs: int) -> int:
    # OpenCV forms every pair of the frames it gets: as many frames as give the hand-eye's pair budget.
    return max(3, int(np.ceil((1 + np.sqrt(1 + 8 * pairs)) / 2)))


def _alignment_errors(robot_from_cam: dict[str, np.ndarray], sfm_from_cam: dict[str, np.ndarray], S: Sim3,
                      names: list[str]) -> tuple[float, float]:
    a = np.stack([robot_from_cam[n] for n in names])
    b = S.transform_pose(np.stack([sfm_from_cam[n] for n in names]))
    rmse = float(np.sqrt(np.mean(np.sum((a[:, :3, 3] - b[:, :3, 3]) ** 2, axis=1))))
    return rmse, float(np.mean(rotation_angle_deg(a[:, :3, :3], b[:, :3, :3])))


def _start_from_centres(Te: np.ndarray, Tc: np.ndarray, exc: HandEyeScaleError, max_error_m: float,
                        seed: int) -> tuple[np.ndarray, HandEyeResult]:
    """The fallback when the motion pairs give a non-positive scale: positions first, then the full refinement."""
    spread = float(np.sqrt(np.mean(np.sum((Te[:, :3, 3] - Te[:, :3, 3].mean(0)) ** 2, axis=1))))
    # The unknown lever arm moves the centres off the eef positions: a loose threshold for this start only.
    loose = max(max_error_m, 0.3 * spread)
    try:
        X0, S0, inl0 = hand_eye_from_centres(Te, Tc, loose, seed=seed)
    except ValueError as exc2:
        raise SfmError(f"hand-eye calibration failed: {exc}. A start from the camera centres failed too: "
                       f"{exc2}") from exc
    X, S = refine_hand_eye(Te[inl0], Tc[inl0], X0, S0, refine_mount=True)
    he = HandEyeResult(X, S.scale, float("nan"), float("nan"), 0, 0, init="camera_centres",
                       note=f"{exc}; the alignment started from the camera centres instead")
    return X, he


def align_to_robot(sfm_from_cam: dict[str, np.ndarray], world_from_eef: dict[str, np.ndarray],
                   eef_from_cam: np.ndarray | None, options: SfmOptions) -> RobotAlignment:
    """``robot_from_sfm`` (robust Sim(3) on camera centres), estimating ``eef_from_cam`` first when unknown.

    The inlier threshold is :func:`inlier_threshold_m` of the robot-frame cameras' :func:`scene_depth_m` (then,
    once a fit exists, of :func:`gate_depth_m`, as :func:`check_alignment` uses).
    With ``options.refine_alignment``, the centre fit is refined on the inliers' full poses (centres and
    orientations, :func:`pipeline.sim3.refine_hand_eye`), jointly with the mount when it is estimated, and
    the inliers re-selected, until they no longer change (:data:`REFINE_ROUNDS` at most). When the motion-pair
    hand-eye gives a non-positive scale, the mount starts from the camera centres instead
    (:func:`pipeline.sim3.hand_eye_from_centres`; ``hand_eye.init`` and ``hand_eye.note`` say so). The
    estimated mount's rotation is cross-checked with ``cv2.calibrateHandEye`` on the inlier frames
    (``hand_eye.cv2_rotation_diff_deg``; :func:`check_alignment` gates on it).

    Args:
        sfm_from_cam: image name -> [4, 4] registered camera pose in the SfM frame.
        world_from_eef: image name -> [4, 4] robot eef pose.
        eef_from_cam: [4, 4] the mount to use, or None to estimate it by hand-eye.
        options: ``sim3_max_error_m``, ``sim3_max_error_depth_fraction``, ``seed``, ``handeye_pairs``,
            ``handeye_min_rotation_deg`` and ``refine_alignment`` are used.

    Raises:
        SfmError: fewer than 3 registered images, or hand-eye failed.
    """
    seed, refine = options.seed, options.refine_alignment
    names = sorted(sfm_from_cam)
    if len(names) < 3:
        raise SfmError(f"only {len(names)} images registered: at least 3 are needed to align to the robot frame")
    Te = np.stack([world_from_eef[n] for n in names])
    Tc = np.stack([sfm_from_cam[n] for n in names])
    he = None
    X = eef_from_cam
    if X is None:
        try:
            he = hand_eye_scaled(Te, Tc, max_pairs=options.handeye_pairs,
                                 min_rotation_deg=options.handeye_min_rotation_deg, seed=seed)
            X = he.eef_from_cam
        except HandEyeScaleError as exc:
            X, he = _start_from_centres(Te, Tc, exc, options.sim3_max_error_m, seed)
        except ValueError as exc:
            raise SfmError(f"hand-eye calibration failed: {exc}; give demos.camera.eef_from_cam instead") from exc
    robot = Te @ X
    depth = scene_depth_m(robot)
    thr = inlier_threshold_m(depth, options)
    try:
        fit = estimate_sim3_robust(Tc[:, :3, 3], robot[:, :3, 3], thr, seed=seed)
    except ValueError as exc:
        raise SfmError(f"no Sim(3) from the SfM to the robot camera centres: {exc} (scene depth "
                       f"{'unknown' if depth is None else f'{depth:.2f} m'}){_note(he)}") from exc
    S, inl = fit.sim3, fit.inliers
    if refine:
        # RANSAC on centres finds the inliers; orientations then pin down the rotation (and, with hand-eye,
        # the absolute form on the inliers is tighter than the motion-pair solve, so more cameras may agree).
        for _ in range(REFINE_ROUNDS):
            X, S = refine_hand_eye(Te[inl], Tc[inl], X, S, refine_mount=he is not None)
            robot = Te @ X
            depth = gate_depth_m(robot, S.transform_pose(Tc))
            thr = inlier_threshold_m(depth, options)
            new = _centre_errors(robot, Tc, S) < thr
            if new.sum() < 3 or np.array_equal(new, inl):
                break
            inl = new
    else:
        depth = gate_depth_m(robot, S.transform_pose(Tc))
        thr = inlier_threshold_m(depth, options)
        new = _centre_errors(robot, Tc, S) < thr
        if new.sum() >= 3:
            inl = new
    if he is not None:
        rots, diffs = cross_check_hand_eye_rotation(Te[inl], Tc[inl], X, max_frames=_max_frames(options.handeye_pairs))
        inl_rot = rotation_angle_deg(robot[:, :3, :3], S.transform_pose(Tc)[:, :3, :3])
        he = HandEyeResult(X, S.scale, float(np.sqrt(np.mean(inl_rot[inl] ** 2))),
                           float(np.sqrt(np.mean(np.sum((robot[inl, :3, 3] - S.apply(Tc[inl, :3, 3])) ** 2, 1)))),
                           he.num_pairs, he.num_inlier_pairs, init=he.init, note=he.note, cv2_rotations=rots,
                           cv2_rotation_diff_deg=diffs)
    robot_d = dict(zip(names, robot, strict=True))
    in_names = [n for n, k in zip(names, inl, strict=True) if k]
    rmse, rot = _alignment_errors(robot_d, sfm_from_cam, S, in_names)
    return RobotAlignment(robot_from_sfm=S, eef_from_cam=X, inliers=int(inl.sum()), hand_eye=he,
                          camera_center_rmse_m=rmse, rotation_error_deg=rot, scene_depth_m=depth,
                          inlier_threshold_m=thr, outliers=tuple(n for n, k in zip(names, inl, strict=True) if not k))


def _note(he: HandEyeResult | None) -> str:
    return f". Hand-eye: {he.note}" if he is not None and he.note else ""


def _rotvec_deg(R: np.ndarray) -> str:
    return "[" + ", ".join(f"{v:.2f}" for v in np.degrees(so3_log(np.asarray(R)))) + "]"


def _depth_words(depth: float | None, fraction: float, name: str) -> str:
    if depth is None:
        return f"{name} does not apply: the optical axes do not converge on a scene point"
    return f"{name} {fraction:g} x median camera-to-scene depth {depth:.2f} m = {fraction * depth * 1000:.1f} mm"


def check_alignment(robot_from_cam: dict[str, np.ndarray], model_from_cam: dict[str, np.ndarray],
                    hand_eye: HandEyeResult | None, options: SfmOptions, *, max_rmse_m: float,
                    max_rmse_depth_fraction: float, min_inlier_fraction: float,
                    points: dict[str, np.ndarray] | None = None) -> AlignmentCheck:
    """The alignment's quality gate, scaled to the scene; raise :class:`SfmError` naming the numbers and the knob.

    A registered camera is an inlier when its centre is within :func:`inlier_threshold_m` of its robot pose;
    the gate fails when fewer than ``min_inlier_fraction`` are, when their centre RMSE exceeds
    ``max(max_rmse_m, max_rmse_depth_fraction x depth)``, or when an estimated mount's rotation is further than
    ``options.handeye_max_cv2_rotation_diff_deg`` from OpenCV's.

    Args:
        robot_from_cam: image name -> [4, 4] the registered images' robot-frame poses (``world_from_eef @
            eef_from_cam``).
        model_from_cam: image name -> [4, 4] the same images' poses in the aligned model (robot frame).
        hand_eye: the hand-eye estimate, or None when the mount was given.
        options: ``sim3_max_error_m``, ``sim3_max_error_depth_fraction`` and
            ``handeye_max_cv2_rotation_diff_deg`` are used.
        max_rmse_m, max_rmse_depth_fraction: the RMSE gate's absolute and depth-relative parts.
        min_inlier_fraction: the inlier gate.
        points: image name -> [M, 3] the model points it observes (robot frame, :func:`observed_points`): their
            depth joins :func:`gate_depth_m` (the gate then may be stricter than the alignment's own inliers).

    Returns:
        The numbers gated on, when every gate passes.
    """
    names = sorted(model_from_cam)
    robot = np.stack([robot_from_cam[n] for n in names])
    model = np.stack([model_from_cam[n] for n in names])
    depth = gate_depth_m(robot, model, None if points is None else observed_depth_m(model_from_cam, points))
    thr = inlier_threshold_m(depth, options)
    err = np.linalg.norm(model[:, :3, 3] - robot[:, :3, 3], axis=1)
    inl = err < thr
    n, k = len(names), int(inl.sum())
    frac = k / max(n, 1)
    note = _note(hand_eye)
    if frac < min_inlier_fraction:
        out = err[~inl]
        raise SfmError(
            f"quality gate: only {frac:.0%} ({k} of {n}) of the registered cameras agree with the robot poses within "
            f"{thr * 1000:.1f} mm, the larger of sim3_max_error_m {options.sim3_max_error_m * 1000:.1f} mm and "
            f"{_depth_words(depth, options.sim3_max_error_depth_fraction, 'sim3_max_error_depth_fraction')} "
            f"(min_alignment_inlier_fraction = {min_inlier_fraction:.0%}); the others are "
            f"{np.median(out) * 1000:.1f} mm off (median; largest {out.max() * 1000:.1f} mm): the model is deformed "
            "or the poses are not the camera's. Try: mapper.attempts higher, mapper.init_min_num_inliers higher, "
            "more demos with wider baselines; check eef_from_cam and the pose/image synchronisation. If the robot "
            "poses are only good to that, raise sim3_max_error_depth_fraction or sim3_max_error_m, or lower "
            f"min_alignment_inlier_fraction{note}")
    rmse = float(np.sqrt(np.mean(err[inl] ** 2))) if k else float("inf")
    max_rmse = max_rmse_m if depth is None else max(max_rmse_m, max_rmse_depth_fraction * depth)
    if rmse > max_rmse:
        raise SfmError(
            f"quality gate: camera-centre RMSE after alignment is {rmse * 1000:.1f} mm over {k} inlier cameras, "
            f"above {max_rmse * 1000:.1f} mm, the larger of max_alignment_rmse_m {max_rmse_m * 1000:.1f} mm and "
            f"{_depth_words(depth, max_rmse_depth_fraction, 'max_alignment_rmse_depth_fraction')}. Try: "
            "features.upscale higher, a mask that hides the gripper (mask.threshold, mask.dilate_px), more "
            "overlapping demos; if the calibration is known, check it or use mode=known_poses; to accept it raise "
            f"max_alignment_rmse_m or max_alignment_rmse_depth_fraction{note}")
    diff = None if hand_eye is None else hand_eye.cv2_max_rotation_diff_deg
    limit = options.handeye_max_cv2_rotation_diff_deg
    if hand_eye is not None and diff is not None and diff > limit:
        theirs = ", ".join(f"{m} {_rotvec_deg(R)} deg ({hand_eye.cv2_rotation_diff_deg[m]:.2f} deg apart)"
                           for m, R in hand_eye.cv2_rotations.items())
        raise SfmError(
            f"quality gate: the hand-eye mount rotation disagrees with cv2.calibrateHandEye's on the alignment's "
            f"{k} inlier frames by {diff:.2f} deg (handeye_max_cv2_rotation_diff_deg = {limit:g} deg): safeset's "
            f"eef_from_cam rotation vector {_rotvec_deg(hand_eye.eef_from_cam[:3, :3])} deg vs OpenCV {theirs}. "
            "The registered camera orientations contradict the robot's (views flipped or mis-registered, e.g. on "
            "a symmetric or repetitive target), or the wrist turns too little for either solver. Try: frames that "
            "turn the wrist by tens of degrees about two axes, a target or scene without symmetric repeats, or "
            "give demos.camera.eef_from_cam; raise handeye_max_cv2_rotation_diff_deg to accept the estimate"
            f"{note}")
    return AlignmentCheck(registered=n, inliers=k, inlier_fraction=frac, camera_center_rmse_m=rmse,
                          scene_depth_m=depth, inlier_threshold_m=thr, max_rmse_m=float(max_rmse),
                          cv2_rotation_diff_deg=diff)


# The gate's helpers (AlignmentCheck, check_alignment, gate_depth_m, inlier_threshold_m, observed_depth_m,
# observed_points, scene_depth_m) are imported from this module until pipeline.sfm re-exports them.
__all__ = ["RobotAlignment", "align_to_robot"]
