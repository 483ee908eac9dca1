"""The frames SfM sees: names, images and robot poses, collected from episodes, stationary ones dropped.

Convention: image names are ``<episode>/<frame:05d>.png``; ``world_from_eef`` 4x4 in the robot base frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass
class Frames:
    """The frames SfM sees, with their robot poses."""

    names: list[str]  # "<episode>/<frame:05d>.png"
    images: np.ndarray  # [N, H, W, 3] uint8
    world_from_eef: np.ndarray  # [N, 4, 4]
    episode: np.ndarray  # [N] int, index of the episode
    frame: np.ndarray  # [N] int, frame index within the episode
    time: np.ndarray | None = None  # [N] float, the frame's timestamp (s; None: not known)

    def __len__(self) -> int:
        return len(self.names)

    def subset(self, idx: np.ndarray) -> Frames:
        """The frames at indices ``idx`` [K] (order kept)."""
        idx = np.asarray(idx, int)
        return Frames([self.names[i] for i in idx], self.images[idx], self.world_from_eef[idx], self.episode[idx],
                      self.frame[idx], None if self.time is None else self.time[idx])


def drop_stationary(frames: Frames, min_translation_m: float, min_rotation_deg: float) -> tuple[Frames, int]:
    """Skip frames whose eef pose is within both thresholds of a frame already kept.

    A robot holding still, or demos that all end at the same grasp, give many views from one pose: they add
    no parallax, cost matching and mapping time, and sets of identical views make COLMAP's global bundle
    adjustment singular (points seen only from one pose have no depth). Frames are visited in order, so the
    first frame of every pause is kept.

    Returns:
        The kept frames and how many were skipped.
    """
    if min_translation_m <= 0 and min_rotation_deg <= 0:
        return frames, 0
    pos = frames.world_from_eef[:, :3, 3]
    rot = frames.world_from_eef[:, :3, :3]
    cos_min = np.cos(np.deg2rad(min_rotation_deg))
    keep: list[int] = []
    for i in range(len(frames)):
        if keep:
            k = np.asarray(keep)
            near = np.linalg.norm(pos[k] - pos[i], axis=1) <= min_translation_m
            # cos(angle) of R_k^T R_i from the trace, no log needed for a threshold.
            cos_ang = (np.einsum("kab,ab->k", rot[k], rot[i]) - 1.0) / 2.0
            if np.any(near & (cos_ang >= cos_min)):
                continue
        keep.append(i)
    return frames.subset(np.asarray(keep)), len(frames) - len(keep)


def collect_frames(episodes: list[Any], stride: int = 1) -> Frames:
    """Every ``stride``-th frame of ``episodes`` (:class:`pipeline.demo_store.Episode`), in time order."""
    if stride < 1:
        raise ValueError(f"frame stride must be >= 1, got {stride}")
    names, imgs, poses, ep_idx, fr_idx, times = [], [], [], [], [], []
    for e_i, ep in enumerate(episodes):
        idx = np.arange(0, ep.length, stride)
        imgs.append(np.asarray(ep.images[idx]))
        poses.append(np.asarray(ep.world_from_eef)[idx])
        names += [f"{ep.name}/{t:05d}.png" for t in idx]
        ep_idx.append(np.full(len(idx), e_i))
        fr_idx.append(idx)
        times.append(np.asarray(ep.timestamps, np.float64)[idx])
    return Frames(names, np.concatenate(imgs), np.concatenate(poses), np.concatenate(ep_idx),
                  np.concatenate(fr_idx), np.concatenate(times))


__all__ = ["Frames", "collect_frames", "drop_stationary"]
