"""Stage `grid`: assemble the scored support into the safe-set artifact `artifacts/safeset.zarr`.

h = min(FOV*RECOG - tau, kappa*m_low) on the support, h_out elsewhere, its central-difference gradient,
the components, and metadata (schema version, axes, conventions, R_ref, tau, kappa, h_out, a suggested
alpha, encoder id and hash, input hashes, params, per-array checksums). tau is lowered, if needed, until
the *interpolated* grid keeps the target fraction of held-out demo states inside. Plots: the zero level
set of h in position slices at orientation offsets, with the held-out demo trajectories on top.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.io import atomic_output, hash_path, write_json
from pipeline.scoring import SupportScores, assemble_grid, calibrate_tau_on_grid
from safeset.conventions import so3_exp, so3_log
from safeset.schema import write_safeset
from stages.common import main

log = logging.getLogger("safeset.grid")


@dataclass
class GridStageConfig:
    """Write `artifacts/safeset.zarr` from the scores."""

    scores: Path = Path("artifacts/score")
    """The score stage's output folder."""
    out: Path = Path("artifacts/safeset.zarr")
    """The safe-set artifact."""
    report_dir: Path = Path("artifacts/grid")
    """Where metrics.json and the slice plots go."""
    h_out: float = -1.0
    """h outside the support and the grid (must be < 0; h is clipped below at this value)."""
    alpha: float = 10.0
    """Suggested CBF rate alpha (1/s) stored with the artifact: 1/dt of the demos' 10 Hz control, the largest
    rate for which the discrete-time reading h_next >= (1 - alpha dt) h of the constraint holds (alpha dt <= 1);
    slower rates leave a pushed eef outside S for many steps (h returns like exp(-alpha t))."""
    layout: Literal["directory", "zip"] = "directory"
    """Store layout: a zarr directory, or one zip file (fewer files for DVC remotes)."""
    slice_offsets_deg: tuple[float, ...] = (-15.0, -5.0, 5.0, 15.0)
    """Orientation offsets (about the reference x axis) of the zero-level-set plots."""
    unseen_tilt_deg: float = 60.0
    """Held-out demo poses tilted this much (goal out of view) must be outside: reported as a metric."""
    extra_layouts: list[str] = field(default_factory=lambda: ["zip"])
    """Also write these layouts beside `out`: "zip" writes `<out>.zip`, one file to ship (the DVC artifact)."""

    def __post_init__(self) -> None:
        if self.h_out >= 0:
            raise ValueError(f"grid.h_out must be < 0, got {self.h_out}")
        if self.alpha <= 0:
            raise ValueError(f"grid.alpha must be > 0, got {self.alpha}")
        self.scores, self.out, self.report_dir = Path(self.scores), Path(self.out), Path(self.report_dir)


def load_scores(directory: Path) -> tuple[dict, SupportScores, dict]:
    """The score stage's arrays, as :class:`SupportScores`, and its score.json."""
    npz, meta = directory / "scores.npz", directory / "score.json"
    for f in (npz, meta):
        if not f.exists():
            raise FileNotFoundError(f"{f} is missing: run `dvc repro score`")
    with np.load(npz) as z:
        arrays = {k: z[k] for k in z.files}
    scores = SupportScores(arrays["support_idx"].astype(int), arrays["fov"], arrays["recog"], arrays["m_low"],
                           arrays["status"], float(arrays["tau"]), arrays["heldout_s"], arrays["heldout_m"],
                           0, 0, int(np.sum(arrays["status"] == 2)))
    return arrays, scores, json.loads(meta.read_text())


def run(cfg: GridStageConfig) -> Path:
    """Assemble, calibrate tau on the interpolated grid, write the artifact, metrics and plots."""
    import safeset

    t0 = time.perf_counter()
    arrays, scores, meta = load_scores(cfg.scores)
    shape = tuple(int(n) for n in arrays["shape"])
    lower, step = arrays["lower"], arrays["step"]
    kappa = float(meta["kappa"])
    tau, frac = calibrate_tau_on_grid(shape, lower, step, scores, kappa, cfg.h_out, arrays["heldout_xi"],
                                      float(meta["inside_fraction"]), float(meta["tau_min"]))
    log.info("tau %.4f (node-level %.4f): %.1f%% of held-out demo states inside the interpolated grid",
             tau, scores.tau, 100 * frac)
    grid = assemble_grid(shape, step, scores, kappa, tau, cfg.h_out)
    ident = meta["identity"]
    common = dict(
        h=grid.h, grad_h=grid.grad_h, support=grid.support, lower=lower, step=step,
        reference_quat_xyzw=meta["reference_quat_xyzw"], tau=tau, kappa=kappa, h_out=cfg.h_out, alpha=cfg.alpha,
        fov=grid.fov, recog=grid.recog, m_low=grid.m_low, encoder_id=ident.get("encoder_id", ""),
        encoder_hash=ident.get("encoder_hash", ""),
        input_hashes={k: v for k, v in ident.items() if k.endswith("_hash") and not k.startswith("encoder")}
        | {"scores": hash_path(cfg.scores / "scores.npz")},
        params={"score": meta["params"], "grid": asdict(cfg)},
        provenance={"stage": "grid", "goal_position": meta["goal_position"], "goal_source": meta["goal_source"],
                    "eef_from_cam": meta["eef_from_cam"], "constraints": meta["constraints"],
                    "tau_node_level": scores.tau, "heldout_episodes": meta["heldout_episodes"]},
    )
    write_safeset(cfg.out, layout=cfg.layout, **common)
    for layout in cfg.extra_layouts:
        write_safeset(cfg.out.with_name(cfg.out.name + ".zip") if layout == "zip" else cfg.out, layout=layout, **common)

    ss = safeset.load(cfg.out)
    R_ref = np.asarray(meta["world_from_ref"])[:3, :3]
    heldout_xi = arrays["heldout_xi"]
    h_demo = ss.h_xi_batch(heldout_xi)
    # Views the policy cannot see: held-out demo poses tilted until the goal leaves the image.
    tilt = so3_exp([np.deg2rad(cfg.unseen_tilt_deg), 0.0, 0.0])
    R = R_ref[None] @ so3_exp(heldout_xi[:, 3:])
    unseen_xi = np.concatenate([heldout_xi[:, :3], so3_log(R_ref.T[None] @ (R @ tilt))], axis=1)
    h_unseen = ss.h_xi_batch(unseen_xi)
    cell = float(np.prod(step))
    inside_nodes = int(np.sum(grid.h >= 0))
    score_metrics = cfg.scores / "metrics.json"
    score_m = json.loads(score_metrics.read_text()) if score_metrics.exists() else {}
    with atomic_output(cfg.report_dir) as tmp:
        tmp.mkdir()
        _plot_slices(tmp, grid.h, lower, step, heldout_xi, h_demo, cfg.slice_offsets_deg)
        write_json(tmp / "metrics.json", {
            "safe_set_volume": inside_nodes * cell,
            "safe_set_volume_units": "m^3 rad^3 (nodes inside x cell volume)",
            "inside_nodes": inside_nodes,
            "support_nodes": int(grid.support.sum()),
            "grid_shape": list(shape),
            "demo_inside_fraction": float(np.mean(h_demo >= 0)),
            "unseen_outside_fraction": float(np.mean(h_unseen < 0)),
            "tau": tau,
            "tau_node_level": scores.tau,
            "renders": scores.renders,
            "render_reduction": score_m.get("render_reduction"),
            "renders_per_s": score_m.get("renders_per_s"),
            "score_wall_time_s": score_m.get("wall_time_s"),
            "artifact_bytes": sum(f.stat().st_size for f in cfg.out.rglob("*") if f.is_file())
            if cfg.out.is_dir() else cfg.out.stat().st_size,
            "wall_time_s": round(time.perf_counter() - t0, 2),
        })
    return cfg.out


def _plot_slices(directory: Path, h: np.ndarray, lower: np.ndarray, step: np.ndarray, demo_xi: np.ndarray,
                 h_demo: np.ndarray, offsets_deg: tuple[float, ...]) -> None:
    """Zero level set of h in the x-z position plane through the goal's y, at rotation offsets about the
    reference x axis (the paper's Figure 3 layout), max over the remaining axes; demo states on top."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    offsets = (0.0, *offsets_deg)
    fig, axs = plt.subplots(1, len(offsets), figsize=(3.2 * len(offsets), 3.2), squeeze=False)
    xs = lower[0] + step[0] * np.arange(h.shape[0])
    zs = lower[2] + step[2] * np.arange(h.shape[2])
    for ax, off in zip(axs[0], offsets, strict=True):
        i = int(np.clip(round((np.deg2rad(off) - lower[3]) / step[3]), 0, h.shape[3] - 1))
        sl = h[:, :, :, i].max(axis=(1, 3, 4))  # [x, z]: is any (y, phi_y, phi_z) inside?
        ax.contourf(xs, zs, sl.T, levels=[-1e9, 0, 1e9], colors=["#f4d0d0", "#cdeccd"])
        ax.contour(xs, zs, sl.T, levels=[0], colors="k", linewidths=0.8)
        ax.scatter(demo_xi[:, 0], demo_xi[:, 2], s=4, c=np.where(h_demo >= 0, "green", "red"))
        ax.set_title(f"phi_x = {off:+.0f} deg")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
    fig.tight_layout()
    fig.savefig(directory / "slices.png", dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main(run, GridStageConfig, "grid", __doc__.splitlines()[0])
