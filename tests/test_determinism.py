"""Rebuilding from scratch gives the same artifacts: the sfm and splat stages run twice on the same demos.

Compared byte for byte: sfm's ``model/`` (COLMAP binary), ``points.ply``, ``alignment.json``, ``mask.png``;
splat's ``splat.ply`` and ``compare/`` images. ``metrics.json`` and ``training.csv`` are compared with their
timings left out (the only fields that may differ). Both builds run feature extraction and verification on
all cores (``sfm.num_threads = -1``, the default), where thread timing used to decide COLMAP's image ids.
The splat runs on the CPU backend: gsplat's CUDA backward is not bit-reproducible (see
:mod:`pipeline.splat.train`).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.demo_store import assign_seeded_splits, write_demo_store
from pipeline.sfm import MatchingOptions
from pipeline.sources.synthetic import SyntheticConfig, make_synthetic
from pipeline.splat.train import TrainConfig
from stages.sfm import SfmConfig
from stages.sfm import run as run_sfm
from stages.splat import SplatConfig
from stages.splat import run as run_splat

# Small enough to build twice in a test (48 images after the stationary ones are skipped).
SCENE = SyntheticConfig(n_demos=4, frames=16, width=96, height=96, supersample=2)
# The default's path: sequential + pose-prior pairs (it has more images than exhaustive matching takes).
SEQUENTIAL = MatchingOptions(exhaustive_max_images=20)
TIMINGS = {"wall_time_s", "train_time_s", "time_s"}
TINY_TRAIN = TrainConfig(iterations=30, densify_start=10, densify_every=10)
# 30 iterations: the same splat twice, not a good one.
NO_QUALITY_GATE = {"min_heldout_psnr": 0.0, "min_heldout_ssim": 0.0, "min_test_episode_psnr": 0.0}


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    ds = assign_seeded_splits(make_synthetic(SCENE, progress=False))
    return write_demo_store(ds, tmp_path_factory.mktemp("determinism") / "demos.zarr")


def _build(store: Path, root: Path) -> Path:
    sfm_dir = run_sfm(SfmConfig(demos=store, out_dir=root / "sfm", matching=SEQUENTIAL))
    run_splat(SplatConfig(demos=store, sfm_dir=sfm_dir, out_dir=root / "splat", init="sfm", backend="cpu",
                          heldout_every=4, init_max_points=1500, novel_views=2, compare_images=1, train=TINY_TRAIN,
                          **NO_QUALITY_GATE))
    return root


def _files(root: Path) -> list[Path]:
    return sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())


def _without_timings(path: Path) -> object:
    if path.suffix == ".json":
        return {k: v for k, v in json.loads(path.read_text()).items() if k not in TIMINGS}
    with open(path, newline="") as fh:
        return [{k: v for k, v in row.items() if k not in TIMINGS} for row in csv.DictReader(fh)]


def assert_same_artifacts(a: Path, b: Path) -> None:
    files = _files(a)
    assert files == _files(b)
    for rel in files:
        if rel.name in ("metrics.json", "training.csv"):
            assert _without_timings(a / rel) == _without_timings(b / rel), rel
        else:
            assert (a / rel).read_bytes() == (b / rel).read_bytes(), f"{rel} differs between the two builds"


@pytest.mark.slow
def test_rebuild_gives_identical_artifacts(store: Path, tmp_path: Path) -> None:
    a = _build(store, tmp_path / "a")
    b = _build(store, tmp_path / "b")
    assert json.loads((a / "sfm" / "alignment.json").read_text())["mode"] == "known_poses"  # the default path
    assert json.loads((a / "sfm" / "metrics.json").read_text())["matching_pairs"] < 48 * 47 // 2  # sequential
    for rel in ("sfm/model/images.bin", "sfm/model/points3D.bin", "sfm/points.ply", "splat/splat.ply"):
        assert (a / rel).stat().st_size > 0
    assert_same_artifacts(a, b)


@pytest.mark.slow
def test_incremental_rebuild_gives_identical_artifacts(store: Path, tmp_path: Path) -> None:
    """Incremental mapping (seeded, one mapper thread) and the robust Sim(3) alignment rerun identically
    (exhaustive matching here)."""
    a = run_sfm(SfmConfig(demos=store, out_dir=tmp_path / "a", mode="incremental"))
    b = run_sfm(SfmConfig(demos=store, out_dir=tmp_path / "b", mode="incremental"))
    assert json.loads((a / "alignment.json").read_text())["mode"] == "incremental"
    assert_same_artifacts(a, b)


def test_image_ids_follow_frame_order(tmp_path: Path) -> None:
    """Features extracted in any order are renumbered 1..N in frame order, keypoints and descriptors intact."""
    import pycolmap

    from pipeline.sfm import Frames, renumber_images, write_images

    rng = np.random.default_rng(0)
    n = 5
    # Smoothed noise: texture SIFT finds keypoints in at 64 px.
    img = rng.integers(0, 256, size=(n, 64, 64, 3)).astype(np.float64)
    img = ((img + np.roll(img, 1, 1) + np.roll(img, 1, 2) + np.roll(img, (1, 1), (1, 2))) / 4).astype(np.uint8)
    names = [f"ep/{t:05d}.png" for t in range(n)]
    frames = Frames(names, img, np.repeat(np.eye(4)[None], n, 0), np.zeros(n, int), np.arange(n))
    write_images(tmp_path / "images", frames)
    scratch = tmp_path / "scratch.db"
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads, ext.use_gpu = 1, False
    for part in (names[3:], names[:3]):  # the last frames first: ids as parallel extractors may leave them
        pycolmap.extract_features(scratch, tmp_path / "images", image_names=part,
                                  camera_mode=pycolmap.CameraMode.SINGLE, extraction_options=ext,
                                  device=pycolmap.Device.cpu)
    renumber_images(scratch, tmp_path / "database.db", names)
    src, dst = pycolmap.Database.open(scratch), pycolmap.Database.open(tmp_path / "database.db")
    try:
        old = {im.name: im.image_id for im in src.read_all_images()}
        assert [old[nm] for nm in names] == [3, 4, 5, 1, 2]
        new = {im.name: im.image_id for im in dst.read_all_images()}
        assert [new[nm] for nm in names] == list(range(1, n + 1))
        assert sorted(f.frame_id for f in dst.read_all_frames()) == list(range(1, n + 1))
        assert all(next(iter(f.image_ids)).id == f.frame_id for f in dst.read_all_frames())
        for nm in names:
            np.testing.assert_array_equal(dst.read_keypoints(new[nm]), src.read_keypoints(old[nm]))
            np.testing.assert_array_equal(dst.read_descriptors(new[nm]).data, src.read_descriptors(old[nm]).data)
        assert dst.num_keypoints() > 0
    finally:
        src.close()
        dst.close()
