"""Stage `demos`: read demonstrations from a source into the canonical demo store.

Sources: `synthetic` (the embedded default), `robomimic` (HDF5), `lerobot` (dataset folder, v2.1 or
v3.0), `mcap` (ROS 2). Writes `artifacts/demos.zarr`, `artifacts/demos/metrics.json`, a preview
plot, and `artifacts/demos/scene/` (calibration; for the synthetic source also the ground truth: scene
meshes, object poses, K, eef_from_cam).

The camera's lens model (pinhole, OpenCV radial-tangential, fisheye: `safeset.camera`) comes from
`demos.camera.model` / `D` when set, else from the source (an MCAP file's CameraInfo), else a pinhole; images
are stored as recorded, and the metrics and the log say which model the store holds.

A camera-robot time offset (`demos.time_offset_s`, which the sfm stage measures and names) is applied here: the
robot-side streams are resampled at the frames' times plus the offset (`pipeline.timing`).

Every episode goes to exactly one of three disjoint, non-empty splits (DESIGN.md correction 9): `train`,
`calib`, `test`. Sources with their own split keys (robomimic masks, LeRobot `info.json` splits) keep them
(see `demos.robomimic.*_filter_key`, `demos.lerobot.*_split`); the others (synthetic, MCAP) get a seeded
assignment with the fractions of `demos.split`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal, get_args

import numpy as np

from pipeline.demo_store import SPLITS, DemoDataset, DemoError, seeded_splits, write_demo_store
from pipeline.io import atomic_output, write_json
from pipeline.sources.common import CameraConfig
from pipeline.sources.lerobot import LerobotConfig
from pipeline.sources.mcap import McapConfig
from pipeline.sources.robomimic import RobomimicConfig
from pipeline.sources.synthetic import SyntheticConfig
from pipeline.timing import resample_robot_streams
from safeset.errors import ConfigError
from stages.common import NO_INPUT, main, outside_input

log = logging.getLogger("safeset.demos")

Source = Literal["synthetic", "robomimic", "lerobot", "mcap"]
SplitMethod = Literal["auto", "source", "seeded"]
SOURCES: tuple[str, ...] = get_args(Source)
SPLIT_METHODS: tuple[str, ...] = get_args(SplitMethod)


@dataclass
class SplitConfig:
    """How episodes are assigned to the train, calib and test splits."""

    method: SplitMethod = "auto"
    """`source`: the source's own split keys (robomimic masks, LeRobot splits), an error when it has none;
    `seeded`: a seeded draw with the fractions below, ignoring any source split; `auto`: the source's keys
    when it has them, else the seeded draw (the synthetic and MCAP sources never have them)."""
    calib_fraction: float = 1 / 6
    """Seeded draw: fraction of the episodes for calib (RECOG anchor, tau, monitor thresholds); at least one."""
    test_fraction: float = 1 / 6
    """Seeded draw: fraction of the episodes for test (every reported coverage number); at least one."""
    seed: int = 0
    """Seed of the draw."""

    def __post_init__(self) -> None:
        if self.method not in SPLIT_METHODS:
            raise ConfigError(f"demos.split.method must be one of {list(SPLIT_METHODS)}, got {self.method!r}")
        for name in ("calib_fraction", "test_fraction"):
            if not 0.0 < getattr(self, name) < 1.0:
                raise ConfigError(f"demos.split.{name} must be in (0, 1), got {getattr(self, name)}")
        if self.calib_fraction + self.test_fraction >= 1.0:
            raise ConfigError(f"demos.split.calib_fraction + test_fraction must be < 1 (train keeps the rest), got "
                              f"{self.calib_fraction} + {self.test_fraction}")


@dataclass
class DemosConfig:
    """Read demonstrations into `artifacts/demos.zarr`."""

    source: Source = "synthetic"
    """Where the demos come from: the embedded synthetic tabletop, a robomimic HDF5 file, a LeRobot dataset
    folder, or a ROS 2 MCAP file (or folder of them, one episode each)."""
    path: str = str(NO_INPUT)
    """The source file or folder; unused for `synthetic`, whose default is the placeholder `inputs/none`
    (dvc.yaml hashes the file or folder it names)."""
    split: SplitConfig = field(default_factory=SplitConfig)
    """Assignment of the episodes to the train, calib and test splits."""
    out: Path = Path("artifacts/demos.zarr")
    """The demo store to write."""
    report_dir: Path = Path("artifacts/demos")
    """Where metrics.json, the preview plot and scene/ (calibration, synthetic ground truth) go."""
    camera: CameraConfig = field(default_factory=CameraConfig)
    """Camera calibration (intrinsics, lens model, mount) for sources that store none, or overriding theirs."""
    time_offset_s: float = 0.0
    """Camera-robot time offset (s): > 0 when the robot stream lags the images. The robot-side streams (eef pose,
    gripper, actions) are resampled at each frame's time + this (`pipeline.timing`), and frames without a robot
    record there are dropped. The sfm stage measures it when it maps incrementally and names the value to set."""
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)
    """Options of the `synthetic` source."""
    robomimic: RobomimicConfig = field(default_factory=RobomimicConfig)
    """Options of the `robomimic` source."""
    lerobot: LerobotConfig = field(default_factory=LerobotConfig)
    """Options of the `lerobot` source."""
    mcap: McapConfig = field(default_factory=McapConfig)
    """Options of the `mcap` source."""

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ConfigError(f"demos.source must be one of {list(SOURCES)}, got {self.source!r}")
        if self.source != "synthetic" and outside_input(self.path) is None:
            raise ConfigError(f"demos.path must name the {self.source} file or folder")
        if not np.isfinite(self.time_offset_s):
            raise ConfigError(f"demos.time_offset_s must be a finite number of seconds, got {self.time_offset_s}")
        self.out, self.report_dir = Path(self.out), Path(self.report_dir)


def read_source(cfg: DemosConfig) -> DemoDataset:
    """Read the configured source into a validated :class:`DemoDataset`, with the source's own splits when it
    has them (else all three empty: see :func:`assign_splits`)."""
    if cfg.source == "synthetic":
        from pipeline.sources.synthetic import make_synthetic

        ds = make_synthetic(cfg.synthetic)
        digest = hashlib.sha256(json.dumps(asdict(cfg.synthetic), sort_keys=True, default=str).encode())
        ds.source = {"kind": "synthetic", "path": "", "content_hash": digest.hexdigest()}
        return ds
    path = Path(cfg.path)
    if not path.exists():
        raise DemoError("does not exist", file=path)
    if cfg.source == "robomimic":
        from pipeline.sources.robomimic import read_robomimic

        return read_robomimic(path, cfg.robomimic, cfg.camera)
    if cfg.source == "lerobot":
        from pipeline.sources.lerobot import read_lerobot

        return read_lerobot(path, cfg.lerobot, cfg.camera)
    from pipeline.sources.mcap import read_mcap

    return read_mcap(path, cfg.mcap, cfg.camera)


def assign_splits(ds: DemoDataset, cfg: SplitConfig, source: str) -> DemoDataset:
    """Apply ``cfg.method``: keep the source's splits or draw seeded ones; records how in ``ds.extra["split"]``.

    Raises:
        DemoError: `source` asked for but the source defines no split; too few episodes for three splits.
    """
    has_source_split = bool(ds.train or ds.calib or ds.test)
    if cfg.method == "source" and not has_source_split:
        raise DemoError(f"demos.split.method is 'source' but the {source} source defines no calib or test split "
                        "(robomimic: demos.robomimic.calib_filter_key / test_filter_key; LeRobot: "
                        "demos.lerobot.calib_split / test_split); set demos.split.method to 'seeded' or 'auto'",
                        file=ds.source.get("path") or None, key="split")
    if has_source_split and cfg.method != "seeded":
        info = {"method": "source", **ds.extra.get(source, {}).get("split_keys", {})}
    else:
        if has_source_split:
            log.info("demos.split.method is 'seeded': ignoring the %s source's own splits", source)
        ds.train, ds.calib, ds.test = seeded_splits([e.name for e in ds.episodes], cfg.calib_fraction,
                                                    cfg.test_fraction, cfg.seed)
        info = {"method": "seeded", "calib_fraction": cfg.calib_fraction, "test_fraction": cfg.test_fraction,
                "seed": cfg.seed}
    ds.extra = {**ds.extra, "split": info}
    return ds


def run(cfg: DemosConfig) -> Path:
    """Read the source, assign the train / calib / test splits, write the demo store, metrics and preview."""
    t0 = time.perf_counter()
    ds = assign_splits(read_source(cfg), cfg.split, cfg.source)
    if cfg.time_offset_s != 0.0:
        before = sum(e.length for e in ds.episodes)
        ds.episodes = [resample_robot_streams(e, cfg.time_offset_s) for e in ds.episodes]
        ds.extra = {**ds.extra, "time_offset_s": cfg.time_offset_s}
        log.info("robot streams resampled %+.1f ms from the frames' times (demos.time_offset_s): %d of %d frames "
                 "keep a robot record", 1000 * cfg.time_offset_s, sum(e.length for e in ds.episodes), before)
    write_demo_store(ds, cfg.out)
    cfg.report_dir.mkdir(parents=True, exist_ok=True)
    _write_scene(ds, cfg.report_dir / "scene")
    _write_preview(ds, cfg.report_dir / "preview.png")
    lengths = [e.length for e in ds.episodes]
    metrics = {
        "source": cfg.source,
        "episodes": len(ds.episodes),
        "split_method": ds.extra["split"]["method"],
        **{f"{split}_episodes": len(ds.split(split)) for split in SPLITS},
        **{f"{split}_frames": int(sum(ds.episode(n).length for n in ds.split(split))) for split in SPLITS},
        "frames": int(sum(lengths)),
        "frames_per_episode_min": int(min(lengths)),
        "frames_per_episode_max": int(max(lengths)),
        "image_width": ds.image_size[0],
        "image_height": ds.image_size[1],
        "camera_model": ds.camera_model,
        "camera_distorts": not ds.camera.is_pinhole,
        "eef_from_cam_known": ds.eef_from_cam is not None,
        "time_offset_s": cfg.time_offset_s,
        "wall_time_s": round(time.perf_counter() - t0, 2),
    }
    write_json(cfg.report_dir / "metrics.json", metrics)
    log.info("wrote %d episodes (%d frames) from %s; splits (%s) train %d, calib %d, test %d; camera %s%s",
             metrics["episodes"], metrics["frames"], cfg.source, metrics["split_method"], metrics["train_episodes"],
             metrics["calib_episodes"], metrics["test_episodes"], ds.camera_model,
             f" D={list(ds.D)}" if ds.D else "")
    return cfg.out


def _write_scene(ds: DemoDataset, directory: Path) -> None:
    """``scene.json`` with the calibration, and for the synthetic source the ground truth later checks use:
    scene meshes (PLY), object poses, the scene config."""
    info = {
        "source": ds.source,
        "K": ds.K,
        "image_size": list(ds.image_size),
        "camera": ds.camera.to_dict(),
        "eef_from_cam": ds.eef_from_cam,
        "world_from_goal": ds.world_from_goal,
        "synthetic": ds.source["kind"] == "synthetic",
    }
    with atomic_output(directory) as tmp:
        tmp.mkdir()
        if info["synthetic"]:
            from pipeline.synthetic import SceneConfig, TabletopScene

            scene = TabletopScene(SceneConfig.from_dict(ds.extra["synthetic"]["scene"]))
            scene.export(tmp)
            info["scene"] = scene.cfg.to_dict()
            info["gripper_in_view"] = ds.extra["synthetic"]["gripper_in_view"]
            info["objects"] = {f"box_{i}": {"world_from_box": T, "size": size, "color": color, "label": label}
                               for i, (T, size, color, label) in enumerate(scene.boxes)}
        write_json(tmp / "scene.json", info)


def _write_preview(ds: DemoDataset, path: Path, n_frames: int = 6, n_episodes: int = 4) -> None:
    """A grid of frames: rows are episodes, columns evenly spaced frames."""
    from PIL import Image

    rows = []
    for ep in ds.episodes[:n_episodes]:
        idx = np.linspace(0, ep.length - 1, n_frames).round().astype(int)
        rows.append(np.concatenate([np.asarray(ep.images[i]) for i in idx], axis=1))
    with atomic_output(path) as tmp:
        Image.fromarray(np.concatenate(rows, axis=0)).save(tmp, format="PNG")


if __name__ == "__main__":
    main(run, DemosConfig, "demos", __doc__.splitlines()[0])
