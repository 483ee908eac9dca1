"""Does rendering every cell corner fix the grid's off-node error? (issue 14; the answer measured: no, it is a bias)

Renders every corner, not yet rendered, of the lattice cells that the score stage's probes and calib/test
demo states fall in (gated, predicted and off-support nodes alike), then replays the score stage's own
calibration (``pipeline.calibration.calibrate`` on the calib probes and calib demo states, same seeds and
split) with the stored rho and with every corner rendered, and reports for both the test-probe fidelity and
test coverage, plus the bias of multilinear, simplex (Kuhn) and nearest-node interpolation of rho against the
directly scored rho at the probes.

Usage (after `dvc repro score`): python scripts/corner_bias.py [--out corner_bias.json]
About 11 000 renders on the embedded default (about 6 min on one core); the
renders are cached in score.cache_dir under their own key. The splat, encoder and alignment come from
params.yaml's `score` section.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.alignment import resolve_eef_from_cam
from pipeline.calibration import CalibrationError, GridTerms, artifact_grid_terms, calibrate, fidelity
from pipeline.candidates import xi_to_pose
from pipeline.demo_store import read_demo_store
from pipeline.goal import estimate_goal
from pipeline.scoring import ChunkCache, NodeStatus, PoseScores, ScoreArtifact, interpolate, score_poses
from stages.common import load_params, setup_logging
from stages.score import ScoreConfig, _set_threads, build_view_scorer

CORNERS = np.array(np.meshgrid(*[[0, 1]] * 6, indexing="ij")).reshape(6, -1).T  # [64, 6]


@dataclass
class CornerConfig:
    """Render every corner of the probes' cells and replay the calibration."""

    scores: Path = Path("artifacts/score")
    """The score stage's output folder (lattice, node statuses, probes, demo states)."""
    out: Path | None = None
    """Also write the result as JSON here."""


def _cell(xi: np.ndarray, lower: np.ndarray, step: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    return np.clip(np.floor((xi - lower) / step).astype(int), 0, np.array(shape) - 2)


def simplex_interpolate(rho: np.ndarray, lower: np.ndarray, step: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """Piecewise-linear interpolation on the Kuhn triangulation of the cells (7 of the 64 corners)."""
    u = (xi - lower) / step
    c = _cell(xi, lower, step, rho.shape)
    t = u - c
    order = np.argsort(-t, axis=1)
    ts = np.take_along_axis(t, order, 1)
    vertex, values = c.copy(), [rho[tuple(c.T)]]
    for k in range(6):
        vertex = vertex.copy()
        vertex[np.arange(len(xi)), order[:, k]] += 1
        values.append(rho[tuple(vertex.T)])
    w = np.concatenate([1 - ts[:, :1], ts[:, :-1] - ts[:, 1:], ts[:, -1:]], 1)
    return (w * np.stack(values, 1)).sum(1)


def _bias(pred: np.ndarray, truth: np.ndarray) -> dict:
    e = pred - truth
    return {"median_error": round(float(np.median(e)), 4), "median_abs_error": round(float(np.median(np.abs(e))), 4),
            "q90_abs_error": round(float(np.quantile(np.abs(e), 0.9)), 4)}


def run(cfg: CornerConfig, score_cfg: ScoreConfig) -> dict:
    art = ScoreArtifact.load(cfg.scores)
    p = score_cfg.scoring
    shape, lower, step = tuple(art.shape), art.lower, art.step
    rho = np.zeros(shape)
    status = np.full(shape, 255, np.uint8)  # 255: off the support
    rho[tuple(art.scores.support_idx.T)] = art.scores.rho
    status[tuple(art.scores.support_idx.T)] = art.scores.status

    cells = np.concatenate([_cell(x, lower, step, shape) for x in (art.probe.xi, art.calib.xi, art.test.xi)])
    corners = np.unique((cells[:, None, :] + CORNERS[None]).reshape(-1, 6), axis=0)
    todo = corners[status[tuple(corners.T)] != NodeStatus.RENDERED]
    kinds = {"gated": NodeStatus.GATED, "predicted": NodeStatus.PREDICTED, "unresolved": NodeStatus.UNRESOLVED,
             "off_support": 255}
    counts = {k: int(np.sum(status[tuple(todo.T)] == v)) for k, v in kinds.items()}
    print(f"{len(corners)} corners of the probe and demo cells; rendering the {len(todo)} not rendered: {counts}")

    _set_threads(score_cfg.threads)
    ds = read_demo_store(score_cfg.demos)
    eef_from_cam = resolve_eef_from_cam(score_cfg.alignment, ds.eef_from_cam, demos=score_cfg.demos).eef_from_cam
    goal = estimate_goal(ds, list(ds.train))
    scorer, identity = build_view_scorer(score_cfg, ds.K, ds.image_size, goal.position, ds.camera)
    cache = ChunkCache(score_cfg.cache_dir, json.dumps({**identity, "script": "corner_bias"}, sort_keys=True))
    R_ref = art.world_from_ref[:3, :3]
    direct = score_poses(xi_to_pose(lower + todo * step, R_ref), eef_from_cam, goal.position, ds.K, ds.image_size,
                         art.constraints, scorer, p, cache, camera=ds.camera)
    full = rho.copy()
    full[tuple(todo.T)] = direct.recog * direct.visible

    def subset(t: GridTerms | PoseScores, m: np.ndarray):
        return type(t)(**{k: v[m] for k, v in t.__dict__.items()})

    probe = PoseScores(art.probe.s, np.ones_like(art.probe.s), np.ones_like(art.probe.s), art.probe.m_low)
    is_cal = art.probe_split == 0
    result: dict = {"corners": int(len(corners)), "rendered_now": int(len(todo)), "not_rendered_before": counts,
                    "probe_cells_all_rendered_before": round(float(np.mean(
                        (status[tuple((_cell(art.probe.xi, lower, step, shape)[:, None] + CORNERS[None])
                                      .transpose(2, 0, 1))] == NodeStatus.RENDERED).all(1))), 4)}
    for name, r in (("stored", rho), ("every_corner_rendered", full)):
        tp = artifact_grid_terms(art, r, art.probe.xi)
        seen = tp.fov > 0.3  # rho = s / FOV is ill-conditioned where the goal is barely in view
        rho_direct = art.probe.s[seen] / tp.fov[seen]
        nearest = np.clip(np.round((art.probe.xi - lower) / step).astype(int), 0, np.array(shape) - 1)
        out: dict = {"rho_bias": {
            "multilinear": _bias(interpolate(r, lower, step, art.probe.xi, 0.0)[seen], rho_direct),
            "simplex": _bias(simplex_interpolate(r, lower, step, art.probe.xi)[seen], rho_direct),
            "nearest_node": _bias(r[tuple(nearest.T)][seen], rho_direct)}}
        result[name] = out
        try:
            cal = calibrate(artifact_grid_terms(art, r, art.calib.xi), subset(tp, is_cal), subset(probe, is_cal), p)
        except CalibrationError as e:  # the score stage would stop here: report it and go on
            out["calibration_error"] = str(e)
            continue
        h_grid = tp.h(cal.tau_grid, p.kappa)[~is_cal]
        test = fidelity(h_grid, probe.h(cal.tau, p.kappa)[~is_cal], p.boundary_band)
        alike = fidelity(h_grid, probe.h(cal.tau_grid, p.kappa)[~is_cal], p.boundary_band)
        out.update({
            "tau": round(cal.tau, 4), "margin": round(cal.margin, 4),
            "calib_demo_inside": round(cal.calib_demo_inside, 4),
            "test_demo_inside": round(float(np.mean(artifact_grid_terms(art, r, art.test.xi).h(cal.tau_grid, p.kappa) >= 0)), 4),
            "test_probes": test,
            "boundary_sign_agreement_at_tau_grid": alike["boundary_sign_agreement"]})
    print(json.dumps(result, indent=1))
    if cfg.out:
        cfg.out.write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    import tyro

    setup_logging()
    run(tyro.cli(CornerConfig, description=__doc__.splitlines()[0]), load_params(ScoreConfig, "score"))
