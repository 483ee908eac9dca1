"""Stage `evaluate` with ``executor: ray`` on a real local Ray cluster (2 CPUs, started once for the module):
the same metrics.json, rollouts.json and table.md as ``executor: local`` in the batched loop (a condition per
unit) and one at a time (an episode per unit), a worker killed mid-run retried without redoing finished units,
and one clear error for an unreachable cluster address or an override that does not pickle.

The setup is tests/test_evaluate.py's: its scripted policy, half-space safe set and brightness monitor, on a
smaller run (two conditions, three modes, three seeds, a short horizon).
"""

import json
import logging
import os
import signal
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from pipeline.parallel import RayOptions
from pipeline.world import WorldConfig
from safeset.errors import ConfigError
from stages import evaluate
from tests.test_evaluate import DT, BatchedDriftingGoToGrasp, DriftingGoToGrasp, HalfSpace, _demos, _monitor

ray = pytest.importorskip("ray", reason="the ray extra is not installed")

KILL_AT_CALL = 15  # the killing policy's act call (per worker process) that kills its worker: mid-episode


class KillOnce(DriftingGoToGrasp):
    """The scripted policy, except that the first worker process to reach its KILL_AT_CALL-th action kills itself
    (SIGKILL, as an out-of-memory kill or a lost node would): once per marker file, created atomically."""

    def __init__(self, grasp: np.ndarray, marker: str):
        super().__init__(grasp)
        self.marker, self.calls = marker, 0

    def act(self, image, world_from_eef, gripper):
        self.calls += 1
        if self.calls == KILL_AT_CALL:
            try:
                os.close(os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
            except FileExistsError:
                pass
            else:
                os.kill(os.getpid(), signal.SIGKILL)
        return super().act(image, world_from_eef, gripper)


@pytest.fixture(scope="module")
def _ray_module():
    yield ray
    if ray.is_initialized():
        ray.shutdown()


@pytest.fixture
def ray_cluster(_ray_module):
    """The module's 2-CPU local cluster (started on first use; the stage reuses this process's connection)."""
    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    return ray


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """The demo store, the small config, the scripted parts and the local runs (batched, one at a time)."""
    from pipeline.sources.synthetic import grasp_pose

    tmp = tmp_path_factory.mktemp("eval_ray")
    ds = _demos(tmp)
    assert 1.0 / ds.extra["synthetic"]["fps"] == pytest.approx(DT)
    grasp = grasp_pose(ds.world_from_goal)
    cfg = evaluate.EvaluateConfig(demos=tmp / "demos.zarr", safeset=tmp / "unused.zarr", conditions=("clean", "ood1"),
                                  modes=("raw", "monitor", "safe"), rollouts=3, world=WorldConfig(horizon=12),
                                  recovery_steps=3, alpha=1.0 / DT, direct_states=0, batch_size=4,
                                  ray=RayOptions(workers=2, max_retries=2))
    parts = {"monitor": _monitor(ds), "safe_set": HalfSpace()}
    local = {}
    for name, batched, policy in (("batched", True, BatchedDriftingGoToGrasp(grasp)),
                                  ("sequential", False, DriftingGoToGrasp(grasp))):
        c = replace(cfg, batched=batched, out_dir=tmp / f"local_{name}")
        local[name] = _outputs(evaluate.run(c, policy=policy, **parts))
    return tmp, cfg, grasp, parts, local


def _outputs(out_dir) -> dict:
    metrics = json.loads((out_dir / "metrics.json").read_text())
    assert metrics.pop("wall_time_s") >= 0
    return {"metrics": metrics, "rollouts": json.loads((out_dir / "rollouts.json").read_text()),
            "table": (out_dir / "table.md").read_text()}


def test_unreachable_address_is_one_clear_error(_ray_module, setup) -> None:
    """Before any cluster is connected: an address where nothing listens fails in seconds, naming the key."""
    if ray.is_initialized():  # another order of the tests: the stage would reuse this connection
        ray.shutdown()
    tmp, cfg, grasp, parts, _ = setup
    c = replace(cfg, executor="ray", ray=RayOptions(address="127.0.0.1:1"), out_dir=tmp / "unreachable")
    t0 = time.perf_counter()
    with pytest.raises(ConfigError, match=r"evaluate\.ray\.address='127\.0\.0\.1:1'"):
        evaluate.run(c, policy=BatchedDriftingGoToGrasp(grasp), **parts)
    assert time.perf_counter() - t0 < 20.0  # not Ray's minute of connection retries
    assert not ray.is_initialized() and not c.out_dir.exists()


@pytest.mark.parametrize("batched", [True, False], ids=["batched", "one_at_a_time"])
def test_ray_equals_local(ray_cluster, setup, batched) -> None:
    """Same seeds on two workers: metrics.json (but its wall time), rollouts.json and table.md are the local run's."""
    tmp, cfg, grasp, parts, local = setup
    policy = BatchedDriftingGoToGrasp(grasp) if batched else DriftingGoToGrasp(grasp)
    name = "batched" if batched else "sequential"
    c = replace(cfg, batched=batched, executor="ray", out_dir=tmp / f"ray_{name}")
    got = _outputs(evaluate.run(c, policy=policy, **parts))
    assert got["metrics"]["batched"] is batched
    assert got["metrics"]["clean"]["monitor"]["stop_rate"] > 0  # non-vacuous: the monitor acted on the workers
    assert got == local[name]


def test_killed_worker_is_retried(ray_cluster, setup, caplog) -> None:
    """A worker killed mid-episode (one at a time: 18 units on 2 workers): its unit reruns on a new worker, once;
    the finished ones are kept; the outputs are still the local run's."""
    tmp, cfg, grasp, parts, local = setup
    marker = tmp / "killed"
    c = replace(cfg, batched=False, executor="ray", out_dir=tmp / "ray_killed")
    with caplog.at_level(logging.WARNING, logger="safeset.parallel"):
        got = _outputs(evaluate.run(c, policy=KillOnce(grasp, str(marker)), **parts))
    assert marker.exists()  # a worker did die
    reruns = [r.getMessage() for r in caplog.records if "retrying it on a fresh one" in r.getMessage()]
    assert len(reruns) == 1 and "(1 of 2)" in reruns[0], reruns
    assert got == local["sequential"]


def test_override_that_does_not_pickle_is_named(ray_cluster, setup) -> None:
    tmp, cfg, grasp, parts, _ = setup
    policy = BatchedDriftingGoToGrasp(grasp)
    policy.lock = threading.Lock()  # e.g. a policy that guards a device: locks do not pickle
    c = replace(cfg, executor="ray", out_dir=tmp / "unpicklable")
    with pytest.raises(ConfigError, match=r"policy= .*does not pickle"):
        evaluate.run(c, policy=policy, **parts)
    assert not c.out_dir.exists()


def test_rejects_unknown_executor() -> None:
    with pytest.raises(ConfigError, match="evaluate.executor"):
        evaluate.EvaluateConfig(executor="dask")


def test_bad_input_on_a_worker_is_raised_as_itself(ray_cluster, setup) -> None:
    """A ConfigError found while a worker builds its world (OOD starts overlapping the demos') reaches the caller
    as a ConfigError naming the key, not as a bare Ray error."""
    tmp, cfg, grasp, parts, _ = setup
    c = replace(cfg, executor="ray", ood_start_distance=(0.05, 0.48), out_dir=tmp / "bad_ood")
    with pytest.raises(ConfigError, match="ood_start_distance"):
        evaluate.run(c, policy=BatchedDriftingGoToGrasp(grasp), **parts)
    assert not c.out_dir.exists()
