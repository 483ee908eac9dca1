"""Read ROS 2 recordings in MCAP (one ``.mcap`` file per episode) into a :class:`DemoDataset`.

Messages are decoded with ``mcap-ros2-support`` from the ``ros2msg`` schemas stored in the file, so no
ROS installation is needed. Topics read (names from :class:`McapConfig`):

- image: ``sensor_msgs/msg/Image`` (rgb8, bgr8, rgba8, bgra8, mono8) or ``sensor_msgs/msg/CompressedImage``
  (jpeg, png; decoded with Pillow); every frame becomes RGB uint8.
- camera info (optional): ``sensor_msgs/msg/CameraInfo``; K from ``k`` (ROS's pixel convention, moved half a pixel
  into safeset's: :func:`safeset.camera.K_from_opencv`), checked against the image size, and the
  lens from ``distortion_model`` and ``d`` (:func:`pipeline.camera.camera_from_ros`: ``plumb_bob`` and
  ``rational_polynomial`` -> opencv, ``equidistant`` -> fisheye, an empty model with all-zero ``d`` -> pinhole;
  another model, or non-zero ``d`` without a model, stops the reader naming the file and topic).
- eef pose: a ``geometry_msgs/msg/PoseStamped`` topic, or ``tf2_msgs/msg/TFMessage`` on ``/tf`` and
  ``/tf_static``, chained from ``base_frame`` to ``eef_frame`` through any intermediate frames.
- gripper (optional): ``sensor_msgs/msg/JointState``, positions of the named joints.
- actions (optional): ``geometry_msgs/msg/TwistStamped`` / ``Twist`` (linear, angular),
  ``std_msgs/msg/Float{32,64}MultiArray`` (data) or ``sensor_msgs/msg/JointState`` (position). Without an
  action topic the actions are the eef twist by finite differences of consecutive kept poses,
  ``[v (3), omega (3)]`` in the base frame (m/s, rad/s), zero at the last frame.

Synchronisation: every image is matched to the pose (and gripper and action) sample nearest in time,
using header stamps (the log time when a stamp is zero or ``use_header_stamp`` is off). Images with no
sample within ``sync_tolerance_s`` on any required stream are dropped and counted in
``extra["mcap"]["dropped_frames"]``. For ``/tf``, each dynamic edge of the chain is matched the same way;
static edges hold for all times.

Calibration: K comes from ``demos.camera.K``, else ``camera_info``, else ``demos.camera.fovy_deg``. The lens
model and its coefficients come from ``demos.camera.model`` / ``D`` when set, else ``camera_info``, else a
pinhole. Images are stored as recorded (distorted); the sfm and splat stages undistort them.
``eef_from_cam`` comes from ``demos.camera.eef_from_cam``, else from ``/tf_static`` when a chain of static
transforms links ``eef_frame`` to the image's ``header.frame_id`` (by the sensor_msgs/Image definition
that is the camera's optical frame, x right, y down, z forward, as our convention), else unknown.

Convention: quaternions (x, y, z, w), as geometry_msgs orders them; see :mod:`safeset.conventions`.
"""

from __future__ import annotations

import io
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from PIL import Image

from pipeline.demo_store import DemoDataset, DemoError, Episode, validate_dataset
from pipeline.io import hash_path
from pipeline.sources.common import CameraConfig, natural_key
from safeset.camera import K_from_opencv
from safeset.conventions import invert_pose, normalize_quat, pose_from_pos_quat, so3_log
from safeset.errors import ConfigError

POSE_SOURCES = ("tf", "pose_topic")
_RAW_ENCODINGS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}


@dataclass
class McapConfig:
    """Topics and frames of a ROS 2 eye-in-hand recording."""

    image_topic: str = "/camera/color/image_raw"
    """Eye-in-hand camera topic: sensor_msgs/msg/Image or sensor_msgs/msg/CompressedImage."""
    camera_info_topic: str = "/camera/color/camera_info"
    """sensor_msgs/msg/CameraInfo topic; empty or absent from the file: use ``demos.camera``."""
    pose_source: str = "tf"
    """Where the eef pose comes from: "tf" (chain base_frame -> eef_frame) or "pose_topic"."""
    pose_topic: str = "/eef_pose"
    """geometry_msgs/msg/PoseStamped topic of the eef pose in the base frame (pose_source "pose_topic")."""
    tf_topic: str = "/tf"
    """tf2_msgs/msg/TFMessage topic of the dynamic transforms."""
    tf_static_topic: str = "/tf_static"
    """tf2_msgs/msg/TFMessage topic of the static transforms (optional in the file)."""
    base_frame: str = "base_link"
    """Robot base frame, the world frame of the demo store."""
    eef_frame: str = "tool0"
    """End-effector frame whose pose is stored."""
    joint_state_topic: str = ""
    """sensor_msgs/msg/JointState topic for the gripper; empty stores a [T, 0] gripper array."""
    gripper_joints: list[str] = field(default_factory=list)
    """Joint names read from `joint_state_topic`; empty: every joint in the message."""
    action_topic: str = ""
    """Action topic (TwistStamped, Twist, Float32/64MultiArray, JointState); empty: finite-difference eef
    twist [v, omega] of the kept poses."""
    sync_tolerance_s: float = 0.02
    """Largest time difference between an image and the samples matched to it; unmatched images are dropped."""
    use_header_stamp: bool = True
    """Use header stamps for synchronisation (log time where a message has no header or a zero stamp)."""
    eef_from_cam_from_tf: bool = True
    """Take eef_from_cam from static transforms eef_frame -> image frame_id when ``demos.camera`` lacks it."""

    def __post_init__(self) -> None:
        if self.pose_source not in POSE_SOURCES:
            raise ConfigError(f"mcap.pose_source must be one of {POSE_SOURCES}, got {self.pose_source!r}")
        if not self.image_topic:
            raise ConfigError("mcap.image_topic must not be empty")
        if self.pose_source == "pose_topic" and not self.pose_topic:
            raise ConfigError("mcap.pose_topic must be set when pose_source is 'pose_topic'")
        if self.pose_source == "tf" and not (self.tf_topic and self.base_frame and self.eef_frame):
            raise ConfigError(f"mcap.tf_topic, base_frame and eef_frame must be set for pose_source 'tf', got "
                              f"{self.tf_topic!r}, {self.base_frame!r}, {self.eef_frame!r}")
        if not self.sync_tolerance_s > 0:
            raise ConfigError(f"mcap.sync_tolerance_s must be positive, got {self.sync_tolerance_s}")



def read_mcap(path: Path, cfg: McapConfig, camera: CameraConfig) -> DemoDataset:
    """Read one ``.mcap`` file (one episode) or a folder of them (one episode each, natural order).

    Args:
        path: a ``.mcap`` file or a directory holding ``*.mcap`` files.
        cfg: topics, frames and the synchronisation tolerance.
        camera: calibration overrides; see the module docstring for the precedence.

    Returns:
        A validated dataset with no held-out episodes; ``extra["mcap"]["dropped_frames"]`` maps each
        episode to the number of images dropped by synchronisation.

    Raises:
        DemoError: naming file, episode and key (topic) for missing, truncated or inconsistent input.
    """
    path = Path(path)
    if path.is_dir():
        files = sorted(path.glob("*.mcap"), key=lambda p: natural_key(p.name))
        if not files:
            raise DemoError("directory holds no .mcap files", file=path)
    elif path.is_file():
        files = [path]
    else:
        raise DemoError("file does not exist", file=path)

    episodes: list[Episode] = []
    dropped: dict[str, int] = {}
    K_src = eef_from_cam_src = None
    K_file: Path | None = None
    lens_src: tuple[str, tuple[float, ...]] | None = None  # (model, D) of the first camera_info
    meta: dict[str, Any] = {}
    for f in files:
        ep, info = _read_episode(f, cfg)
        if episodes and ep.images.shape[1:3] != episodes[0].images.shape[1:3]:
            raise DemoError(f"image size {ep.images.shape[2]}x{ep.images.shape[1]} (WxH) differs from "
                            f"episode '{episodes[0].name}' ({episodes[0].images.shape[2]}x{episodes[0].images.shape[1]})",
                            file=f, episode=ep.name, key=cfg.image_topic)
        if info["K"] is not None:
            if K_src is None:
                K_src, K_file = info["K"], f
            elif not np.allclose(info["K"], K_src, rtol=1e-6, atol=1e-6):
                raise DemoError(f"camera_info K {info['K'].tolist()} differs from {K_src.tolist()} in '{K_file}'",
                                file=f, episode=ep.name, key=cfg.camera_info_topic)
            if not camera.model:  # the lens comes from camera_info: never a silent pinhole
                lens = _lens(info, ep.images.shape[2], ep.images.shape[1], f, ep.name, cfg.camera_info_topic)
                if lens_src is None:
                    lens_src = lens
                elif lens != lens_src:
                    raise DemoError(f"camera_info lens {lens[0]} D={list(lens[1])} differs from {lens_src[0]} "
                                    f"D={list(lens_src[1])} in '{K_file}'", file=f, episode=ep.name,
                                    key=cfg.camera_info_topic)
        if info["eef_from_cam"] is not None and eef_from_cam_src is None:
            eef_from_cam_src = info["eef_from_cam"]
        episodes.append(ep)
        dropped[ep.name] = info["dropped"]
        for k in ("image_encoding", "image_frame_id", "pose_frame_id", "distortion_model", "D"):
            meta.setdefault(k, info[k])
    names = [e.name for e in episodes]
    if len(set(names)) != len(names):
        raise DemoError(f"episode names (file stems) are not unique: {names}", file=path)

    W, H = episodes[0].images.shape[2], episodes[0].images.shape[1]
    eef_from_cam = camera.extrinsics(eef_from_cam_src if cfg.eef_from_cam_from_tf else None)
    ds = DemoDataset(
        episodes=episodes,
        K=camera.intrinsics(W, H, source_K=K_src, file=str(path)),
        image_size=(W, H),
        camera_name=camera.name or cfg.image_topic,
        eef_from_cam=eef_from_cam,
        **camera.lens_fields(*(lens_src or ("pinhole", ()))),
        train=[],
        calib=[],
        test=[],
        source={"kind": "mcap", "path": str(path), "content_hash": hash_path(path)},
        extra={"mcap": {
            "files": [f.name for f in files],
            "image_topic": cfg.image_topic,
            "camera_info_topic": cfg.camera_info_topic or None,
            "K_from_camera_info": K_src is not None and camera.K is None,
            "lens_from_camera_info": lens_src is not None and not camera.model,
            "eef_from_cam_from_tf": eef_from_cam_src is not None and camera.eef_from_cam is None
            and cfg.eef_from_cam_from_tf,
            "pose_source": cfg.pose_source,
            "pose": cfg.pose_topic if cfg.pose_source == "pose_topic" else f"{cfg.base_frame} -> {cfg.eef_frame}",
            "action_source": cfg.action_topic or "finite_difference_twist",
            "gripper_joints": list(cfg.gripper_joints),
            "sync_tolerance_s": cfg.sync_tolerance_s,
            "dropped_frames": dropped,
            "dropped_frames_total": int(sum(dropped.values())),
            **meta,
        }},
    )
    validate_dataset(ds, file=path, allow_unassigned=True)  # the demos stage assigns the splits
    return ds


# --------------------------------------------------------------------------------------------- reading


def _stamp(ros: Any, log_time_ns: int, use_header: bool) -> float:
    """Header stamp in seconds, or the log time when there is no header or a zero stamp."""
    header = getattr(ros, "header", None)
    if use_header and header is not None:
        t = header.stamp.sec + header.stamp.nanosec * 1e-9
        if t > 0:
            return float(t)
    return log_time_ns * 1e-9


def _collect(file: Path, episode: str, topics: list[str]) -> tuple[dict[str, list[tuple[int, Any, str]]], set[str]]:
    """Decoded messages and the topics in the file.

    Returns:
        {topic: [(log_time_ns, message, schema_name)]} for ``topics``, and the set of every topic in the file.
    """
    out: dict[str, list[tuple[int, Any, str]]] = {t: [] for t in topics}
    present: set[str] = set()
    current = None
    try:
        with open(file, "rb") as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            if summary is not None:
                present = {c.topic for c in summary.channels.values()}
            for schema, channel, message, ros in reader.iter_decoded_messages(topics=topics, log_time_order=True):
                current = channel.topic
                out[channel.topic].append((message.log_time, ros, schema.name if schema else ""))
                present.add(channel.topic)
    except DemoError:
        raise
    except Exception as exc:  # mcap raises many types on damaged input (McapError, struct.error, EOFError...)
        raise DemoError(f"cannot read MCAP ({type(exc).__name__}: {exc})", file=file, episode=episode,
                        key=current) from exc
    return out, present


def _read_episode(file: Path, cfg: McapConfig) -> tuple[Episode, dict[str, Any]]:
    name = file.stem
    topics = [cfg.image_topic]
    optional = [cfg.camera_info_topic, cfg.joint_state_topic, cfg.action_topic]
    if cfg.pose_source == "pose_topic":
        topics.append(cfg.pose_topic)
    else:
        topics.append(cfg.tf_topic)
    optional.append(cfg.tf_static_topic)
    wanted = list(dict.fromkeys(t for t in topics + optional if t))
    msgs, present = _collect(file, name, wanted)

    required = topics + [t for t in (cfg.joint_state_topic, cfg.action_topic) if t]
    for topic in required:
        if not msgs[topic]:
            why = "not in the file" if topic not in present else "has no messages"
            raise DemoError(f"topic {why} (topics in the file: {sorted(present)})", file=file, episode=name,
                            key=topic)
    use_header = cfg.use_header_stamp
    tol = cfg.sync_tolerance_s

    # Images: keep the raw messages; only the frames that survive synchronisation are decoded.
    img_msgs = msgs[cfg.image_topic]
    img_t = np.array([_stamp(m, lt, use_header) for lt, m, _ in img_msgs])
    keep = np.ones(len(img_msgs), bool)

    # Static transforms (for the tf chain and eef_from_cam).
    static = _tf_edges(msgs.get(cfg.tf_static_topic, []) if cfg.tf_static_topic else [], file, name,
                       cfg.tf_static_topic, use_header, static=True)

    if cfg.pose_source == "pose_topic":
        pose_t, poses, pose_frame = _pose_samples(msgs[cfg.pose_topic], file, name, cfg.pose_topic, use_header)
        j = _match(img_t, pose_t, tol)
        keep &= j >= 0
        world_from_eef_all = poses[np.maximum(j, 0)]
    else:
        pose_frame = cfg.base_frame
        dynamic = _tf_edges(msgs[cfg.tf_topic], file, name, cfg.tf_topic, use_header, static=False)
        world_from_eef_all, ok = _tf_chain(img_t, dynamic, static, cfg, tol, file, name)
        keep &= ok

    gripper_all = None
    if cfg.joint_state_topic:
        g_t, g_val = _joint_samples(msgs[cfg.joint_state_topic], cfg.gripper_joints, file, name,
                                    cfg.joint_state_topic, use_header)
        j = _match(img_t, g_t, tol)
        keep &= j >= 0
        gripper_all = g_val[np.maximum(j, 0)]
    action_all = None
    if cfg.action_topic:
        a_t, a_val = _action_samples(msgs[cfg.action_topic], file, name, cfg.action_topic, use_header)
        j = _match(img_t, a_t, tol)
        keep &= j >= 0
        action_all = a_val[np.maximum(j, 0)]

    idx = np.flatnonzero(keep)
    if idx.size == 0:
        raise DemoError(f"episode has length 0: none of the {len(img_msgs)} images has a pose (and gripper/action) "
                        f"sample within {tol} s", file=file, episode=name, key=cfg.image_topic)
    frames = [_decode_image(img_msgs[i][1], img_msgs[i][2], file, name, cfg.image_topic, i) for i in idx]
    if len({im.shape for im in frames}) > 1:
        raise DemoError(f"image size changes within the episode ({sorted({im.shape for im in frames})})",
                        file=file, episode=name, key=cfg.image_topic)
    images = np.stack(frames)
    ts = img_t[idx]
    if np.any(np.diff(ts) < 0):
        order = np.argsort(ts, kind="stable")
        idx, ts, images = idx[order], ts[order], images[order]
    world_from_eef = world_from_eef_all[idx]
    T = len(idx)
    gripper = np.zeros((T, 0), np.float32) if gripper_all is None else gripper_all[idx].astype(np.float32)
    actions = (_finite_difference_twist(world_from_eef, ts) if action_all is None else action_all[idx]).astype(np.float32)

    H, W = images.shape[1:3]
    K, distortion_model, D = _camera_info(msgs.get(cfg.camera_info_topic, []) if cfg.camera_info_topic else [],
                                          W, H, file, name, cfg.camera_info_topic)
    image_frame = str(getattr(img_msgs[idx[0]][1].header, "frame_id", "")).lstrip("/")
    eef_from_cam = None
    if image_frame:
        eef_from_cam = _static_chain(static, cfg.eef_frame, image_frame)
    ep = Episode(name=name, images=images, world_from_eef=world_from_eef, gripper=gripper, actions=actions,
                 timestamps=ts - ts[0])
    info = {
        "dropped": int(len(img_msgs) - T),
        "K": K,
        "eef_from_cam": eef_from_cam,
        "image_encoding": _image_encoding(img_msgs[idx[0]][1], img_msgs[idx[0]][2]),
        "image_frame_id": image_frame or None,
        "pose_frame_id": pose_frame,
        "distortion_model": distortion_model,
        "D": D,
    }
    return ep, info


def _match(query_t: np.ndarray, sample_t: np.ndarray, tol: float) -> np.ndarray:
    """Index [Q] of the sample nearest to each query time, -1 where none lies within ``tol``.

    ``sample_t`` must be sorted.
    """
    if sample_t.size == 0:
        return np.full(query_t.shape, -1)
    hi = np.clip(np.searchsorted(sample_t, query_t), 0, sample_t.size - 1)
    lo = np.clip(hi - 1, 0, sample_t.size - 1)
    j = np.where(np.abs(query_t - sample_t[lo]) <= np.abs(query_t - sample_t[hi]), lo, hi)
    return np.where(np.abs(query_t - sample_t[j]) <= tol, j, -1)


def _sorted(t: list[float], *values: np.ndarray) -> tuple[np.ndarray, ...]:
    order = np.argsort(np.asarray(t), kind="stable")
    return (np.asarray(t)[order], *(v[order] for v in values))


def _quat_pose(pos: np.ndarray, quat: np.ndarray, file: Path, episode: str, key: str, what: str) -> np.ndarray:
    """Poses [N, 4, 4] from positions [N, 3] and (x, y, z, w) quaternions [N, 4], checked."""
    bad = ~np.isfinite(np.concatenate([pos, quat], axis=1)).all(axis=1)
    if np.any(bad):
        raise DemoError(f"{what} {int(np.argmax(bad))} contains NaN or inf", file=file, episode=episode, key=key)
    try:
        quat = normalize_quat(quat)
    except ValueError as exc:
        raise DemoError(f"{what}: {exc}", file=file, episode=episode, key=key) from exc
    return pose_from_pos_quat(pos, quat)


def _pose_samples(msgs: list, file: Path, episode: str, key: str,
                  use_header: bool) -> tuple[np.ndarray, np.ndarray, str | None]:
    """Sorted times [N], poses [N, 4, 4] and frame_id of a PoseStamped topic."""
    t, pos, quat = [], [], []
    frame = None
    for lt, m, schema in msgs:
        pose = getattr(m, "pose", None)
        if pose is None or not hasattr(pose, "position"):
            raise DemoError(f"expected geometry_msgs/msg/PoseStamped, got {schema}", file=file, episode=episode,
                            key=key)
        t.append(_stamp(m, lt, use_header))
        p, q = pose.position, pose.orientation
        pos.append([p.x, p.y, p.z])
        quat.append([q.x, q.y, q.z, q.w])
        frame = frame or str(getattr(m.header, "frame_id", "")).lstrip("/") or None
    poses = _quat_pose(np.asarray(pos, float), np.asarray(quat, float), file, episode, key, "pose message")
    ts, poses = _sorted(t, poses)
    return ts, poses, frame


def _tf_edges(msgs: list, file: Path, episode: str, key: str, use_header: bool,
              static: bool) -> dict[tuple[str, str], tuple[np.ndarray, np.ndarray]]:
    """{(parent, child): (times [N], parent_from_child [N, 4, 4])} from TFMessage messages.

    Static edges keep only their latest transform (times [1]).
    """
    raw: dict[tuple[str, str], tuple[list, list, list]] = {}
    for lt, m, schema in msgs:
        transforms = getattr(m, "transforms", None)
        if transforms is None:
            raise DemoError(f"expected tf2_msgs/msg/TFMessage, got {schema}", file=file, episode=episode, key=key)
        for tr in transforms:
            edge = (str(tr.header.frame_id).lstrip("/"), str(tr.child_frame_id).lstrip("/"))
            ts, ps, qs = raw.setdefault(edge, ([], [], []))
            ts.append(_stamp(tr, lt, use_header))
            v, q = tr.transform.translation, tr.transform.rotation
            ps.append([v.x, v.y, v.z])
            qs.append([q.x, q.y, q.z, q.w])
    edges = {}
    for edge, (ts, ps, qs) in raw.items():
        poses = _quat_pose(np.asarray(ps, float), np.asarray(qs, float), file, episode, key,
                           f"transform {edge[0]} -> {edge[1]} sample")
        t_sorted, poses = _sorted(ts, poses)
        edges[edge] = (t_sorted[-1:], poses[-1:]) if static else (t_sorted, poses)
    return edges


def _path(edges: set[tuple[str, str]], start: str, goal: str) -> list[tuple[str, str, bool]] | None:
    """Edges (parent, child, forward) linking ``start`` to ``goal``; forward means start-side is the parent."""
    nbrs: dict[str, list[tuple[str, tuple[str, str, bool]]]] = {}
    for parent, child in edges:
        nbrs.setdefault(parent, []).append((child, (parent, child, True)))
        nbrs.setdefault(child, []).append((parent, (parent, child, False)))
    prev: dict[str, tuple[str, tuple[str, str, bool]] | None] = {start: None}
    queue = deque([start])
    while queue:
        node = queue.popleft()
        if node == goal:
            out = []
            while prev[node] is not None:
                node, step = prev[node]  # type: ignore[misc]
                out.append(step)
            return out[::-1]
        for nxt, step in nbrs.get(node, []):
            if nxt not in prev:
                prev[nxt] = (node, step)
                queue.append(nxt)
    return None


def _tf_chain(img_t: np.ndarray, dynamic: dict, static: dict, cfg: McapConfig, tol: float, file: Path,
              episode: str) -> tuple[np.ndarray, np.ndarray]:
    """base_from_eef [Q, 4, 4] at each image time and whether every dynamic edge had a sample within tol."""
    edges = {**dynamic, **static}  # a static edge wins over a dynamic one of the same name
    chain = _path(set(edges), cfg.base_frame, cfg.eef_frame)
    if chain is None:
        frames = sorted({f for e in edges for f in e})
        raise DemoError(f"no transform chain from '{cfg.base_frame}' to '{cfg.eef_frame}' (frames: {frames})",
                        file=file, episode=episode, key=cfg.tf_topic)
    Q = img_t.shape[0]
    out = np.broadcast_to(np.eye(4), (Q, 4, 4)).copy()
    ok = np.ones(Q, bool)
    for parent, child, forward in chain:
        t, poses = edges[(parent, child)]
        if (parent, child) in static:
            T = np.broadcast_to(poses[0], (Q, 4, 4))
        else:
            j = _match(img_t, t, tol)
            ok &= j >= 0
            T = poses[np.maximum(j, 0)]
        out = out @ (T if forward else invert_pose(T))
    return out, ok


def _static_chain(static: dict, start: str, goal: str) -> np.ndarray | None:
    """start_from_goal [4, 4] through static transforms only, or None if they do not link the frames."""
    chain = _path(set(static), start, goal)
    if chain is None:
        return None
    out = np.eye(4)
    for parent, child, forward in chain:
        T = static[(parent, child)][1][0]
        out = out @ (T if forward else invert_pose(T))
    return out


def _joint_samples(msgs: list, joints: list[str], file: Path, episode: str, key: str,
                   use_header: bool) -> tuple[np.ndarray, np.ndarray]:
    """Sorted times [N] and positions [N, G] of the named joints."""
    t, vals = [], []
    for i, (lt, m, schema) in enumerate(msgs):
        names = list(getattr(m, "name", None) or [])
        pos = list(getattr(m, "position", None) or [])
        if not hasattr(m, "position"):
            raise DemoError(f"expected sensor_msgs/msg/JointState, got {schema}", file=file, episode=episode, key=key)
        if len(names) != len(pos):
            raise DemoError(f"message {i} has {len(names)} names but {len(pos)} positions", file=file,
                            episode=episode, key=key)
        if joints:
            missing = [j for j in joints if j not in names]
            if missing:
                raise DemoError(f"message {i} lacks joints {missing} (has {names})", file=file, episode=episode,
                                key=key)
            pos = [pos[names.index(j)] for j in joints]
        t.append(_stamp(m, lt, use_header))
        vals.append(pos)
    if len({len(v) for v in vals}) > 1:
        raise DemoError("the number of joints changes between messages; set demos.mcap.gripper_joints",
                        file=file, episode=episode, key=key)
    arr = np.asarray(vals, float)
    if not np.all(np.isfinite(arr)):
        raise DemoError("joint positions contain NaN or inf", file=file, episode=episode, key=key)
    return _sorted(t, arr)  # type: ignore[return-value]


def _action_samples(msgs: list, file: Path, episode: str, key: str,
                    use_header: bool) -> tuple[np.ndarray, np.ndarray]:
    """Sorted times [N] and action vectors [N, A] from a Twist(Stamped), MultiArray or JointState topic."""
    t, vals = [], []
    for lt, m, schema in msgs:
        twist = getattr(m, "twist", m)
        if hasattr(twist, "linear") and hasattr(twist, "angular"):
            a, w = twist.linear, twist.angular
            v = [a.x, a.y, a.z, w.x, w.y, w.z]
        elif hasattr(m, "data") and not hasattr(m, "height"):
            v = list(m.data)
        elif hasattr(m, "position") and hasattr(m, "name"):
            v = list(m.position)
        else:
            raise DemoError(f"unsupported action message type {schema}", file=file, episode=episode, key=key)
        t.append(_stamp(m, lt, use_header))
        vals.append(v)
    if len({len(v) for v in vals}) > 1:
        raise DemoError("action width changes between messages", file=file, episode=episode, key=key)
    arr = np.asarray(vals, float)
    if not np.all(np.isfinite(arr)):
        raise DemoError("actions contain NaN or inf", file=file, episode=episode, key=key)
    return _sorted(t, arr)  # type: ignore[return-value]


def _finite_difference_twist(world_from_eef: np.ndarray, ts: np.ndarray) -> np.ndarray:
    """Eef twist [T, 6] = (v, omega) in the base frame between consecutive poses [T, 4, 4]; last row 0."""
    T = world_from_eef.shape[0]
    out = np.zeros((T, 6))
    if T < 2:
        return out
    dt = np.diff(ts)
    dt_safe = np.where(dt > 0, dt, np.inf)  # duplicate stamps give a zero twist, not a division by 0
    R = world_from_eef[:, :3, :3]
    out[:-1, :3] = np.diff(world_from_eef[:, :3, 3], axis=0) / dt_safe[:, None]
    out[:-1, 3:] = so3_log(R[1:] @ np.swapaxes(R[:-1], -1, -2)) / dt_safe[:, None]
    return out


def _image_encoding(m: Any, schema: str) -> str:
    return str(getattr(m, "encoding", None) or getattr(m, "format", None) or schema)


def _decode_image(m: Any, schema: str, file: Path, episode: str, key: str, i: int) -> np.ndarray:
    """RGB uint8 [H, W, 3] from a sensor_msgs Image or CompressedImage message."""
    if hasattr(m, "encoding") and hasattr(m, "step"):
        enc = str(m.encoding).lower()
        if enc not in _RAW_ENCODINGS:
            raise DemoError(f"message {i}: unsupported image encoding {m.encoding!r} (supported: "
                            f"{sorted(_RAW_ENCODINGS)})", file=file, episode=episode, key=key)
        c = _RAW_ENCODINGS[enc]
        H, W, step = int(m.height), int(m.width), int(m.step)
        buf = np.frombuffer(bytes(m.data), np.uint8)
        if H == 0 or W == 0 or step < W * c or buf.size != H * step:
            raise DemoError(f"message {i}: {buf.size} bytes do not hold a {W}x{H} {enc} image with step {step}",
                            file=file, episode=episode, key=key)
        img = buf.reshape(H, step)[:, : W * c].reshape(H, W, c)
        if enc in ("bgr8", "bgra8"):
            img = img[..., [2, 1, 0]]
        elif enc == "mono8":
            img = np.repeat(img, 3, axis=2)
        return np.ascontiguousarray(img[..., :3])
    if hasattr(m, "format") and hasattr(m, "data"):
        try:
            with Image.open(io.BytesIO(bytes(m.data))) as im:
                if im.mode not in ("RGB", "RGBA", "L"):
                    raise DemoError(f"message {i}: compressed image mode {im.mode!r}; expected 8-bit RGB, "
                                    f"RGBA or L", file=file, episode=episode, key=key)
                return np.asarray(im.convert("RGB"))
        except DemoError:
            raise
        except (OSError, ValueError) as exc:
            raise DemoError(f"message {i}: cannot decode {m.format!r} image ({exc})", file=file, episode=episode,
                            key=key) from exc
    raise DemoError(f"expected sensor_msgs/msg/Image or CompressedImage, got {schema}", file=file, episode=episode,
                    key=key)


def _lens(info: dict[str, Any], W: int, H: int, file: Path, episode: str, key: str) -> tuple[str, tuple[float, ...]]:
    """(model, D) of an episode's camera_info (``info`` from :func:`_read_episode`), or :class:`DemoError`."""
    from pipeline.camera import camera_from_ros

    try:
        cam = camera_from_ros(info["distortion_model"], info["D"], info["K"], W, H, where="camera_info")
    except ConfigError as exc:
        raise DemoError(f"{exc}; or set demos.camera.model and demos.camera.D", file=file, episode=episode,
                        key=key) from None
    return cam.model, cam.D


def _camera_info(msgs: list, W: int, H: int, file: Path, episode: str,
                 key: str) -> tuple[np.ndarray | None, str | None, list[float] | None]:
    """K [3, 3] in safeset's pixel convention (None if absent or all zero, i.e. uncalibrated), distortion model
    and coefficients."""
    if not msgs:
        return None, None, None
    _, m, schema = msgs[0]
    k = getattr(m, "k", None)
    if k is None:
        raise DemoError(f"expected sensor_msgs/msg/CameraInfo, got {schema}", file=file, episode=episode, key=key)
    K = np.asarray(list(k), float)
    if K.shape != (9,) or not np.all(np.isfinite(K)):
        raise DemoError(f"k must hold 9 finite numbers, got {list(k)}", file=file, episode=episode, key=key)
    if not np.any(K):
        return None, None, None
    if (int(m.width), int(m.height)) != (W, H):
        raise DemoError(f"camera_info is for {m.width}x{m.height} images but the images are {W}x{H}",
                        file=file, episode=episode, key=key)
    # ROS puts the first pixel's centre at (0, 0), safeset its corner (safeset.camera.K_from_opencv).
    return (K_from_opencv(K.reshape(3, 3)), str(getattr(m, "distortion_model", "")) or None,
            [float(d) for d in getattr(m, "d", [])])
