"""Choose among policy training runs on the train and calib episodes alone, by embed's own gate numbers.

embed's quality gate reports on the test episodes, and whether a recipe passes it can depend on the training run
(Lift: three runs of one recipe gave auroc_far_in_view 0.84, 0.68 and 0.82 against a gate of 0.75). Choosing the
run that passes on the test episodes would tune on the numbers that are reported. This runs the embed stage itself
(``params.yaml``'s embed section, its gates off) for each candidate policy on a copy of the demo store without its
test episodes, whose calib episodes are halved, at random with ``--seed``, into calib (RECOG's anchor) and test (the
AUROC and the rendering gap). The Gaussian is fitted on the same train frames as in the real run.

The rule, fixed before any candidate is measured: among the candidates whose selection numbers pass embed's gates
(``embed.max_rendering_gap``, ``embed.min_auroc_far``), the one with the highest ``auroc_far_in_view`` (a tie: the
first listed). None passes: exit status 1, with the table. The chosen policy then goes through the embed stage as
usual, whose gate still decides on the test episodes.

Usage, in the pipeline's folder (e.g. ``lift/``), with one policy folder per training run:
    python ../scripts/select_policy.py --policies artifacts/policy/model /tmp/policy_seed1/model \
        [--out artifacts/select_policy.json]
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

from pipeline.demo_store import DemoDataset, DemoError, read_demo_store, write_demo_store
from pipeline.io import write_json
from stages import embed
from stages.common import load_params, setup_logging

log = logging.getLogger("safeset.select_policy")

COMPARED = ("auroc_far_in_view", "rendering_gap", "auroc_1step", "auroc_2step", "auroc_far")


@dataclass
class SelectPolicyConfig:
    policies: tuple[Path, ...]
    """The candidates' policy folders (each a policy stage's ``model`` folder, with its encoder.json)."""
    out: Path = Path("artifacts/select_policy.json")
    """Where the candidates' selection numbers and the choice go."""
    seed: int = 0
    """Seed of the calib episodes' halving."""


def selection_store(ds: DemoDataset, seed: int = 0) -> DemoDataset:
    """A copy of ``ds`` (episodes shared) without its test episodes, the calib episodes halved at random into calib
    and test; train is unchanged. Raises DemoError when there are fewer than two calib episodes to halve."""
    calib = list(ds.calib)
    if len(calib) < 2:
        raise DemoError(f"split 'calib' has {len(calib)} episode(s); the selection halves it into calib and test, "
                        "which needs at least two: raise demos.split.calib_fraction or record more episodes")
    order = np.random.default_rng(seed).permutation(len(calib))
    half = len(calib) // 2
    sel_test, sel_calib = [calib[i] for i in sorted(order[:half])], [calib[i] for i in sorted(order[half:])]
    dropped = set(ds.test)
    return dataclasses.replace(ds, episodes=[e for e in ds.episodes if e.name not in dropped],
                               calib=sel_calib, test=sel_test)


def passes(metrics: dict, cfg: embed.EmbedConfig) -> bool:
    """Whether ``metrics`` (embed's metrics.json content) pass ``cfg``'s gates (embed.quality_gate's rule), with a
    far view that sees the goal to decide on (auroc_far_in_view not None)."""
    if metrics["auroc_far_in_view"] is None:
        return False
    try:
        embed.quality_gate(metrics, cfg)
    except embed.EmbedQualityError:
        return False
    return True


def choose(rows: list[dict]) -> int | None:
    """The index of the passing row with the highest auroc_far_in_view (the first of a tie); None if none passes."""
    best = None
    for i, r in enumerate(rows):
        if r["passes"] and (best is None or r["auroc_far_in_view"] > rows[best]["auroc_far_in_view"]):
            best = i
    return best


def select(sc: SelectPolicyConfig, cfg: embed.EmbedConfig) -> dict:
    """Measure every candidate on the selection store and apply the rule; returns what ``--out`` gets."""
    ds = read_demo_store(cfg.demos)
    sel = selection_store(ds, sc.seed)
    log.info("selection store: %d train, %d calib, %d test episodes (the demo store's %d test episodes left out)",
             len(sel.train), len(sel.calib), len(sel.test), len(ds.test))
    rows = []
    with tempfile.TemporaryDirectory(prefix="select_policy_") as tmp:
        store = write_demo_store(sel, Path(tmp) / "demos.zarr")
        for i, policy in enumerate(sc.policies):
            run_cfg = dataclasses.replace(cfg, demos=store, policy=Path(policy), out_dir=Path(tmp) / f"embed_{i}",
                                          min_auroc_far=0.0, max_rendering_gap=0.0)
            metrics = json.loads((embed.run(run_cfg) / "metrics.json").read_text())
            row = {"policy": str(policy), **{k: metrics[k] for k in COMPARED}, "passes": passes(metrics, cfg)}
            log.info("%s: auroc_far_in_view %.3f, rendering gap x%.2f, %s", policy, row["auroc_far_in_view"],
                     row["rendering_gap"], "passes" if row["passes"] else "fails")
            rows.append(row)
    best = choose(rows)
    return {"rule": "highest auroc_far_in_view among those passing embed's gates, on the calib episodes halved",
            "gates": {"min_auroc_far": cfg.min_auroc_far, "max_rendering_gap": cfg.max_rendering_gap},
            "episodes": {"train": sel.train, "calib": sel.calib, "test": sel.test}, "seed": sc.seed,
            "candidates": rows, "chosen": None if best is None else rows[best]["policy"]}


def main(sc: SelectPolicyConfig) -> int:
    setup_logging()
    result = select(sc, load_params(embed.EmbedConfig, "embed"))
    write_json(sc.out, result)
    for r in result["candidates"]:
        print(f"{r['policy']}: auroc_far_in_view {r['auroc_far_in_view']}, gap x{r['rendering_gap']}, one step "
              f"{r['auroc_1step']}, two steps {r['auroc_2step']}: {'passes' if r['passes'] else 'fails'}")
    print(f"chosen: {result['chosen']}" if result["chosen"] else "no candidate passes embed's gates on the calib "
          "episodes: train more runs or change the recipe")
    return 0 if result["chosen"] else 1


if __name__ == "__main__":
    sys.exit(main(tyro.cli(SelectPolicyConfig, description=__doc__.splitlines()[0])))
