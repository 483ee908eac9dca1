"""Optional integrations of the safeset runtime with robot-learning frameworks.

Each submodule imports its framework when it is imported itself (never from ``import safeset``), behind an
extra: ``safeset.integrations.lerobot`` needs ``pip install 'safeset[lerobot]'``.
"""
