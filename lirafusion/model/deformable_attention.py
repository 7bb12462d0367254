"""The TransHead's two cross-attentions over BEV maps, in plain torch (docs/design.md §1 "Neck and heads";
`CrossAttention` in config.py picks one).

`MultiScaleDeformableAttention` (Deformable DETR's, FUTR3D master's LiDAR attention): each query looks at
`num_points` locations per head and per map level around its reference point: location = reference
(normalized BEV x, y in [0, 1]) + a learned offset (in cells of that level, so divided by the level's
width / height). The value maps (a learned projection of the maps) are sampled bilinearly there with
`F.grid_sample` (align_corners=False: 0 and 1 are the outer edges of the first and last cells, the BEV
raster's geometry; zeros outside the map); the samples are summed with learned weights (a softmax over
levels x points per head) and projected.

`ReferencePointAttention` (LiRaFusion's LiDAR attention, FUTR3D's with one point): each level is read
once, at the reference point itself, from the maps as they are (no value projection, no offsets, no
heads: one weight per level for all channels); the level samples are summed with one sigmoid weight per
level predicted from the query (independent, they need not sum to 1), then projected. The same bilinear
sampling (`deformable_sample` with one head and one point).

`deformable_sample_naive` is a per-query loop of explicit bilinear interpolation; it exists for the
tests, which check the fast path against it (values and gradients).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F


def deformable_sample(values: Sequence[torch.Tensor], locations: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Weighted bilinear samples of multi-level value maps.

    values: per level (B, heads, D, H_l, W_l). locations: (B, Q, heads, L, P, 2) normalized x, y
    (0..1 spans the map; outside reads zeros). weights: (B, Q, heads, L, P).
    Returns (B, Q, heads * D): sum over levels and points of weight x sample, per head.

    The sampling runs in fp32 whatever the autocast: a bf16 location (8 mantissa bits) would be off by
    up to a quarter cell on a 128-cell map.
    """
    b, q, heads, levels, points, _ = locations.shape
    if len(values) != levels:
        raise ValueError(f"deformable_sample: {len(values)} value maps for {levels} levels of locations")
    d = values[0].shape[2]
    out = None
    for lvl, v in enumerate(values):
        h, w = v.shape[-2:]
        # (B, heads, D, H, W) -> (B*heads, D, H, W); locations (B, Q, heads, P, 2) -> (B*heads, Q, P, 2).
        v = v.reshape(b * heads, d, h, w).float()
        grid = locations[:, :, :, lvl].permute(0, 2, 1, 3, 4).reshape(b * heads, q, points, 2).float() * 2 - 1
        sampled = F.grid_sample(v, grid, mode="bilinear", padding_mode="zeros", align_corners=False)  # (B*heads, D, Q, P)
        wl = weights[:, :, :, lvl].permute(0, 2, 1, 3).reshape(b * heads, 1, q, points).float()
        part = (sampled * wl).sum(-1)  # (B*heads, D, Q)
        out = part if out is None else out + part
    assert out is not None
    return out.view(b, heads, d, q).permute(0, 3, 1, 2).reshape(b, q, heads * d)


def deformable_sample_naive(values: Sequence[torch.Tensor], locations: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """`deformable_sample` as a loop over frames and queries with explicit bilinear interpolation (tests only).

    A location x in [0, 1] is the continuous pixel coordinate x * W - 0.5 (pixel centres at integers);
    the four neighbouring pixels get the usual bilinear weights, pixels outside the map count as zero.
    """
    b, q, heads, levels, points, _ = locations.shape
    d = values[0].shape[2]
    head_idx = torch.arange(heads, device=locations.device)[:, None].expand(heads, points)
    frames = []
    for bi in range(b):
        rows = []
        for qi in range(q):
            acc = locations.new_zeros((heads, d), dtype=torch.float32)
            for lvl in range(levels):
                v = values[lvl][bi].float()  # (heads, D, H, W)
                h, w = v.shape[-2:]
                x = locations[bi, qi, :, lvl, :, 0].float() * w - 0.5  # (heads, P)
                y = locations[bi, qi, :, lvl, :, 1].float() * h - 0.5
                x0, y0 = torch.floor(x), torch.floor(y)
                fx, fy = x - x0, y - y0
                wq = weights[bi, qi, :, lvl].float()  # (heads, P)
                for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
                    xi, yi = (x0 + dx).long(), (y0 + dy).long()
                    corner = (fx if dx else 1 - fx) * (fy if dy else 1 - fy)
                    inside = ((xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)).float()
                    picked = v[head_idx, :, yi.clamp(0, h - 1), xi.clamp(0, w - 1)]  # (heads, P, D)
                    acc = acc + ((wq * corner * inside)[..., None] * picked).sum(1)
            rows.append(acc.reshape(heads * d))
        frames.append(torch.stack(rows))
    return torch.stack(frames)


class MultiScaleDeformableAttention(nn.Module):
    """Deformable DETR's cross-attention: query (B, Q, C) + reference points (B, Q, 2) over L maps (B, C, H_l, W_l)."""

    def __init__(self, embed_dims: int, num_heads: int, num_levels: int, num_points: int):
        super().__init__()
        if embed_dims % num_heads:
            raise ValueError(f"deformable attention: embed_dims {embed_dims} is not divisible by num_heads {num_heads}")
        self.embed_dims, self.num_heads, self.num_levels, self.num_points = embed_dims, num_heads, num_levels, num_points
        self.sampling_offsets = nn.Linear(embed_dims, num_heads * num_levels * num_points * 2)
        self.attention_weights = nn.Linear(embed_dims, num_heads * num_levels * num_points)
        self.value_proj = nn.Linear(embed_dims, embed_dims)
        self.output_proj = nn.Linear(embed_dims, embed_dims)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # Deformable DETR's init: offsets start on a ring of head directions (head h looks along angle
        # 2 pi h / heads, point p at p + 1 cells), equal attention weights, Xavier projections.
        nn.init.zeros_(self.sampling_offsets.weight)
        theta = torch.arange(self.num_heads, dtype=torch.float32) * (2.0 * math.pi / self.num_heads)
        ring = torch.stack([theta.cos(), theta.sin()], -1)
        ring = ring / ring.abs().max(-1, keepdim=True).values
        ring = ring.view(self.num_heads, 1, 1, 2).repeat(1, self.num_levels, self.num_points, 1)
        ring = ring * torch.arange(1, self.num_points + 1, dtype=torch.float32).view(1, 1, -1, 1)
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(ring.reshape(-1))
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        for proj in (self.value_proj, self.output_proj):
            nn.init.xavier_uniform_(proj.weight)
            nn.init.zeros_(proj.bias)

    def project_values(self, maps: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        """Per level (B, C, H, W) -> (B, heads, C / heads, H, W): the value projection, one GEMM for all levels.

        (A 1x1 convolution with the same weights avoids the permute copies but runs torch's slow
        non-mkldnn conv path on CPU here, forward and backward: no faster.)"""
        if len(maps) != self.num_levels:
            raise ValueError(f"deformable attention built for {self.num_levels} levels, got {len(maps)} maps")
        b, c = maps[0].shape[:2]
        if c != self.embed_dims:
            raise ValueError(f"deformable attention built for {self.embed_dims} channels, got maps of {c}")
        sizes = [m.shape[-2] * m.shape[-1] for m in maps]
        flat = torch.cat([m.flatten(2).transpose(1, 2) for m in maps], 1)  # (B, sum HW, C)
        proj = self.value_proj(flat)
        d = c // self.num_heads
        out = []
        for m, part in zip(maps, proj.split(sizes, 1)):
            h, w = m.shape[-2:]
            out.append(part.reshape(b, h, w, self.num_heads, d).permute(0, 3, 4, 1, 2).contiguous())
        return out

    def locations_and_weights(self, query: torch.Tensor, reference_points: torch.Tensor,
                              shapes: Sequence[tuple[int, int]]) -> tuple[torch.Tensor, torch.Tensor]:
        """Sampling locations (B, Q, heads, L, P, 2) and softmax weights (B, Q, heads, L, P), both fp32."""
        b, q, _ = query.shape
        hd, lv, pt = self.num_heads, self.num_levels, self.num_points
        offsets = self.sampling_offsets(query).float().view(b, q, hd, lv, pt, 2)
        # Offsets are in cells of each level: x by the level's width, y by its height.
        cells = torch.tensor([[w, h] for h, w in shapes], dtype=torch.float32, device=query.device)
        locations = reference_points.float()[:, :, None, None, None, :] + offsets / cells[None, None, None, :, None, :]
        weights = self.attention_weights(query).float().view(b, q, hd, lv * pt).softmax(-1).view(b, q, hd, lv, pt)
        return locations, weights

    def forward(self, query: torch.Tensor, reference_points: torch.Tensor, maps: Sequence[torch.Tensor]) -> torch.Tensor:
        """query (B, Q, C) (content + position), reference_points (B, Q, 2) normalized x, y -> (B, Q, C)."""
        values = self.project_values(maps)
        locations, weights = self.locations_and_weights(query, reference_points, [tuple(m.shape[-2:]) for m in maps])
        sampled = deformable_sample(values, locations, weights)
        # fp32 samples into the projection's dtype (under autocast Linear casts them itself).
        return self.output_proj(sampled.to(self.output_proj.weight.dtype))


class ReferencePointAttention(nn.Module):
    """LiRaFusion's LiDAR cross-attention: query (B, Q, C) + reference points (B, Q, 2) over L maps (B, C, H_l, W_l).

    out = output_proj(sum_l sigmoid(w_l(query)) * bilinear(map_l, reference)): one read per level at the
    reference point, weights independent per level (they need not sum to 1), the maps unprojected."""

    def __init__(self, embed_dims: int, num_levels: int):
        super().__init__()
        self.embed_dims, self.num_levels = embed_dims, num_levels
        self.attention_weights = nn.Linear(embed_dims, num_levels)
        self.output_proj = nn.Linear(embed_dims, embed_dims)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # The official model's effective init: its attention zeroes the weight map, but the transformer's
        # init then gives every matrix of the decoder Xavier and re-inits only Deformable DETR attentions,
        # so the weight map trains from Xavier (zero bias: levels start near sigmoid 0.5). Xavier output
        # projection, zero bias.
        nn.init.xavier_uniform_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def level_weights(self, query: torch.Tensor) -> torch.Tensor:
        """(B, Q, C) -> (B, Q, L) sigmoid weights, fp32."""
        return self.attention_weights(query).float().sigmoid()

    def forward(self, query: torch.Tensor, reference_points: torch.Tensor, maps: Sequence[torch.Tensor]) -> torch.Tensor:
        """query (B, Q, C) (content + position), reference_points (B, Q, 2) normalized x, y -> (B, Q, C)."""
        if len(maps) != self.num_levels:
            raise ValueError(f"reference-point attention built for {self.num_levels} levels, got {len(maps)} maps")
        b, c = maps[0].shape[:2]
        if c != self.embed_dims:
            raise ValueError(f"reference-point attention built for {self.embed_dims} channels, got maps of {c}")
        q = query.shape[1]
        # One head of C channels, one point per level: the reference point itself on every level.
        values = [m[:, None] for m in maps]
        locations = reference_points.float()[:, :, None, None, None, :].expand(b, q, 1, self.num_levels, 1, 2)
        weights = self.level_weights(query).view(b, q, 1, self.num_levels, 1)
        sampled = deformable_sample(values, locations, weights)
        return self.output_proj(sampled.to(self.output_proj.weight.dtype))


__all__ = ["MultiScaleDeformableAttention", "ReferencePointAttention", "deformable_sample", "deformable_sample_naive"]
