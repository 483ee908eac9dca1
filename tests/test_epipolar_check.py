"""The calibration check leaves out matches on things fixed to the camera (gripper fingers, cables)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.sfm.epipolar import epipolar_check
from safeset.conventions import invert_pose, look_at, make_pose, so3_exp

pycolmap = pytest.importorskip("pycolmap")

K = np.array([[80.0, 0.0, 64.0], [0.0, 80.0, 64.0], [0.0, 0.0, 1.0]])


def _project(cam_from_world: np.ndarray, X: np.ndarray) -> np.ndarray:
    x = (K @ (cam_from_world[:3, :3] @ X.T + cam_from_world[:3, 3:4])).T
    return x[:, :2] / x[:, 2:]


def _database(path: Path, poses: list[np.ndarray], n_scene: int, n_fixed: int) -> None:
    """A COLMAP database of views of random scene points plus points fixed in the image, every pair
    verified with its true essential matrix."""
    rng = np.random.default_rng(0)
    X = rng.uniform([-0.3, -0.3, -0.05], [0.3, 0.3, 0.05], size=(n_scene, 3))
    fixed = rng.uniform(5, 123, size=(n_fixed, 2))  # e.g. the fingers: the same pixels in every view
    db = pycolmap.Database.open(path)
    cam = pycolmap.Camera(model="PINHOLE", width=128, height=128, params=[80.0, 80.0, 64.0, 64.0])
    cam_id = db.write_camera(cam)
    ids = []
    for i, T in enumerate(poses):
        img_id = db.write_image(pycolmap.Image(name=f"ep/{i:05d}.png", camera_id=cam_id))
        kp = np.concatenate([_project(invert_pose(T), X), fixed]).astype(np.float32)
        db.write_keypoints(img_id, kp)
        ids.append(img_id)
    idx = np.arange(n_scene + n_fixed, dtype=np.uint32)
    for a in range(len(poses)):
        for b in range(a + 1, len(poses)):
            rel = invert_pose(poses[b]) @ poses[a]
            t = rel[:3, 3]
            tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
            geom = pycolmap.TwoViewGeometry()
            geom.config = 2  # calibrated
            geom.E = tx @ rel[:3, :3]
            geom.inlier_matches = np.stack([idx, idx], axis=1)
            db.write_two_view_geometry(ids[a], ids[b], geom)
    db.close()


def test_matches_fixed_to_the_camera_do_not_make_a_right_mount_look_wrong(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    poses = []
    for k in range(6):  # views turning by 10-40 degrees between each other, looking at different spots
        eye = np.array([0.35 * np.cos(0.3 * k), 0.35 * np.sin(0.3 * k), 0.35])
        poses.append(look_at(eye, rng.uniform(-0.1, 0.1, size=3) * [1, 1, 0]))
    _database(tmp_path / "db.db", poses, n_scene=60, n_fixed=40)
    cams = {f"ep/{i:05d}.png": T for i, T in enumerate(poses)}
    right = epipolar_check(tmp_path / "db.db", cams, K, min_rotation_deg=10.0)
    assert right.pairs >= 3 and right.robot_px < 1e-3  # the scene points fit the true poses exactly
    assert right.camera_fixed_fraction == pytest.approx(0.4, abs=0.03)  # the fixed ones are left out
    bad = {n: T @ make_pose(so3_exp(np.deg2rad([3.0, 0.0, 0.0])), [0.02, 0.0, 0.0]) for n, T in cams.items()}
    wrong = epipolar_check(tmp_path / "db.db", bad, K, min_rotation_deg=10.0)
    assert wrong.robot_px > 0.5  # a wrong mount still shows
