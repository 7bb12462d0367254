"""Hard voxelization (mmdet3d semantics), vectorized with sort/unique on linear voxel keys.

A point at (x, y, z) falls in voxel floor((p - range_min) / voxel_size) per axis; points outside the
range are dropped. Each voxel keeps its FIRST `max_points_per_voxel` points in input order, and if
more than `max_voxels` voxels are hit, the ones first hit in input order are kept (mmdet3d's
hard_voxelize walks the points in order and stops opening voxels at the limit). Voxels come out in
the order they were first hit, so the result is deterministic for a given point order.

Radar rows are few, and in early fusion's stacked points (docs/design.md §1) they come after every
LiDAR row, so under those rules a voxel full of LiDAR or a frame over the voxel cap would lose them
first. Rows marked `radar` therefore keep their slots: a voxel's LiDAR points fill at most
max_points - (its radar points), and over the cap the voxels holding radar are kept first. Without
radar rows (or with radar only) this is exactly the rule above. What the caps drop is counted in
`Voxels` and logged per batch; points outside the range are not counted (the range is the field of
view, not a cap).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch

from lirafusion import native
from lirafusion.data.schema import FUSED, LIDAR, RADAR

log = logging.getLogger(__name__)

Triple = tuple[int, int, int]

# Every point layout the model sees starts with x, y, z (lirafusion.data.schema).
XYZ_COLUMNS = FUSED.indices("x", "y", "z")
assert XYZ_COLUMNS == LIDAR.indices("x", "y", "z") == RADAR.indices("x", "y", "z") == [0, 1, 2]


@dataclass
class Voxels:
    """Voxelized points of one or more samples."""

    points: torch.Tensor  # (V, P, C) points per voxel, zero-padded (P = max_points_per_voxel)
    num_points: torch.Tensor  # (V,) int64, 1..P
    coords: torch.Tensor  # (V, 4) int64: batch, z, y, x
    grid_shape: Triple  # (D, H, W)
    # What max_points_per_voxel / max_voxels dropped (in-range points and voxels).
    dropped_lidar_points: int = 0
    dropped_radar_points: int = 0
    dropped_voxels: int = 0

    def __len__(self) -> int:
        return self.coords.shape[0]


def _check_geometry(voxel_size, point_range) -> tuple[tuple[float, float, float], tuple[float, ...]]:
    voxel_size = tuple(float(v) for v in voxel_size)
    point_range = tuple(float(v) for v in point_range)
    if len(voxel_size) != 3 or any(not v > 0 for v in voxel_size):
        raise ValueError(f"voxel_size must be three positive (x, y, z) sizes in metres, got {voxel_size}")
    if len(point_range) != 6 or any(not point_range[i + 3] > point_range[i] for i in range(3)):
        raise ValueError(f"point_range must be (x_min, y_min, z_min, x_max, y_max, z_max) with max > min, got {point_range}")
    return voxel_size, point_range  # type: ignore[return-value]


def grid_shape(voxel_size: tuple[float, float, float], point_range: tuple[float, ...]) -> Triple:
    """(D, H, W) = (z, y, x) voxel counts, round((max - min) / size) as mmdet3d's Voxelization does.

    Rounding (not flooring) keeps 102.4 / 0.1 at 1024 despite floating point. SECOND's sparse
    encoder runs on one extra z layer (41 for nuScenes): see sparse_encoder.second_sparse_shape.
    """
    voxel_size, point_range = _check_geometry(voxel_size, point_range)
    xyz = [round((point_range[i + 3] - point_range[i]) / voxel_size[i]) for i in range(3)]
    if any(n < 1 for n in xyz):
        raise ValueError(f"voxel_size {voxel_size} is larger than point_range {point_range}")
    return (xyz[2], xyz[1], xyz[0])


def voxelize(
    points: torch.Tensor,
    voxel_size: tuple[float, float, float],
    point_range: tuple[float, ...],
    max_points_per_voxel: int,
    max_voxels: int,
    batch_index: int = 0,
    radar: torch.Tensor | None = None,
) -> Voxels:
    """Hard-voxelize one sample's (N, C) points (x, y, z first); see the module docstring.

    `radar`: (N,) bool, the rows that are radar returns (None: none are).
    """
    if points.dim() != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be (N, C >= 3) with x, y, z first, got shape {tuple(points.shape)}")
    if not points.is_floating_point():
        raise ValueError(f"points must be a float tensor, got {points.dtype}")
    if max_points_per_voxel < 1 or max_voxels < 1:
        raise ValueError(f"max_points_per_voxel and max_voxels must be >= 1, got {max_points_per_voxel}, {max_voxels}")
    if radar is not None and (radar.dtype != torch.bool or radar.shape != points.shape[:1]):
        raise ValueError(f"radar must be a ({points.shape[0]},) bool row mask, got {radar.dtype} of shape {tuple(radar.shape)}")
    voxel_size, point_range = _check_geometry(voxel_size, point_range)
    shape = grid_shape(voxel_size, point_range)
    device = points.device
    n_channels = points.shape[1]
    cap = max_points_per_voxel
    if device.type == "cpu" and native.available():
        # The same rules in two linear passes (lirafusion/native/sparse_ops.cpp; tests/test_voxelize.py
        # holds both paths equal).
        out, counts, zyx, dropped = torch.ops.lirafusion.hard_voxelize(
            points, list(voxel_size), list(point_range), list(shape), cap, max_voxels, radar)
        coords = torch.cat([torch.full((zyx.shape[0], 1), batch_index, dtype=torch.int64), zyx], dim=1)
        lidar, radar_lost, voxels_lost = dropped.tolist()
        return Voxels(out, counts, coords, shape, dropped_lidar_points=lidar, dropped_radar_points=radar_lost,
                      dropped_voxels=voxels_lost)
    return _voxelize_torch(points, voxel_size, point_range, shape, cap, max_voxels, batch_index, radar)


def _voxelize_torch(points: torch.Tensor, voxel_size, point_range, shape: Triple, cap: int, max_voxels: int,
                    batch_index: int, radar: torch.Tensor | None) -> Voxels:
    """The reference implementation (also the GPU path): sort by voxel key, then group."""
    device = points.device
    n_channels = points.shape[1]

    # In float64, so that which voxel a point lands in does not hinge on float32 rounding of (p - min) / size.
    xyz = points[:, XYZ_COLUMNS].double()
    rel = (xyz - torch.tensor(point_range[:3], dtype=torch.float64, device=device)) / torch.tensor(
        voxel_size, dtype=torch.float64, device=device
    )
    grid_xyz = torch.tensor(shape[::-1], dtype=torch.float64, device=device)
    # Comparisons on floats also drop NaN / inf points.
    inside = ((rel >= 0) & (rel < grid_xyz)).all(1)
    point_rows = torch.nonzero(inside).squeeze(1)  # ascending = input order
    cell = torch.floor(rel[point_rows]).long()  # (n, 3) x, y, z; rel < grid keeps it below the top edge
    _, h, w = shape
    keys = (cell[:, 2] * h + cell[:, 1]) * w + cell[:, 0]
    n = keys.shape[0]

    if n == 0:
        return Voxels(
            points.new_zeros((0, cap, n_channels)),
            torch.zeros(0, dtype=torch.int64, device=device),
            torch.zeros((0, 4), dtype=torch.int64, device=device),
            shape,
        )

    # One stable sort by key groups the points per voxel and keeps input order inside each group, so a
    # point's place in its group gives its slot. Tagging the key with the sensor (radar rows only)
    # puts a voxel's LiDAR points before its radar points, each in input order.
    if radar is None:
        sorted_keys, perm = torch.sort(keys, stable=True)
    else:
        tagged, perm = torch.sort(keys * 2 + radar[point_rows], stable=True)
        sorted_keys, radar_sorted = tagged >> 1, (tagged & 1).bool()
    starts_group = torch.ones_like(sorted_keys, dtype=torch.bool)
    starts_group[1:] = sorted_keys[1:] != sorted_keys[:-1]
    group_start = torch.nonzero(starts_group).squeeze(1)  # (U,) positions in the sorted order
    n_groups = group_start.shape[0]
    group_of = torch.cumsum(starts_group, 0) - 1  # sorted position -> group
    place = torch.arange(n, device=device) - group_start[group_of]
    group_size = torch.diff(group_start, append=group_start.new_tensor([n]))
    if radar is None:
        fits, slot, counts = place < cap, place, group_size.clamp(max=cap)
        first_hit = perm[group_start]  # a group's first element is its earliest point
    else:
        n_radar = torch.zeros(n_groups, dtype=torch.int64, device=device).index_add_(0, group_of, radar_sorted.long())
        n_lidar = group_size - n_radar
        # Radar keeps its slots; LiDAR fills what is left (all of them in a voxel without radar).
        radar_kept = n_radar.clamp(max=cap)
        lidar_kept = torch.minimum(n_lidar, cap - radar_kept)
        radar_place = place - n_lidar[group_of]  # a radar point's place among its voxel's radar points
        lidar_kept_at = lidar_kept[group_of]
        fits = torch.where(radar_sorted, radar_place < cap, place < lidar_kept_at)
        slot = torch.where(radar_sorted, lidar_kept_at + radar_place, place)
        counts = lidar_kept + radar_kept
        # A voxel's first hit is its earliest point, LiDAR or radar (the sort put its LiDAR first).
        first_hit = torch.full((n_groups,), n, dtype=torch.int64, device=device).scatter_reduce_(0, group_of, perm, "amin")

    # Renumber voxels by first hit and keep max_voxels of them.
    by_first_hit = torch.argsort(first_hit)
    n_voxels = min(n_groups, max_voxels)
    if n_groups > max_voxels and radar is not None:
        # Over the cap: voxels holding radar first, then LiDAR-only ones by first hit; the kept
        # voxels still come out in first-hit order.
        holds_radar = n_radar[by_first_hit] > 0
        order = torch.cat([torch.nonzero(holds_radar).squeeze(1), torch.nonzero(~holds_radar).squeeze(1)])
        kept_groups = by_first_hit[torch.sort(order[:n_voxels]).values]
    else:
        kept_groups = by_first_hit[:n_voxels]
    voxel_of_group = torch.full((n_groups,), n_voxels, dtype=torch.int64, device=device)
    voxel_of_group[kept_groups] = torch.arange(n_voxels, device=device)
    voxel = voxel_of_group[group_of]
    keep = (voxel < n_voxels) & fits

    out = points.new_zeros((n_voxels, cap, n_channels))
    out[voxel[keep], slot[keep]] = points[point_rows[perm[keep]]]
    voxel_keys = sorted_keys[group_start[kept_groups]]
    x = voxel_keys % w
    y = (voxel_keys // w) % h
    z = voxel_keys // (w * h)
    coords = torch.stack([torch.full_like(z, batch_index), z, y, x], dim=1)
    if radar is None:
        kept, radar_total, radar_in = int(keep.sum()), 0, 0
    else:  # one device sync for the three counts
        kept, radar_total, radar_in = torch.stack([keep.sum(), radar_sorted.sum(), (keep & radar_sorted).sum()]).tolist()
    return Voxels(
        out, counts[kept_groups], coords, shape,
        dropped_lidar_points=(n - radar_total) - (kept - radar_in),
        dropped_radar_points=radar_total - radar_in,
        dropped_voxels=n_groups - n_voxels,
    )


def voxelize_batch(
    points_list: list[torch.Tensor],
    voxel_size: tuple[float, float, float],
    point_range: tuple[float, ...],
    max_points_per_voxel: int,
    max_voxels: int,
    radar: list[torch.Tensor] | None = None,
    what: str = "voxels",
) -> Voxels:
    """Voxelize each sample (max_voxels per sample, as mmdet3d) and concatenate; coords[:, 0] = sample index.

    `radar`: per sample, the (N_i,) bool mask of its radar rows (None: no radar rows). Drops are
    summed over the batch and logged under `what`: a warning when radar points were lost (the
    reservation leaves only a voxel or frame with more radar than the caps hold), debug otherwise.
    """
    if len(points_list) == 0:
        raise ValueError("voxelize_batch needs at least one sample")
    channels = {p.shape[1] if p.dim() == 2 else None for p in points_list}
    if len(channels) != 1:
        raise ValueError(f"all samples must have the same point columns, got column counts {sorted(map(str, channels))}")
    if radar is not None and len(radar) != len(points_list):
        raise ValueError(f"{len(radar)} radar masks for {len(points_list)} samples")
    parts = [
        voxelize(p, voxel_size, point_range, max_points_per_voxel, max_voxels, batch_index=i,
                 radar=None if radar is None else radar[i])
        for i, p in enumerate(points_list)
    ]
    vox = Voxels(
        torch.cat([v.points for v in parts]),
        torch.cat([v.num_points for v in parts]),
        torch.cat([v.coords for v in parts]),
        parts[0].grid_shape,
        dropped_lidar_points=sum(v.dropped_lidar_points for v in parts),
        dropped_radar_points=sum(v.dropped_radar_points for v in parts),
        dropped_voxels=sum(v.dropped_voxels for v in parts),
    )
    if vox.dropped_radar_points or vox.dropped_lidar_points or vox.dropped_voxels:
        level = logging.WARNING if vox.dropped_radar_points else logging.DEBUG
        log.log(level, "%s: the caps (%d voxels per sample, %d points per voxel) dropped %d radar points, "
                "%d LiDAR points and %d voxels in a batch of %d", what, max_voxels, max_points_per_voxel,
                vox.dropped_radar_points, vox.dropped_lidar_points, vox.dropped_voxels, len(points_list))
    return vox
