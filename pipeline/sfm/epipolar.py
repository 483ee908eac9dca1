"""The calibration check: do the robot-frame camera poses explain the verified matches?"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.sim3 import rotation_angle_deg
from safeset.conventions import invert_pose


@dataclass(frozen=True, kw_only=True)
class EpipolarCheck:
    """How well given poses explain the verified matches, against how well each pair's own geometry does."""

    robot_px: float  # median Sampson distance (image pixels) under the robot-frame poses
    own_px: float  # median Sampson distance under each pair's own essential matrix (the match noise)
    pairs: int  # image pairs used

    @property
    def ratio(self) -> float:
        return self.robot_px / max(self.own_px, 1e-12)


def epipolar_check(database: Path, world_from_cam: dict[str, np.ndarray], K: np.ndarray, upscale: int = 1,
                   max_pairs: int = 400, min_rotation_deg: float = 10.0, min_baseline_m: float = 1e-3,
                   seed: int = 0) -> EpipolarCheck:
    """A calibration check that needs no reconstruction: do the robot-frame poses explain the matches?

    With the right ``eef_from_cam`` the poses explain the verified matches about as well as each pair's own
    essential matrix (the match noise); a wrong mount tilts every epipolar line. A mount error conjugates
    the relative camera motions, so it shows in proportion to how much a pair rotates: only pairs that
    rotate at least ``min_rotation_deg`` are used (all pairs when fewer than 10 do). Pairs with less than
    ``min_baseline_m`` baseline (a robot holding still) have no epipolar geometry and are skipped.

    Args:
        world_from_cam: image name -> [4, 4] robot-frame camera pose.
        K: [3, 3] native intrinsics; the keypoints are in images upscaled by ``upscale``.
    """
    import pycolmap

    Ks = np.asarray(K, np.float64).copy()
    Ks[:2] *= upscale
    Kinv = np.linalg.inv(Ks)

    def sampson(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
        h1 = np.concatenate([x1, np.ones((len(x1), 1))], axis=1)
        h2 = np.concatenate([x2, np.ones((len(x2), 1))], axis=1)
        Fx1, Ftx2 = h1 @ F.T, h2 @ F
        den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
        return np.sqrt(np.sum(h2 * Fx1, axis=1) ** 2 / np.maximum(den, 1e-300))

    db = pycolmap.Database.open(database)
    try:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, geoms = db.read_two_view_geometries()
        candidates: dict[bool, list[tuple[int, np.ndarray]]] = {True: [], False: []}
        for k, pid in enumerate(pair_ids):
            id1, id2 = pycolmap.pair_id_to_image_pair(int(pid))
            n1, n2 = names.get(id1), names.get(id2)
            if n1 not in world_from_cam or n2 not in world_from_cam or len(geoms[k].inlier_matches) == 0:
                continue
            cam2_from_cam1 = invert_pose(world_from_cam[n2]) @ world_from_cam[n1]
            if np.linalg.norm(cam2_from_cam1[:3, 3]) < min_baseline_m or not np.any(geoms[k].E):
                continue
            rotating = bool(rotation_angle_deg(np.eye(3), cam2_from_cam1[:3, :3]) >= min_rotation_deg)
            candidates[rotating].append((k, cam2_from_cam1))
        chosen = candidates[True] if len(candidates[True]) >= 10 else candidates[True] + candidates[False]
        order = np.random.default_rng(seed).permutation(len(chosen))[:max_pairs]
        robot, own = [], []
        for idx in order:
            k, cam2_from_cam1 = chosen[idx]
            id1, id2 = pycolmap.pair_id_to_image_pair(int(pair_ids[k]))
            matches = np.asarray(geoms[k].inlier_matches)
            x1 = np.asarray(db.read_keypoints(id1))[matches[:, 0], :2].astype(np.float64)
            x2 = np.asarray(db.read_keypoints(id2))[matches[:, 1], :2].astype(np.float64)
            t = cam2_from_cam1[:3, 3]
            tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
            robot.append(sampson(Kinv.T @ tx @ cam2_from_cam1[:3, :3] @ Kinv, x1, x2))
            own.append(sampson(Kinv.T @ np.asarray(geoms[k].E) @ Kinv, x1, x2))
    finally:
        db.close()
    if not robot:
        return EpipolarCheck(robot_px=float("inf"), own_px=float("inf"), pairs=0)
    return EpipolarCheck(robot_px=float(np.median(np.concatenate(robot))) / upscale,
                         own_px=float(np.median(np.concatenate(own))) / upscale, pairs=len(robot))


__all__ = ["EpipolarCheck", "epipolar_check"]
