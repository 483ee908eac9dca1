"""One module per DVC stage: a config dataclass and ``run(cfg) -> Path``."""
