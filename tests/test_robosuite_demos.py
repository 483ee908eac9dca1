"""Scripted robosuite Lift demos (physics, OSC_POSE) written as robomimic HDF5 with the simulator's truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.robosuite_demos import LiftDemosConfig, collect, mask_file, truth_file
from safeset.conventions import so3_log
from safeset.errors import ConfigError
from tests.sim import require_sim


@pytest.fixture(scope="module")
def lift_file(tmp_path_factory) -> tuple[Path, dict, LiftDemosConfig]:
    require_sim()
    cfg = LiftDemosConfig(out=tmp_path_factory.mktemp("lift") / "lift.hdf5", n_demos=4, width=48, height=48,
                          valid_fraction=0.5, seed=3)
    return cfg.out, collect(cfg), cfg


def test_demos_lift_the_cube_and_read_back_through_the_robomimic_source(lift_file) -> None:
    import h5py

    from pipeline.sources.common import CameraConfig
    from pipeline.sources.robomimic import RobomimicConfig, read_robomimic

    path, summary, cfg = lift_file
    truth = json.loads(truth_file(path).read_text())
    with h5py.File(path) as f:
        env_args = json.loads(f["data"].attrs["env_args"])
        assert env_args["env_name"] == "Lift"
        assert env_args["env_kwargs"]["controller_configs"]["body_parts"]["right"]["type"] == "OSC_POSE"
        assert [n.decode() for n in f["mask/valid"][:]] == ["demo_1", "demo_3"]
        assert [n.decode() for n in f["mask/train"][:]] == ["demo_0", "demo_2"]
        for name in ("demo_0", "demo_1", "demo_2", "demo_3"):
            g = f["data"][name]
            actions = g["actions"][:]
            assert actions.shape[1] == 7 and np.all(np.abs(actions) <= 1)
            assert set(np.unique(actions[:, 6])) <= {-1.0, 1.0}  # gripper open / closed
            assert g["rewards"][-1] == 1.0 and g["dones"][-1] == 1  # robosuite's own success check at the end
            assert g.attrs["num_samples"] == len(actions) == len(g["obs/robot0_eye_in_hand_image"])
            # The fingers are fully open and still from the first recorded frame until the gripper closes.
            fingers = g["obs/robot0_gripper_qpos"][: int(np.argmax(actions[:, 6] > 0))]
            assert np.ptp(fingers[:, 0]) < 2e-3 and fingers[0, 0] > 0.035
    # The reader, with the truth's calibration, gives the same poses and images (flipped to top row first).
    ds = read_robomimic(path, RobomimicConfig(), CameraConfig(K=truth["K"], eef_from_cam=truth["eef_from_cam"]))
    # robomimic files have train / valid masks only: the reader halves valid into calib and test
    assert ds.calib == ["demo_1"] and ds.test == ["demo_3"] and sorted(ds.train) == ["demo_0", "demo_2"]
    with h5py.File(path) as f:
        ep = ds.episode("demo_0")
        raw = f["data/demo_0/obs/robot0_eye_in_hand_image"][:]
        np.testing.assert_array_equal(ep.images, raw[:, ::-1])
        np.testing.assert_allclose(ep.world_from_eef[:, :3, 3], f["data/demo_0/obs/robot0_eef_pos"][:], atol=1e-6)
    np.testing.assert_allclose(ds.K, truth["K"])
    # Each demo turns the gripper by about start_rotation_deg (SfM and hand-eye need rotation between views).
    assert summary["rotation_span_deg"] > 0.8 * cfg.start_rotation_deg
    assert summary["demos"] == 4 and summary["frames"] == sum(e.length for e in ds.episodes)


def _first_step_heading(path: Path, pregrasp_height: float) -> list[float]:
    """Per demo, the cosine between the first recorded action's translation and the way to the approach target
    (pregrasp_height above the cube), from the recorded observations."""
    import h5py

    out = []
    with h5py.File(path) as f:
        for name in sorted(f["data"]):
            g = f["data"][name]
            way = g["obs/cube_pos"][0] + [0.0, 0.0, pregrasp_height] - g["obs/robot0_eef_pos"][0]
            step = g["actions"][0, :3]
            out.append(float(step @ way / (np.linalg.norm(step) * np.linalg.norm(way))))
    return out


def test_without_the_turn_every_demo_heads_for_the_cube_from_its_first_step(tmp_path, lift_file) -> None:
    """start_rotation_deg 0 and start_offset_m (0, 0) record no turn phase: the first action already goes to the
    approach target, which the eef pose and the cube give (a policy observing them can predict it). With the turn,
    the first actions head for a random target instead."""
    require_sim()
    cfg = LiftDemosConfig(out=tmp_path / "lift.hdf5", n_demos=1, width=32, height=32, valid_fraction=0.0, seed=3,
                          start_rotation_deg=0.0, start_offset_m=(0.0, 0.0))
    collect(cfg)
    assert min(_first_step_heading(cfg.out, cfg.pregrasp_height)) > 0.99
    path, _, turned = lift_file
    assert min(_first_step_heading(path, turned.pregrasp_height)) < 0.9


def test_every_frame_is_the_render_of_its_recorded_state(lift_file) -> None:
    """Each recorded image is what the camera sees at the recorded simulator state, in every demo: a fresh world
    set to the state renders it again (up to the one step that MuJoCo's kinematics lag the state after a step).
    A hard reset's orphaned GL context once turned the rest of demo_0 into garbage (mean error about 115 grey
    levels)."""
    import h5py

    from pipeline.robosuite_demos import CAMERA, make_env
    from pipeline.robosuite_objects import close, render

    path, _, cfg = lift_file
    env, _ = make_env(cfg, 0)
    env.reset()
    try:
        with h5py.File(path) as f:
            for name in sorted(f["data"]):
                g = f["data"][name]
                states, images = g["states"][:], g[f"obs/{CAMERA}_image"]
                for t in sorted({0, 1, 4, len(states) // 2, len(states) - 1}):
                    env.sim.set_state_from_flattened(states[t])
                    env.sim.forward()
                    again = render(env, width=cfg.width, height=cfg.height, camera_name=CAMERA)
                    err = float(np.abs(again.astype(float) - images[t]).mean())
                    assert err < 3.0, f"{name} frame {t}: {err:.1f} grey levels from a render of its state"
    finally:
        close(env)


def test_the_truth_is_the_worlds_camera_mount(lift_file) -> None:
    """The sidecar's K and eef_from_cam are what the evaluate stage's robosuite world computes on its own."""
    from pipeline.robosuite_world import RobosuiteConfig, RobosuiteWorld
    from pipeline.world import WorldConfig

    path, _, cfg = lift_file
    truth = json.loads(truth_file(path).read_text())
    assert truth["eef_from_cam_spread"] < 1e-9  # rigid on the hand
    world = RobosuiteWorld(RobosuiteConfig(width=cfg.width, height=cfg.height), WorldConfig())
    try:
        np.testing.assert_allclose(world.eef_from_cam(), truth["eef_from_cam"], atol=1e-9)
    finally:
        world.close()
    T = np.asarray(truth["eef_from_cam"])
    assert np.linalg.norm(so3_log(T[:3, :3])) > 1.0 and np.linalg.norm(T[:3, 3]) > 0.05  # a real mount, not I


def test_the_robot_mask_covers_the_fingers_and_not_the_cube(lift_file) -> None:
    """<out>.mask.png: the robot's pixels in any frame, top row first. Checked against the frames themselves: the
    hand's dark grey pixels are in it, the cube's red pixels in the first frames
    and the table's far pixels are not; sfm's mask reader takes the file."""
    from pipeline.masks import load_mask
    from pipeline.sources.common import CameraConfig
    from pipeline.sources.robomimic import RobomimicConfig, read_robomimic

    path, _, cfg = lift_file
    truth = json.loads(truth_file(path).read_text())
    mask = load_mask(mask_file(path), (cfg.width, cfg.height))
    assert truth["robot_mask"] == mask_file(path).name and truth["robot_mask_fraction"] == round(float(mask.mean()), 4)
    assert 0.05 < mask.mean() < 0.5
    ds = read_robomimic(path, RobomimicConfig(), CameraConfig(K=truth["K"], eef_from_cam=truth["eef_from_cam"]))
    for ep in ds.episodes:
        closed = int(np.argmax(ep.actions[:, 6] > 0))
        img = ep.images.astype(int)
        # The hand and fingers: the dark grey pixels of the image's lower third (the table is white, the cube red).
        dark = (img[0].max(-1) < 90) & (np.ptp(img[0], axis=-1) < 25)
        dark[: 2 * cfg.height // 3] = False
        assert dark.sum() > 0.05 * dark.size and mask[dark].mean() > 0.9
        # The cube in the first frames, far below the open fingers (near the grasp it sits where the closed
        # fingers of later frames are, which the union mask rightly holds).
        early = img[: min(10, closed)]
        red = (early[..., 0] > 120) & (early[..., 1] < 80) & (early[..., 2] < 80)
        assert red.any() and mask[red.any(0)].mean() < 0.02
    assert not mask[: cfg.height // 4].any()  # the far table, at the top of the image


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ConfigError, match="valid_fraction"):
        LiftDemosConfig(valid_fraction=1.0)
    with pytest.raises(ConfigError, match="start_offset_m"):
        LiftDemosConfig(start_offset_m=(0.1, 0.0))


def test_the_demos_stage_takes_its_calibration_from_the_truth_file(lift_file, tmp_path: Path) -> None:
    """demos.camera.file: what a robosuite user has, the simulator's K and camera mount, read into the store."""
    from pipeline.demo_store import read_demo_store
    from pipeline.sources.common import CameraConfig
    from stages import demos

    path, _, _ = lift_file
    truth = json.loads(truth_file(path).read_text())
    cfg = demos.DemosConfig(source="robomimic", path=str(path), camera=CameraConfig(file=str(truth_file(path))),
                            out=tmp_path / "demos.zarr", report_dir=tmp_path / "demos")
    demos.run(cfg)
    ds = read_demo_store(tmp_path / "demos.zarr")
    np.testing.assert_allclose(ds.K, truth["K"])
    np.testing.assert_allclose(ds.eef_from_cam, truth["eef_from_cam"], atol=1e-12)


def test_a_bad_calibration_file_is_one_clear_error(tmp_path: Path) -> None:
    from pipeline.sources.common import CameraConfig

    bad = tmp_path / "cal.json"
    bad.write_text("{not json")
    with pytest.raises(ConfigError, match="cal.json': cannot read it as JSON"):
        CameraConfig(file=str(bad))
    bad.write_text(json.dumps({"fovy": 75}))
    with pytest.raises(ConfigError, match="needs a 'K'"):
        CameraConfig(file=str(bad))
    bad.write_text(json.dumps({"K": [[1, 0], [0, 1]]}))
    with pytest.raises(ConfigError, match="K must be a finite 3x3"):
        CameraConfig(file=str(bad))
    bad.write_text(json.dumps({"eef_from_cam": (2 * np.eye(4)).tolist()}))
    with pytest.raises(ConfigError, match="rigid"):
        CameraConfig(file=str(bad))
    given = [[50.0, 0, 16], [0, 50.0, 16], [0, 0, 1]]
    bad.write_text(json.dumps({"K": [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1]]}))
    assert given == CameraConfig(file=str(bad), K=given).K  # an explicit value wins over the file


def test_one_gl_context_per_world_and_closing_one_spares_another() -> None:
    """The two ways a world's renders turned to garbage: a hard reset orphaning its GL context (make_env keeps
    one context across resets), and another world freed while this one's context is current (robosuite's own
    close did that: 203 grey levels off; :func:`close` frees each in its own context: identical renders)."""
    require_sim()
    from pipeline.robosuite_demos import CAMERA, make_env
    from pipeline.robosuite_objects import close, make_current, render

    cfg = LiftDemosConfig(width=48, height=48)
    a, _ = make_env(cfg, 0)
    b, _ = make_env(cfg, 1)
    try:
        context = b.sim._render_context_offscreen
        b.reset()
        b.reset()
        assert b.sim._render_context_offscreen is context
        a.reset()
        before = render(b, width=48, height=48, camera_name=CAMERA)
        make_current(b)
        close(a)
        np.testing.assert_array_equal(render(b, width=48, height=48, camera_name=CAMERA), before)
    finally:
        close(b)
