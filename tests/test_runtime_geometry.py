"""safeset.geometry: the scorer's FOV and low-dim margins, and their twist gradients against finite differences."""

from __future__ import annotations

import numpy as np
import pytest

from safeset import geometry
from safeset.camera import CameraModel
from safeset.conventions import invert_pose, look_at, make_pose, so3_exp
from safeset.errors import ConfigError

GOAL = np.array([0.5, 0.02, 0.05])
K = np.array([[80.0, 0.0, 42.0], [0.0, 78.0, 40.0], [0.0, 0.0, 1.0]])
W, H, SIGMA = 84, 80, 0.35
EEF_FROM_CAM = make_pose(so3_exp([0.05, -0.03, 0.02]), [0.01, -0.02, 0.03])
CONSTRAINTS = {"d_min": 0.12, "d_max": 0.45, "z_min": 0.08, "theta_max_deg": 40.0, "table_scale": 0.05,
               "near_goal": 0.08}
VALUE_TOL = 1e-12  # same formulas, float64
FD_EPS = 1e-6  # finite-difference step along a twist (s)
FD_TOL = 1e-5  # |grad . u - central difference| / (1 + |grad . u|)


# The scorer's formulas as they stood in pipeline/scoring.py before it imported safeset.geometry: the
# independent reference the shared kernels must reproduce.
def _ref_fov(world_from_cam: np.ndarray, goal: np.ndarray, K: np.ndarray, width: int, height: int, sigma: float):  # type: ignore[no-untyped-def]
    cam_from_world = invert_pose(world_from_cam)
    p = (cam_from_world[:, :3, :3] @ goal) + cam_from_world[:, :3, 3]
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (p @ K.T)[:, :2] / z[:, None]
    du = (uv[:, 0] - width / 2) / (sigma * width)
    dv = (uv[:, 1] - height / 2) / (sigma * height)
    inside = (z > 1e-6) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    fov = np.where(inside, np.exp(-0.5 * (du * du + dv * dv)), 0.0)
    return np.nan_to_num(fov), uv, z


def _ref_angle(world_from_eef: np.ndarray, goal: np.ndarray):  # type: ignore[no-untyped-def]
    v = goal - world_from_eef[:, :3, 3]
    d = np.linalg.norm(v, axis=1)
    cos = np.einsum("ni,ni->n", world_from_eef[:, :3, 2], v) / np.maximum(d, 1e-12)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))), d


def _ref_low_dim_margin(world_from_eef: np.ndarray, goal: np.ndarray, c: dict) -> np.ndarray:
    angle, d = _ref_angle(world_from_eef, goal)
    half = max((c["d_max"] - c["d_min"]) / 2, 1e-6)
    m_dist = np.minimum(d - c["d_min"], c["d_max"] - d) / half
    m_table = (world_from_eef[:, 2, 3] - c["z_min"]) / c["table_scale"]
    m_angle = np.clip((c["theta_max_deg"] - angle) / max(c["theta_max_deg"], 1e-6), -1.0, 1.0)
    m_angle = 1.0 - (1.0 - m_angle) * np.minimum(d / c["near_goal"], 1.0)
    return np.minimum(np.minimum(np.clip(m_dist, -1, 1), np.clip(m_table, -1, 1)), m_angle)


def _eef_poses(n: int, seed: int, spread: float = 1.0) -> np.ndarray:
    """Eef poses [n, 4, 4] around the goal, roughly looking at it (+z toward the goal)."""
    rng = np.random.default_rng(seed)
    out = np.empty((n, 4, 4))
    for i in range(n):
        eye = GOAL + np.array([rng.uniform(-0.25, 0.25), rng.uniform(-0.25, 0.25), rng.uniform(0.02, 0.4)])
        T = look_at(eye, GOAL + spread * rng.normal(0, 0.05, 3))
        out[i] = make_pose(so3_exp(spread * rng.normal(0, 0.3, 3)) @ T[:3, :3], eye)
    return out


def _step(T: np.ndarray, u: np.ndarray, eps: float) -> np.ndarray:
    """step_pose-style integration of eef poses [N, 4, 4] along twists u [N, 6] for eps."""
    out = T.copy()
    out[:, :3, 3] += u[:, :3] * eps
    out[:, :3, :3] = so3_exp(u[:, 3:] * eps) @ T[:, :3, :3]
    return out


def test_fov_matches_the_scorer_formula() -> None:
    cams = _eef_poses(500, 0, spread=2.0) @ EEF_FROM_CAM
    f, uv, z = geometry.fov(cams, GOAL, K, W, H, SIGMA)
    f_ref, uv_ref, z_ref = _ref_fov(cams, GOAL, K, W, H, SIGMA)
    np.testing.assert_allclose(f, f_ref, rtol=0, atol=VALUE_TOL)
    np.testing.assert_allclose(z, z_ref, rtol=0, atol=VALUE_TOL)
    ok = np.abs(z_ref) > 1e-6
    np.testing.assert_allclose(uv[ok], uv_ref[ok], rtol=1e-12, atol=1e-9)
    assert 0.2 < np.mean(f > 0) < 1  # the sample has goals in and out of view


def test_low_dim_margin_matches_the_scorer_formula() -> None:
    E = _eef_poses(500, 1, spread=2.0)
    E[:50, :3, 3] = GOAL + np.random.default_rng(2).normal(0, 0.03, (50, 3))  # near the goal: the fade
    np.testing.assert_allclose(geometry.low_dim_margin(E, GOAL, CONSTRAINTS), _ref_low_dim_margin(E, GOAL, CONSTRAINTS),
                               rtol=0, atol=VALUE_TOL)
    a, d = geometry.approach_angle_deg(E, GOAL)
    a_ref, d_ref = _ref_angle(E, GOAL)
    np.testing.assert_allclose(a, a_ref, atol=VALUE_TOL)
    np.testing.assert_allclose(d, d_ref, atol=VALUE_TOL)


def test_the_pipeline_scorer_is_this_module() -> None:
    scoring = pytest.importorskip("pipeline.scoring")
    cams = _eef_poses(50, 2) @ EEF_FROM_CAM
    np.testing.assert_array_equal(scoring.fov_score(cams, GOAL, K, W, H, SIGMA)[0],
                                  geometry.fov(cams, GOAL, K, W, H, SIGMA)[0])
    fisheye = CameraModel(K=K, width=W, height=H, model="fisheye", D=(0.08, -0.04, 0.01, -0.002))
    np.testing.assert_array_equal(scoring.fov_score(cams, GOAL, K, W, H, SIGMA, camera=fisheye)[0],
                                  geometry.fov(cams, GOAL, K, W, H, SIGMA, camera=fisheye)[0])
    E = _eef_poses(50, 3)
    c = scoring.LowDimConstraints(**CONSTRAINTS)
    np.testing.assert_array_equal(scoring.low_dim_margin(E, GOAL, c), geometry.low_dim_margin(E, GOAL, c))


def _check_fd(value, grad, E: np.ndarray, seed: int) -> int:  # type: ignore[no-untyped-def]
    """Compare grad . u with central differences along random twists; returns how many points were smooth."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(len(E), 6)) * [0.2, 0.2, 0.2, 1.0, 1.0, 1.0]
    g = grad(E)
    fd = (value(_step(E, u, FD_EPS)) - value(_step(E, u, -FD_EPS))) / (2 * FD_EPS)
    fd2 = (value(_step(E, u, 2 * FD_EPS)) - value(_step(E, u, -2 * FD_EPS))) / (4 * FD_EPS)
    smooth = np.abs(fd - fd2) < 1e-6 * (1 + np.abs(fd))  # a kink (clip, min, image edge) in the stencil
    pred = np.einsum("ni,ni->n", g, u)
    err = np.abs(pred[smooth] - fd[smooth]) / (1 + np.abs(fd[smooth]))
    assert err.max() < FD_TOL, err.max()
    return int(smooth.sum())


def test_fov_gradient_is_the_twist_derivative() -> None:
    E = _eef_poses(400, 3)

    def value(T: np.ndarray) -> np.ndarray:
        return geometry.fov(T @ EEF_FROM_CAM, GOAL, K, W, H, SIGMA)[0]

    def grad(T: np.ndarray) -> np.ndarray:
        f, g = geometry.fov_and_grad(T, EEF_FROM_CAM, GOAL, K, W, H, SIGMA)
        np.testing.assert_array_equal(f, value(T))
        return g

    f = value(E)
    assert np.mean(f > 0.05) > 0.5
    assert _check_fd(value, grad, E, 4) > 0.9 * len(E)
    _, g = geometry.fov_and_grad(E, EEF_FROM_CAM, GOAL, K, W, H, SIGMA)
    assert np.all(g[f == 0] == 0)  # out of view: the zero is flat
    assert np.all(np.abs(g[f > 0.05]).sum(axis=1) > 0)


def test_low_dim_margin_gradient_is_the_twist_derivative() -> None:
    E = _eef_poses(600, 5, spread=1.5)
    E[:100, :3, 3] = GOAL + np.random.default_rng(6).normal(0, 0.04, (100, 3))  # inside the fade

    def value(T: np.ndarray) -> np.ndarray:
        return geometry.low_dim_margin(T, GOAL, CONSTRAINTS)

    def grad(T: np.ndarray) -> np.ndarray:
        m, g = geometry.low_dim_margin_and_grad(T, GOAL, CONSTRAINTS)
        np.testing.assert_array_equal(m, value(T))
        return g

    assert _check_fd(value, grad, E, 7) > 0.9 * len(E)
    m, g = geometry.low_dim_margin_and_grad(E, GOAL, CONSTRAINTS)
    assert np.any(np.abs(m) < 1) and np.any(m <= -1)  # some active, some clipped
    assert np.all(g[m <= -1] == 0)  # a clipped margin is flat


def test_each_margin_is_exercised_by_the_gradient_test() -> None:
    """The angle term (with its rotational gradient) decides m_low at some of the sampled poses."""
    E = _eef_poses(600, 5, spread=1.5)
    _, g = geometry.low_dim_margin_and_grad(E, GOAL, CONSTRAINTS)
    assert np.mean(np.abs(g[:, 3:]).sum(axis=1) > 0) > 0.1


@pytest.mark.parametrize(("change", "message"), [
    ({"table_scale": 0.0}, "table_scale"),
    ({"near_goal": -1.0}, "near_goal"),
    ({"d_min": float("nan")}, "d_min"),
])
def test_bad_constraints(change: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        geometry.low_dim_margin(_eef_poses(2, 0), GOAL, {**CONSTRAINTS, **change})
    c = dict(CONSTRAINTS)
    del c["z_min"]
    with pytest.raises(ConfigError, match="z_min"):
        geometry.low_dim_margin(_eef_poses(2, 0), GOAL, c)


def test_shapes_are_checked() -> None:
    with pytest.raises(ValueError, match=r"world_from_cam must have shape \(N, 4, 4\)"):
        geometry.fov(np.eye(4), GOAL, K, W, H, SIGMA)
    with pytest.raises(ValueError, match="K must be"):
        geometry.fov(np.eye(4)[None], GOAL, np.eye(2), W, H, SIGMA)


def test_components_are_the_terms_of_h(tmp_path) -> None:
    """SafeSet.components_batch: rho as an explicit 64-corner interpolation of the stored field, and
    min(fov * rho - tau, kappa * m_low) = h on the support (h_out off it), in both runtime backends."""
    import safeset
    from tests.safeset_factory import Scene, write_scene

    scene = Scene(seed=2, holes=6)
    path = write_scene(tmp_path / "safeset.zarr", scene)
    rng = np.random.default_rng(0)
    lo, hi = np.asarray(scene.lower), np.asarray(scene.lower) + np.asarray(scene.step) * (np.asarray(scene.shape) - 1)
    xi = rng.uniform(lo, hi, (400, 6))
    pos, quat = scene.pose(xi)
    rho_ref, near_ref = scene.rho_direct(xi)
    for backend in ("numpy", "numba"):
        ss = safeset.load(path, backend=backend)
        c = ss.components_batch(pos, quat)
        assert c.on_grid.all()
        np.testing.assert_array_equal(c.on_support, near_ref)
        np.testing.assert_allclose(c.rho, rho_ref, atol=1e-6)
        terms = np.minimum(c.fov * c.rho - ss.tau, ss.kappa * c.m_low)
        np.testing.assert_allclose(c.h[c.on_support], terms[c.on_support], atol=1e-6)
        np.testing.assert_array_equal(c.h[~c.on_support], scene.h_out)
        np.testing.assert_array_equal(c.recog_active, c.fov * c.rho - ss.tau <= ss.kappa * c.m_low)
        assert 0 < c.on_support.sum() < len(xi) and 0 < c.recog_active[c.on_support].sum() < c.on_support.sum()
