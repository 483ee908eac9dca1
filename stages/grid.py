"""Stage `grid`: write the scored support as the safe-set artifact `artifacts/safeset.zarr` and measure it.

The artifact (schema v3, :mod:`safeset.schema`) stores rho = RECOG x visible on the nodes, the camera (K, size,
mount and lens model, carried from the score stage), goal and low-dimensional constraints, and tau_grid =
tau + the off-node margin (both calibrated by the score stage on the calib split); the runtime computes
h = min(FOV * rho - tau_grid, kappa * m_low) with FOV (through the lens) and m_low in closed form at the
pose. This stage then loads the artifact with the runtime and reports, on the *test* split only: how many
test demo states are inside, and how faithful h is off the nodes (test probes scored directly by the score
stage): ``offnode_false_inside_rate`` (probes the grid calls inside whose
direct h < 0), ``boundary_sign_agreement`` (probes with |h_grid| < boundary_band), and the median errors; and
``demo_rho_bias_median`` (``_calib`` beside it): how far FOV * rho interpolated from the nodes reads below (< 0) or
above the direct score at the demo states (:func:`pipeline.calibration.rho_bias`).
It stops when fewer than ``min_demo_inside`` of the test demo states are inside (a safe set that excludes
the demos is not shipped). Plots: the zero level set of h in position slices at orientation offsets, with
the test demo trajectories on top.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from pipeline.calibration import fidelity, nan_median, rho_bias, runtime_h
from pipeline.candidates import xi_to_pose
from pipeline.io import atomic_output, hash_path, write_json
from pipeline.scoring import SCORES_FILE, ScoreArtifact, dense_components, dense_rho
from safeset.camera import CameraModel
from safeset.conventions import invert_pose, matrix_to_quat, so3_exp
from safeset.errors import ConfigError, SafesetInputError
from safeset.schema import (
    ArtifactInfo,
    Camera,
    FilterSettings,
    SafeSetGrid,
    ScoringSettings,
    StorageOptions,
    write_safeset,
)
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
    """h outside the grid (must be < -tau and <= -kappa, so that it is the lowest value of h)."""
    alpha: float = 10.0
    """Suggested CBF rate alpha (1/s) stored with the artifact; the filter also checks every successor on the
    grid: h(x + u dt) >= (1 - gamma) h(x)."""
    gamma: float | None = None
    """Discrete-time decay of the filter's successor check, in (0, 1]; None: min(1, alpha * dt)."""
    recovery_speed: tuple[float, float] = (0.05, 0.25)
    """Largest linear (m/s) and angular (rad/s) speed of the recovery action outside S."""
    layout: Literal["directory", "zip"] = "directory"
    """Store layout: a zarr directory, or one zip file (fewer files for DVC remotes)."""
    slice_offsets_deg: tuple[float, ...] = (-15.0, -5.0, 5.0, 15.0)
    """Orientation offsets (about the reference x axis) of the zero-level-set plots."""
    unseen_border_px: float = 2.0
    """Unseen-view check: test demo poses turned about the camera's y axis until the goal projects this many
    pixels outside the image border must be outside (reported as unseen_outside_fraction)."""
    min_demo_inside: float = 0.8
    """Stop (no artifact) when fewer than this fraction of the test demo states are inside the shipped set."""
    extra_layouts: list[str] = field(default_factory=lambda: ["zip"])
    """Also write these layouts beside `out`: "zip" writes `<out>.zip`, one file to ship (the DVC artifact)."""

    def __post_init__(self) -> None:
        if self.h_out >= 0:
            raise ConfigError(f"grid.h_out must be < 0, got {self.h_out}")
        if self.alpha <= 0:
            raise ConfigError(f"grid.alpha must be > 0, got {self.alpha}")
        if self.gamma is not None and not 0.0 < self.gamma <= 1.0:
            raise ConfigError(f"grid.gamma must be in (0, 1] or null, got {self.gamma}")
        if not 0.0 <= self.min_demo_inside <= 1.0:
            raise ConfigError(f"grid.min_demo_inside must be in [0, 1], got {self.min_demo_inside}")
        self.scores, self.out, self.report_dir = Path(self.scores), Path(self.out), Path(self.report_dir)


def unseen_poses(world_from_eef: np.ndarray, eef_from_cam: np.ndarray, goal: np.ndarray, K: np.ndarray,
                 width: int, border_px: float, *, camera: CameraModel | None = None) -> np.ndarray:
    """The poses [N, 4, 4] turned about the camera's y axis until the goal projects ``border_px`` beyond
    the nearer left/right image border (the smallest turn that takes the goal out of view sideways).

    ``camera``: the lens the goal projects through (its K and width are ``K``, ``width``); None or a pinhole:
    the border's azimuth in closed form; a lens: found by bisection on the goal's projected pixel."""
    cam = world_from_eef @ eef_from_cam
    cam_from_world = invert_pose(cam)
    p = np.einsum("nij,j->ni", cam_from_world[:, :3, :3], goal) + cam_from_world[:, :3, 3]
    az = np.arctan2(p[:, 0], p[:, 2])  # the goal's azimuth in the camera (x right, z forward)
    if camera is None or camera.is_pinhole:
        right = np.arctan((width + border_px - K[0, 2]) / K[0, 0])
        left = np.arctan((-border_px - K[0, 2]) / K[0, 0])
    else:
        right = _border_azimuth(camera, p, az, width + border_px, +1)
        left = _border_azimuth(camera, p, az, -border_px, -1)
    target = np.where(right - az < az - left, right, left)
    beta = az - target  # turning the camera by +beta about its y axis moves the azimuth to az - beta
    turn = so3_exp(np.stack([np.zeros_like(beta), beta, np.zeros_like(beta)], axis=1))
    cam_turned = cam.copy()
    cam_turned[:, :3, :3] = cam[:, :3, :3] @ turn
    return cam_turned @ invert_pose(eef_from_cam)[None]


def _border_azimuth(camera: CameraModel, p: np.ndarray, az: np.ndarray, u_border: float, side: int,
                    iters: int = 60) -> np.ndarray:
    """The goal azimuth [N] nearest ``az`` on ``side`` (+1 right, -1 left) at which the goal (camera-frame p
    [N, 3]; a turn about the camera's y axis keeps its y and its distance from that axis) projects through
    ``camera`` at u beyond ``u_border`` (>= on the right, < on the left) or not at all."""
    rho, y = np.hypot(p[:, 0], p[:, 2]), p[:, 1]

    def out(a: np.ndarray) -> np.ndarray:
        uv, valid = camera.project(np.stack([rho * np.sin(a), y, rho * np.cos(a)], axis=1))
        with np.errstate(invalid="ignore"):
            return ~valid | (uv[:, 0] >= u_border if side > 0 else uv[:, 0] < u_border)

    edge = side * (np.pi / 2 - 1e-9)  # the goal at the side of the camera: never projects
    lo = np.clip(az, -np.pi / 2 + 1e-9, np.pi / 2 - 1e-9)  # still in view here (else the search ends here)
    hi = np.where(out(lo), lo, edge)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        o = out(mid)
        lo, hi = np.where(o, lo, mid), np.where(o, mid, hi)
    return hi


def run(cfg: GridStageConfig) -> Path:
    """Write the artifact, then measure coverage and off-node fidelity on the test split with the runtime."""
    import safeset

    t0 = time.perf_counter()
    art = ScoreArtifact.load(cfg.scores)
    scores, shape, lower, step = art.scores, art.shape, art.lower, art.step
    kappa, tau, margin, tau_grid = art.kappa, art.tau, art.margin, art.tau_grid
    rho, support = dense_rho(shape, scores)
    ident = art.identity
    common = dict(
        grid=SafeSetGrid(rho=rho, support=support, lower=lower, step=step,
                         reference_quat_xyzw=art.reference_quat_xyzw, components=dense_components(shape, scores)),
        camera=Camera.from_dict(art.camera()),
        scoring=ScoringSettings(goal_position=art.goal_position, fov_sigma=art.fov_sigma,
                                constraints=art.constraints.to_dict(), tau=tau_grid, kappa=kappa, h_out=cfg.h_out),
        filtering=FilterSettings(alpha=cfg.alpha, dt=art.dt, gamma=cfg.gamma, recovery_speed=tuple(cfg.recovery_speed)),
        info=ArtifactInfo(
            encoder_id=ident.get("encoder_id", ""), encoder_hash=ident.get("encoder_hash", ""),
            input_hashes={k: v for k, v in ident.items() if k.endswith("_hash") and not k.startswith("encoder")}
            | {"scores": hash_path(cfg.scores / SCORES_FILE)},
            params=_recordable({"score": art.params, "grid": asdict(cfg)}),
            provenance={"stage": "grid", "goal_source": art.goal_source, "tau_direct": tau, "offnode_margin": margin,
                        "tau_gate": art.tau_gate, "train_episodes": art.train_episodes,
                        "calib_episodes": art.calib_episodes, "test_episodes": art.test_episodes}),
    )

    # Measured with the runtime on the written artifact; it replaces `out` only if it keeps the test demos.
    R_ref = art.world_from_ref[:3, :3]
    probe_test = art.probe_split == 1

    # Written beside `out` and measured there (pipeline.io.atomic_output): only an artifact that passes the
    # test-coverage gate replaces the old one; a failed run leaves the previous artifact as it was.
    with atomic_output(cfg.out) as candidate:
        write_safeset(candidate, storage=StorageOptions(layout=cfg.layout), **common)
        ss = safeset.load(candidate)
        h_test_demo = runtime_h(ss, art.test.xi, R_ref)
        h_calib_demo = runtime_h(ss, art.calib.xi, R_ref)
        h_probe = runtime_h(ss, art.probe.xi, R_ref)
        h_probe_direct = art.probe.h(tau, kappa)
        test_fid = fidelity(h_probe[probe_test], h_probe_direct[probe_test], art.boundary_band)
        calib_fid = fidelity(h_probe[~probe_test], h_probe_direct[~probe_test], art.boundary_band)
        demo_inside = float(np.mean(h_test_demo >= 0))
        bias_test = nan_median(rho_bias(art, rho, art.test))
        bias_calib = nan_median(rho_bias(art, rho, art.calib))
        if demo_inside < cfg.min_demo_inside:
            bias = "" if bias_test is None else f", the nodes under-read FOV * rho there by {-bias_test:.3f} (median)"
            raise SafesetInputError(f"only {100 * demo_inside:.1f}% of the test demo states are inside the shipped "
                                    f"safe set (grid.min_demo_inside {100 * cfg.min_demo_inside:.0f}%; calib split "
                                    f"{100 * np.mean(h_calib_demo >= 0):.1f}%, off-node margin {margin:.3f}{bias}): "
                                    "the test demos are not like the calib demos, or the lattice is too coarse "
                                    "(score.lattice)")
        test_T = xi_to_pose(art.test.xi, R_ref)
        unseen = unseen_poses(test_T, art.eef_from_cam, art.goal_position, art.K, art.width, cfg.unseen_border_px,
                              camera=art.lens)
        h_unseen = ss.h_batch(unseen[:, :3, 3], matrix_to_quat(unseen[:, :3, :3]))
        h_nodes = _node_h(candidate)
        cell = float(np.prod(step))
        inside_nodes = int(np.sum(h_nodes >= 0))
        score_metrics = cfg.scores / "metrics.json"
        score_m = json.loads(score_metrics.read_text()) if score_metrics.exists() else {}
        with atomic_output(cfg.report_dir) as tmp:
            tmp.mkdir()
            _plot_slices(tmp, h_nodes, lower, step, art.test.xi, h_test_demo, cfg.slice_offsets_deg)
            write_json(tmp / "metrics.json", {
                "safe_set_volume": inside_nodes * cell,
                "safe_set_volume_units": "m^3 rad^3 (nodes inside x cell volume)",
                "inside_nodes": inside_nodes,
                "support_nodes": int(support.sum()),
                "grid_shape": list(shape),
                "demo_inside_fraction": demo_inside,
                "demo_inside_fraction_calib": float(np.mean(h_calib_demo >= 0)),
                "demo_inside_direct_fraction": float(np.mean(art.test.h(tau, kappa) >= 0)),
                "demo_rho_bias_median": bias_test,
                "demo_rho_bias_median_calib": bias_calib,
                "unseen_outside_fraction": float(np.mean(h_unseen < 0)),
                **test_fid,
                "calib_probes": calib_fid,
                "probe_renders": int(len(art.probe.xi)),
                "tau": tau,
                "offnode_margin": margin,
                "tau_grid": tau_grid,
                "tau_gate": art.tau_gate,
                "renders": scores.renders,
                "render_reduction": score_m.get("render_reduction"),
                "renders_per_s": score_m.get("renders_per_s"),
                "score_wall_time_s": score_m.get("wall_time_s"),
                "artifact_bytes": sum(f.stat().st_size for f in candidate.rglob("*") if f.is_file())
                if candidate.is_dir() else candidate.stat().st_size,
                "wall_time_s": round(time.perf_counter() - t0, 2),
            })
        del ss
    for layout in cfg.extra_layouts:
        write_safeset(cfg.out.with_name(cfg.out.name + ".zip") if layout == "zip" else cfg.out,
                      storage=StorageOptions(layout=layout), **common)
    log.info("tau %.4f + margin %.4f; test split: %.1f%% of demo states inside; off-node false inside %s of %d "
             "probes inside, boundary sign agreement %s (%d probes)", tau, margin, 100 * demo_inside,
             _pct(test_fid["offnode_false_inside_rate"]), test_fid["offnode_inside_probes"],
             _pct(test_fid["boundary_sign_agreement"]), test_fid["boundary_probes"])
    return cfg.out


def _recordable(x: Any) -> Any:
    """The stages' parameters as the artifact's attributes record them. JSON has no inf or NaN, so a non-finite
    number (e.g. Lift's `score.scoring.occlusion_tol: .inf`) is recorded as params.yaml spells it: `.inf`,
    `-.inf`, `.nan`."""
    if isinstance(x, dict):
        return {k: _recordable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_recordable(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return ".nan" if np.isnan(x) else ".inf" if x > 0 else "-.inf"
    return x


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def _node_h(path: Path) -> np.ndarray:
    """The artifact's node h [n0..n5] (written by write_safeset from the same terms the runtime evaluates)."""
    import zarr

    if path.is_file():  # the zip layout
        store = zarr.storage.ZipStore(path, mode="r")
        try:
            return np.asarray(zarr.open_group(store, mode="r")["h"][...])
        finally:
            store.close()
    return np.asarray(zarr.open_group(str(path), mode="r")["h"][...])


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
