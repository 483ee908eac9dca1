"""Shipping the safe set with DVC: push to a directory remote, pull into a fresh clone, `dvc artifacts get`,
both store layouts, and a corrupted shipped file refused by the checksum check. Real DVC commands."""

import os
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import numpy as np
import pytest

import safeset
from safeset.schema import ArtifactError

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
       "DVC_NO_ANALYTICS": "1", "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
       "GIT_COMMITTER_EMAIL": "t@t", "PYTHONPATH": str(ROOT)}


def sh(*args, cwd):
    res = subprocess.run(list(args), cwd=cwd, env=ENV, capture_output=True, text=True)
    assert res.returncode == 0, f"{args}: {res.stdout}\n{res.stderr}"
    return res


def dvc(*args, cwd):
    return sh(sys.executable, "-m", "dvc", *args, cwd=cwd)


def _queries(n=64, seed=0):
    rng = np.random.default_rng(seed)
    pos = np.array([0.5, 0.0, 0.3]) + rng.normal(0, 0.05, size=(n, 3))
    q = rng.normal(0, 0.1, size=(n, 4)) + [0, 0, 0, 1]
    return pos, q / np.linalg.norm(q, axis=1, keepdims=True), rng.normal(0, 0.2, size=(n, 6))


def _same(a: safeset.SafeSet, b: safeset.SafeSet) -> None:
    pos, q, u = _queries()
    np.testing.assert_array_equal(a.h_batch(pos, q), b.h_batch(pos, q))
    np.testing.assert_array_equal(a.grad_batch(pos, q), b.grad_batch(pos, q))
    for i in range(8):
        ra, rb = a.filter(pos[i], q[i], u[i], u_min=-1, u_max=1), b.filter(pos[i], q[i], u[i], u_min=-1, u_max=1)
        np.testing.assert_array_equal(ra.u, rb.u)
        assert ra.status == rb.status


@pytest.fixture
def repo(tmp_path: Path) -> Path:
    """A git + DVC repo whose one stage writes a safe set (zip layout) declared as a DVC artifact."""
    r = tmp_path / "repo"
    r.mkdir()
    (r / "make_safeset.py").write_text(textwrap.dedent("""
        from pathlib import Path
        from tests.safeset_factory import write_analytic
        write_analytic(Path("artifacts/safeset.zarr.zip"), layout="zip")
    """))
    (r / "dvc.yaml").write_text(textwrap.dedent("""
        stages:
          grid:
            cmd: python make_safeset.py
            deps: [make_safeset.py]
            outs: [artifacts/safeset.zarr.zip]
        artifacts:
          safeset:
            path: artifacts/safeset.zarr.zip
            type: model
            desc: test safe set
    """))
    sh("git", "init", "-q", cwd=r)
    dvc("init", "-q", cwd=r)
    dvc("remote", "add", "-d", "local", str(tmp_path / "remote"), cwd=r)
    dvc("repro", cwd=r)
    sh("git", "add", "-A", cwd=r)
    sh("git", "commit", "-qm", "safe set", cwd=r)
    dvc("push", cwd=r)
    # Register a version: `dvc artifacts get` resolves the artifact through GTO's Git tags.
    sh(str(Path(sys.executable).parent / "gto"), "register", "safeset", "--version", "v1.0.0", cwd=r)
    return r


@pytest.mark.slow
def test_push_pull_fresh_clone(repo: Path, tmp_path: Path) -> None:
    clone = tmp_path / "clone"
    sh("git", "clone", "-q", str(repo), str(clone), cwd=tmp_path)
    assert not (clone / "artifacts" / "safeset.zarr.zip").exists()
    dvc("pull", cwd=clone)
    _same(safeset.load(repo / "artifacts" / "safeset.zarr.zip"), safeset.load(clone / "artifacts" / "safeset.zarr.zip"))


@pytest.mark.slow
def test_artifacts_get_from_local_repo(repo: Path, tmp_path: Path) -> None:
    robot = tmp_path / "robot"
    robot.mkdir()
    dvc("artifacts", "get", str(repo), "safeset", "-o", "safeset.zarr.zip", cwd=robot)
    _same(safeset.load(repo / "artifacts" / "safeset.zarr.zip"), safeset.load(robot / "safeset.zarr.zip"))


@pytest.mark.parametrize("lens", [{}, {"camera_model": "fisheye", "D": (0.08, -0.04, 0.01, -0.002)}],
                         ids=["pinhole", "fisheye"])
def test_directory_and_zip_layouts_agree(tmp_path: Path, lens: dict) -> None:
    from tests.safeset_factory import Scene, write_analytic

    scene = Scene(**lens)
    d = write_analytic(tmp_path / "s.zarr", scene, layout="directory")
    z = write_analytic(tmp_path / "s.zarr.zip", scene, layout="zip")
    assert z.is_file() and d.is_dir()
    _same(safeset.load(d), safeset.load(z))
    assert safeset.load(z).lens == scene.lens  # the lens ships with the artifact


def test_corrupted_shipped_zip_is_refused(tmp_path: Path) -> None:
    from tests.safeset_factory import write_analytic

    z = write_analytic(tmp_path / "s.zarr.zip", layout="zip")
    with zipfile.ZipFile(z) as zf:
        names = {n: zf.read(n) for n in zf.namelist()}
    chunk = next(n for n in names if n.startswith("h/c/"))
    data = bytearray(names[chunk])
    data[len(data) // 2] ^= 0xFF
    names[chunk] = bytes(data)
    bad = tmp_path / "bad.zarr.zip"
    with zipfile.ZipFile(bad, "w", compression=zipfile.ZIP_STORED) as zf:
        for n, b in names.items():
            zf.writestr(n, b)
    with pytest.raises(ArtifactError):
        safeset.load(bad)
