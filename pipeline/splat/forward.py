"""Forward-only CPU rendering of a Gaussian scene with numba: the fast no-grad path of the "cpu" backend.

Same semantics as :func:`pipeline.splat.rasterize.rasterize` (gsplat classic mode: EWA projection with the
1.3x FOV clamp, EPS2D dilation, opacity-aware bounding boxes, alpha skipped below ALPHA_MIN and clamped
to ``alpha_max``, a pixel stopping before the Gaussian that would bring T to T_MIN, RGB+D, background),
so both give the same image to float32 rounding; ``rasterize`` stays the differentiable path and the
reference this one is tested against (tests/test_splat_forward.py).

How it differs in the doing, not the result:

1. Projection is one numba loop over (view, Gaussian) in float64 scalars, after one over Gaussians for
   the view-independent terms (R(q) diag(s), log opacity, box extent).
2. Per view, visible Gaussians are sorted by camera depth once (a stable LSD radix sort of the float
   bits, ties by index as ``rasterize``'s stable argsort), then a counting sort bins them into tiles,
   which keeps every tile's list in depth order: no sort of (tile, Gaussian) pairs.
3. Per tile, Gaussians are composited front to back onto only the pixels of each row where
   ``o·exp(-σ) >= ALPHA_MIN`` can hold (the row's chord of that ellipse, within the bounding box, padded
   by _PAD px; the alpha test itself still decides); pixels that reach T_MIN are done, and a tile stops
   when all its pixels are. The pixels skipped are ones ``rasterize`` skips by alpha, so the tile size
   changes nothing but speed. ``exp`` is a polynomial good to 1e-8 relative (float32 is 6e-8).

The kernels exist twice, parallel (``prange``) and serial, with the same per-item functions: one thread
runs the serial twin, so no OpenMP worker threads spin on a shared CPU.

Colours come from :func:`pipeline.splat.rasterize.eval_sh` in torch before the kernels (any sh_degree it
supports, 0 to 3). The kernels run on ``torch.get_num_threads()`` numba threads, read at call time, so the
stages' ``threads`` parameter covers them too.

Convention: as :mod:`pipeline.splat.rasterize` (``cam_from_world`` is gsplat's viewmat, OpenCV axes; pixel
(i, j) has its centre at (j + 0.5, i + 0.5); quaternions (w, x, y, z)).
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch
from numba import njit, prange
from torch import Tensor

from pipeline.splat.rasterize import ALPHA_MAX, ALPHA_MIN, EPS2D, EXTEND_MAX, T_MIN, eval_sh

TILE = 16
"""Tile side in pixels of the forward path (only speed depends on it: see the module docstring)."""

LOG_ALPHA_MIN = math.log(ALPHA_MIN)
_PAD = 0.01  # px of slack on a footprint's row span: a pre-filter, the test on alpha decides
_LOG2E = 1.4426950408889634
_LN2_HI, _LN2_LO = 0.693145751953125, 1.4286068203094173e-06  # ln 2 split so n·ln2_hi is exact
_POW2 = 2.0 ** np.arange(-64, 2, dtype=np.float64)  # 2^n for n in [-64, 1]
# Fields of the projection record [B, N, _P]:
_MX, _MY, _CA, _CB, _CC, _Z, _RX, _RY = range(8)
_P = 8
_Q = 11  # fields of the per-Gaussian record: M (9), log opacity, extend
# Fields of the depth-sorted pack [B, N, _G] the compositing reads:
_G = 12  # mx, my, conic a, b, c, log opacity, r, g, b, z, rx, ry


@njit(cache=True, nogil=True, inline="always")
def _exp(e):  # pragma: no cover
    """exp(e) to 1e-8 relative (float32 needs 6e-8), about 3x faster than libm's: 2^n times a degree-7 Taylor."""
    n = math.floor(e * _LOG2E + 0.5)
    if n < -64.0 or n > 1.0:
        return math.exp(e)
    r = (e - n * _LN2_HI) - n * _LN2_LO  # |r| <= ln2 / 2
    p = 1.0 + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (
        1.0 / 720.0 + r * (1.0 / 5040.0)))))))
    return p * _POW2[int(n) + 64]


@njit(cache=True, nogil=True)
def _prepare_one(quats, scales, opacities, prep, n):  # pragma: no cover
    """View-independent terms of Gaussian ``n``: ``prep[n]`` = M = R(q) diag(s) (row-major), log o, extend."""
    qw, qx, qy, qz = float(quats[n, 0]), float(quats[n, 1]), float(quats[n, 2]), float(quats[n, 3])
    inv = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw, qx, qy, qz = qw * inv, qx * inv, qy * inv, qz * inv
    sx, sy, sz = float(scales[n, 0]), float(scales[n, 1]), float(scales[n, 2])
    g = prep[n]
    g[0], g[1], g[2] = (1 - 2 * (qy * qy + qz * qz)) * sx, 2 * (qx * qy - qw * qz) * sy, 2 * (qx * qz + qw * qy) * sz
    g[3], g[4], g[5] = 2 * (qx * qy + qw * qz) * sx, (1 - 2 * (qx * qx + qz * qz)) * sy, 2 * (qy * qz - qw * qx) * sz
    g[6], g[7], g[8] = 2 * (qx * qz - qw * qy) * sx, 2 * (qy * qz + qw * qx) * sy, (1 - 2 * (qx * qx + qy * qy)) * sz
    o = float(opacities[n])
    g[9] = math.log(o) if o > 0.0 else -math.inf
    # Half-size of the opacity-aware box in standard deviations: o·exp(-½k²) = ALPHA_MIN at k.
    g[10] = min(math.sqrt(2.0 * math.log(o / ALPHA_MIN)), EXTEND_MAX) if o >= ALPHA_MIN else 0.0


@njit(cache=True, nogil=True)
def _project_one(means, opacities, prep, viewmats, Ks, width, height, near, far, eps2d, out, b, n
                 ):  # pragma: no cover
    """EWA projection of Gaussian ``n`` into view ``b``: ``out[b, n]``, with rx = ry = 0 where culled."""
    out[b, n, _RX] = 0.0
    out[b, n, _RY] = 0.0
    V = viewmats[b]
    mx0, my0, mz0 = float(means[n, 0]), float(means[n, 1]), float(means[n, 2])
    x = V[0, 0] * mx0 + V[0, 1] * my0 + V[0, 2] * mz0 + V[0, 3]
    y = V[1, 0] * mx0 + V[1, 1] * my0 + V[1, 2] * mz0 + V[1, 3]
    z = V[2, 0] * mx0 + V[2, 1] * my0 + V[2, 2] * mz0 + V[2, 3]
    out[b, n, _Z] = z
    o = float(opacities[n])
    if not (z > near and z < far) or not o >= ALPHA_MIN:
        return
    g = prep[n]
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = g[0], g[1], g[2], g[3], g[4], g[5], g[6], g[7], g[8]
    # M = R(q) diag(s); the camera-space covariance is (Rc M)(Rc M)ᵀ.
    K = Ks[b]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    # The Jacobian is taken at the direction clamped to 1.3x the field of view (3DGS, gsplat).
    u = min(max(x / z, -(cx / fx + 0.3 * tan_x)), (width - cx) / fx + 0.3 * tan_x)
    v = min(max(y / z, -(cy / fy + 0.3 * tan_y)), (height - cy) / fy + 0.3 * tan_y)
    j0, j2, k1, k2 = fx / z, -fx * u / z, fy / z, -fy * v / z
    # Rows of J Rc, then of J Rc M: the 2D covariance is their Gram matrix.
    a0, a1, a2 = j0 * V[0, 0] + j2 * V[2, 0], j0 * V[0, 1] + j2 * V[2, 1], j0 * V[0, 2] + j2 * V[2, 2]
    c0, c1, c2 = k1 * V[1, 0] + k2 * V[2, 0], k1 * V[1, 1] + k2 * V[2, 1], k1 * V[1, 2] + k2 * V[2, 2]
    p0, p1, p2 = a0 * m00 + a1 * m10 + a2 * m20, a0 * m01 + a1 * m11 + a2 * m21, a0 * m02 + a1 * m12 + a2 * m22
    r0, r1, r2 = c0 * m00 + c1 * m10 + c2 * m20, c0 * m01 + c1 * m11 + c2 * m21, c0 * m02 + c1 * m12 + c2 * m22
    ca = p0 * p0 + p1 * p1 + p2 * p2 + eps2d
    cc = r0 * r0 + r1 * r1 + r2 * r2 + eps2d
    cb = p0 * r0 + p1 * r1 + p2 * r2
    det = ca * cc - cb * cb
    if not det > 0.0:
        return
    mx, my = fx * x / z + cx, fy * y / z + cy
    extend = g[10]
    rx, ry = math.ceil(extend * math.sqrt(ca)), math.ceil(extend * math.sqrt(cc))
    if not (mx + rx > 0 and mx - rx < width and my + ry > 0 and my - ry < height) or (rx <= 0 and ry <= 0):
        return
    out[b, n, _MX], out[b, n, _MY] = mx, my
    out[b, n, _CA], out[b, n, _CB], out[b, n, _CC] = cc / det, -cb / det, ca / det
    out[b, n, _RX], out[b, n, _RY] = rx, ry


@njit(cache=True, nogil=True, inline="always")
def _tile_rect(mx, my, rx, ry, tile, tiles_x, tiles_y):  # pragma: no cover
    """Tiles [x0, x1) x [y0, y1) touched by a bounding box, as ``rasterize``'s binning."""
    x0 = min(max(int(math.floor((mx - rx) / tile)), 0), tiles_x)
    x1 = min(max(int(math.ceil((mx + rx) / tile)), 0), tiles_x)
    y0 = min(max(int(math.floor((my - ry) / tile)), 0), tiles_y)
    y1 = min(max(int(math.ceil((my + ry) / tile)), 0), tiles_y)
    return x0, x1, y0, y1


@njit(cache=True, nogil=True)
def _depth_order(proj, b, order):  # pragma: no cover
    """Visible Gaussians of view ``b`` sorted by depth into ``order`` (stable); returns how many."""
    N = proj.shape[1]
    k = 0
    for n in range(N):
        if proj[b, n, _RX] > 0 or proj[b, n, _RY] > 0:
            order[k] = n
            k += 1
    # LSD radix sort, 4 passes of 8 bits, on the float32 bits made monotone (sign flip trick); stable.
    z = np.empty(k, np.float32)
    for i in range(k):
        z[i] = proj[b, order[i], _Z]
    keys = z.view(np.uint32).copy()
    for i in range(k):
        bits = keys[i]
        keys[i] = bits ^ np.uint32(0xFFFFFFFF) if bits >> np.uint32(31) else bits | np.uint32(0x80000000)
    idx = order[:k].copy()
    tmp_keys = np.empty(k, np.uint32)
    tmp_idx = np.empty(k, order.dtype)
    count = np.empty(257, np.int64)
    for shift in range(0, 32, 8):
        count[:] = 0
        for i in range(k):
            count[((keys[i] >> np.uint32(shift)) & np.uint32(255)) + 1] += 1
        for d in range(256):
            count[d + 1] += count[d]
        for i in range(k):
            d = (keys[i] >> np.uint32(shift)) & np.uint32(255)
            j = count[d]
            count[d] = j + 1
            tmp_keys[j] = keys[i]
            tmp_idx[j] = idx[i]
        keys, tmp_keys = tmp_keys, keys
        idx, tmp_idx = tmp_idx, idx
    order[:k] = idx
    return k


@njit(cache=True, nogil=True)
def _sort_and_count_view(proj, prep, colors, tile, tiles_x, tiles_y, pack, nvis, counts, b):  # pragma: no cover
    """View ``b``: its visible Gaussians depth-sorted into ``pack[b]``, and how many touch each tile."""
    order = np.empty(proj.shape[1], np.int64)
    k = _depth_order(proj, b, order)
    nvis[b] = k
    for i in range(k):
        n = order[i]
        mx, my, rx, ry = proj[b, n, _MX], proj[b, n, _MY], proj[b, n, _RX], proj[b, n, _RY]
        p = pack[b, i]
        p[0], p[1], p[2], p[3], p[4] = mx, my, proj[b, n, _CA], proj[b, n, _CB], proj[b, n, _CC]
        p[5], p[6], p[7], p[8] = prep[n, 9], colors[b, n, 0], colors[b, n, 1], colors[b, n, 2]
        p[9], p[10], p[11] = proj[b, n, _Z], rx, ry
        x0, x1, y0, y1 = _tile_rect(mx, my, rx, ry, tile, tiles_x, tiles_y)
        for ty in range(y0, y1):
            for tx in range(x0, x1):
                counts[b, ty * tiles_x + tx] += 1


@njit(cache=True, nogil=True)
def _fill_tiles_view(pack, nvis, tile, tiles_x, tiles_y, offsets, pairs, b):  # pragma: no cover
    """View ``b``'s tile lists (indices into ``pack[b]``), depth order kept: ``pairs[offsets[t]:offsets[t + 1]]``."""
    n_tiles = tiles_x * tiles_y
    cursor = offsets[b * n_tiles:(b + 1) * n_tiles].copy()
    for i in range(nvis[b]):
        p = pack[b, i]
        x0, x1, y0, y1 = _tile_rect(p[0], p[1], p[10], p[11], tile, tiles_x, tiles_y)
        for ty in range(y0, y1):
            for tx in range(x0, x1):
                t = ty * tiles_x + tx
                pairs[cursor[t]] = i
                cursor[t] += 1


@njit(cache=True, nogil=True, fastmath={"contract"})  # FMAs: rounding-level changes, 20% faster
def _composite_tile(pack, pairs, offsets, tile, tiles_x, tiles_y, width, height, alpha_max, background,
                    rgb, depth, alpha, t):  # pragma: no cover
    """Front-to-back compositing of tile ``t`` (flat over views) into rgb, depth and alpha."""
    n_tiles = tiles_x * tiles_y
    b, tt = t // n_tiles, t % n_tiles
    px0, py0 = (tt % tiles_x) * tile, (tt // tiles_x) * tile
    px1, py1 = min(px0 + tile, width), min(py0 + tile, height)
    tw, th = px1 - px0, py1 - py0
    T = np.ones(th * tw)  # transmittance; 0 marks a finished pixel
    acc = np.zeros((5, th * tw))  # r, g, b, depth, alpha
    active = tw * th
    for s in range(offsets[t], offsets[t + 1]):
        p = pack[b, pairs[s]]
        mx, my, ca, cb, cc, logo = float(p[0]), float(p[1]), float(p[2]), float(p[3]), float(p[4]), float(p[5])
        thr = logo - LOG_ALPHA_MIN  # alpha >= ALPHA_MIN <=> σ <= thr, σ = ½a dx² + b dx dy + ½c dy²
        neg_det = cb * cb - ca * cc  # < 0: the conic is positive definite
        if thr < 0.0 or neg_det >= 0.0:
            continue
        # Rows where some dx has σ <= thr (|dy| <= dy_max), within the bounding box and the tile.
        dy_max = math.sqrt(2.0 * ca * thr / -neg_det) + _PAD
        ry = min(float(p[11]), dy_max)
        i0, i1 = max(py0, int(math.ceil(my - ry - 0.5))), min(py1, int(math.floor(my + ry - 0.5)) + 1)
        rx = float(p[10])
        j0, j1 = max(px0, int(math.floor(mx - rx))), min(px1, int(math.ceil(mx + rx)))
        if j0 >= j1 or i0 >= i1:
            continue
        cr, cg, cbl, cz = float(p[6]), float(p[7]), float(p[8]), float(p[9])
        ha, hc, inv_a, two_a_thr = 0.5 * ca, 0.5 * cc, 1.0 / ca, 2.0 * ca * thr
        for i in range(i0, i1):
            dy = i + 0.5 - my
            # The row's span with σ <= thr, from ½a dx² + (b dy) dx + ½c dy² - thr <= 0, padded.
            disc = dy * dy * neg_det + two_a_thr
            if disc < 0.0:
                continue
            half = math.sqrt(disc) * inv_a + _PAD
            centre = mx - 0.5 - cb * dy * inv_a
            ja, jb = max(j0, int(math.ceil(centre - half))), min(j1, int(math.floor(centre + half)) + 1)
            e_row = logo - hc * dy * dy
            bdy = cb * dy
            row = (i - py0) * tw - px0
            for j in range(ja, jb):
                Tp = T[row + j]
                if Tp == 0.0:
                    continue
                dx = j + 0.5 - mx
                e = e_row - dx * (ha * dx + bdy)
                if e < LOG_ALPHA_MIN:
                    continue
                a = min(_exp(e), alpha_max)
                nT = Tp * (1.0 - a)
                if nT <= T_MIN:  # the pixel stops before the Gaussian that would saturate it
                    T[row + j] = 0.0
                    active -= 1
                    continue
                w = a * Tp
                acc[0, row + j] += w * cr
                acc[1, row + j] += w * cg
                acc[2, row + j] += w * cbl
                acc[3, row + j] += w * cz
                acc[4, row + j] += w
                T[row + j] = nT
        if active == 0:
            break
    for i in range(th):
        for j in range(tw):
            q = i * tw + j
            bgw = 1.0 - acc[4, q]
            rgb[b, py0 + i, px0 + j, 0] = acc[0, q] + bgw * background[0]
            rgb[b, py0 + i, px0 + j, 1] = acc[1, q] + bgw * background[1]
            rgb[b, py0 + i, px0 + j, 2] = acc[2, q] + bgw * background[2]
            depth[b, py0 + i, px0 + j] = acc[3, q]
            alpha[b, py0 + i, px0 + j] = acc[4, q]


# The pipeline twice, parallel and serial: numba's threading layer (OpenMP here) keeps its threads
# spinning after a parallel loop, which costs a shared CPU even at one thread; the serial twin never
# starts them. Keep the two bodies identical but for prange/range.
@njit(cache=True, nogil=True, parallel=True)
def _render_parallel(means, quats, scales, opacities, viewmats, Ks, colors, width, height, near, far, eps2d,
                     tile, alpha_max, background, proj, pack, rgb, depth, alpha):  # pragma: no cover
    B, N = proj.shape[0], proj.shape[1]
    tiles_x, tiles_y = (width + tile - 1) // tile, (height + tile - 1) // tile
    n_tiles = tiles_x * tiles_y
    prep = np.empty((N, _Q))
    for n in prange(N):
        _prepare_one(quats, scales, opacities, prep, n)
    for i in prange(B * N):
        _project_one(means, opacities, prep, viewmats, Ks, width, height, near, far, eps2d, proj, i // N, i % N)
    nvis = np.zeros(B, np.int64)
    counts = np.zeros((B, n_tiles), np.int64)
    for b in prange(B):
        _sort_and_count_view(proj, prep, colors, tile, tiles_x, tiles_y, pack, nvis, counts, b)
    offsets = np.zeros(B * n_tiles + 1, np.int64)
    offsets[1:] = np.cumsum(counts.ravel())
    pairs = np.empty(offsets[-1], np.int32)
    for b in prange(B):
        _fill_tiles_view(pack, nvis, tile, tiles_x, tiles_y, offsets, pairs, b)
    for t in prange(B * n_tiles):
        _composite_tile(pack, pairs, offsets, tile, tiles_x, tiles_y, width, height, alpha_max, background,
                        rgb, depth, alpha, t)


@njit(cache=True, nogil=True)
def _render_serial(means, quats, scales, opacities, viewmats, Ks, colors, width, height, near, far, eps2d,
                   tile, alpha_max, background, proj, pack, rgb, depth, alpha):  # pragma: no cover
    B, N = proj.shape[0], proj.shape[1]
    tiles_x, tiles_y = (width + tile - 1) // tile, (height + tile - 1) // tile
    n_tiles = tiles_x * tiles_y
    prep = np.empty((N, _Q))
    for n in range(N):
        _prepare_one(quats, scales, opacities, prep, n)
    for i in range(B * N):
        _project_one(means, opacities, prep, viewmats, Ks, width, height, near, far, eps2d, proj, i // N, i % N)
    nvis = np.zeros(B, np.int64)
    counts = np.zeros((B, n_tiles), np.int64)
    for b in range(B):
        _sort_and_count_view(proj, prep, colors, tile, tiles_x, tiles_y, pack, nvis, counts, b)
    offsets = np.zeros(B * n_tiles + 1, np.int64)
    offsets[1:] = np.cumsum(counts.ravel())
    pairs = np.empty(offsets[-1], np.int32)
    for b in range(B):
        _fill_tiles_view(pack, nvis, tile, tiles_x, tiles_y, offsets, pairs, b)
    for t in range(B * n_tiles):
        _composite_tile(pack, pairs, offsets, tile, tiles_x, tiles_y, width, height, alpha_max, background,
                        rgb, depth, alpha, t)


def _numpy32(x: Tensor) -> np.ndarray:
    return np.ascontiguousarray(x.detach().to("cpu", torch.float32).numpy())


def _threads() -> int:
    """torch's thread count now (the stages' ``threads`` knob), capped at what numba started with."""
    return max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS))


@torch.no_grad()
def rasterize_forward(means: Tensor,  # [N, 3]
                      quats: Tensor,  # [N, 4] wxyz
                      scales: Tensor,  # [N, 3] activated
                      opacities: Tensor,  # [N] activated
                      sh: Tensor,  # [N, K, 3]
                      cam_from_world: Tensor,  # [B, 4, 4]
                      Ks: Tensor,  # [B, 3, 3] or [3, 3]
                      width: int, height: int, sh_degree: int = 0, background: Tensor | None = None,  # [3]
                      near: float = 0.01, far: float = 1e10, eps2d: float = EPS2D, tile: int = TILE,
                      alpha_max: float = ALPHA_MAX) -> tuple[Tensor, Tensor, Tensor]:
    """Render B views like :func:`pipeline.splat.rasterize.rasterize`, forward only, on the CPU.

    Arguments are ``rasterize``'s (``chunk`` has no counterpart; ``tile`` only changes speed). Inputs may
    be any float dtype or device; they are read as float32 on the CPU.

    Returns:
        rgb [B, H, W, 3] (plus background·(1 - alpha)), accumulated depth [B, H, W] (Σ wᵢ zᵢ), alpha
        [B, H, W] (Σ wᵢ), float32 CPU tensors.
    """
    if cam_from_world.ndim != 3 or cam_from_world.shape[1:] != (4, 4):
        raise ValueError(f"cam_from_world must be [B, 4, 4], got {list(cam_from_world.shape)}")
    B, N = cam_from_world.shape[0], means.shape[0]
    if Ks.ndim == 2:
        Ks = Ks.expand(B, 3, 3)
    if tuple(Ks.shape) != (B, 3, 3):
        raise ValueError(f"Ks must be [3, 3] or [B, 3, 3] with B={B}, got {list(Ks.shape)}")
    if int(tile) < 1 or int(width) < 1 or int(height) < 1:
        raise ValueError(f"tile, width and height must be positive, got {tile}, {width}, {height}")
    tile, width, height = int(tile), int(width), int(height)
    viewmats = cam_from_world.detach().to("cpu", torch.float64)
    cam_centers = torch.linalg.inv(viewmats)[:, :3, 3].to(torch.float32)
    means32 = means.detach().to("cpu", torch.float32)
    # Degree 0 is view-independent: one [1, N, 3] row of colours serves every view.
    dirs = means32[None] if sh_degree == 0 else means32[None] - cam_centers[:, None, :]
    colors = eval_sh(sh.detach().to("cpu", torch.float32), dirs, sh_degree)
    colors = np.broadcast_to(colors.numpy(), (B, N, 3))
    opac = _numpy32(opacities)
    proj = np.empty((B, N, _P), np.float32)
    pack = np.empty((B, N, _G), np.float32)
    bg = np.zeros(3) if background is None else background.detach().to("cpu", torch.float64).reshape(3).numpy()
    rgb = np.empty((B, height, width, 3), np.float32)
    depth = np.empty((B, height, width), np.float32)
    alpha = np.empty((B, height, width), np.float32)
    args = (_numpy32(means), _numpy32(quats), _numpy32(scales), opac, np.ascontiguousarray(viewmats.numpy()),
            np.ascontiguousarray(Ks.detach().to("cpu", torch.float64).numpy()), colors, width, height, float(near),
            float(far), float(eps2d), tile, float(alpha_max), np.ascontiguousarray(bg), proj, pack, rgb, depth, alpha)
    threads = _threads()
    if threads == 1:
        _render_serial(*args)
    else:
        numba.set_num_threads(threads)
        _render_parallel(*args)
    return torch.from_numpy(rgb), torch.from_numpy(depth), torch.from_numpy(alpha)
