"""scripts/leave_s.py: success split by whether the raw rollout left S, on rollouts built by hand."""

from __future__ import annotations

import json

import pytest
from scipy.stats import fisher_exact

from scripts.leave_s import LeaveSConfig, condition_summary, left_s, main

H_TOL = 1e-3


def _rec(seed: int, success: bool, h: list[float], counted: list[bool] | None = None) -> dict:
    return {"seed": seed, "success": success, "h": h, "counted": counted or [True] * len(h)}


def test_only_counted_states_below_the_tolerance_leave_s():
    assert left_s(_rec(0, True, [0.1, -0.01, 0.1]), H_TOL)
    assert not left_s(_rec(0, True, [0.1, -0.5 * H_TOL, 0.1]), H_TOL)  # within the tolerance
    assert not left_s(_rec(0, True, [0.1, -0.2, 0.1], [True, False, True]), H_TOL)  # a push window


def test_the_split_the_fisher_test_and_the_paired_outcomes():
    # 6 raw rollouts leave S (1 succeeds), 4 stay (4 succeed); safe gains 3 of the left ones and loses 1 stayed one.
    raw = [_rec(s, s == 0, [0.1, -0.1]) for s in range(6)] + [_rec(s, True, [0.1, 0.2]) for s in range(6, 10)]
    safe_ok = {0: True, 1: True, 2: True, 3: True, 4: False, 5: False, 6: True, 7: True, 8: True, 9: False}
    safe = [_rec(s, safe_ok[s], [0.1]) for s in reversed(range(10))]  # any order: paired by seed
    s = condition_summary(raw, safe, H_TOL)
    assert (s["n"], s["left"], s["left_success"], s["stayed_success"]) == (10, 6, 1, 4)
    assert s["fisher_p"] == pytest.approx(fisher_exact([[1, 5], [4, 0]]).pvalue)
    assert s["left_raw_to_safe"] == {"gained": 3, "lost": 0}
    assert s["stayed_raw_to_safe"] == {"gained": 0, "lost": 1}


def test_no_test_when_every_rollout_is_on_one_side():
    s = condition_summary([_rec(s, True, [0.1]) for s in range(3)], None, H_TOL)
    assert s["left"] == 0 and s["fisher_p"] is None and "left_raw_to_safe" not in s


def test_unpaired_seeds_are_refused():
    with pytest.raises(ValueError, match="not paired by seed"):
        condition_summary([_rec(0, True, [0.1])], [_rec(1, True, [0.1])], H_TOL)


def test_main_reads_rollouts_json_and_writes_the_summary(tmp_path, capsys):
    raw = [_rec(0, False, [-0.1]), _rec(1, True, [0.1])]
    path = tmp_path / "rollouts.json"
    path.write_text(json.dumps({"h_tol": H_TOL, "rollouts": {"clean": {"raw": raw, "safe": raw}}}))
    out = main(LeaveSConfig(rollouts=path, out=tmp_path / "leave_s.json"))
    assert out["clean"]["left"] == 1 and json.loads((tmp_path / "leave_s.json").read_text()) == out
    assert "| clean | 1/2 | 0/1 | 1/1 |" in capsys.readouterr().out
