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

from pathlib import Path
from typing import Any

import numpy as np

from pipeline.encoders.safe_load import CheckpointError, load_json
from pipeline.state_layout import StateLayout
from safeset.errors import ConfigError, MissingInputError

STATE_KEY = "observation.state"


def _device_overrides(folder: Path, config_filename: str, device: str) -> dict:
    """lerobot's processor overrides that put a saved pipeline's device steps on ``device`` (a policy trained on
    a GPU saves ``"cuda"`` there, which would not load on a machine without one)."""
    steps = load_json(folder / config_filename).get("steps", [])
    if any(s.get("registry_name") == "device_processor" for s in steps):
        return {"device_processor": {"device": device}}
    return {}


def load_processor(folder: str | Path, config_filename: str, device: str = "cpu", **converters: Any) -> Any:
    """A saved lerobot ``PolicyProcessorPipeline`` (``policy_preprocessor.json`` / ``policy_postprocessor.json``)
    with its device steps on ``device``; ``converters``: lerobot's ``to_transition`` / ``to_output``."""
    from lerobot.processor import PolicyProcessorPipeline

    folder = Path(folder)
    return PolicyProcessorPipeline.from_pretrained(str(folder), config_filename=config_filename, local_files_only=True,
                                                   overrides=_device_overrides(folder, config_filename, device),
                                                   **converters)


def load_policy_module(folder: str | Path, kind: str, device: str = "cpu") -> Any:
    """lerobot's policy class for ``kind`` loaded from ``folder`` onto ``device``, in eval mode (the saved config's
    device, e.g. the GPU it was trained on, is replaced by ``device``)."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    cfg = PreTrainedConfig.from_pretrained(str(folder), local_files_only=True)
    cfg.device = device
    policy = get_policy_class(kind).from_pretrained(str(folder), config=cfg, local_files_only=True)
    return policy.to(device).eval()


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

    @staticmethod
    def check(folder: str | Path, layout: StateLayout, camera: str = "") -> tuple[str, tuple[int, ...], int]:
        """Check from the files alone (nothing is loaded) that evaluate's world can run ``folder``: its files,
        one camera, and every ``observation.state`` entry laid out by ``layout``. Returns (image feature, its
        shape [3, H, W], state width)."""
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
            if max(idx) >= state_dim:
                raise ConfigError(f"file '{cfg_file}': {STATE_KEY} has {state_dim} entries; policy.state_layout "
                                  f"indices {idx} must be below that")
            missing = sorted(set(range(state_dim)) - set(idx))
            if missing:
                raise ConfigError(f"file '{cfg_file}': {STATE_KEY} entries {missing} are neither eef pose nor "
                                  "gripper in policy.state_layout; evaluate's world cannot observe them")
        return images[0], tuple(int(v) for v in feats[images[0]]["shape"]), state_dim

    @classmethod
    def load(cls, folder: str | Path, layout: StateLayout, camera: str = "", flip_vertical: bool = False
             ) -> LeRobotPolicy:
        """Load ``folder`` (config.json, model.safetensors, the processor files) with lerobot onto the CPU, after
        :meth:`check`; ``camera`` picks the image feature when the policy has several (it is then the only one
        it may have)."""
        image_key, shape, state_dim = cls.check(folder, layout, camera)
        folder = Path(folder)
        from lerobot.processor.converters import (
            batch_to_transition,
            policy_action_to_transition,
            transition_to_batch,
            transition_to_policy_action,
        )

        try:
            policy = load_policy_module(folder, load_json(folder / "config.json").get("type"))
            pre = load_processor(folder, "policy_preprocessor.json", to_transition=batch_to_transition,
                                 to_output=transition_to_batch)
            post = load_processor(folder, "policy_postprocessor.json", to_transition=policy_action_to_transition,
                                  to_output=transition_to_policy_action)
        except Exception as e:  # lerobot raises many kinds (draccus, safetensors, missing keys)
            raise CheckpointError(f"LeRobot policy folder '{folder}': lerobot could not load it: {e}") from e
        return cls(policy, pre, post, image_key, shape, state_dim, layout, flip_vertical)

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
