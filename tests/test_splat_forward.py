"""The numba forward renderer against the torch rasterizer (its reference), and its use by render()."""

from __future__ import annotations

import importlib

import numpy as np
import pytest
import torch

pytest.importorskip("numba")

from pipeline.splat import render  # noqa: E402
from pipeline.splat.forward import rasterize_forward  # noqa: E402
from pipeline.splat.rasterize import rasterize  # noqa: E402
from safeset.conventions import look_at  # noqa: E402
from tests.test_splat import _splat, cameras, random_scene  # noqa: E402

render_module = importlib.import_module("pipeline.splat.render")  # the attribute is shadowed by render()

RGB_ALPHA_TOL = 1e-4  # max abs difference of colour and alpha, forward vs rasterize (float32 vs float64 inputs)
DEPTH_RTOL = 1e-4  # max abs difference of accumulated depth relative to the scene's largest depth
SAME_TOL = 1e-6  # tile size and thread count change only the order of independent work


def scene_and_views(n: int, seed: int, sh_degree: int) -> tuple[dict, torch.Tensor, torch.Tensor]:
    """A random scene with saturating Gaussians, some behind the camera and some outside the image; 3 views."""
    s = random_scene(n, seed, sh_degree=sh_degree, dtype=torch.float64)
    s["opacities"][:12] = 0.995  # dense, opaque, large: pixels reach T_MIN and stop
    s["scales"][:12] *= 3
    s["means"][-10:, 2] = -1.0  # behind the camera of the first view
    s["means"][-20:-10, 0] += 6.0  # far to the right, outside every image
    cam_from_world, K = cameras()
    back = torch.linalg.inv(torch.as_tensor(look_at([0.2, 0.1, 4.5], [0.0, 0.0, 2.0], up=[0.0, -1.0, 0.0])))
    return s, torch.cat([cam_from_world, back[None]]), K


def _both(s: dict, c2w: torch.Tensor, K: torch.Tensor, W: int, H: int, **kw) -> tuple:
    args = (s["means"], s["quats"], s["scales"], s["opacities"], s["sh"], c2w, K, W, H)
    return rasterize(*args, **kw), rasterize_forward(*args, **kw)


@pytest.mark.parametrize("sh_degree", [0, 1, 3])
def test_forward_matches_rasterize(sh_degree: int) -> None:
    W, H = 40, 21  # wider than the scene: the right edge shows only background
    s, c2w, K = scene_and_views(150, seed=sh_degree + 10, sh_degree=sh_degree)
    bg = torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64)
    ref, (rgb, depth, alpha) = _both(s, c2w, K, W, H, sh_degree=sh_degree, background=bg)
    assert rgb.shape == (3, H, W, 3) and depth.shape == alpha.shape == (3, H, W) and rgb.dtype == torch.float32
    # The scene exercises saturated pixels (T_MIN stops them), background-only pixels and culling.
    assert ref.alpha.max() > 0.999 and ref.alpha.min() < 1e-3
    assert (ref.radii[0, -10:] == 0).all() and (ref.radii[:, -20:-10] == 0).all()
    np.testing.assert_allclose(rgb.double(), ref.rgb, atol=RGB_ALPHA_TOL, rtol=0)
    np.testing.assert_allclose(alpha.double(), ref.alpha, atol=RGB_ALPHA_TOL, rtol=0)
    np.testing.assert_allclose(depth.double(), ref.depth, atol=DEPTH_RTOL * float(s["means"][:, 2].max()), rtol=0)


def test_forward_float32_inputs_and_no_background() -> None:
    s, c2w, K = scene_and_views(120, seed=3, sh_degree=1)
    s = {k: v.float() for k, v in s.items()}
    ref, (rgb, depth, alpha) = _both(s, c2w.float(), K.float(), 24, 18, sh_degree=1)
    np.testing.assert_allclose(rgb, ref.rgb, atol=RGB_ALPHA_TOL, rtol=0)
    np.testing.assert_allclose(alpha, ref.alpha, atol=RGB_ALPHA_TOL, rtol=0)
    np.testing.assert_allclose(depth, ref.depth, atol=DEPTH_RTOL * float(s["means"][:, 2].max()), rtol=0)


def test_tile_size_and_threads_do_not_change_the_image() -> None:
    s, c2w, K = scene_and_views(150, seed=4, sh_degree=1)
    args = (s["means"], s["quats"], s["scales"], s["opacities"], s["sh"], c2w, K, 29, 21)
    base = rasterize_forward(*args, sh_degree=1, tile=16)
    n = torch.get_num_threads()
    try:
        for tile, threads in ((1, 1), (5, 2), (64, 2), (16, 1)):
            torch.set_num_threads(threads)  # 1 takes the serial kernels, 2 the parallel ones
            for x, y in zip(rasterize_forward(*args, sh_degree=1, tile=tile), base, strict=True):
                torch.testing.assert_close(x, y, atol=SAME_TOL, rtol=0)
    finally:
        torch.set_num_threads(n)


def test_everything_culled_gives_the_background() -> None:
    s, c2w, K = scene_and_views(20, seed=5, sh_degree=0)
    s["means"][:, 2] = -3.0  # all behind the first two cameras
    rgb, depth, alpha = rasterize_forward(s["means"], s["quats"], s["scales"], s["opacities"], s["sh"], c2w[:2], K,
                                          10, 7, background=torch.tensor([0.1, 0.2, 0.3]))
    assert float(alpha.abs().max()) == 0.0 and float(depth.abs().max()) == 0.0
    np.testing.assert_allclose(rgb.reshape(-1, 3), np.tile([0.1, 0.2, 0.3], (2 * 7 * 10, 1)), atol=1e-7)


def test_forward_rejects_bad_shapes() -> None:
    s, c2w, K = scene_and_views(5, seed=6, sh_degree=0)
    args = (s["means"], s["quats"], s["scales"], s["opacities"], s["sh"])
    with pytest.raises(ValueError, match="cam_from_world must be"):
        rasterize_forward(*args, c2w[0], K, 8, 8)
    with pytest.raises(ValueError, match="Ks must be"):
        rasterize_forward(*args, c2w, K.expand(2, 3, 3), 8, 8)


def test_render_uses_forward_without_grad_and_torch_with_grad(monkeypatch) -> None:
    splat = _splat(sh_degree=1)
    world_from_cam = np.linalg.inv(cameras()[0].numpy())
    K = np.asarray(splat.meta["K"])
    fast = render(splat, world_from_cam, K, 26, 19, backend="cpu")  # leaves do not require grad
    calls = []
    monkeypatch.setattr("pipeline.splat.forward.rasterize_forward",
                        lambda *a, **k: calls.append(1) or pytest.fail("forward path used with grad"))
    leaves = splat.detach()
    leaves.means.requires_grad_(True)
    slow = render(leaves, world_from_cam, K, 26, 19, backend="cpu")
    assert slow.rgb.requires_grad and not calls
    for k in ("rgb", "alpha"):
        np.testing.assert_allclose(getattr(fast, k), getattr(slow, k).detach(), atol=RGB_ALPHA_TOL, rtol=0)
    finite = torch.isfinite(slow.depth)
    assert torch.equal(finite, torch.isfinite(fast.depth))
    np.testing.assert_allclose(fast.depth[finite], slow.depth.detach()[finite], rtol=DEPTH_RTOL, atol=0)
    monkeypatch.setattr(render_module, "forward_available", lambda: False)  # no numba: the torch path
    with torch.no_grad():
        plain = render(splat, world_from_cam, K, 26, 19, backend="cpu")
    np.testing.assert_allclose(plain.rgb, slow.rgb.detach(), atol=1e-6, rtol=0)
