"""The CPU rasterizer against a slow per-pixel reference, its gradients, PLY round trip, render API."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pipeline.splat import GaussianSplat, SplatFileError, SplatRenderer, load_ply, render, save_ply
from pipeline.splat.rasterize import ALPHA_MAX, ALPHA_MIN, EPS2D, SH_C0, SH_C1, T_MIN, rasterize
from safeset.conventions import look_at

REFERENCE_TOL = 1e-4  # max abs difference, rasterizer vs per-pixel reference (colour, alpha, depth)
GRAD_ATOL, GRAD_RTOL = 1e-5, 1e-3  # torch.autograd.gradcheck in float64
PLY_TOL = 1e-6  # float32 round trip


def random_scene(n: int, seed: int, sh_degree: int = 1, dtype: torch.dtype = torch.float64) -> dict:
    """Gaussians in front of a camera at the origin looking down +z."""
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype) * torch.tensor([0.5, 0.4, 0.3], dtype=dtype)
    means[:, 2] += 2.0
    return {
        "means": means,
        "quats": torch.randn(n, 4, generator=g, dtype=dtype),
        "scales": torch.rand(n, 3, generator=g, dtype=dtype) * 0.12 + 0.02,
        "opacities": torch.rand(n, generator=g, dtype=dtype) * 0.8 + 0.1,
        "sh": torch.randn(n, (sh_degree + 1) ** 2, 3, generator=g, dtype=dtype) * 0.6,
    }


def cameras(dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """Two cam_from_world [2, 4, 4]: identity and one shifted and turned, plus a shared K."""
    second = look_at([0.3, -0.2, -0.1], [0.0, 0.0, 2.0], up=[0.0, -1.0, 0.0])
    c2w = torch.stack([torch.eye(4, dtype=dtype), torch.as_tensor(second, dtype=dtype)])
    K = torch.tensor([[30.0, 0, 13.0], [0, 28.0, 9.5], [0, 0, 1]], dtype=dtype)
    return torch.linalg.inv(c2w), K


def reference_render(scene: dict, cam_from_world: np.ndarray, K: np.ndarray, W: int, H: int, sh_degree: int,
                     near: float = 0.01) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One view, float64, a loop over pixels and over depth-sorted Gaussians (3DGS / gsplat semantics)."""
    s = {k: v.detach().double().numpy() for k, v in scene.items()}
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    center = -R.T @ t
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    gauss = []
    for i in range(len(s["means"])):
        p = R @ s["means"][i] + t
        if p[2] <= near:
            continue
        w, x, y, z = s["quats"][i] / np.linalg.norm(s["quats"][i])
        Rq = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                       [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                       [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
        cov = R @ Rq @ np.diag(s["scales"][i] ** 2) @ Rq.T @ R.T
        u = np.clip(p[0] / p[2], -(cx / fx + 0.15 * W / fx), (W - cx) / fx + 0.15 * W / fx)
        v = np.clip(p[1] / p[2], -(cy / fy + 0.15 * H / fy), (H - cy) / fy + 0.15 * H / fy)
        J = np.array([[fx / p[2], 0, -fx * u / p[2]], [0, fy / p[2], -fy * v / p[2]]])
        conic = np.linalg.inv(J @ cov @ J.T + EPS2D * np.eye(2))
        d = s["means"][i] - center
        d /= np.linalg.norm(d)
        sh = s["sh"][i]
        color = SH_C0 * sh[0]
        if sh_degree >= 1:
            color = color + SH_C1 * (-d[1] * sh[1] + d[2] * sh[2] - d[0] * sh[3])
        color = np.maximum(color + 0.5, 0.0)
        mean2d = np.array([fx * p[0] / p[2] + cx, fy * p[1] / p[2] + cy])
        gauss.append((p[2], i, mean2d, conic, s["opacities"][i], color))
    gauss.sort(key=lambda g: (g[0], g[1]))
    rgb, depth, alpha = np.zeros((H, W, 3)), np.zeros((H, W)), np.zeros((H, W))
    for r in range(H):
        for c in range(W):
            px = np.array([c + 0.5, r + 0.5])
            T = 1.0
            for z, _, m, conic, o, color in gauss:
                dlt = px - m
                a = min(ALPHA_MAX, o * math.exp(-0.5 * dlt @ conic @ dlt))
                if a < ALPHA_MIN:
                    continue
                if T * (1 - a) <= T_MIN:
                    break
                rgb[r, c] += a * T * color
                depth[r, c] += a * T * z
                T *= 1 - a
            alpha[r, c] = 1 - T
    return rgb, depth, alpha


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_rasterizer_matches_reference(dtype: torch.dtype) -> None:
    W, H, deg = 26, 19, 1
    scene = random_scene(60, seed=1, sh_degree=deg, dtype=dtype)
    # A few dense, opaque Gaussians so that some pixels saturate and stop early.
    scene["opacities"][:8] = 0.98
    scene["scales"][:8] *= 3
    cam_from_world, K = cameras(dtype)
    out = rasterize(scene["means"], scene["quats"], scene["scales"], scene["opacities"], scene["sh"],
                    cam_from_world, K, W, H, sh_degree=deg, tile=8, chunk=7)
    for b in range(cam_from_world.shape[0]):
        rgb, depth, alpha = reference_render(scene, cam_from_world[b].double().numpy(), K.double().numpy(), W, H, deg)
        assert alpha.max() > 0.999 and alpha.min() < 0.5  # the scene exercises saturation and empty pixels
        np.testing.assert_allclose(out.rgb[b].double().numpy(), rgb, atol=REFERENCE_TOL, rtol=0)
        np.testing.assert_allclose(out.alpha[b].double().numpy(), alpha, atol=REFERENCE_TOL, rtol=0)
        np.testing.assert_allclose(out.depth[b].double().numpy(), depth, atol=REFERENCE_TOL * 3, rtol=0)


def test_tile_size_and_chunking_do_not_change_the_image() -> None:
    scene = random_scene(80, seed=2, dtype=torch.float64)
    cam_from_world, K = cameras()
    args = (scene["means"], scene["quats"], scene["scales"], scene["opacities"], scene["sh"], cam_from_world, K, 26, 19)
    a = rasterize(*args, sh_degree=1, tile=16, chunk=1000)
    b = rasterize(*args, sh_degree=1, tile=4, chunk=3)
    torch.testing.assert_close(a.rgb, b.rgb, atol=1e-12, rtol=0)
    torch.testing.assert_close(a.alpha, b.alpha, atol=1e-12, rtol=0)


def test_rasterizer_gradcheck() -> None:
    W, H = 10, 8
    scene = random_scene(6, seed=3, sh_degree=1)
    scene["scales"] = scene["scales"] * 2
    scene["opacities"] = scene["opacities"].clamp(0.2, 0.8)
    cam_from_world, K = cameras()
    cam_from_world = cam_from_world[:1]
    K = K / 3
    K[2, 2] = 1
    names = ["means", "quats", "scales", "opacities", "sh"]
    inputs = tuple(scene[k].clone().requires_grad_(True) for k in names)

    def f(*x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = rasterize(*x, cam_from_world, K, W, H, sh_degree=1, chunk=2,
                        background=torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64))
        return out.rgb, out.alpha, out.depth

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=GRAD_ATOL, rtol=GRAD_RTOL,
                                    fast_mode=True)


def _splat(n: int = 300, sh_degree: int = 1, seed: int = 4) -> GaussianSplat:
    s = random_scene(n, seed, sh_degree, torch.float32)
    centers = torch.tensor([[0.0, 0.0, 0.0], [0.3, -0.2, -0.1]])
    axes = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    return GaussianSplat(means=s["means"], quats=s["quats"], log_scales=s["scales"].log(),
                         logit_opacities=torch.logit(s["opacities"]), sh=s["sh"], camera_centers=centers,
                         camera_axes=axes, meta={"K": [[30.0, 0, 13.0], [0, 28.0, 9.5], [0, 0, 1]],
                                                 "width": 26, "height": 19, "eef_from_cam": np.eye(4).tolist()})


@pytest.mark.parametrize("sh_degree", [0, 1])
def test_ply_round_trip(tmp_path, sh_degree: int) -> None:
    splat = _splat(sh_degree=sh_degree)
    path = save_ply(splat, tmp_path / "splat.ply")
    back = load_ply(path)
    for k in ("means", "quats", "log_scales", "logit_opacities", "sh", "camera_centers", "camera_axes"):
        torch.testing.assert_close(getattr(back, k), getattr(splat, k), atol=PLY_TOL, rtol=0)
    assert back.meta["K"] == splat.meta["K"] and back.meta["frame"] == "robot_base"
    # The header is the standard 3DGS layout, which viewers read.
    header = path.read_bytes().split(b"end_header")[0].decode()
    props = [line.split()[-1] for line in header.splitlines() if line.startswith("property")]
    assert props[:9] == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    assert props[-8:] == ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    assert len(props) == 17 + 3 * ((sh_degree + 1) ** 2 - 1)
    assert header.count("element ") == 1


def test_load_ply_rejects_non_splat(tmp_path) -> None:
    bad = tmp_path / "points.ply"
    bad.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n"
                    b"property float y\nproperty float z\nend_header\n" + np.zeros(3, "<f4").tobytes())
    with pytest.raises(SplatFileError, match="points.ply' is not a 3DGS PLY"):
        load_ply(bad)
    bad.write_bytes(bad.read_bytes()[:-4])
    with pytest.raises(SplatFileError, match="points.ply' is cut short"):
        load_ply(bad)
    with pytest.raises(FileNotFoundError, match="missing.ply"):
        load_ply(tmp_path / "missing.ply")


def test_render_api_shapes_confidence_and_uint8() -> None:
    splat = _splat()
    world_from_cam = np.stack([np.eye(4), np.linalg.inv(cameras()[0][1].numpy())])
    world_from_cam[1, :3, 3] += [0.0, 0.0, 0.5]
    out = render(splat, world_from_cam, np.asarray(splat.meta["K"]), 26, 19, backend="cpu")
    assert out.rgb.shape == (2, 19, 26, 3) and out.rgb.dtype == torch.float32
    assert out.depth.shape == out.alpha.shape == (2, 19, 26)
    assert float(out.rgb.min()) >= 0 and float(out.rgb.max()) <= 1
    assert torch.isinf(out.depth[out.alpha < 0.5]).all() and torch.isfinite(out.depth[out.alpha >= 0.5]).all()
    np.testing.assert_allclose(out.confidence.camera_distance.numpy(), [0.0, 0.5], atol=1e-5)
    np.testing.assert_allclose(out.confidence.coverage.numpy(), out.alpha.mean((1, 2)).numpy(), atol=1e-6)
    renderer = SplatRenderer(splat, backend="cpu", max_batch=1)
    images = renderer.render_uint8(world_from_cam)  # K and size default to the training camera
    assert images.shape == (2, 19, 26, 3) and images.dtype == np.uint8
    np.testing.assert_allclose(images / 255.0, out.rgb.numpy(), atol=0.5 / 255 + 1e-6)


def test_cuda_backend_without_cuda_is_a_clear_error() -> None:
    if torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    with pytest.raises(RuntimeError, match="needs a CUDA device"):
        render(_splat(), np.eye(4), np.eye(3), 8, 8, backend="cuda")
