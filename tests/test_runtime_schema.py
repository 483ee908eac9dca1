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
from safeset.schema import (
    SCHEMA,
    SCHEMA_VERSION,
    ArtifactError,
    ArtifactNotFoundError,
    array_checksum,
    default_chunks,
    open_artifact,
    verify_artifact,
    write_safeset,
)
from tests.safeset_factory import Analytic, write_analytic

SMALL = dict(shape=(7, 7, 7, 5, 5, 5), step=(0.05, 0.05, 0.05, 0.3, 0.3, 0.3),
             lower=(0.35, -0.15, 0.15, -0.6, -0.6, -0.6))
# Support a ball of 0.1 m around the centre: most position nodes are outside it.
SPEC = Analytic(support_radius=0.1, **SMALL)
ATOL_F32 = 1e-6  # float32 storage of values of order 1


@pytest.fixture(scope="module")
def artifact(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_analytic(tmp_path_factory.mktemp("schema") / "safeset.zarr", SPEC, chunks=(2, 2, 2, 5, 5, 5))


def _chunk_files(path: Path, name: str) -> list[Path]:
    return [p for p in (path / name / "c").rglob("*") if p.is_file()]


def test_round_trip_attributes(artifact: Path) -> None:
    ss = safeset.load(artifact)
    a = ss.attrs
    assert a["schema"] == SCHEMA and a["schema_version"] == SCHEMA_VERSION
    assert a["conventions"] == conventions_dict()
    assert a["axes"]["shape"] == list(SPEC.shape)
    np.testing.assert_allclose(a["axes"]["lower"], SPEC.lower)
    np.testing.assert_allclose(a["axes"]["step"], SPEC.step)
    np.testing.assert_allclose(ss.reference_quat_xyzw, SPEC.reference_quat_xyzw, atol=1e-12)
    assert (ss.tau, ss.kappa, ss.h_out, ss.alpha) == (0.25, 1.0, SPEC.h_out, SPEC.alpha)
    assert a["encoder"] == {"id": "test-encoder", "hash": "sha256:0"}
    assert a["input_hashes"] == {"score": "sha256:1"}
    assert a["params"]["kind"] == "quadratic"
    assert set(a["checksums"]) == {"h", "grad_h", "support", "fov", "recog", "m_low"}


def test_arrays_round_trip_and_outside_support_is_h_out(artifact: Path) -> None:
    xi = SPEC.nodes()
    support = SPEC.support(xi)
    with open_artifact(artifact) as art:
        h = art.array("h")[...]
        grad = art.array("grad_h")[...]
        np.testing.assert_array_equal(art.array("support")[...], support)
        np.testing.assert_allclose(art.array("fov")[...], np.where(support, 0.9, 0.0), atol=ATOL_F32)
    np.testing.assert_allclose(h[support], SPEC.h(xi)[support], atol=ATOL_F32)
    np.testing.assert_allclose(grad[support], SPEC.grad(xi)[support], atol=ATOL_F32)
    assert np.all(h[~support] == np.float32(SPEC.h_out))
    assert np.all(grad[~support] == 0)


def test_empty_chunks_are_not_written(artifact: Path) -> None:
    with open_artifact(artifact) as art:
        grid = [-(-n // c) for n, c in zip(SPEC.shape, art.array("h").chunks, strict=True)]
        stored = art.stored_chunks("h")
    assert 0 < len(stored) < np.prod(grid)
    assert len(_chunk_files(artifact, "h")) == len(stored)


def test_zip_layout_loads_like_the_directory(tmp_path: Path, artifact: Path) -> None:
    zpath = write_analytic(tmp_path / "safeset.zarr.zip", SPEC, chunks=(2, 2, 2, 5, 5, 5), layout="zip")
    assert zipfile.is_zipfile(zpath)
    a, b = safeset.load(artifact), safeset.load(zpath)
    assert b.layout == "zip" and a.layout == "directory"
    assert a.attrs["checksums"] == b.attrs["checksums"]
    rng = np.random.default_rng(1)
    pos = np.array(SPEC.center) + rng.uniform(-0.1, 0.1, (50, 3))
    quat = np.tile(SPEC.reference_quat_xyzw, (50, 1))
    np.testing.assert_array_equal(a.h_batch(pos, quat), b.h_batch(pos, quat))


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
    _chunk_files(path, "grad_h")[0].unlink()
    with pytest.raises(ArtifactError, match="checksum mismatch for array 'grad_h'"):
        safeset.load(path)
    safeset.load(path, verify=False)  # the flag skips it; the missing chunk reads as outside


def test_modified_component_fails_verification(tmp_path: Path) -> None:
    path = write_analytic(tmp_path / "safeset.zarr", SPEC, chunks=(2, 2, 2, 5, 5, 5))
    g = zarr.open_group(str(path), mode="r+")
    fov = g["fov"][...]
    fov[fov > 0] = 0.5
    g["fov"][...] = fov
    with pytest.raises(ArtifactError, match="checksum mismatch for array 'fov'"):
        verify_artifact(path)
    with pytest.raises(ArtifactError, match="fov"):
        safeset.load(path)


def test_truncated_chunk_is_a_clear_error(tmp_path: Path) -> None:
    path = write_analytic(tmp_path / "safeset.zarr", SPEC, chunks=(2, 2, 2, 5, 5, 5))
    chunk = _chunk_files(path, "h")[0]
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


def test_newer_schema_version_says_upgrade(tmp_path: Path) -> None:
    path = write_analytic(tmp_path / "safeset.zarr", SPEC)
    _edit_attrs(path, schema_version=SCHEMA_VERSION + 1)
    with pytest.raises(ArtifactError, match="upgrade safeset"):
        safeset.load(path)


def test_inconsistent_metadata(tmp_path: Path) -> None:
    path = write_analytic(tmp_path / "safeset.zarr", SPEC)
    _edit_attrs(path, axes={**json.loads((path / "zarr.json").read_text())["attributes"]["axes"],
                            "shape": [8, 7, 7, 5, 5, 5]})
    with pytest.raises(ArtifactError, match="array 'h' has shape"):
        safeset.load(path)
    path = write_analytic(tmp_path / "b.zarr", SPEC)
    _edit_attrs(path, h_out=0.5)
    with pytest.raises(ArtifactError, match="h_out"):
        safeset.load(path)


def test_missing_array(tmp_path: Path) -> None:
    path = write_analytic(tmp_path / "safeset.zarr", SPEC)
    import shutil

    shutil.rmtree(path / "grad_h")
    with pytest.raises(ArtifactError, match="array 'grad_h' is missing"):
        safeset.load(path)


def _kwargs() -> dict:
    shape = (3, 3, 3, 2, 2, 2)
    return dict(h=np.zeros(shape), grad_h=np.zeros(shape + (6,)), support=np.ones(shape, bool), lower=np.zeros(6),
                step=np.ones(6), reference_quat_xyzw=[0, 0, 0, 1], tau=0.1, kappa=1.0, h_out=-1.0, alpha=1.0)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"h_out": 0.0}, "h_out must be < 0"),
        ({"alpha": 0.0}, "alpha must be > 0"),
        ({"h": np.full((3, 3, 3, 2, 2, 2), np.nan)}, "h is not finite at node"),
        ({"h": np.full((3, 3, 3, 2, 2, 2), -5.0)}, "must not exceed min"),
        ({"grad_h": np.zeros((3, 3, 3, 2, 2, 2, 3))}, "grad_h must have shape"),
        ({"support": np.ones((3, 3, 3, 2, 2, 2))}, "support must be a bool array"),
        ({"reference_quat_xyzw": [0, 0, 0, 2]}, "unit quaternion"),
        ({"step": [1, 1, 1, 1, 1, 0]}, "step must be finite and > 0"),
        ({"h": np.zeros((3, 3, 3, 2, 2, 1)), "grad_h": np.zeros((3, 3, 3, 2, 2, 1, 6)),
          "support": np.ones((3, 3, 3, 2, 2, 1), bool)}, "integers >= 2"),
        ({"layout": "tar"}, "layout must be"),
        ({"fov": np.zeros((3, 3, 3, 2, 2, 3))}, "fov must have shape"),
    ],
)
def test_writer_validates(tmp_path: Path, change: dict, message: str) -> None:
    kwargs = _kwargs()
    kwargs.update(change)
    with pytest.raises(ValueError, match=message):
        write_safeset(tmp_path / "x.zarr", **kwargs)
    assert not (tmp_path / "x.zarr").exists()


def test_failed_write_leaves_the_old_artifact(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = write_safeset(tmp_path / "x.zarr", **_kwargs())
    before = sorted(os.listdir(path))
    import safeset.schema as schema

    def boom(*args: object, **kwargs: object) -> None:
        raise RuntimeError("disk full")

    monkeypatch.setattr(schema, "_write_group", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        write_safeset(path, **_kwargs())
    assert sorted(os.listdir(path)) == before
    assert [p.name for p in tmp_path.iterdir()] == ["x.zarr"]
    safeset.load(path)


def test_default_chunks_span_the_orientation_block() -> None:
    assert default_chunks((20, 20, 20, 9, 9, 9)) == (4, 4, 4, 9, 9, 9)
    assert default_chunks((3, 3, 3, 40, 40, 40)) == (1, 1, 1, 40, 40, 40)
