"""The sfm stage's typed artifact `Alignment`: save/load round trip, bad files, and the camera-mount rule."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.alignment import (
    CONVENTION,
    SCHEMA,
    SCHEMA_VERSION,
    Alignment,
    AlignmentError,
    resolve_eef_from_cam,
)
from pipeline.sim3 import Sim3
from safeset.conventions import make_pose, so3_exp
from safeset.errors import MissingInputError, SafesetInputError

MOUNT = make_pose(so3_exp([0.16, 0.0, 0.0]), [0.0, -0.04, -0.10])  # the synthetic scene's eef_from_cam
ESTIMATE = make_pose(so3_exp([0.15, 0.01, -0.02]), [0.001, -0.041, -0.099])  # a hand-eye estimate near it


def _alignment(**changes) -> Alignment:
    kw = dict(
        mode="incremental",
        mode_reason="eef_from_cam is unknown: incremental mapping, then hand-eye",
        robot_from_sfm=Sim3(0.0437, so3_exp([0.3, -0.2, 1.1]), np.array([0.1, -0.25, 0.6])),
        inliers=58, registered_images=60, images=61, camera_center_rmse_m=0.0012, rotation_error_deg=0.21,
        eef_from_cam=ESTIMATE, eef_from_cam_estimated=True, eef_from_cam_given=MOUNT,
        hand_eye={"rotation_residual_deg": 0.3, "translation_residual_m": 0.002, "scale_m_per_sfm_unit": 0.0437,
                  "motion_pairs": 1770, "inlier_motion_pairs": 1700, "given_translation_difference_m": 0.0017,
                  "given_rotation_difference_deg": 1.3},
        known_pose_attempt={"mode": "known_poses", "calibration_consistent": False, "registration_rate": None,
                            "points3d": None},
        calibration_check={"epipolar_error_px": 0.9, "match_noise_px": 0.09, "ratio": 10.0, "pairs": 400},
        ground_truth=None,
    )
    kw.update(changes)
    return Alignment(**kw)


def _write(path: Path, data: object) -> Path:
    path.write_text(json.dumps(data))
    return path


def test_round_trip(tmp_path: Path) -> None:
    a = _alignment()
    path = a.save(tmp_path / "alignment.json")
    data = json.loads(path.read_text())
    assert data["schema"] == SCHEMA and data["schema_version"] == SCHEMA_VERSION and data["convention"] == CONVENTION
    np.testing.assert_array_equal(data["robot_from_sfm"], a.robot_from_sfm.matrix)
    b = Alignment.load(path)
    for name in ("mode", "mode_reason", "inliers", "registered_images", "images", "camera_center_rmse_m",
                 "rotation_error_deg", "eef_from_cam_estimated", "hand_eye", "known_pose_attempt",
                 "calibration_check", "ground_truth"):
        assert getattr(b, name) == getattr(a, name), name
    # JSON floats round-trip exactly: every array comes back bit for bit.
    np.testing.assert_array_equal(b.eef_from_cam, a.eef_from_cam)
    np.testing.assert_array_equal(b.eef_from_cam_given, a.eef_from_cam_given)
    np.testing.assert_array_equal(b.robot_from_sfm.matrix, a.robot_from_sfm.matrix)
    assert b.robot_from_sfm.scale == a.robot_from_sfm.scale
    # Saving what was loaded writes the same bytes.
    assert b.save(tmp_path / "again.json").read_bytes() == path.read_bytes()


def test_save_is_atomic(tmp_path: Path) -> None:
    """A failed save leaves the previous file as it was, and no temporary files behind."""
    path = _alignment().save(tmp_path / "alignment.json")
    before = path.read_bytes()
    with pytest.raises(TypeError):
        _alignment(hand_eye={"not json": object()}).save(path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["alignment.json"]


def test_loads_the_unversioned_layout(tmp_path: Path) -> None:
    """Files the sfm stage wrote before the schema was versioned (same keys, no `schema`) still load."""
    data = json.loads(_alignment(mode="known_poses", robot_from_sfm=Sim3.identity(), eef_from_cam=MOUNT,
                                 eef_from_cam_estimated=False, hand_eye=None, known_pose_attempt=None)
                      .save(tmp_path / "new.json").read_text())
    del data["schema"], data["schema_version"]
    a = Alignment.load(_write(tmp_path / "alignment.json", data))
    assert a.mode == "known_poses" and not a.eef_from_cam_estimated
    np.testing.assert_array_equal(a.eef_from_cam, MOUNT)


@pytest.mark.parametrize(("change", "key", "match"), [
    ({"schema": "safeset.recog"}, "schema", "not a safeset.alignment file"),
    ({"schema_version": SCHEMA_VERSION + 1}, "schema_version", "not supported"),
    ({"schema_version": 0}, "schema_version", "not supported"),
    ({"mode": "bogus"}, "mode", "'bogus'"),
    ({"eef_from_cam": [[1.0, 0.0], [0.0, 1.0]]}, "eef_from_cam", r"4x4, got shape \(2, 2\)"),
    ({"eef_from_cam": (2 * np.eye(4)).tolist()}, "eef_from_cam", "not a rigid transform"),
    ({"eef_from_cam": [[float("nan")] * 4] * 4}, "eef_from_cam", "non-finite"),
    ({"eef_from_cam": "identity"}, "eef_from_cam", "4x4"),
    ({"eef_from_cam_given": np.zeros((4, 4)).tolist()}, "eef_from_cam_given", "not a rigid transform"),
    ({"rotation": [1.0, 2.0]}, "rotation", "3x3"),
    ({"scale": "big"}, "scale", "finite number"),
    ({"inliers": 5.5}, "inliers", "integer"),
    ({"eef_from_cam_estimated": "yes"}, "eef_from_cam_estimated", "true or false"),
    ({"hand_eye": [1, 2]}, "hand_eye", "object or null"),
])
def test_bad_file_names_file_and_key(tmp_path: Path, change: dict, key: str, match: str) -> None:
    data = json.loads(_alignment().save(tmp_path / "good.json").read_text())
    data.update(change)
    path = _write(tmp_path / "alignment.json", data)
    with pytest.raises(AlignmentError, match=match) as info:
        Alignment.load(path)
    assert isinstance(info.value, SafesetInputError) and not isinstance(info.value, ValueError)
    assert f"file '{path}'" in str(info.value) and f"key '{key}'" in str(info.value)
    assert info.value.key == key and info.value.file == path


@pytest.mark.parametrize("key", ["eef_from_cam", "mode", "inliers", "scale"])
def test_missing_key_says_rerun(tmp_path: Path, key: str) -> None:
    data = json.loads(_alignment().save(tmp_path / "good.json").read_text())
    del data[key]
    with pytest.raises(AlignmentError, match=f"key '{key}': missing.*dvc repro sfm"):
        Alignment.load(_write(tmp_path / "alignment.json", data))


def test_not_json_or_not_an_object_or_missing(tmp_path: Path) -> None:
    path = tmp_path / "alignment.json"
    path.write_text("{not json")
    with pytest.raises(AlignmentError, match=f"file '{path}': not a JSON file"):
        Alignment.load(path)
    with pytest.raises(AlignmentError, match="JSON object is expected, got list"):
        Alignment.load(_write(path, [1, 2, 3]))
    with pytest.raises(MissingInputError, match="none.json.*sfm stage"):
        Alignment.load(tmp_path / "none.json")


def test_mount_rule_alignment_wins(tmp_path: Path) -> None:
    path = _alignment().save(tmp_path / "alignment.json")
    mount = resolve_eef_from_cam(path, MOUNT)
    assert mount.source == "sfm"
    np.testing.assert_array_equal(mount.eef_from_cam, ESTIMATE)
    assert resolve_eef_from_cam(path, None).source == "sfm"  # the estimate, the demo store's unknown


def test_mount_rule_falls_back_to_the_demo_store(tmp_path: Path) -> None:
    mount = resolve_eef_from_cam(tmp_path / "none.json", MOUNT)
    assert mount.source == "dataset" and mount.eef_from_cam.dtype == np.float64
    np.testing.assert_array_equal(mount.eef_from_cam, MOUNT)


def test_mount_rule_neither_says_run_sfm(tmp_path: Path) -> None:
    with pytest.raises(MissingInputError, match="eef_from_cam is unknown.*demos.zarr.*run the sfm stage"):
        resolve_eef_from_cam(tmp_path / "none.json", None, demos=tmp_path / "demos.zarr")


def test_mount_rule_checks_the_shape(tmp_path: Path) -> None:
    with pytest.raises(AlignmentError, match=r"demos.zarr', key 'eef_from_cam': must be 4x4, got shape \(3, 4\)"):
        resolve_eef_from_cam(tmp_path / "none.json", MOUNT[:3], demos=tmp_path / "demos.zarr")
    with pytest.raises(AlignmentError, match="not a rigid transform"):
        resolve_eef_from_cam(tmp_path / "none.json", np.diag([1.0, 1.0, -1.0, 1.0]))  # a reflection
    data = json.loads(_alignment().save(tmp_path / "good.json").read_text())
    data["eef_from_cam"] = np.eye(4)[:3].tolist()
    path = _write(tmp_path / "alignment.json", data)
    # A bad sfm alignment is an error, not a silent fall back to the demo store's mount.
    with pytest.raises(AlignmentError, match=f"file '{path}', key 'eef_from_cam': must be 4x4"):
        resolve_eef_from_cam(path, MOUNT)
