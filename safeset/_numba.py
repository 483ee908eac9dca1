"""Optional compiled kernels (numba) for the runtime; the numpy code in :mod:`safeset.runtime` is the reference.

Imported only when numba is installed (``pip install safeset[fast]``) and the numba backend is chosen;
tests check every kernel against the numpy path. The kernels read the same packed model as the
numpy path: ``cfg`` (float64) and ``ints`` (int64) hold the grid scalars (layout below), ``boff`` the
row offset of each position node's orientation block, ``values`` the [rows, 7] (h, dh/dxi) table and
``hvals`` its h column, contiguous (h-only queries touch 7x less memory).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

# cfg layout
LO, INV, GMAX, UPPER, REF, H_OUT, ROT, TOL, CFG_SIZE = 0, 6, 12, 18, 24, 28, 29, 38, 39
# ints layout
NMAX, PSTR, FSTR, POFF, FOFF, INTS_SIZE = 0, 6, 9, 12, 20, 28


@nb.njit(cache=True, nogil=True)
def _xi_point(px, py, pz, qx, qy, qz, qw, cfg):  # type: ignore[no-untyped-def]
    """(p, phi) with phi = Log(R_ref^T R), from a position and a (normalized here) xyzw quaternion."""
    n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    x, y, z, w = qx / n, qy / n, qz / n, qw / n
    rx, ry, rz, rw = cfg[REF], cfg[REF + 1], cfg[REF + 2], cfg[REF + 3]
    rw_ = rw * w + rx * x + ry * y + rz * z
    rx_ = rw * x - w * rx - ry * z + rz * y
    ry_ = rw * y - w * ry - rz * x + rx * z
    rz_ = rw * z - w * rz - rx * y + ry * x
    if rw_ < 0.0:
        rw_, rx_, ry_, rz_ = -rw_, -rx_, -ry_, -rz_
    s = math.sqrt(rx_ * rx_ + ry_ * ry_ + rz_ * rz_)
    scale = 2.0 / max(rw_, 1e-12) if s < 1e-12 else 2.0 * math.atan2(s, rw_) / s
    return px, py, pz, rx_ * scale, ry_ * scale, rz_ * scale


@nb.njit(cache=True, nogil=True)
def _axis(x, k, cfg, ints):  # type: ignore[no-untyped-def]
    """(inside, cell index, fraction) of coordinate x on axis k."""
    g = (x - cfg[LO + k]) * cfg[INV + k]
    if not (-cfg[TOL] <= g <= cfg[GMAX + k]):
        return False, 0, 0.0
    i = int(g) if g > 0.0 else 0
    if i > ints[NMAX + k]:
        i = ints[NMAX + k]
    f = g - i
    return True, i, (0.0 if f < 0.0 else (1.0 if f > 1.0 else f))


@nb.njit(cache=True, nogil=True)
def _interp(x0, x1, x2, x3, x4, x5, with_grad, cfg, ints, boff, values, hvals):  # type: ignore[no-untyped-def]
    """(outside, h, dh/dxi [6 floats]) at xi; the gradient is zeros unless with_grad."""
    o0, i0, f0 = _axis(x0, 0, cfg, ints)
    o1, i1, f1 = _axis(x1, 1, cfg, ints)
    o2, i2, f2 = _axis(x2, 2, cfg, ints)
    o3, i3, f3 = _axis(x3, 3, cfg, ints)
    o4, i4, f4 = _axis(x4, 4, cfg, ints)
    o5, i5, f5 = _axis(x5, 5, cfg, ints)
    if not (o0 and o1 and o2 and o3 and o4 and o5):
        if not with_grad:
            return True, cfg[H_OUT], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        d0 = min(max(x0, cfg[LO]), cfg[UPPER]) - x0
        d1 = min(max(x1, cfg[LO + 1]), cfg[UPPER + 1]) - x1
        d2 = min(max(x2, cfg[LO + 2]), cfg[UPPER + 2]) - x2
        d3 = min(max(x3, cfg[LO + 3]), cfg[UPPER + 3]) - x3
        d4 = min(max(x4, cfg[LO + 4]), cfg[UPPER + 4]) - x4
        d5 = min(max(x5, cfg[LO + 5]), cfg[UPPER + 5]) - x5
        nrm = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2 + d3 * d3 + d4 * d4 + d5 * d5)
        return True, cfg[H_OUT], d0 / nrm, d1 / nrm, d2 / nrm, d3 / nrm, d4 / nrm, d5 / nrm
    pb = i0 * ints[PSTR] + i1 * ints[PSTR + 1] + i2
    fb = i3 * ints[FSTR] + i4 * ints[FSTR + 1] + i5
    g0, g1, g2, g3, g4, g5 = 1.0 - f0, 1.0 - f1, 1.0 - f2, 1.0 - f3, 1.0 - f4, 1.0 - f5
    a, b, c, d = g0 * g1, g0 * f1, f0 * g1, f0 * f1
    wp = (a * g2, a * f2, b * g2, b * f2, c * g2, c * f2, d * g2, d * f2)
    a, b, c, d = g3 * g4, g3 * f4, f3 * g4, f3 * f4
    wf = (a * g5, a * f5, b * g5, b * f5, c * g5, c * f5, d * g5, d * f5)
    fo = (ints[FOFF], ints[FOFF + 1], ints[FOFF + 2], ints[FOFF + 3], ints[FOFF + 4], ints[FOFF + 5],
          ints[FOFF + 6], ints[FOFF + 7])
    h = a0 = a1 = a2 = a3 = a4 = a5 = 0.0
    for cp in range(8):
        base = boff[pb + ints[POFF + cp]] + fb
        w_p = wp[cp]
        if with_grad:
            for cf in range(8):
                w = w_p * wf[cf]
                r = values[base + fo[cf]]
                h += w * r[0]
                a0 += w * r[1]
                a1 += w * r[2]
                a2 += w * r[3]
                a3 += w * r[4]
                a4 += w * r[5]
                a5 += w * r[6]
        else:
            acc = 0.0
            for cf in range(8):
                acc += wf[cf] * hvals[base + fo[cf]]
            h += w_p * acc
    return False, h, a0, a1, a2, a3, a4, a5


@nb.njit(cache=True, nogil=True)
def _twist(px, py, pz, gx, gy, gz, cfg):  # type: ignore[no-untyped-def]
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
    return (cfg[ROT] * ax + cfg[ROT + 1] * ay + cfg[ROT + 2] * az,
            cfg[ROT + 3] * ax + cfg[ROT + 4] * ay + cfg[ROT + 5] * az,
            cfg[ROT + 6] * ax + cfg[ROT + 7] * ay + cfg[ROT + 8] * az)


@nb.njit(cache=True, nogil=True)
def _pose(px, py, pz, qx, qy, qz, qw, with_grad, cfg, ints, boff, values, hvals, out):  # type: ignore[no-untyped-def]
    x0, x1, x2, x3, x4, x5 = _xi_point(px, py, pz, qx, qy, qz, qw, cfg)
    outside, h, g0, g1, g2, g3, g4, g5 = _interp(x0, x1, x2, x3, x4, x5, with_grad, cfg, ints, boff, values, hvals)
    out[0] = h
    if with_grad:
        w0, w1, w2 = _twist(x3, x4, x5, g3, g4, g5, cfg)
        out[1], out[2], out[3], out[4], out[5], out[6] = g0, g1, g2, w0, w1, w2
    return outside


@nb.njit(cache=True, nogil=True)
def pose_one(px, py, pz, qx, qy, qz, qw, with_grad, cfg, ints, boff, values, hvals, out):  # type: ignore[no-untyped-def]
    """One pose: out[0] = h, out[1:7] = gradient in twist coordinates (with_grad), out[7] = outside."""
    outside = _pose(px, py, pz, qx, qy, qz, qw, with_grad, cfg, ints, boff, values, hvals, out)
    out[7] = 1.0 if outside else 0.0


@nb.njit(cache=True, nogil=True, parallel=True)
def poses(pos, quat, with_grad, cfg, ints, boff, values, hvals, out):  # type: ignore[no-untyped-def]
    """Poses pos [N, 3], quat [N, 4]: out [N, 7] = (h, twist gradient) or out [N, 1] = h."""
    for n in nb.prange(pos.shape[0]):
        _pose(pos[n, 0], pos[n, 1], pos[n, 2], quat[n, 0], quat[n, 1], quat[n, 2], quat[n, 3], with_grad,
              cfg, ints, boff, values, hvals, out[n])


@nb.njit(cache=True, nogil=True, parallel=True)
def xis(xi, with_grad, cfg, ints, boff, values, hvals, out):  # type: ignore[no-untyped-def]
    """Grid coordinates xi [N, 6]: out [N, 7] = (h, dh/dxi) or out [N, 1] = h."""
    for n in nb.prange(xi.shape[0]):
        outside, h, g0, g1, g2, g3, g4, g5 = _interp(xi[n, 0], xi[n, 1], xi[n, 2], xi[n, 3], xi[n, 4], xi[n, 5],
                                                     with_grad, cfg, ints, boff, values, hvals)
        out[n, 0] = h
        if with_grad:
            out[n, 1], out[n, 2], out[n, 3], out[n, 4], out[n, 5], out[n, 6] = g0, g1, g2, g3, g4, g5


@nb.njit(cache=True, nogil=True)
def first_bad_pose(pos, quat, tol):  # type: ignore[no-untyped-def]
    """Index of the first row with a non-finite value or a quaternion norm off 1 by more than tol, or -1."""
    for n in range(pos.shape[0]):
        ok = True
        for k in range(3):
            ok = ok and math.isfinite(pos[n, k])
        s = 0.0
        for k in range(4):
            ok = ok and math.isfinite(quat[n, k])
            s += quat[n, k] * quat[n, k]
        if not ok or abs(math.sqrt(s) - 1.0) > tol:
            return n
    return -1


@nb.njit(cache=True, nogil=True)
def first_bad_row(x):  # type: ignore[no-untyped-def]
    """Index of the first row of x [N, k] with a non-finite value, or -1."""
    for n in range(x.shape[0]):
        for k in range(x.shape[1]):
            if not math.isfinite(x[n, k]):
                return n
    return -1


@nb.njit(cache=True, nogil=True)
def filter_one(px, py, pz, qx, qy, qz, qw, u0, u1, u2, u3, u4, u5, rate, cfg, ints, boff, values,  # type: ignore[no-untyped-def]
               hvals, out):
    """The unbounded, unweighted filter at one pose, mirroring qp.solve_cbf_qp_lists without bounds.

    ``rate`` is alpha (twist) or alpha * dt (delta pose): the constraint is grad^T u >= -rate * h.
    out[0] = h, out[1:7] = grad (twist coordinates), out[7:13] = u, out[13] = multiplier,
    out[14] = status (0 inactive, 1 active, 3 no_gradient), out[15] = outside.
    """
    outside = _pose(px, py, pz, qx, qy, qz, qw, True, cfg, ints, boff, values, hvals, out)
    out[15] = 1.0 if outside else 0.0
    g0, g1, g2, g3, g4, g5 = out[1], out[2], out[3], out[4], out[5], out[6]
    b = -rate * out[0]
    c0 = g0 * u0 + g1 * u1 + g2 * u2 + g3 * u3 + g4 * u4 + g5 * u5
    out[7], out[8], out[9], out[10], out[11], out[12] = u0, u1, u2, u3, u4, u5
    out[13] = 0.0
    if c0 >= b:
        out[14] = 0.0
        return
    gs = g0 * g0 + g1 * g1 + g2 * g2 + g3 * g3 + g4 * g4 + g5 * g5
    if gs == 0.0:
        out[14] = 3.0
        return
    lam = (b - c0) / gs
    v0, v1, v2, v3, v4, v5 = u0 + lam * g0, u1 + lam * g1, u2 + lam * g2, u3 + lam * g3, u4 + lam * g4, u5 + lam * g5
    if not math.isfinite(v0 + v1 + v2 + v3 + v4 + v5):
        out[14] = 3.0
        return
    out[7], out[8], out[9], out[10], out[11], out[12] = v0, v1, v2, v3, v4, v5
    out[13] = lam
    out[14] = 1.0


@nb.njit(cache=True, nogil=True)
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


@nb.njit(cache=True, nogil=True)
def filter_box(px, py, pz, qx, qy, qz, qw, qp_in, rate, cfg, ints, boff, values, hvals, out):  # type: ignore[no-untyped-def]
    """The filter with weights and bounds at one pose; qp_in [4, 6] = (u_nominal, weights, u_min, u_max).

    out as in :func:`filter_one` (status 2 = infeasible, 4 = invalid weights or bounds: nothing computed).
    """
    for i in range(6):
        w, lo, hi = qp_in[1, i], qp_in[2, i], qp_in[3, i]
        if not (math.isfinite(w) and w > 0.0) or not (lo <= hi) or lo == math.inf or hi == -math.inf:
            out[14] = 4.0
            return
    outside = _pose(px, py, pz, qx, qy, qz, qw, True, cfg, ints, boff, values, hvals, out)
    out[15] = 1.0 if outside else 0.0
    lam, code = _qp_box(qp_in[0], out[1:7], -rate * out[0], qp_in[1], qp_in[2], qp_in[3], out[7:13])
    out[13] = lam
    out[14] = float(code)
