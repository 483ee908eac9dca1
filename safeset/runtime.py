"""The robot-side safe set: evaluate h and its gradient at a pose and filter a policy's action.

Convention:
    A pose is a position ``pos`` [3] in the world (robot base) frame, metres, and an orientation
    ``quat_xyzw`` [4], a unit quaternion in (x, y, z, w) order. Grid coordinates are
    xi = (p, phi) with phi = Log(R_ref^T R) (see :mod:`safeset.schema`).

    Gradients are returned in *twist coordinates*: for a world-frame twist u = (v, omega) (linear
    velocity, then angular velocity in the world frame), dh/dt = grad^T u. With
    phi_dot = J_l(phi)^-1 R_ref^T omega (J_l the SO(3) left Jacobian) a gradient in xi maps to
    ``[dh/dp, R_ref J_l(phi)^-T dh/dphi]`` (DESIGN.md correction 6).

The model (schema v3)::

    h(pose) = min(FOV(pose) * rho(xi) - tau, kappa * m_low(pose))   on the grid and the support
            = h_out                                                 off the grid or off the support

FOV (the goal's place in the image, projected through the camera's lens: pinhole, OpenCV radial-tangential
or fisheye, :mod:`safeset.camera`) and m_low (the low-dimensional margins) are computed in closed form at
the query pose from the camera, goal and constraints stored with the artifact (:mod:`safeset.geometry`, the
scorer's own formulas); only rho (RECOG x goal-not-occluded) is interpolated, multilinearly from the 64
corners of the grid cell. A pose is *off the support* when its nearest node (the corner of largest
interpolation weight) has no candidate support. ``grad`` is the exact gradient of this h (the active term of
the min; the multilinear rho differentiated within its cell), so the filter constrains the function it
evaluates. Off the support ``grad`` is the direction back into S, -grad(sdist) (the interpolated signed
distance field stored with the artifact); off the grid the unit vector in xi toward the nearest grid point.

The filter (:meth:`SafeSet.filter`) is certified in discrete time on this h (DESIGN.md correction 7):

- h >= 0: the exact QP ``min ||u - u_nom||^2_W s.t. grad^T u >= -alpha h`` (in the box), then the successor
  x+ = x (+) u dt (p + v dt, R <- Exp(omega dt) R, as the worlds integrate; for ``action="delta_pose"`` u is
  the per-period step itself) is checked on the shipped h: ``h(x+) >= (1 - gamma) h(x)``. If it fails the
  action backs off by bisection toward the stop action u = 0 (clipped to the box), which always passes
  under velocity control. ``gamma`` in (0, 1] (artifact default min(1, alpha dt)) is the largest fraction
  of the margin h one step may spend; ``dt`` is the control period (artifact default).
- h < 0 on the support: the QP's action if it is feasible, raises h, and is no faster than the nominal
  action or the recovery speed (linear and angular norms); otherwise recovery along -grad(sdist) at the
  artifact's recovery speed (||v|| <= recovery_speed[0], ||omega|| <= recovery_speed[1]), scaled uniformly
  (one factor for all axes) into the box.
- off the grid or the support: the same recovery (toward the grid, or along -grad(sdist)).

Statuses: "ok" (the clipped nominal, certified), "intervened" (the QP's action, certified), "backoff" (a
fraction of the QP's action, certified), "recovering" (h < 0 on the support, moving back), "outside" (off
the grid or the support, moving back), "no_gradient" (no direction back, or a box that allows none: the
stop action clipped to the box), "infeasible" (h >= 0 but the box excludes 0 and nothing in it is
certified: the stop action clipped to the box). The nominal action is never returned silently when h < 0.

Backends: "numpy" is the reference: single poses run the shared arithmetic of :mod:`safeset._kernels` on
Python floats, batches run it vectorized on numpy columns. "numba" (``pip install 'safeset[fast]'``)
compiles the same source (:mod:`safeset._numba`); the tests check one against the other.
``load(backend="auto")`` picks numba when it is installed; its kernels are compiled once and cached by numba
(the first load after an install compiles for tens of seconds on 2 cores, later loads read the cache).
``load`` compiles the single-pose kernels, so the first control step is not the one that pays; the parallel
batch kernels compile on their first call, or in :meth:`SafeSet.warm_up`.

Memory: one dense node table [3, n_nodes] (rho, sdist, support, each contiguous over the nodes) in the
artifact's dtype (12 bytes a node in float32), plus the model scalars.
"""

from __future__ import annotations

import copy
import enum
import math
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safeset import _kernels as _k
from safeset import qp as _qp
from safeset.conventions import QUAT_NORM_TOL, normalize_quat, quat_to_matrix
from safeset.errors import ConfigError
from safeset.schema import Camera, GridAxes, open_artifact


class FilterStatus(enum.StrEnum):
    """What :meth:`SafeSet.filter` did (a ``str``, so ``status == "ok"`` holds); see :mod:`safeset.runtime`."""

    OK = "ok"  # the clipped nominal, certified
    INTERVENED = "intervened"  # the QP's action, certified
    BACKOFF = "backoff"  # a fraction of the QP's action, certified
    RECOVERING = "recovering"  # h < 0 on the support, moving back
    OUTSIDE = "outside"  # off the grid or the support, moving back
    NO_GRADIENT = "no_gradient"  # no direction back: the stop action clipped to the box
    INFEASIBLE = "infeasible"  # h >= 0 but nothing in the box is certified: the stop action clipped to the box


@dataclass(frozen=True, kw_only=True)
class HComponents:
    """The terms of h at N poses (:meth:`SafeSet.components_batch`): h = min(fov * rho - tau, kappa * m_low)
    on the grid's support, h_out elsewhere (each minus the margin of :meth:`SafeSet.with_margin`)."""

    h: NDArray[np.float64]  # [N] as SafeSet.h_batch
    fov: NDArray[np.float64]  # [N] FOV at the pose (closed form)
    rho: NDArray[np.float64]  # [N] interpolated RECOG x visible (0 off the grid)
    m_low: NDArray[np.float64]  # [N] low-dimensional margin at the pose (closed form)
    on_grid: NDArray[np.bool_]  # [N]
    on_support: NDArray[np.bool_]  # [N] the nearest node is a support node
    recog_active: NDArray[np.bool_]  # [N] the RECOG term is the min: fov * rho - tau <= kappa * m_low


# Indexed by the kernels' status codes (safeset._kernels.OK ... INFEASIBLE).
STATUSES: tuple[FilterStatus, ...] = tuple(FilterStatus)
ActionModel = Literal["twist", "delta_pose"]
Backend = Literal["auto", "numpy", "numba"]
BACKEND_ENV = "SAFESET_BACKEND"  # overrides backend="auto": "numpy" or "numba"

# Grid coordinates within this many cells of the boundary still count as inside (rounding).
_BOUNDARY_TOL = 1e-9
# Batched numpy queries are processed in blocks of this many poses to bound temporaries.
_BATCH_BLOCK = 4096
# numba's default (workqueue) threading layer must not run two parallel kernels at once.
_PARALLEL_LOCK = threading.Lock()
_F64 = np.dtype(np.float64)
_INF6 = [math.inf] * 6
_NEG_INF6 = [-math.inf] * 6
_ONES6 = [1.0] * 6


@dataclass(slots=True)
class FilterResult:
    """Result of :meth:`SafeSet.filter`.

    Attributes:
        u: [6] the filtered action, in the action model's units.
        h: h at the pose (``h_out`` off the grid or the support).
        intervened: True if ``u`` differs from the nominal action in any way (constraint, bounds, recovery).
        status: a :class:`FilterStatus` (a ``str``): "ok", "intervened", "backoff" (certified:
            h(x+) >= (1 - gamma) h), "recovering" (h < 0 on the support), "outside" (off the grid or the
            support), "no_gradient", "infeasible".
        grad: [6] the gradient at the pose in twist coordinates (as :meth:`SafeSet.grad`): of h on the
            support, the direction back into S off it.
        multiplier: the QP multiplier (0 when inactive or when recovering, inf when the QP was infeasible).
        h_next: h at the successor of the pose under ``u`` (the value the certificate checks).
    """

    u: NDArray[np.float64]
    h: float
    intervened: bool
    status: FilterStatus
    grad: NDArray[np.float64] = field(repr=False)
    multiplier: float = 0.0
    h_next: float = math.nan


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
    return [float(e) for e in v]


def _quat(x: Any) -> list[float]:
    q = _floats(x, 4, "quat_xyzw")
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if abs(norm - 1.0) > QUAT_NORM_TOL:
        try:
            normalize_quat(q)
        except ValueError as exc:
            raise ValueError(f"quat_xyzw: {exc}") from None
    return [q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm]


def _scalar(x: Any, default: float) -> float | None:
    """x (or the default) as a float, None if it is not a number (the reference path then raises)."""
    if x is None:
        return default
    try:
        return float(x)
    except (TypeError, ValueError):
        return None


_ROWS: dict[float, NDArray[np.float64]] = {}  # [6] rows of scalar bounds, made once (the kernel never writes them)


def _row6(x: Any, default: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """A weights/bounds argument as a [6] float64 array the kernel takes as it is (None: the default row), or
    None where only the reference check (qp.check_bounds) can judge it (the numba filter then takes the
    reference path)."""
    if x is None:
        return default
    if type(x) is np.ndarray:
        return x if x.dtype is _F64 and x.shape == (6,) else None
    if isinstance(x, (int, float)):
        row = _ROWS.get(x)
        if row is None:
            row = np.full(6, float(x))
            if len(_ROWS) < 256 and x == x:
                _ROWS[x] = row
        return row
    if type(x) in (list, tuple) and len(x) == 6:
        try:
            return np.array(x, dtype=np.float64)
        except (TypeError, ValueError):
            return None
    return None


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


class SafeSet:
    """A loaded safe set: h(pose), its gradient in twist coordinates, and the discrete-time CBF action filter.

    Build one with :func:`load`. All methods are read-only, so one instance can serve several threads.
    """

    def __init__(
        self,
        *,
        axes: GridAxes,
        attrs: dict[str, Any],
        table: NDArray[np.floating],  # [3, n_nodes] (rho, sdist, support as 0/1), nodes in C order of the grid
        path: Path | None = None,
        layout: str | None = None,
        backend: Backend = "auto",
    ) -> None:
        self.axes = axes
        self.attrs = dict(attrs)
        a = self.attrs
        q = np.asarray(a["reference_quat_xyzw"], dtype=np.float64)
        self.reference_quat_xyzw = q / np.linalg.norm(q)
        self.world_from_ref = quat_to_matrix(self.reference_quat_xyzw)  # R_ref [3, 3]
        self.tau, self.kappa, self.h_out = float(a["tau"]), float(a["kappa"]), float(a["h_out"])
        self.alpha, self.dt, self.gamma = float(a["alpha"]), float(a["dt"]), float(a["gamma"])
        self.rot_scale = float(a["rot_scale"])
        self.recovery_speed = (float(a["recovery_speed"][0]), float(a["recovery_speed"][1]))
        self.goal_position = np.asarray(a["goal_position"], dtype=np.float64)
        self.camera = dict(a["camera"])
        self.lens = Camera.from_dict(self.camera).lens  # K, size and lens model: FOV projects through it
        self.fov_sigma = float(a["fov_sigma"])
        self.constraints = dict(a["constraints"])
        self.path, self.layout = path, layout
        self.load_seconds = 0.0  # wall time of load(), set by it
        if table.shape != (3, axes.n_nodes):
            raise ValueError(f"table must have shape (3, {axes.n_nodes}), got {table.shape}")
        self._t = np.ascontiguousarray(table)
        self._m = _k.pack_model(
            lower=axes.lower, step=axes.step, shape=axes.shape, reference_quat_xyzw=self.reference_quat_xyzw,
            world_from_ref=self.world_from_ref, h_out=self.h_out, tau=self.tau, kappa=self.kappa,
            goal=self.goal_position, K=self.camera["K"], width=self.camera["width"], height=self.camera["height"],
            sigma=self.fov_sigma, eef_from_cam=self.camera["eef_from_cam"], constraints=self.constraints,
            recovery_speed=self.recovery_speed, boundary_tol=_BOUNDARY_TOL, quat_tol=QUAT_NORM_TOL,
            lens=self.lens.lens_block)
        self._ml = self._model_list()
        self._w_default, self._lo_default, self._hi_default = np.ones(6), np.full(6, -math.inf), np.full(6, math.inf)
        self._prm_default = np.array([self.alpha, self.dt, self.gamma, 0.0])  # the control loop's call
        self._nb: Any = None
        self._nb1: Any = None  # single-pose kernels for this table dtype
        self.backend = "numpy"
        self._set_backend(backend)

    def _set_backend(self, backend: Backend) -> None:
        if backend == "auto":
            backend = os.environ.get(BACKEND_ENV, "auto")  # type: ignore[assignment]
            if backend not in ("auto", "numpy", "numba"):
                raise ConfigError(f"{BACKEND_ENV} must be 'numpy' or 'numba', got {backend!r}")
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
        if self._t.dtype not in (np.float32, np.float64):
            if backend == "numba":
                raise ValueError(f"backend='numba' needs a float32 or float64 table, got {self._t.dtype}")
            return
        self._nb, self.backend = _numba, "numba"
        # The single-pose kernels (the control loop's) are compiled, or loaded from numba's cache, here by
        # their explicit signatures; the parallel batch kernels on their first call (or by warm_up()).
        self._nb1 = _numba.single_kernels(self._t.dtype)

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) the batch kernels now rather than on the first batch call."""
        if self._nb is None:
            return
        q = self.reference_quat_xyzw[None]
        p = np.asarray(self.axes.lower, dtype=np.float64)[None, :3]
        self.h_batch(p, q)
        self.h_and_grad_batch(p, q)
        self.h_xi_batch(np.asarray(self.axes.lower, dtype=np.float64)[None])

    def _model_list(self) -> Any:
        ml = _k.ModelList(self._m.tolist())  # the model as Python floats, for the reference path
        ml.offs = self._m[_k.OFF:_k.OFF + 64].astype(np.int64)
        return ml

    def with_margin(self, margin: float) -> SafeSet:
        """A view of this safe set (sharing its grid) whose h is the shipped h minus ``margin``: S shrunk to
        {h >= margin}, and everything (h, its gradient, the filter and its certificate) on that level.

        For a controller that does not reach the pose it is commanded (a compliant OSC): the filter certifies
        the commanded successor, and the margin absorbs how far h drops from there to the realized pose
        (measure it; ``evaluate.filter_margin`` reports that drop). ``margin`` >= 0, finite; 0 is the shipped set.
        """
        margin = float(margin)
        if not (math.isfinite(margin) and margin >= 0.0):
            raise ValueError(f"margin must be finite and >= 0, got {margin!r}")
        other = copy.copy(self)
        other._m = self._m.copy()
        other._m[_k.MARGIN] = margin
        other._ml = other._model_list()
        return other

    def with_backend(self, backend: Backend) -> SafeSet:
        """A view of this safe set (sharing its arrays) that evaluates with ``backend``."""
        other = copy.copy(self)
        other._set_backend(backend)
        return other

    # ------------------------------------------------------------------------------------------------------
    # Properties

    @property
    def margin(self) -> float:
        """What :meth:`with_margin` subtracts from the shipped h (0 for the shipped set itself)."""
        return float(self._m[_k.MARGIN])

    @property
    def nbytes(self) -> int:
        """Bytes of grid data held in memory."""
        return int(self._t.nbytes + self._m.nbytes)

    def __repr__(self) -> str:
        return (f"SafeSet(path={str(self.path)!r}, shape={self.axes.shape}, tau={self.tau:.4g}, "
                f"h_out={self.h_out:.4g}, alpha={self.alpha:.4g}, dt={self.dt:.4g}, gamma={self.gamma:.4g}, "
                f"{f'margin={self.margin:.4g}, ' if self.margin else ''}backend={self.backend!r})")

    # ------------------------------------------------------------------------------------------------------
    # Single pose

    def _h_grad(self, pos: Any, quat_xyzw: Any) -> list[float]:
        """[h, grad (6)] at a pose, raising ValueError on bad input."""
        if self._nb is not None:
            out = np.empty(7)
            try:
                if (pos.dtype is _F64 and quat_xyzw.dtype is _F64
                        and self._nb1.h_grad_one(pos, quat_xyzw, self._m, self._t, out) >= 0):
                    return out  # type: ignore[return-value]
            except (AttributeError, TypeError):  # not arrays, or read-only ones: checked and converted below
                pass
            p, q = np.array(_floats(pos, 3, "pos")), np.array(_quat(quat_xyzw))
            self._nb1.h_grad_one(p, q, self._m, self._t, out)
            return out  # type: ignore[return-value]
        p, q = _floats(pos, 3, "pos"), _quat(quat_xyzw)
        x3, x4, x5 = _k.rel_rotvec(q[0], q[1], q[2], q[3], self._ml)
        r = _k.pose_eval(p[0], p[1], p[2], q[0], q[1], q[2], q[3], x3, x4, x5, self._ml, self._t, [0.0] * _k.NWORK,
                         True)
        return [r[2], r[3], r[4], r[5], r[6], r[7], r[8]]

    def xi(self, pos: ArrayLike, quat_xyzw: ArrayLike) -> NDArray[np.float64]:
        """Grid coordinates xi = (p, phi) [6] of a pose (pos [3], quat_xyzw [4])."""
        p, q = _floats(pos, 3, "pos"), _quat(quat_xyzw)
        return np.array([*p, *_k.rel_rotvec(q[0], q[1], q[2], q[3], self._ml)])

    def h(self, pos: ArrayLike, quat_xyzw: ArrayLike) -> float:
        """h at a pose (pos [3] in m, quat_xyzw [4]); ``h_out`` off the grid or the support.

        Raises:
            ValueError: if an input is NaN or inf, has the wrong shape, or the quaternion is far from unit.
        """
        if self._nb is not None:
            try:
                if pos.dtype is _F64 and quat_xyzw.dtype is _F64:  # type: ignore[union-attr]
                    v = self._nb1.h_one(pos, quat_xyzw, self._m, self._t)
                    if v == v:  # NaN: the kernel's checks failed; the reference checks below raise
                        return v  # type: ignore[no-any-return]
            except (AttributeError, TypeError):  # not arrays, or read-only ones: checked and converted below
                pass
            p, q = _floats(pos, 3, "pos"), _quat(quat_xyzw)
            return self._nb1.h_one(np.array(p), np.array(q), self._m, self._t)  # type: ignore[no-any-return]
        p, q = _floats(pos, 3, "pos"), _quat(quat_xyzw)
        return _k.h_pose(p[0], p[1], p[2], q[0], q[1], q[2], q[3], self._ml, self._t, [0.0] * 64)  # type: ignore[no-any-return]

    def grad(self, pos: ArrayLike, quat_xyzw: ArrayLike) -> NDArray[np.float64]:
        """Gradient [6] at a pose in twist coordinates, (d/dv, d/domega), omega in the world frame.

        On the grid and the support the exact gradient of h; off the support -grad(sdist) (the way back into
        S); off the grid the unit vector in xi toward the grid, mapped as a gradient.
        """
        return np.array(self._h_grad(pos, quat_xyzw)[1:7])

    def h_and_grad(self, pos: ArrayLike, quat_xyzw: ArrayLike) -> tuple[float, NDArray[np.float64]]:
        """(h, grad [6]) at a pose, from one evaluation."""
        v = self._h_grad(pos, quat_xyzw)
        return float(v[0]), np.array(v[1:7])

    def contains(self, pos: ArrayLike, quat_xyzw: ArrayLike) -> bool:
        """True if h(pose) >= 0."""
        return self.h(pos, quat_xyzw) >= 0.0

    def successor(self, pos: ArrayLike, quat_xyzw: ArrayLike, u: ArrayLike, *, action: ActionModel = "twist",
                  dt: float | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The pose (pos [3], quat_xyzw [4]) after applying u [6], exactly as the filter's certificate does.

        "twist": p + v dt, R <- Exp(omega dt) R (dt default the artifact's); "delta_pose": p + dp,
        R <- Exp(drotvec) R.
        """
        p, q, uu = _floats(pos, 3, "pos"), _quat(quat_xyzw), _floats(u, 6, "u")
        if action == "twist":
            ts = self.dt if dt is None else float(dt)
            if not (math.isfinite(ts) and ts > 0):
                raise ValueError(f"dt must be a finite period > 0, got {dt!r}")
        elif action == "delta_pose":
            ts = 1.0
        else:
            raise ValueError(f"action must be 'twist' or 'delta_pose', got {action!r}")
        r = _k.successor(p[0], p[1], p[2], q[0], q[1], q[2], q[3], uu[0], uu[1], uu[2], uu[3], uu[4], uu[5], ts)
        return np.array(r[:3]), np.array(r[3:])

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
        gamma: float | None = None,
    ) -> FilterResult:
        """The action closest to ``u_nominal`` that keeps the pose in S, certified one step ahead.

        With h >= 0: the exact QP ``min ||u - u_nominal||^2_W s.t. grad^T u >= -alpha h`` (and
        ``u_min <= u <= u_max``; W = diag(weights); see :mod:`safeset.qp`), accepted if its successor x+
        satisfies ``h(x+) >= (1 - gamma) h(x)`` on the shipped h, else backed off by bisection toward the
        stop action (which always satisfies it under velocity control). With h < 0, off the support or off
        the grid: the way back at bounded speed (see :mod:`safeset.runtime` for the statuses).

        Action models:
            - "twist": u = (v, omega) [6], world-frame linear (m/s) and angular (rad/s) velocity, applied for
              ``dt``: p + v dt, R <- Exp(omega dt) R.
            - "delta_pose": u = (dp, drotvec) [6] per control period ``dt`` (s): the position step in the world
              frame and the world-frame rotation vector with R_next = Exp(drotvec) R. The QP constrains the
              twist u / dt, i.e. ``grad^T u >= -alpha h dt``; bounds and weights are in the units of u.

        Fails closed: NaN/inf or malformed input raises ValueError naming the argument.

        Args:
            pos: [3] end-effector position in the world frame (m).
            quat_xyzw: [4] end-effector orientation, unit quaternion (x, y, z, w).
            u_nominal: [6] the policy's action.
            alpha: CBF rate (1/s), >= 0; default the artifact's.
            u_min: lower action bounds, [6] or a scalar (-inf allowed).
            u_max: upper action bounds, [6] or a scalar (+inf allowed).
            weights: [6] positive diagonal of W (default ones).
            action: "twist" (default) or "delta_pose".
            dt: control period (s), > 0; default the artifact's.
            gamma: the certificate's decay in (0, 1]; default the artifact's.

        Returns:
            :class:`FilterResult`.
        """
        if self._nb is not None:
            if (alpha is None and dt is None and gamma is None and weights is None and u_min is None and u_max is None
                    and action == "twist"):  # the control loop's call, straight into the kernel
                try:
                    if pos.dtype is _F64 and quat_xyzw.dtype is _F64 and u_nominal.dtype is _F64:  # type: ignore[union-attr]
                        out = np.empty(17)
                        code = self._nb1.filter_one(pos, quat_xyzw, u_nominal, self._w_default, self._lo_default,
                                                    self._hi_default, self._prm_default, self._m, self._t, out)
                        if code >= 0:
                            return FilterResult(out[7:13], out.item(0), code >= 16, STATUSES[code & 15], out[1:7],
                                                out.item(13), out.item(14))
                except (AttributeError, TypeError):  # not arrays, or read-only ones (no compiled signature)
                    pass
            res = self._filter_nb(pos, quat_xyzw, u_nominal, alpha, u_min, u_max, weights, action, dt, gamma)
            if res is not None:
                return res
        # The reference path: check everything in order (raising on the first bad value), then solve.
        un = _floats(u_nominal, 6, "u_nominal")
        rate = self.alpha if alpha is None else _scalar(alpha, self.alpha)
        if rate is None or not (math.isfinite(rate) and rate >= 0.0):
            raise ValueError(f"alpha must be finite and >= 0, got {alpha!r}")
        if action not in ("twist", "delta_pose"):
            raise ValueError(f"action must be 'twist' or 'delta_pose', got {action!r}")
        period = _scalar(dt, self.dt)
        if period is None or not (math.isfinite(period) and period > 0.0):
            raise ValueError(f"dt must be a finite period > 0, got {dt!r}")
        g_ = _scalar(gamma, self.gamma)
        if g_ is None or not (0.0 < g_ <= 1.0):
            raise ValueError(f"gamma must be in (0, 1], got {gamma!r}")
        delta = action == "delta_pose"
        if delta:
            rate *= period  # grad^T (u / dt) >= -alpha h  <=>  grad^T u >= -alpha dt h
        w, lo, hi = _qp.check_bounds(6, weights, u_min, u_max)
        w, lo, hi = w or _ONES6, lo or _NEG_INF6, hi or _INF6
        p, q = _floats(pos, 3, "pos"), _quat(quat_xyzw)
        if self._nb is not None:  # all checked: the compiled filter on clean arrays
            out = np.empty(17)
            code = self._nb1.filter_one(np.array(p), np.array(q), np.array(un), np.array(w), np.array(lo),
                                        np.array(hi), np.array([rate, period, g_, float(delta)]), self._m, self._t,
                                        out)
            return FilterResult(out[7:13], out.item(0), code >= 16, STATUSES[code & 15], out[1:7], out.item(13),
                                out.item(14))
        o = [0.0] * 17
        z6 = [[0.0] * 6 for _ in range(4)]
        code = _k.filter_core(p[0], p[1], p[2], q[0], q[1], q[2], q[3], un, w, lo, hi, rate, period, g_, delta,
                              self._ml, self._t, [0.0] * _k.NWORK, o, z6[0], z6[1], z6[2], z6[3], [0.0] * _k.NQP,
                              [0.0] * _k.NQP)
        return FilterResult(np.array(o[7:13]), o[0], code >= 16, STATUSES[code & 15], np.array(o[1:7]), o[13], o[14])

    def _filter_nb(self, pos: Any, quat_xyzw: Any, u_nominal: Any, alpha: Any, u_min: Any, u_max: Any, weights: Any,
                   action: Any, dt: Any, gamma: Any) -> FilterResult | None:
        """:meth:`filter` in one compiled call on float64 arrays as they are (the kernel checks
        them); None for any other input or any value the kernel rejects: the caller runs the reference
        checks, which raise (or convert)."""
        try:
            if not (pos.dtype is _F64 and quat_xyzw.dtype is _F64 and u_nominal.dtype is _F64):
                return None
        except AttributeError:  # not arrays
            return None
        if alpha is None and dt is None and gamma is None and action == "twist":  # the control loop's call
            prm = self._prm_default
        else:
            rate, period, g_ = _scalar(alpha, self.alpha), _scalar(dt, self.dt), _scalar(gamma, self.gamma)
            if rate is None or period is None or g_ is None or action not in ("twist", "delta_pose"):
                return None
            delta = action == "delta_pose"
            prm = np.array([rate * period if delta else rate, period, g_, float(delta)])
        w = _row6(weights, self._w_default)
        lo = _row6(u_min, self._lo_default)
        hi = _row6(u_max, self._hi_default)
        if w is None or lo is None or hi is None:
            return None
        out = np.empty(17)
        try:
            code = self._nb1.filter_one(pos, quat_xyzw, u_nominal, w, lo, hi, prm, self._m, self._t, out)
        except TypeError:  # read-only arrays (no compiled signature): the reference path copies them
            return None
        if code < 0:
            return None
        return FilterResult(out[7:13], out.item(0), code >= 16, STATUSES[code & 15], out[1:7], out.item(13),
                            out.item(14))

    # ------------------------------------------------------------------------------------------------------
    # Batches

    @staticmethod
    def _poses(pos: ArrayLike, quat_xyzw: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        p = _finite_array(pos, (3,), "pos")
        q = _quats(quat_xyzw)
        if p.shape[0] != q.shape[0]:
            raise ValueError(f"pos has {p.shape[0]} rows but quat_xyzw has {q.shape[0]}")
        return p, q

    def _poses_nb(self, pos: ArrayLike, quat_xyzw: ArrayLike, kernel: Any, width: int) -> NDArray[np.float64]:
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
            bad = kernel(p, q, QUAT_NORM_TOL, self._m, self._t, out)
        if bad >= 0:
            self._poses(p, q)  # raises, naming the argument and row
            with _PARALLEL_LOCK:  # the reference accepts the norms (rounding at the tolerance): no check
                kernel(p, q, math.inf, self._m, self._t, out)
        return out

    def _eval_cols(self, p: NDArray[np.float64], q: NDArray[np.float64], phi: NDArray[np.float64] | None,
                   grad: bool) -> tuple[Any, ...]:
        """The shared arithmetic on numpy columns: pose_eval's 15 outputs for p [M, 3], unit q [M, 4]."""
        with np.errstate(all="ignore"):
            if phi is None:
                x3, x4, x5 = _k.rel_rotvec(q[:, 0], q[:, 1], q[:, 2], q[:, 3], self._ml)
            else:
                x3, x4, x5 = phi[:, 0], phi[:, 1], phi[:, 2]
            return _k.pose_eval(p[:, 0], p[:, 1], p[:, 2], q[:, 0], q[:, 1], q[:, 2], q[:, 3], x3, x4, x5, self._ml,
                                self._t, [None] * _k.NWORK, grad)

    def xi_batch(self, pos: ArrayLike, quat_xyzw: ArrayLike) -> NDArray[np.float64]:
        """Grid coordinates [N, 6] of poses (pos [N, 3], quat_xyzw [N, 4])."""
        p, q = self._poses(pos, quat_xyzw)
        phi = _k.rel_rotvec(q[:, 0], q[:, 1], q[:, 2], q[:, 3], self._ml)
        return np.concatenate([p, np.stack(phi, axis=1)], axis=1)

    def h_xi_batch(self, xi: ArrayLike) -> NDArray[np.float64]:
        """h [N] at grid coordinates xi [N, 6], i.e. at the poses (p, R_ref Exp(phi))."""
        if self._nb is not None:
            x = np.ascontiguousarray(xi, dtype=np.float64)
            if x.ndim != 2 or x.shape[1] != 6:
                _finite_array(xi, (6,), "xi")  # raises the shape error
            res = np.empty(x.shape[0])
            with _PARALLEL_LOCK:
                bad = self._nb.h_xis(x, self._m, self._t, res)
            if bad >= 0:
                _finite_array(x, (6,), "xi")  # raises, naming the row
            return res
        x = _finite_array(xi, (6,), "xi")
        out = np.empty(x.shape[0])
        for s in range(0, x.shape[0], _BATCH_BLOCK):
            b = x[s:s + _BATCH_BLOCK]
            q = np.stack(_k.quat_of_xi(b[:, 3], b[:, 4], b[:, 5], self._ml), axis=1)
            out[s:s + _BATCH_BLOCK] = self._eval_cols(b[:, :3], q, b[:, 3:], False)[2]
        return out

    def h_and_grad_batch(self, pos: ArrayLike, quat_xyzw: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(h [N], grad [N, 6]) at poses (pos [N, 3], quat_xyzw [N, 4]); grad as :meth:`grad`."""
        if self._nb is not None:
            res = self._poses_nb(pos, quat_xyzw, self._nb.h_grad_poses, 7)
            return res[:, 0].copy(), res[:, 1:].copy()
        p, q = self._poses(pos, quat_xyzw)
        h = np.empty(p.shape[0])
        grad = np.empty((p.shape[0], 6))
        for s in range(0, p.shape[0], _BATCH_BLOCK):
            r = self._eval_cols(p[s:s + _BATCH_BLOCK], q[s:s + _BATCH_BLOCK], None, True)
            h[s:s + _BATCH_BLOCK] = r[2]
            grad[s:s + _BATCH_BLOCK] = np.stack(r[3:9], axis=1)
        return h, grad

    def h_batch(self, pos: ArrayLike, quat_xyzw: ArrayLike) -> NDArray[np.float64]:
        """h [N] at poses (pos [N, 3], quat_xyzw [N, 4])."""
        if self._nb is not None:
            return self._poses_nb(pos, quat_xyzw, self._nb.h_poses, 1)
        p, q = self._poses(pos, quat_xyzw)
        out = np.empty(p.shape[0])
        for s in range(0, p.shape[0], _BATCH_BLOCK):
            out[s:s + _BATCH_BLOCK] = self._eval_cols(p[s:s + _BATCH_BLOCK], q[s:s + _BATCH_BLOCK], None, False)[2]
        return out

    def grad_batch(self, pos: ArrayLike, quat_xyzw: ArrayLike) -> NDArray[np.float64]:
        """Gradients [N, 6] in twist coordinates at poses (pos [N, 3], quat_xyzw [N, 4])."""
        return self.h_and_grad_batch(pos, quat_xyzw)[1]

    def components_batch(self, pos: ArrayLike, quat_xyzw: ArrayLike) -> HComponents:
        """h and its terms at poses (pos [N, 3], quat_xyzw [N, 4]), for inspection and reports: rho by the
        reference kernels' own interpolation, FOV and m_low in closed form (:mod:`safeset.geometry`)."""
        from safeset import geometry
        from safeset.conventions import make_pose

        p, q = self._poses(pos, quat_xyzw)
        h = self.h_batch(p, q)
        xi = self.xi_batch(p, q)
        with np.errstate(all="ignore"):
            on_grid, base, near, *f = _k.cell(*(xi[:, i] for i in range(6)), self._ml)
            on_grid = np.broadcast_to(np.asarray(on_grid, bool), (len(p),))
            base = np.where(on_grid, base, 0).astype(np.int64)
            near = np.where(on_grid, near, 0).astype(np.int64)
            rho = np.asarray(_k.interp(self._t, _k.RHO, base, *f, self._ml, [None] * _k.NWORK, False)[0], np.float64)
        rho = np.where(on_grid, np.broadcast_to(rho, (len(p),)), 0.0)
        on_support = on_grid & (np.asarray(self._t[_k.SUPPORT, near], np.float64) > 0.5)
        E = make_pose(quat_to_matrix(q), p)
        cam = self.camera
        C = E @ np.asarray(cam["eef_from_cam"], np.float64)
        lens = self.lens
        fov = geometry.fov(C, self.goal_position, lens.K, lens.width, lens.height, self.fov_sigma, camera=lens)[0]
        m_low = geometry.low_dim_margin(E, self.goal_position, self.constraints)
        return HComponents(h=h, fov=fov, rho=rho, m_low=m_low, on_grid=np.array(on_grid), on_support=on_support,
                           recog_active=fov * rho - self.tau <= self.kappa * m_low)


# ----------------------------------------------------------------------------------------------------------
# Loading


def load(path: str | os.PathLike[str], *, verify: bool = True, backend: Backend = "auto") -> SafeSet:
    """Load a safe-set artifact (zarr directory store or ``.zip``) written by :func:`safeset.schema.write_safeset`.

    Reads rho, sdist and support into one dense node table (see :mod:`safeset.runtime`).

    Args:
        path: the artifact, e.g. ``artifacts/safeset.zarr`` or a ``.zip`` of it.
        verify: check the checksum of every array (rho, sdist and support as they are read; h and the
            components streamed chunk by chunk without being kept). Turn off only for trusted artifacts.
        backend: "numpy" (the reference), "numba" (compiled kernels, ``safeset[fast]``), or "auto":
            numba when it is installed, unless the environment variable ``SAFESET_BACKEND`` says otherwise.

    Raises:
        ArtifactNotFoundError: if ``path`` does not exist.
        ArtifactError: if it is foreign, of an unsupported schema version (v1 must be rebuilt with
            ``dvc repro grid``), inconsistent, truncated, or fails a checksum.
    """
    t0 = time.perf_counter()
    path = Path(path)
    with open_artifact(path) as art:
        rho = art.read("rho", verify)
        sdist = art.read("sdist", verify)
        support = art.read("support", verify)
        if verify:
            art.verify(tuple(n for n in art.array_names() if n not in ("rho", "sdist", "support")))
        dtype = np.result_type(rho.dtype, sdist.dtype)
        table = np.empty((3, art.axes.n_nodes), dtype=dtype)
        table[_k.RHO] = rho.reshape(-1)
        table[_k.SDIST] = sdist.reshape(-1)
        table[_k.SUPPORT] = support.reshape(-1)
        ss = SafeSet(axes=art.axes, attrs=art.attrs, table=table, path=path, layout=art.layout, backend=backend)
    ss.load_seconds = time.perf_counter() - t0
    return ss
