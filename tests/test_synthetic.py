"""The embedded synthetic tabletop: projection against the rendered labels, determinism, demos."""

import numpy as np

from pipeline.sources.common import intrinsics_from_fovy
from pipeline.sources.synthetic import SyntheticConfig, camera_mount, grasp_pose, make_synthetic, twist_actions
from pipeline.synthetic import LABEL_GOAL, LABEL_GRIPPER, LABEL_TABLE, SceneConfig, TabletopScene
from safeset.conventions import invert_pose, is_rigid, look_at, so3_exp

PIXEL_TOL = 1.0  # px: the projected cube centre must fall within this of a goal pixel


def test_goal_centre_projects_onto_goal_pixels(tiny_synthetic) -> None:
    cfg, ds = tiny_synthetic
    scene = TabletopScene(SceneConfig.from_dict(ds.extra["synthetic"]["scene"]), ds.eef_from_cam,
                          gripper_in_view=True)
    checked = 0
    for ep in ds.episodes:
        world_from_cam = ep.world_from_eef @ ds.eef_from_cam
        out = scene.render(world_from_cam, ds.K, *ds.image_size, supersample=1)
        for t in range(ep.length):
            uv, z = scene.goal_pixel(world_from_cam[t], ds.K)
            assert z > 0
            goal = np.argwhere(out.label[t] == LABEL_GOAL)  # (row, col)
            assert len(goal) > 0, f"goal not visible in {ep.name} frame {t}"
            d = np.min(np.linalg.norm(goal[:, ::-1] + 0.5 - uv, axis=1))
            assert d <= PIXEL_TOL
            # the rendered depth at the goal pixel is in front of the cube centre by at most half a diagonal
            col, row = np.clip(uv.astype(int), 0, np.array(ds.image_size) - 1)
            if out.label[t, row, col] == LABEL_GOAL:
                assert z - cfg.scene.cube_size * 0.87 <= out.depth[t, row, col] <= z
            checked += 1
        np.testing.assert_array_equal(out.rgb, ep.images)  # the stored frames are this renderer's
    assert checked == sum(e.length for e in ds.episodes)


def test_depth_is_camera_z() -> None:
    """A camera 0.5 m above the table looking straight down sees depth 0.5 at every table pixel."""
    scene = TabletopScene(SceneConfig(texture_px=128))
    T = look_at([0.25, -0.3, 0.5], [0.25, -0.3, 0.0], up=[1.0, 0.0, 0.0])
    K = intrinsics_from_fovy(60, 32, 32)
    out = scene.render(T, K, 32, 32, supersample=1)
    table = out.label == LABEL_TABLE
    assert table.all()
    np.testing.assert_allclose(out.depth[table], 0.5, atol=1e-5)


def test_same_seed_same_demos(tiny_synthetic) -> None:
    cfg, ds = tiny_synthetic
    ds2 = make_synthetic(SyntheticConfig(**{**cfg.__dict__, "n_demos": 1}), progress=False)
    np.testing.assert_array_equal(ds2.episodes[0].images, ds.episodes[0].images)
    np.testing.assert_array_equal(ds2.episodes[0].world_from_eef, ds.episodes[0].world_from_eef)
    ds3 = make_synthetic(SyntheticConfig(**{**cfg.__dict__, "n_demos": 1, "seed": 1}), progress=False)
    assert not np.allclose(ds3.episodes[0].world_from_eef, ds.episodes[0].world_from_eef)


def test_demos_end_at_grasp_with_gripper_closed(tiny_synthetic) -> None:
    cfg, ds = tiny_synthetic
    grasp = grasp_pose(ds.world_from_goal)
    for ep in ds.episodes:
        assert is_rigid(ep.world_from_eef)
        np.testing.assert_allclose(ep.world_from_eef[-1], grasp, atol=1e-9)
        assert ep.gripper[0, 0] > ep.gripper[-1, 0]
        np.testing.assert_allclose(ep.gripper[-1, 0], cfg.scene.cube_size, atol=1e-6)
        start = ep.world_from_eef[0, :3, 3] - ds.world_from_goal[:3, 3]
        assert cfg.start_distance[0] - 0.05 <= np.linalg.norm(start) <= cfg.start_distance[1] + 0.05


def test_twist_actions_integrate_to_the_path(tiny_synthetic) -> None:
    cfg, ds = tiny_synthetic
    ep = ds.episodes[0]
    dt = 1.0 / cfg.fps
    acts = twist_actions(ep.world_from_eef, ep.gripper, dt)
    p = ep.world_from_eef[:, :3, 3]
    R = ep.world_from_eef[:, :3, :3]
    np.testing.assert_allclose(p[:-1] + acts[:-1, :3] * dt, p[1:], atol=1e-12)
    np.testing.assert_allclose(so3_exp(acts[:-1, 3:6] * dt) @ R[:-1], R[1:], atol=1e-9)
    np.testing.assert_allclose(acts, ep.actions, atol=1e-5)


def test_gripper_mask_is_static(tiny_synthetic) -> None:
    """The fingers sit at the same pixels in every frame (what the static-mask detector relies on)."""
    cfg, ds = tiny_synthetic
    scene = TabletopScene(SceneConfig.from_dict(ds.extra["synthetic"]["scene"]), ds.eef_from_cam,
                          gripper_in_view=True)
    ep = ds.episodes[1]
    out = scene.render(ep.world_from_eef[::4] @ ds.eef_from_cam, ds.K, *ds.image_size, supersample=1)
    masks = out.label == LABEL_GRIPPER
    assert masks[0].mean() > 0.01
    assert (masks == masks[0]).all()


def test_camera_mount_looks_along_approach_axis() -> None:
    cfg = SyntheticConfig()
    eef_from_cam = camera_mount(cfg)
    assert is_rigid(eef_from_cam)
    target = np.array([0.0, 0.0, cfg.camera_target, 1.0])
    p_cam = invert_pose(eef_from_cam) @ target
    np.testing.assert_allclose(p_cam[:2], 0.0, atol=1e-12)
    assert p_cam[2] > 0
