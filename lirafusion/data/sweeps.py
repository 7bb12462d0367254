"""Sweep accumulation: a keyframe's LiDAR sweep, its older sweeps and the radar sweeps of each sensor,
moved into the keyframe's LiDAR frame in the model's point schemas (docs/design.md §1, Inputs).

The dataset loader (`NuScenesFrames`: training, validation, the app) and `main.py detect` (a user's
files) both assemble points here, from `SweepFile`s: a file, its time and its sensor -> reference
transform. Only where the transform comes from differs (the nuScenes tables, or a user's poses), so
a model is fed at detection what it was trained on.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lirafusion.data.pointfiles import RadarFilter, drop_nonfinite, read_lidar_bin, read_radar_pcd
from lirafusion.data.schema import LIDAR, LIDAR_FILE, RADAR, select_rows
from lirafusion.data.sensors import RADAR_CHANNELS
from lirafusion.geometry import invert_transform

assert LIDAR.columns[:4] == LIDAR_FILE.columns[:4] and LIDAR.columns[4] == "dt" and LIDAR_FILE.columns[4] == "ring"

# Sweep points this close to the sensor in x and y are the ego vehicle's own body (docs/design.md §1; the
# devkit's `remove_close` and mmdet3d's multi-sweep loader use 1 m).
EGO_RETURN_RADIUS_M = 1.0
# Radar elevation is unreliable (the ARS 408 has no elevation measurement): every radar point gets this
# height in the LiDAR frame, as LiRaFusion's and FUTR3D's loaders do.
RADAR_CONSTANT_Z_M = 1.0


def sweep_dt_s(keyframe_us: int, sweep_us: int) -> float:
    """dt = keyframe time - sweep time, in seconds (timestamps in µs, as nuScenes stores them)."""
    return (keyframe_us - sweep_us) * 1e-6


def ego_return_free(points: np.ndarray, schema=LIDAR_FILE, radius: float = EGO_RETURN_RADIUS_M) -> np.ndarray:
    """(N,) bool: False for points with |x| < radius and |y| < radius (in the sweep's own sensor frame)."""
    return np.maximum(np.abs(schema.col(points, "x")), np.abs(schema.col(points, "y"))) >= radius


def remove_ego_returns(points: np.ndarray, schema=LIDAR_FILE, radius: float = EGO_RETURN_RADIUS_M) -> np.ndarray:
    return select_rows(points, ego_return_free(points, schema, radius))


def radar_to_lidar_points(
    points: np.ndarray, sensor_to_lidar: np.ndarray, dt: float, radar_filter: RadarFilter | None = None
) -> np.ndarray:
    """Radar returns (structured RADAR_DTYPE, sensor frame) -> (M, 7) RADAR points in the LiDAR frame.

    Positions take the full transform; the compensated velocities (vx_comp, vy_comp, 0) take its
    rotation only; z is then set to RADAR_CONSTANT_Z_M; dt is the same for every point of the sweep.
    """
    if radar_filter is not None:
        points = points[radar_filter.mask(points)]
    out = np.empty((len(points), len(RADAR)), dtype=np.float32)
    xyz = np.stack([points["x"], points["y"], points["z"]], axis=1).astype(np.float64)
    rot = sensor_to_lidar[:3, :3]
    xyz = xyz @ rot.T + sensor_to_lidar[:3, 3]
    vel = np.stack([points["vx_comp"], points["vy_comp"], np.zeros(len(points), np.float32)], axis=1) @ rot.T
    out[:, RADAR.indices("x", "y")] = xyz[:, :2]
    out[:, RADAR.index("z")] = RADAR_CONSTANT_Z_M
    out[:, RADAR.index("rcs")] = points["rcs"]
    out[:, RADAR.indices("vx_comp", "vy_comp")] = vel[:, :2]
    out[:, RADAR.index("dt")] = dt
    return out


@dataclass(frozen=True)
class KeyframeReference:
    """The frame every sweep is moved into: the keyframe's LiDAR, at the keyframe's ego pose."""

    lidar_from_ego: np.ndarray  # (4, 4) inverse of the LiDAR mount
    ego_from_global: np.ndarray  # (4, 4) inverse of the ego pose at the keyframe

    @classmethod
    def at(cls, lidar_to_ego: np.ndarray, ego_to_global: np.ndarray) -> "KeyframeReference":
        return cls(invert_transform(lidar_to_ego), invert_transform(ego_to_global))

    def from_sensor(self, ego_from_sensor: np.ndarray, global_from_ego: np.ndarray) -> np.ndarray:
        """sensor -> ego(t_sweep) -> global -> ego(t_key) -> LIDAR_TOP(t_key), given the sweep's sensor
        mount and ego pose."""
        return self.lidar_from_ego @ self.ego_from_global @ global_from_ego @ ego_from_sensor


@dataclass(frozen=True)
class SweepFile:
    """One recorded sweep: its point file, when it was taken, and where it goes."""

    path: Path
    timestamp_us: int
    sensor_to_ref: np.ndarray  # (4, 4) the sensor at the sweep's time -> the keyframe's LiDAR frame


@dataclass
class LidarPoints:
    points: np.ndarray  # (N, 5) LIDAR schema, keyframe rows first
    num_sweeps: int  # keyframe included
    num_nonfinite: int  # NaN/Inf points dropped


@dataclass
class RadarPoints:
    points: np.ndarray  # (M, 7) RADAR schema
    channel: np.ndarray  # (M,) int8 index into RADAR_CHANNELS
    num_sweeps: dict[str, int]  # every channel of RADAR_CHANNELS, keyframe sweep included (0: none)
    num_nonfinite: int


def assemble_lidar(keyframe: Path, keyframe_us: int, older: Sequence[SweepFile]) -> LidarPoints:
    """The keyframe's points as they are (they define the frame, near points kept), then each older
    sweep without its ego returns, moved by its transform; dt per sweep, 0 on the keyframe."""
    # Read every sweep into one preallocated array, transform each slice in place, drop the ego
    # returns with one mask at the end: one copy of the points instead of four (measured 1.6x
    # faster than per-sweep arrays and a concatenate, benchmarks/bench_frames.py).
    clouds, n_bad = [], 0
    for path in (keyframe, *(s.path for s in older)):
        pts, bad = drop_nonfinite(read_lidar_bin(path), path, "LiDAR")
        clouds.append(pts)
        n_bad += bad
    out = np.empty((sum(len(c) for c in clouds), len(LIDAR)), dtype=np.float32)
    keep = np.ones(len(out), dtype=bool)
    start = 0
    for i, pts in enumerate(clouds):
        seg = out[start : start + len(pts)]
        keep_seg = keep[start : start + len(pts)]
        start += len(pts)
        if i == 0:
            seg[:] = pts  # LIDAR keeps LIDAR_FILE's column positions (checked at import)
            dt = sweep_dt_s(keyframe_us, keyframe_us)
        else:
            sweep = older[i - 1]
            keep_seg[:] = ego_return_free(pts)
            # One matmul of the contiguous (N, 5) rows with the ring column set to 1 applies rotation
            # and translation together (2x faster than x @ R.T + t on the strided xyz columns).
            m = sweep.sensor_to_ref
            w = np.zeros((len(LIDAR_FILE), 3), dtype=np.float32)
            w[LIDAR_FILE.indices("x", "y", "z")] = m[:3, :3].T
            w[LIDAR_FILE.index("ring")] = m[:3, 3]
            LIDAR_FILE.col(pts, "ring")[:] = 1.0
            np.matmul(pts, w, out=LIDAR.cols(seg, "x", "y", "z"))
            LIDAR.col(seg, "intensity")[:] = LIDAR_FILE.col(pts, "intensity")
            dt = sweep_dt_s(keyframe_us, sweep.timestamp_us)
        LIDAR.col(seg, "dt")[:] = dt
    return LidarPoints(out if keep.all() else select_rows(out, keep), len(clouds), n_bad)


def assemble_radar(sweeps: Mapping[str, Sequence[SweepFile]], radar_filter: RadarFilter) -> RadarPoints:
    """Each channel's sweeps, its keyframe sweep first: filtered by state, moved by their transforms,
    dt relative to that channel's keyframe sweep. Channels come out in RADAR_CHANNELS order."""
    unknown = set(sweeps) - set(RADAR_CHANNELS)
    if unknown:
        raise ValueError(f"unknown radar channels {sorted(unknown)}; channels are {', '.join(RADAR_CHANNELS)}")
    parts, channels, counts, n_bad = [], [], {}, 0
    for ci, channel in enumerate(RADAR_CHANNELS):
        chain = sweeps.get(channel, ())
        counts[channel] = len(chain)
        for sweep in chain:
            raw = read_radar_pcd(sweep.path)
            dt = sweep_dt_s(chain[0].timestamp_us, sweep.timestamp_us)
            pts, bad = drop_nonfinite(radar_to_lidar_points(raw, sweep.sensor_to_ref, dt, radar_filter), sweep.path, "radar")
            n_bad += bad
            parts.append(pts)
            channels.append(np.full(len(pts), ci, dtype=np.int8))
    if not parts:
        return RadarPoints(RADAR.empty(), np.zeros(0, np.int8), counts, n_bad)
    return RadarPoints(np.concatenate(parts), np.concatenate(channels), counts, n_bad)
