"""Assemble `Frame`s from a nuScenes dataset folder: multi-sweep LiDAR and radar in the LIDAR_TOP frame.

Table access goes through the devkit (`NuScenes.get`, its reverse indexes, `box_velocity`, its
category mapping). The point files are read with our own numpy readers (pointfiles.py: the devkit's
radar reader is ~20x slower) and every sweep is moved with one composed 4x4 transform, as the devkit's
`from_file_multisweep` does; `benchmarks/bench_frames.py` prints both paths' times.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from nuscenes.eval.detection.utils import category_to_detection_name
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.splits import create_splits_scenes

from lirafusion.classes import CLASS_INDEX
from lirafusion.config import InputConfig
from lirafusion.data.frame import Boxes, Frame, GroundTruth
from lirafusion.data.pointfiles import RadarFilter, drop_nonfinite, read_lidar_bin, read_radar_pcd
from lirafusion.data.schema import LIDAR, LIDAR_FILE, RADAR, select_rows
from lirafusion.data.sensors import LIDAR_CHANNEL, RADAR_CHANNELS
from lirafusion.errors import DatasetError
from lirafusion.geometry import global_boxes_to_lidar, invert_transform, transform_matrix

log = logging.getLogger(__name__)

assert LIDAR.columns[:4] == LIDAR_FILE.columns[:4] and LIDAR.columns[4] == "dt" and LIDAR_FILE.columns[4] == "ring"

NUSCENES_TABLES = (
    "attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
    "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility",
)

# Sweep points this close to the sensor in x and y are the ego vehicle's own body (docs/design.md §1; the
# devkit's `remove_close` and mmdet3d's multi-sweep loader use 1 m).
EGO_RETURN_RADIUS_M = 1.0
# Radar elevation is unreliable (the ARS 408 has no elevation measurement): every radar point gets this
# height in the LiDAR frame, as LiRaFusion's and FUTR3D's loaders do.
RADAR_CONSTANT_Z_M = 1.0

# nuScenes writes the weather into the scene description ("Rain, ..."); "after rain" means wet roads
# with no precipitation falling, which is not what the rain breakdown is about.
_RAIN = re.compile(r"(?<!after )\brain", re.IGNORECASE)


def is_rain_description(description: str) -> bool:
    return bool(_RAIN.search(description))


def ego_return_free(points: np.ndarray, schema=LIDAR_FILE, radius: float = EGO_RETURN_RADIUS_M) -> np.ndarray:
    """(N,) bool: False for points with |x| < radius and |y| < radius (in the sweep's own sensor frame)."""
    return np.maximum(np.abs(schema.col(points, "x")), np.abs(schema.col(points, "y"))) >= radius


def remove_ego_returns(points: np.ndarray, schema=LIDAR_FILE, radius: float = EGO_RETURN_RADIUS_M) -> np.ndarray:
    return select_rows(points, ego_return_free(points, schema, radius))


def radar_to_lidar_points(
    points: np.ndarray, sensor_to_lidar: np.ndarray, dt: float, radar_filter: RadarFilter | None = None
) -> np.ndarray:
    """Radar returns (structured RADAR_DTYPE, sensor frame) -> (M, 7) RADAR points in the LiDAR frame.

    Positions take the full transform; the compensated velocities (vx_comp, vy_comp, 0) take its
    rotation only; z is then set to RADAR_CONSTANT_Z_M; dt is the same for every point of the sweep.
    """
    if radar_filter is not None:
        points = points[radar_filter.mask(points)]
    out = np.empty((len(points), len(RADAR)), dtype=np.float32)
    xyz = np.stack([points["x"], points["y"], points["z"]], axis=1).astype(np.float64)
    rot = sensor_to_lidar[:3, :3]
    xyz = xyz @ rot.T + sensor_to_lidar[:3, 3]
    vel = np.stack([points["vx_comp"], points["vy_comp"], np.zeros(len(points), np.float32)], axis=1) @ rot.T
    out[:, RADAR.indices("x", "y")] = xyz[:, :2]
    out[:, RADAR.index("z")] = RADAR_CONSTANT_Z_M
    out[:, RADAR.index("rcs")] = points["rcs"]
    out[:, RADAR.indices("vx_comp", "vy_comp")] = vel[:, :2]
    out[:, RADAR.index("dt")] = dt
    return out


@dataclass(frozen=True)
class SceneInfo:
    token: str
    name: str
    description: str
    is_rain: bool
    sample_tokens: tuple[str, ...]


class NuScenesFrames:
    """A nuScenes dataset folder, read as `Frame`s.

    `lidar_sweeps` and `radar_sweeps` count the sweeps BEFORE the keyframe (9 and 3 in the paper's
    setting); at a scene's start fewer exist and the frame says how many were used.
    """

    def __init__(
        self,
        dataroot: str | Path,
        version: str,
        lidar_sweeps: int = 9,
        radar_sweeps: int = 3,
        radar_filter: RadarFilter = RadarFilter(),
    ):
        self.dataroot = Path(dataroot)
        self.version = version
        if lidar_sweeps < 0 or radar_sweeps < 0:
            raise ValueError(f"sweep counts must be >= 0, got lidar_sweeps={lidar_sweeps} radar_sweeps={radar_sweeps}")
        self.lidar_sweeps = lidar_sweeps
        self.radar_sweeps = radar_sweeps
        self.radar_filter = radar_filter
        table_root = self.dataroot / version
        if not table_root.is_dir():
            raise DatasetError(f"{table_root}: no such folder; a nuScenes dataroot holds its tables in <dataroot>/<version>/")
        missing = [t for t in NUSCENES_TABLES if not (table_root / f"{t}.json").is_file()]
        if missing:
            raise DatasetError(f"{table_root}: missing nuScenes tables {', '.join(t + '.json' for t in missing)}")
        try:
            self.nusc = NuScenes(version=version, dataroot=str(self.dataroot), verbose=False)
        except Exception as e:  # the devkit asserts or raises KeyError on broken tables
            raise DatasetError(f"{table_root}: the nuScenes devkit cannot load these tables: {type(e).__name__}: {e}") from e
        self._matrices: dict[str, np.ndarray] = {}
        self._scenes = self._index_scenes()

    @classmethod
    def for_inputs(cls, dataroot: str | Path, version: str, inputs: InputConfig, **kw) -> "NuScenesFrames":
        """A loader delivering what a model's InputConfig asks: its sweep counts include the keyframe,
        this loader's count the sweeps before it."""
        return cls(dataroot, version, lidar_sweeps=max(inputs.lidar_sweeps - 1, 0),
                   radar_sweeps=max(inputs.radar_sweeps - 1, 0), **kw)

    # ----- scenes and tokens -----

    def _index_scenes(self) -> list[SceneInfo]:
        out = []
        for scene in self.nusc.scene:
            tokens, tok = [], scene["first_sample_token"]
            while tok:
                tokens.append(tok)
                tok = self.nusc.get("sample", tok)["next"]
            out.append(SceneInfo(scene["token"], scene["name"], scene["description"],
                                 is_rain_description(scene["description"]), tuple(tokens)))
        return out

    @property
    def scenes(self) -> list[SceneInfo]:
        return list(self._scenes)

    def scene(self, name: str) -> SceneInfo:
        for s in self._scenes:
            if s.name == name:
                return s
        raise DatasetError(f"{self.dataroot / self.version}: no scene named {name!r}; scenes are {[s.name for s in self._scenes]}")

    def sample_tokens(self, scene_names: list[str] | None = None) -> list[str]:
        scenes = self._scenes if scene_names is None else [self.scene(n) for n in scene_names]
        return [t for s in scenes for t in s.sample_tokens]

    def split_scene_names(self, split: str) -> list[str]:
        """Scene names of this dataset in one of the devkit's splits ("train", "val", "mini_val", ...)."""
        splits = create_splits_scenes()
        if split not in splits:
            raise ValueError(f"unknown split {split!r}; the devkit's splits are {sorted(splits)}")
        wanted = set(splits[split])
        return [s.name for s in self._scenes if s.name in wanted]

    def _sample(self, sample_token: str) -> dict:
        try:
            return self.nusc.get("sample", sample_token)
        except KeyError:
            raise DatasetError(f"{self.dataroot / self.version}: unknown sample token {sample_token!r}") from None

    # ----- transforms -----

    def _matrix(self, table: str, token: str, inverse: bool = False) -> np.ndarray:
        key = f"{table}/{token}/{inverse}"
        m = self._matrices.get(key)
        if m is None:
            rec = self.nusc.get(table, token)
            m = transform_matrix(rec["translation"], rec["rotation"], inverse=inverse)
            self._matrices[key] = m
        return m

    def _sensor_to_ref(self, sd: dict, ref_ego_from_global: np.ndarray, ref_lidar_from_ego: np.ndarray) -> np.ndarray:
        """sensor -> ego(t_sweep) -> global -> ego(t_key) -> LIDAR_TOP(t_key)."""
        global_from_ego = self._matrix("ego_pose", sd["ego_pose_token"])
        ego_from_sensor = self._matrix("calibrated_sensor", sd["calibrated_sensor_token"])
        return ref_lidar_from_ego @ ref_ego_from_global @ global_from_ego @ ego_from_sensor

    def _path(self, sd: dict) -> Path:
        return self.dataroot / sd["filename"]

    # ----- frames -----

    def frame(self, sample_token: str) -> Frame:
        sample = self._sample(sample_token)
        if LIDAR_CHANNEL not in sample["data"]:
            raise DatasetError(f"{self.dataroot / self.version}: sample {sample_token} has no {LIDAR_CHANNEL} data")
        ref_sd = self.nusc.get("sample_data", sample["data"][LIDAR_CHANNEL])
        lidar_to_ego = self._matrix("calibrated_sensor", ref_sd["calibrated_sensor_token"])
        ego_to_global = self._matrix("ego_pose", ref_sd["ego_pose_token"])
        ref_lidar_from_ego = invert_transform(lidar_to_ego)
        ref_ego_from_global = invert_transform(ego_to_global)

        lidar, n_lidar, bad_l = self._lidar(ref_sd, ref_ego_from_global, ref_lidar_from_ego)
        radar, channels, n_radar, bad_r = self._radar(sample, ref_ego_from_global, ref_lidar_from_ego)
        scene = self.nusc.get("scene", sample["scene_token"])
        info = next(s for s in self._scenes if s.token == scene["token"])
        return Frame(
            sample_token=sample_token,
            scene_name=scene["name"],
            scene_description=scene["description"],
            timestamp=int(ref_sd["timestamp"]),
            is_rain=info.is_rain,
            lidar=lidar,
            radar=radar,
            radar_channel=channels,
            gt=self._ground_truth(sample, ego_to_global @ lidar_to_ego),
            lidar_to_ego=lidar_to_ego,
            ego_to_global=ego_to_global,
            num_lidar_sweeps=n_lidar,
            num_radar_sweeps=n_radar,
            num_nonfinite_dropped=bad_l + bad_r,
            frame_index=info.sample_tokens.index(sample_token),
        )

    def _lidar(self, ref_sd: dict, ref_ego_from_global, ref_lidar_from_ego) -> tuple[np.ndarray, int, int]:
        # Read every sweep into one preallocated array, transform each slice in place, drop the ego
        # returns with one mask at the end: one copy of the points instead of four (measured 1.6x
        # faster than per-sweep arrays and a concatenate, benchmarks/bench_frames.py).
        chain, sd = [ref_sd], ref_sd
        while len(chain) <= self.lidar_sweeps and sd["prev"]:
            sd = self.nusc.get("sample_data", sd["prev"])
            chain.append(sd)
        clouds, n_bad = [], 0
        for sd in chain:
            pts, bad = drop_nonfinite(read_lidar_bin(self._path(sd)), self._path(sd), "LiDAR")
            clouds.append(pts)
            n_bad += bad
        out = np.empty((sum(len(c) for c in clouds), len(LIDAR)), dtype=np.float32)
        keep = np.ones(len(out), dtype=bool)
        start, ref_time = 0, ref_sd["timestamp"]
        for i, (sd, pts) in enumerate(zip(chain, clouds)):
            seg = out[start : start + len(pts)]
            keep_seg = keep[start : start + len(pts)]
            start += len(pts)
            dt = (ref_time - sd["timestamp"]) * 1e-6
            if i == 0:  # the keyframe is already in the reference frame and keeps its near points
                seg[:] = pts  # LIDAR keeps LIDAR_FILE's column positions (checked at import)
            else:
                keep_seg[:] = ego_return_free(pts)
                # One matmul of the contiguous (N, 5) rows with the ring column set to 1 applies rotation
                # and translation together (2x faster than x @ R.T + t on the strided xyz columns).
                m = self._sensor_to_ref(sd, ref_ego_from_global, ref_lidar_from_ego)
                w = np.zeros((len(LIDAR_FILE), 3), dtype=np.float32)
                w[LIDAR_FILE.indices("x", "y", "z")] = m[:3, :3].T
                w[LIDAR_FILE.index("ring")] = m[:3, 3]
                LIDAR_FILE.col(pts, "ring")[:] = 1.0
                np.matmul(pts, w, out=LIDAR.cols(seg, "x", "y", "z"))
                LIDAR.col(seg, "intensity")[:] = LIDAR_FILE.col(pts, "intensity")
            LIDAR.col(seg, "dt")[:] = dt
        return (out if keep.all() else select_rows(out, keep)), len(chain), n_bad

    def _radar(self, sample: dict, ref_ego_from_global, ref_lidar_from_ego):
        parts, channels, counts, n_bad = [], [], {}, 0
        for ci, channel in enumerate(RADAR_CHANNELS):
            token = sample["data"].get(channel)
            counts[channel] = 0
            if token is None:
                continue
            sd = key_sd = self.nusc.get("sample_data", token)
            for _ in range(self.radar_sweeps + 1):
                path = self._path(sd)
                raw = read_radar_pcd(path)
                m = self._sensor_to_ref(sd, ref_ego_from_global, ref_lidar_from_ego)
                pts = radar_to_lidar_points(raw, m, (key_sd["timestamp"] - sd["timestamp"]) * 1e-6, self.radar_filter)
                pts, bad = drop_nonfinite(pts, path, "radar")
                n_bad += bad
                parts.append(pts)
                channels.append(np.full(len(pts), ci, dtype=np.int8))
                counts[channel] += 1
                if not sd["prev"]:
                    break
                sd = self.nusc.get("sample_data", sd["prev"])
        if not parts:
            return RADAR.empty(), np.zeros(0, np.int8), counts, n_bad
        return np.concatenate(parts), np.concatenate(channels), counts, n_bad

    def _ground_truth(self, sample: dict, lidar_to_global: np.ndarray) -> GroundTruth:
        anns, labels = [], []
        for tok in sample["anns"]:
            ann = self.nusc.get("sample_annotation", tok)
            name = category_to_detection_name(ann["category_name"])
            if name is None or name not in CLASS_INDEX:
                continue  # animals, debris, bicycle racks, ...: not detection classes
            anns.append(ann)
            labels.append(CLASS_INDEX[name])
        if not anns:
            return GroundTruth.empty()
        velocity = np.array([self.nusc.box_velocity(a["token"]) for a in anns], dtype=np.float64)
        center, lwh, yaw, vel = global_boxes_to_lidar(
            np.array([a["translation"] for a in anns]), np.array([a["size"] for a in anns]),
            np.array([a["rotation"] for a in anns]), velocity, lidar_to_global,
        )
        attributes = [self.nusc.get("attribute", a["attribute_tokens"][0])["name"] if a["attribute_tokens"] else ""
                      for a in anns]
        return GroundTruth(
            boxes=Boxes(center, lwh, yaw, vel, np.array(labels)),
            tokens=[a["token"] for a in anns],
            instance_tokens=[a["instance_token"] for a in anns],
            attributes=attributes,
            num_lidar_pts=np.array([a["num_lidar_pts"] for a in anns], dtype=np.int64),
            num_radar_pts=np.array([a["num_radar_pts"] for a in anns], dtype=np.int64),
            visibility=np.array([int(a["visibility_token"]) if str(a["visibility_token"]).isdigit() else 0
                                 for a in anns], dtype=np.int64),
        )
