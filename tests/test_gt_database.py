"""GT database build / load and GT copy-paste with radar, on frames built by hand."""

from __future__ import annotations

import copy
import json

import factories
import numpy as np
import pytest

from lirafusion.classes import CLASS_INDEX
from lirafusion.data.augment import AugmentConfig, GlobalAugment
from lirafusion.data.frame import Boxes, Frame
from lirafusion.data.gt_database import (
    INDEX_FILE,
    NUSCENES_SAMPLE_GROUPS,
    PASTED_TOKEN_PREFIX,
    RADAR_BEV_MARGIN_M,
    GTDatabase,
    GTPaste,
    GTPasteConfig,
    bev_boxes_overlap,
    build_gt_database,
    points_in_any_box,
    radar_in_footprints,
)
from lirafusion.data.schema import LIDAR, RADAR
from lirafusion.errors import DataFileError
from lirafusion.geometry import bev_corners, count_points_in_boxes, points_in_boxes

RADAR_Z = 1.0
RADAR_SWEEP_S = 1 / 13  # nuScenes radar rate
SIZES = {  # l w h
    "car": (4.6, 1.9, 1.7), "truck": (7.0, 2.5, 3.0), "bus": (11.0, 2.9, 3.4), "trailer": (10.0, 2.8, 3.6),
    "construction_vehicle": (6.5, 2.8, 3.2), "motorcycle": (2.1, 0.8, 1.5), "bicycle": (1.8, 0.6, 1.3),
    "pedestrian": (0.7, 0.7, 1.75), "barrier": (2.2, 0.5, 1.0), "traffic_cone": (0.4, 0.4, 1.0),
}


def interior_points(center, lwh, yaw, n, rng) -> np.ndarray:
    local = rng.uniform(-0.49, 0.49, (n, 3)) * lwh
    c, s = np.cos(yaw), np.sin(yaw)
    xy = np.stack([local[:, 0] * c - local[:, 1] * s, local[:, 0] * s + local[:, 1] * c], axis=1)
    return np.concatenate([xy, local[:, 2:]], axis=1) + center


def make_frame(token: str, classes: list[str], rng: np.random.Generator, points_per_box: int = 40) -> Frame:
    """Boxes of `classes` at random non-overlapping spots, LiDAR inside them plus ground, radar on them."""
    centers, yaws = [], []
    while len(centers) < len(classes):
        c = np.array([*rng.uniform(-45, 45, 2), rng.uniform(-0.5, 0.5)])
        if all(np.linalg.norm(c[:2] - o[:2]) > 14 for o in centers):
            centers.append(c)
            yaws.append(rng.uniform(-np.pi, np.pi))
    center, yaw = np.array(centers), np.array(yaws)
    lwh = np.array([SIZES[c] for c in classes])
    moving = rng.random(len(classes)) < 0.5
    vel = np.where(moving[:, None], rng.normal(0, 6, (len(classes), 2)), 0.0)
    vel[-1] = np.nan  # one box with an unknown velocity
    labels = np.array([CLASS_INDEX[c] for c in classes])
    n_pts = rng.integers(2, points_per_box, len(classes))
    n_pts[0] = points_per_box
    ground = np.concatenate([rng.uniform(-50, 50, (2000, 2)), np.full((2000, 1), -3.0)], axis=1)
    # Clutter at object height outside this frame's boxes: some of it falls where pasted boxes go.
    clutter = np.concatenate([rng.uniform(-50, 50, (4000, 2)), rng.uniform(-1, 1, (4000, 1))], axis=1)
    clutter = clutter[~points_in_boxes(clutter, center, lwh, yaw).any(axis=1)]
    xyz = np.concatenate([interior_points(center[k], lwh[k], yaw[k], n_pts[k], rng) for k in range(len(classes))] + [ground, clutter])
    intensity = rng.uniform(0, 255, len(xyz))
    dt = np.where(rng.random(len(xyz)) < 0.4, 0.0, rng.uniform(0.05, 0.45, len(xyz)))
    key_first = np.argsort(dt > 0, kind="stable")  # keyframe rows first, as the loader writes them
    # Radar: a few returns per object, on it at their sweep time (older sweeps trail behind a mover),
    # up to 0.3 m outside the box as a noisy radar would put them.
    rows = []
    for k in range(len(classes)):
        m = 5
        dt_r = rng.integers(0, 4, m) * RADAR_SWEEP_S
        local = rng.uniform(-0.5, 0.5, (m, 2)) * (lwh[k, :2] + 0.6)
        c, s = np.cos(yaw[k]), np.sin(yaw[k])
        v = np.nan_to_num(vel[k])
        xy = np.stack([local[:, 0] * c - local[:, 1] * s, local[:, 0] * s + local[:, 1] * c], axis=1)
        xy += center[k, :2] - v * dt_r[:, None]
        r = np.zeros((m, 7), np.float32)
        r[:, 0:2], r[:, 2], r[:, 3], r[:, 4:6], r[:, 6] = xy, RADAR_Z, rng.uniform(-5, 20, m), v, dt_r
        rows.append(r)
    boxes = Boxes(center, lwh, yaw, vel, labels)
    clutter = np.zeros((400, 7), np.float32)
    clutter[:, 0:2] = rng.uniform(-50, 50, (400, 2))
    clutter[:, 2] = RADAR_Z
    clutter[:, 6] = rng.integers(0, 4, 400) * RADAR_SWEEP_S
    radar = np.concatenate(rows + [clutter[~radar_in_footprints(clutter, boxes, 0.5).any(axis=1)]])
    visibility = rng.integers(1, 5, len(classes))
    return factories.make_frame(
        boxes, lidar=xyz[key_first], intensity=intensity[key_first], dt=dt[key_first], radar=radar,
        radar_channel=rng.integers(0, 5, len(radar)).astype(np.int8), token=token, scene_name=f"scene-{token}",
        ann_prefix=f"{token}-ann", instance_prefix=f"{token}-inst", attributes=["vehicle.moving"] * len(classes),
        visibility=visibility, num_lidar_sweeps=10, num_radar_sweeps={"RADAR_FRONT": 4},
    )


ALL = ["car", "truck", "bus", "trailer", "construction_vehicle", "motorcycle", "bicycle", "pedestrian", "barrier", "traffic_cone"]


@pytest.fixture(scope="module")
def source_frames() -> list[Frame]:
    rng = np.random.default_rng(11)
    return [make_frame(f"s{i}", list(rng.permutation(ALL)[:5]), rng) for i in range(12)]


@pytest.fixture(scope="module")
def db(source_frames, tmp_path_factory) -> GTDatabase:
    return build_gt_database(source_frames, tmp_path_factory.mktemp("gtdb"))


@pytest.fixture()
def target() -> Frame:
    return make_frame("t", ["car", "car", "pedestrian"], np.random.default_rng(99))


def polygon_overlap_area(p: np.ndarray, q: np.ndarray) -> float:
    """Area of two convex CCW polygons' intersection (Sutherland-Hodgman), an independent check."""
    out = list(p)
    for i in range(len(q)):
        a, b = q[i], q[(i + 1) % len(q)]
        inp, out = out, []
        side = lambda x: (b[0] - a[0]) * (x[1] - a[1]) - (b[1] - a[1]) * (x[0] - a[0])  # noqa: E731
        for j in range(len(inp)):
            cur, prev = inp[j], inp[j - 1]
            if side(cur) >= 0:
                if side(prev) < 0:
                    out.append(prev + (cur - prev) * side(prev) / (side(prev) - side(cur)))
                out.append(cur)
            elif side(prev) >= 0:
                out.append(prev + (cur - prev) * side(prev) / (side(prev) - side(cur)))
        if not out:
            return 0.0
    x, y = np.array(out).T
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def test_bev_overlap_matches_polygon_clipping():
    rng = np.random.default_rng(0)
    n = 300
    c = rng.uniform(-4, 4, (n, 3))
    lwh = rng.uniform(0.3, 5, (n, 3))
    yaw = rng.uniform(-np.pi, np.pi, n)
    got = bev_boxes_overlap(c[:60], lwh[:60], yaw[:60], c, lwh, yaw)
    corners = bev_corners(c, lwh, yaw)[:, ::-1]  # clockwise as given -> CCW
    for i in range(60):
        for j in range(0, n, 7):
            area = polygon_overlap_area(corners[i], corners[j])
            if area > 1e-9:
                assert got[i, j], (i, j, area)
            elif area == 0.0:
                assert not got[i, j], (i, j)
    assert got.diagonal().all()
    # Touching edges are not an overlap; a hair more is.
    a = (np.zeros((1, 3)), np.array([[2.0, 1.0, 1.0]]), np.zeros(1))
    assert not bev_boxes_overlap(*a, np.array([[2.0, 0.0, 0.0]]), np.array([[2.0, 1.0, 1.0]]), np.zeros(1))[0, 0]
    assert bev_boxes_overlap(*a, np.array([[1.99, 0.0, 0.0]]), np.array([[2.0, 1.0, 1.0]]), np.zeros(1))[0, 0]


def test_points_in_any_box_equals_the_exact_test():
    rng = np.random.default_rng(1)
    xyz = np.concatenate([rng.uniform(-60, 60, (20000, 2)), rng.uniform(-3, 3, (20000, 1))], axis=1).astype(np.float32)
    b = Boxes(rng.uniform(-50, 50, (25, 3)) * [1, 1, 0.02], rng.uniform(0.5, 12, (25, 3)), rng.uniform(-3, 3, 25),
              np.zeros((25, 2)), np.zeros(25, np.int64))
    want = points_in_boxes(xyz, b.center, b.lwh, b.yaw).any(axis=1)
    assert want.sum() > 100
    np.testing.assert_array_equal(points_in_any_box(xyz, b), want)
    assert not points_in_any_box(xyz, Boxes.empty()).any()


def test_radar_footprint_follows_a_moving_object_back_in_time():
    b = Boxes(np.array([[10.0, 0.0, 0.0]]), np.array([[4.0, 2.0, 1.5]]), np.zeros(1), np.array([[15.0, 0.0]]), np.zeros(1, np.int64))
    r = np.zeros((4, 7), np.float32)
    r[:, 2] = RADAR_Z
    # keyframe return at the front bumper + 0.4 m; a 3-sweep-old one 3.5 m behind the box; a static
    # point there at dt 0; a keyframe point 0.6 m beside the box (outside the 0.5 m margin).
    r[:, 0:2] = [[12.4, 0.0], [10.0 - 3 * RADAR_SWEEP_S * 15.0, 0.5], [10.0 - 3 * RADAR_SWEEP_S * 15.0, 0.5], [10.0, 1.6]]
    r[:, 6] = [0.0, 3 * RADAR_SWEEP_S, 0.0, 0.0]
    np.testing.assert_array_equal(radar_in_footprints(r, b)[:, 0], [True, True, False, False])
    np.testing.assert_array_equal(radar_in_footprints(r, b, margin=0.0)[:, 0], [False, True, False, False])


def test_build_keeps_objects_with_enough_points_in_their_box_frame(db, source_frames):
    want = sum(int((f.gt.num_lidar_pts >= 5).sum()) for f in source_frames)
    assert len(db) == want and len(db) > 30
    assert (db.num_lidar_pts >= 5).all()
    again = GTDatabase.load(db.root)
    np.testing.assert_array_equal(again.boxes.center, db.boxes.center)
    assert np.isnan(db.boxes.velocity).any()  # unknown velocities survive JSON as null
    # Every object's points placed back at its recorded pose are exactly the source frame's crop.
    by_token = {f.sample_token: f for f in source_frames}
    for i in range(len(db)):
        f = by_token[db.sample_tokens[i]]
        k = f.gt.tokens.index(db.annotation_tokens[i])
        lidar, radar, channel = db.placed([i])
        b = f.gt.boxes
        inside = points_in_boxes(f.lidar[:, :3], b.center, b.lwh, b.yaw)[:, k]
        np.testing.assert_allclose(lidar, f.lidar[inside], atol=1e-4)
        r_in = radar_in_footprints(f.radar, b)[:, k]
        np.testing.assert_allclose(radar, f.radar[r_in], atol=1e-4)
        np.testing.assert_array_equal(channel, f.radar_channel[r_in])
        assert db.scene_names[i] == f.scene_name
    # The object's own radar returns are all captured, older sweeps of movers included.
    assert db.num_radar_pts.sum() == 5 * len(db)


def test_min_points_overwrite_and_bad_files(source_frames, tmp_path):
    small = build_gt_database(source_frames[:3], tmp_path / "db", min_lidar_points=30)
    assert (small.num_lidar_pts >= 30).all() and len(small) == sum(int((f.gt.num_lidar_pts >= 30).sum()) for f in source_frames[:3])
    with pytest.raises(FileExistsError, match="already there"):
        build_gt_database(source_frames[:1], tmp_path / "db")
    assert len(build_gt_database(source_frames[:1], tmp_path / "db", overwrite=True)) < len(small)

    with pytest.raises(DataFileError, match="does not exist"):
        GTDatabase.load(tmp_path / "nothing")
    index = tmp_path / "db" / INDEX_FILE
    good = json.loads(index.read_text())
    index.write_text("{not json")
    with pytest.raises(DataFileError, match=str(INDEX_FILE)):
        GTDatabase.load(tmp_path / "db")
    broken = copy.deepcopy(good)
    broken["objects"]["num_lidar_pts"][0] += 10**6
    index.write_text(json.dumps(broken))
    with pytest.raises(DataFileError, match="run outside lidar_points.npy"):
        GTDatabase.load(tmp_path / "db")
    broken = dict(good, version=99)
    index.write_text(json.dumps(broken))
    with pytest.raises(DataFileError, match="version 99"):
        GTDatabase.load(tmp_path / "db")
    index.write_text(json.dumps(good))
    np.save(tmp_path / "db" / "radar_points.npy", np.zeros((3, 5), np.float32))
    with pytest.raises(DataFileError, match="radar_points.npy"):
        GTDatabase.load(tmp_path / "db")


def test_paste_adds_exactly_the_pasted_boxes_with_their_points_and_no_overlaps(db, target):
    before = copy.deepcopy(target)
    paste = GTPaste(db)
    out = paste(target, np.random.default_rng(4))
    n0 = len(target.gt)
    k = len(out.gt) - n0
    assert k >= 5
    new = out.gt.boxes.select(np.arange(n0, n0 + k))
    old = out.gt.boxes.select(np.arange(n0))
    # The frame's own boxes are untouched, and so are the points inside them.
    np.testing.assert_array_equal(old.center, target.gt.boxes.center)
    ob = target.gt.boxes
    np.testing.assert_array_equal(count_points_in_boxes(out.lidar[:, :3], ob.center, ob.lwh, ob.yaw),
                                  count_points_in_boxes(target.lidar[:, :3], ob.center, ob.lwh, ob.yaw))
    # Each pasted box holds exactly its database object's points (old points inside were removed).
    assert count_points_in_boxes(target.lidar[:, :3], new.center, new.lwh, new.yaw).sum() > 20
    np.testing.assert_array_equal(count_points_in_boxes(out.lidar[:, :3], new.center, new.lwh, new.yaw), out.gt.num_lidar_pts[n0:])
    assert (out.gt.num_lidar_pts[n0:] >= 5).all()
    # No two boxes overlap: no dense interior sample of one box lies inside another.
    allb = out.gt.boxes
    rng = np.random.default_rng(0)
    for i in range(len(allb)):
        pts = interior_points(allb.center[i], allb.lwh[i], allb.yaw[i], 400, rng)
        pts[:, 2] = 0
        others = np.delete(np.arange(len(allb)), i)
        assert not points_in_boxes(pts, allb.center[others] * [1, 1, 0], allb.lwh[others] + [0, 0, 10], allb.yaw[others]).any()
    # Per-class top-up: never past the target, no car (the frame already has 2).
    per_class = np.bincount(out.gt.boxes.labels, minlength=10)
    for c, target_n in NUSCENES_SAMPLE_GROUPS.items():
        assert per_class[CLASS_INDEX[c]] <= max(target_n, int((target.gt.boxes.labels == CLASS_INDEX[c]).sum()))
    assert not (new.labels == CLASS_INDEX["car"]).any()
    assert all(t.startswith(PASTED_TOKEN_PREFIX) for t in out.gt.tokens[n0:])
    assert out.gt.tokens[:n0] == target.gt.tokens
    # Keyframe LiDAR rows still come first.
    dt = LIDAR.col(out.lidar, "dt")
    assert (dt[: int((dt == 0).sum())] == 0).all()
    # The input frame is not mutated.
    for name in ("lidar", "radar", "radar_channel"):
        np.testing.assert_array_equal(getattr(target, name), getattr(before, name))
    np.testing.assert_array_equal(target.gt.boxes.center, before.gt.boxes.center)
    assert len(target.gt.tokens) == n0


def test_pasted_radar_lands_in_the_enlarged_footprint_with_its_velocity(db, target):
    out = GTPaste(db)(target, np.random.default_rng(4))
    n0 = len(target.gt)
    new = out.gt.boxes.select(np.arange(n0, len(out.gt)))
    pasted_rows = np.arange(len(out.radar) - int(out.gt.num_radar_pts[n0:].sum()), len(out.radar))
    hit = radar_in_footprints(out.radar[pasted_rows], new, RADAR_BEV_MARGIN_M)
    assert hit.any(axis=1).all() and out.gt.num_radar_pts[n0:].sum() > 0
    # Each pasted return still carries its object's velocity (pasted in place, not re-oriented).
    owner = np.repeat(np.arange(len(new)), out.gt.num_radar_pts[n0:])
    np.testing.assert_allclose(RADAR.cols(out.radar[pasted_rows], "vx_comp", "vy_comp"), np.nan_to_num(new.velocity[owner]), atol=1e-4)
    np.testing.assert_array_equal(RADAR.col(out.radar, "z"), RADAR_Z)
    # The frame's own radar returns inside those footprints are gone; the rest stay.
    kept_old = out.radar[: pasted_rows[0]]
    assert not radar_in_footprints(kept_old, new).any()
    old_hit = radar_in_footprints(target.radar, new).any(axis=1)
    assert old_hit.sum() >= 3
    assert len(kept_old) == int((~old_hit).sum())

    lidar_only = GTPaste(db, GTPasteConfig(paste_radar=False))(target, np.random.default_rng(4))
    np.testing.assert_array_equal(lidar_only.radar, target.radar)
    np.testing.assert_array_equal(lidar_only.lidar, out.lidar)  # same draws, same LiDAR
    assert (lidar_only.gt.num_radar_pts[n0:] == 0).all()


def test_paste_config_checks_and_empty_draws(db, target):
    with pytest.raises(ValueError, match="not classes of the database"):
        GTPaste(db, GTPasteConfig(sample_groups={"unicorn": 3}))
    with pytest.raises(ValueError, match="integer >= 0"):
        GTPasteConfig(sample_groups={"car": -1})
    nothing = GTPaste(db, GTPasteConfig(sample_groups={"car": 2}))(target, np.random.default_rng(0))
    assert len(nothing.gt) == len(target.gt) and nothing.lidar is not target.lidar
    np.testing.assert_array_equal(nothing.lidar, target.lidar)
    a = GTPaste(db)(target, np.random.default_rng(8))
    b = GTPaste(db)(target, np.random.default_rng(8))
    np.testing.assert_array_equal(a.lidar, b.lidar)


def test_paste_then_global_augment_keeps_every_box_with_its_points(db, target):
    aug = GlobalAugment(AugmentConfig(), GTPaste(db))
    for seed in range(3):
        out = aug(target, np.random.default_rng(seed))
        b = out.gt.boxes
        assert len(b) > len(target.gt)
        got = count_points_in_boxes(out.lidar[:, :3], b.center, b.lwh, b.yaw)
        np.testing.assert_array_equal(got[: len(target.gt)], count_points_in_boxes(target.lidar[:, :3], target.gt.boxes.center, target.gt.boxes.lwh, target.gt.boxes.yaw))
        np.testing.assert_array_equal(got[len(target.gt) :], out.gt.num_lidar_pts[len(target.gt) :])
    # With paste switched off (the paper's last epochs) the same object pastes nothing.
    off = GlobalAugment(AugmentConfig(gt_paste=False), GTPaste(db))(target, np.random.default_rng(0))
    assert len(off.gt) == len(target.gt)
