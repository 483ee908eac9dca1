"""Calibration options shared by every demo source: intrinsics, lens model, camera mount."""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np

from pipeline.demo_store import DemoError
from pipeline.io import outside_input
from safeset.camera import N_COEFFS, K_from_opencv
from safeset.conventions import is_rigid
from safeset.errors import ConfigError

LensModel = Literal["", "pinhole", "opencv", "fisheye"]
LENS_MODELS: tuple[str, ...] = get_args(LensModel)


@dataclass
class CameraConfig:
    """Calibration of the eye-in-hand camera, for sources that store none (robomimic, LeRobot), or overriding
    a source's own (MCAP ``CameraInfo``)."""

    name: str = ""
    """Camera name to record; empty keeps the source's own name (e.g. the image key)."""
    fovy_deg: float | None = None
    """Vertical field of view in degrees, used to build K when neither the source nor `K` gives it."""
    K: list[list[float]] | None = None
    """Explicit 3x3 intrinsics in pixels; overrides `fovy_deg` and the source's own K. In the pixel convention
    `K_convention` names."""
    K_convention: Literal["safeset", "opencv"] = "safeset"
    """Where `K`'s pixel coordinates start: `safeset` (the first pixel's top-left corner at (0, 0), as MuJoCo's and
    a fovy's K) or `opencv` (its centre at (0, 0): a K from cv2.calibrateCamera or a ROS CameraInfo, whose principal
    point is then moved by +0.5 px, safeset.camera.K_from_opencv). A file's K (`file`) is safeset's."""
    eef_from_cam: list[list[float]] | None = None
    """4x4 camera pose in the eef frame (OpenCV axes). None: unknown, estimated later by the sfm stage."""
    model: LensModel = ""
    """Lens model: `pinhole`, `opencv` (radial-tangential: ROS plumb_bob / rational_polynomial) or `fisheye`
    (equidistant, cv2.fisheye), OpenCV's formulas (safeset.camera). Empty keeps the source's: an MCAP file's
    CameraInfo distortion_model and D, else a pinhole (robomimic and LeRobot store no lens)."""
    D: list[float] | None = None
    """Distortion coefficients of `model`, OpenCV's order: `opencv` k1, k2, p1, p2[, k3[, k4, k5, k6]] (4, 5 or
    8), `fisheye` k1, k2, k3, k4; null for a pinhole. Needs `model`: non-zero coefficients are never read as a
    pinhole."""
    file: str = "inputs/none"
    """A JSON calibration file with "K" (3x3), "eef_from_cam" (4x4, OpenCV axes) and/or "model" with "D" (the lens),
    e.g. the ``<demos>.truth.json`` that ``python -m pipeline.robosuite_demos`` writes from the simulator's model
    (what a robosuite user has), or a ``safeset.camera.CameraModel.to_dict()`` record. Fills `K`,
    `eef_from_cam`, `model` and `D` where they are not given; `inputs/none`: no file."""

    def __post_init__(self) -> None:
        path = outside_input(self.file)
        if path is not None:
            self._read_file(path)
        if self.fovy_deg is not None and not 0.0 < self.fovy_deg < 180.0:
            raise ConfigError(f"camera.fovy_deg must be in (0, 180), got {self.fovy_deg}")
        if self.K is not None and np.asarray(self.K).shape != (3, 3):
            raise ConfigError(f"camera.K must be 3x3, got {self.K}")
        if self.K_convention not in ("safeset", "opencv"):
            raise ConfigError(f"demos.camera.K_convention must be safeset or opencv, got {self.K_convention!r}")
        if self.eef_from_cam is not None and not is_rigid(np.asarray(self.eef_from_cam, float), atol=1e-5):
            raise ConfigError(f"camera.eef_from_cam must be a rigid 4x4 transform, got {self.eef_from_cam}")
        self._check_lens(self.model, self.D)

    @staticmethod
    def _check_lens(model: str, D: list[float] | None, where: str = "", at: str = "demos.camera.") -> None:
        """Raise :class:`ConfigError` (starting with ``where``, keys prefixed by ``at``) unless ``model`` and ``D``
        make a lens."""
        if model not in LENS_MODELS:
            raise ConfigError(f"{where}{at}model must be one of {list(LENS_MODELS)}, got {model!r}")
        if D is None:
            if model in ("opencv", "fisheye"):
                raise ConfigError(f"{where}{at}model is {model!r} but {at}D is not given: give its distortion "
                                  f"coefficients ({' or '.join(str(n) for n in N_COEFFS[model])} numbers)")
            return
        try:
            values = [float(d) for d in D]
        except (TypeError, ValueError):
            raise ConfigError(f"{where}{at}D must be a list of numbers, got {D!r}") from None
        if not all(math.isfinite(d) for d in values):
            raise ConfigError(f"{where}{at}D must be finite, got {values}")
        if model == "":
            raise ConfigError(f"{where}{at}D = {values} is given without {at}model: name the lens model (opencv or "
                              "fisheye; a pinhole takes no coefficients)")
        if model == "pinhole" and any(values):
            raise ConfigError(f"{where}{at}model is 'pinhole' but {at}D = {values} distorts: use model opencv or fisheye "
                              "for these coefficients")
        if model != "pinhole" and len(values) not in N_COEFFS[model]:
            raise ConfigError(f"{where}{at}model {model!r} takes {' or '.join(str(n) for n in N_COEFFS[model])} "
                              f"distortion coefficients, got {len(values)}: {values}")

    def _read_file(self, path: Path) -> None:
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise ConfigError(f"demos.camera.file '{path}': cannot read it as JSON: {exc}") from exc
        if not isinstance(data, dict) or not ({"K", "eef_from_cam", "model"} & set(data)):
            raise ConfigError(f"demos.camera.file '{path}': needs a 'K' (3x3), an 'eef_from_cam' (4x4) or a 'model' "
                              "(with 'D') entry")
        for key, shape in (("K", (3, 3)), ("eef_from_cam", (4, 4))):
            if key in data and getattr(self, key) is None:
                value = np.asarray(data[key], float)
                if value.shape != shape or not np.all(np.isfinite(value)):
                    raise ConfigError(f"demos.camera.file '{path}': {key} must be a finite {shape[0]}x{shape[1]} "
                                      f"matrix, got shape {value.shape}")
                setattr(self, key, value.tolist())
                if key == "K":
                    self.K_convention = "safeset"  # a file's K is in safeset's convention (CameraModel.to_dict)
        if ("model" in data or "D" in data) and not self.model and self.D is None:
            # The lens comes whole from the file (model and D together), or not at all.
            model, D = str(data.get("model") or ""), data.get("D")
            D = None if D is None or (model == "pinhole" and not D) else D
            self._check_lens(model, D, f"demos.camera.file '{path}': ", at="")
            self.model, self.D = model, None if D is None else [float(d) for d in D]  # type: ignore[assignment]

    def lens(self, source_model: str = "pinhole", source_D: tuple[float, ...] | list[float] = (),
             ) -> tuple[str, tuple[float, ...]]:
        """(model, D) of the camera: `model` and `D` when `model` is set, else the source's (a pinhole for
        sources that store no lens)."""
        if self.model:
            D = tuple(float(d) for d in (self.D or ()))
            return self.model, (() if self.model == "pinhole" else D)
        return source_model, tuple(float(d) for d in source_D)

    def lens_fields(self, source_model: str = "pinhole", source_D: tuple[float, ...] | list[float] = (),
                    ) -> dict[str, Any]:
        """:meth:`lens` as the :class:`~pipeline.demo_store.DemoDataset` fields ``camera_model`` and ``D``."""
        model, D = self.lens(source_model, source_D)
        return {"camera_model": model, "D": D}

    def intrinsics(self, width: int, height: int, source_K: np.ndarray | None = None,
                   file: str | None = None) -> np.ndarray:
        """K [3, 3] from, in order: the explicit `K`, the source's K, `fovy_deg`; else a clear error."""
        if self.K is not None:
            return K_from_opencv(self.K) if self.K_convention == "opencv" else np.asarray(self.K, np.float64)
        if source_K is not None:
            return np.asarray(source_K, np.float64)
        if self.fovy_deg is not None:
            return intrinsics_from_fovy(self.fovy_deg, width, height)
        raise DemoError("the source stores no camera intrinsics: set demos.camera.K or demos.camera.fovy_deg "
                        "in params.yaml", file=file, key="camera")

    def extrinsics(self, source_eef_from_cam: np.ndarray | None = None) -> np.ndarray | None:
        """eef_from_cam [4, 4] from the explicit value, else the source's, else None (unknown)."""
        if self.eef_from_cam is not None:
            return np.asarray(self.eef_from_cam, np.float64)
        return source_eef_from_cam


def intrinsics_from_fovy(fovy_deg: float, width: int, height: int) -> np.ndarray:
    """Square-pixel pinhole K [3, 3] with the principal point at the image centre (MuJoCo's model)."""
    f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2)
    return np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])


def natural_key(name: str) -> list[int | str]:
    """Sort key that orders embedded numbers numerically: demo_2 before demo_10."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def source_splits(names: list[str], calib: list[str] | None, test: list[str] | None,
                  train: list[str] | None = None) -> tuple[list[str], list[str], list[str]]:
    """Map a source's own split lists onto (train, calib, test).

    Args:
        names: every episode read, in order.
        calib: the episodes of the source's calibration split (e.g. robomimic ``mask/valid``); None: none.
        test: the episodes of the source's test split; None: none.
        train: the source's training episodes; None: every episode in neither calib nor test.

    Returns:
        Three lists in the order of ``names``. Neither split given: three empty lists (the demos stage then
        assigns seeded splits, see ``demos.split.method``). Only one given, or both the same list: that one is
        halved deterministically, alternating in ``names`` order (1st, 3rd, ... to calib; 2nd, 4th, ... to
        test), so both halves span the source's split evenly. Overlaps are left for
        :func:`pipeline.demo_store.validate_splits` to report.
    """
    if calib is None and test is None:
        return [], [], []
    if calib is None or test is None or set(calib) == set(test):
        given = set(calib if calib is not None else test)  # type: ignore[arg-type]
        ordered = [n for n in names if n in given]
        calib, test = ordered[0::2], ordered[1::2]
    held = set(calib) | set(test)
    train_set = set(train) if train is not None else {n for n in names if n not in held}
    return ([n for n in names if n in train_set], [n for n in names if n in set(calib)],
            [n for n in names if n in set(test)])
