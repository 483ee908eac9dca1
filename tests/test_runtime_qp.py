"""The exact filter QP against an independent solver (OSQP) and its defining properties."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from safeset.qp import solve_cbf_qp

osqp = pytest.importorskip("osqp")
sparse = pytest.importorskip("scipy.sparse")
linprog = pytest.importorskip("scipy.optimize").linprog

N = 6
FEAS_TOL = 1e-9  # constraint violation allowed for our exact solution (relative to |g| |u| scale)
LP_TOL = 1e-7  # accuracy of scipy's linprog (HiGHS) on the infeasible case
OPT_TOL = 1e-5  # agreement with OSQP (its own tolerance is ~1e-8; its solution may be slightly infeasible)

finite = st.floats(-5, 5, allow_nan=False, width=64)
vec = st.lists(finite, min_size=N, max_size=N).map(np.array)
# Entries below 1e-100 become 0: with |g_i| ~ 1e-162 the multiplier 1 / g_i^2 overflows and the QP reports
# "no_gradient" by design (safeset._kernels.qp_box), although a finite u exists.
tiny_to_zero = st.floats(-10, 10, allow_nan=False, allow_subnormal=False).map(lambda x: 0.0 if abs(x) < 1e-100 else x)
grad = st.lists(tiny_to_zero, min_size=N, max_size=N).map(np.array)
weights = st.lists(st.floats(0.1, 10), min_size=N, max_size=N).map(np.array)


@st.composite
def boxes(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray]:
    centre = np.array(draw(st.lists(st.floats(-2, 2), min_size=N, max_size=N)))
    half = np.array(draw(st.lists(st.floats(0.05, 3), min_size=N, max_size=N)))
    lo, hi = centre - half, centre + half
    # Some coordinates unbounded on one side.
    free_lo = draw(st.lists(st.booleans(), min_size=N, max_size=N))
    free_hi = draw(st.lists(st.booleans(), min_size=N, max_size=N))
    lo[np.array(free_lo) & (np.arange(N) % 3 == 0)] = -np.inf
    hi[np.array(free_hi) & (np.arange(N) % 3 == 1)] = np.inf
    return lo, hi


def objective(u: np.ndarray, u_nom: np.ndarray, w: np.ndarray) -> float:
    return float(np.sum(w * (u - u_nom) ** 2))


def osqp_solve(u_nom: np.ndarray, g: np.ndarray, b: float, w: np.ndarray, lo: np.ndarray | None,
               hi: np.ndarray | None) -> tuple[np.ndarray, str]:
    A = np.vstack([g[None], np.eye(N)]) if lo is not None else g[None]
    lower = np.r_[b, lo] if lo is not None else np.array([b])
    upper = np.r_[np.inf, hi] if hi is not None else np.array([np.inf])
    prob = osqp.OSQP()
    prob.setup(P=sparse.csc_matrix(np.diag(2 * w)), q=-2 * w * u_nom, A=sparse.csc_matrix(A), l=lower, u=upper,
               eps_abs=1e-10, eps_rel=1e-10, polishing=True, max_iter=200000, verbose=False)
    res = prob.solve()
    return np.asarray(res.x), str(res.info.status)


def check_against_osqp(u_nom: np.ndarray, g: np.ndarray, b: float, w: np.ndarray, lo: np.ndarray | None,
                       hi: np.ndarray | None) -> None:
    u, lam, status = solve_cbf_qp(u_nom, g, b, weights=w, u_min=lo, u_max=hi)
    scale = 1.0 + float(np.abs(g) @ np.abs(u)) + abs(b)
    if status == "infeasible":
        # Independent check: even the best bounded action cannot reach b ...
        best = -linprog(-g, bounds=list(zip(lo, hi, strict=True)), method="highs").fun
        assert best < b + FEAS_TOL * scale
        # ... and ours is that best action (HiGHS is accurate to about 1e-7).
        assert g @ u == pytest.approx(best, abs=LP_TOL * scale)
        assert np.all(u >= lo) and np.all(u <= hi)
        return
    assert status in ("inactive", "active")
    assert g @ u >= b - FEAS_TOL * scale, "constraint violated although feasible"
    if lo is not None:
        assert np.all(u >= lo) and np.all(u <= hi)
    ref, ref_status = osqp_solve(u_nom, g, b, w, lo, hi)
    assume(ref_status == "solved")
    f, f_ref = objective(u, u_nom, w), objective(ref, u_nom, w)
    assert f <= f_ref + OPT_TOL * (1 + f_ref)
    assert f == pytest.approx(f_ref, rel=OPT_TOL, abs=OPT_TOL)
    # Strong convexity: close objectives mean close minimizers.
    assert np.max(np.abs(u - ref)) < 1e-3 * (1 + np.max(np.abs(ref)))


@settings(max_examples=150, deadline=None)
@given(u_nom=vec, g=grad, b=st.floats(-20, 20), w=weights)
def test_unbounded_matches_osqp(u_nom: np.ndarray, g: np.ndarray, b: float, w: np.ndarray) -> None:
    assume(np.linalg.norm(g) > 0.05)
    check_against_osqp(u_nom, g, b, w, None, None)


@settings(max_examples=250, deadline=None)
@given(u_nom=vec, g=grad, b=st.floats(-20, 20), w=weights, box=boxes())
def test_bounded_matches_osqp(u_nom: np.ndarray, g: np.ndarray, b: float, w: np.ndarray,
                              box: tuple[np.ndarray, np.ndarray]) -> None:
    assume(np.linalg.norm(g) > 0.05)
    check_against_osqp(u_nom, g, b, w, *box)


@settings(max_examples=100, deadline=None)
@given(u_nom=vec, g=grad, w=weights, box=boxes(), slack=st.floats(0, 5))
def test_inactive_constraint_leaves_the_action(u_nom: np.ndarray, g: np.ndarray, w: np.ndarray,
                                               box: tuple[np.ndarray, np.ndarray], slack: float) -> None:
    # A margin above rounding: our dot product may sum in another order than numpy's.
    margin = 1e-12 * (1 + float(np.abs(g) @ np.abs(u_nom)))
    b = float(g @ u_nom) - slack - margin
    u, lam, status = solve_cbf_qp(u_nom, g, b, weights=w)
    assert status == "inactive" and lam == 0.0
    np.testing.assert_array_equal(u, u_nom)
    lo, hi = box
    clipped = np.clip(u_nom, lo, hi)
    u, _, status = solve_cbf_qp(u_nom, g, float(g @ clipped) - slack - margin, weights=w, u_min=lo, u_max=hi)
    assert status == "inactive"
    np.testing.assert_array_equal(u, clipped)


def test_closed_form_without_bounds() -> None:
    g = np.array([1.0, 2.0, 0, 0, 0, 0])
    u, lam, status = solve_cbf_qp(np.zeros(6), g, 5.0)
    assert status == "active"
    np.testing.assert_allclose(u, [1, 2, 0, 0, 0, 0])
    assert lam == pytest.approx(1.0)
    w = np.array([1.0, 4.0, 1, 1, 1, 1])
    u, _, _ = solve_cbf_qp(np.zeros(6), g, 5.0, weights=w)  # cheaper to move along the low-weight axis
    np.testing.assert_allclose(u, [2.5, 1.25, 0, 0, 0, 0])
    assert g @ u == pytest.approx(5.0)


def test_saturating_coordinate_hands_over_to_the_next() -> None:
    g = np.array([1.0, 1.0, 0, 0, 0, 0])
    u, _, status = solve_cbf_qp(np.zeros(6), g, 3.0, u_min=-np.ones(6), u_max=[1.0, 10, 10, 10, 10, 10])
    assert status == "active"
    np.testing.assert_allclose(u, [1.0, 2.0, 0, 0, 0, 0])


def test_infeasible_returns_the_best_bounded_action() -> None:
    g = np.array([1.0, -2.0, 0.0, 0, 0, 0])
    u_nom = np.array([0.0, 0.0, 7.0, 0.3, 0, 0])
    u, lam, status = solve_cbf_qp(u_nom, g, 10.0, u_min=-np.ones(6), u_max=np.ones(6))
    assert status == "infeasible" and math.isinf(lam)
    np.testing.assert_array_equal(u, [1.0, -1.0, 1.0, 0.3, 0, 0])  # zero-gradient coordinates: clipped nominal


@pytest.mark.parametrize("bounded", [False, True])
def test_subnormal_gradient_never_gives_nan(bounded: bool) -> None:
    g = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 2.2e-311])
    box = {"u_min": -np.ones(6), "u_max": [1, 1, 1, 1, 1, np.inf]} if bounded else {}
    u, _, status = solve_cbf_qp(np.zeros(6), g, 5.0, **box)
    assert np.all(np.isfinite(u))
    assert status == "no_gradient"
    g = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 2.2e-311])
    u, _, status = solve_cbf_qp(np.zeros(6), g, 5.0, weights=[1, 2, 1, 1, 1, 1], u_min=-np.ones(6),
                                u_max=[1, np.inf, 1, 1, 1, 1])
    assert status == "active" and np.all(np.isfinite(u))
    np.testing.assert_allclose(u, [1, 1, 1, 1, 1, 0], atol=1e-12)


def test_zero_gradient() -> None:
    _, _, status = solve_cbf_qp(np.ones(6), np.zeros(6), 1.0)
    assert status == "no_gradient"
    _, _, status = solve_cbf_qp(np.ones(6), np.zeros(6), -1.0)
    assert status == "inactive"


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"u_nom": [np.nan, 0, 0, 0, 0, 0]}, "u_nom contains NaN"),
        ({"g": [np.inf, 0, 0, 0, 0, 0]}, "g contains NaN or inf"),
        ({"weights": [1, 1, 1, 1, 1, 0]}, "weights must be > 0"),
        ({"u_min": 1.0, "u_max": 0.0}, "u_min must be <= u_max"),
        ({"u_min": [np.nan] * 6}, "u_min contains NaN"),
        ({"g": [1, 2, 3]}, r"g must have shape \(6,\)"),
    ],
)
def test_bad_input(kwargs: dict, message: str) -> None:
    args = {"u_nom": np.zeros(6), "g": np.ones(6), "b": 1.0}
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        solve_cbf_qp(args.pop("u_nom"), args.pop("g"), args.pop("b"), **args)


@settings(max_examples=200, deadline=None)
@given(u_nom=vec, g=grad, b=st.floats(-20, 20), w=weights, box=boxes())
def test_compiled_qp_equals_the_reference(u_nom: np.ndarray, g: np.ndarray, b: float, w: np.ndarray,
                                          box: tuple[np.ndarray, np.ndarray]) -> None:
    """The compiled box QP (safeset._kernels.qp_box under numba) against the same source run in Python."""
    nb_kernels = pytest.importorskip("safeset._numba")
    lo, hi = box
    u_ref, lam_ref, status_ref = solve_cbf_qp(u_nom, g, b, weights=w, u_min=lo, u_max=hi)
    u = np.empty(N)
    lam, code = nb_kernels.qp_box(u_nom, g, b, w, lo, hi, u, np.empty(N), np.empty(2 * N + 1), np.empty(2 * N + 1))
    assert ("inactive", "active", "infeasible", "no_gradient")[code] == status_ref
    np.testing.assert_allclose(u, u_ref, rtol=1e-12, atol=1e-12)
    assert lam == pytest.approx(lam_ref, rel=1e-12, abs=1e-12) or (math.isinf(lam) and math.isinf(lam_ref))
