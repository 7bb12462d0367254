"""GT copy-paste: a database of annotated objects cropped from training frames, and pasting them.

Building (`build_gt_database`) keeps, for every GT box with at least `min_lidar_points` LiDAR
points (all sweeps, as mmdet3d's `num_points_in_gt`), the LiDAR points inside the box and the radar
points inside its enlarged, motion-compensated BEV footprint (`radar_in_footprints`), both stored in
the box's own frame (origin at the centre, x along the heading) so they can be placed again. The
database is three .npy arrays (all objects' points back to back) and one JSON index with per-object
offsets; nothing is pickled.

Pasting (`GTPaste`) follows mmdet3d's `DataBaseSampler` / `ObjectSample` for nuScenes: per class,
top the frame up to a target count (`NUSCENES_SAMPLE_GROUPS`), drop candidates whose BEV box
overlaps an existing or an already accepted box, remove the frame's points inside the accepted
boxes, and add the objects' points at their database position (no re-orientation, so radar
velocities stay as recorded). The paper pasted LiDAR only; `paste_radar=True` (the default) also
moves each object's radar returns, which keeps the fused input consistent.

Known limitation: the LiDAR crop (and the removal when pasting) uses the keyframe box, as mmdet3d
does, so the older-sweep trail of a moving object is cut off at the box. Radar is sparse enough
that every return matters, so its crop follows the object back in time (`radar_in_footprints`).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from lirafusion.classes import CLASSES
from lirafusion.data.frame import Boxes, Frame, GroundTruth
from lirafusion.data.schema import LIDAR, RADAR
from lirafusion.errors import DataFileError
from lirafusion.files import read_json
from lirafusion.geometry import bev_corners, points_in_boxes

log = logging.getLogger(__name__)

# mmdet3d nuScenes CenterPoint `db_sampler.prepare.filter_by_min_points` (5 for every class),
# configs/centerpoint/centerpoint_voxel01_second_secfpn_8xb4-cyclic-20e_nus-3d.py; LiRaFusion's
# lidar_radar_lirafusion_futr3d.py uses the same db_sampler.
MIN_LIDAR_POINTS = 5
# The same configs' `sample_groups`: how many objects of each class a frame is topped up to.
NUSCENES_SAMPLE_GROUPS: dict[str, int] = {
    "car": 2, "truck": 3, "construction_vehicle": 7, "bus": 4, "trailer": 6,
    "barrier": 2, "motorcycle": 6, "bicycle": 6, "pedestrian": 2, "traffic_cone": 2,
}
# Radar returns are cropped from the box's BEV footprint grown by this much on every side. The ARS
# 408-21 datasheet gives ±0.4 m range accuracy (far beam) and 0.3°-5° azimuth accuracy in the near
# beam (1° is 0.35 m across at 20 m); the returns come from the object's skin, so any error pushes
# about half of them outside a tight box. 0.5 m covers those errors; much more would take in the
# returns of neighbours (cars parked about 1 m apart: two 0.5 m margins just meet).
RADAR_BEV_MARGIN_M = 0.5
# Resolution of the BEV bitmap that pre-selects points near the pasted boxes before the exact test.
_PREFILTER_CELL_M = 0.5
_PREFILTER_MAX_CELLS = 1024  # per axis; a coarser cell is used past this extent

INDEX_FILE = "gt_database.json"
LIDAR_POINTS_FILE = "lidar_points.npy"
RADAR_POINTS_FILE = "radar_points.npy"
RADAR_CHANNEL_FILE = "radar_channel.npy"
DATABASE_FORMAT = "lirafusion-gt-database"
DATABASE_VERSION = 1
# Tokens of pasted annotations get this prefix: they are copies, not annotations of this sample.
PASTED_TOKEN_PREFIX = "gtpaste:"

_LXYZ = LIDAR.indices("x", "y", "z")
_RX, _RY = RADAR.indices("x", "y")
_RVX, _RVY = RADAR.indices("vx_comp", "vy_comp")


# ------------------------------------------------------------------------------------------ geometry


def bev_boxes_overlap(
    a_center: np.ndarray, a_lw: np.ndarray, a_yaw: np.ndarray,
    b_center: np.ndarray, b_lw: np.ndarray, b_yaw: np.ndarray,
) -> np.ndarray:
    """(N, M) bool: do the rotated BEV rectangles overlap (positive area; touching edges do not)?

    Exact separating-axis test: two convex rectangles are disjoint iff their projections on one
    of the four edge normals are disjoint. Vectorized over all N x M pairs.
    """
    a_c, b_c = np.asarray(a_center, np.float64)[:, :2], np.asarray(b_center, np.float64)[:, :2]
    a_lw, b_lw = np.asarray(a_lw, np.float64)[:, :2], np.asarray(b_lw, np.float64)[:, :2]
    a_yaw, b_yaw = np.asarray(a_yaw, np.float64).reshape(-1), np.asarray(b_yaw, np.float64).reshape(-1)
    if len(a_c) == 0 or len(b_c) == 0:
        return np.zeros((len(a_c), len(b_c)), dtype=bool)

    def separated(c1, half1, yaw1, c2, half2, yaw2) -> np.ndarray:
        # On the edge normals of the row boxes (1): the column box's (2) half-extent along a unit
        # axis u is sum_k |u . e_k| * half_k over its own edge directions e_k.
        u = np.stack([np.cos(yaw1), np.sin(yaw1)], -1)[:, None, :]  # (N, 1, 2) heading
        v = np.stack([-u[..., 1], u[..., 0]], -1)  # left normal
        e1 = np.stack([np.cos(yaw2), np.sin(yaw2)], -1)[None]  # (1, M, 2)
        e2 = np.stack([-e1[..., 1], e1[..., 0]], -1)
        d = c2[None] - c1[:, None]  # (N, M, 2)
        out = np.zeros(d.shape[:2], dtype=bool)
        for axis, own in ((u, half1[:, None, 0]), (v, half1[:, None, 1])):  # the two axes
            reach = own + np.abs((axis * e1).sum(-1)) * half2[None, :, 0] + np.abs((axis * e2).sum(-1)) * half2[None, :, 1]
            out |= np.abs((axis * d).sum(-1)) >= reach
        return out

    return ~(separated(a_c, a_lw / 2, a_yaw, b_c, b_lw / 2, b_yaw) | separated(b_c, b_lw / 2, b_yaw, a_c, a_lw / 2, a_yaw).T)


def radar_in_footprints(radar: np.ndarray, boxes: Boxes, margin: float = RADAR_BEV_MARGIN_M) -> np.ndarray:
    """(R, B) bool: which radar points fall in which box's BEV footprint grown by `margin` (m).

    Height is ignored (radar z is a constant). Each point is tested against the box where the
    object was at that point's sweep, centre - velocity * dt: with 4 radar sweeps spanning ~0.23 s,
    a car at 15 m/s leaves its older returns 3.5 m behind the keyframe box. Unknown (NaN)
    velocities count as 0.
    """
    RADAR.check(radar, "radar")
    if len(radar) == 0 or len(boxes) == 0:
        return np.zeros((len(radar), len(boxes)), dtype=bool)
    xy = radar[:, [_RX, _RY]].astype(np.float64)
    dt = RADAR.col(radar, "dt").astype(np.float64)
    vel = np.nan_to_num(boxes.velocity, nan=0.0)
    d = xy[:, None, :] + dt[:, None, None] * vel[None] - boxes.center[None, :, :2]  # (R, B, 2)
    c, s = np.cos(boxes.yaw), np.sin(boxes.yaw)
    lx = d[..., 0] * c + d[..., 1] * s
    ly = -d[..., 0] * s + d[..., 1] * c
    return (np.abs(lx) <= boxes.lwh[:, 0] / 2 + margin) & (np.abs(ly) <= boxes.lwh[:, 1] / 2 + margin)


def points_in_any_box(xyz: np.ndarray, boxes: Boxes) -> np.ndarray:
    """(P,) bool: inside at least one box (closed, 3D), as `geometry.points_in_boxes`.

    Rasterizes the boxes' axis-aligned BEV bounds into a bitmap first, so the exact test runs only
    on the few points near a box: O(P) for the lookup instead of O(P x B).
    """
    xyz = np.asarray(xyz)
    out = np.zeros(len(xyz), dtype=bool)
    if len(boxes) == 0 or len(xyz) == 0:
        return out
    corners = bev_corners(boxes.center, boxes.lwh, boxes.yaw)  # (B, 4, 2)
    lo, hi = corners.min(axis=1), corners.max(axis=1)
    cell = max(_PREFILTER_CELL_M, float((hi.max(axis=0) - lo.min(axis=0)).max()) / _PREFILTER_MAX_CELLS)
    # Every box marks its cells plus one more on each side, so float32 rounding of a point's cell
    # coordinate can never drop a point the exact test keeps; one more never-marked ring lets
    # points outside the grid be clipped onto it instead of range-checked.
    origin = lo.min(axis=0) - 2 * cell
    shape = np.floor((hi.max(axis=0) - origin) / cell).astype(np.int64) + 3
    grid = np.zeros(tuple(shape), dtype=bool)
    i0 = np.floor((lo - origin) / cell).astype(np.int64) - 1
    i1 = np.floor((hi - origin) / cell).astype(np.int64) + 1
    for b in range(len(boxes)):  # one slice per box
        grid[i0[b, 0] : i1[b, 0] + 1, i0[b, 1] : i1[b, 1] + 1] = True
    fx = (xyz[:, 0] - np.float32(origin[0])) * np.float32(1 / cell)
    fy = (xyz[:, 1] - np.float32(origin[1])) * np.float32(1 / cell)
    np.clip(fx, 0, shape[0] - 1, out=fx)
    np.clip(fy, 0, shape[1] - 1, out=fy)
    cand = np.flatnonzero(grid.ravel()[fx.astype(np.int32) * np.int32(shape[1]) + fy.astype(np.int32)])
    z = xyz[cand, 2]
    cand = cand[(z >= (boxes.center[:, 2] - boxes.lwh[:, 2] / 2).min()) & (z <= (boxes.center[:, 2] + boxes.lwh[:, 2] / 2).max())]
    if len(cand):
        inside = points_in_boxes(xyz[cand], boxes.center, boxes.lwh, boxes.yaw).any(axis=1)
        out[cand[inside]] = True
    return out


def _to_box_frames(xyz: np.ndarray, center: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Points (N, 2 or 3) into their boxes' frames (centre at the origin, x along the heading);
    `center` (N, same width) or broadcastable, `yaw` (N,)."""
    d = xyz - center
    c, s = np.cos(yaw), np.sin(yaw)
    out = d.copy()
    out[:, 0] = d[:, 0] * c + d[:, 1] * s
    out[:, 1] = -d[:, 0] * s + d[:, 1] * c
    return out


def _rotate_per_point(xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([xy[:, 0] * c - xy[:, 1] * s, xy[:, 0] * s + xy[:, 1] * c], axis=1)


def _concat_ranges(starts: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the ranges [start, start + count) back to back, and which range each came from."""
    total = int(counts.sum())
    owner = np.repeat(np.arange(len(counts)), counts)
    first = np.cumsum(counts) - counts
    return starts[owner] + (np.arange(total) - first[owner]), owner


# ------------------------------------------------------------------------------------------ database


class _ArrayAppender:
    """Streams rows of one dtype and width to a raw file, then turns it into a .npy (bounded memory)."""

    def __init__(self, path: Path, dtype: np.dtype, width: int | None):
        self.path, self.dtype, self.width = path, np.dtype(dtype), width
        self.raw = path.with_suffix(".raw.tmp")
        self.f = open(self.raw, "wb")
        self.rows = 0

    def append(self, rows: np.ndarray) -> int:
        start = self.rows
        self.f.write(np.ascontiguousarray(rows, dtype=self.dtype).tobytes())
        self.rows += len(rows)
        return start

    def finish(self, chunk_rows: int = 1 << 20) -> None:
        self.f.close()
        shape = (self.rows,) if self.width is None else (self.rows, self.width)
        if self.rows == 0:  # memory maps cannot be empty
            np.save(self.path, np.zeros(shape, self.dtype), allow_pickle=False)
            self.raw.unlink()
            return
        out = np.lib.format.open_memmap(self.path, mode="w+", dtype=self.dtype, shape=shape)
        src = np.memmap(self.raw, dtype=self.dtype, mode="r", shape=shape)
        for i in range(0, self.rows, chunk_rows):
            out[i : i + chunk_rows] = src[i : i + chunk_rows]
        out.flush()
        del out, src
        self.raw.unlink()


@dataclass
class GTDatabase:
    """Objects cropped from training frames; points in each object's box frame (see module doc).

    Object i owns `lidar_points[lidar_start[i] : lidar_start[i] + num_lidar_pts[i]]` (LIDAR
    columns, x y z relative to the box centre and rotated into its heading) and likewise radar
    rows (RADAR columns; x y and vx_comp vy_comp in the box frame, z the loader's constant as
    recorded) with their `radar_channel`.
    """

    root: Path
    classes: tuple[str, ...]
    boxes: Boxes  # at the recorded position, LiDAR frame of the source keyframe
    lidar_start: np.ndarray  # (N,) int64
    num_lidar_pts: np.ndarray  # (N,) int64
    radar_start: np.ndarray
    num_radar_pts: np.ndarray
    sample_tokens: list[str]
    scene_names: list[str]
    annotation_tokens: list[str]
    instance_tokens: list[str]
    attributes: list[str]
    visibility: np.ndarray  # (N,) int
    min_lidar_points: int
    radar_bev_margin: float
    lidar_points: np.ndarray = field(repr=False)  # (P, 5) float32, memory-mapped
    radar_points: np.ndarray = field(repr=False)  # (R, 7) float32
    radar_channel: np.ndarray = field(repr=False)  # (R,) int8

    def __len__(self) -> int:
        return len(self.boxes)

    def class_counts(self) -> dict[str, int]:
        n = np.bincount(self.boxes.labels, minlength=len(self.classes))
        return {c: int(k) for c, k in zip(self.classes, n)}

    def placed(self, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """LiDAR points, radar points and radar channels of objects `indices` at their recorded pose."""
        idx = np.asarray(indices, dtype=np.int64)
        b = self.boxes
        rows, owner = _concat_ranges(self.lidar_start[idx], self.num_lidar_pts[idx])
        lidar = np.array(self.lidar_points[rows], dtype=np.float32)
        yaw, center = b.yaw[idx][owner], b.center[idx][owner]
        xyz = lidar[:, _LXYZ].astype(np.float64)
        xyz[:, :2] = _rotate_per_point(xyz[:, :2], yaw)
        lidar[:, _LXYZ] = xyz + center

        rows, owner = _concat_ranges(self.radar_start[idx], self.num_radar_pts[idx])
        radar = np.array(self.radar_points[rows], dtype=np.float32)
        yaw, center = b.yaw[idx][owner], b.center[idx][owner]
        radar[:, [_RX, _RY]] = _rotate_per_point(radar[:, [_RX, _RY]].astype(np.float64), yaw) + center[:, :2]
        radar[:, [_RVX, _RVY]] = _rotate_per_point(radar[:, [_RVX, _RVY]].astype(np.float64), yaw)
        return lidar, radar, np.array(self.radar_channel[rows], dtype=np.int8)

    @classmethod
    def load(cls, root: str | Path) -> "GTDatabase":
        root = Path(root)
        index_path = root / INDEX_FILE
        index = read_json(index_path, "GT database index", " (build it with build_gt_database)")
        return _from_index(root, index_path, index)


def _from_index(root: Path, index_path: Path, index: Any) -> GTDatabase:
    def bad(problem: str) -> DataFileError:
        return DataFileError(index_path, problem)

    if not isinstance(index, dict) or index.get("format") != DATABASE_FORMAT:
        raise bad(f"not a {DATABASE_FORMAT} index (its 'format' is {index.get('format') if isinstance(index, dict) else None!r})")
    if index.get("version") != DATABASE_VERSION:
        raise bad(f"GT database version {index.get('version')!r}; this code reads version {DATABASE_VERSION}")
    if tuple(index.get("lidar_columns", ())) != LIDAR.columns or tuple(index.get("radar_columns", ())) != RADAR.columns:
        raise bad(f"point columns {index.get('lidar_columns')} / {index.get('radar_columns')} are not {LIDAR.columns} / {RADAR.columns}")
    objs = index.get("objects")
    keys = ("class", "center", "lwh", "yaw", "velocity", "lidar_start", "num_lidar_pts", "radar_start",
            "num_radar_pts", "sample_token", "scene_name", "annotation_token", "instance_token", "attribute", "visibility")
    if not isinstance(objs, dict) or any(k not in objs for k in keys):
        raise bad(f"'objects' must hold the lists {', '.join(keys)}")
    n = len(objs["class"])
    if any(len(objs[k]) != n for k in keys):
        raise bad("the per-object lists in 'objects' have different lengths")
    classes = tuple(index.get("classes", ()))
    lookup = {c: i for i, c in enumerate(classes)}
    unknown = sorted({c for c in objs["class"] if c not in lookup}, key=str)
    if unknown:
        raise bad(f"objects of classes {unknown} not in the index's classes {classes}")
    try:
        labels = np.array([lookup[c] for c in objs["class"]], dtype=np.int64).reshape(n)
        boxes = Boxes(
            np.asarray(objs["center"], np.float64).reshape(n, 3), np.asarray(objs["lwh"], np.float64).reshape(n, 3),
            np.asarray(objs["yaw"], np.float64).reshape(n),
            np.asarray(objs["velocity"], dtype=np.float64).reshape(n, 2),  # null -> NaN
            labels, classes=classes,
        )
        ints = {k: np.asarray(objs[k], dtype=np.int64).reshape(n) for k in ("lidar_start", "num_lidar_pts", "radar_start", "num_radar_pts", "visibility")}
    except (TypeError, ValueError) as e:
        raise bad(f"malformed object fields: {e}") from None

    def array(name: str, dtype: str, width: int | None) -> np.ndarray:
        path = root / name
        try:
            a = np.load(path, mmap_mode="r", allow_pickle=False)
        except FileNotFoundError:
            raise DataFileError(path, "GT database array does not exist") from None
        except (OSError, ValueError) as e:
            raise DataFileError(path, f"cannot read GT database array: {e}") from None
        want = (a.shape[0],) if width is None else (a.shape[0], width)
        if a.dtype != np.dtype(dtype) or a.shape != want:
            raise DataFileError(path, f"expected {dtype} of shape (N{'' if width is None else f', {width}'}), got {a.dtype} {a.shape}")
        return a

    lidar = array(LIDAR_POINTS_FILE, "<f4", len(LIDAR))
    radar = array(RADAR_POINTS_FILE, "<f4", len(RADAR))
    channel = array(RADAR_CHANNEL_FILE, "i1", None)
    if len(channel) != len(radar):
        raise DataFileError(root / RADAR_CHANNEL_FILE, f"{len(channel)} radar channels for {len(radar)} radar points")
    for start, count, arr, name in (("lidar_start", "num_lidar_pts", lidar, LIDAR_POINTS_FILE), ("radar_start", "num_radar_pts", radar, RADAR_POINTS_FILE)):
        s, c = ints[start], ints[count]
        if n and (s.min() < 0 or c.min() < 0 or (s + c).max() > len(arr)):
            raise bad(f"object ranges {start}/{count} run outside {name} ({len(arr)} rows)")
    return GTDatabase(
        root=root, classes=classes, boxes=boxes,
        lidar_start=ints["lidar_start"], num_lidar_pts=ints["num_lidar_pts"],
        radar_start=ints["radar_start"], num_radar_pts=ints["num_radar_pts"],
        sample_tokens=list(objs["sample_token"]), scene_names=list(objs["scene_name"]),
        annotation_tokens=list(objs["annotation_token"]), instance_tokens=list(objs["instance_token"]),
        attributes=list(objs["attribute"]), visibility=ints["visibility"],
        min_lidar_points=int(index.get("min_lidar_points", 0)), radar_bev_margin=float(index.get("radar_bev_margin_m", 0.0)),
        lidar_points=lidar, radar_points=radar, radar_channel=channel,
    )


def build_gt_database(
    frames: Iterable[Frame],
    out_dir: str | Path,
    *,
    min_lidar_points: int = MIN_LIDAR_POINTS,
    radar_bev_margin: float = RADAR_BEV_MARGIN_M,
    overwrite: bool = False,
    total: int | None = None,
) -> GTDatabase:
    """Crop every GT object with >= `min_lidar_points` LiDAR points from `frames` into `out_dir`.

    Give it the training split only: pasting validation objects into training frames leaks them.
    `total` sizes the progress bar when `frames` has no len().
    """
    if min_lidar_points < 0:
        raise ValueError(f"min_lidar_points must be >= 0, got {min_lidar_points}")
    if not (np.isfinite(radar_bev_margin) and radar_bev_margin >= 0):
        raise ValueError(f"radar_bev_margin must be a finite distance >= 0 (m), got {radar_bev_margin}")
    out = Path(out_dir)
    if (out / INDEX_FILE).exists() and not overwrite:
        raise FileExistsError(f"{out / INDEX_FILE}: a GT database is already there; pass overwrite=True to replace it")
    out.mkdir(parents=True, exist_ok=True)
    (out / INDEX_FILE).unlink(missing_ok=True)  # an old index must never describe the new arrays
    if total is None and hasattr(frames, "__len__"):
        total = len(frames)  # type: ignore[arg-type]

    lidar_out = _ArrayAppender(out / LIDAR_POINTS_FILE, np.dtype("<f4"), len(LIDAR))
    radar_out = _ArrayAppender(out / RADAR_POINTS_FILE, np.dtype("<f4"), len(RADAR))
    channel_out = _ArrayAppender(out / RADAR_CHANNEL_FILE, np.dtype("i1"), None)
    objs: dict[str, list] = {k: [] for k in (
        "class", "center", "lwh", "yaw", "velocity", "lidar_start", "num_lidar_pts", "radar_start",
        "num_radar_pts", "sample_token", "scene_name", "annotation_token", "instance_token", "attribute", "visibility")}
    classes: tuple[str, ...] | None = None
    n_frames = n_skipped = 0
    try:
        for frame in tqdm(frames, total=total, desc="GT database", unit="frame"):
            n_frames += 1
            gt, b = frame.gt, frame.gt.boxes
            if classes is None:
                classes = b.classes
            elif b.classes != classes:
                raise ValueError(f"frame {frame.sample_token}: classes {b.classes} differ from the first frame's {classes}")
            if len(b) == 0:
                continue
            inside = points_in_boxes(LIDAR.cols(frame.lidar, "x", "y", "z"), b.center, b.lwh, b.yaw)  # (P, B)
            counts = inside.sum(axis=0)
            kept = np.flatnonzero(counts >= min_lidar_points)
            n_skipped += len(b) - len(kept)
            if not len(kept):
                continue
            kb = b.select(kept)
            # All (object, point) pairs at once, grouped by object in `kept` order.
            owner, rows = np.nonzero(inside[:, kept].T)
            lid = frame.lidar[rows]
            lid[:, _LXYZ] = _to_box_frames(lid[:, _LXYZ].astype(np.float64), kb.center[owner], kb.yaw[owner])
            r_owner, r_rows = np.nonzero(radar_in_footprints(frame.radar, kb, radar_bev_margin).T)
            rad = frame.radar[r_rows]
            yaw_r = kb.yaw[r_owner]
            rad[:, [_RX, _RY]] = _to_box_frames(rad[:, [_RX, _RY]].astype(np.float64), kb.center[r_owner, :2], yaw_r)
            rad[:, [_RVX, _RVY]] = _to_box_frames(rad[:, [_RVX, _RVY]].astype(np.float64), np.zeros(2), yaw_r)
            n_lid = counts[kept]
            n_rad = np.bincount(r_owner, minlength=len(kept))
            objs["lidar_start"] += (lidar_out.append(lid) + np.cumsum(n_lid) - n_lid).tolist()
            objs["radar_start"] += (radar_out.append(rad) + np.cumsum(n_rad) - n_rad).tolist()
            channel_out.append(frame.radar_channel[r_rows])
            objs["num_lidar_pts"] += n_lid.tolist()
            objs["num_radar_pts"] += n_rad.tolist()
            objs["class"] += kb.label_names()
            objs["center"] += kb.center.tolist()
            objs["lwh"] += kb.lwh.tolist()
            objs["yaw"] += kb.yaw.tolist()
            objs["velocity"] += [[None if np.isnan(v) else v for v in row] for row in kb.velocity.tolist()]
            objs["sample_token"] += [frame.sample_token] * len(kept)
            objs["scene_name"] += [frame.scene_name] * len(kept)
            objs["annotation_token"] += [gt.tokens[k] for k in kept]
            objs["instance_token"] += [gt.instance_tokens[k] for k in kept]
            objs["attribute"] += [gt.attributes[k] for k in kept]
            objs["visibility"] += gt.visibility[kept].astype(int).tolist()
    finally:
        for appender in (lidar_out, radar_out, channel_out):
            appender.finish()
    index = {
        "format": DATABASE_FORMAT,
        "version": DATABASE_VERSION,
        "classes": list(classes or CLASSES),
        "lidar_columns": list(LIDAR.columns),
        "radar_columns": list(RADAR.columns),
        "min_lidar_points": int(min_lidar_points),
        "radar_bev_margin_m": float(radar_bev_margin),
        "num_frames": n_frames,
        "objects": objs,
    }
    tmp = out / (INDEX_FILE + ".tmp")
    tmp.write_text(json.dumps(index, allow_nan=False))
    tmp.replace(out / INDEX_FILE)  # the index appears last, only once the arrays are complete
    db = GTDatabase.load(out)
    log.info("GT database %s: %d objects from %d frames (%d boxes under %d LiDAR points skipped): %s",
             out, len(db), n_frames, n_skipped, min_lidar_points, db.class_counts())
    return db


# ------------------------------------------------------------------------------------------ pasting


@dataclass(frozen=True)
class GTPasteConfig:
    """How `GTPaste` samples: per-class target counts and whether radar returns travel too."""

    sample_groups: Mapping[str, int] = field(default_factory=lambda: dict(NUSCENES_SAMPLE_GROUPS))
    paste_radar: bool = True  # False: the paper's LiDAR-only paste (frame radar left untouched)

    def __post_init__(self) -> None:
        for name, n in self.sample_groups.items():
            if not isinstance(n, (int, np.integer)) or n < 0:
                raise ValueError(f"GTPasteConfig.sample_groups[{name!r}] must be an integer >= 0, got {n!r}")

    @classmethod
    def for_classes(cls, classes: Sequence[str], paste_radar: bool = True) -> "GTPasteConfig":
        """The nuScenes targets of the classes a model predicts (`DetectorConfig.classes`): objects of any
        other class are never pasted, as mmdet3d's sampler over a 7-class dataset holds none. Existing
        boxes of every class still block a paste (they are real objects in the scene)."""
        unknown = [c for c in classes if c not in NUSCENES_SAMPLE_GROUPS]
        if unknown or not classes:
            raise ValueError(f"GTPasteConfig.for_classes: need classes out of {CLASSES}, got {tuple(classes)}")
        return cls({c: n for c, n in NUSCENES_SAMPLE_GROUPS.items() if c in classes}, paste_radar)


class GTPaste:
    """`GTPaste(database, config)(frame, rng) -> Frame` with database objects pasted in place."""

    def __init__(self, database: GTDatabase, config: GTPasteConfig | None = None):
        config = GTPasteConfig() if config is None else config
        unknown = [c for c in config.sample_groups if c not in database.classes]
        if unknown:
            raise ValueError(f"GTPasteConfig.sample_groups names {unknown}, not classes of the database {database.classes}")
        self.db, self.config = database, config
        labels = database.boxes.labels
        # (label, target, pool of database indices) in the config's class order, like mmdet3d.
        self._groups = [
            (database.classes.index(c), int(n), np.flatnonzero(labels == database.classes.index(c)))
            for c, n in config.sample_groups.items()
        ]
        for c, (_, n, pool) in zip(config.sample_groups, self._groups):
            if n and not len(pool):
                log.warning("GT database %s has no %s objects: none will be pasted", database.root, c)

    def sample(self, boxes: Boxes, rng: np.random.Generator) -> np.ndarray:
        """Database indices to paste next to `boxes`: per-class top-up, collision-free.

        Candidates are drawn per class in `sample_groups` order (without replacement, from `rng`)
        and accepted greedily: one that overlaps an existing box or an earlier accepted one is
        dropped. (mmdet3d's `sample_class_v2` keeps the later of two colliding candidates instead;
        either way the result has no overlaps.)
        """
        have = np.bincount(boxes.labels, minlength=len(self.db.classes))
        drawn = [
            rng.choice(pool, size=min(target - have[label], len(pool)), replace=False)
            for label, target, pool in self._groups
            if target > have[label] and len(pool)
        ]
        if not drawn:
            return np.zeros(0, np.int64)
        cand = np.concatenate(drawn)
        cb = self.db.boxes
        c, lw, yaw = cb.center[cand], cb.lwh[cand], cb.yaw[cand]
        coll = bev_boxes_overlap(c, lw, yaw, np.concatenate([boxes.center, c]), np.concatenate([boxes.lwh, lw]),
                                 np.concatenate([boxes.yaw, yaw]))
        blocked, mutual = coll[:, : len(boxes)].any(axis=1), coll[:, len(boxes) :]
        accepted = np.zeros(len(cand), dtype=bool)
        for i in range(len(cand)):  # one step per candidate object: first drawn wins a collision
            accepted[i] = not blocked[i] and not (mutual[i] & accepted).any()
        return cand[accepted]

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        gt = frame.gt
        if gt.boxes.classes != self.db.classes:
            raise ValueError(f"frame {frame.sample_token}: classes {gt.boxes.classes} differ from the GT database's {self.db.classes}")
        chosen = self.sample(gt.boxes, rng)
        if not len(chosen):
            return frame.copy()
        db, b = self.db, self.db.boxes
        new_boxes = b.select(chosen)
        lidar_new, radar_new, channel_new = db.placed(chosen)

        # Existing points inside a pasted box would sit inside the pasted object: drop them (mmdet3d).
        keep = ~points_in_any_box(LIDAR.cols(frame.lidar, "x", "y", "z"), new_boxes)
        old = np.compress(keep, frame.lidar, axis=0)  # ~4x faster than boolean row indexing here
        # Keep the frame's layout, keyframe rows (dt == 0) first: the old keyframe prefix, the pasted
        # keyframe rows, then the older sweeps of both.
        not_key = LIDAR.col(old, "dt") != 0
        n_key = int(np.argmax(not_key)) if not_key.any() else len(old)
        new_key = LIDAR.col(lidar_new, "dt") == 0
        lidar = np.concatenate([old[:n_key], np.compress(new_key, lidar_new, axis=0), old[n_key:],
                                np.compress(~new_key, lidar_new, axis=0)])

        if self.config.paste_radar:
            keep_r = ~radar_in_footprints(frame.radar, new_boxes, db.radar_bev_margin).any(axis=1)
            radar = np.concatenate([np.compress(keep_r, frame.radar, axis=0), radar_new])
            radar_channel = np.concatenate([frame.radar_channel[keep_r], channel_new])
            n_radar = db.num_radar_pts[chosen]
        else:
            radar, radar_channel = frame.radar.copy(), frame.radar_channel.copy()
            n_radar = np.zeros(len(chosen), np.int64)

        ob = gt.boxes
        boxes = Boxes(
            np.concatenate([ob.center, new_boxes.center]), np.concatenate([ob.lwh, new_boxes.lwh]),
            np.concatenate([ob.yaw, new_boxes.yaw]), np.concatenate([ob.velocity, new_boxes.velocity]),
            np.concatenate([ob.labels, new_boxes.labels]),
            None if ob.scores is None else np.concatenate([ob.scores, np.ones(len(chosen))]), ob.classes,
        )
        new_gt = GroundTruth(
            boxes,
            list(gt.tokens) + [PASTED_TOKEN_PREFIX + db.annotation_tokens[i] for i in chosen],
            list(gt.instance_tokens) + [PASTED_TOKEN_PREFIX + db.instance_tokens[i] for i in chosen],
            list(gt.attributes) + [db.attributes[i] for i in chosen],
            np.concatenate([gt.num_lidar_pts, db.num_lidar_pts[chosen]]),
            np.concatenate([gt.num_radar_pts, n_radar]),
            np.concatenate([gt.visibility, db.visibility[chosen]]),
        )
        return frame.copy(lidar=lidar, radar=radar, radar_channel=radar_channel, gt=new_gt)
