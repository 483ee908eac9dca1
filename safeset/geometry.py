"""Closed-form geometry of the safety function: FOV of the goal and the low-dimensional margins, with gradients.

These are the scorer's formulas (the pipeline's ``fov_score`` and ``low_dim_margin`` import them from here),
evaluated by the runtime at the query pose itself rather than interpolated from the grid (DESIGN.md
correction 8). Vectorized over N poses; numpy only. The arithmetic is that of :mod:`safeset._kernels`
(:func:`safeset._kernels.fov_cols`, :func:`safeset._kernels.mlow_cols`), the same source the runtime runs.

Convention:
    Poses are ``world_from_eef`` / ``world_from_cam`` [N, 4, 4] (see :mod:`safeset.conventions`); camera
    axes OpenCV (x right, y down, z forward), intrinsics K [3, 3], image size (width, height) in pixels,
    and optionally the lens (:class:`safeset.camera.CameraModel`: OpenCV radial-tangential or fisheye), through
    which the goal projects: pixel = K (x_d, y_d, 1). The eef approach axis is its +z axis.

    Gradients are in *twist coordinates* of the end effector: for a world-frame twist u = (v, omega)
    applied to the eef (p_dot = v, R_dot = [omega]x R; the camera moves rigidly with it,
    ``world_from_cam = world_from_eef @ eef_from_cam``), d/dt = grad^T u. grad [N, 6] = (d/dv, d/domega).
    Where a clip or the out-of-image zero is active the gradient is zero.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safeset import _kernels as _k
from safeset.camera import CameraModel
from safeset.errors import ConfigError

CONSTRAINT_KEYS = ("d_min", "d_max", "z_min", "theta_max_deg", "table_scale", "near_goal")


def constraints_dict(constraints: Mapping[str, Any] | Any) -> dict[str, float]:
    """The six low-dimensional constraint values from a mapping or an object with those attributes.

    Keys: d_min, d_max (eef-goal distance bounds, m), z_min (lowest eef height, m), theta_max_deg (largest
    approach-axis angle), table_scale (height at which the clearance margin reaches 1, m, > 0), near_goal
    (distance over which the approach-axis margin fades out, m, > 0).

    Raises:
        ConfigError: naming a missing or non-finite value, or a scale that is not > 0.
    """
    out = {}
    for key in CONSTRAINT_KEYS:
        if isinstance(constraints, Mapping):
            if key not in constraints:
                raise ConfigError(f"constraints lack {key!r} (need {', '.join(CONSTRAINT_KEYS)})")
            value = constraints[key]
        elif hasattr(constraints, key):
            value = getattr(constraints, key)
        else:
            raise ConfigError(f"constraints lack {key!r} (need {', '.join(CONSTRAINT_KEYS)})")
        try:
            v = float(value)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"constraints[{key!r}] must be a number, got {value!r}") from exc
        if not np.isfinite(v):
            raise ConfigError(f"constraints[{key!r}] must be finite, got {value!r}")
        out[key] = v
    for key in ("table_scale", "near_goal"):
        if out[key] <= 0:
            raise ConfigError(f"constraints[{key!r}] must be > 0, got {out[key]}")
    return out


def _poses(T: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(T, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] != (4, 4):
        raise ValueError(f"{name} must have shape (N, 4, 4), got {a.shape}")
    return a


def _vec(x: ArrayLike, n: int, name: str) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=np.float64).ravel()
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be {n} finite numbers, got {x!r}")
    return a


def _model(goal: ArrayLike, K: ArrayLike | None = None, width: float = 1.0, height: float = 1.0,
           sigma: float = 1.0, constraints: Mapping[str, Any] | Any = None,
           camera: CameraModel | None = None) -> list[float]:
    m = np.zeros(_k.NMODEL)
    m[_k.GOAL:_k.GOAL + 3] = _vec(goal, 3, "goal")
    if K is not None:
        Ka = np.asarray(K, dtype=np.float64)
        if Ka.shape != (3, 3) or not np.all(np.isfinite(Ka)):
            raise ValueError(f"K must be a finite 3x3 matrix, got shape {Ka.shape}")
        if not (width > 0 and height > 0 and sigma > 0):
            raise ValueError(f"width, height and sigma must be > 0, got {width}, {height}, {sigma}")
        m[_k.KCAM:_k.KCAM + 9] = Ka.ravel()
        m[_k.WIDTH], m[_k.HEIGHT], m[_k.SIGMA] = float(width), float(height), float(sigma)
        m[_k.LENS:_k.LENS + _k.NLENS] = _k.PINHOLE_LENS
        if camera is not None:
            if not isinstance(camera, CameraModel):
                raise TypeError(f"camera must be a safeset.camera.CameraModel, got {type(camera).__name__}")
            camera.check(Ka, width, height, where="FOV")
            m[_k.LENS:_k.LENS + _k.NLENS] = camera.lens_block
    if constraints is not None:
        c = constraints_dict(constraints)
        for key, idx in zip(CONSTRAINT_KEYS, (_k.DMIN, _k.DMAX, _k.ZMIN, _k.THMAX, _k.TSCALE, _k.NEAR), strict=True):
            m[idx] = c[key]
    return m.tolist()


def _rot_cols(T: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
    return tuple(T[:, i, j] for i in range(3) for j in range(3))


def _stack6(n: int, g: tuple[Any, ...]) -> NDArray[np.float64]:
    return np.stack([np.broadcast_to(np.asarray(x, dtype=np.float64), (n,)) for x in g], axis=1)


def fov(world_from_cam: ArrayLike, goal: ArrayLike, K: ArrayLike, width: float, height: float, sigma: float, *,
        camera: CameraModel | None = None,
        ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """FOV [N] in [0, 1]: a Gaussian of the goal's pixel distance from the image centre.

    ``exp(-(du^2 + dv^2) / 2)`` with du = (u - W/2) / (sigma W), dv = (v - H/2) / (sigma H), (u, v) the goal's
    pixel (through the lens of ``camera`` when given); zero behind the camera (depth <= 1e-6), beyond the
    lens's ``max_radius``, or outside the image. ``sigma`` is a fraction of the image size.

    Args:
        world_from_cam: [N, 4, 4] camera poses.
        goal: [3] goal position in the world frame.
        K: [3, 3] intrinsics.
        width: image width (pixels).
        height: image height (pixels).
        sigma: the Gaussian's width as a fraction of the image size.
        camera: the camera's lens model (:class:`safeset.camera.CameraModel`, e.g. a demo store's
            ``DemoDataset.camera``); its K and size must be ``K``, ``width``, ``height``. None: a pinhole.

    Returns:
        (fov [N], uv [N, 2] the goal's (distorted) pixel, z [N] its depth in the camera).

    Raises:
        ConfigError: ``camera`` has another K or size than the ones given.
    """
    T = _poses(world_from_cam, "world_from_cam")
    m = _model(goal, K, width, height, sigma, camera=camera)
    with np.errstate(all="ignore"):
        f, u, v, z = _k.fov_cols(*_rot_cols(T), T[:, 0, 3], T[:, 1, 3], T[:, 2, 3], T[:, 0, 3], T[:, 1, 3],
                                 T[:, 2, 3], m, False)[:4]
    n = T.shape[0]
    return (np.broadcast_to(f, (n,)).astype(np.float64), np.stack([u, v], axis=1),
            np.asarray(z, dtype=np.float64))


def fov_and_grad(world_from_eef: ArrayLike, eef_from_cam: ArrayLike, goal: ArrayLike, K: ArrayLike, width: float,
                 height: float, sigma: float, *, camera: CameraModel | None = None,
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """FOV [N] of the camera at ``world_from_eef @ eef_from_cam`` and its eef twist gradient [N, 6].

    The goal in camera coordinates p_c = R_c^T (g - t_c) moves as p_c_dot = R_c^T (-v + (g - t_e) x omega); the
    pixel follows through the lens Jacobian (chain rule). Arguments as :func:`fov`, with eef poses [N, 4, 4] and
    ``eef_from_cam`` [4, 4].
    """
    E = _poses(world_from_eef, "world_from_eef")
    ec = np.asarray(eef_from_cam, dtype=np.float64)
    if ec.shape != (4, 4) or not np.all(np.isfinite(ec)):
        raise ValueError(f"eef_from_cam must be a finite 4x4 pose, got shape {ec.shape}")
    C = E @ ec
    m = _model(goal, K, width, height, sigma, camera=camera)
    with np.errstate(all="ignore"):
        r = _k.fov_cols(*_rot_cols(C), C[:, 0, 3], C[:, 1, 3], C[:, 2, 3], E[:, 0, 3], E[:, 1, 3], E[:, 2, 3], m,
                        True)
    n = E.shape[0]
    return np.broadcast_to(r[0], (n,)).astype(np.float64), _stack6(n, r[4:])


def approach_angle_deg(world_from_eef: ArrayLike, goal: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Angle [N] (degrees) between the eef approach axis (+z) and the direction to the goal, and the distance [N]."""
    E = _poses(world_from_eef, "world_from_eef")
    g = _vec(goal, 3, "goal")
    v = g - E[:, :3, 3]
    d = np.linalg.norm(v, axis=1)
    cs = np.einsum("ni,ni->n", E[:, :3, 2], v) / np.maximum(d, 1e-12)
    return np.degrees(np.arccos(np.clip(cs, -1.0, 1.0))), d


def _mlow(world_from_eef: ArrayLike, goal: ArrayLike, constraints: Mapping[str, Any] | Any, grad: bool
          ) -> tuple[Any, ...]:
    E = _poses(world_from_eef, "world_from_eef")
    m = _model(goal, constraints=constraints)
    with np.errstate(all="ignore"):
        r = _k.mlow_cols(E[:, 0, 2], E[:, 1, 2], E[:, 2, 2], E[:, 0, 3], E[:, 1, 3], E[:, 2, 3], m, grad)
    return (E.shape[0],) + tuple(r)


def low_dim_margin(world_from_eef: ArrayLike, goal: ArrayLike, constraints: Mapping[str, Any] | Any
                   ) -> NDArray[np.float64]:
    """m_low [N] in [-1, 1]: the smallest normalized signed margin of the low-dimensional constraints.

    ``min(clip(m_dist), clip(m_table), m_angle)`` with m_dist = min(d - d_min, d_max - d) / half,
    half = max((d_max - d_min) / 2, 1e-6), d the eef-goal distance; m_table = (z - z_min) / table_scale;
    m_angle = 1 - (1 - clip((theta_max - angle) / max(theta_max, 1e-6))) * min(d / near_goal, 1) (the angle
    constraint fades out near the goal, where the angle is undefined); clips to [-1, 1]. >= 0 inside every
    constraint.

    Args:
        world_from_eef: [N, 4, 4] eef poses.
        goal: [3] goal position.
        constraints: mapping (or object) with d_min, d_max, z_min, theta_max_deg, table_scale, near_goal.
    """
    n, ml = _mlow(world_from_eef, goal, constraints, False)[:2]
    return np.broadcast_to(np.asarray(ml, dtype=np.float64), (n,)).copy()


def low_dim_margin_and_grad(world_from_eef: ArrayLike, goal: ArrayLike, constraints: Mapping[str, Any] | Any
                            ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(m_low [N], its eef twist gradient [N, 6]); see :func:`low_dim_margin`."""
    r = _mlow(world_from_eef, goal, constraints, True)
    n = r[0]
    return np.broadcast_to(np.asarray(r[1], dtype=np.float64), (n,)).copy(), _stack6(n, r[2:])
