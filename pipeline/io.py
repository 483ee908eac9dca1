"""Atomic artifact writing, hashing and small JSON helpers shared by all stages."""

from __future__ import annotations

import contextlib
import hashlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from safeset._atomic import atomic_output

__all__ = ["NO_INPUT", "atomic_folder", "atomic_output", "hash_path", "outside_input", "to_jsonable", "write_json"]

NO_INPUT = Path("inputs/none")
"""Tracked placeholder a path param names for "no outside input": dvc.yaml templates such params into deps
(DVC hashes the file or folder they name), and DVC cannot depend on an empty path."""


def outside_input(value: str | Path) -> Path | None:
    """The outside file or folder a path param (``demos.path``, ``policy.checkpoint``, ``<stage>.mask.path``)
    names; None when it names none (empty, or the placeholder :data:`NO_INPUT`)."""
    if not str(value) or Path(value) == NO_INPUT:
        return None
    return Path(value)


@contextlib.contextmanager
def atomic_folder(path: str | Path) -> Iterator[Path]:
    """Yield an empty temporary folder beside ``path``; on success, fsync it and rename it over ``path``.

    A stage writes its whole output folder into the yielded one. If the block raises, the temporary folder is
    removed and the old ``path`` (if any) is left as it was; readers never see a half-written folder
    (:func:`safeset._atomic.atomic_output` with ``durable=True``, for a folder).
    """
    with atomic_output(path, durable=True) as tmp:
        tmp.mkdir()
        yield tmp


def write_json(path: str | Path, obj: Any) -> Path:
    """Write ``obj`` as indented JSON atomically."""
    path = Path(path)
    with atomic_output(path) as tmp:
        tmp.write_text(json.dumps(to_jsonable(obj), indent=2, sort_keys=True) + "\n")
    return path


def to_jsonable(obj: Any) -> Any:
    """Convert numpy scalars/arrays and Paths inside ``obj`` to plain JSON types."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return obj


def hash_path(path: str | Path, chunk: int = 1 << 20) -> str:
    """SHA-256 of a file, or of a directory's files (relative names and contents, sorted)."""
    path = Path(path)
    h = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for f in files:
        if path.is_dir():
            h.update(str(f.relative_to(path)).encode())
        with open(f, "rb") as fh:
            while block := fh.read(chunk):
                h.update(block)
    return h.hexdigest()
