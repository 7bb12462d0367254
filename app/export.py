"""Exports: detections as a nuScenes results JSON (the project's own writer, so the app and `eval`
agree on the format), and images as PNG bytes."""

from __future__ import annotations

import io
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from app.prediction import Prediction
from lirafusion.data.frame import Frame
from lirafusion.eval.results_json import Modality, results_from_boxes
from lirafusion.files import atomic_write_bytes


def results_dict(frames_and_predictions: Sequence[tuple[Frame, Prediction]]) -> dict:
    """{"meta": ..., "results": {sample_token: [box, ...]}}; meta says whether radar was fed."""
    frames = [f for f, _ in frames_and_predictions]
    preds = {f.sample_token: p.boxes for f, p in frames_and_predictions}
    radar = any(p.settings.canonical().radar for _, p in frames_and_predictions)
    return results_from_boxes(preds, frames, Modality(use_radar=radar))


def results_json_bytes(frames_and_predictions: Sequence[tuple[Frame, Prediction]]) -> bytes:
    return json.dumps(results_dict(frames_and_predictions)).encode()


def png_bytes(img: np.ndarray) -> bytes:
    """(H, W, 3|4) uint8 RGB(A) -> PNG file bytes."""
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img)).save(buf, format="PNG")
    return buf.getvalue()


def save_png(path: str | Path, img: np.ndarray) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_bytes(path, png_bytes(img))
