"""Image quality (PSNR, SSIM) with an optional exclusion mask, and novel-pose sampling for the checks."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from safeset.conventions import make_pose, so3_exp

_SSIM_C1, _SSIM_C2 = 0.01**2, 0.03**2


def _blur_matrix(n: int, size: int = 11, sigma: float = 1.5, dtype: torch.dtype = torch.float32) -> Tensor:
    """[n, n] matrix that convolves a length-n signal with a normalised Gaussian, zero padded."""
    x = torch.arange(size, dtype=dtype) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    g = g / g.sum()
    offset = torch.arange(n)[None, :] - torch.arange(n)[:, None] + size // 2  # column - row + half
    inside = (offset >= 0) & (offset < size)
    return torch.where(inside, g[offset.clamp(0, size - 1)], torch.zeros((), dtype=dtype))


def ssim_map(a: Tensor, b: Tensor) -> Tensor:
    """Per-pixel SSIM [B, H, W] of images [B, H, W, 3] in [0, 1] (11x11 Gaussian window, σ = 1.5).

    Borders use zero padding, as the 3DGS reference implementation does. The separable blur is two
    banded matrix products, much cheaper on the CPU (forward and backward) than a grouped convolution.
    """
    B, H, W, C = a.shape
    gh = _blur_matrix(H, dtype=a.dtype).to(a.device)
    gw = _blur_matrix(W, dtype=a.dtype).to(a.device)
    x, y = a.permute(0, 3, 1, 2), b.permute(0, 3, 1, 2)
    stats = gh @ torch.stack([x, y, x * x, y * y, x * y]) @ gw.T  # [5, B, C, H, W]
    mu_x, mu_y = stats[0], stats[1]
    sxx = stats[2] - mu_x**2
    syy = stats[3] - mu_y**2
    sxy = stats[4] - mu_x * mu_y
    s = ((2 * mu_x * mu_y + _SSIM_C1) * (2 * sxy + _SSIM_C2)) / ((mu_x**2 + mu_y**2 + _SSIM_C1) * (sxx + syy + _SSIM_C2))
    return s.mean(1)


def masked_mean(x: Tensor, keep: Tensor | None) -> Tensor:
    """Mean of x [B, H, W, ...] over pixels where keep [H, W] (or [B, H, W]) is True; all if None."""
    if keep is None:
        return x.mean()
    w = keep.to(x.dtype)
    w = w.expand(x.shape[:3]) if w.ndim == 2 else w
    while w.ndim < x.ndim:
        w = w[..., None]
    w = w.expand_as(x)
    return (x * w).sum() / w.sum().clamp_min(1.0)


def psnr(a: Tensor, b: Tensor, keep: Tensor | None = None) -> float:
    """PSNR (dB) of images [B, H, W, 3] in [0, 1] over the kept pixels, pooled over the batch."""
    mse = float(masked_mean((a.float() - b.float()) ** 2, keep))
    return 10.0 * math.log10(1.0 / max(mse, 1e-12))


def psnr_per_view(a: Tensor, b: Tensor, keep: Tensor | None = None) -> list[float]:
    return [psnr(a[i:i + 1], b[i:i + 1], keep if keep is None or keep.ndim == 2 else keep[i:i + 1])
            for i in range(a.shape[0])]


def ssim(a: Tensor, b: Tensor, keep: Tensor | None = None) -> float:
    """Mean SSIM of images [B, H, W, 3] over the kept pixels."""
    return float(masked_mean(ssim_map(a.float(), b.float()), keep))


def perturb_poses(world_from_eef: np.ndarray,  # [F, 4, 4]
                  n: int, max_translation: float, max_rotation_deg: float, rng: np.random.Generator,
                  min_height: float = 0.03) -> np.ndarray:
    """``n`` eef poses [n, 4, 4] off the demo paths: a random demo pose moved by a uniformly random offset
    in the ball of radius ``max_translation`` and rotated about a random axis by up to
    ``max_rotation_deg`` (about the eef origin). Poses whose eef would sit below ``min_height`` are redrawn.
    """
    out = []
    while len(out) < n:
        T = world_from_eef[rng.integers(len(world_from_eef))]
        d = rng.normal(size=3)
        offset = d / np.linalg.norm(d) * max_translation * rng.uniform() ** (1 / 3)
        axis = rng.normal(size=3)
        angle = np.deg2rad(max_rotation_deg) * rng.uniform()
        R = so3_exp(axis / np.linalg.norm(axis) * angle) @ T[:3, :3]
        p = T[:3, 3] + offset
        if p[2] < min_height:
            continue
        out.append(make_pose(R, p))
    return np.stack(out)


def side_by_side(*images: np.ndarray, gap: int = 2) -> np.ndarray:
    """Concatenate uint8 images [H, W, 3] horizontally with a white gap."""
    H = images[0].shape[0]
    sep = np.full((H, gap, 3), 255, np.uint8)
    parts: list[np.ndarray] = []
    for i, im in enumerate(images):
        if i:
            parts.append(sep)
        parts.append(im)
    return np.concatenate(parts, axis=1)


def to_uint8(x: Tensor) -> np.ndarray:
    """Float images [..., 3] in [0, 1] to uint8 numpy."""
    return (x.detach().clamp(0, 1) * 255).round().to(torch.uint8).cpu().numpy()
