"""Runtime speed against scipy's RegularGridInterpolator, measured in the same run.

Prints single-call latency (p50/p99) of ``SafeSet.h``, ``h_and_grad`` and ``filter`` for each available
backend next to ``RegularGridInterpolator`` evaluating h alone (the stored node h) on the same grid, the
batched throughput, the filter's status mix, the memory held and the load time; then the per-call cost of a
fisheye lens (FOV projected through it) as a ratio to the pinhole, measured in the same run on the same poses.

    python benchmarks/bench_runtime.py                       # builds a tabletop artifact with write_safeset
    python benchmarks/bench_runtime.py --shape 20 20 16 7 7 7
    python benchmarks/bench_runtime.py --artifact artifacts/safeset.zarr

Needs scipy (the baseline, and the writer's distance transform); numba is optional (the "numba" backend).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np
from scipy.interpolate import RegularGridInterpolator

import safeset
from safeset.conventions import make_pose, matrix_to_quat, quat_to_matrix, so3_exp
from safeset.schema import (
    ArtifactInfo,
    Camera,
    FilterSettings,
    SafeSetGrid,
    ScoringSettings,
    StorageOptions,
    open_artifact,
    write_safeset,
)

FISHEYE_D = (0.08, -0.04, 0.01, -0.002)  # the lens of the fisheye comparison (OpenCV's k1..k4)


def synthetic_artifact(path: Path, shape: tuple[int, ...], layout: str, lens: str = "pinhole") -> Path:
    """A tabletop-sized grid: a goal on the table, the eef above it looking down, a smooth rho field on a
    ball of support (about half the positions), written by write_safeset (h, sdist computed there); ``lens``
    "fisheye" gives the camera the lens FISHEYE_D (the same K)."""
    lower = np.array([0.3, -0.3, 0.1, -0.9, -0.9, -0.9])
    upper = np.array([0.9, 0.3, 0.6, 0.9, 0.9, 0.9])
    step = (upper - lower) / (np.array(shape) - 1)
    goal = np.array([0.6, 0.0, 0.05])
    # Broadcast per-axis coordinates instead of a meshgrid: the grid has millions of nodes.
    ax = [(lo + st * np.arange(n)).reshape([-1 if k == a else 1 for k in range(6)])
          for a, (lo, st, n) in enumerate(zip(lower, step, shape, strict=True))]
    rng = np.random.default_rng(0)
    s = np.zeros(tuple(shape))
    for _ in range(4):
        w = rng.normal(size=6) * np.array([6.0] * 3 + [1.2] * 3)
        s = s + rng.uniform(0.3, 1.0) * np.cos(sum(w[k] * ax[k] for k in range(6)) + rng.uniform(0, 2 * np.pi))
    rho = np.clip(0.75 + 0.12 * s, 0.0, 1.0)
    r2 = (ax[0] - goal[0]) ** 2 + (ax[1] - goal[1]) ** 2 + (ax[2] - 0.3) ** 2
    support = np.broadcast_to(r2 < 0.25**2, tuple(shape))
    K = np.array([[70.0, 0.0, 42.0], [0.0, 70.0, 42.0], [0.0, 0.0, 1.0]])
    camera = Camera(K=K, width=84, height=84, eef_from_cam=make_pose(np.eye(3), [0.0, 0.03, 0.0]),
                    **({"model": "fisheye", "D": FISHEYE_D} if lens == "fisheye" else {}))
    constraints = {"d_min": 0.05, "d_max": 0.6, "z_min": 0.12, "theta_max_deg": 55.0, "table_scale": 0.05,
                   "near_goal": 0.08}
    return write_safeset(
        path,
        grid=SafeSetGrid(rho=rho, support=support, lower=lower, step=step,
                         reference_quat_xyzw=matrix_to_quat(so3_exp([np.pi, 0.0, 0.0]))),
        camera=camera,
        scoring=ScoringSettings(goal_position=goal, fov_sigma=0.35, constraints=constraints, tau=0.3, kappa=0.5,
                                h_out=-1.0),
        filtering=FilterSettings(alpha=10.0, dt=0.05), info=ArtifactInfo(encoder_id="bench"),
        storage=StorageOptions(layout=layout))


def dense_h(path: Path) -> tuple[list[np.ndarray], np.ndarray]:
    with open_artifact(path) as art:
        axes = [art.axes.nodes(k) for k in range(6)]
        return axes, np.asarray(art.read("h", verify=False), dtype=np.float64)


def latency(fn, args_list, repeat: int = 1) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """p50, p99 in microseconds of fn(*args) over args_list."""
    for args in args_list[:50]:
        fn(*args)
    ts = np.empty(len(args_list) * repeat)
    k = 0
    clock = time.perf_counter_ns
    for _ in range(repeat):
        for args in args_list:
            t0 = clock()
            fn(*args)
            ts[k] = clock() - t0
            k += 1
    return float(np.percentile(ts, 50)) / 1e3, float(np.percentile(ts, 99)) / 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--artifact", type=Path, default=None, help="benchmark this artifact instead")
    parser.add_argument("--shape", type=int, nargs=6, default=[16, 16, 12, 7, 7, 7],
                        help="grid of the artifact built when --artifact is not given (default about 1e6 nodes)")
    parser.add_argument("--calls", type=int, default=3000, help="single calls per measurement")
    parser.add_argument("--numpy-calls", type=int, default=300, help="single calls per numpy measurement")
    parser.add_argument("--batch", type=int, default=1_000_000, help="poses per batch measurement")
    parser.add_argument("--numpy-batch", type=int, default=100_000, help="poses per numpy batch measurement")
    parser.add_argument("--layout", choices=["directory", "zip"], default="directory")
    args = parser.parse_args()

    tmp = tempfile.TemporaryDirectory()
    path = args.artifact
    if path is None:
        path = Path(tmp.name) / ("bench.zarr" + (".zip" if args.layout == "zip" else ""))
        t0 = time.perf_counter()
        synthetic_artifact(path, tuple(args.shape), args.layout)
        print(f"wrote a synthetic artifact {tuple(args.shape)} ({int(np.prod(args.shape))} nodes) with write_safeset "
              f"in {time.perf_counter() - t0:.2f} s")

    backends = ["numpy"]
    try:
        import numba  # noqa: F401

        backends.append("numba")
    except ImportError:
        print("numba not installed: numpy backend only (pip install 'safeset[fast]')")
    sets = {}
    for b in backends:
        t0 = time.perf_counter()
        sets[b] = safeset.load(path, backend=b)
        print(f"load ({b:5s}, verify=True): {time.perf_counter() - t0:.3f} s")
    t0 = time.perf_counter()
    safeset.load(path, verify=False, backend="numpy")
    print(f"load (numpy, verify=False): {time.perf_counter() - t0:.3f} s")
    if "numba" in sets:
        t0 = time.perf_counter()
        sets["numba"].warm_up()
        print(f"numba warm_up (batch kernels, from cache after the first run): {time.perf_counter() - t0:.2f} s")
    ss = sets["numpy"]

    axes, h_dense = dense_h(path)
    rgi = RegularGridInterpolator(axes, h_dense)
    rng = np.random.default_rng(0)
    lo, hi = np.array(ss.axes.lower), np.array(ss.axes.upper)
    # Poses inside the grid, around the support, so the filter does real work.
    n = args.calls
    xi = lo + (hi - lo) * (0.2 + 0.6 * rng.random((n, 6)))
    quat = matrix_to_quat(quat_to_matrix(ss.reference_quat_xyzw) @ so3_exp(xi[:, 3:]))
    pos = xi[:, :3].copy()
    u_nom = rng.normal(size=(n, 6)) * 0.3
    single_h = [(pos[i], quat[i]) for i in range(n)]
    single_f = [(pos[i], quat[i], u_nom[i]) for i in range(n)]
    rgi_args = [(xi[i],) for i in range(n)]

    rgi_p50, rgi_p99 = latency(rgi, rgi_args)
    print("\nsingle-call latency (us); ratio = RegularGridInterpolator h p50 / p50 (same grid, same run)")
    print(f"  {'RegularGridInterpolator h':34s} p50 {rgi_p50:8.2f}  p99 {rgi_p99:8.2f}")
    box = dict(u_min=-0.25 * np.ones(6), u_max=0.25 * np.ones(6))
    for b, s in sets.items():
        m = n if b == "numba" else min(n, args.numpy_calls)
        for name, fn, al in [
            ("h", s.h, single_h[:m]),
            ("h_and_grad", s.h_and_grad, single_h[:m]),
            ("filter", s.filter, single_f[:m]),
            ("filter (box bounds)", lambda p, q, u, s=s: s.filter(p, q, u, **box), single_f[:m]),
        ]:
            p50, p99 = latency(fn, al)
            print(f"  {b + ' ' + name:34s} p50 {p50:8.2f}  p99 {p99:8.2f}   ratio {rgi_p50 / p50:6.1f}x")
    mix = Counter(sets[backends[-1]].filter(*a, **box).status for a in single_f)
    print("  filter status mix (box bounds): " + ", ".join(f"{k} {v / n:.1%}" for k, v in mix.most_common()))

    print("\nbatched throughput (M queries/s); ratio = this / RegularGridInterpolator h(xi)")
    n_rgi = min(args.batch, 200_000)
    xi_r = lo + (hi - lo) * rng.random((n_rgi, 6))
    t0 = time.perf_counter()
    rgi(xi_r)
    rgi_rate = n_rgi / (time.perf_counter() - t0) / 1e6
    print(f"  {'RegularGridInterpolator h(xi)':34s} {rgi_rate:8.2f}")
    for b, s in sets.items():
        nb_ = args.batch if b == "numba" else min(args.batch, args.numpy_batch)
        xi_b = lo + (hi - lo) * rng.random((nb_, 6))
        quat_b = matrix_to_quat(quat_to_matrix(ss.reference_quat_xyzw) @ so3_exp(xi_b[:, 3:]))
        pos_b = xi_b[:, :3].copy()
        for name, fn, a in [("h_batch(pos, quat)", s.h_batch, (pos_b, quat_b)),
                            ("h_xi_batch(xi)", s.h_xi_batch, (xi_b,)),
                            ("h_and_grad_batch(pos, quat)", s.h_and_grad_batch, (pos_b, quat_b))]:
            fn(*(x[:1000] for x in a))
            t0 = time.perf_counter()
            fn(*a)
            rate = nb_ / (time.perf_counter() - t0) / 1e6
            print(f"  {b + ' ' + name:34s} {rate:8.2f}   ratio {rate / rgi_rate:6.1f}x   ({nb_} poses)")

    print(f"\nmemory: {ss.nbytes / 1e6:.1f} MB held (dense node table (rho, sdist, support) x {ss.axes.n_nodes}, "
          f"{ss._t.dtype}); the stored h alone as float64 would be {h_dense.nbytes / 1e6:.1f} MB")

    # A fisheye lens: the same grid written with the lens (or, for --artifact, the same table with the lens
    # swapped in), the same poses and nominal actions; ratio = fisheye p50 / pinhole p50 (best of 3 rounds).
    if args.artifact is None:
        fpath = Path(tmp.name) / ("fisheye.zarr" + (".zip" if args.layout == "zip" else ""))
        synthetic_artifact(fpath, tuple(args.shape), args.layout, lens="fisheye")
        fish = {b: safeset.load(fpath, backend=b) for b in backends}
        how = "the same grid written with the lens"
    else:
        attrs = dict(ss.attrs, camera={**ss.attrs["camera"], "model": "fisheye", "D": list(FISHEYE_D)})
        fish = {b: safeset.SafeSet(axes=ss.axes, attrs=attrs, table=ss._t, backend=b) for b in backends}
        how = "the artifact's table with the lens swapped in"
    print(f"\nfisheye lens D={list(FISHEYE_D)} vs pinhole ({how}); ratio = fisheye p50 / pinhole p50, best of 3")
    for b in backends:
        m = n if b == "numba" else min(n, args.numpy_calls)
        for name, call, al in [("h_and_grad", lambda s, p, q: s.h_and_grad(p, q), single_h[:m]),
                               ("filter", lambda s, p, q, u: s.filter(p, q, u), single_f[:m]),
                               ("filter (box bounds)", lambda s, p, q, u: s.filter(p, q, u, **box), single_f[:m])]:
            best = {"pinhole": np.inf, "fisheye": np.inf}
            for _ in range(3):  # interleaved rounds: drift on a shared machine hits both alike
                for lens, s in (("pinhole", sets[b]), ("fisheye", fish[b])):
                    best[lens] = min(best[lens], latency(lambda *a, s=s, call=call: call(s, *a), al)[0])
            print(f"  {b + ' ' + name:34s} pinhole p50 {best['pinhole']:8.2f}  fisheye p50 {best['fisheye']:8.2f}"
                  f"   ratio {best['fisheye'] / best['pinhole']:5.2f}x")
        mix = Counter(fish[b].filter(*a, **box).status for a in single_f[:m])
        print(f"  {b} fisheye filter status mix (box bounds): "
              + ", ".join(f"{k} {v / m:.1%}" for k, v in mix.most_common()))
    tmp.cleanup()


if __name__ == "__main__":
    main()
