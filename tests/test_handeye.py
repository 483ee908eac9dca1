"""Hand-eye with an unknown mount from few noisy frames, its OpenCV cross-check, and the scene-scaled gates.

SfM-free: the "SfM" poses are the true camera poses under a random Sim(3) (unknown scale and gauge) plus
registration noise, and the robot's eef poses carry their own noise, as a real arm's do.
"""

from __future__ import annotations

import numpy as np
import pytest

import pipeline.sfm.align as align_mod
from pipeline.sfm import SfmError, SfmOptions
from pipeline.sfm.align import (
    RobotAlignment,
    align_to_robot,
    check_alignment,
    gate_depth_m,
    observed_depth_m,
    scene_depth_m,
)
from pipeline.sim3 import (
    HandEyeScaleError,
    Sim3,
    cross_check_hand_eye_rotation,
    hand_eye_rotation_cv2,
    hand_eye_scaled,
    rotation_angle_deg,
)
from safeset.conventions import invert_pose, look_at, make_pose, so3_exp

MOUNT = make_pose(so3_exp([0.15, -0.3, 0.05]), [0.0, -0.04, -0.10])  # eef_from_cam, about 19 deg and 11 cm
TARGET = np.array([0.6, 0.0, 0.0])
N_FRAMES = 15  # a calibration sequence
ROBOT_NOISE_M, ROBOT_NOISE_DEG = 0.002, 0.2  # eef poses good to a few mm / a few tenths of a degree
SFM_NOISE_DEG = 0.05
SFM_NOISE_DEPTH_FRACTION = 0.003  # SfM places cameras to a fraction of their distance to the target (per axis)
NEAR_M, FAR_M = 0.5, 2.0  # target distance
# Tolerances (named, measured with margin over seeds 0-2; see the report of issue 19, item 4).
EXACT_R_TOL_DEG = 1e-6  # noiseless: OpenCV and safeset give the true rotation
MOUNT_T_TOL_M = 0.015  # near target: 1.5 cm (the offset along the optical axis is only seen through depth changes)
MOUNT_R_TOL_DEG = 0.6
FAR_MOUNT_T_TOL_M = 0.04
CV2_AGREE_DEG = 1.0  # safeset vs cv2.calibrateHandEye (Park, Tsai) with that noise
GATE = dict(max_rmse_m=0.01, max_rmse_depth_fraction=0.02, min_inlier_fraction=0.8)  # the stage's defaults
FLIP_FRACTION = 0.3  # views registered upside down (a symmetric dot grid)
SHUFFLE_FRACTION = 0.3  # frames whose robot pose belongs to another image


def _calibration_cameras(rng: np.random.Generator, n: int, depth: float) -> np.ndarray:
    """``world_from_cam`` [n, 4, 4] on a cap around the target, each looking at it from 0.7-1.3 x ``depth``."""
    out = []
    for _ in range(n):
        az, el = rng.uniform(-np.pi, np.pi), rng.uniform(np.deg2rad(40), np.deg2rad(75))
        eye = TARGET + depth * rng.uniform(0.7, 1.3) * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                                                                 np.sin(el)])
        T = look_at(eye, TARGET + rng.normal(scale=0.02 * depth, size=3))
        out.append(T @ make_pose(so3_exp([0.0, 0.0, rng.uniform(-0.5, 0.5)]), np.zeros(3)))
    return np.stack(out)


def _observe(rng: np.random.Generator, cams: np.ndarray, depth: float, X: np.ndarray = MOUNT
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Noisy robot ``world_from_eef``, noisy ``sfm_from_cam`` (random gauge and scale) and the noise-free cameras."""
    n = len(cams)
    eef = cams @ invert_pose(X) @ make_pose(so3_exp(rng.normal(scale=np.deg2rad(ROBOT_NOISE_DEG), size=(n, 3))),
                                            rng.normal(scale=ROBOT_NOISE_M, size=(n, 3)))
    sfm_from_world = Sim3(float(rng.uniform(0.5, 20.0)), so3_exp(rng.normal(size=3)), rng.normal(size=3))
    noise = make_pose(so3_exp(rng.normal(scale=np.deg2rad(SFM_NOISE_DEG), size=(n, 3))),
                      rng.normal(scale=SFM_NOISE_DEPTH_FRACTION * depth, size=(n, 3)))
    return eef, sfm_from_world.transform_pose(cams @ noise), cams


def _named(world_from_eef: np.ndarray, sfm_from_cam: np.ndarray) -> tuple[dict, dict]:
    names = [f"e0/{i:05d}.png" for i in range(len(world_from_eef))]
    return dict(zip(names, sfm_from_cam, strict=True)), dict(zip(names, world_from_eef, strict=True))


def _gate(al: RobotAlignment, sfm: dict, eef: dict, options: SfmOptions, **gate) -> object:
    """The stage's gate on what the stage would see: the aligned model's and the robot's camera poses."""
    model = {n: al.robot_from_sfm.transform_pose(T) for n, T in sfm.items()}
    robot = {n: eef[n] @ al.eef_from_cam for n in sfm}
    return check_alignment(robot, model, al.hand_eye, options, **{**GATE, **gate})


def _mount_errors(X: np.ndarray) -> tuple[float, float]:
    return float(np.linalg.norm(X[:3, 3] - MOUNT[:3, 3])), float(rotation_angle_deg(X[:3, :3], MOUNT[:3, :3]))


@pytest.mark.parametrize("method", ["park", "tsai"])
def test_cv2_conventions_recover_the_true_rotation(method: str) -> None:
    """Slow reference: OpenCV, given our poses as gripper2base and cam_from_sfm, returns eef_from_cam's rotation."""
    rng = np.random.default_rng(0)
    cams = _calibration_cameras(rng, N_FRAMES, NEAR_M)
    sfm_from_world = Sim3(7.3, so3_exp([0.3, -1.0, 2.0]), np.array([1.0, 2.0, 3.0]))
    world_from_eef, sfm_from_cam = cams @ invert_pose(MOUNT), sfm_from_world.transform_pose(cams)
    R = hand_eye_rotation_cv2(world_from_eef, sfm_from_cam, method)
    assert rotation_angle_deg(R, MOUNT[:3, :3]) < EXACT_R_TOL_DEG
    he = hand_eye_scaled(world_from_eef, sfm_from_cam)
    assert rotation_angle_deg(he.eef_from_cam[:3, :3], R) < EXACT_R_TOL_DEG
    with pytest.raises(ValueError, match="method must be one of"):
        hand_eye_rotation_cv2(world_from_eef, sfm_from_cam, "daniilidis")


def test_cv2_cross_check_reports_a_solver_that_gives_up() -> None:
    """Tsai drops pairs turning < 17 deg and returns the identity: that is NaN (no check), not agreement."""
    rng = np.random.default_rng(1)
    n = 30
    cams = _calibration_cameras(rng, n, NEAR_M)
    # A wrist that barely turns: every frame within 3 deg of one orientation.
    cams[:, :3, :3] = cams[0, :3, :3] @ so3_exp(rng.normal(scale=np.deg2rad(1.5), size=(n, 3)))
    world_from_eef = cams @ invert_pose(MOUNT)
    rots, diffs = cross_check_hand_eye_rotation(world_from_eef, cams, MOUNT)
    assert np.isnan(diffs["tsai"]) and "tsai" not in rots
    assert diffs["park"] < EXACT_R_TOL_DEG * 1e3  # Park still solves the noiseless case


@pytest.mark.parametrize("seed", range(3))
def test_few_noisy_frames_recover_the_mount_and_agree_with_cv2(seed: int) -> None:
    """15 frames, eef poses noisy by 2 mm / 0.2 deg, mount unknown: mount within tolerance, OpenCV agrees, gate passes."""
    rng = np.random.default_rng(seed)
    eef, sfm, _ = _observe(rng, _calibration_cameras(rng, N_FRAMES, NEAR_M), NEAR_M)
    sfm_d, eef_d = _named(eef, sfm)
    opts = SfmOptions()
    al = align_to_robot(sfm_d, eef_d, None, opts)
    dt, dr = _mount_errors(al.eef_from_cam)
    assert dt < MOUNT_T_TOL_M and dr < MOUNT_R_TOL_DEG
    he = al.hand_eye
    assert he is not None and he.init == "motion_pairs" and set(he.cv2_rotation_diff_deg) == {"park", "tsai"}
    assert max(he.cv2_rotation_diff_deg.values()) < CV2_AGREE_DEG
    for R in he.cv2_rotations.values():  # OpenCV's own estimate is near the truth too
        assert rotation_angle_deg(R, MOUNT[:3, :3]) < CV2_AGREE_DEG
    check = _gate(al, sfm_d, eef_d, opts)
    assert check.inliers == al.inliers == N_FRAMES  # the gate counts what the alignment counted
    assert check.scene_depth_m == pytest.approx(al.scene_depth_m, rel=1e-9)
    assert check.scene_depth_m == pytest.approx(NEAR_M, rel=0.25)
    assert check.cv2_rotation_diff_deg == pytest.approx(he.cv2_max_rotation_diff_deg)


@pytest.mark.parametrize("seed", range(3))
def test_far_target_passes_the_scaled_gate_the_absolute_one_refuses(seed: int) -> None:
    """Target 2 m away: SfM's camera positions are good to ~1 cm, the robot's to 2 mm. The absolute 1 cm at 80 %
    refuses the sequence; max(1 cm, 2 % x depth) keeps every camera and still recovers the mount."""
    rng = np.random.default_rng(seed)
    eef, sfm, _ = _observe(rng, _calibration_cameras(rng, N_FRAMES, FAR_M), FAR_M)
    sfm_d, eef_d = _named(eef, sfm)
    absolute = SfmOptions(sim3_max_error_depth_fraction=0.0)
    old = align_to_robot(sfm_d, eef_d, None, absolute)
    with pytest.raises(SfmError, match=r"only \d+% \(\d+ of 15\).*sim3_max_error_depth_fraction 0 x") as exc:
        _gate(old, sfm_d, eef_d, absolute, max_rmse_depth_fraction=0.0)
    assert old.inliers / N_FRAMES < GATE["min_inlier_fraction"]
    assert "min_alignment_inlier_fraction" in str(exc.value) and "mm off (median" in str(exc.value)
    scaled = SfmOptions()
    new = align_to_robot(sfm_d, eef_d, None, scaled)
    check = _gate(new, sfm_d, eef_d, scaled)
    assert check.inliers == N_FRAMES and check.inlier_threshold_m > 0.03
    assert check.camera_center_rmse_m < check.max_rmse_m
    assert _mount_errors(new.eef_from_cam)[0] < FAR_MOUNT_T_TOL_M
    assert _mount_errors(new.eef_from_cam)[1] < MOUNT_R_TOL_DEG


@pytest.mark.parametrize("depth", [NEAR_M, FAR_M])
def test_wrong_correspondences_are_still_refused(depth: float) -> None:
    """30 % of the frames carry another frame's robot pose (pose/image out of sync): refused at either depth."""
    rng = np.random.default_rng(5)
    eef, sfm, _ = _observe(rng, _calibration_cameras(rng, N_FRAMES, depth), depth)
    bad = rng.permutation(N_FRAMES)[: round(SHUFFLE_FRACTION * N_FRAMES)]
    eef[bad] = eef[np.roll(bad, 1)]
    sfm_d, eef_d = _named(eef, sfm)
    opts = SfmOptions()
    al = align_to_robot(sfm_d, eef_d, None, opts)
    with pytest.raises(SfmError, match="agree with the robot poses within") as exc:
        _gate(al, sfm_d, eef_d, opts)
    msg = str(exc.value)
    for knob in ("sim3_max_error_m", "sim3_max_error_depth_fraction", "min_alignment_inlier_fraction"):
        assert knob in msg
    assert "median camera-to-scene depth" in msg


def test_flipped_views_are_refused_by_the_cv2_cross_check() -> None:
    """30 % of the views registered rotated 180 deg about the optical axis (a symmetric target): the centres still
    agree, so only the rotations can tell; OpenCV's mount rotation is then far from safeset's robust one."""
    rng = np.random.default_rng(0)
    eef, sfm, _ = _observe(rng, _calibration_cameras(rng, N_FRAMES, NEAR_M), NEAR_M)
    bad = rng.permutation(N_FRAMES)[: round(FLIP_FRACTION * N_FRAMES)]
    sfm[bad] = sfm[bad] @ make_pose(so3_exp([0.0, 0.0, np.pi]), np.zeros(3))
    sfm_d, eef_d = _named(eef, sfm)
    opts = SfmOptions()
    al = align_to_robot(sfm_d, eef_d, None, opts)
    assert al.inliers == N_FRAMES  # the centre gates cannot see it
    with pytest.raises(SfmError, match="disagrees with cv2.calibrateHandEye") as exc:
        _gate(al, sfm_d, eef_d, opts)
    msg = str(exc.value)
    assert "handeye_max_cv2_rotation_diff_deg = 2 deg" in msg and "demos.camera.eef_from_cam" in msg
    assert "safeset's eef_from_cam rotation vector [" in msg and "deg apart" in msg
    # Raising the threshold above the measured disagreement accepts it, as the message says.
    loose = SfmOptions(handeye_max_cv2_rotation_diff_deg=al.hand_eye.cv2_max_rotation_diff_deg + 1.0)
    _gate(al, sfm_d, eef_d, loose)


def test_non_positive_scale_names_what_it_measured_and_what_to_give() -> None:
    """SfM camera centres mirrored through their mean: the motion pairs give a negative scale; the message says
    what was measured and what to give instead, and the gate that refuses the fallback repeats it."""
    rng = np.random.default_rng(0)
    eef, sfm, _ = _observe(rng, _calibration_cameras(rng, N_FRAMES, NEAR_M), NEAR_M)
    sfm[:, :3, 3] = 2 * sfm[:, :3, 3].mean(0) - sfm[:, :3, 3]
    with pytest.raises(HandEyeScaleError, match="non-positive SfM scale") as exc:
        hand_eye_scaled(eef, sfm)
    msg = str(exc.value)
    for part in ("motion pairs", "median pair rotation", "rotation-axis spread", "more frames",
                 "demos.camera.eef_from_cam"):
        assert part in msg
    sfm_d, eef_d = _named(eef, sfm)
    al = align_to_robot(sfm_d, eef_d, None, SfmOptions())
    assert al.hand_eye.init == "camera_centres" and "non-positive SfM scale" in al.hand_eye.note
    with pytest.raises(SfmError, match=r"(?s)quality gate.*Hand-eye: hand-eye gave a non-positive SfM scale"):
        _gate(al, sfm_d, eef_d, SfmOptions())


def test_camera_centre_start_when_the_motion_pairs_fail(monkeypatch: pytest.MonkeyPatch) -> None:
    """A long approach (120 frames, the wrist wobbling a few degrees): when the motion pairs give no positive
    scale, the alignment starts from the camera centres and still recovers the mount."""
    n = 120
    t = np.linspace(0.0, 1.0, n)
    eyes = np.stack([0.35 + 0.2 * t, 0.15 * np.sin(3 * t), 0.45 - 0.2 * t], 1)
    cams = np.stack([look_at(e, TARGET) for e in eyes])
    cams = cams @ make_pose(so3_exp(np.deg2rad(3.0) * np.stack([np.sin(5 * t + 1), np.sin(7 * t),
                                                                np.sin(4 * t + 2)], 1)), np.zeros(3))
    rng = np.random.default_rng(2)
    eef, sfm, _ = _observe(rng, cams, NEAR_M)

    def no_scale(*args: object, **kwargs: object) -> None:
        raise HandEyeScaleError("hand-eye gave a non-positive SfM scale (-0.0436) (forced)")

    monkeypatch.setattr(align_mod, "hand_eye_scaled", no_scale)
    sfm_d, eef_d = _named(eef, sfm)
    opts = SfmOptions()
    al = align_to_robot(sfm_d, eef_d, None, opts)
    assert al.hand_eye.init == "camera_centres" and "-0.0436" in al.hand_eye.note
    dt, dr = _mount_errors(al.eef_from_cam)
    assert dt < MOUNT_T_TOL_M and dr < MOUNT_R_TOL_DEG
    check = _gate(al, sfm_d, eef_d, opts)
    assert check.inliers == n and check.cv2_rotation_diff_deg < CV2_AGREE_DEG


def test_scene_depth_against_ground_truth() -> None:
    """Cameras looking at one point from known distances: the depth is their median; parallel axes have none."""
    rng = np.random.default_rng(3)
    dist = rng.uniform(0.3, 0.9, size=20)
    dirs = rng.normal(size=(20, 3))
    dirs[:, 2] = np.abs(dirs[:, 2]) + 0.5
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    cams = np.stack([look_at(TARGET + d * u, TARGET) for d, u in zip(dist, dirs, strict=True)])
    assert scene_depth_m(cams) == pytest.approx(np.median(dist), rel=1e-9)
    # Sim(3)-equivariant: a model at another scale and gauge has the depth times the scale.
    S = Sim3(3.0, so3_exp([0.2, 0.5, -1.0]), np.array([1.0, 0.0, 2.0]))
    assert scene_depth_m(S.transform_pose(cams)) == pytest.approx(3.0 * np.median(dist), rel=1e-9)
    # One stray camera whose axis misses the point by far is dropped.
    stray = cams.copy()
    stray[0] = look_at(TARGET + [0.0, 2.0, 0.5], TARGET + [0.0, 2.0, -1.0])
    assert scene_depth_m(stray) == pytest.approx(np.median(dist[1:]), rel=0.05)
    down = make_pose(np.diag([1.0, -1.0, -1.0]), np.zeros(3))  # all looking straight down
    parallel = np.stack([down.copy() for _ in range(10)])
    parallel[:, :3, 3] = rng.uniform(-0.2, 0.2, size=(10, 3))
    assert scene_depth_m(parallel) is None
    # Observed points give the depth directly; the gate takes the smallest estimate.
    pts = {str(i): TARGET[None] + rng.normal(scale=1e-3, size=(30, 3)) for i in range(len(cams))}
    named = {str(i): T for i, T in enumerate(cams)}
    assert observed_depth_m(named, pts) == pytest.approx(np.median(dist), rel=0.01)
    assert gate_depth_m(cams, cams, 0.1) == 0.1
    assert gate_depth_m(parallel, parallel, None) is None


def test_rmse_gate_names_numbers_and_knobs() -> None:
    """With the absolute RMSE limit below the noise and no relative part, the gate refuses and says what to raise."""
    rng = np.random.default_rng(1)
    eef, sfm, _ = _observe(rng, _calibration_cameras(rng, N_FRAMES, NEAR_M), NEAR_M)
    sfm_d, eef_d = _named(eef, sfm)
    opts = SfmOptions()
    al = align_to_robot(sfm_d, eef_d, None, opts)
    with pytest.raises(SfmError, match=r"camera-centre RMSE after alignment is \d+\.\d mm over 15 inlier") as exc:
        _gate(al, sfm_d, eef_d, opts, max_rmse_m=1e-3, max_rmse_depth_fraction=0.0)
    assert "max_alignment_rmse_m 1.0 mm" in str(exc.value) and "max_alignment_rmse_depth_fraction" in str(exc.value)
    # The relative part relaxes it: 2 % of the ~0.5 m depth is ~1 cm, above the few-mm RMSE.
    _gate(al, sfm_d, eef_d, opts, max_rmse_m=1e-3, max_rmse_depth_fraction=0.02)


def test_known_mount_far_target_passes_scaled_gate() -> None:
    """With the mount given (no hand-eye, no cross-check) the scaled gate applies alike."""
    rng = np.random.default_rng(4)
    eef, sfm, _ = _observe(rng, _calibration_cameras(rng, N_FRAMES, FAR_M), FAR_M)
    sfm_d, eef_d = _named(eef, sfm)
    al = align_to_robot(sfm_d, eef_d, MOUNT, SfmOptions())
    assert al.hand_eye is None
    check = _gate(al, sfm_d, eef_d, SfmOptions())
    assert check.inliers == N_FRAMES and check.cv2_rotation_diff_deg is None
    absolute = SfmOptions(sim3_max_error_depth_fraction=0.0)
    al_abs = align_to_robot(sfm_d, eef_d, MOUNT, absolute)
    with pytest.raises(SfmError, match="agree with the robot poses"):
        _gate(al_abs, sfm_d, eef_d, absolute, max_rmse_depth_fraction=0.0)
