"""Which demo states the shipped safe set leaves out, and why: per episode of the calib and test splits.

The grid stage reports one number per split (``demo_inside_fraction``). This breaks it down per episode. It counts
the states inside the shipped grid (the runtime on the artifact) and the states inside S (the directly scored h at
tau, which the score stage stored). A state the grid leaves out is either outside S too (h_direct < 0: S itself
excludes it) or kept out by the grid alone (h_direct >= 0 > h_grid: the off-node margin and the interpolation
between nodes). The frames of each kind are listed. ``--sweep`` also prints, for each tau the calibration tries,
the margin it would pick on the calib probes, tau_grid and the calib coverage. That shows whether tau or the
margin sets tau_grid, i.e. whether a lower tau could keep more demo states inside.

Reads only what the score and grid stages wrote, with no renders. Looking at the test split here is for diagnosis:
a setting chosen from it would be tuned on the numbers that are reported.

Usage, in the pipeline's folder:
    python scripts/demo_coverage.py [--scores artifacts/score] [--safeset artifacts/safeset.zarr] \
        [--demos artifacts/demos.zarr] [--sweep] [--out artifacts/demo_coverage.json]
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

from pipeline.calibration import (
    GridTerms,
    artifact_grid_terms,
    margin_candidates,
    nan_median,
    rho_bias,
    runtime_h,
    smallest_margin,
    tau_candidates,
)
from pipeline.demo_store import read_demo_store
from pipeline.io import write_json
from pipeline.scoring import ScoreArtifact, dense_rho
from safeset.errors import SafesetInputError
from stages.common import setup_logging

log = logging.getLogger("safeset.demo_coverage")


@dataclass
class DemoCoverageConfig:
    scores: Path = Path("artifacts/score")
    """The score stage's output folder."""
    safeset: Path = Path("artifacts/safeset.zarr")
    """The grid stage's artifact (the one the runtime loads)."""
    demos: Path = Path("artifacts/demos.zarr")
    """The demo store the safe set was scored from (for the episodes' lengths)."""
    sweep: bool = False
    """Also print the calibration's tau sweep (margin, tau_grid and calib coverage per tau)."""
    out: Path | None = None
    """Where the rows go as JSON (none: printed only)."""


def frame_ranges(idx: np.ndarray) -> str:
    """Sorted frame indices as ranges: [0, 1, 2, 5] -> "0-2, 5"."""
    if len(idx) == 0:
        return ""
    breaks = np.flatnonzero(np.diff(idx) != 1)
    starts, ends = np.r_[idx[0], idx[breaks + 1]], np.r_[idx[breaks], idx[-1]]
    return ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in zip(starts, ends, strict=True))


def episode_rows(split: str, names: list[str], lengths: list[int], h_grid: np.ndarray,
                 h_direct: np.ndarray, bias: np.ndarray | None = None) -> list[dict]:
    """One row per episode: its states, how many the grid and S keep inside, the frames each leaves out, and with
    ``bias`` [N] (interpolated minus direct FOV * rho at each state, NaN outside the low-dimensional margins) its
    median (None where every state is NaN)."""
    if sum(lengths) != len(h_grid):
        raise SafesetInputError(f"the {split} episodes {names} have {sum(lengths)} states in the demo store but the "
                                f"score artifact scored {len(h_grid)}: the demo store changed since the score stage "
                                "ran (rerun it, or give the store it read with --demos)")
    rows = []
    for name, a, b in zip(names, np.cumsum([0, *lengths[:-1]]), np.cumsum(lengths), strict=True):
        grid_in, direct_in = h_grid[a:b] >= 0, h_direct[a:b] >= 0
        rows.append({
            "split": split, "episode": name, "states": int(b - a),
            "inside_grid": int(grid_in.sum()), "inside_S": int(direct_in.sum()),
            "outside_S": frame_ranges(np.flatnonzero(~grid_in & ~direct_in)),
            "grid_only": frame_ranges(np.flatnonzero(~grid_in & direct_in)),
            "inside_grid_outside_S": frame_ranges(np.flatnonzero(grid_in & ~direct_in)),
        })
        if bias is not None:
            rows[-1]["rho_bias_median"] = nan_median(bias[a:b])
    return rows


def tau_sweep(art: ScoreArtifact, calib_grid: GridTerms, probe_grid: GridTerms, n_tau: int = 200) -> list[dict]:
    """For each tau the calibration tries (``pipeline.calibration.calibrate``'s grid, descending), the smallest
    off-node margin that meets the false-inside target on the calib probes, tau_grid and the calib coverage."""
    p = art.params["scoring"]
    cal = art.probe_split == 0
    probes = GridTerms(probe_grid.fov[cal], probe_grid.rho[cal], probe_grid.m_low[cal])
    probe_states = art.probe.select(cal)
    margins = margin_candidates(p["max_margin"])
    rows = []
    for tau in tau_candidates(p["tau_min"], n_tau):
        h_direct = probe_states.h(float(tau), art.kappa)
        got = smallest_margin(probes, h_direct, float(tau), art.kappa, p["false_inside_target"], margins)
        if got is None:
            rows.append({"tau": float(tau), "margin": None, "tau_grid": None, "calib_inside": None})
            continue
        margin = got[0]
        rows.append({"tau": float(tau), "margin": margin, "tau_grid": float(tau) + margin,
                     "calib_inside": float(np.mean(calib_grid.h(float(tau) + margin, art.kappa) >= 0)),
                     "probes_inside": got[1], "probes_false_inside": got[2]})
    return rows


def coverage(cfg: DemoCoverageConfig) -> dict:
    """The per-episode rows of both splits and, with ``cfg.sweep``, the tau sweep."""
    import safeset

    art = ScoreArtifact.load(cfg.scores)
    ss = safeset.load(cfg.safeset)
    if abs(ss.tau - art.tau_grid) > 1e-9:
        raise SafesetInputError(f"{cfg.safeset} ships tau_grid {ss.tau} but {cfg.scores} calibrated "
                                f"{art.tau_grid}: the grid stage has not run on these scores (dvc repro grid)")
    ds = read_demo_store(cfg.demos, load_images=False)
    R_ref = art.world_from_ref[:3, :3]
    rho, _ = dense_rho(art.shape, art.scores)
    rows = []
    for split, states, names in (("calib", art.calib, art.calib_episodes), ("test", art.test, art.test_episodes)):
        rows += episode_rows(split, names, [ds.episode(n).length for n in names], runtime_h(ss, states.xi, R_ref),
                             states.h(art.tau, art.kappa), rho_bias(art, rho, states))
    out: dict = {"tau": art.tau, "margin": art.margin, "tau_grid": art.tau_grid, "episodes": rows}
    if cfg.sweep:
        out["sweep"] = tau_sweep(art, artifact_grid_terms(art, rho, art.calib.xi),
                                 artifact_grid_terms(art, rho, art.probe.xi))
    return out


def _num(x: float | None) -> str:
    return "" if x is None else f"{x:+.3f}"


def markdown(result: dict) -> str:
    lines = [f"tau {result['tau']:.4f} + off-node margin {result['margin']:.4f} = tau_grid {result['tau_grid']:.4f}",
             "", "| split | episode | states | inside the grid | inside S | out of S (frames) | kept out by the grid "
             "alone (frames) | inside the grid, out of S (frames) | rho bias (median) |", "|---|---|---|---|---|---|---|---|---|"]
    for r in result["episodes"]:
        n = r["states"]
        lines.append(f"| {r['split']} | {r['episode']} | {n} | {r['inside_grid']} ({100 * r['inside_grid'] / n:.0f} %)"
                     f" | {r['inside_S']} ({100 * r['inside_S'] / n:.0f} %) | {r['outside_S']} | {r['grid_only']} | "
                     f"{r['inside_grid_outside_S']} | {_num(r.get('rho_bias_median'))} |")
    if "sweep" in result:
        lines += ["", "| tau | margin | tau_grid | calib states inside |", "|---|---|---|---|"]
        chosen = int(np.argmin([abs(r["tau"] - result["tau"]) for r in result["sweep"]]))
        for i, r in enumerate(result["sweep"]):  # every 10th tau and the calibrated one (the JSON has them all)
            if i % 10 and i != chosen:
                continue
            if r["margin"] is None:
                lines.append(f"| {r['tau']:.3f} | none meets the target | | |")
            else:
                lines.append(f"| {r['tau']:.3f} | {r['margin']:.4f} | {r['tau_grid']:.4f} | "
                             f"{100 * r['calib_inside']:.1f} % |")
    return "\n".join(lines)


def main(cfg: DemoCoverageConfig) -> int:
    result = coverage(cfg)
    print(markdown(result))
    if cfg.out is not None:
        write_json(cfg.out, result)
    return 0


if __name__ == "__main__":
    setup_logging()
    try:
        sys.exit(main(tyro.cli(DemoCoverageConfig)))
    except SafesetInputError as e:
        log.error("%s", e)
        sys.exit(2)
