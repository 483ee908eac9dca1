"""COLMAP incremental mapping and known-pose triangulation, and what is done to a model afterwards.

Convention: COLMAP's ``cam_from_world`` is ``cam_from_sfm`` before the alignment and ``cam_from_world``
(robot base) after it; poses ``a_from_b`` 4x4, OpenCV camera axes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pipeline.sfm.errors import SfmError
from pipeline.sfm.options import MapperOptions
from pipeline.sim3 import Sim3, rotation_angle_deg
from safeset.conventions import invert_pose


def _pipeline_options(opts: MapperOptions, seed: int, upscale: int = 1) -> Any:
    import pycolmap

    p = pycolmap.IncrementalPipelineOptions()
    # Pixel thresholds are in the upscaled images the features were extracted from.
    err = opts.max_reproj_error_px * upscale
    p.mapper.filter_max_reproj_error = err
    p.triangulation.merge_max_reproj_error = err
    p.triangulation.complete_max_reproj_error = err
    p.mapper.filter_min_tri_angle = opts.min_tri_angle_deg
    p.triangulation.min_angle = opts.min_tri_angle_deg
    p.num_threads = opts.num_threads
    p.random_seed = seed
    p.multiple_models = opts.multiple_models
    p.min_model_size = 3
    # The intrinsics are known (the demo store carries K): never let BA drift them.
    p.ba_refine_focal_length = False
    p.ba_refine_principal_point = False
    p.ba_refine_extra_params = False
    p.ba_global_frames_ratio = opts.ba_global_ratio
    p.ba_global_points_ratio = opts.ba_global_ratio
    p.mapper.init_min_num_inliers = opts.init_min_num_inliers
    p.mapper.abs_pose_min_num_inliers = opts.abs_pose_min_num_inliers
    p.mapper.abs_pose_refine_focal_length = False
    p.mapper.abs_pose_refine_extra_params = False
    p.mapper.random_seed = seed
    p.triangulation.random_seed = seed
    return p


def incremental_reconstruction(database: Path, image_dir: Path, out_dir: Path, opts: MapperOptions,
                               seed: int = 0, upscale: int = 1) -> tuple[Any, int]:
    """COLMAP incremental mapping; returns the largest model (SfM frame) and the number of models.

    Raises:
        SfmError: no model at all.
    """
    import pycolmap

    pycolmap.set_random_seed(seed)
    out_dir.mkdir(parents=True, exist_ok=True)
    models = pycolmap.incremental_mapping(database, image_dir, out_dir,
                                          options=_pipeline_options(opts, seed, upscale))
    if not models:
        raise SfmError("incremental mapping found no initial image pair with enough inliers and triangulation "
                       "angle: try mapper.init_min_num_inliers lower, features.upscale higher, more demos with "
                       "wider baselines, or mode=known_poses with a trusted calibration")
    best = max(models.values(), key=lambda r: r.num_reg_images())
    return best, len(models)


def reregister_images(rec: Any, names: list[str], database: Path, image_dir: Path, work_dir: Path,
                      opts: MapperOptions, seed: int = 0, upscale: int = 1) -> Any:
    """Drop ``names`` from ``rec`` (their observations, and the points no other image keeps) and let COLMAP's
    incremental mapper register them again against the rest, then triangulate and bundle-adjust the whole.

    For the cameras an alignment found misplaced (a model seeded from a planar, two-fold ambiguous pair grows a
    wrong branch): absolute pose against the consistent structure is well posed where the two-view start was not.
    Returns the model that contains the kept images (SfM frame of ``rec``); ``rec`` itself is left as it is.

    Raises:
        SfmError: the mapper returned no model.
    """
    import pycolmap

    rec = pycolmap.Reconstruction(rec)  # a copy
    by_name = {im.name: im for im in rec.images.values()}
    for n in names:
        rec.deregister_frame(by_name[n].frame_id)
    kept = next(iter(rec.reg_image_ids()), None)
    in_dir, out_dir = work_dir / "input", work_dir / "output"
    in_dir.mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(in_dir))
    pycolmap.set_random_seed(seed)
    models = pycolmap.incremental_mapping(database, image_dir, out_dir, options=_pipeline_options(opts, seed, upscale),
                                          input_path=in_dir)
    for model in models.values():
        if kept is not None and model.exists_image(kept) and model.image(kept).has_pose:
            return model
    raise SfmError(f"re-registering {len(names)} images: the mapper returned no model with the kept images")


def known_pose_reconstruction(database: Path, image_dir: Path, out_dir: Path, world_from_cam: dict[str, np.ndarray],
                              opts: MapperOptions, seed: int = 0, upscale: int = 1) -> Any:
    """Triangulate the matched features with every camera fixed at its robot-frame pose.

    Args:
        world_from_cam: image name -> [4, 4] robot-frame camera pose.
    """
    import pycolmap

    pycolmap.set_random_seed(seed)
    db = pycolmap.Database.open(database)
    try:
        cameras, images = db.read_all_cameras(), db.read_all_images()
        frame_ids = {f.frame_id: [d.id for d in f.image_ids] for f in db.read_all_frames()}
    finally:
        db.close()
    rec = pycolmap.Reconstruction()
    for cam in cameras:
        rec.add_camera_with_trivial_rig(cam)
    for im in images:
        # add_image_with_trivial_frame sets frame_id = image_id: it must match the database's frames.
        if frame_ids.get(im.image_id) != [im.image_id]:
            raise SfmError(f"database frame ids do not follow image ids (image {im.name}); cannot fix poses")
        cam_from_world = invert_pose(world_from_cam[im.name])
        new = pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id)
        rec.add_image_with_trivial_frame(new, pycolmap.Rigid3d(cam_from_world[:3]))
    out_dir.mkdir(parents=True, exist_ok=True)
    return pycolmap.triangulate_points(rec, database, image_dir, out_dir, clear_points=True,
                                       options=_pipeline_options(opts, seed, upscale), refine_intrinsics=False)


def sfm_from_cam_poses(rec: Any) -> dict[str, np.ndarray]:
    """Registered images' poses ``world_from_cam`` [4, 4] in the reconstruction's frame, by name."""
    out = {}
    for im in rec.images.values():
        if im.has_pose:
            out[im.name] = invert_pose(np.vstack([im.cam_from_world().matrix(), [0, 0, 0, 1]]))
    return out


def transform_reconstruction(rec: Any, new_from_old: Sim3) -> None:
    """Apply a Sim(3) to every pose and point of ``rec`` in place."""
    import pycolmap

    rec.transform(pycolmap.Sim3d(float(new_from_old.scale), pycolmap.Rotation3d(np.asarray(new_from_old.rotation)),
                                 np.asarray(new_from_old.translation, np.float64)))


def rescale_to_native(rec: Any, upscale: int, K: np.ndarray, image_size: tuple[int, int]) -> None:
    """Undo the extraction upscale: camera = ``K`` at ``image_size``, keypoints divided by ``upscale``."""
    W, H = image_size
    for cam_id in list(rec.cameras):
        cam = rec.cameras[cam_id]
        cam.width, cam.height = int(W), int(H)
        cam.params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
        rec.cameras[cam_id] = cam
    if upscale != 1:
        for im in rec.images.values():
            for p in im.points2D:
                p.xy = p.xy / upscale
    rec.update_point_3d_errors()


def write_points_ply(rec: Any, path: Path) -> int:
    """Write the 3D points with colours as a PLY (open3d); returns the number of points."""
    import open3d as o3d

    pts = [(rec.points3D[i].xyz, rec.points3D[i].color) for i in sorted(rec.points3D)]  # id order, as model/
    xyz = np.array([p[0] for p in pts], np.float64).reshape(-1, 3)
    rgb = np.array([p[1] for p in pts], np.float64).reshape(-1, 3) / 255.0
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(xyz)
    pcd.colors = o3d.utility.Vector3dVector(rgb)
    if not o3d.io.write_point_cloud(str(path), pcd, write_ascii=False):
        raise OSError(f"could not write {path}")
    return len(xyz)


def camera_pose_errors(rec: Any, world_from_cam_gt: dict[str, np.ndarray]) -> tuple[float, float]:
    """RMSE of camera centres (m) and mean rotation error (deg) of ``rec``'s registered images against
    ground-truth ``world_from_cam`` by name (for checks on synthetic data)."""
    est = sfm_from_cam_poses(rec)
    names = [n for n in est if n in world_from_cam_gt]
    a = np.stack([world_from_cam_gt[n] for n in names])
    b = np.stack([est[n] for n in names])
    rmse = float(np.sqrt(np.mean(np.sum((a[:, :3, 3] - b[:, :3, 3]) ** 2, axis=1))))
    return rmse, float(np.mean(rotation_angle_deg(a[:, :3, :3], b[:, :3, :3])))


__all__ = ["camera_pose_errors", "incremental_reconstruction", "known_pose_reconstruction", "reregister_images",
           "rescale_to_native", "sfm_from_cam_poses", "transform_reconstruction", "write_points_ply"]
