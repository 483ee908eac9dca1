"""How fast RECOG falls off the demos, and whether the splat or the encoder makes it fall.

Issue 14 asks the grid's h to agree in sign with the directly scored h near S's boundary. The grid stores
RECOG at lattice nodes, which sit up to half a step (here 2.5 cm and 10 deg per axis) from the demo states;
this measures what RECOG does over that distance:

- RECOG of views at the test demo poses moved by a fraction r of one lattice step (every position axis and
  every rotation axis at once: a random direction of length r x pos_step and a random rotation of angle
  r x rot_step), rendered by the splat and by the synthetic scene's ground truth (same poses, same encoder);
- the same with the embedding statistics refitted on random crops of the train frames (the policy's own
  training augmentation, ``policy.model.crop``), calibrated the embed stage's way on the calib renders;
- the grid's interpolated rho at the test demo states against their directly scored RECOG.

Usage (after `dvc repro grid`, synthetic demos): python scripts/recog_falloff.py [--crops 8]
About 400 renders of each renderer and ``crops`` x the train frames embedded; 2 to 3 minutes on 2 cores.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

import safeset
from pipeline.alignment import resolve_eef_from_cam
from pipeline.candidates import xi_to_pose
from pipeline.demo_store import read_demo_store
from pipeline.images import to_uint8
from pipeline.recog import GroundTruthRenderer, Recog, calibrate, fit_gaussian, load_recog
from pipeline.scoring import ScoreArtifact
from pipeline.splat import SplatRenderer
from safeset.conventions import matrix_to_quat
from stages.common import load_params, setup_logging
from stages.embed import SPLIT_CODES, EmbedConfig


@dataclass
class FalloffConfig:
    """RECOG off the demos: splat against ground truth, plain against crop-augmented statistics."""

    fractions: tuple[float, ...] = (0.0, 0.125, 0.25, 0.5, 1.0)
    """Moves, as fractions of one lattice step (position and rotation together)."""
    frame_stride: int = 4
    """Every this many frames of each test episode."""
    crops: int = 8
    """Random crops per train frame for the augmented statistics (0: skip them)."""
    scores: Path = Path("artifacts/score")
    """The score stage's output (the lattice step and the grid's test demo states)."""
    safeset: Path = Path("artifacts/safeset.zarr")
    """The shipped artifact (its interpolated rho at the test demo states)."""
    seed: int = 0
    out: Path | None = None
    """Also write the results as JSON here."""


def _moved(rng: np.random.Generator, T: np.ndarray, r: float, pos_step: float, rot_step: float) -> np.ndarray:
    n = len(T)
    d = rng.normal(size=(n, 3))
    a = rng.normal(size=(n, 3))
    out = T.copy()
    out[:, :3, 3] += d / np.linalg.norm(d, axis=1, keepdims=True) * pos_step * r
    rot = Rotation.from_rotvec(a / np.linalg.norm(a, axis=1, keepdims=True) * rot_step * r).as_matrix()
    out[:, :3, :3] = rot @ T[:, :3, :3]
    return out


@torch.no_grad()
def _crop_embeddings(encoder, images: np.ndarray, crops: int, seed: int) -> np.ndarray:
    gen = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(crops):
        for s in range(0, len(images), 64):
            x = encoder.preprocess(torch.from_numpy(np.ascontiguousarray(images[s:s + 64])), random_crop=True,
                                   generator=gen)
            out.append(torch.flatten(encoder.net(x), start_dim=1).numpy())
    return np.concatenate(out)


def run(cfg: FalloffConfig, embed_cfg: EmbedConfig) -> dict:
    ds = read_demo_store(embed_cfg.demos)
    if "scene" not in ds.extra.get("synthetic", {}):
        raise SystemExit(f"{embed_cfg.demos}: not synthetic demos (no ground-truth scene to compare with)")
    recog = load_recog(embed_cfg.out_dir / "recog.npz")
    encoder = recog.load_encoder(renders=False)
    eef_from_cam = resolve_eef_from_cam(embed_cfg.alignment, ds.eef_from_cam, demos=embed_cfg.demos).eef_from_cam
    art = ScoreArtifact.load(cfg.scores)
    pos_step, rot_step = float(art.step[0]), float(art.step[3])
    K, (W, H) = ds.K, ds.image_size
    splat = SplatRenderer.from_ply(str(embed_cfg.splat))
    truth = GroundTruthRenderer(ds.extra["synthetic"]["scene"], supersample=embed_cfg.gt_supersample)
    test = [ds.episode(n) for n in ds.test]
    T = np.concatenate([e.world_from_eef[::cfg.frame_stride] for e in test])

    rng = np.random.default_rng(cfg.seed)
    views: dict[float, dict[str, np.ndarray]] = {}
    for r in cfg.fractions:
        Tm = _moved(rng, T, r, pos_step, rot_step)
        s = recog.composite(to_uint8(splat.render(Tm @ eef_from_cam, K, W, H).rgb))
        g = recog.composite(truth.render_uint8(Tm @ ds.eef_from_cam, K, W, H))
        views[r] = {"splat": encoder.embed(s), "truth": encoder.embed(g)}

    stats = {"plain": recog}
    if cfg.crops:
        emb = np.load(embed_cfg.out_dir / "embeddings.npz")
        train = np.concatenate([np.asarray(ds.episode(n).images) for n in ds.train])
        aug = Recog(stats=fit_gaussian(_crop_embeddings(encoder, train, cfg.crops, cfg.seed)),
                    calibration=recog.calibration, encoder=recog.encoder)
        calib = emb["render"][emb["real_split"][emb["render_index"]] == SPLIT_CODES["calib"]]
        aug.calibration = calibrate(aug.d2(calib), embed_cfg.method, embed_cfg.anchor_quantile)
        stats[f"crops x{cfg.crops}"] = aug

    result: dict = {"states": len(T), "pos_step_m": pos_step, "rot_step_deg": float(np.rad2deg(rot_step)),
                    "recog": {}}
    print(f"RECOG at {len(T)} test demo poses moved by r x ({100 * pos_step:.0f} cm, {np.rad2deg(rot_step):.0f} deg)")
    print(f"{'statistics':<12}{'r':>7}{'splat med':>11}{'q25':>7}{'truth med':>11}{'q25':>7}{'corr':>7}")
    for name, rec in stats.items():
        rows = {}
        for r, v in views.items():
            s, g = rec.score(v["splat"]), rec.score(v["truth"])
            rows[f"{r:g}"] = {"splat_median": float(np.median(s)), "splat_q25": float(np.quantile(s, 0.25)),
                              "truth_median": float(np.median(g)), "truth_q25": float(np.quantile(g, 0.25)),
                              "corr": float(np.corrcoef(s, g)[0, 1])}
            row = rows[f"{r:g}"]
            print(f"{name:<12}{r:>7g}{row['splat_median']:>11.3f}{row['splat_q25']:>7.3f}"
                  f"{row['truth_median']:>11.3f}{row['truth_q25']:>7.3f}{row['corr']:>7.2f}")
        result["recog"][name] = rows

    ss = safeset.load(cfg.safeset)
    Tt = xi_to_pose(art.test.xi, art.world_from_ref[:3, :3])
    c = ss.components_batch(Tt[:, :3, 3], matrix_to_quat(Tt[:, :3, :3]))
    ok = c.on_support & (c.fov > 1e-3)
    direct = art.test.s[ok] / c.fov[ok]
    result["grid_test_states"] = {"n": int(ok.sum()), "rho_grid_median": float(np.median(c.rho[ok])),
                                  "rho_direct_median": float(np.median(direct)),
                                  "median_error": float(np.median(c.rho[ok] - direct))}
    g = result["grid_test_states"]
    print(f"grid at {g['n']} test demo states: interpolated rho median {g['rho_grid_median']:.3f}, directly scored "
          f"{g['rho_direct_median']:.3f} (median error {g['median_error']:+.3f})")
    if cfg.out:
        cfg.out.write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    import tyro

    setup_logging()
    torch.set_num_threads(2)
    run(tyro.cli(FalloffConfig, description=__doc__.splitlines()[0]), load_params(EmbedConfig, "embed"))
