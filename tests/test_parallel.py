"""pipeline.parallel.ray_session: which cluster an empty address gives."""

from __future__ import annotations

import pytest

from pipeline.parallel import RayOptions, ray_session

ray = pytest.importorskip("ray")


def test_empty_address_starts_its_own_cluster_even_where_one_is_advertised(monkeypatch) -> None:
    # `ray start` on this machine advertises its cluster (RAY_ADDRESS, or its address file); a plain
    # ray.init(num_cpus=...) would then connect there and refuse num_cpus. An empty address means a local
    # cluster of this process's own, with the CPUs asked for.
    assert not ray.is_initialized()
    monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:1")  # nothing listens there
    with ray_session(RayOptions(num_cpus=1), "score.ray") as r:
        assert r.cluster_resources()["CPU"] == 1.0
    assert not ray.is_initialized()
