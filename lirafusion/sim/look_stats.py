"""The look, in numbers: one simulated LIDAR_TOP keyframe against the real nuScenes fixture sweep.

The real sweep has no labels, so surfaces are told apart by a heuristic segmentation that runs the
same way on both frames (docs/design.md §6, "The look, measured"):

1. near: horizontal range below `near_m`, the ego car's body and the sensor housing;
2. ground: a RANSAC plane fitted to the points 3-30 m away, refined per polar bin (range ring x
   azimuth sector) by a low height percentile, so gentle slopes and kerbs stay ground;
3. tall columns: 1 m x-y cells whose non-ground points reach more than 2.5 m above the ground;
4. in tall columns, a PCA of each point's k nearest neighbours: a thin, upright neighbourhood is
   planar vertical (façades, walls, bus sides); a thick one whose ranges also jump from firing to
   firing along the scan lines is scattered (foliage); line-like, sparse, flat-but-not-upright or
   thick-but-smooth neighbourhoods (poles, awnings, balconies, building corners) are "tall other";
5. non-ground points outside tall columns are "low objects" (cars, people, kerbs, hedges).

The simulated keyframe also has each point's true material and source (its `LidarSweep`), so the
heuristic is scored against the truth there, and every statistic is given both ways.
Pure numpy / scipy.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from enum import IntEnum
from itertools import pairwise
from pathlib import Path

import warnings

import numpy as np
from scipy.spatial import cKDTree

from lirafusion.data.drive import Scene
from lirafusion.data.pointfiles import read_lidar_bin
from lirafusion.data.sensors import LIDAR_CHANNEL
from lirafusion.geometry import transform_matrix
from lirafusion.sim.lidar import (
    HDL32E_ELEVATION_MAX_DEG,
    HDL32E_ELEVATION_MIN_DEG,
    HDL32E_LASERS,
    HDL32E_MIN_RANGE_M,
    NUSCENES_AZIMUTH_STEPS,
    SOURCE_RAIN,
    SOURCE_SELF,
    LidarSweep,
)
from lirafusion.sim.materials import Material
from lirafusion.sim.scenes import SceneRequest, SceneSimulator

REAL_FIXTURE = Path(__file__).resolve().parents[2] / "tests" / "data" / "nuscenes-real" / \
    "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"
REAL_ATTRIBUTION = "real nuScenes LIDAR_TOP keyframe, scene-0061; data (c) Motional, CC BY-NC-SA 4.0"
RAYS_PER_SWEEP = HDL32E_LASERS * NUSCENES_AZIMUTH_STEPS  # 34,688: the real fixture is one full sweep
# Vertical beam spacing of the HDL-32E (docs/design.md §6): sets how far apart scan lines are at range r.
BEAM_SPACING_RAD = float(np.radians((HDL32E_ELEVATION_MAX_DEG - HDL32E_ELEVATION_MIN_DEG) / (HDL32E_LASERS - 1)))

# Range bands named after their centres ("returns per object at 10 / 20 / 40 m").
RANGE_BANDS: dict[str, tuple[float, float]] = {"10m": (5.0, 15.0), "20m": (15.0, 25.0), "40m": (30.0, 50.0)}
RANGE_QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)
RANGE_SHARE_EDGES = (0.0, 3.0, 10.0, 20.0, 40.0, 70.0, np.inf)
RANGE_HIST_EDGES = np.arange(0.0, 121.0, 1.0)
# Intensity: 0..100 diffuse in 2-count bins, one bin for the retroreflective band 101..255.
INTENSITY_HIST_EDGES = np.concatenate([np.arange(0.0, 102.0, 2.0), [256.0]])


class HeuristicClass(IntEnum):
    GROUND = 0
    PLANAR_VERTICAL = 1
    SCATTERED = 2
    TALL_OTHER = 3
    LOW_OBJECT = 4
    NEAR = 5


CLASS_NAMES = {c: c.name.lower() for c in HeuristicClass}


@dataclass(frozen=True)
class SegmentParams:
    """Thresholds of the heuristic segmentation (module docstring); lengths in metres."""

    near_m: float = 3.0  # the ego body spans ~1.6 m behind to ~2.5 m ahead of the LiDAR
    ransac_range_m: tuple[float, float] = (3.0, 30.0)
    ransac_iters: int = 200
    ransac_tol_m: float = 0.15
    ransac_min_normal_z: float = 0.95  # ground may tilt 18 deg at most
    ring_edges_m: tuple[float, ...] = (0.0, 3.0, 6.0, 10.0, 15.0, 20.0, 30.0, 40.0, 60.0, 1e9)
    sectors: int = 16
    bin_window_m: float = 0.8  # points this close to the plane vote for the bin's ground height
    bin_percentile: float = 5.0  # low: a car may hold most of a bin's points, the road its lowest
    bin_max_offset_m: float = 0.5  # a bin's ground may sit this far off the plane
    bin_min_points: int = 10
    ground_tol_m: float = 0.25  # above the bin's ground: a kerb (0.15 m) is still ground
    column_cell_m: float = 1.0
    tall_span_m: float = 2.5
    # From the ground, not from the cell's lowest point: a tree crown over a trunk the beams miss (or a
    # porous crown hit only in parts of a cell) still reaches > 2.5 m up; cars and people do not.
    span_from_ground: bool = True
    knn: int = 24  # k nearest neighbours span ~1.4 scan lines at any range (azimuth/elevation ratio)
    knn_max_m: float = 3.0
    knn_min_points: int = 8
    max_linearity: float = 0.85  # above: a pole, or one scan line only, so no normal to speak of
    # lambda3 / sum: 2 cm noise on a 1 m patch gives ~1e-3, 3 cm relief ~6e-3; the real sweep's tall
    # points are bimodal with the trough at 3e-3..1e-2, the simulated foliage all above 1e-2.
    max_surface_variation: float = 0.01
    max_normal_z: float = 0.3  # |n_z| below: the surface is within ~17 deg of vertical
    # Foliage: a beam enters a crown at a random depth, so range jumps from one firing to the next along
    # a laser's scan line; a façade, even with ledges and recesses, gives a smooth range profile but at
    # its edges. Per point: |r_i - (r_i-1 + r_i+1) / 2| over azimuth neighbours on its ring, then the
    # median over its k nearest neighbours (edges are lines, foliage is everywhere).
    min_scattered_jitter_m: float = 0.1  # the simulator's 2 cm range noise gives ~0.02 on walls
    jitter_max_gap_steps: float = 3.5  # azimuth neighbours at most this many firings apart
    density_min_radius_m: float = 0.5
    density_lines: float = 1.5  # density disc radius in scan-line spacings, so it holds >= 3 lines


@dataclass
class Segmentation:
    labels: np.ndarray  # (N,) int8 HeuristicClass
    plane: np.ndarray  # (4,) n . p + d = 0, n upward
    height: np.ndarray  # (N,) height above the local ground estimate
    surface_variation: np.ndarray  # (N,) lambda3 / sum (NaN where not computed)
    linearity: np.ndarray  # (N,)
    normal_z: np.ndarray  # (N,) |n_z|
    scan_jitter: np.ndarray  # (N,) second difference of range along the scan line (NaN at gaps)
    neighbour_jitter: np.ndarray  # (N,) its median over the k nearest neighbours (tall points only)


def horizontal_range(xyz: np.ndarray) -> np.ndarray:
    return np.hypot(xyz[:, 0], xyz[:, 1])


# --- segmentation -------------------------------------------------------------------------------


def fit_ground_plane(xyz: np.ndarray, p: SegmentParams = SegmentParams(), seed: int = 0) -> np.ndarray:
    """(4,) plane (n, d) with n upward: RANSAC over nearly horizontal planes, refitted on its inliers."""
    r = horizontal_range(xyz)
    cand = xyz[(r >= p.ransac_range_m[0]) & (r <= p.ransac_range_m[1])]
    if len(cand) < 3:
        cand = xyz
    if len(cand) < 3:
        z0 = float(np.median(xyz[:, 2])) if len(xyz) else 0.0
        return np.array([0.0, 0.0, 1.0, -z0])
    rng = np.random.default_rng(seed)  # deterministic: the same frame gives the same numbers
    best, best_n = np.array([0.0, 0.0, 1.0, -float(np.percentile(cand[:, 2], 5))]), -1
    for _ in range(p.ransac_iters):
        a, b, c = cand[rng.choice(len(cand), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n = n / norm
        if n[2] < 0:
            n = -n
        if n[2] < p.ransac_min_normal_z:
            continue
        d = -float(n @ a)
        k = int((np.abs(cand @ n + d) < p.ransac_tol_m).sum())
        if k > best_n:
            best, best_n = np.r_[n, d], k
    inl = cand[np.abs(cand @ best[:3] + best[3]) < p.ransac_tol_m]
    if len(inl) >= 3:  # least squares z = ax + by + c on the inliers
        A = np.c_[inl[:, 0], inl[:, 1], np.ones(len(inl))]
        (a, b, c), *_ = np.linalg.lstsq(A, inl[:, 2], rcond=None)
        n = np.array([-a, -b, 1.0])
        s = np.linalg.norm(n)
        best = np.r_[n / s, -c / s]
    return best


def ground_height(xyz: np.ndarray, plane: np.ndarray, p: SegmentParams = SegmentParams()) -> np.ndarray:
    """(N,) height of each point above the ground under it: the plane, shifted per polar bin by a low
    percentile of the nearby heights (roads are cambered and sloped; one plane does not fit 60 m)."""
    h = xyz @ plane[:3] + plane[3]
    r = horizontal_range(xyz)
    ring = np.clip(np.searchsorted(np.asarray(p.ring_edges_m), r, side="right") - 1, 0, len(p.ring_edges_m) - 2)
    sector = ((np.arctan2(xyz[:, 1], xyz[:, 0]) + np.pi) / (2 * np.pi) * p.sectors).astype(np.int64) % p.sectors
    key = ring * p.sectors + sector
    offset = np.zeros(int(len(p.ring_edges_m) - 1) * p.sectors)
    close = np.abs(h) < p.bin_window_m
    for b in np.unique(key[close]):
        v = h[close & (key == b)]
        if len(v) >= p.bin_min_points:
            offset[b] = np.clip(np.percentile(v, p.bin_percentile), -p.bin_max_offset_m, p.bin_max_offset_m)
    return h - offset[key]


def tall_columns(xyz: np.ndarray, mask: np.ndarray, p: SegmentParams = SegmentParams(),
                 height: np.ndarray | None = None) -> np.ndarray:
    """(N,) bool: points of `mask` in x-y cells whose `mask` points span more than tall_span_m in z,
    the span measured from the ground (`height` above it given, and p.span_from_ground) or from the
    cell's lowest `mask` point."""
    out = np.zeros(len(xyz), bool)
    idx = np.flatnonzero(mask)
    if not len(idx):
        return out
    cell = np.floor(xyz[idx, :2] / p.column_cell_m).astype(np.int64)
    _, inv = np.unique(cell, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    from_ground = height is not None and p.span_from_ground
    z = height[idx] if from_ground else xyz[idx, 2]
    zmax = np.full(inv.max() + 1, -np.inf)
    zmin = np.full(inv.max() + 1, 0.0 if from_ground else np.inf)
    np.maximum.at(zmax, inv, z)
    if not from_ground:
        np.minimum.at(zmin, inv, z)
    out[idx] = (zmax - zmin)[inv] > p.tall_span_m
    return out


def scan_line_jitter(xyz: np.ndarray, ring: np.ndarray | None = None, p: SegmentParams = SegmentParams()
                     ) -> np.ndarray:
    """(N,) |r_i - (r_prev + r_next) / 2|: range against its azimuth neighbours on the same laser (NaN
    where a neighbour is missing). `ring` None: lasers told apart by elevation (docs/design.md §6 gives
    the HDL-32E's 1.33 deg spacing), so point sets without a ring column work too."""
    xyz = np.asarray(xyz, np.float64)
    rng3 = np.linalg.norm(xyz, axis=1)
    if ring is None:
        elev = np.arctan2(xyz[:, 2], np.maximum(horizontal_range(xyz), 1e-9))
        ring = np.round((elev - np.radians(HDL32E_ELEVATION_MIN_DEG)) / BEAM_SPACING_RAD).astype(np.int64)
    az = np.arctan2(xyz[:, 1], xyz[:, 0])
    order = np.lexsort((az, ring))
    r, a, k = rng3[order], az[order], np.asarray(ring)[order]
    out = np.full(len(xyz), np.nan)
    if len(r) < 3:
        return out
    gap = p.jitter_max_gap_steps * 2 * np.pi / NUSCENES_AZIMUTH_STEPS
    ok = (k[2:] == k[:-2]) & (a[2:] - a[:-2] < 2 * gap) & (a[1:-1] - a[:-2] < gap) & (a[2:] - a[1:-1] < gap)
    d2 = np.abs(r[1:-1] - 0.5 * (r[2:] + r[:-2]))
    out[order[1:-1]] = np.where(ok, d2, np.nan)
    return out


def local_shape(xyz: np.ndarray, query: np.ndarray, pool: np.ndarray, p: SegmentParams = SegmentParams(),
                jitter: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """PCA of each query point's k nearest `pool` points: (surface variation, linearity, |normal z|,
    median `jitter` of the neighbours), NaN where fewer than knn_min_points lie within knn_max_m."""
    nq = int(query.sum())
    sv, lin, nz, jm = (np.full(len(xyz), np.nan) for _ in range(4))
    pool_idx = np.flatnonzero(pool)
    if nq == 0 or len(pool_idx) < p.knn_min_points:
        return sv, lin, nz, jm
    tree = cKDTree(xyz[pool_idx])
    k = min(p.knn, len(pool_idx))
    dist, nb = tree.query(xyz[query], k=k, distance_upper_bound=p.knn_max_m)
    dist, nb = dist.reshape(nq, k), nb.reshape(nq, k)
    ok = np.isfinite(dist)
    pts = xyz[pool_idx[np.where(ok, nb, 0)]]  # (nq, k, 3); missing neighbours masked out below
    w = ok.astype(np.float64)
    n = w.sum(axis=1)
    mean = (pts * w[..., None]).sum(axis=1) / np.maximum(n, 1)[:, None]
    d = (pts - mean[:, None]) * w[..., None]
    cov = np.einsum("nki,nkj->nij", d, d) / np.maximum(n, 1)[:, None, None]
    evals, evecs = np.linalg.eigh(cov)  # ascending
    l3, l2, l1 = evals[:, 0], evals[:, 1], evals[:, 2]
    good = (n >= p.knn_min_points) & (l1 > 0)
    qi = np.flatnonzero(query)
    tot = np.maximum(l1 + l2 + l3, 1e-12)
    sv[qi] = np.where(good, l3 / tot, np.nan)
    lin[qi] = np.where(good, (l1 - l2) / np.maximum(l1, 1e-12), np.nan)
    nz[qi] = np.where(good, np.abs(evecs[:, 2, 0]), np.nan)  # z component of the smallest eigenvector
    if jitter is not None:
        j = np.where(ok, jitter[pool_idx[np.where(ok, nb, 0)]], np.nan)
        with warnings.catch_warnings():  # a neighbourhood without any scan-line neighbours: NaN, quietly
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(j, axis=1)
        jm[qi] = np.where(good, med, np.nan)
    return sv, lin, nz, jm


def segment(xyz: np.ndarray, p: SegmentParams = SegmentParams(), ring: np.ndarray | None = None) -> Segmentation:
    """The heuristic classes of the module docstring for (N, 3) sensor-frame points (`ring`: each
    point's laser, if known)."""
    xyz = np.asarray(xyz, np.float64)
    n = len(xyz)
    labels = np.full(n, HeuristicClass.LOW_OBJECT, np.int8)
    near = horizontal_range(xyz) < p.near_m
    far = ~near
    plane = fit_ground_plane(xyz[far], p)
    h = ground_height(xyz, plane, p)
    ground = far & (h < p.ground_tol_m)
    above = far & ~ground
    tall = tall_columns(xyz, above, p, h)
    jit = scan_line_jitter(xyz, ring, p)
    sv, lin, nz, jm = local_shape(xyz, tall, above, p, jit)
    shaped = tall & np.isfinite(sv) & (lin <= p.max_linearity)
    flat = shaped & (sv < p.max_surface_variation)
    labels[tall] = HeuristicClass.TALL_OTHER
    labels[flat & (nz < p.max_normal_z)] = HeuristicClass.PLANAR_VERTICAL
    labels[shaped & ~flat & (np.nan_to_num(jm) >= p.min_scattered_jitter_m)] = HeuristicClass.SCATTERED
    labels[ground] = HeuristicClass.GROUND
    labels[near] = HeuristicClass.NEAR
    return Segmentation(labels, plane, h, sv, lin, nz, jit, jm)


def surface_density(xyz: np.ndarray, mask: np.ndarray, p: SegmentParams = SegmentParams()) -> np.ndarray:
    """(N,) points per m^2 around each `mask` point (NaN elsewhere): the `mask` points within a ball of
    radius rho, over pi rho^2. rho grows with range so the disc always holds >= 3 scan lines. On a plane
    this is its areal density; on foliage (a volume) it is the density of a 2 rho thick slab -- the
    same estimator on both frames, so the comparison stays like-for-like."""
    out = np.full(len(xyz), np.nan)
    idx = np.flatnonzero(mask)
    if not len(idx):
        return out
    pts = np.asarray(xyz, np.float64)[idx]
    rho = np.maximum(p.density_min_radius_m, p.density_lines * BEAM_SPACING_RAD * np.linalg.norm(pts, axis=1))
    cnt = cKDTree(pts).query_ball_point(pts, rho, return_length=True)
    out[idx] = np.asarray(cnt, np.float64) / (np.pi * rho**2)
    return out


# --- statistics ---------------------------------------------------------------------------------


def _f(x: float, nd: int = 3) -> float | None:
    return None if x is None or not np.isfinite(x) else round(float(x), nd)


def range_stats(xyz: np.ndarray, p: SegmentParams = SegmentParams()) -> dict:
    r = horizontal_range(xyz)
    far = r[r >= p.near_m]
    edges = RANGE_SHARE_EDGES
    share = {f"{lo:g}-{hi:g}m": _f(float(((r >= lo) & (r < hi)).mean()) if len(r) else np.nan)
             for lo, hi in pairwise(edges)}
    return {
        "quantiles_m": {f"p{int(q * 100)}": _f(np.quantile(r, q)) if len(r) else None for q in RANGE_QUANTILES},
        "quantiles_beyond_near_m": {f"p{int(q * 100)}": _f(np.quantile(far, q)) if len(far) else None
                                    for q in RANGE_QUANTILES},
        "share": share,
        "max_m": _f(r.max()) if len(r) else None,
        "hist": {"edges_m": RANGE_HIST_EDGES.tolist(), "counts": np.histogram(r, RANGE_HIST_EDGES)[0].tolist()},
    }


def intensity_summary(v: np.ndarray) -> dict:
    v = np.asarray(v, np.float64)
    if not len(v):
        return {"n": 0}
    q = np.percentile(v, [10, 25, 50, 75, 90])
    return {"n": len(v), "mean": _f(v.mean(), 2), "p10": _f(q[0], 1), "p25": _f(q[1], 1), "median": _f(q[2], 1),
            "p75": _f(q[3], 1), "p90": _f(q[4], 1), "retro_share": _f((v > 100).mean(), 4),
            "hist": np.histogram(v, INTENSITY_HIST_EDGES)[0].tolist()}


def intensity_by(labels: np.ndarray, intensity: np.ndarray, names: dict) -> dict:
    return {name: intensity_summary(intensity[labels == k]) for k, name in names.items() if (labels == k).any()}


def jitter_by(labels: np.ndarray, jitter: np.ndarray, names: dict) -> dict:
    """Quartiles of the scan-line range jitter per class (points with both azimuth neighbours)."""
    out = {}
    for k, name in names.items():
        v = jitter[(labels == k) & np.isfinite(jitter)]
        if len(v):
            q = np.percentile(v, [25, 50, 75])
            out[name] = {"n": len(v), "p25": _f(q[0], 4), "median": _f(q[1], 4), "p75": _f(q[2], 4)}
    return out


def density_by_band(xyz: np.ndarray, mask: np.ndarray, p: SegmentParams = SegmentParams()) -> dict:
    """Median points per m^2 of `mask` points in each range band (with how many points it rests on)."""
    dens = surface_density(xyz, mask, p)
    r = horizontal_range(xyz)
    out = {}
    for band, (lo, hi) in RANGE_BANDS.items():
        sel = mask & (r >= lo) & (r < hi)
        out[band] = {"n_points": int(sel.sum()), "median_per_m2": _f(np.median(dens[sel]), 2) if sel.any() else None,
                     "mean_per_m2": _f(np.mean(dens[sel]), 2) if sel.any() else None}
    return out


def material_names(material: np.ndarray, source: np.ndarray) -> tuple[np.ndarray, dict]:
    """Per-point truth groups of a simulated sweep: its Material, with the ego body and rain apart."""
    key = material.astype(np.int64).copy()
    key[source == SOURCE_SELF] = 100
    key[source == SOURCE_RAIN] = 101
    names = {int(m): Material(int(m)).name.lower() for m in np.unique(key) if 0 <= m < len(Material)}
    names.update({100: "ego_body", 101: "rain"})
    return key, names


@dataclass
class ObjectSample:
    """One annotated object at one keyframe: its category, horizontal range from the LiDAR, LiDAR points."""

    category: str
    range_m: float
    num_lidar_pts: int


def returns_per_object(objects: list[ObjectSample] | None) -> dict | str:
    if objects is None:
        return "not available: the real fixture has no boxes"
    groups = {"car": lambda c: c == "vehicle.car", "pedestrian": lambda c: c.startswith("human.pedestrian")}
    out: dict = {}
    for g, pick in groups.items():
        out[g] = {}
        for band, (lo, hi) in RANGE_BANDS.items():
            v = np.array([o.num_lidar_pts for o in objects if pick(o.category) and lo <= o.range_m < hi], np.float64)
            out[g][band] = {"n_boxes": len(v), "median": _f(np.median(v), 1) if len(v) else None,
                            "mean": _f(v.mean(), 1) if len(v) else None,
                            "zero_share": _f((v == 0).mean(), 3) if len(v) else None}
    return out


# The truth groups the heuristic classes stand for: façades, and plants as boxes (VEGETATION) or as
# mesh leaves (FOLIAGE, where materials.py has it). Trunks (WOOD) are neither: they stay per material.
TRUTH_GROUPS: dict[str, tuple[int, ...]] = {
    "facade": (int(Material.FACADE),),
    "vegetation": tuple(int(m) for m in Material if m.name in ("VEGETATION", "FOLIAGE")),
}

# Every frame's statistics carry these keys (values "not available: ..." where a frame cannot say).
FRAME_KEYS = ("label", "point_count", "returned_ray_share", "range", "heuristic_class_share", "ground_plane",
              "intensity_by_heuristic_class", "intensity_by_material", "intensity_by_truth_group",
              "scan_line_jitter_m", "density_per_m2_heuristic", "density_per_m2_material", "returns_per_object",
              "heuristic_vs_material")


def frame_stats(points: np.ndarray, label: str, p: SegmentParams = SegmentParams(), material: np.ndarray | None = None,
                source: np.ndarray | None = None, objects: list[ObjectSample] | None = None) -> dict:
    """All numbers of one frame; `points` (N, >=4) x, y, z, intensity in the sensor frame. material and
    source (simulated frames) add the truth-based statistics."""
    xyz = np.asarray(points[:, :3], np.float64)
    inten = np.asarray(points[:, 3], np.float64)
    n = len(xyz)
    ring = np.asarray(points[:, 4], np.int64) if points.shape[1] > 4 else None
    seg = segment(xyz, p, ring)
    lab = seg.labels
    # The real sweep holds a point for every ray (32 x 1084): rays that hit nothing (mostly the upward
    # lasers) still carry one a few cm from the sensor. The simulator drops echoes under 0.3 m
    # (docs/design.md §6), so the returned share counts points at >= 0.3 m on both frames.
    echo = np.linalg.norm(xyz, axis=1) >= HDL32E_MIN_RANGE_M
    ring = ring if ring is not None else np.zeros(n, np.int64)
    beyond = lab != HeuristicClass.NEAR
    out: dict = {
        "label": label,
        "point_count": {"all": int(n), "range_ge_0.3m": int(echo.sum()),
                        "range_lt_0.3m_rings_16_31": int((~echo & (ring >= HDL32E_LASERS // 2)).sum()),
                        "beyond_near": int(beyond.sum()),
                        "beyond_near_per_ring": np.bincount(ring[beyond], minlength=HDL32E_LASERS).tolist()},
        "returned_ray_share": _f(echo.sum() / RAYS_PER_SWEEP, 4),
        "range": range_stats(xyz, p),
        "heuristic_class_share": {CLASS_NAMES[c]: _f((lab == c).mean() if n else np.nan, 4) for c in HeuristicClass},
        "ground_plane": {"normal": [_f(v, 4) for v in seg.plane[:3]], "height_m": _f(-seg.plane[3] / seg.plane[2])},
        "intensity_by_heuristic_class": intensity_by(lab, inten, CLASS_NAMES),
        "scan_line_jitter_m": {"heuristic": jitter_by(lab, seg.scan_jitter, CLASS_NAMES)},
        "density_per_m2_heuristic": {
            "planar_vertical": density_by_band(xyz, lab == HeuristicClass.PLANAR_VERTICAL, p),
            "scattered": density_by_band(xyz, lab == HeuristicClass.SCATTERED, p),
        },
        "returns_per_object": returns_per_object(objects),
    }
    if material is None:
        why = "not available: the real fixture has no per-point labels"
        for k in ("intensity_by_material", "intensity_by_truth_group", "density_per_m2_material",
                  "heuristic_vs_material"):
            out[k] = why
        return out
    key, names = material_names(material, source)
    out["intensity_by_material"] = intensity_by(key, inten, names)
    truth = {g: np.isin(key, ms) for g, ms in TRUTH_GROUPS.items()}
    out["intensity_by_truth_group"] = {g: intensity_summary(inten[m]) for g, m in truth.items()}
    out["scan_line_jitter_m"]["material"] = jitter_by(key, seg.scan_jitter, names)
    out["density_per_m2_material"] = {g: density_by_band(xyz, m, p) for g, m in truth.items()}
    # How the heuristic reads the truth: per true group, the share of its points in each class, and
    # per heuristic class, the share that is truly façade / vegetation.
    vs: dict = {"recall": {}, "precision": {}}
    for g, m in truth.items():
        vs["recall"][g] = {CLASS_NAMES[c]: _f(((lab == c) & m).sum() / max(m.sum(), 1), 4) for c in HeuristicClass}
        vs["recall"][g]["n"] = int(m.sum())
    for c in (HeuristicClass.PLANAR_VERTICAL, HeuristicClass.SCATTERED):
        sel = lab == c
        vs["precision"][CLASS_NAMES[c]] = {g: _f((m & sel).sum() / max(sel.sum(), 1), 4) for g, m in truth.items()}
        vs["precision"][CLASS_NAMES[c]]["n"] = int(sel.sum())
    out["heuristic_vs_material"] = vs
    return out


# --- a simulated keyframe with its per-point truth ----------------------------------------------


class _SweepRecorder:
    """Stands in for `SceneSimulator.lidar`: passes every call through and keeps the last `LidarSweep`,
    whose per-point material and source `sweeps()` does not yield. If scenes.py ever post-processes the
    points, `simulate_keyframe` notices (the recorded points no longer match) and drops the truth."""

    def __init__(self, inner):
        self._inner = inner
        self.last: LidarSweep | None = None

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def sweep_rolling(self, *args, **kwargs) -> LidarSweep:
        self.last = self._inner.sweep_rolling(*args, **kwargs)
        return self.last

    def sweep(self, *args, **kwargs) -> LidarSweep:
        self.last = self._inner.sweep(*args, **kwargs)
        return self.last


@dataclass
class SimKeyframe:
    name: str
    description: str
    keyframe: int
    points: np.ndarray  # (N, 5) LIDAR_FILE columns, sensor frame
    material: np.ndarray | None  # (N,) None when the truth could not be matched to the points
    source: np.ndarray | None
    objects: list[ObjectSample] = field(default_factory=list)  # every keyframe of the scene
    rain: bool = False
    seconds: float = 2.0
    truth_note: str = "per-point material/source recorded from Lidar.sweep_rolling"
    scene: Scene | None = None  # the whole simulated scene, when asked for (the pictures draw it)


def simulate_keyframe(name: str, rain: bool, seed: tuple[int, ...], seconds: float = 2.0, location: str | None = None,
                      keyframe: int = -1, keep_scene: bool = False) -> SimKeyframe:
    """Run a short scene, keep one keyframe's LiDAR points with their truth, and every keyframe's boxes
    (range from the LiDAR, num_lidar_pts as the annotations count them)."""
    sim = SceneSimulator(SceneRequest(name, rain, seed, seconds, location))
    rec = _SweepRecorder(sim.lidar)
    sim.lidar = rec
    n_kf = len(sim.keyframe_timestamps)
    want = keyframe % n_kf
    m = next(s.mount for s in sim.sensors if s.channel == LIDAR_CHANNEL)
    mount = transform_matrix(m.translation, m.rotation)
    kept, sensor_xy, sweeps = None, {}, []
    for sw in sim.sweeps():
        if keep_scene:
            sweeps.append(sw)
        if sw.channel != LIDAR_CHANNEL or sw.keyframe is None:
            continue
        s2w = transform_matrix(sw.ego_pose.translation, sw.ego_pose.rotation) @ mount
        sensor_xy[sw.keyframe] = s2w[:2, 3]
        if sw.keyframe == want:
            kept = (np.asarray(sw.points), rec.last)
    points, lsw = kept
    material = source = None
    note = "per-point material/source recorded from Lidar.sweep_rolling"
    matches = lsw is not None and lsw.points.shape == points.shape and np.array_equal(lsw.points, points)
    if matches and lsw.material is not None:
        material, source = lsw.material.copy(), lsw.source.copy()
    else:  # fallback until scenes.py keeps the keyframe's LidarSweep (hook: SceneSimulator.last_lidar_sweep)
        note = "not available: the recorded LidarSweep does not match the yielded points"
    objects = []
    scene = sim.scene(sweeps) if keep_scene else None
    for k, anns in enumerate(scene.annotations if scene is not None else sim.annotations()):
        for a in anns:
            objects.append(ObjectSample(a.category, float(np.hypot(*(np.asarray(a.translation[:2]) - sensor_xy[k]))),
                                        int(a.num_lidar_pts)))
    return SimKeyframe(name, sim.scenario.description(), want, points, material, source, objects, rain, seconds, note,
                       scene)


def real_points() -> np.ndarray:
    return read_lidar_bin(REAL_FIXTURE)


def sim_frame_stats(kf: SimKeyframe, p: SegmentParams = SegmentParams()) -> dict:
    label = f"simulated {kf.name} keyframe {kf.keyframe} ({'rain' if kf.rain else 'clear'}, {kf.seconds:g} s scene)"
    out = frame_stats(kf.points, label, p, kf.material, kf.source, kf.objects)
    out["description"] = kf.description
    out["truth"] = kf.truth_note
    out["returns_per_object_pooled_over"] = (f"all keyframes of the {kf.seconds:g} s scene "
                                             "(annotations' num_lidar_pts)")
    return out


def look_stats(sims: dict[str, SimKeyframe], real: np.ndarray, p: SegmentParams = SegmentParams(),
               command: str = "") -> dict:
    """The JSON of the look: every simulated frame and the real one, with the parameters used."""
    frames = {k: sim_frame_stats(v, p) for k, v in sims.items()}
    frames["real"] = frame_stats(real, REAL_ATTRIBUTION, p)
    return {
        "command": command,
        "bands_m": {k: list(v) for k, v in RANGE_BANDS.items()},
        "heuristic_params": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(p).items()},
        "classes": [CLASS_NAMES[c] for c in HeuristicClass],
        "frames": frames,
    }


# --- the markdown table -------------------------------------------------------------------------


def _iqr(d: dict | None) -> str:
    if not isinstance(d, dict) or not d.get("n"):
        return "–"
    return f"{d['median']:g} ({d['p25']:g}–{d['p75']:g}), n {d['n']}"


def _dens(d: dict | str | None) -> str:
    if not isinstance(d, dict):
        return "n/a"
    med = d.get("median_per_m2")
    return f"{med:g} (n {d['n_points']})" if med is not None else f"– (n {d['n_points']})"


def _obj(d: dict | str, group: str, band: str) -> str:
    if not isinstance(d, dict):
        return "not available (no boxes)"
    b = d[group][band]
    return f"{b['median']:g} / {b['mean']:g} ({b['n_boxes']} boxes)" if b["n_boxes"] else "– (0 boxes)"


def stats_markdown(stats: dict) -> str:
    """The README table: one column per frame, every row a number from `stats` (nothing typed in)."""
    frames = stats["frames"]
    keys = list(frames)
    rows: list[tuple[str, list[str]]] = []

    def row(name: str, fn) -> None:
        rows.append((name, [fn(frames[k]) for k in keys]))

    row("points (all / ≥ 0.3 m / beyond 3 m horizontally)", lambda f: " / ".join(
        str(f["point_count"][k]) for k in ("all", "range_ge_0.3m", "beyond_near")))
    row("share of the 32 × 1084 rays with a point ≥ 0.3 m", lambda f: f"{f['returned_ray_share']:.3f}")
    row("horizontal range p5 / p25 / p50 / p75 / p95 (m)",
        lambda f: " / ".join(f"{v:g}" for v in f["range"]["quantiles_m"].values()))
    row("same, beyond 3 m (m)", lambda f: " / ".join(f"{v:g}" for v in f["range"]["quantiles_beyond_near_m"].values()))
    for band in frames[keys[0]]["range"]["share"]:
        row(f"share of points at {band}", lambda f, b=band: f"{f['range']['share'][b]:.3f}")
    row("ground plane height below the sensor (m)", lambda f: f"{f['ground_plane']['height_m']:g}")
    for c in stats["classes"]:
        row(f"heuristic class share: {c}", lambda f, c=c: f"{f['heuristic_class_share'][c]:.3f}")
    for c in stats["classes"]:
        row(f"intensity median (IQR), heuristic {c}", lambda f, c=c: _iqr(f["intensity_by_heuristic_class"].get(c)))
    mats = sorted({m for k in keys if isinstance(frames[k]["intensity_by_material"], dict)
                   for m in frames[k]["intensity_by_material"]})
    for m in mats:
        row(f"intensity median (IQR), true {m}", lambda f, m=m: _iqr(f["intensity_by_material"].get(m))
            if isinstance(f["intensity_by_material"], dict) else "n/a (no labels)")
    for g in TRUTH_GROUPS:
        row(f"intensity median (IQR), true group {g}", lambda f, g=g: _iqr(f["intensity_by_truth_group"][g])
            if isinstance(f["intensity_by_truth_group"], dict) else "n/a (no labels)")
    def jit(f, kind: str, name: str) -> str:
        d = f["scan_line_jitter_m"].get(kind)
        if d is None:
            return "n/a (no labels)"
        v = d.get(name)
        return f"{v['median'] * 100:.1f} ({v['p25'] * 100:.1f}–{v['p75'] * 100:.1f})" if v else "–"
    for c in ("ground", "planar_vertical", "scattered", "tall_other", "low_object"):
        row(f"scan-line range jitter (cm), heuristic {c}", lambda f, c=c: jit(f, "heuristic", c))
    for m in ("asphalt", "facade", "foliage", "vegetation", "vehicle_paint"):
        if any(isinstance(frames[k]["scan_line_jitter_m"].get("material"), dict)
               and m in frames[k]["scan_line_jitter_m"]["material"] for k in keys):
            row(f"scan-line range jitter (cm), true {m}", lambda f, m=m: jit(f, "material", m))
    for band in RANGE_BANDS:
        for c in ("planar_vertical", "scattered"):
            row(f"points/m², heuristic {c}, {band}", lambda f, c=c, b=band: _dens(f["density_per_m2_heuristic"][c][b]))
    for band in RANGE_BANDS:
        for g in ("facade", "vegetation"):
            row(f"points/m², true {g}, {band}", lambda f, g=g, b=band: _dens(f["density_per_m2_material"][g][b])
                if isinstance(f["density_per_m2_material"], dict) else "n/a (no labels)")
    for g in ("car", "pedestrian"):
        for band in RANGE_BANDS:
            row(f"LiDAR points per {g} at {band}: median / mean",
                lambda f, g=g, b=band: _obj(f["returns_per_object"], g, b))
    def vs(f, a: str, b: str, kind: str) -> str:
        v = f["heuristic_vs_material"]
        return f"{v[kind][a][b]:.3f}" if isinstance(v, dict) else "n/a (no labels)"
    row("true façade → planar_vertical (recall)", lambda f: vs(f, "facade", "planar_vertical", "recall"))
    row("true vegetation → scattered (recall)", lambda f: vs(f, "vegetation", "scattered", "recall"))
    row("planar_vertical that is façade (precision)", lambda f: vs(f, "planar_vertical", "facade", "precision"))
    row("scattered that is vegetation (precision)", lambda f: vs(f, "scattered", "vegetation", "precision"))
    head = "| quantity | " + " | ".join(frames[k]["label"] for k in keys) + " |"
    sep = "| --- |" + " --- |" * len(keys)
    return "\n".join([head, sep] + [f"| {n} | " + " | ".join(v) + " |" for n, v in rows]) + "\n"
