"""Splat speed on the CPU: renders per second at 128x128 and the default config's training wall time.

Render throughput is measured for 10k and 50k Gaussians laid out like a trained tabletop splat (a table
plane and a back wall, footprints about a pixel wide, mostly opaque), for 1 and 2 torch threads, as
inference (no grad, batches of 1 and 8 views) and as training steps (forward + backward). Ratios are
against the 10k / 1-thread / batch-1 baseline measured in the same run. Training runs the `splat` stage
with params.yaml's defaults on the default demo store and compares its time with the 5-minute target.
With ``--splat`` a trained splat is also timed at its own training cameras. The forward part compares,
in the same run, the differentiable torch rasterizer with the numba forward-only path that no-grad CPU
renders use (ms/view, batches of 8, per thread count), on the trained splat when it exists, else on a
synthetic 50k one. The load average is printed before and after: other processes on the same cores slow
everything down.

    python benchmarks/bench_splat.py                       # both parts
    python benchmarks/bench_splat.py --skip-train          # render throughput only
    python benchmarks/bench_splat.py --skip-train --skip-render   # torch vs numba forward only
    python benchmarks/bench_splat.py --demos artifacts/demos.zarr --sfm-dir artifacts/sfm
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from pipeline.splat import GaussianSplat
from pipeline.splat.model import rgb_to_sh0
from pipeline.splat.rasterize import ALPHA_MAX
from pipeline.splat.render import rasterize_splat
from safeset.conventions import invert_pose, look_at

TRAIN_TARGET_S = 300.0
SIZE = 128


def tabletop_splat(n: int, seed: int = 0) -> GaussianSplat:
    """``n`` Gaussians on a table (z = 0) and a back wall (x = 1.0), sized so they just cover the surfaces."""
    rng = np.random.default_rng(seed)
    n_wall = n // 4
    table = np.stack([rng.uniform(0.1, 1.0, n - n_wall), rng.uniform(-0.45, 0.45, n - n_wall),
                      np.zeros(n - n_wall)], 1)
    wall = np.stack([np.full(n_wall, 1.0), rng.uniform(-0.45, 0.45, n_wall), rng.uniform(0.0, 0.6, n_wall)], 1)
    means = np.concatenate([table, wall])
    spacing = np.sqrt((0.9 * 0.9 + 0.9 * 0.6) / n)
    quats = torch.zeros(n, 4)
    quats[:, 0] = 1.0
    return GaussianSplat(
        means=torch.as_tensor(means, dtype=torch.float32), quats=quats,
        log_scales=torch.full((n, 3), float(np.log(0.7 * spacing))),
        logit_opacities=torch.logit(torch.as_tensor(rng.uniform(0.6, 0.95, n), dtype=torch.float32)),
        sh=rgb_to_sh0(torch.as_tensor(rng.uniform(0.2, 0.8, (n, 1, 3)), dtype=torch.float32)))


def cameras(b: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``b`` cam_from_world [b, 4, 4] looking at the table from 0.35-0.45 m, and K (fovy 70°)."""
    poses = [look_at([0.2 + 0.02 * i, 0.05 * np.sin(i), 0.35], [0.6, 0.0, 0.0]) for i in range(b)]
    f = SIZE / 2 / np.tan(np.deg2rad(35))
    K = torch.tensor([[f, 0, SIZE / 2], [0, f, SIZE / 2], [0, 0, 1]], dtype=torch.float32)
    return torch.as_tensor(np.stack([invert_pose(T) for T in poses]), dtype=torch.float32), K


def time_it(fn: Callable[[], None], min_time: float = 3.0, min_reps: int = 3) -> float:
    """Seconds per call (median of repetitions after one warm-up)."""
    fn()
    times = []
    t_end = time.perf_counter() + min_time
    while len(times) < min_reps or time.perf_counter() < t_end:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def trained_cameras(splat: GaussianSplat, b: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``b`` cam_from_world at the splat's training cameras (centre + viewing axis) and its training K."""
    idx = np.linspace(0, len(splat.camera_centers) - 1, b).round().astype(int)
    c, a = splat.camera_centers.numpy()[idx], splat.camera_axes.numpy()[idx]
    poses = [invert_pose(look_at(ci, ci + ai, up=[0.0, 0.0, 1.0])) for ci, ai in zip(c, a, strict=True)]
    return torch.as_tensor(np.stack(poses), dtype=torch.float32), torch.as_tensor(splat.meta["K"], dtype=torch.float32)


def measure(splat: GaussianSplat, threads: int, trained: bool = False) -> tuple[float, float, float]:
    """Renders per second: inference with batches of 1 and 8 views, and training steps (batch 1)."""
    torch.set_num_threads(threads)
    c2w1, K = trained_cameras(splat, 1) if trained else cameras(1)
    c2w8, _ = trained_cameras(splat, 8) if trained else cameras(8)
    W, H = (int(splat.meta["width"]), int(splat.meta["height"])) if trained else (SIZE, SIZE)

    def infer(c2w: torch.Tensor) -> None:
        with torch.no_grad():
            rasterize_splat(splat, c2w, K.expand(len(c2w), 3, 3), W, H, "cpu")

    leaves = {k: getattr(splat, k).clone().requires_grad_(True)
              for k in ("means", "quats", "log_scales", "logit_opacities", "sh")}

    def step() -> None:
        rgb, _, _, _ = rasterize_splat(GaussianSplat(**leaves), c2w1, K[None], W, H, "cpu")
        rgb.mean().backward()

    return 1.0 / time_it(lambda: infer(c2w1)), 8.0 / time_it(lambda: infer(c2w8)), 1.0 / time_it(step)


def render_throughput(threads: list[int], sizes: list[int], trained: Path | None) -> None:
    print(f"\n== CPU render throughput at {SIZE}x{SIZE} (renders per second; ratio vs the first row) ==")
    print(f"{'gaussians':>9} {'threads':>7} {'infer b=1':>10} {'infer b=8':>10} {'train step':>10}   "
          f"{'ratio b=1':>9} {'ratio b=8':>9} {'ratio step':>10}")
    base = None
    for n in sizes:
        splat = tabletop_splat(n)
        for nt in threads:
            r1, r8, rs = measure(splat, nt)
            base = base or (r1, r8, rs)
            print(f"{n:>9} {nt:>7} {r1:>10.2f} {r8:>10.2f} {rs:>10.2f}   "
                  f"{r1 / base[0]:>9.2f} {r8 / base[0]:>9.2f} {rs / base[2]:>10.2f}")
    if trained is not None and trained.exists():
        from pipeline.splat import load_ply

        splat = load_ply(trained)
        size = (splat.meta.get("width"), splat.meta.get("height"))
        r1, r8, rs = measure(splat, threads[0], trained=True)
        print(f"{splat.num_gaussians:>9} {threads[0]:>7} {r1:>10.2f} {r8:>10.2f} {rs:>10.2f}   "
              f"{r1 / base[0]:>9.2f} {r8 / base[0]:>9.2f} {rs / base[2]:>10.2f}   <- {trained} at its training cameras "
              f"({size[0]}x{size[1]})")


def forward_speed(threads: list[int], trained: Path | None) -> None:
    """ms/view of torch ``rasterize`` vs the numba forward path, no grad, batches of 8, same splat and views."""
    from pipeline.splat.render import forward_available

    if not forward_available():
        print("\nnumba is not installed: no forward path to compare")
        return
    from pipeline.splat.forward import rasterize_forward
    from pipeline.splat.rasterize import rasterize

    if trained is not None and trained.exists():
        from pipeline.splat import load_ply

        splat, what = load_ply(trained), f"{trained} at 8 of its training cameras"
        c2w, K = trained_cameras(splat, 8)
        W, H = int(splat.meta["width"]), int(splat.meta["height"])
    else:
        splat, what = tabletop_splat(50_000), "synthetic tabletop splat (no trained splat found)"
        c2w, K = cameras(8)
        W = H = SIZE
    print(f"\n== No-grad CPU render: torch rasterize vs numba forward, {splat.num_gaussians} Gaussians, {W}x{H}, "
          f"sh_degree {splat.sh_degree}; {what} ==")
    print(f"{'threads':>7} {'torch ms/view':>13} {'numba ms/view':>13} {'ratio':>7} {'max |drgb|':>10}")
    args = (splat.means, splat.quats, splat.scales, splat.opacities, splat.sh, c2w, K.expand(8, 3, 3), W, H)
    kw = {"sh_degree": splat.sh_degree, "alpha_max": ALPHA_MAX}
    with torch.no_grad():
        for nt in threads:
            torch.set_num_threads(nt)
            t_torch = time_it(lambda: rasterize(*args, **kw), min_time=2.0) / 8
            t_fast = time_it(lambda: rasterize_forward(*args, **kw), min_time=2.0) / 8
            diff = float((rasterize(*args, **kw).rgb - rasterize_forward(*args, **kw)[0]).abs().max())
            print(f"{nt:>7} {t_torch * 1e3:>13.1f} {t_fast * 1e3:>13.1f} {t_torch / t_fast:>7.2f} {diff:>10.2e}")


def training_time(demos: Path | None, sfm_dir: Path) -> None:
    from pipeline.demo_store import assign_seeded_splits, write_demo_store
    from stages.common import load_params
    from stages.splat import SplatConfig, run

    print("\n== Training wall time of the default config (params.yaml `splat`) ==")
    with tempfile.TemporaryDirectory() as tmp:
        if demos is None or not demos.exists():
            from pipeline.sources.synthetic import SyntheticConfig, make_synthetic

            print("no demo store given: rendering the default synthetic demos (not timed)")
            ds = make_synthetic(SyntheticConfig(), progress=False)
            ds = assign_seeded_splits(ds)
            demos = write_demo_store(ds, Path(tmp) / "demos.zarr")
        cfg = dataclasses.replace(load_params(SplatConfig, "splat"), demos=demos, sfm_dir=sfm_dir,
                                  out_dir=Path(tmp) / "splat")
        load0 = os.getloadavg()
        t0 = time.perf_counter()
        run(cfg)
        wall = time.perf_counter() - t0
        load1 = os.getloadavg()
        import json

        m = json.loads((Path(tmp) / "splat" / "metrics.json").read_text())
    print(f"init {m['init']}, {m['init_gaussians']} -> {m['gaussians']} Gaussians, {m['iterations']} iterations, "
          f"{m['threads']} thread(s), backend {m['backend']}")
    print(f"train_time_s {m['train_time_s']:.1f}  stage wall {wall:.1f} s  target {TRAIN_TARGET_S:.0f} s  "
          f"ratio train/target {m['train_time_s'] / TRAIN_TARGET_S:.2f}  ratio wall/target {wall / TRAIN_TARGET_S:.2f}")
    print(f"quality: held-out PSNR {m['heldout_psnr']} dB, SSIM {m['heldout_ssim']}, novel PSNR {m['novel_psnr']} dB")
    print(f"load average before {load0[0]:.2f}, after {load1[0]:.2f} (1-min)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts to compare")
    ap.add_argument("--gaussians", type=int, nargs="+", default=[10_000, 50_000])
    ap.add_argument("--demos", type=Path, default=Path("artifacts/demos.zarr"))
    ap.add_argument("--sfm-dir", type=Path, default=Path("artifacts/sfm"))
    ap.add_argument("--splat", type=Path, default=Path("artifacts/splat/splat.ply"),
                    help="also time this trained splat at its own training cameras, when it exists")
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--skip-render", action="store_true")
    ap.add_argument("--skip-forward", action="store_true", help="skip the torch vs numba forward comparison")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    print(f"cores {os.cpu_count()}, torch {torch.__version__}, load average {os.getloadavg()[0]:.2f} (1-min)")
    if not args.skip_render:
        render_throughput(args.threads, args.gaussians, args.splat)
    if not args.skip_forward:
        forward_speed(args.threads, args.splat)
    if not args.skip_train:
        training_time(args.demos, args.sfm_dir)


if __name__ == "__main__":
    main()
