"""Camera-robot time offsets: robot-side streams resampled at the frames' times plus an offset.

A real recording stamps its frames and its robot poses on two clocks, or with two latencies (exposure and
transport on the camera side, the controller's state publishing on the robot's): the pose stored with frame i
is then not the pose the frame was exposed at. On a moving wrist even one frame of offset biases hand-eye by
millimetres and a tenth of a degree or more, and a few frames make the alignment refuse the recording.

Convention: ``offset_s`` > 0 means the robot stream lags the images: the pose at which frame i (time t_i) was
exposed is the robot's record at t_i + offset_s. :func:`resample_robot_streams` applies it to an episode (the
demos stage's ``demos.time_offset_s``); the sfm stage measures it (:func:`pipeline.sfm.align.time_offset_search`).

Poses are interpolated on SE(3) as position (linear) and orientation (``scipy.spatial.transform.Slerp``)
separately, which is what a robot's state stream sampled faster than the motion changes supports.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from pipeline.demo_store import DemoError, Episode
from safeset.conventions import make_pose


def interpolate_poses(times: np.ndarray, poses: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Poses [K, 4, 4] at times ``at`` [K] from a track ``poses`` [T, 4, 4] stamped ``times`` [T] (strictly
    increasing): positions linear, orientations by slerp; ``at`` must lie within [times[0], times[-1]]."""
    times, at = np.asarray(times, np.float64), np.asarray(at, np.float64)
    poses = np.asarray(poses, np.float64)
    if np.any(np.diff(times) <= 0):
        raise ValueError("pose times must be strictly increasing")
    if len(at) and (at.min() < times[0] - 1e-9 or at.max() > times[-1] + 1e-9):
        raise ValueError(f"times [{at.min():.3f}, {at.max():.3f}] s are outside the track's "
                         f"[{times[0]:.3f}, {times[-1]:.3f}] s")
    at = np.clip(at, times[0], times[-1])
    pos = np.stack([np.interp(at, times, poses[:, k, 3]) for k in range(3)], axis=1)
    rot = Slerp(times, Rotation.from_matrix(poses[:, :3, :3]))(at).as_matrix()
    return make_pose(rot, pos)


def shifted_frames(times: np.ndarray, offset_s: float) -> np.ndarray:
    """Which frames [T] bool keep a robot record at t + ``offset_s`` within the stream's span."""
    times = np.asarray(times, np.float64)
    shifted = times + offset_s
    return (shifted >= times[0] - 1e-9) & (shifted <= times[-1] + 1e-9)


def resample_robot_streams(ep: Episode, offset_s: float) -> Episode:
    """``ep`` with its robot-side streams (``world_from_eef``, ``gripper``, ``actions``) resampled at each
    frame's time + ``offset_s`` (module convention); frames whose shifted time falls outside the recording are
    dropped (with their images, timestamps and depth). Offset 0 returns ``ep`` itself.

    Raises:
        DemoError: naming the episode, when its timestamps repeat or fewer than 2 frames would remain.
    """
    if offset_s == 0.0:
        return ep
    t = np.asarray(ep.timestamps, np.float64)
    if np.any(np.diff(t) <= 0):
        raise DemoError("timestamps must increase strictly to resample the robot streams at a time offset "
                        "(demos.time_offset_s)", episode=ep.name, key="timestamps")
    keep = shifted_frames(t, offset_s)
    if keep.sum() < 2:
        raise DemoError(f"demos.time_offset_s = {offset_s:g} s leaves {int(keep.sum())} of {ep.length} frames with a "
                        f"robot record (the episode spans {t[-1] - t[0]:.3f} s)", episode=ep.name, key="timestamps")
    at = t[keep] + offset_s

    def linear(x: np.ndarray) -> np.ndarray:
        x = np.asarray(x)
        cols = [np.interp(at, t, x[:, k].astype(np.float64)) for k in range(x.shape[1])]
        return np.stack(cols, axis=1).astype(x.dtype) if cols else x[keep]

    return replace(ep, images=ep.images[keep], world_from_eef=interpolate_poses(t, ep.world_from_eef, at),
                   gripper=linear(ep.gripper), actions=linear(ep.actions), timestamps=t[keep],
                   depth=None if ep.depth is None else ep.depth[keep])


__all__ = ["interpolate_poses", "resample_robot_streams", "shifted_frames"]
