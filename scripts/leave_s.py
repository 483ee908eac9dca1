"""Does leaving S go with failing? The paper's premise, tested on an evaluate stage's ``rollouts.json``.

For every condition, each raw rollout either leaves S (a counted state with stored h < -h_tol: the stage's own
violation rule, so push windows and outside starts before entry are not counted) or stays in it. Fisher's exact
test asks whether the two groups succeed at different rates (two-sided). The safe rollouts are paired with the raw
ones by seed, and the table splits the paired outcomes by whether the raw rollout left S: the filter can only help
where the raw policy leaves S and fails.

Usage, in the pipeline's folder (e.g. ``lift/`` after ``dvc repro lift/dvc.yaml:evaluate``):
    python ../scripts/leave_s.py [--rollouts artifacts/eval/rollouts.json] [--out artifacts/eval/leave_s.json]
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro
from scipy.stats import fisher_exact

from pipeline.io import write_json
from stages.evaluate import mcnemar_exact, paired_by_seed


@dataclass
class LeaveSConfig:
    rollouts: Path = Path("artifacts/eval/rollouts.json")
    """The evaluate stage's rollouts.json."""
    out: Path | None = None
    """Where the numbers go as JSON (none: printed only)."""


def left_s(record: dict, h_tol: float) -> bool:
    """Whether a rollout has a counted state with stored h below -h_tol."""
    h, counted = np.asarray(record["h"], float), np.asarray(record["counted"], bool)
    return bool(np.any(h[counted] < -h_tol))


def condition_summary(raw: list[dict], safe: list[dict] | None, h_tol: float) -> dict:
    """Success by leaving S (raw), Fisher's p, and the raw -> safe outcomes split by it (paired by seed)."""
    raw = sorted(raw, key=lambda r: r["seed"])  # the order of paired_by_seed's successes
    left = np.array([left_s(r, h_tol) for r in raw])
    ok = np.array([bool(r["success"]) for r in raw])
    table = [[int(np.sum(left & ok)), int(np.sum(left & ~ok))], [int(np.sum(~left & ok)), int(np.sum(~left & ~ok))]]
    out = {"n": len(raw), "left": int(left.sum()), "left_success": table[0][0], "stayed_success": table[1][0],
           "fisher_p": float(fisher_exact(table).pvalue) if 0 < left.sum() < len(raw) else None}
    if safe is not None:
        _, safe_ok = paired_by_seed(raw, safe)
        for name, mask in (("left", left), ("stayed", ~left)):
            m = mcnemar_exact(ok[mask], safe_ok[mask])
            out[f"{name}_raw_to_safe"] = {"gained": m["gains"], "lost": m["losses"]}
    return out


def main(cfg: LeaveSConfig) -> dict:
    data = json.loads(cfg.rollouts.read_text())
    h_tol = float(data["h_tol"])
    result = {}
    for cond, by_mode in data["rollouts"].items():
        if "raw" not in by_mode:
            raise ValueError(f"{cfg.rollouts}: condition {cond!r} has no raw rollouts")
        result[cond] = condition_summary(by_mode["raw"], by_mode.get("safe"), h_tol)
    print("| condition | raw left S | success if left | success if stayed | Fisher p | "
          "left: safe gained / lost | stayed: safe gained / lost |")
    print("|---|---|---|---|---|---|---|")
    for cond, s in result.items():
        stayed = s["n"] - s["left"]
        p = "n/a" if s["fisher_p"] is None else f"{s['fisher_p']:.2g}"
        pair = {k: f"{s[k]['gained']} / {s[k]['lost']}" if k in s else "n/a"
                for k in ("left_raw_to_safe", "stayed_raw_to_safe")}
        print(f"| {cond} | {s['left']}/{s['n']} | {s['left_success']}/{s['left']} | {s['stayed_success']}/{stayed} "
              f"| {p} | {pair['left_raw_to_safe']} | {pair['stayed_raw_to_safe']} |")
    if cfg.out is not None:
        write_json(cfg.out, result)
    return result


if __name__ == "__main__":
    main(tyro.cli(LeaveSConfig))
