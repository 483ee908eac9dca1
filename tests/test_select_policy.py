"""scripts/select_policy.py: policy runs compared by embed's gate numbers on train and calib episodes only."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from pipeline.demo_store import DemoError, assign_seeded_splits
from scripts import select_policy


def test_the_selection_store_halves_calib_and_leaves_test_out(tiny_synthetic) -> None:
    _, ds = tiny_synthetic
    ds = dataclasses.replace(ds, train=["demo_000"], calib=["demo_001", "demo_002"], test=[])
    ds = dataclasses.replace(ds, episodes=[*ds.episodes, dataclasses.replace(ds.episodes[0], name="demo_003")],
                             test=["demo_003"])
    sel = select_policy.selection_store(ds, seed=0)
    assert [e.name for e in sel.episodes] == ["demo_000", "demo_001", "demo_002"]
    assert sel.train == ["demo_000"] and sel.test != [] and sel.calib != []
    assert sorted(sel.calib + sel.test) == ["demo_001", "demo_002"]
    # The halving is seeded: some seed puts the other episode in test.
    assert {select_policy.selection_store(ds, seed=s).test[0] for s in range(8)} == {"demo_001", "demo_002"}
    with pytest.raises(DemoError, match="split 'calib' has 1 episode"):
        select_policy.selection_store(dataclasses.replace(ds, calib=["demo_001"], train=["demo_000", "demo_002"]))


def test_the_rule_takes_the_best_passing_candidate() -> None:
    rows = [{"auroc_far_in_view": 0.95, "passes": False}, {"auroc_far_in_view": 0.80, "passes": True},
            {"auroc_far_in_view": 0.85, "passes": True}, {"auroc_far_in_view": 0.85, "passes": True}]
    assert select_policy.choose(rows) == 2  # 0 fails its gap; 2 and 3 tie: the first listed
    assert select_policy.choose([{**r, "passes": False} for r in rows]) is None


def test_passes_applies_the_stage_gates() -> None:
    from stages.embed import EmbedConfig

    cfg = EmbedConfig(min_auroc_far=0.75, max_rendering_gap=3.0)
    metrics = {"d2_median": {"test_render": 60.0, "test_real": 30.0, "far_in_view": 200.0}, "renderer": "splat",
               "rendering_gap": 2.0, "auroc_far_in_view": 0.8, "far_in_view": 100}
    assert select_policy.passes(metrics, cfg)
    assert not select_policy.passes({**metrics, "auroc_far_in_view": 0.7}, cfg)
    assert not select_policy.passes({**metrics, "rendering_gap": 3.5}, cfg)
    assert not select_policy.passes({**metrics, "auroc_far_in_view": None}, cfg)  # no far view sees the goal


@pytest.mark.slow
def test_selection_never_reads_the_test_episodes(tmp_path: Path) -> None:
    """Two briefly trained policies on a small synthetic config; the numbers compared are the embed stage's on the
    selection store, and scrambling the test episodes' frames and poses changes none of them."""
    pytest.importorskip("torch")
    from pipeline.demo_store import write_demo_store
    from pipeline.policy import BCModelConfig, BCTrainConfig
    from pipeline.sources.synthetic import SyntheticConfig, make_synthetic
    from stages.embed import EmbedConfig
    from stages.policy import PolicyConfig
    from stages.policy import run as run_policy

    ds = make_synthetic(SyntheticConfig(n_demos=10, frames=16, width=64, height=64, supersample=1), progress=False)
    ds = assign_seeded_splits(ds, 0.3, 0.2)  # 5 train, 3 calib, 2 test
    write_demo_store(ds, tmp_path / "demos.zarr")
    policies = []
    for seed in (0, 1):
        run_policy(PolicyConfig(demos=tmp_path / "demos.zarr", out_dir=tmp_path / f"policy{seed}",
                                model=BCModelConfig(hidden=(64,)),
                                train=BCTrainConfig(steps=20, batch_size=16, head_steps=20, log_every=10, seed=seed)))
        policies.append(tmp_path / f"policy{seed}" / "model")
    cfg = EmbedConfig(demos=tmp_path / "demos.zarr", splat=tmp_path / "no_splat.ply", alignment=tmp_path / "none.json",
                      n_perturbed=40, n_step_views=20, min_auroc_far=0.5, max_rendering_gap=100.0)
    sc = select_policy.SelectPolicyConfig(policies=tuple(policies), out=tmp_path / "select.json")
    result = select_policy.select(sc, cfg)

    rng = np.random.default_rng(0)
    scrambled = dataclasses.replace(ds, episodes=[
        dataclasses.replace(e, images=rng.integers(0, 256, e.images.shape, dtype=np.uint8),
                            world_from_eef=e.world_from_eef[::-1].copy()) if e.name in ds.test else e
        for e in ds.episodes])
    write_demo_store(scrambled, tmp_path / "scrambled.zarr")
    again = select_policy.select(sc, dataclasses.replace(cfg, demos=tmp_path / "scrambled.zarr"))
    assert again["candidates"] == result["candidates"] and again["chosen"] == result["chosen"]

    assert result["episodes"]["train"] == ds.train
    assert sorted(result["episodes"]["calib"] + result["episodes"]["test"]) == sorted(ds.calib)
    rows = result["candidates"]
    assert [r["policy"] for r in rows] == [str(p) for p in policies]
    assert rows[0]["auroc_far_in_view"] != rows[1]["auroc_far_in_view"]  # two training runs, two encoders
    for r in rows:
        assert 0.0 <= r["auroc_far_in_view"] <= 1.0 and r["rendering_gap"] > 0
        assert r["passes"] == (r["auroc_far_in_view"] >= 0.5 and r["rendering_gap"] <= 100.0)
    best = select_policy.choose(rows)
    assert result["chosen"] == (None if best is None else rows[best]["policy"])
    if result["chosen"] is not None:
        assert max(r["auroc_far_in_view"] for r in rows if r["passes"]) == rows[best]["auroc_far_in_view"]
