"""Read a robomimic HDF5 file (robosuite demos) into a :class:`~pipeline.demo_store.DemoDataset`.

Layout read (robomimic's documented dataset structure)::

    data/                         attrs: env_args (JSON string), total
      demo_<i>/                   attrs: num_samples
        obs/<camera>_image        [T, H, W, 3] uint8, rendered upside down by robosuite
        obs/robot0_eef_pos        [T, 3] grip-site position in MuJoCo's world frame (robosuite 1.5)
        obs/robot0_eef_quat       [T, 4] hand-body orientation, (x, y, z, w)
        obs/robot0_gripper_qpos   [T, G] finger joint positions
        actions                   [T, A]
    mask/<filter_key>             [N] bytes demo names (e.g. "train", "valid")

Splits: ``mask/<calib_filter_key>`` (default ``valid``) is the ``calib`` split and
``mask/<test_filter_key>`` (default ``test``) the ``test`` split. When the file has only one of them (most
robomimic files have ``train`` and ``valid`` masks only), that mask is halved deterministically, alternating
in natural order: its 1st, 3rd, ... demos are ``calib``, its 2nd, 4th, ... ``test``. ``train`` is
``mask/<train_filter_key>`` when set, else every other demo. With neither mask in the file the reader
assigns no split and the demos stage draws seeded ones (``demos.split``).

robomimic stores no camera calibration: K comes from ``demos.camera`` or, failing that, from the
robosuite eye-in-hand field of view (:attr:`RobomimicConfig.fovy_deg`); ``eef_from_cam`` is unknown
unless ``demos.camera.eef_from_cam`` gives it, and the lens is a pinhole (robosuite renders one) unless
``demos.camera.model`` / ``D`` name another. Depth (``<camera>_depth``) is not read: robosuite stores
it normalized by the simulator's near/far planes, which the file does not record.

The "robot frame" of the demo store is then MuJoCo's world frame (in Lift the arm's base sits at about
(-0.56, 0, 0.912) in it); `pipeline.robosuite_world` uses the same frame, so a safe set built from such demos
applies to it directly. With ``object_pos_key`` / ``object_quat_key`` (Lift: ``cube_pos`` / ``cube_quat``) the
poses are instead stored in the task object's frame at each demo's first frame: robosuite places the object
anew every episode, and only in its frame does the scene the camera sees stand still across demos (the splat
reconstructs one static scene; the safe set is then a set of poses relative to the object).

Convention: images are returned top row first (flipped on read when ``flip_images``), quaternions
(x, y, z, w) as robosuite writes them; see :mod:`safeset.conventions`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from pipeline.demo_store import DemoDataset, DemoError, Episode, validate_dataset
from pipeline.io import hash_path
from pipeline.sources.common import CameraConfig, intrinsics_from_fovy, natural_key, source_splits
from safeset.conventions import invert_pose, normalize_quat, pose_from_pos_quat
from safeset.errors import ConfigError

# h5py raises these for truncated files, bad offsets and failed filters.
_H5_ERRORS = (OSError, RuntimeError, KeyError, ValueError, TypeError)


@dataclass
class RobomimicConfig:
    """Where robomimic keeps each quantity, and how to interpret it."""

    camera_key: str = "robot0_eye_in_hand"
    """Camera name; images are read from ``obs/<camera_key>_image``."""
    pos_key: str = "robot0_eef_pos"
    """Observation key of the eef position [T, 3] (metres; robosuite writes MuJoCo world coordinates)."""
    quat_key: str = "robot0_eef_quat"
    """Observation key of the eef orientation [T, 4], (x, y, z, w) as robosuite writes it."""
    gripper_key: str = "robot0_gripper_qpos"
    """Observation key of the gripper state [T, G]; empty stores a [T, 0] gripper array."""
    action_key: str = "actions"
    """Per-demo dataset with the recorded actions [T, A]; empty stores a [T, 0] action array."""
    train_filter_key: str = ""
    """``mask/<train_filter_key>`` lists the training demos (only these, calib and test are read); empty: every
    demo in neither calib nor test."""
    calib_filter_key: str = "valid"
    """``mask/<calib_filter_key>`` is the calib split when the file has it; when only one of the calib and test
    masks exists it is halved (alternating demos: calib, test, calib, ...); empty: no calib mask."""
    test_filter_key: str = "test"
    """``mask/<test_filter_key>`` is the test split when the file has it (else see `calib_filter_key`); empty: no
    test mask."""
    flip_images: bool = True
    """Flip image rows on read: robosuite renders upside down (OpenGL convention) unless its macro
    IMAGE_CONVENTION was set to "opencv" when the data was collected."""
    control_freq: float | None = None
    """Frames per second for the timestamps; None: ``env_args.env_kwargs.control_freq``, else 20 Hz
    (robosuite's default)."""
    fovy_deg: float = 75.0
    """Vertical field of view used when ``demos.camera`` gives neither K nor fovy; 75 degrees is the
    fovy of robosuite's ``robot0_eye_in_hand`` camera."""
    object_pos_key: str = ""
    """Observation key of the task object's position [T, 3] (Lift: ``cube_pos``); with `object_quat_key`, each
    demo's eef poses are stored in that object's frame at the demo's first frame instead of MuJoCo's world
    frame. For tasks that place the object anew every episode: the object then stands still across demos, as
    the splat and the safe set need. Empty: MuJoCo's world frame."""
    object_quat_key: str = ""
    """Observation key of the object's orientation [T, 4], (x, y, z, w) (Lift: ``cube_quat``)."""
    object_frame_actions: bool = False
    """With the object's frame: also turn each action's first six entries, robomimic's OSC_POSE delta (position,
    then rotation vector, in the robot base's axes, which are the world's in robosuite), into the object frame's
    axes, so that actions and poses speak one frame (a policy trained on them then acts in the object's axes;
    evaluate's robosuite world turns them back). The store records it (``extra.robomimic.actions_frame``)."""

    def __post_init__(self) -> None:
        if not self.camera_key:
            raise ConfigError("robomimic.camera_key must not be empty")
        if not self.pos_key or not self.quat_key:
            raise ConfigError(f"robomimic.pos_key and quat_key must be set, got {self.pos_key!r}, {self.quat_key!r}")
        if self.control_freq is not None and not self.control_freq > 0:
            raise ConfigError(f"robomimic.control_freq must be positive, got {self.control_freq}")
        if not 0.0 < self.fovy_deg < 180.0:
            raise ConfigError(f"robomimic.fovy_deg must be in (0, 180), got {self.fovy_deg}")
        if bool(self.object_pos_key) != bool(self.object_quat_key):
            raise ConfigError("robomimic.object_pos_key and object_quat_key are set together (the object's frame needs "
                              f"both), got {self.object_pos_key!r} and {self.object_quat_key!r}")
        if self.object_frame_actions and not self.object_pos_key:
            raise ConfigError("robomimic.object_frame_actions needs the object's frame (object_pos_key, object_quat_key)")
        if self.object_frame_actions and not self.action_key:
            raise ConfigError("robomimic.object_frame_actions needs the actions (action_key is empty)")



def read_robomimic(path: Path, cfg: RobomimicConfig, camera: CameraConfig) -> DemoDataset:
    """Read the demos of a robomimic HDF5 file.

    Args:
        path: the ``.hdf5`` file.
        cfg: where the observations live and how to interpret them.
        camera: calibration overrides (robomimic stores none).

    Returns:
        A validated dataset; ``train``, ``calib`` and ``test`` from the file's masks (see the module
        docstring), or all three empty when the file has neither the calib nor the test mask.

    Raises:
        DemoError: naming file, episode and key, for a missing, truncated or inconsistent file.
    """
    path = Path(path)
    if not path.is_file():
        raise DemoError("file does not exist", file=path)
    try:
        fh = h5py.File(path, "r")
    except _H5_ERRORS as exc:
        raise DemoError(f"not a readable HDF5 file ({exc})", file=path) from exc
    with fh:
        try:
            data = fh.get("data")
        except _H5_ERRORS as exc:
            raise DemoError(f"cannot read the file's root group ({exc})", file=path, key="data") from exc
        if not isinstance(data, h5py.Group):
            raise DemoError("missing group 'data' (is this a robomimic file?)", file=path, key="data")
        try:
            all_demos = sorted(data.keys(), key=natural_key)
            env_args_raw = data.attrs.get("env_args")
        except _H5_ERRORS as exc:
            raise DemoError(f"cannot list demos ({exc})", file=path, key="data") from exc
        env_args = _parse_env_args(env_args_raw)
        train, calib, test, used = _split(fh, all_demos, cfg, path)
        if not train and not calib and not test:
            names = all_demos
        else:
            names = sorted(set(train) | set(calib) | set(test), key=natural_key)
        if not names:
            raise DemoError("no demos", file=path,
                            key=f"mask/{cfg.train_filter_key}" if cfg.train_filter_key else "data")

        freq = cfg.control_freq
        if freq is None:
            freq = float((env_args or {}).get("env_kwargs", {}).get("control_freq", 20.0))
        episodes = [_read_demo(data, name, cfg, freq, path) for name in names]

    W, H = episodes[0].images.shape[2], episodes[0].images.shape[1]
    fallback_K = intrinsics_from_fovy(cfg.fovy_deg, W, H) if camera.fovy_deg is None else None
    ds = DemoDataset(
        episodes=episodes,
        K=camera.intrinsics(W, H, source_K=fallback_K, file=str(path)),
        image_size=(W, H),
        camera_name=camera.name or cfg.camera_key,
        eef_from_cam=camera.extrinsics(None),
        **camera.lens_fields(),  # a pinhole unless demos.camera names a lens
        train=train,
        calib=calib,
        test=test,
        source={"kind": "robomimic", "path": str(path), "content_hash": hash_path(path)},
        extra={"robomimic": {
            "env_args": env_args if env_args is not None else env_args_raw,
            "env_name": (env_args or {}).get("env_name"),
            "camera_key": cfg.camera_key,
            "split_keys": used,
            "control_freq": freq,
            "images_flipped": cfg.flip_images,
            "demos_in_file": len(all_demos),
            # The frame the eef poses are stored in: MuJoCo's world, or the object's at each demo's first frame.
            "frame": (f"object ({cfg.object_pos_key}, {cfg.object_quat_key} at the first frame)"
                      if cfg.object_pos_key else "world"),
            # The same, as data (for readers of the store; empty in the world frame).
            "object_pos_key": cfg.object_pos_key,
            "object_quat_key": cfg.object_quat_key,
            # The axes of the actions' delta pose: as recorded (the robot base's), or the object frame's.
            "actions_frame": "object" if cfg.object_frame_actions else "as_recorded",
        }},
    )
    validate_dataset(ds, file=path, allow_unassigned=True)
    return ds


def _parse_env_args(raw: Any) -> dict | None:
    """``data.attrs['env_args']`` as a dict, or None when absent or not JSON."""
    if raw is None:
        return None
    if isinstance(raw, bytes):
        raw = raw.decode()
    try:
        parsed = json.loads(str(raw))
    except json.JSONDecodeError:
        return None
    return parsed if isinstance(parsed, dict) else None


def _mask(fh: h5py.File, key: str, path: Path) -> list[str] | None:
    """Demo names listed in ``mask/<key>``, or None if the file has no such mask."""
    try:
        if "mask" not in fh or key not in fh["mask"]:
            return None
        raw = fh["mask"][key][()]
    except _H5_ERRORS as exc:
        raise DemoError(f"cannot read mask ({exc})", file=path, key=f"mask/{key}") from exc
    return [n.decode() if isinstance(n, bytes) else str(n) for n in np.atleast_1d(raw)]


def _split(fh: h5py.File, all_demos: list[str], cfg: RobomimicConfig,
           path: Path) -> tuple[list[str], list[str], list[str], dict[str, str | None]]:
    """(train, calib, test) demo names from the file's masks, and which mask gave each split."""
    present = set(all_demos)
    found: dict[str, list[str] | None] = {}
    for split, key in (("train", cfg.train_filter_key), ("calib", cfg.calib_filter_key),
                       ("test", cfg.test_filter_key)):
        names = _mask(fh, key, path) if key else None
        if split == "train" and key and names is None:
            raise DemoError("train filter key not found in the file's mask group", file=path, key=f"mask/{key}")
        if names is not None:
            missing = [n for n in names if n not in present]
            if missing:
                raise DemoError(f"lists demos {missing} that are not under data/", file=path, key=f"mask/{key}")
        found[split] = names
    calib, test = found["calib"], found["test"]
    if calib is not None and test is not None and cfg.calib_filter_key != cfg.test_filter_key:
        both = sorted(set(calib) & set(test), key=natural_key)
        if both:
            raise DemoError(f"demos {both} are in both the calib mask and the test mask "
                            f"('{cfg.test_filter_key}')", file=path, key=f"mask/{cfg.calib_filter_key}")
    if found["train"] is not None:
        held = set(calib or []) | set(test or [])
        both = sorted(set(found["train"]) & held, key=natural_key)
        if both:
            raise DemoError(f"demos {both} are both in the training mask and in the calib or test mask",
                            file=path, key=f"mask/{cfg.train_filter_key}")
    if calib is None and test is None:
        if found["train"] is not None:
            raise DemoError(f"the file has neither the calib mask 'mask/{cfg.calib_filter_key}' nor the test mask "
                            f"'mask/{cfg.test_filter_key}', so the training mask leaves no demos for calib and test: "
                            "name existing masks in demos.robomimic.calib_filter_key / test_filter_key, or clear "
                            "demos.robomimic.train_filter_key to draw seeded splits from every demo",
                            file=path, key=f"mask/{cfg.train_filter_key}")
        return [], [], [], {"train": None, "calib": None, "test": None}
    train, calib_out, test_out = source_splits(all_demos, calib, test, found["train"])
    if calib is not None and test is not None and cfg.calib_filter_key != cfg.test_filter_key:
        used: dict[str, str | None] = {"calib": f"mask/{cfg.calib_filter_key}",
                                       "test": f"mask/{cfg.test_filter_key}"}
    else:
        key = cfg.calib_filter_key if calib is not None else cfg.test_filter_key
        used = {"calib": f"mask/{key} (1st, 3rd, ... demos)", "test": f"mask/{key} (2nd, 4th, ... demos)"}
    used["train"] = f"mask/{cfg.train_filter_key}" if found["train"] is not None else "every other demo"
    return train, calib_out, test_out, used


def _read_array(group: h5py.Group, key: str, path: Path, episode: str) -> np.ndarray:
    """``group[key]`` as a numpy array; DemoError naming the key if missing or unreadable."""
    try:
        if key not in group:
            raise DemoError("missing dataset", file=path, episode=episode, key=key)
        obj = group[key]
        if not isinstance(obj, h5py.Dataset):
            raise DemoError("expected a dataset, found a group", file=path, episode=episode, key=key)
        return np.asarray(obj[()])
    except DemoError:
        raise
    except _H5_ERRORS as exc:
        raise DemoError(f"cannot read ({type(exc).__name__}: {exc})", file=path, episode=episode, key=key) from exc


def _read_demo(data: h5py.Group, name: str, cfg: RobomimicConfig, freq: float, path: Path) -> Episode:
    """One demo as an :class:`Episode`; every check names the robomimic key that failed."""
    try:
        demo = data[name]
    except _H5_ERRORS as exc:
        raise DemoError(f"cannot open demo group ({exc})", file=path, episode=name, key=f"data/{name}") from exc
    if not isinstance(demo, h5py.Group):
        raise DemoError("expected a group", file=path, episode=name, key=f"data/{name}")

    image_key = f"obs/{cfg.camera_key}_image"
    pos_key, quat_key = f"obs/{cfg.pos_key}", f"obs/{cfg.quat_key}"
    pos = _read_array(demo, pos_key, path, name)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise DemoError(f"expected shape [T, 3], got {pos.shape}", file=path, episode=name, key=pos_key)
    T = pos.shape[0]
    if T == 0:
        raise DemoError("episode has length 0", file=path, episode=name, key=pos_key)
    if not np.all(np.isfinite(pos)):
        t = int(np.argwhere(~np.isfinite(pos).all(axis=1))[0, 0])
        raise DemoError(f"position at frame {t} contains NaN or inf", file=path, episode=name, key=pos_key)

    quat = _read_array(demo, quat_key, path, name)
    if quat.ndim != 2 or quat.shape[1] != 4:
        raise DemoError(f"expected shape [T, 4], got {quat.shape}", file=path, episode=name, key=quat_key)
    _check_length(quat, T, pos_key, quat_key, path, name)
    try:
        quat = normalize_quat(quat)
    except ValueError as exc:
        raise DemoError(str(exc), file=path, episode=name, key=quat_key) from exc

    images = _read_array(demo, image_key, path, name)
    if images.dtype != np.uint8:
        raise DemoError(f"images must be uint8, got {images.dtype}", file=path, episode=name, key=image_key)
    if images.ndim != 4 or images.shape[-1] != 3:
        raise DemoError(f"images must have shape [T, H, W, 3], got {images.shape}",
                        file=path, episode=name, key=image_key)
    _check_length(images, T, pos_key, image_key, path, name)
    if cfg.flip_images:
        images = np.ascontiguousarray(images[:, ::-1])

    if cfg.gripper_key:
        gkey = f"obs/{cfg.gripper_key}"
        gripper = _reshape_2d(_read_array(demo, gkey, path, name), T, pos_key, gkey, path, name)
    else:
        gripper = np.zeros((T, 0), np.float32)
    if cfg.action_key:
        actions = _reshape_2d(_read_array(demo, cfg.action_key, path, name), T, pos_key, cfg.action_key, path, name)
    else:
        actions = np.zeros((T, 0), np.float32)

    world_from_eef = pose_from_pos_quat(pos, quat)
    if cfg.object_pos_key:
        world_from_object = _object_pose(demo, cfg, path, name, T)
        world_from_eef = invert_pose(world_from_object) @ world_from_eef
        if cfg.object_frame_actions:
            if actions.shape[1] < 6:
                raise DemoError(f"object_frame_actions turns OSC_POSE's 6-D delta pose, but the actions have "
                                f"{actions.shape[1]} entries", file=path, episode=name, key=cfg.action_key)
            R = world_from_object[:3, :3]
            actions = actions.copy()
            actions[:, :3] = actions[:, :3] @ R  # R^T a, row by row
            actions[:, 3:6] = actions[:, 3:6] @ R

    return Episode(
        name=name,
        images=images,
        world_from_eef=world_from_eef,
        gripper=gripper,
        actions=actions,
        timestamps=np.arange(T, dtype=np.float64) / freq,
    )


def _object_pose(demo: h5py.Group, cfg: RobomimicConfig, path: Path, name: str, T: int) -> np.ndarray:
    """The object's pose [4, 4] in MuJoCo's world frame at the demo's first frame."""
    pos_key, quat_key = f"obs/{cfg.object_pos_key}", f"obs/{cfg.object_quat_key}"
    pos = _read_array(demo, pos_key, path, name)
    quat = _read_array(demo, quat_key, path, name)
    for arr, key, width in ((pos, pos_key, 3), (quat, quat_key, 4)):
        if arr.ndim != 2 or arr.shape[1] != width:
            raise DemoError(f"expected shape [T, {width}], got {arr.shape}", file=path, episode=name, key=key)
        _check_length(arr, T, f"obs/{cfg.pos_key}", key, path, name)
        if not np.all(np.isfinite(arr[0])):
            raise DemoError("the first frame contains NaN or inf", file=path, episode=name, key=key)
    try:
        q = normalize_quat(quat[:1])
    except ValueError as exc:
        raise DemoError(str(exc), file=path, episode=name, key=quat_key) from exc
    return pose_from_pos_quat(pos[0], q[0])


def _check_length(arr: np.ndarray, T: int, ref_key: str, key: str, path: Path, episode: str) -> None:
    if arr.shape[0] != T:
        raise DemoError(f"has {arr.shape[0]} frames but {ref_key} has {T}", file=path, episode=episode, key=key)


def _reshape_2d(arr: np.ndarray, T: int, ref_key: str, key: str, path: Path, episode: str) -> np.ndarray:
    """[T] or [T, D] numeric array as float32 [T, D], checked against the episode length."""
    if arr.ndim == 0 or arr.ndim > 2 or not np.issubdtype(arr.dtype, np.number):
        raise DemoError(f"expected a numeric [T, D] array, got {arr.dtype} {arr.shape}",
                        file=path, episode=episode, key=key)
    _check_length(arr, T, ref_key, key, path, episode)
    out = arr.reshape(T, -1).astype(np.float32)
    if not np.all(np.isfinite(out)):
        t = int(np.argwhere(~np.isfinite(out).all(axis=1))[0, 0])
        raise DemoError(f"frame {t} contains NaN or inf", file=path, episode=episode, key=key)
    return out
