"""Where the eef pose and gripper sit in a flat state vector (LeRobot's ``observation.state``).

One definition serves both directions: the demos stage reads poses out of a LeRobot dataset with it
(``demos.lerobot``: :meth:`StateLayout.decode`), and the policy stage and evaluate write poses into a LeRobot
policy's observation with it (``policy.state_layout``: :meth:`StateLayout.fill`). Both go through the
project's rotation conventions (:mod:`safeset.conventions`), so a decoded state filled back is the same
vector (quaternions with w >= 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from safeset.conventions import ORIENTATION_FORMATS, matrix_to_orientation, orientation_size, orientation_to_matrix
from safeset.errors import ConfigError


def check_layout(position_indices: list[int], orientation_indices: list[int], orientation_format: str,
                 gripper_indices: list[int], where: str) -> None:
    """Raise a :class:`ConfigError` naming ``where`` (the params section) if the indices cannot be a layout."""
    if orientation_format not in ORIENTATION_FORMATS:
        raise ConfigError(f"{where}.orientation_format must be one of {ORIENTATION_FORMATS}, got "
                          f"{orientation_format!r}")
    n_rot = orientation_size(orientation_format)
    if len(orientation_indices) != n_rot:
        raise ConfigError(f"{where}.orientation_indices must have {n_rot} entries for {orientation_format}, got "
                          f"{orientation_indices}")
    if len(position_indices) != 3:
        raise ConfigError(f"{where}.position_indices must have 3 entries, got {position_indices}")
    named = {"position_indices": position_indices, "orientation_indices": orientation_indices,
             "gripper_indices": gripper_indices}
    for name, idx in named.items():
        if any(i < 0 for i in idx):
            raise ConfigError(f"{where}.{name} must be non-negative, got {idx}")
    used = [i for idx in named.values() for i in idx]
    if len(set(used)) != len(used):
        raise ConfigError(f"{where}: position, orientation and gripper indices must be distinct, got {used}")


@dataclass
class StateLayout:
    """Where the eef pose and gripper go in a state vector (the layout of the dataset a policy was trained on)."""

    position_indices: list[int] = field(default_factory=lambda: [0, 1, 2])
    """Indices of the eef position (x, y, z), metres, in the world (robot base) frame."""
    orientation_indices: list[int] = field(default_factory=lambda: [3, 4, 5, 6])
    """Indices of the eef orientation, in `orientation_format`."""
    orientation_format: str = "quat_xyzw"
    """One of "quat_xyzw", "quat_wxyz" (4 indices) or "axis_angle" (3 indices, rotation vector, radians)."""
    gripper_indices: list[int] = field(default_factory=list)
    """Indices of the gripper state (the world's gripper command, in order)."""

    def __post_init__(self) -> None:
        check_layout(self.position_indices, self.orientation_indices, self.orientation_format,
                     self.gripper_indices, "state_layout")

    def indices(self) -> list[int]:
        return [*self.position_indices, *self.orientation_indices, *self.gripper_indices]

    def decode(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rotations [T, 3, 3], positions [T, 3], gripper [T, G]) from state vectors [T, S]; quaternions are
        normalised (:func:`safeset.conventions.normalize_quat` raises ValueError on one far from unit norm)."""
        R = orientation_to_matrix(state[:, self.orientation_indices], self.orientation_format)
        return R, state[:, self.position_indices], state[:, self.gripper_indices]

    def fill(self, world_from_eef: np.ndarray, gripper: np.ndarray, dim: int) -> np.ndarray:
        """State vectors [B, dim] float32 from eef poses [B, 4, 4] and gripper states [B, G]."""
        B = len(world_from_eef)
        gripper = np.asarray(gripper, np.float64).reshape(B, -1)
        if gripper.shape[1] < len(self.gripper_indices):
            raise ConfigError(f"state_layout.gripper_indices has {len(self.gripper_indices)} entries but the world "
                              f"gives {gripper.shape[1]} gripper values")
        state = np.zeros((B, dim), np.float64)
        state[:, self.position_indices] = world_from_eef[:, :3, 3]
        state[:, self.orientation_indices] = matrix_to_orientation(world_from_eef[:, :3, :3], self.orientation_format)
        state[:, self.gripper_indices] = gripper[:, :len(self.gripper_indices)]
        return state.astype(np.float32)
