"""The CenterHead's batched training and decoding paths against the per-(task, frame) formulation they
replaced (issue 13): the same targets, losses, gradients and decoded boxes.

The reference functions below are the previous implementation of `CenterHead.targets`, `.loss` and
`.decode` and of `circle_nms` (lirafusion/model/center_head.py before issue 13), kept verbatim apart
from taking the head as an argument.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from factories import make_frame

from lirafusion.classes import CLASSES
from lirafusion.config import preset
from lirafusion.data.frame import Boxes
from lirafusion.model.center_head import (
    CODE_SIZE,
    GT_H,
    GT_L,
    GT_VX,
    GT_VY,
    GT_W,
    GT_X,
    GT_Y,
    GT_YAW,
    GT_Z,
    HEAD_OUTPUTS,
    SIGMOID_CLAMP,
    BevGrid,
    CenterHead,
    DecodedBoxes,
    TaskTargets,
    circle_nms,
    draw_gaussians,
    gaussian_focal_loss,
    gaussian_radius,
    global_normalizer,
)
from lirafusion.model.checkpoint import load_checkpoint
from lirafusion.model.inputs import GtBoxes, frames_to_batch
from lirafusion.zoo.store import checkpoint_dir
from lirafusion.zoo.variants import VARIANTS

pytestmark = pytest.mark.usefixtures("one_thread")


# --- the previous formulation ----------------------------------------------------------------------


def _old_circle_nms(centers, scores, min_dist_sq, max_keep):
    n = len(scores)
    if n == 0:
        return torch.zeros(0, dtype=torch.long, device=scores.device)
    order = scores.argsort(descending=True)
    c = centers[order].detach().double().cpu().numpy()
    dx, dy = c[:, None, 0] - c[None, :, 0], c[:, None, 1] - c[None, :, 1]
    close = dx * dx + dy * dy <= min_dist_sq
    alive = np.ones(n, dtype=bool)
    keep: list[int] = []
    while len(keep) < max_keep:
        i = int(alive.argmax())
        if not alive[i]:
            break
        keep.append(i)
        alive &= ~close[i]
    return order[torch.tensor(keep, dtype=torch.long, device=order.device)]


@torch.no_grad()
def _old_targets(head, gt, height, width, device):
    cfg, g = head.config, head.grid
    out = []
    for t, labels in enumerate(head.task_labels):
        labels = labels.to(device)
        heat = torch.zeros((len(gt), len(labels), height, width), device=device)
        box = torch.zeros((len(gt), cfg.max_objs, CODE_SIZE), device=device)
        index = torch.zeros((len(gt), cfg.max_objs), dtype=torch.long, device=device)
        weight = torch.zeros((len(gt), cfg.max_objs, CODE_SIZE), device=device)
        for b, frame_gt in enumerate(gt):
            boxes, lab = frame_gt.boxes.to(device), frame_gt.labels.to(device)
            cls = (lab[:, None] == labels[None, :]).long().argmax(1)
            sel = (lab[:, None] == labels[None, :]).any(1)
            boxes, cls = boxes[sel], cls[sel]
            cx = (boxes[:, GT_X] - g.x0) / g.cell_x
            cy = (boxes[:, GT_Y] - g.y0) / g.cell_y
            ix, iy = cx.floor().long(), cy.floor().long()
            inside = (ix >= 0) & (ix < width) & (iy >= 0) & (iy < height)
            inside &= (boxes[:, GT_L] > 0) & (boxes[:, GT_W] > 0)
            boxes, cls, cx, cy, ix, iy = (v[inside][: cfg.max_objs] for v in (boxes, cls, cx, cy, ix, iy))
            radius = gaussian_radius(boxes[:, GT_L] / g.cell_y, boxes[:, GT_W] / g.cell_x, cfg.gaussian_overlap)
            radius = radius.floor().long().clamp(min=cfg.min_radius)
            draw_gaussians(heat[b], cls, ix, iy, radius)
            n = len(boxes)
            vel = boxes[:, [GT_VX, GT_VY]]
            code = torch.cat([
                torch.stack([cx - ix, cy - iy], 1), boxes[:, [GT_Z]], boxes[:, [GT_L, GT_W, GT_H]].log(),
                torch.stack([boxes[:, GT_YAW].sin(), boxes[:, GT_YAW].cos()], 1), torch.nan_to_num(vel, nan=0.0),
            ], 1)
            box[b, :n] = code
            index[b, :n] = iy * width + ix
            # An unknown (NaN) velocity trains toward 0 at the normal weight (docs/design.md §1 "Recipes").
            weight[b, :n] = head.code_weights.to(device).expand(n, -1)
        out.append(TaskTargets(heat, box, index, weight, (weight[..., 0] > 0).sum().float()))
    return out


def _old_loss(head, preds, gt):
    h, w = preds[0]["heatmap"].shape[-2:]
    targets = _old_targets(head, gt, h, w, preds[0]["heatmap"].device)
    losses = {}
    total = preds[0]["heatmap"].new_zeros(())
    for t, (p, tg) in enumerate(zip(preds, targets)):
        heat = p["heatmap"].float().sigmoid().clamp(SIGMOID_CLAMP, 1 - SIGMOID_CLAMP)
        num_pos = global_normalizer(tg.heatmap.eq(1).sum(), floor=1.0)
        l_heat = gaussian_focal_loss(heat, tg.heatmap) / num_pos
        code = torch.cat([p[k] for k in HEAD_OUTPUTS], dim=1).float()
        code = code.flatten(2).transpose(1, 2)
        pred_box = code.gather(1, tg.index[..., None].expand(-1, -1, CODE_SIZE))
        l_box = ((pred_box - tg.box).abs() * tg.weight).sum() / global_normalizer(tg.num_objects, eps=1e-4)
        l_box = l_box * head.config.bbox_loss_weight
        losses[f"task{t}.heatmap"] = l_heat
        losses[f"task{t}.bbox"] = l_box
        total = total + l_heat + l_box
    losses["total"] = total
    return losses


@torch.no_grad()
def _old_decode(head, preds):
    cfg, g = head.config, head.grid
    batch = preds[0]["heatmap"].shape[0]
    per_frame = [[] for _ in range(batch)]
    lo = torch.tensor(cfg.post_center_range[:3])
    hi = torch.tensor(cfg.post_center_range[3:])
    for t, p in enumerate(preds):
        heat = p["heatmap"].float().sigmoid()
        _, c_, h, w = heat.shape
        k = min(cfg.top_k, c_ * h * w)
        scores, flat = heat.flatten(1).topk(k, dim=1)
        cls, pix = flat // (h * w), flat % (h * w)
        ys, xs = (pix // w).float(), (pix % w).float()
        code = torch.cat([p[k] for k in HEAD_OUTPUTS], dim=1).float().flatten(2)
        code = code.gather(2, pix[:, None, :].expand(-1, CODE_SIZE, -1)).transpose(1, 2)
        reg, height, dim, rot, vel = torch.split(code, list(HEAD_OUTPUTS.values()), dim=2)
        x = g.x0 + (xs + reg[..., 0]) * g.cell_x
        y = g.y0 + (ys + reg[..., 1]) * g.cell_y
        yaw = torch.atan2(rot[..., 0], rot[..., 1])
        boxes = torch.cat([x[..., None], y[..., None], height, dim.exp(), yaw[..., None], vel], dim=-1)
        labels = head.task_labels[t].to(cls.device)[cls]
        for b in range(batch):
            centre = boxes[b, :, :3]
            keep = (scores[b] > cfg.score_threshold)
            keep &= (centre >= lo.to(centre.device)).all(1) & (centre <= hi.to(centre.device)).all(1)
            bx, sc, lb = boxes[b][keep], scores[b][keep], labels[b][keep]
            sel = _old_circle_nms(bx[:, :2], sc, cfg.nms_min_radius[t], cfg.post_max_size)
            per_frame[b].append(DecodedBoxes(bx[sel], sc[sel], lb[sel]))
    return [
        DecodedBoxes(torch.cat([d.boxes for d in f]), torch.cat([d.scores for d in f]), torch.cat([d.labels for d in f]))
        for f in per_frame
    ]


# --- fixtures --------------------------------------------------------------------------------------


def _head(name="tiny", in_channels=8, **head_changes):
    cfg = preset(name).head
    cfg = replace(cfg, **head_changes)
    half = 12.8 if name == "tiny" else 51.2
    torch.manual_seed(0)
    return CenterHead(in_channels, cfg, BevGrid(-half, -half, 1.6, 1.6))


def _random_gt(rng, n, half):
    boxes = np.zeros((n, 9), np.float32)
    boxes[:, :2] = rng.uniform(-half * 1.1, half * 1.1, (n, 2))  # some outside the map
    boxes[:, 2] = rng.uniform(-2, 1, n)
    boxes[:, 3:6] = rng.uniform(0.3, 9.0, (n, 3))
    boxes[rng.random(n) < 0.05, 3] = 0.0  # degenerate: no target
    boxes[:, 6] = rng.uniform(-np.pi, np.pi, n)
    boxes[:, 7:9] = rng.normal(0, 3, (n, 2))
    boxes[rng.random(n) < 0.2, 7:9] = np.nan  # unknown velocity
    return GtBoxes(torch.from_numpy(boxes), torch.from_numpy(rng.integers(0, len(CLASSES), n)))


def _assert_same_decoded(got, want):
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert torch.equal(g.labels, w.labels)
        assert torch.equal(g.scores, w.scores)
        # x, y, z and the velocities are the same arithmetic; exp / atan2 may differ in the last bit
        # between vectorized and scalar loops.
        torch.testing.assert_close(g.boxes, w.boxes, rtol=1e-6, atol=1e-6)
        assert torch.equal(g.boxes[:, [0, 1, 2, 7, 8]], w.boxes[:, [0, 1, 2, 7, 8]])


# --- targets and losses ----------------------------------------------------------------------------


@pytest.mark.parametrize("max_objs", [500, 3])
def test_stacked_targets_equal_the_per_task_loop(max_objs):
    head = _head(max_objs=max_objs)
    rng = np.random.default_rng(1)
    gt = [_random_gt(rng, 40, 12.8), _random_gt(rng, 0, 12.8), _random_gt(rng, 7, 12.8)]
    want = _old_targets(head, gt, 16, 16, torch.device("cpu"))
    got = head.targets(gt, 16, 16, torch.device("cpu"))
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert torch.equal(g.heatmap, w.heatmap)
        assert torch.equal(g.index, w.index) and torch.equal(g.weight, w.weight)
        assert torch.equal(g.num_objects, w.num_objects)
        torch.testing.assert_close(g.box, w.box, rtol=1e-6, atol=1e-6)  # sin / cos / log: last bit
    assert sum(float(t.num_objects) for t in got) > 10


@pytest.mark.parametrize("name,bf16", [("tiny", False), ("lite", False), ("tiny", True)])
def test_batched_loss_and_gradients_equal_the_per_task_loss(name, bf16):
    head = _head(name, in_channels=24).train()
    half = 12.8 if name == "tiny" else 51.2
    size = 16 if name == "tiny" else 64
    rng = np.random.default_rng(2)
    gt = [_random_gt(rng, 60, half), _random_gt(rng, 5, half)]
    x = torch.randn(2, 24, size, size, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        preds = head(x)
        want = _old_loss(head, preds, gt)
        got = head.loss(preds, gt)
    assert list(got) == list(want)
    for k in want:
        torch.testing.assert_close(got[k], want[k].float(), rtol=1e-5, atol=1e-6, msg=k)
    params = [x] + [p for p in head.parameters()]
    g_want = torch.autograd.grad(want["total"], params, retain_graph=True)
    g_got = torch.autograd.grad(got["total"], params)
    for i, (a, b) in enumerate(zip(g_got, g_want)):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6 * float(b.abs().max()) + 1e-9, msg=f"grad {i}")


def test_loss_without_objects_and_with_a_class_no_task_predicts():
    head = _head(tasks=(("car",), ("pedestrian", "traffic_cone")), nms_min_radius=(4.0, 0.175))
    gt = [GtBoxes(torch.tensor([[1.0, 1.0, 0.0, 4.0, 2.0, 1.5, 0.0, 0.0, 0.0]]), torch.tensor([CLASSES.index("bus")])),
          GtBoxes(torch.zeros(0, 9), torch.zeros(0, dtype=torch.long))]
    preds = head(torch.randn(2, 8, 16, 16))
    got, want = head.loss(preds, gt), _old_loss(head, preds, gt)
    for k in want:
        torch.testing.assert_close(got[k], want[k], rtol=1e-5, atol=1e-7)
    assert float(got["task0.bbox"].detach()) == 0.0


# --- decoding --------------------------------------------------------------------------------------


def test_greedy_circle_nms_equals_the_previous_loop_with_ties():
    rng = np.random.default_rng(3)
    for trial in range(30):
        n = int(rng.integers(0, 300))
        centers = torch.from_numpy(rng.uniform(0, 20, (n, 2))).float()
        scores = torch.from_numpy(rng.integers(0, 8, n) / 8).float()  # many ties
        for r2, keep in ((4.0, 83), (0.5, 1000), (0.0, 5)):
            assert torch.equal(circle_nms(centers, scores, r2, keep), _old_circle_nms(centers, scores, r2, keep))


def _old_forward(head, x):
    """The previous inference forward: the used channels gathered into one contiguous tensor, then split."""
    heads = head.heads
    y = heads.final(heads.hidden(head.shared(x).contiguous(memory_format=torch.channels_last)))
    y = y.index_select(1, heads.keep)
    outs = [{} for _ in head.config.tasks]
    for (t, name, _), v in zip(head.head_outputs, torch.split(y, [n for _, n in heads.outputs], dim=1)):
        outs[t][name] = v
    return outs


@pytest.mark.parametrize("bf16", [False, True])
@pytest.mark.parametrize("name,size,batch", [("tiny", 16, 3), ("lite", 64, 2), ("tiny", 4, 1)])
def test_inference_forward_and_decode_equal_the_previous_ones_on_random_weights(name, size, batch, bf16):
    head = _head(name, in_channels=24).eval()
    for m in head.modules():  # non-trivial BN statistics: the in-place eval BN must equal F.batch_norm
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    torch.manual_seed(4)
    x = torch.randn(batch, 24, size, size) * 3
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        preds = head(x)
        old = _old_forward(head, x)
    for p, q in zip(preds, old):
        assert all(torch.equal(p[k], q[k]) for k in q)
    if bf16 and size > 4:  # bf16 logits: many exactly tied scores
        assert any(len(torch.unique(p["heatmap"])) < p["heatmap"].numel() // 2 for p in preds)
    _assert_same_decoded(head.decode(preds), _old_decode(head, old))


def test_decode_equals_the_per_task_decode_on_tied_quantized_maps():
    head = _head("tiny", in_channels=8, score_threshold=0.0).eval()
    with torch.no_grad():
        preds = head(torch.randn(2, 8, 16, 16))
    preds = [{k: (v * 2).round() / 2 if k == "heatmap" else v for k, v in p.items()} for p in preds]
    _assert_same_decoded(head.decode(preds), _old_decode(head, preds))


def _frames(n):
    rng = np.random.default_rng(5)
    out = []
    for i in range(n):
        k = 12
        arr = np.zeros((k, 9))
        arr[:, :2] = rng.uniform(-35, 35, (k, 2))
        arr[:, 2] = -1.0
        arr[:, 3:6] = [4.5, 1.9, 1.6]
        arr[:, 6] = rng.uniform(-np.pi, np.pi, k)
        boxes = Boxes.from_array(arr, np.zeros(k, np.int64))
        out.append(make_frame(boxes, seed=i, points_per_box=150, n_ground=6000, ground_half=45.0, n_radar=60))
    return out


@pytest.mark.parametrize("variant", ["full_cs", "lo"])
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_decode_equals_the_per_task_decode_on_trained_weights(variant, precision):
    d = checkpoint_dir(next(v for v in VARIANTS if v.name == variant))
    assert d is not None
    model, cfg = load_checkpoint(d)
    model.set_precision(precision, channels_last=precision == "bf16")
    seen = []
    decode = model.head.decode

    def capture(preds):
        seen.append(preds)
        return decode(preds)

    model.head.decode = capture
    dets = model.detect(frames_to_batch(_frames(2), cfg.input))
    assert sum(len(d.boxes) for d in dets) > 0
    (preds,) = seen
    # The previous forward gave contiguous maps (the used channels gathered into one tensor).
    old = [{k: v.contiguous() for k, v in p.items()} for p in preds]
    _assert_same_decoded(decode(preds), _old_decode(model.head, old))


# --- gated fusion: both gates from one conv ----------------------------------------------------------


@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize("gate", ["channel_specific", "channel_constant"])
def test_gated_fusion_one_conv_equals_two_gate_convs(gate, channels_last):
    from lirafusion.config import GateMode
    from lirafusion.model.gated_fusion import GatedFusionScale

    torch.manual_seed(6)
    m = GatedFusionScale(12, 8, GateMode(gate))
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    m = m.to(memory_format=fmt)
    lidar = torch.randn(2, 12, 9, 11).contiguous(memory_format=fmt).requires_grad_(True)
    radar = torch.randn(2, 8, 9, 11).contiguous(memory_format=fmt).requires_grad_(True)
    x = torch.cat([lidar, radar], dim=1)
    g_l, g_r = torch.sigmoid(m.lidar_gate(x)), torch.sigmoid(m.radar_gate(x))  # the previous formulation
    want = torch.cat([lidar * g_l, radar * g_r], dim=1)
    got, a, b = m(lidar, radar)
    torch.testing.assert_close(a, g_l, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(b, g_r, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-7)
    params = [lidar, radar] + list(m.parameters())
    g_want = torch.autograd.grad((want * want).sum(), params, retain_graph=True)
    g_got = torch.autograd.grad((got * got).sum(), params)
    for u, v in zip(g_got, g_want):
        torch.testing.assert_close(u, v, rtol=1e-5, atol=1e-6)
