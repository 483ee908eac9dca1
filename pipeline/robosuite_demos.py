"""Scripted robosuite Lift demos, written as a robomimic HDF5 file (plus the simulator's ground truth).

    python -m stages.robosuite_demos --demos.out inputs/lift.hdf5 --demos.n-demos 20 --demos.width 128

robosuite's own physics and its OSC_POSE controller (the composite ``BASIC`` controller of the Panda) run
every step; a scripted expert commands delta-pose actions as robomimic records them ([dx, dy, dz, dax, day,
daz] in [-1, 1], scaled by the controller's ``output_max`` 0.05 m / 0.5 rad per step, then the gripper, -1
open / +1 closed). Each demo:

0. **settle** (not recorded): hold still while the gripper opens fully (robosuite resets it half open);
1. **turn**: from robosuite's randomized start (cube placement, joint noise), move by a random offset and
   turn by ``start_rotation_deg`` about a random axis: scripted reaches otherwise barely rotate, and SfM and
   hand-eye calibration need rotation between views. The turn goes to a random target, so no policy can
   predict it from what it observes; ``start_rotation_deg: 0`` with ``start_offset_m: [0, 0]`` records no turn,
   and every recorded action is then a function of the eef pose relative to the cube and the gripper (what a
   policy that observes them can learn);
2. **approach** above the cube (``pregrasp_height``) with the grasp orientation (the start's gripper-down
   orientation turned about the vertical to the nearest pair of cube faces);
3. **descend** to the cube, **close** the gripper, **lift** until the environment's own success check (cube
   above the table) holds for ``hold_steps`` steps.

A demo that does not succeed within ``max_steps`` is dropped and another is drawn (the count is reported).

Layout written (robomimic's documented dataset structure, what :mod:`pipeline.sources.robomimic` reads)::

    data/                       attrs: env_args (JSON: env_name, type 1, env_kwargs), total
      demo_<i>/                 attrs: num_samples, model_file (MJCF XML)
        obs/robot0_eye_in_hand_image   [T, H, W, 3] uint8, as robosuite renders it (upside down)
        obs/robot0_eef_pos, robot0_eef_quat, robot0_eef_quat_site, robot0_gripper_qpos, cube_pos, cube_quat
        actions [T, 7]  rewards [T]  dones [T]  states [T, S] (MuJoCo state, for replay)
    mask/train, mask/valid      [N] bytes demo names (``valid_fraction`` of the demos, spread evenly)

Beside it, ``<out>.truth.json``: the simulator's ground truth, for checking estimates only (the pipeline
must not read it unless told): K of the camera at the recorded size and its lens (``model`` pinhole, empty
``D``: MuJoCo renders a pinhole), the camera mount ``eef_from_cam``
(OpenCV axes; eef frame = ``robot0_eef_pos`` + ``robot0_eef_quat``, as the reader and
:class:`pipeline.robosuite_world.RobosuiteWorld` define it), the robot base pose and the control period.

And ``<out>.mask.png``: the pixels that show the robot (fingers, hand) in any recorded frame, from MuJoCo's
segmentation render, top row first; give it to sfm and splat as their gripper mask (``sfm.mask.source: file``).

Written atomically: the file, then its mask and sidecar, each appears complete or not at all.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.io import atomic_output, to_jsonable
from pipeline.robosuite_objects import GRIPPER_OPEN_CMD, SETTLE_STEPS, close, make_current, render, settle_gripper
from pipeline.robosuite_world import grasp_orientation, world_from_camera
from pipeline.sources.common import intrinsics_from_fovy
from safeset.conventions import make_pose, pose_from_pos_quat, so3_exp, so3_log
from safeset.errors import ConfigError

log = logging.getLogger("safeset.robosuite_demos")

CAMERA = "robot0_eye_in_hand"
OBS_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_eef_quat_site", "robot0_gripper_qpos", "cube_pos",
            "cube_quat")
GRIPPER_CLOSED = 1.0


@dataclass
class LiftDemosConfig:
    """Scripted robosuite Lift demos into a robomimic HDF5 file."""

    out: Path = Path("inputs/lift/lift.hdf5")
    """The robomimic file to write (``<out>.truth.json`` is written beside it)."""
    n_demos: int = 20
    """Successful demos to write."""
    width: int = 128
    """Image width (px) of the eye-in-hand camera."""
    height: int = 128
    """Image height (px)."""
    control_freq: float = 20.0
    """Control rate (Hz), robosuite's and robomimic's default."""
    seed: int = 0
    """Seed of the placements, the joint noise and the scripted turns (demo i uses seed + attempt i)."""
    valid_fraction: float = 0.2
    """Fraction of the demos listed in ``mask/valid`` (the rest in ``mask/train``)."""
    start_rotation_deg: float = 25.0
    """The turn phase rotates the gripper by this much about a random axis (0, with ``start_offset_m`` [0, 0]:
    no turn phase)."""
    start_offset_m: tuple[float, float] = (0.03, 0.08)
    """The turn phase moves the gripper by a distance in this range, in a random upward direction."""
    pregrasp_height: float = 0.08
    """Height (m) above the cube centre of the approach target."""
    max_speed: float = 0.25
    """Largest commanded eef speed (m/s) of the scripted expert."""
    max_angular_speed: float = 1.0
    """Largest commanded eef angular speed (rad/s)."""
    close_steps: int = 12
    """Steps the gripper closes for before lifting."""
    hold_steps: int = 5
    """Steps the environment's success check must hold before the demo ends."""
    settle_steps: int = SETTLE_STEPS
    """Before recording, the arm holds still with the gripper opening for up to this many steps, until the
    fingers stop moving (robosuite resets them half open)."""
    max_steps: int = 300
    """A demo still not successful after this many steps is dropped."""
    max_attempts_factor: int = 3
    """Give up (an error) after ``n_demos * max_attempts_factor`` attempts."""

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        if self.n_demos < 1 or self.width < 8 or self.height < 8 or not self.control_freq > 0:
            raise ConfigError(f"robosuite_demos: n_demos >= 1, width and height >= 8 and control_freq > 0 needed, "
                              f"got {self.n_demos}, {self.width}x{self.height}, {self.control_freq}")
        if not 0.0 <= self.valid_fraction < 1.0:
            raise ConfigError(f"robosuite_demos.valid_fraction must be in [0, 1), got {self.valid_fraction}")
        lo, hi = self.start_offset_m
        if not 0.0 <= lo <= hi:
            raise ConfigError(f"robosuite_demos.start_offset_m must be 0 <= low <= high, got {self.start_offset_m}")
        if not (self.max_speed > 0 and self.max_angular_speed > 0):
            raise ConfigError("robosuite_demos.max_speed and max_angular_speed must be > 0")


def make_env(cfg: LiftDemosConfig, seed: int) -> tuple[Any, dict]:
    """robosuite Lift with the Panda's BASIC composite controller (OSC_POSE arm, delta input in the base frame)
    and the eye-in-hand camera; returns (env, the env_kwargs robomimic records)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import robosuite
        from robosuite.controllers import load_composite_controller_config
    except ImportError as exc:
        raise ImportError("robosuite demos need the sim extra and robosuite (bash scripts/setup.sh installs both)") \
            from exc
    controller = load_composite_controller_config(controller="BASIC", robot="Panda")
    kwargs = {"robots": "Panda", "controller_configs": controller, "has_renderer": False,
              "has_offscreen_renderer": True, "use_camera_obs": True, "use_object_obs": True,
              "camera_names": CAMERA, "camera_heights": cfg.height, "camera_widths": cfg.width,
              "control_freq": cfg.control_freq, "reward_shaping": False, "ignore_done": True,
              # A hard reset builds a new simulator and GL context and leaves the old one to the garbage
              # collector, which frees its GL objects in the new, current context: the rest of that demo's
              # frames came out garbage (demo_0 of 40, from its 4th frame). One context for the whole run.
              "hard_reset": False}
    env = robosuite.make("Lift", **kwargs, seed=seed)
    return env, kwargs


def _arm(env: Any) -> dict:
    """The arm controller's settings (the action scale)."""
    part = env.robots[0].composite_controller.part_controllers["right"]
    out_max = np.broadcast_to(np.asarray(part.output_max, float), (6,)).copy()
    if part.input_type != "delta" or np.any(np.asarray(part.input_max) != 1):
        raise RuntimeError(f"robosuite's arm controller is {part.input_type} with input_max {part.input_max}: the "
                           "scripted expert writes delta actions in [-1, 1]")
    return {"output_max": out_max}


class _Expert:
    """The scripted expert: phases turn -> approach -> descend -> close -> lift, P-control of the eef pose."""

    def __init__(self, cfg: LiftDemosConfig, obs: dict, rng: np.random.Generator, out_max: np.ndarray) -> None:
        self.cfg, self.out_max = cfg, out_max
        start = self._pose(obs)
        direction = rng.normal(size=3)
        direction[2] = abs(direction[2])
        direction /= np.linalg.norm(direction)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        turn_R = so3_exp(axis * np.deg2rad(cfg.start_rotation_deg)) @ start[:3, :3]
        self.turn = make_pose(turn_R, start[:3, 3] + rng.uniform(*cfg.start_offset_m) * direction)
        # Gripper down: the start's orientation with its approach (z) axis set to point straight down.
        self.R_down = _down(start[:3, :3])
        turns = cfg.start_rotation_deg != 0 or cfg.start_offset_m[1] > 0
        self.phase, self.count = ("turn" if turns else "approach"), 0

    @staticmethod
    def _pose(obs: dict) -> np.ndarray:
        return pose_from_pos_quat(obs["robot0_eef_pos"], obs["robot0_eef_quat"])

    def _toward(self, cur: np.ndarray, target: np.ndarray, gripper: float) -> tuple[np.ndarray, bool]:
        dt = 1.0 / self.cfg.control_freq
        dp = target[:3, 3] - cur[:3, 3]
        dr = so3_log(target[:3, :3] @ cur[:3, :3].T)
        dp *= min(1.0, self.cfg.max_speed * dt / max(np.linalg.norm(dp), 1e-12))
        dr *= min(1.0, self.cfg.max_angular_speed * dt / max(np.linalg.norm(dr), 1e-12))
        action = np.concatenate([np.clip(np.concatenate([dp, dr]) / self.out_max, -1, 1), [gripper]])
        d, ang = np.linalg.norm(target[:3, 3] - cur[:3, 3]), np.linalg.norm(so3_log(target[:3, :3] @ cur[:3, :3].T))
        return action, bool(d < 0.01 and ang < np.deg2rad(5))

    def act(self, obs: dict, success: bool) -> np.ndarray:
        cur, cube = self._pose(obs), np.asarray(obs["cube_pos"], float)
        grasp_R = grasp_orientation(self.R_down, pose_from_pos_quat(np.zeros(3), obs["cube_quat"])[:3, :3])
        self.count += 1
        if self.phase == "turn":
            action, done = self._toward(cur, self.turn, GRIPPER_OPEN_CMD)
            if done or self.count > 40:
                self.phase, self.count = "approach", 0
            return action
        if self.phase == "approach":
            action, done = self._toward(cur, make_pose(grasp_R, cube + [0, 0, self.cfg.pregrasp_height]), GRIPPER_OPEN_CMD)
            if done or self.count > 100:
                self.phase, self.count = "descend", 0
            return action
        if self.phase == "descend":
            target = make_pose(grasp_R, cube)
            action, _ = self._toward(cur, target, GRIPPER_OPEN_CMD)
            if np.linalg.norm(target[:3, 3] - cur[:3, 3]) < 0.006 or self.count > 60:
                self.phase, self.count = "close", 0
            return action
        if self.phase == "close":
            if self.count >= self.cfg.close_steps:
                self.phase, self.count = "lift", 0
            return np.concatenate([np.zeros(6), [GRIPPER_CLOSED]])
        lift = make_pose(cur[:3, :3], cur[:3, 3] + [0, 0, 0.05])  # straight up, holding the orientation
        action, _ = self._toward(cur, lift, GRIPPER_CLOSED)
        return action


def _down(R: np.ndarray) -> np.ndarray:
    """The rotation nearest to ``R`` whose z axis points down (keeps R's heading)."""
    z = np.array([0.0, 0.0, -1.0])
    x = R[:, 0] - np.dot(R[:, 0], z) * z
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _camera_truth(env: Any, cfg: LiftDemosConfig) -> dict:
    """K, eef_from_cam (OpenCV axes) and the base pose, from the MuJoCo model at the current state."""
    import mujoco

    m, d = env.sim.model._model, env.sim.data._data
    mujoco.mj_forward(m, d)
    cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA)
    world_from_cam = world_from_camera(d, cam)
    robot = env.robots[0]
    arm = robot.arms[0]
    hand = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, robot.robot_model.eef_name[arm])
    # The eef frame from the same MuJoCo state as the camera (robot0_eef_pos is the grip site's position,
    # robot0_eef_quat the hand body's orientation); the observations may lag it by part of a physics step.
    world_from_eef = make_pose(np.asarray(d.xmat[hand], float).reshape(3, 3),
                               np.asarray(d.site_xpos[int(robot.eef_site_id[arm])], float))
    fovy = float(m.cam_fovy[cam])
    base = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, robot.robot_model.root_body)
    # MuJoCo renders a pinhole: the lens record says so, for demos.camera.file readers.
    return {"K": intrinsics_from_fovy(fovy, cfg.width, cfg.height).tolist(), "model": "pinhole", "D": [],
            "fovy_deg": fovy, "width": cfg.width, "height": cfg.height, "camera": CAMERA,
            "eef_from_cam": (np.linalg.inv(world_from_eef) @ world_from_cam).tolist(),
            "world_from_base": make_pose(np.asarray(d.xmat[base], float).reshape(3, 3),
                                         np.asarray(d.xpos[base], float)).tolist(),
            "eef_frame": "position robot0_eef_pos (grip site), orientation robot0_eef_quat (hand body)",
            "camera_axes": "opencv", "dt": 1.0 / cfg.control_freq}


def robot_pixels(env: Any, width: int, height: int) -> np.ndarray:
    """bool [H, W]: the eye-in-hand camera's pixels that show the robot itself (its fingers and hand: every geom of
    a body under the robot's root body), from MuJoCo's segmentation render at the current state, top row first
    (as the demo store's images)."""
    import mujoco

    m = env.sim.model._model
    seg = render(env, width=width, height=height, camera_name=CAMERA, segmentation=True)[::-1]
    kind, ident = seg[..., 0], seg[..., 1]
    geom = (kind == int(mujoco.mjtObj.mjOBJ_GEOM)) & (ident >= 0) & (ident < m.ngeom)
    root = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, env.robots[0].robot_model.root_body)
    body = m.geom_bodyid[np.where(geom, ident, 0)]
    return geom & (m.body_rootid[body] == m.body_rootid[root])


def _rollout(env: Any, cfg: LiftDemosConfig, rng: np.random.Generator, out_max: np.ndarray) -> dict | None:
    """One scripted demo from a fresh reset (env.rng reseeded from ``rng``); None if it does not succeed."""
    env.rng.bit_generator.state = np.random.default_rng(rng.integers(2**63)).bit_generator.state
    make_current(env)
    obs = env.reset()
    # robosuite resets the fingers half open; they open during the first steps and would move in the image
    # while the camera moves (SfM's static-pixel mask expects them still). Settle them first, unrecorded.
    obs = settle_gripper(env, obs, cfg.settle_steps)
    expert = _Expert(cfg, obs, rng, out_max)
    rec: dict[str, list] = {k: [] for k in (*OBS_KEYS, "image", "actions", "rewards", "dones", "states")}
    held = 0
    robot = np.zeros((cfg.height, cfg.width), bool)  # every pixel that showed the robot in a recorded frame
    for _ in range(cfg.max_steps):
        robot |= robot_pixels(env, cfg.width, cfg.height)
        success = bool(env._check_success())
        action = expert.act(obs, success)
        for k in OBS_KEYS:
            rec[k].append(np.asarray(obs[k], float))
        rec["image"].append(np.asarray(obs[f"{CAMERA}_image"], np.uint8))
        rec["states"].append(np.asarray(env.sim.get_state().flatten(), float))
        make_current(env)  # robosuite renders the camera observation in the step
        obs, reward, _, _ = env.step(action)
        success = bool(env._check_success())
        held = held + 1 if success else 0
        rec["actions"].append(action)
        rec["rewards"].append(float(reward))
        rec["dones"].append(int(held >= cfg.hold_steps))
        if held >= cfg.hold_steps:
            out = {k: np.stack(v) for k, v in rec.items()}
            out["truth"] = _camera_truth(env, cfg)
            out["robot_pixels"] = robot
            out["model_file"] = env.sim.model.get_xml()
            return out
    return None


def collect(cfg: LiftDemosConfig) -> dict:
    """Collect ``cfg.n_demos`` successful demos and write the file and its truth sidecar; returns a summary."""
    import h5py

    env, env_kwargs = make_env(cfg, cfg.seed)
    out_max = _arm(env)["output_max"]
    rng = np.random.default_rng(cfg.seed)
    demos, attempts, t0 = [], 0, time.perf_counter()
    while len(demos) < cfg.n_demos:
        if attempts >= cfg.n_demos * cfg.max_attempts_factor:
            close(env)
            raise ConfigError(f"robosuite_demos: only {len(demos)} of {attempts} scripted demos lifted the cube; "
                               f"raise max_steps ({cfg.max_steps}) or lower max_speed ({cfg.max_speed})")
        attempts += 1
        demo = _rollout(env, cfg, rng, out_max)
        if demo is not None:
            demos.append(demo)
            log.info("demo %d: %d steps (attempt %d)", len(demos) - 1, len(demo["actions"]), attempts)
    close(env)
    n_valid = int(round(cfg.valid_fraction * cfg.n_demos))
    names = [f"demo_{i}" for i in range(cfg.n_demos)]
    valid = [names[(2 * k + 1) * cfg.n_demos // (2 * n_valid)] for k in range(n_valid)]  # the middles of n_valid bins
    train = [n for n in names if n not in valid]
    env_args = {"env_name": "Lift", "type": 1, "env_kwargs": env_kwargs}
    truth = {**demos[0]["truth"], "seed": cfg.seed, "config": to_jsonable(asdict(cfg))}
    mounts = np.stack([d["truth"]["eef_from_cam"] for d in demos])
    truth["eef_from_cam_spread"] = float(np.abs(mounts - mounts[0]).max())  # rigid mount: ~0

    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(cfg.out, durable=True) as tmp, h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps(to_jsonable(env_args))
        data.attrs["total"] = int(sum(len(d["actions"]) for d in demos))
        for name, d in zip(names, demos, strict=True):
            g = data.create_group(name)
            g.attrs["num_samples"] = len(d["actions"])
            g.attrs["model_file"] = d["model_file"]
            obs = g.create_group("obs")
            obs.create_dataset(f"{CAMERA}_image", data=d["image"], compression="gzip", compression_opts=4)
            for k in OBS_KEYS:
                obs.create_dataset(k, data=d[k])
            for k in ("actions", "rewards", "dones", "states"):
                g.create_dataset(k, data=d[k])
        mask = f.create_group("mask")
        mask.create_dataset("train", data=np.array(train, dtype="S"))
        mask.create_dataset("valid", data=np.array(valid, dtype="S"))
    # The robot's own pixels in any frame of any demo (fingers open and closed): the gripper mask that sfm and
    # splat take as `mask.source: file` (the fingers move when the gripper closes, so no static-pixel test finds
    # them, and a textureless table would pass that test).
    robot = np.logical_or.reduce([d["robot_pixels"] for d in demos])
    mask_path = mask_file(cfg.out)
    truth["robot_mask"], truth["robot_mask_fraction"] = mask_path.name, round(float(robot.mean()), 4)
    with atomic_output(mask_path, durable=True) as tmp:
        from PIL import Image

        Image.fromarray(robot.astype(np.uint8) * 255).save(tmp, format="PNG")
    truth_path = truth_file(cfg.out)
    with atomic_output(truth_path, durable=True) as tmp:
        tmp.write_text(json.dumps(truth, indent=2))
    steps = [len(d["actions"]) for d in demos]
    summary = {"demos": cfg.n_demos, "attempts": attempts, "frames": int(sum(steps)),
               "steps_median": float(np.median(steps)), "wall_time_s": round(time.perf_counter() - t0, 2),
               "rotation_span_deg": _rotation_span(demos)}
    log.info("wrote %s (%d demos, %d frames, %d attempts) and %s in %.1f s", cfg.out, cfg.n_demos, summary["frames"],
             attempts, truth_path, summary["wall_time_s"])
    return summary


def truth_file(out: Path) -> Path:
    """The ground-truth sidecar of the robomimic file ``out``."""
    return out.with_name(out.name + ".truth.json")


def mask_file(out: Path) -> Path:
    """The robot mask beside the robomimic file ``out`` (PNG, white = the robot's pixels in some frame)."""
    return out.with_name(out.name + ".mask.png")


def _rotation_span(demos: list[dict]) -> float:
    """Median over demos of the largest rotation (deg) between any frame and the demo's first frame."""
    spans = []
    for d in demos:
        R = np.stack([pose_from_pos_quat(np.zeros(3), q)[:3, :3] for q in d["robot0_eef_quat"]])
        spans.append(float(np.rad2deg(np.linalg.norm(so3_log(R @ R[0].T), axis=1)).max()))
    return round(float(np.median(spans)), 2)
