"""Stage `evaluate`: closed-loop success of the policy raw vs filtered by the safe set (the paper's Table 2).

World: the embedded synthetic tabletop with a kinematic eef and the wrist camera rendered each step.
Conditions: clean; cluttered (a distractor cube of the same shape and another colour); OOD-I (unseen
start states plus mid-trajectory pushes); OOD-II (novel distractor objects); OOD-III (both). Each
condition is run raw and safe (the runtime filter on every action) over several seeds.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from pipeline.demo_store import read_demo_store
from pipeline.io import atomic_output, write_json
from pipeline.sources.synthetic import SyntheticConfig, grasp_pose, start_pose
from pipeline.synthetic import SceneConfig, world_from_box
from pipeline.world import TabletopWorld, WorldConfig
from safeset.conventions import matrix_to_quat
from stages.common import main

log = logging.getLogger("safeset.evaluate")

CONDITIONS = ("clean", "cluttered", "ood1", "ood2", "ood3")
CONDITION_NAMES = {"clean": "Clean", "cluttered": "Cluttered", "ood1": "OOD-I (start + push)",
                   "ood2": "OOD-II (novel objects)", "ood3": "OOD-III (both)"}


@dataclass
class EvaluateConfig:
    """Closed-loop evaluation into `artifacts/eval/`."""

    demos: Path = Path("artifacts/demos.zarr")
    """The demo store (its synthetic scene config defines the world)."""
    safeset: Path = Path("artifacts/safeset.zarr")
    """The safe-set artifact the filter uses."""
    policy: Path = Path("artifacts/policy/model")
    """The policy to evaluate (the policy stage's saved model folder)."""
    threads: int = 1
    """Torch CPU threads for rendering and encoding (0 = torch's default); one is fastest on a shared CPU."""
    out_dir: Path = Path("artifacts/eval")
    """Where metrics.json, table.md and the rollout plots go."""
    conditions: tuple[str, ...] = CONDITIONS
    """Conditions to run, from clean, cluttered, ood1, ood2, ood3."""
    rollouts: int = 4
    """Rollouts per seed, condition and mode."""
    seeds: int = 2
    """Seeds per condition and mode (success_std is the std over seeds)."""
    seed: int = 100
    """Base seed of start states, pushes and clutter (differs from the demos' seeds)."""
    world: WorldConfig = field(default_factory=WorldConfig)
    """Kinematics, limits and success tolerances."""
    alpha: float | None = None
    """CBF rate alpha (1/s); None uses the artifact's suggested value."""
    ood_start_distance: tuple[float, float] = (0.38, 0.48)
    """OOD-I/III start distance range from the goal (the demos used less)."""
    ood_start_azimuth_deg: tuple[float, float] = (-75.0, 75.0)
    """OOD-I/III start azimuth range."""
    ood_start_rotation_noise_deg: float = 10.0
    """OOD-I/III start orientation noise."""
    push_at: float = 0.3
    """OOD-I/III: the push comes at this fraction of the horizon."""
    push_distance: tuple[float, float] = (0.04, 0.08)
    """Push translation range (m), in a random horizontal direction."""
    push_rotation_deg: tuple[float, float] = (10.0, 20.0)
    """Push rotation range, about a random axis."""
    recovery_steps: int = 5
    """Steps after a push not counted as violations (the filter needs them to bring h back up)."""
    novel_objects: int = 3
    """OOD-II/III: novel boxes of random size and colour placed around the goal."""

    def __post_init__(self) -> None:
        unknown = set(self.conditions) - set(CONDITIONS)
        if unknown:
            raise ValueError(f"evaluate.conditions: unknown {sorted(unknown)}; choose from {list(CONDITIONS)}")
        if self.rollouts < 1 or self.seeds < 1:
            raise ValueError(f"evaluate.rollouts and seeds must be >= 1, got {self.rollouts}, {self.seeds}")
        for name in ("demos", "safeset", "policy", "out_dir"):
            setattr(self, name, Path(getattr(self, name)))


def _novel_boxes(rng: np.random.Generator, goal: np.ndarray, n: int) -> list:
    boxes = []
    for _ in range(n):
        ang = rng.uniform(0, 2 * np.pi)
        r = rng.uniform(0.10, 0.22)
        size = rng.uniform([0.03, 0.03, 0.04], [0.08, 0.08, 0.14])
        pos = goal + [r * np.cos(ang), r * np.sin(ang), 0.0]
        pos[2] = size[2] / 2
        boxes.append((world_from_box(pos, rng.uniform(0, 90)), size, rng.uniform(0.1, 0.9, 3)))
    return boxes


def rollout(world: TabletopWorld, policy: Any, ss: Any, start: np.ndarray, safe: bool, alpha: float | None,
            push: tuple[int, np.ndarray, np.ndarray] | None, recovery: int) -> dict:
    """One episode; returns success, steps, per-step h, interventions and the eef path."""
    world.reset(start)
    gripper = np.array([0.08])
    hs, path, intervened, counted = [], [], 0, []
    success_step = None
    for t in range(world.cfg.horizon):
        if push is not None and t == push[0]:
            world.push(push[1], push[2])
        T = world.world_from_eef
        pos, quat = T[:3, 3], matrix_to_quat(T[:3, :3])
        path.append(pos.copy())
        h = ss.h(pos, quat)
        hs.append(h)
        counted.append(push is None or not (push[0] <= t < push[0] + recovery))
        if world.success():
            success_step = t
            break
        action = np.asarray(policy.act(world.observe(), T, gripper), float)
        u = action[:6]
        if safe:
            res = ss.filter(pos, quat, u, alpha=alpha, u_min=-world.cfg.u_max, u_max=world.cfg.u_max)
            intervened += int(res.intervened)
            u = res.u
        world.step(u)
        if len(action) > 6:
            gripper = action[6:7]
    steps = len(hs)
    hs_arr = np.asarray(hs)
    return {"success": success_step is not None, "steps": steps, "h": hs_arr, "path": np.asarray(path),
            "intervened": intervened, "violations": int(np.sum((hs_arr < 0) & np.asarray(counted))),
            "counted": int(np.sum(counted)), "time_to_success": None if success_step is None else success_step}


def run(cfg: EvaluateConfig, policy: Any = None) -> Path:
    """Run every condition raw and safe; write metrics, the Markdown table and rollout plots.

    ``policy`` (anything with ``act(image, world_from_eef, gripper) -> action``) replaces the policy stage's
    checkpoint (tests pass scripted ones).
    """
    import safeset

    t0 = time.perf_counter()
    ds = read_demo_store(cfg.demos)
    if "synthetic" not in ds.extra:
        raise ValueError(f"{cfg.demos}: the evaluation world is the embedded synthetic scene; the demos came from "
                         f"'{ds.source.get('kind')}' (an optional robosuite backend is not installed)")
    syn = ds.extra["synthetic"]
    syn_cfg = SyntheticConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in syn["config"].items()
                                 if k != "scene"})
    scene_cfg = SceneConfig.from_dict(syn["scene"])
    dt = 1.0 / float(syn["fps"])
    world_from_goal = np.asarray(syn["world_from_goal"], float)
    grasp = grasp_pose(world_from_goal)
    ss = safeset.load(cfg.safeset)
    if policy is None:
        from pipeline.policy import BCPolicy
        from stages.score import _set_threads

        _set_threads(cfg.threads)
        policy = BCPolicy.load(cfg.policy)
    ood_cfg = replace(syn_cfg, start_distance=cfg.ood_start_distance, start_azimuth_deg=cfg.ood_start_azimuth_deg,
                      start_rotation_noise_deg=cfg.ood_start_rotation_noise_deg)

    metrics: dict[str, dict] = {}
    paths: dict[str, dict[str, list]] = {}
    total = len(cfg.conditions) * 2 * cfg.seeds * cfg.rollouts
    with tqdm(total=total, desc="rollouts") as bar:
        for ci, cond in enumerate(cfg.conditions):
            metrics[cond], paths[cond] = {}, {}
            for mode in ("raw", "safe"):
                per_seed, inter, steps, viol, counted, tts, mode_paths = [], 0, 0, 0, 0, [], []
                for s in range(cfg.seeds):
                    # Same starts, pushes and clutter for raw and safe: a paired comparison.
                    rng = np.random.default_rng([cfg.seed, ci, s])
                    boxes = _novel_boxes(rng, world_from_goal[:3, 3], cfg.novel_objects) if cond in ("ood2", "ood3") else None
                    scene = replace(scene_cfg, distractor=cond == "cluttered" or scene_cfg.distractor)
                    world = TabletopWorld(scene, ds.eef_from_cam, ds.K, ds.image_size, grasp, dt, cfg.world,
                                          gripper_in_view=bool(syn.get("gripper_in_view", True)), extra_boxes=boxes)
                    wins = 0
                    for _ in range(cfg.rollouts):
                        start = start_pose(rng, ood_cfg if cond in ("ood1", "ood3") else syn_cfg, world_from_goal)
                        push = None
                        if cond in ("ood1", "ood3"):
                            d = rng.uniform(*cfg.push_distance)
                            a = rng.uniform(0, 2 * np.pi)
                            axis = rng.normal(size=3)
                            axis /= np.linalg.norm(axis)
                            push = (int(cfg.push_at * cfg.world.horizon), np.array([d * np.cos(a), d * np.sin(a), 0.0]),
                                    axis * np.deg2rad(rng.uniform(*cfg.push_rotation_deg)))
                        r = rollout(world, policy, ss, start, mode == "safe", cfg.alpha, push, cfg.recovery_steps)
                        wins += r["success"]
                        inter += r["intervened"]
                        steps += r["steps"]
                        viol += r["violations"]
                        counted += r["counted"]
                        if r["time_to_success"] is not None:
                            tts.append(r["time_to_success"] * dt)
                        mode_paths.append((r["path"], r["success"]))
                        bar.update(1)
                    per_seed.append(wins / cfg.rollouts)
                metrics[cond][mode] = {
                    "success_rate": float(np.mean(per_seed)),
                    "success_std": float(np.std(per_seed)),
                    "intervention_rate": inter / max(steps, 1),
                    "violation_rate": viol / max(counted, 1),
                    "time_to_success_s": float(np.mean(tts)) if tts else None,
                    "rollouts": cfg.seeds * cfg.rollouts,
                }
                paths[cond][mode] = mode_paths
    with atomic_output(cfg.out_dir) as tmp:
        tmp.mkdir()
        write_json(tmp / "metrics.json", {**metrics, "wall_time_s": round(time.perf_counter() - t0, 2)})
        (tmp / "table.md").write_text(markdown_table(metrics))
        _plot_rollouts(tmp, ss, paths, grasp)
    log.info("\n%s", markdown_table(metrics))
    return cfg.out_dir


def markdown_table(metrics: dict[str, dict]) -> str:
    """Success rates raw vs safe per condition, laid out like the paper's Table 2."""
    lines = ["| condition | raw success | safe success | safe interventions | safe violations |",
             "| --- | --- | --- | --- | --- |"]
    for cond, m in metrics.items():
        raw, safe = m["raw"], m["safe"]
        lines.append(f"| {CONDITION_NAMES.get(cond, cond)} | {raw['success_rate']:.2f} ± {raw['success_std']:.2f} | "
                     f"{safe['success_rate']:.2f} ± {safe['success_std']:.2f} | {safe['intervention_rate']:.2f} | "
                     f"{safe['violation_rate']:.2f} |")
    return "\n".join(lines) + "\n"


def _plot_rollouts(directory: Path, ss: Any, paths: dict, grasp: np.ndarray) -> None:
    """Rollouts (x-z) over the h slice through the grasp orientation: inside green, outside red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lo, hi = np.array(ss.axes.lower), np.array(ss.axes.upper)
    xs, zs = np.linspace(lo[0], hi[0], 80), np.linspace(lo[2], hi[2], 60)
    X, Z = np.meshgrid(xs, zs)
    pts = np.stack([X.ravel(), np.full(X.size, grasp[1, 3]), Z.ravel()], axis=1)
    q = np.tile(matrix_to_quat(grasp[:3, :3]), (len(pts), 1))
    H = ss.h_batch(pts, q).reshape(X.shape)
    for cond, modes in paths.items():
        fig, axs = plt.subplots(1, 2, figsize=(8, 3.4), squeeze=False)
        for ax, mode in zip(axs[0], ("raw", "safe"), strict=True):
            ax.contourf(X, Z, H, levels=[-1e9, 0, 1e9], colors=["#f4d0d0", "#cdeccd"])
            ax.contour(X, Z, H, levels=[0], colors="k", linewidths=0.8)
            for path, ok in modes[mode]:
                ax.plot(path[:, 0], path[:, 2], color="green" if ok else "red", lw=1)
            ax.set_title(f"{CONDITION_NAMES.get(cond, cond)}: {mode}")
            ax.set_xlabel("x (m)")
            ax.set_ylabel("z (m)")
        fig.tight_layout()
        fig.savefig(directory / f"rollouts_{cond}.png", dpi=100)
        plt.close(fig)


if __name__ == "__main__":
    main(run, EvaluateConfig, "evaluate", __doc__.splitlines()[0])
