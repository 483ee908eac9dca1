"""Fit a Gaussian splat to posed images: L1 + D-SSIM, Adam, densification and pruning (3DGS recipe).

The loss is ``(1 - λ)·L1 + λ·(1 - SSIM)`` over the pixels outside the exclusion mask (the gripper):
masked target pixels are replaced by the (detached) render so they carry no error and SSIM windows
across the mask border see no artificial edge. Densification follows 3DGS/gsplat: Gaussians whose mean
view-space positional gradient (in NDC units) exceeds a threshold are cloned when small and split in
two when large; Gaussians with low opacity or a world-space scale beyond a fraction of the scene extent
are pruned.

Determinism: on the CPU backend with a fixed seed and torch thread count (the stage sets ``splat.threads``)
training is bit-reproducible, so the stage rewrites a byte-identical ``splat.ply``: the view order and
the split samples come from one seeded ``torch.Generator``; the rasterizer sorts by unique keys or
stably; ``index_add_`` on the CPU accumulates in index order; densification's budget cut sorts stably.
A different thread count may change BLAS summation order (last bits, then the run). On CUDA (gsplat) the
backward pass accumulates gradients with atomic adds in scheduling order, so runs agree only to float
rounding, growing with the iterations: expect the same metrics to a few 0.01 dB, not the same bytes.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal

import torch
from torch import Tensor
from tqdm import tqdm

from pipeline.splat.metrics import masked_mean, ssim_map
from pipeline.splat.model import GaussianSplat
from pipeline.splat.rasterize import quat_to_rotmat
from pipeline.splat.render import rasterize_splat
from safeset.errors import ConfigError

log = logging.getLogger("safeset.splat")

PARAM_NAMES = ("means", "quats", "log_scales", "logit_opacities", "sh0", "shN")


@dataclass
class TrainConfig:
    """Optimisation of the splat."""

    iterations: int = 1000
    """Optimisation steps."""
    batch_views: int = 1
    """Training views rendered per step."""
    ssim_lambda: float = 0.2
    """Weight λ of the D-SSIM term: loss = (1 - λ)·L1 + λ·(1 - SSIM)."""
    lr_means: float = 1.6e-4
    """Adam learning rate of the means, times the scene extent; decays exponentially to 1% at the end."""
    lr_quats: float = 1e-3
    """Adam learning rate of the rotations."""
    lr_scales: float = 5e-3
    """Adam learning rate of the log-scales."""
    lr_opacities: float = 5e-2
    """Adam learning rate of the opacity logits."""
    lr_sh0: float = 2.5e-3
    """Adam learning rate of the DC colour coefficients."""
    lr_shN: float = 1.25e-4
    """Adam learning rate of the higher SH bands."""
    densify_start: int = 100
    """First step at which Gaussians are densified and pruned."""
    densify_stop_fraction: float = 0.6
    """Densification stops after this fraction of the steps (pruning of transparent ones continues)."""
    densify_every: int = 100
    """Steps between densification/pruning rounds."""
    grad_threshold: float = 2e-4
    """Mean view-space positional gradient (NDC units) above which a Gaussian is cloned or split."""
    dense_scale: float = 0.01
    """Gaussians larger than this fraction of the scene extent are split, smaller ones cloned."""
    prune_opacity: float = 0.005
    """Gaussians less opaque than this are pruned."""
    prune_scale: float = 0.1
    """Gaussians larger than this fraction of the scene extent are pruned."""
    max_gaussians: int = 40000
    """Densification stops growing the splat beyond this many Gaussians."""
    seed: int = 0
    """Seed of the view order and of the split samples."""

    def __post_init__(self) -> None:
        for name in ("iterations", "batch_views", "densify_every", "max_gaussians"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"train.{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.ssim_lambda <= 1.0:
            raise ConfigError(f"train.ssim_lambda must be in [0, 1], got {self.ssim_lambda}")
        if not 0.0 <= self.densify_stop_fraction <= 1.0:
            raise ConfigError(f"train.densify_stop_fraction must be in [0, 1], got {self.densify_stop_fraction}")


@dataclass
class Views:
    """Posed training images of one pinhole camera ``K``: the rasterizer projects through a pinhole, so the frames
    of a distorting lens must be undistorted first (the splat stage resamples them into
    :func:`pipeline.camera.undistorted_pinhole` and passes its K)."""

    images: Tensor  # [F, H, W, 3] float32 in [0, 1], pinhole (undistorted) images
    world_from_cam: Tensor  # [F, 4, 4] float32
    K: Tensor  # [3, 3] the pinhole's intrinsics
    exclude: Tensor | None = None  # [H, W] bool, True = not part of the scene (gripper), excluded from the loss

    @property
    def width(self) -> int:
        return int(self.images.shape[2])

    @property
    def height(self) -> int:
        return int(self.images.shape[1])


def scene_extent(world_from_cam: Tensor) -> float:
    """1.1 x the largest distance of a camera centre from their mean (the 3DGS scene scale)."""
    c = world_from_cam[:, :3, 3]
    return float(1.1 * (c - c.mean(0)).norm(dim=-1).max().clamp_min(1e-3))


def image_loss(render: Tensor, target: Tensor, exclude: Tensor | None, ssim_lambda: float) -> Tensor:
    """``(1 - λ)·L1 + λ·(1 - SSIM)`` over pixels outside ``exclude`` [H, W]; images [B, H, W, 3]."""
    keep = None if exclude is None else ~exclude
    if exclude is not None:
        target = torch.where(exclude[None, :, :, None], render.detach(), target)
    l1 = masked_mean((render - target).abs(), keep)
    if ssim_lambda == 0:
        return l1
    return (1 - ssim_lambda) * l1 + ssim_lambda * (1 - masked_mean(ssim_map(render, target), keep))


class _Params:
    """The optimised tensors, their Adam optimizer, and the densification bookkeeping."""

    def __init__(self, splat: GaussianSplat, cfg: TrainConfig, extent: float, device: torch.device) -> None:
        self.device = device
        tensors = {"means": splat.means, "quats": splat.quats, "log_scales": splat.log_scales,
                   "logit_opacities": splat.logit_opacities, "sh0": splat.sh[:, :1], "shN": splat.sh[:, 1:]}
        self.p = {k: torch.nn.Parameter(v.detach().to(device, torch.float32).clone().contiguous())
                  for k, v in tensors.items()}
        lrs = {"means": cfg.lr_means * extent, "quats": cfg.lr_quats, "log_scales": cfg.lr_scales,
               "logit_opacities": cfg.lr_opacities, "sh0": cfg.lr_sh0, "shN": cfg.lr_shN}
        self.opt = torch.optim.Adam([{"params": [self.p[k]], "lr": lrs[k], "name": k} for k in PARAM_NAMES],
                                    eps=1e-15)
        self.lr_means0 = lrs["means"]
        self.reset_stats()

    @property
    def n(self) -> int:
        return int(self.p["means"].shape[0])

    def splat(self, like: GaussianSplat) -> GaussianSplat:
        return replace(like, means=self.p["means"], quats=self.p["quats"], log_scales=self.p["log_scales"],
                       logit_opacities=self.p["logit_opacities"], sh=torch.cat([self.p["sh0"], self.p["shN"]], 1))

    def reset_stats(self) -> None:
        self.grad2d = torch.zeros(self.n, device=self.device)
        self.count = torch.zeros(self.n, device=self.device)

    def update(self, fn_param: Callable[[str, Tensor], Tensor], fn_state: Callable[[Tensor], Tensor]) -> None:
        """Replace every parameter by ``fn_param(name, tensor)`` and its Adam moments by ``fn_state(moment)``."""
        for group in self.opt.param_groups:
            name = group["name"]
            old = group["params"][0]
            new = torch.nn.Parameter(fn_param(name, old.detach()).contiguous())
            state = self.opt.state.pop(old, None)
            if state:
                for key in ("exp_avg", "exp_avg_sq"):
                    state[key] = fn_state(state[key]).contiguous()
                self.opt.state[new] = state
            group["params"][0] = new
            self.p[name] = new

    def keep(self, mask: Tensor) -> None:
        self.update(lambda _, t: t[mask], lambda s: s[mask])
        self.grad2d, self.count = self.grad2d[mask], self.count[mask]

    def append(self, new: dict[str, Tensor]) -> None:
        m = next(iter(new.values())).shape[0]
        self.update(lambda name, t: torch.cat([t, new[name]]), lambda s: torch.cat([s, s.new_zeros(m, *s.shape[1:])]))
        self.grad2d = torch.cat([self.grad2d, self.grad2d.new_zeros(m)])
        self.count = torch.cat([self.count, self.count.new_zeros(m)])


def _densify(P: _Params, cfg: TrainConfig, extent: float, grow: bool, gen: torch.Generator) -> dict[str, int]:
    """One 3DGS refinement round: clone/split by positional gradient, then prune."""
    stats = {"cloned": 0, "split": 0, "pruned": 0}
    with torch.no_grad():
        if grow and P.n < cfg.max_gaussians:
            avg = P.grad2d / P.count.clamp_min(1)
            big_grad = avg > cfg.grad_threshold
            size = torch.exp(P.p["log_scales"]).max(-1).values
            small = size <= cfg.dense_scale * extent
            budget = cfg.max_gaussians - P.n
            clone = (big_grad & small).nonzero().squeeze(-1)
            split = (big_grad & ~small).nonzero().squeeze(-1)
            if clone.numel() + split.numel() > budget:
                # Keep the largest gradients within the budget.
                cand = torch.cat([clone, split])
                top = cand[torch.argsort(avg[cand], descending=True, stable=True)[:budget]]  # ties: lower index first
                is_clone = torch.zeros(P.n, dtype=torch.bool, device=P.device)
                is_clone[clone] = True
                clone, split = top[is_clone[top]], top[~is_clone[top]]
            new: dict[str, list[Tensor]] = {k: [] for k in PARAM_NAMES}
            for k in PARAM_NAMES:
                new[k].append(P.p[k][clone].detach())
            if split.numel():
                s = torch.exp(P.p["log_scales"][split])
                R = quat_to_rotmat(P.p["quats"][split])
                for _ in range(2):
                    noise = torch.randn(s.shape, generator=gen).to(P.device)
                    offset = torch.einsum("nij,nj->ni", R, s * noise)
                    new["means"].append(P.p["means"][split] + offset)
                    new["log_scales"].append(P.p["log_scales"][split] - math.log(1.6))
                    for k in ("quats", "logit_opacities", "sh0", "shN"):
                        new[k].append(P.p[k][split].detach())
            P.append({k: torch.cat(v) for k, v in new.items()})
            # The split originals are replaced by their two samples.
            keep = torch.ones(P.n, dtype=torch.bool, device=P.device)
            keep[split] = False
            P.keep(keep)
            stats["cloned"], stats["split"] = int(clone.numel()), int(split.numel())
        op = torch.sigmoid(P.p["logit_opacities"])
        too_big = torch.exp(P.p["log_scales"]).max(-1).values > cfg.prune_scale * extent
        keep = (op >= cfg.prune_opacity) & ~too_big
        stats["pruned"] = int((~keep).sum())
        if stats["pruned"]:
            P.keep(keep)
        P.reset_stats()
    return stats


def train(init: GaussianSplat, views: Views, cfg: TrainConfig, progress: bool = True,
          backend: Literal["cpu", "cuda"] = "cpu", background: Tensor | None = None,
          ) -> tuple[GaussianSplat, list[dict[str, float]]]:
    """Optimise ``init`` on ``views``.

    Returns:
        The trained splat (training cameras copied from ``init``) and a history of
        ``{"iteration", "loss", "gaussians", "time_s"}`` rows (about 50 of them).
    """
    device = torch.device("cuda" if backend == "cuda" else "cpu")
    gen = torch.Generator().manual_seed(cfg.seed)
    extent = scene_extent(views.world_from_cam)
    P = _Params(init, cfg, extent, device)
    F_ = views.images.shape[0]
    K = views.K.float().to(device)
    cam_from_world = torch.linalg.inv(views.world_from_cam.float()).to(device)
    images = views.images.to(device)
    exclude = None if views.exclude is None else views.exclude.to(device)
    bg = None if background is None else background.to(device)
    stop = int(cfg.densify_stop_fraction * cfg.iterations)
    decay = 0.01 ** (1.0 / max(cfg.iterations, 1))
    history: list[dict[str, float]] = []
    log_every = max(1, cfg.iterations // 50)
    order = torch.randperm(F_, generator=gen)
    cursor = 0
    t0 = time.perf_counter()
    bar = tqdm(range(1, cfg.iterations + 1), desc="splat train", disable=not progress, mininterval=2.0)
    running = None
    for it in bar:
        if cursor + cfg.batch_views > F_:
            order, cursor = torch.randperm(F_, generator=gen), 0
        idx = order[cursor:cursor + cfg.batch_views]
        cursor += cfg.batch_views
        splat = P.splat(init)
        rgb, _, _, meta = rasterize_splat(splat, cam_from_world[idx], K.expand(len(idx), 3, 3),
                                          views.width, views.height, backend, bg)
        means2d = meta["means2d"]
        means2d.retain_grad()
        loss = image_loss(rgb, images[idx], exclude, cfg.ssim_lambda)
        P.opt.zero_grad(set_to_none=True)
        loss.backward()
        with torch.no_grad():
            if means2d.grad is not None and it <= stop:
                # NDC units, per view: undo the loss's mean over the batch (as gsplat's strategy does).
                g = means2d.grad.clone() * len(idx)
                g[..., 0] *= views.width / 2.0
                g[..., 1] *= views.height / 2.0
                visible = meta["radii"] > 0  # [B, N]
                P.grad2d += (g.norm(dim=-1) * visible).sum(0)
                P.count += visible.sum(0)
        P.opt.step()
        for group in P.opt.param_groups:
            if group["name"] == "means":
                group["lr"] = P.lr_means0 * decay**it
        value = float(loss.detach())
        running = value if running is None else 0.95 * running + 0.05 * value
        if it >= cfg.densify_start and it % cfg.densify_every == 0 and it < cfg.iterations:
            stats = _densify(P, cfg, extent, grow=it <= stop, gen=gen)
            log.debug("step %d: %s, %d Gaussians", it, stats, P.n)
        if it % log_every == 0 or it == cfg.iterations:
            history.append({"iteration": it, "loss": running, "gaussians": P.n,
                            "time_s": round(time.perf_counter() - t0, 3)})
            bar.set_postfix(loss=f"{running:.4f}", n=P.n)
    final = P.splat(init).detach().to("cpu")
    return final, history
