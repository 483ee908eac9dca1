"""The canonical demo store: round trip, validation errors that name episode and key, atomic writes."""

import dataclasses

import numpy as np
import pytest
import zarr

from pipeline.demo_store import DemoError, choose_heldout, read_demo_store, validate_dataset, write_demo_store


def _copy(ds):
    return dataclasses.replace(ds, episodes=[dataclasses.replace(e) for e in ds.episodes])


def test_round_trip(tiny_synthetic, tmp_path) -> None:
    _, ds = tiny_synthetic
    ds = _copy(ds)
    ds.heldout = [ds.episodes[1].name]
    path = write_demo_store(ds, tmp_path / "demos.zarr")
    back = read_demo_store(path)
    assert [e.name for e in back.episodes] == [e.name for e in ds.episodes]
    assert back.heldout == ds.heldout and back.train == ds.train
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
    with pytest.raises(DemoError, match="held-out"):
        validate_dataset(dataclasses.replace(ds, heldout=["missing"]))


def test_choose_heldout() -> None:
    names = [f"demo_{i}" for i in range(10)]
    a = choose_heldout(names, 0.2, seed=0)
    assert len(a) == 2 and a == choose_heldout(names, 0.2, seed=0)
    assert choose_heldout(["only"], 0.5, seed=0) == []
    assert len(choose_heldout(names[:3], 0.1, seed=0)) == 1
    with pytest.raises(ValueError, match="heldout_fraction"):
        choose_heldout(names, 1.0, seed=0)
