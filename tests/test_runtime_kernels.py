"""One implementation of each piece of the runtime's maths, run three ways, against independent references.

Every piece lives once in :mod:`safeset._kernels`. Here each runs on Python floats (the scalar reference),
on numpy columns (the batch path) and compiled by numba (the fast path, skipped without numba), on random
inputs, and all three must agree; the scalar reference is then checked against an independent formula
(the matrix functions of :mod:`safeset.conventions`, an explicit 64-corner loop, a rotation-matrix step).
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from safeset import _kernels as _k
from safeset import conventions as cv
from safeset.camera import CameraModel
from safeset.qp import _STATUS, QPStatus
from safeset.runtime import STATUSES, FilterStatus

N = 400  # random inputs per piece
AGREE = 1e-12  # scalar vs numpy columns vs numba: the same operations, so libm rounding at most
REF_TOL = 1e-9  # against an independent formula (other algebra, rounding only)

try:
    import numba as nb

    from safeset import _numba  # registers the helpers' scalar overloads
except ImportError:
    nb = None

_JIT: dict[Callable[..., Any], Callable[..., Any]] = {}


def _compiled(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn`` compiled by numba from its one source (the entry points of safeset._numba do the same)."""
    if fn not in _JIT:
        _JIT[fn] = nb.njit(cache=False)(fn)
    return _JIT[fn]


def _three_ways(fn: Callable[..., Any], cols: list[np.ndarray], *extra: Any, m_np: np.ndarray | None = None,
                cast: Callable[[Any], Any] = float) -> np.ndarray:
    """fn on Python floats row by row, on numpy columns, and (with numba) compiled row by row; asserts they
    agree and returns the scalar reference [n_out, N]."""
    n = len(cols[0])
    ref = np.array([[cast(v) for v in fn(*(float(c[i]) for c in cols), *extra)] for i in range(n)]).T
    with np.errstate(all="ignore"):
        vec = fn(*cols, *extra)
    vec = np.array([np.broadcast_to(np.asarray(v, dtype=np.float64), (n,)) for v in vec])
    np.testing.assert_allclose(vec, ref, rtol=AGREE, atol=AGREE, err_msg=f"{fn.__name__}: numpy columns")
    if nb is not None:
        jit = _compiled(fn)
        ext = tuple(m_np if isinstance(e, _k.ModelList) else e for e in extra)
        out = np.array([[cast(v) for v in jit(*(float(c[i]) for c in cols), *ext)] for i in range(n)]).T
        np.testing.assert_allclose(out, ref, rtol=AGREE, atol=AGREE, err_msg=f"{fn.__name__}: numba")
    return ref


def _rotvecs(rng: np.random.Generator, n: int = N) -> np.ndarray:
    """Rotation vectors [n, 3] with |phi| over (0, pi), a tenth of them tiny (the series branches)."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t = rng.uniform(0.0, np.pi * (1 - 1e-9), n)
    t[: n // 10] = 10.0 ** rng.uniform(-12, -4, n // 10)
    return d * t[:, None]


def _quats(rng: np.random.Generator, n: int = N) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


LENSES = {  # lens blocks as CameraModel packs them (the models: test_camera)
    "pinhole": _k.PINHOLE_LENS,
    "opencv": CameraModel(K=np.diag([70.0, 70.0, 1.0]), width=84, height=84, model="opencv",
                          D=(-0.25, 0.08, 0.0012, -0.0008, -0.01, 0.05, 0.01, 0.002)).lens_block,
    "fisheye": CameraModel(K=np.diag([70.0, 70.0, 1.0]), width=84, height=84, model="fisheye",
                           D=(0.08, -0.04, 0.01, -0.002)).lens_block,
}


def _model(rng: np.random.Generator, shape: tuple[int, ...] = (4, 3, 3, 3, 4, 3), lens: tuple[float, ...] = _k.PINHOLE_LENS
           ) -> tuple[_k.ModelList, np.ndarray]:
    """A packed model (random reference orientation, a tabletop camera and constraints) as the reference and
    numpy paths take it (ModelList) and as numba takes it (float64 array)."""
    q_ref = _quats(rng, 1)[0]
    m = _k.pack_model(
        lower=(0.3, -0.2, 0.1, -0.8, -0.7, -0.9), step=(0.1, 0.12, 0.1, 0.5, 0.45, 0.6), shape=shape,
        reference_quat_xyzw=q_ref, world_from_ref=cv.quat_to_matrix(q_ref), h_out=-1.0, tau=0.3, kappa=0.5,
        goal=(0.5, 0.0, 0.05), K=[[70.0, 0.0, 42.0], [0.0, 70.0, 42.0], [0.0, 0.0, 1.0]], width=84, height=84,
        sigma=0.35, eef_from_cam=cv.make_pose(cv.so3_exp([0.02, -0.01, 0.0]), [0.0, 0.02, 0.0]),
        constraints={"d_min": 0.05, "d_max": 0.5, "z_min": 0.14, "theta_max_deg": 50.0, "table_scale": 0.05,
                     "near_goal": 0.08},
        recovery_speed=(0.05, 0.25), boundary_tol=1e-9, quat_tol=cv.QUAT_NORM_TOL, lens=lens)
    ml = _k.ModelList(m.tolist())
    ml.offs = m[_k.OFF:_k.OFF + 64].astype(np.int64)
    return ml, m


def test_quat_log_is_so3_log() -> None:
    rng = np.random.default_rng(0)
    phi = _rotvecs(rng)
    q = cv.matrix_to_quat(cv.so3_exp(phi))
    q[::2] *= -1  # the other hemisphere: the same rotation
    ref = _three_ways(_k.quat_log, [q[:, 0], q[:, 1], q[:, 2], q[:, 3]])
    np.testing.assert_allclose(ref.T, phi, atol=REF_TOL)


def test_rel_rotvec_is_log_of_rref_t_r() -> None:
    rng = np.random.default_rng(1)
    ml, m = _model(rng)
    q = _quats(rng)
    ref = _three_ways(_k.rel_rotvec, [q[:, 0], q[:, 1], q[:, 2], q[:, 3]], ml, m_np=m)
    R_ref = cv.quat_to_matrix(np.array(ml[_k.REF:_k.REF + 4]))
    np.testing.assert_allclose(ref.T, cv.so3_log(R_ref.T @ cv.quat_to_matrix(q)), atol=REF_TOL)


def test_quat_of_xi_is_rref_exp() -> None:
    rng = np.random.default_rng(2)
    ml, m = _model(rng)
    phi = _rotvecs(rng)
    ref = _three_ways(_k.quat_of_xi, [phi[:, 0], phi[:, 1], phi[:, 2]], ml, m_np=m)
    R_ref = cv.quat_to_matrix(np.array(ml[_k.REF:_k.REF + 4]))
    np.testing.assert_allclose(cv.quat_to_matrix(ref.T), R_ref @ cv.so3_exp(phi), atol=REF_TOL)
    e = _three_ways(_k.quat_from_rotvec, [phi[:, 0], phi[:, 1], phi[:, 2]])
    np.testing.assert_allclose(cv.quat_to_matrix(e.T), cv.so3_exp(phi), atol=REF_TOL)


def test_twist_map_is_rref_jl_inv_t() -> None:
    rng = np.random.default_rng(3)
    ml, m = _model(rng)
    phi, g = _rotvecs(rng), rng.normal(size=(N, 3))
    cols = [phi[:, 0], phi[:, 1], phi[:, 2], g[:, 0], g[:, 1], g[:, 2]]
    jt = _three_ways(_k.jl_inv_t, cols)
    # the matrix form of conventions (J_l^-1 J_l = I is checked in test_conventions)
    np.testing.assert_allclose(jt.T, np.einsum("nji,nj->ni", cv.left_jacobian_inv(phi), g), rtol=REF_TOL,
                               atol=REF_TOL)
    tw = _three_ways(_k.twist_map, cols, ml, m_np=m)
    R_ref = cv.quat_to_matrix(np.array(ml[_k.REF:_k.REF + 4]))
    np.testing.assert_allclose(tw.T, jt.T @ R_ref.T, rtol=REF_TOL, atol=REF_TOL)


def test_successor_is_the_rotation_matrix_step() -> None:
    rng = np.random.default_rng(4)
    p, q, u = rng.normal(size=(N, 3)), _quats(rng), rng.normal(size=(N, 6))
    ts = 0.05
    cols = [p[:, 0], p[:, 1], p[:, 2], q[:, 0], q[:, 1], q[:, 2], q[:, 3], *u.T]
    ref = _three_ways(_k.successor, cols, ts)
    np.testing.assert_allclose(ref[:3].T, p + u[:, :3] * ts, atol=REF_TOL)
    np.testing.assert_allclose(cv.quat_to_matrix(ref[3:].T), cv.so3_exp(u[:, 3:] * ts) @ cv.quat_to_matrix(q),
                               atol=REF_TOL)


def _eef_poses(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Positions [N, 3] above the goal and orientations [N, 4] near the reference (the goal mostly in view)."""
    p = np.array([0.5, 0.0, 0.3]) + rng.normal(0, 0.08, (N, 3))
    R = cv.so3_exp([np.pi, 0.0, 0.0]) @ cv.so3_exp(rng.normal(0, 0.3, (N, 3)))  # eef +z down, perturbed
    return p, cv.matrix_to_quat(R)


@pytest.mark.parametrize("lens", list(LENSES))
def test_fov_and_low_dim_margin_agree(lens: str) -> None:
    rng = np.random.default_rng(5)
    ml, m = _model(rng, lens=LENSES[lens])
    p, q = _eef_poses(rng)
    R = cv.quat_to_matrix(q)
    C = cv.make_pose(R, p) @ cv.make_pose(cv.so3_exp([0.02, -0.01, 0.0]), [0.0, 0.02, 0.0])
    cols = [*(C[:, i, j] for i in range(3) for j in range(3)), *C[:, :3, 3].T, *p.T]
    for grad in (False, True):
        fov = _three_ways(_k.fov_cols, cols, ml, grad, m_np=m)
        assert 0.2 < np.mean(fov[0] > 0) < 1.0  # in and out of the image
        mlow = _three_ways(_k.mlow_cols, [R[:, 0, 2], R[:, 1, 2], R[:, 2, 2], *p.T], ml, grad, m_np=m)
        assert np.ptp(mlow[0]) > 0.5


@pytest.mark.parametrize("lens", list(LENSES))
def test_lens_agrees(lens: str) -> None:
    """The distortion and its Jacobian (one source for CameraModel and FOV) three ways, from the centre to far
    beyond any image (and r = 0 exactly)."""
    rng = np.random.default_rng(9)
    xy = rng.normal(0, 0.8, (N, 2)) * 10.0 ** rng.uniform(-6, 0.5, (N, 1))
    xy[:3] = 0.0
    block = _k.ModelList(LENSES[lens])  # Python floats; numba gets it as an array
    for grad in (False, True):
        ref = _three_ways(_k.lens_xy, [xy[:, 0], xy[:, 1]], block, 0, grad, m_np=np.array(block))
        if nb is not None:  # also with the block inside a packed model, as fov_cols reads it
            _, m = _model(rng, lens=LENSES[lens])
            out = np.array([_compiled(_k.lens_xy)(float(a), float(b), m, _k.LENS, grad) for a, b in xy]).T
            np.testing.assert_allclose(out, ref, rtol=AGREE, atol=AGREE)
    assert np.all(np.isfinite(ref))
    if lens == "pinhole":
        np.testing.assert_array_equal(ref[:2].T, xy)


def _cell_corner_loop(t: np.ndarray, row: int, xi: np.ndarray, m: np.ndarray, shape: tuple[int, ...]) -> float:
    """Multilinear interpolation as the sum over the 64 corners of weight x value (independent of _level)."""
    g = (xi - m[_k.LO:_k.LO + 6]) * m[_k.INV:_k.INV + 6]
    i = np.clip(np.floor(g), 0, np.array(shape) - 2).astype(int)
    f = np.clip(g - i, 0, 1)
    vals = t[row].reshape(shape)
    return float(sum(np.prod(np.where(b, f, 1 - f)) * vals[tuple(i + np.array(b))]
                     for b in itertools.product((0, 1), repeat=6)))


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_interpolation_and_gradient(dtype: str) -> None:
    rng = np.random.default_rng(6)
    shape = (4, 3, 3, 3, 4, 3)
    ml, m = _model(rng, shape)
    n_nodes = math.prod(shape)
    t = rng.uniform(-1, 1, (3, n_nodes)).astype(dtype)
    lo = np.array(ml[_k.LO:_k.LO + 6])
    hi = np.array(ml[_k.UPPER:_k.UPPER + 6])
    xi = lo + (hi - lo) * rng.uniform(-0.05, 1.05, (N, 6))  # a few off the grid (clamped cells)
    cell = _three_ways(_k.cell, list(xi.T), ml, m_np=m)
    on, base, f = cell[0] > 0.5, cell[1].astype(np.int64), cell[3:]
    assert 0.3 < on.mean() < 1.0
    for grad in (False, True):
        rows = []
        for r in range(N):
            args = (t, _k.RHO, int(base[r]), *(float(x) for x in f[:, r]))
            ref = _k.interp(*args, ml, [0.0] * _k.NWORK, grad)
            rows.append(ref)
            if nb is not None:
                out = _compiled(_k.interp)(*args, m, np.empty(_k.NWORK), grad)
                np.testing.assert_allclose(out, ref, rtol=AGREE, atol=AGREE)
        ref = np.array(rows, dtype=np.float64).T
        with np.errstate(all="ignore"):
            vec = _k.interp(t, _k.RHO, base, *f, ml, [None] * _k.NWORK, grad)
        np.testing.assert_allclose(np.array([np.broadcast_to(v, (N,)) for v in vec]), ref, rtol=AGREE, atol=AGREE)
    inside = np.flatnonzero(on)[:60]
    loop = [_cell_corner_loop(t.astype(np.float64), _k.RHO, xi[r], m, shape) for r in inside]
    np.testing.assert_allclose(ref[0, inside], loop, atol=1e-12)
    # the gradient: central differences of the interpolated value within the cell
    eps = 1e-6
    for r in inside[:20]:
        for k in range(6):
            d = np.zeros(6)
            d[k] = eps
            fd = (_cell_corner_loop(t.astype(np.float64), _k.RHO, xi[r] + d, m, shape)
                  - _cell_corner_loop(t.astype(np.float64), _k.RHO, xi[r] - d, m, shape)) / (2 * eps)
            if all(0.01 < f[j, r] < 0.99 for j in range(6)):
                assert ref[1 + k, r] == pytest.approx(fd, abs=1e-6)


def test_h_and_grad_at_a_pose_agree() -> None:
    """pose_eval (h, gradient, the way back) on floats, numpy columns and in the compiled single-pose kernel."""
    rng = np.random.default_rng(7)
    shape = (4, 3, 3, 3, 4, 3)
    ml, m = _model(rng, shape)
    t = np.stack([rng.uniform(0.5, 1.0, math.prod(shape)), rng.uniform(-0.2, 0.2, math.prod(shape)),
                  (rng.random(math.prod(shape)) < 0.8).astype(float)])
    lo, hi = np.array(ml[_k.LO:_k.LO + 6]), np.array(ml[_k.UPPER:_k.UPPER + 6])
    xi = lo + (hi - lo) * rng.uniform(-0.05, 1.05, (N, 6))
    q = np.stack(_k.quat_of_xi(xi[:, 3], xi[:, 4], xi[:, 5], ml), axis=1)
    ref = np.array([_k.pose_eval(*xi[r, :3], *q[r], *_k.rel_rotvec(*q[r], ml), ml, t, [0.0] * _k.NWORK, True)
                    for r in range(N)], dtype=np.float64).T
    with np.errstate(all="ignore"):
        vec = _k.pose_eval(*xi[:, :3].T, *q.T, *_k.rel_rotvec(*q.T, ml), ml, t, [None] * _k.NWORK, True)
    np.testing.assert_allclose(np.array([np.broadcast_to(np.asarray(v, float), (N,)) for v in vec]), ref,
                               rtol=AGREE, atol=AGREE)
    assert 0.2 < np.mean((ref[0] > 0.5) & (ref[1] > 0.5)) < 1.0  # on and off the grid and the support
    if nb is not None:
        kern = _numba.single_kernels(np.dtype(np.float64))
        out = np.empty(7)
        for r in range(N):
            kern.h_grad_one(xi[r, :3].copy(), q[r].copy(), m, t, out)
            np.testing.assert_allclose(out, ref[2:9, r], rtol=AGREE, atol=AGREE)


def test_box_qp_agrees() -> None:
    """The box QP on Python floats and compiled (its properties against OSQP: test_runtime_qp)."""
    rng = np.random.default_rng(8)
    for _ in range(N):
        un, g, w = rng.normal(size=6), rng.normal(size=6), rng.uniform(0.1, 3, 6)
        lo, hi = -rng.uniform(0, 1, 6), rng.uniform(0, 1, 6)
        lo[rng.random(6) < 0.2], hi[rng.random(6) < 0.2] = -np.inf, np.inf
        b = float(rng.normal() * 2)
        u = [0.0] * 6
        lam, code = _k.qp_box(un.tolist(), g.tolist(), b, w.tolist(), lo.tolist(), hi.tolist(), u, [0.0] * 6,
                              [0.0] * 13, [0.0] * 13)
        if nb is not None:
            uc = np.empty(6)
            lam_c, code_c = _numba.qp_box(un, g, b, w, lo, hi, uc, np.empty(6), np.empty(13), np.empty(13))
            assert code_c == code
            np.testing.assert_allclose(uc, u, rtol=AGREE, atol=AGREE)
            assert lam_c == pytest.approx(lam, rel=AGREE, abs=AGREE)


def test_statuses_are_the_kernel_codes() -> None:
    codes = {"ok": _k.OK, "intervened": _k.INTERVENED, "backoff": _k.BACKOFF, "recovering": _k.RECOVERING,
             "outside": _k.OUTSIDE, "no_gradient": _k.NO_GRADIENT, "infeasible": _k.INFEASIBLE}
    assert {s.value: i for i, s in enumerate(STATUSES)} == codes
    assert FilterStatus.OK == "ok" and str(FilterStatus.BACKOFF) == "backoff" and f"{FilterStatus.OUTSIDE}" == "outside"
    assert json.dumps([FilterStatus.RECOVERING]) == '["recovering"]'
    assert [s.value for s in _STATUS] == ["inactive", "active", "infeasible", "no_gradient"]
    assert QPStatus.ACTIVE == "active"
