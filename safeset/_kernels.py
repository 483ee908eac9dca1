"""The runtime's arithmetic, written once and run three ways.

Every function here uses only arithmetic, comparisons, ``&``/``|``, the helpers below (``where``,
``fmin``, ``sqrt``, ...) and indexing of flat buffers, so the same source runs

- on Python floats (the reference single-pose path of :mod:`safeset.runtime`),
- on numpy arrays of N values (the vectorized batch path and :mod:`safeset.geometry`: every "scalar"
  is then a column [N], and ``where`` is ``np.where``), and
- compiled by numba (:mod:`safeset._numba` registers these functions with ``register_jitable`` and gives
  the helpers scalar overloads), for the fast single-pose and parallel batch kernels.

Branches on data are written as ``where(c, a, b)`` (both sides are computed, so every division guards
its denominator: Python floats raise on a division by zero); Python ``if`` appears only on flags that
are plain booleans in every mode (``grad``), on model constants (the lens id: one float for all rows, so
a pinhole never pays for the distortion and keeps its own arithmetic), or inside single-pose code (the QP
and the filter, which are never vectorized). Integers live in the float64 ``model`` array (exact below
2**53), so a compiled call passes one array for all the grid, camera and constraint scalars; the layout is
the constants below (see :func:`pack_model`).

Model of h (DESIGN.md corrections 1, 6-8)::

    h(pose) = min(FOV(pose) * rho(xi) - tau, kappa * m_low(pose))   on the grid and the support
            = h_out                                                 elsewhere
    (minus a margin, 0 unless the runtime shrinks S: SafeSet.with_margin)

FOV and m_low are computed in closed form at the pose (the same formulas as the pipeline's scorer), rho
(RECOG x goal-not-occluded) is interpolated multilinearly from the 64 corners of the grid cell. A pose is
on the support when its nearest node (the corner with the largest interpolation weight) is a support
node. The gradient is the exact derivative of that function in twist coordinates.
"""

from __future__ import annotations

import math

import numpy as np

# ----------------------------------------------------------------------------------------------------------
# Model layout (float64 array, see pack_model)

LO, INV, NMAX, GMAX, UPPER, STR, OFF = 0, 6, 12, 18, 24, 30, 36  # 6 each, OFF: 64 corner offsets
REF = 100  # [4] R_ref as an xyzw quaternion
RREF = 104  # [9] R_ref row-major
H_OUT, TAU, KAPPA = 113, 114, 115
GOAL = 116  # [3] goal position (world)
KCAM = 119  # [9] intrinsics row-major
WIDTH, HEIGHT, SIGMA = 128, 129, 130
ECR = 131  # [9] eef_from_cam rotation, row-major
ECT = 140  # [3] eef_from_cam translation
DMIN, DMAX, ZMIN, THMAX, TSCALE, NEAR = 143, 144, 145, 146, 147, 148
TOL, QTOL = 149, 150  # grid-boundary tolerance (cells), quaternion-norm tolerance
RSV, RSW = 151, 152  # recovery speed: linear (m/s), angular (rad/s)
LENS = 153  # [NLENS] the lens (see lens_xy): model id, 8 distortion coefficients, max_radius
MARGIN = 163  # the level the runtime subtracts from h (SafeSet.with_margin): S shrunk to {h >= margin}
NMODEL = 164

NLENS = 10  # a lens block: id (LENS_IDS), k1, k2, p1, p2, k3, k4, k5, k6 (opencv) or k1..k4 (fisheye), max_radius
LENS_IDS = {"pinhole": 0, "opencv": 1, "fisheye": 2}  # model name -> the id stored in a lens block
PINHOLE_LENS = (0.0,) * (NLENS - 1) + (math.inf,)

NWORK = 7 * 64  # work buffer of one interpolation: 64 corner values + 6 rows of 64 partial derivatives
BISECT = 12  # bisection steps of the back-off (the last certified fraction is within 2**-12 of the best)
NQP = 2 * 6 + 1  # breakpoints of the 6-D box QP (+ 0)

# Table rows (t [3, n_nodes]: each quantity contiguous over the nodes, so a query's 64 corners share cache lines)
RHO, SDIST, SUPPORT = 0, 1, 2

# Filter status codes (the order of runtime.FilterStatus); bit 4 of the returned code: u != u_nominal
OK, INTERVENED, BACKOFF, RECOVERING, OUTSIDE, NO_GRADIENT, INFEASIBLE = 0, 1, 2, 3, 4, 5, 6

_DEG = 180.0 / math.pi


# ----------------------------------------------------------------------------------------------------------
# Helpers: Python floats or numpy arrays here; numba gives each a scalar overload (safeset._numba).


def where(c, a, b):  # type: ignore[no-untyped-def]
    if c is True:
        return a
    if c is False:
        return b
    return np.where(c, a, b)


def fmin(a, b):  # type: ignore[no-untyped-def]
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.minimum(a, b)
    return a if a <= b else b


def fmax(a, b):  # type: ignore[no-untyped-def]
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.maximum(a, b)
    return a if a >= b else b


def sqrt(x):  # type: ignore[no-untyped-def]
    return np.sqrt(x) if isinstance(x, np.ndarray) else math.sqrt(x)


def exp(x):  # type: ignore[no-untyped-def]
    return np.exp(x) if isinstance(x, np.ndarray) else math.exp(x)


def sin(x):  # type: ignore[no-untyped-def]
    return np.sin(x) if isinstance(x, np.ndarray) else math.sin(x)


def cos(x):  # type: ignore[no-untyped-def]
    return np.cos(x) if isinstance(x, np.ndarray) else math.cos(x)


def tan(x):  # type: ignore[no-untyped-def]
    return np.tan(x) if isinstance(x, np.ndarray) else math.tan(x)


def atan(x):  # type: ignore[no-untyped-def]
    return np.arctan(x) if isinstance(x, np.ndarray) else math.atan(x)


def acos(x):  # type: ignore[no-untyped-def]
    return np.arccos(x) if isinstance(x, np.ndarray) else math.acos(x)


def atan2(y, x):  # type: ignore[no-untyped-def]
    if isinstance(y, np.ndarray) or isinstance(x, np.ndarray):
        return np.arctan2(y, x)
    return math.atan2(y, x)


def floor(x):  # type: ignore[no-untyped-def]
    """Largest integer <= x, as a float (x finite)."""
    return np.floor(x) if isinstance(x, np.ndarray) else float(math.floor(x))


def to_int(x):  # type: ignore[no-untyped-def]
    return x.astype(np.int64) if isinstance(x, np.ndarray) else int(x)


def tofloat(x):  # type: ignore[no-untyped-def]
    return x.astype(np.float64) if isinstance(x, np.ndarray) else float(x)


def clip(x, lo, hi):  # type: ignore[no-untyped-def]
    return fmin(fmax(x, lo), hi)


class ModelList(list):  # type: ignore[type-arg]
    """The model as Python floats (the reference and vectorized paths), with the 64 corner offsets as an index
    array for :func:`gather64`."""

    offs: np.ndarray


def gather64(t, row, base, m, w):  # type: ignore[no-untyped-def]
    """w[j] = t[row, base + m[OFF + j]] (as float64) for the 64 corners j of a cell: one numpy gather here, a loop
    compiled (safeset._numba)."""
    offs = m.offs if isinstance(m, ModelList) else np.asarray(m[OFF:OFF + 64], dtype=np.int64)
    if isinstance(base, np.ndarray):
        vals = t[row][base[None, :] + offs[:, None]].astype(np.float64)  # [64, N]
        for j in range(64):
            w[j] = vals[j]
    else:
        w[:64] = t[row, base + offs].tolist()


# ----------------------------------------------------------------------------------------------------------
# Rotations


def quat_to_rot(x, y, z, w):  # type: ignore[no-untyped-def]
    """Row-major rotation matrix (9 values) of a unit xyzw quaternion (as conventions.quat_to_matrix)."""
    return (1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w),
            2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w),
            2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y))


def quat_mul(ax, ay, az, aw, bx, by, bz, bw):  # type: ignore[no-untyped-def]
    """Hamilton product a * b of xyzw quaternions (the rotation a @ b)."""
    return (aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz)


def quat_from_rotvec(a, b, c):  # type: ignore[no-untyped-def]
    """xyzw quaternion of Exp(r), r = (a, b, c) a rotation vector."""
    t2 = a * a + b * b + c * c
    t = sqrt(t2)
    small = t < 1e-8
    k = where(small, 0.5 - t2 / 48.0, sin(0.5 * t) / where(small, 1.0, t))
    return a * k, b * k, c * k, cos(0.5 * t)


def quat_log(x, y, z, w):  # type: ignore[no-untyped-def]
    """Log of a unit xyzw quaternion: the rotation vector phi (3 values, |phi| <= pi) of its rotation.

    The one SO(3) log: :func:`rel_rotvec` runs it on conj(q_ref) * q and :func:`safeset.conventions.so3_log`
    on the quaternion of a matrix. q and -q are the same rotation; the w >= 0 one is taken.
    """
    sgn = where(w < 0.0, -1.0, 1.0)
    w, x, y, z = w * sgn, x * sgn, y * sgn, z * sgn
    s = sqrt(x * x + y * y + z * z)
    tiny = s < 1e-12
    scale = where(tiny, 2.0 / fmax(w, 1e-12), 2.0 * atan2(s, w) / where(tiny, 1.0, s))
    return x * scale, y * scale, z * scale


def rel_rotvec(x, y, z, w, m):  # type: ignore[no-untyped-def]
    """phi = Log(R_ref^T R) (3 values) of a unit xyzw quaternion, via conj(q_ref) * q (|phi| <= pi)."""
    rx, ry, rz, rw = m[REF], m[REF + 1], m[REF + 2], m[REF + 3]
    return quat_log(rw * x - w * rx - ry * z + rz * y, rw * y - w * ry - rz * x + rx * z,
                    rw * z - w * rz - rx * y + ry * x, rw * w + rx * x + ry * y + rz * z)


def quat_of_xi(a, b, c, m):  # type: ignore[no-untyped-def]
    """xyzw quaternion of R_ref Exp(phi), phi = (a, b, c)."""
    ex, ey, ez, ew = quat_from_rotvec(a, b, c)
    return quat_mul(m[REF], m[REF + 1], m[REF + 2], m[REF + 3], ex, ey, ez, ew)


def jl_inv_coef(t2):  # type: ignore[no-untyped-def]
    """d(t) = 1/t^2 - 1/(2 t tan(t/2)) of J_l(phi)^-1 = I - K/2 + d K^2 (K = hat(phi), t = |phi|, t2 = t^2).

    The one form of the inverse left Jacobian: :func:`jl_inv_t` and
    :func:`safeset.conventions.left_jacobian_inv` use it. Series 1/12 + t^2/720 below t = 1e-4.
    """
    small = t2 < 1e-8
    t2s = where(small, 1.0, t2)
    t = sqrt(t2s)
    den = 2.0 * t * tan(0.5 * t)
    return where(small, 1.0 / 12.0 + t2 / 720.0, 1.0 / t2s - 1.0 / where(den == 0.0, 1e-300, den))


def jl_inv_t(a, b, c, ga, gb, gc):  # type: ignore[no-untyped-def]
    """J_l(phi)^-T g = g + phi x g / 2 + d phi x (phi x g) (3 values), phi = (a, b, c), d = jl_inv_coef."""
    d = jl_inv_coef(a * a + b * b + c * c)
    c1x, c1y, c1z = b * gc - c * gb, c * ga - a * gc, a * gb - b * ga  # phi x g
    c2x, c2y, c2z = b * c1z - c * c1y, c * c1x - a * c1z, a * c1y - b * c1x  # phi x (phi x g)
    return ga + 0.5 * c1x + d * c2x, gb + 0.5 * c1y + d * c2y, gc + 0.5 * c1z + d * c2z


def twist_map(a, b, c, ga, gb, gc, m):  # type: ignore[no-untyped-def]
    """R_ref J_l(phi)^-T g (3 values): a gradient g = d/dphi mapped to world angular velocity.

    With omega the world-frame angular velocity, phi_dot = J_l(phi)^-1 R_ref^T omega (DESIGN.md
    correction 6).
    """
    ax, ay, az = jl_inv_t(a, b, c, ga, gb, gc)
    return (m[RREF] * ax + m[RREF + 1] * ay + m[RREF + 2] * az,
            m[RREF + 3] * ax + m[RREF + 4] * ay + m[RREF + 5] * az,
            m[RREF + 6] * ax + m[RREF + 7] * ay + m[RREF + 8] * az)


# ----------------------------------------------------------------------------------------------------------
# Closed-form geometry (the pipeline's scorer: pipeline.scoring.fov_score / low_dim_margin)


def lens_xy(x, y, c, o, grad):  # type: ignore[no-untyped-def]
    """Distorted normalized coordinates (x_d, y_d) of undistorted ones (x, y) through the lens block
    ``c[o:o + NLENS]``, and with ``grad`` their Jacobian d(x_d, y_d)/d(x, y) = [[j00, j01], [j10, j11]]
    (zeros without). Returns (x_d, y_d, j00, j01, j10, j11).

    The one implementation of the lens models of :mod:`safeset.camera` (OpenCV's formulas and coefficient
    order): ``CameraModel.distort`` and :func:`fov_cols` run it. Block: c[o] the id (0 pinhole: the identity,
    1 opencv: c[o + 1:o + 9] = k1, k2, p1, p2, k3, k4, k5, k6, radial (1 + k1 r^2 + k2 r^4 + k3 r^6) /
    (1 + k4 r^2 + k5 r^4 + k6 r^6) and tangential p1, p2; 2 fisheye: c[o + 1:o + 5] = k1..k4,
    theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8), theta = atan(r), scaled by
    theta_d / r), c[o + 9] the largest undistorted radius that projects (used by fov_cols).
    """
    lens = c[o]
    if lens == 1.0:
        k1, k2, p1, p2, k3, k4, k5, k6 = c[o + 1], c[o + 2], c[o + 3], c[o + 4], c[o + 5], c[o + 6], c[o + 7], c[o + 8]
        r2 = x * x + y * y
        b = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
        bs = where(b == 0.0, 1e-300, b)
        radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / bs
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        if not grad:
            return xd, yd, 0.0, 0.0, 0.0, 0.0
        # d radial / d r^2 = (a' - radial b') / b, with r^2 = x^2 + y^2
        dr = (k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2) - radial * (k4 + r2 * (2.0 * k5 + 3.0 * k6 * r2))) / bs
        off = 2.0 * x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y
        return (xd, yd, radial + 2.0 * x * x * dr + 2.0 * p1 * y + 6.0 * p2 * x, off, off,
                radial + 2.0 * y * y * dr + 6.0 * p1 * y + 2.0 * p2 * x)
    if lens == 2.0:
        k1, k2, k3, k4 = c[o + 1], c[o + 2], c[o + 3], c[o + 4]
        r = sqrt(x * x + y * y)
        t = atan(r)
        t2 = t * t
        td = t * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
        far = r > 1e-12
        rs = where(far, r, 1.0)
        sc = where(far, td / rs, 1.0)  # theta_d / r -> 1 at the centre
        if not grad:
            return x * sc, y * sc, 0.0, 0.0, 0.0, 0.0
        # J = s I + q (x, y)^T (x, y), q = (ds/dr) / r = (dtheta_d/dr - s) / r^2: near 0 the rounding of
        # dtheta_d/dr - s (~eps) is scaled by x_i x_j / r^2 <= 1, so J stays exact to ~eps
        dtd = (1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)))) / (1.0 + r * r)
        q = where(far, (dtd - sc) / (rs * rs), 0.0)
        return x * sc, y * sc, sc + q * x * x, q * x * y, q * x * y, sc + q * y * y
    return x, y, 1.0, 0.0, 0.0, 1.0


def fov_cols(c00, c01, c02, c10, c11, c12, c20, c21, c22, tx, ty, tz, ex, ey, ez, m, grad):  # type: ignore[no-untyped-def]
    """FOV of the goal in a camera (world_from_cam rotation c (row-major) and position t), and its gradient.

    FOV = exp(-(du^2 + dv^2) / 2), du = (u - W/2) / (sigma W), dv = (v - H/2) / (sigma H), (u, v) the goal's
    pixel K (x_d, y_d, 1) through the lens of the model (:func:`lens_xy`; a pinhole: K p_c / z), 0 behind the
    camera (z <= 1e-6), beyond the lens's max_radius, or outside the image. Returns (fov, u, v, z, g [6]): g
    is the gradient in twist coordinates of the *eef* (at position e, the camera rigidly attached):
    p_c = R_c^T (g - t_c) moves as R_c^T (-v + (g - e) x omega). Zero where the goal is not in the image.
    """
    gx, gy, gz = m[GOAL], m[GOAL + 1], m[GOAL + 2]
    dx, dy, dz = gx - tx, gy - ty, gz - tz
    px = c00 * dx + c10 * dy + c20 * dz  # p_c = R_c^T (goal - t_c)
    py = c01 * dx + c11 * dy + c21 * dz
    pz = c02 * dx + c12 * dy + c22 * dz
    k00, k01, k02, k10, k11, k12 = m[KCAM], m[KCAM + 1], m[KCAM + 2], m[KCAM + 3], m[KCAM + 4], m[KCAM + 5]
    wd, ht, sg = m[WIDTH], m[HEIGHT], m[SIGMA]
    zd = where(pz == 0.0, 1e-300, pz)
    pinhole = m[LENS] == 0.0  # a model constant: the pinhole keeps its own arithmetic
    if pinhole:
        u = (k00 * px + k01 * py + k02 * pz) / zd
        v = (k10 * px + k11 * py + k12 * pz) / zd
        inside = (pz > 1e-6) & (u >= 0.0) & (u < wd) & (v >= 0.0) & (v < ht)
        x, y, j00, j01, j10, j11 = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    else:
        x, y = px / zd, py / zd
        xd, yd, j00, j01, j10, j11 = lens_xy(x, y, m, LENS, grad)
        u = k00 * xd + k01 * yd + k02
        v = k10 * xd + k11 * yd + k12
        rmax = m[LENS + NLENS - 1]
        inside = ((pz > 1e-6) & (x * x + y * y <= rmax * rmax) & (u >= 0.0) & (u < wd) & (v >= 0.0)
                  & (v < ht))
    du = (u - 0.5 * wd) / (sg * wd)
    dv = (v - 0.5 * ht) / (sg * ht)
    duc, dvc = where(inside, du, 0.0), where(inside, dv, 0.0)
    fov = where(inside, exp(-0.5 * (duc * duc + dvc * dvc)), 0.0)
    if not grad:
        return fov, u, v, pz, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    zs = where(inside, pz, 1.0)
    au = -fov * duc / (sg * wd)  # dFOV/du
    av = -fov * dvc / (sg * ht)
    if pinhole:
        uc, vc = where(inside, u, 0.0), where(inside, v, 0.0)
        # d(u, v)/dp_c = (K_row - (u, v) e_z) / z
        gpx = (au * k00 + av * k10) / zs
        gpy = (au * k01 + av * k11) / zs
        gpz = (au * (k02 - uc) + av * (k12 - vc)) / zs
    else:
        # dFOV/d(x_d, y_d) = (au, av) K[:2, :2], through the lens Jacobian to d/d(x, y), then
        # d(x, y)/dp_c = [[1, 0, -x], [0, 1, -y]] / z
        fxd, fyd = au * k00 + av * k10, au * k01 + av * k11
        fx = where(inside, fxd * j00 + fyd * j10, 0.0)
        fy = where(inside, fxd * j01 + fyd * j11, 0.0)
        gpx = fx / zs
        gpy = fy / zs
        gpz = -(fx * where(inside, x, 0.0) + fy * where(inside, y, 0.0)) / zs
    bx = c00 * gpx + c01 * gpy + c02 * gpz  # b = R_c dFOV/dp_c
    by = c10 * gpx + c11 * gpy + c12 * gpz
    bz = c20 * gpx + c21 * gpy + c22 * gpz
    ax, ay, az = gx - ex, gy - ey, gz - ez
    return fov, u, v, pz, -bx, -by, -bz, by * az - bz * ay, bz * ax - bx * az, bx * ay - by * ax


def mlow_cols(a0, a1, a2, ex, ey, ez, m, grad):  # type: ignore[no-untyped-def]
    """m_low (the smallest normalized low-dim margin) of an eef at e with approach axis a = R_e e_z, and its
    twist gradient (7 values).

    m_dist = clip(min(d - d_min, d_max - d) / half, -1, 1), half = max((d_max - d_min) / 2, 1e-6), d the
    eef-goal distance; m_table = clip((e_z - z_min) / table_scale, -1, 1); m_angle =
    1 - (1 - clip((theta_max - angle) / max(theta_max, 1e-6), -1, 1)) * min(d / near_goal, 1), angle (deg)
    between the approach axis and the direction to the goal. The gradient is zero where a clip is active.
    """
    vx, vy, vz = m[GOAL] - ex, m[GOAL + 1] - ey, m[GOAL + 2] - ez
    d = sqrt(vx * vx + vy * vy + vz * vz)
    dd = fmax(d, 1e-12)
    cs = (a0 * vx + a1 * vy + a2 * vz) / dd
    angle = acos(clip(cs, -1.0, 1.0)) * _DEG
    d_min, d_max = m[DMIN], m[DMAX]
    half = fmax((d_max - d_min) / 2.0, 1e-6)
    lo_d, hi_d = d - d_min, d_max - d
    md_raw = fmin(lo_d, hi_d) / half
    md = clip(md_raw, -1.0, 1.0)
    mt_raw = (ez - m[ZMIN]) / m[TSCALE]
    mt = clip(mt_raw, -1.0, 1.0)
    th = m[THMAX]
    tm = fmax(th, 1e-6)
    ma_raw = (th - angle) / tm
    mac = clip(ma_raw, -1.0, 1.0)
    wf_raw = d / m[NEAR]
    wf = fmin(wf_raw, 1.0)
    ma = 1.0 - (1.0 - mac) * wf
    m1 = fmin(md, mt)
    ml = fmin(m1, ma)
    if not grad:
        return ml, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    far = d > 1e-12
    gdx, gdy, gdz = where(far, -vx / dd, 0.0), where(far, -vy / dd, 0.0), where(far, -vz / dd, 0.0)  # d(d)/dv
    # m_dist
    k = where((md_raw > -1.0) & (md_raw < 1.0), where(lo_d <= hi_d, 1.0, -1.0) / half, 0.0)
    gmd0, gmd1, gmd2 = k * gdx, k * gdy, k * gdz
    # m_table: d/dv_z only
    gmt2 = where((mt_raw > -1.0) & (mt_raw < 1.0), 1.0 / m[TSCALE], 0.0)
    # angle: dcos/dv = (-a + cos v/d) / d, dcos/domega = (a x v) / d
    s2 = 1.0 - cs * cs
    act = far & (cs > -1.0) & (cs < 1.0) & (s2 > 1e-300)
    dang = where(act, -_DEG / sqrt(where(act, s2, 1.0)), 0.0)
    kv = dang / dd
    gan0, gan1, gan2 = kv * (cs * vx / dd - a0), kv * (cs * vy / dd - a1), kv * (cs * vz / dd - a2)
    gan3, gan4, gan5 = kv * (a1 * vz - a2 * vy), kv * (a2 * vx - a0 * vz), kv * (a0 * vy - a1 * vx)
    kc = where((ma_raw > -1.0) & (ma_raw < 1.0), -1.0 / tm, 0.0)
    kw = where(wf_raw < 1.0, 1.0 / m[NEAR], 0.0)
    one_m = 1.0 - mac
    gma0 = wf * kc * gan0 - one_m * kw * gdx
    gma1 = wf * kc * gan1 - one_m * kw * gdy
    gma2 = wf * kc * gan2 - one_m * kw * gdz
    gma3, gma4, gma5 = wf * kc * gan3, wf * kc * gan4, wf * kc * gan5
    s_d = md <= mt
    g0, g1, g2 = where(s_d, gmd0, 0.0), where(s_d, gmd1, 0.0), where(s_d, gmd2, gmt2)
    s_1 = m1 <= ma
    return (ml, where(s_1, g0, gma0), where(s_1, g1, gma1), where(s_1, g2, gma2), where(s_1, 0.0, gma3),
            where(s_1, 0.0, gma4), where(s_1, 0.0, gma5))


# ----------------------------------------------------------------------------------------------------------
# The grid


def _axis(x, k, m):  # type: ignore[no-untyped-def]
    """(on the grid along axis k, cell index, fraction in the cell) of coordinate x."""
    g = (x - m[LO + k]) * m[INV + k]
    ins = (g >= -m[TOL]) & (g <= m[GMAX + k])
    i = floor(clip(g, 0.0, m[NMAX + k]))
    return ins, to_int(i), clip(g - i, 0.0, 1.0)


def cell(x0, x1, x2, x3, x4, x5, m):  # type: ignore[no-untyped-def]
    """(on the grid, first node of the cell, nearest node (largest interpolation weight), fractions [6]) of xi."""
    i0_, i0, f0 = _axis(x0, 0, m)
    i1_, i1, f1 = _axis(x1, 1, m)
    i2_, i2, f2 = _axis(x2, 2, m)
    i3_, i3, f3 = _axis(x3, 3, m)
    i4_, i4, f4 = _axis(x4, 4, m)
    i5_, i5, f5 = _axis(x5, 5, m)
    on_grid = i0_ & i1_ & i2_ & i3_ & i4_ & i5_
    s0, s1, s2, s3, s4, s5 = (to_int(m[STR]), to_int(m[STR + 1]), to_int(m[STR + 2]), to_int(m[STR + 3]),
                              to_int(m[STR + 4]), to_int(m[STR + 5]))
    base = i0 * s0 + i1 * s1 + i2 * s2 + i3 * s3 + i4 * s4 + i5 * s5
    near = (base + to_int(where(f0 >= 0.5, m[STR], 0.0)) + to_int(where(f1 >= 0.5, m[STR + 1], 0.0))
            + to_int(where(f2 >= 0.5, m[STR + 2], 0.0)) + to_int(where(f3 >= 0.5, m[STR + 3], 0.0))
            + to_int(where(f4 >= 0.5, m[STR + 4], 0.0)) + to_int(where(f5 >= 0.5, m[STR + 5], 0.0)))
    return on_grid, base, near, f0, f1, f2, f3, f4, f5


def _level(w, k, half, fk, grad):  # type: ignore[no-untyped-def]
    """Contract axis k (corners j and j + half) of the work buffer w in place; with grad, also the partial
    derivatives: row q (q = 1..k) holds d/df_{q-1}, row k + 1 starts here."""
    for j in range(half):
        a = w[j]
        b = w[j + half]
        if grad:
            for q in range(1, k + 1):
                da = w[q * 64 + j]
                w[q * 64 + j] = da + fk * (w[q * 64 + j + half] - da)
            w[(k + 1) * 64 + j] = b - a
        w[j] = a + fk * (b - a)


def interp(t, col, base, f0, f1, f2, f3, f4, f5, m, w, grad):  # type: ignore[no-untyped-def]
    """Multilinear interpolation of column ``col`` of the node table t at the cell with first node ``base``
    and fractions f, as nested lerps (a constant stays exact); returns (value, d/dxi [6]).

    Corner j of the cell is node base + m[OFF + j]: bit 5 - k of j is the offset along axis k.
    """
    gather64(t, col, base, m, w)
    _level(w, 0, 32, f0, grad)
    _level(w, 1, 16, f1, grad)
    _level(w, 2, 8, f2, grad)
    _level(w, 3, 4, f3, grad)
    _level(w, 4, 2, f4, grad)
    _level(w, 5, 1, f5, grad)
    if not grad:
        return w[0], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    return (w[0], w[64] * m[INV], w[128] * m[INV + 1], w[192] * m[INV + 2], w[256] * m[INV + 3],
            w[320] * m[INV + 4], w[384] * m[INV + 5])


def pose_eval(px, py, pz, qx, qy, qz, qw, x3, x4, x5, m, t, w, grad):  # type: ignore[no-untyped-def]
    """h, and with ``grad`` its gradient, at the pose (p, q) whose grid coordinates are (p, phi = (x3, x4, x5)).

    Returns 15 values: (on_grid, on_support, h, g [6], s [6]). On the grid and the support g is the gradient of
    h in twist coordinates; off the support (on the grid) g = s = -grad(sdist), the direction back into S of
    the interpolated signed distance field; off the grid g is the unit vector in xi toward the nearest grid
    point (metres and radians alike), mapped as a gradient. s is -grad(sdist) everywhere on the grid.
    """
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = quat_to_rot(qx, qy, qz, qw)
    on_grid, base, near, f0, f1, f2, f3, f4, f5 = cell(px, py, pz, x3, x4, x5, m)
    on_sup = tofloat(t[SUPPORT, near]) > 0.5
    inside = on_grid & on_sup
    rho, dr0, dr1, dr2, dr3, dr4, dr5 = interp(t, RHO, base, f0, f1, f2, f3, f4, f5, m, w, grad)
    # the camera: world_from_cam = world_from_eef @ eef_from_cam
    e00, e01, e02, e10, e11, e12, e20, e21, e22 = (m[ECR], m[ECR + 1], m[ECR + 2], m[ECR + 3], m[ECR + 4],
                                                   m[ECR + 5], m[ECR + 6], m[ECR + 7], m[ECR + 8])
    etx, ety, etz = m[ECT], m[ECT + 1], m[ECT + 2]
    fov, _, _, _, gf0, gf1, gf2, gf3, gf4, gf5 = fov_cols(
        r00 * e00 + r01 * e10 + r02 * e20, r00 * e01 + r01 * e11 + r02 * e21, r00 * e02 + r01 * e12 + r02 * e22,
        r10 * e00 + r11 * e10 + r12 * e20, r10 * e01 + r11 * e11 + r12 * e21, r10 * e02 + r11 * e12 + r12 * e22,
        r20 * e00 + r21 * e10 + r22 * e20, r20 * e01 + r21 * e11 + r22 * e21, r20 * e02 + r21 * e12 + r22 * e22,
        px + r00 * etx + r01 * ety + r02 * etz, py + r10 * etx + r11 * ety + r12 * etz,
        pz + r20 * etx + r21 * ety + r22 * etz, px, py, pz, m, grad)
    ml, gm0, gm1, gm2, gm3, gm4, gm5 = mlow_cols(r02, r12, r22, px, py, pz, m, grad)
    h1 = fov * rho - m[TAU]
    h2 = m[KAPPA] * ml
    h = where(inside, fmin(h1, h2), m[H_OUT]) - m[MARGIN]
    if not grad:
        return on_grid, on_sup, h, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    kp = m[KAPPA]
    w3, w4, w5 = twist_map(x3, x4, x5, dr3, dr4, dr5, m)
    u1 = h1 <= h2
    gh0 = where(u1, rho * gf0 + fov * dr0, kp * gm0)
    gh1 = where(u1, rho * gf1 + fov * dr1, kp * gm1)
    gh2 = where(u1, rho * gf2 + fov * dr2, kp * gm2)
    gh3 = where(u1, rho * gf3 + fov * w3, kp * gm3)
    gh4 = where(u1, rho * gf4 + fov * w4, kp * gm4)
    gh5 = where(u1, rho * gf5 + fov * w5, kp * gm5)
    _, ds0, ds1, ds2, ds3, ds4, ds5 = interp(t, SDIST, base, f0, f1, f2, f3, f4, f5, m, w, True)
    t3, t4, t5 = twist_map(x3, x4, x5, ds3, ds4, ds5, m)
    # off the grid: toward the nearest grid point
    d0, d1, d2 = clip(px, m[LO], m[UPPER]) - px, clip(py, m[LO + 1], m[UPPER + 1]) - py, clip(pz, m[LO + 2], m[UPPER + 2]) - pz
    d3, d4, d5 = clip(x3, m[LO + 3], m[UPPER + 3]) - x3, clip(x4, m[LO + 4], m[UPPER + 4]) - x4, clip(x5, m[LO + 5], m[UPPER + 5]) - x5
    nrm = sqrt(d0 * d0 + d1 * d1 + d2 * d2 + d3 * d3 + d4 * d4 + d5 * d5)
    nrm = where(nrm > 0.0, nrm, 1.0)
    o3, o4, o5 = twist_map(x3, x4, x5, d3 / nrm, d4 / nrm, d5 / nrm, m)
    return (on_grid, on_sup, h,
            where(inside, gh0, where(on_grid, -ds0, d0 / nrm)), where(inside, gh1, where(on_grid, -ds1, d1 / nrm)),
            where(inside, gh2, where(on_grid, -ds2, d2 / nrm)), where(inside, gh3, where(on_grid, -t3, o3)),
            where(inside, gh4, where(on_grid, -t4, o4)), where(inside, gh5, where(on_grid, -t5, o5)),
            -ds0, -ds1, -ds2, -t3, -t4, -t5)


def successor(px, py, pz, qx, qy, qz, qw, u0, u1, u2, u3, u4, u5, ts):  # type: ignore[no-untyped-def]
    """The pose after applying u for ts: p + v ts, Exp(omega ts) R (the worlds' step_pose); (p [3], q [4])."""
    ex, ey, ez, ew = quat_from_rotvec(u3 * ts, u4 * ts, u5 * ts)
    nx, ny, nz, nw = quat_mul(ex, ey, ez, ew, qx, qy, qz, qw)
    n = sqrt(nx * nx + ny * ny + nz * nz + nw * nw)
    return px + u0 * ts, py + u1 * ts, pz + u2 * ts, nx / n, ny / n, nz / n, nw / n


def h_pose(px, py, pz, qx, qy, qz, qw, m, t, w):  # type: ignore[no-untyped-def]
    """h at a pose (unit quaternion)."""
    x3, x4, x5 = rel_rotvec(qx, qy, qz, qw, m)
    return pose_eval(px, py, pz, qx, qy, qz, qw, x3, x4, x5, m, t, w, False)[2]


def h_after(px, py, pz, qx, qy, qz, qw, u, ts, m, t, w):  # type: ignore[no-untyped-def]
    """h at the successor of the pose under the action u [6] (see :func:`successor`)."""
    ax, ay, az, bx, by, bz, bw = successor(px, py, pz, qx, qy, qz, qw, u[0], u[1], u[2], u[3], u[4], u[5], ts)
    return h_pose(ax, ay, az, bx, by, bz, bw, m, t, w)


# ----------------------------------------------------------------------------------------------------------
# Checked single-pose inputs (numba entry points; the Python path checks with runtime._floats/_quat)


def pose_in(pos, quat, qtol):  # type: ignore[no-untyped-def]
    """(ok, p [3], unit q [4]): ok when pos [3], quat [4] are finite (finite sums, as runtime._floats checks)
    and |quat| is within qtol of 1."""
    if len(pos) != 3 or len(quat) != 4:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0
    px, py, pz = pos[0], pos[1], pos[2]
    qx, qy, qz, qw = quat[0], quat[1], quat[2], quat[3]
    nq = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if not (math.isfinite(px + py + pz) and math.isfinite(qx + qy + qz + qw) and abs(nq - 1.0) <= qtol):
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0
    return True, px, py, pz, qx / nq, qy / nq, qz / nq, qw / nq


def pose_row(pos, quat, n, qtol):  # type: ignore[no-untyped-def]
    """pose_in for row n of pos [N, 3], quat [N, 4]; a bad row gets the identity pose (the caller reports it)."""
    px, py, pz = pos[n, 0], pos[n, 1], pos[n, 2]
    qx, qy, qz, qw = quat[n, 0], quat[n, 1], quat[n, 2], quat[n, 3]
    nq = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    ok = (math.isfinite(px) and math.isfinite(py) and math.isfinite(pz) and math.isfinite(qx)
          and math.isfinite(qy) and math.isfinite(qz) and math.isfinite(qw) and abs(nq - 1.0) <= qtol)
    if not ok:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0
    return True, px, py, pz, qx / nq, qy / nq, qz / nq, qw / nq


def h_one(pos, quat, m, t):  # type: ignore[no-untyped-def]
    """h at one pose (pos [3], quat [4]); NaN if the pose fails the checks (the caller raises)."""
    ok, px, py, pz, qx, qy, qz, qw = pose_in(pos, quat, m[QTOL])
    if not ok:
        return np.nan
    return h_pose(px, py, pz, qx, qy, qz, qw, m, t, np.empty(64))


def h_grad_one(pos, quat, m, t, out):  # type: ignore[no-untyped-def]
    """out[0] = h, out[1:7] = gradient (see pose_eval); returns 0 on the support, 1 off it, 2 off the grid,
    -1 for a bad pose."""
    ok, px, py, pz, qx, qy, qz, qw = pose_in(pos, quat, m[QTOL])
    if not ok:
        return -1
    x3, x4, x5 = rel_rotvec(qx, qy, qz, qw, m)
    r = pose_eval(px, py, pz, qx, qy, qz, qw, x3, x4, x5, m, t, np.empty(NWORK), True)
    out[0], out[1], out[2], out[3], out[4], out[5], out[6] = r[2], r[3], r[4], r[5], r[6], r[7], r[8]
    return 0 if r[0] and r[1] else (1 if r[0] else 2)


def filter_one(pos, quat, un, w, lo, hi, prm, m, t, out):  # type: ignore[no-untyped-def]
    """The filter at one pose, checking its inputs; w, lo, hi [6] weights and bounds (+-inf for none),
    prm [4] = (rate, dt, gamma, delta as 0/1).

    out [17] as :func:`filter_core`. Returns the code of filter_core, -1 if the pose or u_nominal fails the
    checks, -2 if the weights, bounds, rate, dt or gamma do (nothing computed then).
    """
    if len(un) != 6 or len(w) != 6 or len(lo) != 6 or len(hi) != 6 or len(prm) != 4:
        return -2
    if not math.isfinite(un[0] + un[1] + un[2] + un[3] + un[4] + un[5]):
        return -1
    for i in range(6):
        wi, a, b = w[i], lo[i], hi[i]
        if not (math.isfinite(wi) and wi > 0.0) or not (a <= b) or a == math.inf or b == -math.inf:
            return -2
    rate, dt, gamma = prm[0], prm[1], prm[2]
    if not (math.isfinite(rate) and rate >= 0.0 and math.isfinite(dt) and dt > 0.0 and gamma > 0.0
            and gamma <= 1.0):
        return -2
    ok, px, py, pz, qx, qy, qz, qw = pose_in(pos, quat, m[QTOL])
    if not ok:
        return -1
    wk = np.empty(NWORK + 4 * 6 + 2 * NQP)  # one allocation for all the work buffers
    b0 = NWORK
    return filter_core(px, py, pz, qx, qy, qz, qw, un, w, lo, hi, rate, dt, gamma, prm[3] != 0.0, m, t,
                       wk[:b0], out, wk[b0:b0 + 6], wk[b0 + 6:b0 + 12], wk[b0 + 12:b0 + 18], wk[b0 + 18:b0 + 24],
                       wk[b0 + 24:b0 + 24 + NQP], wk[b0 + 24 + NQP:b0 + 24 + 2 * NQP])


# ----------------------------------------------------------------------------------------------------------
# The QP: min sum w (u - n)^2  s.t.  g^T u >= b, lo <= u <= hi  (see safeset.qp)


def qp_box(un, g, b, w, lo, hi, u, s, bps, grid):  # type: ignore[no-untyped-def]
    """Exact solution of the one-half-space box QP, written into u; returns (multiplier, code).

    Codes: 0 inactive (u = clip(n)), 1 active, 2 infeasible (u maximizes g^T u over the box, zero-gradient
    coordinates at the clipped nominal), 3 no usable gradient (u = clip(n)). s, bps, grid: work buffers of
    len(un), 2 len(un) + 1, 2 len(un) + 1. Method in :mod:`safeset.qp`.
    """
    n = len(un)
    gs = 0.0
    c0 = 0.0
    same = True
    for i in range(n):
        s[i] = g[i] / w[i]
        gs += g[i] * s[i]
        x = un[i]
        ui = lo[i] if x < lo[i] else (hi[i] if x > hi[i] else x)
        u[i] = ui
        same = same and ui == x
        c0 += g[i] * ui
    if c0 >= b:
        return 0.0, 0
    if gs == 0.0:
        return 0.0, 3
    if same:  # the unbounded step from an in-box nominal may stay in the box
        lam = (b - c0) / gs
        inside = True
        total = 0.0
        for i in range(n):
            x = un[i] + lam * s[i]
            inside = inside and lo[i] <= x <= hi[i]
            total += x
        if not math.isfinite(total):  # g so small (subnormal) that the step overflows: no usable gradient
            return 0.0, 3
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
    # breakpoints where a coordinate enters or leaves its bounds (phi(lam) = g^T u(lam) is linear between)
    k = 1
    bps[0] = 0.0
    for i in range(n):
        if s[i] != 0.0:
            for bound in (lo[i], hi[i]):
                if math.isfinite(bound):
                    tb = (bound - un[i]) / s[i]
                    if 0.0 < tb < math.inf:  # a breakpoint at inf (tiny s) is no breakpoint
                        bps[k] = tb
                        k += 1
    for a in range(1, k):  # insertion sort (at most 13 values)
        x = bps[a]
        j = a - 1
        while j >= 0 and bps[j] > x:
            bps[j + 1] = bps[j]
            j -= 1
        bps[j + 1] = x
    nb = 0
    for a in range(k):  # drop duplicates
        if nb == 0 or bps[a] != grid[nb - 1]:
            grid[nb] = bps[a]
            nb += 1
    # binary search for the first breakpoint with phi >= b; phi(grid[0] = 0) = c0 < b
    k_lo, k_hi = 0, nb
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
    if k_hi < nb:
        lam1 = grid[k_hi]
        lam = lam0 + (b - phi_lo) * (lam1 - lam0) / (phi_hi - phi_lo)
        lam = min(max(lam, lam0), lam1)
    else:  # last segment, up to inf: which coordinates still move beyond the last breakpoint
        lam_t = 2.0 * lam0 + 1.0
        slope = 0.0
        for i in range(n):
            x = un[i] + lam_t * s[i]
            if lo[i] < x < hi[i]:
                slope += g[i] * s[i]
        if slope <= 0.0:  # only reachable through rounding when c_max == b
            for i in range(n):
                if g[i] > 0:
                    u[i] = hi[i]
                elif g[i] < 0:
                    u[i] = lo[i]
            return math.inf, 1
        lam = lam0 + (b - phi_lo) / slope
    total = 0.0
    for i in range(n):
        total += un[i] + lam * s[i]
    if not math.isfinite(total):  # the moving coordinates' gradient is too small to reach b in floats
        return 0.0, 3
    for i in range(n):
        x = un[i] + lam * s[i]
        u[i] = lo[i] if x < lo[i] else (hi[i] if x > hi[i] else x)
    return lam, 1


# ----------------------------------------------------------------------------------------------------------
# The filter (single pose)


def _recover(d0, d1, d2, d3, d4, d5, lo, hi, zero_in_box, ts_rec, m, out):  # type: ignore[no-untyped-def]
    """Write into out[7:13] the move along direction d at the recovery speed, scaled uniformly into the box.

    One factor for all axes: ||v|| <= recovery_speed[0] ts_rec and ||omega|| <= recovery_speed[1] ts_rec
    (ts_rec = 1 for twists, dt for per-period deltas), then, if the box holds 0, components the box does not
    let move that way are dropped and the rest scaled by the largest factor <= 1 that fits (else clipped).
    Returns False, writing nothing, when no direction is left.
    """
    nv = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    nw = math.sqrt(d3 * d3 + d4 * d4 + d5 * d5)
    c = math.inf
    if nv > 0.0:
        c = min(c, m[RSV] * ts_rec / nv)
    if nw > 0.0:
        c = min(c, m[RSW] * ts_rec / nw)
    if not c < math.inf:
        return False
    e0, e1, e2, e3, e4, e5 = d0 * c, d1 * c, d2 * c, d3 * c, d4 * c, d5 * c
    if zero_in_box:
        e0 = 0.0 if (e0 > 0.0 and hi[0] <= 0.0) or (e0 < 0.0 and lo[0] >= 0.0) else e0
        e1 = 0.0 if (e1 > 0.0 and hi[1] <= 0.0) or (e1 < 0.0 and lo[1] >= 0.0) else e1
        e2 = 0.0 if (e2 > 0.0 and hi[2] <= 0.0) or (e2 < 0.0 and lo[2] >= 0.0) else e2
        e3 = 0.0 if (e3 > 0.0 and hi[3] <= 0.0) or (e3 < 0.0 and lo[3] >= 0.0) else e3
        e4 = 0.0 if (e4 > 0.0 and hi[4] <= 0.0) or (e4 < 0.0 and lo[4] >= 0.0) else e4
        e5 = 0.0 if (e5 > 0.0 and hi[5] <= 0.0) or (e5 < 0.0 and lo[5] >= 0.0) else e5
        out[7], out[8], out[9], out[10], out[11], out[12] = e0, e1, e2, e3, e4, e5
        sc = 1.0
        for i in range(6):
            e = out[7 + i]
            if e > hi[i]:
                sc = min(sc, hi[i] / e)
            elif e < lo[i]:
                sc = min(sc, lo[i] / e)
        any_move = False
        for i in range(6):
            out[7 + i] = out[7 + i] * sc
            any_move = any_move or out[7 + i] != 0.0
        return any_move
    out[7], out[8], out[9], out[10], out[11], out[12] = e0, e1, e2, e3, e4, e5
    for i in range(6):
        out[7 + i] = min(max(out[7 + i], lo[i]), hi[i])
    return True


def _not_faster(u, un, ts_rec, m):  # type: ignore[no-untyped-def]
    """True if ||v|| and ||omega|| of u are at most those of un or the recovery speed (times ts_rec)."""
    nv = math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
    nw = math.sqrt(u[3] * u[3] + u[4] * u[4] + u[5] * u[5])
    nv0 = math.sqrt(un[0] * un[0] + un[1] * un[1] + un[2] * un[2])
    nw0 = math.sqrt(un[3] * un[3] + un[4] * un[4] + un[5] * un[5])
    return nv <= max(nv0, m[RSV] * ts_rec) * (1.0 + 1e-12) and nw <= max(nw0, m[RSW] * ts_rec) * (1.0 + 1e-12)


def filter_core(px, py, pz, qx, qy, qz, qw, un, w, lo, hi, rate, dt, gamma, delta, m, t, wk, out,  # type: ignore[no-untyped-def]
                uq, uc, ut, qs, qb, qg):
    """The CBF filter at one checked pose (unit quaternion), certified in discrete time.

    un [6] the nominal action; w, lo, hi [6] weights and bounds (+-inf for none); rate: alpha (twist) or
    alpha dt (delta pose), the QP's right-hand side is -rate h; dt: the control period; gamma in (0, 1];
    delta: u is a per-period delta pose (else a twist applied for dt). wk [NWORK], uq/uc/ut/qs [6], qb/qg
    [NQP]: work buffers.

    out [17]: h, grad [6], u [6], multiplier, h_next (h at the successor of u), on_grid, on_support.
    Returns the status code (OK ... INFEASIBLE) + 16 if u != un.
    """
    x3, x4, x5 = rel_rotvec(qx, qy, qz, qw, m)
    (on_grid, on_sup, h, g0, g1, g2, g3, g4, g5, s0, s1, s2, s3, s4, s5) = pose_eval(
        px, py, pz, qx, qy, qz, qw, x3, x4, x5, m, t, wk, True)
    out[0], out[1], out[2], out[3], out[4], out[5], out[6] = h, g0, g1, g2, g3, g4, g5
    out[15] = 1.0 if on_grid else 0.0
    out[16] = 1.0 if on_sup else 0.0
    ts = 1.0 if delta else dt  # the action is applied for ts
    zero_in_box = True
    for i in range(6):
        uc[i] = min(max(0.0, lo[i]), hi[i])
        zero_in_box = zero_in_box and uc[i] == 0.0
    lam = 0.0
    status = OUTSIDE
    h_next = h
    done = False
    if on_grid and on_sup:
        status = RECOVERING
        for i in range(6):
            ut[i] = out[1 + i]
        lam, code = qp_box(un, ut, -rate * h, w, lo, hi, uq, qs, qb, qg)
        if h >= 0.0:
            target = (1.0 - gamma) * h
            hq = h_after(px, py, pz, qx, qy, qz, qw, uq, ts, m, t, wk)
            if hq >= target:
                for i in range(6):
                    out[7 + i] = uq[i]
                status = OK if code == 0 else INTERVENED
                h_next = hq
            else:
                hc = h if zero_in_box else h_after(px, py, pz, qx, qy, qz, qw, uc, ts, m, t, wk)
                if not hc >= target:  # only when the box excludes 0: nothing certified to back off to
                    for i in range(6):
                        out[7 + i] = uc[i]
                    status = INFEASIBLE
                    h_next = hc
                else:
                    s_lo, s_hi, h_lo = 0.0, 1.0, hc
                    for _ in range(BISECT):
                        mid = 0.5 * (s_lo + s_hi)
                        for i in range(6):
                            ut[i] = uc[i] + mid * (uq[i] - uc[i])
                        ht = h_after(px, py, pz, qx, qy, qz, qw, ut, ts, m, t, wk)
                        if ht >= target:
                            s_lo, h_lo = mid, ht
                        else:
                            s_hi = mid
                    for i in range(6):
                        out[7 + i] = uc[i] + s_lo * (uq[i] - uc[i])
                    status = BACKOFF
                    h_next = h_lo
            done = True
        elif code <= 1 and _not_faster(uq, un, 1.0 if not delta else dt, m):
            # h < 0: the QP asks h to rise; take it if it does, at no more than the nominal or recovery speed
            hq = h_after(px, py, pz, qx, qy, qz, qw, uq, ts, m, t, wk)
            if hq > h:
                for i in range(6):
                    out[7 + i] = uq[i]
                h_next = hq
                done = True
        if not done:
            lam = 0.0
            ok = _recover(s0, s1, s2, s3, s4, s5, lo, hi, zero_in_box, 1.0 if not delta else dt, m, out)
            if not ok:
                ok = _recover(g0, g1, g2, g3, g4, g5, lo, hi, zero_in_box, 1.0 if not delta else dt, m, out)
            if not ok:
                status = NO_GRADIENT
    else:
        ok = _recover(g0, g1, g2, g3, g4, g5, lo, hi, zero_in_box, 1.0 if not delta else dt, m, out)
        if not ok:
            status = NO_GRADIENT
    if status == NO_GRADIENT:
        for i in range(6):
            out[7 + i] = uc[i]
    if status == NO_GRADIENT or (not done):
        for i in range(6):
            ut[i] = out[7 + i]
        h_next = h if zero_in_box and status == NO_GRADIENT else h_after(px, py, pz, qx, qy, qz, qw, ut, ts, m,
                                                                          t, wk)
    out[13] = lam
    out[14] = h_next
    changed = False
    for i in range(6):
        changed = changed or out[7 + i] != un[i]
    return status + (16 if changed else 0)


# ----------------------------------------------------------------------------------------------------------
# The model


def corner_offsets(shape):  # type: ignore[no-untyped-def]
    """Flat node-index strides [6] (C order) and the 64 corner offsets of a cell (bit 5 - k: axis k)."""
    strides = [1] * 6
    for k in range(4, -1, -1):
        strides[k] = strides[k + 1] * int(shape[k + 1])
    offs = [sum(((j >> (5 - k)) & 1) * strides[k] for k in range(6)) for j in range(64)]
    return strides, offs


def pack_model(*, lower, step, shape, reference_quat_xyzw, world_from_ref, h_out, tau, kappa, goal, K, width,  # type: ignore[no-untyped-def]
               height, sigma, eef_from_cam, constraints, recovery_speed, boundary_tol, quat_tol, lens=PINHOLE_LENS):
    """The float64 model array (layout in the module constants); ``lens`` the camera's lens block [NLENS]
    (``CameraModel.lens_block``, default a pinhole)."""
    m = np.zeros(NMODEL)
    strides, offs = corner_offsets(shape)
    if math.prod(int(n) for n in shape) >= 2**53:
        raise ValueError("grid too large for the packed model")
    for k in range(6):
        m[LO + k] = lower[k]
        m[INV + k] = 1.0 / step[k]
        m[NMAX + k] = int(shape[k]) - 2
        m[GMAX + k] = int(shape[k]) - 1 + boundary_tol
        m[UPPER + k] = lower[k] + (int(shape[k]) - 1) * step[k]
        m[STR + k] = strides[k]
    m[OFF:OFF + 64] = offs
    m[REF:REF + 4] = reference_quat_xyzw
    m[RREF:RREF + 9] = np.asarray(world_from_ref, dtype=np.float64).ravel()
    m[H_OUT], m[TAU], m[KAPPA] = h_out, tau, kappa
    m[GOAL:GOAL + 3] = goal
    m[KCAM:KCAM + 9] = np.asarray(K, dtype=np.float64).ravel()
    m[WIDTH], m[HEIGHT], m[SIGMA] = width, height, sigma
    e = np.asarray(eef_from_cam, dtype=np.float64)
    m[ECR:ECR + 9] = e[:3, :3].ravel()
    m[ECT:ECT + 3] = e[:3, 3]
    for name, idx in (("d_min", DMIN), ("d_max", DMAX), ("z_min", ZMIN), ("theta_max_deg", THMAX),
                      ("table_scale", TSCALE), ("near_goal", NEAR)):
        m[idx] = constraints[name]
    m[TOL], m[QTOL] = boundary_tol, quat_tol
    m[RSV], m[RSW] = recovery_speed
    if len(lens) != NLENS:
        raise ValueError(f"lens must be a block of {NLENS} values, got {len(lens)}")
    m[LENS:LENS + NLENS] = lens
    return m
