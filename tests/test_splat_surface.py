"""The splat's first surface toward a point (the score stage's occlusion test): against the rasterizer's own
accumulated opacity, robust to the faint floaters that pull the expected depth forward, and what the view
scorer reads (through a lens too)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import torch

from pipeline.camera import DistortingRenderer
from pipeline.splat import GaussianSplat, SplatRenderer, render
from pipeline.splat.render import SURFACE_OPACITY, surface_depth_toward
from pipeline.views import make_view_scorer
from safeset.camera import CameraModel
from tests.test_splat import _splat, cameras

W, H = 26, 19
K = np.array([[30.0, 0, 13.0], [0, 28.0, 9.5], [0, 0, 1]])
TIE_TOL = 1e-4  # m: the subsets just in front of / at the surface differ by this in centre depth
FISHEYE_D = (0.1009, -0.0049, -0.0226, 0.0093)  # tests/test_camera_render.py's lens


def _subset(splat: GaussianSplat, keep: np.ndarray) -> GaussianSplat:
    k = torch.as_tensor(keep)
    return replace(splat, means=splat.means[k], quats=splat.quats[k], log_scales=splat.log_scales[k],
                   logit_opacities=splat.logit_opacities[k], sh=splat.sh[k])


def _alpha_at(splat: GaussianSplat, world_from_cam: np.ndarray, pixel: tuple[int, int]) -> float:
    if splat.num_gaussians == 0:
        return 0.0
    out = render(splat, world_from_cam[None], K, W, H, backend="cpu")
    return float(out.alpha[0, pixel[1], pixel[0]])


def test_the_surface_is_where_the_rasterized_opacity_reaches_one_half() -> None:
    """Independent reference: the rasterizer's accumulated alpha at the point's pixel, rendering only the
    Gaussians in front of the returned depth (below one half) and up to it (at least one half)."""
    splat = _splat(n=300, seed=7)
    views = np.linalg.inv(cameras(torch.float64)[0].numpy())
    rng = np.random.default_rng(0)
    checked = {"finite": 0, "inf": 0}
    for world_from_cam in views:
        # Points along rays through random pixels, far behind the scene (z = 5 m in the camera).
        pix = rng.uniform([0, 0], [W, H], size=(12, 2))
        rays = np.c_[(pix - K[:2, 2]) / np.diag(K)[:2], np.ones(len(pix))]
        points = (world_from_cam[:3, :3] @ (5.0 * rays).T).T + world_from_cam[:3, 3]
        z_cam = (np.linalg.inv(world_from_cam)[:3, :3] @ splat.means.numpy().T.astype(float)).T[:, 2] \
            + np.linalg.inv(world_from_cam)[2, 3]
        for p, uv in zip(points, pix, strict=True):
            d = float(surface_depth_toward(splat, world_from_cam[None], p, K, W, H)[0])
            pixel = (int(uv[0]), int(uv[1]))
            if math.isinf(d):
                assert _alpha_at(splat, world_from_cam, pixel) < SURFACE_OPACITY
                checked["inf"] += 1
                continue
            assert _alpha_at(_subset(splat, z_cam < d - TIE_TOL), world_from_cam, pixel) < SURFACE_OPACITY
            assert _alpha_at(_subset(splat, z_cam <= d + TIE_TOL), world_from_cam, pixel) >= SURFACE_OPACITY
            checked["finite"] += 1
    assert checked["finite"] >= 10 and checked["inf"] >= 1  # both branches ran


def _floater_and_wall(floater_opacity: float) -> GaussianSplat:
    """A wide faint Gaussian 1 m in front of the camera and an opaque wall 2 m away, both on the axis."""
    means = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]])
    scales = torch.tensor([[0.3, 0.3, 0.01], [2.0, 2.0, 0.01]])
    opac = torch.tensor([floater_opacity, 0.98])
    return GaussianSplat(means=means, quats=torch.tensor([[1.0, 0, 0, 0]] * 2), log_scales=scales.log(),
                         logit_opacities=torch.logit(opac), sh=torch.full((2, 1, 3), 0.5),
                         meta={"K": K.tolist(), "width": W, "height": H})


def test_a_faint_floater_does_not_hide_the_wall_and_a_dense_one_does() -> None:
    goal = np.array([0.0, 0.0, 2.0])
    cam = np.eye(4)[None]
    faint = _floater_and_wall(0.3)
    expected = render(faint, cam, K, W, H, backend="cpu").depth[0, 9, 13].item()
    assert expected < 2.0 - 0.05  # the expected depth would call the wall's goal occluded
    np.testing.assert_allclose(surface_depth_toward(faint, cam, goal, K, W, H), [2.0], atol=1e-5)
    np.testing.assert_allclose(surface_depth_toward(_floater_and_wall(0.6), cam, goal, K, W, H), [1.0], atol=1e-5)
    # Behind the camera: no surface.
    assert np.isinf(surface_depth_toward(faint, cam, -goal, K, W, H)).all()


def test_the_view_scorer_reads_the_splat_surface_through_any_lens() -> None:
    splat = _floater_and_wall(0.3)
    goal = np.array([0.05, -0.03, 2.0])
    cams = np.stack([np.eye(4)] * 3)
    cams[1, :3, 3] = [0.1, 0.0, 0.0]
    cams[2, :3, 3] = [0.0, 0.0, 3.0]  # beyond the wall: the goal is behind the camera, off the image

    def embed(images: np.ndarray) -> np.ndarray:
        return images.reshape(len(images), -1)[:, :4].astype(float)

    renderer = SplatRenderer(splat, backend="cpu")
    _, depth = make_view_scorer(renderer, embed, lambda e: np.ones(len(e)), K, W, H, goal)(cams)
    np.testing.assert_allclose(depth[:2], [2.0, 2.0], atol=1e-5)
    assert np.isinf(depth[2])
    fisheye = CameraModel(K, W, H, "fisheye", FISHEYE_D)
    lens = DistortingRenderer(renderer, fisheye)
    _, depth = make_view_scorer(lens, embed, lambda e: np.ones(len(e)), K, W, H, goal, camera=fisheye)(cams)
    np.testing.assert_allclose(depth[:2], [2.0, 2.0], atol=1e-5)
    assert DistortingRenderer(object(), fisheye).depth_toward is None  # a renderer without it: rendered depth
