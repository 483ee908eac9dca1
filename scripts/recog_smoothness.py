"""How much RECOG changes within one lattice step, at rendered nodes near the zero level set of h.

Renders each chosen node moved by fractions of the step along each grid axis and prints the median and
90th percentile of |RECOG change|. Where a quarter step already moves RECOG by a good part of the sign
margin, no prediction from neighbouring nodes can replace renders: the lattice is too coarse for the
safe set, and the score stage's `render_reduction_bound` says the same from the grid alone.

Usage (after `dvc repro score`): python scripts/recog_smoothness.py [--nodes 120] [--out probe.json]
The splat, encoder and alignment come from params.yaml's `score` section. About 25 renders per node.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline.alignment import resolve_eef_from_cam
from pipeline.candidates import xi_to_pose
from pipeline.demo_store import read_demo_store
from pipeline.goal import estimate_goal
from pipeline.scoring import NodeStatus, ScoreArtifact, combine_h, recog_variation
from stages.common import load_params, setup_logging
from stages.score import ScoreConfig, _set_threads, build_view_scorer

AXES = ("x", "y", "z", "phi_x", "phi_y", "phi_z")


@dataclass
class ProbeConfig:
    """Probe the smoothness of RECOG on the score stage's lattice."""

    scores: Path = Path("artifacts/score")
    """The score stage's output folder (nodes, their h and the lattice)."""
    nodes: int = 120
    """Rendered nodes to probe, drawn among those with |h| < band."""
    band: float = 0.1
    """Probe nodes whose h is this close to zero (the ones refinement has to decide)."""
    fractions: tuple[float, ...] = (0.125, 0.25, 0.5, 1.0)
    """Offsets along each axis, as fractions of the lattice step."""
    seed: int = 0
    """Seed of the node draw."""
    out: Path | None = None
    """Also write the table as JSON here."""


def run(cfg: ProbeConfig, score_cfg: ScoreConfig) -> dict:
    art = ScoreArtifact.load(cfg.scores)
    sc = art.scores
    h = combine_h(sc.fov, sc.recog, sc.m_low, art.tau_gate, art.kappa)  # at the tau that refinement decided on
    pool = np.flatnonzero((sc.status == NodeStatus.RENDERED) & (np.abs(h) < cfg.band))
    if len(pool) == 0:
        raise ValueError(f"{cfg.scores}: no rendered node has |h| < {cfg.band}")
    pick = np.random.default_rng(cfg.seed).choice(pool, size=min(cfg.nodes, len(pool)), replace=False)
    xi = art.lower + sc.support_idx[pick] * art.step

    ds = read_demo_store(score_cfg.demos)
    goal = estimate_goal(ds)
    eef_from_cam = resolve_eef_from_cam(score_cfg.alignment, ds.eef_from_cam, demos=score_cfg.demos).eef_from_cam
    _set_threads(score_cfg.threads)
    scorer, _ = build_view_scorer(score_cfg, ds.K, ds.image_size, goal.position, ds.camera)
    fr = np.asarray(cfg.fractions, float)
    with tqdm(total=len(xi) * (1 + 6 * len(fr)), desc="probe renders", unit="view") as bar:
        d = recog_variation(scorer, xi, art.step, fr, lambda x: xi_to_pose(x, goal.R_ref) @ eef_from_cam,
                            score_cfg.scoring.chunk_size, bar.update)
    table = {AXES[a]: {f"{f:g}": {"median": round(float(np.median(d[a, i])), 4),
                                  "q90": round(float(np.quantile(d[a, i], 0.9)), 4)}
                       for i, f in enumerate(fr)} for a in range(6)}
    result = {"nodes": len(xi), "band": cfg.band, "step": art.step.tolist(), "abs_recog_change": table}
    print(f"|RECOG change| (median / q90) at {len(xi)} nodes with |h| < {cfg.band}, by fraction of the step")
    print("axis   " + "".join(f"{f:>16g}" for f in fr))
    for name, row in table.items():
        print(f"{name:<7}" + "".join(f"{c['median']:>9.3f} / {c['q90']:.3f}" for c in row.values()))
    if cfg.out:
        cfg.out.write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    import tyro

    setup_logging()
    run(tyro.cli(ProbeConfig, description=__doc__.splitlines()[0]), load_params(ScoreConfig, "score"))
