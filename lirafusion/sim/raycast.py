"""Vectorized ray casting against the ground plane and upright oriented boxes (the world's solids).

Everything solid in the simulated world is an upright box (yaw only): object parts, kerbs, façades,
poles, crowns of trees. A LiDAR sweep is a regular grid of rays (elevation rows x azimuth columns in
the sensor frame), so instead of testing every ray against every box we find, per box, the block
of rows and columns its silhouette can cover and slab-test only those (ray, box) pairs. The cost is
proportional to the solid angle the boxes cover, not to their number.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Owner codes of solids that do not belong to an agent.
STATIC_OWNER = -1  # scene structure
EGO_OWNER = -2  # the ego vehicle's own body (the LiDAR sees its roof, as in real nuScenes sweeps)
# Hit codes of rays that hit no solid.
HIT_GROUND = -1
HIT_NONE = -2
HIT_SELF = -3  # the sensor's own vehicle (a `prior` hit of cast_grid)

# Rows/columns are widened by this much around a box's computed silhouette. Azimuths come exactly
# from the corners in the sensor frame (a float32 safety margin is enough); the elevation bound takes
# horizontal distances in the world frame while the LIDAR_TOP mount is tilted ~1.4 deg (calibrated_sensor
# table), which moves elevations by well under half a degree at the distances that matter.
# test_sim_raycast checks the culled cast against brute force.
_AZIMUTH_MARGIN_RAD = np.radians(0.2)
_ELEVATION_MARGIN_RAD = np.radians(0.75)



@dataclass
class Solids:
    """Upright boxes in the world frame. `half` is the half extent along the box's own x (heading), y, z."""

    center: np.ndarray  # (B, 3) float64
    half: np.ndarray  # (B, 3) float64
    yaw: np.ndarray  # (B,) float64
    reflectance: np.ndarray  # (B,) float32 diffuse reflectance at 905 nm (LiDAR); > 1 marks a retroreflector
    material: np.ndarray  # (B,) int16, a world.Material
    owner: np.ndarray  # (B,) int32: agent index, STATIC_OWNER or EGO_OWNER

    def __len__(self) -> int:
        return len(self.center)

    @classmethod
    def empty(cls) -> "Solids":
        return cls(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.float32), np.zeros(0, np.int16),
                   np.zeros(0, np.int32))

    @classmethod
    def concat(cls, parts: list["Solids"]) -> "Solids":
        parts = [p for p in parts if len(p)]
        if not parts:
            return cls.empty()
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                     ("center", "half", "yaw", "reflectance", "material", "owner")))

    def select(self, mask: np.ndarray) -> "Solids":
        return Solids(self.center[mask], self.half[mask], self.yaw[mask], self.reflectance[mask], self.material[mask],
                      self.owner[mask])

    def corners(self) -> np.ndarray:
        """(B, 8, 3) world corners."""
        sx = np.array([1, 1, -1, -1, 1, 1, -1, -1], np.float64)
        sy = np.array([1, -1, -1, 1, 1, -1, -1, 1], np.float64)
        sz = np.array([-1, -1, -1, -1, 1, 1, 1, 1], np.float64)
        lx = sx[None] * self.half[:, :1]
        ly = sy[None] * self.half[:, 1:2]
        c, s = np.cos(self.yaw)[:, None], np.sin(self.yaw)[:, None]
        x = lx * c - ly * s + self.center[:, :1]
        y = lx * s + ly * c + self.center[:, 1:2]
        z = sz[None] * self.half[:, 2:3] + self.center[:, 2:3]
        return np.stack([x, y, z], axis=-1)


@dataclass(frozen=True)
class RayGrid:
    """A spinning sensor's rays in its own frame: rows by elevation (ascending), columns by azimuth."""

    elevations: np.ndarray  # (n_rows,) rad, ascending
    n_cols: int  # azimuth steps per revolution; column j looks at azimuth 2*pi*j/n_cols

    @property
    def n_rows(self) -> int:
        return len(self.elevations)

    def directions(self) -> np.ndarray:
        """(n_cols * n_rows, 3) float32 unit directions in firing order: column by column (one azimuth
        step fires every laser), ray = col * n_rows + row."""
        az = 2 * np.pi * np.arange(self.n_cols)[:, None] / self.n_cols
        el = self.elevations[None, :]
        d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el) * np.ones_like(az)], axis=-1)
        return d.reshape(-1, 3).astype(np.float32)

    def ray_index(self, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        return col * self.n_rows + row


@dataclass
class RayHits:
    t: np.ndarray  # (R,) float32 distance along the unit ray; inf where nothing was hit
    solid: np.ndarray  # (R,) int32 index into the solids, HIT_GROUND or HIT_NONE
    cos_incidence: np.ndarray  # (R,) float32 |cos| of the angle between ray and surface normal


def _slab(o_loc: np.ndarray, d_loc: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray/box slab test in box coordinates for P pairs: (t_near, t_far, axis of the entry face)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(np.abs(d_loc) < 1e-12, np.float32(1e-12), d_loc)
    t1 = (-half - o_loc) * inv
    t2 = (half - o_loc) * inv
    tmin = np.minimum(t1, t2)
    tmax = np.maximum(t1, t2)
    axis = tmin.argmax(axis=1)
    t_near = np.take_along_axis(tmin, axis[:, None], axis=1)[:, 0]
    t_far = tmax.min(axis=1)
    return t_near, t_far, axis


def _to_local(points: np.ndarray, solids: Solids, idx: np.ndarray) -> np.ndarray:
    """World points (P, 3) into the local frames of solids idx (P,)."""
    d = points - solids.center[idx]
    c, s = np.cos(solids.yaw[idx]), np.sin(solids.yaw[idx])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)


def cast_grid(
    origin: np.ndarray,
    sensor_to_world: np.ndarray,
    grid: RayGrid,
    dirs_sensor: np.ndarray,
    solids: Solids,
    max_range: float,
    ground_z: float = 0.0,
    first_row: int = 0,
    prior: RayHits | None = None,
) -> RayHits:
    """Cast every ray of a spinning sensor at `origin` (world) with rotation `sensor_to_world` (3x3).

    Returns the nearest hit per ray among the ground plane z = ground_z, the solids and `prior` (hits
    fixed in the sensor frame, e.g. the sensor's own vehicle). Rows below `first_row` are known to be
    blocked by `prior` all round and are not tested against the solids.
    """
    origin = np.asarray(origin, dtype=np.float64)
    rot = np.asarray(sensor_to_world, dtype=np.float64)
    dirs_w = dirs_sensor @ rot.T.astype(np.float32)
    dx, dy, dz = (np.ascontiguousarray(dirs_w[:, k]) for k in range(3))
    n_rays = len(dirs_w)
    if prior is not None:
        t_best, solid_best, cos_best = prior.t.copy(), prior.solid.copy(), prior.cos_incidence.copy()
    else:
        t_best = np.full(n_rays, np.inf, np.float32)
        solid_best = np.full(n_rays, HIT_NONE, np.int32)
        cos_best = np.zeros(n_rays, np.float32)

    # Ground plane.
    down = dz < -1e-6
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = np.where(down, np.float32(ground_z - origin[2]) / dz, np.float32(np.inf))
    ok = down & (tg <= max_range) & (tg < t_best)
    t_best[ok] = tg[ok]
    solid_best[ok] = HIT_GROUND
    cos_best[ok] = -dz[ok]

    if len(solids):
        dist_c = np.linalg.norm(solids.center - origin, axis=1)
        near = np.flatnonzero(dist_c - np.linalg.norm(solids.half, axis=1) < max_range)
        if len(near):
            _cast_boxes(origin, rot, grid, dx, dy, dz, solids, near, first_row, t_best, solid_best, cos_best)
    return RayHits(t_best, solid_best, cos_best)


def _cast_boxes(origin, rot, grid, dx, dy, dz, solids, near, first_row, t_best, solid_best, cos_best) -> None:
    sub = solids.select(near)
    nb = len(sub)
    corners_s = (sub.corners() - origin) @ rot  # (B, 8, 3) in the sensor frame
    center_s = (sub.center - origin) @ rot
    az_c = np.arctan2(center_s[:, 1], center_s[:, 0])
    daz = (np.arctan2(corners_s[..., 1], corners_s[..., 0]) - az_c[:, None] + np.pi) % (2 * np.pi) - np.pi
    az_lo = az_c + daz.min(axis=1) - _AZIMUTH_MARGIN_RAD
    az_hi = az_c + daz.max(axis=1) + _AZIMUTH_MARGIN_RAD

    # The sensor in each box's frame, and the horizontal distance to the footprint.
    q = _to_local(np.broadcast_to(origin, (nb, 3)).copy(), sub, np.arange(nb))
    d_min = np.hypot(np.maximum(np.abs(q[:, 0]) - sub.half[:, 0], 0.0), np.maximum(np.abs(q[:, 1]) - sub.half[:, 1], 0.0))
    d_max = np.hypot(corners_s[..., 0], corners_s[..., 1]).max(axis=1)
    inside = d_min < 1e-6  # the sensor is above/below the footprint: every azimuth
    inside_3d = inside & (np.abs(q[:, 2]) <= sub.half[:, 2])  # ... or in the box: every ray

    z_lo = corners_s[..., 2].min(axis=1)
    z_hi = corners_s[..., 2].max(axis=1)
    el_hi = np.arctan2(z_hi, np.where(z_hi > 0, d_min, d_max))
    el_lo = np.arctan2(z_lo, np.where(z_lo < 0, d_min, d_max))
    row0 = np.searchsorted(grid.elevations, el_lo - _ELEVATION_MARGIN_RAD)
    row1 = np.searchsorted(grid.elevations, el_hi + _ELEVATION_MARGIN_RAD)
    row0 = np.maximum(np.where(inside_3d, 0, row0), first_row)
    row1 = np.where(inside_3d, grid.n_rows, row1)

    step = 2 * np.pi / grid.n_cols
    col0 = np.floor(az_lo / step).astype(np.int64)
    ncol = np.floor(az_hi / step).astype(np.int64) - col0 + 1
    full = inside | (ncol >= grid.n_cols)
    col0 = np.where(full, 0, col0) % grid.n_cols
    ncol = np.where(full, grid.n_cols, ncol)
    nrow = np.maximum(row1 - row0, 0)

    n_pairs = nrow * ncol
    total = int(n_pairs.sum())
    if total == 0:
        return
    # Pairs are generated box by box, so per-box values spread with np.repeat (cheaper than gathers).
    k = np.arange(total, dtype=np.int64) - np.repeat(np.cumsum(n_pairs) - n_pairs, n_pairs)
    nc = np.repeat(ncol, n_pairs)
    ray = grid.ray_index(np.repeat(row0, n_pairs) + k // nc, (np.repeat(col0, n_pairs) + k % nc) % grid.n_cols)
    del k, nc
    c = np.repeat(np.cos(sub.yaw).astype(np.float32), n_pairs)
    s = np.repeat(np.sin(sub.yaw).astype(np.float32), n_pairs)
    rx, ry, rz = dx[ray], dy[ray], dz[ray]
    d_loc = (c * rx + s * ry, c * ry - s * rx, rz)
    del rx, ry, c, s
    q32 = q.astype(np.float32)
    h32 = sub.half.astype(np.float32)
    t_near = np.full(total, -np.inf, np.float32)
    t_far = np.full(total, np.inf, np.float32)
    tiny = np.float32(1e-12)
    for a in range(3):
        d = d_loc[a]
        inv = np.float32(1.0) / np.where(np.abs(d) < tiny, tiny, d)
        o = np.repeat(q32[:, a], n_pairs)
        h = np.repeat(h32[:, a], n_pairs)
        t1 = (-h - o) * inv
        t2 = (h - o) * inv
        np.maximum(t_near, np.minimum(t1, t2), out=t_near)
        np.minimum(t_far, np.maximum(t1, t2), out=t_far)
    hit = np.flatnonzero((t_near <= t_far) & (t_near > 0) & (t_near < t_best[ray]))
    if not len(hit):
        return
    ray, t_near = ray[hit], t_near[hit]
    box = np.repeat(np.arange(nb), n_pairs)[hit]
    # Nearest hit per ray.
    np.minimum.at(t_best, ray, t_near)
    win = t_near == t_best[ray]
    ray, box = ray[win], box[win]
    solid_best[ray] = near[box]
    # Cosine of incidence: the component of the ray along the normal of the face it entered.
    dl = np.stack([d_loc[a][hit][win] for a in range(3)], axis=1)
    o_hit = q32[box] + t_best[ray][:, None] * dl
    face = np.abs(np.abs(o_hit) - h32[box]).argmin(axis=1)
    cos_best[ray] = np.abs(np.take_along_axis(dl, face[:, None], axis=1)[:, 0])


# Solids.corners' signs of the four lower corners (the footprint).
_FOOT_SX = np.array([1.0, 1.0, -1.0, -1.0])
_FOOT_SY = np.array([1.0, -1.0, -1.0, 1.0])


def segments_blocked(
    origin: np.ndarray, end: np.ndarray, solids: Solids, skip_owner: np.ndarray, shrink: float = 0.05
) -> np.ndarray:
    """Which straight segments origin -> end (S, 3) pass through a solid; (S,) int32 blocker index or -1.

    Solids owned by `skip_owner` (S,) are ignored for that segment (a point on an object's surface is
    not occluded by the object itself). Segments stop `shrink` metres short of their end. Candidate
    pairs come from each solid's azimuth interval and nearest distance seen from the origin.
    """
    end = np.asarray(end, dtype=np.float64).reshape(-1, 3)
    return segments_blocked_batch(np.asarray(origin, dtype=np.float64).reshape(1, 3), end, np.zeros(len(end), np.int64),
                                  [solids], skip_owner, shrink)


def segments_blocked_batch(
    origins: np.ndarray, end: np.ndarray, seg_view: np.ndarray, solids: list[Solids], skip_owner: np.ndarray,
    shrink: float = 0.05,
) -> np.ndarray:
    """`segments_blocked` of several views at once: segment i runs from origins[seg_view[i]] (seg_view sorted) to
    end[i] among the view's `solids[seg_view[i]]`; (S,) int32 blocker index within that view's solids, or -1.
    Every quantity is the single view's own elementwise one (the view's origin per segment and per solid), the
    candidate pairs a superset of each view's own, and a segment's blocker the maximum over its hits, so each
    view gets what `segments_blocked` alone gives it."""
    origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    end = np.asarray(end, dtype=np.float64).reshape(-1, 3)
    nv, n = len(origins), len(end)
    out = np.full(n, -1, np.int32)
    sizes = np.array([len(sv) for sv in solids], np.int64)
    if n == 0 or not sizes.sum():
        return out
    vec = end - origins[seg_view]
    length = np.linalg.norm(vec, axis=1)
    unit = vec / np.maximum(length, 1e-9)[:, None]
    t_stop = np.maximum(length - shrink, 0.0)
    seg_az = np.arctan2(vec[:, 1], vec[:, 0])
    seg_r = np.hypot(vec[:, 0], vec[:, 1])

    # Only solids nearer than the farthest segment end of their view can block anything.
    r_max = np.full(nv, -np.inf)
    np.maximum.at(r_max, seg_view, seg_r)
    all_solids = Solids.concat(list(solids))
    s_view = np.repeat(np.arange(nv), sizes)
    o_sol = origins[s_view]
    reach = (np.hypot(all_solids.center[:, 0] - o_sol[:, 0], all_solids.center[:, 1] - o_sol[:, 1])
             - np.hypot(all_solids.half[:, 0], all_solids.half[:, 1]))
    keep = np.flatnonzero(reach < r_max[s_view])
    if not len(keep):
        return out
    local = (keep - np.repeat(np.cumsum(sizes) - sizes, sizes)[keep]).astype(np.int32)  # index in its view's solids
    kv, ko = s_view[keep], o_sol[keep]
    sol = all_solids.select(keep)
    half, center = sol.half, sol.center
    # The footprint's corners relative to the origin and the origin in each box's frame: the expressions
    # of Solids.corners (its four lower corners, x and y) and _to_local, with one cos and sin per box.
    c, s = np.cos(sol.yaw)[:, None], np.sin(sol.yaw)[:, None]
    lx = _FOOT_SX * half[:, :1]
    ly = _FOOT_SY * half[:, 1:2]
    cx = lx * c - ly * s + center[:, :1] - ko[:, :1]
    cy = lx * s + ly * c + center[:, 1:2] - ko[:, 1:2]
    az_c = np.arctan2(center[:, 1] - ko[:, 1], center[:, 0] - ko[:, 0])
    daz = (np.arctan2(cy, cx) - az_c[:, None] + np.pi) % (2 * np.pi) - np.pi
    lo, hi = daz.min(axis=1) - 1e-3, daz.max(axis=1) + 1e-3
    d = ko - center
    c, s = c[:, 0], s[:, 0]
    q = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
    d_min = np.hypot(np.maximum(np.abs(q[:, 0]) - half[:, 0], 0.0), np.maximum(np.abs(q[:, 1]) - half[:, 1], 0.0))
    around = d_min < 1e-6  # the origin is over the footprint: any azimuth
    si, bi = _azimuth_pairs(seg_az, seg_view, az_c, lo, hi, around, kv, nv)
    # The candidate test itself, per pair, the same expressions as over the dense (segment, solid) table.
    rel = (seg_az[si] - az_c[bi] + np.pi) % (2 * np.pi) - np.pi
    cand = ((rel >= lo[bi]) & (rel <= hi[bi])) | around[bi]
    cand &= d_min[bi] < seg_r[si]
    cand &= sol.owner[bi] != skip_owner[si]
    si, bi = si[cand], bi[cand]
    if not len(si):
        return out
    o_loc = q[bi]
    c, s = c[bi], s[bi]
    u = unit[si]
    d_loc = np.stack([c * u[:, 0] + s * u[:, 1], -s * u[:, 0] + c * u[:, 1], u[:, 2]], axis=1)
    # _slab's interval without its entry axis: t_near is the row maximum (the value at the argmax). The
    # guarded divisor keeps |1 / d| <= 1e12, so float64 neither divides by zero nor overflows here.
    h = half[bi]
    inv = 1.0 / np.where(np.abs(d_loc) < 1e-12, np.float32(1e-12), d_loc)
    t1 = (-h - o_loc) * inv
    t2 = (h - o_loc) * inv
    t_near = np.minimum(t1, t2).max(axis=1)
    t_far = np.maximum(t1, t2).min(axis=1)
    hit = (t_near <= t_far) & (t_far > 0) & (t_near < t_stop[si])
    # A segment through several solids reports the last one (the highest index), as the table's row order did.
    np.maximum.at(out, si[hit], local[bi[hit]])
    return out


# Margin (rad) of the azimuth pre-selection in _azimuth_pairs over the exact per-pair test: far above the
# ~1e-15 rad by which (a - b + pi) % 2pi - pi and a - b + 2 pi k can differ in float64.
_PAIR_MARGIN_RAD = 1e-6


# Views' azimuths are kept apart in _azimuth_pairs' one sorted array by this stride (rad): far beyond the
# +-3 pi its queries span.
_VIEW_AZIMUTH_STRIDE = 100.0


def _azimuth_pairs(seg_az: np.ndarray, seg_view: np.ndarray, az_c: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                   around: np.ndarray, sol_view: np.ndarray, n_views: int) -> tuple[np.ndarray, np.ndarray]:
    """(segment, solid) index pairs of the same view whose segment azimuth can fall in the solid's interval
    az_c + [lo, hi] (mod 2 pi), every segment of its view for solids `around` the origin: a superset of the
    pairs the exact test keeps, found by binary search over the sorted azimuths (each view's shifted by its
    own multiple of _VIEW_AZIMUTH_STRIDE) instead of a dense (segments x solids) table."""
    key = seg_az + _VIEW_AZIMUTH_STRIDE * seg_view
    order = np.argsort(key, kind="stable")
    sorted_az = key[order]
    shift = 2 * np.pi * np.arange(-1, 2)
    base = (_VIEW_AZIMUTH_STRIDE * sol_view)[:, None] + shift
    start = np.searchsorted(sorted_az, (az_c + lo - _PAIR_MARGIN_RAD)[:, None] + base, side="left")
    stop = np.searchsorted(sorted_az, (az_c + hi + _PAIR_MARGIN_RAD)[:, None] + base, side="right")
    view_start = np.searchsorted(seg_view, np.arange(n_views + 1), side="left")  # seg_view is sorted
    start[around], stop[around] = 0, 0
    start[around, 0], stop[around, 0] = view_start[sol_view[around]], view_start[sol_view[around] + 1]
    count = np.maximum(stop - start, 0).reshape(-1)
    total = int(count.sum())
    solid = np.repeat(np.repeat(np.arange(len(az_c)), len(shift)), count)
    pos = np.arange(total) - np.repeat(np.cumsum(count) - count, count) + np.repeat(start.reshape(-1), count)
    return order[pos], solid
