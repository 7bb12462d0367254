"""A tiny, realistic `Drive` built by hand (no simulator), and a helper that writes it as a dataset.

What it holds, per scene: the real nuScenes mounts of LIDAR_TOP and the five radars; an ego driving
at 5 m/s and turning gently from a positive global position; LIDAR_TOP sweeps at 20 Hz with a
keyframe every 10th (the first keyframe is the scene's first sweep, so it has no earlier sweeps) and
a few sweeps after the last keyframe; radar sweeps at ~13 Hz per channel with their own phase, the
sweep nearest each sample being that channel's keyframe; random points with ego returns, varied
radar states and returns on the objects; and the tracks of `TRACKS`, moving at constant velocity.
Everything is a function of the arguments: the same call gives the same Drive.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lirafusion.data.calibration import standard_mounts
from lirafusion.data.drive import Annotation, Drive, Pose, Scene, SensorSpec, Sweep
from lirafusion.data.pointfiles import radar_points
from lirafusion.data.schema import LIDAR_FILE
from lirafusion.data.sensors import LIDAR_CHANNEL, RADAR_CHANNELS
from lirafusion.geometry import (
    count_points_in_boxes,
    quaternion_to_matrix,
    transform_matrix,
    wlh_to_lwh,
    yaw_to_quaternion,
)

# The v1.0-mini scene names, so the devkit's splits (mini_train / mini_val) know them.
MINI_SCENE_NAMES: tuple[str, ...] = (
    "scene-0061", "scene-0103", "scene-0553", "scene-0655", "scene-0757",
    "scene-0796", "scene-0916", "scene-1077", "scene-1094", "scene-1100",
)
# (location, vehicle, date) of two real v1.0-mini logs; scenes alternate between them.
LOGS: tuple[tuple[str, str, str], ...] = (
    ("singapore-onenorth", "n015", "2018-07-24"),
    ("boston-seaport", "n008", "2018-08-01"),
)

FIRST_TIMESTAMP_US = 1532402927647951  # scene-0061's first sample: a realistic epoch
SCENE_SPACING_US = 60_000_000  # scenes one minute apart
LIDAR_PERIOD_US = 50_000  # nuScenes spins the HDL-32E at 20 Hz (docs/design.md §6)
SWEEPS_PER_KEYFRAME = 10  # 2 Hz samples at 20 Hz LiDAR: 9 intermediate sweeps between keyframes
TRAILING_LIDAR_SWEEPS = 3  # sweeps after the last keyframe (they belong to the last sample)
TIMESTAMP_JITTER_US = 300  # real sweep intervals wobble by a few hundred µs
RADAR_PERIOD_US = 76_923  # nuScenes records the ARS 408-21 at 13 Hz (docs/design.md §6)

EGO_START_XY = (120.0, 150.0)  # positive: nuScenes' map masks put global (0, 0) at their bottom-left
EGO_START_YAW = 0.2  # rad
EGO_SPEED_MPS = 5.0
EGO_YAW_RATE = 0.05  # rad/s: a gentle left turn

LIDAR_RINGS = 32  # HDL-32E
LIDAR_MAX_RANGE_M = 50.0
EGO_RETURN_FRACTION = 0.05  # points within |x|, |y| < 1 m of the sensor: the ego's own body
OBJECT_POINTS = 30  # LiDAR returns put inside each object's box per sweep
RADAR_FOV_RAD = np.deg2rad(45.0)  # ARS 408 near beam +-45 deg (docs/design.md §6)
RADAR_MAX_RANGE_M = 70.0  # ARS 408 near-beam range


@dataclass(frozen=True)
class TrackSpec:
    """One annotated object: where it starts (global, relative to EGO_START_XY), how it moves."""

    track_id: int
    category: str
    attribute: str | None
    offset_xy: tuple[float, float]
    z: float
    size_wlh: tuple[float, float, float]
    velocity_xy: tuple[float, float]  # global, m/s, constant
    yaw: float
    visibility: int
    keyframes: tuple[int, ...] | None = None  # None: every keyframe


TRACKS: tuple[TrackSpec, ...] = (
    TrackSpec(1, "vehicle.car", "vehicle.moving", (14.0, 4.0), 0.8, (1.9, 4.6, 1.6), (6.0, 1.2), 0.197, 4),
    TrackSpec(2, "human.pedestrian.adult", "pedestrian.moving", (9.0, -7.0), 0.9, (0.7, 0.7, 1.75), (0.3, 1.3), 1.34, 3),
    TrackSpec(3, "movable_object.barrier", None, (18.0, -5.0), 0.5, (2.4, 0.5, 1.0), (0.0, 0.0), 0.2, 2),
    TrackSpec(4, "animal", None, (22.0, 7.0), 0.3, (0.4, 0.9, 0.6), (0.8, 0.0), 0.0, 1),
    # One annotation only: the devkit's box_velocity is NaN for it.
    TrackSpec(5, "vehicle.bicycle", "cycle.without_rider", (11.0, 6.0), 0.5, (0.6, 1.8, 1.2), (0.0, 0.0), -0.4, 4, (1,)),
)


def track_velocity(track_id: int, n_keyframes: int) -> np.ndarray:
    """(3,) global velocity the devkit should estimate: the track's, or NaN with a single annotation."""
    spec = next(t for t in TRACKS if t.track_id == track_id)
    if len(_track_keyframes(spec, n_keyframes)) < 2:
        return np.full(3, np.nan)
    return np.array([*spec.velocity_xy, 0.0])


def _track_keyframes(spec: TrackSpec, n_keyframes: int) -> tuple[int, ...]:
    return tuple(range(n_keyframes)) if spec.keyframes is None else tuple(k for k in spec.keyframes if k < n_keyframes)


def ego_pose_at(t_s: float) -> Pose:
    """The ego at t seconds after the scene's first keyframe: constant speed and yaw rate (a circular arc)."""
    yaw = EGO_START_YAW + EGO_YAW_RATE * t_s
    r = EGO_SPEED_MPS / EGO_YAW_RATE
    x = EGO_START_XY[0] + r * (np.sin(yaw) - np.sin(EGO_START_YAW))
    y = EGO_START_XY[1] - r * (np.cos(yaw) - np.cos(EGO_START_YAW))
    return Pose([x, y, 0.0], yaw_to_quaternion(yaw))


def _track_box(spec: TrackSpec, t_s: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Global centre, size w l h and yaw of a track at time t."""
    c = np.array([EGO_START_XY[0] + spec.offset_xy[0] + spec.velocity_xy[0] * t_s,
                  EGO_START_XY[1] + spec.offset_xy[1] + spec.velocity_xy[1] * t_s, spec.z])
    return c, np.array(spec.size_wlh), spec.yaw


def _sensor_to_global(ego: Pose, mount: Pose) -> np.ndarray:
    return transform_matrix(ego.translation, ego.rotation) @ transform_matrix(mount.translation, mount.rotation)


def _boxes_at(t_s: float, n_keyframes: int) -> list[tuple[np.ndarray, np.ndarray, float]]:
    # Objects present over the whole scene; the single-annotation track only near its keyframe.
    out = []
    for spec in TRACKS:
        keys = _track_keyframes(spec, n_keyframes)
        if not keys:
            continue
        if spec.keyframes is not None and min(abs(t_s - 0.5 * k) for k in keys) > 0.25:
            continue
        out.append(_track_box(spec, t_s))
    return out


def _points_in_box_global(rng: np.random.Generator, box: tuple[np.ndarray, np.ndarray, float], n: int) -> np.ndarray:
    c, wlh, yaw = box
    lwh = wlh_to_lwh(wlh)
    local = (rng.random((n, 3)) - 0.5) * lwh * 0.9
    rot = quaternion_to_matrix(yaw_to_quaternion(yaw))
    return local @ rot.T + c


def _lidar_points(rng: np.random.Generator, n: int, sensor_to_global: np.ndarray, boxes) -> np.ndarray:
    n_obj = min(n // 2, OBJECT_POINTS * len(boxes))
    n_ego = int(round(EGO_RETURN_FRACTION * n))
    n_bg = max(n - n_obj - n_ego, 0)
    r = rng.uniform(2.0, LIDAR_MAX_RANGE_M, n_bg)
    a = rng.uniform(-np.pi, np.pi, n_bg)
    background = np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(-1.9, 1.5, n_bg)], axis=1)
    ego = np.stack([rng.uniform(-0.95, 0.95, n_ego), rng.uniform(-0.95, 0.95, n_ego), rng.uniform(-1.5, 0.2, n_ego)], axis=1)
    parts = [background, ego]
    if n_obj:
        g2s = np.linalg.inv(sensor_to_global)
        per = np.array_split(np.arange(n_obj), len(boxes))
        for box, idx in zip(boxes, per):
            g = _points_in_box_global(rng, box, len(idx))
            parts.append(g @ g2s[:3, :3].T + g2s[:3, 3])
    xyz = np.concatenate(parts)[:n]
    out = np.empty((len(xyz), len(LIDAR_FILE)), dtype=np.float32)
    out[:, LIDAR_FILE.indices("x", "y", "z")] = xyz
    out[:, LIDAR_FILE.index("intensity")] = rng.integers(0, 256, len(xyz))
    out[:, LIDAR_FILE.index("ring")] = rng.integers(0, LIDAR_RINGS, len(xyz))
    return out


def _radar_points(rng: np.random.Generator, n: int, sensor_to_global: np.ndarray, boxes) -> np.ndarray:
    g2s = np.linalg.inv(sensor_to_global)
    on_objects = []
    for box in boxes:  # a couple of returns from each object in the sensor's field of view
        p = _points_in_box_global(rng, box, 2) @ g2s[:3, :3].T + g2s[:3, 3]
        az = np.arctan2(p[:, 1], p[:, 0])
        on_objects.append(p[(p[:, 0] > 0) & (np.abs(az) < RADAR_FOV_RAD)])
    obj = np.concatenate(on_objects) if on_objects else np.zeros((0, 3))
    obj = obj[: n // 2]
    n_bg = n - len(obj)
    r = rng.uniform(1.0, RADAR_MAX_RANGE_M, n_bg)
    a = rng.uniform(-RADAR_FOV_RAD, RADAR_FOV_RAD, n_bg)
    bg = np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(-0.5, 0.5, n_bg)], axis=1)
    xyz = np.concatenate([obj, bg])
    pts = radar_points(len(xyz))
    pts["x"], pts["y"], pts["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    pts["dyn_prop"] = rng.integers(0, 8, len(pts))  # 7 (stopped) is dropped by the default filter
    pts["id"] = np.arange(len(pts))
    pts["rcs"] = rng.uniform(-10.0, 25.0, len(pts))
    pts["vx"], pts["vy"] = rng.normal(0, 3, len(pts)), rng.normal(0, 1, len(pts))
    pts["vx_comp"], pts["vy_comp"] = rng.normal(0, 1, len(pts)), rng.normal(0, 0.5, len(pts))
    pts["is_quality_valid"] = 1
    pts["ambig_state"] = rng.choice([3, 3, 3, 3, 1, 2, 4], len(pts))
    pts["x_rms"], pts["y_rms"] = rng.integers(0, 32, len(pts)), rng.integers(0, 32, len(pts))
    pts["invalid_state"] = rng.choice([0, 0, 0, 0, 0, 1, 4, 8, 16], len(pts))
    pts["pdh0"] = rng.choice([1, 1, 1, 1, 0, 2, 3, 5, 7], len(pts))
    pts["vx_rms"], pts["vy_rms"] = rng.integers(0, 32, len(pts)), rng.integers(0, 32, len(pts))
    return pts


def _make_scene(index: int, name: str, n_keyframes: int, rng: np.random.Generator, rain: bool,
                lidar_points: int, radar_points_n: int) -> Scene:
    mounts = standard_mounts()
    sensors = [mounts[c] for c in (LIDAR_CHANNEL, *RADAR_CHANNELS)]
    location, vehicle, date = LOGS[index % len(LOGS)]
    t0 = FIRST_TIMESTAMP_US + index * SCENE_SPACING_US

    n_lidar = SWEEPS_PER_KEYFRAME * (n_keyframes - 1) + 1 + TRAILING_LIDAR_SWEEPS
    jitter = rng.integers(-TIMESTAMP_JITTER_US, TIMESTAMP_JITTER_US + 1, n_lidar)
    jitter[0] = 0
    lidar_ts = t0 + np.arange(n_lidar) * LIDAR_PERIOD_US + jitter
    keyframe_ts = [int(lidar_ts[k * SWEEPS_PER_KEYFRAME]) for k in range(n_keyframes)]

    sweeps: list[Sweep] = []
    key_points: dict[tuple[str, int], np.ndarray] = {}  # (channel, keyframe) -> global xyz, for the counts
    lidar_mount = mounts[LIDAR_CHANNEL].mount
    for i, ts in enumerate(lidar_ts):
        t = (int(ts) - t0) * 1e-6
        ego = ego_pose_at(t)
        s2g = _sensor_to_global(ego, lidar_mount)
        pts = _lidar_points(rng, lidar_points, s2g, _boxes_at(t, n_keyframes))
        key = i // SWEEPS_PER_KEYFRAME if i % SWEEPS_PER_KEYFRAME == 0 and i // SWEEPS_PER_KEYFRAME < n_keyframes else None
        sweeps.append(Sweep(LIDAR_CHANNEL, int(ts), ego, pts, key))
        if key is not None:
            key_points[(LIDAR_CHANNEL, key)] = pts[:, :3].astype(np.float64) @ s2g[:3, :3].T + s2g[:3, 3]

    end_ts = int(lidar_ts[-1])
    for channel in RADAR_CHANNELS:
        mount = mounts[channel].mount
        start = t0 - int(rng.integers(0, RADAR_PERIOD_US))
        n_radar = (end_ts - start) // RADAR_PERIOD_US + 1
        radar_ts = start + np.arange(n_radar) * RADAR_PERIOD_US + rng.integers(-TIMESTAMP_JITTER_US, TIMESTAMP_JITTER_US + 1, n_radar)
        nearest = {int(np.argmin(np.abs(radar_ts - kts))): k for k, kts in enumerate(keyframe_ts)}
        for j, ts in enumerate(radar_ts):
            t = (int(ts) - t0) * 1e-6
            ego = ego_pose_at(t)
            s2g = _sensor_to_global(ego, mount)
            pts = _radar_points(rng, radar_points_n, s2g, _boxes_at(t, n_keyframes))
            key = nearest.get(j)
            sweeps.append(Sweep(channel, int(ts), ego, pts, key))
            if key is not None:
                xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float64)
                key_points[(channel, key)] = xyz @ s2g[:3, :3].T + s2g[:3, 3]

    annotations: list[list[Annotation]] = []
    for k in range(n_keyframes):
        t = (keyframe_ts[k] - t0) * 1e-6
        radar_xyz = np.concatenate([key_points[(c, k)] for c in RADAR_CHANNELS])
        anns = []
        for spec in TRACKS:
            if k not in _track_keyframes(spec, n_keyframes):
                continue
            c, wlh, yaw = _track_box(spec, t)
            lwh = wlh_to_lwh(wlh)
            anns.append(Annotation(
                track_id=spec.track_id, category=spec.category, translation=c, size=wlh,
                rotation=yaw_to_quaternion(yaw), attribute=spec.attribute, visibility=spec.visibility,
                num_lidar_pts=int(count_points_in_boxes(key_points[(LIDAR_CHANNEL, k)], c[None], lwh[None], np.array([yaw]))[0]),
                num_radar_pts=int(count_points_in_boxes(radar_xyz, c[None], lwh[None], np.array([yaw]))[0]),
            ))
        annotations.append(anns)

    weather = "Rain, " if rain else ""
    return Scene(
        name=name,
        description=f"{weather}tiny hand-made drive, parked barrier, pedestrian crossing, car overtaking",
        location=location, date_captured=date, vehicle=vehicle,
        sensors=[SensorSpec(s.channel, s.modality, s.mount, s.camera_intrinsic) for s in sensors],
        keyframe_timestamps=keyframe_ts, sweeps=sweeps, annotations=annotations,
    )


def make_tiny_drive(version: str = "v1.0-mini", n_scenes: int = 1, n_keyframes: int = 3, seed: int = 0,
                    rain_scene: int | None = None, scene_names: list[str] | None = None,
                    lidar_points: int = 2000, radar_points: int = 20) -> Drive:
    """A small, realistic Drive: see the module docstring."""
    if n_keyframes < 1 or n_scenes < 1:
        raise ValueError("need at least one scene and one keyframe")
    names = list(scene_names) if scene_names is not None else list(MINI_SCENE_NAMES[:n_scenes])
    if len(names) != n_scenes:
        raise ValueError(f"{len(names)} scene names for {n_scenes} scenes")
    rng = np.random.default_rng(seed)
    scenes = [_make_scene(i, names[i], n_keyframes, rng, rain_scene == i, lidar_points, radar_points) for i in range(n_scenes)]
    return Drive(version=version, scenes=scenes)


def write_tiny_dataset(tmp_path: str | Path, **kw) -> tuple[Path, Drive]:
    """make_tiny_drive(**kw) written under tmp_path/"nuscenes"; returns (dataroot, drive)."""
    from lirafusion.data.nuscenes_writer import write_dataset

    drive = make_tiny_drive(**kw)
    dataroot = write_dataset(drive, Path(tmp_path) / "nuscenes", progress=False)
    return dataroot, drive
