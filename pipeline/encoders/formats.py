"""Readers of policy checkpoints: each returns the image encoder(s) and the preprocessing the policy applies.

Formats:
    - ``lerobot``: a LeRobot ``diffusion`` or ``act`` policy folder (``config.json``, ``model.safetensors``
      and the processor files ``policy_preprocessor*.json/.safetensors``), loaded and run by lerobot itself
      (:mod:`pipeline.encoders.lerobot`).
    - ``diffusion_policy``: Cheng Chi's ``.ckpt`` of the hybrid image policy (a pickle: needs
      ``allow_pickle``): the robomimic ``VisualCore`` of each rgb key in ``obs_encoder.obs_nets``.
    - ``robomimic``: a robomimic ``.pth`` (``model``, ``config``, ``shape_metadata``): its ``VisualCore`` s.
    - ``torchvision``: a torchvision ResNet state dict (``.pth`` or ``.safetensors``): the pooled feature.
    - ``torchscript``: a scripted/traced module mapping the preprocessed image to a feature.
    - ``policy``: our ``policy`` stage's checkpoint folder (:class:`pipeline.policy.BCPolicy`).
"""

from __future__ import annotations

import json
import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from pipeline.encoders.nets import ImagePreprocess, VisualEncoder, resnet_trunk
from pipeline.encoders.safe_load import CheckpointError, load_checkpoint
from safeset.errors import ConfigError, MissingInputError

log = logging.getLogger("safeset.encoders")

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

_RESNETS = {("basic", (2, 2, 2, 2)): "resnet18", ("basic", (3, 4, 6, 3)): "resnet34",
            ("bottleneck", (3, 4, 6, 3)): "resnet50", ("bottleneck", (3, 4, 23, 3)): "resnet101",
            ("bottleneck", (3, 8, 36, 3)): "resnet152"}


@dataclass
class EncoderParts:
    """One camera's encoder as read from a checkpoint."""

    net: nn.Module  # VisualEncoder, or a TorchScript module
    preprocess: ImagePreprocess
    camera: str  # the policy's name for this camera ("" when it has one unnamed input)
    weights_file: Path  # the file whose sha256 identifies the weights
    tapped: bool = False  # the reader already applied spec.tap (net returns that feature)


def infer_resnet(sd: dict[str, Tensor], where: str) -> tuple[str, str]:
    """(arch, norm) of a ResNet trunk state dict keyed like ``nn.Sequential(children()[:-2])`` (0..7)."""
    if "0.weight" not in sd or sd["0.weight"].ndim != 4:
        raise CheckpointError(f"{where}: no ResNet conv1 weight ('0.weight') in the backbone keys "
                              f"(got e.g. {sorted(sd)[:5]})")
    blocks = []
    for layer in range(4, 8):
        idx = {int(m.group(1)) for k in sd if (m := re.match(rf"{layer}\.(\d+)\.", k))}
        blocks.append(len(idx))
    kind = "bottleneck" if "4.0.conv3.weight" in sd else "basic"
    arch = _RESNETS.get((kind, tuple(blocks)))
    if arch is None:
        raise CheckpointError(f"{where}: backbone is not a torchvision ResNet ({kind} blocks per layer {blocks})")
    norm = "batch" if "1.running_mean" in sd else "group"
    return arch, norm


def _strip(sd: dict[str, Tensor], prefix: str) -> dict[str, Tensor]:
    return {k[len(prefix):]: v for k, v in sd.items() if k.startswith(prefix)}


def _load_strict(net: nn.Module, sd: dict[str, Tensor], where: str) -> None:
    own = net.state_dict()
    for key in ("pool.pos_grid",):  # a fixed grid; formats that store it differently keep ours
        if key in own and key not in sd:
            sd = {**sd, key: own[key]}
    missing, unexpected = set(own) - set(sd), set(sd) - set(own)
    if missing or unexpected:
        raise CheckpointError(f"{where}: weights do not match the encoder: missing {sorted(missing)[:6]}, "
                              f"unexpected {sorted(unexpected)[:6]}")
    for k, v in sd.items():
        if tuple(own[k].shape) != tuple(v.shape):
            raise CheckpointError(f"{where}: key '{k}' has shape {tuple(v.shape)}, the encoder expects "
                                  f"{tuple(own[k].shape)}")
    net.load_state_dict(sd, strict=True)


def _channels(v: Any, where: str) -> list[float]:
    t = torch.as_tensor(v, dtype=torch.float64).flatten()
    if t.numel() not in (1, 3):
        raise CheckpointError(f"{where}: expected per-channel (3) or scalar image statistics, got {t.numel()} values")
    return t.tolist()


def _preprocess(spec: Any, *, input_hw: Any = None, resize_hw: Any = None, crop_hw: Any = None,
                mean: Any = (0.0, 0.0, 0.0), std: Any = (1.0, 1.0, 1.0)) -> ImagePreprocess:
    """The checkpoint's preprocessing with the spec's overrides (``input_size``, ``crop_size``, mean/std)."""
    return ImagePreprocess(
        input_hw=spec.input_size if spec.input_size is not None else input_hw,
        resize_hw=resize_hw,
        crop_hw=spec.crop_size if spec.crop_size is not None else crop_hw,
        mean=spec.mean if spec.mean is not None else mean,
        std=spec.std if spec.std is not None else std,
        flip_vertical=spec.flip_vertical,
    )


def _select(cameras: list[str], wanted: str, where: str) -> list[str]:
    if not wanted:
        return cameras
    if wanted not in cameras:
        raise ConfigError(f"{where}: camera {wanted!r} not found; the policy's cameras are {cameras}")
    return [wanted]


# ----------------------------------------------------------------------------------------------- LeRobot


def read_lerobot(path: Path, spec: Any) -> list[EncoderParts]:
    """A LeRobot policy folder, through lerobot itself (:mod:`pipeline.encoders.lerobot`)."""
    from pipeline.encoders.lerobot import read_lerobot as through_lerobot

    return through_lerobot(path, spec)


# ------------------------------------------------------------------------------------ robomimic VisualCore


def _visual_core(sd: dict[str, Tensor], prefix: str, input_hw: Any, where: str) -> VisualEncoder:
    """Map a robomimic ``VisualCore`` (``backbone.nets``, ``pool``, ``nets.<i>`` Linear) onto VisualEncoder."""
    core = _strip(sd, prefix)
    backbone = _strip(core, "backbone.nets.")
    if "0.conv.weight" in backbone:
        raise CheckpointError(f"{where}: CoordConv backbones (input_coord_conv) are not supported")
    arch, norm = infer_resnet(backbone, where)
    mapped = {f"backbone.{k}": v for k, v in backbone.items()}
    num_kp, temperature = None, 1.0
    if "pool.nets.weight" in core:
        num_kp = int(core["pool.nets.weight"].shape[0])
        mapped["pool.nets.weight"], mapped["pool.nets.bias"] = core["pool.nets.weight"], core["pool.nets.bias"]
    elif not any(k.startswith("pool.") for k in core):
        raise CheckpointError(f"{where}: VisualCore without a SpatialSoftmax pool is not supported")
    if "pool.temperature" in core:
        temperature = float(core["pool.temperature"].flatten()[0])
    linears = sorted(int(m.group(1)) for k, v in core.items()
                     if (m := re.match(r"nets\.(\d+)\.weight$", k)) and v.ndim == 2)
    feature_dim = None
    if linears:
        i = linears[-1]
        mapped["out.weight"], mapped["out.bias"] = core[f"nets.{i}.weight"], core[f"nets.{i}.bias"]
        feature_dim = int(core[f"nets.{i}.weight"].shape[0])
    net = VisualEncoder(resnet_trunk(arch, norm), input_hw, num_kp=num_kp, feature_dim=feature_dim,
                        out_relu=False, temperature=temperature)
    _load_strict(net, mapped, where)
    return net


def _rgb_keys(sd: dict[str, Tensor], pattern: str) -> dict[str, str]:
    """{obs key: VisualCore prefix} for every state-dict key matching ``<pattern>(<key>).backbone.nets.0.weight``."""
    out: dict[str, str] = {}
    for k in sd:
        if m := re.match(rf"^({pattern})([^.]+)\.backbone\.nets\.0\.weight$", k):
            out.setdefault(m.group(2), f"{m.group(1)}{m.group(2)}.")
    return out


def read_diffusion_policy(path: Path, spec: Any) -> list[EncoderParts]:
    """Cheng Chi's diffusion_policy ``.ckpt`` (hybrid image policy): the obs encoder of each rgb key."""
    payload = load_checkpoint(path, allow_pickle=spec.allow_pickle)
    if not isinstance(payload, dict) or "state_dicts" not in payload:
        raise CheckpointError(f"file '{path}': not a diffusion_policy workspace checkpoint (no 'state_dicts')")
    sds = payload["state_dicts"]
    name = "ema_model" if (spec.use_ema and "ema_model" in sds) else "model"
    if name not in sds:
        raise CheckpointError(f"file '{path}': state_dicts has no 'model' (keys {sorted(sds)})")
    sd = sds[name]
    keys = _rgb_keys(sd, r"obs_encoder\.obs_nets\.")
    if not keys:
        raise CheckpointError(f"file '{path}', key 'state_dicts.{name}': no robomimic obs encoder "
                              "('obs_encoder.obs_nets.<key>.backbone'); only the hybrid image policy is supported")
    cfg = payload.get("cfg")
    shape_meta = _cfg_get(cfg, "policy.shape_meta") or _cfg_get(cfg, "shape_meta") or {}
    crop = _cfg_get(cfg, "policy.crop_shape")
    if _cfg_get(cfg, "policy.eval_fixed_crop") is False and crop is not None:
        log.info("%s: eval_fixed_crop is false (robomimic crops at random even at eval): using a centre crop", path)
    parts = []
    for cam in _select(sorted(keys), spec.camera, f"file '{path}'"):
        shape = ((shape_meta.get("obs") or {}).get(cam) or {}).get("shape")
        input_hw = spec.input_size or (shape[1:] if shape else None)
        if input_hw is None:
            raise CheckpointError(f"file '{path}': no shape_meta for {cam!r} in the checkpoint's cfg; set input_size")
        crop_hw = spec.crop_size or crop
        where = f"file '{path}', key 'state_dicts.{name}.{keys[cam]}*'"
        net = _visual_core(sd, keys[cam], crop_hw or input_hw, where)
        mean, std = [0.0] * 3, [1.0] * 3
        scale, offset = sd.get(f"normalizer.params_dict.{cam}.scale"), sd.get(f"normalizer.params_dict.{cam}.offset")
        if scale is not None and offset is not None:
            # LinearNormalizer: x * scale + offset == (x - mean) / std.
            s, o = _channels(scale, where), _channels(offset, where)
            mean, std = [-b / a for a, b in zip(s, o, strict=True)], [1.0 / a for a in s]
        else:
            log.warning("%s: no normalizer entry for %s: feeding [0, 1] images", path, cam)
        pre = _preprocess(spec, input_hw=input_hw, crop_hw=crop_hw, mean=mean, std=std)
        parts.append(EncoderParts(net, pre, cam, path))
    return parts


def _cfg_get(cfg: Any, dotted: str) -> Any:
    """A value from a plain dict or an OmegaConf DictConfig, resolved to plain Python; None if absent."""
    if cfg is None:
        return None
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf

        if isinstance(cfg, DictConfig | ListConfig):
            value = OmegaConf.select(cfg, dotted, default=None)
            return OmegaConf.to_container(value, resolve=True) if isinstance(value, DictConfig | ListConfig) else value
    except ImportError:
        pass
    node = cfg
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def read_robomimic(path: Path, spec: Any) -> list[EncoderParts]:
    """A robomimic ``.pth`` checkpoint: the ``VisualCore`` of each rgb observation."""
    ckpt = load_checkpoint(path, allow_pickle=spec.allow_pickle)
    if not isinstance(ckpt, dict) or "model" not in ckpt:
        raise CheckpointError(f"file '{path}': not a robomimic checkpoint (no 'model' key)")
    sd = ckpt["model"]
    keys = _rgb_keys(sd, r"(?:.*\.)?nets\.obs\.obs_nets\.") or _rgb_keys(sd, r".*obs_nets\.")
    if not keys:
        raise CheckpointError(f"file '{path}', key 'model': no VisualCore ('...obs_nets.<key>.backbone.nets.*')")
    config = ckpt.get("config")
    config = json.loads(config) if isinstance(config, str) else (config or {})
    rgb_cfg = ((config.get("observation") or {}).get("encoder") or {}).get("rgb") or {}
    crop = _robomimic_crop(rgb_cfg)
    shapes = (ckpt.get("shape_metadata") or {}).get("all_shapes") or {}
    parts = []
    for cam in _select(sorted(keys), spec.camera, f"file '{path}'"):
        shape = shapes.get(cam)
        input_hw = spec.input_size or (list(shape)[1:] if shape is not None else None)
        if input_hw is None:
            raise CheckpointError(f"file '{path}': no shape_metadata for {cam!r}; set input_size")
        crop_hw = spec.crop_size or crop
        net = _visual_core(sd, keys[cam], crop_hw or input_hw, f"file '{path}', key 'model.{keys[cam]}*'")
        norm = (ckpt.get("obs_normalization_stats") or {}).get(cam)
        if norm is not None:
            log.warning("%s: obs_normalization_stats for %s are not applied to images", path, cam)
        parts.append(EncoderParts(net, _preprocess(spec, input_hw=input_hw, crop_hw=crop_hw), cam, path))
    return parts


def _robomimic_crop(rgb_cfg: dict) -> list[int] | None:
    classes = rgb_cfg.get("obs_randomizer_class")
    kwargs = rgb_cfg.get("obs_randomizer_kwargs") or {}
    if isinstance(classes, list):  # robomimic >= 0.4: a list of randomizers and of their kwargs
        for cls, kw in zip(classes, kwargs if isinstance(kwargs, list) else [kwargs] * len(classes), strict=False):
            if cls == "CropRandomizer":
                return [int(kw["crop_height"]), int(kw["crop_width"])]
        return None
    if classes == "CropRandomizer":
        return [int(kwargs["crop_height"]), int(kwargs["crop_width"])]
    return None


# ------------------------------------------------------------------------------- torchvision, TorchScript


def read_torchvision(path: Path, spec: Any) -> list[EncoderParts]:
    """A torchvision ResNet state dict (``conv1``, ``bn1``, ``layer1..4``, ``fc``): the pooled feature."""
    sd = load_checkpoint(path, allow_pickle=spec.allow_pickle)
    if isinstance(sd, dict) and isinstance(sd.get("state_dict"), dict):
        sd = sd["state_dict"]
    if not isinstance(sd, dict) or not all(isinstance(v, Tensor) for v in sd.values()):
        raise CheckpointError(f"file '{path}': expected a state dict of tensors")
    sd = {k.removeprefix("module."): v for k, v in sd.items()}
    rename = {"conv1.": "0.", "bn1.": "1.", "layer1.": "4.", "layer2.": "5.", "layer3.": "6.", "layer4.": "7."}
    trunk = {}
    for k, v in sd.items():
        if k.startswith("fc."):
            continue
        for old, new in rename.items():
            if k.startswith(old):
                trunk[new + k[len(old):]] = v
                break
        else:
            raise CheckpointError(f"file '{path}': key '{k}' is not part of a torchvision ResNet")
    arch, norm = infer_resnet(trunk, f"file '{path}'")
    net = VisualEncoder(resnet_trunk(arch, norm), spec.input_size or (224, 224), use_pool=False)
    _load_strict(net, {f"backbone.{k}": v for k, v in trunk.items()}, f"file '{path}'")
    pre = _preprocess(spec, mean=IMAGENET_MEAN, std=IMAGENET_STD)
    return [EncoderParts(net, pre, spec.camera, path)]


def read_torchscript(path: Path, spec: Any) -> list[EncoderParts]:
    """A TorchScript module taking the preprocessed [B, 3, h, w] image (ImageNet statistics by default)."""
    if not path.is_file():
        raise MissingInputError(f"TorchScript file '{path}' does not exist")
    try:
        module = torch.jit.load(str(path), map_location="cpu")
    except RuntimeError as exc:
        raise CheckpointError(f"file '{path}': not a TorchScript archive ({str(exc).splitlines()[0]})") from exc
    pre = _preprocess(spec, mean=IMAGENET_MEAN, std=IMAGENET_STD)
    return [EncoderParts(module, pre, spec.camera, path)]


def read_policy(path: Path, spec: Any) -> list[EncoderParts]:
    """Our ``policy`` stage's checkpoint folder: the BC policy's own encoder and preprocessing."""
    from pipeline.policy import BCPolicy

    policy = BCPolicy.load(path)
    pre = policy.net.preprocess
    if any(v is not None for v in (spec.input_size, spec.crop_size, spec.mean, spec.std)) or spec.flip_vertical:
        cfg = pre.config()
        pre = _preprocess(spec, input_hw=cfg["input_hw"], resize_hw=cfg["resize_hw"], crop_hw=cfg["crop_hw"],
                          mean=cfg["mean"], std=cfg["std"])
    return [EncoderParts(policy.net.encoder, pre, spec.camera, path / "model.safetensors")]


READERS = {
    "policy": read_policy,
    "lerobot": read_lerobot,
    "diffusion_policy": read_diffusion_policy,
    "robomimic": read_robomimic,
    "torchvision": read_torchvision,
    "torchscript": read_torchscript,
}
