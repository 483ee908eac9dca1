"""Atomic output paths: write to a temporary sibling, then rename into place."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_output(path: str | Path, *, durable: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; move it into place only if the block succeeds.

    Works for files and directories alike (zarr stores are directories). On any exception the
    temporary path is removed and an existing ``path`` is left untouched, so a failed run never
    leaves a half-written artifact. The swap is two renames on the same file system (the old ``path``
    aside, the new one in); if the second fails, the old one is put back.

    ``durable``: fsync everything written (files, then folders) before the swap and the parent folder
    after it, so a power cut cannot leave ``path`` naming half-flushed data.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp_root = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
    tmp = tmp_root / path.name
    try:
        yield tmp
        if not tmp.exists():
            raise RuntimeError(f"nothing was written to the temporary path for {path}")
        if durable:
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
        if durable:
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
    """fsync ``root`` (a file) or every file under it, then every folder (deepest first) and ``root``."""
    if not root.is_dir():
        _fsync(root)
        return
    dirs = [root]
    for dirpath, dirnames, filenames in os.walk(root):
        for name in filenames:
            f = Path(dirpath) / name
            if not f.is_symlink():
                _fsync(f)
        dirs.extend(Path(dirpath) / d for d in dirnames)
    for d in reversed(dirs):
        _fsync(d)
