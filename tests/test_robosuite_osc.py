"""robosuite Lift with physics: OSC_POSE control, robomimic's actions, the env's own success, tracking."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.world import WorldConfig, pose_error
from safeset.conventions import matrix_to_quat, wxyz_to_xyzw
from safeset.errors import ConfigError
from stages import evaluate
from tests.sim import require_sim

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def world():
    require_sim()
    from pipeline.robosuite_world import RobosuiteConfig, RobosuiteWorld

    w = RobosuiteWorld(RobosuiteConfig(width=32, height=32, control="osc"), WorldConfig(horizon=220))
    yield w
    w.close()


class LiftExpert:
    """The scripted demo expert (pipeline.robosuite_demos) as an evaluate policy. It reads the cube's pose from
    the simulator, so it is an oracle: it checks the world's physics and action convention, not a learned
    policy."""

    def __init__(self, world) -> None:
        from pipeline.robosuite_demos import LiftDemosConfig

        self.world, self.cfg, self.expert = world, LiftDemosConfig(start_rotation_deg=10.0), None

    def reset(self) -> None:
        self.expert = None

    def act(self, image: np.ndarray, world_from_eef: np.ndarray, gripper: np.ndarray) -> np.ndarray:
        from pipeline.robosuite_demos import _Expert

        w = self.world
        cube = w.env.cube_body_id
        obs = {"robot0_eef_pos": world_from_eef[:3, 3], "robot0_eef_quat": matrix_to_quat(world_from_eef[:3, :3]),
               "cube_pos": np.asarray(w.d.xpos[cube], float), "cube_quat": wxyz_to_xyzw(w.d.xquat[cube])}
        assert gripper.shape == (2,)  # the policy observes the finger joints, as robot0_gripper_qpos
        if self.expert is None:
            self.expert = _Expert(self.cfg, obs, np.random.default_rng(0), w.out_max)
        return self.expert.act(obs, False)


class Ceiling:
    """S = {z <= top}: h = top - z; the filter keeps the realized step's commanded successor inside, in the
    delta-pose action model evaluate uses for OSC (the constraint -du_z >= -alpha dt h)."""

    def __init__(self, top: float) -> None:
        self.top, self.calls = top, []

    def h(self, pos, quat):
        return float(self.top - pos[2])

    def filter(self, pos, quat, u_nominal, alpha, u_min, u_max, dt, action="twist"):
        self.calls.append(action)
        u = np.clip(np.asarray(u_nominal, float), u_min, u_max)
        h, rate = self.h(pos, quat), alpha * (dt if action == "delta_pose" else 1.0)
        status = "ok"
        if -u[2] < -rate * h:
            u[2], status = max(rate * h, u_min[2]), "intervened"
        return SimpleNamespace(u=u, h=h, intervened=not np.array_equal(u, u_nominal), status=status)


def test_every_start_opens_the_fingers_as_the_demos_do(world) -> None:
    """robosuite resets the fingers half open, about where they stop on Lift's cube; the demos open them before they
    record (fully open: above 0.035 m, tests/test_robosuite_demos.py), and so must evaluate's starts, or a policy
    observing the finger joints takes every start for a grasp."""
    settle = world.rs_cfg.settle_steps
    try:
        world.rs_cfg.settle_steps = 0
        world.sample_start(np.random.default_rng(0))
        half = world.gripper_state(world.gripper_open)
        world.rs_cfg.settle_steps = settle
        world.sample_start(np.random.default_rng(0))
        fingers = world.gripper_state(world.gripper_open)
    finally:
        world.rs_cfg.settle_steps = settle
    assert half[0] < 0.03 and fingers[0] > 0.035 and fingers[1] < -0.035
    # Still: another open step moves them by less than the settle's threshold.
    world.reset(world.world_from_eef)
    world.step(np.zeros(6), world.gripper_open)
    assert np.abs(world.gripper_state(world.gripper_open) - fingers).max() < 1e-3


def test_osc_holds_still_and_reports_how_far_it_lags_the_command(world) -> None:
    start = world.sample_start(np.random.default_rng(0))
    world.reset(start)
    for _ in range(5):
        world.step(np.zeros(6))
    assert max(pose_error(world.world_from_eef, start)[0], 0) < 1e-3  # gravity-compensated: stays put
    before = world.world_from_eef.copy()
    track = []
    for _ in range(10):
        applied = world.step(np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.0]))
        track.append(world.tracking_error)
    np.testing.assert_allclose(applied, [0.1, 0, 0, 0, 0, 0])
    moved = world.world_from_eef[:3, 3] - before[:3, 3]
    # OSC is compliant: it moves the right way but lags the commanded 5 cm (0.1 m/s for 0.5 s) ...
    assert 0.002 < moved[0] < 0.05 and abs(moved[1]) < 0.005
    # ... and the world measures by how much, against each step's commanded successor.
    assert 0 < max(t[0] for t in track) <= 0.1 * world.dt + 1e-9
    # robomimic's actions: a unit delta is output_max per period (0.05 m / 0.5 rad at 20 Hz).
    np.testing.assert_allclose(world.policy_action(np.array([1.0, 0, 0, 0, 0, -1.0, 1.0])),
                               [1.0, 0, 0, 0, 0, -10.0, 1.0])
    assert world.action_model == "delta_pose" and world.gripper_open.tolist() == [-1.0]


def test_the_scripted_expert_lifts_the_cube_in_the_physics_world(world) -> None:
    """raw: the environment's own success check (cube lifted); safe under a ceiling below the cube: the filter
    (delta-pose actions) keeps the realized poses under it up to the measured tracking error, so no lift."""
    start = world.sample_start(np.random.default_rng(1))
    expert = LiftExpert(world)
    raw = evaluate.rollout(world, evaluate.Agent(expert), Ceiling(10.0), start, "raw", 1.0 / world.dt, None, 3)
    assert raw["success"] and world.env._check_success()
    metrics = evaluate.summarize([raw], world.dt, 3)
    assert metrics["tracking_error_m_p95"] > 0 and metrics["tracking_error_m_max"] < 0.02

    start = world.sample_start(np.random.default_rng(1))
    top = float(start[2, 3]) - 0.05  # the arm must stay 5 cm below its start: it is pushed back down
    ss = Ceiling(top)
    safe = evaluate.rollout(world, evaluate.Agent(LiftExpert(world)), ss, start, "safe", 0.5 / world.dt, None, 3)
    assert set(ss.calls) == {"delta_pose"}
    h = np.asarray(safe["h"])
    assert h[0] < 0 and h[-1] >= -0.002  # it started above the ceiling and came back under it
    np.testing.assert_array_less(-h[np.flatnonzero(h >= 0)[0]:], 0.002 + 1e-9)  # once inside, it stays in


def test_an_unknown_control_is_refused() -> None:
    from pipeline.robosuite_world import RobosuiteConfig

    with pytest.raises(ConfigError, match="robosuite.control"):
        RobosuiteConfig(control="torque")


class Descend:
    """A robomimic action that moves straight down at half the controller's speed, gripper open."""

    def act(self, image: np.ndarray, world_from_eef: np.ndarray, gripper: np.ndarray) -> np.ndarray:
        return np.array([0.0, 0.0, -0.5, 0.0, 0.0, 0.0, -1.0])


class Floor(Ceiling):
    """S = {z >= floor}: h = z - floor (the delta-pose constraint du_z >= -alpha dt h)."""

    h_out = -1.0
    axes = SimpleNamespace(lower=(-1.0, -1.0, 0.0, -3.2, -3.2, -3.2), upper=(1.0, 1.0, 2.0, 3.2, 3.2, 3.2))

    def h(self, pos, quat):
        return float(pos[2] - self.top)

    def h_batch(self, pos, quat):
        return np.asarray(pos)[:, 2] - self.top

    def filter(self, pos, quat, u_nominal, alpha, u_min, u_max, dt, action="twist"):
        self.calls.append(action)
        u = np.clip(np.asarray(u_nominal, float), u_min, u_max)
        h, rate = self.h(pos, quat), alpha * (dt if action == "delta_pose" else 1.0)
        status = "ok"
        if u[2] < -rate * h:
            u[2], status = min(-rate * h, u_max[2]), "intervened"
        return SimpleNamespace(u=u, h=h, intervened=not np.array_equal(u, u_nominal), status=status)


def test_the_evaluate_stage_runs_the_physics_world(tmp_path) -> None:
    """evaluate.run with backend robosuite, control osc: raw descends through the floor of S; safe keeps the
    realized poses above it up to the tracking error the metrics report."""
    import json

    require_sim()
    from pipeline.robosuite_world import RobosuiteConfig

    rs = RobosuiteConfig(width=32, height=32, control="osc")
    floor = Floor(0.95)  # 6 cm below the Panda's home grip site in Lift
    cfg = evaluate.EvaluateConfig(backend="robosuite", robosuite=rs, conditions=("clean", "ood1"),
                                  modes=("raw", "safe"), out_dir=tmp_path / "eval", rollouts=1,
                                  world=WorldConfig(horizon=40), recovery_steps=3, h_tol=0.003, alpha=10.0,
                                  direct_states=0)
    evaluate.run(cfg, policy=Descend(), safe_set=floor)
    m = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert set(floor.calls) == {"delta_pose"}
    assert m["clean"]["raw"]["h_negative_rate"] > 0  # the raw descent leaves S within the horizon
    for cond in ("clean", "ood1"):
        safe = m[cond]["safe"]
        assert safe["violation_rate"] == 0.0  # h_tol 3 mm: the measured tracking margin
        assert 0 < safe["tracking_error_m_p95"] < 0.02  # OSC lags the commanded 12.5 mm steps


def test_the_object_frame_world_speaks_the_cubes_frame() -> None:
    """robosuite.frame object: starts, poses and the grasp are the world frame's seen from the cube's pose F at
    the episode's start (the same seed places the same cube), a twist in F's axes moves the eef as (R_F v, R_F w)
    does in the world, and every twist of the frame's u_box stays inside the world's box (nothing is clipped)."""
    import itertools

    require_sim()
    from dataclasses import replace

    from pipeline.robosuite_world import RobosuiteConfig, RobosuiteWorld
    from safeset.conventions import make_pose

    rs = RobosuiteConfig(width=32, height=32)
    ww, wo = RobosuiteWorld(rs, WorldConfig(horizon=10)), RobosuiteWorld(replace(rs, frame="object"), WorldConfig())
    try:
        s_w, s_o = ww.sample_start(np.random.default_rng(1)), wo.sample_start(np.random.default_rng(1))
        cube = ww.env.cube_body_id
        F = make_pose(np.asarray(ww.d.xmat[cube], float).reshape(3, 3), np.asarray(ww.d.xpos[cube], float))
        assert np.linalg.norm(F[:3, 3]) > 0.5  # MuJoCo's world: the table is far from the origin, the cube is not
        Fi = np.linalg.inv(F)
        np.testing.assert_allclose(s_o, Fi @ s_w, atol=1e-9)
        np.testing.assert_allclose(wo.grasp, Fi @ ww.grasp, atol=1e-9)
        np.testing.assert_allclose(wo.grasp[:3, 3], 0.0, atol=1e-9)  # the grasp sits at the cube's centre
        ww.reset(s_w)
        wo.reset(s_o)
        np.testing.assert_allclose(wo.world_from_eef, Fi @ ww.world_from_eef, atol=1e-9)
        u = np.array([0.05, -0.03, 0.02, 0.1, -0.2, 0.3])
        R = F[:3, :3]
        for _ in range(3):
            np.testing.assert_allclose(wo.step(u), u)
            ww.step(np.concatenate([R @ u[:3], R @ u[3:]]))
        np.testing.assert_allclose(F @ wo.world_from_eef, ww.world_from_eef, atol=1e-6)
        b, a = wo.u_box, ww.u_box
        corners = np.array(list(itertools.product([-1.0, 1.0], repeat=3)))
        for part in (slice(0, 3), slice(3, 6)):
            assert np.all(np.abs(corners * b[part] @ R.T) <= a[part] + 1e-12)
            assert b[part].min() >= a[part].min() / np.sqrt(2) - 1e-12  # a turn about the vertical costs <= sqrt 2
    finally:
        ww.close()
        wo.close()


def test_evaluate_needs_the_demos_frame() -> None:
    """evaluate.robosuite.frame must be the demo store's: object-frame demos in a world-frame world (or the other
    way round, or another object's frame) are one clear error before any simulator starts."""
    obj = SimpleNamespace(extra={"robomimic": {"frame": "object (cube_pos, cube_quat at the first frame)",
                                               "object_pos_key": "cube_pos", "object_quat_key": "cube_quat"}})
    cfg = evaluate.EvaluateConfig(backend="robosuite", conditions=("clean",))
    with pytest.raises(ConfigError, match="set evaluate.robosuite.frame: object"):
        evaluate._robosuite_backend(cfg, obj)
    from dataclasses import replace

    world_demos = SimpleNamespace(extra={"robomimic": {"frame": "world"}})
    with pytest.raises(ConfigError, match="set evaluate.robosuite.frame: world"):
        evaluate._robosuite_backend(replace(cfg, robosuite=replace(cfg.robosuite, frame="object")), world_demos)
    other = SimpleNamespace(extra={"robomimic": {"frame": "object (peg_pos, peg_quat at the first frame)",
                                                 "object_pos_key": "peg_pos", "object_quat_key": "peg_quat"}})
    with pytest.raises(ConfigError, match="the cube's"):
        evaluate._robosuite_backend(replace(cfg, robosuite=replace(cfg.robosuite, frame="object")), other)
