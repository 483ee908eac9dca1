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
