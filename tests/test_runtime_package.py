"""The runtime package boundary and its command line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.safeset_factory import Scene, write_analytic

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "pycolmap", "open3d", "h5py")


@pytest.fixture(scope="module")
def artifact(tmp_path_factory: pytest.TempPathFactory) -> Path:
    spec = Scene(support_radius=0.12, shape=(6, 6, 6, 4, 4, 4), step=(0.05, 0.05, 0.05, 0.4, 0.4, 0.4),
                 camera_model="fisheye", D=(0.05, -0.02, 0.005, -0.001))  # the lens runs in numpy only too
    return write_analytic(tmp_path_factory.mktemp("pkg") / "safeset.zarr", spec)


def _run(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)


def test_import_pulls_in_no_heavy_dependency(artifact: Path) -> None:
    code = f"""
import sys
import safeset
import safeset.schema, safeset.qp, safeset.runtime, safeset.__main__
assert "numba" not in sys.modules, "numba must only load with the numba backend"
ss = safeset.load({str(artifact)!r}, backend="numpy")
ss.filter([0.5, 0.0, 0.3], [1, 0, 0, 0], [0.1, 0, 0, 0, 0, 0])
ss.h_and_grad_batch([[0.5, 0.0, 0.3]], [[1, 0, 0, 0]])
bad = [m for m in {HEAVY!r} if m in sys.modules]
assert not bad, bad
print("ok")
"""
    res = _run(code)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "ok"


def test_public_api() -> None:
    import safeset

    assert {"load", "SafeSet", "FilterResult"} <= set(safeset.__all__)
    assert safeset.__doc__ and "numpy + zarr" in safeset.__doc__


def test_inspect_cli(artifact: Path) -> None:
    res = subprocess.run([sys.executable, "-m", "safeset", "inspect", str(artifact)], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    out = res.stdout
    for needle in ("p_x", "phi_z", "step", "tau", "kappa", "h_out", "dt ", "gamma", "recovery", "camera", "goal",
                   "constraints", "theta_max_deg", "fraction", "support", "inside", "encoder", "test-encoder", "params",
                   "checksums     verified", "fisheye D=[0.05, -0.02, 0.005, -0.001]"):
        assert needle in out, f"{needle!r} missing from:\n{out}"

    res = subprocess.run([sys.executable, "-m", "safeset", "inspect", "--json", str(artifact)], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    summary = json.loads(res.stdout)
    assert summary["tau"] == 0.3 and summary["schema_version"] == 3
    assert summary["camera"]["model"] == "fisheye" and summary["camera"]["D"] == [0.05, -0.02, 0.005, -0.001]
    assert summary["dt"] == 0.05 and summary["gamma"] == 0.5 and summary["constraints"]["z_min"] == 0.14
    assert 0 < summary["fraction_inside"] <= summary["fraction_support"] < 1
    assert [a["n"] for a in summary["axes"]] == [6, 6, 6, 4, 4, 4]


def test_inspect_cli_reports_bad_artifacts(tmp_path: Path) -> None:
    res = subprocess.run([sys.executable, "-m", "safeset", "inspect", str(tmp_path / "missing.zarr")], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 1
    assert "does not exist" in res.stderr
