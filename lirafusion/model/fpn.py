"""FPN neck of the TransHead models (FUTR3D's LiDAR `FPNV2` settings, docs/design.md §1 "Neck and heads").

The two fused BEV scales become `num_outs` maps of `out_channels` each: a 1x1 lateral conv per input
scale, a top-down pass (nearest upsampling of the coarser lateral, added to the finer one), a 3x3 output
conv per scale, then extra levels by stride-2 3x3 convs — the first on the coarsest INPUT map (mmdet's
`add_extra_convs='on_input'`), the next ones on the previous output. Every conv is conv-BN-ReLU (the
paper's norm_cfg: BN eps 1e-3, momentum 0.01; ReLU act_cfg), Xavier-uniform initialised as mmdet's FPN.
With the `nuscenes` sizes: 256 @ 128², 512 @ 64² in, 4 x 256 @ 128², 64², 32², 16² out.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F

from lirafusion.model.backbone2d import BN_EPS, BN_MOMENTUM


def _conv_bn_relu(cin: int, cout: int, kernel: int, stride: int = 1) -> nn.Sequential:
    # Not in place: the lateral outputs are summed in the top-down pass and read again by autograd.
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel, stride=stride, padding=kernel // 2, bias=False),
        nn.BatchNorm2d(cout, eps=BN_EPS, momentum=BN_MOMENTUM),
        nn.ReLU(inplace=False),
    )


class FPN(nn.Module):
    """Feature pyramid over `in_channels` scales (finest first) -> `num_outs` maps of `out_channels`."""

    def __init__(self, in_channels: Sequence[int], out_channels: int, num_outs: int):
        super().__init__()
        in_channels = tuple(int(c) for c in in_channels)
        if not in_channels:
            raise ValueError("FPN needs at least one input scale")
        if num_outs < len(in_channels):
            raise ValueError(f"FPN: num_outs {num_outs} is fewer than the {len(in_channels)} input scales")
        self.in_channels = in_channels
        self.out_channels = int(out_channels)
        self.num_outs = int(num_outs)
        self.lateral = nn.ModuleList(_conv_bn_relu(c, out_channels, 1) for c in in_channels)
        self.output = nn.ModuleList(_conv_bn_relu(out_channels, out_channels, 3) for _ in in_channels)
        extra = num_outs - len(in_channels)
        self.extra = nn.ModuleList(
            _conv_bn_relu(in_channels[-1] if i == 0 else out_channels, out_channels, 3, stride=2) for i in range(extra))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.xavier_uniform_(m.weight)

    def forward(self, feats: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        if len(feats) != len(self.in_channels):
            raise ValueError(f"FPN built for {len(self.in_channels)} scales, got {len(feats)}")
        laterals = [conv(f) for conv, f in zip(self.lateral, feats)]
        for i in range(len(laterals) - 1, 0, -1):
            # Out of place: laterals[i - 1] is a ReLU output its backward needs.
            up = F.interpolate(laterals[i], size=laterals[i - 1].shape[-2:], mode="nearest")
            laterals[i - 1] = laterals[i - 1] + up
        outs = [conv(x) for conv, x in zip(self.output, laterals)]
        for i, conv in enumerate(self.extra):
            # The first extra level reads the coarsest input; later ones the previous output, which is
            # already ReLU'd (FUTR3D's relu_before_extra_convs=True would change nothing here).
            outs.append(conv(feats[-1] if i == 0 else outs[-1]))
        return outs


__all__ = ["FPN"]
