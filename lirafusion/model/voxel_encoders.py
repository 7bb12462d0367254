"""Per-voxel features for the sparse encoder: the paper's joint (early-fusion) encoder and the plain mean.

Both take hard-voxelized points, (V, P, C) zero-padded with `num_points` (V,) valid rows each.
Validity comes from `num_points`, never from the point values: FUSED's LiDAR flag is 0 (schema.py),
the same value as the padding, so a flag test alone would count padding rows as LiDAR points.
(The paper's code flags LiDAR -1 for this reason; `voxel_fusion_layer.py`.)
"""

from __future__ import annotations

import torch
from torch import nn

from lirafusion.data.schema import FUSED, LIDAR, LIDAR_FLAG, RADAR_FLAG

# The joint encoder's radar projection: Linear(4 -> 4, no bias), weights ~ N(0, 0.01)
# (LiRaFusion `voxel_fusion_layer.py`: "training log 18, no bias").
RADAR_VOXEL_FEATURES = ("rcs", "vx_comp", "vy_comp", "dt_r")
RADAR_PROJ_INIT_STD = 0.01
JOINT_VOXEL_FEATURES = 9  # xyz 3 + LiDAR (intensity, dt) 2 + projected radar 4


def valid_point_mask(num_points: torch.Tensor, max_points: int) -> torch.Tensor:
    """(V, P) bool: which padded rows are real points."""
    return torch.arange(max_points, device=num_points.device)[None, :] < num_points[:, None]


def _column_scale(scale: tuple[float, ...], channels: int) -> torch.Tensor:
    """(channels,) factors: `scale` on the first len(scale) columns, 1 on the rest."""
    out = torch.ones(channels)
    out[: len(scale)] = torch.tensor(scale, dtype=torch.float32)
    return out


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean over the P axis of (V, P, C) `values` where (V, P) `mask`; 0 where a voxel has none."""
    m = mask.to(values.dtype).unsqueeze(-1)
    return (values * m).sum(1) / m.sum(1).clamp(min=1.0)


class MeanVoxelEncoder(nn.Module):
    """mmdet3d's HardSimpleVFE: the mean of each voxel's points over their first `num_features` columns.

    The LiDAR-only encoder (`lo`, `middle`): LIDAR columns x y z intensity dt.
    """

    def __init__(self, num_features: int = len(LIDAR), scale: tuple[float, ...] | None = None):
        super().__init__()
        self.num_features = num_features
        # LidarStreamConfig.feature_scale on the first len(scale) columns (None: the raw means).
        self.register_buffer("scale", None if scale is None else _column_scale(scale, num_features), persistent=False)

    @property
    def out_channels(self) -> int:
        return self.num_features

    def forward(self, points: torch.Tensor, num_points: torch.Tensor) -> torch.Tensor:
        mask = valid_point_mask(num_points, points.shape[1])
        mean = _masked_mean(points[..., : self.num_features], mask)
        return mean if self.scale is None else mean * self.scale.to(mean.dtype)


class JointVoxelEncoder(nn.Module):
    """The paper's early-fusion voxel encoder over FUSED points (9 features per voxel).

    mean xyz over all points | mean (intensity, dt) over the LiDAR points | Linear(4 -> 4, no bias)
    of the mean (rcs, vx_comp, vy_comp, dt_r) over the radar points, zeros where a voxel has none
    (the linear map has no bias, so zero in gives zero out).
    """

    def __init__(self, scale: tuple[float, ...] | None = None) -> None:
        super().__init__()
        self.radar_proj = nn.Linear(len(RADAR_VOXEL_FEATURES), len(RADAR_VOXEL_FEATURES), bias=False)
        # LidarStreamConfig.feature_scale on the x y z intensity dt columns (the first five); radar's as they are.
        self.register_buffer("scale", None if scale is None else _column_scale(scale, JOINT_VOXEL_FEATURES),
                             persistent=False)
        nn.init.normal_(self.radar_proj.weight, mean=0.0, std=RADAR_PROJ_INIT_STD)

    @property
    def out_channels(self) -> int:
        return JOINT_VOXEL_FEATURES

    def forward(self, points: torch.Tensor, num_points: torch.Tensor) -> torch.Tensor:
        if points.shape[-1] != len(FUSED):
            raise ValueError(f"joint voxel encoder needs FUSED points {FUSED.columns}, got {points.shape[-1]} columns")
        valid = valid_point_mask(num_points, points.shape[1])
        flag = FUSED.col(points, "sensor_flag")
        is_lidar = valid & (flag == LIDAR_FLAG)
        is_radar = valid & (flag == RADAR_FLAG)
        xyz = _masked_mean(FUSED.cols(points, "x", "y", "z"), valid)
        lidar = _masked_mean(FUSED.cols(points, "intensity", "dt"), is_lidar)
        radar = self.radar_proj(_masked_mean(FUSED.cols(points, *RADAR_VOXEL_FEATURES), is_radar))
        out = torch.cat([xyz, lidar, radar], dim=1)
        return out if self.scale is None else out * self.scale.to(out.dtype)
