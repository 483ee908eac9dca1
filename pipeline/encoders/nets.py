"""The torch modules every encoder format maps onto: image preprocessing, ResNet trunk, spatial softmax.

One module family covers the policies we read: a LeRobot ``DiffusionRgbEncoder``, the robomimic
``VisualCore`` inside Cheng Chi's diffusion_policy and robomimic checkpoints, a plain torchvision ResNet
and our own BC policy's encoder all are "ResNet trunk -> spatial softmax -> flatten -> linear
(-> ReLU)". :class:`VisualEncoder` uses LeRobot's attribute names (``backbone``, ``pool.nets``,
``pool.pos_grid``, ``out``), so a LeRobot state dict loads by stripping a prefix and the other formats
by renaming keys (see ``pipeline.encoders.formats``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torchvision
from torch import Tensor, nn
from torchvision.transforms import InterpolationMode
from torchvision.transforms import functional as TF

from safeset.errors import ConfigError

TAPS = ("feature", "pooled")


def resnet_trunk(arch: str = "resnet18", norm: str = "group") -> nn.Sequential:
    """A torchvision ResNet without its average pool and classifier (``children()[:-2]``).

    Args:
        arch: a torchvision ResNet constructor name (``resnet18``, ``resnet34``, ``resnet50``...).
        norm: ``"group"`` replaces every BatchNorm2d by GroupNorm(C // 16, C), as Diffusion Policy and
            LeRobot do; ``"batch"`` keeps BatchNorm (used in eval mode with its running statistics).

    Returns:
        ``nn.Sequential`` indexed 0..7: conv1, bn1, relu, maxpool, layer1..layer4. Weights are random:
        nothing is downloaded.
    """
    if not arch.startswith("resnet") or not hasattr(torchvision.models, arch):
        raise ConfigError(f"backbone must be a torchvision ResNet name such as 'resnet18', got {arch!r}")
    if norm not in ("group", "batch"):
        raise ValueError(f"norm must be 'group' or 'batch', got {norm!r}")
    model = getattr(torchvision.models, arch)(weights=None)
    trunk = nn.Sequential(*(list(model.children())[:-2]))
    if norm == "group":
        _replace_batchnorm(trunk)
    return trunk


def _replace_batchnorm(module: nn.Module) -> None:
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d):
            setattr(module, name, nn.GroupNorm(num_groups=child.num_features // 16, num_channels=child.num_features))
        else:
            _replace_batchnorm(child)


class SpatialSoftmax(nn.Module):
    """Soft arg-max keypoints of a feature map (Finn et al. 2016), as in robomimic and LeRobot.

    An optional 1x1 convolution maps C channels to K keypoint maps; each map is softmax-normalised over
    its H*W positions and the expected (x, y) on a [-1, 1] grid is its keypoint.
    """

    def __init__(self, input_shape: Sequence[int], num_kp: int | None = 32, temperature: float = 1.0) -> None:
        super().__init__()
        c, h, w = (int(v) for v in input_shape)
        self._in_h, self._in_w = h, w
        self.nets = nn.Conv2d(c, num_kp, kernel_size=1) if num_kp is not None else None
        self.num_kp = int(num_kp) if num_kp is not None else c
        # A float, not a buffer, so LeRobot state dicts (which have none) load strictly.
        self.temperature = float(temperature)
        # numpy linspace, as LeRobot and robomimic build the grid (torch.linspace differs in the last ulp).
        pos_x, pos_y = np.meshgrid(np.linspace(-1.0, 1.0, w), np.linspace(-1.0, 1.0, h))
        grid = np.stack([pos_x.reshape(-1), pos_y.reshape(-1)], axis=1)
        self.register_buffer("pos_grid", torch.from_numpy(grid).float())

    def forward(self, features: Tensor) -> Tensor:  # [B, C, H, W] -> [B, K, 2]
        if self.nets is not None:
            features = self.nets(features)
        flat = features.reshape(-1, self._in_h * self._in_w)
        if self.temperature != 1.0:
            flat = flat / self.temperature
        attention = torch.softmax(flat, dim=-1)
        return (attention @ self.pos_grid).view(-1, self.num_kp, 2)


def feature_map_shape(backbone: nn.Module, input_hw: Sequence[int], channels: int = 3) -> tuple[int, int, int]:
    """(C, H, W) of ``backbone``'s output for one ``input_hw`` image (a dry run in eval mode)."""
    was_training = backbone.training
    backbone.eval()
    with torch.no_grad():
        shape = backbone(torch.zeros(1, channels, int(input_hw[0]), int(input_hw[1]))).shape[1:]
    backbone.train(was_training)
    return int(shape[0]), int(shape[1]), int(shape[2])


class VisualEncoder(nn.Module):
    """Backbone -> spatial softmax -> flatten -> linear (-> ReLU): an image feature, with two taps.

    Taps: ``"feature"`` is what the policy sees (the linear output, after the ReLU when the policy has
    one); ``"pooled"`` is the global average of the backbone's last feature map (512-d for ResNet-18,
    the paper's choice). Without a spatial softmax (a plain ResNet) both taps are the pooled feature.
    """

    def __init__(self, backbone: nn.Sequential, input_hw: Sequence[int], num_kp: int | None = 32,
                 feature_dim: int | None = 64, out_relu: bool = True, temperature: float = 1.0,
                 use_pool: bool = True) -> None:
        super().__init__()
        self.backbone = backbone
        self.input_hw = (int(input_hw[0]), int(input_hw[1]))
        fmap = feature_map_shape(backbone, self.input_hw)
        self.backbone_channels = fmap[0]
        self.pool = SpatialSoftmax(fmap, num_kp, temperature) if use_pool else None
        flat_dim = self.pool.num_kp * 2 if self.pool is not None else fmap[0]
        self.out = nn.Linear(flat_dim, feature_dim) if (use_pool and feature_dim is not None) else None
        self.relu = nn.ReLU() if (self.out is not None and out_relu) else None
        self.feature_dim = self.out.out_features if self.out is not None else flat_dim

    def dim(self, tap: str = "feature") -> int:
        """Length of the ``tap`` feature."""
        if tap not in TAPS:
            raise ValueError(f"tap must be one of {list(TAPS)}, got {tap!r}")
        return self.backbone_channels if (tap == "pooled" or self.pool is None) else self.feature_dim

    def forward(self, x: Tensor, tap: str = "feature") -> Tensor:  # [B, 3, h, w] -> [B, D]
        fmap = self.backbone(x)
        if tap == "pooled" or self.pool is None:
            return fmap.mean(dim=(-2, -1))
        if tap != "feature":
            raise ValueError(f"tap must be one of {list(TAPS)}, got {tap!r}")
        z = torch.flatten(self.pool(fmap), start_dim=1)
        if self.out is not None:
            z = self.out(z)
        if self.relu is not None:
            z = self.relu(z)
        return z


class ImagePreprocess(nn.Module):
    """uint8 HWC images -> the float CHW tensor a policy's vision backbone receives.

    Order (LeRobot's and diffusion_policy's): [0, 1] floats -> optional vertical flip -> resize to the
    policy's declared input size (what its dataset pipeline did) -> per-channel ``(x - mean) / std``
    (the policy's processor statistics) -> optional resize (LeRobot ``resize_shape``) -> crop (random in
    training, centre at inference).
    """

    def __init__(self, *, input_hw: Sequence[int] | None = None, resize_hw: Sequence[int] | None = None,
                 crop_hw: Sequence[int] | None = None, mean: Sequence[float] = (0.0, 0.0, 0.0),
                 std: Sequence[float] = (1.0, 1.0, 1.0), flip_vertical: bool = False) -> None:
        super().__init__()
        self.input_hw = _hw(input_hw)
        self.resize_hw = _hw(resize_hw)
        self.crop_hw = _hw(crop_hw)
        self.flip_vertical = bool(flip_vertical)
        mean_t = torch.as_tensor(np.asarray(mean, np.float32).reshape(-1, 1, 1))
        std_t = torch.as_tensor(np.asarray(std, np.float32).reshape(-1, 1, 1))
        if mean_t.shape[0] not in (1, 3) or std_t.shape[0] not in (1, 3):
            raise ValueError(f"mean/std need 1 or 3 channels, got {list(mean)} / {list(std)}")
        if not torch.all(std_t > 0):
            raise ValueError(f"std must be positive, got {list(std)}")
        self.register_buffer("mean", mean_t)
        self.register_buffer("std", std_t)

    @property
    def output_hw(self) -> tuple[int, int] | None:
        """(H, W) of the output, or None when it follows the input size."""
        return self.crop_hw or self.resize_hw or self.input_hw

    def config(self) -> dict:
        """The JSON-able settings (mean/std as lists)."""
        return {"input_hw": self.input_hw, "resize_hw": self.resize_hw, "crop_hw": self.crop_hw,
                "mean": self.mean.flatten().tolist(), "std": self.std.flatten().tolist(),
                "flip_vertical": self.flip_vertical}

    def forward(self, images: Tensor, random_crop: bool = False,
                generator: torch.Generator | None = None) -> Tensor:  # [B, H, W, 3] uint8 -> [B, 3, h, w]
        if images.dtype != torch.uint8 or images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"images must be uint8 [B, H, W, 3], got {images.dtype} {tuple(images.shape)}")
        x = images.permute(0, 3, 1, 2).float() / 255.0
        if self.flip_vertical:
            x = x.flip(-2)
        if self.input_hw is not None and tuple(x.shape[-2:]) != self.input_hw:
            x = _resize(x, self.input_hw)
        x = (x - self.mean) / self.std
        if self.resize_hw is not None:
            x = _resize(x, self.resize_hw)
        if self.crop_hw is not None:
            x = random_crops(x, self.crop_hw, generator) if random_crop else TF.center_crop(x, list(self.crop_hw))
        return x


def random_crops(x: Tensor, crop_hw: tuple[int, int], generator: torch.Generator | None = None) -> Tensor:
    """An independent random crop per image: [B, C, H, W] -> [B, C, h, w]."""
    h, w = crop_hw
    H, W = x.shape[-2:]
    if h > H or w > W:
        raise ValueError(f"crop {crop_hw} is larger than the image {(H, W)}")
    tops = torch.randint(0, H - h + 1, (x.shape[0],), generator=generator).tolist()
    lefts = torch.randint(0, W - w + 1, (x.shape[0],), generator=generator).tolist()
    return torch.stack([x[i, :, t:t + h, s:s + w] for i, (t, s) in enumerate(zip(tops, lefts, strict=True))])


def _resize(x: Tensor, hw: tuple[int, int]) -> Tensor:
    # torchvision.transforms.Resize's defaults, which LeRobot's DiffusionRgbEncoder uses.
    return TF.resize(x, list(hw), interpolation=InterpolationMode.BILINEAR, antialias=True)


def _hw(v: Sequence[int] | None) -> tuple[int, int] | None:
    if v is None:
        return None
    vals = tuple(int(a) for a in v)
    if len(vals) != 2 or min(vals) <= 0:
        raise ValueError(f"an image size must be two positive integers (H, W), got {v!r}")
    return vals  # type: ignore[return-value]
