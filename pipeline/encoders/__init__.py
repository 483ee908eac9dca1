"""Frozen policy image encoders behind one interface: ``load_encoder(spec).embed(images) -> [B, D]``.

The encoder is the policy's own vision network with the preprocessing the policy applies at inference
(its resize, eval-mode centre crop and processor statistics), so an embedding is exactly the feature the
policy computes for that image. Formats are listed in ``pipeline.encoders.formats``. Loading is safe:
safetensors or ``torch.load(weights_only=True)``; a pickled checkpoint needs ``allow_pickle``.
Nothing is downloaded.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from pipeline.encoders.formats import READERS, EncoderParts
from pipeline.encoders.nets import TAPS, ImagePreprocess, SpatialSoftmax, VisualEncoder, resnet_trunk
from pipeline.encoders.safe_load import CheckpointError, PickleRefusedError, load_checkpoint
from pipeline.io import hash_path
from safeset.errors import ConfigError, MissingInputError

__all__ = ["KINDS", "TAPS", "CheckpointError", "Encoder", "EncoderOptions", "EncoderSpec", "ImagePreprocess", "PickleRefusedError", "SpatialSoftmax",
           "VisualEncoder", "load_checkpoint", "load_encoder", "load_encoders", "resnet_trunk"]

KINDS = tuple(READERS)


@dataclass
class EncoderOptions:
    """How to read a checkpoint and feed its encoder (everything but its kind and path)."""

    camera: str = ""
    """The policy's camera / observation key (e.g. `observation.images.wrist`, `robot0_eye_in_hand_image`);
    empty: the policy's only camera."""
    allow_pickle: bool = False
    """Allow full unpickling of a checkpoint that weights-only loading refuses (diffusion_policy `.ckpt`).
    Unpickling can run code stored in the file: only for files you trust."""
    use_ema: bool = True
    """diffusion_policy: use the EMA weights when the checkpoint has them (as its evaluation does)."""
    input_size: tuple[int, int] | None = None
    """(H, W) the images are resized to before the policy's own preprocessing; None: the checkpoint's
    declared input shape (or the image's own size when it declares none)."""
    crop_size: tuple[int, int] | None = None
    """(H, W) centre crop; None: the checkpoint's crop."""
    mean: tuple[float, float, float] | None = None
    """Per-channel mean of the `(x - mean) / std` normalisation of [0, 1] images; None: the checkpoint's
    statistics (ImageNet for torchvision/TorchScript)."""
    std: tuple[float, float, float] | None = None
    """Per-channel std of that normalisation; None: the checkpoint's."""
    flip_vertical: bool = False
    """Flip images upside down first, for policies trained on raw robosuite renders (the demo store holds
    images top row first)."""


@dataclass
class EncoderSpec(EncoderOptions):
    """Which frozen encoder to load and how to feed it."""

    kind: Literal["policy", "lerobot", "diffusion_policy", "robomimic", "torchvision", "torchscript"] = "policy"
    """Checkpoint format: our `policy` stage's folder, a LeRobot `diffusion` or `act` policy folder, Cheng Chi's
    diffusion_policy `.ckpt`, a robomimic `.pth`, a torchvision ResNet state dict, or a TorchScript module."""
    path: str = "artifacts/policy/model"
    """The checkpoint file or folder."""
    tap: Literal["feature", "pooled"] = "feature"
    """`feature`: the policy's own image feature (what it sees); `pooled`: the global-average-pooled backbone
    feature (512-d for ResNet-18, the paper's choice)."""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"encoder kind must be one of {list(KINDS)}, got {self.kind!r}")
        if self.tap not in TAPS:
            raise ConfigError(f"encoder tap must be one of {list(TAPS)}, got {self.tap!r}")
        if not self.path:
            raise ConfigError("encoder path must name the checkpoint file or folder")
        for name in ("input_size", "crop_size"):
            v = getattr(self, name)
            if v is not None and (len(v) != 2 or min(v) <= 0):
                raise ConfigError(f"encoder {name} must be (H, W) with positive sizes, got {v!r}")
        for name in ("mean", "std"):
            v = getattr(self, name)
            if v is not None and len(v) != 3:
                raise ConfigError(f"encoder {name} must have 3 channels, got {v!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-able fields."""
        d = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EncoderSpec:
        """Inverse of :meth:`to_dict`; unknown keys raise ConfigError naming them."""
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ConfigError(f"unknown encoder spec key(s) {sorted(unknown)}")
        tup = {"input_size", "crop_size", "mean", "std"}
        return cls(**{k: tuple(v) if (k in tup and v is not None) else v for k, v in d.items()})


class _Tapped(nn.Module):
    def __init__(self, net: VisualEncoder, tap: str) -> None:
        super().__init__()
        self.net, self.tap = net, tap

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x, tap=self.tap)


class Encoder:
    """A frozen image encoder: eval mode, no gradients, CPU.

    Attributes:
        encoder_id: ``kind:name[camera]:tap``, stable across runs for the same checkpoint.
        weights_hash: sha256 of the weights file.
        tap: which feature (``feature`` or ``pooled``).
        dim: feature length D.
        preprocess: the policy's preprocessing (uint8 images in, backbone input out).
    """

    def __init__(self, net: nn.Module, preprocess: ImagePreprocess, *, encoder_id: str, weights_hash: str,
                 tap: str, spec: EncoderSpec | None = None) -> None:
        self.net = net.eval()
        for p in self.net.parameters():  # (ScriptModules have no requires_grad_)
            p.requires_grad_(False)
        self.preprocess = preprocess.eval()
        self.encoder_id, self.weights_hash, self.tap, self.spec = encoder_id, weights_hash, tap, spec
        self._dim: int | None = None

    @property
    def dim(self) -> int:
        """Feature length D (one dry run on the first call)."""
        if self._dim is None:
            hw = self.preprocess.input_hw or self.preprocess.output_hw or (96, 96)
            self._dim = int(self.embed(np.zeros((1, *hw, 3), np.uint8)).shape[1])
        return self._dim

    @torch.no_grad()
    def embed(self, images: np.ndarray, batch_size: int = 64, progress: bool = False) -> np.ndarray:
        """Embed images.

        Args:
            images: uint8 RGB, top row first.  # [B, H, W, 3]
            batch_size: images per forward pass.
            progress: show a tqdm bar.

        Returns:
            float32 features.  # [B, D]
        """
        images = np.asarray(images)
        if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"images must be uint8 [B, H, W, 3], got {images.dtype} {images.shape}")
        from tqdm import tqdm

        out = []
        starts = range(0, images.shape[0], batch_size)
        for s in tqdm(starts, desc=f"embed ({self.encoder_id})", disable=not progress, leave=False):
            x = self.preprocess(torch.from_numpy(np.ascontiguousarray(images[s:s + batch_size])))
            z = self.net(x)
            out.append(torch.flatten(z, start_dim=1).float().numpy())
        if not out:
            return np.zeros((0, self._dim or 0), np.float32)
        return np.concatenate(out).astype(np.float32, copy=False)

    def info(self) -> dict[str, Any]:
        """Identity of the encoder for artifacts: id, weights hash, tap, dim, spec, preprocessing."""
        return {"encoder_id": self.encoder_id, "weights_hash": self.weights_hash, "tap": self.tap,
                "dim": self.dim, "spec": self.spec.to_dict() if self.spec else None,
                "preprocess": self.preprocess.config()}


def load_encoders(spec: EncoderSpec) -> list[Encoder]:
    """Every camera's encoder of the checkpoint (one unless ``spec.camera`` is empty and the policy has
    separate encoders per camera)."""
    path = Path(spec.path)
    if not path.exists():
        raise MissingInputError(f"encoder {spec.kind} checkpoint '{path}' does not exist")
    parts: list[EncoderParts] = READERS[spec.kind](path, spec)
    encoders = []
    for p in parts:
        if p.tapped:
            net: nn.Module = p.net
        elif isinstance(p.net, VisualEncoder):
            net = _Tapped(p.net, spec.tap)
        elif spec.tap != "feature":
            raise ConfigError(f"encoder {spec.kind} '{path}': tap {spec.tap!r} needs a known architecture; a "
                              "TorchScript module only offers its output (tap: feature)")
        else:
            net = p.net
        cam = f"[{p.camera}]" if p.camera else ""
        encoders.append(Encoder(net, p.preprocess, encoder_id=f"{spec.kind}:{path.name}{cam}:{spec.tap}",
                                weights_hash=hash_path(p.weights_file), tap=spec.tap,
                                spec=EncoderSpec.from_dict({**spec.to_dict(), "camera": p.camera})))
    return encoders


def load_encoder(spec: EncoderSpec) -> Encoder:
    """The frozen encoder ``spec`` names; a policy with several cameras needs ``spec.camera``."""
    encoders = load_encoders(spec)
    if len(encoders) > 1:
        cams = [e.spec.camera for e in encoders if e.spec]
        raise ConfigError(f"encoder {spec.kind} '{spec.path}' has one encoder per camera {cams}: set camera "
                          "(or use load_encoders for all of them)")
    return encoders[0]

