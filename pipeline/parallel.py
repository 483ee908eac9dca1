"""Where a stage's independent work runs: in this process (``local``) or on a Ray cluster (``ray``).

DVC runs one stage on one machine and has no parallelism inside a stage. The two heavy stages fan their
independent units out through this module: ``score`` its chunks of views (the content-addressed chunk cache
stays the unit of work and of resume), ``evaluate`` its rollout cells. Both backends compute each unit with
the same code on the same inputs, so a ``ray`` run and a ``local`` run give bit-identical outputs.

Ray is an optional dependency (the ``ray`` extra), imported only when a stage asks for it.
:func:`ray_session` connects to the cluster at ``RayOptions.address`` (empty: start a local one on this
machine with ``num_cpus``), or reuses the one this process is already connected to, and shuts down only
what it started. :class:`ActorPool` runs units of work on worker actors that load their models once; a unit
whose worker died is retried on a fresh worker, and units already finished are never redone.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Literal, get_args

from safeset.errors import ConfigError, SafesetInputError

__all__ = ["BACKENDS", "ActorPool", "ExecBackend", "RayOptions", "WorkerLostError", "WorkerStartError", "import_ray",
           "ray_session"]

ExecBackend = Literal["local", "ray"]
BACKENDS: tuple[str, ...] = get_args(ExecBackend)

log = logging.getLogger("safeset.parallel")


@dataclass
class RayOptions:
    """How a stage uses Ray (``score.backend: ray``, ``evaluate.executor: ray``)."""

    address: str = ""
    """Ray cluster to connect to (``host:port`` or ``ray://host:10001``); empty = start a local cluster."""
    num_cpus: int = 0
    """CPUs of the local cluster started when ``address`` is empty (0 = every core of this machine)."""
    workers: int = 2
    """Worker actors; each loads the stage's models once and takes units of work in turn."""
    cpus_per_worker: float = 1.0
    """Ray CPUs reserved per worker actor."""
    gpus_per_worker: float = -1.0
    """Ray GPUs per worker actor: -1 = the cluster's GPUs shared out (at most one each; none without GPUs);
    0 = CPU only. evaluate runs its policy on the CPU and treats -1 as 0."""
    max_retries: int = 3
    """Times a unit whose worker died is retried on another worker (finished units are never redone)."""

    def __post_init__(self) -> None:
        if self.num_cpus < 0:
            raise ConfigError(f"ray.num_cpus must be >= 0, got {self.num_cpus}")
        if self.workers < 1:
            raise ConfigError(f"ray.workers must be >= 1, got {self.workers}")
        if self.cpus_per_worker <= 0:
            raise ConfigError(f"ray.cpus_per_worker must be > 0, got {self.cpus_per_worker}")
        if self.gpus_per_worker < 0 and self.gpus_per_worker != -1:
            raise ConfigError(f"ray.gpus_per_worker must be -1 (auto) or >= 0, got {self.gpus_per_worker}")
        if self.max_retries < 0:
            raise ConfigError(f"ray.max_retries must be >= 0, got {self.max_retries}")

    def worker_gpus(self, ray: Any) -> float:
        """GPUs to request per worker actor on the connected cluster."""
        if self.gpus_per_worker >= 0:
            return float(self.gpus_per_worker)
        return min(1.0, float(ray.cluster_resources().get("GPU", 0)) / self.workers)


def _check_reachable(address: str, where: str, timeout_s: float = 5.0) -> None:
    """One clear error, in seconds rather than Ray's minute of retries, when nothing listens at ``address``."""
    hostport = address.split("://", 1)[-1]
    host, _, port = hostport.rpartition(":")
    if address == "auto":
        return
    if not host or not port.isdigit():
        raise ConfigError(f"{where}.address={address!r} is not host:port (or ray://host:port)")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            pass
    except OSError as e:
        raise ConfigError(f"{where}.address={address!r}: no Ray cluster answers there ({e}). Start one "
                          f"(`ray start --head`) and give its address, or leave {where}.address empty to start "
                          "a local cluster on this machine") from e


def import_ray() -> Any:
    """The ``ray`` module, or one clear error saying how to install it."""
    try:
        import ray
    except ImportError as e:
        raise SafesetInputError("backend 'ray' needs Ray: pip install 'safeset[ray]' (or pip install ray), "
                                "or set the stage's backend to 'local'") from e
    return ray


@contextlib.contextmanager
def ray_session(options: RayOptions, where: str) -> Iterator[Any]:
    """Yield the ``ray`` module connected to the cluster ``options`` name (``where``: the params key, for
    errors, e.g. ``score.ray``). Reuses an existing connection of this process; shuts down only a cluster
    or connection it made itself."""
    ray = import_ray()
    if ray.is_initialized():
        if options.address:  # a bad address is a config error even where this process is connected already
            _check_reachable(options.address, where)
        yield ray
        return
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
    if options.address:
        _check_reachable(options.address, where)
        # Workers on other machines import the project's packages from the driver's copy (stages/ by path:
        # pipeline/ never imports stages/).
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env = {"py_modules": [os.path.join(root, m) for m in ("pipeline", "safeset", "stages")]}
        try:
            ray.init(address=options.address, runtime_env=env, **kwargs)
        except (ConnectionError, TimeoutError, RuntimeError, ValueError) as e:
            raise ConfigError(f"{where}.address={options.address!r}: {e}. Give the address of a running Ray "
                              f"cluster, or leave {where}.address empty to start a local one") from e
        log.info("connected to the Ray cluster at %s (%s)", options.address, ray.cluster_resources())
    else:
        # "local": always a new cluster of this process's own, even where `ray start` runs one on this machine
        # (RAY_ADDRESS or its address file would otherwise make ray.init connect to that one and refuse num_cpus).
        ray.init(address="local", num_cpus=options.num_cpus or os.cpu_count(), **kwargs)
        log.info("started a local Ray cluster (%s)", ray.cluster_resources())
    try:
        yield ray
    finally:
        ray.shutdown()


class WorkerLostError(RuntimeError):
    """A unit of work lost its worker more often than ``ray.max_retries`` allows."""


class WorkerStartError(RuntimeError):
    """A worker actor's constructor raised (a missing input, a bad checkpoint): not retried."""


class ActorPool:
    """Worker actors of one class, each built once, that take units of work one at a time.

    A unit whose actor died (its process was killed, its node lost) is resubmitted to a fresh actor, at most
    ``options.max_retries`` times, then :class:`WorkerLostError`; an exception the unit itself raises is
    re-raised as is (it would fail again), and so is a constructor's (:class:`WorkerStartError`). One unit in
    flight per actor, so a death costs only its own unit.

    Example::

        with ray_session(opts, "score.ray") as ray, ActorPool(ray, Worker, (spec,), opts, "score.ray") as pool:
            for i, result in pool.map("score", items):  # in the order units finish
                ...
    """

    def __init__(self, ray: Any, cls: type, args: tuple, options: RayOptions, where: str) -> None:
        """Args:
            ray: the connected ``ray`` module (:func:`ray_session`).
            cls: a plain, importable class; each actor is ``cls(*args)``.
            args: its constructor's arguments (picklable).
            options: workers, their CPUs and GPUs, and max_retries.
            where: the params key of ``options``, for errors (``score.ray``).
        """
        self.ray, self.options, self.where, self.args = ray, options, where, args
        have = ray.cluster_resources()
        for res, each in (("CPU", options.cpus_per_worker), ("GPU", options.worker_gpus(ray))):
            if options.workers * each > have.get(res, 0) + 1e-9:  # the rest would wait forever
                raise ConfigError(f"{where}.workers={options.workers} x {each} {res} each needs more than the "
                                  f"cluster's {have.get(res, 0):g} {res}s: fewer workers, or less per worker")
        self.remote_cls = ray.remote(cls).options(num_cpus=options.cpus_per_worker,
                                                  num_gpus=options.worker_gpus(ray), max_restarts=0)
        self.actors = [self.remote_cls.remote(*args) for _ in range(options.workers)]
        log.info("%d %s workers (%s CPU, %s GPU each)", options.workers, cls.__name__, options.cpus_per_worker,
                 options.worker_gpus(ray))

    def map(self, method: str, items: Sequence[Any], what: str = "unit") -> Iterator[tuple[int, Any]]:
        """``(i, actor.method(items[i]))`` for every item, in the order they finish (``what`` names an item in
        errors)."""
        ray = self.ray
        pending = deque(range(len(items)))
        lost = [0] * len(items)
        idle = list(range(len(self.actors)))
        in_flight: dict[Any, tuple[int, int]] = {}  # ref -> (item, actor slot)
        while pending or in_flight:
            while pending and idle:
                slot, i = idle.pop(), pending.popleft()
                in_flight[getattr(self.actors[slot], method).remote(items[i])] = (i, slot)
            [ref], _ = ray.wait(list(in_flight), num_returns=1)
            i, slot = in_flight.pop(ref)
            try:
                result = ray.get(ref)
            except ray.exceptions.RayActorError as e:
                if e.actor_init_failed:  # its constructor raised: another worker would fail the same way
                    cause = str(e).strip().splitlines()[-1]  # the constructor's exception, last in the traceback
                    raise WorkerStartError(f"{self.where}: a Ray worker could not start: {cause}\n{e}") from e
                lost[i] += 1
                if lost[i] > self.options.max_retries:
                    raise WorkerLostError(
                        f"{what} {i} lost its Ray worker {lost[i]} times ({self.where}.max_retries="
                        f"{self.options.max_retries}); the last error: {e}") from e
                log.warning("%s %d lost its Ray worker (%s): retrying it on a fresh one (%d of %d)", what, i,
                            type(e).__name__, lost[i], self.options.max_retries)
                self.ray.kill(self.actors[slot])
                self.actors[slot] = self.remote_cls.remote(*self.args)
                pending.appendleft(i)
                idle.append(slot)
                continue
            idle.append(slot)
            yield i, result

    def close(self) -> None:
        for a in self.actors:
            self.ray.kill(a)
        self.actors = []

    def __enter__(self) -> ActorPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
