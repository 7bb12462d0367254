"""Write a `Drive` as a nuScenes dataset folder that `nuscenes.nuscenes.NuScenes` loads.

The folder is what the real dataset looks like: `<dataroot>/<version>/` with all 13 tables,
`samples/<CHANNEL>/` (keyframes), `sweeps/<CHANNEL>/` (the rest) and `maps/<token>.png`.
It is planned in memory first (`plan_dataset`: every check, every record, no I/O), then written:
point files and maps, then the tables into a hidden folder that is renamed to `<version>` last,
so a crash never leaves a table folder that looks complete.

Conventions copied from the real v1.0 tables:
- tokens are 32 lowercase hex characters; ours are an MD5 of version / scene / role / index, so
  the same Drive gives byte-identical files;
- an ego_pose record shares its token with its sample_data record (as in the real tables);
- a sweep's `sample_token` is the sample of the next keyframe of its channel at or after it
  (the real RADAR_FRONT sweep at 1532402927814384 µs points to sample 39586f9d..., the sample
  after it); sweeps after a channel's last keyframe belong to the last sample. The devkit's
  `get_boxes` relies on this: it interpolates between that sample and the one before;
- one map per location, category "semantic_prior", a 0/255 PNG at 0.1 m per pixel with global
  (0, 0) at its bottom-left corner (`nuscenes.utils.map_mask.MapMask`).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import operator
import os
import shutil
from collections import defaultdict
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import cv2  # opencv-python-headless: thick polylines in C
import numpy as np
from PIL import Image  # the devkit reads masks with PIL
from tqdm import tqdm

from lirafusion.data.drive import Annotation, Drive, Scene, SensorSpec, Sweep
from lirafusion.data.pointfiles import RADAR_DTYPE, write_lidar_bin, write_radar_pcd
from lirafusion.data.schema import LIDAR_FILE
from lirafusion.data.sensors import LIDAR_CHANNEL
from lirafusion.errors import DatasetError
from lirafusion.files import TABLE_CAP, read_input

log = logging.getLogger(__name__)

# The real nuScenes vocabulary tables (package data), copied byte for byte into every dataset.
TABLES_DIR = Path(__file__).with_name("tables")
VOCABULARY_TABLES: tuple[str, ...] = ("attribute", "category", "sensor", "visibility")
# The 13 tables the devkit's NuScenes loads (nuscenes.py `table_names`), in file-name order.
ALL_TABLES: tuple[str, ...] = (
    "attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
    "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility",
)

# Map masks (nuscenes.utils.map_mask.MapMask): native resolution 0.1 m/px, foreground 255.
MAP_RESOLUTION_M = 0.1
MAP_FOREGROUND = 255
_FOREGROUND_LUT = np.full(256, MAP_FOREGROUND, np.uint8)
_FOREGROUND_LUT[0] = 0
MAP_CATEGORY = "semantic_prior"
# The devkit's render_sample_data underlays the map by cropping axes_limit * sqrt(2) around the ego
# (axes_limit defaults to 40 m: 56.6 m); masks we rasterize reach this far beyond the ego path.
MAP_MARGIN_M = 60.0
# Half the width of the drivable corridor rasterized around an ego path with no map: a two-lane
# road (2 x 3.5 m) plus shoulders and parking lanes on both sides.
DRIVABLE_HALF_WIDTH_M = 10.0
# A rasterized mask spans global (0, 0) to the poses: refuse absurd sizes (uint8: 1 byte per pixel).
MAX_MASK_PIXELS = 400_000_000

ANNOTATION_QUATERNION_TOL = 1e-3  # |q| must be 1 within this (float32 inputs are fine)


class Modality(str, Enum):
    """A sensor's modality, as the sensor table spells it."""

    LIDAR = "lidar"
    RADAR = "radar"
    CAMERA = "camera"


FILE_SUFFIX: dict[Modality, str] = {Modality.LIDAR: ".pcd.bin", Modality.RADAR: ".pcd"}


def make_token(*parts: object) -> str:
    """A deterministic nuScenes token: the MD5 hex digest (32 lowercase hex chars) of the parts joined by '/'."""
    return hashlib.md5("/".join(str(p) for p in parts).encode("utf-8"), usedforsecurity=False).hexdigest()


# ----- the vocabulary: category, attribute, visibility, sensor -----


@dataclass(frozen=True)
class Vocabulary:
    """The four real vocabulary tables and the lookups the writer needs from them."""

    raw: dict[str, bytes]  # table name -> the file's bytes, copied verbatim
    category_tokens: dict[str, str]  # name -> token
    attribute_tokens: dict[str, str]
    visibility_tokens: frozenset[str]  # "1".."4"
    sensors: dict[str, tuple[str, Modality]]  # channel -> (sensor token, modality)

    @classmethod
    def load(cls, tables_dir: Path = TABLES_DIR) -> "Vocabulary":
        raw = {t: read_input(tables_dir / f"{t}.json", "vocabulary table", TABLE_CAP) for t in VOCABULARY_TABLES}
        tables = {t: json.loads(b) for t, b in raw.items()}
        return cls(
            raw=raw,
            category_tokens={r["name"]: r["token"] for r in tables["category"]},
            attribute_tokens={r["name"]: r["token"] for r in tables["attribute"]},
            visibility_tokens=frozenset(r["token"] for r in tables["visibility"]),
            sensors={r["channel"]: (r["token"], Modality(r["modality"])) for r in tables["sensor"]},
        )


# ----- the plan: everything to write, checked -----


@dataclass(frozen=True)
class PointFile:
    """One sweep's point file: where it goes (relative to the dataroot) and what it holds."""

    filename: str
    modality: Modality
    points: np.ndarray


@dataclass(frozen=True)
class MapRaster:
    """One map's mask PNG: uint8, 0 or MAP_FOREGROUND."""

    filename: str
    mask: np.ndarray


@dataclass
class DatasetPlan:
    """Every record of the 9 generated tables, every point file and map mask of one dataset."""

    version: str
    vocabulary: Vocabulary
    tables: dict[str, list[dict]]  # the generated tables (not the vocabulary ones)
    point_files: list[PointFile]
    maps: list[MapRaster]


def _int(value: object, what: str) -> int:
    try:
        return operator.index(value)  # ints and numpy integers; floats and bools-as-text refused
    except TypeError:
        raise ValueError(f"{what} must be an integer, got {value!r} ({type(value).__name__})") from None


def _floats(values: np.ndarray) -> list[float]:
    return [float(v) for v in np.asarray(values, dtype=np.float64).reshape(-1)]


def _check_name(text: str, what: str) -> None:
    # "__" separates the parts of a nuScenes file name; a path separator would leave samples/<CHANNEL>/.
    if not text or text.strip() != text or "/" in text or "\\" in text or "__" in text:
        raise ValueError(f"{what} {text!r} cannot be used in nuScenes file names (empty, surrounding spaces, '/', '\\' or '__')")


def _log_name(scene: Scene) -> str:
    """The log file name: Scene.logfile, or one made from the vehicle, the date and the (unique) scene name."""
    return scene.logfile or f"{scene.vehicle}-{scene.date_captured}-{scene.name}"


@dataclass(frozen=True)
class _ChannelSweeps:
    """One channel's sweeps of one scene, sorted by time, with the sample index each belongs to."""

    spec: SensorSpec
    modality: Modality
    sweeps: list[Sweep]
    timestamps: np.ndarray  # (n,) int64 µs
    sample_index: np.ndarray  # (n,) int64: the keyframe each sweep's sample_token points to


def _check_sensors(scene: Scene, vocab: Vocabulary) -> dict[str, tuple[SensorSpec, Modality]]:
    where = f"scene {scene.name!r}"
    out: dict[str, tuple[SensorSpec, Modality]] = {}
    for spec in scene.sensors:
        if spec.channel in out:
            raise ValueError(f"{where}: sensor channel {spec.channel} is listed twice in Scene.sensors")
        if spec.channel not in vocab.sensors:
            raise ValueError(f"{where}: unknown sensor channel {spec.channel!r}; nuScenes channels are {sorted(vocab.sensors)}")
        modality = vocab.sensors[spec.channel][1]
        if spec.modality and spec.modality != modality.value:
            raise ValueError(f"{where}: sensor {spec.channel} has modality {spec.modality!r}, nuScenes says {modality.value!r}")
        rot = np.asarray(spec.mount.rotation, dtype=np.float64)
        if not (np.all(np.isfinite(rot)) and np.all(np.isfinite(spec.mount.translation))) or np.linalg.norm(rot) == 0:
            raise ValueError(f"{where}: sensor {spec.channel} mount has a non-finite translation or a zero/non-finite rotation")
        out[spec.channel] = (spec, modality)
    if LIDAR_CHANNEL not in out:
        raise ValueError(f"{where}: Scene.sensors has no {LIDAR_CHANNEL}; nuScenes samples are its keyframes")
    return out


def _group_sweeps(scene: Scene, sensors: dict[str, tuple[SensorSpec, Modality]]) -> list[_ChannelSweeps]:
    """Sort each channel's sweeps by time and check the keyframes; the channels come in Scene.sensors order."""
    where = f"scene {scene.name!r}"
    n_keys = len(scene.keyframe_timestamps)
    by_channel: dict[str, list[Sweep]] = defaultdict(list)
    for sweep in scene.sweeps:
        if sweep.channel not in sensors:
            raise ValueError(f"{where}: a sweep of channel {sweep.channel!r} has no sensor in Scene.sensors ({list(sensors)})")
        by_channel[sweep.channel].append(sweep)

    out = []
    for channel, (spec, modality) in sensors.items():
        sweeps = by_channel.get(channel, [])
        if not sweeps:
            if channel == LIDAR_CHANNEL:
                raise ValueError(f"{where} channel {channel}: no sweeps; every keyframe needs a {channel} sweep")
            continue
        if modality not in FILE_SUFFIX:
            raise ValueError(f"{where} channel {channel}: {modality.value} sweeps are not supported (only LiDAR and radar point clouds)")
        what = f"{where} channel {channel}"
        stamps = np.array([_int(s.timestamp, f"{what}: sweep timestamp") for s in sweeps], dtype=np.int64)
        order = np.argsort(stamps, kind="stable")
        sweeps = [sweeps[i] for i in order]
        stamps = stamps[order]
        dup = np.flatnonzero(np.diff(stamps) == 0)
        if len(dup):
            raise ValueError(f"{what}: two sweeps share the timestamp {stamps[dup[0]]} µs (their files would collide)")

        keys = np.array([-1 if s.keyframe is None else _int(s.keyframe, f"{what}: Sweep.keyframe") for s in sweeps], dtype=np.int64)
        bad = keys[(keys != -1) & ((keys < 0) | (keys >= n_keys))]
        if len(bad):
            raise ValueError(f"{what}: sweep keyframe index {bad[0]} is outside 0..{n_keys - 1} (the scene has {n_keys} keyframes)")
        counts = np.bincount(keys[keys >= 0], minlength=n_keys)
        if np.any(counts == 0):
            k = int(np.flatnonzero(counts == 0)[0])
            raise ValueError(
                f"{what}: keyframe {k} has no sweep (every keyframe 0..{n_keys - 1} needs exactly one {channel} sweep "
                f"with keyframe == k)"
            )
        if np.any(counts > 1):
            k = int(np.flatnonzero(counts > 1)[0])
            raise ValueError(f"{what}: keyframe {k} has {counts[k]} sweeps; it needs exactly one")
        key_pos = np.flatnonzero(keys >= 0)
        if np.any(np.diff(keys[key_pos]) <= 0):
            raise ValueError(f"{what}: keyframe sweeps are not in keyframe order in time ({keys[key_pos].tolist()})")
        if channel == LIDAR_CHANNEL:
            want = np.asarray(scene.keyframe_timestamps, dtype=np.int64)
            off = np.flatnonzero(stamps[key_pos] != want)
            if len(off):
                k = int(off[0])
                raise ValueError(
                    f"{what}: keyframe {k} sweep is at {stamps[key_pos[k]]} µs but keyframe_timestamps[{k}] is {want[k]} µs"
                )

        # The sample of the next keyframe sweep at or after each sweep; after the last one, the last sample.
        n = len(sweeps)
        pos = np.where(keys >= 0, np.arange(n), n)
        next_key = np.minimum.accumulate(pos[::-1])[::-1]
        sample_index = np.where(next_key < n, keys[np.minimum(next_key, n - 1)], n_keys - 1)

        for s in sweeps:
            at = f"{what} sweep at {s.timestamp} µs"
            points = np.asarray(s.points)
            if modality is Modality.LIDAR:
                LIDAR_FILE.check(points, at)
            elif points.dtype != RADAR_DTYPE:
                raise ValueError(f"{at}: radar points must be a structured RADAR_DTYPE array, got {points.dtype}")
            pose = s.ego_pose
            if not (np.all(np.isfinite(pose.translation)) and np.all(np.isfinite(pose.rotation))) or not np.any(pose.rotation):
                raise ValueError(f"{at}: ego pose is not finite or has a zero rotation")
        out.append(_ChannelSweeps(spec, modality, sweeps, stamps, sample_index))
    return out


def _check_scene_header(scene: Scene) -> None:
    where = f"scene {scene.name!r}"
    _check_name(scene.name, "scene name")
    _check_name(_log_name(scene), f"{where}: log file name")
    if not scene.location:
        raise ValueError(f"{where}: Scene.location is empty (the map table groups logs by location)")
    stamps = [_int(t, f"{where}: keyframe timestamp") for t in scene.keyframe_timestamps]
    if not stamps:
        raise ValueError(f"{where}: no keyframes (keyframe_timestamps is empty)")
    if any(b <= a for a, b in zip(stamps, stamps[1:])):
        raise ValueError(f"{where}: keyframe_timestamps must increase strictly")
    if len(scene.annotations) != len(stamps):
        raise ValueError(f"{where}: {len(scene.annotations)} annotation lists for {len(stamps)} keyframes (one list per keyframe)")


def _check_annotation(ann: Annotation, where: str, vocab: Vocabulary) -> None:
    if ann.category not in vocab.category_tokens:
        raise ValueError(f"{where}: unknown category {ann.category!r}; nuScenes categories are {sorted(vocab.category_tokens)}")
    if ann.attribute is not None and ann.attribute not in vocab.attribute_tokens:
        raise ValueError(f"{where}: unknown attribute {ann.attribute!r}; nuScenes attributes are {sorted(vocab.attribute_tokens)}")
    if str(ann.visibility) not in vocab.visibility_tokens:
        raise ValueError(f"{where}: visibility {ann.visibility!r} is not a nuScenes level {sorted(vocab.visibility_tokens)}")
    t, s, q = (np.asarray(v, dtype=np.float64).reshape(-1) for v in (ann.translation, ann.size, ann.rotation))
    if t.shape != (3,) or s.shape != (3,) or q.shape != (4,):
        raise ValueError(f"{where}: translation needs 3 numbers, size 3 (w l h), rotation 4 (w x y z)")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(s)) and np.all(s > 0)):
        raise ValueError(f"{where}: translation must be finite and size (w l h) positive, got {t.tolist()} / {s.tolist()}")
    if not np.all(np.isfinite(q)) or abs(np.linalg.norm(q) - 1.0) > ANNOTATION_QUATERNION_TOL:
        raise ValueError(f"{where}: rotation {q.tolist()} is not a unit quaternion (w x y z)")
    for name in ("num_lidar_pts", "num_radar_pts"):
        if _int(getattr(ann, name), f"{where}: {name}") < 0:
            raise ValueError(f"{where}: {name} is negative")


def _plan_annotations(scene: Scene, key: str, sample_tokens: list[str], vocab: Vocabulary,
                      tables: dict[str, list[dict]]) -> None:
    """instance and sample_annotation records; a track's annotations are linked in keyframe order."""
    tracks: dict[int, list[tuple[int, Annotation]]] = {}
    for k, anns in enumerate(scene.annotations):
        seen: set[int] = set()
        for ann in anns:
            tid = _int(ann.track_id, f"scene {scene.name!r} keyframe {k}: track_id")
            where = f"scene {scene.name!r} keyframe {k} track {tid}"
            if tid in seen:
                raise ValueError(f"{where}: the track has two annotations at this keyframe")
            seen.add(tid)
            _check_annotation(ann, where, vocab)
            tracks.setdefault(tid, []).append((k, ann))

    for tid in sorted(tracks):
        chain = tracks[tid]  # keyframe order already: keyframes were visited in order
        categories = {a.category for _, a in chain}
        if len(categories) > 1:
            raise ValueError(
                f"scene {scene.name!r} track {tid}: one track, several categories {sorted(categories)} (an instance has one)"
            )
        instance = make_token(key, "instance", tid)
        tokens = [make_token(key, "sample_annotation", tid, k) for k, _ in chain]
        for i, (k, ann) in enumerate(chain):
            tables["sample_annotation"].append({
                "token": tokens[i],
                "sample_token": sample_tokens[k],
                "instance_token": instance,
                "visibility_token": str(ann.visibility),
                "attribute_tokens": [] if ann.attribute is None else [vocab.attribute_tokens[ann.attribute]],
                "translation": _floats(ann.translation),
                "size": _floats(ann.size),
                "rotation": _floats(ann.rotation),
                "prev": tokens[i - 1] if i > 0 else "",
                "next": tokens[i + 1] if i + 1 < len(chain) else "",
                "num_lidar_pts": int(ann.num_lidar_pts),
                "num_radar_pts": int(ann.num_radar_pts),
            })
        tables["instance"].append({
            "token": instance,
            "category_token": vocab.category_tokens[chain[0][1].category],
            "nbr_annotations": len(chain),
            "first_annotation_token": tokens[0],
            "last_annotation_token": tokens[-1],
        })


def _plan_scene(version: str, scene: Scene, vocab: Vocabulary, tables: dict[str, list[dict]],
                files: list[PointFile]) -> tuple[str, np.ndarray]:
    """Append one scene's records; returns its log token and its ego xy positions in time order."""
    _check_scene_header(scene)
    sensors = _check_sensors(scene, vocab)
    channels = _group_sweeps(scene, sensors)
    key = f"{version}/{scene.name}"
    logfile = _log_name(scene)
    scene_token, log_token = make_token(key, "scene"), make_token(key, "log")
    n_keys = len(scene.keyframe_timestamps)
    sample_tokens = [make_token(key, "sample", k) for k in range(n_keys)]

    tables["log"].append({"token": log_token, "logfile": logfile, "vehicle": scene.vehicle,
                          "date_captured": scene.date_captured, "location": scene.location})
    tables["scene"].append({"token": scene_token, "log_token": log_token, "nbr_samples": n_keys,
                            "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1],
                            "name": scene.name, "description": scene.description})
    for k, ts in enumerate(scene.keyframe_timestamps):
        tables["sample"].append({"token": sample_tokens[k], "timestamp": int(ts),
                                 "prev": sample_tokens[k - 1] if k > 0 else "",
                                 "next": sample_tokens[k + 1] if k + 1 < n_keys else "", "scene_token": scene_token})
    for spec, _ in sensors.values():
        tables["calibrated_sensor"].append({
            "token": make_token(key, "calibrated_sensor", spec.channel),
            "sensor_token": vocab.sensors[spec.channel][0],
            "translation": _floats(spec.mount.translation),
            "rotation": _floats(spec.mount.rotation),
            "camera_intrinsic": [list(map(float, row)) for row in spec.camera_intrinsic],
        })

    stamps, xy = [], []
    for ch in channels:
        channel = ch.spec.channel
        cs_token = make_token(key, "calibrated_sensor", channel)
        tokens = [make_token(key, "sample_data", channel, i) for i in range(len(ch.sweeps))]
        for i, sweep in enumerate(ch.sweeps):
            is_key = sweep.keyframe is not None
            ts = int(ch.timestamps[i])
            filename = f"{'samples' if is_key else 'sweeps'}/{channel}/{logfile}__{channel}__{ts}{FILE_SUFFIX[ch.modality]}"
            # The real tables give an ego_pose the token of its sample_data.
            tables["ego_pose"].append({"token": tokens[i], "timestamp": ts,
                                       "rotation": _floats(sweep.ego_pose.rotation),
                                       "translation": _floats(sweep.ego_pose.translation)})
            tables["sample_data"].append({
                "token": tokens[i],
                "sample_token": sample_tokens[int(ch.sample_index[i])],
                "ego_pose_token": tokens[i],
                "calibrated_sensor_token": cs_token,
                "timestamp": ts,
                "fileformat": "pcd",
                "is_key_frame": is_key,
                "height": 0,
                "width": 0,
                "filename": filename,
                "prev": tokens[i - 1] if i > 0 else "",
                "next": tokens[i + 1] if i + 1 < len(tokens) else "",
            })
            files.append(PointFile(filename, ch.modality, np.asarray(sweep.points)))
            stamps.append(ts)
            xy.append(sweep.ego_pose.translation[:2])
    _plan_annotations(scene, key, sample_tokens, vocab, tables)
    order = np.argsort(np.asarray(stamps), kind="stable")
    return log_token, np.asarray(xy, dtype=np.float64)[order]


# ----- maps -----


def _pixel_coords(xy: np.ndarray, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Global xy -> (column, row) exactly as MapMask.to_pixel_coords rounds them."""
    px = np.round(xy[:, 0] / MAP_RESOLUTION_M).astype(np.int64)
    py = np.round(height - xy[:, 1] / MAP_RESOLUTION_M).astype(np.int64)
    return px, py


def rasterize_drivable(paths: list[np.ndarray], half_width_m: float = DRIVABLE_HALF_WIDTH_M,
                       margin_m: float = MAP_MARGIN_M) -> np.ndarray:
    """A drivable-area mask (uint8 0/255, MapMask convention) of corridors around ego paths.

    The image spans global (0, 0) (its bottom-left pixel) to the farthest pose plus `margin_m`.
    """
    xy = np.concatenate(paths)
    width = math.ceil((xy[:, 0].max() + margin_m) / MAP_RESOLUTION_M)
    height = math.ceil((xy[:, 1].max() + margin_m) / MAP_RESOLUTION_M)
    if width * height > MAX_MASK_PIXELS:
        raise ValueError(
            f"a map mask from global (0, 0) to the ego poses (up to x={xy[:, 0].max():.0f}, y={xy[:, 1].max():.0f} m) "
            f"would be {width} x {height} pixels at {MAP_RESOLUTION_M} m; move the drive nearer the origin"
        )
    mask = np.zeros((height, width), dtype=np.uint8)
    thickness = max(1, round(2 * half_width_m / MAP_RESOLUTION_M))
    for path in paths:
        px, py = _pixel_coords(path, height)
        pts = np.stack([px, py], axis=1).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(mask, [pts], isClosed=False, color=MAP_FOREGROUND, thickness=thickness)
        if len(path) == 1:  # a parked ego: polylines draws nothing for one point
            cv2.circle(mask, (int(px[0]), int(py[0])), thickness // 2, MAP_FOREGROUND, thickness=-1)
    return mask


def _scene_mask(scene: Scene) -> np.ndarray:
    m = np.asarray(scene.map_mask)
    if m.ndim != 2 or m.size == 0:
        raise ValueError(f"scene {scene.name!r}: map_mask must be a non-empty 2D array (rows, cols), got shape {m.shape}")
    # Drivable is whatever is non-zero; the devkit tests pixels against 255.
    if m.dtype == np.uint8:  # a 256-entry table: one pass, the same bytes (docs/design.md §6 "What the simulator saves")
        return cv2.LUT(np.ascontiguousarray(m), _FOREGROUND_LUT)
    return np.where(m != 0, MAP_FOREGROUND, 0).astype(np.uint8)


def _plan_maps(version: str, drive: Drive, log_tokens: list[str], ego_xy: list[np.ndarray],
               tables: dict[str, list[dict]]) -> list[MapRaster]:
    """One map per location: the union of its scenes' masks (given, or rasterized around the ego path)."""
    for scene, xy in zip(drive.scenes, ego_xy):
        if np.any(xy <= 0):
            raise ValueError(
                f"scene {scene.name!r}: ego poses must have positive global x and y (the map mask puts global (0, 0) "
                f"at its bottom-left corner); the smallest are x={xy[:, 0].min():.2f}, y={xy[:, 1].min():.2f} m"
            )
        if xy.min() < MAP_MARGIN_M:
            log.warning("scene %r: ego poses come within %.1f m of the map origin; the devkit's map underlay "
                        "(render_sample_data) needs %.0f m around the ego", scene.name, xy.min(), MAP_MARGIN_M)

    locations = sorted({s.location for s in drive.scenes})
    rasters = []
    for location in locations:
        idx = [i for i, s in enumerate(drive.scenes) if s.location == location]
        masks = [_scene_mask(drive.scenes[i]) for i in idx if drive.scenes[i].map_mask is not None]
        no_map = [ego_xy[i] for i in idx if drive.scenes[i].map_mask is None]
        if no_map:
            masks.append(rasterize_drivable(no_map))
        height, width = max(m.shape[0] for m in masks), max(m.shape[1] for m in masks)
        mask = np.zeros((height, width), dtype=np.uint8)
        for m in masks:  # all share global (0, 0) at the bottom-left: align their bottom rows
            np.maximum(mask[height - m.shape[0]:, : m.shape[1]], m, out=mask[height - m.shape[0]:, : m.shape[1]])
        for i in idx:
            px, py = _pixel_coords(ego_xy[i], height)
            outside = (px < 0) | (px >= width) | (py < 0) | (py >= height)
            if np.any(outside):
                j = int(np.flatnonzero(outside)[0])
                raise ValueError(
                    f"scene {drive.scenes[i].name!r}: ego pose at global ({ego_xy[i][j, 0]:.2f}, {ego_xy[i][j, 1]:.2f}) m lies "
                    f"outside the {location} map mask ({width} x {height} px = {width * MAP_RESOLUTION_M:.1f} x "
                    f"{height * MAP_RESOLUTION_M:.1f} m from global (0, 0))"
                )
        token = make_token(version, "map", location)
        filename = f"maps/{token}.png"
        tables["map"].append({"category": MAP_CATEGORY, "token": token, "filename": filename,
                              "log_tokens": [log_tokens[i] for i in idx]})
        rasters.append(MapRaster(filename, mask))
    return rasters


# ----- planning and writing -----


def plan_dataset(drive: Drive, vocabulary: Vocabulary | None = None) -> DatasetPlan:
    """Check a Drive and build every record, point file and mask of its dataset; writes nothing.

    Raises ValueError naming the scene / channel / keyframe / track and the problem.
    """
    vocab = vocabulary or Vocabulary.load()
    _check_name(drive.version, "version")
    if not drive.scenes:
        raise ValueError(f"drive {drive.version!r} has no scenes")
    names = [s.name for s in drive.scenes]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"scene names must be unique (tokens derive from them): {dup} appear more than once")
    tables: dict[str, list[dict]] = {t: [] for t in ALL_TABLES if t not in VOCABULARY_TABLES}
    files: list[PointFile] = []
    log_tokens, ego_xy = [], []
    for scene in drive.scenes:
        lt, xy = _plan_scene(drive.version, scene, vocab, tables, files)
        log_tokens.append(lt)
        ego_xy.append(xy)
    seen: set[str] = set()
    for f in files:
        if f.filename in seen:
            raise ValueError(f"two sweeps would write the same file {f.filename} (scenes sharing a log file name and timestamps)")
        seen.add(f.filename)
    maps = _plan_maps(drive.version, drive, log_tokens, ego_xy, tables)
    return DatasetPlan(drive.version, vocab, tables, files, maps)


def _write_png(path: Path, mask: np.ndarray) -> None:
    Image.fromarray(mask, mode="L").save(path, format="PNG")


def _dump_table(records: list[dict]) -> bytes:
    # indent=0 is how the real tables are laid out (one value per line).
    return json.dumps(records, indent=0).encode("utf-8")


def write_dataset(drive: Drive, dataroot: str | Path, *, progress: bool = True, overwrite: bool = False) -> Path:
    """Write `drive` as a nuScenes dataset under `dataroot`; returns `dataroot`.

    `NuScenes(version=drive.version, dataroot=dataroot)` then loads it. Everything is checked
    before anything is written. Point files and maps go first, the tables last (into a hidden
    folder renamed to `<version>`), so a crash leaves no table folder. An existing
    `<dataroot>/<version>` is an error unless `overwrite` (then only its tables are replaced;
    point files of the old dataset that the new one does not name stay on disk).
    """
    plan = plan_dataset(drive)
    root = Path(dataroot)
    table_dir = root / plan.version
    if table_dir.exists() and not overwrite:
        raise DatasetError(f"{table_dir}: a dataset of version {plan.version} already exists here (pass overwrite=True to replace it)")
    partial = root / f".{plan.version}.partial"
    if partial.exists():  # left by a crash
        shutil.rmtree(partial)
    root.mkdir(parents=True, exist_ok=True)

    log.info("writing %s to %s: %d scenes, %d sweeps, %d annotations", plan.version, root, len(drive.scenes),
             len(plan.point_files), len(plan.tables["sample_annotation"]))
    for folder in sorted({str(Path(f.filename).parent) for f in plan.point_files} | {"maps"}):
        (root / folder).mkdir(parents=True, exist_ok=True)
    for f in tqdm(plan.point_files, desc=f"writing {plan.version} sweeps", unit="sweep", disable=not progress):
        if f.modality is Modality.LIDAR:
            write_lidar_bin(root / f.filename, f.points)
        else:
            write_radar_pcd(root / f.filename, f.points)
    for m in plan.maps:
        _write_png(root / m.filename, m.mask)

    partial.mkdir()
    for name in ALL_TABLES:
        data = plan.vocabulary.raw[name] if name in VOCABULARY_TABLES else _dump_table(plan.tables[name])
        (partial / f"{name}.json").write_bytes(data)
    if table_dir.exists():  # overwrite: move the old tables aside first, so the swap is two renames
        old = root / f".{plan.version}.old"
        if old.exists():
            shutil.rmtree(old)
        os.replace(table_dir, old)
        os.replace(partial, table_dir)
        shutil.rmtree(old)
    else:
        os.replace(partial, table_dir)
    log.info("wrote %s (%d sample_data, %d samples)", table_dir, len(plan.tables["sample_data"]), len(plan.tables["sample"]))
    return root
