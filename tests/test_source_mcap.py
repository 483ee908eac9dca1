"""MCAP (ROS 2) reader: PoseStamped and /tf-chain round trips, synchronisation, one test per bad input."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.demo_store import DemoError, assign_seeded_splits, read_demo_store, write_demo_store
from pipeline.sources.common import CameraConfig, intrinsics_from_fovy
from pipeline.sources.mcap import McapConfig, read_mcap
from safeset.conventions import so3_log
from safeset.errors import ConfigError
from tests.source_writers import GRIPPER_JOINTS, MCAP_K, check_demo_error, jpeg_roundtrip, write_mcap

POSE_ATOL = 1e-9  # float64 on the wire; the tf chain composes three transforms
FLOAT32_RTOL = 1e-6  # gripper and actions are stored as float32
IMAGE = "/camera/color/image_raw"


def cfg(pose_source="pose_topic", **kw):
    kw.setdefault("joint_state_topic", "/joint_states")
    kw.setdefault("gripper_joints", list(GRIPPER_JOINTS))
    kw.setdefault("action_topic", "/cmd_twist")
    return McapConfig(pose_source=pose_source, **kw)


def read(path, c=None, camera=None):
    return read_mcap(path, c or cfg(), camera or CameraConfig())


def assert_episode(ep, tr, images_exact=True):
    if images_exact:
        np.testing.assert_array_equal(ep.images, tr.images)
    np.testing.assert_allclose(ep.world_from_eef, tr.world_from_eef, atol=POSE_ATOL)
    np.testing.assert_allclose(ep.gripper, tr.gripper, rtol=FLOAT32_RTOL)
    np.testing.assert_allclose(ep.actions, tr.actions, rtol=FLOAT32_RTOL, atol=1e-7)
    np.testing.assert_allclose(ep.timestamps, tr.timestamps, atol=1e-6)


@pytest.mark.parametrize("pose_source", ["pose_topic", "tf"])
def test_round_trip(tmp_path, pose_source):
    path = tmp_path / "ep_0.mcap"
    tr = write_mcap(path, pose_source=pose_source)
    ds = read(path, cfg(pose_source))
    assert [e.name for e in ds.episodes] == ["ep_0"]
    assert (ds.train, ds.calib, ds.test) == ([], [], [])  # MCAP has no split keys: the demos stage draws them
    assert_episode(ds.episodes[0], tr)
    np.testing.assert_allclose(ds.K, tr.extra["K"])  # from camera_info
    assert ds.image_size == (16, 12)
    meta = ds.extra["mcap"]
    assert meta["dropped_frames"] == {"ep_0": 0} and meta["K_from_camera_info"]
    assert meta["image_frame_id"] == "camera_optical" and meta["distortion_model"] == "plumb_bob"
    if pose_source == "tf":
        # world -> base_link (static), world -> arm_link -> tool0 (dynamic): base_link -> tool0 goes up the tree.
        np.testing.assert_allclose(ds.eef_from_cam, tr.extra["eef_from_cam"], atol=1e-12)  # /tf_static
        assert meta["eef_from_cam_from_tf"]
    else:
        assert ds.eef_from_cam is None
    assert ds.source["kind"] == "mcap" and ds.camera_name == IMAGE


@pytest.mark.parametrize("encoding", ["bgr8", "rgba8", "mono8", "png", "jpeg"])
def test_image_encodings(tmp_path, encoding):
    path = tmp_path / "ep.mcap"
    tr = write_mcap(path, encoding=encoding)
    ep = read(path).episodes[0]
    expected = np.stack([jpeg_roundtrip(im) for im in tr.images]) if encoding == "jpeg" else tr.images
    np.testing.assert_array_equal(ep.images, expected)


def test_sync_drops_unmatched_frames(tmp_path):
    path = tmp_path / "ep.mcap"
    tr = write_mcap(path, T=8, missing_pose=(1, 4, 5), pose_source="tf")
    ds = read(path, cfg("tf"))
    ep = ds.episodes[0]
    assert ep.length == 5
    assert_episode(ep, tr)
    assert ds.extra["mcap"]["dropped_frames"] == {"ep": 3} and ds.extra["mcap"]["dropped_frames_total"] == 3


def test_sync_tolerance(tmp_path):
    path = tmp_path / "ep.mcap"
    write_mcap(path, pose_offset_s=0.03)  # poses lag images by 30 ms
    assert read(path, cfg(sync_tolerance_s=0.04)).episodes[0].length == 6
    with pytest.raises(DemoError) as e:
        read(path, cfg(sync_tolerance_s=0.02))  # every frame dropped
    check_demo_error(e.value, path, "ep", IMAGE)
    assert "length 0" in str(e.value)


def test_log_time_fallback(tmp_path):
    path = tmp_path / "ep.mcap"
    tr = write_mcap(path, pose_offset_s=0.0)
    ep = read(path, cfg(use_header_stamp=False)).episodes[0]
    assert_episode(ep, tr)


def test_folder_of_episodes(tmp_path):
    truths = {n: write_mcap(tmp_path / f"{n}.mcap", seed=k, missing_pose=(2,) if n == "ep_10" else ())
              for k, n in enumerate(["ep_10", "ep_2", "ep_1"])}
    ds = read(tmp_path)
    assert [e.name for e in ds.episodes] == ["ep_1", "ep_2", "ep_10"]  # natural order
    for ep in ds.episodes:
        assert_episode(ep, truths[ep.name])
    assert ds.extra["mcap"]["dropped_frames"] == {"ep_1": 0, "ep_2": 0, "ep_10": 1}


def test_finite_difference_actions(tmp_path):
    path = tmp_path / "ep.mcap"
    tr = write_mcap(path, twist_actions=False, joint_state=False)
    ep = read(path, cfg(action_topic="", joint_state_topic="")).episodes[0]
    assert ep.actions.shape == (6, 6) and ep.gripper.shape == (6, 0)
    dt = np.diff(tr.timestamps)[:, None]
    np.testing.assert_allclose(ep.actions[:-1, :3], np.diff(tr.pos, axis=0) / dt, rtol=1e-5, atol=1e-6)
    R = tr.world_from_eef[:, :3, :3]
    omega = so3_log(R[1:] @ np.swapaxes(R[:-1], -1, -2)) / dt
    np.testing.assert_allclose(ep.actions[:-1, 3:], omega, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(ep.actions[-1], 0.0)


def test_camera_params_without_camera_info(tmp_path):
    path = tmp_path / "ep.mcap"
    write_mcap(path, camera_info=False)
    ds = read(path, camera=CameraConfig(fovy_deg=50.0))
    np.testing.assert_allclose(ds.K, intrinsics_from_fovy(50.0, 16, 12))
    with pytest.raises(DemoError) as e:
        read(path)
    check_demo_error(e.value, path, key="camera")


def test_camera_params_override_source(tmp_path):
    path = tmp_path / "ep.mcap"
    write_mcap(path, pose_source="tf")
    K = [[10.0, 0, 8], [0, 10.0, 6], [0, 0, 1]]
    ds = read(path, cfg("tf"), CameraConfig(K=K, eef_from_cam=np.eye(4).tolist()))
    np.testing.assert_allclose(ds.K, K)
    np.testing.assert_allclose(ds.eef_from_cam, np.eye(4))
    assert not ds.extra["mcap"]["K_from_camera_info"] and not ds.extra["mcap"]["eef_from_cam_from_tf"]
    # A K in OpenCV's convention (as cv2.calibrateCamera gives it) moves by half a pixel, like CameraInfo's.
    ds = read(path, cfg("tf"), CameraConfig(K=K, K_convention="opencv"))
    np.testing.assert_allclose(ds.K, [[10.0, 0, 8.5], [0, 10.0, 6.5], [0, 0, 1]])


def test_camera_info_K_is_moved_into_safesets_pixel_convention(tmp_path):
    """ROS puts the first pixel's centre at (0, 0), safeset its corner: the message's cx, cy are 0.5 px less
    than the demo store's, and the same point projects to ROS's pixel + 0.5 through both."""
    import cv2

    path = tmp_path / "ep.mcap"
    write_mcap(path)
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as fh:
        msg = next(m for _, _, _, m in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
            topics=["/camera/color/camera_info"]))
    K_ros = np.asarray(msg.k, float).reshape(3, 3)
    ds = read(path)
    np.testing.assert_allclose(ds.K[:2, 2], K_ros[:2, 2] + 0.5)
    np.testing.assert_array_equal(ds.K[:2, :2], K_ros[:2, :2])
    p = np.array([[0.03, -0.02, 0.5], [-0.1, 0.05, 0.8]])
    uv_cv = cv2.projectPoints(p, np.zeros(3), np.zeros(3), K_ros, None)[0].reshape(-1, 2)
    np.testing.assert_allclose(ds.camera.project(p)[0], uv_cv + 0.5, atol=1e-9)


# A RealSense-like radial-tangential lens (5 and 8 coefficients) and a GoPro-like fisheye; K is MCAP_K.
PLUMB_BOB_D = [0.11, -0.24, 0.001, -0.002, 0.09]
RATIONAL_D = [0.3, -0.1, 0.001, 0.002, 0.01, 0.25, -0.05, 0.02]
EQUIDISTANT_D = [-0.03, 0.01, -0.004, 0.001]


@pytest.mark.parametrize(("ros_model", "D", "model", "stored_D"), [
    ("plumb_bob", PLUMB_BOB_D, "opencv", PLUMB_BOB_D + [0.0] * 3),  # opencv's D is padded to 8
    ("rational_polynomial", RATIONAL_D, "opencv", RATIONAL_D),
    ("equidistant", EQUIDISTANT_D, "fisheye", EQUIDISTANT_D),
    ("plumb_bob", [0.0] * 5, "opencv", [0.0] * 8),  # an undistorted RealSense stream: a pinhole in effect
    ("", [], "pinhole", []),
])
def test_camera_info_lens_model(tmp_path, ros_model, D, model, stored_D):
    """CameraInfo's distortion_model + d become the dataset's lens, and the demo store keeps it."""
    folder = tmp_path / "bags"
    folder.mkdir()
    for i in range(3):
        write_mcap(folder / f"ep_{i}.mcap", seed=i, distortion_model=ros_model, distortion=D)
    ds = read(folder)
    assert ds.camera_model == model and list(ds.D) == stored_D
    assert ds.camera.model == model and ds.camera.is_pinhole == (not any(D))
    np.testing.assert_allclose(ds.camera.K, MCAP_K)
    meta = ds.extra["mcap"]
    assert meta["lens_from_camera_info"] and meta["distortion_model"] == (ros_model or None)
    back = read_demo_store(write_demo_store(assign_seeded_splits(ds), tmp_path / "demos.zarr"))
    assert back.camera == ds.camera


def test_camera_params_override_the_lens(tmp_path):
    """demos.camera.model / D replace camera_info's lens (even one the reader does not support)."""
    path = tmp_path / "ep.mcap"
    write_mcap(path, distortion_model="kannala_brandt", distortion=[0.1, 0.2, 0.3, 0.4])
    ds = read(path, camera=CameraConfig(model="fisheye", D=EQUIDISTANT_D))
    assert ds.camera_model == "fisheye" and list(ds.D) == EQUIDISTANT_D
    assert not ds.extra["mcap"]["lens_from_camera_info"]
    ds = read(path, camera=CameraConfig(model="pinhole"))
    assert ds.camera.is_pinhole and ds.D == ()


@pytest.mark.parametrize(("ros_model", "D", "match"), [
    ("kannala_brandt", [0.1, 0.2, 0.3, 0.4], "distortion_model 'kannala_brandt' is not supported"),
    ("", [0.1, 0.0, 0.0, 0.0, 0.0], r"non-zero distortion .* without a distortion_model"),
    ("equidistant", [0.1, 0.2], "takes 4 distortion coefficients, got 2"),
])
def test_camera_info_lens_errors(tmp_path, ros_model, D, match):
    """An unsupported model, or distortion without a model, stops the reader: never a silent pinhole."""
    path = tmp_path / "ep.mcap"
    write_mcap(path, distortion_model=ros_model, distortion=D)
    with pytest.raises(DemoError, match=match) as e:
        read(path)
    check_demo_error(e.value, path, "ep", "/camera/color/camera_info")
    assert "demos.camera.model" in str(e.value)  # what to do about it


def test_camera_info_lens_must_agree_across_files(tmp_path):
    write_mcap(tmp_path / "ep_0.mcap", distortion_model="equidistant", distortion=EQUIDISTANT_D)
    write_mcap(tmp_path / "ep_1.mcap", seed=1, distortion_model="plumb_bob", distortion=PLUMB_BOB_D)
    with pytest.raises(DemoError, match="lens opencv .* differs from fisheye") as e:
        read(tmp_path)
    check_demo_error(e.value, tmp_path / "ep_1.mcap", "ep_1", "/camera/color/camera_info")


def test_quaternion_near_unit_is_renormalized(tmp_path):
    path = tmp_path / "ep.mcap"
    tr = write_mcap(path, pose_fn=lambda i, p, q: (p, q * 1.004))
    np.testing.assert_allclose(read(path).episodes[0].world_from_eef, tr.world_from_eef, atol=POSE_ATOL)


@pytest.mark.parametrize("pose_source", ["pose_topic", "tf"])
def test_demo_store_round_trip(tmp_path, pose_source):
    folder = tmp_path / "bags"
    folder.mkdir()
    for i in range(3):  # one episode per file; three fill train, calib and test
        write_mcap(folder / f"ep_{i}.mcap", pose_source=pose_source, seed=i)
    ds = assign_seeded_splits(read(folder, cfg(pose_source)))
    back = read_demo_store(write_demo_store(ds, tmp_path / "demos.zarr"))
    assert sorted(back.train + back.calib + back.test) == ["ep_0", "ep_1", "ep_2"]
    a, b = ds.episodes[0], back.episodes[0]
    np.testing.assert_array_equal(a.images, b.images)
    np.testing.assert_array_equal(a.world_from_eef, b.world_from_eef)
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(back.K, ds.K)
    assert (back.eef_from_cam is None) == (ds.eef_from_cam is None)
    assert back.extra["mcap"]["dropped_frames"] == {"ep_0": 0, "ep_1": 0, "ep_2": 0}


# ------------------------------------------------------------------------------------------ bad input


def test_missing_path(tmp_path):
    with pytest.raises(DemoError) as e:
        read(tmp_path / "nope.mcap")
    check_demo_error(e.value, tmp_path / "nope.mcap")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DemoError) as e:
        read(tmp_path / "empty")
    check_demo_error(e.value, tmp_path / "empty")


def test_truncated_file(tmp_path):
    path = tmp_path / "ep.mcap"
    write_mcap(path, T=20, H=32, W=48)
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DemoError) as e:
        read(path)
    check_demo_error(e.value, path, "ep")


def test_corrupt_file(tmp_path):
    path = tmp_path / "ep.mcap"
    path.write_bytes(np.random.default_rng(0).bytes(3000))
    with pytest.raises(DemoError) as e:
        read(path)
    check_demo_error(e.value, path, "ep")


def test_missing_image_topic(tmp_path):
    path = tmp_path / "ep.mcap"
    write_mcap(path)
    with pytest.raises(DemoError) as e:
        read(path, cfg(image_topic="/wrist/image_raw"))
    check_demo_error(e.value, path, "ep", "/wrist/image_raw")
    assert "/camera/color/image_raw" in str(e.value)  # the topics the file has


def test_missing_pose_topic(tmp_path):
    path = tmp_path / "ep.mcap"
    write_mcap(path, pose_source="tf")
    with pytest.raises(DemoError) as e:
        read(path, cfg("pose_topic"))
    check_demo_error(e.value, path, "ep", "/eef_pose")


def test_missing_tf_chain(tmp_path):
    path = tmp_path / "ep.mcap"
    write_mcap(path, pose_source="tf")
    with pytest.raises(DemoError) as e:
        read(path, cfg("tf", eef_frame="panda_hand"))
    check_demo_error(e.value, path, "ep", "/tf")
    assert "panda_hand" in str(e.value)


def test_missing_gripper_joint(tmp_path):
    path = tmp_path / "ep.mcap"
    write_mcap(path)
    with pytest.raises(DemoError) as e:
        read(path, cfg(gripper_joints=["panda_finger_joint1"]))
    check_demo_error(e.value, path, "ep", "/joint_states")


@pytest.mark.parametrize("pose_source", ["pose_topic", "tf"])
def test_nan_pose(tmp_path, pose_source):
    def fn(i, p, q):
        if i == 3:
            p[0] = np.nan
        return p, q

    path = tmp_path / "ep.mcap"
    write_mcap(path, pose_source=pose_source, pose_fn=fn)
    with pytest.raises(DemoError) as e:
        read(path, cfg(pose_source))
    check_demo_error(e.value, path, "ep", "/eef_pose" if pose_source == "pose_topic" else "/tf")
    assert "NaN" in str(e.value)


@pytest.mark.parametrize("pose_source", ["pose_topic", "tf"])
def test_quaternion_far_from_unit(tmp_path, pose_source):
    def fn(i, p, q):
        return p, (q * 2.0 if i == 2 else q)

    path = tmp_path / "ep.mcap"
    write_mcap(path, pose_source=pose_source, pose_fn=fn)
    with pytest.raises(DemoError) as e:
        read(path, cfg(pose_source))
    check_demo_error(e.value, path, "ep", "/eef_pose" if pose_source == "pose_topic" else "/tf")
    assert "norm 2" in str(e.value)


def test_unsupported_encoding(tmp_path):
    path = tmp_path / "ep.mcap"
    write_mcap(path, encoding="16UC1")
    with pytest.raises(DemoError) as e:
        read(path)
    check_demo_error(e.value, path, "ep", IMAGE)
    assert "16UC1" in str(e.value)


def test_image_data_does_not_match_shape(tmp_path):
    def fn(i, msg):
        if i == 2:
            msg["data"] = msg["data"][:-10]
        return msg

    path = tmp_path / "ep.mcap"
    write_mcap(path, image_fn=fn)
    with pytest.raises(DemoError) as e:
        read(path)
    check_demo_error(e.value, path, "ep", IMAGE)
    assert "message 2" in str(e.value)


def test_image_size_changes(tmp_path):
    def fn(i, msg):
        if i == 4:  # a valid 8x12 image in the middle of 16x12 ones
            msg.update(width=8, step=8 * 3, data=np.zeros((12, 8, 3), np.uint8).tobytes())
        return msg

    path = tmp_path / "ep.mcap"
    write_mcap(path, image_fn=fn, camera_info=False)
    with pytest.raises(DemoError) as e:
        read(path, camera=CameraConfig(fovy_deg=60))
    check_demo_error(e.value, path, "ep", IMAGE)


def test_corrupt_compressed_image(tmp_path):
    def fn(i, msg):
        if i == 1:
            msg["data"] = b"\xff\xd8not a jpeg"
        return msg

    path = tmp_path / "ep.mcap"
    write_mcap(path, encoding="jpeg", image_fn=fn)
    with pytest.raises(DemoError) as e:
        read(path)
    check_demo_error(e.value, path, "ep", IMAGE)
    assert "message 1" in str(e.value)


def test_config_validation():
    with pytest.raises(ConfigError, match="pose_source"):
        McapConfig(pose_source="odom")
    with pytest.raises(ConfigError, match="sync_tolerance_s"):
        McapConfig(sync_tolerance_s=0.0)
