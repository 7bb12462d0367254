"""Run a detector over a dataset's frames: what validation, `eval --checkpoint` and the report share."""

from __future__ import annotations

import torch
from tqdm import tqdm

from lirafusion.config import InputConfig
from lirafusion.data.frame import Boxes, Frame
from lirafusion.data.nuscenes_frames import NuScenesFrames
from lirafusion.model.inputs import frames_to_batch
from lirafusion.model.tta import detect_tta

# Frames per forward in validation and evaluation: `eval --checkpoint` must use the batch size the
# committed metrics were computed with, or the last digits of the GEMM sums move.
EVAL_BATCH_SIZE = 4


@torch.no_grad()
def predict(model, frames: NuScenesFrames, tokens: list[str], inputs: InputConfig, batch_size: int = EVAL_BATCH_SIZE,
            radar_enabled: bool = True, progress: bool = True, tta: bool = False) -> tuple[list[Frame], dict[str, Boxes]]:
    """(the frames, {sample token: detected Boxes}) of a detector over `tokens`.

    `tta`: CenterPoint's double-flip test-time augmentation (`model/tta.py`; four forwards per batch,
    head maps averaged before decoding), as the paper's CenterHead results (Table II) use it.
    """
    if batch_size < 1:
        raise ValueError(f"batch size must be at least 1, got {batch_size}")
    model.eval()
    all_frames, preds = [], {}
    for i in tqdm(range(0, len(tokens), batch_size), desc="predict", disable=not progress, leave=False):
        chunk = [frames.frame(t) for t in tokens[i : i + batch_size]]
        batch = frames_to_batch(chunk, inputs).to(model.device)
        dets = (detect_tta(model, batch, radar_enabled=radar_enabled) if tta
                else model.detect(batch, radar_enabled=radar_enabled))
        for f, d in zip(chunk, dets):
            preds[f.sample_token] = d.boxes
        all_frames.extend(chunk)
    return all_frames, preds
