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

robomimic stores no camera calibration: K comes from ``demos.camera`` or, failing that, from the
robosuite eye-in-hand field of view (:attr:`RobomimicConfig.fovy_deg`); ``eef_from_cam`` is unknown
unless ``demos.camera.eef_from_cam`` gives it. Depth (``<camera>_depth``) is not read: robosuite stores
it normalized by the simulator's near/far planes, which the file does not record.

The "robot frame" of the demo store is then MuJoCo's world frame (in Lift the arm's base sits at about
(-0.56, 0, 0.912) in it); `pipeline.robosuite_world` uses the same frame, so a safe set built from such demos
applies to it directly.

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
from pipeline.sources.common import CameraConfig, intrinsics_from_fovy, natural_key
from safeset.conventions import normalize_quat, pose_from_pos_quat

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
    filter_key: str = ""
    """``mask/<filter_key>`` lists the training demos; empty: every demo not held out."""
    heldout_filter_key: str = "valid"
    """``mask/<heldout_filter_key>`` lists the held-out demos when the file has it; empty: none held out."""
    flip_images: bool = True
    """Flip image rows on read: robosuite renders upside down (OpenGL convention) unless its macro
    IMAGE_CONVENTION was set to "opencv" when the data was collected."""
    control_freq: float | None = None
    """Frames per second for the timestamps; None: ``env_args.env_kwargs.control_freq``, else 20 Hz
    (robosuite's default)."""
    fovy_deg: float = 75.0
    """Vertical field of view used when ``demos.camera`` gives neither K nor fovy; 75 degrees is the
    fovy of robosuite's ``robot0_eye_in_hand`` camera."""

    def __post_init__(self) -> None:
        if not self.camera_key:
            raise ValueError("robomimic.camera_key must not be empty")
        if not self.pos_key or not self.quat_key:
            raise ValueError(f"robomimic.pos_key and quat_key must be set, got {self.pos_key!r}, {self.quat_key!r}")
        if self.control_freq is not None and not self.control_freq > 0:
            raise ValueError(f"robomimic.control_freq must be positive, got {self.control_freq}")
        if not 0.0 < self.fovy_deg < 180.0:
            raise ValueError(f"robomimic.fovy_deg must be in (0, 180), got {self.fovy_deg}")



def read_robomimic(path: Path, cfg: RobomimicConfig, camera: CameraConfig) -> DemoDataset:
    """Read the demos of a robomimic HDF5 file.

    Args:
        path: the ``.hdf5`` file.
        cfg: where the observations live and how to interpret them.
        camera: calibration overrides (robomimic stores none).

    Returns:
        A validated dataset; ``heldout`` holds the demos of ``mask/<heldout_filter_key>``.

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
        train, heldout, heldout_key = _split(fh, all_demos, cfg, path)
        names = sorted(set(train) | set(heldout), key=natural_key)
        if not names:
            raise DemoError("no demos", file=path, key=f"mask/{cfg.filter_key}" if cfg.filter_key else "data")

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
        heldout=heldout,
        source={"kind": "robomimic", "path": str(path), "content_hash": hash_path(path)},
        extra={"robomimic": {
            "env_args": env_args if env_args is not None else env_args_raw,
            "env_name": (env_args or {}).get("env_name"),
            "camera_key": cfg.camera_key,
            "filter_key": cfg.filter_key or None,
            "heldout_filter_key": heldout_key,
            "control_freq": freq,
            "images_flipped": cfg.flip_images,
            "demos_in_file": len(all_demos),
        }},
    )
    validate_dataset(ds, file=path)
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
           path: Path) -> tuple[list[str], list[str], str | None]:
    """Training and held-out demo names, and the held-out mask actually used."""
    heldout: list[str] = []
    heldout_key = None
    if cfg.heldout_filter_key:
        names = _mask(fh, cfg.heldout_filter_key, path)
        if names is not None:
            heldout, heldout_key = names, cfg.heldout_filter_key
    if cfg.filter_key:
        train = _mask(fh, cfg.filter_key, path)
        if train is None:
            raise DemoError("filter key not found in the file's mask group", file=path, key=f"mask/{cfg.filter_key}")
        overlap = sorted(set(train) & set(heldout), key=natural_key)
        if overlap:
            raise DemoError(f"demos {overlap} are both training and held out ('{cfg.heldout_filter_key}')",
                            file=path, key=f"mask/{cfg.filter_key}")
    else:
        held = set(heldout)
        train = [n for n in all_demos if n not in held]
    present = set(all_demos)
    for key, names in ((cfg.filter_key, train if cfg.filter_key else []), (heldout_key, heldout)):
        missing = [n for n in names if n not in present]
        if missing:
            raise DemoError(f"lists demos {missing} that are not under data/", file=path, key=f"mask/{key}")
    return train, heldout, heldout_key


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

    return Episode(
        name=name,
        images=images,
        world_from_eef=pose_from_pos_quat(pos, quat),
        gripper=gripper,
        actions=actions,
        timestamps=np.arange(T, dtype=np.float64) / freq,
    )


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
