"""Shared fixtures: small synthetic demo sets built under tmp_path."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="session")
def tiny_synthetic():
    """A 3-demo, 12-frame, 48x48 synthetic dataset (rendered once per session)."""
    from pipeline.sources.synthetic import SyntheticConfig, make_synthetic

    cfg = SyntheticConfig(n_demos=3, frames=12, width=48, height=48, supersample=1)
    return cfg, make_synthetic(cfg, progress=False)
