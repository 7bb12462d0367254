"""A `tiny` LiRaFusion (full fusion) overfits one frame: the loss falls and its boxes come back."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch
from test_model_detector import SCENE_BOXES, SCENE_LABELS, best_matches, make_frame

from lirafusion.config import FusionMode, preset
from lirafusion.model.detector import build_detector
from lirafusion.model.inputs import frames_to_batch

log = logging.getLogger(__name__)

MAX_STEPS = 300
CHECK_EVERY = 20
LEARNING_RATE = 3e-3
# The paper's BN momentum (0.01) needs ~500 steps for the running statistics to follow the
# weights; one-frame overfitting checks eval-mode output after a few dozen steps, so use 0.1.
TEST_BN_MOMENTUM = 0.1
MIN_SCORE = 0.5
MAX_CENTRE_ERROR_M = 0.5
# Train on until the centres are well inside the bound, so the assertion is not decided by noise.
STOP_CENTRE_ERROR_M = 0.25


pytestmark = pytest.mark.usefixtures("one_thread")


def test_tiny_full_model_overfits_one_frame():
    torch.manual_seed(0)
    cfg = preset("tiny", fusion=FusionMode.FULL)
    model = build_detector(cfg)
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.momentum = TEST_BN_MOMENTUM
    batch = frames_to_batch([make_frame(0)], cfg.input, with_targets=True)
    opt = torch.optim.AdamW(model.parameters(), lr=LEARNING_RATE, weight_decay=0.0)
    first = last = None
    matched = None
    for step in range(1, MAX_STEPS + 1):
        model.train()
        loss = model(batch)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        last = float(loss.detach())
        first = last if first is None else first
        if step % CHECK_EVERY == 0:
            matched = best_matches(model.detect(batch)[0].boxes, MAX_CENTRE_ERROR_M)
            log.info("step %d loss %.3f matches %s", step, last, matched)
            if all(score > MIN_SCORE and err <= STOP_CENTRE_ERROR_M for score, err in matched):
                break
    print(f"overfit: {step} steps, loss {first:.2f} -> {last:.2f}, (score, centre error m) per box: {matched}")
    assert last < 0.2 * first
    assert all(score > MIN_SCORE and err <= MAX_CENTRE_ERROR_M for score, err in matched), matched
    # The boxes themselves come back: size and heading of the best match per object.
    dets = model.detect(batch)[0].boxes
    for box, label in zip(SCENE_BOXES, SCENE_LABELS):
        d = np.linalg.norm(dets.center[:, :2] - box[:2], axis=1)
        d[dets.labels != label] = np.inf
        best = int(np.argmin(d))
        np.testing.assert_allclose(dets.lwh[best], box[3:6], rtol=0.35)
        assert abs(np.angle(np.exp(1j * (dets.yaw[best] - box[6])))) < 0.5
