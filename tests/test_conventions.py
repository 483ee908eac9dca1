"""Conventions: quaternion order, pose round trips, SO(3) maps, checked against scipy."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from safeset import conventions as cv

ATOL = 1e-12


@pytest.fixture
def rotations() -> Rotation:
    return Rotation.random(500, random_state=0)


def test_quat_matches_scipy(rotations: Rotation) -> None:
    q_ref = rotations.as_quat()  # scipy: (x, y, z, w)
    q_ref[q_ref[:, 3] < 0] *= -1
    np.testing.assert_allclose(cv.matrix_to_quat(rotations.as_matrix()), q_ref, atol=ATOL)
    np.testing.assert_allclose(cv.quat_to_matrix(q_ref), rotations.as_matrix(), atol=ATOL)


def test_matrix_to_quat_near_pi() -> None:
    R = Rotation.from_rotvec([[np.pi - 1e-9, 0, 0], [0, np.pi, 0], [1, 1, 1e-8]]).as_matrix()
    np.testing.assert_allclose(cv.quat_to_matrix(cv.matrix_to_quat(R)), R, atol=1e-9)


def test_xyzw_wxyz_round_trip(rotations: Rotation) -> None:
    q = rotations.as_quat()
    wxyz = cv.xyzw_to_wxyz(q)
    np.testing.assert_array_equal(wxyz[:, 0], q[:, 3])
    np.testing.assert_array_equal(cv.wxyz_to_xyzw(wxyz), q)
    np.testing.assert_allclose(wxyz, rotations.as_quat(scalar_first=True), atol=ATOL)


def test_pose_quat_round_trip(rotations: Rotation) -> None:
    rng = np.random.default_rng(1)
    pos = rng.normal(size=(500, 3))
    T = cv.pose_from_pos_quat(pos, rotations.as_quat())
    p2, q2 = cv.pos_quat_from_pose(T)
    np.testing.assert_allclose(p2, pos, atol=ATOL)
    np.testing.assert_allclose(cv.pose_from_pos_quat(p2, q2), T, atol=ATOL)
    np.testing.assert_allclose(cv.invert_pose(T) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    assert cv.is_rigid(T)


def test_so3_exp_log_match_scipy(rotations: Rotation) -> None:
    phi = rotations.as_rotvec()
    np.testing.assert_allclose(cv.so3_exp(phi), rotations.as_matrix(), atol=ATOL)
    np.testing.assert_allclose(cv.so3_log(rotations.as_matrix()), phi, atol=1e-10)
    tiny = np.array([[1e-9, -2e-9, 3e-10], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(cv.so3_log(cv.so3_exp(tiny)), tiny, atol=1e-15)


def test_left_jacobian_is_derivative_of_exp() -> None:
    """d/dt Exp(phi + t dphi) at t=0 equals hat(J_l(phi) dphi) Exp(phi)."""
    rng = np.random.default_rng(2)
    for _ in range(20):
        phi = rng.normal(size=3) * rng.uniform(0.0, 1.0)
        dphi = rng.normal(size=3)
        eps = 1e-6
        dR = (cv.so3_exp(phi + eps * dphi) - cv.so3_exp(phi - eps * dphi)) / (2 * eps)
        np.testing.assert_allclose(dR, cv.hat(cv.left_jacobian(phi) @ dphi) @ cv.so3_exp(phi), atol=1e-7)
        np.testing.assert_allclose(cv.left_jacobian_inv(phi) @ cv.left_jacobian(phi), np.eye(3), atol=1e-10)


def test_normalize_quat_tolerance() -> None:
    q = np.array([0.0, 0.0, 0.0, 1.001])
    np.testing.assert_allclose(cv.normalize_quat(q), [0, 0, 0, 1])
    with pytest.raises(ValueError, match="norm 1.5"):
        cv.normalize_quat([0.0, 0.0, 0.0, 1.5])
    with pytest.raises(ValueError, match="NaN"):
        cv.normalize_quat([np.nan, 0.0, 0.0, 1.0])


def test_look_at_points_camera_z_at_target() -> None:
    T = cv.look_at([0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
    z = T[:3, 2]
    np.testing.assert_allclose(z, np.array([1.0, 0.0, -1.0]) / np.sqrt(2), atol=ATOL)
    assert T[:3, 1] @ np.array([0.0, 0.0, 1.0]) < 0  # image y (down) points away from world up
    assert cv.is_rigid(T)
