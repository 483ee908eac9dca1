"""View scorers: camera poses -> (RECOG, depth at the goal pixel), from a renderer, an encoder and RECOG.

A renderer is anything with ``render(world_from_cam [B, 4, 4], K, W, H)`` returning an object with
``rgb`` ([B, H, W, 3], uint8 or float in [0, 1], numpy or torch) and ``depth`` ([B, H, W]): the splat
(`pipeline.splat.SplatRenderer`, what the pipeline uses) and the ground-truth ray caster
(`pipeline.synthetic.TabletopScene`, for checks) both are. The occlusion test needs the depth of the
first surface toward the goal: a renderer that has ``depth_toward(world_from_cam, point, K, W, H)`` [B]
gives it (the splat: its median depth, which faint floaters do not pull forward); for the others it is
the rendered depth at the goal's pixel (the ray caster's is exact).

The ``ray`` backend of the score stage (:class:`RayViewPool`) builds the view scorer once per worker
process, from a :class:`ViewScorerSpec` (file paths and camera, small and picklable), and sends it chunks of
camera poses.

A policy camera that is not a pinhole (:class:`safeset.camera.CameraModel`: fisheye, OpenCV radial-tangential)
gets views rendered through its lens (:func:`through_lens`: a wider pinhole render, resampled) and the goal's
pixel projected through it, so RECOG scores the images the policy sees.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from pipeline.images import as_numpy, to_uint8
from pipeline.parallel import ActorPool, RayOptions
from pipeline.scoring import ViewPool, ViewScorer, project_goal
from safeset.camera import CameraModel
from safeset.errors import ConfigError


class Renderer(Protocol):
    def render(self, world_from_cam: np.ndarray, K: np.ndarray, width: int, height: int) -> Any: ...


def in_image(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """[B] bool: pixel coordinates uv [B, 2] fall in a width x height image (NaN does not)."""
    u, v = np.floor(uv[:, 0]), np.floor(uv[:, 1])
    return np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u < width) & (v >= 0) & (v < height)


def depth_at(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """depth [B, H, W] sampled at pixel coordinates uv [B, 2] (nearest pixel); inf outside the image."""
    B, H, W = depth.shape
    u = np.floor(uv[:, 0])
    v = np.floor(uv[:, 1])
    inside = in_image(uv, W, H)
    out = np.full(B, np.inf)
    b = np.flatnonzero(inside)
    out[b] = depth[b, v[b].astype(int), u[b].astype(int)]
    return out


def through_lens(renderer: Renderer, camera: CameraModel | None) -> Renderer:
    """A renderer of ``camera``'s images: ``renderer`` itself for a pinhole (or no) camera or when it already
    renders through ``camera``; else :class:`pipeline.camera.DistortingRenderer` around the pinhole
    ``renderer`` (the splat, the ray caster), so the encoder sees what the policy's camera sees."""
    if camera is None or camera.is_pinhole:
        return renderer
    from pipeline.camera import DistortingRenderer

    if isinstance(renderer, DistortingRenderer):
        if renderer.camera != camera:
            raise ConfigError(f"the renderer draws a {renderer.camera.model} camera (D={list(renderer.camera.D)}), "
                              f"asked for a {camera.model} one (D={list(camera.D)})")
        return renderer
    return DistortingRenderer(renderer, camera)


def goal_pixel(world_from_cam: np.ndarray, goal: np.ndarray, K: np.ndarray, camera: CameraModel | None = None
               ) -> np.ndarray:
    """The goal's pixel uv [N, 2] in cameras world_from_cam [N, 4, 4], through ``camera``'s lens when given (NaN
    where it does not project): :func:`pipeline.scoring.project_goal`."""
    poses = np.asarray(world_from_cam, np.float64).reshape(-1, 4, 4)
    return project_goal(poses, np.asarray(goal, np.float64), np.asarray(K, np.float64), camera=camera)[0]


def make_view_scorer(renderer: Renderer, embed: Callable[[np.ndarray], np.ndarray],
                     recog: Callable[[np.ndarray], np.ndarray], K: np.ndarray, width: int, height: int,
                     goal: np.ndarray, camera: CameraModel | None = None) -> ViewScorer:
    """Render each camera pose, embed the view with the frozen encoder, score its recognizability.

    Args:
        renderer: see the module docstring (a pinhole renderer, or one already drawing ``camera``).
        embed: uint8 images [B, H, W, 3] -> embeddings [B, D] (the policy's frozen encoder).
        recog: embeddings [B, D] -> calibrated RECOG [B] in (0, 1].
        K, width, height: the policy camera's intrinsics and image size.
        goal: [3] goal point; the first surface toward it tells occlusion (see the module docstring).
        camera: the policy camera's lens (K and size ``K``, ``width``, ``height``): views are rendered through
            it (:func:`through_lens`) and the goal's pixel is projected through it. None: a pinhole.
    """
    if camera is not None:
        camera.check(K, width, height, where="make_view_scorer")
    renderer = through_lens(renderer, camera)
    depth_toward = getattr(renderer, "depth_toward", None)

    def scorer(world_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out = renderer.render(world_from_cam, K, width, height)
        rgb = to_uint8(out.rgb)
        if rgb.ndim == 3:
            rgb = rgb[None]
        uv = goal_pixel(world_from_cam, goal, K, camera)
        if depth_toward is None:
            depth = depth_at(as_numpy(out.depth).reshape(len(rgb), height, width), uv)
        else:  # where the goal's pixel is off the image, inf as depth_at gives
            depth = np.where(in_image(uv, width, height), depth_toward(world_from_cam, goal, K, width, height),
                             np.inf)
        return np.asarray(recog(embed(rgb)), np.float64), depth

    return scorer


@dataclass(frozen=True)
class ViewScorerSpec:
    """What a worker process needs to build the score stage's splat + encoder view scorer itself."""

    splat: str
    """The splat's .ply."""
    recog: str
    """The embed stage's RECOG statistics (they name the frozen encoder)."""
    K: np.ndarray  # [3, 3]
    width: int
    height: int
    goal: np.ndarray  # [3]
    threads: int = 1
    """Torch CPU threads (0 = torch's default); the same as the local run's, for the same bits."""
    workdir: str = ""
    """The driver's working directory: relative paths (those above, the encoder path inside the RECOG file)
    are read from there; the workers must see the same files (this machine, or a shared filesystem)."""
    camera: CameraModel | None = None
    """The policy camera's lens when it is not a pinhole (its K and size are ``K``, ``width``, ``height``): the
    workers render the splat through it. None: a pinhole."""

    def build(self) -> ViewScorer:
        """Load the splat renderer (CUDA where there is one, as locally), the encoder and RECOG."""
        return self.load()[0]

    def load(self) -> tuple[ViewScorer, Any]:
        """:meth:`build`'s scorer and the frozen encoder it embeds with (whose identity names the views)."""
        import os

        from pipeline.recog import load_recog
        from pipeline.splat import SplatRenderer
        from safeset.errors import MissingInputError

        if self.workdir:
            if not os.path.isdir(self.workdir):
                raise MissingInputError(f"a Ray worker on {os.uname().nodename} does not see {self.workdir}: the "
                                        "score stage's inputs must be on a filesystem its workers share")
            os.chdir(self.workdir)  # (a worker process runs this actor only)
        if self.threads > 0:
            import torch

            torch.set_num_threads(self.threads)
        recog = load_recog(self.recog)
        encoder = recog.load_encoder()
        renderer = SplatRenderer.from_ply(self.splat)
        scorer = make_view_scorer(renderer, encoder.embed, recog.score, self.K, self.width, self.height, self.goal,
                                  self.camera)
        return scorer, encoder


class ViewWorker:
    """A Ray actor's state: one view scorer, built once, scoring chunks of camera poses."""

    def __init__(self, scorer: ViewScorerSpec | ViewScorer) -> None:
        self.scorer = scorer.build() if isinstance(scorer, ViewScorerSpec) else scorer

    def score(self, world_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # [B, 4, 4]
        return self.scorer(world_from_cam)


class RayViewPool(ViewPool):
    """Chunks of views scored on Ray worker actors (``score.backend: ray``).

    Each worker builds its view scorer once: from a :class:`ViewScorerSpec`, or a given picklable
    :data:`ViewScorer` (tests' analytic scorers) that is shipped to it as is.
    """

    def __init__(self, ray: Any, scorer: ViewScorerSpec | ViewScorer, options: RayOptions, where: str) -> None:
        self.pool = ActorPool(ray, ViewWorker, (scorer,), options, where)

    def map_chunks(self, chunks: list[np.ndarray]) -> Iterator[tuple[int, tuple[np.ndarray, np.ndarray]]]:
        return self.pool.map("score", chunks, what="chunk")

    def close(self) -> None:
        self.pool.close()

    def __enter__(self) -> RayViewPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
