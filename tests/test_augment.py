"""Global augmentations keep LiDAR, radar and boxes consistent; CBGS rebalances classes."""

from __future__ import annotations

import copy

import factories
import numpy as np
import pytest

from lirafusion.classes import CLASS_INDEX, CLASSES
from lirafusion.data.augment import (
    AugmentConfig,
    AugmentParams,
    FlipAxis,
    GlobalAugment,
    class_balanced_indices,
    flip_frame,
    rotate_frame,
    scale_frame,
    transform_frame,
    translate_frame,
)
from lirafusion.data.frame import Boxes, Frame
from lirafusion.data.schema import LIDAR, RADAR
from lirafusion.geometry import count_points_in_boxes, points_in_boxes, wrap_angle

RADAR_Z = 1.0
INSET = 1e-3  # surface points sit this far inside each face, clear of float32 rounding


def box_local(xyz: np.ndarray, center: np.ndarray, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    d = xyz - center
    return np.stack([d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c, d[:, 2]], axis=1)


def surface_points(center, lwh, yaw, n, rng) -> np.ndarray:
    """n points on the faces of a box (pulled INSET inside)."""
    local = rng.uniform(-0.5, 0.5, (n, 3))
    axis = rng.integers(0, 3, n)
    local[np.arange(n), axis] = rng.choice([-0.5, 0.5], n)
    local *= np.asarray(lwh) - INSET
    c, s = np.cos(yaw), np.sin(yaw)
    xy = np.stack([local[:, 0] * c - local[:, 1] * s, local[:, 0] * s + local[:, 1] * c], axis=1)
    return np.concatenate([xy, local[:, 2:]], axis=1) + center


def make_frame(rng: np.random.Generator) -> Frame:
    """Four boxes with 200 LiDAR points on each one's surface (in box order, first), a ground plane,
    and six radar returns with its velocity on each box whose velocity is known."""
    center = np.array([[10.0, 5.0, -0.5], [-12.0, 8.0, 0.0], [20.0, -15.0, -0.2], [-5.0, -20.0, 0.3]])
    lwh = np.array([[4.5, 1.9, 1.6], [10.0, 2.8, 3.2], [0.8, 0.7, 1.7], [2.0, 0.8, 1.4]])
    yaw = np.array([0.3, -2.0, 1.2, 2.9])
    vel = np.array([[5.0, 2.0], [-3.0, -6.0], [np.nan, np.nan], [1.0, -1.5]])
    labels = np.array([CLASS_INDEX[c] for c in ("car", "truck", "pedestrian", "bicycle")])
    pts = [surface_points(center[k], lwh[k], yaw[k], 200, rng) for k in range(len(center))]
    ground = np.concatenate([rng.uniform(-50, 50, (3000, 2)), np.full((3000, 1), -3.0)], axis=1)
    xyz = np.concatenate(pts + [ground])
    intensity = rng.uniform(0, 255, len(xyz))
    dt = np.where(rng.random(len(xyz)) < 0.3, 0.0, rng.uniform(0.05, 0.45, len(xyz)))
    rows = []
    for k in np.flatnonzero(~np.isnan(vel[:, 0])):
        p = surface_points(center[k], lwh[k], yaw[k], 6, rng)
        r = np.zeros((6, 7), np.float32)
        r[:, 0:2] = p[:, :2]
        r[:, 2] = RADAR_Z
        r[:, 3] = rng.uniform(-5, 20, 6)
        r[:, 4:6] = vel[k]
        rows.append(r)
    radar = np.concatenate(rows)
    return factories.make_frame(
        Boxes(center, lwh, yaw, vel, labels), lidar=xyz, intensity=intensity, dt=dt, radar=radar,
        radar_channel=rng.integers(0, 5, len(radar)).astype(np.int8), scene_name="scene-0001",
        num_lidar_sweeps=10, num_radar_sweeps={"RADAR_FRONT": 4},
    )


@pytest.fixture()
def frame() -> Frame:
    return make_frame(np.random.default_rng(0))


def counts(f: Frame) -> np.ndarray:
    b = f.gt.boxes
    return count_points_in_boxes(LIDAR.cols(f.lidar, "x", "y", "z"), b.center, b.lwh, b.yaw)


def radar_box_pairs(f: Frame) -> tuple[np.ndarray, np.ndarray]:
    """For each radar point, the box whose footprint holds it (all test radar points are on a box)."""
    b = f.gt.boxes
    xyz = np.concatenate([RADAR.cols(f.radar, "x", "y"), np.zeros((len(f.radar), 1))], axis=1)
    inside = points_in_boxes(xyz, b.center * [1, 1, 0], b.lwh + [0, 0, 1], b.yaw)
    assert (inside.sum(axis=1) == 1).all()
    return np.arange(len(f.radar)), inside.argmax(axis=1)


@pytest.mark.parametrize("angle", [0.3925, -0.3925, 0.1, 1.7, np.pi])
def test_rotation_moves_surface_points_onto_the_rotated_box_surface(frame, angle):
    out = rotate_frame(frame, angle)
    np.testing.assert_array_equal(counts(out), counts(frame))
    b = out.gt.boxes
    for k in range(len(b)):  # the first 200 LiDAR rows of box k were sampled on its surface
        pts = LIDAR.cols(out.lidar, "x", "y", "z")[200 * k : 200 * (k + 1)].astype(np.float64)
        local = box_local(pts, b.center[k], b.yaw[k]) / (b.lwh[k] - INSET)
        np.testing.assert_allclose(np.abs(local).max(axis=1), 0.5, atol=1e-5)
    np.testing.assert_allclose(wrap_angle(b.yaw - frame.gt.boxes.yaw - angle), 0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(b.center[:, :2], axis=1), np.linalg.norm(frame.gt.boxes.center[:, :2], axis=1))


@pytest.mark.parametrize(
    "op, mirrored",
    [
        (lambda f: rotate_frame(f, 0.35), False),
        (lambda f: rotate_frame(f, -2.5), False),
        (lambda f: flip_frame(f, FlipAxis.X), True),
        (lambda f: flip_frame(f, FlipAxis.Y), True),
        (lambda f: transform_frame(f, AugmentParams(0.2, 1.04, (0, 0, 0), True, True)), False),
    ],
)
def test_radar_and_box_velocity_keep_their_direction_relative_to_the_heading(frame, op, mirrored):
    out = op(frame)
    scale = out.gt.boxes.lwh[0, 0] / frame.gt.boxes.lwh[0, 0]
    for f_in, f_out in ((frame, out),):
        idx, box = radar_box_pairs(f_in)
        _, box_out = radar_box_pairs(f_out)
        np.testing.assert_array_equal(box, box_out)  # every radar return stays on its box

        def rel(f: Frame, v: np.ndarray, k: np.ndarray) -> np.ndarray:
            yaw = f.gt.boxes.yaw[k]
            c, s = np.cos(yaw), np.sin(yaw)
            return np.stack([v[:, 0] * c + v[:, 1] * s, -v[:, 0] * s + v[:, 1] * c], axis=1)

        sign = np.array([1.0, -1.0 if mirrored else 1.0])
        v_in = RADAR.cols(f_in.radar, "vx_comp", "vy_comp").astype(np.float64)
        v_out = RADAR.cols(f_out.radar, "vx_comp", "vy_comp").astype(np.float64)
        np.testing.assert_allclose(rel(f_out, v_out, box), rel(f_in, v_in, box) * sign * scale, atol=1e-4)
        bv_in, bv_out = f_in.gt.boxes.velocity, f_out.gt.boxes.velocity
        k = np.arange(len(bv_in))
        np.testing.assert_allclose(rel(f_out, bv_out, k), rel(f_in, bv_in, k) * sign * scale, atol=1e-9)
        # Radar returns generated with their box's velocity still agree with it.
        np.testing.assert_allclose(v_out, bv_out[box], atol=1e-4)
    assert np.isnan(out.gt.boxes.velocity[2]).all()  # unknown stays unknown


def test_flip_yaw_rules_and_flip_twice_is_identity(frame):
    for axis, want in ((FlipAxis.X, -frame.gt.boxes.yaw), (FlipAxis.Y, np.pi - frame.gt.boxes.yaw)):
        once = flip_frame(frame, axis)
        np.testing.assert_allclose(wrap_angle(once.gt.boxes.yaw - want), 0, atol=1e-12)
        np.testing.assert_array_equal(counts(once), counts(frame))
        twice = flip_frame(once, axis.value)
        np.testing.assert_array_equal(twice.lidar, frame.lidar)
        np.testing.assert_array_equal(twice.radar, frame.radar)
        np.testing.assert_allclose(twice.gt.boxes.center, frame.gt.boxes.center, atol=1e-12)
        np.testing.assert_allclose(wrap_angle(twice.gt.boxes.yaw - frame.gt.boxes.yaw), 0, atol=1e-12)
        np.testing.assert_array_equal(twice.gt.boxes.velocity, frame.gt.boxes.velocity)
    x = flip_frame(frame, FlipAxis.X)
    np.testing.assert_array_equal(RADAR.col(x.radar, "y"), -RADAR.col(frame.radar, "y"))
    np.testing.assert_array_equal(RADAR.col(x.radar, "vy_comp"), -RADAR.col(frame.radar, "vy_comp"))
    np.testing.assert_array_equal(RADAR.col(x.radar, "vx_comp"), RADAR.col(frame.radar, "vx_comp"))
    y = flip_frame(frame, FlipAxis.Y)
    np.testing.assert_array_equal(LIDAR.col(y.lidar, "x"), -LIDAR.col(frame.lidar, "x"))
    np.testing.assert_array_equal(RADAR.col(y.radar, "vx_comp"), -RADAR.col(frame.radar, "vx_comp"))


@pytest.mark.parametrize("s", [0.95, 1.05, 0.5])
def test_scale_preserves_points_in_boxes_and_scales_sizes_and_velocities(frame, s):
    out = scale_frame(frame, s)
    np.testing.assert_array_equal(counts(out), counts(frame))
    np.testing.assert_allclose(out.gt.boxes.lwh, frame.gt.boxes.lwh * s)
    np.testing.assert_allclose(out.gt.boxes.velocity, frame.gt.boxes.velocity * s)
    np.testing.assert_allclose(RADAR.cols(out.radar, "vx_comp", "vy_comp"), RADAR.cols(frame.radar, "vx_comp", "vy_comp") * s, rtol=1e-6)
    np.testing.assert_allclose(LIDAR.col(out.lidar, "z"), LIDAR.col(frame.lidar, "z") * s, rtol=1e-6)
    np.testing.assert_array_equal(RADAR.col(out.radar, "z"), RADAR_Z)
    no_v = scale_frame(frame, s, scale_radar_velocity=False)
    np.testing.assert_allclose(RADAR.cols(no_v.radar, "vx_comp", "vy_comp"), RADAR.cols(frame.radar, "vx_comp", "vy_comp"), rtol=1e-6)
    with pytest.raises(ValueError, match="scale factor"):
        scale_frame(frame, 0.0)


def test_translate_moves_lidar_and_boxes_and_radar_only_in_xy(frame):
    out = translate_frame(frame, (1.0, -2.0, 0.5))
    np.testing.assert_allclose(out.lidar[:, :3], frame.lidar[:, :3] + np.float32([1.0, -2.0, 0.5]), atol=1e-5)
    np.testing.assert_allclose(out.gt.boxes.center, frame.gt.boxes.center + [1.0, -2.0, 0.5])
    np.testing.assert_allclose(RADAR.cols(out.radar, "x", "y"), RADAR.cols(frame.radar, "x", "y") + [1.0, -2.0], atol=1e-5)
    np.testing.assert_array_equal(RADAR.col(out.radar, "z"), RADAR_Z)
    np.testing.assert_array_equal(counts(out), counts(frame))


def test_global_augment_keeps_invariants_never_mutates_and_is_seeded(frame):
    before = copy.deepcopy(frame)
    aug = GlobalAugment(AugmentConfig(translation_std=(0.2, 0.2, 0.05), gt_paste=False))
    a = aug(frame, np.random.default_rng(5))
    b = aug(frame, np.random.default_rng(5))
    np.testing.assert_array_equal(a.lidar, b.lidar)
    for name in ("lidar", "radar", "radar_channel", "lidar_to_ego", "ego_to_global"):
        np.testing.assert_array_equal(getattr(frame, name), getattr(before, name))
    for name in ("center", "lwh", "yaw", "velocity", "labels"):
        np.testing.assert_array_equal(getattr(frame.gt.boxes, name), getattr(before.gt.boxes, name))
    assert a.lidar is not frame.lidar and a.gt.tokens is not frame.gt.tokens
    assert a.gt.tokens == frame.gt.tokens
    # Poses still describe the un-augmented sensor (augmented frames are for training only).
    np.testing.assert_array_equal(a.lidar_to_ego, frame.lidar_to_ego)
    np.testing.assert_array_equal(a.ego_to_global, frame.ego_to_global)
    np.testing.assert_array_equal(counts(a), counts(frame))
    np.testing.assert_array_equal(LIDAR.cols(a.lidar, "intensity", "dt"), LIDAR.cols(frame.lidar, "intensity", "dt"))
    np.testing.assert_array_equal(RADAR.cols(a.radar, "rcs", "dt"), RADAR.cols(frame.radar, "rcs", "dt"))
    np.testing.assert_array_equal(RADAR.col(a.radar, "z"), RADAR_Z)
    np.testing.assert_array_equal(a.radar_channel, frame.radar_channel)

    rng = np.random.default_rng(1)
    params = [aug.sample_params(rng) for _ in range(400)]
    angles = np.array([p.angle for p in params])
    scales = np.array([p.scale for p in params])
    assert angles.min() >= -0.3925 and angles.max() <= 0.3925 and np.ptp(angles) > 0.7
    assert scales.min() >= 0.95 and scales.max() <= 1.05
    assert 0.4 < np.mean([p.flip_x for p in params]) < 0.6 and 0.4 < np.mean([p.flip_y for p in params]) < 0.6
    ident = GlobalAugment(AugmentConfig.identity())(frame, rng)
    np.testing.assert_array_equal(ident.lidar, frame.lidar)


def test_config_validation_and_round_trip():
    with pytest.raises(ValueError, match="rotation_range"):
        AugmentConfig(rotation_range=(0.5, -0.5))
    with pytest.raises(ValueError, match="scale_range"):
        AugmentConfig(scale_range=(0.0, 1.0))
    with pytest.raises(ValueError, match="flip_x_prob"):
        AugmentConfig(flip_x_prob=1.5)
    with pytest.raises(ValueError, match="translation_std"):
        AugmentConfig(translation_std=(0.1, -1.0, 0.0))
    with pytest.raises(ValueError, match="no GTPaste"):
        GlobalAugment(AugmentConfig())
    with pytest.raises(ValueError, match="unknown keys"):
        AugmentConfig.from_dict({"rotaton_range": [0, 1]})
    c = AugmentConfig(translation_std=(0.1, 0.1, 0.0), flip_y_prob=0.0)
    assert AugmentConfig.from_dict(c.to_dict()) == c


def test_cbgs_raises_the_share_of_rare_classes():
    rng = np.random.default_rng(3)
    car, bus, bike = CLASS_INDEX["car"], CLASS_INDEX["bus"], CLASS_INDEX["bicycle"]
    labels = [np.array([car, car, car])] * 90 + [np.array([car, bus])] * 8 + [np.array([bike])] * 2
    idx = class_balanced_indices(labels, rng)
    def share(ids, c):
        return np.mean([c in labels[i] for i in ids])

    assert share(range(len(labels)), bike) == pytest.approx(0.02)
    assert share(idx, bike) > 0.25 and share(idx, bus) > share(range(len(labels)), bus) * 3
    # mmdet3d's numbers: D = 108 (frame, class) pairs, C = 10, so each present class gets int(D / C) = 10.
    assert len(idx) == 30
    assert class_balanced_indices([np.zeros(0, np.int64)] * 3, rng) == []
    with pytest.raises(ValueError, match="frame 1 has label 10"):
        class_balanced_indices([np.array([0]), np.array([len(CLASSES)])], rng)


def test_a_capped_cbgs_epoch_costs_a_plain_epoch_and_keeps_the_balance():
    from lirafusion.train import DistInfo, epoch_order

    car, bike = CLASS_INDEX["car"], CLASS_INDEX["bicycle"]
    labels = [np.array([car, car])] * 95 + [np.array([bike])] * 5 + [np.array([car, bike])] * 20
    pool = class_balanced_indices(labels, np.random.default_rng(0), ("car", "bicycle"))  # 140 pairs: 70 each
    one = DistInfo()
    full = epoch_order(len(labels), 3, 0, one, pool)
    capped = epoch_order(len(labels), 3, 0, one, pool, limit=len(labels))
    assert len(full) == len(pool) == 140 and len(capped) == len(labels) and capped == full[:len(labels)]
    assert epoch_order(len(labels), 4, 0, one, pool, limit=len(labels)) != capped  # a new draw each epoch
    assert np.mean([bike in labels[i] for i in capped]) > 0.4  # plain: 25 of 120
    assert epoch_order(len(labels), 3, 0, one, None, limit=1000) == epoch_order(len(labels), 3, 0, one)


# --- the paper's training protocol: valid_flag and PointShuffle (issue 11) ------------------------

from lirafusion.data.augment import drop_invalid_boxes, shuffle_lidar  # noqa: E402
from lirafusion.data.gt_database import GTPaste, GTPasteConfig, build_gt_database  # noqa: E402
from lirafusion.data.schema import RADAR_FLAG, stack_fused  # noqa: E402


def test_valid_flag_drops_the_boxes_no_lidar_and_no_radar_point_hits(frame):
    frame.gt.num_lidar_pts[:] = [12, 0, 0, 3]
    frame.gt.num_radar_pts[:] = [0, 4, 0, 0]  # box 1: radar only is valid too; box 2: nothing, dropped
    before = copy.deepcopy(frame)
    out = drop_invalid_boxes(frame)
    assert out.gt.tokens == [frame.gt.tokens[i] for i in (0, 1, 3)]
    assert out.gt.instance_tokens == [frame.gt.instance_tokens[i] for i in (0, 1, 3)]
    assert out.gt.boxes.label_names() == ["car", "truck", "bicycle"]
    np.testing.assert_array_equal(out.gt.boxes.center, frame.gt.boxes.center[[0, 1, 3]])
    np.testing.assert_array_equal(out.gt.num_lidar_pts, [12, 0, 3])
    np.testing.assert_array_equal(out.gt.num_radar_pts, [0, 4, 0])
    assert len(out.gt.attributes) == len(out.gt.visibility) == 3
    np.testing.assert_array_equal(out.lidar, frame.lidar)  # points untouched, but not shared
    assert out.lidar is not frame.lidar and out.radar is not frame.radar
    np.testing.assert_array_equal(frame.gt.num_lidar_pts, before.gt.num_lidar_pts)
    assert frame.gt.tokens == before.gt.tokens and len(frame.gt.boxes) == 4
    assert len(drop_invalid_boxes(drop_invalid_boxes(out)).gt) == 3


def test_valid_flag_runs_before_gt_paste_so_invalid_boxes_neither_count_nor_block(frame, tmp_path):
    db = build_gt_database([frame], tmp_path / "db")
    paste = GTPaste(db, GTPasteConfig(sample_groups={"car": 1}))
    # A car box nothing hit, far from the database's car: it would fill the car quota of 1.
    empty_car = Boxes(np.array([[-40.0, 40.0, 0.0]]), np.array([[4.5, 1.9, 1.6]]), np.zeros(1), np.zeros((1, 2)),
                      np.array([CLASS_INDEX["car"]]))
    target = factories.make_frame(empty_car, lidar=np.zeros((0, 3)), num_lidar_pts=[0])
    # Filtered after the paste, the frame ends with no car: the invalid one filled the quota, then went.
    after = paste(target, np.random.default_rng(0))
    assert len(after.gt) == 1 and len(drop_invalid_boxes(after).gt) == 0
    pasted = paste(drop_invalid_boxes(target), np.random.default_rng(0))  # before: mmdet3d's order
    assert pasted.gt.boxes.label_names() == ["car"] and pasted.gt.num_lidar_pts[0] >= 5
    assert len(drop_invalid_boxes(pasted).gt) == 1  # pasted objects carry their own counts: valid


def test_shuffle_lidar_permutes_lidar_rows_only_and_is_seeded(frame):
    before = copy.deepcopy(frame)
    a = shuffle_lidar(frame, np.random.default_rng(7))
    b = shuffle_lidar(frame, np.random.default_rng(7))
    c = shuffle_lidar(frame, np.random.default_rng(8))
    np.testing.assert_array_equal(a.lidar, b.lidar)
    assert not np.array_equal(a.lidar, frame.lidar) and not np.array_equal(a.lidar, c.lidar)
    # The same rows (a permutation), every other field as it was.
    order = lambda p: p[np.lexsort(p.T[::-1])]
    np.testing.assert_array_equal(order(a.lidar), order(frame.lidar))
    np.testing.assert_array_equal(a.radar, frame.radar)
    np.testing.assert_array_equal(a.radar_channel, frame.radar_channel)
    assert a.gt.tokens == frame.gt.tokens and a.lidar is not frame.lidar and a.radar is not frame.radar
    np.testing.assert_array_equal(frame.lidar, before.lidar)
    # Stacked for early fusion, the radar rows still follow all the LiDAR rows.
    fused = stack_fused(a.lidar, a.radar)
    np.testing.assert_array_equal(fused[:, -1], [0.0] * len(a.lidar) + [RADAR_FLAG] * len(a.radar))
