"""Loading checkpoint files without running their code unless the user opts in.

safetensors files and ``torch.load(weights_only=True)`` cannot execute code. A pickled checkpoint (Cheng
Chi's diffusion_policy ``.ckpt`` stores an OmegaConf config and dill pickles) can, so it loads only with
an explicit ``allow_pickle=True`` and a logged warning.
"""

from __future__ import annotations

import json
import logging
import pickle
from pathlib import Path
from typing import Any

import torch

from safeset.errors import MissingInputError, SafesetInputError

log = logging.getLogger("safeset.encoders")


class CheckpointError(SafesetInputError):
    """A checkpoint file or folder that is not what its format says (unreadable, wrong keys, shapes or
    settings); the message names the file and, where one is at fault, the key."""


class PickleRefusedError(CheckpointError):
    """A checkpoint needs full unpickling (it may run code) and ``allow_pickle`` was not given."""


def load_json(path: Path) -> Any:
    """The contents of a checkpoint's JSON file (``config.json``); :class:`CheckpointError` if it is not JSON."""
    try:
        return json.loads(Path(path).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"file '{path}': not a JSON file ({exc})") from exc


def load_checkpoint(path: str | Path, *, allow_pickle: bool = False) -> Any:
    """The contents of a weights file: a safetensors dict, or what ``torch.load`` returns.

    Args:
        path: ``.safetensors``, or a torch file (``.pt``, ``.pth``, ``.ckpt``, ``.bin``).
        allow_pickle: load a file that weights-only loading refuses with full pickle (it can run arbitrary
            code: only for files you trust). A warning is logged when it is used.

    Raises:
        MissingInputError (a FileNotFoundError): the file does not exist.
        PickleRefusedError: the file needs pickle and ``allow_pickle`` is False.
        CheckpointError: the file is not a readable checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"checkpoint file '{path}' does not exist")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        try:
            return load_file(str(path), device="cpu")
        except Exception as exc:  # safetensors raises its own error types
            raise CheckpointError(f"file '{path}': not a readable safetensors file ({exc})") from exc
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if not allow_pickle:
            raise PickleRefusedError(
                f"file '{path}': weights-only loading refuses it ({reason}). It is a pickled checkpoint, and "
                "unpickling can run arbitrary code: set allow_pickle: true for this encoder only if you "
                "trust the file") from None
    except (RuntimeError, EOFError, OSError) as exc:
        raise CheckpointError(f"file '{path}': not a readable torch checkpoint ({exc})") from exc
    log.warning("loading '%s' with full pickle (allow_pickle=true): this can run code stored in the file", path)
    try:
        import dill  # diffusion_policy saves with pickle_module=dill

        pickle_module: Any = dill
    except ImportError:
        pickle_module = pickle
    try:
        return torch.load(path, map_location="cpu", weights_only=False, pickle_module=pickle_module)
    except ModuleNotFoundError as exc:
        raise CheckpointError(f"file '{path}': unpickling needs the Python module '{exc.name}' "
                                f"(for diffusion_policy checkpoints: pip install omegaconf dill)") from exc
