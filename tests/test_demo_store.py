"""The canonical demo store: round trip, validation errors that name episode and key, the three splits,
atomic writes."""

import dataclasses

import numpy as np
import pytest
import zarr

from pipeline.demo_store import (
    SPLITS,
    DemoError,
    assign_seeded_splits,
    read_demo_store,
    seeded_splits,
    validate_dataset,
    write_demo_store,
)
from safeset.errors import ConfigError


def _copy(ds):
    """A copy with its own episode objects and one episode per split (the fixture has three)."""
    names = [e.name for e in ds.episodes]
    return dataclasses.replace(ds, episodes=[dataclasses.replace(e) for e in ds.episodes], train=[names[0]],
                               calib=[names[1]], test=[names[2]])


def test_round_trip(tiny_synthetic, tmp_path) -> None:
    _, ds = tiny_synthetic
    ds = _copy(ds)
    path = write_demo_store(ds, tmp_path / "demos.zarr")
    back = read_demo_store(path)
    assert [e.name for e in back.episodes] == [e.name for e in ds.episodes]
    assert (back.train, back.calib, back.test) == (ds.train, ds.calib, ds.test)
    assert [back.split_of(e.name) for e in back.episodes] == list(SPLITS)
    attrs = zarr.open_group(str(path), mode="r").attrs
    assert attrs["schema_version"] == 3 and [attrs[s] for s in SPLITS] == [ds.train, ds.calib, ds.test]
    for a, b in zip(ds.episodes, back.episodes, strict=True):
        np.testing.assert_array_equal(a.images, b.images)
        np.testing.assert_array_equal(a.world_from_eef, b.world_from_eef)
        np.testing.assert_allclose(a.actions, b.actions, rtol=1e-6)
        np.testing.assert_array_equal(a.timestamps, b.timestamps)
        np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(back.K, ds.K)
    np.testing.assert_array_equal(back.eef_from_cam, ds.eef_from_cam)
    np.testing.assert_array_equal(back.world_from_goal, ds.world_from_goal)
    assert back.image_size == ds.image_size
    assert back.extra["synthetic"]["scene"]["goal_position"] == list(ds.extra["synthetic"]["scene"]["goal_position"])
    root = zarr.open_group(str(path), mode="r")
    assert root.metadata.zarr_format == 3
    assert root.attrs["conventions"]["quaternion_order"] == "xyzw"
    lazy = read_demo_store(path, load_images=False)
    np.testing.assert_array_equal(lazy.episodes[0].images[2], ds.episodes[0].images[2])


def test_unknown_extrinsics_round_trip(tiny_synthetic, tmp_path) -> None:
    _, ds = tiny_synthetic
    ds = dataclasses.replace(_copy(ds), eef_from_cam=None)
    back = read_demo_store(write_demo_store(ds, tmp_path / "d.zarr"))
    assert back.eef_from_cam is None
    assert zarr.open_group(str(tmp_path / "d.zarr"), mode="r").attrs["eef_from_cam_known"] is False


@pytest.mark.parametrize(
    ("mutate", "key", "message"),
    [
        (lambda e: setattr(e, "images", e.images.astype(np.float32)), "images", "uint8"),
        (lambda e: setattr(e, "images", e.images[..., :2]), "images", "shape"),
        (lambda e: setattr(e, "images", e.images[:-1]), "images", "frames"),
        (lambda e: setattr(e, "world_from_eef", np.where(np.arange(4)[None, :, None] == 0, np.nan, e.world_from_eef)),
         "world_from_eef", "NaN"),
        (lambda e: setattr(e, "world_from_eef", e.world_from_eef * 1.5), "world_from_eef", "rigid"),
        (lambda e: setattr(e, "world_from_eef", e.world_from_eef[:0]), "world_from_eef", "length 0"),
        (lambda e: setattr(e, "actions", np.full_like(e.actions, np.inf)), "actions", "NaN or inf"),
        (lambda e: setattr(e, "timestamps", e.timestamps[::-1].copy()), "timestamps", "decrease"),
    ],
)
def test_bad_episode_named(tiny_synthetic, tmp_path, mutate, key, message) -> None:
    _, ds = tiny_synthetic
    ds = _copy(ds)
    mutate(ds.episodes[2])
    out = tmp_path / "demos.zarr"
    with pytest.raises(DemoError, match=message) as err:
        write_demo_store(ds, out)
    assert f"episode '{ds.episodes[2].name}'" in str(err.value) and f"key '{key}'" in str(err.value)
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_failed_write_keeps_previous_store(tiny_synthetic, tmp_path, monkeypatch) -> None:
    """A crash half-way through writing leaves the previous store untouched and no temp dirs."""
    _, ds = tiny_synthetic
    out = write_demo_store(_copy(ds), tmp_path / "demos.zarr")
    before = read_demo_store(out)
    import pipeline.demo_store as store

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(store, "to_jsonable", boom)
    with pytest.raises(OSError, match="disk full"):
        write_demo_store(_copy(ds), out)
    after = read_demo_store(out)
    np.testing.assert_array_equal(after.episodes[0].images, before.episodes[0].images)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos.zarr"]


def test_foreign_or_missing_store(tmp_path) -> None:
    with pytest.raises(DemoError, match="does not exist"):
        read_demo_store(tmp_path / "nope.zarr")
    zarr.open_group(str(tmp_path / "other.zarr"), mode="w").attrs["schema"] = "something.else"
    with pytest.raises(DemoError, match="not a safeset demo store"):
        read_demo_store(tmp_path / "other.zarr")


def test_dataset_level_validation(tiny_synthetic) -> None:
    _, ds = tiny_synthetic
    with pytest.raises(DemoError, match="key 'K'"):
        validate_dataset(dataclasses.replace(ds, K=np.zeros((3, 3))))



@pytest.mark.parametrize(
    ("splits", "key", "message"),
    [
        ({"train": ["demo_000", "missing"]}, "train", "not in the dataset"),
        ({"calib": ["demo_000"]}, "train", "both split 'train' and split 'calib'"),
        ({"test": ["demo_001"]}, "calib", "both split 'calib' and split 'test'"),
        ({"calib": []}, "calib", "split 'calib' is empty"),
        ({"test": []}, "test", "split 'test' is empty"),
        ({"train": []}, "train", "split 'train' is empty"),
        ({"train": ["demo_000", "demo_000"]}, "train", "more than once"),
    ],
)
def test_bad_splits_named(tiny_synthetic, tmp_path, splits, key, message) -> None:
    _, ds = tiny_synthetic
    ds = dataclasses.replace(_copy(ds), **splits)
    with pytest.raises(DemoError, match=message) as err:
        write_demo_store(ds, tmp_path / "demos.zarr")
    assert f"key '{key}'" in str(err.value)
    assert not (tmp_path / "demos.zarr").exists()


def test_empty_split_says_what_to_change(tiny_synthetic) -> None:
    _, ds = tiny_synthetic
    with pytest.raises(DemoError, match=r"split 'test' is empty .*demos\.split\.test_fraction"):
        validate_dataset(dataclasses.replace(_copy(ds), test=[]))
    with pytest.raises(DemoError, match=r"split 'train' is empty .*calib_fraction"):
        validate_dataset(dataclasses.replace(_copy(ds), train=[]))


def test_unassigned_episode_and_unsplit_dataset(tiny_synthetic, tmp_path) -> None:
    _, ds = tiny_synthetic
    four = dataclasses.replace(_copy(ds), episodes=[*ds.episodes, dataclasses.replace(ds.episodes[0], name="extra")])
    with pytest.raises(DemoError, match=r"\['extra'\] are in no split"):
        validate_dataset(four)
    unsplit = dataclasses.replace(ds, train=[], calib=[], test=[])
    validate_dataset(unsplit, allow_unassigned=True)  # a source without split keys
    with pytest.raises(DemoError, match="split 'train' is empty"):
        write_demo_store(unsplit, tmp_path / "d.zarr")  # never written without splits
    with pytest.raises(DemoError, match="split 'test' is empty"):  # a partial assignment is no "unsplit" dataset
        validate_dataset(dataclasses.replace(unsplit, train=["demo_000"], calib=["demo_001", "demo_002"]),
                         allow_unassigned=True)


def test_v1_store_is_refused(tiny_synthetic, tmp_path) -> None:
    _, ds = tiny_synthetic
    path = write_demo_store(_copy(ds), tmp_path / "demos.zarr")
    root = zarr.open_group(str(path), mode="r+")
    attrs = dict(root.attrs)
    for split in ("calib", "test"):
        del attrs[split]
    root.attrs.put({**attrs, "schema_version": 1, "heldout": [ds.episodes[2].name]})
    with pytest.raises(DemoError, match=r"schema_version 1 is older than 3.*rerun `dvc repro demos`"):
        read_demo_store(path)
    root.attrs["schema_version"] = 2
    with pytest.raises(DemoError, match=r"schema_version 2 is older than 3 .*no lens model"):
        read_demo_store(path)
    root.attrs["schema_version"] = 4
    with pytest.raises(DemoError, match="schema_version 4 is not 3"):
        read_demo_store(path)


def test_seeded_splits_deterministic_and_counted() -> None:
    names = [f"demo_{i:03d}" for i in range(24)]
    train, calib, test = seeded_splits(names, 1 / 6, 1 / 6, seed=0)
    assert (len(train), len(calib), len(test)) == (16, 4, 4)
    assert sorted(train + calib + test) == names and not set(train) & set(calib) | set(train) & set(test)
    assert all(s == sorted(s) for s in (train, calib, test))  # each in the order of names
    assert seeded_splits(names, 1 / 6, 1 / 6, seed=0) == (train, calib, test)
    assert seeded_splits(names, 1 / 6, 1 / 6, seed=1) != (train, calib, test)
    assert [len(s) for s in seeded_splits(names[:3], 0.1, 0.1, seed=0)] == [1, 1, 1]  # at least one each
    assert [len(s) for s in seeded_splits(names[:10], 0.2, 0.3, seed=0)] == [5, 2, 3]
    with pytest.raises(DemoError, match="at least 3 episodes"):
        seeded_splits(names[:2], 0.2, 0.2)
    with pytest.raises(DemoError, match="split 'train' would be empty"):
        seeded_splits(names[:4], 0.45, 0.45)
    with pytest.raises(ConfigError, match="test_fraction"):
        seeded_splits(names, 0.2, 0.0)
    with pytest.raises(ConfigError, match="must be < 1"):
        seeded_splits(names, 0.5, 0.5)


def test_assign_seeded_splits_round_trips(tiny_synthetic, tmp_path) -> None:
    _, ds = tiny_synthetic
    split = assign_seeded_splits(ds, seed=3)
    assert sorted(split.train + split.calib + split.test) == sorted(e.name for e in ds.episodes)
    assert ds.train == [] and split.episodes is ds.episodes  # a copy; the fixture is untouched
    back = read_demo_store(write_demo_store(split, tmp_path / "d.zarr"))
    assert (back.train, back.calib, back.test) == (split.train, split.calib, split.test)


def test_lens_model_round_trips(tiny_synthetic, tmp_path) -> None:
    _, ds = tiny_synthetic
    fish = dataclasses.replace(_copy(ds), camera_model="fisheye", D=(0.05, -0.01, 0.002, -0.0005))
    back = read_demo_store(write_demo_store(fish, tmp_path / "demos.zarr"))
    assert back.camera == fish.camera and back.camera.model == "fisheye"
    assert back.camera.D == (0.05, -0.01, 0.002, -0.0005)


def test_distortion_without_a_model_is_refused(tiny_synthetic, tmp_path) -> None:
    _, ds = tiny_synthetic
    bad = dataclasses.replace(_copy(ds), D=(0.1, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(DemoError, match=r"key 'camera': .*'pinhole' takes 0 distortion coefficients.*needs model"):
        write_demo_store(bad, tmp_path / "demos.zarr")
    assert not (tmp_path / "demos.zarr").exists()
