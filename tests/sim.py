"""The robosuite tests' one requirement check."""

from __future__ import annotations

import os

import pytest


def require_sim() -> None:
    """Skip unless robosuite is installed; where ``SAFESET_REQUIRE_SIM=1`` (``.ci/run`` sets it) a missing
    robosuite is a failure instead: CI must run the robosuite tests, never skip them."""
    try:
        import robosuite  # noqa: F401
    except ImportError as exc:
        if os.environ.get("SAFESET_REQUIRE_SIM") == "1":
            pytest.fail(f"robosuite is not installed but SAFESET_REQUIRE_SIM=1: {exc} (bash scripts/setup.sh "
                        "installs it)")
        pytest.skip("robosuite is not installed (bash scripts/setup.sh installs it with the sim extra)")
