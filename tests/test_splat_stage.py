"""Stage `splat` end to end on small synthetic demo stores: quality against ground truth, init paths, errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.demo_store import DemoError, assign_seeded_splits, read_demo_store, write_demo_store
from pipeline.splat import SplatRenderer, load_ply
from pipeline.splat.metrics import psnr
from pipeline.splat.train import TrainConfig
from safeset.errors import ConfigError
from stages.splat import SplatConfig, run

HELDOUT_PSNR_MIN = 25.0  # dB, issue: held-out frames of the embedded default
NOVEL_PSNR_MIN = 22.0  # dB, issue: novel poses (±10 cm, ±15°) vs the ground-truth ray caster
RELOAD_PSNR_TOL = 0.2  # dB, the PLY round trip must not change what the stage measured


def _store(path: Path, **synthetic) -> Path:
    from pipeline.sources.synthetic import SyntheticConfig, make_synthetic

    ds = assign_seeded_splits(make_synthetic(SyntheticConfig(**synthetic), progress=False))
    return write_demo_store(ds, path)


@pytest.fixture(scope="module")
def small_store(tmp_path_factory) -> Path:
    """7 demos (5 train, 1 calib, 1 test) x 20 frames at 64x64, anti-aliased like the default (a scaled-down
    embedded default)."""
    return _store(tmp_path_factory.mktemp("splat_small") / "demos.zarr", n_demos=7, frames=20, width=64, height=64,
                  supersample=2)


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory, tiny_synthetic) -> Path:
    _, ds = tiny_synthetic
    return write_demo_store(assign_seeded_splits(ds), tmp_path_factory.mktemp("splat_tiny") / "demos.zarr")


@pytest.mark.slow
def test_small_default_meets_quality_targets(small_store: Path, tmp_path: Path) -> None:
    cfg = SplatConfig(demos=small_store, sfm_dir=tmp_path / "no_sfm", out_dir=tmp_path / "splat", heldout_every=4,
                      init_max_points=8000, init_frame_stride=2, init_pixel_stride=2, novel_views=12,
                      train=TrainConfig(iterations=500, max_gaussians=15000))
    out = run(cfg)
    metrics = json.loads((tmp_path / "splat" / "metrics.json").read_text())
    assert metrics["init"] == "depth" and metrics["mask_source"] == "auto" and metrics["mask_pixels"] > 0
    assert metrics["heldout_psnr"] >= HELDOUT_PSNR_MIN, metrics
    assert metrics["novel_psnr"] >= NOVEL_PSNR_MIN, metrics
    assert metrics["gaussians"] > metrics["init_gaussians"]  # densification ran
    assert metrics["iterations"] == 500 and metrics["train_time_s"] > 0
    compare = sorted(p.name for p in (tmp_path / "splat" / "compare").iterdir())
    assert "heldout_00.png" in compare and "novel_00.png" in compare
    assert (tmp_path / "splat" / "training.csv").read_text().startswith("iteration,loss,gaussians,time_s")

    # The written PLY renders what the stage scored: re-measure the held-out PSNR through the public API.
    assert out == cfg.out_dir
    renderer = SplatRenderer.from_ply(str(out / "splat.ply"), backend="cpu")
    assert renderer.splat.num_gaussians == metrics["gaussians"]
    assert renderer.splat.camera_centers.shape[0] == metrics["train_frames"]
    ds = read_demo_store(small_store)
    ep = ds.episode(ds.train[0])
    idx = [t for t in range(ep.length) if t % 4 == 2]
    rendered = renderer.render_uint8(ep.world_from_eef[idx] @ renderer.eef_from_cam)
    from pipeline.masks import static_mask

    keep = torch.from_numpy(~static_mask(np.concatenate([e.images for e in ds.episodes])))
    got = psnr(torch.from_numpy(rendered).float() / 255, torch.from_numpy(ep.images[idx]).float() / 255, keep)
    assert got >= HELDOUT_PSNR_MIN - 1.0  # one episode's frames scatter around the pooled metric
    conf = renderer.render(ep.world_from_eef[idx] @ renderer.eef_from_cam).confidence
    assert float(conf.coverage.min()) > 0.95 and float(conf.camera_distance.max()) < 0.05


def _tiny_cfg(store: Path, tmp_path: Path, **kw) -> SplatConfig:
    """12 iterations: enough to exercise the paths, far too few to pass the quality gate (off unless given)."""
    kw.setdefault("train", TrainConfig(iterations=12, densify_start=5, densify_every=5))
    for gate in ("min_heldout_psnr", "min_heldout_ssim", "min_test_episode_psnr"):
        kw.setdefault(gate, 0.0)
    return SplatConfig(demos=store, sfm_dir=tmp_path / "sfm", out_dir=tmp_path / "splat", heldout_every=4,
                       init_max_points=1500, novel_views=2, compare_images=1, **kw)


def _metrics(tmp_path: Path) -> dict:
    return json.loads((tmp_path / "splat" / "metrics.json").read_text())


def test_init_auto_without_sfm_uses_depth_then_random(tiny_store: Path, tmp_path: Path) -> None:
    run(_tiny_cfg(tiny_store, tmp_path))
    m = _metrics(tmp_path)
    assert m["init"] == "depth" and m["eef_from_cam_source"] == "dataset"
    assert m["heldout_psnr"] is not None and m["novel_psnr"] is not None
    # Trained on the train split only: the unseen test and calib episodes are both scored.
    assert m["train_splits"] == "train" and m["train_episodes"] == 1
    assert m["test_episode_psnr"] is not None and m["test_episode_ssim"] is not None
    assert m["calib_episode_psnr"] is not None
    run(_tiny_cfg(tiny_store, tmp_path, init="random", train_splits="train+calib"))
    m = _metrics(tmp_path)
    assert m["init"] == "random" and m["train_episodes"] == 2
    assert m["calib_episode_psnr"] is None and m["test_episode_psnr"] is not None  # calib is seen, test never


def test_init_from_sfm_outputs(tiny_store: Path, tmp_path: Path) -> None:
    """Points, camera mount and mask from the sfm stage's files are used when present."""
    import open3d as o3d

    from pipeline.alignment import Alignment
    from pipeline.masks import save_mask
    from pipeline.sim3 import Sim3
    from pipeline.splat.init import points_from_depth

    ds = read_demo_store(tiny_store)
    ep = ds.episode(ds.train[0])
    pts, cols = points_from_depth(ep.images, ep.depth, ep.world_from_eef @ ds.eef_from_cam, ds.K, pixel_stride=3)
    sfm = tmp_path / "sfm"
    sfm.mkdir()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.colors = o3d.utility.Vector3dVector(cols)
    o3d.io.write_point_cloud(str(sfm / "points.ply"), pcd)
    Alignment(mode="known_poses", mode_reason="test", robot_from_sfm=Sim3.identity(), inliers=1, registered_images=1,
              images=1, camera_center_rmse_m=0.0, rotation_error_deg=0.0, eef_from_cam=ds.eef_from_cam,
              eef_from_cam_estimated=False).save(sfm / "alignment.json")
    mask = np.zeros((ds.image_size[1], ds.image_size[0]), bool)
    mask[-5:, :6] = True
    save_mask(sfm / "mask.png", mask)
    run(_tiny_cfg(tiny_store, tmp_path, min_sfm_points=50))
    m = _metrics(tmp_path)
    assert m["init"] == "sfm" and m["init_sfm_points"] == len(pts) and m["init_sfm_points_kept"] >= 50
    assert m["mask_source"] == "sfm" and m["mask_pixels"] == int(mask.sum())
    assert m["eef_from_cam_source"] == "sfm"
    splat = load_ply(tmp_path / "splat" / "splat.ply")
    np.testing.assert_allclose(splat.meta["eef_from_cam"], ds.eef_from_cam, atol=1e-12)


def test_explicit_init_errors_name_the_missing_input(tiny_store: Path, tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="points.ply"):
        run(_tiny_cfg(tiny_store, tmp_path, init="sfm"))
    ds = read_demo_store(tiny_store)
    for ep in ds.episodes:
        ep.depth = None
    no_depth = write_demo_store(ds, tmp_path / "no_depth.zarr")
    with pytest.raises(DemoError, match="no depth"):
        run(_tiny_cfg(no_depth, tmp_path, init="depth"))
    assert not (tmp_path / "splat" / "splat.ply").exists()


FISHEYE = ("fisheye", (-0.02, 0.005, 0.0, 0.0))  # GoPro-like equidistant lens (tests/test_sfm.py's)


def test_fisheye_trains_on_undistorted_frames(tiny_synthetic, tmp_path: Path) -> None:
    """A fisheye store: the splat is trained and scored in the lens's undistorted pinhole, records that pinhole
    (and the lens it came from), and its held-out PSNR is that of the undistorted frames."""
    from pipeline.camera import undistort_images, undistorted_pinhole
    from pipeline.masks import MaskConfig, resolve_mask, undistort_mask
    from tests.source_writers import through_lens

    ds = assign_seeded_splits(through_lens(tiny_synthetic[1], *FISHEYE))
    store = write_demo_store(ds, tmp_path / "fisheye.zarr")
    camera = ds.camera
    pinhole = undistorted_pinhole(camera)
    assert not camera.is_pinhole and not np.allclose(pinhole.K, camera.K)
    out = run(_tiny_cfg(store, tmp_path))
    m = _metrics(tmp_path)
    assert m["camera_model"] == "fisheye" and m["undistorted"] is True and m["init"] == "depth"
    np.testing.assert_allclose([m["train_camera"][k] for k in ("fx", "fy", "cx", "cy")],
                               pinhole.K[[0, 1, 0, 1], [0, 1, 2, 2]])
    # The auto mask is found on the recorded frames and resampled with them.
    recorded = resolve_mask(MaskConfig(), np.concatenate([e.images for e in ds.episodes]), ds.image_size)
    exclude = undistort_mask(recorded, camera, pinhole)
    assert m["mask_pixels"] == int(exclude.sum()) > 0
    renderer = SplatRenderer.from_ply(str(out / "splat.ply"), backend="cpu")
    np.testing.assert_allclose(renderer.K, pinhole.K, atol=1e-9)
    assert renderer.image_size == pinhole.size
    assert renderer.splat.meta["undistorted_from"] == camera.to_dict()
    # Held-out frames of the training episodes, re-measured: against the undistorted frames, as the stage did.
    keep = torch.from_numpy(~exclude)
    gt, rendered = [], []
    for name in ds.train:
        ep = ds.episode(name)
        idx = [t for t in range(ep.length) if t % 4 == 2]
        gt.append(undistort_images(ep.images[idx], camera, pinhole))
        rendered.append(renderer.render_uint8(ep.world_from_eef[idx] @ renderer.eef_from_cam))
    got = psnr(torch.from_numpy(np.concatenate(rendered)).float() / 255,
               torch.from_numpy(np.concatenate(gt)).float() / 255, keep)
    assert got == pytest.approx(m["heldout_psnr"], abs=RELOAD_PSNR_TOL)


def test_pinhole_splat_records_no_lens(tiny_store: Path, tmp_path: Path) -> None:
    """A pinhole store trains in its own K, as before the lens models (the splat's header is unchanged)."""
    ds = read_demo_store(tiny_store)
    out = run(_tiny_cfg(tiny_store, tmp_path))
    m = _metrics(tmp_path)
    assert m["camera_model"] == "pinhole" and m["undistorted"] is False
    splat = load_ply(out / "splat.ply")
    np.testing.assert_array_equal(np.asarray(splat.meta["K"]), ds.K)
    assert "undistorted_from" not in splat.meta


def test_background_from_frames_is_the_median_unmasked_colour(tiny_store: Path, tmp_path: Path) -> None:
    """splat.background_from_frames: the background is the training frames' median colour outside the mask
    (recomputed here from the store), recorded in the splat's header and metrics, and used by its renders."""
    from pipeline.masks import MaskConfig, resolve_mask

    ds = read_demo_store(tiny_store)
    out = run(_tiny_cfg(tiny_store, tmp_path, background_from_frames=True))
    m = _metrics(tmp_path)
    train = ds.episode(ds.train[0])
    frames = np.stack([train.images[t] for t in range(train.length) if t % 4 != 2])  # heldout_every 4
    keep = ~resolve_mask(MaskConfig(), np.concatenate([e.images for e in ds.episodes]), ds.image_size)
    want = np.median(frames[:, keep].reshape(-1, 3), axis=0) / 255.0
    np.testing.assert_allclose(m["background"], want, atol=1e-4)
    splat = load_ply(out / "splat.ply")
    np.testing.assert_allclose(splat.meta["background"], want, atol=1e-6)
    assert m["mask_source"] == "auto" and m["mask_pixels"] == int((~keep).sum())
    default = run(_tiny_cfg(tiny_store, tmp_path))
    assert load_ply(default / "splat.ply").meta["background"] == [0.0, 0.0, 0.0]


@pytest.mark.slow
def test_fisheye_meets_the_quality_targets(small_store: Path, tmp_path: Path) -> None:
    """The scaled-down default through a fisheye: the same held-out and novel-pose targets as the pinhole (novel
    poses against the ground-truth ray caster in the undistorted pinhole)."""
    from tests.source_writers import through_lens

    ds = through_lens(read_demo_store(small_store), *FISHEYE)
    store = write_demo_store(ds, tmp_path / "fisheye.zarr")
    cfg = SplatConfig(demos=store, sfm_dir=tmp_path / "no_sfm", out_dir=tmp_path / "splat", heldout_every=4,
                      init_max_points=8000, init_frame_stride=2, init_pixel_stride=2, novel_views=12,
                      train=TrainConfig(iterations=500, max_gaussians=15000))
    run(cfg)
    m = _metrics(tmp_path)
    assert m["undistorted"] is True and m["init"] == "depth" and m["mask_pixels"] > 0
    assert m["heldout_psnr"] >= HELDOUT_PSNR_MIN, m
    assert m["novel_psnr"] >= NOVEL_PSNR_MIN, m


@pytest.mark.parametrize("bad", [{"init": "colmap"}, {"sh_degree": 3}, {"heldout_every": 1},
                                 {"init_opacity": 1.0}, {"background": (0.0, 2.0, 0.0)}, {"backend": "metal"},
                                 {"train_splits": "all"}])
def test_config_validation_names_the_value(bad: dict) -> None:
    with pytest.raises(ConfigError, match=str(next(iter(bad.values())))[:4].replace("(", r"\(")):
        SplatConfig(**bad)
