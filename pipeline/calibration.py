"""tau and the off-node margin, calibrated on the h the robot evaluates; the fidelity of that h off the nodes.

The shipped safe-set function (schema v3, :mod:`safeset.runtime`) is

    h_grid(x) = min(FOV(x) * rho(xi) - tau_grid, kappa * m_low(x))

with FOV (through the camera's lens) and m_low computed in closed form at the pose and only rho = RECOG x
visible interpolated from the nodes. The safe set it stands for is S = {h_direct >= 0}, h_direct = min(FOV * RECOG * visible - tau, kappa
* m_low) scored directly at the pose (render + encoder). Interpolating rho errs off the nodes, so the grid
ships ``tau_grid = tau + margin``: the margin is the smallest that keeps the share of poses the grid calls
inside but S does not (false inside) under ``false_inside_target`` on the *calib* probes, and tau is the
largest whose shipped grid keeps ``inside_fraction`` of the *calib* demo states inside. The *test* probes
and test demo states are never looked at here: the grid stage reports fidelity and coverage on them
(DESIGN.md corrections 8 and 9).

Probes are poses drawn uniformly inside grid cells where h_grid at a probe threshold tau_probe (first the
node-level tau) is >= -probe_band, an exact superset of the shipped S and its boundary band whenever
tau_grid >= tau_probe - probe_band, so probes conditioned on h_grid >= 0 are uniform over the shipped S. When
the calibration ends below that, the stage redraws probes at tau_probe = tau_grid and calibrates again.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pipeline.candidates import xi_to_pose
from pipeline.scoring import (
    LowDimConstraints,
    PoseScores,
    ScoreArtifact,
    ScoredStates,
    ScoreParams,
    combine_h,
    fov_score,
    interpolate,
    low_dim_margin,
)
from safeset.camera import CameraModel
from safeset.conventions import matrix_to_quat
from safeset.errors import SafesetInputError

log = logging.getLogger("safeset.calibration")


class CalibrationError(SafesetInputError):
    """tau or the margin cannot be calibrated: the message gives the measured numbers and what to change."""


@dataclass
class GridTerms:
    """The shipped h's terms at poses: closed-form FOV and m_low at the pose, rho interpolated from the nodes."""

    fov: np.ndarray  # [N]
    rho: np.ndarray  # [N]
    m_low: np.ndarray  # [N]

    def h(self, tau_grid: float, kappa: float) -> np.ndarray:
        return combine_h(self.fov, self.rho, self.m_low, tau_grid, kappa)


def grid_terms(rho: np.ndarray, lower: np.ndarray, step: np.ndarray, xi: np.ndarray, world_from_eef: np.ndarray,
               eef_from_cam: np.ndarray, goal: np.ndarray, K: np.ndarray, image_size: tuple[int, int],
               fov_sigma: float, constraints: LowDimConstraints, *, camera: CameraModel | None = None) -> GridTerms:
    """:class:`GridTerms` at poses (xi [N, 6] and the same poses as world_from_eef [N, 4, 4]); FOV through the
    lens of ``camera`` (its K and size are ``K``, ``image_size``; None: a pinhole), as the runtime computes it."""
    W, H = image_size
    fov, _, _ = fov_score(world_from_eef @ eef_from_cam, goal, K, W, H, fov_sigma, camera=camera)
    return GridTerms(fov, interpolate(rho, lower, step, xi, 0.0), low_dim_margin(world_from_eef, goal, constraints))


def artifact_grid_terms(art: ScoreArtifact, rho: np.ndarray, xi: np.ndarray) -> GridTerms:
    """:func:`grid_terms` at xi [N, 6] with the score stage's stored geometry; ``rho`` is the dense node rho
    (``dense_rho(art.shape, art.scores)``, or a variant of it)."""
    return grid_terms(rho, art.lower, art.step, xi, xi_to_pose(xi, art.world_from_ref[:3, :3]), art.eef_from_cam,
                      art.goal_position, art.K, (art.width, art.height), art.fov_sigma, art.constraints,
                      camera=art.lens)


def rho_bias(art: ScoreArtifact, rho: np.ndarray, states: ScoredStates) -> np.ndarray:
    """The interpolation bias [N] at directly scored ``states``: FOV * rho interpolated from the nodes (``rho``,
    the dense node rho) minus FOV * RECOG * visible scored at the state itself; NaN where a state is outside the
    low-dimensional margins (m_low < 0), where the rho term cannot bind. Negative at the demo states when RECOG
    peaks along the demos more narrowly than a lattice step (the lattice under-reads it there)."""
    g = artifact_grid_terms(art, rho, states.xi)
    return np.where(states.m_low >= 0, g.fov * g.rho - states.s, np.nan)


def nan_median(x: np.ndarray) -> float | None:
    """The median of the finite entries of ``x`` (None when there are none)."""
    x = x[np.isfinite(x)]
    return float(np.median(x)) if len(x) else None


def runtime_h(safe_set, xi: np.ndarray, R_ref: np.ndarray) -> np.ndarray:
    """The shipped h [N] as the robot evaluates it (``safe_set.h_batch``, a loaded :class:`safeset.SafeSet`) at
    lattice coordinates xi [N, 6] (frame ``R_ref``)."""
    T = xi_to_pose(xi, R_ref)
    return safe_set.h_batch(T[:, :3, 3], matrix_to_quat(T[:, :3, :3]))


def candidate_cells(rho: np.ndarray, rho_min: float) -> np.ndarray:
    """Origins [C, 6] of the cells with a corner whose rho is > 0 and >= rho_min (where FOV * rho can reach it)."""
    shape = np.array(rho.shape)
    nodes = np.argwhere((rho > 0) & (rho >= rho_min))
    corners = np.array(np.meshgrid(*[[0, 1]] * 6, indexing="ij")).reshape(6, -1).T  # [64, 6]
    cells = []
    for s in range(0, len(nodes), 4096):  # bounded temporaries: 4096 nodes x 64 corners at a time
        o = (nodes[s:s + 4096, None, :] - corners[None]).reshape(-1, 6)
        cells.append(np.unique(o[np.all((o >= 0) & (o <= shape - 2), axis=1)], axis=0))
    return np.unique(np.concatenate(cells), axis=0) if cells else np.zeros((0, 6), np.int64)


def sample_probes(rng: np.random.Generator, rho: np.ndarray, lower: np.ndarray, step: np.ndarray, n: int,
                  h_of: Callable[[np.ndarray], np.ndarray], floor: float, rho_min: float,
                  max_draws: int = 200) -> np.ndarray:
    """n coordinates xi [n, 6] uniform over {xi in a grid cell : h_of(xi) >= floor}.

    ``h_of`` maps xi [K, 6] to the grid's h at the node-level tau (cheap: no renders); ``rho_min`` is a rho
    that every such point's cell must reach at a corner (h >= floor needs FOV * rho >= tau + floor, so
    tau + floor is one). Points are drawn uniformly in those cells and kept where h_of >= floor.
    """
    cells = candidate_cells(rho, rho_min)
    if len(cells) == 0 or n == 0:
        return np.zeros((0, 6))
    out: list[np.ndarray] = []
    kept = 0
    for _ in range(max_draws):
        pick = cells[rng.integers(0, len(cells), size=4 * n)]
        xi = lower + (pick + rng.random(pick.shape)) * step
        xi = xi[h_of(xi) >= floor]
        out.append(xi)
        kept += len(xi)
        if kept >= n:
            break
    return np.concatenate(out)[:n]


@dataclass
class Calibration:
    """The calibrated thresholds and what they achieve on the calib split."""

    tau: float  # threshold of the directly scored h (S = {h_direct >= 0})
    margin: float  # off-node margin: the grid ships tau_grid = tau + margin
    calib_demo_inside: float  # fraction of calib demo states inside the shipped grid
    calib_probes_inside: int  # calib probes inside the shipped grid
    calib_false_inside: int  # of those, truly outside

    @property
    def tau_grid(self) -> float:
        return self.tau + self.margin


def tau_candidates(tau_min: float, n_tau: int = 200) -> np.ndarray:
    """The taus :func:`calibrate` tries, largest first: ``n_tau`` evenly spaced in [tau_min, 1]."""
    return np.linspace(tau_min, 1.0, n_tau)[::-1]


def margin_candidates(max_margin: float) -> np.ndarray:
    """The off-node margins :func:`calibrate` tries, ascending: 0 to ``max_margin`` in steps of 0.0025."""
    return np.arange(0.0, max_margin + 1e-12, 0.0025)


def probe_floor(target: float) -> int:
    """The calib probes that must lie inside the shipped grid before (k + 1) / (n + 1) <= target can hold at all
    (with k = 0 of them truly outside). With not many more than that inside, the margin is set by the probe count
    as much as by the grid's errors."""
    return int(np.ceil(1.0 / target - 1.0 - 1e-9))


def probe_shortfall(cal: Calibration, target: float) -> str | None:
    """A warning when fewer than 3x :func:`probe_floor` calib probes lie inside the shipped grid (None otherwise):
    the margin is then set by the probe count as much as by the grid's errors."""
    floor = probe_floor(target)
    if cal.calib_probes_inside >= 3 * floor:
        return None
    return (f"only {cal.calib_probes_inside} calib probes lie inside the shipped grid, fewer than 3 x the {floor} "
            f"that a {100 * target:.1f}% false-inside target needs with none of them truly outside: the off-node "
            f"margin ({cal.margin:.4f}) is set by the probe count as much as by the grid's errors; raise "
            "score.scoring.n_probes")


def smallest_margin(grid: GridTerms, h_direct: np.ndarray, tau: float, kappa: float, target: float,
                    margins: np.ndarray) -> tuple[float, int, int] | None:
    """The smallest margin in ``margins`` (ascending) with (k + 1) / (n + 1) <= target on these probes,
    n inside the grid at tau + margin, k of them with ``h_direct`` (the directly scored h at this tau) < 0;
    with (n, k); None if none does."""
    truly_out = h_direct < 0
    # min(F rho - tau - margin, kappa m_low) >= 0 <=> both terms are
    inside = (grid.fov * grid.rho - tau)[None, :] - margins[:, None] >= 0
    inside &= (kappa * grid.m_low >= 0)[None, :]
    n = inside.sum(axis=1)
    k = (inside & truly_out[None, :]).sum(axis=1)
    ok = np.flatnonzero((k + 1) / (n + 1) <= target)
    if len(ok) == 0:
        return None
    i = int(ok[0])
    return float(margins[i]), int(n[i]), int(k[i])


def calibrate(demo_grid: GridTerms, probe_grid: GridTerms, probe_direct: PoseScores, params: ScoreParams,
              n_tau: int = 200) -> Calibration:
    """The largest tau (with its smallest margin) whose shipped grid keeps ``inside_fraction`` of the calib
    demo states inside; raises :class:`CalibrationError` with the numbers when none does.

    The probes must cover the shipped set: drawn where h_grid(tau_probe) >= -band, they do whenever the
    result's tau_grid >= tau_probe - band (the caller checks and redraws)."""
    p = params
    margins = margin_candidates(p.max_margin)
    best: tuple[float, float] | None = None  # (coverage, tau) of the best failing tau, for the message
    for tau in tau_candidates(p.tau_min, n_tau):
        got = smallest_margin(probe_grid, probe_direct.h(float(tau), p.kappa), float(tau), p.kappa,
                              p.false_inside_target, margins)
        if got is None:
            continue
        margin, n, k = got
        cover = float(np.mean(demo_grid.h(tau + margin, p.kappa) >= 0))
        if cover >= p.inside_fraction:
            if tau <= p.tau_min + 1e-9:
                raise CalibrationError(
                    f"tau sits at its clamp tau_min={p.tau_min}: even there the shipped grid keeps "
                    f"{100 * cover:.1f}% of the calib demo states inside. Lower score.scoring.tau_min only if "
                    f"the encoder separates views well (embed AUROC), or refine the lattice")
            return Calibration(float(tau), margin, cover, n, k)
        if best is None or cover > best[0]:
            best = (cover, float(tau))
    msg = (f"no tau in [{p.tau_min}, 1] keeps {100 * p.inside_fraction:.0f}% of the calib demo states inside the "
           f"shipped grid with at most {100 * p.false_inside_target:.1f}% false-inside calib probes")
    if best is not None:
        msg += f" (best: {100 * best[0]:.1f}% at tau={best[1]:.3f})"
    raise CalibrationError(msg + ": the lattice cannot resolve S; use smaller score.lattice steps, more probes "
                           "(score.scoring.n_probes), or a larger score.scoring.false_inside_target")


def fidelity(h_grid: np.ndarray, h_direct: np.ndarray, band: float) -> dict:
    """How well the grid's h stands for the directly scored h at the same poses (metrics.json keys)."""
    inside = h_grid >= 0
    near = np.abs(h_grid) < band
    err = np.abs(h_grid - h_direct)
    return {
        "offnode_probes": int(len(h_grid)),
        "offnode_inside_probes": int(inside.sum()),
        "offnode_false_inside_rate": float(np.mean(h_direct[inside] < 0)) if inside.any() else None,
        "boundary_probes": int(near.sum()),
        "boundary_sign_agreement": float(np.mean((h_direct[near] >= 0) == inside[near])) if near.any() else None,
        "offnode_median_abs_error": float(np.median(err)) if len(err) else None,
        "boundary_median_abs_error": float(np.median(err[near])) if near.any() else None,
    }
