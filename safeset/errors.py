"""The one base class of every bad-input error in safeset, the runtime and the offline pipeline alike.

A ``SafesetInputError`` means the *input* is wrong (a file, an episode, a key, a value): its message names
what and says what to change, and a stage's command line prints it as one line. Anything else raised is a
bug and keeps its traceback.
"""

from __future__ import annotations


class SafesetInputError(Exception):
    """Bad input: the message names the file, episode, key or value and what to change."""


class ConfigError(SafesetInputError):
    """A configuration value (params.yaml, a command-line flag, an option object) is invalid."""


class MissingInputError(SafesetInputError, FileNotFoundError):
    """A stage's input file or folder does not exist (the message says which stage makes it)."""
