"""The devkit-only way to assemble a frame: the reference our loader is tested and timed against.

It uses `LidarPointCloud.from_file_multisweep`, `RadarPointCloud.from_file`, pyquaternion transforms
and `get_sample_data` boxes, as a devkit user would. Slow by design; never used on a hot path.
"""

from __future__ import annotations

from functools import reduce
from pathlib import Path

import numpy as np
from nuscenes.eval.detection.utils import category_to_detection_name
from nuscenes.utils.data_classes import LidarPointCloud, RadarPointCloud
from nuscenes.utils.geometry_utils import transform_matrix
from pyquaternion import Quaternion

from lirafusion.data.pointfiles import RadarFilter
from lirafusion.data.sensors import LIDAR_CHANNEL, RADAR_CHANNELS


def devkit_lidar(nusc, sample_token: str, nsweeps: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) x y z intensity and (N,) dt, keyframe + nsweeps-1 earlier sweeps, ego returns removed from all."""
    sample = nusc.get("sample", sample_token)
    pc, times = LidarPointCloud.from_file_multisweep(nusc, sample, LIDAR_CHANNEL, LIDAR_CHANNEL, nsweeps=nsweeps,
                                                     min_distance=1.0)
    return pc.points.T, times[0]


def devkit_radar(nusc, sample_token: str, nsweeps: int, radar_filter: RadarFilter) -> np.ndarray:
    """(M, 7) x y z rcs vx_comp vy_comp dt in the LIDAR_TOP frame, as docs/design.md §1 specifies, via the devkit."""
    sample = nusc.get("sample", sample_token)
    ref_sd = nusc.get("sample_data", sample["data"][LIDAR_CHANNEL])
    ref_cs = nusc.get("calibrated_sensor", ref_sd["calibrated_sensor_token"])
    ref_pose = nusc.get("ego_pose", ref_sd["ego_pose_token"])
    ref_from_car = transform_matrix(ref_cs["translation"], Quaternion(ref_cs["rotation"]), inverse=True)
    car_from_global = transform_matrix(ref_pose["translation"], Quaternion(ref_pose["rotation"]), inverse=True)
    out = []
    for channel in RADAR_CHANNELS:
        if channel not in sample["data"]:
            continue
        sd = key = nusc.get("sample_data", sample["data"][channel])
        for _ in range(nsweeps):
            pc = RadarPointCloud.from_file(str(Path(nusc.dataroot) / sd["filename"]), list(radar_filter.invalid_states),
                                           list(radar_filter.dynprop_states), list(radar_filter.ambig_states))
            p = pc.points
            if radar_filter.pdh0_states is not None:
                p = p[:, np.isin(p[15], radar_filter.pdh0_states)]
            pose = nusc.get("ego_pose", sd["ego_pose_token"])
            cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            m = reduce(np.dot, [ref_from_car, car_from_global,
                                transform_matrix(pose["translation"], Quaternion(pose["rotation"])),
                                transform_matrix(cs["translation"], Quaternion(cs["rotation"]))])
            xyz = (m @ np.vstack([p[:3], np.ones(p.shape[1])]))[:3]
            vel = m[:3, :3] @ np.vstack([p[8], p[9], np.zeros(p.shape[1])])
            dt = np.full(p.shape[1], (key["timestamp"] - sd["timestamp"]) * 1e-6)
            out.append(np.stack([xyz[0], xyz[1], np.ones(p.shape[1]), p[5], vel[0], vel[1], dt], axis=1))
            if not sd["prev"]:
                break
            sd = nusc.get("sample_data", sd["prev"])
    return np.concatenate(out) if out else np.zeros((0, 7))


def devkit_boxes(nusc, sample_token: str) -> list:
    """The keyframe's boxes in the LIDAR_TOP frame with box_velocity rotated in, detection classes only."""
    sample = nusc.get("sample", sample_token)
    sd_token = sample["data"][LIDAR_CHANNEL]
    _, boxes, _ = nusc.get_sample_data(sd_token)
    sd = nusc.get("sample_data", sd_token)
    pose = Quaternion(nusc.get("ego_pose", sd["ego_pose_token"])["rotation"])
    cs = Quaternion(nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])["rotation"])
    out = []
    for b in boxes:
        if category_to_detection_name(b.name) is None:
            continue
        b.velocity = cs.inverse.rotate(pose.inverse.rotate(nusc.box_velocity(b.token)))
        out.append(b)
    return out
