"""Print the default params.yaml section of a stage config (used to keep params.yaml in step).

Usage: python scripts/dump_params.py stages.demos:DemosConfig demos
"""

import dataclasses
import importlib
import sys
from pathlib import Path

import yaml


def to_plain(obj):
    if dataclasses.is_dataclass(obj):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [to_plain(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


if __name__ == "__main__":
    target, section = sys.argv[1], sys.argv[2]
    module, cls = target.split(":")
    cfg = getattr(importlib.import_module(module), cls)()
    print(yaml.safe_dump({section: to_plain(cfg)}, sort_keys=False, width=100))
