"""Rendering through the wrist camera's lens (issue 19): the ray caster casts a fisheye's own rays, and every
render the encoder or the policy sees (embed, score, evaluate) goes through the demo store's camera model.

Ground truth: the ray caster with the lens's per-pixel rays. Checked against it: the pinhole ray caster
resampled through the lens (:class:`pipeline.camera.DistortingRenderer`, what the splat renders go through),
the goal cube's labelled pixels against :meth:`safeset.camera.CameraModel.project`, and the views the embed,
score and evaluate paths render. Pinhole cameras stay bit for bit what they were.
"""

from __future__ import annotations

import dataclasses
import pickle
import types
from pathlib import Path

import numpy as np
import pytest

from pipeline.camera import DistortingRenderer
from pipeline.sources.common import intrinsics_from_fovy
from pipeline.sources.synthetic import SyntheticConfig, camera_mount, make_synthetic, scripted_demo
from pipeline.synthetic import LABEL_GOAL, SceneConfig, TabletopScene
from pipeline.world import TabletopWorld, WorldConfig, render_batch
from safeset.camera import CameraModel
from safeset.conventions import look_at, make_pose, so3_exp
from safeset.errors import ConfigError
from tests.scorer_scene import tiny_scorer_scene

# The README's fisheye variant: a GoPro-like equidistant lens (k1..k4), 77 deg vertical / 106 deg diagonal at
# the 70 deg pinhole's focal length.
FISHEYE_D = (0.1009, -0.0049, -0.0226, 0.0093)
SIZE = 64
# The distorting renderer resamples a wider pinhole view bilinearly: measured 38-39 dB at 64-128 px with 2x2
# supersampling on both sides; depth (nearest pixel) agrees to a fraction of a millimetre at the median.
PSNR_MIN_DB = 32.0
DEPTH_MEDIAN_TOL = 2e-3  # m
PIXEL_TOL = 1.0  # px: the projected goal centre lies within this of a goal-labelled pixel centre
LENS_SHIFT_MIN = 3.0  # px: the lens moves an off-centre goal at least this far from its pinhole pixel


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0**2 / max(mse, 1e-12)))


class PinholeRayCaster:
    """The ray caster as a pinhole renderer (the Renderer protocol), supersampled like the ground truth."""

    def __init__(self, scene: TabletopScene, supersample: int = 2) -> None:
        self.scene, self.supersample, self.calls = scene, supersample, []

    def render(self, world_from_cam, K, width, height):
        self.calls.append((np.asarray(K).copy(), width, height))
        return self.scene.render(np.asarray(world_from_cam), K, width, height, self.supersample)


@pytest.fixture(scope="module")
def setup():
    syn = SyntheticConfig(width=SIZE, height=SIZE)
    eef_from_cam = camera_mount(syn)
    scene = TabletopScene(SceneConfig(texture_px=256), eef_from_cam=eef_from_cam, gripper_in_view=True)
    K = intrinsics_from_fovy(syn.fovy_deg, SIZE, SIZE)
    fisheye = CameraModel(K, SIZE, SIZE, "fisheye", FISHEYE_D)
    world_from_eef, _ = scripted_demo(np.random.default_rng(0), syn, scene.world_from_goal)
    cams = world_from_eef[::8] @ eef_from_cam  # 5 views from the start to the grasp
    # Views with the goal towards the image's corners and edge (angle off the axis, direction in the image),
    # where the lens moves it most: a view looking at the goal, turned about the camera centre.
    goal = scene.world_from_goal[:3, 3]
    off = []
    for eye, (angle, phi) in zip(goal + np.array([[-0.35, 0.05, 0.3], [-0.3, -0.1, 0.25], [-0.25, 0.15, 0.35],
                                                 [-0.4, 0.0, 0.2]]),
                                 [(44, -135), (46, -45), (34, 180), (40, 135)], strict=True):
        a, p = np.deg2rad(angle), np.deg2rad(phi)
        g = np.array([np.sin(a) * np.cos(p), np.sin(a) * np.sin(p), np.cos(a)])  # the goal's ray in the view
        axis = np.cross(g, [0.0, 0.0, 1.0])
        turn = make_pose(so3_exp(axis / np.linalg.norm(axis) * a), np.zeros(3))  # maps g onto the axis
        off.append(look_at(eye, goal, up=[0.0, 0.0, 1.0]) @ turn)
    off = np.stack(off)
    return {"scene": scene, "K": K, "fisheye": fisheye, "cams": cams, "off": off, "eef_from_cam": eef_from_cam}


def test_a_pinhole_camera_renders_as_K_does(setup) -> None:
    """camera=pinhole is the K call bit for bit (render, supersampled or not; render_batch; goal_pixel)."""
    scene, K, cams = setup["scene"], setup["K"], setup["cams"]
    pin = CameraModel(K, SIZE, SIZE)
    for ss in (1, 2):
        a, b = scene.render(cams, K, SIZE, SIZE, ss), scene.render(cams, camera=pin, supersample=ss)
        np.testing.assert_array_equal(a.rgb, b.rgb)
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.label, b.label)
    np.testing.assert_array_equal(render_batch([scene] * len(cams), cams, K, SIZE, SIZE),
                                  render_batch([scene] * len(cams), cams, camera=pin))
    np.testing.assert_array_equal(scene.goal_pixel(cams[0], K)[0], scene.goal_pixel(cams[0], camera=pin)[0])
    with pytest.raises(ConfigError, match="render: K=.* is not the fisheye camera's K"):
        scene.render(cams[0], 2 * K, SIZE, SIZE, camera=setup["fisheye"])
    with pytest.raises(ValueError, match="K, width and height, or a camera"):
        scene.render(cams[0])


def test_fisheye_ray_caster_matches_the_distorting_renderer(setup) -> None:
    """The lens's own rays vs a wider pinhole ray cast resampled through the lens: the same images."""
    scene, fisheye = setup["scene"], setup["fisheye"]
    cams = np.concatenate([setup["cams"], setup["off"]])
    truth = scene.render(cams, camera=fisheye, supersample=2)
    warped = DistortingRenderer(PinholeRayCaster(scene), fisheye).render(cams, fisheye.K, SIZE, SIZE)
    db = [psnr(t, w) for t, w in zip(truth.rgb, warped.rgb, strict=True)]
    assert min(db) >= PSNR_MIN_DB, db
    assert np.mean(np.isfinite(truth.depth) == np.isfinite(warped.depth)) > 0.99  # hits and misses (sky) agree
    both = np.isfinite(truth.depth) & np.isfinite(warped.depth)
    assert np.median(np.abs(truth.depth[both] - warped.depth[both])) <= DEPTH_MEDIAN_TOL
    # The lens is not the pinhole: the same pose as a pinhole differs far more.
    pinhole = scene.render(cams, setup["K"], SIZE, SIZE, 2)
    assert max(psnr(t, p) for t, p in zip(truth.rgb, pinhole.rgb, strict=True)) < min(db) - 10


def test_goal_pixel_is_the_lens_projection_of_its_centre(setup) -> None:
    scene, fisheye, K = setup["scene"], setup["fisheye"], setup["K"]
    cams = np.concatenate([setup["cams"], setup["off"]])
    out = scene.render(cams, camera=fisheye, supersample=1)
    shifts = []
    for i, T in enumerate(cams):
        uv, z = scene.goal_pixel(T, camera=fisheye)
        cam_from_world = np.linalg.inv(T)
        p = cam_from_world[:3, :3] @ scene.world_from_goal[:3, 3] + cam_from_world[:3, 3]
        np.testing.assert_allclose(uv, fisheye.project(p[None])[0][0])
        assert z > 0
        goal = np.argwhere(out.label[i] == LABEL_GOAL)  # (row, col)
        assert len(goal), f"goal not visible in view {i}"
        assert np.min(np.linalg.norm(goal[:, ::-1] + 0.5 - uv, axis=1)) <= PIXEL_TOL
        shifts.append(np.linalg.norm(uv - scene.goal_pixel(T, K)[0]))
    assert max(shifts[len(setup["cams"]):]) >= LENS_SHIFT_MIN, shifts  # the off-centre views test the lens


def test_batched_and_world_renders_go_through_the_lens(setup) -> None:
    """render_batch and TabletopWorld.observe with a fisheye: TabletopScene.render(camera=...) bit for bit."""
    scene, fisheye, cams = setup["scene"], setup["fisheye"], setup["off"]
    ref = scene.render(cams, camera=fisheye, supersample=1).rgb
    np.testing.assert_array_equal(render_batch([scene] * len(cams), cams, fisheye.K, SIZE, SIZE, camera=fisheye), ref)
    world = TabletopWorld(scene.cfg, setup["eef_from_cam"], fisheye.K, (SIZE, SIZE), np.eye(4), 0.1, WorldConfig(),
                          base=scene, camera=fisheye)
    world.reset(cams[0] @ np.linalg.inv(setup["eef_from_cam"]))
    np.testing.assert_array_equal(world.observe(), ref[0])
    with pytest.raises(ConfigError, match="TabletopWorld: size 64 x 65 is not the fisheye camera"):
        TabletopWorld(scene.cfg, setup["eef_from_cam"], fisheye.K, (SIZE, SIZE + 1), np.eye(4), 0.1, WorldConfig(),
                      base=scene, camera=fisheye)


# --------------------------------------------------------------------------------- the fisheye demo variant


@pytest.fixture(scope="module")
def fisheye_demos(tmp_path_factory):
    from pipeline.demo_store import assign_seeded_splits, read_demo_store, write_demo_store

    cfg = SyntheticConfig(n_demos=6, frames=6, width=48, height=48, supersample=1, camera_model="fisheye",
                          distortion=FISHEYE_D, scene=SceneConfig(texture_px=256))
    ds = make_synthetic(cfg, progress=False)
    path = tmp_path_factory.mktemp("fisheye") / "demos.zarr"
    write_demo_store(assign_seeded_splits(ds, 1 / 3, 1 / 3), path)
    return cfg, read_demo_store(path), path


def test_fisheye_demos_record_and_render_the_lens(fisheye_demos) -> None:
    cfg, ds, _ = fisheye_demos
    cam = ds.camera
    assert (cam.model, cam.D, cam.size) == ("fisheye", FISHEYE_D, (48, 48))
    np.testing.assert_allclose(cam.K, intrinsics_from_fovy(cfg.fovy_deg, 48, 48))
    scene = TabletopScene(SceneConfig.from_dict(ds.extra["synthetic"]["scene"]), ds.eef_from_cam, gripper_in_view=True)
    pinhole = make_synthetic(SyntheticConfig(**{**cfg.__dict__, "camera_model": "pinhole", "distortion": (),
                                                "n_demos": 1}), progress=False)
    for ep in ds.episodes:
        cams = ep.world_from_eef @ ds.eef_from_cam
        out = scene.render(cams, camera=cam, supersample=1)
        np.testing.assert_array_equal(ep.images, out.rgb)  # stored as the lens took them
        np.testing.assert_array_equal(ep.depth, out.depth)  # z-depth through the lens
        assert all((out.label[t] == LABEL_GOAL).any() for t in range(ep.length))
    np.testing.assert_array_equal(pinhole.episodes[0].world_from_eef, ds.episodes[0].world_from_eef)
    assert psnr(pinhole.episodes[0].images, ds.episodes[0].images) < 25  # the lens changes the frames
    assert ds.extra["synthetic"]["config"]["camera_model"] == "fisheye"


@pytest.mark.parametrize(("model", "D", "match"), [
    ("fisheye", (0.1, 0.0, 0.0), "takes 4 distortion coefficients"),
    ("pinhole", (0.1,), "non-zero distortion needs model"),
    ("wide", (), "unknown camera model"),
])
def test_synthetic_rejects_a_bad_lens(model: str, D: tuple, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        SyntheticConfig(camera_model=model, distortion=D)  # type: ignore[arg-type]


def test_embed_renders_through_the_lens(fisheye_demos) -> None:
    """The embed stage's renderers draw the fisheye: the ground truth casts the lens's rays (bit for bit the
    ray caster's fisheye render), and a pinhole renderer (the splat's role) goes through DistortingRenderer."""

    from pipeline.recog import GroundTruthRenderer
    from stages.embed import EmbedConfig, make_renderer

    _, ds, _ = fisheye_demos
    cam = ds.camera
    cams = np.stack([ep.world_from_eef[2] for ep in ds.episodes]) @ ds.eef_from_cam
    renderer, name = make_renderer(EmbedConfig(renderer="ground_truth", splat=Path("none.ply")), ds)
    assert name == "ground_truth" and isinstance(renderer, GroundTruthRenderer) and renderer.camera == cam
    got = renderer.render_uint8(cams, ds.K, *ds.image_size)
    scene = TabletopScene(SceneConfig.from_dict(ds.extra["synthetic"]["scene"]), None, gripper_in_view=False)
    truth = scene.render(cams, camera=cam, supersample=1).rgb
    np.testing.assert_array_equal(got, truth)
    pinhole = PinholeRayCaster(scene, supersample=1)
    warped = DistortingRenderer(pinhole, cam).render_uint8(cams, ds.K, *ds.image_size)
    assert min(psnr(t, w) for t, w in zip(truth, warped, strict=True)) >= PSNR_MIN_DB - 4  # 48 px, no supersampling
    assert pinhole.calls[0][1] > cam.width  # the wider pinhole view, then the lens


def test_view_scorer_renders_and_projects_through_the_lens(setup) -> None:
    """The score stage's view scorer with a fisheye: the encoder sees the fisheye images, and the occlusion
    depth is read at the goal's pixel through the lens."""
    from pipeline.views import goal_pixel, make_view_scorer

    scene, fisheye = setup["scene"], setup["fisheye"]
    cams = np.concatenate([setup["cams"], setup["off"]])
    goal = scene.world_from_goal[:3, 3]
    seen = []

    def embed(images: np.ndarray) -> np.ndarray:
        seen.append(images)
        return images.reshape(len(images), -1)[:, :4].astype(float)

    scorer = make_view_scorer(PinholeRayCaster(scene), embed, lambda e: np.ones(len(e)), fisheye.K, SIZE, SIZE, goal,
                              camera=fisheye)
    _, depth = scorer(cams)
    truth = scene.render(cams, camera=fisheye, supersample=2)
    assert min(psnr(t, s) for t, s in zip(truth.rgb, seen[0], strict=True)) >= PSNR_MIN_DB
    uv = goal_pixel(cams, goal, fisheye.K, fisheye)
    col, row = np.floor(uv).astype(int).T
    ref = truth.depth[np.arange(len(cams)), row, col]
    np.testing.assert_allclose(depth, ref, atol=0.01)  # nearest-pixel resampling at the cube's face
    z = np.array([scene.goal_pixel(T, camera=fisheye)[1] for T in cams])
    assert np.all(depth <= z) and np.all(depth >= z - 0.05)  # the cube's own face: the goal is not occluded
    # A pinhole scorer (camera None) is what it always was: no resampling, the pinhole projection.
    plain = PinholeRayCaster(scene)
    make_view_scorer(plain, embed, lambda e: np.ones(len(e)), setup["K"], SIZE, SIZE, goal)(cams)
    assert [c[1:] for c in plain.calls] == [(SIZE, SIZE)]
    np.testing.assert_array_equal(seen[1], scene.render(cams, setup["K"], SIZE, SIZE, 2).rgb)
    with pytest.raises(ConfigError, match="make_view_scorer: size 65 x 64 is not the fisheye camera's"):
        make_view_scorer(plain, embed, np.ones, setup["K"], SIZE + 1, SIZE, goal, camera=fisheye)


def test_view_scorer_spec_carries_the_camera(tmp_path) -> None:
    """The Ray workers' spec carries the lens (pickled as Ray ships it), and the score stage puts it there for a
    lens that is not a pinhole (a pinhole's spec is unchanged)."""
    from pipeline.views import ViewScorerSpec
    from stages import score

    K = intrinsics_from_fovy(70.0, SIZE, SIZE)
    fisheye = CameraModel(K, SIZE, SIZE, "fisheye", FISHEYE_D)
    spec = ViewScorerSpec("s.ply", "r.npz", K, SIZE, SIZE, np.zeros(3), camera=fisheye)
    for dumps, loads in [(pickle.dumps, pickle.loads)] + [
            (m.dumps, m.loads) for m in [pytest.importorskip("cloudpickle")]]:
        back = loads(dumps(spec))
        assert back.camera == fisheye and back.camera.max_radius == fisheye.max_radius
        assert back.camera.project(np.array([[0.3, -0.2, 1.0]]))[0].tolist() == \
            fisheye.project(np.array([[0.3, -0.2, 1.0]]))[0].tolist()
    (tmp_path / "splat.ply").write_bytes(b"")
    cfg = score.ScoreConfig(splat=tmp_path / "splat.ply", recog=tmp_path / "recog.npz")
    assert score._spec(cfg, K, (SIZE, SIZE), np.zeros(3), fisheye).camera == fisheye
    plain = score._spec(cfg, K, (SIZE, SIZE), np.zeros(3), CameraModel(K, SIZE, SIZE))
    assert plain.camera is None
    before = score._spec(cfg, K, (SIZE, SIZE), np.zeros(3))  # no camera: the spec the stage always built
    for f in dataclasses.fields(ViewScorerSpec):
        np.testing.assert_array_equal(getattr(plain, f.name), getattr(before, f.name))


def test_evaluate_world_observes_through_the_lens(fisheye_demos) -> None:
    """The tabletop backend's worlds and calib frames, and the batched rollout's frames, are the fisheye's."""
    from stages import evaluate

    _, ds, path = fisheye_demos
    cfg = evaluate.EvaluateConfig(demos=path)
    backend = evaluate._tabletop_backend(cfg, ds)
    ep = backend.episode("clean", 0)
    assert ep.world.camera == ds.camera
    scene = ep.world.scene
    start_cam = ep.start @ ds.eef_from_cam
    ref = scene.render(start_cam, camera=ds.camera, supersample=1).rgb
    ep.world.reset(ep.start)
    np.testing.assert_array_equal(ep.world.observe(), ref)
    np.testing.assert_array_equal(backend.calib_frames(ep.start[None])[0], ref)

    seen = []

    class Still:
        def act_batch(self, images, world_from_eef, gripper):
            seen.append(images.copy())
            return np.zeros((len(images), 7))

    class Everywhere:
        def h(self, pos, quat):
            return 1.0

    ep.world.cfg = dataclasses.replace(ep.world.cfg, horizon=1)
    evaluate.rollout_batch([ep], ["raw"], evaluate.Agent(Still()), Everywhere(), None, 0, render_ahead=False)
    np.testing.assert_array_equal(seen[0][0], ref)


def tiny_splat_scene(root, size: int = 32) -> dict:
    """The shared tiny splat + encoder + RECOG scene (the real render -> encode -> RECOG path; the images need
    not look right), at the pinhole K of fovy 70 deg."""
    pytest.importorskip("torch")
    return tiny_scorer_scene(root, n_gaussians=800, size=size, K=intrinsics_from_fovy(70.0, size, size),
                             log_scale=-3.5, n_fit=30, n_calib=10, n_test=8)


def test_the_splat_scorer_a_ray_worker_builds_renders_through_the_lens(tmp_path) -> None:
    """ViewScorerSpec.build (what each Ray worker runs, after the spec is pickled to it) renders the splat
    through the camera's lens: the same scores and occlusion depths as the DistortingRenderer scorer built here,
    other than the pinhole's."""
    from pipeline.splat import SplatRenderer
    from pipeline.views import ViewScorerSpec, make_view_scorer, to_uint8
    from stages.embed import EmbedConfig, make_renderer

    scene = tiny_splat_scene(tmp_path)
    poses = scene.pop("poses")
    K, size = scene["K"], scene["width"]
    fisheye = CameraModel(K, size, size, "fisheye", FISHEYE_D)
    spec = pickle.loads(pickle.dumps(ViewScorerSpec(**scene, threads=1, camera=fisheye)))
    scorer, encoder = spec.load()
    from pipeline.recog import load_recog

    recog = load_recog(scene["recog"])
    lens = DistortingRenderer(SplatRenderer.from_ply(scene["splat"]), fisheye)
    ref = make_view_scorer(lens, encoder.embed, recog.score, K, size, size, scene["goal"], camera=fisheye)
    pin = make_view_scorer(SplatRenderer.from_ply(scene["splat"]), encoder.embed, recog.score, K, size, size,
                           scene["goal"])
    got, want, plain = scorer(poses), ref(poses), pin(poses)
    np.testing.assert_allclose(got[0], want[0], rtol=1e-6)
    np.testing.assert_array_equal(got[1], want[1])
    assert not np.allclose(got[0], plain[0], rtol=1e-3)  # the fisheye views are not the pinhole's
    # The embed stage's splat renders go through the same lens.
    ds = types.SimpleNamespace(camera=fisheye, extra={})
    embed_renderer, name = make_renderer(EmbedConfig(renderer="splat", splat=Path(scene["splat"])), ds)
    assert name == "splat" and isinstance(embed_renderer, DistortingRenderer)
    images = embed_renderer.render_uint8(poses, K, size, size)
    np.testing.assert_array_equal(images, to_uint8(lens.render(poses, K, size, size).rgb))
