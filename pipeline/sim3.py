"""Similarity transforms (Sim(3)) and hand-eye calibration with an unknown SfM scale.

Convention: a Sim(3) ``tgt_from_src`` maps x to ``scale * rotation @ x + translation``; its 4x4 matrix is
``[[scale * R, t], [0, 1]]``. Poses are ``a_from_b`` 4x4 (see ``safeset.conventions``). SfM poses are up
to an unknown scale: ``robot_from_sfm`` is a Sim(3) and ``eef_from_cam`` a rigid transform.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from safeset.conventions import invert_pose, make_pose, so3_exp, so3_log

__all__ = [
    "AXIS_SPREAD_MIN",
    "CV2_HAND_EYE_METHODS",
    "HandEyeResult",
    "HandEyeScaleError",
    "Sim3",
    "Sim3Fit",
    "cross_check_hand_eye_rotation",
    "estimate_sim3_robust",
    "hand_eye_from_centres",
    "hand_eye_rotation_cv2",
    "hand_eye_scaled",
    "ransac_sim3",
    "refine_hand_eye",
    "rotation_angle_deg",
    "RotationCheck",
    "rotation_check",
    "umeyama",
    "wrist_rotation_problem",
]


@dataclass(frozen=True)
class Sim3:
    """``tgt_from_src``: x -> scale * rotation @ x + translation."""

    scale: float
    rotation: np.ndarray  # [3, 3]
    translation: np.ndarray  # [3]

    @property
    def matrix(self) -> np.ndarray:
        """The 4x4 matrix ``[[scale * R, t], [0, 1]]``."""
        T = make_pose(self.scale * np.asarray(self.rotation), self.translation)
        return T

    @classmethod
    def from_matrix(cls, T: np.ndarray) -> Sim3:
        """From a 4x4 (or 3x4) ``[[s R, t], ...]`` matrix."""
        T = np.asarray(T, np.float64)
        sR = T[:3, :3]
        scale = float(np.cbrt(np.linalg.det(sR)))
        if not scale > 0:
            raise ValueError(f"not a similarity transform: det(sR) = {np.linalg.det(sR)}")
        return cls(scale, sR / scale, T[:3, 3].copy())

    @classmethod
    def identity(cls) -> Sim3:
        return cls(1.0, np.eye(3), np.zeros(3))

    def apply(self, points: np.ndarray) -> np.ndarray:  # [N, 3] -> [N, 3]
        """Map points [..., 3]."""
        return self.scale * np.asarray(points) @ np.asarray(self.rotation).T + self.translation

    def inverse(self) -> Sim3:
        Rt = np.asarray(self.rotation).T
        return Sim3(1.0 / self.scale, Rt, -(Rt @ self.translation) / self.scale)

    def transform_pose(self, src_from_cam: np.ndarray) -> np.ndarray:  # [..., 4, 4]
        """``tgt_from_cam`` for rigid camera poses ``src_from_cam`` [..., 4, 4] (the scale moves the centre only)."""
        src_from_cam = np.asarray(src_from_cam, np.float64)
        R = np.asarray(self.rotation) @ src_from_cam[..., :3, :3]
        return make_pose(R, self.apply(src_from_cam[..., :3, 3]))


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angle (degrees) of ``Ra^T Rb`` for rotations [..., 3, 3]."""
    Rrel = np.swapaxes(np.asarray(Ra), -1, -2) @ np.asarray(Rb)
    return np.degrees(np.linalg.norm(so3_log(Rrel), axis=-1))


def umeyama(src: np.ndarray, tgt: np.ndarray, with_scale: bool = True) -> Sim3:
    """Least-squares ``tgt_from_src`` (Umeyama 1991, closed form) for corresponding points [N, 3], N >= 3.

    Raises:
        ValueError: fewer than 3 points, or all points (nearly) collinear.
    """
    src, tgt = np.asarray(src, np.float64), np.asarray(tgt, np.float64)
    if src.shape != tgt.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"src and tgt must both be [N, 3], got {src.shape} and {tgt.shape}")
    n = src.shape[0]
    if n < 3:
        raise ValueError(f"a Sim(3) needs at least 3 point pairs, got {n}")
    mu_s, mu_t = src.mean(0), tgt.mean(0)
    xs, xt = src - mu_s, tgt - mu_t
    cov = xt.T @ xs / n
    U, S, Vt = np.linalg.svd(cov)
    var_s = float((xs * xs).sum() / n)
    if var_s <= 0 or S[1] <= 1e-12 * max(S[0], 1e-300):
        raise ValueError("the source points are (nearly) collinear: a Sim(3) is not determined")
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    scale = float(np.trace(np.diag(S) @ D) / var_s) if with_scale else 1.0
    t = mu_t - scale * R @ mu_s
    return Sim3(scale, R, t)


@dataclass(frozen=True)
class Sim3Fit:
    """A robust Sim(3) fit: the transform, which pairs are inliers, and the residuals."""

    sim3: Sim3
    inliers: np.ndarray  # [N] bool
    rmse: float  # over the inliers, in target units
    rmse_all: float  # over all pairs

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


def _fit_stats(sim3: Sim3, src: np.ndarray, tgt: np.ndarray, inliers: np.ndarray) -> Sim3Fit:
    err = np.linalg.norm(sim3.apply(src) - tgt, axis=1)
    rmse_in = float(np.sqrt(np.mean(err[inliers] ** 2))) if inliers.any() else float("inf")
    return Sim3Fit(sim3, inliers, rmse_in, float(np.sqrt(np.mean(err**2))))


def ransac_sim3(src: np.ndarray, tgt: np.ndarray, max_error: float, iterations: int = 2000,
                seed: int = 0) -> Sim3Fit:
    """Plain-numpy RANSAC over minimal 3-point Umeyama fits, then a least-squares refit on the inliers.

    The slow reference :func:`estimate_sim3_robust`'s pycolmap path is checked against.
    """
    src, tgt = np.asarray(src, np.float64), np.asarray(tgt, np.float64)
    n = src.shape[0]
    if n < 3:
        raise ValueError(f"a Sim(3) needs at least 3 point pairs, got {n}")
    rng = np.random.default_rng(seed)
    best = np.zeros(n, bool)
    for _ in range(iterations):
        idx = rng.choice(n, 3, replace=False)
        try:
            cand = umeyama(src[idx], tgt[idx])
        except ValueError:
            continue
        inl = np.linalg.norm(cand.apply(src) - tgt, axis=1) < max_error
        if inl.sum() > best.sum():
            best = inl
            if best.all():
                break
    if best.sum() < 3:
        raise ValueError(f"no Sim(3) with at least 3 inliers within {max_error} among {n} pairs")
    return _refit(src, tgt, best, max_error)


def _refit(src: np.ndarray, tgt: np.ndarray, inliers: np.ndarray, max_error: float) -> Sim3Fit:
    # Least squares on the inliers, then re-select them once: the minimal-sample model is noisy.
    sim3 = umeyama(src[inliers], tgt[inliers])
    new = np.linalg.norm(sim3.apply(src) - tgt, axis=1) < max_error
    if new.sum() >= 3 and not np.array_equal(new, inliers):
        inliers = new
        sim3 = umeyama(src[inliers], tgt[inliers])
    return _fit_stats(sim3, src, tgt, inliers)


def estimate_sim3_robust(src: np.ndarray, tgt: np.ndarray, max_error: float, seed: int = 0,
                         backend: str = "pycolmap") -> Sim3Fit:
    """Robust ``tgt_from_src`` from corresponding points [N, 3] with outliers.

    Args:
        src, tgt: corresponding points [N, 3] (e.g. SfM and robot-frame camera centres).
        max_error: inlier threshold on ``|tgt_from_src(src) - tgt|``, in target units.
        seed: RANSAC seed.
        backend: ``"pycolmap"`` (LO-RANSAC, ``pycolmap.estimate_sim3d_robust``) or ``"numpy"``
            (:func:`ransac_sim3`). Both end with a least-squares refit on the inliers.

    Raises:
        ValueError: too few pairs or no consensus.
    """
    src, tgt = np.asarray(src, np.float64), np.asarray(tgt, np.float64)
    if src.shape != tgt.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"src and tgt must both be [N, 3], got {src.shape} and {tgt.shape}")
    if src.shape[0] < 3:
        raise ValueError(f"a Sim(3) needs at least 3 point pairs, got {src.shape[0]}")
    if backend == "numpy":
        return ransac_sim3(src, tgt, max_error, seed=seed)
    if backend != "pycolmap":
        raise ValueError(f"backend must be 'pycolmap' or 'numpy', got {backend!r}")
    import pycolmap

    opts = pycolmap.RANSACOptions()
    opts.max_error = float(max_error)
    opts.random_seed = int(seed)
    res = pycolmap.estimate_sim3d_robust(src, tgt, opts)
    if res is None or int(res["num_inliers"]) < 3:
        raise ValueError(f"no Sim(3) with at least 3 inliers within {max_error} among {src.shape[0]} pairs")
    inliers = np.asarray(res["inlier_mask"], bool).reshape(-1)
    return _refit(src, tgt, inliers, max_error)


@dataclass(frozen=True)
class HandEyeResult:
    """``eef_from_cam`` from robot and SfM motions, with the SfM scale and the residuals of AX = XB."""

    eef_from_cam: np.ndarray  # [4, 4]
    scale: float  # metres per SfM unit
    rotation_residual_deg: float  # RMS angle between A X and X B over the inlier motion pairs
    translation_residual_m: float  # RMS translation of A X - X B over the inlier motion pairs
    num_pairs: int  # motion pairs used (rotation above the minimum)
    num_inlier_pairs: int
    init: str = "motion_pairs"  # how the estimate started: "motion_pairs" or "camera_centres" (the fallback)
    note: str = ""  # why the fallback ran (the motion-pair solve's error), empty otherwise
    # OpenCV's rotation of the mount on the same frames, by method, and its angle (deg) to ``eef_from_cam``'s.
    cv2_rotations: dict[str, np.ndarray] = field(default_factory=dict)  # method -> [3, 3]
    cv2_rotation_diff_deg: dict[str, float] = field(default_factory=dict)

    @property
    def cv2_max_rotation_diff_deg(self) -> float | None:
        """The largest angle between this estimate's rotation and OpenCV's (None: not cross-checked)."""
        vals = [v for v in self.cv2_rotation_diff_deg.values() if np.isfinite(v)]
        return max(vals) if vals else None


class HandEyeScaleError(ValueError):
    """The motion-pair hand-eye gave a non-positive SfM scale: the SfM motions contradict the robot's."""


def _motion_pairs(n: int, max_pairs: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    if n * (n - 1) // 2 <= max_pairs:
        i, j = np.triu_indices(n, k=1)
        return i, j
    i = rng.integers(0, n, size=2 * max_pairs)
    j = rng.integers(0, n, size=2 * max_pairs)
    keep = i < j
    pairs = np.unique(np.stack([i[keep], j[keep]], 1), axis=0)[:max_pairs]
    return pairs[:, 0], pairs[:, 1]


AXIS_SPREAD_MIN = 0.05
"""Smallest rotation-axis spread (second / first singular value of the rotating pairs' unit axes) hand-eye accepts:
below it every wrist rotation is about (nearly) one axis, and the mount offset along that axis is not observable."""


@dataclass(frozen=True)
class RotationCheck:
    """Which robot motion pairs rotate enough for hand-eye, how their axes spread, and what keeps them from
    fixing the mount (None: nothing)."""

    keep: np.ndarray  # [P] bool: the pair rotates by >= the minimum
    angle_deg: np.ndarray  # [P] each pair's rotation angle
    spread: float  # second / first singular value of the kept pairs' unit axes (nan with fewer than 3)
    problem: str | None


def rotation_check(a: np.ndarray, min_rotation_deg: float) -> RotationCheck:
    """:class:`RotationCheck` of robot motion pairs with rotation vectors ``a`` [P, 3] (rad).

    Hand-eye needs at least 3 pairs rotating >= ``min_rotation_deg`` and rotation axes spread over two
    directions (:data:`AXIS_SPREAD_MIN`); the robot's poses alone decide both, before any image is used.
    """
    ang = np.degrees(np.linalg.norm(a, axis=1))
    keep = ang >= min_rotation_deg
    rot = a[keep]
    if len(rot) < 3:
        return RotationCheck(keep, ang, float("nan"),
                             f"hand-eye needs at least 3 motion pairs rotating >= {min_rotation_deg} deg, got "
                             f"{len(rot)} of {len(a)} (largest {ang.max(initial=0.0):.1f} deg): the demos must turn "
                             "the wrist")
    sv = np.linalg.svd(rot / np.linalg.norm(rot, axis=1, keepdims=True), compute_uv=False)
    spread = float(sv[1] / sv[0])
    problem = None
    if spread < AXIS_SPREAD_MIN:
        problem = ("all wrist rotations are about (nearly) one axis: the camera offset along it is not observable "
                   f"(axis spread {spread:.3f} of 1, min {AXIS_SPREAD_MIN}, over {len(rot)} motion pairs "
                   f"rotating >= {min_rotation_deg} deg); demos must rotate about two axes")
    return RotationCheck(keep, ang, spread, problem)


def _robot_motions(world_from_eef: np.ndarray, max_pairs: int, seed: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The motion pairs (i, j) hand-eye draws from ``world_from_eef`` [N, 4, 4] and their robot motions
    A = eef_i^-1 eef_j [P, 4, 4]."""
    i, j = _motion_pairs(world_from_eef.shape[0], max_pairs, np.random.default_rng(seed))
    return i, j, invert_pose(world_from_eef[i]) @ world_from_eef[j]


def wrist_rotation_problem(world_from_eef: np.ndarray, max_pairs: int = 3000, min_rotation_deg: float = 5.0,
                           seed: int = 0) -> str | None:
    """:func:`rotation_check`'s problem with the motion pairs :func:`hand_eye_scaled` would draw from
    ``world_from_eef`` [N, 4, 4]: a check on the robot poses alone, so a run that cannot estimate the mount stops
    before SfM."""
    _, _, A = _robot_motions(np.asarray(world_from_eef, np.float64), max_pairs, seed)
    return rotation_check(so3_log(A[:, :3, :3]), min_rotation_deg).problem


def hand_eye_scaled(world_from_eef: np.ndarray, sfm_from_cam: np.ndarray, max_pairs: int = 3000,
                    min_rotation_deg: float = 5.0, outlier_factor: float = 4.0, seed: int = 0) -> HandEyeResult:
    """Solve AX = XB for ``X = eef_from_cam`` when the camera motions B are known only up to scale.

    ``A = eef_i^-1 eef_j`` (robot, metres), ``B = cam_i^-1 cam_j`` (SfM units). Rotation: ``R_A R_X = R_X R_B``
    means the rotation vectors satisfy ``a = R_X b``, solved by orthogonal Procrustes over all pairs (each
    weighted by its angle, as larger rotations have better-conditioned axes). Translation and scale:
    ``(R_A - I) t_X - s R_X t_B = -t_A``, linear least squares in ``(t_X, s)``. Pairs whose residual exceeds
    ``outlier_factor`` times the median are dropped and the solve repeated once.

    Args:
        world_from_eef: [N, 4, 4] robot eef poses.
        sfm_from_cam: [N, 4, 4] the same frames' SfM camera poses (rigid, SfM units).
        max_pairs: motion pairs drawn at most (all pairs when fewer).
        min_rotation_deg: pairs that rotate less carry no information on R_X and t_X and are skipped.
        outlier_factor: residual / median ratio above which a pair is an outlier.
        seed: seed of the pair sample.

    Raises:
        ValueError: too few pairs with enough rotation, or rotations about a single axis only (then the
            offset along that axis is not observable).
    """
    world_from_eef = np.asarray(world_from_eef, np.float64)
    sfm_from_cam = np.asarray(sfm_from_cam, np.float64)
    if world_from_eef.shape != sfm_from_cam.shape or world_from_eef.shape[1:] != (4, 4):
        raise ValueError(f"pose stacks must both be [N, 4, 4], got {world_from_eef.shape} and {sfm_from_cam.shape}")
    i, j, A = _robot_motions(world_from_eef, max_pairs, seed)
    B = invert_pose(sfm_from_cam[i]) @ sfm_from_cam[j]
    a, b = so3_log(A[:, :3, :3]), so3_log(B[:, :3, :3])
    check = rotation_check(a, min_rotation_deg)
    if check.problem is not None:
        raise ValueError(check.problem)
    keep = check.keep
    A, B, a, b = A[keep], B[keep], a[keep], b[keep]
    inl = np.ones(len(A), bool)
    for _ in range(2):
        R_X = umeyama(b[inl], a[inl], with_scale=False).rotation if inl.sum() >= 3 else np.eye(3)
        t_X, s = _solve_translation_scale(A[inl], B[inl], R_X)
        rot_res, trans_res = _pair_residuals(A, B, R_X, t_X, s)
        new = ((rot_res <= outlier_factor * max(np.median(rot_res), 1e-3))
               & (trans_res <= outlier_factor * max(np.median(trans_res), 1e-5)))
        if new.sum() < 3 or np.array_equal(new, inl):
            break
        inl = new
    if s <= 0:
        rot = check.angle_deg[keep]
        raise HandEyeScaleError(
            f"hand-eye gave a non-positive SfM scale ({s:.3g} m per SfM unit) from {len(A)} motion pairs rotating "
            f">= {min_rotation_deg} deg ({int(inl.sum())} inliers; median pair rotation {np.median(rot):.1f} deg, "
            f"largest {rot.max():.1f} deg, rotation-axis spread {check.spread:.2f} of 1): the SfM camera motions "
            "contradict the robot's (too little wrist rotation to separate the mount offset from the scale, a "
            "deformed model from a wrong lens model or repetitive texture, or poses out of sync with the images). "
            "Give frames that turn the wrist by tens of degrees about two axes, more frames, or the mount as "
            "demos.camera.eef_from_cam")
    rot_res, trans_res = _pair_residuals(A[inl], B[inl], R_X, t_X, s)
    return HandEyeResult(make_pose(R_X, t_X), float(s), float(np.sqrt(np.mean(rot_res**2))),
                         float(np.sqrt(np.mean(trans_res**2))), int(len(A)), int(inl.sum()))


def hand_eye_from_centres(world_from_eef: np.ndarray, sfm_from_cam: np.ndarray, max_error_m: float, seed: int = 0
                          ) -> tuple[np.ndarray, Sim3, np.ndarray]:
    """A starting mount and alignment from positions alone, for when the motion-pair solve fails.

    The eef positions stand in for the camera centres (the lever arm ``t_X`` is unknown, so it starts at 0 and
    the threshold ``max_error_m`` must cover how far it moves the centres); a robust Sim(3) from the SfM centres
    to them gives the scale and the frame, and the mount's rotation is the chordal mean of
    ``R_eef_i^T R_S R_cam_i`` over its inliers. Long, translation-rich episodes with little wrist rotation, where
    the motion pairs carry too little rotation to fix the scale, are this start's strength;
    :func:`refine_hand_eye` then solves ``t_X`` with everything else.

    Args:
        world_from_eef: [N, 4, 4] robot eef poses.
        sfm_from_cam: [N, 4, 4] the same frames' SfM camera poses.
        max_error_m: inlier threshold (m) of the centre fit.
        seed: RANSAC seed.

    Returns:
        ``eef_from_cam`` [4, 4] (zero translation), ``robot_from_sfm`` and the inlier mask [N].

    Raises:
        ValueError: fewer than 3 frames, eef positions (nearly) collinear, or no consensus.
    """
    Te, Tc = np.asarray(world_from_eef, np.float64), np.asarray(sfm_from_cam, np.float64)
    fit = estimate_sim3_robust(Tc[:, :3, 3], Te[:, :3, 3], max_error_m, seed=seed)
    inl = fit.inliers
    M = (np.swapaxes(Te[inl, :3, :3], 1, 2) @ fit.sim3.rotation @ Tc[inl, :3, :3]).sum(0)
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return make_pose(U @ D @ Vt, np.zeros(3)), fit.sim3, inl


CV2_HAND_EYE_METHODS = ("park", "tsai")
"""OpenCV hand-eye methods whose rotation ignores the translations, so the unknown SfM scale does not bias it."""


def hand_eye_rotation_cv2(world_from_eef: np.ndarray, sfm_from_cam: np.ndarray, method: str = "park",
                          max_frames: int = 80) -> np.ndarray:
    """The mount's rotation ``R_X`` [3, 3] by ``cv2.calibrateHandEye`` (an independent solver, for cross-checks).

    OpenCV's ``gripper2base`` is ``world_from_eef``, its ``target2cam`` is ``cam_from_sfm`` (the SfM frame plays
    the calibration target) and its ``cam2gripper`` is ``eef_from_cam``. OpenCV forms every motion pair of the
    frames it is given, so long sequences are subsampled evenly to ``max_frames`` frames. Park and Tsai solve the
    rotation from the rotations alone; their translation is in mixed units here and not returned.

    Args:
        world_from_eef: [N, 4, 4] robot eef poses.
        sfm_from_cam: [N, 4, 4] the same frames' SfM camera poses.
        method: one of :data:`CV2_HAND_EYE_METHODS`.
        max_frames: frames given to OpenCV at most.

    Raises:
        ValueError: an unknown method, fewer than 3 frames, or OpenCV found too few informative motions.
    """
    import cv2

    flags = {"park": cv2.CALIB_HAND_EYE_PARK, "tsai": cv2.CALIB_HAND_EYE_TSAI}
    if method not in flags:
        raise ValueError(f"method must be one of {list(CV2_HAND_EYE_METHODS)}, got {method!r}")
    Te, Tc = np.asarray(world_from_eef, np.float64), np.asarray(sfm_from_cam, np.float64)
    n = Te.shape[0]
    if n < 3:
        raise ValueError(f"cv2.calibrateHandEye needs at least 3 frames, got {n}")
    idx = np.unique(np.linspace(0, n - 1, min(n, max_frames)).round().astype(int))
    cam_from_sfm = invert_pose(Tc[idx])
    R, _ = cv2.calibrateHandEye(list(Te[idx, :3, :3]), list(Te[idx, :3, 3]), list(cam_from_sfm[:, :3, :3]),
                                list(cam_from_sfm[:, :3, 3]), method=flags[method])
    R = np.asarray(R, np.float64)
    # Tsai drops pairs rotating under ~17 deg and, when too few are left, logs "Not enough informative motions"
    # and returns the identity (or NaN) instead of raising.
    if not np.all(np.isfinite(R)) or np.array_equal(R, np.eye(3)):
        raise ValueError(f"cv2.calibrateHandEye ({method}) found too few informative motions in {len(idx)} frames")
    return R


def cross_check_hand_eye_rotation(world_from_eef: np.ndarray, sfm_from_cam: np.ndarray, eef_from_cam: np.ndarray,
                                  methods: tuple[str, ...] = CV2_HAND_EYE_METHODS, max_frames: int = 80
                                  ) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """OpenCV's mount rotation by each method and its angle (deg) to ``eef_from_cam``'s, on the same frames.

    A method that fails or returns a non-rotation gets NaN (and is left out of the rotations).
    """
    import cv2

    X_R = np.asarray(eef_from_cam, np.float64)[:3, :3]
    rots: dict[str, np.ndarray] = {}
    diffs: dict[str, float] = {}
    for m in methods:
        try:
            R = hand_eye_rotation_cv2(world_from_eef, sfm_from_cam, m, max_frames)
        except (cv2.error, ValueError, np.linalg.LinAlgError):  # degenerate input: the check is not available
            diffs[m] = float("nan")
            continue
        if not (np.all(np.isfinite(R)) and abs(np.linalg.det(R) - 1.0) < 1e-3):
            diffs[m] = float("nan")
            continue
        rots[m] = R
        diffs[m] = float(rotation_angle_deg(X_R, R))
    return rots, diffs


def _solve_translation_scale(A: np.ndarray, B: np.ndarray, R_X: np.ndarray) -> tuple[np.ndarray, float]:
    n = len(A)
    M = np.zeros((3 * n, 4))
    M[:, :3] = (A[:, :3, :3] - np.eye(3)).reshape(3 * n, 3)
    M[:, 3] = -(B[:, :3, 3] @ R_X.T).reshape(3 * n)
    rhs = -A[:, :3, 3].reshape(3 * n)
    x = np.linalg.lstsq(M, rhs, rcond=None)[0]
    return x[:3], float(x[3])


def _pair_residuals(A: np.ndarray, B: np.ndarray, R_X: np.ndarray, t_X: np.ndarray, s: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    rot = rotation_angle_deg(A[:, :3, :3] @ R_X, R_X @ B[:, :3, :3])
    lhs = A[:, :3, :3] @ t_X + A[:, :3, 3]
    rhs = s * B[:, :3, 3] @ R_X.T + t_X
    return rot, np.linalg.norm(lhs - rhs, axis=1)


def refine_hand_eye(world_from_eef: np.ndarray, sfm_from_cam: np.ndarray, eef_from_cam: np.ndarray,
                    robot_from_sfm: Sim3, refine_mount: bool = True, sigma_m: float = 1e-3, sigma_deg: float = 0.2
                    ) -> tuple[np.ndarray, Sim3]:
    """Refine ``S = robot_from_sfm`` (and ``X = eef_from_cam``) on ``world_from_eef_i X = S sfm_from_cam_i``.

    Camera centres alone fix the alignment's rotation only as well as their spread allows (demos that
    converge on one grasp spread little); the orientations of every camera constrain it directly. The
    absolute form uses every frame once (the motion-pair solve of :func:`hand_eye_scaled` double counts
    and ignores that all SfM poses share one frame), with a robust (soft-L1) loss against stray
    registrations. Rotation and position residuals are weighted by ``sigma_deg`` and ``sigma_m``.

    Args:
        world_from_eef: [N, 4, 4] robot eef poses.
        sfm_from_cam: [N, 4, 4] SfM camera poses of the same frames.
        eef_from_cam: [4, 4] the mount: initial value, or fixed when ``refine_mount`` is False.
        robot_from_sfm: initial alignment.
        refine_mount: also refine the mount (hand-eye); False keeps a given calibration fixed.

    Returns:
        The (refined) ``eef_from_cam`` [4, 4] and the refined ``robot_from_sfm``.
    """
    from scipy.optimize import least_squares

    Te = np.asarray(world_from_eef, np.float64)
    Tc = np.asarray(sfm_from_cam, np.float64)
    X0, S0 = np.asarray(eef_from_cam, np.float64), robot_from_sfm
    sig_r = np.deg2rad(sigma_deg)

    def unpack(p: np.ndarray) -> tuple[np.ndarray, Sim3]:
        X = make_pose(so3_exp(p[0:3]) @ X0[:3, :3], X0[:3, 3] + p[3:6]) if refine_mount else X0
        S = Sim3(S0.scale * np.exp(p[12]), so3_exp(p[6:9]) @ S0.rotation, S0.translation + p[9:12])
        return X, S

    def residuals(p: np.ndarray) -> np.ndarray:
        X, S = unpack(p)
        lhs = Te @ X  # world_from_cam from the robot
        rhs = S.transform_pose(Tc)  # world_from_cam from SfM
        r_rot = so3_log(np.swapaxes(lhs[:, :3, :3], 1, 2) @ rhs[:, :3, :3]) / sig_r
        r_pos = (lhs[:, :3, 3] - rhs[:, :3, 3]) / sigma_m
        return np.concatenate([r_rot.ravel(), r_pos.ravel()])

    if refine_mount:
        sol = least_squares(residuals, np.zeros(13), loss="soft_l1", f_scale=3.0, x_scale=1e-2)
        return unpack(sol.x)
    sol = least_squares(lambda q: residuals(np.concatenate([np.zeros(6), q])), np.zeros(7), loss="soft_l1",
                        f_scale=3.0, x_scale=1e-2)
    return unpack(np.concatenate([np.zeros(6), sol.x]))
