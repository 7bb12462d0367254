"""Hard voxelization on hand-made points, and against a point-by-point reference walk."""

from __future__ import annotations

import dataclasses
import logging
import math

import pytest
import torch

from lirafusion.config import FusionMode, preset
from lirafusion.data.schema import FUSED, LIDAR, RADAR, RADAR_FLAG
from lirafusion.model.detector import build_detector
from lirafusion.model.inputs import Batch
from lirafusion.model.voxelize import grid_shape, voxelize, voxelize_batch

NUSCENES_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
UNIT = (1.0, 1.0, 1.0)
BOX = (0.0, 0.0, 0.0, 4.0, 3.0, 2.0)  # 4 x 3 x 2 unit voxels -> (D, H, W) = (2, 3, 4)


def pts(*rows):
    """Points with x, y, z and a 4th column that numbers them, so tests can see which were kept."""
    return torch.tensor([[*r, i] for i, r in enumerate(rows)], dtype=torch.float32)


def test_grid_shape():
    assert grid_shape((0.1, 0.1, 0.2), NUSCENES_RANGE) == (40, 1024, 1024)
    assert grid_shape((0.2, 0.2, 0.4), NUSCENES_RANGE) == (20, 512, 512)
    assert grid_shape((0.2, 0.2, 8.0), NUSCENES_RANGE) == (1, 512, 512)  # radar pillars
    assert grid_shape(UNIT, BOX) == (2, 3, 4)
    with pytest.raises(ValueError, match="voxel_size"):
        grid_shape((0.1, 0.0, 0.2), NUSCENES_RANGE)
    with pytest.raises(ValueError, match="point_range"):
        grid_shape(UNIT, (0, 0, 0, 1, -1, 1))


def test_coords_are_batch_z_y_x_and_range_is_half_open():
    points = pts(
        (0.0, 0.0, 0.0),  # the minimum corner is inside
        (3.5, 2.5, 1.5),
        (4.0, 1.0, 1.0),  # x == max is outside
        (-0.01, 1.0, 1.0),
        (1.0, 3.0, 1.0),
        (1.0, 1.0, 2.0),
        (float("nan"), 1.0, 1.0),
        (1.0, float("inf"), 1.0),
        (1.2, 2.7, 0.3),
    )
    v = voxelize(points, UNIT, BOX, max_points_per_voxel=4, max_voxels=100, batch_index=3)
    assert v.grid_shape == (2, 3, 4)
    assert v.coords.tolist() == [[3, 0, 0, 0], [3, 1, 2, 3], [3, 0, 2, 1]]
    assert v.num_points.tolist() == [1, 1, 1]
    assert v.points[:, 0, 3].tolist() == [0, 1, 8]  # which input point each voxel holds


def test_first_points_in_input_order_are_kept_and_rest_zero_padded():
    a, b = (0.5, 0.5, 0.5), (2.5, 1.5, 0.5)
    points = pts(a, b, a, a, b, a, a)
    v = voxelize(points, UNIT, BOX, max_points_per_voxel=3, max_voxels=10)
    assert v.points.shape == (2, 3, 4)
    assert v.num_points.tolist() == [3, 2]
    assert v.points[0, :, 3].tolist() == [0, 2, 3]
    assert v.points[1, :2, 3].tolist() == [1, 4]
    assert torch.equal(v.points[1, 2], torch.zeros(4))


def test_max_voxels_keeps_the_voxels_hit_first():
    a, b, c, d = (0.5, 0.5, 0.5), (1.5, 0.5, 0.5), (2.5, 0.5, 0.5), (3.5, 0.5, 0.5)
    points = pts(c, a, c, d, b, a)
    v = voxelize(points, UNIT, BOX, max_points_per_voxel=5, max_voxels=2)
    assert v.coords[:, 3].tolist() == [2, 0]  # c first, then a; d and b dropped
    assert v.num_points.tolist() == [2, 2]
    assert v.points[0, :2, 3].tolist() == [0, 2] and v.points[1, :2, 3].tolist() == [1, 5]


def reference_voxelize(points, voxel_size, point_range, max_points, max_voxels):
    """mmdet3d's hard voxelization, one point at a time."""
    shape = grid_shape(voxel_size, point_range)
    order, slots = [], {}
    for i, p in enumerate(points.double().tolist()):
        cell = [math.floor((p[a] - point_range[a]) / voxel_size[a]) for a in range(3)]
        if any(c < 0 or c >= n for c, n in zip(cell, shape[::-1])):
            continue
        key = (cell[2], cell[1], cell[0])
        if key not in slots:
            if len(order) == max_voxels:
                continue
            order.append(key)
            slots[key] = []
        if len(slots[key]) < max_points:
            slots[key].append(i)
    return order, slots


def test_matches_reference_walk_on_random_points():
    gen = torch.Generator().manual_seed(0)
    points = torch.rand(3000, 5, generator=gen) * torch.tensor([12.0, 10.0, 5.0, 1, 1]) - torch.tensor([6.0, 5.0, 2.5, 0, 0])
    points = torch.cat([points, points[:500]])  # repeats: several points per voxel, many duplicates
    size, box = (0.8, 0.7, 0.9), (-5.0, -4.0, -2.0, 5.0, 4.0, 2.0)
    order, slots = reference_voxelize(points, size, box, max_points=3, max_voxels=400)
    v = voxelize(points, size, box, max_points_per_voxel=3, max_voxels=400)
    assert [tuple(c) for c in v.coords[:, 1:].tolist()] == order
    assert v.num_points.tolist() == [len(slots[k]) for k in order]
    for row, key in enumerate(order):
        kept = slots[key]
        assert torch.equal(v.points[row, : len(kept)], points[kept])
        assert not v.points[row, len(kept):].any()


def test_deterministic():
    gen = torch.Generator().manual_seed(1)
    points = torch.randn(5000, 4, generator=gen) * 3
    first = voxelize(points, (0.5, 0.5, 0.5), (-4, -4, -4, 4, 4, 4), 4, 300)
    second = voxelize(points.clone(), (0.5, 0.5, 0.5), (-4, -4, -4, 4, 4, 4), 4, 300)
    for name in ("points", "num_points", "coords"):
        assert torch.equal(getattr(first, name), getattr(second, name))
    assert len(first) == 300


def test_batch_coords_and_per_sample_max_voxels():
    a, b, c = (0.5, 0.5, 0.5), (1.5, 0.5, 0.5), (2.5, 0.5, 0.5)
    samples = [pts(a, b, c), torch.zeros((0, 4)), pts(c, c), pts((9.0, 9.0, 9.0))]
    v = voxelize_batch(samples, UNIT, BOX, max_points_per_voxel=2, max_voxels=2)
    assert v.coords.tolist() == [[0, 0, 0, 0], [0, 0, 0, 1], [2, 0, 0, 2]]
    assert v.num_points.tolist() == [1, 1, 2]
    assert v.points.shape == (3, 2, 4) and v.grid_shape == (2, 3, 4)


def test_empty_and_bad_inputs():
    v = voxelize(torch.zeros((0, 5)), UNIT, BOX, 3, 10)
    assert v.points.shape == (0, 3, 5) and v.coords.shape == (0, 4) and v.num_points.shape == (0,)
    with pytest.raises(ValueError, match="x, y, z"):
        voxelize(torch.zeros((4, 2)), UNIT, BOX, 3, 10)
    with pytest.raises(ValueError, match="float"):
        voxelize(torch.zeros((4, 3), dtype=torch.int64), UNIT, BOX, 3, 10)
    with pytest.raises(ValueError, match="max_points_per_voxel"):
        voxelize(torch.zeros((4, 3)), UNIT, BOX, 0, 10)
    with pytest.raises(ValueError, match="same point columns"):
        voxelize_batch([torch.zeros((2, 4)), torch.zeros((2, 5))], UNIT, BOX, 3, 10)


# --- radar rows keep their slots and voxels (issue 11) -------------------------------------------


def reference_voxelize_reserved(points, radar, voxel_size, point_range, max_points, max_voxels):
    """The reservation rule one voxel at a time: radar points keep their slots (LiDAR fills at most
    max_points - radar points), radar-holding voxels are kept first over the cap; kept voxels in
    first-hit order, LiDAR slots before radar slots."""
    shape = grid_shape(voxel_size, point_range)
    first_hit, members = [], {}
    for i, p in enumerate(points.double().tolist()):
        cell = [math.floor((p[a] - point_range[a]) / voxel_size[a]) for a in range(3)]
        if any(c < 0 or c >= n for c, n in zip(cell, shape[::-1])):
            continue
        key = (cell[2], cell[1], cell[0])
        if key not in members:
            first_hit.append(key)
            members[key] = ([], [])
        members[key][int(radar[i])].append(i)
    with_radar = [k for k in first_hit if members[k][1]]
    chosen = set((with_radar + [k for k in first_hit if not members[k][1]])[:max_voxels])
    order = [k for k in first_hit if k in chosen]
    slots = {}
    for k in order:
        lidar, rad = members[k]
        rad = rad[:max_points]
        slots[k] = lidar[: max_points - len(rad)] + rad
    return order, slots


def test_radar_keeps_its_slots_in_a_voxel_full_of_lidar():
    a, b = (0.5, 0.5, 0.5), (2.5, 1.5, 0.5)
    points = pts(a, a, a, a, a, b, a, a)  # rows 6, 7 are radar in a voxel that 5 LiDAR points fill
    radar = torch.tensor([False] * 6 + [True] * 2)
    v = voxelize(points, UNIT, BOX, max_points_per_voxel=4, max_voxels=10, radar=radar)
    assert v.num_points.tolist() == [4, 1]
    assert v.points[0, :, 3].tolist() == [0, 1, 6, 7]  # the first 2 LiDAR points, then the radar
    assert (v.dropped_lidar_points, v.dropped_radar_points, v.dropped_voxels) == (3, 0, 0)
    plain = voxelize(points, UNIT, BOX, max_points_per_voxel=4, max_voxels=10)  # mmdet3d: the radar is lost
    assert plain.points[0, :, 3].tolist() == [0, 1, 2, 3] and plain.dropped_lidar_points == 3


def test_more_radar_than_a_voxel_holds_keeps_the_first_radar_points_and_counts_the_rest():
    a = (0.5, 0.5, 0.5)
    points = pts(a, a, a, a, a, a)
    radar = torch.tensor([False, True, True, False, True, True])  # the mask need not be stacked order
    v = voxelize(points, UNIT, BOX, max_points_per_voxel=3, max_voxels=10, radar=radar)
    assert v.points[0, :, 3].tolist() == [1, 2, 4]
    assert (v.dropped_lidar_points, v.dropped_radar_points) == (2, 1)


def test_over_the_voxel_cap_every_radar_point_survives_and_the_drops_are_counted():
    # A frame of 40 LiDAR voxels (cells 0..39 of an 8 x 6 grid, hit in that order, then 60 repeats),
    # and radar stacked after it: 3 returns in the LiDAR voxels hit last (cells 37-39) and 2 in a cell
    # of their own. A cap of 10 voxels (mmdet3d: the 10 hit first) would lose every radar return.
    size, box = (1.0, 1.0, 1.0), (0.0, 0.0, 0.0, 8.0, 6.0, 1.0)
    cells = torch.tensor([(x, y) for y in range(5) for x in range(8)], dtype=torch.float32)
    repeats = torch.randint(0, 40, (60,), generator=torch.Generator().manual_seed(4))
    lidar_xy = torch.cat([cells, cells[repeats]])
    radar_xy = torch.cat([cells[37:40], torch.tensor([[2.0, 5.0], [2.0, 5.0]])])
    xy = torch.cat([lidar_xy, radar_xy]) + 0.5
    points = torch.cat([xy, torch.full((105, 1), 0.5), torch.arange(105, dtype=torch.float32)[:, None]], 1)
    radar = torch.arange(105) >= 100
    v = voxelize(points, size, box, max_points_per_voxel=3, max_voxels=10, radar=radar)
    # Kept: the 4 radar voxels and the first 6 LiDAR-only ones, still in first-hit order.
    assert [(x, y) for _, _, y, x in v.coords.tolist()] == [(x, 0) for x in range(6)] + [(5, 4), (6, 4), (7, 4), (2, 5)]
    kept = v.points[..., 3][torch.arange(3)[None] < v.num_points[:, None]].long().tolist()
    assert set(range(100, 105)) <= set(kept)
    assert (v.dropped_radar_points, v.dropped_voxels) == (0, 31)
    assert v.dropped_lidar_points == 100 - (len(kept) - 5)
    order, slots = reference_voxelize_reserved(points, radar, size, box, 3, 10)
    assert [tuple(c) for c in v.coords[:, 1:].tolist()] == order
    assert v.num_points.tolist() == [len(slots[k]) for k in order]
    plain = voxelize(points, size, box, max_points_per_voxel=3, max_voxels=10)
    assert not (plain.points[..., 3] >= 100).any()  # without the reservation no radar return survives
    assert plain.dropped_lidar_points + plain.num_points.sum() == 105 and plain.dropped_radar_points == 0


def test_reserved_voxelization_matches_the_reference_on_random_points():
    gen = torch.Generator().manual_seed(2)
    points = torch.rand(3000, 5, generator=gen) * torch.tensor([12.0, 10.0, 5.0, 1, 1]) - torch.tensor([6.0, 5.0, 2.5, 0, 0])
    points = torch.cat([points, points[:500]])
    radar = torch.rand(3500, generator=gen) < 0.1  # interleaved, not only stacked after the LiDAR
    size, box = (0.8, 0.7, 0.9), (-5.0, -4.0, -2.0, 5.0, 4.0, 2.0)
    for max_points, max_voxels in ((3, 400), (2, 10_000), (4, 150)):
        order, slots = reference_voxelize_reserved(points, radar, size, box, max_points, max_voxels)
        v = voxelize(points, size, box, max_points_per_voxel=max_points, max_voxels=max_voxels, radar=radar)
        assert [tuple(c) for c in v.coords[:, 1:].tolist()] == order
        assert v.num_points.tolist() == [len(slots[k]) for k in order]
        for row, key in enumerate(order):
            assert torch.equal(v.points[row, : len(slots[key])], points[slots[key]])
            assert not v.points[row, len(slots[key]):].any()
        kept = {i for k in order for i in slots[k]}
        in_range = {i for k in reference_voxelize(points, size, box, 10**6, 10**6)[1].values() for i in k}
        assert v.dropped_radar_points == sum(1 for i in in_range - kept if radar[i])
        assert v.dropped_lidar_points == sum(1 for i in in_range - kept if not radar[i])


def test_lidar_only_and_radar_only_voxelize_exactly_as_mmdet3d():
    # Both caps hit: without radar rows (no mask or an all-False one) and with radar only (pillars)
    # the result is byte-identical to the plain rule, which the reference walk above checks.
    gen = torch.Generator().manual_seed(3)
    points = torch.rand(4000, 5, generator=gen) * torch.tensor([12.0, 10.0, 5.0, 1, 1]) - torch.tensor([6.0, 5.0, 2.5, 0, 0])
    size, box = (0.8, 0.7, 0.9), (-5.0, -4.0, -2.0, 5.0, 4.0, 2.0)
    plain = voxelize(points, size, box, 2, 300)
    assert plain.dropped_voxels > 0 and plain.dropped_lidar_points > 0 and plain.dropped_radar_points == 0
    for mask, as_radar in ((torch.zeros(4000, dtype=torch.bool), False), (torch.ones(4000, dtype=torch.bool), True)):
        v = voxelize(points, size, box, 2, 300, radar=mask)
        for name in ("points", "num_points", "coords"):
            assert torch.equal(getattr(v, name), getattr(plain, name))
        drops = (v.dropped_radar_points, v.dropped_lidar_points) if as_radar else (v.dropped_lidar_points, v.dropped_radar_points)
        assert drops == (plain.dropped_lidar_points, 0) and v.dropped_voxels == plain.dropped_voxels


def test_batch_sums_the_drops_and_logs_radar_drops_as_a_warning(caplog):
    a = (0.5, 0.5, 0.5)
    full = pts(a, a, a, a)
    with caplog.at_level(logging.DEBUG, logger="lirafusion.model.voxelize"):
        v = voxelize_batch([full, full], UNIT, BOX, 2, 10, radar=[torch.zeros(4, dtype=torch.bool)] * 2, what="test voxels")
        assert (v.dropped_lidar_points, v.dropped_radar_points) == (4, 0)
        assert [r.levelno for r in caplog.records] == [logging.DEBUG]
        caplog.clear()
        v = voxelize_batch([full, full], UNIT, BOX, 2, 10, radar=[torch.ones(4, dtype=torch.bool), torch.zeros(4, dtype=torch.bool)])
        assert (v.dropped_lidar_points, v.dropped_radar_points) == (2, 2)
        assert [r.levelno for r in caplog.records] == [logging.WARNING] and "dropped 2 radar points" in caplog.text
        caplog.clear()
        voxelize_batch([full], UNIT, BOX, 4, 10)
        assert not caplog.records  # nothing dropped, nothing said
    with pytest.raises(ValueError, match="bool row mask"):
        voxelize(full, UNIT, BOX, 2, 10, radar=torch.zeros(3, dtype=torch.bool))
    with pytest.raises(ValueError, match="1 radar masks for 2 samples"):
        voxelize_batch([full, full], UNIT, BOX, 2, 10, radar=[torch.zeros(4, dtype=torch.bool)])


def test_the_detector_reserves_radar_in_early_fusion_only():
    config = preset("tiny", "early")
    tight = dataclasses.replace(config.lidar.voxel, max_voxels_train=5, max_voxels_test=5)
    config = dataclasses.replace(config, lidar=dataclasses.replace(config.lidar, voxel=tight))
    lidar = torch.zeros((40, len(LIDAR)))
    lidar[:, 0] = torch.arange(40) * 0.2 + 0.1  # 40 voxels along x
    lidar[:, 2] = 0.1
    radar = torch.zeros((2, len(RADAR)))
    radar[:, 0], radar[:, 2] = 7.5, 0.1  # in the 38th LiDAR voxel
    batch = Batch([lidar], [radar])
    early = build_detector(config).eval()
    vox = early.voxelize_lidar(early.lidar_points(batch))
    assert len(vox) == 5 and vox.dropped_radar_points == 0 and vox.dropped_voxels == 35
    assert int((vox.points[..., FUSED.index("sensor_flag")] == RADAR_FLAG).sum()) == 2
    lo = build_detector(dataclasses.replace(config, fusion=dataclasses.replace(config.fusion, mode=FusionMode.LO))).eval()
    plain = lo.voxelize_lidar(lo.lidar_points(batch))
    assert torch.equal(plain.points, voxelize(lidar, tight.voxel_size, config.input.point_range, tight.max_points_per_voxel, 5).points)
