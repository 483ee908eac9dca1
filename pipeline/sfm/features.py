"""Images for pycolmap (upscaled, with masks) and SIFT extraction into a database with canonical image ids."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.sfm.errors import SfmError
from pipeline.sfm.frames import Frames
from pipeline.sfm.options import FeatureOptions


def write_images(image_dir: Path, frames: Frames, upscale: int = 1, mask: np.ndarray | None = None,
                 mask_dir: Path | None = None) -> Path | None:
    """Write the frames as PNG for pycolmap, optionally upscaled, plus their masks.

    Args:
        image_dir: folder the images go to (``frames.names`` are relative to it).
        frames: the frames.
        upscale: integer upscale factor (bicubic for images, nearest for masks).
        mask: True = static (no features): ``[H, W]`` for one mask shared by every frame, or ``[N, H, W]``
            for per-image masks.
        mask_dir: where masks go (required with a mask). pycolmap reads a shared mask as the camera mask
            and per-image masks as ``<mask_dir>/<name>.png``.

    Returns:
        The camera mask file (shared mask), the mask folder (per-image masks), or None.
    """
    from PIL import Image

    from pipeline.masks import colmap_mask_image

    H, W = frames.images.shape[1:3]
    for name, img in zip(frames.names, frames.images, strict=True):
        path = image_dir / name
        path.parent.mkdir(parents=True, exist_ok=True)
        im = Image.fromarray(img)
        if upscale > 1:
            im = im.resize((W * upscale, H * upscale), Image.Resampling.BICUBIC)
        im.save(path, format="PNG", compress_level=1)
    if mask is None:
        return None
    if mask_dir is None:
        raise ValueError("write_images: a mask needs mask_dir")
    mask = np.asarray(mask, bool)
    mask_dir.mkdir(parents=True, exist_ok=True)
    if mask.ndim == 2:
        if mask.shape != (H, W):
            raise ValueError(f"mask shape {mask.shape} does not match the images' {(H, W)}")
        path = mask_dir / "camera_mask.png"
        Image.fromarray(colmap_mask_image(mask, upscale)).save(path, format="PNG")
        return path
    if mask.shape != (len(frames), H, W):
        raise ValueError(f"per-image masks must be [N, H, W] = {(len(frames), H, W)}, got {mask.shape}")
    for name, m in zip(frames.names, mask, strict=True):
        path = mask_dir / f"{name}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(colmap_mask_image(m, upscale)).save(path, format="PNG")
    return mask_dir


def renumber_images(src: Path, dst: Path, names: list[str]) -> None:
    """Copy cameras, rigs, images, frames, keypoints and descriptors from database ``src`` into a new ``dst``,
    with image and frame ids 1, 2, ... in ``names`` order (names ``src`` lacks are skipped).

    Everything after extraction (pair ids, pair orientation, the order images are triangulated in, point
    ids) follows the image ids, so canonical ids make the reconstruction independent of extraction threads.
    """
    import pycolmap

    dst = Path(dst)
    dst.unlink(missing_ok=True)
    a, b = pycolmap.Database.open(src), pycolmap.Database.open(dst)
    try:
        by_name = {im.name: im for im in a.read_all_images()}
        rig_of = {d.id: f.rig_id for f in a.read_all_frames() for d in f.image_ids}
        with pycolmap.DatabaseTransaction(b):
            for cam in sorted(a.read_all_cameras(), key=lambda c: c.camera_id):
                b.write_camera(cam, use_camera_id=True)
            for rig in sorted(a.read_all_rigs(), key=lambda r: r.rig_id):
                b.write_rig(rig, use_rig_id=True)
            for new_id, name in enumerate((n for n in names if n in by_name), start=1):
                old = by_name[name]
                im = pycolmap.Image(name=name, camera_id=old.camera_id, image_id=new_id)
                b.write_image(im, use_image_id=True)
                frame = pycolmap.Frame()
                frame.frame_id, frame.rig_id = new_id, rig_of[old.image_id]
                frame.add_data_id(im.data_id)
                b.write_frame(frame, use_frame_id=True)
                b.write_keypoints(new_id, a.read_keypoints(old.image_id))
                b.write_descriptors(new_id, a.read_descriptors(old.image_id))
    finally:
        a.close()
        b.close()


def extract_features(database: Path, image_dir: Path, frames: Frames, K: np.ndarray, opts: FeatureOptions,
                     mask_path: Path | None = None, num_threads: int = -1) -> np.ndarray:
    """SIFT features of every frame into ``database``, with one fixed PINHOLE camera from ``K``.

    Args:
        K: [3, 3] pinhole intrinsics at native resolution (scaled here by ``opts.upscale``): the frames must be
            undistorted (the sfm stage resamples a distorting lens's frames into its undistorted pinhole first).
        mask_path: a camera mask file or a per-image mask folder from :func:`write_images`.

    Returns:
        Keypoints per image [N], in ``frames`` order.

    Raises:
        SfmError: the median image has fewer than ``opts.min_keypoints`` keypoints.
    """
    import pycolmap

    K = np.asarray(K, np.float64)
    if abs(K[0, 1]) > 1e-9:
        raise SfmError(f"intrinsics with skew are not supported (K[0, 1] = {K[0, 1]})")
    s = opts.upscale
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    # Pixel-corner convention (COLMAP's and the demo store's): upscaling scales f and c alike.
    reader.camera_params = ",".join(f"{v:.12g}" for v in (K[0, 0] * s, K[1, 1] * s, K[0, 2] * s, K[1, 2] * s))
    if mask_path is not None:
        if Path(mask_path).is_dir():
            reader.mask_path = str(mask_path)
        else:
            reader.camera_mask_path = str(mask_path)
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = num_threads
    ext.use_gpu = False
    ext.sift.max_num_features = opts.max_num_features
    ext.sift.peak_threshold = opts.peak_threshold
    ext.sift.edge_threshold = opts.edge_threshold
    ext.sift.first_octave = opts.first_octave
    # Parallel extractors hand images to the database writer as they finish, so the ids it assigns follow
    # thread timing. Extract into a scratch database and copy into ``database`` in ``frames`` order.
    scratch = Path(database).with_name(Path(database).stem + "_extraction.db")
    scratch.unlink(missing_ok=True)
    pycolmap.extract_features(scratch, image_dir, image_names=frames.names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu)
    renumber_images(scratch, database, frames.names)
    scratch.unlink()
    db = pycolmap.Database.open(database)
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        counts = np.array([db.num_keypoints_for_image(ids[n]) if n in ids else 0 for n in frames.names])
    finally:
        db.close()
    med = float(np.median(counts))
    if med < opts.min_keypoints:
        raise SfmError(
            f"too few features: the median image has {med:.0f} SIFT keypoints (< features.min_keypoints = "
            f"{opts.min_keypoints}; {int((counts == 0).sum())} of {len(counts)} images have none). The frames look "
            "textureless or blank: check the images, raise features.upscale, lower features.peak_threshold, "
            "or use mode=known_poses with a trusted calibration")
    return counts


__all__ = ["extract_features", "renumber_images", "write_images"]
