"""scripts/long_episode.py: the long fisheye recording with the mount withheld (issue 19's first real case)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from pipeline.demo_store import read_demo_store
from pipeline.sim3 import wrist_rotation_problem
from pipeline.sources.synthetic import SyntheticConfig, camera_model, camera_mount
from pipeline.synthetic import SceneConfig, TabletopScene
from safeset.conventions import invert_pose, so3_log
from scripts.long_episode import LongEpisodeConfig, build, sweep_poses


def test_the_sweep_is_one_smooth_loop_that_turns_the_wrist_about_two_axes():
    cfg = LongEpisodeConfig(frames=400)
    syn = SyntheticConfig(width=224, height=224, camera_model="fisheye", distortion=list(cfg.distortion))
    scene = TabletopScene(SceneConfig.from_dict(syn.scene.to_dict()))
    poses = sweep_poses(cfg, scene.world_from_goal)
    assert poses.shape == (400, 4, 4)
    # Smooth: a few mm and under a degree per frame, and the step from the last frame back to the first is no larger.
    wrap = np.concatenate([poses, poses[:1]])
    step_m = np.linalg.norm(np.diff(wrap[:, :3, 3], axis=0), axis=1)
    step_deg = np.rad2deg([np.linalg.norm(so3_log(a[:3, :3].T @ b[:3, :3]))
                           for a, b in zip(wrap[:-1], wrap[1:], strict=True)])
    assert step_m.max() < 0.01 and step_deg.max() < 3.0
    assert step_m[-1] <= 1.5 * np.median(step_m)  # it comes back to where it began
    goal = scene.world_from_goal[:3, 3]
    dist = np.linalg.norm(poses[:, :3, 3] - goal, axis=1)
    assert cfg.distance[0] - 1e-9 <= dist.min() and dist.max() <= cfg.distance[1] + 1e-9
    assert wrist_rotation_problem(poses) is None  # hand-eye is posed: rotations about two axes
    # The goal projects into the fisheye image in every frame.
    cam = camera_model(syn)
    cam_from_world = invert_pose(poses @ camera_mount(syn))
    p = np.einsum("nij,j->ni", cam_from_world[:, :3, :3], goal) + cam_from_world[:, :3, 3]
    uv, ok = cam.project(p)
    assert ok.all() and (uv >= 0).all() and (uv < 224).all()


def test_the_store_withholds_the_mount_and_keeps_the_truth(tmp_path: Path):
    syn = dataclasses.replace(SyntheticConfig(), supersample=1, store_depth=False, frames=8)
    cfg = LongEpisodeConfig(out=tmp_path / "demos.zarr", frames=24, size=48, synthetic=syn)
    ds = read_demo_store(build(cfg))
    assert ds.eef_from_cam is None
    assert ds.train == ["long_000"] and len(ds.calib) == 1 and len(ds.test) == 1
    long = ds.episode("long_000")
    assert long.images.shape == (24, 48, 48, 3) and long.world_from_eef.shape == (24, 4, 4)
    np.testing.assert_allclose(long.world_from_eef, sweep_poses(cfg, ds.world_from_goal), atol=1e-12)
    assert ds.camera.model == "fisheye"
    assert tuple(ds.camera.D) == tuple(cfg.distortion)
    truth = invert_pose(np.asarray(ds.extra["synthetic"]["cam_from_eef"]))
    np.testing.assert_allclose(truth, camera_mount(syn), atol=1e-12)
    assert ds.extra["long_episode"]["frames"] == 24
