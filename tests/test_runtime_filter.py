"""SafeSet.filter: the CBF constraint with the right sign, action models, and failing closed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import safeset
from safeset import FilterResult, SafeSet
from safeset.conventions import matrix_to_quat, quat_to_matrix, so3_exp
from tests.safeset_factory import Analytic, write_analytic


def _has_numba() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


BACKENDS = ["numpy", pytest.param("numba", marks=pytest.mark.skipif(not _has_numba(), reason="numba not installed"))]

SPEC = Analytic(kind="quadratic", support_radius=0.1, phi_center=(0.05, -0.1, 0.0), alpha=3.0,
                lower=(0.35, -0.15, 0.15, -0.6, -0.6, -0.6), step=(0.05, 0.05, 0.05, 0.3, 0.3, 0.3),
                shape=(7, 7, 7, 5, 5, 5))
FEAS_TOL = 1e-9  # slack allowed on the CBF constraint (rounding)

_loaded: dict[str, SafeSet] = {}


@pytest.fixture(scope="module")
def path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_analytic(tmp_path_factory.mktemp("filter") / "safeset.zarr", SPEC)


@pytest.fixture(scope="module", params=BACKENDS)
def ss(request: pytest.FixtureRequest, path: Path) -> SafeSet:
    if request.param not in _loaded:
        _loaded[request.param] = safeset.load(path, backend=request.param)
    return _loaded[request.param]


def pose(xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R = quat_to_matrix(SPEC.reference_quat_xyzw) @ so3_exp(np.asarray(xi[3:]))
    return np.asarray(xi[:3], dtype=float), matrix_to_quat(R)


CENTRE = np.array([*SPEC.center, 0.05, -0.1, 0.0])  # h is largest here
NEAR_EDGE = CENTRE + np.array([0.08, 0, 0, 0, 0, 0])  # h > 0 but small, decreasing in +x

in_support = st.tuples(
    st.lists(st.floats(-0.06, 0.06), min_size=3, max_size=3),
    st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3),
).map(lambda t: np.array([*(np.array(SPEC.center) + t[0]), *t[1]]))
actions = st.lists(st.floats(-2, 2), min_size=6, max_size=6).map(np.array)


def test_inactive_constraint_returns_the_nominal(ss: SafeSet) -> None:
    p, q = pose(CENTRE)
    u = np.array([0.01, 0, 0, 0, 0, 0])
    res = ss.filter(p, q, u)
    assert isinstance(res, FilterResult)
    assert res.status == "ok" and not res.intervened and res.multiplier == 0.0
    np.testing.assert_array_equal(res.u, u)
    assert res.h == pytest.approx(ss.h(p, q))


def test_sign_of_the_constraint(ss: SafeSet) -> None:
    """Moving out of S fast is slowed to grad^T u = -alpha h (correction 5), moving in is untouched."""
    p, q = pose(NEAR_EDGE)
    h, g = ss.h_and_grad(p, q)
    assert h > 0 and g[0] < 0
    out = ss.filter(p, q, [1.0, 0, 0, 0, 0, 0])
    assert out.status == "intervened" and out.intervened
    assert g @ out.u == pytest.approx(-ss.alpha * h, rel=1e-9)
    assert ss.filter(p, q, [-1.0, 0, 0, 0, 0, 0]).status == "ok"


@settings(max_examples=80, deadline=None)
@given(xi=in_support, u_nom=actions, alpha=st.floats(0.1, 10))
def test_constraint_holds_and_is_tight_when_active(ss: SafeSet, xi: np.ndarray, u_nom: np.ndarray,
                                                   alpha: float) -> None:
    p, q = pose(xi)
    h, g = ss.h_and_grad(p, q)
    res = ss.filter(p, q, u_nom, alpha=alpha)
    assert np.all(np.isfinite(res.u))
    if res.status == "no_gradient":
        return
    assert g @ res.u >= -alpha * h - FEAS_TOL
    if g @ u_nom >= -alpha * h:
        assert res.status == "ok"
        np.testing.assert_array_equal(res.u, u_nom)
    else:
        assert res.status == "intervened"
        assert g @ res.u == pytest.approx(-alpha * h, abs=1e-9)
        # Closed form of the unbounded, unweighted problem: project onto the half-space.
        expected = u_nom + (-alpha * h - g @ u_nom) / (g @ g) * g
        np.testing.assert_allclose(res.u, expected, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(xi=in_support, u_nom=actions, w=st.lists(st.floats(0.2, 5), min_size=6, max_size=6))
def test_bounds_and_weights(ss: SafeSet, xi: np.ndarray, u_nom: np.ndarray, w: list[float]) -> None:
    from safeset.qp import solve_cbf_qp

    p, q = pose(xi)
    h, g = ss.h_and_grad(p, q)
    lo, hi = -0.5 * np.ones(6), 0.5 * np.ones(6)
    res = ss.filter(p, q, u_nom, u_min=lo, u_max=hi, weights=w)
    assert np.all(res.u >= lo) and np.all(res.u <= hi)
    u_ref, _, status = solve_cbf_qp(u_nom, g, -ss.alpha * h, weights=w, u_min=lo, u_max=hi)
    np.testing.assert_allclose(res.u, u_ref, atol=1e-12)
    if status != "infeasible":
        assert g @ res.u >= -ss.alpha * h - FEAS_TOL
    assert res.intervened == (not np.array_equal(res.u, u_nom))


def test_infeasible_with_bounds(ss: SafeSet) -> None:
    p, q = pose(NEAR_EDGE + np.array([0.04, 0, 0, 0, 0, 0]))  # h < 0: must move in, faster than the bounds allow
    h, g = ss.h_and_grad(p, q)
    assert h < 0
    res = ss.filter(p, q, np.zeros(6), u_min=-1e-3, u_max=1e-3, alpha=10.0)
    assert res.status == "infeasible" and res.intervened
    np.testing.assert_allclose(res.u, np.where(g > 0, 1e-3, np.where(g < 0, -1e-3, 0.0)))
    assert g @ res.u > 0  # the best the bounds allow: h increases


def test_outside_the_grid_is_filtered_inward(ss: SafeSet) -> None:
    xi = CENTRE + np.array([0.5, 0, 0, 0, 0, 0])  # beyond the +x face of the grid
    p, q = pose(xi)
    res = ss.filter(p, q, np.array([0.3, 0.1, 0, 0, 0, 0]))  # moving further out
    assert res.status == "outside" and res.intervened
    assert res.h == ss.h_out
    np.testing.assert_allclose(res.grad, [-1, 0, 0, 0, 0, 0], atol=1e-12)
    assert res.grad @ res.u == pytest.approx(-ss.alpha * ss.h_out)  # = alpha |h_out|: back inside
    assert res.u[0] < 0
    # Even an inward nominal action is flagged, never passed through silently as "ok".
    assert ss.filter(p, q, np.array([-10.0, 0, 0, 0, 0, 0])).status == "outside"


def test_no_gradient_outside_the_support_stops(ss: SafeSet) -> None:
    xi = CENTRE + np.array([-0.14, -0.14, 0, 0, 0, 0])  # in the grid, far from any support
    p, q = pose(xi)
    h, g = ss.h_and_grad(p, q)
    assert h == ss.h_out and np.all(g == 0)
    res = ss.filter(p, q, np.ones(6))
    assert res.status == "no_gradient" and res.intervened
    np.testing.assert_array_equal(res.u, np.zeros(6))
    res = ss.filter(p, q, np.ones(6), u_min=[0.1, -1, -1, -1, -1, -1], u_max=1.0)
    np.testing.assert_array_equal(res.u, [0.1, 0, 0, 0, 0, 0])  # the zero action, clipped to the bounds


def test_delta_pose_is_the_twist_times_dt(ss: SafeSet) -> None:
    p, q = pose(NEAR_EDGE)
    dt = 0.05
    delta = np.array([0.02, 0.01, 0, 0.01, 0, 0])  # per control period
    res = ss.filter(p, q, delta, action="delta_pose", dt=dt)
    twist = ss.filter(p, q, delta / dt)
    assert res.status == twist.status == "intervened"
    np.testing.assert_allclose(res.u, twist.u * dt, atol=1e-12)
    res_b = ss.filter(p, q, delta, action="delta_pose", dt=dt, u_min=-0.01, u_max=0.01)
    twist_b = ss.filter(p, q, delta / dt, u_min=-0.01 / dt, u_max=0.01 / dt)
    np.testing.assert_allclose(res_b.u, twist_b.u * dt, atol=1e-12)


@pytest.mark.parametrize(
    ("args", "kwargs", "message"),
    [
        (([np.nan, 0, 0], [0, 0, 0, 1], np.zeros(6)), {}, "pos contains NaN"),
        (([0.5, 0, 0.3], [0, np.inf, 0, 1], np.zeros(6)), {}, "quat_xyzw contains NaN or inf"),
        (([0.5, 0, 0.3], [0, 0, 0, 1], [0, 0, np.nan, 0, 0, 0]), {}, "u_nominal contains NaN"),
        (([0.5, 0, 0.3], [0, 0, 0, 1], [0, 0, np.inf, 0, 0, 0]), {}, "u_nominal contains NaN or inf"),
        (([0.5, 0, 0.3], [0, 0, 0, 2], np.zeros(6)), {}, "quat_xyzw"),
        (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(5)), {}, r"u_nominal must have shape \(6,\)"),
        (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(6)), {"alpha": -1.0}, "alpha must be finite and >= 0"),
        (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(6)), {"alpha": np.nan}, "alpha"),
        (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(6)), {"action": "delta_pose"}, "dt must be"),
        (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(6)), {"action": "wrench"}, "action must be"),
        (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(6)), {"weights": [1, 1, 1, 1, 1, -1]}, "weights must be > 0"),
        (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(6)), {"u_min": 1, "u_max": -1}, "u_min must be <= u_max"),
        (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(6)), {"u_max": [np.nan] * 6}, "u_max contains NaN"),
    ],
)
def test_bad_input_never_yields_an_action(ss: SafeSet, args: tuple, kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ss.filter(*args, **kwargs)


def test_backends_agree(path: Path) -> None:
    pytest.importorskip("numba")
    a, b = safeset.load(path, backend="numpy"), safeset.load(path, backend="numba")
    rng = np.random.default_rng(0)
    for _ in range(200):
        xi = CENTRE + rng.uniform(-0.3, 0.3, 6) * [1, 1, 1, 3, 3, 3]
        p, q = pose(xi)
        u = rng.normal(size=6)
        for kwargs in ({}, {"u_min": -1, "u_max": 1}, {"action": "delta_pose", "dt": 0.1}):
            ra, rb = a.filter(p, q, u, **kwargs), b.filter(p, q, u, **kwargs)
            assert (ra.status, ra.intervened) == (rb.status, rb.intervened)
            assert ra.h == pytest.approx(rb.h, abs=1e-12)
            np.testing.assert_allclose(ra.u, rb.u, atol=1e-10)
            np.testing.assert_allclose(ra.grad, rb.grad, atol=1e-12)
            assert ra.multiplier == pytest.approx(rb.multiplier, rel=1e-9, abs=1e-12)
