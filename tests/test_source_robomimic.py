"""robomimic HDF5 reader: round trips against the writer's ground truth, and one test per bad input."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from pipeline.demo_store import DemoError, read_demo_store, write_demo_store
from pipeline.sources.common import CameraConfig, intrinsics_from_fovy
from pipeline.sources.robomimic import RobomimicConfig, read_robomimic
from safeset.errors import ConfigError
from tests.source_writers import check_demo_error, write_robomimic

POSE_ATOL = 1e-12  # float64 in the file: only the quaternion -> matrix conversion rounds
FLOAT32_RTOL = 1e-6  # gripper and actions are stored as float32


@pytest.fixture
def source(tmp_path):
    path = tmp_path / "lift.hdf5"
    truths = write_robomimic(path, masks={"train": ["demo_0"], "valid": ["demo_2", "demo_10"]})
    return path, truths


def read(path, cfg=None, camera=None):
    return read_robomimic(path, cfg or RobomimicConfig(), camera or CameraConfig())


def test_round_trip(source):
    path, truths = source
    ds = read(path)
    assert [e.name for e in ds.episodes] == ["demo_0", "demo_2", "demo_10"]  # natural order
    # mask/valid, the only one of the calib (valid) and test (test) masks in the file, is halved
    assert (ds.train, ds.calib, ds.test) == (["demo_0"], ["demo_2"], ["demo_10"])
    for ep in ds.episodes:
        tr = truths[ep.name]
        np.testing.assert_array_equal(ep.images, tr.images)  # flipped back to top row first
        np.testing.assert_allclose(ep.world_from_eef, tr.world_from_eef, atol=POSE_ATOL)
        np.testing.assert_allclose(ep.gripper, tr.gripper, rtol=FLOAT32_RTOL)
        np.testing.assert_allclose(ep.actions, tr.actions, rtol=FLOAT32_RTOL)
        np.testing.assert_allclose(ep.timestamps, np.arange(ep.length) / 20.0)
    H, W = truths["demo_0"].images.shape[1:3]
    assert ds.image_size == (W, H)
    np.testing.assert_allclose(ds.K, intrinsics_from_fovy(75.0, W, H))  # robosuite eye-in-hand fovy
    assert ds.eef_from_cam is None
    assert ds.camera_name == "robot0_eye_in_hand"
    assert ds.source["kind"] == "robomimic" and len(ds.source["content_hash"]) == 64
    meta = ds.extra["robomimic"]
    assert meta["env_args"]["env_name"] == "Lift"
    assert meta["split_keys"] == {"calib": "mask/valid (1st, 3rd, ... demos)", "test": "mask/valid (2nd, 4th, ... demos)",
                                  "train": "every other demo"}


def test_camera_params_take_precedence(source):
    path, _ = source
    K = [[30.0, 0, 8], [0, 30.0, 6], [0, 0, 1]]
    eef_from_cam = np.eye(4)
    eef_from_cam[:3, 3] = [0.05, 0, 0]
    ds = read(path, camera=CameraConfig(name="wrist", K=K, eef_from_cam=eef_from_cam.tolist()))
    np.testing.assert_allclose(ds.K, K)
    np.testing.assert_allclose(ds.eef_from_cam, eef_from_cam)
    assert ds.camera_name == "wrist"
    ds = read(path, camera=CameraConfig(fovy_deg=45.0))
    np.testing.assert_allclose(ds.K, intrinsics_from_fovy(45.0, 16, 12))


def test_lens_is_a_pinhole_unless_demos_camera_names_one(source, tmp_path):
    """robomimic stores no lens: a pinhole (robosuite renders one), or the lens demos.camera gives, kept by the store."""
    path, _ = source
    ds = read(path)
    assert ds.camera_model == "pinhole" and ds.D == () and ds.camera.is_pinhole
    D = [-0.12, 0.03, 0.001, 0.0005, -0.004]
    ds = read(path, camera=CameraConfig(model="opencv", D=D))
    assert ds.camera_model == "opencv" and list(ds.D[:5]) == D and not ds.camera.is_pinhole
    back = read_demo_store(write_demo_store(ds, tmp_path / "demos.zarr"))
    assert back.camera == ds.camera


def test_object_frame_puts_each_demos_poses_relative_to_its_object(source):
    """object_pos_key / object_quat_key: each demo's eef poses in its object's frame at the first frame (robosuite
    places the cube anew every episode). Checked against scipy's composition of the same poses; a moving
    object's later frames do not move the frame; missing or half-given keys are one clear error."""
    from scipy.spatial.transform import Rotation

    path, truths = source
    rng = np.random.default_rng(0)
    placed = {}
    with h5py.File(path, "a") as f:
        for name in truths:
            T = len(truths[name].pos)
            pos = rng.uniform(-0.05, 0.05, (T, 3)) + [0.0, 0.0, 0.82]
            quat = Rotation.from_euler("z", rng.uniform(0, 2 * np.pi, (T, 1))).as_quat()  # (x, y, z, w)
            f[f"data/{name}/obs"].create_dataset("cube_pos", data=pos)
            f[f"data/{name}/obs"].create_dataset("cube_quat", data=quat)
            placed[name] = (pos[0], Rotation.from_quat(quat[0]))
    ds = read(path, RobomimicConfig(object_pos_key="cube_pos", object_quat_key="cube_quat"))
    assert ds.extra["robomimic"]["frame"].startswith("object (cube_pos, cube_quat")
    assert (ds.extra["robomimic"]["object_pos_key"], ds.extra["robomimic"]["object_quat_key"]) == ("cube_pos", "cube_quat")
    for ep in ds.episodes:
        tr, (p0, R0) = truths[ep.name], placed[ep.name]
        want_p = R0.inv().apply(tr.pos - p0)
        want_R = (R0.inv() * Rotation.from_quat(tr.quat)).as_matrix()
        np.testing.assert_allclose(ep.world_from_eef[:, :3, 3], want_p, atol=1e-12)
        np.testing.assert_allclose(ep.world_from_eef[:, :3, :3], want_R, atol=1e-12)
    assert read(path).extra["robomimic"]["frame"] == "world"
    assert ds.extra["robomimic"]["actions_frame"] == "as_recorded"
    # object_frame_actions: OSC_POSE's delta position and rotation vector turned into the object's axes (R0^T a);
    # the gripper and any later entries as recorded.
    turned = read(path, RobomimicConfig(object_pos_key="cube_pos", object_quat_key="cube_quat", object_frame_actions=True))
    assert turned.extra["robomimic"]["actions_frame"] == "object"
    for ep, ep0 in zip(turned.episodes, ds.episodes, strict=True):
        a, (_, R0) = truths[ep.name].actions, placed[ep.name]
        assert a.shape[1] > 6
        np.testing.assert_allclose(ep.actions[:, :3], R0.inv().apply(a[:, :3]), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(ep.actions[:, 3:6], R0.inv().apply(a[:, 3:6]), rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(ep.actions[:, 6:], ep0.actions[:, 6:])
        np.testing.assert_array_equal(ep.world_from_eef, ep0.world_from_eef)
    with pytest.raises(ConfigError, match="needs the object's frame"):
        RobomimicConfig(object_frame_actions=True)
    with pytest.raises(ConfigError, match="needs the actions"):
        RobomimicConfig(object_pos_key="cube_pos", object_quat_key="cube_quat", object_frame_actions=True, action_key="")
    with pytest.raises(ConfigError, match="set together"):
        RobomimicConfig(object_pos_key="cube_pos")
    with pytest.raises(DemoError) as e:
        read(path, RobomimicConfig(object_pos_key="cube_pos", object_quat_key="cube_rot"))
    check_demo_error(e.value, path, episode="demo_0", key="obs/cube_rot")
    edit(path, lambda f: replace(f, "data/demo_2/actions", truths["demo_2"].actions[:, :4]))  # not a delta pose
    with pytest.raises(DemoError, match="the actions have 4 entries") as e:
        read(path, RobomimicConfig(object_pos_key="cube_pos", object_quat_key="cube_quat", object_frame_actions=True))
    check_demo_error(e.value, path, episode="demo_2", key="actions")


def test_no_flip_keeps_stored_rows(source):
    path, truths = source
    ds = read(path, RobomimicConfig(flip_images=False))
    np.testing.assert_array_equal(ds.episodes[0].images, truths["demo_0"].images[:, ::-1])


def test_filter_keys_and_control_freq(tmp_path):
    path = tmp_path / "f.hdf5"
    write_robomimic(path, names=("demo_1", "demo_3", "demo_5", "demo_7"), control_freq=10.0,
                    masks={"train": ["demo_1"], "valid": ["demo_5"], "test": ["demo_7"]})
    ds = read(path, RobomimicConfig(train_filter_key="train"))
    assert [e.name for e in ds.episodes] == ["demo_1", "demo_5", "demo_7"]  # demo_3 is in no mask
    assert (ds.train, ds.calib, ds.test) == (["demo_1"], ["demo_5"], ["demo_7"])
    assert ds.extra["robomimic"]["split_keys"] == {"train": "mask/train", "calib": "mask/valid", "test": "mask/test"}
    np.testing.assert_allclose(ds.episodes[0].timestamps, np.arange(5) / 10.0)  # env_args control_freq
    ds = read(path)  # no training mask: train is every demo in neither calib nor test
    assert (ds.train, ds.calib, ds.test) == (["demo_1", "demo_3"], ["demo_5"], ["demo_7"])
    ds = read(path, RobomimicConfig(calib_filter_key="test", test_filter_key="valid"))  # params say which is which
    assert (ds.calib, ds.test) == (["demo_7"], ["demo_5"])
    ds = read(path, RobomimicConfig(calib_filter_key="", test_filter_key="", control_freq=5.0))
    assert (ds.train, ds.calib, ds.test) == ([], [], []) and len(ds.episodes) == 4  # the demos stage splits
    np.testing.assert_allclose(ds.episodes[0].timestamps, np.arange(5) / 5.0)


def test_one_mask_is_halved_alternately(tmp_path):
    path = tmp_path / "h.hdf5"
    names = tuple(f"demo_{i}" for i in range(7))
    write_robomimic(path, names=names, T=2, masks={"valid": ["demo_6", "demo_1", "demo_2", "demo_4", "demo_5"]})
    ds = read(path)
    assert ds.calib == ["demo_1", "demo_4", "demo_6"] and ds.test == ["demo_2", "demo_5"]
    assert ds.train == ["demo_0", "demo_3"]
    same = read(path, RobomimicConfig(calib_filter_key="valid", test_filter_key="valid"))  # one key for both
    assert (same.train, same.calib, same.test) == (ds.train, ds.calib, ds.test)
    only_test = read(path, RobomimicConfig(calib_filter_key="nope", test_filter_key="valid"))
    assert (only_test.calib, only_test.test) == (ds.calib, ds.test)


def test_split_masks_that_cannot_work(tmp_path):
    path = tmp_path / "bad.hdf5"
    write_robomimic(path, masks={"train": ["demo_0", "demo_2"], "valid": ["demo_2"], "test": ["demo_2", "demo_10"]})
    with pytest.raises(DemoError, match=r"\['demo_2'\] are in both the calib mask and the test mask") as e:
        read(path)
    check_demo_error(e.value, path, key="mask/valid")
    with pytest.raises(DemoError, match="both in the training mask") as e:
        read(path, RobomimicConfig(train_filter_key="train", test_filter_key=""))
    check_demo_error(e.value, path, key="mask/train")
    with pytest.raises(DemoError, match="split 'test' is empty") as e:  # one calib demo, nothing left for test
        read(path, RobomimicConfig(test_filter_key=""))
    check_demo_error(e.value, path, key="test")
    with pytest.raises(DemoError, match="neither the calib mask") as e:
        read(path, RobomimicConfig(train_filter_key="train", calib_filter_key="nope", test_filter_key="nope"))
    check_demo_error(e.value, path, key="mask/train")


def test_demos_stage_maps_or_draws_the_splits(source, tmp_path):
    from stages.demos import DemosConfig, SplitConfig, assign_splits

    path, _ = source
    ds = assign_splits(read(path), SplitConfig(), "robomimic")  # auto: the file's masks
    assert (ds.train, ds.calib, ds.test) == (["demo_0"], ["demo_2"], ["demo_10"])
    assert ds.extra["split"]["method"] == "source" and ds.extra["split"]["calib"].startswith("mask/valid")
    unsplit = read(path, RobomimicConfig(calib_filter_key="", test_filter_key=""))
    with pytest.raises(DemoError, match="defines no calib or test split"):
        assign_splits(unsplit, SplitConfig(method="source"), "robomimic")
    drawn = assign_splits(unsplit, SplitConfig(), "robomimic")
    assert sorted(map(len, (drawn.train, drawn.calib, drawn.test))) == [1, 1, 1]
    assert drawn.extra["split"] == {"method": "seeded", "calib_fraction": 1 / 6, "test_fraction": 1 / 6, "seed": 0}
    assert DemosConfig(source="robomimic", path=str(path)).split.method == "auto"


def test_quaternion_near_unit_is_renormalized(source):
    path, truths = source
    with h5py.File(path, "a") as f:
        f["data/demo_0/obs/robot0_eef_quat"][...] *= 1.004
    ds = read(path)
    np.testing.assert_allclose(ds.episodes[0].world_from_eef, truths["demo_0"].world_from_eef, atol=1e-9)


def test_demo_store_round_trip(source, tmp_path):
    path, _ = source
    ds = read(path)
    back = read_demo_store(write_demo_store(ds, tmp_path / "demos.zarr"))
    assert [e.name for e in back.episodes] == [e.name for e in ds.episodes]
    assert (back.train, back.calib, back.test) == (ds.train, ds.calib, ds.test)
    for a, b in zip(ds.episodes, back.episodes, strict=True):
        np.testing.assert_array_equal(a.images, b.images)
        np.testing.assert_array_equal(a.world_from_eef, b.world_from_eef)
        np.testing.assert_array_equal(a.gripper, b.gripper)
    np.testing.assert_array_equal(back.K, ds.K)
    assert back.source == ds.source and back.extra["robomimic"]["env_args"]["env_name"] == "Lift"


# ------------------------------------------------------------------------------------------ bad input


def edit(path, fn):
    with h5py.File(path, "a") as f:
        fn(f)


def replace(f, key, data):
    del f[key]
    f.create_dataset(key, data=data)


def test_missing_file(tmp_path):
    with pytest.raises(DemoError) as e:
        read(tmp_path / "nope.hdf5")
    check_demo_error(e.value, tmp_path / "nope.hdf5")


def test_truncated_file(source):
    path, _ = source
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DemoError) as e:
        read(path)
    check_demo_error(e.value, path)


def test_corrupt_file(tmp_path):
    path = tmp_path / "garbage.hdf5"
    path.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(DemoError) as e:
        read(path)
    check_demo_error(e.value, path)


def test_missing_data_group(tmp_path):
    path = tmp_path / "empty.hdf5"
    with h5py.File(path, "w") as f:
        f.create_group("other")
    with pytest.raises(DemoError) as e:
        read(path)
    check_demo_error(e.value, path, key="data")


def test_missing_key(source):
    path, _ = source
    edit(path, lambda f: f.__delitem__("data/demo_2/obs/robot0_eef_quat"))
    with pytest.raises(DemoError) as e:
        read(path)
    check_demo_error(e.value, path, "demo_2", "obs/robot0_eef_quat")


def test_missing_camera(source):
    path, _ = source
    with pytest.raises(DemoError) as e:
        read(path, RobomimicConfig(camera_key="agentview"))
    check_demo_error(e.value, path, "demo_0", "obs/agentview_image")


def test_missing_filter_key(source):
    path, _ = source
    with pytest.raises(DemoError) as e:
        read(path, RobomimicConfig(train_filter_key="20_percent"))
    check_demo_error(e.value, path, key="mask/20_percent")


def test_mask_names_unknown_demo(source):
    path, _ = source
    edit(path, lambda f: replace(f, "mask/valid", np.array([b"demo_2", b"demo_99"])))
    with pytest.raises(DemoError) as e:
        read(path)
    check_demo_error(e.value, path, key="mask/valid")
    assert "demo_99" in str(e.value)


def test_nan_position(source):
    path, _ = source

    def fn(f):
        f["data/demo_10/obs/robot0_eef_pos"][3, 1] = np.nan

    edit(path, fn)
    with pytest.raises(DemoError) as e:
        read(path)
    check_demo_error(e.value, path, "demo_10", "obs/robot0_eef_pos")
    assert "frame 3" in str(e.value)


def test_inf_quaternion(source):
    path, _ = source

    def fn(f):
        f["data/demo_0/obs/robot0_eef_quat"][1, 3] = np.inf

    edit(path, fn)
    with pytest.raises(DemoError) as e:
        read(path)
    check_demo_error(e.value, path, "demo_0", "obs/robot0_eef_quat")


def test_quaternion_far_from_unit(source):
    path, _ = source

    def fn(f):
        f["data/demo_2/obs/robot0_eef_quat"][2] *= 1.5

    edit(path, fn)
    with pytest.raises(DemoError) as e:
        read(path)
    check_demo_error(e.value, path, "demo_2", "obs/robot0_eef_quat")
    assert "norm 1.5" in str(e.value)


def test_episode_of_length_zero(source):
    path, _ = source

    def fn(f):
        for key in ("obs/robot0_eef_pos", "obs/robot0_eef_quat", "obs/robot0_gripper_qpos", "actions"):
            shape = f[f"data/demo_2/{key}"].shape
            replace(f, f"data/demo_2/{key}", np.zeros((0,) + shape[1:]))
        replace(f, "data/demo_2/obs/robot0_eye_in_hand_image", np.zeros((0, 12, 16, 3), np.uint8))

    edit(path, fn)
    with pytest.raises(DemoError) as e:
        read(path)
    check_demo_error(e.value, path, "demo_2")
    assert "length 0" in str(e.value)


def test_images_and_poses_differ_in_length(source):
    path, truths = source
    edit(path, lambda f: replace(f, "data/demo_0/obs/robot0_eye_in_hand_image", truths["demo_0"].images[:-1]))
    with pytest.raises(DemoError) as e:
        read(path)
    check_demo_error(e.value, path, "demo_0", "obs/robot0_eye_in_hand_image")
    assert "4 frames" in str(e.value) and "5" in str(e.value)


def test_actions_differ_in_length(source):
    path, truths = source
    edit(path, lambda f: replace(f, "data/demo_10/actions", truths["demo_10"].actions[:3]))
    with pytest.raises(DemoError) as e:
        read(path)
    check_demo_error(e.value, path, "demo_10", "actions")


def test_wrong_image_dtype(source):
    path, truths = source
    edit(path, lambda f: replace(f, "data/demo_0/obs/robot0_eye_in_hand_image",
                                 truths["demo_0"].images.astype(np.float32) / 255))
    with pytest.raises(DemoError) as e:
        read(path)
    check_demo_error(e.value, path, "demo_0", "obs/robot0_eye_in_hand_image")
    assert "uint8" in str(e.value)


def test_wrong_image_shape(source):
    path, truths = source
    edit(path, lambda f: replace(f, "data/demo_2/obs/robot0_eye_in_hand_image", truths["demo_2"].images[..., 0]))
    with pytest.raises(DemoError) as e:
        read(path)
    check_demo_error(e.value, path, "demo_2", "obs/robot0_eye_in_hand_image")
    assert "[T, H, W, 3]" in str(e.value)


def test_config_validation():
    with pytest.raises(ConfigError, match="control_freq"):
        RobomimicConfig(control_freq=0.0)
    with pytest.raises(ConfigError, match="fovy_deg"):
        RobomimicConfig(fovy_deg=180.0)
