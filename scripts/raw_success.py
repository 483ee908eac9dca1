"""Closed-loop success of the trained policy alone (mode raw), before any safe set: what the evaluate stage's raw
column would say, for a pipeline whose score stage stops at its gate.

The evaluate stage needs the safe-set artifact even for its raw column (it records every state's h). When the score
stage refuses to ship one (issue 14's lattice limit), this runs the same rollouts without it: the evaluate config of
``params.yaml`` (world, robosuite settings, conditions, seed set, rollouts), the policy in ``evaluate.policy``, the
demo store's frame check, :func:`stages.evaluate.rollout` in mode raw, and the stage's Wilson intervals; conditions
that share Clean's starts are compared with it by the stage's exact McNemar test, paired by seed. h is not
recorded (NaN). Conditions split over ``--workers`` processes (robosuite: one simulator per process).

Usage, in the pipeline's folder (e.g. ``lift/`` after ``dvc repro lift/dvc.yaml:policy``):
    python ../scripts/raw_success.py [--workers 2] [--out artifacts/eval_raw.json]
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

from pipeline.io import write_json
from stages import evaluate
from stages.common import load_params, setup_logging

log = logging.getLogger("safeset.raw_success")


@dataclass
class RawSuccessConfig:
    workers: int = 2
    """Processes; each runs whole conditions."""
    out: Path = Path("artifacts/eval_raw.json")
    """Where the per-condition successes, intervals and wall times go."""


class _NoSafeSet:
    """Stands in for the artifact in mode raw: h is not known (NaN)."""

    def h(self, pos: np.ndarray, quat: np.ndarray) -> float:
        return float("nan")


def _condition(cond: str) -> dict:
    cfg = load_params(evaluate.EvaluateConfig, "evaluate")
    from pipeline.demo_store import read_demo_store
    from stages.score import _set_threads

    _set_threads(cfg.threads)  # torch's threads per process, as the evaluate stage sets them (default 1)

    ds = read_demo_store(cfg.demos, load_images=False)
    backend = (evaluate._robosuite_backend(cfg, ds) if cfg.backend == "robosuite"
               else evaluate._tabletop_backend(cfg, ds))
    agent = evaluate.Agent(evaluate.load_policy(cfg.policy))
    t0, wins = time.perf_counter(), []
    for seed in cfg.seeds:
        ep = backend.episode(cond, seed)
        r = evaluate.rollout(ep.world, agent, _NoSafeSet(), ep.start, "raw", None, ep.push, cfg.recovery_steps)
        wins.append(bool(r["success"]))
    lo, hi = evaluate.wilson_interval(sum(wins), len(wins))
    return {"condition": cond, "successes": int(sum(wins)), "n": len(wins), "ci95": [lo, hi],
            "seeds": [cfg.seeds[0], cfg.seeds[-1]], "success_by_seed": wins,
            "wall_time_s": round(time.perf_counter() - t0, 1)}


def against_clean(rows: list[dict]) -> dict[str, dict]:
    """Exact McNemar of each condition that starts as Clean does (not in ``evaluate.OOD_START``: the same seed gives
    the same start and cube, the distractors aside) against Clean, paired by seed; {} without a Clean row."""
    by_cond = {r["condition"]: r["success_by_seed"] for r in rows}
    if "clean" not in by_cond:
        return {}
    return {cond: evaluate.mcnemar_exact(by_cond["clean"], wins) for cond, wins in by_cond.items()
            if cond != "clean" and cond not in evaluate.OOD_START}


def main(rc: RawSuccessConfig) -> None:
    setup_logging()
    cfg = load_params(evaluate.EvaluateConfig, "evaluate")
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=rc.workers) as pool:
        futures = [pool.submit(_condition, cond) for cond in cfg.conditions]
        for fut in as_completed(futures):  # a line per finished condition: a 50-rollout cell takes minutes
            r = fut.result()
            log.info("%s: %d/%d (%.1f s)", r["condition"], r["successes"], r["n"], r["wall_time_s"])
        rows = [fut.result() for fut in futures]  # in the params' order
    out = {"policy": str(cfg.policy), "backend": cfg.backend, "rows": rows, "against_clean": against_clean(rows),
           "wall_time_s": round(time.perf_counter() - t0, 1), "workers": rc.workers}
    write_json(rc.out, out)
    for r in rows:
        print(f"{r['condition']}: {r['successes']}/{r['n']} [{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}] "
              f"({r['wall_time_s']} s)")
    for cond, m in out["against_clean"].items():
        print(f"{cond} against clean: {m['losses']} lost, {m['gains']} gained, exact McNemar p = {m['p_value']:.3g}")
    print(f"wall time {out['wall_time_s']} s on {rc.workers} processes")


if __name__ == "__main__":
    main(tyro.cli(RawSuccessConfig, description=__doc__.splitlines()[0]))
