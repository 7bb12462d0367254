"""The typed unit every stage consumes: one keyframe, its points and its boxes, in the LIDAR_TOP frame."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from lirafusion.classes import CLASSES
from lirafusion.data.schema import LIDAR, RADAR


@dataclass
class Boxes:
    """3D boxes in the LiDAR frame of a keyframe.

    `lwh` is (length along the heading, width, height); nuScenes writes sizes as (w, l, h), see
    `geometry.py` for the conversions. `yaw` is the heading about +z measured from +x.
    """

    center: np.ndarray  # (N, 3) box centre
    lwh: np.ndarray  # (N, 3)
    yaw: np.ndarray  # (N,)
    velocity: np.ndarray  # (N, 2) vx, vy (m/s); NaN where unknown (a track's only annotation)
    labels: np.ndarray  # (N,) int64 index into `classes`
    scores: np.ndarray | None = None  # (N,) for predictions
    classes: tuple[str, ...] = CLASSES

    def __post_init__(self) -> None:
        n = len(self.center)
        self.center = np.asarray(self.center, dtype=np.float64).reshape(n, 3)
        self.lwh = np.asarray(self.lwh, dtype=np.float64).reshape(n, 3)
        self.yaw = np.asarray(self.yaw, dtype=np.float64).reshape(n)
        self.velocity = np.asarray(self.velocity, dtype=np.float64).reshape(n, 2)
        self.labels = np.asarray(self.labels, dtype=np.int64).reshape(n)
        if self.scores is not None:
            self.scores = np.asarray(self.scores, dtype=np.float64).reshape(n)

    def __len__(self) -> int:
        return len(self.center)

    @classmethod
    def empty(cls, classes: tuple[str, ...] = CLASSES) -> "Boxes":
        z = np.zeros((0, 3))
        return cls(z, z, np.zeros(0), np.zeros((0, 2)), np.zeros(0, np.int64), classes=classes)

    def as_array(self) -> np.ndarray:
        """(N, 9): x y z l w h yaw vx vy."""
        return np.concatenate([self.center, self.lwh, self.yaw[:, None], self.velocity], axis=1)

    @classmethod
    def from_array(
        cls, arr: np.ndarray, labels: np.ndarray, scores: np.ndarray | None = None, classes: tuple[str, ...] = CLASSES
    ) -> "Boxes":
        arr = np.asarray(arr, dtype=np.float64).reshape(-1, 9)
        return cls(arr[:, 0:3], arr[:, 3:6], arr[:, 6], arr[:, 7:9], labels, scores, classes)

    def select(self, mask: np.ndarray) -> "Boxes":
        return Boxes(
            self.center[mask], self.lwh[mask], self.yaw[mask], self.velocity[mask], self.labels[mask],
            None if self.scores is None else self.scores[mask], self.classes,
        )

    def label_names(self) -> list[str]:
        return [self.classes[i] for i in self.labels]

    def copy(self) -> "Boxes":
        return Boxes(
            self.center.copy(), self.lwh.copy(), self.yaw.copy(), self.velocity.copy(), self.labels.copy(),
            None if self.scores is None else self.scores.copy(), self.classes,
        )


@dataclass
class GroundTruth:
    """Annotated boxes of a keyframe with the nuScenes metadata the metrics and the app need."""

    boxes: Boxes
    tokens: list[str]  # sample_annotation tokens
    instance_tokens: list[str]
    attributes: list[str]  # one attribute name per box ("" where none)
    num_lidar_pts: np.ndarray  # (N,) int
    num_radar_pts: np.ndarray  # (N,) int
    visibility: np.ndarray  # (N,) int level 1..4 (0-40 %, 40-60 %, 60-80 %, 80-100 %), 0 unknown

    def __len__(self) -> int:
        return len(self.boxes)

    @classmethod
    def empty(cls) -> "GroundTruth":
        z = np.zeros(0, np.int64)
        return cls(Boxes.empty(), [], [], [], z, z.copy(), z.copy())

    def copy(self, boxes: Boxes | None = None) -> "GroundTruth":
        """A copy sharing no mutable state, its boxes replaced by `boxes` when given (as many)."""
        boxes = self.boxes.copy() if boxes is None else boxes
        if len(boxes) != len(self):
            raise ValueError(f"GroundTruth.copy: {len(boxes)} boxes for {len(self)} annotations")
        return GroundTruth(
            boxes, list(self.tokens), list(self.instance_tokens), list(self.attributes),
            self.num_lidar_pts.copy(), self.num_radar_pts.copy(), self.visibility.copy(),
        )


@dataclass
class Frame:
    """One keyframe in the LIDAR_TOP frame: LiDAR (LIDAR schema), radar (RADAR schema) and boxes."""

    sample_token: str
    scene_name: str
    scene_description: str
    timestamp: int  # µs, the LIDAR_TOP keyframe
    is_rain: bool
    lidar: np.ndarray  # (N, 5) float32, LIDAR schema; keyframe rows first, then older sweeps
    radar: np.ndarray  # (M, 7) float32, RADAR schema
    radar_channel: np.ndarray  # (M,) int8 index into RADAR_CHANNELS, which sensor saw each point
    gt: GroundTruth
    lidar_to_ego: np.ndarray  # (4, 4) LIDAR_TOP calibration
    ego_to_global: np.ndarray  # (4, 4) ego pose at the keyframe
    num_lidar_sweeps: int  # sweeps used including the keyframe (fewer than asked at a scene's start)
    num_radar_sweeps: dict[str, int] = field(default_factory=dict)  # per radar channel, incl. keyframe
    num_nonfinite_dropped: int = 0  # NaN/Inf points dropped while loading
    frame_index: int = 0  # position of the keyframe within its scene

    def __post_init__(self) -> None:
        LIDAR.check(self.lidar, f"frame {self.sample_token} lidar")
        RADAR.check(self.radar, f"frame {self.sample_token} radar")

    @property
    def lidar_to_global(self) -> np.ndarray:
        return self.ego_to_global @ self.lidar_to_ego

    def copy(self, **changes: Any) -> "Frame":
        """A frame sharing no mutable state with this one, with `changes` (already new objects) applied.

        Augmentation and GT paste build on it, so a training sample never aliases a cached frame.
        """
        base: dict[str, Any] = dict(
            lidar_to_ego=self.lidar_to_ego.copy(), ego_to_global=self.ego_to_global.copy(),
            num_radar_sweeps=dict(self.num_radar_sweeps),
        )
        for name in ("lidar", "radar", "radar_channel"):
            if name not in changes:
                base[name] = getattr(self, name).copy()
        if "gt" not in changes:
            base["gt"] = self.gt.copy()
        base.update(changes)
        return replace(self, **base)

    def without_radar(self) -> "Frame":
        """The same frame as a model sees it with the radar switched off: no radar points."""
        return replace(
            self, radar=RADAR.empty(), radar_channel=np.zeros(0, np.int8),
            num_radar_sweeps={c: 0 for c in self.num_radar_sweeps},
        )
