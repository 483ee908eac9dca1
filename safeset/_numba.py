"""Optional compiled kernels (numba) for the runtime; the numpy code in :mod:`safeset.runtime` is the reference.

Imported only when numba is installed (``pip install safeset[fast]``) and the numba backend is chosen;
tests check every kernel against the numpy path. The kernels read one packed float64 ``model`` array
(grid scalars, integer strides and the block-offset table, layout below and :func:`pack_model`) and
one value table: ``values`` [rows, 7] (h, dh/dxi) or its h column ``hvals`` [rows], contiguous (h-only
queries touch 7x less memory). Integers are stored as float64 (exact below 2**53) so that a single-pose
call passes two arrays for the whole model: numba's dispatch costs about 60 ns per argument.

Fail closed: every kernel validates its poses itself (finite values, quaternion norm within tolerance of
1) and reports a bad input instead of computing with it; the caller then runs the reference checks of
:mod:`safeset.runtime`, which raise the error naming the value. Batch kernels return the first bad row
(-1 if none), single-pose kernels a negative code. The single-pose kernels have explicit signatures
(float64 inputs of any stride; compiled per value-table dtype by :func:`single_kernels`), so an
unexpected input type raises TypeError at dispatch (the caller falls back to the reference path) instead
of compiling mid-loop.

Interpolation: multilinear over the 64 cell corners, the same scheme as the numpy path (h as six
nested lerps, so a constant h stays exact; the gradient as the weighted sum of 64 rows); results agree
with numpy to rounding.

Batch kernels work in tiles of rows: first the pose conversion of the whole tile, then the gathers,
which lets the CPU overlap the cache misses of consecutive rows (about 2x faster than one row at a
time); h with gradient adds a pass that touches the tile's table rows before the arithmetic.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from numba import types

# model layout (float64): scalars, then integers stored as floats, then the block offsets
LO, INV, GMAX, UPPER, REF, H_OUT, ROT, TOL, QTOL, NMAX, PSTR, FSTR, BOFF = (
    0, 6, 12, 18, 24, 28, 29, 38, 39, 40, 46, 49, 52)

_TILE = 128  # rows per tile in the batch kernels
_OPTS = dict(cache=True, nogil=True, error_model="numpy")


def pack_model(lo, inv, gmax, upper, ref, h_out, rot, tol, qtol, nmax, p_strides, phi_strides,  # type: ignore[no-untyped-def]
               block_offsets):
    """The packed float64 model array (layout in the module constants) from the grid scalars."""
    m = np.zeros(BOFF + len(block_offsets))
    if len(block_offsets) and int(np.max(block_offsets)) >= 2**53:
        raise ValueError("value table too large for the packed model")
    m[LO:LO + 6], m[INV:INV + 6], m[GMAX:GMAX + 6], m[UPPER:UPPER + 6] = lo, inv, gmax, upper
    m[REF:REF + 4], m[H_OUT], m[ROT:ROT + 9], m[TOL], m[QTOL] = ref, h_out, rot, tol, qtol
    m[NMAX:NMAX + 6], m[PSTR:PSTR + 3], m[FSTR:FSTR + 3] = nmax, p_strides, phi_strides
    m[BOFF:] = block_offsets
    return m


# ----------------------------------------------------------------------------------------------------------
# Building blocks (inlined into the kernels)


@nb.njit(inline="always", **_OPTS)
def _xi_point(px, py, pz, qx, qy, qz, qw, nq, m):  # type: ignore[no-untyped-def]
    """(p, phi) with phi = Log(R_ref^T R), from a position and an xyzw quaternion of norm nq."""
    inv = 1.0 / nq
    x, y, z, w = qx * inv, qy * inv, qz * inv, qw * inv
    rx, ry, rz, rw = m[REF], m[REF + 1], m[REF + 2], m[REF + 3]
    rw_ = rw * w + rx * x + ry * y + rz * z
    rx_ = rw * x - w * rx - ry * z + rz * y
    ry_ = rw * y - w * ry - rz * x + rx * z
    rz_ = rw * z - w * rz - rx * y + ry * x
    if rw_ < 0.0:
        rw_, rx_, ry_, rz_ = -rw_, -rx_, -ry_, -rz_
    s = math.sqrt(rx_ * rx_ + ry_ * ry_ + rz_ * rz_)
    scale = 2.0 / max(rw_, 1e-12) if s < 1e-12 else 2.0 * math.atan2(s, rw_) / s
    return px, py, pz, rx_ * scale, ry_ * scale, rz_ * scale


@nb.njit(inline="always", **_OPTS)
def _row_xi(pos, quat, n, qtol, m):  # type: ignore[no-untyped-def]
    """(usable, xi [6 floats]) of batch row n: usable = all finite and the quaternion norm within qtol of 1.

    An unusable row gets the xi of the identity pose at the origin, so the kernel runs on; the caller
    reports the first such row and the reference check raises for it.
    """
    px, py, pz = pos[n, 0], pos[n, 1], pos[n, 2]
    qx, qy, qz, qw = quat[n, 0], quat[n, 1], quat[n, 2], quat[n, 3]
    nq = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    ok = (math.isfinite(px) & math.isfinite(py) & math.isfinite(pz) & math.isfinite(qx) & math.isfinite(qy)
          & math.isfinite(qz) & math.isfinite(qw)) and abs(nq - 1.0) <= qtol
    if not ok:
        px = py = pz = qx = qy = qz = 0.0
        qw = nq = 1.0
    x0, x1, x2, x3, x4, x5 = _xi_point(px, py, pz, qx, qy, qz, qw, nq, m)
    return ok, x0, x1, x2, x3, x4, x5


@nb.njit(inline="always", **_OPTS)
def _axis(x, k, m):  # type: ignore[no-untyped-def]
    """(inside, cell index, fraction) of coordinate x on axis k."""
    g = (x - m[LO + k]) * m[INV + k]
    inside = (-m[TOL] <= g) & (g <= m[GMAX + k])
    i = int(g) if g > 0.0 else 0
    i = min(i, int(m[NMAX + k]))
    f = min(max(g - i, 0.0), 1.0)
    return inside, i, f


@nb.njit(inline="always", **_OPTS)
def _cell(x0, x1, x2, x3, x4, x5, m):  # type: ignore[no-untyped-def]
    """(inside, 8 base rows (one per position corner), 6 fractions) of grid coordinates xi."""
    o0, i0, f0 = _axis(x0, 0, m)
    o1, i1, f1 = _axis(x1, 1, m)
    o2, i2, f2 = _axis(x2, 2, m)
    o3, i3, f3 = _axis(x3, 3, m)
    o4, i4, f4 = _axis(x4, 4, m)
    o5, i5, f5 = _axis(x5, 5, m)
    inside = o0 & o1 & o2 & o3 & o4 & o5
    if not inside:
        return False, 0, 0, 0, 0, 0, 0, 0, 0, f0, f1, f2, f3, f4, f5
    p0, p1 = int(m[PSTR]), int(m[PSTR + 1])
    pb = BOFF + i0 * p0 + i1 * p1 + i2
    fb = i3 * int(m[FSTR]) + i4 * int(m[FSTR + 1]) + i5
    return (True, int(m[pb]) + fb, int(m[pb + 1]) + fb, int(m[pb + p1]) + fb, int(m[pb + p1 + 1]) + fb,
            int(m[pb + p0]) + fb, int(m[pb + p0 + 1]) + fb, int(m[pb + p0 + p1]) + fb,
            int(m[pb + p0 + p1 + 1]) + fb, f0, f1, f2, f3, f4, f5)


@nb.njit(inline="always", **_OPTS)
def _lerp(a, b, f):  # type: ignore[no-untyped-def]
    return a + f * (b - a)


@nb.njit(inline="always", **_OPTS)
def _blk(t, r, s0, s1, f3, f4, f5):  # type: ignore[no-untyped-def]
    """h over the 8 orientation corners of one block at base row r (strides s0, s1, 1)."""
    v00 = _lerp(np.float64(t[r]), np.float64(t[r + 1]), f5)
    v01 = _lerp(np.float64(t[r + s1]), np.float64(t[r + s1 + 1]), f5)
    v10 = _lerp(np.float64(t[r + s0]), np.float64(t[r + s0 + 1]), f5)
    v11 = _lerp(np.float64(t[r + s0 + s1]), np.float64(t[r + s0 + s1 + 1]), f5)
    return _lerp(_lerp(v00, v01, f4), _lerp(v10, v11, f4), f3)


@nb.njit(inline="always", **_OPTS)
def _h64(t, r0, r1, r2, r3, r4, r5, r6, r7, f0, f1, f2, f3, f4, f5, m):  # type: ignore[no-untyped-def]
    """Multilinear h from the h table t [rows] at the cell given by _cell."""
    s0, s1 = int(m[FSTR]), int(m[FSTR + 1])
    c0 = _lerp(_blk(t, r0, s0, s1, f3, f4, f5), _blk(t, r1, s0, s1, f3, f4, f5), f2)
    c1 = _lerp(_blk(t, r2, s0, s1, f3, f4, f5), _blk(t, r3, s0, s1, f3, f4, f5), f2)
    c2 = _lerp(_blk(t, r4, s0, s1, f3, f4, f5), _blk(t, r5, s0, s1, f3, f4, f5), f2)
    c3 = _lerp(_blk(t, r6, s0, s1, f3, f4, f5), _blk(t, r7, s0, s1, f3, f4, f5), f2)
    return _lerp(_lerp(c0, c1, f1), _lerp(c2, c3, f1), f0)


@nb.njit(inline="always", **_OPTS)
def _row6(v, row, w, a0, a1, a2, a3, a4, a5):  # type: ignore[no-untyped-def]
    return (a0 + w * np.float64(v[row, 1]), a1 + w * np.float64(v[row, 2]), a2 + w * np.float64(v[row, 3]),
            a3 + w * np.float64(v[row, 4]), a4 + w * np.float64(v[row, 5]), a5 + w * np.float64(v[row, 6]))


@nb.njit(inline="always", **_OPTS)
def _blk6(v, r, s0, s1, wp, f3, f4, f5, a0, a1, a2, a3, a4, a5):  # type: ignore[no-untyped-def]
    """Add wp * (dh/dxi over the 8 orientation corners of the block at row r, weighted) to 6 sums."""
    g3, g4, g5 = 1.0 - f3, 1.0 - f4, 1.0 - f5
    a, b, c, d = wp * g3 * g4, wp * g3 * f4, wp * f3 * g4, wp * f3 * f4
    a0, a1, a2, a3, a4, a5 = _row6(v, r, a * g5, a0, a1, a2, a3, a4, a5)
    a0, a1, a2, a3, a4, a5 = _row6(v, r + 1, a * f5, a0, a1, a2, a3, a4, a5)
    a0, a1, a2, a3, a4, a5 = _row6(v, r + s1, b * g5, a0, a1, a2, a3, a4, a5)
    a0, a1, a2, a3, a4, a5 = _row6(v, r + s1 + 1, b * f5, a0, a1, a2, a3, a4, a5)
    a0, a1, a2, a3, a4, a5 = _row6(v, r + s0, c * g5, a0, a1, a2, a3, a4, a5)
    a0, a1, a2, a3, a4, a5 = _row6(v, r + s0 + 1, c * f5, a0, a1, a2, a3, a4, a5)
    a0, a1, a2, a3, a4, a5 = _row6(v, r + s0 + s1, d * g5, a0, a1, a2, a3, a4, a5)
    return _row6(v, r + s0 + s1 + 1, d * f5, a0, a1, a2, a3, a4, a5)


@nb.njit(**_OPTS)  # not inlined: compiled once per table type instead of into every kernel
def _hg64(v, r0, r1, r2, r3, r4, r5, r6, r7, f0, f1, f2, f3, f4, f5, m):  # type: ignore[no-untyped-def]
    """Multilinear (h, dh/dxi) [7 floats] from the table v [rows, 7] at the cell given by _cell.

    h by nested lerps (a constant h, e.g. h_out, stays exact); the gradient as a weighted sum of rows.
    """
    h = _h64(v[:, 0], r0, r1, r2, r3, r4, r5, r6, r7, f0, f1, f2, f3, f4, f5, m)
    s0, s1 = int(m[FSTR]), int(m[FSTR + 1])
    g0, g1, g2 = 1.0 - f0, 1.0 - f1, 1.0 - f2
    a0 = a1 = a2 = a3 = a4 = a5 = 0.0
    a0, a1, a2, a3, a4, a5 = _blk6(v, r0, s0, s1, g0 * g1 * g2, f3, f4, f5, a0, a1, a2, a3, a4, a5)
    a0, a1, a2, a3, a4, a5 = _blk6(v, r1, s0, s1, g0 * g1 * f2, f3, f4, f5, a0, a1, a2, a3, a4, a5)
    a0, a1, a2, a3, a4, a5 = _blk6(v, r2, s0, s1, g0 * f1 * g2, f3, f4, f5, a0, a1, a2, a3, a4, a5)
    a0, a1, a2, a3, a4, a5 = _blk6(v, r3, s0, s1, g0 * f1 * f2, f3, f4, f5, a0, a1, a2, a3, a4, a5)
    a0, a1, a2, a3, a4, a5 = _blk6(v, r4, s0, s1, f0 * g1 * g2, f3, f4, f5, a0, a1, a2, a3, a4, a5)
    a0, a1, a2, a3, a4, a5 = _blk6(v, r5, s0, s1, f0 * g1 * f2, f3, f4, f5, a0, a1, a2, a3, a4, a5)
    a0, a1, a2, a3, a4, a5 = _blk6(v, r6, s0, s1, f0 * f1 * g2, f3, f4, f5, a0, a1, a2, a3, a4, a5)
    a0, a1, a2, a3, a4, a5 = _blk6(v, r7, s0, s1, f0 * f1 * f2, f3, f4, f5, a0, a1, a2, a3, a4, a5)
    return h, a0, a1, a2, a3, a4, a5


@nb.njit(inline="always", **_OPTS)
def _inward(x0, x1, x2, x3, x4, x5, m):  # type: ignore[no-untyped-def]
    """Unit vector in xi from a point outside the grid toward its nearest grid point."""
    d0 = min(max(x0, m[LO]), m[UPPER]) - x0
    d1 = min(max(x1, m[LO + 1]), m[UPPER + 1]) - x1
    d2 = min(max(x2, m[LO + 2]), m[UPPER + 2]) - x2
    d3 = min(max(x3, m[LO + 3]), m[UPPER + 3]) - x3
    d4 = min(max(x4, m[LO + 4]), m[UPPER + 4]) - x4
    d5 = min(max(x5, m[LO + 5]), m[UPPER + 5]) - x5
    nrm = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2 + d3 * d3 + d4 * d4 + d5 * d5)
    return d0 / nrm, d1 / nrm, d2 / nrm, d3 / nrm, d4 / nrm, d5 / nrm


@nb.njit(inline="always", **_OPTS)
def _twist(px, py, pz, gx, gy, gz, m):  # type: ignore[no-untyped-def]
    """R_ref J_l(phi)^-T dh/dphi (3 floats) from phi and dh/dphi."""
    t2 = px * px + py * py + pz * pz
    if t2 < 1e-8:
        d = 1.0 / 12.0 + t2 / 720.0
    else:
        t = math.sqrt(t2)
        d = 1.0 / t2 - 1.0 / (2.0 * t * math.tan(0.5 * t))
    c1x, c1y, c1z = py * gz - pz * gy, pz * gx - px * gz, px * gy - py * gx
    c2x, c2y, c2z = py * c1z - pz * c1y, pz * c1x - px * c1z, px * c1y - py * c1x
    ax, ay, az = gx + 0.5 * c1x + d * c2x, gy + 0.5 * c1y + d * c2y, gz + 0.5 * c1z + d * c2z
    return (m[ROT] * ax + m[ROT + 1] * ay + m[ROT + 2] * az,
            m[ROT + 3] * ax + m[ROT + 4] * ay + m[ROT + 5] * az,
            m[ROT + 6] * ax + m[ROT + 7] * ay + m[ROT + 8] * az)


@nb.njit(inline="always", **_OPTS)
def _h_grad_xi(x0, x1, x2, x3, x4, x5, m, v):  # type: ignore[no-untyped-def]
    """(outside, h, twist gradient [6 floats]) at grid coordinates xi."""
    ins, r0, r1, r2, r3, r4, r5, r6, r7, f0, f1, f2, f3, f4, f5 = _cell(x0, x1, x2, x3, x4, x5, m)
    if ins:
        h, a0, a1, a2, a3, a4, a5 = _hg64(v, r0, r1, r2, r3, r4, r5, r6, r7, f0, f1, f2, f3, f4, f5, m)
    else:
        h = m[H_OUT]
        a0, a1, a2, a3, a4, a5 = _inward(x0, x1, x2, x3, x4, x5, m)
    w0, w1, w2 = _twist(x3, x4, x5, a3, a4, a5, m)
    return not ins, h, a0, a1, a2, w0, w1, w2


# ----------------------------------------------------------------------------------------------------------
# Batches


@nb.njit(parallel=True, **_OPTS)
def h_poses(pos, quat, qtol, m, hv, out):  # type: ignore[no-untyped-def]
    """h at poses pos [N, 3], quat [N, 4] into out [N]; returns the first bad row (see _row_xi) or -1."""
    n_rows = pos.shape[0]
    first = n_rows
    for t in nb.prange((n_rows + _TILE - 1) // _TILE):
        s = t * _TILE
        e = min(s + _TILE, n_rows)
        xi = np.empty((_TILE, 6))
        for n in range(s, e):
            ok, x0, x1, x2, x3, x4, x5 = _row_xi(pos, quat, n, qtol, m)
            if not ok:
                first = min(first, n)
            j = n - s
            xi[j, 0], xi[j, 1], xi[j, 2], xi[j, 3], xi[j, 4], xi[j, 5] = x0, x1, x2, x3, x4, x5
        for n in range(s, e):
            j = n - s
            ins, r0, r1, r2, r3, r4, r5, r6, r7, f0, f1, f2, f3, f4, f5 = _cell(
                xi[j, 0], xi[j, 1], xi[j, 2], xi[j, 3], xi[j, 4], xi[j, 5], m)
            out[n] = _h64(hv, r0, r1, r2, r3, r4, r5, r6, r7, f0, f1, f2, f3, f4, f5, m) if ins else m[H_OUT]
    return first if first < n_rows else -1


@nb.njit(parallel=True, **_OPTS)
def h_grad_poses(pos, quat, qtol, m, v, out):  # type: ignore[no-untyped-def]
    """(h, twist gradient) at poses pos [N, 3], quat [N, 4] into out [N, 7]; returns the first bad row or -1."""
    n_rows = pos.shape[0]
    first = n_rows
    s0, s1 = int(m[FSTR]), int(m[FSTR + 1])
    for t in nb.prange((n_rows + _TILE - 1) // _TILE):
        s = t * _TILE
        e = min(s + _TILE, n_rows)
        xi = np.empty((_TILE, 6))
        fr = np.empty((_TILE, 6))
        rb = np.empty((_TILE, 8), dtype=np.int64)
        ins = np.empty(_TILE, dtype=np.bool_)
        for n in range(s, e):
            ok, x0, x1, x2, x3, x4, x5 = _row_xi(pos, quat, n, qtol, m)
            if not ok:
                first = min(first, n)
            j = n - s
            xi[j, 0], xi[j, 1], xi[j, 2], xi[j, 3], xi[j, 4], xi[j, 5] = x0, x1, x2, x3, x4, x5
            c = _cell(x0, x1, x2, x3, x4, x5, m)
            ins[j] = c[0]
            rb[j, 0], rb[j, 1], rb[j, 2], rb[j, 3], rb[j, 4], rb[j, 5], rb[j, 6], rb[j, 7] = c[1:9]
            fr[j, 0], fr[j, 1], fr[j, 2], fr[j, 3], fr[j, 4], fr[j, 5] = c[9:15]
        touch = 0.0  # load the first and last row of each corner pair: the arithmetic below then hits cache
        for j in range(e - s):
            if ins[j]:
                for k in range(8):
                    r = rb[j, k]
                    touch += (v[r, 0] + v[r + 1, 6] + v[r + s1, 0] + v[r + s1 + 1, 6] + v[r + s0, 0]
                              + v[r + s0 + 1, 6] + v[r + s0 + s1, 0] + v[r + s0 + s1 + 1, 6])
        if not math.isfinite(touch):
            touch = 0.0
        xi[0, 0] += 0.0 * touch  # keeps the loads; adds exactly 0
        for n in range(s, e):
            j = n - s
            x0, x1, x2, x3, x4, x5 = xi[j, 0], xi[j, 1], xi[j, 2], xi[j, 3], xi[j, 4], xi[j, 5]
            if ins[j]:
                h, a0, a1, a2, a3, a4, a5 = _hg64(v, rb[j, 0], rb[j, 1], rb[j, 2], rb[j, 3], rb[j, 4], rb[j, 5],
                                                  rb[j, 6], rb[j, 7], fr[j, 0], fr[j, 1], fr[j, 2], fr[j, 3],
                                                  fr[j, 4], fr[j, 5], m)
            else:
                h = m[H_OUT]
                a0, a1, a2, a3, a4, a5 = _inward(x0, x1, x2, x3, x4, x5, m)
            w0, w1, w2 = _twist(x3, x4, x5, a3, a4, a5, m)
            out[n, 0], out[n, 1], out[n, 2], out[n, 3], out[n, 4], out[n, 5], out[n, 6] = h, a0, a1, a2, w0, w1, w2
    return first if first < n_rows else -1


@nb.njit(parallel=True, **_OPTS)
def h_xis(xi, m, hv, out):  # type: ignore[no-untyped-def]
    """h at grid coordinates xi [N, 6] into out [N]; returns the first row with a non-finite value or -1."""
    n_rows = xi.shape[0]
    first = n_rows
    for n in nb.prange(n_rows):
        x0, x1, x2, x3, x4, x5 = xi[n, 0], xi[n, 1], xi[n, 2], xi[n, 3], xi[n, 4], xi[n, 5]
        if not (math.isfinite(x0) & math.isfinite(x1) & math.isfinite(x2) & math.isfinite(x3) & math.isfinite(x4)
                & math.isfinite(x5)):
            first = min(first, n)
            x0 = x1 = x2 = x3 = x4 = x5 = 0.0
        ins, r0, r1, r2, r3, r4, r5, r6, r7, f0, f1, f2, f3, f4, f5 = _cell(x0, x1, x2, x3, x4, x5, m)
        out[n] = _h64(hv, r0, r1, r2, r3, r4, r5, r6, r7, f0, f1, f2, f3, f4, f5, m) if ins else m[H_OUT]
    return first if first < n_rows else -1


# ----------------------------------------------------------------------------------------------------------
# Single poses: explicit signatures (any-stride float64 inputs; float32 or float64 tables)

_V1 = types.Array(types.float64, 1, "A")
_M = types.Array(types.float64, 1, "C")
_O = types.Array(types.float64, 1, "C")


@nb.njit(inline="always", **_OPTS)
def _one_pose(pos, quat, m):  # type: ignore[no-untyped-def]
    """(ok, xi [6 floats]) of a single pose, checked as runtime._floats / runtime._quat check it."""
    if pos.shape[0] != 3 or quat.shape[0] != 4:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    px, py, pz = pos[0], pos[1], pos[2]
    qx, qy, qz, qw = quat[0], quat[1], quat[2], quat[3]
    nq = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    # finite sums, as the reference checks (this also rejects finite values whose sum overflows)
    if not (math.isfinite(px + py + pz) and math.isfinite(qx + qy + qz + qw) and abs(nq - 1.0) <= m[QTOL]):
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    x0, x1, x2, x3, x4, x5 = _xi_point(px, py, pz, qx, qy, qz, qw, nq, m)
    return True, x0, x1, x2, x3, x4, x5


def h_one(pos, quat, m, hv):  # type: ignore[no-untyped-def]
    """h at one pose (pos [3], quat [4]); NaN if the pose fails the checks (the caller raises)."""
    ok, x0, x1, x2, x3, x4, x5 = _one_pose(pos, quat, m)
    if not ok:
        return np.nan
    ins, r0, r1, r2, r3, r4, r5, r6, r7, f0, f1, f2, f3, f4, f5 = _cell(x0, x1, x2, x3, x4, x5, m)
    return _h64(hv, r0, r1, r2, r3, r4, r5, r6, r7, f0, f1, f2, f3, f4, f5, m) if ins else m[H_OUT]


def h_grad_one(pos, quat, m, v, out):  # type: ignore[no-untyped-def]
    """out[0] = h, out[1:7] = twist gradient at one pose; returns 1 outside the grid, 0 inside, -1 bad pose."""
    ok, x0, x1, x2, x3, x4, x5 = _one_pose(pos, quat, m)
    if not ok:
        return -1
    outside, out[0], out[1], out[2], out[3], out[4], out[5], out[6] = _h_grad_xi(x0, x1, x2, x3, x4, x5, m, v)
    return 1 if outside else 0


@nb.njit(inline="always", **_OPTS)
def _finish(code, outside, un, out):  # type: ignore[no-untyped-def]
    """Status code (0 ok, 1 intervened, 2 infeasible, 3 no_gradient, 4 outside) + 8 if u != u_nominal."""
    if outside and code <= 1:
        code = 4
    for i in range(6):
        if out[7 + i] != un[i]:
            return code + 8
    return code


def filter_one(pos, quat, un, rate, m, v, out):  # type: ignore[no-untyped-def]
    """The unbounded, unweighted filter at one pose, mirroring qp.solve_cbf_qp_lists without bounds.

    ``rate`` is alpha (twist) or alpha * dt (delta pose): the constraint is grad^T u >= -rate * h.
    out [14]: out[0] = h, out[1:7] = grad (twist coordinates), out[7:13] = u, out[13] = multiplier.
    Returns the status code of :func:`_finish`, or -1 if the pose or u_nominal [6] fails the checks.
    """
    if un.shape[0] != 6 or not math.isfinite(un[0] + un[1] + un[2] + un[3] + un[4] + un[5]):
        return -1
    ok, x0, x1, x2, x3, x4, x5 = _one_pose(pos, quat, m)
    if not ok:
        return -1
    outside, h, g0, g1, g2, g3, g4, g5 = _h_grad_xi(x0, x1, x2, x3, x4, x5, m, v)
    out[0], out[1], out[2], out[3], out[4], out[5], out[6] = h, g0, g1, g2, g3, g4, g5
    u0, u1, u2, u3, u4, u5 = un[0], un[1], un[2], un[3], un[4], un[5]
    out[7], out[8], out[9], out[10], out[11], out[12] = u0, u1, u2, u3, u4, u5
    out[13] = 0.0
    b = -rate * h
    c0 = g0 * u0 + g1 * u1 + g2 * u2 + g3 * u3 + g4 * u4 + g5 * u5
    if c0 >= b:
        return _finish(0, outside, un, out)
    gs = g0 * g0 + g1 * g1 + g2 * g2 + g3 * g3 + g4 * g4 + g5 * g5
    if gs != 0.0:
        lam = (b - c0) / gs
        v0, v1, v2, v3, v4, v5 = u0 + lam * g0, u1 + lam * g1, u2 + lam * g2, u3 + lam * g3, u4 + lam * g4, u5 + lam * g5
        if math.isfinite(v0 + v1 + v2 + v3 + v4 + v5):
            out[7], out[8], out[9], out[10], out[11], out[12] = v0, v1, v2, v3, v4, v5
            out[13] = lam
            return _finish(1, outside, un, out)
    for i in range(6):  # no usable gradient: stop
        out[7 + i] = 0.0
    return _finish(3, outside, un, out)


@nb.njit(**_OPTS)
def _qp_box(un, g, b, w, lo, hi, u):  # type: ignore[no-untyped-def]
    """qp.solve_cbf_qp_lists with bounds, compiled: writes u [6], returns (multiplier, status code).

    Status codes: 0 inactive, 1 active, 2 infeasible, 3 no_gradient.
    """
    n = un.shape[0]
    s = np.empty(n)
    gs = 0.0
    c0 = 0.0
    same = True
    for i in range(n):
        s[i] = g[i] / w[i]
        gs += g[i] * s[i]
        x = un[i]
        u[i] = lo[i] if x < lo[i] else (hi[i] if x > hi[i] else x)
        same = same and u[i] == x
        c0 += g[i] * u[i]
    if c0 >= b:
        return 0.0, 0
    if gs == 0.0:
        return 0.0, 3
    if same:  # the unbounded step from an in-box nominal may stay in the box
        lam = (b - c0) / gs
        inside = True
        for i in range(n):
            x = un[i] + lam * s[i]
            inside = inside and lo[i] <= x <= hi[i]
        if inside:
            for i in range(n):
                u[i] = un[i] + lam * s[i]
            return lam, 1
    c_max = 0.0
    for i in range(n):
        if g[i] != 0.0:
            c_max += g[i] * (hi[i] if g[i] > 0 else lo[i])
    if not c_max >= b:
        for i in range(n):
            if g[i] > 0:
                u[i] = hi[i]
            elif g[i] < 0:
                u[i] = lo[i]
        return math.inf, 2
    bps = np.empty(2 * n + 1)
    k = 0
    bps[k] = 0.0
    k += 1
    for i in range(n):
        if s[i] != 0.0:
            for bound in (lo[i], hi[i]):
                if math.isfinite(bound):
                    t = (bound - un[i]) / s[i]
                    if 0.0 < t < math.inf:
                        bps[k] = t
                        k += 1
    grid_sorted = np.sort(bps[:k])
    grid = np.empty(k)
    m = 0
    for j in range(k):  # drop duplicates
        if m == 0 or grid_sorted[j] != grid[m - 1]:
            grid[m] = grid_sorted[j]
            m += 1
    k_lo, k_hi = 0, m
    phi_lo, phi_hi = c0, math.inf
    while k_hi - k_lo > 1:
        mid = (k_lo + k_hi) // 2
        v = 0.0
        for i in range(n):
            x = un[i] + grid[mid] * s[i]
            v += g[i] * (lo[i] if x < lo[i] else (hi[i] if x > hi[i] else x))
        if v >= b:
            k_hi, phi_hi = mid, v
        else:
            k_lo, phi_lo = mid, v
    lam0 = grid[k_lo]
    if k_hi < m:
        lam1 = grid[k_hi]
        lam = lam0 + (b - phi_lo) * (lam1 - lam0) / (phi_hi - phi_lo)
        lam = min(max(lam, lam0), lam1)
    else:
        lam_t = 2.0 * lam0 + 1.0
        slope = 0.0
        for i in range(n):
            x = un[i] + lam_t * s[i]
            if lo[i] < x < hi[i]:
                slope += g[i] * s[i]
        if slope <= 0.0:
            for i in range(n):
                if g[i] > 0:
                    u[i] = hi[i]
                elif g[i] < 0:
                    u[i] = lo[i]
            return math.inf, 1
        lam = lam0 + (b - phi_lo) / slope
    total = 0.0
    for i in range(n):
        x = un[i] + lam * s[i]
        total += x
    if not math.isfinite(total):
        for i in range(n):
            x = un[i]
            u[i] = lo[i] if x < lo[i] else (hi[i] if x > hi[i] else x)
        return 0.0, 3
    for i in range(n):
        x = un[i] + lam * s[i]
        u[i] = lo[i] if x < lo[i] else (hi[i] if x > hi[i] else x)
    return lam, 1


def filter_box(pos, quat, un, box, rate, m, v, out):  # type: ignore[no-untyped-def]
    """The filter with weights and bounds at one pose; box [3, 6] = (weights, u_min, u_max).

    out as in :func:`filter_one`. Returns the status code of :func:`_finish`, -1 if the pose or
    u_nominal fails the checks, -2 if the weights or bounds do (nothing computed).
    """
    if un.shape[0] != 6 or not math.isfinite(un[0] + un[1] + un[2] + un[3] + un[4] + un[5]):
        return -1
    for i in range(6):
        w, lo, hi = box[0, i], box[1, i], box[2, i]
        if not (math.isfinite(w) and w > 0.0) or not (lo <= hi) or lo == math.inf or hi == -math.inf:
            return -2
    ok, x0, x1, x2, x3, x4, x5 = _one_pose(pos, quat, m)
    if not ok:
        return -1
    outside, out[0], out[1], out[2], out[3], out[4], out[5], out[6] = _h_grad_xi(x0, x1, x2, x3, x4, x5, m, v)
    lam, code = _qp_box(un, out[1:7], -rate * out[0], box[0], box[1], box[2], out[7:13])
    out[13] = lam
    if code == 3:  # no usable gradient: stop, within the bounds
        for i in range(6):
            out[7 + i] = min(max(0.0, box[1, i]), box[2, i])
    return _finish(code, outside, un, out)


_BOX = types.Array(types.float64, 2, "C")
_SINGLE: dict[str, object] = {}


class SingleKernels:
    """The single-pose kernels compiled for one value-table dtype (explicit signatures, numba-cached)."""

    def __init__(self, dtype: np.dtype) -> None:
        f = types.float32 if dtype == np.float32 else types.float64
        ht, vt = types.Array(f, 1, "C"), types.Array(f, 2, "C")
        self.h_one = nb.njit([types.float64(_V1, _V1, _M, ht)], **_OPTS)(h_one)
        self.h_grad_one = nb.njit([types.int64(_V1, _V1, _M, vt, _O)], **_OPTS)(h_grad_one)
        self.filter_one = nb.njit([types.int64(_V1, _V1, _V1, types.float64, _M, vt, _O)], **_OPTS)(filter_one)
        self.filter_box = nb.njit([types.int64(_V1, _V1, _V1, _BOX, types.float64, _M, vt, _O)], **_OPTS)(filter_box)


def single_kernels(dtype: np.dtype) -> SingleKernels:
    """:class:`SingleKernels` for a float32 or float64 table, compiled (or loaded from cache) on first use."""
    key = np.dtype(dtype).name
    if key not in _SINGLE:
        _SINGLE[key] = SingleKernels(np.dtype(dtype))
    return _SINGLE[key]  # type: ignore[return-value]
