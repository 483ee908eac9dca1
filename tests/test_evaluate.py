"""Stage `evaluate` end to end on a tiny config: every condition and mode, batched and one at a time, with a
scripted policy, an image monitor on a scripted feature, and an analytic safe set whose filter is exact, so
the filter's guarantee, the monitor's stops and the batched loop's equality can be checked step by step.

The safe set is the half-space S = {y <= Y_MAX} (h = Y_MAX - y) with the exact CBF filter of a linear h
under box bounds. The scripted policy is a proportional controller to the grasp pose with a constant
sideways drift that settles it outside S and outside the success tolerance; filtered, it is held at the
boundary of S, which lies inside the tolerance. With alpha = 1 / dt the discrete-time CBF condition
h_{t+1} = h_t - dt u_y >= (1 - alpha dt) h_t = 0 holds exactly, so a filtered run never has h < 0 once
inside S, and enters S as fast as the action limits allow. A last test runs the stage on a schema-v2
artifact through the real runtime filter.
"""

import json
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.monitor import Monitor, MonitorConfig, conformal_threshold
from pipeline.world import WorldConfig, pose_error
from safeset.conventions import so3_log
from safeset.errors import ConfigError
from stages import evaluate
from tests.sim import require_sim

Y_MAX = 0.02  # S = {y <= Y_MAX}; the grasp is at y = 0, so S's boundary is inside the success tolerance
DRIFT = 0.09  # m/s along +y: the raw controller settles at y = DRIFT / GAIN = 0.06, outside S and tolerance
GAIN = 1.5
H_TOL = 1e-6  # the stage's default h_tol: rounding of a state the filter holds on S's boundary
HORIZON = 30
V_MAX = WorldConfig().v_max
DT = 0.1  # the synthetic demos' default 10 fps (checked in the fixture)
RECOVERY = 5
ROLLOUTS = 4
MONITOR_RATE = 0.3  # the scripted monitor's false-alarm rate: alarms on a share of the frames, not all


class DriftingGoToGrasp:
    """A proportional controller to the grasp pose plus a constant sideways drift (a biased BC policy)."""

    def __init__(self, grasp: np.ndarray):
        self.grasp = grasp

    def act(self, image: np.ndarray, world_from_eef: np.ndarray, gripper: np.ndarray) -> np.ndarray:
        assert image.dtype == np.uint8 and image.ndim == 3  # the world rendered the wrist view
        v = GAIN * (self.grasp[:3, 3] - world_from_eef[:3, 3]) + [0.0, DRIFT, 0.0]
        w = GAIN * so3_log(self.grasp[:3, :3] @ world_from_eef[:3, :3].T)
        return np.concatenate([v, w, [0.08]])


class BatchedDriftingGoToGrasp(DriftingGoToGrasp):
    """The same controller behind ``act_batch`` (the interface the batched loop prefers)."""

    def act_batch(self, images: np.ndarray, world_from_eef: np.ndarray, gripper: np.ndarray) -> np.ndarray:
        return np.stack([self.act(im, T, g) for im, T, g in zip(images, world_from_eef, gripper, strict=True)])


class HalfSpace:
    """S = {y <= Y_MAX} behind the runtime's interface, with the exact filter of its linear constraint:
    grad h = (0, -1, 0, 0, 0, 0), so the CBF condition is u_y <= alpha h and the QP's solution clips u_y."""

    h_out = -1.0
    axes = SimpleNamespace(lower=(-0.1, -0.6, -0.1, -1.8, -1.8, -1.8), upper=(1.1, 0.6, 0.8, 1.8, 1.8, 1.8))

    def h(self, pos: np.ndarray, quat: np.ndarray) -> float:
        return float(Y_MAX - pos[1])

    def h_batch(self, pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
        return Y_MAX - np.asarray(pos)[:, 1]

    def filter(self, pos, quat, u_nominal, alpha, u_min, u_max, dt):
        u = np.clip(np.asarray(u_nominal, float), u_min, u_max)
        h = self.h(pos, quat)
        bound = alpha * h
        status = "ok"
        if u[1] > bound:
            status = "intervened" if bound >= u_min[1] else "infeasible"
            u[1] = max(bound, u_min[1])
        return SimpleNamespace(u=u, h=h, intervened=not np.array_equal(u, u_nominal), status=status,
                               h_next=Y_MAX - (pos[1] + u[1] * dt))  # the successor the world integrates


def brightness(images: np.ndarray) -> np.ndarray:
    """A scripted monitor feature [B, 1]: the frame's mean intensity in [0, 1]."""
    return np.asarray(images, np.float64).reshape(len(images), -1).mean(axis=1, keepdims=True) / 255.0


def _demos(tmp):
    from pipeline.demo_store import read_demo_store
    from pipeline.sources.synthetic import SyntheticConfig
    from pipeline.synthetic import SceneConfig
    from stages import demos

    syn = SyntheticConfig(n_demos=3, frames=6, width=24, height=24, supersample=1, scene=SceneConfig(texture_px=64))
    demos.run(demos.DemosConfig(synthetic=syn, out=tmp / "demos.zarr", report_dir=tmp / "demos"))
    return read_demo_store(tmp / "demos.zarr")


def _monitor(ds) -> Monitor:
    calib = np.concatenate([np.asarray(ds.episode(n).images) for n in ds.calib])
    feats = brightness(calib)
    return Monitor.calibrate(np.median(feats, axis=0), np.eye(1), feats, MONITOR_RATE, embed=brightness)


@pytest.fixture(scope="module")
def demo_store(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("eval_demos")
    return tmp, _demos(tmp)


@pytest.fixture(scope="module")
def evaluated(demo_store):
    """The stage batched (the default) and one at a time on the same seeds; both outputs."""
    from pipeline.sources.synthetic import grasp_pose

    tmp, ds = demo_store
    grasp = grasp_pose(ds.world_from_goal)
    assert 1.0 / ds.extra["synthetic"]["fps"] == pytest.approx(DT)
    cfg = evaluate.EvaluateConfig(demos=tmp / "demos.zarr", safeset=tmp / "unused.zarr", out_dir=tmp / "eval",
                                  rollouts=ROLLOUTS, world=WorldConfig(horizon=HORIZON), novel_objects=1,
                                  recovery_steps=RECOVERY, alpha=1.0 / DT, direct_states=0, batch_size=5)
    monitor = _monitor(ds)
    out = {}
    for name, batched, policy in (("batched", True, BatchedDriftingGoToGrasp(grasp)),
                                  ("sequential", False, DriftingGoToGrasp(grasp))):
        c = replace(cfg, batched=batched, out_dir=tmp / f"eval_{name}")
        evaluate.run(c, policy=policy, monitor=monitor, safe_set=HalfSpace())
        out[name] = (json.loads((c.out_dir / "metrics.json").read_text()),
                     json.loads((c.out_dir / "rollouts.json").read_text()), c.out_dir)
    out["monitor"] = monitor
    return out


def test_metrics_well_formed(evaluated) -> None:
    m, _, out = evaluated["batched"]
    assert set(m) == set(evaluate.CONDITIONS) | {"wall_time_s", "invariance", "seeds", "monitor", "batched"}
    assert m["batched"] is True and m["seeds"]["seed_set"] == "report"
    assert m["seeds"]["first"] == evaluate.SEED_SETS["report"] and m["seeds"]["rollouts_per_cell"] == ROLLOUTS
    fractions = ("success_rate", "intervention_rate", "violation_rate", "h_negative_rate", "start_outside_rate",
                 "alarm_frame_rate", "alarm_rollout_rate", "stop_rate")
    for cond in evaluate.CONDITIONS:
        assert set(m[cond]) == set(evaluate.MODES) | {"paired"}
        for mode in evaluate.MODES:
            r = m[cond][mode]
            certified = set(evaluate.CERTIFIED_KEYS) if mode in evaluate.SAFE_MODES else set()
            assert set(r) == set(evaluate.METRIC_KEYS) | certified, (cond, mode)
            assert r["n"] == r["rollouts"] == ROLLOUTS and r["success_rate"] == r["successes"] / ROLLOUTS
            assert r["success_ci95_low"] <= r["success_rate"] <= r["success_ci95_high"]
            for k in fractions:
                assert 0.0 <= r[k] <= 1.0, (cond, mode, k, r[k])
        assert m[cond]["raw"]["intervention_rate"] == 0.0 and m[cond]["raw"]["stop_rate"] == 0.0
        assert set(m[cond]["paired"]) == {f"{b}_vs_{a}" for a, b in evaluate.PAIRS}
        for test in m[cond]["paired"].values():
            assert test["n"] == ROLLOUTS and 0.0 <= test["p_value"] <= 1.0
        assert (out / f"rollouts_{cond}.png").stat().st_size > 0
    for cond in ("ood1", "ood3"):
        assert m[cond]["safe"]["push_exit_rate"] is not None  # every OOD rollout was pushed
    table = (out / "table.md").read_text()
    rows = [line for line in table.splitlines() if line.startswith("|")]
    assert len(rows) == 2 + len(evaluate.CONDITIONS)  # header, separator and one row per condition
    for name in evaluate.CONDITION_NAMES.values():
        assert f"| {name} |" in table
    assert "Wilson 95 %" in table and "McNemar" in table and f"n = {ROLLOUTS}" in table and "`report`" in table


def test_batched_equals_one_at_a_time(evaluated) -> None:
    """Same seeds, same results: every rollout's h, statuses, monitor scores and stops, bit for bit."""
    mb, rb, _ = evaluated["batched"]
    ms, rs, _ = evaluated["sequential"]
    assert rb["rollouts"] == rs["rollouts"]
    for key in ("wall_time_s", "batched"):
        mb.pop(key), ms.pop(key)
    assert mb == ms


def test_filter_keeps_h_nonnegative_outside_push_windows(evaluated) -> None:
    m, rec, _ = evaluated["batched"]
    assert rec["recovery_steps"] == RECOVERY and rec["h_tol"] == H_TOL
    for cond in evaluate.CONDITIONS:
        for mode in evaluate.SAFE_MODES:
            for r in rec["rollouts"][cond][mode]:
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
            safe = m[cond][mode]
            assert safe["violation_rate"] == 0.0
            # The world integrates the command as the filter's certificate does: h falls by nothing from there.
            assert abs(safe["certified_drop_p99"]) <= 1e-12 and safe["certified_inside_then_outside_rate"] == 0.0
            assert safe["certified_steps"] > 0
            assert safe["push_return_rate"] in (None, 1.0)
            assert safe["entry_rate"] in (None, 1.0)


def test_filter_changes_the_outcome(evaluated) -> None:
    """Non-vacuous: the raw policy leaves S and misses the grasp; filtered, it stays in S and succeeds."""
    m, rec, _ = evaluated["batched"]
    clean = m["clean"]
    assert clean["raw"]["h_negative_rate"] > 0.3 and clean["raw"]["success_rate"] == 0.0
    assert clean["safe"]["intervention_rate"] > 0.1 and clean["safe"]["success_rate"] == 1.0
    assert clean["safe"]["time_to_success_s"] is not None
    test = clean["paired"]["safe_vs_raw"]
    assert (test["gains"], test["losses"]) == (ROLLOUTS, 0)
    assert test["p_value"] == pytest.approx(2 * 0.5**ROLLOUTS)  # all discordant pairs one way
    # every mode of a condition starts from the same states (a paired comparison) on the report seeds
    for cond in evaluate.CONDITIONS:
        runs = rec["rollouts"][cond]
        for mode in evaluate.MODES:
            assert [r["seed"] for r in runs[mode]] == [evaluate.SEED_SETS["report"] + i for i in range(ROLLOUTS)]
            assert [r["h"][0] for r in runs[mode]] == [r["h"][0] for r in runs["raw"]]


def test_monitor_stops_while_it_alarms(evaluated) -> None:
    """Monitor modes: the alarm is D^2 > threshold, an alarming step commands zero twist (the pose holds until a
    push), and raw/safe record the alarms without acting on them."""
    m, rec, _ = evaluated["batched"]
    monitor = evaluated["monitor"]
    stops = 0
    for cond in evaluate.CONDITIONS:
        for mode in evaluate.MODES:
            for r in rec["rollouts"][cond][mode]:
                d2, alarm, stopped = np.asarray(r["d2"]), np.asarray(r["alarm"]), np.asarray(r["stopped"])
                np.testing.assert_array_equal(alarm, d2 > monitor.threshold)
                np.testing.assert_array_equal(stopped, alarm if mode in evaluate.MONITOR_MODES else False)
                if mode == "monitor":
                    h = np.asarray(r["h"])
                    for t in np.flatnonzero(stopped):
                        if r["push_step"] != t + 1:
                            assert h[t + 1] == h[t]  # held still (h = Y_MAX - y is exact in y)
                    assert all(s == "stop" for s, a in zip(r["status"], stopped, strict=True) if a)
                stops += int(stopped.sum())
    assert stops > 0 and m["clean"]["raw"]["alarm_frame_rate"] > 0  # non-vacuous
    assert m["clean"]["monitor"]["stop_rate"] == pytest.approx(m["clean"]["monitor"]["alarm_frame_rate"])


def test_monitor_that_always_alarms_never_moves(demo_store) -> None:
    """The stop behaviour in the one-at-a-time loop: an alarm on every frame holds the start pose; a monitor
    that never alarms leaves the raw rollout unchanged."""
    from pipeline.sources.synthetic import grasp_pose

    tmp, ds = demo_store
    cfg = evaluate.EvaluateConfig(demos=tmp / "demos.zarr", world=WorldConfig(horizon=8), novel_objects=1)
    backend = evaluate._tabletop_backend(cfg, ds)
    ep = backend.episode("clean", 7)
    policy = DriftingGoToGrasp(grasp_pose(ds.world_from_goal))
    always = Monitor(np.zeros(1), np.eye(1), -1.0, 0.05, 1, embed=brightness)
    never = replace(always, threshold=np.inf)
    ss = HalfSpace()
    held = evaluate.rollout(ep.world, evaluate.Agent(policy, always), ss, ep.start, "monitor", None, None, 0)
    assert len(held["h"]) == 9 and not held["success"]
    np.testing.assert_array_equal(held["poses"], np.broadcast_to(ep.start, held["poses"].shape))
    assert held["status"] == ["stop"] * 8 and held["stopped"].all()
    raw = evaluate.rollout(ep.world, evaluate.Agent(policy), ss, ep.start, "raw", None, None, 0)
    free = evaluate.rollout(ep.world, evaluate.Agent(policy, never), ss, ep.start, "monitor", None, None, 0)
    np.testing.assert_array_equal(free["poses"], raw["poses"])
    assert not free["alarm"].any() and free["status"] == raw["status"]


def test_make_monitor_from_the_embed_stage_statistics(demo_store, tmp_path) -> None:
    """The stage's monitor: the recog.npz mean and precision, the threshold set on the calib split's frames as the
    world renders them; with the policy's own feature tap it shares the policy's forward, and the separately
    loaded encoder gives the same threshold."""
    from dataclasses import asdict

    import torch

    from pipeline.encoders import EncoderSpec, load_encoder
    from pipeline.policy import FORMAT, FORMAT_VERSION, BCModelConfig, BCNet, BCPolicy
    from pipeline.recog import Recog, calibrate, fit_gaussian

    tmp, ds = demo_store
    torch.manual_seed(0)
    model = BCModelConfig(resize=(64, 64), crop=None, num_keypoints=8, feature_dim=6, hidden=(8,))
    H, W = ds.image_size[1], ds.image_size[0]
    policy = BCPolicy(BCNet(model, (H, W), 10, 7), {
        "format": FORMAT, "format_version": FORMAT_VERSION, "model": asdict(model), "image_hw": [H, W],
        "state_dim": 10, "action_dim": 7})
    (tmp_path / "policy").mkdir()
    policy.save(tmp_path / "policy")
    encoder = load_encoder(EncoderSpec(kind="policy", path=str(tmp_path / "policy")))
    frames = np.concatenate([np.asarray(e.images) for e in ds.episodes])
    Recog(stats=fit_gaussian(encoder.embed(frames)), calibration=calibrate(np.ones(2), "paper"),
          encoder=encoder.info()).save(tmp_path / "recog.npz")
    cfg = evaluate.EvaluateConfig(demos=tmp / "demos.zarr", policy=tmp_path / "policy", recog=tmp_path / "recog.npz",
                                  monitor=MonitorConfig(false_alarm_rate=0.2))
    backend = evaluate._tabletop_backend(cfg, ds)
    policy = BCPolicy.load(tmp_path / "policy")
    shared = evaluate.make_monitor(cfg, ds, backend, policy, own_policy=True)
    apart = evaluate.make_monitor(cfg, ds, backend, policy, own_policy=False)
    assert shared.embed is None and apart.embed is not None
    poses = np.concatenate([np.asarray(ds.episode(n).world_from_eef) for n in ds.calib])
    calib = backend.calib_frames(poses)
    assert shared.n_calib == len(calib) == len(poses)
    d2 = apart.score(encoder.embed(calib))
    assert apart.threshold == pytest.approx(conformal_threshold(d2, 0.2), rel=1e-5)
    assert shared.threshold == pytest.approx(apart.threshold, rel=1e-5)
    # The shared forward's actions are act_batch's; its embedding is the encoder's.
    T, g = poses[:3], np.full((3, 1), 0.08)
    actions, emb = evaluate._act_and_embed(policy, calib[:3], T, g)
    np.testing.assert_array_equal(actions, policy.act_batch(calib[:3], T, g))
    np.testing.assert_allclose(emb, encoder.embed(calib[:3]), rtol=1e-5, atol=1e-6)
    with pytest.raises(ConfigError, match="calib_frames 'world' needs the tabletop backend"):
        evaluate.make_monitor(cfg, ds, replace(backend, calib_frames=None), policy, own_policy=True)


def test_conformal_threshold_controls_false_alarms() -> None:
    """On held-out in-distribution frames the alarm rate is the chosen rate: exactly 1 - k / (n + 1) in
    expectation over the calibration draw, within binomial noise for each draw."""
    from pipeline.recog import fit_gaussian

    rng = np.random.default_rng(0)
    D, n_fit, n_cal, n_test, rate, reps = 8, 400, 199, 4000, 0.1, 40
    A = rng.normal(size=(D, D)) / np.sqrt(D) + np.eye(D)
    stats = fit_gaussian(rng.normal(size=(n_fit, D)) @ A)
    rates = []
    for _ in range(reps):
        mon = Monitor.calibrate(stats.mean, stats.precision, rng.normal(size=(n_cal, D)) @ A, rate)
        rates.append(float(np.mean(mon.alarm(mon.score(rng.normal(size=(n_test, D)) @ A)))))
    k = int(np.ceil((n_cal + 1) * (1 - rate)))
    expected = 1 - k / (n_cal + 1)  # 0.1 exactly for n = 199
    per_draw_sd = np.sqrt(expected * (1 - expected) / (n_cal + 2)) + np.sqrt(expected / n_test)  # Beta + binomial
    assert np.mean(rates) == pytest.approx(expected, abs=4 * per_draw_sd / np.sqrt(reps))
    assert max(abs(r - expected) for r in rates) < 4.5 * per_draw_sd
    # The order statistic, exactly; too few scores for the rate: never alarm.
    s = np.arange(1.0, 20.0)  # 19 scores
    assert conformal_threshold(s, 0.05) == 19.0 and conformal_threshold(s, 0.1) == 18.0
    assert conformal_threshold(s[:18], 0.05) == np.inf
    with pytest.raises(ValueError, match="false_alarm_rate"):
        conformal_threshold(s, 0.0)
    with pytest.raises(ConfigError, match="false_alarm_rate"):
        MonitorConfig(false_alarm_rate=1.5)


def test_wilson_and_mcnemar_against_hand_values() -> None:
    lo, hi = evaluate.wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.27753, abs=1e-5)
    lo, hi = evaluate.wilson_interval(5, 10)
    assert (lo, hi) == (pytest.approx(0.23659, abs=1e-5), pytest.approx(0.76341, abs=1e-5))
    base = np.array([0, 0, 0, 0, 0, 0, 0, 1, 1, 1], bool)
    treat = np.array([1, 1, 1, 1, 1, 1, 1, 0, 1, 1], bool)
    t = evaluate.mcnemar_exact(base, treat)
    assert (t["gains"], t["losses"], t["n"]) == (7, 1, 10)
    assert t["p_value"] == pytest.approx(2 * (1 + 8) / 2**8)  # two-sided binomial tail of 1 in 8
    assert t["difference"] == pytest.approx(0.6)
    assert evaluate.mcnemar_exact(base, base)["p_value"] == 1.0


def test_rollouts_pair_by_seed_in_any_order() -> None:
    recs = lambda wins, seeds: [{"seed": s, "success": w} for w, s in zip(wins, seeds, strict=True)]  # noqa: E731
    raw = recs([True, False, False], [5, 3, 9])
    safe = recs([True, True, False], [9, 5, 3])  # seed 9: raw failed, safe lifted; seeds 3 and 5 agree
    a, b = evaluate.paired_by_seed(raw, safe)
    assert a.tolist() == [False, True, False] and b.tolist() == [False, True, True]  # seeds 3, 5, 9
    assert evaluate.paired({"raw": raw, "safe": safe})["safe_vs_raw"]["gains"] == 1
    with pytest.raises(ValueError, match=r"ctx: raw and safe rollouts are not paired by seed.*1 seeds in one only"):
        evaluate.paired_by_seed(raw, safe[:2], context="ctx: ")
    with pytest.raises(ValueError, match="3 rollouts of 2 seeds"):  # a seed twice is not a pair
        evaluate.paired_by_seed(recs([True] * 3, [1, 1, 2]), recs([True] * 3, [1, 2, 2]))


def test_ood_starts_are_outside_the_demo_start_ranges(demo_store) -> None:
    """OOD-I starts lie in the OOD ranges, outside the demos' (distance and |azimuth| both disjoint), on both
    sides; an overlapping range is refused before any rollout."""
    from pipeline.sources.synthetic import SyntheticConfig

    tmp, ds = demo_store
    cfg = evaluate.EvaluateConfig(demos=tmp / "demos.zarr")
    backend = evaluate._tabletop_backend(cfg, ds)
    goal = ds.world_from_goal[:3, 3]
    d, az, el = [], [], []
    for seed in cfg.seeds:
        p = backend.episode("ood1", seed).start[:3, 3] - goal
        d.append(np.linalg.norm(p))
        az.append(np.degrees(np.arctan2(-p[1], -p[0])))
        el.append(np.degrees(np.arcsin(p[2] / np.linalg.norm(p))))
    d, az, el = map(np.asarray, (d, az, el))
    demo = SyntheticConfig(**{k: v for k, v in ds.extra["synthetic"]["config"].items() if k != "scene"})
    eps = 1e-9
    assert np.all((d >= cfg.ood_start_distance[0] - eps) & (d <= cfg.ood_start_distance[1] + eps))
    assert np.all(d >= demo.start_distance[1] - eps)
    assert np.all((np.abs(az) >= cfg.ood_start_azimuth_deg[0] - eps) & (np.abs(az) <= cfg.ood_start_azimuth_deg[1] + eps))
    assert np.all(np.abs(az) >= demo.start_azimuth_deg[1] - eps) and (az > 0).any() and (az < 0).any()
    assert np.all((el >= demo.start_elevation_deg[0] - eps) & (el <= demo.start_elevation_deg[1] + eps))  # null
    # The push is given by its pose-space magnitude.
    ep = backend.episode("ood1", cfg.seeds[0])
    assert cfg.push_distance[0] <= np.linalg.norm(ep.push[1]) <= cfg.push_distance[1]
    assert cfg.push_rotation_deg[0] <= np.degrees(np.linalg.norm(ep.push[2])) <= cfg.push_rotation_deg[1]
    ranges = {"start_distance": (0.28, 0.40), "start_azimuth_deg": (-45.0, 45.0), "start_elevation_deg": (35.0, 65.0)}
    with pytest.raises(ConfigError, match=r"ood_start_distance \[0.38, 0.48\] overlaps the demos' start_distance"):
        evaluate.check_ood_starts(replace(cfg, ood_start_distance=(0.38, 0.48)), ranges)
    with pytest.raises(ConfigError, match="ood_start_azimuth_deg"):
        evaluate.check_ood_starts(replace(cfg, ood_start_azimuth_deg=(30.0, 75.0)), ranges)
    with pytest.raises(ConfigError, match="ood_start_elevation_deg"):
        evaluate.check_ood_starts(replace(cfg, ood_start_elevation_deg=(60.0, 80.0)), ranges)
    evaluate.check_ood_starts(replace(cfg, ood_start_elevation_deg=(65.0, 80.0)), ranges)  # touching is disjoint


def test_render_batch_matches_the_scene_renderer() -> None:
    """pipeline.world.render_batch is TabletopScene.render(supersample=1) bit for bit, clutter and gripper
    included, for cameras in several scenes at once (the textures shared by scene_with_boxes)."""
    from pipeline.sources.common import intrinsics_from_fovy
    from pipeline.sources.synthetic import SyntheticConfig, camera_mount, start_pose
    from pipeline.synthetic import SceneConfig, TabletopScene
    from pipeline.world import render_batch, scene_with_boxes

    syn = SyntheticConfig(start_distance=(0.1, 0.6), start_azimuth_deg=(-120, 120), start_elevation_deg=(5, 85),
                          start_rotation_noise_deg=30)
    eef_from_cam = camera_mount(syn)
    sc = SceneConfig(texture_px=64, distractor=True)
    base = TabletopScene(sc, eef_from_cam=eef_from_cam, gripper_in_view=True)
    rng = np.random.default_rng(3)
    boxes = evaluate._novel_boxes(rng, base.world_from_goal[:3, 3], 3)
    cluttered = scene_with_boxes(base, boxes)
    reference = TabletopScene(sc, eef_from_cam=eef_from_cam, gripper_in_view=True, extra_boxes=boxes)
    K = intrinsics_from_fovy(70.0, 40, 32)
    cams = np.stack([start_pose(rng, syn, base.world_from_goal) for _ in range(11)]) @ eef_from_cam
    scenes = [cluttered if i % 3 else base for i in range(len(cams))]
    out = render_batch(scenes, cams, K, 40, 32)
    for i, T in enumerate(cams):
        ref = (reference if scenes[i] is cluttered else base).render(T, K, 40, 32, supersample=1).rgb
        np.testing.assert_array_equal(out[i], ref)
    assert len({out[i].tobytes() for i in range(len(cams))}) == len(cams)  # the views differ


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
    def rec(h, push=None, success=None, alarm=None):
        h = np.asarray(h, float)
        n = len(h) - (1 if success is not None else 0)
        alarm = np.zeros(n, bool) if alarm is None else np.asarray(alarm, bool)
        return {"h": h, "push_step": push, "counted": evaluate.counted_mask(h, push, 2), "status": ["ok"] * n,
                "intervened": np.array([True] + [False] * (n - 1)), "success": success is not None,
                "time_to_success": success, "d2": np.where(alarm, 2.0, 0.0), "alarm": alarm, "stopped": alarm}

    a = rec([-0.2, 0.1, 0.1, 0.1], success=3, alarm=[0, 1, 1])  # outside start, enters at step 1
    b = rec([0.1, 0.1, -0.3, -0.1, 0.2, -0.1], push=2)  # pushed out at 2, back by 4, a violation at 5
    c = rec([-0.5, -0.4, -0.3])  # never enters
    s = evaluate.summarize([a, b, c], dt=0.1, recovery=2)
    assert (s["n"], s["successes"]) == (3, 1) and s["success_rate"] == pytest.approx(1 / 3)
    assert (s["success_ci95_low"], s["success_ci95_high"]) == pytest.approx(evaluate.wilson_interval(1, 3))
    assert s["violation_rate"] == pytest.approx(1 / 7)  # counted: a[1:4], b[0,1,4,5]; violating: b[5]
    assert s["h_negative_rate"] == pytest.approx(7 / 13)
    assert s["start_outside_rate"] == pytest.approx(2 / 3) and s["entry_rate"] == pytest.approx(0.5)
    assert s["entry_time_s"] == pytest.approx(0.1)
    assert s["push_exit_rate"] == 1.0 and s["push_return_rate"] == 1.0
    assert s["intervention_rate"] == pytest.approx(3 / 12) and s["time_to_success_s"] == pytest.approx(0.3)
    assert s["alarm_frame_rate"] == pytest.approx(2 / 12) and s["stop_rate"] == pytest.approx(2 / 12)
    assert s["alarm_rollout_rate"] == pytest.approx(1 / 3)


def test_certified_drops_against_hand_count() -> None:
    """drop = certified h of step t minus h of state t + 1, over certified steps but the push's; outside: of those
    certified >= 0, the ones that landed below -h_tol."""
    nan = float("nan")
    a = {"h": [0.3, 0.1, -0.02, 0.05], "certified": [0.12, 0.01, nan], "push_step": None}
    b = {"h": [0.2, 0.2, -0.5, 0.1], "certified": [0.2, 0.15, -0.1], "push_step": 2}  # the push moves it at 2
    drop, out = evaluate.certified_drops([a, b], h_tol=1e-6)
    np.testing.assert_allclose(drop, [0.02, 0.03, 0.0, -0.2])
    np.testing.assert_array_equal(out, [False, True, False])  # b's last step certified -0.1 < 0: not counted
    assert evaluate.certified_drops([{"h": [0.1], "certified": [], "push_step": None}])[0].size == 0


def test_rejects_bad_config(tmp_path) -> None:
    with pytest.raises(ConfigError, match="backend"):
        evaluate.EvaluateConfig(backend="gazebo")
    with pytest.raises(ConfigError, match="recovery_steps"):
        evaluate.EvaluateConfig(recovery_steps=-1)
    with pytest.raises(ConfigError, match="h_tol"):
        evaluate.EvaluateConfig(h_tol=-1.0)
    for bad in (-0.01, float("nan")):
        with pytest.raises(ConfigError, match="filter_margin"):
            evaluate.EvaluateConfig(filter_margin=bad)
    with pytest.raises(ConfigError, match="ood9"):
        evaluate.EvaluateConfig(conditions=("clean", "ood9"))
    with pytest.raises(ConfigError, match="seed_set"):
        evaluate.EvaluateConfig(seed_set="train")
    with pytest.raises(ConfigError, match="modes"):
        evaluate.EvaluateConfig(modes=("raw", "shielded"))
    with pytest.raises(ConfigError, match="ood_start_azimuth_deg"):
        evaluate.EvaluateConfig(ood_start_azimuth_deg=(-75.0, 75.0))  # a magnitude range
    with pytest.raises(ConfigError, match="at least one"):
        evaluate.EvaluateConfig(ood_start_distance=None, ood_start_azimuth_deg=None)
    with pytest.raises(ConfigError, match="calib_frames"):
        MonitorConfig(calib_frames="train")
    # The seed sets are disjoint, whatever the cell size.
    tune, report = (evaluate.EvaluateConfig(seed_set=s, rollouts=evaluate.MAX_ROLLOUTS).seeds for s in ("tune", "report"))
    assert not set(tune) & set(report)


def test_world_integrates_twist_exactly() -> None:
    """TabletopWorld.step: p + v dt and Exp(omega dt) R after clipping (against scipy's rotation)."""
    from scipy.spatial.transform import Rotation

    from pipeline.world import kinematic_step, step_pose

    rng = np.random.default_rng(0)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=1).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    u = rng.normal(size=6)
    T2 = step_pose(T, u, 0.1)
    np.testing.assert_allclose(T2[:3, 3], T[:3, 3] + 0.1 * u[:3], atol=1e-12)
    np.testing.assert_allclose(T2[:3, :3], Rotation.from_rotvec(0.1 * u[3:]).as_matrix() @ T[:3, :3], atol=1e-12)
    assert pose_error(T2, T2) == (0.0, 0.0)
    cfg = WorldConfig()
    T3, applied = kinematic_step(T, 10 * u, 0.1, cfg)
    np.testing.assert_array_equal(applied, np.clip(10 * u, -cfg.u_max, cfg.u_max))
    np.testing.assert_array_equal(T3, step_pose(T, applied, 0.1))


def test_invariance_counts_inside_unpushed_safe_runs(monkeypatch) -> None:
    """The issue-14 block: only safe rollouts started inside S and not pushed; stored h < 0 counted; the
    direct scorer's h on a seeded sample of their visited states."""
    def run(h, push=None):
        h = np.asarray(h, float)
        return {"h": h, "push_step": push, "poses": np.tile(np.eye(4), (len(h), 1, 1)) * np.arange(1, len(h) + 1)[:, None, None]}

    runs = [run([0.2, 0.1, -0.01]), run([0.3, 0.3]), run([-0.1, 0.2]), run([0.5, -0.4, -0.4], push=1)]
    seen = {}

    def fake_direct_h(ss, poses, scorer):
        seen["poses"] = poses
        return np.where(poses[:, 0, 0] == 1.0, -1.0, 1.0)  # the first visited state of each run scores < 0

    monkeypatch.setattr(evaluate, "direct_h", fake_direct_h)
    inv = evaluate.invariance(runs, None, 10, scorer=object(), seed=0)
    assert (inv["rollouts"], inv["states"], inv["stored_h_negative_states"]) == (2, 5, 1)
    assert inv["stored_h_min"] == pytest.approx(-0.01)
    assert inv["direct_states"] == 5 and inv["direct_h_negative_rate"] == pytest.approx(2 / 5)
    assert len(seen["poses"]) == 5
    assert evaluate.invariance(runs, None, 0, scorer=object(), seed=0)["direct_h_negative_rate"] is None


Z_MIN = 0.10  # the v2 artifact's table clearance: the scripted approach to the grasp (z = 0.025) crosses it


def test_stage_on_a_v2_artifact_with_the_runtime_filter(demo_store, tmp_path) -> None:
    """The stage through safeset.load and the runtime's certified filter: safe rollouts started inside S and not
    pushed never leave it (issue 14's invariance), and direct scoring with a scorer that returns the stored rho
    agrees with the artifact's h at the visited states."""
    from pipeline.sources.synthetic import grasp_pose
    from tests.safeset_factory import Scene, write_scene

    tmp, ds = demo_store
    grasp = grasp_pose(ds.world_from_goal)
    goal = tuple(float(v) for v in ds.world_from_goal[:3, 3])
    rho = 0.9
    scene = Scene(goal=goal, lower=(0.0, -0.55, -0.05, -1.6, -1.6, -1.6), step=(0.1, 0.1, 0.1, 0.8, 0.8, 0.8),
                  shape=(12, 12, 7, 5, 5, 5), reference_rotvec=tuple(so3_log(grasp[:3, :3])), rho="constant",
                  rho_value=rho, holes=0, tau=0.3, dt=DT, alpha=1.0 / DT, fov_sigma=0.6,
                  constraints={"d_min": 0.0, "d_max": 0.7, "z_min": Z_MIN, "theta_max_deg": 80.0,
                               "table_scale": 0.05, "near_goal": 0.08})
    camera = {"K": np.asarray(ds.K, float), "width": ds.image_size[0], "height": ds.image_size[1],
              "eef_from_cam": np.asarray(ds.eef_from_cam, float)}
    write_scene(tmp_path / "safeset.zarr", scene, camera=camera,
                provenance={"writer": "tests/test_evaluate.py", "tau_direct": scene.tau})

    def scorer(world_from_cam):  # RECOG = the stored rho, the goal never occluded
        return np.full(len(world_from_cam), rho), np.full(len(world_from_cam), np.inf)

    cfg = evaluate.EvaluateConfig(demos=tmp / "demos.zarr", safeset=tmp_path / "safeset.zarr", out_dir=tmp_path / "eval",
                                  conditions=("clean", "ood1"), modes=("raw", "safe"), rollouts=3,
                                  world=WorldConfig(horizon=12), direct_states=20, render_ahead=False)
    evaluate.run(cfg, policy=BatchedDriftingGoToGrasp(grasp), scorer=scorer)
    m = json.loads((cfg.out_dir / "metrics.json").read_text())
    assert m["clean"]["safe"]["n"] == 3 and m["monitor"] is None
    inv = m["invariance"]
    clean = m["clean"]
    assert clean["raw"]["h_negative_rate"] > 0.1 and clean["safe"]["intervention_rate"] > 0.1  # non-vacuous
    assert clean["safe"]["h_negative_rate"] == 0.0
    assert inv["stored_h_negative_states"] == 0
    assert inv["rollouts"] == 3 and inv["direct_states"] == 20 and inv["direct_h_negative_rate"] == 0.0
    # direct_h is the artifact's own h where RECOG is its rho: the same closed-form FOV and m_low.
    import safeset
    from pipeline.sources.synthetic import SyntheticConfig, start_pose
    from safeset.conventions import matrix_to_quat

    ss = safeset.load(cfg.safeset)
    rng = np.random.default_rng(1)
    poses = np.stack([start_pose(rng, SyntheticConfig(start_distance=(0.05, 0.4)), ds.world_from_goal)
                      for _ in range(50)])
    h_grid = ss.h_batch(poses[:, :3, 3], matrix_to_quat(poses[:, :3, :3]))
    np.testing.assert_allclose(evaluate.direct_h(ss, poses, scorer), h_grid, atol=1e-6)

    # With a filter margin the safe rollouts hold {h >= margin} once there (the kinematic world integrates the
    # command exactly), while every reported h is still the shipped one.
    margin = 0.1
    cm = replace(cfg, out_dir=tmp_path / "eval_margin", conditions=("clean",), filter_margin=margin, direct_states=0)
    evaluate.run(cm, policy=BatchedDriftingGoToGrasp(grasp), scorer=scorer)
    rec = json.loads((cm.out_dir / "rollouts.json").read_text())["rollouts"]["clean"]
    assert [r["h"] for r in rec["raw"]] == [r["h"] for r in json.loads(
        (cfg.out_dir / "rollouts.json").read_text())["rollouts"]["clean"]["raw"]]  # raw: no filter, same h
    held = 0
    for r in rec["safe"]:
        h = np.asarray(r["h"])
        above = np.flatnonzero(h >= margin)
        if len(above):
            assert np.all(h[above[0]:] >= margin - 1e-9), h
            held += len(h) - above[0]
    assert held > 10
    mm = json.loads((cm.out_dir / "metrics.json").read_text())["clean"]["safe"]
    assert abs(mm["certified_drop_p99"]) <= 1e-9 and mm["intervention_rate"] > clean["safe"]["intervention_rate"]


class Descend:
    """A constant downward twist: the raw policy goes through the floor of S = {z >= Z_FLOOR}."""

    def act(self, image: np.ndarray, world_from_eef: np.ndarray, gripper: np.ndarray) -> np.ndarray:
        assert image.dtype == np.uint8 and image.ndim == 3
        return np.array([0.0, 0.0, -0.25, 0.0, 0.0, 0.0, 0.08])


Z_FLOOR = 0.95  # m in MuJoCo's world frame: 6 cm below the Panda's home grip site in Lift
IK_TOL = 1e-4  # the kinematic Lift world follows the integrated twist up to its IK residual


class Floor(HalfSpace):
    """S = {z >= Z_FLOOR}: h = z - Z_FLOOR, the exact filter of its linear constraint (u_z >= -alpha h)."""

    def h(self, pos, quat):
        return float(pos[2] - Z_FLOOR)

    def h_batch(self, pos, quat):
        return np.asarray(pos)[:, 2] - Z_FLOOR

    def filter(self, pos, quat, u_nominal, alpha, u_min, u_max, dt):
        u = np.clip(np.asarray(u_nominal, float), u_min, u_max)
        h = self.h(pos, quat)
        status = "ok"
        if u[2] < -alpha * h:
            u[2], status = min(-alpha * h, u_max[2]), "intervened"
        return SimpleNamespace(u=u, h=h, intervened=not np.array_equal(u, u_nominal), status=status,
                               h_next=pos[2] + u[2] * dt - Z_FLOOR)


@pytest.mark.slow
def test_robosuite_lift_world_with_filter(tmp_path) -> None:
    """The optional robosuite backend: exact twist semantics, and the stage's clean + OOD-I runs on Lift."""
    require_sim()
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

    cfg = evaluate.EvaluateConfig(backend="robosuite", robosuite=rs, conditions=("clean", "ood1"), modes=("raw", "safe"),
                                  out_dir=tmp_path / "eval", rollouts=1, world=WorldConfig(horizon=10),
                                  recovery_steps=3, h_tol=IK_TOL, alpha=1.0 / world.dt, direct_states=0)
    evaluate.run(cfg, policy=Descend(), safe_set=Floor())
    m = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    rec = json.loads((tmp_path / "eval" / "rollouts.json").read_text())
    assert m["clean"]["raw"]["h_negative_rate"] > 0  # the raw descent leaves S within the horizon
    assert m["batched"] is False  # one simulator: one episode at a time
    for cond in ("clean", "ood1"):
        assert m[cond]["safe"]["violation_rate"] == 0.0
        for r in rec["rollouts"][cond]["safe"]:
            h = np.asarray(r["h"])
            assert np.all(h[np.asarray(r["counted"], bool)] >= -IK_TOL)
    # The cluttered and novel-object conditions run in worlds of their own (tests/test_robosuite_objects.py).

