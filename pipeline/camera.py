"""Image operations on the camera models of :mod:`safeset.camera`, with OpenCV.

- :func:`camera_from_ros`: a :class:`~safeset.camera.CameraModel` from a ROS ``CameraInfo``'s distortion model.
- :func:`pixel_rays`: the camera-frame ray (z = 1) through every pixel centre (the ray caster casts them).
- :func:`undistorted_pinhole` + :func:`undistort_images`: the pinhole the pipeline's geometry runs in (SfM, the
  splat's training frames) and the frames resampled into it.
- :class:`DistortingRenderer`: renders through the camera's model from any pinhole renderer (a wider pinhole
  view, then ``cv2.remap`` into the distorted image), so the encoder sees the images the policy sees.

Convention: pixel coordinates put the first pixel's top-left corner at (0, 0) (see :mod:`safeset.camera`);
``cv2.remap`` indexes pixels by their centres, so its maps are shifted by 0.5.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.images import as_numpy, to_uint8
from safeset.camera import CameraModel
from safeset.errors import ConfigError

ROS_MODELS = {"": "pinhole", "none": "pinhole", "pinhole": "pinhole", "plumb_bob": "opencv",
              "rational_polynomial": "opencv", "equidistant": "fisheye", "fisheye": "fisheye"}
"""ROS ``sensor_msgs/CameraInfo.distortion_model`` -> safeset model."""
_CRITERIA = (3, 100, 1e-12)  # cv2.TERM_CRITERIA_COUNT | EPS: undistortion to 1e-12 in normalized coordinates


def camera_from_ros(distortion_model: str | None, D: list[float] | None, K: np.ndarray, width: int, height: int,
                    where: str = "CameraInfo") -> CameraModel:
    """The camera of a ROS ``CameraInfo`` (``plumb_bob`` / ``rational_polynomial`` -> opencv, ``equidistant``
    -> fisheye; an empty model with all-zero D -> pinhole).

    Raises:
        ConfigError: an unknown distortion model, or non-zero D without a model (never a silent pinhole).
    """
    name = (distortion_model or "").strip().lower()
    D = [float(d) for d in (D or [])]
    if name not in ROS_MODELS:
        raise ConfigError(f"{where}: distortion_model {distortion_model!r} is not supported (supported: "
                          f"{', '.join(sorted(k for k in ROS_MODELS if k))})")
    model = ROS_MODELS[name]
    if model == "pinhole":
        if any(D):
            raise ConfigError(f"{where}: non-zero distortion D={D} without a distortion_model: name the model "
                              "(plumb_bob, rational_polynomial or equidistant)")
        D = []
    elif model == "opencv" and len(D) > 8:
        if any(D[8:]):
            raise ConfigError(f"{where}: {name} with {len(D)} coefficients: only k1, k2, p1, p2, k3, k4, k5, k6 "
                              f"are supported, got D={D}")
        D = D[:8]
    try:
        return CameraModel(K=np.asarray(K, np.float64), width=width, height=height, model=model, D=tuple(D))
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from exc


def _cv_K_D(cam: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    return cam.K.astype(np.float64), np.asarray(cam.D, np.float64)


def undistort_points(cam: CameraModel, uv: np.ndarray, tol_px: float = 1e-3) -> np.ndarray:
    """Undistorted normalized coordinates [N, 2] of pixels uv [N, 2] (OpenCV's iterative inverse).

    NaN for a pixel the model cannot reach (its inverse does not project back within ``tol_px``: beyond the
    radius where a polynomial model folds back, see :attr:`~safeset.camera.CameraModel.max_radius`).
    """
    import cv2

    flat = np.asarray(uv, np.float64).reshape(-1, 2)
    if cam.is_pinhole:
        Kinv = np.linalg.inv(cam.K)
        return flat @ Kinv[:2, :2].T + Kinv[:2, 2]
    K, D = _cv_K_D(cam)
    src = np.ascontiguousarray(flat.reshape(-1, 1, 2))
    if cam.model == "fisheye":
        xy = cv2.fisheye.undistortPoints(src, K, D, criteria=_CRITERIA).reshape(-1, 2)
    else:
        xy = cv2.undistortPointsIter(src, K, D, None, None, _CRITERIA).reshape(-1, 2)
    back, valid = cam.project(np.concatenate([xy, np.ones((len(xy), 1))], axis=1))
    ok = valid & (np.linalg.norm(back - flat, axis=1) <= tol_px)
    xy[~ok] = np.nan
    return xy


def pixel_rays(cam: CameraModel, ox: float = 0.5, oy: float = 0.5) -> np.ndarray:
    """Camera-frame directions [H, W, 3] with z = 1 through each pixel at offset (ox, oy) from its corner."""
    u, v = np.meshgrid(np.arange(cam.width) + ox, np.arange(cam.height) + oy)
    xy = undistort_points(cam, np.stack([u.ravel(), v.ravel()], axis=1))
    return np.concatenate([xy, np.ones((len(xy), 1))], axis=1).reshape(cam.height, cam.width, 3)


def undistorted_pinhole(cam: CameraModel) -> CameraModel:
    """The pinhole, of the same size, that the pipeline's geometry runs in for ``cam``: ``cam`` itself when it
    does not distort; else OpenCV's new camera matrix with every pixel inside the distorted image
    (``getOptimalNewCameraMatrix(alpha=0)``, ``fisheye.estimateNewCameraMatrixForUndistortRectify(balance=0)``),
    its principal point at the image centre."""
    import cv2

    if cam.is_pinhole:
        return CameraModel(K=cam.K, width=cam.width, height=cam.height)
    K, D = _cv_K_D(cam)
    size = (cam.width, cam.height)
    if cam.model == "fisheye":
        Kn = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(K, D, size, np.eye(3), balance=0.0)
    else:
        Kn, _ = cv2.getOptimalNewCameraMatrix(K, D, size, 0.0, size, centerPrincipalPoint=True)
    return CameraModel(K=np.asarray(Kn, np.float64), width=cam.width, height=cam.height)


def _remap(images: np.ndarray, mx: np.ndarray, my: np.ndarray, nearest: bool) -> np.ndarray:
    import cv2

    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    mx, my = mx.astype(np.float32), my.astype(np.float32)
    out = [cv2.remap(np.ascontiguousarray(im), mx, my, interp, borderMode=cv2.BORDER_REPLICATE) for im in images]
    return np.stack(out) if out else np.zeros((0, *mx.shape, *images.shape[3:]), images.dtype)


def undistort_images(images: np.ndarray, cam: CameraModel, target: CameraModel, nearest: bool = False
                     ) -> np.ndarray:
    """Frames [T, H, W(, C)] of ``cam`` resampled into the pinhole ``target`` (bilinear; ``nearest`` for masks
    and labels)."""
    if not target.is_pinhole:
        raise ConfigError(f"undistort_images needs a pinhole target, got {target.model}")
    if cam.is_pinhole and cam == CameraModel(K=target.K, width=target.width, height=target.height):
        return np.asarray(images).copy()
    # Each target pixel centre -> its ray -> the source camera's pixel.
    u, v = np.meshgrid(np.arange(target.width) + 0.5, np.arange(target.height) + 0.5)
    Kinv = np.linalg.inv(target.K)
    xy = np.stack([u.ravel(), v.ravel()], 1) @ Kinv[:2, :2].T + Kinv[:2, 2]
    uv, valid = cam.project(np.concatenate([xy, np.ones((len(xy), 1))], axis=1))
    uv[~valid] = -1e6
    mx = uv[:, 0].reshape(target.height, target.width) - 0.5
    my = uv[:, 1].reshape(target.height, target.width) - 0.5
    return _remap(np.asarray(images), mx, my, nearest)


def covering_pinhole(cam: CameraModel, max_scale: float = 4.0) -> CameraModel:
    """A pinhole with ``cam``'s focal lengths whose image holds the ray of every pixel of ``cam`` (a border of
    one pixel), for rendering a view that :class:`DistortingRenderer` then distorts.

    Raises:
        ConfigError: when that pinhole would exceed ``max_scale`` times ``cam``'s size (a lens too wide for one
            pinhole view).
    """
    if cam.is_pinhole:
        return CameraModel(K=cam.K, width=cam.width, height=cam.height)
    rays = pixel_rays(cam, 0.0, 0.0)  # corners of the pixels: with the far edge below, every pixel's extent
    far = pixel_rays(cam, 1.0, 1.0)
    xy = np.concatenate([rays.reshape(-1, 3), far.reshape(-1, 3)])[:, :2]
    if not np.all(np.isfinite(xy)):
        raise ConfigError(f"the {cam.model} model (D={list(cam.D)}) does not reach every pixel of its "
                          f"{cam.width} x {cam.height} image (it folds back at radius {cam.max_radius:.3f}): "
                          "check the distortion coefficients")
    fx, fy = cam.K[0, 0], cam.K[1, 1]
    u_lo, u_hi = fx * xy[:, 0].min() - 1, fx * xy[:, 0].max() + 1
    v_lo, v_hi = fy * xy[:, 1].min() - 1, fy * xy[:, 1].max() + 1
    W, H = int(np.ceil(u_hi - u_lo)), int(np.ceil(v_hi - v_lo))
    if max(W / cam.width, H / cam.height) > max_scale:
        raise ConfigError(f"the {cam.model} lens (D={list(cam.D)}) needs a {W} x {H} pinhole view to render its "
                          f"{cam.width} x {cam.height} image (over {max_scale:g}x): too wide for one pinhole render")
    K = np.array([[fx, 0.0, -u_lo], [0.0, fy, -v_lo], [0.0, 0.0, 1.0]])
    return CameraModel(K=K, width=W, height=H)


@dataclass
class _Render:
    rgb: np.ndarray  # [B, H, W, 3]
    depth: np.ndarray  # [B, H, W]


class DistortingRenderer:
    """Renders ``camera``'s images (its lens model) from a pinhole ``renderer``.

    ``render(world_from_cam, K, width, height)`` (the :class:`pipeline.views.Renderer` protocol) renders the
    :func:`covering_pinhole` view with ``renderer`` and resamples it into ``camera``'s pixels (bilinear for
    colour, nearest for depth, which stays the z-depth in the camera frame). ``K``, ``width`` and ``height``
    must be ``camera``'s: the lens is fixed.
    """

    def __init__(self, renderer: Any, camera: CameraModel, max_scale: float = 4.0) -> None:
        self.renderer, self.camera = renderer, camera
        self.pinhole = covering_pinhole(camera, max_scale)
        rays = pixel_rays(camera).reshape(-1, 3)
        uv = rays @ self.pinhole.K.T
        self._mx = uv[:, 0].reshape(camera.height, camera.width) - 0.5
        self._my = uv[:, 1].reshape(camera.height, camera.width) - 0.5

    def render(self, world_from_cam: np.ndarray, K: np.ndarray | None = None, width: int | None = None,
               height: int | None = None) -> _Render:
        self.camera.check(K, width, height, where="DistortingRenderer")
        poses = world_from_cam if np.ndim(world_from_cam) == 3 else np.asarray(world_from_cam)[None]
        out = self.renderer.render(poses, self.pinhole.K, self.pinhole.width, self.pinhole.height)
        rgb = as_numpy(out.rgb)
        if rgb.ndim == 3:
            rgb = rgb[None]
        depth = as_numpy(out.depth).reshape(len(rgb), self.pinhole.height, self.pinhole.width)
        return _Render(rgb=_remap(rgb, self._mx, self._my, nearest=False),
                       depth=_remap(depth.astype(np.float32), self._mx, self._my, nearest=True))

    @property
    def depth_toward(self) -> Callable[..., np.ndarray] | None:
        """The pinhole renderer's ``depth_toward`` (the first surface on each camera's ray through a point),
        asked through the covering pinhole: the ray is the same through any lens. None when it has none."""
        inner = getattr(self.renderer, "depth_toward", None)
        if inner is None:
            return None
        pin = self.pinhole

        def toward(world_from_cam: np.ndarray, point: np.ndarray, K: np.ndarray | None = None,
                   width: int | None = None, height: int | None = None) -> np.ndarray:
            self.camera.check(K, width, height, where="DistortingRenderer.depth_toward")
            return inner(world_from_cam, point, pin.K, pin.width, pin.height)

        return toward

    def render_uint8(self, world_from_cam: np.ndarray, K: np.ndarray | None = None, width: int | None = None,
                     height: int | None = None) -> np.ndarray:
        """:meth:`render`'s colour as uint8 [B, H, W, 3] (:func:`pipeline.images.to_uint8`'s rounding)."""
        return to_uint8(self.render(world_from_cam, K, width, height).rgb)
