"""Deformable cross-attention: the grid_sample path equals a per-query loop of bilinear sampling, forward and
backward, over several levels, heads and points, with sampling locations inside and outside the maps."""

from __future__ import annotations

import pytest
import torch

from lirafusion.model.deformable_attention import (
    MultiScaleDeformableAttention,
    deformable_sample,
    deformable_sample_naive,
)

pytestmark = pytest.mark.usefixtures("one_thread")

SHAPES = [(7, 9), (4, 5), (2, 3)]  # non-square, odd sizes: x / y or H / W mixed up would show


def _inputs(b: int, q: int, heads: int, d: int, points: int, spread: float, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    values = [torch.randn(b, heads, d, h, w, generator=g, dtype=torch.float64) for h, w in SHAPES]
    # Locations from -spread to 1 + spread: some points fully outside, some straddling the border.
    loc = (torch.rand(b, q, heads, len(SHAPES), points, 2, generator=g, dtype=torch.float64) * (1 + 2 * spread) - spread)
    weights = torch.rand(b, q, heads, len(SHAPES), points, generator=g, dtype=torch.float64)
    return values, loc, weights


@pytest.mark.parametrize("heads,points", [(1, 1), (2, 3), (4, 2)])
def test_grid_sample_path_equals_the_naive_loop(heads, points):
    values, loc, weights = _inputs(2, 5, heads, 3, points, spread=0.3)
    fast = deformable_sample(values, loc, weights)
    naive = deformable_sample_naive(values, loc, weights)
    assert fast.shape == (2, 5, heads * 3)
    torch.testing.assert_close(fast.double(), naive.double(), rtol=1e-5, atol=1e-5)


def test_gradients_equal_the_naive_loop():
    values, loc, weights = _inputs(1, 4, 2, 3, 2, spread=0.2, seed=1)
    # fp32 on both sides (deformable_sample samples in fp32); gradients w.r.t. values, locations, weights.
    leaves = [[v.float().requires_grad_() for v in values], loc.float().requires_grad_(), weights.float().requires_grad_()]
    twins = [[v.detach().clone().requires_grad_() for v in leaves[0]], leaves[1].detach().clone().requires_grad_(),
             leaves[2].detach().clone().requires_grad_()]
    upstream = torch.randn(1, 4, 6)
    (deformable_sample(*leaves) * upstream).sum().backward()
    (deformable_sample_naive(*twins) * upstream).sum().backward()
    for a, b in zip(leaves[0] + leaves[1:], twins[0] + twins[1:]):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-4, atol=1e-5)
    assert float(leaves[1].grad.abs().sum()) > 0  # the locations do learn


def test_points_outside_every_map_read_zero_and_the_border_is_half_a_cell():
    values = [torch.ones(1, 1, 1, h, w) for h, w in SHAPES]
    weights = torch.ones(1, 3, 1, 3, 1)
    loc = torch.tensor([[-0.6, 0.5], [1.7, 1.7], [0.5, 0.5]]).view(1, 3, 1, 1, 1, 2).expand(1, 3, 1, 3, 1, 2).contiguous()
    out = deformable_sample(values, loc, weights)
    assert out[0, :2].abs().max() == 0  # outside: zeros padding
    assert float(out[0, 2, 0]) == pytest.approx(3.0)  # inside: 1 per level
    # On the left edge (x = 0) half of the bilinear footprint lies outside the map: 0.5 per level.
    edge = torch.tensor([0.0, 0.5]).view(1, 1, 1, 1, 1, 2).expand(1, 1, 1, 3, 1, 2).contiguous()
    assert float(deformable_sample(values, edge, torch.ones(1, 1, 1, 3, 1))[0, 0, 0]) == pytest.approx(1.5)
    assert torch.allclose(deformable_sample_naive(values, edge, torch.ones(1, 1, 1, 3, 1)), torch.tensor(1.5))


def test_module_equals_its_parts_with_the_naive_sampler_and_inits_like_deformable_detr():
    torch.manual_seed(0)
    embed, heads, points = 16, 4, 3
    attn = MultiScaleDeformableAttention(embed, heads, len(SHAPES), points).double()
    # Non-trivial offsets and weights (the init has zero weights: every query samples the same ring).
    for lin in (attn.sampling_offsets, attn.attention_weights):
        torch.nn.init.normal_(lin.weight, std=0.5)
    maps = [torch.randn(2, embed, h, w, dtype=torch.float64) for h, w in SHAPES]
    query = torch.randn(2, 6, embed, dtype=torch.float64, requires_grad=True)
    ref = torch.rand(2, 6, 2, dtype=torch.float64)
    out = attn(query, ref, maps)
    loc, w = attn.locations_and_weights(query, ref, SHAPES)
    ref_out = attn.output_proj(deformable_sample_naive(attn.project_values(maps), loc, w).double())
    torch.testing.assert_close(out, ref_out, rtol=1e-5, atol=1e-5)
    assert torch.allclose(w.sum((-1, -2)), torch.ones(2, 6, heads, dtype=torch.float32))  # softmax over levels x points
    out.sum().backward()
    assert torch.isfinite(query.grad).all() and float(attn.sampling_offsets.weight.grad.abs().sum()) > 0
    # Offsets in cells of each level: a unit offset moves 1 / W in x on every level.
    fresh = MultiScaleDeformableAttention(embed, heads, len(SHAPES), points)
    loc0, w0 = fresh.locations_and_weights(torch.zeros(1, 1, embed), torch.full((1, 1, 2), 0.5), SHAPES)
    for lvl, (h, wd) in enumerate(SHAPES):
        # Head 0 looks along +x, point p at p + 1 cells.
        torch.testing.assert_close(loc0[0, 0, 0, lvl, :, 0] - 0.5, torch.arange(1, points + 1) / wd)
    assert torch.allclose(w0, torch.full_like(w0, 1 / (len(SHAPES) * points)))


def test_bf16_autocast_runs_and_stays_close():
    torch.manual_seed(0)
    attn = MultiScaleDeformableAttention(32, 4, len(SHAPES), 2)
    maps = [torch.randn(1, 32, h, w) for h, w in SHAPES]
    query, ref = torch.randn(1, 5, 32), torch.rand(1, 5, 2)
    ref_out = attn(query, ref, maps)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = attn(query, ref, maps)
    assert out.dtype == torch.bfloat16
    assert (out.float() - ref_out).abs().max() < 0.05 * ref_out.abs().max()
    with pytest.raises(ValueError, match="levels"):
        attn(query, ref, maps[:2])
