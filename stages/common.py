"""What every stage shares: params.yaml → config dataclass, the tyro CLI, logging, bad-input errors.

Every stage's command line takes ``--debug`` (or ``SAFESET_DEBUG=1`` in the environment): a bad-input error
(:class:`safeset.errors.SafesetInputError`) then keeps its traceback instead of being printed as one line.
Any other exception is a bug and always keeps its traceback.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import sys
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from pipeline.io import NO_INPUT as NO_INPUT  # re-exported: stages import the placeholder from here
from pipeline.io import outside_input as outside_input
from safeset.errors import ConfigError, SafesetInputError

C = TypeVar("C")
PARAMS_FILE = Path("params.yaml")
DEBUG_FLAG = "--debug"
DEBUG_ENV = "SAFESET_DEBUG"
DEBUG_HELP = (f"{DEBUG_FLAG} (or {DEBUG_ENV}=1): show the traceback of a bad-input error instead of one line")

log = logging.getLogger("safeset")


def from_dict(cls: type[C], data: dict[str, Any], where: str) -> C:
    """Build dataclass ``cls`` from a (nested) dict; unknown keys raise :class:`ConfigError` naming them."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where} must be a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"unknown key(s) {unknown} in {where}; valid keys: {sorted(names)}")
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


def pop_debug(argv: list[str]) -> bool:
    """Remove every ``--debug`` from ``argv`` (in place); True if one was there or ``SAFESET_DEBUG=1``."""
    found = DEBUG_FLAG in argv
    argv[:] = [a for a in argv if a != DEBUG_FLAG]
    return found or os.environ.get(DEBUG_ENV, "") not in ("", "0")


def main(run: Any, cls: type[C], stage: str, description: str, args: list[str] | None = None) -> None:
    """The ``__main__`` body of every stage: parse, run, turn a bad-input error into one line and exit 1.

    Only a :class:`SafesetInputError` becomes ``"<stage> failed: <message>"`` and exit status 1; with
    ``--debug`` (stripped before tyro parses the rest) or ``SAFESET_DEBUG=1`` it is re-raised with its
    traceback. Every other exception is a bug and propagates unchanged. ``args`` defaults to ``sys.argv[1:]``.
    """
    setup_logging()
    args = list(sys.argv[1:] if args is None else args)
    debug = pop_debug(args)
    try:
        cfg = cli(cls, stage, f"{description}\n\n{DEBUG_HELP}", args=args)
        out = run(cfg)
    except SafesetInputError as exc:
        if debug:
            raise
        log.error("%s failed: %s", stage, exc)
        sys.exit(1)
    log.info("%s wrote %s", stage, out)
