"""params.yaml mirrors every stage's config dataclass one to one (keys and values), and dvc.yaml runs each
stage module."""

import dataclasses
import importlib
import typing
from pathlib import Path

import pytest
import yaml

from stages.common import from_dict

ROOT = Path(__file__).resolve().parents[1]
STAGES = {
    "demos": "stages.demos:DemosConfig",
    "sfm": "stages.sfm:SfmConfig",
    "splat": "stages.splat:SplatConfig",
    "policy": "stages.policy:PolicyConfig",
    "embed": "stages.embed:EmbedConfig",
    "score": "stages.score:ScoreConfig",
    "grid": "stages.grid:GridStageConfig",
    "evaluate": "stages.evaluate:EvaluateConfig",
}


def _config(stage: str) -> type:
    module, cls = STAGES[stage].split(":")
    return getattr(importlib.import_module(module), cls)


def _fields(cls, prefix=""):
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        sub = hints[f.name]
        if dataclasses.is_dataclass(sub):
            yield from _fields(sub, f"{prefix}{f.name}.")
        else:
            yield prefix + f.name


def _plain(obj):
    """A config value as YAML writes it: dataclasses as dicts, tuples as lists, paths as strings."""
    if dataclasses.is_dataclass(obj):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [_plain(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _differences(got, want, prefix=""):
    """Dotted keys where ``got`` and ``want`` differ in value or in scalar type (1 is not 1.0, nor True)."""
    if isinstance(got, dict) and isinstance(want, dict):
        for k in sorted(set(got) | set(want), key=str):
            yield from _differences(got.get(k, "<absent>"), want.get(k, "<absent>"), f"{prefix}{k}.")
    elif isinstance(got, list) and isinstance(want, list) and len(got) == len(want):
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            yield from _differences(g, w, f"{prefix}{i}.")
    elif type(got) is not type(want) or got != want:
        yield f"{prefix.rstrip('.')}: params.yaml {got!r}, default {want!r}"


def _leaves(d, prefix=""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _leaves(v, f"{prefix}{k}.")
        else:
            yield prefix + k


@pytest.mark.parametrize("stage", list(STAGES))
def test_params_mirror_config(stage: str) -> None:
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    assert sorted(_leaves(params[stage])) == sorted(_fields(_config(stage)))
    from_dict(_config(stage), params[stage], f"params.yaml:{stage}")  # every value is accepted


@pytest.mark.parametrize("stage", list(STAGES))
def test_params_values_are_the_config_defaults(stage: str) -> None:
    """`dvc repro` runs params.yaml; `run(Config())` and the tests run the dataclass defaults: the same run."""
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    diff = list(_differences(params[stage], _plain(_config(stage)())))
    assert not diff, f"params.yaml:{stage} differs from {STAGES[stage]}(): {diff}"
    assert from_dict(_config(stage), params[stage], f"params.yaml:{stage}") == _config(stage)()


def test_differences_compare_types_and_nesting() -> None:
    assert not list(_differences({"a": [1, 2], "b": {"c": "x"}}, {"a": [1, 2], "b": {"c": "x"}}))
    assert list(_differences({"a": 1}, {"a": 1.0})) == ["a: params.yaml 1, default 1.0"]
    assert list(_differences({"a": True}, {"a": 1})) == ["a: params.yaml True, default 1"]
    assert list(_differences({"b": {"c": [1]}}, {"b": {"c": [1, 2]}})) == ["b.c: params.yaml [1], default [1, 2]"]
    assert list(_differences({}, {"k": None})) == ["k: params.yaml '<absent>', default None"]


def test_dvc_yaml_runs_every_stage_module() -> None:
    dvc = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    assert set(dvc) == set(STAGES)
    for name, stage in dvc.items():
        assert stage["cmd"] == f"python -m stages.{name}"
        assert f"stages/{name}.py" in stage["deps"] and stage["params"] == [name]


def test_stages_that_read_the_splat_run_after_it() -> None:
    """embed and score render with the splat, so DVC must order them after the splat stage."""
    dvc = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    for name in ("embed", "score"):
        assert "artifacts/splat/splat.ply" in dvc[name]["deps"], name


@pytest.mark.parametrize("stage", [s for s in STAGES if s != "demos"])  # demos: tests/test_stage_demos.py
def test_help_documents_every_parameter(stage: str) -> None:
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-m", f"stages.{stage}", "--help"], cwd=ROOT, capture_output=True,
                         text=True, check=True, env={"COLUMNS": "200", "PATH": "/usr/bin:/bin"})
    text = res.stdout.replace("-", "_")
    missing = [name for name in _fields(_config(stage)) if f"__{name}" not in text]
    assert not missing, f"not in `python -m stages.{stage} --help`: {missing}"
