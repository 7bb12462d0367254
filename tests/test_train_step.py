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
