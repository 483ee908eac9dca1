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
    camera_fixed_fraction: float = 0.0  # matches left out: they hardly moved while the camera turned

    @property
    def ratio(self) -> float:
        return self.robot_px / max(self.own_px, 1e-12)


def epipolar_check(database: Path, world_from_cam: dict[str, np.ndarray], K: np.ndarray, upscale: int = 1,
                   max_pairs: int = 400, min_rotation_deg: float = 10.0, min_baseline_m: float = 1e-3,
                   seed: int = 0, still_px: float = 1.0, fixed_cell_px: float = 4.0, fixed_still_rate: float = 0.5,
                   ) -> EpipolarCheck:
    """A calibration check that needs no reconstruction: do the robot-frame poses explain the matches?

    With the right ``eef_from_cam`` the poses explain the verified matches about as well as each pair's own
    essential matrix (the match noise); a wrong mount tilts every epipolar line. A mount error conjugates
    the relative camera motions, so it shows in proportion to how much a pair rotates: only pairs that
    rotate at least ``min_rotation_deg`` are used (all pairs when fewer than 10 do). Pairs with less than
    ``min_baseline_m`` baseline (a robot holding still) have no epipolar geometry and are skipped.

    Matches on things fixed to the camera (gripper fingers, cables, dirt on the lens) obey no epipolar
    geometry of the scene and would make a right mount look wrong. They stay at the same pixels in every
    pair, however the camera moves, while a scene point stays put only in the pairs whose motion happens to
    keep it there (an orbit about it). So image cells (``fixed_cell_px``) where at least ``fixed_still_rate``
    of the matches of rotating pairs move less than ``still_px`` are taken as fixed to the camera, and their
    still matches are left out (``camera_fixed_fraction`` reports how many were).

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
        pairs = []
        for idx in order:
            k, cam2_from_cam1 = chosen[idx]
            id1, id2 = pycolmap.pair_id_to_image_pair(int(pair_ids[k]))
            matches = np.asarray(geoms[k].inlier_matches)
            x1 = np.asarray(db.read_keypoints(id1))[matches[:, 0], :2].astype(np.float64)
            x2 = np.asarray(db.read_keypoints(id2))[matches[:, 1], :2].astype(np.float64)
            rotating = rotation_angle_deg(np.eye(3), cam2_from_cam1[:3, :3]) >= min_rotation_deg
            pairs.append((k, cam2_from_cam1, x1, x2, rotating, np.asarray(geoms[k].E)))
    finally:
        db.close()
    # Where in the image matches of turning pairs stay still: cells fixed to the camera.
    cell = fixed_cell_px * upscale
    still_cells: dict[tuple[int, int], list[int]] = {}
    for _, _, x1, x2, rotating, _ in pairs:
        if rotating:
            still = np.linalg.norm(x2 - x1, axis=1) < still_px * upscale
            for c, st in zip(map(tuple, np.floor(x1 / cell).astype(int)), still, strict=True):
                n = still_cells.setdefault(c, [0, 0])
                n[0], n[1] = n[0] + int(st), n[1] + 1
    fixed_cells = {c for c, (n_still, n) in still_cells.items() if n >= 5 and n_still >= fixed_still_rate * n}
    robot, own, fixed, total = [], [], 0, 0
    for _, cam2_from_cam1, x1, x2, _, E in pairs:
        total += len(x1)
        if fixed_cells:
            in_cell = np.array([c in fixed_cells for c in map(tuple, np.floor(x1 / cell).astype(int))], bool)
            drop = in_cell & (np.linalg.norm(x2 - x1, axis=1) < still_px * upscale)
            fixed += int(np.sum(drop))
            x1, x2 = x1[~drop], x2[~drop]
            if not len(x1):
                continue
        t = cam2_from_cam1[:3, 3]
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        robot.append(sampson(Kinv.T @ tx @ cam2_from_cam1[:3, :3] @ Kinv, x1, x2))
        own.append(sampson(Kinv.T @ E @ Kinv, x1, x2))
    fixed_fraction = fixed / total if total else 0.0
    if not robot:
        return EpipolarCheck(robot_px=float("inf"), own_px=float("inf"), pairs=0, camera_fixed_fraction=fixed_fraction)
    return EpipolarCheck(robot_px=float(np.median(np.concatenate(robot))) / upscale,
                         own_px=float(np.median(np.concatenate(own))) / upscale, pairs=len(robot),
                         camera_fixed_fraction=fixed_fraction)


__all__ = ["EpipolarCheck", "epipolar_check"]
