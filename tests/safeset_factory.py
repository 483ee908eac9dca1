"""Small safe-set artifacts written with the same schema code the grid stage uses.

A tabletop scene: a goal on the table, an eef above it whose +z (approach) axis points down at the reference
orientation, a camera on the eef looking along that axis (a pinhole, or a lens: ``camera_model``, ``D``). The artifact stores a rho field on the grid
(smooth random, or constant) with holes in the support; FOV and m_low come from the scene's geometry, as on
the robot. ``h_direct`` scores a pose with the same formulas independently of the runtime (through
:mod:`safeset.geometry` and an explicit multilinear interpolation of rho), for ground-truth checks.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from safeset import geometry
from safeset.camera import CameraModel
from safeset.conventions import make_pose, matrix_to_quat, so3_exp
from safeset.schema import (
    ArtifactInfo,
    Camera,
    FilterSettings,
    SafeSetGrid,
    ScoringSettings,
    StorageOptions,
    write_safeset,
)

# The option object of write_safeset that owns each field (write_options routes flat overrides by this).
_OPTION_CLASSES = {"grid": SafeSetGrid, "scoring": ScoringSettings, "filtering": FilterSettings, "info": ArtifactInfo,
                   "storage": StorageOptions}


@dataclass
class Scene:
    """A test scene and the grid it is sampled on."""

    goal: tuple[float, float, float] = (0.5, 0.0, 0.05)
    lower: tuple[float, ...] = (0.35, -0.15, 0.15, -0.6, -0.6, -0.6)
    step: tuple[float, ...] = (0.05, 0.05, 0.05, 0.3, 0.3, 0.3)
    shape: tuple[int, ...] = (7, 7, 7, 5, 5, 5)
    reference_rotvec: tuple[float, float, float] = (np.pi, 0.0, 0.0)  # eef +z points down
    focal: float = 70.0
    width: int = 84
    height: int = 84
    cam_offset: tuple[float, float, float] = (0.0, 0.02, 0.0)
    camera_model: str = "pinhole"  # the lens (safeset.camera): "pinhole", "opencv" or "fisheye"
    D: tuple[float, ...] = ()  # its distortion coefficients, OpenCV's order
    fov_sigma: float = 0.35
    constraints: dict = field(default_factory=lambda: {"d_min": 0.05, "d_max": 0.5, "z_min": 0.14,
                                                       "theta_max_deg": 50.0, "table_scale": 0.05,
                                                       "near_goal": 0.08})
    tau: float = 0.3
    kappa: float = 0.5
    h_out: float = -1.0
    alpha: float = 10.0
    dt: float = 0.05
    rho: str = "smooth"  # "smooth" (random cosines in [0.45, 1]) or "constant" (rho_value)
    rho_value: float = 0.9
    seed: int = 0
    holes: int = 6  # support holes (balls of radius 2.2 nodes in index space)
    support_radius: float | None = None  # nodes with |p - goal_xy at the grid centre| above it have no support

    @property
    def reference_quat_xyzw(self) -> np.ndarray:
        return matrix_to_quat(so3_exp(np.asarray(self.reference_rotvec, dtype=float)))

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.focal, 0.0, self.width / 2], [0.0, self.focal, self.height / 2], [0.0, 0.0, 1.0]])

    @property
    def eef_from_cam(self) -> np.ndarray:
        return make_pose(so3_exp([0.02, -0.01, 0.0]), self.cam_offset)

    @property
    def camera(self) -> dict:
        return {"K": self.K, "width": self.width, "height": self.height, "eef_from_cam": self.eef_from_cam,
                "model": self.camera_model, "D": list(self.D)}

    @property
    def lens(self) -> CameraModel:
        """K, image size and lens model."""
        return CameraModel(K=self.K, width=self.width, height=self.height, model=self.camera_model, D=self.D)

    def axis(self, k: int) -> np.ndarray:
        return self.lower[k] + self.step[k] * np.arange(self.shape[k])

    def nodes(self) -> np.ndarray:
        """Grid node coordinates [n0..n5, 6]."""
        return np.stack(np.meshgrid(*[self.axis(k) for k in range(6)], indexing="ij"), axis=-1)

    def rho_field(self) -> np.ndarray:
        """rho [n0..n5] in [0, 1] (before the support mask)."""
        if self.rho == "constant":
            return np.full(self.shape, self.rho_value)
        rng = np.random.default_rng(self.seed)
        xi = self.nodes()
        scale = np.array([1 / 0.15] * 3 + [1 / 0.8] * 3)
        s = np.zeros(self.shape)
        for _ in range(4):
            w = rng.normal(size=6) * scale
            s += rng.uniform(0.3, 1.0) * np.cos(xi @ w + rng.uniform(0, 2 * np.pi))
        return np.clip(0.72 + 0.14 * s, 0.0, 1.0)

    def support(self) -> np.ndarray:
        sup = np.ones(self.shape, dtype=bool)
        rng = np.random.default_rng(self.seed + 1)
        idx = np.stack(np.meshgrid(*[np.arange(n) for n in self.shape], indexing="ij"), axis=-1)
        for _ in range(self.holes):
            c = rng.uniform(0, np.array(self.shape) - 1)
            sup &= np.linalg.norm(idx - c, axis=-1) > 2.2
        if self.support_radius is not None:
            centre = np.array([self.goal[0], self.goal[1], np.mean(self.axis(2))])
            sup &= np.linalg.norm(self.nodes()[..., :3] - centre, axis=-1) <= self.support_radius
        return sup

    def pose(self, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(pos [..., 3], quat_xyzw [..., 4]) of grid coordinates xi [..., 6]."""
        xi = np.asarray(xi, dtype=float)
        R = so3_exp(np.asarray(self.reference_rotvec)) @ so3_exp(xi[..., 3:])
        return xi[..., :3].copy(), matrix_to_quat(R)

    def rho_direct(self, xi: np.ndarray, dtype: str = "float32") -> tuple[np.ndarray, np.ndarray]:
        """(rho [N] as stored in ``dtype`` and interpolated by an explicit loop over the 64 cell corners,
        on-support [N] bool of the nearest node) at grid coordinates xi [N, 6] inside the grid."""
        xi = np.atleast_2d(np.asarray(xi, dtype=float))
        sup = self.support()
        rho = np.where(sup, self.rho_field(), 0.0).astype(dtype).astype(float)
        g = (xi - np.asarray(self.lower)) / np.asarray(self.step)
        i = np.clip(np.floor(g), 0, np.asarray(self.shape) - 2).astype(int)
        f = np.clip(g - i, 0, 1)
        r = np.zeros(len(xi))
        for bits in itertools.product((0, 1), repeat=6):
            b = np.array(bits)
            w = np.prod(np.where(b, f, 1 - f), axis=1)
            r += w * rho[tuple((i + b).T)]
        return r, sup[tuple((i + (f >= 0.5)).T)]

    def h_direct(self, xi: np.ndarray, dtype: str = "float32") -> np.ndarray:
        """h [N] at grid coordinates xi [N, 6] inside the grid and on the support, scored from the scene
        (geometry at the pose, rho by :meth:`rho_direct`); nan off the support."""
        xi = np.atleast_2d(np.asarray(xi, dtype=float))
        r, near = self.rho_direct(xi, dtype)
        pos, quat = self.pose(xi)
        from safeset.conventions import pose_from_pos_quat

        T = pose_from_pos_quat(pos, quat)
        fov = geometry.fov(T @ self.eef_from_cam, self.goal, self.K, self.width, self.height, self.fov_sigma,
                           camera=self.lens)[0]
        m_low = geometry.low_dim_margin(T, self.goal, self.constraints)
        return np.where(near, np.minimum(fov * r - self.tau, self.kappa * m_low), np.nan)


# The name the shipping tests use.
Analytic = Scene


def write_options(**fields) -> dict:
    """write_safeset's option objects (grid, camera, scoring, filtering, info, storage) from their fields given
    flat (e.g. ``tau=0.3, layout="zip"``); ``camera`` may be a :class:`Camera` or a mapping."""
    groups: dict[str, dict] = {name: {} for name in _OPTION_CLASSES}
    camera = fields.pop("camera")
    for key, value in fields.items():
        owner = [name for name, cls in _OPTION_CLASSES.items() if key in {f.name for f in dataclasses.fields(cls)}]
        if not owner:
            raise TypeError(f"write_safeset has no option {key!r}")
        groups[owner[0]][key] = value
    options = {name: _OPTION_CLASSES[name](**values) for name, values in groups.items()}
    options["camera"] = Camera.from_dict(camera) if isinstance(camera, Mapping) else camera
    return options


def scene_fields(scene: Scene) -> dict:
    """The flat write_safeset fields of ``scene`` (see :func:`write_options`)."""
    support = scene.support()
    rho = scene.rho_field()
    return dict(
        rho=rho, support=support, lower=scene.lower, step=scene.step, reference_quat_xyzw=scene.reference_quat_xyzw,
        camera=scene.camera, goal_position=scene.goal, fov_sigma=scene.fov_sigma, constraints=scene.constraints,
        tau=scene.tau, kappa=scene.kappa, h_out=scene.h_out, alpha=scene.alpha, dt=scene.dt,
        components={"recog": np.where(support, rho, 0.0)},
        encoder_id="test-encoder", encoder_hash="sha256:0", input_hashes={"score": "sha256:1"},
        params={"rho": scene.rho, "seed": scene.seed}, provenance={"writer": "tests/safeset_factory.py"},
    )


def write_scene(path: Path, scene: Scene | None = None, **overrides) -> Path:
    """Write ``scene`` with :func:`safeset.schema.write_safeset`; ``overrides`` replace fields of its option
    objects by name (e.g. ``dtype="float64"``, ``camera={...}``, ``provenance={...}``)."""
    return write_safeset(path, **write_options(**(scene_fields(scene or Scene()) | overrides)))


write_analytic = write_scene
