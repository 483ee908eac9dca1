"""The canonical demo store ``artifacts/demos.zarr`` (zarr v3): dataclasses, validation, write, read.

Layout (documented in README.md, "Demo store schema")::

    demos.zarr/                      attrs: schema, schema_version (3), episodes, train, calib, test,
                                            camera, eef_from_cam, eef_from_cam_known, world_from_goal,
                                            source, conventions, extra
      episodes/<name>/images         [T, H, W, 3] uint8   eye-in-hand RGB, top row first
      episodes/<name>/world_from_eef [T, 4, 4]    float64 eef pose in the robot base frame
      episodes/<name>/gripper        [T, G]       float32 gripper state (source units)
      episodes/<name>/actions        [T, A]       float32 actions as recorded by the source
      episodes/<name>/timestamps     [T]          float64 seconds from the episode start
      episodes/<name>/depth          [T, H, W]    float32 optional, metres along camera +z

Three disjoint episode splits (DESIGN.md correction 9), each non-empty, together every episode:

- ``train``: the policy, the embedding statistics, the score stage's candidates and low-dim fits;
- ``calib``: the RECOG anchor, tau, monitor thresholds;
- ``test``: every reported coverage number.

The ``camera`` attribute is the eye-in-hand camera's :class:`safeset.camera.CameraModel` record (name, model,
K, D, width, height: pinhole, OpenCV radial-tangential or fisheye; images are stored as the camera took them,
distorted).

Schema version 1 had one ``heldout`` list, version 2 no lens model; such stores are refused (rerun
``dvc repro demos``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from pipeline.io import atomic_output, to_jsonable
from safeset.camera import CameraModel
from safeset.conventions import conventions_dict, is_rigid
from safeset.errors import ConfigError, SafesetInputError

SCHEMA = "safeset.demos"
SCHEMA_VERSION = 3
SPLITS = ("train", "calib", "test")
_EPISODE_ARRAYS = ("images", "world_from_eef", "gripper", "actions", "timestamps")


class DemoError(SafesetInputError):
    """Bad demo input: the message names the file, episode and key."""

    def __init__(self, message: str, *, file: str | Path | None = None, episode: str | None = None,
                 key: str | None = None) -> None:
        where = []
        if file is not None:
            where.append(f"file '{file}'")
        if episode is not None:
            where.append(f"episode '{episode}'")
        if key is not None:
            where.append(f"key '{key}'")
        super().__init__((", ".join(where) + ": " if where else "") + message)
        self.file, self.episode, self.key = file, episode, key


@dataclass
class Episode:
    """One demonstration, in the canonical conventions (see ``safeset.conventions``)."""

    name: str
    images: np.ndarray  # [T, H, W, 3] uint8
    world_from_eef: np.ndarray  # [T, 4, 4] float64
    gripper: np.ndarray  # [T, G] float32
    actions: np.ndarray  # [T, A] float32
    timestamps: np.ndarray  # [T] float64, seconds
    depth: np.ndarray | None = None  # [T, H, W] float32, metres along camera +z

    @property
    def length(self) -> int:
        return int(self.world_from_eef.shape[0])


@dataclass
class DemoDataset:
    """A set of episodes from one eye-in-hand camera, plus dataset-level calibration and provenance."""

    episodes: list[Episode]
    K: np.ndarray  # [3, 3] intrinsics of the eye-in-hand camera
    image_size: tuple[int, int]  # (W, H)
    camera_name: str
    eef_from_cam: np.ndarray | None  # [4, 4]; None means unknown (the sfm stage estimates it)
    train: list[str]  # episodes for the policy, embedding statistics, candidates, low-dim fits
    calib: list[str]  # episodes for the RECOG anchor, tau, monitor thresholds
    test: list[str]  # episodes for every reported coverage number
    source: dict[str, Any]  # kind, path, content_hash
    world_from_goal: np.ndarray | None = None  # [4, 4] goal object pose when the source has it
    extra: dict[str, Any] = field(default_factory=dict)  # source-specific metadata (JSON-able)
    camera_model: str = "pinhole"  # lens model (safeset.camera.CAMERA_MODELS)
    D: tuple[float, ...] = ()  # its distortion coefficients, OpenCV's order

    @property
    def camera(self) -> CameraModel:
        """The eye-in-hand camera: intrinsics, image size and lens model."""
        return CameraModel(K=np.asarray(self.K, np.float64), width=int(self.image_size[0]),
                           height=int(self.image_size[1]), model=self.camera_model, D=tuple(self.D))

    def split(self, name: str) -> list[str]:
        """The episode names of split ``name`` (one of ``SPLITS``)."""
        if name not in SPLITS:
            raise DemoError(f"no split named '{name}' (splits: {list(SPLITS)})")
        return list(getattr(self, name))

    def split_of(self, episode: str) -> str:
        """The split holding ``episode``."""
        for name in SPLITS:
            if episode in getattr(self, name):
                return name
        raise DemoError(f"episode '{episode}' is in no split")

    def episode(self, name: str) -> Episode:
        """The episode named ``name`` (:class:`DemoError` if there is none)."""
        for e in self.episodes:
            if e.name == name:
                return e
        raise DemoError(f"no episode named '{name}'")


def validate_episode(ep: Episode, image_size: tuple[int, int] | None = None,
                     file: str | Path | None = None) -> None:
    """Raise :class:`DemoError` naming the episode and key for the first problem found."""

    def fail(key: str, msg: str) -> None:
        raise DemoError(msg, file=file, episode=ep.name, key=key)

    T = ep.world_from_eef.shape[0] if ep.world_from_eef.ndim >= 1 else 0
    if T == 0:
        fail("world_from_eef", "episode has length 0")
    img = ep.images
    if img.dtype != np.uint8:
        fail("images", f"images must be uint8, got {img.dtype}")
    if img.ndim != 4 or img.shape[-1] != 3:
        fail("images", f"images must have shape [T, H, W, 3], got {tuple(img.shape)}")
    if image_size is not None and (img.shape[2], img.shape[1]) != tuple(image_size):
        fail("images", f"image size (W, H)={(img.shape[2], img.shape[1])} differs from the dataset's {tuple(image_size)}")
    if ep.world_from_eef.shape != (T, 4, 4):
        fail("world_from_eef", f"expected shape [T, 4, 4], got {tuple(ep.world_from_eef.shape)}")
    if not np.all(np.isfinite(ep.world_from_eef)):
        t = int(np.argwhere(~np.isfinite(ep.world_from_eef).all(axis=(1, 2)))[0, 0])
        fail("world_from_eef", f"pose at frame {t} contains NaN or inf")
    if not is_rigid(ep.world_from_eef, atol=1e-5):
        fail("world_from_eef", "poses are not rigid transforms (rotation not orthonormal)")
    for key in ("images", "gripper", "actions", "timestamps"):
        n = getattr(ep, key).shape[0]
        if n != T:
            fail(key, f"has {n} frames but world_from_eef has {T}")
    if ep.depth is not None and ep.depth.shape != img.shape[:3]:
        fail("depth", f"depth shape {tuple(ep.depth.shape)} does not match images {tuple(img.shape[:3])}")
    for key in ("gripper", "actions", "timestamps"):
        if not np.all(np.isfinite(getattr(ep, key))):
            fail(key, "contains NaN or inf")
    if np.any(np.diff(ep.timestamps) < 0):
        fail("timestamps", "timestamps decrease")


def validate_dataset(ds: DemoDataset, file: str | Path | None = None, allow_unassigned: bool = False) -> None:
    """Validate every episode, the dataset-level fields and the splits; raise :class:`DemoError` on the first
    problem.

    Args:
        allow_unassigned: accept three empty splits (see :func:`validate_splits`); sources that define no
            split pass True, the demo store writer never does.
    """
    if not ds.episodes:
        raise DemoError("no episodes", file=file)
    names = [e.name for e in ds.episodes]
    if len(set(names)) != len(names):
        raise DemoError(f"duplicate episode names in {names}", file=file)
    K = np.asarray(ds.K)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DemoError(f"intrinsics K must be a finite 3x3 with positive focal lengths, got {K.tolist()}",
                        file=file, key="K")
    try:
        ds.camera  # noqa: B018 (validates the lens model and its coefficients)
    except ConfigError as exc:
        raise DemoError(str(exc), file=file, key="camera") from exc
    if ds.eef_from_cam is not None and not is_rigid(ds.eef_from_cam, atol=1e-5):
        raise DemoError("eef_from_cam is not a rigid 4x4 transform", file=file, key="eef_from_cam")
    validate_splits(ds, file=file, allow_unassigned=allow_unassigned)
    for ep in ds.episodes:
        validate_episode(ep, ds.image_size, file=file)


_EMPTY_SPLIT_FIX = {
    "train": "lower demos.split.calib_fraction / test_fraction, record more episodes, or (robomimic) name a "
             "training mask in demos.robomimic.train_filter_key",
    "calib": "record more episodes, raise demos.split.calib_fraction, or name the source's calibration split "
             "(demos.robomimic.calib_filter_key, demos.lerobot.calib_split)",
    "test": "record more episodes, raise demos.split.test_fraction, or name the source's test split "
            "(demos.robomimic.test_filter_key, demos.lerobot.test_split)",
}


def validate_splits(ds: DemoDataset, file: str | Path | None = None, allow_unassigned: bool = False) -> None:
    """The three splits name only existing episodes, are pairwise disjoint, none is empty, and every episode
    is in one; raise :class:`DemoError` naming the split otherwise.

    Args:
        allow_unassigned: accept a dataset whose three splits are all empty (a source that defines none: the
            demos stage assigns them). A partial assignment is still an error.
    """
    names = [e.name for e in ds.episodes]
    present = set(names)
    for split in SPLITS:
        members = list(getattr(ds, split))
        if len(set(members)) != len(members):
            dup = sorted({n for n in members if members.count(n) > 1})
            raise DemoError(f"split '{split}' lists episodes {dup} more than once", file=file, key=split)
        unknown = [n for n in members if n not in present]
        if unknown:
            raise DemoError(f"split '{split}' lists episodes {unknown} that are not in the dataset", file=file,
                            key=split)
    for i, a in enumerate(SPLITS):
        for b in SPLITS[i + 1:]:
            both = sorted(set(getattr(ds, a)) & set(getattr(ds, b)))
            if both:
                raise DemoError(f"episodes {both} are in both split '{a}' and split '{b}'; the splits must be "
                                "disjoint", file=file, key=a)
    sizes = {split: len(getattr(ds, split)) for split in SPLITS}
    if allow_unassigned and not any(sizes.values()):
        return
    for split in SPLITS:
        if sizes[split] == 0:
            raise DemoError(f"split '{split}' is empty ({len(names)} episodes: "
                            + ", ".join(f"{k} {v}" for k, v in sizes.items())
                            + f"); every split needs at least one episode: {_EMPTY_SPLIT_FIX[split]}",
                            file=file, key=split)
    assigned = set(ds.train) | set(ds.calib) | set(ds.test)
    missing = [n for n in names if n not in assigned]
    if missing:
        raise DemoError(f"episodes {missing} are in no split (train, calib, test); every episode must be in "
                        "exactly one", file=file, key="train")


def write_demo_store(ds: DemoDataset, path: str | Path) -> Path:
    """Validate ``ds`` and write it to ``path`` atomically (temp dir, then rename)."""
    validate_dataset(ds)
    path = Path(path)
    with atomic_output(path) as tmp:
        root = zarr.open_group(str(tmp), mode="w", zarr_format=3)
        eps = root.create_group("episodes")
        for ep in ds.episodes:
            g = eps.create_group(ep.name)
            T, H, W, _ = ep.images.shape
            g.create_array("images", data=ep.images, chunks=(min(T, 16), H, W, 3))
            g.create_array("world_from_eef", data=np.asarray(ep.world_from_eef, np.float64))
            g.create_array("gripper", data=np.asarray(ep.gripper, np.float32).reshape(T, -1))
            g.create_array("actions", data=np.asarray(ep.actions, np.float32).reshape(T, -1))
            g.create_array("timestamps", data=np.asarray(ep.timestamps, np.float64))
            if ep.depth is not None:
                g.create_array("depth", data=np.asarray(ep.depth, np.float32), chunks=(min(T, 16), H, W))
        root.attrs.update(to_jsonable({
            "schema": SCHEMA,
            "schema_version": SCHEMA_VERSION,
            "episodes": [e.name for e in ds.episodes],
            "train": list(ds.train),
            "calib": list(ds.calib),
            "test": list(ds.test),
            "camera": {"name": ds.camera_name, **ds.camera.to_dict()},
            "eef_from_cam": None if ds.eef_from_cam is None else np.asarray(ds.eef_from_cam, np.float64),
            "eef_from_cam_known": ds.eef_from_cam is not None,
            "world_from_goal": None if ds.world_from_goal is None else np.asarray(ds.world_from_goal, np.float64),
            "source": ds.source,
            "conventions": conventions_dict(),
            "extra": ds.extra,
        }))
    return path


def read_demo_store(path: str | Path, load_images: bool = True) -> DemoDataset:
    """Read a demo store written by :func:`write_demo_store`.

    Args:
        path: the ``demos.zarr`` directory.
        load_images: if False, ``images`` (and ``depth``) are lazy zarr arrays instead of numpy arrays.
    """
    path = Path(path)
    if not path.exists():
        raise DemoError("demo store does not exist (run `dvc repro demos`)", file=path)
    try:
        root = zarr.open_group(str(path), mode="r")
    except Exception as exc:  # zarr raises several types for a foreign directory
        raise DemoError(f"not a zarr group: {exc}", file=path) from exc
    attrs = dict(root.attrs)
    if attrs.get("schema") != SCHEMA:
        raise DemoError(f"not a safeset demo store (schema={attrs.get('schema')!r})", file=path)
    version = attrs.get("schema_version")
    if isinstance(version, int) and version < SCHEMA_VERSION:
        raise DemoError(f"demo store schema_version {version} is older than {SCHEMA_VERSION} (version 1 had one "
                        "'heldout' split, version 2 no lens model): rerun `dvc repro demos`", file=path)
    if version != SCHEMA_VERSION:
        raise DemoError(f"demo store schema_version {version!r} is not {SCHEMA_VERSION} (written by a newer "
                        "safeset?)", file=path)
    for split in SPLITS:
        if not isinstance(attrs.get(split), list):
            raise DemoError("missing split list in the root attributes", file=path, key=split)
    for key in ("episodes", "camera", "eef_from_cam", "source", "world_from_goal"):
        if key not in attrs:
            raise DemoError("missing in the root attributes", file=path, key=key)
    episodes = []
    for name in attrs["episodes"]:
        try:
            g = root[f"episodes/{name}"]
        except KeyError:
            raise DemoError("the root attributes list the episode but its group is missing", file=path,
                            episode=name, key=f"episodes/{name}") from None
        arrays = {}
        for key in _EPISODE_ARRAYS:
            if key not in g:
                raise DemoError("missing array", file=path, episode=name, key=key)
            arr = g[key]
            arrays[key] = arr[...] if (load_images or key != "images") else arr
        depth = None
        if "depth" in g:
            depth = g["depth"][...] if load_images else g["depth"]
        episodes.append(Episode(name=name, depth=depth, **arrays))
    try:
        cam = CameraModel.from_dict(attrs["camera"], "the camera attribute")
    except ConfigError as exc:
        raise DemoError(str(exc), file=path, key="camera") from exc
    ds = DemoDataset(
        episodes=episodes,
        K=cam.K,
        image_size=cam.size,
        camera_name=attrs["camera"].get("name", ""),
        camera_model=cam.model,
        D=cam.D,
        eef_from_cam=None if attrs["eef_from_cam"] is None else np.asarray(attrs["eef_from_cam"], np.float64),
        train=list(attrs["train"]),
        calib=list(attrs["calib"]),
        test=list(attrs["test"]),
        source=dict(attrs["source"]),
        world_from_goal=None if attrs["world_from_goal"] is None else np.asarray(attrs["world_from_goal"]),
        extra=dict(attrs.get("extra", {})),
    )
    validate_splits(ds, file=path)
    return ds


def seeded_splits(names: list[str], calib_fraction: float = 1 / 6, test_fraction: float = 1 / 6,
                  seed: int = 0) -> tuple[list[str], list[str], list[str]]:
    """A seeded assignment of episodes to (train, calib, test), each in the order of ``names``.

    calib and test get ``round(fraction * n)`` episodes each, at least one; train keeps the rest
    (24 episodes at 1/6 and 1/6: 16 / 4 / 4). The same names, fractions and seed give the same splits.

    Raises:
        ConfigError: a fraction outside (0, 1) or fractions summing to 1 or more.
        DemoError: too few episodes for three non-empty splits (naming the split left empty).
    """
    for label, f in (("calib_fraction", calib_fraction), ("test_fraction", test_fraction)):
        if not 0.0 < f < 1.0:
            raise ConfigError(f"demos.split.{label} must be in (0, 1), got {f}")
    if calib_fraction + test_fraction >= 1.0:
        raise ConfigError(f"demos.split.calib_fraction + test_fraction must be < 1 (train keeps the rest), got "
                          f"{calib_fraction} + {test_fraction}")
    n = len(names)
    k_calib = max(1, int(round(calib_fraction * n)))
    k_test = max(1, int(round(test_fraction * n)))
    if n < 3:
        raise DemoError(f"split 'test' would be empty: {n} episode(s) cannot fill three disjoint non-empty splits "
                        "(train, calib, test); record at least 3 episodes", key="test")
    if k_calib + k_test >= n:
        raise DemoError(f"split 'train' would be empty: of {n} episodes calib takes {k_calib} and test {k_test}; "
                        f"{_EMPTY_SPLIT_FIX['train']}", key="train")
    order = np.random.default_rng(seed).permutation(n)
    test_idx, calib_idx = set(order[:k_test].tolist()), set(order[k_test:k_test + k_calib].tolist())
    train = [m for i, m in enumerate(names) if i not in test_idx and i not in calib_idx]
    return train, [names[i] for i in sorted(calib_idx)], [names[i] for i in sorted(test_idx)]


def assign_seeded_splits(ds: DemoDataset, calib_fraction: float = 1 / 6, test_fraction: float = 1 / 6,
                         seed: int = 0) -> DemoDataset:
    """A copy of ``ds`` (episodes shared) with :func:`seeded_splits` of its episodes, replacing any it had."""
    train, calib, test = seeded_splits([e.name for e in ds.episodes], calib_fraction, test_fraction, seed)
    return replace(ds, train=train, calib=calib, test=test)
