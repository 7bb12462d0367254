"""FUTR3D-LR's radar branch: top-k neighbours, padding, frames without radar."""

from __future__ import annotations

import torch

from lirafusion.data.schema import RADAR
from lirafusion.model.radar_query_sampling import (
    ModalityFusion, QueryRadarSampler, RadarPointEncoder, nearest_radar,
)


def _radar(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    r = torch.randn((n, len(RADAR)), generator=g)
    r[:, :2] *= 20
    return r


def test_nearest_radar_equals_brute_force_and_pads() -> None:
    enc = RadarPointEncoder()
    radar = [_radar(30, 1), _radar(3, 2), _radar(0, 3)]
    _, xy, valid = enc(radar)
    ref = torch.randn((3, 5, 2)) * 20
    idx, ok = nearest_radar(ref, xy, valid, 4)
    for b, r in enumerate(radar):
        for q in range(5):
            d = ((r[:, :2] - ref[b, q]) ** 2).sum(1)
            want = torch.argsort(d)[:4]
            got = idx[b, q][ok[b, q]]
            assert len(got) == min(4, len(r))
            assert set(got.tolist()) == set(want.tolist())


def test_sampler_output_and_no_radar_frames() -> None:
    torch.manual_seed(0)
    enc, sampler, fuse = RadarPointEncoder(), QueryRadarSampler(32), ModalityFusion(32)
    radar = [_radar(12, 4), _radar(0, 5)]
    feats, xy, valid = enc(radar)
    query = torch.randn((2, 6, 32), requires_grad=True)
    ref = torch.randn((2, 6, 2)) * 10
    out = sampler(query, ref, feats, xy, valid)
    assert out.shape == (2, 6, 64) and torch.isfinite(out).all()
    assert torch.count_nonzero(out[1]) == 0  # the frame without radar reads nothing
    fused = fuse(torch.randn((2, 6, 32)), out)
    fused.sum().backward()
    assert query.grad is not None and torch.isfinite(query.grad).all()
    assert enc.mlp[0].weight.grad is not None


def test_each_query_reads_its_own_neighbourhood() -> None:
    """A radar point moved next to one query changes that query's feature, not a far one's."""
    torch.manual_seed(1)
    enc, sampler = RadarPointEncoder().eval(), QueryRadarSampler(16, k=2).eval()
    r = torch.zeros((4, len(RADAR)))
    r[:, 0] = torch.tensor([0.0, 1.0, 40.0, 41.0])
    query = torch.randn((1, 2, 16))
    ref = torch.tensor([[[0.5, 0.0], [40.5, 0.0]]])
    base = sampler(query, ref, *enc([r]))
    r2 = r.clone()
    r2[0, 3] = 5.0  # rcs of the point near query 0
    moved = sampler(query, ref, *enc([r2]))
    assert not torch.allclose(base[0, 0], moved[0, 0])
    torch.testing.assert_close(base[0, 1], moved[0, 1])
