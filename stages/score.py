"""Stage `score`: sample candidate poses around the demos and score the grid nodes they support.

FOV (goal projection, occlusion from the splat's first surface toward the goal), RECOG (splat render ->
frozen policy encoder -> calibrated recognizability) and the low-dimensional margins. Candidates come from the train split; the
node-level tau (gating) from direct renders at the calib split's demo states; then probes off the nodes
calibrate tau and the off-node margin against the h the runtime evaluates (:mod:`pipeline.calibration`),
and the test split's states and probes are scored for the grid stage's report. Renders only where the
sign of h is not already known (gating), refines near the zero level set, and verifies on a random
subset that this changed no sign. Resumable: finished chunks of views are cached under `cache_dir` and
reused by a restarted run. `backend: ray` scores the chunks of views on Ray worker actors (a local cluster,
or the one at `ray.address`), with the same results as `local`.
"""

from __future__ import annotations

import json
import logging
import time
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm import tqdm

from pipeline.alignment import resolve_eef_from_cam
from pipeline.calibration import CalibrationError, GridTerms, calibrate, grid_terms, probe_shortfall, sample_probes
from pipeline.candidates import (
    CandidateConfig,
    LatticeConfig,
    generate_candidates,
    grid_axes,
    node_xi,
    pose_to_xi,
    support_mask,
    xi_to_pose,
)
from pipeline.demo_store import DemoDataset, read_demo_store
from pipeline.goal import Goal, estimate_goal
from pipeline.io import atomic_folder, hash_path, to_jsonable, write_json
from pipeline.parallel import BACKENDS, ExecBackend, RayOptions, ray_session
from pipeline.scoring import (
    ChunkCache,
    LowDimConfig,
    NodeGeometry,
    NodeStatus,
    PoseScores,
    ScoreArtifact,
    ScoredStates,
    ScoreParams,
    ViewPool,
    ViewScorer,
    calibrate_tau,
    dense_rho,
    fit_low_dim,
    lattice_resolution,
    score_poses,
    score_support,
)
from safeset.conventions import matrix_to_quat
from safeset.errors import ConfigError, MissingInputError
from stages.common import main

if TYPE_CHECKING:
    from pipeline.views import ViewScorerSpec
    from safeset.camera import CameraModel

log = logging.getLogger("safeset.score")


@dataclass
class ScoreConfig:
    """Score candidate poses into `artifacts/score/`."""

    demos: Path = Path("artifacts/demos.zarr")
    """The demo store."""
    alignment: Path = Path("artifacts/sfm/alignment.json")
    """The sfm stage's alignment (its `eef_from_cam` is used when the demo store's is unknown)."""
    splat: Path = Path("artifacts/splat/splat.ply")
    """The Gaussian splat in the robot frame (the view synthesizer)."""
    recog: Path = Path("artifacts/embed/recog.npz")
    """The embed stage's RECOG statistics (they name the frozen encoder)."""
    threads: int = 1
    """Torch CPU threads for rendering and encoding (0 = torch's default); one is fastest on a shared CPU."""
    out_dir: Path = Path("artifacts/score")
    """Where scores.npz, score.json and metrics.json go."""
    cache_dir: Path = Path("artifacts/score_cache")
    """Finished chunks of views, so a killed run restarts where it stopped. Content-addressed (the inputs'
    hashes and the chunk's poses name each file), so one folder can serve several workspaces: give an absolute
    path to share it between DVC experiments. A cache, not a DVC output."""
    candidates: CandidateConfig = field(default_factory=CandidateConfig)
    """Candidate sampling around the demo poses."""
    lattice: LatticeConfig = field(default_factory=LatticeConfig)
    """Steps and margins of the 6-D grid."""
    low_dim: LowDimConfig = field(default_factory=LowDimConfig)
    """Low-dimensional constraints."""
    scoring: ScoreParams = field(default_factory=ScoreParams)
    """FOV, h, tau calibration, gating and refinement."""
    backend: ExecBackend = "local"
    """Where chunks of views (scoring.chunk_size each) are rendered and embedded: "local" (this process) or
    "ray" (worker actors that load the splat and the encoder once); both give the same scores."""
    ray: RayOptions = field(default_factory=RayOptions)
    """The Ray cluster and its workers, for backend "ray"."""

    def __post_init__(self) -> None:
        for name in ("demos", "alignment", "splat", "recog", "out_dir", "cache_dir"):
            setattr(self, name, Path(getattr(self, name)))
        if self.backend not in BACKENDS:
            raise ConfigError(f"score.backend must be one of {list(BACKENDS)}, got {self.backend!r}")


# Where the views are scored, not what is computed: kept out of the artifact's params, so a ray run and a
# local run ship the same bytes.
EXECUTION_KEYS = ("backend", "ray")


def _set_threads(n: int) -> None:
    if n > 0:
        import torch

        torch.set_num_threads(n)


def build_view_scorer(cfg: ScoreConfig, K: np.ndarray, size: tuple[int, int], goal: np.ndarray,
                      camera: CameraModel | None = None) -> tuple[ViewScorer, dict]:
    """Splat renderer + frozen encoder + calibrated RECOG, and their identities for provenance: the scorer
    that :func:`view_scorer_spec`'s spec builds on each Ray worker, built here. ``camera``: the policy camera's
    lens (the demo store's ``ds.camera``; K and size ``K``, ``size``): the splat is rendered through it
    (:func:`pipeline.views.through_lens`) when it is not a pinhole."""
    scorer, encoder = _spec(cfg, K, size, goal, camera).load()
    return scorer, _identity(cfg, encoder)


def view_scorer_spec(cfg: ScoreConfig, K: np.ndarray, size: tuple[int, int], goal: np.ndarray,
                     camera: CameraModel | None = None) -> tuple[ViewScorerSpec, dict]:
    """What each Ray worker builds :func:`build_view_scorer`'s scorer from (the lens included), and the same
    identity (the encoder's weights are checked here, before any worker starts)."""
    from pipeline.recog import load_recog

    spec = _spec(cfg, K, size, goal, camera)
    return spec, _identity(cfg, load_recog(cfg.recog).load_encoder())


def _spec(cfg: ScoreConfig, K: np.ndarray, size: tuple[int, int], goal: np.ndarray,
          camera: CameraModel | None = None) -> ViewScorerSpec:
    from pipeline.views import ViewScorerSpec

    if not cfg.splat.exists():
        raise MissingInputError(f"{cfg.splat} is missing: run `dvc repro splat`")
    lens = None if camera is None or camera.is_pinhole else camera  # a pinhole's spec is as it always was
    return ViewScorerSpec(splat=str(cfg.splat), recog=str(cfg.recog), K=np.asarray(K, float), width=int(size[0]),
                          height=int(size[1]), goal=np.asarray(goal, float), threads=cfg.threads,
                          workdir=str(Path.cwd()), camera=lens)


OCCLUSION_DEPTH = "surface"
"""What the splat scorer's goal depth is (part of the view cache's key): the first surface toward the goal
(``SplatRenderer.depth_toward``). Views cached with another meaning are scored again."""


def _identity(cfg: ScoreConfig, encoder: Any) -> dict:
    return {"encoder_id": encoder.encoder_id, "encoder_hash": encoder.weights_hash,
            "splat_hash": hash_path(cfg.splat), "recog_hash": hash_path(cfg.recog),
            "occlusion_depth": OCCLUSION_DEPTH}


def _direct(poses: np.ndarray, eef_from_cam: np.ndarray, goal: np.ndarray, ds: Any, constraints: Any,
            scorer: ViewScorer | ViewPool, cfg: ScoreConfig, cache: ChunkCache, bar: Any) -> PoseScores:
    return score_poses(poses, eef_from_cam, goal, ds.K, ds.image_size, constraints, scorer, cfg.scoring, cache,
                       bar.update, camera=ds.camera)


def _diagnose(calib: PoseScores, tau: float, p: ScoreParams) -> str:
    """Why the calib demo states fall outside S (for the calibration's error), and what to change where the
    splat's geometry is what keeps them out."""
    msg = calib.explain(tau, "calib demo states")
    occluded = 1.0 - float(np.mean(calib.visible))
    if occluded > 1.0 - p.inside_fraction:
        msg += (f". The splat puts a surface in front of the goal at {100 * occluded:.1f}% of the demo states, from "
                "which the demo frames saw it: its geometry is poor there (floaters; see the splat metrics). Train "
                "the splat longer, or, where nothing in the scene can hide the goal from the camera, set "
                "score.scoring.occlusion_tol: .inf")
    return msg


def run(cfg: ScoreConfig, scorer: ViewScorer | None = None, identity: dict | None = None) -> Path:
    """Score the support of the grid spanned by candidates around the training demos, then calibrate tau and
    the off-node margin on the calib split (and probes) against the h the runtime evaluates.

    ``scorer`` replaces the splat + encoder view scorer (tests pass an analytic or ground-truth one); with
    backend "ray" it is pickled (cloudpickle: closures over arrays are fine) and shipped to every worker.
    """
    t0 = time.perf_counter()
    ds = read_demo_store(cfg.demos)
    eef_from_cam = resolve_eef_from_cam(cfg.alignment, ds.eef_from_cam, demos=cfg.demos).eef_from_cam
    goal = estimate_goal(ds, list(ds.train))
    with ExitStack() as stack:
        views: ViewScorer | ViewPool
        if cfg.backend == "ray":
            from pipeline.views import RayViewPool

            work: Any = scorer
            if scorer is None:
                work, identity = view_scorer_spec(cfg, ds.K, ds.image_size, goal.position, ds.camera)
            ray = stack.enter_context(ray_session(cfg.ray, "score.ray"))
            views = stack.enter_context(RayViewPool(ray, work, cfg.ray, "score.ray"))
        elif scorer is None:
            _set_threads(cfg.threads)
            views, identity = build_view_scorer(cfg, ds.K, ds.image_size, goal.position, ds.camera)
        else:
            views = scorer
        return _score(cfg, ds, eef_from_cam, goal, views, identity, t0)


def _score(cfg: ScoreConfig, ds: DemoDataset, eef_from_cam: np.ndarray, goal: Goal, scorer: ViewScorer | ViewPool,
           identity: dict | None, t0: float) -> Path:
    p = cfg.scoring
    identity = dict(identity or {})
    identity["demos_hash"] = ds.source.get("content_hash", "")

    def poses_of(names: list[str]) -> np.ndarray:
        return np.concatenate([ds.episode(n).world_from_eef for n in names])

    train_poses, calib_poses, test_poses = poses_of(ds.train), poses_of(ds.calib), poses_of(ds.test)
    constraints = fit_low_dim(train_poses, goal.position, cfg.low_dim)
    # Candidates around the training demos only: the calib and test states are checked against what the
    # training demos alone support (DESIGN.md correction 9).
    seeds = np.concatenate([ds.episode(n).world_from_eef[:: cfg.candidates.demo_stride] for n in ds.train])
    cands = generate_candidates(seeds, goal.position, cfg.candidates)
    xi = pose_to_xi(cands, goal.R_ref)
    axes = grid_axes(xi, cfg.lattice)
    support = support_mask(xi, axes, cfg.lattice.support_dilation)
    idx = np.argwhere(support)
    lower, step = np.array(axes.lower), np.array(axes.step)
    log.info("%d candidates span a %s grid (%d nodes); %d support nodes", len(cands), axes.shape, axes.n_nodes,
             len(idx))

    def xi_to_cam(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        T = xi_to_pose(x, goal.R_ref)
        return T, T @ eef_from_cam

    # The lens joins the key only when it distorts, so a pinhole's cached views stay valid.
    lens = {} if ds.camera.is_pinhole else {"camera": ds.camera.to_dict()}
    cache = ChunkCache(cfg.cache_dir, json.dumps({**identity, "K": ds.K.tolist(), "size": list(ds.image_size),
                                                   "eef_from_cam": eef_from_cam.tolist(), **lens}, sort_keys=True))
    t_render = time.perf_counter()
    with tqdm(desc="views", unit="view") as bar:
        # The node-level tau (gating and refinement) from direct renders at the calib split's demo states.
        calib = _direct(calib_poses, eef_from_cam, goal.position, ds, constraints, scorer, cfg, cache, bar)
        tau_gate = calibrate_tau(calib.s, p.inside_fraction, p.tau_min)
        log.info("direct scoring: %s", calib.explain(tau_gate, "calib demo states"))
        nodes = NodeGeometry(node_xi=lambda i: node_xi(i, axes), xi_to_cam=xi_to_cam, goal=goal.position, K=ds.K,
                             image_size=ds.image_size, constraints=constraints, camera=ds.camera)
        scores = score_support(idx, nodes=nodes, tau_gate=tau_gate, scorer=scorer, params=p, cache=cache,
                               progress=bar.update)
        rho, _ = dense_rho(axes.shape, scores)

        def terms(x: np.ndarray) -> GridTerms:
            return grid_terms(rho, lower, step, x, xi_to_pose(x, goal.R_ref), eef_from_cam, goal.position, ds.K,
                              ds.image_size, p.fov_sigma, constraints, camera=ds.camera)

        # Off-node probes, uniform in the cells near S; half calibrate the margin, half are kept for the report.
        # They must cover the shipped set (tau_grid >= tau_probe - band); if the calibration ends lower, they
        # are drawn again there (at most 3 rounds).
        rng = np.random.default_rng(p.seed)
        calib_xi = pose_to_xi(calib_poses, goal.R_ref)
        calib_terms = terms(calib_xi)
        tau_probe, probe_renders = tau_gate, 0
        for _ in range(3):
            probe_xi = sample_probes(rng, rho, lower, step, p.n_probes,
                                     lambda x, t=tau_probe: terms(x).h(t, p.kappa), -p.probe_band,
                                     tau_probe - p.probe_band)
            probe = _direct(xi_to_pose(probe_xi, goal.R_ref), eef_from_cam, goal.position, ds, constraints, scorer,
                            cfg, cache, bar)
            probe_renders += len(probe_xi)
            probe_split = (rng.permutation(len(probe_xi)) % 2).astype(np.uint8)  # 0 calib, 1 test
            is_cal = probe_split == 0
            try:
                cal = calibrate(calib_terms, _subset(terms(probe_xi), is_cal), _subset(probe, is_cal), p)
            except CalibrationError as e:
                raise CalibrationError(f"{e}. Direct scoring, {_diagnose(calib, tau_gate, p)}") from None
            if cal.tau_grid >= tau_probe - p.probe_band - 1e-9:
                break
            log.info("tau_grid %.3f is below the probes' cover (%.3f - %.2f): drawing probes again there",
                     cal.tau_grid, tau_probe, p.probe_band)
            tau_probe = cal.tau_grid
        else:
            raise CalibrationError(f"the off-node probes do not cover the shipped set after 3 rounds (tau_grid "
                                   f"{cal.tau_grid:.3f} < {tau_probe:.3f} - {p.probe_band}): raise "
                                   "score.scoring.probe_band")
        test = _direct(test_poses, eef_from_cam, goal.position, ds, constraints, scorer, cfg, cache, bar)
        views = bar.n
    render_s = time.perf_counter() - t_render
    log.info("tau %.4f (node-level %.4f) + off-node margin %.4f = %.4f on the grid: %.1f%% of the calib demo "
             "states inside; %d of %d calib probes inside the grid are truly outside", cal.tau, tau_gate,
             cal.margin, cal.tau_grid, 100 * cal.calib_demo_inside, cal.calib_false_inside, cal.calib_probes_inside)
    if (shortfall := probe_shortfall(cal, p.false_inside_target)) is not None:
        log.warning("%s", shortfall)
    res = lattice_resolution(axes.shape, scores.support_idx, scores.h(p.kappa, cal.tau_grid), scores.upper)
    log.info("the safe set is %s nodes thick along (x, y, z, phi_x, phi_y, phi_z); %d support nodes lie next "
             "to its zero level set (refinement can reach at most %.1fx fewer renders); %.0f%% of its nodes "
             "border the support's edge", ", ".join(f"{t:.1f}" for t in res.inside_thickness),
             res.boundary_nodes, res.render_reduction_bound, 100 * res.inside_at_support_edge)
    if 0 < min(res.inside_thickness) < 3:
        log.warning("the lattice barely resolves the safe set (%.1f nodes thick along axis %d): smaller "
                    "lattice.pos_step / rot_step_deg resolve it better, at more renders",
                    min(res.inside_thickness), int(np.argmin(res.inside_thickness)))
    dts = np.concatenate([np.diff(ds.episode(n).timestamps) for n in ds.train])

    art = ScoreArtifact(
        scores=scores, lower=lower, step=step, shape=tuple(axes.shape),
        calib=ScoredStates(xi=calib_xi, s=calib.s, m_low=calib.m_low),
        test=ScoredStates(xi=pose_to_xi(test_poses, goal.R_ref), s=test.s, m_low=test.m_low),
        probe=ScoredStates(xi=probe_xi, s=probe.s, m_low=probe.m_low), probe_split=probe_split,
        train_xi=pose_to_xi(train_poses, goal.R_ref),
        test_episode_lengths=np.array([ds.episode(n).length for n in ds.test]),
        goal_position=goal.position, goal_source=goal.source, world_from_ref=goal.world_from_ref,
        reference_quat_xyzw=matrix_to_quat(goal.R_ref), eef_from_cam=eef_from_cam, K=np.asarray(ds.K, float),
        width=int(ds.image_size[0]), height=int(ds.image_size[1]), camera_model=ds.camera.model, D=ds.camera.D,
        fov_sigma=p.fov_sigma, dt=float(np.median(dts)),
        constraints=constraints, kappa=p.kappa, tau=cal.tau, margin=cal.margin, tau_grid=cal.tau_grid,
        boundary_band=p.boundary_band, identity=identity, train_episodes=list(ds.train),
        calib_episodes=list(ds.calib), test_episodes=list(ds.test),
        params=to_jsonable({k: v for k, v in asdict(cfg).items() if k not in EXECUTION_KEYS}))
    with atomic_folder(cfg.out_dir) as tmp:
        art.save(tmp)
        write_json(tmp / "metrics.json", {
            "candidates": len(cands),
            "grid_nodes": axes.n_nodes,
            "support_nodes": len(idx),
            "renders": scores.renders,
            "render_reduction": round(len(idx) / max(scores.renders, 1), 2),
            "gated_out": int(np.sum(scores.status == NodeStatus.GATED)),
            "predicted": int(np.sum(scores.status == NodeStatus.PREDICTED)),
            "unresolved_outside": int(np.sum(scores.status == NodeStatus.UNRESOLVED)),
            "final_renders": scores.final_renders,
            "render_budget_reached": scores.budget_reached,
            **res.to_dict(),
            "verify_checked": scores.verify_checked,
            "verify_checked_predicted": scores.verify_checked_predicted,
            "verify_sign_changes": scores.verify_sign_changes,
            "verify_unsafe_sign_changes": scores.verify_unsafe_sign_changes,
            "tau_gate": round(tau_gate, 4),
            "calib_direct_terms": {k: round(v, 4) for k, v in calib.breakdown(tau_gate).items()},
            "tau": round(cal.tau, 4),
            "offnode_margin": round(cal.margin, 4),
            "tau_grid": round(cal.tau_grid, 4),
            "calib_demo_inside_fraction": round(cal.calib_demo_inside, 4),
            "calib_probes_inside": cal.calib_probes_inside,
            "calib_probes_false_inside": cal.calib_false_inside,
            "probe_renders": probe_renders,
            "probe_tau": round(tau_probe, 4),
            "views_scored": views,
            "views_from_cache": cache.hit_views,
            # Only views rendered in this run count: a resumed run reads the rest from the cache.
            "renders_per_s": round((views - cache.hit_views) / max(render_s, 1e-9), 2)
            if views > cache.hit_views else None,
            "wall_time_s": round(time.perf_counter() - t0, 2),
        })
    log.info("scored %d support nodes with %d renders (%.1fx fewer); %d/%d verification sign changes (%d unsafe)",
             len(idx), scores.renders, len(idx) / max(scores.renders, 1), scores.verify_sign_changes,
             scores.verify_checked, scores.verify_unsafe_sign_changes)
    return cfg.out_dir


def _subset(x: Any, mask: np.ndarray) -> Any:
    """A GridTerms or PoseScores restricted to ``mask``."""
    return type(x)(**{k: v[mask] for k, v in vars(x).items()})


if __name__ == "__main__":
    main(run, ScoreConfig, "score", __doc__.splitlines()[0])
