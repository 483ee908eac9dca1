"""The camera-robot time offset, measured on the reconstruction (:mod:`pipeline.timing`'s convention).

A registered camera's SfM pose is when its frame was exposed; the robot pose stored with the frame may be from
a little earlier or later. :func:`time_offset_search` re-aligns the model with the robot poses resampled at
every frame's time + offset, over a range of offsets, and reports the offset at which the camera centres agree
best (the median distance between each aligned SfM centre and its robot-frame centre, over the same frames at
every offset). The hand-eye mount, when estimated, is re-estimated at each offset: an offset biases it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.sfm.align import _centre_errors, align_to_robot
from pipeline.sfm.epipolar import epipolar_check
from pipeline.sfm.errors import SfmError
from pipeline.sfm.frames import Frames
from pipeline.sfm.options import SfmOptions
from pipeline.timing import interpolate_poses

GOLDEN = (np.sqrt(5.0) - 1.0) / 2.0
REFINE_ITERATIONS = 10
"""Golden-section steps around the best grid offset (the bracket shrinks to 0.6 % of two grid steps)."""


@dataclass(frozen=True)
class PoseTrack:
    """One episode's robot poses [T, 4, 4] at ``times`` [T] (strictly increasing seconds)."""

    times: np.ndarray
    world_from_eef: np.ndarray

    @classmethod
    def from_stamps(cls, times: np.ndarray, world_from_eef: np.ndarray) -> PoseTrack:
        """The track of poses stamped ``times`` (non-decreasing): a repeated stamp keeps its first pose."""
        t = np.asarray(times, np.float64)
        first = np.concatenate([[True], np.diff(t) > 0])
        return cls(t[first], np.asarray(world_from_eef, np.float64)[first])


@dataclass(frozen=True)
class TimeOffset:
    """What :func:`time_offset_search` measured (offsets in :mod:`pipeline.timing`'s convention)."""

    offset_s: float  # the offset with the smallest residual
    residual_m: float  # the median camera-centre residual there
    residual_at_zero_m: float  # and at offset 0 (the poses as recorded)
    frames: int  # registered frames compared at every offset
    offsets_s: np.ndarray  # [K] every offset evaluated (grid, then refinement), ascending
    residuals_m: np.ndarray  # [K] the residual at each
    max_offset_s: float  # the range searched, either way

    @property
    def at_range_edge(self) -> bool:
        """The best offset is the range's end: the true one may lie beyond it."""
        return abs(self.offset_s) >= self.max_offset_s - 1e-9

    def to_dict(self) -> dict[str, float | int]:
        return {"offset_s": round(self.offset_s, 4), "residual_mm": round(1000 * self.residual_m, 4),
                "residual_at_zero_mm": round(1000 * self.residual_at_zero_m, 4), "frames": self.frames}


def offset_grid(max_offset_s: float, step_s: float) -> np.ndarray:
    """The offsets [K] a search tries first: -max_offset_s to max_offset_s in steps of ``step_s``, 0 among them."""
    n_side = max(1, int(np.ceil(max_offset_s / step_s - 1e-9)))
    return np.clip(np.arange(-n_side, n_side + 1) * step_s, -max_offset_s, max_offset_s)


def offset_step(tracks: dict[str, PoseTrack], max_offset_s: float) -> float:
    """The grid step: half the tracks' median frame period, at most ``max_offset_s``."""
    periods = [float(np.median(np.diff(tr.times))) for tr in tracks.values() if len(tr.times) > 1]
    return min(0.5 * float(np.median(periods)), max_offset_s) if periods else max_offset_s


def centre_residual_m(sfm_from_cam: dict[str, np.ndarray], world_from_eef: dict[str, np.ndarray],
                      eef_from_cam: np.ndarray | None, options: SfmOptions) -> float:
    """Median distance between the aligned SfM camera centres and the robot-frame ones (inf if no alignment)."""
    try:
        al = align_to_robot(sfm_from_cam, world_from_eef, eef_from_cam, options)
    except SfmError:
        return float("inf")
    names = sorted(sfm_from_cam)
    robot = np.stack([world_from_eef[n] for n in names]) @ al.eef_from_cam
    return float(np.median(_centre_errors(robot, np.stack([sfm_from_cam[n] for n in names]), al.robot_from_sfm)))


def time_offset_search(sfm_from_cam: dict[str, np.ndarray], frame_times: dict[str, tuple[str, float]],
                       tracks: dict[str, PoseTrack], eef_from_cam: np.ndarray | None, options: SfmOptions, *,
                       max_offset_s: float, step_s: float) -> TimeOffset:
    """The offset in [-max_offset_s, max_offset_s] at which the robot poses explain the model best.

    A grid of ``step_s`` first (about half a frame period), then golden-section refinement between the best grid
    point's neighbours. Only frames with a robot record at every offset tried are compared; the alignment is
    :func:`pipeline.sfm.align.align_to_robot` without its pose refinement (the camera centres decide).

    Args:
        sfm_from_cam: registered image name -> [4, 4] camera pose in the model (any similarity frame).
        frame_times: image name -> (its episode's key in ``tracks``, the frame's time in seconds).
        tracks: episode key -> the episode's full robot pose track.
        eef_from_cam: the mount, or None to estimate it by hand-eye at every offset.
        options: the alignment's options.

    Raises:
        SfmError: fewer than 3 registered frames keep a robot record over the whole range.
    """
    if max_offset_s <= 0 or step_s <= 0:
        raise ValueError(f"max_offset_s and step_s must be positive, got {max_offset_s}, {step_s}")
    names = [n for n in sorted(sfm_from_cam)
             if tracks[frame_times[n][0]].times[0] <= frame_times[n][1] - max_offset_s
             and frame_times[n][1] + max_offset_s <= tracks[frame_times[n][0]].times[-1]]
    if len(names) < 3:
        raise SfmError(f"only {len(names)} registered frames have robot poses {max_offset_s:g} s before and after "
                       "them: too few to measure the camera-robot time offset; lower sfm.time_offset_max_s, or set "
                       "it to 0 to skip the check")
    model = {n: sfm_from_cam[n] for n in names}
    by_episode: dict[str, list[str]] = {}
    for n in names:
        by_episode.setdefault(frame_times[n][0], []).append(n)
    fast = dataclasses.replace(options, refine_alignment=False)
    cache: dict[float, float] = {}

    def residual(offset: float) -> float:
        if offset not in cache:
            poses: dict[str, np.ndarray] = {}
            for key, members in by_episode.items():
                track = tracks[key]
                at = np.array([frame_times[n][1] for n in members]) + offset
                poses.update(zip(members, interpolate_poses(track.times, track.world_from_eef, at), strict=True))
            cache[offset] = centre_residual_m(model, poses, eef_from_cam, fast)
        return cache[offset]

    grid = offset_grid(max_offset_s, step_s)
    values = np.array([residual(float(d)) for d in grid])
    if not np.isfinite(values).any():
        raise SfmError(f"no offset in [-{max_offset_s:g}, {max_offset_s:g}] s aligns the model to the robot poses")
    best = int(np.argmin(values))
    lo, hi = float(grid[max(best - 1, 0)]), float(grid[min(best + 1, len(grid) - 1)])
    a, b = hi - GOLDEN * (hi - lo), lo + GOLDEN * (hi - lo)
    for _ in range(REFINE_ITERATIONS):
        if residual(a) <= residual(b):
            hi, b = b, a
            a = hi - GOLDEN * (hi - lo)
        else:
            lo, a = a, b
            b = lo + GOLDEN * (hi - lo)
    offsets = np.array(sorted(cache))
    residuals = np.array([cache[d] for d in offsets])
    k = int(np.argmin(residuals))
    return TimeOffset(offset_s=float(offsets[k]), residual_m=float(residuals[k]), residual_at_zero_m=residual(0.0),
                      frames=len(names), offsets_s=offsets, residuals_m=residuals, max_offset_s=max_offset_s)


@dataclass(frozen=True)
class EpipolarOffset:
    """The offset at which the robot-frame poses explain the verified matches best (known-pose runs)."""

    offset_s: float
    ratio: float  # the calibration check's ratio (robot-frame Sampson over the match noise) there
    ratio_at_zero: float  # and as recorded, on the same frames
    frames: int


def frame_tracks(frames: Frames) -> dict[str, PoseTrack]:
    """Each episode's robot pose track from the frames themselves (strictly increasing times)."""
    assert frames.time is not None
    tracks = {}
    for e in np.unique(frames.episode):
        idx = np.flatnonzero(frames.episode == e)
        idx = idx[np.argsort(frames.time[idx], kind="stable")]
        tracks[str(e)] = PoseTrack.from_stamps(frames.time[idx], frames.world_from_eef[idx])
    return tracks


def epipolar_time_offset(database: Path, frames: Frames, eef_from_cam: np.ndarray, K: np.ndarray, upscale: int,
                         *, max_offset_s: float, step_s: float | None = None, seed: int = 0) -> EpipolarOffset | None:
    """The calibration check (:func:`pipeline.sfm.epipolar.epipolar_check`) with the robot poses resampled at
    frame time + offset, on a grid of ``step_s`` over [-max_offset_s, max_offset_s]: the offset whose poses leave
    the verified matches closest to their epipolar lines. For a known-pose run whose check failed: a time offset
    tilts the epipolar lines as a wrong mount does. None when the frames carry no times or too few (< 3) have a
    robot record over the whole range. ``step_s`` None: :func:`offset_step` of the frames' own tracks."""
    if frames.time is None or max_offset_s <= 0:
        return None
    tracks = frame_tracks(frames)
    step_s = offset_step(tracks, max_offset_s) if step_s is None else step_s
    keep = [i for i in range(len(frames))
            if tracks[str(frames.episode[i])].times[0] <= frames.time[i] - max_offset_s
            and frames.time[i] + max_offset_s <= tracks[str(frames.episode[i])].times[-1]]
    if len(keep) < 3:
        return None
    ratios = {}
    for offset in offset_grid(max_offset_s, step_s):
        poses = {}
        for e, track in tracks.items():
            members = [i for i in keep if str(frames.episode[i]) == e]
            if members:
                at = frames.time[members] + offset
                cams = interpolate_poses(track.times, track.world_from_eef, at) @ eef_from_cam
                poses.update({frames.names[i]: T for i, T in zip(members, cams, strict=True)})
        ratios[float(offset)] = epipolar_check(database, poses, K, upscale, seed=seed).ratio
    best = min(ratios, key=ratios.__getitem__)
    return EpipolarOffset(offset_s=best, ratio=ratios[best], ratio_at_zero=ratios[0.0], frames=len(keep))


__all__ = ["EpipolarOffset", "PoseTrack", "TimeOffset", "centre_residual_m", "epipolar_time_offset", "frame_tracks",
           "offset_grid", "offset_step", "time_offset_search"]
