"""The safe-set artifact ``artifacts/safeset.zarr``: schema constants, writer, reader and integrity checks.

The ``grid`` stage writes it with :func:`write_safeset`; the runtime (:func:`safeset.load`) reads it.
Both sides use this module, so the schema is written down once.

Schema v3. The runtime evaluates ``h(pose) = min(FOV(pose) * rho(xi) - tau, kappa * m_low(pose))``: FOV and
m_low in closed form at the pose (from the camera, goal and constraints in the attributes, see
:mod:`safeset.geometry`), rho interpolated from the grid. The ``camera`` attribute holds the intrinsics K,
image size and mount ``eef_from_cam`` and the lens: ``model`` (pinhole, opencv or fisheye) and its
distortion coefficients ``D`` in OpenCV's order (:mod:`safeset.camera`), through which FOV projects the goal. Layout (zarr v3 group; a directory store or a
single ``.zip`` file)::

    safeset.zarr/            attrs: see :func:`write_safeset` (schema, schema_version, axes, camera, ...)
      rho       [n0..n5]     float32  RECOG x goal-not-occluded at the nodes, in [0, 1]; 0 off the support
      support   [n0..n5]     bool     node has candidate support (S lies inside the support)
      sdist     [n0..n5]     float32  signed distance to the inside nodes {h >= 0} (m, rotations scaled by
                                      rot_scale): > 0 outside, < 0 inside; the recovery follows -grad
      h         [n0..n5]     float32  h at the nodes (inspection and plots; the runtime recomputes it)
      <component> [n0..n5]   float32  optional, named in attrs["components"] (e.g. fov, recog, m_low)

Schema v1 (stored h and grad_h, both interpolated) and v2 (a pinhole camera, no lens model) are refused:
rebuild them with ``dvc repro grid``.

Convention:
    The grid is over xi = (p, phi): p the end-effector position in the world (robot base) frame in
    metres, phi = Log(R_ref^T R) the rotation vector of the end-effector orientation R relative to the
    reference (goal) orientation R_ref, in radians. Node ``k`` of axis ``a`` sits at
    ``lower[a] + k * step[a]``. Quaternions are (x, y, z, w) (see :mod:`safeset.conventions`).

Storage: arrays are chunked and compressed, and chunks equal to the fill value are not written (the
fill value of ``h`` is ``h_out``, of ``support`` False, of the others 0), so an artifact's size follows
its support.

Integrity: every array has a checksum in ``attrs["checksums"]``: SHA-256 over a header (shape, dtype,
chunk shape, fill value) and, in C order of chunk coordinates, the coordinates and little-endian
C-order bytes of every chunk that is not entirely the fill value. It depends on the data and the
chunk grid only, so it survives recompression and directory <-> zip conversion.
"""

from __future__ import annotations

import contextlib
import datetime
import hashlib
import itertools
import json
import math
import os
import shutil
import tempfile
import zipfile
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import zarr
from numpy.typing import ArrayLike, NDArray

from safeset import geometry
from safeset._atomic import atomic_output
from safeset.camera import CameraModel
from safeset.conventions import QUAT_NORM_TOL, conventions_dict, is_rigid, make_pose, quat_to_matrix, so3_exp
from safeset.errors import ConfigError, SafesetInputError

SCHEMA = "safeset.safeset"
SCHEMA_VERSION = 3
SUPPORTED_SCHEMA_VERSIONS = (3,)
MODEL = "h(pose) = min(FOV(pose) * rho(xi) - tau, kappa * m_low(pose)) on the support, h_out elsewhere"
CHECKSUM_ALGORITHM = "sha256-nonempty-chunks-v1"

AXIS_NAMES = ("p_x", "p_y", "p_z", "phi_x", "phi_y", "phi_z")
AXIS_UNITS = ("m", "m", "m", "rad", "rad", "rad")
NDIM = 6

REQUIRED_ARRAYS = ("rho", "support", "sdist", "h")

# Aim for chunks of about this many grid nodes (256 KiB in float32).
_TARGET_CHUNK_NODES = 1 << 16

Layout = Literal["directory", "zip"]


class ArtifactError(SafesetInputError):
    """A missing, truncated, corrupt or foreign safe-set artifact; the message names file and key."""

    def __init__(self, message: str, *, path: str | Path | None = None, key: str | None = None) -> None:
        where = []
        if path is not None:
            where.append(f"artifact '{path}'")
        if key is not None:
            where.append(f"key '{key}'")
        super().__init__((", ".join(where) + ": " if where else "") + message)
        self.path, self.key = path, key


class ArtifactNotFoundError(ArtifactError, FileNotFoundError):
    """The artifact path does not exist."""


@dataclass(frozen=True)
class GridAxes:
    """The regular 6-D grid over xi = (p, phi).

    Attributes:
        lower: [6] coordinate of node 0 on each axis (m for p, rad for phi).
        step: [6] node spacing on each axis, > 0.
        shape: [6] number of nodes on each axis, >= 2.
    """

    lower: tuple[float, ...]
    step: tuple[float, ...]
    shape: tuple[int, ...]

    def __post_init__(self) -> None:
        if not (len(self.lower) == len(self.step) == len(self.shape) == NDIM):
            raise ConfigError(f"axes need {NDIM} entries each, got lower={self.lower}, step={self.step}, "
                              f"shape={self.shape}")
        if not all(math.isfinite(x) for x in self.lower):
            raise ConfigError(f"axes.lower must be finite, got {self.lower}")
        if not all(math.isfinite(s) and s > 0 for s in self.step):
            raise ConfigError(f"axes.step must be finite and > 0, got {self.step}")
        if not all(int(n) == n and n >= 2 for n in self.shape):
            raise ConfigError(f"axes.shape must be integers >= 2 (a cell needs two nodes), got {self.shape}")

    @classmethod
    def create(cls, lower: ArrayLike, step: ArrayLike, shape: ArrayLike) -> GridAxes:
        """Build from array-likes of 6 entries each."""
        return cls(tuple(float(x) for x in np.ravel(lower)), tuple(float(x) for x in np.ravel(step)),
                   tuple(int(n) for n in np.ravel(shape)))

    @property
    def upper(self) -> tuple[float, ...]:
        """[6] coordinate of the last node on each axis."""
        return tuple(lo + (n - 1) * s for lo, s, n in zip(self.lower, self.step, self.shape, strict=True))

    @property
    def n_nodes(self) -> int:
        return math.prod(self.shape)

    def nodes(self, axis: int) -> NDArray[np.float64]:
        """Node coordinates [shape[axis]] along one axis."""
        return self.lower[axis] + self.step[axis] * np.arange(self.shape[axis], dtype=np.float64)

    def to_dict(self) -> dict[str, Any]:
        return {"names": list(AXIS_NAMES), "units": list(AXIS_UNITS), "lower": list(self.lower),
                "step": list(self.step), "shape": list(self.shape)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> GridAxes:
        return cls.create(d["lower"], d["step"], d["shape"])


# ----------------------------------------------------------------------------------------------------------
# Checksums


def _checksum_header(shape: tuple[int, ...], dtype: np.dtype, chunks: tuple[int, ...], fill: Any) -> bytes:
    fill_json = bool(fill) if dtype == np.bool_ else float(fill)
    header = {"algorithm": CHECKSUM_ALGORITHM, "shape": list(shape), "dtype": dtype.newbyteorder("<").str,
              "chunks": list(chunks), "fill_value": fill_json}
    return json.dumps(header, sort_keys=True).encode()


class ChunkHasher:
    """Accumulates an array checksum from its chunks, fed in C order of chunk coordinates.

    Chunks entirely equal to the fill value are skipped, whether or not they were stored.
    """

    def __init__(self, shape: tuple[int, ...], dtype: np.dtype, chunks: tuple[int, ...], fill: Any) -> None:
        self._sha = hashlib.sha256(_checksum_header(shape, np.dtype(dtype), chunks, fill))
        self._dtype = np.dtype(dtype).newbyteorder("<")
        self._fill = fill
        self._last: tuple[int, ...] | None = None

    def update(self, coords: tuple[int, ...], data: np.ndarray) -> bool:
        """Feed one chunk; returns False (and hashes nothing) when it is entirely the fill value."""
        if self._last is not None and coords <= self._last:
            raise RuntimeError(f"chunks must be fed in increasing C order, got {coords} after {self._last}")
        self._last = coords
        if is_fill(data, self._fill):
            return False
        self._sha.update(np.asarray(coords, dtype="<i8").tobytes())
        self._sha.update(np.ascontiguousarray(data, dtype=self._dtype).view(np.uint8).data)
        return True

    def hexdigest(self) -> str:
        return "sha256:" + self._sha.hexdigest()


def is_fill(data: np.ndarray, fill: Any) -> bool:
    """True if every element of ``data`` equals the fill value."""
    return bool(np.all(data == fill))


def chunk_slices(coords: tuple[int, ...], chunks: tuple[int, ...], shape: tuple[int, ...]) -> tuple[slice, ...]:
    """The region of the array covered by the chunk at ``coords`` (edge chunks are clipped)."""
    return tuple(slice(c * s, min((c + 1) * s, n)) for c, s, n in zip(coords, chunks, shape, strict=True))


def chunk_grid_shape(shape: tuple[int, ...], chunks: tuple[int, ...]) -> tuple[int, ...]:
    return tuple(-(-n // c) for n, c in zip(shape, chunks, strict=True))


def array_checksum(data: np.ndarray, chunks: tuple[int, ...], fill: Any) -> str:
    """Checksum of a dense array as it would be stored with chunk shape ``chunks`` (see module doc)."""
    hasher = ChunkHasher(data.shape, data.dtype, chunks, fill)
    for coords in itertools.product(*(range(n) for n in chunk_grid_shape(data.shape, chunks))):
        hasher.update(coords, data[chunk_slices(coords, chunks, data.shape)])
    return hasher.hexdigest()


# ----------------------------------------------------------------------------------------------------------
# Writer


def default_chunks(shape: tuple[int, ...]) -> tuple[int, ...]:
    """Chunks spanning the whole phi extent and a cube of positions with about 2^16 nodes in all."""
    n_phi = math.prod(shape[3:])
    side = max(1, round((_TARGET_CHUNK_NODES / n_phi) ** (1 / 3)))
    return tuple(min(side, n) for n in shape[:3]) + tuple(shape[3:])


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, float) and not math.isfinite(x):
        raise ConfigError(f"attribute value {x} is not finite (JSON cannot store it)")
    return x


def _finite_scalar(name: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{name} must be a number, got {value!r}") from exc
    if not math.isfinite(v):
        raise ConfigError(f"{name} must be finite, got {value!r}")
    return v


def node_poses(axes: GridAxes, reference_quat_xyzw: ArrayLike, flat_index: NDArray[np.int64]
               ) -> NDArray[np.float64]:
    """world_from_eef [M, 4, 4] of grid nodes given by flat (C-order) indices: p, R = R_ref Exp(phi)."""
    idx = np.unravel_index(flat_index, axes.shape)
    xi = np.stack([axes.lower[k] + axes.step[k] * idx[k] for k in range(NDIM)], axis=1)
    R = quat_to_matrix(reference_quat_xyzw) @ so3_exp(xi[:, 3:])
    return make_pose(R, xi[:, :3])


def node_h(axes: GridAxes, rho: NDArray[np.floating], support: NDArray[np.bool_], *, reference_quat_xyzw: ArrayLike,
           camera: Mapping[str, Any], goal_position: ArrayLike, fov_sigma: float, constraints: Mapping[str, Any],
           tau: float, kappa: float, h_out: float, block: int = 1 << 16,
           components: bool = False) -> tuple[NDArray[np.float64], dict[str, NDArray[np.float64]]]:
    """h at every node, min(FOV * rho - tau, kappa * m_low) with FOV and m_low in closed form at the node's
    pose, h_out off the support: h [n0..n5], and with ``components`` the FOV and m_low grids (0 off support)."""
    cam = Camera.from_dict(camera)
    lens = cam.lens
    K, W, H, ec = lens.K, lens.width, lens.height, np.asarray(cam.eef_from_cam, float)
    h = np.full(axes.shape, h_out, dtype=np.float64)
    comps = {"fov": np.zeros(axes.shape), "m_low": np.zeros(axes.shape)} if components else {}
    flat = np.flatnonzero(support)
    h_flat, rho_flat = h.reshape(-1), rho.reshape(-1)
    for s in range(0, len(flat), block):
        ids = flat[s:s + block]
        T = node_poses(axes, reference_quat_xyzw, ids)
        fov = geometry.fov(T @ ec, goal_position, K, W, H, fov_sigma, camera=lens)[0]
        m_low = geometry.low_dim_margin(T, goal_position, constraints)
        h_flat[ids] = np.minimum(fov * rho_flat[ids] - tau, kappa * m_low)
        if components:
            comps["fov"].reshape(-1)[ids] = fov
            comps["m_low"].reshape(-1)[ids] = m_low
    return h, comps


def signed_distance(inside: NDArray[np.bool_], sampling: ArrayLike) -> NDArray[np.float64]:
    """Signed distance [n0..n5] to the boundary of the node set ``inside``, in the metric of ``sampling``.

    Outside nodes: the distance to the nearest inside node (> 0); inside nodes: minus the distance to the
    nearest outside node, the layer beyond the grid counting as outside (< 0). So -grad points into the set.
    Runs offline (scipy.ndimage), never in the runtime.
    """
    from scipy.ndimage import distance_transform_edt

    sampling = np.asarray(sampling, dtype=np.float64)
    if not inside.any():
        raise ValueError("no node is inside the safe set")
    d_out = distance_transform_edt(~inside, sampling=sampling)
    border = np.full(inside.shape, np.inf)
    for k, n in enumerate(inside.shape):
        i = np.arange(n)
        d = np.minimum(i + 1, n - i) * sampling[k]
        border = np.minimum(border, d.reshape([-1 if a == k else 1 for a in range(inside.ndim)]))
    d_in = border if inside.all() else np.minimum(distance_transform_edt(inside, sampling=sampling), border)
    return np.where(inside, -d_in, d_out)


@dataclass(frozen=True, kw_only=True)
class Camera:
    """The policy camera, rigidly mounted on the end effector (OpenCV axes, see :mod:`safeset.conventions`).

    Attributes:
        K: [3, 3] intrinsics.
        width: image width (pixels), a positive integer.
        height: image height (pixels), a positive integer.
        eef_from_cam: [4, 4] the camera's pose in the end-effector frame.
        model: the lens model, "pinhole", "opencv" or "fisheye" (:mod:`safeset.camera`).
        D: its distortion coefficients in OpenCV's order (opencv: 4, 5 or 8, stored padded to 8; fisheye: 4;
            pinhole: none).
    """

    K: ArrayLike  # [3, 3]
    width: int
    height: int
    eef_from_cam: ArrayLike  # [4, 4]
    model: str = "pinhole"
    D: tuple[float, ...] = ()

    @classmethod
    def from_model(cls, camera: CameraModel, eef_from_cam: ArrayLike) -> Camera:
        """The camera of a :class:`safeset.camera.CameraModel` (e.g. ``DemoDataset.camera``) on a mount [4, 4]."""
        return cls(K=camera.K, width=camera.width, height=camera.height, eef_from_cam=eef_from_cam,
                   model=camera.model, D=tuple(camera.D))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Camera:
        """From a mapping with K, width, height, eef_from_cam and the lens (model, D; default a pinhole): the
        artifact's ``camera`` attribute."""
        if not isinstance(d, Mapping):
            raise ConfigError(f"camera must be a mapping with K, width, height, eef_from_cam, got {type(d).__name__}")
        for key in ("K", "width", "height", "eef_from_cam"):
            if key not in d:
                raise ConfigError(f"camera lacks {key!r} (need K, width, height, eef_from_cam)")
        D = d.get("D") or ()
        if isinstance(D, (str, bytes)) or not hasattr(D, "__iter__"):
            raise ConfigError(f"camera D must be a list of distortion coefficients, got {D!r}")
        return cls(K=d["K"], width=d["width"], height=d["height"], eef_from_cam=d["eef_from_cam"],
                   model=str(d.get("model") or "pinhole"), D=tuple(D))

    @property
    def lens(self) -> CameraModel:
        """Intrinsics, size and lens model as a :class:`safeset.camera.CameraModel` (validated).

        Raises:
            ConfigError: naming the bad field.
        """
        width, height = self.width, self.height
        if not all(isinstance(x, (int, np.integer)) and not isinstance(x, bool) and x > 0 for x in (width, height)):
            raise ConfigError(f"camera width and height must be positive integers, got {width!r}, {height!r}")
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ConfigError(f"camera K must be a finite 3x3 matrix, got {self.K!r}")
        try:
            D = tuple(float(x) for x in self.D)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"camera D must be numbers, got {self.D!r}") from exc
        return CameraModel(K=K, width=int(width), height=int(height), model=self.model, D=D)

    def to_dict(self) -> dict[str, Any]:
        """The validated ``camera`` attribute: K and eef_from_cam as nested lists, width and height as ints, the
        lens model and its coefficients D (opencv's padded to 8).

        Raises:
            ConfigError: naming the bad field.
        """
        lens = self.lens
        ec = np.asarray(self.eef_from_cam, dtype=np.float64)
        if ec.shape != (4, 4) or not is_rigid(ec):
            raise ConfigError(f"camera eef_from_cam must be a rigid 4x4 pose, got {self.eef_from_cam!r}")
        return {"K": lens.K.tolist(), "width": lens.width, "height": lens.height, "eef_from_cam": ec.tolist(),
                "model": lens.model, "D": list(lens.D)}


@dataclass(frozen=True, kw_only=True)
class SafeSetGrid:
    """The grid over xi = (p, phi) and the values at its nodes.

    Attributes:
        rho: [n0..n5] recognizability factor at the nodes (RECOG x goal-not-occluded), in [0, 1]; set to 0
            where ``support`` is False.
        support: [n0..n5] bool, nodes with candidate support (the rest is outside S).
        lower: [6] coordinate of node 0 per axis (p in m, phi in rad).
        step: [6] node spacing per axis.
        reference_quat_xyzw: [4] R_ref as a unit (x, y, z, w) quaternion; phi = Log(R_ref^T R).
        components: optional named [n0..n5] arrays stored for inspection (e.g. fov, recog, m_low).
    """

    rho: ArrayLike  # [n0..n5] in [0, 1]
    support: ArrayLike  # [n0..n5] bool
    lower: ArrayLike  # [6]
    step: ArrayLike  # [6]
    reference_quat_xyzw: ArrayLike  # [4]
    components: Mapping[str, ArrayLike] | None = None


@dataclass(frozen=True, kw_only=True)
class ScoringSettings:
    """The closed-form terms of h and its thresholds: h = min(FOV * rho - tau, kappa * m_low), h_out elsewhere.

    Attributes:
        goal_position: [3] goal position in the world frame (m).
        fov_sigma: FOV Gaussian width as a fraction of the image size, > 0.
        constraints: d_min, d_max, z_min, theta_max_deg, table_scale, near_goal (see
            :func:`safeset.geometry.low_dim_margin`).
        tau: the FOV*rho threshold of h (DESIGN.md correction 1).
        kappa: weight of the low-dimensional margin in h, > 0.
        h_out: h off the support and off the grid: < 0, < -tau and <= -kappa (the lowest value of h).
    """

    goal_position: ArrayLike  # [3]
    fov_sigma: float
    constraints: Mapping[str, Any]
    tau: float
    kappa: float
    h_out: float


@dataclass(frozen=True, kw_only=True)
class FilterSettings:
    """The filter's defaults stored with the artifact, and the metric of its way back into S.

    Attributes:
        alpha: CBF rate alpha (1/s), > 0.
        dt: control period (s), > 0: the integration step of the certificate.
        gamma: discrete-time decay in (0, 1]: the filter guarantees h(x+) >= (1 - gamma) h(x); None:
            min(1, alpha dt).
        rot_scale: metres per radian in the distance field's metric, > 0; None: mean position step / mean
            rotation step (a rotation step counts as a position step).
        recovery_speed: (linear m/s, angular rad/s) > 0, the speed at which the filter returns to S.
    """

    alpha: float
    dt: float
    gamma: float | None = None
    rot_scale: float | None = None
    recovery_speed: tuple[float, float] = (0.05, 0.25)


@dataclass(frozen=True, kw_only=True)
class ArtifactInfo:
    """Where the artifact came from (stored as attributes, JSON-able).

    Attributes:
        encoder_id: which visual encoder scored the views (e.g. checkpoint name).
        encoder_hash: content hash of that encoder.
        input_hashes: content hashes of the stage inputs, by name.
        params: the parameters that produced the grid.
        provenance: anything else worth keeping, e.g. git revision, stage name.
    """

    encoder_id: str = ""
    encoder_hash: str = ""
    input_hashes: Mapping[str, str] | None = None
    params: Mapping[str, Any] | None = None
    provenance: Mapping[str, Any] | None = None


@dataclass(frozen=True, kw_only=True)
class StorageOptions:
    """How the arrays are stored (none of this changes a value the runtime reads, except ``dtype``).

    Attributes:
        chunks: grid chunk shape [6]; None: :func:`default_chunks`.
        dtype: float dtype of rho, sdist, h and the components ("float32" or "float64").
        layout: "directory" (a zarr directory store) or "zip" (one zip file holding the same store).
        clevel: Blosc/zstd compression level.
    """

    chunks: tuple[int, ...] | None = None
    dtype: str | np.dtype = "float32"
    layout: Layout = "directory"
    clevel: int = 5


def write_safeset(
    path: str | Path,
    *,
    grid: SafeSetGrid,
    camera: Camera,
    scoring: ScoringSettings,
    filtering: FilterSettings,
    info: ArtifactInfo = ArtifactInfo(),
    storage: StorageOptions = StorageOptions(),
) -> Path:
    """Validate, complete and write a safe-set artifact atomically (temp path, then rename).

    The artifact holds what the runtime needs to evaluate ``h(pose) = min(FOV(pose) * rho(xi) - tau,
    kappa * m_low(pose))``: the grid of rho (0 off the support), the support mask, and the camera, goal and
    constraints for the closed-form FOV and m_low. The writer also computes h at every node (array ``h``,
    for inspection) and from its inside set {h_node >= 0} the signed distance field ``sdist`` the runtime
    follows back into S (:func:`signed_distance`, with rotations scaled by ``filtering.rot_scale``).

    Args:
        path: destination, e.g. ``artifacts/safeset.zarr`` (directory) or ``safeset.zarr.zip`` (zip).
        grid: the grid and its node values (:class:`SafeSetGrid`).
        camera: the policy camera (:class:`Camera`).
        scoring: the terms and thresholds of h (:class:`ScoringSettings`).
        filtering: the filter's defaults and recovery (:class:`FilterSettings`).
        info: encoder, input hashes, params and provenance (:class:`ArtifactInfo`).
        storage: chunks, dtype, layout and compression (:class:`StorageOptions`).

    Returns:
        ``path``.

    Raises:
        ConfigError: naming the bad field; also when no node is inside S (an empty safe set is not an
            artifact).
        ValueError: ``camera`` is not a :class:`Camera` (a programming error).
    """
    path = Path(path)
    layout = storage.layout
    if layout not in ("directory", "zip"):
        raise ConfigError(f"layout must be 'directory' or 'zip', got {layout!r}")
    dtype = np.dtype(storage.dtype)
    if dtype not in (np.float32, np.float64):
        raise ConfigError(f"dtype must be float32 or float64, got {dtype}")
    support_arr = np.asarray(grid.support)
    if support_arr.ndim != NDIM or support_arr.dtype != np.bool_:
        raise ConfigError(f"support must be a {NDIM}-D bool array, got {support_arr.dtype} {support_arr.shape}")
    shape = tuple(int(n) for n in support_arr.shape)
    axes = GridAxes.create(grid.lower, grid.step, shape)
    rho_arr = np.array(grid.rho, dtype=np.float64)  # a copy: masked below
    if rho_arr.shape != shape:
        raise ConfigError(f"rho must have shape {shape} (the support's), got {rho_arr.shape}")
    rho_arr[~support_arr] = 0.0
    if not np.all(np.isfinite(rho_arr)):
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(rho_arr))[0])
        raise ConfigError(f"rho is not finite at node {bad}")
    if rho_arr.min() < 0.0 or rho_arr.max() > 1.0:
        raise ConfigError(f"rho must be in [0, 1], got [{rho_arr.min()}, {rho_arr.max()}]")
    rho_arr = rho_arr.astype(dtype).astype(np.float64)  # h at the nodes from the values the runtime reads
    q = np.asarray(grid.reference_quat_xyzw, dtype=np.float64).ravel()
    if q.shape != (4,) or not np.all(np.isfinite(q)) or abs(np.linalg.norm(q) - 1) > QUAT_NORM_TOL:
        raise ConfigError(f"reference_quat_xyzw must be a finite unit quaternion (x, y, z, w), got {q.tolist()}")
    q = q / np.linalg.norm(q)
    if not isinstance(camera, Camera):
        raise ValueError(f"camera must be a Camera, got {type(camera).__name__}")
    cam = camera.to_dict()
    goal = np.asarray(scoring.goal_position, dtype=np.float64).ravel()
    if goal.shape != (3,) or not np.all(np.isfinite(goal)):
        raise ConfigError(f"goal_position must be 3 finite numbers, got {scoring.goal_position!r}")
    fov_sigma = _finite_scalar("fov_sigma", scoring.fov_sigma)
    if fov_sigma <= 0:
        raise ConfigError(f"fov_sigma must be > 0, got {fov_sigma}")
    cons = geometry.constraints_dict(scoring.constraints)
    tau, kappa = _finite_scalar("tau", scoring.tau), _finite_scalar("kappa", scoring.kappa)
    h_out = _finite_scalar("h_out", scoring.h_out)
    alpha, dt = _finite_scalar("alpha", filtering.alpha), _finite_scalar("dt", filtering.dt)
    if kappa <= 0:
        raise ConfigError(f"kappa must be > 0, got {kappa}")
    if h_out >= 0:
        raise ConfigError(f"h_out must be < 0 (outside the safe set), got {h_out}")
    if not (h_out < -tau and h_out <= -kappa):
        raise ConfigError(f"h_out={h_out} must be < -tau={-tau} and <= -kappa={-kappa}: outside is the lowest value")
    if alpha <= 0:
        raise ConfigError(f"alpha must be > 0, got {alpha}")
    if dt <= 0:
        raise ConfigError(f"dt must be > 0, got {dt}")
    gamma = min(1.0, alpha * dt) if filtering.gamma is None else _finite_scalar("gamma", filtering.gamma)
    if not 0 < gamma <= 1:
        raise ConfigError(f"gamma must be in (0, 1], got {gamma}")
    st = np.asarray(axes.step)
    rot_scale = (float(np.mean(st[:3]) / np.mean(st[3:])) if filtering.rot_scale is None
                 else _finite_scalar("rot_scale", filtering.rot_scale))
    if rot_scale <= 0:
        raise ConfigError(f"rot_scale must be > 0, got {rot_scale}")
    rs = tuple(_finite_scalar("recovery_speed", v) for v in np.ravel(filtering.recovery_speed))
    if len(rs) != 2 or min(rs) <= 0:
        raise ConfigError(f"recovery_speed must be two numbers > 0 (m/s, rad/s), got {filtering.recovery_speed!r}")
    comps: dict[str, np.ndarray] = {}
    for name, comp in (grid.components or {}).items():
        if not (isinstance(name, str) and name.isidentifier()) or name in REQUIRED_ARRAYS:
            raise ConfigError(f"component name {name!r} must be an identifier other than {REQUIRED_ARRAYS}")
        c = np.asarray(comp, dtype=np.float64)
        if c.shape != shape:
            raise ConfigError(f"component {name} must have shape {shape}, got {c.shape}")
        if not np.all(np.isfinite(c)):
            raise ConfigError(f"component {name} contains NaN or inf")
        comps[name] = c
    chunks = default_chunks(shape) if storage.chunks is None else tuple(int(c) for c in storage.chunks)
    if len(chunks) != NDIM or any(c < 1 for c in chunks):
        raise ConfigError(f"chunks must be {NDIM} positive integers, got {chunks}")

    h_node, _ = node_h(axes, rho_arr, support_arr, reference_quat_xyzw=q, camera=cam, goal_position=goal,
                       fov_sigma=fov_sigma, constraints=cons, tau=tau, kappa=kappa, h_out=h_out)
    inside = h_node >= 0
    if not inside.any():
        raise ConfigError(f"no node is inside the safe set (max h = {float(h_node.max()):.4g} at tau={tau}): "
                          "an empty safe set is not an artifact")
    sdist = signed_distance(inside, np.concatenate([st[:3], st[3:] * rot_scale]))

    arrays: dict[str, tuple[np.ndarray, tuple[int, ...], Any]] = {
        "rho": (rho_arr.astype(dtype), chunks, dtype.type(0)),
        "sdist": (sdist.astype(dtype), chunks, dtype.type(0)),
        "support": (support_arr, chunks, False),
        "h": (h_node.astype(dtype), chunks, dtype.type(h_out)),
    }
    for name, c in comps.items():
        arrays[name] = (c.astype(dtype), chunks, dtype.type(0))
    checksums = {name: array_checksum(a, ch, fill) for name, (a, ch, fill) in arrays.items()}
    attrs = _jsonable({
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "axes": axes.to_dict(),
        "state": "xi = (p, phi): p eef position in the world frame (m), phi = Log(R_ref^T R) (rad)",
        "model": MODEL,
        "conventions": conventions_dict(),
        "reference_quat_xyzw": q.tolist(),
        "camera": cam,
        "goal_position": goal.tolist(),
        "fov_sigma": fov_sigma,
        "constraints": cons,
        "tau": tau,
        "kappa": kappa,
        "h_out": h_out,
        "alpha": alpha,
        "dt": dt,
        "gamma": gamma,
        "rot_scale": rot_scale,
        "recovery_speed": list(rs),
        "components": sorted(comps),
        "support_nodes": int(support_arr.sum()),
        "inside_nodes": int(inside.sum()),
        "encoder": {"id": str(info.encoder_id), "hash": str(info.encoder_hash)},
        "input_hashes": dict(info.input_hashes or {}),
        "params": dict(info.params or {}),
        "provenance": dict(info.provenance or {}),
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "checksum_algorithm": CHECKSUM_ALGORITHM,
        "checksums": checksums,
    })

    with atomic_output(path) as tmp:
        if layout == "directory":
            _write_group(tmp, arrays, attrs, storage.clevel)
        else:
            staging = Path(tempfile.mkdtemp(prefix=".staging-", dir=tmp.parent))
            try:
                _write_group(staging / "g.zarr", arrays, attrs, storage.clevel)
                _zip_directory(staging / "g.zarr", tmp)
            finally:
                shutil.rmtree(staging, ignore_errors=True)
    return path


def _write_group(path: Path, arrays: Mapping[str, tuple[np.ndarray, tuple[int, ...], Any]],
                 attrs: dict[str, Any], clevel: int) -> None:
    from zarr.codecs import BloscCodec

    root = zarr.open_group(str(path), mode="w", zarr_format=3)
    for name, (data, chunks, fill) in arrays.items():
        root.create_array(
            name, data=data, chunks=chunks, fill_value=fill,
            compressors=BloscCodec(cname="zstd", clevel=clevel, shuffle="shuffle"),
            config={"write_empty_chunks": False},
        )
    root.attrs.update(attrs)


def _zip_directory(src: Path, dst: Path) -> None:
    # Chunks are already compressed: store them as they are, so the zip can be read without inflating.
    with zipfile.ZipFile(dst, mode="w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for dirpath, _, files in sorted(os.walk(src)):
            for fname in sorted(files):
                full = Path(dirpath) / fname
                zf.write(full, full.relative_to(src).as_posix())


# ----------------------------------------------------------------------------------------------------------
# Reader


@dataclass
class Artifact:
    """An open artifact: the zarr group, its validated attributes and where it came from."""

    path: Path
    layout: Layout
    group: Any  # zarr.Group
    attrs: dict[str, Any]
    axes: GridAxes
    stored_keys: frozenset[str]

    def array(self, name: str) -> Any:
        """The zarr array ``name``, raising :class:`ArtifactError` if it is absent."""
        try:
            return self.group[name]
        except KeyError:
            raise ArtifactError(f"array '{name}' is missing", path=self.path, key=name) from None

    def stored_chunks(self, name: str) -> list[tuple[int, ...]]:
        """Coordinates of the chunks of ``name`` present in the store, in C order."""
        arr = self.array(name)
        grid = chunk_grid_shape(arr.shape, arr.chunks)
        out = []
        for coords in itertools.product(*(range(n) for n in grid)):
            if f"{name}/{arr.metadata.encode_chunk_key(coords)}" in self.stored_keys:
                out.append(coords)
        return out

    def iter_chunks(self, name: str, coords: list[tuple[int, ...]] | None = None,
                    ) -> Iterator[tuple[tuple[int, ...], np.ndarray]]:
        """Yield (chunk coordinates, decoded data) for the given chunks of ``name`` (default: the stored
        ones), in C order.

        Chunks sharing their first coordinate are read together (one zarr call over their bounding
        box, so zarr decodes them concurrently); at most one such slab is in memory at a time.

        Raises:
            ArtifactError: if a chunk cannot be read or decoded (truncated or corrupt file).
        """
        arr = self.array(name)
        chunks, shape = tuple(arr.chunks), tuple(arr.shape)
        for _, group in itertools.groupby(self.stored_chunks(name) if coords is None else coords,
                                          key=lambda c: c[0]):
            cs = list(group)
            first = tuple(min(c[k] for c in cs) for k in range(len(shape)))
            last = tuple(max(c[k] for c in cs) for k in range(len(shape)))
            region = tuple(slice(a * s, min((b + 1) * s, n)) for a, b, s, n in zip(first, last, chunks, shape,
                                                                                      strict=True))
            try:
                slab = np.asarray(arr[region])
            except Exception as exc:  # codecs raise assorted types on truncated input
                raise ArtifactError(f"chunks {cs[0]}..{cs[-1]} of array '{name}' cannot be decoded, the artifact "
                                    f"is truncated or corrupt ({type(exc).__name__}: {exc})",
                                    path=self.path, key=name) from exc
            for c in cs:
                sub = tuple(slice((ck - fk) * s, min((ck - fk + 1) * s, n - fk * s))
                            for ck, fk, s, n in zip(c, first, chunks, shape, strict=True))
                yield c, slab[sub]

    def checksum_hasher(self, name: str) -> ChunkHasher:
        arr = self.array(name)
        return ChunkHasher(tuple(arr.shape), np.dtype(arr.dtype), tuple(arr.chunks), arr.fill_value)

    def check_checksum(self, name: str, digest: str) -> None:
        """Raise :class:`ArtifactError` unless ``digest`` matches the recorded checksum of ``name``."""
        expected = self.attrs.get("checksums", {}).get(name)
        if expected is None:
            raise ArtifactError(f"no checksum recorded for array '{name}'", path=self.path, key="checksums")
        if digest != expected:
            raise ArtifactError(f"checksum mismatch for array '{name}': stored chunks hash to {digest}, "
                                f"attributes say {expected} (missing, truncated or modified chunks)",
                                path=self.path, key=name)

    def verify(self, names: tuple[str, ...] | None = None) -> None:
        """Check the checksums of ``names`` (default: every array present), streaming chunk by chunk."""
        for name in self.array_names() if names is None else names:
            hasher = self.checksum_hasher(name)
            for coords, data in self.iter_chunks(name):
                hasher.update(coords, data)
            self.check_checksum(name, hasher.hexdigest())

    def read(self, name: str, verify: bool = True) -> np.ndarray:
        """The dense array ``name`` (all chunks decoded at once), its checksum checked with ``verify``.

        Raises:
            ArtifactError: if a chunk cannot be read or decoded (truncated or corrupt file), or the
                checksum does not match.
        """
        arr = self.array(name)
        try:
            data = np.asarray(arr[...])
        except Exception as exc:  # codecs raise assorted types on truncated input
            raise ArtifactError(f"array '{name}' cannot be decoded, the artifact is truncated or corrupt "
                                f"({type(exc).__name__}: {exc})", path=self.path, key=name) from exc
        if verify:
            self.check_checksum(name, array_checksum(data, tuple(arr.chunks), arr.fill_value))
        return data

    def array_names(self) -> tuple[str, ...]:
        """The arrays present: the required ones, then the components named in the attributes."""
        names = REQUIRED_ARRAYS + tuple(str(c) for c in self.attrs.get("components", []))
        return tuple(n for n in names if f"{n}/zarr.json" in self.stored_keys)


def _list_keys(path: Path, layout: Layout) -> frozenset[str]:
    if layout == "zip":
        with zipfile.ZipFile(path) as zf:
            return frozenset(n for n in zf.namelist() if not n.endswith("/"))
    root = str(path)
    keys = []
    for dirpath, _, files in os.walk(root):
        rel = os.path.relpath(dirpath, root).replace(os.sep, "/")
        prefix = "" if rel == "." else rel + "/"
        keys.extend(prefix + f for f in files)
    return frozenset(keys)


@contextlib.contextmanager
def open_artifact(path: str | Path) -> Iterator[Artifact]:
    """Open and validate an artifact's metadata (directory store or zip file); closes the store after.

    Checks the schema name and version, the axes and scalar attributes, and the shapes, dtypes and
    chunking of the arrays. It reads no chunk data: see :meth:`Artifact.verify`.

    Raises:
        ArtifactNotFoundError: if ``path`` does not exist.
        ArtifactError: if it is not a zarr v3 group, not a safe-set artifact, of an unsupported schema
            version, or inconsistent.
    """
    path = Path(path)
    if not path.exists():
        raise ArtifactNotFoundError("does not exist (the grid stage writes it: `dvc repro grid`)", path=path)
    store: Any
    layout: Layout
    if path.is_dir():
        layout = "directory"
        store = zarr.storage.LocalStore(path, read_only=True)
    elif zipfile.is_zipfile(path):
        layout = "zip"
        try:
            store = zarr.storage.ZipStore(path, mode="r")
        except (zipfile.BadZipFile, OSError) as exc:
            raise ArtifactError(f"unreadable zip file ({exc})", path=path) from exc
    else:
        raise ArtifactError("neither a zarr directory store nor a zip file (truncated zip?)", path=path)
    try:
        try:
            keys = _list_keys(path, layout)
        except (zipfile.BadZipFile, OSError) as exc:
            raise ArtifactError(f"cannot list the store ({exc})", path=path) from exc
        if "zarr.json" not in keys:
            raise ArtifactError("no zarr.json at the root: not a zarr v3 store", path=path)
        try:
            group = zarr.open_group(store, mode="r", zarr_format=3)
            attrs = dict(group.attrs)
        except Exception as exc:  # zarr raises assorted types for foreign or damaged metadata
            raise ArtifactError(f"not a readable zarr v3 group ({type(exc).__name__}: {exc})", path=path) from exc
        axes = _validate_attrs(attrs, path)
        art = Artifact(path=path, layout=layout, group=group, attrs=attrs, axes=axes, stored_keys=keys)
        _validate_arrays(art)
        yield art
    finally:
        with contextlib.suppress(Exception):
            store.close()


def _number(attrs: dict[str, Any], key: str, path: Path) -> float:
    v = attrs[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ArtifactError(f"must be a finite number, got {v!r}", path=path, key=key)
    return float(v)


def _validate_attrs(attrs: dict[str, Any], path: Path) -> GridAxes:
    schema = attrs.get("schema")
    if schema != SCHEMA:
        raise ArtifactError(f"not a safe-set artifact (schema={schema!r}, expected {SCHEMA!r})", path=path,
                            key="schema")
    version = attrs.get("schema_version")
    if version not in SUPPORTED_SCHEMA_VERSIONS:
        if version == 2:
            raise ArtifactError("schema v2 (a pinhole camera: no lens model beside K) is not supported: this runtime "
                                f"reads schema v{SCHEMA_VERSION} (the camera's lens model and distortion "
                                "coefficients stored with K); rebuild the artifact with `dvc repro grid`", path=path,
                                key="schema_version")
        if version == 1:
            raise ArtifactError("schema v1 (stored h and grad_h) is not supported: this runtime reads schema "
                                f"v{SCHEMA_VERSION} (rho on the grid, FOV and margins in closed form); rebuild the "
                                "artifact with `dvc repro grid`", path=path, key="schema_version")
        newer = isinstance(version, int) and version > max(SUPPORTED_SCHEMA_VERSIONS)
        hint = "; upgrade safeset" if newer else ""
        raise ArtifactError(f"schema_version {version!r} is not supported (this runtime reads "
                            f"{list(SUPPORTED_SCHEMA_VERSIONS)}){hint}", path=path, key="schema_version")
    for key in ("axes", "reference_quat_xyzw", "camera", "goal_position", "fov_sigma", "constraints", "tau", "kappa",
                "h_out", "alpha", "dt", "gamma", "rot_scale", "recovery_speed", "checksums", "conventions"):
        if key not in attrs:
            raise ArtifactError("attribute is missing", path=path, key=key)
    try:
        axes = GridAxes.from_dict(attrs["axes"])
    except (ConfigError, KeyError, TypeError, ValueError) as exc:
        raise ArtifactError(f"bad grid axes: {exc}", path=path, key="axes") from exc
    v = {key: _number(attrs, key, path) for key in ("tau", "kappa", "h_out", "alpha", "dt", "gamma", "rot_scale",
                                                       "fov_sigma")}
    if v["h_out"] >= 0 or not (v["h_out"] < -v["tau"] and v["h_out"] <= -v["kappa"]):
        raise ArtifactError(f"h_out must be < 0, < -tau and <= -kappa, got {attrs['h_out']}", path=path, key="h_out")
    for key in ("kappa", "alpha", "dt", "rot_scale", "fov_sigma"):
        if v[key] <= 0:
            raise ArtifactError(f"must be > 0, got {attrs[key]!r}", path=path, key=key)
    if not 0 < v["gamma"] <= 1:
        raise ArtifactError(f"must be in (0, 1], got {attrs['gamma']!r}", path=path, key="gamma")
    rs = attrs["recovery_speed"]
    if not (isinstance(rs, list) and len(rs) == 2 and all(isinstance(x, (int, float)) and x > 0 for x in rs)):
        raise ArtifactError(f"must be two numbers > 0, got {rs!r}", path=path, key="recovery_speed")
    cam = attrs["camera"]
    if isinstance(cam, Mapping) and not ("model" in cam and "D" in cam):
        raise ArtifactError(f"the camera lacks its lens ('model' and 'D'; schema v{SCHEMA_VERSION} stores them beside "
                            "K): rebuild the artifact with `dvc repro grid`", path=path, key="camera")
    try:
        Camera.from_dict(cam).to_dict()
        geometry.constraints_dict(attrs["constraints"])
    except (ConfigError, ValueError) as exc:  # numpy raises ValueError for a ragged K
        raise ArtifactError(str(exc), path=path, key="camera" if "camera" in str(exc) else "constraints") from exc
    goal = np.asarray(attrs["goal_position"], dtype=np.float64)
    if goal.shape != (3,) or not np.all(np.isfinite(goal)):
        raise ArtifactError(f"must be 3 finite numbers, got {attrs['goal_position']!r}", path=path,
                            key="goal_position")
    q = np.asarray(attrs["reference_quat_xyzw"], dtype=np.float64)
    if q.shape != (4,) or not np.all(np.isfinite(q)) or abs(np.linalg.norm(q) - 1) > QUAT_NORM_TOL:
        raise ArtifactError(f"not a unit quaternion: {attrs['reference_quat_xyzw']}", path=path,
                            key="reference_quat_xyzw")
    if attrs["conventions"].get("quaternion_order") != "xyzw":
        raise ArtifactError(f"unexpected quaternion order {attrs['conventions'].get('quaternion_order')!r}",
                            path=path, key="conventions")
    return axes


def _validate_arrays(art: Artifact) -> None:
    shape = art.axes.shape
    for name in REQUIRED_ARRAYS:
        if f"{name}/zarr.json" not in art.stored_keys:
            raise ArtifactError(f"array '{name}' is missing", path=art.path, key=name)
    for name in art.array_names():
        try:
            arr = art.group[name]
        except Exception as exc:
            raise ArtifactError(f"array '{name}' has unreadable metadata ({type(exc).__name__}: {exc})",
                                path=art.path, key=name) from exc
        if tuple(arr.shape) != shape:
            raise ArtifactError(f"array '{name}' has shape {tuple(arr.shape)}, expected {shape} from the axes",
                                path=art.path, key=name)
        kind = np.dtype(arr.dtype).kind
        if (name == "support") != (kind == "b") or kind not in "fb":
            raise ArtifactError(f"array '{name}' has unexpected dtype {arr.dtype}", path=art.path, key=name)
    h_arr = art.group["h"]
    if h_arr.fill_value != np.asarray(art.attrs["h_out"], dtype=h_arr.dtype):
        raise ArtifactError(f"h fill value {art.group['h'].fill_value} differs from h_out {art.attrs['h_out']}",
                            path=art.path, key="h")


def verify_artifact(path: str | Path) -> None:
    """Check an artifact's metadata and the checksum of every array; raise :class:`ArtifactError` if bad."""
    with open_artifact(path) as art:
        art.verify()
