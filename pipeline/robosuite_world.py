"""An optional evaluation world: robosuite's Lift task behind the :class:`World` interface.

For users whose demos are robomimic-format files from robosuite Lift (the ``robomimic`` demo source): the
policy sees the rendered ``robot0_eye_in_hand`` image of the real scene (Panda arm, table, cube).

Control ``osc`` (physics): robosuite's own OSC_POSE controller (the Panda's ``BASIC`` composite controller,
delta input in the base frame) and MuJoCo's physics run every step; the policy's actions are robomimic's
([dx, dy, dz, dax, day, daz] in [-1, 1] times the controller's ``output_max``, 0.05 m / 0.5 rad per step,
then the gripper, -1 open / +1 closed), success is the environment's own check (cube lifted), and the
policy observes the finger joints (``robot0_gripper_qpos``) as the demos recorded them. The world speaks
twists like every world (:meth:`policy_action` converts a robomimic action into one, :meth:`step` back);
the evaluate stage filters the delta-pose action (``action_model`` "delta_pose", dt the control period).
OSC is compliant: the realized motion departs from the command, and :attr:`tracking_error` measures by
how much each step (position m, rotation rad, against the commanded successor), so the stored h of the
*realized* poses is what evaluate reports. Starts and pushes are pose jumps: the arm's joints are set by
the IK below (at rest), then physics resumes.

Control ``kinematic`` (checking the filter alone): the eef follows the commanded twist exactly, as in
:class:`pipeline.world.TabletopWorld`. Each step the target pose is integrated from the twist (p + v dt, Exp(omega dt) R,
:func:`pipeline.world.step_pose`) and the arm joints are set to it by damped least-squares inverse
kinematics on the MuJoCo model (no physics step; the cube stays where it was placed). Why not robosuite's
OSC_POSE delta controller: the CBF filter's guarantee holds for x' = u, and OSC is a compliant torque
controller whose tracking lags and overshoots the command (and scales and clips its delta input), so a
violation would mix the filter's error with the controller's. Kinematic teleporting keeps the twist
semantics exact up to the IK residual, which every step checks (:attr:`RobosuiteWorld.ik_error`); when
a target is out of reach (joint limits) the eef stops at the nearest reachable pose and h is measured
there, so nothing is hidden.

Frame (``Convention:``): the eef pose is the one the robomimic reader stores, so a safe set built from
those demos applies unchanged: position ``robot0_eef_pos`` (the gripper's grip site in MuJoCo's world
frame) and orientation ``robot0_eef_quat`` (the hand body's orientation, robosuite <= 1.5's key) or, with
``quat_key: robot0_eef_quat_site``, the grip site's. Images are flipped to top row first.

Needs the ``sim`` extra (``robosuite==1.5.2``, ``mujoco==3.3.7``) and, without a display,
``MUJOCO_GL=egl``; this module imports robosuite only when a world is built.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.robosuite_objects import (
    GRIPPER_OPEN_CMD,
    SETTLE_STEPS,
    check_distractors,
    close,
    make_lift,
    render,
    settle_gripper,
)
from pipeline.world import WorldConfig, pose_error, push_pose, step_pose
from safeset.conventions import invert_pose, make_pose, so3_exp, so3_log
from safeset.errors import ConfigError

QUAT_KEYS = ("robot0_eef_quat", "robot0_eef_quat_site")
CONTROLS = ("kinematic", "osc")
FRAMES = ("world", "object")
_IK_STEP_M, _IK_STEP_RAD = 0.03, 0.15  # largest task-space step of one IK iteration
_OOD_TRIES = 20


def grasp_orientation(R_down: np.ndarray, cube_R: np.ndarray) -> np.ndarray:
    """``R_down`` [3, 3] turned about the vertical to the nearest pair of faces of a cube with orientation
    ``cube_R`` [3, 3] (a cube looks the same every 90 degrees)."""
    turn = np.arctan2(cube_R[1, 0], cube_R[0, 0]) - np.arctan2(R_down[1, 0], R_down[0, 0])
    turn = (turn + np.pi / 4) % (np.pi / 2) - np.pi / 4
    return so3_exp(np.array([0.0, 0.0, turn])) @ R_down


def world_from_camera(d: Any, cam: int) -> np.ndarray:
    """MuJoCo camera ``cam``'s pose [4, 4] in OpenCV axes (MuJoCo cameras look along -z with y up); the camera
    poses come from mj_camlight, so run mj_forward first."""
    return make_pose(np.asarray(d.cam_xmat[cam], float).reshape(3, 3) @ np.diag([1.0, -1.0, -1.0]),
                     np.asarray(d.cam_xpos[cam], float))


@dataclass
class RobosuiteConfig:
    """The robosuite Lift world of the evaluate stage's ``robosuite`` backend."""

    env_name: str = "Lift"
    """robosuite environment (single-arm, one cube: Lift)."""
    robot: str = "Panda"
    """Robot name as robosuite spells it."""
    camera: str = "robot0_eye_in_hand"
    """The policy's camera."""
    width: int = 84
    """Image width (px); robomimic's image datasets use 84."""
    height: int = 84
    """Image height (px)."""
    control_freq: float = 20.0
    """Control rate (Hz): dt = 1 / control_freq (robomimic's Lift demos were recorded at 20 Hz)."""
    quat_key: str = "robot0_eef_quat"
    """Which orientation defines the eef frame: robot0_eef_quat (hand body) or robot0_eef_quat_site."""
    env_seed: int = 0
    """Seed robosuite's generator is created with (each rollout reseeds it from the evaluation seed)."""
    ood_start_offset: tuple[float, float] = (0.06, 0.12)
    """OOD-I: the start moves this far (m) from the robot's randomized home, in a random upward direction."""
    ood_start_rotation_deg: float = 15.0
    """OOD-I: and turns by this much about a random axis."""
    ik_tol: float = 1e-5
    """IK converges when position (m) and rotation (rad) errors are below this."""
    ik_max_iters: int = 200
    """IK iterations per pose."""
    ik_damping: float = 1e-3
    """Damped least-squares lambda (keeps steps bounded near singularities)."""
    control: str = "kinematic"
    """"osc": robosuite's OSC_POSE controller and physics, robomimic's actions, the env's own success check;
    "kinematic": the eef follows the twist exactly (IK, no physics), success is reaching the grasp pose."""
    frame: str = "world"
    """The frame poses and twists are spoken in: "world" (MuJoCo's, as the robomimic reader stores poses by
    default) or "object" (the cube's pose when the episode starts, as the reader stores them with
    ``demos.robomimic.object_pos_key: cube_pos`` / ``object_quat_key: cube_quat``)."""
    actions_frame: str = "as_recorded"
    """osc: the axes of the policy's delta-pose actions: "as_recorded" (the robot base's, as robomimic records
    them) or "object" (the frame's, as the reader stores them with ``demos.robomimic.object_frame_actions``)."""
    clutter: tuple[str, ...] = ("cube",)
    """The cluttered condition's distractors (:data:`pipeline.robosuite_objects.DISTRACTORS`): a second cube."""
    novel_objects: tuple[str, ...] = ("can", "lemon")
    """OOD-II and OOD-III's distractors: objects no demo showed."""
    settle_steps: int = SETTLE_STEPS
    """osc: at every start the arm holds still with the gripper opening for up to this many control steps, until
    the fingers stop moving, as the robosuite demos do before they record (``robosuite_demos.settle_steps``).
    robosuite resets the fingers half open, where they stop when they close on the cube."""

    def __post_init__(self) -> None:
        if self.frame not in FRAMES:
            raise ConfigError(f"robosuite.frame must be one of {list(FRAMES)}, got {self.frame!r}")
        if self.actions_frame not in ("as_recorded", "object"):
            raise ConfigError(f"robosuite.actions_frame must be as_recorded or object, got {self.actions_frame!r}")
        if self.actions_frame == "object" and self.frame != "object":
            raise ConfigError("robosuite.actions_frame 'object' needs robosuite.frame 'object'")
        self.clutter = check_distractors(self.clutter, "robosuite.clutter")
        self.novel_objects = check_distractors(self.novel_objects, "robosuite.novel_objects")
        if self.control not in CONTROLS:
            raise ConfigError(f"robosuite.control must be one of {list(CONTROLS)}, got {self.control!r}")
        if self.quat_key not in QUAT_KEYS:
            raise ConfigError(f"robosuite.quat_key must be one of {list(QUAT_KEYS)}, got {self.quat_key!r}")
        if self.settle_steps < 0:
            raise ConfigError(f"robosuite.settle_steps must be >= 0, got {self.settle_steps}")
        if self.width < 1 or self.height < 1 or self.control_freq <= 0:
            raise ConfigError(f"robosuite: width, height and control_freq must be > 0, got {self.width}, "
                              f"{self.height}, {self.control_freq}")
        if self.ik_tol <= 0 or self.ik_max_iters < 1 or self.ik_damping < 0:
            raise ConfigError(f"robosuite: ik_tol > 0, ik_max_iters >= 1, ik_damping >= 0 needed, got "
                              f"{self.ik_tol}, {self.ik_max_iters}, {self.ik_damping}")
        lo, hi = self.ood_start_offset
        if not 0 <= lo <= hi:
            raise ConfigError(f"robosuite.ood_start_offset must be 0 <= low <= high, got {self.ood_start_offset}")


class RobosuiteWorld:
    """robosuite Lift with a kinematic eef: the :class:`pipeline.world.World` interface.

    Frame ``object`` (:attr:`RobosuiteConfig.frame`): every pose in and out (starts, :attr:`world_from_eef`,
    :attr:`grasp`, :meth:`reset`) is relative to the cube's pose F when the episode starts (robosuite places the
    cube anew at each reset), and every twist (:meth:`step`, :meth:`policy_action`, :attr:`u_box`, pushes) is
    in F's axes: a twist (v, w) in F is (R_F v, R_F w) in the world, which integrates to the same successor.
    :attr:`u_box` is then the largest box in F's axes whose every twist stays inside the world's box, so the
    world never clips what the filter returns.

    Attributes:
        grasp: [4, 4] this episode's grasp pose: the eef frame at the cube centre, the home (gripper down)
            orientation turned about the vertical to the nearest pair of cube faces.
        ik_error: (m, rad) residual of the last IK solve; ``max_ik_error`` the largest since :meth:`reset`.
    """

    def __init__(self, cfg: RobosuiteConfig, world_cfg: WorldConfig, distractors: tuple[str, ...] = ()):
        os.environ.setdefault("MUJOCO_GL", "egl")
        try:
            import mujoco
            import robosuite
        except ImportError as exc:
            raise ImportError("evaluate.backend 'robosuite' needs the sim extra: pip install 'safeset[sim]' "
                              "(robosuite==1.5.2, mujoco==3.3.7)") from exc
        self._mj = mujoco
        self.cfg, self.rs_cfg = world_cfg, cfg
        self.dt = 1.0 / cfg.control_freq
        extra: dict[str, Any] = {}
        if cfg.control == "osc":
            from robosuite.controllers import load_composite_controller_config

            extra["controller_configs"] = load_composite_controller_config(controller="BASIC", robot=cfg.robot)
        kwargs = dict(robots=cfg.robot, has_renderer=False, has_offscreen_renderer=True, use_camera_obs=False,
                      camera_names=cfg.camera, camera_heights=cfg.height, camera_widths=cfg.width,
                      control_freq=cfg.control_freq, hard_reset=False, seed=cfg.env_seed, **extra)
        self.distractors = check_distractors(distractors, "robosuite world")
        if self.distractors and cfg.env_name != "Lift":
            raise ConfigError(f"robosuite: distractors {list(self.distractors)} are placed in Lift only, not "
                              f"{cfg.env_name}")
        self.env: Any = make_lift(self.distractors, **kwargs) if self.distractors else robosuite.make(cfg.env_name, **kwargs)
        self.env.reset()
        robot = self.env.robots[0]
        arm = robot.arms[0]
        self.action_model = "delta_pose" if cfg.control == "osc" else "twist"
        self.out_max = np.full(6, np.inf)
        if cfg.control == "osc":
            part = robot.composite_controller.part_controllers[arm]
            if part.input_type != "delta" or part.input_ref_frame != "base":
                raise ConfigError(f"robosuite: the arm controller takes {part.input_type} input in the "
                                  f"{part.input_ref_frame} frame; control 'osc' needs OSC_POSE's delta input in the "
                                  "base frame")
            self.out_max = np.broadcast_to(np.asarray(part.output_max, float), (6,)).copy()
        # osc: the gripper command that opens (robomimic's -1); kinematic: evaluate's opening width.
        self.gripper_open = np.array([GRIPPER_OPEN_CMD]) if cfg.control == "osc" else None
        self._grip_cmd = GRIPPER_OPEN_CMD
        self.tracking_error = (0.0, 0.0)
        self.m, self.d = self.env.sim.model._model, self.env.sim.data._data
        self._qpos = np.asarray(robot._ref_joint_pos_indexes)
        self._dof = np.asarray(robot._ref_joint_vel_indexes)
        self._grip_qpos = np.asarray(robot._ref_gripper_joint_pos_indexes[arm])
        self._site = int(robot.eef_site_id[arm])
        self._hand = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_BODY, robot.robot_model.eef_name[arm])
        self._lo, self._hi = self._joint_range(self._qpos)
        self._grip_lo, self._grip_hi = self._joint_range(self._grip_qpos)
        base = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_BODY, robot.robot_model.root_body)
        if cfg.control == "osc" and not np.allclose(self.d.xmat[base], np.eye(3).ravel(), atol=1e-6):
            raise ConfigError("robosuite: the robot base is rotated in the world; control 'osc' takes OSC's "
                              "base-frame deltas as world-frame ones")
        self._cam = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_CAMERA, cfg.camera)
        if self._cam < 0:
            raise ConfigError(f"robosuite.camera {cfg.camera!r} is not a camera of {cfg.env_name}")
        self._home_q = np.asarray(robot.init_qpos, float)
        self._set_q(self._home_q)
        self._home_R = self._eef()[:3, :3]
        self._F = np.eye(4)  # world_from_frame: the identity, or the cube's pose at the episode's start
        self._F_inv = np.eye(4)  # its inverse, set with it (read every step)
        self._grasp_w = np.eye(4)
        self.ik_error, self.max_ik_error = (0.0, 0.0), (0.0, 0.0)
        self._pose_w = self._eef()
        self._new_grasp()

    # --- state ---------------------------------------------------------------------------------------------

    @property
    def world_from_eef(self) -> np.ndarray:
        """The eef pose [4, 4] in the world's frame (:attr:`RobosuiteConfig.frame`)."""
        return self._F_inv @ self._pose_w

    @property
    def grasp(self) -> np.ndarray:
        """This episode's grasp pose [4, 4] in the world's frame (see the class docstring)."""
        return self._F_inv @ self._grasp_w

    def _to_world(self, twist: np.ndarray) -> np.ndarray:
        R = self._F[:3, :3]
        return np.concatenate([R @ twist[:3], R @ twist[3:6]])

    def _to_frame(self, twist: np.ndarray) -> np.ndarray:
        R = self._F[:3, :3]
        return np.concatenate([R.T @ twist[:3], R.T @ twist[3:6]])

    def _joint_range(self, qpos_idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) limits of the joints at qpos addresses ``qpos_idx``."""
        jnt = [int(np.flatnonzero(self.m.jnt_qposadr == a)[0]) for a in qpos_idx]
        return self.m.jnt_range[jnt, 0], self.m.jnt_range[jnt, 1]

    def _set_q(self, q: np.ndarray) -> None:
        self.d.qpos[self._qpos] = q
        self.d.qvel[:] = 0.0
        self._mj.mj_kinematics(self.m, self.d)

    def _eef(self) -> np.ndarray:
        """The eef pose [4, 4] in the robomimic reader's convention, from the current kinematics."""
        R = (self.d.xmat[self._hand] if self.rs_cfg.quat_key == "robot0_eef_quat" else self.d.site_xmat[self._site])
        return make_pose(np.asarray(R, float).reshape(3, 3), np.asarray(self.d.site_xpos[self._site], float))

    def _new_grasp(self) -> None:
        """The grasp pose of the cube where robosuite placed it (see the class docstring)."""
        cube = self.env.cube_body_id
        cube_R = np.asarray(self.d.xmat[cube], float).reshape(3, 3)
        self._grasp_w = make_pose(grasp_orientation(self._home_R, cube_R), np.asarray(self.d.xpos[cube], float))
        if self.rs_cfg.frame == "object":
            self._F = make_pose(cube_R, np.asarray(self.d.xpos[cube], float))
            self._F_inv = invert_pose(self._F)

    def _solve_ik(self, target: np.ndarray) -> None:
        """Set the arm joints so that the eef reaches ``target`` [4, 4] (damped least squares, joint limits)."""
        mj, cfg = self._mj, self.rs_cfg
        jp, jr = np.zeros((3, self.m.nv)), np.zeros((3, self.m.nv))
        q = self.d.qpos[self._qpos].copy()
        err = np.zeros(6)
        for _ in range(cfg.ik_max_iters):
            cur = self._eef()
            err[:3] = target[:3, 3] - cur[:3, 3]
            err[3:] = so3_log(target[:3, :3] @ cur[:3, :3].T)  # world-frame rotation error
            if max(np.linalg.norm(err[:3]), np.linalg.norm(err[3:])) < cfg.ik_tol:
                break
            mj.mj_jac(self.m, self.d, jp, jr, self.d.site_xpos[self._site], self._hand)
            J = np.concatenate([jp[:, self._dof], jr[:, self._dof]])  # [6, 7]
            # Far targets (a reset, a push) are approached in bounded steps, where the linearization holds.
            e = err.copy()
            e[:3] *= min(1.0, _IK_STEP_M / max(np.linalg.norm(e[:3]), 1e-12))
            e[3:] *= min(1.0, _IK_STEP_RAD / max(np.linalg.norm(e[3:]), 1e-12))
            dq = J.T @ np.linalg.solve(J @ J.T + cfg.ik_damping**2 * np.eye(6), e)
            q = np.clip(q + dq, self._lo, self._hi)
            self._set_q(q)
        cur = self._eef()
        d, ang = pose_error(cur, target)
        self.ik_error = d, float(np.deg2rad(ang))
        self.max_ik_error = tuple(max(a, b) for a, b in zip(self.max_ik_error, self.ik_error, strict=True))
        self._pose_w = cur

    # --- the World interface -------------------------------------------------------------------------------

    def sample_start(self, rng: np.random.Generator, ood: bool = False) -> np.ndarray:
        """A new episode: robosuite's randomized reset (cube placement, joint noise) from ``rng``; osc: then the
        fingers open (:attr:`RobosuiteConfig.settle_steps`).

        Returns the start ``world_from_eef`` [4, 4]: the robot's randomized home, or for ``ood`` that pose
        moved by :attr:`RobosuiteConfig.ood_start_offset` in a random upward direction and turned by
        ``ood_start_rotation_deg`` about a random axis, resampled until the arm can reach it (IK
        converges). Also sets :attr:`grasp` for the new cube and, in the object frame, the frame itself.
        """
        # robosuite's placement sampler and joint noise share env.rng: reseed it in place.
        self.env.rng.bit_generator.state = np.random.default_rng(rng.integers(2**63)).bit_generator.state
        obs = self.env.reset()
        if self.rs_cfg.control == "osc":  # the fingers open as in the demos (robosuite resets them half open)
            settle_gripper(self.env, obs, self.rs_cfg.settle_steps)
            self._mj.mj_kinematics(self.m, self.d)
        self._new_grasp()
        start = self._eef()
        if not ood:
            return self._F_inv @ start
        home_q = self.d.qpos[self._qpos].copy()
        for _ in range(_OOD_TRIES):  # only starts the arm can reach: IK must converge to them
            direction = rng.normal(size=3)
            direction[2] = abs(direction[2])
            direction /= np.linalg.norm(direction)
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            rot = so3_exp(axis * np.deg2rad(self.rs_cfg.ood_start_rotation_deg))
            offset = rng.uniform(*self.rs_cfg.ood_start_offset) * direction
            cand = make_pose(rot @ start[:3, :3], start[:3, 3] + offset)
            self._solve_ik(cand)
            if self._converged():
                return self._F_inv @ cand
            self._set_q(home_q)
        raise RuntimeError(f"robosuite: no reachable OOD start in {_OOD_TRIES} tries; lower "
                           f"robosuite.ood_start_offset {self.rs_cfg.ood_start_offset}")

    def _converged(self) -> bool:
        return max(self.ik_error) < 10 * self.rs_cfg.ik_tol

    def reset(self, world_from_eef: np.ndarray) -> None:
        """Start a rollout at ``world_from_eef`` [4, 4] (IK from the current joints, at rest; the cube stays)."""
        self.max_ik_error = (0.0, 0.0)
        self._grip_cmd, self.tracking_error = GRIPPER_OPEN_CMD, (0.0, 0.0)
        self._solve_ik(self._F @ np.asarray(world_from_eef, float))
        self.max_ik_error = (0.0, 0.0)  # the start's own residual is reported by ik_error, not the rollout's

    def observe(self) -> np.ndarray:
        """The eye-in-hand image, uint8 [H, W, 3], top row first (robosuite renders bottom row first)."""
        self._mj.mj_forward(self.m, self.d)
        img = render(self.env, width=self.rs_cfg.width, height=self.rs_cfg.height, camera_name=self.rs_cfg.camera)
        return np.ascontiguousarray(img[::-1])

    @property
    def u_box(self) -> np.ndarray:
        """The per-axis twist limits [6]: the world's, and in osc also OSC's largest step per period; in the
        object frame the largest box in its axes that the world's box contains (the class docstring)."""
        box = np.minimum(self.cfg.u_max, self.out_max / self.dt)
        if self.rs_cfg.frame == "world":
            return box
        A = np.abs(self._F[:3, :3])  # |R_F| b <= a, axis by axis, for every twist of the frame's box b
        return np.concatenate([np.full(3, np.min(box[:3] / A.sum(axis=1))), np.full(3, np.min(box[3:] / A.sum(axis=1)))])

    def policy_action(self, action: np.ndarray) -> np.ndarray:
        """The world twist [6] and gripper command of a policy action as the demos recorded it: osc, robomimic's
        normalised delta pose (times ``output_max`` per period) and gripper; kinematic, already a twist."""
        a = np.asarray(action, float)
        if self.rs_cfg.control != "osc":
            return a
        u = a[:6] * self.out_max / self.dt
        if self.rs_cfg.actions_frame == "object":  # already in the frame's axes
            return np.concatenate([u, a[6:]])
        # robomimic's deltas are in the robot's base (the world's axes): into the frame's axes.
        return np.concatenate([self._to_frame(u), a[6:]])

    def gripper_state(self, command: np.ndarray) -> np.ndarray:
        """What the policy observes of the gripper: osc, the finger joints (``robot0_gripper_qpos``);
        kinematic, the last command."""
        if self.rs_cfg.control != "osc":
            return command
        return np.asarray(self.d.qpos[self._grip_qpos], float).copy()

    def step(self, twist: np.ndarray, gripper: np.ndarray | None = None) -> np.ndarray:
        """Apply a world twist [6] for one period (clipped to the limits); returns the applied twist.

        kinematic: ``gripper`` [1], the opening width (m), sets the two finger joints (half each, clipped to
        range). osc: the twist is sent to OSC_POSE as the delta u dt (normalised by ``output_max``) with the
        gripper command [1] (-1 open, +1 closed; the last one if None), and physics runs one control period;
        :attr:`tracking_error` is then the realized pose's distance from the commanded successor.
        """
        u = np.clip(np.asarray(twist, float)[:6], -self.u_box, self.u_box)
        u_w = self._to_world(u)
        target = step_pose(self._pose_w, u_w, self.dt)
        if self.rs_cfg.control == "osc":
            if gripper is not None:
                self._grip_cmd = float(np.clip(np.asarray(gripper, float).ravel()[0], -1.0, 1.0))
            self.env.step(np.concatenate([u_w * self.dt / self.out_max, [self._grip_cmd]]))
            self._mj.mj_kinematics(self.m, self.d)  # robosuite's last physics step leaves xpos one step behind
            self._pose_w = self._eef()
            d, ang = pose_error(self._pose_w, target)
            self.tracking_error = d, float(np.deg2rad(ang))
            return u
        self._solve_ik(target)
        self.tracking_error = self.ik_error  # kinematic: only the IK residual
        if gripper is not None and len(self._grip_qpos) == 2:
            half = float(np.asarray(gripper).ravel()[0]) / 2
            self.d.qpos[self._grip_qpos] = np.clip([half, -half], self._grip_lo, self._grip_hi)
        return u

    def push(self, dp: np.ndarray, drot: np.ndarray) -> None:
        """An external disturbance: translate by dp [3] and rotate by the rotation vector drot [3] (the frame's
        axes)."""
        R = self._F[:3, :3]
        self._solve_ik(push_pose(self._pose_w, R @ np.asarray(dp, float), R @ np.asarray(drot, float)))

    def success(self) -> bool:
        """osc: the environment's own success check (the cube lifted); kinematic: the eef within the position
        and orientation tolerances of the grasp pose."""
        if self.rs_cfg.control == "osc":
            return bool(self.env._check_success())
        return self.cfg.reached(self._pose_w, self._grasp_w)

    def eef_from_cam(self) -> np.ndarray:
        """The camera mount [4, 4] in OpenCV axes (MuJoCo cameras look along -z with y up)."""
        self._mj.mj_forward(self.m, self.d)
        return invert_pose(self._eef()) @ world_from_camera(self.d, self._cam)

    def close(self) -> None:
        """Free the renderer (in its own GL context: :func:`pipeline.robosuite_objects.close`)."""
        close(self.env)
