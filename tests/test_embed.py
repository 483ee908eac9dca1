"""The embed stage on a small synthetic config: statistics file, metrics, and the AUROC check."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

# Held-out demo views vs views rotated >= 30 deg or moved >= 15 cm from every demo pose (the bar).
AUROC_MIN = 0.9



@pytest.fixture(scope="module")
def small_pipeline(tmp_path_factory):
    """demos -> policy (briefly trained) -> embed, on a small synthetic config."""
    from pipeline.demo_store import choose_heldout, write_demo_store
    from pipeline.policy import BCModelConfig, BCTrainConfig
    from pipeline.sources.synthetic import SyntheticConfig, make_synthetic
    from stages.embed import EmbedConfig
    from stages.embed import run as run_embed
    from stages.policy import PolicyConfig
    from stages.policy import run as run_policy

    root = tmp_path_factory.mktemp("embed")
    ds = make_synthetic(SyntheticConfig(n_demos=8, frames=20, width=64, height=64, supersample=1), progress=False)
    ds.heldout = choose_heldout([e.name for e in ds.episodes], 0.34, 0)
    write_demo_store(ds, root / "demos.zarr")
    # The default encoder (resize 96, crop 84: a 3x3 last map, 32 keypoints, 64-d feature) on less data and
    # far fewer steps. (A 2x2 last map, from 56 px crops, gives a weaker and seed-dependent feature.)
    model = BCModelConfig(hidden=(64,))
    run_policy(PolicyConfig(demos=root / "demos.zarr", out_dir=root / "policy", model=model,
                            train=BCTrainConfig(steps=20, batch_size=16, head_steps=20, log_every=10)))
    cfg = EmbedConfig(demos=root / "demos.zarr", policy=root / "policy" / "model", splat=root / "no_splat.ply",
                      alignment=root / "none.json", out_dir=root / "embed", n_perturbed=60)
    return cfg, run_embed(cfg)


@pytest.mark.slow
def test_embed_outputs_and_auroc(small_pipeline) -> None:
    from pipeline.recog import load_recog

    cfg, path = small_pipeline
    metrics = json.loads((cfg.out_dir / "metrics.json").read_text())
    for key in ("dimension", "frames", "shrinkage", "rendering_gap", "auroc", "renderer"):
        assert key in metrics
    assert metrics["dimension"] == 64 and metrics["frames"] == 160 and metrics["renderer"] == "ground_truth"
    assert metrics["auroc"] >= AUROC_MIN, metrics
    assert (cfg.out_dir / "d2_hist.png").stat().st_size > 0
    recog = load_recog(path)
    assert recog.dim == 64 and recog.encoder["tap"] == "feature" and len(recog.encoder["weights_hash"]) == 64
    emb = np.load(cfg.out_dir / "embeddings.npz")
    held = emb["render"][emb["real_heldout"][emb["render_index"]]]
    s_held, s_pert = recog.score(held), recog.score(emb["perturbed"])
    assert np.all((s_held > 0) & (s_held <= 1)) and np.median(s_held) > 0.8 > np.median(s_pert)
    np.testing.assert_allclose(recog.d2(emb["perturbed"]), emb["perturbed_d2"])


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


def test_embed_refuses_without_heldout(tmp_path: Path, tiny_synthetic) -> None:
    from pipeline.demo_store import write_demo_store
    from stages.embed import EmbedConfig, run

    _, ds = tiny_synthetic
    write_demo_store(ds, tmp_path / "demos.zarr")  # the fixture has no held-out episodes
    with pytest.raises(ValueError, match="held-out"):
        run(EmbedConfig(demos=tmp_path / "demos.zarr", policy=tmp_path / "p", out_dir=tmp_path / "e"))
    with pytest.raises(ValueError, match="anchor_quantile"):
        EmbedConfig(anchor_quantile=1.5)


@pytest.mark.slow
def test_embed_uses_the_splat_when_it_exists(small_pipeline, tmp_path: Path) -> None:
    splat_mod = pytest.importorskip("pipeline.splat")
    import dataclasses

    from pipeline.demo_store import read_demo_store
    from stages.embed import run

    cfg, _ = small_pipeline
    ds = read_demo_store(cfg.demos, load_images=False)
    g = torch.Generator().manual_seed(0)
    n = 1500  # a textured "table" of random Gaussians: enough to exercise the path, not to look right
    means = torch.rand(n, 3, generator=g) * torch.tensor([0.8, 0.8, 0.05]) + torch.tensor([0.2, -0.4, 0.0])
    sh = torch.cat([torch.rand(n, 1, 3, generator=g), torch.zeros(n, 3, 3)], dim=1)
    splat = splat_mod.GaussianSplat(means=means, quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1),
                                    log_scales=torch.full((n, 3), -4.0), logit_opacities=torch.full((n,), 2.0),
                                    sh=sh, meta={"K": np.asarray(ds.K).tolist(), "width": 64, "height": 64})
    splat_mod.save_ply(splat, tmp_path / "splat.ply")
    out = run(dataclasses.replace(cfg, splat=tmp_path / "splat.ply", out_dir=tmp_path / "embed", render_stride=5,
                                  n_perturbed=10))
    metrics = json.loads((tmp_path / "embed" / "metrics.json").read_text())
    assert metrics["renderer"] == "splat" and out.is_file()
