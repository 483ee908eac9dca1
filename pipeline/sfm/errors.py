"""The error SfM raises when it cannot produce a usable reconstruction."""

from __future__ import annotations

from safeset.errors import SafesetInputError


class SfmError(SafesetInputError):
    """SfM could not produce a usable reconstruction from these demos; the message says what to try."""


__all__ = ["SfmError"]
