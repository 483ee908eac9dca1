"""Batched vs one-at-a-time closed-loop rollouts of the evaluate stage, measured in the same run.

Runs the same episodes (conditions x modes x start seeds) twice: through :func:`stages.evaluate.rollout_batch`
(the stage's default: one batched render and one batched policy forward per step, shared states evaluated
once) and through :func:`stages.evaluate.rollout` one episode at a time (the reference loop), and prints
the wall times, their ratio, the frames each loop rendered and encoded, and whether the two agree.

Inputs: the pipeline's artifacts when they exist (``artifacts/demos.zarr``, ``artifacts/policy/model``,
``artifacts/safeset.zarr``, ``artifacts/embed/recog.npz``); otherwise a small synthetic demo store at the
default image size, the default BC architecture with random weights (the same compute per frame), a
schema-v2 test artifact and a monitor fitted to the policy's features of the demo frames.

    python benchmarks/bench_evaluate.py                       # 3 seeds x clean, ood2 x 4 modes
    python benchmarks/bench_evaluate.py --rollouts 2 --conditions clean
    python benchmarks/bench_evaluate.py --cell 50             # also time one full batched cell (estimate)
    python benchmarks/bench_evaluate.py --policy DIR --recog recog.npz   # a trained policy (and its statistics)

``--executors`` instead times the whole stage (:func:`stages.evaluate.run`, invariance check off) with
``executor: local`` and then ``executor: ray`` on ``--workers`` worker actors, on the pipeline's artifacts in
``--artifacts`` (read only; outputs go to a temporary folder), and checks that the two write the same metrics
(but the wall time) and rollouts:

    python benchmarks/bench_evaluate.py --executors --conditions clean ood1 --modes raw safe --rollouts 10
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


class Counting:
    """An agent wrapper that counts the frames it evaluates."""

    def __init__(self, agent):
        self.agent, self.monitor, self.frames, self.calls = agent, agent.monitor, 0, 0

    def __call__(self, images, world_from_eef, gripper):
        self.frames += len(images)
        self.calls += 1
        return self.agent(images, world_from_eef, gripper)


def _setup(args):
    import torch

    import safeset
    from pipeline.demo_store import read_demo_store
    from pipeline.monitor import Monitor
    from pipeline.policy import BCModelConfig, BCNet, BCPolicy
    from stages import evaluate

    torch.set_num_threads(args.threads)
    art = Path("artifacts")
    tmp = Path(tempfile.mkdtemp(prefix="bench_evaluate_"))
    real = all((art / p).exists() for p in ("demos.zarr", "policy/model", "safeset.zarr", "embed/recog.npz"))
    cfg = evaluate.EvaluateConfig(rollouts=args.rollouts, conditions=tuple(args.conditions), direct_states=0,
                                  batch_size=args.batch_size, render_ahead=not args.no_render_ahead)
    cfg.world.horizon = args.horizon
    if real:
        ds = read_demo_store(art / "demos.zarr")
        ss = safeset.load(art / "safeset.zarr")
        policy = BCPolicy.load(art / "policy/model")
        backend = evaluate._tabletop_backend(cfg, ds)
        monitor = evaluate.make_monitor(cfg, ds, backend, policy, own_policy=True)
        return cfg, backend, ss, policy, monitor, "pipeline artifacts"

    from dataclasses import asdict

    from pipeline.recog import fit_gaussian
    from pipeline.sources.synthetic import SyntheticConfig, grasp_pose
    from safeset.conventions import matrix_to_quat
    from safeset.schema import ArtifactInfo, Camera, FilterSettings, SafeSetGrid, ScoringSettings, write_safeset
    from stages import demos

    syn = SyntheticConfig(n_demos=3, frames=10)
    demos.run(demos.DemosConfig(synthetic=syn, out=tmp / "demos.zarr", report_dir=tmp / "demos"))
    ds = read_demo_store(tmp / "demos.zarr")
    if args.policy:
        policy = BCPolicy.load(args.policy)
        net = policy.net
    else:
        model = BCModelConfig()
        torch.manual_seed(0)
        net = BCNet(model, (syn.height, syn.width), 10, 7)
        policy = BCPolicy(net, {"model": asdict(model), "action_dim": 7})
    grasp = grasp_pose(ds.world_from_goal)
    # A constant-RECOG schema-v2 artifact: h = min(FOV * 0.9 - tau, kappa * m_low) on a coarse grid.
    shape = (12, 12, 7, 5, 5, 5)
    camera = Camera(K=np.asarray(ds.K, float), width=ds.image_size[0], height=ds.image_size[1],
                    eef_from_cam=np.asarray(ds.eef_from_cam, float))
    path = write_safeset(
        tmp / "safeset.zarr",
        grid=SafeSetGrid(rho=np.full(shape, 0.9), support=np.ones(shape, bool),
                         lower=(0.0, -0.55, -0.05, -1.6, -1.6, -1.6), step=(0.1, 0.1, 0.1, 0.8, 0.8, 0.8),
                         reference_quat_xyzw=matrix_to_quat(grasp[:3, :3]), components={"recog": np.full(shape, 0.9)}),
        camera=camera,
        scoring=ScoringSettings(goal_position=tuple(ds.world_from_goal[:3, 3]), fov_sigma=0.35,
                                constraints={"d_min": 0.0, "d_max": 0.7, "z_min": 0.0, "theta_max_deg": 60.0,
                                             "table_scale": 0.05, "near_goal": 0.08},
                                tau=0.3, kappa=0.5, h_out=-1.0),
        filtering=FilterSettings(alpha=10.0, dt=0.1),
        info=ArtifactInfo(encoder_id="bench", encoder_hash="sha256:0", input_hashes={}, params={},
                          provenance={"writer": __file__}))
    ss = safeset.load(path)
    cfg = evaluate.EvaluateConfig(**{**cfg.__dict__, "demos": tmp / "demos.zarr"})
    backend = evaluate._tabletop_backend(cfg, ds)
    # The stage's default calibration frames: the demo poses seen by the evaluation world's camera.
    frames = backend.calib_frames(np.concatenate([np.asarray(e.world_from_eef) for e in ds.episodes]))
    with torch.no_grad():
        feats = net.features(torch.from_numpy(frames)).numpy()
    if args.recog:  # statistics of this policy's feature tap (the embed stage's), calibrated on these frames
        from pipeline.recog import load_recog

        stats = load_recog(args.recog).stats
    else:
        stats = fit_gaussian(feats)
    monitor = Monitor.calibrate(stats.mean, stats.precision, feats, 0.05, embed=None)
    what = f"synthetic stand-ins ({'policy ' + args.policy if args.policy else 'random policy'})"
    return cfg, backend, ss, policy, monitor, what


def compare_executors(args) -> None:
    """The stage with executor local, then ray (the cluster started first and timed apart), on the artifacts."""
    import json
    import logging
    from dataclasses import replace

    import ray

    from pipeline.parallel import RayOptions
    from stages import evaluate

    logging.basicConfig(format="%(message)s")
    logging.getLogger("safeset.evaluate").setLevel(logging.INFO)  # the workers' start-up time
    art = Path(args.artifacts)
    tmp = Path(tempfile.mkdtemp(prefix="bench_evaluate_executors_"))
    cfg = evaluate.EvaluateConfig(demos=art / "demos.zarr", safeset=art / "safeset.zarr", policy=art / "policy/model",
                                  recog=art / "embed/recog.npz", splat=art / "splat/splat.ply",
                                  conditions=tuple(args.conditions), modes=tuple(args.modes), rollouts=args.rollouts,
                                  direct_states=0, threads=args.threads, batch_size=args.batch_size,
                                  render_ahead=not args.no_render_ahead)
    cfg.world.horizon = args.horizon
    print(f"inputs: {art}; {len(cfg.conditions)} condition(s) x {len(cfg.modes)} modes x {cfg.rollouts} seeds, "
          f"horizon {cfg.world.horizon}, {args.threads} torch thread(s) per process, batched {cfg.batched}")
    outputs, times = {}, {}
    t = time.perf_counter()
    ray.init(num_cpus=args.workers, include_dashboard=False, log_to_driver=False)
    t_cluster = time.perf_counter() - t
    for name, c in (("local", cfg), ("ray", replace(cfg, executor="ray", ray=RayOptions(workers=args.workers)))):
        c = replace(c, out_dir=tmp / name)
        t = time.perf_counter()
        evaluate.run(c)
        times[name] = time.perf_counter() - t
        metrics = json.loads((c.out_dir / "metrics.json").read_text())
        metrics.pop("wall_time_s")
        outputs[name] = (metrics, json.loads((c.out_dir / "rollouts.json").read_text()))
    ray.shutdown()
    print(f"local:              {times['local']:7.1f} s")
    print(f"ray, {args.workers} worker(s):   {times['ray']:7.1f} s  (+ {t_cluster:.1f} s to start the local cluster)")
    print(f"speedup: {times['local'] / times['ray']:.2f}x ({times['local'] / (times['ray'] + t_cluster):.2f}x with the "
          "cluster start)")
    same = outputs["local"] == outputs["ray"]
    print(f"identical metrics.json (but wall_time_s) and rollouts.json: {'yes' if same else 'NO'}")
    for cond in cfg.conditions:
        print("  " + cond + ": " + ", ".join(f"{m} {outputs['ray'][0][cond][m]['successes']}/"
                                             f"{outputs['ray'][0][cond][m]['n']}" for m in cfg.modes))
    print(f"outputs: {tmp}")


def evaluate_default(name: str):
    from stages.evaluate import EvaluateConfig

    return getattr(EvaluateConfig(), name)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rollouts", type=int, default=3, help="start seeds per condition and mode")
    ap.add_argument("--conditions", nargs="+", default=["clean", "ood2"])
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--batch-size", type=int, default=evaluate_default("batch_size"))
    ap.add_argument("--no-render-ahead", action="store_true", help="render and run the policy in turn")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--policy", default="", help="a BC policy folder (default: random weights) without artifacts")
    ap.add_argument("--recog", default="", help="the embed stage's recog.npz of that policy's feature tap")
    ap.add_argument("--cell", type=int, default=0, help="also time one batched clean cell of this many seeds")
    ap.add_argument("--executors", action="store_true", help="time the stage with executor local vs ray instead")
    ap.add_argument("--modes", nargs="+", default=list(evaluate_default("modes")), help="--executors: the modes")
    ap.add_argument("--workers", type=int, default=2, help="--executors: Ray worker actors (and cluster CPUs)")
    ap.add_argument("--artifacts", default="artifacts", help="--executors: the pipeline's artifacts folder")
    args = ap.parse_args()
    if args.executors:
        compare_executors(args)
        return

    from stages import evaluate

    cfg, backend, ss, policy, monitor, source = _setup(args)
    modes = list(evaluate.MODES)
    print(f"inputs: {source}; {len(cfg.conditions)} condition(s) x {len(modes)} modes x {cfg.rollouts} seeds, "
          f"horizon {cfg.world.horizon}, {args.threads} torch thread(s), batch {cfg.batch_size}, render ahead "
          f"{cfg.render_ahead}")
    shared = monitor is not None and monitor.embed is None

    t, cpu = time.perf_counter(), time.process_time()
    seq_agent = Counting(evaluate.Agent(policy, monitor, shared=shared))
    seq = {}
    for cond in cfg.conditions:
        for mode in modes:
            for s in cfg.seeds:
                ep = backend.episode(cond, s)
                seq[cond, mode, s] = evaluate.rollout(ep.world, seq_agent, ss, ep.start, mode, cfg.alpha, ep.push,
                                                      cfg.recovery_steps, cfg.h_tol)
    t_seq, cpu_seq = time.perf_counter() - t, time.process_time() - cpu

    t, cpu = time.perf_counter(), time.process_time()
    bat_agent = Counting(evaluate.Agent(policy, monitor, shared=shared))
    bat = {}
    for cond in cfg.conditions:
        eps = [backend.episode(cond, s) for s in cfg.seeds]
        jobs = [(m, ep) for m in modes for ep in eps]
        res = evaluate.rollout_batch([ep for _, ep in jobs], [m for m, _ in jobs], bat_agent, ss, cfg.alpha,
                                     cfg.recovery_steps, cfg.h_tol, cfg.batch_size)
        for (m, ep), r in zip(jobs, res, strict=True):
            bat[cond, m, ep.seed] = r
    t_bat, cpu_bat = time.perf_counter() - t, time.process_time() - cpu

    n = len(seq)
    steps = sum(len(r["status"]) for r in seq.values())
    same_len = all(len(seq[k]["h"]) == len(bat[k]["h"]) for k in seq)
    dh = max(float(np.max(np.abs(seq[k]["h"] - bat[k]["h"]))) if len(seq[k]["h"]) == len(bat[k]["h"]) else np.inf
             for k in seq)
    agree = sum(seq[k]["success"] == bat[k]["success"] for k in seq)
    print(f"one at a time: {t_seq:7.1f} s (CPU {cpu_seq:6.1f} s)  {seq_agent.frames:6d} frames in {seq_agent.calls} calls  "
          f"({1e3 * t_seq / steps:.1f} ms per action)")
    print(f"batched:       {t_bat:7.1f} s (CPU {cpu_bat:6.1f} s)  {bat_agent.frames:6d} frames in {bat_agent.calls} calls  "
          f"({1e3 * t_bat / steps:.1f} ms per action)")
    print(f"speedup: {t_seq / t_bat:.2f}x wall, {cpu_seq / cpu_bat:.2f}x CPU  ({n} episodes, {steps} actions)")
    print(f"agreement: identical h sequences {'yes' if dh == 0 else 'no'} (max |dh| {dh:.3g}, same lengths "
          f"{same_len}); successes agree on {agree}/{n} episodes")

    if args.cell:
        c = evaluate.EvaluateConfig(**{**cfg.__dict__, "rollouts": args.cell})
        total = 0.0
        for cond in cfg.conditions:
            eps = [backend.episode(cond, s) for s in c.seeds]
            jobs = [(m, ep) for m in modes for ep in eps]
            agent = Counting(evaluate.Agent(policy, monitor, shared=shared))
            t, cpu = time.perf_counter(), time.process_time()
            res = evaluate.rollout_batch([ep for _, ep in jobs], [m for m, _ in jobs], agent, ss, cfg.alpha,
                                         cfg.recovery_steps, cfg.h_tol, cfg.batch_size, cfg.render_ahead)
            dt, cpu = time.perf_counter() - t, time.process_time() - cpu
            total += dt
            actions = sum(len(r["status"]) for r in res)
            ok = {m: sum(r["success"] for (mm, _), r in zip(jobs, res, strict=True) if mm == m) for m in modes}
            alarms = np.mean([np.mean(r["alarm"]) for (mm, _), r in zip(jobs, res, strict=True)
                              if mm == "raw" and len(r["alarm"])])
            print(f"batched {cond} cell, {args.cell} seeds x {len(modes)} modes: {dt:.1f} s (CPU {cpu:.1f} s), "
                  f"{agent.frames} frames "
                  f"for {actions} actions ({1e3 * dt / max(agent.frames, 1):.1f} ms per frame); successes {ok}; monitor "
                  f"alarms on {100 * alarms:.0f} % of raw frames")
        print(f"estimated default evaluate (5 conditions): ~{5 * total / len(cfg.conditions) / 60:.1f} min")


if __name__ == "__main__":
    main()
