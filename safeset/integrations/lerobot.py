"""Put a safe set between a LeRobot policy and the robot: a policy wrapper and a robot action processor step.

Install with ``pip install 'safeset[lerobot]'`` (lerobot 0.4.4). ``import safeset`` never imports this
module; importing it imports lerobot and torch, and registers :class:`SafeSetFilterStep` with lerobot's
``ProcessorStepRegistry`` as ``"safeset_filter"`` (import it before ``RobotProcessorPipeline.from_pretrained``
of a pipeline that holds the step).

Two places to filter, for end-effector action spaces (a twist, a per-period pose delta, or an absolute eef
target):

- :class:`SafePolicy` wraps any ``PreTrainedPolicy``: ``select_action(batch)`` returns the policy's action with
  the 6 twist / delta-pose components replaced by :meth:`safeset.SafeSet.filter`'s action, one filter call per
  batch row, at the eef pose read from the observation's state vector (:class:`PoseOptions`). Other components
  (the gripper) are left as the policy gave them. Pass the policy's pre/post processors (as lerobot's
  ``predict_action`` uses them) so the pose is read from the raw state and the action filtered in physical
  units.
- :class:`SafeSetFilterStep` is a ``RobotActionProcessorStep`` for lerobot's robot action pipelines: it
  filters the action's eef keys given the observed eef pose in the transition's observation. With
  ``action_model="target_pose"`` it sits where lerobot's ``EEBoundsAndSafety`` sits (after
  ``EEReferenceAndDelta``, before ``InverseKinematicsEEToJoints``), on the absolute ``ee.x ... ee.wz`` targets.

Convention:
    The eef pose and the filtered action are in the safe set's world frame (the robot base frame), metres and
    radians (:mod:`safeset.conventions`). A policy action ``a`` maps to the filter's ``u`` by
    ``u = scale * a[indices]``, rotated from the eef frame into the world frame when ``frame="eef"`` (the
    linear and the angular part alike), and back after filtering.

Statuses are surfaced, never swallowed: every filter result is kept (``SafePolicy.last_results``,
``SafeSetFilterStep.last_result``), faults are logged as warnings on the ``safeset.integrations.lerobot``
logger, and ``on_fault`` decides what is sent when the filter reports a fault (``outside``, ``no_gradient``,
``infeasible``: the pose is off the safe set's grid or support, or no certified action exists):

- ``"recover"`` (default): the filter's own action, as :meth:`safeset.SafeSet.filter` returns it (for
  ``outside``, a bounded-speed motion back toward the grid or the support; for the others the stop action
  already), so the wrapped policy behaves exactly as the runtime filter does.
- ``"stop"``: the stop action (zero twist / zero delta / the current pose as the target) on every fault: the
  robot holds still where the safe set has no certificate and an operator takes over.
- ``"raise"``: raise :class:`SafeSetViolation` (after recording the results), for loops that must abort.

``ok``, ``intervened``, ``backoff`` (certified one step ahead) and ``recovering`` (h < 0 on the support, the
filter's action moves back in) are always sent as the filter returns them.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

try:
    import torch
    from lerobot.configs.types import PipelineFeatureType, PolicyFeature
    from lerobot.processor import ProcessorStepRegistry, RobotAction, RobotActionProcessorStep, TransitionKey
except ImportError as exc:  # pragma: no cover - the extra is missing
    raise ImportError("safeset.integrations.lerobot needs lerobot and torch: pip install 'safeset[lerobot]'") from exc

import safeset
from safeset.conventions import (
    ORIENTATION_FORMATS,
    matrix_to_quat,
    orientation_size,
    quat_to_matrix,
    so3_exp,
    so3_log,
    wxyz_to_xyzw,
)
from safeset.errors import ConfigError, SafesetInputError
from safeset.runtime import FilterResult, FilterStatus, SafeSet

logger = logging.getLogger(__name__)

FAULTS = frozenset({FilterStatus.OUTSIDE, FilterStatus.NO_GRADIENT, FilterStatus.INFEASIBLE})
OnFault = Literal["stop", "recover", "raise"]
_INTERVENTIONS = frozenset({FilterStatus.INTERVENED, FilterStatus.BACKOFF, FilterStatus.RECOVERING})


class SafeSetViolation(RuntimeError):
    """The filter reported a fault (``outside``, ``no_gradient``, ``infeasible``) and ``on_fault="raise"``.

    Attributes:
        results: the filter results of every row of the call (the faulty ones included).
        rows: the indices of the faulty rows.
    """

    def __init__(self, results: list[FilterResult], rows: list[int]) -> None:
        self.results, self.rows = results, rows
        bad = ", ".join(f"row {i}: {results[i].status} (h={results[i].h:.4g})" for i in rows)
        super().__init__(f"safe set fault, no certified action: {bad}")


# ----------------------------------------------------------------------------------------------------------
# Options


def _indices(value: Sequence[int], n: int, name: str) -> tuple[int, ...]:
    try:
        idx = tuple(int(i) for i in value)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{name} must be {n} integers, got {value!r}") from exc
    if len(idx) != n:
        raise ConfigError(f"{name} must have {n} entries, got {list(value)}")
    if any(i < 0 for i in idx):
        raise ConfigError(f"{name} must be non-negative, got {list(idx)}")
    if len(set(idx)) != n:
        raise ConfigError(f"{name} must not repeat an index, got {list(idx)}")
    return idx


def _check_orientation(fmt: str, n: int, name: str) -> None:
    if fmt not in ORIENTATION_FORMATS:
        raise ConfigError(f"orientation_format must be one of {ORIENTATION_FORMATS}, got {fmt!r}")
    want = orientation_size(fmt)
    if n != want:
        raise ConfigError(f"{name} must have {want} entries for orientation_format {fmt!r}, got {n}")


def _row6(value: float | Sequence[float] | None, name: str, *, positive: bool) -> NDArray[np.float64] | None:
    if value is None:
        return None
    try:
        row = np.broadcast_to(np.asarray(value, dtype=np.float64), (6,)).copy()
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{name} must be a number or 6 numbers, got {value!r}") from exc
    if not np.all(np.isfinite(row)) or (positive and np.any(row <= 0)) or np.any(row == 0):
        raise ConfigError(f"{name} must be finite and {'> 0' if positive else 'non-zero'}, got {row.tolist()}")
    return row


@dataclass(frozen=True, kw_only=True)
class PoseOptions:
    """Where the eef pose is in the observation's state vector (as the ``demos.lerobot`` options)."""

    state_key: str = "observation.state"
    """Observation feature holding the eef pose, a float vector [B, D] (or [D])."""
    position_indices: tuple[int, ...] = (0, 1, 2)
    """Indices into `state_key` of the eef position (x, y, z) in the robot base frame, metres."""
    orientation_indices: tuple[int, ...] = (3, 4, 5, 6)
    """Indices into `state_key` of the eef orientation, in `orientation_format`."""
    orientation_format: str = "quat_xyzw"
    """One of "quat_xyzw", "quat_wxyz" (4 indices) or "axis_angle" (3 indices, rotation vector, radians)."""

    def __post_init__(self) -> None:
        if not self.state_key:
            raise ConfigError("PoseOptions.state_key must not be empty")
        object.__setattr__(self, "position_indices", _indices(self.position_indices, 3, "position_indices"))
        n_rot = 3 if self.orientation_format == "axis_angle" else 4
        _check_orientation(self.orientation_format, len(self.orientation_indices), "orientation_indices")
        object.__setattr__(self, "orientation_indices", _indices(self.orientation_indices, n_rot,
                                                                 "orientation_indices"))
        if set(self.position_indices) & set(self.orientation_indices):
            raise ConfigError(f"position_indices {list(self.position_indices)} and orientation_indices "
                              f"{list(self.orientation_indices)} overlap")

    def check_width(self, width: int, where: str) -> None:
        """Raise ConfigError if an index is out of range for a state of ``width`` entries."""
        top = max(self.position_indices + self.orientation_indices)
        if top >= width:
            raise ConfigError(f"pose index {top} is out of range for {where} {self.state_key!r} of width {width}; "
                              f"set PoseOptions.position_indices / orientation_indices")

    def poses(self, state: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(pos [B, 3], quat_xyzw [B, 4]) from states [B, D]."""
        self.check_width(state.shape[1], "the state")
        pos = state[:, list(self.position_indices)]
        return pos, _quat_xyzw(state[:, list(self.orientation_indices)], self.orientation_format)


def _quat_xyzw(rot: NDArray[np.float64], fmt: str) -> NDArray[np.float64]:
    """Quaternions [B, 4] (x, y, z, w) from orientations [B, 3 or 4] in ``fmt``."""
    if fmt == "axis_angle":
        return matrix_to_quat(so3_exp(rot))
    return rot if fmt == "quat_xyzw" else wxyz_to_xyzw(rot)  # the filter checks the norm and raises


@dataclass(frozen=True, kw_only=True)
class ActionOptions:
    """How the policy's action maps to the filter's u, and what is sent on a fault."""

    action_model: Literal["twist", "delta_pose"] = "twist"
    """"twist": (v, omega) in m/s, rad/s applied for `dt`; "delta_pose": (dp, drotvec) per control period."""
    indices: tuple[int, ...] = (0, 1, 2, 3, 4, 5)
    """Indices into the action of the 6 components (linear x, y, z, then angular x, y, z)."""
    scale: float | tuple[float, ...] = 1.0
    """Physical units per action unit, one number or 6 (non-zero): u = scale * action[indices]."""
    frame: Literal["world", "eef"] = "world"
    """Frame of the action's components: "world" (the robot base frame) or "eef" (the current eef frame)."""
    dt: float | None = None
    """Control period (s), > 0; None: the artifact's."""
    u_max: float | tuple[float, ...] | None = None
    """Optional symmetric box |u_i| <= u_max_i on the filtered action, in the filter's (physical) units."""
    on_fault: OnFault = "recover"
    """On "outside" / "no_gradient" / "infeasible": "recover" (send the filter's action, its way back), "stop"
    (send the stop action), or "raise" (SafeSetViolation)."""
    log_interventions: bool = False
    """Also log "intervened", "backoff" and "recovering" (INFO); faults are always logged (WARNING)."""

    def __post_init__(self) -> None:
        if self.action_model not in ("twist", "delta_pose"):
            raise ConfigError(f"action_model must be 'twist' or 'delta_pose', got {self.action_model!r}")
        object.__setattr__(self, "indices", _indices(self.indices, 6, "action indices"))
        if self.frame not in ("world", "eef"):
            raise ConfigError(f"frame must be 'world' or 'eef', got {self.frame!r}")
        if self.on_fault not in ("stop", "recover", "raise"):
            raise ConfigError(f"on_fault must be 'stop', 'recover' or 'raise', got {self.on_fault!r}")
        if self.dt is not None and not (math.isfinite(self.dt) and self.dt > 0):
            raise ConfigError(f"dt must be a finite period > 0 (or None: the artifact's), got {self.dt!r}")
        _row6(self.scale, "scale", positive=False)
        _row6(self.u_max, "u_max", positive=True)

    def check_width(self, width: int, where: str) -> None:
        """Raise ConfigError if an action index is out of range for an action of ``width`` entries."""
        if max(self.indices) >= width:
            raise ConfigError(f"action index {max(self.indices)} is out of range for {where} of width {width}; "
                              f"set ActionOptions.indices")


# ----------------------------------------------------------------------------------------------------------
# The shared arithmetic: policy units <-> the filter's u, the fault policy, logging


def _filter_one(ss: SafeSet, opts: ActionOptions, pos: NDArray[np.float64], quat: NDArray[np.float64],
                a6: NDArray[np.float64],  # [6] in policy units and frame
                ) -> tuple[NDArray[np.float64], FilterResult]:
    """(the action to send [6] in policy units and frame, the filter's result)."""
    scale = _row6(opts.scale, "scale", positive=False)
    u = a6 * scale
    R = quat_to_matrix(quat) if opts.frame == "eef" else None
    if R is not None:
        u = np.concatenate([R @ u[:3], R @ u[3:]])
    box = _row6(opts.u_max, "u_max", positive=True)
    res = ss.filter(pos, quat, u, action=opts.action_model, dt=opts.dt,
                    u_min=None if box is None else -box, u_max=box)
    _log(res, pos)
    if opts.log_interventions and res.status in _INTERVENTIONS:
        logger.info("safe set %s: h=%.4g at pos %s", res.status, res.h, np.round(pos, 4).tolist())
    out = np.zeros(6) if (res.status in FAULTS and opts.on_fault == "stop") else np.asarray(res.u, dtype=np.float64)
    if R is not None:
        out = np.concatenate([R.T @ out[:3], R.T @ out[3:]])
    return out / scale, res


def _log(res: FilterResult, pos: NDArray[np.float64]) -> None:
    if res.status in FAULTS:
        logger.warning("safe set %s: h=%.4g at pos %s (no certified action)", res.status, res.h,
                       np.round(pos, 4).tolist())


# ----------------------------------------------------------------------------------------------------------
# The policy wrapper


class SafePolicy:
    """A LeRobot policy whose ``select_action`` returns the safe-set-filtered action.

    Args:
        policy: any lerobot ``PreTrainedPolicy`` (``select_action(batch)``, ``reset()``).
        safe_set: a loaded :class:`safeset.SafeSet`, or the path of an artifact to load.
        pose: where the eef pose is in the observation (:class:`PoseOptions`).
        action: how the action maps to the filter (:class:`ActionOptions`).
        preprocessor: the policy's preprocessor (``make_pre_post_processors``); when given, ``select_action``
            takes the raw observation, reads the pose from it, and runs the preprocessor itself.
        postprocessor: the policy's postprocessor (unnormalizes the action); when given, the filter sees its
            output. Without the two, the batch's state and the policy's action must be in physical units.

    Attributes:
        last_results: the filter results of the last ``select_action``, one per batch row.
        last_result: the first of them (batch size 1).
    """

    def __init__(self, policy: Any, safe_set: SafeSet | str | Path, *, pose: PoseOptions | None = None,
                 action: ActionOptions | None = None, preprocessor: Any = None, postprocessor: Any = None) -> None:
        self.policy = policy
        self.safe_set = safe_set if isinstance(safe_set, SafeSet) else safeset.load(safe_set)
        self.pose = pose or PoseOptions()
        self.action = action or ActionOptions()
        self.preprocessor, self.postprocessor = preprocessor, postprocessor
        self.last_results: list[FilterResult] = []
        # Check the indices against the policy's declared features now, not at the first control step.
        config = getattr(policy, "config", None)
        inputs = getattr(config, "input_features", None) or {}
        outputs = getattr(config, "output_features", None) or {}
        # (The pose may also come from a key the policy does not read, e.g. a vision-only policy's batch.)
        if self.pose.state_key in inputs and inputs[self.pose.state_key].shape:
            self.pose.check_width(int(inputs[self.pose.state_key].shape[-1]), "the policy's input feature")
        if "action" in outputs and outputs["action"].shape:
            self.action.check_width(int(outputs["action"].shape[-1]), "the policy's action")

    @property
    def last_result(self) -> FilterResult | None:
        return self.last_results[0] if self.last_results else None

    def reset(self) -> None:
        """Reset the policy (its action queue) and forget the last results; call at each episode start."""
        self.policy.reset()
        self.last_results = []

    def select_action(self, batch: dict[str, Any], **kwargs: Any) -> torch.Tensor:
        """The policy's next action [B, A] (or [A]) with its 6 eef components filtered, row by row."""
        if self.pose.state_key not in batch:
            raise SafesetInputError(f"the observation has no {self.pose.state_key!r} (PoseOptions.state_key) to read "
                                    f"the eef pose from; it has {sorted(batch)}")
        state = torch.as_tensor(batch[self.pose.state_key]).detach().to("cpu", torch.float64).numpy()
        if state.ndim == 1:
            state = state[None]
        if state.ndim != 2:
            raise SafesetInputError(f"{self.pose.state_key!r} must have shape [B, D] or [D], got {list(state.shape)}")
        pos, quat = self.pose.poses(state)
        policy_batch = self.preprocessor(batch) if self.preprocessor is not None else batch
        act = self.policy.select_action(policy_batch, **kwargs)
        if self.postprocessor is not None:
            act = self.postprocessor(act)
        act = torch.as_tensor(act)
        flat = act[None] if act.ndim == 1 else act
        if flat.ndim != 2 or flat.shape[0] != state.shape[0]:
            raise SafesetInputError(f"the policy's action has shape {list(act.shape)}, expected [B, A] with "
                                    f"B = {state.shape[0]} (the batch size of {self.pose.state_key!r})")
        self.action.check_width(flat.shape[1], "the policy's action")
        a = flat.detach().to("cpu", torch.float64).numpy()[:, list(self.action.indices)]
        sent, results = np.empty_like(a), []
        for b in range(a.shape[0]):
            sent[b], res = _filter_one(self.safe_set, self.action, pos[b], quat[b], a[b])
            results.append(res)
        self.last_results = results
        faults = [i for i, r in enumerate(results) if r.status in FAULTS]
        if faults and self.action.on_fault == "raise":
            raise SafeSetViolation(results, faults)
        out = flat.clone()
        out[:, list(self.action.indices)] = torch.as_tensor(sent, dtype=out.dtype, device=out.device)
        return out[0] if act.ndim == 1 else out


# ----------------------------------------------------------------------------------------------------------
# The robot action processor step

_POSE_KEYS = ("ee.x", "ee.y", "ee.z", "ee.wx", "ee.wy", "ee.wz")


@ProcessorStepRegistry.register("safeset_filter")
@dataclass
class SafeSetFilterStep(RobotActionProcessorStep):
    """Filter a RobotAction's eef keys with a safe set, given the observed eef pose.

    ``action_model``:
        - "target_pose" (default): ``action_keys`` are the absolute eef target (x, y, z in m, then the rotation
          vector wx, wy, wz), as ``EEReferenceAndDelta`` writes them: filtered as the delta from the observed
          pose (``delta_pose``: the target is reached within one control period) and written back as a target.
          Put the step where ``EEBoundsAndSafety`` sits, before ``InverseKinematicsEEToJoints``.
        - "twist" / "delta_pose": ``action_keys`` are the 6 components of a twist or a per-period pose delta
          (``scale`` and ``frame`` as in :class:`ActionOptions`).

    The observed pose is read from the transition's observation: ``position_keys`` (3 scalars) and
    ``orientation_keys`` (3 or 4 scalars in ``orientation_format``; lerobot's FK steps write ``ee.wx ... ee.wz``,
    a rotation vector). Other action keys (``ee.gripper_*``, ...) pass through. The last result is kept in
    ``last_result``; ``on_fault`` as in :class:`ActionOptions` ("stop" sends the observed pose as the target).
    Import this module before ``RobotProcessorPipeline.from_pretrained`` so that the name "safeset_filter"
    resolves.
    """

    artifact: str = "safeset.zarr.zip"
    """Path of the safe-set artifact."""
    action_model: str = "target_pose"
    """"target_pose", "twist" or "delta_pose" (see the class docstring)."""
    action_keys: list[str] = field(default_factory=lambda: list(_POSE_KEYS))
    """The 6 action keys filtered (linear x, y, z, then angular x, y, z)."""
    position_keys: list[str] = field(default_factory=lambda: ["ee.x", "ee.y", "ee.z"])
    """Observation keys of the observed eef position (m, robot base frame)."""
    orientation_keys: list[str] = field(default_factory=lambda: ["ee.wx", "ee.wy", "ee.wz"])
    """Observation keys of the observed eef orientation, in `orientation_format`."""
    orientation_format: str = "axis_angle"
    """"axis_angle" (3 keys, lerobot's ee.wx/wy/wz), "quat_xyzw" or "quat_wxyz" (4 keys)."""
    dt: float | None = None
    """Control period (s); None: the artifact's."""
    scale: float | list[float] = 1.0
    """For "twist" / "delta_pose": physical units per action unit (1 for "target_pose")."""
    frame: str = "world"
    """For "twist" / "delta_pose": "world" or "eef" ("world" for "target_pose")."""
    u_max: float | list[float] | None = None
    """Optional symmetric box on the filtered twist / delta, physical units."""
    on_fault: str = "recover"
    """"stop", "recover" or "raise" (see :class:`ActionOptions`)."""
    backend: str = "auto"
    """The runtime backend: "auto", "numpy" or "numba"."""

    last_result: FilterResult | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.action_model not in ("target_pose", "twist", "delta_pose"):
            raise ConfigError(f"SafeSetFilterStep.action_model must be 'target_pose', 'twist' or 'delta_pose', "
                              f"got {self.action_model!r}")
        if self.action_model == "target_pose" and (self.scale != 1.0 or self.frame != "world"):
            raise ConfigError("SafeSetFilterStep: scale and frame apply to 'twist' / 'delta_pose' only; "
                              f"got scale={self.scale!r}, frame={self.frame!r} with action_model='target_pose'")
        for name, n in (("action_keys", 6), ("position_keys", 3)):
            keys = list(getattr(self, name))
            if len(keys) != n or len(set(keys)) != n or not all(isinstance(k, str) and k for k in keys):
                raise ConfigError(f"SafeSetFilterStep.{name} must be {n} distinct non-empty keys, got {keys}")
        _check_orientation(self.orientation_format, len(self.orientation_keys), "SafeSetFilterStep.orientation_keys")
        self._opts = ActionOptions(
            action_model="delta_pose" if self.action_model == "target_pose" else self.action_model,  # type: ignore[arg-type]
            scale=tuple(self.scale) if isinstance(self.scale, Sequence) else self.scale,
            frame=self.frame, dt=self.dt,  # type: ignore[arg-type]
            u_max=tuple(self.u_max) if isinstance(self.u_max, Sequence) else self.u_max,
            on_fault=self.on_fault)  # type: ignore[arg-type]
        self.safe_set = safeset.load(self.artifact, backend=self.backend)  # type: ignore[arg-type]

    def _observed_pose(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        obs = self.transition.get(TransitionKey.OBSERVATION)
        if not isinstance(obs, dict):
            raise SafesetInputError("SafeSetFilterStep needs the observation (the observed eef pose) in the "
                                    "transition; call the pipeline with (action, observation)")
        keys = list(self.position_keys) + list(self.orientation_keys)
        missing = [k for k in keys if k not in obs]
        if missing:
            raise SafesetInputError(f"SafeSetFilterStep: the observation has no {missing} (position_keys / "
                                    f"orientation_keys); it has {sorted(obs)}")
        v = np.array([float(obs[k]) for k in keys], dtype=np.float64)
        return v[:3], _quat_xyzw(v[None, 3:], self.orientation_format)[0]

    def action(self, action: RobotAction) -> RobotAction:
        missing = [k for k in self.action_keys if k not in action]
        if missing:
            raise SafesetInputError(f"SafeSetFilterStep: the action has no {missing} (action_keys); it has "
                                    f"{sorted(action)}")
        pos, quat = self._observed_pose()
        a = np.array([float(action[k]) for k in self.action_keys], dtype=np.float64)
        if self.action_model == "target_pose":
            R = quat_to_matrix(quat)
            a = np.concatenate([a[:3] - pos, so3_log(so3_exp(a[3:]) @ R.T)])
        sent, res = _filter_one(self.safe_set, self._opts, pos, quat, a)
        self.last_result = res
        if res.status in FAULTS and self.on_fault == "raise":
            raise SafeSetViolation([res], [0])
        if self.action_model == "target_pose":
            sent = np.concatenate([pos + sent[:3], so3_log(so3_exp(sent[3:]) @ quat_to_matrix(quat))])
        for k, value in zip(self.action_keys, sent, strict=True):
            action[k] = float(value)
        return action

    def reset(self) -> None:
        self.last_result = None

    def get_config(self) -> dict[str, Any]:
        return {"artifact": str(self.artifact), "action_model": self.action_model,
                "action_keys": list(self.action_keys), "position_keys": list(self.position_keys),
                "orientation_keys": list(self.orientation_keys), "orientation_format": self.orientation_format,
                "dt": self.dt, "scale": list(self.scale) if isinstance(self.scale, Sequence) else self.scale,
                "frame": self.frame, "u_max": list(self.u_max) if isinstance(self.u_max, Sequence) else self.u_max,
                "on_fault": self.on_fault, "backend": self.backend}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features  # the same keys, filtered values


__all__ = ["FAULTS", "ActionOptions", "PoseOptions", "SafePolicy", "SafeSetFilterStep", "SafeSetViolation"]
