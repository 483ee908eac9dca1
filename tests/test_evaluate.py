"""Stage `evaluate` end to end on a tiny config: every condition, raw and safe, with a scripted policy and
an analytic safe set whose interpolation is exact, so the filter's guarantee can be checked step by step.

The safe set is the half-space S = {y <= Y_MAX} (h = Y_MAX - y, linear: the grid reproduces h and its
gradient exactly). The scripted policy is a proportional controller to the grasp pose with a constant
sideways drift that settles it outside S and outside the success tolerance; filtered, it is held at the
boundary of S, which lies inside the tolerance. With alpha = 1 / dt the discrete-time CBF condition
h_{t+1} = h_t + dt grad.u >= (1 - alpha dt) h_t = 0 holds exactly (linear h, pure translation term), so a
filtered run never has h < 0 once inside S, and enters S as fast as the action limits allow.
"""

import json
from dataclasses import replace

import numpy as np
import pytest

from pipeline.world import WorldConfig, pose_error
from safeset.conventions import so3_log
from stages import evaluate
from tests.safeset_factory import Analytic, write_analytic

Y_MAX = 0.02  # S = {y <= Y_MAX}; the grasp is at y = 0, so S's boundary is inside the success tolerance
DRIFT = 0.09  # m/s along +y: the raw controller settles at y = DRIFT / GAIN = 0.06, outside S and tolerance
GAIN = 1.5
H_TOL = 1e-6  # the stage's default h_tol: rounding of a state the filter holds on S's boundary
HORIZON = 30
V_MAX = WorldConfig().v_max
DT = 0.1  # the synthetic demos' default 10 fps (checked in the fixture)
RECOVERY = 5


class DriftingGoToGrasp:
    """A proportional controller to the grasp pose plus a constant sideways drift (a biased BC policy)."""

    def __init__(self, grasp: np.ndarray):
        self.grasp = grasp

    def act(self, image: np.ndarray, world_from_eef: np.ndarray, gripper: np.ndarray) -> np.ndarray:
        assert image.dtype == np.uint8 and image.ndim == 3  # the world rendered the wrist view
        v = GAIN * (self.grasp[:3, 3] - world_from_eef[:3, 3]) + [0.0, DRIFT, 0.0]
        w = GAIN * so3_log(self.grasp[:3, :3] @ world_from_eef[:3, :3].T)
        return np.concatenate([v, w, [0.08]])


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    from pipeline.demo_store import read_demo_store
    from pipeline.sources.synthetic import SyntheticConfig, grasp_pose
    from pipeline.synthetic import SceneConfig
    from stages import demos

    tmp = tmp_path_factory.mktemp("eval")
    syn = SyntheticConfig(n_demos=2, frames=6, width=24, height=24, supersample=1, scene=SceneConfig(texture_px=64))
    demos.run(demos.DemosConfig(synthetic=syn, out=tmp / "demos.zarr", report_dir=tmp / "demos"))
    ds = read_demo_store(tmp / "demos.zarr")
    grasp = grasp_pose(ds.world_from_goal)
    dt = 1.0 / ds.extra["synthetic"]["fps"]
    assert dt == pytest.approx(DT)
    # Bounds hold every start (demo and OOD ranges), push and rotation the rollouts reach.
    spec = Analytic(kind="linear", center=(0.0, Y_MAX, 0.0), r0=0.0, slope=(0.0, -1.0, 0.0, 0.0, 0.0, 0.0),
                    lower=(-0.05, -0.6, -0.15, -1.8, -1.8, -1.8), step=(0.15, 0.15, 0.15, 1.8, 1.8, 1.8),
                    shape=(8, 9, 6, 3, 3, 3), reference_rotvec=tuple(so3_log(grasp[:3, :3])), alpha=1.0 / dt)
    write_analytic(tmp / "safeset.zarr", spec)
    cfg = evaluate.EvaluateConfig(demos=tmp / "demos.zarr", safeset=tmp / "safeset.zarr", out_dir=tmp / "eval",
                                  rollouts=2, seeds=2, world=WorldConfig(horizon=HORIZON), novel_objects=1,
                                  recovery_steps=RECOVERY, alpha=1.0 / dt)
    evaluate.run(cfg, policy=DriftingGoToGrasp(grasp))
    out = tmp / "eval"
    return tmp, json.loads((out / "metrics.json").read_text()), json.loads((out / "rollouts.json").read_text())


def test_metrics_well_formed(evaluated) -> None:
    tmp, m, _ = evaluated
    assert set(m) == set(evaluate.CONDITIONS) | {"wall_time_s"}
    fractions = ("success_rate", "intervention_rate", "violation_rate", "h_negative_rate", "start_outside_rate")
    for cond in evaluate.CONDITIONS:
        assert set(m[cond]) == {"raw", "safe"}
        for mode in ("raw", "safe"):
            r = m[cond][mode]
            assert set(r) == set(evaluate.METRIC_KEYS)
            assert r["rollouts"] == 4
            for k in fractions:
                assert 0.0 <= r[k] <= 1.0, (cond, mode, k, r[k])
            assert 0.0 <= r["success_std"] <= 0.5
        assert m[cond]["raw"]["intervention_rate"] == 0.0
        assert (tmp / "eval" / f"rollouts_{cond}.png").stat().st_size > 0
    for cond in ("ood1", "ood3"):
        assert m[cond]["safe"]["push_exit_rate"] is not None  # every OOD rollout was pushed
    table = (tmp / "eval" / "table.md").read_text()
    assert table.count("\n") == 2 + len(evaluate.CONDITIONS)
    for name in evaluate.CONDITION_NAMES.values():
        assert f"| {name} |" in table


def test_filter_keeps_h_nonnegative_outside_push_windows(evaluated) -> None:
    _, m, rec = evaluated
    assert rec["recovery_steps"] == RECOVERY and rec["h_tol"] == H_TOL
    for cond in evaluate.CONDITIONS:
        for r in rec["rollouts"][cond]["safe"]:
            h, counted = np.asarray(r["h"]), np.asarray(r["counted"], bool)
            push = r["push_step"]
            # The mask is exactly the documented one.
            np.testing.assert_array_equal(counted, evaluate.counted_mask(h, push, RECOVERY, rec["h_tol"]))
            assert np.all(h[counted] >= -H_TOL), (cond, h)
            if h[0] < 0:  # outside start: the filter reaches S's boundary as fast as the speed limit allows
                first = int(np.flatnonzero(h >= -H_TOL)[0])
                assert first <= np.ceil(-h[0] / (V_MAX * DT)) + 1, (cond, h)
            if push is not None and len(h) > push + RECOVERY:  # back in S by the end of the window
                assert h[push + RECOVERY] >= -H_TOL, (cond, h)
            assert len(r["status"]) == len(r["intervened"]) == len(h) - 1  # one action per state but the last
        safe = m[cond]["safe"]
        assert safe["violation_rate"] == 0.0
        assert safe["push_return_rate"] in (None, 1.0)
        assert safe["entry_rate"] in (None, 1.0)


def test_filter_changes_the_outcome(evaluated) -> None:
    """Non-vacuous: the raw policy leaves S and misses the grasp; filtered, it stays in S and succeeds."""
    _, m, rec = evaluated
    clean = m["clean"]
    assert clean["raw"]["h_negative_rate"] > 0.3 and clean["raw"]["success_rate"] == 0.0
    assert clean["safe"]["intervention_rate"] > 0.1 and clean["safe"]["success_rate"] == 1.0
    assert clean["safe"]["time_to_success_s"] is not None
    # raw and safe rollouts start from the same states (a paired comparison)
    for cond in evaluate.CONDITIONS:
        raw, safe = rec["rollouts"][cond]["raw"], rec["rollouts"][cond]["safe"]
        assert [r["h"][0] for r in raw] == [r["h"][0] for r in safe]


def test_counted_mask_definition() -> None:
    h = np.array([-0.3, -0.1, 0.05, -0.02, 0.1, -0.5, -0.2, -0.01, 0.0, -0.03])
    # Start outside: not counted until the first h >= 0 (index 2); push at 5: 5, 6, 7 not counted.
    np.testing.assert_array_equal(evaluate.counted_mask(h, 5, 3),
                                  [False, False, True, True, True, False, False, False, True, True])
    np.testing.assert_array_equal(evaluate.counted_mask(h, None, 3), [False, False] + [True] * 8)
    np.testing.assert_array_equal(evaluate.counted_mask(-np.ones(4), None, 3), [False] * 4)  # never enters
    np.testing.assert_array_equal(evaluate.counted_mask(np.ones(4), 3, 5), [True, True, True, False])
    np.testing.assert_array_equal(evaluate.counted_mask([-1e-9, -0.1], None, 3, h_tol=1e-6), [True, True])


def test_summarize_against_hand_count() -> None:
    def rec(h, push=None, success=None):
        h = np.asarray(h, float)
        n = len(h) - (1 if success is not None else 0)
        return {"h": h, "push_step": push, "counted": evaluate.counted_mask(h, push, 2), "status": ["ok"] * n,
                "intervened": np.array([True] + [False] * (n - 1)), "success": success is not None,
                "time_to_success": success}

    a = rec([-0.2, 0.1, 0.1, 0.1], success=3)  # outside start, enters at step 1
    b = rec([0.1, 0.1, -0.3, -0.1, 0.2, -0.1], push=2)  # pushed out at 2, back by 4, a violation at 5
    c = rec([-0.5, -0.4, -0.3])  # never enters
    s = evaluate.summarize([[a, b], [c]], dt=0.1, recovery=2)
    assert s["success_rate"] == pytest.approx(0.25) and s["success_std"] == pytest.approx(0.25)
    assert s["violation_rate"] == pytest.approx(1 / 7)  # counted: a[1:4], b[0,1,4,5]; violating: b[5]
    assert s["h_negative_rate"] == pytest.approx(7 / 13)
    assert s["start_outside_rate"] == pytest.approx(2 / 3) and s["entry_rate"] == pytest.approx(0.5)
    assert s["entry_time_s"] == pytest.approx(0.1)
    assert s["push_exit_rate"] == 1.0 and s["push_return_rate"] == 1.0
    assert s["intervention_rate"] == pytest.approx(3 / 12) and s["time_to_success_s"] == pytest.approx(0.3)


def test_rejects_bad_config(tmp_path) -> None:
    with pytest.raises(ValueError, match="backend"):
        evaluate.EvaluateConfig(backend="gazebo")
    with pytest.raises(ValueError, match="recovery_steps"):
        evaluate.EvaluateConfig(recovery_steps=-1)
    with pytest.raises(ValueError, match="h_tol"):
        evaluate.EvaluateConfig(h_tol=-1.0)
    with pytest.raises(ValueError, match="ood9"):
        evaluate.EvaluateConfig(conditions=("clean", "ood9"))


def test_world_integrates_twist_exactly() -> None:
    """TabletopWorld.step: p + v dt and Exp(omega dt) R after clipping (against scipy's rotation)."""
    from scipy.spatial.transform import Rotation

    from pipeline.world import step_pose

    rng = np.random.default_rng(0)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=1).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    u = rng.normal(size=6)
    T2 = step_pose(T, u, 0.1)
    np.testing.assert_allclose(T2[:3, 3], T[:3, 3] + 0.1 * u[:3], atol=1e-12)
    np.testing.assert_allclose(T2[:3, :3], Rotation.from_rotvec(0.1 * u[3:]).as_matrix() @ T[:3, :3], atol=1e-12)
    assert pose_error(T2, T2) == (0.0, 0.0)


class Descend:
    """A constant downward twist: the raw policy goes through the floor of S = {z >= Z_FLOOR}."""

    def act(self, image: np.ndarray, world_from_eef: np.ndarray, gripper: np.ndarray) -> np.ndarray:
        assert image.dtype == np.uint8 and image.ndim == 3
        return np.array([0.0, 0.0, -0.25, 0.0, 0.0, 0.0, 0.08])


Z_FLOOR = 0.95  # m in MuJoCo's world frame: 6 cm below the Panda's home grip site in Lift
IK_TOL = 1e-4  # the kinematic Lift world follows the integrated twist up to its IK residual


@pytest.mark.slow
def test_robosuite_lift_world_with_filter(tmp_path) -> None:
    """The optional robosuite backend: exact twist semantics, and the stage's clean + OOD-I runs on Lift."""
    pytest.importorskip("robosuite", reason="the sim extra (robosuite==1.5.2, mujoco==3.3.7) is not installed")
    from pipeline.robosuite_world import RobosuiteConfig, RobosuiteWorld
    from pipeline.world import step_pose

    rs = RobosuiteConfig(width=32, height=32)
    world = RobosuiteWorld(rs, WorldConfig(horizon=10))
    start = world.sample_start(np.random.default_rng(0))
    world.reset(start)
    assert max(pose_error(world.world_from_eef, start)) < IK_TOL
    img = world.observe()
    assert img.shape == (32, 32, 3) and img.dtype == np.uint8 and img.std() > 0
    for u in ([0.1, -0.05, -0.1, 0.2, -0.3, 0.1], [0.0, 0.0, 0.0, 0.0, 0.0, 5.0]):  # the second one is clipped
        before = world.world_from_eef.copy()
        applied = world.step(np.array(u))
        np.testing.assert_array_less(np.abs(applied), world.cfg.u_max + 1e-12)
        d, ang = pose_error(world.world_from_eef, step_pose(before, applied, world.dt))
        assert d < IK_TOL and np.deg2rad(ang) < IK_TOL
    world.close()

    spec = Analytic(kind="linear", center=(0.0, 0.0, Z_FLOOR), r0=0.0, slope=(0.0, 0.0, 1.0, 0.0, 0.0, 0.0),
                    lower=(-0.5, -0.45, 0.6, -1.8, -1.8, -1.8), step=(0.15, 0.15, 0.15, 1.8, 1.8, 1.8),
                    shape=(7, 7, 7, 3, 3, 3), reference_rotvec=tuple(so3_log(start[:3, :3])), alpha=1.0 / world.dt)
    write_analytic(tmp_path / "safeset.zarr", spec)
    cfg = evaluate.EvaluateConfig(backend="robosuite", robosuite=rs, conditions=("clean", "ood1"),
                                  safeset=tmp_path / "safeset.zarr", out_dir=tmp_path / "eval", rollouts=1, seeds=1,
                                  world=WorldConfig(horizon=10), recovery_steps=3, h_tol=IK_TOL)  # |dh/dz| = 1
    evaluate.run(cfg, policy=Descend())
    m = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    rec = json.loads((tmp_path / "eval" / "rollouts.json").read_text())
    assert m["clean"]["raw"]["h_negative_rate"] > 0  # the raw descent leaves S within the horizon
    for cond in ("clean", "ood1"):
        assert m[cond]["safe"]["violation_rate"] == 0.0
        for r in rec["rollouts"][cond]["safe"]:
            h = np.asarray(r["h"])
            assert np.all(h[np.asarray(r["counted"], bool)] >= -IK_TOL)
    with pytest.raises(ValueError, match="clutter"):
        evaluate.run(replace(cfg, conditions=("clean", "cluttered")), policy=Descend())
