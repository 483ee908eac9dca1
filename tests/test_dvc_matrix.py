"""docs/pipelines/scenes.dvc.yaml, the README's DVC `matrix` of one pipeline per scene, works as documented.

DVC itself expands the matrix (in a scratch repository holding a copy of the file as `scenes/dvc.yaml`, as the
README says), and every generated stage's command parses with the stage's own command line (params.yaml
defaults, flags on top). The chain holds: each stage reads the paths its upstream stage writes, and every
path a command reads is a declared dep or an output of an upstream stage of the same scene.
"""

from __future__ import annotations

import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

from stages.common import cli

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "docs" / "pipelines" / "scenes.dvc.yaml"
STAGES = ("demos", "sfm", "splat", "policy", "embed", "score", "grid")
SEEDS = (1, 2)


def _config_class(stage: str) -> type:
    import importlib

    mod = importlib.import_module(f"stages.{stage}")
    return next(v for k, v in vars(mod).items() if k.endswith("Config") and getattr(v, "__module__", "") == mod.__name__
                and k.lower().startswith(stage))


@pytest.fixture(scope="module")
def expanded(tmp_path_factory) -> dict[str, dict]:
    """name -> {cmd, deps, outs} of every stage DVC generates from the example."""
    dvc = shutil.which("dvc") or str(Path(__import__("sys").executable).parent / "dvc")
    repo = tmp_path_factory.mktemp("repo")
    subprocess.run(["git", "init", "-q"], cwd=repo, check=True)
    subprocess.run([dvc, "init", "-q"], cwd=repo, check=True)
    shutil.copy(ROOT / "params.yaml", repo / "params.yaml")
    (repo / "scenes").mkdir()
    shutil.copy(EXAMPLE, repo / "scenes" / "dvc.yaml")
    from dvc.repo import Repo

    with Repo(str(repo)) as r:
        out = {}
        for st in r.index.stages:
            out[st.name] = {"cmd": st.cmd, "deps": [Path(d.def_path) for d in st.deps if not d.def_path.endswith(
                ".yaml")], "outs": [Path(o.def_path) for o in st.outs], "wdir": Path(st.wdir).resolve()}
        return {**out, "_root": {"path": repo.resolve()}}


def test_dvc_expands_one_stage_per_scene(expanded) -> None:
    names = {n for n in expanded if n != "_root"}
    assert names == {f"{s}@{seed}" for s in STAGES for seed in SEEDS}
    assert all(expanded[n]["wdir"] == expanded["_root"]["path"] for n in names)  # they run from the root


@pytest.mark.parametrize("seed", SEEDS)
def test_every_command_parses_and_the_chain_holds(expanded, seed, monkeypatch) -> None:
    monkeypatch.chdir(ROOT)  # params.yaml defaults, as DVC runs the commands from the root
    base = Path(f"artifacts/scenes/{seed}")
    cfg = {}
    for stage in STAGES:
        st = expanded[f"{stage}@{seed}"]
        argv = shlex.split(st["cmd"])
        assert argv[:3] == ["python", "-m", f"stages.{stage}"]
        cfg[stage] = cli(_config_class(stage), stage, stage, args=argv[3:])
        # Everything it writes lies under this scene's folder.
        assert st["outs"] and all(o.is_relative_to(base) for o in st["outs"]), st["outs"]
    assert cfg["demos"].synthetic.seed == seed and cfg["demos"].synthetic.scene.seed == seed
    assert cfg["demos"].out == base / "demos.zarr"
    reads = {
        "sfm": [cfg["sfm"].demos], "splat": [cfg["splat"].demos, cfg["splat"].sfm_dir],
        "policy": [cfg["policy"].demos],
        "embed": [cfg["embed"].demos, cfg["embed"].policy, cfg["embed"].splat, cfg["embed"].alignment],
        "score": [cfg["score"].demos, cfg["score"].alignment, cfg["score"].splat, cfg["score"].recog],
        "grid": [cfg["grid"].scores],
    }
    writes = {"demos": cfg["demos"].out, "sfm": cfg["sfm"].out_dir, "splat": cfg["splat"].out_dir,
              "policy": cfg["policy"].out_dir, "embed": cfg["embed"].out_dir, "score": cfg["score"].out_dir}
    for stage, paths in reads.items():
        deps = expanded[f"{stage}@{seed}"]["deps"]
        for p in paths:
            # Read from an upstream stage's output folder of this scene, and declared as a dep.
            assert any(Path(p).is_relative_to(w) for w in writes.values()), (stage, p)
            assert any(Path(p).is_relative_to(d) for d in deps), (stage, p, deps)
    assert cfg["grid"].out == base / "safeset.zarr"
