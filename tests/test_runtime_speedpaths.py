"""The numba fast paths (safeset._numba, compiling safeset._kernels) against the numpy reference running the
same source: values, statuses, errors, unusual inputs, threads."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import safeset
from safeset import SafeSet
from tests.safeset_factory import Scene, write_scene

pytest.importorskip("numba")

SCENE = Scene(seed=5, holes=8, support_radius=0.15)
VALUE_TOL = 1e-9  # the same arithmetic compiled and interpreted (libm may differ in the last bits)
U_TOL = 1e-9  # filtered actions


LENSES = {"pinhole": {}, "fisheye": {"camera_model": "fisheye", "D": (0.08, -0.04, 0.01, -0.002)},
          "opencv": {"camera_model": "opencv", "D": (-0.25, 0.08, 0.0012, -0.0008, -0.01, 0.05, 0.01, 0.002)}}


@pytest.fixture(scope="module", params=[("float32", "pinhole"), ("float64", "pinhole"), ("float32", "fisheye"),
                                        ("float64", "opencv")], ids=lambda p: "-".join(p))
def pair(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> tuple[SafeSet, SafeSet]:
    """(numpy, numba) views of one artifact, for both node-table dtypes and with a lens."""
    dtype, lens = request.param
    scene = dataclasses.replace(SCENE, **LENSES[lens])
    path = write_scene(tmp_path_factory.mktemp("speed") / "safeset.zarr", scene, dtype=dtype)
    a = safeset.load(path, backend="numpy")
    return a, a.with_backend("numba")


def _poses(n: int, seed: int, spread: float = 1.3) -> tuple[np.ndarray, np.ndarray]:
    """pos [n, 3], quat [n, 4]: inside the grid, across the support boundary, and some off the grid."""
    rng = np.random.default_rng(seed)
    lo, step, shape = (np.asarray(x, dtype=float) for x in (SCENE.lower, SCENE.step, SCENE.shape))
    xi = lo + step * (shape - 1) * (0.5 + spread * (rng.random((n, 6)) - 0.5))
    pos, quat = SCENE.pose(xi)
    return pos, quat * rng.uniform(0.995, 1.005, (n, 1))  # norms within tolerance


def test_batch_kernels_equal_numpy(pair: tuple[SafeSet, SafeSet]) -> None:
    a, b = pair
    pos, quat = _poses(3000, 0)  # more than one tile, a partial last tile
    np.testing.assert_allclose(b.h_batch(pos, quat), a.h_batch(pos, quat), rtol=0, atol=VALUE_TOL)
    h_a, g_a = a.h_and_grad_batch(pos, quat)
    h_b, g_b = b.h_and_grad_batch(pos, quat)
    np.testing.assert_allclose(h_b, h_a, rtol=0, atol=VALUE_TOL)
    np.testing.assert_allclose(g_b, g_a, rtol=0, atol=VALUE_TOL)
    xi = a.xi_batch(pos, quat)
    np.testing.assert_allclose(b.h_xi_batch(xi), a.h_xi_batch(xi), rtol=0, atol=VALUE_TOL)
    assert np.any(h_a == a.h_out) and np.any(h_a > 0)  # the sample covers outside and inside


def test_single_kernels_equal_numpy(pair: tuple[SafeSet, SafeSet]) -> None:
    a, b = pair
    pos, quat = _poses(300, 1)
    for i in range(len(pos)):
        p, q = pos[i], quat[i]
        assert b.h(p, q) == pytest.approx(a.h(p, q), abs=VALUE_TOL)
        np.testing.assert_allclose(b.grad(p, q), a.grad(p, q), rtol=0, atol=VALUE_TOL)
        h_a, g_a = a.h_and_grad(p, q)
        h_b, g_b = b.h_and_grad(p, q)
        assert isinstance(h_b, float) and h_b == pytest.approx(h_a, abs=VALUE_TOL)
        np.testing.assert_allclose(g_b, g_a, rtol=0, atol=VALUE_TOL)


def test_constant_h_stays_exact(pair: tuple[SafeSet, SafeSet]) -> None:
    """Off the grid, and where the goal is out of view on the support, h is exactly h_out and -tau."""
    a, b = pair
    pos, quat = _poses(2000, 2)
    for ss in (a, b):
        h = ss.h_batch(pos, quat)
        assert np.any(h == ss.h_out) and np.any(h == -ss.tau)
        assert np.all((h >= -ss.tau) | (h == ss.h_out))  # nothing between h_out and -tau on this scene


@pytest.mark.parametrize("kwargs", [{}, {"u_min": -1.0, "u_max": 1.0}, {"weights": [1, 2, 3, 1, 2, 3]},
                                    {"u_min": [-0.2] * 6, "u_max": np.full(6, 0.3), "weights": np.arange(1.0, 7.0)},
                                    {"u_min": 0.05, "u_max": 0.1}, {"action": "delta_pose", "dt": 0.1},
                                    {"alpha": 0.5}, {"gamma": 0.05}, {"dt": 0.2}])
def test_filter_kernels_equal_numpy(pair: tuple[SafeSet, SafeSet], kwargs: dict) -> None:
    a, b = pair
    pos, quat = _poses(200, 3)
    rng = np.random.default_rng(3)
    statuses = set()
    for i in range(len(pos)):
        u = rng.normal(size=6) * 2
        ra, rb = a.filter(pos[i], quat[i], u, **kwargs), b.filter(pos[i], quat[i], u, **kwargs)
        assert (rb.status, rb.intervened) == (ra.status, ra.intervened)
        assert isinstance(rb.h, float) and rb.h == pytest.approx(ra.h, abs=VALUE_TOL)
        assert rb.h_next == pytest.approx(ra.h_next, abs=VALUE_TOL)
        np.testing.assert_allclose(rb.u, ra.u, rtol=0, atol=U_TOL)
        np.testing.assert_allclose(rb.grad, ra.grad, rtol=0, atol=VALUE_TOL)
        assert rb.multiplier == pytest.approx(ra.multiplier, rel=1e-9, abs=1e-12)
        # Lists take the reference checks, then the same kernel.
        rl = b.filter(pos[i].tolist(), quat[i].tolist(), u.tolist(), **kwargs)
        assert rl.status == rb.status
        np.testing.assert_allclose(rl.u, rb.u, rtol=0, atol=U_TOL)
        statuses.add(ra.status)
    assert len(statuses) >= 2  # the sample exercises more than one branch


def test_inputs_the_kernels_do_not_take_agree(pair: tuple[SafeSet, SafeSet]) -> None:
    """float32, read-only and strided inputs take the reference checks, with the same results."""
    a, b = pair
    pos, quat = _poses(5, 4)
    u = np.array([0.5, -0.2, 0.1, 0.3, 0.0, -0.4])
    ro = pos[0].copy()
    ro.flags.writeable = False
    strided = np.repeat(quat[0], 2)[::2]
    for p, q, un in [(pos[0].astype(np.float32), quat[0], u), (ro, quat[0], u), (pos[0], strided, u),
                     (pos[0], quat[0], u.astype(np.float32)), (tuple(pos[0]), quat[0], tuple(u))]:
        ra, rb = a.filter(p, q, un), b.filter(p, q, un)
        assert ra.status == rb.status
        np.testing.assert_allclose(rb.u, ra.u, rtol=0, atol=U_TOL)
        assert b.h(p, q) == pytest.approx(a.h(p, q), abs=VALUE_TOL)
        np.testing.assert_allclose(b.grad(p, q), a.grad(p, q), rtol=0, atol=VALUE_TOL)


BAD_FILTER = [
    (([np.nan, 0, 0], [0, 0, 0, 1], np.zeros(6)), {}, "pos contains NaN"),
    (([1e308, 1e308, 0], [0, 0, 0, 1], np.zeros(6)), {}, "pos is too large"),
    (([0.5, 0, 0.3], [0, np.inf, 0, 1], np.zeros(6)), {}, "quat_xyzw contains NaN or inf"),
    (([0.5, 0, 0.3], [0, 0, 0, 1.5], np.zeros(6)), {}, "quat_xyzw: .*norm 1.5"),
    (([0.5, 0, 0.3, 0], [0, 0, 0, 1], np.zeros(6)), {}, r"pos must have shape \(3,\)"),
    (([0.5, 0, 0.3], [0, 0, 0, 1], [0, 0, np.nan, 0, 0, 0]), {}, "u_nominal contains NaN"),
    (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(5)), {}, r"u_nominal must have shape \(6,\)"),
    (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(6)), {"alpha": -1.0}, "alpha must be finite and >= 0"),
    (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(6)), {"dt": 0.0}, "dt must be"),
    (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(6)), {"gamma": np.nan}, "gamma must be"),
    (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(6)), {"weights": [1, 1, 1, 1, 1, -1]}, "weights must be > 0"),
    (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(6)), {"weights": [1.0]}, r"weights must have shape \(6,\)"),
    (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(6)), {"u_min": np.ones((1, 6))}, r"u_min must have shape \(6,\)"),
    (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(6)), {"u_min": 1, "u_max": -1}, "u_min must be <= u_max"),
    (([0.5, 0, 0.3], [0, 0, 0, 1], np.zeros(6)), {"u_max": [np.nan] * 6}, "u_max contains NaN"),
    (([0.5, 0, 0.3], [0, 0, 0, 1], [np.nan] * 6), {"u_max": [np.nan] * 6}, "u_nominal contains NaN"),
]


@pytest.mark.parametrize(("args", "kwargs", "message"), BAD_FILTER)
def test_bad_filter_input_raises_the_reference_error(pair: tuple[SafeSet, SafeSet], args: tuple, kwargs: dict,
                                                     message: str) -> None:
    for ss in pair:
        for convert in (lambda x: np.array(x, dtype=float), list):
            with pytest.raises(ValueError, match=message):
                ss.filter(*(convert(x) for x in args), **kwargs)


@pytest.mark.parametrize(("pos", "quat", "message"), [
    ([np.nan, 0, 0], [0, 0, 0, 1], r"pos contains NaN or inf \(row 7"),
    ([0, 0, 0], [0, np.inf, 0, 1], r"quat_xyzw contains NaN or inf \(row 7"),
    ([0, 0, 0], [0, 0, 0, 1.5], "quat_xyzw: quaternion at index \\(7,\\) has norm 1.5"),
    ([0, 0, 0], [0, 0, 0, 0], "quat_xyzw: quaternion at index \\(7,\\) has norm 0"),
])
def test_bad_batch_row_is_named(pair: tuple[SafeSet, SafeSet], pos: list, quat: list, message: str) -> None:
    """The fused per-row check of the batch kernels raises the reference error naming the first bad row."""
    P, Q = _poses(1000, 5)
    P[7], Q[7] = pos, quat
    P[900], Q[900] = pos, quat  # a later bad row is not the one named
    for ss in pair:
        for fn in (ss.h_batch, ss.h_and_grad_batch, ss.grad_batch):
            with pytest.raises(ValueError, match=message):
                fn(P, Q)


def test_bad_xi_row_is_named(pair: tuple[SafeSet, SafeSet]) -> None:
    xi = np.zeros((500, 6))
    xi[123, 4] = np.inf
    for ss in pair:
        with pytest.raises(ValueError, match=r"xi contains NaN or inf \(row 123"):
            ss.h_xi_batch(xi)


def test_norm_at_the_tolerance_follows_the_reference(pair: tuple[SafeSet, SafeSet]) -> None:
    """A row the kernel's norm check flags but the reference accepts is evaluated, not rejected."""
    a, b = pair
    pos, quat = _poses(300, 6)
    from safeset.conventions import QUAT_NORM_TOL, normalize_quat

    for k in range(50):  # at the tolerance, as close as the reference still accepts
        q = quat[10] * (1.0 + QUAT_NORM_TOL - k * 1e-16) / np.linalg.norm(quat[10])
        try:
            normalize_quat(q)
        except ValueError:
            continue
        quat[10] = q
        break
    np.testing.assert_allclose(b.h_batch(pos, quat), a.h_batch(pos, quat), rtol=0, atol=VALUE_TOL)


def test_threads_share_one_instance(pair: tuple[SafeSet, SafeSet]) -> None:
    """Concurrent single and batch calls on one instance give the sequential results."""
    from concurrent.futures import ThreadPoolExecutor

    _, b = pair
    pos, quat = _poses(400, 7)
    u = np.tile([0.5, -0.2, 0.1, 0.3, 0.0, -0.4], (len(pos), 1))
    want_u = np.array([b.filter(pos[i], quat[i], u[i]).u for i in range(len(pos))])
    want_h = b.h_batch(pos, quat)

    def work(k: int) -> bool:
        if k % 2:
            return bool(np.array_equal(b.h_batch(pos, quat), want_h))
        got = np.array([b.filter(pos[i], quat[i], u[i]).u for i in range(len(pos))])
        return bool(np.array_equal(got, want_u))

    with ThreadPoolExecutor(4) as ex:
        assert all(ex.map(work, range(8)))


def test_warm_up_compiles_batches_without_changing_them(pair: tuple[SafeSet, SafeSet]) -> None:
    """warm_up() is a no-op on numpy and leaves the numba batch results as they were."""
    a, b = pair
    pos, quat = _poses(50, 8)
    before = b.h_batch(pos, quat)
    a.warm_up()
    b.warm_up()
    np.testing.assert_array_equal(b.h_batch(pos, quat), before)
    np.testing.assert_allclose(before, a.h_batch(pos, quat), rtol=0, atol=VALUE_TOL)


def test_one_source() -> None:
    """The compiled kernels are the numpy path's own functions (no second implementation to drift)."""
    from safeset import _kernels, _numba

    assert _numba.pose_eval is _kernels.pose_eval
    assert _numba.single_kernels(np.dtype(np.float32)).filter_one.py_func is _kernels.filter_one
    assert _numba.qp_box.py_func is _kernels.qp_box
