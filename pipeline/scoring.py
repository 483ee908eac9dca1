"""Scores of candidate poses: FOV, low-dimensional margins, RECOG, render gating.

h(xi) = min(FOV * RECOG - tau, kappa * m_low)   (DESIGN.md correction 1)

FOV and m_low are closed-form geometry (:mod:`safeset.geometry`, the same functions the runtime evaluates
at the query pose); only rho = RECOG x (goal not occluded) needs a render and an encoder pass, and only
rho is stored on the grid (DESIGN.md correction 8). Since rho is in [0, 1], ``min(FOV - tau, kappa * m_low)``
is an upper bound of h: where it is negative the sign of h is known without rendering (gating). Among
the remaining nodes a coarse sub-lattice is rendered first, the rest get rho predicted from their nearest
rendered neighbours, and only nodes whose predicted h lies near zero are rendered too (adaptive
refinement near the zero level set).

Nodes whose rho was never rendered never count as recognizable: gated and unresolved nodes get rho 0, and
a predicted node that could be inside S at any tau >= ``tau_min`` is rendered at the end (or, past the
render budget, set to 0), so whatever tau the calibration settles on, every node inside S was seen
(issue 14: tau never rests on unseen views). A random verification subset of the nodes whose sign gating
or prediction decided is rendered afterwards, and sign changes are counted, separately, for nodes stored
inside but truly outside (unsafe).
"""

from __future__ import annotations

import abc
import enum
import hashlib
import json
import logging
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np

from safeset import geometry
from safeset.camera import CameraModel
from safeset.conventions import invert_pose
from safeset.errors import ConfigError, MissingInputError, SafesetInputError

log = logging.getLogger("safeset.scoring")
Unresolved = Literal["outside", "predict"]  # what the render budget does with nodes still uncertain

# A view scorer maps camera poses [B, 4, 4] to (RECOG [B] in [0, 1], depth at the goal pixel [B]).
ViewScorer = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


class ViewPool(abc.ABC):
    """Scores chunks of camera poses outside this process, several at once (the ``ray`` backend:
    :class:`pipeline.views.RayViewPool`). Pass one wherever a :data:`ViewScorer` goes."""

    @abc.abstractmethod
    def map_chunks(self, chunks: list[np.ndarray]  # each [B, 4, 4]
                   ) -> Iterator[tuple[int, tuple[np.ndarray, np.ndarray]]]:
        """``(i, (RECOG [B], goal-pixel depth [B]))`` of ``chunks[i]``, for every chunk, in the order they finish."""


def project_goal(world_from_cam: np.ndarray, goal: np.ndarray, K: np.ndarray, *, camera: CameraModel | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Pixel (u, v) [N, 2] and camera depth z [N] of the goal point in each camera [N, 4, 4].

    With ``camera`` (its K must be ``K``) the pixel is projected through its lens (NaN where the goal does not
    project: behind the camera or beyond the lens's ``max_radius``); a pinhole camera gives the pinhole pixel.
    """
    cam_from_world = invert_pose(world_from_cam)
    p = (cam_from_world[:, :3, :3] @ goal) + cam_from_world[:, :3, 3]
    z = p[:, 2]
    if camera is not None and not camera.is_pinhole:
        camera.check(K, where="project_goal")
        return camera.project(p)[0], z
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (p @ K.T)[:, :2] / z[:, None]
    return uv, z


# FOV and the low-dimensional margins are the runtime's own closed-form functions (one implementation: the
# runtime evaluates them at the query pose, the pipeline at nodes, demo states and probes).
fov_score = geometry.fov
approach_angle_deg = geometry.approach_angle_deg


@dataclass
class LowDimConstraints:
    """Low-dimensional constraints on the eef pose, each turned into a normalized signed margin."""

    d_min: float  # distance from eef to goal, lower bound (m)
    d_max: float  # upper bound (m)
    z_min: float  # table clearance: lowest allowed eef height (m)
    theta_max_deg: float  # largest angle between the approach axis and the direction to the goal
    table_scale: float = 0.05  # height (m) at which the clearance margin reaches 1
    near_goal: float = 0.08  # the approach-axis margin fades to 1 as the eef reaches the goal, over this distance

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class LowDimConfig:
    """Low-dimensional constraints: fitted from the demos with margins; any bound can be overridden."""

    distance_margin: float = 0.05
    """Slack (m) beyond the demos' range of eef-goal distances."""
    height_margin: float = 0.02
    """Slack (m) below the demos' lowest eef height (about a grid step, so interpolation keeps them inside)."""
    angle_margin_deg: float = 10.0
    """Slack beyond the demos' largest approach-axis angle."""
    d_min: float | None = None
    """Override the fitted lower distance bound (m)."""
    d_max: float | None = None
    """Override the fitted upper distance bound (m)."""
    z_min: float | None = None
    """Override the fitted lowest eef height (m)."""
    theta_max_deg: float | None = None
    """Override the fitted largest approach-axis angle."""


def fit_low_dim(world_from_eef: np.ndarray, goal: np.ndarray, cfg: LowDimConfig | None = None
                ) -> LowDimConstraints:
    """Constraints that every demo pose [N, 4, 4] satisfies, widened by the margins of ``cfg``."""
    cfg = cfg or LowDimConfig()
    angle, d = approach_angle_deg(world_from_eef, goal)
    # The faded margin 1 - (angle / theta_max) * w, w = min(d / near_goal, 1), is >= 0 iff theta_max >= angle * w.
    theta = float(np.max(angle * np.minimum(d / LowDimConstraints.near_goal, 1.0)))
    fitted = LowDimConstraints(
        d_min=float(d.min() - cfg.distance_margin),  # negative when demos reach the goal: no lower bound
        d_max=float(d.max() + cfg.distance_margin),
        z_min=float(world_from_eef[:, 2, 3].min() - cfg.height_margin),
        theta_max_deg=min(180.0, theta + cfg.angle_margin_deg),
    )
    for name in ("d_min", "d_max", "z_min", "theta_max_deg"):
        if getattr(cfg, name) is not None:
            setattr(fitted, name, float(getattr(cfg, name)))
    return fitted


def low_dim_margin(world_from_eef: np.ndarray, goal: np.ndarray, c: LowDimConstraints) -> np.ndarray:
    """m_low [N] in [-1, 1]: the smallest normalized signed margin (>= 0 inside every constraint); see
    :func:`safeset.geometry.low_dim_margin`."""
    return geometry.low_dim_margin(world_from_eef, goal, c.to_dict())


def combine_h(fov: np.ndarray, recog: np.ndarray, m_low: np.ndarray, tau: float, kappa: float) -> np.ndarray:
    """h = min(FOV * RECOG - tau, kappa * m_low)."""
    return np.minimum(fov * recog - tau, kappa * m_low)


def calibrate_tau(s_heldout: np.ndarray, inside_fraction: float, tau_min: float = 0.0) -> float:
    """tau such that ``inside_fraction`` of held-out FOV*RECOG values [K] are >= tau (at least tau_min)."""
    if not 0.0 < inside_fraction <= 1.0:
        raise ValueError(f"inside_fraction must be in (0, 1], got {inside_fraction}")
    if len(s_heldout) == 0:
        raise ValueError("no held-out demo states to calibrate tau on")
    return float(max(tau_min, np.quantile(s_heldout, 1.0 - inside_fraction, method="lower")))


class ChunkCache:
    """Content-addressed cache of view scores, so a killed run restarts without redoing chunks.

    The key of a chunk is a hash of the scorer's identity (input hashes) and the chunk's camera poses.
    """

    def __init__(self, directory: Path | None, identity: str):
        self.dir = Path(directory) if directory else None
        self.identity = identity
        self.hits = 0  # chunks read from the cache
        self.hit_views = 0  # views in them
        if self.dir:
            self.dir.mkdir(parents=True, exist_ok=True)

    def _key(self, poses: np.ndarray) -> str:
        h = hashlib.sha256(self.identity.encode())
        h.update(np.ascontiguousarray(poses, np.float64).tobytes())
        return h.hexdigest()[:32]

    def get(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        if not self.dir:
            return None
        f = self.dir / f"{self._key(poses)}.npz"
        if not f.exists():
            return None
        try:
            with np.load(f) as z:
                got = z["recog"], z["depth"]
        except (OSError, ValueError, KeyError):  # a chunk cut short by a kill: recompute it
            return None
        self.hits += 1
        self.hit_views += len(poses)
        return got

    def put(self, poses: np.ndarray, recog: np.ndarray, depth: np.ndarray) -> None:
        if not self.dir:
            return
        final = self.dir / f"{self._key(poses)}.npz"
        tmp = final.with_suffix(".tmp.npz")
        np.savez(tmp, recog=recog, depth=depth)
        tmp.replace(final)


def score_views(scorer: ViewScorer | ViewPool, world_from_cam: np.ndarray, chunk: int, cache: ChunkCache,
                progress: Callable[[int], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """RECOG [N] and goal-pixel depth [N] of camera poses [N, 4, 4], in cached chunks.

    A chunk (``chunk`` consecutive poses) is the unit of work and of resumption, whichever backend scores it:
    a :class:`ViewPool` gets the same chunks the in-process ``scorer`` would, so both give the same bits.
    """
    if isinstance(scorer, ViewPool):
        return _score_views_pool(scorer, world_from_cam, chunk, cache, progress)
    recog = np.empty(len(world_from_cam))
    depth = np.empty(len(world_from_cam))
    for s in range(0, len(world_from_cam), chunk):
        poses = world_from_cam[s:s + chunk]
        got = cache.get(poses)
        if got is None:
            got = scorer(poses)
            cache.put(poses, *got)
        recog[s:s + len(poses)], depth[s:s + len(poses)] = got
        if progress:
            progress(len(poses))
    return recog, depth


def _score_views_pool(pool: ViewPool, world_from_cam: np.ndarray, chunk: int, cache: ChunkCache,
                      progress: Callable[[int], None] | None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`score_views` on a pool: cached chunks are read here, the missing ones all go out at once, and
    each is cached as it arrives (a killed run keeps every chunk that finished)."""
    recog = np.empty(len(world_from_cam))
    depth = np.empty(len(world_from_cam))
    starts = range(0, len(world_from_cam), chunk)
    missing = []
    for s in starts:
        poses = world_from_cam[s:s + chunk]
        got = cache.get(poses)
        if got is None:
            missing.append(s)
            continue
        recog[s:s + len(poses)], depth[s:s + len(poses)] = got
        if progress:
            progress(len(poses))
    chunks = [world_from_cam[s:s + chunk] for s in missing]
    for i, got in pool.map_chunks(chunks):
        s, poses = missing[i], chunks[i]
        cache.put(poses, *got)
        recog[s:s + len(poses)], depth[s:s + len(poses)] = got
        if progress:
            progress(len(poses))
    return recog, depth


def cover_nodes(idx: np.ndarray, radius: int) -> np.ndarray:
    """A subset of nodes [N, 6] such that every node is within ``radius`` (inf-norm) of one: bool [N].

    Greedy over the (radius + 1)-strided sub-lattices: nodes of one sub-lattice are more than
    ``radius`` apart, so each pass picks, all at once, those not yet covered.
    """
    from scipy.spatial import cKDTree

    s = radius + 1
    chosen = np.zeros(len(idx), bool)
    covered = np.zeros(len(idx), bool)
    residues = np.asarray(idx) % s
    offsets = np.array(np.meshgrid(*[np.arange(s)] * idx.shape[1], indexing="ij")).reshape(idx.shape[1], -1).T
    for off in offsets:
        pick = ~covered & np.all(residues == off, axis=1)
        if not pick.any():
            continue
        chosen |= pick
        tree = cKDTree(idx[pick].astype(float))
        d, _ = tree.query(idx[~covered].astype(float), k=1, p=np.inf, distance_upper_bound=radius + 1e-9)
        covered[np.flatnonzero(~covered)[np.isfinite(d)]] = True
        if covered.all():
            break
    return chosen


def neighbour_fill(known_idx: np.ndarray, known_val: np.ndarray, known_h: np.ndarray, query_idx: np.ndarray,
                   radius: float, k: int = 64) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predict values at query nodes [Q, 6] from known nodes within ``radius`` (grid index space, inf-norm).

    Returns (inverse-distance weighted value [Q], found [Q] bool, mixed [Q] bool) where ``mixed`` marks
    queries whose axis neighbours (L1 distance 1) include known nodes with h of both signs: they sit
    next to the zero level set.
    """
    from scipy.spatial import cKDTree

    Q = len(query_idx)
    if len(known_idx) == 0 or Q == 0:
        return np.zeros(Q), np.zeros(Q, bool), np.zeros(Q, bool)
    tree = cKDTree(known_idx.astype(float))
    q = query_idx.astype(float)
    k = min(k, len(known_idx))
    dist, j = tree.query(q, k=k, p=np.inf, distance_upper_bound=radius + 1e-9)
    dist, j = dist.reshape(Q, k), j.reshape(Q, k)
    valid = np.isfinite(dist)
    jj = np.where(valid, j, 0)
    w = np.where(valid, 1.0 / (1.0 + dist), 0.0)
    found = valid.any(axis=1)
    value = (w * known_val[jj]).sum(axis=1) / np.maximum(w.sum(axis=1), 1e-12)
    d1, j1 = tree.query(q, k=min(2 * query_idx.shape[1], len(known_idx)), p=1, distance_upper_bound=1 + 1e-9)
    d1, j1 = d1.reshape(Q, -1), j1.reshape(Q, -1)
    v1 = np.isfinite(d1)
    jj1 = np.where(v1, j1, 0)
    pos1 = (v1 & (known_h[jj1] >= 0)).any(axis=1)
    neg1 = (v1 & (known_h[jj1] < 0)).any(axis=1)
    mixed = pos1 & neg1
    return value, found, mixed


@dataclass
class ScoreParams:
    """How support nodes and poses are scored, and how tau and the off-node margin are calibrated."""

    fov_sigma: float = 0.35
    """Std of the FOV Gaussian around the image centre, as a fraction of the image size."""
    kappa: float = 0.5
    """Weight of the low-dimensional margin in h = min(FOV*RECOG - tau, kappa*m_low)."""
    inside_fraction: float = 0.95
    """Fraction of the calib split's demo states that must lie inside the *shipped* safe set (calibrates tau)."""
    tau_min: float = 0.05
    """Lower bound of tau, so the safe set never becomes everything the camera can see; a calibration that
    would need a lower tau stops the stage (tau at its clamp)."""
    gate_band: float = 0.05
    """Render nodes whose h upper bound min(FOV - tau, kappa*m_low) is at least -gate_band."""
    coarse_radius: int = 1
    """First render a cover of the gated nodes: every node within this many steps of a rendered one."""
    refine_band: float = 0.3
    """Then also render nodes whose predicted h is within this band of zero, or next to a sign change. Wide
    by default: on the embedded default RECOG changes by a median 0.12-0.33 between neighbouring nodes, and
    narrower bands (0.05, 0.1, 0.2) leave 20, 9, 3 predicted nodes of 10 000 with the wrong sign."""
    max_refine_rounds: int = 20
    """Rounds of refinement near the zero level set."""
    max_renders: int = 12000
    """Render budget of the grid (cover + refinement + the final renders of predicted nodes that could be
    inside); past it the nodes nearest the zero level set are rendered first and what is left follows
    ``unresolved`` (reported)."""
    unresolved: Unresolved = "outside"
    """Nodes still uncertain when the budget runs out: "outside" (conservative: rho 0, so h < 0) or
    "predict" (keep the rho predicted from rendered neighbours for refinement's bookkeeping; a predicted
    node that could be inside S is still never shipped as inside unrendered)."""
    chunk_size: int = 64
    """Views rendered and embedded per batch: the unit of work (one task on a ``ray`` worker) and of resumption
    (one cache file); the same chunks on either backend give the same scores."""
    n_verify: int = 200
    """Unrendered nodes rendered afterwards to check that gating and prediction changed no sign of h:
    three quarters drawn from the predicted nodes, the rest from the gated ones."""
    occlusion_tol: float = 0.05
    """The goal counts as occluded where the splat's first surface toward it is nearer by more than this (m);
    ``.inf``: never (a scene where nothing can come between the camera and the goal)."""
    seed: int = 0
    """Seed of the verification subset."""
    n_probes: int = 8000
    """Off-node probes: poses drawn uniformly inside grid cells near S and scored directly (render + encoder);
    half (the calib probes) set the off-node margin, the other half (test probes) measure fidelity. Enough of
    the calib half must land inside the shipped grid for the false-inside target to allow any false one
    (``pipeline.calibration.probe_floor``: 49 at 2 %); the stage warns when fewer than 3x that do."""
    probe_band: float = 0.15
    """Probes are drawn where the grid's h at the node-level tau is >= -probe_band: an exact superset of
    the shipped S and its boundary band as long as the final tau + margin stays above node-level tau - band
    (checked)."""
    false_inside_target: float = 0.02
    """The off-node margin is the smallest that keeps (k + 1) / (n + 1) <= this on the calib probes, n of
    them inside the shipped grid and k of those truly outside (a conformal bound on false-inside)."""
    boundary_band: float = 0.05
    """boundary_sign_agreement is measured on probes with |h_grid| below this."""
    max_margin: float = 0.3
    """Largest off-node margin tried; needing more stops the stage."""

    def __post_init__(self) -> None:
        if not 0.0 < self.inside_fraction <= 1.0:
            raise ConfigError(f"scoring.inside_fraction must be in (0, 1], got {self.inside_fraction}")
        if self.fov_sigma <= 0 or self.kappa <= 0:
            raise ConfigError(f"scoring.fov_sigma and kappa must be > 0, got {self.fov_sigma}, {self.kappa}")
        if self.chunk_size < 1 or self.coarse_radius < 0:
            raise ConfigError("scoring.chunk_size must be >= 1 and coarse_radius >= 0")
        if self.unresolved not in get_args(Unresolved):
            raise ConfigError(f"scoring.unresolved must be one of {list(get_args(Unresolved))}, got "
                              f"{self.unresolved!r}")
        if self.n_probes < 0 or not 0.0 < self.false_inside_target < 1.0 or self.max_margin < 0:
            raise ConfigError("scoring.n_probes must be >= 0, false_inside_target in (0, 1) and max_margin >= 0")


@dataclass
class PoseScores:
    """Direct scores of poses (demo states, probes): every term computed or rendered at the pose itself."""

    fov: np.ndarray  # [N] geometric FOV (closed form, no occlusion)
    visible: np.ndarray  # [N] bool: the goal is not occluded in the render
    recog: np.ndarray  # [N] RECOG of the render
    m_low: np.ndarray  # [N] low-dimensional margin

    @property
    def s(self) -> np.ndarray:
        """FOV * RECOG with occlusion: the first term of h before tau."""
        return self.fov * self.visible * self.recog

    def h(self, tau: float, kappa: float) -> np.ndarray:
        return combine_h(self.s, 1.0, self.m_low, tau, kappa)

    def breakdown(self, tau: float) -> dict[str, float]:
        """Fractions of the poses that pass each term of h at tau: what keeps them out of S."""
        return {"fov": float(np.mean(self.fov >= tau)), "visible": float(np.mean(self.visible)),
                "recog": float(np.mean(self.recog >= tau)), "m_low": float(np.mean(self.m_low >= 0)),
                "inside": float(np.mean(self.h(tau, 1.0) >= 0))}

    def explain(self, tau: float, what: str) -> str:
        """One sentence: of the poses (``what``), how many pass each term of h at tau."""
        b = self.breakdown(tau)
        return (f"of the {len(self.fov)} {what}, {100 * b['inside']:.1f}% are inside at tau {tau:.3f}: the goal in "
                f"view (FOV >= tau) at {100 * b['fov']:.1f}%, not occluded in the splat at {100 * b['visible']:.1f}%, "
                f"RECOG >= tau at {100 * b['recog']:.1f}%, within the low-dimensional margins at "
                f"{100 * b['m_low']:.1f}%")


class NodeStatus(enum.IntEnum):
    """How a support node's RECOG was decided (stored as uint8)."""

    GATED = 0  # h < 0 whatever RECOG is (render-free upper bound below the band): never rendered, rho 0
    PREDICTED = 1  # RECOG predicted from rendered neighbours that agree on the sign of h
    RENDERED = 2  # rendered
    UNRESOLVED = 3  # still uncertain when the render budget ran out: rho 0 (outside)


@dataclass(kw_only=True)
class SupportScores:
    """Scores at the support nodes of the grid."""

    support_idx: np.ndarray  # [M, 6] int node indices
    fov: np.ndarray  # [M] geometric FOV (closed form, no occlusion: the runtime computes it at the pose)
    rho: np.ndarray  # [M] RECOG x visible: rendered, predicted from rendered neighbours, or 0 (never rendered)
    recog: np.ndarray  # [M] RECOG as rendered or predicted (0 where never rendered)
    m_low: np.ndarray  # [M] low-dimensional margin
    status: np.ndarray  # [M] uint8 NodeStatus values
    tau_gate: float  # the node-level tau that gating and refinement used
    verify_checked: int  # nodes rendered only to verify the gating
    verify_sign_changes: int  # of those, how many had h of another sign than stored
    renders: int  # views rendered for the grid (excluding calibration, verification and probes)
    verify_unsafe_sign_changes: int = 0  # of the changes, nodes stored inside (h >= 0) but truly outside
    verify_checked_predicted: int = 0  # verified nodes whose RECOG was predicted (the rest were gated)
    budget_reached: bool = False  # refinement stopped at max_renders with nodes still uncertain
    upper: np.ndarray | None = None  # [M] render-free upper bound of h at tau_gate, min(FOV - tau, kappa * m_low)
    final_renders: int = 0  # predicted nodes rendered at the end because they could be inside S

    def h(self, kappa: float, tau: float | None = None) -> np.ndarray:
        """h at the nodes (rho in place of RECOG x visible)."""
        return combine_h(self.fov, self.rho, self.m_low, self.tau_gate if tau is None else tau, kappa)


@dataclass(frozen=True, kw_only=True)
class NodeGeometry:
    """Where the grid nodes are and what the camera sees from them: the geometry :func:`score_support` needs."""

    node_xi: Callable[[np.ndarray], np.ndarray]
    """Node indices [N, 6] -> coordinates xi [N, 6]."""
    xi_to_cam: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
    """Coordinates [N, 6] -> (world_from_eef [N, 4, 4], world_from_cam [N, 4, 4])."""
    goal: np.ndarray
    """[3] goal position in the world frame (m)."""
    K: np.ndarray
    """[3, 3] camera intrinsics."""
    image_size: tuple[int, int]
    """(width, height) in pixels."""
    constraints: LowDimConstraints
    """The low-dimensional constraints of m_low."""
    camera: CameraModel | None = None
    """The camera's lens (``DemoDataset.camera``; its K and size are ``K`` and ``image_size``): FOV projects the
    goal through it. None: a pinhole."""


def score_poses(world_from_eef: np.ndarray, eef_from_cam: np.ndarray, goal: np.ndarray, K: np.ndarray,
                image_size: tuple[int, int], constraints: LowDimConstraints, scorer: ViewScorer | ViewPool,
                params: ScoreParams, cache: ChunkCache, progress: Callable[[int], None] | None = None, *,
                camera: CameraModel | None = None) -> PoseScores:
    """Score poses [N, 4, 4] directly: closed-form FOV and m_low, a render for RECOG and occlusion.

    ``camera``: the lens FOV projects through (its K and size are ``K``, ``image_size``); None: a pinhole.
    """
    W, H = image_size
    world_from_cam = world_from_eef @ eef_from_cam
    fov, _, z = fov_score(world_from_cam, goal, K, W, H, params.fov_sigma, camera=camera)
    recog, depth = score_views(scorer, world_from_cam, params.chunk_size, cache, progress)
    occluded = np.isfinite(depth) & (depth < z - params.occlusion_tol)
    return PoseScores(fov, ~occluded, recog, low_dim_margin(world_from_eef, goal, constraints))


def score_support(
    support_idx: np.ndarray,  # [M, 6]
    *,
    nodes: NodeGeometry,
    tau_gate: float,
    scorer: ViewScorer | ViewPool,
    params: ScoreParams,
    cache: ChunkCache,
    progress: Callable[[int], None] | None = None,
) -> SupportScores:
    """Score the support nodes with gating and adaptive refinement (see the module docstring).

    ``tau_gate`` is the node-level threshold (from the calib split's demo states) that decides gating and
    refinement; the final tau is calibrated afterwards on the interpolated grid (:mod:`pipeline.calibration`).
    ``nodes`` maps node indices to poses and holds the camera, goal and constraints.
    """
    W, H = nodes.image_size
    goal, K, constraints = nodes.goal, nodes.K, nodes.constraints
    p = params
    tau = tau_gate

    def rendered(world_from_cam: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        recog, depth = score_views(scorer, world_from_cam, p.chunk_size, cache, progress)
        occluded = np.isfinite(depth) & (depth < z - p.occlusion_tol)
        return recog, (~occluded).astype(np.float64)

    world_from_eef, world_from_cam = nodes.xi_to_cam(nodes.node_xi(support_idx))
    fov, _, z = fov_score(world_from_cam, goal, K, W, H, p.fov_sigma, camera=nodes.camera)
    m_low = low_dim_margin(world_from_eef, goal, constraints)
    M = len(support_idx)
    recog = np.zeros(M)
    visible = np.zeros(M)
    status = np.full(M, NodeStatus.GATED, np.uint8)
    upper = combine_h(fov, 1.0, m_low, tau, p.kappa)
    gated = upper >= -p.gate_band

    coarse = np.zeros(M, bool)
    coarse[np.flatnonzero(gated)[cover_nodes(support_idx[gated], p.coarse_radius)]] = True
    recog[coarse], visible[coarse] = rendered(world_from_cam[coarse], z[coarse])
    # Refine near the zero level set until every unrendered node's prediction is settled: its rendered
    # neighbours agree on the sign of h and the predicted h is not within the band of zero.
    rendered_mask = coarse.copy()
    budget_hit = False
    uncertain_left = np.zeros(M, bool)  # still uncertain, not rendered (budget)
    for _ in range(p.max_refine_rounds):
        todo = gated & ~rendered_mask
        if not todo.any():
            break
        known = rendered_mask
        h_known = combine_h(fov[known] * visible[known], recog[known], m_low[known], tau, p.kappa)
        pred, found, mixed = neighbour_fill(support_idx[known], recog[known], h_known, support_idx[todo],
                                            p.coarse_radius)
        vis_pred, _, _ = neighbour_fill(support_idx[known], visible[known], h_known, support_idx[todo],
                                        p.coarse_radius)
        vis_pred = (vis_pred >= 0.5).astype(np.float64)
        h_pred = combine_h(fov[todo] * vis_pred, pred, m_low[todo], tau, p.kappa)
        # Nodes whose h upper bound is negative are outside whatever RECOG is: they help predict their
        # neighbours (as part of the cover) but never need a render of their own.
        uncertain = ((np.abs(h_pred) < p.refine_band) | mixed | ~found) & (upper[todo] >= 0)
        t_idx = np.flatnonzero(todo)
        recog[t_idx], visible[t_idx] = pred, vis_pred
        new = t_idx[uncertain]
        budget = p.max_renders - int(rendered_mask.sum())
        uncertain_left[:] = False
        if len(new) > budget:
            # Closest to the zero level set first: unsupported and mixed-sign neighbourhoods count as zero.
            urgency = np.where(mixed[uncertain] | ~found[uncertain], 0.0, np.abs(h_pred[uncertain]))
            order = np.argsort(urgency, kind="stable")
            uncertain_left[new[order[max(budget, 0):]]] = True
            new = new[order[:max(budget, 0)]]
            budget_hit = True
        if len(new) == 0:
            break
        recog[new], visible[new] = rendered(world_from_cam[new], z[new])
        rendered_mask[new] = True
    keep = gated & ~rendered_mask
    status[keep] = NodeStatus.PREDICTED
    unresolved = keep & uncertain_left
    if p.unresolved == "outside":
        recog[unresolved] = 0.0  # h = min(-tau, kappa m_low) < 0: the budget never grows the safe set
        status[unresolved] = NodeStatus.UNRESOLVED
    refine = rendered_mask & ~coarse

    # A predicted node that could be inside S at any tau >= tau_min gets a render of its own (issue 14:
    # tau never rests on unseen views); past the budget it is classified outside.
    could_be_inside = (status == NodeStatus.PREDICTED) & (fov * visible * recog >= p.tau_min) & (m_low >= 0)
    final = np.flatnonzero(could_be_inside)
    budget = max(p.max_renders - int(rendered_mask.sum()), 0)
    if len(final) > budget:
        budget_hit = True
        recog[final[budget:]] = 0.0
        status[final[budget:]] = NodeStatus.UNRESOLVED
        final = final[:budget]
    if len(final):
        recog[final], visible[final] = rendered(world_from_cam[final], z[final])
        rendered_mask[final] = True
    status[rendered_mask] = NodeStatus.RENDERED
    rho = np.where(status == NodeStatus.GATED, 0.0, recog * visible)

    # Verify on a random subset of the nodes whose sign gating or prediction decided without a render.
    rng = np.random.default_rng(p.seed)
    pool_pred = np.flatnonzero(status == NodeStatus.PREDICTED)
    pool_gated = np.flatnonzero(status == NodeStatus.GATED)
    n_pred = min(len(pool_pred), p.n_verify - min(len(pool_gated), p.n_verify // 4))
    n_gated = min(len(pool_gated), p.n_verify - n_pred)
    check = np.concatenate([rng.choice(pool_pred, size=n_pred, replace=False),
                            rng.choice(pool_gated, size=n_gated, replace=False)]).astype(np.int64)
    changes = unsafe = 0
    if len(check):
        recog_v, vis_v = rendered(world_from_cam[check], z[check])
        h_true = combine_h(fov[check] * vis_v, recog_v, m_low[check], tau, p.kappa)
        h_stored = combine_h(fov[check], rho[check], m_low[check], tau, p.kappa)
        changes = int(np.sum((h_true >= 0) != (h_stored >= 0)))
        unsafe = int(np.sum((h_stored >= 0) & (h_true < 0)))
    log.info("support %d: gated in %d, coarse %d, refined %d, final %d, predicted %d, unresolved %d, verified %d "
             "(sign changes %d, unsafe %d)%s", M, int(gated.sum()), int(coarse.sum()), int(refine.sum()),
             len(final), int(np.sum(status == NodeStatus.PREDICTED)), int(np.sum(status == NodeStatus.UNRESOLVED)),
             len(check), changes, unsafe, "; render budget reached" if budget_hit else "")
    return SupportScores(support_idx=support_idx, fov=fov, rho=rho, recog=recog, m_low=m_low, status=status,
                         tau_gate=tau, verify_checked=int(len(check)), verify_sign_changes=changes,
                         renders=int(np.sum(status == NodeStatus.RENDERED)), verify_unsafe_sign_changes=unsafe,
                         verify_checked_predicted=n_pred, budget_reached=budget_hit, upper=upper,
                         final_renders=len(final))


@dataclass
class LatticeResolution:
    """How well the lattice resolves the safe set S = {h >= 0} on the support (score metrics).

    Refinement predicts a node only where its rendered axis neighbours agree on the sign of h, so every
    node with an axis neighbour of the other sign must be rendered whatever the prediction: when the set
    is only a node or two thick, almost every gated-in node is such a node and no refinement can save
    renders. ``render_reduction_bound`` is the most such a refinement can reach on this lattice.
    """

    boundary_nodes: int  # support nodes with an axis neighbour (on the support) of the other sign of h
    render_reduction_bound: float  # support / boundary nodes whose h upper bound is >= 0 (need a render)
    inside_at_support_edge: float  # fraction of inside nodes with an axis neighbour off the support (h_out)
    inside_thickness: tuple[float, ...]  # mean length, in nodes, of the runs of inside nodes along each axis

    def to_dict(self) -> dict:
        return {"boundary_nodes": self.boundary_nodes,
                "render_reduction_bound": round(self.render_reduction_bound, 2),
                "inside_at_support_edge": round(self.inside_at_support_edge, 4),
                "inside_thickness_nodes": [round(t, 2) for t in self.inside_thickness]}


def lattice_resolution(shape: tuple[int, ...], support_idx: np.ndarray, h: np.ndarray, upper: np.ndarray
                       ) -> LatticeResolution:
    """Boundary, thickness and support-edge statistics of S on the grid.

    ``support_idx`` [M, D] node indices, ``h`` [M] the stored h, ``upper`` [M] its render-free upper
    bound min(FOV - tau, kappa * m_low).
    """
    support_idx = np.asarray(support_idx, np.int64)
    on = np.zeros(shape, bool)
    on[tuple(support_idx.T)] = True
    pos = np.asarray(h) >= 0
    inside = np.zeros(shape, bool)
    inside[tuple(support_idx[pos].T)] = True
    boundary = np.zeros(len(support_idx), bool)
    at_edge = np.zeros(len(support_idx), bool)
    for a in range(len(shape)):
        for s in (-1, 1):
            n = support_idx.copy()
            n[:, a] += s
            ok = (n[:, a] >= 0) & (n[:, a] < shape[a])
            nb_on = np.zeros(len(n), bool)
            nb_on[ok] = on[tuple(n[ok].T)]
            nb_pos = np.zeros(len(n), bool)
            nb_pos[ok] = inside[tuple(n[ok].T)]
            boundary |= nb_on & (nb_pos != pos)
            at_edge |= ~nb_on
    # A run of inside nodes along axis a starts where a node is inside and its predecessor is not.
    thickness = []
    for a in range(len(shape)):
        prev = np.zeros_like(inside)
        src = [slice(None)] * len(shape)
        dst = [slice(None)] * len(shape)
        src[a], dst[a] = slice(0, -1), slice(1, None)
        prev[tuple(dst)] = inside[tuple(src)]
        starts = int(np.sum(inside & ~prev))
        thickness.append(float(inside.sum()) / starts if starts else 0.0)
    must_render = int(np.sum(boundary & (upper >= 0)))
    return LatticeResolution(int(boundary.sum()), len(support_idx) / max(must_render, 1),
                             float(at_edge[pos].mean()) if pos.any() else 0.0, tuple(thickness))


def recog_variation(scorer: ViewScorer, xi: np.ndarray, step: np.ndarray, fractions: np.ndarray,
                    xi_to_cam: Callable[[np.ndarray], np.ndarray], chunk: int = 64,
                    progress: Callable[[int], None] | None = None) -> np.ndarray:
    """|RECOG change| [D, F, N] when each node xi [N, D] moves by ``fractions`` [F] of the step along each axis.

    A probe of how smooth RECOG is at the scale of the lattice: where a fraction of a step already changes
    RECOG by much of the sign margin, the lattice is too coarse for prediction to replace renders.
    ``xi_to_cam`` maps coordinates [K, D] to camera poses [K, 4, 4].
    """
    D = xi.shape[1]
    moved = [xi]
    for a in range(D):
        for f in fractions:
            x = xi.copy()
            x[:, a] += f * step[a]
            moved.append(x)
    recog, _ = score_views(scorer, xi_to_cam(np.concatenate(moved)), chunk, ChunkCache(None, ""), progress)
    recog = recog.reshape(1 + D * len(fractions), len(xi))
    return np.abs(recog[1:] - recog[0]).reshape(D, len(fractions), len(xi))


def dense_rho(shape: tuple[int, ...], scores: SupportScores) -> tuple[np.ndarray, np.ndarray]:
    """(rho [n0..n5], support [n0..n5] bool): rho on the support nodes, 0 elsewhere."""
    rho = np.zeros(shape, np.float64)
    support = np.zeros(shape, bool)
    idx = tuple(scores.support_idx.T)
    rho[idx] = scores.rho
    support[idx] = True
    return rho, support


def dense_components(shape: tuple[int, ...], scores: SupportScores) -> dict[str, np.ndarray]:
    """The node components (fov, recog, m_low) as dense [n0..n5] arrays, 0 off the support (for inspection)."""
    out = {}
    for name in ("fov", "recog", "m_low"):
        a = np.zeros(shape, np.float32)
        a[tuple(scores.support_idx.T)] = getattr(scores, name)
        out[name] = a
    return out


def interpolate(grid: np.ndarray, lower: np.ndarray, step: np.ndarray, xi: np.ndarray, fill: float) -> np.ndarray:
    """Multilinear interpolation of a dense grid [n0..n5] at coordinates xi [K, 6]; ``fill`` off the grid."""
    from scipy.interpolate import RegularGridInterpolator

    axes = [lower[i] + step[i] * np.arange(grid.shape[i]) for i in range(grid.ndim)]
    return RegularGridInterpolator(axes, grid, bounds_error=False, fill_value=fill)(xi)


# --------------------------------------------------------------------------------------- the score artifact

SCORE_SCHEMA = "safeset.score"
SCORE_SCHEMA_VERSION = 2  # 2: the camera's lens model (model, D) beside K
SCORES_FILE, SCORE_META_FILE = "scores.npz", "score.json"
_SUPPORT_ARRAYS = ("fov", "rho", "recog", "m_low", "status")  # [M] each, beside support_idx
_SUPPORT_COUNTS = ("verify_checked", "verify_sign_changes", "renders", "verify_unsafe_sign_changes",
                   "verify_checked_predicted", "final_renders")


class ScoreArtifactError(SafesetInputError):
    """The score stage's output folder is unreadable, incomplete or of another schema (rerun the score stage)."""


@dataclass(kw_only=True)
class ScoredStates:
    """States scored directly (render + encoder at the pose itself), in grid coordinates."""

    xi: np.ndarray  # [N, 6] grid coordinates (p in m, phi in rad)
    s: np.ndarray  # [N] FOV * RECOG * visible
    m_low: np.ndarray  # [N] low-dimensional margin

    def h(self, tau: float, kappa: float) -> np.ndarray:
        """h [N] scored directly at the states: min(s - tau, kappa * m_low), s being FOV * RECOG * visible."""
        return combine_h(self.s, 1.0, self.m_low, tau, kappa)

    def select(self, mask: np.ndarray) -> ScoredStates:
        """The states where ``mask`` [N] (bool or indices) holds."""
        return ScoredStates(xi=self.xi[mask], s=self.s[mask], m_low=self.m_low[mask])


@dataclass(kw_only=True)
class ScoreArtifact:
    """The score stage's output (`artifacts/score/`): node scores, directly scored states and probes, and the
    calibration and geometry the grid stage writes into the safe set.

    Stored as ``scores.npz`` (arrays) and ``score.json`` (everything else), both carrying the schema name and
    version; :meth:`save` writes them into a folder, :meth:`load` reads them back with every field equal.
    """

    scores: SupportScores
    """The support nodes' scores (every field)."""
    lower: np.ndarray  # [6] coordinate of node 0 per axis
    step: np.ndarray  # [6] node spacing per axis
    shape: tuple[int, ...]  # the lattice's node counts per axis
    calib: ScoredStates
    """The calib split's demo states (they calibrate tau)."""
    test: ScoredStates
    """The test split's demo states (reported by the grid stage)."""
    probe: ScoredStates
    """Off-node probes: ``probe_split`` 0 calibrate the off-node margin, 1 measure fidelity."""
    probe_split: np.ndarray  # [P] uint8: 0 calib, 1 test
    train_xi: np.ndarray  # [T, 6] the train split's demo states
    test_episode_lengths: np.ndarray  # [E] frames per test episode
    goal_position: np.ndarray  # [3] (m, world frame)
    goal_source: str
    world_from_ref: np.ndarray  # [4, 4] the grid's reference frame (R_ref and the goal)
    reference_quat_xyzw: np.ndarray  # [4] R_ref as a unit quaternion
    eef_from_cam: np.ndarray  # [4, 4] the camera mount
    K: np.ndarray  # [3, 3] intrinsics
    width: int  # pixels
    height: int  # pixels
    fov_sigma: float
    dt: float  # median control period of the train demos (s)
    camera_model: str = "pinhole"  # the lens model FOV projected through (safeset.camera.CAMERA_MODELS)
    D: tuple[float, ...] = ()  # its distortion coefficients, OpenCV's order
    constraints: LowDimConstraints
    kappa: float
    tau: float  # calibrated threshold of S (direct h)
    margin: float  # off-node margin
    tau_grid: float  # tau + margin: the threshold the runtime uses on the grid
    boundary_band: float
    identity: dict[str, Any]  # input hashes and the encoder's identity
    train_episodes: list[str]
    calib_episodes: list[str]
    test_episodes: list[str]
    params: dict[str, Any]  # the score stage's config (JSON-able)

    @property
    def tau_gate(self) -> float:
        """The node-level tau that gating and refinement used."""
        return self.scores.tau_gate

    def camera(self) -> dict[str, Any]:
        """The safe set's camera attribute: K, width, height, eef_from_cam and the lens (model, D)."""
        return {"K": self.K.tolist(), "width": self.width, "height": self.height,
                "eef_from_cam": self.eef_from_cam.tolist(), "model": self.camera_model, "D": list(self.D)}

    @property
    def lens(self) -> CameraModel:
        """The camera (K, size and lens model) the scores were projected through."""
        return CameraModel(K=self.K, width=self.width, height=self.height, model=self.camera_model, D=self.D)

    def save(self, directory: str | Path) -> Path:
        """Write ``scores.npz`` and ``score.json`` into ``directory`` (created); returns it.

        A stage replacing its output writes into :func:`pipeline.io.atomic_folder`, so a failure keeps the old one.
        """
        from pipeline.io import write_json

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        sc = self.scores
        arrays: dict[str, np.ndarray] = {
            "schema": np.array(SCORE_SCHEMA), "schema_version": np.array(SCORE_SCHEMA_VERSION),
            "lower": self.lower, "step": self.step, "shape": np.array(self.shape),
            "support_idx": sc.support_idx.astype(np.int32), "fov": sc.fov, "rho": sc.rho, "recog": sc.recog,
            "m_low": sc.m_low, "status": np.asarray(sc.status, np.uint8),
        }
        for name, st in (("calib", self.calib), ("test", self.test), ("probe", self.probe)):
            arrays |= {f"{name}_xi": st.xi, f"{name}_s": st.s, f"{name}_m": st.m_low}
        arrays |= {"probe_split": self.probe_split, "train_xi": self.train_xi,
                   "test_episode_lengths": self.test_episode_lengths}
        if sc.upper is not None:
            arrays["upper"] = sc.upper
        np.savez_compressed(directory / SCORES_FILE, **arrays)
        write_json(directory / SCORE_META_FILE, {
            "schema": SCORE_SCHEMA, "schema_version": SCORE_SCHEMA_VERSION,
            "goal_position": self.goal_position, "goal_source": self.goal_source,
            "world_from_ref": self.world_from_ref, "reference_quat_xyzw": self.reference_quat_xyzw,
            "eef_from_cam": self.eef_from_cam, "camera": {"K": self.K, "width": self.width, "height": self.height,
                                                          "model": self.camera_model, "D": list(self.D)},
            "fov_sigma": self.fov_sigma, "dt": self.dt, "constraints": self.constraints.to_dict(),
            "kappa": self.kappa, "tau_gate": sc.tau_gate, "tau": self.tau, "margin": self.margin,
            "tau_grid": self.tau_grid, "boundary_band": self.boundary_band, "identity": self.identity,
            "train_episodes": self.train_episodes, "calib_episodes": self.calib_episodes,
            "test_episodes": self.test_episodes, "params": self.params,
            "support_scores": {**{k: getattr(sc, k) for k in _SUPPORT_COUNTS}, "budget_reached": sc.budget_reached},
        })
        return directory

    @classmethod
    def load(cls, directory: str | Path) -> ScoreArtifact:
        """Read a folder written by :meth:`save`.

        Raises:
            MissingInputError: a file is missing.
            ScoreArtifactError: a file is unreadable, lacks a key, has a bad shape or another schema version;
                the message names the file and key and says to rerun the score stage.
        """
        directory = Path(directory)
        npz, meta_file = directory / SCORES_FILE, directory / SCORE_META_FILE
        for f in (npz, meta_file):
            if not f.is_file():
                raise MissingInputError(f"{f} is missing: run the score stage (`dvc repro score`)")
        rerun = "rerun the score stage (`dvc repro score`)"
        try:
            meta = json.loads(meta_file.read_text())
        except (OSError, ValueError) as exc:
            raise ScoreArtifactError(f"file '{meta_file}' is unreadable ({exc}): {rerun}") from exc
        try:
            with np.load(npz, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:  # also a zip cut short
            raise ScoreArtifactError(f"file '{npz}' is unreadable ({exc}): {rerun}") from exc
        if not isinstance(meta, dict):
            raise ScoreArtifactError(f"file '{meta_file}' is not a JSON object: {rerun}")

        def _check_schema(f: Path, schema: Any, version: Any) -> None:
            if schema is None:
                raise ScoreArtifactError(f"file '{f}', key 'schema': missing (written by an older score stage): "
                                         f"{rerun}")
            if str(schema) != SCORE_SCHEMA:
                raise ScoreArtifactError(f"file '{f}', key 'schema': {str(schema)!r} is not {SCORE_SCHEMA!r}: {rerun}")
            if str(version) != str(SCORE_SCHEMA_VERSION):  # a 0-d array in the npz, an int in the JSON
                raise ScoreArtifactError(f"file '{f}', key 'schema_version': {version} is not "
                                         f"{SCORE_SCHEMA_VERSION}: {rerun}")

        _check_schema(npz, arrays.get("schema"), arrays.get("schema_version"))
        _check_schema(meta_file, meta.get("schema"), meta.get("schema_version"))

        def a(key: str) -> np.ndarray:
            if key not in arrays:
                raise ScoreArtifactError(f"file '{npz}' lacks key '{key}': {rerun}")
            return arrays[key]

        def m(*keys: str) -> Any:
            v = meta
            for i, k in enumerate(keys):
                if not isinstance(v, dict) or k not in v:
                    raise ScoreArtifactError(f"file '{meta_file}' lacks key '{'.'.join(keys[:i + 1])}': {rerun}")
                v = v[k]
            return v

        idx = a("support_idx").astype(np.int64)
        n = len(idx)
        for key in (*_SUPPORT_ARRAYS, *(("upper",) if "upper" in arrays else ())):
            if a(key).shape != (n,):
                raise ScoreArtifactError(f"file '{npz}', key '{key}': shape {a(key).shape}, expected ({n},) like "
                                         f"support_idx: {rerun}")
        scores = SupportScores(
            support_idx=idx, fov=a("fov"), rho=a("rho"), recog=a("recog"), m_low=a("m_low"),
            status=a("status").astype(np.uint8), tau_gate=float(m("tau_gate")),
            **{k: int(m("support_scores", k)) for k in _SUPPORT_COUNTS},
            budget_reached=bool(m("support_scores", "budget_reached")), upper=arrays.get("upper"))

        def states(name: str) -> ScoredStates:
            return ScoredStates(xi=a(f"{name}_xi"), s=a(f"{name}_s"), m_low=a(f"{name}_m"))

        try:
            constraints = LowDimConstraints(**m("constraints"))
        except TypeError as exc:
            raise ScoreArtifactError(f"file '{meta_file}', key 'constraints': {exc}: {rerun}") from exc
        for key in ("K", "width", "height", "model", "D"):  # the lens must be recorded too (raises naming the key)
            m("camera", key)
        try:
            CameraModel.from_dict(m("camera"), "camera")
        except ConfigError as exc:
            raise ScoreArtifactError(f"file '{meta_file}', key 'camera': {exc}: {rerun}") from exc
        return cls(
            scores=scores, lower=a("lower"), step=a("step"), shape=tuple(int(k) for k in a("shape")),
            calib=states("calib"), test=states("test"), probe=states("probe"), probe_split=a("probe_split"),
            train_xi=a("train_xi"), test_episode_lengths=a("test_episode_lengths"),
            goal_position=np.asarray(m("goal_position"), float), goal_source=str(m("goal_source")),
            world_from_ref=np.asarray(m("world_from_ref"), float),
            reference_quat_xyzw=np.asarray(m("reference_quat_xyzw"), float),
            eef_from_cam=np.asarray(m("eef_from_cam"), float), K=np.asarray(m("camera", "K"), float),
            width=int(m("camera", "width")), height=int(m("camera", "height")),
            camera_model=str(m("camera", "model")), D=tuple(float(d) for d in m("camera", "D")),
            fov_sigma=float(m("fov_sigma")), dt=float(m("dt")), constraints=constraints,
            kappa=float(m("kappa")), tau=float(m("tau")), margin=float(m("margin")),
            tau_grid=float(m("tau_grid")), boundary_band=float(m("boundary_band")), identity=dict(m("identity")),
            train_episodes=list(m("train_episodes")), calib_episodes=list(m("calib_episodes")),
            test_episodes=list(m("test_episodes")), params=dict(m("params")))
