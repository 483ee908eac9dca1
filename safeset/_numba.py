"""Optional compiled kernels (numba): the arithmetic of :mod:`safeset._kernels`, compiled.

Imported only when numba is installed (``pip install safeset[fast]``) and the numba backend is chosen.
There is no second implementation here: the functions of :mod:`safeset._kernels` are registered with
``register_jitable`` (so compiled code calls them by name), its helpers (``where``, ``fmin``, ``sqrt``,
...) get scalar overloads, and the entry points are compiled from that same source: the single-pose
kernels with explicit signatures per node-table dtype (:func:`single_kernels`), the batch kernels
parallel over tiles of rows. Tests compare every entry point with the numpy path.

Fail closed: every kernel checks its inputs (finite, quaternion norm within tolerance of 1) and reports a
bad input instead of computing with it; the caller then runs the reference checks of
:mod:`safeset.runtime`, which raise the error naming the value. Batch kernels return the first bad row
(-1 if none), single-pose kernels a negative code.

Caching: kernels are compiled once and cached by numba (``cache=True``). numba checks only the source
file of each entry point, so a digest of this file and ``_kernels.py`` is kept beside the cache and a
change to either drops the cached kernels of both.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
from pathlib import Path

import numba as nb
import numpy as np
from numba import types
from numba.extending import overload, register_jitable

from safeset import _kernels as _k

_OPTS = dict(cache=True, nogil=True, error_model="numpy")
_TILE = 256  # rows per task in the batch kernels


def _drop_stale_cache() -> None:
    here = Path(__file__).resolve().parent
    digest = hashlib.sha256(b"".join((here / f).read_bytes() for f in ("_kernels.py", "_numba.py"))
                            + nb.__version__.encode()).hexdigest()[:32]
    cache = here / "__pycache__"
    stamp = cache / "safeset-numba.stamp"
    with contextlib.suppress(OSError):
        if stamp.read_text() == digest:
            return
    with contextlib.suppress(OSError):
        for f in [*cache.glob("_kernels.*.nb[ic]"), *cache.glob("_numba.*.nb[ic]")]:
            f.unlink(missing_ok=True)
        cache.mkdir(exist_ok=True)
        stamp.write_text(digest)


_drop_stale_cache()

# ----------------------------------------------------------------------------------------------------------
# Scalar overloads of the helpers, and the shared functions made callable from compiled code


@overload(_k.where)
def _where(c, a, b):  # type: ignore[no-untyped-def]
    return lambda c, a, b: a if c else b


@overload(_k.fmin)
def _fmin(a, b):  # type: ignore[no-untyped-def]
    return lambda a, b: a if a <= b else b


@overload(_k.fmax)
def _fmax(a, b):  # type: ignore[no-untyped-def]
    return lambda a, b: a if a >= b else b


@overload(_k.sqrt)
def _sqrt(x):  # type: ignore[no-untyped-def]
    return lambda x: math.sqrt(x)


@overload(_k.exp)
def _exp(x):  # type: ignore[no-untyped-def]
    return lambda x: math.exp(x)


@overload(_k.sin)
def _sin(x):  # type: ignore[no-untyped-def]
    return lambda x: math.sin(x)


@overload(_k.cos)
def _cos(x):  # type: ignore[no-untyped-def]
    return lambda x: math.cos(x)


@overload(_k.tan)
def _tan(x):  # type: ignore[no-untyped-def]
    return lambda x: math.tan(x)


@overload(_k.atan)
def _atan(x):  # type: ignore[no-untyped-def]
    return lambda x: math.atan(x)


@overload(_k.acos)
def _acos(x):  # type: ignore[no-untyped-def]
    return lambda x: math.acos(x)


@overload(_k.atan2)
def _atan2(y, x):  # type: ignore[no-untyped-def]
    return lambda y, x: math.atan2(y, x)


@overload(_k.floor)
def _floor(x):  # type: ignore[no-untyped-def]
    return lambda x: np.floor(x)


@overload(_k.to_int)
def _to_int(x):  # type: ignore[no-untyped-def]
    return lambda x: int(x)


@overload(_k.tofloat)
def _tofloat(x):  # type: ignore[no-untyped-def]
    return lambda x: float(x)


@overload(_k.gather64)
def _gather64(t, row, base, m, w):  # type: ignore[no-untyped-def]
    def impl(t, row, base, m, w):  # type: ignore[no-untyped-def]
        for j in range(64):
            w[j] = float(t[row, base + int(m[_k.OFF + j])])
    return impl


for _fn in (_k.clip, _k.quat_to_rot, _k.quat_mul, _k.quat_from_rotvec, _k.quat_log, _k.rel_rotvec, _k.quat_of_xi,
            _k.jl_inv_coef, _k.jl_inv_t, _k.twist_map, _k.lens_xy, _k.fov_cols, _k.mlow_cols, _k._axis, _k.cell,
            _k._level, _k.interp, _k.pose_eval, _k.successor, _k.h_pose, _k.h_after, _k.pose_in, _k.pose_row,
            _k.qp_box, _k._recover, _k._not_faster, _k.filter_core):
    register_jitable(_fn)

pose_row, pose_eval, rel_rotvec, quat_of_xi = _k.pose_row, _k.pose_eval, _k.rel_rotvec, _k.quat_of_xi
NWORK = _k.NWORK


# ----------------------------------------------------------------------------------------------------------
# Batches: tiles of rows in parallel, one work buffer per tile


@nb.njit(parallel=True, **_OPTS)
def h_poses(pos, quat, qtol, m, t, out):  # type: ignore[no-untyped-def]
    """h at poses pos [N, 3], quat [N, 4] into out [N]; returns the first bad row or -1."""
    n = pos.shape[0]
    nt = (n + _TILE - 1) // _TILE
    bad = np.full(max(nt, 1), n, dtype=np.int64)
    for ti in nb.prange(nt):
        w = np.empty(64)
        for r in range(ti * _TILE, min(n, (ti + 1) * _TILE)):
            ok, px, py, pz, qx, qy, qz, qw = pose_row(pos, quat, r, qtol)
            if not ok and bad[ti] == n:
                bad[ti] = r
            x3, x4, x5 = rel_rotvec(qx, qy, qz, qw, m)
            out[r] = pose_eval(px, py, pz, qx, qy, qz, qw, x3, x4, x5, m, t, w, False)[2]
    first = bad.min()
    return first if first < n else -1


@nb.njit(parallel=True, **_OPTS)
def h_grad_poses(pos, quat, qtol, m, t, out):  # type: ignore[no-untyped-def]
    """(h, gradient) at poses pos [N, 3], quat [N, 4] into out [N, 7]; returns the first bad row or -1."""
    n = pos.shape[0]
    nt = (n + _TILE - 1) // _TILE
    bad = np.full(max(nt, 1), n, dtype=np.int64)
    for ti in nb.prange(nt):
        w = np.empty(NWORK)
        for r in range(ti * _TILE, min(n, (ti + 1) * _TILE)):
            ok, px, py, pz, qx, qy, qz, qw = pose_row(pos, quat, r, qtol)
            if not ok and bad[ti] == n:
                bad[ti] = r
            x3, x4, x5 = rel_rotvec(qx, qy, qz, qw, m)
            res = pose_eval(px, py, pz, qx, qy, qz, qw, x3, x4, x5, m, t, w, True)
            out[r, 0], out[r, 1], out[r, 2], out[r, 3] = res[2], res[3], res[4], res[5]
            out[r, 4], out[r, 5], out[r, 6] = res[6], res[7], res[8]
    first = bad.min()
    return first if first < n else -1


@nb.njit(parallel=True, **_OPTS)
def h_xis(xi, m, t, out):  # type: ignore[no-untyped-def]
    """h at grid coordinates xi [N, 6] (the pose R_ref Exp(phi)) into out [N]; first non-finite row or -1."""
    n = xi.shape[0]
    nt = (n + _TILE - 1) // _TILE
    bad = np.full(max(nt, 1), n, dtype=np.int64)
    for ti in nb.prange(nt):
        w = np.empty(64)
        for r in range(ti * _TILE, min(n, (ti + 1) * _TILE)):
            x0, x1, x2, x3, x4, x5 = xi[r, 0], xi[r, 1], xi[r, 2], xi[r, 3], xi[r, 4], xi[r, 5]
            if not (math.isfinite(x0) and math.isfinite(x1) and math.isfinite(x2) and math.isfinite(x3)
                    and math.isfinite(x4) and math.isfinite(x5)):
                if bad[ti] == n:
                    bad[ti] = r
                x0 = x1 = x2 = x3 = x4 = x5 = 0.0
            qx, qy, qz, qw = quat_of_xi(x3, x4, x5, m)
            out[r] = pose_eval(x0, x1, x2, qx, qy, qz, qw, x3, x4, x5, m, t, w, False)[2]
    first = bad.min()
    return first if first < n else -1


# ----------------------------------------------------------------------------------------------------------
# Single poses: explicit signatures (float64 inputs of any stride; float32 or float64 node tables)

_V1 = types.Array(types.float64, 1, "A")
_C1 = types.Array(types.float64, 1, "C")
_SINGLE: dict[str, SingleKernels] = {}


class SingleKernels:
    """The single-pose kernels compiled for one node-table dtype (explicit signatures, numba-cached)."""

    def __init__(self, dtype: np.dtype) -> None:
        f = types.float32 if dtype == np.float32 else types.float64
        tt = types.Array(f, 2, "C")
        self.h_one = nb.njit([types.float64(_V1, _V1, _C1, tt)], **_OPTS)(_k.h_one)
        self.h_grad_one = nb.njit([types.int64(_V1, _V1, _C1, tt, _C1)], **_OPTS)(_k.h_grad_one)
        self.filter_one = nb.njit([types.int64(_V1, _V1, _V1, _V1, _V1, _V1, _C1, _C1, tt, _C1)],
                                  **_OPTS)(_k.filter_one)


def single_kernels(dtype: np.dtype) -> SingleKernels:
    """:class:`SingleKernels` for a float32 or float64 table, compiled (or loaded from cache) on first use."""
    key = np.dtype(dtype).name
    if key not in _SINGLE:
        _SINGLE[key] = SingleKernels(np.dtype(dtype))
    return _SINGLE[key]


# The QP alone, compiled (tests compare it with the Python run of the same source).
qp_box = nb.njit(**_OPTS)(_k.qp_box)
