"""The viser inspector (`python -m pipeline.inspect`) on a small built pipeline: served, rendered, and exact.

The pipeline is built as in tests/test_stage_score_grid.py (synthetic demos, the analytic scorer, the grid
stage), plus a tiny splat PLY and a rollouts.json along the demo paths. The page is opened in headless
Chromium (Debian's ``chromium``; the test skips only when it is not installed) with SwiftShader WebGL.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import urllib.request

import numpy as np
import pytest

pytest.importorskip("viser", reason="the inspector needs viser: pip install -e '.[inspect]'")

import safeset  # noqa: E402
from safeset.conventions import matrix_to_quat, so3_exp  # noqa: E402
from tests.test_stage_score_grid import build_small_pipeline  # noqa: E402

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
H_TOL = 1e-12  # the readout is SafeSet.h itself
TERMS_TOL = 1e-5  # min(FOV rho - tau, kappa m_low) from the components vs h (float32 table)
BLANK_STD = 8.0  # a blank page is one colour; the scene has many
MIN_COLORS = 200


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    import torch

    from pipeline.splat import GaussianSplat, save_ply
    from pipeline.splat.model import rgb_to_sh0

    tmp = tmp_path_factory.mktemp("inspect")
    ds = build_small_pipeline(tmp, extra_layouts=[])
    # A tiny splat: a red blob at the goal on a grey table of Gaussians.
    rng = np.random.default_rng(0)
    g = ds.world_from_goal[:3, 3]
    table = np.c_[rng.uniform(0.2, 0.9, 300), rng.uniform(-0.35, 0.35, 300), np.zeros(300)]
    cube = g + rng.normal(0, 0.012, (100, 3))
    means = np.concatenate([table, cube])
    rgb = np.concatenate([np.full((300, 3), 0.6), np.tile([0.85, 0.1, 0.1], (100, 1))])
    n = len(means)
    splat = GaussianSplat(means=torch.tensor(means, dtype=torch.float32),
                          quats=torch.tensor(np.tile([1.0, 0, 0, 0], (n, 1)), dtype=torch.float32),
                          log_scales=torch.full((n, 3), np.log(0.02)), logit_opacities=torch.full((n,), 2.0),
                          sh=rgb_to_sh0(torch.tensor(rgb, dtype=torch.float32))[:, None, :])
    save_ply(splat, tmp / "splat.ply")
    # Rollouts along the demo paths (raw: the path lifted 10 cm, leaving S; safe: the path itself).
    ss = safeset.load(tmp / "safeset.zarr")

    def record(T):
        q = np.stack([matrix_to_quat(R) for R in T[:, :3, :3]])
        h = ss.h_batch(T[:, :3, 3], q)
        return {"seed": 0, "success": bool(h[-1] >= 0), "h": h.tolist(), "status": ["ok"] * (len(T) - 1),
                "path": T[:, :3, 3].tolist()}

    eps = [ds.episode(n).world_from_eef for n in ds.test]
    lifted = [T.copy() for T in eps]
    for T in lifted:
        T[:, 2, 3] += np.linspace(0, 0.1, len(T))
    (tmp / "rollouts.json").write_text(json.dumps(
        {"dt": 0.1, "rollouts": {"clean": {"raw": [record(T) for T in lifted], "safe": [record(T) for T in eps]}}}))
    return tmp, ds


@pytest.fixture(scope="module")
def inspector(built):
    from pipeline.inspect import InspectConfig, run

    tmp, _ = built
    insp = run(InspectConfig(safeset=tmp / "safeset.zarr", demos=tmp / "demos.zarr", splat=tmp / "splat.ply",
                             rollouts=tmp / "rollouts.json", port=_free_port()))
    yield insp
    insp.close()


@pytest.mark.skipif(CHROMIUM is None, reason="headless test needs Debian's chromium (apt-get install chromium)")
def test_page_renders_in_headless_chromium(inspector, tmp_path) -> None:
    from PIL import Image

    connected = []
    inspector.server.on_client_connect(lambda client: connected.append(client.client_id))
    html = urllib.request.urlopen(f"http://127.0.0.1:{inspector.port}/", timeout=10).read().decode()
    assert "<div id=\"root\"" in html or "id=root" in html  # viser's bundled client, served locally
    shot = tmp_path / "shot.png"
    cmd = [CHROMIUM, "--headless=new", "--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader",
           "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist", "--hide-scrollbars", "--window-size=1000,700",
           "--virtual-time-budget=15000", f"--screenshot={shot}", f"http://127.0.0.1:{inspector.port}/"]
    subprocess.run(cmd, capture_output=True, timeout=120, check=False)
    assert shot.exists(), "chromium wrote no screenshot"
    img = np.asarray(Image.open(shot).convert("RGB"))
    assert img.shape[:2] == (700, 1000)
    colors = len(np.unique(img.reshape(-1, 3), axis=0))
    assert img.std() > BLANK_STD and colors > MIN_COLORS, f"blank page: std {img.std():.1f}, {colors} colours"
    assert connected, "the page never opened the websocket (the scene did not load)"
    # The GUI the page shows: every control the inspector registered.
    for key in ("demos_train", "demos_calib", "demos_test", "phi", "surface_show", "rollout_condition",
                "rollout_index", "rollout_step", "readout", "v", "w", "views"):
        assert key in inspector.gui
    assert "boundary samples" in inspector.gui["surface_md"].content


def test_gripper_readout_is_safeset_h(inspector, built) -> None:
    from pipeline.inspect import components

    tmp, ds = built
    ss = safeset.load(tmp / "safeset.zarr")
    rng = np.random.default_rng(1)
    poses = [T for n in ds.test for T in ds.episode(n).world_from_eef[::3]]
    poses += [T @ np.block([[so3_exp(rng.normal(0, 0.2, 3)), rng.normal(0, 0.05, (3, 1))], [np.zeros((1, 3)), 1]])
              for T in poses[:8]]
    inside = 0
    for T in poses:
        q = matrix_to_quat(T[:3, :3])
        r = inspector.set_pose(T[:3, 3], q)
        assert abs(r.h - ss.h(T[:3, 3], q)) <= H_TOL
        np.testing.assert_allclose(inspector.gizmo.position, T[:3, 3], atol=1e-9)
        res = ss.filter(T[:3, 3], q, np.array([0, 0, -0.1, 0, 0, 0]))
        assert r.status == res.status and np.allclose(r.u, res.u)
        assert f"{r.h:+.4f}" in inspector.gui["readout"].content
        c = components(ss, T[:3, 3][None], q[None])
        if c.on_grid[0] and c.on_support[0]:
            inside += 1
            assert min(c.fov[0] * c.rho[0] - ss.tau, ss.kappa * c.m_low[0]) == pytest.approx(r.h, abs=TERMS_TOL)
            assert r.fov == c.fov[0] and r.rho == c.rho[0] and r.m_low == c.m_low[0]
    assert inside >= len(poses) // 2
    # The level set moves with the orientation slider and its samples sit where h changes sign.
    inspector.gui["phi"][2].value = 10.0
    assert inspector.update_level_set() > 0
    from pipeline.inspect import level_set_points

    pts, _ = level_set_points(ss, np.radians([0.0, 0.0, 10.0]), 3)
    q = matrix_to_quat(ss.world_from_ref @ so3_exp(np.radians([0.0, 0.0, 10.0])))
    assert np.all(ss.h_batch(pts, np.tile(q, (len(pts), 1))) >= 0)
