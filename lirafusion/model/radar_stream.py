"""The radar BEV stream (PointPillars style): pillar feature net, scatter to a BEV canvas, SECOND 2D.

Follows mmdet3d's `HardVFE` as the paper's config uses it (in_channels 7, feat_channels [64, 64],
with_cluster_center, with_voxel_center, no distance): 13 inputs per point, two point-wise
Linear(no bias) -> BN -> ReLU layers, the first concatenating each point's feature with its
pillar's max, the second max-pooled to one feature per pillar. Two deliberate differences:
BN statistics and the max run over real points only (mmdet3d feeds the zero padding through
both), and a frame without radar points gives an all-zero canvas instead of an error.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F

from lirafusion.data.schema import RADAR
from lirafusion.model.backbone2d import BN_EPS, BN_MOMENTUM, Second2D
from lirafusion.model.voxel_encoders import valid_point_mask

# 7 point features + 3 offsets to the pillar's point mean + 3 offsets to the pillar centre.
PILLAR_DECORATIONS = 6


class _PointBN(nn.BatchNorm1d):
    """BatchNorm1d over (N, C) points that tolerates N < 2 while training (uses running stats then).

    One radar return in a whole batch is common (sparse sensor); plain BN raises on it.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training and x.shape[0] < 2:
            return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias, False, 0.0, self.eps)
        return super().forward(x)


def _segment_max(x: torch.Tensor, segment: torch.Tensor, num_segments: int) -> torch.Tensor:
    """Max of (N, C) rows per segment id; inputs are post-ReLU (>= 0) so a zero start is exact."""
    out = x.new_zeros((num_segments, x.shape[1]))
    return out.scatter_reduce(0, segment[:, None].expand(-1, x.shape[1]), x, reduce="amax", include_self=True)


class PillarFeatureNet(nn.Module):
    def __init__(
        self,
        pillar_size: Sequence[float],
        point_range: Sequence[float],
        feat_channels: Sequence[int] = (64, 64),
        in_channels: int = len(RADAR),
    ):
        super().__init__()
        if len(feat_channels) != 2:
            raise ValueError(f"pillar feature net has two layers, got feat_channels {feat_channels}")
        self.in_channels = in_channels
        c1, c2 = feat_channels
        self.linear1 = nn.Linear(in_channels + PILLAR_DECORATIONS, c1, bias=False)
        self.norm1 = _PointBN(c1, eps=BN_EPS, momentum=BN_MOMENTUM)
        self.linear2 = nn.Linear(2 * c1, c2, bias=False)
        self.norm2 = _PointBN(c2, eps=BN_EPS, momentum=BN_MOMENTUM)
        self.out_channels = c2
        size = torch.tensor([float(s) for s in pillar_size])  # x y z
        origin = torch.tensor([float(v) for v in point_range[:3]])
        self.register_buffer("pillar_size", size, persistent=False)
        self.register_buffer("origin", origin, persistent=False)

    def forward(self, points: torch.Tensor, num_points: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
        """(V, P, 7) RADAR pillars, (V,) counts, (V, 4) batch z y x -> (V, C) pillar features."""
        num_voxels = points.shape[0]
        if num_voxels == 0:
            return points.new_zeros((0, self.out_channels))
        valid = valid_point_mask(num_points, points.shape[1])
        seg, _ = valid.nonzero(as_tuple=True)  # pillar of each real point, in points[valid] order
        pts = points[valid]
        xyz = RADAR.cols(pts, "x", "y", "z")
        mean = torch.zeros((num_voxels, 3), dtype=pts.dtype, device=pts.device).index_add_(0, seg, xyz)
        mean = mean / num_points.clamp(min=1).to(pts.dtype)[:, None]
        # coords are (batch, z, y, x): the centre of cell (x, y, z) is origin + (index + 0.5) * size.
        cell_xyz = coords[:, [3, 2, 1]].to(pts.dtype)
        centre = self.origin + (cell_xyz + 0.5) * self.pillar_size
        feats = torch.cat([pts, xyz - mean[seg], xyz - centre[seg]], dim=1)
        x = F.relu(self.norm1(self.linear1(feats)))
        x = torch.cat([x, _segment_max(x, seg, num_voxels)[seg]], dim=1)
        x = F.relu(self.norm2(self.linear2(x)))
        return _segment_max(x, seg, num_voxels)


def scatter_to_bev(features: torch.Tensor, coords: torch.Tensor, batch_size: int, height: int, width: int) -> torch.Tensor:
    """(V, C) pillar features at (V, 4) batch z y x cells -> (B, C, H, W), zeros where no pillar.

    Channels-last, as the scatter writes it (no copy to NCHW): the radar backbone's stride-4 first conv
    runs ~1.5x faster on it here, forward + backward (docs/design.md §5, "Channels-last maps")."""
    canvas = features.new_zeros((batch_size, height, width, features.shape[1]))
    if len(features):
        canvas[coords[:, 0], coords[:, 2], coords[:, 3]] = features
    return canvas.permute(0, 3, 1, 2)


class RadarStream(nn.Module):
    """Pillars -> PillarFeatureNet -> scatter -> SECOND (strides e.g. [4, 2]); returns one map per scale.

    Voxelization is the caller's (the detector times it as its own stage); `bev_shape` is the
    pillar grid (H, W).
    """

    def __init__(self, pfn: PillarFeatureNet, backbone: Second2D, bev_shape: tuple[int, int]):
        super().__init__()
        self.pfn = pfn
        self.backbone = backbone
        self.bev_shape = (int(bev_shape[0]), int(bev_shape[1]))
        self.out_channels = backbone.out_channels

    def canvas(self, points: torch.Tensor, num_points: torch.Tensor, coords: torch.Tensor, batch_size: int) -> torch.Tensor:
        return scatter_to_bev(self.pfn(points, num_points, coords), coords, batch_size, *self.bev_shape)

    def forward(self, points: torch.Tensor, num_points: torch.Tensor, coords: torch.Tensor, batch_size: int) -> list[torch.Tensor]:
        return self.backbone(self.canvas(points, num_points, coords, batch_size))
