"""Score-stage throughput: views/s of the real render -> encode -> RECOG path, local vs Ray workers, CPU vs GPU.

Configurations, in the same run and on the same poses (chunks of ``--chunk`` views, as the stage sends them):

- ``local``: the view scorer built in this process (``score.backend: local``), the baseline of the ratios;
- ``ray xN``: N Ray worker actors on a local cluster (``score.backend: ray``, ``score.ray.workers: N``); each
  worker builds its scorer before the clock starts (its start-up is printed apart);
- where ``torch.cuda.is_available()``: gsplat batch rendering (``SplatRenderer`` backend ``cuda``) with the
  encoder on the CPU, then with the encoder on CUDA too. Skipped with a note on a CPU-only machine.

Reads ``artifacts/splat/splat.ply`` and ``artifacts/embed/recog.npz`` under ``--root`` (relative encoder paths
in the RECOG file are read from there); without them a tiny random-Gaussian scene is built in a temporary
folder. Cameras look at the splat's centre from a ring around it. Ray workers take 1 CPU each and no GPU.

    PYTHONPATH=$PWD python benchmarks/bench_scoring.py --root /work/main --views 256
    PYTHONPATH=$PWD python benchmarks/bench_scoring.py --workers 1 2 4 --num-cpus 4
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from pipeline.parallel import RayOptions
from pipeline.scoring import ChunkCache, score_views
from pipeline.views import RayViewPool, ViewScorerSpec, make_view_scorer
from safeset.conventions import look_at


def scene_spec(root: Path, threads: int) -> tuple[ViewScorerSpec, str]:
    """The trained scene under ``root`` when it is there, else a tiny synthetic one."""
    splat, recog = root / "artifacts/splat/splat.ply", root / "artifacts/embed/recog.npz"
    if splat.exists() and recog.exists():
        from pipeline.splat import load_ply

        meta = load_ply(splat).meta
        K = np.asarray(meta["K"], float)
        w, h = int(meta["width"]), int(meta["height"])
        return ViewScorerSpec(str(splat), str(recog), K, w, h, np.zeros(3), threads, str(root)), f"{splat} ({w}x{h})"
    from tests.test_score_ray import tiny_scene

    s = tiny_scene(Path(tempfile.mkdtemp()) / "scene", size=64)
    s.pop("poses")
    return ViewScorerSpec(**s, threads=threads), "a tiny synthetic scene (1500 Gaussians, 64x64)"


def ring_poses(spec: ViewScorerSpec, n: int) -> np.ndarray:
    """world_from_cam [n, 4, 4]: cameras on a ring above the splat's centre, looking at it."""
    from pipeline.splat import load_ply

    means = load_ply(spec.splat).means.numpy()
    c = np.median(means, axis=0)
    r = 0.5 * float(np.linalg.norm(np.percentile(means, 90, axis=0) - np.percentile(means, 10, axis=0)))
    rng = np.random.default_rng(0)
    az = np.linspace(0, 2 * np.pi, n, endpoint=False)
    eyes = c + np.stack([r * np.cos(az), r * np.sin(az), rng.uniform(0.4, 0.8, n) * r], axis=1)
    return np.stack([look_at(e, c + rng.normal(0, 0.02 * r, 3)) for e in eyes])


def views_per_s(scorer, poses: np.ndarray, chunk: int) -> tuple[float, np.ndarray]:
    score_views(scorer, poses[:chunk], chunk, ChunkCache(None, ""))  # warm-up: JIT, caches, first batch
    t = time.perf_counter()
    recog, _ = score_views(scorer, poses, chunk, ChunkCache(None, ""))
    return len(poses) / (time.perf_counter() - t), recog


def cuda_scorers(spec: ViewScorerSpec) -> dict:
    """gsplat rendering with the encoder on the CPU, and with the encoder on CUDA too."""
    from pipeline.recog import load_recog
    from pipeline.splat import SplatRenderer

    recog = load_recog(spec.recog)
    encoder = recog.load_encoder()  # composites the static demo pixels, then the CPU encoder
    plain = recog.load_encoder(renders=False)
    net, pre = plain.net.to("cuda"), plain.preprocess.to("cuda")

    @torch.no_grad()
    def embed_cuda(images: np.ndarray) -> np.ndarray:
        x = pre(torch.from_numpy(np.ascontiguousarray(recog.composite(images))).to("cuda"))
        return torch.flatten(net(x), start_dim=1).float().cpu().numpy()

    renderer = SplatRenderer.from_ply(spec.splat, backend="cuda", max_batch=64)
    args = (recog.score, spec.K, spec.width, spec.height, spec.goal)
    return {"gsplat + CPU encoder": make_view_scorer(renderer, encoder.embed, *args),
            "gsplat + CUDA encoder": make_view_scorer(renderer, embed_cuda, *args)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=Path("."), help="where artifacts/ is")
    ap.add_argument("--views", type=int, default=256, help="views per configuration")
    ap.add_argument("--chunk", type=int, default=64, help="views per chunk (score.scoring.chunk_size)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per process (score.threads)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="Ray worker counts to time")
    ap.add_argument("--num-cpus", type=int, default=0, help="CPUs of the local Ray cluster (0 = every core)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    spec, what = scene_spec(a.root.resolve(), a.threads)
    poses = ring_poses(spec, a.views)
    print(f"scene: {what}; {a.views} views in chunks of {a.chunk}; {os.cpu_count()} cores, load average "
          f"{os.getloadavg()[0]:.1f}")
    cwd = os.getcwd()
    local = spec.build()  # enters --root (relative encoder paths); Ray workers started from there would
    os.chdir(cwd)  # import that checkout's packages
    first, ref = views_per_s(local, poses, a.chunk)
    rows: list[tuple[str, float]] = []
    import ray

    ray.init(num_cpus=a.num_cpus or os.cpu_count(), include_dashboard=False, log_to_driver=False)
    try:
        for n in a.workers:
            t = time.perf_counter()
            with RayViewPool(ray, spec, RayOptions(workers=n, gpus_per_worker=0.0), "bench") as pool:
                score_views(pool, poses[: a.chunk * n], a.chunk, ChunkCache(None, ""))  # start every worker
                start = time.perf_counter() - t
                v, recog = views_per_s(pool, poses, a.chunk)
            assert np.array_equal(recog, ref), "ray and local scores differ"
            rows.append((f"ray x{n} workers (start-up {start:.1f} s)", v))
    finally:
        ray.shutdown()
    # Local again, after Ray: the mean of both is the baseline (other processes on shared cores drift).
    last, _ = views_per_s(local, poses, a.chunk)
    base = 0.5 * (first + last)
    rows.insert(0, (f"local (1 process; {first:.1f} before Ray, {last:.1f} after)", base))
    if torch.cuda.is_available():
        for name, scorer in cuda_scorers(spec).items():
            v, recog = views_per_s(scorer, poses, a.chunk)
            rows.append((f"{name} ({torch.cuda.get_device_name()})", v))
            print(f"  {name}: max |RECOG - CPU RECOG| = {np.max(np.abs(recog - ref)):.2e}")
    else:
        print("no CUDA device: the gsplat and CUDA-encoder configurations are skipped")
    for name, v in rows:
        print(f"{name:<48} {v:8.1f} views/s   {v / base:5.2f}x local")
    print(f"load average after: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
