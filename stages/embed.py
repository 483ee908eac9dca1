"""Stage `embed`: embedding statistics of the demo views under the policy's frozen encoder, and calibrated RECOG.

Embeds every demo frame and a render at every demo pose with the encoder the `policy` stage names
(`artifacts/policy/model/encoder.json`). The three splits of the demo store have one job each (DESIGN.md
correction 9): the mean and Ledoit-Wolf shrunk precision come from the `train` episodes' real frames;
RECOG is calibrated on renders at the `calib` episodes' poses (so the rendering gap does not make every
candidate view "unrecognizable"); every reported number is measured on the `test` episodes: the gap,
and the AUROC of D^2 between renders at test poses and renders one and two lattice steps away (the
score stage's `lattice_pos_step` / `lattice_rot_step_deg`) and at far poses (>= 30 deg / 15 cm from
every demo pose). Renders come from the splat
(`artifacts/splat/splat.ply`) when it exists, else (synthetic demos only) from the ground-truth scene, through
the demo store's camera model (a fisheye's renders are a fisheye's, as its frames are).
Writes `artifacts/embed/recog.npz` (see `pipeline.recog.load_recog`), `embeddings.npz`, `metrics.json`
and `d2_hist.png`. A quality gate (the rendering gap and `auroc_far_in_view`) fails the stage, writing nothing,
rather than calibrating RECOG on renders the encoder does not recognise or on an encoder that does not separate views.
The far views the gate counts are those that see the goal: where it does not project into the image FOV is zero,
so h < 0 whatever RECOG says (`auroc_far` over every far view is reported beside it).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.alignment import resolve_eef_from_cam
from pipeline.io import atomic_folder, outside_input, write_json
from pipeline.masks import load_mask
from pipeline.recog import METHODS, Method
from safeset import geometry
from safeset.errors import ConfigError, MissingInputError, SafesetInputError
from stages.common import main

log = logging.getLogger("safeset.embed")


@dataclass
class EmbedConfig:
    """Embedding statistics and calibrated RECOG into `artifacts/embed/`."""

    demos: Path = Path("artifacts/demos.zarr")
    """The demo store."""
    policy: Path = Path("artifacts/policy/model")
    """The policy stage's checkpoint folder; its encoder.json names the encoder to freeze."""
    splat: Path = Path("artifacts/splat/splat.ply")
    """The Gaussian splat (used whenever it exists and `renderer` is auto or splat)."""
    alignment: Path = Path("artifacts/sfm/alignment.json")
    """The sfm stage's alignment; its `eef_from_cam` is used when present, else the demo store's."""
    out_dir: Path = Path("artifacts/embed")
    """Where recog.npz, embeddings.npz, metrics.json and d2_hist.png go."""
    tap: Literal["feature", "pooled"] = "feature"
    """`feature`: the policy's own image feature (what it sees); `pooled`: the 512-d pooled backbone feature
    (the paper's choice)."""
    renderer: Literal["auto", "splat", "ground_truth"] = "auto"
    """auto: the splat if it exists, else the synthetic scene's ground truth (synthetic demos only)."""
    method: Method = "loglogistic"
    """D^2 -> RECOG map: log-logistic survival anchored at `anchor_quantile`, a scaled chi-square p-value,
    or the paper's exp(-D^2/2) (underflows for 64-d and larger embeddings; kept for comparison)."""
    anchor_quantile: float = 0.95
    """loglogistic: the quantile of the calib renders' D^2 that scores 0.5."""
    composite_static: bool = True
    """Paste the pixels that are static in every demo frame (the wrist camera's gripper) into renders, which
    lack them; the score stage gets the same via `Recog.load_encoder()`."""
    static_std_max: float = 3.0
    """A pixel is static if its std over the training frames (0-255 units, every channel) is at most this."""
    static_mask_file: str = "inputs/none"
    """A PNG of the image size, white = the robot's own pixels (in the recorded frames' pixels), pasted into renders
    instead of the detected static pixels: for grippers that open and close, which no static-pixel test finds, e.g.
    the ``<demos>.mask.png`` that ``python -m stages.robosuite_demos`` writes (the same file as `sfm.mask.path`).
    The pasted colour is the training frames' per-pixel median (the gripper as it looks in most frames).
    `inputs/none`: detect them (`static_std_max`)."""
    render_stride: int = 1
    """Render every k-th demo frame (k = 1: all of them)."""
    n_perturbed: int = 200
    """Views at far poses for the `auroc_far` check (half rotated, half moved, seeded at test poses)."""
    perturb_rotation_deg: tuple[float, float] = (30.0, 60.0)
    """Range of the rotation perturbation; a view must also be this far (lower bound) in rotation, or
    `perturb_translation_m` in position, from every demo pose."""
    perturb_translation_m: tuple[float, float] = (0.15, 0.25)
    """Range of the translation perturbation."""
    n_step_views: int = 200
    """Views one lattice step from a test pose, and as many two steps away, for `auroc_1step` / `auroc_2step`
    (half moved along a position axis, half turned about a rotation axis of the grid)."""
    lattice_pos_step: float = 0.05
    """One lattice step in position (m); the score stage's `score.lattice.pos_step`."""
    lattice_rot_step_deg: float = 15.0
    """One lattice step in rotation (degrees); the score stage's `score.lattice.rot_step_deg`."""
    gt_supersample: int = 1
    """Rays per pixel side of the ground-truth renderer."""
    batch_size: int = 64
    """Images per encoder forward pass."""
    seed: int = 0
    """Seed of the perturbations."""
    threads: int = 1
    """torch CPU threads (0: torch's default); one is fastest when other processes share the cores."""
    min_auroc_far: float = 0.75
    """Quality gate: fail, writing nothing, when `auroc_far_in_view` (test renders vs the far views whose goal
    projects into the image; 0.5 = chance) is below this (0 = off). Views that do not see the goal have FOV = 0,
    so RECOG does not decide them."""
    max_rendering_gap: float = 3.0
    """Quality gate: fail when `rendering_gap` (median D^2 of the test renders / of the real test frames at the
    same poses) is above this (0 = off)."""

    def __post_init__(self) -> None:
        for name in ("demos", "policy", "splat", "alignment", "out_dir"):
            setattr(self, name, Path(getattr(self, name)))
        if not 0.0 < self.anchor_quantile < 1.0:
            raise ConfigError(f"embed.anchor_quantile must be in (0, 1), got {self.anchor_quantile}")
        if self.threads < 0:
            raise ConfigError(f"embed.threads must be >= 0, got {self.threads}")
        for name in ("render_stride", "batch_size", "gt_supersample"):
            if getattr(self, name) < 1:
                raise ConfigError(f"embed.{name} must be >= 1, got {getattr(self, name)}")
        if self.n_perturbed < 2:
            raise ConfigError(f"embed.n_perturbed must be >= 2, got {self.n_perturbed}")
        if self.n_step_views < 2:
            raise ConfigError(f"embed.n_step_views must be >= 2, got {self.n_step_views}")
        for name in ("lattice_pos_step", "lattice_rot_step_deg"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"embed.{name} must be positive, got {getattr(self, name)}")
        for name in ("perturb_rotation_deg", "perturb_translation_m"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ConfigError(f"embed.{name} must be (low, high) with 0 < low <= high, got {(lo, hi)}")
        if self.method not in METHODS:
            raise ConfigError(f"embed.method must be one of {list(METHODS)}, got {self.method!r}")
        if not 0.0 <= self.min_auroc_far <= 1.0:
            raise ConfigError(f"embed.min_auroc_far must be in [0, 1] (0 = off), got {self.min_auroc_far}")
        if self.max_rendering_gap < 0:
            raise ConfigError(f"embed.max_rendering_gap must be >= 0 (0 = off), got {self.max_rendering_gap}")
        if outside_input(self.static_mask_file) is not None and not self.composite_static:
            raise ConfigError(f"embed.static_mask_file {self.static_mask_file} is given but composite_static is false")


class EmbedQualityError(SafesetInputError):
    """The renders or the encoder are not good enough to calibrate RECOG on; the message says what to try."""


def quality_gate(metrics: dict, cfg: EmbedConfig) -> None:
    """Raise :class:`EmbedQualityError` with the measured numbers when ``metrics`` (the stage's metrics.json
    content) fails a gate of ``cfg``; a threshold of 0 turns its check off."""
    failed, tries = [], []
    med, renderer = metrics["d2_median"], metrics["renderer"]
    gap = metrics["rendering_gap"]
    if cfg.max_rendering_gap > 0 and gap > cfg.max_rendering_gap:
        failed.append(f"rendering gap x{gap:g} > embed.max_rendering_gap = {cfg.max_rendering_gap:g} (median D^2 "
                      f"{med['test_render']:g} of the test {renderer} renders against {med['test_real']:g} of the "
                      "real test frames at the same poses: the encoder does not recognise the renders)")
        tries.append("a better splat (artifacts/splat/metrics.json: test_episode_psnr, heldout_psnr; more "
                     "splat.train.iterations, a better SfM init, a gripper mask), the right camera mount "
                     "(eef_from_cam), embed.composite_static=true when the gripper is in view")
    auc = metrics["auroc_far_in_view"]
    if cfg.min_auroc_far > 0 and auc is not None and auc < cfg.min_auroc_far:
        failed.append(f"auroc_far_in_view {auc:g} < embed.min_auroc_far = {cfg.min_auroc_far:g} (0.5 = chance; "
                      f"median D^2 {med['test_render']:g} of the test renders vs {med['far_in_view']:g} of the "
                      f"{metrics['far_in_view']} views >= {cfg.perturb_rotation_deg[0]:g} deg / "
                      f"{cfg.perturb_translation_m[0]:g} m from every demo pose that see the goal: RECOG does not "
                      "tell demo views from far ones, so the safe set would not end near the demos)")
        tries.append("more and more varied demos, a policy encoder trained longer (policy.train), embed.tap=pooled, "
                     "and a better splat if the renders are poor")
    if failed:
        raise EmbedQualityError(f"quality gate: {'; '.join(failed)}. Try: {'; '.join(tries)}. Nothing was written "
                                "(the previous output is kept); set the gate to 0 to write these statistics for "
                                "inspection")


def load_encoder_for(cfg: EmbedConfig):
    """The frozen encoder the policy stage names, with this stage's tap; checks the recorded hash."""
    from pipeline.encoders import EncoderSpec, load_encoder

    pointer_file = cfg.policy / "encoder.json"
    if not pointer_file.is_file():
        raise MissingInputError(f"{pointer_file} is missing: run `dvc repro policy`")
    pointer = json.loads(pointer_file.read_text())
    spec = EncoderSpec.from_dict({**pointer["spec"], "tap": cfg.tap})
    encoder = load_encoder(spec)
    if pointer.get("weights_hash") and encoder.weights_hash != pointer["weights_hash"]:
        raise SafesetInputError(f"file '{pointer_file}': the checkpoint's weights changed since the policy stage "
                                f"recorded them (sha256 {encoder.weights_hash[:12]} != "
                                f"{pointer['weights_hash'][:12]})")
    return encoder


def make_renderer(cfg: EmbedConfig, ds):
    """(renderer, name): the splat when it exists, else the synthetic ground truth; either draws the demo
    store's camera ``ds.camera``, through its lens when it is not a pinhole: the ground truth's ray caster casts
    the lens's own rays; the splat renders a wider pinhole view that
    :class:`pipeline.camera.DistortingRenderer` resamples through the lens."""
    use_splat = cfg.renderer == "splat" or (cfg.renderer == "auto" and cfg.splat.exists())
    camera = ds.camera
    if use_splat:
        if not cfg.splat.exists():
            raise MissingInputError(f"embed.renderer is splat but {cfg.splat} is missing: run `dvc repro splat`")
        from pipeline.splat import SplatRenderer

        splat = SplatRenderer.from_ply(str(cfg.splat))
        if camera.is_pinhole:
            return splat, "splat"
        from pipeline.camera import DistortingRenderer

        return DistortingRenderer(splat, camera), "splat"
    synthetic = ds.extra.get("synthetic", {})
    if "scene" not in synthetic:
        raise MissingInputError(f"no splat at {cfg.splat} and the demos are not synthetic (no ground-truth scene to "
                                "render): run the splat stage first")
    from pipeline.recog import GroundTruthRenderer

    return GroundTruthRenderer(synthetic["scene"], supersample=cfg.gt_supersample, camera=camera), "ground_truth"


SPLIT_CODES = {"train": 0, "calib": 1, "test": 2}
MIN_FILL_FRAMES = 10  # train frames the static pixels' test and fill need (fewer: nothing is pasted)


def run(cfg: EmbedConfig) -> Path:
    """Embed, fit (train), calibrate (calib), check (test); returns the output folder `out_dir` (the statistics
    are `out_dir/recog.npz`), written all at once (:func:`pipeline.io.atomic_folder`)."""
    from tqdm import tqdm

    from pipeline.demo_store import read_demo_store
    from pipeline.goal import estimate_goal
    from pipeline.recog import (
        Recog,
        auroc,
        calibrate,
        fit_gaussian,
        lattice_step_poses,
        median_fill,
        perturbed_poses,
        static_pixels,
    )

    t0 = time.perf_counter()
    if cfg.threads:
        import torch

        torch.set_num_threads(cfg.threads)
    ds = read_demo_store(cfg.demos)  # three non-empty disjoint splits, or a DemoError
    encoder = load_encoder_for(cfg)
    renderer, renderer_name = make_renderer(cfg, ds)
    eef_from_cam = resolve_eef_from_cam(cfg.alignment, ds.eef_from_cam, demos=cfg.demos).eef_from_cam
    W, H = ds.image_size
    K = np.asarray(ds.K, float)
    log.info("encoder %s (%s tap), renderer %s; episodes: %d train (statistics), %d calib (calibration), %d test "
             "(reported)", encoder.encoder_id, cfg.tap, renderer_name, len(ds.train), len(ds.calib), len(ds.test))

    # Real demo frames.
    real_imgs, real_ep, real_t, poses = [], [], [], []
    for i, ep in enumerate(ds.episodes):
        real_imgs.append(np.asarray(ep.images))
        real_ep.append(np.full(ep.length, i))
        real_t.append(np.arange(ep.length))
        poses.append(np.asarray(ep.world_from_eef, float))
    real_imgs_a = np.concatenate(real_imgs)
    real_ep_a, real_t_a, poses_a = np.concatenate(real_ep), np.concatenate(real_t), np.concatenate(poses)
    ep_split = np.array([SPLIT_CODES[ds.split_of(e.name)] for e in ds.episodes], np.int8)
    real_split = ep_split[real_ep_a]
    is_train, is_calib, is_test = (real_split == SPLIT_CODES[k] for k in ("train", "calib", "test"))
    real_emb = encoder.embed(real_imgs_a, batch_size=cfg.batch_size, progress=True)
    stats = fit_gaussian(real_emb[is_train])
    log.info("fitted %d-d Gaussian on %d train frames (Ledoit-Wolf shrinkage %.3f)", stats.mean.size, stats.n,
             stats.shrinkage)

    mask_file = outside_input(cfg.static_mask_file)
    if mask_file is not None:  # the robot's pixels, filled with the frames' median
        mask, fill = load_mask(mask_file, ds.image_size), median_fill(real_imgs_a[is_train], MIN_FILL_FRAMES)
        if fill is None:
            raise ConfigError(f"embed.static_mask_file {mask_file}: the {int(is_train.sum())} train frames are too few "
                              f"for its fill (the frames' per-pixel median needs >= {MIN_FILL_FRAMES})")
    else:
        static = static_pixels(real_imgs_a[is_train], cfg.static_std_max, MIN_FILL_FRAMES) if cfg.composite_static \
            else None
        mask, fill = static if static is not None else (None, None)
    recog = Recog(stats=stats, calibration=calibrate(np.ones(2), "paper"), encoder=encoder.info(),
                  static_mask=mask, static_fill=fill)

    # Renders at demo poses (every render_stride-th frame; every calib and test frame), at poses one and two
    # lattice steps from the test poses, and at far poses.
    sel = np.flatnonzero(real_t_a % cfg.render_stride == 0)
    sel = np.union1d(sel, np.flatnonzero(~is_train))
    cams = poses_a[sel] @ eef_from_cam
    rng = np.random.default_rng(cfg.seed)
    # Stay above the lowest demo camera: no views from inside the table.
    min_z = float((poses_a @ eef_from_cam)[:, 2, 3].min())
    test_poses = poses_a[is_test]
    far_eef, far_kind = perturbed_poses(rng, test_poses, poses_a, cfg.n_perturbed, cfg.perturb_rotation_deg,
                                        cfg.perturb_translation_m, min_z=min_z, eef_from_cam=eef_from_cam)
    if len(far_eef) < 2:
        raise ConfigError("could not sample far poses away from every demo pose; widen embed.perturb_*")
    goal = estimate_goal(ds, ds.train)
    R_ref = goal.R_ref  # the score stage's grid axes
    step_eef, step_kind, step_count = [], [], []
    for k in (1, 2):
        T, kind = lattice_step_poses(rng, test_poses, R_ref, cfg.n_step_views, k, cfg.lattice_pos_step,
                                     cfg.lattice_rot_step_deg, min_z=min_z, eef_from_cam=eef_from_cam)
        if len(T) < 2:
            raise ConfigError(f"could not sample poses {k} lattice step(s) from the test poses above the lowest demo "
                              "camera; check embed.lattice_pos_step / lattice_rot_step_deg")
        step_eef.append(T)
        step_kind.append(kind)
        step_count.append(np.full(len(T), k))
    step_eef_a, step_kind_a, step_count_a = (np.concatenate(a) for a in (step_eef, step_kind, step_count))
    all_cams = np.concatenate([cams, far_eef @ eef_from_cam, step_eef_a @ eef_from_cam])
    renders = []
    chunk = 32
    for s in tqdm(range(0, len(all_cams), chunk), desc=f"embed: {renderer_name} renders"):
        renders.append(np.asarray(renderer.render_uint8(all_cams[s:s + chunk], K, W, H)))
    renders_a = recog.composite(np.concatenate(renders))
    render_emb_all = encoder.embed(renders_a, batch_size=cfg.batch_size, progress=True)
    n_sel, n_far = len(sel), len(far_eef)
    render_emb, far_emb, step_emb = (render_emb_all[:n_sel], render_emb_all[n_sel:n_sel + n_far],
                                     render_emb_all[n_sel + n_far:])
    render_split = real_split[sel]

    d2_real = recog.d2(real_emb)
    d2_render = recog.d2(render_emb)
    d2_far = recog.d2(far_emb)
    d2_step = recog.d2(step_emb)
    # FOV is zero where the goal does not project into the image, so h < 0 there whatever RECOG says: the far
    # views that decide whether S ends near the demos are those that see the goal (the gate's auroc_far_in_view).
    far_in_view = geometry.fov(far_eef @ eef_from_cam, goal.position, K, W, H, 1.0, camera=ds.camera)[0] > 0
    d2_cal = d2_render[render_split == SPLIT_CODES["calib"]]
    d2_test = d2_render[render_split == SPLIT_CODES["test"]]
    recog.calibration = calibrate(d2_cal, cfg.method, cfg.anchor_quantile)
    cal_on_real = calibrate(d2_real[is_calib], cfg.method, cfg.anchor_quantile)
    paper = calibrate(d2_cal, "paper")

    groups = {
        "train_real": d2_real[is_train], "calib_real": d2_real[is_calib], "test_real": d2_real[is_test],
        "train_render": d2_render[render_split == SPLIT_CODES["train"]], "calib_render": d2_cal,
        "test_render": d2_test, "1step": d2_step[step_count_a == 1], "2step": d2_step[step_count_a == 2],
        "far": d2_far, "far_in_view": d2_far[far_in_view]}
    med = {k: float(np.median(v)) if v.size else None for k, v in groups.items()}
    score = recog.calibration.score

    def auc(neg: np.ndarray) -> float | None:
        """AUROC of D^2: test renders (in distribution) vs ``neg``; None when ``neg`` is empty."""
        return round(auroc(d2_test, neg), 4) if neg.size else None

    steps_metrics: dict[str, float | int | None] = {}
    for k in (1, 2):
        d2k, kind_k = d2_step[step_count_a == k], step_kind_a[step_count_a == k]
        steps_metrics.update({
            f"auroc_{k}step": auc(d2k),
            f"auroc_{k}step_moved": auc(d2k[kind_k == 1]),
            f"auroc_{k}step_rotated": auc(d2k[kind_k == 0]),
            f"recog_{k}step_median": round(float(np.median(score(d2k))), 4),
            f"step_views_{k}": int(d2k.size)})
    metrics = {
        "dimension": int(stats.mean.size),
        "tap": cfg.tap,
        "encoder_id": encoder.encoder_id,
        "renderer": renderer_name,
        "frames": int(len(real_emb)),
        "frames_fit": int(stats.n),
        "frames_calib": int(is_calib.sum()),
        "frames_test": int(is_test.sum()),
        "episodes": {"train": len(ds.train), "calib": len(ds.calib), "test": len(ds.test)},
        "renders": int(len(sel)),
        "renders_calib": int(d2_cal.size),
        "renders_test": int(d2_test.size),
        "far_views": int(len(far_emb)),
        "far_rotated": int((far_kind == 0).sum()),
        "far_moved": int((far_kind == 1).sum()),
        "far_in_view": int(far_in_view.sum()),
        "lattice_pos_step": cfg.lattice_pos_step,
        "lattice_rot_step_deg": cfg.lattice_rot_step_deg,
        "shrinkage": round(stats.shrinkage, 6),
        "method": cfg.method,
        "static_mask_fraction": round(float(mask.mean()), 4) if mask is not None else 0.0,
        "static_mask_source": "none" if mask is None else "file" if mask_file is not None else "detected",
        "d2_median": {k: None if v is None else round(v, 3) for k, v in med.items()},
        # The rendering gap on the test split: how much less familiar a render at a demo pose looks than the frame.
        "rendering_gap": round(med["test_render"] / max(med["test_real"], 1e-12), 4),
        "rendering_gap_d2": round(med["test_render"] - med["test_real"], 3),
        # In-sample (the anchor sits on these) next to out-of-sample: the calibration generalises if they agree.
        "recog_calib_render_median": round(float(np.median(score(d2_cal))), 4),
        "recog_test_render_median": round(float(np.median(score(d2_test))), 4),
        "recog_test_real_median": round(float(np.median(score(d2_real[is_test]))), 4),
        "test_render_below_anchor_fraction": round(float(np.mean(
            d2_test <= np.quantile(d2_cal, cfg.anchor_quantile))), 4),
        "recog_far_median": round(float(np.median(score(d2_far))), 6),
        # What calibrating on real frames would have given the renders: the gap the render calibration removes.
        "recog_test_render_median_if_calibrated_on_real": round(float(np.median(cal_on_real.score(d2_test))), 4),
        "paper_recog_test_render_median": float(np.median(paper.score(d2_test))),
        "paper_underflow_fraction": round(float(np.mean(np.exp(-0.5 * d2_test).astype(np.float32) == 0)), 4),
        **steps_metrics,
        "auroc_far": auc(d2_far),
        "auroc_far_rotated": auc(d2_far[far_kind == 0]),
        "auroc_far_moved": auc(d2_far[far_kind == 1]),
        "auroc_far_in_view": auc(d2_far[far_in_view]),
        "auroc_far_out_of_view": auc(d2_far[~far_in_view]),
        "auroc_far_real": round(auroc(d2_real[is_test], d2_far), 4),
        "calibration": recog.calibration.params,
    }
    recog.extra = {"renderer": renderer_name, "tap": cfg.tap, "image_size": [W, H], "method": cfg.method,
                   "metrics": {k: metrics[k] for k in ("rendering_gap", "auroc_1step", "auroc_2step", "auroc_far",
                                                       "shrinkage")}}

    quality_gate(metrics, cfg)  # before anything is written: a failing run keeps the previous output
    with atomic_folder(cfg.out_dir) as tmp:
        recog.save(tmp / "recog.npz")
        with open(tmp / "embeddings.npz", "wb") as fh:
            np.savez_compressed(
                fh, real=real_emb, real_episode=real_ep_a, real_frame=real_t_a, real_split=real_split,
                real_d2=d2_real, split_names=np.array(list(SPLIT_CODES)), render=render_emb, render_index=sel,
                render_d2=d2_render, far=far_emb, far_world_from_eef=far_eef, far_kind=far_kind, far_d2=d2_far,
                step=step_emb, step_world_from_eef=step_eef_a, step_count=step_count_a, step_kind=step_kind_a,
                step_d2=d2_step, episode_names=np.array([e.name for e in ds.episodes]))
        _plot_hist(tmp / "d2_hist.png", {
            "train frames (fit)": groups["train_real"],
            f"calib {renderer_name} renders (calibration)": d2_cal,
            f"test {renderer_name} renders": d2_test,
            "1 lattice step from test": groups["1step"], "2 lattice steps from test": groups["2step"],
            "far renders": d2_far}, recog, metrics)
        metrics["wall_time_s"] = round(time.perf_counter() - t0, 2)
        write_json(tmp / "metrics.json", metrics)
    log.info("RECOG: D^2 median test real %.1f, test render %.1f (gap x%.2f), 1 step %.1f, 2 steps %.1f, far %.1f; "
             "AUROC 1 step %.3f, 2 steps %.3f, far %.3f", med["test_real"], med["test_render"],
             metrics["rendering_gap"], med["1step"], med["2step"], med["far"], metrics["auroc_1step"],
             metrics["auroc_2step"], metrics["auroc_far"])
    return cfg.out_dir


def _plot_hist(path: Path, groups: dict[str, np.ndarray], recog, metrics: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    all_d2 = np.concatenate([g for g in groups.values() if g.size])
    lo, hi = np.log10(max(all_d2.min(), 1e-3)), np.log10(max(all_d2.max(), 1e-2))
    bins = np.linspace(lo, hi + 1e-6, 40)
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    for name, g in groups.items():
        if g.size:
            ax.hist(np.log10(np.maximum(g, 1e-3)), bins=bins, alpha=0.5, density=True, label=f"{name} ({g.size})")
    x = np.logspace(lo, hi, 200)
    ax2 = ax.twinx()
    ax2.plot(np.log10(x), recog.calibration.score64(x), "k-", lw=1.5, label="RECOG")
    ax2.set_ylim(0, 1.05)
    ax2.set_ylabel("RECOG")
    ax.set_xlabel("log10 D^2")
    ax.set_ylabel("density")
    ax.set_title(f"D^2 ({metrics['dimension']}-d, {metrics['tap']}); AUROC 1 step {metrics['auroc_1step']:.3f}, "
                 f"far {metrics['auroc_far']:.3f}; gap x{metrics['rendering_gap']:.2f}")
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)


if __name__ == "__main__":
    main(run, EmbedConfig, "embed", __doc__.splitlines()[0])
