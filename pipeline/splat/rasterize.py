"""A differentiable 3D Gaussian rasterizer in pure PyTorch (the CPU backend).

It follows gsplat's ``rasterization`` (classic mode) step for step so that the CPU and CUDA backends
give the same image for the same scene:

1. EWA projection: camera-space covariance ``R Σ Rᵀ``, the Jacobian of the pinhole projection at the
   mean (with the mean's direction clamped to 1.3x the field of view, as 3DGS and gsplat do, so the
   linearisation stays sane for Gaussians at the image border), plus a 0.3 px² dilation of the 2D
   covariance so every Gaussian covers at least about a pixel.
2. An opacity-aware bounding box per Gaussian (outside it ``o·exp(-½dᵀΣ⁻¹d) < 1/255``), binned into
   square tiles; within each tile Gaussians are sorted front to back by camera depth.
3. Front-to-back compositing per pixel: ``alpha = min(ALPHA_MAX, o·exp(-½dᵀΣ⁻¹d))``, skipped below
   1/255, weights ``alpha·T``, stopping a pixel before the Gaussian that would drop T to 1e-4.

The compositing is vectorised over (tile, pixel, Gaussian) in chunks of depth-sorted Gaussians, with
tiles dropped from later chunks once they run out of Gaussians or all their pixels are saturated.
Autograd provides the backward pass (checked by gradcheck in tests/test_splat.py).

Convention: ``cam_from_world`` is gsplat's "viewmat" (world-to-camera, OpenCV axes: x right, y down,
z forward); pixel (i, j) has its centre at (j + 0.5, i + 0.5); quaternions are (w, x, y, z) as in
gsplat and the 3DGS PLY, not the (x, y, z, w) of ``safeset.conventions``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

ALPHA_MIN = 1.0 / 255.0
"""Gaussians contributing less than this alpha at a pixel are skipped (3DGS, gsplat)."""
ALPHA_MAX = 0.999
"""Alpha is clamped to this value; gsplat's CUDA kernels use 0.999 (the 3DGS paper's code 0.99)."""
T_MIN = 1e-4
"""A pixel stops before the Gaussian that would bring its transmittance to this value or below."""
EPS2D = 0.3
"""Dilation (px²) added to the diagonal of every projected 2D covariance."""
EXTEND_MAX = 3.33
"""Upper bound of the bounding box half-size in standard deviations (gsplat)."""
SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154, -0.4570457994644658,
         1.445305721320277, -0.5900435899266435)


@dataclass
class Projection:
    """Gaussians projected into B views (every field per view and Gaussian)."""

    means2d: Tensor  # [B, N, 2] pixel coordinates of the projected centres
    conics: Tensor  # [B, N, 3] upper triangle (a, b, c) of the inverse dilated 2D covariance
    depths: Tensor  # [B, N] camera z of the centres
    radii: Tensor  # [B, N, 2] int64 bounding box half-sizes in pixels; 0 = culled


@dataclass
class RasterOutput:
    """What :func:`rasterize` returns."""

    rgb: Tensor  # [B, H, W, 3] composited colour plus background·(1 - alpha)
    depth: Tensor  # [B, H, W] accumulated depth Σ wᵢ zᵢ (divide by alpha for the expected depth)
    alpha: Tensor  # [B, H, W] accumulated opacity Σ wᵢ
    means2d: Tensor  # [B, N, 2] projected centres (retain_grad() on it gives view-space gradients)
    radii: Tensor  # [B, N, 2] int64 half-sizes of the bounding boxes, 0 where culled


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """Rotation matrices [..., 3, 3] from quaternions [..., 4] in (w, x, y, z) order (normalised here)."""
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(*q.shape[:-1], 3, 3)


def eval_sh(sh: Tensor, dirs: Tensor, degree: int) -> Tensor:
    """View-dependent colour from real SH coefficients, as gsplat and 3DGS: ``max(Σ cₖ Yₖ(d) + 0.5, 0)``.

    Args:
        sh: [N, K, 3] coefficients, K >= (degree + 1)².
        dirs: [B, N, 3] viewing directions (camera centre → Gaussian), not necessarily unit.
        degree: 0 to 3 (training uses 0 or 1; higher degrees render splats from other tools).

    Returns:
        [B, N, 3] colours.
    """
    if not 0 <= degree <= 3 or sh.shape[1] < (degree + 1) ** 2:
        raise ValueError(f"sh_degree must be in [0, 3] with (degree + 1)^2 <= K={sh.shape[1]}, got {degree}")
    color = (SH_C0 * sh[None, :, 0, :]).expand(dirs.shape[0], -1, -1)
    if degree == 0:
        return (color + 0.5).clamp_min(0.0)
    d = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z = d[..., 0:1], d[..., 1:2], d[..., 2:3]
    c = sh[None]
    color = color + SH_C1 * (-y * c[:, :, 1] + z * c[:, :, 2] - x * c[:, :, 3])
    if degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        color = color + (SH_C2[0] * xy * c[:, :, 4] + SH_C2[1] * yz * c[:, :, 5]
                         + SH_C2[2] * (2 * zz - xx - yy) * c[:, :, 6] + SH_C2[3] * xz * c[:, :, 7]
                         + SH_C2[4] * (xx - yy) * c[:, :, 8])
        if degree >= 3:
            color = color + (SH_C3[0] * y * (3 * xx - yy) * c[:, :, 9] + SH_C3[1] * xy * z * c[:, :, 10]
                             + SH_C3[2] * y * (4 * zz - xx - yy) * c[:, :, 11]
                             + SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * c[:, :, 12]
                             + SH_C3[4] * x * (4 * zz - xx - yy) * c[:, :, 13]
                             + SH_C3[5] * z * (xx - yy) * c[:, :, 14] + SH_C3[6] * x * (xx - 3 * yy) * c[:, :, 15])
    return (color + 0.5).clamp_min(0.0)


def project(means: Tensor,  # [N, 3]
            quats: Tensor,  # [N, 4] wxyz
            scales: Tensor,  # [N, 3] activated (positive)
            opacities: Tensor,  # [N] activated, in (0, 1)
            cam_from_world: Tensor,  # [B, 4, 4]
            Ks: Tensor,  # [B, 3, 3]
            width: int, height: int, eps2d: float = EPS2D, near: float = 0.01, far: float = 1e10,
            ) -> Projection:
    """EWA-project the Gaussians into every view and compute their opacity-aware bounding boxes."""
    R = quat_to_rotmat(quats)
    M = R * scales[:, None, :]
    cov = M @ M.transpose(-1, -2)  # [N, 3, 3]
    Rc, tc = cam_from_world[:, :3, :3], cam_from_world[:, :3, 3]
    mc = torch.einsum("bij,nj->bni", Rc, means) + tc[:, None, :]  # [B, N, 3]
    cov_c = torch.einsum("bij,njk,blk->bnil", Rc, cov, Rc)  # [B, N, 3, 3]

    x, y, z = mc.unbind(-1)
    in_depth = (z > near) & (z < far)
    # Culled Gaussians get z = 1 so that nothing below divides by zero (their gradients are masked).
    z = torch.where(in_depth, z, torch.ones_like(z))
    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    u = (x / z).clamp(-(cx / fx + 0.3 * tan_x), (width - cx) / fx + 0.3 * tan_x)
    v = (y / z).clamp(-(cy / fy + 0.3 * tan_y), (height - cy) / fy + 0.3 * tan_y)
    zero = torch.zeros_like(z)
    J = torch.stack([fx / z, zero, -fx * u / z, zero, fy / z, -fy * v / z], dim=-1).reshape(*z.shape, 2, 3)
    cov2d = J @ cov_c @ J.transpose(-1, -2)  # [B, N, 2, 2]
    a = cov2d[..., 0, 0] + eps2d
    c = cov2d[..., 1, 1] + eps2d
    b = 0.5 * (cov2d[..., 0, 1] + cov2d[..., 1, 0])
    det = a * c - b * b
    ok = in_depth & (det > 0) & (opacities[None] >= ALPHA_MIN)
    det = torch.where(ok, det, torch.ones_like(det))
    conics = torch.stack([c / det, -b / det, a / det], dim=-1)
    means2d = torch.stack([fx * x / z + cx, fy * y / z + cy], dim=-1)

    with torch.no_grad():
        extend = torch.sqrt(2.0 * torch.log(opacities.clamp_min(ALPHA_MIN) / ALPHA_MIN)).clamp_max(EXTEND_MAX)
        rx = torch.ceil(extend[None] * a.clamp_min(0).sqrt())
        ry = torch.ceil(extend[None] * c.clamp_min(0).sqrt())
        mx, my = means2d[..., 0], means2d[..., 1]
        inside = (mx + rx > 0) & (mx - rx < width) & (my + ry > 0) & (my - ry < height)
        keep = ok & inside & ((rx > 0) | (ry > 0))
        radii = torch.stack([rx, ry], dim=-1).where(keep[..., None], torch.zeros_like(means2d)).long()
    return Projection(means2d=means2d, conics=conics, depths=mc[..., 2], radii=radii)


@torch.no_grad()
def _bin_tiles(means2d: Tensor, radii: Tensor, depths: Tensor, tile: int, tiles_x: int, tiles_y: int
               ) -> tuple[Tensor, Tensor]:
    """Per-tile lists of Gaussians sorted front to back.

    Returns:
        table: [B * tiles_y * tiles_x, K] flat indices b * N + n into the [B, N] arrays, -1 padded.
        counts: [B * tiles_y * tiles_x] number of Gaussians per tile.
    """
    B, N = depths.shape
    dev = depths.device
    n_tiles = tiles_x * tiles_y
    flat_m, flat_r = means2d.reshape(-1, 2), radii.reshape(-1, 2)
    visible = (flat_r > 0).any(-1).nonzero().squeeze(-1)
    if visible.numel() == 0:
        return (torch.full((B * n_tiles, 0), -1, dtype=torch.long, device=dev),
                torch.zeros(B * n_tiles, dtype=torch.long, device=dev))
    m, r = flat_m[visible], flat_r[visible].to(flat_m.dtype)
    x0 = torch.floor((m[:, 0] - r[:, 0]) / tile).long().clamp(0, tiles_x)
    x1 = torch.ceil((m[:, 0] + r[:, 0]) / tile).long().clamp(0, tiles_x)
    y0 = torch.floor((m[:, 1] - r[:, 1]) / tile).long().clamp(0, tiles_y)
    y1 = torch.ceil((m[:, 1] + r[:, 1]) / tile).long().clamp(0, tiles_y)
    w = x1 - x0
    n = w * (y1 - y0)
    gauss = torch.repeat_interleave(visible, n)
    start = torch.cumsum(n, 0) - n
    local = torch.arange(int(n.sum()), dtype=torch.long, device=dev) - torch.repeat_interleave(start, n)
    wr = torch.repeat_interleave(w, n)
    tx = torch.repeat_interleave(x0, n) + local % wr
    ty = torch.repeat_interleave(y0, n) + local // wr
    tile_id = (gauss // N) * n_tiles + ty * tiles_x + tx
    # Rank every (view, Gaussian) by depth once, then sort the pairs by (tile, rank).
    rank = torch.empty(B * N, dtype=torch.long, device=dev)
    rank[torch.argsort(depths.reshape(-1), stable=True)] = torch.arange(B * N, device=dev)
    order = torch.argsort(tile_id * (B * N) + rank[gauss])
    tile_id, gauss = tile_id[order], gauss[order]
    counts = torch.bincount(tile_id, minlength=B * n_tiles)
    first = torch.cumsum(counts, 0) - counts
    col = torch.arange(tile_id.numel(), device=dev) - first[tile_id]
    table = torch.full((B * n_tiles, int(counts.max())), -1, dtype=torch.long, device=dev)
    table[tile_id, col] = gauss
    return table, counts


def _coefficients(m: Tensor, q: Tensor, logo: Tensor) -> Tensor:
    """Coefficients [t, 6, k] of ``log o - σ(u, v)`` in the basis [u², v², uv, u, v, 1].

    ``σ = ½a(u-mx)² + ½c(v-my)² + b(u-mx)(v-my)`` with (mx, my) = ``m`` [t, k, 2] relative to the tile
    centre, (a, b, c) = ``q`` [t, k, 3] the conic, ``logo`` [t, k] the log opacity.
    """
    a, b, c = q.unbind(-1)
    mx, my = m.unbind(-1)
    return torch.stack([-0.5 * a, -0.5 * c, -b, a * mx + b * my, c * my + b * mx,
                        logo - (0.5 * a * mx * mx + 0.5 * c * my * my + b * mx * my)], dim=1)


def _coefficients_vjp(m: Tensor, q: Tensor, d: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Gradients w.r.t. ``m`` [t, k, 2], ``q`` [t, k, 3], ``logo`` [t, k] of :func:`_coefficients`, given ``d`` [t, 6, k]."""
    a, b, c = q.unbind(-1)
    mx, my = m.unbind(-1)
    d0, d1, d2, d3, d4, d5 = d.unbind(1)
    da = -0.5 * d0 + mx * d3 - 0.5 * mx * mx * d5
    dc = -0.5 * d1 + my * d4 - 0.5 * my * my * d5
    db = -d2 + my * d3 + mx * d4 - mx * my * d5
    dmx = a * d3 + b * d4 - (a * mx + b * my) * d5
    dmy = b * d3 + c * d4 - (c * my + b * mx) * d5
    return torch.stack([dmx, dmy], -1), torch.stack([da, db, dc], -1), d5


class _Composite(torch.autograd.Function):
    """Front-to-back compositing of per-tile depth-sorted Gaussian lists, with an analytic backward.

    Forward evaluates ``alpha = min(alpha_max, exp(log o - σ))`` for chunks of each tile's list with one
    batched matmul (σ is a quadratic form in the pixel coordinates, so the basis [u², v², uv, u, v, 1]
    times per-Gaussian coefficients gives it; coordinates are relative to the tile centre to keep
    float32 cancellation small). Backward is the 3DGS one,
    ``∂L/∂αₖ = Tₖ (fₖ·g) - Σ_{j>k} wⱼ (fⱼ·g) / (1 - αₖ)`` with ``wₖ = αₖ Tₖ``, the suffix sums carried
    across chunks; times ``∂αₖ/∂(log o - σ) = αₖ`` (0 where alpha is clamped or skipped) this is
    ``wₖ (fₖ·g) - αₖ/(1 - αₖ) Σ_{j>k} wⱼ (fⱼ·g)``, so the forward saves w and α/(1 - α) per chunk.

    ``packed`` [M, 6 + F] holds per Gaussian: mean2d (2), conic (3), log opacity (1), features (F).
    """

    @staticmethod
    def forward(ctx: Any, packed: Tensor, table: Tensor, counts: Tensor, basis: Tensor,
                centre: Tensor, n_tiles: int, chunk: int, alpha_max: float) -> Tensor:
        P = basis.shape[0]
        T = packed.new_ones(table.shape[0], P)
        acc = packed.new_zeros(table.shape[0], P, packed.shape[1] - 6)
        alive = counts > 0
        saved = []
        for k0 in range(0, table.shape[1], chunk):
            tiles = (alive & (counts > k0)).nonzero().squeeze(-1)
            if tiles.numel() == 0:
                break
            idx = table[tiles, k0:k0 + chunk]
            pad = idx < 0
            idx = idx.clamp_min(0)
            g = packed[idx]  # [t, k, 6 + F]
            m = g[..., 0:2] - centre[tiles % n_tiles][:, None, :]
            alpha = torch.matmul(basis, _coefficients(m, g[..., 2:5], g[..., 5])).exp_()  # [t, P, k]
            skip = (alpha < ALPHA_MIN) | pad[:, None, :]
            clamped = alpha > alpha_max
            alpha.clamp_(max=alpha_max).masked_fill_(skip, 0.0)
            om = 1.0 - alpha
            T_incl = torch.cumprod(om, dim=-1).mul_(T[tiles][..., None])
            T_last = T_incl[..., -1].clone()
            # w = alpha x transmittance in front; 0 from the Gaussian that would saturate the pixel on.
            w = T_incl.masked_fill_(T_incl <= T_MIN, 0.0).div_(om).mul_(alpha)
            acc.index_add_(0, tiles, torch.bmm(w, g[..., 6:]))
            T.index_copy_(0, tiles, T_last)
            alive[tiles] = (T_last > T_MIN).any(-1)
            ratio = alpha.div_(om)
            if bool(clamped.any()):
                ratio.masked_fill_(clamped, 0.0)
                saved.append((tiles, idx, g, w, w.masked_fill(clamped, 0.0), ratio))
            else:
                saved.append((tiles, idx, g, w, w, ratio))
        ctx.saved = saved
        ctx.n_tiles = n_tiles
        ctx.save_for_backward(packed, basis, centre)
        return acc

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:
        packed, basis, centre = ctx.saved_tensors
        d_packed = torch.zeros_like(packed)
        after = grad.new_zeros(grad.shape[:2])  # Σ wⱼ (fⱼ·g) over later chunks, per pixel
        for tiles, idx, g, w, w_gated, ratio in reversed(ctx.saved):
            go = grad[tiles]  # [t, P, F]
            fg = torch.bmm(go, g[..., 6:].transpose(1, 2))  # [t, P, k]
            wfg = w * fg
            cum = torch.cumsum(wfg, dim=-1)
            total = cum[..., -1] + after[tiles]
            later = cum.neg_().add_(total[..., None])  # Σ_{j>k} (this chunk and later ones)
            d_exponent = fg.mul_(w_gated).sub_(later.mul_(ratio))
            m = g[..., 0:2] - centre[tiles % ctx.n_tiles][:, None, :]
            dm, dq, dlogo = _coefficients_vjp(m, g[..., 2:5], torch.matmul(basis.T, d_exponent))
            df = torch.bmm(w.transpose(1, 2), go)
            d = torch.cat([dm, dq, dlogo[..., None], df], dim=-1)
            d_packed.index_add_(0, idx.reshape(-1), d.reshape(-1, d.shape[-1]))
            after.index_copy_(0, tiles, total)
        return d_packed, None, None, None, None, None, None, None


def composite(means2d: Tensor,  # [B, N, 2]
              conics: Tensor,  # [B, N, 3]
              opacities: Tensor,  # [N]
              colors: Tensor,  # [B, N, C]
              depths: Tensor,  # [B, N]
              radii: Tensor,  # [B, N, 2]
              width: int, height: int, tile: int = 4, alpha_max: float = ALPHA_MAX, chunk: int = 32,
              ) -> tuple[Tensor, Tensor, Tensor]:
    """Alpha-composite projected Gaussians front to back (differentiable in all float inputs).

    Args:
        tile: tile side in pixels (small tiles waste fewer evaluations on pixels outside a footprint).
        chunk: depth-sorted Gaussians per tile evaluated together; tiles that have run out of
            Gaussians or whose pixels are all saturated leave the loop early.

    Returns:
        colour [B, H, W, C] (no background), accumulated depth [B, H, W], alpha [B, H, W].
    """
    B, N, C = colors.shape
    tiles_x, tiles_y = math.ceil(width / tile), math.ceil(height / tile)
    kw = {"dtype": means2d.dtype, "device": means2d.device}
    table, counts = _bin_tiles(means2d.detach(), radii, depths.detach(), tile, tiles_x, tiles_y)
    iy, ix = torch.meshgrid(torch.arange(tile, **kw), torch.arange(tile, **kw), indexing="ij")
    u, v = ix.reshape(-1) + 0.5 - tile / 2, iy.reshape(-1) + 0.5 - tile / 2
    basis = torch.stack([u * u, v * v, u * v, u, v, torch.ones_like(u)], dim=-1)  # [P, 6]
    ty, tx = torch.meshgrid(torch.arange(tiles_y, **kw), torch.arange(tiles_x, **kw), indexing="ij")
    centre = torch.stack([tx.reshape(-1), ty.reshape(-1)], dim=-1) * tile + tile / 2  # [n_tiles, 2]
    # Features composited per Gaussian: colour, depth, and 1 (whose sum is the accumulated alpha).
    feats = torch.cat([colors, depths[..., None], torch.ones_like(depths)[..., None]], dim=-1)
    packed = torch.cat([means2d, conics, torch.log(opacities)[None, :, None].expand(B, N, 1), feats], dim=-1)
    acc = _Composite.apply(packed.reshape(B * N, -1), table, counts, basis, centre, tiles_x * tiles_y,
                           int(chunk), float(alpha_max))
    img = acc.reshape(B, tiles_y, tiles_x, tile, tile, C + 2).permute(0, 1, 3, 2, 4, 5)
    img = img.reshape(B, tiles_y * tile, tiles_x * tile, C + 2)[:, :height, :width]
    return img[..., :C], img[..., C], img[..., C + 1]


def rasterize(means: Tensor,  # [N, 3]
              quats: Tensor,  # [N, 4] wxyz
              scales: Tensor,  # [N, 3] activated
              opacities: Tensor,  # [N] activated
              sh: Tensor,  # [N, K, 3]
              cam_from_world: Tensor,  # [B, 4, 4]
              Ks: Tensor,  # [B, 3, 3] or [3, 3]
              width: int, height: int, sh_degree: int = 0, background: Tensor | None = None,  # [3]
              near: float = 0.01, far: float = 1e10, eps2d: float = EPS2D, tile: int = 4,
              alpha_max: float = ALPHA_MAX, chunk: int = 32) -> RasterOutput:
    """Render B views of a Gaussian scene on the CPU (or any device), differentiably.

    Arguments mirror gsplat's ``rasterization`` with activated scales and opacities, SH colours and
    ``render_mode="RGB+D"``.
    """
    if Ks.ndim == 2:
        Ks = Ks.expand(cam_from_world.shape[0], 3, 3)
    proj = project(means, quats, scales, opacities, cam_from_world, Ks, width, height, eps2d, near, far)
    cam_centers = torch.linalg.inv(cam_from_world)[:, :3, 3]
    colors = eval_sh(sh, means[None] - cam_centers[:, None, :], sh_degree)
    rgb, depth, alpha = composite(proj.means2d, proj.conics, opacities, colors, proj.depths, proj.radii,
                                  width, height, tile=tile, alpha_max=alpha_max, chunk=chunk)
    if background is not None:
        rgb = rgb + (1.0 - alpha)[..., None] * background.to(rgb.dtype)
    return RasterOutput(rgb=rgb, depth=depth, alpha=alpha, means2d=proj.means2d, radii=proj.radii)
