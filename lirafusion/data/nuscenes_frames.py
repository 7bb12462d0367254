"""Assemble `Frame`s from a nuScenes dataset folder: multi-sweep LiDAR and radar in the LIDAR_TOP frame.

Table access goes through the devkit (`NuScenes.get`, its reverse indexes, `box_velocity`, its
category mapping). The tables give each sweep's file, time and sensor -> keyframe-LiDAR transform; the
points are assembled by `sweeps.py`, the code `main.py detect` runs on a user's files too. It reads
them with our own numpy readers (pointfiles.py: the devkit's radar reader is ~20x slower) and moves
every sweep with one composed 4x4 transform, as the devkit's `from_file_multisweep` does. A frame
runs numpy's BLAS on one thread (`sweeps.blas_single_thread`: a threaded call leaves a worker
busy-waiting on a core); `benchmarks/bench_frames.py` prints both paths' times.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from nuscenes.eval.detection.utils import category_to_detection_name
from nuscenes.utils.splits import create_splits_scenes

from lirafusion.classes import CLASS_INDEX
from lirafusion.config import InputConfig
from lirafusion.data.frame import Boxes, Frame, GroundTruth
from lirafusion.data.nuscenes_tables import load_nuscenes
from lirafusion.data.pointfiles import RadarFilter
from lirafusion.data.sensors import LIDAR_CHANNEL, RADAR_CHANNELS
from lirafusion.data.sweeps import (
    KeyframeReference, LidarPoints, RadarPoints, SweepFile, assemble_lidar, assemble_radar, blas_single_thread,
)
from lirafusion.errors import DatasetError
from lirafusion.geometry import global_boxes_to_lidar, transform_matrix

log = logging.getLogger(__name__)

# nuScenes writes the weather into the scene description ("Rain, ..."); "after rain" means wet roads
# with no precipitation falling, which is not what the rain breakdown is about.
_RAIN = re.compile(r"(?<!after )\brain", re.IGNORECASE)


def is_rain_description(description: str) -> bool:
    return bool(_RAIN.search(description))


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
        nusc=None,
    ):
        """`nusc`: the devkit object of these tables, already loaded (`load_nuscenes`), else loaded here."""
        self.dataroot = Path(dataroot)
        self.version = version
        if lidar_sweeps < 0 or radar_sweeps < 0:
            raise ValueError(f"sweep counts must be >= 0, got lidar_sweeps={lidar_sweeps} radar_sweeps={radar_sweeps}")
        self.lidar_sweeps = lidar_sweeps
        self.radar_sweeps = radar_sweeps
        self.radar_filter = radar_filter
        self.nusc = nusc if nusc is not None else load_nuscenes(self.dataroot, version)
        self._matrices: dict[str, np.ndarray] = {}
        self._paths: dict[str, Path] = {}
        self._scenes = self._index_scenes()
        self._scene_by_token = {s.token: s for s in self._scenes}
        self._frame_index = {t: i for s in self._scenes for i, t in enumerate(s.sample_tokens)}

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

    def _path(self, sd: dict) -> Path:
        # Cached: building a Path costs ~5 µs, 35 files a frame, each file used by up to 10 frames.
        path = self._paths.get(sd["token"])
        if path is None:
            path = self._paths[sd["token"]] = self.dataroot / sd["filename"]
        return path

    # ----- frames -----

    def frame(self, sample_token: str) -> Frame:
        # One BLAS thread for the whole frame, in data-loader workers too (they call this).
        with blas_single_thread:
            return self._frame(sample_token)

    def _frame(self, sample_token: str) -> Frame:
        sample = self._sample(sample_token)
        if LIDAR_CHANNEL not in sample["data"]:
            raise DatasetError(f"{self.dataroot / self.version}: sample {sample_token} has no {LIDAR_CHANNEL} data")
        ref_sd = self.nusc.get("sample_data", sample["data"][LIDAR_CHANNEL])
        lidar_to_ego = self._matrix("calibrated_sensor", ref_sd["calibrated_sensor_token"])
        ego_to_global = self._matrix("ego_pose", ref_sd["ego_pose_token"])
        ref = KeyframeReference.at(lidar_to_ego, ego_to_global)
        lidar = self._lidar(ref_sd, ref)
        radar = self._radar(sample, ref)
        scene = self.nusc.get("scene", sample["scene_token"])
        info = self._scene_by_token[scene["token"]]
        return Frame(
            sample_token=sample_token,
            scene_name=scene["name"],
            scene_description=scene["description"],
            timestamp=int(ref_sd["timestamp"]),
            is_rain=info.is_rain,
            lidar=lidar.points,
            radar=radar.points,
            radar_channel=radar.channel,
            gt=self._ground_truth(sample, ego_to_global @ lidar_to_ego),
            lidar_to_ego=lidar_to_ego,
            ego_to_global=ego_to_global,
            num_lidar_sweeps=lidar.num_sweeps,
            num_radar_sweeps=radar.num_sweeps,
            num_nonfinite_dropped=lidar.num_nonfinite + radar.num_nonfinite,
            frame_index=self._frame_index[sample_token],
        )

    def _chain(self, sd: dict, n_before: int) -> list[dict]:
        """`sd` and up to `n_before` sweeps before it, newest first."""
        chain = [sd]
        while len(chain) <= n_before and sd["prev"]:
            sd = self.nusc.get("sample_data", sd["prev"])
            chain.append(sd)
        return chain

    def _sweep_file(self, sd: dict, ref: KeyframeReference) -> SweepFile:
        m = ref.from_sensor(self._matrix("calibrated_sensor", sd["calibrated_sensor_token"]),
                            self._matrix("ego_pose", sd["ego_pose_token"]))
        return SweepFile(self._path(sd), sd["timestamp"], m)

    def _lidar(self, ref_sd: dict, ref: KeyframeReference) -> LidarPoints:
        older = [self._sweep_file(sd, ref) for sd in self._chain(ref_sd, self.lidar_sweeps)[1:]]
        return assemble_lidar(self._path(ref_sd), ref_sd["timestamp"], older)

    def _radar(self, sample: dict, ref: KeyframeReference) -> RadarPoints:
        sweeps = {
            channel: [self._sweep_file(sd, ref)
                      for sd in self._chain(self.nusc.get("sample_data", sample["data"][channel]), self.radar_sweeps)]
            for channel in RADAR_CHANNELS if channel in sample["data"]
        }
        return assemble_radar(sweeps, self.radar_filter)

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
