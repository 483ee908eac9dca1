"""Camera-robot time offsets: resampling the robot streams (pipeline.timing), measuring the offset on a model
(pipeline.sfm.time_offset), the sfm stage's gate and the demos stage's `time_offset_s`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.demo_store import DemoError, Episode, read_demo_store
from pipeline.sfm import SfmError, SfmOptions
from pipeline.sfm.time_offset import PoseTrack, TimeOffset, offset_grid, offset_step, time_offset_search
from pipeline.sim3 import Sim3, rotation_angle_deg
from pipeline.timing import interpolate_poses, resample_robot_streams
from safeset.conventions import make_pose, so3_exp
from stages.demos import run as run_demos
from stages.sfm import SfmConfig, time_offset_gate
from tests.test_stage_demos import tiny_config

AXIS = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])


def _line_track(t: np.ndarray) -> np.ndarray:
    """Poses at t: constant velocity and a constant-rate turn about one axis, which linear position and slerp
    interpolation reproduce exactly."""
    return make_pose(so3_exp(np.outer(0.7 * t, AXIS)), np.outer(t, [0.05, -0.02, 0.01]) + [0.4, 0.0, 0.3])


def _loop_track(s: np.ndarray) -> np.ndarray:
    """A wrist moving around a target and turning about two axes (hand-eye is posed on it); s in laps."""
    w = 2 * np.pi * s
    pos = np.stack([0.4 + 0.1 * np.cos(w), 0.12 * np.sin(w), 0.3 + 0.05 * np.sin(2 * w)], axis=-1)
    rot = so3_exp(np.stack([0.35 * np.sin(w), 0.3 * np.cos(2 * w), 0.4 * np.sin(3 * w)], axis=-1))
    return make_pose(rot @ np.diag([1.0, -1.0, -1.0]), pos)


def test_interpolation_reproduces_a_constant_rate_track():
    t = np.linspace(0.0, 2.0, 21)
    at = np.array([0.0, 0.37, 1.05, 1.999, 2.0])
    got = interpolate_poses(t, _line_track(t), at)
    want = _line_track(at)
    np.testing.assert_allclose(got[:, :3, 3], want[:, :3, 3], atol=1e-12)
    assert rotation_angle_deg(got[:, :3, :3], want[:, :3, :3]).max() < 1e-6
    with pytest.raises(ValueError, match="outside"):
        interpolate_poses(t, _line_track(t), np.array([2.1]))
    with pytest.raises(ValueError, match="strictly increasing"):
        interpolate_poses(np.array([0.0, 0.0, 1.0]), _line_track(np.array([0.0, 0.0, 1.0])), np.array([0.5]))


def _episode(t: np.ndarray) -> Episode:
    n = len(t)
    return Episode(name="ep", images=np.arange(n, dtype=np.uint8)[:, None, None, None].repeat(2, 1).repeat(2, 2)
                   .repeat(3, 3), world_from_eef=_line_track(t), gripper=(0.08 - 0.01 * t)[:, None].astype(np.float32),
                   actions=np.stack([t, -t], 1).astype(np.float32), timestamps=t,
                   depth=np.ones((n, 2, 2), np.float32) * t[:, None, None])


@pytest.mark.parametrize("offset", [0.25, -0.25])
def test_resampling_moves_the_robot_streams_and_drops_frames_without_a_record(offset: float):
    t = np.arange(21) * 0.1
    ep = _episode(t)
    out = resample_robot_streams(ep, offset)
    keep = (t + offset >= 0) & (t + offset <= 2.0 + 1e-9)
    assert out.length == keep.sum() == 18
    np.testing.assert_array_equal(out.timestamps, t[keep])  # the frames keep their own times and pixels
    np.testing.assert_array_equal(out.images, ep.images[keep])
    np.testing.assert_array_equal(out.depth, ep.depth[keep])
    truth = _line_track(t[keep] + offset)
    np.testing.assert_allclose(out.world_from_eef[:, :3, 3], truth[:, :3, 3], atol=1e-12)
    assert rotation_angle_deg(out.world_from_eef[:, :3, :3], truth[:, :3, :3]).max() < 1e-6
    np.testing.assert_allclose(out.gripper[:, 0], 0.08 - 0.01 * (t[keep] + offset), atol=1e-7)
    np.testing.assert_allclose(out.actions[:, 0], t[keep] + offset, atol=1e-6)
    assert out.gripper.dtype == np.float32 and out.actions.dtype == np.float32
    assert resample_robot_streams(ep, 0.0) is ep


def test_resampling_names_the_episode_when_it_cannot():
    t = np.arange(5) * 0.1
    with pytest.raises(DemoError, match="'ep'.*leaves 1 of 5 frames"):
        resample_robot_streams(_episode(t), 0.4)
    t2 = np.array([0.0, 0.1, 0.1, 0.2, 0.3])
    with pytest.raises(DemoError, match="'ep'.*timestamps must increase strictly"):
        resample_robot_streams(_episode(t2), 0.1)


def _model(offset: float, n: int = 160, period: float = 0.1):
    """A loop seen by a camera on a mount X; the model is a similarity of the true camera poses and the robot
    track is recorded ``offset`` late: its record at t + offset is the pose the frame at t was exposed at."""
    X = make_pose(so3_exp(np.array([0.3, 0.0, 0.05])), np.array([0.0, -0.04, -0.1]))
    t = np.arange(n) * period
    true = _loop_track(t / t[-1])
    S = Sim3(scale=3.1, rotation=so3_exp(np.array([0.2, -1.0, 0.4])), translation=np.array([0.5, -2.0, 1.0]))
    sfm_inv = S.inverse()
    model = {f"ep/{i:05d}.png": sfm_inv.transform_pose(true[i] @ X) for i in range(n)}
    recorded_t = np.arange(-10, n + 10) * period  # the robot stream covers the recording and a little more
    recorded = _loop_track((recorded_t - offset) / t[-1])
    frame_times = {f"ep/{i:05d}.png": ("ep", float(t[i])) for i in range(n)}
    return model, frame_times, {"ep": PoseTrack(recorded_t, recorded)}, X


@pytest.mark.parametrize(("offset", "mount_known"), [(0.0, True), (0.13, True), (-0.21, True), (0.13, False)])
def test_the_search_recovers_the_offset(offset: float, mount_known: bool):
    model, frame_times, tracks, X = _model(offset)
    opts = SfmOptions(handeye_pairs=300)  # hand-eye at every offset tried: fewer motion pairs keep it quick
    got = time_offset_search(model, frame_times, tracks, X if mount_known else None, opts, max_offset_s=0.3,
                             step_s=0.05)
    assert got.offset_s == pytest.approx(offset, abs=0.005)
    assert got.residual_m < 1e-4  # exact data: the right offset explains the model
    if offset:
        assert got.residual_at_zero_m > 10 * got.residual_m
    assert not got.at_range_edge and got.max_offset_s == 0.3
    assert got.frames == 160 and np.all(np.diff(got.offsets_s) > 0) and len(got.offsets_s) == len(got.residuals_m)


def test_the_grid_holds_zero_and_the_step_is_half_a_frame():
    np.testing.assert_allclose(offset_grid(0.3, 0.05), np.round(np.arange(-6, 7) * 0.05, 12), atol=1e-12)
    np.testing.assert_allclose(offset_grid(0.25, 0.1), [-0.25, -0.2, -0.1, 0.0, 0.1, 0.2, 0.25])
    tracks = {"a": PoseTrack(np.arange(10) * 0.1, np.zeros((10, 4, 4))),
              "b": PoseTrack(np.arange(5) * 0.1, np.zeros((5, 4, 4)))}
    assert offset_step(tracks, 0.3) == pytest.approx(0.05)
    assert offset_step(tracks, 0.02) == 0.02 and offset_step({}, 0.3) == 0.3


def test_the_search_needs_frames_with_robot_records_around_them():
    model, frame_times, tracks, _ = _model(0.0, n=6)
    with pytest.raises(SfmError, match="time_offset_max_s"):
        time_offset_search(model, frame_times, tracks, None, SfmOptions(), max_offset_s=2.0, step_s=0.05)


def _offset(offset_s: float, residual_mm: float, at_zero_mm: float) -> TimeOffset:
    return TimeOffset(offset_s=offset_s, residual_m=residual_mm / 1000, residual_at_zero_m=at_zero_mm / 1000,
                      frames=300, offsets_s=np.array([0.0, offset_s]), residuals_m=np.array([at_zero_mm, residual_mm]),
                      max_offset_s=0.3)


def test_the_gate_names_the_offset_to_set_and_lets_small_or_flat_ones_pass():
    cfg = SfmConfig()
    with pytest.raises(SfmError, match=r"\+200 ms.*0\.40 mm there, 6\.50 mm as recorded.*lags the camera by 200 ms"
                       r".*demos\.time_offset_s to 0\.250 \(now 0\.05\).*sfm\.max_time_offset_s"):
        time_offset_gate(_offset(0.2, 0.4, 6.5), cfg, applied_s=0.05)
    with pytest.raises(SfmError, match="leads the camera by 100 ms") as err:
        time_offset_gate(_offset(-0.1, 0.4, 3.0), cfg, applied_s=0.0)
    assert "end of the range" not in str(err.value)
    with pytest.raises(SfmError, match=r"end of the range searched.*sfm\.time_offset_max_s, now 0\.3"):
        time_offset_gate(_offset(0.3, 0.4, 9.0), cfg, applied_s=0.0)
    time_offset_gate(_offset(0.015, 0.4, 3.0), cfg, applied_s=0.0)  # within max_time_offset_s
    time_offset_gate(_offset(0.2, 0.4, 0.42), cfg, applied_s=0.0)  # the motion cannot tell
    with pytest.raises(Exception, match="time_offset_max_s and max_time_offset_s must be >= 0"):
        SfmConfig(max_time_offset_s=-1.0)


def test_the_demos_stage_resamples_at_time_offset_s(tmp_path: Path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    plain = read_demo_store(run_demos(tiny_config(tmp_path / "a")))
    shifted = read_demo_store(run_demos(tiny_config(tmp_path / "b", time_offset_s=0.1)))  # one frame at 10 fps
    assert shifted.extra["time_offset_s"] == 0.1 and "time_offset_s" not in plain.extra
    for a, b in zip(plain.episodes, shifted.episodes, strict=True):
        assert b.length == a.length - 1
        np.testing.assert_array_equal(b.images, a.images[:-1])
        np.testing.assert_allclose(b.world_from_eef, a.world_from_eef[1:], atol=1e-9)  # the next frame's record
    assert json.loads((tmp_path / "b" / "demos" / "metrics.json").read_text())["time_offset_s"] == 0.1
