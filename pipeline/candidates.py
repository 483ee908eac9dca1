"""Candidate eef poses around the demos and the 6-D grid they span.

Grid coordinates (DESIGN.md): xi = (p, phi) with p the eef position and phi = Log(R_ref^T R) the
rotation vector of the eef orientation relative to the reference (goal) orientation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from safeset.conventions import make_pose, so3_exp, so3_log
from safeset.errors import ConfigError
from safeset.schema import GridAxes


@dataclass
class CandidateConfig:
    """How candidate poses are sampled around the demo poses (the paper's appendix)."""

    demo_stride: int = 4
    """Use every k-th frame of each training episode as a seed pose."""
    sphere_deltas_deg: tuple[float, ...] = (-20.0, 20.0)
    """Polar and azimuth perturbations of a seed's offset from the goal (rotating the pose about the goal)."""
    n_rpy: int = 4
    """Random roll-pitch-yaw offsets per seed."""
    rpy_max_deg: float = 30.0
    """Largest random roll-pitch-yaw offset (uniform per axis)."""
    cube_side: float = 0.08
    """Side of the cube whose 8 corners are sampled around each seed, far from the goal."""
    cube_side_near: float = 0.03
    """Cube side at the goal; the side grows linearly to `cube_side` at `cube_ramp` metres."""
    cube_ramp: float = 0.25
    """Distance from the goal at which the cube side reaches `cube_side`."""
    seed: int = 0
    """Seed of the random offsets."""

    def __post_init__(self) -> None:
        if self.demo_stride < 1:
            raise ConfigError(f"candidates.demo_stride must be >= 1, got {self.demo_stride}")
        if self.n_rpy < 0 or self.rpy_max_deg < 0 or self.cube_side < 0 or self.cube_side_near < 0:
            raise ConfigError("candidates: counts and sizes must be non-negative")
        if self.cube_ramp <= 0:
            raise ConfigError(f"candidates.cube_ramp must be > 0, got {self.cube_ramp}")


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation [3, 3] taking direction a to direction b by the shortest arc."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-12:
        return np.eye(3)
    return so3_exp(axis / s * np.arctan2(s, c))


def generate_candidates(seeds: np.ndarray, goal: np.ndarray, cfg: CandidateConfig) -> np.ndarray:
    """Candidate ``world_from_eef`` poses [M, 4, 4] around seed poses [N, 4, 4] (seeds included).

    - spherical: the seed's offset o = p - goal is rotated by (dtheta polar, dphi azimuth) about the goal;
      the orientation turns with it, so the goal stays where it was in the image;
    - roll-pitch-yaw: the orientation alone is perturbed in the eef frame (the view turns away);
    - cube corners: the position alone moves to the 8 corners of a cube centred on the seed, smaller
      near the goal where the safe set is tighter.
    """
    rng = np.random.default_rng(cfg.seed)
    out = [seeds]
    deltas = np.deg2rad(np.asarray(cfg.sphere_deltas_deg, float))
    z = np.array([0.0, 0.0, 1.0])
    for T in seeds:
        p, R = T[:3, 3], T[:3, :3]
        o = p - goal
        r = np.linalg.norm(o)
        if r > 1e-6 and len(deltas):
            # polar: rotate about the horizontal axis perpendicular to o; azimuth: about world z.
            horiz = np.cross(z, o)
            polar_axis = horiz / np.linalg.norm(horiz) if np.linalg.norm(horiz) > 1e-9 else np.array([1.0, 0, 0])
            for dt in deltas:
                for axis in (polar_axis, z):
                    Rd = so3_exp(axis * dt)
                    out.append(make_pose(Rd @ R, goal + Rd @ o)[None])
        if cfg.n_rpy:
            rpy = rng.uniform(-1, 1, size=(cfg.n_rpy, 3)) * np.deg2rad(cfg.rpy_max_deg)
            out.append(make_pose(R[None] @ so3_exp(rpy), np.broadcast_to(p, (cfg.n_rpy, 3))))
        side = cfg.cube_side_near + (cfg.cube_side - cfg.cube_side_near) * min(r / cfg.cube_ramp, 1.0)
        if side > 0:
            corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T * side / 2
            out.append(make_pose(np.broadcast_to(R, (8, 3, 3)), p + corners))
    return np.concatenate(out, axis=0)


def pose_to_xi(world_from_eef: np.ndarray, R_ref: np.ndarray) -> np.ndarray:
    """Grid coordinates xi [N, 6] = (p, Log(R_ref^T R)) of poses [N, 4, 4]."""
    T = np.asarray(world_from_eef, float).reshape(-1, 4, 4)
    phi = so3_log(R_ref.T[None] @ T[:, :3, :3])
    return np.concatenate([T[:, :3, 3], phi], axis=1)


def xi_to_pose(xi: np.ndarray, R_ref: np.ndarray) -> np.ndarray:
    """Poses [N, 4, 4] from grid coordinates xi [N, 6]."""
    xi = np.asarray(xi, float).reshape(-1, 6)
    return make_pose(R_ref[None] @ so3_exp(xi[:, 3:]), xi[:, :3])


@dataclass
class LatticeConfig:
    """Steps and margins of the 6-D grid spanned by the candidates."""

    pos_step: float = 0.05
    """Node spacing of the position axes (m)."""
    rot_step_deg: float = 15.0
    """Node spacing of the rotation-vector axes (degrees). At 20 degrees the embedded default cannot be
    calibrated once 8 000 probes measure the off-node error (session 38; README)."""
    margin_nodes: int = 2
    """Nodes added beyond the candidates' extent on each side of each axis."""
    support_dilation: int = 0
    """Nodes within this many steps (per axis) of a candidate's cell are support."""

    def __post_init__(self) -> None:
        if self.pos_step <= 0 or self.rot_step_deg <= 0:
            raise ConfigError(f"grid steps must be > 0, got pos_step={self.pos_step}, rot_step_deg={self.rot_step_deg}")
        if self.margin_nodes < 1 or self.support_dilation < 0:
            raise ConfigError("grid.margin_nodes must be >= 1 and support_dilation >= 0")


def grid_axes(xi: np.ndarray, cfg: LatticeConfig) -> GridAxes:
    """Axes covering candidate coordinates xi [M, 6] plus the margin, on the configured steps."""
    step = np.array([cfg.pos_step] * 3 + [np.deg2rad(cfg.rot_step_deg)] * 3)
    lo = np.floor(xi.min(axis=0) / step) * step - cfg.margin_nodes * step
    hi = np.ceil(xi.max(axis=0) / step) * step + cfg.margin_nodes * step
    shape = np.round((hi - lo) / step).astype(int) + 1
    return GridAxes.create(lo, step, shape)


def support_mask(xi: np.ndarray, axes: GridAxes, dilation: int) -> np.ndarray:
    """Bool grid [n0..n5]: the 2^6 corners of every candidate's cell, dilated by ``dilation`` nodes."""
    from scipy.ndimage import binary_dilation

    lower, step, shape = np.array(axes.lower), np.array(axes.step), np.array(axes.shape)
    base = np.unique(np.floor((xi - lower) / step).astype(int), axis=0)  # [M, 6] cell origins
    corners = np.array(np.meshgrid(*[[0, 1]] * 6, indexing="ij")).reshape(6, -1).T  # [64, 6]
    idx = (base[:, None, :] + corners[None]).reshape(-1, 6)
    idx = idx[np.all((idx >= 0) & (idx < shape), axis=1)]
    mask = np.zeros(axes.shape, bool)
    mask[tuple(idx.T)] = True
    if dilation > 0:
        mask = binary_dilation(mask, structure=np.ones((3,) * 6, bool), iterations=dilation)
    return mask


def node_xi(indices: np.ndarray, axes: GridAxes) -> np.ndarray:
    """Coordinates [N, 6] of grid nodes with integer indices [N, 6]."""
    return np.asarray(axes.lower) + np.asarray(indices) * np.asarray(axes.step)
