"""Frames, pose naming, quaternion order and camera axes: the one place they are written down.

Convention:
    - World frame W is the robot base frame. Units: metres, radians, seconds.
    - A pose ``a_from_b`` is a 4x4 homogeneous matrix that maps coordinates expressed in frame b to
      frame a: ``p_a = a_from_b @ p_b``. Examples: ``world_from_eef``, ``eef_from_cam``,
      ``world_from_cam = world_from_eef @ eef_from_cam``, ``cam_from_world = inv(world_from_cam)``.
    - Quaternions are stored as (x, y, z, w), as scipy and robosuite do. COLMAP and gsplat use
      (w, x, y, z); convert at the boundary with :func:`xyzw_to_wxyz` / :func:`wxyz_to_xyzw`.
    - Camera axes are OpenCV's: x right, y down, z forward. Intrinsics K are 3x3, image size (W, H).
    - Images are uint8 HWC RGB with the top row first (robosuite renders upside down: flip on read).
    - Rotation vectors phi are axis * angle with |phi| <= pi; ``so3_exp(phi)`` is the rotation matrix.

This module is part of the robot-side runtime, so it imports numpy only. The offline pipeline
imports it from here.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safeset import _kernels as _k

QUAT_ORDER = "xyzw"
CAMERA_AXES = "opencv"  # x right, y down, z forward
WORLD_FRAME = "robot_base"
UNITS = {"length": "m", "angle": "rad", "time": "s"}

# Quaternions further than this from unit norm are rejected rather than renormalized.
QUAT_NORM_TOL = 1e-2


def conventions_dict() -> dict:
    """The conventions as plain data, stored in every artifact's attributes."""
    return {
        "world_frame": WORLD_FRAME,
        "pose_naming": "a_from_b maps coordinates in b to a (4x4)",
        "quaternion_order": QUAT_ORDER,
        "camera_axes": CAMERA_AXES,
        "units": dict(UNITS),
        "image_layout": "uint8 HWC RGB, top row first",
    }


def xyzw_to_wxyz(q: ArrayLike) -> NDArray[np.float64]:
    """Reorder quaternions [..., 4] from (x, y, z, w) to (w, x, y, z)."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., 3:4], q[..., 0:3]], axis=-1)


def wxyz_to_xyzw(q: ArrayLike) -> NDArray[np.float64]:
    """Reorder quaternions [..., 4] from (w, x, y, z) to (x, y, z, w)."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)


def normalize_quat(q: ArrayLike, tol: float = QUAT_NORM_TOL) -> NDArray[np.float64]:
    """Renormalize quaternions [..., 4] whose norm is within ``tol`` of 1; raise beyond.

    Raises:
        ValueError: naming the offending norm, if any quaternion is non-finite or off unit norm.
    """
    q = np.asarray(q, dtype=np.float64)
    if not np.all(np.isfinite(q)):
        raise ValueError("quaternion contains NaN or inf")
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    bad = np.abs(norm[..., 0] - 1.0) > tol
    if np.any(bad):
        idx = np.argwhere(bad)[0]
        raise ValueError(
            f"quaternion at index {tuple(int(i) for i in idx)} has norm {float(norm[tuple(idx)][0]):.6g}, "
            f"more than {tol} from 1"
        )
    return q / norm


def quat_to_matrix(q_xyzw: ArrayLike) -> NDArray[np.float64]:
    """Rotation matrices [..., 3, 3] from unit quaternions [..., 4] in (x, y, z, w) order."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat(R: ArrayLike) -> NDArray[np.float64]:
    """Unit quaternions [..., 4] in (x, y, z, w) order with w >= 0 from rotation matrices [..., 3, 3].

    Uses Shepperd's method: pick the largest of (w, x, y, z) to divide by, so it is stable everywhere.
    """
    R = np.asarray(R, dtype=np.float64)
    batch = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    r00, r11, r22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    tr = r00 + r11 + r22
    # One candidate per choice of divisor, rows (x, y, z, w); keep the best-conditioned one.
    cands = np.stack(
        [
            [1 + r00 - r11 - r22, R[:, 0, 1] + R[:, 1, 0], R[:, 0, 2] + R[:, 2, 0], R[:, 2, 1] - R[:, 1, 2]],
            [R[:, 0, 1] + R[:, 1, 0], 1 + r11 - r00 - r22, R[:, 1, 2] + R[:, 2, 1], R[:, 0, 2] - R[:, 2, 0]],
            [R[:, 0, 2] + R[:, 2, 0], R[:, 1, 2] + R[:, 2, 1], 1 + r22 - r00 - r11, R[:, 1, 0] - R[:, 0, 1]],
            [R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1], 1 + tr],
        ]
    )  # [4 choices, 4 components, N]
    choice = np.argmax(np.stack([r00, r11, r22, tr]), axis=0)
    q = cands[choice, :, np.arange(R.shape[0])]  # [N, 4]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    return q.reshape(batch + (4,))


# How an orientation is written in a flat state vector (LeRobot's observation.state, robot drivers).
ORIENTATION_FORMATS = ("quat_xyzw", "quat_wxyz", "axis_angle")


def orientation_size(fmt: str) -> int:
    """Entries of an orientation in ``fmt`` (one of :data:`ORIENTATION_FORMATS`); ValueError otherwise."""
    if fmt not in ORIENTATION_FORMATS:
        raise ValueError(f"orientation_format must be one of {ORIENTATION_FORMATS}, got {fmt!r}")
    return 3 if fmt == "axis_angle" else 4


def orientation_to_matrix(rot: ArrayLike, fmt: str) -> NDArray[np.float64]:
    """Rotation matrices [..., 3, 3] from orientations [..., 3 | 4] in ``fmt``; quaternions are renormalised
    (:func:`normalize_quat` raises ValueError on one far from unit norm)."""
    orientation_size(fmt)
    if fmt == "axis_angle":
        return so3_exp(rot)
    q = np.asarray(rot, dtype=np.float64) if fmt == "quat_xyzw" else wxyz_to_xyzw(rot)
    return quat_to_matrix(normalize_quat(q))


def matrix_to_orientation(R: ArrayLike, fmt: str) -> NDArray[np.float64]:
    """Orientations [..., 3 | 4] in ``fmt`` from rotation matrices [..., 3, 3] (quaternions with w >= 0,
    rotation vectors with norm <= pi): the inverse of :func:`orientation_to_matrix`."""
    orientation_size(fmt)
    if fmt == "axis_angle":
        return so3_log(R)
    q = matrix_to_quat(R)
    return q if fmt == "quat_xyzw" else xyzw_to_wxyz(q)


def hat(v: ArrayLike) -> NDArray[np.float64]:
    """Skew-symmetric matrices [..., 3, 3] with hat(a) @ b = a x b, from vectors [..., 3]."""
    v = np.asarray(v, dtype=np.float64)
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1] = -v[..., 2]
    S[..., 0, 2] = v[..., 1]
    S[..., 1, 0] = v[..., 2]
    S[..., 1, 2] = -v[..., 0]
    S[..., 2, 0] = -v[..., 1]
    S[..., 2, 1] = v[..., 0]
    return S


def _sinc_terms(theta: NDArray[np.float64]) -> tuple[NDArray, NDArray, NDArray]:
    """a = sin t / t, b = (1 - cos t) / t^2, c = (t - sin t) / t^3 with Taylor series near 0."""
    small = theta < 1e-4
    t = np.where(small, 1.0, theta)
    t2 = theta * theta
    a = np.where(small, 1 - t2 / 6 + t2 * t2 / 120, np.sin(t) / t)
    b = np.where(small, 0.5 - t2 / 24 + t2 * t2 / 720, (1 - np.cos(t)) / (t * t))
    c = np.where(small, 1 / 6 - t2 / 120 + t2 * t2 / 5040, (t - np.sin(t)) / (t * t * t))
    return a, b, c


def so3_exp(phi: ArrayLike) -> NDArray[np.float64]:
    """Rotation matrices [..., 3, 3] from rotation vectors [..., 3] (Rodrigues)."""
    phi = np.asarray(phi, dtype=np.float64)
    theta = np.linalg.norm(phi, axis=-1)
    a, b, _ = _sinc_terms(theta)
    K = hat(phi)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def so3_log(R: ArrayLike) -> NDArray[np.float64]:
    """Rotation vectors [..., 3] with norm in [0, pi] from rotation matrices [..., 3, 3].

    Goes through the quaternion, which is accurate near 0 and near pi alike; the log itself is the runtime's
    (:func:`safeset._kernels.quat_log`).
    """
    q = matrix_to_quat(R)  # w >= 0
    c = q.reshape(-1, 4).T
    with np.errstate(all="ignore"):  # both branches are computed (where): the unused one may divide by ~0
        phi = np.stack(_k.quat_log(c[0], c[1], c[2], c[3]), axis=-1)
    return phi.reshape(q.shape[:-1] + (3,))


def left_jacobian(phi: ArrayLike) -> NDArray[np.float64]:
    """SO(3) left Jacobian J_l(phi) [..., 3, 3]: d/dt Exp(phi) = hat(J_l phi_dot) Exp(phi)."""
    phi = np.asarray(phi, dtype=np.float64)
    theta = np.linalg.norm(phi, axis=-1)
    _, b, c = _sinc_terms(theta)
    K = hat(phi)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + b[..., None, None] * K + c[..., None, None] * (K @ K)


def left_jacobian_inv(phi: ArrayLike) -> NDArray[np.float64]:
    """Inverse of the SO(3) left Jacobian [..., 3, 3], in closed form: I - K/2 + d K^2, K = hat(phi), with the
    runtime's coefficient d (:func:`safeset._kernels.jl_inv_coef`)."""
    phi = np.asarray(phi, dtype=np.float64)
    with np.errstate(all="ignore"):
        d = np.asarray(_k.jl_inv_coef(np.sum(phi * phi, axis=-1)), dtype=np.float64)
    K = hat(phi)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye - 0.5 * K + d[..., None, None] * (K @ K)


def make_pose(R: ArrayLike, t: ArrayLike) -> NDArray[np.float64]:
    """Homogeneous poses [..., 4, 4] from rotations [..., 3, 3] and translations [..., 3]."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(batch + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def pose_from_pos_quat(pos: ArrayLike, quat_xyzw: ArrayLike) -> NDArray[np.float64]:
    """Poses [..., 4, 4] from positions [..., 3] and (x, y, z, w) quaternions [..., 4]."""
    return make_pose(quat_to_matrix(quat_xyzw), pos)


def pos_quat_from_pose(T: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Positions [..., 3] and (x, y, z, w) quaternions [..., 4] from poses [..., 4, 4]."""
    T = np.asarray(T, dtype=np.float64)
    return T[..., :3, 3].copy(), matrix_to_quat(T[..., :3, :3])


def invert_pose(T: ArrayLike) -> NDArray[np.float64]:
    """Inverse of rigid poses [..., 4, 4] (``b_from_a`` from ``a_from_b``)."""
    T = np.asarray(T, dtype=np.float64)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_pose(Rt, -(Rt @ T[..., :3, 3:4])[..., 0])


def is_rigid(T: ArrayLike, atol: float = 1e-6) -> bool:
    """True if every pose [..., 4, 4] is finite with an orthonormal, right-handed rotation."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-2:] != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[..., :3, :3]
    ortho = np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=atol)
    last = np.allclose(T[..., 3, :], [0, 0, 0, 1], atol=atol)
    return bool(ortho and last and np.all(np.linalg.det(R) > 0))


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> NDArray[np.float64]:
    """``world_from_cam`` [4, 4] for an OpenCV camera at ``eye`` whose +z axis points at ``target``.

    The image's "up" (-y) is as close to ``up`` as possible.
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-8:  # looking along up: any perpendicular x will do
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_pose(np.stack([x, y, z], axis=1), eye)
