"""Static-region masks for eye-in-hand streams: the gripper moves with the camera, so it never changes.

Features on the gripper poison SfM (they match perfectly across frames but belong to no static 3D point)
and its pixels must not drive the splat loss. A pixel whose colour barely changes over the whole stream
is static; a small morphological clean-up removes speckle and fills holes.

Convention: a mask is ``bool [H, W]`` with True = static (exclude). pycolmap reads the opposite (white =
keep), see :func:`colmap_mask_image`. A mask is in the pixels of the images it was made from (a mask file: the
demo images as recorded, distorted by the lens); :func:`undistort_mask` resamples it into the pinhole the sfm
and splat stages work in.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal, get_args

import numpy as np
from scipy import ndimage

from pipeline.io import NO_INPUT, outside_input
from safeset.camera import CameraModel
from safeset.errors import ConfigError, SafesetInputError


class MaskError(SafesetInputError):
    """A mask file that does not fit the images, or demo images a static mask cannot be made from."""

__all__ = ["MASK_SOURCES", "MaskConfig", "MaskError", "MaskSource", "colmap_mask_image", "iou", "load_mask", "resolve_mask",
           "save_mask", "static_mask", "undistort_mask"]


MaskSource = Literal["auto", "file", "none"]
MASK_SOURCES: tuple[str, ...] = get_args(MaskSource)


@dataclass
class MaskConfig:
    """Which pixels are static (the gripper in an eye-in-hand view) and must not drive features or losses."""

    source: MaskSource = "auto"
    """`auto`: detect pixels whose colour barely changes across the stream; `file`: read `path`; `none`: no mask."""
    path: str = str(NO_INPUT)
    """`file`: a PNG of the image size, non-zero (white) = static, in the demo images' pixels as recorded (through
    the lens). The placeholder `inputs/none` (or empty) names no file: dvc.yaml depends on this path, so a changed
    mask file reruns the stage."""
    threshold: float = 4.0
    """`auto`: a pixel is static when its colour's standard deviation over the stream is below this many grey
    levels (0-255)."""
    dilate_px: int = 1
    """Grow the mask by this many pixels (descriptors straddling the gripper's edge are excluded too)."""

    def __post_init__(self) -> None:
        if self.source not in MASK_SOURCES:
            raise ConfigError(f"mask.source must be one of {list(MASK_SOURCES)}, got {self.source!r}")
        if self.source == "file" and outside_input(self.path) is None:
            raise ConfigError("mask.source='file' needs mask.path")
        if self.threshold <= 0 or self.dilate_px < 0:
            raise ConfigError(f"mask.threshold must be > 0 and dilate_px >= 0, got {self.threshold}, {self.dilate_px}")


def resolve_mask(cfg: MaskConfig, images: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """The static mask ``bool [H, W]`` that ``cfg`` asks for (all False for `none`).

    Args:
        cfg: mask options.
        images: [N, H, W, 3] uint8 stream (used by `auto`).
        image_size: (W, H).
    """
    W, H = image_size
    if cfg.source == "none":
        return np.zeros((H, W), bool)
    if cfg.source == "file":
        mask = load_mask(cfg.path, image_size)
        if cfg.dilate_px > 0 and mask.any():
            mask = ndimage.binary_dilation(mask, structure=_disk(cfg.dilate_px))
        return mask
    return static_mask(images, threshold=cfg.threshold, dilate_px=cfg.dilate_px)


def static_mask(
    images: np.ndarray,  # [N, H, W, 3] uint8
    threshold: float = 4.0,
    max_frames: int = 256,
    open_px: int = 1,
    close_px: int = 2,
    dilate_px: int = 0,
    min_area_frac: float = 0.002,
    max_static_frac: float = 0.5,
) -> np.ndarray:
    """Pixels whose colour barely changes across the stream: ``bool [H, W]``, True = static (exclude).

    Args:
        images: the eye-in-hand stream (all episodes concatenated), uint8 RGB.
        threshold: a pixel is static when the standard deviation of its colour over the frames, averaged
            over the channels, is below this many grey levels (0-255).
        max_frames: evenly spaced frames used at most (the statistic converges fast; this bounds memory).
        open_px: radius of the opening that removes isolated static specks (0 = none).
        close_px: radius of the closing that fills small holes in static regions (0 = none).
        dilate_px: grow the mask by this many pixels, so SIFT descriptors that straddle the gripper's
            edge are excluded too (0 = none).
        min_area_frac: connected static regions smaller than this fraction of the image are dropped.
        max_static_frac: raise if more than this fraction of the image is static (a frozen stream or a
            camera that never moved would otherwise mask everything).

    Raises:
        ValueError: fewer than 2 frames, a bad shape, or an implausibly large static area.
    """
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"images must have shape [N, H, W, 3], got {tuple(images.shape)}")
    n = images.shape[0]
    if n < 2:
        raise ValueError(f"a static mask needs at least 2 frames, got {n}")
    idx = np.unique(np.linspace(0, n - 1, min(n, max_frames)).round().astype(int))
    frames = images[idx].astype(np.float32)
    std = frames.std(axis=0).mean(axis=-1)  # [H, W]
    mask = std < threshold
    if open_px > 0:
        mask = ndimage.binary_opening(mask, structure=_disk(open_px))
    if close_px > 0:
        # Pad so a region touching the border is not eroded away from it by the closing.
        pad = close_px + 1
        mask = ndimage.binary_closing(np.pad(mask, pad, mode="edge"), structure=_disk(close_px))[pad:-pad, pad:-pad]
    labels, count = ndimage.label(mask)
    if count:
        areas = ndimage.sum(mask, labels, index=np.arange(1, count + 1))
        keep = np.concatenate([[False], areas >= min_area_frac * mask.size])
        mask = keep[labels]
    if dilate_px > 0 and mask.any():
        mask = ndimage.binary_dilation(mask, structure=_disk(dilate_px))
    frac = float(mask.mean())
    if frac > max_static_frac:
        raise MaskError(f"{frac:.0%} of the image is static (threshold {threshold} grey levels over {len(idx)} "
                         f"frames): does the camera move? Lower the threshold or give a mask file")
    return mask


def undistort_mask(mask: np.ndarray, camera: CameraModel, pinhole: CameraModel) -> np.ndarray:
    """``mask`` [H, W] bool of ``camera``'s images resampled (nearest) into the pinhole ``pinhole`` (usually
    :func:`pipeline.camera.undistorted_pinhole` of ``camera``), its size: ``[pinhole.height, pinhole.width]``.

    Pixels of ``pinhole`` whose ray misses ``camera``'s image (none for the undistorted pinhole, whose pixels all
    lie inside the distorted image; some for a wider one) hold no data and are masked too. The same pinhole as
    ``camera`` returns ``mask`` unchanged (a copy).
    """
    from pipeline.camera import undistort_images

    mask = np.asarray(mask, bool)
    if mask.shape != (camera.height, camera.width):
        raise MaskError(f"mask is {mask.shape[1]}x{mask.shape[0]}, the camera's images are {camera.width}x"
                        f"{camera.height}")
    if camera.is_pinhole and camera == type(camera)(K=pinhole.K, width=pinhole.width, height=pinhole.height):
        return mask.copy()
    out = undistort_images(mask[None].astype(np.uint8), camera, pinhole, nearest=True)[0] > 0
    u, v = np.meshgrid(np.arange(pinhole.width) + 0.5, np.arange(pinhole.height) + 0.5)
    rays = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1) @ np.linalg.inv(pinhole.K).T
    uv, valid = camera.project(rays)
    with np.errstate(invalid="ignore"):
        inside = valid & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
    return out | ~inside.reshape(out.shape)


def _disk(radius: int) -> np.ndarray:
    yy, xx = np.mgrid[-radius:radius + 1, -radius:radius + 1]
    return yy * yy + xx * xx <= radius * radius


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two bool masks of the same shape (1.0 when both are empty)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    if a.shape != b.shape:
        raise ValueError(f"mask shapes differ: {a.shape} vs {b.shape}")
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)


def colmap_mask_image(mask: np.ndarray, scale: int = 1) -> np.ndarray:
    """The uint8 image pycolmap wants for ``mask`` [H, W] bool: 0 where static (no features), 255 elsewhere,
    upscaled by an integer ``scale`` (nearest) to match upscaled frames."""
    keep = np.where(np.asarray(mask, bool), 0, 255).astype(np.uint8)
    if scale > 1:
        keep = np.repeat(np.repeat(keep, scale, axis=0), scale, axis=1)
    return keep


def save_mask(path: str | Path, mask: np.ndarray) -> None:
    """Write ``mask`` [H, W] bool as a PNG, white = static (the convention of :func:`load_mask`)."""
    from PIL import Image

    Image.fromarray(np.where(np.asarray(mask, bool), 255, 0).astype(np.uint8)).save(path, format="PNG")


def load_mask(path: str | Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """Read a mask PNG (any non-zero pixel = static) as ``bool [H, W]``; check it is ``size`` = (W, H)."""
    from PIL import Image

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"mask file '{path}' does not exist")
    img = np.asarray(Image.open(path).convert("L"))
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        raise MaskError(f"mask file '{path}' is {img.shape[1]}x{img.shape[0]}, the images are {size[0]}x{size[1]}")
    return img > 0
