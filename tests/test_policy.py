"""The BC policy: training, checkpoint round trip, inference API, and its encoder as a frozen encoder."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from pipeline.encoders import EncoderSpec, load_encoder  # noqa: E402
from pipeline.policy import (  # noqa: E402
    BCModelConfig,
    BCPolicy,
    BCTrainConfig,
    augment,
    frames_of,
    jitter_and_blur,
    state_vector,
    train_bc,
)
from safeset.errors import ConfigError  # noqa: E402

SMALL = BCModelConfig(resize=None, crop=(40, 40), num_keypoints=8, feature_dim=16, hidden=(32,))
PARITY_ATOL = 1e-5



@pytest.fixture(scope="module")
def trained(tiny_synthetic, tmp_path_factory):
    _, ds = tiny_synthetic
    names = [e.name for e in ds.episodes]
    train, val = frames_of(ds, names[:2], SMALL.state), frames_of(ds, names[2:], SMALL.state)
    cfg = BCTrainConfig(steps=6, batch_size=8, head_steps=150, head_batch_size=16, head_lr=3e-3, log_every=3,
                        threads=1)
    policy, history = train_bc(train, val, SMALL, cfg, progress=False)
    folder = tmp_path_factory.mktemp("bc")
    policy.save(folder)
    return ds, policy, history, folder


def test_train_history_and_loss_decreases(trained) -> None:
    _, _, history, _ = trained
    assert [r["phase"] for r in history][:2] == ["end_to_end", "end_to_end"]
    assert history[-1]["phase"] == "head" and history[-1]["step"] == 6 + 150
    assert all(r["val_loss"] is not None and np.isfinite(r["val_loss"]) for r in history)
    assert history[-1]["train_loss"] < history[0]["train_loss"]


def test_act_api_and_roundtrip(trained) -> None:
    ds, policy, _, folder = trained
    ep = ds.episodes[2]
    a = policy.act(ep.images[3], ep.world_from_eef[3], ep.gripper[3])
    assert a.shape == (7,) and a.dtype == np.float64 and np.all(np.isfinite(a))
    batch = policy.act_batch(ep.images, ep.world_from_eef, ep.gripper)
    np.testing.assert_allclose(batch[3], a, atol=1e-6)
    loaded = BCPolicy.load(folder)
    np.testing.assert_array_equal(loaded.act_batch(ep.images, ep.world_from_eef, ep.gripper), batch)
    assert policy.act(ep.images[3], ep.world_from_eef[3], float(ep.gripper[3, 0])).shape == (7,)
    cfg = json.loads((folder / "config.json").read_text())
    assert cfg["format"] == "safeset.bc_policy" and cfg["image_hw"] == [48, 48] and cfg["action_dim"] == 7


def test_policy_encoder_is_what_the_policy_sees(trained) -> None:
    ds, policy, _, folder = trained
    images = np.asarray(ds.episodes[0].images)
    enc = load_encoder(EncoderSpec(kind="policy", path=str(folder)))
    with torch.no_grad():
        ref = policy.net.features(torch.from_numpy(images)).numpy()
    np.testing.assert_allclose(enc.embed(images), ref, atol=PARITY_ATOL)
    assert enc.dim == SMALL.feature_dim and enc.encoder_id == f"policy:{folder.name}:feature"
    pooled = load_encoder(EncoderSpec(kind="policy", path=str(folder), tap="pooled"))
    assert pooled.dim == 512


def test_state_vector_layout() -> None:
    T = np.eye(4)[None].repeat(2, 0)
    T[1, :3, 3] = [1.0, 2.0, 3.0]
    s = state_vector(T, np.array([[0.5], [0.25]]), ("position", "rotation", "gripper"))
    assert s.shape == (2, 10)
    np.testing.assert_allclose(s[1], [1, 2, 3, 1, 0, 0, 0, 1, 0, 0.25])


def test_bad_config_and_checkpoint(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="velocity"):
        BCModelConfig(state=("velocity",))
    with pytest.raises(ConfigError, match="-1"):
        BCTrainConfig(steps=-1)
    with pytest.raises(FileNotFoundError, match="config.json"):
        BCPolicy.load(tmp_path)


def _gray(x: np.ndarray) -> np.ndarray:  # ITU-R 601 luma, as torchvision's rgb_to_grayscale
    return 0.2989 * x[..., 0] + 0.587 * x[..., 1] + 0.114 * x[..., 2]


def test_jitter_and_blur_against_references() -> None:
    """Each op against its definition: brightness scales, contrast blends with the mean grey, saturation with the
    pixel's grey, and the blur is scipy's Gaussian filter (radius ceil(3 sigma), mirrored borders)."""
    from scipy.ndimage import gaussian_filter

    x = torch.from_numpy(np.random.default_rng(0).integers(0, 256, (1, 20, 24, 3), dtype=np.uint8))
    g = x[0].numpy().astype(float)
    ones, no_blur = torch.ones(1, 3), torch.zeros(1)

    def run(factors, sigma=0.0):
        y = jitter_and_blur(x, torch.tensor([factors], dtype=torch.float32), torch.tensor([sigma]))
        assert y.dtype == torch.uint8 and y.shape == x.shape
        return y[0].numpy().astype(float)

    np.testing.assert_array_equal(jitter_and_blur(x, ones, no_blur), x)
    assert np.abs(run([1.3, 1, 1]) - np.clip(1.3 * g, 0, 255)).max() <= 1
    assert np.abs(run([0.7, 1, 1]) - 0.7 * g).max() <= 1
    assert np.abs(run([1, 0.5, 1]) - np.clip(0.5 * g + 0.5 * _gray(g).mean(), 0, 255)).max() <= 1.5
    assert np.abs(run([1, 1, 0.5]) - (0.5 * g + 0.5 * _gray(g)[..., None])).max() <= 1
    ref = np.stack([gaussian_filter(g[..., c], 1.3, radius=4, mode="mirror") for c in range(3)], -1)
    assert np.abs(run([1, 1, 1], 1.3) - ref).max() <= 1


def test_augment_draws_per_frame_and_is_seeded() -> None:
    x = torch.from_numpy(np.random.default_rng(1).integers(0, 256, (1, 16, 16, 3), dtype=np.uint8)).repeat(4, 1, 1, 1)
    assert augment(x, 0.0, 0.0) is x  # off: the frames as they are, and no random numbers drawn
    a = augment(x, 0.2, 1.5, torch.Generator().manual_seed(3))
    b = augment(x, 0.2, 1.5, torch.Generator().manual_seed(3))
    np.testing.assert_array_equal(a, b)
    assert len({a[i].numpy().tobytes() for i in range(4)}) == 4  # four equal frames, four different draws
    assert not torch.equal(a, x) and a.dtype == torch.uint8 and a.shape == x.shape


def test_augmented_training_differs_and_is_recorded(tiny_synthetic) -> None:
    _, ds = tiny_synthetic
    names = [e.name for e in ds.episodes]
    train, val = frames_of(ds, names[:2], SMALL.state), frames_of(ds, names[2:], SMALL.state)
    base = BCTrainConfig(steps=3, batch_size=4, head_steps=2, log_every=3, threads=1)
    plain, _ = train_bc(train, val, SMALL, base, progress=False)
    again, _ = train_bc(train, val, SMALL, base, progress=False)
    aug_cfg = dataclasses.replace(base, color_jitter=0.2, blur_sigma=1.5)
    aug, _ = train_bc(train, val, SMALL, aug_cfg, progress=False)
    w = "encoder.backbone.0.weight"  # the first convolution: what the augmented frames reach first
    assert torch.equal(plain.net.state_dict()[w], again.net.state_dict()[w])
    assert not torch.equal(plain.net.state_dict()[w], aug.net.state_dict()[w])
    assert aug.config["train"]["color_jitter"] == 0.2 and aug.config["train"]["blur_sigma"] == 1.5
    with pytest.raises(ConfigError, match="color_jitter"):
        BCTrainConfig(color_jitter=1.0)
    with pytest.raises(ConfigError, match="blur_sigma"):
        BCTrainConfig(blur_sigma=-0.5)


def test_policy_stage(tiny_synthetic, tmp_path: Path) -> None:
    from pipeline.demo_store import write_demo_store
    from stages.policy import PolicyConfig, run

    _, ds = tiny_synthetic
    store = tmp_path / "demos.zarr"
    names = [e.name for e in ds.episodes]
    write_demo_store(dataclasses.replace(ds, train=names[:1], calib=names[1:2], test=names[2:]), store)
    cfg = PolicyConfig(demos=store, out_dir=tmp_path / "policy", model=SMALL,
                       train=BCTrainConfig(steps=2, batch_size=4, head_steps=4, log_every=1))
    out = run(cfg)
    assert out == cfg.out_dir
    model_dir = out / "model"
    for f in ("config.json", "model.safetensors", "encoder.json"):
        assert (model_dir / f).is_file()
    metrics = json.loads((tmp_path / "policy" / "metrics.json").read_text())
    assert metrics["trained"] and metrics["train_frames"] == 12 and metrics["calib_frames"] == 12  # test unseen
    assert (metrics["train_episodes"], metrics["calib_episodes"]) == (1, 1)
    assert len(metrics["calib_action_rmse"]) == 7
    info = json.loads((model_dir / "config.json").read_text())["dataset"]
    assert (info["train_episodes"], info["calib_episodes"]) == (names[:1], names[1:2])
    assert (tmp_path / "policy" / "loss_train.csv").read_text().startswith("step,train_loss")
    pointer = json.loads((model_dir / "encoder.json").read_text())
    assert pointer["spec"]["kind"] == "policy" and pointer["trained_here"]
    # Pointing the stage at an existing checkpoint records it instead of training.
    cfg2 = PolicyConfig(demos=store, out_dir=tmp_path / "external", checkpoint=str(model_dir),
                        checkpoint_kind="policy")
    pointer2 = json.loads((run(cfg2) / "model" / "encoder.json").read_text())
    assert not pointer2["trained_here"] and pointer2["weights_hash"] == pointer["weights_hash"]
    assert not json.loads((tmp_path / "external" / "metrics.json").read_text())["trained"]


def test_policy_stage_keeps_its_old_folder_when_it_fails(tmp_path: Path) -> None:
    """The stage writes its whole folder at once: a checkpoint that does not load leaves the old output as it was."""
    from stages.policy import PolicyConfig, run

    out = tmp_path / "policy"
    (out / "model").mkdir(parents=True)
    (out / "metrics.json").write_text('{"old": true}')
    (out / "model" / "encoder.json").write_text("{}")
    with pytest.raises(Exception, match="nope"):
        run(PolicyConfig(demos=tmp_path / "demos.zarr", out_dir=out, checkpoint=str(tmp_path / "nope.pt"),
                         checkpoint_kind="torchscript"))
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*")) == ["metrics.json", "model", "model/encoder.json"]
    assert (out / "metrics.json").read_text() == '{"old": true}'
    assert [p.name for p in tmp_path.iterdir()] == ["policy"]  # no temporary folder left


def test_policy_checkpoint_inside_out_dir_is_refused(tmp_path: Path) -> None:
    from safeset.errors import ConfigError
    from stages.policy import PolicyConfig, run

    with pytest.raises(ConfigError, match="inside policy.out_dir"):
        run(PolicyConfig(demos=tmp_path / "demos.zarr", out_dir=tmp_path / "policy",
                         checkpoint=str(tmp_path / "policy" / "model"), checkpoint_kind="policy"))
