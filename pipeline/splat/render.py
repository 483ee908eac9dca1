"""Batched rendering of a :class:`GaussianSplat` from robot-frame camera poses: the API later stages use.

Two backends with the same conventions and (to float precision) the same image:

- ``"cpu"``: :mod:`pipeline.splat.rasterize`, pure PyTorch, differentiable, runs anywhere. When nothing
  needs gradients (``SplatRenderer.render``, or :func:`render` under no-grad or on leaves that do not
  require grad) and numba is installed, :mod:`pipeline.splat.forward` renders the same image (to float32
  rounding) several times faster.
- ``"cuda"``: gsplat's ``rasterization`` (imported only when used; gsplat compiles its CUDA kernels on
  first use). ``"auto"`` picks it when CUDA is available and gsplat is installed.

Convention: ``world_from_cam`` [B, 4, 4] maps OpenCV camera coordinates (x right, y down, z forward) to
the robot base frame; gsplat's ``viewmats`` are its inverses.
"""

from __future__ import annotations

import importlib.util
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from pipeline.splat.model import GaussianSplat
from pipeline.splat.rasterize import ALPHA_MAX, ALPHA_MIN, EPS2D, project, rasterize

Backend = Literal["auto", "cpu", "cuda"]

DEPTH_MIN_ALPHA = 0.5
"""Pixels with less accumulated opacity than this get depth = inf ("the splat has nothing here")."""
SURFACE_OPACITY = 0.5
""":func:`surface_depth_toward`: the surface along a ray is where its accumulated opacity reaches this."""


@dataclass
class SplatConfidence:
    """Per-view signals that separate "unfamiliar view" from "the splat has no data here"."""

    coverage: Tensor  # [B] mean accumulated alpha over the image, in [0, 1]
    camera_distance: Tensor  # [B] metres from the view's centre to the nearest training camera centre
    camera_angle_deg: Tensor  # [B] angle between the view's axis and that nearest camera's axis

    def to_dict(self) -> dict[str, list[float]]:
        return {k: getattr(self, k).detach().cpu().tolist()
                for k in ("coverage", "camera_distance", "camera_angle_deg")}


@dataclass
class SplatRender:
    """A batch of rendered views."""

    rgb: Tensor  # [B, H, W, 3] float32 in [0, 1]
    depth: Tensor  # [B, H, W] expected camera z (metres); inf where alpha < DEPTH_MIN_ALPHA
    alpha: Tensor  # [B, H, W] accumulated opacity in [0, 1]
    confidence: SplatConfidence


def cuda_available() -> bool:
    """True when the CUDA backend can run: a CUDA device and an importable gsplat."""
    return torch.cuda.is_available() and importlib.util.find_spec("gsplat") is not None


def resolve_backend(backend: Backend) -> Literal["cpu", "cuda"]:
    """The concrete backend for ``backend``; a clear error when ``"cuda"`` cannot run."""
    if backend == "auto":
        return "cuda" if cuda_available() else "cpu"
    if backend == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError("splat backend 'cuda' needs a CUDA device, and torch sees none; use 'cpu' or 'auto'")
        if importlib.util.find_spec("gsplat") is None:
            raise RuntimeError("splat backend 'cuda' needs gsplat (`pip install gsplat`); use 'cpu' or 'auto'")
        return "cuda"
    if backend != "cpu":
        raise ValueError(f"splat backend must be 'auto', 'cpu' or 'cuda', got {backend!r}")
    return "cpu"


def forward_available() -> bool:
    """True when the numba forward path of the "cpu" backend can run (numba is importable)."""
    return importlib.util.find_spec("numba") is not None


def _needs_grad(*tensors: Tensor) -> bool:
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def _as_tensor(x: np.ndarray | Tensor, device: torch.device, dtype: torch.dtype) -> Tensor:
    if isinstance(x, Tensor):
        return x.to(device=device, dtype=dtype)
    return torch.as_tensor(np.asarray(x), device=device, dtype=dtype)


def rasterize_splat(splat: GaussianSplat, cam_from_world: Tensor, Ks: Tensor, width: int, height: int,
                    backend: Literal["cpu", "cuda"], background: Tensor | None = None, near: float = 0.01,
                    ) -> tuple[Tensor, Tensor, Tensor, dict]:
    """Raw differentiable render of ``splat`` (tensors on the backend's device).

    Returns:
        rgb [B, H, W, 3] (with background), accumulated depth [B, H, W], alpha [B, H, W], and a dict
        with ``means2d`` [B, N, 2] (call ``retain_grad()`` before backward for view-space gradients) and
        ``radii`` [B, N] (max of the two half-sizes; 0 where culled).
    """
    if backend == "cuda":
        from gsplat import rasterization

        B = cam_from_world.shape[0]
        bg = None if background is None else background.expand(B, 3)
        colors, alphas, meta = rasterization(
            splat.means, splat.quats, splat.scales, splat.opacities, splat.sh, cam_from_world.contiguous(),
            Ks.contiguous(), width, height, near_plane=near, eps2d=EPS2D, sh_degree=splat.sh_degree, packed=False,
            backgrounds=bg, render_mode="RGB+D", rasterize_mode="classic")
        radii = meta["radii"]
        radii = radii.max(dim=-1).values if radii.ndim == 3 else radii
        return colors[..., :3], colors[..., 3], alphas[..., 0], {"means2d": meta["means2d"], "radii": radii}
    out = rasterize(splat.means, splat.quats, splat.scales, splat.opacities, splat.sh, cam_from_world, Ks,
                    width, height, sh_degree=splat.sh_degree, background=background, near=near,
                    alpha_max=ALPHA_MAX)
    return out.rgb, out.depth, out.alpha, {"means2d": out.means2d, "radii": out.radii.max(dim=-1).values}


def confidence(splat: GaussianSplat, world_from_cam: Tensor, alpha: Tensor) -> SplatConfidence:
    """Coverage and nearest-training-camera distance/angle for each of B views."""
    B = world_from_cam.shape[0]
    coverage = alpha.reshape(B, -1).mean(-1)
    centers = splat.camera_centers.to(world_from_cam)
    if centers.shape[0] == 0:
        inf = torch.full((B,), math.inf, dtype=world_from_cam.dtype, device=world_from_cam.device)
        return SplatConfidence(coverage, inf, inf.clone())
    d = torch.cdist(world_from_cam[:, :3, 3], centers)  # [B, M]
    dist, nearest = d.min(dim=1)
    axes = splat.camera_axes.to(world_from_cam)[nearest]
    cos = (axes * world_from_cam[:, :3, 2]).sum(-1).clamp(-1.0, 1.0)
    return SplatConfidence(coverage, dist, torch.rad2deg(torch.acos(cos)))


def render(splat: GaussianSplat,
           world_from_cam: np.ndarray | Tensor,  # [B, 4, 4] or [4, 4]
           K: np.ndarray | Tensor,  # [3, 3] or [B, 3, 3]
           width: int, height: int, backend: Backend = "auto",
           background: tuple[float, float, float] | None = None, near: float = 0.01) -> SplatRender:
    """Render the splat from B robot-frame camera poses.

    Args:
        splat: the Gaussians (moved to the backend's device here if needed).
        world_from_cam: camera poses (OpenCV axes) in the robot base frame.
        K: pinhole intrinsics in pixels, shared or one per view.
        width, height: image size in pixels.
        backend: "cpu", "cuda" or "auto" (cuda when available). On "cpu" the numba forward path renders
            when no input requires grad (or grad is disabled) and numba is installed; otherwise the
            differentiable torch rasterizer does.
        background: RGB in [0, 1] behind the Gaussians; default ``splat.meta["background"]`` or black.
        near: Gaussians closer than this camera z are culled.

    Returns:
        :class:`SplatRender` with tensors on the backend's device (float32).
    """
    kind = resolve_backend(backend)
    device = torch.device("cuda" if kind == "cuda" else "cpu")
    w2c = _as_tensor(world_from_cam, device, torch.float32)
    if w2c.ndim == 2:
        w2c = w2c[None]
    if w2c.ndim != 3 or w2c.shape[1:] != (4, 4):
        raise ValueError(f"world_from_cam must be [B, 4, 4] or [4, 4], got {list(w2c.shape)}")
    Ks = _as_tensor(K, device, torch.float32)
    Ks = Ks.expand(w2c.shape[0], 3, 3) if Ks.ndim == 2 else Ks
    if Ks.shape != (w2c.shape[0], 3, 3):
        raise ValueError(f"K must be [3, 3] or [B, 3, 3] with B={w2c.shape[0]}, got {list(Ks.shape)}")
    if splat.means.device != device:
        splat = splat.to(device)
    bg = background if background is not None else splat.meta.get("background")
    bg_t = None if bg is None else torch.as_tensor(bg, dtype=torch.float32, device=device)
    leaves = (splat.means, splat.quats, splat.log_scales, splat.logit_opacities, splat.sh, w2c, Ks)
    if kind == "cpu" and not _needs_grad(*leaves) and forward_available():
        from pipeline.splat.forward import rasterize_forward

        with torch.no_grad():
            rgb, acc_depth, alpha = rasterize_forward(
                splat.means, splat.quats, splat.scales, splat.opacities, splat.sh, torch.linalg.inv(w2c), Ks,
                width, height, sh_degree=splat.sh_degree, background=bg_t, near=near, alpha_max=ALPHA_MAX)
    else:
        rgb, acc_depth, alpha, _ = rasterize_splat(splat, torch.linalg.inv(w2c), Ks, width, height, kind, bg_t,
                                                   near)
    depth = torch.where(alpha >= DEPTH_MIN_ALPHA, acc_depth / alpha.clamp_min(1e-10),
                        torch.full_like(acc_depth, math.inf))
    return SplatRender(rgb=rgb.clamp(0.0, 1.0), depth=depth, alpha=alpha.clamp(0.0, 1.0),
                       confidence=confidence(splat, w2c, alpha))


@torch.no_grad()
def surface_depth_toward(splat: GaussianSplat,
                         world_from_cam: np.ndarray | Tensor,  # [B, 4, 4]
                         point: np.ndarray,  # [3] world point
                         K: np.ndarray,  # [3, 3] pinhole intrinsics: the pixel footprint
                         width: int, height: int, near: float = 0.01) -> np.ndarray:
    """Camera z [B] of the splat's first surface on each camera's ray through ``point``: the depth of the
    Gaussian at which the opacity accumulated front to back at the point's pixel reaches
    :data:`SURFACE_OPACITY` (the median depth); inf where it never does or the point is not in front.

    The expected depth a render gives (Σ wᵢzᵢ / Σ wᵢ) is pulled towards the camera by faint floaters,
    which a textureless scene leaves in front of everything; a surface needs half the pixel's opacity.
    Each Gaussian's alpha at the pixel is the rasterizer's (EWA projection, ``min(ALPHA_MAX, o·exp(-σ))``,
    skipped below ALPHA_MIN), evaluated at the centre of the pixel the point falls in.
    """
    device = splat.means.device
    w2c = torch.as_tensor(np.asarray(world_from_cam, np.float64).reshape(-1, 4, 4), dtype=torch.float32,
                          device=device)
    cam_from_world = torch.linalg.inv(w2c)
    Ks = torch.as_tensor(np.asarray(K, np.float64), dtype=torch.float32, device=device).expand(len(w2c), 3, 3)
    pt = torch.as_tensor(np.asarray(point, np.float64), dtype=torch.float32, device=device)
    pc = torch.einsum("bij,j->bi", cam_from_world[:, :3, :3], pt) + cam_from_world[:, :3, 3]  # [B, 3]
    z = pc[:, 2]
    ok = z > near
    zs = torch.where(ok, z, torch.ones_like(z))
    pix = torch.stack([Ks[:, 0, 0] * pc[:, 0] / zs + Ks[:, 0, 2], Ks[:, 1, 1] * pc[:, 1] / zs + Ks[:, 1, 2]], -1)
    centre = torch.floor(pix) + 0.5  # [B, 2]
    proj = project(splat.means, splat.quats, splat.scales, splat.opacities, cam_from_world, Ks, width, height,
                   EPS2D, near)
    d = centre[:, None, :] - proj.means2d  # [B, N, 2]
    a, b, c = proj.conics.unbind(-1)
    sigma = 0.5 * (a * d[..., 0] ** 2 + c * d[..., 1] ** 2) + b * d[..., 0] * d[..., 1]
    alpha = (splat.opacities[None] * torch.exp(-sigma)).clamp(max=ALPHA_MAX)
    alpha = torch.where((proj.radii.amax(-1) > 0) & (sigma >= 0) & (alpha >= ALPHA_MIN), alpha,
                        torch.zeros_like(alpha))
    depths, order = torch.sort(torch.where(alpha > 0, proj.depths, torch.full_like(alpha, math.inf)), dim=-1)
    opacity = 1.0 - torch.cumprod(1.0 - torch.gather(alpha, 1, order), dim=-1)  # accumulated, front to back
    reached = opacity >= SURFACE_OPACITY
    first = reached.float().argmax(-1)
    out = torch.where(reached.any(-1) & ok, depths.gather(1, first[:, None])[:, 0], torch.full_like(z, math.inf))
    return out.double().cpu().numpy()


class SplatRenderer:
    """A loaded splat plus rendering defaults, for the embed and score stages.

    Example::

        renderer = SplatRenderer.from_ply("artifacts/splat/splat.ply")
        images = renderer.render_uint8(world_from_eef @ renderer.eef_from_cam)  # [B, H, W, 3] uint8
    """

    def __init__(self, splat: GaussianSplat, backend: Backend = "auto", max_batch: int = 8) -> None:
        """Args:
            splat: the Gaussians.
            backend: "cpu", "cuda" or "auto".
            max_batch: views rendered per call of the rasterizer (bounds CPU memory).
        """
        self.backend = resolve_backend(backend)
        device = "cuda" if self.backend == "cuda" else "cpu"
        self.splat = splat.detach().to(device)
        self.max_batch = int(max_batch)

    @classmethod
    def from_ply(cls, path: str, backend: Backend = "auto", max_batch: int = 8) -> SplatRenderer:
        from pipeline.splat.model import load_ply

        return cls(load_ply(path), backend=backend, max_batch=max_batch)

    @property
    def eef_from_cam(self) -> np.ndarray | None:
        """The [4, 4] camera mount the splat was trained with (None if not recorded)."""
        T = self.splat.meta.get("eef_from_cam")
        return None if T is None else np.asarray(T, np.float64)

    @property
    def K(self) -> np.ndarray | None:
        """The [3, 3] training intrinsics (None if not recorded)."""
        K = self.splat.meta.get("K")
        return None if K is None else np.asarray(K, np.float64)

    @property
    def image_size(self) -> tuple[int, int] | None:
        """(W, H) of the training images (None if not recorded)."""
        if "width" not in self.splat.meta:
            return None
        return int(self.splat.meta["width"]), int(self.splat.meta["height"])

    def _defaults(self, K: np.ndarray | Tensor | None, width: int | None, height: int | None
                  ) -> tuple[np.ndarray | Tensor, int, int]:
        K = self.K if K is None else K
        size = self.image_size
        width = width if width is not None else (size[0] if size else None)
        height = height if height is not None else (size[1] if size else None)
        if K is None or width is None or height is None:
            raise ValueError("K, width and height must be given: the splat records no training camera")
        return K, int(width), int(height)

    @torch.no_grad()
    def render(self, world_from_cam: np.ndarray | Tensor,  # [B, 4, 4]
               K: np.ndarray | Tensor | None = None, width: int | None = None, height: int | None = None
               ) -> SplatRender:
        """Render B views in batches of ``max_batch``; K, width, height default to the training camera's."""
        K, width, height = self._defaults(K, width, height)
        poses = world_from_cam if world_from_cam.ndim == 3 else world_from_cam[None]
        parts = []
        for i in range(0, poses.shape[0], self.max_batch):
            Ki = K[i:i + self.max_batch] if np.ndim(K) == 3 else K
            parts.append(render(self.splat, poses[i:i + self.max_batch], Ki, width, height, self.backend))
        if len(parts) == 1:
            return parts[0]
        return SplatRender(
            rgb=torch.cat([p.rgb for p in parts]), depth=torch.cat([p.depth for p in parts]),
            alpha=torch.cat([p.alpha for p in parts]),
            confidence=SplatConfidence(*(torch.cat([getattr(p.confidence, k) for p in parts])
                                         for k in ("coverage", "camera_distance", "camera_angle_deg"))))

    def depth_toward(self, world_from_cam: np.ndarray, point: np.ndarray, K: np.ndarray | None = None,
                     width: int | None = None, height: int | None = None) -> np.ndarray:
        """:func:`surface_depth_toward` [B] in batches of ``max_batch``: the depth of the first surface on
        each camera's ray through ``point`` (the score stage's occlusion test)."""
        K, width, height = self._defaults(K, width, height)
        poses = np.asarray(world_from_cam, np.float64).reshape(-1, 4, 4)
        return np.concatenate([surface_depth_toward(self.splat, poses[i:i + self.max_batch], point, np.asarray(K),
                                                    width, height)
                               for i in range(0, len(poses), self.max_batch)]) if len(poses) else np.zeros(0)

    def render_uint8(self, world_from_cam: np.ndarray | Tensor,  # [B, 4, 4]
                     K: np.ndarray | Tensor | None = None, width: int | None = None, height: int | None = None
                     ) -> np.ndarray:
        """Rendered RGB as uint8 [B, H, W, 3] (the demo store's image layout)."""
        rgb = self.render(world_from_cam, K, width, height).rgb
        return (rgb * 255.0).round().clamp(0, 255).to(torch.uint8).cpu().numpy()
