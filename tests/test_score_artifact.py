"""The score stage's typed artifact (save -> load, every field) and the atomic folder writer."""

import dataclasses
import json
import zipfile

import numpy as np
import pytest

from pipeline.io import atomic_folder
from pipeline.scoring import (
    SCORE_META_FILE,
    SCORES_FILE,
    LowDimConstraints,
    NodeStatus,
    ScoreArtifact,
    ScoreArtifactError,
    ScoredStates,
    SupportScores,
)
from safeset.camera import CameraModel
from safeset.errors import MissingInputError, SafesetInputError
from safeset.schema import Camera


def make_artifact(seed: int = 0, m: int = 40) -> ScoreArtifact:
    """A small artifact with every field set to a distinct, non-default value."""
    rng = np.random.default_rng(seed)

    def states(n: int) -> ScoredStates:
        return ScoredStates(xi=rng.normal(size=(n, 6)), s=rng.random(n), m_low=rng.uniform(-1, 1, n))

    scores = SupportScores(
        support_idx=rng.integers(0, 5, size=(m, 6)), fov=rng.random(m), rho=rng.random(m), recog=rng.random(m),
        m_low=rng.uniform(-1, 1, m), status=rng.integers(0, 4, m).astype(np.uint8), tau_gate=0.123456789,
        verify_checked=17, verify_sign_changes=3, renders=29, verify_unsafe_sign_changes=1,
        verify_checked_predicted=11, budget_reached=True, upper=rng.normal(size=m), final_renders=5)
    return ScoreArtifact(
        scores=scores, lower=rng.normal(size=6), step=rng.random(6), shape=(5, 5, 5, 5, 5, 5),
        calib=states(7), test=states(8), probe=states(9), probe_split=rng.integers(0, 2, 9).astype(np.uint8),
        train_xi=rng.normal(size=(10, 6)), test_episode_lengths=np.array([4, 4]),
        goal_position=rng.normal(size=3), goal_source="grasp", world_from_ref=np.eye(4),
        reference_quat_xyzw=np.array([0.0, 0.0, 0.0, 1.0]), eef_from_cam=np.eye(4), K=0.5 + rng.random((3, 3)),
        width=64, height=48, camera_model="fisheye", D=(0.08, -0.04, 0.01, -0.002), fov_sigma=0.35, dt=0.05, kappa=0.5, tau=0.2 / 3, margin=0.01, tau_grid=0.2 / 3 + 0.01,
        constraints=LowDimConstraints(d_min=-0.1, d_max=0.4, z_min=0.01, theta_max_deg=70.0, table_scale=0.04),
        boundary_band=0.05, identity={"encoder_id": "analytic", "demos_hash": "abc"},
        train_episodes=["a", "b"], calib_episodes=["c"], test_episodes=["d", "e"],
        params={"scoring": {"kappa": 0.5}, "out_dir": "artifacts/score"})


def assert_equal(a, b, path: str = "") -> None:
    """Recursive equality of dataclasses, arrays and plain values (exact)."""
    if dataclasses.is_dataclass(a):
        assert type(a) is type(b), path
        for f in dataclasses.fields(a):
            assert_equal(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        np.testing.assert_array_equal(a, b, err_msg=path)
        assert np.shape(a) == np.shape(b), path
    else:
        assert a == b and type(a) is type(b), path


def test_round_trip_keeps_every_field(tmp_path) -> None:
    art = make_artifact()
    assert art.save(tmp_path / "score") == tmp_path / "score"
    back = ScoreArtifact.load(tmp_path / "score")
    assert_equal(art, back)
    assert back.scores.status.dtype == np.uint8 and back.tau_gate == art.scores.tau_gate
    assert back.camera() == {"K": art.K.tolist(), "width": 64, "height": 48, "eef_from_cam": np.eye(4).tolist(),
                             "model": "fisheye", "D": [0.08, -0.04, 0.01, -0.002]}
    assert back.lens == CameraModel(K=art.K, width=64, height=48, model="fisheye", D=(0.08, -0.04, 0.01, -0.002))
    # The grid stage writes this camera into the safe set as it is.
    assert Camera.from_dict(back.camera()).lens == back.lens
    # Without the optional upper bound too.
    art.scores.upper = None
    art.save(tmp_path / "no_upper")
    assert ScoreArtifact.load(tmp_path / "no_upper").scores.upper is None


def test_node_status_values_are_stable() -> None:
    """The stored uint8 codes: old artifacts and reports keep their meaning."""
    assert [s.value for s in NodeStatus] == [0, 1, 2, 3]
    assert [s.name for s in NodeStatus] == ["GATED", "PREDICTED", "RENDERED", "UNRESOLVED"]
    with pytest.raises(TypeError):
        SupportScores(np.zeros((1, 6)), np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1, np.uint8),
                      0.1, 0, 0, 0)  # keyword-only


@pytest.mark.parametrize("missing", [SCORES_FILE, SCORE_META_FILE])
def test_missing_file_names_it_and_the_stage(tmp_path, missing) -> None:
    d = make_artifact().save(tmp_path / "score")
    (d / missing).unlink()
    with pytest.raises(MissingInputError, match=rf"{missing}.*dvc repro score"):
        ScoreArtifact.load(d)


def _rewrite_npz(path, drop=(), **replace) -> None:
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files if k not in drop}
    arrays.update(replace)
    np.savez_compressed(path, **arrays)


def _rewrite_json(path, drop=(), **replace) -> None:
    meta = json.loads(path.read_text())
    for k in drop:
        meta.pop(k)
    meta.update(replace)
    path.write_text(json.dumps(meta))


@pytest.mark.parametrize(("change", "file", "key"), [
    (lambda d: _rewrite_npz(d / SCORES_FILE, drop=("schema", "schema_version")), SCORES_FILE, "schema"),
    (lambda d: _rewrite_json(d / SCORE_META_FILE, drop=("schema", "schema_version")), SCORE_META_FILE, "schema"),
    (lambda d: _rewrite_json(d / SCORE_META_FILE, schema_version=99), SCORE_META_FILE, "schema_version"),
    (lambda d: _rewrite_npz(d / SCORES_FILE, schema=np.array("safeset.other")), SCORES_FILE, "schema"),
    (lambda d: _rewrite_npz(d / SCORES_FILE, drop=("rho",)), SCORES_FILE, "rho"),
    (lambda d: _rewrite_npz(d / SCORES_FILE, fov=np.zeros(3)), SCORES_FILE, "fov"),
    (lambda d: _rewrite_json(d / SCORE_META_FILE, drop=("tau_grid",)), SCORE_META_FILE, "tau_grid"),
    (lambda d: _rewrite_json(d / SCORE_META_FILE, camera={"K": np.eye(3).tolist(), "width": 4}), SCORE_META_FILE,
     "camera.height"),
    (lambda d: _rewrite_json(d / SCORE_META_FILE, constraints={"d_min": 0.0}), SCORE_META_FILE, "constraints"),
    (lambda d: _rewrite_json(d / SCORE_META_FILE, camera={"K": np.eye(3).tolist(), "width": 4, "height": 4, "D": []}),
     SCORE_META_FILE, "camera.model"),
    (lambda d: _rewrite_json(d / SCORE_META_FILE, camera={"K": np.eye(3).tolist(), "width": 4, "height": 4,
                                                          "model": "fisheye", "D": [0.1]}), SCORE_META_FILE,
     "takes 4 distortion coefficients"),
    (lambda d: _rewrite_json(d / SCORE_META_FILE, schema_version=1), SCORE_META_FILE, "schema_version"),
    (lambda d: (d / SCORE_META_FILE).write_text("{not json"), SCORE_META_FILE, ""),
    (lambda d: (d / SCORES_FILE).write_bytes(b"PK\x03\x04 cut short"), SCORES_FILE, ""),
])
def test_bad_or_old_file_names_file_and_key(tmp_path, change, file, key) -> None:
    d = make_artifact().save(tmp_path / "score")
    change(d)
    with pytest.raises(ScoreArtifactError) as info:
        ScoreArtifact.load(d)
    msg = str(info.value)
    assert isinstance(info.value, SafesetInputError) and file in msg and key in msg, msg


def test_old_layout_without_schema_asks_to_rerun_the_score_stage(tmp_path) -> None:
    """A folder written before the artifact had a schema (today's scores.npz/score.json): rerun score."""
    d = make_artifact().save(tmp_path / "score")
    _rewrite_npz(d / SCORES_FILE, drop=("schema", "schema_version", "upper"))
    with pytest.raises(ScoreArtifactError, match=r"older score stage.*dvc repro score"):
        ScoreArtifact.load(d)


def test_atomic_folder_replaces_the_whole_folder(tmp_path) -> None:
    out = tmp_path / "out"
    with atomic_folder(out) as tmp:
        assert tmp.is_dir() and not any(tmp.iterdir()) and tmp.parent.parent == tmp_path
        (tmp / "a.txt").write_text("first")
        (tmp / "sub").mkdir()
        (tmp / "sub" / "b.txt").write_text("first")
    with atomic_folder(out) as tmp:
        (tmp / "c.txt").write_text("second")
    assert sorted(p.name for p in out.iterdir()) == ["c.txt"]  # nothing left over from the first run
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no temporary folder left beside it


def test_atomic_folder_keeps_the_old_folder_when_writing_fails_midway(tmp_path) -> None:
    out = tmp_path / "out"
    make_artifact(seed=1).save(out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with pytest.raises(RuntimeError, match="midway"), atomic_folder(out) as tmp:
        make_artifact(seed=2).save(tmp)
        (tmp / SCORES_FILE).write_bytes(b"half")
        raise RuntimeError("killed midway")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert [p.name for p in tmp_path.iterdir()] == ["out"]
    assert_equal(ScoreArtifact.load(out), make_artifact(seed=1))
    with zipfile.ZipFile(out / SCORES_FILE) as z:  # still the complete old archive
        assert z.testzip() is None


def test_atomic_folder_creates_a_missing_parent(tmp_path) -> None:
    with atomic_folder(tmp_path / "a" / "b") as tmp:
        (tmp / "x").write_text("x")
    assert (tmp_path / "a" / "b" / "x").read_text() == "x"


def test_scored_states_h_and_select() -> None:
    """h of directly scored states is min(s - tau, kappa * m_low), by hand; select keeps the chosen rows whole."""
    states = ScoredStates(xi=np.arange(18.0).reshape(3, 6), s=np.array([0.5, 0.1, 0.9]),
                          m_low=np.array([1.0, 1.0, -0.2]))
    np.testing.assert_allclose(states.h(0.2, 0.5), [0.3, -0.1, -0.1])
    picked = states.select(np.array([False, True, True]))
    np.testing.assert_array_equal(picked.xi, states.xi[1:])
    np.testing.assert_array_equal(picked.h(0.2, 0.5), states.h(0.2, 0.5)[1:])
