"""CUDA backend (gsplat ``rasterization``) against the CPU rasterizer: same conventions, same image.

Skipped without a CUDA device and gsplat; run with ``pytest -m gpu`` on a GPU machine (gsplat compiles its
kernels on first use, which takes a few minutes once).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.splat import GaussianSplat, cuda_available, render
from pipeline.splat.render import rasterize_splat
from safeset.conventions import look_at

pytestmark = [pytest.mark.gpu, pytest.mark.skipif(not cuda_available(), reason="needs a CUDA GPU and gsplat")]

IMAGE_ATOL = 2e-3  # float32 CUDA (fast-math exp) vs CPU, per pixel and channel
DEPTH_RTOL = 1e-3  # expected depth where alpha >= 0.5
GRAD_COSINE_MIN = 0.99  # direction of each parameter's gradient, CUDA vs CPU
GRAD_NORM_RTOL = 0.05  # and its magnitude


def _scene(n: int = 3000, seed: int = 0) -> tuple[GaussianSplat, np.ndarray, np.ndarray]:
    g = torch.Generator().manual_seed(seed)
    means = torch.rand(n, 3, generator=g) * torch.tensor([1.0, 0.8, 0.02]) - torch.tensor([0.5, 0.4, 0.0])
    splat = GaussianSplat(means=means, quats=torch.randn(n, 4, generator=g),
                          log_scales=torch.log(torch.rand(n, 3, generator=g) * 0.02 + 0.004),
                          logit_opacities=torch.logit(torch.rand(n, generator=g) * 0.85 + 0.05),
                          sh=torch.randn(n, 4, 3, generator=g) * 0.5)
    poses = np.stack([look_at([0.3 * np.cos(a), 0.3 * np.sin(a), 0.5], [0.0, 0.0, 0.0]) for a in (0.0, 2.0, 4.0)])
    K = np.array([[80.0, 0, 48.0], [0, 80.0, 36.0], [0, 0, 1]])
    return splat, poses, K


def test_forward_matches_cpu() -> None:
    splat, poses, K = _scene()
    cpu = render(splat, poses, K, 96, 72, backend="cpu", background=(0.1, 0.2, 0.3))
    gpu = render(splat, poses, K, 96, 72, backend="cuda", background=(0.1, 0.2, 0.3))
    assert float(cpu.alpha.mean()) > 0.3  # the views see the scene
    torch.testing.assert_close(gpu.rgb.cpu(), cpu.rgb, atol=IMAGE_ATOL, rtol=0)
    torch.testing.assert_close(gpu.alpha.cpu(), cpu.alpha, atol=IMAGE_ATOL, rtol=0)
    both = torch.isfinite(cpu.depth) & torch.isfinite(gpu.depth.cpu())
    assert float(both.float().mean()) > 0.95 * float(torch.isfinite(cpu.depth).float().mean())
    torch.testing.assert_close(gpu.depth.cpu()[both], cpu.depth[both], rtol=DEPTH_RTOL, atol=1e-4)


def test_gradients_match_cpu() -> None:
    splat, poses, K = _scene(n=1500, seed=1)
    weights = torch.rand(len(poses), 72, 96, 3, generator=torch.Generator().manual_seed(2))
    grads = {}
    for backend in ("cpu", "cuda"):
        device = "cuda" if backend == "cuda" else "cpu"
        s = splat.to(device)
        leaves = {k: getattr(s, k).clone().requires_grad_(True)
                  for k in ("means", "quats", "log_scales", "logit_opacities", "sh")}
        s = GaussianSplat(**leaves)
        c2w = torch.linalg.inv(torch.as_tensor(poses, dtype=torch.float32, device=device))
        Ks = torch.as_tensor(K, dtype=torch.float32, device=device).expand(len(poses), 3, 3)
        rgb, depth, alpha, _ = rasterize_splat(s, c2w, Ks, 96, 72, backend)
        ((rgb * weights.to(device)).sum() + 0.1 * depth.sum() + alpha.sum()).backward()
        grads[backend] = {k: v.grad.detach().cpu().reshape(-1) for k, v in leaves.items()}
    for k, g_cpu in grads["cpu"].items():
        g_gpu = grads["cuda"][k]
        cos = torch.nn.functional.cosine_similarity(g_cpu, g_gpu, dim=0)
        assert cos > GRAD_COSINE_MIN, (k, float(cos))
        assert abs(float(g_gpu.norm() / g_cpu.norm()) - 1) < GRAD_NORM_RTOL, k


def test_training_runs_on_cuda(tiny_synthetic, tmp_path) -> None:
    from pipeline.demo_store import assign_seeded_splits, write_demo_store
    from pipeline.splat.train import TrainConfig
    from stages.splat import SplatConfig, run

    _, ds = tiny_synthetic
    ds = assign_seeded_splits(ds)
    store = write_demo_store(ds, tmp_path / "demos.zarr")
    run(SplatConfig(demos=store, sfm_dir=tmp_path / "sfm", out_dir=tmp_path / "splat", backend="cuda", threads=0,
                    heldout_every=4, novel_views=4, train=TrainConfig(iterations=200),
                    min_heldout_ssim=0.0, min_test_episode_psnr=0.0))  # 1 training episode: unseen ones are poor
    import json

    metrics = json.loads((tmp_path / "splat" / "metrics.json").read_text())
    assert metrics["backend"] == "cuda" and metrics["heldout_psnr"] > 20.0
