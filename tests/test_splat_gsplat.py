"""Conventions shared with gsplat, checked on the CPU against gsplat's own pure-PyTorch reference.

``gsplat.cuda._torch_impl`` (part of gsplat, importable without CUDA) is what gsplat tests its CUDA kernels
against; matching it means the CPU backend and gsplat's ``rasterization`` read the same quaternion order,
viewmat convention, Jacobian clamping, 2D dilation, conic layout and SH basis. Skipped when gsplat is not
installed.
"""

from __future__ import annotations

import pytest
import torch

from pipeline.splat.rasterize import eval_sh, project

gsplat_ref = pytest.importorskip("gsplat.cuda._torch_impl")

TOL = 1e-9  # float64 against float64


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_sh_matches_gsplat(degree: int) -> None:
    g = torch.Generator().manual_seed(degree)
    sh = torch.randn(50, 16, 3, generator=g, dtype=torch.float64)
    dirs = torch.randn(2, 50, 3, generator=g, dtype=torch.float64)
    ours = eval_sh(sh, dirs, degree)
    theirs = torch.clamp_min(gsplat_ref._spherical_harmonics(degree, dirs, sh[None].expand(2, -1, -1, -1)) + 0.5, 0.0)
    torch.testing.assert_close(ours, theirs, atol=TOL, rtol=0)


def test_projection_matches_gsplat() -> None:
    g = torch.Generator().manual_seed(0)
    n = 200
    means = torch.randn(n, 3, generator=g, dtype=torch.float64) * torch.tensor([0.8, 0.6, 0.3], dtype=torch.float64)
    means[:, 2] += 1.5
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    scales = torch.rand(n, 3, generator=g, dtype=torch.float64) * 0.1 + 0.01
    opacities = torch.rand(n, generator=g, dtype=torch.float64) * 0.9 + 0.05
    angle = torch.tensor(0.3, dtype=torch.float64)
    view = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    view[1, :3, :3] = torch.tensor([[torch.cos(angle), 0, torch.sin(angle)], [0, 1, 0],
                                    [-torch.sin(angle), 0, torch.cos(angle)]], dtype=torch.float64)
    view[1, :3, 3] = torch.tensor([0.1, -0.05, 0.2], dtype=torch.float64)
    Ks = torch.tensor([[60.0, 0, 40.0], [0, 55.0, 30.0], [0, 0, 1]], dtype=torch.float64).expand(2, 3, 3)
    ours = project(means, quats, scales, opacities, view, Ks, 80, 60)
    covars, _ = gsplat_ref._quat_scale_to_covar_preci(quats, scales, True, False, triu=False)
    _, means2d, depths, conics, _ = gsplat_ref._fully_fused_projection(means, covars, view, Ks, 80, 60, eps2d=0.3)
    visible = (ours.radii > 0).any(-1)
    assert visible.sum() > n  # most Gaussians are in both views
    torch.testing.assert_close(ours.means2d[visible], means2d[visible], atol=TOL, rtol=0)
    torch.testing.assert_close(ours.depths, depths, atol=TOL, rtol=0)
    torch.testing.assert_close(ours.conics[visible], conics[visible], atol=1e-9, rtol=1e-9)
