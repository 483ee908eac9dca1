"""The embedded default's visuomotor behaviour-cloning policy: model, training, inference.

Image -> ResNet-18 trunk with GroupNorm -> spatial softmax keypoints -> linear + ReLU (the
Diffusion-Policy / LeRobot ``DiffusionRgbEncoder``), concatenated with the normalised proprioceptive
state (eef position, 6-D rotation = first two columns of R, gripper) -> MLP -> normalised action
(the synthetic demos' world twist v [m/s], omega [rad/s] and gripper command).

Training has two phases so that the default fits a few CPU minutes: end to end (random crops, as
Diffusion Policy, and optionally LeRobot-style photometric jitter and blur), then the head alone on cached
centre-crop features of the now frozen encoder. The encoder after phase 1 is the one the ``embed`` stage
freezes.

Checkpoint folder: ``config.json`` (architecture, preprocessing, state/action layout) and
``model.safetensors`` (weights and normalisation statistics). ``BCPolicy.load(dir)``.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from pipeline.encoders.nets import ImagePreprocess, VisualEncoder, resnet_trunk
from pipeline.encoders.safe_load import CheckpointError, load_checkpoint, load_json
from safeset.errors import ConfigError, MissingInputError

STATE_PARTS = {"position": 3, "rotation": 6, "gripper": None}
FORMAT = "safeset.bc_policy"
FORMAT_VERSION = 1


@dataclass
class BCModelConfig:
    """Architecture and preprocessing of the BC policy."""

    resize: tuple[int, int] | None = (96, 96)
    """(H, W) the normalised image is resized to; None keeps the demo resolution."""
    crop: tuple[int, int] | None = (84, 84)
    """(H, W) crop after the resize: random in training, centre at inference (as Diffusion Policy)."""
    backbone: str = "resnet18"
    """torchvision ResNet trunk (random init with GroupNorm: no pretrained weights are downloaded)."""
    num_keypoints: int = 32
    """Spatial-softmax keypoints."""
    feature_dim: int = 64
    """Length of the image feature (linear + ReLU after the keypoints): the `feature` tap's dimension."""
    hidden: tuple[int, ...] = (256, 256)
    """Widths of the MLP head's hidden layers."""
    state: tuple[str, ...] = ("position", "rotation", "gripper")
    """Proprioceptive inputs, a subset of position (3), rotation (6-D: first two columns of R), gripper."""

    def __post_init__(self) -> None:
        bad = [s for s in self.state if s not in STATE_PARTS]
        if bad:
            raise ConfigError(f"policy.model.state entries must be in {list(STATE_PARTS)}, got {bad}")
        if self.num_keypoints < 1 or self.feature_dim < 1:
            raise ConfigError(f"policy.model num_keypoints/feature_dim must be >= 1, got "
                              f"{self.num_keypoints}/{self.feature_dim}")
        if any(h < 1 for h in self.hidden):
            raise ConfigError(f"policy.model.hidden widths must be >= 1, got {list(self.hidden)}")
        for name in ("resize", "crop"):
            v = getattr(self, name)
            if v is not None and (len(v) != 2 or min(v) <= 0):
                raise ConfigError(f"policy.model.{name} must be (H, W) with positive sizes or null, got {v!r}")


@dataclass
class BCTrainConfig:
    """Optimisation of the BC policy."""

    steps: int = 200
    """End-to-end gradient steps (encoder + head), random crops."""
    batch_size: int = 32
    """Frames per end-to-end step."""
    lr: float = 3e-4
    """AdamW learning rate of the end-to-end phase (cosine decay to 10%)."""
    head_steps: int = 100
    """Head-only steps on cached features of the frozen encoder."""
    head_batch_size: int = 128
    """Frames per head-only step."""
    head_lr: float = 3e-4
    """AdamW learning rate of the head-only phase (cosine decay to 10%)."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    log_every: int = 20
    """Log the train loss (mean since the last log) and the held-out loss every this many end-to-end steps
    (the head-only phase logs ten times)."""
    seed: int = 0
    """Seed of the initialisation, batches and crops."""
    threads: int = 1
    """torch CPU threads; 0 keeps torch's default. One thread is much faster when other processes share the
    cores (OpenMP workers spin-wait for each other), and about as fast as two otherwise."""
    color_jitter: float = 0.0
    """End-to-end phase only: each frame's brightness, contrast and saturation are scaled by factors drawn
    uniformly from [1 - c, 1 + c] (as LeRobot's image transforms); 0 turns it off."""
    blur_sigma: float = 0.0
    """End-to-end phase only: each frame is blurred by a Gaussian of sigma drawn uniformly from [0, b] pixels
    (of the stored frame); 0 turns it off. An encoder trained on blurred frames is less moved by a splat's
    smoother renders."""

    def __post_init__(self) -> None:
        for name in ("batch_size", "head_batch_size", "log_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"policy.train.{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.color_jitter < 1.0:
            raise ConfigError(f"policy.train.color_jitter must be in [0, 1), got {self.color_jitter}")
        if self.blur_sigma < 0:
            raise ConfigError(f"policy.train.blur_sigma must be >= 0, got {self.blur_sigma}")
        for name in ("steps", "head_steps", "threads"):
            if getattr(self, name) < 0:
                raise ConfigError(f"policy.train.{name} must be >= 0, got {getattr(self, name)}")
        if self.lr <= 0 or self.head_lr <= 0:
            raise ConfigError(f"policy.train learning rates must be positive, got {self.lr} / {self.head_lr}")


def state_vector(world_from_eef: np.ndarray, gripper: np.ndarray, parts: tuple[str, ...]) -> np.ndarray:
    """Proprioceptive state [B, S] from eef poses [B, 4, 4] and gripper states [B, G]."""
    world_from_eef = np.asarray(world_from_eef, np.float64).reshape(-1, 4, 4)
    gripper = np.asarray(gripper, np.float64).reshape(world_from_eef.shape[0], -1)
    cols = []
    for p in parts:
        if p == "position":
            cols.append(world_from_eef[:, :3, 3])
        elif p == "rotation":
            # 6-D representation (Zhou et al. 2019): continuous, unlike quaternions or Euler angles.
            cols.append(world_from_eef[:, :3, :2].transpose(0, 2, 1).reshape(-1, 6))
        else:
            cols.append(gripper)
    return np.concatenate(cols, axis=1).astype(np.float32)


class BCNet(nn.Module):
    """Preprocess -> VisualEncoder -> concat(state) -> MLP, with normalisation statistics as buffers."""

    def __init__(self, model: BCModelConfig, image_hw: tuple[int, int], state_dim: int, action_dim: int) -> None:
        super().__init__()
        self.preprocess = ImagePreprocess(input_hw=image_hw, resize_hw=model.resize, crop_hw=model.crop)
        net_hw = model.crop or model.resize or image_hw
        self.encoder = VisualEncoder(resnet_trunk(model.backbone, "group"), net_hw, num_kp=model.num_keypoints,
                                     feature_dim=model.feature_dim, out_relu=True)
        layers: list[nn.Module] = []
        width = model.feature_dim + state_dim
        for h in model.hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, action_dim))
        self.head = nn.Sequential(*layers)
        for name, dim in (("state", state_dim), ("action", action_dim)):
            self.register_buffer(f"{name}_mean", torch.zeros(dim))
            self.register_buffer(f"{name}_std", torch.ones(dim))

    def features(self, images: Tensor, random_crop: bool = False,
                 generator: torch.Generator | None = None) -> Tensor:  # [B, H, W, 3] uint8 -> [B, F]
        return self.encoder(self.preprocess(images, random_crop=random_crop, generator=generator))

    def head_forward(self, feats: Tensor, state: Tensor) -> Tensor:  # [B, F], raw [B, S] -> normalised [B, A]
        return self.head(torch.cat([feats, (state - self.state_mean) / self.state_std], dim=1))

    def forward(self, images: Tensor, state: Tensor) -> Tensor:  # -> normalised action [B, A]
        return self.head_forward(self.features(images), state)


class BCPolicy:
    """The trained policy: ``act(image, world_from_eef, gripper) -> action``."""

    def __init__(self, net: BCNet, config: dict[str, Any]) -> None:
        self.net = net.eval().requires_grad_(False)
        self.config = config
        self.model_cfg = BCModelConfig(**{k: tuple(v) if isinstance(v, list) else v
                                          for k, v in config["model"].items()})

    @property
    def action_dim(self) -> int:
        return int(self.config["action_dim"])

    @torch.no_grad()
    def act_batch(self, images: np.ndarray, world_from_eef: np.ndarray, gripper: np.ndarray) -> np.ndarray:
        """Actions [B, A] (float64, world twist v, omega + gripper) for images [B, H, W, 3] uint8, poses
        [B, 4, 4] and gripper states [B, G]."""
        images = np.asarray(images)
        if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"images must be uint8 [B, H, W, 3], got {images.dtype} {images.shape}")
        state = torch.from_numpy(state_vector(world_from_eef, gripper, self.model_cfg.state))
        pred = self.net(torch.from_numpy(np.ascontiguousarray(images)), state)
        return (pred * self.net.action_std + self.net.action_mean).double().numpy()

    def act(self, image: np.ndarray, world_from_eef: np.ndarray, gripper: float | np.ndarray) -> np.ndarray:
        """One action [A] for one image [H, W, 3] uint8, pose [4, 4] and gripper state (scalar or [G])."""
        return self.act_batch(np.asarray(image)[None], np.asarray(world_from_eef)[None],
                              np.atleast_1d(np.asarray(gripper, np.float64))[None])[0]

    def save(self, directory: str | Path) -> Path:
        """Write ``config.json`` and ``model.safetensors`` into ``directory`` (which must exist)."""
        from safetensors.torch import save_file

        directory = Path(directory)
        sd = {k: v.detach().contiguous() for k, v in self.net.state_dict().items()}
        save_file(sd, str(directory / "model.safetensors"), metadata={"format": FORMAT})
        (directory / "config.json").write_text(json.dumps(self.config, indent=2, sort_keys=True) + "\n")
        return directory

    @classmethod
    def load(cls, directory: str | Path) -> BCPolicy:
        """Read a checkpoint folder written by :meth:`save` (safetensors: no code runs).

        Raises:
            MissingInputError: the folder lacks config.json or model.safetensors.
            CheckpointError: a file is unreadable, of another format or newer, or its weights do not match.
        """
        directory = Path(directory)
        cfg_file, weights = directory / "config.json", directory / "model.safetensors"
        for f in (cfg_file, weights):
            if not f.is_file():
                raise MissingInputError(f"BC policy folder '{directory}' has no {f.name}")
        config = load_json(cfg_file)
        if config.get("format") != FORMAT:
            raise CheckpointError(f"file '{cfg_file}': format {config.get('format')!r} is not {FORMAT!r}")
        if int(config.get("format_version", 0)) > FORMAT_VERSION:
            raise CheckpointError(f"file '{cfg_file}': format_version {config['format_version']} is newer than "
                                  f"this code's {FORMAT_VERSION}")
        model = BCModelConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in config["model"].items()})
        net = BCNet(model, tuple(config["image_hw"]), int(config["state_dim"]), int(config["action_dim"]))
        sd = load_checkpoint(weights)
        missing, unexpected = set(net.state_dict()) - set(sd), set(sd) - set(net.state_dict())
        if missing or unexpected:
            raise CheckpointError(f"file '{weights}': missing {sorted(missing)[:5]}, unexpected {sorted(unexpected)[:5]}")
        net.load_state_dict(sd, strict=True)
        return cls(net, config)


@dataclass
class FrameSet:
    """Frames of a set of episodes, flattened: the training tensors of the BC policy."""

    images: np.ndarray  # [N, H, W, 3] uint8
    state: np.ndarray  # [N, S] float32
    actions: np.ndarray  # [N, A] float32
    episode: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # [N] episode index

    def __len__(self) -> int:
        return int(self.images.shape[0])


def frames_of(ds: Any, names: list[str], parts: tuple[str, ...]) -> FrameSet:
    """Stack the frames of episodes ``names`` of a :class:`~pipeline.demo_store.DemoDataset`."""
    eps = [ds.episode(n) for n in names]
    if not eps:
        return FrameSet(np.zeros((0, ds.image_size[1], ds.image_size[0], 3), np.uint8),
                        np.zeros((0, 0), np.float32), np.zeros((0, 0), np.float32))
    return FrameSet(
        images=np.concatenate([np.asarray(e.images) for e in eps]),
        state=np.concatenate([state_vector(e.world_from_eef, e.gripper, parts) for e in eps]),
        actions=np.concatenate([np.asarray(e.actions, np.float32) for e in eps]),
        episode=np.concatenate([np.full(e.length, i) for i, e in enumerate(eps)]),
    )


def augment(images: Tensor, color_jitter: float, blur_sigma: float,
            generator: torch.Generator | None = None) -> Tensor:
    """Photometric training augmentation, drawn independently per frame: [B, H, W, 3] uint8 -> the same.

    Brightness, contrast and saturation factors from U[1 - c, 1 + c], then a Gaussian blur of sigma from
    U[0, b] pixels; see :func:`jitter_and_blur`.
    """
    if color_jitter == 0 and blur_sigma == 0:
        return images
    n = images.shape[0]
    factors = 1.0 + color_jitter * (2.0 * torch.rand(n, 3, generator=generator) - 1.0)
    sigmas = blur_sigma * torch.rand(n, generator=generator)
    return jitter_and_blur(images, factors, sigmas)


def jitter_and_blur(images: Tensor, factors: Tensor, sigmas: Tensor) -> Tensor:
    """Frame i scaled in brightness, contrast and saturation by ``factors[i]`` [3], then blurred by a Gaussian
    of sigma ``sigmas[i]`` px (radius ceil(3 sigma), reflected borders; below 0.05 px no blur), with
    torchvision's functional ops: [B, H, W, 3] uint8 -> the same."""
    import torchvision.transforms.v2.functional as F

    out = []
    for img, (b, c, s), sigma in zip(images.permute(0, 3, 1, 2), factors.tolist(), sigmas.tolist(), strict=True):
        if (b, c, s) != (1.0, 1.0, 1.0):  # factors of 1 leave the frame as it is (blur alone)
            img = F.adjust_saturation(F.adjust_contrast(F.adjust_brightness(img, b), c), s)
        if sigma >= 0.05:
            k = 2 * math.ceil(3 * sigma) + 1
            img = F.gaussian_blur(img, [k, k], [sigma, sigma])
        out.append(img)
    return torch.stack(out).permute(0, 2, 3, 1).contiguous()


def _cosine(step: int, total: int, lr: float) -> float:
    return lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(step, total) / max(total, 1))))


def train_bc(train: FrameSet, val: FrameSet, model: BCModelConfig, cfg: BCTrainConfig,
             dataset_info: dict[str, Any] | None = None,
             on_log: Callable[[dict[str, Any]], None] | None = None,
             progress: bool = True) -> tuple[BCPolicy, list[dict[str, Any]]]:
    """Train the BC policy on ``train`` and report the held-out loss on ``val`` (may be empty).

    Returns:
        The policy (eval mode) and the loss history: rows ``{step, phase, train_loss, val_loss, time_s}``,
        losses are the mean squared error of the normalised action.
    """
    from tqdm import tqdm

    if len(train) == 0:
        raise ValueError("no training frames")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    H, W = train.images.shape[1:3]
    net = BCNet(model, (H, W), train.state.shape[1], train.actions.shape[1])
    _set_stats(net, train)

    images_t = torch.from_numpy(train.images)
    state_t, action_t = torch.from_numpy(train.state), torch.from_numpy(train.actions)
    norm_action = (action_t - net.action_mean) / net.action_std
    history: list[dict[str, Any]] = []
    t0 = time.perf_counter()

    def log_row(step: int, phase: str, train_loss: float, val_loss: float | None) -> None:
        row = {"step": step, "phase": phase, "train_loss": round(train_loss, 6),
               "val_loss": None if val_loss is None else round(val_loss, 6),
               "time_s": round(time.perf_counter() - t0, 2)}
        history.append(row)
        if on_log:
            on_log(row)

    # Phase 1: end to end, random crops.
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    net.train()
    running: list[float] = []
    bar = tqdm(range(cfg.steps), desc="policy: end to end", disable=not progress)
    for step in bar:
        for g in opt.param_groups:
            g["lr"] = _cosine(step, cfg.steps, cfg.lr)
        idx = torch.from_numpy(rng.choice(len(train), size=min(cfg.batch_size, len(train)), replace=False))
        batch = augment(images_t[idx], cfg.color_jitter, cfg.blur_sigma, gen)
        pred = net.head_forward(net.features(batch, random_crop=True, generator=gen), state_t[idx])
        loss = torch.mean((pred - norm_action[idx]) ** 2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        running.append(loss.item())
        bar.set_postfix(loss=f"{running[-1]:.4f}")
        if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps:
            log_row(step + 1, "end_to_end", float(np.mean(running)), _val_loss(net, val))
            net.train()
            running = []

    # Phase 2: the head alone on cached eval-mode (centre-crop) features of the frozen encoder.
    net.eval()
    feats = _features(net, train.images)
    val_feats = _features(net, val.images) if len(val) else None
    head_opt = torch.optim.AdamW(net.head.parameters(), lr=cfg.head_lr, weight_decay=cfg.weight_decay)
    running = []
    every = max(1, cfg.head_steps // 10)
    bar = tqdm(range(cfg.head_steps), desc="policy: head", disable=not progress)
    for step in bar:
        for g in head_opt.param_groups:
            g["lr"] = _cosine(step, cfg.head_steps, cfg.head_lr)
        idx = torch.from_numpy(rng.choice(len(train), size=min(cfg.head_batch_size, len(train)), replace=False))
        loss = torch.mean((net.head_forward(feats[idx], state_t[idx]) - norm_action[idx]) ** 2)
        head_opt.zero_grad(set_to_none=True)
        loss.backward()
        head_opt.step()
        running.append(loss.item())
        if (step + 1) % every == 0 or step + 1 == cfg.head_steps:
            vl = None if val_feats is None else _head_loss(net, val_feats, val)
            log_row(cfg.steps + step + 1, "head", float(np.mean(running)), vl)
            bar.set_postfix(loss=f"{running[-1]:.4f}")
            running = []

    config = {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "model": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(model).items()},
        "image_hw": [int(H), int(W)], "state_dim": int(train.state.shape[1]),
        "action_dim": int(train.actions.shape[1]),
        "encoder": {"tap_dims": {"feature": model.feature_dim, "pooled": net.encoder.backbone_channels}},
        "dataset": dataset_info or {},
        "train": asdict(cfg),
    }
    return BCPolicy(net, config), history


def _set_stats(net: BCNet, train: FrameSet) -> None:
    """Normalisation statistics from the training frames (std floored: constant inputs stay finite)."""
    img = train.images.reshape(-1, 3).astype(np.float64) / 255.0
    mean, std = img.mean(0), np.maximum(img.std(0), 1e-3)
    net.preprocess.mean.copy_(torch.as_tensor(mean, dtype=torch.float32).view(3, 1, 1))
    net.preprocess.std.copy_(torch.as_tensor(std, dtype=torch.float32).view(3, 1, 1))
    for name, arr in (("state", train.state), ("action", train.actions)):
        getattr(net, f"{name}_mean").copy_(torch.as_tensor(arr.mean(0), dtype=torch.float32))
        getattr(net, f"{name}_std").copy_(torch.as_tensor(np.maximum(arr.std(0), 1e-3), dtype=torch.float32))


@torch.no_grad()
def _features(net: BCNet, images: np.ndarray, batch: int = 64) -> Tensor:
    out = [net.features(torch.from_numpy(images[s:s + batch])) for s in range(0, images.shape[0], batch)]
    return torch.cat(out) if out else torch.zeros(0, net.encoder.feature_dim)


@torch.no_grad()
def _head_loss(net: BCNet, feats: Tensor, val: FrameSet) -> float:
    target = (torch.from_numpy(val.actions) - net.action_mean) / net.action_std
    return float(torch.mean((net.head_forward(feats, torch.from_numpy(val.state)) - target) ** 2))


def _val_loss(net: BCNet, val: FrameSet) -> float | None:
    if len(val) == 0:
        return None
    net.eval()
    return _head_loss(net, _features(net, val.images), val)
