"""Initial Gaussians: from aligned SfM points, from dataset depth, or random in the camera frusta.

Real eye-in-hand data often gives SfM too few points (small, textureless sim images), so the stage
falls back to back-projected depth when the dataset stores it (the synthetic default does) and to
random points inside the training frusta otherwise; it reports which path ran.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from pipeline.splat.model import GaussianSplat, rgb_to_sh0


def splat_from_points(points: np.ndarray,  # [N, 3] world frame
                      colors: np.ndarray,  # [N, 3] in [0, 1]
                      sh_degree: int, opacity: float = 0.1, scale_factor: float = 1.0,
                      max_scale: float | None = None) -> GaussianSplat:
    """Isotropic Gaussians at ``points``, sized by the mean distance to their 3 nearest neighbours.

    Args:
        opacity: initial opacity of every Gaussian.
        scale_factor: multiplies the neighbour distance.
        max_scale: upper bound of the initial standard deviation (metres).
    """
    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 4:
        raise ValueError(f"need at least 4 points [N, 3] to initialise a splat, got shape {points.shape}")
    dist, _ = cKDTree(points).query(points, k=4)
    d = np.sqrt((dist[:, 1:] ** 2).mean(1)).clip(1e-5) * scale_factor
    if max_scale is not None:
        d = d.clip(max=max_scale)
    n = len(points)
    k = (sh_degree + 1) ** 2
    sh = torch.zeros(n, k, 3)
    sh[:, 0] = rgb_to_sh0(torch.as_tensor(np.clip(colors, 0, 1), dtype=torch.float32))
    quats = torch.zeros(n, 4)
    quats[:, 0] = 1.0
    return GaussianSplat(
        means=torch.as_tensor(points, dtype=torch.float32),
        quats=quats,
        log_scales=torch.log(torch.as_tensor(d, dtype=torch.float32))[:, None].repeat(1, 3),
        logit_opacities=torch.full((n,), float(np.log(opacity / (1 - opacity)))),
        sh=sh,
    )


def voxel_dedup(points: np.ndarray, colors: np.ndarray, voxel: float, max_points: int,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One point per occupied voxel (mean position and colour), then at most ``max_points`` at random."""
    if voxel > 0 and len(points):
        keys = np.floor(points / voxel).astype(np.int64)
        _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        inv = inv.reshape(-1)
        p = np.zeros((len(counts), 3))
        c = np.zeros((len(counts), 3))
        np.add.at(p, inv, points)
        np.add.at(c, inv, colors)
        points, colors = p / counts[:, None], c / counts[:, None]
    if len(points) > max_points:
        idx = rng.choice(len(points), max_points, replace=False)
        points, colors = points[idx], colors[idx]
    return points, colors


def points_from_depth(images: np.ndarray,  # [F, H, W, 3] uint8
                      depths: np.ndarray,  # [F, H, W] camera z, inf/0 = none
                      world_from_cam: np.ndarray,  # [F, 4, 4]
                      K: np.ndarray,  # [3, 3]
                      exclude: np.ndarray | None = None,  # [H, W] bool, True = not scene (gripper)
                      pixel_stride: int = 4, max_depth: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Back-project every ``pixel_stride``-th pixel with valid depth into the world: points, colours [0, 1]."""
    F_, H, W = depths.shape
    v, u = np.mgrid[pixel_stride // 2:H:pixel_stride, pixel_stride // 2:W:pixel_stride]
    keep = np.ones(u.shape, bool) if exclude is None else ~exclude[v, u]
    u, v = u[keep], v[keep]
    rays = np.stack([u + 0.5, v + 0.5, np.ones_like(u, dtype=float)], -1) @ np.linalg.inv(K).T  # [P, 3], z = 1
    pts, cols = [], []
    for f in range(F_):
        z = depths[f, v, u].astype(np.float64)
        ok = np.isfinite(z) & (z > 0) & (z < max_depth)
        pc = rays[ok] * z[ok, None]
        pts.append(pc @ world_from_cam[f, :3, :3].T + world_from_cam[f, :3, 3])
        cols.append(images[f, v[ok], u[ok]].astype(np.float64) / 255.0)
    return np.concatenate(pts), np.concatenate(cols)


def points_in_frusta(world_from_cam: np.ndarray,  # [F, 4, 4]
                     K: np.ndarray, width: int, height: int, n: int, near: float, far: float,
                     rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniformly inside random training frusta between ``near`` and ``far``, grey-ish colours."""
    f = rng.integers(len(world_from_cam), size=n)
    uv1 = np.stack([rng.uniform(0, width, n), rng.uniform(0, height, n), np.ones(n)], -1)
    # Uniform in volume along each ray: density grows with z².
    z = (rng.uniform(near**3, far**3, n)) ** (1 / 3)
    pc = (uv1 @ np.linalg.inv(K).T) * z[:, None]
    pts = np.einsum("nij,nj->ni", world_from_cam[f, :3, :3], pc) + world_from_cam[f, :3, 3]
    return pts, rng.uniform(0.3, 0.7, (n, 3))


def filter_points(points: np.ndarray,  # [N, 3]
                  colors: np.ndarray,  # [N, 3]
                  world_from_cam: np.ndarray,  # [F, 4, 4]
                  K: np.ndarray, width: int, height: int, min_views: int = 2, max_depth: float = 3.0,
                  knn: int = 8, std_ratio: float = 2.0, max_cameras: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Drop SfM outliers: points seen by fewer than ``min_views`` training frusta (within ``max_depth``),
    then points whose mean distance to their ``knn`` neighbours is beyond mean + ``std_ratio`` x std."""
    idx = np.linspace(0, len(world_from_cam) - 1, min(len(world_from_cam), max_cameras)).round().astype(int)
    seen = np.zeros(len(points), np.int64)
    for T in world_from_cam[idx]:
        pc = (points - T[:3, 3]) @ T[:3, :3]  # camera coordinates
        z = pc[:, 2]
        ok = (z > 0.01) & (z < max_depth)
        uv = pc[ok] @ K.T
        uv = uv[:, :2] / uv[:, 2:3]
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
        seen[np.flatnonzero(ok)[inside]] += 1
    keep = seen >= min(min_views, len(idx))
    points, colors = points[keep], colors[keep]
    if len(points) > knn + 1:
        dist, _ = cKDTree(points).query(points, k=knn + 1)
        mean = dist[:, 1:].mean(1)
        keep = mean <= mean.mean() + std_ratio * mean.std()
        points, colors = points[keep], colors[keep]
    return points, colors
