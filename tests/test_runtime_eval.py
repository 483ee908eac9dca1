"""h and its gradient: against ground truth (the scene scored directly), the stored node values, finite
differences of the runtime's own h, and safeset.conventions."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

import safeset
from safeset import _kernels, geometry
from safeset.conventions import left_jacobian_inv, pose_from_pos_quat, quat_to_matrix, so3_exp, so3_log
from safeset.schema import open_artifact
from tests.safeset_factory import Scene, write_scene


def _has_numba() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


BACKENDS = ["numpy", pytest.param("numba", marks=pytest.mark.skipif(not _has_numba(), reason="numba not installed"))]

SMOOTH = Scene(seed=0)  # smooth random rho with support holes
ROUGH = Scene(seed=3, holes=10, support_radius=0.14, step=(0.04, 0.04, 0.04, 0.25, 0.25, 0.25),
              shape=(9, 9, 9, 5, 5, 5), lower=(0.34, -0.16, 0.13, -0.5, -0.5, -0.5))
# The same with lenses (a wider view, so the distortion matters across the image)
FISHEYE = dataclasses.replace(ROUGH, focal=45.0, camera_model="fisheye", D=(0.08, -0.04, 0.01, -0.002))
OPENCV = dataclasses.replace(SMOOTH, focal=50.0, camera_model="opencv",
                             D=(-0.25, 0.08, 0.0012, -0.0008, -0.01, 0.05, 0.01, 0.002))
SCENES = {"smooth": SMOOTH, "rough": ROUGH, "fisheye": FISHEYE, "opencv": OPENCV}

DTYPE = {"smooth": "float64", "rough": "float32", "fisheye": "float32", "opencv": "float64"}
VALUE_TOL = 1e-12  # the same arithmetic, float64
DIRECT_TOL = 1e-9  # against the scene scored through safeset.geometry and an explicit corner loop
FD_EPS = 1e-6  # central-difference step along a twist (s, for |v| ~ 0.1 m/s, |omega| ~ 1 rad/s)
FD_TOL = 1e-5  # |grad . u - fd| / (1 + |fd|), smooth in-cell stencils


@pytest.fixture(scope="module")
def arts(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("eval")
    return {
        "smooth": write_scene(root / "smooth.zarr", SMOOTH, dtype="float64"),
        "rough": write_scene(root / "rough.zarr", ROUGH),
        "rough_split": write_scene(root / "rough_split.zarr", ROUGH, chunks=(4, 4, 4, 2, 5, 3)),
        "fisheye": write_scene(root / "fisheye.zarr", FISHEYE),
        "opencv": write_scene(root / "opencv.zarr", OPENCV, dtype="float64"),
    }


@pytest.fixture(scope="module", params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    return str(request.param)


def _in_grid(scene: Scene, n: int, seed: int, margin: float = 0.0) -> np.ndarray:
    """Grid coordinates [n, 6] uniform in the grid (``margin`` cells from its faces)."""
    rng = np.random.default_rng(seed)
    lo, step, shape = (np.asarray(x, dtype=float) for x in (scene.lower, scene.step, scene.shape))
    return lo + step * (margin + (shape - 1 - 2 * margin) * rng.random((n, 6)))


def _xi_reference(scene: Scene, pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    R_ref = quat_to_matrix(scene.reference_quat_xyzw)
    return np.concatenate([pos, so3_log(R_ref.T @ quat_to_matrix(quat))], axis=-1)


def _step(pos: np.ndarray, quat: np.ndarray, u: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """step_pose-style integration (p + v eps, Exp(omega eps) R) of poses [N] along twists u [N, 6]."""
    from safeset.conventions import matrix_to_quat

    return pos + u[:, :3] * eps, matrix_to_quat(so3_exp(u[:, 3:] * eps) @ quat_to_matrix(quat))


def test_xi_matches_conventions(arts: dict[str, Path], backend: str) -> None:
    ss = safeset.load(arts["smooth"], backend=backend)
    rng = np.random.default_rng(0)
    quat = rng.normal(size=(200, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    pos = rng.normal(size=(200, 3))
    ref = _xi_reference(SMOOTH, pos, quat)
    np.testing.assert_allclose(ss.xi_batch(pos, quat), ref, atol=1e-9)
    for i in range(20):
        np.testing.assert_allclose(ss.xi(pos[i], quat[i]), ref[i], atol=1e-9)
        np.testing.assert_allclose(ss.xi(pos[i], -quat[i]), ref[i], atol=1e-9)  # double cover


def test_h_at_nodes_equals_the_stored_node_h(arts: dict[str, Path], backend: str) -> None:
    """At a node the runtime's h is the writer's h_node (same formulas, same rho)."""
    ss = safeset.load(arts["rough"], backend=backend)
    with open_artifact(arts["rough"]) as art:
        h_node = art.read("h").astype(float)
        support = art.read("support")
    xi = ROUGH.nodes()
    # nodes on the grid's upper faces round to either side: keep them one node inside
    sel = (slice(0, -1),) * 6
    xi, h_node, support = xi[sel].reshape(-1, 6), h_node[sel].ravel(), support[sel].ravel()
    pos, quat = ROUGH.pose(xi)
    h = ss.h_batch(pos, quat)
    np.testing.assert_allclose(h[support], h_node[support], atol=1e-6)  # float32 node values
    assert np.all(h[~support] == ss.h_out)
    np.testing.assert_allclose(ss.h_xi_batch(xi), h, atol=1e-12)
    assert 0.05 < np.mean(h >= 0) < 0.8


def test_h_is_the_scene_scored_directly(arts: dict[str, Path], backend: str) -> None:
    """Off the nodes too: closed-form FOV (through the lens) and m_low at the pose, rho interpolated (the model
    of schema v3)."""
    for name, scene in SCENES.items():
        ss = safeset.load(arts[name], backend=backend)
        xi = _in_grid(scene, 3000, 1, margin=1e-6)
        pos, quat = scene.pose(xi)
        h = ss.h_batch(pos, quat)
        direct = scene.h_direct(xi, DTYPE[name])
        on = ~np.isnan(direct)
        np.testing.assert_allclose(h[on], direct[on], rtol=0, atol=DIRECT_TOL)
        assert np.all(h[~on] == ss.h_out)  # off the support (nearest node): outside
        assert np.mean(h >= 0) > 0.05 and np.any(~on)


def test_single_equals_batch(arts: dict[str, Path], backend: str) -> None:
    ss = safeset.load(arts["rough"], backend=backend)
    xi = _in_grid(ROUGH, 150, 3)
    xi[:15] += 0.5  # some off the grid
    pos, quat = ROUGH.pose(xi)
    h_b, g_b = ss.h_and_grad_batch(pos, quat)
    np.testing.assert_allclose(ss.h_batch(pos, quat), h_b, atol=VALUE_TOL)
    np.testing.assert_allclose(ss.grad_batch(pos, quat), g_b, atol=VALUE_TOL)
    for i in range(len(xi)):
        h, g = ss.h_and_grad(pos[i], quat[i])
        assert h == pytest.approx(h_b[i], abs=VALUE_TOL)
        assert ss.h(pos[i], quat[i]) == pytest.approx(h_b[i], abs=VALUE_TOL)
        assert ss.h(pos[i].tolist(), quat[i].tolist()) == pytest.approx(h_b[i], abs=VALUE_TOL)
        np.testing.assert_allclose(g, g_b[i], atol=VALUE_TOL)
        np.testing.assert_allclose(ss.grad(pos[i], quat[i]), g_b[i], atol=VALUE_TOL)


def test_chunking_does_not_change_values(arts: dict[str, Path], backend: str) -> None:
    a = safeset.load(arts["rough"], backend=backend)
    b = safeset.load(arts["rough_split"], backend=backend)
    pos, quat = ROUGH.pose(_in_grid(ROUGH, 500, 4))
    np.testing.assert_array_equal(a.h_batch(pos, quat), b.h_batch(pos, quat))
    np.testing.assert_array_equal(a.grad_batch(pos, quat), b.grad_batch(pos, quat))


def test_memory_is_one_dense_node_table(arts: dict[str, Path]) -> None:
    ss = safeset.load(arts["rough"], backend="numpy")
    n = int(np.prod(ROUGH.shape))
    assert ss.nbytes == n * 3 * 4 + _kernels.NMODEL * 8  # float32 rho, sdist, support


def _fd_check(ss: safeset.SafeSet, xi: np.ndarray, seed: int, scene: Scene) -> tuple[int, np.ndarray]:
    """grad . u against central differences of the runtime's h along random twists u; returns how many
    stencils were smooth (no cell face, support edge or min/clip kink inside) and the gradients there."""
    rng = np.random.default_rng(seed)
    pos, quat = scene.pose(xi)
    u = rng.normal(size=(len(xi), 6)) * [0.1, 0.1, 0.1, 1.0, 1.0, 1.0]
    h, g = ss.h_and_grad_batch(pos, quat)

    def hs(eps: float) -> np.ndarray:
        return ss.h_batch(*_step(pos, quat, u, eps))

    fd = (hs(FD_EPS) - hs(-FD_EPS)) / (2 * FD_EPS)
    fd2 = (hs(2 * FD_EPS) - hs(-2 * FD_EPS)) / (4 * FD_EPS)
    smooth = (h != ss.h_out) & (np.abs(fd - fd2) < 1e-7 * (1 + np.abs(fd)))
    pred = np.einsum("ni,ni->n", g, u)
    err = np.abs(pred[smooth] - fd[smooth]) / (1 + np.abs(fd[smooth]))
    assert err.max() < FD_TOL, (err.max(), np.argmax(err))
    return int(smooth.sum()), g[smooth]


def test_grad_is_the_derivative_of_the_h_the_runtime_evaluates(arts: dict[str, Path], backend: str) -> None:
    """One function: the filter's gradient is the slope of the shipped h, support edges and lenses included."""
    for name, scene in SCENES.items():
        ss = safeset.load(arts[name], backend=backend)
        xi = _in_grid(scene, 1500, 5, margin=0.05)
        n_smooth, g = _fd_check(ss, xi, 6, scene)
        on = ~np.isnan(scene.h_direct(xi))
        assert n_smooth > 0.6 * on.sum()
        assert np.mean(np.abs(g[:, 3:]).sum(axis=1) > 1e-3) > 0.3  # the rotational part is exercised


def test_grad_at_points_where_rho_decides(arts: dict[str, Path], backend: str) -> None:
    """Where FOV*rho - tau is the active term and FOV > 0, both rho*grad FOV and FOV*grad rho enter."""
    ss = safeset.load(arts["rough"], backend=backend)
    xi = _in_grid(ROUGH, 4000, 8, margin=0.05)
    direct = ROUGH.h_direct(xi)
    pos, quat = ROUGH.pose(xi)
    fov = geometry.fov(pose_from_pos_quat(pos, quat) @ ROUGH.eef_from_cam, ROUGH.goal, ROUGH.K, ROUGH.width,
                       ROUGH.height, ROUGH.fov_sigma)[0]
    sel = ~np.isnan(direct) & (fov > 0.2) & (np.abs(direct) < 0.3)
    assert sel.sum() > 100
    n_smooth, _ = _fd_check(ss, xi[sel], 9, ROUGH)
    assert n_smooth > 0.5 * sel.sum()


def test_off_the_support_grad_is_the_way_back(arts: dict[str, Path], backend: str) -> None:
    """Off the support (in the grid) grad = -grad(sdist), the interpolated distance field's slope."""
    from scipy.interpolate import RegularGridInterpolator

    ss = safeset.load(arts["rough"], backend=backend)
    with open_artifact(arts["rough"]) as art:
        sdist = art.read("sdist").astype(float)
    rgi = RegularGridInterpolator([ROUGH.axis(k) for k in range(6)], sdist)
    xi = _in_grid(ROUGH, 3000, 10, margin=0.05)
    off = np.isnan(ROUGH.h_direct(xi))
    xi = xi[off]
    assert len(xi) > 50
    pos, quat = ROUGH.pose(xi)
    h, g = ss.h_and_grad_batch(pos, quat)
    assert np.all(h == ss.h_out)
    rng = np.random.default_rng(11)
    u = rng.normal(size=(len(xi), 6)) * [0.1, 0.1, 0.1, 1.0, 1.0, 1.0]

    def sd(eps: float) -> np.ndarray:
        p, q = _step(pos, quat, u, eps)
        return rgi(_xi_reference(ROUGH, p, q))

    fd = (sd(FD_EPS) - sd(-FD_EPS)) / (2 * FD_EPS)
    fd2 = (sd(2 * FD_EPS) - sd(-2 * FD_EPS)) / (4 * FD_EPS)
    smooth = np.abs(fd - fd2) < 1e-7 * (1 + np.abs(fd))
    assert smooth.mean() > 0.8
    np.testing.assert_allclose(-np.einsum("ni,ni->n", g, u)[smooth], fd[smooth], atol=1e-6)
    assert np.all(np.abs(g).sum(axis=1) > 0)


def test_off_the_grid(arts: dict[str, Path], backend: str) -> None:
    ss = safeset.load(arts["rough"], backend=backend)
    lo, hi = np.array(ss.axes.lower), np.array(ss.axes.upper)
    rng = np.random.default_rng(7)
    xi = lo + (hi - lo) * rng.uniform(-0.5, 1.5, (300, 6))
    xi[:, 3:] = np.clip(xi[:, 3:], -2.5, 2.5)  # keep rotation vectors unambiguous (|phi| < pi)
    xi = xi[(np.linalg.norm(xi[:, 3:], axis=1) < 3.0) & np.any((xi < lo) | (xi > hi), axis=1)]
    pos, quat = ROUGH.pose(xi)
    h, g = ss.h_and_grad_batch(pos, quat)
    assert np.all(h == ss.h_out)
    # Undo the twist map to get the xi gradient: it is the unit vector to the nearest grid point.
    R_ref = quat_to_matrix(ROUGH.reference_quat_xyzw)
    jl_t = np.swapaxes(left_jacobian_inv(xi[:, 3:]), 1, 2)
    g_phi = np.linalg.solve(jl_t, (g[:, 3:] @ R_ref)[..., None])[..., 0]
    g_xi = np.concatenate([g[:, :3], g_phi], axis=1)
    to_grid = np.clip(xi, lo, hi) - xi
    np.testing.assert_allclose(g_xi, to_grid / np.linalg.norm(to_grid, axis=1, keepdims=True), atol=1e-9)
    for i in range(10):
        assert ss.h(pos[i], quat[i]) == ss.h_out
        np.testing.assert_allclose(ss.grad(pos[i], quat[i]), g[i], atol=1e-12)


def test_numba_equals_numpy(arts: dict[str, Path]) -> None:
    pytest.importorskip("numba")
    for name, scene in SCENES.items():
        a = safeset.load(arts[name], backend="numpy")
        b = a.with_backend("numba")
        xi = _in_grid(scene, 2000, 12)
        xi[:100] += 0.4
        pos, quat = scene.pose(xi)
        np.testing.assert_allclose(b.h_batch(pos, quat), a.h_batch(pos, quat), rtol=0, atol=1e-9)
        h_a, g_a = a.h_and_grad_batch(pos, quat)
        h_b, g_b = b.h_and_grad_batch(pos, quat)
        np.testing.assert_allclose(h_b, h_a, rtol=0, atol=1e-9)
        np.testing.assert_allclose(g_b, g_a, rtol=0, atol=1e-9)
        np.testing.assert_allclose(b.h_xi_batch(xi), a.h_xi_batch(xi), rtol=0, atol=1e-9)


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
    ss = safeset.load(arts["rough"], backend=backend)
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
    with pytest.raises(ValueError, match="xi contains NaN or inf"):
        ss.h_xi_batch(np.full((2, 6), np.nan))


def test_nearly_unit_quaternion_is_normalized(arts: dict[str, Path], backend: str) -> None:
    ss = safeset.load(arts["smooth"], backend=backend)
    pos, quat = SMOOTH.pose(_in_grid(SMOOTH, 1, 13, margin=1.0)[0])
    assert ss.h(pos, quat * 1.004) == pytest.approx(ss.h(pos, quat), abs=1e-12)
