"""TransHead: FUTR3D's query decoder over the FPN's BEV maps (docs/design.md §1 "Neck and heads").

Object queries (a learned embedding split into a content part and a position part; reference points
= sigmoid of a linear map of the position part, normalized x y z over the point range) pass through
N decoder layers: self-attention (queries among themselves), cross-attention over every FPN level at
or around the reference point (`deformable_attention.py`, `CrossAttention`: the paper's one read per
level at the reference point with sigmoid weights, or Deformable DETR's multi-scale deformable
attention), FFN, each with a residual and a LayerNorm; the cross-attention's residual also adds an MLP
embedding of the reference point (FUTR3D's `pos_encoder`), so a query knows where it currently is.
After every layer a classification branch gives class logits and a regression branch a box code; its
centre part refines the reference point (iterative box refinement: new = sigmoid(delta +
inverse_sigmoid(old)), detached for the next layer).

Box code (10 values): cx cy cz in metres in the LiDAR frame (the sigmoid output scaled to the point
range, as FUTR3D's head does), log l, log w, log h, sin yaw, cos yaw, vx, vy. Training matches the
queries of EVERY layer to the ground truth (Hungarian, `hungarian.py`) and applies a sigmoid focal
loss (matched queries positive for their box's class, all else negative) and a code-weighted L1 to the
matched codes, both normalized by the number of matched boxes. Decoding is NMS-free: the top K
(query, class) scores of the last layer, filtered by `post_center_range`.

FUTR3D-LR (FusionMode.QUERY; docs/design.md §1 "Baselines"): built with a radar point encoder and, per
decoder layer, a radar sampler and a modality-fusion MLP, the head takes the batch's radar points too.
They are encoded once per forward; in every layer each query reads its top-k nearest returns around its
current reference point (in metres) and the fusion MLP merges that radar feature with the query's LiDAR
cross-attention output, before the residual (FUTR3D's cross-attention with radar).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from lirafusion.classes import CLASSES
from lirafusion.config import CrossAttention, TransHeadConfig
from lirafusion.model.center_head import DecodedBoxes, global_normalizer
from lirafusion.model.deformable_attention import MultiScaleDeformableAttention, ReferencePointAttention
from lirafusion.model.hungarian import HungarianAssigner
from lirafusion.model.inputs import GtBoxes
from lirafusion.model.radar_query_sampling import EncodedRadar, ModalityFusion, QueryRadarSampler, RadarPointEncoder

# Box code columns.
CODE_SIZE = 10
CODE_X, CODE_Y, CODE_Z, CODE_L, CODE_W, CODE_H, CODE_SIN, CODE_COS, CODE_VX, CODE_VY = range(CODE_SIZE)
MATCH_DIMS = 8  # the matching cost's L1 leaves the velocity out (FUTR3D's assigner)
# GtBoxes columns: x y z l w h yaw vx vy.
GT_X, GT_Y, GT_Z, GT_L, GT_W, GT_H, GT_YAW, GT_VX, GT_VY = range(9)
# Classification bias init: sigmoid = 0.01 at the start (DETR heads' `bias_init_with_prob(0.01)`).
CLS_PRIOR = 0.01
INVERSE_SIGMOID_EPS = 1e-5


def inverse_sigmoid(x: torch.Tensor, eps: float = INVERSE_SIGMOID_EPS) -> torch.Tensor:
    """log(x / (1 - x)) with x clamped to [eps, 1 - eps] (Deformable DETR's), in fp32."""
    x = x.float().clamp(0, 1)
    return torch.log(x.clamp(min=eps) / (1 - x).clamp(min=eps))


def encode_boxes(boxes: torch.Tensor) -> torch.Tensor:
    """(K, 9) x y z l w h yaw vx vy -> (K, 10) box code (NaN velocity stays NaN)."""
    b = boxes.float()
    return torch.cat([b[:, [GT_X, GT_Y, GT_Z]], b[:, [GT_L, GT_W, GT_H]].log(),
                      b[:, [GT_YAW]].sin(), b[:, [GT_YAW]].cos(), b[:, [GT_VX, GT_VY]]], 1)


def decode_codes(code: torch.Tensor) -> torch.Tensor:
    """(..., 10) box code -> (..., 9) x y z l w h yaw vx vy (yaw in (-pi, pi])."""
    code = code.float()
    yaw = torch.atan2(code[..., CODE_SIN], code[..., CODE_COS])
    return torch.cat([code[..., CODE_X:CODE_Z + 1], code[..., CODE_L:CODE_H + 1].exp(), yaw[..., None],
                      code[..., CODE_VX:CODE_VY + 1]], -1)


@dataclass
class TransPreds:
    """What the head gives per decoder layer: class logits and box codes of every query."""

    logits: torch.Tensor  # (layers, B, Q, classes)
    codes: torch.Tensor  # (layers, B, Q, 10), centre in metres


@dataclass
class TransTargets:
    """One frame's boxes the head can learn: class channels, box codes (velocity 0 where unknown), and
    per-code weights (the config's code weights; an unknown velocity trains toward 0 as a known one)."""

    channels: torch.Tensor  # (K,) int64 into the head's classes
    codes: torch.Tensor  # (K, 10)
    weights: torch.Tensor  # (K, 10)


class DecoderLayer(nn.Module):
    """Self-attention -> cross-attention over the FPN maps -> FFN, each residual + LayerNorm (FUTR3D's
    operation order: self_attn, norm, cross_attn, norm, ffn, norm)."""

    def __init__(self, embed: int, heads: int, levels: int, points: int, ffn: int, dropout: float,
                 attention_dropout: float, radar_sampler: QueryRadarSampler | None = None,
                 modality_fusion: ModalityFusion | None = None,
                 cross_attention: CrossAttention = CrossAttention.DEFORMABLE):
        super().__init__()
        if (radar_sampler is None) != (modality_fusion is None):
            raise ValueError("a decoder layer reads radar with both a radar sampler and a modality fusion, or neither")
        self.self_attn = nn.MultiheadAttention(embed, heads, dropout=attention_dropout, batch_first=True)
        self.cross_attn: MultiScaleDeformableAttention | ReferencePointAttention
        if cross_attention is CrossAttention.REFERENCE_POINT:
            if points != 1:
                raise ValueError(f"the reference-point cross-attention reads 1 point per level, not {points}")
            self.cross_attn = ReferencePointAttention(embed, levels)
        else:
            self.cross_attn = MultiScaleDeformableAttention(embed, heads, levels, points)
        # FUTR3D's `pos_encoder`: where the query's reference point is, added to the cross-attention output.
        self.ref_embed = nn.Sequential(nn.Linear(3, embed), nn.LayerNorm(embed), nn.ReLU(inplace=True),
                                       nn.Linear(embed, embed), nn.LayerNorm(embed))
        self.ffn = nn.Sequential(nn.Linear(embed, ffn), nn.ReLU(inplace=True), nn.Dropout(dropout), nn.Linear(ffn, embed))
        self.norms = nn.ModuleList(nn.LayerNorm(embed) for _ in range(3))
        self.dropout = nn.Dropout(dropout)
        # FUTR3D-LR only (registered after the LiDAR-only parts: their init and state-dict order stay as they were).
        self.radar_sampler = radar_sampler
        self.modality_fusion = modality_fusion

    def forward(self, query: torch.Tensor, query_pos: torch.Tensor, reference: torch.Tensor,
                maps: Sequence[torch.Tensor], radar: EncodedRadar | None = None,
                reference_xy_m: torch.Tensor | None = None) -> torch.Tensor:
        """`radar` / `reference_xy_m` ((B, Q, 2) the reference points in metres): a radar-reading layer's inputs."""
        q = query + query_pos
        attn = self.self_attn(q, q, query, need_weights=False)[0]
        query = self.norms[0](query + self.dropout(attn))
        q = query + query_pos
        cross = self.cross_attn(q, reference[..., :2], maps)
        if self.radar_sampler is not None:
            assert self.modality_fusion is not None
            if radar is None or reference_xy_m is None:
                raise ValueError("this decoder layer reads radar: pass the encoded radar and the reference points in metres")
            # FUTR3D: the radar feature beside the LiDAR one, one MLP back to the embedding width.
            cross = self.modality_fusion(cross, self.radar_sampler(q, reference_xy_m, radar.features, radar.xy, radar.valid))
        query = self.norms[1](query + self.dropout(cross) + self.ref_embed(inverse_sigmoid(reference)))
        return self.norms[2](query + self.dropout(self.ffn(query)))


def _cls_branch(embed: int, classes: int) -> nn.Sequential:
    # DETR head's classification branch: 2 x (Linear, LayerNorm, ReLU) then Linear.
    return nn.Sequential(nn.Linear(embed, embed), nn.LayerNorm(embed), nn.ReLU(inplace=True),
                         nn.Linear(embed, embed), nn.LayerNorm(embed), nn.ReLU(inplace=True), nn.Linear(embed, classes))


def _reg_branch(embed: int) -> nn.Sequential:
    # FUTR3D's regression branch: 2 x (Linear, ReLU), no norm, then Linear to the code.
    return nn.Sequential(nn.Linear(embed, embed), nn.ReLU(inplace=True), nn.Linear(embed, embed), nn.ReLU(inplace=True),
                         nn.Linear(embed, CODE_SIZE))


class TransHead(nn.Module):
    """FUTR3D's detection head: forward(FPN maps[, radar points]) -> TransPreds, loss(preds, gt) -> dict,
    decode(preds) -> boxes. With `radar_encoder` (and one radar sampler and modality fusion per decoder layer)
    it is FUTR3D-LR's head and `forward` reads the radar points."""

    def __init__(self, config: TransHeadConfig, point_range: Sequence[float],
                 radar_encoder: RadarPointEncoder | None = None,
                 radar_samplers: Sequence[QueryRadarSampler] | None = None,
                 modality_fusions: Sequence[ModalityFusion] | None = None):
        super().__init__()
        given = [x is not None for x in (radar_encoder, radar_samplers, modality_fusions)]
        if any(given) and not all(given):
            raise ValueError("a radar-reading TransHead needs radar_encoder, radar_samplers and modality_fusions together")
        if all(given):
            assert radar_samplers is not None and modality_fusions is not None
            if not len(radar_samplers) == len(modality_fusions) == config.decoder_layers:
                raise ValueError(f"{len(radar_samplers)} radar samplers and {len(modality_fusions)} modality fusions for "
                                 f"{config.decoder_layers} decoder layers; give one of each per layer")
        unknown = [c for c in config.classes if c not in CLASSES]
        if unknown:
            raise ValueError(f"TransHead classes name unknown classes {unknown}; classes are {CLASSES}")
        if len(config.code_weights) != CODE_SIZE:
            raise ValueError(f"code_weights needs {CODE_SIZE} values, got {len(config.code_weights)}")
        if len(point_range) != 6 or not all(point_range[i] < point_range[i + 3] for i in range(3)):
            raise ValueError(f"point_range must be x0 y0 z0 x1 y1 z1 with x0 < x1, y0 < y1, z0 < z1, got {point_range}")
        self.config = config
        self.point_range = tuple(float(v) for v in point_range)
        c, n = config.fpn_channels, len(config.classes)
        self.num_classes, self.embed_dims = n, c
        self.query_embedding = nn.Embedding(config.num_queries, 2 * c)  # position part, content part
        self.reference_points = nn.Linear(c, 3)
        samplers = list(radar_samplers) if radar_samplers is not None else [None] * config.decoder_layers
        fusions = list(modality_fusions) if modality_fusions is not None else [None] * config.decoder_layers
        self.layers = nn.ModuleList(
            DecoderLayer(c, config.num_heads, config.fpn_levels, config.num_points, config.ffn_channels, config.dropout,
                         config.attention_dropout, samplers[i], fusions[i], config.cross_attention)
            for i in range(config.decoder_layers))
        self.cls_branches = nn.ModuleList(_cls_branch(c, n) for _ in range(config.decoder_layers))
        self.reg_branches = nn.ModuleList(_reg_branch(c) for _ in range(config.decoder_layers))
        self.assigner = HungarianAssigner(config.cls_cost_weight, config.bbox_cost_weight, config.focal_alpha,
                                          config.focal_gamma, MATCH_DIMS)
        # From Python lists: checkpoints build models on the meta device.
        labels = [CLASSES.index(k) for k in config.classes]
        self.register_buffer("class_labels", torch.tensor(labels, dtype=torch.long), persistent=False)
        self.register_buffer("label_channel", torch.tensor([labels.index(i) if i in labels else -1 for i in range(len(CLASSES))],
                                                           dtype=torch.long), persistent=False)
        self.register_buffer("code_weights", torch.tensor(config.code_weights, dtype=torch.float32), persistent=False)
        self.register_buffer("range_lo", torch.tensor(self.point_range[:3], dtype=torch.float32), persistent=False)
        self.register_buffer("range_hi", torch.tensor(self.point_range[3:], dtype=torch.float32), persistent=False)
        self.radar_encoder = radar_encoder
        self.reset_parameters()

    @property
    def reads_radar(self) -> bool:
        """Whether `forward` takes the radar points (FUTR3D-LR)."""
        return self.radar_encoder is not None

    def reset_parameters(self) -> None:
        # Deformable DETR's transformer init: Xavier for every matrix of the decoder, then the cross-
        # attention's own init; the reference-point map Xavier with zero bias; class bias at prior 0.01.
        for layer in self.layers:
            for p in layer.parameters():
                if p.dim() > 1:
                    nn.init.xavier_uniform_(p)
            layer.cross_attn.reset_parameters()
            if layer.radar_sampler is not None:
                layer.radar_sampler.reset_parameters()  # FUTR3D: zero radar attention weights, Xavier projections
        nn.init.xavier_uniform_(self.reference_points.weight)
        nn.init.zeros_(self.reference_points.bias)
        for branch in self.cls_branches:
            nn.init.constant_(branch[-1].bias, -math.log((1 - CLS_PRIOR) / CLS_PRIOR))

    # --- forward --------------------------------------------------------------------------------

    def forward(self, maps: Sequence[torch.Tensor], radar: Sequence[torch.Tensor] | None = None) -> TransPreds:
        """FPN maps -> every layer's predictions. `radar`: per frame (M_i, 7) RADAR points in the LiDAR frame,
        read by a radar-reading head only (None or zero-length frames: a zero radar feature)."""
        if len(maps) != self.config.fpn_levels:
            raise ValueError(f"TransHead built for {self.config.fpn_levels} FPN levels, got {len(maps)} maps")
        bsz = maps[0].shape[0]
        encoded = None
        if self.radar_encoder is not None:
            if radar is None:
                radar = [maps[0].new_zeros((0, self.radar_encoder.in_channels), dtype=torch.float32)] * bsz
            if len(radar) != bsz:
                raise ValueError(f"TransHead: {len(radar)} radar clouds for a batch of {bsz}")
            encoded = self.radar_encoder.encode(list(radar))  # once per forward, read by every layer
        elif radar is not None:
            raise ValueError("this TransHead reads no radar (built without a radar encoder: not fusion mode 'query')")
        pos, content = self.query_embedding.weight.split(self.embed_dims, dim=1)
        query_pos = pos[None].expand(bsz, -1, -1)
        query = content[None].expand(bsz, -1, -1)
        # Normalized x y z over the point range; fp32 (refinement adds logits, bf16 would lose the position).
        reference = self.reference_points(query_pos).float().sigmoid()
        lo, span = self.range_lo, self.range_hi - self.range_lo
        logits, codes = [], []
        for layer, cls_branch, reg_branch in zip(self.layers, self.cls_branches, self.reg_branches):
            ref_xy_m = None if encoded is None else lo[:2] + reference[..., :2] * span[:2]
            query = layer(query, query_pos, reference, maps, encoded, ref_xy_m)
            delta = reg_branch(query).float()
            centre = (delta[..., :3] + inverse_sigmoid(reference)).sigmoid()
            codes.append(torch.cat([lo + centre * span, delta[..., 3:]], -1))
            logits.append(cls_branch(query).float())
            reference = centre.detach()  # the next layer refines this one's boxes; no gradient through it
        return TransPreds(torch.stack(logits), torch.stack(codes))

    # --- training -------------------------------------------------------------------------------

    @torch.no_grad()
    def targets(self, gt: GtBoxes, device: torch.device) -> TransTargets:
        """The boxes of one frame the head learns: classes it predicts, positive size, centre inside the
        point range in x and y (the head's centres cannot leave it; FUTR3D's pipeline drops such boxes too)."""
        boxes, labels = gt.boxes.to(device).float(), gt.labels.to(device)
        channel = self.label_channel[labels]  # -1: a class the head does not predict
        x0, y0, _, x1, y1, _ = self.point_range
        ok = (channel >= 0) & (boxes[:, GT_L] > 0) & (boxes[:, GT_W] > 0) & (boxes[:, GT_H] > 0)
        ok &= (boxes[:, GT_X] >= x0) & (boxes[:, GT_X] <= x1) & (boxes[:, GT_Y] >= y0) & (boxes[:, GT_Y] <= y1)
        boxes, channel = boxes[ok], channel[ok]
        code = encode_boxes(boxes)
        # An unknown velocity (NaN) is a target of 0 at the normal weight, as the official loader trains it
        # (docs/design.md §1 "Recipes").
        weights = self.code_weights.expand(len(code), -1).clone()
        return TransTargets(channel, torch.nan_to_num(code, nan=0.0), weights)

    def loss(self, preds: TransPreds, gt: Sequence[GtBoxes]) -> dict[str, torch.Tensor]:
        """Per decoder layer: focal classification loss and weighted L1 on the matched box codes, each over
        max(#matched boxes, 1); `layer{i}.cls`, `layer{i}.bbox` and their sum `total`."""
        cfg = self.config
        logits, codes = preds.logits.float(), preds.codes.float()
        nl, bsz = logits.shape[:2]
        if len(gt) != bsz:
            raise ValueError(f"TransHead.loss: {len(gt)} ground-truth frames for a batch of {bsz}")
        device = logits.device
        cls_target = torch.zeros_like(logits)
        layer_idx, frame_idx, query_idx, tgt_codes, tgt_weights = [], [], [], [], []
        num_pos = 0
        for b, frame_gt in enumerate(gt):
            t = self.targets(frame_gt, device)
            if len(t.channels) == 0:
                continue
            # All layers' costs of this frame in one tensor, one copy to the CPU for the L scipy calls.
            matches = self.assigner.assign_all(self.assigner.cost(logits[:, b].detach(), codes[:, b].detach(),
                                                                  t.channels, t.codes))
            for lvl, m in enumerate(matches):
                q, g = m.query_index.to(device), m.gt_index.to(device)
                cls_target[lvl, b, q, t.channels[g]] = 1.0
                layer_idx.append(torch.full_like(q, lvl))
                frame_idx.append(torch.full_like(q, b))
                query_idx.append(q)
                tgt_codes.append(t.codes[g])
                tgt_weights.append(t.weights[g])
            num_pos += len(matches[0])
        # Summed over the DDP processes, as FUTR3D's `reduce_mean` of the positive count.
        norm = global_normalizer(torch.tensor(float(num_pos), device=device), floor=1.0)
        l_cls = sigmoid_focal_loss(logits, cls_target, cfg.focal_alpha, cfg.focal_gamma).sum((1, 2, 3))
        l_cls = l_cls / norm * cfg.cls_loss_weight
        if layer_idx:
            li, fi, qi = torch.cat(layer_idx), torch.cat(frame_idx), torch.cat(query_idx)
            err = ((codes[li, fi, qi] - torch.cat(tgt_codes)).abs() * torch.cat(tgt_weights)).sum(1)
            l_box = err.new_zeros(nl).index_add(0, li, err)
        else:
            # No box in the batch: a zero that keeps every regression branch in the graph (DDP).
            l_box = (codes * 0.0).sum((1, 2, 3))
        l_box = l_box / norm * cfg.bbox_loss_weight
        losses: dict[str, torch.Tensor] = {}
        for lvl in range(nl):
            losses[f"layer{lvl}.cls"] = l_cls[lvl]
            losses[f"layer{lvl}.bbox"] = l_box[lvl]
        losses["total"] = l_cls.sum() + l_box.sum()
        return losses

    # --- inference ------------------------------------------------------------------------------

    @torch.no_grad()
    def decode(self, preds: TransPreds) -> list[DecodedBoxes]:
        """Last layer: the top K (query, class) sigmoid scores per frame (a query may give several classes,
        as FUTR3D's NMS-free coder), score threshold, centre within post_center_range; best first."""
        cfg = self.config
        logits, codes = preds.logits[-1].float(), preds.codes[-1].float()
        bsz, nq, nc = logits.shape
        k = min(cfg.top_k, nq * nc)
        scores, flat = logits.sigmoid().flatten(1).topk(k, dim=1)  # (B, K)
        query, channel = flat // nc, flat % nc
        boxes = decode_codes(torch.gather(codes, 1, query[..., None].expand(-1, -1, CODE_SIZE)))  # (B, K, 9)
        labels = self.class_labels[channel]
        lo = torch.tensor(cfg.post_center_range[:3], device=boxes.device)
        hi = torch.tensor(cfg.post_center_range[3:], device=boxes.device)
        centre = boxes[..., :3]
        keep = (scores > cfg.score_threshold) & (centre >= lo).all(-1) & (centre <= hi).all(-1)
        return [DecodedBoxes(boxes[b][keep[b]], scores[b][keep[b]], labels[b][keep[b]]) for b in range(bsz)]


def sigmoid_focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """Element-wise sigmoid focal loss (RetinaNet; mmdet's `FocalLoss(use_sigmoid=True)`), not reduced."""
    p = logits.sigmoid()
    pt = (1 - p) * target + p * (1 - target)  # 1 - probability of the true label
    weight = (alpha * target + (1 - alpha) * (1 - target)) * pt.pow(gamma)
    return F.binary_cross_entropy_with_logits(logits, target, reduction="none") * weight


__all__ = [
    "CODE_SIZE", "DecoderLayer", "TransHead", "TransPreds", "TransTargets", "decode_codes", "encode_boxes",
    "inverse_sigmoid", "sigmoid_focal_loss",
]
