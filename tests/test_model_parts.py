"""The detector's parts on hand-made inputs: voxel encoders, pillars, gates, SECOND/FPN, CenterHead maths."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lirafusion.config import FusionMode, GateMode, preset
from lirafusion.data.schema import LIDAR, RADAR, stack_fused
from lirafusion.model.backbone2d import Second2D
from lirafusion.model.center_head import (
    CODE_SIZE,
    BevGrid,
    CenterHead,
    circle_nms,
    draw_gaussians,
    gaussian_focal_loss,
    gaussian_radius,
)
from lirafusion.model.gated_fusion import GatedFusion
from lirafusion.model.inputs import GtBoxes, stack_fused_tensors
from lirafusion.model.neck import SecondFPN
from lirafusion.model.radar_stream import PillarFeatureNet, scatter_to_bev
from lirafusion.model.voxel_encoders import JointVoxelEncoder, MeanVoxelEncoder
from lirafusion.model.voxelize import voxelize


def _lidar(rows):
    return torch.tensor(rows, dtype=torch.float32).reshape(-1, len(LIDAR))


def _radar(rows):
    return torch.tensor(rows, dtype=torch.float32).reshape(-1, len(RADAR))


# --- inputs ------------------------------------------------------------------------------------


def test_stack_fused_tensors_matches_schema_stack_fused():
    rng = np.random.default_rng(0)
    lidar = rng.normal(size=(7, len(LIDAR))).astype(np.float32)
    radar = rng.normal(size=(3, len(RADAR))).astype(np.float32)
    want = stack_fused(lidar, radar)
    got = stack_fused_tensors(torch.from_numpy(lidar), torch.from_numpy(radar)).numpy()
    np.testing.assert_array_equal(got, want)


# --- voxel encoders ----------------------------------------------------------------------------

# One 1 m voxel grid over [0, 4)^2 x [0, 1): voxel (0,0) holds LiDAR and radar, voxel (1,0) LiDAR
# only, voxel (2,0) radar only.
VOX = (1.0, 1.0, 1.0)
RANGE = (0.0, 0.0, 0.0, 4.0, 4.0, 1.0)


def _handmade_fused():
    lidar = _lidar([
        [0.2, 0.2, 0.5, 10.0, 0.0],
        [0.6, 0.4, 0.3, 30.0, 0.1],
        [1.5, 0.5, 0.5, 50.0, 0.2],
    ])
    radar = _radar([
        [0.4, 0.6, 0.5, 5.0, 1.0, -1.0, 0.05],
        [0.8, 0.8, 0.5, 7.0, 3.0, 1.0, 0.15],
        [2.5, 0.5, 0.5, -2.0, 0.5, 0.5, 0.0],
    ])
    return lidar, radar, stack_fused_tensors(lidar, radar)


def _voxel_of(vox, x, y):
    sel = (vox.coords[:, 3] == x) & (vox.coords[:, 2] == y)
    assert int(sel.sum()) == 1
    return int(torch.nonzero(sel)[0, 0])


def test_joint_voxel_encoder_means_over_the_right_points():
    lidar, radar, fused = _handmade_fused()
    vox = voxelize(fused, VOX, RANGE, max_points_per_voxel=8, max_voxels=10)
    enc = JointVoxelEncoder()
    with torch.no_grad():
        enc.radar_proj.weight.copy_(torch.eye(4))  # identity: the 4 radar outputs are the radar means
        out = enc(vox.points, vox.num_points)
    assert out.shape == (3, 9)
    both, lidar_only, radar_only = _voxel_of(vox, 0, 0), _voxel_of(vox, 1, 0), _voxel_of(vox, 2, 0)
    xyz_all = torch.cat([lidar[:2, :3], radar[:2, :3]])
    torch.testing.assert_close(out[both, :3], xyz_all.mean(0))
    torch.testing.assert_close(out[both, 3:5], lidar[:2, 3:5].mean(0))  # intensity, dt over LiDAR only
    torch.testing.assert_close(out[both, 5:], radar[:2, 3:7].mean(0))  # rcs vx vy dt over radar only
    torch.testing.assert_close(out[lidar_only, :5], lidar[2])
    assert torch.all(out[lidar_only, 5:] == 0)  # radar-free voxel: zeros in the radar channels
    torch.testing.assert_close(out[radar_only, :3], radar[2, :3])
    assert torch.all(out[radar_only, 3:5] == 0)


def test_joint_voxel_encoder_radar_projection_is_linear_4_to_4_without_bias():
    enc = JointVoxelEncoder()
    assert enc.radar_proj.in_features == 4 and enc.radar_proj.out_features == 4 and enc.radar_proj.bias is None
    lidar, radar, fused = _handmade_fused()
    vox = voxelize(fused, VOX, RANGE, 8, 10)
    w = torch.randn(4, 4)
    with torch.no_grad():
        enc.radar_proj.weight.copy_(w)
        out = enc(vox.points, vox.num_points)
    both = _voxel_of(vox, 0, 0)
    torch.testing.assert_close(out[both, 5:], w @ radar[:2, 3:7].mean(0))
    assert torch.all(out[_voxel_of(vox, 1, 0), 5:] == 0)


def test_joint_voxel_encoder_ignores_zero_padding_despite_lidar_flag_zero():
    # A voxel with one LiDAR point in an 8-slot voxel: 7 padding rows look like LiDAR points
    # (sensor_flag 0); the mean must still be that point's values, not an eighth of them.
    lidar = _lidar([[0.5, 0.5, 0.5, 80.0, 0.4]])
    vox = voxelize(stack_fused_tensors(lidar, _radar([])), VOX, RANGE, 8, 10)
    out = JointVoxelEncoder()(vox.points, vox.num_points)
    torch.testing.assert_close(out[0, :5], lidar[0])


def test_mean_voxel_encoder_is_the_plain_five_feature_mean():
    lidar, _, _ = _handmade_fused()
    vox = voxelize(lidar, VOX, RANGE, 8, 10)
    out = MeanVoxelEncoder()(vox.points, vox.num_points)
    assert out.shape == (2, 5)
    torch.testing.assert_close(out[_voxel_of(vox, 0, 0)], lidar[:2].mean(0))
    torch.testing.assert_close(out[_voxel_of(vox, 1, 0)], lidar[2])


# --- radar pillars -----------------------------------------------------------------------------


def test_pillar_feature_net_inputs_and_max_pool():
    pillar = (1.0, 1.0, 1.0)
    pfn = PillarFeatureNet(pillar, RANGE, feat_channels=(4, 3))
    assert pfn.linear1.in_features == 13 and pfn.linear1.bias is None
    _, radar, _ = _handmade_fused()
    vox = voxelize(radar, pillar, RANGE, 4, 10)
    seen = {}
    pfn.linear1.register_forward_hook(lambda m, i, o: seen.update(inp=i[0].detach()))
    pfn.eval()
    out = pfn(vox.points, vox.num_points, vox.coords)
    assert out.shape == (2, 3)
    feats = seen["inp"]  # (3 real points, 13): 7 raw + offsets to pillar mean + offsets to pillar centre
    assert feats.shape == (3, 13)
    two = _voxel_of(vox, 0, 0)
    rows = torch.nonzero(torch.arange(4)[None] < vox.num_points[:, None])
    mine = feats[rows[:, 0] == two]
    torch.testing.assert_close(mine[:, :7], radar[:2])
    torch.testing.assert_close(mine[:, 7:10], radar[:2, :3] - radar[:2, :3].mean(0))
    torch.testing.assert_close(mine[:, 10:13], radar[:2, :3] - torch.tensor([0.5, 0.5, 0.5]))
    assert torch.all(out >= 0)  # max-pooled post-ReLU features


def test_pillar_feature_net_trains_on_one_point_and_on_none():
    pfn = PillarFeatureNet((1.0, 1.0, 1.0), RANGE, feat_channels=(4, 4)).train()
    vox = voxelize(_radar([[0.5, 0.5, 0.5, 1, 0, 0, 0]]), (1.0, 1.0, 1.0), RANGE, 4, 10)
    out = pfn(vox.points, vox.num_points, vox.coords)
    out.sum().backward()
    assert out.shape == (1, 4) and torch.isfinite(out).all()
    empty = pfn(vox.points[:0], vox.num_points[:0], vox.coords[:0])
    assert empty.shape == (0, 4)


def test_scatter_to_bev_places_features_at_their_cells():
    feats = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    coords = torch.tensor([[0, 0, 1, 2], [1, 0, 3, 0]])
    bev = scatter_to_bev(feats, coords, batch_size=2, height=4, width=5)
    assert bev.shape == (2, 2, 4, 5)
    assert bev[0, :, 1, 2].tolist() == [1.0, 2.0] and bev[1, :, 3, 0].tolist() == [3.0, 4.0]
    assert float(bev.abs().sum()) == 10.0


# --- gated fusion ------------------------------------------------------------------------------


@pytest.mark.parametrize("gate", list(GateMode))
def test_gate_shapes_and_fused_output(gate):
    torch.manual_seed(0)
    fusion = GatedFusion((6, 10), (6, 10), gate)
    lidar = [torch.randn(2, 6, 8, 8), torch.randn(2, 10, 4, 4)]
    radar = [torch.randn(2, 6, 8, 8), torch.randn(2, 10, 4, 4)]
    fused, gates = fusion(lidar, radar)
    for s, (l, r) in enumerate(zip(lidar, radar)):
        c = l.shape[1]
        want_c = c if gate is GateMode.CHANNEL_SPECIFIC else 1
        assert gates.lidar[s].shape == (2, want_c, *l.shape[-2:])
        assert gates.radar[s].shape == (2, want_c, *l.shape[-2:])
        assert ((gates.lidar[s] > 0) & (gates.lidar[s] < 1)).all()
        x = torch.cat([l, r], 1)
        g_l = torch.sigmoid(fusion.scales[s].lidar_gate(x))
        g_r = torch.sigmoid(fusion.scales[s].radar_gate(x))
        torch.testing.assert_close(gates.lidar[s], g_l)
        torch.testing.assert_close(fused[s], torch.cat([l * g_l, r * g_r], 1))  # out = cat(L g_L, R g_R)
        assert fused[s].shape == (2, 2 * c, *l.shape[-2:])
    assert fusion.out_channels == (12, 20)


def test_gated_fusion_refuses_misaligned_maps():
    fusion = GatedFusion((4,), (4,), GateMode.CHANNEL_SPECIFIC)
    with pytest.raises(ValueError, match="not aligned"):
        fusion([torch.zeros(1, 4, 8, 8)], [torch.zeros(1, 4, 4, 4)])


# --- SECOND and SECONDFPN ----------------------------------------------------------------------


def test_second_and_fpn_shapes():
    second = Second2D(12, (8, 16), (2, 2), (1, 2))
    outs = second(torch.randn(1, 12, 32, 32))
    assert [tuple(o.shape) for o in outs] == [(1, 8, 32, 32), (1, 16, 16, 16)]
    # First conv of each block + layer_nums more: 3 convs per block.
    assert sum(isinstance(m, torch.nn.Conv2d) for m in second.modules()) == 6
    neck = SecondFPN((8, 16), (10, 10), (1, 2))
    assert tuple(neck(outs).shape) == (1, 20, 32, 32)
    radar = Second2D(4, (8, 16), (1, 1), (4, 2))
    assert [tuple(o.shape[-2:]) for o in radar(torch.randn(1, 4, 128, 128))] == [(32, 32), (16, 16)]


# --- CenterHead maths --------------------------------------------------------------------------


def _radius_reference(h, w, o):
    # CornerNet's three cases exactly as CenterPoint writes them (root / 2, not / 2a).
    r1 = (h + w + math.sqrt((h + w) ** 2 - 4 * w * h * (1 - o) / (1 + o))) / 2
    r2 = (2 * (h + w) + math.sqrt((2 * (h + w)) ** 2 - 16 * (1 - o) * w * h)) / 2
    a3, b3, c3 = 4 * o, -2 * o * (h + w), (o - 1) * w * h
    r3 = (b3 + math.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return min(r1, r2, r3)


def test_gaussian_radius_matches_the_scalar_rule():
    sizes = [(2.8, 1.2), (0.5, 0.5), (8.0, 3.0), (1.0, 20.0)]
    got = gaussian_radius(torch.tensor([s[0] for s in sizes]), torch.tensor([s[1] for s in sizes]), 0.1)
    want = [_radius_reference(h, w, 0.1) for h, w in sizes]
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-5)


def test_draw_gaussians_matches_a_per_object_reference_and_clips_at_the_border():
    heat = torch.zeros(2, 10, 12)
    cls, cx, cy, r = torch.tensor([0, 0, 1]), torch.tensor([3, 4, 0]), torch.tensor([4, 5, 9]), torch.tensor([2, 3, 2])
    draw_gaussians(heat, cls, cx, cy, r)
    want = torch.zeros(2, 10, 12)
    for k in range(3):
        rk = int(r[k])
        sigma = (2 * rk + 1) / 6
        for dy in range(-rk, rk + 1):
            for dx in range(-rk, rk + 1):
                x, y = int(cx[k]) + dx, int(cy[k]) + dy
                if 0 <= x < 12 and 0 <= y < 10:
                    want[cls[k], y, x] = max(float(want[cls[k], y, x]), math.exp(-(dx * dx + dy * dy) / (2 * sigma**2)))
    torch.testing.assert_close(heat, want)
    assert heat[0, 4, 3] == 1 and heat[1, 9, 0] == 1


def test_gaussian_focal_loss_values():
    target = torch.tensor([1.0, 0.5, 0.0])
    pred = torch.tensor([0.8, 0.3, 0.1])
    want = -math.log(0.8) * 0.2**2 - math.log(0.7) * 0.3**2 * 0.5**4 - math.log(0.9) * 0.1**2
    assert float(gaussian_focal_loss(pred, target)) == pytest.approx(want, rel=1e-5)


@pytest.mark.parametrize("seed,spread", [(1, 10.0), (2, 4.0), (3, 2.0), (4, 20.0)])
def test_circle_nms_matches_greedy_reference(seed, spread):
    rng = np.random.default_rng(seed)
    centers = torch.from_numpy(rng.uniform(0, spread, (60, 2)))
    scores = torch.from_numpy(rng.uniform(0, 1, 60))
    keep = circle_nms(centers, scores, min_dist_sq=4.0, max_keep=1000).tolist()
    order = np.argsort(-scores.numpy())
    want, dead = [], set()
    for i in order:
        if i in dead:
            continue
        want.append(int(i))
        for j in order:
            if ((centers[i] - centers[j]) ** 2).sum() <= 4.0:
                dead.add(int(j))
    assert keep == want
    assert circle_nms(centers, scores, 4.0, max_keep=3).tolist() == want[:3]
    assert circle_nms(centers[:0], scores[:0], 4.0, 10).numel() == 0


def _head(tasks=(("car",), ("truck", "construction_vehicle"), ("pedestrian",))):
    cfg = preset("tiny").head
    from dataclasses import replace

    cfg = replace(cfg, tasks=tasks, nms_min_radius=(4.0,) * len(tasks))
    return CenterHead(8, cfg, BevGrid(-12.8, -12.8, 1.6, 1.6))


def test_center_head_targets_then_decode_recovers_the_boxes():
    """Predictions built from the training targets (logit peaks, exact codes) decode to the GT boxes."""
    head = _head()
    gt = GtBoxes(
        torch.tensor([
            [3.3, -2.1, -0.8, 4.5, 1.9, 1.6, 0.7, 2.0, -1.0],  # car
            [-7.0, 6.0, -0.2, 8.0, 2.6, 3.2, -2.5, float("nan"), float("nan")],  # truck, velocity unknown
            [0.9, 9.5, -1.0, 0.7, 0.6, 1.8, 3.0, 0.4, 0.1],  # pedestrian
            [-5.0, -5.0, -1.0, 0.7, 0.6, 1.8, 0.0, 0.0, 0.0],  # pedestrian
            [50.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0, 0.0, 0.0],  # car outside the map: no target
        ]),
        torch.tensor([0, 1, 8, 8, 0]),
    )
    h = w = 16
    targets = head.targets([gt], h, w, torch.device("cpu"))
    assert [float(t.num_objects) for t in targets] == [1.0, 1.0, 2.0]
    assert [int(t.heatmap.eq(1).sum()) for t in targets] == [1, 1, 2]
    # NaN velocity: a target of 0 at the normal weight (the official loader's; docs/design.md §1 "Recipes").
    torch.testing.assert_close(targets[1].weight[0, 0], head.code_weights)
    assert (targets[1].box[0, 0, -2:] == 0).all()
    assert torch.isfinite(targets[1].box).all()

    preds = []
    for t in targets:
        heat = torch.full((1, t.heatmap.shape[1], h, w), -10.0)
        heat[t.heatmap == 1] = 10.0
        code = torch.zeros(1, CODE_SIZE, h * w)
        n = int(t.num_objects)
        code[0, :, t.index[0, :n]] = t.box[0, :n].T
        code = code.view(1, CODE_SIZE, h, w)
        preds.append({"heatmap": heat, "reg": code[:, 0:2], "height": code[:, 2:3], "dim": code[:, 3:6],
                      "rot": code[:, 6:8], "vel": code[:, 8:10]})
    dec = head.decode(preds)[0]
    assert len(dec.scores) == 4
    got = dec.boxes[torch.argsort(dec.boxes[:, 0])]
    want = gt.boxes[:4][torch.argsort(gt.boxes[:4, 0])]
    want[:, 6] = torch.atan2(torch.sin(want[:, 6]), torch.cos(want[:, 6]))
    want = torch.nan_to_num(want, nan=0.0)
    torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-4)
    assert sorted(dec.labels.tolist()) == [0, 1, 8, 8]


def test_center_head_loss_names_and_box_loss_only_for_tasks_with_objects():
    head = _head()
    gt = GtBoxes(torch.tensor([[3.3, -2.1, -0.8, 4.5, 1.9, 1.6, 0.7, 2.0, -1.0]]), torch.tensor([0]))
    preds = head(torch.randn(1, 8, 16, 16))
    losses = {k: v.detach() for k, v in head.loss(preds, [gt]).items()}
    assert set(losses) == {f"task{i}.{k}" for i in range(3) for k in ("heatmap", "bbox")} | {"total"}
    assert float(losses["task0.bbox"]) > 0 and float(losses["task1.bbox"]) == 0.0
    torch.testing.assert_close(losses["total"], sum(v for k, v in losses.items() if k != "total"))


# --- config ------------------------------------------------------------------------------------


def test_presets_round_trip_through_json_and_reject_bad_names():
    import json

    from lirafusion.config import DetectorConfig

    for name in ("tiny", "lite", "nuscenes"):
        for mode in FusionMode:
            cfg = preset(name, fusion=mode, gate=GateMode.CHANNEL_CONSTANT, seven_classes=(mode is FusionMode.LO))
            assert DetectorConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ValueError, match="unknown preset"):
        preset("huge")
    with pytest.raises(ValueError, match="fusion is one of"):
        preset("tiny", fusion="late")
    bad = preset("tiny").to_dict()
    bad["lidar"]["voxel"]["voxel_size"] = [0.1, 0.1]
    with pytest.raises(ValueError, match="lidar.voxel.voxel_size"):
        DetectorConfig.from_dict(bad)


def test_seven_class_setting_drops_three_classes():
    cfg = preset("nuscenes", seven_classes=True)
    assert cfg.classes == ("car", "truck", "bus", "trailer", "motorcycle", "bicycle", "pedestrian")
    assert len(cfg.head.tasks) == 5
    assert cfg.head.nms_min_radius == (4.0, 12.0, 10.0, 0.85, 0.175)


def test_grouped_heads_equal_separate_conv_stacks():
    """The grouped implementation computes each head exactly as its own conv-BN-ReLU-conv stack."""
    from torch.nn import functional as F

    from lirafusion.model.center_head import GroupedSeparateHeads

    torch.manual_seed(0)
    outputs = [("heatmap", 2), ("reg", 2), ("height", 1), ("dim", 3)]
    heads = GroupedSeparateHeads(6, outputs, head_channels=4, num_convs=3, heatmap_bias=-2.19).eval()
    for m in heads.modules():  # non-trivial BN statistics
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-1, 1)
            m.running_var.uniform_(0.5, 2)
            m.weight.data.uniform_(0.5, 1.5)
    x = torch.randn(2, 6, 9, 7)
    got = heads(x)
    conv1, bn1, _, conv2, bn2, _ = heads.hidden
    for k, ((name, n), y) in enumerate(zip(outputs, got)):
        sl = slice(4 * k, 4 * (k + 1))

        def bn(t, b):
            return F.batch_norm(t, b.running_mean[sl], b.running_var[sl], b.weight[sl], b.bias[sl], False, 0.0, b.eps)

        h = F.relu(bn(F.conv2d(x, conv1.weight[sl], padding=1), bn1))
        h = F.relu(bn(F.conv2d(h, conv2.weight[sl], padding=1), bn2))
        fw = heads.final.weight[k * heads.max_out:k * heads.max_out + n]
        fb = heads.final.bias[k * heads.max_out:k * heads.max_out + n]
        torch.testing.assert_close(y, F.conv2d(h, fw, fb, padding=1), rtol=1e-5, atol=1e-5)
        assert y.shape == (2, n, 9, 7)
    assert torch.allclose(heads.final.bias[:2], torch.tensor(-2.19))  # heatmap prior


# --- deformable convolution and DCN heads (the nuscenes_center setting) ----------------------------


@pytest.mark.parametrize("stride,padding,dilation,groups,deform_groups",
                         [(1, 1, 1, 1, 1), (1, 1, 1, 4, 1), (2, 1, 1, 2, 2), (1, 2, 2, 4, 4), (2, 0, 1, 1, 1)])
def test_deform_conv_with_zero_offsets_is_a_plain_conv(stride, padding, dilation, groups, deform_groups):
    from torch.nn import functional as F

    from lirafusion.model.center_head import deform_conv2d

    torch.manual_seed(0)
    x, w, b = torch.randn(2, 8, 9, 11), torch.randn(8, 8 // groups, 3, 3), torch.randn(8)
    ref = F.conv2d(x, w, b, stride=stride, padding=padding, dilation=dilation, groups=groups)
    offset = torch.zeros(2, 2 * deform_groups * 9, *ref.shape[2:])
    got = deform_conv2d(x, offset, w, b, stride=stride, padding=padding, dilation=dilation)
    torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-4)
    # Modulation: a constant mask scales every sample.
    half = deform_conv2d(x, offset, w, None, stride, padding, dilation, mask=torch.full((2, deform_groups * 9, *ref.shape[2:]), 0.5))
    torch.testing.assert_close(half, 0.5 * (ref - b[None, :, None, None]), rtol=1e-4, atol=1e-4)


def test_deform_conv_samples_bilinearly_at_the_displaced_taps():
    """Hand-computed samples: a 1x1 conv with a constant displacement is a shifted / interpolated copy
    of the input, zeros outside; per-tap offsets move only their tap."""
    from lirafusion.model.center_head import deform_conv2d

    x = torch.arange(20.0).reshape(1, 1, 4, 5) + 1.0
    pad = torch.zeros(1, 1, 6, 7)
    pad[..., 1:5, 1:6] = x  # x with one cell of zeros around it

    def shifted(dy, dx):
        off = torch.tensor([dy, dx]).reshape(1, 2, 1, 1).expand(1, 2, 4, 5)
        return deform_conv2d(x, off, torch.ones(1, 1, 1, 1))

    torch.testing.assert_close(shifted(0.0, 1.0), pad[..., 1:5, 2:7])  # x[i, j + 1]
    torch.testing.assert_close(shifted(-1.0, 0.0), pad[..., 0:4, 1:6])  # x[i - 1, j]
    torch.testing.assert_close(shifted(0.0, 0.25), 0.75 * x + 0.25 * pad[..., 1:5, 2:7])
    torch.testing.assert_close(shifted(0.5, -0.5), 0.25 * (x + pad[..., 2:6, 1:6] + pad[..., 1:5, 0:5] + pad[..., 2:6, 0:5]))
    assert shifted(0.0, 5.0).abs().max() == 0  # entirely outside: zeros
    # 3x3 kernel with only the centre tap non-zero (tap 4): displacing another tap changes nothing,
    # displacing the centre tap by +1 row reads x[i + 1, j].
    w = torch.zeros(1, 1, 3, 3)
    w[0, 0, 1, 1] = 1.0
    off = torch.zeros(1, 18, 4, 5)
    off[:, 0] = 0.7  # tap 0's dy
    torch.testing.assert_close(deform_conv2d(x, off, w, padding=1), x)
    off[:, 2 * 4] = 1.0  # tap 4's dy
    torch.testing.assert_close(deform_conv2d(x, off, w, padding=1), pad[..., 2:6, 1:6])


def test_deform_conv_gradients_match_finite_differences():
    from lirafusion.model.center_head import deform_conv2d

    torch.manual_seed(0)
    x = torch.randn(1, 4, 4, 5, dtype=torch.float64, requires_grad=True)
    w = torch.randn(4, 2, 3, 3, dtype=torch.float64, requires_grad=True)  # 2 conv groups
    # 2 deformable groups; fractional parts in [0.2, 0.8]: away from bilinear interpolation's kinks.
    frac = torch.rand(1, 36, 4, 5, dtype=torch.float64) * 0.6 + 0.2
    off = (frac + torch.randint(-1, 1, (1, 36, 4, 5))).requires_grad_()
    mask = torch.rand(1, 18, 4, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, o, k, m: deform_conv2d(a, o, k, padding=1, mask=m), (x, off, w, mask),
                                    fast_mode=True)


def test_dcn_head_input_computes_each_head_from_its_tasks_adapted_features():
    """DCNHeadInput = per task: DCN_cls -> heatmap first conv, DCN_reg -> each regression head's first conv."""
    from torch.nn import functional as F

    from lirafusion.model.center_head import DCNHeadInput, deform_conv2d

    torch.manual_seed(0)
    layer = DCNHeadInput(8, tasks=2, regression_heads=3, head_channels=4, dcn_groups=4).eval()
    for dcn in list(layer.adapt_cls) + list(layer.adapt_reg):  # non-zero offsets
        dcn.conv_offset.weight.data.normal_(0, 0.05)
    x = torch.randn(2, 8, 7, 9)
    got = layer(x)
    assert got.shape == (2, 2 * 4 * 4, 7, 9)

    def dcn(m, t):
        return deform_conv2d(t, m.conv_offset(t), m.weight, padding=1)

    for t in range(2):
        c, r = dcn(layer.adapt_cls[t], x), dcn(layer.adapt_reg[t], x)
        # Heads in order: both tasks' heatmap heads (4 channels each), then task 0's 3 regression heads, task 1's.
        ref_cls = F.conv2d(c, layer.cls_conv.weight[t * 4:(t + 1) * 4], padding=1)
        torch.testing.assert_close(got[:, t * 4:(t + 1) * 4], ref_cls, rtol=1e-4, atol=1e-4)
        for j in range(3):
            head = t * 3 + j
            wj = layer.reg_conv.weight[head * 4:(head + 1) * 4]
            torch.testing.assert_close(got[:, 8 + head * 4:8 + (head + 1) * 4], F.conv2d(r, wj, padding=1),
                                       rtol=1e-4, atol=1e-4)
    # Channels-last in, channels-last out (the head's later grouped convs are faster so).
    cl = layer(x.contiguous(memory_format=torch.channels_last))
    assert cl.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(cl, got, rtol=1e-4, atol=1e-4)


def test_center_head_with_dcn_heads_trains_and_keeps_its_outputs():
    from dataclasses import replace

    from lirafusion.model.center_head import DCNHeadInput

    torch.manual_seed(0)
    plain = _head()
    cfg = replace(plain.config, dcn_heads=True, dcn_groups=4)
    head = CenterHead(8, cfg, plain.grid)
    assert isinstance(head.heads.hidden[0], DCNHeadInput) and not isinstance(plain.heads.hidden[0], DCNHeadInput)
    preds = head(torch.randn(2, 8, 16, 16))
    assert [sorted(p) for p in preds] == [sorted(p) for p in plain(torch.randn(2, 8, 16, 16))]
    assert preds[1]["heatmap"].shape == (2, 2, 16, 16) and preds[0]["vel"].shape == (2, 2, 16, 16)
    gt = GtBoxes(torch.tensor([[3.3, -2.1, -0.8, 4.5, 1.9, 1.6, 0.7, 2.0, -1.0]]), torch.tensor([0]))
    head.loss(preds, [gt, gt])["total"].backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in head.parameters())
    # The offsets learn: zero-initialised, they get a gradient from the loss.
    assert float(head.heads.hidden[0].adapt_reg[0].conv_offset.weight.grad.abs().sum()) > 0
    assert torch.allclose(head.heads.final.bias[:1], torch.tensor(-2.19))  # heatmap prior kept
    with pytest.raises(ValueError, match="dcn_groups"):
        CenterHead(8, replace(cfg, dcn_groups=3), plain.grid)


def test_nuscenes_center_preset_carries_the_centerhead_setting():
    import json
    from dataclasses import replace

    from lirafusion.config import PRESET_NAMES, DetectorConfig

    assert PRESET_NAMES == ("tiny", "lite", "nuscenes", "nuscenes_center")
    for seven in (False, True):
        for mode in FusionMode:
            cfg = preset("nuscenes_center", mode, GateMode.CHANNEL_SPECIFIC, seven_classes=seven)
            assert DetectorConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    cfg = preset("nuscenes_center", seven_classes=True)
    assert cfg.input.point_range == (-54.0, -54.0, -5.0, 54.0, 54.0, 3.0)
    assert cfg.lidar.voxel.voxel_size == (0.075, 0.075, 0.2) and cfg.lidar.voxel.max_points_per_voxel == 10
    assert (cfg.lidar.voxel.max_voxels_train, cfg.lidar.voxel.max_voxels_test) == (90000, 120000)
    assert cfg.radar.pillar.voxel_size[:2] == (0.15, 0.15)
    assert cfg.head.dcn_heads and cfg.head.dcn_groups == 4 and cfg.head.top_k == 500
    assert cfg.head.nms_min_radius == (4.0, 12.0, 10.0, 0.85, 0.175) and cfg.head.post_max_size == 83
    assert cfg.classes == ("car", "truck", "bus", "trailer", "motorcycle", "bicycle", "pedestrian")
    # Everything else is the nuscenes preset's.
    ref = preset("nuscenes", seven_classes=True)
    assert replace(cfg.lidar, voxel=ref.lidar.voxel) == ref.lidar
    assert replace(cfg.radar, pillar=ref.radar.pillar) == ref.radar
    assert replace(cfg.head, dcn_heads=False) == ref.head
    assert cfg.neck == ref.neck and cfg.fusion == ref.fusion
    assert (cfg.input.lidar_sweeps, cfg.input.radar_sweeps) == (ref.input.lidar_sweeps, ref.input.radar_sweeps)


def test_configs_saved_before_the_dcn_switch_load_as_plain_heads():
    """Checkpoint JSON written before HeadConfig.dcn_heads existed (the zoo's) loads, with the switch off."""
    from lirafusion.config import DetectorConfig

    for name in ("tiny", "lite", "nuscenes"):
        cfg = preset(name)
        assert not cfg.head.dcn_heads
        old = cfg.to_dict()
        del old["head"]["dcn_heads"], old["head"]["dcn_groups"]
        assert DetectorConfig.from_dict(old) == cfg
    bad = preset("tiny").to_dict()
    bad["head"]["dcn_heads"] = 1
    with pytest.raises(ValueError, match="head.dcn_heads"):
        DetectorConfig.from_dict(bad)
    bad["head"]["dcn_heads"] = False
    del bad["head"]["top_k"]
    with pytest.raises(ValueError, match="missing \\['top_k'\\]"):
        DetectorConfig.from_dict(bad)
