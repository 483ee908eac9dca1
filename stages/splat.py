"""Stage `splat`: fit a Gaussian splat of the demo scene in the robot frame, with held-out and novel-pose checks.

Reads the demo store and the sfm stage's outputs (aligned points, camera mount, gripper mask), trains on
every frame of the `train` split's episodes (or `train` + `calib`, by `train_splits`) except every k-th
(held out), scores the held-out frames and the unseen `test` episodes (and `calib` ones when unseen), and
writes `artifacts/splat/splat.ply` (a
standard 3DGS PLY in the robot frame, training cameras in its header), `metrics.json`, the training
curve and side-by-side real-vs-render images. For the embedded synthetic default it also renders
*novel* poses (±10 cm, ±15° off the demo paths) with the ground-truth ray caster and reports their PSNR.
A quality gate (held-out frame PSNR and SSIM, test-episode PSNR) fails the stage, writing nothing, rather than
passing a splat that does not reproduce the demo frames to the embed and score stages.

Lenses: the splat is a pinhole model. When the demo store's camera distorts (`safeset.camera`: OpenCV
radial-tangential or fisheye), the training, held-out and unseen-episode frames (and depth, nearest) are resampled
into `pipeline.camera.undistorted_pinhole(camera)`, the pinhole the sfm stage reconstructed in (its mask.png is in
that pinhole already), the splat is trained with that K, and every PSNR/SSIM is measured on undistorted frames.
The splat records that pinhole (`K`, `width`, `height`, as for any training camera) and the recording's lens
(`undistorted_from`); renders for the policy's own, distorted, view go through `pipeline.camera.DistortingRenderer`.
"""

from __future__ import annotations

import csv
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
import torch
from tqdm import tqdm

from pipeline.alignment import FILE_NAME as ALIGNMENT_FILE
from pipeline.alignment import resolve_eef_from_cam
from pipeline.camera import undistort_images, undistorted_pinhole
from pipeline.demo_store import DemoDataset, DemoError, read_demo_store
from pipeline.io import atomic_folder, write_json
from pipeline.masks import MaskConfig, load_mask, resolve_mask, undistort_mask
from pipeline.splat.init import filter_points, points_from_depth, points_in_frusta, splat_from_points, voxel_dedup
from pipeline.splat.metrics import perturb_poses, psnr, side_by_side, ssim, to_uint8
from pipeline.splat.model import GaussianSplat, save_ply
from pipeline.splat.render import render, resolve_backend
from pipeline.splat.train import TrainConfig, Views, train
from safeset.camera import CameraModel
from safeset.errors import ConfigError, MissingInputError, SafesetInputError
from stages.common import main

log = logging.getLogger("safeset.splat")

Init = Literal["auto", "sfm", "depth", "random"]
Backend = Literal["auto", "cpu", "cuda"]
TrainSplits = Literal["train", "train+calib"]
INIT_PATHS: tuple[str, ...] = get_args(Init)
BACKENDS: tuple[str, ...] = get_args(Backend)
TRAIN_SPLITS: tuple[str, ...] = get_args(TrainSplits)


@dataclass
class SplatConfig:
    """Fit the Gaussian splat `artifacts/splat/splat.ply`."""

    demos: Path = Path("artifacts/demos.zarr")
    """The demo store."""
    sfm_dir: Path = Path("artifacts/sfm")
    """The sfm stage's outputs: points.ply (robot frame), alignment.json (eef_from_cam), mask.png."""
    out_dir: Path = Path("artifacts/splat")
    """Where splat.ply, metrics.json, training.csv and compare/ go."""
    init: Init = "auto"
    """Initial Gaussians: `sfm` points, back-projected dataset `depth`, `random` in the camera frusta, or
    `auto` (sfm when it has at least `min_sfm_points`, else depth when the dataset has it, else random)."""
    min_sfm_points: int = 500
    """`auto` uses the SfM points only when at least this many survive outlier filtering."""
    init_max_points: int = 20000
    """At most this many initial Gaussians."""
    init_voxel: float = 0.005
    """`depth`: one point per voxel of this size (metres) before subsampling."""
    init_frame_stride: int = 4
    """`depth`: back-project every n-th training frame."""
    init_pixel_stride: int = 4
    """`depth`: back-project every n-th pixel in each direction."""
    init_opacity: float = 0.1
    """Opacity of every initial Gaussian."""
    random_far: float = 1.0
    """`random`: points are drawn up to this camera depth (metres)."""
    sh_degree: int = 0
    """Spherical-harmonic degree of the colours (0 = view-independent; 1 for scenes with specularities)."""
    heldout_every: int = 8
    """Every k-th frame of each training episode is held out from training and scored (0 = none)."""
    train_splits: TrainSplits = "train"
    """Episodes to train on: the `train` split, or `train+calib` (then the RECOG calibration renders at calib
    poses are in-sample views of the splat). The `test` split is never trained on."""
    mask_from_sfm: bool = True
    """Use the sfm stage's mask.png when it exists; otherwise (or when False) `mask` decides."""
    mask: MaskConfig = field(default_factory=MaskConfig)
    """Gripper mask excluded from the loss when no sfm mask is used (auto-detected static pixels, a file, or none),
    in the recorded frames' pixels (resampled with them when the lens distorts)."""
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """RGB in [0, 1] behind the Gaussians (the synthetic renderer's misses are black)."""
    background_from_frames: bool = False
    """Use the median colour of the training frames' unmasked pixels as the background instead of `background`:
    for a scene whose backdrop is one plain colour with no texture for SfM to put points on (robosuite's white
    table), which the Gaussians would otherwise have to cover, drawing them away from the objects."""
    backend: Backend = "auto"
    """Rasterizer for training and evaluation: `cuda` (gsplat), `cpu` (pure PyTorch) or `auto`."""
    threads: int = 1
    """Torch CPU threads (0 = torch's default). One thread is as fast for 128 px images and far faster when
    other processes share the cores."""
    novel_views: int = 24
    """Synthetic default only: novel poses rendered with the ground-truth ray caster and scored."""
    novel_translation: float = 0.10
    """Novel poses: largest eef offset (metres) from a demo pose."""
    novel_rotation_deg: float = 15.0
    """Novel poses: largest eef rotation (degrees) from a demo pose."""
    novel_supersample: int = 2
    """Rays per pixel side of the ground-truth novel renders (the synthetic source's anti-aliasing)."""
    novel_seed: int = 0
    """Seed of the novel poses."""
    compare_images: int = 6
    """Side-by-side images written per kind (held-out, novel)."""
    seed: int = 0
    """Seed of the initialisation subsampling."""
    min_heldout_psnr: float = 20.0
    """Quality gate: fail, writing nothing, when the held-out frames' PSNR (dB) is below this (0 = off; not
    checked when heldout_every = 0)."""
    min_heldout_ssim: float = 0.6
    """Quality gate: fail when the held-out frames' SSIM is below this (0 = off; not checked when
    heldout_every = 0)."""
    min_test_episode_psnr: float = 18.0
    """Quality gate: fail when the PSNR (dB) of the test episodes (never trained on: the poses embed reports
    at) is below this (0 = off)."""
    train: TrainConfig = field(default_factory=TrainConfig)
    """Optimisation options."""

    def __post_init__(self) -> None:
        if self.init not in INIT_PATHS:
            raise ConfigError(f"splat.init must be one of {list(INIT_PATHS)}, got {self.init!r}")
        if self.backend not in BACKENDS:
            raise ConfigError(f"splat.backend must be one of {list(BACKENDS)}, got {self.backend!r}")
        if self.sh_degree not in (0, 1):
            raise ConfigError(f"splat.sh_degree must be 0 or 1, got {self.sh_degree}")
        if self.train_splits not in TRAIN_SPLITS:
            raise ConfigError(f"splat.train_splits must be one of {list(TRAIN_SPLITS)}, got {self.train_splits!r}")
        if self.heldout_every == 1 or self.heldout_every < 0:
            raise ConfigError(f"splat.heldout_every must be 0 (none) or >= 2, got {self.heldout_every}")
        for name in ("init_max_points", "init_frame_stride", "init_pixel_stride"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"splat.{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 < self.init_opacity < 1.0:
            raise ConfigError(f"splat.init_opacity must be in (0, 1), got {self.init_opacity}")
        if len(self.background) != 3 or not all(0.0 <= c <= 1.0 for c in self.background):
            raise ConfigError(f"splat.background must be 3 values in [0, 1], got {self.background}")
        if self.threads < 0:
            raise ConfigError(f"splat.threads must be >= 0, got {self.threads}")
        for name in ("min_heldout_psnr", "min_test_episode_psnr"):
            if getattr(self, name) < 0:
                raise ConfigError(f"splat.{name} must be >= 0 dB (0 = off), got {getattr(self, name)}")
        if not 0.0 <= self.min_heldout_ssim <= 1.0:
            raise ConfigError(f"splat.min_heldout_ssim must be in [0, 1] (0 = off), got {self.min_heldout_ssim}")
        self.demos, self.sfm_dir, self.out_dir = Path(self.demos), Path(self.sfm_dir), Path(self.out_dir)


class SplatQualityError(SafesetInputError):
    """The trained splat does not reproduce the demo frames well enough to pass on; the message says what to try."""


def quality_gate(metrics: dict[str, Any], cfg: SplatConfig) -> None:
    """Raise :class:`SplatQualityError` with the measured numbers when the splat is below the config's gates.

    ``metrics`` is the stage's metrics.json content (``heldout_psnr`` / ``heldout_ssim`` are None when
    heldout_every = 0: then only the test episodes are checked). A threshold of 0 turns its check off.
    """
    checks = [("held-out frame PSNR", metrics.get("heldout_psnr"), "min_heldout_psnr", " dB"),
              ("held-out frame SSIM", metrics.get("heldout_ssim"), "min_heldout_ssim", ""),
              ("test-episode PSNR", metrics.get("test_episode_psnr"), "min_test_episode_psnr", " dB")]
    failed = [f"{what} {value:g}{unit} < splat.{name} = {getattr(cfg, name):g}{unit}"
              for what, value, name, unit in checks
              if value is not None and getattr(cfg, name) > 0 and value < getattr(cfg, name)]
    if not failed:
        return
    heldout_ok = not any(f.startswith("held-out") for f in failed) and metrics.get("heldout_psnr") is not None
    hint = ("the held-out frames of the training episodes fit but whole unseen episodes do not (the splat only "
            "learned the training paths): more and more varied demos, or train_splits=train+calib; "
            if heldout_ok else "")
    raise SplatQualityError(
        f"quality gate: {'; '.join(failed)} (held-out SSIM {metrics.get('heldout_ssim')}, test-episode PSNR "
        f"{metrics.get('test_episode_psnr')} dB, SSIM {metrics.get('test_episode_ssim')}; {metrics.get('gaussians')} "
        f"Gaussians after {metrics.get('iterations')} iterations from init '{metrics.get('init')}', camera mount "
        f"from {metrics.get('eef_from_cam_source')}). Renders this far from the frames make RECOG compare the "
        f"encoder's view with garbage. Try: {hint}more splat.train.iterations; a better initialisation (init=sfm "
        "with a good sfm stage: check artifacts/sfm/metrics.json registration_rate and alignment_rmse_m; "
        "init=depth when the demos have depth); check the camera mount eef_from_cam (a wrong one blurs every "
        "view); a gripper mask (sfm mask.png or splat.mask) so the moving fingers are not fitted; higher-resolution "
        "demo images. Nothing was written (the previous output is kept); set the gate to 0 to write this splat "
        "and its compare/ images for inspection")


@dataclass
class _Frames:
    images: np.ndarray  # [F, H, W, 3] uint8
    world_from_cam: np.ndarray  # [F, 4, 4]
    world_from_eef: np.ndarray  # [F, 4, 4]
    depth: np.ndarray | None  # [F, H, W]
    names: list[str]  # "episode:t"


def _frames(ds: DemoDataset, episodes: list[str], eef_from_cam: np.ndarray, keep: Any,
            pinhole: CameraModel | None = None) -> _Frames:
    """Frames of ``episodes`` whose index t satisfies ``keep(t)``, resampled into ``pinhole`` (images bilinear,
    depth nearest) when given and ``ds.camera`` distorts."""
    imgs, w2e, deps, names = [], [], [], []
    has_depth = all(ds.episode(n).depth is not None for n in episodes)
    for name in episodes:
        ep = ds.episode(name)
        idx = [t for t in range(ep.length) if keep(t)]
        imgs.append(np.asarray(ep.images)[idx])
        w2e.append(ep.world_from_eef[idx])
        if has_depth:
            deps.append(np.asarray(ep.depth)[idx])
        names += [f"{name}:{t}" for t in idx]
    world_from_eef = np.concatenate(w2e) if w2e else np.zeros((0, 4, 4))
    H, W = ds.image_size[1], ds.image_size[0]
    images = np.concatenate(imgs) if imgs else np.zeros((0, H, W, 3), np.uint8)
    depth = np.concatenate(deps) if has_depth and deps else None
    camera = ds.camera
    if pinhole is not None and not camera.is_pinhole:
        images = undistort_images(images, camera, pinhole)
        depth = None if depth is None else undistort_images(depth, camera, pinhole, nearest=True)
    return _Frames(images=images, world_from_cam=world_from_eef @ eef_from_cam, world_from_eef=world_from_eef,
                   depth=depth, names=names)


def _mask(cfg: SplatConfig, ds: DemoDataset, images: np.ndarray, pinhole: CameraModel) -> tuple[np.ndarray, str]:
    """The loss mask in ``pinhole``'s pixels: the sfm stage's (already there), else ``cfg.mask`` on the recorded
    ``images`` [N, H, W, 3], resampled."""
    path = cfg.sfm_dir / "mask.png"
    if cfg.mask_from_sfm and path.is_file():
        return load_mask(path, pinhole.size), "sfm"
    mask = resolve_mask(cfg.mask, images, ds.image_size)
    return (mask if ds.camera.is_pinhole else undistort_mask(mask, ds.camera, pinhole)), cfg.mask.source


def _read_points(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    pcd = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(pcd.points, np.float64)
    cols = np.asarray(pcd.colors, np.float64) if pcd.has_colors() else np.full_like(pts, 0.5)
    return pts, cols


def _initial_points(cfg: SplatConfig, frames: _Frames, K: np.ndarray, W: int, H: int, exclude: np.ndarray,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, str, dict[str, int]]:
    """Points and colours to start from, the path that ran, and counts for the metrics (``frames`` in the pinhole
    ``K``, ``W`` x ``H``)."""
    info: dict[str, int] = {}
    order = ["sfm", "depth", "random"] if cfg.init == "auto" else [cfg.init]
    for path in order:
        if path == "sfm":
            ply = cfg.sfm_dir / "points.ply"
            if not ply.is_file():
                if cfg.init == "sfm":
                    raise MissingInputError(f"splat.init='sfm' but '{ply}' does not exist (run `dvc repro sfm`)")
                continue
            pts, cols = _read_points(ply)
            info["sfm_points"] = len(pts)
            pts, cols = filter_points(pts, cols, frames.world_from_cam, K, W, H)
            info["sfm_points_kept"] = len(pts)
            if len(pts) >= max(cfg.min_sfm_points if cfg.init == "auto" else 4, 4):
                pts, cols = voxel_dedup(pts, cols, 0.0, cfg.init_max_points, rng)
                return pts, cols, "sfm", info
            if cfg.init == "sfm":
                raise SafesetInputError(f"splat.init='sfm' but only {len(pts)} SfM points survive filtering in '{ply}'")
            log.warning("only %d SfM points after filtering (< %d): falling back", len(pts), cfg.min_sfm_points)
        elif path == "depth":
            if frames.depth is None:
                if cfg.init == "depth":
                    raise DemoError("splat.init='depth' but the demo store has no depth", file=cfg.demos, key="depth")
                continue
            s = slice(None, None, cfg.init_frame_stride)
            pts, cols = points_from_depth(frames.images[s], frames.depth[s], frames.world_from_cam[s], K,
                                          exclude=exclude, pixel_stride=cfg.init_pixel_stride)
            info["depth_points"] = len(pts)
            pts, cols = voxel_dedup(pts, cols, cfg.init_voxel, cfg.init_max_points, rng)
            if len(pts) >= 4:
                return pts, cols, "depth", info
        else:
            pts, cols = points_in_frusta(frames.world_from_cam, K, W, H, cfg.init_max_points, 0.05,
                                         cfg.random_far, rng)
            return pts, cols, "random", info
    raise AssertionError("unreachable: random always succeeds")


def _render_all(splat: GaussianSplat, world_from_cam: np.ndarray, K: np.ndarray, W: int, H: int, backend: str,
                desc: str, batch: int = 8) -> torch.Tensor:
    out = []
    with torch.no_grad():
        for i in tqdm(range(0, len(world_from_cam), batch), desc=desc, leave=False, mininterval=2.0):
            out.append(render(splat, world_from_cam[i:i + batch], K, W, H, backend=backend).rgb.cpu())
    return torch.cat(out) if out else torch.zeros(0, H, W, 3)


def _write_png(path: Path, image: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(image).save(path, format="PNG")


def _diff(a: torch.Tensor, b: torch.Tensor, exclude: np.ndarray | None = None) -> np.ndarray:
    """|a - b| x 4 as a uint8 image for the side-by-side plots; excluded (masked) pixels are mid grey."""
    d = to_uint8(((a - b).abs() * 4).clamp(0, 1))
    if exclude is not None:
        d[exclude] = 128
    return d


def run(cfg: SplatConfig) -> Path:
    """Initialise, train and evaluate the splat; write splat.ply, metrics, training curve and comparisons.

    Returns the output folder `out_dir` (the splat is `out_dir/splat.ply`), written all at once
    (:func:`pipeline.io.atomic_folder`): a failed run keeps the old one.
    """
    threads = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    try:
        return _run(cfg)
    finally:
        torch.set_num_threads(threads)


def _run(cfg: SplatConfig) -> Path:
    t_start = time.perf_counter()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    backend = resolve_backend(cfg.backend)
    ds = read_demo_store(cfg.demos)
    camera = ds.camera
    pinhole = undistorted_pinhole(camera)  # the camera itself when it does not distort
    W, H = pinhole.size
    K = np.asarray(pinhole.K, np.float64)
    mount = resolve_eef_from_cam(cfg.sfm_dir / ALIGNMENT_FILE, ds.eef_from_cam, demos=cfg.demos)
    eef_from_cam, mount_source = mount.eef_from_cam, mount.source

    episodes = list(ds.train) + (list(ds.calib) if cfg.train_splits == "train+calib" else [])
    if not episodes:
        raise DemoError("no training episodes", file=cfg.demos, key="train")
    k = cfg.heldout_every
    train_frames = _frames(ds, episodes, eef_from_cam, lambda t: k == 0 or t % k != k // 2, pinhole)
    held_frames = _frames(ds, episodes, eef_from_cam, lambda t: k != 0 and t % k == k // 2, pinhole)
    if len(train_frames.names) == 0:
        raise DemoError(f"no training frames with heldout_every={k}", file=cfg.demos)
    all_images = np.concatenate([np.asarray(ds.episode(n).images) for n in [e.name for e in ds.episodes]])
    exclude, mask_source = _mask(cfg, ds, all_images, pinhole)
    log.info("%d training frames, %d held out; mask: %s (%d px); camera mount from %s; camera %s%s",
             len(train_frames.names), len(held_frames.names), mask_source, int(exclude.sum()), mount_source,
             camera.model, "" if camera.is_pinhole else f", trained on frames undistorted into the pinhole fx "
             f"{K[0, 0]:.2f} fy {K[1, 1]:.2f} cx {K[0, 2]:.2f} cy {K[1, 2]:.2f}")

    pts, cols, init_path, init_info = _initial_points(cfg, train_frames, K, W, H, exclude, rng)
    init = splat_from_points(pts, cols, cfg.sh_degree, opacity=cfg.init_opacity)
    log.info("init '%s': %d Gaussians", init_path, init.num_gaussians)

    views = Views(images=torch.from_numpy(train_frames.images).float() / 255.0,
                  world_from_cam=torch.from_numpy(train_frames.world_from_cam).float(),
                  K=torch.from_numpy(K).float(), exclude=torch.from_numpy(exclude) if exclude.any() else None)
    if cfg.background_from_frames:
        pixels = train_frames.images[:, ~exclude] if exclude.any() else train_frames.images.reshape(-1, 3)
        bg = tuple(float(c) for c in np.median(pixels.reshape(-1, 3), axis=0) / 255.0)
        log.info("background from the training frames' median colour: %.3f %.3f %.3f", *bg)
    else:
        bg = tuple(float(c) for c in cfg.background)
    background = torch.tensor(bg, dtype=torch.float32)
    t_train = time.perf_counter()
    splat, history = train(init, views, cfg.train, progress=True, backend=backend, background=background)
    train_time = time.perf_counter() - t_train

    c2w = train_frames.world_from_cam
    splat.camera_centers = torch.from_numpy(c2w[:, :3, 3]).float()
    splat.camera_axes = torch.from_numpy(c2w[:, :3, 2]).float()
    splat.meta = {"eef_from_cam": eef_from_cam, "eef_from_cam_source": mount_source, "K": K, "width": W,
                  "height": H, "background": list(bg), "init": init_path,
                  "source": ds.source.get("kind", "")}
    if not camera.is_pinhole:  # K above is the undistorted pinhole of this lens (a pinhole's splat records none)
        splat.meta["undistorted_from"] = camera.to_dict()

    # Held-out frames of the training episodes (masked like the loss).
    keep = torch.from_numpy(~exclude)
    metrics: dict[str, Any] = {"heldout_psnr": None, "heldout_ssim": None, "test_episode_psnr": None,
                               "test_episode_ssim": None, "calib_episode_psnr": None, "novel_psnr": None,
                               "novel_ssim": None}
    compares: dict[str, np.ndarray] = {}
    if held_frames.names:
        gt = torch.from_numpy(held_frames.images).float() / 255.0
        out = _render_all(splat, held_frames.world_from_cam, K, W, H, backend, "held-out renders")
        metrics["heldout_psnr"] = round(psnr(out, gt, keep), 3)
        metrics["heldout_ssim"] = round(ssim(out, gt, keep), 4)
        pick = np.linspace(0, len(gt) - 1, min(cfg.compare_images, len(gt))).round().astype(int)
        for j, i in enumerate(pick):
            compares[f"heldout_{j:02d}.png"] = side_by_side(held_frames.images[i], to_uint8(out[i]),
                                                             _diff(out[i], gt[i], exclude))
    # Whole episodes the splat never saw (every 4th frame): test always, calib unless trained on.
    unseen = {"test": ds.test} if cfg.train_splits == "train+calib" else {"test": ds.test, "calib": ds.calib}
    for split, names in unseen.items():
        ep_frames = _frames(ds, list(names), eef_from_cam, lambda t: t % 4 == 0, pinhole)
        gt = torch.from_numpy(ep_frames.images).float() / 255.0
        out = _render_all(splat, ep_frames.world_from_cam, K, W, H, backend, f"{split} episode renders")
        metrics[f"{split}_episode_psnr"] = round(psnr(out, gt, keep), 3)
        if split == "test":
            metrics["test_episode_ssim"] = round(ssim(out, gt, keep), 4)

    # Novel poses off the demo paths, against the ground-truth ray caster (synthetic default only).
    if ds.source.get("kind") == "synthetic" and cfg.novel_views > 0:
        from pipeline.synthetic import SceneConfig, TabletopScene

        scene = TabletopScene(SceneConfig.from_dict(ds.extra["synthetic"]["scene"]))
        w2e = perturb_poses(train_frames.world_from_eef, cfg.novel_views, cfg.novel_translation,
                            cfg.novel_rotation_deg, np.random.default_rng(cfg.novel_seed))
        novel = w2e @ eef_from_cam
        gt_u8 = scene.render(novel, K, W, H, supersample=cfg.novel_supersample).rgb
        gt = torch.from_numpy(gt_u8).float() / 255.0
        out = _render_all(splat, novel, K, W, H, backend, "novel renders")
        metrics["novel_psnr"] = round(psnr(out, gt), 3)
        metrics["novel_ssim"] = round(ssim(out, gt), 4)
        for j in range(min(cfg.compare_images, len(gt))):
            compares[f"novel_{j:02d}.png"] = side_by_side(gt_u8[j], to_uint8(out[j]), _diff(out[j], gt[j]))

    metrics.update({
        "gaussians": splat.num_gaussians,
        "iterations": cfg.train.iterations,
        "train_time_s": round(train_time, 2),
        "wall_time_s": round(time.perf_counter() - t_start, 2),
        "init": init_path,
        "init_gaussians": init.num_gaussians,
        **{f"init_{k}": v for k, v in init_info.items()},
        "train_splits": cfg.train_splits,
        "train_episodes": len(episodes),
        "train_frames": len(train_frames.names),
        "heldout_frames": len(held_frames.names),
        "mask_source": mask_source,
        "mask_pixels": int(exclude.sum()),
        "background": [round(c, 4) for c in bg],
        "eef_from_cam_source": mount_source,
        "camera_model": camera.model,
        "undistorted": not camera.is_pinhole,
        "train_camera": {"model": pinhole.model, "fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]),
                         "cy": float(K[1, 2]), "width": W, "height": H},
        "backend": backend,
        "threads": torch.get_num_threads(),
        "final_loss": round(history[-1]["loss"], 5) if history else None,
    })
    quality_gate(metrics, cfg)  # before anything is written: a failing splat keeps the previous output
    # The whole folder at once (a failed run keeps the old one); metrics.json last, with the wall time.
    with atomic_folder(cfg.out_dir) as out_dir:
        _save_outputs(out_dir, splat, compares, history)
        metrics["wall_time_s"] = round(time.perf_counter() - t_start, 2)
        write_json(out_dir / "metrics.json", metrics)
    log.info("splat: %d Gaussians, held-out frame PSNR %s dB, test episode PSNR %s dB, novel PSNR %s dB, %.0f s "
             "training", splat.num_gaussians, metrics["heldout_psnr"], metrics["test_episode_psnr"],
             metrics["novel_psnr"], train_time)
    return cfg.out_dir


def _save_outputs(out_dir: Path, splat: GaussianSplat, compares: dict[str, np.ndarray], history: list[dict]) -> None:
    """splat.ply, the comparison images and the training curve into ``out_dir``."""
    save_ply(splat, out_dir / "splat.ply")
    (out_dir / "compare").mkdir()
    for name, image in compares.items():
        _write_png(out_dir / "compare" / name, image)
    with open(out_dir / "training.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=["iteration", "loss", "gaussians", "time_s"])
        writer.writeheader()
        writer.writerows(history)


if __name__ == "__main__":
    main(run, SplatConfig, "splat", __doc__.splitlines()[0])
