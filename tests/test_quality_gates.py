"""The splat and embed stages' quality gates: measured numbers below the gates stop the stage, with the numbers,
the parameter to change and what to try, and nothing is written (the previous output stays as it was)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from safeset.errors import ConfigError, SafesetInputError
from stages.embed import EmbedConfig, EmbedQualityError
from stages.embed import quality_gate as embed_gate
from stages.splat import SplatConfig, SplatQualityError
from stages.splat import quality_gate as splat_gate

# The embedded default's measured numbers (artifacts/splat/metrics.json, artifacts/embed/metrics.json).
DEFAULT_SPLAT = {"heldout_psnr": 37.204, "heldout_ssim": 0.9619, "test_episode_psnr": 30.275,
                 "test_episode_ssim": 0.946, "gaussians": 37380, "iterations": 1000, "init": "sfm",
                 "eef_from_cam_source": "sfm"}
DEFAULT_EMBED = {"renderer": "splat", "rendering_gap": 1.001, "auroc_far": 0.9766, "auroc_far_in_view": 0.971,
                 "far_in_view": 147, "d2_median": {"test_real": 36.055, "test_render": 36.093, "far": 520.953,
                                                   "far_in_view": 499.802}}
# Issue 17's robosuite Lift run that shipped a useless safe set.
GARBAGE_SPLAT = {**DEFAULT_SPLAT, "heldout_psnr": 9.7, "heldout_ssim": 0.31, "test_episode_psnr": 9.1,
                 "test_episode_ssim": 0.25, "init": "random"}
GARBAGE_EMBED = {"renderer": "splat", "rendering_gap": 51.33, "auroc_far": 0.56, "auroc_far_in_view": 0.56,
                 "far_in_view": 200, "d2_median": {"test_real": 15.0, "test_render": 770.0, "far": 790.0,
                                                   "far_in_view": 790.0}}
# Session 32's Lift run, Diffusion Policy's encoder: views that do not see the goal look familiar (a blank table puts
# the spatial softmax's keypoints near their mean), but FOV is zero there; the views that see the goal separate.
LIFT_DP_EMBED = {"renderer": "splat", "rendering_gap": 0.9612, "auroc_far": 0.7453, "auroc_far_in_view": 0.8813,
                 "far_in_view": 145, "d2_median": {"test_real": 13.787, "test_render": 13.252, "far": 21.085,
                                                   "far_in_view": 29.123}}


def test_splat_gate_passes_the_default_and_stops_garbage_with_the_numbers() -> None:
    cfg = SplatConfig()
    splat_gate(DEFAULT_SPLAT, cfg)
    with pytest.raises(SplatQualityError) as err:
        splat_gate(GARBAGE_SPLAT, cfg)
    msg = str(err.value)
    assert isinstance(err.value, SafesetInputError)
    for part in ("held-out frame PSNR 9.7 dB < splat.min_heldout_psnr = 20 dB", "SSIM 0.31 < splat.min_heldout_ssim",
                 "test-episode PSNR 9.1 dB < splat.min_test_episode_psnr = 18 dB", "init 'random'",
                 "splat.train.iterations", "eef_from_cam", "mask", "Nothing was written"):
        assert part in msg, msg
    splat_gate(GARBAGE_SPLAT, SplatConfig(min_heldout_psnr=0, min_heldout_ssim=0, min_test_episode_psnr=0))  # off


def test_splat_gate_without_heldout_frames_checks_the_test_episodes() -> None:
    cfg = SplatConfig(heldout_every=0)
    no_heldout = {**DEFAULT_SPLAT, "heldout_psnr": None, "heldout_ssim": None}
    splat_gate(no_heldout, cfg)
    with pytest.raises(SplatQualityError, match=r"test-episode PSNR 12 dB < splat.min_test_episode_psnr") as err:
        splat_gate({**no_heldout, "test_episode_psnr": 12.0}, cfg)
    assert "min_heldout" not in str(err.value)
    # Held-out frames that fit with unseen episodes that do not: the message says the splat overfits the paths.
    with pytest.raises(SplatQualityError, match="only learned the training paths"):
        splat_gate({**DEFAULT_SPLAT, "test_episode_psnr": 12.0}, SplatConfig())


def test_embed_gate_passes_the_default_and_stops_garbage_with_the_numbers() -> None:
    cfg = EmbedConfig()
    embed_gate(DEFAULT_EMBED, cfg)
    with pytest.raises(EmbedQualityError) as err:
        embed_gate(GARBAGE_EMBED, cfg)
    msg = str(err.value)
    for part in ("rendering gap x51.33 > embed.max_rendering_gap = 3", "median D^2 770 of the test splat renders "
                 "against 15 of the real test frames", "auroc_far_in_view 0.56 < embed.min_auroc_far = 0.75",
                 "of the 200 views",
                 "splat.train.iterations", "embed.tap=pooled", "Nothing was written"):
        assert part in msg, msg
    # Each gate alone, and both off.
    with pytest.raises(EmbedQualityError, match="max_rendering_gap") as err:
        embed_gate({**DEFAULT_EMBED, "rendering_gap": 3.5}, cfg)
    assert "auroc_far" not in str(err.value)
    with pytest.raises(EmbedQualityError, match="min_auroc_far") as err:
        embed_gate({**DEFAULT_EMBED, "auroc_far_in_view": 0.7}, cfg)
    assert "rendering gap" not in str(err.value)
    # The gate reads the views that see the goal: Lift's DP encoder passes at 0.88 with 0.75 over every far view.
    embed_gate(LIFT_DP_EMBED, cfg)
    with pytest.raises(EmbedQualityError, match="auroc_far_in_view 0.7 < embed.min_auroc_far"):
        embed_gate({**LIFT_DP_EMBED, "auroc_far": 0.9, "auroc_far_in_view": 0.7}, cfg)
    embed_gate(GARBAGE_EMBED, EmbedConfig(min_auroc_far=0, max_rendering_gap=0))


@pytest.mark.parametrize("bad", [{"min_heldout_psnr": -1.0}, {"min_heldout_ssim": 1.5},
                                 {"min_test_episode_psnr": -5.0}])
def test_splat_gate_config_validation(bad: dict) -> None:
    with pytest.raises(ConfigError, match=next(iter(bad))):
        SplatConfig(**bad)


@pytest.mark.parametrize("bad", [{"min_auroc_far": 1.2}, {"max_rendering_gap": -1.0}])
def test_embed_gate_config_validation(bad: dict) -> None:
    with pytest.raises(ConfigError, match=next(iter(bad))):
        EmbedConfig(**bad)


def _tree_digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_splat_stage_stops_a_poor_splat_and_keeps_the_previous_output(tmp_path: Path, tiny_synthetic) -> None:
    """A 12-iteration splat of the tiny store (about 10 dB) is written with the gate off and stopped by the
    default gate, the earlier output left byte for byte; without held-out frames only the test episodes count."""
    import json

    from pipeline.demo_store import assign_seeded_splits, write_demo_store
    from pipeline.splat.train import TrainConfig
    from stages.splat import run

    store = write_demo_store(assign_seeded_splits(tiny_synthetic[1]), tmp_path / "demos.zarr")
    base = dict(demos=store, sfm_dir=tmp_path / "no_sfm", out_dir=tmp_path / "splat", heldout_every=4,
                init_max_points=1500, novel_views=2, compare_images=1,
                train=TrainConfig(iterations=12, densify_start=5, densify_every=5))
    off = dict(min_heldout_psnr=0.0, min_heldout_ssim=0.0, min_test_episode_psnr=0.0)
    run(SplatConfig(**base, **off))
    before = _tree_digest(tmp_path / "splat")
    m = json.loads((tmp_path / "splat" / "metrics.json").read_text())
    assert m["heldout_psnr"] < SplatConfig.min_heldout_psnr and m["test_episode_psnr"] < 18.0, m

    with pytest.raises(SplatQualityError) as err:
        run(SplatConfig(**base))
    msg = str(err.value)
    # The same seed trains the same splat: the message quotes what the gated-off run measured.
    assert f"held-out frame PSNR {m['heldout_psnr']:g} dB < splat.min_heldout_psnr = 20 dB" in msg, msg
    assert f"test-episode PSNR {m['test_episode_psnr']:g} dB < splat.min_test_episode_psnr" in msg, msg
    assert _tree_digest(tmp_path / "splat") == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos.zarr", "splat"]  # no temporary folder left

    with pytest.raises(SplatQualityError) as err:
        run(SplatConfig(**{**base, "heldout_every": 0}, min_heldout_psnr=99.0, min_test_episode_psnr=30.0))
    assert "splat.min_test_episode_psnr = 30 dB" in str(err.value) and "min_heldout" not in str(err.value)
    assert _tree_digest(tmp_path / "splat") == before
