"""Image arrays as the pipeline passes them: numpy of numpy or torch, uint8 of float-in-[0, 1].

Both :mod:`pipeline.views` (the score stage's views) and :mod:`pipeline.camera` (renders through a lens) use
these; numpy only, so importing them adds no stage dependency.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def as_numpy(x: Any) -> np.ndarray:
    """numpy of a numpy or torch array (a torch tensor is detached and moved to the CPU)."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def to_uint8(rgb: Any) -> np.ndarray:
    """uint8 [B, H, W, 3] from uint8 or float-in-[0, 1] images (numpy or torch)."""
    rgb = as_numpy(rgb)
    if rgb.dtype == np.uint8:
        return rgb
    return np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)
