"""A tiny splat + encoder + RECOG scene for tests of the real render -> encode -> RECOG path."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def tiny_scorer_scene(root: Path, *, n_gaussians: int = 1500, size: int = 32, K: np.ndarray | None = None,
                      log_scale: float = -4.0, n_fit: int = 64, n_calib: int = 32, n_test: int = 64) -> dict:
    """A random-Gaussian "table" splat, a TorchScript encoder and RECOG statistics fitted on its renders: enough
    to run the real render -> encode -> RECOG path, not to look right.

    The first ``n_fit`` of the seeded camera poses fit the statistics, the next ``n_calib`` calibrate RECOG, and
    the last ``n_test`` are returned. Returns the :class:`pipeline.views.ViewScorerSpec` fields (splat, recog, K,
    width, height, goal) and ``poses`` ([n_test, 4, 4] world_from_cam).
    """
    import torch

    from pipeline.encoders import EncoderSpec, load_encoder
    from pipeline.recog import Recog, calibrate, fit_gaussian, mahalanobis_sq
    from pipeline.splat import GaussianSplat, SplatRenderer, save_ply
    from pipeline.views import to_uint8
    from safeset.conventions import look_at

    root.mkdir(parents=True, exist_ok=True)
    g = torch.Generator().manual_seed(0)
    means = torch.rand(n_gaussians, 3, generator=g) * torch.tensor([0.8, 0.8, 0.05]) + torch.tensor([0.2, -0.4, 0.0])
    sh = torch.cat([torch.rand(n_gaussians, 1, 3, generator=g), torch.zeros(n_gaussians, 3, 3)], dim=1)
    if K is None:
        K = np.array([[0.9 * size, 0, size / 2], [0, 0.9 * size, size / 2], [0, 0, 1.0]])
    splat = GaussianSplat(means=means, quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n_gaussians, 1),
                          log_scales=torch.full((n_gaussians, 3), log_scale),
                          logit_opacities=torch.full((n_gaussians,), 2.0), sh=sh,
                          meta={"K": np.asarray(K).tolist(), "width": size, "height": size})
    save_ply(splat, root / "splat.ply")
    torch.manual_seed(1)
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 8, 3, stride=2), torch.nn.ReLU(), torch.nn.AdaptiveAvgPool2d(1),
                              torch.nn.Flatten()).eval()
    torch.jit.script(net).save(str(root / "enc.pt"))
    encoder = load_encoder(EncoderSpec(kind="torchscript", path=str(root / "enc.pt"), mean=(0.5, 0.5, 0.5),
                                       std=(0.5, 0.5, 0.5)))
    n_poses = n_fit + n_calib + n_test
    rng = np.random.default_rng(0)
    target = np.array([0.6, 0.0, 0.0])
    az = rng.uniform(0, 2 * np.pi, n_poses)
    eyes = target + np.stack([0.6 * np.cos(az), 0.6 * np.sin(az), rng.uniform(0.3, 0.7, n_poses)], axis=1)
    poses = np.stack([look_at(e, target + rng.normal(0, 0.05, 3)) for e in eyes])
    renderer = SplatRenderer.from_ply(str(root / "splat.ply"))
    emb = encoder.embed(to_uint8(renderer.render(poses[:n_fit + n_calib], K, size, size).rgb))
    stats = fit_gaussian(emb[:n_fit])
    recog = Recog(stats, calibrate(mahalanobis_sq(emb[n_fit:], stats.mean, stats.precision)), encoder.info())
    recog.save(root / "recog.npz")
    return {"splat": str(root / "splat.ply"), "recog": str(root / "recog.npz"), "K": K, "width": size,
            "height": size, "goal": target, "poses": poses[n_fit + n_calib:]}
