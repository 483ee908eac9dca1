"""StateLayout: one layout of the eef pose in a state vector, read (demos.lerobot) and written (evaluate)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.sources.lerobot import LerobotConfig
from pipeline.state_layout import StateLayout
from safeset.conventions import ORIENTATION_FORMATS, make_pose
from safeset.errors import ConfigError

LAYOUTS = {"quat_xyzw": [3, 4, 5, 6], "quat_wxyz": [6, 3, 4, 5], "axis_angle": [5, 3, 4]}


@pytest.mark.parametrize("fmt", ORIENTATION_FORMATS)
def test_fill_then_decode_gives_back_the_pose(fmt: str) -> None:
    rng = np.random.default_rng(0)
    R = Rotation.random(200, random_state=1).as_matrix()
    poses = make_pose(R, rng.normal(size=(200, 3)))
    grip = rng.uniform(size=(200, 2))
    layout = StateLayout(position_indices=[2, 0, 1], orientation_indices=LAYOUTS[fmt], orientation_format=fmt,
                         gripper_indices=[8, 7] if fmt != "axis_angle" else [6, 7])
    state = layout.fill(poses, grip, 9)
    R_back, pos, g = layout.decode(state.astype(np.float64))
    np.testing.assert_allclose(R_back, R, atol=1e-5)
    np.testing.assert_allclose(pos, poses[:, :3, 3], atol=1e-6)
    np.testing.assert_allclose(g, grip, atol=1e-6)
    rot = state[:, LAYOUTS[fmt]]
    if fmt == "axis_angle":
        assert np.all(np.linalg.norm(rot, axis=1) <= np.pi + 1e-6)
        np.testing.assert_allclose(rot, Rotation.from_matrix(R).as_rotvec(), atol=1e-5)  # scipy as reference
    else:
        w = rot[:, 3] if fmt == "quat_xyzw" else rot[:, 0]
        assert np.all(w >= 0)  # one sign per rotation: a policy sees no jumps between q and -q
        ref = Rotation.from_matrix(R).as_quat(canonical=True)  # xyzw with w >= 0
        np.testing.assert_allclose(rot if fmt == "quat_xyzw" else rot[:, [1, 2, 3, 0]], ref, atol=1e-6)


def test_bad_layouts_are_refused_naming_the_params_section() -> None:
    with pytest.raises(ConfigError, match="state_layout.orientation_format"):
        StateLayout(orientation_format="euler")
    with pytest.raises(ConfigError, match="state_layout.orientation_indices must have 3"):
        StateLayout(orientation_format="axis_angle")
    with pytest.raises(ConfigError, match="distinct"):
        StateLayout(gripper_indices=[6])
    with pytest.raises(ConfigError, match="lerobot.position_indices must be non-negative"):
        LerobotConfig(position_indices=[-1, 1, 2])
    with pytest.raises(ConfigError, match="lerobot: position, orientation and gripper indices must be distinct"):
        LerobotConfig(gripper_indices=[0])
    assert LerobotConfig(orientation_format="axis_angle", orientation_indices=[3, 4, 5]).layout().indices() == \
        [0, 1, 2, 3, 4, 5]
