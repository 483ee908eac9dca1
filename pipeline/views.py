"""View scorers: camera poses -> (RECOG, depth at the goal pixel), from a renderer, an encoder and RECOG.

A renderer is anything with ``render(world_from_cam [B, 4, 4], K, W, H)`` returning an object with
``rgb`` ([B, H, W, 3], uint8 or float in [0, 1], numpy or torch) and ``depth`` ([B, H, W]): the splat
(`pipeline.splat.SplatRenderer`, what the pipeline uses) and the ground-truth ray caster
(`pipeline.synthetic.TabletopScene`, for checks) both are.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from pipeline.scoring import ViewScorer, project_goal


class Renderer(Protocol):
    def render(self, world_from_cam: np.ndarray, K: np.ndarray, width: int, height: int) -> Any: ...


def _numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def to_uint8(rgb: Any) -> np.ndarray:
    """uint8 [B, H, W, 3] from uint8 or float-in-[0, 1] images (numpy or torch)."""
    rgb = _numpy(rgb)
    if rgb.dtype == np.uint8:
        return rgb
    return np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)


def depth_at(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """depth [B, H, W] sampled at pixel coordinates uv [B, 2] (nearest pixel); inf outside the image."""
    B, H, W = depth.shape
    u = np.floor(uv[:, 0])
    v = np.floor(uv[:, 1])
    inside = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    out = np.full(B, np.inf)
    b = np.flatnonzero(inside)
    out[b] = depth[b, v[b].astype(int), u[b].astype(int)]
    return out


def make_view_scorer(renderer: Renderer, embed: Callable[[np.ndarray], np.ndarray],
                     recog: Callable[[np.ndarray], np.ndarray], K: np.ndarray, width: int, height: int,
                     goal: np.ndarray) -> ViewScorer:
    """Render each camera pose, embed the view with the frozen encoder, score its recognizability.

    Args:
        renderer: see the module docstring.
        embed: uint8 images [B, H, W, 3] -> embeddings [B, D] (the policy's frozen encoder).
        recog: embeddings [B, D] -> calibrated RECOG [B] in (0, 1].
        K, width, height: the policy camera's intrinsics and image size.
        goal: [3] goal point; its pixel's rendered depth tells occlusion.
    """

    def scorer(world_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out = renderer.render(world_from_cam, K, width, height)
        rgb = to_uint8(out.rgb)
        if rgb.ndim == 3:
            rgb = rgb[None]
        depth = _numpy(out.depth).reshape(len(rgb), height, width)
        uv, _ = project_goal(world_from_cam, goal, K)
        return np.asarray(recog(embed(rgb)), np.float64), depth_at(depth, uv)

    return scorer
