"""What every stage shares: params.yaml → config dataclass, the tyro CLI, logging."""

from __future__ import annotations

import dataclasses
import logging
import sys
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

C = TypeVar("C")
PARAMS_FILE = Path("params.yaml")
NO_INPUT = Path("inputs/none")
"""Tracked placeholder a path param names for "no outside input": dvc.yaml templates such params into deps
(DVC hashes the file or folder they name), and DVC cannot depend on an empty path."""

log = logging.getLogger("safeset")


def from_dict(cls: type[C], data: dict[str, Any], where: str) -> C:
    """Build dataclass ``cls`` from a (nested) dict; unknown keys raise ValueError naming them."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ValueError(f"{where} must be a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"unknown key(s) {unknown} in {where}; valid keys: {sorted(names)}")
    kwargs = {}
    for name, value in data.items():
        tp = hints[name]
        sub = _dataclass_in(tp)
        if sub and isinstance(value, dict):
            value = from_dict(sub, value, f"{where}.{name}")
        elif isinstance(value, list) and _is_tuple(tp):
            value = tuple(value)  # YAML has no tuples
        kwargs[name] = value
    return cls(**kwargs)


def _is_tuple(tp: Any) -> bool:
    if typing.get_origin(tp) is tuple:
        return True
    return any(typing.get_origin(a) is tuple for a in typing.get_args(tp))


def _dataclass_in(tp: Any) -> type | None:
    if dataclasses.is_dataclass(tp):
        return tp  # type: ignore[return-value]
    if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union:
        for arg in typing.get_args(tp):
            if dataclasses.is_dataclass(arg):
                return arg  # type: ignore[return-value]
    return None


def outside_input(value: str | Path) -> Path | None:
    """The outside file or folder a path param (``demos.path``, ``policy.checkpoint``) names; None when it
    names none (empty, or the placeholder :data:`NO_INPUT`)."""
    if not str(value) or Path(value) == NO_INPUT:
        return None
    return Path(value)


def load_params(cls: type[C], stage: str, params_file: str | Path = PARAMS_FILE) -> C:
    """The stage's config with defaults from ``params.yaml[stage]`` (dataclass defaults if absent)."""
    params_file = Path(params_file)
    if not params_file.exists():
        return cls()
    with open(params_file) as fh:
        params = yaml.safe_load(fh) or {}
    return from_dict(cls, params.get(stage, {}), f"{params_file}:{stage}")


def cli(cls: type[C], stage: str, description: str, args: list[str] | None = None) -> C:
    """Parse the command line for ``stage``: params.yaml gives the defaults, flags override them."""
    import tyro

    default = load_params(cls, stage)
    return tyro.cli(cls, default=default, description=description, args=args)


def setup_logging() -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s",
                        stream=sys.stderr)


def main(run: Any, cls: type[C], stage: str, description: str) -> None:
    """The ``__main__`` body of every stage: parse, run, turn a bad-input error into one line and exit 1."""
    setup_logging()
    try:
        cfg = cli(cls, stage, description)
        out = run(cfg)
    except (ValueError, FileNotFoundError, KeyError) as exc:
        log.error("%s failed: %s", stage, exc)
        sys.exit(1)
    log.info("%s wrote %s", stage, out)
