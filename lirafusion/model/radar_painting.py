"""EZFusion-LR*'s radar point painting: a radar PointPillars BEV gathered at every LiDAR point.

The paper's EZFusion-LR* baseline (docs/design.md §1 "Baselines") encodes the radar returns with a
pillar feature net on a coarse grid (0.6 m cells, 32 channels), then gives each LiDAR point the
feature of the radar pillar it falls in (zeros where no radar pillar is), concatenated to its own
5 LiDAR columns: 5 + 32 = 37 point features. A LiDAR-only detector (mean voxel encoder over the
37 columns, sparse encoder, SECOND, head) runs on the painted points. The radar reaches the
detector only through these per-point features.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from lirafusion.data.schema import LIDAR
from lirafusion.model.radar_stream import PillarFeatureNet, scatter_to_bev
from lirafusion.model.voxelize import Voxels, grid_shape

EZFUSION_PILLAR_M = 0.6
EZFUSION_CHANNELS = 32


class RadarPointPainter(nn.Module):
    """(radar pillars, LiDAR points) -> LiDAR points with the radar BEV feature of their cell appended."""

    def __init__(self, pfn: PillarFeatureNet, pillar_size: Sequence[float], point_range: Sequence[float]):
        super().__init__()
        self.pfn = pfn
        d, h, w = grid_shape(tuple(float(s) for s in pillar_size), tuple(float(v) for v in point_range))
        if d != 1:
            raise ValueError(f"radar painting pillars must span the z range in one cell: z size {pillar_size[2]} gives {d}")
        self.bev_shape = (h, w)
        self.register_buffer("cell", torch.tensor([float(pillar_size[0]), float(pillar_size[1])]), persistent=False)
        self.register_buffer("origin", torch.tensor([float(point_range[0]), float(point_range[1])]), persistent=False)
        self.out_channels = len(LIDAR) + pfn.out_channels

    def canvas(self, pillars: Voxels | None, batch_size: int, like: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) radar pillar features; zeros without radar (radar off, or no returns)."""
        c = self.pfn.out_channels
        if pillars is None or len(pillars) == 0:
            out = like.new_zeros((batch_size, c, *self.bev_shape))
            if self.training:  # keep the pillar net in the graph (DDP without find_unused_parameters)
                out = out + 0.0 * sum(p.sum() for p in self.pfn.parameters())
            return out
        return scatter_to_bev(self.pfn(pillars.points, pillars.num_points, pillars.coords), pillars.coords,
                              batch_size, *self.bev_shape)

    def paint(self, lidar: list[torch.Tensor], canvas: torch.Tensor) -> list[torch.Tensor]:
        """Each frame's (N, 5) LIDAR points -> (N, 5 + C): the canvas cell under each point (zeros outside)."""
        out = []
        h, w = self.bev_shape
        for b, pts in enumerate(lidar):
            ij = torch.floor((pts[:, :2] - self.origin.to(pts.dtype)) / self.cell.to(pts.dtype)).long()
            inside = (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
            feat = pts.new_zeros((len(pts), canvas.shape[1]))
            sel = inside.nonzero(as_tuple=True)[0]
            feat[sel] = canvas[b, :, ij[sel, 1], ij[sel, 0]].t().to(pts.dtype)
            out.append(torch.cat([pts, feat], dim=1))
        return out
