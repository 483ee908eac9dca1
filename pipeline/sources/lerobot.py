"""Read a local LeRobot dataset folder (format v2.0/v2.1 or v3.0) into a :class:`DemoDataset`.

v3.0 folders are read through lerobot itself where it is installed (``reader: auto``, or ``lerobot``):
``LeRobotDataset`` loads the metadata and the parquet rows, and lerobot's own ``decode_video_frames`` (PyAV
backend: torchcodec needs FFmpeg's libraries) decodes each episode's frames, AV1 (lerobot's default) or
H.264. v2.x folders, and every folder on installs without lerobot (``reader: own``), are read by our own
reader with pyarrow (parquet) and PyAV (mp4): lerobot 0.4.x reads only v3.0 and pulls in torch.
Either way our checks of the metadata run first, and both give the same episodes
(``tests/test_source_lerobot.py`` reads the same lerobot-written files both ways).

Layout read, v2.0 / v2.1::

    meta/info.json        codebase_version, fps, features, chunks_size, splits,
                          data_path  "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                          video_path "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
    meta/episodes.jsonl   one line per episode: episode_index, tasks, length
    data/...              one parquet per episode; episode_chunk = episode_index // chunks_size
    videos/...            one mp4 per episode and camera, first frame at t = 0

v3.0::

    meta/info.json        as above, data_path "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                          video_path "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    meta/episodes/chunk-*/file-*.parquet
                          one row per episode: episode_index, length, data/chunk_index, data/file_index,
                          dataset_from_index, dataset_to_index, videos/<key>/chunk_index,
                          videos/<key>/file_index, videos/<key>/from_timestamp, videos/<key>/to_timestamp
    data/..., videos/...  many episodes concatenated per file

Every data row has ``episode_index``, ``frame_index`` and ``timestamp`` (seconds from the episode start).
The video frame for a row is the one nearest to ``from_timestamp + timestamp`` (``from_timestamp`` = 0 in
v2.x), and it must lie within half a frame period, as lerobot's own decoder checks with its tolerance.
Image features (dtype "image") stored inside the parquet as {bytes, path} structs are decoded with Pillow.

LeRobot stores no camera calibration: K, ``eef_from_cam`` and the lens model (a pinhole unless
``demos.camera.model`` / ``D`` name another) come from ``demos.camera``.

Splits: ``info.json`` ``splits`` ("start:stop" episode ranges) named by ``calib_split`` (default ``val``) and
``test_split`` (default ``test``) become the ``calib`` and ``test`` splits, every other episode ``train``.
When only one of them exists it is halved deterministically, alternating in episode order (1st, 3rd, ... to
calib; 2nd, 4th, ... to test). With neither the reader assigns no split and the demos stage draws seeded
ones (``demos.split``).
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from pipeline.demo_store import DemoDataset, DemoError, Episode, validate_dataset
from pipeline.io import hash_path
from pipeline.sources.common import CameraConfig, source_splits
from pipeline.state_layout import StateLayout, check_layout
from safeset.conventions import make_pose
from safeset.errors import ConfigError

READERS = ("auto", "lerobot", "own")
_V2 = ("v2.0", "v2.1")
_V3 = ("v3.0",)
_ARROW_ERRORS = (pa.ArrowException, OSError, ValueError)
_AV_ERRORS = (av.error.FFmpegError, OSError, ValueError, IndexError)


@dataclass
class LerobotConfig:
    """Which LeRobot features hold the camera, the eef pose, the gripper and the actions."""

    image_key: str = ""
    """Camera feature, e.g. ``observation.images.wrist`` (dtype video or image); empty: the dataset's only
    colour camera feature (depth-map videos are not counted)."""
    state_key: str = "observation.state"
    """Feature holding the eef pose (and possibly the gripper) as a float vector per frame."""
    position_indices: list[int] = field(default_factory=lambda: [0, 1, 2])
    """Indices into `state_key` of the eef position (x, y, z) in the robot base frame, metres."""
    orientation_indices: list[int] = field(default_factory=lambda: [3, 4, 5, 6])
    """Indices into `state_key` of the eef orientation, in `orientation_format`."""
    orientation_format: str = "quat_xyzw"
    """One of "quat_xyzw", "quat_wxyz" (4 indices) or "axis_angle" (3 indices, rotation vector, radians)."""
    gripper_indices: list[int] = field(default_factory=list)
    """Indices into `state_key` of the gripper state; empty stores a [T, 0] gripper array."""
    action_key: str = "action"
    """Feature with the recorded actions; empty stores a [T, 0] action array."""
    calib_split: str = "val"
    """Name in ``info.json`` ``splits`` (e.g. {"train": "0:40", "val": "40:50"}) of the calib episodes. When
    only one of `calib_split` and `test_split` is in the dataset it is halved (alternating episodes: calib,
    test, calib, ...); with neither, the demos stage draws seeded splits. Empty: no calib split."""
    test_split: str = "test"
    """Name in ``info.json`` ``splits`` of the test episodes (see `calib_split`); empty: no test split. The
    train split is every episode in neither (LeRobot's own "train" split usually spans them all)."""
    tolerance_s: float | None = None
    """How far a video frame may lie from a row's timestamp; None: half a frame period (0.5 / fps)."""
    reader: str = "auto"
    """"auto": v3.0 through lerobot's `LeRobotDataset` when lerobot is installed, else our own reader (always
    for v2.x); "lerobot": through lerobot (v3.0 only; an error if it is missing); "own": our own reader."""

    def __post_init__(self) -> None:
        check_layout(self.position_indices, self.orientation_indices, self.orientation_format, self.gripper_indices,
                     "lerobot")
        if not self.state_key:
            raise ConfigError("lerobot.state_key must not be empty")
        if self.tolerance_s is not None and not self.tolerance_s > 0:
            raise ConfigError(f"lerobot.tolerance_s must be positive, got {self.tolerance_s}")
        if self.reader not in READERS:
            raise ConfigError(f"lerobot.reader must be one of {READERS}, got {self.reader!r}")

    def layout(self) -> StateLayout:
        """Where the pose and gripper are in `state_key` (the same layout evaluate fills for a LeRobot policy)."""
        return StateLayout(self.position_indices, self.orientation_indices, self.orientation_format,
                           self.gripper_indices)


@dataclass
class _EpisodeRef:
    """Where one episode's rows and frames live."""

    index: int
    length: int
    data_file: str
    video_file: str | None = None
    from_timestamp: float = 0.0
    to_timestamp: float | None = None
    tasks: list[str] = field(default_factory=list)

    @property
    def name(self) -> str:
        return f"episode_{self.index:06d}"


def read_lerobot(path: Path, cfg: LerobotConfig, camera: CameraConfig) -> DemoDataset:
    """Read every episode of a local LeRobot dataset.

    Args:
        path: the dataset root (holding ``meta/``, ``data/`` and, for video features, ``videos/``).
        cfg: which features hold images, pose, gripper and actions.
        camera: calibration (LeRobot stores none).

    Returns:
        A validated dataset; ``calib`` and ``test`` from ``info.json`` ``splits`` (``cfg.calib_split``,
        ``cfg.test_split``), ``train`` the other episodes; all three empty when the dataset has neither split.

    Raises:
        DemoError: naming file, episode and key, for missing, truncated or inconsistent files.
    """
    root = Path(path)
    info_path = root / "meta" / "info.json"
    info = _load_info(info_path)
    version = str(info.get("codebase_version"))
    fps = info.get("fps")
    if not isinstance(fps, int | float) or not fps > 0:
        raise DemoError(f"fps must be a positive number, got {fps!r}", file=info_path, key="fps")
    features = info.get("features")
    if not isinstance(features, dict):
        raise DemoError("missing 'features'", file=info_path, key="features")
    image_key = _image_key(features, cfg, info_path)
    image_dtype = features[image_key]["dtype"]
    for key in (cfg.state_key, cfg.action_key):
        if key and key not in features:
            raise DemoError(f"feature not in the dataset (features: {sorted(features)})", file=info_path, key=key)

    if version in _V2:
        refs = _episodes_v2(root, info, image_key if image_dtype == "video" else None)
    elif version in _V3:
        refs = _episodes_v3(root, info, image_key if image_dtype == "video" else None)
    else:
        raise DemoError(f"unsupported codebase_version {version!r} (supported: v2.0, v2.1, v3.0)",
                        file=info_path, key="codebase_version")
    if not refs:
        raise DemoError("the dataset lists no episodes", file=root / "meta", key="episodes")

    tol = cfg.tolerance_s if cfg.tolerance_s is not None else 0.5 / float(fps)
    expected_hw = _expected_hw(features[image_key])
    reader = _reader(cfg.reader, version, info_path)
    if reader == "lerobot":
        episodes = _read_through_lerobot(root, refs, cfg, image_key, image_dtype, tol, expected_hw)
    else:
        episodes = []
        tables: dict[str, pa.Table] = {}
        for ref in refs:
            if ref.data_file not in tables:
                tables.clear()  # v3.0 episodes are sorted by file: keep only the current one in memory
                tables[ref.data_file] = _read_table(root / ref.data_file)
            episodes.append(_read_episode(root, ref, tables[ref.data_file], cfg, image_key, image_dtype,
                                          float(fps), tol, expected_hw, version))
    order = np.argsort([ref.index for ref in refs], kind="stable")  # files were read grouped; report by index
    refs, episodes = [refs[i] for i in order], [episodes[i] for i in order]

    W, H = episodes[0].images.shape[2], episodes[0].images.shape[1]
    train, calib, test, used = _splits(refs, info.get("splits") or {}, cfg, info_path)
    ds = DemoDataset(
        episodes=episodes,
        K=camera.intrinsics(W, H, source_K=None, file=str(root)),
        image_size=(W, H),
        camera_name=camera.name or image_key,
        eef_from_cam=camera.extrinsics(None),
        **camera.lens_fields(),  # a pinhole unless demos.camera names a lens
        train=train,
        calib=calib,
        test=test,
        source={"kind": "lerobot", "path": str(root), "content_hash": hash_path(root)},
        extra={"lerobot": {
            "codebase_version": version,
            "reader": reader,
            "fps": fps,
            "robot_type": info.get("robot_type"),
            "image_key": image_key,
            "image_dtype": image_dtype,
            "state_key": cfg.state_key,
            "state_names": features[cfg.state_key].get("names"),
            "action_key": cfg.action_key or None,
            "orientation_format": cfg.orientation_format,
            "splits": info.get("splits"),
            "split_keys": used,
            "tasks": {ref.name: ref.tasks for ref in refs if ref.tasks},
        }},
    )
    validate_dataset(ds, file=root, allow_unassigned=True)
    return ds


def _splits(refs: list[_EpisodeRef], splits: dict[str, Any], cfg: LerobotConfig,
            info_path: Path) -> tuple[list[str], list[str], list[str], dict[str, str | None]]:
    """(train, calib, test) episode names from ``info.json`` ``splits``, and which split gave each."""
    by_index = {ref.index: ref.name for ref in refs}
    names = [ref.name for ref in refs]
    found: dict[str, list[str] | None] = {}
    for split, key in (("calib", cfg.calib_split), ("test", cfg.test_split)):
        if not key or key not in splits:
            found[split] = None
            continue
        indices = _split_indices(splits, key, info_path)
        unknown = [i for i in indices if i not in by_index]
        if unknown:
            raise DemoError(f"split {key!r} lists episode indices {unknown} that the dataset does not have",
                            file=info_path, key=f"splits.{key}")
        found[split] = [by_index[i] for i in indices]
    calib, test = found["calib"], found["test"]
    if calib is None and test is None:
        return [], [], [], {"train": None, "calib": None, "test": None}
    distinct = calib is not None and test is not None and cfg.calib_split != cfg.test_split
    if distinct:
        both = sorted(set(calib) & set(test))  # type: ignore[arg-type]
        if both:
            raise DemoError(f"episodes {both} are in both split {cfg.calib_split!r} and split {cfg.test_split!r}",
                            file=info_path, key=f"splits.{cfg.calib_split}")
        used: dict[str, str | None] = {"calib": f"splits.{cfg.calib_split}", "test": f"splits.{cfg.test_split}"}
    else:
        key = cfg.calib_split if calib is not None else cfg.test_split
        used = {"calib": f"splits.{key} (1st, 3rd, ... episodes)", "test": f"splits.{key} (2nd, 4th, ... episodes)"}
    used["train"] = "every other episode"
    train, calib_out, test_out = source_splits(names, calib, test)
    return train, calib_out, test_out, used


def _load_info(info_path: Path) -> dict[str, Any]:
    if not info_path.is_file():
        raise DemoError("missing meta/info.json (is this a LeRobot dataset?)", file=info_path, key="info.json")
    try:
        info = json.loads(info_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DemoError(f"not valid JSON ({exc})", file=info_path, key="info.json") from exc
    if not isinstance(info, dict):
        raise DemoError("expected a JSON object", file=info_path, key="info.json")
    return info


def _image_key(features: dict[str, Any], cfg: LerobotConfig, info_path: Path) -> str:
    cams = sorted(k for k, v in features.items() if isinstance(v, dict) and v.get("dtype") in ("video", "image"))
    if not cfg.image_key:
        rgb = [k for k in cams if not (features[k].get("info") or {}).get("video.is_depth_map", False)]
        if len(rgb) == 1:
            return rgb[0]
        if len(cams) != 1:
            raise DemoError(f"set demos.lerobot.image_key to one of the camera features {cams}",
                            file=info_path, key="image_key")
        return cams[0]
    if cfg.image_key not in features:
        raise DemoError(f"feature not in the dataset (camera features: {cams})", file=info_path, key=cfg.image_key)
    dtype = features[cfg.image_key].get("dtype")
    if dtype not in ("video", "image"):
        raise DemoError(f"expected a camera feature of dtype 'video' or 'image', got {dtype!r}",
                        file=info_path, key=cfg.image_key)
    return cfg.image_key


def _expected_hw(feature: dict[str, Any]) -> tuple[int, int] | None:
    """(H, W) that ``info.json`` declares for a camera feature, if it says."""
    vinfo = feature.get("info") or feature.get("video_info") or {}
    if "video.height" in vinfo and "video.width" in vinfo:
        return int(vinfo["video.height"]), int(vinfo["video.width"])
    shape, names = feature.get("shape"), feature.get("names")
    if isinstance(shape, list | tuple) and isinstance(names, list | tuple) and len(shape) == len(names) == 3:
        named = dict(zip(names, shape, strict=True))
        if "height" in named and "width" in named:
            return int(named["height"]), int(named["width"])
    return None


def _episodes_v2(root: Path, info: dict[str, Any], video_key: str | None) -> list[_EpisodeRef]:
    """Episodes of a v2.x dataset from ``meta/episodes.jsonl`` and the path templates."""
    ep_path = root / "meta" / "episodes.jsonl"
    if not ep_path.is_file():
        raise DemoError("missing meta/episodes.jsonl", file=ep_path, key="episodes.jsonl")
    chunks_size = int(info.get("chunks_size", 1000))
    data_tpl = info.get("data_path")
    video_tpl = info.get("video_path")
    if not data_tpl:
        raise DemoError("missing 'data_path'", file=root / "meta" / "info.json", key="data_path")
    if video_key is not None and not video_tpl:
        raise DemoError("camera feature is a video but 'video_path' is empty", file=root / "meta" / "info.json",
                        key="video_path")
    refs = []
    try:
        lines = ep_path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise DemoError(f"cannot read ({exc})", file=ep_path, key="episodes.jsonl") from exc
    for lineno, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            item = json.loads(line)
            index, length = int(item["episode_index"]), int(item["length"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise DemoError(f"line {lineno} is not an episode record ({exc})", file=ep_path,
                            key="episode_index/length") from exc
        chunk = index // chunks_size
        refs.append(_EpisodeRef(
            index=index,
            length=length,
            data_file=data_tpl.format(episode_chunk=chunk, episode_index=index),
            video_file=None if video_key is None else video_tpl.format(
                episode_chunk=chunk, video_key=video_key, episode_index=index),
            tasks=[str(t) for t in item.get("tasks", [])],
        ))
    return sorted(refs, key=lambda r: r.index)


def _episodes_v3(root: Path, info: dict[str, Any], video_key: str | None) -> list[_EpisodeRef]:
    """Episodes of a v3.0 dataset from ``meta/episodes/chunk-*/file-*.parquet``."""
    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise DemoError("no episode metadata files meta/episodes/chunk-*/file-*.parquet",
                        file=root / "meta" / "episodes", key="episodes")
    data_tpl = info.get("data_path")
    video_tpl = info.get("video_path")
    if not data_tpl:
        raise DemoError("missing 'data_path'", file=root / "meta" / "info.json", key="data_path")
    if video_key is not None and not video_tpl:
        raise DemoError("camera feature is a video but 'video_path' is empty", file=root / "meta" / "info.json",
                        key="video_path")
    cols = ["episode_index", "length", "data/chunk_index", "data/file_index"]
    vcols = [] if video_key is None else [f"videos/{video_key}/{c}" for c in
                                           ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
    refs = []
    for f in files:
        table = _read_table(f)
        for col in cols + vcols:
            if col not in table.column_names:
                raise DemoError("missing column in the episode metadata", file=f, key=col)
        rows = table.select(cols + vcols + (["tasks"] if "tasks" in table.column_names else [])).to_pylist()
        for row in rows:
            index = int(row["episode_index"])
            video_file = from_ts = to_ts = None
            if video_key is not None:
                video_file = video_tpl.format(video_key=video_key, chunk_index=int(row[vcols[0]]),
                                              file_index=int(row[vcols[1]]))
                from_ts, to_ts = float(row[vcols[2]]), float(row[vcols[3]])
            refs.append(_EpisodeRef(
                index=index,
                length=int(row["length"]),
                data_file=data_tpl.format(chunk_index=int(row["data/chunk_index"]),
                                          file_index=int(row["data/file_index"])),
                video_file=video_file,
                from_timestamp=from_ts or 0.0,
                to_timestamp=to_ts,
                tasks=[str(t) for t in (row.get("tasks") or [])],
            ))
    return sorted(refs, key=lambda r: (r.data_file, r.index))


def _split_indices(splits: dict[str, Any], name: str, info_path: Path) -> list[int]:
    """Episode indices of split ``name`` ("start:stop" as LeRobot writes it); [] if there is none."""
    if not name or name not in splits:
        return []
    spec = str(splits[name])
    try:
        start, stop = (int(s) for s in spec.split(":"))
    except ValueError as exc:
        raise DemoError(f"split {name!r} must be 'start:stop', got {spec!r}", file=info_path,
                        key=f"splits.{name}") from exc
    return list(range(start, stop))


def _read_table(path: Path) -> pa.Table:
    if not path.is_file():
        raise DemoError("missing parquet file", file=path)
    try:
        return pq.read_table(path)
    except _ARROW_ERRORS as exc:
        raise DemoError(f"not a readable parquet file ({type(exc).__name__}: {exc})", file=path) from exc


def _column(table: pa.Table, key: str, file: Path, episode: str) -> np.ndarray:
    """A numeric list (or scalar) column as float64 [T, D]."""
    if key not in table.column_names:
        raise DemoError(f"column not in the data file (columns: {table.column_names})",
                        file=file, episode=episode, key=key)
    col = table.column(key)
    if col.null_count:
        raise DemoError(f"{col.null_count} rows are null", file=file, episode=episode, key=key)
    try:
        values = col.to_pylist()
        arr = np.asarray(values, dtype=np.float64)
    except (ValueError, TypeError) as exc:
        raise DemoError(f"not a numeric vector per row ({exc})", file=file, episode=episode, key=key) from exc
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise DemoError(f"expected one vector per row, got shape {arr.shape}", file=file, episode=episode, key=key)
    return arr


def _reader(wanted: str, version: str, info_path: Path) -> str:
    """"lerobot" or "own" for ``wanted`` (LerobotConfig.reader) and the dataset's codebase version."""
    if wanted == "own" or (wanted == "auto" and version not in _V3):
        return "own"
    if version not in _V3:
        raise DemoError(f"lerobot.reader 'lerobot' reads v3.0 only (lerobot 0.4.x), this is {version}: use 'auto' "
                        "or 'own'", file=info_path, key="codebase_version")
    try:
        import lerobot.datasets.lerobot_dataset  # noqa: F401
    except ImportError as exc:
        if wanted == "lerobot":
            raise ConfigError("lerobot.reader 'lerobot' needs lerobot (pip install 'safeset[lerobot]')") from exc
        return "own"
    return "lerobot"


def _read_through_lerobot(root: Path, refs: list[_EpisodeRef], cfg: LerobotConfig, image_key: str,
                          image_dtype: str, tol: float, expected_hw: tuple[int, int] | None) -> list[Episode]:
    """Every episode of a v3.0 folder through lerobot: ``LeRobotDataset`` rows, lerobot's video decoding."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.datasets.video_utils import decode_video_frames

    # Our checks first, for what we can name: lerobot would try to download a missing file from the hub.
    for data_file in sorted({ref.data_file for ref in refs}):
        path = root / data_file
        if not path.is_file():
            raise DemoError("missing parquet file", file=path)
        try:
            pq.read_metadata(path)  # the footer only
        except _ARROW_ERRORS as exc:
            raise DemoError(f"not a readable parquet file ({type(exc).__name__}: {exc})", file=path) from exc
    for ref in refs:
        if ref.length == 0:
            raise DemoError("episode has length 0", file=root / ref.data_file, episode=ref.name, key="length")
        if ref.video_file is not None and not (root / ref.video_file).is_file():
            raise DemoError("missing video file", file=root / ref.video_file, episode=ref.name, key=image_key)
    if not (root / "meta" / "tasks.parquet").is_file():
        raise DemoError("missing meta/tasks.parquet (lerobot needs it; lerobot.reader 'own' does not)",
                        file=root / "meta" / "tasks.parquet")
    try:
        lds = LeRobotDataset(f"local/{root.name}", root=root, video_backend="pyav", tolerance_s=tol,
                             download_videos=False)
    except Exception as exc:  # lerobot raises many kinds (datasets, pyarrow, json, its own checks)
        raise DemoError(f"lerobot cannot open the dataset ({type(exc).__name__}: {exc}); lerobot.reader 'own' "
                        "reads it without lerobot", file=root) from exc
    rows_all = lds.hf_dataset.with_format("numpy")  # the raw columns (the torch transform decodes nothing here)
    episodes_meta = lds.meta.episodes
    out = []
    for ref in refs:
        name, data_path = ref.name, root / ref.data_file
        lo, hi = int(episodes_meta["dataset_from_index"][ref.index]), int(episodes_meta["dataset_to_index"][ref.index])
        rows = rows_all.select(range(lo, hi))
        if len(rows) != ref.length or len(rows) == 0:
            raise DemoError(f"lerobot gives {len(rows)} rows but the episode metadata says length {ref.length}",
                            file=data_path, episode=name, key="length")
        order = np.argsort(np.asarray(rows["frame_index"]), kind="stable")

        def col(key: str, rows: Any = rows, order: np.ndarray = order, name: str = name,
                data_path: Path = data_path) -> np.ndarray:
            if key not in rows.column_names:
                raise DemoError(f"column not in the data file (columns: {rows.column_names})", file=data_path,
                                episode=name, key=key)
            arr = np.asarray(rows[key], np.float64)[order]
            return arr[:, None] if arr.ndim == 1 else arr

        state = col(cfg.state_key)
        actions = col(cfg.action_key) if cfg.action_key else np.zeros((len(rows), 0))
        ts = col("timestamp")[:, 0]
        if image_dtype == "video":
            video = root / lds.meta.get_video_file_path(ref.index, image_key)
            # lerobot takes the nearest frame within the tolerance, which a neighbouring episode's frame in the
            # same file can be: the episode's span must hold one frame per row (packet timestamps, no decoding).
            n = _frames_in_span(video, ref.from_timestamp, ref.to_timestamp, tol, name, image_key)
            if n != len(ts):
                raise DemoError(f"video has {n} frames in the episode's span but the data has {len(ts)} rows",
                                file=video, episode=name, key=image_key)
            try:
                frames = decode_video_frames(video, (ref.from_timestamp + ts).tolist(), tol, backend="pyav")
            except Exception as exc:  # lerobot asserts on frames outside the tolerance; PyAV's own errors
                raise DemoError(f"lerobot cannot decode the episode's frames ({type(exc).__name__}: {exc})",
                                file=video, episode=name, key=image_key) from exc
            images = (frames * 255).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
            image_file = video
        else:
            images = np.stack([np.asarray(rows[int(i)][image_key], np.uint8) for i in order])
            image_file = data_path
        out.append(_to_episode(name, state, actions, ts, images, cfg, data_path, image_file, image_key, expected_hw))
    return out


def _frames_in_span(video: Path, from_ts: float, to_ts: float | None, tol: float, episode: str, key: str) -> int:
    """Video frames with timestamps in [from_ts - tol, to_ts - tol) (packets only: nothing is decoded)."""
    hi = (to_ts - tol) if to_ts is not None else np.inf
    n = 0
    try:
        with av.open(str(video)) as container:
            if not container.streams.video:
                raise DemoError("file has no video stream", file=video, episode=episode, key=key)
            stream = container.streams.video[0]
            for packet in container.demux(stream):
                if packet.pts is None:
                    continue  # the flushing packet
                t = float(packet.pts * stream.time_base)
                n += from_ts - tol <= t < hi
    except DemoError:
        raise
    except _AV_ERRORS as exc:
        raise DemoError(f"cannot read video ({type(exc).__name__}: {exc})", file=video, episode=episode,
                        key=key) from exc
    return n


def _read_episode(root: Path, ref: _EpisodeRef, table: pa.Table, cfg: LerobotConfig, image_key: str,
                  image_dtype: str, fps: float, tol: float, expected_hw: tuple[int, int] | None,
                  version: str) -> Episode:
    data_path = root / ref.data_file
    name = ref.name
    if ref.length == 0:
        raise DemoError("episode has length 0", file=data_path, episode=name, key="length")
    if "episode_index" not in table.column_names:
        raise DemoError("column not in the data file", file=data_path, episode=name, key="episode_index")
    ep_col = np.asarray(table.column("episode_index").to_numpy(zero_copy_only=False))
    rows = table.filter(pa.array(ep_col == ref.index))
    if "frame_index" in rows.column_names:
        order = np.argsort(np.asarray(rows.column("frame_index").to_numpy(zero_copy_only=False)), kind="stable")
        rows = rows.take(pa.array(order))
    T = rows.num_rows
    if T == 0:
        raise DemoError("episode has length 0 (no rows in the data file)", file=data_path, episode=name,
                        key="episode_index")
    if ref.length != T:
        raise DemoError(f"data file has {T} rows but the episode metadata says length {ref.length}",
                        file=data_path, episode=name, key="length")

    state = _column(rows, cfg.state_key, data_path, name)
    actions = _column(rows, cfg.action_key, data_path, name) if cfg.action_key else np.zeros((T, 0))
    if "timestamp" in rows.column_names:
        ts = _column(rows, "timestamp", data_path, name)[:, 0]
    else:
        ts = np.arange(T, dtype=np.float64) / fps

    if image_dtype == "video":
        assert ref.video_file is not None
        images = _decode_video(root / ref.video_file, ref.from_timestamp + ts, ref.from_timestamp,
                               ref.to_timestamp if version in _V3 else None, tol, name, image_key)
        image_file: Path = root / ref.video_file
    else:
        images = _decode_parquet_images(rows, image_key, root, data_path, name)
        image_file = data_path
    return _to_episode(name, state, actions, ts, images, cfg, data_path, image_file, image_key, expected_hw)


def _to_episode(name: str, state: np.ndarray, actions: np.ndarray, ts: np.ndarray, images: np.ndarray,
                cfg: LerobotConfig, data_path: Path, image_file: Path, image_key: str,
                expected_hw: tuple[int, int] | None) -> Episode:
    """The episode from its columns (state [T, S], actions [T, A], timestamps [T]) and frames [T, H, W, 3]."""
    layout = cfg.layout()
    used = layout.indices()
    if max(used) >= state.shape[1]:
        raise DemoError(f"index {max(used)} is out of range for a state of width {state.shape[1]}",
                        file=data_path, episode=name, key=cfg.state_key)
    pose_cols = np.concatenate([state[:, cfg.position_indices], state[:, cfg.orientation_indices]], axis=1)
    bad = ~np.isfinite(pose_cols).all(axis=1)
    if np.any(bad):
        raise DemoError(f"eef pose at frame {int(np.argmax(bad))} contains NaN or inf", file=data_path,
                        episode=name, key=cfg.state_key)
    try:
        R, pos, gripper = layout.decode(state)
    except ValueError as exc:
        raise DemoError(f"orientation {cfg.orientation_indices}: {exc}", file=data_path, episode=name,
                        key=cfg.state_key) from exc
    gripper = gripper.astype(np.float32)
    if expected_hw is not None and images.shape[1:3] != expected_hw:
        raise DemoError(f"frames are {images.shape[1]}x{images.shape[2]} (HxW) but info.json declares "
                        f"{expected_hw[0]}x{expected_hw[1]}", file=image_file, episode=name, key=image_key)
    return Episode(
        name=name,
        images=images,
        world_from_eef=make_pose(R, pos),
        gripper=gripper,
        actions=np.asarray(actions, np.float32),
        timestamps=ts - ts[0],
    )


def _decode_video(video_path: Path, query_ts: np.ndarray, from_ts: float, to_ts: float | None, tol: float,
                  episode: str, key: str) -> np.ndarray:
    """Frames [T, H, W, 3] uint8 nearest to ``query_ts`` [T] (seconds in the file), each within ``tol``.

    Only the episode's span of the file, [from_ts, to_ts) (to the end if ``to_ts`` is None), is decoded,
    and it must hold exactly one frame per query.
    """
    if not video_path.is_file():
        raise DemoError("missing video file", file=video_path, episode=episode, key=key)
    lo = min(from_ts, float(query_ts.min())) - tol
    hi = (to_ts - tol) if to_ts is not None else np.inf
    times: list[float] = []
    frames: list[np.ndarray] = []
    try:
        with av.open(str(video_path)) as container:
            if not container.streams.video:
                raise DemoError("file has no video stream", file=video_path, episode=episode, key=key)
            stream = container.streams.video[0]
            if lo > 0:
                # Seeks to the last keyframe at or before lo; the frames before lo are skipped below.
                container.seek(int(lo / stream.time_base), stream=stream, backward=True, any_frame=False)
            for frame in container.decode(stream):
                t = frame.time
                if t is None:
                    raise DemoError("a frame has no timestamp", file=video_path, episode=episode, key=key)
                if t < lo:
                    continue
                if t >= hi:
                    break
                times.append(float(t))
                frames.append(frame.to_ndarray(format="rgb24"))
    except DemoError:
        raise
    except _AV_ERRORS as exc:
        raise DemoError(f"cannot decode video ({type(exc).__name__}: {exc})", file=video_path, episode=episode,
                        key=key) from exc
    T = len(query_ts)
    if len(frames) != T:
        raise DemoError(f"video has {len(frames)} frames in the episode's span but the data has {T} rows",
                        file=video_path, episode=episode, key=key)
    if len({f.shape for f in frames}) != 1:
        raise DemoError("frame size changes within the episode", file=video_path, episode=episode, key=key)
    t_arr = np.asarray(times)
    idx = np.clip(np.searchsorted(t_arr, query_ts), 1, len(t_arr) - 1) if len(t_arr) > 1 else np.zeros(T, int)
    if len(t_arr) > 1:
        left_closer = np.abs(query_ts - t_arr[idx - 1]) <= np.abs(query_ts - t_arr[idx])
        idx = np.where(left_closer, idx - 1, idx)
    err = np.abs(t_arr[idx] - query_ts)
    if np.any(err > tol):
        i = int(np.argmax(err > tol))
        raise DemoError(f"no video frame within {tol:.4g} s of row {i} (t = {query_ts[i]:.4f} s; nearest frame "
                        f"at {t_arr[idx[i]]:.4f} s)", file=video_path, episode=episode, key=key)
    return np.stack([frames[i] for i in idx])


def _decode_parquet_images(rows: pa.Table, key: str, root: Path, file: Path, episode: str) -> np.ndarray:
    """Images [T, H, W, 3] uint8 from an "image" column of {bytes, path} structs (HF datasets' Image)."""
    if key not in rows.column_names:
        raise DemoError("image column not in the data file", file=file, episode=episode, key=key)
    out = []
    for i, cell in enumerate(rows.column(key).to_pylist()):
        raw = cell.get("bytes") if isinstance(cell, dict) else cell
        try:
            if raw is None and isinstance(cell, dict) and cell.get("path"):
                raw = (root / cell["path"]).read_bytes()
            if not isinstance(raw, bytes | bytearray):
                raise DemoError(f"row {i} holds no image bytes", file=file, episode=episode, key=key)
            with Image.open(io.BytesIO(raw)) as im:
                if im.mode not in ("RGB", "RGBA", "L"):
                    raise DemoError(f"row {i} has image mode {im.mode!r}; expected 8-bit RGB, RGBA or L",
                                    file=file, episode=episode, key=key)
                out.append(np.asarray(im.convert("RGB")))
        except DemoError:
            raise
        except (OSError, ValueError) as exc:
            raise DemoError(f"cannot decode the image in row {i} ({exc})", file=file, episode=episode,
                            key=key) from exc
    if len({im.shape for im in out}) != 1:
        raise DemoError("image size changes within the episode", file=file, episode=episode, key=key)
    return np.stack(out)
