"""SafeSet.filter: the CBF constraint with the right sign, the discrete-time certificate on the shipped h,
recovery back into S at bounded speed, statuses, action models, and failing closed."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

import safeset
from safeset import FilterResult, SafeSet
from safeset.conventions import matrix_to_quat, quat_to_matrix, so3_exp
from tests.safeset_factory import Scene, write_scene


def _has_numba() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


BACKENDS = ["numpy", pytest.param("numba", marks=pytest.mark.skipif(not _has_numba(), reason="numba not installed"))]

SCENE = Scene(seed=3, holes=10, support_radius=0.14, step=(0.04, 0.04, 0.04, 0.25, 0.25, 0.25),
              shape=(9, 9, 9, 5, 5, 5), lower=(0.34, -0.16, 0.13, -0.5, -0.5, -0.5))
FEAS_TOL = 1e-9  # slack on the QP's half-space (rounding)
STEP_TOL = 1e-9  # x+ recomputed with so3_exp matrices instead of the filter's quaternions: rounding only
N_PROPERTY = {"numba": 100_000, "numpy": 3_000}  # (state, nominal, box) triples per backend
N_PROPERTY_LENS = {"numba": 20_000, "numpy": 1_000}  # the same on the fisheye grid
FISHEYE = dataclasses.replace(SCENE, focal=45.0, camera_model="fisheye", D=(0.08, -0.04, 0.01, -0.002))
RECOVERY_STEPS = 400  # bound on the steps back into S (distance to S / recovery speed is about 100 steps)

_loaded: dict[str, SafeSet] = {}


@pytest.fixture(scope="module")
def path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_scene(tmp_path_factory.mktemp("filter") / "safeset.zarr", SCENE)


@pytest.fixture(scope="module")
def fisheye_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_scene(tmp_path_factory.mktemp("filter_fisheye") / "safeset.zarr", FISHEYE)


@pytest.fixture(scope="module", params=BACKENDS)
def ss(request: pytest.FixtureRequest, path: Path) -> SafeSet:
    if request.param not in _loaded:
        _loaded[request.param] = safeset.load(path, backend=request.param)
    return _loaded[request.param]


def _sample(ss: SafeSet, n: int, seed: int, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n random poses in the grid: (pos [n, 3], quat [n, 4], h [n])."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array(ss.axes.lower), np.array(ss.axes.upper)
    st = np.array(ss.axes.step)
    xi = lo + margin * st + (hi - lo - 2 * margin * st) * rng.random((n, 6))
    pos, quat = SCENE.pose(xi)  # the reference orientation of every scene here
    return pos, quat, ss.h_batch(pos, quat)


def _inside(ss: SafeSet, n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pos, quat, h = _sample(ss, 20 * n, seed)
    keep = np.flatnonzero(h >= 0)[:n]
    assert len(keep) == n
    return pos[keep], quat[keep], h[keep]


def _step_matrix(pos: np.ndarray, quat: np.ndarray, u: np.ndarray, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """The worlds' step_pose: p + v ts, R <- Exp(omega ts) R, with safeset.conventions matrices."""
    return pos + u[:3] * ts, matrix_to_quat(so3_exp(u[3:] * ts) @ quat_to_matrix(quat))


def test_inactive_constraint_returns_the_nominal(ss: SafeSet) -> None:
    pos, quat, h = _inside(ss, 200, 0)
    i = int(np.argmax(h))
    u = np.zeros(6)
    res = ss.filter(pos[i], quat[i], u)
    assert isinstance(res, FilterResult)
    assert res.status == "ok" and not res.intervened and res.multiplier == 0.0
    np.testing.assert_array_equal(res.u, u)
    assert res.h == pytest.approx(ss.h(pos[i], quat[i]), abs=1e-12)
    assert res.h_next == pytest.approx(res.h, abs=1e-12)  # u = 0: the pose stays
    np.testing.assert_allclose(res.grad, ss.grad(pos[i], quat[i]), atol=1e-12)


def test_sign_of_the_constraint(ss: SafeSet) -> None:
    """Moving out of S is slowed to grad^T u >= -alpha h (correction 5); moving in is untouched."""
    pos, quat, h = _inside(ss, 300, 1)
    seen = set()
    for i in range(len(h)):
        hh, g = ss.h_and_grad(pos[i], quat[i])
        if np.linalg.norm(g) < 0.5:
            continue
        out = ss.filter(pos[i], quat[i], -(2.0 * ss.alpha * hh + 0.1) * g / np.linalg.norm(g) ** 2)
        assert out.status in ("intervened", "backoff") and out.intervened
        if out.status == "intervened":
            assert g @ out.u == pytest.approx(-ss.alpha * hh, abs=1e-9)
        assert g @ out.u >= -ss.alpha * hh - FEAS_TOL
        seen.add(out.status)
        inward = ss.filter(pos[i], quat[i], 1e-3 * g)
        assert inward.status in ("ok", "backoff")
        if inward.status == "ok":
            np.testing.assert_array_equal(inward.u, 1e-3 * g)
    assert "intervened" in seen


def _random_box(rng: np.random.Generator) -> dict:
    kind = rng.integers(5)
    if kind == 0:
        return {}
    if kind == 1:
        return {"u_min": -rng.uniform(0.05, 2.0), "u_max": rng.uniform(0.05, 2.0)}
    if kind == 2:
        lo = -rng.uniform(0.0, 1.0, 6)
        return {"u_min": lo, "u_max": rng.uniform(0.0, 1.0, 6), "weights": rng.uniform(0.2, 5.0, 6)}
    if kind == 3:
        return {"weights": rng.uniform(0.2, 5.0, 6)}
    lo = rng.uniform(-1.0, 0.5, 6)  # may exclude 0: the certificate may then be impossible ("infeasible")
    return {"u_min": lo, "u_max": lo + rng.uniform(0.01, 1.0, 6)}


def test_one_step_invariance_on_the_shipped_grid(ss: SafeSet) -> None:
    """Property: for >= 1e5 random (state in S, nominal, box, alpha, gamma, action), h(x+) >= (1 - gamma) h(x)
    on the runtime's own h, with x+ the worlds' integration of the returned action; no exceptions."""
    _check_invariance(ss, N_PROPERTY[ss.backend])


@pytest.mark.parametrize("backend", BACKENDS)
def test_one_step_invariance_with_a_fisheye_lens(fisheye_path: Path, backend: str) -> None:
    """The same certificate when FOV projects through a fisheye lens (fewer samples)."""
    _check_invariance(safeset.load(fisheye_path, backend=backend), N_PROPERTY_LENS[backend])


def _check_invariance(ss: SafeSet, n: int) -> None:
    pos, quat, h = _inside(ss, n, 2)
    rng = np.random.default_rng(3)
    statuses: dict[str, int] = {}
    violations = 0
    succ_p, succ_q, target = np.empty((n, 3)), np.empty((n, 4)), np.empty(n)
    for i in range(n):
        box = _random_box(rng)
        action = "delta_pose" if rng.random() < 0.2 else "twist"
        dt = ss.dt if rng.random() < 0.7 else float(rng.uniform(0.01, 0.2))
        gamma = None if rng.random() < 0.5 else float(rng.uniform(0.01, 1.0))
        alpha = None if rng.random() < 0.5 else float(rng.uniform(0.0, 40.0))
        u_nom = rng.normal(size=6) * rng.choice([0.05, 0.5, 3.0]) * (dt if action == "delta_pose" else 1.0)
        res = ss.filter(pos[i], quat[i], u_nom, alpha=alpha, dt=dt, gamma=gamma, action=action, **box)
        statuses[res.status] = statuses.get(res.status, 0) + 1
        g_ = ss.gamma if gamma is None else gamma
        target[i] = (1 - g_) * h[i]
        lo = np.broadcast_to(box.get("u_min", -np.inf), 6)
        hi = np.broadcast_to(box.get("u_max", np.inf), 6)
        assert np.all(res.u >= lo) and np.all(res.u <= hi)
        if res.status == "infeasible":  # only when the box excludes 0
            assert np.any(lo > 0) or np.any(hi < 0)
            np.testing.assert_array_equal(res.u, np.clip(0.0, lo, hi))
            succ_p[i], succ_q[i], target[i] = pos[i], quat[i], -np.inf
            continue
        assert res.status in ("ok", "intervened", "backoff"), res.status
        violations += not res.h_next >= target[i]
        ts = 1.0 if action == "delta_pose" else dt
        succ_p[i], succ_q[i] = _step_matrix(pos[i], quat[i], res.u, ts)
        if i < 2000:  # the certificate's value is the runtime's h at the filter's own successor
            p2, q2 = ss.successor(pos[i], quat[i], res.u, action=action, dt=dt)
            assert ss.h(p2, q2) == pytest.approx(res.h_next, abs=1e-12)  # libm rounding between backends
    assert violations == 0
    h_next = ss.h_batch(succ_p, succ_q)
    assert int(np.sum(h_next < target - STEP_TOL)) == 0
    assert statuses.get("ok", 0) > 0.05 * n and statuses.get("intervened", 0) > 0.02 * n
    assert statuses.get("backoff", 0) > 0.005 * n  # the certificate does bite on this grid
    assert sum(statuses.values()) == n


def test_backoff_keeps_the_certified_fraction(ss: SafeSet) -> None:
    """A back-off is a fraction of the QP's action (toward 0), certified, and the next fraction fails."""
    pos, quat, h = _inside(ss, 2000, 4)
    rng = np.random.default_rng(5)
    checked = 0
    for i in range(len(h)):
        u_nom = rng.normal(size=6) * 3.0
        res = ss.filter(pos[i], quat[i], u_nom)
        if res.status != "backoff":
            continue
        hh, g = ss.h_and_grad(pos[i], quat[i])
        from safeset.qp import solve_cbf_qp

        u_qp, _, _ = solve_cbf_qp(u_nom, g, -ss.alpha * hh)
        s = res.u @ u_qp / (u_qp @ u_qp)
        np.testing.assert_allclose(res.u, s * u_qp, atol=1e-12)
        assert 0 <= s < 1
        assert res.h_next >= (1 - ss.gamma) * hh
        p2, q2 = ss.successor(pos[i], quat[i], min(1.0, s + 2.0**-11) * u_qp)
        assert ss.h(p2, q2) < (1 - ss.gamma) * hh or s + 2.0**-11 >= 1  # bisection stopped at the edge
        checked += 1
        if checked >= 30:
            break
    assert checked >= 5


def _roll(ss: SafeSet, p: np.ndarray, q: np.ndarray, rng: np.random.Generator, box: dict,
          max_steps: int = RECOVERY_STEPS) -> tuple[int, list[str], np.ndarray, np.ndarray]:
    """Filter random nominal actions from (p, q) until h >= 0; returns (steps, statuses, p, q)."""
    statuses = []
    for k in range(max_steps):
        if ss.h(p, q) >= 0:
            return k, statuses, p, q
        u_nom = rng.normal(size=6) * 0.3
        res = ss.filter(p, q, u_nom, **box)
        statuses.append(res.status)
        assert res.status in ("recovering", "outside"), res.status
        v, w = np.linalg.norm(res.u[:3]), np.linalg.norm(res.u[3:])
        # bounded speed: the recovery speed, or (the QP's action accepted on the support) the nominal's
        v_max, w_max = ss.recovery_speed
        if res.status == "recovering":
            v_max, w_max = max(v_max, np.linalg.norm(u_nom[:3])), max(w_max, np.linalg.norm(u_nom[3:]))
        assert v <= v_max * (1 + 1e-9) and w <= w_max * (1 + 1e-9)
        p, q = ss.successor(p, q, res.u)
    return max_steps, statuses, p, q


@pytest.mark.parametrize("box", [{}, {"u_min": -0.25, "u_max": 0.25}, {"u_min": [-0.01] * 3 + [-1.0] * 3,
                                                                        "u_max": [0.01] * 3 + [1.0] * 3}])
def test_recovery_from_every_kind_of_outside(ss: SafeSet, box: dict) -> None:
    """From h < 0 on the support, off the support, and off the grid, filtered steps reach S in a bounded
    number of steps (a way back exists on this artifact), and then stay in S."""
    rng = np.random.default_rng(6)
    pos, quat, h = _sample(ss, 4000, 7, margin=0.3)
    xi = ss.xi_batch(pos, quat)
    on_support = ~np.isnan(SCENE.h_direct(xi))
    starts = {"h<0 on the support": np.flatnonzero(on_support & (h < 0))[:6],
              "off the support": np.flatnonzero(~on_support)[:6]}
    n_starts = 3 if ss.backend == "numpy" else 6
    cases = [(name, pos[i], quat[i]) for name, idx in starts.items() for i in idx[:n_starts]]
    lo, hi = np.array(ss.axes.lower), np.array(ss.axes.upper)
    for k in range(n_starts):  # off the grid: 2-4 cm beyond a position face
        p = pos[k].copy()
        axis = k % 3
        p[axis] = (hi[axis] + 0.02 + 0.01 * k) if k % 2 else (lo[axis] - 0.02 - 0.01 * k)
        cases.append(("off the grid", p, quat[k]))
    for name, p, q in cases:
        steps, statuses, p_end, q_end = _roll(ss, p, q, rng, box)
        assert steps < RECOVERY_STEPS, (name, statuses[-5:])
        if name != "h<0 on the support":
            assert statuses[0] == "outside"
        for _ in range(20):  # inside now: it stays inside
            res = ss.filter(p_end, q_end, rng.normal(size=6) * 0.5, **box)
            assert res.status in ("ok", "intervened", "backoff")
            p_end, q_end = ss.successor(p_end, q_end, res.u)
            assert ss.h(p_end, q_end) >= 0


def test_off_grid_and_off_support_are_outside_whatever_the_nominal(ss: SafeSet) -> None:
    pos, quat, h = _sample(ss, 3000, 8, margin=0.3)
    off = np.flatnonzero(np.isnan(SCENE.h_direct(ss.xi_batch(pos, quat))))[:20]
    assert len(off) > 5
    for i in off:
        hh, g = ss.h_and_grad(pos[i], quat[i])
        assert hh == ss.h_out
        for u in (np.zeros(6), g * 10.0, -g * 10.0):
            res = ss.filter(pos[i], quat[i], u, u_min=-1.0, u_max=1.0)
            assert res.status == "outside" and res.intervened and res.h == ss.h_out
            np.testing.assert_allclose(res.grad, g, atol=1e-12)
            assert res.grad @ res.u > 0  # back toward S along -grad(sdist)
    p = np.array(ss.axes.upper[:3]) + [0.1, 0.0, 0.0]
    res = ss.filter(p, quat[0], np.array([-10.0, 0, 0, 0, 0, 0]))
    assert res.status == "outside" and res.h == ss.h_out


def test_recovery_is_never_bang_bang(ss: SafeSet) -> None:
    """Off the grid along +x only, the way back is -x only: the other axes stay exactly 0, even with a box
    and gradient components of 1e-12 elsewhere; and the move is the direction scaled by one factor."""
    pos, quat, _ = _inside(ss, 1, 9)
    p = pos[0].copy()
    p[0] = ss.axes.upper[0] + 0.05
    q = matrix_to_quat(quat_to_matrix(ss.reference_quat_xyzw) @ so3_exp([0.0, 0.0, 0.0]))
    res = ss.filter(p, q, np.ones(6), u_min=-0.5, u_max=0.5)
    assert res.status == "outside"
    np.testing.assert_array_equal(res.u[1:], 0.0)
    assert res.u[0] == pytest.approx(-ss.recovery_speed[0])
    p[1] = ss.axes.upper[1] + 1e-12  # a negligible component: it stays negligible (the old fallback hit the bound)
    res = ss.filter(p, q, np.ones(6), u_min=-0.5, u_max=0.5)
    assert res.status == "outside" and 0 < -res.u[1] < 1e-9 and res.u[0] == pytest.approx(-ss.recovery_speed[0])
    # h < 0 on the support: the recovery move is parallel to its direction (one factor for all axes)
    pos, quat, h = _sample(ss, 4000, 10, margin=0.3)
    on = ~np.isnan(SCENE.h_direct(ss.xi_batch(pos, quat)))
    checked = 0
    for i in np.flatnonzero(on & (h < -0.05))[:40]:
        res = ss.filter(pos[i], quat[i], np.zeros(6), u_min=-0.03, u_max=0.03)
        if res.multiplier != 0.0:  # the QP's own action was accepted
            continue
        assert res.status == "recovering"
        lo_hit = np.isclose(np.abs(res.u), 0.03, rtol=0, atol=1e-15)
        assert lo_hit.sum() <= 1  # at most the binding axis sits at its bound
        checked += 1
    assert checked > 3


def test_no_gradient_only_when_the_box_leaves_no_way(ss: SafeSet) -> None:
    pos, quat, _ = _inside(ss, 1, 11)
    p = pos[0].copy()
    p[0] = ss.axes.upper[0] + 0.05  # the way back is -x
    res = ss.filter(p, quat[0], np.ones(6), u_min=[0.0, -1, -1, -1, -1, -1], u_max=1.0)
    assert res.status == "no_gradient" and res.intervened
    np.testing.assert_array_equal(res.u, np.zeros(6))  # the stop action, in the box
    res = ss.filter(p, quat[0], np.ones(6), u_min=[0.1, -1, -1, -1, -1, -1], u_max=1.0)
    assert res.status == "outside"  # a box without 0: clipped into it
    # With no box, no pose of the sample is left without a way back
    pos, quat, h = _sample(ss, 600, 12)
    rng = np.random.default_rng(13)
    for i in np.flatnonzero(h < 0)[:150]:
        assert ss.filter(pos[i], quat[i], rng.normal(size=6)).status != "no_gradient"


def test_delta_pose_is_the_twist_times_dt(ss: SafeSet) -> None:
    pos, quat, _ = _inside(ss, 300, 14)
    rng = np.random.default_rng(15)
    dt = 0.05
    compared = 0
    for i in range(len(pos)):
        twist = rng.normal(size=6) * 0.5
        a = ss.filter(pos[i], quat[i], twist * dt, action="delta_pose", dt=dt, u_min=-0.01, u_max=0.01)
        b = ss.filter(pos[i], quat[i], twist, dt=dt, u_min=-0.01 / dt, u_max=0.01 / dt)
        if a.status == b.status:
            np.testing.assert_allclose(a.u, b.u * dt, atol=1e-12)
            compared += 1
    assert compared > 0.95 * len(pos)  # statuses can differ only at a back-off edge (rounding)


def test_filter_is_the_same_for_lists_and_arrays(ss: SafeSet) -> None:
    pos, quat, _ = _sample(ss, 50, 16)
    rng = np.random.default_rng(17)
    for i in range(len(pos)):
        u = rng.normal(size=6)
        a = ss.filter(pos[i], quat[i], u, u_min=-1, u_max=1)
        b = ss.filter(pos[i].tolist(), quat[i].tolist(), u.tolist(), u_min=[-1] * 6, u_max=(1,) * 6)
        assert a.status == b.status
        np.testing.assert_allclose(a.u, b.u, atol=1e-12)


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
        (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(6)), {"dt": -0.1}, "dt must be"),
        (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(6)), {"dt": np.inf, "action": "delta_pose"}, "dt must be"),
        (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(6)), {"gamma": 0.0}, r"gamma must be in \(0, 1\]"),
        (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(6)), {"gamma": 1.5}, "gamma"),
        (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(6)), {"action": "wrench"}, "action must be"),
        (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(6)), {"weights": [1, 1, 1, 1, 1, -1]}, "weights must be > 0"),
        (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(6)), {"u_min": 1, "u_max": -1}, "u_min must be <= u_max"),
        (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(6)), {"u_max": [np.nan] * 6}, "u_max contains NaN"),
    ],
)
def test_bad_input_never_yields_an_action(ss: SafeSet, args: tuple, kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ss.filter(*(np.asarray(a, dtype=float) for a in args), **kwargs)
    with pytest.raises(ValueError, match=message):
        ss.filter(*(list(a) for a in args), **kwargs)


def test_backends_agree(path: Path) -> None:
    pytest.importorskip("numba")
    a, b = safeset.load(path, backend="numpy"), safeset.load(path, backend="numba")
    pos, quat, _ = _sample(a, 300, 18)
    pos[:30] += 0.2  # some off the grid
    rng = np.random.default_rng(19)
    statuses = set()
    for i in range(len(pos)):
        u = rng.normal(size=6) * rng.choice([0.1, 1.0, 3.0])
        for kwargs in ({}, {"u_min": -1, "u_max": 1}, {"action": "delta_pose", "dt": 0.1, "u_min": -0.05,
                                                          "u_max": 0.05}, {"gamma": 0.1, "alpha": 3.0}):
            ra, rb = a.filter(pos[i], quat[i], u, **kwargs), b.filter(pos[i], quat[i], u, **kwargs)
            assert (ra.status, ra.intervened) == (rb.status, rb.intervened)
            assert ra.h == pytest.approx(rb.h, abs=1e-9)
            assert ra.h_next == pytest.approx(rb.h_next, abs=1e-9)
            np.testing.assert_allclose(ra.u, rb.u, atol=1e-9)
            np.testing.assert_allclose(ra.grad, rb.grad, atol=1e-9)
            assert ra.multiplier == pytest.approx(rb.multiplier, rel=1e-9, abs=1e-12)
            statuses.add(ra.status)
    assert {"ok", "intervened", "recovering", "outside"} <= statuses


@pytest.mark.parametrize("backend", BACKENDS)
def test_with_margin_is_the_level_set_h_minus_margin(path: Path, backend: str) -> None:
    """with_margin(d): h, gradient and the filter of the set {h >= d}: h - d everywhere (single, batch, the
    filter's h and h_next), the same gradient, the certificate held on the shifted h, and the shipped set left
    as it was. A negative or non-finite margin is refused."""
    ss = safeset.load(path, backend=backend)
    d = 0.05
    sm = ss.with_margin(d)
    assert sm.margin == d and ss.margin == 0.0 and "margin=0.05" in repr(sm)
    pos, quat, h = _sample(ss, 400, 21)
    np.testing.assert_allclose(sm.h_batch(pos, quat), h - d, atol=1e-12)
    np.testing.assert_allclose(sm.grad_batch(pos, quat), ss.grad_batch(pos, quat), atol=1e-12)
    np.testing.assert_allclose(ss.h_batch(pos, quat), h, atol=0)  # the shipped set is untouched
    for i in range(0, 400, 40):
        assert sm.h(pos[i], quat[i]) == pytest.approx(h[i] - d, abs=1e-12)
    # Between the two levels the shipped set sees a pose inside, the shrunk one a pose to recover from.
    band = np.flatnonzero((h >= 0) & (h < d) & (h > -1))
    assert len(band) > 5
    for i in band[:20]:
        assert ss.filter(pos[i], quat[i], np.zeros(6)).status == "ok"
        assert sm.filter(pos[i], quat[i], np.zeros(6)).status == "recovering"
    _check_invariance(sm, N_PROPERTY_LENS[backend])  # the certificate on {h >= d}: h - d >= (1 - gamma)(h - d)
    for bad in (-0.01, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="margin must be finite and >= 0"):
            ss.with_margin(bad)
