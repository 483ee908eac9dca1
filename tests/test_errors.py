"""Bad input is a SafesetInputError and a stage prints it as one line; anything else is a bug with its traceback."""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import zarr

import safeset
from pipeline.calibration import CalibrationError
from pipeline.demo_store import SCHEMA as DEMO_SCHEMA
from pipeline.demo_store import SCHEMA_VERSION as DEMO_SCHEMA_VERSION
from pipeline.demo_store import DemoDataset, DemoError, read_demo_store
from pipeline.recog import RecogFileError, load_recog
from safeset import geometry
from safeset.errors import ConfigError, MissingInputError, SafesetInputError
from safeset.schema import ArtifactError, ArtifactNotFoundError, GridAxes
from stages import common
from stages.grid import GridStageConfig
from stages.grid import run as grid_run
from stages.splat import SplatConfig


@dataclass
class Toy:
    """A one-field stage config."""

    n: int = 1
    """How many."""

    def __post_init__(self) -> None:
        if self.n < 0:
            raise ConfigError(f"toy.n must be >= 0, got {self.n}")


def _main(run, args: list[str]) -> None:
    common.main(run, Toy, "toy", "Stage `toy`.", args=args)


@pytest.fixture(autouse=True)
def _no_params_no_debug(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """No params.yaml in the working directory (config defaults) and SAFESET_DEBUG unset."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv(common.DEBUG_ENV, raising=False)


def test_every_bad_input_error_is_a_safeset_input_error() -> None:
    for cls in (ConfigError, MissingInputError, DemoError, CalibrationError, ArtifactError, ArtifactNotFoundError,
                RecogFileError):
        assert issubclass(cls, SafesetInputError), cls
        assert not issubclass(cls, ValueError), cls  # a numpy or parsing ValueError is a bug, not bad input
    assert issubclass(MissingInputError, FileNotFoundError) and issubclass(ArtifactNotFoundError, FileNotFoundError)
    assert safeset.SafesetInputError is SafesetInputError and "SafesetInputError" in safeset.__all__
    pytest.importorskip("torch")
    from pipeline.encoders.safe_load import CheckpointError, PickleRefusedError
    from pipeline.splat import SplatFileError

    for cls in (CheckpointError, PickleRefusedError, SplatFileError):
        assert issubclass(cls, SafesetInputError) and not issubclass(cls, ValueError), cls


def test_main_prints_bad_input_as_one_line_and_exits_1(caplog: pytest.LogCaptureFixture) -> None:
    def run(cfg: Toy) -> Path:
        raise DemoError("episode has length 0", file="demos.zarr", episode="demo_0", key="images")

    with caplog.at_level(logging.INFO, logger="safeset"), pytest.raises(SystemExit) as exc:
        _main(run, [])
    assert exc.value.code == 1
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and errors[0].exc_info is None
    assert errors[0].getMessage() == ("toy failed: file 'demos.zarr', episode 'demo_0', key 'images': "
                                      "episode has length 0")


def test_main_prints_a_bad_flag_value_as_one_line(caplog: pytest.LogCaptureFixture) -> None:
    def run(cfg: Toy) -> Path:
        raise AssertionError("not reached")

    with pytest.raises(SystemExit) as exc:
        _main(run, ["--n", "-2"])
    assert exc.value.code == 1
    assert [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR] == [
        "toy failed: toy.n must be >= 0, got -2"]


def test_a_real_stage_flag_with_a_bad_value_exits_1_naming_the_key(caplog: pytest.LogCaptureFixture) -> None:
    with pytest.raises(SystemExit) as exc:
        common.main(grid_run, GridStageConfig, "grid", "Stage `grid`.", args=["--alpha", "-1"])
    assert exc.value.code == 1
    assert [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR] == [
        "grid failed: grid.alpha must be > 0, got -1.0"]


@pytest.mark.parametrize("bug", [IndexError("index 7 is out of bounds for axis 0 with size 3"), KeyError("tua"),
                                 ValueError("operands could not be broadcast together with shapes (3,) (4,)"),
                                 FileNotFoundError("/tmp/scratch.bin")])
def test_a_bug_keeps_its_traceback(bug: Exception, caplog: pytest.LogCaptureFixture) -> None:
    def run(cfg: Toy) -> Path:
        raise bug

    with pytest.raises(type(bug)) as exc:
        _main(run, [])
    assert exc.value is bug and exc.traceback[-1].name == "run"  # the frame that raised, not a summary
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


def test_debug_reraises_bad_input_with_its_traceback(monkeypatch: pytest.MonkeyPatch) -> None:
    seen = []

    def run(cfg: Toy) -> Path:
        seen.append(cfg.n)
        raise MissingInputError("artifacts/score/scores.npz is missing: run `dvc repro score`")

    with pytest.raises(MissingInputError, match="dvc repro score") as exc:
        _main(run, ["--n", "3", "--debug"])  # --debug is taken out before tyro parses the rest
    assert seen == [3] and exc.traceback[-1].name == "run"
    with pytest.raises(ConfigError, match="toy.n"):
        _main(run, ["--debug", "--n", "-1"])
    monkeypatch.setattr(sys, "argv", ["toy", "--debug"])
    with pytest.raises(MissingInputError):
        _main(run, None)  # type: ignore[arg-type]
    monkeypatch.setenv(common.DEBUG_ENV, "1")
    with pytest.raises(MissingInputError):
        _main(run, [])
    monkeypatch.setenv(common.DEBUG_ENV, "0")
    with pytest.raises(SystemExit):
        _main(run, [])


def test_help_documents_debug(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        _main(lambda cfg: None, ["--help"])
    assert exc.value.code == 0
    assert "--debug" in capsys.readouterr().out and "--debug" in (common.__doc__ or "")


def test_stage_configs_name_the_bad_key() -> None:
    with pytest.raises(ConfigError, match=r"splat\.sh_degree must be 0 or 1, got 3"):
        SplatConfig(sh_degree=3)
    with pytest.raises(ConfigError, match=r"grid\.gamma must be in \(0, 1\] or null, got 1.5"):
        GridStageConfig(gamma=1.5)


def test_params_file_errors_are_config_errors(tmp_path: Path) -> None:
    params = tmp_path / "params.yaml"
    params.write_text("grid:\n  alpha: 0.0\n")
    with pytest.raises(ConfigError, match=r"grid\.alpha must be > 0"):
        common.load_params(GridStageConfig, "grid", params)
    params.write_text("grid:\n  alpah: 1.0\n")
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['alpah'\] in .*params.yaml:grid"):
        common.load_params(GridStageConfig, "grid", params)
    params.write_text("grid: [1, 2]\n")
    with pytest.raises(ConfigError, match="must be a mapping"):
        common.load_params(GridStageConfig, "grid", params)


def test_a_missing_stage_input_is_a_missing_input_error(tmp_path: Path) -> None:
    with pytest.raises(MissingInputError, match=r"scores.npz is missing: run the score stage \(`dvc repro score`\)"):
        grid_run(GridStageConfig(scores=tmp_path / "none", out=tmp_path / "s.zarr", report_dir=tmp_path / "g"))


# --------------------------------------------------------------------- each family of bad input, from a real one


def test_a_bad_checkpoint_is_a_checkpoint_error_naming_the_file(tmp_path: Path) -> None:
    torch = pytest.importorskip("torch")
    from pipeline.encoders import EncoderSpec, load_encoder
    from pipeline.encoders.safe_load import CheckpointError
    from pipeline.policy import BCPolicy

    folder = tmp_path / "model"
    folder.mkdir()
    (folder / "config.json").write_text('{"format": "something.else"}')
    (folder / "model.safetensors").write_bytes(b"")
    with pytest.raises(CheckpointError, match=r"config.json': format 'something.else' is not"):
        BCPolicy.load(folder)
    (folder / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match=r"config.json': not a JSON file"):
        BCPolicy.load(folder)
    torch.save({"conv1.weight": torch.zeros(64, 3, 7, 7), "head.weight": torch.zeros(3)}, tmp_path / "net.pth")
    with pytest.raises(CheckpointError, match=r"net.pth': key 'head.weight' is not part of a torchvision ResNet"):
        load_encoder(EncoderSpec(kind="torchvision", path=str(tmp_path / "net.pth")))
    torch.save({"config": {}}, tmp_path / "rm.pth")
    with pytest.raises(CheckpointError, match=r"rm.pth': not a robomimic checkpoint \(no 'model' key\)"):
        load_encoder(EncoderSpec(kind="robomimic", path=str(tmp_path / "rm.pth")))


def test_bad_encoder_settings_are_config_errors_naming_the_key() -> None:
    pytest.importorskip("torch")
    from pipeline.encoders import EncoderSpec
    from pipeline.encoders.nets import resnet_trunk

    with pytest.raises(ConfigError, match=r"unknown encoder spec key\(s\) \['kindd'\]"):
        EncoderSpec.from_dict({"kindd": "policy"})
    with pytest.raises(ConfigError, match="'resnet19'"):
        resnet_trunk("resnet19", "group")  # policy.model.backbone


def test_a_bad_recog_file_is_a_recog_file_error_naming_the_file(tmp_path: Path) -> None:
    path = tmp_path / "recog.npz"
    np.savez(path, schema=np.array("something.else"))
    with pytest.raises(RecogFileError, match=r"recog.npz': not a safeset.recog file"):
        load_recog(path)
    np.savez(path, schema=np.array("safeset.recog"), schema_version=np.array(1))
    with pytest.raises(RecogFileError, match=r"recog.npz': key\(s\) \['mean', .*\] are missing"):
        load_recog(path)
    path.write_bytes(b"PK\x03\x04 cut short")
    with pytest.raises(RecogFileError, match=r"recog.npz': not a readable .npz file"):
        load_recog(path)


def test_a_bad_splat_file_is_a_splat_file_error_naming_the_file(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    from pipeline.splat import SplatFileError, load_ply

    path = tmp_path / "splat.ply"
    path.write_bytes(b"not a ply")
    with pytest.raises(SplatFileError, match=r"splat.ply' is not a PLY file"):
        load_ply(path)
    path.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n0\n")
    with pytest.raises(SplatFileError, match=r"splat.ply': only binary_little_endian PLY is supported"):
        load_ply(path)


def test_demo_lookups_and_a_broken_store_are_demo_errors_naming_the_key(tmp_path: Path) -> None:
    ds = DemoDataset(episodes=[], K=np.eye(3), image_size=(4, 4), camera_name="cam", eef_from_cam=None, train=[],
                     calib=[], test=[], source={})
    with pytest.raises(DemoError, match=r"no split named 'heldout' \(splits: \['train', 'calib', 'test'\]\)"):
        ds.split("heldout")
    with pytest.raises(DemoError, match="no episode named 'demo_9'"):
        ds.episode("demo_9")
    with pytest.raises(DemoError, match="episode 'demo_9' is in no split"):
        ds.split_of("demo_9")
    root = zarr.open_group(str(tmp_path / "demos.zarr"), mode="w")
    root.attrs.update({"schema": DEMO_SCHEMA, "schema_version": DEMO_SCHEMA_VERSION, "train": [], "calib": [],
                       "test": []})
    with pytest.raises(DemoError, match=r"demos.zarr', key 'episodes': missing in the root attributes"):
        read_demo_store(tmp_path / "demos.zarr")
    root.attrs.update({"episodes": ["demo_0"], "camera": {}, "eef_from_cam": None, "source": {},
                       "world_from_goal": None})
    with pytest.raises(DemoError, match=r"demos.zarr', episode 'demo_0', key 'episodes/demo_0'"):
        read_demo_store(tmp_path / "demos.zarr")


def test_bad_safe_set_settings_are_config_errors_naming_the_field(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    from tests.safeset_factory import write_scene

    with pytest.raises(ConfigError, match="axes.step must be finite and > 0"):
        GridAxes(lower=(0.0,) * 6, step=(0.1,) * 5 + (0.0,), shape=(2,) * 6)
    with pytest.raises(ConfigError, match="constraints lack 'z_min'"):
        geometry.constraints_dict({"d_min": 0.0, "d_max": 1.0})
    with pytest.raises(ConfigError, match="kappa must be > 0, got -1.0"):
        write_scene(tmp_path / "bad.zarr", kappa=-1.0)
    path = write_scene(tmp_path / "s.zarr")
    monkeypatch.setenv("SAFESET_BACKEND", "cuda")
    with pytest.raises(ConfigError, match="SAFESET_BACKEND must be 'numpy' or 'numba', got 'cuda'"):
        safeset.load(path)
