"""FUTR3D-LR's radar branch: radar points encoded by an MLP, each object query reading the features of
its top-k nearest radar points, fused with the query's LiDAR-sampled feature.

FUTR3D (Chen et al. 2023, "FUTR3D: A Unified Sensor Fusion Framework for 3D Detection", §3.3)
treats radar as points: every return gets a feature from a point-wise MLP over its columns, and in
each decoder layer a query gathers the radar points nearest to its reference point and combines
them with attention weights predicted from the query (sigmoid weights, FUTR3D's: each neighbour
counts on its own, and a query without neighbours sums nothing instead of normalizing over nothing);
the radar feature is concatenated with the LiDAR feature the deformable attention sampled and an MLP
fuses the two (docs/design.md §1 "Baselines"). Padding and frames without radar: the missing
neighbours get weight zero and the query's radar feature is zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from lirafusion.data.schema import RADAR

RADAR_POINT_CHANNELS = 64
RADAR_TOP_K = 8  # neighbours per query (FUTR3D reads a handful of the nearest returns)


@dataclass
class EncodedRadar:
    """A batch's radar points after the encoder, padded to the most returns of a frame."""

    features: torch.Tensor  # (B, M, C), zero on padding
    xy: torch.Tensor  # (B, M, 2) metres, LiDAR frame
    valid: torch.Tensor  # (B, M) bool


class RadarPointEncoder(nn.Module):
    """Point-wise MLP over the RADAR columns (x y z rcs vx_comp vy_comp dt) -> C features."""

    def __init__(self, out_channels: int = RADAR_POINT_CHANNELS, in_channels: int = len(RADAR)):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(in_channels, out_channels), nn.LayerNorm(out_channels), nn.ReLU(inplace=True),
                                 nn.Linear(out_channels, out_channels), nn.LayerNorm(out_channels), nn.ReLU(inplace=True))
        self.out_channels = out_channels
        self.in_channels = in_channels

    def encode(self, radar: list[torch.Tensor]) -> EncodedRadar:
        """`forward` as an EncodedRadar."""
        return EncodedRadar(*self(radar))

    def forward(self, radar: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Ragged per-frame (M_i, 7) points -> padded (B, M, C) features, (B, M, 2) xy, (B, M) valid mask."""
        b = len(radar)
        m = max([len(r) for r in radar] + [1])
        ref = radar[0] if b else torch.zeros(0, len(RADAR))
        if any(r.dim() != 2 or r.shape[1] != self.in_channels for r in radar):
            raise ValueError(f"radar point encoder needs (M, {self.in_channels}) points per frame, got "
                             f"{[tuple(r.shape) for r in radar]}")
        pts = ref.new_zeros((b, m, self.in_channels))
        valid = torch.zeros((b, m), dtype=torch.bool, device=ref.device)
        for i, r in enumerate(radar):
            pts[i, : len(r)] = r
            valid[i, : len(r)] = True
        feats = self.mlp(pts) * valid[..., None].to(pts.dtype)
        return feats, pts[..., :2], valid


def nearest_radar(ref_xy: torch.Tensor, radar_xy: torch.Tensor, valid: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The k nearest valid radar points (xy) of each reference point.

    ref_xy (B, Q, 2), radar_xy (B, M, 2), valid (B, M) -> index (B, Q, k) into M and (B, Q, k) bool
    (False where a frame has fewer than k valid points)."""
    d2 = torch.cdist(ref_xy.float(), radar_xy.float()).square()
    d2 = d2.masked_fill(~valid[:, None, :], float("inf"))
    k_eff = min(k, radar_xy.shape[1])
    dist, idx = d2.topk(k_eff, dim=-1, largest=False)
    ok = torch.isfinite(dist)
    if k_eff < k:  # pad to k with invalid neighbours
        pad = k - k_eff
        idx = torch.cat([idx, idx.new_zeros((*idx.shape[:2], pad))], dim=-1)
        ok = torch.cat([ok, ok.new_zeros((*ok.shape[:2], pad))], dim=-1)
    return idx, ok


class QueryRadarSampler(nn.Module):
    """Per query: attention-weighted sum of its top-k radar neighbours' features (plus their offsets)."""

    def __init__(self, query_channels: int, radar_channels: int = RADAR_POINT_CHANNELS, k: int = RADAR_TOP_K):
        super().__init__()
        if k < 1:
            raise ValueError(f"radar neighbours per query must be at least 1, got {k}")
        self.k = k
        self.weights = nn.Linear(query_channels, k)
        # The neighbour's offset from the reference point tells the query where the return lies.
        self.offset_proj = nn.Linear(2, radar_channels)
        self.out_proj = nn.Linear(radar_channels, radar_channels)
        self.out_channels = radar_channels
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # FUTR3D's init: zero attention weights (every neighbour at sigmoid 0.5), Xavier output projection.
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)
        nn.init.xavier_uniform_(self.out_proj.weight)
        nn.init.zeros_(self.out_proj.bias)

    def forward(self, query: torch.Tensor, ref_xy: torch.Tensor, feats: torch.Tensor, radar_xy: torch.Tensor,
                valid: torch.Tensor) -> torch.Tensor:
        """query (B, Q, D), ref_xy (B, Q, 2) metres, feats (B, M, C), radar_xy (B, M, 2), valid (B, M) -> (B, Q, C)."""
        b, q, _ = query.shape
        idx, ok = nearest_radar(ref_xy, radar_xy, valid, self.k)
        gather = idx.reshape(b, -1)
        nb_feat = torch.gather(feats, 1, gather[..., None].expand(-1, -1, feats.shape[-1])).view(b, q, self.k, -1)
        nb_xy = torch.gather(radar_xy, 1, gather[..., None].expand(-1, -1, 2)).view(b, q, self.k, 2)
        nb = nb_feat + self.offset_proj((nb_xy - ref_xy[:, :, None, :]).to(nb_feat.dtype))
        # Sigmoid weights times the neighbour mask (FUTR3D): padding adds nothing, and a query without any
        # neighbour sums zeros, so no softmax over an empty set can put NaN into values or gradients.
        w = self.weights(query).float().sigmoid() * ok.to(torch.float32)
        summed = (w[..., None].to(nb.dtype) * nb).sum(2)
        return self.out_proj(summed) * ok.any(-1, keepdim=True).to(summed.dtype)


class ModalityFusion(nn.Module):
    """[LiDAR-sampled (D) | radar (C)] -> D, FUTR3D's two-layer MLP with LayerNorm."""

    def __init__(self, query_channels: int, radar_channels: int = RADAR_POINT_CHANNELS):
        super().__init__()
        d = query_channels
        self.mlp = nn.Sequential(nn.Linear(d + radar_channels, d), nn.LayerNorm(d), nn.ReLU(inplace=True),
                                 nn.Linear(d, d), nn.LayerNorm(d))

    def forward(self, lidar: torch.Tensor, radar: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([lidar, radar], dim=-1))
