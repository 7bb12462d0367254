"""The paper's middle fusion: per-scale gates from both BEV maps weight each modality, then concat.

At each scale (LiRaFusion `middle_fusion_layer.py`, after the 3D-CVF / gated information fusion
networks): g_L = sigmoid(conv3x3(cat(L, R))), g_R = sigmoid(another conv3x3(cat(L, R))),
out = cat(L * g_L, R * g_R). No BN, no activation after. Channel-specific gates have one channel
per feature channel; the channel-constant ablation one per modality, broadcast over C.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from lirafusion.config import GateMode


@dataclass
class GateMaps:
    """Gates per scale. In a batch each is (B, C or 1, H, W); in one frame's Detections (C or 1, H, W)."""

    lidar: list[torch.Tensor]
    radar: list[torch.Tensor]

    def frame(self, i: int) -> "GateMaps":
        """One frame's gates, detached, float32 (also after bf16 inference), on the CPU."""
        return GateMaps([g[i].detach().float().cpu() for g in self.lidar], [g[i].detach().float().cpu() for g in self.radar])


class GatedFusionScale(nn.Module):
    def __init__(self, lidar_channels: int, radar_channels: int, gate: GateMode):
        super().__init__()
        self.gate = GateMode(gate)
        both = lidar_channels + radar_channels
        constant = self.gate is GateMode.CHANNEL_CONSTANT
        self.lidar_gate = nn.Conv2d(both, 1 if constant else lidar_channels, 3, padding=1)
        self.radar_gate = nn.Conv2d(both, 1 if constant else radar_channels, 3, padding=1)
        self.out_channels = both

    def forward(self, lidar: torch.Tensor, radar: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = torch.cat([lidar, radar], dim=1)
        # Both gates read the same input: one conv with both weight sets (the copies are a few hundred KB)
        # instead of two. Measured here (1 thread, lite sizes, forward + backward, CPU time): channel-specific
        # 267 -> 246 ms (128 -> 2 x 64 at 64^2), channel-constant 124 -> 60 ms (2 x 1 output).
        weight = torch.cat([self.lidar_gate.weight, self.radar_gate.weight])
        bias = torch.cat([self.lidar_gate.bias, self.radar_gate.bias])
        g_l, g_r = torch.sigmoid(F.conv2d(x, weight, bias, padding=1)).split(
            [self.lidar_gate.out_channels, self.radar_gate.out_channels], dim=1)
        # (B, 1, H, W) gates broadcast over C: the paper's `.repeat(1, C, 1, 1)` without the copy.
        return torch.cat([lidar * g_l, radar * g_r], dim=1), g_l, g_r


class GatedFusion(nn.Module):
    """Gated fusion at every scale of the two streams; returns the fused maps and the gates."""

    def __init__(self, lidar_channels: Sequence[int], radar_channels: Sequence[int], gate: GateMode):
        super().__init__()
        if len(lidar_channels) != len(radar_channels):
            raise ValueError(f"gated fusion: {len(lidar_channels)} LiDAR scales but {len(radar_channels)} radar scales")
        self.scales = nn.ModuleList(GatedFusionScale(cl, cr, gate) for cl, cr in zip(lidar_channels, radar_channels))
        self.out_channels = tuple(s.out_channels for s in self.scales)

    def forward(self, lidar: Sequence[torch.Tensor], radar: Sequence[torch.Tensor]) -> tuple[list[torch.Tensor], GateMaps]:
        fused, gl, gr = [], [], []
        for scale, l, r in zip(self.scales, lidar, radar):
            if l.shape[-2:] != r.shape[-2:]:
                raise ValueError(f"gated fusion: LiDAR map {tuple(l.shape)} and radar map {tuple(r.shape)} are not aligned")
            f, a, b = scale(l, r)
            fused.append(f)
            gl.append(a)
            gr.append(b)
        return fused, GateMaps(gl, gr)
