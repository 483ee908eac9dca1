"""The closed-loop evaluation world: a kinematic eef in the synthetic tabletop, seen by its wrist camera.

The eef pose integrates the commanded world twist (v, omega) over dt, after clipping to the action
limits: p <- p + v dt, R <- Exp(omega dt) R (the same convention as the demos' actions). Each step
the ray-cast renderer produces the eye-in-hand image. Success: the eef within the position and
orientation tolerances of the grasp pose.

:class:`World` is the interface the evaluate stage drives; :class:`TabletopWorld` implements it here and
:class:`pipeline.robosuite_world.RobosuiteWorld` (optional, robosuite Lift) implements it there.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from safeset.conventions import make_pose, so3_exp, so3_log

if TYPE_CHECKING:
    from pipeline.synthetic import SceneConfig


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
        """The per-axis action limits [6] (v_max x3, w_max x3)."""
        return np.array([self.v_max] * 3 + [self.w_max] * 3)

    def reached(self, world_from_eef: np.ndarray, grasp: np.ndarray) -> bool:
        """True when the eef pose [4, 4] is within the success tolerances of ``grasp`` [4, 4]."""
        d, ang = pose_error(world_from_eef, grasp)
        return d <= self.success_pos_tol and ang <= self.success_rot_tol_deg


class World(Protocol):
    """What the evaluate stage needs of a world: a kinematic eef that integrates world twists exactly.

    Convention: ``world_from_eef`` [4, 4] in the frame of the safe set (the demos' world frame); a twist
    u = (v, omega) [6] (m/s, rad/s, both in the world frame) moves it for one period ``dt`` after clipping
    to ``cfg.u_max``: p <- p + v dt, R <- Exp(omega dt) R.
    """

    cfg: WorldConfig
    dt: float
    grasp: np.ndarray  # [4, 4] the pose success is measured against
    world_from_eef: np.ndarray  # [4, 4]

    def reset(self, world_from_eef: np.ndarray) -> None:
        """Start a rollout at ``world_from_eef`` [4, 4]."""
        ...

    def observe(self) -> np.ndarray:
        """The eye-in-hand image, uint8 [H, W, 3], top row first."""
        ...

    def step(self, twist: np.ndarray, gripper: np.ndarray | None = None) -> np.ndarray:
        """Apply a world twist [6] for one period; returns the applied (clipped) twist [6]."""
        ...

    def push(self, dp: np.ndarray, drot: np.ndarray) -> None:
        """An external disturbance: translate by dp [3] and rotate by the world rotation vector drot [3]."""
        ...

    def success(self) -> bool:
        """True when the eef is within the success tolerances of ``grasp``."""
        ...


def step_pose(world_from_eef: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """The pose [4, 4] after applying the world twist u [6] for dt: p + v dt, Exp(omega dt) R."""
    R = so3_exp(u[3:] * dt) @ world_from_eef[:3, :3]
    return make_pose(R, world_from_eef[:3, 3] + u[:3] * dt)


def push_pose(world_from_eef: np.ndarray, dp: np.ndarray, drot: np.ndarray) -> np.ndarray:
    """The pose [4, 4] after a disturbance: translated by dp [3], rotated by the world rotation vector drot [3]."""
    R = so3_exp(np.asarray(drot, float)) @ world_from_eef[:3, :3]
    return make_pose(R, world_from_eef[:3, 3] + np.asarray(dp, float))


def pose_error(world_from_eef: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    """(position error in m, rotation error in degrees) between two poses [4, 4]."""
    d = float(np.linalg.norm(world_from_eef[:3, 3] - target[:3, 3]))
    ang = float(np.degrees(np.linalg.norm(so3_log(target[:3, :3].T @ world_from_eef[:3, :3]))))
    return d, ang


class TabletopWorld:
    """One rollout's state: the eef pose in a (possibly cluttered) tabletop."""

    def __init__(self, scene_cfg: SceneConfig, eef_from_cam: np.ndarray, K: np.ndarray, image_size: tuple[int, int],
                 grasp: np.ndarray, dt: float, cfg: WorldConfig, gripper_in_view: bool = True,
                 extra_boxes: list | None = None):
        from pipeline.synthetic import TabletopScene  # open3d: only the tabletop world needs it

        self.scene = TabletopScene(scene_cfg, eef_from_cam=eef_from_cam, gripper_in_view=gripper_in_view,
                                   extra_boxes=extra_boxes)
        self.eef_from_cam, self.K, self.size = eef_from_cam, K, image_size
        self.grasp, self.dt, self.cfg = grasp, dt, cfg
        self.world_from_eef = np.eye(4)

    def reset(self, world_from_eef: np.ndarray) -> None:
        """Start a rollout at ``world_from_eef`` [4, 4]."""
        self.world_from_eef = np.asarray(world_from_eef, float).copy()

    def observe(self) -> np.ndarray:
        """The wrist camera's image, uint8 [H, W, 3]."""
        return self.scene.render(self.world_from_eef @ self.eef_from_cam, self.K, *self.size, supersample=1).rgb

    def step(self, twist: np.ndarray, gripper: np.ndarray | None = None) -> np.ndarray:
        """Apply a world twist [6] for one period (clipped to the limits); returns the applied twist.

        ``gripper`` is accepted for the :class:`World` interface; the rendered fingers do not move.
        """
        u = np.clip(np.asarray(twist, float)[:6], -self.cfg.u_max, self.cfg.u_max)
        self.world_from_eef = step_pose(self.world_from_eef, u, self.dt)
        return u

    def push(self, dp: np.ndarray, drot: np.ndarray) -> None:
        """An external disturbance: translate by dp [3] and rotate by the world rotation vector drot [3]."""
        self.world_from_eef = push_pose(self.world_from_eef, dp, drot)

    def success(self) -> bool:
        """True when the eef is within the position and orientation tolerances of the grasp pose."""
        return self.cfg.reached(self.world_from_eef, self.grasp)
