"""Writers of small demo sources under tmp_path, with the ground truth each reader must recover.

- :func:`write_robomimic`: a robomimic HDF5 file (images stored upside down, as robosuite renders them).
- :func:`write_lerobot`: a LeRobot dataset folder, format v2.1 or v3.0, camera as mp4 (H.264 yuv444p,
  qp 0 via PyAV) or as PNG images inside the parquet.
- :func:`write_mcap`: a ROS 2 MCAP episode written with ``mcap_ros2.writer.Writer``, pose from a
  PoseStamped topic or from a /tf chain with an upward (inverted) edge, optional camera_info (any
  distortion_model and d), joint states, twist actions and a static camera transform.
- :func:`through_lens`: a synthetic demo set seen through another lens (a fisheye, a radial-tangential
  camera), every frame ray cast at its exact pose: distorted frames with ground-truth poses.
"""

from __future__ import annotations

import io
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import av
import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from mcap_ros2.writer import Writer as McapWriter
from PIL import Image

from safeset.camera import K_to_opencv
from safeset.conventions import (
    invert_pose,
    make_pose,
    matrix_to_quat,
    pose_from_pos_quat,
    so3_exp,
    so3_log,
    xyzw_to_wxyz,
)

# H.264 at qp 0 is lossless in YUV; the RGB <-> YUV 4:4:4 conversions round, so pixels differ by a few levels.
VIDEO_MAX_ABS_ERR = 3
VIDEO_MEAN_ABS_ERR = 1.0


@dataclass
class Truth:
    """What a reader must return for one episode (images top row first, RGB)."""

    name: str
    images: np.ndarray  # [T, H, W, 3] uint8
    pos: np.ndarray  # [T, 3]
    quat: np.ndarray  # [T, 4] (x, y, z, w)
    gripper: np.ndarray  # [T, G]
    actions: np.ndarray  # [T, A]
    timestamps: np.ndarray  # [T] seconds from the episode start
    extra: dict = field(default_factory=dict)

    @property
    def world_from_eef(self) -> np.ndarray:
        return pose_from_pos_quat(self.pos, self.quat)


def make_truth(name: str, T: int, H: int, W: int, seed: int, fps: float = 10.0, n_gripper: int = 2,
               n_action: int = 7) -> Truth:
    """A smooth random episode: a drifting eef pose and frames of coloured ramps that move with time."""
    rng = np.random.default_rng(seed)
    pos = np.cumsum(rng.normal(scale=0.01, size=(T, 3)), axis=0) + [0.5, 0.0, 0.3]
    phi = rng.normal(scale=0.5, size=3) + np.arange(T)[:, None] * rng.normal(scale=0.05, size=3)
    quat = matrix_to_quat(so3_exp(phi))
    yy, xx = np.mgrid[0:H, 0:W]
    off = rng.integers(0, 256, size=3)
    t = np.arange(T)[:, None, None]
    images = np.stack([(xx * 7 + t * 11 + off[0]) % 256, (yy * 9 + t * 5 + off[1]) % 256,
                       ((xx + 2 * yy) * 3 + t * 13 + off[2]) % 256], axis=-1).astype(np.uint8)
    return Truth(
        name=name,
        images=images,
        pos=pos,
        quat=quat,
        gripper=rng.uniform(0, 0.04, size=(T, n_gripper)),
        actions=rng.uniform(-1, 1, size=(T, n_action)),
        timestamps=np.arange(T) / fps,
    )


# ------------------------------------------------------------------------------------------ robomimic


def write_robomimic(path: Path, names: tuple[str, ...] = ("demo_0", "demo_2", "demo_10"), T: int = 5,
                    H: int = 12, W: int = 16, masks: dict[str, list[str]] | None = None,
                    camera: str = "robot0_eye_in_hand", control_freq: float = 20.0) -> dict[str, Truth]:
    """A robomimic file with ``names`` demos of ``T`` frames; returns the truth per demo name."""
    truths = {}
    env_args = {"env_name": "Lift", "type": 1, "env_kwargs": {"control_freq": control_freq, "camera_names": [camera]}}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps(env_args)
        data.attrs["total"] = len(names) * T
        for k, name in enumerate(names):
            tr = make_truth(name, T, H, W, seed=k, fps=control_freq)
            g = data.create_group(name)
            g.attrs["num_samples"] = T
            obs = g.create_group("obs")
            obs.create_dataset(f"{camera}_image", data=tr.images[:, ::-1])  # robosuite renders upside down
            obs.create_dataset("robot0_eef_pos", data=tr.pos)
            obs.create_dataset("robot0_eef_quat", data=tr.quat)
            obs.create_dataset("robot0_gripper_qpos", data=tr.gripper)
            g.create_dataset("actions", data=tr.actions)
            truths[name] = tr
        if masks:
            m = f.create_group("mask")
            for key, members in masks.items():
                m.create_dataset(key, data=np.array([n.encode() for n in members], dtype="S"))
    return truths


# -------------------------------------------------------------------------------------------- lerobot

LEROBOT_IMAGE_KEY = "observation.images.wrist"


def write_mp4(path: Path, frames: np.ndarray, fps: int, gop: int | None = None) -> None:
    """Frames [N, H, W, 3] uint8 as H.264 yuv444p at qp 0 (near lossless), one frame every 1/fps s.

    ``gop`` sets the keyframe interval (x264's default is 250, so short test videos have one keyframe).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height = frames.shape[2], frames.shape[1]
        s.pix_fmt = "yuv444p"
        s.options = {"qp": "0", "preset": "ultrafast", **({"g": str(gop), "keyint_min": str(gop)} if gop else {})}
        for im in frames:
            for p in s.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(im), format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def _png(im: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(im).save(buf, format="PNG")
    return buf.getvalue()


def _state(tr: Truth, orientation_format: str) -> np.ndarray:
    """[T, 8] (pos, quat, gripper0) or [T, 7] (pos, rotvec, gripper0) as LeRobot's observation.state."""
    if orientation_format == "quat_xyzw":
        rot = tr.quat
    elif orientation_format == "quat_wxyz":
        rot = xyzw_to_wxyz(tr.quat)
    else:
        rot = so3_log(tr.world_from_eef[:, :3, :3])
    return np.concatenate([tr.pos, rot, tr.gripper[:, :1]], axis=1)


def write_lerobot(root: Path, version: str = "v2.1", lengths: tuple[int, ...] = (5, 6, 4), H: int = 24,
                  W: int = 32, fps: int = 10, image_mode: str = "video", orientation_format: str = "quat_xyzw",
                  episodes_per_file: int = 2, splits: dict[str, str] | None = None,
                  state_fn: Callable[[int, np.ndarray], np.ndarray] | None = None,
                  drop_video_frames: dict[int, int] | None = None,
                  declared_hw: tuple[int, int] | None = None, gop: int | None = None) -> list[Truth]:
    """A LeRobot dataset with one episode per entry of ``lengths``; returns the truth per episode.

    Args:
        root: dataset folder to create.
        version: "v2.1" (one file per episode) or "v3.0" (``episodes_per_file`` episodes per data and
            video file).
        image_mode: "video" (mp4) or "image" (PNG bytes inside the parquet).
        orientation_format: layout of the orientation in ``observation.state``.
        splits: info.json ``splits``; default {"train": "0:N"}.
        state_fn: (episode_index, state [T, D]) -> state, to corrupt the stored state.
        drop_video_frames: episode_index -> number of trailing frames left out of its video.
        declared_hw: (H, W) written into info.json, to declare a size the frames do not have.
        gop: keyframe interval of the mp4 files.
    """
    n = len(lengths)
    truths = [make_truth(f"episode_{i:06d}", L, H, W, seed=100 + i, fps=fps, n_gripper=1) for i, L in
              enumerate(lengths)]
    dh, dw = declared_hw or (H, W)
    state_dim = 7 if orientation_format == "axis_angle" else 8
    cam_feature: dict = {"dtype": image_mode, "shape": [dh, dw, 3], "names": ["height", "width", "channels"]}
    if image_mode == "video":
        cam_feature["info"] = {"video.height": dh, "video.width": dw, "video.codec": "h264",
                               "video.pix_fmt": "yuv444p", "video.is_depth_map": False, "video.fps": fps,
                               "video.channels": 3, "has_audio": False}
    features = {
        LEROBOT_IMAGE_KEY: cam_feature,
        "observation.state": {"dtype": "float32", "shape": [state_dim], "names": None},
        "action": {"dtype": "float32", "shape": [7], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    info = {
        "codebase_version": version,
        "robot_type": "panda",
        "total_episodes": n,
        "total_frames": int(sum(lengths)),
        "total_tasks": 1,
        "chunks_size": 1000,
        "fps": fps,
        "splits": splits or {"train": f"0:{n}"},
        "features": features,
    }
    if version == "v2.1":
        info.update(total_chunks=1, total_videos=n if image_mode == "video" else 0,
                    data_path="data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                    video_path=("videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
                                if image_mode == "video" else None))
    else:
        info.update(data_files_size_in_mb=100, video_files_size_in_mb=200,
                    data_path="data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                    video_path=("videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
                                if image_mode == "video" else None))
    (root / "meta").mkdir(parents=True, exist_ok=True)
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))

    # Per-episode tables, global index running over the whole dataset.
    tables, start = [], 0
    for i, tr in enumerate(truths):
        L = lengths[i]
        state = _state(tr, orientation_format)
        if state_fn is not None:
            state = state_fn(i, state)
        cols = {
            "observation.state": pa.array(list(state.astype(np.float32)), type=pa.list_(pa.float32(), state_dim)),
            "action": pa.array([list(a) for a in tr.actions.astype(np.float32)], type=pa.list_(pa.float32())),
            "timestamp": pa.array((np.arange(L) / fps).astype(np.float32)),
            "frame_index": pa.array(np.arange(L, dtype=np.int64)),
            "episode_index": pa.array(np.full(L, i, np.int64)),
            "index": pa.array(np.arange(start, start + L, dtype=np.int64)),
            "task_index": pa.array(np.zeros(L, np.int64)),
        }
        if image_mode == "image":
            struct = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
            cols[LEROBOT_IMAGE_KEY] = pa.array([{"bytes": _png(im), "path": f"frame_{t:06d}.png"}
                                                for t, im in enumerate(tr.images)], type=struct)
        tables.append(pa.table(cols))
        start += L
    drop = drop_video_frames or {}

    def frames_of(i: int) -> np.ndarray:
        return truths[i].images[: lengths[i] - drop.get(i, 0)]

    if version == "v2.1":
        with open(root / "meta" / "episodes.jsonl", "w") as fh:
            for i, L in enumerate(lengths):
                fh.write(json.dumps({"episode_index": i, "tasks": ["lift the cube"], "length": L}) + "\n")
        (root / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "lift the cube"}) + "\n")
        for i, table in enumerate(tables):
            p = root / info["data_path"].format(episode_chunk=0, episode_index=i)
            p.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(table, p)
            if image_mode == "video" and lengths[i] > 0:
                write_mp4(root / info["video_path"].format(episode_chunk=0, video_key=LEROBOT_IMAGE_KEY,
                                                           episode_index=i), frames_of(i), fps, gop)
        return truths

    # v3.0: group episodes into files; from/to timestamps count the frames already in the video file.
    rows, frame_start = [], 0
    for file_index, first in enumerate(range(0, n, episodes_per_file)):
        members = list(range(first, min(first + episodes_per_file, n)))
        p = root / info["data_path"].format(chunk_index=0, file_index=file_index)
        p.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.concat_tables([tables[i] for i in members]), p)
        t_video = 0.0
        for i in members:
            row = {"episode_index": i, "tasks": ["lift the cube"], "length": lengths[i],
                   "data/chunk_index": 0, "data/file_index": file_index,
                   "dataset_from_index": frame_start, "dataset_to_index": frame_start + lengths[i],
                   "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
            if image_mode == "video":  # the span of the frames actually in the file, as lerobot measures it
                row.update({f"videos/{LEROBOT_IMAGE_KEY}/chunk_index": 0,
                            f"videos/{LEROBOT_IMAGE_KEY}/file_index": file_index,
                            f"videos/{LEROBOT_IMAGE_KEY}/from_timestamp": t_video,
                            f"videos/{LEROBOT_IMAGE_KEY}/to_timestamp": t_video + len(frames_of(i)) / fps})
            t_video += len(frames_of(i)) / fps
            frame_start += lengths[i]
            rows.append(row)
        if image_mode == "video":
            write_mp4(root / info["video_path"].format(video_key=LEROBOT_IMAGE_KEY, chunk_index=0,
                                                       file_index=file_index),
                      np.concatenate([frames_of(i) for i in members]), fps, gop)
    ep_path = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    ep_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), ep_path)
    pq.write_table(pa.table({"task_index": [0], "task": ["lift the cube"]}), root / "meta" / "tasks.parquet")
    return truths


# ----------------------------------------------------------------------------------------------- mcap

_TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
_HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
_SEP = "=" * 80 + "\n"
_VECTOR3 = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n"
_QUAT = "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
_POINT = "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"


def _msgdef(main: str, *deps: str) -> str:
    return main + "".join(_SEP + d for d in deps)


MSGDEFS = {
    "sensor_msgs/msg/Image": _msgdef(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
        "uint32 step\nuint8[] data\n", _HEADER, _TIME),
    "sensor_msgs/msg/CompressedImage": _msgdef("std_msgs/Header header\nstring format\nuint8[] data\n",
                                               _HEADER, _TIME),
    "sensor_msgs/msg/CameraInfo": _msgdef(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n"
        "float64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\n"
        "sensor_msgs/RegionOfInterest roi\n", _HEADER, _TIME,
        "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\n"
        "bool do_rectify\n"),
    "geometry_msgs/msg/PoseStamped": _msgdef(
        "std_msgs/Header header\ngeometry_msgs/Pose pose\n", _HEADER, _TIME,
        "MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
        _POINT, _QUAT),
    "tf2_msgs/msg/TFMessage": _msgdef(
        "geometry_msgs/TransformStamped[] transforms\n",
        "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\n"
        "geometry_msgs/Transform transform\n", _HEADER, _TIME,
        "MSG: geometry_msgs/Transform\ngeometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n",
        _VECTOR3, _QUAT),
    "sensor_msgs/msg/JointState": _msgdef(
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n",
        _HEADER, _TIME),
    "geometry_msgs/msg/TwistStamped": _msgdef(
        "std_msgs/Header header\ngeometry_msgs/Twist twist\n", _HEADER, _TIME,
        "MSG: geometry_msgs/Twist\ngeometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n", _VECTOR3),
}

MCAP_K = np.array([[20.0, 0.0, 8.0], [0.0, 21.0, 6.0], [0.0, 0.0, 1.0]])  # safeset's convention (written as ROS's)
MCAP_T0 = 1_700_000_000.0  # header stamps start here (seconds)
GRIPPER_JOINTS = ["finger_joint1", "finger_joint2"]


def _header(t: float, frame: str) -> dict:
    sec = int(np.floor(t))
    return {"stamp": {"sec": sec, "nanosec": int(round((t - sec) * 1e9))}, "frame_id": frame}


def _tf(t: float, parent: str, child: str, T: np.ndarray) -> dict:
    q = matrix_to_quat(T[:3, :3])
    return {"header": _header(t, parent), "child_frame_id": child,
            "transform": {"translation": dict(zip("xyz", T[:3, 3], strict=True)),
                          "rotation": dict(zip("xyzw", q, strict=True))}}


def _image_msg(t: float, im: np.ndarray, encoding: str) -> tuple[str, dict]:
    H, W = im.shape[:2]
    if encoding in ("jpeg", "png"):
        buf = io.BytesIO()
        Image.fromarray(im).save(buf, format=encoding.upper(), **({"quality": 95} if encoding == "jpeg" else {}))
        return "sensor_msgs/msg/CompressedImage", {"header": _header(t, "camera_optical"), "format": encoding,
                                                   "data": buf.getvalue()}
    if encoding == "rgb8":
        data = im
    elif encoding == "bgr8":
        data = im[..., ::-1]
    elif encoding == "rgba8":
        data = np.concatenate([im, np.full((H, W, 1), 255, np.uint8)], axis=2)
    elif encoding == "mono8":
        data = im[..., :1]
    else:  # an unsupported encoding, bytes as rgb8
        data = im
    c = data.shape[2]
    # Pad each row by 4 bytes so that readers must honour `step`.
    rows = np.concatenate([data.reshape(H, W * c), np.zeros((H, 4), np.uint8)], axis=1)
    return "sensor_msgs/msg/Image", {"header": _header(t, "camera_optical"), "height": H, "width": W,
                                     "encoding": encoding, "is_bigendian": 0, "step": W * c + 4,
                                     "data": np.ascontiguousarray(rows).tobytes()}


def write_mcap(path: Path, T: int = 6, H: int = 12, W: int = 16, seed: int = 0, fps: float = 10.0,
               pose_source: str = "pose_topic", encoding: str = "rgb8", camera_info: bool = True,
               joint_state: bool = True, twist_actions: bool = True, camera_tf: bool = True,
               missing_pose: tuple[int, ...] = (), pose_offset_s: float = 0.003,
               pose_fn: Callable[[int, np.ndarray, np.ndarray], tuple] | None = None,
               image_fn: Callable[[int, dict], dict] | None = None, distortion_model: str = "plumb_bob",
               distortion: list[float] | None = None) -> Truth:
    """One MCAP episode of ``T`` images at ``fps``; returns the truth for the frames a reader keeps.

    Args:
        pose_source: "pose_topic" (/eef_pose PoseStamped) or "tf": /tf with world -> arm_link -> tool0 and
            /tf_static world -> base_link, so base_link -> tool0 goes up the tree through an inverted edge.
        encoding: rgb8, bgr8, rgba8, mono8 (Image) or jpeg, png (CompressedImage).
        missing_pose: image indices with no pose sample: the reader must drop them.
        pose_offset_s: pose stamps lag image stamps by this much (inside the default tolerance).
        pose_fn: (i, pos [3], quat [4]) -> (pos, quat) written for pose sample i, to corrupt it.
        image_fn: (i, message dict) -> message dict, to corrupt image i.
        distortion_model, distortion: camera_info's ``distortion_model`` and ``d`` (default plumb_bob, 5 zeros).
    """
    tr = make_truth(path.stem, T, H, W, seed=seed, fps=fps, n_gripper=2, n_action=6)
    if encoding == "mono8":
        tr.images = np.repeat(tr.images[..., :1], 3, axis=3)
    times = MCAP_T0 + np.arange(T) / fps
    rng = np.random.default_rng(seed + 1)
    world_from_base = make_pose(so3_exp(rng.normal(size=3)), rng.normal(size=3))
    tool_from_cam = make_pose(so3_exp([0.1, -0.2, 0.3]), [0.05, 0.0, 0.02])
    with open(path, "wb") as fh, McapWriter(fh) as w:
        schemas = {name: w.register_msgdef(name, text) for name, text in MSGDEFS.items()}
        if pose_source == "tf":
            msgs = [_tf(times[0], "world", "base_link", world_from_base)]
            if camera_tf:
                msgs.append(_tf(times[0], "tool0", "camera_optical", tool_from_cam))
            w.write_message("/tf_static", schemas["tf2_msgs/msg/TFMessage"], {"transforms": msgs},
                            log_time=int(times[0] * 1e9))
        for i in range(T):
            t = times[i]
            log = int(t * 1e9)
            schema, msg = _image_msg(t, tr.images[i], encoding)
            if image_fn is not None:
                msg = image_fn(i, msg)
            w.write_message("/camera/color/image_raw", schemas[schema], msg, log_time=log)
            if camera_info and i == 0:
                w.write_message("/camera/color/camera_info", schemas["sensor_msgs/msg/CameraInfo"], {
                    "header": _header(t, "camera_optical"), "height": H, "width": W, "distortion_model": distortion_model,
                    "d": [0.0] * 5 if distortion is None else [float(d) for d in distortion], "k": K_to_opencv(MCAP_K).ravel().tolist(), "r": np.eye(3).ravel().tolist(),
                    "p": np.hstack([K_to_opencv(MCAP_K), np.zeros((3, 1))]).ravel().tolist(), "binning_x": 0, "binning_y": 0,
                    "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}},
                    log_time=log)
            tp = t + pose_offset_s
            if i not in missing_pose:
                pos, quat = tr.pos[i], tr.quat[i]
                if pose_fn is not None:
                    pos, quat = pose_fn(i, pos.copy(), quat.copy())
                if pose_source == "pose_topic":
                    w.write_message("/eef_pose", schemas["geometry_msgs/msg/PoseStamped"], {
                        "header": _header(tp, "base_link"),
                        "pose": {"position": dict(zip("xyz", pos, strict=True)),
                                 "orientation": dict(zip("xyzw", quat, strict=True))}}, log_time=int(tp * 1e9))
                else:
                    # Split base_from_eef as world_from_arm @ arm_from_tool, with a moving arm_link.
                    pose = pose_from_pos_quat(pos, quat / np.linalg.norm(quat)) if np.all(np.isfinite(quat)) \
                        else np.full((4, 4), np.nan)
                    arm_from_tool = make_pose(so3_exp([0.0, 0.0, 0.2 * i]), [0.0, 0.0, 0.1 + 0.01 * i])
                    world_from_arm = world_from_base @ pose @ invert_pose(arm_from_tool)
                    if not np.all(np.isfinite(quat)) or abs(np.linalg.norm(quat) - 1) > 1e-6:
                        # Write the corrupt quaternion itself on the arm_link -> tool0 edge.
                        edge = _tf(tp, "arm_link", "tool0", arm_from_tool)
                        edge["transform"]["rotation"] = dict(zip("xyzw", quat, strict=True))
                        world_from_arm = world_from_base @ invert_pose(arm_from_tool)
                    else:
                        edge = _tf(tp, "arm_link", "tool0", arm_from_tool)
                    w.write_message("/tf", schemas["tf2_msgs/msg/TFMessage"], {"transforms": [
                        _tf(tp, "world", "arm_link", world_from_arm), edge]}, log_time=int(tp * 1e9))
            if joint_state:
                w.write_message("/joint_states", schemas["sensor_msgs/msg/JointState"], {
                    "header": _header(tp, ""), "name": ["panda_joint1", *GRIPPER_JOINTS],
                    "position": [0.5, *tr.gripper[i]], "velocity": [], "effort": []}, log_time=int(tp * 1e9))
            if twist_actions:
                a = tr.actions[i]
                w.write_message("/cmd_twist", schemas["geometry_msgs/msg/TwistStamped"], {
                    "header": _header(tp, "base_link"),
                    "twist": {"linear": dict(zip("xyz", a[:3], strict=True)),
                              "angular": dict(zip("xyz", a[3:], strict=True))}}, log_time=int(tp * 1e9))
    keep = np.array([i for i in range(T) if i not in missing_pose])
    out = Truth(name=tr.name, images=tr.images[keep], pos=tr.pos[keep], quat=tr.quat[keep],
                gripper=tr.gripper[keep], actions=tr.actions[keep], timestamps=times[keep] - times[keep[0]])
    out.extra = {"K": MCAP_K, "eef_from_cam": tool_from_cam, "kept": keep, "dropped": T - len(keep)}
    return out


def jpeg_roundtrip(im: np.ndarray) -> np.ndarray:
    """What a JPEG decoder returns for ``im`` [H, W, 3] encoded as :func:`write_mcap` encodes it."""
    buf = io.BytesIO()
    Image.fromarray(im).save(buf, format="JPEG", quality=95)
    return np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))


def check_demo_error(err: BaseException, file: str | Path, episode: str | None = None,
                     key: str | None = None) -> None:
    """Assert that a DemoError message names the file, episode and key, once (no error wrapped in another)."""
    msg = str(err)
    assert msg.count("file '") == 1, msg
    assert str(file) in msg, msg
    if episode is not None:
        assert f"episode '{episode}'" in msg, msg
    if key is not None:
        assert key in msg, msg


# ------------------------------------------------------------------------------------------- lenses


def through_lens(ds, model: str, D: tuple[float, ...], K: np.ndarray | None = None):
    """A copy of the synthetic :class:`~pipeline.demo_store.DemoDataset` ``ds`` whose frames (and depth) are those
    of the ``model`` lens with coefficients ``D`` (and intrinsics ``K``, default ``ds.K``) at the same poses:
    :class:`pipeline.camera.DistortingRenderer` over the scene (gripper in view when ``ds`` has it), and the
    store's camera set to that lens."""
    import copy

    from pipeline.camera import DistortingRenderer
    from pipeline.synthetic import SceneConfig, TabletopScene
    from safeset.camera import CameraModel

    out = copy.deepcopy(ds)
    W, H = ds.image_size
    camera = CameraModel(K=np.asarray(ds.K if K is None else K, np.float64), width=W, height=H, model=model, D=D)
    syn = ds.extra["synthetic"]
    scene = TabletopScene(SceneConfig.from_dict(syn["scene"]), eef_from_cam=ds.eef_from_cam,
                          gripper_in_view=bool(syn.get("gripper_in_view", False)))
    lens = DistortingRenderer(scene, camera)
    for ep in out.episodes:
        frames = lens.render(ep.world_from_eef @ ds.eef_from_cam)
        ep.images = frames.rgb
        ep.depth = None if ep.depth is None else frames.depth.astype(np.float32)
    out.K, out.camera_model, out.D = camera.K, camera.model, camera.D
    return out
