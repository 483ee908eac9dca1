"""End to end: `dvc repro` in a temporary copy of the repository with a tiny params file.

It grows with every stage dvc.yaml gains, so the whole pipeline stays runnable from a clean clone.
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
TINY = {
    "demos": {"synthetic": {"n_demos": 3, "frames": 8, "width": 32, "height": 32, "supersample": 1}},
    # 32 px demos upsampled to 64 so the ResNet's last map is 2x2; a few steps: this checks plumbing only.
    "policy": {"model": {"resize": [64, 64], "crop": [56, 56], "num_keypoints": 8, "feature_dim": 16,
                         "hidden": [32]},
               "train": {"steps": 2, "batch_size": 4, "head_steps": 2, "log_every": 1}},
    "embed": {"n_perturbed": 10, "min_auroc_far": 0.0, "max_rendering_gap": 0.0},
    # 32 px frames: upscale 4x for SIFT; far-away first frames see too little texture to observe points.
    "sfm": {"features": {"upscale": 4}, "min_registration_rate": 0.5},
    # A few steps on 14 frames of 32 px: plumbing (init, train, PLY, metrics, plots), not quality.
    "splat": {"init_max_points": 2000, "novel_views": 2, "compare_images": 2, "min_heldout_psnr": 0.0,
              "min_heldout_ssim": 0.0, "min_test_episode_psnr": 0.0,
              "train": {"iterations": 30, "densify_start": 10, "densify_every": 10}},
    # A coarse lattice and few candidates: a few hundred support nodes, tens of renders.
    "score": {"candidates": {"demo_stride": 4, "sphere_deltas_deg": [-20.0, 20.0], "n_rpy": 1},
              "lattice": {"pos_step": 0.08, "rot_step_deg": 30.0, "support_dilation": 0},
              "scoring": {"n_verify": 10, "chunk_size": 32, "max_refine_rounds": 2, "n_probes": 40,
                          "inside_fraction": 0.5, "false_inside_target": 0.9, "tau_min": 0.001}},
    # Plumbing, not quality: a 2-step policy's encoder and a 30-iteration splat cannot meet the trust gates of
    # the default (splat PSNR/SSIM, embed rendering gap and AUROC, tau off its clamp, 95 % of calib states
    # inside with 2 % false inside, 80 % of test states), so the gates are off above and here.
    "grid": {"min_demo_inside": 0.0},
    "evaluate": {"rollouts": 2, "world": {"horizon": 4}, "novel_objects": 1, "direct_states": 4},
}


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(base[k], v) if isinstance(v, dict) and isinstance(base.get(k), dict) else v
    return out


def _tracked_files() -> list[str]:
    res = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                         capture_output=True, text=True, check=True)
    return [f for f in res.stdout.splitlines() if (ROOT / f).is_file()]


@pytest.fixture
def repo_copy(tmp_path: Path) -> Path:
    dst = tmp_path / "repo"
    for f in _tracked_files():
        (dst / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / f, dst / f)
    (dst / "dvc.lock").unlink(missing_ok=True)
    params = yaml.safe_load((dst / "params.yaml").read_text())
    (dst / "params.yaml").write_text(yaml.safe_dump(_merge(params, TINY), sort_keys=False))
    env = {**os.environ, "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@t"}
    subprocess.run(["git", "init", "-q"], cwd=dst, check=True, env=env)
    subprocess.run(["git", "add", "-A"], cwd=dst, check=True, env=env)
    subprocess.run(["git", "commit", "-qm", "copy"], cwd=dst, check=True, env=env)
    return dst


def _dvc(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
           "DVC_NO_ANALYTICS": "1"}
    return subprocess.run([sys.executable, "-m", "dvc", *args], cwd=cwd, env=env, capture_output=True, text=True)


@pytest.mark.slow
def test_dvc_repro_tiny(repo_copy: Path) -> None:
    res = _dvc(["repro"], repo_copy)
    assert res.returncode == 0, res.stdout + res.stderr
    assert (repo_copy / "artifacts" / "demos.zarr" / "zarr.json").exists()
    metrics = json.loads((repo_copy / "artifacts" / "demos" / "metrics.json").read_text())
    assert metrics["episodes"] == 3 and metrics["frames"] == 24
    for f in ("config.json", "model.safetensors", "encoder.json"):
        assert (repo_copy / "artifacts" / "policy" / "model" / f).exists()
    assert json.loads((repo_copy / "artifacts" / "policy" / "metrics.json").read_text())["trained"]
    assert (repo_copy / "artifacts" / "embed" / "recog.npz").exists()
    embed = json.loads((repo_copy / "artifacts" / "embed" / "metrics.json").read_text())
    assert embed["dimension"] == 16 and embed["frames"] == 24 and 0.0 <= embed["auroc_far"] <= 1.0
    for f in ("model/images.bin", "points.ply", "alignment.json", "mask.png"):
        assert (repo_copy / "artifacts" / "sfm" / f).exists()
    sfm = json.loads((repo_copy / "artifacts" / "sfm" / "metrics.json").read_text())
    assert sfm["points3d"] > 0 and sfm["registration_rate"] >= 0.5
    assert (repo_copy / "artifacts" / "splat" / "splat.ply").exists()
    splat = json.loads((repo_copy / "artifacts" / "splat" / "metrics.json").read_text())
    assert splat["iterations"] == 30 and splat["gaussians"] > 0 and splat["heldout_psnr"] is not None
    assert (repo_copy / "artifacts" / "splat" / "compare" / "heldout_00.png").exists()
    score = json.loads((repo_copy / "artifacts" / "score" / "metrics.json").read_text())
    assert score["support_nodes"] > 0 and score["renders"] > 0
    grid = json.loads((repo_copy / "artifacts" / "grid" / "metrics.json").read_text())
    assert 0.0 <= grid["demo_inside_fraction"] <= 1.0
    import safeset

    ss = safeset.load(repo_copy / "artifacts" / "safeset.zarr.zip")
    assert ss.tau == pytest.approx(grid["tau_grid"])
    ev = json.loads((repo_copy / "artifacts" / "eval" / "metrics.json").read_text())
    assert set(ev) >= {"clean", "cluttered", "ood1", "ood2", "ood3"}
    assert (repo_copy / "artifacts" / "eval" / "table.md").exists()
    shown = _dvc(["metrics", "show", "--json"], repo_copy)
    assert shown.returncode == 0 and '"episodes": 3' in shown.stdout.replace(":3", ": 3")
    # A second repro finds everything up to date.
    again = _dvc(["repro"], repo_copy)
    assert again.returncode == 0 and "didn't change" in (again.stdout + again.stderr).lower()


@pytest.mark.slow
def test_dvc_repro_with_an_outside_lerobot_checkpoint(repo_copy: Path) -> None:
    """A LeRobot user's own ACT policy: certified through its encoder and run by evaluate through lerobot."""
    pytest.importorskip("lerobot")
    from tests.test_lerobot_policy import make_act_folder

    make_act_folder(repo_copy / "inputs" / "act_policy")  # 32 px wrist camera, eef position + quaternion
    params = yaml.safe_load((repo_copy / "params.yaml").read_text())
    params["policy"]["checkpoint"] = "inputs/act_policy"
    params["policy"]["checkpoint_kind"] = "lerobot"
    (repo_copy / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    res = _dvc(["repro"], repo_copy)
    assert res.returncode == 0, res.stdout + res.stderr
    model = repo_copy / "artifacts" / "policy" / "model"
    assert json.loads((model / "runner.json").read_text())["kind"] == "lerobot"
    assert not json.loads((repo_copy / "artifacts" / "policy" / "metrics.json").read_text())["trained"]
    embed = json.loads((repo_copy / "artifacts" / "embed" / "metrics.json").read_text())
    assert embed["encoder_id"] == "lerobot:act_policy[observation.images.wrist]:feature" and embed["dimension"] == 32
    ev = json.loads((repo_copy / "artifacts" / "eval" / "metrics.json").read_text())
    assert set(ev) >= {"clean", "cluttered", "ood1", "ood2", "ood3"}
    rollouts = json.loads((repo_copy / "artifacts" / "eval" / "rollouts.json").read_text())["rollouts"]
    safe = rollouts["clean"]["safe"]
    assert len(safe) == 2 and all(len(r["status"]) > 0 for r in safe)
