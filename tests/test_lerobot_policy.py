"""pipeline.lerobot_policy: a LeRobot policy folder run as the evaluated policy, through lerobot."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.lerobot_policy import LeRobotPolicy, StateLayout
from safeset.errors import ConfigError

torch = pytest.importorskip("torch")
pytest.importorskip("lerobot")


def make_act_folder(folder: Path, image_hw: tuple[int, int] = (32, 32), state_dim: int = 7, chunk: int = 4,
                    seed: int = 0) -> Path:
    """A tiny untrained ACT policy for the synthetic demos' observations (one camera, eef position +
    quaternion) and actions (twist + gripper), saved with its processors: what a LeRobot user hands over."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.act.processor_act import make_act_pre_post_processors

    torch.manual_seed(seed)
    cfg = ACTConfig(
        input_features={"observation.images.wrist": PolicyFeature(type=FeatureType.VISUAL, shape=(3, *image_hw)),
                        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(state_dim,))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))},
        chunk_size=chunk, n_action_steps=chunk, dim_model=32, n_heads=2, dim_feedforward=64, n_encoder_layers=1,
        n_decoder_layers=1, use_vae=False, pretrained_backbone_weights=None, device="cpu", push_to_hub=False)
    policy = ACTPolicy(cfg)
    stats = {"observation.images.wrist": {"mean": torch.full((3, 1, 1), 0.5), "std": torch.full((3, 1, 1), 0.25)},
             "observation.state": {"mean": torch.zeros(state_dim), "std": torch.ones(state_dim)},
             "action": {"mean": torch.zeros(7), "std": torch.full((7,), 0.05)}}
    pre, post = make_act_pre_post_processors(cfg, stats)
    policy.save_pretrained(folder)
    pre.save_pretrained(folder)
    post.save_pretrained(folder)
    return folder


@pytest.mark.parametrize("fmt,idx", [("quat_xyzw", [3, 4, 5, 6]), ("quat_wxyz", [6, 5, 4, 3]),
                                     ("axis_angle", [5, 3, 4])])
def test_state_layout_places_the_pose_where_the_dataset_has_it(fmt: str, idx: list[int]) -> None:
    rng = np.random.default_rng(0)
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, :3, :3] = Rotation.random(5, random_state=1).as_matrix()
    T[:, :3, 3] = rng.normal(size=(5, 3))
    layout = StateLayout(position_indices=[0, 1, 2], orientation_indices=idx, orientation_format=fmt,
                         gripper_indices=[7] if fmt != "axis_angle" else [6])
    state = layout.fill(T, np.full((5, 1), 0.04), 8 if fmt != "axis_angle" else 7)
    np.testing.assert_allclose(state[:, :3], T[:, :3, 3], atol=1e-6)
    rot = state[:, idx]
    back = (Rotation.from_rotvec(rot) if fmt == "axis_angle"
            else Rotation.from_quat(rot if fmt == "quat_xyzw" else rot[:, [1, 2, 3, 0]]))
    np.testing.assert_allclose(back.as_matrix(), T[:, :3, :3], atol=1e-6)
    assert np.allclose(state[:, layout.gripper_indices], 0.04)


def test_actions_are_lerobots_own_with_its_chunking(tmp_path: Path) -> None:
    folder = make_act_folder(tmp_path / "act")
    ours = LeRobotPolicy.load(folder, StateLayout())
    # The reference: lerobot's own classes and processors on the same observation, by hand.
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    ref = ACTPolicy.from_pretrained(str(folder)).eval()
    pre, post = make_pre_post_processors(ref.config, pretrained_path=str(folder))
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (6, 32, 32, 3), dtype=np.uint8)
    T = np.tile(np.eye(4), (6, 1, 1))
    T[:, :3, 3] = rng.normal(size=(6, 3))
    chunks = []
    ours.policy.model.register_forward_hook(lambda m, i, o: chunks.append(1))
    ours.reset()
    ref.reset()
    for t in range(6):
        got = ours.act(images[t], T[t], np.zeros(1))
        state = torch.from_numpy(np.r_[T[t, :3, 3], 0.0, 0.0, 0.0, 1.0].astype(np.float32))
        obs = {"observation.images.wrist": torch.from_numpy(images[t]).permute(2, 0, 1).float() / 255.0,
               "observation.state": state}
        want = post(ref.select_action(pre(obs)))[0].double().numpy()
        np.testing.assert_allclose(got, want, atol=1e-5)
    assert len(chunks) == 2  # chunk 4, n_action_steps 4: the policy predicted at steps 0 and 4 only
    ours.reset()
    ours.act(images[0], T[0], np.zeros(1))
    assert len(chunks) == 3  # reset emptied the queue: a new episode predicts at once


def test_a_state_the_world_cannot_observe_is_one_clear_error(tmp_path: Path) -> None:
    folder = make_act_folder(tmp_path / "act", state_dim=9)  # e.g. two joint angles after the pose
    with pytest.raises(ConfigError, match=r"entries \[7, 8\] are neither eef pose nor gripper"):
        LeRobotPolicy.load(folder, StateLayout())
    LeRobotPolicy.load(folder, StateLayout(gripper_indices=[7, 8]))  # laid out: fine
