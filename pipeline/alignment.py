"""The sfm stage's artifact ``artifacts/sfm/alignment.json``, and the one camera-mount rule.

:class:`Alignment` is the Sim(3) ``robot_from_sfm`` that brought the SfM model into the robot frame, its
errors, the mode that ran and why, and the ``eef_from_cam`` every later stage must use. It owns its JSON
schema (``schema`` / ``schema_version`` keys), :meth:`Alignment.save` (atomic) and :meth:`Alignment.load`.

:func:`resolve_eef_from_cam` is the camera-mount rule the splat, embed and score stages share: the
alignment's ``eef_from_cam`` when the sfm stage wrote one, else the demo store's, else an error saying to run
the sfm stage.

Files written before the schema was versioned (no ``schema`` key, the same keys otherwise) still load.

Convention: ``a_from_b`` 4x4 poses, OpenCV camera axes (:mod:`safeset.conventions`); ``robot_from_sfm`` maps
SfM coordinates ``x`` to ``scale * rotation @ x + translation``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from pipeline.io import write_json
from pipeline.sim3 import Sim3
from safeset.conventions import is_rigid
from safeset.errors import MissingInputError, SafesetInputError

SCHEMA = "safeset.alignment"
SCHEMA_VERSION = 1
FILE_NAME = "alignment.json"
CONVENTION = ("robot_from_sfm maps SfM coordinates x to scale * rotation @ x + translation (4x4 [[s R, t], [0, 1]]); "
              "the model in model/ is already in the robot frame")
# The demo store accepts a mount this close to rigid (pipeline.demo_store); the same tolerance here.
RIGID_ATOL = 1e-5

SfmMode = Literal["incremental", "known_poses"]
"""The reconstruction that ran: incremental mapping + Sim(3), or triangulation at the robot-frame poses."""
MountSource = Literal["sfm", "dataset"]
"""Where the ``eef_from_cam`` in use came from: the sfm stage's alignment, or the demo store."""

_REQUIRED = ("mode", "mode_reason", "scale", "rotation", "translation", "inliers", "registered_images", "images",
             "camera_center_rmse_m", "rotation_error_deg", "eef_from_cam", "eef_from_cam_estimated")
_OPTIONAL = ("eef_from_cam_given", "hand_eye", "known_pose_attempt", "calibration_check", "ground_truth")


class AlignmentError(SafesetInputError):
    """A bad alignment file: the message names the file and the key."""

    def __init__(self, message: str, *, file: str | Path, key: str | None = None) -> None:
        where = f"file '{file}'" + (f", key '{key}'" if key is not None else "")
        super().__init__(f"{where}: {message}")
        self.file, self.key = Path(file), key


def check_mount(T: Any, *, file: str | Path, key: str = "eef_from_cam") -> np.ndarray:
    """``T`` as a float64 [4, 4] rigid transform, or :class:`AlignmentError` naming ``file`` and ``key``."""
    try:
        T = np.asarray(T, np.float64)
    except (TypeError, ValueError) as exc:
        raise AlignmentError(f"must be a 4x4 matrix of numbers ({exc})", file=file, key=key) from None
    if T.shape != (4, 4):
        raise AlignmentError(f"must be 4x4, got shape {T.shape}", file=file, key=key)
    if not np.all(np.isfinite(T)):
        raise AlignmentError("has non-finite entries", file=file, key=key)
    if not is_rigid(T, atol=RIGID_ATOL):
        raise AlignmentError("is not a rigid transform (orthonormal right-handed rotation, last row 0 0 0 1)",
                             file=file, key=key)
    return T


@dataclass(kw_only=True)
class Alignment:
    """The sfm stage's alignment of its model to the robot frame (``alignment.json``)."""

    mode: SfmMode
    """The reconstruction that ran."""
    mode_reason: str
    """Why that mode ran (``auto``'s decision, or the mode requested)."""
    robot_from_sfm: Sim3
    """SfM frame -> robot base frame (identity for ``known_poses``)."""
    inliers: int
    """Registered cameras within the Sim(3)'s RANSAC threshold."""
    registered_images: int
    """Images registered (incremental) or observing enough points (known poses)."""
    images: int
    """Images reconstructed from."""
    camera_center_rmse_m: float
    """Camera-centre RMSE after alignment, over the inliers (m)."""
    rotation_error_deg: float
    """Mean camera rotation error after alignment, over the inliers."""
    eef_from_cam: np.ndarray  # [4, 4]
    """The camera mount every later stage must use."""
    eef_from_cam_estimated: bool
    """True when ``eef_from_cam`` is the hand-eye estimate, False when it is the demo store's."""
    eef_from_cam_given: np.ndarray | None = None  # [4, 4]
    """The demo store's mount (None = unknown)."""
    hand_eye: dict[str, Any] | None = None
    """Hand-eye estimate: ``rotation_residual_deg``, ``translation_residual_m``, ``scale_m_per_sfm_unit``,
    ``motion_pairs``, ``inlier_motion_pairs`` and, with a given mount, ``given_translation_difference_m`` and
    ``given_rotation_difference_deg``."""
    known_pose_attempt: dict[str, Any] | None = None
    """The known-pose attempt ``auto`` rejected: ``mode``, ``calibration_consistent``, ``registration_rate``,
    ``points3d``."""
    calibration_check: dict[str, Any] | None = None
    """The epipolar check of the given mount: ``epipolar_error_px``, ``match_noise_px``, ``ratio``, ``pairs``."""
    ground_truth: dict[str, Any] | None = None
    """Errors against the synthetic scene's true mount and cameras (synthetic demos only)."""

    def to_dict(self) -> dict[str, Any]:
        """The JSON object :meth:`save` writes (numpy arrays as nested lists by :func:`pipeline.io.write_json`)."""
        S = self.robot_from_sfm
        return {
            "schema": SCHEMA,
            "schema_version": SCHEMA_VERSION,
            "mode": self.mode,
            "mode_reason": self.mode_reason,
            "scale": S.scale,
            "rotation": np.asarray(S.rotation),
            "translation": np.asarray(S.translation),
            "robot_from_sfm": S.matrix,
            "inliers": self.inliers,
            "registered_images": self.registered_images,
            "images": self.images,
            "camera_center_rmse_m": self.camera_center_rmse_m,
            "rotation_error_deg": self.rotation_error_deg,
            "eef_from_cam": self.eef_from_cam,
            "eef_from_cam_estimated": self.eef_from_cam_estimated,
            "eef_from_cam_given": self.eef_from_cam_given,
            "hand_eye": self.hand_eye,
            "known_pose_attempt": self.known_pose_attempt,
            "calibration_check": self.calibration_check,
            "convention": CONVENTION,
            "ground_truth": self.ground_truth,
        }

    def save(self, path: str | Path) -> Path:
        """Write ``path`` (a ``.json`` file) atomically: a temporary file beside it, then a rename."""
        return write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | Path) -> Alignment:
        """Read an alignment file written by :meth:`save` (or by the sfm stage before it was versioned).

        Raises:
            MissingInputError: ``path`` does not exist.
            AlignmentError: not JSON, another schema, a newer version, or a key missing or malformed.
        """
        path = Path(path)
        if not path.is_file():
            raise MissingInputError(f"file '{path}' does not exist: the sfm stage writes it (`dvc repro sfm`)")
        try:
            data = json.loads(path.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise AlignmentError(f"not a JSON file ({exc})", file=path) from None
        if not isinstance(data, dict):
            raise AlignmentError(f"not an alignment: a JSON object is expected, got {type(data).__name__}", file=path)
        schema = data.get("schema", SCHEMA)  # untagged = written before the schema was versioned
        if schema != SCHEMA:
            raise AlignmentError(f"not a {SCHEMA} file (schema {schema!r})", file=path, key="schema")
        version = data.get("schema_version", SCHEMA_VERSION)
        if not isinstance(version, int) or isinstance(version, bool) or not 1 <= version <= SCHEMA_VERSION:
            raise AlignmentError(f"schema_version {version!r} is not supported (this code reads 1..{SCHEMA_VERSION}); "
                                 "rerun the sfm stage (`dvc repro sfm`)", file=path, key="schema_version")
        for key in _REQUIRED:
            if key not in data:
                raise AlignmentError("missing: the file was written by another version of the sfm stage; rerun it "
                                     "(`dvc repro sfm`)", file=path, key=key)
        if data["mode"] not in ("incremental", "known_poses"):
            raise AlignmentError(f"must be 'incremental' or 'known_poses', got {data['mode']!r}", file=path, key="mode")

        def number(key: str, kind: type) -> Any:
            v = data[key]
            if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v):
                raise AlignmentError(f"must be a finite number, got {v!r}", file=path, key=key)
            if kind is int and not isinstance(v, int):
                raise AlignmentError(f"must be an integer, got {v!r}", file=path, key=key)
            return kind(v)

        rotation = np.asarray(data["rotation"], np.float64)
        translation = np.asarray(data["translation"], np.float64)
        if rotation.shape != (3, 3) or not np.all(np.isfinite(rotation)):
            raise AlignmentError(f"must be a finite 3x3 matrix, got shape {rotation.shape}", file=path, key="rotation")
        if translation.shape != (3,) or not np.all(np.isfinite(translation)):
            raise AlignmentError(f"must be 3 finite numbers, got shape {translation.shape}", file=path,
                                 key="translation")
        if not isinstance(data["eef_from_cam_estimated"], bool):
            raise AlignmentError(f"must be true or false, got {data['eef_from_cam_estimated']!r}", file=path,
                                 key="eef_from_cam_estimated")
        given = data.get("eef_from_cam_given")
        sections = {}
        for key in ("hand_eye", "known_pose_attempt", "calibration_check", "ground_truth"):
            v = data.get(key)
            if v is not None and not isinstance(v, dict):
                raise AlignmentError(f"must be an object or null, got {type(v).__name__}", file=path, key=key)
            sections[key] = v
        return cls(
            mode=data["mode"],
            mode_reason=str(data["mode_reason"]),
            robot_from_sfm=Sim3(number("scale", float), rotation, translation),
            inliers=number("inliers", int),
            registered_images=number("registered_images", int),
            images=number("images", int),
            camera_center_rmse_m=number("camera_center_rmse_m", float),
            rotation_error_deg=number("rotation_error_deg", float),
            eef_from_cam=check_mount(data["eef_from_cam"], file=path),
            eef_from_cam_estimated=data["eef_from_cam_estimated"],
            eef_from_cam_given=None if given is None else check_mount(given, file=path, key="eef_from_cam_given"),
            **sections,
        )


@dataclass(frozen=True, kw_only=True)
class CameraMount:
    """The ``eef_from_cam`` a stage uses, and where it came from."""

    eef_from_cam: np.ndarray  # [4, 4] float64, rigid
    source: MountSource


def resolve_eef_from_cam(alignment: str | Path, demo_eef_from_cam: np.ndarray | None, *,
                         demos: str | Path | None = None) -> CameraMount:
    """The camera mount to use: the sfm stage's (``alignment``) when it wrote one, else the demo store's.

    The sfm stage's wins: it is the hand-eye estimate when the demo store's mount is unknown or disagrees
    with the images, and the demo store's otherwise.

    Args:
        alignment: the sfm stage's ``alignment.json`` (it may not exist).
        demo_eef_from_cam: [4, 4] the demo store's mount, or None when unknown.
        demos: the demo store's path, named in errors.

    Raises:
        AlignmentError: the alignment file is bad, or a mount is not a finite rigid 4x4 transform.
        MissingInputError: neither gives a mount (run the sfm stage).
    """
    alignment = Path(alignment)
    if alignment.is_file():
        return CameraMount(eef_from_cam=Alignment.load(alignment).eef_from_cam, source="sfm")
    if demo_eef_from_cam is None:
        store = f"the demo store '{demos}'" if demos is not None else "the demo store"
        raise MissingInputError(f"eef_from_cam is unknown: {store} has none and '{alignment}' does not exist; run the "
                                "sfm stage to estimate it (`dvc repro sfm`)")
    return CameraMount(eef_from_cam=check_mount(demo_eef_from_cam, file=demos or "the demo store"), source="dataset")


__all__ = [
    "FILE_NAME",
    "SCHEMA",
    "SCHEMA_VERSION",
    "Alignment",
    "AlignmentError",
    "CameraMount",
    "MountSource",
    "SfmMode",
    "check_mount",
    "resolve_eef_from_cam",
]
