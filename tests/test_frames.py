"""Frames assembled by our loader equal the devkit's own multi-sweep path on a dataset the writer made."""

from __future__ import annotations

import logging
import shutil

import numpy as np
import pytest
from drive_factory import write_tiny_dataset

from lirafusion.classes import CLASSES
from lirafusion.data.devkit_reference import devkit_boxes, devkit_lidar, devkit_radar
from lirafusion.data.nuscenes_frames import NuScenesFrames, is_rain_description
from lirafusion.data.pointfiles import RadarFilter, read_lidar_bin, write_lidar_bin
from lirafusion.data.schema import LIDAR, RADAR
from lirafusion.data.sensors import RADAR_CHANNELS
from lirafusion.data.sweeps import remove_ego_returns
from lirafusion.errors import DataFileError, DatasetError
from lirafusion.geometry import wrap_angle


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    dataroot, drive = write_tiny_dataset(root, n_scenes=2, n_keyframes=4, rain_scene=1)
    return dataroot, drive


@pytest.fixture(scope="module")
def frames(dataset):
    dataroot, drive = dataset
    return NuScenesFrames(dataroot, drive.version, lidar_sweeps=9, radar_sweeps=3)


def test_scenes_and_weather(frames, dataset):
    _, drive = dataset
    assert [s.name for s in frames.scenes] == [s.name for s in drive.scenes]
    assert [s.is_rain for s in frames.scenes] == [False, True]
    assert all(len(s.sample_tokens) == 4 for s in frames.scenes)
    assert is_rain_description("Rain, night, parked cars")
    assert not is_rain_description("Night, after rain, many peds")
    assert not is_rain_description("Parking lot, drain covers")


def test_lidar_equals_devkit_multisweep(frames):
    for tok in frames.sample_tokens():
        f = frames.frame(tok)
        dev_pts, dev_dt = devkit_lidar(frames.nusc, tok, 10)
        key = LIDAR.col(f.lidar, "dt") == 0
        # The devkit removes ego returns from the keyframe too; we keep the keyframe whole.
        ours = np.concatenate([remove_ego_returns(f.lidar[key], LIDAR), f.lidar[~key]])
        assert ours.shape[0] == dev_pts.shape[0]
        np.testing.assert_allclose(LIDAR.cols(ours, "x", "y", "z"), dev_pts[:, :3], atol=1e-5)
        np.testing.assert_array_equal(LIDAR.col(ours, "intensity"), dev_pts[:, 3])
        np.testing.assert_allclose(LIDAR.col(ours, "dt"), dev_dt, atol=1e-6)
        assert f.num_lidar_sweeps == len(np.unique(dev_dt))
        # Sweep rows hold no ego returns; the keyframe rows are the file's points as they are.
        assert len(f.lidar[key]) == len(read_lidar_bin(frames.dataroot / frames.nusc.get(
            "sample_data", frames.nusc.get("sample", tok)["data"]["LIDAR_TOP"])["filename"]))


def test_sweep_counts_at_scene_start(frames):
    counts = [frames.frame(t).num_lidar_sweeps for t in frames.scenes[0].sample_tokens]
    assert counts[0] == 1, "the first keyframe of a scene has no earlier sweeps"
    assert counts[0] < counts[1] <= 10 and counts[-1] == 10


def test_radar_equals_devkit_path(frames):
    for tok in frames.sample_tokens():
        f = frames.frame(tok)
        dev = devkit_radar(frames.nusc, tok, 4, RadarFilter())
        assert f.radar.shape == dev.shape
        np.testing.assert_allclose(f.radar, dev, atol=1e-5)
        assert np.all(RADAR.col(f.radar, "z") == 1.0)
        assert set(f.num_radar_sweeps) == set(RADAR_CHANNELS)
        assert len(f.radar_channel) == len(f.radar)
    assert len(f.radar) > 0


def test_radar_filter_changes_the_points(dataset):
    dataroot, drive = dataset
    tok = NuScenesFrames(dataroot, drive.version).sample_tokens()[-1]
    strict = NuScenesFrames(dataroot, drive.version).frame(tok)
    loose = NuScenesFrames(dataroot, drive.version, radar_filter=RadarFilter.none()).frame(tok)
    assert len(loose.radar) > len(strict.radar) > 0


def test_boxes_equal_devkit(frames):
    n_checked = 0
    for tok in frames.sample_tokens():
        f = frames.frame(tok)
        dev = devkit_boxes(frames.nusc, tok)
        assert len(f.gt) == len(dev)
        by_token = {t: i for i, t in enumerate(f.gt.tokens)}
        for b in dev:
            i = by_token[b.token]
            np.testing.assert_allclose(f.gt.boxes.center[i], b.center, atol=1e-6)
            np.testing.assert_allclose(f.gt.boxes.lwh[i], b.wlh[[1, 0, 2]], atol=1e-9)
            # Yaw is the heading of the box's x axis on the xy plane (pyquaternion's yaw_pitch_roll
            # uses another Euler convention that differs by ~tilt^2 for the slightly tilted LiDAR).
            heading = np.arctan2(b.rotation_matrix[1, 0], b.rotation_matrix[0, 0])
            assert abs(wrap_angle(f.gt.boxes.yaw[i] - heading)) < 1e-9
            np.testing.assert_allclose(f.gt.boxes.velocity[i], b.velocity[:2], atol=1e-6)  # NaN == NaN here
            from nuscenes.eval.detection.utils import category_to_detection_name

            assert CLASSES[f.gt.boxes.labels[i]] == category_to_detection_name(b.name)
            n_checked += 1
        assert np.all((f.gt.visibility >= 1) & (f.gt.visibility <= 4))
    assert n_checked > 0
    # One track has a single annotation: its velocity is unknown (NaN), as box_velocity says.
    assert any(np.isnan(frames.frame(t).gt.boxes.velocity).any() for t in frames.sample_tokens())


def test_unknown_token_and_bad_dataroot(frames, tmp_path):
    with pytest.raises(DatasetError, match="unknown sample token 'deadbeef'"):
        frames.frame("deadbeef")
    with pytest.raises(DatasetError, match="no such folder"):
        NuScenesFrames(tmp_path, "v1.0-mini")
    (tmp_path / "v1.0-mini").mkdir()
    (tmp_path / "v1.0-mini" / "scene.json").write_text("[]")
    with pytest.raises(DatasetError, match=r"missing nuScenes tables .*sample\.json"):
        NuScenesFrames(tmp_path, "v1.0-mini")


def _copy(dataset, tmp_path):
    dataroot, drive = dataset
    dst = tmp_path / "copy"
    shutil.copytree(dataroot, dst)
    frames = NuScenesFrames(dst, drive.version)
    tok = frames.scenes[0].sample_tokens[-1]
    sd = frames.nusc.get("sample_data", frames.nusc.get("sample", tok)["data"]["LIDAR_TOP"])
    return frames, tok, frames.nusc.get("sample_data", sd["prev"])


def test_missing_sweep_file_names_it(dataset, tmp_path):
    frames, tok, sweep = _copy(dataset, tmp_path)
    (frames.dataroot / sweep["filename"]).unlink()
    with pytest.raises(DataFileError, match=sweep["filename"].split("/")[-1] + ": LiDAR file does not exist"):
        frames.frame(tok)


def test_nonfinite_points_dropped(dataset, tmp_path, caplog):
    frames, tok, sweep = _copy(dataset, tmp_path)
    path = frames.dataroot / sweep["filename"]
    pts = read_lidar_bin(path)
    pts[[0, 5, 9], 1] = np.nan
    pts[3, 0] = np.inf
    write_lidar_bin(path, pts)
    with caplog.at_level(logging.WARNING):
        f = frames.frame(tok)
    assert f.num_nonfinite_dropped == 4
    assert np.isfinite(f.lidar).all()
    assert path.name in caplog.text and "dropped 4" in caplog.text


def test_without_radar(frames):
    f = frames.frame(frames.sample_tokens()[-1]).without_radar()
    assert f.radar.shape == (0, len(RADAR)) and len(f.radar_channel) == 0
