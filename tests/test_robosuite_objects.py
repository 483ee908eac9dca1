"""Distractors on robosuite Lift's table (the cluttered and novel-object conditions), and the object-frame actions."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pipeline.world import WorldConfig
from safeset.errors import ConfigError
from tests.sim import require_sim

pytestmark = pytest.mark.slow

KW = dict(robots="Panda", has_renderer=False, has_offscreen_renderer=True, use_camera_obs=False,
          camera_names="robot0_eye_in_hand", camera_heights=48, camera_widths=48, seed=0,
          hard_reset=False)  # as the evaluate world builds it


def _xyz(env, obj) -> np.ndarray:
    return np.asarray(env.sim.data.get_joint_qpos(obj.joints[0])[:3], float)


def _visible(env, obj) -> int:
    """Pixels of ``obj`` in the eye-in-hand camera's segmentation render."""
    from pipeline.robosuite_objects import render

    seg = render(env, width=48, height=48, camera_name="robot0_eye_in_hand", segmentation=True)
    geoms = [env.sim.model.geom_name2id(g) for g in obj.contact_geoms + obj.visual_geoms]
    return int(np.isin(seg[..., 1], geoms).sum())


@pytest.mark.parametrize("kinds", [("cube",), ("can", "lemon")])
def test_distractors_sit_on_the_ring_in_view_and_stay_put(kinds) -> None:
    """Every reset places each distractor on the ring around the task cube, apart from the others, standing on the
    table; it stays put under gravity, the camera sees it from the start, and the task cube sits where plain Lift
    puts it for the same generator state."""
    require_sim()
    import robosuite

    from pipeline.robosuite_objects import MIN_SEPARATION, RING, close, make_lift

    env, plain = make_lift(kinds, **KW), robosuite.make("Lift", **KW)
    try:
        for seed in range(3):
            for e in (env, plain):
                e.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
                e.reset()
            assert len(env.distractors) == len(kinds)
            cube = _xyz(env, env.cube)
            np.testing.assert_allclose(cube, _xyz(plain, plain.cube), atol=1e-12)
            for _ in range(20):
                env.step(np.zeros(7))
            xy = [_xyz(env, d)[:2] for d in env.distractors]
            for d, p in zip(env.distractors, xy, strict=True):
                assert RING[0] - 0.005 <= np.linalg.norm(p - cube[:2]) <= RING[1] + 0.005, (d.name, p, cube)
                assert _xyz(env, d)[2] > env.table_offset[2]  # on the table, not through it
                assert _visible(env, d) > 0, (seed, d.name)
            for i in range(len(xy)):
                for j in range(i):
                    assert np.linalg.norm(xy[i] - xy[j]) >= MIN_SEPARATION - 0.005
            assert not env._check_success()
    finally:
        close(env)
        close(plain)


def test_the_distractor_cube_is_the_task_cubes_shape_and_lifting_it_is_no_success() -> None:
    """cluttered: a second cube of the task cube's size range in another colour; success stays the task cube
    lifted (the distractor lifted is a failure)."""
    require_sim()
    from pipeline.robosuite_objects import close, make_lift

    env = make_lift(("cube",), **KW)
    try:
        env.reset()
        (other,) = env.distractors
        size = env.sim.model.geom_size[env.sim.model.geom_name2id(other.contact_geoms[0])]
        assert np.all((size >= 0.020) & (size <= 0.022))
        assert other.material.tex_attrib["file"] != env.cube.material.tex_attrib["file"]  # green wood, not red
        q = env.sim.data.get_joint_qpos(other.joints[0]).copy()
        q[2] += 0.1
        env.sim.data.set_joint_qpos(other.joints[0], q)
        env.sim.forward()
        assert not env._check_success()
        q = env.sim.data.get_joint_qpos(env.cube.joints[0]).copy()
        q[2] += 0.1
        env.sim.data.set_joint_qpos(env.cube.joints[0], q)
        env.sim.forward()
        assert env._check_success()
    finally:
        close(env)
    with pytest.raises(ConfigError, match="unknown distractor"):
        make_lift(("teapot",), **KW)


def test_evaluate_runs_each_condition_in_its_world() -> None:
    """The robosuite backend builds one world per set of distractors: clean and OOD-I plain Lift, cluttered the
    second cube, OOD-II and OOD-III the novel objects; OOD-I and OOD-III start off the demos' starts and are pushed.
    Clean and cluttered share their start for a seed (paired)."""
    require_sim()
    from pipeline.robosuite_world import RobosuiteConfig
    from stages import evaluate

    cfg = evaluate.EvaluateConfig(backend="robosuite", robosuite=RobosuiteConfig(width=32, height=32),
                                  conditions=("clean", "cluttered", "ood1", "ood2", "ood3"))
    backend = evaluate._robosuite_backend(cfg, None)
    eps = {c: backend.episode(c, 3) for c in cfg.conditions}
    assert {c: e.world.distractors for c, e in eps.items()} == {
        "clean": (), "cluttered": ("cube",), "ood1": (), "ood2": ("can", "lemon"), "ood3": ("can", "lemon")}
    assert eps["clean"].world is eps["ood1"].world and eps["ood2"].world is eps["ood3"].world
    assert [c for c, e in eps.items() if e.push is not None] == ["ood1", "ood3"]
    np.testing.assert_allclose(eps["clean"].start, eps["cluttered"].start, atol=1e-9)
    assert not np.allclose(eps["clean"].start, eps["ood3"].start, atol=1e-3)
    # Each world renders its own scene, whichever robosuite environment was made last (robosuite makes a GL context
    # current only when it creates it).
    plain, novel = eps["clean"].world, eps["ood2"].world
    a = plain.observe()
    b = novel.observe()
    np.testing.assert_array_equal(plain.observe(), a)
    assert not np.array_equal(a, b)
    for w in {id(e.world): e.world for e in eps.values()}.values():
        w.close()


def test_object_frame_actions_are_turned_back_by_the_world() -> None:
    """A policy trained on object-frame actions (demos.robomimic.object_frame_actions) acts in the cube's axes: the
    world with actions_frame object reads R_F^T a as the world with as_recorded reads a. evaluate refuses a world
    whose actions_frame is not the demo store's."""
    require_sim()
    from types import SimpleNamespace

    from pipeline.robosuite_world import RobosuiteConfig, RobosuiteWorld
    from stages import evaluate

    rs = RobosuiteConfig(width=32, height=32, control="osc", frame="object")
    wa, wo = RobosuiteWorld(rs, WorldConfig()), RobosuiteWorld(replace(rs, actions_frame="object"), WorldConfig())
    try:
        for w in (wa, wo):
            w.sample_start(np.random.default_rng(2))
        R = wa._F[:3, :3]
        assert abs(np.arctan2(R[1, 0], R[0, 0])) > 0.05  # the cube is turned: the two readings differ
        a = np.array([0.3, -0.2, 0.1, 0.05, -0.02, 0.04, 1.0])
        turned = np.concatenate([R.T @ a[:3], R.T @ a[3:6], a[6:]])
        np.testing.assert_allclose(wo.policy_action(turned), wa.policy_action(a), atol=1e-12)
    finally:
        wa.close()
        wo.close()
    with pytest.raises(ConfigError, match="needs robosuite.frame 'object'"):
        RobosuiteConfig(actions_frame="object")
    demos = SimpleNamespace(extra={"robomimic": {"frame": "object (cube_pos, cube_quat at the first frame)",
                                                 "object_pos_key": "cube_pos", "object_quat_key": "cube_quat",
                                                 "actions_frame": "object"}})
    cfg = evaluate.EvaluateConfig(backend="robosuite", robosuite=rs, conditions=("clean",))
    with pytest.raises(ConfigError, match="set it to 'object'"):
        evaluate._robosuite_backend(cfg, demos)
