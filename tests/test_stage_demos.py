"""Stage `demos`: run on a tiny synthetic config, CLI help, bad configuration, params.yaml mirror."""

import dataclasses
import json
import subprocess
import sys
import typing
from pathlib import Path

import pytest

from pipeline.demo_store import DemoError, read_demo_store
from pipeline.sources.synthetic import SyntheticConfig
from safeset.errors import ConfigError
from stages.common import from_dict
from stages.demos import DemosConfig, run

ROOT = Path(__file__).resolve().parents[1]


def _leaf_fields(cls, prefix=""):
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            yield from _leaf_fields(hints[f.name], f"{prefix}{f.name}.")
        else:
            yield prefix + f.name


def tiny_config(tmp_path: Path, **kw) -> DemosConfig:
    syn = SyntheticConfig(n_demos=3, frames=8, width=32, height=32, supersample=1)
    return DemosConfig(synthetic=syn, out=tmp_path / "demos.zarr", report_dir=tmp_path / "demos", **kw)


def test_run_synthetic(tmp_path) -> None:
    out = run(tiny_config(tmp_path))
    ds = read_demo_store(out)
    assert len(ds.episodes) == 3 and (len(ds.train), len(ds.calib), len(ds.test)) == (1, 1, 1)
    assert ds.source["kind"] == "synthetic" and len(ds.source["content_hash"]) == 64
    metrics = json.loads((tmp_path / "demos" / "metrics.json").read_text())
    assert metrics["episodes"] == 3 and metrics["frames"] == 24
    assert (metrics["image_width"], metrics["image_height"]) == (32, 32)
    assert metrics["source"] == "synthetic"
    scene = json.loads((tmp_path / "demos" / "scene" / "scene.json").read_text())
    assert scene["synthetic"] and "box_0" in scene["objects"]
    assert (tmp_path / "demos" / "scene" / "goal.ply").exists()
    assert (tmp_path / "demos" / "preview.png").exists()


def test_missing_source_file_leaves_nothing(tmp_path) -> None:
    cfg = tiny_config(tmp_path, source="robomimic", path=str(tmp_path / "missing.hdf5"))
    with pytest.raises(DemoError, match="missing.hdf5"):
        run(cfg)
    assert not (tmp_path / "demos.zarr").exists()


def test_bad_config_values() -> None:
    with pytest.raises(ConfigError, match="demos.source must be one of"):
        DemosConfig(source="csv")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="demos.path"):
        DemosConfig(source="mcap")
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['n_demo'\]"):
        from_dict(DemosConfig, {"synthetic": {"n_demo": 3}}, "params.yaml:demos")


def test_help_documents_every_parameter() -> None:
    res = subprocess.run([sys.executable, "-m", "stages.demos", "--help"], cwd=ROOT, capture_output=True,
                         text=True, check=True)
    text = res.stdout.replace("-", "_")
    for name in _leaf_fields(DemosConfig):
        assert f"__{name}" in text, f"--{name} missing from --help"


def test_cli_rejects_unknown_source(tmp_path) -> None:
    res = subprocess.run([sys.executable, "-m", "stages.demos", "--source", "csv"], cwd=ROOT,
                         capture_output=True, text=True)
    assert res.returncode != 0


def test_cli_bad_input_exits_nonzero_with_one_error(tmp_path) -> None:
    bad = tmp_path / "broken.hdf5"
    bad.write_bytes(b"not an hdf5 file")
    res = subprocess.run([sys.executable, "-m", "stages.demos", "--source", "robomimic", "--path", str(bad),
                          "--out", str(tmp_path / "demos.zarr"), "--report-dir", str(tmp_path / "r")],
                         cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 1
    errors = [line for line in res.stderr.splitlines() if "ERROR" in line]
    assert len(errors) == 1 and "broken.hdf5" in errors[0]
    assert not (tmp_path / "demos.zarr").exists()
