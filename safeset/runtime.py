"""The robot-side safe set: evaluate h and its gradient at a pose and filter a policy's action.

Convention:
    A pose is a position ``pos`` [3] in the world (robot base) frame, metres, and an orientation
    ``quat_xyzw`` [4], a unit quaternion in (x, y, z, w) order. Grid coordinates are
    xi = (p, phi) with phi = Log(R_ref^T R) (see :mod:`safeset.schema`).

    Gradients are returned in *twist coordinates*: for a world-frame twist u = (v, omega) (linear
    velocity, then angular velocity in the world frame), dh/dt = grad^T u. With
    phi_dot = J_l(phi)^-1 R_ref^T omega (J_l the SO(3) left Jacobian) this is
    ``grad = [dh/dp, R_ref J_l(phi)^-T dh/dphi]`` (DESIGN.md correction 6).

Interpolation: h and dh/dxi are stored side by side as one [..., 7] array and interpolated
multilinearly (64 cell corners, one weight vector), so h and its gradient come from one gather. The
gradient is the interpolated stored gradient, not the derivative of the interpolated h: it is
continuous across cells, and agrees with finite differences of h up to the grid resolution.

Memory: the runtime keeps, for every grid *position* node whose orientation block holds any node
that is not the outside value, that whole block (all phi nodes, 7 values each), plus one shared
outside block and a table of block offsets over the position nodes. With the writer's default
chunking (chunks span the phi extent) this is at most the stored chunks' decoded size.

Outside the grid: h is the artifact's ``h_out`` and the gradient (in xi) is the unit vector toward
the nearest grid point (metres and radians weighted alike), mapped to twist coordinates as above,
so the filter drives the pose back into the grid.

Backends: "numpy" is the reference (single poses on Python floats plus one numpy gather; batches
vectorized). "numba" (``pip install 'safeset[fast]'``) runs the same arithmetic in compiled kernels
(:mod:`safeset._numba`), checked against numpy by the tests. ``load(backend="auto")`` picks numba when
it is installed; its kernels are compiled once and cached by numba (the first load after an install
compiles for about 20 s on 2 cores, later loads read the cache in under a second). ``load`` compiles the
single-pose kernels, so the first control step is not the one that pays; the parallel batch kernels
compile on their first call, or in :meth:`SafeSet.warm_up`.
"""

from __future__ import annotations

import copy
import math
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safeset import qp as _qp
from safeset.conventions import QUAT_NORM_TOL, normalize_quat, quat_to_matrix
from safeset.schema import GridAxes, open_artifact

Status = Literal["ok", "intervened", "infeasible", "no_gradient", "outside"]
ActionModel = Literal["twist", "delta_pose"]
Backend = Literal["auto", "numpy", "numba"]
BACKEND_ENV = "SAFESET_BACKEND"  # overrides backend="auto": "numpy" or "numba"

# Grid coordinates within this many cells of the boundary still count as inside (rounding).
_BOUNDARY_TOL = 1e-9
# Batched queries are processed in blocks of this many poses to bound temporaries.
_BATCH_BLOCK = 8192
# numba's default (workqueue) threading layer must not run two parallel kernels at once.
_PARALLEL_LOCK = threading.Lock()
# Corner order: bit 5 (most significant) is axis 0 ... bit 0 is axis 5, matching the contraction.
_BITS3 = [(a, b, c) for a in (0, 1) for b in (0, 1) for c in (0, 1)]
_F64 = np.dtype(np.float64)
# FilterResult.status by the numba filter's status code (the low 3 bits; bit 3 means u != u_nominal)
_STATUS: tuple[Status, ...] = ("ok", "intervened", "infeasible", "no_gradient", "outside")


@dataclass(slots=True)
class FilterResult:
    """Result of :meth:`SafeSet.filter`.

    Attributes:
        u: [6] the filtered action, in the action model's units.
        h: h at the pose (``h_out`` outside the grid).
        intervened: True if ``u`` differs from the nominal action in any way (constraint or bounds).
        status: "ok" (constraint inactive), "intervened" (on the constraint), "infeasible" (no bounded
            action satisfies it: ``u`` is the bounded action that increases h fastest), "no_gradient"
            (h < 0 with a zero gradient: ``u`` is the zero action, clipped to the bounds), "outside" (the
            pose is outside the grid; ``u`` is filtered with the inward gradient).
        grad: [6] the constraint row used, in twist coordinates (per unit action for "delta_pose": the
            same row; the right-hand side is scaled by dt).
        multiplier: the QP multiplier (0 when inactive, inf when infeasible).
    """

    u: NDArray[np.float64]
    h: float
    intervened: bool
    status: Status
    grad: NDArray[np.float64] = field(repr=False)
    multiplier: float = 0.0


# ----------------------------------------------------------------------------------------------------------
# Input checks (Python floats: cheaper than numpy for a handful of values)


def _floats(x: Any, n: int, name: str) -> list[float]:
    """``x`` as n finite Python floats, or ValueError naming ``name``."""
    try:
        v = x.tolist() if isinstance(x, np.ndarray) else [float(e) for e in x]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be {n} numbers, got {x!r}") from exc
    if len(v) != n or (v and not isinstance(v[0], (int, float))):
        raise ValueError(f"{name} must have shape ({n},), got {np.shape(x)}")
    if not math.isfinite(sum(v)):
        if any(not math.isfinite(e) for e in v):
            raise ValueError(f"{name} contains NaN or inf: {v}")
        raise ValueError(f"{name} is too large: {v}")
    return v


def _quat(x: Any) -> list[float]:
    q = _floats(x, 4, "quat_xyzw")
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if abs(norm - 1.0) > QUAT_NORM_TOL:
        try:
            normalize_quat(q)
        except ValueError as exc:
            raise ValueError(f"quat_xyzw: {exc}") from None
    return [q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm]


_NEG_INF6 = [-math.inf] * 6
_POS_INF6 = [math.inf] * 6


def _zero_action(lo: list[float] | None, hi: list[float] | None) -> list[float]:
    """The fail-closed action (stop), clipped to the bounds."""
    lo, hi = lo or _NEG_INF6, hi or _POS_INF6
    return [min(max(0.0, a), b) for a, b in zip(lo, hi, strict=True)]


def _rate_or_none(default: float, alpha: Any, action: Any, dt: Any) -> float | None:
    """alpha (twist) or alpha * dt (delta pose) when all are valid, else None (the reference path raises)."""
    if alpha is None:
        rate = default
    else:
        try:
            rate = float(alpha)
        except (TypeError, ValueError):
            return None
        if not (math.isfinite(rate) and rate >= 0.0):
            return None
    if action == "twist":
        return rate
    if action != "delta_pose" or dt is None:
        return None
    try:
        d = float(dt)
    except (TypeError, ValueError):
        return None
    return rate * d if math.isfinite(d) and d > 0.0 else None


def _box_row(x: Any, default: float) -> Any:
    """A weights/bounds argument as numpy may assign it to a [6] row; ValueError where only the reference
    check (qp.check_bounds) can judge it (the numba filter then takes the reference path)."""
    if x is None:
        return default
    if isinstance(x, (int, float)):
        return x
    if type(x) is np.ndarray:
        if x.dtype is _F64 and x.shape == (6,):
            return x
    elif type(x) in (list, tuple) and len(x) == 6:
        return x
    raise ValueError


def _finite_array(x: ArrayLike, shape_tail: tuple[int, ...], name: str) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail:
        raise ValueError(f"{name} must have shape (N, {', '.join(map(str, shape_tail))}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        row = int(np.argwhere(~np.all(np.isfinite(a), axis=tuple(range(1, a.ndim))))[0, 0])
        raise ValueError(f"{name} contains NaN or inf (row {row}: {a[row].tolist()})")
    return a


def _quats(x: ArrayLike) -> NDArray[np.float64]:
    q = _finite_array(x, (4,), "quat_xyzw")
    try:
        return normalize_quat(q)
    except ValueError as exc:
        raise ValueError(f"quat_xyzw: {exc}") from None


# ----------------------------------------------------------------------------------------------------------
# Rotation helpers on Python floats / column arrays. The reference versions are in safeset.conventions
# (so3_log, left_jacobian_inv); tests check these against them.


def _jl_inv_t_coeff(t2: Any) -> Any:
    """d(theta) in J_l^-1 = I - K/2 + d K^2, as 1/t^2 - 1/(2 t tan(t/2)): finite up to t = pi."""
    if isinstance(t2, float):
        if t2 < 1e-8:
            return 1.0 / 12.0 + t2 / 720.0
        t = math.sqrt(t2)
        return 1.0 / t2 - 1.0 / (2.0 * t * math.tan(0.5 * t))
    small = t2 < 1e-8
    t2s = np.where(small, 1.0, t2)
    t = np.sqrt(t2s)
    return np.where(small, 1.0 / 12.0 + t2 / 720.0, 1.0 / t2s - 1.0 / (2.0 * t * np.tan(0.5 * t)))


def _rel_rotvec_many(ref: tuple[float, float, float, float], q: NDArray[np.float64]) -> NDArray[np.float64]:
    """phi = Log(R_ref^T R) [N, 3] from unit quaternions q [N, 4] (xyzw), via conj(q_ref) * q."""
    rx, ry, rz, rw = ref
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    qw = rw * w + rx * x + ry * y + rz * z
    qx = rw * x - w * rx - ry * z + rz * y
    qy = rw * y - w * ry - rz * x + rx * z
    qz = rw * z - w * rz - rx * y + ry * x
    sign = np.where(qw < 0, -1.0, 1.0)
    qw = qw * sign
    s = np.sqrt(qx * qx + qy * qy + qz * qz)
    tiny = s < 1e-12
    scale = np.where(tiny, 2.0 / np.maximum(qw, 1e-12), 2.0 * np.arctan2(s, qw) / np.where(tiny, 1.0, s)) * sign
    return np.stack([qx * scale, qy * scale, qz * scale], axis=1)


class SafeSet:
    """A loaded safe set: h(pose), its gradient in twist coordinates, and the CBF action filter.

    Build one with :func:`load`. All methods are read-only, so one instance can serve several threads.
    """

    def __init__(
        self,
        *,
        axes: GridAxes,
        reference_quat_xyzw: ArrayLike,  # [4]
        tau: float,
        kappa: float,
        h_out: float,
        alpha: float,
        block_offsets: NDArray[np.int64],  # [n0 * n1 * n2] row of each position node's block in `values`
        values: NDArray[np.floating],  # [n_rows, 7] (h, dh/dxi) rows; rows [0, n_phi) are the outside block
        attrs: dict[str, Any] | None = None,
        path: Path | None = None,
        layout: str | None = None,
        backend: Backend = "auto",
    ) -> None:
        self.axes = axes
        q = np.asarray(reference_quat_xyzw, dtype=np.float64)
        self.reference_quat_xyzw = q / np.linalg.norm(q)
        self.world_from_ref = quat_to_matrix(self.reference_quat_xyzw)  # R_ref [3, 3]
        self.tau, self.kappa, self.h_out, self.alpha = float(tau), float(kappa), float(h_out), float(alpha)
        self.attrs = dict(attrs or {})
        self.path, self.layout = path, layout
        self.load_seconds = 0.0  # wall time of load(), set by it
        self._values = np.ascontiguousarray(values)
        self._h_values = np.ascontiguousarray(self._values[:, 0])  # h alone: 7x less memory traffic for h queries
        self._block_offsets = np.ascontiguousarray(block_offsets, dtype=np.int64)
        n = axes.shape
        self._n_phi = n[3] * n[4] * n[5]
        # Scalars for the single-pose path, as Python numbers.
        self._lo = list(axes.lower)
        self._inv = [1.0 / s for s in axes.step]
        self._nmax = [k - 2 for k in n]  # largest cell index
        self._gmax = [k - 1 + _BOUNDARY_TOL for k in n]
        self._upper = list(axes.upper)
        self._ref = tuple(float(c) for c in self.reference_quat_xyzw)
        self._R = [float(c) for c in self.world_from_ref.ravel()]
        self._p_strides = (n[1] * n[2], n[2], 1)
        self._phi_strides = (n[4] * n[5], n[5], 1)
        self._p_off = [a * self._p_strides[0] + b * self._p_strides[1] + c for a, b, c in _BITS3]
        self._phi_off = np.array([a * self._phi_strides[0] + b * self._phi_strides[1] + c for a, b, c in _BITS3],
                                 dtype=np.int64)
        self._p_off_np = np.array(self._p_off, dtype=np.int64)
        self._block_list = self._block_offsets.tolist()
        self._lo_np = np.array(self._lo)
        self._inv_np = np.array(self._inv)
        self._nmax_np = np.array(self._nmax, dtype=np.float64)
        self._gmax_np = np.array(self._gmax)
        self._upper_np = np.array(self._upper)
        self._nb: Any = None
        self._nb1: Any = None  # single-pose kernels for this value dtype
        self.backend = "numpy"
        self._set_backend(backend)

    def _set_backend(self, backend: Backend) -> None:
        if backend == "auto":
            backend = os.environ.get(BACKEND_ENV, "auto")  # type: ignore[assignment]
            if backend not in ("auto", "numpy", "numba"):
                raise ValueError(f"{BACKEND_ENV} must be 'numpy' or 'numba', got {backend!r}")
        if backend not in ("auto", "numpy", "numba"):
            raise ValueError(f"backend must be 'auto', 'numpy' or 'numba', got {backend!r}")
        self._nb, self.backend = None, "numpy"
        if backend == "numpy":
            return
        try:
            from safeset import _numba
        except ImportError:
            if backend == "numba":
                raise ImportError("backend='numba' needs numba: pip install 'safeset[fast]'") from None
            return
        if self._values.dtype not in (np.float32, np.float64):
            if backend == "numba":
                raise ValueError(f"backend='numba' needs float32 or float64 values, got {self._values.dtype}")
            return
        self._nb_model = _numba.pack_model(self._lo, self._inv, self._gmax, self._upper, self._ref, self.h_out,
                                           self._R, _BOUNDARY_TOL, QUAT_NORM_TOL, self._nmax, self._p_strides,
                                           self._phi_strides, self._block_offsets)
        self._nb, self.backend = _numba, "numba"
        self._nb1 = _numba.single_kernels(self._values.dtype)
        # The single-pose kernels (the control loop's) are compiled, or loaded from numba's cache, here by
        # their explicit signatures; the parallel batch kernels on their first call (or by warm_up()).

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) the batch kernels now rather than on the first batch call."""
        if self._nb is not None:
            self.h_and_grad_batch(np.zeros((1, 3)), np.array([[0.0, 0.0, 0.0, 1.0]]))
            self.h_batch(np.zeros((1, 3)), np.array([[0.0, 0.0, 0.0, 1.0]]))
            self.h_xi_batch(np.zeros((1, 6)))

    def with_backend(self, backend: Backend) -> SafeSet:
        """A view of this safe set (sharing its arrays) that evaluates with ``backend``."""
        other = copy.copy(self)
        other._set_backend(backend)
        return other

    # ------------------------------------------------------------------------------------------------------
    # Properties

    @property
    def n_blocks(self) -> int:
        """Number of orientation blocks held in memory (the outside block included)."""
        return self._values.shape[0] // self._n_phi

    @property
    def nbytes(self) -> int:
        """Bytes of grid data held in memory."""
        return int(self._values.nbytes + self._block_offsets.nbytes)

    def __repr__(self) -> str:
        return (f"SafeSet(path={str(self.path)!r}, shape={self.axes.shape}, blocks={self.n_blocks - 1}/"
                f"{len(self._block_offsets)}, tau={self.tau:.4g}, h_out={self.h_out:.4g}, alpha={self.alpha:.4g})")

    # ------------------------------------------------------------------------------------------------------
    # Single pose

    def _xi_one(self, p: list[float], q: list[float]) -> list[float]:
        rx, ry, rz, rw = self._ref
        x, y, z, w = q
        qw = rw * w + rx * x + ry * y + rz * z
        qx = rw * x - w * rx - ry * z + rz * y
        qy = rw * y - w * ry - rz * x + rx * z
        qz = rw * z - w * rz - rx * y + ry * x
        if qw < 0.0:
            qw, qx, qy, qz = -qw, -qx, -qy, -qz
        s = math.sqrt(qx * qx + qy * qy + qz * qz)
        scale = 2.0 / max(qw, 1e-12) if s < 1e-12 else 2.0 * math.atan2(s, qw) / s
        return [p[0], p[1], p[2], qx * scale, qy * scale, qz * scale]

    def _eval_xi_one(self, xi: list[float], with_grad: bool) -> tuple[list[float], bool]:
        """(h, dh/dxi...) as 1 or 7 floats at grid coordinates xi, and whether xi is outside the grid."""
        lo, inv, nmax, gmax = self._lo, self._inv, self._nmax, self._gmax
        idx = [0] * 6
        frac = [0.0] * 6
        for k in range(6):
            g = (xi[k] - lo[k]) * inv[k]
            if not (-_BOUNDARY_TOL <= g <= gmax[k]):
                return self._outside_one(xi, with_grad), True
            i = int(g) if g > 0.0 else 0
            if i > nmax[k]:
                i = nmax[k]
            f = g - i
            idx[k] = i
            frac[k] = 0.0 if f < 0.0 else 1.0 if f > 1.0 else f
        ps, fs = self._p_strides, self._phi_strides
        pb = idx[0] * ps[0] + idx[1] * ps[1] + idx[2]
        fb = idx[3] * fs[0] + idx[4] * fs[1] + idx[5]
        blocks = self._block_list
        bases = np.array([blocks[pb + o] + fb for o in self._p_off])
        rows = bases[:, None] + self._phi_off  # [8 p corners, 8 phi corners]
        f0, f1, f2, f3, f4, f5 = frac
        g0, g1, g2, g3, g4, g5 = 1.0 - f0, 1.0 - f1, 1.0 - f2, 1.0 - f3, 1.0 - f4, 1.0 - f5
        a, b, c, d = g0 * g1, g0 * f1, f0 * g1, f0 * f1
        w_p = np.array([a * g2, a * f2, b * g2, b * f2, c * g2, c * f2, d * g2, d * f2])
        a, b, c, d = g3 * g4, g3 * f4, f3 * g4, f3 * f4
        w_phi = np.array([a * g5, a * f5, b * g5, b * f5, c * g5, c * f5, d * g5, d * f5])
        if with_grad:
            vals = self._values.take(rows, axis=0)  # [8, 8, 7]
            return (w_p @ (w_phi @ vals)).tolist(), False
        vals = self._h_values.take(rows)  # [8, 8]
        return [float(w_p @ (vals @ w_phi))], False

    def _outside_one(self, xi: list[float], with_grad: bool) -> list[float]:
        if not with_grad:
            return [self.h_out]
        d = [min(max(x, lo), hi) - x for x, lo, hi in zip(xi, self._lo, self._upper, strict=True)]
        norm = math.sqrt(sum(e * e for e in d))
        return [self.h_out] + [e / norm for e in d]

    def _twist_row(self, xi: list[float], g: list[float]) -> list[float]:
        """[dh/dp, R_ref J_l(phi)^-T dh/dphi] from grid coordinates xi [6] and dh/dxi g [6]."""
        px, py, pz = xi[3], xi[4], xi[5]
        gx, gy, gz = g[3], g[4], g[5]
        d = _jl_inv_t_coeff(px * px + py * py + pz * pz)
        c1x, c1y, c1z = py * gz - pz * gy, pz * gx - px * gz, px * gy - py * gx  # phi x g
        c2x, c2y, c2z = py * c1z - pz * c1y, pz * c1x - px * c1z, px * c1y - py * c1x  # phi x (phi x g)
        ax, ay, az = gx + 0.5 * c1x + d * c2x, gy + 0.5 * c1y + d * c2y, gz + 0.5 * c1z + d * c2z
        R = self._R
        return [g[0], g[1], g[2], R[0] * ax + R[1] * ay + R[2] * az, R[3] * ax + R[4] * ay + R[5] * az,
                R[6] * ax + R[7] * ay + R[8] * az]

    def _h_grad_nb(self, pos: Any, quat_xyzw: Any) -> NDArray[np.float64]:
        """[7] = (h, twist gradient) at a pose with the numba kernel; bad input raises as the reference does."""
        out = np.empty(7)
        try:
            if (pos.dtype is _F64 and quat_xyzw.dtype is _F64 and pos.flags.writeable and quat_xyzw.flags.writeable
                    and self._nb1.h_grad_one(pos, quat_xyzw, self._nb_model, self._values, out) >= 0):
                return out
        except (AttributeError, TypeError):  # not float64 arrays: checked and converted below
            pass
        p, q = np.array(_floats(pos, 3, "pos")), np.array(_quat(quat_xyzw))
        self._nb1.h_grad_one(p, q, self._nb_model, self._values, out)
        return out

    def _h_grad_one(self, pos: Any, quat_xyzw: Any) -> tuple[float, list[float], bool]:
        p, q = _floats(pos, 3, "pos"), _quat(quat_xyzw)
        xi = self._xi_one(p, q)
        v, outside = self._eval_xi_one(xi, True)
        return v[0], self._twist_row(xi, v[1:]), outside

    def xi(self, pos: ArrayLike, quat_xyzw: ArrayLike) -> NDArray[np.float64]:
        """Grid coordinates xi = (p, phi) [6] of a pose (pos [3], quat_xyzw [4])."""
        return np.array(self._xi_one(_floats(pos, 3, "pos"), _quat(quat_xyzw)))

    def h(self, pos: ArrayLike, quat_xyzw: ArrayLike) -> float:
        """h at a pose (pos [3] in m, quat_xyzw [4]); ``h_out`` outside the grid.

        Raises:
            ValueError: if an input is NaN or inf, has the wrong shape, or the quaternion is far from unit.
        """
        nb_ = self._nb
        if nb_ is not None:
            try:
                if (pos.dtype is _F64 and quat_xyzw.dtype is _F64  # type: ignore[union-attr]
                        and pos.flags.writeable and quat_xyzw.flags.writeable):  # type: ignore[union-attr]
                    v = self._nb1.h_one(pos, quat_xyzw, self._nb_model, self._h_values)
                    if v == v:  # NaN: the kernel's checks failed; the reference checks below raise
                        return v  # type: ignore[no-any-return]
            except (AttributeError, TypeError):  # not float64 arrays: checked and converted below
                pass
        p, q = _floats(pos, 3, "pos"), _quat(quat_xyzw)
        if nb_ is not None:
            return self._nb1.h_one(np.array(p), np.array(q), self._nb_model, self._h_values)  # type: ignore[no-any-return]
        return self._eval_xi_one(self._xi_one(p, q), False)[0][0]

    def grad(self, pos: ArrayLike, quat_xyzw: ArrayLike) -> NDArray[np.float64]:
        """Gradient of h [6] at a pose in twist coordinates: (d/dv, d/domega), omega in the world frame."""
        if self._nb is not None:
            return self._h_grad_nb(pos, quat_xyzw)[1:]
        return np.array(self._h_grad_one(pos, quat_xyzw)[1])

    def h_and_grad(self, pos: ArrayLike, quat_xyzw: ArrayLike) -> tuple[float, NDArray[np.float64]]:
        """(h, grad [6]) at a pose, from one interpolation."""
        if self._nb is not None:
            out = self._h_grad_nb(pos, quat_xyzw)
            return out.item(0), out[1:]
        h, g, _ = self._h_grad_one(pos, quat_xyzw)
        return h, np.array(g)

    def contains(self, pos: ArrayLike, quat_xyzw: ArrayLike) -> bool:
        """True if h(pose) >= 0."""
        return self.h(pos, quat_xyzw) >= 0.0

    # ------------------------------------------------------------------------------------------------------
    # Filter

    def filter(
        self,
        pos: ArrayLike,  # [3]
        quat_xyzw: ArrayLike,  # [4]
        u_nominal: ArrayLike,  # [6]
        *,
        alpha: float | None = None,
        u_min: ArrayLike | float | None = None,  # [6] or scalar
        u_max: ArrayLike | float | None = None,  # [6] or scalar
        weights: ArrayLike | None = None,  # [6]
        action: ActionModel = "twist",
        dt: float | None = None,
    ) -> FilterResult:
        """The action closest to ``u_nominal`` that keeps h from decreasing faster than ``-alpha h``.

        Solves exactly ``min ||u - u_nominal||^2_W  s.t.  grad^T u >= -alpha h`` (and
        ``u_min <= u <= u_max`` when given) with W = diag(weights); see :mod:`safeset.qp`.

        Action models:
            - "twist": u = (v, omega) [6], world-frame linear (m/s) and angular (rad/s) velocity.
            - "delta_pose": u = (dp, drotvec) [6] per control period ``dt`` (s): the position step in
              the world frame and the world-frame rotation vector with R_next = Exp(drotvec) R. The
              constraint applies to the twist u / dt, i.e. ``grad^T u >= -alpha h dt``; bounds and
              weights are in the units of u.

        Fails closed: NaN/inf or malformed input raises ValueError; outside the grid the pose is
        filtered with h = h_out and the inward gradient (status "outside"); an infeasible problem
        returns the bounded action that increases h fastest (status "infeasible"); h < 0 with a zero
        gradient returns the zero action clipped to the bounds (status "no_gradient").

        Args:
            pos: [3] end-effector position in the world frame (m).
            quat_xyzw: [4] end-effector orientation, unit quaternion (x, y, z, w).
            u_nominal: [6] the policy's action.
            alpha: CBF rate (1/s), >= 0; default the artifact's suggested alpha.
            u_min: lower action bounds, [6] or a scalar (-inf allowed).
            u_max: upper action bounds, [6] or a scalar (+inf allowed).
            weights: [6] positive diagonal of W (default ones).
            action: "twist" (default) or "delta_pose".
            dt: control period (s), required for "delta_pose".

        Returns:
            :class:`FilterResult`.
        """
        if self._nb is not None:
            rate_nb = _rate_or_none(self.alpha, alpha, action, dt)
            if rate_nb is not None:
                res = self._filter_nb(pos, quat_xyzw, u_nominal, rate_nb, weights, u_min, u_max)
                if res is not None:
                    return res
        # The reference path: check everything in order (raising on the first bad value), then solve.
        un = _floats(u_nominal, 6, "u_nominal")
        if alpha is None:
            rate = self.alpha
        else:
            rate = float(alpha)
            if not (math.isfinite(rate) and rate >= 0.0):
                raise ValueError(f"alpha must be finite and >= 0, got {alpha!r}")
        if action == "delta_pose":
            if dt is None or not (math.isfinite(float(dt)) and float(dt) > 0.0):
                raise ValueError(f"dt must be a finite period > 0 for action='delta_pose', got {dt!r}")
            rate *= float(dt)  # grad^T (u / dt) >= -alpha h  <=>  grad^T u >= -alpha dt h
        elif action != "twist":
            raise ValueError(f"action must be 'twist' or 'delta_pose', got {action!r}")
        w = lo = hi = None
        if weights is not None or u_min is not None or u_max is not None:
            w, lo, hi = _qp.check_bounds(6, weights, u_min, u_max)
        if self._nb is not None:  # all checked: the compiled filter on clean arrays
            p, q = np.array(_floats(pos, 3, "pos")), np.array(_quat(quat_xyzw))
            res = self._filter_nb(p, q, np.array(un), rate, w, lo, hi)
            if res is not None:
                return res
        h, g, outside = self._h_grad_one(pos, quat_xyzw)
        res_qp = _qp.solve_cbf_qp_lists(un, g, -rate * h, w, lo, hi)
        u = res_qp.u
        status: Status
        if res_qp.status == "no_gradient":
            u = _zero_action(lo, hi)
            status = "no_gradient"
        elif res_qp.status == "infeasible":
            status = "infeasible"
        elif outside:
            status = "outside"
        elif res_qp.status == "active":
            status = "intervened"
        else:
            status = "ok"
        return FilterResult(np.array(u), h, u != un, status, np.array(g), res_qp.multiplier)

    def _filter_nb(self, pos: Any, quat_xyzw: Any, u_nominal: Any, rate: float, weights: Any, u_min: Any,
                   u_max: Any) -> FilterResult | None:
        """:meth:`filter` in one compiled call (the same logic as qp.solve_cbf_qp_lists).

        Takes float64 arrays as they are (the kernel checks them); returns None for any other input or
        any value the kernel rejects, and the caller runs the reference checks, which raise.
        """
        out = np.empty(14)
        try:
            if not (pos.dtype is _F64 and quat_xyzw.dtype is _F64 and u_nominal.dtype is _F64):
                return None
            # The kernels are compiled for writeable arrays; a read-only one (np.frombuffer of a message)
            # would fail numba's dispatch slowly, so it takes the reference path's copy instead.
            if not (pos.flags.writeable and quat_xyzw.flags.writeable and u_nominal.flags.writeable):
                return None
            if weights is None and u_min is None and u_max is None:
                code = self._nb1.filter_one(pos, quat_xyzw, u_nominal, rate, self._nb_model, self._values, out)
            else:
                box = np.empty((3, 6))
                box[0] = _box_row(weights, 1.0)
                box[1] = _box_row(u_min, -math.inf)
                box[2] = _box_row(u_max, math.inf)
                code = self._nb1.filter_box(pos, quat_xyzw, u_nominal, box, rate, self._nb_model, self._values, out)
        except (AttributeError, TypeError, ValueError):  # not float64 arrays or unusable bounds
            return None
        if code < 0:
            return None
        return FilterResult(out[7:13], out.item(0), code >= 8, _STATUS[code & 7], out[1:7], out.item(13))

    # ------------------------------------------------------------------------------------------------------
    # Batches

    @staticmethod
    def _poses(pos: ArrayLike, quat_xyzw: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        p = _finite_array(pos, (3,), "pos")
        q = _quats(quat_xyzw)
        if p.shape[0] != q.shape[0]:
            raise ValueError(f"pos has {p.shape[0]} rows but quat_xyzw has {q.shape[0]}")
        return p, q

    def _poses_nb(self, pos: ArrayLike, quat_xyzw: ArrayLike, kernel: Any, table: NDArray[Any],
                  width: int) -> NDArray[np.float64]:
        """A numba pose kernel's output ([N] or [N, width]) at pos [N, 3], quat [N, 4], rows checked as it goes.

        A row the kernel flags (non-finite, or a quaternion norm off 1) is judged by the reference
        check :meth:`_poses`, which raises naming the argument and row.
        """
        p = np.ascontiguousarray(pos, dtype=np.float64)
        q = np.ascontiguousarray(quat_xyzw, dtype=np.float64)
        if p.ndim != 2 or q.ndim != 2 or p.shape[1] != 3 or q.shape[1] != 4 or p.shape[0] != q.shape[0]:
            self._poses(pos, quat_xyzw)  # raises the shape error
        out = np.empty(p.shape[0] if width == 1 else (p.shape[0], width))
        with _PARALLEL_LOCK:
            bad = kernel(p, q, QUAT_NORM_TOL, self._nb_model, table, out)
        if bad >= 0:
            self._poses(p, q)  # raises, naming the argument and row
            with _PARALLEL_LOCK:  # the reference accepts the norms (rounding at the tolerance): no check
                kernel(p, q, math.inf, self._nb_model, table, out)
        return out

    def xi_batch(self, pos: ArrayLike, quat_xyzw: ArrayLike) -> NDArray[np.float64]:
        """Grid coordinates [N, 6] of poses (pos [N, 3], quat_xyzw [N, 4])."""
        p, q = self._poses(pos, quat_xyzw)
        return np.concatenate([p, _rel_rotvec_many(self._ref, q)], axis=1)

    def _eval_xi_many(self, xi: NDArray[np.float64], with_grad: bool) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """Values [M, 7] (or [M, 1]) at grid coordinates xi [M, 6], and the outside mask [M]."""
        m = xi.shape[0]
        g = (xi - self._lo_np) * self._inv_np
        outside = ~np.all((g >= -_BOUNDARY_TOL) & (g <= self._gmax_np), axis=1)
        i = np.clip(np.floor(g), 0.0, self._nmax_np)
        f = np.clip(g - i, 0.0, 1.0)
        i = i.astype(np.int64)
        ps, fs = self._p_strides, self._phi_strides
        pb = i[:, 0] * ps[0] + i[:, 1] * ps[1] + i[:, 2]
        fb = i[:, 3] * fs[0] + i[:, 4] * fs[1] + i[:, 5]
        base = self._block_offsets[pb[:, None] + self._p_off_np] + fb[:, None]  # [M, 8]
        rows = (base[:, :, None] + self._phi_off).reshape(m, 64)
        v = (self._values[rows] if with_grad else self._h_values[rows]).astype(np.float64)  # [M, 64(, 7)]
        for k in range(6):  # contract one axis at a time: corner bit 5 - k is axis k
            half = v.shape[1] // 2
            v0 = v[:, :half]
            fk = f[:, k, None, None] if with_grad else f[:, k, None]
            v = v0 + (v[:, half:] - v0) * fk
        out = v[:, 0] if with_grad else v
        if np.any(outside):
            out[outside, 0] = self.h_out
            if with_grad:
                xo = xi[outside]
                d = np.clip(xo, self._lo_np, self._upper_np) - xo
                out[outside, 1:] = d / np.linalg.norm(d, axis=1, keepdims=True)
        return out, outside

    def _twist_rows(self, xi: NDArray[np.float64], g: NDArray[np.float64]) -> NDArray[np.float64]:
        phi, gphi = xi[:, 3:], g[:, 3:]
        d = _jl_inv_t_coeff(np.einsum("ij,ij->i", phi, phi))[:, None]
        c1 = np.cross(phi, gphi)
        a = gphi + 0.5 * c1 + d * np.cross(phi, c1)  # J_l^-T dh/dphi
        return np.concatenate([g[:, :3], a @ self.world_from_ref.T], axis=1)

    def h_xi_batch(self, xi: ArrayLike) -> NDArray[np.float64]:
        """h [N] at grid coordinates xi [N, 6] (no pose conversion)."""
        if self._nb is not None:
            x = np.ascontiguousarray(xi, dtype=np.float64)
            if x.ndim != 2 or x.shape[1] != 6:
                _finite_array(xi, (6,), "xi")  # raises the shape error
            res = np.empty(x.shape[0])
            with _PARALLEL_LOCK:
                bad = self._nb.h_xis(x, self._nb_model, self._h_values, res)
            if bad >= 0:
                _finite_array(x, (6,), "xi")  # raises, naming the row
            return res
        x = _finite_array(xi, (6,), "xi")
        out = np.empty(x.shape[0])
        for s in range(0, x.shape[0], _BATCH_BLOCK):
            out[s:s + _BATCH_BLOCK] = self._eval_xi_many(x[s:s + _BATCH_BLOCK], False)[0][:, 0]
        return out

    def h_and_grad_batch(self, pos: ArrayLike, quat_xyzw: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(h [N], grad [N, 6]) at poses (pos [N, 3], quat_xyzw [N, 4]); grad in twist coordinates."""
        if self._nb is not None:
            res = self._poses_nb(pos, quat_xyzw, self._nb.h_grad_poses, self._values, 7)
            return res[:, 0].copy(), res[:, 1:].copy()
        xi = self.xi_batch(pos, quat_xyzw)
        h = np.empty(xi.shape[0])
        grad = np.empty((xi.shape[0], 6))
        for s in range(0, xi.shape[0], _BATCH_BLOCK):
            x = xi[s:s + _BATCH_BLOCK]
            v, _ = self._eval_xi_many(x, True)
            h[s:s + _BATCH_BLOCK] = v[:, 0]
            grad[s:s + _BATCH_BLOCK] = self._twist_rows(x, v[:, 1:])
        return h, grad

    def h_batch(self, pos: ArrayLike, quat_xyzw: ArrayLike) -> NDArray[np.float64]:
        """h [N] at poses (pos [N, 3], quat_xyzw [N, 4])."""
        if self._nb is not None:
            return self._poses_nb(pos, quat_xyzw, self._nb.h_poses, self._h_values, 1)
        xi = self.xi_batch(pos, quat_xyzw)
        out = np.empty(xi.shape[0])
        for s in range(0, xi.shape[0], _BATCH_BLOCK):
            out[s:s + _BATCH_BLOCK] = self._eval_xi_many(xi[s:s + _BATCH_BLOCK], False)[0][:, 0]
        return out

    def grad_batch(self, pos: ArrayLike, quat_xyzw: ArrayLike) -> NDArray[np.float64]:
        """Gradients [N, 6] in twist coordinates at poses (pos [N, 3], quat_xyzw [N, 4])."""
        return self.h_and_grad_batch(pos, quat_xyzw)[1]


# ----------------------------------------------------------------------------------------------------------
# Loading


def load(path: str | os.PathLike[str], *, verify: bool = True, backend: Backend = "auto") -> SafeSet:
    """Load a safe-set artifact (zarr directory store or ``.zip``) written by :func:`safeset.schema.write_safeset`.

    Reads only the stored chunks of ``h`` and ``grad_h`` into memory (see :mod:`safeset.runtime` for
    the layout); empty chunks are the outside value.

    Args:
        path: the artifact, e.g. ``artifacts/safeset.zarr`` or a ``.zip`` of it.
        verify: check the checksum of every array (h and grad_h as they are read; the others streamed
            chunk by chunk without being kept). Turn off only for trusted artifacts.
        backend: "numpy" (the reference), "numba" (compiled kernels, ``safeset[fast]``), or "auto":
            numba when it is installed, unless the environment variable ``SAFESET_BACKEND`` says otherwise.

    Raises:
        ArtifactNotFoundError: if ``path`` does not exist.
        ArtifactError: if it is foreign, of an unsupported schema version, inconsistent, truncated,
            or fails a checksum.
    """
    t0 = time.perf_counter()
    path = Path(path)
    with open_artifact(path) as art:
        a = art.attrs
        axes = art.axes
        n = axes.shape
        n_p, n_phi = n[0] * n[1] * n[2], n[3] * n[4] * n[5]
        h_arr, g_arr = art.array("h"), art.array("grad_h")
        dtype = np.result_type(h_arr.dtype, g_arr.dtype)
        h_out = np.asarray(a["h_out"], dtype=dtype)
        chunks = tuple(h_arr.chunks)
        coords_all = sorted(set(art.stored_chunks("h")) | {c[:6] for c in art.stored_chunks("grad_h")})
        h_hash, g_hash = art.checksum_hasher("h"), art.checksum_hasher("grad_h")
        full_phi = all(chunks[k] >= n[k] for k in (3, 4, 5))
        kept_vals: list[np.ndarray] = []
        kept_ids: list[np.ndarray] = []
        partial: dict[int, np.ndarray] = {}
        fill_block = np.zeros((n_phi, 7), dtype=dtype)
        fill_block[:, 0] = h_out
        p_index = np.arange(n_p).reshape(n[:3])
        h_iter = art.iter_chunks("h", coords_all)
        g_iter = art.iter_chunks("grad_h", [c + (0,) for c in coords_all])
        for (coords, hc), (_, gc) in zip(h_iter, g_iter, strict=True):
            region = tuple(slice(c * s, min((c + 1) * s, k)) for c, s, k in zip(coords, chunks, n, strict=True))
            if verify:
                h_hash.update(coords, hc)
                g_hash.update(coords + (0,), gc)
            vals = np.concatenate([hc[..., None].astype(dtype), gc.astype(dtype)], axis=-1)
            ids = p_index[region[:3]].ravel()
            if full_phi:
                blocks = vals.reshape(len(ids), n_phi, 7)
                empty = np.all(blocks[:, :, 0] == h_out, axis=1) & np.all(blocks[:, :, 1:] == 0, axis=(1, 2))
                kept_vals.append(blocks[~empty])
                kept_ids.append(ids[~empty])
            else:  # chunks split the phi extent: assemble whole blocks, drop the empty ones below
                sub = vals.reshape((len(ids),) + vals.shape[3:])
                for j, pid in enumerate(ids.tolist()):
                    blk = partial.get(pid)
                    if blk is None:
                        blk = partial[pid] = fill_block.reshape(n[3], n[4], n[5], 7).copy()
                    blk[region[3], region[4], region[5]] = sub[j]
        if verify:
            art.check_checksum("h", h_hash.hexdigest())
            art.check_checksum("grad_h", g_hash.hexdigest())
            art.verify(tuple(name for name in art.array_names() if name not in ("h", "grad_h")))
        for pid, blk in partial.items():
            flat = blk.reshape(n_phi, 7)
            if not (np.all(flat[:, 0] == h_out) and np.all(flat[:, 1:] == 0)):
                kept_vals.append(flat[None])
                kept_ids.append(np.array([pid]))
        n_kept = sum(len(i) for i in kept_ids)
        values = np.empty(((1 + n_kept) * n_phi, 7), dtype=dtype)
        values[:n_phi] = fill_block
        block_offsets = np.zeros(n_p, dtype=np.int64)
        row = n_phi
        for vals_k, ids_k in zip(kept_vals, kept_ids, strict=True):
            k = len(ids_k)
            values[row:row + k * n_phi] = vals_k.reshape(k * n_phi, 7)
            block_offsets[ids_k] = row + n_phi * np.arange(k)
            row += k * n_phi
        ss = SafeSet(axes=axes, reference_quat_xyzw=a["reference_quat_xyzw"], tau=a["tau"], kappa=a["kappa"],
                     h_out=a["h_out"], alpha=a["alpha"], block_offsets=block_offsets, values=values, attrs=a,
                     path=path, layout=art.layout, backend=backend)
    ss.load_seconds = time.perf_counter() - t0
    return ss
