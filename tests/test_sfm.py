"""The sfm stage on small synthetic demos, against the scene's ground truth (camera poses, mount, gripper)."""

from __future__ import annotations

import copy
import json
import re
import typing
from pathlib import Path

import numpy as np
import pytest

from pipeline.alignment import Alignment
from pipeline.demo_store import DemoDataset, write_demo_store
from pipeline.io import to_jsonable
from pipeline.masks import MaskConfig, MaskError, iou, load_mask, resolve_mask, save_mask, static_mask
from pipeline.sfm import (
    MATCHERS,
    MODES,
    FeatureOptions,
    Frames,
    MapperOptions,
    MatchingOptions,
    MatchMethod,
    Mode,
    SfmError,
    SfmOptions,
    collect_frames,
    drop_stationary,
    pose_prior_pairs,
    sequential_pairs,
)
from pipeline.sfm.align import align_to_robot
from pipeline.sfm.mapping import reregister_images, sfm_from_cam_poses
from pipeline.sources.synthetic import SyntheticConfig, make_synthetic
from pipeline.synthetic import LABEL_GRIPPER, SceneConfig, TabletopScene
from safeset.conventions import invert_pose, make_pose, so3_exp
from safeset.errors import ConfigError, SafesetInputError
from stages.sfm import SfmConfig, run

# Tolerances of issue 3 (the embedded default's checks).
CENTER_RMSE_TOL_M = 0.005
ROTATION_TOL_DEG = 0.5
MIN_REGISTRATION = 0.9
EXTRINSIC_T_TOL_M = 0.01
EXTRINSIC_R_TOL_DEG = 1.0
MASK_IOU_MIN = 0.9
# Points triangulated at exact poses lie near the true surfaces; head-on approaches leave some tracks
# with little parallax, hence a tolerance on the median and on a fraction, not on every point.
POINT_MEDIAN_DIST_TOL_M = 0.005
POINT_WITHIN_1CM_FRACTION = 0.75

# Small enough for a test (4 demos x 16 frames), but on the default's code path: 128 px, anti-aliased,
# gripper in view, more images than exhaustive matching takes, so sequential + pose-prior pairs run.
SCENE = SyntheticConfig(n_demos=4, frames=16, width=128, height=128, supersample=2)
# A GoPro-like equidistant fisheye with the pinhole's K: it sees a wider field (its undistorted pinhole has
# fx 75 px where the pinhole has 91 px) and moves the image edges by 8 px, the corners by 20 px.
FISHEYE_D = (-0.02, 0.005, 0.0, 0.0)
# Read as a pinhole, those frames must align clearly worse than through their lens (issue 19's point).
AS_PINHOLE_MIN_ERROR_FACTOR = 5.0


@pytest.fixture(scope="module")
def sfm_demos() -> DemoDataset:
    from pipeline.demo_store import assign_seeded_splits

    return assign_seeded_splits(make_synthetic(SCENE, progress=False))


@pytest.fixture(scope="module")
def fisheye_demos(sfm_demos: DemoDataset) -> DemoDataset:
    """The same demos seen through a fisheye lens: every frame ray cast through the lens at its exact pose
    (pipeline.camera.DistortingRenderer over the scene, gripper in view), the store's camera the fisheye."""
    from tests.source_writers import through_lens

    return through_lens(sfm_demos, "fisheye", FISHEYE_D)


def _store(ds: DemoDataset, tmp_path: Path, **changes) -> Path:
    ds = copy.copy(ds)
    for k, v in changes.items():
        setattr(ds, k, v)
    return write_demo_store(ds, tmp_path / "demos.zarr")


def _run(store: Path, tmp_path: Path, **cfg) -> tuple[Path, dict, dict]:
    out = run(SfmConfig(demos=store, out_dir=tmp_path / "sfm", **cfg))
    align = json.loads((out / "alignment.json").read_text())
    # The typed artifact reads back every key the stage wrote.
    assert to_jsonable(Alignment.load(out / "alignment.json").to_dict()) == align
    return out, json.loads((out / "metrics.json").read_text()), align


def _check_artifacts(out: Path, ds: DemoDataset, n_images: int) -> None:
    import open3d as o3d
    import pycolmap

    from pipeline.camera import undistorted_pinhole

    rec = pycolmap.Reconstruction(str(out / "model"))
    cam = next(iter(rec.cameras.values()))
    assert (cam.width, cam.height) == ds.image_size  # rescaled back from the upscaled extraction
    K = undistorted_pinhole(ds.camera).K  # ds.K itself for a pinhole
    np.testing.assert_allclose(cam.calibration_matrix(), K, atol=1e-9)
    assert cam.model.name == "PINHOLE"
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["camera_model"] == ds.camera_model and metrics["undistorted"] == (not ds.camera.is_pinhole)
    sfm_cam = metrics["sfm_camera"]
    assert sfm_cam["model"] == "pinhole" and (sfm_cam["width"], sfm_cam["height"]) == ds.image_size
    np.testing.assert_allclose([sfm_cam[k] for k in ("fx", "fy", "cx", "cy")], K[[0, 1, 0, 1], [0, 1, 2, 2]])
    assert rec.num_images() == n_images
    pcd = o3d.io.read_point_cloud(str(out / "points.ply"))
    assert len(pcd.points) == rec.num_points3D() > 0 and pcd.has_colors()
    mask = load_mask(out / "mask.png", ds.image_size)
    assert 0.0 < mask.mean() < 0.3


def test_static_mask_matches_gripper_labels(sfm_demos: DemoDataset) -> None:
    ds = sfm_demos
    images = np.concatenate([e.images for e in ds.episodes])
    scene = TabletopScene(SceneConfig.from_dict(ds.extra["synthetic"]["scene"]), eef_from_cam=ds.eef_from_cam,
                          gripper_in_view=True)
    W, H = ds.image_size
    truth = scene.render(ds.episodes[0].world_from_eef[0] @ ds.eef_from_cam, ds.K, W, H, 1).label == LABEL_GRIPPER
    assert truth.any()
    assert iou(static_mask(images), truth) >= MASK_IOU_MIN
    # The stage's default mask is dilated a pixel: a superset that still overlaps the gripper closely.
    dilated = resolve_mask(MaskConfig(), images, ds.image_size)
    assert dilated[truth].all() and iou(dilated, truth) >= MASK_IOU_MIN - 0.15


def test_static_mask_bad_input() -> None:
    frozen = np.full((5, 8, 8, 3), 100, np.uint8)
    with pytest.raises(MaskError, match="static"):
        static_mask(frozen)
    with pytest.raises(ValueError, match=r"\[N, H, W, 3\]"):
        static_mask(np.zeros((5, 8, 8), np.uint8))


def test_pair_selection() -> None:
    n_ep, T = 3, 20
    rng = np.random.default_rng(0)
    poses = make_pose(so3_exp(rng.normal(scale=0.05, size=(n_ep * T, 3))), rng.normal(scale=0.02, size=(n_ep * T, 3)))
    frames = Frames([f"e{e}/{t:05d}.png" for e in range(n_ep) for t in range(T)], np.zeros((n_ep * T, 2, 2, 3), np.uint8),
                    poses, np.repeat(np.arange(n_ep), T), np.tile(np.arange(T), n_ep))
    seq = sequential_pairs(frames, overlap=3, quadratic=True)
    assert all(i < j and frames.episode[i] == frames.episode[j] for i, j in seq)
    steps = {int(frames.frame[j] - frames.frame[i]) for i, j in seq}
    assert steps == {1, 2, 3, 4, 8, 16}
    prior = pose_prior_pairs(poses, frames.episode, neighbors=2, max_distance_m=1.0, max_angle_deg=90.0)
    assert prior and all(i < j and frames.episode[i] != frames.episode[j] for i, j in prior)
    assert pose_prior_pairs(poses, frames.episode, neighbors=2, max_distance_m=1e-9, max_angle_deg=90.0) == set()


def test_loop_pairs_close_a_long_episode() -> None:
    """One long episode that goes out and comes back: its last frames pair with its first (by robot pose),
    which neighbours in time never pair, and only frames more than `overlap` apart in time pair."""
    T = 60
    x = 0.3 * np.sin(np.linspace(0.0, np.pi, T))  # out to 30 cm and back along x
    poses = make_pose(np.repeat(np.eye(3)[None], T, 0), np.stack([x, np.zeros(T), np.zeros(T)], 1))
    frames = Frames([f"e0/{t:05d}.png" for t in range(T)], np.zeros((T, 2, 2, 3), np.uint8), poses, np.zeros(T, int),
                    np.arange(T))
    seq = sequential_pairs(frames, overlap=3, quadratic=True)
    assert (0, T - 1) not in seq
    loops = pose_prior_pairs(poses, frames.episode, neighbors=2, max_distance_m=0.02, max_angle_deg=10.0,
                             frame=frames.frame, min_gap=3)
    assert (0, T - 1) in loops and (1, T - 2) in loops
    assert all(j - i > 3 and np.linalg.norm(poses[i, :3, 3] - poses[j, :3, 3]) <= 0.02 for i, j in loops)
    # across demos (the default) an episode never pairs with itself
    assert pose_prior_pairs(poses, frames.episode, neighbors=2, max_distance_m=0.02, max_angle_deg=10.0) == set()
    with pytest.raises(ConfigError, match="loop_neighbors >= 0.*-1"):
        MatchingOptions(loop_neighbors=-1)


def test_config_names_bad_values() -> None:
    with pytest.raises(ConfigError, match="'bogus'"):
        SfmConfig(mode="bogus")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="1.5"):
        SfmConfig(min_registration_rate=1.5)
    with pytest.raises(ConfigError, match="'bogus'"):
        SfmOptions(mode="bogus")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="matching.num_threads.*got 0"):
        MatchingOptions(num_threads=0)
    with pytest.raises(ConfigError, match="'bogus'"):
        MatchingOptions(method="bogus")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="features.upscale.*0"):
        FeatureOptions(upscale=0)
    with pytest.raises(ConfigError, match="ba_global_ratio.*1.0"):
        MapperOptions(ba_global_ratio=1.0)
    with pytest.raises(ConfigError, match="frame_stride.*0"):
        SfmConfig(frame_stride=0)


def test_stage_config_is_the_library_options() -> None:
    """The stage hands its config to `reconstruct` whole: every option is a field of it, with the same default."""
    import dataclasses

    cfg, opts = SfmConfig(), SfmOptions()
    assert isinstance(cfg, SfmOptions)
    for f in dataclasses.fields(SfmOptions):
        assert getattr(cfg, f.name) == getattr(opts, f.name), f.name
    assert typing.get_args(Mode) == MODES == ("auto", "incremental", "known_poses")
    assert typing.get_args(MatchMethod) == MATCHERS == ("auto", "sequential", "exhaustive")


def test_sfm_error_is_bad_input_not_a_bug() -> None:
    assert issubclass(SfmError, SafesetInputError) and not issubclass(SfmError, ValueError)


def test_package_reexports_the_public_api() -> None:
    """`from pipeline.sfm import X` works for every name of `__all__`, and each submodule owns what it lists."""
    import importlib

    import pipeline.sfm as sfm

    for name in sfm.__all__:
        assert hasattr(sfm, name), name
    for mod in ("align", "epipolar", "errors", "features", "frames", "mapping", "options", "pairs", "reconstruct"):
        m = importlib.import_module(f"pipeline.sfm.{mod}")
        for name in m.__all__:
            assert getattr(sfm, name) is getattr(m, name), f"pipeline.sfm.{mod}.{name}"


@pytest.mark.slow
def test_auto_uses_known_poses_when_calibrated(sfm_demos: DemoDataset, tmp_path: Path) -> None:
    """The default path: calibration given and consistent, cameras fixed at the robot poses."""
    ds = sfm_demos
    out, metrics, align = _run(_store(ds, tmp_path), tmp_path)
    assert align["mode"] == "known_poses" and "trusted" in align["mode_reason"]
    assert align["calibration_check"]["ratio"] < 1.5
    assert metrics["registration_rate"] >= MIN_REGISTRATION
    assert metrics["mean_reprojection_error_px"] < 1.0 and metrics["matching_pairs"] > 0
    assert align["eef_from_cam_estimated"] is False
    np.testing.assert_allclose(align["eef_from_cam"], ds.eef_from_cam, atol=1e-12)
    assert metrics["frames_skipped"] > 0  # the demos hold still at the grasp
    assert metrics["images"] + metrics["frames_skipped"] == sum(e.length for e in ds.episodes)
    _check_artifacts(out, ds, metrics["images"])
    dist = _point_distances(out, ds)
    assert np.median(dist) <= POINT_MEDIAN_DIST_TOL_M
    assert np.mean(dist < 0.01) >= POINT_WITHIN_1CM_FRACTION


def _point_distances(out: Path, ds: DemoDataset) -> np.ndarray:
    """Distance (m) of every point of ``out/points.ply`` to the true scene surfaces."""
    import open3d as o3d

    pts = np.asarray(o3d.io.read_point_cloud(str(out / "points.ply")).points, np.float32)
    surfaces = o3d.t.geometry.RaycastingScene()
    for mesh in TabletopScene(SceneConfig.from_dict(ds.extra["synthetic"]["scene"])).meshes().values():
        surfaces.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return surfaces.compute_distance(o3d.core.Tensor(pts)).numpy()


@pytest.fixture(scope="module")
def incremental_run(sfm_demos: DemoDataset, tmp_path_factory) -> tuple[Path, Path, dict, dict]:
    """The sfm stage in incremental mode, its scratch folder kept: (scratch, out, metrics, alignment)."""
    tmp = tmp_path_factory.mktemp("incremental")
    return (tmp / "work", *_run(_store(sfm_demos, tmp), tmp, mode="incremental", work_dir=str(tmp / "work")))


@pytest.mark.slow
def test_incremental_aligns_to_robot_frame(sfm_demos: DemoDataset, incremental_run) -> None:
    ds = sfm_demos
    _, out, metrics, align = incremental_run
    assert align["mode"] == "incremental"
    assert metrics["registration_rate"] >= MIN_REGISTRATION
    assert metrics["alignment_rmse_m"] <= CENTER_RMSE_TOL_M
    assert align["camera_center_rmse_m"] <= CENTER_RMSE_TOL_M
    assert align["rotation_error_deg"] <= ROTATION_TOL_DEG
    gt = align["ground_truth"]  # the written model against the true camera poses
    assert gt["camera_center_rmse_m"] <= CENTER_RMSE_TOL_M and gt["rotation_error_deg"] <= ROTATION_TOL_DEG
    S = np.asarray(align["robot_from_sfm"])
    assert np.linalg.det(S[:3, :3]) ** (1 / 3) == pytest.approx(align["scale"])
    # Frames and poses share one clock here: the measured camera-robot time offset is within the gate.
    offset = metrics["time_offset"]
    assert abs(offset["offset_s"]) <= 0.02 and offset["frames"] >= 0.5 * metrics["images"]
    _check_artifacts(out, ds, metrics["images"])


@pytest.mark.slow
def test_misplaced_cameras_are_registered_again(sfm_demos: DemoDataset, incremental_run, tmp_path: Path) -> None:
    """Cameras misplaced in the model (what a start from a two-fold ambiguous, near-planar pair grows) disagree
    with the robot poses; dropped and registered again against the rest, they are back within the tolerance."""
    import pycolmap

    work, _, metrics, _ = incremental_run
    cfg = SfmConfig()
    frames, _ = drop_stationary(collect_frames(sfm_demos.episodes, cfg.frame_stride), cfg.min_frame_motion_m,
                                cfg.min_frame_motion_deg)
    world_from_eef = dict(zip(frames.names, frames.world_from_eef, strict=True))
    rec = pycolmap.Reconstruction(str(work / "incremental_0" / "0"))  # the SfM frame, upscaled pixels
    # Six frames of one demo swung 30 deg about the model's centre (their points left where the rest put them).
    centre = np.median([p.xyz for p in rec.points3D.values()], axis=0)
    swing = make_pose(so3_exp(np.deg2rad([0.0, 0.0, 30.0])), centre) @ make_pose(np.eye(3), -centre)
    moved = sorted(n for n in sfm_from_cam_poses(rec) if n.startswith("demo_000/"))[:6]
    for im in rec.images.values():
        if im.name in moved:
            cam_from_world = invert_pose(swing @ invert_pose(np.vstack([im.cam_from_world().matrix(), [0, 0, 0, 1]])))
            rec.frames[im.frame_id].rig_from_world = pycolmap.Rigid3d(cam_from_world[:3])
    before = align_to_robot(sfm_from_cam_poses(rec), world_from_eef, sfm_demos.eef_from_cam, cfg)
    assert sorted(before.outliers) == moved
    again = reregister_images(rec, moved, work / "database.db", work / "images", tmp_path, cfg.mapper, cfg.seed,
                              cfg.features.upscale)
    assert len(sfm_from_cam_poses(rec)) == metrics["registered_images"]  # the input model is left as it was
    after = align_to_robot(sfm_from_cam_poses(again), world_from_eef, sfm_demos.eef_from_cam, cfg)
    assert after.outliers == () and after.inliers == metrics["registered_images"]
    assert after.camera_center_rmse_m <= CENTER_RMSE_TOL_M and after.rotation_error_deg <= ROTATION_TOL_DEG


@pytest.fixture(scope="module")
def fisheye_incremental(fisheye_demos: DemoDataset, tmp_path_factory) -> tuple[Path, dict, dict]:
    """The sfm stage in incremental mode on the fisheye demos, default quality gates: (out, metrics, alignment)."""
    tmp = tmp_path_factory.mktemp("fisheye_incremental")
    return _run(_store(fisheye_demos, tmp), tmp, mode="incremental")


@pytest.mark.slow
def test_fisheye_aligns_as_well_as_the_pinhole(fisheye_demos: DemoDataset, fisheye_incremental, tmp_path: Path
                                               ) -> None:
    """Issue 19: fisheye frames, undistorted into their pinhole, give the pinhole's accuracy in both modes."""
    ds = fisheye_demos
    out, metrics, align = _run(_store(ds, tmp_path), tmp_path / "known", mode="known_poses")
    assert metrics["registration_rate"] >= MIN_REGISTRATION and metrics["mean_reprojection_error_px"] < 1.0
    assert align["calibration_check"]["ratio"] < 1.5  # the robot poses explain the undistorted matches
    _check_artifacts(out, ds, metrics["images"])
    assert load_mask(out / "mask.png", ds.image_size).mean() > 0  # the gripper, resampled with the frames
    dist = _point_distances(out, ds)
    assert np.median(dist) <= POINT_MEDIAN_DIST_TOL_M and np.mean(dist < 0.01) >= POINT_WITHIN_1CM_FRACTION
    out, metrics, align = fisheye_incremental
    assert metrics["registration_rate"] >= MIN_REGISTRATION
    assert metrics["alignment_rmse_m"] <= CENTER_RMSE_TOL_M and align["rotation_error_deg"] <= ROTATION_TOL_DEG
    gt = align["ground_truth"]
    assert gt["camera_center_rmse_m"] <= CENTER_RMSE_TOL_M and gt["rotation_error_deg"] <= ROTATION_TOL_DEG
    _check_artifacts(out, ds, metrics["images"])


@pytest.mark.slow
def test_fisheye_read_as_a_pinhole_aligns_clearly_worse(fisheye_demos: DemoDataset, fisheye_incremental,
                                                        tmp_path: Path) -> None:
    """The same fisheye frames with the store claiming a pinhole (the lens ignored): the calibration check flags
    the known poses, and incremental mapping's alignment is many times worse than through the lens. This is why
    the lens model must travel with the demos."""
    store = _store(fisheye_demos, tmp_path, camera_model="pinhole", D=())
    _, _, known = _run(store, tmp_path / "known", mode="known_poses")
    assert known["calibration_check"]["ratio"] > SfmConfig().auto_max_epipolar_ratio  # flagged
    assert "epipolar lines" in known["mode_reason"]
    # Gates off, to measure it (the default gates may stop it, depending on how the errors spread).
    _, metrics, wrong = _run(store, tmp_path / "incremental", mode="incremental", max_alignment_rmse_m=1.0,
                             min_alignment_inlier_fraction=0.0)
    good, bad = fisheye_incremental[2]["ground_truth"], wrong["ground_truth"]
    assert bad["camera_center_rmse_m"] > max(AS_PINHOLE_MIN_ERROR_FACTOR * good["camera_center_rmse_m"],
                                             CENTER_RMSE_TOL_M)
    assert bad["rotation_error_deg"] > max(AS_PINHOLE_MIN_ERROR_FACTOR * good["rotation_error_deg"], ROTATION_TOL_DEG)
    assert metrics["camera_model"] == "pinhole" and metrics["undistorted"] is False


@pytest.mark.slow
def test_hand_eye_when_calibration_withheld(sfm_demos: DemoDataset, tmp_path: Path) -> None:
    ds = sfm_demos
    X_true = ds.eef_from_cam
    out, metrics, align = _run(_store(ds, tmp_path, eef_from_cam=None), tmp_path)
    assert align["mode"] == "incremental" and "unknown" in align["mode_reason"]
    assert align["eef_from_cam_estimated"] is True and metrics["eef_from_cam_estimated"] is True
    assert metrics["registration_rate"] >= MIN_REGISTRATION
    assert align["camera_center_rmse_m"] <= CENTER_RMSE_TOL_M
    assert align["rotation_error_deg"] <= ROTATION_TOL_DEG
    X = np.asarray(align["eef_from_cam"])
    assert np.linalg.norm(X[:3, 3] - X_true[:3, 3]) <= EXTRINSIC_T_TOL_M
    R_err = np.degrees(np.arccos(np.clip((np.trace(X[:3, :3].T @ X_true[:3, :3]) - 1) / 2, -1, 1)))
    assert R_err <= EXTRINSIC_R_TOL_DEG
    he = align["hand_eye"]
    assert he["rotation_residual_deg"] < 1.0 and he["translation_residual_m"] < 0.01


@pytest.mark.slow
def test_a_wrong_given_calibration_is_flagged_but_never_replaced(sfm_demos: DemoDataset, tmp_path: Path) -> None:
    """A mount 2 cm / 3 deg off: the check sees that the robot poses do not explain the matches and says so,
    but auto uses the given mount; with trust_calibration false it maps and estimates the mount instead."""
    ds = sfm_demos
    X_true = ds.eef_from_cam
    X_bad = X_true @ make_pose(so3_exp(np.deg2rad([3.0, 0.0, 0.0])), [0.02, 0.0, 0.0])
    store = _store(ds, tmp_path, eef_from_cam=X_bad)
    _, _, used = _run(store, tmp_path / "given")
    assert used["mode"] == "known_poses" and "epipolar lines" in used["mode_reason"]
    assert used["calibration_check"]["ratio"] > 2.0 and used["eef_from_cam_estimated"] is False
    assert "time offset" not in used["mode_reason"]  # no resampling explains a wrong mount
    np.testing.assert_allclose(used["eef_from_cam"], X_bad, atol=1e-12)
    _, metrics, align = _run(store, tmp_path / "estimated", trust_calibration=False)
    assert align["mode"] == "incremental" and "trust_calibration is false" in align["mode_reason"]
    assert align["eef_from_cam_estimated"] is True
    X = np.asarray(align["eef_from_cam"])
    assert np.linalg.norm(X[:3, 3] - X_true[:3, 3]) <= EXTRINSIC_T_TOL_M
    assert align["hand_eye"]["given_translation_difference_m"] == pytest.approx(0.02, abs=EXTRINSIC_T_TOL_M)


@pytest.mark.slow
def test_a_time_offset_is_told_apart_from_a_wrong_mount(sfm_demos: DemoDataset, tmp_path: Path) -> None:
    """The right mount, but robot poses recorded 0.1 s late: the calibration check fails as for a wrong mount, and
    its warning says that resampled poses explain the matches and which demos.time_offset_s to set."""
    from pipeline.timing import resample_robot_streams

    ds = copy.copy(sfm_demos)
    fps = 1.0 / float(np.median(np.diff(ds.episodes[0].timestamps)))
    lag = round(fps * 0.1) / fps  # a whole number of frames: no resampling error in the test's own data
    ds.episodes = [resample_robot_streams(e, -lag) for e in ds.episodes]  # record(t) = true(t - lag)
    _, _, used = _run(_store(ds, tmp_path), tmp_path / "given")
    assert used["mode"] == "known_poses" and used["calibration_check"]["ratio"] > 2.0
    hint = re.search(r"resampled ([+-]\d+) ms .*ratio ([\d.]+).*demos\.time_offset_s to about ([\d.-]+)",
                     used["mode_reason"])
    assert hint, used["mode_reason"]
    assert abs(int(hint[1]) / 1000 - lag) <= 0.5 / fps and float(hint[2]) < 2.0
    assert float(hint[3]) == pytest.approx(lag, abs=0.5 / fps)


def test_textureless_frames_fail_cleanly(sfm_demos: DemoDataset, tmp_path: Path) -> None:
    """Flat frames (a different uniform colour each): no features, one clear error, no artifact."""
    ds = copy.deepcopy(sfm_demos)
    rng = np.random.default_rng(0)
    for ep in ds.episodes:
        ep.images = np.broadcast_to(rng.integers(40, 220, size=(ep.length, 1, 1, 3)), ep.images.shape).astype(np.uint8)
    store = _store(ds, tmp_path)
    with pytest.raises(SfmError, match="too few features"):
        run(SfmConfig(demos=store, out_dir=tmp_path / "sfm"))
    assert not (tmp_path / "sfm").exists()


@pytest.mark.slow
def test_unregistrable_frames_fail_quality_gate(sfm_demos: DemoDataset, tmp_path: Path) -> None:
    """Half the frames are noise that matches nothing: the gate fails, saying what to try; no artifact."""
    ds = copy.deepcopy(sfm_demos)
    rng = np.random.default_rng(1)
    for ep in ds.episodes[::2]:
        ep.images = rng.integers(0, 256, size=ep.images.shape, dtype=np.uint8)
    store = _store(ds, tmp_path)
    with pytest.raises(SfmError, match="quality gate.*Try"):
        run(SfmConfig(demos=store, out_dir=tmp_path / "sfm", mode="known_poses", mask=MaskConfig(source="none"),
                      features=FeatureOptions(max_num_features=300)))
    assert not (tmp_path / "sfm").exists()


def test_an_unregistered_incremental_run_says_to_give_the_mount() -> None:
    """Incremental mapping (no mount) that registers too few views names the way round it, known_poses with the
    mount; a known_poses run that sees too little does not."""
    from types import SimpleNamespace

    from stages.sfm import quality_gate

    res = SimpleNamespace(registration_rate=0.05, num_images=1327, mode="incremental")
    with pytest.raises(SfmError, match=r"only 5% of 1327 images registered .*give the camera mount .*known_poses"):
        quality_gate(res, SfmConfig(min_registration_rate=0.3), {})
    res.mode = "known_poses"
    with pytest.raises(SfmError, match="images observe triangulated points") as err:
        quality_gate(res, SfmConfig(min_registration_rate=0.3), {})
    assert "give the camera mount" not in str(err.value)


def test_known_poses_needs_calibration(sfm_demos: DemoDataset, tmp_path: Path) -> None:
    store = _store(sfm_demos, tmp_path, eef_from_cam=None)
    with pytest.raises(SfmError, match="known_poses needs eef_from_cam"):
        run(SfmConfig(demos=store, out_dir=tmp_path / "sfm", mode="known_poses"))
    assert not (tmp_path / "sfm").exists()


def test_drop_stationary_keeps_first_of_each_pause() -> None:
    T = 10
    poses = np.repeat(np.eye(4)[None], 2 * T, axis=0)
    poses[:T, 0, 3] = np.minimum(np.arange(T), 6) * 0.01  # moves 1 cm per frame, then holds from frame 6
    poses[T:, 0, 3] = poses[:T, 0, 3]  # a second demo on the same path
    poses[T + 3, :3, :3] = so3_exp([0.0, 0.0, np.deg2rad(2.0)])  # same place, turned: kept
    frames = Frames([f"e{i // T}/{i % T:05d}.png" for i in range(2 * T)], np.zeros((2 * T, 2, 2, 3), np.uint8), poses,
                    np.repeat([0, 1], T), np.tile(np.arange(T), 2))
    kept, skipped = drop_stationary(frames, 0.002, 0.5)
    assert kept.names == [f"e0/{t:05d}.png" for t in range(7)] + ["e1/00003.png"]
    assert skipped == 2 * T - 8
    assert drop_stationary(frames, 0.0, 0.0)[1] == 0


def test_collect_frames_names_and_stride(sfm_demos: DemoDataset) -> None:
    fr = collect_frames(sfm_demos.episodes[:2], stride=5)
    assert fr.names[:4] == [f"{sfm_demos.episodes[0].name}/{t:05d}.png" for t in (0, 5, 10, 15)]
    assert len(fr) == len(fr.images) == len(fr.world_from_eef) == 8
    np.testing.assert_array_equal(fr.world_from_eef[1], sfm_demos.episodes[0].world_from_eef[5])
    np.testing.assert_array_equal(fr.episode, np.repeat([0, 1], 4))


def test_mask_from_file_round_trip(tmp_path: Path) -> None:
    mask = np.zeros((12, 16), bool)
    mask[8:, :4] = True
    save_mask(tmp_path / "m.png", mask)
    got = resolve_mask(MaskConfig(source="file", path=str(tmp_path / "m.png"), dilate_px=0), np.zeros((2, 12, 16, 3),
                       np.uint8), (16, 12))
    np.testing.assert_array_equal(got, mask)
    assert not resolve_mask(MaskConfig(source="none"), np.zeros((2, 12, 16, 3), np.uint8), (16, 12)).any()
    with pytest.raises(MaskError, match="16x12.*20x12"):
        load_mask(tmp_path / "m.png", (20, 12))
    with pytest.raises(ConfigError, match="mask.path"):
        MaskConfig(source="file")


def test_mask_path_placeholder_names_no_file() -> None:
    """`inputs/none` (the default, a dvc.yaml dep) means no mask file: `file` needs a real path, others ignore it."""
    from pipeline.io import NO_INPUT

    assert MaskConfig().path == str(NO_INPUT)
    for path in (str(NO_INPUT), "inputs/none/", "./inputs/none", ""):
        with pytest.raises(ConfigError, match="mask.path"):
            MaskConfig(source="file", path=path)
    images = np.random.default_rng(0).integers(0, 256, (4, 12, 16, 3), dtype=np.uint8)
    images[:, 8:, :4] = 7  # a static corner (the gripper)
    auto = resolve_mask(MaskConfig(), images, (16, 12))
    assert auto[8:, :4].all() and not auto[:6].any()
    np.testing.assert_array_equal(auto, resolve_mask(MaskConfig(path=""), images, (16, 12)))
    assert not resolve_mask(MaskConfig(source="none"), images, (16, 12)).any()


def _one_axis_frames(sfm_demos: DemoDataset) -> Frames:
    """The demos' frames with every wrist orientation turned about world z only (up to +-60 deg)."""
    fr = collect_frames(sfm_demos.episodes, stride=2)
    yaw = np.linspace(-np.pi / 3, np.pi / 3, len(fr))
    poses = fr.world_from_eef.copy()
    poses[:, :3, :3] = so3_exp(yaw[:, None] * np.array([0.0, 0.0, 1.0])) @ fr.world_from_eef[0, :3, :3]
    return Frames(fr.names, fr.images, poses, fr.episode, fr.frame)


def test_hand_eye_preflight_stops_before_sfm(sfm_demos: DemoDataset, tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """Robot poses that turn about one axis only cannot fix the mount: the stage says so before extracting a
    single feature, with the measured spread and the ways out; a given, trusted mount needs no such check."""
    import importlib

    from pipeline.sim3 import wrist_rotation_problem

    rc = importlib.import_module("pipeline.sfm.reconstruct")  # the module (the package exports its function)

    fr = _one_axis_frames(sfm_demos)
    assert wrist_rotation_problem(collect_frames(sfm_demos.episodes, stride=2).world_from_eef) is None

    def no_sfm(*args, **kwargs):
        raise AssertionError("features extracted before the hand-eye check")

    monkeypatch.setattr(rc, "extract_features", no_sfm)
    opts = SfmOptions(mode="auto")
    with pytest.raises(SfmError, match=r"(?s)checked before SfM: all wrist rotations are about \(nearly\) one axis: "
                                       r".*axis spread 0\.0\d\d of 1.*demos\.camera\.eef_from_cam"):
        rc.reconstruct(fr, sfm_demos.K, sfm_demos.image_size, None, tmp_path / "work", opts)
    with pytest.raises(SfmError, match="sfm.trust_calibration true"):
        rc.reconstruct(fr, sfm_demos.K, sfm_demos.image_size, sfm_demos.eef_from_cam, tmp_path / "work",
                       SfmOptions(mode="auto", trust_calibration=False))
    with pytest.raises(AssertionError, match="features extracted"):  # the trusted mount goes on to SfM
        rc.reconstruct(fr, sfm_demos.K, sfm_demos.image_size, sfm_demos.eef_from_cam, tmp_path / "work", opts)
