"""Gaussian splat of the demo scene in the robot frame: container, PLY I/O, rendering, training.

Public API (what the embed and score stages use)::

    from pipeline.splat import SplatRenderer, load_ply, render
    renderer = SplatRenderer.from_ply("artifacts/splat/splat.ply")   # backend "auto": cuda if available
    out = renderer.render(world_from_cam, K, W, H)                   # SplatRender(rgb, depth, alpha, confidence)
    images = renderer.render_uint8(world_from_cam)                   # uint8 [B, H, W, 3], training K/size
"""

from pipeline.splat.model import GaussianSplat, SplatFileError, load_ply, save_ply
from pipeline.splat.render import SplatConfidence, SplatRender, SplatRenderer, cuda_available, render

__all__ = ["GaussianSplat", "SplatConfidence", "SplatFileError", "SplatRender", "SplatRenderer", "cuda_available",
           "load_ply", "render", "save_ply"]
