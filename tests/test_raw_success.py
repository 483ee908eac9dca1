"""scripts/raw_success.py's driver: conditions fan out over processes, a log line per finished one, rows in order."""

from __future__ import annotations

import json
import logging
from pathlib import Path

from scripts import raw_success

ROOT = Path(__file__).resolve().parents[1]


def _fake_condition(cond: str) -> dict:
    """Stands in for the rollouts: a condition's row, with as many successes as its name has letters."""
    return {"condition": cond, "successes": len(cond), "n": 50, "ci95": [0.0, 1.0], "wall_time_s": 0.0,
            "success_by_seed": [True] * len(cond) + [False] * (50 - len(cond))}


def test_rows_follow_the_params_and_each_condition_is_logged(tmp_path, monkeypatch, caplog):
    monkeypatch.chdir(ROOT)  # the root params.yaml: its evaluate.conditions
    monkeypatch.setattr(raw_success, "_condition", _fake_condition)
    out = tmp_path / "eval_raw.json"
    with caplog.at_level(logging.INFO, logger="safeset.raw_success"):
        raw_success.main(raw_success.RawSuccessConfig(workers=2, out=out))
    cfg = raw_success.load_params(raw_success.evaluate.EvaluateConfig, "evaluate")
    rows = json.loads(out.read_text())["rows"]
    assert [r["condition"] for r in rows] == list(cfg.conditions)
    assert [r["successes"] for r in rows] == [len(c) for c in cfg.conditions]
    logged = [m for m in caplog.messages if "/50" in m]
    assert sorted(logged) == sorted(f"{c}: {len(c)}/50 (0.0 s)" for c in cfg.conditions)


def test_conditions_that_start_as_clean_are_paired_with_it():
    row = lambda cond, wins: {"condition": cond, "success_by_seed": wins}  # noqa: E731
    rows = [row("clean", [True, True, True, False, False]), row("cluttered", [True, False, False, True, False]),
            row("ood1", [False] * 5), row("ood2", [True, True, True, False, False])]
    out = raw_success.against_clean(rows)
    assert set(out) == {"cluttered", "ood2"}  # ood1 starts elsewhere: not paired
    assert (out["cluttered"]["losses"], out["cluttered"]["gains"]) == (2, 1)  # seeds 1, 2 lost; seed 3 gained
    assert out["cluttered"]["p_value"] == 1.0  # 1 of 3 discordant pairs: two-sided binomial p = 1
    assert (out["ood2"]["losses"], out["ood2"]["gains"], out["ood2"]["p_value"]) == (0, 0, 1.0)
    assert raw_success.against_clean(rows[1:]) == {}
