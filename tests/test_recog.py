"""Embedding statistics and calibrated RECOG against known distributions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.recog import (
    SCORE_FLOOR,
    Calibration,
    GaussianStats,
    Recog,
    RecogFileError,
    auroc,
    calibrate,
    fit_gaussian,
    lattice_step_poses,
    load_recog,
    mahalanobis_sq,
    perturbed_poses,
    rotation_angle,
    static_pixels,
)
from safeset.conventions import make_pose, so3_exp

# Ledoit-Wolf with N = 100 D is within a few percent of the true D^2 (its bias shrinks like D / N).
D2_REL_TOL = 0.05
# np.quantile interpolates between samples, so quantile(log d2) and log(quantile(d2)) differ slightly.
ANCHOR_TOL = 1e-6
# With the anchor at the 0.95 quantile, the median of the calibration sample scores ~0.95.
HELDOUT_MEDIAN_MIN = 0.9


def _random_gaussian(rng: np.random.Generator, d: int) -> tuple[np.ndarray, np.ndarray]:
    A = rng.normal(size=(d, d))
    eigs = np.geomspace(0.05, 5.0, d)  # anisotropic: a plain identity would hide scaling errors
    Q, _ = np.linalg.qr(A)
    return rng.normal(size=d) * 3.0, (Q * eigs) @ Q.T


def test_d2_matches_true_gaussian() -> None:
    rng = np.random.default_rng(0)
    d = 16
    mean, cov = _random_gaussian(rng, d)
    train = rng.multivariate_normal(mean, cov, size=100 * d)
    test = rng.multivariate_normal(mean, cov, size=500)
    stats = fit_gaussian(train)
    true = mahalanobis_sq(test, mean, np.linalg.inv(cov))
    est = mahalanobis_sq(test, stats.mean, stats.precision)
    rel = np.abs(est - true) / true
    assert np.median(rel) < D2_REL_TOL, np.median(rel)
    assert abs(est.mean() / d - 1.0) < 2 * D2_REL_TOL  # E[D^2] = D for in-distribution samples
    assert 0.0 <= stats.shrinkage < 0.1
    np.testing.assert_allclose(stats.precision, stats.precision.T)


def test_fewer_frames_than_dimensions_512d() -> None:
    rng = np.random.default_rng(1)
    d, n = 512, 200  # singular sample covariance: Ledoit-Wolf keeps the precision finite and SPD
    latent = rng.normal(size=(n + 100, 32)) @ rng.normal(size=(32, d)) + 0.1 * rng.normal(size=(n + 100, d))
    stats = fit_gaussian(latent[:n])
    assert np.all(np.isfinite(stats.precision)) and np.linalg.eigvalsh(stats.precision).min() > 0
    assert stats.shrinkage > 0
    d2_held = mahalanobis_sq(latent[n:], stats.mean, stats.precision)
    cal = calibrate(d2_held[:50], "loglogistic")
    s = cal.score(d2_held[50:])
    assert s.dtype == np.float32 and np.all(s > 0) and np.median(s) > 0.5


def test_no_float32_underflow_at_512d() -> None:
    rng = np.random.default_rng(7)
    d = 512
    emb = rng.normal(size=(2600, d)) * np.geomspace(0.1, 2.0, d)
    stats = fit_gaussian(emb[:2000])
    d2 = mahalanobis_sq(emb[2000:], stats.mean, stats.precision)  # in distribution: D^2 ~ 512
    # The paper's exp(-D^2 / 2) underflows float32 for every in-distribution view...
    assert np.all(np.exp(-0.5 * d2).astype(np.float32) == 0.0)
    assert np.all(calibrate(d2, "paper").score(d2) == np.float32(SCORE_FLOOR))
    # ...the calibrated score does not, and a held-out in-distribution view scores high.
    s = calibrate(d2[:300], "loglogistic").score(d2[300:])
    assert np.all(s > 0) and np.median(s) > HELDOUT_MEDIAN_MIN


def test_zero_variance_is_refused() -> None:
    with pytest.raises(ValueError, match="zero variance"):
        fit_gaussian(np.ones((10, 4)))
    with pytest.raises(ValueError, match="at least 2"):
        fit_gaussian(np.ones((1, 4)))


@pytest.mark.parametrize("method", ["loglogistic", "chi2", "paper"])
def test_recog_properties(method: str) -> None:
    rng = np.random.default_rng(2)
    d2_cal = rng.chisquare(64, size=300)
    cal = calibrate(d2_cal, method)
    d2 = np.concatenate([[0.0], np.geomspace(1e-6, 1e12, 2000), [1e300, np.inf]])
    s = cal.score(d2)
    assert s.dtype == np.float32
    assert np.all(s > 0) and np.all(s <= 1)  # (0, 1] everywhere, also for D^2 = 0 and D^2 = inf
    assert np.all(np.diff(s) <= 0)  # monotone (non-increasing after float32 rounding)
    s64 = cal.score64(d2)
    core = (s64 > 1e-30) & (s64 < 1 - 1e-12)
    assert np.all(np.diff(s64[core]) < 0)  # strictly decreasing where it is not saturated
    if method != "paper":
        assert np.median(cal.score(d2_cal)) > (HELDOUT_MEDIAN_MIN if method == "loglogistic" else 0.4)


def test_loglogistic_anchor_and_chi2_pvalues() -> None:
    rng = np.random.default_rng(3)
    d2_cal = rng.chisquare(32, size=2000) * 1.7
    for q in (0.5, 0.9, 0.95):
        cal = calibrate(d2_cal, "loglogistic", anchor_quantile=q)
        assert abs(cal.score64(np.array([np.quantile(d2_cal, q)]))[0] - 0.5) < ANCHOR_TOL
    chi = calibrate(d2_cal, "chi2")
    assert abs(chi.params["dof"] - 32) < 3 and abs(chi.params["scale"] - 1.7) < 0.2
    p = chi.score64(rng.chisquare(32, size=2000) * 1.7)
    assert abs(np.mean(p < 0.1) - 0.1) < 0.03  # a calibrated p-value
    with pytest.raises(ValueError, match="'nope'"):
        Calibration("nope")


def test_save_load_roundtrip(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    emb = rng.normal(size=(100, 8))
    mask = np.zeros((6, 5), bool)
    mask[-2:] = True
    fill = rng.integers(0, 255, (6, 5, 3), dtype=np.uint8)
    r = Recog(fit_gaussian(emb), calibrate(rng.chisquare(8, 50)), {"encoder_id": "x", "weights_hash": "h",
              "tap": "feature", "dim": 8, "spec": None}, static_mask=mask, static_fill=fill, extra={"a": 1})
    path = r.save(tmp_path / "recog.npz")
    back = load_recog(path)
    q = rng.normal(size=(7, 8))
    np.testing.assert_array_equal(back.d2(q), r.d2(q))
    np.testing.assert_array_equal(back.score(q), r.score(q))
    assert back.encoder["encoder_id"] == "x" and back.extra == {"a": 1} and back.dim == 8
    views = rng.integers(0, 255, (2, 6, 5, 3), dtype=np.uint8)
    comp = back.composite(views)
    assert np.all(comp[:, -2:] == fill[-2:]) and np.all(comp[:, :-2] == views[:, :-2])
    with pytest.raises(ValueError, match=r"\[B, 8\]"):
        back.d2(np.zeros((2, 3)))
    (tmp_path / "bad.npz").write_bytes(b"junk")
    with pytest.raises(RecogFileError, match="bad.npz"):
        load_recog(tmp_path / "bad.npz")


def test_static_pixels_find_a_fixed_overlay() -> None:
    rng = np.random.default_rng(5)
    frames = rng.integers(0, 255, (30, 10, 12, 3), dtype=np.uint8)
    frames[:, 7:, :3] = 20  # a dark gripper finger in the bottom-left corner
    mask, fill = static_pixels(frames, std_max=3.0)
    assert mask[7:, :3].all() and mask.sum() == 9 and np.all(fill[7:, :3] == 20)
    assert static_pixels(frames[:5]) is None


def test_perturbed_poses_are_far_from_every_demo_pose() -> None:
    rng = np.random.default_rng(6)
    demo = np.stack([make_pose(so3_exp(rng.normal(0, 0.2, 3)), [0.3 + 0.01 * i, 0.0, 0.3]) for i in range(20)])
    poses, kinds = perturbed_poses(rng, demo[:5], demo, 40, (30.0, 60.0), (0.15, 0.25), min_z=0.1)
    assert len(poses) == 40 and set(kinds.tolist()) == {0, 1}
    for T in poses:
        far_pos = np.linalg.norm(demo[:, :3, 3] - T[:3, 3], axis=1) >= 0.15
        far_rot = np.rad2deg(rotation_angle(demo[:, :3, :3], T[:3, :3])) >= 30.0 - 1e-9
        assert np.all(far_pos | far_rot) and T[2, 3] >= 0.1


@pytest.mark.parametrize("steps", [1, 2])
def test_lattice_step_poses_are_k_steps_along_one_grid_axis(steps: int) -> None:
    """Each hard negative is its seed moved by k * pos_step along one position axis, or k * rot_step along one
    rotation axis, of the grid coordinates xi = (p, Log(R_ref^T R))."""
    from pipeline.candidates import pose_to_xi

    rng = np.random.default_rng(7)
    R_ref = so3_exp(np.array([0.1, -0.2, 0.3]))
    seeds = np.stack([make_pose(R_ref @ so3_exp(rng.normal(0, 0.15, 3)), [0.3 + 0.02 * i, 0.0, 0.3])
                      for i in range(6)])
    pos_step, rot_step = 0.05, np.deg2rad(20.0)
    poses, kinds = lattice_step_poses(rng, seeds, R_ref, 40, steps, 0.05, 20.0, min_z=0.25)
    assert len(poses) == 40 and (kinds == 1).sum() == 20 and (kinds == 0).sum() == 20
    xi_seeds, xi = pose_to_xi(seeds, R_ref), pose_to_xi(poses, R_ref)
    step = np.array([pos_step] * 3 + [rot_step] * 3)
    for x, kind, T in zip(xi, kinds, poses, strict=True):
        # The seed it came from: the one whose xi differs on a single axis by exactly k steps.
        diff = (x[None] - xi_seeds) / step
        one_axis = [d for d in diff if np.sum(np.abs(d) > 1e-6) == 1]
        assert one_axis, x
        d = one_axis[0]
        axis = int(np.argmax(np.abs(d)))
        np.testing.assert_allclose(abs(d[axis]), steps, atol=1e-6)
        assert (axis < 3) == (kind == 1) and T[2, 3] >= 0.25
    with pytest.raises(ValueError, match="steps >= 1"):
        lattice_step_poses(rng, seeds, R_ref, 4, 0, 0.05, 20.0)


def test_auroc() -> None:
    assert auroc(np.array([1.0, 2.0]), np.array([3.0, 4.0])) == 1.0
    assert auroc(np.array([3.0, 4.0]), np.array([1.0, 2.0])) == 0.0
    with pytest.raises(ValueError, match="both classes"):
        auroc(np.array([]), np.array([1.0]))


def test_gaussian_stats_shapes() -> None:
    s = GaussianStats(np.zeros(3), np.eye(3), 0.1, 10)
    np.testing.assert_allclose(mahalanobis_sq(np.array([[1.0, 2.0, 2.0]]), s.mean, s.precision), [9.0])
