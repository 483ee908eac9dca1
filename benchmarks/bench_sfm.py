"""SfM speed: sequential vs exhaustive matching, and known-pose triangulation vs incremental mapping.

All four run on the same frames in the same run (features are extracted once and copied), so the ratios
compare like with like. Exhaustive matching grows as N^2, so the default takes a subset of the demo store.

    python benchmarks/bench_sfm.py                                  # 4 episodes, every 2nd frame
    python benchmarks/bench_sfm.py --episodes 12 --stride 4 --demos artifacts/demos.zarr

Needs the demo store (`python -m stages.demos`).
"""

from __future__ import annotations

import argparse
import logging
import shutil
import tempfile
import time
from pathlib import Path

from pipeline.demo_store import read_demo_store
from pipeline.masks import MaskConfig, resolve_mask
from pipeline.sfm import (
    FeatureOptions,
    MapperOptions,
    MatchingOptions,
    collect_frames,
    drop_stationary,
    extract_features,
    incremental_reconstruction,
    known_pose_reconstruction,
    match,
    write_images,
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demos", type=Path, default=Path("artifacts/demos.zarr"))
    ap.add_argument("--episodes", type=int, default=4, help="first N episodes")
    ap.add_argument("--stride", type=int, default=2, help="every k-th frame")
    ap.add_argument("--threads", type=int, default=-1, help="extraction/matching threads")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)

    ds = read_demo_store(args.demos)
    if ds.eef_from_cam is None:
        raise SystemExit("the demo store has no eef_from_cam: known-pose triangulation needs one")
    frames = collect_frames(ds.episodes[: args.episodes], args.stride)
    mask = resolve_mask(MaskConfig(), frames.images, ds.image_size)
    frames, _ = drop_stationary(frames, 0.002, 0.5)  # as the stage does
    feats, mapper = FeatureOptions(), MapperOptions()
    world_from_cam = frames.world_from_eef @ ds.eef_from_cam
    n = len(frames)
    print(f"{n} frames ({args.episodes} episodes, stride {args.stride}), {ds.image_size[0]}x{ds.image_size[1]} px, "
          f"upscale {feats.upscale}")

    with tempfile.TemporaryDirectory(prefix="bench-sfm-") as tmp:
        work = Path(tmp)
        mask_path = write_images(work / "images", frames, feats.upscale, mask, work / "masks")
        t = time.perf_counter()
        extract_features(work / "features.db", work / "images", frames, ds.K, feats, mask_path, args.threads)
        t_feat = time.perf_counter() - t

        timings, pairs = {}, {}
        for method in ("sequential", "exhaustive"):
            db = work / f"{method}.db"
            shutil.copy(work / "features.db", db)
            t = time.perf_counter()
            stats = match(db, frames, MatchingOptions(method=method), world_from_cam, work, args.threads)
            timings[method] = time.perf_counter() - t
            pairs[method] = (stats.pairs, stats.verified_pairs)

        # Both reconstructions start from the same (sequential) matches.
        db = work / "sequential.db"
        poses = dict(zip(frames.names, world_from_cam, strict=True))
        t = time.perf_counter()
        known = known_pose_reconstruction(db, work / "images", work / "known", poses, mapper, 0, feats.upscale)
        timings["known_poses"] = time.perf_counter() - t
        t = time.perf_counter()
        inc, _ = incremental_reconstruction(db, work / "images", work / "incremental", mapper, 0, feats.upscale)
        timings["incremental"] = time.perf_counter() - t

    print(f"feature extraction        {t_feat:8.2f} s")
    for method in ("sequential", "exhaustive"):
        print(f"{method:<12} matching    {timings[method]:8.2f} s  {pairs[method][0]:6d} pairs "
              f"({pairs[method][1]} verified)")
    print(f"known-pose triangulation  {timings['known_poses']:8.2f} s  {known.num_points3D():6d} points, "
          f"{known.num_reg_images()} images")
    print(f"incremental mapping       {timings['incremental']:8.2f} s  {inc.num_points3D():6d} points, "
          f"{inc.num_reg_images()}/{n} registered")
    print(f"ratio exhaustive / sequential matching:       {timings['exhaustive'] / timings['sequential']:6.2f}x "
          f"(pairs {pairs['exhaustive'][0] / max(pairs['sequential'][0], 1):.2f}x)")
    print(f"ratio incremental / known-pose triangulation: {timings['incremental'] / timings['known_poses']:6.2f}x")
    print(f"end to end (features + sequential + ...): known poses {t_feat + timings['sequential'] + timings['known_poses']:.1f} s, "
          f"incremental {t_feat + timings['sequential'] + timings['incremental']:.1f} s")


if __name__ == "__main__":
    main()
