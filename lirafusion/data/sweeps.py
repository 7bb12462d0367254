"""Sweep accumulation: a keyframe's LiDAR sweep, its older sweeps and the radar sweeps of each sensor,
moved into the keyframe's LiDAR frame in the model's point schemas (docs/design.md §1, Inputs).

The dataset loader (`NuScenesFrames`: training, validation, the app) and `main.py detect` (a user's
files) both assemble points here, from `SweepFile`s: a file, its time and its sensor -> reference
transform. Only where the transform comes from differs (the nuScenes tables, or a user's poses), so
a model is fed at detection what it was trained on.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
from threadpoolctl import ThreadpoolController

from lirafusion.data.pointfiles import (
    MAX_SWEEP_POINTS, RADAR_DTYPE, RadarFilter, all_finite, lidar_bin_points, nonfinite_rows, read_lidar_bin_into,
    read_radar_pcd_payload,
)
from lirafusion.data.schema import LIDAR, LIDAR_FILE, RADAR, select_rows
from lirafusion.data.sensors import RADAR_CHANNELS
from lirafusion.errors import DataFileError
from lirafusion.geometry import invert_transform

# The sweep transform (assemble_lidar's 5x5 matrix) relies on these column positions.
assert LIDAR.columns == ("x", "y", "z", "intensity", "dt") and LIDAR_FILE.columns == ("x", "y", "z", "intensity", "ring")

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

    @cached_property
    def _lidar_from_global(self) -> np.ndarray:
        return self.lidar_from_ego @ self.ego_from_global

    def from_sensor(self, ego_from_sensor: np.ndarray, global_from_ego: np.ndarray) -> np.ndarray:
        """sensor -> ego(t_sweep) -> global -> ego(t_key) -> LIDAR_TOP(t_key), given the sweep's sensor
        mount and ego pose."""
        # Composed left to right in float64, as the devkit's reduce(np.dot, ...) does; the first
        # product is the same for every sweep of a frame.
        return self._lidar_from_global @ global_from_ego @ ego_from_sensor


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


class _BlasSingleThread:
    """A context in which numpy's BLAS runs on the calling thread only.

    A BLAS call over OpenBLAS's threading threshold (a sweep of more than ~50k points times the
    5x5 sweep matrix; the devkit's 4x4 @ 4xN point transforms) leaves its worker busy-waiting
    (sched_yield) after it returns: measured 73-106 ms of CPU burnt in the idle 0.5 s after one
    call, a core taken from the main thread on a 2-core machine, for a call no faster on two threads
    (9.9 vs 9.2 ms for 300k x 5 x 5). The limit is process-wide, so concurrent users share one: the
    first in sets it, the last out restores it.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._depth = 0
        self._controller: ThreadpoolController | None = None
        self._limiter = None

    def __enter__(self) -> None:
        with self._lock:
            if self._depth == 0:
                if self._controller is None:
                    self._controller = ThreadpoolController()  # ~10 ms (scans the loaded libraries): once
                self._limiter = self._controller.limit(limits=1, user_api="blas")  # ~0.1 ms
            self._depth += 1

    def __exit__(self, *exc: object) -> None:
        with self._lock:
            self._depth -= 1
            if self._depth == 0:
                self._limiter.restore_original_limits()
                self._limiter = None


blas_single_thread = _BlasSingleThread()


class _Scratch(threading.local):
    """Per-thread buffers reused across frames. Sweeps are read into a buffer kept from frame to frame
    (~6 MB a thread for 10 nuScenes sweeps): the earlier fresh arrays per file and per frame cost ~2800
    page faults and 14 ms of kernel time per 10-sweep frame on the 2-core dev machine, as much as the
    reading and the maths together; now ~30 faults and ~2 ms."""

    def __init__(self) -> None:
        self.raw = np.empty((0, len(LIDAR_FILE)), dtype="<f4")

    def get(self, name: str, rows: int) -> np.ndarray:
        buf = getattr(self, name)
        if len(buf) < rows:
            buf = np.empty((rows + rows // 8, buf.shape[1]), dtype=buf.dtype)  # headroom for the next frame
            setattr(self, name, buf)
        return buf[:rows]


_scratch = _Scratch()


def assemble_lidar(keyframe: Path, keyframe_us: int, older: Sequence[SweepFile]) -> LidarPoints:
    """The keyframe's points as they are (they define the frame, near points kept), then each older
    sweep without its ego returns, moved by its transform; dt per sweep, 0 on the keyframe."""
    with blas_single_thread:
        return _assemble_lidar(keyframe, keyframe_us, older)


def _assemble_lidar(keyframe: Path, keyframe_us: int, older: Sequence[SweepFile]) -> LidarPoints:
    # Every file is read back to back into one reused buffer; which rows to keep is known before the
    # output is allocated, so the output is written once, at its final size.
    paths = [keyframe, *(s.path for s in older)]
    counts = [lidar_bin_points(path) for path in paths]
    bounds = np.cumsum([0, *counts]).tolist()
    if bounds[-1] >= MAX_SWEEP_POINTS:  # known from the sizes: refused before a byte is read
        raise DataFileError(keyframe, f"its {len(paths)} LiDAR sweeps hold {bounds[-1]} points together; "
                                      f"a frame holds fewer than 2^24 ({MAX_SWEEP_POINTS}, lirafusion/data/pointfiles.py)")
    raw = _scratch.get("raw", bounds[-1])
    for path, a, b in zip(paths, bounds[:-1], bounds[1:]):
        read_lidar_bin_into(path, raw[a:b])
    finite = all_finite(raw)
    keeps: list[np.ndarray | None] = []
    n_bad = 0
    for i, (path, a, b) in enumerate(zip(paths, bounds[:-1], bounds[1:])):
        keep = None if finite else nonfinite_rows(raw[a:b], path, "LiDAR")
        if keep is not None:
            n_bad += int(np.count_nonzero(keep))
            keep = ~keep
        if i:
            free = ego_return_free(raw[a:b])
            keep = free if keep is None else keep & free
        keeps.append(None if keep is None or keep.all() else keep)
    kept = [b - a if k is None else int(np.count_nonzero(k)) for k, a, b in zip(keeps, bounds[:-1], bounds[1:])]
    out = np.empty((sum(kept), len(LIDAR)), dtype=np.float32)
    rows = _rows(raw)
    start = 0
    for i, (keep, a, b, n) in enumerate(zip(keeps, bounds[:-1], bounds[1:], kept)):
        seg = out[start : start + n]
        start += n
        if i == 0:
            # The keyframe as it is: LIDAR keeps LIDAR_FILE's column positions (checked at import).
            seg[:] = raw[a:b] if keep is None else rows[a:b][keep].view(raw.dtype).reshape(n, -1)
            LIDAR.col(seg, "dt")[:] = sweep_dt_s(keyframe_us, keyframe_us)
            continue
        pts = raw[a:b]
        if keep is not None:
            # The kept rows as whole 20-byte records: 0.08 ms for 34k points, against 0.3 ms for
            # np.compress or np.take into a buffer and ~1 ms for raw[keep] on the 2-D array.
            pts = rows[a:b][keep].view(raw.dtype).reshape(n, -1)
        # One matmul of the file's (N, 5) rows, ring set to 1, with a 5x5 matrix writes the whole output
        # row: rotation and translation into x y z, intensity times 1, dt times the ring's 1 (exact:
        # the points are finite). One pass over the output instead of a 3-column matmul and two
        # column writes: 2.5 vs 4.7 ms for 10 sweeps.
        sweep = older[i - 1]
        m = sweep.sensor_to_ref
        w = np.zeros((len(LIDAR_FILE), len(LIDAR)), dtype=np.float32)
        w[:3, :3] = m[:3, :3].T
        w[4, :3] = m[:3, 3]
        w[3, 3] = 1.0
        w[4, 4] = sweep_dt_s(keyframe_us, sweep.timestamp_us)
        LIDAR_FILE.col(pts, "ring")[:] = 1.0
        np.matmul(pts, w, out=seg)
    return LidarPoints(out, len(paths), n_bad)


def _rows(points: np.ndarray) -> np.ndarray:
    """A C-contiguous (N, C) array as (N,) opaque records of one row each."""
    return points.view(np.dtype((np.void, points.dtype.itemsize * points.shape[1]))).reshape(-1)


def assemble_radar(sweeps: Mapping[str, Sequence[SweepFile]], radar_filter: RadarFilter) -> RadarPoints:
    """Each channel's sweeps, its keyframe sweep first: filtered by state, moved by their transforms,
    dt relative to that channel's keyframe sweep. Channels come out in RADAR_CHANNELS order."""
    unknown = set(sweeps) - set(RADAR_CHANNELS)
    if unknown:
        raise ValueError(f"unknown radar channels {sorted(unknown)}; channels are {', '.join(RADAR_CHANNELS)}")
    with blas_single_thread:
        return _assemble_radar(sweeps, radar_filter)


def _assemble_radar(sweeps: Mapping[str, Sequence[SweepFile]], radar_filter: RadarFilter | None) -> RadarPoints:
    # ~125 returns a sweep, 20 sweeps a frame: per-sweep numpy calls cost more than their maths, so the
    # sweeps are filtered and converted together and only the transform (its own matrix) goes by sweep.
    payloads, sizes, files, counts = [], [], [], {}
    for ci, channel in enumerate(RADAR_CHANNELS):
        chain = sweeps.get(channel, ())
        counts[channel] = len(chain)
        for sweep in chain:
            data, offset, n = read_radar_pcd_payload(sweep.path)
            payloads.append(memoryview(data)[offset : offset + n * RADAR_DTYPE.itemsize])
            sizes.append(n)
            files.append((ci, sweep, sweep_dt_s(chain[0].timestamp_us, sweep.timestamp_us)))
    if not files:
        return RadarPoints(RADAR.empty(), np.zeros(0, np.int8), counts, 0)
    # The points of every file joined as bytes: np.concatenate of 20 structured arrays promotes their
    # dtypes field by field in Python (measured 2.1 ms, against 0.07 ms for the join).
    raw = np.frombuffer(b"".join(payloads), dtype=RADAR_DTYPE)
    bounds = np.cumsum([0, *sizes])
    if radar_filter is not None:
        keep = radar_filter.mask(raw)
        raw = raw[keep]
        bounds = np.concatenate([[0], np.cumsum(keep)])[bounds]
    bounds = bounds.tolist()
    kept = np.diff(bounds)
    xyz = np.stack([raw["x"], raw["y"], raw["z"]], axis=1).astype(np.float64)
    vel = np.stack([raw["vx_comp"], raw["vy_comp"], np.zeros(len(raw), np.float32)], axis=1).astype(np.float64)
    out_xyz = np.empty_like(xyz)
    out_vel = np.empty_like(vel)
    for (_, sweep, _), a, b in zip(files, bounds[:-1], bounds[1:]):
        # Per sweep, the maths of radar_to_lidar_points: the same BLAS calls on the same rows, so the
        # values are bit for bit its own.
        m = sweep.sensor_to_ref
        rot = m[:3, :3]
        np.add(xyz[a:b] @ rot.T, m[:3, 3], out=out_xyz[a:b])
        np.matmul(vel[a:b], rot.T, out=out_vel[a:b])
    out = np.empty((len(raw), len(RADAR)), dtype=np.float32)
    out[:, RADAR.indices("x", "y")] = out_xyz[:, :2]
    out[:, RADAR.index("z")] = RADAR_CONSTANT_Z_M
    out[:, RADAR.index("rcs")] = raw["rcs"]
    out[:, RADAR.indices("vx_comp", "vy_comp")] = out_vel[:, :2]
    out[:, RADAR.index("dt")] = np.repeat(np.array([dt for _, _, dt in files], dtype=np.float32), kept)
    channel = np.repeat(np.array([ci for ci, _, _ in files], dtype=np.int8), kept)
    n_bad = 0
    if not all_finite(out):
        keep = np.ones(len(out), dtype=bool)
        for (_, sweep, _), a, b in zip(files, bounds[:-1], bounds[1:]):
            bad = nonfinite_rows(out[a:b], sweep.path, "radar")
            if bad is not None:
                keep[a:b] = ~bad
                n_bad += int(np.count_nonzero(bad))
        out, channel = out[keep], channel[keep]
    return RadarPoints(out, channel, counts, n_bad)
