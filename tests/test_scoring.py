"""Candidate scoring and grid assembly with an analytic FOV/RECOG substitute (a test double)."""

from dataclasses import replace

import numpy as np
import pytest

from pipeline.candidates import (
    CandidateConfig,
    LatticeConfig,
    generate_candidates,
    grid_axes,
    node_xi,
    pose_to_xi,
    support_mask,
    xi_to_pose,
)
from pipeline.demo_store import assign_seeded_splits
from pipeline.goal import average_quaternion, estimate_goal, grasp_index
from pipeline.scoring import (
    ChunkCache,
    NodeGeometry,
    NodeStatus,
    ScoreParams,
    calibrate_tau,
    combine_h,
    dense_rho,
    fit_low_dim,
    fov_score,
    lattice_resolution,
    low_dim_margin,
    project_goal,
    recog_variation,
    score_poses,
    score_support,
)
from pipeline.sources.synthetic import grasp_pose
from safeset.camera import CameraModel
from safeset.conventions import invert_pose, look_at, make_pose, matrix_to_quat, so3_exp, so3_log
from safeset.errors import ConfigError


@pytest.fixture(scope="module")
def split_synthetic(tiny_synthetic):
    """The tiny dataset with seeded train / calib / test splits (one episode each)."""
    cfg, ds = tiny_synthetic
    return cfg, assign_seeded_splits(ds)


def test_grasp_index_and_goal(tiny_synthetic) -> None:
    cfg, ds = tiny_synthetic
    goal = estimate_goal(ds)
    assert goal.source == "object"
    np.testing.assert_allclose(goal.position, ds.world_from_goal[:3, 3])
    np.testing.assert_allclose(goal.R_ref, grasp_pose(ds.world_from_goal)[:3, :3], atol=1e-9)
    g = np.r_[np.full(5, 0.08), np.linspace(0.08, 0.05, 5)][:, None]
    assert grasp_index(g) == 6
    assert grasp_index(np.ones((7, 2))) == 6


def test_average_quaternion_sign_invariant() -> None:
    rng = np.random.default_rng(0)
    R0 = so3_exp([0.3, -0.2, 1.0])
    qs = np.stack([matrix_to_quat(R0 @ so3_exp(rng.normal(0, 0.02, 3))) for _ in range(50)])
    qs[::2] *= -1  # q and -q are the same rotation
    mean = average_quaternion(qs)
    np.testing.assert_allclose(mean, matrix_to_quat(R0), atol=0.01)


def test_fov_score_centre_edge_behind() -> None:
    K = np.array([[50.0, 0, 32], [0, 50.0, 32], [0, 0, 1]])
    goal = np.zeros(3)
    cams = np.stack([look_at([0, 0, 1.0], goal), look_at([0, 0, -1.0], [0, 0, -2.0]),
                     make_pose(so3_exp([0, 0.7, 0]), [0, 0, -1.0])])
    fov, uv, z = fov_score(cams, goal, K, 64, 64, sigma=0.35)
    assert fov[0] == pytest.approx(1.0)
    assert fov[1] == 0.0  # goal behind the camera
    assert z[2] > 0 and not (0 <= uv[2, 0] < 64) and fov[2] == 0.0  # in front but outside the image


def test_goal_projects_through_the_lens() -> None:
    """project_goal and fov_score with a camera: the lens's pixel (safeset.camera), NaN where it does not project;
    a pinhole camera changes nothing."""
    K = np.array([[50.0, 0, 32], [0, 50.0, 32], [0, 0, 1]])
    fisheye = CameraModel(K=K, width=64, height=64, model="fisheye", D=(0.08, -0.04, 0.01, -0.002))
    goal = np.array([0.1, -0.05, 0.0])
    cams = np.stack([look_at([0, 0, 1.0], [0.2 * i - 0.5, 0.1, 0.0]) for i in range(6)]
                    + [look_at([0, 0, -1.0], [0, 0, -2.0])])  # the last: goal behind
    uv, z = project_goal(cams, goal, K, camera=fisheye)
    cw = invert_pose(cams)
    ref, valid = fisheye.project(np.einsum("nij,j->ni", cw[:, :3, :3], goal) + cw[:, :3, 3])
    np.testing.assert_allclose(uv, ref, rtol=1e-12)  # NaN where ref is
    assert valid[:-1].all() and not valid[-1] and np.isnan(uv[-1]).all() and z[-1] < 0
    assert np.max(np.abs(uv[:-1] - project_goal(cams, goal, K)[0][:-1])) > 1.0  # the lens moves the pixel
    f, uv_f, _ = fov_score(cams, goal, K, 64, 64, 0.35, camera=fisheye)
    np.testing.assert_allclose(uv_f[:-1], uv[:-1], rtol=1e-12)
    assert f[-1] == 0.0
    pin = CameraModel(K=K, width=64, height=64)
    np.testing.assert_array_equal(project_goal(cams, goal, K, camera=pin)[0], project_goal(cams, goal, K)[0])
    with pytest.raises(ConfigError, match="project_goal: K=.* is not the fisheye camera.s K"):
        project_goal(cams, goal, 2 * K, camera=fisheye)


def test_low_dim_margins_signs(tiny_synthetic) -> None:
    _, ds = tiny_synthetic
    poses = np.concatenate([e.world_from_eef for e in ds.episodes])
    goal = ds.world_from_goal[:3, 3]
    c = fit_low_dim(poses, goal)
    assert np.all(low_dim_margin(poses, goal, c) >= 0)
    far = make_pose(np.eye(3), goal + [0, 0, c.d_max + 0.1])[None]
    low = make_pose(np.eye(3), [goal[0], goal[1], c.z_min - 0.01])[None]
    away = grasp_pose(ds.world_from_goal).copy()
    away[:3, 3] = goal + [0, 0, 0.2]
    away[:3, :3] = so3_exp([np.pi / 2 + 0.3, 0, 0]) @ away[:3, :3]  # approach axis points away from the goal
    for T in (far, low, away[None]):
        assert low_dim_margin(T, goal, c)[0] < 0


def test_candidates_and_support(tiny_synthetic) -> None:
    _, ds = tiny_synthetic
    goal = estimate_goal(ds)
    seeds = np.concatenate([e.world_from_eef[::3] for e in ds.episodes])
    cc = CandidateConfig(n_rpy=2, sphere_deltas_deg=(-24.0, -12.0, 12.0, 24.0))
    cands = generate_candidates(seeds, goal.position, cc)
    per_seed = 1 + 2 * len(cc.sphere_deltas_deg) + cc.n_rpy + 8  # seed, polar + azimuth, rpy, cube corners
    assert len(cands) == len(seeds) * per_seed
    xi = pose_to_xi(cands, goal.R_ref)
    np.testing.assert_allclose(xi_to_pose(xi, goal.R_ref), cands, atol=1e-9)
    # spherical perturbations keep the distance to the goal
    d_seed = np.linalg.norm(seeds[0, :3, 3] - goal.position)
    d_sph = np.linalg.norm(cands[len(seeds):len(seeds) + 8, :3, 3] - goal.position, axis=1)
    np.testing.assert_allclose(d_sph, d_seed, atol=1e-9)
    axes = grid_axes(xi, LatticeConfig(pos_step=0.03, rot_step_deg=12.0))
    mask = support_mask(xi, axes, dilation=0)
    base = np.floor((xi - np.array(axes.lower)) / np.array(axes.step)).astype(int)
    assert mask[tuple(base.T)].all() and mask[tuple((base + 1).T)].all()
    assert 0 < mask.mean() < 0.5


def _analytic_world(ds, params):
    """A scorer whose RECOG falls off with the angle between the view axis and the goal direction."""
    goal = estimate_goal(ds)

    def scorer(world_from_cam):
        v = goal.position - world_from_cam[:, :3, 3]
        cos = np.einsum("ni,ni->n", world_from_cam[:, :3, 2], v) / np.linalg.norm(v, axis=1)
        ang = np.degrees(np.arccos(np.clip(cos, -1, 1)))
        return np.exp(-0.5 * (ang / 20.0) ** 2), np.full(len(world_from_cam), np.inf)

    return goal, scorer


def _tau_gate(ds, goal, constraints, scorer, params) -> float:
    calib = np.concatenate([ds.episode(n).world_from_eef for n in ds.calib])
    direct = score_poses(calib, ds.eef_from_cam, goal.position, ds.K, ds.image_size, constraints, scorer, params,
                         ChunkCache(None, ""))
    return calibrate_tau(direct.s, params.inside_fraction, params.tau_min)


def test_score_support_gating_and_grid(split_synthetic, tmp_path) -> None:
    """Gating renders far fewer views than the support, changes no sign, and rho is what was rendered."""
    _, ds = split_synthetic
    params = ScoreParams(n_verify=300, chunk_size=256, max_renders=10**6)
    goal, scorer = _analytic_world(ds, params)
    seeds = np.concatenate([ds.episode(n).world_from_eef[::2] for n in ds.train])
    cands = generate_candidates(seeds, goal.position, CandidateConfig(n_rpy=3))
    xi = pose_to_xi(cands, goal.R_ref)
    axes = grid_axes(xi, LatticeConfig(pos_step=0.04, rot_step_deg=15.0))
    support = support_mask(xi, axes, dilation=0)
    idx = np.argwhere(support)
    constraints = fit_low_dim(seeds, goal.position)
    tau_gate = _tau_gate(ds, goal, constraints, scorer, params)

    def xi_to_cam(x):
        T = xi_to_pose(x, goal.R_ref)
        return T, T @ ds.eef_from_cam

    calls = []

    def counting(poses):
        calls.append(len(poses))
        return scorer(poses)

    nodes = NodeGeometry(node_xi=lambda i: node_xi(i, axes), xi_to_cam=xi_to_cam, goal=goal.position, K=ds.K,
                         image_size=ds.image_size, constraints=constraints)
    scores = score_support(idx, nodes=nodes, tau_gate=tau_gate, scorer=counting, params=params,
                           cache=ChunkCache(tmp_path / "c", "id"))
    assert scores.verify_sign_changes == 0 and scores.verify_checked > 0
    # Gating skips every node whose h-upper-bound is negative; refinement renders only part of the rest.
    # (The 5x target is checked on the embedded default, whose support is larger than this tiny one.)
    assert np.sum(scores.status == NodeStatus.GATED) > 0 and np.sum(scores.status == NodeStatus.PREDICTED) > 0
    assert scores.renders < np.sum(scores.status != NodeStatus.GATED) < len(idx)
    assert set(np.unique(scores.status)) <= {NodeStatus.GATED, NodeStatus.PREDICTED, NodeStatus.RENDERED}
    rendered = scores.status == NodeStatus.RENDERED
    T, Tc = xi_to_cam(node_xi(idx[rendered], axes))
    np.testing.assert_allclose(scores.rho[rendered], scorer(Tc)[0], atol=1e-12)  # no occlusion here
    # Never-rendered nodes carry no recognizability, and no unrendered node is inside at any tau >= tau_min.
    np.testing.assert_array_equal(scores.rho[scores.status == NodeStatus.GATED], 0.0)
    unseen = scores.status != NodeStatus.RENDERED
    assert np.all(scores.h(params.kappa, params.tau_min)[unseen] < 0)
    h_nodes = scores.h(params.kappa)
    assert np.any(h_nodes >= 0) and np.any(h_nodes < 0)
    rho, sup = dense_rho(axes.shape, scores)
    np.testing.assert_array_equal(rho[tuple(idx.T)], scores.rho)
    assert np.all(rho[~sup] == 0) and sup.sum() == len(idx)

    # A rerun with the same cache renders nothing new (resumable).
    n_calls = len(calls)
    cache = ChunkCache(tmp_path / "c", "id")
    again = score_support(idx, nodes=nodes, tau_gate=tau_gate, scorer=counting, params=params, cache=cache)
    assert len(calls) == n_calls and cache.hits > 0
    np.testing.assert_array_equal(again.rho, scores.rho)


def test_gated_nodes_never_enter_s_at_a_lower_tau(split_synthetic) -> None:
    """Issue 14: a gated node (never rendered) whose FOV would put it inside at a lower tau stays outside."""
    _, ds = split_synthetic
    params = ScoreParams(n_verify=0, chunk_size=256, max_renders=10**6, gate_band=0.0)
    goal, scorer = _analytic_world(ds, params)
    score = _score_small_grid(ds, goal)
    hi = score(scorer, params, tau_gate=0.9)
    gated = hi.status == NodeStatus.GATED
    # Gated at tau 0.9, but FOV and m_low would put them inside at tau 0.35 with the old placeholder RECOG 1.
    flips = gated & (combine_h(hi.fov, 1.0, hi.m_low, 0.35, params.kappa) >= 0)
    assert flips.any()
    assert np.all(hi.h(params.kappa, 0.35)[flips] < 0)  # rho 0: outside at any tau > 0
    assert np.all(hi.h(params.kappa, params.tau_min)[gated] < 0)


def test_calibrate_tau() -> None:
    s = np.linspace(0, 1, 101)
    assert calibrate_tau(s, 0.95) == pytest.approx(0.05)
    assert calibrate_tau(s, 0.95, tau_min=0.2) == 0.2
    assert np.mean(combine_h(s, 1.0, np.ones_like(s), calibrate_tau(s, 0.95), 1.0) >= 0) >= 0.95
    with pytest.raises(ValueError, match="inside_fraction"):
        calibrate_tau(s, 0.0)


def _score_small_grid(ds, goal):
    """A run(scorer, params) that scores the support of a small grid around the tiny dataset's demos."""
    seeds = np.concatenate([ds.episode(n).world_from_eef[::2] for n in ds.train])
    xi = pose_to_xi(generate_candidates(seeds, goal.position, CandidateConfig(n_rpy=3)), goal.R_ref)
    axes = grid_axes(xi, LatticeConfig(pos_step=0.04, rot_step_deg=15.0))
    idx = np.argwhere(support_mask(xi, axes, dilation=0))
    constraints = fit_low_dim(seeds, goal.position)

    def xi_to_cam(x):
        T = xi_to_pose(x, goal.R_ref)
        return T, T @ ds.eef_from_cam

    def run(scorer, params, tau_gate=None):
        if tau_gate is None:
            tau_gate = _tau_gate(ds, goal, constraints, scorer, params)
        nodes = NodeGeometry(node_xi=lambda i: node_xi(i, axes), xi_to_cam=xi_to_cam, goal=goal.position, K=ds.K,
                             image_size=ds.image_size, constraints=constraints)
        return score_support(idx, nodes=nodes, tau_gate=tau_gate, scorer=scorer, params=params,
                             cache=ChunkCache(None, "id"))

    return run


def test_render_budget_is_respected(split_synthetic, tmp_path) -> None:
    """With a small budget the nodes nearest the zero level set are rendered and the rest predicted."""
    _, ds = split_synthetic
    params = ScoreParams(n_verify=0, chunk_size=256, max_renders=150)
    goal, scorer = _analytic_world(ds, params)
    score = _score_small_grid(ds, goal)

    def run(**kw):
        return score(scorer, replace(params, **kw))

    scores = run()
    assert scores.renders <= 150 and np.sum(scores.status == NodeStatus.PREDICTED) > 0
    assert scores.budget_reached
    # Nodes refinement could not settle within the budget are classified outside (conservative).
    left = scores.status == NodeStatus.UNRESOLVED
    assert left.any() and np.all(scores.h(params.kappa)[left] < 0)
    # Kept as predictions instead, a node that could be inside S would need a render the budget has not
    # got: it is still classified outside, so no unrendered node is ever inside at any tau >= tau_min.
    predicted = run(unresolved="predict")
    assert predicted.renders <= 150
    unseen = predicted.status != NodeStatus.RENDERED
    assert np.all(predicted.h(params.kappa, params.tau_min)[unseen] < 0)
    # Against the ground truth (every gated-in node rendered), the budgeted grid loses inside nodes
    # and adds none.
    full = run(max_renders=10**6)
    inside, inside_full = scores.h(params.kappa) >= 0, full.h(params.kappa) >= 0
    assert np.all(inside <= inside_full) and inside.sum() < inside_full.sum()


def test_verification_counts_unsafe_sign_changes(split_synthetic, tmp_path) -> None:
    """The verification subset is drawn from predicted and gated nodes and tells unsafe changes apart."""
    _, ds = split_synthetic
    goal, scorer = _analytic_world(ds, None)
    score = _score_small_grid(ds, goal)

    params = ScoreParams(n_verify=80, chunk_size=10**6, max_renders=10**6, refine_band=0.05)
    calls = []

    def run(last_call_recog_one: int | None = None):
        def wrapped(poses):
            calls.append(len(poses))
            recog, depth = scorer(poses)
            if last_call_recog_one is not None and len(calls) == last_call_recog_one:
                recog = np.ones_like(recog)  # the verification renders see a perfectly recognizable goal
            return recog, depth

        calls.clear()
        return score(wrapped, params)

    honest = run()
    assert honest.verify_checked == 80 and honest.verify_checked_predicted == 60
    assert honest.verify_sign_changes == 0 and honest.verify_unsafe_sign_changes == 0
    assert calls[-1] == 80  # the verification subset is the last batch of views
    # No unrendered node is ever stored inside S, so verification can find no unsafe change, whatever the
    # truth: here the verification renders say RECOG = 1 everywhere.
    lied = run(last_call_recog_one=len(calls))
    assert np.sum(lied.h(params.kappa)[lied.status != NodeStatus.RENDERED] >= 0) == 0
    assert lied.verify_unsafe_sign_changes == 0


def test_lattice_resolution_of_a_box_set() -> None:
    """A box-shaped safe set: thickness, boundary and support-edge counts against closed-form counts."""
    shape = (9,) * 6
    half = np.array([1, 2, 1, 0, 1, 2])  # box |i - 4| <= half along each axis
    idx = np.argwhere(np.ones(shape, bool))
    box = np.all(np.abs(idx - 4) <= half, axis=1)
    h = np.where(box, 0.5, -0.5)
    side = 2 * half + 1
    surface = int(np.prod(side) - np.prod(np.maximum(side - 2, 0)))  # box nodes with a neighbour outside
    faces = sum(2 * int(np.prod(np.delete(side, a))) for a in range(6))  # outside nodes next to the box

    res = lattice_resolution(shape, idx, h, upper=np.ones(len(idx)))
    np.testing.assert_allclose(res.inside_thickness, side)
    assert res.boundary_nodes == surface + faces
    assert res.render_reduction_bound == pytest.approx(len(idx) / (surface + faces))
    assert res.inside_at_support_edge == 0.0
    # Nodes whose h upper bound is negative need no render: only the box's own surface does.
    res = lattice_resolution(shape, idx, h, upper=np.where(box, 1.0, -1.0))
    assert res.render_reduction_bound == pytest.approx(len(idx) / surface)
    # A support that is the box itself: its surface borders the support's edge (h_out beyond).
    res = lattice_resolution(shape, idx[box], h[box], upper=np.ones(int(box.sum())))
    assert res.boundary_nodes == 0
    assert res.inside_at_support_edge == pytest.approx(surface / box.sum())


def test_recog_variation_of_a_linear_field() -> None:
    """RECOG linear in (p, phi): the probe's change is |slope| * fraction * step, exactly."""
    slope = np.array([2.0, -1.0, 0.5, 0.3, -0.2, 0.1])
    step = np.array([0.05, 0.05, 0.05, 0.3, 0.3, 0.3])

    def xi_to_cam(xi):
        return np.stack([make_pose(so3_exp(x[3:]), x[:3]) for x in xi])

    def scorer(world_from_cam):
        xi = np.array([np.r_[T[:3, 3], so3_log(T[:3, :3])] for T in world_from_cam])
        return 0.5 + xi @ slope, np.full(len(xi), np.inf)

    rng = np.random.default_rng(0)
    xi = np.c_[rng.uniform(-0.1, 0.1, (20, 3)), rng.uniform(-0.5, 0.5, (20, 3))]
    fr = np.array([0.25, 0.5, 1.0])
    d = recog_variation(scorer, xi, step, fr, xi_to_cam, chunk=7)
    assert d.shape == (6, 3, 20)
    expect = np.abs(slope)[:, None, None] * fr[None, :, None] * step[:, None, None]
    np.testing.assert_allclose(d, np.broadcast_to(expect, d.shape), atol=1e-9)


def test_breakdown_names_what_keeps_demo_states_out(split_synthetic) -> None:
    """A splat with a surface in front of the goal at every view: the breakdown and the stage's diagnosis
    say occlusion is what keeps the demo states out; occlusion_tol inf turns the test off."""
    from stages.score import _diagnose

    _, ds = split_synthetic
    params = ScoreParams()
    goal, analytic = _analytic_world(ds, params)

    def occluded(world_from_cam):
        recog, _ = analytic(world_from_cam)
        return recog, np.full(len(world_from_cam), 0.01)  # a surface 1 cm in front of the camera

    calib = np.concatenate([ds.episode(n).world_from_eef for n in ds.calib])
    constraints = fit_low_dim(calib, goal.position)

    def direct(scorer, p):
        return score_poses(calib, ds.eef_from_cam, goal.position, ds.K, ds.image_size, constraints, scorer, p,
                           ChunkCache(None, ""))

    clear, hidden = direct(analytic, params), direct(occluded, params)
    b_clear, b_hidden = clear.breakdown(0.1), hidden.breakdown(0.1)
    assert b_clear["visible"] == 1.0 and b_hidden["visible"] == 0.0 and b_hidden["inside"] == 0.0
    assert b_hidden["fov"] == b_clear["fov"] and b_hidden["recog"] == b_clear["recog"] > 0.5
    assert b_clear["inside"] == pytest.approx(np.mean(clear.h(0.1, 1.0) >= 0))
    msg = _diagnose(hidden, 0.1, params)
    assert "not occluded in the splat at 0.0%" in msg and "occlusion_tol: .inf" in msg
    assert "occlusion_tol" not in _diagnose(clear, 0.1, params)
    never = direct(occluded, replace(params, occlusion_tol=np.inf))
    np.testing.assert_array_equal(never.s, clear.s)
