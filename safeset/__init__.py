"""safeset runtime: load a safe-set artifact and filter a policy's actions (numpy + zarr only)."""

from safeset.errors import SafesetInputError
from safeset.runtime import FilterResult, FilterStatus, HComponents, SafeSet, load
from safeset.schema import ArtifactError, ArtifactNotFoundError

__all__ = ["ArtifactError", "ArtifactNotFoundError", "FilterResult", "FilterStatus", "HComponents", "SafeSet", "SafesetInputError",
           "load"]
