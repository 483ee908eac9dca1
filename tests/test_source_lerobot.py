"""LeRobot reader (v2.1 and v3.0, video and in-parquet images): round trips and one test per bad input."""

from __future__ import annotations

import io
import json

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from pipeline.demo_store import DemoError, assign_seeded_splits, read_demo_store, write_demo_store
from pipeline.sources.common import CameraConfig, intrinsics_from_fovy
from pipeline.sources.lerobot import LerobotConfig, read_lerobot
from safeset.errors import ConfigError
from tests.source_writers import (
    LEROBOT_IMAGE_KEY,
    VIDEO_MAX_ABS_ERR,
    VIDEO_MEAN_ABS_ERR,
    check_demo_error,
    write_lerobot,
)

POSE_ATOL = 1e-6  # observation.state is float32
CAMERA = CameraConfig(fovy_deg=60.0)
VERSIONS = ("v2.1", "v3.0")


def cfg(**kw):
    return LerobotConfig(gripper_indices=[7], **kw)


def data_file(root, version, episode=0):
    if version == "v2.1":
        return root / f"data/chunk-000/episode_{episode:06d}.parquet"
    return root / f"data/chunk-000/file-{episode // 2:03d}.parquet"


def video_file(root, version, episode=0):
    if version == "v2.1":
        return root / f"videos/chunk-000/{LEROBOT_IMAGE_KEY}/episode_{episode:06d}.mp4"
    return root / f"videos/{LEROBOT_IMAGE_KEY}/chunk-000/file-{episode // 2:03d}.mp4"


def assert_images_close(actual, expected, exact):
    assert actual.dtype == np.uint8 and actual.shape == expected.shape
    err = np.abs(actual.astype(int) - expected.astype(int))
    if exact:
        assert err.max() == 0
    else:
        assert err.max() <= VIDEO_MAX_ABS_ERR and err.mean() <= VIDEO_MEAN_ABS_ERR, (err.max(), err.mean())


@pytest.mark.parametrize("image_mode", ["video", "image"])
@pytest.mark.parametrize("version", VERSIONS)
def test_round_trip(tmp_path, version, image_mode):
    root = tmp_path / "ds"
    # v3.0: episodes 0 and 1 share data and video file 0 (episode 1 starts at from_timestamp 0.5 s),
    # episode 2 is in file 1.
    truths = write_lerobot(root, version=version, image_mode=image_mode)
    ds = read_lerobot(root, cfg(), CAMERA)
    assert [e.name for e in ds.episodes] == [t.name for t in truths]
    for ep, tr in zip(ds.episodes, truths, strict=True):
        assert_images_close(ep.images, tr.images, exact=image_mode == "image")
        np.testing.assert_allclose(ep.world_from_eef, tr.world_from_eef, atol=POSE_ATOL)
        np.testing.assert_allclose(ep.gripper, tr.gripper, rtol=1e-6)
        np.testing.assert_allclose(ep.actions, tr.actions, rtol=1e-6)
        np.testing.assert_allclose(ep.timestamps, tr.timestamps, atol=1e-6)
    assert ds.image_size == (32, 24)
    np.testing.assert_allclose(ds.K, intrinsics_from_fovy(60.0, 32, 24))
    assert (ds.train, ds.calib, ds.test) == ([], [], []) and ds.eef_from_cam is None  # only a "train" split
    assert ds.camera_name == LEROBOT_IMAGE_KEY
    meta = ds.extra["lerobot"]
    assert meta["codebase_version"] == version and meta["fps"] == 10 and meta["image_dtype"] == image_mode
    assert meta["tasks"]["episode_000000"] == ["lift the cube"]
    assert ds.source["kind"] == "lerobot" and ds.source["path"] == str(root)


def test_v3_seeks_to_mid_file_keyframes(tmp_path):
    # One video file for all episodes, a keyframe every 3 frames: episodes 1 and 2 start after a seek.
    root = tmp_path / "ds"
    truths = write_lerobot(root, version="v3.0", lengths=(7, 8, 5), episodes_per_file=3, gop=3)
    with av.open(str(video_file(root, "v3.0", 0))) as c:
        keyframes = [f.time for f in c.decode(video=0) if f.key_frame]
    assert len(keyframes) > 3
    ds = read_lerobot(root, cfg(), CAMERA)
    for ep, tr in zip(ds.episodes, truths, strict=True):
        assert_images_close(ep.images, tr.images, exact=False)


@pytest.mark.parametrize("fmt", ["quat_wxyz", "axis_angle"])
def test_orientation_formats(tmp_path, fmt):
    truths = write_lerobot(tmp_path / "ds", version="v3.0", orientation_format=fmt, image_mode="image")
    indices = [3, 4, 5] if fmt == "axis_angle" else [3, 4, 5, 6]
    grip = [6] if fmt == "axis_angle" else [7]
    ds = read_lerobot(tmp_path / "ds", LerobotConfig(orientation_indices=indices, orientation_format=fmt,
                                                     gripper_indices=grip), CAMERA)
    for ep, tr in zip(ds.episodes, truths, strict=True):
        np.testing.assert_allclose(ep.world_from_eef, tr.world_from_eef, atol=POSE_ATOL)
        np.testing.assert_allclose(ep.gripper, tr.gripper, rtol=1e-6)


def test_splits_map_onto_train_calib_test(tmp_path):
    root = tmp_path / "ds"
    write_lerobot(root, version="v2.1", image_mode="image", lengths=(3, 3, 3, 3),
                  splits={"train": "0:4", "val": "1:2", "test": "3:4"})
    ds = read_lerobot(root, cfg(), CAMERA)
    assert ds.train == ["episode_000000", "episode_000002"]  # LeRobot's "train" spans all: train is the rest
    assert ds.calib == ["episode_000001"] and ds.test == ["episode_000003"]
    assert ds.extra["lerobot"]["split_keys"] == {"calib": "splits.val", "test": "splits.test",
                                                 "train": "every other episode"}
    swapped = read_lerobot(root, cfg(calib_split="test", test_split="val"), CAMERA)
    assert (swapped.calib, swapped.test) == (ds.test, ds.calib)


def test_one_split_is_halved_alternately(tmp_path):
    root = tmp_path / "ds"
    write_lerobot(root, version="v3.0", image_mode="image", lengths=(3,) * 5, splits={"train": "0:2", "val": "2:5"})
    ds = read_lerobot(root, cfg(), CAMERA)
    assert ds.train == ["episode_000000", "episode_000001"]
    assert ds.calib == ["episode_000002", "episode_000004"] and ds.test == ["episode_000003"]
    assert ds.extra["lerobot"]["split_keys"]["test"] == "splits.val (2nd, 4th, ... episodes)"


def test_splits_that_cannot_work(tmp_path):
    root = tmp_path / "overlap"
    write_lerobot(root, version="v2.1", image_mode="image", splits={"val": "0:2", "test": "1:3"})
    with pytest.raises(DemoError, match="in both split 'val' and split 'test'") as e:
        read_lerobot(root, cfg(), CAMERA)
    check_demo_error(e.value, root / "meta" / "info.json", key="splits.val")
    root = tmp_path / "one_val"
    write_lerobot(root, version="v2.1", image_mode="image", splits={"val": "0:1"})
    with pytest.raises(DemoError, match="split 'test' is empty") as e:  # one val episode: nothing left for test
        read_lerobot(root, cfg(), CAMERA)
    check_demo_error(e.value, root, key="test")
    root = tmp_path / "beyond"
    write_lerobot(root, version="v2.1", image_mode="image", splits={"val": "2:5"})
    with pytest.raises(DemoError, match=r"indices \[3, 4\] that the dataset does not have") as e:
        read_lerobot(root, cfg(), CAMERA)
    check_demo_error(e.value, root / "meta" / "info.json", key="splits.val")


def test_quaternion_near_unit_is_renormalized(tmp_path):
    def scale(i, state):
        state[:, 3:7] *= 1.004
        return state

    truths = write_lerobot(tmp_path / "ds", version="v2.1", image_mode="image", state_fn=scale)
    ds = read_lerobot(tmp_path / "ds", cfg(), CAMERA)
    np.testing.assert_allclose(ds.episodes[1].world_from_eef, truths[1].world_from_eef, atol=POSE_ATOL)


@pytest.mark.parametrize("version", VERSIONS)
def test_demo_store_round_trip(tmp_path, version):
    write_lerobot(tmp_path / "ds", version=version)
    ds = assign_seeded_splits(read_lerobot(tmp_path / "ds", cfg(), CAMERA))
    back = read_demo_store(write_demo_store(ds, tmp_path / "demos.zarr"))
    assert (back.train, back.calib, back.test) == (ds.train, ds.calib, ds.test)
    assert [e.name for e in back.episodes] == [e.name for e in ds.episodes]
    for a, b in zip(ds.episodes, back.episodes, strict=True):
        np.testing.assert_array_equal(a.images, b.images)
        np.testing.assert_array_equal(a.world_from_eef, b.world_from_eef)
        np.testing.assert_array_equal(a.timestamps, b.timestamps)
    assert back.extra["lerobot"]["codebase_version"] == version and back.source == ds.source


# ------------------------------------------------------------------------------------------ bad input


def rewrite(path, fn):
    pq.write_table(fn(pq.read_table(path)), path)


def test_not_a_dataset(tmp_path):
    (tmp_path / "ds").mkdir()
    with pytest.raises(DemoError) as e:
        read_lerobot(tmp_path / "ds", cfg(), CAMERA)
    check_demo_error(e.value, tmp_path / "ds" / "meta" / "info.json", key="info.json")


def test_unsupported_version(tmp_path):
    root = tmp_path / "ds"
    write_lerobot(root, image_mode="image")
    info = json.loads((root / "meta/info.json").read_text())
    info["codebase_version"] = "v1.6"
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DemoError) as e:
        read_lerobot(root, cfg(), CAMERA)
    check_demo_error(e.value, root / "meta" / "info.json", key="codebase_version")


@pytest.mark.parametrize("version", VERSIONS)
def test_truncated_parquet(tmp_path, version):
    root = tmp_path / "ds"
    write_lerobot(root, version=version, image_mode="image")
    path = data_file(root, version, episode=2)
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DemoError) as e:
        read_lerobot(root, cfg(), CAMERA)
    check_demo_error(e.value, path)


def test_truncated_episode_metadata(tmp_path):
    root = tmp_path / "ds"
    write_lerobot(root, version="v3.0", image_mode="image")
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(DemoError) as e:
        read_lerobot(root, cfg(), CAMERA)
    check_demo_error(e.value, path)


@pytest.mark.parametrize("version", VERSIONS)
def test_corrupt_video(tmp_path, version):
    root = tmp_path / "ds"
    write_lerobot(root, version=version)
    path = video_file(root, version, episode=2)
    path.write_bytes(np.random.default_rng(0).bytes(2000))
    with pytest.raises(DemoError) as e:
        read_lerobot(root, cfg(), CAMERA)
    check_demo_error(e.value, path, "episode_000002", LEROBOT_IMAGE_KEY)


def test_truncated_video(tmp_path):
    root = tmp_path / "ds"
    write_lerobot(root, version="v2.1", lengths=(5, 30))
    path = video_file(root, "v2.1", episode=1)
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DemoError) as e:
        read_lerobot(root, cfg(), CAMERA)
    check_demo_error(e.value, path, "episode_000001", LEROBOT_IMAGE_KEY)


def test_missing_video(tmp_path):
    root = tmp_path / "ds"
    write_lerobot(root, version="v3.0")
    path = video_file(root, "v3.0", episode=2)
    path.unlink()
    with pytest.raises(DemoError) as e:
        read_lerobot(root, cfg(), CAMERA)
    check_demo_error(e.value, path, "episode_000002", LEROBOT_IMAGE_KEY)


def test_missing_feature(tmp_path):
    root = tmp_path / "ds"
    write_lerobot(root, image_mode="image")
    with pytest.raises(DemoError) as e:
        read_lerobot(root, cfg(state_key="observation.eef_pose"), CAMERA)
    check_demo_error(e.value, root / "meta" / "info.json", key="observation.eef_pose")
    with pytest.raises(DemoError) as e:
        read_lerobot(root, cfg(image_key="observation.images.top"), CAMERA)
    check_demo_error(e.value, root / "meta" / "info.json", key="observation.images.top")


@pytest.mark.parametrize("version", VERSIONS)
def test_missing_column(tmp_path, version):
    root = tmp_path / "ds"
    write_lerobot(root, version=version, image_mode="image")
    path = data_file(root, version, episode=1)
    rewrite(path, lambda t: t.drop_columns(["observation.state"]))
    with pytest.raises(DemoError) as e:
        read_lerobot(root, cfg(), CAMERA)
    check_demo_error(e.value, path, "episode_000000" if version == "v3.0" else "episode_000001",
                     "observation.state")


def test_missing_episode_metadata(tmp_path):
    root = tmp_path / "ds"
    write_lerobot(root, version="v3.0", image_mode="image")
    (root / "meta/episodes/chunk-000/file-000.parquet").unlink()
    with pytest.raises(DemoError) as e:
        read_lerobot(root, cfg(), CAMERA)
    check_demo_error(e.value, root / "meta" / "episodes", key="episodes")


def test_state_index_out_of_range(tmp_path):
    root = tmp_path / "ds"
    write_lerobot(root, image_mode="image")
    with pytest.raises(DemoError) as e:
        read_lerobot(root, LerobotConfig(gripper_indices=[8]), CAMERA)
    check_demo_error(e.value, data_file(root, "v2.1"), "episode_000000", "observation.state")


@pytest.mark.parametrize("version", VERSIONS)
def test_nan_pose(tmp_path, version):
    def nan(i, state):
        if i == 1:
            state[2, 1] = np.nan
        return state

    root = tmp_path / "ds"
    write_lerobot(root, version=version, image_mode="image", state_fn=nan)
    with pytest.raises(DemoError) as e:
        read_lerobot(root, cfg(), CAMERA)
    check_demo_error(e.value, data_file(root, version, 1), "episode_000001", "observation.state")
    assert "frame 2" in str(e.value)


def test_inf_pose(tmp_path):
    def inf(i, state):
        state[0, 5] = np.inf
        return state

    root = tmp_path / "ds"
    write_lerobot(root, image_mode="image", state_fn=inf)
    with pytest.raises(DemoError) as e:
        read_lerobot(root, cfg(), CAMERA)
    check_demo_error(e.value, data_file(root, "v2.1"), "episode_000000", "observation.state")


def test_quaternion_far_from_unit(tmp_path):
    def scale(i, state):
        if i == 2:
            state[1, 3:7] *= 0.5
        return state

    root = tmp_path / "ds"
    write_lerobot(root, version="v3.0", image_mode="image", state_fn=scale)
    with pytest.raises(DemoError) as e:
        read_lerobot(root, cfg(), CAMERA)
    check_demo_error(e.value, data_file(root, "v3.0", 2), "episode_000002", "observation.state")
    assert "norm 0.5" in str(e.value)


@pytest.mark.parametrize("version", VERSIONS)
def test_episode_of_length_zero(tmp_path, version):
    root = tmp_path / "ds"
    write_lerobot(root, version=version, lengths=(5, 0, 4), image_mode="image")
    with pytest.raises(DemoError) as e:
        read_lerobot(root, cfg(), CAMERA)
    check_demo_error(e.value, data_file(root, version, 1), "episode_000001")
    assert "length 0" in str(e.value)


@pytest.mark.parametrize("version", VERSIONS)
def test_video_shorter_than_data(tmp_path, version):
    root = tmp_path / "ds"
    write_lerobot(root, version=version, drop_video_frames={0: 2})
    with pytest.raises(DemoError) as e:
        read_lerobot(root, cfg(), CAMERA)
    check_demo_error(e.value, video_file(root, version, 0), "episode_000000", LEROBOT_IMAGE_KEY)
    assert "3 frames" in str(e.value) and "5 rows" in str(e.value)


def test_data_rows_differ_from_metadata_length(tmp_path):
    root = tmp_path / "ds"
    write_lerobot(root, version="v2.1", image_mode="image")
    path = data_file(root, "v2.1", 1)
    rewrite(path, lambda t: t.slice(0, 4))
    with pytest.raises(DemoError) as e:
        read_lerobot(root, cfg(), CAMERA)
    check_demo_error(e.value, path, "episode_000001", "length")


def test_wrong_image_shape(tmp_path):
    root = tmp_path / "ds"
    write_lerobot(root, version="v3.0", declared_hw=(48, 64))
    with pytest.raises(DemoError) as e:
        read_lerobot(root, cfg(), CAMERA)
    check_demo_error(e.value, video_file(root, "v3.0", 0), "episode_000000", LEROBOT_IMAGE_KEY)
    assert "24x32" in str(e.value) and "48x64" in str(e.value)


def test_wrong_image_dtype(tmp_path):
    root = tmp_path / "ds"
    write_lerobot(root, version="v2.1", image_mode="image")
    path = data_file(root, "v2.1", 0)
    buf = io.BytesIO()
    Image.fromarray(np.full((24, 32), 40000, np.uint16)).save(buf, format="PNG")  # 16-bit grey

    def fn(t):
        cells = t.column(LEROBOT_IMAGE_KEY).to_pylist()
        cells[3] = {"bytes": buf.getvalue(), "path": "frame_000003.png"}
        i = t.column_names.index(LEROBOT_IMAGE_KEY)
        return t.set_column(i, LEROBOT_IMAGE_KEY, pa.array(cells, type=t.schema.field(i).type))

    rewrite(path, fn)
    with pytest.raises(DemoError) as e:
        read_lerobot(root, cfg(), CAMERA)
    check_demo_error(e.value, path, "episode_000000", LEROBOT_IMAGE_KEY)
    assert "row 3" in str(e.value)


def test_no_calibration(tmp_path):
    write_lerobot(tmp_path / "ds", image_mode="image")
    with pytest.raises(DemoError) as e:
        read_lerobot(tmp_path / "ds", cfg(), CameraConfig())
    check_demo_error(e.value, tmp_path / "ds", key="camera")


def test_config_validation():
    with pytest.raises(ConfigError, match="orientation_format"):
        LerobotConfig(orientation_format="euler")
    with pytest.raises(ConfigError, match="orientation_indices"):
        LerobotConfig(orientation_format="axis_angle")
    with pytest.raises(ConfigError, match="position_indices"):
        LerobotConfig(position_indices=[0, 1])


# ------------------------------------------------------------ the same files through lerobot and our reader


def _write_with_lerobot(root, truths, mode: str, vcodec: str = "libsvtav1") -> None:
    """The truths as a v3.0 dataset written by lerobot's own writer (AV1 is its default video codec)."""
    lerobot_dataset = pytest.importorskip("lerobot.datasets.lerobot_dataset")
    H, W = truths[0].images.shape[1:3]
    feats = {LEROBOT_IMAGE_KEY: {"dtype": mode, "shape": (H, W, 3), "names": ["height", "width", "channels"]},
             "observation.state": {"dtype": "float32", "shape": (8,), "names": None},
             "action": {"dtype": "float32", "shape": (7,), "names": None}}
    ds = lerobot_dataset.LeRobotDataset.create(repo_id="t/t", fps=10, features=feats, root=root,
                                               use_videos=mode == "video", vcodec=vcodec)
    for tr in truths:
        state = np.concatenate([tr.pos, tr.quat, tr.gripper[:, :1]], axis=1).astype(np.float32)
        for t in range(len(state)):
            ds.add_frame({LEROBOT_IMAGE_KEY: tr.images[t], "observation.state": state[t],
                          "action": tr.actions[t].astype(np.float32), "task": "reach"})
        ds.save_episode()
    ds.finalize()


@pytest.mark.parametrize("mode,vcodec", [("image", ""), ("video", "libsvtav1"), ("video", "h264")])
def test_lerobot_written_files_read_the_same_both_ways(tmp_path, mode, vcodec):
    from tests.source_writers import make_truth

    truths = [make_truth(f"episode_{i:06d}", L, 24, 32, seed=200 + i, fps=10, n_gripper=1)
              for i, L in enumerate((6, 5, 7))]
    root = tmp_path / "ds"
    _write_with_lerobot(root, truths, mode, vcodec or "libsvtav1")
    if mode == "video":
        with av.open(str(next((root / "videos").rglob("*.mp4")))) as c:
            codec = c.streams.video[0].codec_context.name
            assert codec in {"libsvtav1": ("av1", "libdav1d", "libaom-av1"), "h264": ("h264",)}[vcodec], codec
    ours = read_lerobot(root, cfg(reader="own"), CAMERA)
    theirs = read_lerobot(root, cfg(reader="lerobot"), CAMERA)
    assert ours.extra["lerobot"]["reader"] == "own" and theirs.extra["lerobot"]["reader"] == "lerobot"
    assert [e.name for e in ours.episodes] == [e.name for e in theirs.episodes] == [t.name for t in truths]
    for a, b, tr in zip(ours.episodes, theirs.episodes, truths, strict=True):
        np.testing.assert_array_equal(a.images, b.images)  # the same decoder (PyAV) behind both
        if mode == "image":
            assert_images_close(a.images, tr.images, exact=True)
        else:  # lerobot encodes lossily (yuv420p): each decoded frame is nearest to its own true frame
            d = ((a.images[:, None].astype(float) - tr.images[None].astype(float)) ** 2).mean(axis=(2, 3, 4))
            np.testing.assert_array_equal(d.argmin(axis=1), np.arange(len(tr.images)))
        for key in ("world_from_eef", "gripper", "actions", "timestamps"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)
        np.testing.assert_allclose(a.world_from_eef[:, :3, 3], tr.pos, atol=POSE_ATOL)


def test_reader_lerobot_refuses_v2(tmp_path):
    root = tmp_path / "ds"
    write_lerobot(root, version="v2.1")
    with pytest.raises(DemoError, match="reads v3.0 only"):
        read_lerobot(root, cfg(reader="lerobot"), CAMERA)
    assert read_lerobot(root, cfg(), CAMERA).extra["lerobot"]["reader"] == "own"  # auto: our reader for v2.x


def test_without_lerobot_auto_reads_v3_itself(tmp_path, monkeypatch):
    root = tmp_path / "ds"
    write_lerobot(root, version="v3.0")
    monkeypatch.setitem(__import__("sys").modules, "lerobot.datasets.lerobot_dataset", None)  # import fails
    assert read_lerobot(root, cfg(), CAMERA).extra["lerobot"]["reader"] == "own"
    with pytest.raises(ConfigError, match="needs lerobot"):
        read_lerobot(root, cfg(reader="lerobot"), CAMERA)
