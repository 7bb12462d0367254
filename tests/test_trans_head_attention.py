"""The TransHead's LiDAR cross-attention as the paper has it (`CrossAttention.REFERENCE_POINT`, LiRaFusion's
`FUTR3DCrossAtten` with num_points=1): each FPN level read once at the reference point with
`F.grid_sample`, one sigmoid weight per level, no value projection; the deformable attention kept as the
other kind; which presets use which, and configs saved before the field."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch
from torch.nn import functional as F

from lirafusion.config import CrossAttention, DetectorConfig, FusionMode, HeadKind, preset
from lirafusion.errors import ConfigError
from lirafusion.model.deformable_attention import MultiScaleDeformableAttention, ReferencePointAttention
from lirafusion.model.detector import build_detector
from lirafusion.model.trans_head import DecoderLayer, TransHead, inverse_sigmoid

pytestmark = pytest.mark.usefixtures("one_thread")

ASSETS = Path(__file__).resolve().parents[1] / "assets"
SHAPES = [(12, 10), (6, 5), (3, 3), (2, 1)]  # non-square, odd sizes: x / y or H / W mixed up would show
EMBED = 8


def _maps(b: int = 2, seed: int = 0) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(b, EMBED, h, w, generator=g) for h, w in SHAPES]


def _hand_read(maps: list[torch.Tensor], reference_xy: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """sum_l weights[..., l] x grid_sample(map_l, reference), by hand: (B, Q, C). The reference point
    (x, y in [0, 1] over the point range) is grid_sample's 2 r - 1 (x along the map's width), bilinear,
    align_corners=False (0 and 1 the outer cell edges), zeros outside: the official model's read."""
    grid = (reference_xy * 2 - 1)[:, :, None, :]  # (B, Q, 1, 2)
    out = 0
    for lvl, m in enumerate(maps):
        sampled = F.grid_sample(m, grid, mode="bilinear", padding_mode="zeros", align_corners=False)  # (B, C, Q, 1)
        out = out + sampled[..., 0].transpose(1, 2) * weights[..., lvl : lvl + 1]
    return out


def test_reference_point_attention_equals_a_hand_computed_grid_sample_of_every_level():
    torch.manual_seed(0)
    attn = ReferencePointAttention(EMBED, len(SHAPES))
    torch.nn.init.normal_(attn.attention_weights.weight, std=0.5)  # levels weighted apart, query by query
    torch.nn.init.normal_(attn.attention_weights.bias, std=0.5)
    torch.nn.init.normal_(attn.output_proj.bias, std=0.5)
    maps = _maps()
    query = torch.randn(2, 7, EMBED)
    ref = torch.rand(2, 7, 2)
    ref[0, 0] = torch.tensor([0.0, 1.0])  # corners and edges: half the bilinear taps outside read zeros
    ref[1, 1] = torch.tensor([0.999, 0.02])
    weights = torch.sigmoid(query @ attn.attention_weights.weight.T + attn.attention_weights.bias)  # (B, Q, L)
    want = _hand_read(maps, ref, weights) @ attn.output_proj.weight.T + attn.output_proj.bias
    got = attn(query, ref, maps)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(attn.level_weights(query), weights)
    # One weight per level for every channel (no heads), independent sigmoids: they need not sum to 1.
    assert weights.shape == (2, 7, len(SHAPES)) and not torch.allclose(weights.sum(-1), torch.ones(2, 7))
    # No value projection, no sampling offsets: the attention's parameters are the level weights and the output.
    assert sorted(n for n, _ in attn.named_parameters()) == [
        "attention_weights.bias", "attention_weights.weight", "output_proj.bias", "output_proj.weight"]
    assert attn.attention_weights.out_features == len(SHAPES)


def test_reference_point_reads_x_along_the_width_and_cell_centres_exactly():
    attn = ReferencePointAttention(EMBED, len(SHAPES))
    maps = [torch.zeros(1, EMBED, h, w) for h, w in SHAPES]
    maps[0][0, :, 3, 7] = 1.0  # row (y) 3, column (x) 7 of the 12 x 10 level
    h, w = SHAPES[0]
    ref = torch.tensor([[[(7 + 0.5) / w, (3 + 0.5) / h], [(3 + 0.5) / w, (7 + 0.5) / h]]])
    weights = torch.ones(1, 2, len(SHAPES))
    read = _hand_read(maps, ref, weights)
    assert torch.equal(read[0, 0], torch.ones(EMBED)) and torch.equal(read[0, 1], torch.zeros(EMBED))
    with torch.no_grad():
        attn.output_proj.weight.copy_(torch.eye(EMBED))
        attn.output_proj.bias.zero_()
        attn.attention_weights.weight.zero_()  # sigmoid(0) = 0.5 on every level
        attn.attention_weights.bias.zero_()
        got = attn(torch.randn(1, 2, EMBED), ref, maps)
    torch.testing.assert_close(got, 0.5 * read)


def test_decoder_layer_with_the_reference_point_attention_equals_its_hand_computed_steps():
    """Self-attention and its norm as built; then norm(query + output_proj(weighted read) +
    pos_encoder(inverse_sigmoid(reference))), then the FFN and its norm (eval: no dropout)."""
    torch.manual_seed(0)
    layer = DecoderLayer(EMBED, 2, len(SHAPES), 1, 16, dropout=0.1, attention_dropout=0.0,
                         cross_attention=CrossAttention.REFERENCE_POINT).eval()
    torch.nn.init.normal_(layer.cross_attn.attention_weights.weight, std=0.5)
    maps = _maps(seed=1)
    query, query_pos = torch.randn(2, 5, EMBED), torch.randn(2, 5, EMBED)
    reference = torch.rand(2, 5, 3)
    with torch.no_grad():
        got = layer(query, query_pos, reference, maps)
        q = query + query_pos
        x = layer.norms[0](query + layer.self_attn(q, q, query, need_weights=False)[0])
        q = x + query_pos  # the level weights come from query + position, as the official module's
        attn = layer.cross_attn
        weights = torch.sigmoid(attn.attention_weights(q))
        cross = attn.output_proj(_hand_read(maps, reference[..., :2], weights))
        x = layer.norms[1](x + cross + layer.ref_embed(inverse_sigmoid(reference)))
        want = layer.norms[2](x + layer.ffn(x))
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


def test_the_head_builds_the_kind_its_config_names_and_inits_like_the_official_model():
    base = preset("tiny", head=HeadKind.TRANS).trans_head
    paper = dataclasses.replace(base, cross_attention=CrossAttention.REFERENCE_POINT, num_points=1)
    msda = dataclasses.replace(base, cross_attention=CrossAttention.DEFORMABLE)
    point_range = preset("tiny").input.point_range
    torch.manual_seed(0)
    head = TransHead(paper, point_range)
    for layer in head.layers:
        attn = layer.cross_attn
        assert isinstance(attn, ReferencePointAttention) and attn.num_levels == paper.fpn_levels
        # The official transformer's init leaves this attention's weight map Xavier (it re-inits only
        # Deformable DETR attentions), its bias zero.
        assert float(attn.attention_weights.weight.detach().abs().sum()) > 0 and not attn.attention_weights.bias.any()
        assert not attn.output_proj.bias.any()
    assert all(isinstance(la.cross_attn, MultiScaleDeformableAttention) for la in TransHead(msda, point_range).layers)
    # Fewer parameters than the deformable head: no value projection, no offsets.
    n = lambda h: sum(p.numel() for p in h.parameters())  # noqa: E731
    assert n(head) < n(TransHead(msda, point_range))


@pytest.mark.parametrize("mode", [FusionMode.FULL, FusionMode.QUERY])
def test_a_tiny_detector_with_the_reference_point_attention_trains_every_parameter(mode):
    from test_model_detector import make_frame

    from lirafusion.model.inputs import frames_to_batch

    torch.manual_seed(0)
    cfg = preset("tiny", fusion=mode, head=HeadKind.TRANS)
    cfg = cfg.replace(trans_head=dataclasses.replace(cfg.trans_head, cross_attention=CrossAttention.REFERENCE_POINT,
                                                     num_points=1))
    model = build_detector(cfg).train()
    batch = frames_to_batch([make_frame(0)], cfg.input, with_targets=True)
    losses = model(batch)
    assert all(torch.isfinite(v) for v in losses.values())
    losses["total"].backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing, missing
    assert all(float(la.cross_attn.attention_weights.weight.grad.abs().sum()) > 0 for la in model.head.layers)


def test_the_paper_presets_use_the_papers_attention_and_old_configs_load_as_trained():
    for mode in FusionMode:
        t = preset("nuscenes", fusion=mode, head=HeadKind.TRANS).trans_head
        assert (t.cross_attention, t.num_points) == (CrossAttention.REFERENCE_POINT, 1), mode
    # lite too, by measurement (docs/design.md §1 "Neck and heads"); tiny keeps the deformable kind.
    assert preset("lite", head=HeadKind.TRANS).trans_head.cross_attention is CrossAttention.REFERENCE_POINT
    assert preset("tiny", head=HeadKind.TRANS).trans_head.cross_attention is CrossAttention.DEFORMABLE
    cfg = preset("tiny", head=HeadKind.TRANS)
    d = json.loads(json.dumps(cfg.to_dict()))
    assert DetectorConfig.from_dict(d) == cfg  # the field round-trips
    # Saved before the field existed: the deformable attention those TransHeads were built with.
    del d["trans_head"]["cross_attention"]
    assert DetectorConfig.from_dict(d).trans_head.cross_attention is CrossAttention.DEFORMABLE
    # The committed TransHead probe (trained with the deformable attention, 4 points, before the field).
    saved = json.loads((ASSETS / "schedule_probe" / "trans_lo_step_3ep" / "train_config.json").read_text())["detector"]
    assert "cross_attention" not in saved["trans_head"]
    t = DetectorConfig.from_dict(saved).trans_head
    assert (t.cross_attention, t.num_points) == (CrossAttention.DEFORMABLE, 4)


def test_cross_attention_values_are_checked():
    good = json.loads(json.dumps(preset("tiny", head=HeadKind.TRANS).to_dict()))
    d = json.loads(json.dumps(good))
    d["trans_head"].update(cross_attention="reference_point", num_points=4)
    with pytest.raises(ConfigError, match="config.trans_head.*num_points.*reference_point"):
        DetectorConfig.from_dict(d)
    d["trans_head"].update(cross_attention="bilinear", num_points=1)
    with pytest.raises(ValueError, match="cross_attention.*'bilinear'"):
        DetectorConfig.from_dict(d)
    with pytest.raises(ValueError, match="1 point per level"):
        DecoderLayer(EMBED, 2, len(SHAPES), 2, 16, 0.0, 0.0, cross_attention=CrossAttention.REFERENCE_POINT)
    attn = ReferencePointAttention(EMBED, len(SHAPES))
    with pytest.raises(ValueError, match="levels"):
        attn(torch.randn(1, 3, EMBED), torch.rand(1, 3, 2), _maps(1)[:2])
    with pytest.raises(ValueError, match="channels"):
        attn(torch.randn(1, 3, EMBED), torch.rand(1, 3, 2), [m[:, :4] for m in _maps(1)])


def test_bf16_autocast_reads_in_fp32_and_stays_close():
    torch.manual_seed(0)
    attn = ReferencePointAttention(EMBED, len(SHAPES))
    maps, query, ref = _maps(1), torch.randn(1, 5, EMBED), torch.rand(1, 5, 2)
    want = attn(query, ref, maps)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = attn(query, ref, [m.bfloat16() for m in maps])
    assert got.dtype == torch.bfloat16
    assert (got.float() - want).abs().max() < 0.05 * want.abs().max()
