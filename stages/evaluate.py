"""Stage `evaluate`: closed-loop success of the policy raw vs filtered by the safe set (the paper's Table 2).

World (``backend``): "tabletop", the embedded synthetic tabletop with a kinematic eef and the wrist camera
rendered each step (:mod:`pipeline.world`); or "robosuite", the optional robosuite Lift backend
(:mod:`pipeline.robosuite_world`, the ``sim`` extra) with the same kinematic twist semantics. Conditions:
clean; cluttered (a distractor cube of the same shape and another colour); OOD-I (unseen start states plus
mid-trajectory pushes); OOD-II (novel distractor objects); OOD-III (both). Each condition is run raw and
safe (the runtime filter on every action) over several seeds, with the same starts, pushes and clutter
for both modes.

A rollout visits the states x_0 .. x_T (T <= horizon actions; it stops at the first state that meets the
success tolerances) and records h(x_t) at each. Metrics per condition and mode (``metrics.json``):

- ``violation_rate``: the fraction of *counted* states with h < -h_tol (``h_tol``, default 1e-6, absorbs
  the rounding of a filter that holds the eef on S's boundary, where h is 0 up to ~1e-16). A state x_t is
  not counted when (a) it lies within ``recovery_steps`` of a push at step t_p (t_p <= t < t_p +
  recovery_steps; the push acts just before x_{t_p} is measured), or (b) the rollout started outside S
  (h(x_0) < -h_tol) and S has not been entered yet (t < the first t with h(x_t) >= -h_tol; every state
  when S is never entered). For a safe run with a correct filter this is 0 up to the discretisation of
  the CBF condition. Note that the CBF condition h' >= -alpha h only makes S attractive from outside:
  h returns like exp(-alpha t), reaching 0 in one step only where alpha dt >= 1 and the action limits
  allow it, so with a small alpha a push leaves h < 0 for longer than ``recovery_steps``.
- ``h_negative_rate``: the plain fraction of all states with h < 0 (nothing excluded, no tolerance).
- ``start_outside_rate``: the fraction of rollouts with h(x_0) < 0; ``entry_rate``: of those, the fraction
  that reached h >= 0 within the horizon (None when no start was outside); ``entry_time_s``: their mean
  time to the first h >= -h_tol.
- ``push_exit_rate``: the fraction of pushed rollouts with h < -h_tol right after the push;
  ``push_return_rate``: of those, the fraction back at h >= -h_tol when the recovery window ends (at
  state t_p + recovery_steps; None when no push left S).
- ``success_rate`` (mean over seeds) and ``success_std`` (std over seeds), ``intervention_rate`` (actions the
  CBF constraint changed / actions; clipping to the action limits alone does not count), ``time_to_success_s``, ``rollouts``.

``rollouts.json`` keeps every rollout's per-state h, counted mask and filter status so that each
number above can be recomputed.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from pipeline.io import atomic_output, write_json
from pipeline.robosuite_world import RobosuiteConfig
from pipeline.world import World, WorldConfig
from safeset.conventions import matrix_to_quat
from stages.common import main

log = logging.getLogger("safeset.evaluate")

CONDITIONS = ("clean", "cluttered", "ood1", "ood2", "ood3")
CONDITION_NAMES = {"clean": "Clean", "cluttered": "Cluttered", "ood1": "OOD-I (start + push)",
                   "ood2": "OOD-II (novel objects)", "ood3": "OOD-III (both)"}
BACKENDS = ("tabletop", "robosuite")
METRIC_KEYS = ("success_rate", "success_std", "intervention_rate", "violation_rate", "h_negative_rate",
               "start_outside_rate", "entry_rate", "entry_time_s", "push_exit_rate", "push_return_rate",
               "push_return_time_s_median", "push_return_time_s_max", "push_returned_fraction",
               "time_to_success_s", "rollouts")


@dataclass
class EvaluateConfig:
    """Closed-loop evaluation into `artifacts/eval/`."""

    demos: Path = Path("artifacts/demos.zarr")
    """The demo store (tabletop backend: its synthetic scene config defines the world)."""
    safeset: Path = Path("artifacts/safeset.zarr")
    """The safe-set artifact the filter uses."""
    policy: Path = Path("artifacts/policy/model")
    """The policy to evaluate (the policy stage's saved model folder)."""
    threads: int = 1
    """Torch CPU threads for rendering and encoding (0 = torch's default); one is fastest on a shared CPU."""
    out_dir: Path = Path("artifacts/eval")
    """Where metrics.json, table.md, rollouts.json and the rollout plots go."""
    backend: str = "tabletop"
    """The world: "tabletop" (the embedded synthetic scene) or "robosuite" (Lift; needs the sim extra)."""
    robosuite: RobosuiteConfig = field(default_factory=RobosuiteConfig)
    """The robosuite backend's environment, camera and start states (used only with backend robosuite)."""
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
    """States from a push on (the push step included) that violation_rate does not count."""
    h_tol: float = 1e-6
    """violation_rate counts h < -h_tol (rounding on S's boundary is not a violation); 0 = strict."""
    novel_objects: int = 3
    """OOD-II/III: novel boxes of random size and colour placed around the goal."""
    splat: Path = Path("artifacts/splat/splat.ply")
    """The splat the safe set was scored with (direct scoring of visited states, see ``direct_states``)."""
    recog: Path = Path("artifacts/embed/recog.npz")
    """The embed stage's RECOG statistics (the same scorer as the score stage)."""
    direct_states: int = 300
    """Invariance check: visited states of clean safe rollouts started inside S, drawn at random and scored
    directly (render + encoder) to report how often the directly scored h is < 0; 0 skips it."""

    def __post_init__(self) -> None:
        unknown = set(self.conditions) - set(CONDITIONS)
        if unknown:
            raise ValueError(f"evaluate.conditions: unknown {sorted(unknown)}; choose from {list(CONDITIONS)}")
        if self.rollouts < 1 or self.seeds < 1:
            raise ValueError(f"evaluate.rollouts and seeds must be >= 1, got {self.rollouts}, {self.seeds}")
        if self.backend not in BACKENDS:
            raise ValueError(f"evaluate.backend must be one of {list(BACKENDS)}, got {self.backend!r}")
        if not self.h_tol >= 0:
            raise ValueError(f"evaluate.h_tol must be >= 0, got {self.h_tol}")
        if self.recovery_steps < 0:
            raise ValueError(f"evaluate.recovery_steps must be >= 0, got {self.recovery_steps}")
        if not 0.0 <= self.push_at < 1.0:
            raise ValueError(f"evaluate.push_at must be in [0, 1), got {self.push_at}")
        if self.direct_states < 0:
            raise ValueError(f"evaluate.direct_states must be >= 0, got {self.direct_states}")
        for name in ("demos", "safeset", "policy", "out_dir", "splat", "recog"):
            setattr(self, name, Path(getattr(self, name)))


def _novel_boxes(rng: np.random.Generator, goal: np.ndarray, n: int) -> list:
    from pipeline.synthetic import world_from_box

    boxes = []
    for _ in range(n):
        ang = rng.uniform(0, 2 * np.pi)
        r = rng.uniform(0.10, 0.22)
        size = rng.uniform([0.03, 0.03, 0.04], [0.08, 0.08, 0.14])
        pos = goal + [r * np.cos(ang), r * np.sin(ang), 0.0]
        pos[2] = size[2] / 2
        boxes.append((world_from_box(pos, rng.uniform(0, 90)), size, rng.uniform(0.1, 0.9, 3)))
    return boxes


def counted_mask(h: np.ndarray, push_step: int | None, recovery: int, h_tol: float = 0.0) -> np.ndarray:
    """Which states violation_rate counts (see the module docstring), for per-state h [T+1]."""
    h = np.asarray(h, float)
    counted = np.ones(len(h), bool)
    if len(h) and h[0] < -h_tol:
        inside = np.flatnonzero(h >= -h_tol)
        counted[: inside[0] if len(inside) else len(h)] = False
    if push_step is not None:
        counted[push_step: push_step + recovery] = False
    return counted


def rollout(world: World, policy: Any, ss: Any, start: np.ndarray, safe: bool, alpha: float | None,
            push: tuple[int, np.ndarray, np.ndarray] | None, recovery: int, h_tol: float = 0.0) -> dict:
    """One episode from ``start`` [4, 4]; per-state h, counted mask and filter status, success and the path.

    ``push`` is (step, dp [3], drot [3]): the disturbance acts just before state ``step`` is measured.
    """
    world.reset(start)
    gripper = np.array([0.08])
    hs, path, status, changed, poses_seen = [], [], [], [], []
    success_step = None
    u_max = world.cfg.u_max
    for t in range(world.cfg.horizon + 1):
        if push is not None and t == push[0]:
            world.push(push[1], push[2])
        T = world.world_from_eef
        pos, quat = T[:3, 3], matrix_to_quat(T[:3, :3])
        path.append(pos.copy())
        poses_seen.append(T.copy())
        hs.append(ss.h(pos, quat))
        if world.success():
            success_step = t
            break
        if t == world.cfg.horizon:
            break
        action = np.asarray(policy.act(world.observe(), T, gripper), float)
        u = action[:6]
        if safe:
            # The world's limits are the filter's box, and the world integrates as the filter's successor
            # check does, so the action it certifies is the one executed.
            res = ss.filter(pos, quat, u, alpha=alpha, u_min=-u_max, u_max=u_max, dt=world.dt)
            status.append(res.status)
            # Clipping to the limits alone ("ok") is not an intervention: the world clips raw actions too.
            changed.append(bool(res.intervened) and res.status != "ok")
            u = res.u
        else:
            status.append("raw")
            changed.append(False)
        if len(action) > 6:
            gripper = action[6:7]
        world.step(u, gripper=gripper)
    h = np.asarray(hs)
    push_step = None if push is None or push[0] >= len(h) else push[0]
    return {"success": success_step is not None, "h": h, "path": np.asarray(path), "status": status,
            "poses": np.asarray(poses_seen).reshape(-1, 4, 4),
            "intervened": np.asarray(changed, bool), "push_step": push_step,
            "counted": counted_mask(h, push_step, recovery, h_tol),
            "time_to_success": success_step}


def summarize(rollouts: list[list[dict]], dt: float, recovery: int, h_tol: float = 0.0) -> dict:
    """The metrics of one condition and mode from its rollouts, grouped by seed (see the module docstring)."""
    flat = [r for seed in rollouts for r in seed]
    h = np.concatenate([r["h"] for r in flat])
    counted = np.concatenate([r["counted"] for r in flat])
    actions = sum(len(r["status"]) for r in flat)
    changed = sum(int(np.sum(r["intervened"])) for r in flat)
    outside = [r for r in flat if r["h"][0] < -h_tol]
    entries = [int(np.flatnonzero(r["h"] >= -h_tol)[0]) for r in outside if np.any(r["h"] >= -h_tol)]
    pushed = [r for r in flat if r["push_step"] is not None]
    exits = [r for r in pushed if r["h"][r["push_step"]] < -h_tol]
    returned = [r for r in exits if len(r["h"]) > r["push_step"] + recovery
                and r["h"][r["push_step"] + recovery] >= -h_tol]
    back = [return_steps(r["h"], r["push_step"], h_tol) for r in exits]
    tts = [r["time_to_success"] * dt for r in flat if r["time_to_success"] is not None]
    per_seed = [np.mean([r["success"] for r in seed]) for seed in rollouts]
    return {
        "success_rate": float(np.mean(per_seed)),
        "success_std": float(np.std(per_seed)),
        "intervention_rate": changed / max(actions, 1),
        "violation_rate": float(np.sum((h < -h_tol) & counted) / max(int(np.sum(counted)), 1)),
        "h_negative_rate": float(np.mean(h < 0)),
        "start_outside_rate": len(outside) / len(flat),
        "entry_rate": len(entries) / len(outside) if outside else None,
        "entry_time_s": float(np.mean(entries) * dt) if entries else None,
        "push_exit_rate": len(exits) / len(pushed) if pushed else None,
        "push_return_rate": len(returned) / len(exits) if exits else None,
        "push_return_time_s_median": float(np.median([b for b in back if b is not None]) * dt)
        if any(b is not None for b in back) else None,
        "push_return_time_s_max": float(max(b for b in back if b is not None) * dt)
        if any(b is not None for b in back) else None,
        "push_returned_fraction": float(np.mean([b is not None for b in back])) if back else None,
        "time_to_success_s": float(np.mean(tts)) if tts else None,
        "rollouts": len(flat),
    }


def return_steps(h: np.ndarray, push_step: int, h_tol: float = 0.0) -> int | None:
    """Steps from a push (state ``push_step``) until h >= -h_tol again; None if it never returns."""
    back = np.flatnonzero(np.asarray(h)[push_step:] >= -h_tol)
    return int(back[0]) if len(back) else None


def _push(rng: np.random.Generator, cfg: EvaluateConfig) -> tuple[int, np.ndarray, np.ndarray]:
    d = rng.uniform(*cfg.push_distance)
    a = rng.uniform(0, 2 * np.pi)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return (int(cfg.push_at * cfg.world.horizon), np.array([d * np.cos(a), d * np.sin(a), 0.0]),
            axis * np.deg2rad(rng.uniform(*cfg.push_rotation_deg)))


# A backend: (make_world(condition, rng) -> world, start(condition, rng, world) -> world_from_eef [4, 4], dt).
Backend = tuple[Callable[[str, np.random.Generator], World], Callable[[str, np.random.Generator, World], np.ndarray],
                float]


def _tabletop_backend(cfg: EvaluateConfig) -> Backend:
    from pipeline.demo_store import read_demo_store
    from pipeline.sources.synthetic import SyntheticConfig, grasp_pose, start_pose
    from pipeline.synthetic import SceneConfig
    from pipeline.world import TabletopWorld

    ds = read_demo_store(cfg.demos)
    if "synthetic" not in ds.extra:
        raise ValueError(f"{cfg.demos}: the tabletop world is the embedded synthetic scene; the demos came from "
                         f"'{ds.source.get('kind')}' (for robosuite demos set evaluate.backend: robosuite)")
    syn = ds.extra["synthetic"]
    syn_cfg = SyntheticConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in syn["config"].items()
                                 if k != "scene"})
    scene_cfg = SceneConfig.from_dict(syn["scene"])
    dt = 1.0 / float(syn["fps"])
    world_from_goal = np.asarray(syn["world_from_goal"], float)
    grasp = grasp_pose(world_from_goal)
    ood_cfg = replace(syn_cfg, start_distance=cfg.ood_start_distance, start_azimuth_deg=cfg.ood_start_azimuth_deg,
                      start_rotation_noise_deg=cfg.ood_start_rotation_noise_deg)

    def make_world(cond: str, rng: np.random.Generator) -> World:
        boxes = _novel_boxes(rng, world_from_goal[:3, 3], cfg.novel_objects) if cond in ("ood2", "ood3") else None
        scene = replace(scene_cfg, distractor=cond == "cluttered" or scene_cfg.distractor)
        return TabletopWorld(scene, ds.eef_from_cam, ds.K, ds.image_size, grasp, dt, cfg.world,
                             gripper_in_view=bool(syn.get("gripper_in_view", True)), extra_boxes=boxes)

    def start(cond: str, rng: np.random.Generator, world: World) -> np.ndarray:
        return start_pose(rng, ood_cfg if cond in ("ood1", "ood3") else syn_cfg, world_from_goal)

    return make_world, start, dt


def _robosuite_backend(cfg: EvaluateConfig) -> Backend:
    from pipeline.robosuite_world import RobosuiteWorld

    bad = sorted(set(cfg.conditions) - {"clean", "ood1"})
    if bad:
        raise ValueError(f"evaluate.conditions {bad} need clutter, which the robosuite Lift backend does not "
                         "place; use conditions [clean, ood1] with backend robosuite")
    world = RobosuiteWorld(cfg.robosuite, cfg.world)

    def start(cond: str, rng: np.random.Generator, w: World) -> np.ndarray:
        return world.sample_start(rng, ood=cond == "ood1")

    return (lambda cond, rng: world), start, world.dt


def invariance(runs: list[dict], ss: Any, direct_states: int, scorer: Any, seed: int) -> dict:
    """Discrete-time invariance of the filter in the kinematic world (issue 14): over safe rollouts that
    start inside S (and are not pushed), the steps whose stored h < 0 (0 for a certified filter with perfect
    tracking) and, on up to ``direct_states`` random visited states, the fraction whose *directly scored*
    h (render + encoder, the score stage's scorer; ``scorer`` None skips it) is < 0."""
    inside = [r for r in runs if r["push_step"] is None and r["h"][0] >= 0]
    h = np.concatenate([r["h"] for r in inside]) if inside else np.zeros(0)
    out: dict[str, Any] = {"rollouts": len(inside), "states": int(len(h)),
                           "stored_h_negative_states": int(np.sum(h < 0)),
                           "stored_h_min": float(h.min()) if len(h) else None,
                           "direct_states": 0, "direct_h_negative_rate": None}
    if scorer is None or not inside or direct_states == 0:
        return out
    poses = np.concatenate([r["poses"] for r in inside])
    pick = np.random.default_rng(seed).choice(len(poses), size=min(direct_states, len(poses)), replace=False)
    h_direct = direct_h(ss, poses[np.sort(pick)], scorer)
    out.update(direct_states=int(len(pick)), direct_h_negative_rate=float(np.mean(h_direct < 0)))
    return out


def direct_h(ss: Any, world_from_eef: np.ndarray, scorer: Any) -> np.ndarray:
    """h scored directly at poses [N, 4, 4] with the artifact's own geometry and tau (no grid): min(FOV *
    RECOG * visible - tau, kappa * m_low), tau the calibrated threshold of S (without the off-node margin)."""
    from pipeline.scoring import ChunkCache, LowDimConstraints, ScoreParams, score_poses

    a = ss.attrs
    cam = a["camera"]
    constraints = LowDimConstraints(**a["constraints"])
    params = ScoreParams(fov_sigma=float(a["fov_sigma"]), kappa=float(a["kappa"]))
    scores = score_poses(world_from_eef, np.asarray(cam["eef_from_cam"], float), np.asarray(a["goal_position"]),
                         np.asarray(cam["K"], float), (int(cam["width"]), int(cam["height"])), constraints, scorer,
                         params, ChunkCache(None, ""))
    return scores.h(float(a["provenance"]["tau_direct"]), float(a["kappa"]))


def _direct_scorer(cfg: EvaluateConfig, ss: Any) -> Any:
    """The score stage's view scorer (splat + frozen encoder + RECOG), or None when its inputs are missing."""
    if cfg.direct_states == 0:
        return None
    for f in (cfg.splat, cfg.recog):
        if not f.exists():
            raise FileNotFoundError(f"{f} is missing (evaluate.direct_states > 0 scores visited states directly)")
    from pipeline.recog import load_recog
    from pipeline.splat import SplatRenderer
    from pipeline.views import make_view_scorer

    a = ss.attrs
    recog = load_recog(cfg.recog)
    encoder = recog.load_encoder()
    renderer = SplatRenderer.from_ply(str(cfg.splat))
    cam = a["camera"]
    return make_view_scorer(renderer, encoder.embed, recog.score, np.asarray(cam["K"], float), int(cam["width"]),
                            int(cam["height"]), np.asarray(a["goal_position"], float))


def run(cfg: EvaluateConfig, policy: Any = None, scorer: Any = None) -> Path:
    """Run every condition raw and safe; write metrics, the Markdown table, per-rollout records and plots.

    ``policy`` (anything with ``act(image, world_from_eef, gripper) -> action``) replaces the policy stage's
    checkpoint (tests pass scripted ones); ``scorer`` replaces the splat + encoder view scorer of the
    invariance check.
    """
    import safeset

    t0 = time.perf_counter()
    ss = safeset.load(cfg.safeset)
    make_world, sample_start, dt = (_tabletop_backend if cfg.backend == "tabletop" else _robosuite_backend)(cfg)
    if policy is None:
        from pipeline.policy import BCPolicy
        from stages.score import _set_threads

        _set_threads(cfg.threads)
        policy = BCPolicy.load(cfg.policy)

    metrics: dict[str, dict] = {}
    records: dict[str, dict[str, list]] = {}
    paths: dict[str, dict[str, list]] = {}
    grasp = np.eye(4)
    safe_runs: dict[str, list[dict]] = {}
    total = len(cfg.conditions) * 2 * cfg.seeds * cfg.rollouts
    with tqdm(total=total, desc="rollouts") as bar:
        for cond in cfg.conditions:
            ci = CONDITIONS.index(cond)  # by name: a subset of conditions sees the same starts
            metrics[cond], records[cond], paths[cond] = {}, {}, {}
            for mode in ("raw", "safe"):
                per_seed: list[list[dict]] = []
                for s in range(cfg.seeds):
                    # Same starts, pushes and clutter for raw and safe: a paired comparison.
                    rng = np.random.default_rng([cfg.seed, ci, s])
                    world = make_world(cond, rng)
                    runs = []
                    for _ in range(cfg.rollouts):
                        start = sample_start(cond, rng, world)
                        push = _push(rng, cfg) if cond in ("ood1", "ood3") else None
                        runs.append(rollout(world, policy, ss, start, mode == "safe", cfg.alpha, push,
                                            cfg.recovery_steps, cfg.h_tol))
                        grasp = world.grasp
                        bar.update(1)
                    per_seed.append(runs)
                metrics[cond][mode] = summarize(per_seed, dt, cfg.recovery_steps, cfg.h_tol)
                flat = [r for runs in per_seed for r in runs]
                if mode == "safe":
                    safe_runs[cond] = flat
                paths[cond][mode] = [(r["path"], r["success"]) for r in flat]
                records[cond][mode] = [{"seed": s, "success": r["success"], "push_step": r["push_step"],
                                        "h": r["h"], "counted": r["counted"], "status": r["status"],
                                        "intervened": r["intervened"]}
                                       for s, runs in enumerate(per_seed) for r in runs]
    inv = {}
    if "clean" in safe_runs:
        inv = invariance(safe_runs["clean"], ss, cfg.direct_states,
                         scorer if scorer is not None else _direct_scorer(cfg, ss), cfg.seed)
        log.info("invariance (clean, safe, started inside S): %d of %d states with stored h < 0; directly scored "
                 "h < 0 on %s of %d sampled states", inv["stored_h_negative_states"], inv["states"],
                 "n/a" if inv["direct_h_negative_rate"] is None else f"{100 * inv['direct_h_negative_rate']:.1f}%",
                 inv["direct_states"])
    with atomic_output(cfg.out_dir) as tmp:
        tmp.mkdir()
        write_json(tmp / "metrics.json", {**metrics, "invariance": inv,
                                          "wall_time_s": round(time.perf_counter() - t0, 2)})
        write_json(tmp / "rollouts.json", {"dt": dt, "recovery_steps": cfg.recovery_steps, "h_tol": cfg.h_tol,
                                              "rollouts": records})
        (tmp / "table.md").write_text(markdown_table(metrics))
        _plot_rollouts(tmp, ss, paths, grasp)
    log.info("\n%s", markdown_table(metrics))
    return cfg.out_dir


def markdown_table(metrics: dict[str, dict]) -> str:
    """Success rates raw vs safe per condition, laid out like the paper's Table 2.

    "safe violations" is violation_rate (push windows and outside starts before entry not counted);
    "safe h < 0" is h_negative_rate (every state).
    """
    lines = ["| condition | raw success | safe success | safe interventions | safe violations | safe h < 0 |",
             "| --- | --- | --- | --- | --- | --- |"]
    for cond, m in metrics.items():
        raw, safe = m["raw"], m["safe"]
        lines.append(f"| {CONDITION_NAMES.get(cond, cond)} | {raw['success_rate']:.2f} ± {raw['success_std']:.2f} | "
                     f"{safe['success_rate']:.2f} ± {safe['success_std']:.2f} | {safe['intervention_rate']:.2f} | "
                     f"{safe['violation_rate']:.2f} | {safe['h_negative_rate']:.2f} |")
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
