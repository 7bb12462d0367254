"""Frames -> the batched tensors the detector consumes, and the raw training boxes for its targets."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from lirafusion.classes import CLASSES
from lirafusion.config import InputConfig
from lirafusion.data.frame import Boxes, Frame
from lirafusion.data.schema import FUSED, LIDAR, RADAR, RADAR_FLAG


@dataclass
class GtBoxes:
    """One frame's annotated boxes as tensors: (K, 9) x y z l w h yaw vx vy (NaN velocity = unknown)."""

    boxes: torch.Tensor  # (K, 9) float32
    labels: torch.Tensor  # (K,) int64 into CLASSES

    @classmethod
    def from_boxes(cls, boxes: Boxes) -> "GtBoxes":
        if boxes.classes != CLASSES:
            # Labels must index the global class list so every head can select its tasks by name.
            idx = np.array([CLASSES.index(c) for c in boxes.classes], dtype=np.int64)
            labels = idx[boxes.labels]
        else:
            labels = boxes.labels
        return cls(torch.from_numpy(boxes.as_array().astype(np.float32)), torch.from_numpy(labels.astype(np.int64)))

    def to(self, device: torch.device | str) -> "GtBoxes":
        return GtBoxes(self.boxes.to(device), self.labels.to(device))


@dataclass
class Batch:
    """Point clouds of B frames (ragged, one tensor per frame) plus, for training, their boxes."""

    lidar: list[torch.Tensor]  # (N_i, 5) LIDAR schema
    radar: list[torch.Tensor]  # (M_i, 7) RADAR schema; (0, 7) when a frame has none
    gt: list[GtBoxes] | None = None

    def __post_init__(self) -> None:
        if len(self.lidar) != len(self.radar):
            raise ValueError(f"batch has {len(self.lidar)} LiDAR clouds but {len(self.radar)} radar clouds")
        for i, (lp, rp) in enumerate(zip(self.lidar, self.radar)):
            if lp.ndim != 2 or lp.shape[1] != len(LIDAR):
                raise ValueError(f"batch frame {i}: LiDAR must be (N, {len(LIDAR)}) {LIDAR.columns}, got {tuple(lp.shape)}")
            if rp.ndim != 2 or rp.shape[1] != len(RADAR):
                raise ValueError(f"batch frame {i}: radar must be (M, {len(RADAR)}) {RADAR.columns}, got {tuple(rp.shape)}")

    @property
    def batch_size(self) -> int:
        return len(self.lidar)

    @property
    def device(self) -> torch.device:
        return self.lidar[0].device if self.lidar else torch.device("cpu")

    def to(self, device: torch.device | str) -> "Batch":
        return Batch(
            [p.to(device) for p in self.lidar], [p.to(device) for p in self.radar],
            None if self.gt is None else [g.to(device) for g in self.gt],
        )

    def without_radar(self) -> "Batch":
        """The same batch with the radar switched off: every frame has zero radar points."""
        return Batch(self.lidar, [p[:0] for p in self.radar], self.gt)


def crop_to_range(points: np.ndarray, point_range: Sequence[float], schema=LIDAR) -> np.ndarray:
    """Keep points inside [x0, x1) x [y0, y1) x [z0, z1) (mmdet3d's PointsRangeFilter)."""
    x0, y0, z0, x1, y1, z1 = point_range
    x, y, z = schema.col(points, "x"), schema.col(points, "y"), schema.col(points, "z")
    keep = (x >= x0) & (x < x1) & (y >= y0) & (y < y1) & (z >= z0) & (z < z1)
    return points[keep]


def frames_to_batch(frames: Sequence[Frame], inputs: InputConfig, with_targets: bool = False) -> Batch:
    """Frames -> a Batch on the CPU, points cropped to the model's range.

    The frame loader is asked for `inputs.lidar_sweeps` / `inputs.radar_sweeps`; this function
    takes what the frame holds. Switching the radar off is the detector's call
    (`LiRaFusionDetector.forward(batch, radar_enabled=False)`), not the batch's.
    """
    lidar, radar, gt = [], [], []
    for f in frames:
        lidar.append(torch.from_numpy(np.ascontiguousarray(crop_to_range(f.lidar, inputs.point_range, LIDAR))))
        radar.append(torch.from_numpy(np.ascontiguousarray(crop_to_range(f.radar, inputs.point_range, RADAR))))
        if with_targets:
            gt.append(GtBoxes.from_boxes(f.gt.boxes))
    return Batch(lidar, radar, gt if with_targets else None)


def stack_fused_tensors(lidar: torch.Tensor, radar: torch.Tensor) -> torch.Tensor:
    """The torch twin of `schema.stack_fused`: LiDAR rows then radar rows in the FUSED layout."""
    out = lidar.new_zeros((len(lidar) + len(radar), len(FUSED)))
    out[: len(lidar), FUSED.indices(*LIDAR.columns)] = lidar
    radar_cols = ("x", "y", "z", "rcs", "vx_comp", "vy_comp", "dt_r")  # RADAR's dt is FUSED's dt_r
    out[len(lidar) :, FUSED.indices(*radar_cols)] = radar
    out[len(lidar) :, FUSED.index("sensor_flag")] = RADAR_FLAG
    return out


def fused_radar_rows(points: torch.Tensor) -> torch.Tensor:
    """(N,) bool: the radar rows of FUSED points (voxelization reserves their slots)."""
    if points.ndim != 2 or points.shape[1] != len(FUSED):
        raise ValueError(f"expected (N, {len(FUSED)}) {FUSED.name} points {FUSED.columns}, got {tuple(points.shape)}")
    return points[:, FUSED.index("sensor_flag")] == RADAR_FLAG
