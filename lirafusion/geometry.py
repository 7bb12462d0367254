"""Rotations, rigid transforms and 3D boxes, vectorized over N.

Conventions: quaternions are (w, x, y, z) as in nuScenes; nuScenes sizes are (w, l, h), our
LiDAR-frame boxes carry (l, w, h) with l along the heading; yaw is about +z from +x.
"""

from __future__ import annotations

import numpy as np


def yaw_to_quaternion(yaw: np.ndarray | float) -> np.ndarray:
    """(N,) yaw -> (N, 4) w x y z quaternions of a rotation about +z."""
    yaw = np.asarray(yaw, dtype=np.float64)
    half = yaw / 2.0
    q = np.zeros(yaw.shape + (4,))
    q[..., 0] = np.cos(half)
    q[..., 3] = np.sin(half)
    return q


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) w x y z -> (..., 3, 3) rotation matrices (normalizes q)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    m = np.empty(q.shape[:-1] + (3, 3))
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - w * z)
    m[..., 0, 2] = 2 * (x * z + w * y)
    m[..., 1, 0] = 2 * (x * y + w * z)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - w * x)
    m[..., 2, 0] = 2 * (x * z - w * y)
    m[..., 2, 1] = 2 * (y * z + w * x)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def matrix_to_quaternion(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) w x y z with w >= 0 (Shepperd's method)."""
    m = np.asarray(m, dtype=np.float64)
    flat = m.reshape(-1, 3, 3)
    out = np.empty((len(flat), 4))
    tr = flat[:, 0, 0] + flat[:, 1, 1] + flat[:, 2, 2]
    diag = np.stack([flat[:, 0, 0], flat[:, 1, 1], flat[:, 2, 2]], axis=1)
    case = np.where(tr > diag.max(axis=1), 3, diag.argmax(axis=1))
    for c in range(4):
        sel = case == c
        if not sel.any():
            continue
        r = flat[sel]
        if c == 3:
            s = np.sqrt(1.0 + tr[sel]) * 2
            q = [0.25 * s, (r[:, 2, 1] - r[:, 1, 2]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 1, 0] - r[:, 0, 1]) / s]
        else:
            i, j, k = c, (c + 1) % 3, (c + 2) % 3
            s = np.sqrt(1.0 + r[:, i, i] - r[:, j, j] - r[:, k, k]) * 2
            q = [None] * 4
            q[0] = (r[:, k, j] - r[:, j, k]) / s
            q[1 + i] = 0.25 * s
            q[1 + j] = (r[:, j, i] + r[:, i, j]) / s
            q[1 + k] = (r[:, k, i] + r[:, i, k]) / s
        out[sel] = np.stack(q, axis=1)
    out *= np.where(out[:, :1] < 0, -1.0, 1.0)
    return out.reshape(m.shape[:-2] + (4,))


def quaternion_yaw(q: np.ndarray) -> np.ndarray:
    """Heading of the rotated +x axis projected on the xy plane, (..., 4) -> (...)."""
    m = quaternion_to_matrix(q)
    return np.arctan2(m[..., 1, 0], m[..., 0, 0])


def transform_matrix(translation: np.ndarray, rotation: np.ndarray, inverse: bool = False) -> np.ndarray:
    """4x4 homogeneous transform from a translation and a w x y z quaternion (the devkit's semantics)."""
    r = quaternion_to_matrix(rotation)
    t = np.asarray(translation, dtype=np.float64)
    out = np.eye(4)
    if inverse:
        out[:3, :3] = r.T
        out[:3, 3] = -r.T @ t
    else:
        out[:3, :3] = r
        out[:3, 3] = t
    return out


def invert_transform(t: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = t[:3, :3].T
    out[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return out


def transform_points(t: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points; keeps the input dtype."""
    return (xyz @ t[:3, :3].T.astype(xyz.dtype) + t[:3, 3].astype(xyz.dtype)).astype(xyz.dtype, copy=False)


def rotz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def wlh_to_lwh(size: np.ndarray) -> np.ndarray:
    size = np.asarray(size, dtype=np.float64)
    return size[..., [1, 0, 2]]


lwh_to_wlh = wlh_to_lwh  # the same swap both ways


def global_boxes_to_lidar(
    translation: np.ndarray,
    size_wlh: np.ndarray,
    rotation: np.ndarray,
    velocity: np.ndarray,
    lidar_to_global: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """nuScenes global boxes -> LiDAR-frame (center, lwh, yaw, velocity xy).

    `velocity` is the devkit's `box_velocity` (N, 3) in the global frame (NaN kept as NaN).
    """
    g2l = invert_transform(lidar_to_global)
    center = transform_points(g2l, np.asarray(translation, dtype=np.float64).reshape(-1, 3))
    rot = g2l[:3, :3] @ quaternion_to_matrix(np.asarray(rotation).reshape(-1, 4))
    yaw = np.arctan2(rot[:, 1, 0], rot[:, 0, 0])
    vel = np.asarray(velocity, dtype=np.float64).reshape(-1, 3) @ g2l[:3, :3].T
    return center, wlh_to_lwh(np.asarray(size_wlh).reshape(-1, 3)), yaw, vel[:, :2]


def lidar_boxes_to_global(
    center: np.ndarray,
    lwh: np.ndarray,
    yaw: np.ndarray,
    velocity: np.ndarray,
    lidar_to_global: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """LiDAR-frame (center, lwh, yaw, velocity xy) -> nuScenes global (translation, size w l h,
    rotation w x y z, velocity xy); the inverse of `global_boxes_to_lidar`.

    Boxes are upright in the LiDAR frame; the returned rotation carries the ego's pitch and roll,
    as the devkit's `Box.rotate` does. Plain arrays rather than `data.frame.Boxes`, so that the
    geometry layer depends on nothing above it.
    """
    center = np.asarray(center, dtype=np.float64).reshape(-1, 3)
    velocity = np.asarray(velocity, dtype=np.float64).reshape(-1, 2)
    translation = transform_points(lidar_to_global, center)
    rot = lidar_to_global[:3, :3] @ quaternion_to_matrix(yaw_to_quaternion(np.asarray(yaw).reshape(-1)))
    vel3 = np.concatenate([velocity, np.zeros((len(velocity), 1))], axis=1) @ lidar_to_global[:3, :3].T
    return translation, lwh_to_wlh(np.asarray(lwh).reshape(-1, 3)), matrix_to_quaternion(rot), vel3[:, :2]


def box_corners(center: np.ndarray, lwh: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(N, 8, 3) corners: the 4 bottom ones counter-clockwise from front-left, then the 4 top ones.

    Corners 0-1 are the front edge (+l/2 along the heading), so edge 0-1 marks the heading.
    """
    center = np.asarray(center, dtype=np.float64).reshape(-1, 3)
    lwh = np.asarray(lwh, dtype=np.float64).reshape(-1, 3)
    yaw = np.asarray(yaw, dtype=np.float64).reshape(-1)
    sx = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * 0.5
    sy = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * 0.5
    sz = np.array([-1, -1, -1, -1, 1, 1, 1, 1]) * 0.5
    local = np.stack([sx[None] * lwh[:, :1], sy[None] * lwh[:, 1:2], sz[None] * lwh[:, 2:3]], axis=-1)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = local[..., 0] * c - local[..., 1] * s
    y = local[..., 0] * s + local[..., 1] * c
    return np.stack([x, y, local[..., 2]], axis=-1) + center[:, None, :]


def bev_corners(center: np.ndarray, lwh: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(N, 4, 2) BEV corners, front-left, front-right, rear-right, rear-left."""
    return box_corners(center, lwh, yaw)[:, :4, :2]


BOX_EDGES = np.array(
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]]
)


def points_in_boxes(xyz: np.ndarray, center: np.ndarray, lwh: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(P, B) bool: which points lie inside which boxes (closed boxes, upright about z).

    Points are pre-filtered per box by a bounding circle so memory stays O(P + hits).
    """
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    center = np.asarray(center, dtype=np.float64).reshape(-1, 3)
    lwh = np.asarray(lwh, dtype=np.float64).reshape(-1, 3)
    yaw = np.asarray(yaw, dtype=np.float64).reshape(-1)
    out = np.zeros((len(xyz), len(center)), dtype=bool)
    for b in range(len(center)):
        d = xyz - center[b]
        r = 0.5 * np.hypot(lwh[b, 0], lwh[b, 1])
        near = np.flatnonzero((np.abs(d[:, 0]) <= r) & (np.abs(d[:, 1]) <= r) & (np.abs(d[:, 2]) <= lwh[b, 2] / 2))
        if not len(near):
            continue
        c, s = np.cos(yaw[b]), np.sin(yaw[b])
        dn = d[near]
        lx = dn[:, 0] * c + dn[:, 1] * s
        ly = -dn[:, 0] * s + dn[:, 1] * c
        out[near, b] = (np.abs(lx) <= lwh[b, 0] / 2) & (np.abs(ly) <= lwh[b, 1] / 2)
    return out


def count_points_in_boxes(xyz: np.ndarray, center: np.ndarray, lwh: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(B,) number of points inside each box."""
    if len(center) == 0:
        return np.zeros(0, dtype=np.int64)
    return points_in_boxes(xyz, center, lwh, yaw).sum(axis=0).astype(np.int64)
