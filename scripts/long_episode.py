"""A long, continuous eye-in-hand recording through a fisheye lens, with the mount unknown: issue 19's first real case.

Issue 19's first real recording is one fisheye eye-in-hand episode (224 x 224, 400 frames, eef position and
axis-angle, no hand-eye calibration). This builds one like it from the embedded default's ray-cast tabletop, so the
sfm stage can be tried on it end to end with the truth known: a single episode that sweeps around the goal
(azimuth, elevation and distance varying smoothly), rolls and pitches the wrist about two axes, and comes back to
where it started (a loop), ray cast through the fisheye (the GoPro-fitted coefficients of the README's fisheye
variant) at 224 x 224. Two short synthetic approach demos are added as the calib and test splits (the store needs
all three); the long episode is the train split, so ``sfm.episodes=train`` reconstructs from it alone. The store
withholds the mount (``eef_from_cam`` null) and keeps the truth in ``extra.synthetic.cam_from_eef``, which the sfm
stage compares its hand-eye estimate against (``alignment.json``'s ``ground_truth``).

Usage:
    python scripts/long_episode.py --out /tmp/long/demos.zarr
    python -m stages.sfm --demos /tmp/long/demos.zarr --out-dir /tmp/long/sfm --episodes train \\
        --mode incremental [--matching.loop-neighbors 5]
About 3 minutes for the 400 frames on 2 cores.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tyro

from pipeline.demo_store import Episode, write_demo_store
from pipeline.sources.synthetic import (
    GRIPPER_OPEN,
    SyntheticConfig,
    _swing_to,
    camera_model,
    camera_mount,
    grasp_pose,
    make_synthetic,
    twist_actions,
)
from pipeline.synthetic import SceneConfig, TabletopScene
from safeset.conventions import make_pose, so3_exp
from stages.common import setup_logging

GOPRO_FISHEYE = (0.1009, -0.0049, -0.0226, 0.0093)  # the README's fisheye variant: k1..k4, OpenCV equidistant


@dataclass
class LongEpisodeConfig:
    out: Path = Path("artifacts/long_episode/demos.zarr")
    """Where the demo store goes."""
    frames: int = 400
    """Frames of the long episode."""
    size: int = 224
    """Image width and height in pixels."""
    camera_model: str = "fisheye"
    """The lens (safeset.camera's models)."""
    distortion: tuple[float, ...] = GOPRO_FISHEYE
    """Its coefficients, OpenCV's order."""
    fps: float = 10.0
    """Frame rate of the recording."""
    distance: tuple[float, float] = (0.26, 0.42)
    """Camera-side distance from the goal (m): the sweep's range."""
    elevation_deg: tuple[float, float] = (35.0, 65.0)
    """Elevation of the eef above the goal: the sweep's range."""
    azimuth_deg: float = 45.0
    """The sweep's azimuth amplitude about the goal (degrees each side)."""
    roll_deg: float = 25.0
    """Wrist roll amplitude about the approach axis."""
    pitch_deg: float = 10.0
    """Wrist pitch amplitude (the view swings off the goal about the eef's x axis)."""
    laps: int = 3
    """Roll and distance oscillations over the episode (the azimuth sweeps out and back once)."""
    seed: int = 0
    """Seed of the short calib and test demos."""
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)
    """The embedded default's scene and mount (its size, lens and frame count are replaced by the above)."""


def sweep_poses(cfg: LongEpisodeConfig, world_from_goal: np.ndarray) -> np.ndarray:
    """``world_from_eef`` [T, 4, 4]: a smooth loop around the goal that ends where it began."""
    t = np.arange(cfg.frames) / cfg.frames  # [0, 1): periodic, so frame T would be frame 0
    goal = world_from_goal[:3, 3]
    az = np.deg2rad(cfg.azimuth_deg) * np.sin(2 * np.pi * t)
    el = np.deg2rad(np.mean(cfg.elevation_deg) + 0.5 * np.ptp(cfg.elevation_deg) * np.sin(4 * np.pi * t))
    r = np.mean(cfg.distance) + 0.5 * np.ptp(cfg.distance) * np.cos(2 * np.pi * cfg.laps * t)
    roll = np.deg2rad(cfg.roll_deg) * np.sin(2 * np.pi * cfg.laps * t + 0.5)
    pitch = np.deg2rad(cfg.pitch_deg) * np.sin(2 * np.pi * (cfg.laps + 1) * t)
    R0 = grasp_pose(world_from_goal)[:3, :3]
    poses = []
    for a, e, d, ro, pi in zip(az, el, r, roll, pitch, strict=True):
        p = goal + d * np.array([-np.cos(e) * np.cos(a), -np.cos(e) * np.sin(a), np.sin(e)])
        R = _swing_to(R0, goal - p)
        poses.append(make_pose(R @ so3_exp(np.array([pi, 0.0, ro])), p))
    return np.stack(poses)


def build(cfg: LongEpisodeConfig) -> Path:
    """Render the long episode and the two short demos, and write the store (mount withheld)."""
    syn = dataclasses.replace(cfg.synthetic, width=cfg.size, height=cfg.size, camera_model=cfg.camera_model,
                              distortion=list(cfg.distortion), n_demos=2, fps=cfg.fps, seed=cfg.seed)
    ds = make_synthetic(syn)
    scene = TabletopScene(SceneConfig.from_dict(syn.scene.to_dict()), eef_from_cam=camera_mount(syn),
                          gripper_in_view=syn.gripper_in_view)
    camera = camera_model(syn)
    world_from_eef = sweep_poses(cfg, scene.world_from_goal)
    out = scene.render(world_from_eef @ camera_mount(syn), camera.K, camera.width, camera.height,
                       syn.supersample, camera=camera)
    gripper = np.full((cfg.frames, 1), GRIPPER_OPEN, np.float32)  # open throughout
    long = Episode(name="long_000", images=out.rgb, world_from_eef=world_from_eef, gripper=gripper,
                   actions=twist_actions(world_from_eef, gripper, 1.0 / cfg.fps).astype(np.float32),
                   timestamps=np.arange(cfg.frames) / cfg.fps, depth=out.depth if syn.store_depth else None)
    short = ds.episodes
    ds.episodes = [long, *short]
    ds.train, ds.calib, ds.test = [long.name], [short[0].name], [short[1].name]
    ds.eef_from_cam = None  # the hand-eye is what the sfm stage has to find
    ds.extra["long_episode"] = {k: (list(v) if isinstance(v, tuple) else v)
                                for k, v in dataclasses.asdict(cfg).items() if k not in ("out", "synthetic")}
    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    return write_demo_store(ds, cfg.out)


if __name__ == "__main__":
    setup_logging()
    print(build(tyro.cli(LongEpisodeConfig)))
