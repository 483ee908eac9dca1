"""The embedded default scene: a procedural textured tabletop with a goal cube, rendered by ray casting.

The scene is the ground truth later stages are checked against (SfM alignment, splat PSNR at novel
poses, FOV vs true visibility, closed-loop success), so it is fully described by a JSON-able
:class:`SceneConfig` that the demo store carries and every stage can rebuild exactly.

The camera is a pinhole (K) or any :class:`safeset.camera.CameraModel`: the ray caster casts the lens's own
ray through each pixel (a fisheye's, a distorted camera's), so its images are the ground truth of that lens.

Convention: world frame = robot base frame, table top at z = 0, cameras OpenCV (x right, y down,
z forward); depth is the z coordinate in the camera frame (not the ray length), for every lens.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d

from safeset.camera import CameraModel
from safeset.conventions import invert_pose, make_pose, so3_exp

# Per-pixel labels returned by the renderer.
LABEL_NONE = 0
LABEL_TABLE = 1
LABEL_WALL = 2
LABEL_GOAL = 3
LABEL_DISTRACTOR = 4
LABEL_GRIPPER = 5
LABEL_NAMES = {LABEL_NONE: "none", LABEL_TABLE: "table", LABEL_WALL: "wall", LABEL_GOAL: "goal",
               LABEL_DISTRACTOR: "distractor", LABEL_GRIPPER: "gripper"}

_LIGHT_DIR = np.array([0.35, -0.25, 0.90]) / np.linalg.norm([0.35, -0.25, 0.90])
_AMBIENT, _DIFFUSE = 0.55, 0.45


@dataclass
class SceneConfig:
    """Geometry and appearance of the procedural tabletop (all lengths in metres)."""

    seed: int = 0
    """Seed of the procedural textures."""
    table_extent: tuple[float, float, float, float] = (-0.1, 1.1, -0.6, 0.6)
    """Table top rectangle (x_min, x_max, y_min, y_max) at z = 0."""
    wall_height: float = 0.8
    """Height of the back and side walls that stand on the table's far and side edges."""
    goal_position: tuple[float, float, float] = (0.55, 0.0, 0.025)
    """Centre of the goal cube."""
    goal_yaw_deg: float = 20.0
    """Rotation of the goal cube about world z."""
    cube_size: float = 0.05
    """Edge length of the goal and distractor cubes."""
    goal_color: tuple[float, float, float] = (0.85, 0.12, 0.10)
    """RGB albedo of the goal cube in [0, 1]."""
    distractor: bool = False
    """Place a distractor cube of the same shape and another colour."""
    distractor_position: tuple[float, float, float] = (0.52, 0.16, 0.025)
    """Centre of the distractor cube."""
    distractor_yaw_deg: float = -10.0
    """Rotation of the distractor cube about world z."""
    distractor_color: tuple[float, float, float] = (0.10, 0.25, 0.85)
    """RGB albedo of the distractor cube in [0, 1]."""
    texture_px: int = 1024
    """Texture resolution of the table (walls use half)."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SceneConfig:
        d = dict(d)
        for k in ("table_extent", "goal_position", "goal_color", "distractor_position", "distractor_color"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


def world_from_box(position: Any, yaw_deg: float) -> np.ndarray:
    """Pose [4, 4] of an axis-aligned box rotated by ``yaw_deg`` about world z."""
    return make_pose(so3_exp([0.0, 0.0, np.deg2rad(yaw_deg)]), np.asarray(position, float))


def make_texture(rng: np.random.Generator, size: tuple[int, int], base: tuple[float, float, float],
                 n_shapes: int) -> np.ndarray:
    """A [H, W, 3] float32 texture: smooth multi-octave noise on ``base`` plus random coloured shapes.

    The shapes give corners and blobs at several scales so SIFT finds features at 84-128 px.
    """
    H, W = size
    tex = np.zeros((H, W, 3), np.float32) + np.asarray(base, np.float32)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    for octave, amp in ((8, 0.10), (32, 0.06), (128, 0.04)):
        grid = rng.uniform(-1, 1, size=(octave + 1, octave + 1, 3)).astype(np.float32)
        gy, gx = yy / H * octave, xx / W * octave
        y0, x0 = np.floor(gy).astype(int), np.floor(gx).astype(int)
        fy, fx = (gy - y0)[..., None], (gx - x0)[..., None]
        fy, fx = fy * fy * (3 - 2 * fy), fx * fx * (3 - 2 * fx)
        n = (grid[y0, x0] * (1 - fy) * (1 - fx) + grid[y0 + 1, x0] * fy * (1 - fx)
             + grid[y0, x0 + 1] * (1 - fy) * fx + grid[y0 + 1, x0 + 1] * fy * fx)
        tex += amp * n
    for _ in range(n_shapes):
        r = rng.uniform(0.004, 0.03) * min(H, W)
        cy, cx = rng.uniform(0, H), rng.uniform(0, W)
        # Muted colours, never red: the goal cube must stay the one red thing in view.
        color = (0.5 * np.asarray(base) + 0.5 * rng.uniform(0.05, 0.95, size=3)).astype(np.float32)
        while color[0] - max(color[1], color[2]) > 0.12:
            color = (0.5 * np.asarray(base) + 0.5 * rng.uniform(0.05, 0.95, size=3)).astype(np.float32)
        y0, y1 = int(max(cy - r, 0)), int(min(cy + r + 1, H))
        x0, x1 = int(max(cx - r, 0)), int(min(cx + r + 1, W))
        if y1 <= y0 or x1 <= x0:
            continue
        sy, sx = yy[y0:y1, x0:x1] - cy, xx[y0:y1, x0:x1] - cx
        kind = rng.integers(3)
        if kind == 0:  # disc
            mask = sy * sy + sx * sx <= r * r
        elif kind == 1:  # rotated rectangle
            a = rng.uniform(0, np.pi)
            u, v = np.cos(a) * sx + np.sin(a) * sy, -np.sin(a) * sx + np.cos(a) * sy
            mask = (np.abs(u) <= r) & (np.abs(v) <= r * rng.uniform(0.2, 1.0))
        else:  # ring
            d2 = sy * sy + sx * sx
            mask = (d2 <= r * r) & (d2 >= (0.6 * r) ** 2)
        tex[y0:y1, x0:x1][mask] = color
    return np.clip(tex, 0.0, 1.0)


@dataclass
class _Plane:
    origin: np.ndarray  # [3] corner
    u: np.ndarray  # [3] unit vector along the texture's columns
    v: np.ndarray  # [3] unit vector along the texture's rows
    size: tuple[float, float]  # extent along u and v
    texture: np.ndarray  # [H, W, 3] float32
    label: int


@dataclass
class RenderOutput:
    """Batched render: colour, depth along camera +z (inf where nothing is hit), per-pixel labels."""

    rgb: np.ndarray  # [B, H, W, 3] uint8
    depth: np.ndarray  # [B, H, W] float32
    label: np.ndarray  # [B, H, W] uint8, see LABEL_*


def _quad(origin: np.ndarray, u: np.ndarray, v: np.ndarray, su: float, sv: float) -> o3d.t.geometry.TriangleMesh:
    verts = np.stack([origin, origin + su * u, origin + su * u + sv * v, origin + sv * v]).astype(np.float32)
    tris = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(verts)
    mesh.triangle.indices = o3d.core.Tensor(tris)
    return mesh


def _box(world_from_box: np.ndarray, size: np.ndarray) -> o3d.geometry.TriangleMesh:
    box = o3d.geometry.TriangleMesh.create_box(*size)
    box.translate(-np.asarray(size) / 2)
    box.transform(world_from_box)
    return box


class TabletopScene:
    """The procedural tabletop, ray cast with open3d's RaycastingScene on the CPU."""

    def __init__(self, cfg: SceneConfig, eef_from_cam: np.ndarray | None = None, gripper_in_view: bool = False,
                 extra_boxes: list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None):
        """Build the scene.

        Args:
            cfg: geometry and appearance.
            eef_from_cam: [4, 4] camera mount; with ``gripper_in_view`` the gripper fingers are placed in
                the eef frame and seen by the camera in every frame, as on a real eye-in-hand rig.
            gripper_in_view: render the two gripper fingers.
            extra_boxes: further objects (world_from_box [4, 4], size [3], colour [3]), labelled as
                distractors: the clutter of the evaluation's out-of-distribution conditions.
        """
        self.cfg = cfg
        rng = np.random.default_rng(cfg.seed)
        x0, x1, y0, y1 = cfg.table_extent
        hgt = cfg.wall_height
        tp = cfg.texture_px
        self.planes = [
            _Plane(np.array([x0, y0, 0.0]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), (x1 - x0, y1 - y0),
                   make_texture(rng, (tp, tp), (0.62, 0.55, 0.45), 500), LABEL_TABLE),
            _Plane(np.array([x1, y0, 0.0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0]), (y1 - y0, hgt),
                   make_texture(rng, (tp // 2, tp // 2), (0.70, 0.72, 0.75), 150), LABEL_WALL),
            _Plane(np.array([x0, y0, 0.0]), np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), (x1 - x0, hgt),
                   make_texture(rng, (tp // 2, tp // 2), (0.55, 0.65, 0.55), 150), LABEL_WALL),
            _Plane(np.array([x0, y1, 0.0]), np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), (x1 - x0, hgt),
                   make_texture(rng, (tp // 2, tp // 2), (0.65, 0.58, 0.70), 150), LABEL_WALL),
        ]
        s = cfg.cube_size
        self.world_from_goal = world_from_box(cfg.goal_position, cfg.goal_yaw_deg)
        boxes = [(self.world_from_goal, np.array([s, s, s]), np.asarray(cfg.goal_color), LABEL_GOAL)]
        if cfg.distractor:
            boxes.append((world_from_box(cfg.distractor_position, cfg.distractor_yaw_deg), np.array([s, s, s]),
                          np.asarray(cfg.distractor_color), LABEL_DISTRACTOR))
        for T, size, color in extra_boxes or []:
            boxes.append((np.asarray(T, float), np.asarray(size, float), np.asarray(color, float), LABEL_DISTRACTOR))
        self.boxes = boxes

        self._scene = o3d.t.geometry.RaycastingScene()
        # geometry id -> (kind, index): planes are textured, boxes have one albedo each.
        self._geom: dict[int, tuple[str, int]] = {}
        for i, p in enumerate(self.planes):
            gid = self._scene.add_triangles(_quad(p.origin, p.u, p.v, *p.size))
            self._geom[gid] = ("plane", i)
        for i, (T, size, _, _) in enumerate(boxes):
            gid = self._scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(_box(T, size)))
            self._geom[gid] = ("box", i)

        self.eef_from_cam = eef_from_cam
        self._gripper = None
        if gripper_in_view:
            if eef_from_cam is None:
                raise ValueError("gripper_in_view needs eef_from_cam")
            self._gripper = o3d.t.geometry.RaycastingScene()
            cam_from_eef = invert_pose(eef_from_cam)
            for side in (-1.0, 1.0):
                # Fingers 6 mm x 16 mm x 40 mm, 9 cm apart (open), ending at the grasp point (eef origin).
                finger = make_pose(np.eye(3), [side * 0.045, 0.0, -0.02])
                self._gripper.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(
                    _box(cam_from_eef @ finger, np.array([0.006, 0.016, 0.040]))))

    def meshes(self) -> dict[str, o3d.geometry.TriangleMesh]:
        """Legacy open3d meshes of the scene in the world frame (for export and ground-truth checks)."""
        out = {}
        names = ["table", "wall_back", "wall_right", "wall_left"]
        for name, p in zip(names, self.planes, strict=True):
            m = _quad(p.origin, p.u, p.v, *p.size).to_legacy()
            m.paint_uniform_color(p.texture.reshape(-1, 3).mean(0).astype(float))
            out[name] = m
        for i, (T, size, color, label) in enumerate(self.boxes):
            m = _box(T, size)
            m.paint_uniform_color(color.astype(float))
            out["goal" if label == LABEL_GOAL and i == 0 else f"object_{i}"] = m
        return out

    def export(self, directory: str | Path) -> None:
        """Write each mesh as PLY into ``directory``."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        for name, m in self.meshes().items():
            m.compute_vertex_normals()
            o3d.io.write_triangle_mesh(str(directory / f"{name}.ply"), m)

    def render(self, world_from_cam: np.ndarray, K: np.ndarray | None = None, width: int | None = None,
               height: int | None = None, supersample: int = 2, *, camera: CameraModel | None = None
               ) -> RenderOutput:
        """Render colour, depth and labels.

        Args:
            world_from_cam: [B, 4, 4] or [4, 4] camera poses (OpenCV axes).
            K: [3, 3] intrinsics in pixels.
            width, height: image size.
            supersample: s x s rays per pixel averaged for colour (anti-aliasing); depth and labels come
                from the ray through the pixel centre.
            camera: the lens: rays through its pixels as its model maps them (a fisheye's or a distorted
                camera's own rays, see :func:`lens_rays`); ``K``, ``width``, ``height`` then default to its
                own and must agree with them. None: a pinhole with ``K``.
        """
        K, width, height = resolve_lens(K, width, height, camera)
        world_from_cam = np.asarray(world_from_cam, np.float64)
        single = world_from_cam.ndim == 2
        poses = world_from_cam[None] if single else world_from_cam
        rgbs, depths, labels = [], [], []
        offsets = (np.arange(supersample) + 0.5) / supersample
        for T in poses:
            acc = np.zeros((height, width, 3), np.float32)
            for oy in offsets:
                for ox in offsets:
                    acc += self._shade(T, K, width, height, ox, oy, camera)[0]
            rgb, depth, label = self._shade(T, K, width, height, 0.5, 0.5, camera)
            if supersample > 1:
                rgb = acc / supersample**2
            rgbs.append(np.clip(np.round(rgb * 255), 0, 255).astype(np.uint8))
            depths.append(depth)
            labels.append(label)
        out = RenderOutput(np.stack(rgbs), np.stack(depths), np.stack(labels))
        if single:
            out = RenderOutput(out.rgb[0], out.depth[0], out.label[0])
        return out

    def _rays_cam(self, K: np.ndarray, width: int, height: int, ox: float, oy: float,
                  camera: CameraModel | None = None) -> np.ndarray:
        if camera is not None and not camera.is_pinhole:
            return lens_rays(camera, ox, oy)
        u, v = np.meshgrid(np.arange(width) + ox, np.arange(height) + oy)
        pix = np.stack([u, v, np.ones_like(u)], axis=-1)  # [H, W, 3]
        return pix @ np.linalg.inv(K).T  # directions with z = 1 in the camera frame

    def _shade(self, world_from_cam: np.ndarray, K: np.ndarray, width: int, height: int, ox: float,
               oy: float, camera: CameraModel | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        # [H, W, 3], z = 1; a ray the lens cannot reach is NaN and hits nothing (black, depth inf, no label).
        d_cam = self._rays_cam(K, width, height, ox, oy, camera)
        R, t = world_from_cam[:3, :3], world_from_cam[:3, 3]
        d_world = d_cam @ R.T
        rays = np.concatenate([np.broadcast_to(t, d_world.shape), d_world], axis=-1).astype(np.float32)
        hit = self._scene.cast_rays(o3d.core.Tensor(rays))
        t_hit = hit["t_hit"].numpy()  # in units of the direction, which has z_cam = 1: t == depth
        gid = hit["geometry_ids"].numpy().astype(np.int64)
        normals = hit["primitive_normals"].numpy()
        rgb = np.zeros((height, width, 3), np.float32)
        label = np.zeros((height, width), np.uint8)
        points = t[None, None] + d_world * t_hit[..., None]
        for g, (kind, idx) in self._geom.items():
            m = gid == g
            if not np.any(m):
                continue
            n = normals[m]
            # Normals face the camera so both sides of a quad are lit alike.
            flip = np.sum(n * d_world[m], axis=-1) > 0
            n[flip] *= -1
            shade = _AMBIENT + _DIFFUSE * np.clip(n @ _LIGHT_DIR, 0.0, 1.0)
            if kind == "plane":
                p = self.planes[idx]
                rel = points[m] - p.origin
                albedo = _bilinear(p.texture, (rel @ p.u) / p.size[0], (rel @ p.v) / p.size[1])
                label[m] = p.label
            else:
                _, _, color, lab = self.boxes[idx]
                albedo = np.broadcast_to(color.astype(np.float32), (int(m.sum()), 3))
                label[m] = lab
            rgb[m] = albedo * shade[:, None]
        depth = np.where(np.isfinite(t_hit), t_hit, np.inf).astype(np.float32)
        if self._gripper is not None:
            grays = np.concatenate([np.zeros_like(d_cam), d_cam], axis=-1).astype(np.float32)
            ghit = self._gripper.cast_rays(o3d.core.Tensor(grays))
            gt = ghit["t_hit"].numpy()
            front = np.isfinite(gt) & (gt < depth)
            gn = ghit["primitive_normals"].numpy()[front]
            gshade = 0.5 + 0.5 * np.abs(gn @ np.array([0.0, -0.6, -0.8]))
            rgb[front] = np.array([0.22, 0.22, 0.25], np.float32) * gshade[:, None]
            depth[front] = gt[front]
            label[front] = LABEL_GRIPPER
        return rgb, depth, label

    def goal_pixel(self, world_from_cam: np.ndarray, K: np.ndarray | None = None, *,
                   camera: CameraModel | None = None) -> tuple[np.ndarray, float]:
        """Projection (u, v) of the goal cube centre and its depth along camera +z (through ``camera``'s
        model when given; NaN where it does not project)."""
        cam_from_world = invert_pose(world_from_cam)
        p = cam_from_world[:3, :3] @ self.world_from_goal[:3, 3] + cam_from_world[:3, 3]
        if camera is not None and not camera.is_pinhole:
            return camera.project(p[None])[0][0], float(p[2])
        if K is None:
            if camera is None:
                raise ValueError("goal_pixel needs K or camera")
            K = camera.K
        uv = (K @ p)[:2] / p[2]
        return uv, float(p[2])


def resolve_lens(K: np.ndarray | None, width: int | None, height: int | None, camera: CameraModel | None
                 ) -> tuple[np.ndarray, int, int]:
    """(K, width, height) of a render: as given, or ``camera``'s (which given ones must agree with).

    Raises:
        ValueError: neither complete.
        ConfigError: given ones that disagree with ``camera`` (:meth:`CameraModel.check`).
    """
    if camera is None:
        if K is None or width is None or height is None:
            raise ValueError("render needs K, width and height, or a camera")
        return K, width, height
    camera.check(K, width, height, where="render")
    return camera.K, camera.width, camera.height


_LENS_RAYS: dict[tuple[CameraModel, float, float], np.ndarray] = {}


def lens_rays(camera: CameraModel, ox: float = 0.5, oy: float = 0.5) -> np.ndarray:
    """Camera-frame directions [H, W, 3] (z = 1) through each pixel of ``camera`` at offset (ox, oy) from the
    pixel's corner, as its lens model maps them (:func:`pipeline.camera.pixel_rays`: OpenCV's inverse of the
    model; NaN where the model does not reach); cached (read-only), the supersampling offsets included."""
    key = (camera, float(ox), float(oy))
    rays = _LENS_RAYS.get(key)
    if rays is None:
        from pipeline.camera import pixel_rays  # OpenCV: only distorted cameras need it

        if len(_LENS_RAYS) > 32:
            _LENS_RAYS.clear()
        rays = pixel_rays(camera, ox, oy)
        rays.setflags(write=False)
        _LENS_RAYS[key] = rays
    return rays


def _bilinear(tex: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Sample texture [H, W, 3] at normalized coordinates s (columns), t (rows) in [0, 1]."""
    H, W, _ = tex.shape
    x = np.clip(s * W - 0.5, 0, W - 1.001)
    y = np.clip(t * H - 0.5, 0, H - 1.001)
    x0, y0 = x.astype(int), y.astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    return (tex[y0, x0] * (1 - fx) * (1 - fy) + tex[y0, x0 + 1] * fx * (1 - fy)
            + tex[y0 + 1, x0] * (1 - fx) * fy + tex[y0 + 1, x0 + 1] * fx * fy)
