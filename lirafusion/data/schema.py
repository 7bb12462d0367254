"""Named point columns, so that code says `schema.col(points, "rcs")` instead of `points[:, 3]`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PointSchema:
    """The column names of an (N, C) float32 point array."""

    name: str
    columns: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.columns)

    def index(self, column: str) -> int:
        try:
            return self.columns.index(column)
        except ValueError:
            raise KeyError(f"{self.name} points have no column {column!r}; columns are {self.columns}") from None

    def indices(self, *columns: str) -> list[int]:
        return [self.index(c) for c in columns]

    def col(self, points: np.ndarray, column: str) -> np.ndarray:
        """One column as a view."""
        return points[..., self.index(column)]

    def cols(self, points: np.ndarray, *columns: str) -> np.ndarray:
        """Several columns, in the order asked (a copy unless they are contiguous)."""
        idx = self.indices(*columns)
        if idx == list(range(idx[0], idx[0] + len(idx))):
            return points[..., idx[0] : idx[0] + len(idx)]
        return points[..., idx]

    def empty(self) -> np.ndarray:
        return np.zeros((0, len(self)), dtype=np.float32)

    def check(self, points: np.ndarray, what: str = "points") -> None:
        if points.ndim != 2 or points.shape[1] != len(self):
            raise ValueError(f"{what}: expected (N, {len(self)}) {self.name} points {self.columns}, got shape {points.shape}")


def select_rows(points: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """`points[mask]` for a C-contiguous (N, C) array, ~8x faster: numpy's boolean row indexing of a
    2-D float array copies element-wise (5.6 ms for 300k x 5 here), a 1-D view of whole rows as opaque
    C x 4-byte records copies rows (0.66 ms)."""
    if not points.flags.c_contiguous or points.ndim != 2:
        return points[mask]
    rows = points.view(np.dtype((np.void, points.dtype.itemsize * points.shape[1]))).reshape(-1)
    return rows[mask].view(points.dtype).reshape(-1, points.shape[1])


# A nuScenes LIDAR_TOP .pcd.bin file: float32 x 5 per point, sensor frame.
LIDAR_FILE = PointSchema("lidar_file", ("x", "y", "z", "intensity", "ring"))
# LiDAR model input: the ring column replaced by dt = keyframe time - sweep time (s).
LIDAR = PointSchema("lidar", ("x", "y", "z", "intensity", "dt"))
# Radar model input, in the LiDAR frame: z constant, velocities ego-motion compensated.
RADAR = PointSchema("radar", ("x", "y", "z", "rcs", "vx_comp", "vy_comp", "dt"))
# Early fusion's stacked layout (docs/design.md §1): LiDAR rows then radar rows, zero-padded.
FUSED = PointSchema(
    "fused", ("x", "y", "z", "intensity", "dt", "rcs", "vx_comp", "vy_comp", "dt_r", "sensor_flag")
)

# sensor_flag values in FUSED points.
LIDAR_FLAG = 0.0
RADAR_FLAG = 1.0


def stack_fused(lidar: np.ndarray, radar: np.ndarray) -> np.ndarray:
    """Stack LiDAR and radar points into the FUSED layout (LiDAR rows first)."""
    LIDAR.check(lidar, "lidar")
    RADAR.check(radar, "radar")
    out = np.zeros((len(lidar) + len(radar), len(FUSED)), dtype=np.float32)
    out[: len(lidar), FUSED.indices("x", "y", "z", "intensity", "dt")] = lidar
    r = out[len(lidar) :]
    r[:, FUSED.indices("x", "y", "z", "rcs", "vx_comp", "vy_comp", "dt_r")] = radar
    r[:, FUSED.index("sensor_flag")] = RADAR_FLAG
    return out
