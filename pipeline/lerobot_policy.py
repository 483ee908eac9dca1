"""A LeRobot policy folder run as the evaluated policy, through lerobot itself.

The policy is loaded with lerobot's ``from_pretrained`` and fed through its own saved pre- and
post-processors (``policy_preprocessor.json`` / ``policy_postprocessor.json``: normalisation, batching,
device). ``select_action`` keeps lerobot's own action queue, so action chunking and the receding horizon
are the policy's (``n_action_steps`` of each predicted chunk are executed before it predicts again); call
:meth:`LeRobotPolicy.reset` at the start of every episode.

The observation is built from what every world gives: the camera image and the eef pose and gripper. Where
they go in the policy's ``observation.state`` is a :class:`StateLayout`, the same indices the demos stage
reads from a LeRobot dataset (``demos.lerobot``). The action must be in the demos' convention (eef twist
[v, omega] and then the gripper), as for the trained BC policy.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.encoders.safe_load import CheckpointError, load_json
from safeset.errors import ConfigError, MissingInputError

STATE_KEY = "observation.state"
ORIENTATION_FORMATS = ("quat_xyzw", "quat_wxyz", "axis_angle")


@dataclass
class StateLayout:
    """Where the eef pose and gripper go in a LeRobot policy's `observation.state` (the layout of the dataset
    it was trained on: the same indices as `demos.lerobot`)."""

    position_indices: list[int] = field(default_factory=lambda: [0, 1, 2])
    """Indices of the eef position (x, y, z), metres, in the world (robot base) frame."""
    orientation_indices: list[int] = field(default_factory=lambda: [3, 4, 5, 6])
    """Indices of the eef orientation, in `orientation_format`."""
    orientation_format: str = "quat_xyzw"
    """One of "quat_xyzw", "quat_wxyz" (4 indices) or "axis_angle" (3 indices, rotation vector, radians)."""
    gripper_indices: list[int] = field(default_factory=list)
    """Indices of the gripper state (the world's gripper command, in order)."""

    def __post_init__(self) -> None:
        if self.orientation_format not in ORIENTATION_FORMATS:
            raise ConfigError(f"state_layout.orientation_format must be one of {ORIENTATION_FORMATS}, got "
                              f"{self.orientation_format!r}")
        n_rot = 3 if self.orientation_format == "axis_angle" else 4
        if len(self.orientation_indices) != n_rot or len(self.position_indices) != 3:
            raise ConfigError(f"state_layout needs 3 position_indices and {n_rot} orientation_indices for "
                              f"{self.orientation_format}, got {self.position_indices} / {self.orientation_indices}")

    def indices(self) -> list[int]:
        return [*self.position_indices, *self.orientation_indices, *self.gripper_indices]

    def fill(self, world_from_eef: np.ndarray, gripper: np.ndarray, dim: int) -> np.ndarray:
        """State vectors [B, dim] float32 from eef poses [B, 4, 4] and gripper states [B, G]."""
        from scipy.spatial.transform import Rotation

        B = len(world_from_eef)
        gripper = np.asarray(gripper, np.float64).reshape(B, -1)
        if gripper.shape[1] < len(self.gripper_indices):
            raise ConfigError(f"state_layout.gripper_indices has {len(self.gripper_indices)} entries but the world "
                              f"gives {gripper.shape[1]} gripper values")
        state = np.zeros((B, dim), np.float64)
        state[:, self.position_indices] = world_from_eef[:, :3, 3]
        rot = Rotation.from_matrix(world_from_eef[:, :3, :3])
        if self.orientation_format == "axis_angle":
            state[:, self.orientation_indices] = rot.as_rotvec()
        else:
            q = rot.as_quat()  # xyzw
            state[:, self.orientation_indices] = q if self.orientation_format == "quat_xyzw" else q[:, [3, 0, 1, 2]]
        state[:, self.gripper_indices] = gripper[:, :len(self.gripper_indices)]
        return state.astype(np.float32)


class LeRobotPolicy:
    """``act_batch(images, world_from_eef, gripper) -> actions [B, A]`` for a LeRobot policy folder.

    ``stateful``: lerobot keeps the observation history and the action queue inside the policy, so a batch
    must be the same episodes on every step: evaluate runs such a policy one episode at a time.
    """

    stateful = True

    def __init__(self, policy: Any, pre: Any, post: Any, image_key: str, image_shape: tuple[int, int, int],
                 state_dim: int, layout: StateLayout, flip_vertical: bool = False) -> None:
        from pipeline.encoders.nets import ImagePreprocess

        self.policy, self.pre, self.post = policy, pre, post
        self.image_key, self.state_dim, self.layout = image_key, state_dim, layout
        self.to_float = ImagePreprocess(input_hw=image_shape[1:], flip_vertical=flip_vertical)  # [0, 1], resized

    @classmethod
    def load(cls, folder: str | Path, layout: StateLayout, camera: str = "", flip_vertical: bool = False
             ) -> LeRobotPolicy:
        """Load ``folder`` (config.json, model.safetensors, the processor files) with lerobot; ``camera``
        picks the image feature when the policy has several (it is then the only one it may have)."""
        folder = Path(folder)
        cfg_file = folder / "config.json"
        for name in ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"):
            if not (folder / name).is_file():
                raise MissingInputError(f"LeRobot policy folder '{folder}' has no {name} (save the policy and its "
                                        "pre/post-processors with save_pretrained)")
        cfg = load_json(cfg_file)
        feats = cfg.get("input_features", {})
        images = [k for k, ft in feats.items() if ft.get("type") == "VISUAL"]
        if len(images) != 1 or (camera and camera not in images):
            raise ConfigError(f"file '{cfg_file}': evaluate gives the policy one camera; its image features are "
                              f"{images}" + (f" (camera {camera!r})" if camera else ""))
        other = sorted(k for k, ft in feats.items() if ft.get("type") not in ("VISUAL", "STATE"))
        if other or (STATE_KEY not in feats and any(ft.get("type") == "STATE" for ft in feats.values())):
            raise ConfigError(f"file '{cfg_file}': input features {other or sorted(feats)} cannot be observed in "
                              f"evaluate's world (it gives one camera and {STATE_KEY})")
        state_dim = int(feats[STATE_KEY]["shape"][0]) if STATE_KEY in feats else 0
        if state_dim:
            idx = layout.indices()
            if len(set(idx)) != len(idx) or max(idx) >= state_dim:
                raise ConfigError(f"file '{cfg_file}': {STATE_KEY} has {state_dim} entries; policy.state_layout "
                                  f"indices {idx} must be distinct and below that")
            missing = sorted(set(range(state_dim)) - set(idx))
            if missing:
                raise ConfigError(f"file '{cfg_file}': {STATE_KEY} entries {missing} are neither eef pose nor "
                                  "gripper in policy.state_layout; evaluate's world cannot observe them")
        from lerobot.policies.factory import get_policy_class
        from lerobot.processor import PolicyProcessorPipeline
        from lerobot.processor.converters import (
            batch_to_transition,
            policy_action_to_transition,
            transition_to_batch,
            transition_to_policy_action,
        )

        try:
            policy = get_policy_class(cfg.get("type")).from_pretrained(str(folder), local_files_only=True)
            pre = PolicyProcessorPipeline.from_pretrained(str(folder), config_filename="policy_preprocessor.json",
                                                          local_files_only=True, to_transition=batch_to_transition,
                                                          to_output=transition_to_batch)
            post = PolicyProcessorPipeline.from_pretrained(str(folder), config_filename="policy_postprocessor.json",
                                                           local_files_only=True,
                                                           to_transition=policy_action_to_transition,
                                                           to_output=transition_to_policy_action)
        except Exception as e:  # lerobot raises many kinds (draccus, safetensors, missing keys)
            raise CheckpointError(f"LeRobot policy folder '{folder}': lerobot could not load it: {e}") from e
        shape = tuple(int(v) for v in feats[images[0]]["shape"])
        return cls(policy.to("cpu").eval(), pre, post, images[0], shape, state_dim, layout, flip_vertical)

    def reset(self) -> None:
        """Clear the observation history and the action queue (at the start of an episode)."""
        self.policy.reset()

    def act_batch(self, images: np.ndarray, world_from_eef: np.ndarray, gripper: np.ndarray) -> np.ndarray:
        """Actions [B, A] (float64, unnormalised by the policy's post-processor) for images [B, H, W, 3] uint8,
        eef poses [B, 4, 4] and gripper states [B, G]."""
        import torch

        with torch.no_grad():
            obs = {self.image_key: self.to_float(torch.from_numpy(np.ascontiguousarray(images)))}
            if self.state_dim:
                obs[STATE_KEY] = torch.from_numpy(self.layout.fill(np.asarray(world_from_eef, np.float64), gripper,
                                                                   self.state_dim))
            action = self.post(self.policy.select_action(self.pre(obs)))
        return action.double().cpu().numpy().reshape(len(images), -1)

    def act(self, image: np.ndarray, world_from_eef: np.ndarray, gripper: float | np.ndarray) -> np.ndarray:
        """One action [A] for one image [H, W, 3] uint8, pose [4, 4] and gripper state."""
        return self.act_batch(image[None], np.asarray(world_from_eef)[None], np.atleast_1d(gripper)[None])[0]
