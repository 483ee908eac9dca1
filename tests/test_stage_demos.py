"""Stage `demos`: run on a tiny synthetic config, CLI help, bad configuration, params.yaml mirror."""

import dataclasses
import json
import subprocess
import sys
import typing
from pathlib import Path

import pytest

from pipeline.demo_store import DemoError, read_demo_store
from pipeline.sources.common import CameraConfig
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
    assert metrics["camera_model"] == "pinhole" and metrics["camera_distorts"] is False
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


FISHEYE_D = [-0.03, 0.01, -0.004, 0.001]
OPENCV_D = [-0.12, 0.03, 0.001, 0.0005, -0.004]


def test_camera_lens_config() -> None:
    """demos.camera.model / D: '' keeps the source's lens; a named model needs its coefficients; D needs a model."""
    assert CameraConfig().lens() == ("pinhole", ())
    assert CameraConfig().lens("fisheye", tuple(FISHEYE_D)) == ("fisheye", tuple(FISHEYE_D))  # the source's
    assert CameraConfig(model="opencv", D=OPENCV_D).lens("fisheye", tuple(FISHEYE_D)) == ("opencv", tuple(OPENCV_D))
    assert CameraConfig(model="pinhole").lens("fisheye", tuple(FISHEYE_D)) == ("pinhole", ())
    assert CameraConfig(model="pinhole", D=[0.0] * 5).lens() == ("pinhole", ())  # zeros do not distort
    with pytest.raises(ConfigError, match=r"demos.camera.D = \[0.1.*without demos.camera.model"):
        CameraConfig(D=[0.1, 0.0, 0.0, 0.0])
    with pytest.raises(ConfigError, match="'fisheye' but demos.camera.D is not given"):
        CameraConfig(model="fisheye")
    with pytest.raises(ConfigError, match="'pinhole' but demos.camera.D = .* distorts"):
        CameraConfig(model="pinhole", D=[0.1, 0.0, 0.0, 0.0])
    with pytest.raises(ConfigError, match="'fisheye' takes 4 distortion coefficients, got 5"):
        CameraConfig(model="fisheye", D=OPENCV_D)
    with pytest.raises(ConfigError, match="demos.camera.model must be one of .*'kannala'"):
        CameraConfig(model="kannala")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="demos.camera.D must be finite"):
        CameraConfig(model="fisheye", D=[float("nan")] * 4)


def test_camera_file_gives_the_lens(tmp_path) -> None:
    """demos.camera.file may carry the lens (a CameraModel.to_dict() record works); params win over the file."""
    from safeset.camera import CameraModel

    K = [[60.0, 0.0, 32.0], [0.0, 60.0, 24.0], [0.0, 0.0, 1.0]]
    path = tmp_path / "camera.json"
    path.write_text(json.dumps(CameraModel(K=K, width=64, height=48, model="fisheye", D=FISHEYE_D).to_dict()))
    cfg = CameraConfig(file=str(path))
    assert cfg.K == K and cfg.lens() == ("fisheye", tuple(FISHEYE_D))
    assert CameraConfig(file=str(path), model="opencv", D=OPENCV_D).lens() == ("opencv", tuple(OPENCV_D))
    path.write_text(json.dumps({"K": K, "D": FISHEYE_D}))  # coefficients without a model
    with pytest.raises(ConfigError, match=f"demos.camera.file '{path}': D = .* without model"):
        CameraConfig(file=str(path))
    path.write_text(json.dumps({"model": "opencv"}))
    with pytest.raises(ConfigError, match=f"demos.camera.file '{path}': model is 'opencv' but D is not given"):
        CameraConfig(file=str(path))
    path.write_text(json.dumps({"K": K, "model": "pinhole", "D": []}))  # the robosuite truth file's record
    assert CameraConfig(file=str(path)).lens("fisheye", tuple(FISHEYE_D)) == ("pinhole", ())


def test_robomimic_with_a_lens_from_params(tmp_path) -> None:
    """A source that stores no lens gets demos.camera's; metrics and the store say which."""
    from tests.source_writers import write_robomimic

    write_robomimic(tmp_path / "lift.hdf5", names=("demo_0", "demo_1", "demo_2"))
    out = run(tiny_config(tmp_path, source="robomimic", path=str(tmp_path / "lift.hdf5"),
                          camera=CameraConfig(model="fisheye", D=FISHEYE_D)))
    ds = read_demo_store(out)
    assert ds.camera.model == "fisheye" and list(ds.D) == FISHEYE_D
    metrics = json.loads((tmp_path / "demos" / "metrics.json").read_text())
    assert metrics["camera_model"] == "fisheye" and metrics["camera_distorts"] is True
    scene = json.loads((tmp_path / "demos" / "scene" / "scene.json").read_text())
    assert scene["camera"]["model"] == "fisheye" and scene["camera"]["D"] == FISHEYE_D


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
