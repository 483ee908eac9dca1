"""safeset.camera and the lens in the runtime's FOV: projections against OpenCV, the kernel's distortion
Jacobian against finite differences, the fold-back radius, and a shipped safe set with a fisheye lens whose
FOV is the Gaussian of the goal's OpenCV-projected pixel."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import safeset
from safeset import _kernels as _k
from safeset import geometry
from safeset.camera import CameraModel
from safeset.conventions import invert_pose, look_at, make_pose, pose_from_pos_quat, so3_exp
from safeset.errors import ConfigError
from tests.safeset_factory import Scene, write_scene

cv2 = pytest.importorskip("cv2")

K = np.array([[62.0, 0.0, 43.0], [0.0, 60.0, 41.0], [0.0, 0.0, 1.0]])  # no skew: cv2.projectPoints ignores it
W, H, SIGMA = 84, 80, 0.35
LENSES = {
    "opencv5": ("opencv", (-0.28, 0.09, 0.0012, -0.0009, -0.012)),
    "opencv8": ("opencv", (-0.25, 0.08, 0.0012, -0.0008, -0.01, 0.05, 0.01, 0.002)),  # rational
    "fisheye": ("fisheye", (0.08, -0.04, 0.01, -0.002)),
    "fisheye0": ("fisheye", (0.0, 0.0, 0.0, 0.0)),  # equidistant: still not a pinhole
}
PX_TOL = 1e-9  # pixels, against OpenCV's double-precision projection (the same formulas)
JAC_EPS = 1e-6  # central-difference step in normalized coordinates
JAC_TOL = 1e-7  # |J - finite difference|, entries of order 1
FD_EPS = 1e-6  # twist step (s)
FD_TOL = 1e-5  # |grad . u - fd| / (1 + |fd|)


def _camera(name: str) -> CameraModel:
    model, D = LENSES[name]
    return CameraModel(K=K, width=W, height=H, model=model, D=D)


def _cv_project(cam: CameraModel, p_cam: np.ndarray) -> np.ndarray:
    """OpenCV's projection [N, 2] of camera-frame points [N, 3] (identity pose)."""
    pts = np.ascontiguousarray(p_cam, np.float64).reshape(-1, 1, 3)
    if cam.model == "fisheye":
        uv, _ = cv2.fisheye.projectPoints(pts, np.zeros((3, 1)), np.zeros((3, 1)), cam.K, np.asarray(cam.D))
    else:
        uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, np.asarray(cam.D, np.float64))
    return uv.reshape(-1, 2)


def _points(n: int, seed: int, r_max: float) -> np.ndarray:
    """Camera-frame points [n, 3] in front of the camera with normalized radius up to r_max (some at 0)."""
    rng = np.random.default_rng(seed)
    r = r_max * np.sqrt(rng.random(n))
    a = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(0.05, 2.0, n)
    p = np.stack([r * np.cos(a) * z, r * np.sin(a) * z, z], axis=1)
    p[:5, :2] = 0.0  # the optical axis
    return p


@pytest.mark.parametrize("name", [*LENSES, "pinhole"])
def test_project_matches_opencv(name: str) -> None:
    cam = CameraModel(K=K, width=W, height=H) if name == "pinhole" else _camera(name)
    p = _points(4000, 0, min(1.5, cam.max_radius))
    uv, valid = cam.project(p)
    assert valid.all()
    ref = _cv_project(CameraModel(K=K, width=W, height=H, model="opencv", D=(0, 0, 0, 0)) if name == "pinhole"
                      else cam, p)
    np.testing.assert_allclose(uv, ref, rtol=0, atol=PX_TOL)


def test_behind_and_beyond_the_fold_do_not_project() -> None:
    folding = CameraModel(K=K, width=W, height=H, model="opencv", D=(-0.5, 0.0, 0.0, 0.0))
    # r_d = r (1 - r^2 / 2) grows up to r = sqrt(2/3)
    assert folding.max_radius == pytest.approx(np.sqrt(2 / 3), abs=2e-3)
    p = np.array([[0.5, 0.0, 1.0], [0.9, 0.0, 1.0], [0.1, 0.1, -1.0], [0.0, 0.0, 0.0]])
    uv, valid = folding.project(p)
    assert valid.tolist() == [True, False, False, False] and np.all(np.isnan(uv[1:]))
    # FOV agrees: a goal beyond the fold is not in view even where its folded pixel would land in the image
    T = np.eye(4)[None].repeat(2, 0)
    goal_in, goal_out = np.array([0.5, 0.0, 1.0]), np.array([1.2, 0.0, 1.0])
    assert folding.distort([[1.2, 0.0]])[0, 0] * K[0, 0] + K[0, 2] < W  # folded back inside the image
    assert geometry.fov(T[:1], goal_in, K, W, H, SIGMA, camera=folding)[0][0] > 0
    assert geometry.fov(T[:1], goal_out, K, W, H, SIGMA, camera=folding)[0][0] == 0


def test_is_pinhole_means_no_distortion() -> None:
    assert CameraModel(K=K, width=W, height=H).is_pinhole
    assert CameraModel(K=K, width=W, height=H, model="opencv", D=(0, 0, 0, 0, 0)).is_pinhole
    zero_fisheye = _camera("fisheye0")
    assert not zero_fisheye.is_pinhole  # theta_d = atan(r): the equidistant projection
    assert zero_fisheye.lens_block[0] == _k.LENS_IDS["fisheye"]
    assert CameraModel(K=K, width=W, height=H).lens_block == _k.PINHOLE_LENS


@pytest.mark.parametrize("name", list(LENSES))
def test_distortion_jacobian_is_the_derivative(name: str) -> None:
    """The kernel's Jacobian d(x_d, y_d)/d(x, y) against central differences of its own distortion."""
    cam = _camera(name)
    xy = _points(2000, 1, min(1.5, 0.95 * cam.max_radius))[:, :2]
    xy /= _points(2000, 1, 1.0)[:, 2:]  # back to normalized coordinates
    d, J = cam.distort_and_jacobian(xy)
    np.testing.assert_array_equal(d, cam.distort(xy))
    for k in range(2):
        e = np.zeros(2)
        e[k] = JAC_EPS
        fd = (cam.distort(xy + e) - cam.distort(xy - e)) / (2 * JAC_EPS)
        np.testing.assert_allclose(J[:, :, k], fd, rtol=0, atol=JAC_TOL)
    # at the centre the lens is the identity to first order
    d0, J0 = cam.distort_and_jacobian(np.zeros((1, 2)))
    np.testing.assert_allclose(d0, 0.0, atol=0)
    np.testing.assert_allclose(J0[0], np.eye(2), atol=1e-12)


def test_distort_is_the_kernel(monkeypatch: pytest.MonkeyPatch) -> None:
    """One implementation: CameraModel.distort runs safeset._kernels.lens_xy (the runtime's FOV does too)."""
    calls = []
    real = _k.lens_xy

    def spy(*args):  # type: ignore[no-untyped-def]
        calls.append(args[2])
        return real(*args)

    monkeypatch.setattr(_k, "lens_xy", spy)
    cam = _camera("fisheye")  # max_radius: the kernel's radial profile
    assert len(calls) == 1
    cam.distort(np.array([[0.1, 0.2]]))
    assert len(calls) == 2 and tuple(calls[-1]) == cam.lens_block
    geometry.fov(np.eye(4)[None], [0.1, 0.2, 1.0], K, W, H, SIGMA, camera=cam)
    assert len(calls) == 3 and calls[-1][_k.LENS] == _k.LENS_IDS["fisheye"]  # the packed model


def _cams(n: int, seed: int, goal: np.ndarray) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.empty((n, 4, 4))
    for i in range(n):
        eye = goal + np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(0.05, 0.4)])
        T = look_at(eye, goal + rng.normal(0, 0.05, 3))
        out[i] = make_pose(so3_exp(rng.normal(0, 0.5, 3)) @ T[:3, :3], eye)
    return out


def _fov_of_pixel(uv: np.ndarray) -> np.ndarray:
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    du, dv = (uv[:, 0] - W / 2) / (SIGMA * W), (uv[:, 1] - H / 2) / (SIGMA * H)
    return np.where(inside, np.exp(-0.5 * (du * du + dv * dv)), 0.0)


@pytest.mark.parametrize("name", list(LENSES))
def test_fov_is_the_gaussian_of_the_opencv_pixel(name: str) -> None:
    cam = _camera(name)
    goal = np.array([0.5, 0.02, 0.05])
    C = _cams(1500, 2, goal)
    f, uv, z = geometry.fov(C, goal, K, W, H, SIGMA, camera=cam)
    cw = invert_pose(C)
    p = np.einsum("nij,j->ni", cw[:, :3, :3], goal) + cw[:, :3, 3]
    ok = (p[:, 2] > 1e-6) & (np.hypot(p[:, 0], p[:, 1]) <= cam.max_radius * p[:, 2])
    ref_uv = _cv_project(cam, p[ok])
    np.testing.assert_allclose(uv[ok], ref_uv, rtol=1e-12, atol=PX_TOL)  # far outside the image too
    np.testing.assert_allclose(f[ok], _fov_of_pixel(ref_uv), rtol=0, atol=1e-12)
    assert np.all(f[~ok] == 0)
    assert 0.2 < np.mean(f > 0) < 0.95
    # the lens changes FOV (else this test would not tell a lens from a pinhole)
    assert np.max(np.abs(f - geometry.fov(C, goal, K, W, H, SIGMA)[0])) > 0.05


def test_K_from_opencv_moves_the_principal_point_half_a_pixel() -> None:
    from safeset.camera import K_from_opencv, K_to_opencv

    K_cv = np.array([[300.0, 0.2, 319.5], [0.0, 301.0, 239.5], [0.0, 0.0, 1.0]])
    K_ss = K_from_opencv(K_cv)
    np.testing.assert_array_equal(K_ss, [[300.0, 0.2, 320.0], [0.0, 301.0, 240.0], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(K_to_opencv(K_ss), K_cv)
    assert K_cv[0, 2] == 319.5  # a copy, the input is not changed
    with pytest.raises(ConfigError, match="3x3"):
        K_from_opencv(np.eye(2))


def test_check_compares_the_given_K_and_size_only() -> None:
    cam = _camera("opencv5")
    cam.check()  # nothing given: nothing to compare
    cam.check(cam.K.astype(np.float32), W, H)  # float32 rounding of the same K is the same camera
    cam.check(None, W)
    with pytest.raises(ConfigError, match=r"here: K=.* is not the opencv camera's K"):
        cam.check(cam.K + np.diag([1e-3, 0, 0]), where="here")
    with pytest.raises(ConfigError, match=f"size - x {H + 1} is not the opencv camera's {W} x {H}"):
        cam.check(height=H + 1)
    with pytest.raises(ConfigError, match="is not the"):
        cam.check(np.eye(2))  # not even 3x3


def test_camera_must_be_the_K_and_size_given() -> None:
    cam = _camera("fisheye")
    T = np.eye(4)[None]
    with pytest.raises(ConfigError, match="FOV: K=.* is not the fisheye camera's K="):
        geometry.fov(T, [0, 0, 1], K * 1.01, W, H, SIGMA, camera=cam)
    with pytest.raises(ConfigError, match="84 x 81"):
        geometry.fov_and_grad(T, np.eye(4), [0, 0, 1], K, W, H + 1, SIGMA, camera=cam)
    with pytest.raises(TypeError, match="CameraModel"):
        geometry.fov(T, [0, 0, 1], K, W, H, SIGMA, camera={"model": "fisheye"})  # type: ignore[arg-type]


FISHEYE_SCENE = Scene(seed=7, holes=6, support_radius=0.15, focal=45.0, camera_model="fisheye",
                      D=(0.08, -0.04, 0.01, -0.002))


@pytest.fixture(scope="module")
def fisheye_artifact(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_scene(tmp_path_factory.mktemp("fisheye") / "safeset.zarr", FISHEYE_SCENE)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_shipped_fov_is_the_gaussian_of_the_opencv_pixel(fisheye_artifact: Path, backend: str) -> None:
    """A safe set built with a fisheye lens: the FOV the runtime evaluates at a pose is exp(...) of the goal's
    cv2.fisheye-projected pixel, and h is min(FOV * rho - tau, kappa * m_low) with it."""
    if backend == "numba":
        pytest.importorskip("numba")
    s = FISHEYE_SCENE
    ss = safeset.load(fisheye_artifact, backend=backend)
    assert ss.lens == s.lens and ss.camera["model"] == "fisheye"
    rng = np.random.default_rng(3)
    lo, step, shape = (np.asarray(x, float) for x in (s.lower, s.step, s.shape))
    xi = lo + step * (shape - 1) * rng.random((3000, 6))
    pos, quat = s.pose(xi)
    c = ss.components_batch(pos, quat)
    C = pose_from_pos_quat(pos, quat) @ s.eef_from_cam
    cw = invert_pose(C)
    p = np.einsum("nij,j->ni", cw[:, :3, :3], np.asarray(s.goal)) + cw[:, :3, 3]
    front = (p[:, 2] > 1e-6) & (np.hypot(p[:, 0], p[:, 1]) <= s.lens.max_radius * p[:, 2])
    assert 0.5 < front.mean() < 1.0
    uv = np.full((len(p), 2), np.nan)
    uv[front] = _cv_project(s.lens, p[front])
    with np.errstate(invalid="ignore"):
        inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < s.width) & (uv[:, 1] >= 0) & (uv[:, 1] < s.height)
    du, dv = (uv[:, 0] - s.width / 2) / (s.fov_sigma * s.width), (uv[:, 1] - s.height / 2) / (s.fov_sigma * s.height)
    fov_cv = np.where(inside, np.exp(-0.5 * np.where(inside, du * du + dv * dv, 0.0)), 0.0)
    np.testing.assert_allclose(c.fov, fov_cv, rtol=0, atol=1e-12)
    assert 0.3 < np.mean(fov_cv > 0) < 1.0
    on = c.on_grid & c.on_support
    h = np.where(on, np.minimum(fov_cv * c.rho - s.tau, s.kappa * c.m_low), s.h_out)
    np.testing.assert_allclose(ss.h_batch(pos, quat), h, rtol=0, atol=1e-12)
    assert 0.05 < np.mean(h >= 0) < 0.9


def _step(T: np.ndarray, u: np.ndarray, eps: float) -> np.ndarray:
    out = T.copy()
    out[:, :3, 3] += u[:, :3] * eps
    out[:, :3, :3] = so3_exp(u[:, 3:] * eps) @ T[:, :3, :3]
    return out


@pytest.mark.parametrize("name", list(LENSES))
def test_fov_twist_gradient_through_the_lens(name: str) -> None:
    """The chain rule through the lens Jacobian: grad . u against central differences along random twists."""
    cam = _camera(name)
    goal = np.array([0.5, 0.02, 0.05])
    ec = make_pose(so3_exp([0.05, -0.03, 0.02]), [0.01, -0.02, 0.03])
    E = _cams(800, 4, goal) @ invert_pose(ec)
    f, g = geometry.fov_and_grad(E, ec, goal, K, W, H, SIGMA, camera=cam)
    np.testing.assert_array_equal(f, geometry.fov(E @ ec, goal, K, W, H, SIGMA, camera=cam)[0])
    rng = np.random.default_rng(5)
    u = rng.normal(size=(len(E), 6)) * [0.2, 0.2, 0.2, 1.0, 1.0, 1.0]

    def value(T: np.ndarray) -> np.ndarray:
        return geometry.fov(T @ ec, goal, K, W, H, SIGMA, camera=cam)[0]

    fd = (value(_step(E, u, FD_EPS)) - value(_step(E, u, -FD_EPS))) / (2 * FD_EPS)
    fd2 = (value(_step(E, u, 2 * FD_EPS)) - value(_step(E, u, -2 * FD_EPS))) / (4 * FD_EPS)
    smooth = np.abs(fd - fd2) < 1e-6 * (1 + np.abs(fd))  # no image edge inside the stencil
    pred = np.einsum("ni,ni->n", g, u)
    err = np.abs(pred[smooth] - fd[smooth]) / (1 + np.abs(fd[smooth]))
    assert err.max() < FD_TOL, err.max()
    assert smooth.sum() > 0.9 * len(E) and np.mean(f > 0.05) > 0.3
    assert np.all(g[f == 0] == 0)
