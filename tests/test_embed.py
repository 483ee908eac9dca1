"""The embed stage on a small synthetic config: statistics on train, calibration on calib, AUROC on test."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from safeset.errors import ConfigError

torch = pytest.importorskip("torch")

# Test demo views vs views rotated >= 30 deg or moved >= 15 cm from every demo pose (the bar).
AUROC_MIN = 0.9
# Views one lattice step (5 cm / 20 deg) away: harder, but still well above chance on the tiny config.
AUROC_1STEP_MIN = 0.6



@pytest.fixture(scope="module")
def small_pipeline(tmp_path_factory):
    """demos -> policy (briefly trained) -> embed, on a small synthetic config."""
    from pipeline.demo_store import assign_seeded_splits, write_demo_store
    from pipeline.policy import BCModelConfig, BCTrainConfig
    from pipeline.sources.synthetic import SyntheticConfig, make_synthetic
    from stages.embed import EmbedConfig
    from stages.embed import run as run_embed
    from stages.policy import PolicyConfig
    from stages.policy import run as run_policy

    root = tmp_path_factory.mktemp("embed")
    ds = make_synthetic(SyntheticConfig(n_demos=8, frames=20, width=64, height=64, supersample=1), progress=False)
    write_demo_store(assign_seeded_splits(ds, 0.25, 0.25), root / "demos.zarr")  # 4 train, 2 calib, 2 test
    # The default encoder (resize 96, crop 84: a 3x3 last map, 32 keypoints, 64-d feature) on less data and
    # far fewer steps. (A 2x2 last map, from 56 px crops, gives a weaker and seed-dependent feature.)
    model = BCModelConfig(hidden=(64,))
    run_policy(PolicyConfig(demos=root / "demos.zarr", out_dir=root / "policy", model=model,
                            train=BCTrainConfig(steps=20, batch_size=16, head_steps=20, log_every=10)))
    cfg = EmbedConfig(demos=root / "demos.zarr", policy=root / "policy" / "model", splat=root / "no_splat.ply",
                      alignment=root / "none.json", out_dir=root / "embed", n_perturbed=60, n_step_views=40)
    return cfg, run_embed(cfg) / "recog.npz"


@pytest.mark.slow
def test_embed_outputs_and_auroc(small_pipeline) -> None:
    from pipeline.recog import load_recog

    cfg, path = small_pipeline
    metrics = json.loads((cfg.out_dir / "metrics.json").read_text())
    for key in ("dimension", "frames", "shrinkage", "rendering_gap", "renderer", "recog_calib_render_median",
                "recog_test_render_median", "auroc_1step_moved", "auroc_2step_rotated", "auroc_far_real"):
        assert key in metrics
    assert metrics["dimension"] == 64 and metrics["frames"] == 160 and metrics["renderer"] == "ground_truth"
    # One job per split: statistics on train frames, calibration on calib renders, numbers on test renders.
    assert metrics["episodes"] == {"train": 4, "calib": 2, "test": 2}
    assert (metrics["frames_fit"], metrics["frames_calib"], metrics["frames_test"]) == (80, 40, 40)
    assert (metrics["renders_calib"], metrics["renders_test"]) == (40, 40)
    assert metrics["step_views_1"] == metrics["step_views_2"] == 40
    assert metrics["auroc_far"] >= AUROC_MIN, metrics
    # The ground-truth renders pass the default quality gates (they ran: the stage wrote its outputs).
    from stages.embed import EmbedConfig

    assert metrics["rendering_gap"] <= EmbedConfig.max_rendering_gap
    assert metrics["auroc_far_in_view"] >= cfg.min_auroc_far
    assert metrics["auroc_1step"] >= AUROC_1STEP_MIN, metrics
    assert 0.0 <= metrics["auroc_2step"] <= 1.0 and metrics["recog_test_render_median"] > 0.5, metrics
    assert (cfg.out_dir / "d2_hist.png").stat().st_size > 0
    recog = load_recog(path)
    assert recog.dim == 64 and recog.encoder["tap"] == "feature" and len(recog.encoder["weights_hash"]) == 64
    emb = np.load(cfg.out_dir / "embeddings.npz")
    split = emb["real_split"][emb["render_index"]]
    assert list(emb["split_names"]) == ["train", "calib", "test"]
    s_calib, s_test, s_far = (recog.score(emb["render"][split == 1]), recog.score(emb["render"][split == 2]),
                              recog.score(emb["far"]))
    # The anchor (score 0.5) is the calib renders' 0.95 quantile, so their median scores above it; far views below.
    assert np.all((s_test > 0) & (s_test <= 1)) and np.median(s_calib) > 0.5 > np.median(s_far)
    np.testing.assert_allclose(recog.d2(emb["far"]), emb["far_d2"])
    np.testing.assert_allclose(recog.d2(emb["step"]), emb["step_d2"])
    # The anchor (RECOG 0.5) is the 0.95 quantile of the calib renders' log D^2.
    d2_calib = recog.d2(emb["render"][split == 1])
    np.testing.assert_allclose(recog.calibration.params["log_loc"], np.quantile(np.log(d2_calib), 0.95), rtol=1e-9)
    # The statistics are the train frames' own.
    real_train = emb["real"][emb["real_split"] == 0]
    np.testing.assert_allclose(recog.stats.mean, real_train.mean(axis=0), atol=1e-5)


@pytest.mark.slow
def test_embed_gates_on_the_far_views_that_see_the_goal(small_pipeline) -> None:
    """`far_in_view` counts the far views whose goal projects into the image (FOV > 0), checked here with a plain
    pinhole projection of the goal; `auroc_far_in_view` / `_out_of_view` split `auroc_far` by it."""
    from pipeline.demo_store import read_demo_store
    from pipeline.goal import estimate_goal
    from pipeline.recog import auroc

    cfg, _ = small_pipeline
    metrics = json.loads((cfg.out_dir / "metrics.json").read_text())
    emb = np.load(cfg.out_dir / "embeddings.npz")
    ds = read_demo_store(cfg.demos, load_images=False)
    goal = estimate_goal(ds, ds.train).position
    cams = emb["far_world_from_eef"] @ np.asarray(ds.eef_from_cam, float)
    p = np.einsum("nji,nj->ni", cams[:, :3, :3], goal - cams[:, :3, 3])  # R^T (g - t): the goal in each camera
    uv = p[:, :2] / p[:, 2:] @ np.asarray(ds.K, float)[:2, :2].T + np.asarray(ds.K, float)[:2, 2]
    W, H = ds.image_size
    seen = (p[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    assert 0 < seen.sum() < seen.size  # both kinds occur, so the split is tested
    assert metrics["far_in_view"] == int(seen.sum())
    test = emb["render_d2"][emb["real_split"][emb["render_index"]] == 2]
    assert metrics["auroc_far_in_view"] == round(auroc(test, emb["far_d2"][seen]), 4)
    assert metrics["auroc_far_out_of_view"] == round(auroc(test, emb["far_d2"][~seen]), 4)
    assert metrics["d2_median"]["far_in_view"] == round(float(np.median(emb["far_d2"][seen])), 3)


@pytest.mark.slow
def test_recog_encoder_reproduces_the_calibration(small_pipeline) -> None:
    """What the score stage does (recog.load_encoder().embed on renders) gives the stage's own embeddings."""
    from pipeline.demo_store import read_demo_store
    from pipeline.recog import GroundTruthRenderer, load_recog

    cfg, path = small_pipeline
    recog = load_recog(path)
    enc = recog.load_encoder()
    ds = read_demo_store(cfg.demos)
    emb = np.load(cfg.out_dir / "embeddings.npz")
    i = emb["render_index"][:4]
    poses = np.concatenate([np.asarray(e.world_from_eef) for e in ds.episodes])[i] @ ds.eef_from_cam
    views = GroundTruthRenderer(ds.extra["synthetic"]["scene"]).render_uint8(poses, ds.K, *ds.image_size)
    np.testing.assert_allclose(enc.embed(views), emb["render"][:4], atol=1e-5)


def test_embed_refuses_a_store_without_three_splits(tmp_path: Path, tiny_synthetic) -> None:
    import zarr

    from pipeline.demo_store import DemoError, assign_seeded_splits, write_demo_store
    from stages.embed import EmbedConfig, run

    _, ds = tiny_synthetic
    store = write_demo_store(assign_seeded_splits(ds), tmp_path / "demos.zarr")
    root = zarr.open_group(str(store), mode="r+")
    root.attrs["schema_version"] = 1  # a store from before the split into train / calib / test
    with pytest.raises(DemoError, match="rerun `dvc repro demos`"):
        run(EmbedConfig(demos=store, policy=tmp_path / "p", out_dir=tmp_path / "e"))
    assert not (tmp_path / "e").exists()
    for bad in ({"anchor_quantile": 1.5}, {"lattice_pos_step": 0.0}, {"lattice_rot_step_deg": -20.0},
                {"n_step_views": 1}):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            EmbedConfig(**bad)


@pytest.mark.slow
def test_embed_uses_the_splat_when_it_exists(small_pipeline, tmp_path: Path) -> None:
    splat_mod = pytest.importorskip("pipeline.splat")
    import dataclasses
    import shutil

    from pipeline.demo_store import read_demo_store
    from stages.embed import EmbedConfig, EmbedQualityError, run

    cfg, _ = small_pipeline
    ds = read_demo_store(cfg.demos, load_images=False)
    g = torch.Generator().manual_seed(0)
    n = 20  # a few random Gaussians: the renders are mostly background (as from a failed fit or a wrong mount)
    means = torch.rand(n, 3, generator=g) * torch.tensor([0.8, 0.8, 0.05]) + torch.tensor([0.2, -0.4, 0.0])
    sh = torch.cat([torch.rand(n, 1, 3, generator=g), torch.zeros(n, 3, 3)], dim=1)
    splat = splat_mod.GaussianSplat(means=means, quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1),
                                    log_scales=torch.full((n, 3), -4.0), logit_opacities=torch.full((n,), 2.0),
                                    sh=sh, meta={"K": np.asarray(ds.K).tolist(), "width": 64, "height": 64})
    splat_mod.save_ply(splat, tmp_path / "splat.ply")
    # Such a splat is garbage to the encoder (measured: gap x21.6, auroc_far 0.40): the quality gate stops the
    # stage with both numbers and the previous output stays.
    shutil.copytree(cfg.out_dir, tmp_path / "embed")
    before = {p.name: p.read_bytes() for p in (tmp_path / "embed").iterdir()}
    garbage = dataclasses.replace(cfg, splat=tmp_path / "splat.ply", out_dir=tmp_path / "embed", render_stride=5,
                                  n_perturbed=10, n_step_views=10)
    with pytest.raises(EmbedQualityError, match=r"rendering gap x[0-9.]+ > embed.max_rendering_gap = 3 \(median D\^2") as err:
        run(garbage)
    assert "< embed.min_auroc_far = 0.75" in str(err.value)
    assert {p.name: p.read_bytes() for p in (tmp_path / "embed").iterdir()} == before
    out = run(dataclasses.replace(garbage, max_rendering_gap=0.0, min_auroc_far=0.0))  # the gates off
    metrics = json.loads((tmp_path / "embed" / "metrics.json").read_text())
    assert metrics["renderer"] == "splat" and out == tmp_path / "embed" and (out / "recog.npz").is_file()
    assert metrics["rendering_gap"] > EmbedConfig.max_rendering_gap, metrics


@pytest.mark.slow
def test_embed_renders_a_fisheye_store_through_its_lens(small_pipeline, tmp_path: Path) -> None:
    """A fisheye demo store: the stage's renders are the fisheye's (the ray caster's lens rays, as its frames),
    not the pinhole's at the same K, and the rendering gap stays as small as a pinhole store's."""
    import dataclasses

    from pipeline.demo_store import assign_seeded_splits, read_demo_store, write_demo_store
    from pipeline.recog import GroundTruthRenderer, load_recog
    from pipeline.sources.synthetic import SyntheticConfig, make_synthetic
    from stages.embed import run

    cfg, pinhole_recog = small_pipeline
    fisheye = SyntheticConfig(n_demos=8, frames=20, width=64, height=64, supersample=1, camera_model="fisheye",
                              distortion=(0.1009, -0.0049, -0.0226, 0.0093))  # README "Fisheye variant"
    write_demo_store(assign_seeded_splits(make_synthetic(fisheye, progress=False), 0.25, 0.25), tmp_path / "d.zarr")
    out = run(dataclasses.replace(cfg, demos=tmp_path / "d.zarr", out_dir=tmp_path / "embed", render_stride=4,
                                  n_perturbed=20, n_step_views=10, min_auroc_far=0.0))
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["renderer"] == "ground_truth"
    ds = read_demo_store(tmp_path / "d.zarr")
    emb = np.load(out / "embeddings.npz")
    i = emb["render_index"][:4]
    poses = np.concatenate([np.asarray(e.world_from_eef) for e in ds.episodes])[i] @ ds.eef_from_cam
    truth = GroundTruthRenderer(ds.extra["synthetic"]["scene"])
    lens = truth.scene.render(poses, camera=ds.camera, supersample=1).rgb
    enc = load_recog(out / "recog.npz").load_encoder()
    np.testing.assert_allclose(enc.embed(lens), emb["render"][:4], atol=1e-5)
    flat = truth.render_uint8(poses, ds.K, *ds.image_size)  # the pinhole at the same K: not what was embedded
    assert np.abs(enc.embed(flat) - emb["render"][:4]).max() > 1e-3
    pinhole_gap = json.loads((cfg.out_dir / "metrics.json").read_text())["rendering_gap"]
    assert metrics["rendering_gap"] <= max(1.5, 1.5 * pinhole_gap), (metrics["rendering_gap"], pinhole_gap)


def test_a_static_mask_file_replaces_the_detected_pixels(small_pipeline, tmp_path: Path) -> None:
    """embed.static_mask_file (the robot's pixels, e.g. robosuite_demos' mask): those pixels are what renders get
    pasted into, filled with the training frames' per-pixel median; without it the detected static pixels."""
    import dataclasses

    from PIL import Image

    from pipeline.demo_store import read_demo_store
    from pipeline.recog import load_recog, static_pixels
    from stages.embed import EmbedConfig, run

    cfg, recog_path = small_pipeline
    ds = read_demo_store(cfg.demos)
    W, H = ds.image_size
    want = np.zeros((H, W), bool)
    want[-H // 4:, W // 4: 3 * W // 4] = True  # a gripper-like block at the bottom
    Image.fromarray(want.astype(np.uint8) * 255).save(tmp_path / "robot.png")
    out = run(dataclasses.replace(cfg, out_dir=tmp_path / "embed", static_mask_file=str(tmp_path / "robot.png"),
                                  render_stride=5, n_perturbed=10, n_step_views=10, min_auroc_far=0.0,
                                  max_rendering_gap=0.0))
    recog = load_recog(out / "recog.npz")
    np.testing.assert_array_equal(recog.static_mask, want)
    train = np.concatenate([np.asarray(ds.episode(n).images) for n in ds.train])
    np.testing.assert_array_equal(recog.static_fill, static_pixels(train, cfg.static_std_max)[1])
    sub = train[:: max(1, len(train) // 200)].astype(np.float32)  # the documented strided subset's median
    np.testing.assert_array_equal(recog.static_fill, np.median(sub, axis=0).round().astype(np.uint8))
    m = json.loads((out / "metrics.json").read_text())
    assert m["static_mask_source"] == "file" and m["static_mask_fraction"] == round(float(want.mean()), 4)
    assert json.loads((cfg.out_dir / "metrics.json").read_text())["static_mask_source"] == "detected"
    assert not np.array_equal(load_recog(recog_path).static_mask, want)
    with pytest.raises(ConfigError, match="composite_static is false"):
        EmbedConfig(static_mask_file=str(tmp_path / "robot.png"), composite_static=False)


def test_a_static_mask_file_with_too_few_frames_for_its_fill_is_an_error(small_pipeline, tmp_path: Path,
                                                                          monkeypatch) -> None:
    """A given mask is never silently dropped: too few train frames for the median fill is one error naming the
    file and the counts, and nothing is written."""
    import dataclasses

    from PIL import Image

    import stages.embed as embed
    from pipeline.demo_store import read_demo_store
    from pipeline.recog import median_fill

    cfg, _ = small_pipeline
    W, H = read_demo_store(cfg.demos).image_size
    Image.fromarray(np.full((H, W), 255, np.uint8)).save(tmp_path / "robot.png")
    monkeypatch.setattr(embed, "MIN_FILL_FRAMES", 10**6)
    with pytest.raises(ConfigError, match=r"robot.png: the \d+ train frames are too few .* >= 1000000"):
        embed.run(dataclasses.replace(cfg, out_dir=tmp_path / "embed", static_mask_file=str(tmp_path / "robot.png")))
    assert not (tmp_path / "embed").exists()
    assert median_fill(np.zeros((9, 4, 4, 3), np.uint8)) is None and median_fill(np.zeros((10, 4, 4, 3))).shape == (4, 4, 3)
