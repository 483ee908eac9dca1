"""Train a LeRobot policy (Diffusion Policy or ACT) on the demo store, with lerobot's own pieces.

- The demo store's episodes are written as a local LeRobotDataset v3.0 by lerobot's own writer
  (``LeRobotDataset.create`` / ``add_frame`` / ``save_episode``): the camera as
  ``observation.images.wrist`` (images, not videos: no encoder needed), ``observation.state`` = eef
  position, quaternion (xyzw) and gripper (the :data:`STATE_LAYOUT` evaluate fills), ``action`` as recorded.
- The policy is lerobot's class for ``kind`` (``make_policy``) with its processors
  (``make_pre_post_processors`` on the dataset's statistics), its own optimizer and scheduler presets, and
  the observation/action windows of ``resolve_delta_timestamps``. The backbone starts from scratch
  (``pretrained_backbone_weights=None``): nothing is downloaded.
- It is saved with ``save_pretrained`` (policy, pre- and post-processor), so the folder is what any LeRobot
  user would load, and what the embed stage (:mod:`pipeline.encoders.lerobot`) and evaluate
  (:mod:`pipeline.lerobot_policy`) load.
"""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from pipeline.lerobot_policy import STATE_KEY
from pipeline.state_layout import StateLayout
from safeset.errors import ConfigError

log = logging.getLogger("safeset.policy")

IMAGE_KEY = "observation.images.wrist"
LeRobotKind = Literal["diffusion", "act"]


def state_layout(n_gripper: int) -> StateLayout:
    """The layout of ``observation.state`` in the datasets written here: position, quaternion xyzw, gripper."""
    return StateLayout(position_indices=[0, 1, 2], orientation_indices=[3, 4, 5, 6], orientation_format="quat_xyzw",
                       gripper_indices=list(range(7, 7 + n_gripper)))


@dataclass
class LeRobotModelConfig:
    """The LeRobot policy's architecture: lerobot's config class for the kind, with these fields set (the
    rest are lerobot's defaults). The defaults are a small CPU configuration for the embedded default; the
    full-size one is lerobot's own defaults (`down_dims` 512/1024/2048, `dim_model` 512, 100 denoising steps)."""

    n_obs_steps: int = 2
    """Observations the policy conditions on (diffusion; ACT uses 1)."""
    horizon: int = 16
    """Actions predicted per chunk (diffusion `horizon`, ACT `chunk_size`)."""
    n_action_steps: int = 8
    """Actions of each chunk executed before the policy predicts again (receding horizon)."""
    resize: tuple[int, int] | None = (96, 96)
    """(H, W) the image is resized to inside the policy (diffusion `resize_shape`; ACT: the dataset images
    are written at this size). None: the demo store's size."""
    crop: tuple[int, int] | None = (84, 84)
    """(H, W) crop (random in training, centre at inference; diffusion only)."""
    down_dims: tuple[int, ...] = (64, 128, 256)
    """Diffusion: channels of the U-Net's stages."""
    noise_scheduler_type: Literal["DDIM", "DDPM"] = "DDIM"
    """Diffusion: the noise scheduler (lerobot's default is DDPM; DDIM lets inference take few steps)."""
    num_inference_steps: int | None = 10
    """Diffusion: denoising steps at inference; None: as many as the training timesteps (100)."""
    dim_model: int = 128
    """ACT: transformer width."""
    dim_feedforward: int | None = None
    """ACT: width of the transformer's feed-forward layers; None: 4 x `dim_model`."""
    n_encoder_layers: int = 2
    """ACT: transformer encoder layers (lerobot's default: 4)."""
    spatial_softmax_num_keypoints: int = 32
    """Diffusion: keypoints of the spatial softmax (the feature the encoder tap returns is its projection)."""


@dataclass
class LeRobotTrainConfig:
    """Optimisation: lerobot's optimizer and scheduler presets for the kind, for this many steps."""

    steps: int = 1500
    """Gradient steps (the CPU default: about 20 min for Diffusion Policy on 2 cores)."""
    batch_size: int = 16
    """Samples per step."""
    val_every: int = 250
    """Steps between validation losses on the calib episodes."""
    seed: int = 0
    """Seed of the weights, the sampling and the noise."""
    threads: int = 0
    """Torch CPU threads (0: torch's default)."""
    device: str = "auto"
    """Where to train: "cpu", "cuda" (or "cuda:N"), or "auto" (a GPU if torch sees one, else the CPU). The
    saved folder loads on any machine: embed and evaluate put it on the CPU."""

    def __post_init__(self) -> None:
        if not (self.device in ("auto", "cpu", "cuda") or self.device.startswith("cuda:")):
            raise ConfigError(f"policy.lerobot.train.device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got "
                              f"{self.device!r}")


def resolve_device(device: str) -> str:
    """The torch device ``device`` (`LeRobotTrainConfig.device`) names on this machine; an error if it asks for
    a GPU that torch does not see."""
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"policy.lerobot.train.device is {device!r} but torch sees no GPU (torch "
                          f"{torch.__version__}, CUDA build {torch.version.cuda}): use 'cpu' or 'auto'")
    return device


@dataclass
class LeRobotPolicyOptions:
    """What `policy.kind: diffusion | act` trains (see `pipeline/lerobot_train.py`)."""

    model: LeRobotModelConfig = field(default_factory=LeRobotModelConfig)
    train: LeRobotTrainConfig = field(default_factory=LeRobotTrainConfig)


def write_dataset(ds: Any, episodes: list[str], root: Path, image_hw: tuple[int, int] | None) -> Any:
    """``episodes`` of the demo store as a LeRobotDataset v3.0 at ``root`` (lerobot's writer); returns it."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from pipeline.encoders.nets import _resize

    first = ds.episode(episodes[0])
    n_grip, n_act = first.gripper.reshape(first.length, -1).shape[1], first.actions.shape[1]
    H, W = image_hw or first.images.shape[1:3]
    dt = float(np.median(np.diff(first.timestamps)))
    fps = int(round(1.0 / dt))
    if abs(fps * dt - 1.0) > 1e-3:
        raise ValueError(f"the demo store's frame period {dt:.4f} s is not 1/integer: LeRobot datasets need an "
                         "integer fps")
    features = {
        IMAGE_KEY: {"dtype": "image", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
        STATE_KEY: {"dtype": "float32", "shape": (7 + n_grip,), "names": None},
        "action": {"dtype": "float32", "shape": (n_act,), "names": None},
    }
    out = LeRobotDataset.create(repo_id="safeset/demos", fps=fps, features=features, root=root, use_videos=False)
    layout = state_layout(n_grip)
    for name in episodes:
        ep = ds.episode(name)
        images = np.asarray(ep.images)
        if images.shape[1:3] != (H, W):
            x = _resize(torch.from_numpy(images).permute(0, 3, 1, 2).float(), (H, W))
            images = x.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
        state = layout.fill(np.asarray(ep.world_from_eef, np.float64), np.asarray(ep.gripper), 7 + n_grip)
        for t in range(ep.length):
            out.add_frame({IMAGE_KEY: images[t], STATE_KEY: state[t],
                           "action": np.asarray(ep.actions[t], np.float32), "task": "reach the goal"})
        out.save_episode()
    out.finalize()
    return out


def make_config(kind: LeRobotKind, meta: Any, model: LeRobotModelConfig, device: str = "cpu") -> Any:
    """lerobot's config object for ``kind`` on the dataset ``meta``, training on ``device``."""
    from lerobot.configs.types import FeatureType
    from lerobot.datasets.utils import dataset_to_policy_features

    feats = dataset_to_policy_features(meta.features)
    inputs = {k: f for k, f in feats.items() if f.type is not FeatureType.ACTION}
    outputs = {k: f for k, f in feats.items() if f.type is FeatureType.ACTION}
    common = {"input_features": inputs, "output_features": outputs, "n_action_steps": model.n_action_steps,
              "pretrained_backbone_weights": None, "device": device, "push_to_hub": False}
    if kind == "diffusion":
        from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

        crop = model.crop
        return DiffusionConfig(**common, n_obs_steps=model.n_obs_steps, horizon=model.horizon,
                               crop_shape=tuple(crop) if crop else None, down_dims=tuple(model.down_dims),
                               spatial_softmax_num_keypoints=model.spatial_softmax_num_keypoints,
                               noise_scheduler_type=model.noise_scheduler_type,
                               num_inference_steps=model.num_inference_steps,
                               use_group_norm=True,
                               drop_n_last_frames=model.horizon - model.n_action_steps - model.n_obs_steps + 1)
    from lerobot.policies.act.configuration_act import ACTConfig

    return ACTConfig(**common, chunk_size=model.horizon, dim_model=model.dim_model, n_heads=8,
                     dim_feedforward=model.dim_feedforward or 4 * model.dim_model,
                     n_encoder_layers=model.n_encoder_layers, n_decoder_layers=1)


def train_lerobot(kind: LeRobotKind, ds: Any, out_dir: Path, work_dir: Path, options: LeRobotPolicyOptions,
                  on_log: Callable[[dict], None] | None = None) -> tuple[dict, list[dict]]:
    """Train ``kind`` on the train episodes (validation loss on the calib episodes) and save it into
    ``out_dir`` with its processors; ``work_dir`` holds the converted datasets (removed afterwards).
    Returns (metrics, history rows with step / train_loss / val_loss / phase)."""
    import torch
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    m, tr = options.model, options.train
    device = resolve_device(tr.device)
    if tr.threads > 0:
        torch.set_num_threads(tr.threads)
    torch.manual_seed(tr.seed)
    image_hw = tuple(m.resize) if m.resize else None
    shutil.rmtree(work_dir, ignore_errors=True)
    t_conv = time.perf_counter()
    train_ds = write_dataset(ds, list(ds.train), work_dir / "train", image_hw)
    val_ds = write_dataset(ds, list(ds.calib), work_dir / "calib", image_hw)
    conv_s = time.perf_counter() - t_conv
    cfg = make_config(kind, train_ds.meta, m, device)
    delta = resolve_delta_timestamps(cfg, train_ds.meta)
    train_ds = LeRobotDataset("safeset/demos", root=work_dir / "train", delta_timestamps=delta)
    val_ds = LeRobotDataset("safeset/demos", root=work_dir / "calib", delta_timestamps=delta)
    policy = make_policy(cfg, ds_meta=train_ds.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=train_ds.meta.stats)
    optimizer_preset, scheduler_preset = cfg.get_optimizer_preset(), cfg.get_scheduler_preset()
    optimizer = optimizer_preset.build(policy.get_optim_params())
    scheduler = scheduler_preset.build(optimizer, tr.steps) if scheduler_preset is not None else None
    grad_clip = getattr(optimizer_preset, "grad_clip_norm", 10.0)
    # As lerobot's train script: diffusion drops the last frames of each episode (its action window would
    # run past the end), through lerobot's episode-aware sampler.
    if hasattr(cfg, "drop_n_last_frames"):
        from lerobot.datasets.sampler import EpisodeAwareSampler

        sampler = EpisodeAwareSampler(train_ds.meta.episodes["dataset_from_index"],
                                      train_ds.meta.episodes["dataset_to_index"],
                                      drop_n_last_frames=cfg.drop_n_last_frames, shuffle=True)
        loader = torch.utils.data.DataLoader(train_ds, batch_size=tr.batch_size, sampler=sampler, drop_last=True)
    else:
        loader = torch.utils.data.DataLoader(train_ds, batch_size=tr.batch_size, shuffle=True, drop_last=True,
                                             generator=torch.Generator().manual_seed(tr.seed))
    log.info("training a LeRobot %s policy on %d frames (%d train episodes) for %d steps on %s; converting the "
             "demos took %.1f s", kind, train_ds.num_frames, len(ds.train), tr.steps, device, conv_s)

    def val_loss() -> float:
        # Diffusion in eval mode (centre crops; the loss still samples noise and timesteps). ACT's loss needs its
        # VAE encoder, which runs in training mode only: there it is the training-mode loss without gradients.
        policy.train() if kind == "act" else policy.eval()
        losses = []
        with torch.no_grad():
            for b in torch.utils.data.DataLoader(val_ds, batch_size=tr.batch_size, shuffle=False):
                losses.append(float(policy.forward(pre(b))[0]))
        policy.train()
        return float(np.mean(losses))

    history: list[dict] = []
    t0 = time.perf_counter()
    step, it = 0, iter(loader)
    policy.train()
    while step < tr.steps:
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            continue
        loss, _ = policy.forward(pre(batch))
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), grad_clip)
        optimizer.step()
        if scheduler is not None:
            scheduler.step()
        step += 1
        if step % tr.val_every == 0 or step == tr.steps:
            row = {"step": step, "phase": kind, "train_loss": round(loss.item(), 6), "val_loss": round(val_loss(), 6),
                   "time_s": round(time.perf_counter() - t0, 2)}
            history.append(row)
            if on_log:
                on_log(row)
    train_s = time.perf_counter() - t0
    policy.eval()
    policy.save_pretrained(out_dir)  # config.json keeps the training device; loaders put it on the CPU
    pre.save_pretrained(out_dir)
    post.save_pretrained(out_dir)
    shutil.rmtree(work_dir, ignore_errors=True)
    last = history[-1] if history else {}
    metrics = {"trained": True, "kind": kind, "train_episodes": len(ds.train), "calib_episodes": len(ds.calib),
               "train_frames": int(train_ds.num_frames), "calib_frames": int(val_ds.num_frames), "steps": tr.steps,
               "final_train_loss": last.get("train_loss"), "final_val_loss": last.get("val_loss"),
               "train_time_s": round(train_s, 2), "steps_per_s": round(tr.steps / max(train_s, 1e-9), 2),
               "convert_time_s": round(conv_s, 2), "device": device,
               "parameters": int(sum(p.numel() for p in policy.parameters()))}
    return metrics, history
