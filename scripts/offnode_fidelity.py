"""Independent off-node fidelity check of a built safe set: fresh probes scored directly vs the artifact's h.

Draws poses uniformly inside the grid cells next to nodes with stored h >= -band, scores each directly
with the score stage's scorer (splat render + frozen encoder + RECOG, closed-form FOV and margins), and
compares with ``safeset.load(artifact).h`` at the same pose. Uses only what every artifact schema has (the
node array ``h``, ``SafeSet.h_batch``) and the score stage's outputs, so it measures any build, before or
after a change, with probes that no calibration has seen (its own seed).

    python scripts/offnode_fidelity.py [--n 1500] [--seed 12345] [--band 0.15]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--artifact", default="artifacts/safeset.zarr")
    ap.add_argument("--scores", default="artifacts/score")
    ap.add_argument("--n", type=int, default=1500)
    ap.add_argument("--seed", type=int, default=12345)
    ap.add_argument("--band", type=float, default=0.15, help="probe cells next to nodes with h >= -band")
    ap.add_argument("--boundary", type=float, default=0.05)
    ap.add_argument("--out", default="")
    args = ap.parse_args()

    import zarr

    import safeset
    from pipeline.calibration import runtime_h
    from pipeline.candidates import xi_to_pose
    from pipeline.scoring import ChunkCache, LowDimConstraints, combine_h, fov_score, low_dim_margin, score_views
    from stages.common import load_params
    from stages.score import ScoreConfig, build_view_scorer

    ss = safeset.load(args.artifact)
    meta = json.loads((Path(args.scores) / "score.json").read_text())
    a = ss.attrs
    tau = float(a.get("provenance", {}).get("tau_direct", a["tau"]))  # v2: S's own tau (no margin); v1: tau
    kappa = float(a["kappa"])
    h_nodes = np.asarray(zarr.open_group(args.artifact, mode="r")["h"][...])
    lower, step = np.array(ss.axes.lower), np.array(ss.axes.step)
    nodes = np.argwhere(h_nodes >= -args.band)
    corners = np.array(np.meshgrid(*[[0, 1]] * 6, indexing="ij")).reshape(6, -1).T
    cells = np.unique((nodes[:, None] - corners[None]).reshape(-1, 6), axis=0)
    cells = cells[np.all((cells >= 0) & (cells <= np.array(h_nodes.shape) - 2), axis=1)]
    rng = np.random.default_rng(args.seed)
    pick = cells[rng.integers(0, len(cells), size=args.n)]
    xi = lower + (pick + rng.random(pick.shape)) * step
    R_ref = np.asarray(meta["world_from_ref"])[:3, :3]
    T = xi_to_pose(xi, R_ref)
    h_grid = runtime_h(ss, xi, R_ref)

    cfg = load_params(ScoreConfig, "score")
    from pipeline.demo_store import read_demo_store

    ds = read_demo_store(cfg.demos)
    goal = np.asarray(meta["goal_position"], float)
    eef_from_cam = np.asarray(meta["eef_from_cam"], float)
    scorer, _ = build_view_scorer(cfg, ds.K, ds.image_size, goal, ds.camera)
    cams = T @ eef_from_cam
    recog, depth = score_views(scorer, cams, 64, ChunkCache(None, ""))
    W, H = ds.image_size
    fov, _, z = fov_score(cams, goal, ds.K, W, H, cfg.scoring.fov_sigma, camera=ds.camera)
    fov = np.where(np.isfinite(depth) & (depth < z - cfg.scoring.occlusion_tol), 0.0, fov)
    m_low = low_dim_margin(T, goal, LowDimConstraints(**meta["constraints"]))
    h_direct = combine_h(fov, recog, m_low, tau, kappa)
    inside, near = h_grid >= 0, np.abs(h_grid) < args.boundary
    res = {
        "artifact_schema_version": a.get("schema_version"), "probes": int(args.n), "tau_direct": tau,
        "inside_probes": int(inside.sum()),
        "offnode_false_inside_rate": float(np.mean(h_direct[inside] < 0)) if inside.any() else None,
        "boundary_probes": int(near.sum()),
        "boundary_sign_agreement": float(np.mean((h_direct[near] >= 0) == inside[near])) if near.any() else None,
        "median_abs_error": float(np.median(np.abs(h_grid - h_direct))),
        "boundary_median_abs_error": float(np.median(np.abs(h_grid - h_direct)[near])) if near.any() else None,
    }
    print(json.dumps(res, indent=2))
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
