"""The one Frame builder of the tests: assembles a keyframe from the parts a test cares about.

A test passes what it asserts on (boxes, its own points, metadata) and leaves the rest to the
defaults, or lets `make_frame` draw LiDAR and radar on the boxes from a seed. Keeping the assembly
here means a change to `Frame` / `GroundTruth` is made once, not once per test file.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from lirafusion.data.frame import Boxes, Frame, GroundTruth
from lirafusion.data.schema import LIDAR, RADAR
from lirafusion.geometry import count_points_in_boxes

GROUND_Z = -1.8  # the road below a LIDAR_TOP mounted about 1.8 m up
RADAR_Z = 1.0  # the loader's constant radar height (the ARS 408 measures no elevation)


def _box_surface_points(center: np.ndarray, lwh: np.ndarray, yaw: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) points on the top and four sides of an upright box (what a LiDAR sees of an object)."""
    l, w, h = lwh
    u = rng.uniform(-0.5, 0.5, (n, 3)) * [l, w, h]
    face = rng.integers(0, 5, n)
    u[face == 0, 0], u[face == 1, 0] = l / 2, -l / 2
    u[face == 2, 1], u[face == 3, 1] = w / 2, -w / 2
    u[face == 4, 2] = h / 2
    c, s = np.cos(yaw), np.sin(yaw)
    x, y = u[:, 0] * c - u[:, 1] * s + center[0], u[:, 0] * s + u[:, 1] * c + center[1]
    return np.stack([x, y, u[:, 2] + center[2]], 1)


def _drawn_lidar(boxes: Boxes, rng: np.random.Generator, points_per_box: int, n_ground: int, half: float,
                 ground_z: float) -> np.ndarray:
    # Surface-like points keep the sparse encoder realistic: random points in a volume are its worst
    # case (every stride-2 conv multiplies isolated voxels).
    gx, gy = rng.uniform(-half, half, n_ground), rng.uniform(-half, half, n_ground)
    ground = np.stack([gx, gy, np.full(n_ground, ground_z)], 1)
    on_boxes = [_box_surface_points(c, lwh, yaw, points_per_box, rng)
                for c, lwh, yaw in zip(boxes.center, boxes.lwh, boxes.yaw)]
    xyz = np.concatenate(on_boxes + [ground])
    lidar = np.zeros((len(xyz), len(LIDAR)), np.float32)
    lidar[:, :3] = xyz
    lidar[:, LIDAR.index("intensity")] = rng.uniform(0, 255, len(xyz))
    return lidar


def _drawn_radar(boxes: Boxes, rng: np.random.Generator, n: int, half: float) -> np.ndarray:
    """n returns near the boxes' centres with their box's velocity (0 where unknown), a quarter of them clutter."""
    radar = np.zeros((n, len(RADAR)), np.float32)
    on_box = rng.integers(0, len(boxes), n)
    radar[:, :2] = boxes.center[on_box, :2] + rng.normal(0, 0.3, (n, 2))
    radar[: n // 4, :2] = rng.uniform(-half, half, (n // 4, 2))
    radar[:, RADAR.index("z")] = RADAR_Z
    radar[:, RADAR.index("rcs")] = rng.normal(5, 3, n)
    radar[:, RADAR.indices("vx_comp", "vy_comp")] = np.nan_to_num(boxes.velocity[on_box])
    return radar


def make_frame(
    boxes: Boxes | None = None,
    *,
    seed: int | np.random.Generator = 0,
    points_per_box: int = 0,
    n_ground: int = 0,
    ground_half: float = 12.0,
    ground_z: float = GROUND_Z,
    n_radar: int = 0,
    lidar: np.ndarray | None = None,
    intensity: np.ndarray | float = 0.0,
    dt: np.ndarray | float = 0.0,
    radar: np.ndarray | None = None,
    radar_channel: np.ndarray | None = None,
    token: str = "tok",
    scene_name: str = "scene-test",
    description: str | None = None,
    rain: bool = False,
    ann_prefix: str = "ann",
    instance_prefix: str = "inst",
    attributes: Sequence[str] | None = None,
    num_lidar_pts: Sequence[int] | np.ndarray | None = None,
    visibility: Sequence[int] | np.ndarray | int = 4,
    lidar_to_ego: np.ndarray | None = None,
    ego_to_global: np.ndarray | None = None,
    num_lidar_sweeps: int = 1,
    num_radar_sweeps: dict[str, int] | None = None,
) -> Frame:
    """A Frame holding `boxes` (none by default) and its points.

    LiDAR: `lidar` as (N, 5) LIDAR rows or (N, 3) xyz (then with `intensity` and `dt`), or drawn from
    `seed`: `points_per_box` on each box's surface, then `n_ground` on a square ground of half-width
    `ground_half` at `ground_z`, random intensities. Radar: `radar` as RADAR rows, or `n_radar` drawn
    after the LiDAR. Annotations are `{ann_prefix}{i}` / `{instance_prefix}{i}`, with no attribute,
    `num_lidar_pts` counted from the LiDAR and fully visible unless given. Poses default to identity;
    the description is nuScenes' ("Rain" first when it rains).
    """
    boxes = Boxes.empty() if boxes is None else boxes
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    if lidar is None:
        lidar = _drawn_lidar(boxes, rng, points_per_box, n_ground, ground_half, ground_z)
    elif points_per_box or n_ground:
        raise ValueError("make_frame: pass either `lidar` or points_per_box / n_ground, not both")
    elif lidar.shape[1] == 3:
        xyz = lidar
        lidar = np.zeros((len(xyz), len(LIDAR)), np.float32)
        lidar[:, :3] = xyz
        lidar[:, LIDAR.index("intensity")] = intensity
        lidar[:, LIDAR.index("dt")] = dt
    if radar is None:
        radar = _drawn_radar(boxes, rng, n_radar, ground_half) if n_radar else RADAR.empty()
    elif n_radar:
        raise ValueError("make_frame: pass either `radar` or n_radar, not both")
    n = len(boxes)
    if num_lidar_pts is None:
        num_lidar_pts = count_points_in_boxes(LIDAR.cols(lidar, "x", "y", "z"), boxes.center, boxes.lwh, boxes.yaw)
    gt = GroundTruth(
        boxes, [f"{ann_prefix}{i}" for i in range(n)], [f"{instance_prefix}{i}" for i in range(n)],
        list(attributes) if attributes is not None else [""] * n,
        np.asarray(num_lidar_pts, np.int64).reshape(n), np.zeros(n, np.int64),
        np.broadcast_to(np.asarray(visibility, np.int64), (n,)).copy(),
    )
    return Frame(
        token, scene_name, ("Rain" if rain else "") if description is None else description, 0, rain, lidar, radar,
        np.zeros(len(radar), np.int8) if radar_channel is None else radar_channel, gt,
        np.eye(4) if lidar_to_ego is None else lidar_to_ego, np.eye(4) if ego_to_global is None else ego_to_global,
        num_lidar_sweeps, {} if num_radar_sweeps is None else num_radar_sweeps,
    )
