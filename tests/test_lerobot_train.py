"""policy.kind diffusion | act: the demo store through lerobot's dataset writer, lerobot's policy training."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

torch = pytest.importorskip("torch")
pytest.importorskip("lerobot")

from pipeline.demo_store import read_demo_store  # noqa: E402
from pipeline.lerobot_train import (  # noqa: E402
    IMAGE_KEY,
    LeRobotModelConfig,
    LeRobotPolicyOptions,
    LeRobotTrainConfig,
    write_dataset,
)

TINY_MODEL = LeRobotModelConfig(resize=(64, 64), crop=(56, 56), down_dims=(16, 32), dim_model=32, horizon=8,
                                n_action_steps=4, num_inference_steps=2, spatial_softmax_num_keypoints=8)


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    from pipeline.sources.synthetic import SyntheticConfig
    from stages import demos

    tmp = tmp_path_factory.mktemp("lerobot_train")
    syn = SyntheticConfig(n_demos=6, frames=16, width=32, height=32, supersample=1)
    demos.run(demos.DemosConfig(synthetic=syn, out=tmp / "demos.zarr", report_dir=tmp / "demos"))
    return tmp / "demos.zarr"


def test_the_demo_store_reads_back_through_lerobot(store: Path, tmp_path: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = read_demo_store(store)
    write_dataset(ds, list(ds.train), tmp_path / "ds", None)
    back = LeRobotDataset("safeset/demos", root=tmp_path / "ds")
    assert back.meta.fps == 10 and back.num_episodes == len(ds.train)
    row = 0
    for name in ds.train:
        ep = ds.episode(name)
        for t in (0, ep.length - 1):
            item = back[row + t]
            assert int(item["episode_index"]) == ds.train.index(name) and int(item["frame_index"]) == t
            img = (item[IMAGE_KEY].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
            np.testing.assert_array_equal(img, ep.images[t])
            state = item["observation.state"].numpy()
            np.testing.assert_allclose(state[:3], ep.world_from_eef[t][:3, 3], atol=1e-6)
            np.testing.assert_allclose(Rotation.from_quat(state[3:7]).as_matrix(), ep.world_from_eef[t][:3, :3],
                                       atol=1e-5)
            np.testing.assert_allclose(state[7:], np.ravel(ep.gripper[t]), atol=1e-6)
            np.testing.assert_allclose(item["action"].numpy(), ep.actions[t], atol=1e-6)
        row += ep.length
    assert row == back.num_frames


@pytest.mark.parametrize("kind", ["diffusion", "act"])
def test_policy_stage_trains_a_lerobot_policy_that_the_pipeline_runs(store: Path, tmp_path: Path, kind: str) -> None:
    from pipeline.encoders import EncoderSpec, load_encoder
    from pipeline.lerobot_policy import LeRobotPolicy, StateLayout
    from stages import policy

    opts = LeRobotPolicyOptions(model=TINY_MODEL, train=LeRobotTrainConfig(steps=40, batch_size=8, val_every=20))
    out = policy.run(policy.PolicyConfig(demos=store, out_dir=tmp_path / "policy", kind=kind, lerobot=opts))
    model = out / "model"
    for f in ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"):
        assert (model / f).is_file(), f
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["trained"] and metrics["kind"] == kind and metrics["steps"] == 40
    assert np.isfinite(metrics["final_val_loss"]) and metrics["train_time_s"] > 0
    curve = (out / "loss_train.csv").read_text().splitlines()
    assert len(curve) == 3  # header + steps 20 and 40
    assert json.loads((model / "config.json").read_text())["type"] == kind
    runner = json.loads((model / "runner.json").read_text())
    assert runner["kind"] == "lerobot" and runner["state_layout"]["gripper_indices"] == [7]
    # What evaluate and embed then load: the policy through lerobot, its vision feature through the hook.
    ds = read_demo_store(store)
    ep = ds.episode(ds.test[0])
    run = LeRobotPolicy.load(model, StateLayout(**runner["state_layout"]))
    run.reset()
    actions = np.stack([run.act(ep.images[t], ep.world_from_eef[t], ep.gripper[t]) for t in range(5)])
    assert actions.shape == (5, 7) and np.all(np.isfinite(actions))
    enc = load_encoder(EncoderSpec(kind="lerobot", path=str(model)))
    # diffusion: the projection of 8 keypoints (x, y); act: the mean image token (dim_model)
    assert enc.embed(ep.images[:2]).shape == (2, 16 if kind == "diffusion" else 32)


def _readme_full_size_runs() -> dict[str, dict[str, object]]:
    """The README's full-size `dvc exp run -n <name>-full -S key=value ...` commands: name -> {key: value}
    (values parsed as YAML, as DVC parses -S values)."""
    import shlex

    import yaml

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text().replace("\\\n", " ")
    runs = {}
    for line in text.splitlines():
        args = shlex.split(line.strip()) if line.strip().startswith("dvc exp run -n ") else []
        if args and args[4].endswith("-full"):
            assert all(flag == "-S" for flag in args[5::2]) and len(args) % 2 == 1, line
            runs[args[4]] = dict(a.split("=", 1) for a in args[6::2])
    return {name: {k: yaml.safe_load(v) for k, v in sets.items()} for name, sets in runs.items()}


@pytest.mark.parametrize("name", ["dp-full", "act-full"])
def test_the_readme_full_size_configurations_are_lerobots_sizes_and_train(store: Path, tmp_path: Path,
                                                                         name: str) -> None:
    """Each full-size command of the README, applied to params.yaml as DVC would, trains one step on the CPU
    and has the parameter count of lerobot's own default configuration (same features and chunks)."""
    import yaml
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    from stages import policy
    from stages.common import from_dict

    sets = _readme_full_size_runs()[name]
    params = yaml.safe_load((Path(__file__).resolve().parents[1] / "params.yaml").read_text())
    for key, value in sets.items():
        *path, leaf = key.split(".")
        node = params
        for part in path:
            node = node[part]
        assert leaf in node, key  # a typo in the README would otherwise be a silent new key
        node[leaf] = value
    cfg = from_dict(policy.PolicyConfig, params["policy"], f"README {name}")
    assert cfg.lerobot.train.device == "cuda" and cfg.lerobot.train.steps == 100_000
    cfg.demos, cfg.out_dir = store, tmp_path / "policy"
    cfg.lerobot.train.steps, cfg.lerobot.train.batch_size, cfg.lerobot.train.device = 1, 2, "cpu"
    out = policy.run(cfg)
    metrics = json.loads((out / "metrics.json").read_text())
    saved = PreTrainedConfig.from_pretrained(str(out / "model"))
    kind = saved.type
    defaults = PreTrainedConfig.get_choice_class(kind)(
        input_features=saved.input_features, output_features=saved.output_features, pretrained_backbone_weights=None,
        device="cpu", push_to_hub=False,
        **({"chunk_size": 16, "n_action_steps": 8} if kind == "act" else {}))
    reference = sum(p.numel() for p in get_policy_class(kind)(defaults).parameters())
    assert metrics["parameters"] == reference
    assert reference > (200e6 if kind == "diffusion" else 45e6)
    assert np.isfinite(metrics["final_val_loss"]) and metrics["device"] == "cpu"
    if kind == "diffusion":
        assert saved.noise_scheduler_type == "DDPM" and saved.num_inference_steps is None


def test_a_folder_trained_on_a_gpu_loads_on_the_cpu(store: Path, tmp_path: Path) -> None:
    """A policy saved with device cuda (config.json and the preprocessor's device step) loads for embed and
    evaluate on a machine without a GPU, and acts as the same policy saved for the CPU."""
    from pipeline.encoders import EncoderSpec, load_encoder
    from pipeline.lerobot_policy import LeRobotPolicy
    from pipeline.lerobot_train import state_layout
    from stages import policy

    opts = LeRobotPolicyOptions(model=TINY_MODEL, train=LeRobotTrainConfig(steps=2, batch_size=4, device="cpu"))
    out = policy.run(policy.PolicyConfig(demos=store, out_dir=tmp_path / "cpu", kind="act", lerobot=opts))
    gpu = tmp_path / "gpu"
    import shutil

    shutil.copytree(out / "model", gpu)
    cfg = json.loads((gpu / "config.json").read_text())
    (gpu / "config.json").write_text(json.dumps({**cfg, "device": "cuda"}))
    pre = json.loads((gpu / "policy_preprocessor.json").read_text())
    steps = [s for s in pre["steps"] if s.get("registry_name") == "device_processor"]
    assert steps
    for s in steps:
        s["config"]["device"] = "cuda"
    (gpu / "policy_preprocessor.json").write_text(json.dumps(pre))
    if not torch.cuda.is_available():  # what lerobot alone does with such a folder here
        from lerobot.processor import PolicyProcessorPipeline

        with pytest.raises(ValueError, match="device_processor"):
            PolicyProcessorPipeline.from_pretrained(str(gpu), config_filename="policy_preprocessor.json")

    ds = read_demo_store(store)
    ep = ds.episode(ds.test[0])
    layout = state_layout(1)
    actions = []
    for folder in (out / "model", gpu):
        run = LeRobotPolicy.load(folder, layout)
        assert next(run.policy.parameters()).device.type == "cpu"
        run.reset()
        actions.append(np.stack([run.act(ep.images[t], ep.world_from_eef[t], ep.gripper[t]) for t in range(3)]))
        actions.append(load_encoder(EncoderSpec(kind="lerobot", path=str(folder))).embed(ep.images[:2]))
    np.testing.assert_allclose(actions[2], actions[0], atol=1e-6)
    np.testing.assert_allclose(actions[3], actions[1], atol=1e-6)


def test_a_gpu_that_torch_does_not_see_is_a_clear_error() -> None:
    from pipeline.lerobot_train import resolve_device
    from safeset.errors import ConfigError

    assert resolve_device("cpu") == "cpu"
    assert resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ConfigError, match="device must be"):
        LeRobotTrainConfig(device="tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="torch sees no GPU"):
            resolve_device("cuda")
