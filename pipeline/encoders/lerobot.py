"""LeRobot policies as frozen encoders, through lerobot itself.

The folder is loaded with lerobot's own ``from_pretrained`` (config, safetensors weights) and its own
preprocessor (``policy_preprocessor.json`` + state files: the normalizer statistics). An embedding is
captured with forward hooks on the policy's vision modules while those modules run, so the resize, crop
and normalisation are lerobot's, not a re-implementation:

- ``diffusion``: the image is normalised by the processor's normalizer step and goes through
  ``policy.diffusion.rgb_encoder`` (one per camera with ``use_separate_rgb_encoder_per_camera``), which
  resizes and centre-crops it in eval mode. ``feature`` is that encoder's output (what the diffusion head
  is conditioned on); ``pooled`` is the global average of its ``backbone`` feature map.
- ``act``: the normalised image goes through ``policy.model.backbone`` and
  ``encoder_img_feat_input_proj``, as ACT's forward does. ``feature`` is the mean over the image tokens the
  transformer receives (``dim_model``); ``pooled`` is the global average of the backbone's ``layer4`` map.

Nothing is downloaded: the folder must be local and its config must not ask for pretrained backbone
weights that are not in it (lerobot would fetch them from torchvision).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

from torch import Tensor, nn

from pipeline.encoders.formats import EncoderParts, _preprocess, _select
from pipeline.encoders.safe_load import CheckpointError, load_json
from safeset.errors import ConfigError, MissingInputError

log = logging.getLogger("safeset.encoders")

PREPROCESSOR_FILE = "policy_preprocessor.json"


class LeRobotVision(nn.Module):
    """One camera's vision path of a LeRobot policy: processor normalisation, the policy's own modules, and
    the tapped feature read by a forward hook.

    Args:
        normalize: [B, 3, H, W] images in [0, 1] -> what the policy's vision modules receive.
        run: runs the policy's vision modules on the normalised images (the hooked modules fire inside).
        tapped: the module whose output the hook captures.
        reduce: that output -> the feature [B, D].
        modules: the policy modules ``run`` uses (kept as children: eval mode, frozen parameters).
    """

    def __init__(self, normalize: Callable[[Tensor], Tensor], run: Callable[[Tensor], Any], tapped: nn.Module,
                 reduce: Callable[[Any], Tensor], modules: dict[str, nn.Module]) -> None:
        super().__init__()
        self.policy_modules = nn.ModuleDict(modules)
        self._normalize, self._run, self._reduce = normalize, run, reduce
        self._captured: list[Tensor] = []
        tapped.register_forward_hook(lambda _m, _i, out: self._captured.append(self._reduce(out)))

    def forward(self, x: Tensor) -> Tensor:  # [B, 3, H, W] in [0, 1] -> [B, D]
        self._captured.clear()
        self._run(self._normalize(x))
        if len(self._captured) != 1:
            raise RuntimeError(f"the tapped module ran {len(self._captured)} times for one batch, not once")
        return self._captured.pop()


def _spatial_mean(out: Any) -> Tensor:
    fmap = out["feature_map"] if isinstance(out, dict) else out
    return fmap.mean(dim=(-2, -1))


def _processor_normalizers(path: Path) -> list[Any]:
    """The saved preprocessor's normalizer steps (lerobot's NormalizerProcessorStep), loaded once per folder."""
    from lerobot.processor import NormalizerProcessorStep

    from pipeline.lerobot_policy import load_processor

    if not (path / PREPROCESSOR_FILE).is_file():
        raise MissingInputError(
            f"LeRobot policy folder '{path}' has no {PREPROCESSOR_FILE}: save the policy's preprocessor beside it "
            "(lerobot >= 0.4 does; older checkpoints: lerobot's migrate_policy_normalization script)")
    steps = [s for s in load_processor(path, PREPROCESSOR_FILE).steps if isinstance(s, NormalizerProcessorStep)]
    if not steps:
        log.info("%s: the preprocessor has no normalizer step: images reach the policy unnormalised", path)
    return steps


def _normalize_camera(steps: list[Any], cam: str) -> Callable[[Tensor], Tensor]:
    """The image normalisation of camera ``cam`` through the normalizer ``steps``."""
    from lerobot.processor.converters import create_transition
    from lerobot.processor.core import TransitionKey

    def normalize(x: Tensor) -> Tensor:
        for step in steps:
            x = step(create_transition(observation={cam: x}))[TransitionKey.OBSERVATION][cam]
        return x

    return normalize


def read_lerobot(path: Path, spec: Any) -> list[EncoderParts]:
    """A LeRobot ``diffusion`` or ``act`` policy folder: one :class:`EncoderParts` per camera, already tapped
    (``spec.tap``); ``spec.camera`` picks one camera."""
    cfg_file, weights = path / "config.json", path / "model.safetensors"
    for f in (cfg_file, weights):
        if not f.is_file():
            raise MissingInputError(f"LeRobot policy folder '{path}' has no {f.name}")
    cfg = load_json(cfg_file)
    kind = cfg.get("type")
    if kind not in ("diffusion", "act"):
        raise CheckpointError(f"file '{cfg_file}': policy type {kind!r} is not supported as an encoder (diffusion, "
                              "act)")
    if cfg.get("pretrained_backbone_weights"):
        # from_pretrained builds the torchvision backbone first, which would download these weights.
        raise CheckpointError(f"file '{cfg_file}': pretrained_backbone_weights is "
                              f"{cfg['pretrained_backbone_weights']!r}; nothing is downloaded here: set it to null "
                              "(the trained weights are in model.safetensors)")
    for name in ("crop_size", "mean", "std"):
        if getattr(spec, name) is not None:
            raise ConfigError(f"encoder option {name} does not apply to a LeRobot policy: its own processor and "
                              f"vision modules crop and normalise ('{path}')")
    images = [k for k, ft in cfg.get("input_features", {}).items() if ft.get("type") == "VISUAL"]
    if not images:
        raise CheckpointError(f"file '{cfg_file}': input_features has no VISUAL feature")
    cams = _select(images, spec.camera, f"file '{cfg_file}'")

    from pipeline.lerobot_policy import load_policy_module

    try:
        policy = load_policy_module(path, kind)
    except Exception as e:  # lerobot raises many kinds (draccus, safetensors, missing keys)
        raise CheckpointError(f"LeRobot policy folder '{path}': lerobot could not load it: {e}") from e
    normalizers = _processor_normalizers(path)
    parts = []
    for cam in cams:
        normalize = _normalize_camera(normalizers, cam)
        if kind == "diffusion":
            rgb = policy.diffusion.rgb_encoder
            enc = rgb[images.index(cam)] if isinstance(rgb, nn.ModuleList) else rgb
            tapped, reduce = (enc, lambda out: out) if spec.tap == "feature" else (enc.backbone, _spatial_mean)
            net = LeRobotVision(normalize, enc, tapped, reduce, {"rgb_encoder": enc})
        else:
            backbone, proj = policy.model.backbone, policy.model.encoder_img_feat_input_proj

            def run(x: Tensor, backbone: nn.Module = backbone, proj: nn.Module = proj) -> Tensor:
                return proj(backbone(x)["feature_map"])  # as ACT's forward does

            tapped = proj if spec.tap == "feature" else backbone
            net = LeRobotVision(normalize, run, tapped, _spatial_mean, {"backbone": backbone, "proj": proj})
        shape = cfg["input_features"][cam]["shape"]
        parts.append(EncoderParts(net, _preprocess(spec, input_hw=shape[1:]), cam, weights, tapped=True))
    return parts
