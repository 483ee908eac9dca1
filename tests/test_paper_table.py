"""scripts/paper_table.py: the paper's rows pooled over (condition, seed) pairs, on rollouts built by hand."""

from __future__ import annotations

import json

import pytest
from scipy.stats import binomtest

from scripts.paper_table import PaperTableConfig, main, paired_wins, pooled_row


def _recs(wins: list[bool], first_seed: int = 100) -> list[dict]:
    return [{"seed": first_seed + i, "success": w} for i, w in enumerate(wins)]


def _rollouts() -> dict:
    # Clean: safe gains seeds 1, 2 and loses 3. OOD-I: safe gains 0. OOD-II: safe gains 1, 4. Cluttered: not pooled.
    return {
        "clean": {"raw": _recs([True, False, False, True, True]), "safe": _recs([True, True, True, False, True])},
        "cluttered": {"raw": _recs([False] * 5), "safe": _recs([True] * 5)},
        "ood1": {"raw": _recs([False, False, False, False]), "safe": _recs([True, False, False, False])},
        "ood2": {"raw": _recs([True, False, False, False, False]), "safe": _recs([True, True, False, False, True])},
    }


def test_the_pooled_row_counts_every_pair_of_its_conditions():
    row = pooled_row(_rollouts(), ("ood1", "ood2"))
    assert row["n"] == 9 and row["raw"]["successes"] == 1 and row["safe"]["successes"] == 4
    assert (row["safe_vs_raw"]["gains"], row["safe_vs_raw"]["losses"]) == (3, 0)
    # The exact McNemar test is the two-sided binomial test of the discordant pairs.
    assert row["safe_vs_raw"]["p_value"] == pytest.approx(binomtest(3, 3, 0.5).pvalue)
    assert row["raw"]["ci95"][0] < 1 / 9 < row["raw"]["ci95"][1]


def test_pairs_are_matched_by_seed_and_must_match():
    by_mode = {"raw": _recs([True, False]), "safe": list(reversed(_recs([False, True])))}
    assert paired_wins(by_mode, "clean") == ([True, False], [False, True])
    with pytest.raises(ValueError, match="condition .clean.: raw and safe rollouts are not paired by seed"):
        paired_wins({"raw": _recs([True]), "safe": _recs([True], first_seed=7)}, "clean")
    with pytest.raises(ValueError, match="no safe rollouts"):
        paired_wins({"raw": _recs([True])}, "clean")
    with pytest.raises(ValueError, match="no condition 'ood2'"):
        pooled_row({"clean": by_mode}, ("ood2",))


def test_main_prints_the_paper_beside_the_run(tmp_path, capsys):
    path = tmp_path / "rollouts.json"
    path.write_text(json.dumps({"h_tol": 0.0, "rollouts": _rollouts()}))
    rows = main(PaperTableConfig(rollouts=path, out=tmp_path / "paper_table.json"))
    assert rows["Clean"]["paper"] == {"raw": 0.70, "safe": 0.99}
    assert (rows["Clean"]["safe_vs_raw"]["gains"], rows["Clean"]["safe_vs_raw"]["losses"]) == (2, 1)
    assert json.loads((tmp_path / "paper_table.json").read_text()) == json.loads(json.dumps(rows))
    every = rows["Every condition"]  # 19 pairs; safe gains 2 + 5 + 1 + 2 and loses 1
    assert every["n"] == 19 and (every["safe_vs_raw"]["gains"], every["safe_vs_raw"]["losses"]) == (10, 1)
    assert every["paper"] == {"raw": None, "safe": None}
    out = capsys.readouterr().out
    assert "| Every condition | – | – | 4/19" in out
    assert "| Clean | 0.70 | 0.99 | 3/5 = 0.60" in out and "| OOD-I + II | 0.35 | 0.89 | 1/9 = 0.11" in out
