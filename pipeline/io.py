"""Atomic artifact writing, hashing and small JSON helpers shared by all stages."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import tempfile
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
    removed and the old ``path`` (if any) is left as it was; readers never see a half-written folder. The
    swap is two renames on the same file system (the old folder aside, the new one in), so only a crash
    between them can leave ``path`` absent, with the old folder kept as ``.<name>.tmp-*/<name>.old``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp_root = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
    tmp = tmp_root / path.name
    tmp.mkdir()
    try:
        yield tmp
        _fsync_tree(tmp)
        old = None
        if path.exists() or path.is_symlink():
            old = tmp_root / (path.name + ".old")
            os.replace(path, old)
        try:
            os.replace(tmp, path)
        except BaseException:
            if old is not None:
                os.replace(old, path)
            raise
        _fsync(path.parent)
        if old is not None:
            if old.is_dir() and not old.is_symlink():
                shutil.rmtree(old)
            else:
                old.unlink()
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)


def _fsync(path: Path) -> None:
    """Flush a file's or a folder's entries to disk (folders only where the OS allows opening them)."""
    flags = os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if path.is_dir() else 0)
    try:
        fd = os.open(path, flags)
    except OSError:  # e.g. folders on Windows
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_tree(root: Path) -> None:
    """fsync every file under ``root``, then every folder (deepest first) and ``root`` itself."""
    dirs = [root]
    for dirpath, dirnames, filenames in os.walk(root):
        for name in filenames:
            f = Path(dirpath) / name
            if not f.is_symlink():
                _fsync(f)
        dirs.extend(Path(dirpath) / d for d in dirnames)
    for d in reversed(dirs):
        _fsync(d)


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
