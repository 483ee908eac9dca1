"""Stage `evaluate`: closed-loop success of the policy raw, monitored, and filtered by the safe set (Table 2).

World (``backend``): "tabletop", the embedded synthetic tabletop with a kinematic eef and the wrist camera
rendered each step (:mod:`pipeline.world`; ray cast through the demo store's lens, a fisheye's rays for a fisheye
camera, so the policy sees the images it was trained on); or "robosuite", the optional robosuite Lift backend
(:mod:`pipeline.robosuite_world`, the ``sim`` extra; kinematic twists or robosuite's OSC and physics). Conditions:
clean; cluttered (a distractor cube of the same shape and another colour); OOD-I (starts outside the
demos' start distribution plus a mid-trajectory push); OOD-II (novel distractor objects); OOD-III (both). In
robosuite the distractors are robosuite objects on a ring around the cube (:mod:`pipeline.robosuite_objects`:
a green cube; a can and a lemon).

Modes (``modes``), on the same start seeds: ``raw`` (the policy alone); ``monitor`` (the image-monitor
baseline of :mod:`pipeline.monitor`: the robot stops, zero twist, while the Mahalanobis D^2 of the live
frame's policy embedding exceeds a split-conformal threshold set on the calib split); ``safe`` (the
runtime filter on every action); ``safe_monitor`` (the monitor's command, the policy's action or the stop,
then the filter: the filter stays the last layer, so a pushed robot is still brought back into S).

**Power and seeds.** Every cell (condition x mode) runs ``rollouts`` episodes (50 by default), episode i on
start seed ``first + i`` of the chosen ``seed_set``: ``report`` seeds start at 2 000 000, ``tune`` seeds at
1 000 000 (at most 1 000 000 rollouts, so the two ranges are disjoint). A seed fixes its episode's start
(``np.random.default_rng([seed, 0])``), clutter (``[seed, 1]``) and push (``[seed, 2]``), so the modes of a
condition are paired by seed, and so are conditions that share a start distribution (clean, cluttered and
OOD-II; OOD-I and OOD-III). What was tuned on what: any parameter chosen by looking at closed-loop results
must be chosen on ``seed_set: tune`` and reported on ``report``. The parameters chosen on closed-loop
tables before this split (``grid.alpha`` = 1/dt and ``score.support_dilation``) were picked on the old
default's 8 rollouts per cell from ``default_rng([100, condition, seed])``, a third stream disjoint from
both sets; the report seeds have never been used to choose anything. Per cell the stage reports n, the
successes and the rate with a Wilson 95 % interval; paired comparisons (safe, monitor and safe_monitor
against raw, and safe against monitor) give the two-sided exact McNemar p-value (a binomial test of the
discordant pairs, ``scipy.stats.binomtest``).

**OOD starts** (OOD-I, OOD-III) lie outside the demos' start distribution by construction: the demos
start at a distance, azimuth and elevation (about the goal) drawn uniformly from the demo store's
``synthetic.config.start_*`` ranges; OOD starts draw each from ``ood_start_distance``,
``ood_start_azimuth_deg`` (a magnitude range, the side drawn at random) and ``ood_start_elevation_deg``,
and every one of those that is set must be disjoint from the demos' range (checked before any rollout,
with an error naming both ranges); one left null uses the demos' range, and at least one must be set.
Pushes are given by their pose-space magnitude: a horizontal translation of ``push_distance`` metres and a
rotation of ``push_rotation_deg`` about a random axis, at ``push_at`` of the horizon.

**Batched rollouts** (``batched``, the default on the tabletop backend): all episodes of a condition, every
mode, step together. Each step renders the frames of every live episode in one batched call
(:func:`pipeline.world.render_batch`) and runs one batched policy forward (``act_batch``; the monitor's
embedding comes from the same forward when it uses the policy's own feature), then filters each episode.
A state whose scene, pose and gripper equal another's (the modes of one seed until they part, a stopped
robot) is rendered and evaluated once; frames go through in chunks of ``batch_size``, and with
``render_ahead`` the next chunk renders in a second thread while the policy runs. It gives the results of
the one-at-a-time loop (:func:`rollout`, ``batched: false``, and the robosuite backend's only loop) for the
same seeds: bit for bit with a deterministic per-frame policy (``tests/test_evaluate.py``), and up to the
float rounding of a batched network forward otherwise (``benchmarks/bench_evaluate.py`` measures both).

**Executors** (``executor``): ``local`` runs the rollouts in this process; ``ray`` fans them out to
``ray.workers`` Ray worker actors (a local cluster, or the one at ``ray.address``), each of which builds the
policy, safe set, monitor and world once and then runs units in turn: a whole condition in the batched loop
(every mode and seed of it steps together, exactly as the local loop runs it, so the batched forwards and
their float rounding are the same), one (condition, mode, seed) episode in the one-at-a-time loop. The results
come back in the local order and everything after them (summaries, paired tests, invariance check, table,
plots, rollouts.json) is computed here, so both executors write the same files (``tests/test_evaluate_ray.py``);
a unit whose worker dies is rerun on a new worker (``ray.max_retries``), finished units are kept. Batched, at
most ``len(conditions)`` workers have work. On a remote cluster the workers read the artifacts at the driver's
absolute paths (a shared file system).

A rollout visits the states x_0 .. x_T (T <= horizon actions; it stops at the first state that meets the
success tolerances) and records h(x_t) at each. Metrics per condition and mode (``metrics.json``):

- ``n``, ``successes``, ``success_rate``, ``success_ci95_low`` / ``success_ci95_high`` (Wilson 95 %).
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
- ``intervention_rate`` (actions the CBF constraint changed / actions; clipping to the action limits alone
  does not count), ``time_to_success_s``.
- Safe modes with a certifying filter (:data:`CERTIFIED_KEYS`): ``certified_drop_median`` / ``_p95`` /
  ``_p99`` (how far h falls from the successor h the filter certified to the h of the state reached, over
  ``certified_steps`` steps, a push's step left out: 0 for a world that integrates the command, the
  controller's tracking error under robosuite's OSC) and ``certified_inside_then_outside_rate`` (of the
  steps certified h >= 0, the fraction that landed at h < -h_tol). ``filter_margin`` filters on
  {h >= margin} to absorb that drop; these numbers and every h above stay on the shipped h.
- Robosuite's OSC: ``tracking_error_*`` (the realized pose's distance from the commanded successor).
- Monitor (None without one): ``alarm_frame_rate`` (observed frames over the threshold, in every mode:
  for raw it is the rate the monitor would alarm at), ``alarm_rollout_rate`` (rollouts with an alarm),
  ``stop_rate`` (actions replaced by the stop; 0 outside the monitor modes).

``metrics.json`` also holds per condition ``paired`` (the McNemar comparisons), ``monitor`` (its
threshold and calibration), ``seeds`` and the ``invariance`` block (issue 14: the clean safe rollouts).
``rollouts.json`` keeps every rollout's seed, per-state h and eef position (``path``, played back by
``python -m pipeline.inspect``), counted mask, filter status and certified h (null where none), monitor D^2
and stops, so that each number above
can be recomputed.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
from tqdm import tqdm

from pipeline.io import atomic_output, write_json
from pipeline.monitor import Monitor, MonitorConfig
from pipeline.parallel import BACKENDS as EXECUTORS
from pipeline.parallel import ActorPool, ExecBackend, RayOptions, ray_session
from pipeline.robosuite_world import RobosuiteConfig
from pipeline.world import World, WorldConfig, kinematic_step, push_pose
from safeset.conventions import matrix_to_quat
from safeset.errors import ConfigError, MissingInputError
from stages.common import main

log = logging.getLogger("safeset.evaluate")

CONDITIONS = ("clean", "cluttered", "ood1", "ood2", "ood3")
OOD_START = ("ood1", "ood3")  # conditions that start off the demos' starts and push mid-trajectory
NOVEL_OBJECTS = ("ood2", "ood3")  # conditions with objects no demo showed
CONDITION_NAMES = {"clean": "Clean", "cluttered": "Cluttered", "ood1": "OOD-I (start + push)",
                   "ood2": "OOD-II (novel objects)", "ood3": "OOD-III (both)"}
MODES = ("raw", "monitor", "safe", "safe_monitor")
MODE_NAMES = {"raw": "raw", "monitor": "monitor", "safe": "safe", "safe_monitor": "safe + monitor"}
SAFE_MODES = ("safe", "safe_monitor")
MONITOR_MODES = ("monitor", "safe_monitor")
CERTIFIED = ("ok", "intervened", "backoff")  # the filter statuses whose successor h is certified
# Paired comparisons (baseline, treatment) reported when both modes ran.
PAIRS = (("raw", "safe"), ("raw", "monitor"), ("raw", "safe_monitor"), ("monitor", "safe"))
WorldBackend = Literal["tabletop", "robosuite"]
SeedSet = Literal["tune", "report"]
BACKENDS: tuple[str, ...] = get_args(WorldBackend)
SEED_SETS: dict[str, int] = dict(zip(get_args(SeedSet), (1_000_000, 2_000_000), strict=True))  # first start seed of each
MAX_ROLLOUTS = 1_000_000  # keeps the seed sets disjoint
GRIPPER_OPEN = 0.08  # the gripper state every rollout starts with (m), as the synthetic demos do
WILSON_Z = 1.959963984540054  # the standard normal's 97.5 % quantile
METRIC_KEYS = ("n", "successes", "success_rate", "success_ci95_low", "success_ci95_high", "intervention_rate",
               "violation_rate", "h_negative_rate", "start_outside_rate", "entry_rate", "entry_time_s",
               "push_exit_rate", "push_return_rate", "push_return_time_s_median", "push_return_time_s_max",
               "push_returned_fraction", "time_to_success_s", "alarm_frame_rate", "alarm_rollout_rate",
               "stop_rate", "rollouts")
CERTIFIED_KEYS = ("certified_drop_median", "certified_drop_p95", "certified_drop_p99", "certified_steps",
                  "certified_inside_then_outside_rate")  # where the filter certified steps (certified_drops)


@dataclass
class EvaluateConfig:
    """Closed-loop evaluation into `artifacts/eval/`."""

    demos: Path = Path("artifacts/demos.zarr")
    """The demo store (tabletop backend: its synthetic scene config defines the world; its calib split sets
    the monitor's threshold)."""
    safeset: Path = Path("artifacts/safeset.zarr")
    """The safe-set artifact the filter uses."""
    policy: Path = Path("artifacts/policy/model")
    """The policy to evaluate (the policy stage's saved model folder)."""
    threads: int = 1
    """Torch CPU threads for rendering and encoding (0 = torch's default); one is fastest on a shared CPU."""
    out_dir: Path = Path("artifacts/eval")
    """Where metrics.json, table.md, rollouts.json and the rollout plots go."""
    backend: WorldBackend = "tabletop"
    """The world: "tabletop" (the embedded synthetic scene) or "robosuite" (Lift; needs the sim extra)."""
    robosuite: RobosuiteConfig = field(default_factory=RobosuiteConfig)
    """The robosuite backend's environment, camera and start states (used only with backend robosuite)."""
    conditions: tuple[str, ...] = CONDITIONS
    """Conditions to run, from clean, cluttered, ood1, ood2, ood3."""
    modes: tuple[str, ...] = MODES
    """Modes to run on the same seeds, from raw, monitor, safe, safe_monitor."""
    rollouts: int = 50
    """Rollouts per condition and mode (the cell size n), one start seed each."""
    seed_set: SeedSet = "report"
    """Start seeds: "report" (the reported numbers) or "tune" (a disjoint range for choosing parameters)."""
    batched: bool = True
    """Step all episodes of a condition together (tabletop); false: the one-at-a-time reference loop."""
    batch_size: int = 32
    """Frames per batched render and policy forward."""
    render_ahead: bool = True
    """Batched: render the next frames in a second thread (a second core) while the policy runs on these."""
    executor: ExecBackend = "local"
    """Where the rollouts run: "local" (this process) or "ray" (worker actors, see ``ray``); the same metrics."""
    ray: RayOptions = field(default_factory=RayOptions)
    """Executor ray: the cluster (empty address: a local one) and its workers; each builds the policy, safe set,
    monitor and world once and runs whole conditions (batched) or single episodes (one at a time). The policy
    runs on the CPU: gpus_per_worker -1 (auto) asks for no GPU here."""
    world: WorldConfig = field(default_factory=WorldConfig)
    """Kinematics, limits and success tolerances."""
    alpha: float | None = None
    """CBF rate alpha (1/s); None uses the artifact's suggested value."""
    ood_start_distance: tuple[float, float] | None = (0.40, 0.48)
    """OOD-I/III start distance range from the goal (m), disjoint from the demos'; null: the demos' range."""
    ood_start_azimuth_deg: tuple[float, float] | None = (45.0, 75.0)
    """OOD-I/III start azimuth magnitude range (deg; the side is random), disjoint from the demos' range on
    both sides; null: the demos' range."""
    ood_start_elevation_deg: tuple[float, float] | None = None
    """OOD-I/III start elevation range (deg), disjoint from the demos'; null: the demos' range."""
    ood_start_rotation_noise_deg: float = 10.0
    """OOD-I/III start orientation noise (std, deg)."""
    push_at: float = 0.3
    """OOD-I/III: the push comes at this fraction of the horizon."""
    push_distance: tuple[float, float] = (0.04, 0.08)
    """Push translation magnitude range (m), in a random horizontal direction."""
    push_rotation_deg: tuple[float, float] = (10.0, 20.0)
    """Push rotation magnitude range (deg), about a random axis."""
    recovery_steps: int = 5
    """States from a push on (the push step included) that violation_rate does not count."""
    h_tol: float = 1e-6
    """violation_rate counts h < -h_tol (rounding on S's boundary is not a violation); 0 = strict."""
    filter_margin: float = 0.0
    """The safe modes filter on S shrunk to {h >= filter_margin} (``SafeSet.with_margin``), for a controller that
    does not reach the commanded pose (robosuite's OSC); every reported h and violation stays on the shipped h.
    Measure it first: ``certified_drop_*`` in the metrics is how far h falls from the certified successor to
    the pose the robot reached."""
    novel_objects: int = 3
    """OOD-II/III: novel boxes of random size and colour placed around the goal."""
    monitor: MonitorConfig = field(default_factory=MonitorConfig)
    """The monitor baseline's false-alarm rate and calibration frames (modes monitor, safe_monitor)."""
    splat: Path = Path("artifacts/splat/splat.ply")
    """The splat the safe set was scored with (direct scoring of visited states, see ``direct_states``)."""
    recog: Path = Path("artifacts/embed/recog.npz")
    """The embed stage's statistics: RECOG for direct scoring, and the monitor's mean and precision."""
    direct_states: int = 300
    """Invariance check: visited states of clean safe rollouts started inside S, drawn at random and scored
    directly (render + encoder) to report how often the directly scored h is < 0; 0 skips it."""

    def __post_init__(self) -> None:
        unknown = set(self.conditions) - set(CONDITIONS)
        if unknown:
            raise ConfigError(f"evaluate.conditions: unknown {sorted(unknown)}; choose from {list(CONDITIONS)}")
        bad_modes = set(self.modes) - set(MODES)
        if bad_modes or not self.modes:
            raise ConfigError(f"evaluate.modes: unknown {sorted(bad_modes)} or none given ({list(self.modes)}); "
                              f"choose from {list(MODES)}")
        if not 1 <= self.rollouts <= MAX_ROLLOUTS:
            raise ConfigError(f"evaluate.rollouts must be in [1, {MAX_ROLLOUTS}] (the seed sets are that wide), "
                              f"got {self.rollouts}")
        if self.seed_set not in SEED_SETS:
            raise ConfigError(f"evaluate.seed_set must be one of {list(SEED_SETS)}, got {self.seed_set!r}")
        if self.batch_size < 1:
            raise ConfigError(f"evaluate.batch_size must be >= 1, got {self.batch_size}")
        if self.backend not in BACKENDS:
            raise ConfigError(f"evaluate.backend must be one of {list(BACKENDS)}, got {self.backend!r}")
        if self.executor not in EXECUTORS:
            raise ConfigError(f"evaluate.executor must be one of {list(EXECUTORS)}, got {self.executor!r} (the world "
                              "is evaluate.backend)")
        if not self.h_tol >= 0:
            raise ConfigError(f"evaluate.h_tol must be >= 0, got {self.h_tol}")
        if not (math.isfinite(self.filter_margin) and self.filter_margin >= 0):
            raise ConfigError(f"evaluate.filter_margin must be finite and >= 0, got {self.filter_margin}")
        if self.recovery_steps < 0:
            raise ConfigError(f"evaluate.recovery_steps must be >= 0, got {self.recovery_steps}")
        if not 0.0 <= self.push_at < 1.0:
            raise ConfigError(f"evaluate.push_at must be in [0, 1), got {self.push_at}")
        if self.direct_states < 0:
            raise ConfigError(f"evaluate.direct_states must be >= 0, got {self.direct_states}")
        for name, lo_min, hi_max in (("ood_start_distance", 0.0, math.inf), ("ood_start_azimuth_deg", 0.0, 180.0),
                                     ("ood_start_elevation_deg", -90.0, 90.0), ("push_distance", 0.0, math.inf),
                                     ("push_rotation_deg", 0.0, 180.0)):
            r = getattr(self, name)
            if r is not None and not (len(r) == 2 and lo_min <= r[0] <= r[1] <= hi_max):
                raise ConfigError(f"evaluate.{name} must be (low, high) with {lo_min} <= low <= high <= {hi_max}, "
                                  f"got {r!r}")
        if all(getattr(self, n) is None for n in OOD_RANGES):
            raise ConfigError(f"evaluate: set at least one of {list(OOD_RANGES)} (else OOD starts are demo starts)")
        for name in ("demos", "safeset", "policy", "out_dir", "splat", "recog"):
            setattr(self, name, Path(getattr(self, name)))

    @property
    def seeds(self) -> list[int]:
        """The start seeds of the cells: episode i of every condition and mode uses seed ``seeds[i]``."""
        return [SEED_SETS[self.seed_set] + i for i in range(self.rollouts)]


# OOD start range -> the demos' SyntheticConfig field it must be disjoint from.
OOD_RANGES = {"ood_start_distance": "start_distance", "ood_start_azimuth_deg": "start_azimuth_deg",
              "ood_start_elevation_deg": "start_elevation_deg"}


def _disjoint(a: tuple[float, float], b: tuple[float, float]) -> bool:
    """Closed ranges that share at most an end point (a set of measure zero for a uniform draw)."""
    return a[1] <= b[0] or b[1] <= a[0]


def check_ood_starts(cfg: EvaluateConfig, demo_ranges: dict[str, tuple[float, float]]) -> None:
    """Raise ConfigError unless every set OOD start range is disjoint from the demos' ``start_*`` range.

    The azimuth is a magnitude range: both sides, (low, high) and (-high, -low), must miss the demos' range.
    """
    for name, demo_key in OOD_RANGES.items():
        r = getattr(cfg, name)
        if r is None:
            continue
        demo = tuple(float(v) for v in demo_ranges[demo_key])
        sides = [tuple(r), (-r[1], -r[0])] if name == "ood_start_azimuth_deg" else [tuple(r)]
        for side in sides:
            if not _disjoint(side, demo):  # type: ignore[arg-type]
                raise ConfigError(f"evaluate.{name} {list(r)} overlaps the demos' {demo_key} {list(demo)} "
                                  f"(demo store synthetic config){' on the side ' + str(list(side)) if len(sides) > 1 else ''}: "
                                  "OOD starts must lie outside the demos' start distribution")


# ----------------------------------------------------------------------------------------------- statistics


def wilson_interval(successes: int, n: int, z: float = WILSON_Z) -> tuple[float, float]:
    """Wilson score interval (default 95 %) of a binomial rate from ``successes`` of ``n``."""
    if n <= 0 or not 0 <= successes <= n:
        raise ValueError(f"wilson_interval needs 0 <= successes <= n and n > 0, got {successes} of {n}")
    p, z2 = successes / n, z * z
    center = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z / (1 + z2 / n) * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    return max(0.0, center - half), min(1.0, center + half)


def mcnemar_exact(base: np.ndarray, treatment: np.ndarray) -> dict[str, Any]:
    """Exact McNemar test of paired successes base [n] vs treatment [n] (bool, paired by seed).

    Returns the discordant counts (``gains``: treatment succeeded where base failed; ``losses``: the
    reverse), the difference of the rates, and the two-sided p-value of the binomial test of gains among the
    discordant pairs at 1/2 (1.0 with no discordant pair).
    """
    from scipy.stats import binomtest

    a, b = np.asarray(base, bool), np.asarray(treatment, bool)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired outcomes must be two [n] arrays, got {a.shape} and {b.shape}")
    gains, losses = int(np.sum(~a & b)), int(np.sum(a & ~b))
    p = float(binomtest(gains, gains + losses, 0.5).pvalue) if gains + losses else 1.0
    return {"n": int(a.size), "gains": gains, "losses": losses,
            "difference": float(b.mean() - a.mean()) if a.size else 0.0, "p_value": p}


# ------------------------------------------------------------------------------------------------- rollouts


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


Push = tuple[int, np.ndarray, np.ndarray]  # (step, dp [3], drot [3])


@dataclass
class Episode:
    """One start seed's world, start pose [4, 4] and push (None outside OOD-I/III)."""

    seed: int
    world: World
    start: np.ndarray
    push: Push | None


class Agent:
    """The policy, and the monitor when one watches: actions and monitor scores for a batch of frames.

    ``policy`` needs ``act(image, world_from_eef, gripper) -> action``; with ``act_batch`` (as
    :class:`pipeline.policy.BCPolicy`) a batch is one forward. ``shared``: the monitor's embedding is the
    policy's own image feature (the embed stage froze the policy's encoder at its ``feature`` tap), taken
    from the same forward instead of a second one.
    """

    def __init__(self, policy: Any, monitor: Monitor | None = None, shared: bool = False) -> None:
        if monitor is not None and not shared and monitor.embed is None:
            raise ValueError("Agent: the monitor needs an embed function unless it shares the policy's forward")
        self.policy, self.monitor, self.shared = policy, monitor, shared

    def reset(self) -> None:
        """A new episode: a policy with its own history and action queue (LeRobot's) clears them."""
        if hasattr(self.policy, "reset"):
            self.policy.reset()

    def __call__(self, images: np.ndarray, world_from_eef: np.ndarray, gripper: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray | None]:
        """(actions [B, A] float64, monitor D^2 [B] or None) for images [B, H, W, 3] uint8, poses [B, 4, 4]
        and gripper states [B, G]."""
        if self.monitor is not None and self.shared:
            actions, emb = _act_and_embed(self.policy, images, world_from_eef, gripper)
            return actions, self.monitor.score(emb)
        if hasattr(self.policy, "act_batch"):
            actions = np.asarray(self.policy.act_batch(images, world_from_eef, gripper), float)
        else:
            actions = np.stack([np.asarray(self.policy.act(im, T, g), float)
                                for im, T, g in zip(images, world_from_eef, gripper, strict=True)])
        if self.monitor is None:
            return actions, None
        return actions, self.monitor.score(self.monitor.embed(images))  # type: ignore[misc]


def _act_and_embed(policy: Any, images: np.ndarray, world_from_eef: np.ndarray, gripper: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """BCPolicy.act_batch's actions [B, A] and the image features [B, F] it computes on the way."""
    import torch

    from pipeline.policy import state_vector

    net = policy.net
    with torch.no_grad():
        feats = net.features(torch.from_numpy(np.ascontiguousarray(images)))
        state = torch.from_numpy(state_vector(world_from_eef, gripper, policy.model_cfg.state))
        pred = net.head_forward(feats, state)
        return (pred * net.action_std + net.action_mean).double().numpy(), feats.float().numpy()


def _control(action: np.ndarray, d2: float | None, monitor: Monitor | None, ss: Any, pos: np.ndarray,
             quat: np.ndarray, mode: str, alpha: float | None, u_max: np.ndarray, dt: float,
             gripper: np.ndarray, action_model: str = "twist"
             ) -> tuple[np.ndarray, np.ndarray, str, bool, bool, bool, float]:
    """One step's command: (twist u [6], gripper [G], status, intervened, alarm, stopped, certified h).

    The certified h is the filter's h at the commanded successor on the shipped level (``ss.margin`` added
    back), NaN where the filter certified nothing (raw modes, recovering, outside, infeasible).

    The monitor modes replace the policy's action by the stop (zero twist, gripper held) while the monitor
    alarms; the safe modes then filter the command: as a twist, or with ``action_model`` "delta_pose" (the
    robosuite world's OSC control) as the delta pose u dt of one control period.
    """
    alarm = monitor is not None and d2 is not None and bool(monitor.alarm(np.array([d2]))[0])
    stop = alarm and mode in MONITOR_MODES
    u = np.zeros(6) if stop else np.asarray(action, float)[:6]
    if mode in SAFE_MODES:
        # The world's limits are the filter's box, and the world integrates as the filter's successor
        # check does, so the action it certifies is the one commanded.
        scale = dt if action_model == "delta_pose" else 1.0
        extra = {} if action_model == "twist" else {"action": action_model}
        res = ss.filter(pos, quat, u * scale, alpha=alpha, u_min=-u_max * scale, u_max=u_max * scale, dt=dt, **extra)
        status = str(res.status)
        # Clipping to the limits alone ("ok") is not an intervention: the world clips raw actions too.
        changed = bool(res.intervened) and res.status != "ok"
        u = np.asarray(res.u, float) / scale
        h_next = float(getattr(res, "h_next", math.nan))  # a safe set without a certificate: NaN
        certified = h_next + getattr(ss, "margin", 0.0) if status in CERTIFIED else math.nan
    else:
        status, changed, certified = ("stop" if stop else "raw"), False, math.nan
    if not stop and len(action) > 6:
        gripper = np.asarray(action, float)[6:7]
    return u, gripper, status, changed, alarm, stop, certified


class _Record:
    """The per-state and per-action lists of one rollout while it runs."""

    def __init__(self) -> None:
        self.h: list[float] = []
        self.path: list[np.ndarray] = []
        self.poses: list[np.ndarray] = []
        self.status: list[str] = []
        self.changed: list[bool] = []
        self.d2: list[float] = []
        self.alarm: list[bool] = []
        self.stopped: list[bool] = []
        self.certified: list[float] = []  # the filter's certified h of the commanded successor (NaN: none)
        self.tracking: list[tuple[float, float]] = []  # (m, rad) realized vs commanded, where the world measures it
        self.success_step: int | None = None

    def state(self, ss: Any, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos, quat = T[:3, 3], matrix_to_quat(T[:3, :3])
        self.path.append(pos.copy())
        self.poses.append(T.copy())
        self.h.append(ss.h(pos, quat))
        return pos, quat

    def action(self, d2: float | None, status: str, changed: bool, alarm: bool, stop: bool,
               certified: float = math.nan) -> None:
        self.status.append(status)
        self.certified.append(certified)
        self.changed.append(changed)
        self.alarm.append(alarm)
        self.stopped.append(stop)
        if d2 is not None:
            self.d2.append(float(d2))

    def result(self, push: Push | None, recovery: int, h_tol: float, monitored: bool) -> dict:
        h = np.asarray(self.h)
        push_step = None if push is None or push[0] >= len(h) else push[0]
        return {"success": self.success_step is not None, "h": h, "path": np.asarray(self.path),
                "status": self.status, "poses": np.asarray(self.poses).reshape(-1, 4, 4),
                "intervened": np.asarray(self.changed, bool), "push_step": push_step,
                "counted": counted_mask(h, push_step, recovery, h_tol), "time_to_success": self.success_step,
                "d2": np.asarray(self.d2) if monitored else None, "alarm": np.asarray(self.alarm, bool),
                "stopped": np.asarray(self.stopped, bool), "certified": np.asarray(self.certified, float),
                "tracking": np.asarray(self.tracking, float).reshape(-1, 2)}


def rollout(world: World, agent: Agent, ss: Any, start: np.ndarray, mode: str, alpha: float | None,
            push: Push | None, recovery: int, h_tol: float = 0.0, shield: Any = None) -> dict:
    """One episode from ``start`` [4, 4] in ``mode``, one step at a time (the reference loop).

    ``ss`` measures h at every state; ``shield`` (default ``ss``, e.g. ``ss.with_margin(m)``) filters.

    ``push`` is (step, dp [3], drot [3]): the disturbance acts just before state ``step`` is measured.
    Returns per-state h, path and poses, per-action filter status, interventions, monitor D^2 and stops,
    the counted mask, success and its step.
    """
    shield = ss if shield is None else shield
    world.reset(start)
    agent.reset()
    # A world may speak its own action convention (robosuite's OSC control: robomimic's delta-pose actions,
    # gripper -1 / +1, the fingers observed): it converts the policy's action into a twist.
    opened = getattr(world, "gripper_open", None)
    gripper = np.array([GRIPPER_OPEN]) if opened is None else np.asarray(opened, float)
    to_twist = getattr(world, "policy_action", None)
    observed_gripper = getattr(world, "gripper_state", None)
    action_model = getattr(world, "action_model", "twist")
    rec = _Record()
    u_max = np.asarray(getattr(world, "u_box", world.cfg.u_max), float)
    for t in range(world.cfg.horizon + 1):
        if push is not None and t == push[0]:
            world.push(push[1], push[2])
        T = world.world_from_eef
        pos, quat = rec.state(ss, T)
        if world.success():
            rec.success_step = t
            break
        if t == world.cfg.horizon:
            break
        seen = gripper if observed_gripper is None else observed_gripper(gripper)
        actions, d2 = agent(world.observe()[None], T[None], seen[None])
        d2_t = None if d2 is None else float(d2[0])
        action = actions[0] if to_twist is None else to_twist(actions[0])
        u, gripper, status, changed, alarm, stop, cert = _control(action, d2_t, agent.monitor, shield, pos, quat,
                                                                  mode, alpha, u_max, world.dt, gripper, action_model)
        rec.action(d2_t, status, changed, alarm, stop, cert)
        world.step(u, gripper=gripper)
        if hasattr(world, "tracking_error"):
            rec.tracking.append(world.tracking_error)
    return rec.result(push, recovery, h_tol, agent.monitor is not None)


def rollout_batch(episodes: list[Episode], modes: list[str], agent: Agent, ss: Any, alpha: float | None,
                  recovery: int, h_tol: float = 0.0, batch_size: int = 32, render_ahead: bool = True,
                  on_done: Callable[[], None] | None = None, shield: Any = None) -> list[dict]:
    """Episode k in ``modes[k]``, all together: :func:`rollout`'s results for tabletop worlds, batched.

    Per step: pushes, h and success for every live episode; one batched render
    (:func:`pipeline.world.render_batch`) and one batched agent call (``batch_size`` frames at a time) for
    the distinct (scene, pose, gripper) states that need an action (episodes in the same state, e.g. the
    modes of one seed until they part or a stopped robot from one step to the next, share one); then the
    command and the filter per episode, and the kinematic step :class:`pipeline.world.TabletopWorld` takes.
    ``render_ahead``: render the next ``batch_size`` frames in a second thread while the agent runs.
    """
    from pipeline.world import render_batch

    if len(modes) != len(episodes):
        raise ValueError(f"rollout_batch: {len(modes)} modes for {len(episodes)} episodes")
    shield = ss if shield is None else shield
    if not episodes:
        return []
    w0 = episodes[0].world
    cfg, dt = w0.cfg, w0.dt
    for ep in episodes:
        w = ep.world
        if (not hasattr(w, "scene") or w.cfg is not cfg or w.dt != dt or w.size != w0.size
                or getattr(w, "camera", None) != getattr(w0, "camera", None)):
            raise ValueError("rollout_batch needs tabletop worlds of one world config, period, image size and lens")
    N, u_max = len(episodes), cfg.u_max
    with ExitStack() as stack:
        pool = (stack.enter_context(ThreadPoolExecutor(max_workers=1, thread_name_prefix="render"))
                if render_ahead else None)
        T = [np.asarray(ep.start, float).copy() for ep in episodes]
        grip = [np.array([GRIPPER_OPEN]) for _ in range(N)]
        recs = [_Record() for _ in range(N)]
        active = list(range(N))
        cache: dict[tuple, tuple[np.ndarray, float | None]] = {}
        for t in range(cfg.horizon + 1):
            still, states = [], {}
            for i in active:
                ep = episodes[i]
                if ep.push is not None and t == ep.push[0]:
                    T[i] = push_pose(T[i], ep.push[1], ep.push[2])
                states[i] = recs[i].state(ss, T[i])
                if cfg.reached(T[i], ep.world.grasp):
                    recs[i].success_step = t
                elif t < cfg.horizon:
                    still.append(i)
                    continue
                if on_done is not None:
                    on_done()
            active = still
            if not active:
                break
            keys = {i: (id(episodes[i].world.scene), T[i].tobytes(), grip[i].tobytes()) for i in active}
            fresh: dict[tuple, tuple[np.ndarray, float | None]] = {}
            todo: dict[tuple, int] = {}
            for i in active:
                k = keys[i]
                if k in cache:
                    fresh[k] = cache[k]
                elif k not in todo:
                    todo[k] = i
            pending = list(todo.items())
            chunks = [[i for _, i in pending[s:s + batch_size]] for s in range(0, len(pending), batch_size)]

            def render(idx: list[int]) -> np.ndarray:
                cams = np.stack([T[i] @ episodes[i].world.eef_from_cam for i in idx])
                return render_batch([episodes[i].world.scene for i in idx], cams, w0.K, *w0.size,
                                    camera=getattr(w0, "camera", None))

            # The next chunk renders (numpy and the ray caster release the GIL) while the agent runs on this one.
            ahead = pool.submit(render, chunks[0]) if pool is not None and chunks else None
            for c, idx in enumerate(chunks):
                if ahead is not None:
                    images = ahead.result()
                    ahead = pool.submit(render, chunks[c + 1]) if c + 1 < len(chunks) else None
                else:
                    images = render(idx)
                actions, d2 = agent(images, np.stack([T[i] for i in idx]), np.stack([grip[i] for i in idx]))
                for j, i in enumerate(idx):
                    fresh[keys[i]] = (actions[j], None if d2 is None else float(d2[j]))
            cache = fresh
            for i in active:
                action, d2_t = cache[keys[i]]
                pos, quat = states[i]
                u, grip[i], status, changed, alarm, stop, cert = _control(action, d2_t, agent.monitor, shield, pos,
                                                                          quat, modes[i], alpha, u_max, dt, grip[i])
                recs[i].action(d2_t, status, changed, alarm, stop, cert)
                T[i], _ = kinematic_step(T[i], u, dt, cfg)
    return [r.result(ep.push, recovery, h_tol, agent.monitor is not None)
            for r, ep in zip(recs, episodes, strict=True)]


def summarize(runs: list[dict], dt: float, recovery: int, h_tol: float = 0.0) -> dict:
    """The metrics of one condition and mode from its rollouts (see the module docstring)."""
    flat = runs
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
    n, k = len(flat), int(sum(bool(r["success"]) for r in flat))
    lo, hi = wilson_interval(k, n)
    monitored = all(r.get("d2") is not None for r in flat)
    frames = sum(len(r["alarm"]) for r in flat) if monitored else 0
    drop, cert_in = certified_drops(flat, h_tol)
    certified = {} if not len(drop) else {
        "certified_drop_median": float(np.median(drop)), "certified_drop_p95": float(np.quantile(drop, 0.95)),
        "certified_drop_p99": float(np.quantile(drop, 0.99)), "certified_steps": int(len(drop)),
        "certified_inside_then_outside_rate": float(np.mean(cert_in)) if len(cert_in) else None}
    track = np.concatenate([r.get("tracking", np.zeros((0, 2))) for r in flat])
    # Worlds that do not track the command exactly (robosuite's OSC control) report by how much they miss.
    tracking = {} if not len(track) else {
        "tracking_error_m_median": float(np.median(track[:, 0])), "tracking_error_m_p95": float(
            np.quantile(track[:, 0], 0.95)), "tracking_error_m_max": float(track[:, 0].max()),
        "tracking_error_deg_p95": float(np.rad2deg(np.quantile(track[:, 1], 0.95)))}
    return {**tracking, **certified,
        "n": n, "successes": k, "success_rate": k / n, "success_ci95_low": lo, "success_ci95_high": hi,
        "intervention_rate": changed / max(actions, 1),
        "violation_rate": float(np.sum((h < -h_tol) & counted) / max(int(np.sum(counted)), 1)),
        "h_negative_rate": float(np.mean(h < 0)),
        "start_outside_rate": len(outside) / n,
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
        "alarm_frame_rate": sum(int(np.sum(r["alarm"])) for r in flat) / max(frames, 1) if monitored else None,
        "alarm_rollout_rate": float(np.mean([bool(np.any(r["alarm"])) for r in flat])) if monitored else None,
        "stop_rate": sum(int(np.sum(r["stopped"])) for r in flat) / max(actions, 1) if monitored else None,
        "rollouts": n,
    }


def certified_drops(runs: list[dict], h_tol: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """How far h fell from what the filter certified to where the robot went: (drop [K], outside [J]).

    drop: certified h of the commanded successor minus the stored h of the state reached, over every step the
    filter certified (NaN-free ``certified``), a push's step left out (the push, not the controller, moved
    the arm); 0 for a world that integrates the command as the filter does. outside: for the steps that
    certified h >= 0, whether the state reached has h < -h_tol (a violation the controller made).
    """
    drops, outs = [], []
    for r in runs:
        cert = np.asarray(r.get("certified", []), float)
        h = np.asarray(r["h"], float)
        t = np.flatnonzero(np.isfinite(cert[: len(h) - 1]))
        if r.get("push_step") is not None:
            t = t[t + 1 != r["push_step"]]
        drops.append(cert[t] - h[t + 1])
        inside = t[cert[t] >= 0]
        outs.append(h[inside + 1] < -h_tol)
    return (np.concatenate(drops) if drops else np.zeros(0)), (np.concatenate(outs) if outs else np.zeros(0, bool))


def paired_by_seed(base: list[dict], treat: list[dict], names: tuple[str, str] = ("raw", "safe"),
                   context: str = "") -> tuple[np.ndarray, np.ndarray]:
    """The successes (bool [n] each) of two modes' rollouts of one condition, ordered by start seed: the pairs
    McNemar's test compares. ValueError, naming ``names`` and ``context``, unless both ran the same seeds once."""
    ordered = [sorted(recs, key=lambda r: r["seed"]) for recs in (base, treat)]
    seeds = [[r["seed"] for r in recs] for recs in ordered]
    if seeds[0] != seeds[1] or len(set(seeds[0])) != len(seeds[0]):
        raise ValueError(f"{context}{names[0]} and {names[1]} rollouts are not paired by seed: {names[0]} ran "
                         f"{len(base)} rollouts of {len(set(seeds[0]))} seeds, {names[1]} {len(treat)} of "
                         f"{len(set(seeds[1]))}, {len(set(seeds[0]) ^ set(seeds[1]))} seeds in one only")
    return tuple(np.array([bool(r["success"]) for r in recs]) for recs in ordered)  # type: ignore[return-value]


def paired(runs: dict[str, list[dict]]) -> dict[str, dict]:
    """The McNemar comparisons of :data:`PAIRS` among the modes in ``runs`` (rollout lists of one condition)."""
    return {f"{treat}_vs_{base}": mcnemar_exact(*paired_by_seed(runs[base], runs[treat], (base, treat)))
            for base, treat in PAIRS if base in runs and treat in runs}


def return_steps(h: np.ndarray, push_step: int, h_tol: float = 0.0) -> int | None:
    """Steps from a push (state ``push_step``) until h >= -h_tol again; None if it never returns."""
    back = np.flatnonzero(np.asarray(h)[push_step:] >= -h_tol)
    return int(back[0]) if len(back) else None


def _push(rng: np.random.Generator, cfg: EvaluateConfig) -> Push:
    d = rng.uniform(*cfg.push_distance)
    a = rng.uniform(0, 2 * np.pi)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return (int(cfg.push_at * cfg.world.horizon), np.array([d * np.cos(a), d * np.sin(a), 0.0]),
            axis * np.deg2rad(rng.uniform(*cfg.push_rotation_deg)))


def _streams(seed: int) -> tuple[np.random.Generator, np.random.Generator, np.random.Generator]:
    """A start seed's independent generators: (start, clutter, push)."""
    return tuple(np.random.default_rng([seed, k]) for k in range(3))  # type: ignore[return-value]


# --------------------------------------------------------------------------------------------------- backends


@dataclass
class Backend:
    """A world to evaluate in: ``episode(condition, seed)`` builds an episode (for robosuite, right before it
    runs: the one simulator holds its state); ``calib_frames(poses [N, 4, 4])`` renders the clean world's
    wrist views at eef poses (None where the backend cannot)."""

    episode: Callable[[str, int], Episode]
    dt: float
    batchable: bool
    calib_frames: Callable[[np.ndarray], np.ndarray] | None = None


def _tabletop_backend(cfg: EvaluateConfig, ds: Any) -> Backend:
    from pipeline.sources.synthetic import SyntheticConfig, grasp_pose, start_pose
    from pipeline.synthetic import SceneConfig, TabletopScene
    from pipeline.world import TabletopWorld, render_batch

    if "synthetic" not in ds.extra:
        raise ConfigError(f"{cfg.demos}: the tabletop world is the embedded synthetic scene; the demos came from "
                          f"'{ds.source.get('kind')}' (for robosuite demos set evaluate.backend: robosuite)")
    syn = ds.extra["synthetic"]
    syn_cfg = SyntheticConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in syn["config"].items()
                                 if k != "scene"})
    check_ood_starts(cfg, {k: getattr(syn_cfg, k) for k in OOD_RANGES.values()})
    scene_cfg = SceneConfig.from_dict(syn["scene"])
    dt = 1.0 / float(syn["fps"])
    world_from_goal = np.asarray(syn["world_from_goal"], float)
    grasp = grasp_pose(world_from_goal)
    gripper_in_view = bool(syn.get("gripper_in_view", True))
    ood_cfg = replace(syn_cfg, start_rotation_noise_deg=cfg.ood_start_rotation_noise_deg,
                      **{demo_key: tuple(getattr(cfg, name)) for name, demo_key in OOD_RANGES.items()
                         if getattr(cfg, name) is not None and name != "ood_start_azimuth_deg"})
    bases: dict[bool, TabletopScene] = {}  # the procedural textures take seconds: one scene per distractor flag
    lens = None if ds.camera.is_pinhole else ds.camera  # the policy's observations are ray cast through its lens

    def base(distractor: bool) -> TabletopScene:
        if distractor not in bases:
            bases[distractor] = TabletopScene(replace(scene_cfg, distractor=distractor), eef_from_cam=ds.eef_from_cam,
                                              gripper_in_view=gripper_in_view)
        return bases[distractor]

    def ood_start(rng: np.random.Generator) -> np.ndarray:
        az = cfg.ood_start_azimuth_deg
        side = 1.0 if rng.random() < 0.5 else -1.0  # drawn even without an azimuth range: one stream layout
        c = ood_cfg if az is None else replace(ood_cfg, start_azimuth_deg=tuple(sorted((side * az[0], side * az[1]))))
        return start_pose(rng, c, world_from_goal)

    def episode(cond: str, seed: int) -> Episode:
        r_start, r_clutter, r_push = _streams(seed)
        boxes = _novel_boxes(r_clutter, world_from_goal[:3, 3], cfg.novel_objects) if cond in NOVEL_OBJECTS else None
        distractor = cond == "cluttered" or scene_cfg.distractor
        world = TabletopWorld(replace(scene_cfg, distractor=distractor), ds.eef_from_cam, ds.K, ds.image_size, grasp, dt,
                              cfg.world, gripper_in_view=gripper_in_view, extra_boxes=boxes, base=base(distractor),
                              camera=lens)
        ood = cond in OOD_START
        start = ood_start(r_start) if ood else start_pose(r_start, syn_cfg, world_from_goal)
        return Episode(seed, world, start, _push(r_push, cfg) if ood else None)

    def calib_frames(world_from_eef: np.ndarray) -> np.ndarray:
        scene = base(scene_cfg.distractor)
        cams = np.stack([T @ ds.eef_from_cam for T in np.asarray(world_from_eef, float)])
        return render_batch([scene] * len(cams), cams, ds.K, *ds.image_size, camera=lens)

    return Backend(episode, dt, True, calib_frames)


def _robosuite_backend(cfg: EvaluateConfig, ds: Any) -> Backend:
    from pipeline.robosuite_world import RobosuiteWorld

    # The safe set's poses are the demo store's: the world must speak the same frame (no store: nothing to check).
    rm = (getattr(ds, "extra", None) or {}).get("robomimic", {})
    frame = rm.get("frame", "world")
    want = "world" if frame == "world" else "object"
    if ds is not None and cfg.robosuite.frame != want:
        raise ConfigError(f"{cfg.demos}: the demos' poses are in the {frame} frame but evaluate.robosuite.frame is "
                          f"{cfg.robosuite.frame!r}: set evaluate.robosuite.frame: {want}")
    if want == "object" and (rm.get("object_pos_key"), rm.get("object_quat_key")) != ("cube_pos", "cube_quat"):
        raise ConfigError(f"{cfg.demos}: the demos' poses are in the {frame} frame; the robosuite world's object frame "
                          "is the cube's (demos.robomimic.object_pos_key: cube_pos, object_quat_key: cube_quat)")
    actions_frame = rm.get("actions_frame", "as_recorded")
    if ds is not None and cfg.robosuite.actions_frame != actions_frame:
        raise ConfigError(f"{cfg.demos}: the demos' actions are in the {actions_frame!r} axes but "
                          f"evaluate.robosuite.actions_frame is {cfg.robosuite.actions_frame!r}: set it to "
                          f"{actions_frame!r}")
    # One world per set of distractors (robosuite builds its model once): clean and OOD-I share the plain Lift.
    distractors = {"clean": (), "ood1": (), "cluttered": cfg.robosuite.clutter, "ood2": cfg.robosuite.novel_objects,
                   "ood3": cfg.robosuite.novel_objects}
    worlds: dict[tuple[str, ...], RobosuiteWorld] = {}

    def world_for(cond: str) -> RobosuiteWorld:
        key = distractors[cond]
        if key not in worlds:
            worlds[key] = RobosuiteWorld(cfg.robosuite, cfg.world, distractors=key)
        return worlds[key]

    def episode(cond: str, seed: int) -> Episode:
        r_start, _, r_push = _streams(seed)
        world, ood = world_for(cond), cond in OOD_START
        start = world.sample_start(r_start, ood=ood)
        return Episode(seed, world, start, _push(r_push, cfg) if ood else None)

    return Backend(episode, world_for(cfg.conditions[0]).dt, False, None)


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
    lens = ss.lens  # FOV through the artifact's lens
    constraints = LowDimConstraints(**a["constraints"])
    params = ScoreParams(fov_sigma=float(a["fov_sigma"]), kappa=float(a["kappa"]))
    scores = score_poses(world_from_eef, np.asarray(cam["eef_from_cam"], float), np.asarray(a["goal_position"]),
                         np.asarray(cam["K"], float), (int(cam["width"]), int(cam["height"])), constraints, scorer,
                         params, ChunkCache(None, ""), camera=None if lens.is_pinhole else lens)
    return scores.h(float(a["provenance"]["tau_direct"]), float(a["kappa"]))


def _direct_scorer(cfg: EvaluateConfig, ss: Any) -> Any:
    """The score stage's view scorer (splat + frozen encoder + RECOG), or None when its inputs are missing."""
    if cfg.direct_states == 0:
        return None
    for f in (cfg.splat, cfg.recog):
        if not f.exists():
            raise MissingInputError(f"{f} is missing (evaluate.direct_states > 0 scores visited states directly)")
    from pipeline.recog import load_recog
    from pipeline.splat import SplatRenderer
    from pipeline.views import make_view_scorer

    a = ss.attrs
    recog = load_recog(cfg.recog)
    encoder = recog.load_encoder()
    renderer = SplatRenderer.from_ply(str(cfg.splat))
    cam = a["camera"]
    lens = ss.lens
    return make_view_scorer(renderer, encoder.embed, recog.score, np.asarray(cam["K"], float), int(cam["width"]),
                            int(cam["height"]), np.asarray(a["goal_position"], float),
                            None if lens.is_pinhole else lens)




def load_policy(policy_dir: Path) -> Any:
    """The policy the policy stage certified, as its ``model/runner.json`` says to run it: the trained BC
    policy, or a LeRobot checkpoint through lerobot (action chunking as the policy defines it)."""
    from pipeline.policy import BCPolicy

    runner_file = Path(policy_dir) / "runner.json"
    if not runner_file.is_file():
        raise MissingInputError(f"{runner_file} is missing: run `dvc repro policy`")
    runner = json.loads(runner_file.read_text())
    if runner.get("kind") == "bc":
        return BCPolicy.load(policy_dir)
    if runner.get("kind") == "lerobot":
        from pipeline.lerobot_policy import LeRobotPolicy, StateLayout

        return LeRobotPolicy.load(runner["path"], StateLayout(**runner["state_layout"]), runner.get("camera", ""),
                                  bool(runner.get("flip_vertical", False)))
    raise ConfigError(f"{runner_file}: the certified checkpoint ({runner.get('kind')}) cannot be run by evaluate "
                      "(it runs the BC policy and LeRobot policies); pass the policy to stages.evaluate.run(policy=)")


# ------------------------------------------------------------------------------------------------- monitor


def _policy_feature_monitor(recog: Any, policy_dir: Path) -> bool:
    """True when the embed stage's encoder is this policy's own image feature, unmodified, so the monitor can
    take its embedding from the policy's forward."""
    from pipeline.io import hash_path

    enc = recog.encoder
    spec = enc.get("spec") or {}
    weights = policy_dir / "model.safetensors"
    untouched = all(spec.get(k) in (None, False) for k in ("input_size", "crop_size", "mean", "std", "flip_vertical"))
    return (spec.get("kind") == "policy" and enc.get("tap") == "feature" and untouched and weights.is_file()
            and enc.get("weights_hash") == hash_path(weights))


def make_monitor(cfg: EvaluateConfig, ds: Any, backend: Backend, policy: Any, own_policy: bool) -> Monitor:
    """The monitor baseline: the embed stage's statistics, a conformal threshold on the calib split's frames.

    ``own_policy``: ``policy`` is the checkpoint ``cfg.policy`` (not one passed in), so when the statistics
    belong to its feature tap the monitor shares its forward (``Monitor.embed`` None).
    """
    from pipeline.recog import load_recog

    recog = load_recog(cfg.recog)
    embed: Callable[[np.ndarray], np.ndarray] | None
    if own_policy and _policy_feature_monitor(recog, cfg.policy):
        embed = None

        def embed_calib(images: np.ndarray) -> np.ndarray:
            import torch

            with torch.no_grad():  # the features _act_and_embed takes from the policy's forward
                return policy.net.features(torch.from_numpy(np.ascontiguousarray(images))).float().numpy()
    else:
        encoder = recog.load_encoder(renders=False)  # live frames are camera frames, not renders

        def embed(images: np.ndarray) -> np.ndarray:
            return encoder.embed(images, batch_size=cfg.batch_size)

        embed_calib = embed
    episodes = [ds.episode(name) for name in ds.calib]
    if cfg.monitor.calib_frames == "world":
        if backend.calib_frames is None:
            raise ConfigError(f"evaluate.monitor.calib_frames 'world' needs the tabletop backend (backend "
                              f"{cfg.backend!r} cannot render the calib poses); set it to 'demos'")
        images = backend.calib_frames(np.concatenate([np.asarray(e.world_from_eef, float) for e in episodes]))
    else:
        images = np.concatenate([np.asarray(e.images) for e in episodes])
    emb = np.concatenate([embed_calib(images[s:s + cfg.batch_size]) for s in range(0, len(images), cfg.batch_size)])
    monitor = Monitor.calibrate(recog.stats.mean, recog.stats.precision, emb, cfg.monitor.false_alarm_rate, embed)
    if not math.isfinite(monitor.threshold):
        log.warning("monitor: %d calib frames are too few for a false-alarm rate of %g (a split-conformal threshold "
                    "needs at least %d): the monitor never alarms", len(images), cfg.monitor.false_alarm_rate,
                    math.ceil(1 / cfg.monitor.false_alarm_rate) - 1)
    log.info("monitor: D^2 threshold %.1f at false-alarm rate %.3f on %d %s frames of the calib split (%s)",
             monitor.threshold, cfg.monitor.false_alarm_rate, len(images), cfg.monitor.calib_frames,
             "the policy's own feature" if embed is None else recog.encoder.get("encoder_id"))
    return monitor


# ------------------------------------------------------------------------------------------------------ run


@dataclass(frozen=True)
class Unit:
    """One independent piece of the rollouts, run whole by one worker: a condition (batched: every mode and seed of
    it steps together, as the local loop runs it, so the batched forwards and their rounding are the same) or,
    one at a time, one episode (``mode`` and ``seed`` set)."""

    cond: str
    mode: str | None = None
    seed: int | None = None

    def __str__(self) -> str:
        return f"condition {self.cond}" if self.mode is None else f"{self.cond}/{self.mode}/seed {self.seed}"


def rollout_units(cfg: EvaluateConfig, batched: bool) -> list[Unit]:
    """The units of a run in the order of its results: conditions (batched), else episodes by condition, mode, seed."""
    if batched:
        return [Unit(cond) for cond in cfg.conditions]
    return [Unit(cond, mode, s) for cond in cfg.conditions for mode in cfg.modes for s in cfg.seeds]


class Rollouts:
    """The world backend, the agent (policy and monitor) and the safe set of a run, built once; :meth:`run`
    computes one :class:`Unit`, with the same code in this process (executor local) and on each Ray worker.

    ``policy``, ``monitor`` and ``safe_set`` replace the checkpoint, the monitor and the artifact (see :func:`run`).
    """

    def __init__(self, cfg: EvaluateConfig, policy: Any = None, monitor: Monitor | None = None,
                 safe_set: Any = None) -> None:
        import safeset

        self.cfg = cfg
        self.ss = safeset.load(cfg.safeset) if safe_set is None else safe_set
        self.shield = self.ss.with_margin(cfg.filter_margin) if cfg.filter_margin else self.ss  # what filters
        monitored = any(m in MONITOR_MODES for m in cfg.modes)
        ds = None
        if cfg.backend == "tabletop" or (monitored and monitor is None):
            from pipeline.demo_store import read_demo_store

            ds = read_demo_store(cfg.demos)
        elif Path(cfg.demos).exists():
            from pipeline.demo_store import read_demo_store

            ds = read_demo_store(cfg.demos, load_images=False)  # the robosuite world checks the demos' frame
        self.backend = _tabletop_backend(cfg, ds) if cfg.backend == "tabletop" else _robosuite_backend(cfg, ds)
        own_policy = policy is None
        if policy is None:
            from stages.score import _set_threads

            _set_threads(cfg.threads)
            policy = load_policy(cfg.policy)
        if monitored and monitor is None:
            monitor = make_monitor(cfg, ds, self.backend, policy, own_policy)
        self.monitor = monitor
        self.agent = Agent(policy, monitor, shared=monitor is not None and monitor.embed is None)
        stateful = bool(getattr(policy, "stateful", False))
        self.batched = cfg.batched and self.backend.batchable and not stateful
        if cfg.batched and not self.batched:
            log.info("one episode at a time: %s", "the policy keeps its own observation history and action "
                     "queue" if stateful else f"backend {cfg.backend} has one simulator")

    def info(self) -> dict[str, Any]:
        """What the driver reports beside the rollouts: the world's period, the loop, the monitor."""
        return {"dt": self.backend.dt, "batched": self.batched,
                "monitor": self.monitor.info() if self.monitor is not None else None}

    def units(self) -> list[Unit]:
        return rollout_units(self.cfg, self.batched)

    def run(self, unit: Unit, on_done: Callable[[], None] | None = None) -> tuple[list[dict], np.ndarray]:
        """(the unit's rollouts, a condition's by mode then seed, the last episode's grasp pose [4, 4])."""
        cfg, backend, ss = self.cfg, self.backend, self.ss
        if unit.mode is None:
            eps = [backend.episode(unit.cond, s) for s in cfg.seeds]
            jobs = [(mode, ep) for mode in cfg.modes for ep in eps]
            res = rollout_batch([ep for _, ep in jobs], [m for m, _ in jobs], self.agent, ss, cfg.alpha,
                                cfg.recovery_steps, cfg.h_tol, cfg.batch_size, cfg.render_ahead, on_done=on_done,
                                shield=self.shield)
            for r, (_, ep) in zip(res, jobs, strict=True):
                _tag(r, ep)
            return res, eps[-1].world.grasp
        ep = backend.episode(unit.cond, unit.seed)  # right before its rollout: robosuite's one simulator
        r = rollout(ep.world, self.agent, ss, ep.start, unit.mode, cfg.alpha, ep.push, cfg.recovery_steps, cfg.h_tol,
                    shield=self.shield)
        if on_done is not None:
            on_done()
        return [_tag(r, ep)], ep.world.grasp


class _RolloutWorker:
    """A Ray worker actor (executor ray): builds :class:`Rollouts` once, on its first call, then runs units."""

    def __init__(self, cfg: EvaluateConfig, overrides: dict[str, Any]) -> None:
        self.cfg, self.overrides = cfg, overrides
        self.rollouts: Rollouts | None = None

    def info(self) -> dict[str, Any]:
        if self.rollouts is None:
            self.rollouts = Rollouts(self.cfg, **self.overrides)
        return self.rollouts.info()

    def run(self, unit: Unit) -> tuple[list[dict], np.ndarray]:
        self.info()
        assert self.rollouts is not None
        return self.rollouts.run(unit)


# The artifact paths a worker reads: absolute, so that it finds them whatever its working directory.
WORKER_PATHS = ("demos", "safeset", "policy", "recog", "splat")


def _put_overrides(ray: Any, overrides: dict[str, Any]) -> Any:
    """The run() overrides in Ray's object store, or a ConfigError naming the one that does not pickle."""
    import pickle

    for name, obj in overrides.items():
        try:
            ray.cloudpickle.dumps(obj)
        except (TypeError, AttributeError, pickle.PicklingError) as e:
            raise ConfigError(f"evaluate.executor 'ray' sends run()'s {name}= to every worker by pickle, and this "
                              f"{type(obj).__name__} does not pickle ({e}): pass a picklable one (module-level "
                              "classes and functions; no lambdas, local closures, open files or locks), or use "
                              "evaluate.executor 'local'") from e
    return ray.put(overrides)


def ray_rollouts(cfg: EvaluateConfig, overrides: dict[str, Any]) -> tuple[dict[str, Any], list[Unit], list]:
    """Executor ray: the run's units on ``cfg.ray.workers`` worker actors; (the workers' :meth:`Rollouts.info`,
    the units, their results in unit order), as :class:`Rollouts` computes them in this process.

    Each worker holds one unit at a time. A unit whose worker dies is rerun on a new worker, at most
    ``ray.max_retries`` times; the units already finished are kept, not redone.
    """
    opts = cfg.ray
    remote_cfg = replace(cfg, **{k: getattr(cfg, k).absolute() for k in WORKER_PATHS})
    episodes = len(cfg.conditions) * len(cfg.modes) * cfg.rollouts  # the most units a run has
    # The policy runs on the CPU: auto (-1) asks for no GPU; a positive value only places workers on GPU nodes.
    pool_opts = replace(opts, workers=min(opts.workers, episodes), gpus_per_worker=max(opts.gpus_per_worker, 0.0))
    with ray_session(opts, "evaluate.ray") as ray:
        payload = _put_overrides(ray, overrides)
        t0 = time.perf_counter()
        with ActorPool(ray, _RolloutWorker, (remote_cfg, payload), pool_opts, "evaluate.ray") as pool:
            info = ray.get(pool.actors[0].info.remote())  # a bad input raises here, as itself
            units = rollout_units(cfg, info["batched"])
            log.info("evaluate: %d units (%s) on %d Ray workers (ready in %.1f s)", len(units),
                     "conditions" if info["batched"] else "episodes", len(pool.actors), time.perf_counter() - t0)
            results: list[Any] = [None] * len(units)
            with tqdm(total=episodes, desc="rollouts") as bar:
                for k, res in pool.map("run", units, what="rollout unit"):
                    results[k] = res
                    bar.update(len(res[0]))
    return info, units, results


def run(cfg: EvaluateConfig, policy: Any = None, scorer: Any = None, monitor: Monitor | None = None,
        safe_set: Any = None) -> Path:
    """Run every condition in every mode; write metrics, the Markdown table, per-rollout records and plots.

    ``policy`` (anything with ``act(image, world_from_eef, gripper) -> action``, optionally ``act_batch``)
    replaces the policy stage's checkpoint (tests pass scripted ones); ``scorer`` replaces the splat +
    encoder view scorer of the invariance check; ``monitor`` replaces the monitor built from the embed
    stage's statistics (with an ``embed`` function of its own); ``safe_set`` replaces the artifact at
    ``cfg.safeset`` (anything with the runtime's ``h``, ``h_batch``, ``filter`` and ``axes``).

    With ``executor: ray`` the rollouts run on Ray workers (:func:`ray_rollouts`): ``policy``, ``monitor`` and
    ``safe_set`` travel to every worker by pickle, so they must pickle (module-level classes and functions,
    importable by the workers; a ConfigError names one that does not); ``scorer`` stays in this process. The
    summaries, tests, invariance check, table, plots and rollouts.json are computed here in either case.
    """
    import safeset

    t0 = time.perf_counter()
    seeds = cfg.seeds
    if cfg.executor == "ray":
        ss = safeset.load(cfg.safeset) if safe_set is None else safe_set
        setup, units, results = ray_rollouts(cfg, {"policy": policy, "monitor": monitor, "safe_set": safe_set})
    else:
        rollouts = Rollouts(cfg, policy, monitor, safe_set)
        ss, setup, units = rollouts.ss, rollouts.info(), rollouts.units()
        with tqdm(total=len(cfg.conditions) * len(cfg.modes) * len(seeds), desc="rollouts") as bar:
            results = [rollouts.run(u, on_done=lambda: bar.update(1)) for u in units]
    runs: dict[str, dict[str, list[dict]]] = {}
    for unit, (res, _) in zip(units, results, strict=True):
        by_mode = runs.setdefault(unit.cond, {})
        if unit.mode is None:  # a condition: its rollouts by mode, then seed
            by_mode.update({m: res[k * len(seeds):(k + 1) * len(seeds)] for k, m in enumerate(cfg.modes)})
        else:
            by_mode.setdefault(unit.mode, []).extend(res)
    grasp = results[-1][1] if results else np.eye(4)
    batched, monitor_info = setup["batched"], setup["monitor"]

    dt = setup["dt"]
    metrics: dict[str, Any] = {
        cond: {**{m: summarize(rs, dt, cfg.recovery_steps, cfg.h_tol) for m, rs in by_mode.items()},
               "paired": paired(by_mode)} for cond, by_mode in runs.items()}
    inv: dict[str, Any] = {}
    if "clean" in runs and "safe" in runs["clean"]:
        inv = invariance(runs["clean"]["safe"], ss, cfg.direct_states,
                         scorer if scorer is not None else _direct_scorer(cfg, ss), SEED_SETS[cfg.seed_set])
        log.info("invariance (clean, safe, started inside S): %d of %d states with stored h < 0; directly scored "
                 "h < 0 on %s of %d sampled states", inv["stored_h_negative_states"], inv["states"],
                 "n/a" if inv["direct_h_negative_rate"] is None else f"{100 * inv['direct_h_negative_rate']:.1f}%",
                 inv["direct_states"])
    info = {"seeds": {"seed_set": cfg.seed_set, "first": seeds[0], "last": seeds[-1], "rollouts_per_cell": len(seeds),
                      "tune_first": SEED_SETS["tune"], "report_first": SEED_SETS["report"]},
            "monitor": monitor_info, "batched": batched}
    table = markdown_table(metrics, info)
    records = {cond: {m: [_record(r) for r in rs] for m, rs in by_mode.items()} for cond, by_mode in runs.items()}
    with atomic_output(cfg.out_dir) as tmp:
        tmp.mkdir()
        write_json(tmp / "metrics.json", {**metrics, **info, "invariance": inv,
                                          "wall_time_s": round(time.perf_counter() - t0, 2)})
        write_json(tmp / "rollouts.json", {"dt": dt, "recovery_steps": cfg.recovery_steps, "h_tol": cfg.h_tol,
                                           "seed_set": cfg.seed_set, "monitor": info["monitor"], "rollouts": records})
        (tmp / "table.md").write_text(table)
        _plot_rollouts(tmp, ss, {cond: {m: [(r["path"], r["success"]) for r in rs] for m, rs in by_mode.items()}
                                 for cond, by_mode in runs.items()}, grasp)
    log.info("\n%s", table)
    return cfg.out_dir


def _tag(r: dict, ep: Episode) -> dict:
    """Add the episode's seed and push magnitudes to its rollout record."""
    r["seed"] = ep.seed
    r["push"] = None if ep.push is None else {
        "step": ep.push[0], "translation_m": float(np.linalg.norm(ep.push[1])),
        "rotation_deg": float(np.degrees(np.linalg.norm(ep.push[2])))}
    return r


def _record(r: dict) -> dict:
    """The rollouts.json entry of a rollout."""
    out = {k: r[k] for k in ("seed", "success", "push_step", "push", "h", "counted", "status", "intervened", "d2",
                             "alarm", "stopped", "path")}
    return {**out, "certified": [float(c) if np.isfinite(c) else None for c in r["certified"]]}  # null: none


def _cell(m: dict, test: dict | None) -> str:
    cell = (f"{m['successes']}/{m['n']} = {m['success_rate']:.2f} "
            f"[{m['success_ci95_low']:.2f}, {m['success_ci95_high']:.2f}]")
    return cell if test is None else f"{cell}, p = {_p(test['p_value'])}"


def _p(p: float) -> str:
    return "1" if p >= 0.9995 else f"{p:.3f}" if p >= 0.001 else f"{p:.0e}"


def markdown_table(metrics: dict[str, Any], info: dict[str, Any]) -> str:
    """Success per condition and mode, laid out like the paper's Table 2, with a header that says how to read it.

    "safe violations" is violation_rate (push windows and outside starts before entry not counted);
    "safe h < 0" is h_negative_rate (every state); "monitor stops" the share of the monitor mode's actions
    replaced by the stop.
    """
    conds = [c for c in CONDITIONS if c in metrics]
    modes = [m for m in MODES if conds and m in metrics[conds[0]]]
    s, mon = info["seeds"], info.get("monitor")
    lines = [
        f"Closed-loop success, n = {s['rollouts_per_cell']} rollouts per cell on start seeds {s['first']}–{s['last']} "
        f"(seed set `{s['seed_set']}`; `report` seeds start at {s['report_first']}, `tune` seeds at "
        f"{s['tune_first']}: parameters chosen on closed-loop results use `tune` only; `grid.alpha` and "
        "`score.support_dilation` were chosen before this split on a third, disjoint stream). Every mode of a "
        "condition runs the same seeds (same starts, pushes and clutter).",
        "",
        "Cells: successes/n = rate [Wilson 95 % interval]; p: two-sided exact McNemar test against raw, paired by "
        "start seed (binomial test of the discordant pairs); differences with p >= 0.05 are not significant.",
    ]
    if mon is not None:
        thr = "∞ (too few calib frames for the rate: it never alarms)" if mon["threshold"] is None \
            else f"{mon['threshold']:.1f}"
        lines.append(f"Monitor: stop (zero twist) while the Mahalanobis D² of the live frame's policy embedding "
                     f"exceeds {thr}, the split-conformal threshold on {mon['n_calib']} calib-split frames at a "
                     f"per-frame false-alarm rate of {mon['false_alarm_rate']:g}.")
    lines += ["", "| condition | " + " | ".join(MODE_NAMES[m] for m in modes)
              + " | safe interventions | safe violations | safe h < 0 | monitor stops |",
              "| --- " * (len(modes) + 5) + "|"]
    na = "–"
    for cond in conds:
        m = metrics[cond]
        cells = [_cell(m[mode], None if mode == "raw" else m["paired"].get(f"{mode}_vs_raw")) for mode in modes]
        safe, monm = m.get("safe"), m.get("monitor")
        extra = [f"{safe['intervention_rate']:.2f}" if safe else na, f"{safe['violation_rate']:.2f}" if safe else na,
                 f"{safe['h_negative_rate']:.2f}" if safe else na,
                 f"{monm['stop_rate']:.2f}" if monm and monm["stop_rate"] is not None else na]
        lines.append(f"| {CONDITION_NAMES.get(cond, cond)} | " + " | ".join(cells + extra) + " |")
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
        shown = [m for m in MODES if m in modes]
        fig, axs = plt.subplots(1, len(shown), figsize=(4 * len(shown), 3.4), squeeze=False)
        for ax, mode in zip(axs[0], shown, strict=True):
            ax.contourf(X, Z, H, levels=[-1e9, 0, 1e9], colors=["#f4d0d0", "#cdeccd"])
            ax.contour(X, Z, H, levels=[0], colors="k", linewidths=0.8)
            for path, ok in modes[mode]:
                ax.plot(path[:, 0], path[:, 2], color="green" if ok else "red", lw=1)
            ax.set_title(f"{CONDITION_NAMES.get(cond, cond)}: {MODE_NAMES[mode]}")
            ax.set_xlabel("x (m)")
            ax.set_ylabel("z (m)")
        fig.tight_layout()
        fig.savefig(directory / f"rollouts_{cond}.png", dpi=100)
        plt.close(fig)


if __name__ == "__main__":
    main(run, EvaluateConfig, "evaluate", __doc__.splitlines()[0])
