"""Shared fixtures: small synthetic demo sets built under tmp_path."""

from __future__ import annotations

import os
import sys

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("MUJOCO_GL", "egl")  # robosuite renders headless


@pytest.fixture(scope="session")
def tiny_synthetic():
    """A 3-demo, 12-frame, 48x48 synthetic dataset (rendered once per session)."""
    from pipeline.sources.synthetic import SyntheticConfig, make_synthetic

    cfg = SyntheticConfig(n_demos=3, frames=12, width=48, height=48, supersample=1)
    return cfg, make_synthetic(cfg, progress=False)


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    """One torch thread for modules that use torch: on shared CI cores, OpenMP spin-waiting makes two
    threads several times slower than one."""
    torch = sys.modules.get("torch")
    if torch is None:
        yield
        return
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
