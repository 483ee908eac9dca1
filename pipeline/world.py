"""The closed-loop evaluation world: a kinematic eef in the synthetic tabletop, seen by its wrist camera.

The eef pose integrates the commanded world twist (v, omega) over dt, after clipping to the action
limits: p <- p + v dt, R <- Exp(omega dt) R (the same convention as the demos' actions). Each step
the ray-cast renderer produces the eye-in-hand image, through the wrist camera's lens model when it has
one (a fisheye's own rays: the images the policy's camera takes). Success: the eef within the position and
orientation tolerances of the grasp pose.

:class:`World` is the interface the evaluate stage drives; :class:`TabletopWorld` implements it here and
:class:`pipeline.robosuite_world.RobosuiteWorld` (optional, robosuite Lift) implements it there.

Batched rollouts (the evaluate stage's default) step many episodes together: :func:`kinematic_step`,
:func:`push_pose` and :meth:`WorldConfig.reached` are the per-episode kinematics every world uses, and
:func:`render_batch` renders the wrist views of many episodes at once, each in its own scene (casting the
rays of every camera that shares a scene in one call, shading all of them in one pass). It returns the
images :meth:`TabletopWorld.observe` renders one at a time, bit for bit (``tests/test_evaluate.py``).
:func:`scene_with_boxes` gives an episode its own clutter while sharing the procedural textures, which
take seconds to build.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from safeset.conventions import make_pose, so3_exp, so3_log
from safeset.errors import ConfigError

if TYPE_CHECKING:
    from pipeline.synthetic import SceneConfig, TabletopScene
    from safeset.camera import CameraModel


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
            raise ConfigError("world: horizon must be >= 1 and v_max, w_max > 0")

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


def kinematic_step(world_from_eef: np.ndarray, twist: np.ndarray, dt: float, cfg: WorldConfig
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(pose [4, 4], applied twist [6]): ``twist`` [6+] clipped to ``cfg.u_max`` and integrated for dt."""
    u = np.clip(np.asarray(twist, float)[:6], -cfg.u_max, cfg.u_max)
    return step_pose(world_from_eef, u, dt), u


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
                 extra_boxes: list | None = None, base: TabletopScene | None = None,
                 camera: CameraModel | None = None):
        """``base`` (optional): a scene built from the same ``scene_cfg``, ``eef_from_cam`` and
        ``gripper_in_view`` without extra boxes, whose textures this world reuses (:func:`scene_with_boxes`).
        ``camera`` (optional): the wrist camera's lens (its K and size are ``K`` and ``image_size``); the
        observations are ray cast through it, as the policy's camera sees the scene. None: a pinhole."""
        from pipeline.synthetic import TabletopScene  # open3d: only the tabletop world needs it

        if base is None:
            self.scene = TabletopScene(scene_cfg, eef_from_cam=eef_from_cam, gripper_in_view=gripper_in_view,
                                       extra_boxes=extra_boxes)
        else:
            self.scene = scene_with_boxes(base, extra_boxes)
        self.eef_from_cam, self.K, self.size = eef_from_cam, K, image_size
        if camera is not None:
            camera.check(K, *image_size, where="TabletopWorld")  # the lens must be this K and size
        self.camera = camera
        self.grasp, self.dt, self.cfg = grasp, dt, cfg
        self.world_from_eef = np.eye(4)

    def reset(self, world_from_eef: np.ndarray) -> None:
        """Start a rollout at ``world_from_eef`` [4, 4]."""
        self.world_from_eef = np.asarray(world_from_eef, float).copy()

    def observe(self) -> np.ndarray:
        """The wrist camera's image, uint8 [H, W, 3]."""
        return self.scene.render(self.world_from_eef @ self.eef_from_cam, self.K, *self.size, supersample=1,
                                 camera=self.camera).rgb

    def step(self, twist: np.ndarray, gripper: np.ndarray | None = None) -> np.ndarray:
        """Apply a world twist [6] for one period (clipped to the limits); returns the applied twist.

        ``gripper`` is accepted for the :class:`World` interface; the rendered fingers do not move.
        """
        self.world_from_eef, u = kinematic_step(self.world_from_eef, twist, self.dt, self.cfg)
        return u

    def push(self, dp: np.ndarray, drot: np.ndarray) -> None:
        """An external disturbance: translate by dp [3] and rotate by the world rotation vector drot [3]."""
        self.world_from_eef = push_pose(self.world_from_eef, dp, drot)

    def success(self) -> bool:
        """True when the eef is within the position and orientation tolerances of the grasp pose."""
        return self.cfg.reached(self.world_from_eef, self.grasp)


# ------------------------------------------------------------------------------------------ batched rendering


def scene_with_boxes(base: TabletopScene, extra_boxes: list | None) -> TabletopScene:
    """``base`` with further boxes (world_from_box [4, 4], size [3], colour [3]; labelled distractors), as
    ``TabletopScene(base.cfg, ..., extra_boxes=...)`` builds it but sharing base's textures and gripper.

    Geometry is added in TabletopScene's order (planes, then boxes), so the ray caster assigns the same
    geometry ids and renders the same images.
    """
    if not extra_boxes:
        return base
    import copy

    import open3d as o3d

    from pipeline.synthetic import LABEL_DISTRACTOR, _box, _quad

    scene = copy.copy(base)
    scene.boxes = list(base.boxes) + [(np.asarray(T, float), np.asarray(size, float), np.asarray(color, float),
                                       LABEL_DISTRACTOR) for T, size, color in extra_boxes]
    scene._scene = o3d.t.geometry.RaycastingScene()
    scene._geom = {}
    for i, p in enumerate(scene.planes):
        scene._geom[scene._scene.add_triangles(_quad(p.origin, p.u, p.v, *p.size))] = ("plane", i)
    for i, (T, size, _, _) in enumerate(scene.boxes):
        gid = scene._scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(_box(T, size)))
        scene._geom[gid] = ("box", i)
    return scene


_SHADE_CHUNK = 4  # cameras shaded together: more spill the per-pixel temporaries out of the CPU caches


def render_batch(scenes: list[TabletopScene], world_from_cam: np.ndarray, K: np.ndarray | None = None,
                 width: int | None = None, height: int | None = None, *, camera: CameraModel | None = None
                 ) -> np.ndarray:
    """The wrist images uint8 [B, H, W, 3] of cameras world_from_cam [B, 4, 4], camera b in ``scenes[b]``;
    ``camera`` (optional): the lens whose rays are cast (K, width, height then default to its own).

    The same pixels as ``scenes[b].render(world_from_cam[b], K, width, height, supersample=1, camera=camera)
    .rgb``: the same rays (cast together for the cameras of one scene), and the same per-pixel arithmetic in the same
    order, a few images at a time; it shades each pixel once (``render`` with supersample 1 shades twice)
    and casts the gripper's rays, the same in every frame, once.
    """
    poses = np.asarray(world_from_cam, np.float64).reshape(-1, 4, 4)
    if len(scenes) != len(poses):
        raise ValueError(f"render_batch: {len(scenes)} scenes for {len(poses)} cameras")
    if any(s.planes is not scenes[0].planes for s in scenes):
        raise ValueError("render_batch: the scenes must share their planes (build them with scene_with_boxes)")
    from pipeline.synthetic import resolve_lens

    K, width, height = resolve_lens(K, width, height, camera)
    out = np.zeros((len(poses), height, width, 3), np.uint8)
    if len(poses):
        d_cam = scenes[0]._rays_cam(K, width, height, 0.5, 0.5, camera)  # [H, W, 3], z = 1
        for s in range(0, len(poses), _SHADE_CHUNK):
            out[s:s + _SHADE_CHUNK] = _render_chunk(scenes[s:s + _SHADE_CHUNK], poses[s:s + _SHADE_CHUNK], d_cam)
    return out


def _render_chunk(scenes: list[TabletopScene], poses: np.ndarray, d_cam: np.ndarray) -> np.ndarray:
    """:func:`render_batch` of a few cameras poses [B, 4, 4] with camera-frame rays d_cam [H, W, 3]."""
    import open3d as o3d

    from pipeline.synthetic import _AMBIENT, _DIFFUSE, _LIGHT_DIR

    B, (H, W) = len(poses), d_cam.shape[:2]
    # Per camera as TabletopScene._shade computes it (one [H, W, 3] @ [3, 3] product each).
    d_world = np.stack([d_cam @ T[:3, :3].T for T in poses]).reshape(B, H * W, 3)
    origin = poses[:, :3, 3]
    t_hit = np.empty((B, H * W), np.float32)
    gid = np.empty((B, H * W), np.int64)
    normals = np.empty((B, H * W, 3), np.float32)
    groups: dict[int, list[int]] = {}
    for b, s in enumerate(scenes):
        groups.setdefault(id(s), []).append(b)
    for idx in groups.values():
        sel = np.asarray(idx)
        rays = np.concatenate([np.broadcast_to(origin[sel, None], d_world[sel].shape), d_world[sel]],
                              axis=-1).astype(np.float32)
        hit = scenes[idx[0]]._scene.cast_rays(o3d.core.Tensor(rays))
        t_hit[sel] = hit["t_hit"].numpy()
        gid[sel] = hit["geometry_ids"].numpy().astype(np.int64)
        normals[sel] = hit["primitive_normals"].numpy()

    # Per camera: geometry id -> plane index or box index (-1 otherwise); ids past a scene's geometry
    # (the ray caster's INVALID_ID for a miss among them) hit nothing.
    n_ids = max(max(s._geom) for s in scenes) + 2
    plane_of = np.full((B, n_ids), -1, np.int64)
    box_of = np.full((B, n_ids), -1, np.int64)
    box_color = np.zeros((B, max(len(s.boxes) for s in scenes) + 1, 3), np.float32)
    for b, s in enumerate(scenes):
        for g, (kind, i) in s._geom.items():
            (plane_of if kind == "plane" else box_of)[b, g] = i
        for i, (_, _, color, _) in enumerate(s.boxes):
            box_color[b, i] = color.astype(np.float32)
    gidc = np.where((gid >= 0) & (gid < n_ids), gid, n_ids - 1)
    cam = np.broadcast_to(np.arange(B)[:, None], gid.shape)
    plane_px, box_px = plane_of[cam, gidc], box_of[cam, gidc]

    rgb = np.zeros((B, H * W, 3), np.float32)

    def lit(m: np.ndarray) -> np.ndarray:
        n = normals[m]
        flip = np.sum(n * d_world[m], axis=-1) > 0  # normals face the camera, as in TabletopScene._shade
        n[flip] *= -1
        return _AMBIENT + _DIFFUSE * np.clip(n @ _LIGHT_DIR, 0.0, 1.0)

    for i, p in enumerate(scenes[0].planes):
        m = plane_px == i
        if not np.any(m):
            continue
        shade = lit(m)
        points = origin[cam[m]] + d_world[m] * t_hit[m][:, None]
        rel = points - p.origin
        albedo = _bilinear_quad(p.texture, (rel @ p.u) / p.size[0], (rel @ p.v) / p.size[1])
        rgb[m] = albedo * shade[:, None]
    m = box_px >= 0
    if np.any(m):
        rgb[m] = box_color[cam[m], box_px[m]] * lit(m)[:, None]

    rgb = rgb.reshape(B, H, W, 3)
    depth = np.where(np.isfinite(t_hit), t_hit, np.inf).astype(np.float32).reshape(B, H, W)
    for b, s in enumerate(scenes):
        if s._gripper is None:
            continue
        gt, color = _gripper_hits(s, d_cam)
        front = np.isfinite(gt) & (gt < depth[b])
        rgb[b][front] = color[front]
    return np.clip(np.round(rgb * 255), 0, 255).astype(np.uint8)


_QUADS: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _bilinear_quad(tex: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``pipeline.synthetic._bilinear(tex, s, t)`` bit for bit (the same operations in the same order), with the
    four texels of a pixel gathered as one 48-byte row of a cached [H-1, W-1, 12] copy of ``tex`` [H, W, 3]:
    one cache miss per pixel instead of four, which is most of a frame's shading time."""
    entry = _QUADS.get(id(tex))
    if entry is None or entry[0] is not tex:
        if len(_QUADS) > 16:
            _QUADS.clear()
        quad = np.concatenate([tex[:-1, :-1], tex[:-1, 1:], tex[1:, :-1], tex[1:, 1:]], axis=-1)
        entry = _QUADS[id(tex)] = (tex, np.ascontiguousarray(quad))
    quad = entry[1]
    H, W, _ = tex.shape
    x = np.clip(s * W - 0.5, 0, W - 1.001)
    y = np.clip(t * H - 0.5, 0, H - 1.001)
    x0, y0 = x.astype(int), y.astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    q = quad[y0, x0]  # [m, 12]: texels (y0, x0), (y0, x0 + 1), (y0 + 1, x0), (y0 + 1, x0 + 1)
    gx, gy = 1 - fx, 1 - fy
    out = q[:, 0:3] * gx
    out *= gy
    for k, (a, b) in enumerate(((fx, gy), (gx, fy), (fx, fy)), start=1):
        term = q[:, 3 * k:3 * k + 3] * a
        term *= b
        out += term
    return out


_GRIPPER_CACHE: dict[int, tuple[object, bytes, np.ndarray, np.ndarray]] = {}


def _gripper_hits(scene: TabletopScene, d_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t_hit [H, W], colour [H, W, 3]) of the scene's gripper seen along camera-frame rays d_cam [H, W, 3],
    computed as TabletopScene._shade does (inf / unused where a ray misses the gripper)."""
    import open3d as o3d

    entry = _GRIPPER_CACHE.get(id(scene._gripper))
    key = d_cam.tobytes()
    if entry is None or entry[0] is not scene._gripper or entry[1] != key:
        if len(_GRIPPER_CACHE) > 8:
            _GRIPPER_CACHE.clear()
        grays = np.concatenate([np.zeros_like(d_cam), d_cam], axis=-1).astype(np.float32)
        ghit = scene._gripper.cast_rays(o3d.core.Tensor(grays))
        gt = ghit["t_hit"].numpy()
        gn = ghit["primitive_normals"].numpy()
        color = np.zeros(gt.shape + (3,), np.float32)
        hit = np.isfinite(gt)
        gshade = 0.5 + 0.5 * np.abs(gn[hit] @ np.array([0.0, -0.6, -0.8]))
        color[hit] = np.array([0.22, 0.22, 0.25], np.float32) * gshade[:, None]
        entry = _GRIPPER_CACHE[id(scene._gripper)] = (scene._gripper, key, gt, color)
    return entry[2], entry[3]
