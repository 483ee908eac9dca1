"""End to end: `dvc repro` in a temporary copy of the repository with a tiny params file.

It grows with every stage dvc.yaml gains, so the whole pipeline stays runnable from a clean clone.
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
TINY = {"demos": {"synthetic": {"n_demos": 3, "frames": 8, "width": 32, "height": 32, "supersample": 1}}}


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(base[k], v) if isinstance(v, dict) and isinstance(base.get(k), dict) else v
    return out


def _tracked_files() -> list[str]:
    res = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                         capture_output=True, text=True, check=True)
    return [f for f in res.stdout.splitlines() if (ROOT / f).is_file()]


@pytest.fixture
def repo_copy(tmp_path: Path) -> Path:
    dst = tmp_path / "repo"
    for f in _tracked_files():
        (dst / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / f, dst / f)
    (dst / "dvc.lock").unlink(missing_ok=True)
    params = yaml.safe_load((dst / "params.yaml").read_text())
    (dst / "params.yaml").write_text(yaml.safe_dump(_merge(params, TINY), sort_keys=False))
    env = {**os.environ, "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@t"}
    subprocess.run(["git", "init", "-q"], cwd=dst, check=True, env=env)
    subprocess.run(["git", "add", "-A"], cwd=dst, check=True, env=env)
    subprocess.run(["git", "commit", "-qm", "copy"], cwd=dst, check=True, env=env)
    return dst


def _dvc(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
           "DVC_NO_ANALYTICS": "1"}
    return subprocess.run([sys.executable, "-m", "dvc", *args], cwd=cwd, env=env, capture_output=True, text=True)


@pytest.mark.slow
def test_dvc_repro_tiny(repo_copy: Path) -> None:
    res = _dvc(["repro"], repo_copy)
    assert res.returncode == 0, res.stdout + res.stderr
    assert (repo_copy / "artifacts" / "demos.zarr" / "zarr.json").exists()
    metrics = json.loads((repo_copy / "artifacts" / "demos" / "metrics.json").read_text())
    assert metrics["episodes"] == 3 and metrics["frames"] == 24
    shown = _dvc(["metrics", "show", "--json"], repo_copy)
    assert shown.returncode == 0 and '"episodes": 3' in shown.stdout.replace(":3", ": 3")
    # A second repro finds everything up to date.
    again = _dvc(["repro"], repo_copy)
    assert again.returncode == 0 and "didn't change" in (again.stdout + again.stderr).lower()
