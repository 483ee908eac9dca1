"""Frames and masks of a distorting lens resampled into its undistorted pinhole, as the sfm and splat stages do,
against the ground truth of the synthetic scene rendered directly in that pinhole; a pinhole stays untouched."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.camera import DistortingRenderer, undistort_images, undistorted_pinhole
from pipeline.masks import MaskError, iou, undistort_mask
from pipeline.sources.common import intrinsics_from_fovy
from pipeline.sources.synthetic import SyntheticConfig, camera_mount
from pipeline.synthetic import LABEL_GRIPPER, SceneConfig, TabletopScene
from safeset.camera import CameraModel
from safeset.conventions import make_pose, so3_exp

W = H = 96
K = intrinsics_from_fovy(70.0, W, H)
LENSES = {
    "fisheye": ("fisheye", (-0.02, 0.005, 0.0, 0.0)),  # GoPro-like equidistant
    "opencv": ("opencv", (-0.28, 0.09, 0.001, -0.0005, -0.012)),  # RealSense-like barrel, plumb_bob
}
# Two resamplings (into the lens, back into the pinhole) blur a little: the colours match the direct pinhole
# render to a mean of a few grey levels, and the gripper's outline to a pixel.
MAX_MEAN_ABS_ERR = 6.0  # grey levels (0-255)
MIN_PSNR_DB = 27.0
MIN_GRIPPER_IOU = 0.85  # measured 0.92 (a 96 px gripper outline resampled twice, nearest)


def _scene_and_poses() -> tuple[TabletopScene, np.ndarray]:
    mount = camera_mount(SyntheticConfig())
    scene = TabletopScene(SceneConfig(), eef_from_cam=mount, gripper_in_view=True)
    # Eef poses above the goal looking down at it (approach axis -z), a few tilts.
    goal = scene.world_from_goal[:3, 3]
    poses = []
    for tilt in ([0.0, 0.0, 0.0], [0.15, 0.0, 0.3], [0.0, -0.2, -0.4]):
        R = so3_exp(np.asarray(tilt)) @ np.diag([1.0, -1.0, -1.0])
        poses.append(make_pose(R, goal + [0.0, 0.0, 0.2]) @ mount)
    return scene, np.stack(poses)


@pytest.mark.parametrize("lens", sorted(LENSES))
def test_undistorted_frames_and_masks_match_the_pinhole(lens: str) -> None:
    model, D = LENSES[lens]
    camera = CameraModel(K=K, width=W, height=H, model=model, D=D)
    pinhole = undistorted_pinhole(camera)
    assert pinhole.model == "pinhole" and pinhole.size == camera.size
    scene, world_from_cam = _scene_and_poses()
    distorted = DistortingRenderer(scene, camera).render(world_from_cam).rgb
    truth = scene.render(world_from_cam, pinhole.K, W, H, supersample=2)
    got = undistort_images(distorted, camera, pinhole)
    err = np.abs(got.astype(float) - truth.rgb.astype(float))
    psnr = 10 * np.log10(255.0**2 / np.mean(err**2))
    assert err.mean() <= MAX_MEAN_ABS_ERR and psnr >= MIN_PSNR_DB, (err.mean(), psnr)
    # The frames read as if they were a pinhole (the lens ignored) are clearly further from the truth.
    as_pinhole = np.abs(distorted.astype(float) - scene.render(world_from_cam, K, W, H).rgb.astype(float))
    assert as_pinhole.mean() > 2 * err.mean()

    # The gripper mask (labels through the lens) resampled nearest, against the pinhole's own labels.
    mask = undistort_mask(_labels_through(scene, camera, world_from_cam[:1])[0], camera, pinhole)
    assert mask.shape == (H, W)
    assert iou(mask, truth.label[0] == LABEL_GRIPPER) >= MIN_GRIPPER_IOU


def _labels_through(scene: TabletopScene, camera: CameraModel, world_from_cam: np.ndarray) -> np.ndarray:
    """[B, H, W] gripper labels of ``camera``, resampled (nearest) from a fine covering pinhole render."""
    from pipeline.camera import covering_pinhole, pixel_rays

    cover = covering_pinhole(camera)
    uv = pixel_rays(camera).reshape(-1, 3) @ cover.K.T
    out = []
    for T in world_from_cam:
        label = scene.render(T, cover.K, cover.width, cover.height, supersample=1).label
        u = np.clip(np.floor(uv[:, 0]).astype(int), 0, cover.width - 1)
        v = np.clip(np.floor(uv[:, 1]).astype(int), 0, cover.height - 1)
        out.append((label[v, u] == LABEL_GRIPPER).reshape(camera.height, camera.width))
    return np.stack(out)


def test_pinhole_frames_and_masks_are_untouched() -> None:
    """A pinhole (or an opencv lens with zero coefficients) runs as it always has: same K, same pixels."""
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (3, H, W, 3), dtype=np.uint8)
    mask = rng.random((H, W)) < 0.1
    for camera in (CameraModel(K=K, width=W, height=H), CameraModel(K=K, width=W, height=H, model="opencv",
                                                                      D=(0.0,) * 5)):
        pinhole = undistorted_pinhole(camera)
        np.testing.assert_array_equal(pinhole.K, K)
        assert camera.is_pinhole
        np.testing.assert_array_equal(undistort_images(images, camera, pinhole), images)
        np.testing.assert_array_equal(undistort_mask(mask, camera, pinhole), mask)


def test_undistort_mask_masks_pixels_without_data() -> None:
    """A pinhole wider than the lens's image holds pixels whose ray misses it: they are masked (no features, no
    loss there); the undistorted pinhole has none."""
    model, D = LENSES["fisheye"]
    camera = CameraModel(K=K, width=W, height=H, model=model, D=D)
    empty = np.zeros((H, W), bool)
    assert not undistort_mask(empty, camera, undistorted_pinhole(camera)).any()
    wide = CameraModel(K=np.array([[30.0, 0.0, W / 2], [0.0, 30.0, H / 2], [0.0, 0.0, 1.0]]), width=W, height=H)
    outside = undistort_mask(empty, camera, wide)
    assert outside[0, 0] and outside[-1, -1] and not outside[H // 2, W // 2]
    with pytest.raises(MaskError, match="mask is 10x10"):
        undistort_mask(np.zeros((10, 10), bool), camera, wide)
