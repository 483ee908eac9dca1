"""The paper's Table 2 beside an evaluate stage's ``rollouts.json``: Clean, and OOD-I + II pooled, raw against safe.

The paper (Diffusion Policy on robomimic Lift) reports success for Clean and for OOD-I and OOD-II together. This
pools the rollouts of the named conditions the same way: each (condition, start seed) is one pair of a raw and a safe
rollout, so the pooled cell has Wilson 95 % intervals and an exact McNemar test over every pair of its conditions
(the evaluate stage's ``wilson_interval`` and ``mcnemar_exact``). A last row pools every condition in the file: one
test of the filter over all of them, where the per-condition tests are five.

Usage, in the pipeline's folder (e.g. ``lift/`` after ``dvc repro lift/dvc.yaml:evaluate``):
    python ../scripts/paper_table.py [--rollouts artifacts/eval/rollouts.json] [--out artifacts/eval/paper_table.json]
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import tyro

from pipeline.io import write_json
from stages.evaluate import mcnemar_exact, paired_by_seed, wilson_interval

# The paper's Table 2, Diffusion Policy on Lift: success rate raw -> with the filter, per row of conditions.
PAPER = {"Clean": (("clean",), 0.70, 0.99), "OOD-I + II": (("ood1", "ood2"), 0.35, 0.89)}


@dataclass
class PaperTableConfig:
    rollouts: Path = Path("artifacts/eval/rollouts.json")
    """The evaluate stage's rollouts.json (modes raw and safe)."""
    out: Path | None = None
    """Where the rows go as JSON (None: print only)."""


def paired_wins(by_mode: dict, condition: str) -> tuple[list[bool], list[bool]]:
    """(raw, safe) successes of ``condition``, ordered by start seed; ValueError unless both modes ran the same
    seeds."""
    for mode in ("raw", "safe"):
        if mode not in by_mode:
            raise ValueError(f"condition {condition!r} has no {mode} rollouts")
    raw, safe = paired_by_seed(by_mode["raw"], by_mode["safe"], context=f"condition {condition!r}: ")
    return raw.tolist(), safe.tolist()


def pooled_row(rollouts: dict, conditions: tuple[str, ...]) -> dict:
    """Successes, Wilson intervals and the exact McNemar test of safe against raw over every (condition, seed) pair
    of ``conditions``."""
    raw, safe = [], []
    for cond in conditions:
        if cond not in rollouts:
            raise ValueError(f"rollouts.json has no condition {cond!r} (it has {sorted(rollouts)})")
        r, s = paired_wins(rollouts[cond], cond)
        raw += r
        safe += s
    n = len(raw)
    return {"conditions": list(conditions), "n": n,
            "raw": {"successes": sum(raw), "rate": sum(raw) / n, "ci95": list(wilson_interval(sum(raw), n))},
            "safe": {"successes": sum(safe), "rate": sum(safe) / n, "ci95": list(wilson_interval(sum(safe), n))},
            "safe_vs_raw": mcnemar_exact(raw, safe)}


def main(cfg: PaperTableConfig) -> dict:
    rollouts = json.loads(cfg.rollouts.read_text())["rollouts"]
    rows = {}
    for name, (conditions, paper_raw, paper_safe) in PAPER.items():
        rows[name] = {**pooled_row(rollouts, conditions), "paper": {"raw": paper_raw, "safe": paper_safe}}
    # Every condition of the file together (the paper has no such row): one test instead of one per condition.
    rows["Every condition"] = {**pooled_row(rollouts, tuple(rollouts)), "paper": {"raw": None, "safe": None}}
    print("| conditions | paper raw | paper safe | here raw [Wilson 95 %] | here safe | safe vs raw (exact McNemar) |")
    print("|---|---|---|---|---|---|")
    for name, r in rows.items():
        cell = {m: f"{r[m]['successes']}/{r['n']} = {r[m]['rate']:.2f} [{r[m]['ci95'][0]:.2f}, {r[m]['ci95'][1]:.2f}]"
                for m in ("raw", "safe")}
        t = r["safe_vs_raw"]
        paper = {m: "–" if r["paper"][m] is None else f"{r['paper'][m]:.2f}" for m in ("raw", "safe")}
        print(f"| {name} | {paper['raw']} | {paper['safe']} | {cell['raw']} | {cell['safe']} | "
              f"{t['gains']} gained, {t['losses']} lost, p = {t['p_value']:.2g} |")
    if cfg.out is not None:
        write_json(cfg.out, rows)
    return rows


if __name__ == "__main__":
    main(tyro.cli(PaperTableConfig, description=__doc__.splitlines()[0]))
