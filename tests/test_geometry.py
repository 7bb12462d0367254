"""Geometry against the devkit's own Box / Quaternion / points_in_box."""

from __future__ import annotations

import numpy as np
from nuscenes.utils.data_classes import Box
from nuscenes.utils.geometry_utils import points_in_box
from nuscenes.utils.geometry_utils import transform_matrix as devkit_transform_matrix
from pyquaternion import Quaternion

from lirafusion.data.frame import Boxes
from lirafusion.geometry import (
    box_corners,
    count_points_in_boxes,
    global_boxes_to_lidar,
    lidar_boxes_to_global,
    matrix_to_quaternion,
    quaternion_to_matrix,
    transform_matrix,
    wrap_angle,
    yaw_to_quaternion,
)

rng = np.random.default_rng(7)


def _random_pose(tilt: float = 0.02) -> np.ndarray:
    q = Quaternion(axis=[0, 0, 1], angle=rng.uniform(-np.pi, np.pi)) * Quaternion(
        axis=[1, 0, 0], angle=rng.normal(0, tilt)
    )
    return transform_matrix(rng.uniform(100, 400, 3), q.elements)


def test_transform_matrix_matches_devkit():
    for _ in range(10):
        q = Quaternion(rng.normal(size=4)).normalised
        t = rng.normal(size=3) * 50
        for inv in (False, True):
            np.testing.assert_allclose(transform_matrix(t, q.elements, inv), devkit_transform_matrix(t, q, inv), atol=1e-12)


def test_quaternion_roundtrip_and_yaw():
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    back = matrix_to_quaternion(quaternion_to_matrix(q))
    np.testing.assert_allclose(np.abs((back * q).sum(1)), 1.0, atol=1e-12)
    yaw = rng.uniform(-np.pi, np.pi, 50)
    for y, qq in zip(yaw, yaw_to_quaternion(yaw)):
        assert abs(wrap_angle(Quaternion(qq).yaw_pitch_roll[0] - y)) < 1e-12


def test_global_to_lidar_matches_devkit_box_path():
    lidar_to_global = _random_pose()
    n = 20
    trans = rng.uniform(100, 400, (n, 3))
    size = rng.uniform(0.5, 10, (n, 3))
    yaws = rng.uniform(-np.pi, np.pi, n)
    rots = yaw_to_quaternion(yaws)
    vel = rng.normal(size=(n, 3))
    center, lwh, yaw, v = global_boxes_to_lidar(trans, size, rots, vel, lidar_to_global)
    g2l = np.linalg.inv(lidar_to_global)
    qg2l = Quaternion(matrix=g2l[:3, :3], atol=1e-9)
    for i in range(n):
        b = Box(trans[i], size[i], Quaternion(rots[i]), velocity=vel[i])
        b.translate(-lidar_to_global[:3, 3])
        b.rotate(qg2l)
        np.testing.assert_allclose(center[i], b.center, atol=1e-9)
        np.testing.assert_allclose(lwh[i], b.wlh[[1, 0, 2]], atol=1e-12)
        # The box is slightly tilted in the LiDAR frame (the pose has roll); yaw is the heading.
        assert abs(wrap_angle(yaw[i] - np.arctan2(b.rotation_matrix[1, 0], b.rotation_matrix[0, 0]))) < 1e-9
        np.testing.assert_allclose(v[i], b.velocity[:2], atol=1e-9)


def test_lidar_global_roundtrip():
    lidar_to_global = _random_pose(tilt=0.0)
    n = 15
    boxes = Boxes(rng.normal(size=(n, 3)) * 20, rng.uniform(1, 5, (n, 3)), rng.uniform(-np.pi, np.pi, n),
                  rng.normal(size=(n, 2)), rng.integers(0, 10, n))
    t, wlh, q, v = lidar_boxes_to_global(boxes.center, boxes.lwh, boxes.yaw, boxes.velocity, lidar_to_global)
    center, lwh, yaw, v2 = global_boxes_to_lidar(t, wlh, q, np.concatenate([v, np.zeros((n, 1))], 1), lidar_to_global)
    np.testing.assert_allclose(center, boxes.center, atol=1e-9)
    np.testing.assert_allclose(lwh, boxes.lwh, atol=1e-12)
    np.testing.assert_allclose(wrap_angle(yaw - boxes.yaw), 0, atol=1e-9)
    np.testing.assert_allclose(v2, boxes.velocity, atol=1e-9)


def test_corners_and_points_in_box_match_devkit():
    n = 8
    center = rng.normal(size=(n, 3)) * 5
    lwh = rng.uniform(1, 4, (n, 3))
    yaw = rng.uniform(-np.pi, np.pi, n)
    corners = box_corners(center, lwh, yaw)
    pts = rng.normal(size=(5000, 3)) * 6
    counts = count_points_in_boxes(pts, center, lwh, yaw)
    for i in range(n):
        b = Box(center[i], lwh[i][[1, 0, 2]], Quaternion(yaw_to_quaternion(yaw[i])))
        dev = b.corners().T  # (8, 3)
        # Same corner set; ours puts the front edge (along the heading) at corners 0-1.
        d = np.linalg.norm(corners[i][:, None] - dev[None], axis=-1)
        assert np.all(d.min(axis=1) < 1e-9)
        front = corners[i][:2].mean(0) - center[i]
        assert np.dot(front[:2], [np.cos(yaw[i]), np.sin(yaw[i])]) > 0
        assert counts[i] == points_in_box(b, pts.T).sum()
