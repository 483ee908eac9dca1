"""docs/pipelines/lift.dvc.yaml + lift.params.yaml, the robosuite Lift pipeline (issue 17), as documented.

DVC parses the pipeline (in a scratch repository holding the two files as `lift/dvc.yaml` and `lift/params.yaml`,
as the README says); every stage's command parses with that stage's own command line and lift/params.yaml; the
stages chain (each reads what an upstream stage writes, or an input the first stage writes); and the params differ
from the root params.yaml exactly where :data:`OVERRIDES` says (so a new root parameter reaches Lift, and every
Lift setting is one the README explains).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
PIPELINE, PARAMS = ROOT / "docs" / "pipelines" / "lift.dvc.yaml", ROOT / "docs" / "pipelines" / "lift.params.yaml"
STAGES = ("robosuite_demos", "demos", "sfm", "splat", "policy", "embed", "score", "grid", "evaluate")

# Where lift.params.yaml departs from the root params.yaml (dotted keys), and why (README "robosuite Lift").
OVERRIDES = {
    "robosuite_demos.demos.out": "inputs/lift.hdf5",  # collected by the first stage
    # The BC policy needs many (12: validation loss 0.887, it never lifts); 40 until session 38, 80 since (with the
    # augmentation below, every training run has passed embed's gate).
    "robosuite_demos.demos.n_demos": 80,
    # No turn phase: its random target is what no policy can predict from what it observes (session 33)
    "robosuite_demos.demos.start_rotation_deg": 0.0,
    "robosuite_demos.demos.start_offset_m": [0.0, 0.0],
    "demos.source": "robomimic",
    "demos.path": "inputs/lift.hdf5",
    "demos.camera.file": "inputs/lift.hdf5.truth.json",  # the simulator's K and mount: what a robosuite user has
    "demos.robomimic.object_pos_key": "cube_pos",  # robosuite places the cube anew every episode
    "demos.robomimic.object_quat_key": "cube_quat",
    "demos.robomimic.object_frame_actions": True,  # the actions in the poses' frame: the cube's yaw is random
    "sfm.mode": "known_poses",  # the mount is given and the check trusts it (ratio 1.5)
    "sfm.mask.source": "file",  # the robot's pixels: the fingers close, the table is textureless
    "sfm.mask.path": "inputs/lift.hdf5.mask.png",
    "sfm.min_registration_rate": 0.3,  # poses are known; the table has no points to see
    "splat.background_from_frames": True,  # the white table behind the Gaussians
    "embed.static_mask_file": "inputs/lift.hdf5.mask.png",
    # BC: the CPU Diffusion Policy (1 500 steps, 36 min on both cores) predicted the calib demos' actions no better
    # than their spread and lifted 0 of 100 (session 32). Embed's gate (AUROC far in view >= 0.75) on the BC encoder:
    # 1 500 steps 0.742, 3 000 steps 0.838 (session 33) and, the same recipe and seed on a fresh machine, 0.684
    # (session 34; README "robosuite Lift"). 3 000 stays the recipe until a longer one has been run through the gate.
    # Without augmentation passing the gate is a matter of the training run (1 of 4 runs on 40 and 80 demos passed
    # scripts/select_policy.py's test on the calib episodes); with colour jitter and blur (0.2, 1.5 px, strengths
    # fixed before any run) 3 of 3 did (sessions 36-37). Session 36's augmented safe set on 40 demos and the 5 cm / 20
    # degree lattice cost Clean (p = 0.003, the report seeds); on 80 demos and the finer lattice below the
    # augmented one cost nothing on the tune seeds (session 38: 5 gained, 7 lost of 60). README "robosuite Lift".
    "policy.train.color_jitter": 0.2,
    "policy.train.blur_sigma": 1.5,
    "policy.train.steps": 3000,
    "policy.train.head_steps": 1000,
    "policy.train.log_every": 100,
    # embed's "one step" AUROC as session 37 measured this recipe (5 cm / 20 degrees, the lattice it had then)
    "embed.lattice_rot_step_deg": 20.0,
    "score.backend": "ray",  # both cores: 65 594 renders
    # 80 demos on 5 cm / 20 degrees could not be calibrated (session 37: best 82.3 % of the calib states inside);
    # 3.5 cm / 15 degrees: 90 389 support nodes, 65 594 renders, 96.9 % inside (session 38).
    "score.lattice.pos_step": 0.035,
    "score.scoring.n_probes": 3000,  # not short of probes: 1 065 calib probes inside at the 10 % target below
    # Nothing in Lift's scene can come between the camera and the cube (the robot's own pixels are masked); over
    # the textureless table the splat still calls 7 % of the calib demo states occluded (surface depth; mean
    # depth: 29 %), where the frames see the cube. The safe set is the training scene's, as in the paper.
    "score.scoring.occlusion_tol": float("inf"),
    "score.scoring.max_renders": 100000,  # 40 demos on 5 cm / 20 degrees needed 45 000; 80 on 3.5 cm / 15, 65 594
    "score.scoring.false_inside_target": 0.1,  # issue 14's lattice limit: no tau at 0.05 on these 40 demos (12: none at 0.02)
    "evaluate.backend": "robosuite",
    "evaluate.robosuite.control": "osc",  # robosuite's OSC_POSE and physics
    "evaluate.robosuite.frame": "object",  # the demos' frame
    "evaluate.robosuite.actions_frame": "object",  # and their actions'
    "evaluate.executor": "ray",  # both cores: one robosuite world per worker
    "evaluate.robosuite.width": 128,
    "evaluate.robosuite.height": 128,
    "evaluate.modes": ["raw", "safe"],
    "evaluate.rollouts": 50,  # as the paper: 500 rollouts, about 70 min on both cores
    "evaluate.world.horizon": 200,  # the scripted demos take 127 to 189 steps to lift the cube
    # OSC lands beside the certified successor: the 95th percentile of that drop in h on the tune seeds
    # (certified_drop_p95, session 39, a rule fixed before it was measured), so the filter holds {h >= 0.025}.
    "evaluate.filter_margin": 0.025,
}


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def lift_params() -> dict:
    """The root params.yaml with :data:`OVERRIDES` applied and the robosuite_demos section added: what
    lift.params.yaml must hold (``python tests/test_lift_pipeline.py`` rewrites it from this)."""
    import dataclasses

    from scripts.dump_params import to_plain
    from stages.robosuite_demos import RobosuiteDemosConfig

    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    params = {"robosuite_demos": to_plain(RobosuiteDemosConfig()), **params}
    for key, value in OVERRIDES.items():
        *path, last = key.split(".")
        node = params
        for p in path:
            node = node[p]
        assert last in node, f"{key} is not a parameter"
        node[last] = value
    assert dataclasses.is_dataclass(RobosuiteDemosConfig)
    return params


def test_lift_params_are_the_root_params_with_the_documented_overrides() -> None:
    got = _flat(yaml.safe_load(PARAMS.read_text()))
    want = _flat(lift_params())
    assert got == want, {k: (got.get(k), want.get(k)) for k in set(got) | set(want) if got.get(k) != want.get(k)}


@pytest.fixture(scope="module")
def stages(tmp_path_factory) -> dict[str, dict]:
    """name -> {cmd, deps, outs} of every stage DVC reads from the example (in a scratch repository)."""
    dvc = shutil.which("dvc") or str(Path(sys.executable).parent / "dvc")
    repo = tmp_path_factory.mktemp("repo")
    subprocess.run(["git", "init", "-q"], cwd=repo, check=True)
    subprocess.run([dvc, "init", "-q"], cwd=repo, check=True)
    (repo / "lift").mkdir()
    shutil.copy(PIPELINE, repo / "lift" / "dvc.yaml")
    shutil.copy(PARAMS, repo / "lift" / "params.yaml")
    out = subprocess.run([dvc, "stage", "list", "--all", "--name-only"], cwd=repo, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert sorted(line.split(":")[-1] for line in out.stdout.split()) == sorted(STAGES)
    return yaml.safe_load(PIPELINE.read_text())["stages"]


def test_every_command_parses_and_the_stages_chain(stages, tmp_path, monkeypatch) -> None:
    """Each command, run in lift/ with lift/params.yaml, parses to its stage's config; every dep that is not project
    code is written by an upstream stage."""
    import importlib
    import json

    import numpy as np

    from stages.common import cli

    shutil.copy(PARAMS, tmp_path / "params.yaml")
    (tmp_path / "inputs").mkdir()
    # demos.camera.file is read when the config is built: the first stage's truth file, here a stand-in.
    (tmp_path / "inputs" / "lift.hdf5.truth.json").write_text(json.dumps({"K": np.eye(3).tolist()}))
    monkeypatch.chdir(tmp_path)
    params = yaml.safe_load(PARAMS.read_text())
    written: set[str] = set()
    for name in STAGES:
        st = stages[name]
        assert st["cmd"] == f"python -m stages.{name}" and st["params"] == [name] and name in params
        mod = importlib.import_module(f"stages.{name}")
        cls = next(v for k, v in vars(mod).items() if k.endswith("Config") and getattr(v, "__module__", "") == mod.__name__
                   and k.lower().startswith(name.replace("_", "")))
        cli(cls, name, "", [])  # lift/params.yaml gives every default, and they make a valid config
        for dep in st["deps"]:
            if not dep.startswith("../"):
                assert any(dep == w or dep.startswith(w + "/") for w in written), f"{name}: {dep} is not written upstream"
        for out in st["outs"] + st.get("metrics", []):
            written.add(next(iter(out)) if isinstance(out, dict) else out)


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    header = "".join(line for line in PARAMS.read_text().splitlines(keepends=True) if line.startswith("#"))
    PARAMS.write_text(header + yaml.safe_dump(lift_params(), sort_keys=False, width=100))
