"""h and its gradient: against slow references (scipy interpolation, safeset.conventions) and finite differences."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import safeset
from safeset.conventions import left_jacobian_inv, matrix_to_quat, quat_to_matrix, so3_exp, so3_log
from safeset.runtime import SafeSet, _rel_rotvec_many
from tests.safeset_factory import Analytic, write_analytic


def _has_numba() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


BACKENDS = ["numpy", pytest.param("numba", marks=pytest.mark.skipif(not _has_numba(), reason="numba not installed"))]

GRID = dict(lower=(0.35, -0.15, 0.15, -0.6, -0.6, -0.6), step=(0.04, 0.04, 0.04, 0.2, 0.2, 0.2),
            shape=(8, 8, 8, 7, 7, 7))
COARSE = dict(GRID, step=(0.06, 0.06, 0.06, 0.3, 0.3, 0.3), shape=(6, 6, 6, 5, 5, 5))
QUAD = Analytic(kind="quadratic", phi_center=(0.1, -0.2, 0.15), **COARSE)  # off-centre: dh/dphi not along phi
LINEAR = Analytic(kind="linear", r0=0.05, **COARSE)
BALL = Analytic(kind="quadratic", support_radius=0.09, **GRID)

FD_EPS = 1e-5  # central-difference step along a unit twist (m or rad)
FD_TOL = 2e-6  # central differences of a smooth function in float64 storage
INTERP_TOL = 1e-10  # the same multilinear interpolation computed two ways, float64


@pytest.fixture(scope="module")
def arts(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("eval")
    return {
        "quad": write_analytic(root / "quad.zarr", QUAD, dtype="float64"),
        "linear": write_analytic(root / "linear.zarr", LINEAR, dtype="float64"),
        "ball": write_analytic(root / "ball.zarr", BALL),
        "ball_split": write_analytic(root / "ball_split.zarr", BALL, chunks=(4, 4, 4, 4, 7, 3)),
    }


@pytest.fixture(scope="module", params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    return str(request.param)


def _pose(spec: Analytic, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """pos [..., 3], quat [..., 4] with grid coordinates xi [..., 6] (via safeset.conventions)."""
    R = quat_to_matrix(spec.reference_quat_xyzw) @ so3_exp(xi[..., 3:])
    return xi[..., :3].copy(), matrix_to_quat(R)


def _xi_reference(spec: Analytic, pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    R_ref = quat_to_matrix(spec.reference_quat_xyzw)
    return np.concatenate([pos, so3_log(R_ref.T @ quat_to_matrix(quat))], axis=-1)


def _interior(spec: Analytic, u: np.ndarray) -> np.ndarray:
    """Grid coordinates [..., 6] from u in [0, 1]^6, kept a little inside the grid."""
    lo, step, n = (np.asarray(x, dtype=np.float64) for x in (spec.lower, spec.step, spec.shape))
    return lo + step * (0.3 + (n - 1.6) * u)


unit6 = st.lists(st.floats(0, 1), min_size=6, max_size=6).map(np.array)
direction = st.lists(st.floats(-1, 1), min_size=6, max_size=6).map(np.array).filter(lambda v: np.linalg.norm(v) > 0.1)


def test_xi_matches_conventions(arts: dict[str, Path], backend: str) -> None:
    ss = safeset.load(arts["quad"], backend=backend)
    rng = np.random.default_rng(0)
    quat = rng.normal(size=(200, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    pos = rng.normal(size=(200, 3))
    ref = _xi_reference(QUAD, pos, quat)
    np.testing.assert_allclose(ss.xi_batch(pos, quat), ref, atol=1e-9)
    np.testing.assert_allclose(_rel_rotvec_many(tuple(QUAD.reference_quat_xyzw), quat), ref[:, 3:], atol=1e-9)
    for i in range(20):
        np.testing.assert_allclose(ss.xi(pos[i], quat[i]), ref[i], atol=1e-9)
        np.testing.assert_allclose(ss.xi(pos[i], -quat[i]), ref[i], atol=1e-9)  # double cover


def test_h_at_nodes_equals_stored(arts: dict[str, Path], backend: str) -> None:
    ss = safeset.load(arts["quad"], backend=backend)
    xi = QUAD.nodes().reshape(-1, 6)[::97]
    np.testing.assert_allclose(ss.h_xi_batch(xi), QUAD.h(xi), atol=1e-12)
    pos, quat = _pose(QUAD, xi)
    np.testing.assert_allclose(ss.h_batch(pos, quat), QUAD.h(xi), atol=1e-9)


def test_interpolation_matches_scipy(arts: dict[str, Path], backend: str) -> None:
    from scipy.interpolate import RegularGridInterpolator

    ss = safeset.load(arts["ball"], backend=backend)
    with safeset.schema.open_artifact(arts["ball"]) as art:
        axes = [art.axes.nodes(k) for k in range(6)]
        h = np.asarray(art.array("h")[...], dtype=np.float64)
        g = np.asarray(art.array("grad_h")[...], dtype=np.float64)
    rng = np.random.default_rng(2)
    xi = _interior(BALL, rng.random((500, 6)))
    xi[:, :3] = np.array(BALL.center) + rng.uniform(-0.12, 0.12, (500, 3))  # across the support boundary
    np.testing.assert_allclose(ss.h_xi_batch(xi), RegularGridInterpolator(axes, h)(xi), atol=1e-6)
    pos, quat = _pose(BALL, xi)
    h_b, g_b = ss.h_and_grad_batch(pos, quat)
    dhdxi = np.stack([RegularGridInterpolator(axes, g[..., k])(xi) for k in range(6)], axis=1)
    phi = xi[:, 3:]
    rot = quat_to_matrix(BALL.reference_quat_xyzw)
    twist_ang = np.einsum("ij,njk,nk->ni", rot, np.swapaxes(left_jacobian_inv(phi), 1, 2), dhdxi[:, 3:])
    np.testing.assert_allclose(h_b, RegularGridInterpolator(axes, h)(xi), atol=1e-6)
    np.testing.assert_allclose(g_b, np.concatenate([dhdxi[:, :3], twist_ang], axis=1), atol=1e-6)


def test_single_equals_batch(arts: dict[str, Path], backend: str) -> None:
    ss = safeset.load(arts["ball"], backend=backend)
    rng = np.random.default_rng(3)
    xi = _interior(BALL, rng.random((100, 6)))
    xi[:10] += 0.5  # some outside the grid
    pos, quat = _pose(BALL, xi)
    h_b, g_b = ss.h_and_grad_batch(pos, quat)
    np.testing.assert_allclose(ss.h_batch(pos, quat), h_b, atol=INTERP_TOL)
    np.testing.assert_allclose(ss.grad_batch(pos, quat), g_b, atol=INTERP_TOL)
    for i in range(len(xi)):
        h, g = ss.h_and_grad(pos[i], quat[i])
        assert h == pytest.approx(h_b[i], abs=INTERP_TOL)
        assert ss.h(pos[i], quat[i]) == pytest.approx(h_b[i], abs=INTERP_TOL)
        np.testing.assert_allclose(g, g_b[i], atol=INTERP_TOL)
        np.testing.assert_allclose(ss.grad(pos[i], quat[i]), g_b[i], atol=INTERP_TOL)


def test_numba_equals_numpy(arts: dict[str, Path]) -> None:
    pytest.importorskip("numba")
    a = safeset.load(arts["ball"], backend="numpy")
    b = a.with_backend("numba")
    assert (a.backend, b.backend) == ("numpy", "numba")
    rng = np.random.default_rng(4)
    xi = _interior(BALL, rng.random((2000, 6)) * 1.2 - 0.1)
    pos, quat = _pose(BALL, xi)
    for fa, fb in [(a.h_batch, b.h_batch), (a.grad_batch, b.grad_batch)]:
        np.testing.assert_allclose(fa(pos, quat), fb(pos, quat), atol=INTERP_TOL)
    np.testing.assert_allclose(a.h_xi_batch(xi), b.h_xi_batch(xi), atol=INTERP_TOL)


def test_chunking_does_not_change_values(arts: dict[str, Path], backend: str) -> None:
    a = safeset.load(arts["ball"], backend=backend)
    b = safeset.load(arts["ball_split"], backend=backend)  # chunks split the orientation block
    assert a.n_blocks == b.n_blocks
    rng = np.random.default_rng(5)
    xi = _interior(BALL, rng.random((300, 6)))
    pos, quat = _pose(BALL, xi)
    np.testing.assert_array_equal(a.h_batch(pos, quat), b.h_batch(pos, quat))
    np.testing.assert_array_equal(a.grad_batch(pos, quat), b.grad_batch(pos, quat))


def test_memory_follows_the_support(arts: dict[str, Path]) -> None:
    ss = safeset.load(arts["ball"], backend="numpy")
    xi = BALL.nodes()
    # Position nodes whose orientation block holds a supported node.
    expected = int(np.count_nonzero(BALL.support(xi).reshape(8**3, -1).any(axis=1)))
    assert ss.n_blocks == expected + 1  # + the shared outside block
    dense = int(np.prod(BALL.shape)) * 7 * 4
    assert ss.nbytes < dense * (expected + 2) / 512


@settings(max_examples=60, deadline=None)
@given(u=unit6, twist=direction)
def test_grad_is_the_twist_derivative_of_h(arts: dict[str, Path], backend: str, u: np.ndarray,
                                           twist: np.ndarray) -> None:
    """grad^T (v, omega) = d/de h(p + e v, Exp(e omega) R), omega in the world frame (correction 6)."""
    ss = safeset.load(arts["quad"], backend=backend) if backend not in _cache else _cache[backend]
    _cache[backend] = ss
    twist = twist / np.linalg.norm(twist)
    pos, quat = _pose(QUAD, _interior(QUAD, u))
    R = quat_to_matrix(quat)

    def h_true(e: float) -> float:
        q = matrix_to_quat(so3_exp(e * twist[3:]) @ R)
        return float(QUAD.h(_xi_reference(QUAD, pos + e * twist[:3], q)))

    fd = (h_true(FD_EPS) - h_true(-FD_EPS)) / (2 * FD_EPS)
    # The quadratic's gradient is linear in xi, so its interpolation is exact and grad() must match the
    # analytic twist derivative to finite-difference accuracy.
    assert ss.grad(pos, quat) @ twist == pytest.approx(fd, abs=FD_TOL)


_cache: dict[str, SafeSet] = {}
_cache_lin: dict[str, SafeSet] = {}


@settings(max_examples=60, deadline=None)
@given(u=unit6, twist=direction)
def test_grad_matches_finite_differences_of_h(arts: dict[str, Path], backend: str, u: np.ndarray,
                                             twist: np.ndarray) -> None:
    """Finite differences of the runtime's own h() along a twist (linear h: interpolation is exact)."""
    ss = safeset.load(arts["linear"], backend=backend) if backend not in _cache_lin else _cache_lin[backend]
    _cache_lin[backend] = ss
    twist = twist / np.linalg.norm(twist)
    pos, quat = _pose(LINEAR, _interior(LINEAR, u))
    R = quat_to_matrix(quat)

    def h(e: float) -> float:
        return ss.h(pos + e * twist[:3], matrix_to_quat(so3_exp(e * twist[3:]) @ R))

    fd = (h(FD_EPS) - h(-FD_EPS)) / (2 * FD_EPS)
    assert ss.grad(pos, quat) @ twist == pytest.approx(fd, abs=FD_TOL)


def test_grad_tracks_finite_differences_on_a_curved_h(arts: dict[str, Path]) -> None:
    """On the quadratic, FD of the interpolated h differs from the interpolated gradient by O(step)."""
    ss = safeset.load(arts["quad"], backend="numpy")
    rng = np.random.default_rng(6)
    step = np.array(QUAD.step)
    for _ in range(50):
        xi = _interior(QUAD, rng.random(6))
        pos, quat = _pose(QUAD, xi)
        g = ss.grad_batch(pos[None], quat[None])[0]
        for k in range(3):  # translations: the position part is the plain xi gradient
            e = np.zeros(3)
            e[k] = FD_EPS
            fd = (ss.h(pos + e, quat) - ss.h(pos - e, quat)) / (2 * FD_EPS)
            assert g[k] == pytest.approx(fd, abs=2 * step[k])  # |d2h/dp2| = 2


def test_outside_the_grid(arts: dict[str, Path], backend: str) -> None:
    ss = safeset.load(arts["ball"], backend=backend)
    lo, hi = np.array(ss.axes.lower), np.array(ss.axes.upper)
    rng = np.random.default_rng(7)
    xi = lo + (hi - lo) * rng.uniform(-0.5, 1.5, (300, 6))
    xi = xi[np.any((xi < lo) | (xi > hi), axis=1)]
    xi[:, 3:] = np.clip(xi[:, 3:], -2.5, 2.5)  # keep rotation vectors unambiguous (|phi| < pi)
    xi = xi[np.linalg.norm(xi[:, 3:], axis=1) < 3.0]
    xi = xi[np.any((xi < lo) | (xi > hi), axis=1)]
    pos, quat = _pose(BALL, xi)
    h, g = ss.h_and_grad_batch(pos, quat)
    assert np.all(h == ss.h_out)
    # Undo the twist map to get the xi gradient: it is the unit vector to the nearest grid point.
    R_ref = quat_to_matrix(BALL.reference_quat_xyzw)
    jl_t = np.swapaxes(left_jacobian_inv(xi[:, 3:]), 1, 2)
    g_phi = np.linalg.solve(jl_t, (g[:, 3:] @ R_ref)[..., None])[..., 0]
    g_xi = np.concatenate([g[:, :3], g_phi], axis=1)
    to_grid = np.clip(xi, lo, hi) - xi
    np.testing.assert_allclose(g_xi, to_grid / np.linalg.norm(to_grid, axis=1, keepdims=True), atol=1e-9)
    for i in range(10):
        assert ss.h(pos[i], quat[i]) == ss.h_out
        np.testing.assert_allclose(ss.grad(pos[i], quat[i]), g[i], atol=1e-12)


@pytest.mark.parametrize(
    ("pos", "quat", "message"),
    [
        ([np.nan, 0, 0], [0, 0, 0, 1], "pos contains NaN or inf"),
        ([0, np.inf, 0], [0, 0, 0, 1], "pos contains NaN or inf"),
        ([0, 0, 0], [0, 0, np.nan, 1], "quat_xyzw contains NaN or inf"),
        ([0, 0, 0], [0, 0, 0, 1.5], "quat_xyzw: .*norm 1.5"),
        ([0, 0, 0], [0, 0, 0, 0], "quat_xyzw: .*norm 0"),
        ([0, 0], [0, 0, 0, 1], r"pos must have shape \(3,\)"),
        ([0, 0, 0], [0, 0, 1], r"quat_xyzw must have shape \(4,\)"),
    ],
)
def test_bad_pose_is_a_clear_error(arts: dict[str, Path], backend: str, pos: list, quat: list,
                                   message: str) -> None:
    ss = safeset.load(arts["ball"], backend=backend)
    for fn in (ss.h, ss.grad, ss.h_and_grad):
        with pytest.raises(ValueError, match=message):
            fn(np.array(pos, dtype=float), np.array(quat, dtype=float))
    if len(pos) == 3 and len(quat) == 4:
        P = np.zeros((5, 3))
        Q = np.tile([0.0, 0.0, 0.0, 1.0], (5, 1))
        P[3], Q[3] = pos, quat
        for fn in (ss.h_batch, ss.grad_batch):
            with pytest.raises(ValueError, match=message.split(":")[0]):
                fn(P, Q)


def test_nearly_unit_quaternion_is_normalized(arts: dict[str, Path], backend: str) -> None:
    ss = safeset.load(arts["quad"], backend=backend)
    pos, quat = _pose(QUAD, _interior(QUAD, np.full(6, 0.4)))
    assert ss.h(pos, quat * 1.004) == pytest.approx(ss.h(pos, quat), abs=1e-12)
