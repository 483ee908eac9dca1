"""How well any interpolation from the lattice's nodes can stand for the directly scored RECOG inside a cell.

Issue 14's boundary targets need the grid's h within a few hundredths of the direct h near the zero level
set. This measures the floor that the lattice sets, from renders alone, without the grid's gating:

- ``segments``: D^2 at 11 points along random segments one lattice step long (on their longest axis)
  through probes near the boundary; it reports how well linear interpolation of RECOG between the ends
  matches RECOG in the middle, with nodes one step apart and with nodes half a step apart.
- ``cells``: every one of the 64 corners of the probe's cell rendered, and RECOG at the probe and at random
  points of the cell compared with multilinear interpolation of rho, D^2, log D^2 and the whitened
  embedding.

Usage (after `dvc repro score`): python scripts/cell_interpolation.py [--n-segments 40] [--n-cells 40]
About 11 renders per segment and 70 per cell; the splat, encoder and alignment come from params.yaml's
`score` section.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.alignment import resolve_eef_from_cam
from pipeline.candidates import xi_to_pose
from pipeline.demo_store import read_demo_store
from pipeline.recog import load_recog
from pipeline.scoring import ScoreArtifact
from pipeline.splat import SplatRenderer
from pipeline.views import through_lens, to_uint8
from stages.common import load_params, setup_logging
from stages.score import ScoreConfig

CORNERS = np.array(np.meshgrid(*[[0, 1]] * 6, indexing="ij")).reshape(6, -1).T  # [64, 6]


@dataclass
class CellConfig:
    """Interpolation error of RECOG inside lattice cells, from renders."""

    scores: Path = Path("artifacts/score")
    """The score stage's output folder (lattice and probes)."""
    n_segments: int = 40
    """Random segments through boundary probes."""
    n_cells: int = 40
    """Cells rendered at all 64 corners."""
    s_band: tuple[float, float] = (0.02, 0.5)
    """Probes whose direct FOV * RECOG lies in this band are near any plausible zero level set."""
    seed: int = 0
    """Seed of the probe draw, the directions and the in-cell points."""
    out: Path | None = None
    """Also write the result as JSON here."""


def _summary(err: np.ndarray) -> dict:
    return {"median": round(float(np.median(err)), 4), "q90": round(float(np.quantile(err, 0.9)), 4)}


def run(cfg: CellConfig, score_cfg: ScoreConfig) -> dict:
    art = ScoreArtifact.load(cfg.scores)
    ds = read_demo_store(score_cfg.demos)
    eef_from_cam = resolve_eef_from_cam(score_cfg.alignment, ds.eef_from_cam, demos=score_cfg.demos).eef_from_cam
    recog = load_recog(score_cfg.recog)
    encoder = recog.load_encoder()
    renderer = through_lens(SplatRenderer.from_ply(str(score_cfg.splat)), ds.camera)
    W, H = ds.image_size
    R_ref = art.world_from_ref[:3, :3]

    def embed(xi: np.ndarray) -> np.ndarray:
        cams = xi_to_pose(xi, R_ref) @ eef_from_cam
        out = [encoder.embed(to_uint8(renderer.render(cams[s:s + 64], ds.K, W, H).rgb)) for s in range(0, len(cams), 64)]
        return np.concatenate(out)

    mean, precision = recog.stats.mean, recog.stats.precision
    L = np.linalg.cholesky(precision)  # D^2 = |(e - mean) L|^2

    def whiten(e: np.ndarray) -> np.ndarray:
        return (e - mean) @ L

    def score(d2: np.ndarray) -> np.ndarray:
        return recog.calibration.score64(d2)

    rng = np.random.default_rng(cfg.seed)
    lo, hi = cfg.s_band
    pool = np.flatnonzero((art.probe.s > lo) & (art.probe.s < hi))
    step = art.step

    # Segments: one lattice step long on their longest axis, centred on the probe.
    seg = rng.choice(pool, size=min(cfg.n_segments, len(pool)), replace=False)
    t = np.linspace(-0.5, 0.5, 11)
    d2_seg = []
    for i in seg:
        d = rng.normal(size=6)
        d /= np.abs(d).max()
        d2_seg.append((whiten(embed(art.probe.xi[i] + t[:, None] * d[None] * step)) ** 2).sum(-1))
    r = score(np.array(d2_seg))  # [S, 11]
    inner = np.ones(11, bool)
    inner[[0, 5, 10]] = False
    full = r[:, [0]] + (r[:, [-1]] - r[:, [0]]) * (t + 0.5)
    half = np.concatenate([r[:, [0]] + (r[:, [5]] - r[:, [0]]) * (t[:6] + 0.5) * 2,
                           r[:, [5]] + (r[:, [10]] - r[:, [5]]) * t[6:] * 2], axis=1)
    segments = {"segments": len(seg), "d2_max_over_min_median": round(float(np.median(
        np.array(d2_seg).max(1) / np.array(d2_seg).min(1))), 2),
        "recog_error_nodes_one_step_apart": _summary(np.abs(full - r)[:, inner]),
        "recog_error_nodes_half_a_step_apart": _summary(np.abs(half - r)[:, inner])}

    # Cells: all 64 corners rendered; the probe and 5 random points inside.
    cell = rng.choice(pool, size=min(cfg.n_cells, len(pool)), replace=False)
    c0 = np.floor((art.probe.xi[cell] - art.lower) / step).astype(int)
    u = np.concatenate([((art.probe.xi[cell] - art.lower) / step - c0)[:, None], rng.random((len(cell), 5, 6))], 1)
    w_corner = whiten(embed((art.lower + (c0[:, None] + CORNERS[None]) * step).reshape(-1, 6)))
    w_corner = w_corner.reshape(len(cell), 64, -1)
    w_query = whiten(embed((art.lower + (c0[:, None] + u) * step).reshape(-1, 6))).reshape(len(cell), 6, -1)
    weights = np.prod(np.where(CORNERS[None, None] == 1, u[:, :, None], 1 - u[:, :, None]), axis=-1)  # [C, 6, 64]
    d2_true, d2_c = (w_query ** 2).sum(-1), (w_corner ** 2).sum(-1)
    truth = score(d2_true)
    schemes = {
        "rho": np.einsum("nkc,nc->nk", weights, score(d2_c)),
        "d2": score(np.einsum("nkc,nc->nk", weights, d2_c)),
        "log_d2": score(np.exp(np.einsum("nkc,nc->nk", weights, np.log(d2_c)))),
        "whitened_embedding": score((np.einsum("nkc,ncd->nkd", weights, w_corner) ** 2).sum(-1)),
    }
    cells = {"cells": len(cell), "log_d2_error_inside_cell": _summary(np.abs(
        np.einsum("nkc,nc->nk", weights, np.log(d2_c)) - np.log(d2_true))),
        "recog_error": {name: {"probe": _summary(np.abs(v - truth)[:, 0]), "random": _summary(np.abs(v - truth)[:, 1:])}
                        for name, v in schemes.items()}}
    result = {"step": step.tolist(), "s_band": list(cfg.s_band), "segments": segments, "cells": cells}
    print(json.dumps(result, indent=1))
    if cfg.out:
        cfg.out.write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    import tyro

    setup_logging()
    run(tyro.cli(CellConfig, description=__doc__.splitlines()[0]), load_params(ScoreConfig, "score"))
