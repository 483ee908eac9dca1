"""tau and the off-node margin (pipeline.calibration) against a brute-force reference on synthetic probes.

The probes' directly scored s is known; the grid's interpolated rho errs upward on a share of them (what the
off-node margin must cover). Every number calibrate returns is recomputed here from its definition."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.calibration import (
    CalibrationError,
    GridTerms,
    calibrate,
    margin_candidates,
    probe_floor,
    probe_shortfall,
    smallest_margin,
    tau_candidates,
)
from pipeline.scoring import PoseScores, ScoreParams


def _scene(n_probes: int, seed: int = 0, optimistic: float = 0.3):
    """Probes with s uniform in [0, 1] whose grid rho is s + noise, ``optimistic`` of them 0.15 too high; demo
    states scored high with a grid a little below."""
    rng = np.random.default_rng(seed)
    s = rng.random(n_probes)
    rho = np.clip(s + rng.normal(0, 0.02, n_probes) + 0.15 * (rng.random(n_probes) < optimistic), 0, 1)
    ones = np.ones(n_probes)
    probes = GridTerms(fov=ones, rho=rho, m_low=ones)
    direct = PoseScores(fov=ones, visible=np.ones(n_probes, bool), recog=s, m_low=ones)
    demo_s = rng.uniform(0.3, 1.0, 400)
    demos = GridTerms(fov=np.ones(400), rho=demo_s - 0.05, m_low=np.ones(400))
    return probes, direct, demos


def _brute(probes: GridTerms, direct: PoseScores, demos: GridTerms, p: ScoreParams):
    """The definition, written out: the largest tau whose smallest admissible margin keeps inside_fraction."""
    for tau in np.linspace(p.tau_min, 1.0, 200)[::-1]:
        for margin in np.arange(0.0, p.max_margin + 1e-12, 0.0025):
            inside = probes.fov * probes.rho - tau - margin >= 0
            n, k = inside.sum(), (inside & (direct.s - tau < 0)).sum()
            if (k + 1) / (n + 1) <= p.false_inside_target:
                if np.mean(demos.rho - tau - margin >= 0) >= p.inside_fraction:
                    return tau, margin, n, k
                break
    return None


def test_calibrate_matches_the_definition_by_brute_force():
    probes, direct, demos = _scene(3000)
    p = ScoreParams(false_inside_target=0.05, inside_fraction=0.9)
    cal = calibrate(demos, probes, direct, p)
    tau, margin, n, k = _brute(probes, direct, demos, p)
    assert cal.tau == pytest.approx(tau) and cal.margin == pytest.approx(margin)
    assert (cal.calib_probes_inside, cal.calib_false_inside) == (n, k)
    assert cal.tau_grid == pytest.approx(tau + margin)
    # what it promises, measured on the probes: the false-inside share is under target at tau_grid
    inside = probes.rho >= cal.tau_grid
    assert (np.sum(inside & (direct.s < cal.tau)) + 1) / (inside.sum() + 1) <= p.false_inside_target
    assert np.mean(demos.rho >= cal.tau_grid) >= p.inside_fraction
    # the optimistic probes need a margin: without one the grid calls some truly-outside probes inside
    assert cal.margin > 0


def test_smallest_margin_takes_the_direct_h_at_that_tau():
    probes, direct, _ = _scene(2000, seed=1)
    margins = margin_candidates(0.3)
    got = smallest_margin(probes, direct.h(0.4, 0.5), 0.4, 0.5, 0.05, margins)
    assert got is not None
    margin, n, k = got
    i = int(np.flatnonzero(margins == margin)[0])
    assert (k + 1) / (n + 1) <= 0.05
    if i > 0:  # the next smaller margin misses the target
        inside = probes.rho - 0.4 - margins[i - 1] >= 0
        assert (np.sum(inside & (direct.s < 0.4)) + 1) / (inside.sum() + 1) > 0.05
    # a direct h everywhere outside: no margin brings the false-inside share under target
    assert smallest_margin(probes, -np.ones(2000), 0.4, 0.5, 0.05, margins) is None


def test_candidate_grids_span_their_ranges():
    t = tau_candidates(0.05)
    assert t[0] == 1.0 and t[-1] == pytest.approx(0.05) and np.all(np.diff(t) < 0) and len(t) == 200
    m = margin_candidates(0.3)
    assert m[0] == 0.0 and m[-1] == pytest.approx(0.3) and np.allclose(np.diff(m), 0.0025)


@pytest.mark.parametrize(("target", "floor"), [(0.02, 49), (0.1, 9), (0.05, 19), (0.5, 1)])
def test_probe_floor_is_the_fewest_inside_probes_that_can_meet_the_target(target, floor):
    assert probe_floor(target) == floor
    assert 1 / (floor + 1) <= target + 1e-12 and 1 / floor > target  # floor inside, none truly outside: just meets it


def test_too_few_probes_inside_set_the_margin():
    """With few probes the margin must reach where no truly-outside probe is inside (k = 0), whatever the
    grid's error rate; with many it stops where the rate meets the target."""
    p = ScoreParams(false_inside_target=0.02, inside_fraction=0.9)
    few = calibrate(*_demos_last(*_scene(90, seed=2, optimistic=0.05)), p)
    many = calibrate(*_demos_last(*_scene(20000, seed=2, optimistic=0.05)), p)
    assert few.calib_false_inside == 0 and few.calib_probes_inside < 3 * probe_floor(0.02)
    assert many.calib_false_inside > 0 and many.calib_probes_inside > 3 * probe_floor(0.02)
    assert many.tau_grid < few.tau_grid  # more probes: a larger shipped set for the same target
    # the score stage warns for the first and not for the second, naming the counts and the parameter
    msg = probe_shortfall(few, 0.02)
    assert msg is not None and f"only {few.calib_probes_inside} calib probes" in msg and "the 49 " in msg
    assert "score.scoring.n_probes" in msg and f"({few.margin:.4f})" in msg
    assert probe_shortfall(many, 0.02) is None


def _demos_last(probes, direct, demos):
    return demos, probes, direct


def test_no_tau_keeps_the_demos_inside_is_one_clear_error():
    probes, direct, demos = _scene(3000)
    demos = GridTerms(demos.fov, np.zeros_like(demos.rho), demos.m_low)  # the grid leaves every demo state out
    with pytest.raises(CalibrationError, match="no tau in .* keeps 95% of the calib demo states inside"):
        calibrate(demos, probes, direct, ScoreParams())
