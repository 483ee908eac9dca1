"""Stage `policy`: train the embedded default's visuomotor BC policy, or point at a given checkpoint.

With `checkpoint` none (`inputs/none`, the embedded default) it trains a small behaviour-cloning policy on the
`train` split (validation loss and action RMSE on the `calib` split; `test` stays unseen) (ResNet-18 + GroupNorm + spatial softmax, MLP head on image feature + eef state,
predicting the demos' eef velocity actions) and writes it to `artifacts/policy/model/`
(`config.json`, `model.safetensors`). With a checkpoint it checks that its encoder loads and records
it instead. Either way `artifacts/policy/model/encoder.json` names the encoder the `embed` stage
freezes (kind, path, options, weights hash), and `model/runner.json` how the evaluate stage runs the
certified policy: the trained BC policy, a LeRobot checkpoint through lerobot (its observation.state laid
out by `state_layout`), or none (other formats are certified through their encoder only). Also writes
`metrics.json` and the loss curves `loss_train.csv`, `loss_val.csv`.
"""

from __future__ import annotations

import csv
import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.encoders import KINDS, EncoderOptions, EncoderSpec
from pipeline.io import atomic_folder, write_json
from pipeline.lerobot_train import LeRobotPolicyOptions
from pipeline.policy import BCModelConfig, BCTrainConfig
from pipeline.state_layout import StateLayout
from safeset.errors import ConfigError
from stages.common import NO_INPUT, main, outside_input

log = logging.getLogger("safeset.policy")

RUNNER_FILE = "runner.json"  # model/runner.json: how evaluate runs the certified policy (bc, lerobot, or none)


@dataclass
class PolicyConfig:
    """Train the BC policy (or record a given checkpoint) into `artifacts/policy/`."""

    demos: Path = Path("artifacts/demos.zarr")
    """The demo store."""
    out_dir: Path = Path("artifacts/policy")
    """Where model/ (checkpoint + encoder.json), metrics.json and the loss curves go."""
    kind: Literal["bc", "diffusion", "act"] = "bc"
    """What to train when there is no `checkpoint`: the small BC policy (`model`, `train`), or a LeRobot
    Diffusion Policy / ACT with lerobot's own classes, processors and optimizers (`lerobot`)."""
    checkpoint: str = str(NO_INPUT)
    """A trained policy to use instead of training one (file or folder); `inputs/none` (or empty): train the
    `kind` policy. dvc.yaml hashes the file or folder it names."""
    checkpoint_kind: Literal["lerobot", "diffusion_policy", "robomimic", "torchvision", "torchscript",
                             "policy"] = "lerobot"
    """Format of `checkpoint` (see pipeline/encoders/formats.py)."""
    checkpoint_options: EncoderOptions = field(default_factory=EncoderOptions)
    """How to read `checkpoint`'s encoder: camera, pickle opt-in, EMA, preprocessing overrides."""
    state_layout: StateLayout = field(default_factory=StateLayout)
    """A LeRobot `checkpoint`: where the eef pose and gripper go in its `observation.state` (the layout of the
    dataset it was trained on, as in `demos.lerobot`), so that evaluate can run it."""
    lerobot: LeRobotPolicyOptions = field(default_factory=LeRobotPolicyOptions)
    """Architecture and optimisation of a trained LeRobot policy (`kind` diffusion or act)."""
    model: BCModelConfig = field(default_factory=BCModelConfig)
    """Architecture of the trained BC policy."""
    train: BCTrainConfig = field(default_factory=BCTrainConfig)
    """Optimisation of the trained BC policy."""

    def __post_init__(self) -> None:
        self.demos, self.out_dir = Path(self.demos), Path(self.out_dir)
        if self.kind not in ("bc", "diffusion", "act"):
            raise ConfigError(f"policy.kind must be one of bc, diffusion, act, got {self.kind!r}")
        if self.checkpoint_kind not in KINDS:
            raise ConfigError(f"policy.checkpoint_kind must be one of {list(KINDS)}, got {self.checkpoint_kind!r}")


def run(cfg: PolicyConfig) -> Path:
    """Train (or record) the policy; returns the output folder `out_dir` (the checkpoint is `out_dir/model`).

    The whole folder is written at once (:func:`pipeline.io.atomic_folder`): a failed run keeps the old one.
    """
    t0 = time.perf_counter()
    if outside_input(cfg.checkpoint) is not None and Path(cfg.checkpoint).resolve().is_relative_to(cfg.out_dir.resolve()):
        raise ConfigError(f"policy.checkpoint {cfg.checkpoint!r} lies inside policy.out_dir {str(cfg.out_dir)!r}, "
                          "which the stage replaces: move the checkpoint or choose another out_dir")
    history: list[dict] = []
    with atomic_folder(cfg.out_dir) as tmp:
        model = tmp / "model"
        model.mkdir()
        if outside_input(cfg.checkpoint) is not None:
            metrics = _record_checkpoint(cfg, model)
        elif cfg.kind != "bc":
            metrics, history = _train_lerobot(cfg, model, cfg.out_dir / "model", tmp / "lerobot_datasets")
        else:
            metrics, history = _train(cfg, model, cfg.out_dir / "model")
        _write_curves(tmp, history)
        metrics["wall_time_s"] = round(time.perf_counter() - t0, 2)
        metrics["cpu_count"] = os.cpu_count()
        metrics["load_average_1min"] = round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None
        write_json(tmp / "metrics.json", metrics)
    return cfg.out_dir


def _record_checkpoint(cfg: PolicyConfig, model_dir: Path) -> dict:

    from pipeline.encoders import load_encoders

    spec = EncoderSpec(kind=cfg.checkpoint_kind, path=cfg.checkpoint, **asdict(cfg.checkpoint_options))
    encoders = load_encoders(spec)  # fails early, naming the file, if the checkpoint does not load
    info = {"spec": spec.to_dict(), "weights_hash": encoders[0].weights_hash,
            "cameras": [e.spec.camera for e in encoders if e.spec], "trained_here": False}
    write_json(model_dir / "encoder.json", info)
    runner: dict = {"kind": None}
    if spec.kind == "lerobot":
        from pipeline.lerobot_policy import LeRobotPolicy

        # Fails now, naming the feature, if evaluate could not run it (files, cameras, state entries); the
        # weights and the preprocessor have just loaded as the encoder.
        LeRobotPolicy.check(cfg.checkpoint, cfg.state_layout, spec.camera)
        runner = {"kind": "lerobot", "path": cfg.checkpoint, "camera": spec.camera,
                  "flip_vertical": spec.flip_vertical, "state_layout": asdict(cfg.state_layout)}
    else:
        log.warning("a %s checkpoint is certified through its encoder, but evaluate cannot run it (it runs the "
                    "BC policy and LeRobot policies): give evaluate the policy to run (stages.evaluate.run(policy=))",
                    spec.kind)
    write_json(model_dir / RUNNER_FILE, runner)
    log.info("using %s checkpoint %s (encoder %s, %d-d feature)", spec.kind, spec.path, encoders[0].encoder_id,
             encoders[0].dim)
    return {"trained": False, "checkpoint": cfg.checkpoint, "checkpoint_kind": spec.kind,
            "encoder_id": encoders[0].encoder_id, "feature_dim": encoders[0].dim}


def _train(cfg: PolicyConfig, model_dir: Path, final_dir: Path) -> tuple[dict, list[dict]]:
    """Train into ``model_dir``; ``final_dir`` is where it ends up (the encoder pointer names it)."""
    from pipeline.demo_store import read_demo_store
    from pipeline.io import hash_path
    from pipeline.policy import frames_of, train_bc

    ds = read_demo_store(cfg.demos)
    if ds.episodes[0].actions.shape[1] != 7:
        log.warning("actions have %d dims, not the synthetic demos' 7 (v, omega, gripper): the policy predicts "
                    "them as recorded", ds.episodes[0].actions.shape[1])
    train = frames_of(ds, ds.train, cfg.model.state)
    val = frames_of(ds, ds.calib, cfg.model.state)
    log.info("training the BC policy on %d frames (%d train episodes), validating on %d frames (%d calib "
             "episodes); torch threads %s", len(train), len(ds.train), len(val), len(ds.calib),
             cfg.train.threads or "default")
    t0 = time.perf_counter()
    info = {"demos_hash": hash_path(cfg.demos / "zarr.json") if (cfg.demos / "zarr.json").exists() else "",
            "source": ds.source, "train_episodes": ds.train, "calib_episodes": ds.calib,
            "action_space": ds.extra.get("synthetic", {}).get("action_space", "as recorded")}
    policy, history = train_bc(train, val, cfg.model, cfg.train, dataset_info=info)
    train_time = time.perf_counter() - t0
    policy.save(model_dir)
    spec = EncoderSpec(kind="policy", path=str(final_dir))
    write_json(model_dir / "encoder.json", {"spec": spec.to_dict(), "weights_hash": hash_path(model_dir / "model.safetensors"),
                                            "cameras": [""], "trained_here": True})
    write_json(model_dir / RUNNER_FILE, {"kind": "bc"})
    last = history[-1] if history else {}
    e2e = [r for r in history if r["phase"] == "end_to_end"]
    # Per-dimension error on the calib frames, in the actions' own units.
    pred = policy.act_batch(val.images, _poses(ds, ds.calib), _grippers(ds, ds.calib))
    calib_rmse = np.sqrt(np.mean((pred - val.actions) ** 2, axis=0)).round(5).tolist()
    metrics = {
        "trained": True, "train_episodes": len(ds.train), "calib_episodes": len(ds.calib),
        "train_frames": len(train), "calib_frames": len(val),
        "steps": cfg.train.steps, "head_steps": cfg.train.head_steps,
        "final_train_loss": last.get("train_loss"), "final_val_loss": last.get("val_loss"),
        "end_to_end_val_loss": e2e[-1]["val_loss"] if e2e else None,
        "calib_action_rmse": calib_rmse,
        "train_time_s": round(train_time, 2),
        "feature_dim": cfg.model.feature_dim,
    }
    log.info("trained in %.1f s: train loss %s, calib loss %s", train_time, metrics["final_train_loss"],
             metrics["final_val_loss"])
    return metrics, history


def _train_lerobot(cfg: PolicyConfig, model_dir: Path, final_dir: Path, work_dir: Path) -> tuple[dict, list[dict]]:
    """Train a LeRobot policy of ``cfg.kind`` into ``model_dir`` (it ends up in ``final_dir``)."""
    from pipeline.demo_store import read_demo_store
    from pipeline.io import hash_path
    from pipeline.lerobot_train import state_layout, train_lerobot

    ds = read_demo_store(cfg.demos)
    metrics, history = train_lerobot(
        cfg.kind, ds, model_dir, work_dir, cfg.lerobot,
        on_log=lambda r: log.info("step %d: train loss %.4f, calib loss %.4f", r["step"], r["train_loss"], r["val_loss"]))
    spec = EncoderSpec(kind="lerobot", path=str(final_dir))
    write_json(model_dir / "encoder.json", {"spec": spec.to_dict(), "weights_hash": hash_path(model_dir / "model.safetensors"),
                                            "cameras": ["observation.images.wrist"], "trained_here": True})
    n_grip = ds.episode(ds.train[0]).gripper.reshape(ds.episode(ds.train[0]).length, -1).shape[1]
    write_json(model_dir / RUNNER_FILE, {"kind": "lerobot", "path": str(final_dir), "camera": "",
                                         "flip_vertical": False, "state_layout": asdict(state_layout(n_grip))})
    log.info("trained a LeRobot %s policy in %.1f s (%.2f steps/s): train loss %s, calib loss %s", cfg.kind,
             metrics["train_time_s"], metrics["steps_per_s"], metrics["final_train_loss"], metrics["final_val_loss"])
    return metrics, history


def _poses(ds, names: list[str]) -> np.ndarray:
    return np.concatenate([np.asarray(ds.episode(n).world_from_eef) for n in names])


def _grippers(ds, names: list[str]) -> np.ndarray:
    return np.concatenate([np.asarray(ds.episode(n).gripper) for n in names])


def _write_curves(out_dir: Path, history: list[dict]) -> None:
    for name, key in (("loss_train.csv", "train_loss"), ("loss_val.csv", "val_loss")):
        with open(out_dir / name, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["step", key, "phase"])
            for row in history:
                if row[key] is not None:
                    w.writerow([row["step"], row[key], row["phase"]])


if __name__ == "__main__":
    main(run, PolicyConfig, "policy", __doc__.splitlines()[0])
