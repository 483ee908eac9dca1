"""Camera models of the eye-in-hand camera: pinhole, OpenCV radial-tangential, and fisheye (equidistant).

The models and their coefficients are OpenCV's, so a calibration from OpenCV (``cv2.calibrateCamera``,
``cv2.fisheye.calibrate``) or a ROS ``CameraInfo`` carries over as it is. numpy only: the runtime projects the
goal through the model for FOV. The pipeline's image operations on these models (undistortion, per-pixel
rays, rendering through the model) use OpenCV itself (:mod:`pipeline.camera`); the tests check this module's
projection against ``cv2.projectPoints`` / ``cv2.fisheye.projectPoints``.

Convention:
    Camera axes are OpenCV's (x right, y down, z forward). A point p_c = (X, Y, Z) in the camera has normalized
    coordinates (x, y) = (X / Z, Y / Z); the model distorts them to (x_d, y_d), and the pixel is
    K (x_d, y_d, 1). Pixel coordinates put the first pixel's top-left corner at (0, 0) and its centre at
    (0.5, 0.5), as everywhere in safeset (the ray caster casts through pixel centres; FOV counts u in [0, W)).
    OpenCV's formulas depend on K only, so they carry over; only ``cv2.remap`` indexes pixels by their centres
    (:mod:`pipeline.camera` shifts by 0.5 there). A K *calibrated* by OpenCV or read from a ROS ``CameraInfo``
    puts the first pixel's centre at (0, 0): :func:`K_from_opencv` moves its principal point by half a pixel.

    - ``pinhole``: no coefficients; (x_d, y_d) = (x, y).
    - ``opencv`` (ROS ``plumb_bob`` with 5, ``rational_polynomial`` with 8 coefficients):
      D = (k1, k2, p1, p2[, k3[, k4, k5, k6]]), r^2 = x^2 + y^2,
      radial = (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6),
      x_d = x radial + 2 p1 x y + p2 (r^2 + 2 x^2), y_d = y radial + p1 (r^2 + 2 y^2) + 2 p2 x y.
    - ``fisheye`` (ROS ``equidistant``, OpenCV ``cv2.fisheye``): D = (k1, k2, k3, k4), r = |(x, y)|,
      theta = atan(r), theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8),
      (x_d, y_d) = (theta_d / r) (x, y).

    A polynomial model folds back beyond some radius (a point far outside the image would land inside it):
    ``max_radius`` is the largest undistorted radius r up to which the distorted radius keeps growing, and
    points beyond it (or behind the camera) do not project.

    The formulas run once, in :func:`safeset._kernels.lens_xy` (distorted coordinates and their Jacobian): this
    module's :meth:`CameraModel.distort` and the runtime's FOV (:mod:`safeset.geometry`, :class:`safeset.SafeSet`)
    both call it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safeset import _kernels as _k
from safeset.errors import ConfigError

CameraModelName = Literal["pinhole", "opencv", "fisheye"]
CAMERA_MODELS: tuple[str, ...] = ("pinhole", "opencv", "fisheye")
N_COEFFS: dict[str, tuple[int, ...]] = {"pinhole": (0,), "opencv": (4, 5, 8), "fisheye": (4,)}
"""How many distortion coefficients each model takes (opencv's are padded with zeros to 8)."""
MAX_RADIUS_CAP = 20.0  # undistorted radius (tan of about 87 deg) beyond which nothing is projected


def _lens_block(model: str, D: tuple[float, ...], max_radius: float) -> tuple[float, ...]:
    """The lens block of :func:`safeset._kernels.lens_xy` (id, 8 coefficients, max_radius)."""
    return (float(_k.LENS_IDS[model]),) + tuple(D) + (0.0,) * (8 - len(D)) + (float(max_radius),)


def _max_radius(model: str, D: tuple[float, ...]) -> float:
    if model == "pinhole" or (model == "opencv" and not any(D)):
        return MAX_RADIUS_CAP
    # The distorted radius along the x axis, from the one implementation of the models (the radial part folds
    # back; the tangential coefficients p1, p2 are left out of the profile).
    radial = D[:2] + (0.0, 0.0) + D[4:] if model == "opencv" else D
    r = np.linspace(0.0, MAX_RADIUS_CAP, 20001)
    with np.errstate(all="ignore"):
        rd = _k.lens_xy(r, np.zeros_like(r), _lens_block(model, radial, math.inf), 0, False)[0]
        bad = np.flatnonzero(~(np.diff(rd) > 0) | ~np.isfinite(rd[1:]))
    return MAX_RADIUS_CAP if len(bad) == 0 else float(r[bad[0]])


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics, image size and lens model of one camera (see the module docstring for the formulas).

    Args:
        K: [3, 3] intrinsics (fx, fy > 0).
        width, height: image size in pixels.
        model: ``pinhole``, ``opencv`` or ``fisheye``.
        D: the model's distortion coefficients, in OpenCV's order (``opencv``: 4, 5 or 8; ``fisheye``: 4;
            ``pinhole``: none). ``opencv``'s are stored padded with zeros to 8.

    Raises:
        ConfigError: an unknown model, a wrong number of coefficients, non-finite values, or coefficients
            given to a pinhole.
    """

    K: NDArray[np.float64]
    width: int
    height: int
    model: str = "pinhole"
    D: tuple[float, ...] = ()
    max_radius: float = field(init=False)

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ConfigError(f"camera K must be a finite 3x3 with positive focal lengths, got {K.tolist()}")
        if not (int(self.width) > 0 and int(self.height) > 0):
            raise ConfigError(f"camera size must be positive, got {self.width} x {self.height}")
        if self.model not in CAMERA_MODELS:
            raise ConfigError(f"unknown camera model {self.model!r} (supported: {', '.join(CAMERA_MODELS)})")
        D = tuple(float(d) for d in np.asarray(self.D, dtype=np.float64).ravel())
        if len(D) not in N_COEFFS[self.model]:
            want = " or ".join(str(n) for n in N_COEFFS[self.model])
            hint = " (non-zero distortion needs model 'opencv' or 'fisheye')" if self.model == "pinhole" else ""
            raise ConfigError(f"camera model {self.model!r} takes {want} distortion coefficients, got {len(D)}: "
                              f"{list(D)}{hint}")
        if not all(math.isfinite(d) for d in D):
            raise ConfigError(f"camera distortion coefficients must be finite, got {list(D)}")
        if self.model == "opencv":
            D = D + (0.0,) * (8 - len(D))
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "D", D)
        object.__setattr__(self, "max_radius", _max_radius(self.model, D))

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return self.width, self.height

    @property
    def is_pinhole(self) -> bool:
        """True when the model does not distort: a pinhole, or an opencv lens with zero coefficients (a fisheye
        with zero coefficients is the equidistant projection theta_d = atan(r), not a pinhole)."""
        return self.model == "pinhole" or (self.model == "opencv" and not any(self.D))

    @property
    def lens_block(self) -> tuple[float, ...]:
        """The lens as the runtime's kernels take it (:func:`safeset._kernels.lens_xy`): the model id (0 when
        :attr:`is_pinhole`), the coefficients padded to 8, and :attr:`max_radius`."""
        if self.is_pinhole:
            return _k.PINHOLE_LENS
        return _lens_block(self.model, self.D, self.max_radius)

    def _distort(self, xy: ArrayLike, jacobian: bool) -> tuple[Any, ...]:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        with np.errstate(all="ignore"):
            r = _k.lens_xy(xy[:, 0], xy[:, 1], _lens_block(self.model, self.D, self.max_radius), 0, jacobian)
        n = len(xy)
        cols = [np.broadcast_to(np.asarray(c, dtype=np.float64), (n,)) for c in r]
        return np.stack(cols[:2], axis=1), np.stack(cols[2:], axis=1).reshape(n, 2, 2)

    def distort(self, xy: ArrayLike) -> NDArray[np.float64]:
        """Distorted normalized coordinates [N, 2] of undistorted ones ``xy`` [N, 2]."""
        return self._distort(xy, False)[0]  # type: ignore[no-any-return]

    def distort_and_jacobian(self, xy: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(distorted coordinates [N, 2], their Jacobian d(x_d, y_d)/d(x, y) [N, 2, 2]) of ``xy`` [N, 2]."""
        return self._distort(xy, True)  # type: ignore[return-value]

    def project(self, p_cam: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """(uv [N, 2] pixels, valid [N]) of camera-frame points [N, 3]; valid: in front (Z > 1e-6) and within
        ``max_radius`` (uv is NaN where not valid)."""
        p = np.asarray(p_cam, dtype=np.float64).reshape(-1, 3)
        z = p[:, 2]
        front = z > 1e-6
        with np.errstate(all="ignore"):
            xy = p[:, :2] / np.where(front, z, 1.0)[:, None]
        valid = front & (np.hypot(xy[:, 0], xy[:, 1]) <= self.max_radius)
        d = self.distort(np.where(valid[:, None], xy, 0.0))
        uv = d @ self.K[:2, :2].T + self.K[:2, 2]
        uv[~valid] = np.nan
        return uv, valid

    def check(self, K: ArrayLike | None = None, width: float | None = None, height: float | None = None, *,
              where: str = "camera") -> None:
        """Check that a K and image size given beside this camera are its own (the lens is fixed to them).

        The one check of every function that takes both a K and size and a ``camera``; those left None are not
        compared. K agrees when every entry is within 1e-6 (relative or absolute, pixels).

        Raises:
            ConfigError: naming ``where``, the given K or size, and the camera's.
        """
        if K is not None:
            Ka = np.asarray(K, dtype=np.float64)
            if Ka.shape != (3, 3) or not np.allclose(Ka, self.K, rtol=1e-6, atol=1e-6):
                raise ConfigError(f"{where}: K={Ka.tolist()} is not the {self.model} camera's K={self.K.tolist()}: "
                                  "pass the same camera's K and size")
        if (width is not None and width != self.width) or (height is not None and height != self.height):
            given = " x ".join("-" if v is None else f"{v:g}" for v in (width, height))
            raise ConfigError(f"{where}: size {given} is not the {self.model} camera's {self.width} x {self.height}: "
                              "pass the same camera's K and size")

    def to_dict(self) -> dict[str, Any]:
        """JSON-able record: {"model", "K", "D", "width", "height"} (D as given, opencv's padded to 8)."""
        return {"model": self.model, "K": self.K.tolist(), "D": list(self.D), "width": self.width,
                "height": self.height}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "camera") -> CameraModel:
        """The camera of a :meth:`to_dict` record (``model`` and ``D`` default to a pinhole).

        Raises:
            ConfigError: naming ``where`` and the missing or bad key.
        """
        for key in ("K", "width", "height"):
            if key not in d:
                raise ConfigError(f"{where} lacks {key!r}")
        try:
            return cls(K=np.asarray(d["K"], dtype=np.float64), width=int(d["width"]), height=int(d["height"]),
                       model=str(d.get("model") or "pinhole"), D=tuple(d.get("D") or ()))
        except (ConfigError, TypeError, ValueError) as exc:
            raise ConfigError(f"{where}: {exc}") from exc

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, CameraModel) and self.model == other.model and self.size == other.size
                and self.D == other.D and np.array_equal(self.K, other.K))

    def __hash__(self) -> int:
        return hash((self.model, self.size, self.D, self.K.tobytes()))


def K_from_opencv(K: ArrayLike) -> NDArray[np.float64]:
    """K [3, 3] in safeset's pixel convention from one in OpenCV's / ROS's (``CameraInfo.k``, ``cv2.calibrateCamera``).

    OpenCV and ROS put the first pixel's *centre* at (0, 0); safeset puts its top-left *corner* there (module
    docstring), so the same camera's principal point is half a pixel further along both axes: cx + 0.5,
    cy + 0.5. Focal lengths, skew and every lens model's coefficients are unchanged (distortion acts before K).
    """
    out = np.array(K, dtype=np.float64)
    if out.shape != (3, 3):
        raise ConfigError(f"K must be 3x3, got shape {out.shape}")
    out[:2, 2] += 0.5
    return out


def K_to_opencv(K: ArrayLike) -> NDArray[np.float64]:
    """The inverse of :func:`K_from_opencv`: OpenCV's / ROS's K of a safeset K (cx - 0.5, cy - 0.5)."""
    out = np.array(K, dtype=np.float64)
    if out.shape != (3, 3):
        raise ConfigError(f"K must be 3x3, got shape {out.shape}")
    out[:2, 2] -= 0.5
    return out


def pinhole(K: ArrayLike, width: int, height: int) -> CameraModel:
    """A pinhole camera."""
    return CameraModel(K=np.asarray(K, dtype=np.float64), width=width, height=height)
