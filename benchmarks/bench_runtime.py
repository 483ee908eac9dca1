"""Runtime speed against scipy's RegularGridInterpolator, measured in the same run.

Prints single-call latency (p50/p99) of ``SafeSet.h``, ``grad`` and ``filter`` for each available
backend next to ``RegularGridInterpolator`` evaluating h alone on the same grid, the batched
throughput, the memory held and the load time.

    python benchmarks/bench_runtime.py                     # a synthetic 20^3 x 9^3 artifact
    python benchmarks/bench_runtime.py --artifact artifacts/safeset.zarr

Needs scipy (the baseline); numba is optional (the "numba" backend).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.interpolate import RegularGridInterpolator

import safeset
from safeset.conventions import matrix_to_quat, quat_to_matrix, so3_exp
from safeset.schema import open_artifact, write_safeset


def synthetic_artifact(path: Path, shape: tuple[int, ...], layout: str) -> Path:
    """A tabletop-sized grid: a ball of support around a goal, h smooth inside, about 30% support."""
    lower = np.array([0.3, -0.3, 0.05, -0.6, -0.6, -0.6])
    upper = np.array([0.9, 0.3, 0.65, 0.6, 0.6, 0.6])
    step = (upper - lower) / (np.array(shape) - 1)
    # Broadcast per-axis coordinates instead of a meshgrid: the grid has millions of nodes.
    ax = [(lo + st * np.arange(n)).astype(np.float32).reshape([-1 if k == a else 1 for k in range(6)])
          for a, (lo, st, n) in enumerate(zip(lower, step, shape, strict=True))]
    center = np.array([0.6, 0.0, 0.35], dtype=np.float32)
    dp = [ax[k] - center[k] for k in range(3)]
    r2 = dp[0] ** 2 + dp[1] ** 2 + dp[2] ** 2
    h = 0.2**2 - r2 - 0.02 * (ax[3] ** 2 + ax[4] ** 2 + ax[5] ** 2)
    grad = np.empty(tuple(shape) + (6,), dtype=np.float32)
    for k in range(3):
        grad[..., k] = -2 * dp[k]
        grad[..., 3 + k] = -0.04 * ax[3 + k]
    support = np.broadcast_to(r2 < 0.25**2, tuple(shape))
    h_out = -1.0
    return write_safeset(path, h=np.maximum(h, h_out), grad_h=grad, support=support, lower=lower, step=step,
                         reference_quat_xyzw=[1.0, 0.0, 0.0, 0.0], tau=0.3, kappa=1.0, h_out=h_out, alpha=2.0,
                         encoder_id="bench", layout=layout)


def dense_h(path: Path) -> tuple[list[np.ndarray], np.ndarray]:
    with open_artifact(path) as art:
        axes = [art.axes.nodes(k) for k in range(6)]
        return axes, np.asarray(art.array("h")[...], dtype=np.float64)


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
    parser.add_argument("--shape", type=int, nargs=6, default=[20, 20, 20, 9, 9, 9])
    parser.add_argument("--calls", type=int, default=3000, help="single calls per measurement")
    parser.add_argument("--batch", type=int, default=1_000_000, help="poses per batch measurement")
    parser.add_argument("--layout", choices=["directory", "zip"], default="directory")
    args = parser.parse_args()

    tmp = tempfile.TemporaryDirectory()
    path = args.artifact
    if path is None:
        path = Path(tmp.name) / ("bench.zarr" + (".zip" if args.layout == "zip" else ""))
        t0 = time.perf_counter()
        synthetic_artifact(path, tuple(args.shape), args.layout)
        print(f"wrote synthetic artifact {tuple(args.shape)} in {time.perf_counter() - t0:.2f} s")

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
    ss = sets["numpy"]

    axes, h_dense = dense_h(path)
    rgi = RegularGridInterpolator(axes, h_dense)
    rng = np.random.default_rng(0)
    lo, hi = np.array(ss.axes.lower), np.array(ss.axes.upper)
    # Poses inside the grid; focus on where the support is so the filter does real work.
    n = args.calls
    xi = lo + (hi - lo) * (0.2 + 0.6 * rng.random((n, 6)))
    R = quat_to_matrix(ss.reference_quat_xyzw) @ so3_exp(xi[:, 3:])
    quat = matrix_to_quat(R)
    pos = xi[:, :3].copy()
    u_nom = rng.normal(size=(n, 6))
    single_h = [(pos[i], quat[i]) for i in range(n)]
    single_f = [(pos[i], quat[i], u_nom[i]) for i in range(n)]
    rgi_args = [(xi[i],) for i in range(n)]

    rgi_p50, rgi_p99 = latency(rgi, rgi_args)
    print(f"\nsingle-call latency (us), {n} calls each; ratio = RegularGridInterpolator h p50 / p50")
    print(f"  {'RegularGridInterpolator h':34s} p50 {rgi_p50:8.2f}  p99 {rgi_p99:8.2f}")
    box = dict(u_min=-np.ones(6), u_max=np.ones(6))
    for b, s in sets.items():
        for name, fn, al in [
            ("h", s.h, single_h),
            ("grad", s.grad, single_h),
            ("filter", s.filter, single_f),
            ("filter (box bounds)", lambda p, q, u, s=s: s.filter(p, q, u, **box), single_f),
        ]:
            p50, p99 = latency(fn, al)
            print(f"  {b + ' ' + name:34s} p50 {p50:8.2f}  p99 {p99:8.2f}   ratio {rgi_p50 / p50:6.1f}x")

    nb_ = args.batch
    xi_b = lo + (hi - lo) * rng.random((nb_, 6))
    quat_b = matrix_to_quat(quat_to_matrix(ss.reference_quat_xyzw) @ so3_exp(xi_b[:, 3:]))
    pos_b = xi_b[:, :3].copy()
    print(f"\nbatched throughput, {nb_} random poses (M queries/s)")
    n_rgi = min(nb_, 200_000)
    t0 = time.perf_counter()
    rgi(xi_b[:n_rgi])
    rgi_rate = n_rgi / (time.perf_counter() - t0) / 1e6
    print(f"  {'RegularGridInterpolator h(xi)':34s} {rgi_rate:8.2f}")
    for b, s in sets.items():
        for name, fn, a in [("h_batch(pos, quat)", s.h_batch, (pos_b, quat_b)),
                            ("h_xi_batch(xi)", s.h_xi_batch, (xi_b,)),
                            ("h_and_grad_batch(pos, quat)", s.h_and_grad_batch, (pos_b, quat_b))]:
            fn(*(x[:1000] for x in a))
            t0 = time.perf_counter()
            fn(*a)
            rate = nb_ / (time.perf_counter() - t0) / 1e6
            print(f"  {b + ' ' + name:34s} {rate:8.2f}   ratio {rate / rgi_rate:6.1f}x")

    with open_artifact(path) as art:
        n_chunks = {k: len(art.stored_chunks(k)) for k in ("h", "grad_h")}
        chunk_nodes = int(np.prod(art.array("h").chunks))
    dense = ss.axes.n_nodes * 7 * ss._values.itemsize
    stored = (n_chunks["h"] + n_chunks["grad_h"] * 6) * chunk_nodes * ss._values.itemsize
    print(f"\nmemory: {ss.nbytes / 1e6:.1f} MB held (blocks {ss.n_blocks - 1} of {len(ss._block_offsets)}); "
          f"stored chunks decoded {stored / 1e6:.1f} MB; dense grid would be {dense / 1e6:.1f} MB")
    tmp.cleanup()


if __name__ == "__main__":
    main()
