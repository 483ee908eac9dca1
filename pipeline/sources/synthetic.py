"""The embedded default source: scripted approach-and-grasp demos in the procedural tabletop.

Each demo starts at a seeded random pose looking at the goal cube, moves to a pre-grasp pose above
it along a minimum-jerk path with a smooth seeded detour, descends, and closes the gripper. Actions
are world-frame eef twists (v, omega) plus the gripper command, as the runtime filter expects. The wrist camera
is a pinhole by default, or any lens of :mod:`safeset.camera` (`camera_model`, `distortion`: e.g. a fisheye,
whose own rays the ray caster casts; see README "Fisheye variant").
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from tqdm import tqdm

from pipeline.demo_store import DemoDataset, Episode
from pipeline.sources.common import intrinsics_from_fovy
from pipeline.synthetic import SceneConfig, TabletopScene
from safeset.camera import CameraModel
from safeset.conventions import invert_pose, make_pose, so3_exp, so3_log
from safeset.errors import ConfigError

GRIPPER_OPEN = 0.08  # finger opening (m)


@dataclass
class SyntheticConfig:
    """Scripted demos in the procedural tabletop (the embedded default)."""

    n_demos: int = 24
    """Number of demonstrations (24: 16 train, 4 calib, 4 test at the default `demos.split`)."""
    frames: int = 40
    """Frames per demonstration."""
    width: int = 128
    """Image width in pixels."""
    height: int = 128
    """Image height in pixels."""
    fovy_deg: float = 70.0
    """Vertical field of view of the eye-in-hand camera as a pinhole: the focal length is the pinhole's for this
    field of view, whatever the lens (a fisheye's with the same focal length sees wider)."""
    camera_model: Literal["pinhole", "opencv", "fisheye"] = "pinhole"
    """The lens (`safeset.camera`): `pinhole`, `opencv` (radial-tangential) or `fisheye` (equidistant); the
    demos are ray cast through it and the demo store records it."""
    distortion: tuple[float, ...] = ()
    """Its distortion coefficients in OpenCV's order: none for a pinhole, (k1, k2, p1, p2[, k3[, k4, k5, k6]])
    for opencv, (k1, k2, k3, k4) for fisheye."""
    fps: float = 10.0
    """Frame rate; also the control rate of the recorded actions."""
    seed: int = 0
    """Seed of the start poses and path noise (the scene has its own seed)."""
    distractor: bool = False
    """Add a distractor cube of the same shape and another colour."""
    start_distance: tuple[float, float] = (0.28, 0.40)
    """Range of the start distance from the goal."""
    start_elevation_deg: tuple[float, float] = (35.0, 65.0)
    """Range of the start elevation above the table, seen from the goal."""
    start_azimuth_deg: tuple[float, float] = (-45.0, 45.0)
    """Range of the start azimuth about the goal; 0 is towards the robot base (-x)."""
    start_rotation_noise_deg: float = 4.0
    """Std of the random rotation added to the start orientation."""
    path_noise: float = 0.015
    """Amplitude (m) of the smooth detour added to each approach path."""
    pregrasp_height: float = 0.12
    """Height of the pre-grasp pose above the goal centre."""
    camera_offset: tuple[float, float, float] = (0.0, -0.04, -0.10)
    """Camera position in the eef frame (eef z is the approach axis, origin at the grasp point)."""
    camera_target: float = 0.15
    """The camera looks at this point on the eef approach axis."""
    gripper_in_view: bool = True
    """Render the gripper fingers into every frame, as a real wrist camera sees them."""
    supersample: int = 2
    """Rays per pixel side for anti-aliasing."""
    store_depth: bool = True
    """Store the ground-truth depth with the images."""
    scene: SceneConfig = field(default_factory=SceneConfig)
    """Scene geometry and appearance."""

    def __post_init__(self) -> None:
        for name in ("n_demos", "frames", "width", "height", "supersample"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"synthetic.{name} must be >= 1, got {getattr(self, name)}")
        if self.frames < 4:
            raise ConfigError(f"synthetic.frames must be >= 4 for an approach and a grasp, got {self.frames}")
        if self.fps <= 0:
            raise ConfigError(f"synthetic.fps must be positive, got {self.fps}")
        self.distortion = tuple(float(d) for d in self.distortion)
        try:
            camera_model(self)
        except ConfigError as exc:
            raise ConfigError(f"synthetic.camera_model / synthetic.distortion: {exc}") from exc


def camera_model(cfg: SyntheticConfig) -> CameraModel:
    """The eye-in-hand camera: the pinhole focal length of ``fovy_deg``, centred, with the config's lens."""
    K = intrinsics_from_fovy(cfg.fovy_deg, cfg.width, cfg.height)
    return CameraModel(K=K, width=cfg.width, height=cfg.height, model=cfg.camera_model, D=cfg.distortion)


def camera_mount(cfg: SyntheticConfig) -> np.ndarray:
    """``eef_from_cam`` [4, 4]: the camera at ``camera_offset`` looking at a point on the approach axis."""
    eye = np.asarray(cfg.camera_offset, float)
    z = np.array([0.0, 0.0, cfg.camera_target]) - eye
    z /= np.linalg.norm(z)
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    x /= np.linalg.norm(x)
    return make_pose(np.stack([x, np.cross(z, x), z], axis=1), eye)


def grasp_pose(world_from_goal: np.ndarray) -> np.ndarray:
    """``world_from_eef`` [4, 4] at the grasp: approach axis down, fingers across the cube's y faces.

    eef x is the cube's -y axis, so the wrist camera's image "up" points away from the robot base.
    """
    yaw_x = -world_from_goal[:3, 1].copy()
    yaw_x[2] = 0.0
    yaw_x /= np.linalg.norm(yaw_x)
    z = np.array([0.0, 0.0, -1.0])
    return make_pose(np.stack([yaw_x, np.cross(z, yaw_x), z], axis=1), world_from_goal[:3, 3])


def _swing_to(R: np.ndarray, z: np.ndarray) -> np.ndarray:
    """The rotation nearest to ``R`` [3, 3] whose z axis is ``z``: R swung without twist."""
    z = z / np.linalg.norm(z)
    axis = np.cross(R[:, 2], z)
    s, c = np.linalg.norm(axis), float(R[:, 2] @ z)
    if s < 1e-9:
        return R.copy()
    return so3_exp(axis / s * np.arctan2(s, c)) @ R


def _min_jerk(s: np.ndarray) -> np.ndarray:
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def start_pose(rng: np.random.Generator, cfg: SyntheticConfig, world_from_goal: np.ndarray) -> np.ndarray:
    """A random start ``world_from_eef`` [4, 4] looking at the goal, from the config's start ranges."""
    goal = world_from_goal[:3, 3]
    r = rng.uniform(*cfg.start_distance)
    el = np.deg2rad(rng.uniform(*cfg.start_elevation_deg))
    az = np.deg2rad(rng.uniform(*cfg.start_azimuth_deg))
    p = goal + r * np.array([-np.cos(el) * np.cos(az), -np.cos(el) * np.sin(az), np.sin(el)])
    R = _swing_to(grasp_pose(world_from_goal)[:3, :3], goal - p)
    return make_pose(so3_exp(rng.normal(0, np.deg2rad(cfg.start_rotation_noise_deg), 3)) @ R, p)


def scripted_demo(rng: np.random.Generator, cfg: SyntheticConfig, world_from_goal: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """One approach-and-grasp: ``world_from_eef`` [T, 4, 4] and gripper opening [T, 1]."""
    T = cfg.frames
    goal = world_from_goal[:3, 3]
    grasp = grasp_pose(world_from_goal)
    start = start_pose(rng, cfg, world_from_goal)
    start_p, start_R = start[:3, 3], start[:3, :3]
    pre_p = goal + np.array([0.0, 0.0, cfg.pregrasp_height])

    n_move = int(round(0.65 * T))
    n_down = int(round(0.25 * T))
    n_hold = T - n_move - n_down
    detour = rng.normal(0, cfg.path_noise, 3)
    s = _min_jerk(np.linspace(0, 1, n_move))
    pos_move = start_p + s[:, None] * (pre_p - start_p) + np.sin(np.pi * s)[:, None] * detour
    rel = so3_log(start_R.T @ grasp[:3, :3])
    s_rot = _min_jerk(np.linspace(0, 1, n_move + n_down))
    rots = start_R @ so3_exp(s_rot[:, None] * rel)
    s_down = _min_jerk(np.linspace(0, 1, n_down + 1)[1:])
    pos_down = pre_p + s_down[:, None] * (goal - pre_p)
    pos = np.concatenate([pos_move, pos_down, np.repeat(goal[None], n_hold, 0)])
    rots = np.concatenate([rots, np.repeat(grasp[None, :3, :3], n_hold, 0)])
    world_from_eef = make_pose(rots, pos)
    close = np.clip((np.arange(T) - (n_move + n_down - 1)) / max(n_hold - 1, 1), 0.0, 1.0)
    gripper = GRIPPER_OPEN - close * (GRIPPER_OPEN - cfg.scene.cube_size)
    return world_from_eef, gripper[:, None]


def twist_actions(world_from_eef: np.ndarray, gripper: np.ndarray, dt: float) -> np.ndarray:
    """World-frame twists that move each pose to the next, plus the next gripper state: [T, 7].

    Convention: v = (p[t+1] - p[t]) / dt, omega = Log(R[t+1] R[t]^T) / dt; the last action holds still.
    """
    T = world_from_eef.shape[0]
    acts = np.zeros((T, 7))
    p, R = world_from_eef[:, :3, 3], world_from_eef[:, :3, :3]
    acts[:-1, :3] = (p[1:] - p[:-1]) / dt
    acts[:-1, 3:6] = so3_log(R[1:] @ np.swapaxes(R[:-1], 1, 2)) / dt
    acts[:, 6] = np.concatenate([gripper[1:, 0], gripper[-1:, 0]])
    return acts


def make_synthetic(cfg: SyntheticConfig, progress: bool = True) -> DemoDataset:
    """Render the scripted demos of ``cfg`` (deterministic for a given config)."""
    scene_cfg = SceneConfig.from_dict({**cfg.scene.to_dict(), "distractor": cfg.distractor})
    eef_from_cam = camera_mount(cfg)
    scene = TabletopScene(scene_cfg, eef_from_cam=eef_from_cam, gripper_in_view=cfg.gripper_in_view)
    camera = camera_model(cfg)
    K = camera.K
    lens = None if camera.is_pinhole else camera  # a pinhole renders with K, as it always has
    rng = np.random.default_rng(cfg.seed)
    dt = 1.0 / cfg.fps
    episodes = []
    for i in tqdm(range(cfg.n_demos), desc="synthetic demos", disable=not progress):
        world_from_eef, gripper = scripted_demo(rng, cfg, scene.world_from_goal)
        out = scene.render(world_from_eef @ eef_from_cam, K, cfg.width, cfg.height, cfg.supersample, camera=lens)
        episodes.append(Episode(
            name=f"demo_{i:03d}",
            images=out.rgb,
            world_from_eef=world_from_eef,
            gripper=gripper.astype(np.float32),
            actions=twist_actions(world_from_eef, gripper, dt).astype(np.float32),
            timestamps=np.arange(cfg.frames) * dt,
            depth=out.depth if cfg.store_depth else None,
        ))
    return DemoDataset(
        episodes=episodes,
        K=K,
        image_size=(cfg.width, cfg.height),
        camera_name="eye_in_hand",
        camera_model=camera.model,
        D=camera.D,
        eef_from_cam=eef_from_cam,
        train=[],
        calib=[],
        test=[],
        source={"kind": "synthetic", "path": "", "content_hash": ""},
        world_from_goal=scene.world_from_goal,
        extra={"synthetic": {
            "config": dataclasses.asdict(cfg),
            "scene": scene_cfg.to_dict(),
            "gripper_in_view": cfg.gripper_in_view,
            "action_space": "world twist (v [m/s], omega [rad/s]) + gripper opening [m]",
            "fps": cfg.fps,
            "world_from_goal": scene.world_from_goal,
            "cam_from_eef": invert_pose(eef_from_cam),
        }},
    )
