"""The goal pose g and the grid's reference orientation R_ref, from the demos.

Convention: the goal *position* is the goal object's centre when the source records it (synthetic,
some MCAP/LeRobot sets), else the mean eef position at the grasp event. The reference orientation
R_ref is always the mean eef orientation at the grasp event, so that the grid's rotation coordinate
phi = Log(R_ref^T R) is small near the goal and far from the |phi| = pi cut of the logarithm.
The grasp event of an episode is the first frame at which the gripper has moved a set fraction of
its total travel from its starting value (gripper closing); without gripper travel, the last frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.demo_store import DemoDataset
from safeset.conventions import make_pose, matrix_to_quat, quat_to_matrix


@dataclass
class Goal:
    """The goal of the task in the robot base frame."""

    position: np.ndarray  # [3] goal point the camera must keep in view
    world_from_ref: np.ndarray  # [4, 4] eef pose at the grasp, averaged over demos (R_ref, p_grasp)
    source: str  # "object" (recorded object pose) or "grasp" (mean grasp position)
    grasp_frames: dict[str, int]  # episode name -> index of its grasp event

    @property
    def R_ref(self) -> np.ndarray:  # noqa: N802 (the paper's symbol)
        return self.world_from_ref[:3, :3]


def grasp_index(gripper: np.ndarray, fraction: float = 0.2) -> int:
    """Index of the grasp event in a gripper stream [T, G] (see module docstring)."""
    g = np.abs(np.asarray(gripper, np.float64).reshape(len(gripper), -1)).mean(axis=1)
    travel = np.abs(g - g[0])
    if travel.max() <= 1e-9:
        return len(g) - 1
    return int(np.argmax(travel >= fraction * travel.max()))


def average_quaternion(quats_xyzw: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Mean rotation of unit quaternions [N, 4] (x, y, z, w), insensitive to the sign of each q.

    Markley et al. 2007: the eigenvector of the largest eigenvalue of sum_i w_i q_i q_i^T.
    """
    q = np.asarray(quats_xyzw, np.float64)
    w = np.ones(len(q)) if weights is None else np.asarray(weights, np.float64)
    M = (q * w[:, None]).T @ q
    vals, vecs = np.linalg.eigh(M)
    mean = vecs[:, np.argmax(vals)]
    return mean if mean[3] >= 0 else -mean


def estimate_goal(ds: DemoDataset, episodes: list[str] | None = None) -> Goal:
    """The goal from the (training) episodes of ``ds``."""
    names = episodes if episodes is not None else ds.train or [e.name for e in ds.episodes]
    frames, positions, quats = {}, [], []
    for name in names:
        ep = ds.episode(name)
        t = grasp_index(ep.gripper)
        frames[name] = t
        positions.append(ep.world_from_eef[t, :3, 3])
        quats.append(matrix_to_quat(ep.world_from_eef[t, :3, :3]))
    R_ref = quat_to_matrix(average_quaternion(np.stack(quats)))
    grasp_p = np.mean(positions, axis=0)
    if ds.world_from_goal is not None:
        return Goal(np.asarray(ds.world_from_goal, float)[:3, 3].copy(), make_pose(R_ref, grasp_p), "object", frames)
    return Goal(grasp_p, make_pose(R_ref, grasp_p), "grasp", frames)
