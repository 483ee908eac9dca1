"""Stage `robosuite_demos`: scripted robosuite Lift demos (physics, OSC_POSE) as a robomimic HDF5 file.

The first stage of the robosuite Lift pipeline (`docs/pipelines/lift.dvc.yaml`, copied to `lift/dvc.yaml`); see
`pipeline/robosuite_demos.py` for the scripted expert and the layout. Writes `out` (the robomimic file),
`<out>.truth.json` (the simulator's K and camera mount, for checking and for `demos.camera.file`),
`<out>.mask.png` (the robot's pixels, for `sfm.mask.path` and `embed.static_mask_file`) and
`report_dir/metrics.json` (demos, attempts, frames, the median rotation span, wall time).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.io import write_json
from pipeline.robosuite_demos import LiftDemosConfig, collect
from stages.common import main

log = logging.getLogger("safeset.robosuite_demos")


@dataclass
class RobosuiteDemosConfig:
    """Collect scripted Lift demos into a robomimic file (and its ground-truth sidecar)."""

    demos: LiftDemosConfig = field(default_factory=LiftDemosConfig)
    """What to collect and where to write it."""
    report_dir: Path = Path("artifacts/robosuite_demos")
    """Where metrics.json goes."""

    def __post_init__(self) -> None:
        self.report_dir = Path(self.report_dir)


def run(cfg: RobosuiteDemosConfig) -> Path:
    summary = collect(cfg.demos)
    summary["cpu_count"] = os.cpu_count()
    write_json(cfg.report_dir / "metrics.json", summary)
    return cfg.demos.out


if __name__ == "__main__":
    main(run, RobosuiteDemosConfig, "robosuite_demos", __doc__.splitlines()[0])
