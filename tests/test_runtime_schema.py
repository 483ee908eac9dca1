"""The artifact schema: write -> read round trips, integrity checks, clear errors for bad artifacts."""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path

import numpy as np
import pytest
import zarr

import safeset
from safeset.conventions import conventions_dict
from safeset.errors import ConfigError
from safeset.schema import (
    SCHEMA,
    SCHEMA_VERSION,
    ArtifactError,
    ArtifactNotFoundError,
    Camera,
    FilterSettings,
    SafeSetGrid,
    ScoringSettings,
    array_checksum,
    default_chunks,
    open_artifact,
    verify_artifact,
    write_safeset,
)
from tests.safeset_factory import Scene, write_analytic, write_options

SMALL = dict(shape=(7, 7, 7, 5, 5, 5), step=(0.05, 0.05, 0.05, 0.3, 0.3, 0.3),
             lower=(0.35, -0.15, 0.15, -0.6, -0.6, -0.6))
# Support a ball of 0.1 m around the grid's centre: most position nodes are outside it.
SPEC = Scene(support_radius=0.1, **SMALL)
ATOL_F32 = 1e-6  # float32 storage of values of order 1


@pytest.fixture(scope="module")
def artifact(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_analytic(tmp_path_factory.mktemp("schema") / "safeset.zarr", SPEC, chunks=(2, 2, 2, 5, 5, 5))


def _chunk_files(path: Path, name: str) -> list[Path]:
    return [p for p in (path / name / "c").rglob("*") if p.is_file()]


def test_round_trip_attributes(artifact: Path) -> None:
    ss = safeset.load(artifact)
    a = ss.attrs
    assert a["schema"] == SCHEMA and a["schema_version"] == SCHEMA_VERSION == 3
    assert a["conventions"] == conventions_dict()
    assert a["axes"]["shape"] == list(SPEC.shape)
    np.testing.assert_allclose(a["axes"]["lower"], SPEC.lower)
    np.testing.assert_allclose(a["axes"]["step"], SPEC.step)
    np.testing.assert_allclose(ss.reference_quat_xyzw, SPEC.reference_quat_xyzw, atol=1e-12)
    assert (ss.tau, ss.kappa, ss.h_out, ss.alpha, ss.dt) == (SPEC.tau, SPEC.kappa, SPEC.h_out, SPEC.alpha, SPEC.dt)
    assert ss.gamma == min(1.0, SPEC.alpha * SPEC.dt)  # the default
    assert ss.rot_scale == pytest.approx(0.05 / 0.3)  # mean position step / mean rotation step
    assert ss.recovery_speed == (0.05, 0.25)
    np.testing.assert_allclose(ss.camera["K"], SPEC.K)
    np.testing.assert_allclose(ss.camera["eef_from_cam"], SPEC.eef_from_cam)
    assert (ss.camera["width"], ss.camera["height"], ss.fov_sigma) == (SPEC.width, SPEC.height, SPEC.fov_sigma)
    assert (ss.camera["model"], ss.camera["D"]) == ("pinhole", [])  # the lens, stored beside K
    assert ss.lens == SPEC.lens
    np.testing.assert_allclose(ss.goal_position, SPEC.goal)
    assert ss.constraints == SPEC.constraints
    assert a["encoder"] == {"id": "test-encoder", "hash": "sha256:0"}
    assert a["input_hashes"] == {"score": "sha256:1"}
    assert a["params"]["rho"] == "smooth"
    assert a["components"] == ["recog"]
    assert set(a["checksums"]) == {"rho", "sdist", "support", "h", "recog"}
    assert 0 < a["inside_nodes"] < a["support_nodes"] < np.prod(SPEC.shape)
    # The schema v3 attributes (v2's, with the lens inside "camera"), unchanged by the option objects of
    # write_safeset.
    assert set(a) == {"schema", "schema_version", "axes", "state", "model", "conventions", "reference_quat_xyzw",
                      "camera", "goal_position", "fov_sigma", "constraints", "tau", "kappa", "h_out", "alpha", "dt",
                      "gamma", "rot_scale", "recovery_speed", "components", "support_nodes", "inside_nodes",
                      "encoder", "input_hashes", "params", "provenance", "created", "checksum_algorithm",
                      "checksums"}


def test_writer_takes_option_objects(tmp_path: Path) -> None:
    """write_safeset with its option objects spelled out; the defaults of the optional ones."""
    scene = Scene(shape=(3, 3, 3, 2, 2, 2), holes=0, lower=(0.45, -0.05, 0.2, -0.1, -0.1, -0.1),
                  step=(0.05, 0.05, 0.05, 0.2, 0.2, 0.2))
    shape = scene.shape
    camera = Camera(K=scene.K, width=scene.width, height=scene.height, eef_from_cam=scene.eef_from_cam)
    assert Camera.from_dict(camera.to_dict()).to_dict() == camera.to_dict()
    path = write_safeset(
        tmp_path / "x.zarr",
        grid=SafeSetGrid(rho=np.full(shape, 0.9), support=np.ones(shape, bool), lower=scene.lower, step=scene.step,
                         reference_quat_xyzw=scene.reference_quat_xyzw),
        camera=camera,
        scoring=ScoringSettings(goal_position=scene.goal, fov_sigma=0.35, constraints=scene.constraints, tau=0.1,
                                kappa=0.5, h_out=-1.0),
        filtering=FilterSettings(alpha=10.0, dt=0.05, recovery_speed=(0.1, 0.5)))
    ss = safeset.load(path)
    assert ss.camera == camera.to_dict() and ss.recovery_speed == (0.1, 0.5) and ss.gamma == 0.5
    assert ss.attrs["encoder"] == {"id": "", "hash": ""} and ss.attrs["provenance"] == {}
    assert ss.attrs["components"] == [] and ss.layout == "directory" and ss._t.dtype == np.float32
    with pytest.raises(ValueError, match="camera must be a Camera"):
        write_safeset(tmp_path / "y.zarr", **(write_options(**_kwargs()) | {"camera": camera.to_dict()}))
    with pytest.raises(TypeError):
        ScoringSettings(scene.goal, 0.35, scene.constraints, 0.1, 0.5, -1.0)  # keyword-only


def test_arrays_round_trip_and_h_is_the_node_formula(artifact: Path) -> None:
    support = SPEC.support()
    with open_artifact(artifact) as art:
        rho = art.read("rho")
        h = art.read("h").astype(float)
        np.testing.assert_array_equal(art.read("support"), support)
        np.testing.assert_allclose(art.read("recog"), np.where(support, SPEC.rho_field(), 0.0), atol=ATOL_F32)
    np.testing.assert_allclose(rho[support], SPEC.rho_field()[support], atol=ATOL_F32)
    assert np.all(rho[~support] == 0)  # rho is 0 off the support
    assert np.all(h[~support] == np.float32(SPEC.h_out))
    xi = SPEC.nodes()[support]
    np.testing.assert_allclose(h[support], SPEC.h_direct(xi), atol=ATOL_F32)  # at nodes: no interpolation


def test_sdist_is_the_signed_distance_to_the_inside_nodes(artifact: Path) -> None:
    """Against brute force: the distance (positions in m, rotations x rot_scale) to the nearest inside node
    for outside nodes, minus the distance to the nearest outside node (or beyond the grid) for inside nodes."""
    with open_artifact(artifact) as art:
        h = art.read("h").astype(float)
        sdist = art.read("sdist").astype(float)
        rot_scale = art.attrs["rot_scale"]
    inside = h >= 0
    idx = np.argwhere(np.ones(SPEC.shape, bool))
    metric = np.array(SPEC.step[:3] + tuple(s * rot_scale for s in SPEC.step[3:]))
    pts = idx * metric
    rng = np.random.default_rng(0)
    ins, outs = pts[inside.ravel()], pts[~inside.ravel()]
    for k in rng.choice(len(idx), 200, replace=False):
        node = tuple(idx[k])
        if inside[node]:
            border = min(min(i + 1, n - i) * m for i, n, m in zip(node, SPEC.shape, metric, strict=True))
            want = -min(np.min(np.linalg.norm(outs - pts[k], axis=1)), border)
        else:
            want = np.min(np.linalg.norm(ins - pts[k], axis=1))
        assert sdist[node] == pytest.approx(want, rel=1e-6, abs=1e-7)
    assert np.all((sdist < 0) == inside)


def test_empty_chunks_are_not_written(artifact: Path) -> None:
    with open_artifact(artifact) as art:
        grid = [-(-n // c) for n, c in zip(SPEC.shape, art.array("h").chunks, strict=True)]
        stored = art.stored_chunks("rho")
    assert 0 < len(stored) < np.prod(grid)
    assert len(_chunk_files(artifact, "rho")) == len(stored)


def test_zip_layout_loads_like_the_directory(tmp_path: Path, artifact: Path) -> None:
    zpath = write_analytic(tmp_path / "safeset.zarr.zip", SPEC, chunks=(2, 2, 2, 5, 5, 5), layout="zip")
    assert zipfile.is_zipfile(zpath)
    a, b = safeset.load(artifact), safeset.load(zpath)
    assert b.layout == "zip" and a.layout == "directory"
    assert a.attrs["checksums"] == b.attrs["checksums"]
    rng = np.random.default_rng(1)
    pos = np.array(SPEC.goal) + [0, 0, 0.15] + rng.uniform(-0.1, 0.1, (50, 3))
    quat = np.tile(SPEC.reference_quat_xyzw, (50, 1))
    np.testing.assert_array_equal(a.h_batch(pos, quat), b.h_batch(pos, quat))
    assert np.any(a.h_batch(pos, quat) >= 0)


def test_checksums_ignore_compression_level(tmp_path: Path) -> None:
    a = write_analytic(tmp_path / "a.zarr", SPEC, clevel=1)
    b = write_analytic(tmp_path / "b.zarr", SPEC, clevel=9)
    with open_artifact(a) as x, open_artifact(b) as y:
        assert x.attrs["checksums"] == y.attrs["checksums"]


def test_checksum_skips_fill_chunks_however_stored() -> None:
    data = np.full((4, 4), -1.0, dtype=np.float32)
    data[0, 0] = 2.0
    assert array_checksum(data, (2, 2), np.float32(-1)) == array_checksum(data.copy(), (2, 2), np.float32(-1))
    other = data.copy()
    other[3, 3] = 5.0
    assert array_checksum(data, (2, 2), np.float32(-1)) != array_checksum(other, (2, 2), np.float32(-1))


def test_deleted_chunk_fails_the_checksum(tmp_path: Path) -> None:
    path = write_analytic(tmp_path / "safeset.zarr", SPEC, chunks=(2, 2, 2, 5, 5, 5))
    _chunk_files(path, "rho")[0].unlink()
    with pytest.raises(ArtifactError, match="checksum mismatch for array 'rho'"):
        safeset.load(path)
    safeset.load(path, verify=False)  # the flag skips it; the missing chunk reads as outside


def test_modified_component_fails_verification(tmp_path: Path) -> None:
    path = write_analytic(tmp_path / "safeset.zarr", SPEC, chunks=(2, 2, 2, 5, 5, 5))
    g = zarr.open_group(str(path), mode="r+")
    recog = g["recog"][...]
    recog[recog > 0] = 0.5
    g["recog"][...] = recog
    with pytest.raises(ArtifactError, match="checksum mismatch for array 'recog'"):
        verify_artifact(path)
    with pytest.raises(ArtifactError, match="recog"):
        safeset.load(path)


def test_truncated_chunk_is_a_clear_error(tmp_path: Path) -> None:
    path = write_analytic(tmp_path / "safeset.zarr", SPEC, chunks=(2, 2, 2, 5, 5, 5))
    chunk = _chunk_files(path, "sdist")[0]
    chunk.write_bytes(chunk.read_bytes()[:10])
    with pytest.raises(ArtifactError, match="truncated or corrupt"):
        safeset.load(path)


def test_truncated_zip_is_a_clear_error(tmp_path: Path) -> None:
    zpath = write_analytic(tmp_path / "safeset.zip", SPEC, layout="zip")
    data = zpath.read_bytes()
    zpath.write_bytes(data[: len(data) // 2])
    with pytest.raises(ArtifactError, match="safeset.zip"):
        safeset.load(zpath)


def test_missing_artifact(tmp_path: Path) -> None:
    with pytest.raises(ArtifactNotFoundError, match="does not exist") as info:
        safeset.load(tmp_path / "nope.zarr")
    assert isinstance(info.value, FileNotFoundError)


def test_foreign_artifacts(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(ArtifactError, match="no zarr.json"):
        safeset.load(tmp_path / "empty")
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(ArtifactError, match="neither a zarr directory store nor a zip"):
        safeset.load(tmp_path / "notes.txt")
    g = zarr.open_group(str(tmp_path / "demos.zarr"), mode="w", zarr_format=3)
    g.attrs.update({"schema": "safeset.demos", "schema_version": 1})
    with pytest.raises(ArtifactError, match="not a safe-set artifact"):
        safeset.load(tmp_path / "demos.zarr")
    (tmp_path / "bad.zarr").mkdir()
    (tmp_path / "bad.zarr" / "zarr.json").write_text("{not json")
    with pytest.raises(ArtifactError, match="not a readable zarr v3 group"):
        safeset.load(tmp_path / "bad.zarr")


def _edit_attrs(path: Path, **changes: object) -> None:
    meta_path = path / "zarr.json"
    meta = json.loads(meta_path.read_text())
    meta["attributes"].update(changes)
    meta_path.write_text(json.dumps(meta))


def test_schema_v1_must_be_rebuilt(tmp_path: Path) -> None:
    path = write_analytic(tmp_path / "safeset.zarr", SPEC)
    _edit_attrs(path, schema_version=1)
    with pytest.raises(ArtifactError, match=r"schema v1 .*rebuild the artifact with `dvc repro grid`"):
        safeset.load(path)


def test_schema_v2_must_be_rebuilt(tmp_path: Path) -> None:
    """A v2 artifact knows only a pinhole: the runtime refuses it rather than guess the lens."""
    path = write_analytic(tmp_path / "safeset.zarr", SPEC)
    _edit_attrs(path, schema_version=2)
    with pytest.raises(ArtifactError, match=r"schema v2 \(a pinhole camera: no lens model.*rebuild the artifact with "
                                            r"`dvc repro grid`"):
        safeset.load(path)


def test_lens_round_trips_and_is_required(tmp_path: Path) -> None:
    scene = Scene(camera_model="opencv", D=(-0.2, 0.05, 0.001, -0.002, 0.01), **SMALL)
    path = write_analytic(tmp_path / "safeset.zarr", scene)
    ss = safeset.load(path)
    assert ss.camera["model"] == "opencv" and ss.camera["D"] == [-0.2, 0.05, 0.001, -0.002, 0.01, 0.0, 0.0, 0.0]
    assert ss.lens == scene.lens and not ss.lens.is_pinhole
    cam = {k: v for k, v in json.loads((path / "zarr.json").read_text())["attributes"]["camera"].items() if k != "D"}
    _edit_attrs(path, camera=cam)
    with pytest.raises(ArtifactError, match=r"key 'camera': the camera lacks its lens \('model' and 'D'"):
        safeset.load(path)
    _edit_attrs(path, camera={**cam, "model": "kannala", "D": [0.1]})
    with pytest.raises(ArtifactError, match="unknown camera model 'kannala'"):
        safeset.load(path)


def test_newer_schema_version_says_upgrade(tmp_path: Path) -> None:
    path = write_analytic(tmp_path / "safeset.zarr", SPEC)
    _edit_attrs(path, schema_version=SCHEMA_VERSION + 1)
    with pytest.raises(ArtifactError, match="upgrade safeset"):
        safeset.load(path)


def test_inconsistent_metadata(tmp_path: Path) -> None:
    path = write_analytic(tmp_path / "safeset.zarr", SPEC)
    _edit_attrs(path, axes={**json.loads((path / "zarr.json").read_text())["attributes"]["axes"],
                            "shape": [8, 7, 7, 5, 5, 5]})
    with pytest.raises(ArtifactError, match="array 'rho' has shape"):
        safeset.load(path)
    for key, value in (("h_out", 0.5), ("h_out", -0.2), ("gamma", 1.5), ("dt", 0.0), ("recovery_speed", [0.1]),
                       ("camera", {"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "width": 8, "height": 8}),
                       ("constraints", {"d_min": 0.0}), ("goal_position", [0, 0])):
        path = write_analytic(tmp_path / f"{key}.zarr", SPEC)
        _edit_attrs(path, **{key: value})
        with pytest.raises(ArtifactError, match=key):
            safeset.load(path)


def test_missing_array(tmp_path: Path) -> None:
    path = write_analytic(tmp_path / "safeset.zarr", SPEC)
    import shutil

    shutil.rmtree(path / "sdist")
    with pytest.raises(ArtifactError, match="array 'sdist' is missing"):
        safeset.load(path)


def _kwargs() -> dict:
    scene = Scene(shape=(3, 3, 3, 2, 2, 2), holes=0, lower=(0.45, -0.05, 0.2, -0.1, -0.1, -0.1),
                  step=(0.05, 0.05, 0.05, 0.2, 0.2, 0.2))
    shape = scene.shape
    return dict(rho=np.full(shape, 0.9), support=np.ones(shape, bool), lower=scene.lower, step=scene.step,
                reference_quat_xyzw=scene.reference_quat_xyzw, camera=scene.camera, goal_position=scene.goal,
                fov_sigma=0.35, constraints=scene.constraints, tau=0.1, kappa=0.5, h_out=-1.0, alpha=10.0, dt=0.05)


S = (3, 3, 3, 2, 2, 2)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"h_out": 0.0}, "h_out must be < 0"),
        ({"h_out": -0.4}, "must be < -tau"),
        ({"kappa": 2.0}, "<= -kappa"),
        ({"alpha": 0.0}, "alpha must be > 0"),
        ({"dt": 0.0}, "dt must be > 0"),
        ({"gamma": 0.0}, r"gamma must be in \(0, 1\]"),
        ({"gamma": 1.5}, "gamma"),
        ({"rot_scale": -1.0}, "rot_scale must be > 0"),
        ({"recovery_speed": (0.1, 0.0)}, "recovery_speed"),
        ({"rho": np.full(S, np.nan)}, "rho is not finite at node"),
        ({"rho": np.full(S, 1.5)}, r"rho must be in \[0, 1\]"),
        ({"rho": np.zeros(S)}, "no node is inside the safe set"),
        ({"tau": 0.99}, "an empty safe set is not an artifact"),
        ({"rho": np.zeros((3, 3, 3, 2, 2, 3))}, "rho must have shape"),
        ({"support": np.ones(S)}, "support must be a 6-D bool array"),
        ({"reference_quat_xyzw": [0, 0, 0, 2]}, "unit quaternion"),
        ({"step": [1, 1, 1, 1, 1, 0]}, "step must be finite and > 0"),
        ({"rho": np.zeros((3, 3, 3, 2, 2, 1)), "support": np.ones((3, 3, 3, 2, 2, 1), bool)}, "integers >= 2"),
        ({"layout": "tar"}, "layout must be"),
        ({"components": {"fov": np.zeros((3, 3, 3, 2, 2, 3))}}, "component fov must have shape"),
        ({"components": {"rho": np.zeros(S)}}, "component name 'rho'"),
        ({"camera": {"K": np.eye(3), "width": 84, "height": 84}}, "camera lacks 'eef_from_cam'"),
        ({"camera": {"K": np.eye(3), "width": 84.5, "height": 84, "eef_from_cam": np.eye(4)}}, "positive integers"),
        ({"camera": {"K": np.eye(3), "width": 84, "height": 84, "eef_from_cam": 2 * np.eye(4)}}, "rigid"),
        ({"camera": {"K": np.eye(3), "width": 84, "height": 84, "eef_from_cam": np.eye(4), "model": "fisheye",
                     "D": [0.1, 0.0]}}, "camera model 'fisheye' takes 4 distortion coefficients, got 2"),
        ({"camera": {"K": np.eye(3), "width": 84, "height": 84, "eef_from_cam": np.eye(4), "D": [0.1, 0, 0, 0]}},
         "non-zero distortion needs model 'opencv' or 'fisheye'"),
        ({"goal_position": [0, 0]}, "goal_position must be 3 finite numbers"),
        ({"fov_sigma": 0.0}, "fov_sigma must be > 0"),
        ({"constraints": {"d_min": 0.0}}, "constraints lack 'd_max'"),
    ],
)
def test_writer_validates(tmp_path: Path, change: dict, message: str) -> None:
    kwargs = _kwargs()
    kwargs.update(change)
    with pytest.raises(ConfigError, match=message):
        write_safeset(tmp_path / "x.zarr", **write_options(**kwargs))
    assert not (tmp_path / "x.zarr").exists()


def test_failed_write_leaves_the_old_artifact(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = write_safeset(tmp_path / "x.zarr", **write_options(**_kwargs()))
    before = sorted(os.listdir(path))
    import safeset.schema as schema

    def boom(*args: object, **kwargs: object) -> None:
        raise RuntimeError("disk full")

    monkeypatch.setattr(schema, "_write_group", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        write_safeset(path, **write_options(**_kwargs()))
    assert sorted(os.listdir(path)) == before
    assert [p.name for p in tmp_path.iterdir()] == ["x.zarr"]
    safeset.load(path)


def test_default_chunks_span_the_orientation_block() -> None:
    assert default_chunks((20, 20, 20, 9, 9, 9)) == (4, 4, 4, 9, 9, 9)
    assert default_chunks((3, 3, 3, 40, 40, 40)) == (1, 1, 1, 40, 40, 40)
