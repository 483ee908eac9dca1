"""safeset.integrations.lerobot: a real (tiny, untrained) LeRobot ACT policy driving the eef through the wrapper,
the robot action processor step in a RobotProcessorPipeline, and the errors for bad configuration.

The world is the runtime's own successor map (p + v dt, R <- Exp(omega dt) R), on a factory-built safe set;
every reference value is an independent call of ``SafeSet.filter``.
"""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("lerobot")

import safeset  # noqa: E402
from safeset.conventions import matrix_to_quat, quat_to_matrix, so3_exp, so3_log  # noqa: E402
from safeset.errors import ConfigError, SafesetInputError  # noqa: E402
from safeset.runtime import FilterStatus, SafeSet  # noqa: E402
from tests.safeset_factory import Scene, write_scene  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SCENE = Scene()
START = np.array([0.5, 0.0, 0.3])  # h = 0.24 in SCENE at the reference orientation
DRIFT = [0.04, 0.06, -0.1, 0.0, 0.0, 0.0, 0.5]  # the policy's mean action: a twist down and out of S; gripper
DT = 0.05
STEPS = 40
CERTIFIED = {FilterStatus.OK, FilterStatus.INTERVENED, FilterStatus.BACKOFF}
F32_TOL = 1e-5  # the action tensor is float32


@pytest.fixture(scope="module")
def ss(tmp_path_factory: pytest.TempPathFactory) -> SafeSet:
    path = write_scene(tmp_path_factory.mktemp("lerobot") / "safeset.zarr", SCENE)
    return safeset.load(path, backend="numpy")


@pytest.fixture(scope="module")
def act():
    """A tiny untrained ACT policy on the eef pose (state and environment state [7]: pos, quat_xyzw) whose
    action [7] is a world twist and a gripper command; its postprocessor's stats centre the twist on DRIFT."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.act.processor_act import make_act_pre_post_processors

    torch.manual_seed(0)
    cfg = ACTConfig(
        input_features={"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(7,)),
                        "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(7,))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))},
        chunk_size=1, n_action_steps=1, dim_model=16, n_heads=2, dim_feedforward=32, n_encoder_layers=1,
        n_decoder_layers=1, use_vae=False, pretrained_backbone_weights=None, device="cpu", push_to_hub=False)
    policy = ACTPolicy(cfg).eval()
    stats = {"observation.state": {"mean": torch.zeros(7), "std": torch.ones(7)},
             "observation.environment_state": {"mean": torch.zeros(7), "std": torch.ones(7)},
             "action": {"mean": torch.tensor(DRIFT), "std": torch.full((7,), 1e-2)}}
    pre, post = make_act_pre_post_processors(cfg, stats)
    return policy, pre, post


def _obs(pos: np.ndarray, quat: np.ndarray) -> dict:
    state = torch.tensor(np.concatenate([pos, quat])[None], dtype=torch.float32)
    return {"observation.state": state, "observation.environment_state": state.clone()}


def _seen(obs: dict) -> tuple[np.ndarray, np.ndarray]:
    """The pose as the wrapper reads it (float32 in the observation; grid nodes make h's gradient jump, so
    the reference must see the same bits)."""
    state = obs["observation.state"].double().numpy()
    return state[:, :3], state[:, 3:]


def _raw_action(act, obs: dict) -> np.ndarray:
    policy, pre, post = act
    policy.reset()
    return post(policy.select_action(pre(obs))).double().numpy()


def test_policy_through_wrapper_stays_in_safe_set(ss: SafeSet, act) -> None:
    from safeset.integrations.lerobot import ActionOptions, SafePolicy

    policy, pre, post = act
    q0 = SCENE.reference_quat_xyzw
    # The raw policy leaves S.
    pos, quat, h_raw = START.copy(), q0.copy(), []
    for _ in range(STEPS):
        a = _raw_action(act, _obs(pos, quat))[0]
        pos, quat = ss.successor(pos, quat, a[:6], dt=DT)
        h_raw.append(ss.h(pos, quat))
    assert min(h_raw[:STEPS // 2]) < 0, "the raw policy should leave S in this setup (at step 8)"

    # Through the wrapper it does not: every step's h >= 0, with the statuses recorded.
    safe = SafePolicy(policy, ss, action=ActionOptions(dt=DT), preprocessor=pre, postprocessor=post)
    safe.reset()
    pos, quat, h_safe, statuses = START.copy(), q0.copy(), [ss.h(START, q0)], []
    for _ in range(STEPS):
        obs = _obs(pos, quat)
        out = safe.select_action(obs).double().numpy()
        res = safe.last_result
        assert out.shape == (1, 7) and len(safe.last_results) == 1
        np.testing.assert_allclose(out[0, :6], res.u, atol=F32_TOL)
        raw = _raw_action(act, obs)
        assert out[0, 6] == raw[0, 6], "the gripper component must pass through untouched"
        seen_pos, seen_quat = _seen(obs)
        ref = ss.filter(seen_pos[0], seen_quat[0], raw[0, :6], dt=DT)
        assert ref.status == res.status
        np.testing.assert_allclose(res.u, ref.u, atol=F32_TOL)
        statuses.append(res.status)
        pos, quat = ss.successor(pos, quat, out[0, :6], dt=DT)
        h_safe.append(ss.h(pos, quat))
    assert min(h_safe) >= 0.0, h_safe
    assert set(statuses) <= CERTIFIED, statuses
    assert statuses[0] == FilterStatus.OK and {FilterStatus.INTERVENED, FilterStatus.BACKOFF} & set(statuses)


def test_batch_rows_eef_frame_scale_and_delta_pose(ss: SafeSet, act) -> None:
    """B = 2, one filter call per row: the action's components in the eef frame, scaled; also delta_pose."""
    from safeset.integrations.lerobot import ActionOptions, SafePolicy

    policy, pre, post = act
    q1 = matrix_to_quat(quat_to_matrix(SCENE.reference_quat_xyzw) @ so3_exp([0.0, 0.2, 0.1]))
    state = torch.tensor(np.concatenate([[[0.512, 0.013, 0.287], [0.463, 0.041, 0.262]],
                                         [SCENE.reference_quat_xyzw, q1]], axis=1), dtype=torch.float32)
    obs = {"observation.state": state, "observation.environment_state": state.clone()}
    pos, quat = _seen(obs)
    policy.reset()
    raw = post(policy.select_action(pre(obs))).double().numpy()
    for opts in (ActionOptions(dt=DT, scale=(2.0, 2.0, 2.0, 0.5, 0.5, 0.5), frame="eef"),
                 ActionOptions(action_model="delta_pose", dt=DT, scale=0.1)):
        safe = SafePolicy(policy, ss, action=opts, preprocessor=pre, postprocessor=post)
        safe.reset()
        out = safe.select_action(obs).double().numpy()
        assert out.shape == (2, 7) and len(safe.last_results) == 2
        np.testing.assert_array_equal(out[:, 6], raw[:, 6])
        scale = np.broadcast_to(np.asarray(opts.scale, dtype=float), (6,))
        for b in range(2):
            # The independent reference: world = R @ eef for both parts, then back.
            R = quat_to_matrix(quat[b]) if opts.frame == "eef" else np.eye(3)
            u = raw[b, :6] * scale
            u = np.concatenate([R @ u[:3], R @ u[3:]])
            ref = ss.filter(pos[b], quat[b], u, action=opts.action_model, dt=DT)
            want = np.concatenate([R.T @ ref.u[:3], R.T @ ref.u[3:]]) / scale
            assert safe.last_results[b].status == ref.status
            np.testing.assert_allclose(out[b, :6], want, atol=F32_TOL * 10)


def test_faults_stop_recover_raise(ss: SafeSet, act, caplog: pytest.LogCaptureFixture) -> None:
    from safeset.integrations.lerobot import ActionOptions, SafePolicy, SafeSetViolation

    policy, pre, post = act
    off = np.array([0.9, 0.0, 0.3])  # off the grid (x <= 0.65)
    obs = _obs(off, SCENE.reference_quat_xyzw)
    ref = ss.filter(off, SCENE.reference_quat_xyzw, _raw_action(act, obs)[0, :6], dt=DT)
    assert ref.status == FilterStatus.OUTSIDE and np.linalg.norm(ref.u) > 0

    stop = SafePolicy(policy, ss, action=ActionOptions(dt=DT, on_fault="stop"), preprocessor=pre, postprocessor=post)
    with caplog.at_level(logging.WARNING, logger="safeset.integrations.lerobot"):
        out = stop.select_action(obs).double().numpy()
    assert stop.last_result.status == FilterStatus.OUTSIDE and stop.last_result.h == ss.h_out
    np.testing.assert_array_equal(out[0, :6], 0.0)
    assert "outside" in caplog.text

    recover = SafePolicy(policy, ss, action=ActionOptions(dt=DT), preprocessor=pre, postprocessor=post)  # default
    np.testing.assert_allclose(recover.select_action(obs).double().numpy()[0, :6], ref.u, atol=F32_TOL)

    strict = SafePolicy(policy, ss, action=ActionOptions(dt=DT, on_fault="raise"), preprocessor=pre,
                        postprocessor=post)
    with pytest.raises(SafeSetViolation, match="outside") as info:
        strict.select_action(obs)
    assert info.value.rows == [0] and strict.last_result.status == FilterStatus.OUTSIDE


# ------------------------------------------------------------------------------------------ processor step


def _pipeline(step):
    from lerobot.processor import RobotProcessorPipeline
    from lerobot.processor.converters import robot_action_observation_to_transition, transition_to_robot_action

    return RobotProcessorPipeline(steps=[step], name="safe_robot_action",
                                  to_transition=robot_action_observation_to_transition,
                                  to_output=transition_to_robot_action)


def _ee_obs(pos: np.ndarray, rotvec: np.ndarray) -> dict:
    return {"ee.x": pos[0], "ee.y": pos[1], "ee.z": pos[2], "ee.wx": rotvec[0], "ee.wy": rotvec[1],
            "ee.wz": rotvec[2], "ee.gripper_pos": 10.0, "shoulder_pan.pos": 3.0}


def test_processor_step_target_pose_and_round_trip(ss: SafeSet, tmp_path: Path) -> None:
    from lerobot.processor import ProcessorStepRegistry, RobotProcessorPipeline

    from safeset.integrations.lerobot import SafeSetFilterStep

    assert ProcessorStepRegistry.get("safeset_filter") is SafeSetFilterStep
    step = SafeSetFilterStep(artifact=str(ss.path), dt=DT, backend="numpy")
    pipe = _pipeline(step)
    rotvec = so3_log(quat_to_matrix(SCENE.reference_quat_xyzw))
    quat = matrix_to_quat(so3_exp(rotvec))
    target_pos, target_rot = START + [0.0, 0.12, 0.0], so3_log(so3_exp([0.0, 0.3, 0.0]) @ so3_exp(rotvec))
    assert ss.h(target_pos, matrix_to_quat(so3_exp(target_rot))) < 0, "the raw target should leave S"
    action = {"ee.x": target_pos[0], "ee.y": target_pos[1], "ee.z": target_pos[2], "ee.wx": target_rot[0],
              "ee.wy": target_rot[1], "ee.wz": target_rot[2], "ee.gripper_vel": 0.7}
    out = pipe((dict(action), _ee_obs(START, rotvec)))

    # The reference: the target as a world delta from the observed pose, filtered, added back.
    delta = np.concatenate([target_pos - START, so3_log(so3_exp(target_rot) @ quat_to_matrix(quat).T)])
    ref = ss.filter(START, quat, delta, action="delta_pose", dt=DT)
    assert ref.status in (FilterStatus.INTERVENED, FilterStatus.BACKOFF), "the target should need filtering"
    want_pos, want_rot = START + ref.u[:3], so3_log(so3_exp(ref.u[3:]) @ quat_to_matrix(quat))
    got = np.array([out[k] for k in ("ee.x", "ee.y", "ee.z", "ee.wx", "ee.wy", "ee.wz")])
    np.testing.assert_allclose(got, np.concatenate([want_pos, want_rot]), atol=1e-9)
    assert out["ee.gripper_vel"] == 0.7 and set(out) == set(action)
    assert step.last_result.status == ref.status and step.last_result.h == pytest.approx(ref.h)
    new_pos, new_quat = ss.successor(START, quat, ref.u, action="delta_pose")
    assert ss.h(new_pos, new_quat) >= 0

    # get_config round trip: save, reload by the registry name, same output.
    pipe.save_pretrained(tmp_path / "proc")
    (config_file,) = (tmp_path / "proc").glob("*.json")
    assert '"registry_name": "safeset_filter"' in config_file.read_text()
    from lerobot.processor.converters import robot_action_observation_to_transition, transition_to_robot_action

    loaded = RobotProcessorPipeline.from_pretrained(tmp_path / "proc", config_file.name,
                                                    to_transition=robot_action_observation_to_transition,
                                                    to_output=transition_to_robot_action)
    (step2,) = loaded.steps
    assert isinstance(step2, SafeSetFilterStep) and step2.get_config() == step.get_config()
    assert loaded((dict(action), _ee_obs(START, rotvec))) == out


def test_processor_step_twist_keys(ss: SafeSet) -> None:
    from safeset.integrations.lerobot import SafeSetFilterStep

    keys = ["target_x", "target_y", "target_z", "target_wx", "target_wy", "target_wz"]
    step = SafeSetFilterStep(artifact=str(ss.path), action_model="twist", action_keys=keys, dt=DT, scale=0.5,
                             position_keys=["px", "py", "pz"], orientation_keys=["qx", "qy", "qz", "qw"],
                             orientation_format="quat_xyzw", backend="numpy")
    q = SCENE.reference_quat_xyzw
    obs = dict(zip(["px", "py", "pz", "qx", "qy", "qz", "qw"], [*START, *q], strict=True))
    a = [0.0, 4.8, 0.0, 0.0, 1.0, 0.0]  # 0.12 m in one period: out of S
    action = dict(zip(keys, a, strict=True)) | {"enabled": True, "gripper_vel": -1.0}
    out = _pipeline(step)((dict(action), obs))
    ref = ss.filter(START, q, 0.5 * np.array(a), dt=DT)
    assert ref.intervened
    np.testing.assert_allclose([out[k] for k in keys], ref.u / 0.5, atol=1e-12)
    assert out["enabled"] is True and out["gripper_vel"] == -1.0


# ------------------------------------------------------------------------------------------ errors


def test_bad_config_errors(ss: SafeSet, act) -> None:
    from safeset.integrations.lerobot import ActionOptions, PoseOptions, SafePolicy, SafeSetFilterStep

    policy, pre, post = act
    with pytest.raises(ConfigError, match="orientation_format must be one of"):
        PoseOptions(orientation_format="euler")
    with pytest.raises(ConfigError, match="must have 3 entries for orientation_format 'axis_angle'"):
        PoseOptions(orientation_format="axis_angle")
    with pytest.raises(ConfigError, match="overlap"):
        PoseOptions(position_indices=(0, 1, 2), orientation_indices=(2, 3, 4, 5))
    with pytest.raises(ConfigError, match="pose index 9 is out of range .* 'observation.state' of width 7"):
        SafePolicy(policy, ss, pose=PoseOptions(orientation_indices=(3, 4, 5, 9)))
    with pytest.raises(ConfigError, match="action index 7 is out of range for the policy's action of width 7"):
        SafePolicy(policy, ss, action=ActionOptions(indices=(2, 3, 4, 5, 6, 7)))
    with pytest.raises(ConfigError, match="action indices must have 6 entries"):
        ActionOptions(indices=(0, 1, 2))
    with pytest.raises(ConfigError, match="action_model must be 'twist' or 'delta_pose'"):
        ActionOptions(action_model="joint")
    with pytest.raises(ConfigError, match="scale must be finite and non-zero"):
        ActionOptions(scale=0.0)
    with pytest.raises(ConfigError, match="on_fault"):
        ActionOptions(on_fault="ignore")

    safe = SafePolicy(policy, ss, preprocessor=pre, postprocessor=post)
    with pytest.raises(SafesetInputError, match="no 'observation.state'"):
        safe.select_action({"observation.environment_state": torch.zeros(1, 7)})
    eef = SafePolicy(policy, ss, pose=PoseOptions(state_key="observation.eef"))  # a key the policy does not read
    with pytest.raises(ConfigError, match="pose index 6 is out of range for the state 'observation.eef' of width 5"):
        eef.select_action(_obs(START, SCENE.reference_quat_xyzw) | {"observation.eef": torch.zeros(1, 5)})
    bad_quat = _obs(START, np.array([0.0, 0.0, 0.0, 2.0]))
    with pytest.raises(ValueError, match="quat_xyzw"):
        safe.select_action(bad_quat)

    path = str(ss.path)
    with pytest.raises(ConfigError, match="action_model must be 'target_pose', 'twist' or 'delta_pose'"):
        SafeSetFilterStep(artifact=path, action_model="joints")
    with pytest.raises(ConfigError, match="action_keys must be 6 distinct"):
        SafeSetFilterStep(artifact=path, action_keys=["ee.x", "ee.y"])
    with pytest.raises(ConfigError, match="orientation_keys must have 4 entries"):
        SafeSetFilterStep(artifact=path, orientation_format="quat_wxyz")
    with pytest.raises(ConfigError, match="apply to 'twist' / 'delta_pose' only"):
        SafeSetFilterStep(artifact=path, scale=2.0)
    with pytest.raises(safeset.ArtifactNotFoundError):
        SafeSetFilterStep(artifact=path + ".missing")
    step = SafeSetFilterStep(artifact=path, backend="numpy")
    rotvec = so3_log(quat_to_matrix(SCENE.reference_quat_xyzw))
    good = {"ee.x": 0.5, "ee.y": 0.0, "ee.z": 0.3, "ee.wx": rotvec[0], "ee.wy": rotvec[1], "ee.wz": rotvec[2]}
    with pytest.raises(SafesetInputError, match=r"the action has no \['ee.wz'\]"):
        _pipeline(step)(({k: v for k, v in good.items() if k != "ee.wz"}, _ee_obs(START, rotvec)))
    with pytest.raises(SafesetInputError, match=r"the observation has no \['ee.x'\]"):
        _pipeline(step)((dict(good), {k: v for k, v in _ee_obs(START, rotvec).items() if k != "ee.x"}))


def test_import_safeset_does_not_import_lerobot() -> None:
    code = ("import sys, safeset, safeset.integrations\n"
            "bad = [m for m in ('lerobot', 'torch') if m in sys.modules]\n"
            "assert not bad, bad\nprint('ok')\n")
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr
