"""Command line: ``python -m safeset inspect ARTIFACT`` prints a summary of a safe-set artifact."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from safeset.schema import AXIS_NAMES, ArtifactError, open_artifact


def _disk_bytes(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(path) for f in fs)


def summarize(path: str | Path, verify: bool = True) -> dict[str, Any]:
    """The facts ``inspect`` prints, as a JSON-able dict (reads every stored chunk of h and support once).

    Raises:
        ArtifactError: if the artifact is missing, foreign, damaged, or (with ``verify``) fails a checksum.
    """
    path = Path(path)
    with open_artifact(path) as art:
        a, axes = art.attrs, art.axes
        h_out = np.asarray(a["h_out"], dtype=art.array("h").dtype)
        n_support = n_inside = 0
        h_min, h_max = float("inf"), float("-inf")
        for _, chunk in art.iter_chunks("support"):
            n_support += int(np.count_nonzero(chunk))
        for _, chunk in art.iter_chunks("h"):
            n_inside += int(np.count_nonzero(chunk >= 0))
            vals = chunk[chunk != h_out]
            if vals.size:
                h_min, h_max = min(h_min, float(vals.min())), max(h_max, float(vals.max()))
        chunks = {}
        for name in art.array_names():
            arr = art.array(name)
            total = int(np.prod([-(-n // c) for n, c in zip(arr.shape, arr.chunks, strict=True)]))
            chunks[name] = {"stored": len(art.stored_chunks(name)), "total": total, "chunk_shape": list(arr.chunks),
                            "dtype": str(arr.dtype)}
        if verify:
            art.verify()
        n = axes.n_nodes
        return {
            "path": str(path),
            "layout": art.layout,
            "disk_bytes": _disk_bytes(path),
            "schema": a["schema"],
            "schema_version": a["schema_version"],
            "created": a.get("created"),
            "axes": [{"name": name, "lower": lo, "upper": hi, "step": st, "n": k}
                     for name, lo, hi, st, k in zip(AXIS_NAMES, axes.lower, axes.upper, axes.step, axes.shape,
                                                    strict=True)],
            "n_nodes": n,
            "model": a.get("model"),
            "tau": a["tau"],
            "kappa": a["kappa"],
            "h_out": a["h_out"],
            "alpha": a["alpha"],
            "dt": a["dt"],
            "gamma": a["gamma"],
            "rot_scale": a["rot_scale"],
            "recovery_speed": a["recovery_speed"],
            "fov_sigma": a["fov_sigma"],
            "camera": {"width": a["camera"]["width"], "height": a["camera"]["height"], "K": a["camera"]["K"],
                       "eef_from_cam": a["camera"]["eef_from_cam"], "model": a["camera"]["model"],
                       "D": a["camera"]["D"]},
            "goal_position": a["goal_position"],
            "constraints": a["constraints"],
            "reference_quat_xyzw": a["reference_quat_xyzw"],
            "fraction_support": n_support / n,
            "fraction_inside": n_inside / n,
            "fraction_inside_of_support": n_inside / n_support if n_support else 0.0,
            "h_range_off_outside": [h_min, h_max] if h_min <= h_max else None,
            "arrays": chunks,
            "encoder": a.get("encoder"),
            "input_hashes": a.get("input_hashes"),
            "params": a.get("params"),
            "provenance": a.get("provenance"),
            "conventions": a.get("conventions"),
            "checksums": "verified" if verify else "not checked",
        }


def _print_summary(s: dict[str, Any]) -> None:
    print(f"safe-set artifact {s['path']} ({s['layout']}, {s['disk_bytes'] / 1e6:.2f} MB on disk)")
    print(f"  schema        {s['schema']} v{s['schema_version']}, created {s['created']}")
    print("  grid (bounds, resolution):")
    for ax in s["axes"]:
        unit = "m" if ax["name"].startswith("p_") else "rad"
        print(f"    {ax['name']:6s} [{ax['lower']:+.4f}, {ax['upper']:+.4f}] {unit:3s} step {ax['step']:.4f}  n={ax['n']}")
    print(f"  nodes         {s['n_nodes']}")
    print(f"  model         {s['model']}")
    print(f"  tau           {s['tau']:.6g}")
    print(f"  kappa         {s['kappa']:.6g}")
    print(f"  h_out         {s['h_out']:.6g}")
    print(f"  alpha         {s['alpha']:.6g} (default CBF rate, 1/s)")
    print(f"  dt            {s['dt']:.6g} (default control period, s)")
    print(f"  gamma         {s['gamma']:.6g} (certificate: h(x+) >= (1 - gamma) h(x))")
    print(f"  recovery      {s['recovery_speed'][0]:.4g} m/s, {s['recovery_speed'][1]:.4g} rad/s along -grad(sdist); "
          f"rot_scale {s['rot_scale']:.4g} m/rad")
    cam = s["camera"]
    lens = cam["model"] + (f" D={[round(d, 6) for d in cam['D']]}" if cam["D"] else "")
    print(f"  camera        {cam['width']}x{cam['height']} px, fx {cam['K'][0][0]:.4g} fy {cam['K'][1][1]:.4g}, "
          f"{lens}, fov_sigma {s['fov_sigma']:.4g}")
    print(f"  goal          {[round(c, 4) for c in s['goal_position']]}")
    print(f"  constraints   {json.dumps(s['constraints'], sort_keys=True)}")
    print(f"  R_ref (xyzw)  {[round(c, 6) for c in s['reference_quat_xyzw']]}")
    print(f"  fraction      support {s['fraction_support']:.4f}, inside (h >= 0) {s['fraction_inside']:.4f} "
          f"of all nodes, {s['fraction_inside_of_support']:.4f} of the support")
    if s["h_range_off_outside"]:
        print(f"  h range       [{s['h_range_off_outside'][0]:.4g}, {s['h_range_off_outside'][1]:.4g}] (nodes != h_out)")
    for name, c in s["arrays"].items():
        print(f"  array {name:8s} {c['dtype']:8s} chunks {c['chunk_shape']}: {c['stored']}/{c['total']} stored")
    enc = s["encoder"] or {}
    print(f"  encoder       id={enc.get('id')!r} hash={enc.get('hash')!r}")
    print(f"  inputs        {json.dumps(s['input_hashes'], sort_keys=True)}")
    print(f"  params        {json.dumps(s['params'], sort_keys=True)}")
    print(f"  provenance    {json.dumps(s['provenance'], sort_keys=True)}")
    print(f"  checksums     {s['checksums']}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m safeset", description="safeset runtime tools")
    sub = parser.add_subparsers(dest="command", required=True)
    ins = sub.add_parser("inspect", help="summarize an artifact: bounds, resolution, tau, margins, dt, gamma, "
                                          "fraction inside, provenance")
    ins.add_argument("artifact", type=Path, help="safeset.zarr directory or .zip")
    ins.add_argument("--json", action="store_true", help="print the summary as JSON")
    ins.add_argument("--no-verify", action="store_true", help="skip the checksum check")
    args = parser.parse_args(argv)
    try:
        summary = summarize(args.artifact, verify=not args.no_verify)
    except ArtifactError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(summary, indent=2, sort_keys=True))
    else:
        _print_summary(summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
