"""RECOG: how familiar a view looks to the policy's frozen encoder, calibrated so that it means something.

D^2(z) = (z - mu)^T P (z - mu) with mu the mean and P the Ledoit-Wolf shrunk precision of the demo
frames' embeddings (never a plain inverse: with fewer frames than dimensions or correlated features
the sample covariance is singular). RECOG maps D^2 to (0, 1], monotone decreasing:

- ``loglogistic`` (default): log D^2 of the calibration views is modelled as logistic; RECOG is its
  survival function anchored so that the ``anchor_quantile`` of the calibration D^2 scores 0.5
  (anchor 0.95: the median calibration view scores ~0.95). Smooth, strictly decreasing, computed in log
  space (no underflow), floored at the smallest normal float32.
- ``chi2``: the survival function of a scaled chi-square fitted to the calibration D^2 by moments
  (a p-value: the median calibration view scores 0.5).
- ``paper``: exp(-D^2 / 2), the paper's formula; for a 64- or 512-d embedding in-distribution D^2 is
  about the dimension and this underflows (kept for comparison, floored like the others).

The calibration views are renders at the poses of the demo store's ``calib`` split (DESIGN.md corrections
4 and 9): candidate views are renders, so calibrating on renders removes the rendering gap from the score;
the statistics come from the ``train`` split and every reported number from the ``test`` split.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol, get_args

import numpy as np

from safeset.errors import MissingInputError, SafesetInputError

SCHEMA = "safeset.recog"
SCHEMA_VERSION = 1
Method = Literal["loglogistic", "chi2", "paper"]
METHODS: tuple[str, ...] = get_args(Method)
SCORE_FLOOR = float(np.finfo(np.float32).tiny)  # > 0 and exactly representable in float32
_MIN_LOG_SCALE = 1e-3
_KEYS = ("schema_version", "mean", "precision", "shrinkage", "n_fit", "calibration_method", "calibration_params",
         "encoder", "extra")


class RecogFileError(SafesetInputError):
    """A RECOG statistics file that is not one, is newer than this code, is inconsistent, or belongs to other
    encoder weights; the message names the file (and key) or the encoder."""


@dataclass
class GaussianStats:
    """Mean and shrunk precision of an embedding distribution."""

    mean: np.ndarray  # [D] float64
    precision: np.ndarray  # [D, D] float64, symmetric positive definite
    shrinkage: float  # Ledoit-Wolf shrinkage coefficient in [0, 1]
    n: int  # number of embeddings fitted


def fit_gaussian(emb: np.ndarray) -> GaussianStats:
    """Mean and Ledoit-Wolf shrunk precision of embeddings [N, D] (scikit-learn; N >= 2).

    Raises:
        ValueError: fewer than two embeddings, non-finite values, or zero variance in every dimension.
    """
    from sklearn.covariance import LedoitWolf

    emb = np.asarray(emb, np.float64)
    if emb.ndim != 2 or emb.shape[0] < 2:
        raise ValueError(f"need at least 2 embeddings [N, D] to fit a Gaussian, got shape {emb.shape}")
    if not np.all(np.isfinite(emb)):
        raise ValueError("embeddings contain NaN or inf")
    if float(np.var(emb, axis=0).sum()) <= 1e-20:
        raise ValueError(f"all {emb.shape[0]} embeddings are identical (zero variance): the encoder sees no "
                         "difference between the frames (images too small for it?)")
    lw = LedoitWolf(store_precision=True, assume_centered=False).fit(emb)
    precision = 0.5 * (lw.precision_ + lw.precision_.T)
    return GaussianStats(mean=lw.location_.copy(), precision=precision, shrinkage=float(lw.shrinkage_),
                         n=int(emb.shape[0]))


def mahalanobis_sq(emb: np.ndarray, mean: np.ndarray, precision: np.ndarray) -> np.ndarray:
    """D^2 [B] (float64, >= 0) of embeddings [B, D] under ``mean`` [D] and ``precision`` [D, D]."""
    emb = np.asarray(emb, np.float64)
    if emb.ndim != 2 or emb.shape[1] != mean.shape[0]:
        raise ValueError(f"embeddings must be [B, {mean.shape[0]}], got shape {emb.shape}")
    diff = emb - mean
    return np.maximum(np.einsum("bi,ij,bj->b", diff, precision, diff), 0.0)


@dataclass
class Calibration:
    """A monotone decreasing map D^2 -> (0, 1]."""

    method: Method
    params: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"recog method must be one of {list(METHODS)}, got {self.method!r}")

    def log_score(self, d2: np.ndarray) -> np.ndarray:
        """log RECOG [B] (float64, <= 0) before the floor."""
        d2 = np.maximum(np.asarray(d2, np.float64), 0.0)
        if self.method == "paper":
            return -0.5 * d2
        if self.method == "loglogistic":
            with np.errstate(divide="ignore"):
                z = (np.log(d2) - self.params["log_loc"]) / self.params["log_scale"]
            return -np.logaddexp(0.0, z)  # log of 1 / (1 + e^z), stable for any z (z = -inf gives 0)
        from scipy.stats import chi2

        return np.minimum(chi2.logsf(d2 / self.params["scale"], self.params["dof"]), 0.0)

    def score64(self, d2: np.ndarray) -> np.ndarray:
        """RECOG [B] in float64, in [SCORE_FLOOR, 1]."""
        return np.clip(np.exp(self.log_score(d2)), SCORE_FLOOR, 1.0)

    def score(self, d2: np.ndarray) -> np.ndarray:
        """RECOG [B] as float32 in (0, 1]: never 0, even for D^2 far beyond anything seen."""
        return self.score64(d2).astype(np.float32)


def calibrate(d2_cal: np.ndarray, method: str = "loglogistic", anchor_quantile: float = 0.95) -> Calibration:
    """Fit the D^2 -> RECOG map to calibration D^2 values [M] (calib views; M >= 2 except for ``paper``)."""
    d2_cal = np.asarray(d2_cal, np.float64).ravel()
    if method == "paper":
        return Calibration("paper", {})
    if d2_cal.size < 2 or not np.all(np.isfinite(d2_cal)):
        raise ValueError(f"calibration needs >= 2 finite D^2 values, got {d2_cal.size}")
    if not 0.0 < anchor_quantile < 1.0:
        raise ValueError(f"anchor_quantile must be in (0, 1), got {anchor_quantile}")
    if method == "loglogistic":
        u = np.log(np.maximum(d2_cal, 1e-12))
        q25, q75 = np.quantile(u, [0.25, 0.75])
        # Logistic quantiles: Q(p) = loc + s * log(p / (1 - p)), so the IQR is 2 s log 3.
        scale = max((q75 - q25) / (2.0 * np.log(3.0)), _MIN_LOG_SCALE)
        return Calibration("loglogistic", {"log_loc": float(np.quantile(u, anchor_quantile)),
                                           "log_scale": float(scale), "anchor_quantile": float(anchor_quantile)})
    if method == "chi2":
        m, v = float(d2_cal.mean()), float(max(d2_cal.var(ddof=1), 1e-12))
        return Calibration("chi2", {"scale": v / (2.0 * m), "dof": 2.0 * m * m / v})
    raise ValueError(f"recog method must be one of {list(METHODS)}, got {method!r}")


@dataclass
class Recog:
    """Embedding statistics + calibration, with the identity of the encoder that produced them.

    ``static_mask``/``static_fill`` (optional) describe the pixels that are the same in every demo frame
    (the gripper of a wrist camera); :meth:`composite` pastes them into renders, which lack them.
    """

    stats: GaussianStats
    calibration: Calibration
    encoder: dict[str, Any]  # encoder_id, weights_hash, tap, dim, spec, preprocess
    static_mask: np.ndarray | None = None  # [H, W] bool
    static_fill: np.ndarray | None = None  # [H, W, 3] uint8
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def dim(self) -> int:
        return int(self.stats.mean.shape[0])

    def d2(self, emb: np.ndarray) -> np.ndarray:
        """Squared Mahalanobis distance [B] (float64) of embeddings [B, D]."""
        return mahalanobis_sq(emb, self.stats.mean, self.stats.precision)

    def score(self, emb: np.ndarray) -> np.ndarray:
        """Calibrated RECOG [B] in (0, 1] (float32) of embeddings [B, D]."""
        return self.calibration.score(self.d2(emb))

    def composite(self, images: np.ndarray) -> np.ndarray:
        """Renders [B, H, W, 3] uint8 with the demo frames' static pixels pasted in (a copy)."""
        images = np.asarray(images)
        if self.static_mask is None or not self.static_mask.any():
            return images
        if images.shape[1:3] != self.static_mask.shape:
            raise ValueError(f"images are {images.shape[1:3]} but the static mask is {self.static_mask.shape}")
        out = images.copy()
        out[:, self.static_mask] = self.static_fill[self.static_mask]
        return out

    def load_encoder(self, renders: bool = True) -> Any:
        """The encoder these statistics belong to; raises if its weights changed since.

        Args:
            renders: return a :class:`RenderedViewEncoder` (composites the static demo pixels into each view
                before embedding, as the calibration did); False: the plain encoder, for real frames.
        """
        from pipeline.encoders import EncoderSpec, load_encoder

        enc = load_encoder(EncoderSpec.from_dict(self.encoder["spec"]))
        if enc.weights_hash != self.encoder["weights_hash"]:
            raise RecogFileError(f"encoder '{enc.encoder_id}': weights hash {enc.weights_hash[:12]} differs from the "
                                 f"one the RECOG statistics were computed with ({self.encoder['weights_hash'][:12]})")
        return RenderedViewEncoder(enc, self) if renders else enc

    def score_views(self, renders: np.ndarray, encoder: Any = None, batch_size: int = 64) -> np.ndarray:
        """RECOG [B] of rendered views [B, H, W, 3] uint8: composite, embed, score."""
        encoder = encoder or self.load_encoder(renders=False)
        return self.score(encoder.embed(self.composite(renders), batch_size=batch_size))

    def save(self, path: str | Path) -> Path:
        """Write an ``.npz`` (no pickles: strings are stored as unicode arrays)."""
        from pipeline.io import atomic_output, to_jsonable

        path = Path(path)
        arrays: dict[str, Any] = {
            "schema": np.array(SCHEMA), "schema_version": np.array(SCHEMA_VERSION),
            "mean": self.stats.mean, "precision": self.stats.precision,
            "shrinkage": np.array(self.stats.shrinkage), "n_fit": np.array(self.stats.n),
            "dimension": np.array(self.dim),
            "calibration_method": np.array(self.calibration.method),
            "calibration_params": np.array(json.dumps(self.calibration.params, sort_keys=True)),
            "encoder_id": np.array(self.encoder["encoder_id"]), "weights_hash": np.array(self.encoder["weights_hash"]),
            "tap": np.array(self.encoder["tap"]),
            "encoder": np.array(json.dumps(to_jsonable(self.encoder), sort_keys=True)),
            "extra": np.array(json.dumps(to_jsonable(self.extra), sort_keys=True)),
        }
        if self.static_mask is not None:
            arrays["static_mask"], arrays["static_fill"] = self.static_mask, self.static_fill
        with atomic_output(path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
        return path


def load_recog(path: str | Path) -> Recog:
    """Read the statistics file written by :meth:`Recog.save` (``artifacts/embed/recog.npz``).

    Raises:
        MissingInputError: the file does not exist.
        RecogFileError: it is not a RECOG statistics file, is newer than this code or is inconsistent.
    """
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"RECOG statistics file '{path}' does not exist")
    try:
        npz = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:  # not an .npz, or one cut short
        raise RecogFileError(f"file '{path}': not a readable .npz file ({exc})") from exc
    if not isinstance(npz, np.lib.npyio.NpzFile):  # a single .npy array
        raise RecogFileError(f"file '{path}': not a {SCHEMA} file (an .npy array, not an .npz archive)")
    with npz as z:
        if "schema" not in z or str(z["schema"]) != SCHEMA:
            raise RecogFileError(f"file '{path}': not a {SCHEMA} file")
        missing = [k for k in _KEYS if k not in z]
        if missing:
            raise RecogFileError(f"file '{path}': key(s) {missing} are missing")
        if int(z["schema_version"]) > SCHEMA_VERSION:
            raise RecogFileError(f"file '{path}': schema_version {int(z['schema_version'])} is newer than "
                                 f"{SCHEMA_VERSION}")
        stats = GaussianStats(mean=z["mean"].astype(np.float64), precision=z["precision"].astype(np.float64),
                              shrinkage=float(z["shrinkage"]), n=int(z["n_fit"]))
        if stats.precision.shape != (stats.mean.shape[0],) * 2:
            raise RecogFileError(f"file '{path}', key 'precision': shape {stats.precision.shape} does not match "
                                 f"mean {stats.mean.shape}")
        if str(z["calibration_method"]) not in METHODS:
            raise RecogFileError(f"file '{path}', key 'calibration_method': {str(z['calibration_method'])!r} is not "
                                 f"one of {list(METHODS)}")
        cal = Calibration(str(z["calibration_method"]), json.loads(str(z["calibration_params"])))
        mask = z["static_mask"].astype(bool) if "static_mask" in z else None
        fill = z["static_fill"].astype(np.uint8) if "static_fill" in z else None
        return Recog(stats=stats, calibration=cal, encoder=json.loads(str(z["encoder"])), static_mask=mask,
                     static_fill=fill, extra=json.loads(str(z["extra"])))


def auroc(neg: np.ndarray, pos: np.ndarray) -> float:
    """Area under the ROC curve of a score that should be higher for ``pos`` [P] than for ``neg`` [N]."""
    from sklearn.metrics import roc_auc_score

    neg, pos = np.asarray(neg, np.float64).ravel(), np.asarray(pos, np.float64).ravel()
    if neg.size == 0 or pos.size == 0:
        raise ValueError(f"AUROC needs both classes, got {neg.size} negatives and {pos.size} positives")
    return float(roc_auc_score(np.r_[np.zeros(neg.size), np.ones(pos.size)], np.r_[neg, pos]))


def static_pixels(images: np.ndarray, std_max: float = 3.0, min_frames: int = 10
                  ) -> tuple[np.ndarray, np.ndarray] | None:
    """Pixels that barely change over a moving camera's frames [N, H, W, 3]: (mask [H, W], fill [H, W, 3]).

    None when there are too few frames to tell static from merely uniform.
    """
    images = np.asarray(images)
    if images.shape[0] < min_frames:
        return None
    sub = _frame_subset(images)
    mask = sub.std(axis=0).max(axis=-1) <= std_max
    return mask, _median(sub)


def median_fill(images: np.ndarray, min_frames: int = 10) -> np.ndarray | None:
    """The per-pixel median [H, W, 3] uint8 of a moving camera's frames [N, H, W, 3] (what :func:`static_pixels`
    fills its mask with); None when there are fewer than ``min_frames`` frames."""
    images = np.asarray(images)
    return None if images.shape[0] < min_frames else _median(_frame_subset(images))


def _frame_subset(images: np.ndarray) -> np.ndarray:
    # A strided subset keeps memory small; the gripper is static in every frame anyway.
    return images[:: max(1, images.shape[0] // 200)].astype(np.float32)


def _median(sub: np.ndarray) -> np.ndarray:
    return np.median(sub, axis=0).round().clip(0, 255).astype(np.uint8)


class RenderedViewEncoder:
    """An encoder for rendered views: pastes the demo frames' static pixels in, then embeds.

    It has the wrapped :class:`~pipeline.encoders.Encoder`'s ``encoder_id``, ``weights_hash``, ``tap``
    and ``dim``, so stages use it in place of the plain encoder for renders.
    """

    def __init__(self, encoder: Any, recog: Recog) -> None:
        self.encoder, self.recog = encoder, recog

    def __getattr__(self, name: str) -> Any:
        return getattr(self.encoder, name)

    def embed(self, images: np.ndarray, batch_size: int = 64, progress: bool = False) -> np.ndarray:
        """Embeddings [B, D] float32 of rendered views [B, H, W, 3] uint8."""
        return self.encoder.embed(self.recog.composite(images), batch_size=batch_size, progress=progress)


# ------------------------------------------------------------------------- views for calibration checks


class Renderer(Protocol):
    """What the embed stage renders with: the splat, or the synthetic scene's ground truth."""

    def render_uint8(self, world_from_cam: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
        """uint8 RGB [B, H, W, 3] of camera poses [B, 4, 4] (OpenCV axes)."""
        ...


class GroundTruthRenderer:
    """The synthetic scene's ray caster behind the :class:`Renderer` protocol (without the gripper, as a
    splat of the scene would be).

    ``camera``: the policy camera's lens (a :class:`safeset.camera.CameraModel`; K and size are then its own):
    the ray caster casts each pixel's own lens ray, so a fisheye's views are a fisheye's. None, or a lens that
    does not distort: the pinhole of the K given to :meth:`render_uint8`.
    """

    def __init__(self, scene_cfg: dict[str, Any], supersample: int = 1, chunk: int = 32, camera: Any = None) -> None:
        from pipeline.synthetic import SceneConfig, TabletopScene

        self.scene = TabletopScene(SceneConfig.from_dict(scene_cfg), eef_from_cam=None, gripper_in_view=False)
        self.supersample, self.chunk = int(supersample), int(chunk)
        self.camera = None if camera is None or camera.is_pinhole else camera

    def render_uint8(self, world_from_cam: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
        poses = np.asarray(world_from_cam, np.float64).reshape(-1, 4, 4)
        out = [self.scene.render(poses[i:i + self.chunk], K, width, height, self.supersample, camera=self.camera).rgb
               for i in range(0, poses.shape[0], self.chunk)]
        return np.concatenate(out) if out else np.zeros((0, height, width, 3), np.uint8)


def rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Angle (rad) between rotations R_a [..., 3, 3] and R_b [..., 3, 3] (broadcasting)."""
    tr = np.einsum("...ji,...ji->...", R_a, R_b)  # trace(R_a^T R_b)
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def perturbed_poses(rng: np.random.Generator,
                    seeds: np.ndarray,  # [N, 4, 4] world_from_eef to perturb (test demo poses)
                    demo_poses: np.ndarray,  # [M, 4, 4] every demo world_from_eef
                    n: int, rotation_deg: tuple[float, float] = (30.0, 60.0),
                    translation_m: tuple[float, float] = (0.15, 0.25),
                    min_z: float | None = None, eef_from_cam: np.ndarray | None = None, max_tries: int = 200
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Strongly perturbed eef poses: far from *every* demo pose, not just from their seed.

    Half are seeds rotated about a random axis through the eef origin by an angle in ``rotation_deg``,
    half are seeds moved in a random direction by a distance in ``translation_m``. A sample is kept only if
    for every demo pose it is at least ``rotation_deg[0]`` away in rotation or ``translation_m[0]`` away
    in position (so it is no demo view in disguise), and the camera (``eef_from_cam`` [4, 4] given) or the
    eef is at height ``min_z`` or above (no views from inside the table).

    Returns:
        poses [n', 4, 4] (n' <= n when samples ran out of tries) and kind [n'] (0 rotation, 1 translation).
    """
    from safeset.conventions import so3_exp

    rot_min, trans_min = np.deg2rad(rotation_deg[0]), translation_m[0]
    out, kinds = [], []
    for i in range(n):
        kind = i % 2
        for _ in range(max_tries):
            T = seeds[rng.integers(len(seeds))].copy()
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            if kind == 0:
                T[:3, :3] = T[:3, :3] @ so3_exp(axis * np.deg2rad(rng.uniform(*rotation_deg)))
            else:
                T[:3, 3] = T[:3, 3] + axis * rng.uniform(*translation_m)
            if min_z is not None:
                z = (T @ eef_from_cam)[2, 3] if eef_from_cam is not None else T[2, 3]
                if z < min_z:
                    continue
            far_pos = np.linalg.norm(demo_poses[:, :3, 3] - T[:3, 3], axis=1) >= trans_min
            far_rot = rotation_angle(demo_poses[:, :3, :3], T[:3, :3]) >= rot_min
            if np.all(far_pos | far_rot):
                out.append(T)
                kinds.append(kind)
                break
    if not out:
        return np.zeros((0, 4, 4)), np.zeros(0, int)
    return np.stack(out), np.asarray(kinds, int)


def lattice_step_poses(rng: np.random.Generator,
                       seeds: np.ndarray,  # [N, 4, 4] world_from_eef to step from (test demo poses)
                       R_ref: np.ndarray,  # [3, 3] the grid's reference orientation
                       n: int, steps: int, pos_step: float, rot_step_deg: float,
                       min_z: float | None = None, eef_from_cam: np.ndarray | None = None, max_tries: int = 50
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Eef poses ``steps`` lattice steps from a seed along one grid axis: the hard negatives of the AUROC.

    In the grid coordinates xi = (p, Log(R_ref^T R)) of the score stage, a seed's xi moves by
    ``steps * pos_step`` along one of the three position axes (half the samples, kind 1) or by
    ``steps * rot_step_deg`` along one of the three rotation axes (the other half, kind 0), with a random
    sign: the views the grid's neighbouring nodes would see. Unlike :func:`perturbed_poses` they are not
    kept away from the other demo poses: how well D^2 separates them is exactly the question. Samples
    whose camera (``eef_from_cam`` [4, 4] given) or eef is below ``min_z`` are redrawn.

    Returns:
        poses [n', 4, 4] (n' <= n when samples ran out of tries) and kind [n'] (0 rotation, 1 translation).
    """
    from pipeline.candidates import pose_to_xi, xi_to_pose

    if steps < 1 or not pos_step > 0 or not rot_step_deg > 0:
        raise ValueError(f"need steps >= 1 and positive lattice steps, got {steps}, {pos_step}, {rot_step_deg}")
    seeds_xi = pose_to_xi(seeds, R_ref)
    out, kinds = [], []
    for i in range(n):
        kind = (i + 1) % 2  # 1 (moved) first, like perturbed_poses' alternation
        for _ in range(max_tries):
            xi = seeds_xi[rng.integers(len(seeds_xi))].copy()
            axis = int(rng.integers(3)) + (0 if kind == 1 else 3)
            delta = steps * (pos_step if kind == 1 else np.deg2rad(rot_step_deg))
            xi[axis] += delta if rng.random() < 0.5 else -delta
            T = xi_to_pose(xi, R_ref)[0]
            if min_z is not None:
                z = (T @ eef_from_cam)[2, 3] if eef_from_cam is not None else T[2, 3]
                if z < min_z:
                    continue
            out.append(T)
            kinds.append(kind)
            break
    if not out:
        return np.zeros((0, 4, 4)), np.zeros(0, int)
    return np.stack(out), np.asarray(kinds, int)
