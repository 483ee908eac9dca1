"""Frozen encoders: parity with the policies' own image features, and safe loading."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
from torch import nn  # noqa: E402

from pipeline.encoders import CheckpointError, EncoderSpec, PickleRefusedError, load_encoder, load_encoders  # noqa: E402
from pipeline.encoders.nets import resnet_trunk  # noqa: E402
from safeset.errors import ConfigError  # noqa: E402

# Our embedding vs the policy's internal feature: float32 round-off of the same operations.
PARITY_ATOL = 1e-5



def _images(n: int, h: int, w: int, seed: int = 0) -> np.ndarray:
    # Smooth random images: uniform noise makes every spatial-softmax keypoint sit at the centre.
    rng = np.random.default_rng(seed)
    low = rng.uniform(0, 255, (n, h // 8 + 1, w // 8 + 1, 3))
    big = np.kron(low, np.ones((1, 8, 8, 1)))[:, :h, :w]
    return np.clip(big + rng.normal(0, 20, big.shape), 0, 255).astype(np.uint8)


# ------------------------------------------------------------------------------------------------ LeRobot


def _lerobot_policy(tmp_path: Path, shape: tuple[int, int, int], **kw):
    pytest.importorskip("lerobot")
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.diffusion.processor_diffusion import make_diffusion_pre_post_processors

    torch.manual_seed(0)
    cfg = DiffusionConfig(
        input_features={"observation.image": PolicyFeature(type=FeatureType.VISUAL, shape=shape),
                        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(4,))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(3,))},
        n_obs_steps=1, horizon=8, n_action_steps=1, down_dims=(16, 32), num_inference_steps=1,
        pretrained_backbone_weights=None, device="cpu", push_to_hub=False, **kw)
    policy = DiffusionPolicy(cfg)
    stats = {"observation.image": {"mean": torch.tensor([0.45, 0.5, 0.55]).view(3, 1, 1),
                                   "std": torch.tensor([0.2, 0.25, 0.3]).view(3, 1, 1)},
             "observation.state": {"min": torch.zeros(4), "max": torch.ones(4)},
             "action": {"min": -torch.ones(3), "max": torch.ones(3)}}
    pre, _ = make_diffusion_pre_post_processors(cfg, stats)
    folder = tmp_path / "lerobot_policy"
    policy.save_pretrained(folder)
    pre.save_pretrained(folder)
    return policy.eval(), pre, folder


def _policy_features(policy, pre, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rgb_encoder output and the pooled backbone map, captured while the policy selects an action."""
    feats, fmaps = [], []
    h1 = policy.diffusion.rgb_encoder.register_forward_hook(lambda m, i, o: feats.append(o.detach().clone()))
    h2 = policy.diffusion.rgb_encoder.backbone.register_forward_hook(
        lambda m, i, o: fmaps.append(o.detach().mean(dim=(-2, -1))))
    for img in images:
        policy.reset()
        obs = {"observation.image": torch.from_numpy(img).permute(2, 0, 1).float() / 255.0,
               "observation.state": torch.zeros(4)}
        policy.select_action(pre(obs))
    h1.remove()
    h2.remove()
    return torch.cat(feats).numpy(), torch.cat(fmaps).numpy()


@pytest.mark.parametrize("shape,kw", [((3, 64, 64), {"crop_shape": (56, 56)}),  # legacy: crop only
                                      ((3, 72, 72), {"resize_shape": (64, 64), "crop_ratio": 0.875})])
def test_lerobot_parity(tmp_path: Path, shape, kw) -> None:
    policy, pre, folder = _lerobot_policy(tmp_path, shape, **kw)
    images = _images(2, shape[1], shape[2])
    ref_feat, ref_pooled = _policy_features(policy, pre, images)
    assert np.abs(ref_feat).max() > 0.0  # the ReLU did not zero the whole feature
    enc = load_encoder(EncoderSpec(kind="lerobot", path=str(folder)))
    ours = enc.embed(images)
    assert ours.dtype == np.float32 and ours.shape == ref_feat.shape == (2, 64)
    np.testing.assert_allclose(ours, ref_feat, atol=PARITY_ATOL)
    pooled = load_encoder(EncoderSpec(kind="lerobot", path=str(folder), tap="pooled"))
    np.testing.assert_allclose(pooled.embed(images), ref_pooled, atol=PARITY_ATOL)
    assert pooled.dim == 512
    assert enc.weights_hash == __import__("hashlib").sha256((folder / "model.safetensors").read_bytes()).hexdigest()
    assert enc.encoder_id == "lerobot:lerobot_policy[observation.image]:feature"
    # The policy's declared input size is enforced: other image sizes are resized to it first.
    assert enc.embed(_images(1, 40, 40)).shape == (1, 64)


def test_lerobot_missing_camera_is_named(tmp_path: Path) -> None:
    _, _, folder = _lerobot_policy(tmp_path, (3, 64, 64), crop_shape=(56, 56))
    with pytest.raises(ConfigError, match="observation.image"):
        load_encoder(EncoderSpec(kind="lerobot", path=str(folder), camera="observation.images.top"))


def _act_policy(tmp_path: Path, shape: tuple[int, int, int]):
    pytest.importorskip("lerobot")
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.act.processor_act import make_act_pre_post_processors

    torch.manual_seed(0)
    cfg = ACTConfig(
        input_features={"observation.images.wrist": PolicyFeature(type=FeatureType.VISUAL, shape=shape),
                        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(4,))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(3,))},
        chunk_size=4, n_action_steps=4, dim_model=32, n_heads=2, dim_feedforward=64, n_encoder_layers=1,
        n_decoder_layers=1, use_vae=False, pretrained_backbone_weights=None, device="cpu", push_to_hub=False)
    policy = ACTPolicy(cfg)
    stats = {"observation.images.wrist": {"mean": torch.tensor([0.45, 0.5, 0.55]).view(3, 1, 1),
                                          "std": torch.tensor([0.2, 0.25, 0.3]).view(3, 1, 1)},
             "observation.state": {"mean": torch.zeros(4), "std": torch.ones(4)},
             "action": {"mean": torch.zeros(3), "std": torch.ones(3)}}
    pre, _ = make_act_pre_post_processors(cfg, stats)
    folder = tmp_path / "act_policy"
    policy.save_pretrained(folder)
    pre.save_pretrained(folder)
    return policy.eval(), pre, folder


def test_lerobot_act_parity(tmp_path: Path) -> None:
    """ACT: the mean image token and the pooled layer4 map, as captured while ACT selects an action."""
    policy, pre, folder = _act_policy(tmp_path, (3, 64, 64))
    images = _images(2, 64, 64)
    tokens, fmaps = [], []
    h1 = policy.model.encoder_img_feat_input_proj.register_forward_hook(
        lambda m, i, o: tokens.append(o.detach().mean(dim=(-2, -1))))
    h2 = policy.model.backbone.register_forward_hook(
        lambda m, i, o: fmaps.append(o["feature_map"].detach().mean(dim=(-2, -1))))
    for img in images:
        policy.reset()
        obs = {"observation.images.wrist": torch.from_numpy(img).permute(2, 0, 1).float() / 255.0,
               "observation.state": torch.zeros(4)}
        policy.select_action(pre(obs))
    h1.remove()
    h2.remove()
    enc = load_encoder(EncoderSpec(kind="lerobot", path=str(folder)))
    ours = enc.embed(images)
    assert ours.shape == (2, 32) and enc.dim == 32
    np.testing.assert_allclose(ours, torch.cat(tokens).numpy(), atol=PARITY_ATOL)
    pooled = load_encoder(EncoderSpec(kind="lerobot", path=str(folder), tap="pooled"))
    np.testing.assert_allclose(pooled.embed(images), torch.cat(fmaps).numpy(), atol=PARITY_ATOL)
    assert enc.encoder_id == "lerobot:act_policy[observation.images.wrist]:feature"


def test_lerobot_folder_errors_are_named(tmp_path: Path) -> None:
    _, _, folder = _lerobot_policy(tmp_path, (3, 64, 64), crop_shape=(56, 56))
    with pytest.raises(ConfigError, match="crop_size does not apply"):
        load_encoder(EncoderSpec(kind="lerobot", path=str(folder), crop_size=(48, 48)))
    cfg = json.loads((folder / "config.json").read_text())
    (folder / "config.json").write_text(json.dumps({**cfg, "pretrained_backbone_weights": "ResNet18_Weights.IMAGENET1K_V1"}))
    with pytest.raises(CheckpointError, match="nothing is downloaded"):
        load_encoder(EncoderSpec(kind="lerobot", path=str(folder)))
    (folder / "config.json").write_text(json.dumps({**cfg, "type": "pi0"}))
    with pytest.raises(CheckpointError, match="'pi0' is not supported"):
        load_encoder(EncoderSpec(kind="lerobot", path=str(folder)))
    (folder / "config.json").write_text(json.dumps(cfg))
    (folder / "policy_preprocessor.json").unlink()
    with pytest.raises(FileNotFoundError, match="policy_preprocessor.json"):
        load_encoder(EncoderSpec(kind="lerobot", path=str(folder)))


# -------------------------------------------------------------------------- robomimic-style VisualCore


class _RobomimicSpatialSoftmax(nn.Module):
    """robomimic's SpatialSoftmax semantics: keypoint conv, softmax(f / T), sum(pos * attention)."""

    def __init__(self, c: int, h: int, w: int, num_kp: int, temperature: float) -> None:
        super().__init__()
        self.nets = nn.Conv2d(c, num_kp, kernel_size=1)
        self.register_buffer("temperature", torch.tensor([temperature]))
        px, py = np.meshgrid(np.linspace(-1.0, 1.0, w), np.linspace(-1.0, 1.0, h))
        self.register_buffer("pos_x", torch.from_numpy(px.reshape(1, -1)).float())
        self.register_buffer("pos_y", torch.from_numpy(py.reshape(1, -1)).float())
        self.num_kp, self.hw = num_kp, h * w

    def forward(self, f):
        att = torch.softmax(self.nets(f).reshape(-1, self.hw) / self.temperature, dim=-1)
        xy = torch.cat([(self.pos_x * att).sum(1, keepdim=True), (self.pos_y * att).sum(1, keepdim=True)], 1)
        return xy.view(-1, self.num_kp, 2)


class _Conv(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.nets = resnet_trunk("resnet18", "group")

    def forward(self, x):
        return self.nets(x)


class _VisualCore(nn.Module):
    """The module layout of robomimic's VisualCore: backbone, pool, and nets = [backbone, pool, flatten, linear]."""

    def __init__(self, crop_hw: tuple[int, int], num_kp: int = 8, feature_dim: int = 16) -> None:
        super().__init__()
        self.backbone = _Conv()
        with torch.no_grad():
            c, h, w = self.backbone(torch.zeros(1, 3, *crop_hw)).shape[1:]
        self.pool = _RobomimicSpatialSoftmax(c, h, w, num_kp, temperature=0.7)
        self.nets = nn.Sequential(self.backbone, self.pool, nn.Flatten(1), nn.Linear(num_kp * 2, feature_dim))

    def forward(self, x):
        return self.nets(x)


def _robomimic_reference(core: _VisualCore, images: np.ndarray, crop_hw, scale=1.0, offset=0.0) -> np.ndarray:
    x = torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255.0 * scale + offset
    H, W = x.shape[-2:]
    top, left = int(round((H - crop_hw[0]) / 2.0)), int(round((W - crop_hw[1]) / 2.0))
    with torch.no_grad():
        return core.eval()(x[:, :, top:top + crop_hw[0], left:left + crop_hw[1]]).numpy()


def _diffusion_policy_ckpt(path: Path, core: _VisualCore, key: str, cfg_obj) -> None:
    sd = {f"obs_encoder.obs_nets.{key}.{k}": v for k, v in core.state_dict().items()}
    sd[f"normalizer.params_dict.{key}.scale"] = torch.tensor([2.0])
    sd[f"normalizer.params_dict.{key}.offset"] = torch.tensor([-1.0])
    sd["model.some_unet_weight"] = torch.zeros(3)
    torch.save({"cfg": cfg_obj, "state_dicts": {"model": sd, "ema_model": sd}, "pickles": {}}, path)


def _chi_cfg(key: str, crop_hw):
    omegaconf = pytest.importorskip("omegaconf")
    return omegaconf.OmegaConf.create({
        "shape_meta": {"obs": {key: {"shape": [3, 48, 48], "type": "rgb"}, "agent_pos": {"shape": [2]}}},
        "policy": {"shape_meta": "${shape_meta}", "crop_shape": list(crop_hw), "eval_fixed_crop": True}})


def test_diffusion_policy_ckpt_needs_opt_in_and_matches(tmp_path: Path, caplog) -> None:
    torch.manual_seed(1)
    key, crop = "image", (40, 40)
    core = _VisualCore(crop)
    ckpt = tmp_path / "latest.ckpt"
    _diffusion_policy_ckpt(ckpt, core, key, _chi_cfg(key, crop))
    with pytest.raises(PickleRefusedError, match="allow_pickle"):
        load_encoder(EncoderSpec(kind="diffusion_policy", path=str(ckpt)))
    with caplog.at_level(logging.WARNING, logger="safeset.encoders"):
        enc = load_encoder(EncoderSpec(kind="diffusion_policy", path=str(ckpt), allow_pickle=True))
    assert any("full pickle" in r.message for r in caplog.records)
    images = _images(3, 48, 48, seed=2)
    ref = _robomimic_reference(core, images, crop, scale=2.0, offset=-1.0)
    np.testing.assert_allclose(enc.embed(images), ref, atol=PARITY_ATOL)
    assert enc.dim == 16 and enc.encoder_id == "diffusion_policy:latest.ckpt[image]:feature"


class _Boom:
    """A pickle payload that would create a file when unpickled: weights-only loading must not run it."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_pickled_checkpoint_refused_without_opt_in(tmp_path: Path) -> None:
    marker = tmp_path / "code_ran"
    bad = tmp_path / "resnet.pth"
    torch.save({"conv1.weight": torch.zeros(64, 3, 7, 7), "evil": _Boom(marker)}, bad)
    for kind in ("torchvision", "robomimic", "diffusion_policy"):
        with pytest.raises(PickleRefusedError, match="allow_pickle"):
            load_encoder(EncoderSpec(kind=kind, path=str(bad)))
    assert not marker.exists()


def test_robomimic_pth_matches(tmp_path: Path) -> None:
    torch.manual_seed(2)
    key, crop = "robot0_eye_in_hand_image", (40, 40)
    core = _VisualCore(crop)
    prefix = f"policy.nets.encoder.nets.obs.obs_nets.{key}."
    sd = {prefix + k: v for k, v in core.state_dict().items()}
    sd["policy.nets.mlp._model.0.weight"] = torch.zeros(4, 4)
    config = {"algo_name": "bc", "observation": {"encoder": {"rgb": {
        "obs_randomizer_class": "CropRandomizer",
        "obs_randomizer_kwargs": {"crop_height": crop[0], "crop_width": crop[1]}}}}}
    ckpt = tmp_path / "model_epoch_100.pth"
    torch.save({"model": sd, "config": json.dumps(config), "algo_name": "bc",
                "shape_metadata": {"all_shapes": {key: [3, 48, 48], "robot0_eef_pos": [3]}}}, ckpt)
    enc = load_encoder(EncoderSpec(kind="robomimic", path=str(ckpt)))  # weights-only: no opt-in needed
    images = _images(2, 48, 48, seed=3)
    np.testing.assert_allclose(enc.embed(images), _robomimic_reference(core, images, crop), atol=PARITY_ATOL)
    # robomimic images from the raw HDF5 are upside down: flip_vertical feeds the policy what it saw.
    flipped = load_encoder(EncoderSpec(kind="robomimic", path=str(ckpt), flip_vertical=True))
    np.testing.assert_allclose(flipped.embed(images[:, ::-1].copy()), enc.embed(images), atol=PARITY_ATOL)


# ------------------------------------------------------------------------------ torchvision, TorchScript


def test_torchvision_resnet18_pooled_feature(tmp_path: Path) -> None:
    import torchvision

    torch.manual_seed(3)
    model = torchvision.models.resnet18(weights=None).eval()
    with torch.no_grad():  # non-trivial BatchNorm statistics
        for m in model.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 1.5)
    path = tmp_path / "resnet18.pth"
    torch.save(model.state_dict(), path)
    enc = load_encoder(EncoderSpec(kind="torchvision", path=str(path), tap="pooled"))
    images = _images(2, 64, 64, seed=4)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    x = (torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255.0 - mean) / std
    model.fc = nn.Identity()
    with torch.no_grad():
        ref = model(x).numpy()
    np.testing.assert_allclose(enc.embed(images), ref, atol=PARITY_ATOL)
    assert enc.dim == 512
    # A safetensors copy loads the same.
    from safetensors.torch import save_file

    save_file({k: v.contiguous() for k, v in torch.load(path, weights_only=True).items()}, tmp_path / "r.safetensors")
    enc2 = load_encoder(EncoderSpec(kind="torchvision", path=str(tmp_path / "r.safetensors")))
    np.testing.assert_allclose(enc2.embed(images), ref, atol=PARITY_ATOL)


def test_torchscript_module(tmp_path: Path) -> None:
    torch.manual_seed(4)
    net = nn.Sequential(nn.Conv2d(3, 4, 3, stride=2), nn.ReLU(), nn.AdaptiveAvgPool2d(1), nn.Flatten()).eval()
    path = tmp_path / "enc.pt"
    torch.jit.script(net).save(str(path))
    spec = EncoderSpec(kind="torchscript", path=str(path), mean=(0.5, 0.5, 0.5), std=(0.5, 0.5, 0.5),
                       crop_size=(24, 24))
    enc = load_encoder(spec)
    images = _images(2, 32, 32, seed=5)
    x = (torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255.0 - 0.5) / 0.5
    with torch.no_grad():
        ref = net(x[:, :, 4:28, 4:28]).numpy()
    np.testing.assert_allclose(enc.embed(images), ref, atol=PARITY_ATOL)
    with pytest.raises(ConfigError, match="tap"):
        load_encoders(EncoderSpec(kind="torchscript", path=str(path), tap="pooled"))


def test_bad_inputs_are_named(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="'resnet50x'"):
        EncoderSpec(kind="resnet50x")  # type: ignore[arg-type]
    with pytest.raises(FileNotFoundError, match="nothing.pth"):
        load_encoder(EncoderSpec(kind="torchvision", path=str(tmp_path / "nothing.pth")))
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pth"):
        load_encoder(EncoderSpec(kind="torchvision", path=str(junk)))
    torch.save({"foo.weight": torch.zeros(3)}, tmp_path / "other.pth")
    with pytest.raises(CheckpointError, match="other.pth.: key .foo.weight"):
        load_encoder(EncoderSpec(kind="torchvision", path=str(tmp_path / "other.pth")))
    path = tmp_path / "r18.pth"
    import torchvision

    torch.save(torchvision.models.resnet18(weights=None).state_dict(), path)
    enc = load_encoder(EncoderSpec(kind="torchvision", path=str(path)))
    with pytest.raises(ValueError, match="uint8"):
        enc.embed(np.zeros((1, 32, 32, 3), np.float32))
