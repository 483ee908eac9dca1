"""Stages `score` and `grid` end to end on tiny synthetic demos, with an analytic view scorer."""

import json

import numpy as np
import pytest

import safeset
from pipeline.candidates import CandidateConfig, LatticeConfig
from pipeline.scoring import ScoreParams
from pipeline.sources.synthetic import SyntheticConfig
from stages import demos, grid, score

RECOG_SIGMA_DEG = 30.0
SCORING = ScoreParams(chunk_size=512, n_verify=200, max_renders=10**6, n_probes=1500, false_inside_target=0.05)
# Dense candidates and a dilated support: 5 tiny demos must still cover the held-out episode's cells.
CANDIDATES = CandidateConfig(demo_stride=2, sphere_deltas_deg=(-24.0, -12.0, 12.0, 24.0), n_rpy=6)
LATTICE = LatticeConfig(pos_step=0.04, rot_step_deg=15.0, support_dilation=1)  # the analytic RECOG: a Gaussian of the angle between view axis and goal direction


def analytic_scorer(goal):
    def scorer(world_from_cam):
        v = goal - world_from_cam[:, :3, 3]
        cos = np.einsum("ni,ni->n", world_from_cam[:, :3, 2], v) / np.linalg.norm(v, axis=1)
        ang = np.degrees(np.arccos(np.clip(cos, -1, 1)))
        return np.exp(-0.5 * (ang / RECOG_SIGMA_DEG) ** 2), np.full(len(world_from_cam), np.inf)

    return scorer


def build_small_pipeline(tmp, extra_layouts: list[str]):
    """demos -> score (analytic scorer) -> grid in ``tmp``; returns the demo store."""
    syn = SyntheticConfig(n_demos=8, frames=12, width=32, height=32, supersample=1)
    demos.run(demos.DemosConfig(synthetic=syn, out=tmp / "demos.zarr", report_dir=tmp / "demos"))
    from pipeline.demo_store import read_demo_store

    ds = read_demo_store(tmp / "demos.zarr")
    scfg = score.ScoreConfig(demos=tmp / "demos.zarr", alignment=tmp / "none.json", out_dir=tmp / "score",
                             cache_dir=tmp / "cache", candidates=CANDIDATES, lattice=LATTICE,
                             scoring=SCORING)
    score.run(scfg, scorer=analytic_scorer(ds.world_from_goal[:3, 3]), identity={"encoder_id": "analytic"})
    grid.run(grid.GridStageConfig(scores=tmp / "score", out=tmp / "safeset.zarr", report_dir=tmp / "grid",
                                  extra_layouts=extra_layouts))
    return ds


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pipe")
    return tmp, build_small_pipeline(tmp, extra_layouts=["zip"])


def test_artifact_and_metrics(built) -> None:
    tmp, ds = built
    m = json.loads((tmp / "grid" / "metrics.json").read_text())
    sm = json.loads((tmp / "score" / "metrics.json").read_text())
    # Calibrated on the calib split, reported on the test split.
    assert sm["calib_demo_inside_fraction"] >= 0.95 and m["demo_inside_fraction_calib"] >= 0.95
    assert m["demo_inside_fraction"] >= 0.8
    assert m["unseen_outside_fraction"] == 1.0
    # Off-node fidelity on test probes the calibration never saw (an analytic, smooth RECOG).
    assert m["offnode_inside_probes"] > 50 and m["offnode_false_inside_rate"] <= 0.1
    assert m["tau_grid"] == pytest.approx(m["tau"] + m["offnode_margin"]) and m["offnode_margin"] >= 0
    assert sm["probe_renders"] >= SCORING.n_probes
    assert m["inside_nodes"] > 0 and m["safe_set_volume"] > 0
    assert (tmp / "grid" / "slices.png").exists()
    assert sm["verify_sign_changes"] == 0 and sm["renders"] < sm["support_nodes"]
    assert sm["render_reduction_bound"] >= 1.0 and 0 < sm["boundary_nodes"] < sm["support_nodes"]
    assert len(sm["inside_thickness_nodes"]) == 6 and min(sm["inside_thickness_nodes"]) >= 1.0
    assert 0.0 <= sm["inside_at_support_edge"] <= 1.0
    assert sm["views_from_cache"] == 0 and sm["renders_per_s"] > 0
    assert m["renders_per_s"] == sm["renders_per_s"] and m["render_reduction"] == sm["render_reduction"]
    ss = safeset.load(tmp / "safeset.zarr")
    # The grasp pose itself (end of every demo) is inside; far above the table is outside.
    end = ds.episodes[0].world_from_eef[-1]
    from safeset.conventions import matrix_to_quat

    q = matrix_to_quat(end[:3, :3])
    assert ss.h(end[:3, 3], q) >= 0
    assert ss.h(end[:3, 3] + [0, 0, 1.0], q) < 0
    # Directory and zip layouts give identical values.
    zz = safeset.load(tmp / "safeset.zarr.zip")
    rng = np.random.default_rng(0)
    pts = end[:3, 3] + rng.normal(0, 0.05, size=(50, 3))
    np.testing.assert_array_equal(ss.h_batch(pts, np.tile(q, (50, 1))), zz.h_batch(pts, np.tile(q, (50, 1))))


def test_score_resumes_from_cache(built) -> None:
    tmp, ds = built
    calls = []
    base = analytic_scorer(ds.world_from_goal[:3, 3])

    def counting(poses):
        calls.append(len(poses))
        return base(poses)

    scfg = score.ScoreConfig(demos=tmp / "demos.zarr", alignment=tmp / "none.json", out_dir=tmp / "score2",
                             cache_dir=tmp / "cache", candidates=CANDIDATES, lattice=LATTICE,
                             scoring=SCORING)
    score.run(scfg, scorer=counting, identity={"encoder_id": "analytic"})
    assert calls == []  # every chunk came from the first run's cache
    m = json.loads((tmp / "score2" / "metrics.json").read_text())
    assert m["views_from_cache"] == m["views_scored"] > 0 and m["renders_per_s"] is None
    a = np.load(tmp / "score" / "scores.npz")
    b = np.load(tmp / "score2" / "scores.npz")
    np.testing.assert_array_equal(a["rho"], b["rho"])


def test_grid_rejects_missing_scores(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="dvc repro score"):
        grid.run(grid.GridStageConfig(scores=tmp_path / "nope", out=tmp_path / "s.zarr", report_dir=tmp_path / "g"))
    assert not (tmp_path / "s.zarr").exists()


class GoToGrasp:
    """A scripted policy: a proportional controller to the grasp pose (what a good BC policy does)."""

    def __init__(self, grasp, gain=1.5):
        self.grasp, self.gain = grasp, gain

    def act(self, image, world_from_eef, gripper):
        from safeset.conventions import so3_log

        v = self.gain * (self.grasp[:3, 3] - world_from_eef[:3, 3])
        w = self.gain * so3_log(self.grasp[:3, :3] @ world_from_eef[:3, :3].T)
        return np.concatenate([v, w, [0.08]])


def test_evaluate_every_condition(built) -> None:
    from pipeline.sources.synthetic import grasp_pose
    from pipeline.world import WorldConfig
    from stages import evaluate

    tmp, ds = built
    cfg = evaluate.EvaluateConfig(demos=tmp / "demos.zarr", safeset=tmp / "safeset.zarr", out_dir=tmp / "eval",
                                  rollouts=3, modes=("raw", "safe"), world=WorldConfig(horizon=20), novel_objects=2,
                                  direct_states=40)
    evaluate.run(cfg, policy=GoToGrasp(grasp_pose(ds.world_from_goal)), scorer=analytic_scorer(ds.world_from_goal[:3, 3]))
    m = json.loads((tmp / "eval" / "metrics.json").read_text())
    for cond in evaluate.CONDITIONS:
        for mode in ("raw", "safe"):
            r = m[cond][mode]
            assert set(r) >= {"n", "successes", "success_rate", "success_ci95_low", "intervention_rate", "violation_rate"}
            assert 0 <= r["success_rate"] <= 1 and 0 <= r["violation_rate"] <= 1
        assert m[cond]["raw"]["intervention_rate"] == 0
        assert (tmp / "eval" / f"rollouts_{cond}.png").exists()
    # The scripted policy succeeds from the demos' start distribution, and the filter keeps it inside S.
    assert m["clean"]["raw"]["success_rate"] == 1.0
    assert m["clean"]["safe"]["violation_rate"] <= 0.05
    assert "| Clean |" in (tmp / "eval" / "table.md").read_text()
    # Discrete-time invariance with perfect tracking: safe rollouts started inside S never leave it.
    inv = m["invariance"]
    assert inv["rollouts"] > 0 and inv["stored_h_negative_states"] == 0
    assert inv["direct_states"] > 0 and 0.0 <= inv["direct_h_negative_rate"] <= 1.0


def _poses_near_demos(ds, n, seed):
    """Random poses around the demo states (positions +-4 cm, orientations +-10 deg): in cells, off the nodes."""
    from safeset.conventions import matrix_to_quat, so3_exp

    rng = np.random.default_rng(seed)
    T = np.concatenate([e.world_from_eef for e in ds.episodes])[rng.integers(0, sum(e.length for e in ds.episodes), n)]
    pos = T[:, :3, 3] + rng.uniform(-0.04, 0.04, (n, 3))
    R = so3_exp(rng.uniform(-1, 1, (n, 3)) * np.deg2rad(10.0)) @ T[:, :3, :3]
    return pos, matrix_to_quat(R)


def test_pipeline_built_grid_gradient_is_the_slope_of_its_h(built) -> None:
    """On the artifact the pipeline assembled: runtime grad vs central differences of runtime h along random
    twists, at random in-cell points (away from min() kinks and cell faces, where h is not differentiable)."""
    tmp, ds = built
    from safeset.conventions import matrix_to_quat, quat_to_matrix, so3_exp

    ss = safeset.load(tmp / "safeset.zarr")
    pos, quat = _poses_near_demos(ds, 3000, 1)
    h, g = ss.h_and_grad_batch(pos, quat)
    rng = np.random.default_rng(2)
    u = rng.normal(size=(len(pos), 6))
    R = quat_to_matrix(quat)

    def h_at(eps):
        Rn = so3_exp(u[:, 3:] * eps) @ R
        return ss.h_batch(pos + u[:, :3] * eps, matrix_to_quat(Rn))

    eps = 1e-6
    fd, fd2 = (h_at(eps) - h_at(-eps)) / (2 * eps), (h_at(2 * eps) - h_at(-2 * eps)) / (4 * eps)
    smooth = (h != ss.h_out) & (np.abs(fd - fd2) < 1e-6 * (1 + np.abs(fd)))
    assert smooth.sum() > 0.5 * len(pos)
    pred = np.einsum("ni,ni->n", g, u)
    np.testing.assert_allclose(pred[smooth], fd[smooth], rtol=1e-4, atol=1e-4)


def test_pipeline_built_grid_one_step_invariance(built) -> None:
    """Property on the pipeline's artifact: 10^5 random states inside S and nominal actions in the evaluation
    world's box; the returned action's successor keeps h >= (1 - gamma) h on the shipped grid."""
    from pipeline.world import WorldConfig, step_pose
    from safeset.conventions import matrix_to_quat, pose_from_pos_quat

    tmp, ds = built
    ss = safeset.load(tmp / "safeset.zarr")
    n = 100_000 if ss.backend == "numba" else 3_000
    pos, quat = _poses_near_demos(ds, 6 * n, 3)
    h = ss.h_batch(pos, quat)
    keep = np.flatnonzero(h >= 0)[:n]
    assert len(keep) == n
    rng = np.random.default_rng(4)
    u_max = WorldConfig().u_max
    u_nom = rng.normal(size=(n, 6)) * u_max * rng.choice([0.1, 1.0, 5.0], size=(n, 1))
    statuses = {}
    succ = np.empty((n, 4, 4))
    for j, i in enumerate(keep):
        res = ss.filter(pos[i], quat[i], u_nom[j], u_min=-u_max, u_max=u_max)
        statuses[res.status] = statuses.get(res.status, 0) + 1
        assert np.all(np.abs(res.u) <= u_max + 1e-12)
        succ[j] = step_pose(pose_from_pos_quat(pos[i], quat[i]), res.u, ss.dt)
    h_next = ss.h_batch(succ[:, :3, 3], matrix_to_quat(succ[:, :3, :3]))
    assert int(np.sum(h_next < (1 - ss.gamma) * h[keep] - 1e-9)) == 0
    assert set(statuses) <= {"ok", "intervened", "backoff"} and statuses.get("intervened", 0) > 0


def test_score_and_grid_rerun_from_scratch_are_identical(built) -> None:
    """Issue 15 item 6: the same inputs, no cache: identical scores (nodes, probes, calibration) and artifact."""
    import zarr

    tmp, ds = built
    scfg = score.ScoreConfig(demos=tmp / "demos.zarr", alignment=tmp / "none.json", out_dir=tmp / "score3",
                             cache_dir=tmp / "cache3", candidates=CANDIDATES, lattice=LATTICE, scoring=SCORING)
    score.run(scfg, scorer=analytic_scorer(ds.world_from_goal[:3, 3]), identity={"encoder_id": "analytic"})
    a, b = np.load(tmp / "score" / "scores.npz"), np.load(tmp / "score3" / "scores.npz")
    assert set(a.files) == set(b.files)
    for k in a.files:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    grid.run(grid.GridStageConfig(scores=tmp / "score3", out=tmp / "safeset3.zarr", report_dir=tmp / "grid3",
                                  extra_layouts=[]))
    for name in ("rho", "h", "sdist", "support"):
        np.testing.assert_array_equal(zarr.open_group(str(tmp / "safeset.zarr"), mode="r")[name][...],
                                      zarr.open_group(str(tmp / "safeset3.zarr"), mode="r")[name][...], err_msg=name)


def test_score_stage_writes_a_loadable_artifact(built) -> None:
    """The score stage's folder loads as a ScoreArtifact whose node scores match its metrics (nothing zeroed)."""
    from pipeline.scoring import NodeStatus, ScoreArtifact

    tmp, _ = built
    art = ScoreArtifact.load(tmp / "score")
    sm = json.loads((tmp / "score" / "metrics.json").read_text())
    sc = art.scores
    assert (sc.renders, sc.final_renders, sc.budget_reached) == (sm["renders"], sm["final_renders"],
                                                                 sm["render_budget_reached"])
    assert (sc.verify_checked, sc.verify_checked_predicted, sc.verify_sign_changes,
            sc.verify_unsafe_sign_changes) == (sm["verify_checked"], sm["verify_checked_predicted"],
                                               sm["verify_sign_changes"], sm["verify_unsafe_sign_changes"])
    assert sc.verify_checked > 0 and sc.upper is not None and sc.upper.shape == sc.fov.shape
    assert int(np.sum(sc.status == NodeStatus.GATED)) == sm["gated_out"]
    assert round(art.tau_grid, 4) == sm["tau_grid"] and round(art.tau_gate, 4) == sm["tau_gate"]
    assert 0 < len(art.probe.xi) <= sm["probe_renders"]  # the last round's probes (earlier rounds also count)
    assert art.shape == tuple(np.load(tmp / "score" / "scores.npz")["shape"])


@pytest.mark.parametrize("layout", ["directory", "zip"])
def test_grid_gate_failure_keeps_the_previous_artifact(built, tmp_path, layout) -> None:
    """A grid run whose artifact excludes the test demos stops and leaves the previous good artifact as it was."""
    import dataclasses
    import shutil

    from pipeline.scoring import ScoreArtifact, ScoredStates
    from safeset.errors import SafesetInputError

    tmp, _ = built
    good = tmp_path / ("safeset.zarr" if layout == "directory" else "safeset.zip")
    grid.run(grid.GridStageConfig(scores=tmp / "score", out=good, report_dir=tmp_path / "grid", layout=layout,
                                  extra_layouts=[]))
    before = {p.relative_to(good): p.read_bytes() for p in good.rglob("*") if p.is_file()} if good.is_dir() \
        else good.read_bytes()
    art = ScoreArtifact.load(tmp / "score")
    far = ScoredStates(xi=art.test.xi + 10.0, s=art.test.s, m_low=art.test.m_low)  # test states off the grid
    shutil.copytree(tmp / "score", tmp_path / "score_bad")
    dataclasses.replace(art, test=far).save(tmp_path / "score_bad")
    with pytest.raises(SafesetInputError, match="test demo states are inside"):
        grid.run(grid.GridStageConfig(scores=tmp_path / "score_bad", out=good, report_dir=tmp_path / "grid",
                                      layout=layout, extra_layouts=[]))
    after = {p.relative_to(good): p.read_bytes() for p in good.rglob("*") if p.is_file()} if good.is_dir() \
        else good.read_bytes()
    assert after == before
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["grid", "score_bad", good.name])
    assert safeset.load(good).attrs["tau"] > 0


def test_grid_records_non_finite_parameters_as_params_yaml_spells_them(built, tmp_path) -> None:
    """Lift's `score.scoring.occlusion_tol: .inf` reaches the artifact's attributes (JSON has no inf) as `.inf`."""
    import copy
    import dataclasses
    import shutil

    from pipeline.scoring import ScoreArtifact

    tmp, _ = built
    art = ScoreArtifact.load(tmp / "score")
    params = copy.deepcopy(art.params)
    params["scoring"]["occlusion_tol"] = float("inf")
    params["scoring"]["tau_min"] = float("-inf")
    shutil.copytree(tmp / "score", tmp_path / "score_inf")
    dataclasses.replace(art, params=params).save(tmp_path / "score_inf")
    out = grid.run(grid.GridStageConfig(scores=tmp_path / "score_inf", out=tmp_path / "safeset.zarr",
                                        report_dir=tmp_path / "grid", extra_layouts=[]))
    recorded = safeset.load(out).attrs["params"]["score"]["scoring"]
    assert (recorded["occlusion_tol"], recorded["tau_min"]) == (".inf", "-.inf")
    assert recorded["kappa"] == art.params["scoring"]["kappa"]  # finite numbers stay numbers


FISHEYE_D = (0.08, -0.04, 0.01, -0.002)


def test_a_fisheye_lens_goes_from_the_demo_store_to_the_safe_set(built, tmp_path) -> None:
    """The demo store's lens reaches the shipped safe set: the score stage projects FOV through it, carries it
    in its artifact, the grid stage writes it beside K and the runtime evaluates FOV through it."""
    import dataclasses

    from pipeline.candidates import xi_to_pose
    from pipeline.demo_store import read_demo_store, write_demo_store
    from pipeline.scoring import ScoreArtifact
    from safeset import geometry

    tmp, ds = built
    fish = dataclasses.replace(read_demo_store(tmp / "demos.zarr"), camera_model="fisheye", D=FISHEYE_D)
    write_demo_store(fish, tmp_path / "demos.zarr")
    scfg = score.ScoreConfig(demos=tmp_path / "demos.zarr", alignment=tmp_path / "none.json",
                             out_dir=tmp_path / "score", cache_dir=tmp_path / "cache", candidates=CANDIDATES,
                             lattice=dataclasses.replace(LATTICE, pos_step=0.05, rot_step_deg=20.0),
                             scoring=SCORING)  # the default lattice: a quarter of the nodes of the fixture's
    score.run(scfg, scorer=analytic_scorer(ds.world_from_goal[:3, 3]), identity={"encoder_id": "analytic"})
    art = ScoreArtifact.load(tmp_path / "score")
    assert art.lens == fish.camera and not art.lens.is_pinhole
    # the stored node FOV is the lens's, not the pinhole's
    xi = art.lower + art.scores.support_idx * art.step
    C = xi_to_pose(xi, art.world_from_ref[:3, :3]) @ art.eef_from_cam
    args = (C, art.goal_position, art.K, art.width, art.height, art.fov_sigma)
    np.testing.assert_array_equal(art.scores.fov, geometry.fov(*args, camera=fish.camera)[0])
    assert np.max(np.abs(art.scores.fov - geometry.fov(*args)[0])) > 0.05
    grid.run(grid.GridStageConfig(scores=tmp_path / "score", out=tmp_path / "safeset.zarr",
                                  report_dir=tmp_path / "grid", extra_layouts=[]))
    ss = safeset.load(tmp_path / "safeset.zarr")
    assert ss.lens == fish.camera and ss.camera["model"] == "fisheye" and ss.camera["D"] == list(FISHEYE_D)
    m = json.loads((tmp_path / "grid" / "metrics.json").read_text())
    assert m["demo_inside_fraction"] >= 0.8 and m["unseen_outside_fraction"] == 1.0


@pytest.mark.parametrize("lens", ["pinhole", "fisheye", "opencv"])
def test_unseen_poses_put_the_goal_just_beyond_the_border(lens) -> None:
    """The unseen-view check turns the camera until the goal projects (through the lens) border_px beyond the
    nearer side border, and no further."""
    from safeset.camera import CameraModel
    from safeset.conventions import invert_pose, look_at, make_pose, so3_exp

    K = np.array([[30.0, 0.0, 16.0], [0.0, 30.0, 16.0], [0.0, 0.0, 1.0]])
    D = {"pinhole": (), "fisheye": FISHEYE_D, "opencv": (-0.3, 0.09, 0.001, -0.001, -0.01)}[lens]
    cam = CameraModel(K=K, width=32, height=32, model=lens, D=D)
    goal = np.array([0.5, 0.0, 0.05])
    rng = np.random.default_rng(0)
    eef_from_cam = make_pose(so3_exp([0.02, -0.01, 0.0]), [0.0, 0.02, 0.0])
    E = np.stack([look_at(goal + [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 0.3], goal
                          + rng.normal(0, 0.03, 3)) for _ in range(200)]) @ invert_pose(eef_from_cam)
    border = 2.0
    turned = grid.unseen_poses(E, eef_from_cam, goal, K, 32, border, camera=cam)
    cw = invert_pose(turned @ eef_from_cam)
    p = np.einsum("nij,j->ni", cw[:, :3, :3], goal) + cw[:, :3, 3]
    uv, valid = cam.project(p)
    assert valid.all()
    u = uv[:, 0]
    np.testing.assert_allclose(np.where(u > 16, u - (32 + border), -border - u), 0.0, atol=1e-6)
    if lens == "pinhole":  # the closed form, as before lenses
        np.testing.assert_array_equal(turned, grid.unseen_poses(E, eef_from_cam, goal, K, 32, border))


def _frames(ranges: str) -> list[int]:
    out: list[int] = []
    for part in filter(None, ranges.split(", ")):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def test_demo_coverage_breaks_the_grid_stages_numbers_down_per_episode(built) -> None:
    from scripts import demo_coverage

    tmp, ds = built
    res = demo_coverage.coverage(demo_coverage.DemoCoverageConfig(
        scores=tmp / "score", safeset=tmp / "safeset.zarr", demos=tmp / "demos.zarr", sweep=True))
    m = json.loads((tmp / "grid" / "metrics.json").read_text())
    for split, names, key in (("calib", ds.calib, "demo_inside_fraction_calib"), ("test", ds.test, "demo_inside_fraction")):
        rows = [r for r in res["episodes"] if r["split"] == split]
        assert [r["episode"] for r in rows] == list(names)
        assert [r["states"] for r in rows] == [ds.episode(n).length for n in names]
        n = sum(r["states"] for r in rows)
        # The grid stage's own numbers, measured with the same runtime on the same artifact.
        assert sum(r["inside_grid"] for r in rows) / n == pytest.approx(m[key], abs=1e-12)
        for r in rows:  # each state the grid leaves out is listed once, as out of S or kept out by the grid alone
            out_s, grid_only, in_grid_out_s = _frames(r["outside_S"]), _frames(r["grid_only"]), \
                _frames(r["inside_grid_outside_S"])
            assert len(out_s) + len(grid_only) == r["states"] - r["inside_grid"]
            assert not set(out_s) & set(grid_only)
            assert r["inside_S"] == r["states"] - len(out_s) - len(in_grid_out_s)
    # The interpolation bias against the runtime: where the rho term binds both the shipped and the direct h,
    # FOV * rho_grid - s = (h_grid + tau_grid) - (h_direct + tau).
    import safeset
    from pipeline.calibration import rho_bias, runtime_h
    from pipeline.scoring import ScoreArtifact, dense_rho

    art = ScoreArtifact.load(tmp / "score")
    rho = dense_rho(art.shape, art.scores)[0]
    st = art.probe  # many more states than the demos, and off the nodes
    bias = rho_bias(art, rho, st)
    h_grid = runtime_h(safeset.load(tmp / "safeset.zarr"), st.xi, art.world_from_ref[:3, :3])
    h_direct = st.h(art.tau, art.kappa)
    low = art.kappa * st.m_low
    binds = np.isfinite(bias) & (low > h_grid + 1e-6) & (low > h_direct + 1e-6)
    assert binds.sum() > 10 and np.all(np.isnan(bias[st.m_low < 0]))
    np.testing.assert_allclose(bias[binds], (h_grid + art.tau_grid - h_direct - art.tau)[binds], atol=1e-5)
    rows = [r for r in res["episodes"] if r["split"] == "calib"]
    first = rho_bias(art, rho, art.calib)[:rows[0]["states"]]
    assert rows[0]["rho_bias_median"] == pytest.approx(np.median(first[np.isfinite(first)]))
    test_bias = rho_bias(art, rho, art.test)  # the grid stage reports its median on the test split
    assert m["demo_rho_bias_median"] == pytest.approx(np.median(test_bias[np.isfinite(test_bias)]))
    test_rows = [r for r in res["episodes"] if r["split"] == "test"]
    assert sum(r["inside_S"] for r in test_rows) / sum(r["states"] for r in test_rows) == pytest.approx(
        m["demo_inside_direct_fraction"], abs=1e-12)
    # The sweep replays the score stage's calibration on its stored probes: its rule (the largest tau whose grid
    # keeps inside_fraction of the calib states) lands on the tau and margin the stage shipped.
    sm = json.loads((tmp / "score" / "metrics.json").read_text())
    first = next(r for r in res["sweep"] if r["margin"] is not None and r["calib_inside"] >= SCORING.inside_fraction)
    assert first["tau"] == pytest.approx(res["tau"], abs=1e-12) and first["margin"] == pytest.approx(res["margin"])
    assert first["calib_inside"] == pytest.approx(sm["calib_demo_inside_fraction"], abs=1e-4)


def test_demo_coverage_frame_ranges_and_a_changed_store() -> None:
    from safeset.errors import SafesetInputError
    from scripts import demo_coverage

    assert demo_coverage.frame_ranges(np.array([0, 1, 2, 5, 7, 8])) == "0-2, 5, 7-8"
    assert demo_coverage.frame_ranges(np.array([3])) == "3" and demo_coverage.frame_ranges(np.array([], int)) == ""
    with pytest.raises(SafesetInputError, match=r"the test episodes \['a', 'b'\] have 5 states .* scored 6"):
        demo_coverage.episode_rows("test", ["a", "b"], [2, 3], np.zeros(6), np.zeros(6))
