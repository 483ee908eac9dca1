"""The closed-loop evaluation world: a kinematic eef in the synthetic tabletop, seen by its wrist camera.

The eef pose integrates the commanded world twist (v, omega) over dt, after clipping to the action
limits: p <- p + v dt, R <- Exp(omega dt) R (the same convention as the demos' actions). Each step
the ray-cast renderer produces the eye-in-hand image. Success: the eef within the position and
orientation tolerances of the grasp pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.synthetic import SceneConfig, TabletopScene
from safeset.conventions import make_pose, so3_exp, so3_log


@dataclass
class WorldConfig:
    """Kinematics, limits and success of the evaluation world."""

    horizon: int = 50
    """Control steps per rollout."""
    v_max: float = 0.25
    """Largest linear speed per axis (m/s)."""
    w_max: float = 1.0
    """Largest angular speed per axis (rad/s)."""
    success_pos_tol: float = 0.03
    """Success: eef within this distance of the grasp position (m)..."""
    success_rot_tol_deg: float = 15.0
    """...and within this angle of the grasp orientation."""

    def __post_init__(self) -> None:
        if self.horizon < 1 or self.v_max <= 0 or self.w_max <= 0:
            raise ValueError("world: horizon must be >= 1 and v_max, w_max > 0")

    @property
    def u_max(self) -> np.ndarray:
        return np.array([self.v_max] * 3 + [self.w_max] * 3)


class TabletopWorld:
    """One rollout's state: the eef pose in a (possibly cluttered) tabletop."""

    def __init__(self, scene_cfg: SceneConfig, eef_from_cam: np.ndarray, K: np.ndarray, image_size: tuple[int, int],
                 grasp: np.ndarray, dt: float, cfg: WorldConfig, gripper_in_view: bool = True,
                 extra_boxes: list | None = None):
        self.scene = TabletopScene(scene_cfg, eef_from_cam=eef_from_cam, gripper_in_view=gripper_in_view,
                                   extra_boxes=extra_boxes)
        self.eef_from_cam, self.K, self.size = eef_from_cam, K, image_size
        self.grasp, self.dt, self.cfg = grasp, dt, cfg
        self.world_from_eef = np.eye(4)

    def reset(self, world_from_eef: np.ndarray) -> None:
        self.world_from_eef = np.asarray(world_from_eef, float).copy()

    def observe(self) -> np.ndarray:
        """The wrist camera's image, uint8 [H, W, 3]."""
        return self.scene.render(self.world_from_eef @ self.eef_from_cam, self.K, *self.size, supersample=1).rgb

    def step(self, twist: np.ndarray) -> np.ndarray:
        """Apply a world twist [6] for one period (clipped to the limits); returns the applied twist."""
        u = np.clip(np.asarray(twist, float)[:6], -self.cfg.u_max, self.cfg.u_max)
        R = so3_exp(u[3:] * self.dt) @ self.world_from_eef[:3, :3]
        self.world_from_eef = make_pose(R, self.world_from_eef[:3, 3] + u[:3] * self.dt)
        return u

    def push(self, dp: np.ndarray, drot: np.ndarray) -> None:
        """An external disturbance: translate by dp [3] and rotate by the world rotation vector drot [3]."""
        self.world_from_eef = make_pose(so3_exp(drot) @ self.world_from_eef[:3, :3], self.world_from_eef[:3, 3] + dp)

    def success(self) -> bool:
        d = np.linalg.norm(self.world_from_eef[:3, 3] - self.grasp[:3, 3])
        ang = np.degrees(np.linalg.norm(so3_log(self.grasp[:3, :3].T @ self.world_from_eef[:3, :3])))
        return bool(d <= self.cfg.success_pos_tol and ang <= self.cfg.success_rot_tol_deg)
