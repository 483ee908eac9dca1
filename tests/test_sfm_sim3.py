"""Sim(3) estimation and hand-eye calibration against known ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.sim3 import (
    Sim3,
    estimate_sim3_robust,
    hand_eye_scaled,
    refine_hand_eye,
    rotation_angle_deg,
    umeyama,
)
from safeset.conventions import make_pose, so3_exp

EXACT_TOL = 1e-9  # noiseless recovery, relative
NOISE_M = 1e-3  # inlier noise of the outlier test (1 mm)
OUTLIER_FRACTION = 0.3
ROBUST_T_TOL_M = 2e-3  # recovered translation / scale error with 1 mm noise and 30% outliers
ROBUST_R_TOL_DEG = 0.2
HANDEYE_T_TOL_M = 1e-6  # noiseless hand-eye
HANDEYE_R_TOL_DEG = 1e-6
NOISY_HANDEYE_T_TOL_M = 5e-3  # 1 mm / 0.1 deg pose noise
NOISY_HANDEYE_R_TOL_DEG = 0.3


def random_sim3(rng: np.random.Generator) -> Sim3:
    return Sim3(float(rng.uniform(0.05, 20.0)), so3_exp(rng.normal(size=3)), rng.normal(size=3) * 3)


@pytest.mark.parametrize("seed", range(5))
def test_umeyama_recovers_random_sim3_exactly(seed: int) -> None:
    rng = np.random.default_rng(seed)
    truth = random_sim3(rng)
    src = rng.normal(size=(20, 3))
    est = umeyama(src, truth.apply(src))
    assert est.scale == pytest.approx(truth.scale, rel=EXACT_TOL)
    np.testing.assert_allclose(est.rotation, truth.rotation, atol=EXACT_TOL)
    np.testing.assert_allclose(est.translation, truth.translation, atol=EXACT_TOL * 10 * truth.scale)
    # Round trip: the matrix form and the inverse agree with apply().
    np.testing.assert_allclose(Sim3.from_matrix(est.matrix).matrix, est.matrix, atol=1e-12)
    np.testing.assert_allclose(est.inverse().apply(est.apply(src)), src, atol=1e-9)


@pytest.mark.parametrize("backend", ["pycolmap", "numpy"])
def test_robust_sim3_exact_without_noise(backend: str) -> None:
    rng = np.random.default_rng(10)
    truth = random_sim3(rng)
    src = rng.normal(size=(50, 3))
    fit = estimate_sim3_robust(src, truth.apply(src), max_error=1e-6 * truth.scale, backend=backend)
    assert fit.num_inliers == 50
    np.testing.assert_allclose(fit.sim3.matrix, truth.matrix, atol=EXACT_TOL * 100 * truth.scale)


@pytest.mark.parametrize("backend", ["pycolmap", "numpy"])
@pytest.mark.parametrize("seed", range(3))
def test_robust_sim3_with_30_percent_outliers(backend: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    truth = Sim3(float(rng.uniform(0.02, 0.2)), so3_exp(rng.normal(size=3)), rng.normal(size=3) * 0.5)
    n = 200
    src = rng.normal(size=(n, 3)) * 5  # SfM units; targets in metres spread ~ 0.1-1 m
    tgt = truth.apply(src) + rng.normal(scale=NOISE_M, size=(n, 3))
    out = rng.permutation(n)[: int(OUTLIER_FRACTION * n)]
    tgt[out] += rng.uniform(-0.5, 0.5, size=(len(out), 3))
    fit = estimate_sim3_robust(src, tgt, max_error=5 * NOISE_M, seed=seed, backend=backend)
    truly_in = np.ones(n, bool)
    truly_in[out] = False
    assert np.mean(fit.inliers[truly_in]) > 0.95
    assert not np.any(fit.inliers[out] & (np.linalg.norm(tgt[out] - truth.apply(src[out]), axis=1) > 0.05))
    assert rotation_angle_deg(fit.sim3.rotation, truth.rotation) < ROBUST_R_TOL_DEG
    probe = src[:50]
    assert np.max(np.linalg.norm(fit.sim3.apply(probe) - truth.apply(probe), axis=1)) < ROBUST_T_TOL_M
    assert fit.rmse < 2 * NOISE_M


def test_sim3_backends_agree() -> None:
    rng = np.random.default_rng(3)
    truth = random_sim3(rng)
    src = rng.normal(size=(80, 3))
    tgt = truth.apply(src) + rng.normal(scale=1e-3, size=src.shape)
    a = estimate_sim3_robust(src, tgt, 0.01, backend="pycolmap")
    b = estimate_sim3_robust(src, tgt, 0.01, backend="numpy")
    np.testing.assert_array_equal(a.inliers, b.inliers)
    np.testing.assert_allclose(a.sim3.matrix, b.sim3.matrix, atol=1e-9)


def test_sim3_rejects_degenerate_input() -> None:
    with pytest.raises(ValueError, match="at least 3"):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)))
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="collinear"):
        umeyama(line, line)


def _motions(rng: np.random.Generator, n: int) -> np.ndarray:
    """Eef poses [n, 4, 4] turning about all axes, as demos that approach from several sides do."""
    return make_pose(so3_exp(rng.normal(scale=0.4, size=(n, 3))), rng.normal(scale=0.15, size=(n, 3)))


def test_hand_eye_recovers_mount_with_unknown_scale() -> None:
    rng = np.random.default_rng(0)
    X = make_pose(so3_exp([0.15, -0.3, 0.05]), [0.0, -0.04, -0.10])
    world_from_eef = _motions(rng, 40)
    sfm_from_world = Sim3(7.3, so3_exp(rng.normal(size=3)), rng.normal(size=3))  # SfM gauge, arbitrary scale
    sfm_from_cam = sfm_from_world.transform_pose(world_from_eef @ X)
    he = hand_eye_scaled(world_from_eef, sfm_from_cam)
    assert np.linalg.norm(he.eef_from_cam[:3, 3] - X[:3, 3]) < HANDEYE_T_TOL_M
    assert rotation_angle_deg(he.eef_from_cam[:3, :3], X[:3, :3]) < HANDEYE_R_TOL_DEG
    assert he.scale == pytest.approx(1 / 7.3, rel=1e-9)  # metres per SfM unit
    assert he.rotation_residual_deg < 1e-6 and he.translation_residual_m < 1e-9


def test_hand_eye_with_noise_and_refinement() -> None:
    rng = np.random.default_rng(1)
    X = make_pose(so3_exp([0.1, 0.2, -0.1]), [0.02, -0.04, -0.10])
    world_from_eef = _motions(rng, 120)
    robot_from_sfm = Sim3(0.04, so3_exp(rng.normal(size=3)), rng.normal(size=3))
    sfm_from_cam = robot_from_sfm.inverse().transform_pose(world_from_eef @ X)
    # SfM noise: 1 mm (in metres, before the scale) and 0.1 deg per camera, plus 5 gross outliers.
    noise = make_pose(so3_exp(rng.normal(scale=np.deg2rad(0.1), size=(120, 3))),
                      rng.normal(scale=1e-3 / robot_from_sfm.scale, size=(120, 3)))
    sfm_from_cam = sfm_from_cam @ noise
    sfm_from_cam[:5, :3, 3] += 5.0
    he = hand_eye_scaled(world_from_eef, sfm_from_cam)
    fit = estimate_sim3_robust(sfm_from_cam[:, :3, 3], (world_from_eef @ he.eef_from_cam)[:, :3, 3], 0.02)
    inl = fit.inliers
    assert not inl[:5].any()
    X_ref, S_ref = refine_hand_eye(world_from_eef[inl], sfm_from_cam[inl], he.eef_from_cam, fit.sim3)
    for est in (he.eef_from_cam, X_ref):
        assert np.linalg.norm(est[:3, 3] - X[:3, 3]) < NOISY_HANDEYE_T_TOL_M
        assert rotation_angle_deg(est[:3, :3], X[:3, :3]) < NOISY_HANDEYE_R_TOL_DEG
    assert S_ref.scale == pytest.approx(robot_from_sfm.scale, rel=0.02)
    # The refinement with a fixed mount keeps it and still fits the alignment.
    X_fixed, S_fixed = refine_hand_eye(world_from_eef[inl], sfm_from_cam[inl], X, fit.sim3, refine_mount=False)
    np.testing.assert_array_equal(X_fixed, X)
    assert rotation_angle_deg(S_fixed.rotation, robot_from_sfm.rotation) < NOISY_HANDEYE_R_TOL_DEG


def test_hand_eye_rejects_single_axis_rotations() -> None:
    rng = np.random.default_rng(2)
    X = make_pose(np.eye(3), [0.0, 0.0, 0.1])
    angles = rng.uniform(-1, 1, size=30)
    world_from_eef = make_pose(so3_exp(angles[:, None] * np.array([0.0, 0.0, 1.0])), rng.normal(size=(30, 3)))
    sfm_from_cam = world_from_eef @ X
    with pytest.raises(ValueError, match="one axis"):
        hand_eye_scaled(world_from_eef, sfm_from_cam)
    with pytest.raises(ValueError, match="motion pairs"):
        hand_eye_scaled(world_from_eef, sfm_from_cam, min_rotation_deg=1e3)


def _registered(rng: np.random.Generator, X: np.ndarray, robot_from_sfm: Sim3, n: int = 40
                ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Noiseless registered cameras ``sfm_from_cam`` and eef poses ``world_from_eef``, by image name."""
    world_from_eef = _motions(rng, n)
    sfm_from_cam = robot_from_sfm.inverse().transform_pose(world_from_eef @ X)
    names = [f"e0/{t:05d}.png" for t in range(n)]
    return dict(zip(names, sfm_from_cam, strict=True)), dict(zip(names, world_from_eef, strict=True))


@pytest.mark.parametrize("mount_known", [True, False])
def test_align_to_robot_takes_the_options_whole(mount_known: bool) -> None:
    """`align_to_robot(..., SfmOptions)` recovers robot_from_sfm (and the mount by hand-eye when unknown)."""
    from pipeline.sfm import RobotAlignment, SfmOptions, align_to_robot

    rng = np.random.default_rng(3)
    X = make_pose(so3_exp([0.15, -0.3, 0.05]), [0.0, -0.04, -0.10])
    truth = Sim3(0.05, so3_exp(rng.normal(size=3)), rng.normal(size=3))
    sfm_from_cam, world_from_eef = _registered(rng, X, truth)
    res = align_to_robot(sfm_from_cam, world_from_eef, X if mount_known else None, SfmOptions(sim3_max_error_m=1e-3))
    assert isinstance(res, RobotAlignment) and res.inliers == len(sfm_from_cam)
    assert (res.hand_eye is None) == mount_known
    np.testing.assert_allclose(res.robot_from_sfm.matrix, truth.matrix, atol=HANDEYE_T_TOL_M)
    assert np.linalg.norm(res.eef_from_cam[:3, 3] - X[:3, 3]) < HANDEYE_T_TOL_M
    assert rotation_angle_deg(res.eef_from_cam[:3, :3], X[:3, :3]) < HANDEYE_R_TOL_DEG
    assert res.camera_center_rmse_m < HANDEYE_T_TOL_M and res.rotation_error_deg < HANDEYE_R_TOL_DEG


def test_align_to_robot_needs_three_images() -> None:
    from pipeline.sfm import SfmError, SfmOptions, align_to_robot

    rng = np.random.default_rng(4)
    sfm_from_cam, world_from_eef = _registered(rng, np.eye(4), Sim3.identity(), n=2)
    with pytest.raises(SfmError, match="only 2 images registered"):
        align_to_robot(sfm_from_cam, world_from_eef, np.eye(4), SfmOptions())


@pytest.mark.parametrize("refine", [True, False])
@pytest.mark.parametrize("mount_known", [True, False])
def test_align_to_robot_counts_the_inliers_the_gate_counts(refine: bool, mount_known: bool) -> None:
    """The alignment's inliers and threshold are those the stage's gate recomputes from the aligned poses."""
    from pipeline.sfm import SfmOptions, align_to_robot
    from pipeline.sfm.align import check_alignment

    rng = np.random.default_rng(5)
    X = make_pose(so3_exp([0.15, -0.3, 0.05]), [0.0, -0.04, -0.10])
    truth = Sim3(0.05, so3_exp(rng.normal(size=3)), rng.normal(size=3))
    sfm_from_cam, world_from_eef = _registered(rng, X, truth, n=60)
    names = sorted(sfm_from_cam)
    for k, n in enumerate(names):
        noise = make_pose(so3_exp(rng.normal(scale=np.deg2rad(0.1), size=3)), rng.normal(scale=NOISE_M / 0.05, size=3))
        sfm_from_cam[n] = sfm_from_cam[n] @ noise
        if k < 5:  # gross registration outliers
            sfm_from_cam[n][:3, 3] += 10.0
    opts = SfmOptions(refine_alignment=refine)
    res = align_to_robot(sfm_from_cam, world_from_eef, X if mount_known else None, opts)
    model = {n: res.robot_from_sfm.transform_pose(T) for n, T in sfm_from_cam.items()}
    robot = {n: world_from_eef[n] @ res.eef_from_cam for n in names}
    check = check_alignment(robot, model, res.hand_eye, opts, max_rmse_m=1.0, max_rmse_depth_fraction=0.0,
                            min_inlier_fraction=0.0)
    assert check.inliers == res.inliers
    if refine or mount_known:  # the unrefined motion-pair mount is off by about a centimetre
        assert res.inliers == 55
    assert check.inlier_threshold_m == pytest.approx(res.inlier_threshold_m, rel=1e-9)
    assert check.camera_center_rmse_m == pytest.approx(res.camera_center_rmse_m, rel=1e-6)


def test_wrist_rotation_problem_is_hand_eyes_own_check() -> None:
    """The robot-only check gives hand_eye_scaled's own verdict on the same poses: None where it solves,
    its error message where it refuses (one axis; too few rotating pairs)."""
    from pipeline.sim3 import wrist_rotation_problem

    rng = np.random.default_rng(3)
    X = make_pose(so3_exp(np.array([0.1, -0.2, 0.05])), [0.02, 0.0, 0.1])
    two_axes = make_pose(so3_exp(rng.uniform(-0.6, 0.6, size=(30, 3))), rng.normal(size=(30, 3)))
    assert wrist_rotation_problem(two_axes) is None
    np.testing.assert_allclose(hand_eye_scaled(two_axes, two_axes @ X).eef_from_cam, X, atol=1e-6)
    one_axis = make_pose(so3_exp(rng.uniform(-1, 1, size=(30, 1)) * np.array([0.0, 0.0, 1.0])),
                         rng.normal(size=(30, 3)))
    for poses, kwargs in ((one_axis, {}), (two_axes, {"min_rotation_deg": 1e3})):
        problem = wrist_rotation_problem(poses, **kwargs)
        with pytest.raises(ValueError) as err:
            hand_eye_scaled(poses, poses @ X, **kwargs)
        assert problem is not None and str(err.value) == problem
