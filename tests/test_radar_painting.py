"""EZFusion-LR*'s radar point painting: every LiDAR point gets exactly its radar pillar's feature."""

from __future__ import annotations

import torch

from lirafusion.data.schema import LIDAR, RADAR
from lirafusion.model.radar_painting import EZFUSION_CHANNELS, EZFUSION_PILLAR_M, RadarPointPainter
from lirafusion.model.radar_stream import PillarFeatureNet
from lirafusion.model.voxelize import voxelize_batch

POINT_RANGE = (-12.0, -12.0, -5.0, 12.0, 12.0, 3.0)
PILLAR = (EZFUSION_PILLAR_M, EZFUSION_PILLAR_M, 8.0)


def _painter() -> RadarPointPainter:
    torch.manual_seed(0)
    pfn = PillarFeatureNet(PILLAR, POINT_RANGE, (EZFUSION_CHANNELS, EZFUSION_CHANNELS))
    return RadarPointPainter(pfn, PILLAR, POINT_RANGE).eval()


def _radar(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    r = torch.zeros((n, len(RADAR)))
    r[:, :2] = torch.rand((n, 2), generator=g) * 20 - 10
    r[:, 2] = 1.0
    r[:, 3:] = torch.randn((n, len(RADAR) - 3), generator=g)
    return r


def _lidar(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    p = torch.zeros((n, len(LIDAR)))
    p[:, :2] = torch.rand((n, 2), generator=g) * 30 - 15  # some outside the range
    p[:, 2] = torch.rand(n, generator=g) * 2 - 1
    p[:, 3] = torch.rand(n, generator=g) * 100
    return p


@torch.no_grad()
def test_each_lidar_point_gets_the_feature_of_its_pillar() -> None:
    painter = _painter()
    radar = [_radar(40, 1), _radar(25, 2)]
    lidar = [_lidar(3000, 3), _lidar(2000, 4)]
    pillars = voxelize_batch(radar, PILLAR, POINT_RANGE, 64, 10_000)
    feats = painter.pfn(pillars.points, pillars.num_points, pillars.coords)
    canvas = painter.canvas(pillars, 2, lidar[0])
    painted = painter.paint(lidar, canvas)
    for b, (pts, out) in enumerate(zip(lidar, painted)):
        assert out.shape == (len(pts), len(LIDAR) + EZFUSION_CHANNELS)
        torch.testing.assert_close(out[:, : len(LIDAR)], pts)
        # The pillar each point falls in, looked up by coordinates, not through the canvas.
        ix = torch.floor((pts[:, 0] - POINT_RANGE[0]) / EZFUSION_PILLAR_M).long()
        iy = torch.floor((pts[:, 1] - POINT_RANGE[1]) / EZFUSION_PILLAR_M).long()
        table = {(int(c[2]), int(c[3])): feats[k] for k, c in enumerate(pillars.coords) if int(c[0]) == b}
        n_hit = 0
        for i in range(len(pts)):
            want = table.get((int(iy[i]), int(ix[i])))
            if want is None:
                assert torch.count_nonzero(out[i, len(LIDAR):]) == 0
            else:
                torch.testing.assert_close(out[i, len(LIDAR):], want)
                n_hit += 1
        assert n_hit > 10  # enough points fell into radar pillars for the check to mean something


def test_no_radar_paints_zeros_and_keeps_the_pillar_net_in_the_graph() -> None:
    painter = _painter().train()
    lidar = [_lidar(500, 5)]
    canvas = painter.canvas(None, 1, lidar[0])
    painted = painter.paint(lidar, canvas)
    assert torch.count_nonzero(painted[0][:, len(LIDAR):]) == 0
    painted[0].sum().backward()
    assert all(p.grad is not None for p in painter.pfn.parameters())
