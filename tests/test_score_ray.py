"""The score stage's ``ray`` backend on a real local Ray cluster (2 CPUs, started once for the module):
the same bits as ``local``, a killed worker retried without redoing finished chunks, a clear error for an
unreachable address, and the real splat + encoder scorer built on the workers."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.parallel import RayOptions
from safeset.errors import ConfigError
from stages import demos, score
from tests.scorer_scene import tiny_scorer_scene
from tests.test_stage_score_grid import CANDIDATES, LATTICE, SCORING, analytic_scorer

ray = pytest.importorskip("ray")

# Smaller than the grid test's (about 10 000 views, 3 s locally), in smaller chunks: more units of work to
# fan out, kill and resume.
RAY_SCORING = dataclasses.replace(SCORING, chunk_size=128, n_probes=600)
RAY_LATTICE = dataclasses.replace(LATTICE, support_dilation=0)
RAY = RayOptions(workers=2, cpus_per_worker=1.0, gpus_per_worker=0.0, max_retries=2)
KILL_AFTER = 3  # finished chunks before a worker kills itself


@pytest.fixture(scope="module")
def cluster():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    from pipeline.demo_store import read_demo_store
    from pipeline.sources.synthetic import SyntheticConfig

    tmp = tmp_path_factory.mktemp("ray_score")
    syn = SyntheticConfig(n_demos=8, frames=12, width=32, height=32, supersample=1)
    demos.run(demos.DemosConfig(synthetic=syn, out=tmp / "demos.zarr", report_dir=tmp / "demos"))
    return tmp, read_demo_store(tmp / "demos.zarr").world_from_goal[:3, 3]


def _cfg(tmp: Path, name: str, **kw) -> score.ScoreConfig:
    return score.ScoreConfig(demos=tmp / "demos.zarr", alignment=tmp / "none.json", out_dir=tmp / name,
                             cache_dir=tmp / f"cache_{name}", candidates=CANDIDATES, lattice=RAY_LATTICE,
                             scoring=RAY_SCORING, **kw)


def _chunk_key(poses: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(poses, np.float64).tobytes()).hexdigest()[:16]


class LoggingScorer:
    """The analytic scorer; every finished computation leaves a file named after its chunk in ``log_dir``.
    With ``kill``, the first worker to start a chunk after ``KILL_AFTER`` finished ones kills its own process
    (SIGKILL, once: an exclusively created marker file)."""

    def __init__(self, goal: np.ndarray, log_dir: Path, kill: bool = False) -> None:
        self.goal, self.log_dir, self.kill = goal, log_dir, kill
        log_dir.mkdir(parents=True, exist_ok=True)

    def __call__(self, world_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = _chunk_key(world_from_cam)
        if self.kill and len(list(self.log_dir.glob("*.done"))) >= KILL_AFTER:
            try:
                fd = os.open(self.log_dir / "killed", os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                pass
            else:
                os.write(fd, key.encode())
                os.close(fd)
                os.kill(os.getpid(), signal.SIGKILL)
        out = analytic_scorer(self.goal)(world_from_cam)
        (self.log_dir / f"{key}.{os.getpid()}.{time.monotonic_ns()}.done").touch()
        return out

    def computed(self) -> dict[str, int]:
        """Finished computations per chunk."""
        keys = [f.name.split(".")[0] for f in self.log_dir.glob("*.done")]
        return {k: keys.count(k) for k in set(keys)}


def _assert_same_outputs(a: Path, b: Path) -> None:
    from pipeline.scoring import ScoreArtifact

    with np.load(a / "scores.npz") as za, np.load(b / "scores.npz") as zb:
        assert sorted(za.files) == sorted(zb.files)
        for k in za.files:
            np.testing.assert_array_equal(za[k], zb[k], err_msg=k)
    x, y = ScoreArtifact.load(a), ScoreArtifact.load(b)
    # Each run writes to its own folders; everything else, the execution backend included, is the same.
    ja, jb = (json.loads((d / "score.json").read_text()) for d in (a, b))
    for j in (ja, jb, x.params, y.params):
        for k in ("out_dir", "cache_dir"):
            j.get("params", j).pop(k)
    assert ja == jb and "backend" not in x.params and "ray" not in x.params
    for f in dataclasses.fields(x):
        va, vb = getattr(x, f.name), getattr(y, f.name)
        if dataclasses.is_dataclass(va):
            for g in dataclasses.fields(va):
                np.testing.assert_array_equal(getattr(va, g.name), getattr(vb, g.name), err_msg=f"{f.name}.{g.name}")
        elif isinstance(va, np.ndarray):
            np.testing.assert_array_equal(va, vb, err_msg=f.name)
        else:
            assert va == vb, f.name


@pytest.fixture(scope="module")
def local_run(store):
    tmp, goal = store
    scorer = LoggingScorer(goal, tmp / "log_local")
    out = score.run(_cfg(tmp, "local"), scorer=scorer, identity={"encoder_id": "analytic"})
    return out, scorer.computed()


def test_unreachable_address_is_a_config_error(store, cluster) -> None:
    tmp, goal = store
    t0 = time.perf_counter()
    with pytest.raises(ConfigError, match=r"score\.ray\.address='127\.0\.0\.1:1'"):
        score.run(_cfg(tmp, "bad", backend="ray", ray=dataclasses.replace(RAY, address="127.0.0.1:1")),
                  scorer=analytic_scorer(goal), identity={"encoder_id": "analytic"})
    assert time.perf_counter() - t0 < 20.0  # seconds, not Ray's minute of retries
    assert not (tmp / "bad").exists()


def test_ray_gives_the_same_bits_as_local(store, cluster, local_run) -> None:
    tmp, goal = store
    local_out, local_computed = local_run
    scorer = LoggingScorer(goal, tmp / "log_ray")
    out = score.run(_cfg(tmp, "ray", backend="ray", ray=RAY), scorer=scorer, identity={"encoder_id": "analytic"})
    _assert_same_outputs(local_out, out)
    # The same chunks were the units of work, each computed once, and cached as in a local run.
    assert scorer.computed() == local_computed and set(local_computed.values()) == {1}
    assert sorted(f.name for f in (tmp / "cache_ray").iterdir()) == sorted(f.name for f in (tmp / "cache_local").iterdir())
    m = json.loads((out / "metrics.json").read_text())
    assert m["views_from_cache"] == 0 and m["views_scored"] == json.loads((local_out / "metrics.json").read_text())[
        "views_scored"]
    # Rerun: every chunk from the cache, nothing sent to the workers.
    again = LoggingScorer(goal, tmp / "log_ray_again")
    out2 = score.run(dataclasses.replace(_cfg(tmp, "ray", backend="ray", ray=RAY), out_dir=tmp / "ray_again"),
                     scorer=again, identity={"encoder_id": "analytic"})
    assert again.computed() == {}
    _assert_same_outputs(local_out, out2)


def test_killed_worker_is_retried_without_redoing_finished_chunks(store, cluster, local_run) -> None:
    tmp, goal = store
    local_out, local_computed = local_run
    scorer = LoggingScorer(goal, tmp / "log_kill", kill=True)
    out = score.run(_cfg(tmp, "kill", backend="ray", ray=RAY), scorer=scorer, identity={"encoder_id": "analytic"})
    killed = (tmp / "log_kill" / "killed").read_text()
    assert killed in local_computed  # a worker died in the middle of a real chunk ...
    # ... which a fresh worker finished; no chunk, finished before the kill or after, was computed twice.
    assert scorer.computed() == local_computed
    _assert_same_outputs(local_out, out)


def test_retries_run_out_with_one_clear_error(store, cluster) -> None:
    from pipeline.parallel import WorkerLostError

    class AlwaysDies:
        def __call__(self, world_from_cam):
            os.kill(os.getpid(), signal.SIGKILL)

    tmp, _ = store
    with pytest.raises(WorkerLostError, match=r"lost its Ray worker 2 times \(score\.ray\.max_retries=1\)"):
        score.run(_cfg(tmp, "dies", backend="ray", ray=dataclasses.replace(RAY, max_retries=1, workers=1)),
                  scorer=AlwaysDies(), identity={"encoder_id": "analytic"})
    assert not (tmp / "dies").exists()


def tiny_scene(root: Path, n_gaussians: int = 1500, size: int = 32) -> dict:
    """The shared tiny splat + encoder + RECOG scene (:func:`tests.scorer_scene.tiny_scorer_scene`)."""
    return tiny_scorer_scene(root, n_gaussians=n_gaussians, size=size)


def test_real_splat_and_encoder_on_ray_workers(tmp_path, cluster) -> None:
    """Each worker builds the splat renderer, the encoder and RECOG from a ViewScorerSpec; the scores are
    those of the same scorer built in this process."""
    from pipeline.scoring import ChunkCache, score_views
    from pipeline.views import RayViewPool, ViewScorerSpec

    scene = tiny_scene(tmp_path / "scene")
    poses = scene.pop("poses")
    cfg = score.ScoreConfig(splat=Path(scene["splat"]), recog=Path(scene["recog"]), backend="ray")
    size = (scene["width"], scene["height"])
    spec, ident = score.view_scorer_spec(cfg, scene["K"], size, scene["goal"])
    assert spec == dataclasses.replace(ViewScorerSpec(**scene, threads=1), workdir=str(Path.cwd()))
    scorer, local_ident = score.build_view_scorer(cfg, scene["K"], size, scene["goal"])
    assert ident == local_ident  # the same cache keys and provenance on either backend
    local = score_views(scorer, poses, 16, ChunkCache(None, ""))
    with RayViewPool(ray, spec, dataclasses.replace(RAY, workers=1), "score.ray") as pool:
        remote = score_views(pool, poses, 16, ChunkCache(tmp_path / "cache", "real"))
    np.testing.assert_array_equal(remote[0], local[0])
    np.testing.assert_array_equal(remote[1], local[1])
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 4  # 64 views in chunks of 16
    assert np.all((local[0] > 0) & (local[0] <= 1)) and np.ptp(local[0]) > 0 and np.isfinite(local[1]).any()


def test_a_worker_that_cannot_start_is_one_clear_error(tmp_path, cluster) -> None:
    from pipeline.parallel import WorkerStartError
    from pipeline.scoring import ChunkCache, score_views
    from pipeline.views import RayViewPool, ViewScorerSpec

    spec = ViewScorerSpec(str(tmp_path / "missing.ply"), str(tmp_path / "missing.npz"), np.eye(3), 8, 8, np.zeros(3))
    with RayViewPool(ray, spec, dataclasses.replace(RAY, workers=1), "score.ray") as pool, \
            pytest.raises(WorkerStartError, match=r"score\.ray: a Ray worker could not start: .*MissingInputError.*missing\.npz' does not exist\n"):
        score_views(pool, np.tile(np.eye(4), (3, 1, 1)), 2, ChunkCache(None, ""))


def test_more_workers_than_the_cluster_holds_is_a_config_error(store, cluster) -> None:
    tmp, goal = store
    with pytest.raises(ConfigError, match=r"score\.ray\.workers=3 x 1\.0 CPU each"):
        score.run(_cfg(tmp, "big", backend="ray", ray=dataclasses.replace(RAY, workers=3)),
                  scorer=analytic_scorer(goal), identity={"encoder_id": "analytic"})
