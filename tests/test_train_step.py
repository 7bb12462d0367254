"""`train_step` (the step the trainer and benchmarks/bench_train.py share) equals the loop body it was
factored out of, and the allocator setting training applies is harmless."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from factories import make_frame

from lirafusion.config import TrainConfig, preset
from lirafusion.data.frame import Boxes
from lirafusion.model.detector import build_detector
from lirafusion.model.inputs import frames_to_batch
from lirafusion.model.sparse_conv import SparseVoxels, to_bev
from lirafusion.train import optimisation, retain_freed_memory, train_step

pytestmark = pytest.mark.usefixtures("one_thread")


def _batch(cfg):
    frames = []
    for i in range(2):
        arr = np.array([[2.0 + i, -3.0, -1.0, 4.5, 1.9, 1.6, 0.4, 1.0, 0.0],
                        [-6.0, 5.0, -1.2, 0.7, 0.6, 1.8, 0.0, 0.0, 0.0]])
        boxes = Boxes.from_array(arr, np.array([0, 8]))
        frames.append(make_frame(boxes, seed=i, points_per_box=200, n_ground=2000, n_radar=30))
    return frames_to_batch(frames, cfg.input, with_targets=True)


def _model_and_optimiser(cfg, train_cfg):
    torch.manual_seed(0)
    model = build_detector(cfg).train()
    optimizer, scheduler = optimisation(model, train_cfg, 10)
    return model, optimizer, scheduler


def _previous_loop_body(model, batch, optimizer, scheduler, cfg: TrainConfig):
    """The body of train_epoch's loop before it became train_step."""
    batch = batch.to(torch.device("cpu"))
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
        losses = model(batch)
    loss = losses["total"]
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
    optimizer.step()
    scheduler.step()
    return losses, grad_norm


@pytest.mark.parametrize("bf16", [False, True])
def test_train_step_equals_the_previous_loop_body(bf16):
    cfg = preset("tiny", "full")
    train_cfg = TrainConfig(bf16=bf16, lr=3e-3)
    batch = _batch(cfg)
    a = _model_and_optimiser(cfg, train_cfg)
    b = _model_and_optimiser(cfg, train_cfg)
    timed = {}

    class Timer:
        def __init__(self, stage):
            self.stage = stage

        def __enter__(self):
            timed[self.stage] = timed.get(self.stage, 0) + 1

        def __exit__(self, *exc):
            return False

    for step in range(2):
        want, want_norm = _previous_loop_body(a[0], batch, a[1], a[2], train_cfg)
        got, got_norm = train_step(b[0], b[0], batch, b[1], b[2], train_cfg, torch.device("cpu"), step, timer=Timer)
        assert list(got) == list(want)
        for k in want:
            assert torch.equal(got[k], want[k]), k
        assert torch.equal(got_norm, want_norm)
    for (n, p), q in zip(a[0].named_parameters(), b[0].parameters()):
        assert torch.equal(p, q), n
    assert a[2].get_last_lr() == b[2].get_last_lr()
    assert timed == {"to_device": 2, "forward": 2, "backward": 2, "clip": 2, "optimizer": 2}


def test_train_step_refuses_a_non_finite_loss():
    cfg = preset("tiny", "lo")
    train_cfg = TrainConfig()
    model, optimizer, scheduler = _model_and_optimiser(cfg, train_cfg)
    with torch.no_grad():
        model.head.heads.final.bias.fill_(float("nan"))
    with pytest.raises(FloatingPointError, match="at step 7"):
        train_step(model, model, _batch(cfg), optimizer, scheduler, train_cfg, torch.device("cpu"), 7)


def test_retain_freed_memory_is_idempotent_and_allocations_still_work():
    first = retain_freed_memory()
    assert retain_freed_memory() == first
    big = torch.ones(40 * 2**20 // 4)  # above glibc's default 32 MiB mmap threshold
    del big
    assert float(torch.ones(40 * 2**20 // 4).sum()) == 40 * 2**20 // 4



def _grads(model):
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def test_channels_last_maps_give_the_nchw_step():
    """The dense part on channels-last maps (the default) is today's NCHW step up to the arithmetic's
    order: for lo, losses, gradients and the updated weights within 1e-5 of the reference layout's
    over two steps. (The radar variants' fp32 gradients of an untrained tiny model move ~1e-3 under any
    reordering, a 1-ulp change of the fused maps included: their BN layers amplify it. Their
    formulation is checked in float64 below, their losses here.)"""
    cfg = preset("tiny", "lo")
    train_cfg = TrainConfig(lr=3e-3)
    batch = _batch(cfg)
    ref = _model_and_optimiser(cfg, train_cfg)
    new = _model_and_optimiser(cfg, train_cfg)
    ref[0].nchw_maps = True
    for step in range(2):
        want, _ = train_step(ref[0], ref[0], batch, ref[1], ref[2], train_cfg, torch.device("cpu"), step)
        want_grads = _grads(ref[0])
        got, _ = train_step(new[0], new[0], batch, new[1], new[2], train_cfg, torch.device("cpu"), step)
        got_grads = _grads(new[0])
        for k in want:
            torch.testing.assert_close(got[k], want[k], rtol=1e-5, atol=1e-5, msg=k)
        assert list(got_grads) == list(want_grads)
        for n, g in want_grads.items():
            scale = max(float(g.abs().max()), 1.0)
            torch.testing.assert_close(got_grads[n], g, rtol=1e-5, atol=1e-5 * scale, msg=n)
    for (n, p), q in zip(ref[0].named_parameters(), new[0].parameters()):
        torch.testing.assert_close(q, p, rtol=1e-5, atol=1e-5, msg=n)


@pytest.mark.parametrize("variant", [("full", "channel_specific"), ("middle", "channel_constant")])
def test_channels_last_maps_give_the_nchw_losses_with_radar(variant):
    cfg = preset("tiny", *variant)
    batch = _batch(cfg)
    losses = []
    for nchw in (True, False):
        torch.manual_seed(0)
        model = build_detector(cfg).train()
        model.nchw_maps = nchw
        losses.append(model(batch))
    for k in losses[0]:
        torch.testing.assert_close(losses[1][k], losses[0][k], rtol=1e-5, atol=1e-5, msg=k)


@pytest.mark.parametrize("variant", [("lo", "channel_specific"), ("full", "channel_specific"),
                                     ("middle", "channel_constant")])
def test_channels_last_dense_part_is_the_nchw_one_in_float64(variant):
    """Backbones, fusion, neck and head on channels-last maps compute the NCHW part's function: in
    float64 (where reordering costs ~1e-16) outputs and every gradient agree to 1e-10."""
    cfg = preset("tiny", *variant)
    torch.manual_seed(0)
    model = build_detector(cfg).train().double()
    h, w = model.sparse_encoder.out_spatial_shape[1:]
    gen = torch.Generator().manual_seed(1)
    bev = torch.randn(2, model.sparse_encoder.out_bev_channels, h, w, generator=gen, dtype=torch.float64)
    canvas = None
    if model.radar_stream is not None:
        canvas = torch.randn(2, model.radar_stream.pfn.out_channels, *model.radar_stream.bev_shape, generator=gen,
                             dtype=torch.float64)
    runs = []
    for fmt in (torch.contiguous_format, torch.channels_last):
        model.zero_grad(set_to_none=True)
        x = bev.clone().contiguous(memory_format=fmt).requires_grad_()
        c = None if canvas is None else canvas.clone().contiguous(memory_format=fmt).requires_grad_()
        preds, _ = model._dense(x, c)
        outs = [v for p in preds for v in p.values()]
        cot = torch.Generator().manual_seed(2)
        torch.autograd.backward(outs, [torch.randn(o.shape, generator=cot, dtype=o.dtype) for o in outs])
        runs.append((outs, x.grad, None if c is None else c.grad, _grads(model)))
    (o0, gx0, gc0, g0), (o1, gx1, gc1, g1) = runs
    for a, b in zip(o0, o1):
        torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(gx1, gx0, rtol=1e-10, atol=1e-10)
    if gc0 is not None:
        torch.testing.assert_close(gc1, gc0, rtol=1e-10, atol=1e-10)
    assert list(g1) == list(g0)
    for n in g0:
        torch.testing.assert_close(g1[n], g0[n], rtol=1e-10, atol=1e-10, msg=n)


def test_the_dense_maps_are_channels_last_without_a_copy():
    """to_bev and scatter_to_bev write channels-last memory holding the NCHW values; the reference
    switch gives NCHW maps."""
    cfg = preset("tiny", "full")
    torch.manual_seed(0)
    model = build_detector(cfg).train()
    seen = []
    model.lidar_backbone.register_forward_pre_hook(lambda m, a: seen.append(a[0]))
    model.radar_stream.backbone.register_forward_pre_hook(lambda m, a: seen.append(a[0]))
    model(_batch(cfg))
    assert [x.is_contiguous(memory_format=torch.channels_last) for x in seen] == [True, True]
    seen.clear()
    model.nchw_maps = True
    model(_batch(cfg))
    assert [x.is_contiguous() for x in seen] == [True, True]
    coords = torch.tensor([[0, 0, 1, 2], [0, 1, 3, 0], [1, 2, 0, 4]])
    vox = SparseVoxels(torch.arange(12, dtype=torch.float32).view(3, 4) + 1, coords, (3, 4, 5), batch_size=2)
    bev = to_bev(vox)
    assert bev.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(bev, vox.dense().reshape(2, 12, 4, 5))
